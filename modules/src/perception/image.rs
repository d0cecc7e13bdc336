//! TopView and SideView: a small trainable CNN, three 4×4 stride-2 convolutions with ReLU
//! (64 px → 8×8 vectors), then the inventory's four.

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use super::{InventoryEncoder, InventoryInput};
use crate::error::{ModelError, Result};
use crate::nn::Conv;

#[derive(Debug, Clone)]
pub struct ImageEncoder {
    conv1: Conv,
    conv2: Conv,
    conv3: Conv,
    inventory: InventoryEncoder,
    size: usize,
}

impl ImageEncoder {
    pub fn new(vb: VarBuilder, channels: [usize; 2], hidden: usize, d: usize, size: usize) -> Result<ImageEncoder> {
        let halve = |vb, i, o| Conv::new(vb, 2, i, o, 4, 2, (1, 1));
        Ok(ImageEncoder {
            conv1: halve(vb.pp("conv1"), 3, channels[0])?,
            conv2: halve(vb.pp("conv2"), channels[0], channels[1])?,
            conv3: halve(vb.pp("conv3"), channels[1], d)?,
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
        // RGB u8 [n, 3, s, s] to f32 in [0, 1], channels last.
        let plane = size * size;
        let mut x = vec![0f32; pixels.len()];
        for (k, img) in pixels.chunks_exact(3 * plane).enumerate() {
            for p in 0..plane {
                for c in 0..3 {
                    x[k * 3 * plane + p * 3 + c] = img[c * plane + p] as f32 * (1.0 / 255.0);
                }
            }
        }
        let x = Tensor::from_vec(x, (n, size, size, 3), dev)?;
        let y = self.conv1.forward_2d(&x)?.relu()?;
        let y = self.conv2.forward_2d(&y)?.relu()?;
        let y = self.conv3.forward_2d(&y)?.relu()?;
        let (_, h, w, d) = y.dims4()?;
        let cells = y.reshape((n, h * w, d))?;
        let (iv, im) = self.inventory.forward(inv, dev)?;
        let mask = Tensor::cat(&[&Tensor::ones((n, h * w), candle_core::DType::F32, dev)?, &im], 1)?;
        Ok((Tensor::cat(&[&cells, &iv], 1)?, mask))
    }
}
