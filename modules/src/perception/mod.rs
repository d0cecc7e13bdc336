//! Perception modules: one per observation space, each turning a batch of observations into a
//! variable-length sequence of `d`-vectors, then its adapter pools them to `L` vectors.
//!
//! | space | encoder | vectors |
//! |---|---|---|
//! | Text, Symbol | token + position embeddings, 1-D convolutions of kernels 7, 2, 1 with ReLU, layer norm | one per token |
//! | Grid | two 3×3 2-D convolutions with ReLU | 49 cells + 4 inventory slots |
//! | List | two 1-D convolutions (kernel 1) with ReLU over the rows | 5 rows + 4 inventory slots |
//! | TopView, SideView | a small CNN (three 4×4 stride-2 convolutions with ReLU); or `cells`, each cell's region as one patch, a patch convolution, a pointwise layer and a 3×3 convolution; or a frozen ResNet-18 trunk and a projection | `(size / 8)²`, 49 or `(size / 16)²` + 4 inventory slots |
//!
//! The inventory `[4, 8]` is embedded by two 1-D convolutions (kernel 1). The last layer of
//! the Grid, List, image and inventory encoders is linear: behind a ReLU it could die and cut
//! the module off from learning (seen on the 75 % split: the perception modules' gradients fell
//! to zero within 400 steps while the controller learned to ignore them). Positions
//! that hold nothing (padding, empty list rows and inventory slots) are zeroed and masked, so a
//! row's output does not depend on the other rows of its batch.

mod grid;
pub mod image;
mod list;
pub mod resnet;
mod tokens;

use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;
use coin_env::ObservationSpace;
use coin_env::observation::{INVENTORY_ROWS, INVENTORY_WIDTH};

use crate::adapter::Adapter;
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::nn::Dense;

/// A batch of observations of one space, as plain buffers.
#[derive(Debug, Clone, PartialEq)]
pub enum ObsInput {
    /// Token ids `[n, t]`, a mask `[n, t]`, and the sentence each token belongs to `[n, t]`
    /// (the agent's is 0, then one per floor object, then the inventory's).
    Tokens { ids: Vec<u32>, mask: Vec<f32>, sentence: Vec<u32>, n: usize, t: usize },
    /// Cells `[n, 13, 7, 7]`.
    Grid { cells: Vec<f32>, inventory: InventoryInput },
    /// Rows `[n, 5, 28]`, mask `[n, 5]`.
    List { rows: Vec<f32>, mask: Vec<f32>, inventory: InventoryInput },
    /// RGB pixels `[n, 3, size, size]`.
    Image { pixels: Vec<u8>, size: usize, inventory: InventoryInput },
}

/// Inventories `[n, 4, 8]` and their masks `[n, 4]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct InventoryInput {
    pub rows: Vec<f32>,
    pub mask: Vec<f32>,
}

impl InventoryInput {
    pub fn len(&self) -> usize {
        self.mask.len() / INVENTORY_ROWS
    }

    pub fn is_empty(&self) -> bool {
        self.mask.is_empty()
    }
}

impl ObsInput {
    /// Token observations of different lengths, padded with `pad` to the longest and masked;
    /// a sentence ends at each `period` (with none, a row is one sentence).
    pub fn tokens(rows: &[Vec<u32>], pad: u32, period: Option<u32>) -> ObsInput {
        let n = rows.len();
        let t = rows.iter().map(|x| x.len()).max().unwrap_or(1).max(1);
        let mut ids = vec![pad; n * t];
        let mut mask = vec![0.0; n * t];
        let mut sentence = vec![0; n * t];
        for (k, row) in rows.iter().enumerate() {
            ids[k * t..k * t + row.len()].copy_from_slice(row);
            mask[k * t..k * t + row.len()].fill(1.0);
            let mut s = 0;
            for (i, &id) in row.iter().enumerate() {
                sentence[k * t + i] = s;
                s += u32::from(Some(id) == period);
            }
        }
        ObsInput::Tokens { ids, mask, sentence, n, t }
    }

    /// How many sentences [`ObsInput::tokens`] finds in one row's tokens.
    pub fn sentences(row: &[u32], period: Option<u32>) -> usize {
        let ended = row.split_last().map_or(0, |(_, head)| head.iter().filter(|&&id| Some(id) == period).count());
        ended + 1
    }

    /// Observations in the batch.
    pub fn len(&self) -> usize {
        match self {
            ObsInput::Tokens { n, .. } => *n,
            ObsInput::Grid { inventory, .. } | ObsInput::List { inventory, .. } | ObsInput::Image { inventory, .. } => inventory.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The inventory's two pointwise layers.
#[derive(Debug, Clone)]
struct InventoryEncoder {
    l1: Dense,
    l2: Dense,
}

impl InventoryEncoder {
    fn new(vb: VarBuilder, hidden: usize, d: usize) -> Result<InventoryEncoder> {
        Ok(InventoryEncoder { l1: Dense::kaiming(vb.pp("conv1"), INVENTORY_WIDTH, hidden)?, l2: Dense::kaiming(vb.pp("conv2"), hidden, d)? })
    }

    /// `[n, 4, d]` vectors and the `[n, 4]` mask.
    fn forward(&self, inv: &InventoryInput, device: &Device) -> Result<(Tensor, Tensor)> {
        let n = inv.len();
        let x = Tensor::from_slice(&inv.rows, (n, INVENTORY_ROWS, INVENTORY_WIDTH), device)?;
        let mask = Tensor::from_slice(&inv.mask, (n, INVENTORY_ROWS), device)?;
        let y = self.l2.forward(&self.l1.forward_relu(&x)?)?;
        Ok((y.broadcast_mul(&mask.unsqueeze(2)?)?, mask))
    }
}

#[derive(Debug, Clone)]
enum Encoder {
    Tokens(tokens::TokenEncoder),
    Grid(grid::GridEncoder),
    List(list::ListEncoder),
    Image(image::ImageEncoder),
}

/// A perception module with its adapter: observations in, `[n, L, d]` out.
#[derive(Debug, Clone)]
pub struct PerceptionModule {
    pub space: ObservationSpace,
    encoder: Encoder,
    /// The optional norm of the encoder's vectors (`ModelConfig::encoder_norm`).
    norm: Option<crate::nn::LayerNorm>,
    adapter: Adapter,
    /// The pointer's slots a row.
    slots: usize,
    /// FiLM from the instruction, `[d] → [2d]` (`ModelConfig::film`).
    film: Option<Dense>,
}

impl PerceptionModule {
    /// Builds the module of `space`.
    pub fn new(vb: VarBuilder, space: ObservationSpace, d: usize, vocab_size: usize, cfg: &ModelConfig) -> Result<PerceptionModule> {
        let enc = vb.pp("encoder");
        let (encoder, length) = match space {
            ObservationSpace::Text | ObservationSpace::Symbol => {
                let e = tokens::TokenEncoder::new(enc, vocab_size, cfg.max_obs_tokens, d)?;
                (Encoder::Tokens(e), cfg.max_obs_tokens)
            }
            ObservationSpace::Grid => (Encoder::Grid(grid::GridEncoder::new(enc, cfg.hidden, d)?), grid::LENGTH),
            ObservationSpace::List => (Encoder::List(list::ListEncoder::new(enc, cfg.hidden, d)?), list::LENGTH),
            ObservationSpace::TopView | ObservationSpace::SideView => {
                let e = image::ImageEncoder::new(enc, space.view().expect("an image space"), cfg, d)?;
                let len = e.length();
                (Encoder::Image(e), len)
            }
        };
        let adapter = Adapter::new(vb.pp("adapter"), length, cfg.obs_tokens, d, cfg.adapter_bias_std, cfg.adapter_competition)?;
        let norm = (cfg.encoder_norm && !space.is_text()).then(|| crate::nn::LayerNorm::new(vb.pp("encoder").pp("out_ln"), d, 1e-5)).transpose()?;
        let slots = if space.is_text() { SENTENCE_SLOTS } else { length };
        let film = cfg.film.then(|| Dense::new(vb.pp("film"), d, 2 * d, 0.0)).transpose()?;
        Ok(PerceptionModule { space, encoder, norm, adapter, slots, film })
    }

    /// The encoder's vectors `[n, Lo, d]` and mask `[n, Lo]`, before the adapter.
    pub fn encode(&self, input: &ObsInput, device: &Device) -> Result<(Tensor, Tensor)> {
        let (v, mask) = self.encode_raw(input, device)?;
        match &self.norm {
            // Positions that hold nothing stay zero.
            Some(ln) => Ok((ln.forward(&v)?.broadcast_mul(&mask.unsqueeze(2)?)?, mask)),
            None => Ok((v, mask)),
        }
    }

    fn encode_raw(&self, input: &ObsInput, device: &Device) -> Result<(Tensor, Tensor)> {
        match (&self.encoder, input) {
            (Encoder::Tokens(e), ObsInput::Tokens { ids, mask, n, t, .. }) => e.forward(ids, mask, *n, *t, device),
            (Encoder::Grid(e), ObsInput::Grid { cells, inventory }) => e.forward(cells, inventory, device),
            (Encoder::List(e), ObsInput::List { rows, mask, inventory }) => e.forward(rows, mask, inventory, device),
            (Encoder::Image(e), ObsInput::Image { pixels, size, inventory }) => e.forward(pixels, *size, inventory, device),
            _ => Err(ModelError::Invalid(format!("the {} perception module got observations of another kind", self.space))),
        }
    }

    /// Whether the module reads each row's instruction (`ModelConfig::film`), which
    /// [`PerceptionModule::observe_with`] must then be given.
    pub fn reads_instruction(&self) -> bool {
        self.film.is_some()
    }

    /// The encoder's vectors `[n, Lo, d]`, FiLM-ed by `instruction` `[n, d]` where the module
    /// reads it, and their mask `[n, Lo]`.
    fn encode_for(&self, input: &ObsInput, device: &Device, instruction: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let (v, mask) = self.encode(input, device)?;
        let Some(film) = &self.film else { return Ok((v, mask)) };
        let instruction = instruction.ok_or_else(|| {
            ModelError::Invalid(format!(
                "the {} perception module reads the instruction (model.film), and was given none; the process graph does not carry it to a perception process",
                self.space
            ))
        })?;
        let d = v.dim(2)?;
        let gb = film.forward(instruction)?.unsqueeze(1)?;
        let (gamma, beta) = ((gb.narrow(2, 0, d)? + 1.0)?, gb.narrow(2, d, d)?);
        // Positions that hold nothing stay zero.
        Ok((v.broadcast_mul(&gamma)?.broadcast_add(&beta)?.broadcast_mul(&mask.unsqueeze(2)?)?, mask))
    }

    /// The adapter's pooling weights `[n, Lo, L]` and the mask `[n, Lo]` of what they pool.
    pub fn adapter_weights(&self, input: &ObsInput, device: &Device, instruction: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let (v, mask) = self.encode_for(input, device, instruction)?;
        Ok((self.adapter.weights(&v, &mask)?, mask))
    }

    /// How many slots the pointer reads in each row ([`PerceptionModule::observe`]): the
    /// encoder's positions, or for Text and Symbol [`SENTENCE_SLOTS`].
    pub fn slot_count(&self) -> usize {
        self.slots
    }

    /// What the controller reads of `input`: the observation embedding `[n, L, d]` and, with
    /// `slots`, the slots the pointer reads `[n, S, d]` (S = [`PerceptionModule::slot_count`];
    /// zero where a slot holds nothing) with their mask `[n, S]`. A slot is a position's vector
    /// with the adapter's position bias, and for Text and Symbol the mean of those over one
    /// sentence, so that one slot is one object with its colour, shape and place.
    pub fn observe(&self, input: &ObsInput, device: &Device, slots: bool) -> Result<Observation> {
        self.observe_with(input, device, slots, None)
    }

    /// [`PerceptionModule::observe`] with each row's instruction `[n, d]`, which a module
    /// with FiLM needs and one without ignores.
    pub fn observe_with(&self, input: &ObsInput, device: &Device, slots: bool, instruction: Option<&Tensor>) -> Result<Observation> {
        let (v, mask) = self.encode_for(input, device, instruction)?;
        if !slots {
            return Ok(Observation { pooled: self.adapter.forward(&v, &mask)?, slots: None });
        }
        let (pooled, values) = self.adapter.forward_with_values(&v, &mask)?;
        let values = values.broadcast_mul(&mask.unsqueeze(2)?)?;
        let ObsInput::Tokens { mask: held, sentence, n, t, .. } = input else {
            return Ok(Observation { pooled, slots: Some((values, mask)) });
        };
        // [n, S, t] × [n, t, d]: each row of `mean` averages one sentence's tokens.
        let s = self.slots;
        let mut mean = vec![0f32; n * s * t];
        let mut count = vec![0f32; n * s];
        for r in 0..*n {
            for i in 0..*t {
                if held[r * t + i] > 0.0 {
                    let k = sentence[r * t + i] as usize;
                    if k >= s {
                        return Err(ModelError::Invalid(format!("a {} observation of {} sentences; it has at most {s}", self.space, k + 1)));
                    }
                    mean[(r * s + k) * t + i] = 1.0;
                    count[r * s + k] += 1.0;
                }
            }
        }
        for (row, &c) in mean.chunks_mut(*t).zip(&count) {
            row.iter_mut().for_each(|w| *w /= c.max(1.0));
        }
        let values = Tensor::from_vec(mean, (*n, s, *t), device)?.matmul(&values)?;
        let slot_mask: Vec<f32> = count.iter().map(|&c| f32::from(c > 0.0)).collect();
        Ok(Observation { pooled, slots: Some((values, Tensor::from_vec(slot_mask, (*n, s), device)?)) })
    }
}

/// The most sentences a Text or Symbol observation has: the agent's, one per floor object
/// and the inventory's. Each is one pointer slot.
pub const SENTENCE_SLOTS: usize = coin_env::state::MAX_OBJECTS + 2;

/// What a perception module hands the controller for a batch of rows.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The adapter's pooled vectors `[n, L, d]`.
    pub pooled: Tensor,
    /// For a controller with a pointer: the slots it reads `[n, S, d]` and their mask `[n, S]`.
    pub slots: Option<(Tensor, Tensor)>,
}

impl Observation {
    /// The rows as the process graph carries them: the pooled vectors, then the slots,
    /// `[n, L + S, d]`.
    pub fn joined(&self) -> Result<Tensor> {
        match &self.slots {
            Some((values, _)) => Ok(Tensor::cat(&[&self.pooled, values], 1)?),
            None => Ok(self.pooled.clone()),
        }
    }

    /// The same values outside the autograd graph.
    pub fn detach(&self) -> Observation {
        Observation { pooled: self.pooled.detach(), slots: self.slots.as_ref().map(|(v, m)| (v.detach(), m.detach())) }
    }

    /// The inverse of [`Observation::joined`]: the first `l` vectors of each row pooled, the
    /// rest slots with `mask` `[n, S]` (none without a mask).
    pub fn split(joined: &Tensor, l: usize, mask: Option<Tensor>) -> Result<Observation> {
        let total = joined.dim(1)?;
        let s = mask.as_ref().map_or(Ok(0), |m| m.dim(1))?;
        if l + s != total {
            return Err(ModelError::Invalid(format!("{total} vectors a row are not {l} pooled and {s} slots")));
        }
        let pooled = joined.narrow(1, 0, l)?;
        Ok(Observation { slots: mask.map(|m| joined.narrow(1, l, s).map(|v| (v, m))).transpose()?, pooled })
    }

    /// The rows of every part in order, each part's slots padded with empty ones to the
    /// longest (an empty slot is never read, so the padding changes nothing).
    pub fn cat(parts: &[Observation]) -> Result<Observation> {
        let pooled = Tensor::cat(&parts.iter().map(|p| &p.pooled).collect::<Vec<_>>(), 0)?;
        let slotted: Vec<&(Tensor, Tensor)> = parts.iter().filter_map(|p| p.slots.as_ref()).collect();
        if slotted.is_empty() {
            return Ok(Observation { pooled, slots: None });
        }
        if slotted.len() != parts.len() {
            return Err(ModelError::Invalid("observations with slots and without in one batch".into()));
        }
        let longest = slotted.iter().map(|(v, _)| v.dim(1)).collect::<candle_core::Result<Vec<_>>>()?.into_iter().max().unwrap_or(0);
        let (mut values, mut masks) = (Vec::new(), Vec::new());
        for (v, m) in slotted {
            let short = longest - v.dim(1)?;
            values.push(v.pad_with_zeros(1, 0, short)?);
            masks.push(m.pad_with_zeros(1, 0, short)?);
        }
        Ok(Observation { pooled, slots: Some((Tensor::cat(&values, 0)?, Tensor::cat(&masks, 0)?)) })
    }
}
