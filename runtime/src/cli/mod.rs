//! The subcommands of `coin`, and how their errors reach the user: one sentence naming the
//! bad value and the fix, exit code 2 for usage errors, 130 for an interruption, 1 otherwise.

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

use std::path::Path;
use std::process::{Child, Command, ExitCode};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use coin_env::dataset::DatasetError;
use coin_env::{Combination, parse_spec};
use coin_modules::checkpoint::RunDir;
use coin_modules::train::RunManifest;

/// A mistake in what the user asked for (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// A command this one ran was interrupted by Ctrl-C (exit code 130).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Interrupted(pub String);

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
        Some(
            DatasetError::OtherFormat { .. }
            | DatasetError::OtherSettings { .. }
            | DatasetError::NotADataset(_),
        ) => ExitCode::from(2),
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

/// The set of combinations a `--combos` spec names, in index order.
#[derive(Debug, Clone)]
pub struct Combos(pub Vec<Combination>);

/// Parses `--combos` for clap, so a bad spec is a usage error naming the bad part.
pub fn combos_arg(s: &str) -> Result<Combos, String> {
    parse_spec(s).map(Combos).map_err(|e| e.to_string())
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

/// Runs `coin ARGS` (this very binary) as a user would, printing the command first.
pub fn coin(args: &[&str]) -> anyhow::Result<()> {
    println!("$ coin {}", args.join(" "));
    let status = Command::new(std::env::current_exe()?).args(args).status().context("running coin")?;
    if status.code() == Some(130) {
        // Ctrl-C reached it too: this command is interrupted, not failed.
        return Err(Interrupted(format!("`coin {}` was interrupted; what it finished is saved, and running this command again goes on from it", args[0])).into());
    }
    if !status.success() {
        bail!("`coin {}` failed ({status})", args.join(" "));
    }
    Ok(())
}

/// Starts `coin ARGS` in the background, its standard error (progress) into `log`.
pub fn coin_in_background(args: &[&str], log: &Path) -> anyhow::Result<Child> {
    println!("$ coin {} 2> {} &", args.join(" "), log.display());
    let log = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    Command::new(std::env::current_exe()?).args(args).stderr(log).spawn().context("running coin")
}

/// Whether `run` holds a run with at least `epochs` complete epochs.
pub fn trained(run: &Path, epochs: usize) -> bool {
    RunManifest::read(&RunDir(run.to_path_buf())).is_ok_and(|m| m.epochs_done >= epochs)
}


/// Plugs a module of `space` into `graph`, which `launch` plays in the background, and waits for
/// the graph to end: loads `run` if it has `epochs` complete epochs, else trains it with
/// `coin plug train` and `train` (going on with it if it was started). The graph is stopped if
/// the plug fails.
pub fn plug_into(mut launch: Child, graph: &str, space: &str, run: &Path, epochs: usize, train: &[&str], log: &Path) -> anyhow::Result<()> {
    let r = run.display().to_string();
    let plugged = if trained(run, epochs) {
        coin(&["plug", "load", "--space", space, "--run", &r, "--graph", graph, "--watch", "36000"])
    } else {
        let e = epochs.to_string();
        let mut args = vec!["plug", "train", "--space", space, "--graph", graph, "--epochs", &e, "--out", &r, "--watch", "36000"];
        args.extend(train);
        if run.join("run.json").exists() {
            args.push("--resume");
        }
        coin(&args)
    };
    if let Err(e) = plugged {
        let _ = launch.kill();
        let _ = launch.wait();
        return Err(e);
    }
    let status = launch.wait().context("waiting for the graph")?;
    if !status.success() {
        bail!("the graph failed ({status}); its log is {}", log.display());
    }
    Ok(())
}
