//! COIN's networks in candle, and how they learn: a perception module (with its adapter) per
//! observation space, the shared GPT-2 controller, an action head per action space; the
//! tokenizer; batching of episodes into tensors; behavioural cloning with AdamW; per-module
//! checkpoints; in-process evaluation.

pub mod action_head;
pub mod adapter;
pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod controller;
pub mod data;
pub mod error;
pub mod eval;
pub mod fused;
pub mod model;
pub mod nn;
pub mod optim;
pub mod params;
pub mod perception;
pub mod tokenizer;
pub mod train;

pub use config::{Preset, RunConfig};
pub use error::{ModelError, Result};
pub use model::{CoinModel, Learning, ModuleId, Part};
pub use tokenizer::CoinTokenizer;

#[cfg(test)]
mod tests;
