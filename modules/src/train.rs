//! Behavioural cloning: cross-entropy on the expert's actions, AdamW with a linear schedule
//! and warm-up, global gradient clipping, a validation split, a checkpoint after every epoch
//! and `--resume` from the last complete one.
//!
//! Batches are encoded on a second thread while the model trains on the current one.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::{Device, Tensor};
use coin_env::dataset::Dataset;
use coin_env::{ActionSpace, Combination, ObservationSpace};
use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::batch::{Batch, BatchEncoder};
use crate::checkpoint::{ModuleDir, RunDir, read_json, sha256_file, write_json};
use crate::config::RunConfig;
use crate::dagger;
use crate::data::SampleSet;
use crate::error::{ModelError, Result};
use crate::model::{CoinModel, Learning, Part, Source};
use crate::optim::AdamW;
use crate::step_log::{StepLog, StepRecord};
use crate::tokenizer::CoinTokenizer;

/// Bumped when a run folder's layout changes meaning.
pub const RUN_FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_loss: f64,
    pub train_accuracy: f64,
    pub validation_loss: f64,
    pub validation_accuracy: f64,
    pub seconds: f64,
    pub samples_per_second: f64,
    /// Validation loss of the rows of each observation, action and instruction space (the
    /// whole model's; a trainee that cannot tell its rows' losses apart leaves them empty).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub validation_by_observation: BTreeMap<String, f64>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub validation_by_action: BTreeMap<String, f64>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub validation_by_instruction: BTreeMap<String, f64>,
    /// The mean over the epoch's steps of each module's gradient norm, before clipping.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub grad_norm_by_module: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetRef {
    pub dir: String,
    /// SHA-256 of the dataset's manifest, which holds every file's checksum.
    pub manifest_sha256: String,
    pub training_samples: usize,
    pub validation_samples: usize,
    /// Only the first this many episodes of each combination (all, if absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_per_combo: Option<usize>,
}

/// `run.json`: what a run is and how far it got.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
    pub format_version: u32,
    pub coin_version: String,
    pub config: RunConfig,
    /// The combinations trained on in this run.
    pub combos: Vec<String>,
    /// Those the run it started from (`--init`) had seen.
    #[serde(default)]
    pub inherited: Vec<String>,
    pub observation_spaces: Vec<ObservationSpace>,
    pub action_spaces: Vec<ActionSpace>,
    pub dataset: DatasetRef,
    pub init: Option<String>,
    pub train_parts: Option<Vec<String>>,
    pub freeze_parts: Vec<String>,
    pub parameters: usize,
    pub trainable_parameters: usize,
    pub epochs_done: usize,
    /// The newest complete checkpoint, relative to the run folder.
    pub checkpoint: Option<String>,
    pub history: Vec<EpochRecord>,
}

impl RunManifest {
    pub fn read(run: &RunDir) -> Result<RunManifest> {
        let m: RunManifest = read_json(&run.manifest(), "run manifest")?;
        if m.format_version != RUN_FORMAT_VERSION {
            return Err(ModelError::Config {
                path: run.manifest(),
                what: "run manifest",
                reason: format!("it is run format {}, this coin reads {RUN_FORMAT_VERSION}", m.format_version),
            });
        }
        Ok(m)
    }

    /// The modules of the newest complete checkpoint.
    pub fn modules(&self, run: &RunDir) -> Result<ModuleDir> {
        let rel = self
            .checkpoint
            .as_ref()
            .ok_or_else(|| ModelError::Invalid(format!("the run in {} has no complete epoch yet; `coin train --resume` goes on", run.0.display())))?;
        Ok(ModuleDir(run.0.join(rel)))
    }

    /// Every combination the agent was trained on, here or in the runs it started from.
    pub fn seen(&self) -> BTreeSet<Combination> {
        self.combos.iter().chain(&self.inherited).filter_map(|c| c.parse().ok()).collect()
    }
}

/// What to train.
pub struct TrainSpec {
    pub data: PathBuf,
    pub combos: Vec<Combination>,
    /// Only the first this many episodes of each combination (all, if `None`).
    pub episodes: Option<usize>,
    pub config: RunConfig,
    pub out: PathBuf,
    pub resume: bool,
    /// Start from this run's modules, adding fresh ones for spaces it lacks.
    pub init: Option<PathBuf>,
    pub learning: Learning,
    /// A local `tokenizer.json` (GPT-2's) instead of the world's own.
    pub tokenizer: Option<PathBuf>,
    /// A local Hugging Face GPT-2 folder (`config.json`, `model.safetensors`) for the controller.
    pub controller_weights: Option<PathBuf>,
    pub device: Device,
}

impl TrainSpec {
    /// A fresh run of `config` on `combos` of the dataset in `data`, into `out`: every episode,
    /// every module learning, the world's own tokenizer, on the CPU.
    pub fn new(data: &Path, combos: &[Combination], config: RunConfig, out: &Path) -> TrainSpec {
        TrainSpec {
            data: data.to_path_buf(),
            combos: combos.to_vec(),
            episodes: None,
            config,
            out: out.to_path_buf(),
            resume: false,
            init: None,
            learning: Learning::default(),
            tokenizer: None,
            controller_weights: None,
            device: Device::Cpu,
        }
    }
}

/// What training reports as it goes.
#[derive(Debug, Clone)]
pub enum Event {
    /// A new run's epochs and why ([`crate::config::TrainConfig::budget`]).
    Budget(crate::config::Budget),
    Started {
        epochs: usize,
        steps_per_epoch: usize,
        first_epoch: usize,
        samples: usize,
        parameters: usize,
        trainable: usize,
    },
    /// `grad_norm` is the global gradient norm before clipping.
    Step {
        epoch: usize,
        step: usize,
        loss: f64,
        accuracy: f64,
        learning_rate: f64,
        grad_norm: f64,
    },
    /// A DAgger round before `epoch`: the learner played `episodes`, which added `samples`.
    Dagger {
        epoch: usize,
        episodes: usize,
        samples: usize,
        seconds: f64,
    },
    Epoch(EpochRecord),
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The learning rate at `step` of `total`: linear warm-up, then linear decay to 0.
pub fn learning_rate(cfg: &crate::config::TrainConfig, step: usize, total: usize) -> f64 {
    let warm = (cfg.warmup * total as f64).round() as usize;
    if step < warm { cfg.learning_rate * (step + 1) as f64 / warm as f64 } else { cfg.learning_rate * (total - step) as f64 / (total - warm).max(1) as f64 }
}

/// The samples of an epoch in a seeded random order, cut into batches.
pub fn epoch_batches(indices: &[usize], batch_size: usize, seed: u64, epoch: usize) -> Vec<Vec<usize>> {
    let mut order = indices.to_vec();
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(epoch as u64).to_le_bytes());
    key[16..24].copy_from_slice(b"SHUFFLE1");
    let mut rng = ChaCha8Rng::from_seed(key);
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order.chunks(batch_size).map(|c| c.to_vec()).collect()
}

/// `steps` batches drawn from `pool` alone: seeded passes over it, as many as that takes (a
/// warm epoch of the staged curriculum keeps the run's steps on a smaller set).
fn batches_from(pool: &[usize], batch_size: usize, seed: u64, epoch: usize, steps: usize) -> Vec<Vec<usize>> {
    let mut out = Vec::with_capacity(steps);
    for pass in 0u64.. {
        if out.len() >= steps || pool.is_empty() {
            break;
        }
        out.extend(epoch_batches(pool, batch_size, seed ^ (pass << 40), epoch));
    }
    out.truncate(steps);
    out
}

/// An epoch's draws from `pool` shared among its combinations: combination `c`, with `n_c` of
/// the pool's samples, gets `|pool| · n_c^exponent / Σ n^exponent` of them, from seeded passes
/// over its own samples (several where its share is larger than they are, a fresh subset
/// each epoch where it is smaller). Exponent 1 is the pool itself.
fn shared_among_combos(pool: &[usize], combo_of: impl Fn(usize) -> Combination, exponent: f64, seed: u64, epoch: usize) -> Vec<usize> {
    let mut by_combo: BTreeMap<Combination, Vec<usize>> = BTreeMap::new();
    for &i in pool {
        by_combo.entry(combo_of(i)).or_default().push(i);
    }
    let total: f64 = by_combo.values().map(|v| (v.len() as f64).powf(exponent)).sum();
    let mut out = Vec::with_capacity(pool.len());
    for (k, own) in by_combo.values().enumerate() {
        let share = (pool.len() as f64 * (own.len() as f64).powf(exponent) / total).round() as usize;
        out.extend(batches_from(own, 1, seed ^ ((k as u64 + 1) << 48), epoch, share).concat());
    }
    out
}

/// Each action space's log action frequencies over `(space, action)` labels (add-one
/// smoothed), for [`crate::config::ModelConfig::head_prior_bias`].
fn log_action_priors(labels: impl Iterator<Item = (ActionSpace, u8)>) -> BTreeMap<ActionSpace, Vec<f32>> {
    let mut counts: BTreeMap<ActionSpace, Vec<f64>> = BTreeMap::new();
    for (space, action) in labels {
        counts.entry(space).or_insert_with(|| vec![0.0; space.num_actions()])[action as usize] += 1.0;
    }
    counts
        .into_iter()
        .map(|(space, c)| {
            let total: f64 = c.iter().sum::<f64>() + c.len() as f64;
            (space, c.iter().map(|n| ((n + 1.0) / total).ln() as f32).collect())
        })
        .collect()
}

fn parts_of(l: &Learning) -> (Option<Vec<String>>, Vec<String>) {
    let name = |p: &Part| match p {
        Part::Controller => "controller".to_string(),
        Part::ActionHeads(None) => "action_heads".into(),
        Part::ActionHeads(Some(s)) => format!("action_head:{s}"),
        Part::Perception(None) => "perception".into(),
        Part::Perception(Some(s)) => format!("perception:{s}"),
        Part::Adapters(None) => "adapters".into(),
        Part::Adapters(Some(s)) => format!("adapter:{s}"),
    };
    (l.train.as_ref().map(|t| t.iter().map(name).collect()), l.freeze.iter().map(name).collect())
}

fn learning_of(train: &Option<Vec<String>>, freeze: &[String]) -> Result<Learning> {
    let parse = |s: &String| s.parse::<Part>().map_err(ModelError::Invalid);
    Ok(Learning {
        train: train.as_ref().map(|t| t.iter().map(parse).collect::<Result<Vec<_>>>()).transpose()?,
        freeze: freeze.iter().map(parse).collect::<Result<Vec<_>>>()?,
    })
}

/// What the training loop trains: the whole agent, or one module whose loss is answered
/// elsewhere ([`crate::plug`]).
pub trait Trainee {
    /// The mean cross-entropy over the batch's rows (its gradient reaching every parameter that
    /// learns), and how many rows the greedy actions get right.
    fn loss(&mut self, batch: &Batch) -> Result<(Tensor, usize)>;
    /// Writes every module it holds into `dir`.
    fn save(&self, dir: &ModuleDir) -> Result<()>;
    /// Each row's cross-entropy (no gradient), for validation per space; `None` where the
    /// trainee only knows the batch's mean.
    fn row_losses(&mut self, _batch: &Batch) -> Result<Option<Vec<f32>>> {
        Ok(None)
    }
    /// The agent that acts, where the trainee is a whole one (for DAgger).
    fn policy(&self) -> Option<&CoinModel> {
        None
    }
}

/// Where a run keeps the learner episodes of epoch `epoch`'s DAgger round.
fn dagger_file(run: &RunDir, epoch: usize) -> std::path::PathBuf {
    run.0.join("dagger").join(format!("epoch-{epoch:03}.json"))
}

impl Trainee for CoinModel {
    fn loss(&mut self, batch: &Batch) -> Result<(Tensor, usize)> {
        CoinModel::loss(self, batch)
    }

    fn save(&self, dir: &ModuleDir) -> Result<()> {
        CoinModel::save(self, dir)
    }

    fn row_losses(&mut self, batch: &Batch) -> Result<Option<Vec<f32>>> {
        CoinModel::row_losses(self, batch).map(Some)
    }

    fn policy(&self) -> Option<&CoinModel> {
        Some(self)
    }
}

/// The epochs of a run from `manifest.epochs_done + 1`: a step per batch, validation, and a
/// checkpoint (modules and optimizer) named by `run.json` only once it is complete.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit(
    model: &mut dyn Trainee,
    opt: &mut AdamW,
    manifest: &mut RunManifest,
    run: &RunDir,
    encoder: &BatchEncoder,
    set: &mut SampleSet,
    (train_idx, val_idx): (&mut Vec<usize>, &[usize]),
    on_event: &mut dyn FnMut(Event),
    stop: &AtomicBool,
) -> Result<()> {
    let cfg = manifest.config.clone();
    let bs = cfg.train.batch_size;
    // Fixed by the expert's samples: DAgger's and other instructions' add to what an epoch
    // draws from, not to its steps.
    let steps_per_epoch = train_idx.len().div_ceil(bs);
    let expert_episodes = set.episodes_of(train_idx);
    // Drawn from the seed alone, so a resumed run draws the same before replaying its rounds.
    let expert = train_idx.clone();
    if cfg.train.relabel > 0.0 {
        let added = set.relabel(&expert, cfg.train.relabel, cfg.train.seed, encoder)?;
        train_idx.extend(added);
    }
    if cfg.train.swap > 0.0 {
        let added = set.swap_attributes(&expert, cfg.train.swap, cfg.train.seed, encoder)?;
        train_idx.extend(added);
    }
    // The rounds of the epochs already done, replayed from what they recorded.
    for epoch in 1..=manifest.epochs_done {
        if cfg.train.dagger_round(epoch) {
            let round: Vec<dagger::LearnerEpisode> = read_json(&dagger_file(run, epoch), "DAgger round")?;
            train_idx.extend(dagger::add_round(set, &round, encoder)?);
        }
    }
    let total = steps_per_epoch * cfg.train.epochs;
    let mut step_log = StepLog::open(run)?;
    let val_batches: Vec<Vec<usize>> = val_idx.chunks(256).map(|c| c.to_vec()).collect();
    on_event(Event::Started {
        epochs: cfg.train.epochs,
        steps_per_epoch,
        first_epoch: manifest.epochs_done + 1,
        samples: train_idx.len(),
        parameters: manifest.parameters,
        trainable: manifest.trainable_parameters,
    });

    for epoch in manifest.epochs_done + 1..=cfg.train.epochs {
        if cfg.train.dagger_round(epoch) {
            let started = Instant::now();
            let policy = model.policy().ok_or_else(|| ModelError::Invalid("DAgger needs the whole agent to play; it cannot train a module alone".into()))?;
            let episodes = dagger::round_episodes(set, &expert_episodes, cfg.train.dagger_episodes);
            let round = dagger::play(policy, encoder, set, &episodes, 256, stop)?;
            // Written before the epoch's checkpoint is named in run.json, so a resumed run finds it.
            write_json(&round, &dagger_file(run, epoch))?;
            let added = dagger::add_round(set, &round, encoder)?;
            on_event(Event::Dagger { epoch, episodes: round.len(), samples: added.len(), seconds: started.elapsed().as_secs_f64() });
            train_idx.extend(added);
        }
        let started = Instant::now();
        // A warm epoch draws from the warm spaces' samples alone; every other epoch from all
        // of them (one pass over those holds the run's steps, so that is its first pass).
        let warm_pool: Vec<usize>;
        let pool: &[usize] = if epoch <= cfg.train.warm_epochs {
            let warm: BTreeSet<ObservationSpace> = cfg.train.warm_spaces.iter().filter_map(|s| s.parse().ok()).collect();
            warm_pool = train_idx.iter().copied().filter(|&i| warm.contains(&set.samples[i].combo.obs)).collect();
            if warm_pool.is_empty() {
                return Err(ModelError::Invalid(format!("warm_spaces {:?}: no training sample is seen through them", cfg.train.warm_spaces)));
            }
            &warm_pool
        } else {
            train_idx
        };
        let shared: Vec<usize>;
        let pool = if cfg.train.combo_sampling_exponent == 1.0 {
            pool
        } else {
            shared = shared_among_combos(pool, |i| set.samples[i].combo, cfg.train.combo_sampling_exponent, cfg.train.seed, epoch);
            &shared
        };
        let batches = batches_from(pool, bs, cfg.train.seed, epoch, steps_per_epoch);
        let set: &SampleSet = set;
        let (mut loss_sum, mut correct, mut rows) = (0f64, 0usize, 0usize);
        let mut norm_sums: BTreeMap<String, f64> = BTreeMap::new();
        let outcome: Result<()> = std::thread::scope(|scope| {
            let (tx, rx) = crossbeam_channel::bounded::<Result<Batch>>(4);
            let batches = &batches;
            scope.spawn(move || {
                for b in batches {
                    let items: Vec<_> = b.iter().map(|&i| set.item(i)).collect();
                    if tx.send(encoder.encode(&items)).is_err() {
                        return; // training stopped
                    }
                }
            });
            for (k, batch) in rx.iter().enumerate() {
                if stop.load(Ordering::Relaxed) {
                    return Err(ModelError::Interrupted);
                }
                let batch = batch?;
                let step = (epoch - 1) * steps_per_epoch + k;
                let lr = learning_rate(&cfg.train, step, total);
                let (loss, c) = model.loss(&batch)?;
                let grads = loss.backward()?;
                let by_module = opt.grad_norms_by_module(&grads)?;
                let norm = by_module.values().map(|n| n * n).sum::<f64>().sqrt();
                for (m, n) in by_module {
                    *norm_sums.entry(m).or_insert(0.0) += n;
                }
                let scale = if norm > cfg.train.clip_norm { cfg.train.clip_norm / norm } else { 1.0 };
                opt.update(&grads, lr, scale)?;
                let l = loss.to_scalar::<f32>()? as f64;
                if !l.is_finite() {
                    return Err(ModelError::Invalid(format!("the loss became {l} at epoch {epoch}, step {k}; lower the learning rate")));
                }
                loss_sum += l * batch.rows() as f64;
                correct += c;
                rows += batch.rows();
                let accuracy = c as f64 / batch.rows() as f64;
                step_log.write(&StepRecord { epoch, step: step + 1, loss: l, accuracy, learning_rate: lr, grad_norm: norm, unix_ms: unix_ms() })?;
                on_event(Event::Step { epoch, step: k + 1, loss: l, accuracy, learning_rate: lr, grad_norm: norm });
            }
            Ok(())
        });
        step_log.flush()?;
        outcome?;
        let seconds = started.elapsed().as_secs_f64();
        let validation = if val_batches.is_empty() { Validation::none() } else { measure(model, encoder, set, &val_batches)? };
        let steps = batches.len().max(1) as f64;
        let record = EpochRecord {
            epoch,
            train_loss: loss_sum / rows as f64,
            train_accuracy: correct as f64 / rows as f64,
            validation_loss: validation.loss,
            validation_accuracy: validation.accuracy,
            seconds,
            samples_per_second: rows as f64 / seconds,
            validation_by_observation: validation.by_observation,
            validation_by_action: validation.by_action,
            validation_by_instruction: validation.by_instruction,
            grad_norm_by_module: norm_sums.into_iter().map(|(m, s)| (m, s / steps)).collect(),
        };
        // The checkpoint is complete before run.json names it.
        let dir = run.checkpoint(epoch);
        model.save(&dir)?;
        opt.save(&dir.0.join("optimizer.safetensors"))?;
        let previous = manifest.checkpoint.replace(format!("checkpoints/epoch-{epoch:03}"));
        manifest.epochs_done = epoch;
        manifest.history.push(record.clone());
        write_json(manifest, &run.manifest())?;
        if let Some(old) = previous {
            let _ = std::fs::remove_dir_all(run.0.join(old));
        }
        on_event(Event::Epoch(record));
    }
    Ok(())
}

/// Loss and accuracy on the validation split, in all and per space.
pub struct Validation {
    pub loss: f64,
    pub accuracy: f64,
    pub by_observation: BTreeMap<String, f64>,
    pub by_action: BTreeMap<String, f64>,
    pub by_instruction: BTreeMap<String, f64>,
}

impl Validation {
    fn none() -> Validation {
        Validation { loss: f64::NAN, accuracy: f64::NAN, by_observation: BTreeMap::new(), by_action: BTreeMap::new(), by_instruction: BTreeMap::new() }
    }
}

/// `model` on `batches` of `set` (no update).
pub fn measure(model: &mut dyn Trainee, encoder: &BatchEncoder, set: &SampleSet, batches: &[Vec<usize>]) -> Result<Validation> {
    let (mut loss, mut correct, mut rows) = (0f64, 0usize, 0usize);
    // (sum, count) of the row losses per space name.
    let mut sums: [BTreeMap<&'static str, (f64, usize)>; 3] = Default::default();
    let mut per_row = true;
    for b in batches {
        let items: Vec<_> = b.iter().map(|&i| set.item(i)).collect();
        let batch = encoder.encode(&items)?;
        let (l, c) = model.loss(&batch)?;
        correct += c;
        rows += batch.rows();
        // The imitation loss alone (the training loss may hold auxiliary terms).
        let losses = model.row_losses(&batch)?;
        loss += match &losses {
            Some(losses) => losses.iter().map(|&x| x as f64).sum::<f64>(),
            None => l.to_scalar::<f32>()? as f64 * batch.rows() as f64,
        };
        match losses {
            Some(losses) if per_row => {
                for (r, &x) in losses.iter().enumerate() {
                    let combo = set.samples[b[batch.order[r]]].combo;
                    let names = [combo.obs.name(), combo.action.name(), combo.instruction.name()];
                    for (map, name) in sums.iter_mut().zip(names) {
                        let e = map.entry(name).or_insert((0.0, 0));
                        e.0 += x as f64;
                        e.1 += 1;
                    }
                }
            }
            _ => per_row = false,
        }
    }
    let means = |m: &BTreeMap<&'static str, (f64, usize)>| -> BTreeMap<String, f64> {
        if per_row { m.iter().map(|(k, (s, n))| (k.to_string(), s / *n as f64)).collect() } else { BTreeMap::new() }
    };
    Ok(Validation {
        loss: loss / rows.max(1) as f64,
        accuracy: correct as f64 / rows.max(1) as f64,
        by_observation: means(&sums[0]),
        by_action: means(&sums[1]),
        by_instruction: means(&sums[2]),
    })
}

/// Trains as `spec` says, calling `on_event` as it goes; stops between steps when `stop` is
/// set, keeping the last complete epoch.
pub fn train(spec: &TrainSpec, on_event: &mut dyn FnMut(Event), stop: &AtomicBool) -> Result<RunManifest> {
    let data = Dataset::open(&spec.data)?;
    let data_sha = sha256_file(&data.dir.join(coin_env::dataset::MANIFEST))?;
    let run = RunDir(spec.out.clone());
    let existing = run.manifest().exists();

    let (mut manifest, tokenizer, source_dir, learning) = if spec.resume {
        if !existing {
            return Err(ModelError::Invalid(format!("there is no run to resume in {}; drop --resume to start one", run.0.display())));
        }
        let m = RunManifest::read(&run)?;
        if m.dataset.manifest_sha256 != data_sha {
            return Err(ModelError::Invalid(format!(
                "the run in {} was trained on another dataset than {} (its manifest differs); resume with the same --data",
                run.0.display(),
                data.dir.display()
            )));
        }
        let tok = CoinTokenizer::from_file(&run.tokenizer())?;
        let learning = learning_of(&m.train_parts, &m.freeze_parts)?;
        let dir = m.checkpoint.as_ref().map(|_| m.modules(&run)).transpose()?;
        (m, tok, dir, learning)
    } else {
        if existing {
            return Err(ModelError::Invalid(format!("{} already holds a run; add --resume to go on with it, or choose another --out", run.0.display())));
        }
        // A run started from another has also seen what that one saw.
        let mut inherited: Vec<String> = Vec::new();
        let (tok, dir) = match &spec.init {
            Some(init) => {
                let init_run = RunDir(init.clone());
                let m = RunManifest::read(&init_run)?;
                inherited = m.seen().iter().map(|c| c.to_string()).collect();
                (CoinTokenizer::from_file(&init_run.tokenizer())?, Some(m.modules(&init_run)?))
            }
            None => match &spec.tokenizer {
                Some(t) => (CoinTokenizer::from_file(t)?, None),
                None => (CoinTokenizer::train_world()?, None),
            },
        };

        let mut config = spec.config.clone();
        config.controller.vocab_size = tok.vocab_size();
        if let Some(hf) = &spec.controller_weights {
            config.controller = crate::config::Gpt2Config::read(&hf.join("config.json"))?;
            if config.controller.vocab_size < tok.vocab_size() {
                return Err(ModelError::Invalid(format!(
                    "the controller in {} has {} token embeddings, fewer than the tokenizer's {}; give its tokenizer with --tokenizer",
                    hf.display(),
                    config.controller.vocab_size,
                    tok.vocab_size()
                )));
            }
        }
        let (train_parts, freeze_parts) = parts_of(&spec.learning);
        let m = RunManifest {
            format_version: RUN_FORMAT_VERSION,
            coin_version: env!("CARGO_PKG_VERSION").into(),
            config,
            combos: spec.combos.iter().map(|c| c.to_string()).collect(),
            inherited,
            observation_spaces: vec![],
            action_spaces: vec![],
            dataset: DatasetRef {
                dir: data.dir.display().to_string(),
                manifest_sha256: data_sha,
                training_samples: 0,
                validation_samples: 0,
                episodes_per_combo: spec.episodes,
            },
            init: spec.init.as_ref().map(|p| p.display().to_string()),
            train_parts,
            freeze_parts,
            parameters: 0,
            trainable_parameters: 0,
            epochs_done: 0,
            checkpoint: None,
            history: vec![],
        };
        (m, tok, dir, spec.learning.clone())
    };
    let cfg = manifest.config.clone();
    let combos: Vec<Combination> =
        manifest.combos.iter().map(|c| c.parse().map_err(|e: coin_env::spaces::SpecError| ModelError::Invalid(e.to_string()))).collect::<Result<_>>()?;
    let mut obs: BTreeSet<ObservationSpace> = combos.iter().map(|c| c.obs).collect();
    let mut actions: BTreeSet<ActionSpace> = combos.iter().map(|c| c.action).collect();
    if let Some(dir) = &source_dir {
        // Keep every module the starting point has.
        for &s in ObservationSpace::ALL {
            if dir.module("perception", Some(s.name())).exists() {
                obs.insert(s);
            }
        }
        for &s in ActionSpace::ALL {
            if dir.module("action_head", Some(s.name())).exists() {
                actions.insert(s);
            }
        }
    }

    let model = match (&source_dir, &spec.controller_weights) {
        (Some(dir), _) => CoinModel::build(&cfg, &obs, &actions, Source::Run { dir, fill: !spec.resume }, &learning, &spec.device)?,
        (None, Some(hf)) => {
            // Write the Hugging Face controller into a module folder and start from it.
            let staging = ModuleDir(run.0.join("checkpoints").join("initial"));
            let target = staging.module("controller", None);
            std::fs::create_dir_all(&target).map_err(|e| ModelError::io("create", &target, e))?;
            for f in ["config.json", "model.safetensors"] {
                std::fs::copy(hf.join(f), target.join(f)).map_err(|e| ModelError::io("copy", &hf.join(f), e))?;
            }
            CoinModel::build(&cfg, &obs, &actions, Source::Run { dir: &staging, fill: true }, &learning, &spec.device)?
        }
        (None, None) => CoinModel::build(&cfg, &obs, &actions, Source::Fresh, &learning, &spec.device)?,
    };

    let encoder = BatchEncoder::new(tokenizer.clone(), cfg.model.image_size)?.for_losses_of(&cfg.model);
    let mut set = SampleSet::load_first(&data, &combos, &encoder, manifest.dataset.episodes_per_combo)?;
    let (mut train_idx, val_idx) = set.split(cfg.train.validation, cfg.train.seed);
    if train_idx.is_empty() {
        return Err(ModelError::Invalid("no training samples: every episode went to validation".into()));
    }
    if cfg.model.head_prior_bias && source_dir.is_none() {
        model.start_heads_at(&log_action_priors(train_idx.iter().map(|&i| (set.samples[i].combo.action, set.samples[i].action))))?;
    }
    if !spec.resume {
        // Decided once, from the data: a resumed run keeps its epochs.
        let budget = cfg.train.budget(train_idx.len().div_ceil(cfg.train.batch_size));
        manifest.config.train.epochs = budget.epochs;
        on_event(Event::Budget(budget));
    }
    let trainable = model.trainable();
    let trainable_count: usize = trainable.iter().map(|(_, v)| v.elem_count()).sum();
    if trainable.is_empty() {
        return Err(ModelError::Invalid("nothing to train: --train/--freeze leave no parameter learning".into()));
    }
    let mut opt = AdamW::new(trainable, cfg.train.weight_decay)?;
    if spec.resume && manifest.epochs_done > 0 {
        opt.load(&run.0.join(manifest.checkpoint.as_ref().expect("a checkpoint")).join("optimizer.safetensors"))?;
    }
    std::fs::create_dir_all(&run.0).map_err(|e| ModelError::io("create", &run.0, e))?;
    if !spec.resume {
        tokenizer.save(&run.tokenizer())?;
    }
    manifest.observation_spaces = obs.iter().copied().collect();
    manifest.action_spaces = actions.iter().copied().collect();
    manifest.dataset.training_samples = train_idx.len();
    manifest.dataset.validation_samples = val_idx.len();
    manifest.parameters = model.parameter_count();
    manifest.trainable_parameters = trainable_count;
    write_json(&manifest, &run.manifest())?;

    let mut model = model;
    fit(&mut model, &mut opt, &mut manifest, &run, &encoder, &mut set, (&mut train_idx, &val_idx), on_event, stop)?;
    let _ = std::fs::remove_dir_all(run.0.join("checkpoints").join("initial"));
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn combinations_share_an_epoch_as_the_exponent_says() {
        let all: Vec<Combination> = Combination::all().take(3).collect();
        // Combination k holds 10 · 2^k samples: 10, 20, 40.
        let combo_of = |i: usize| {
            all[if i < 10 {
                0
            } else if i < 30 {
                1
            } else {
                2
            }]
        };
        let pool: Vec<usize> = (0..70).collect();
        let count = |drawn: &[usize], c: Combination| drawn.iter().filter(|&&i| combo_of(i) == c).count();
        let as_it_is = shared_among_combos(&pool, combo_of, 1.0, 3, 1);
        assert_eq!(as_it_is.iter().copied().collect::<BTreeSet<_>>(), pool.iter().copied().collect::<BTreeSet<_>>());
        assert_eq!(as_it_is.len(), 70);
        let even = shared_among_combos(&pool, combo_of, 0.0, 3, 1);
        assert_eq!(all.iter().map(|&c| count(&even, c)).collect::<Vec<_>>(), [23, 23, 23]);
        // The small combination passes over its samples twice and more; the large one draws a
        // subset, another each epoch.
        assert_eq!(even.iter().filter(|&&i| i < 10).collect::<BTreeSet<_>>().len(), 10);
        assert_ne!(shared_among_combos(&pool, combo_of, 0.0, 3, 2), even);
        assert_eq!(shared_among_combos(&pool, combo_of, 0.0, 3, 1), even, "drawn from the seed and epoch alone");
    }

    #[test]
    fn the_prior_of_a_head_is_its_spaces_action_frequencies() {
        let labels = [(ActionSpace::Cardinals, 0u8), (ActionSpace::Cardinals, 0), (ActionSpace::Cardinals, 2)];
        let priors = log_action_priors(labels.into_iter());
        let p: Vec<f32> = priors[&ActionSpace::Cardinals].iter().map(|l| l.exp()).collect();
        let n = ActionSpace::Cardinals.num_actions() as f32;
        assert_eq!(p.len(), ActionSpace::Cardinals.num_actions());
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!((p[0] - 3.0 / (3.0 + n)).abs() < 1e-6 && (p[2] - 2.0 / (3.0 + n)).abs() < 1e-6 && (p[1] - 1.0 / (3.0 + n)).abs() < 1e-6);
        assert_eq!(priors.len(), 1, "only the spaces that have labels");
    }

    #[test]
    fn a_warm_epoch_takes_the_runs_steps_from_its_smaller_set_alone() {
        let pool: Vec<usize> = (100..110).collect();
        let batches = batches_from(&pool, 4, 7, 1, 9);
        assert_eq!(batches.len(), 9, "the run's steps, though one pass is 3 batches");
        assert!(batches.iter().flatten().all(|i| pool.contains(i)));
        // Every pass covers the pool once, each in its own order.
        let first: Vec<usize> = batches[..3].concat();
        let second: Vec<usize> = batches[3..6].concat();
        assert_eq!(first.iter().copied().collect::<BTreeSet<_>>(), pool.iter().copied().collect::<BTreeSet<_>>());
        assert_ne!(first, second);
        assert_eq!(batches, batches_from(&pool, 4, 7, 1, 9), "drawn from the seed and epoch alone");
    }

    #[test]
    fn warm_epochs_need_observation_spaces_by_their_names() {
        let base = crate::config::Preset::Tiny.config(50);
        let patch = |p: serde_json::Value| base.clone().patched(&p);
        assert!(patch(serde_json::json!({"train": {"warm_epochs": 2, "warm_spaces": ["grid", "list"]}})).is_ok());
        assert!(patch(serde_json::json!({"train": {"warm_epochs": 2}})).unwrap_err().contains("warm_spaces"));
        assert!(patch(serde_json::json!({"train": {"warm_epochs": 1, "warm_spaces": ["grid", "lists"]}})).unwrap_err().contains("'lists'"));
    }
}
