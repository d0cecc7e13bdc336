//! The pointer: after the transformer, each action query, which has read the instruction and
//! the pooled observation, attends over the perception module's un-pooled vectors (its
//! slots: Grid's and the images' cells, List's rows, one per sentence of Text and Symbol,
//! and the inventory) and adds what it reads to its output. Pooling blurs the objects into a
//! few vectors; here the instruction picks one out by its content and its place.
//!
//! `read_k = Σ_i α_ki (s_i W_v)`, `α_k = softmax_i((e_k W_q) · (s_i W_k) / √d)` over the slots
//! that hold something, and the query's output becomes `e_k + read_k W_o`. `W_o` starts at
//! zero, so a fresh pointer changes nothing and the controller starts as without it (drawn
//! like the other weights, the read was as large as the embedding it joined, and `goto3`
//! completed 0.50 instead of 0.76; docs/results/learning). The first query's scores are the
//! pointer's logits, which the pointer loss pulls onto the slots of the cell where the expert
//! next picks, drops or says done.
//!
//! With [`PointerRead::Token`] the first query's read is not added to the outputs: it goes
//! back into the transformer as one more observation token (layer-normed, as the adapter's
//! pooled vectors are), and a second pass of the same weights gives the action embeddings.
//! The queries then compute with the object the pointer found (its place against the
//! agent's, whether it is under the agent) instead of receiving it after the last layer.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::nn::{Dense, LayerNorm, softmax};

/// Where the pointer's read goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointerRead {
    /// Every query's read, projected from zero, is added to its output.
    #[default]
    Output,
    /// The first query's read enters a second pass of the transformer as an observation token.
    Token,
}

impl PointerRead {
    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            PointerRead::Output => "output",
            PointerRead::Token => "token",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Pointer {
    query: Dense,
    key: Dense,
    value: Dense,
    into: Into,
}

/// What carries the read where [`PointerRead`] says.
#[derive(Debug, Clone)]
enum Into {
    /// The projection of the read onto the output, from zero.
    Output(Dense),
    /// The read's normalisation, as a token.
    Token(LayerNorm),
}

impl Pointer {
    pub fn new(vb: VarBuilder, d: usize, std: f64, read: PointerRead) -> Result<Pointer> {
        Ok(Pointer {
            query: Dense::new(vb.pp("query"), d, d, std)?,
            key: Dense::new(vb.pp("key"), d, d, std)?,
            value: Dense::new(vb.pp("value"), d, d, std)?,
            into: match read {
                PointerRead::Output => Into::Output(Dense::new(vb.pp("out"), d, d, 0.0)?),
                PointerRead::Token => Into::Token(LayerNorm::new(vb.pp("ln"), d, 1e-5)?),
            },
        })
    }

    pub fn read(&self) -> PointerRead {
        match self.into {
            Into::Output(_) => PointerRead::Output,
            Into::Token(_) => PointerRead::Token,
        }
    }

    /// `Output`: `emb` `[B, Q, d]`, `slots` `[B, S, d]` and their `mask` `[B, S]` to the action
    /// embeddings `[B, Q, d]` and the first query's logits over the slots `[B, S]` (empty
    /// slots at -1e9).
    pub fn forward(&self, emb: &Tensor, slots: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (read, logits) = self.attend(emb, slots, mask)?;
        match &self.into {
            Into::Output(out) => Ok(((emb + out.forward(&read)?)?, logits)),
            Into::Token(_) => Err(crate::error::ModelError::Invalid("a token pointer has no output projection".into())),
        }
    }

    /// `Token`: the first query's read `[B, 1, d]`, normalised, and its logits `[B, S]`.
    pub fn token(&self, emb: &Tensor, slots: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (read, logits) = self.attend(&emb.narrow(1, 0, 1)?, slots, mask)?;
        match &self.into {
            Into::Token(ln) => Ok((ln.forward(&read)?, logits)),
            Into::Output(_) => Err(crate::error::ModelError::Invalid("an output pointer makes no token".into())),
        }
    }

    /// What the queries `emb` `[B, Q, d]` read, `[B, Q, d]`, and the first one's scores `[B, S]`.
    fn attend(&self, emb: &Tensor, slots: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = emb.dim(2)?;
        let q = self.query.forward(emb)?;
        let k = self.key.forward(slots)?;
        let v = self.value.forward(slots)?;
        // [B, Q, d] × [B, d, S] → [B, Q, S]
        let scores = (q.matmul(&k.transpose(1, 2)?.contiguous()?)? / (d as f64).sqrt())?;
        let hole = ((mask.ones_like()? - mask)? * -1e9)?.unsqueeze(1)?;
        let scores = scores.broadcast_add(&hole)?;
        let alpha = softmax(&scores, 2)?;
        Ok((alpha.matmul(&v)?, scores.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?))
    }
}

/// The pointer loss: the mean over rows of `-ln` of the pointer's probability on the row's
/// target slots (`targets` `[rows, S]`, 1 on each target slot; several where one object
/// spans several slots, as a sentence spans tokens).
pub fn loss(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let p = softmax(logits, 1)?;
    let on_target = (p * targets)?.sum(1)?;
    Ok(on_target.clamp(1e-9, 1.0)?.log()?.mean_all()?.neg()?)
}

/// The pointer's term of a batch's loss: `weight` × the share of rows that have a target ×
/// [`loss`] over those rows, for the pointer's `logits` `[rows, S]` of all the batch's rows.
/// `None` where nothing is weighed.
pub fn batch_loss(logits: &Tensor, batch: &crate::batch::Batch, weight: f64) -> Result<Option<Tensor>> {
    let Some((rows, slots)) = &batch.pointer_targets else { return Ok(None) };
    if weight <= 0.0 || rows.is_empty() {
        return Ok(None);
    }
    let width = logits.dim(1)?;
    let mut t = vec![0f32; rows.len() * width];
    for (k, row_slots) in slots.iter().enumerate() {
        for &i in row_slots {
            t[k * width + i as usize] = 1.0;
        }
    }
    let idx = Tensor::from_vec(rows.iter().map(|&r| r as u32).collect::<Vec<_>>(), rows.len(), logits.device())?;
    let t = Tensor::from_vec(t, (rows.len(), width), logits.device())?;
    let share = rows.len() as f64 / batch.rows() as f64;
    Ok(Some((loss(&logits.index_select(&idx, 0)?, &t)? * (weight * share))?))
}
