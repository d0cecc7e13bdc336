//! The subcommands of `coin` (each parses its arguments and calls into the libraries), and how
//! their errors reach the user: one sentence naming the bad value and the fix, exit code 2 for
//! usage errors, 130 for an interruption, 1 otherwise.

pub mod bridge;
pub mod data;
pub mod demo;
pub mod env;
pub mod experiment;
pub mod host;
pub mod icl;
pub mod launch;
pub mod plug;
pub mod serve;
pub mod train;
pub mod watch;

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use coin_env::Combination;
use coin_env::dataset::DatasetError;

pub use coin_experiments::{Interrupted, UsageError};

pub fn report(e: &anyhow::Error) -> ExitCode {
    eprintln!("error: {}", chain(e));
    if e.downcast_ref::<UsageError>().is_some() {
        return ExitCode::from(2);
    }
    if e.downcast_ref::<Interrupted>().is_some() {
        return ExitCode::from(130);
    }
    if let Some(coin_modules::ModelError::Interrupted) = e.downcast_ref::<coin_modules::ModelError>() {
        return ExitCode::from(130);
    }
    match e.downcast_ref::<DatasetError>() {
        Some(DatasetError::Interrupted) => ExitCode::from(130),
        Some(DatasetError::OtherFormat { .. } | DatasetError::OtherSettings { .. } | DatasetError::NotADataset(_)) => ExitCode::from(2),
        _ => ExitCode::from(1),
    }
}

/// The error and its causes in one line, without repeating a cause its parent already says.
fn chain(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}

/// Parses `--combo` (one exact combination).
pub fn combo_arg(s: &str) -> Result<Combination, String> {
    s.parse::<Combination>().map_err(|e| match e {
        coin_env::spaces::SpecError::Malformed(_) => {
            format!("'{s}' is not one combination; expected OBS:ACT:INSTR without *")
        }
        other => other.to_string(),
    })
}

/// A flag that Ctrl-C sets; a second Ctrl-C exits at once (every write is atomic, so that is
/// safe too).
pub fn stop_on_ctrl_c() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupting: finishing the episodes in flight...");
    });
    stop
}

/// Sets `flag` when `signal` arrives (SIGTERM: how a launcher ends its children).
pub fn stop_on_signal(signal: i32, flag: Arc<AtomicBool>) -> std::io::Result<()> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    extern "C" fn on_signal(_: i32) {
        if let Some(f) = FLAG.get() {
            f.store(true, Ordering::SeqCst);
        }
    }
    let _ = FLAG.set(flag);
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    let previous = unsafe { libc::signal(signal, on_signal as *const () as libc::sighandler_t) };
    if previous == libc::SIG_ERR { Err(std::io::Error::last_os_error()) } else { Ok(()) }
}
