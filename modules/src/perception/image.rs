//! TopView and SideView: a small trainable CNN, three 4×4 stride-2 convolutions with ReLU
//! (64 px → 8×8 vectors); or a frozen ResNet-18 trunk with a trainable projection
//! ([`super::resnet`], 64 px → 4×4 vectors); then the inventory's four.

use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;

use super::resnet::{self, ResNetTrunk};
use super::{InventoryEncoder, InventoryInput};
use crate::error::{ModelError, Result};
use crate::nn::{Conv, Dense};

#[derive(Debug, Clone)]
enum Backbone {
    Cnn { conv1: Conv, conv2: Conv, conv3: Conv },
    ResNet { trunk: ResNetTrunk, proj: Dense },
}

#[derive(Debug, Clone)]
pub struct ImageEncoder {
    backbone: Backbone,
    inventory: InventoryEncoder,
    size: usize,
}

/// Where the frozen ResNet-18 trunk's tensors live in a perception module.
pub const BACKBONE_PREFIX: &str = "encoder.backbone.";

impl ImageEncoder {
    pub fn new(vb: VarBuilder, channels: [usize; 2], hidden: usize, d: usize, size: usize, resnet: bool) -> Result<ImageEncoder> {
        let backbone = if resnet {
            Backbone::ResNet { trunk: ResNetTrunk::new(vb.pp("backbone"))?, proj: Dense::kaiming(vb.pp("proj"), resnet::CHANNELS, d)? }
        } else {
            let halve = |vb, i, o| Conv::new(vb, 2, i, o, 4, 2, (1, 1));
            Backbone::Cnn {
                conv1: halve(vb.pp("conv1"), 3, channels[0])?,
                conv2: halve(vb.pp("conv2"), channels[0], channels[1])?,
                conv3: halve(vb.pp("conv3"), channels[1], d)?,
            }
        };
        Ok(ImageEncoder { backbone, inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?, size })
    }

    /// Vectors per observation: one per cell of the final feature map, plus the inventory's.
    pub fn length(&self) -> usize {
        Self::length_for(self.size, matches!(self.backbone, Backbone::ResNet { .. }))
    }

    pub fn length_for(size: usize, resnet: bool) -> usize {
        // Saturating: a config's image_size may be anything, and then no checkpoint matches.
        (size / if resnet { 16 } else { 8 }).saturating_pow(2).saturating_add(4)
    }

    pub fn forward(&self, pixels: &[u8], size: usize, inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        if size != self.size {
            return Err(ModelError::Invalid(format!("this module reads {0}×{0} images, got {size}×{size}", self.size)));
        }
        let n = inv.len();
        let cells = match &self.backbone {
            Backbone::Cnn { conv1, conv2, conv3 } => {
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
                let y = conv3.forward_2d(&conv2.forward_2d_relu(&conv1.forward_2d_relu(&x)?)?)?;
                let (_, h, w, d) = y.dims4()?;
                y.reshape((n, h * w, d))?
            }
            Backbone::ResNet { trunk, proj } => {
                let x: Vec<f32> = pixels.iter().map(|&p| p as f32 * (1.0 / 255.0)).collect();
                let y = trunk.forward(&Tensor::from_vec(x, (n, 3, size, size), dev)?)?;
                let (_, c, h, w) = y.dims4()?;
                proj.forward(&y.reshape((n, c, h * w))?.transpose(1, 2)?.contiguous()?)?
            }
        };
        let (iv, im) = self.inventory.forward(inv, dev)?;
        let mask = Tensor::cat(&[&Tensor::ones((n, cells.dim(1)?), candle_core::DType::F32, dev)?, &im], 1)?;
        Ok((Tensor::cat(&[&cells, &iv], 1)?, mask))
    }
}
