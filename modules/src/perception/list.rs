//! List: two 1-D convolutions of kernel 1 (a shared layer per row) with ReLU over the
//! `[5, 28]` rows, one vector per row, then the inventory's four.

use candle_core::{Device, Module, Tensor};
use candle_nn::VarBuilder;
use coin_env::observation::{LIST_ROWS, LIST_WIDTH};

use super::{InventoryEncoder, InventoryInput};
use crate::error::Result;
use crate::nn::Dense;

pub const LENGTH: usize = LIST_ROWS + 4;

#[derive(Debug, Clone)]
pub struct ListEncoder {
    conv1: Dense,
    conv2: Dense,
    inventory: InventoryEncoder,
}

impl ListEncoder {
    pub fn new(vb: VarBuilder, hidden: usize, d: usize) -> Result<ListEncoder> {
        Ok(ListEncoder {
            conv1: Dense::kaiming(vb.pp("conv1"), LIST_WIDTH, hidden)?,
            conv2: Dense::kaiming(vb.pp("conv2"), hidden, d)?,
            inventory: InventoryEncoder::new(vb.pp("inventory"), hidden, d)?,
        })
    }

    pub fn forward(&self, rows: &[f32], mask: &[f32], inv: &InventoryInput, dev: &Device) -> Result<(Tensor, Tensor)> {
        let n = inv.len();
        let x = Tensor::from_slice(rows, (n, LIST_ROWS, LIST_WIDTH), dev)?;
        let m = Tensor::from_slice(mask, (n, LIST_ROWS), dev)?;
        let y = self.conv2.forward(&self.conv1.forward_relu(&x)?)?.broadcast_mul(&m.unsqueeze(2)?)?;
        let (iv, im) = self.inventory.forward(inv, dev)?;
        Ok((Tensor::cat(&[&y, &iv], 1)?, Tensor::cat(&[&m, &im], 1)?))
    }
}
