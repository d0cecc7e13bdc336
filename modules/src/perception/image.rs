//! TopView and SideView, three backbones ([`ImageBackbone`]), then the inventory's four vectors:
//! - `cnn`: a small trainable CNN, three 4×4 stride-2 convolutions with ReLU (64 px → 8×8
//!   vectors);
//! - `cells`: one vector per grid cell, as Grid has. Each cell's region of the picture (where
//!   the world's renderer draws that cell's figures: a square in TopView, the perspective's
//!   box in SideView, [`coin_env::Renderer::cell_regions`]) is resampled to one patch, and the
//!   7×7 patches go through a patch convolution (kernel and stride one patch) and a pointwise
//!   layer, both with ReLU, then a 3×3 convolution over the cells (→ 7×7 vectors). The
//!   patches are gathered straight into the patch convolution's windows, so it is one matrix
//!   product with no unfold;
//! - `resnet18`: a frozen ResNet-18 trunk with a trainable projection ([`super::resnet`],
//!   64 px → 4×4 vectors), when `resnet18_weights` is given.

use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;

use coin_env::{Renderer, View};

use super::resnet::{self, ResNetTrunk};
use super::{InventoryEncoder, InventoryInput};
use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::nn::{Conv, Dense};

/// The trainable backbone of TopView and SideView (`ModelConfig::image_encoder`; absent in
/// older configs: `cnn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageBackbone {
    #[default]
    Cnn,
    Cells,
}

/// Grid cells per side.
const CELLS: usize = 7;

#[derive(Debug, Clone)]
enum Backbone {
    Cnn { conv1: Conv, conv2: Conv, conv3: Conv },
    Cells { mosaic: Mosaic, patch: Conv, point: Conv, mix: Conv },
    ResNet { trunk: ResNetTrunk, proj: Dense },
}

#[derive(Debug, Clone)]
pub struct ImageEncoder {
    backbone: Backbone,
    inventory: InventoryEncoder,
    size: usize,
    /// The empty world's frame `[3, size, size]`, subtracted from every image when
    /// `subtract_background` is on.
    background: Option<std::sync::Arc<[u8]>>,
}

/// Where the frozen ResNet-18 trunk's tensors live in a perception module.
pub const BACKBONE_PREFIX: &str = "encoder.backbone.";

impl ImageEncoder {
    pub fn new(vb: VarBuilder, view: View, cfg: &ModelConfig, d: usize) -> Result<ImageEncoder> {
        let (size, hidden, channels) = (cfg.image_size, cfg.hidden, cfg.cnn_channels);
        let resnet = cfg.resnet18();
        // The world's renderer, for the cells' regions and the empty frame (not for ResNet-18).
        let cells = !resnet && cfg.image_encoder == ImageBackbone::Cells;
        let subtract_background = !resnet && cfg.image_subtract_background;
        let renderer =
            if cells || subtract_background { Some(Renderer::new(size).map_err(|e| ModelError::Invalid(format!("image_size: {e}")))?) } else { None };
        let background = renderer.as_ref().filter(|_| subtract_background).map(|r| r.background(view).into());
        let backbone = if resnet {
            Backbone::ResNet { trunk: ResNetTrunk::new(vb.pp("backbone"))?, proj: Dense::kaiming(vb.pp("proj"), resnet::CHANNELS, d)? }
        } else if let Some(renderer) = renderer.as_ref().filter(|_| cells) {
            let mosaic = Mosaic::new(renderer, view, size);
            let side = mosaic.side;
            Backbone::Cells {
                mosaic,
                patch: Conv::new(vb.pp("patch"), 2, 3, hidden, side, side, (0, 0))?,
                point: Conv::new(vb.pp("point"), 2, hidden, hidden, 1, 1, (0, 0))?,
                mix: Conv::new(vb.pp("mix"), 2, hidden, d, 3, 1, (1, 1))?,
            }
        } else {
            let halve = |vb, i, o| Conv::new(vb, 2, i, o, 4, 2, (1, 1));
            Backbone::Cnn {
                conv1: halve(vb.pp("conv1"), 3, channels[0])?,
                conv2: halve(vb.pp("conv2"), channels[0], channels[1])?,
                conv3: halve(vb.pp("conv3"), channels[1], d)?,
            }
        };
        Ok(ImageEncoder { backbone, inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?, size, background })
    }

    /// Vectors per observation: one per cell of the final feature map, plus the inventory's.
    pub fn length(&self) -> usize {
        let side = match self.backbone {
            Backbone::Cnn { .. } => self.size / 8,
            Backbone::Cells { .. } => CELLS,
            Backbone::ResNet { .. } => self.size / 16,
        };
        // Saturating: a config's image_size may be anything, and then no checkpoint matches.
        side.saturating_mul(side).saturating_add(4)
    }

    pub fn forward(&self, pixels: &[u8], size: usize, inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        if size != self.size {
            return Err(ModelError::Invalid(format!("this module reads {0}×{0} images, got {size}×{size}", self.size)));
        }
        let n = inv.len();
        let cells = match &self.backbone {
            Backbone::Cnn { conv1, conv2, conv3 } => {
                let x = channels_last(pixels, n, size, self.background.as_deref(), None, dev)?;
                flatten(conv3.forward_2d(&conv2.forward_2d_relu(&conv1.forward_2d_relu(&x)?)?)?)?
            }
            Backbone::Cells { mosaic, patch, point, mix } => {
                let x = channels_last(pixels, n, size, self.background.as_deref(), Some(mosaic), dev)?;
                flatten(mix.forward_2d(&point.forward_2d_relu(&patch.forward_windows(&x, true)?)?)?)?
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

/// Each cell's region of the picture resampled (nearest pixel) to a `side`×`side` patch, the
/// 7×7 patches side by side as the patch convolution's windows: `[7, 7, side · side]` pixels.
/// `side` is the largest region's side, so no region loses pixels.
#[derive(Debug, Clone)]
struct Mosaic {
    side: usize,
    /// The image pixel (`y · size + x`) each patch pixel reads: cell-major (row-major over
    /// the cells), then row-major within the patch.
    source: std::sync::Arc<[u32]>,
}

impl Mosaic {
    fn new(renderer: &Renderer, view: View, size: usize) -> Mosaic {
        let regions = renderer.cell_regions(view);
        let side = regions.iter().map(|&[x0, y0, x1, y1]| (x1 - x0).max(y1 - y0)).max().unwrap_or(1);
        let mut source = vec![0u32; CELLS * CELLS * side * side];
        for (cell, &[x0, y0, x1, y1]) in regions.iter().enumerate() {
            for v in 0..side {
                // The centre of patch pixel v, in the region's pixels.
                let y = y0 + (2 * v + 1) * (y1 - y0) / (2 * side);
                for u in 0..side {
                    let x = x0 + (2 * u + 1) * (x1 - x0) / (2 * side);
                    source[(cell * side + v) * side + u] = (y * size + x) as u32;
                }
            }
        }
        Mosaic { side, source: source.into() }
    }
}

/// RGB u8 `[n, 3, s, s]` to f32 channels last, `[n, s, s, 3]`, or through a mosaic its
/// patches `[n, 7, 7, side · side · 3]`: in [0, 1], or less a `background` frame in [-1, 1],
/// so that what the empty world shows reads as zero.
fn channels_last(pixels: &[u8], n: usize, size: usize, background: Option<&[u8]>, mosaic: Option<&Mosaic>, dev: &Device) -> Result<Tensor> {
    let plane = size * size;
    let out = mosaic.map_or(plane, |m| m.source.len());
    let mut x = vec![0f32; n * 3 * out];
    let scale = 1.0 / 255.0;
    // One image per parallel task.
    crate::fused::par_chunks(&mut x, 3 * out, |k, dst| {
        let img = &pixels[k * 3 * plane..(k + 1) * 3 * plane];
        for (p, d) in dst.chunks_exact_mut(3).enumerate() {
            let at = mosaic.map_or(p, |m| m.source[p] as usize);
            for (c, d) in d.iter_mut().enumerate() {
                let i = c * plane + at;
                *d = (img[i] as f32 - background.map_or(0.0, |b| b[i] as f32)) * scale;
            }
        }
    });
    let shape = match mosaic {
        Some(m) => (n, CELLS, CELLS, 3 * m.side * m.side),
        None => (n, size, size, 3),
    };
    Ok(Tensor::from_vec(x, shape, dev)?)
}

/// `[n, h, w, d]` → `[n, h · w, d]`.
fn flatten(y: Tensor) -> Result<Tensor> {
    let (n, h, w, d) = y.dims4()?;
    Ok(y.reshape((n, h * w, d))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_patch_reads_its_own_cell_s_region_row_by_row() {
        let size = 64;
        let renderer = Renderer::new(size).unwrap();
        for view in [View::Top, View::Side] {
            let regions = renderer.cell_regions(view);
            let m = Mosaic::new(&renderer, view, size);
            let patch = m.side * m.side;
            for (cell, &[x0, y0, x1, y1]) in regions.iter().enumerate() {
                let pixels = &m.source[cell * patch..(cell + 1) * patch];
                let at = |i: usize| ((pixels[i] as usize) % size, (pixels[i] as usize) / size);
                for i in 0..patch {
                    let (x, y) = at(i);
                    assert!((x0..x1.max(x0 + 1)).contains(&x) && (y0..y1.max(y0 + 1)).contains(&y), "{view:?} cell {cell} pixel {i} at ({x}, {y})");
                }
                // Row-major within the patch: x grows along a row, y down the rows.
                assert!(at(0).0 <= at(m.side - 1).0 && at(0).1 <= at(patch - 1).1, "{view:?} cell {cell}");
            }
        }
    }
}
