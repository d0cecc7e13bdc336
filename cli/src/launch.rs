//! `coin launch`: start a graph of processes, play its episodes, report, stop it cleanly.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use coin_modules::eval::{EpisodeRecord, table, write_episodes};
use coin_runtime::graph::Graph;
use coin_runtime::launcher::{LaunchOptions, launch};
use indicatif::{ProgressBar, ProgressStyle};

use coin_env::Combos;

use crate::UsageError;

#[derive(Args)]
pub struct LaunchArgs {
    /// A graph file; or give --run, --combos and --episodes to have one built.
    graph_file: Option<PathBuf>,
    #[arg(long)]
    run: Option<PathBuf>,
    #[arg(long)]
    combos: Option<Combos>,
    #[arg(long)]
    episodes: Option<usize>,
    /// Environments played at once.
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// The graph's id; two graphs of different ids never see each other.
    #[arg(long, default_value = "coin")]
    graph: String,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write one JSON line per episode here, as `coin eval --episodes-out` does.
    #[arg(long)]
    episodes_out: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Observation spaces whose perception module is not started: their episodes wait for one
    /// to be plugged in with `coin plug`.
    #[arg(long, value_delimiter = ',')]
    unplugged: Vec<coin_env::ObservationSpace>,
    /// Seconds an episode waits for a module of its space before it ends as unserved.
    #[arg(long, default_value_t = 120.0)]
    unserved_timeout: f64,
    /// Stop after this many seconds even if episodes are left (a soak run).
    #[arg(long = "for", value_name = "SECONDS")]
    time_limit: Option<f64>,
    /// Write the run's accounting here as JSON: steps, latency percentiles, messages received
    /// and lost by each process, restarts, and every process's resident memory over time.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Serve a live view of the graph on this loopback port (`coin watch`) while it runs.
    #[arg(long, value_name = "PORT")]
    watch: Option<u16>,
}

pub fn run(a: LaunchArgs) -> anyhow::Result<()> {
    let graph = match (&a.graph_file, &a.run, &a.combos, a.episodes) {
        (Some(f), None, None, None) => Graph::read(f).map_err(UsageError)?,
        (None, Some(run), Some(c), Some(n)) => {
            Graph { json: a.json.clone(), ..Graph::unplugged(&a.graph, run, c.0.clone(), n, a.envs, &a.unplugged).map_err(UsageError)? }
        }
        _ => return Err(UsageError("give a graph file, or --run, --combos and --episodes".into()).into()),
    };
    crate::train::device(&a.device)?;
    graph.check_modules().map_err(UsageError)?;
    let seconds = |flag: &str, v: f64| Duration::try_from_secs_f64(v).map_err(|e| UsageError(format!("{flag} {v}: {e}")));
    let unserved_timeout = seconds("--unserved-timeout", a.unserved_timeout)?;
    let time_limit = a.time_limit.map(|t| seconds("--for", t)).transpose()?;
    let opts = LaunchOptions { unserved_timeout, time_limit, ..LaunchOptions::new(std::env::current_exe()?, &a.device) };
    let _watcher = match a.watch {
        Some(port) => {
            let w = crate::watch::Watcher::start(&graph.name, port)?;
            eprintln!("watch the graph live at {}", w.url);
            Some(w)
        }
        None => None,
    };
    let names: Vec<&str> = graph.processes.iter().map(|p| p.name.as_str()).collect();
    eprintln!("graph '{}': {} processes ({})", graph.name, names.len(), names.join(", "));
    let total = (graph.combos.len() * graph.episodes) as u64;
    let bar = ProgressBar::new(total)
        .with_style(ProgressStyle::with_template("[{elapsed_precise}] {wide_bar} {pos}/{len} episodes {msg}").expect("a valid template"));
    let stop = crate::stop_on_ctrl_c();
    let t0 = Instant::now();
    let mut last_print = Instant::now();
    let mut on_progress = |c: &coin_runtime::launcher::Counters| {
        let rate = c.steps as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        let completion = 100.0 * c.succeeded as f64 / (c.finished as f64).max(1.0);
        let mut msg = format!("{rate:.0} steps/s, completion so far {completion:.1}%");
        if c.rejected > 0 {
            msg.push_str(&format!(", {} messages refused", c.rejected));
        }
        if c.waiting > 0 {
            msg.push_str(&format!(", {} episodes waiting for a module", c.waiting));
        }
        if c.interrupted > 0 {
            msg.push_str(&format!(", {} interrupted", c.interrupted));
        }
        bar.set_position(c.finished as u64);
        bar.set_message(msg.clone());
        if bar.is_hidden() && last_print.elapsed() > Duration::from_secs(2) {
            eprintln!("{}/{} episodes, {msg}", c.finished, c.total);
            last_print = Instant::now();
        }
    };
    let result = launch(&graph, &opts, &mut on_progress, &stop);
    bar.finish_and_clear();
    let r = result.with_context(|| format!("running graph '{}'", graph.name))?;
    if let Some(path) = &a.stats {
        write_stats(path, &r)?;
    }
    let lost: u64 = r.messages.values().map(|m| m.lost).sum();
    let received: u64 = r.messages.values().map(|m| m.received).sum();
    let [p50, _, p99, max, ..] = r.counters.latency_us;
    eprintln!(
        "{} steps in {:.1} s ({:.0} steps/s) through the process graph; step latency p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms; {received} messages, {lost} lost",
        r.steps,
        r.seconds,
        r.steps as f64 / r.seconds,
        p50 as f64 / 1e3,
        p99 as f64 / 1e3,
        max as f64 / 1e3
    );
    if !r.complete {
        eprintln!("stopped after {:.0} s with {} of {} episodes played (--for)", r.seconds, r.counters.finished, r.counters.total);
        return Ok(());
    }
    print!("{}", table(&r.report));
    eprintln!("{} episodes through the process graph", r.episodes.len());
    if let Some(path) = &a.episodes_out {
        let records: Vec<EpisodeRecord> = r
            .episodes
            .iter()
            .map(|e| EpisodeRecord { combo: e.combo as usize, episode: e.episode as u64, success: e.success, steps: e.steps as usize, actions: e.actions })
            .collect();
        write_episodes(path, &graph.combos, &records)?;
    }
    if let Some(path) = graph.json.as_ref().or(a.json.as_ref()) {
        std::fs::write(path, serde_json::to_string_pretty(&r.report)?).with_context(|| format!("writing {}", path.display()))?;
    }
    let unserved = r.episodes.iter().filter(|e| e.unserved).count();
    if unserved > 0 {
        anyhow::bail!(
            "{unserved} episodes were never served (counted as failed above): no module of their observation space was plugged in within {:?}",
            opts.unserved_timeout
        );
    }
    Ok(())
}

/// The accounting of a launch, as `--stats` writes it.
fn write_stats(path: &std::path::Path, r: &coin_runtime::launcher::LaunchReport) -> anyhow::Result<()> {
    let c = &r.counters;
    let messages: serde_json::Map<String, serde_json::Value> =
        r.messages.iter().map(|(k, m)| (k.clone(), serde_json::json!({"received": m.received, "lost": m.lost}))).collect();
    let stats = serde_json::json!({
        "complete": r.complete,
        "seconds": r.seconds,
        "steps": r.steps,
        "steps_per_s": r.steps as f64 / r.seconds.max(1e-9),
        "episodes_finished": c.finished,
        "episodes_total": c.total,
        "interrupted": c.interrupted,
        "resent": c.resent,
        "duplicates": c.duplicates,
        "rejected": c.rejected,
        "latency_us": {"p50": c.latency_us[0], "p90": c.latency_us[1], "p99": c.latency_us[2], "max": c.latency_us[3]},
        "restarts": r.restarts,
        "messages": messages,
        "memory_growth": coin_runtime::launcher::memory_growth(&r.memory),
        "memory": r.memory,
    });
    Ok(coin_modules::checkpoint::write_atomically(path, serde_json::to_string_pretty(&stats)?.as_bytes())?)
}
