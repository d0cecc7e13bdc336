//! Helpers for the end-to-end tests: find the real `coin` binary and run it.

use std::path::PathBuf;
use std::process::Command;

/// The `coin` binary that `cargo test` built beside this test binary.
pub fn coin_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary's path");
    // target/<profile>/deps/<test> -> target/<profile>/coin
    let bin = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>")
        .join("coin");
    assert!(
        bin.exists(),
        "{} is missing: build it with `cargo build --release -p coin-runtime`",
        bin.display()
    );
    bin
}

pub fn coin() -> Command {
    Command::new(coin_binary())
}

/// Sends `signal` (e.g. "INT", "KILL") to a process.
pub fn signal(pid: u32, signal: &str) {
    let status = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(pid.to_string())
        .status()
        .expect("kill runs");
    assert!(status.success(), "kill -{signal} {pid}");
}
