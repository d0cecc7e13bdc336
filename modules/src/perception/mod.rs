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
        let adapter = Adapter::new(vb.pp("adapter"), length, cfg.obs_tokens, d, cfg.adapter_bias_std)?;
        let norm = (cfg.encoder_norm && !space.is_text()).then(|| crate::nn::LayerNorm::new(vb.pp("encoder").pp("out_ln"), d, 1e-5)).transpose()?;
        Ok(PerceptionModule { space, encoder, norm, adapter })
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

    /// The adapter's pooling weights `[n, Lo, L]` and the mask `[n, Lo]` of what they pool.
    pub fn adapter_weights(&self, input: &ObsInput, device: &Device) -> Result<(Tensor, Tensor)> {
        let (v, mask) = self.encode(input, device)?;
        Ok((self.adapter.weights(&v, &mask)?, mask))
    }

    /// `[n, L, d]`: the observation embedding the controller reads.
    pub fn forward(&self, input: &ObsInput, device: &Device) -> Result<Tensor> {
        let (v, mask) = self.encode(input, device)?;
        self.adapter.forward(&v, &mask)
    }

    /// The observation embedding `[n, L, d]` and the slots the pointer reads `[n, S, d]` (zero
    /// where a slot holds nothing) with their mask `[n, S]`: every position's vector with the
    /// adapter's position bias, and for Text and Symbol the mean of those over each sentence,
    /// so that one slot is one object with its colour, shape and place.
    pub fn forward_slots(&self, input: &ObsInput, device: &Device) -> Result<(Tensor, Tensor, Tensor)> {
        let (v, mask) = self.encode(input, device)?;
        let (pooled, values) = self.adapter.forward_with_values(&v, &mask)?;
        let values = values.broadcast_mul(&mask.unsqueeze(2)?)?;
        let ObsInput::Tokens { mask: held, sentence, n, t, .. } = input else { return Ok((pooled, values, mask)) };
        // [n, S, t] × [n, t, d]: each row of `mean` averages one sentence's tokens.
        let s = sentence.iter().zip(held).filter(|&(_, &m)| m > 0.0).map(|(&k, _)| k as usize + 1).max().unwrap_or(1);
        let mut mean = vec![0f32; n * s * t];
        let mut count = vec![0f32; n * s];
        for r in 0..*n {
            for i in 0..*t {
                if held[r * t + i] > 0.0 {
                    let k = sentence[r * t + i] as usize;
                    mean[(r * s + k) * t + i] = 1.0;
                    count[r * s + k] += 1.0;
                }
            }
        }
        for (row, &c) in mean.chunks_mut(*t).zip(&count) {
            row.iter_mut().for_each(|w| *w /= c.max(1.0));
        }
        let slots = Tensor::from_vec(mean, (*n, s, *t), device)?.matmul(&values)?;
        let slot_mask: Vec<f32> = count.iter().map(|&c| f32::from(c > 0.0)).collect();
        Ok((pooled, slots, Tensor::from_vec(slot_mask, (*n, s), device)?))
    }
}
