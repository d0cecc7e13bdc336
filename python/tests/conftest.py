import os
from pathlib import Path

import pytest


def _path_from(variable: str) -> Path:
    """A path tests/tests/python.rs passes; without it the test is skipped, saying how to run it."""
    path = os.environ.get(variable)
    if not path:
        pytest.skip(f"{variable} is not set: run these through `cargo test --release -p coin-tests --test python`")
    return Path(path)


@pytest.fixture(scope="session")
def coin_bin() -> Path:
    """The `coin` binary of this workspace."""
    return _path_from("COIN_BIN")


@pytest.fixture(scope="session")
def tiny_run() -> Path:
    """A `tiny` agent with modules for every space (coin_tests::tiny_run)."""
    return _path_from("COIN_TINY_RUN")
