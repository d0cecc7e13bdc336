//! Grid: two 3×3 2-D convolutions with ReLU over the `[13, 7, 7]` cells, one vector per cell,
//! then the inventory's four.

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;
use coin_env::observation::GRID_CHANNELS;

use super::{InventoryEncoder, InventoryInput};
use crate::error::Result;
use crate::nn::Conv;

pub const LENGTH: usize = 49 + 4;

#[derive(Debug, Clone)]
pub struct GridEncoder {
    conv1: Conv,
    conv2: Conv,
    inventory: InventoryEncoder,
}

impl GridEncoder {
    pub fn new(vb: VarBuilder, hidden: usize, d: usize) -> Result<GridEncoder> {
        Ok(GridEncoder {
            conv1: Conv::new(vb.pp("conv1"), 2, GRID_CHANNELS, hidden, 3, 1, (1, 1))?,
            conv2: Conv::new(vb.pp("conv2"), 2, hidden, d, 3, 1, (1, 1))?,
            inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?,
        })
    }

    pub fn forward(&self, cells: &[f32], inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        let n = inv.len();
        // [n, 13, 7, 7] channels first to [n, 7, 7, 13] channels last.
        let mut last = vec![0f32; cells.len()];
        for (k, obs) in cells.chunks_exact(GRID_CHANNELS * 49).enumerate() {
            for c in 0..GRID_CHANNELS {
                for cell in 0..49 {
                    last[k * GRID_CHANNELS * 49 + cell * GRID_CHANNELS + c] = obs[c * 49 + cell];
                }
            }
        }
        let x = Tensor::from_vec(last, (n, 7, 7, GRID_CHANNELS), dev)?;
        let y = self.conv2.forward_2d(&self.conv1.forward_2d_relu(&x)?)?;
        let d = y.dim(3)?;
        let cells = y.reshape((n, 49, d))?;
        let (iv, im) = self.inventory.forward(inv, dev)?;
        let v = Tensor::cat(&[&cells, &iv], 1)?;
        let mask = Tensor::cat(&[&Tensor::ones((n, 49), candle_core::DType::F32, dev)?, &im], 1)?;
        Ok((v, mask))
    }
}
