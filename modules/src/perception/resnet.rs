//! A frozen ResNet-18 trunk for TopView and SideView (the paper's choice), read from local
//! torchvision weights (`conv1`, `bn1`, `layer1.0.conv1`, ..., as torchvision and candle's
//! ResNet name them). candle-transformers' ResNet-18 returns only the globally pooled vector,
//! which loses where things are; this trunk stops after `layer3` and keeps its `s/16 × s/16`
//! map of 256-vectors (4 × 4 for 64 px), which a trainable 1 × 1 projection maps to `d`.

use candle_core::{Module, Tensor};
use candle_nn::{BatchNorm, Conv2d, Conv2dConfig, VarBuilder, batch_norm, conv2d_no_bias};

use crate::error::Result;

/// ImageNet's per-channel statistics, which the weights were trained with.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];
pub const CHANNELS: usize = 256;

#[derive(Debug, Clone)]
struct Block {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    downsample: Option<(Conv2d, BatchNorm)>,
}

fn conv(vb: VarBuilder, c_in: usize, c_out: usize, k: usize, stride: usize, padding: usize) -> candle_core::Result<Conv2d> {
    conv2d_no_bias(c_in, c_out, k, Conv2dConfig { stride, padding, ..Default::default() }, vb)
}

impl Block {
    fn new(vb: VarBuilder, c_in: usize, c_out: usize, stride: usize) -> candle_core::Result<Block> {
        let downsample = if stride != 1 || c_in != c_out {
            Some((conv(vb.pp("downsample").pp(0), c_in, c_out, 1, stride, 0)?, batch_norm(c_out, 1e-5, vb.pp("downsample").pp(1))?))
        } else {
            None
        };
        Ok(Block {
            conv1: conv(vb.pp("conv1"), c_in, c_out, 3, stride, 1)?,
            bn1: batch_norm(c_out, 1e-5, vb.pp("bn1"))?,
            conv2: conv(vb.pp("conv2"), c_out, c_out, 3, 1, 1)?,
            bn2: batch_norm(c_out, 1e-5, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = self.conv1.forward(x)?.apply_t(&self.bn1, false)?.relu()?;
        let y = self.conv2.forward(&y)?.apply_t(&self.bn2, false)?;
        let skip = match &self.downsample {
            Some((c, bn)) => c.forward(x)?.apply_t(bn, false)?,
            None => x.clone(),
        };
        (skip + y)?.relu()
    }
}

#[derive(Debug, Clone)]
pub struct ResNetTrunk {
    conv1: Conv2d,
    bn1: BatchNorm,
    blocks: Vec<Block>,
}

impl ResNetTrunk {
    pub fn new(vb: VarBuilder) -> Result<ResNetTrunk> {
        let mut blocks = Vec::new();
        for (layer, (c_in, c_out, stride)) in [(64, 64, 1), (64, 128, 2), (128, 256, 2)].into_iter().enumerate() {
            let vb = vb.pp(format!("layer{}", layer + 1));
            blocks.push(Block::new(vb.pp(0), c_in, c_out, stride)?);
            blocks.push(Block::new(vb.pp(1), c_out, c_out, 1)?);
        }
        Ok(ResNetTrunk { conv1: conv(vb.pp("conv1"), 3, 64, 7, 2, 3)?, bn1: batch_norm(64, 1e-5, vb.pp("bn1"))?, blocks })
    }

    /// RGB in `[0, 1]`, `[n, 3, s, s]`, to `[n, 256, s/16, s/16]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dev = x.device();
        let mean = Tensor::new(&MEAN, dev)?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&STD, dev)?.reshape((1, 3, 1, 1))?;
        let x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        let mut y = self.conv1.forward(&x)?.apply_t(&self.bn1, false)?.relu()?;
        // torchvision's max pool: 3 × 3, stride 2, padding 1 (zero padding is safe after ReLU).
        y = y.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.max_pool2d_with_stride(3, 2)?;
        for b in &self.blocks {
            y = b.forward(&y)?;
        }
        Ok(y)
    }
}
