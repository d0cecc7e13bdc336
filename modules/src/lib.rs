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
pub mod dagger;
pub mod data;
pub mod error;
pub mod eval;
pub mod fused;
pub mod gradients;
pub mod model;
pub mod nn;
pub mod optim;
pub mod params;
pub mod perception;
pub mod plug;
pub mod pointer;
pub mod state_decoder;
pub mod step_log;
pub mod subgoal;
pub mod tokenizer;
pub mod train;

pub use config::{Preset, RunConfig};
pub use error::{ModelError, Result};
pub use model::{CoinModel, Learning, ModuleId, Part};
pub use tokenizer::CoinTokenizer;

#[cfg(test)]
mod tests;

/// Process-wide settings that make candle fast on the CPU; call first thing in `main`, before
/// any thread starts.
///
/// - glibc hands buffers above 128 KiB back to the kernel when freed, and candle allocates a
///   fresh one for every operation, so every step paid page faults for its activations (a
///   third of the time, measured with `perf`); keeping freed memory in the heap avoids that.
/// - candle asks how many cores to use at every matrix product, by reading `/proc/cpuinfo`,
///   unless `RAYON_NUM_THREADS` is set; set it once to the cores this process may use.
pub fn runtime_setup() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes glibc's allocation thresholds.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: called at the start of main, before any other thread reads the environment.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
}
