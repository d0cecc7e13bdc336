//! Datasets of expert episodes: one binary file per combination ([`record`]) and a
//! `manifest.json` that says what the folder holds and how to check it.
//!
//! Writing is interrupt-safe: each file is written under a `.tmp` name, flushed to disk and
//! renamed into place; the manifest is written the same way and last, so a folder is complete
//! exactly when its manifest lists every file. A rerun keeps the files that check out and
//! writes the rest.

pub mod record;

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::episode::{Episode, Split};
use crate::expert;
use crate::instruction::Instruction;
use crate::spaces::Combination;

pub use record::{EpisodeRecord, FORMAT_VERSION};

/// The version of `docs/ENV_SPEC.md` the episodes follow.
pub const SPEC_VERSION: u32 = 1;
pub const MANIFEST: &str = "manifest.json";
/// Held by the one generation writing into a folder.
const LOCK: &str = "generate.lock";
const EPISODES_DIR: &str = "episodes";
const FORMAT_NAME: &str = "coin-episodes";

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{dir} holds a dataset of format version {found}; this coin reads and writes version {expected}: choose another --out or delete that folder")]
    OtherFormat { dir: PathBuf, found: u32, expected: u32 },
    #[error("{dir} holds {what}; rerun with those settings to add combinations to it, or choose another --out")]
    OtherSettings { dir: PathBuf, what: String },
    #[error("{0} is not a dataset folder: it has no {MANIFEST} (generate one with `coin data gen --out {0}`)")]
    NotADataset(PathBuf),
    #[error("{path} is not a valid dataset manifest: {reason}")]
    BadManifest { path: PathBuf, reason: String },
    #[error("{path} is damaged: {reason}; delete it and rerun `coin data gen` to write it again")]
    Corrupt { path: PathBuf, reason: String },
    #[error("the dataset in {dir} does not have {combo}")]
    MissingCombination { dir: PathBuf, combo: Combination },
    #[error("cannot {action} {path}: {source} (check the path, its permissions and the free disk space)")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("interrupted; the files already complete are kept, and rerunning the same command finishes the rest")]
    Interrupted,
}

fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> DatasetError + 'a {
    move |source| DatasetError::Io { action, path: path.to_path_buf(), source }
}

/// The manifest: what the folder holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub spec_version: u32,
    pub generator: String,
    pub split: Split,
    pub episodes_per_combination: u64,
    /// Seeds `[first, end)` of every combination's episodes.
    pub seed_range: [u64; 2],
    pub combinations: Vec<ManifestEntry>,
    pub total_episodes: u64,
    pub total_steps: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub combo: String,
    pub file: String,
    pub episodes: u64,
    pub steps: u64,
    pub bytes: u64,
    pub sha256: String,
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetSpec {
    pub combos: Vec<Combination>,
    pub episodes: u64,
    pub split: Split,
}

/// What a generation run did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct GenReport {
    pub written: usize,
    pub kept: usize,
    pub episodes: u64,
}

/// The expert episode of a combination's `index`-th seed of `split`.
pub fn expert_episode(combo: Combination, split: Split, index: u64) -> EpisodeRecord {
    let episode = Episode::sample(combo, split.seed(index));
    let actions = episode.expert_actions();
    let bound = match &episode.instruction {
        Instruction::SortByProperty { property } => expert::sort_lower_bound(&episode.initial, *property, combo.action),
        _ => actions.len() as u32,
    };
    EpisodeRecord { episode, actions, bound: bound.min(255) as u8 }
}

fn file_name(combo: Combination) -> String {
    format!("{EPISODES_DIR}/{}.bin", combo.file_stem())
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Where a file is written before it is renamed to `path` (`NAME.PID-N.tmp`): named by the
/// process and the write, so two writers of the same file (two runs opening one finished
/// dataset both rewrite its manifest) each rename their own complete copy into place, instead
/// of one renaming the other's away and failing.
pub fn temp_beside(path: &Path) -> PathBuf {
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".{}-{n}.tmp", std::process::id()));
    PathBuf::from(tmp)
}

/// Writes `bytes` to `path` so that `path` is either absent or complete.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let tmp = temp_beside(path);
    let written = (|| {
        let mut f = fs::File::create(&tmp).map_err(io("create", &tmp))?;
        f.write_all(bytes).map_err(io("write", &tmp))?;
        f.sync_all().map_err(io("flush to disk", &tmp))?;
        fs::rename(&tmp, path).map_err(io("rename into place", path))
    })();
    if written.is_err() {
        // A full disk: free what the partial file took.
        let _ = fs::remove_file(&tmp);
        return written;
    }
    if let Some(dir) = path.parent() {
        // Make the rename itself durable; some filesystems refuse to sync a directory.
        let _ = fs::File::open(dir).and_then(|d| d.sync_all());
    }
    Ok(())
}

fn read_manifest(dir: &Path) -> Result<Option<Manifest>, DatasetError> {
    let path = dir.join(MANIFEST);
    let text = match fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io("read", &path)(e)),
    };
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| DatasetError::BadManifest { path: path.clone(), reason: e.to_string() })?;
    // The format version first, so a future format gets the right message, not a parse error.
    let found = value.get("format_version").and_then(|v| v.as_u64());
    match found {
        Some(v) if v == FORMAT_VERSION as u64 => {}
        Some(v) => {
            return Err(DatasetError::OtherFormat { dir: dir.to_path_buf(), found: v as u32, expected: FORMAT_VERSION });
        }
        None => {
            return Err(DatasetError::BadManifest { path, reason: "it has no format_version".into() });
        }
    }
    let m: Manifest = serde_json::from_value(value).map_err(|e| DatasetError::BadManifest { path: path.clone(), reason: e.to_string() })?;
    if m.format != FORMAT_NAME {
        return Err(DatasetError::BadManifest { path, reason: format!("its format is '{}', not '{FORMAT_NAME}'", m.format) });
    }
    Ok(Some(m))
}

/// Whether the file at `path` is a complete, intact file of `combo` for `spec`.
fn complete_file(path: &Path, combo: Combination, spec: &DatasetSpec) -> Option<(Vec<u8>, Vec<EpisodeRecord>)> {
    let bytes = fs::read(path).ok()?;
    let (h, records) = record::decode(&bytes).ok()?;
    let matches = h.combo == combo && h.split == spec.split && h.first_seed == spec.split.seed(0) && h.count as u64 == spec.episodes;
    matches.then_some((bytes, records))
}

fn entry(combo: Combination, bytes: &[u8], records: &[EpisodeRecord]) -> ManifestEntry {
    ManifestEntry {
        combo: combo.to_string(),
        file: file_name(combo),
        episodes: records.len() as u64,
        steps: records.iter().map(|r| r.actions.len() as u64).sum(),
        bytes: bytes.len() as u64,
        sha256: sha256_hex(bytes),
    }
}

/// Generates `spec` into `dir` on `threads` threads (0: all cores), calling `progress` with
/// each batch of finished episodes, and stopping cleanly when `stop` is set.
pub fn generate(dir: &Path, spec: &DatasetSpec, threads: usize, progress: &(dyn Fn(u64) + Sync), stop: &AtomicBool) -> Result<GenReport, DatasetError> {
    if dir.exists() && !dir.is_dir() {
        return Err(io("use as a folder", dir)(std::io::Error::new(std::io::ErrorKind::AlreadyExists, "it is a file")));
    }
    let episodes_dir = dir.join(EPISODES_DIR);
    fs::create_dir_all(&episodes_dir).map_err(io("create", &episodes_dir))?;
    // One writer at a time: a second generation into the folder (two experiments sharing one
    // `--out`) waits, then finds the first's files complete. The system frees the lock when
    // its process dies.
    let lock_path = dir.join(LOCK);
    let lock = fs::OpenOptions::new().create(true).truncate(false).write(true).open(&lock_path).map_err(io("open", &lock_path))?;
    lock.lock().map_err(io("lock", &lock_path))?;
    let previous = read_manifest(dir)?;
    if let Some(m) = &previous
        && (m.split != spec.split || m.episodes_per_combination != spec.episodes)
    {
        let what = format!("a {} dataset of {} episodes per combination", m.split, m.episodes_per_combination);
        return Err(DatasetError::OtherSettings { dir: dir.to_path_buf(), what });
    }
    // Leftovers of an interrupted write are never complete (under the lock, no writer is live).
    for e in fs::read_dir(&episodes_dir).map_err(io("list", &episodes_dir))?.flatten() {
        if e.path().extension().is_some_and(|x| x == "tmp") {
            let _ = fs::remove_file(e.path());
        }
    }

    let mut all: Vec<Combination> = spec.combos.clone();
    if let Some(m) = &previous {
        for e in &m.combinations {
            let c: Combination =
                e.combo.parse().map_err(|err: crate::spaces::SpecError| DatasetError::BadManifest { path: dir.join(MANIFEST), reason: err.to_string() })?;
            all.push(c);
        }
    }
    all.sort();
    all.dedup();

    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a thread pool");
    let mut report = GenReport::default();
    let entries: Vec<Result<(ManifestEntry, bool), DatasetError>> = pool.install(|| {
        all.par_iter()
            .map(|&combo| {
                let path = dir.join(file_name(combo));
                if let Some((bytes, records)) = complete_file(&path, combo, spec) {
                    progress(records.len() as u64);
                    return Ok((entry(combo, &bytes, &records), false));
                }
                let records: Vec<Option<EpisodeRecord>> = (0..spec.episodes)
                    .into_par_iter()
                    .map(|i| {
                        if stop.load(Ordering::Relaxed) {
                            return None;
                        }
                        let r = expert_episode(combo, spec.split, i);
                        progress(1);
                        Some(r)
                    })
                    .collect();
                let records: Option<Vec<EpisodeRecord>> = records.into_iter().collect();
                let records = records.ok_or(DatasetError::Interrupted)?;
                let bytes = record::encode(combo, spec.split, spec.split.seed(0), &records);
                if stop.load(Ordering::Relaxed) {
                    return Err(DatasetError::Interrupted);
                }
                write_atomically(&path, &bytes)?;
                Ok((entry(combo, &bytes, &records), true))
            })
            .collect()
    });
    let mut manifest_entries = Vec::with_capacity(entries.len());
    let mut first_error = None;
    for e in entries {
        match e {
            Ok((entry, written)) => {
                if written {
                    report.written += 1;
                } else {
                    report.kept += 1;
                }
                report.episodes += entry.episodes;
                manifest_entries.push(entry);
            }
            // Prefer a real failure over the interruption it may have caused.
            Err(DatasetError::Interrupted) => {
                first_error.get_or_insert(DatasetError::Interrupted);
            }
            Err(e) => {
                if matches!(first_error, None | Some(DatasetError::Interrupted)) {
                    first_error = Some(e);
                }
            }
        }
    }
    if let Some(e) = first_error {
        return Err(e);
    }
    let manifest = Manifest {
        format: FORMAT_NAME.to_string(),
        format_version: FORMAT_VERSION,
        spec_version: SPEC_VERSION,
        generator: format!("coin-env {}", env!("CARGO_PKG_VERSION")),
        split: spec.split,
        episodes_per_combination: spec.episodes,
        seed_range: [spec.split.seed(0), spec.split.seed(0) + spec.episodes],
        total_episodes: manifest_entries.iter().map(|e| e.episodes).sum(),
        total_steps: manifest_entries.iter().map(|e| e.steps).sum(),
        combinations: manifest_entries,
    };
    let json = serde_json::to_string_pretty(&manifest).expect("a manifest serializes");
    write_atomically(&dir.join(MANIFEST), json.as_bytes())?;
    Ok(report)
}

/// A complete dataset folder.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Dataset {
    /// Opens `dir`, checking its manifest (the files are checked when read).
    pub fn open(dir: &Path) -> Result<Dataset, DatasetError> {
        if !dir.is_dir() {
            return Err(DatasetError::NotADataset(dir.to_path_buf()));
        }
        let manifest = read_manifest(dir)?.ok_or_else(|| DatasetError::NotADataset(dir.to_path_buf()))?;
        check_entries(&manifest).map_err(|reason| DatasetError::BadManifest { path: dir.join(MANIFEST), reason })?;
        Ok(Dataset { dir: dir.to_path_buf(), manifest })
    }

    /// The combinations the dataset holds, in index order.
    pub fn combos(&self) -> Vec<Combination> {
        self.manifest.combinations.iter().filter_map(|e| e.combo.parse().ok()).collect()
    }

    /// Every episode of `combo`, after checking the file against the manifest.
    pub fn episodes(&self, combo: Combination) -> Result<Vec<EpisodeRecord>, DatasetError> {
        let name = combo.to_string();
        let entry = self.manifest.combinations.iter().find(|e| e.combo == name).ok_or(DatasetError::MissingCombination { dir: self.dir.clone(), combo })?;
        let path = self.dir.join(&entry.file);
        let corrupt = |reason: String| DatasetError::Corrupt { path: path.clone(), reason };
        let bytes = fs::read(&path).map_err(io("read", &path))?;
        if sha256_hex(&bytes) != entry.sha256 {
            return Err(corrupt("its SHA-256 differs from the manifest's".into()));
        }
        let (header, records) = record::decode(&bytes).map_err(corrupt)?;
        if header.combo != combo || header.split != self.manifest.split {
            return Err(corrupt(format!("it holds {} {} episodes", header.combo, header.split)));
        }
        let steps: u64 = records.iter().map(|r| r.actions.len() as u64).sum();
        if (records.len() as u64, steps) != (entry.episodes, entry.steps) {
            return Err(corrupt(format!(
                "it holds {} episodes of {steps} steps, the manifest lists {} episodes of {} steps",
                records.len(),
                entry.episodes,
                entry.steps
            )));
        }
        Ok(records)
    }
}

/// Checks what the manifest says of its files against itself: each combination once, in the
/// file `generate` writes for it (never a path out of the folder), with the counts it sums to.
fn check_entries(m: &Manifest) -> Result<(), String> {
    let mut seen = std::collections::BTreeSet::new();
    for e in &m.combinations {
        let combo: Combination = e.combo.parse().map_err(|err| format!("{err}"))?;
        if !seen.insert(combo) {
            return Err(format!("combination {combo} is listed twice"));
        }
        if e.file != file_name(combo) {
            return Err(format!("combination {combo}'s file is '{}', expected '{}'", e.file, file_name(combo)));
        }
        if e.episodes != m.episodes_per_combination {
            return Err(format!("combination {combo} lists {} episodes, but episodes_per_combination is {}", e.episodes, m.episodes_per_combination));
        }
    }
    let sum = |count: fn(&ManifestEntry) -> u64| m.combinations.iter().try_fold(0u64, |n, e| n.checked_add(count(e)));
    let (episodes, steps) = (sum(|e| e.episodes), sum(|e| e.steps));
    if episodes != Some(m.total_episodes) || steps != Some(m.total_steps) {
        let show = |n: Option<u64>| n.map_or("more than a u64 holds".to_string(), |n| n.to_string());
        return Err(format!(
            "total_episodes {} and total_steps {} are not the sums over its combinations ({} and {})",
            m.total_episodes,
            m.total_steps,
            show(episodes),
            show(steps)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests;
