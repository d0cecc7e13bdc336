//! The adapter of the paper's eq. (1)–(2): attention pooling of a perception module's `Lo`
//! vectors `v_i` into `L` vectors `h_j = Σ_i α_ij (v_i + b_i)`, with one learned query `w_j`
//! per output and one learned bias `b_i` per input position.
//!
//! Eq. (2) as printed normalises the scores `w_jᵀ v_i` by their sum before the softmax; that
//! sum can be zero or negative, which makes the weights blow up or flip. We use the usual
//! scaled form `α_ij = softmax_i(w_jᵀ (v_i + b_i) / √d)`, over the positions that hold
//! something. The position bias enters the scores too, so a query can pick a place and not
//! only a content (a Grid's convolutions carry almost no position: the tiny GoTo test went
//! from 80 % to 98 % on Grid with it), and the queries start at unit scale so the `L` outputs
//! differ from the first step. The pooled vectors then go through a layer norm, so every
//! observation space hands the controller vectors of one scale (measured on Grid + Text, two
//! epochs of the `cpu` preset: validation loss 1.46 without it, 1.28 with it).

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::error::Result;
use crate::nn::softmax;

#[derive(Debug, Clone)]
pub struct Adapter {
    /// `[L, d]`
    queries: Tensor,
    /// `[Lo, d]`
    bias: Tensor,
    ln: crate::nn::LayerNorm,
    /// The outputs compete for the positions (`ModelConfig::adapter_competition`).
    competition: bool,
}

impl Adapter {
    pub fn new(vb: VarBuilder, inputs: usize, outputs: usize, d: usize, bias_std: f64, competition: bool) -> Result<Adapter> {
        Ok(Adapter {
            queries: vb.get_with_hints((outputs, d), "queries", Init::Randn { mean: 0.0, stdev: 1.0 })?,
            bias: vb.get_with_hints((inputs, d), "position_bias", Init::Randn { mean: 0.0, stdev: bias_std })?,
            ln: crate::nn::LayerNorm::new(vb.pp("ln"), d, 1e-5)?,
            competition,
        })
    }

    /// `v` `[n, Lo, d]` with `mask` `[n, Lo]` (1 where a position holds something) to `[n, L, d]`.
    pub fn forward(&self, v: &Tensor, mask: &Tensor) -> Result<Tensor> {
        Ok(self.forward_with_values(v, mask)?.0)
    }

    /// The pooled vectors `[n, L, d]` and what they pool, `v_i + b_i` `[n, Lo, d]`: each
    /// position's vector with its place (the pointer's slots).
    pub fn forward_with_values(&self, v: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (values, alpha) = self.pool(v, mask)?;
        let h = alpha.transpose(1, 2)?.contiguous()?.matmul(&values)?;
        Ok((candle_core::Module::forward(&self.ln, &h)?, values))
    }

    /// The pooling weights `α` `[n, Lo, L]` (each column sums to 1 over the positions that hold
    /// something), for looking into a trained adapter.
    pub fn weights(&self, v: &Tensor, mask: &Tensor) -> Result<Tensor> {
        Ok(self.pool(v, mask)?.1)
    }

    /// `v_i + b_i` `[n, Lo, d]` and `α` `[n, Lo, L]`.
    fn pool(&self, v: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (n, lo, d) = v.dims3()?;
        // [n, Lo, d] × [d, L] → [n, Lo, L]
        let values = v.broadcast_add(&self.bias.narrow(0, 0, lo)?)?;
        let scores = values.reshape((n * lo, d))?.matmul(&self.queries.t()?)?.reshape((n, lo, ()))?;
        let scores = (scores / (d as f64).sqrt())?;
        // Empty positions get -1e9: exp underflows to exactly 0, and no NaN arises.
        if !self.competition {
            let hole = ((mask.ones_like()? - mask)? * -1e9)?.unsqueeze(2)?;
            let alpha = softmax(&scores.broadcast_add(&hole)?, 1)?;
            return Ok((values, alpha));
        }
        // Each held position shares itself among the outputs; each output then averages
        // its shares (an output that won nothing averages nothing and gives zeros).
        let share = softmax(&scores, 2)?.broadcast_mul(&mask.unsqueeze(2)?)?;
        let won = (share.sum_keepdim(1)? + 1e-6)?;
        Ok((values, share.broadcast_div(&won)?))
    }
}
