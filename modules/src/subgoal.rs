//! An auxiliary head for training only: from the action queries' outputs (what the action
//! heads read) it names the cell where the expert next picks, drops or says done
//! ([`coin_env::subgoal`]): for GoTo the target, for the object tasks the cell of the object
//! the instruction names, then where it goes. The action alone says little of that (a move
//! north fits many goals); this target needs the instruction read and bound to the
//! observation at every step, which is what the agent's failures lack (docs/results/learning,
//! "Where the failures start"). One decoder shared by every action space; cross-entropy over
//! the 49 cells. The agent never runs it.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use coin_env::state::GRID_SIZE;

use crate::error::Result;
use crate::nn::Probe;

/// Cells a subgoal can name.
pub const CELLS: usize = (GRID_SIZE * GRID_SIZE) as usize;

#[derive(Debug, Clone)]
pub struct SubgoalDecoder(Probe);

impl SubgoalDecoder {
    pub fn new(vb: VarBuilder, input: usize, hidden: usize) -> Result<SubgoalDecoder> {
        Ok(SubgoalDecoder(Probe::new(vb, input, hidden, CELLS)?))
    }

    /// The cells' logits `[n, CELLS]` decoded from `emb` `[n, action_tokens, d]`.
    pub fn logits(&self, emb: &Tensor) -> Result<Tensor> {
        Ok(self.0.forward(emb)?)
    }

    /// The mean cross-entropy of the cells decoded from `emb` `[n, action_tokens, d]` against
    /// `cells` `[n]`.
    pub fn loss(&self, emb: &Tensor, cells: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::loss::cross_entropy(&self.logits(emb)?, cells)?)
    }
}
