//! What a watcher costs the graph it watches: the same graph, run for a fixed time, with a
//! `coin watch` and its clients (50 event streams, one of them also fetching every frame the
//! page would, all at the watcher's nice 19) beside a run without, in paired rounds whose
//! order alternates. Per environment
//! count: steps/s with over without, step latency p99 of each, and messages lost.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::bail;
use clap::Args;
use coin_testkit::http::{Watcher, events, get, spawn_watcher};
use serde_json::{Value, json};

#[derive(Args)]
pub struct WatchArgs {
    /// Environment counts.
    #[arg(long, value_delimiter = ',', default_value = "64,256")]
    envs: Vec<usize>,
    /// Paired rounds per environment count (each a run with a watcher and one without).
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Seconds each run plays.
    #[arg(long, default_value_t = 15.0)]
    seconds: f64,
    /// Event-stream clients of the watcher.
    #[arg(long, default_value_t = 50)]
    clients: usize,
    /// Write the results as JSON here too.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Every observation space, one action space: as in `coin-bench graph`.
const SPEC: &str = "text:cardinals:go_to,symbol:cardinals:go_to,list:cardinals:go_to,grid:cardinals:go_to,top_view:cardinals:go_to,side_view:cardinals:go_to";

/// One timed run of the graph; its `--stats`.
fn play(coin: &Path, run: &Path, graph: &str, envs: usize, seconds: f64, stats: &Path) -> anyhow::Result<Value> {
    let out = Command::new(coin)
        .args(["launch", "--graph", graph, "--combos", SPEC, "--episodes", "100000", "--envs", &envs.to_string(), "--for", &seconds.to_string(), "--run"])
        .arg(run)
        .arg("--stats")
        .arg(stats)
        .output()?;
    if !out.status.success() {
        bail!("coin launch: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(serde_json::from_str(&std::fs::read_to_string(stats)?)?)
}

/// The watcher's clients, reading until `stop`: event streams, and the first of them fetches
/// the frames of every live episode on each tick, as the page does.
fn clients(addr: SocketAddr, n: usize, stop: &Arc<AtomicBool>) -> Vec<std::thread::JoinHandle<(usize, usize)>> {
    (0..n)
        .map(|k| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                // At the watcher's priority: they stand in for browsers, whose own cost is the
                // viewer's, not the watcher's.
                // SAFETY: setpriority and gettid have no memory-safety preconditions.
                unsafe {
                    libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19);
                }
                let (mut ticks, mut frames) = (0, 0);
                while !stop.load(Ordering::Relaxed) {
                    let _ = events(addr, "/events", Duration::from_secs(600), |e| {
                        ticks += 1;
                        if k == 0
                            && e.event == "tick"
                            && let Ok(v) = serde_json::from_str::<Value>(&e.data)
                        {
                            for l in v["live"].as_array().into_iter().flatten() {
                                for which in ["world", "agent"] {
                                    if let Some(p) = l[which].as_str()
                                        && get(addr, p).is_ok_and(|a| a.status == 200)
                                    {
                                        frames += 1;
                                    }
                                }
                            }
                        }
                        stop.load(Ordering::Relaxed)
                    });
                }
                (ticks, frames)
            })
        })
        .collect()
}

pub fn run(a: WatchArgs) -> anyhow::Result<()> {
    coin_runtime::transport::quiet_iceoryx2();
    let coin = coin_testkit::find_coin_binary()?;
    let dir = tempfile::tempdir()?;
    let run = crate::graph::bench_run(&coin, dir.path(), SPEC)?;
    let mut rows = Vec::new();
    for &envs in &a.envs {
        let graph = format!("bench-watch-{}-{envs}", std::process::id());
        let (mut with, mut without) = (Vec::new(), Vec::new());
        let (mut ticks, mut frames) = (0, 0);
        for round in 0..a.rounds {
            // ABBA: which goes first alternates, so a drift of the machine falls on both.
            for watched in if round % 2 == 0 { [false, true] } else { [true, false] } {
                let stats = dir.path().join("stats.json");
                if !watched {
                    without.push(play(&coin, &run, &graph, envs, a.seconds, &stats)?);
                    continue;
                }
                let w: Watcher = spawn_watcher(Command::new(&coin).args(["watch", "--graph", &graph]));
                let stop = Arc::new(AtomicBool::new(false));
                let readers = clients(w.addr, a.clients, &stop);
                with.push(play(&coin, &run, &graph, envs, a.seconds, &stats)?);
                stop.store(true, Ordering::Relaxed);
                // The streams end with the watcher.
                if !w.stop() {
                    bail!("the watcher did not end cleanly");
                }
                for r in readers {
                    let (t, f) = r.join().map_err(|_| anyhow::anyhow!("a client panicked"))?;
                    ticks += t;
                    frames += f;
                }
            }
            let (w, o) = (with.last().expect("a run"), without.last().expect("a run"));
            eprintln!(
                "envs {envs} round {}: {:.0} steps/s watched, {:.0} not",
                round + 1,
                w["steps_per_s"].as_f64().unwrap_or(0.0),
                o["steps_per_s"].as_f64().unwrap_or(0.0)
            );
        }
        let mean = |v: &[Value], f: &dyn Fn(&Value) -> f64| v.iter().map(f).sum::<f64>() / v.len().max(1) as f64;
        let rate = |s: &Value| s["steps_per_s"].as_f64().unwrap_or(0.0);
        let p99 = |s: &Value| s["latency_us"]["p99"].as_f64().unwrap_or(0.0);
        let lost = |s: &Value| s["messages"].as_object().map_or(0.0, |m| m.values().map(|c| c["lost"].as_f64().unwrap_or(0.0)).sum());
        let ratios: Vec<f64> = with.iter().zip(&without).map(|(w, o)| rate(w) / rate(o)).collect();
        let row = json!({
            "envs": envs,
            "rounds": a.rounds,
            "seconds": a.seconds,
            "clients": a.clients,
            "steps_per_s_watched": mean(&with, &rate),
            "steps_per_s_unwatched": mean(&without, &rate),
            "ratio": mean(&with, &rate) / mean(&without, &rate),
            "ratio_by_round": ratios,
            "p99_us_watched": mean(&with, &p99),
            "p99_us_unwatched": mean(&without, &p99),
            "lost_watched": mean(&with, &lost) * with.len() as f64,
            "lost_unwatched": mean(&without, &lost) * without.len() as f64,
            "events_read": ticks,
            "frames_fetched": frames,
        });
        println!(
            "envs {envs:>4}: watched {:.0} steps/s, unwatched {:.0}, ratio {:.3}; p99 {:.2} ms against {:.2} ms; lost {} and {}; {ticks} events and {frames} frames read",
            row["steps_per_s_watched"].as_f64().unwrap_or(0.0),
            row["steps_per_s_unwatched"].as_f64().unwrap_or(0.0),
            row["ratio"].as_f64().unwrap_or(0.0),
            row["p99_us_watched"].as_f64().unwrap_or(0.0) / 1e3,
            row["p99_us_unwatched"].as_f64().unwrap_or(0.0) / 1e3,
            row["lost_watched"],
            row["lost_unwatched"],
        );
        rows.push(row);
    }
    let results = json!({ "watch": rows });
    println!("{}", serde_json::to_string(&results)?);
    if let Some(p) = a.json {
        std::fs::write(&p, serde_json::to_string_pretty(&results)?)?;
    }
    Ok(())
}
