//! Hot-plug's costs, on a running graph of a small agent:
//!
//! - the time from a perception process's start to its registration and to the first step of
//!   its space's environments;
//! - the gradient round trip of a batch through the graph's services (forward, heads,
//!   vector–Jacobian product) beside the same chain in process (`LocalRest`, the same frozen
//!   modules): the ratio is what serving the trainer from other processes costs (run it with
//!   `RAYON_NUM_THREADS=1` for an in-process chain with one compute thread, as each of the
//!   graph's processes has; both are measured while the graph plays);
//! - the other environments' steps per second while a trainer (`coin plug train`) uses the
//!   services, beside the same graph without one.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::bail;
use candle_core::Device;
use clap::Args;
use coin_env::ObservationSpace;
use coin_modules::batch::BatchEncoder;
use coin_modules::checkpoint::RunDir;
use coin_modules::data::SampleSet;
use coin_modules::plug::{LocalRest, loss_grad};
use coin_modules::train::RunManifest;
use coin_runtime::plug::Remote;
use serde_json::json;

#[derive(Args)]
pub struct HotplugArgs {
    /// Plugs (remove, then plug again) timed.
    #[arg(long, default_value_t = 5)]
    plugs: usize,
    /// Batch sizes of the gradient round trip.
    #[arg(long, value_delimiter = ',', default_value = "32,256")]
    batch: Vec<usize>,
    /// Round trips per batch size.
    #[arg(long, default_value_t = 30)]
    trips: usize,
    /// Seconds of each step-rate window.
    #[arg(long, default_value_t = 15.0)]
    window: f64,
    /// Write the results as JSON here too.
    #[arg(long)]
    json: Option<PathBuf>,
}

const SERVED: &str = "grid:cardinals:bring_shape,text:cardinals:pickup_n";
const PLUGGED: &str = "list:cardinals:go_to";

fn coin_ok(coin: &Path, args: &[&str]) -> anyhow::Result<()> {
    let out = Command::new(coin).args(args).output()?;
    if !out.status.success() {
        bail!("coin {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Steps per second of the spaces other than list over `window`.
fn step_rate(remote: &Remote, window: Duration) -> anyhow::Result<f64> {
    let others = |p: &coin_runtime::schema::Progress| p.steps - p.steps_by_space[ObservationSpace::List.index()] as u64;
    let first = wait_progress(remote)?;
    let t0 = Instant::now();
    std::thread::sleep(window);
    let last = wait_progress(remote)?;
    Ok((others(&last) - others(&first)) as f64 / t0.elapsed().as_secs_f64())
}

fn wait_progress(remote: &Remote) -> anyhow::Result<coin_runtime::schema::Progress> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(p) = remote.progress()? {
            return Ok(p);
        }
        if Instant::now() > deadline {
            bail!("no progress from the env worker");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn run(a: HotplugArgs) -> anyhow::Result<()> {
    coin_runtime::transport::quiet_iceoryx2();
    let coin = coin_testkit::find_coin_binary()?;
    let dir = tempfile::tempdir()?;
    let p = |n: &str| dir.path().join(n).display().to_string();
    let all = format!("{SERVED},{PLUGGED}");
    coin_ok(&coin, &["data", "gen", "--combos", &all, "--episodes", "40", "--out", &p("data")])?;
    coin_ok(&coin, &["train", "--combos", &all, "--preset", "tiny", "--epochs", "1", "--data", &p("data"), "--out", &p("run")])?;
    let run = dir.path().join("run");

    // A graph that plays untrained combinations (every episode its full length) until stopped.
    let graph_name = format!("bench-hotplug-{}", std::process::id());
    let combos = coin_env::parse_spec(&all)?;
    let graph = coin_runtime::graph::Graph::unplugged(&graph_name, &run, combos, 100_000, 64, &[ObservationSpace::List]).map_err(|e| anyhow::anyhow!(e))?;
    let opts = coin_runtime::launcher::LaunchOptions {
        unserved_timeout: Duration::from_secs(3600),
        ..coin_runtime::launcher::LaunchOptions::new(coin.clone(), "cpu")
    };
    let stop = Arc::new(AtomicBool::new(false));
    let launcher = {
        let stop = stop.clone();
        std::thread::spawn(move || coin_runtime::launcher::launch(&graph, &opts, &mut |_| {}, &stop))
    };
    let result = measure(&a, &coin, &run, dir.path(), &graph_name);
    stop.store(true, Ordering::Relaxed);
    let _ = launcher.join();
    let results = result?;
    println!("{}", serde_json::to_string(&results)?);
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&results)?)?;
    }
    Ok(())
}

fn measure(a: &HotplugArgs, coin: &Path, run: &Path, dir: &Path, graph: &str) -> anyhow::Result<serde_json::Value> {
    let mut remote = Remote::connect(graph, Duration::from_secs(60))?;
    let list = ObservationSpace::List;

    // 1. Start to registration and to the first step, plugging in again each time.
    let (mut to_plugged, mut to_step) = (Vec::new(), Vec::new());
    for k in 0..a.plugs {
        if k > 0 {
            remote.remove(list)?;
            std::thread::sleep(Duration::from_millis(500));
        }
        let before = wait_progress(&remote)?.steps_by_space[list.index()];
        let t0 = Instant::now();
        remote.plug(coin, list, run, "cpu", &dir.join(format!("plug-{k}.log")), Duration::from_secs(60))?;
        to_plugged.push(t0.elapsed().as_secs_f64() * 1e3);
        loop {
            let p = wait_progress(&remote)?;
            if p.steps_by_space[list.index()] > before {
                break;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                bail!("no list step within a minute of the plug");
            }
        }
        to_step.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let (plugged_ms, first_step_ms) = (median(to_plugged), median(to_step));
    println!("plug: process start to registered {plugged_ms:.0} ms, to the first served step {first_step_ms:.0} ms (median of {})", a.plugs);

    // 2. The gradient round trip of a batch, beside the same chain in process.
    let rd = RunDir(run.to_path_buf());
    let m = RunManifest::read(&rd)?;
    let modules = m.modules(&rd)?;
    let mc = &m.config.model;
    let (controller, _) = coin_modules::model::load_controller(&modules.module("controller", None), &Device::Cpu, true, mc, 0)?;
    let mut heads = std::collections::BTreeMap::new();
    let (head, _) = coin_modules::model::load_action_head(&modules.module("action_head", Some("cardinals")), &Device::Cpu, true)?;
    heads.insert(coin_env::ActionSpace::Cardinals, head);
    let (module, _) = coin_modules::model::load_perception(&modules.module("perception", Some("list")), &Device::Cpu, true)?;
    let encoder = BatchEncoder::new(coin_modules::CoinTokenizer::from_file(&rd.tokenizer())?, mc.image_size)?;
    let set = SampleSet::load(&coin_env::dataset::Dataset::open(&dir.join("data"))?, &[PLUGGED.parse()?], &encoder)?;
    let mut grad_rows = Vec::new();
    for &b in &a.batch {
        let items: Vec<_> = (0..b).map(|i| set.item(i % set.samples.len())).collect();
        let batch = encoder.encode(&items)?;
        let obs = module.observe(&batch.groups[0].1, &Device::Cpu, mc.pointer)?;
        let mut local = LocalRest { controller: &controller, heads: &heads };
        let time = |rest: &mut dyn coin_modules::plug::FrozenRest| -> anyhow::Result<f64> {
            loss_grad(rest, &obs, &batch, mc.pointer_loss)?;
            let mut t = Vec::new();
            for _ in 0..a.trips {
                let t0 = Instant::now();
                loss_grad(rest, &obs, &batch, mc.pointer_loss)?;
                t.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            Ok(median(t))
        };
        let (services, in_process) = (time(&mut remote)?, time(&mut local)?);
        println!("gradient round trip, batch {b:>4}: services {services:7.2} ms, in process {in_process:7.2} ms, ratio {:.2}", services / in_process);
        let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
        grad_rows
            .push(json!({"batch": b, "services_ms": services, "in_process_ms": in_process, "ratio": services / in_process, "in_process_threads": threads}));
    }

    // 3. The other spaces' steps per second without and with a trainer on the services.
    remote.remove(list)?;
    let window = Duration::try_from_secs_f64(a.window)?;
    let without = step_rate(&remote, window)?;
    let mut trainer = Command::new(coin)
        .args(["plug", "train", "--space", "list", "--graph", graph, "--epochs", "1000", "--no-plug", "--data"])
        .arg(dir.join("data"))
        .arg("--out")
        .arg(dir.join("trainer"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .env("RAYON_NUM_THREADS", "1")
        .spawn()?;
    // Past its start (the dataset, the first requests).
    std::thread::sleep(Duration::from_secs(3));
    let with = step_rate(&remote, window);
    let _ = trainer.kill();
    let _ = trainer.wait();
    let with = with?;
    println!("other environments: {without:.0} steps/s without a trainer, {with:.0} with one, ratio {:.2}", with / without);
    Ok(json!({
        "plug": {"start_to_registered_ms": plugged_ms, "start_to_first_step_ms": first_step_ms, "plugs": a.plugs},
        "gradient_round_trip": grad_rows,
        "other_envs": {"without_trainer_steps_per_s": without, "with_trainer_steps_per_s": with, "ratio": with / without, "window_s": a.window},
    }))
}
