//! The learning benchmark, the ruler for every change to the model and its training: a fixed
//! probe (combinations, episodes, preset, hold-out) trained from scratch with several seeds,
//! each run measured the same way:
//! - validation loss per observation, action and instruction space after every epoch, and
//!   the training loss and gradient norm of every step (per module, per epoch);
//! - step accuracy on the validation split, samples/s, training seconds;
//! - completion per combination and space on evaluation seeds, seen and unseen;
//! - input dependence on validation states: how often the greedy action changes when the
//!   instruction is replaced by another of its space (same state), or the state by another
//!   of the same combination (same instruction), beside how often the expert's does, and how
//!   often the model still agrees with the expert on the swapped input.
//!
//! `coin-bench learn --probe goto3 --seeds 3 [--set model.token_order=obs_first --name of]`
//! writes one JSON (every run and the mean ± std over seeds) and a PNG of the curves. Runs
//! live under `target/learn/runs/PROBE/NAME/seed-K`: a finished one is reused, an interrupted
//! one resumed, so a long probe can be stopped and started again.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::Device;
use clap::Args;
use coin_env::dataset::{Dataset, DatasetSpec, generate};
use coin_env::spaces::random_split;
use coin_env::{ActionSpace, Combination, Combos, InstructionSpace, ObservationSpace, Split, expert_action};
use coin_experiments::plot::{self, FONT_FAMILY};
use coin_modules::batch::{BatchEncoder, Item};
use coin_modules::checkpoint::RunDir;
use coin_modules::data::SampleSet;
use coin_modules::eval::{ComboResult, EvalReport, Policy, evaluate};
use coin_modules::model::{CoinModel, Learning, Source};
use coin_modules::train::{Event, RunManifest, TrainSpec, train};
use coin_modules::{CoinTokenizer, Preset, RunConfig};
use plotters::prelude::*;
use rayon::prelude::*;
use serde_json::{Value, json};

#[derive(Args)]
pub struct LearnArgs {
    /// goto3, pick3, s24, cpu or full.
    #[arg(long)]
    probe: String,
    /// Seeds 0..K (of the weights and the batch order; the data and hold-out are the probe's).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// The first seed (so a probe can be extended with more seeds later).
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    /// JSON overriding the probe's run configuration (any subset of `controller`, `model`,
    /// `train`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// One override `PATH=JSON`, e.g. `train.learning_rate=1e-3` (repeatable; after --config).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    sets: Vec<String>,
    /// The variant's name: its runs' folder and its label in the results.
    #[arg(long, default_value = "baseline")]
    name: String,
    /// Where the results go (default `target/learn/PROBE-NAME.json`, the PNG beside it).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Root of the probes' datasets and runs.
    #[arg(long, default_value = "target/learn")]
    dir: PathBuf,
    /// Diagnosis only: train and play these combinations instead of the probe's (its preset,
    /// episodes and epochs kept).
    #[arg(long)]
    combos: Option<Combos>,
    /// Expert episodes per combination instead of the probe's (more distinct episodes; set
    /// `train.epochs` to keep the steps equal).
    #[arg(long)]
    episodes: Option<usize>,
    /// Validation states for the input-dependence measure.
    #[arg(long, default_value_t = 1024)]
    swap_rows: usize,
    /// The evaluation's policy: 0 plays the most likely action, T > 0 samples from
    /// softmax(logits / T) (as `coin eval --temperature`). A finished run is only evaluated again.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    temperature: f64,
}

#[derive(Args)]
pub struct TableArgs {
    /// Results of `coin-bench learn` (JSON), one row each.
    files: Vec<PathBuf>,
    /// Add each variant's change of completion against this variant of the same probe, seed by
    /// seed, over the seeds both have. On one build and thread count a seed fixes the data
    /// order and every weight the variant does not reshape, so this varies less than either
    /// mean; across builds or thread counts one seed's runs differ by about 0.03 on `cpu`.
    #[arg(long, value_name = "VARIANT")]
    against: Option<String>,
}

/// A markdown table of learning results: per variant the seeds' mean ± std and minimum.
pub fn table(a: TableArgs) -> anyhow::Result<()> {
    let rows = merged_by_variant(&a.files)?;
    let base = match &a.against {
        Some(name) => Some(rows.iter().find(|r| r["variant"] == name.as_str()).with_context(|| {
            format!(
                "--against {name}: no such variant in the files (they hold {})",
                rows.iter().map(|r| r["variant"].to_string()).collect::<Vec<_>>().join(", ")
            )
        })?),
        None => None,
    };
    let (extra_head, extra_rule) = match &a.against {
        Some(name) => (format!(" Δ seen, unseen against {name} (seeds) |"), "---|"),
        None => (String::new(), ""),
    };
    println!(
        "| probe | variant | seeds | validation loss | step accuracy | completion seen (min) | unseen | seen / unseen at the unseen's instructions | per combination | train s | samples/s |{extra_head}"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|{extra_rule}");
    for r in &rows {
        let s = &r["summary"];
        let ms = |v: &Value, digits: usize| match (v["mean"].as_f64(), v["std"].as_f64()) {
            (Some(m), Some(sd)) => format!("{m:.digits$} ± {sd:.digits$}"),
            _ => "–".into(),
        };
        let with_min = |v: &Value| match v["min"].as_f64() {
            Some(min) => format!("{} ({min:.2})", ms(v, 2)),
            None => "–".into(),
        };
        let per_combo: Vec<String> = s["completion_by_combo"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(c, v)| format!("{c} {:.2}/{:.2}", v["mean"].as_f64().unwrap_or(f64::NAN), v["min"].as_f64().unwrap_or(f64::NAN)))
            .collect();
        let per_combo = if per_combo.len() <= 4 { per_combo.join("; ") } else { format!("{} combinations", per_combo.len()) };
        let against = match base {
            Some(b) => match paired_change(r, b) {
                Some((seen, Some(unseen), n)) => format!(" {seen:+.3}, {unseen:+.3} ({n}) |"),
                Some((seen, None, n)) => format!(" {seen:+.3}, – ({n}) |"),
                None => " – |".into(),
            },
            None => String::new(),
        };
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} | {:.0} |{against}",
            r["probe"].as_str().unwrap_or("?"),
            r["variant"].as_str().unwrap_or("?"),
            s["seeds"].as_array().map_or(0, |v| v.len()),
            ms(&s["validation_loss"], 3),
            ms(&s["validation_accuracy"], 3),
            with_min(&s["completion_seen"]),
            with_min(&s["completion_unseen"]),
            at_unseen_instructions(r).map_or("–".into(), |(seen, unseen)| format!("{seen:.2} / {unseen:.2}")),
            per_combo,
            s["train_seconds"]["mean"].as_f64().unwrap_or(f64::NAN),
            s["samples_per_second"]["mean"].as_f64().unwrap_or(f64::NAN),
        );
    }
    Ok(())
}

/// The mean change of seen and unseen completion from `base` to `r`, seed by seed, over the
/// seeds both have, and how many those are; `None` for the base itself, another probe, or no
/// shared seed.
fn paired_change(r: &Value, base: &Value) -> Option<(f64, Option<f64>, usize)> {
    if r["probe"] != base["probe"] || r["variant"] == base["variant"] {
        return None;
    }
    // A probe that holds nothing out (goto3, pick3) has no unseen completion.
    let by_seed = |v: &Value| -> BTreeMap<u64, (f64, Option<f64>)> {
        v["runs"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|x| Some((x["seed"].as_u64()?, (x["completion"]["seen"].as_f64()?, x["completion"]["unseen"].as_f64()))))
            .collect()
    };
    let base = by_seed(base);
    let changes: Vec<(f64, Option<f64>)> =
        by_seed(r).into_iter().filter_map(|(seed, (s, u))| base.get(&seed).map(|&(bs, bu)| (s - bs, u.zip(bu).map(|(u, bu)| u - bu)))).collect();
    let n = changes.len();
    let mean = |xs: Vec<f64>| xs.iter().sum::<f64>() / xs.len() as f64;
    let unseen: Option<Vec<f64>> = changes.iter().map(|c| c.1).collect();
    (n > 0).then(|| (mean(changes.iter().map(|c| c.0).collect()), unseen.map(mean), n))
}

/// The results in `files`, those of one probe and variant (seeds run apart, `--first-seed`)
/// merged into one with every seed's runs and their summary, in the order first met.
fn merged_by_variant(files: &[PathBuf]) -> anyhow::Result<Vec<Value>> {
    let mut out: Vec<Value> = Vec::new();
    for f in files {
        let r: Value = serde_json::from_str(&std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?)
            .with_context(|| format!("{} is not JSON", f.display()))?;
        let key = |v: &Value| (v["probe"].clone(), v["variant"].clone());
        match out.iter_mut().find(|o| key(o) == key(&r)) {
            Some(o) => {
                let mut runs = o["runs"].as_array().cloned().unwrap_or_default();
                let seeds: BTreeSet<String> = runs.iter().map(|x| x["seed"].to_string()).collect();
                runs.extend(r["runs"].as_array().into_iter().flatten().filter(|x| !seeds.contains(&x["seed"].to_string())).cloned());
                o["summary"] = aggregate(&runs);
                o["runs"] = Value::Array(runs);
            }
            None => out.push(r),
        }
    }
    Ok(out)
}

/// [`EvalReport::at_unseen_instructions`] of the seeds' mean completion per combination (the
/// weights are the split's, so this is the mean over seeds too); files written before the
/// measure existed get it as well.
fn at_unseen_instructions(r: &Value) -> Option<(f64, f64)> {
    let trained: BTreeSet<&str> = r["trained_on"].as_array()?.iter().filter_map(|c| c.as_str()).collect();
    let combos = r["summary"]["completion_by_combo"]
        .as_object()?
        .iter()
        .map(|(c, v)| ComboResult {
            combo: c.clone(),
            seen: trained.contains(c.as_str()),
            episodes: 0,
            completion: v["mean"].as_f64().unwrap_or(0.0),
            mean_steps: None,
            looped: None,
        })
        .collect();
    EvalReport::new(combos).at_unseen_instructions()
}

/// A fixed set of combinations, data and budget.
struct Probe {
    name: &'static str,
    preset: Preset,
    /// Every combination played in evaluation.
    combos: Vec<Combination>,
    /// Those trained on (the rest are unseen).
    train: Vec<Combination>,
    episodes: usize,
    epochs: usize,
    eval_episodes: usize,
}

fn grid(obs: &[ObservationSpace], act: &[ActionSpace], instr: &[InstructionSpace]) -> Vec<Combination> {
    let mut out: Vec<Combination> = obs.iter().flat_map(|&o| act.iter().flat_map(move |&a| instr.iter().map(move |&i| Combination::new(o, a, i)))).collect();
    out.sort();
    out
}

impl Probe {
    fn named(name: &str) -> anyhow::Result<Probe> {
        use {ActionSpace as A, InstructionSpace as I, ObservationSpace as O};
        let everything = |name, preset, combos: Vec<Combination>, episodes, epochs, eval_episodes| Probe {
            name,
            preset,
            train: combos.clone(),
            combos,
            episodes,
            epochs,
            eval_episodes,
        };
        // A 75 % hold-out drawn once (seed 0) so every variant and seed meets the same one.
        let held_out = |name, combos: Vec<Combination>, min_per_space, eval_episodes, epochs| -> anyhow::Result<Probe> {
            let n = (0.75 * combos.len() as f64).round() as usize;
            let (train, _) = random_split(&combos, n, min_per_space, 0).context("the probe's split")?;
            Ok(Probe { name, preset: Preset::Cpu, combos, train, episodes: 200, epochs, eval_episodes })
        };
        Ok(match name {
            "goto3" => {
                let combos = ["grid:cardinals:go_to", "list:rotations:go_to", "symbol:cardinals:go_to"];
                let combos = combos.iter().map(|c| c.parse().expect("a valid combination")).collect();
                everything("goto3", Preset::Tiny, combos, 256, 12, 40)
            }
            // The object the instruction names, and nothing else: three spaces' PickupColor.
            "pick3" => {
                let combos = ["grid:cardinals:pickup_color", "list:cardinals:pickup_color", "symbol:cardinals:pickup_color"];
                let combos = combos.iter().map(|c| c.parse().expect("a valid combination")).collect();
                everything("pick3", Preset::Tiny, combos, 256, 12, 40)
            }
            "s24" => {
                let combos = grid(&[O::Grid, O::Text, O::TopView], &[A::Cardinals, A::Rotations], &[I::GoTo, I::PickupColor, I::BringShape, I::PickupInOrder]);
                everything("s24", Preset::Tiny, combos, 200, 6, 20)
            }
            // The sub-grid of `coin experiment --preset cpu`, its 25 % random hold-out.
            "cpu" => held_out("cpu", grid(O::ALL, &[A::Cardinals, A::MoveNw], &[I::GoTo, I::PickupColor, I::BringObject, I::PickupInOrder]), 1, 30, 6)?,
            // `coin data split --train-fraction 0.75 --seed 0` of all 240.
            "full" => held_out("full", Combination::all().collect(), 4, 20, 4)?,
            other => bail!("unknown probe '{other}'; expected goto3, pick3, s24, cpu or full"),
        })
    }

    fn config(&self, overrides: &Value, seed: u64) -> anyhow::Result<RunConfig> {
        let mut cfg = self.preset.config(0);
        // The probe's budget is its epochs.
        (cfg.train.epochs, cfg.train.min_steps) = (self.epochs, 0);
        let mut cfg = cfg.patched(overrides).map_err(|e| anyhow::anyhow!("the overrides: {e}"))?;
        cfg.train.seed = seed;
        Ok(cfg)
    }
}

/// `--config` then every `--set`, as one JSON patch.
fn overrides(a: &LearnArgs) -> anyhow::Result<Value> {
    let mut patch = match &a.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
            .with_context(|| format!("{} is not JSON", p.display()))?,
        None => json!({}),
    };
    for s in &a.sets {
        let (path, value) = s.split_once('=').with_context(|| format!("--set '{s}' is not PATH=VALUE"))?;
        // A bare word is a string (`--set model.token_order=prompt_first`).
        let value: Value = serde_json::from_str(value).unwrap_or_else(|_| Value::String(value.to_string()));
        let mut at = &mut patch;
        let keys: Vec<&str> = path.split('.').collect();
        for k in &keys[..keys.len() - 1] {
            at = at.as_object_mut().context("--set paths go through objects")?.entry(k.to_string()).or_insert(json!({}));
        }
        at.as_object_mut().context("--set paths go through objects")?.insert(keys[keys.len() - 1].to_string(), value);
    }
    Ok(patch)
}

pub fn run(a: LearnArgs) -> anyhow::Result<()> {
    let mut probe = Probe::named(&a.probe)?;
    if let Some(c) = &a.combos {
        if a.name == "baseline" {
            bail!("--combos changes the probe: name the variant with --name");
        }
        (probe.combos, probe.train) = (c.0.clone(), c.0.clone());
    }
    let patch = overrides(&a)?;
    let policy = Policy::with_temperature(a.temperature)?;
    if let Some(n) = a.episodes {
        probe.episodes = n;
    }
    let folder = match (&a.combos, a.episodes) {
        (Some(_), _) => format!("{}-{}", probe.name, a.name),
        (None, Some(n)) => format!("{}-e{n}", probe.name),
        (None, None) => probe.name.to_string(),
    };
    let data = a.dir.join("data").join(&folder);
    let spec = DatasetSpec { combos: probe.train.clone(), episodes: probe.episodes as u64, split: Split::Train };
    generate(&data, &spec, 0, &|_| {}, &AtomicBool::new(false)).with_context(|| format!("generating {}", data.display()))?;
    let mut runs = Vec::new();
    for seed in a.first_seed..a.first_seed + a.seeds {
        let cfg = probe.config(&patch, seed)?;
        // Runs sit under their data's folder, so other data never reuses them.
        let out = a.dir.join("runs").join(&folder).join(&a.name).join(format!("seed-{seed}"));
        eprintln!("{} / {} / seed {seed}: {}", probe.name, a.name, out.display());
        let r = run_one(&probe, &data, cfg, &out, a.swap_rows, policy)?;
        eprintln!("  {}", summary_line(&r));
        runs.push(r);
    }
    let result = json!({
        "benchmark": "learn",
        "probe": probe.name,
        "variant": a.name,
        "overrides": patch,
        "preset": probe.preset.to_string(),
        "combos": probe.combos.iter().map(|c| c.to_string()).collect::<Vec<_>>(),
        "trained_on": probe.train.iter().map(|c| c.to_string()).collect::<Vec<_>>(),
        "episodes_per_combo": probe.episodes,
        "eval_episodes": probe.eval_episodes,
        "summary": aggregate(&runs),
        "runs": runs,
    });
    let json_path = a.json.clone().unwrap_or_else(|| a.dir.join(format!("{}-{}.json", probe.name, a.name)));
    if let Some(parent) = json_path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    coin_modules::checkpoint::write_atomically(&json_path, serde_json::to_string_pretty(&result)?.as_bytes())?;
    let png = json_path.with_extension("png");
    plot(&result, &png)?;
    println!("{}", serde_json::to_string(&result["summary"])?);
    eprintln!("wrote {} and {}", json_path.display(), png.display());
    Ok(())
}

/// Trains (or reuses, or resumes) one seed's run and measures it.
fn run_one(probe: &Probe, data: &Path, cfg: RunConfig, out: &Path, swap_rows: usize, policy: Policy) -> anyhow::Result<Value> {
    let run = RunDir(out.to_path_buf());
    let mut spec = TrainSpec::new(data, &probe.train, cfg.clone(), out);
    // Every step's (loss, gradient norm), kept beside the run so a reused or resumed run
    // still draws its whole curve.
    let curve = out.join("steps.json");
    let mut steps: Vec<(f64, f64)> = match std::fs::read_to_string(&curve) {
        Ok(text) => serde_json::from_str(&text).with_context(|| format!("{} is not a step curve", curve.display()))?,
        Err(_) => Vec::new(),
    };
    if run.manifest().exists() {
        let m = RunManifest::read(&run)?;
        let mut theirs = m.config.clone();
        theirs.controller.vocab_size = 0;
        if theirs != cfg {
            bail!("{} holds a run of another configuration; give this variant another --name or remove it", out.display());
        }
        if m.dataset.manifest_sha256 != coin_modules::checkpoint::sha256_file(&data.join(coin_env::dataset::MANIFEST))? {
            bail!("{} holds a run trained on other data than {}; remove it", out.display(), data.display());
        }
        spec.resume = m.epochs_done < cfg.train.epochs;
        if !spec.resume {
            eprintln!("  reusing the finished run");
        }
    }
    if !run.manifest().exists() || spec.resume {
        let started = Instant::now();
        let mut last = Instant::now();
        let mut on_event = |e: Event| match e {
            // An interrupted epoch is trained again from its start.
            Event::Started { steps_per_epoch, first_epoch, .. } => steps.truncate((first_epoch - 1) * steps_per_epoch),
            Event::Step { epoch, step, loss, grad_norm, .. } => {
                steps.push((loss, grad_norm));
                if last.elapsed().as_secs_f64() > 10.0 {
                    last = Instant::now();
                    eprintln!("  epoch {epoch} step {step}: loss {loss:.3} ({:.0} s)", started.elapsed().as_secs_f64());
                }
            }
            Event::Dagger { epoch, episodes, samples, seconds } => {
                eprintln!("  DAgger before epoch {epoch}: {episodes} learner episodes, {samples} states ({seconds:.0} s)")
            }
            Event::Epoch(_) | Event::Budget(_) => {}
        };
        let trained = train(&spec, &mut on_event, stop());
        coin_modules::checkpoint::write_atomically(&curve, serde_json::to_string(&steps)?.as_bytes())?;
        trained?;
    }
    let m = RunManifest::read(&run)?;
    let (model, encoder) = load(&run, &m)?;
    let seen: BTreeSet<Combination> = probe.train.iter().copied().collect();
    let (report, _) = evaluate(&model, &encoder, &probe.combos, probe.eval_episodes, &seen, 256, policy, &mut |_, _| {}, &AtomicBool::new(false))?;
    let dataset = Dataset::open(data)?;
    // With the auxiliary losses' targets (the subgoals, for `subgoal_accuracy`).
    let encoder = encoder.for_losses_of(&m.config.model);
    let set = SampleSet::load_first(&dataset, &probe.train, &encoder, m.dataset.episodes_per_combo)?;
    let (_, val_idx) = set.split(m.config.train.validation, m.config.train.seed);
    let swaps = input_dependence(&model, &encoder, &set, &val_idx, swap_rows)?;
    let mistakes = crate::mistakes::of_agent(&model, &encoder, &probe.combos, probe.eval_episodes)?;
    let obs: BTreeSet<_> = m.observation_spaces.iter().copied().collect();
    let acts: BTreeSet<_> = m.action_spaces.iter().copied().collect();
    let fresh = CoinModel::build(&m.config, &obs, &acts, Source::Fresh, &Learning::none(), &Device::Cpu)?;
    let signal = json!({"initial": signal(&fresh, &encoder, &set, &val_idx)?, "trained": signal(&model, &encoder, &set, &val_idx)?});
    let subgoals = subgoal_accuracy(&model, &encoder, &set, &val_idx)?;
    let pointer = pointer_accuracy(&model, &encoder, &set, &val_idx)?;
    let inside = inspection(&model, &encoder, &set, &val_idx, swap_rows)?;
    let last = m.history.last().context("a finished run has epochs")?;
    Ok(json!({
        "seed": m.config.train.seed,
        "config": m.config,
        "temperature": policy.temperature(),
        "train_seconds": m.history.iter().map(|r| r.seconds).sum::<f64>(),
        "samples_per_second": m.history.iter().map(|r| r.samples_per_second).sum::<f64>() / m.history.len() as f64,
        "steps": steps.len(),
        "validation_loss": last.validation_loss,
        "validation_accuracy": last.validation_accuracy,
        "train_loss": last.train_loss,
        "completion": {"seen": report.seen, "unseen": report.unseen,
            "at_unseen_instructions": report.at_unseen_instructions().map(|(seen, unseen)| json!({"seen": seen, "unseen": unseen})),
            "by_combo": report.combos.iter().map(|c| (c.combo.clone(), c.completion)).collect::<BTreeMap<_, _>>(),
            // Failed episodes that came back to a state (a greedy agent then loops to the limit).
            "failed_looped": report.failures_looped().map(|(failed, looped)| json!({"failed": failed, "looped": looped})),
            "looped_by_combo": report.combos.iter().map(|c| (c.combo.clone(), c.looped)).collect::<BTreeMap<_, _>>(),
            "by_observation": report.by_observation, "by_action": report.by_action, "by_instruction": report.by_instruction},
        "input_dependence": swaps,
        // The greedy agent's first step off the expert's plan, per evaluation episode.
        "first_mistakes": mistakes,
        "signal": signal,
        "subgoal_accuracy": subgoals,
        // Per `obs:instruction`, the share of validation rows whose pointer points at a slot of
        // their subgoal cell (rows where no slot shows it left out).
        "pointer_accuracy": pointer,
        // Attention entropy and targets, dead MLP units, the adapters' pooling entropy.
        "inspection": inside,
        "history": m.history,
        // Thinned to 500 points (a run from before `steps.json` has only its later steps).
        "step_curve": thin(&steps, 500),
    }))
}

/// Set on Ctrl-C: training stops between steps, keeping the last complete epoch, and the
/// same command resumes it.
fn stop() -> &'static AtomicBool {
    static STOP: AtomicBool = AtomicBool::new(false);
    static HANDLER: std::sync::Once = std::sync::Once::new();
    HANDLER.call_once(|| {
        let _ = ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::Relaxed));
    });
    &STOP
}

fn load(run: &RunDir, m: &RunManifest) -> anyhow::Result<(CoinModel, BatchEncoder)> {
    let obs: BTreeSet<_> = m.observation_spaces.iter().copied().collect();
    let acts: BTreeSet<_> = m.action_spaces.iter().copied().collect();
    let dir = m.modules(run)?;
    let model = CoinModel::build(&m.config, &obs, &acts, Source::Run { dir: &dir, fill: false }, &Learning::none(), &Device::Cpu)?;
    let encoder = BatchEncoder::new(CoinTokenizer::from_file(&run.tokenizer())?, m.config.model.image_size)?;
    Ok((model, encoder))
}

/// Window means of `(loss, grad_norm)` down to at most `points` points: `[step, loss, norm]`.
fn thin(steps: &[(f64, f64)], points: usize) -> Vec<[f64; 3]> {
    let w = steps.len().div_ceil(points.max(1)).max(1);
    steps
        .chunks(w)
        .enumerate()
        .map(|(k, c)| {
            let n = c.len() as f64;
            [(k * w + c.len()) as f64, c.iter().map(|x| x.0).sum::<f64>() / n, c.iter().map(|x| x.1).sum::<f64>() / n]
        })
        .collect()
}

/// A deterministic pick among `n` for row `i` and try `t`.
fn pick(i: usize, t: usize, n: usize) -> usize {
    let mut x = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (t as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 29;
    (x.wrapping_mul(0x94d0_49bb_1331_11eb) >> 11) as usize % n.max(1)
}

/// [`CoinModel::inspect`] on up to `rows` validation rows, spread over the set, in one batch.
fn inspection(model: &CoinModel, encoder: &BatchEncoder, set: &SampleSet, val: &[usize], rows: usize) -> anyhow::Result<Value> {
    let stride = val.len().div_ceil(rows.max(1)).max(1);
    let items: Vec<Item> = val.iter().step_by(stride).map(|&i| set.item(i)).collect();
    let report = model.inspect(&encoder.encode(&items)?)?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let layers: Vec<String> = report
        .controller
        .iter()
        .map(|l| format!("entropy {:.2}, on obs {:.2}, dead {:.2}", mean(&l.query_entropy), mean(&l.to_observation), l.dead_units))
        .collect();
    println!(
        "  inside: queries by layer [{}]; adapter entropy {:?}",
        layers.join("; "),
        report.adapter_entropy.values().map(|e| (e * 100.0).round() / 100.0).collect::<Vec<_>>()
    );
    Ok(serde_json::to_value(report)?)
}

/// How often the greedy action changes when the instruction, or the state, of a validation
/// row is replaced by another row's (same instruction space; same combination), beside how
/// often the expert's action changes, and how often the model then still matches the expert.
fn input_dependence(model: &CoinModel, encoder: &BatchEncoder, set: &SampleSet, val: &[usize], rows: usize) -> anyhow::Result<Value> {
    let stride = val.len().div_ceil(rows.max(1)).max(1);
    let chosen: Vec<usize> = val.iter().step_by(stride).copied().collect();
    let by_instr: BTreeMap<InstructionSpace, Vec<usize>> = chosen.iter().fold(BTreeMap::new(), |mut m, &i| {
        m.entry(set.samples[i].combo.instruction).or_insert_with(Vec::new).push(i);
        m
    });
    let by_combo: BTreeMap<Combination, Vec<usize>> = chosen.iter().fold(BTreeMap::new(), |mut m, &i| {
        m.entry(set.samples[i].combo).or_insert_with(Vec::new).push(i);
        m
    });
    let act = |items: &[Item]| -> anyhow::Result<Vec<u8>> {
        let mut out = vec![0u8; items.len()];
        for (c, chunk) in items.chunks(256).enumerate() {
            let batch = encoder.encode(chunk)?;
            for (row, a) in model.act(&batch)?.into_iter().enumerate() {
                out[c * 256 + batch.order[row]] = a;
            }
        }
        Ok(out)
    };
    let base_items: Vec<Item> = chosen.iter().map(|&i| set.item(i)).collect();
    let base = act(&base_items)?;

    // (row, the row whose instruction or state it takes)
    let mut instr_pairs = Vec::new();
    let mut state_pairs = Vec::new();
    for (k, &i) in chosen.iter().enumerate() {
        let s = &set.samples[i];
        let same_space = &by_instr[&s.combo.instruction];
        if let Some(j) =
            (0..8).map(|t| same_space[pick(i, t, same_space.len())]).find(|&j| set.goals[set.samples[j].episode as usize] != set.goals[s.episode as usize])
        {
            instr_pairs.push((k, j));
        }
        let same_combo = &by_combo[&s.combo];
        if let Some(j) = (0..8).map(|t| same_combo[pick(i, t + 8, same_combo.len())]).find(|&j| set.samples[j].state != s.state) {
            state_pairs.push((k, j));
        }
    }
    let measure = |pairs: &[(usize, usize)], swap_instruction: bool| -> anyhow::Result<Value> {
        let items: Vec<Item> = pairs
            .iter()
            .map(|&(k, j)| {
                let (mine, other) = (set.item(chosen[k]), set.item(j));
                if swap_instruction { Item { instruction: other.instruction, ..mine } } else { Item { instruction: mine.instruction, ..other } }
            })
            .collect();
        let swapped = act(&items)?;
        // `model_changed` counts over every pair (as the earliest results did); the expert has a
        // label only where its plan exists, so the like-for-like pair of figures is
        // `model_changed_labelled` against `expert_changed`, both over the labelled pairs.
        let (mut model_changed, mut model_changed_labelled, mut expert_changed, mut agrees, mut labelled) = (0usize, 0usize, 0usize, 0usize, 0usize);
        // The expert on the swapped inputs, on every core: a goal whose objects the other
        // state lacks makes the search exhaust the state space.
        let experts: Vec<Option<u8>> = pairs
            .par_iter()
            .map(|&(k, j)| {
                let s = &set.samples[chosen[k]];
                let (state, goal) = if swap_instruction {
                    (&s.state, &set.goals[set.samples[j].episode as usize])
                } else {
                    (&set.samples[j].state, &set.goals[s.episode as usize])
                };
                expert_action(state, goal, s.combo.action)
            })
            .collect();
        for (n, &(k, _)) in pairs.iter().enumerate() {
            let s = &set.samples[chosen[k]];
            if swapped[n] != base[k] {
                model_changed += 1;
            }
            let expert_before = s.action;
            if let Some(e) = experts[n] {
                labelled += 1;
                model_changed_labelled += usize::from(swapped[n] != base[k]);
                if e != expert_before {
                    expert_changed += 1;
                }
                if e == swapped[n] {
                    agrees += 1;
                }
            }
        }
        let rate = |x: usize, n: usize| if n == 0 { Value::Null } else { json!(x as f64 / n as f64) };
        Ok(json!({
            "pairs": pairs.len(),
            "labelled": labelled,
            "model_changed": rate(model_changed, pairs.len()),
            "model_changed_labelled": rate(model_changed_labelled, labelled),
            "expert_changed": rate(expert_changed, labelled),
            "model_matches_expert": rate(agrees, labelled),
        }))
    };
    Ok(json!({
        "rows": chosen.len(),
        "instruction_swap": measure(&instr_pairs, true)?,
        "observation_swap": measure(&state_pairs, false)?,
    }))
}

/// Per observation space, how much of the perception module's output varies from one
/// observation to the next: the variance across rows over the mean square, before the
/// adapter (`encoder`, over positions that hold something), after it (`adapter`), and of the
/// controller's output that the action head reads (`action_embedding`, which varies with the
/// prompt too). Near 0, every row looks alike to the next module.
fn signal(model: &CoinModel, encoder: &BatchEncoder, set: &SampleSet, val: &[usize]) -> anyhow::Result<Value> {
    let mut out = serde_json::Map::new();
    for (space, module) in &model.perception {
        let rows: Vec<usize> = val.iter().copied().filter(|&i| set.samples[i].combo.obs == *space).take(256).collect();
        if rows.len() < 2 {
            continue;
        }
        let items: Vec<Item> = rows.iter().map(|&i| set.item(i)).collect();
        let batch = encoder.encode(&items)?;
        let input = &batch.groups[0].1;
        let (v, mask) = module.encode(input, &Device::Cpu)?;
        let (h, emb, _) = model.embed(&batch)?;
        out.insert(
            space.name().into(),
            json!({
                "encoder": between_fraction(&v, Some(&mask))?,
                "adapter": between_fraction(&h, None)?,
                "action_embedding": between_fraction(&emb, None)?,
            }),
        );
    }
    Ok(Value::Object(out))
}

/// Per instruction space, the share of validation rows (up to 256 per observation space)
/// whose subgoal cell (`coin_env::subgoal`: where the expert next picks, drops or says done)
/// the subgoal decoder names from the controller's output: whether the controller has found
/// the object the instruction names. Empty where the model has no subgoal decoder.
fn subgoal_accuracy(model: &CoinModel, encoder: &BatchEncoder, set: &SampleSet, val: &[usize]) -> anyhow::Result<BTreeMap<&'static str, f64>> {
    let mut counts = BTreeMap::<&str, (usize, usize)>::new();
    let Some(decoder) = &model.subgoal_decoder else { return Ok(BTreeMap::new()) };
    for space in model.perception.keys() {
        let rows: Vec<usize> = val.iter().copied().filter(|&i| set.samples[i].combo.obs == *space).take(256).collect();
        if rows.is_empty() {
            continue;
        }
        let items: Vec<Item> = rows.iter().map(|&i| set.item(i)).collect();
        let batch = encoder.encode(&items)?;
        let Some((with, cells)) = &batch.subgoals else { continue };
        // The action embeddings the decoder learned from: with a pointer's read, with FiLM.
        let named = decoder.logits(&model.embed(&batch)?.1)?.argmax(1)?.to_vec1::<u32>()?;
        for (&r, &cell) in with.iter().zip(cells) {
            let e = counts.entry(set.samples[rows[r]].combo.instruction.name()).or_default();
            e.0 += (named[r] == cell) as usize;
            e.1 += 1;
        }
    }
    Ok(counts.into_iter().map(|(k, (right, n))| (k, right as f64 / n as f64)).collect())
}

/// Per `obs:instruction`, the share of validation rows (up to 256 per observation space)
/// whose pointer's largest weight is on a slot that shows their subgoal cell (the pointer
/// loss's target, [`BatchEncoder::pointer_slots`]). Empty without a pointer.
fn pointer_accuracy(model: &CoinModel, encoder: &BatchEncoder, set: &SampleSet, val: &[usize]) -> anyhow::Result<BTreeMap<String, f64>> {
    let mut counts = BTreeMap::<String, (usize, usize)>::new();
    for space in model.perception.keys() {
        let rows: Vec<usize> = val.iter().copied().filter(|&i| set.samples[i].combo.obs == *space).take(256).collect();
        if rows.is_empty() {
            continue;
        }
        let items: Vec<Item> = rows.iter().map(|&i| set.item(i)).collect();
        let batch = encoder.encode(&items)?;
        let (Some(weights), Some((with, slots))) = (model.pointer_weights(&batch)?, &batch.pointer_targets) else { continue };
        let top = weights.argmax(1)?.to_vec1::<u32>()?;
        for (&r, targets) in with.iter().zip(slots) {
            let c = set.samples[rows[batch.order[r]]].combo;
            let e = counts.entry(format!("{}:{}", c.obs, c.instruction)).or_default();
            e.0 += targets.contains(&top[r]) as usize;
            e.1 += 1;
        }
    }
    Ok(counts.into_iter().map(|(k, (right, n))| (k, right as f64 / n as f64)).collect())
}

/// Of `x` `[n, t, d]`, the variance across the `n` rows over the mean square, summed over
/// positions and features; positions where `keep` `[n, t]` is 0 are left out.
fn between_fraction(x: &candle_core::Tensor, keep: Option<&candle_core::Tensor>) -> anyhow::Result<f64> {
    let (n, t, _) = x.dims3()?;
    let x = x.to_vec3::<f32>()?;
    let keep = match keep {
        Some(k) => k.to_vec2::<f32>()?,
        None => vec![vec![1.0; t]; n],
    };
    let (mut between, mut total) = (0f64, 0f64);
    for p in 0..t {
        let live: Vec<&[f32]> = (0..n).filter(|&r| keep[r][p] > 0.0).map(|r| x[r][p].as_slice()).collect();
        if live.len() < 2 {
            continue;
        }
        for c in 0..live[0].len() {
            let mean = live.iter().map(|v| v[c] as f64).sum::<f64>() / live.len() as f64;
            between += live.iter().map(|v| (v[c] as f64 - mean).powi(2)).sum::<f64>();
            total += live.iter().map(|v| (v[c] as f64).powi(2)).sum::<f64>();
        }
    }
    Ok(if total > 0.0 { between / total } else { 0.0 })
}

/// The share of a run's failed episodes that looped.
fn looped_share(r: &Value) -> Option<f64> {
    let f = &r["completion"]["failed_looped"];
    let failed = f["failed"].as_f64()?;
    (failed > 0.0).then(|| f["looped"].as_f64().unwrap_or(0.0) / failed)
}

/// Of the failed episodes, the share whose first wrong step heads for or picks an object other
/// than the one the expert goes for (`mistakes::heading`).
fn wrong_object_share(r: &Value) -> Option<f64> {
    let by_instruction = r["first_mistakes"]["failed"]["heading_by_instruction"].as_object()?;
    let (mut wrong, mut all) = (0u64, 0u64);
    for (heading, n) in by_instruction.values().filter_map(Value::as_object).flatten() {
        let n = n.as_u64().unwrap_or(0);
        all += n;
        wrong += if crate::mistakes::FOR_ANOTHER_OBJECT.contains(&heading.as_str()) { n } else { 0 };
    }
    (all > 0).then(|| wrong as f64 / all as f64)
}

/// The model's share of changed actions on the pairs the expert labels (like for like with
/// `expert_changed`); results from before that figure give their share over every pair.
fn swap_model_changed(swap: &Value) -> Value {
    match &swap["model_changed_labelled"] {
        Value::Null => swap["model_changed"].clone(),
        v => v.clone(),
    }
}

fn summary_line(r: &Value) -> String {
    let f = |v: &Value| v.as_f64().map_or("-".into(), |x| format!("{x:.3}"));
    format!(
        "validation loss {} acc {}, completion seen {} unseen {} (at the unseen's instructions {} / {}), {} of the failed episodes looped, {} first went for another object, instruction swap model {} / expert {}, {:.0} s ({:.0} samples/s)",
        f(&r["validation_loss"]),
        f(&r["validation_accuracy"]),
        f(&r["completion"]["seen"]),
        f(&r["completion"]["unseen"]),
        f(&r["completion"]["at_unseen_instructions"]["seen"]),
        f(&r["completion"]["at_unseen_instructions"]["unseen"]),
        f(&looped_share(r).into()),
        f(&wrong_object_share(r).into()),
        f(&swap_model_changed(&r["input_dependence"]["instruction_swap"])),
        f(&r["input_dependence"]["instruction_swap"]["expert_changed"]),
        r["train_seconds"].as_f64().unwrap_or(0.0),
        r["samples_per_second"].as_f64().unwrap_or(0.0),
    )
}

/// Mean, standard deviation, minimum and maximum over seeds of every scalar the runs share.
fn aggregate(runs: &[Value]) -> Value {
    let stat = |get: &dyn Fn(&Value) -> Option<f64>| -> Value {
        let v: Vec<f64> = runs.iter().filter_map(get).collect();
        if v.is_empty() {
            return Value::Null;
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        json!({"mean": mean, "std": std, "min": v.iter().copied().fold(f64::INFINITY, f64::min), "max": v.iter().copied().fold(f64::NEG_INFINITY, f64::max), "n": v.len()})
    };
    let at = |path: &'static [&'static str]| move |r: &Value| path.iter().fold(r, |v, k| &v[*k]).as_f64();
    let mut by_combo = serde_json::Map::new();
    if let Some(first) = runs.first() {
        for combo in first["completion"]["by_combo"].as_object().into_iter().flat_map(|m| m.keys()) {
            by_combo.insert(combo.clone(), stat(&|r: &Value| r["completion"]["by_combo"][combo].as_f64()));
        }
    }
    json!({
        "seeds": runs.iter().map(|r| r["seed"].clone()).collect::<Vec<_>>(),
        "validation_loss": stat(&at(&["validation_loss"])),
        "validation_accuracy": stat(&at(&["validation_accuracy"])),
        "completion_seen": stat(&at(&["completion", "seen"])),
        "completion_unseen": stat(&at(&["completion", "unseen"])),
        "completion_seen_at_unseen_instructions": stat(&at(&["completion", "at_unseen_instructions", "seen"])),
        "completion_unseen_at_unseen_instructions": stat(&at(&["completion", "at_unseen_instructions", "unseen"])),
        "completion_by_combo": by_combo,
        "failures_looped": stat(&looped_share),
        "failures_for_another_object": stat(&wrong_object_share),
        "instruction_swap_changed": stat(&at(&["input_dependence", "instruction_swap", "model_changed"])),
        "instruction_swap_changed_labelled": stat(&at(&["input_dependence", "instruction_swap", "model_changed_labelled"])),
        "instruction_swap_expert_changed": stat(&at(&["input_dependence", "instruction_swap", "expert_changed"])),
        "observation_swap_changed": stat(&at(&["input_dependence", "observation_swap", "model_changed"])),
        "observation_swap_changed_labelled": stat(&at(&["input_dependence", "observation_swap", "model_changed_labelled"])),
        "observation_swap_expert_changed": stat(&at(&["input_dependence", "observation_swap", "expert_changed"])),
        "train_seconds": stat(&at(&["train_seconds"])),
        "samples_per_second": stat(&at(&["samples_per_second"])),
        // The last layer's action queries, means over heads; the most dead units of any layer.
        "last_layer_query_entropy": stat(&|r: &Value| last_layer_mean(r, "query_entropy")),
        "last_layer_attention_on_observation": stat(&|r: &Value| last_layer_mean(r, "to_observation")),
        "dead_units": stat(&|r: &Value| r["inspection"]["controller"].as_array()?.iter().filter_map(|l| l["dead_units"].as_f64()).reduce(f64::max)),
        "adapter_entropy": stat(&|r: &Value| {
            let e: Vec<f64> = r["inspection"]["adapter_entropy"].as_object()?.values().filter_map(|v| v.as_f64()).collect();
            (!e.is_empty()).then(|| e.iter().sum::<f64>() / e.len() as f64)
        }),
    })
}

/// The mean over heads of a per-head figure of the controller's last layer ([`inspection`]).
fn last_layer_mean(r: &Value, key: &str) -> Option<f64> {
    let heads: Vec<f64> = r["inspection"]["controller"].as_array()?.last()?[key].as_array()?.iter().filter_map(|v| v.as_f64()).collect();
    (!heads.is_empty()).then(|| heads.iter().sum::<f64>() / heads.len() as f64)
}

/// Four panels: the training loss per step, the validation loss per observation space and
/// per instruction space over epochs, and each module's gradient norm over epochs; one line
/// style per seed, one color per space or module.
fn plot(result: &Value, path: &Path) -> anyhow::Result<()> {
    let runs = result["runs"].as_array().cloned().unwrap_or_default();
    plot::png(path, (1400, 900), |root| {
        let err = |e: &dyn std::fmt::Display| plot::error(path, e);
        let title = format!("learn {} / {} ({} seeds)", result["probe"].as_str().unwrap_or(""), result["variant"].as_str().unwrap_or(""), runs.len());
        let root = root.titled(&title, (FONT_FAMILY, 22)).map_err(|e| err(&e))?;
        let panels = root.split_evenly((2, 2));
        // (panel title, y label, log scale, series: (name, per run: points))
        type Series = Vec<(String, Vec<Vec<(f64, f64)>>)>;
        let epochs_of = |key: &str| -> Series {
            let mut names: BTreeSet<String> = BTreeSet::new();
            for r in &runs {
                for e in r["history"].as_array().into_iter().flatten() {
                    names.extend(e[key].as_object().into_iter().flat_map(|m| m.keys().cloned()));
                }
            }
            names
                .into_iter()
                .map(|n| {
                    let per_run = runs
                        .iter()
                        .map(|r| r["history"].as_array().into_iter().flatten().filter_map(|e| Some((e["epoch"].as_f64()?, e[key][&n].as_f64()?))).collect())
                        .collect();
                    (n, per_run)
                })
                .collect()
        };
        let step_loss: Series = vec![(
            "train loss".into(),
            runs.iter().map(|r| r["step_curve"].as_array().into_iter().flatten().filter_map(|p| Some((p[0].as_f64()?, p[1].as_f64()?))).collect()).collect(),
        )];
        let specs: [(&str, &str, &str, Series); 4] = [
            ("training loss per step (window means)", "step", "loss", step_loss),
            ("validation loss by observation space", "epoch", "loss", epochs_of("validation_by_observation")),
            ("validation loss by instruction space", "epoch", "loss", epochs_of("validation_by_instruction")),
            ("gradient norm by module (epoch mean)", "epoch", "norm", epochs_of("grad_norm_by_module")),
        ];
        for (area, (title, xl, yl, series)) in panels.iter().zip(specs) {
            let pts = || series.iter().flat_map(|(_, runs)| runs.iter().flatten());
            let xmax = pts().map(|p| p.0).fold(1.0f64, f64::max);
            let ymax = pts().map(|p| p.1).filter(|y| y.is_finite()).fold(1e-3f64, f64::max) * 1.05;
            let mut chart = ChartBuilder::on(area)
                .caption(title, (FONT_FAMILY, 16))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(50)
                .build_cartesian_2d(0.0..xmax, 0.0..ymax)
                .map_err(|e| err(&e))?;
            chart.configure_mesh().x_desc(xl).y_desc(yl).label_style((FONT_FAMILY, 12)).draw().map_err(|e| err(&e))?;
            for (k, (name, per_run)) in series.iter().enumerate() {
                let color = plot::PALETTE[k % plot::PALETTE.len()];
                for (s, points) in per_run.iter().enumerate() {
                    // The first seed is drawn thick and labelled; the others thin.
                    let style = color.stroke_width(if s == 0 { 2 } else { 1 });
                    let line = chart.draw_series(LineSeries::new(points.iter().copied(), style)).map_err(|e| err(&e))?;
                    if s == 0 {
                        line.label(name.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], color.stroke_width(2)));
                    }
                }
            }
            plot::legend(&mut chart, 11, path)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_of_one_variant_run_apart_are_tabled_as_one() {
        let tmp = tempfile::tempdir().unwrap();
        let write = |name: &str, variant: &str, seeds: &[(u64, f64)]| {
            let runs: Vec<Value> = seeds.iter().map(|&(seed, loss)| json!({"seed": seed, "validation_loss": loss})).collect();
            let path = tmp.path().join(name);
            std::fs::write(&path, json!({"probe": "cpu", "variant": variant, "runs": runs, "summary": aggregate(&runs)}).to_string()).unwrap();
            path
        };
        let files = [write("a.json", "v", &[(0, 0.1), (1, 0.3)]), write("b.json", "w", &[(0, 0.9)]), write("c.json", "v", &[(2, 0.2), (1, 0.3)])];
        let merged = merged_by_variant(&files).unwrap();
        assert_eq!(merged.len(), 2);
        let v = &merged[0]["summary"];
        assert_eq!(v["seeds"], json!([0, 1, 2]), "seed 1 once");
        assert!((v["validation_loss"]["mean"].as_f64().unwrap() - 0.2).abs() < 1e-12);
        assert_eq!(merged[1]["summary"]["seeds"], json!([0]));
    }

    #[test]
    fn a_variant_is_compared_with_the_base_seed_by_seed_over_the_seeds_both_have() {
        let result = |probe: &str, variant: &str, runs: &[(u64, f64, f64)]| {
            let runs: Vec<Value> = runs.iter().map(|&(seed, seen, unseen)| json!({"seed": seed, "completion": {"seen": seen, "unseen": unseen}})).collect();
            json!({"probe": probe, "variant": variant, "runs": runs})
        };
        let base = result("cpu", "defaults", &[(0, 0.60, 0.50), (1, 0.70, 0.40), (2, 0.65, 0.45)]);
        // Seed 3 has no partner and is left out; the base's seed 2 has none either.
        let variant = result("cpu", "v", &[(0, 0.62, 0.47), (1, 0.66, 0.44), (3, 0.99, 0.99)]);
        let (seen, unseen, n) = paired_change(&variant, &base).unwrap();
        assert_eq!(n, 2);
        assert!((seen - (0.02 - 0.04) / 2.0).abs() < 1e-12, "{seen}");
        let unseen = unseen.expect("both hold combinations out");
        assert!((unseen - (-0.03 + 0.04) / 2.0).abs() < 1e-12, "{unseen}");
        assert_eq!(paired_change(&base, &base), None, "the base against itself");
        assert_eq!(paired_change(&result("goto3", "v", &[(0, 0.5, 0.5)]), &base), None, "another probe");
        assert_eq!(paired_change(&result("cpu", "w", &[(7, 0.5, 0.5)]), &base), None, "no shared seed");
        // A probe that holds nothing out still compares its seen completion.
        let all_seen =
            |variant: &str, seen: f64| json!({"probe": "pick3", "variant": variant, "runs": [{"seed": 0, "completion": {"seen": seen, "unseen": null}}]});
        let (seen, unseen, n) = paired_change(&all_seen("v", 0.5), &all_seen("defaults", 0.2)).unwrap();
        assert_eq!((unseen, n), (None, 1));
        assert!((seen - 0.3).abs() < 1e-12, "{seen}");
    }

    /// `goto3` with the `tiny` preset's defaults, one seed, as `coin-bench learn --probe goto3
    /// --seeds 1` runs it: each combination completes at least what every one of seeds 0..4
    /// completed in `docs/results/learning/goto3-baseline.json` (two threads) and
    /// `goto3-defaults.json` (one thread), less a margin for another CPU's rounding (the same
    /// seed gives other weights where gemm picks other kernels, or blocks for another thread
    /// count).
    #[test]
    fn goto3_learns_its_three_combinations_with_the_tiny_defaults() {
        // Those ten runs completed at least 0.775, 0.10 and 0.90 (the paper's recipe: 0.35,
        // 0.00, 0.68); Rotations GoTo leaves its plateau by chance (docs/results/learning).
        const AT_LEAST: [(&str, f64); 3] = [("grid:cardinals:go_to", 0.7), ("list:rotations:go_to", 0.05), ("symbol:cardinals:go_to", 0.8)];
        let tmp = tempfile::tempdir().unwrap();
        let json = tmp.path().join("goto3.json");
        let args = LearnArgs {
            probe: "goto3".into(),
            seeds: 1,
            first_seed: 0,
            config: None,
            sets: Vec::new(),
            name: "baseline".into(),
            json: Some(json.clone()),
            dir: tmp.path().to_path_buf(),
            combos: None,
            episodes: None,
            swap_rows: 256,
            temperature: 0.0,
        };
        run(args).unwrap();
        let result: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let completion = &result["runs"][0]["completion"]["by_combo"];
        for (combo, floor) in AT_LEAST {
            let got = completion[combo].as_f64().unwrap_or_else(|| panic!("no completion of {combo} in {completion}"));
            assert!(got >= floor, "{combo} completed {got} of its evaluation episodes, below {floor} (every measured seed did better)");
        }
    }
}
