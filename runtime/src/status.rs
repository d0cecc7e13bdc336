//! What a graph tells whoever watches it (`coin watch`): JSON on the streams of state
//! `status/<who>`, one per sender kind ([`WHO`]). Each message is its sender's whole state, so
//! a reader that lost some (a stream of state drops a slow reader's oldest) lost nothing it
//! needs. No process of the graph reads these streams, and a reader holds nobody up.

use serde::{Deserialize, Serialize};

use crate::schema::{Header, Kind, View};
use std::time::Duration;

use crate::transport::{Outbox, Ports, Stream};

/// The `status/<who>` streams: the launcher's process table, the env worker's episodes, the
/// controller's hot-plug events, and the training of `coin plug train`.
pub const WHO: [&str; 4] = ["launcher", "env", "controller", "plug"];

/// Milliseconds since the Unix epoch: the clock the senders' times agree on.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The sending end of a `status/<who>` stream.
pub struct StatusOut {
    stream: Stream,
    out: Outbox,
    graph: u64,
    sender: u64,
}

impl StatusOut {
    pub fn open(ports: &Ports, who: &str) -> anyhow::Result<StatusOut> {
        let stream = ports.open("status", who, Duration::from_secs(30))?;
        let out = ports.outbox(&stream, 16 << 10)?;
        Ok(StatusOut { stream, out, graph: ports.graph, sender: ports.sender })
    }

    /// Sends `value` as JSON.
    pub fn send<T: Serialize>(&self, value: &T) -> anyhow::Result<()> {
        let text = serde_json::to_vec(value)?;
        let h = Header::text(Kind::Status, self.graph, self.sender, 0, text.len());
        self.out.send(h, |w| w.data_u8_mut().copy_from_slice(&text))?;
        Ok(())
    }

    /// Whether anyone reads the stream now.
    pub fn watched(&self) -> bool {
        self.stream.subscribers() > 0
    }
}

/// The value a status message carries, if it is one of `T`.
pub fn decode<T: for<'de> Deserialize<'de>>(v: &View) -> Option<T> {
    serde_json::from_slice(v.data_u8()).ok()
}

/// Where a launch is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Processes are starting; not every one has said it is ready.
    Starting,
    Running,
    /// Every episode is played, or a stop was asked for: the processes are being stopped.
    Stopping,
    Ended,
    /// The launch ended with an error (its message says which).
    Failed,
}

/// `status/launcher`: the graph and every process in it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LauncherStatus {
    pub graph: String,
    pub run: String,
    /// The graph's combinations, in the order the env worker numbers them, and whether the
    /// agent was trained on each.
    pub combos: Vec<String>,
    pub seen: Vec<bool>,
    pub episodes: usize,
    pub envs: usize,
    /// The side of the world's images the agent sees.
    pub image_size: usize,
    pub phase: Phase,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    pub started_unix_ms: u64,
    pub unix_ms: u64,
    pub processes: Vec<ProcessStatus>,
}

/// A process as its launcher sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessStatus {
    /// Its name in the graph file, and the name it announces itself with (`perception:grid`).
    pub name: String,
    pub announces: String,
    /// `env`, `perception`, `controller` or `action_head`.
    pub role: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub space: Option<String>,
    /// The host it runs on, in a graph across hosts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
    pub state: ProcessState,
    /// Its process id, for one on this host.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pid: Option<u32>,
    pub restarts: u32,
    /// Its newest accounting, once it has sent one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<ProcessStats>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rss_kib: Option<u64>,
    /// CPU time over wall time since the launcher's previous look, in % of one core.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu_percent: Option<f64>,
    /// The streams it reads and writes, `stream/space`.
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProcessState {
    /// Started, not ready yet (a restarted one included).
    Starting,
    Ready,
    /// Ended by itself, successfully (a perception module replaced by a plugged one).
    Finished,
    /// Ended, and not (yet) restarted.
    Dead,
}

/// [`crate::schema::Stats`] as JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessStats {
    pub received: u64,
    pub lost: u64,
    pub rows: u64,
    pub work_p50_us: u32,
    pub work_p99_us: u32,
}

impl From<crate::schema::Stats> for ProcessStats {
    fn from(s: crate::schema::Stats) -> ProcessStats {
        ProcessStats { received: s.received, lost: s.lost, rows: s.rows, work_p50_us: s.work_p50_us, work_p99_us: s.work_p99_us }
    }
}

/// `status/env`: every combination's episodes so far, and one running episode per
/// observation space, from which a watcher draws the world (the episode's first state is its
/// seed's, and `key` places everything that moved since, see `coin_env::State::with_key`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvStatus {
    pub unix_ms: u64,
    /// Per combination of the graph: episodes finished, of them succeeded.
    pub combos: Vec<[u32; 2]>,
    pub live: Vec<LiveEpisode>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LiveEpisode {
    pub env: u32,
    /// Index of its combination in the graph, and of its episode (evaluation seed).
    pub combo: u32,
    pub episode: u32,
    pub step: u32,
    pub key: u32,
    /// The action taken last, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<u8>,
}

/// `status/controller`: the controller's hot-plug events, newest last (at most [`EVENTS_KEPT`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControllerStatus {
    pub unix_ms: u64,
    pub events: Vec<PlugEvent>,
}

/// Events the controller keeps in its status.
pub const EVENTS_KEPT: usize = 64;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlugEvent {
    /// Numbers the controller's events from 1.
    pub seq: u64,
    pub unix_ms: u64,
    pub space: String,
    pub what: PlugWhat,
    pub sender: u64,
    /// The module's checkpoint digest (its first 12 hex digits).
    pub checkpoint: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlugWhat {
    /// A module now serves a space nobody served.
    Plugged,
    /// A module took the place of another.
    Replaced,
    /// A module was unplugged on request.
    Removed,
    /// A module's node died or went out of reach.
    Lost,
    /// A lost module was seen alive again and serves its space again.
    Back,
}

/// `status/plug`: a `coin plug train` run against the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlugStatus {
    pub unix_ms: u64,
    /// The run folder it trains into (its `steps.jsonl` has every step).
    pub run: String,
    pub space: String,
    pub epoch: usize,
    pub step: usize,
    pub steps_per_epoch: usize,
    pub loss: f64,
    pub accuracy: f64,
    pub learning_rate: f64,
    /// Whether training has ended.
    pub done: bool,
}
