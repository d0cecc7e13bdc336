//! The Python package's tests (`python/tests`, pytest), run from `cargo test` so that the one
//! test command covers them: a virtual environment of its own under the target folder with the
//! pinned `python/requirements-test.txt`, the package built into it by maturin from this
//! workspace, then pytest. Needs `python3` (3.10 or newer) and PyPI, as the README says.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf()
}

/// Runs `cmd`, which must succeed; its output goes to the test's output.
fn run(cmd: &mut Command, what: &str) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: could not start: {e}"));
    print!("{}", String::from_utf8_lossy(&out.stdout));
    eprint!("{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{what} failed ({})", out.status);
}

#[test]
fn the_python_package_passes_its_tests() {
    let root = workspace();
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-venv");
    let bin = venv.join("bin");
    let requirements = root.join("python/requirements-test.txt");
    let stamp = venv.join("requirements-test.txt");
    let wanted = std::fs::read_to_string(&requirements).expect("python/requirements-test.txt");
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(wanted.as_str()) {
        let _ = std::fs::remove_dir_all(&venv);
        run(Command::new("python3").args(["-m", "venv"]).arg(&venv), "python3 -m venv");
        run(Command::new(bin.join("pip")).args(["install", "-q", "-r"]).arg(&requirements), "pip install -r python/requirements-test.txt");
        std::fs::write(&stamp, &wanted).expect("the venv's stamp");
    }
    // maturin runs cargo: the one running this test, found on PATH first (without it maturin
    // would try to download Rust).
    let cargo = PathBuf::from(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    let mut path = vec![bin.clone()];
    path.extend(cargo.parent().map(Path::to_path_buf));
    path.extend(std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()));
    let path = std::env::join_paths(path).expect("PATH");
    run(
        Command::new(bin.join("maturin"))
            .args(["develop", "--release", "--quiet"])
            .current_dir(root.join("python"))
            .env("VIRTUAL_ENV", &venv)
            .env("PATH", &path),
        "maturin develop --release",
    );
    run(
        Command::new(bin.join("python"))
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "auto", "tests"])
            .current_dir(root.join("python"))
            .env("PATH", &path)
            .env("COIN_BIN", coin_testkit::coin_binary())
            .env("COIN_TINY_RUN", coin_testkit::tiny_run()),
        "pytest python/tests",
    );
}
