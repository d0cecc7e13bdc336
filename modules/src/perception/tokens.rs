//! Text and Symbol: token and position embeddings, three 1-D convolutions (kernels 7, 2, 1)
//! with ReLU, then a layer norm: one vector per token.

use candle_core::{Device, Module, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::error::{ModelError, Result};
use crate::nn::{Conv, LayerNorm};

#[derive(Debug, Clone)]
pub struct TokenEncoder {
    wte: Tensor,
    wpe: Tensor,
    conv7: Conv,
    conv2: Conv,
    conv1: Conv,
    ln: LayerNorm,
}

impl TokenEncoder {
    pub fn new(vb: VarBuilder, vocab: usize, max_tokens: usize, d: usize) -> Result<TokenEncoder> {
        Ok(TokenEncoder {
            wte: vb.pp("wte").get_with_hints((vocab, d), "weight", Init::Randn { mean: 0.0, stdev: 0.02 })?,
            wpe: vb.pp("wpe").get_with_hints((max_tokens, d), "weight", Init::Randn { mean: 0.0, stdev: 0.01 })?,
            conv7: Conv::new(vb.pp("conv7"), 1, d, d, 7, 1, (3, 3))?,
            // Output i sees tokens i and i + 1 (a zero past the end).
            conv2: Conv::new(vb.pp("conv2"), 1, d, d, 2, 1, (0, 1))?,
            conv1: Conv::new(vb.pp("conv1"), 1, d, d, 1, 1, (0, 0))?,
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
        let keep = mask_t.unsqueeze(2)?; // [n, t, 1] against [n, t, d]
        let x = self.wte.index_select(&Tensor::from_slice(ids, n * t, dev)?, 0)?.reshape((n, t, d))?;
        let x = x.broadcast_add(&self.wpe.narrow(0, 0, t)?)?.broadcast_mul(&keep)?;
        let y = self.conv7.forward_1d_relu(&x)?.broadcast_mul(&keep)?;
        let y = self.conv2.forward_1d_relu(&y)?.broadcast_mul(&keep)?;
        let y = self.conv1.forward_1d_relu(&y)?;
        let y = self.ln.forward(&y)?.broadcast_mul(&keep)?;
        Ok((y, mask_t))
    }
}
