//! The COIN agent assembled: a perception module (with adapter) per observation space, the
//! shared controller, an action head per action space; each with its own parameter store, so
//! each is saved, loaded, frozen and swapped alone.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::str::FromStr;

use candle_core::{DType, Device, Tensor, Var};
use coin_env::{ActionSpace, ObservationSpace};
use serde::{Deserialize, Serialize};

use crate::action_head::ActionHead;
use crate::batch::Batch;
use crate::checkpoint::{ModuleDir, read_json, write_json};
use crate::config::{Gpt2Config, ModelConfig, RunConfig};
use crate::controller::{Controller, ControllerInit, TokenOrder};
use crate::error::{ModelError, Result};
use crate::params::ParamStore;
use crate::perception::{ObsInput, Observation, PerceptionModule};
use crate::state_decoder::StateDecoder;
use crate::subgoal::SubgoalDecoder;

/// A module of the agent, as named on the command line and in run folders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ModuleId {
    Controller,
    Perception(ObservationSpace),
    ActionHead(ActionSpace),
    /// The auxiliary state decoder (training only; see [`crate::state_decoder`]).
    StateDecoder,
    /// The auxiliary subgoal decoder (training only; see [`crate::subgoal`]).
    SubgoalDecoder,
}

impl ModuleId {
    pub fn name(self) -> String {
        match self {
            ModuleId::Controller => "controller".into(),
            ModuleId::Perception(s) => format!("perception:{s}"),
            ModuleId::ActionHead(s) => format!("action_head:{s}"),
            ModuleId::StateDecoder => "state_decoder".into(),
            ModuleId::SubgoalDecoder => "subgoal_decoder".into(),
        }
    }
}

/// A part that can learn or be frozen: `controller`, `action_heads` or `action_head:SPACE`,
/// `perception` or `perception:SPACE` (the encoders), `adapters` or `adapter:SPACE`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Controller,
    ActionHeads(Option<ActionSpace>),
    Perception(Option<ObservationSpace>),
    Adapters(Option<ObservationSpace>),
}

impl FromStr for Part {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        let (kind, space) = match s.split_once(':') {
            Some((k, sp)) => (k, Some(sp)),
            None => (s, None),
        };
        let obs = |sp: Option<&str>| sp.map(|x| x.parse::<ObservationSpace>().map_err(|e| e.to_string())).transpose();
        let act = |sp: Option<&str>| sp.map(|x| x.parse::<ActionSpace>().map_err(|e| e.to_string())).transpose();
        match kind {
            "controller" if space.is_none() => Ok(Part::Controller),
            "action_heads" | "action_head" => Ok(Part::ActionHeads(act(space)?)),
            "perception" => Ok(Part::Perception(obs(space)?)),
            "adapters" | "adapter" => Ok(Part::Adapters(obs(space)?)),
            _ => Err(format!(
                "unknown part '{s}'; expected controller, action_heads, action_head:SPACE, perception, perception:SPACE, adapters or adapter:SPACE"
            )),
        }
    }
}

impl Part {
    fn covers(self, other: Part) -> bool {
        match (self, other) {
            (Part::Controller, Part::Controller) => true,
            (Part::ActionHeads(a), Part::ActionHeads(b)) => a.is_none() || a == b,
            (Part::Perception(a), Part::Perception(b)) => a.is_none() || a == b,
            (Part::Adapters(a), Part::Adapters(b)) => a.is_none() || a == b,
            _ => false,
        }
    }
}

/// Which parts learn: everything, only those of `--train`, or all but those of `--freeze`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Learning {
    pub train: Option<Vec<Part>>,
    pub freeze: Vec<Part>,
}

impl Learning {
    /// Nothing learns (evaluation, serving).
    pub fn none() -> Learning {
        Learning { train: Some(Vec::new()), freeze: Vec::new() }
    }

    pub fn learns(&self, part: Part) -> bool {
        let listed = |parts: &[Part]| parts.iter().any(|p| p.covers(part));
        match &self.train {
            Some(parts) => listed(parts),
            None => !listed(&self.freeze),
        }
    }
}

/// A perception module's `config.json`: enough to build it alone (ours only, so a field it does
/// not know is a mistake).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    pub space: ObservationSpace,
    pub d: usize,
    pub vocab_size: usize,
    pub model: ModelConfig,
}

/// An action head's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionHeadConfig {
    pub space: ActionSpace,
    pub input: usize,
    pub hidden: usize,
    pub actions: usize,
}

/// The controller's `config.json`: Hugging Face's GPT-2 fields, and COIN's beside them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    #[serde(flatten)]
    pub gpt2: Gpt2Config,
    pub coin_obs_tokens: usize,
    pub coin_action_tokens: usize,
    #[serde(default)]
    pub coin_token_order: TokenOrder,
    #[serde(default)]
    pub coin_prefix_attention: bool,
    #[serde(default)]
    pub coin_fixed_positions: bool,
    #[serde(default)]
    pub coin_pointer: bool,
    #[serde(default)]
    pub coin_pointer_read: crate::pointer::PointerRead,
}

/// Loads the perception module of `space` alone from its folder.
pub fn load_perception(dir: &Path, device: &Device, frozen: bool) -> Result<(PerceptionModule, ParamStore)> {
    let cfg: PerceptionConfig = read_json(&dir.join("config.json"), "perception module config")?;
    in_its_folder(dir, cfg.space.name(), |s| s.parse::<ObservationSpace>().is_ok())?;
    let store = ParamStore::from_safetensors(&ModuleId::Perception(cfg.space).name(), &dir.join("model.safetensors"), &[], device)?;
    let store = if frozen { store.freezing(&[""]) } else { store };
    let m = PerceptionModule::new(store.var_builder(), cfg.space, cfg.d, cfg.vocab_size, &cfg.model).map_err(|e| at(dir, e))?;
    all_used(dir, &store, |_| true)?;
    Ok((m, store))
}

/// Loads an action head alone from its folder.
pub fn load_action_head(dir: &Path, device: &Device, frozen: bool) -> Result<(ActionHead, ParamStore)> {
    let cfg: ActionHeadConfig = read_json(&dir.join("config.json"), "action head config")?;
    in_its_folder(dir, cfg.space.name(), |s| s.parse::<ActionSpace>().is_ok())?;
    let store = ParamStore::from_safetensors(&ModuleId::ActionHead(cfg.space).name(), &dir.join("model.safetensors"), &[], device)?;
    let store = if frozen { store.freezing(&[""]) } else { store };
    let h = ActionHead::new(store.var_builder(), cfg.space, cfg.input, cfg.hidden).map_err(|e| at(dir, e))?;
    all_used(dir, &store, |_| true)?;
    Ok((h, store))
}

/// The sizes an auxiliary decoder's `config.json` holds.
#[derive(Serialize, Deserialize)]
struct DecoderConfig {
    input: usize,
    hidden: usize,
}

/// Loads a run's state decoder alone from its folder, frozen: a module trained later against
/// the frozen controller learns, through it, to put the state where the agent's own modules do.
pub fn load_state_decoder(dir: &Path, device: &Device) -> Result<StateDecoder> {
    let cfg: DecoderConfig = read_json(&dir.join("config.json"), "state decoder config")?;
    let store = ParamStore::from_safetensors(&ModuleId::StateDecoder.name(), &dir.join("model.safetensors"), &[], device)?.freezing(&[""]);
    let d = StateDecoder::new(store.var_builder(), cfg.input, cfg.hidden).map_err(|e| at(dir, e))?;
    all_used(dir, &store, |_| true)?;
    Ok(d)
}

/// Loads the controller alone from its folder (ours, or a Hugging Face GPT-2 one, whose
/// `transformer.` prefix is dropped, whose action queries are drawn from `seed`, and whose
/// COIN settings come from `defaults`).
pub fn load_controller(dir: &Path, device: &Device, frozen: bool, defaults: &ModelConfig, seed: u64) -> Result<(Controller, ParamStore)> {
    let text = std::fs::read_to_string(dir.join("config.json")).map_err(|e| ModelError::io("read", &dir.join("config.json"), e))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ModelError::Config { path: dir.join("config.json"), what: "controller config", reason: e.to_string() })?;
    let gpt2 = Gpt2Config::read(&dir.join("config.json"))?;
    let obs = value.get("coin_obs_tokens").and_then(|v| v.as_u64()).map_or(defaults.obs_tokens, |v| v as usize);
    let act = value.get("coin_action_tokens").and_then(|v| v.as_u64()).map_or(defaults.action_tokens, |v| v as usize);
    // COIN's settings, absent from a Hugging Face GPT-2's config: then the defaults'.
    let order = coin_setting(dir, &value, "coin_token_order", defaults.token_order)?;
    let read = coin_setting(dir, &value, "coin_pointer_read", defaults.pointer_read)?;
    let pointer = coin_setting(dir, &value, "coin_pointer", defaults.pointer)?.then_some(read);
    let prefix_attention = coin_setting(dir, &value, "coin_prefix_attention", defaults.prefix_attention)?;
    let fixed_positions = coin_setting(dir, &value, "coin_fixed_positions", defaults.fixed_positions)?;
    // A Hugging Face GPT-2 has neither action queries nor a pointer: they are drawn fresh.
    let fresh: &[&str] = if value.get("coin_pointer").is_none() { &["action_queries", "pointer."] } else { &["action_queries"] };
    let store = ParamStore::from_safetensors("controller", &dir.join("model.safetensors"), &["transformer."], device)?.drawing_missing(seed, fresh);
    let store = if frozen { store.freezing(&[""]) } else { store };
    let init = ControllerInit { pointer, ..ControllerInit::of(defaults) };
    let mut c = Controller::new(store.var_builder(), &gpt2, obs, act, order, init).map_err(|e| at(dir, e))?;
    (c.prefix_attention, c.fixed_positions) = (prefix_attention, fixed_positions);
    // Only whole layers past n_layer: a Hugging Face checkpoint also holds its tied head and,
    // in each layer, the attention's mask buffers.
    let past_the_last =
        |n: &str| n.strip_prefix("h.").and_then(|r| r.split('.').next()).and_then(|i| i.parse::<usize>().ok()).is_some_and(|i| i >= gpt2.n_layer);
    all_used(dir, &store, past_the_last)?;
    Ok((c, store))
}

/// A COIN setting of a controller's config.json, `default` where it is absent.
fn coin_setting<T: serde::de::DeserializeOwned>(dir: &Path, config: &serde_json::Value, key: &str, default: T) -> Result<T> {
    match config.get(key) {
        Some(v) => serde_json::from_value(v.clone()).map_err(|e| ModelError::Config {
            path: dir.join("config.json"),
            what: "controller config",
            reason: format!("{key}: {v}: {e}"),
        }),
        None => Ok(default),
    }
}

/// Refuses a module whose folder (`perception/SPACE`, `action_head/SPACE`) names another space
/// than its config: a module copied into the wrong folder would serve the wrong stream.
fn in_its_folder(dir: &Path, space: &str, is_space: impl Fn(&str) -> bool) -> Result<()> {
    match dir.file_name().and_then(|f| f.to_str()) {
        Some(folder) if folder != space && is_space(folder) => {
            Err(ModelError::Checkpoint { path: dir.to_path_buf(), reason: format!("its config.json says it is a {space} module, in the folder of {folder}") })
        }
        _ => Ok(()),
    }
}

/// Refuses a checkpoint holding tensors (those `counts` picks) that the config builds no layer
/// for: a checkpoint of a larger or another model.
fn all_used(dir: &Path, store: &ParamStore, counts: impl Fn(&str) -> bool) -> Result<()> {
    let unused: Vec<String> = store.unused().into_iter().filter(|n| counts(n)).collect();
    if unused.is_empty() {
        return Ok(());
    }
    let shown = unused.iter().take(4).map(String::as_str).collect::<Vec<_>>().join(", ");
    Err(ModelError::Checkpoint {
        path: dir.to_path_buf(),
        reason: format!("its config builds no layer for {} of its tensors ({shown}); the config belongs to another model", unused.len()),
    })
}

/// Names the checkpoint folder in an error from building a module out of it.
fn at(dir: &Path, e: ModelError) -> ModelError {
    match e {
        ModelError::Candle(c) => ModelError::Checkpoint { path: dir.to_path_buf(), reason: c.to_string() },
        other => other,
    }
}

/// Where the agent's modules come from.
pub enum Source<'a> {
    /// All drawn fresh from the run configuration's seed.
    Fresh,
    /// From a module folder; modules it lacks are drawn fresh if `fill` is set, else an error.
    Run { dir: &'a ModuleDir, fill: bool },
}

/// [`CoinModel::inspect`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Inspection {
    pub controller: Vec<crate::controller::LayerReport>,
    pub adapter_entropy: BTreeMap<String, f64>,
}

pub struct CoinModel {
    pub config: RunConfig,
    pub controller: Controller,
    pub perception: BTreeMap<ObservationSpace, PerceptionModule>,
    pub heads: BTreeMap<ActionSpace, ActionHead>,
    /// Present when the configuration weighs a state loss.
    pub state_decoder: Option<StateDecoder>,
    /// Present when the configuration weighs a subgoal loss.
    pub subgoal_decoder: Option<SubgoalDecoder>,
    pub stores: BTreeMap<ModuleId, ParamStore>,
    pub device: Device,
}

impl CoinModel {
    /// Builds the agent for the given spaces.
    pub fn build(
        config: &RunConfig,
        obs: &BTreeSet<ObservationSpace>,
        actions: &BTreeSet<ActionSpace>,
        source: Source,
        learning: &Learning,
        device: &Device,
    ) -> Result<CoinModel> {
        let seed = config.train.seed;
        let d = config.d();
        let q = config.model.action_tokens;
        let mut stores = BTreeMap::new();
        let existing = |kind: &str, space: Option<&str>| match &source {
            Source::Run { dir, .. } => {
                let m = dir.module(kind, space);
                m.join("model.safetensors").exists().then_some(m)
            }
            Source::Fresh => None,
        };
        let missing = |what: String| -> Result<()> {
            match &source {
                Source::Run { dir, fill: false } => Err(ModelError::Invalid(format!("the run in {} has no {what}; train one with --init", dir.0.display()))),
                _ => Ok(()),
            }
        };

        let frozen_all = |learns: bool| if learns { vec![] } else { vec![""] };
        let (controller, cstore) = match existing("controller", None) {
            Some(dir) => load_controller(&dir, device, !learning.learns(Part::Controller), &config.model, seed)?,
            None => {
                missing("controller".into())?;
                let store = ParamStore::seeded("controller", seed, device).freezing(&frozen_all(learning.learns(Part::Controller)));
                let mut c = Controller::new(
                    store.var_builder(),
                    &config.controller,
                    config.model.obs_tokens,
                    q,
                    config.model.token_order,
                    ControllerInit::of(&config.model),
                )?;
                (c.prefix_attention, c.fixed_positions) = (config.model.prefix_attention, config.model.fixed_positions);
                (c, store)
            }
        };
        stores.insert(ModuleId::Controller, cstore);

        let mut perception = BTreeMap::new();
        for &space in obs {
            let id = ModuleId::Perception(space);
            let mut frozen = Vec::new();
            if !learning.learns(Part::Perception(Some(space))) {
                frozen.push("encoder.");
            }
            if !learning.learns(Part::Adapters(Some(space))) {
                frozen.push("adapter.");
            }
            // A pretrained image trunk never learns.
            frozen.push(crate::perception::image::BACKBONE_PREFIX);
            let (module, store) = match existing("perception", Some(space.name())) {
                Some(dir) => {
                    let cfg: PerceptionConfig = read_json(&dir.join("config.json"), "perception module config")?;
                    if cfg.d != d || cfg.space != space {
                        return Err(ModelError::Checkpoint {
                            path: dir.clone(),
                            reason: format!("it is a {} module of width {}, this model needs {space} of width {d}", cfg.space, cfg.d),
                        });
                    }
                    let store = ParamStore::from_safetensors(&id.name(), &dir.join("model.safetensors"), &[], device)?.freezing(&frozen);
                    let m = PerceptionModule::new(store.var_builder(), space, d, config.controller.vocab_size, &cfg.model).map_err(|e| at(&dir, e))?;
                    (m, store)
                }
                None => {
                    missing(id.name())?;
                    let store = match (&config.model.resnet18_weights, space.is_image()) {
                        (Some(path), true) => ParamStore::from_safetensors(&id.name(), Path::new(path), &[], device)?
                            .renamed(crate::perception::image::BACKBONE_PREFIX)
                            .drawing_missing(seed, &[""]),
                        _ => ParamStore::seeded(&id.name(), seed, device),
                    }
                    .freezing(&frozen);
                    let m = PerceptionModule::new(store.var_builder(), space, d, config.controller.vocab_size, &config.model)?;
                    if space.is_text() {
                        // Text and Symbol start from the controller's token embeddings.
                        let wte = (controller.token_embeddings().detach() * config.model.token_embedding_scale)?;
                        store.set("encoder.wte.weight", &wte)?;
                    }
                    if config.model.zero_encoder_biases {
                        for (name, var) in store.vars() {
                            let is_norm = name.contains(".ln.");
                            if name.starts_with("encoder.")
                                && name.ends_with(".bias")
                                && !is_norm
                                && !name.starts_with(crate::perception::image::BACKBONE_PREFIX)
                            {
                                store.set(&name, &var.zeros_like()?)?;
                            }
                        }
                    }
                    (m, store)
                }
            };
            perception.insert(space, module);
            stores.insert(id, store);
        }

        let mut heads = BTreeMap::new();
        for &space in actions {
            let id = ModuleId::ActionHead(space);
            let frozen = frozen_all(learning.learns(Part::ActionHeads(Some(space))));
            let (head, store) = match existing("action_head", Some(space.name())) {
                Some(dir) => {
                    let store = ParamStore::from_safetensors(&id.name(), &dir.join("model.safetensors"), &[], device)?.freezing(&frozen);
                    let h = ActionHead::new(store.var_builder(), space, q * d, config.model.head_hidden).map_err(|e| at(&dir, e))?;
                    (h, store)
                }
                None => {
                    missing(id.name())?;
                    let store = ParamStore::seeded(&id.name(), seed, device).freezing(&frozen);
                    (ActionHead::new(store.var_builder(), space, q * d, config.model.head_hidden)?, store)
                }
            };
            heads.insert(space, head);
            stores.insert(id, store);
        }
        // The auxiliary decoders learn with the controller. A run that had none (or an older
        // one) starts a fresh decoder.
        let mut decoder_store = |id: ModuleId| -> Result<ParamStore> {
            let store = match existing(&id.name(), None) {
                Some(dir) => ParamStore::from_safetensors(&id.name(), &dir.join("model.safetensors"), &[], device)?,
                None => ParamStore::seeded(&id.name(), seed, device),
            }
            .freezing(&frozen_all(learning.learns(Part::Controller)));
            stores.insert(id, store.clone());
            Ok(store)
        };
        let state_decoder = match config.model.state_loss > 0.0 {
            true => Some(StateDecoder::new(decoder_store(ModuleId::StateDecoder)?.var_builder(), config.model.obs_tokens * d, config.model.head_hidden * 4)?),
            false => None,
        };
        let subgoal_decoder = match config.model.subgoal_loss > 0.0 {
            true => Some(SubgoalDecoder::new(decoder_store(ModuleId::SubgoalDecoder)?.var_builder(), q * d, config.model.head_hidden * 4)?),
            false => None,
        };
        Ok(CoinModel { config: config.clone(), controller, perception, heads, state_decoder, subgoal_decoder, stores, device: device.clone() })
    }

    /// Sets each learning action head's output bias to `log_priors` of its space, where given.
    pub fn start_heads_at(&self, log_priors: &BTreeMap<ActionSpace, Vec<f32>>) -> Result<()> {
        for (space, prior) in log_priors {
            let Some(store) = self.stores.get(&ModuleId::ActionHead(*space)) else { continue };
            if let Some((_, bias)) = store.trainable().into_iter().find(|(n, _)| n == "out.bias") {
                bias.set(&Tensor::from_slice(prior, prior.len(), &self.device)?)?;
            }
        }
        Ok(())
    }

    /// Every parameter that learns, named `module/tensor`.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.stores.iter().flat_map(|(id, s)| s.trainable().into_iter().map(move |(n, v)| (format!("{}/{n}", id.name()), v))).collect()
    }

    /// Scalars in all modules.
    pub fn parameter_count(&self) -> usize {
        self.stores.values().map(|s| s.count()).sum()
    }

    /// Writes every module into the run folder.
    pub fn save(&self, run: &ModuleDir) -> Result<()> {
        let d = self.config.d();
        for (id, store) in &self.stores {
            let (dir, config) = match *id {
                ModuleId::Controller => {
                    let c = ControllerConfig {
                        gpt2: self.controller.cfg.clone(),
                        coin_obs_tokens: self.config.model.obs_tokens,
                        coin_action_tokens: self.config.model.action_tokens,
                        coin_token_order: self.controller.token_order,
                        coin_prefix_attention: self.controller.prefix_attention,
                        coin_fixed_positions: self.controller.fixed_positions,
                        coin_pointer: self.controller.pointer.is_some(),
                        coin_pointer_read: self.controller.pointer.as_ref().map_or_else(Default::default, |p| p.read()),
                    };
                    (run.module("controller", None), serde_json::to_value(c))
                }
                ModuleId::Perception(space) => {
                    let c = PerceptionConfig { space, d, vocab_size: self.controller.cfg.vocab_size, model: self.config.model.clone() };
                    (run.module("perception", Some(space.name())), serde_json::to_value(c))
                }
                ModuleId::StateDecoder => {
                    let c = DecoderConfig { input: self.config.model.obs_tokens * d, hidden: self.config.model.head_hidden * 4 };
                    (run.module("state_decoder", None), serde_json::to_value(c))
                }
                ModuleId::SubgoalDecoder => {
                    let c = DecoderConfig { input: self.config.model.action_tokens * d, hidden: self.config.model.head_hidden * 4 };
                    (run.module("subgoal_decoder", None), serde_json::to_value(c))
                }
                ModuleId::ActionHead(space) => {
                    let c = ActionHeadConfig {
                        space,
                        input: self.config.model.action_tokens * d,
                        hidden: self.config.model.head_hidden,
                        actions: space.num_actions(),
                    };
                    (run.module("action_head", Some(space.name())), serde_json::to_value(c))
                }
            };
            store.save(&dir.join("model.safetensors"))?;
            write_json(&config.expect("configs serialize"), &dir.join("config.json"))?;
        }
        Ok(())
    }

    /// What the controller reads of the batch's rows (in row order): the observation
    /// embeddings, and with a pointer the slots.
    fn observe(&self, batch: &Batch) -> Result<Observation> {
        let slots = self.controller.pointer.is_some();
        let parts = self.per_group(batch, |m, input, instruction| m.observe_with(input, &self.device, slots, instruction))?;
        Observation::cat(&parts)
    }

    /// `f` of each group of the batch with its module and, for a module with FiLM
    /// (`ModelConfig::film`), its rows' instructions `[n, d]`.
    fn per_group<T>(&self, batch: &Batch, f: impl Fn(&PerceptionModule, &ObsInput, Option<&Tensor>) -> Result<T>) -> Result<Vec<T>> {
        let all = self.instructions(batch)?;
        let mut at = 0;
        let mut out = Vec::with_capacity(batch.groups.len());
        for (space, input) in &batch.groups {
            let m = self.perception.get(space).ok_or_else(|| ModelError::Invalid(format!("this agent has no perception module for {space}")))?;
            let instruction = all.as_ref().filter(|_| m.reads_instruction()).map(|t| t.narrow(0, at, input.len())).transpose()?;
            out.push(f(m, input, instruction.as_ref())?);
            at += input.len();
        }
        Ok(out)
    }

    /// Each row's instruction `[rows, d]` for FiLM: the controller's hidden states over its
    /// prompt alone, averaged (a mean of the token embeddings would not tell `Go to (2, 3).`
    /// from `Go to (3, 2).`); `None` where no module reads it.
    fn instructions(&self, batch: &Batch) -> Result<Option<Tensor>> {
        if !self.perception.values().any(PerceptionModule::reads_instruction) {
            return Ok(None);
        }
        let p = &batch.prompts;
        let (b, w) = (p.lens.len(), p.width);
        let ids = Tensor::from_slice(&p.ids, b * w, &self.device)?;
        let tokens = self.controller.token_embeddings().index_select(&ids, 0)?.reshape((b, w, ()))?;
        // Causal: the padding after a prompt changes none of its states.
        let tokens = self.controller.transform(&tokens, &[])?;
        let mut mean = vec![0f32; b * w];
        for (r, &n) in p.lens.iter().enumerate() {
            mean[r * w..r * w + n].fill(1.0 / n.max(1) as f32);
        }
        Ok(Some(Tensor::from_vec(mean, (b, 1, w), &self.device)?.matmul(&tokens)?.squeeze(1)?))
    }

    /// The observation embeddings `[rows, L, d]`, the action embeddings `[rows, action_tokens,
    /// d]` and, with a pointer, its logits over the slots `[rows, S]`.
    pub fn embed(&self, batch: &Batch) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let o = self.observe(batch)?;
        let (emb, logits) = self.controller.forward_observed(&o, &batch.prompts)?;
        Ok((o.pooled, emb, logits))
    }

    /// The pointer's probabilities over the slots `[rows, S]` (no gradient), for looking into
    /// where it points; `None` without a pointer.
    pub fn pointer_weights(&self, batch: &Batch) -> Result<Option<Tensor>> {
        match self.embed(batch)?.2 {
            Some(logits) => Ok(Some(crate::nn::softmax(&logits.detach(), 1)?)),
            None => Ok(None),
        }
    }

    /// Inside the agent on a batch: each controller layer's [`LayerReport`], and per observation
    /// space the entropy of its adapter's pooling over the positions that hold something, as a
    /// share of the most it could be (1: every pooled vector an even mean, 0: each one
    /// position), averaged over rows and pooled vectors.
    pub fn inspect(&self, batch: &Batch) -> Result<Inspection> {
        let mut adapter_entropy = BTreeMap::new();
        let weights = self.per_group(batch, |m, input, instruction| m.adapter_weights(input, &self.device, instruction))?;
        for ((space, _), (alpha, mask)) in batch.groups.iter().zip(weights) {
            let (n, lo, outputs) = alpha.dims3()?;
            let (alpha, mask) = (alpha.flatten_all()?.to_vec1::<f32>()?, mask.flatten_all()?.to_vec1::<f32>()?);
            let (mut sum, mut count) = (0f64, 0usize);
            for r in 0..n {
                let held = mask[r * lo..(r + 1) * lo].iter().filter(|&&m| m > 0.0).count();
                if held < 2 {
                    continue;
                }
                for j in 0..outputs {
                    let h: f64 = (0..lo).map(|i| alpha[(r * lo + i) * outputs + j] as f64).filter(|&w| w > 0.0).map(|w| -w * w.ln()).sum();
                    sum += h / (held as f64).ln();
                    count += 1;
                }
            }
            if count > 0 {
                adapter_entropy.insert(space.to_string(), sum / count as f64);
            }
        }
        Ok(Inspection { controller: self.controller.inspect(&self.observe(batch)?.pooled, &batch.prompts)?, adapter_entropy })
    }

    /// Logits per action space for the batch's rows: `(space, rows, [rows, actions])`.
    pub fn logits(&self, batch: &Batch) -> Result<Vec<(ActionSpace, Vec<usize>, Tensor)>> {
        self.logits_of(batch, &self.embed(batch)?.1)
    }

    /// The heads' logits of the action embeddings `emb` `[rows, action_tokens, d]`.
    fn logits_of(&self, batch: &Batch, emb: &Tensor) -> Result<Vec<(ActionSpace, Vec<usize>, Tensor)>> {
        let dev = &self.device;
        let mut out = Vec::new();
        for (space, head) in &self.heads {
            let rows: Vec<usize> = (0..batch.rows()).filter(|&r| batch.action_spaces[r] == *space).collect();
            if rows.is_empty() {
                continue;
            }
            let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), dev)?;
            out.push((*space, rows, head.forward(&emb.index_select(&idx, 0)?)?));
        }
        let covered: usize = out.iter().map(|(_, r, _)| r.len()).sum();
        if covered != batch.rows() {
            let missing: BTreeSet<_> = batch.action_spaces.iter().filter(|a| !self.heads.contains_key(a)).collect();
            return Err(ModelError::Invalid(format!("this agent has no action head for {missing:?}")));
        }
        Ok(out)
    }

    /// The mean cross-entropy over the batch's rows (plus the weighted state and subgoal losses,
    /// where the model has their decoders and the batch their targets), and how many rows the
    /// logits get right.
    pub fn loss(&self, batch: &Batch) -> Result<(Tensor, usize)> {
        // Summed in this order, so a run without a term adds up as it did before the term existed.
        let mut terms: Vec<Tensor> = Vec::new();
        let mut correct = 0;
        let (obs, emb, pointer) = self.embed(batch)?;
        if let (Some(decoder), Some(t)) = (&self.state_decoder, &batch.state_targets) {
            let t = Tensor::from_slice(t, (batch.rows(), crate::state_decoder::TARGETS), &self.device)?;
            terms.push((decoder.loss(&obs, &t)? * self.config.model.state_loss)?);
        }
        terms.extend(self.align_loss(batch, &obs)?);
        if let (Some(decoder), Some((rows, cells))) = (&self.subgoal_decoder, &batch.subgoals)
            && !rows.is_empty()
        {
            let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), &self.device)?;
            let t = Tensor::from_slice(cells, cells.len(), &self.device)?;
            // Weighted by the share of rows that have one, as each head's loss is.
            let share = rows.len() as f64 / batch.rows() as f64;
            terms.push((decoder.loss(&emb.index_select(&idx, 0)?, &t)? * (self.config.model.subgoal_loss * share))?);
        }
        if let Some(logits) = &pointer {
            terms.extend(crate::pointer::batch_loss(logits, batch, self.config.model.pointer_loss)?);
        }
        for (_, rows, logits) in self.logits_of(batch, &emb)? {
            let targets: Vec<u32> = rows.iter().map(|&r| batch.targets[r]).collect();
            let t = Tensor::from_vec(targets.clone(), targets.len(), &self.device)?;
            terms.push((candle_nn::loss::cross_entropy(&logits, &t)? * (rows.len() as f64 / batch.rows() as f64))?);
            let pred = logits.argmax(1)?.to_vec1::<u32>()?;
            correct += pred.iter().zip(&targets).filter(|(p, t)| p == t).count();
        }
        let mut terms = terms.into_iter();
        let first = match terms.next() {
            Some(t) => t,
            None => Tensor::zeros((), DType::F32, &self.device)?,
        };
        let loss = terms.try_fold(first, |sum, t| sum + t)?;
        Ok((loss, correct))
    }

    /// The weighted alignment loss: the squared distance of every non-Grid row's embedding to
    /// Grid's embedding of its state (held fixed), over the latter's mean square, so the weight
    /// means the same whatever the embeddings' scale. `None` where the batch has no such rows.
    fn align_loss(&self, batch: &Batch, obs: &Tensor) -> Result<Option<Tensor>> {
        let weight = self.config.model.align_loss;
        let Some((rows, grid)) = batch.grid_anchor.as_ref().filter(|(rows, _)| weight > 0.0 && !rows.is_empty()) else {
            return Ok(None);
        };
        let m = (self.perception.get(&ObservationSpace::Grid))
            .ok_or_else(|| ModelError::Invalid("align_loss needs a Grid perception module to align to".into()))?;
        let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), &self.device)?;
        let instruction = self.instructions(batch)?.filter(|_| m.reads_instruction()).map(|t| t.index_select(&idx, 0)).transpose()?;
        let target = m.observe_with(grid, &self.device, false, instruction.as_ref())?.pooled.detach();
        let gap = (obs.index_select(&idx, 0)? - &target)?.sqr()?.mean_all()?;
        let scale = target.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
        Ok(Some((gap * (weight / scale.max(1e-8)))?))
    }

    /// Each row's cross-entropy, in row order (no gradient).
    pub fn row_losses(&self, batch: &Batch) -> Result<Vec<f32>> {
        let mut losses = vec![0f32; batch.rows()];
        for (_, rows, logits) in self.logits(batch)? {
            let logp = candle_nn::ops::log_softmax(&logits.detach(), 1)?.to_vec2::<f32>()?;
            for (r, lp) in rows.into_iter().zip(logp) {
                losses[r] = -lp[batch.targets[r] as usize];
            }
        }
        Ok(losses)
    }

    /// Every row's action logits, in row order (each as long as its action space).
    pub fn row_logits(&self, batch: &Batch) -> Result<Vec<Vec<f32>>> {
        let mut out = vec![Vec::new(); batch.rows()];
        for (_, rows, logits) in self.logits(batch)? {
            for (r, l) in rows.into_iter().zip(logits.to_vec2::<f32>()?) {
                out[r] = l;
            }
        }
        Ok(out)
    }

    /// The greedy action of every row, in row order.
    pub fn act(&self, batch: &Batch) -> Result<Vec<u8>> {
        let mut actions = vec![0u8; batch.rows()];
        for (_, rows, logits) in self.logits(batch)? {
            let pred = logits.argmax(1)?.to_vec1::<u32>()?;
            for (r, p) in rows.into_iter().zip(pred) {
                actions[r] = p as u8;
            }
        }
        Ok(actions)
    }
}
