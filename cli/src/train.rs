//! `coin train` and `coin eval` (of a trained agent, or of a program: see [`crate::icl`]).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use coin_modules::checkpoint::RunDir;
use coin_modules::eval::{EpisodeRecord, EvalReport, Policy, evaluate, table, write_episodes};
use coin_modules::model::{CoinModel, Learning, Part, Source};
use coin_modules::train::{Event, RunManifest, TrainSpec, train};
use coin_modules::{CoinTokenizer, Preset};
use indicatif::{ProgressBar, ProgressStyle};

use coin_env::Combos;

use crate::UsageError;

#[derive(Args)]
pub struct TrainArgs {
    /// Dataset folder (from `coin data gen`).
    #[arg(long)]
    data: PathBuf,
    /// Combinations to train on: `all`, or a comma list of OBS:ACT:INSTR with * wildcards.
    #[arg(long)]
    combos: Option<Combos>,
    /// Only the first N episodes of each combination (all by default).
    #[arg(long)]
    episodes: Option<usize>,
    #[arg(long)]
    preset: Option<Preset>,
    /// JSON overriding any of the preset's `controller`, `model` and `train` settings.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run folder to write.
    #[arg(long)]
    out: PathBuf,
    /// Go on with the run in --out from its last complete epoch.
    #[arg(long)]
    resume: bool,
    /// Start from this run's modules; spaces it lacks get fresh modules.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Only these parts learn, e.g. `perception:side_view,adapter:side_view`.
    #[arg(long, value_delimiter = ',')]
    train: Option<Vec<Part>>,
    /// These parts do not learn, e.g. `controller,action_heads`.
    #[arg(long, value_delimiter = ',')]
    freeze: Vec<Part>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long)]
    learning_rate: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// A local GPT-2 `tokenizer.json` instead of the world's own.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// A local Hugging Face GPT-2 folder (`config.json`, `model.safetensors`) for the controller.
    #[arg(long)]
    controller_weights: Option<PathBuf>,
    /// Local torchvision ResNet-18 weights (safetensors): TopView and SideView then use its
    /// frozen trunk instead of the small CNN.
    #[arg(long)]
    resnet18: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args)]
pub struct EvalArgs {
    /// Run folder (from `coin train`): the agent to evaluate.
    #[arg(long)]
    run: Option<PathBuf>,
    /// Instead of --run: a shell command that reads an in-context prompt (paper, A.3.3) on its
    /// standard input and prints the chosen action, e.g. `(c)`, run at every step.
    #[arg(long, value_name = "CMD")]
    policy_command: Option<String>,
    #[arg(long)]
    combos: Combos,
    /// Episodes per combination, on evaluation seeds.
    #[arg(long)]
    episodes: usize,
    /// Write the results as JSON here too.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write one JSON line per episode here (combination, episode, success, steps, a digest
    /// of its actions): `coin launch --episodes-out` writes the same lines for the same agent.
    #[arg(long)]
    episodes_out: Option<PathBuf>,
    /// Environments played at once (with --run).
    #[arg(long, default_value_t = 256)]
    parallel: usize,
    /// With --run: 0 plays the most likely action (as `coin launch` does); T > 0 samples it
    /// from softmax(logits / T), drawn from the episode's seed and step.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    temperature: f64,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seconds the policy command may take for one step (default 60).
    #[arg(long)]
    timeout_s: Option<f64>,
    /// Seed of the in-context hold-out draw and shots, as in `coin export prompts --seed` (default 0).
    #[arg(long)]
    seed: Option<u64>,
    /// Expert samples in each in-context prompt (default 24).
    #[arg(long)]
    shots: Option<usize>,
}

pub fn device(name: &str) -> anyhow::Result<candle_core::Device> {
    match name {
        "cpu" => Ok(candle_core::Device::Cpu),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(candle_core::Device::new_cuda(0)?),
        #[cfg(not(feature = "cuda"))]
        "cuda" => Err(UsageError("this coin was built without CUDA; rebuild with `--features cuda`".into()).into()),
        other => Err(UsageError(format!("unknown device '{other}'; expected cpu or cuda")).into()),
    }
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<()> {
    let dev = device(&a.device)?;
    if a.resume && (a.init.is_some() || a.config.is_some() || a.episodes.is_some()) {
        return Err(UsageError("--resume takes its settings from the run; drop --init, --config and --episodes".into()).into());
    }
    if a.episodes == Some(0) {
        return Err(UsageError("--episodes 0 leaves nothing to train on; give at least 1".into()).into());
    }
    let combos = match (&a.combos, a.resume) {
        (Some(c), _) => c.0.clone(),
        (None, true) => Vec::new(),
        (None, false) => return Err(UsageError("--combos is needed to start a run".into()).into()),
    };
    let preset = a.preset.unwrap_or(Preset::Tiny);
    if a.preset.is_none() && !a.resume {
        return Err(UsageError("--preset is needed to start a run: tiny, cpu or paper".into()).into());
    }
    let mut config = preset.config(0);
    if let Some(path) = &a.config {
        config = config.with_overrides(path).map_err(|e| UsageError(e.to_string()))?;
    }
    if let Some(e) = a.epochs {
        // The epochs asked for, however many steps they make.
        (config.train.epochs, config.train.min_steps) = (e, 0);
    }
    if let Some(b) = a.batch_size {
        config.train.batch_size = b;
    }
    if let Some(lr) = a.learning_rate {
        config.train.learning_rate = lr;
    }
    if let Some(s) = a.seed {
        config.train.seed = s;
    }
    if let Some(p) = &a.resnet18 {
        if !p.is_file() {
            return Err(UsageError(format!("--resnet18 {}: no such file", p.display())).into());
        }
        config.model.resnet18_weights = Some(p.display().to_string());
    }
    config.check().map_err(UsageError)?;
    let spec = TrainSpec {
        data: a.data,
        combos,
        episodes: a.episodes,
        config,
        out: a.out.clone(),
        resume: a.resume,
        init: a.init,
        learning: Learning { train: a.train, freeze: a.freeze },
        tokenizer: a.tokenizer,
        controller_weights: a.controller_weights,
        device: dev,
    };
    let stop = crate::stop_on_ctrl_c();
    let mut progress = TrainProgress::new();
    let mut on_event = |e: Event| progress.on(e);
    let result = train(&spec, &mut on_event, &stop);
    progress.bar.finish_and_clear();
    let m = result.with_context(|| format!("training into {}", a.out.display()))?;
    eprintln!("{}: {} epochs done", a.out.display(), m.epochs_done);
    Ok(())
}

/// A progress bar over an epoch's steps, a line per epoch.
pub struct TrainProgress {
    pub bar: ProgressBar,
    smooth: Option<(f64, f64)>,
}

impl Default for TrainProgress {
    fn default() -> TrainProgress {
        TrainProgress::new()
    }
}

impl TrainProgress {
    pub fn new() -> TrainProgress {
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template("epoch {prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} steps ({per_sec}) {msg}").expect("a valid template"),
        );
        TrainProgress { bar, smooth: None }
    }

    pub fn on(&mut self, e: Event) {
        let bar = &self.bar;
        match e {
            Event::Budget(b) => eprintln!("budget: {} epochs of {} steps ({} steps): {}", b.epochs, b.steps_per_epoch, b.epochs * b.steps_per_epoch, b.why),
            Event::Started { epochs, steps_per_epoch, first_epoch, samples, parameters, trainable } => {
                eprintln!(
                    "{samples} training samples, {parameters} parameters ({trainable} learning), epochs {first_epoch}..={epochs} of {steps_per_epoch} steps"
                );
                bar.set_length(steps_per_epoch as u64);
            }
            Event::Step { epoch, step, loss, accuracy, learning_rate, .. } => {
                let (l, acc) = self.smooth.map_or((loss, accuracy), |(l, a)| (0.95 * l + 0.05 * loss, 0.95 * a + 0.05 * accuracy));
                self.smooth = Some((l, acc));
                bar.set_prefix(epoch.to_string());
                bar.set_position(step as u64);
                bar.set_message(format!("loss {l:.3} acc {:.1}% lr {learning_rate:.1e}", 100.0 * acc));
            }
            Event::Dagger { epoch, episodes, samples, seconds } => {
                let line =
                    format!("DAgger before epoch {epoch}: the learner played {episodes} episodes, {samples} states labelled by the expert, {seconds:.0} s");
                if bar.is_hidden() { eprintln!("{line}") } else { bar.println(line) }
            }
            Event::Epoch(r) => {
                let line = format!(
                    "epoch {}: train loss {:.4} acc {:.1}%, validation loss {:.4} acc {:.1}%, {:.0} s ({:.0} samples/s)",
                    r.epoch,
                    r.train_loss,
                    100.0 * r.train_accuracy,
                    r.validation_loss,
                    100.0 * r.validation_accuracy,
                    r.seconds,
                    r.samples_per_second
                );
                // A hidden bar (no terminal) prints nothing, so say it plainly then.
                if bar.is_hidden() {
                    eprintln!("{line}")
                } else {
                    bar.println(line)
                }
                bar.reset();
            }
        }
    }
}

pub fn run_eval(a: EvalArgs) -> anyhow::Result<()> {
    if a.episodes == 0 {
        return Err(UsageError("--episodes 0 asks for nothing; give at least 1".into()).into());
    }
    let (report, episodes) = match (&a.run, &a.policy_command) {
        (Some(run), None) => {
            if a.timeout_s.is_some() || a.seed.is_some() || a.shots.is_some() {
                return Err(UsageError("--timeout-s, --seed and --shots are for --policy-command; drop them with --run".into()).into());
            }
            eval_run(&a, run)?
        }
        (None, Some(command)) => {
            if a.temperature != 0.0 {
                return Err(UsageError("--temperature is for --run: the policy command picks its own action".into()).into());
            }
            for path in a.json.iter().chain(&a.episodes_out) {
                crate::icl::check_writable(path)?;
            }
            let p = crate::icl::PolicyEval { command, combos: &a.combos.0, episodes: a.episodes, timeout_s: a.timeout_s, seed: a.seed, shots: a.shots };
            crate::icl::run_policy_eval(&p)?
        }
        (Some(_), Some(_)) => return Err(UsageError("give --run (a trained agent) or --policy-command (a program), not both".into()).into()),
        (None, None) => return Err(UsageError("say what to evaluate: --run RUN_DIR (a trained agent) or --policy-command CMD (a program)".into()).into()),
    };
    if let Some(path) = &a.episodes_out {
        write_episodes(path, &a.combos.0, &episodes)?;
    }
    print!("{}", table(&report));
    if let Some(path) = &a.json {
        // Atomic: an interrupted run never leaves half a report for a resumed experiment.
        coin_modules::checkpoint::write_json(&report, path)?;
    }
    Ok(())
}

/// The trained agent in `run_dir`, played in-process.
fn eval_run(a: &EvalArgs, run_dir: &Path) -> anyhow::Result<(EvalReport, Vec<EpisodeRecord>)> {
    let policy = Policy::with_temperature(a.temperature)?;
    let dev = device(&a.device)?;
    let run = RunDir(run_dir.to_path_buf());
    let manifest = RunManifest::read(&run).with_context(|| format!("reading the run in {}", run_dir.display()))?;
    let modules = manifest.modules(&run)?;
    let tokenizer = CoinTokenizer::from_file(&run.tokenizer())?;
    let obs = a.combos.0.iter().map(|c| c.obs).collect();
    let actions = a.combos.0.iter().map(|c| c.action).collect();
    let model = CoinModel::build(&manifest.config, &obs, &actions, Source::Run { dir: &modules, fill: false }, &Learning::none(), &dev)
        .with_context(|| format!("loading the agent of {}", run_dir.display()))?;
    let encoder = coin_modules::batch::BatchEncoder::new(tokenizer, manifest.config.model.image_size)?;
    let bar = ProgressBar::new((a.combos.0.len() * a.episodes) as u64)
        .with_style(ProgressStyle::with_template("[{elapsed_precise}] {wide_bar} {pos}/{len} episodes ({per_sec}, eta {eta})").expect("template"));
    let stop = crate::stop_on_ctrl_c();
    let result = evaluate(&model, &encoder, &a.combos.0, a.episodes, &manifest.seen(), a.parallel, policy, &mut |d, _| bar.set_position(d as u64), &stop);
    bar.finish_and_clear();
    Ok(result?)
}
