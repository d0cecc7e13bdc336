//! `coin demo`: the main job, end to end on a fresh clone in a few minutes on 2 cores. It runs
//! the very commands a user would type, printing each: a dataset of expert episodes, a `tiny`
//! COIN agent trained on four GoTo combinations, then the real process graph (an env worker, a
//! perception process per observation space, the controller, an action head per action space,
//! talking over iceoryx2) playing those four, two combinations the agent never saw, and one of
//! an observation space it has no module for: a Symbol module is trained against the running
//! graph's frozen controller and plugged in, and its environments start to succeed.
//! Run it again and it reuses what it has made.

use std::path::{Path, PathBuf};

use clap::Args;

use coin_experiments::{Coin, trained};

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
    /// Training epochs of the hot-plugged Symbol module.
    #[arg(long, default_value_t = 12)]
    plug_epochs: usize,
    /// Serve a live view of the graph (`coin watch`) on this loopback port while it runs.
    #[arg(long, value_name = "PORT", num_args = 0..=1, default_missing_value = "8340")]
    watch: Option<u16>,
}

/// What the agent learns from: two observation spaces with two action spaces, and a third
/// observation space with one. The graph also plays the combinations they leave out.
const TRAINED: &str = "grid:cardinals:go_to,text:cardinals:go_to,list:cardinals:go_to,grid:move_nw:go_to";
const UNSEEN: &str = "text:move_nw:go_to,list:move_nw:go_to";
/// The observation space hot-plugged into the running graph, and its combination.
const PLUGGED: &str = "symbol:cardinals:go_to";

pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    if let Some(p) = a.watch {
        // Said now rather than from inside the background launch.
        drop(coin_watch::bind(([127, 0, 0, 1], p).into()).map_err(|e| crate::UsageError(format!("--watch {p}: {e:#}")))?);
    }
    let coin = Coin::this_binary()?;
    let path = |p: &str| a.out.join(p).display().to_string();
    let (data, run, results) = (path("data"), path("run"), path("graph.json"));

    println!("== 1. Expert episodes of four GoTo combinations");
    coin.run(&["data", "gen", "--out", &data, "--combos", TRAINED, "--episodes", &a.episodes.to_string()])?;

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
        coin.run(&args)?;
    }

    println!("\n== 3. The process graph: every module its own process, tensors over iceoryx2");
    println!("It plays the four combinations above; {UNSEEN}, which the agent never saw");
    println!("(their observation and action modules were trained, but never together); and {PLUGGED},");
    println!("whose observation space the agent has no module for: those episodes wait for one.");
    let combos = format!("{TRAINED},{UNSEEN},{PLUGGED}");
    let play = a.play.to_string();
    let log = a.out.join("launch.log");
    let launch_args = ["launch", "--run", &run, "--combos", &combos, "--episodes", &play, "--envs", "32", "--graph", "demo"];
    let port = a.watch.map(|p| p.to_string());
    let watch: Vec<&str> = port.as_deref().map_or(vec![], |p| vec!["--watch", p]);
    let graph = coin.spawn(&[&launch_args[..], &["--unplugged", "symbol", "--unserved-timeout", "900", "--json", &results], &watch].concat(), &log)?;
    if let Some(p) = &port {
        println!("Watch it live at http://127.0.0.1:{p}/ (the graph, its modules, its episodes and the Symbol module's training).");
    }

    println!("\n== 4. Hot-plug: a Symbol module trained against the live graph, then plugged in");
    println!("The trainer holds only its own module; the running controller and action heads answer its");
    println!("gradient requests between inference batches, their weights frozen.");
    let symbol_data = path("data-symbol");
    if !trained(&a.out.join("run-symbol"), a.plug_epochs) {
        coin.run(&["data", "gen", "--out", &symbol_data, "--combos", PLUGGED, "--episodes", &a.episodes.to_string()])?;
    }
    coin.plug_into(graph, "demo", "symbol", &a.out.join("run-symbol"), a.plug_epochs, &["--data", &symbol_data], &log)?;
    println!(
        "\nThe results are in {results} (the graph's progress in {}); `coin eval --run {run} --combos {TRAINED},{UNSEEN} --episodes {play}` gives the same for the first six, in one process.",
        log.display()
    );
    Ok(())
}
