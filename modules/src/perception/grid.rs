//! Grid: two 3×3 2-D convolutions with ReLU over the `[13, 7, 7]` cells, one vector per cell,
//! then the inventory's four.

use candle_core::{Device, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder, conv2d};
use coin_env::observation::GRID_CHANNELS;

use super::{InventoryEncoder, InventoryInput};
use crate::error::Result;

pub const LENGTH: usize = 49 + 4;

#[derive(Debug, Clone)]
pub struct GridEncoder {
    conv1: Conv2d,
    conv2: Conv2d,
    inventory: InventoryEncoder,
}

impl GridEncoder {
    pub fn new(vb: VarBuilder, hidden: usize, d: usize) -> Result<GridEncoder> {
        let same = Conv2dConfig { padding: 1, ..Default::default() };
        Ok(GridEncoder {
            conv1: conv2d(GRID_CHANNELS, hidden, 3, same, vb.pp("conv1"))?,
            conv2: conv2d(hidden, d, 3, same, vb.pp("conv2"))?,
            inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?,
        })
    }

    pub fn forward(&self, cells: &[f32], inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        let n = inv.len();
        let x = Tensor::from_slice(cells, (n, GRID_CHANNELS, 7, 7), dev)?;
        let y = self.conv2.forward(&self.conv1.forward(&x)?.relu()?)?.relu()?;
        let d = y.dim(1)?;
        let cells = y.reshape((n, d, 49))?.transpose(1, 2)?;
        let (iv, im) = self.inventory.forward(inv, dev)?;
        let v = Tensor::cat(&[&cells, &iv], 1)?;
        let mask = Tensor::cat(&[&Tensor::ones((n, 49), candle_core::DType::F32, dev)?, &im], 1)?;
        Ok((v, mask))
    }
}
