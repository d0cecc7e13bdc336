//! TopView and SideView: a small trainable CNN, three 4×4 stride-2 convolutions with ReLU
//! (64 px → 8×8 vectors), then the inventory's four.

use candle_core::{Device, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder, conv2d};

use super::{InventoryEncoder, InventoryInput};
use crate::error::{ModelError, Result};

#[derive(Debug, Clone)]
pub struct ImageEncoder {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    inventory: InventoryEncoder,
    size: usize,
}

impl ImageEncoder {
    pub fn new(vb: VarBuilder, channels: [usize; 2], hidden: usize, d: usize, size: usize) -> Result<ImageEncoder> {
        let halve = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        Ok(ImageEncoder {
            conv1: conv2d(3, channels[0], 4, halve, vb.pp("conv1"))?,
            conv2: conv2d(channels[0], channels[1], 4, halve, vb.pp("conv2"))?,
            conv3: conv2d(channels[1], d, 4, halve, vb.pp("conv3"))?,
            inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?,
            size,
        })
    }

    /// Vectors per observation: one per cell of the final feature map, plus the inventory's.
    pub fn length(&self) -> usize {
        (self.size / 8).pow(2) + 4
    }

    pub fn forward(&self, pixels: &[u8], size: usize, inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        if size != self.size {
            return Err(ModelError::Invalid(format!("this module reads {0}×{0} images, got {size}×{size}", self.size)));
        }
        let n = inv.len();
        let x: Vec<f32> = pixels.iter().map(|&p| p as f32 * (1.0 / 255.0)).collect();
        let x = Tensor::from_vec(x, (n, 3, size, size), dev)?;
        let y = self.conv1.forward(&x)?.relu()?;
        let y = self.conv2.forward(&y)?.relu()?;
        let y = self.conv3.forward(&y)?.relu()?;
        let (_, d, h, w) = y.dims4()?;
        let cells = y.reshape((n, d, h * w))?.transpose(1, 2)?;
        let (iv, im) = self.inventory.forward(inv, dev)?;
        let mask = Tensor::cat(&[&Tensor::ones((n, h * w), candle_core::DType::F32, dev)?, &im], 1)?;
        Ok((Tensor::cat(&[&cells, &iv], 1)?, mask))
    }
}
