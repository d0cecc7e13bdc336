//! What can go wrong in building, loading, training and evaluating a model, each naming the
//! bad value and, where there is one, the fix.

use std::path::{Path, PathBuf};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("cannot {action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a usable checkpoint: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("{path} is not a valid {what}: {reason}")]
    Config { path: PathBuf, what: &'static str, reason: String },
    #[error("{0}")]
    Invalid(String),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error(transparent)]
    Dataset(#[from] coin_env::dataset::DatasetError),
    /// A frozen module answering from another process failed to (see `plug::FrozenRest`).
    #[error("the frozen modules' service: {0}")]
    Service(String),
    #[error("interrupted; the last complete epoch is saved, and `--resume` goes on from it")]
    Interrupted,
}

impl ModelError {
    pub fn io(action: &'static str, path: &Path, source: std::io::Error) -> ModelError {
        ModelError::Io { action, path: path.to_path_buf(), source }
    }
}

pub type Result<T> = std::result::Result<T, ModelError>;
