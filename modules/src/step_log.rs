//! `RUN/steps.jsonl`: one JSON line per training step, written while a run trains (`coin
//! train`, `coin plug train`), so its curves can be drawn as it goes (`coin watch`). Lines are
//! flushed about once a second and at each epoch's end. A resumed run trains the steps after
//! its last checkpoint again and writes them again: a reader keeps the newest line of a step.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::checkpoint::RunDir;
use crate::error::{ModelError, Result};

/// One training step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub epoch: usize,
    /// The step over the whole run, from 1.
    pub step: usize,
    pub loss: f64,
    pub accuracy: f64,
    pub learning_rate: f64,
    pub grad_norm: f64,
    pub unix_ms: u64,
}

/// The log's path in `run`.
pub fn path(run: &RunDir) -> PathBuf {
    run.0.join("steps.jsonl")
}

/// Appends to a run's step log.
pub struct StepLog {
    path: PathBuf,
    out: BufWriter<std::fs::File>,
    flushed: Instant,
}

impl StepLog {
    pub fn open(run: &RunDir) -> Result<StepLog> {
        let path = path(run);
        let file = std::fs::OpenOptions::new().create(true).append(true).read(true).open(&path).map_err(|e| ModelError::io("open", &path, e))?;
        let mut log = StepLog { path, out: BufWriter::new(file), flushed: Instant::now() };
        // A line a killed run left unfinished ends here, so the next one starts whole.
        if ends_mid_line(log.out.get_mut()).map_err(|e| ModelError::io("read", &log.path, e))? {
            writeln!(log.out).map_err(|e| ModelError::io("write", &log.path, e))?;
        }
        Ok(log)
    }

    pub fn write(&mut self, r: &StepRecord) -> Result<()> {
        let line = serde_json::to_string(r).expect("a step serializes");
        writeln!(self.out, "{line}").map_err(|e| ModelError::io("write", &self.path, e))?;
        if self.flushed.elapsed() > Duration::from_secs(1) {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<()> {
        self.flushed = Instant::now();
        self.out.flush().map_err(|e| ModelError::io("write", &self.path, e))
    }
}

fn ends_mid_line(f: &mut std::fs::File) -> std::io::Result<bool> {
    use std::io::{Read, Seek, SeekFrom};
    if f.metadata()?.len() == 0 {
        return Ok(false);
    }
    f.seek(SeekFrom::End(-1))?;
    let mut last = [0u8];
    f.read_exact(&mut last)?;
    Ok(last[0] != b'\n')
}

/// The steps in a log, each the newest line written for it, in step order. A line cut short
/// (the run was killed mid-write) or unreadable is skipped. No log reads as no steps.
pub fn read(path: &Path) -> Vec<StepRecord> {
    let mut tail = Tail::new(path);
    tail.poll();
    tail.steps
}

/// A step log read as it grows: each [`Tail::poll`] reads only what was written since.
pub struct Tail {
    path: PathBuf,
    offset: u64,
    /// The start of a line not finished yet.
    partial: Vec<u8>,
    pub steps: Vec<StepRecord>,
}

impl Tail {
    pub fn new(path: &Path) -> Tail {
        Tail { path: path.to_path_buf(), offset: 0, partial: Vec::new(), steps: Vec::new() }
    }

    /// Reads the lines written since the last call; whether there were any.
    pub fn poll(&mut self) -> bool {
        use std::io::{Read, Seek, SeekFrom};
        let Ok(mut file) = std::fs::File::open(&self.path) else { return false };
        let len = file.metadata().map_or(0, |m| m.len());
        if len < self.offset {
            // Written anew (the run folder was replaced): start over.
            *self = Tail::new(&self.path);
        }
        if len == self.offset || file.seek(SeekFrom::Start(self.offset)).is_err() {
            return false;
        }
        let mut bytes = std::mem::take(&mut self.partial);
        let Ok(n) = file.take(len - self.offset).read_to_end(&mut bytes) else { return false };
        self.offset += n as u64;
        let complete = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        self.partial = bytes.split_off(complete);
        let before = self.steps.len();
        for line in bytes.split(|&b| b == b'\n') {
            let Ok(r) = serde_json::from_slice::<StepRecord>(line) else { continue };
            // A resumed run: what it trains again replaces what was written before.
            while self.steps.last().is_some_and(|s| s.step >= r.step) {
                self.steps.pop();
            }
            self.steps.push(r);
        }
        before != self.steps.len() || n > 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(step: usize, loss: f64) -> StepRecord {
        StepRecord { epoch: 1, step, loss, accuracy: 0.5, learning_rate: 1e-3, grad_norm: 1.0, unix_ms: 0 }
    }

    #[test]
    fn a_resumed_run_s_steps_replace_the_ones_it_trains_again_and_a_torn_line_is_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir(dir.path().to_path_buf());
        let mut log = StepLog::open(&run).unwrap();
        for s in 1..=5 {
            log.write(&step(s, 1.0)).unwrap();
        }
        log.flush().unwrap();
        drop(log);
        // Killed mid-line, then resumed from the checkpoint after step 3.
        std::fs::OpenOptions::new().append(true).open(path(&run)).unwrap().write_all(b"{\"epoch\":1,\"st").unwrap();
        let mut log = StepLog::open(&run).unwrap();
        for s in 4..=6 {
            log.write(&step(s, 2.0)).unwrap();
        }
        log.flush().unwrap();
        let read = read(&path(&run));
        let got: Vec<(usize, f64)> = read.iter().map(|r| (r.step, r.loss)).collect();
        assert_eq!(got, [(1, 1.0), (2, 1.0), (3, 1.0), (4, 2.0), (5, 2.0), (6, 2.0)]);
        assert!(super::read(&dir.path().join("missing.jsonl")).is_empty());
    }
}
