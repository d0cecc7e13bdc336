//! One host's share of a graph's processes, and its bridge if the graph spans hosts, as the
//! launcher and `coin host` both run them: started, restarted by their policy when they die
//! (the dead node's iceoryx2 resources removed first), and stopped on every path. Dropping a
//! [`Supervisor`] ends whatever still runs, so an error anywhere leaves no process behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::graph::{Graph, ProcessSpec, Restart, Role};
use crate::launcher::{Incarnation, LaunchOptions, MAX_RESTARTS, clean_dead_nodes, command, rss_kib, signal, start_bridge, stop_bridge};

struct Running {
    spec: ProcessSpec,
    child: Child,
    restarts: u32,
    /// Ended by itself, successfully (a perception module replaced by a plugged one).
    finished: bool,
}

struct Bridge {
    child: Child,
    /// The graph file it was started with, and this host's name in it.
    file: PathBuf,
    host: String,
    restarts: u32,
}

/// A process as [`Supervisor::look`] finds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Look {
    pub pid: u32,
    pub restarts: u32,
    pub state: LookState,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LookState {
    Alive,
    Finished,
    Dead,
}

/// The processes one host runs.
pub struct Supervisor<'a> {
    graph: &'a Graph,
    opts: &'a LaunchOptions,
    image_size: usize,
    journal: PathBuf,
    /// How log lines start: `[launcher]`, `[host b]`.
    who: String,
    /// Whether the env worker ending by itself ends this host's share (on a joined host, the
    /// launcher's Stop ends it); else that is a failure, the launcher waiting for its results.
    env_may_end: bool,
    running: Vec<Running>,
    bridge: Option<Bridge>,
}

impl<'a> Supervisor<'a> {
    /// A supervisor of nothing yet; the env worker journals its episodes into `journal`.
    pub fn new(graph: &'a Graph, opts: &'a LaunchOptions, image_size: usize, journal: &Path, who: &str, env_may_end: bool) -> Supervisor<'a> {
        Supervisor { graph, opts, image_size, journal: journal.to_path_buf(), who: who.to_string(), env_may_end, running: Vec::new(), bridge: None }
    }

    /// Starts this host's bridge from `file` and waits until it reaches the other hosts'.
    pub fn start_bridge(&mut self, file: &Path, host: &str, stop: &AtomicBool) -> anyhow::Result<()> {
        let child = start_bridge(&self.opts.binary, file, host, self.opts.ready_timeout, stop)?;
        self.bridge = Some(Bridge { child, file: file.to_path_buf(), host: host.to_string(), restarts: 0 });
        Ok(())
    }

    fn spawn(&self, p: &ProcessSpec, restarts: u32) -> anyhow::Result<Child> {
        let incarnation = Incarnation { journal: &self.journal, restarts };
        command(self.graph, p, self.opts, self.image_size, incarnation).spawn().with_context(|| format!("starting process '{}'", p.name))
    }

    /// Starts `processes`.
    pub fn start<'p>(&mut self, processes: impl IntoIterator<Item = &'p ProcessSpec>) -> anyhow::Result<()> {
        for p in processes {
            let child = self.spawn(p, 0)?;
            self.running.push(Running { spec: p.clone(), child, restarts: 0, finished: false });
        }
        Ok(())
    }

    /// Fails if a process has ended (while the graph waits for every one to be ready).
    pub fn none_ended(&mut self) -> anyhow::Result<()> {
        for r in &mut self.running {
            if let Some(status) = r.child.try_wait()? {
                bail!("process '{}' ended before it was ready ({status})", r.spec.name);
            }
        }
        Ok(())
    }

    /// Restarts the bridge and every process that died, by their policies; returns the
    /// processes restarted. Fails when one may not be restarted (any more).
    pub fn restart_the_dead(&mut self, stop: &AtomicBool) -> anyhow::Result<Vec<ProcessSpec>> {
        let who = &self.who;
        if let Some(b) = &mut self.bridge
            && let Some(status) = b.child.try_wait()?
        {
            if b.restarts >= MAX_RESTARTS {
                bail!("the bridge ended ({status}) after {MAX_RESTARTS} restarts; not restarting it again");
            }
            // Its ports stay in the services until removed, and could hold publishers up.
            let cleaned = clean_dead_nodes();
            eprintln!("{who} the bridge ended ({status}); removed {cleaned} dead nodes' resources; restarting it");
            b.restarts += 1;
            b.child = start_bridge(&self.opts.binary, &b.file, &b.host, self.opts.ready_timeout, stop)?;
        }
        let mut restarted = Vec::new();
        for i in 0..self.running.len() {
            let r = &mut self.running[i];
            if r.finished {
                continue;
            }
            let Some(status) = r.child.try_wait()? else { continue };
            eprintln!("{who} process '{}' ended: {status}", r.spec.name);
            if status.success() && (r.spec.role != Role::Env || self.env_may_end) {
                r.finished = true;
                continue;
            }
            let cleaned = clean_dead_nodes();
            if r.spec.restart == Restart::Never || status.success() {
                bail!("process '{}' ended ({status}) and its policy is not to restart it", r.spec.name);
            }
            if r.restarts >= MAX_RESTARTS {
                bail!("process '{}' ended ({status}) after {MAX_RESTARTS} restarts; not restarting it again", r.spec.name);
            }
            let restarts = r.restarts + 1;
            let spec = r.spec.clone();
            let child = self.spawn(&spec, restarts)?;
            let r = &mut self.running[i];
            r.child = child;
            r.restarts = restarts;
            eprintln!("{who} removed {cleaned} dead nodes' iceoryx2 resources; restarted '{}' ({restarts} restarts)", spec.name);
            restarted.push(spec);
        }
        Ok(restarted)
    }

    /// Every process started, by name: its pid, restarts, and whether it is alive, ended by
    /// itself successfully, or dead (and not restarted yet).
    pub fn look(&mut self) -> BTreeMap<String, Look> {
        let mut out = BTreeMap::new();
        for r in &mut self.running {
            let state = match r.child.try_wait() {
                _ if r.finished => LookState::Finished,
                Ok(None) => LookState::Alive,
                _ => LookState::Dead,
            };
            out.insert(r.spec.name.clone(), Look { pid: r.child.id(), restarts: r.restarts, state });
        }
        out
    }

    /// The resident memory of every process still running, by name.
    pub fn memory(&self) -> BTreeMap<String, u64> {
        self.running.iter().filter(|r| !r.finished).filter_map(|r| Some((r.spec.name.clone(), rss_kib(r.child.id())?))).collect()
    }

    /// Sends SIGTERM to every process still running (they stop as on a Stop).
    pub fn terminate(&mut self) {
        for r in &mut self.running {
            if matches!(r.child.try_wait(), Ok(None)) {
                signal(&r.child, libc::SIGTERM);
            }
        }
    }

    /// Waits up to `patience` in all for the processes to end by themselves, calling `meanwhile`
    /// between looks (to read their last messages), then kills and reaps those left.
    pub fn wait_all(&mut self, patience: Duration, meanwhile: &mut dyn FnMut()) {
        let deadline = Instant::now() + patience;
        for r in &mut self.running {
            loop {
                meanwhile();
                match r.child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
                    _ => {
                        signal(&r.child, libc::SIGKILL);
                        let _ = r.child.wait();
                        break;
                    }
                }
            }
        }
        self.running.clear();
    }

    /// Ends this host's bridge, after `linger` for the last messages crossing it (`meanwhile`
    /// is called during it).
    pub fn stop_bridge(&mut self, linger: Duration, meanwhile: &mut dyn FnMut()) {
        if let Some(mut b) = self.bridge.take() {
            let until = Instant::now() + linger;
            while Instant::now() < until {
                meanwhile();
                std::thread::sleep(Duration::from_millis(50));
            }
            stop_bridge(&mut b.child);
        }
    }
}

impl Drop for Supervisor<'_> {
    /// Whatever path led here, nothing this supervisor started keeps running.
    fn drop(&mut self) {
        for r in &mut self.running {
            if matches!(r.child.try_wait(), Ok(None)) {
                signal(&r.child, libc::SIGKILL);
            }
            let _ = r.child.wait();
        }
        if let Some(mut b) = self.bridge.take() {
            stop_bridge(&mut b.child);
        }
    }
}
