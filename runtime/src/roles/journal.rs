//! The env worker's episode journal: a line when an episode starts and one when it ends, so an
//! env worker restarted after a crash plays only what is left. Episodes that had started and
//! not ended when it died are the interrupted ones; they are played again from their start.
//!
//! ```text
//! start <combo> <episode>
//! end <env> <combo> <episode> <status: 0 failed, 1 succeeded, 2 unserved> <steps> <actions digest, hex>
//! ```
//!
//! Lines are written whole and flushed once per loop; a line cut short by a kill (the last,
//! without its newline) is ignored.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::env_worker::EpisodeResult;

/// What an earlier incarnation of the env worker left in the journal.
#[derive(Debug, Default, PartialEq)]
pub struct Resumed {
    pub finished: Vec<EpisodeResult>,
    /// Episodes (combination, episode) started and never ended: cut short by the crash.
    pub interrupted: BTreeSet<(u32, u32)>,
}

pub struct Journal {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl Journal {
    /// Opens `path` for appending, after reading what is in it already.
    pub fn open(path: &Path) -> anyhow::Result<(Journal, Resumed)> {
        let fail = |what: &str, e: std::io::Error| anyhow::anyhow!("{what} the episode journal {}: {e}", path.display());
        let file = std::fs::OpenOptions::new().create(true).read(true).append(true).open(path).map_err(|e| fail("opening", e))?;
        let text = std::fs::read_to_string(path).map_err(|e| fail("reading", e))?;
        // Only lines ended by a newline were written whole: a torn last one is cut off.
        let whole = text.rfind('\n').map_or(0, |end| end + 1);
        if whole < text.len() {
            file.set_len(whole as u64).map_err(|e| fail("truncating", e))?;
        }
        let resumed = read(&text[..whole]).map_err(|e| anyhow::anyhow!("the episode journal {}: {e}", path.display()))?;
        Ok((Journal { path: path.to_path_buf(), out: std::io::BufWriter::new(file) }, resumed))
    }

    pub fn started(&mut self, combo: u32, episode: u32) -> anyhow::Result<()> {
        writeln!(self.out, "start {combo} {episode}").map_err(|e| self.error(e))
    }

    pub fn ended(&mut self, e: &EpisodeResult) -> anyhow::Result<()> {
        let status = if e.unserved { 2 } else { e.success as u8 };
        writeln!(self.out, "end {} {} {} {status} {} {:x}", e.env, e.combo, e.episode, e.steps, e.actions).map_err(|e| self.error(e))
    }

    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.out.flush().map_err(|e| self.error(e))
    }

    fn error(&self, e: std::io::Error) -> anyhow::Error {
        anyhow::anyhow!("writing the episode journal {}: {e}", self.path.display())
    }
}

fn read(text: &str) -> Result<Resumed, String> {
    let mut r = Resumed::default();
    let mut started = BTreeSet::new();
    for (k, line) in text.lines().enumerate() {
        let bad = || format!("line {} is not a journal line: '{line}'", k + 1);
        let f: Vec<&str> = line.split(' ').collect();
        let num = |i: usize| f.get(i).and_then(|v| v.parse::<u32>().ok()).ok_or_else(bad);
        match f[0] {
            "start" if f.len() == 3 => {
                started.insert((num(1)?, num(2)?));
            }
            "end" if f.len() == 7 => {
                let status = num(4)?;
                let actions = u64::from_str_radix(f[6], 16).map_err(|_| bad())?;
                if status > 2 {
                    return Err(bad());
                }
                let e = EpisodeResult { env: num(1)?, combo: num(2)?, episode: num(3)?, success: status == 1, unserved: status == 2, steps: num(5)?, actions };
                started.remove(&(e.combo, e.episode));
                r.finished.push(e);
            }
            _ => return Err(bad()),
        }
    }
    let done: BTreeSet<(u32, u32)> = r.finished.iter().map(|e| (e.combo, e.episode)).collect();
    r.interrupted = started.difference(&done).copied().collect();
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_journal_reads_back_what_was_written_and_a_torn_line_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j");
        let e = EpisodeResult { env: 3, combo: 1, episode: 7, success: true, unserved: false, steps: 12, actions: 0xdead_beef_0123 };
        {
            let (mut j, r) = Journal::open(&path).unwrap();
            assert_eq!(r, Resumed::default());
            j.started(1, 7).unwrap();
            j.started(0, 2).unwrap();
            j.ended(&e).unwrap();
            j.flush().unwrap();
        }
        // A kill in the middle of a line.
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"end 4 0 2 1 9").unwrap();
        let (mut j, r) = Journal::open(&path).unwrap();
        assert_eq!(r.finished, [e]);
        assert_eq!(r.interrupted, BTreeSet::from([(0, 2)]));
        j.started(0, 2).unwrap();
        j.flush().unwrap();
        drop(j);
        let (_, r) = Journal::open(&path).unwrap();
        assert_eq!(r.interrupted, BTreeSet::from([(0, 2)]), "the torn line was cut off, the next one reads");

        std::fs::write(&path, "start 1 2\nend 1 2 x 1 4 ff\n").unwrap();
        let err = Journal::open(&path).err().unwrap().to_string();
        assert!(err.contains("line 2") && err.contains("end 1 2 x"), "{err}");
    }
}
