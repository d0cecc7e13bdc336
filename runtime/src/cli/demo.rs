//! `coin demo`: the main job, end to end on a fresh clone in a few minutes on 2 cores. It runs
//! the very commands a user would type, printing each: a dataset of expert episodes, a `tiny`
//! COIN agent trained on four GoTo combinations, then the real process graph (an env worker, a
//! perception process per observation space, the controller, an action head per action space,
//! talking over iceoryx2) playing those four and three combinations the agent never saw.
//! Run it again and it reuses what it has made.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};
use clap::Args;
use coin_modules::checkpoint::RunDir;
use coin_modules::train::RunManifest;

#[derive(Args)]
pub struct DemoArgs {
    /// Where the demo writes its dataset, agent and results.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Expert episodes per training combination.
    #[arg(long, default_value_t = 300)]
    episodes: u64,
    /// Training epochs of the `tiny` agent.
    #[arg(long, default_value_t = 16)]
    epochs: usize,
    /// Episodes per combination played by the process graph.
    #[arg(long, default_value_t = 100)]
    play: usize,
}

/// What the agent learns from: two observation spaces with two action spaces, and a third
/// observation space with one. The graph also plays the combinations they leave out.
const TRAINED: &str = "grid:cardinals:go_to,text:cardinals:go_to,list:cardinals:go_to,grid:move_nw:go_to";
const UNSEEN: &str = "text:move_nw:go_to,list:move_nw:go_to";

fn coin(args: &[&str]) -> anyhow::Result<()> {
    println!("$ coin {}", args.join(" "));
    let status = Command::new(std::env::current_exe()?).args(args).status().context("running coin")?;
    if !status.success() {
        bail!("`coin {}` failed ({status})", args.join(" "));
    }
    Ok(())
}

fn trained(run: &Path, epochs: usize) -> bool {
    RunManifest::read(&RunDir(run.to_path_buf())).is_ok_and(|m| m.epochs_done >= epochs)
}

pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let path = |p: &str| a.out.join(p).display().to_string();
    let (data, run, results) = (path("data"), path("run"), path("graph.json"));

    println!("== 1. Expert episodes of four GoTo combinations");
    coin(&["data", "gen", "--out", &data, "--combos", TRAINED, "--episodes", &a.episodes.to_string()])?;

    println!("\n== 2. A tiny COIN agent trained on them by behavioural cloning");
    if trained(Path::new(&run), a.epochs) {
        println!("{run} is trained already");
    } else {
        let mut args = vec!["train", "--data", &data, "--combos", TRAINED, "--preset", "tiny", "--out", &run];
        let epochs = a.epochs.to_string();
        args.extend(["--epochs", &epochs]);
        if Path::new(&run).join("run.json").exists() {
            args.push("--resume");
        }
        coin(&args)?;
    }

    println!("\n== 3. The process graph: every module its own process, tensors over iceoryx2");
    println!("It plays the four combinations above and {UNSEEN}, which the agent never saw:");
    println!("their observation and action modules were trained, but never together.");
    let combos = format!("{TRAINED},{UNSEEN}");
    let play = a.play.to_string();
    coin(&["launch", "--run", &run, "--combos", &combos, "--episodes", &play, "--envs", "32", "--graph", "demo", "--json", &results])?;
    println!("\nThe results are in {results}; `coin eval --run {run} --combos {combos} --episodes {play}` gives the same, in one process.");
    Ok(())
}
