//! Configurations: the controller's (Hugging Face GPT-2 `config.json`, read unchanged), the
//! rest of the model's, the trainer's, and the presets that pick all three.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::perception::image::ImageBackbone;

fn default_eps() -> f64 {
    1e-5
}
fn default_activation() -> String {
    "gelu_new".to_string()
}
fn default_positions() -> usize {
    1024
}
fn default_initializer_range() -> f64 {
    0.02
}

/// GPT-2's configuration, with Hugging Face's field names so a real `config.json` reads as is
/// (fields we do not use are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gpt2Config {
    pub vocab_size: usize,
    #[serde(default = "default_positions")]
    pub n_positions: usize,
    pub n_embd: usize,
    pub n_layer: usize,
    pub n_head: usize,
    /// Width of the MLP; `None` means 4 × `n_embd`.
    #[serde(default)]
    pub n_inner: Option<usize>,
    #[serde(default = "default_eps")]
    pub layer_norm_epsilon: f64,
    #[serde(default = "default_activation")]
    pub activation_function: String,
    #[serde(default)]
    pub model_type: Option<String>,
    /// Standard deviation of the initial weights (GPT-2's 0.02; residual projections get
    /// it over √(2 · layers), position embeddings half of it).
    #[serde(default = "default_initializer_range")]
    pub initializer_range: f64,
}

impl Gpt2Config {
    pub fn read(path: &Path) -> Result<Gpt2Config> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io("read", path, e))?;
        let cfg: Gpt2Config =
            serde_json::from_str(&text).map_err(|e| ModelError::Config { path: path.to_path_buf(), what: "GPT-2 config.json", reason: e.to_string() })?;
        cfg.check().map_err(|reason| ModelError::Config { path: path.to_path_buf(), what: "GPT-2 config.json", reason })?;
        Ok(cfg)
    }

    pub fn check(&self) -> std::result::Result<(), String> {
        if self.n_embd == 0 || self.n_head == 0 || !self.n_embd.is_multiple_of(self.n_head) {
            return Err(format!("n_embd {} must be a positive multiple of n_head {}", self.n_embd, self.n_head));
        }
        if self.layer_norm_epsilon.is_nan() || self.layer_norm_epsilon <= 0.0 {
            return Err(format!("layer_norm_epsilon {} must be positive", self.layer_norm_epsilon));
        }
        if !matches!(self.activation_function.as_str(), "gelu_new" | "gelu_pytorch_tanh" | "gelu") {
            return Err(format!("activation_function '{}' is not supported; use gelu_new", self.activation_function));
        }
        Ok(())
    }

    pub fn inner(&self) -> usize {
        self.n_inner.unwrap_or(4 * self.n_embd)
    }
}

/// Everything but the controller: the perception modules, adapters and action heads. Widths
/// follow the controller's `n_embd`. Unknown fields are refused: a mistyped
/// `resnet18_weights` would otherwise pass as none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// `L`: vectors per observation after the adapter.
    pub obs_tokens: usize,
    /// Action-query tokens, and so vectors per action embedding.
    pub action_tokens: usize,
    /// Side of TopView and SideView images.
    pub image_size: usize,
    /// Channels of the image CNN's first two layers (the third gives `n_embd`).
    pub cnn_channels: [usize; 2],
    /// The TopView and SideView backbone without ResNet-18 weights: the small CNN or one
    /// vector per grid cell (absent in older configs: the CNN).
    #[serde(default)]
    pub image_encoder: ImageBackbone,
    /// Feed the trainable image backbones each pixel's difference from the empty world's frame
    /// (the floor, its lines or tiles, the sky) instead of the raw colour, so an empty cell
    /// reads as zero, as an empty Grid cell does. Not for the ResNet-18 trunk, which expects
    /// its own inputs.
    #[serde(default)]
    pub image_subtract_background: bool,
    /// Hidden channels of the Grid convolutions, the List and inventory 1-D convolutions.
    pub hidden: usize,
    /// Longest Text or Symbol observation in tokens.
    pub max_obs_tokens: usize,
    /// Hidden width of the action heads.
    pub head_hidden: usize,
    /// Local torchvision ResNet-18 weights (safetensors) for a frozen image trunk; without
    /// them TopView and SideView use the small trainable CNN.
    #[serde(default)]
    pub resnet18_weights: Option<String>,
    /// The controller's input order (absent in older configs: the paper's).
    #[serde(default)]
    pub token_order: crate::controller::TokenOrder,
    /// Standard deviation of the adapter's initial position biases.
    #[serde(default = "default_adapter_bias_std")]
    pub adapter_bias_std: f64,
    /// The adapter's pooled vectors compete for the positions (slot attention's
    /// normalisation): each position's weights are a softmax over the `L` outputs, then each
    /// output averages what it won. Without it each output's softmax over the positions is
    /// its own, and the outputs blur the same objects.
    #[serde(default)]
    pub adapter_competition: bool,
    /// BabyAI's FiLM before pooling: each row's instruction (the controller's hidden states
    /// over its prompt alone, averaged) scales and shifts every vector the encoder gives,
    /// `v ⊙ (1 + γ) + β`, from zero, so a fresh FiLM changes nothing; the adapter then pools
    /// vectors that know what is asked. The perception module then reads the instruction,
    /// which the paper's does not, and the process graph does not carry it to one.
    #[serde(default)]
    pub film: bool,
    /// Start the encoders' biases (every layer before the adapter) at 0 instead of PyTorch's
    /// uniform draw, so an empty cell, slot or padding encodes to nothing.
    #[serde(default)]
    pub zero_encoder_biases: bool,
    /// Text and Symbol start from the controller's token embeddings times this.
    #[serde(default = "one")]
    pub token_embedding_scale: f64,
    /// A layer norm over every vector the Grid, List, image and inventory encoders give,
    /// before the adapter (Text and Symbol end in one already), so content and not the
    /// adapter's position biases sets what the pooled vectors carry.
    #[serde(default)]
    pub encoder_norm: bool,
    /// Weight of the auxiliary loss of decoding the state from every observation embedding
    /// ([`crate::state_decoder`]); 0, the paper's, trains no decoder.
    #[serde(default)]
    pub state_loss: f64,
    /// Weight of the auxiliary loss pulling every other space's observation embedding toward
    /// Grid's embedding of the same state (Grid's held fixed for it: a target, not a pull on
    /// Grid): the controller then reads one form of the state whatever the space. 0, the
    /// paper's, adds nothing; above 0 the agent needs a Grid module.
    #[serde(default)]
    pub align_loss: f64,
    /// Weight of the auxiliary loss of decoding, from the action queries' outputs, the cell
    /// where the expert next picks, drops or says done ([`crate::subgoal`]): which object the
    /// instruction names and where it is. 0, the paper's, trains no decoder.
    #[serde(default)]
    pub subgoal_loss: f64,
    /// Standard deviation of the controller's initial action queries; `None`, the paper's, is
    /// `initializer_range`. A query's own embedding is the same in every row, so at 0 what
    /// the query positions hold at initialisation comes from attention alone.
    #[serde(default)]
    pub action_query_std: Option<f64>,
    /// Start the controller's residual projections (`attn.c_proj`, `mlp.c_proj`) at zero, so
    /// every block starts as the identity and the embeddings reach `ln_f` unchanged. `false`,
    /// GPT-2's, draws them with std `initializer_range / √(2 · layers)`.
    #[serde(default)]
    pub zero_residual_branches: bool,
    /// The observation vectors and the prompt attend to each other in full (a prefix LM's
    /// mask) instead of causally, so the observation sees the whole prompt in the paper's
    /// order too; the action queries still see only what comes before them.
    #[serde(default)]
    pub prefix_attention: bool,
    /// Position ids by role, not by place in the sequence: the observation vectors 0..L, the
    /// action queries next, the prompt after them. With the prompt first, the observation's
    /// and the queries' places move with the prompt's length, so a position embedding would
    /// be a word in one row and an observation vector in another.
    #[serde(default)]
    pub fixed_positions: bool,
    /// Start each action head's output bias at the log of its space's action frequencies in
    /// the training samples, so the first steps start from the prior instead of learning it.
    /// `false` keeps PyTorch's uniform draw.
    #[serde(default)]
    pub head_prior_bias: bool,
    /// The controller's action queries, once they have read the instruction, also attend
    /// over the perception module's un-pooled vectors (its slots: cells, list rows, sentences)
    /// and add what they read to the action embedding ([`crate::pointer`]), so an object can
    /// be picked out by what the instruction names, not found in a pooled blur. `false`, the
    /// paper's, reads the adapter's pooled vectors only.
    #[serde(default)]
    pub pointer: bool,
    /// Where the pointer's read goes: added to the queries' outputs (`output`), or back into
    /// the transformer as one more observation token for a second pass (`token`).
    #[serde(default)]
    pub pointer_read: crate::pointer::PointerRead,
    /// Weight of the loss pulling the first query's pointer onto the slots of the cell where
    /// the expert next picks, drops or says done (needs `pointer`).
    #[serde(default)]
    pub pointer_loss: f64,
}

fn one() -> f64 {
    1.0
}

fn default_adapter_bias_std() -> f64 {
    0.5
}

impl ModelConfig {
    pub fn resnet18(&self) -> bool {
        self.resnet18_weights.is_some()
    }
}

/// How training goes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub learning_rate: f64,
    pub batch_size: usize,
    pub epochs: usize,
    /// Fraction of all steps spent warming the learning rate up from 0.
    pub warmup: f64,
    pub weight_decay: f64,
    /// Largest global gradient norm.
    pub clip_norm: f64,
    /// Fraction of episodes held out for validation.
    pub validation: f64,
    pub seed: u64,
    /// DAgger ([`crate::dagger`]): from this epoch on (0: never), each epoch starts with the
    /// learner playing `dagger_episodes` training episodes of each combination, and the states
    /// it visits, labelled by the expert, join what the epochs draw their batches from.
    #[serde(default)]
    pub dagger_from: usize,
    #[serde(default)]
    pub dagger_episodes: usize,
    /// Other instructions for the expert's states ([`crate::data::SampleSet::relabel`]): for
    /// this share of the training samples (0 to 1), the same state with another instruction of
    /// its space, labelled with the expert's action for it, joins what the epochs draw their
    /// batches from. The expert's states say much of where its instruction leads, so an agent
    /// can get most steps right from the state alone and be lost once off the expert's path.
    #[serde(default)]
    pub relabel: f64,
    /// Attribute-swap counterfactuals ([`crate::data::SampleSet::swap_attributes`]): for this
    /// share of the training samples (0 to 1) whose instruction names a colour or shape, the
    /// state with the named object's colour or shape swapped with a distractor's, relabelled
    /// by the expert, joins what the epochs draw their batches from.
    #[serde(default)]
    pub swap: f64,
    /// A staged curriculum: the first `warm_epochs` epochs draw their batches only from the
    /// training samples of the observation spaces `warm_spaces` (e.g. `["grid", "list"]`, over
    /// every action and instruction space they are trained with), so the controller and heads
    /// first learn on the plainest observations, as the paper's §5.3 does for one space; the
    /// other spaces join after. Each epoch keeps the run's steps, passing over the smaller
    /// set as often as that takes.
    #[serde(default)]
    pub warm_epochs: usize,
    #[serde(default)]
    pub warm_spaces: Vec<String>,
    /// How an epoch shares its draws among the combinations: combination `c`, with `n_c`
    /// training samples, gets a share in proportion to `n_c ^ exponent`. 1, the default, is
    /// one pass over the samples (long episodes weigh more); 0 gives every combination the
    /// same share (temperature `1 / exponent` over the step counts).
    #[serde(default = "one")]
    pub combo_sampling_exponent: f64,
    /// The fewest optimizer steps a run takes (0: `epochs` alone decide): a mix too small for
    /// them in `epochs` epochs gets more epochs, up to [`MAX_SCALED_EPOCHS`]. Set when a run
    /// starts ([`TrainConfig::budget`]); `--epochs` fixes the epochs instead.
    #[serde(default)]
    pub min_steps: usize,
}

/// The most epochs [`TrainConfig::min_steps`] scales a run to: past them a mix is so small
/// that more passes over it only learn it by heart.
pub const MAX_SCALED_EPOCHS: usize = 40;

/// How long a run trains, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Budget {
    pub epochs: usize,
    pub steps_per_epoch: usize,
    /// One sentence: where the epochs come from.
    pub why: String,
}

impl TrainConfig {
    /// The epochs for `steps_per_epoch` steps an epoch: `epochs`, or more to reach
    /// `min_steps`.
    pub fn budget(&self, steps_per_epoch: usize) -> Budget {
        let at = |epochs: usize| epochs * steps_per_epoch;
        let (epochs, why) = if self.min_steps == 0 {
            (self.epochs, format!("{} epochs, as configured", self.epochs))
        } else if at(self.epochs) >= self.min_steps {
            (self.epochs, format!("{} epochs reach the {} steps the preset asks for at least", self.epochs, self.min_steps))
        } else {
            let wanted = self.min_steps.div_ceil(steps_per_epoch.max(1));
            let epochs = wanted.min(MAX_SCALED_EPOCHS).max(self.epochs);
            let so = if wanted > MAX_SCALED_EPOCHS { format!("the most it scales to, {epochs}") } else { epochs.to_string() };
            let why = format!(
                "{} epochs would be {} steps on this data, fewer than the {} the preset asks for, so it trains {so} epochs (--epochs N fixes them)",
                self.epochs,
                at(self.epochs),
                self.min_steps
            );
            (epochs, why)
        };
        Budget { epochs, steps_per_epoch, why }
    }

    /// Whether epoch `epoch` starts with a DAgger round.
    pub fn dagger_round(&self, epoch: usize) -> bool {
        self.dagger_from > 0 && epoch >= self.dagger_from
    }
}

/// A named set of sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Tiny,
    Cpu,
    Paper,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "cpu" => Ok(Preset::Cpu),
            "paper" => Ok(Preset::Paper),
            _ => Err(format!("unknown preset '{s}'; expected tiny, cpu or paper")),
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Preset::Tiny => "tiny",
            Preset::Cpu => "cpu",
            Preset::Paper => "paper",
        })
    }
}

/// The whole configuration of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub preset: Preset,
    pub controller: Gpt2Config,
    pub model: ModelConfig,
    pub train: TrainConfig,
}

impl Preset {
    /// The preset's configuration for a tokenizer of `vocab_size` words.
    pub fn config(self, vocab_size: usize) -> RunConfig {
        // `cpu` is `tiny`'s model trained longer on more data: on two cores, within an hour,
        // the small model learns the 75 % mix where a d 64, 3-layer one stayed near the action
        // prior (README, "The cpu agent").
        let (d, layers, heads, positions) = match self {
            Preset::Tiny | Preset::Cpu => (32, 2, 2, 64),
            Preset::Paper => (768, 6, 12, 1024),
        };
        let controller = Gpt2Config {
            vocab_size,
            n_positions: positions,
            n_embd: d,
            n_layer: layers,
            n_head: heads,
            n_inner: None,
            layer_norm_epsilon: 1e-5,
            activation_function: "gelu_new".into(),
            model_type: Some("gpt2".into()),
            // GPT-2's 0.02 is made for width 768; at width 32 it leaves the action queries'
            // outputs 99.7 % the same for every row. Scaled up, the controller's output
            // follows its input from the first step (docs/results/learning, `ir0.2`).
            initializer_range: match self {
                Preset::Tiny | Preset::Cpu => 0.2,
                Preset::Paper => default_initializer_range(),
            },
        };
        // The learning benchmark's fixes of the small model (docs/results/learning): every
        // observation reaches the controller at initialisation, and the observation sees the
        // instruction. `paper` keeps the paper's recipe, unmeasured at its size.
        let small = matches!(self, Preset::Tiny | Preset::Cpu);
        let model = ModelConfig {
            obs_tokens: 10,
            action_tokens: 4,
            image_size: 64,
            cnn_channels: match self {
                Preset::Tiny | Preset::Cpu => [8, 16],
                Preset::Paper => [32, 64],
            },
            // TopView and SideView learn nothing at `goto3`'s budget with the CNN on raw pixels
            // (its output collapses to a constant within an epoch); one vector per cell, read
            // where the renderer draws it, less the empty world's frame, learns both.
            image_encoder: if small { ImageBackbone::Cells } else { ImageBackbone::Cnn },
            image_subtract_background: small,
            hidden: match self {
                Preset::Tiny | Preset::Cpu => 32,
                Preset::Paper => 256,
            },
            max_obs_tokens: 96,
            head_hidden: d,
            resnet18_weights: None,
            token_order: if small { crate::controller::TokenOrder::PromptFirst } else { crate::controller::TokenOrder::ObsFirst },
            adapter_bias_std: default_adapter_bias_std(),
            adapter_competition: false,
            film: false,
            zero_encoder_biases: small,
            token_embedding_scale: if small { 50.0 } else { 1.0 },
            // Decoding the state from every space's adapter output: on the `cpu` probe's mix
            // seen 0.40 -> 0.46, unseen 0.26 -> 0.33 (2 seeds); on `goto3`'s three GoTo
            // combinations it was no help (validation loss 0.162 -> 0.232, 5 seeds), so `tiny`
            // goes without (docs/results/learning, `state1`).
            state_loss: if self == Preset::Cpu { 1.0 } else { 0.0 },
            align_loss: 0.0,
            subgoal_loss: 0.0,
            encoder_norm: small,
            action_query_std: None,
            zero_residual_branches: false,
            prefix_attention: false,
            fixed_positions: false,
            head_prior_bias: false,
            // The controller's queries read the perception module's slots, pulled onto the
            // expert's next pick, drop or stop: on the `cpu` probe (3 seeds) seen 0.65 -> 0.92,
            // unseen 0.51 -> 0.92; on `goto3` it cost 0.76 -> 0.54 (5 seeds), so `tiny` goes
            // without (docs/results/learning, `ptr1zs`).
            pointer: self == Preset::Cpu,
            pointer_read: crate::pointer::PointerRead::Output,
            pointer_loss: if self == Preset::Cpu { 1.0 } else { 0.0 },
        };
        let train = match self {
            Preset::Tiny => TrainConfig {
                learning_rate: 2e-3,
                batch_size: 32,
                epochs: 12,
                warmup: 0.05,
                weight_decay: 0.01,
                clip_norm: 1.0,
                validation: 0.05,
                seed: 0,
                dagger_from: 0,
                dagger_episodes: 0,
                relabel: 0.0,
                swap: 0.0,
                warm_epochs: 0,
                warm_spaces: Vec::new(),
                combo_sampling_exponent: 1.0,
                min_steps: 0,
            },
            Preset::Cpu => TrainConfig {
                learning_rate: 2e-3,
                batch_size: 32,
                // 10, not 4: the 75 % split's validation loss still fell 12 % an epoch at 4
                // (0.35, completing 0.56 seen); at 10 it ends at 0.20, completing 0.84 seen
                // (docs/training.md, 2 seeds). 109 min on 2 cores.
                epochs: 10,
                warmup: 0.03,
                weight_decay: 0.01,
                clip_norm: 1.0,
                validation: 0.02,
                seed: 0,
                dagger_from: 0,
                dagger_episodes: 0,
                relabel: 0.0,
                // Not 0.5: on the `cpu` probe's four tasks it lifts completion 0.92 -> 0.98
                // (3 seeds), but on the full mix it falls 0.84 -> 0.81 (seen, 2 seeds), its
                // steps taken from the tasks it does not swap (BringConditional 0.76 -> 0.49 on
                // seed 0): docs/results/learning, `ptr-swap05`.
                swap: 0.0,
                warm_epochs: 0,
                warm_spaces: Vec::new(),
                combo_sampling_exponent: 1.0,
                // About what the learning benchmark's `cpu` probe trains in its 6 epochs (39,800
                // steps; the 75 % split takes 338,900 in its 10): a smaller mix trains as long.
                min_steps: 30_000,
            },
            // The paper's: AdamW 3e-4 with a linear schedule, batch 8, 80 epochs.
            Preset::Paper => TrainConfig {
                learning_rate: 3e-4,
                batch_size: 8,
                epochs: 80,
                warmup: 0.0,
                weight_decay: 0.01,
                clip_norm: 1.0,
                validation: 0.02,
                seed: 0,
                dagger_from: 0,
                dagger_episodes: 0,
                relabel: 0.0,
                swap: 0.0,
                warm_epochs: 0,
                warm_spaces: Vec::new(),
                combo_sampling_exponent: 1.0,
                min_steps: 0,
            },
        };
        RunConfig { preset: self, controller, model, train }
    }
}

impl RunConfig {
    pub fn d(&self) -> usize {
        self.controller.n_embd
    }

    /// Overrides from a JSON file: any subset of `controller`, `model` and `train` fields.
    pub fn with_overrides(self, path: &Path) -> Result<RunConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io("read", path, e))?;
        let bad = |reason: String| ModelError::Config { path: path.to_path_buf(), what: "run configuration", reason };
        let patch: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        self.patched(&patch).map_err(bad)
    }

    /// This configuration with `patch` (any subset of its fields, as JSON) written over it;
    /// unknown fields are refused by name.
    pub fn patched(self, patch: &serde_json::Value) -> std::result::Result<RunConfig, String> {
        let mut base = serde_json::to_value(&self).expect("a config serializes");
        merge(&mut base, patch, "")?;
        let cfg: RunConfig = serde_json::from_value(base).map_err(|e| e.to_string())?;
        cfg.check()?;
        Ok(cfg)
    }

    pub fn check(&self) -> std::result::Result<(), String> {
        self.controller.check()?;
        let t = &self.train;
        if t.batch_size == 0 || t.epochs == 0 {
            return Err(format!("batch_size {} and epochs {} must be positive", t.batch_size, t.epochs));
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return Err(format!("learning_rate {} must be positive", t.learning_rate));
        }
        if !(0.0..0.5).contains(&t.validation) || !(0.0..1.0).contains(&t.warmup) {
            return Err(format!("validation {} must be in [0, 0.5) and warmup {} in [0, 1)", t.validation, t.warmup));
        }
        if !(t.combo_sampling_exponent >= 0.0 && t.combo_sampling_exponent.is_finite()) {
            return Err(format!("combo_sampling_exponent {} must be 0 or more", t.combo_sampling_exponent));
        }
        if !(0.0..=1.0).contains(&t.swap) {
            return Err(format!("swap {} must be in [0, 1]", t.swap));
        }
        if !(0.0..=1.0).contains(&t.relabel) {
            return Err(format!("relabel {} must be in [0, 1]", t.relabel));
        }
        if t.warm_epochs > 0 && t.warm_spaces.is_empty() {
            return Err(format!("warm_epochs {} needs warm_spaces, the observation spaces they draw from", t.warm_epochs));
        }
        if let Some(bad) = t.warm_spaces.iter().find(|s| s.parse::<coin_env::ObservationSpace>().is_err()) {
            return Err(format!("warm_spaces: '{bad}' is not an observation space"));
        }
        if t.dagger_from > 0 && t.dagger_episodes == 0 {
            return Err(format!("dagger_from {} plays no episodes with dagger_episodes 0", t.dagger_from));
        }
        let m = &self.model;
        if !m.image_size.is_multiple_of(8) || m.image_size < 32 {
            return Err(format!("image_size {} must be a multiple of 8, at least 32", m.image_size));
        }
        for (name, weight) in [("state_loss", m.state_loss), ("align_loss", m.align_loss), ("subgoal_loss", m.subgoal_loss), ("pointer_loss", m.pointer_loss)] {
            if !(weight >= 0.0 && weight.is_finite()) {
                return Err(format!("{name} {weight} must be finite, at least 0"));
            }
        }
        if m.pointer_loss > 0.0 && !m.pointer {
            return Err(format!("pointer_loss {} needs pointer = true", m.pointer_loss));
        }
        if m.pointer_read != crate::pointer::PointerRead::Output && !m.pointer {
            return Err(format!("pointer_read {} needs pointer = true", m.pointer_read.name()));
        }
        if m.obs_tokens == 0 || m.action_tokens == 0 {
            return Err("obs_tokens and action_tokens must be positive".into());
        }
        Ok(())
    }
}

/// Writes `patch` over `base`, refusing keys `base` does not have (a typo should not pass).
fn merge(base: &mut serde_json::Value, patch: &serde_json::Value, at: &str) -> std::result::Result<(), String> {
    match (base, patch) {
        (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
            for (k, v) in p {
                let here = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() => merge(slot, v, &here)?,
                    Some(slot) => *slot = v.clone(),
                    None => return Err(format!("unknown setting '{here}'")),
                }
            }
            Ok(())
        }
        (b, p) => {
            *b = p.clone();
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hugging_face_distilgpt2_config_reads_unchanged() {
        let json = r#"{"_num_labels": 1, "activation_function": "gelu_new", "architectures": ["GPT2LMHeadModel"],
            "attn_pdrop": 0.1, "bos_token_id": 50256, "embd_pdrop": 0.1, "eos_token_id": 50256,
            "initializer_range": 0.02, "layer_norm_epsilon": 1e-05, "model_type": "gpt2", "n_ctx": 1024,
            "n_embd": 768, "n_head": 12, "n_layer": 6, "n_positions": 1024, "resid_pdrop": 0.1,
            "summary_activation": null, "vocab_size": 50257}"#;
        let cfg: Gpt2Config = serde_json::from_str(json).unwrap();
        assert_eq!((cfg.n_embd, cfg.n_layer, cfg.n_head, cfg.vocab_size, cfg.inner()), (768, 6, 12, 50257, 3072));
        assert!(cfg.check().is_ok());
    }

    /// The configs the docs name (`configs/*.json`) patch every preset.
    #[test]
    fn the_shipped_configs_patch_every_preset() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
        assert!(files.iter().any(|f| f.ends_with("pointer.json")), "{files:?}");
        for f in &files {
            for preset in [Preset::Tiny, Preset::Cpu, Preset::Paper] {
                preset.config(50).with_overrides(f).unwrap_or_else(|e| panic!("{} on {preset}: {e}", f.display()));
            }
        }
        let pointer = Preset::Cpu.config(50).with_overrides(&dir.join("pointer.json")).unwrap();
        assert!(pointer.model.pointer && pointer.model.pointer_loss == 1.0);
    }

    /// `cpu` trains a small mix as long as the 75 % split, within bounds, and says why;
    /// `tiny` keeps its epochs.
    #[test]
    fn the_budget_scales_the_epochs_of_a_small_mix_to_the_preset_s_steps() {
        let cpu = Preset::Cpu.config(0).train;
        let full = cpu.budget(33_886);
        assert_eq!(full.epochs, 10, "the 75 % split keeps its 10 epochs: {}", full.why);
        let small = cpu.budget(1_700);
        assert_eq!(small.epochs, 18, "{}", small.why);
        assert!(small.why.contains("17000 steps") && small.why.contains("30000"), "{}", small.why);
        let tiny_mix = cpu.budget(7);
        assert_eq!(tiny_mix.epochs, MAX_SCALED_EPOCHS);
        assert!(tiny_mix.why.contains("the most it scales to"), "{}", tiny_mix.why);
        let tiny = Preset::Tiny.config(0).train;
        assert_eq!(tiny.budget(7).epochs, tiny.epochs);
    }

    #[test]
    fn overrides_patch_known_fields_and_refuse_unknown_ones() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.json");
        std::fs::write(&p, r#"{"train": {"epochs": 3}, "controller": {"n_layer": 1}}"#).unwrap();
        let cfg = Preset::Tiny.config(50).with_overrides(&p).unwrap();
        assert_eq!((cfg.train.epochs, cfg.controller.n_layer), (3, 1));
        std::fs::write(&p, r#"{"train": {"epoch": 3}}"#).unwrap();
        let e = Preset::Tiny.config(50).with_overrides(&p).unwrap_err();
        assert!(e.to_string().contains("unknown setting 'train.epoch'"), "{e}");
        std::fs::write(&p, r#"{"train": {"batch_size": 0}}"#).unwrap();
        assert!(Preset::Tiny.config(50).with_overrides(&p).unwrap_err().to_string().contains("batch_size 0"));
        std::fs::write(&p, r#"{"model": {"align_loss": -1.0}}"#).unwrap();
        assert!(Preset::Tiny.config(50).with_overrides(&p).unwrap_err().to_string().contains("align_loss -1"));
        // The pointer's settings name what they need, and a read that does not exist.
        let patch = |json: &str| Preset::Tiny.config(50).patched(&serde_json::from_str(json).unwrap());
        assert!(patch(r#"{"model": {"pointer_read": "token"}}"#).unwrap_err().contains("pointer_read token needs pointer = true"));
        assert!(patch(r#"{"model": {"pointer_loss": 1.0}}"#).unwrap_err().contains("pointer_loss 1 needs pointer = true"));
        assert!(patch(r#"{"model": {"pointer": true, "pointer_read": "side"}}"#).unwrap_err().contains("unknown variant `side`"));
        let cfg = patch(r#"{"model": {"pointer": true, "pointer_read": "token", "pointer_loss": 0.3}}"#).unwrap();
        assert_eq!(cfg.model.pointer_read, crate::pointer::PointerRead::Token);
    }
}
