//! An auxiliary head for training only: it decodes the state (the List form `[5, 28]` and the
//! inventory `[4, 8]`, 172 values in [0, 1]) from the `[L, d]` observation embedding any
//! perception module hands the controller. One decoder shared by every observation space, so
//! every module learns to put the same state where the same decoder reads it: a gradient for
//! the perception modules from the first step, and embeddings aligned across spaces (the
//! controller then meets an unseen combination's observation space in a familiar form).
//! Its loss is binary cross-entropy per value, averaged; the agent never runs it.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use coin_env::State;
use coin_env::observation::{INVENTORY_LEN, INVENTORY_ROWS, LIST_LEN, LIST_ROWS, write_inventory, write_list};

use crate::error::Result;
use crate::nn::Probe;

/// Values decoded per state.
pub const TARGETS: usize = LIST_LEN + INVENTORY_LEN;

/// Writes the decoder's target for `s` into `out` (`TARGETS` values).
pub fn write_target(s: &State, out: &mut [f32]) {
    let (list, inventory) = out.split_at_mut(LIST_LEN);
    write_list(s, list, &mut [0.0; LIST_ROWS]);
    write_inventory(s, inventory, &mut [0.0; INVENTORY_ROWS]);
}

#[derive(Debug, Clone)]
pub struct StateDecoder(Probe);

impl StateDecoder {
    pub fn new(vb: VarBuilder, input: usize, hidden: usize) -> Result<StateDecoder> {
        Ok(StateDecoder(Probe::new(vb, input, hidden, TARGETS)?))
    }

    /// The mean binary cross-entropy of the decoded `obs` `[n, L, d]` against `targets`
    /// `[n, TARGETS]`.
    pub fn loss(&self, obs: &Tensor, targets: &Tensor) -> Result<Tensor> {
        let z = self.0.forward(obs)?;
        // log(1 + e^z) - t z, written so that no exponential overflows.
        let softplus = (z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        Ok((softplus - (z * targets)?)?.mean_all()?)
    }
}
