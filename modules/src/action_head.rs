//! An action head: the `4 × d` action embedding flattened, two Linear + ReLU layers, and a
//! final Linear to the action space's action count (logits; the softmax is in the loss).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use coin_env::ActionSpace;

use crate::error::Result;
use crate::nn::Dense;

#[derive(Debug, Clone)]
pub struct ActionHead {
    pub space: ActionSpace,
    fc1: Dense,
    fc2: Dense,
    out: Dense,
}

impl ActionHead {
    pub fn new(vb: VarBuilder, space: ActionSpace, input: usize, hidden: usize) -> Result<ActionHead> {
        Ok(ActionHead {
            space,
            fc1: Dense::kaiming(vb.pp("fc1"), input, hidden)?,
            fc2: Dense::kaiming(vb.pp("fc2"), hidden, hidden)?,
            out: Dense::kaiming(vb.pp("out"), hidden, space.num_actions())?,
        })
    }

    /// Action embeddings `[n, q, d]` to logits `[n, actions]`.
    pub fn forward(&self, emb: &Tensor) -> Result<Tensor> {
        let x = emb.flatten_from(1)?;
        let h = self.fc2.forward_relu(&self.fc1.forward_relu(&x)?)?;
        Ok(self.out.forward(&h)?)
    }
}
