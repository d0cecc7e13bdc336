//! `coin plug`: train a new perception module against a running graph's frozen controller and
//! heads, plug modules in, replace and remove them, all while the graph runs.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use coin_env::ObservationSpace;
use coin_env::dataset::Dataset;
use coin_modules::checkpoint::RunDir;
use coin_modules::plug::{PlugSpec, state_decoder_of, train_plugged};
use coin_modules::train::{Event, RunManifest};
use coin_runtime::plug::Remote;
use coin_runtime::status::{PlugStatus, StatusOut, unix_ms};

use crate::train::{TrainProgress, device};
use coin_env::Combos;

use crate::UsageError;

#[derive(Subcommand)]
pub enum PlugCommand {
    /// Train a fresh module for SPACE using only the graph's gradient services, then plug it in.
    Train(PlugTrainArgs),
    /// Plug in (or replace with) the module of SPACE from a run.
    Load {
        #[arg(long)]
        space: ObservationSpace,
        #[arg(long)]
        run: PathBuf,
        #[command(flatten)]
        live: LiveArgs,
    },
    /// Unplug the module of SPACE: its environments stop and wait for another.
    Remove {
        #[arg(long)]
        space: ObservationSpace,
        #[arg(long, default_value = "coin")]
        graph: String,
    },
    /// What the graph's controller serves, and the digest of its weights.
    Status {
        #[arg(long, default_value = "coin")]
        graph: String,
    },
}

#[derive(Args)]
pub struct LiveArgs {
    /// The running graph's id (`coin launch --graph`).
    #[arg(long, default_value = "coin")]
    graph: String,
    /// After plugging in, report the space's episodes in the live graph for this many seconds.
    #[arg(long, default_value_t = 30.0)]
    watch: f64,
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args)]
pub struct PlugTrainArgs {
    #[arg(long)]
    space: ObservationSpace,
    /// Dataset folder with episodes of SPACE.
    #[arg(long)]
    data: PathBuf,
    /// Learn from the first N episodes of each combination (all, if not given).
    #[arg(long)]
    episodes: Option<usize>,
    /// The combinations to learn from; by default every one of SPACE in the dataset whose
    /// action space the graph has a head for.
    #[arg(long)]
    combos: Option<Combos>,
    /// Run folder to write (the module alone, with the tokenizer and a manifest).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    epochs: Option<usize>,
    /// Go on with the run in --out from its last complete epoch.
    #[arg(long)]
    resume: bool,
    /// Only train; do not plug the module in.
    #[arg(long)]
    no_plug: bool,
    #[command(flatten)]
    live: LiveArgs,
}

pub fn run(c: PlugCommand) -> anyhow::Result<()> {
    match c {
        PlugCommand::Train(a) => plug_train(a),
        PlugCommand::Load { space, run, live } => {
            RunManifest::read(&RunDir(run.clone())).with_context(|| format!("--run {}", run.display()))?;
            let mut remote = connect(&live.graph)?;
            plug_in(&mut remote, space, &run, &live)
        }
        PlugCommand::Remove { space, graph } => {
            let r = connect(&graph)?.remove(space)?;
            eprintln!("{} (its sender was {:#x})", r.message, r.previous.unwrap_or(0));
            Ok(())
        }
        PlugCommand::Status { graph } => {
            let mut remote = connect(&graph)?;
            let d = remote.describe()?;
            println!("controller: run {}, reads [{}, {}] per row, weights sha256 {}", d.run, d.obs_tokens, d.d, d.weights_sha256);
            let served = remote.served()?;
            for (k, s) in ObservationSpace::ALL.iter().enumerate() {
                let who = d.served.get(k).copied().unwrap_or(served[k]);
                println!("{:<10} {}", s.name(), if who == 0 { "unplugged".to_string() } else { format!("served by {who:#x}") });
            }
            println!("action heads: {}", remote.action_spaces().iter().map(|a| a.name()).collect::<Vec<_>>().join(", "));
            Ok(())
        }
    }
}

fn connect(graph: &str) -> anyhow::Result<Remote> {
    Remote::connect(graph, Duration::from_secs(30)).with_context(|| format!("connecting to graph '{graph}'"))
}

fn plug_train(a: PlugTrainArgs) -> anyhow::Result<()> {
    let dev = device(&a.live.device)?;
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/plug-{}", a.space)));
    let mut remote = connect(&a.live.graph)?;
    let desc = remote.describe()?;
    let base = RunDir(PathBuf::from(&desc.run));
    let manifest = RunManifest::read(&base).with_context(|| format!("the controller's run {}", desc.run))?;
    let state_decoder = state_decoder_of(&base, &manifest, &dev).with_context(|| format!("the state decoder of the controller's run {}", desc.run))?;
    let mut config = manifest.config;
    if let Some(e) = a.epochs {
        (config.train.epochs, config.train.min_steps) = (e, 0);
    }
    let data = Dataset::open(&a.data)?;
    let heads = remote.action_spaces();
    let combos = match &a.combos {
        Some(c) => c.0.clone(),
        None => data.combos().into_iter().filter(|c| c.obs == a.space && heads.contains(&c.action)).collect(),
    };
    if combos.is_empty() {
        return Err(UsageError(format!(
            "the dataset in {} has no combination of {} with an action space this graph has a head for ({})",
            a.data.display(),
            a.space,
            heads.iter().map(|h| h.name()).collect::<Vec<_>>().join(", ")
        ))
        .into());
    }
    if let Some(c) = combos.iter().find(|c| c.obs != a.space || !heads.contains(&c.action)) {
        return Err(UsageError(format!("--combos: {c} is not a combination of {} with one of the graph's action heads", a.space)).into());
    }
    eprintln!(
        "training a {} module against graph '{}' (controller {}…, frozen) on {} combinations",
        a.space,
        a.live.graph,
        &desc.weights_sha256[..12],
        combos.len()
    );
    let token_embeddings = if a.space.is_text() { Some(remote.token_embeddings()?) } else { None };
    let spec = PlugSpec {
        space: a.space,
        data: a.data.clone(),
        combos,
        episodes: a.episodes,
        config,
        tokenizer: base.tokenizer(),
        out: out.clone(),
        resume: a.resume,
        device: dev,
        token_embeddings,
        state_decoder,
    };
    let stop = crate::stop_on_ctrl_c();
    let mut progress = TrainProgress::new();
    let mut watched = PlugWatch::new(&remote, &out, a.space)?;
    let mut on_event = |e: Event| {
        watched.on(&e);
        progress.on(e)
    };
    let result = train_plugged(&spec, &mut remote, &mut on_event, &stop);
    progress.bar.finish_and_clear();
    watched.done();
    let m = result.with_context(|| format!("training into {}", out.display()))?;
    eprintln!("{}: {} epochs done", out.display(), m.epochs_done);
    if a.no_plug {
        return Ok(());
    }
    plug_in(&mut remote, a.space, &out, &a.live)
}

/// The training as `status/plug` tells `coin watch`: its newest step, five times a second.
struct PlugWatch {
    out: StatusOut,
    status: PlugStatus,
    sent: Instant,
}

impl PlugWatch {
    fn new(remote: &Remote, out: &std::path::Path, space: ObservationSpace) -> anyhow::Result<PlugWatch> {
        let run = std::fs::canonicalize(out).unwrap_or(out.to_path_buf()).display().to_string();
        let status = PlugStatus {
            unix_ms: unix_ms(),
            run,
            space: space.name().to_string(),
            epoch: 0,
            step: 0,
            steps_per_epoch: 0,
            loss: 0.0,
            accuracy: 0.0,
            learning_rate: 0.0,
            done: false,
        };
        Ok(PlugWatch { out: StatusOut::open(&remote.ports, "plug")?, status, sent: Instant::now() })
    }

    fn on(&mut self, e: &Event) {
        match *e {
            Event::Started { steps_per_epoch, .. } => self.status.steps_per_epoch = steps_per_epoch,
            Event::Step { epoch, step, loss, accuracy, learning_rate, .. } => {
                (self.status.epoch, self.status.step, self.status.loss, self.status.accuracy, self.status.learning_rate) =
                    (epoch, step, loss, accuracy, learning_rate);
            }
            _ => return,
        }
        if self.sent.elapsed() >= Duration::from_millis(200) {
            self.send();
        }
    }

    fn done(&mut self) {
        self.status.done = true;
        self.send();
    }

    /// A watcher is told, or misses this one; the training never waits for it.
    fn send(&mut self) {
        self.status.unix_ms = unix_ms();
        let _ = self.out.send(&self.status);
        self.sent = Instant::now();
    }
}

/// Plugs the module of `space` from `run` into the live graph and reports its environments.
fn plug_in(remote: &mut Remote, space: ObservationSpace, run: &std::path::Path, live: &LiveArgs) -> anyhow::Result<()> {
    let watch = Duration::try_from_secs_f64(live.watch).map_err(|e| UsageError(format!("--watch {}: {e}", live.watch)))?;
    let before = remote.progress()?.unwrap_or_default();
    let log = run.join(format!("serve-{}.log", live.graph));
    let sender = remote.plug(&std::env::current_exe()?, space, run, &live.device, &log, Duration::from_secs(60))?;
    eprintln!("plugged in: {space} is served by {sender:#x} from {} (its log: {})", run.display(), log.display());
    let k = space.index();
    let start = Instant::now();
    let mut printed = (0, Instant::now());
    while start.elapsed() < watch {
        if let Some(p) = remote.progress()? {
            let (f, s) = (p.finished_by_space[k] - before.finished_by_space[k], p.succeeded_by_space[k] - before.succeeded_by_space[k]);
            let done = p.finished == p.total;
            if f != printed.0 && (printed.1.elapsed() > Duration::from_secs(2) || done) {
                let steps = p.steps_by_space[k] - before.steps_by_space[k];
                eprintln!("{space} in the live graph: {s} of {f} episodes succeeded ({:.1}%), {steps} steps", 100.0 * s as f64 / f.max(1) as f64);
                printed = (f, Instant::now());
            }
            if done {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(())
}
