//! The training benchmark: the COIN model of a preset trained on mixed batches of all 240
//! combinations, forward / backward / optimizer milliseconds per step and samples per second
//! for batch sizes 8, 64 and 256; the agent's batched greedy inference at 1, 8, 64 and 256
//! environments; the batch encoder's throughput; and, in the same run, the same model, batches
//! and steps in PyTorch (`bench/torch_coin.py`, PyTorch installed into `bench/.venv-torch` from
//! PyPI), with the ratios (ours / PyTorch in samples or steps per second).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::{Device, Tensor};
use clap::Args;
use coin_env::dataset::expert_episode;
use coin_env::{ActionSpace, Combination, ObservationSpace, Split};
use coin_modules::batch::{Batch, BatchEncoder};
use coin_modules::data::SampleSet;
use coin_modules::model::{CoinModel, Learning, Source};
use coin_modules::optim::AdamW;
use coin_modules::perception::ObsInput;
use coin_modules::{CoinTokenizer, Preset};
use serde_json::{Value, json};

/// Environment counts of the inference measurement.
const INFERENCE_ENVS: [usize; 4] = [1, 8, 64, 256];

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long, default_value = "cpu")]
    preset: Preset,
    /// Batch sizes to measure.
    #[arg(long, value_delimiter = ',', default_value = "8,64,256")]
    batches: Vec<usize>,
    /// Timed steps per batch size (after two warm-up steps).
    #[arg(long, default_value_t = 6)]
    steps: usize,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Skip PyTorch.
    #[arg(long)]
    no_peer: bool,
    /// Rounds of ours then PyTorch's; the figures are medians over them.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    v[v.len() / 2]
}

/// Writes a batch's buffers as safetensors for the PyTorch peer.
fn export(batch: &Batch, path: &Path) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let mut t: Vec<(String, Tensor)> = Vec::new();
    for (k, (space, input)) in batch.groups.iter().enumerate() {
        let p = format!("g{k}.{space}");
        match input {
            ObsInput::Tokens { ids, mask, n, t: len, .. } => {
                t.push((format!("{p}.ids"), Tensor::from_slice(ids, (*n, *len), &dev)?));
                t.push((format!("{p}.mask"), Tensor::from_slice(mask, (*n, *len), &dev)?));
            }
            ObsInput::Grid { cells, inventory } => {
                let n = inventory.len();
                t.push((format!("{p}.cells"), Tensor::from_slice(cells, (n, 13, 7, 7), &dev)?));
                t.push((format!("{p}.inv"), Tensor::from_slice(&inventory.rows, (n, 4, 8), &dev)?));
                t.push((format!("{p}.inv_mask"), Tensor::from_slice(&inventory.mask, (n, 4), &dev)?));
            }
            ObsInput::List { rows, mask, inventory } => {
                let n = inventory.len();
                t.push((format!("{p}.rows"), Tensor::from_slice(rows, (n, 5, 28), &dev)?));
                t.push((format!("{p}.mask"), Tensor::from_slice(mask, (n, 5), &dev)?));
                t.push((format!("{p}.inv"), Tensor::from_slice(&inventory.rows, (n, 4, 8), &dev)?));
                t.push((format!("{p}.inv_mask"), Tensor::from_slice(&inventory.mask, (n, 4), &dev)?));
            }
            ObsInput::Image { pixels, size, inventory } => {
                let n = inventory.len();
                let px: Vec<f32> = pixels.iter().map(|&p| p as f32).collect();
                t.push((format!("{p}.pixels"), Tensor::from_vec(px, (n, 3, *size, *size), &dev)?));
                t.push((format!("{p}.inv"), Tensor::from_slice(&inventory.rows, (n, 4, 8), &dev)?));
                t.push((format!("{p}.inv_mask"), Tensor::from_slice(&inventory.mask, (n, 4), &dev)?));
            }
        }
    }
    let rows = batch.rows();
    t.push(("prompt.ids".into(), Tensor::from_slice(&batch.prompts.ids, (rows, batch.prompts.width), &dev)?));
    let lens: Vec<u32> = batch.prompts.lens.iter().map(|&l| l as u32).collect();
    t.push(("prompt.lens".into(), Tensor::from_vec(lens, rows, &dev)?));
    let acts: Vec<u32> = batch.action_spaces.iter().map(|a| a.index() as u32).collect();
    t.push(("action_space".into(), Tensor::from_vec(acts, rows, &dev)?));
    t.push(("targets".into(), Tensor::from_slice(&batch.targets, rows, &dev)?));
    let map: std::collections::HashMap<String, Tensor> = t.into_iter().collect();
    coin_modules::checkpoint::write_safetensors(&map, path)?;
    Ok(())
}

fn peer(dir: &Path, config: &Value, batches: &[usize], steps: usize) -> anyhow::Result<Value> {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = here.join(".venv-torch");
    let python = venv.join("bin/python");
    if !python.exists() {
        eprintln!("setting up {} with PyTorch from PyPI (large download)...", venv.display());
        let ok = Command::new("python3").args(["-m", "venv"]).arg(&venv).status().context("python3 -m venv")?;
        if !ok.success() {
            bail!("python3 -m venv failed");
        }
    }
    let has = Command::new(&python).args(["-c", "import torch, numpy"]).output().map(|o| o.status.success()).unwrap_or(false);
    if !has {
        let ok = Command::new(venv.join("bin/pip")).args(["install", "-q", "torch", "numpy"]).status().context("pip")?;
        if !ok.success() {
            bail!("pip install torch numpy failed");
        }
    }
    std::fs::write(dir.join("config.json"), config.to_string())?;
    let out = Command::new(&python)
        .arg(here.join("torch_coin.py"))
        .arg(dir)
        .arg(batches.iter().map(|b| b.to_string()).collect::<Vec<_>>().join(","))
        .arg(steps.to_string())
        .arg(INFERENCE_ENVS.map(|e| e.to_string()).join(","))
        .env("OMP_NUM_THREADS", "2")
        .output()
        .context("running the PyTorch benchmark")?;
    if !out.status.success() {
        bail!("the PyTorch benchmark failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let tokenizer = CoinTokenizer::train_world()?;
    let mut cfg = args.preset.config(tokenizer.vocab_size());
    // The PyTorch model is the paper's: no pointer (nor the training-only decoders, whose
    // targets these batches do not carry).
    (cfg.model.pointer, cfg.model.pointer_loss) = (false, 0.0);
    let encoder = BatchEncoder::new(tokenizer, cfg.model.image_size)?;
    // Mixed batches: two expert episodes of each of the 240 combinations.
    let records: Vec<_> = Combination::all().flat_map(|c| (0..2).map(move |i| expert_episode(c, Split::Train, i))).collect();
    let set = SampleSet::from_records(&records, &encoder)?;
    let order = coin_modules::train::epoch_batches(&(0..set.samples.len()).collect::<Vec<_>>(), 1, 7, 1);
    let order: Vec<usize> = order.into_iter().flatten().collect();
    let obs: BTreeSet<ObservationSpace> = ObservationSpace::ALL.iter().copied().collect();
    let acts: BTreeSet<ActionSpace> = ActionSpace::ALL.iter().copied().collect();
    let tmp = tempfile::tempdir()?;

    // The batches, encoded once and written for the PyTorch side.
    let mut training = Vec::new();
    for &bs in &args.batches {
        let n = args.steps + 2;
        let t = Instant::now();
        let batches: Vec<Batch> = (0..n)
            .map(|k| {
                let items: Vec<_> = (0..bs).map(|i| set.item(order[(k * bs + i) % order.len()])).collect();
                encoder.encode(&items)
            })
            .collect::<Result<_, _>>()?;
        let encode_ms = ms(t) / n as f64;
        let dir = tmp.path().join(format!("b{bs}"));
        std::fs::create_dir_all(&dir)?;
        for (k, b) in batches.iter().enumerate() {
            export(b, &dir.join(format!("batch{k}.safetensors")))?;
        }
        training.push((bs, batches, encode_ms));
    }
    let mut inference = Vec::new();
    for &envs in &INFERENCE_ENVS {
        let items: Vec<_> = (0..envs).map(|i| set.item(order[i % order.len()])).collect();
        let b = encoder.encode(&items)?;
        export(&b, &tmp.path().join(format!("inf{envs}.safetensors")))?;
        inference.push((envs, b));
    }
    let config = serde_json::to_value(&cfg)?;

    // Rounds of ours then PyTorch's, so that a slow spell of the machine hits both sides alike;
    // every figure is the median over the rounds.
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    let mut torch_error = None;
    for round in 0..args.rounds {
        eprintln!("round {} of {}", round + 1, args.rounds);
        ours.push(measure(&cfg, &obs, &acts, &training, &inference)?);
        if !args.no_peer && torch_error.is_none() {
            match peer(tmp.path(), &config, &args.batches, args.steps) {
                Ok(p) => theirs.push(p),
                Err(e) => {
                    eprintln!("PyTorch skipped: {e:#}");
                    torch_error = Some(format!("{e:#}"));
                }
            }
        }
    }
    let rows: Vec<Value> = args
        .batches
        .iter()
        .map(|&bs| {
            let pick = |runs: &[Value], field: &str| {
                let row = |r: &Value| r["batches"].as_array().and_then(|a| a.iter().find(|x| x["batch"].as_u64() == Some(bs as u64))).cloned();
                let values: Vec<f64> = runs.iter().filter_map(|r| row(r)?[field].as_f64()).collect();
                (!values.is_empty()).then(|| median(values))
            };
            let side = |runs: &[Value]| {
                let mut v = json!({});
                for f in ["samples_per_sec", "forward_ms", "backward_ms", "optimizer_ms", "encode_ms"] {
                    if let Some(x) = pick(runs, f) {
                        v[f] = json!(x);
                    }
                }
                v
            };
            let mut row = json!({"batch": bs, "ours": side(&ours)});
            if !theirs.is_empty() {
                row["torch"] = side(&theirs);
                row["ratio"] = json!(row["ours"]["samples_per_sec"].as_f64().unwrap_or(0.0) / row["torch"]["samples_per_sec"].as_f64().unwrap_or(f64::NAN));
            }
            row
        })
        .collect();
    let inference_rows: Vec<Value> = INFERENCE_ENVS
        .iter()
        .map(|&envs| {
            let ms_of = |runs: &[Value]| {
                let values: Vec<f64> = runs
                    .iter()
                    .filter_map(|r| r["inference"].as_array()?.iter().find(|x| x["environments"].as_u64() == Some(envs as u64))?["ms"].as_f64())
                    .collect();
                (!values.is_empty()).then(|| median(values))
            };
            let side = |m: f64| json!({"ms": m, "steps_per_sec": envs as f64 / (m / 1e3)});
            let mut row = json!({"environments": envs});
            if let Some(m) = ms_of(&ours) {
                row["ours"] = side(m);
            }
            if let (Some(a), Some(b)) = (ms_of(&ours), ms_of(&theirs)) {
                row["torch"] = side(b);
                row["ratio"] = json!(b / a);
            }
            row
        })
        .collect();
    let num = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    for r in &rows {
        let (o, t) = (&r["ours"], &r["torch"]);
        eprintln!(
            "batch {:>4}: ours {:7.1} samples/s (forward {:.1} ms, backward {:.1} ms, optimizer {:.1} ms); torch {:7.1} samples/s (forward {:.1} ms, backward {:.1} ms, optimizer {:.1} ms); ratio {:.2}",
            r["batch"],
            num(&o["samples_per_sec"]),
            num(&o["forward_ms"]),
            num(&o["backward_ms"]),
            num(&o["optimizer_ms"]),
            num(&t["samples_per_sec"]),
            num(&t["forward_ms"]),
            num(&t["backward_ms"]),
            num(&t["optimizer_ms"]),
            num(&r["ratio"]),
        );
    }
    for r in &inference_rows {
        let (o, t) = (num(&r["ours"]["ms"]), num(&r["torch"]["ms"]));
        eprintln!("inference {:>4} environments: ours {o:.2} ms, torch {t:.2} ms; ratio {:.2}", r["environments"], num(&r["ratio"]));
    }
    let parameters = CoinModel::build(&cfg, &obs, &acts, Source::Fresh, &Learning::none(), &Device::Cpu)?.parameter_count();
    let mut result = json!({"preset": args.preset.to_string(), "parameters": parameters, "rounds": args.rounds, "batches": rows, "inference": inference_rows});
    let mut machine = cpu_name();
    if let Some(first) = theirs.first() {
        result["torch_version"] = first["torch_version"].clone();
        let version = first["torch_version"].as_str().unwrap_or("?");
        machine += &format!(", PyTorch {} with 2 threads", version.split('+').next().unwrap_or(version));
    }
    result["machine"] = json!(machine);
    if let Some(e) = torch_error {
        result["torch_error"] = json!(e);
    }
    let text = serde_json::to_string_pretty(&result)?;
    println!("{text}");
    if let Some(p) = args.json {
        std::fs::write(&p, &text)?;
    }
    Ok(())
}

/// This machine's CPU as the results name it: cores, model and whether it has AVX-512 (which
/// PyTorch's kernels use and the `gemm` crate's do not), from /proc/cpuinfo.
fn cpu_name() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| info.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string());
    let model = field("model name").unwrap_or_else(|| "an unknown CPU".into());
    let avx512 = field("flags").is_some_and(|f| f.split_whitespace().any(|x| x == "avx512f"));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{cores} cores of {model}{}", if avx512 { " (AVX-512)" } else { "" })
}

/// One round of our side: a fresh model and optimizer per batch size trained on its batches
/// (two warm-up steps, then medians), and the greedy forward at each environment count.
fn measure(
    cfg: &coin_modules::config::RunConfig,
    obs: &BTreeSet<ObservationSpace>,
    acts: &BTreeSet<ActionSpace>,
    training: &[(usize, Vec<Batch>, f64)],
    inference: &[(usize, Batch)],
) -> anyhow::Result<Value> {
    let mut rows = Vec::new();
    for (bs, batches, encode_ms) in training {
        let model = CoinModel::build(cfg, obs, acts, Source::Fresh, &Learning::default(), &Device::Cpu)?;
        let mut opt = AdamW::new(model.trainable(), cfg.train.weight_decay)?;
        let (mut fwd, mut bwd, mut upd) = (vec![], vec![], vec![]);
        for (k, b) in batches.iter().enumerate() {
            let t0 = Instant::now();
            let (loss, _) = model.loss(b)?;
            let _ = loss.to_scalar::<f32>()?;
            let t1 = Instant::now();
            let grads = loss.backward()?;
            let t2 = Instant::now();
            let norm = opt.grad_norm(&grads)?;
            opt.update(&grads, 1e-3, if norm > 1.0 { 1.0 / norm } else { 1.0 })?;
            let t3 = Instant::now();
            if k >= 2 {
                fwd.push((t1 - t0).as_secs_f64() * 1e3);
                bwd.push((t2 - t1).as_secs_f64() * 1e3);
                upd.push((t3 - t2).as_secs_f64() * 1e3);
            }
        }
        if std::env::var("COIN_BENCH_PARTS").is_ok() {
            parts(&model, &batches[2])?;
        }
        let (f, b, u) = (median(fwd), median(bwd), median(upd));
        let sps = *bs as f64 / ((f + b + u) / 1e3);
        eprintln!("  ours batch {bs:>4}: forward {f:8.1} ms, backward {b:8.1} ms, optimizer {u:6.1} ms, {sps:8.1} samples/s");
        rows.push(json!({"batch": bs, "samples_per_sec": sps, "forward_ms": f, "backward_ms": b, "optimizer_ms": u, "encode_ms": encode_ms}));
    }
    // The whole agent's greedy forward (perception, controller, heads), no gradients; seven
    // runs, the first two warm-up, as the PyTorch side does.
    let frozen = CoinModel::build(cfg, obs, acts, Source::Fresh, &Learning::none(), &Device::Cpu)?;
    let mut inf = Vec::new();
    for (envs, b) in inference {
        let mut times = vec![];
        for k in 0..7 {
            let t = Instant::now();
            let _ = frozen.act(b)?;
            if k >= 2 {
                times.push(ms(t));
            }
        }
        inf.push(json!({"environments": envs, "ms": median(times)}));
    }
    Ok(json!({"batches": rows, "inference": inf}))
}

/// Forward and forward + backward milliseconds of each part on one batch, medians of five
/// (for finding the slow one; `COIN_BENCH_PARTS=1`).
pub fn parts(model: &CoinModel, batch: &Batch) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let time = |f: &dyn Fn() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let mut v = vec![];
        for _ in 0..5 {
            let t = Instant::now();
            f()?;
            v.push(ms(t));
        }
        Ok(median(v))
    };
    let mut outs = vec![];
    for (space, input) in &batch.groups {
        let m = &model.perception[space];
        let fwd = time(&|| Ok(m.observe(input, &dev, false)?.pooled.sum_all()?.to_scalar::<f32>().map(|_| ())?))?;
        let both = time(&|| Ok(m.observe(input, &dev, false)?.pooled.sum_all()?.backward().map(|_| ())?))?;
        eprintln!("  {space:<10} {:>4} rows: forward {fwd:6.2} ms, forward + backward {both:6.2} ms", input.len());
        outs.push(m.observe(input, &dev, false)?.pooled.detach());
    }
    let obs = candle_core::Var::from_tensor(&Tensor::cat(&outs, 0)?)?;
    let c = &model.controller;
    let fwd = time(&|| Ok(c.forward(obs.as_tensor(), &batch.prompts)?.sum_all()?.to_scalar::<f32>().map(|_| ())?))?;
    let both = time(&|| Ok(c.forward(obs.as_tensor(), &batch.prompts)?.sum_all()?.backward().map(|_| ())?))?;
    eprintln!("  controller {:>4} rows: forward {fwd:6.2} ms, forward + backward {both:6.2} ms (prompt width {})", batch.rows(), batch.prompts.width);
    Ok(())
}
