//! Files on disk: atomic writes, safetensors, and the layout of a run folder.
//!
//! ```text
//! RUN/run.json                          the run's manifest
//! RUN/tokenizer.json
//! RUN/controller/{config.json, model.safetensors}
//! RUN/perception/SPACE/{config.json, model.safetensors}   the encoder and its adapter
//! RUN/action_head/SPACE/{config.json, model.safetensors}
//! RUN/trainer/{state.json, optimizer.safetensors}         for --resume
//! ```

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use crate::error::{ModelError, Result};

/// Writes `bytes` so that `path` is either its old self or complete, never half-written.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io("create", dir, e))?;
    }
    let tmp = coin_env::dataset::temp_beside(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| ModelError::io("create", &tmp, e))?;
        f.write_all(bytes).map_err(|e| ModelError::io("write", &tmp, e))?;
        f.sync_all().map_err(|e| ModelError::io("flush to disk", &tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| ModelError::io("rename into place", path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The SHA-256 of a file's bytes, in hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io("read", path, e))?;
    Ok(<sha2::Sha256 as sha2::Digest>::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect())
}

pub fn write_safetensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let views: Vec<(String, Tensor)> = names.iter().map(|n| ((*n).clone(), tensors[*n].clone())).collect();
    let bytes = safetensors::tensor::serialize(views.iter().map(|(n, t)| (n.as_str(), t)), None)
        .map_err(|e| ModelError::Invalid(format!("serializing {}: {e}", path.display())))?;
    write_atomically(path, &bytes)
}

pub fn write_json<T: serde::Serialize>(value: &T, path: &Path) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("configurations serialize");
    write_atomically(path, text.as_bytes())
}

pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &'static str) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::io("read", path, e))?;
    serde_json::from_str(&text).map_err(|e| ModelError::Config { path: path.to_path_buf(), what, reason: e.to_string() })
}

/// A folder holding one complete set of modules.
#[derive(Debug, Clone)]
pub struct ModuleDir(pub PathBuf);

impl ModuleDir {
    /// The folder of one module: `controller`, or `perception/SPACE`, `action_head/SPACE`.
    pub fn module(&self, kind: &str, space: Option<&str>) -> PathBuf {
        match space {
            Some(s) => self.0.join(kind).join(s),
            None => self.0.join(kind),
        }
    }
}

/// A run folder: `run.json`, `tokenizer.json`, and `checkpoints/epoch-NNN/` module sets, the
/// newest complete one named by `run.json` (a crash mid-save leaves the previous one named).
#[derive(Debug, Clone)]
pub struct RunDir(pub PathBuf);

impl RunDir {
    pub fn manifest(&self) -> PathBuf {
        self.0.join("run.json")
    }
    pub fn tokenizer(&self) -> PathBuf {
        self.0.join("tokenizer.json")
    }
    pub fn checkpoint(&self, epoch: usize) -> ModuleDir {
        ModuleDir(self.0.join("checkpoints").join(format!("epoch-{epoch:03}")))
    }
}
