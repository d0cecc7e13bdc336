//! Gradients through frozen modules, for training a new perception module against a
//! controller and action heads that only answer questions (paper §5.3; DESIGN.md "Hot-plug").
//! A trainer that holds nothing but its own module chains them:
//!
//! 1. its module embeds the observations: `obs = P(x)`;
//! 2. the controller gives the action embeddings `emb = C(obs, prompts)` (with a pointer, its
//!    queries read the module's slots too: `obs` is then the pooled vectors and the slots);
//! 3. each action head gives its rows' losses and `∂loss/∂emb` ([`head_loss_grad`]);
//! 4. the controller turns `∂loss/∂emb` (and, with a pointer, `∂loss/∂` its logits, from the
//!    pointer loss the trainer computes on them) into `∂loss/∂obs` ([`controller_vjp`]);
//! 5. the trainer back-propagates `∂loss/∂obs` through its own module only.
//!
//! The frozen modules' weights are plain tensors, not variables: nothing of them enters the
//! autograd graph but the path from their input to their output.

use candle_core::{Tensor, Var};

use crate::action_head::ActionHead;
use crate::controller::{Controller, Prompts};
use crate::error::{ModelError, Result};
use crate::perception::Observation;
use crate::plug::HeadAnswer;

/// The cross-entropy of each of `targets` under `head` at action embeddings `emb` `[n, q, d]`,
/// the head's greedy actions, and the gradient of the summed loss with respect to `emb`.
pub fn head_loss_grad(head: &ActionHead, emb: &Tensor, targets: &[u32]) -> Result<HeadAnswer> {
    let n = emb.dim(0)?;
    if targets.len() != n {
        return Err(ModelError::Invalid(format!("{} targets for {n} action embeddings", targets.len())));
    }
    if let Some(&t) = targets.iter().find(|&&t| t as usize >= head.space.num_actions()) {
        return Err(ModelError::Invalid(format!("action {t} is not in {}", head.space)));
    }
    let x = Var::from_tensor(&emb.detach())?;
    let t = Tensor::from_slice(targets, (n, 1), emb.device())?;
    let logits = head.forward(x.as_tensor())?;
    let losses = candle_nn::ops::log_softmax(&logits, 1)?.gather(&t, 1)?.neg()?.squeeze(1)?;
    let grads = losses.sum_all()?.backward()?;
    let grad = grads.get(x.as_tensor()).cloned().unwrap_or(x.zeros_like()?);
    Ok(HeadAnswer { losses: losses.to_vec1::<f32>()?, greedy: logits.argmax(1)?.to_vec1::<u32>()?, grad })
}

/// The gradient with respect to what perception sends, `o.joined()` `[n, L + S, d]`, of
/// `⟨C(o, prompts), upstream⟩` plus, with a pointer, `⟨its logits, pointer_upstream⟩`: the
/// vector–Jacobian product of the controller at `o` (the slots' part is zero-length without
/// a pointer).
pub fn controller_vjp(controller: &Controller, o: &Observation, prompts: &Prompts, upstream: &Tensor, pointer_upstream: Option<&Tensor>) -> Result<Tensor> {
    let x = Var::from_tensor(&o.joined()?.detach())?;
    let at = Observation::split(x.as_tensor(), o.pooled.dim(1)?, o.slots.as_ref().map(|(_, m)| m.clone()))?;
    let (out, logits) = controller.forward_observed(&at, prompts)?;
    if out.dims() != upstream.dims() {
        return Err(ModelError::Invalid(format!("an upstream gradient of shape {:?} for outputs {:?}", upstream.dims(), out.dims())));
    }
    let mut product = (out * upstream.detach())?.sum_all()?;
    if let (Some(logits), Some(up)) = (logits, pointer_upstream) {
        if logits.dims() != up.dims() {
            return Err(ModelError::Invalid(format!("a pointer gradient of shape {:?} for logits {:?}", up.dims(), logits.dims())));
        }
        product = (product + (logits * up.detach())?.sum_all()?)?;
    }
    let grads = product.backward()?;
    Ok(grads.get(x.as_tensor()).cloned().unwrap_or(x.zeros_like()?))
}
