//! Training one new perception module against a controller and action heads that live
//! elsewhere and only answer questions (paper §5.3; DESIGN.md "Hot-plug"). The rest of the
//! agent is a [`FrozenRest`]: in another process ([`coin-runtime`'s gradient services]) or, as
//! the reference the services are tested against, in this one ([`LocalRest`]).
//!
//! A training step chains the answers ([`loss_grad`]): the module embeds the observations, the
//! controller gives the action embeddings, each action head its rows' losses and `∂loss/∂emb`,
//! the controller turns that into `∂loss/∂obs`, and the module back-propagates it alone.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use candle_core::{Device, Tensor};
use coin_env::dataset::Dataset;
use coin_env::{ActionSpace, Combination, ObservationSpace};

use crate::action_head::ActionHead;
use crate::batch::{Batch, BatchEncoder};
use crate::checkpoint::{ModuleDir, RunDir, sha256_file, write_json};
use crate::config::RunConfig;
use crate::controller::{Controller, Prompts};
use crate::data::SampleSet;
use crate::error::{ModelError, Result};
use crate::gradients::{controller_vjp, head_loss_grad};
use crate::model::{ModuleId, PerceptionConfig};
use crate::optim::AdamW;
use crate::params::ParamStore;
use crate::perception::{Observation, PerceptionModule};
use crate::state_decoder::StateDecoder;
use crate::tokenizer::CoinTokenizer;
use crate::train::{DatasetRef, Event, RUN_FORMAT_VERSION, RunManifest, Trainee, fit};

/// What a head answers for its rows: per-row losses, greedy actions, and `∂(summed loss)/∂emb`.
pub struct HeadAnswer {
    pub losses: Vec<f32>,
    pub greedy: Vec<u32>,
    pub grad: Tensor,
}

/// The frozen controller and action heads, as questions a trainer may ask.
pub trait FrozenRest {
    /// The action embeddings `[n, q, d]` of what the module sends, `obs`, for rows acting in
    /// `spaces` (one per row), and with a pointer its logits over the slots `[n, S]`.
    fn forward(&mut self, obs: &Observation, prompts: &Prompts, spaces: &[ActionSpace]) -> Result<(Tensor, Option<Tensor>)>;
    /// The head of `space` on action embeddings `emb` `[n, q, d]` with the expert's `targets`.
    fn head(&mut self, space: ActionSpace, emb: &Tensor, targets: &[u32]) -> Result<HeadAnswer>;
    /// `∂(⟨C(obs, prompts), upstream⟩ + ⟨pointer logits, pointer_upstream⟩)/∂obs`, with
    /// respect to `obs.joined()` `[n, L + S, d]`.
    fn vjp(&mut self, obs: &Observation, prompts: &Prompts, spaces: &[ActionSpace], upstream: &Tensor, pointer_upstream: Option<&Tensor>) -> Result<Tensor>;
}

/// The controller and heads in this process.
pub struct LocalRest<'a> {
    pub controller: &'a Controller,
    pub heads: &'a BTreeMap<ActionSpace, ActionHead>,
}

impl FrozenRest for LocalRest<'_> {
    fn forward(&mut self, obs: &Observation, prompts: &Prompts, _: &[ActionSpace]) -> Result<(Tensor, Option<Tensor>)> {
        self.controller.forward_observed(obs, prompts)
    }

    fn head(&mut self, space: ActionSpace, emb: &Tensor, targets: &[u32]) -> Result<HeadAnswer> {
        let head = self.heads.get(&space).ok_or_else(|| ModelError::Invalid(format!("no action head for {space}")))?;
        head_loss_grad(head, emb, targets)
    }

    fn vjp(&mut self, obs: &Observation, prompts: &Prompts, _: &[ActionSpace], upstream: &Tensor, pointer_upstream: Option<&Tensor>) -> Result<Tensor> {
        controller_vjp(self.controller, obs, prompts, upstream, pointer_upstream)
    }
}

/// For what the module sends, `obs`, of `batch`'s rows (in row order): the summed
/// cross-entropy of the expert's actions (plus, with a pointer, `pointer_loss` × its loss
/// times the rows, as in-process training weighs it), the rows whose greedy action is right,
/// and `∂(summed loss)/∂obs.joined()`.
pub fn loss_grad(rest: &mut dyn FrozenRest, obs: &Observation, batch: &Batch, pointer_loss: f64) -> Result<(f64, usize, Tensor)> {
    let n = batch.rows();
    let (emb, logits) = rest.forward(obs, &batch.prompts, &batch.action_spaces)?;
    let per = emb.elem_count() / n.max(1);
    let mut upstream = vec![0f32; emb.elem_count()];
    let (mut total, mut correct) = (0f64, 0usize);
    let spaces: BTreeSet<ActionSpace> = batch.action_spaces.iter().copied().collect();
    for space in spaces {
        let mine: Vec<usize> = (0..n).filter(|&r| batch.action_spaces[r] == space).collect();
        let idx = Tensor::from_vec(mine.iter().map(|&r| r as u32).collect::<Vec<_>>(), mine.len(), emb.device())?;
        let targets: Vec<u32> = mine.iter().map(|&r| batch.targets[r]).collect();
        let a = rest.head(space, &emb.index_select(&idx, 0)?, &targets)?;
        total += a.losses.iter().map(|&l| l as f64).sum::<f64>();
        correct += a.greedy.iter().zip(&targets).filter(|(g, t)| g == t).count();
        let g = a.grad.flatten_all()?.to_vec1::<f32>()?;
        for (k, &r) in mine.iter().enumerate() {
            upstream[r * per..(r + 1) * per].copy_from_slice(&g[k * per..(k + 1) * per]);
        }
    }
    let upstream = Tensor::from_vec(upstream, emb.dims(), emb.device())?;
    // The pointer's term, on the logits the controller answered: its gradient goes back with
    // the heads'.
    let mut pointer_upstream = None;
    if let Some(logits) = logits {
        let x = candle_core::Var::from_tensor(&logits.detach())?;
        if let Some(term) = crate::pointer::batch_loss(x.as_tensor(), batch, pointer_loss)? {
            let summed = (term * n as f64)?;
            total += summed.to_scalar::<f32>()? as f64;
            pointer_upstream = summed.backward()?.get(x.as_tensor()).cloned();
        }
        pointer_upstream = Some(pointer_upstream.map_or_else(|| x.zeros_like(), Ok)?);
    }
    Ok((total, correct, rest.vjp(obs, &batch.prompts, &batch.action_spaces, &upstream, pointer_upstream.as_ref())?))
}

/// A new perception module learning against a [`FrozenRest`].
pub struct PluggedModule<'a> {
    pub module: PerceptionModule,
    pub store: ParamStore,
    pub config: PerceptionConfig,
    pub rest: &'a mut dyn FrozenRest,
    /// The agent's frozen state decoder, for the state loss its own modules learned with.
    pub state_decoder: Option<&'a StateDecoder>,
}

impl Trainee for PluggedModule<'_> {
    fn loss(&mut self, batch: &Batch) -> Result<(Tensor, usize)> {
        let [(space, input)] = batch.groups.as_slice() else {
            return Err(ModelError::Invalid(format!("a batch for the {} module holds {} observation spaces", self.config.space, batch.groups.len())));
        };
        if *space != self.config.space {
            return Err(ModelError::Invalid(format!("a batch of {space} for the {} module", self.config.space)));
        }
        let dev = self.store.var_builder().device().clone();
        // What a graph's perception process sends: the slots too for a controller with a pointer.
        let obs = self.module.observe(input, &dev, self.config.model.pointer)?;
        let n = batch.rows() as f64;
        let (total, correct, d_obs) = loss_grad(self.rest, &obs.detach(), batch, self.config.model.pointer_loss)?;
        // A scalar whose value is the mean loss and whose gradient is the chained one.
        let surrogate = (obs.joined()? * (d_obs / n)?)?.sum_all()?;
        let mut loss = ((&surrogate - surrogate.detach())? + total / n)?;
        // The state loss as the agent's own training weighs it: the module minimises what
        // in-process training with the rest frozen would (a test holds the two equal).
        if let (Some(decoder), Some(t)) = (self.state_decoder, &batch.state_targets) {
            let t = Tensor::from_slice(t, (batch.rows(), crate::state_decoder::TARGETS), &dev)?;
            loss = (loss + (decoder.loss(&obs.pooled, &t)? * self.config.model.state_loss)?)?;
        }
        Ok((loss, correct))
    }

    fn save(&self, dir: &ModuleDir) -> Result<()> {
        let target = dir.module("perception", Some(self.config.space.name()));
        self.store.save(&target.join("model.safetensors"))?;
        write_json(&self.config, &target.join("config.json"))
    }
}

/// What `coin plug train` trains.
pub struct PlugSpec {
    pub space: ObservationSpace,
    pub data: PathBuf,
    /// The combinations of `space` to learn from.
    pub combos: Vec<Combination>,
    /// The first this many episodes of each (all, if `None`).
    pub episodes: Option<usize>,
    /// The controller's run configuration (model sizes, training settings).
    pub config: RunConfig,
    /// The controller's tokenizer.
    pub tokenizer: PathBuf,
    pub out: PathBuf,
    pub resume: bool,
    pub device: Device,
    /// The controller's token embeddings, for a Text or Symbol module to start from.
    pub token_embeddings: Option<Tensor>,
    /// The agent's state decoder ([`crate::model::load_state_decoder`]), where it was trained
    /// with the state loss (`model.state_loss`): the module learns with that loss too.
    pub state_decoder: Option<StateDecoder>,
}

/// The state decoder of the agent in `base` (`manifest` its run), frozen, where it was trained
/// with the state loss; `None` where it was not.
pub fn state_decoder_of(base: &RunDir, manifest: &RunManifest, device: &Device) -> Result<Option<StateDecoder>> {
    if manifest.config.model.state_loss <= 0.0 {
        return Ok(None);
    }
    crate::model::load_state_decoder(&manifest.modules(base)?.module("state_decoder", None), device).map(Some)
}

/// Trains a fresh perception module of `spec.space` against `rest`; its run folder holds that
/// module alone (with the tokenizer and a manifest), checkpointed every epoch.
pub fn train_plugged(spec: &PlugSpec, rest: &mut dyn FrozenRest, on_event: &mut dyn FnMut(Event), stop: &AtomicBool) -> Result<RunManifest> {
    if let Some(c) = spec.combos.iter().find(|c| c.obs != spec.space) {
        return Err(ModelError::Invalid(format!("{c} is not a combination of {}", spec.space)));
    }
    let data = Dataset::open(&spec.data)?;
    let data_sha = sha256_file(&data.dir.join(coin_env::dataset::MANIFEST))?;
    let run = RunDir(spec.out.clone());
    let cfg = spec.config.clone();
    let tokenizer = CoinTokenizer::from_file(&spec.tokenizer)?;
    let mut manifest = if spec.resume {
        let m = RunManifest::read(&run)?;
        if m.dataset.manifest_sha256 != data_sha || m.observation_spaces != [spec.space] {
            return Err(ModelError::Invalid(format!(
                "the run in {} is not a {} module trained on {}; resume with the same --space and --data",
                run.0.display(),
                spec.space,
                data.dir.display()
            )));
        }
        m
    } else {
        if run.manifest().exists() {
            return Err(ModelError::Invalid(format!("{} already holds a run; add --resume to go on with it, or choose another --out", run.0.display())));
        }
        RunManifest {
            format_version: RUN_FORMAT_VERSION,
            coin_version: env!("CARGO_PKG_VERSION").into(),
            config: cfg.clone(),
            combos: spec.combos.iter().map(|c| c.to_string()).collect(),
            inherited: vec![],
            observation_spaces: vec![spec.space],
            action_spaces: vec![],
            dataset: DatasetRef {
                dir: data.dir.display().to_string(),
                manifest_sha256: data_sha,
                training_samples: 0,
                validation_samples: 0,
                episodes_per_combo: spec.episodes,
            },
            init: None,
            train_parts: Some(vec![format!("perception:{}", spec.space), format!("adapter:{}", spec.space)]),
            freeze_parts: vec![],
            parameters: 0,
            trainable_parameters: 0,
            epochs_done: 0,
            checkpoint: None,
            history: vec![],
        }
    };
    let id = ModuleId::Perception(spec.space);
    let store = match &manifest.checkpoint {
        Some(_) => {
            let dir = manifest.modules(&run)?.module("perception", Some(spec.space.name()));
            ParamStore::from_safetensors(&id.name(), &dir.join("model.safetensors"), &[], &spec.device)?
        }
        None => match (&cfg.model.resnet18_weights, spec.space.is_image()) {
            (Some(path), true) => ParamStore::from_safetensors(&id.name(), std::path::Path::new(path), &[], &spec.device)?
                .renamed(crate::perception::image::BACKBONE_PREFIX)
                .drawing_missing(cfg.train.seed, &[""]),
            _ => ParamStore::seeded(&id.name(), cfg.train.seed, &spec.device),
        },
    }
    .freezing(&[crate::perception::image::BACKBONE_PREFIX]);
    let config = PerceptionConfig { space: spec.space, d: cfg.d(), vocab_size: cfg.controller.vocab_size, model: cfg.model.clone() };
    let module = PerceptionModule::new(store.var_builder(), spec.space, config.d, config.vocab_size, &config.model)?;
    if let (None, Some(table), true) = (&manifest.checkpoint, &spec.token_embeddings, spec.space.is_text()) {
        // As in process: Text and Symbol start from the controller's token embeddings.
        store.set("encoder.wte.weight", &table.to_device(&spec.device)?)?;
    }

    let mut encoder = BatchEncoder::new(tokenizer.clone(), cfg.model.image_size)?.for_pointer_of(&cfg.model);
    encoder.state_targets = spec.state_decoder.is_some() && cfg.model.state_loss > 0.0;
    let mut set = SampleSet::load_first(&data, &spec.combos, &encoder, spec.episodes)?;
    let (mut train_idx, val_idx) = set.split(cfg.train.validation, cfg.train.seed);
    if train_idx.is_empty() {
        return Err(ModelError::Invalid("no training samples: every episode went to validation".into()));
    }
    if !spec.resume {
        // As a run of the whole agent: the preset's least steps, from the data.
        let budget = cfg.train.budget(train_idx.len().div_ceil(cfg.train.batch_size));
        manifest.config.train.epochs = budget.epochs;
        on_event(Event::Budget(budget));
    }
    let mut opt = AdamW::new(store.trainable(), cfg.train.weight_decay)?;
    if let Some(c) = &manifest.checkpoint {
        opt.load(&run.0.join(c).join("optimizer.safetensors"))?;
    }
    std::fs::create_dir_all(&run.0).map_err(|e| ModelError::io("create", &run.0, e))?;
    tokenizer.save(&run.tokenizer())?;
    manifest.dataset.training_samples = train_idx.len();
    manifest.dataset.validation_samples = val_idx.len();
    manifest.parameters = store.count();
    manifest.trainable_parameters = store.trainable().iter().map(|(_, v)| v.elem_count()).sum();
    write_json(&manifest, &run.manifest())?;
    let mut trainee = PluggedModule { module, store, config, rest, state_decoder: spec.state_decoder.as_ref() };
    fit(&mut trainee, &mut opt, &mut manifest, &run, &encoder, &mut set, (&mut train_idx, &val_idx), on_event, stop)?;
    Ok(manifest)
}
