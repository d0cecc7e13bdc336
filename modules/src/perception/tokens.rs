//! Text and Symbol: token and position embeddings, three 1-D convolutions (kernels 7, 2, 1)
//! with ReLU, then a layer norm: one vector per token.

use candle_core::{Device, Module, Tensor};
use candle_nn::{Conv1d, Conv1dConfig, Init, VarBuilder, conv1d};

use crate::error::{ModelError, Result};
use crate::nn::LayerNorm;

#[derive(Debug, Clone)]
pub struct TokenEncoder {
    wte: Tensor,
    wpe: Tensor,
    conv7: Conv1d,
    conv2: Conv1d,
    conv1: Conv1d,
    ln: LayerNorm,
}

impl TokenEncoder {
    pub fn new(vb: VarBuilder, vocab: usize, max_tokens: usize, d: usize) -> Result<TokenEncoder> {
        let pad = |padding| Conv1dConfig { padding, ..Default::default() };
        Ok(TokenEncoder {
            wte: vb.pp("wte").get_with_hints((vocab, d), "weight", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            wpe: vb.pp("wpe").get_with_hints((max_tokens, d), "weight", Init::Randn { mean: 0.0, stdev: 0.01 })?,
            conv7: conv1d(d, d, 7, pad(3), vb.pp("conv7"))?,
            // Padded on both sides, then the first window dropped: output i sees tokens i, i + 1.
            conv2: conv1d(d, d, 2, pad(1), vb.pp("conv2"))?,
            conv1: conv1d(d, d, 1, pad(0), vb.pp("conv1"))?,
            ln: LayerNorm::new(vb.pp("ln"), d, 1e-5)?,
        })
    }

    pub fn forward(&self, ids: &[u32], mask: &[f32], n: usize, t: usize, dev: &Device) -> Result<(Tensor, Tensor)> {
        let max = self.wpe.dim(0)?;
        if t > max {
            return Err(ModelError::Invalid(format!("an observation of {t} tokens is longer than max_obs_tokens {max}")));
        }
        let d = self.wte.dim(1)?;
        let mask_t = Tensor::from_slice(mask, (n, t), dev)?;
        let keep = mask_t.unsqueeze(1)?; // [n, 1, t] against [n, d, t]
        let x = self.wte.index_select(&Tensor::from_slice(ids, n * t, dev)?, 0)?.reshape((n, t, d))?;
        let x = x.broadcast_add(&self.wpe.narrow(0, 0, t)?)?.transpose(1, 2)?.contiguous()?.broadcast_mul(&keep)?;
        let y = self.conv7.forward(&x)?.relu()?.broadcast_mul(&keep)?;
        let y = self.conv2.forward(&y)?.narrow(2, 1, t)?.relu()?.broadcast_mul(&keep)?;
        let y = self.conv1.forward(&y)?.relu()?;
        let y = self.ln.forward(&y.transpose(1, 2)?.contiguous()?)?.broadcast_mul(&mask_t.unsqueeze(2)?)?;
        Ok((y, mask_t))
    }
}
