//! What the watcher knows of its graph, gathered from the graph's streams of state, and the
//! JSON the page and the API show of it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};

use coin_env::{Combination, ObservationSpace};
use coin_modules::step_log::{StepRecord, Tail};
use coin_modules::train::{EpochRecord, RunManifest};
use coin_runtime::roles::Served;
use coin_runtime::schema::Progress;
use coin_runtime::status::{ControllerStatus, EnvStatus, LauncherStatus, Phase, PlugEvent, PlugStatus, unix_ms};
use serde::Serialize;

/// Points of steps/s kept: two minutes at the env worker's five a second.
const RATE_POINTS: usize = 600;
/// Points of a training curve sent: a long run is thinned to about this many.
const CURVE_POINTS: usize = 400;

/// Where the watcher stands with its graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Connection {
    /// No graph of this id is running; the watcher attaches when one starts.
    Waiting,
    /// Reading a running launch.
    Attached,
    /// The launch ended or failed (its last phase says which).
    Over,
    /// The launcher vanished without saying the launch ended: killed, or crashed.
    Gone,
}

/// One point of a curve: the step, loss, accuracy, learning rate.
type Point = [f64; 4];

/// A training run's curves.
struct Run {
    /// Why it is shown: `graph` (the graph's agent), `plug` (a `coin plug train` run against
    /// it), `option` (`coin watch --run`).
    source: &'static str,
    tail: Tail,
    epochs: Vec<EpochRecord>,
    manifest_modified: Option<std::time::SystemTime>,
}

impl Run {
    fn new(dir: &Path, source: &'static str) -> Run {
        Run {
            source,
            tail: Tail::new(&coin_modules::step_log::path(&coin_modules::checkpoint::RunDir(dir.to_path_buf()))),
            epochs: Vec::new(),
            manifest_modified: None,
        }
    }

    /// Reads what the run has written since; whether anything changed.
    fn poll(&mut self, dir: &Path) -> bool {
        let mut changed = self.tail.poll();
        let run = coin_modules::checkpoint::RunDir(dir.to_path_buf());
        let modified = std::fs::metadata(run.manifest()).and_then(|m| m.modified()).ok();
        if modified.is_some() && modified != self.manifest_modified {
            self.manifest_modified = modified;
            if let Ok(m) = RunManifest::read(&run) {
                self.epochs = m.history;
                changed = true;
            }
        }
        changed
    }
}

/// A hot-plug event on the timeline.
#[derive(Debug, Clone, Serialize)]
pub struct TimelineEvent {
    #[serde(flatten)]
    pub event: PlugEvent,
    /// The process that serves (or served) with that sender, where the launcher names it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub process: Option<String>,
}

pub struct Model {
    pub graph: String,
    pub connection: Connection,
    /// Launches of this graph id seen since the watcher started.
    pub launches: u32,
    launcher: Option<LauncherStatus>,
    progress: Option<Progress>,
    /// When the newest progress came (ms since the epoch) and the steps then, over about a second.
    recent: VecDeque<(u64, u64)>,
    rate: VecDeque<[f64; 2]>,
    env: Option<EnvStatus>,
    /// The episodes of the live ones, drawn once from their seeds.
    episodes: BTreeMap<(u32, u32), coin_env::Episode>,
    served: Option<Served>,
    events: Vec<TimelineEvent>,
    seen_events: BTreeSet<(u64, u64)>,
    /// The newest step of each `coin plug train` run, by its folder.
    plugs: BTreeMap<String, PlugStatus>,
    /// Each process's rows and the time of its previous accounting, and its rows/s.
    rows: BTreeMap<String, (u64, u64)>,
    rates: BTreeMap<String, f64>,
    runs: BTreeMap<PathBuf, Run>,
    /// Bumped whenever the runs' curves change, so clients are sent them only then.
    pub runs_version: u64,
}

impl Model {
    pub fn new(graph: &str, runs: &[PathBuf]) -> Model {
        let mut m = Model {
            graph: graph.to_string(),
            connection: Connection::Waiting,
            launches: 0,
            launcher: None,
            progress: None,
            recent: VecDeque::new(),
            rate: VecDeque::new(),
            env: None,
            episodes: BTreeMap::new(),
            served: None,
            events: Vec::new(),
            seen_events: BTreeSet::new(),
            plugs: BTreeMap::new(),
            rows: BTreeMap::new(),
            rates: BTreeMap::new(),
            runs: BTreeMap::new(),
            runs_version: 0,
        };
        for r in runs {
            // As the launcher and `coin plug` name theirs, so a run is shown once.
            let r = std::fs::canonicalize(r).unwrap_or(r.clone());
            m.runs.insert(r.clone(), Run::new(&r, "option"));
        }
        m
    }

    /// A new launch of the graph: what the last one showed goes, but the runs named on the
    /// command line stay.
    fn new_launch(&mut self) {
        let runs = std::mem::take(&mut self.runs).into_iter().filter(|(_, r)| r.source == "option").collect();
        *self =
            Model { launches: self.launches + 1, connection: Connection::Attached, runs, runs_version: self.runs_version + 1, ..Model::new(&self.graph, &[]) };
    }

    /// The launch is over: it said so, or its launcher is gone.
    pub fn detached(&mut self, gone: bool) {
        let said_over = self.launcher.as_ref().is_some_and(|l| matches!(l.phase, Phase::Ended | Phase::Failed));
        self.connection = if gone && !said_over { Connection::Gone } else { Connection::Over };
    }

    /// Whether the launch has said it is over.
    pub fn over(&self) -> bool {
        self.launcher.as_ref().is_some_and(|l| matches!(l.phase, Phase::Ended | Phase::Failed))
    }

    pub fn on_launcher(&mut self, s: LauncherStatus) {
        if self.connection != Connection::Attached || self.launcher.as_ref().is_none_or(|l| l.started_unix_ms != s.started_unix_ms) {
            self.new_launch();
        }
        // A process's accounting comes about once a second, its launcher's status twice: a
        // rate is taken between two accountings that differ, and is 0 once none has for a while.
        for p in &s.processes {
            let Some(stats) = p.stats else { continue };
            match self.rows.get(&p.name).copied() {
                Some((rows, at)) if rows != stats.rows && s.unix_ms > at => {
                    self.rates.insert(p.name.clone(), stats.rows.saturating_sub(rows) as f64 * 1000.0 / (s.unix_ms - at) as f64);
                    self.rows.insert(p.name.clone(), (stats.rows, s.unix_ms));
                }
                Some((_, at)) if s.unix_ms.saturating_sub(at) > 2500 => {
                    self.rates.insert(p.name.clone(), 0.0);
                }
                Some(_) => {}
                None => {
                    self.rows.insert(p.name.clone(), (stats.rows, s.unix_ms));
                }
            }
        }
        if self.launcher.as_ref().is_none_or(|l| l.run != s.run) {
            self.runs.entry(PathBuf::from(&s.run)).or_insert_with(|| Run::new(Path::new(&s.run), "graph"));
        }
        self.launcher = Some(s);
    }

    pub fn on_progress(&mut self, p: Progress) {
        let now = unix_ms();
        self.recent.push_back((now, p.steps));
        while self.recent.len() > 2 && self.recent.front().is_some_and(|&(t, _)| now - t > 1000) {
            self.recent.pop_front();
        }
        if let (Some(&(t0, s0)), Some(&(t1, s1))) = (self.recent.front(), self.recent.back())
            && t1 > t0
        {
            if self.rate.len() == RATE_POINTS {
                self.rate.pop_front();
            }
            self.rate.push_back([t1 as f64, s1.saturating_sub(s0) as f64 * 1000.0 / (t1 - t0) as f64]);
        }
        self.progress = Some(p);
    }

    pub fn on_env(&mut self, e: EnvStatus) {
        let combos = self.combos();
        self.episodes.retain(|k, _| e.live.iter().any(|l| (l.combo, l.episode) == *k));
        for l in &e.live {
            if let Some(&c) = combos.get(l.combo as usize) {
                self.episodes.entry((l.combo, l.episode)).or_insert_with(|| coin_env::Episode::sample(c, coin_env::Split::Eval.seed(l.episode as u64)));
            }
        }
        self.env = Some(e);
    }

    pub fn on_served(&mut self, s: Served) {
        self.served = Some(s);
    }

    pub fn on_controller(&mut self, c: ControllerStatus, controller: u64) {
        for e in c.events {
            if self.seen_events.insert((controller, e.seq)) {
                self.events.push(TimelineEvent { event: e, process: None });
            }
        }
        self.events.sort_by_key(|e| e.event.unix_ms);
    }

    pub fn on_plug(&mut self, p: PlugStatus) {
        self.runs.entry(PathBuf::from(&p.run)).or_insert_with(|| Run::new(Path::new(&p.run), "plug"));
        self.plugs.insert(p.run.clone(), p);
    }

    /// Reads the runs' files again; bumps [`Model::runs_version`] if any changed.
    pub fn poll_runs(&mut self) {
        let mut changed = false;
        for (dir, run) in &mut self.runs {
            changed |= run.poll(dir);
        }
        if changed {
            self.runs_version += 1;
        }
    }

    /// The graph's combinations, once the launcher has named them.
    pub fn combos(&self) -> Vec<Combination> {
        self.launcher.as_ref().map_or(Vec::new(), |l| l.combos.iter().filter_map(|c| c.parse().ok()).collect())
    }

    pub fn image_size(&self) -> Option<usize> {
        self.launcher.as_ref().map(|l| l.image_size)
    }

    /// The running episode shown for `space`, if there is one: its combination, where it is,
    /// and its state now.
    pub fn live(&self, space: ObservationSpace) -> Option<(Combination, coin_runtime::status::LiveEpisode, coin_env::State)> {
        let combos = self.combos();
        self.env.as_ref()?.live.iter().find_map(|l| {
            let c = *combos.get(l.combo as usize).filter(|c| c.obs == space)?;
            let e = self.episodes.get(&(l.combo, l.episode))?;
            Some((c, *l, e.initial.with_key(l.key)))
        })
    }

    /// Everything but the curves (sent apart, when they change) and the steps/s history
    /// (the newest point only).
    pub fn snapshot(&self) -> Snapshot {
        let l = self.launcher.as_ref();
        let phase = match (self.connection, l) {
            (Connection::Waiting, _) => "waiting".to_string(),
            (Connection::Gone, _) => "gone".to_string(),
            (_, Some(l)) => serde_json::to_value(l.phase).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
            (_, None) => "starting".to_string(),
        };
        let p = self.progress;
        let processes: Vec<ProcessView> = l.map_or(Vec::new(), |l| {
            l.processes
                .iter()
                .map(|s| {
                    let env = s.role == "env";
                    let stats = s.stats;
                    ProcessView {
                        name: s.name.clone(),
                        role: s.role.clone(),
                        space: s.space.clone(),
                        host: s.host.clone(),
                        state: serde_json::to_value(s.state).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
                        pid: s.pid,
                        restarts: s.restarts,
                        cpu_percent: s.cpu_percent,
                        rss_kib: s.rss_kib,
                        // The env worker's rate is its steps, its latency a step's round trip.
                        rate: if env { self.rate.back().map(|r| r[1]) } else { self.rates.get(&s.name).copied() },
                        latency_p50_us: if env { p.map(|p| p.latency_us[4]) } else { stats.map(|s| s.work_p50_us) },
                        latency_p99_us: if env { p.map(|p| p.latency_us[5]) } else { stats.map(|s| s.work_p99_us) },
                        received: stats.map(|s| s.received),
                        lost: if env { p.map(|p| p.lost as u64) } else { stats.map(|s| s.lost) },
                        resent: if env { p.map(|p| p.resent) } else { None },
                    }
                })
                .collect()
        });
        let mut streams = Vec::new();
        if let Some(l) = l {
            for from in &l.processes {
                for out in &from.outputs {
                    for to in l.processes.iter().filter(|t| t.inputs.contains(out)) {
                        streams.push(StreamView { from: from.name.clone(), to: to.name.clone(), stream: out.clone() });
                    }
                }
            }
        }
        // A sender id starts with its process's pid: the launcher's table names the process.
        let process_of = |sender: u64| -> String {
            let pid = (sender >> 32) as u32;
            l.and_then(|l| l.processes.iter().find(|p| p.pid == Some(pid))).map_or(format!("pid {pid}"), |p| p.name.clone())
        };
        let events: Vec<TimelineEvent> = self.events.iter().map(|e| TimelineEvent { process: Some(process_of(e.event.sender)), ..e.clone() }).collect();
        let served = ObservationSpace::ALL
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let sender = self.served.map_or(0, |t| t.by_space[k]);
                let last = self.events.iter().rev().find(|e| e.event.space == s.name() && e.event.sender == sender);
                ServedView {
                    space: s.name().to_string(),
                    sender: (sender != 0).then(|| format!("{sender:#x}")),
                    checkpoint: last.map(|e| e.event.checkpoint.clone()),
                    since_unix_ms: last.map(|e| e.event.unix_ms),
                    process: (sender != 0).then(|| process_of(sender)),
                }
            })
            .collect();
        let combos: Vec<ComboView> = l.map_or(Vec::new(), |l| {
            l.combos
                .iter()
                .enumerate()
                .map(|(k, c)| {
                    let [finished, succeeded] = self.env.as_ref().and_then(|e| e.combos.get(k).copied()).unwrap_or([0, 0]);
                    ComboView { combo: c.clone(), seen: l.seen.get(k).copied().unwrap_or(false), finished, succeeded, episodes: l.episodes as u32 }
                })
                .collect()
        });
        let combo_list = self.combos();
        let live = self.env.as_ref().map_or(Vec::new(), |e| {
            e.live
                .iter()
                .filter_map(|le| {
                    let c = *combo_list.get(le.combo as usize)?;
                    let episode = self.episodes.get(&(le.combo, le.episode))?;
                    let action = le.action.and_then(|a| c.action.action(a)).map(|a| a.label());
                    let space = c.obs.name();
                    Some(LiveView {
                        space: space.to_string(),
                        combo: c.to_string(),
                        episode: le.episode,
                        env: le.env,
                        step: le.step,
                        instruction: episode.instruction.text(),
                        action,
                        world: format!("/frame/{space}/world.png?env={}&step={}", le.env, le.step),
                        agent: format!("/frame/{space}/agent.png?env={}&step={}", le.env, le.step),
                    })
                })
                .collect()
        });
        Snapshot {
            graph: self.graph.clone(),
            phase,
            message: l.and_then(|l| l.message.clone()),
            launches: self.launches,
            unix_ms: unix_ms(),
            launch: l.map(|l| LaunchView { run: l.run.clone(), episodes: l.episodes, envs: l.envs, started_unix_ms: l.started_unix_ms }),
            progress: p.map(|p| ProgressView {
                steps: p.steps,
                finished: p.finished,
                succeeded: p.succeeded,
                total: p.total,
                waiting: p.waiting,
                interrupted: p.interrupted,
                resent: p.resent,
                duplicates: p.duplicates,
                rejected: p.rejected,
                lost: p.lost,
                latency_us: LatencyView { p50: p.latency_us[0], p90: p.latency_us[1], p99: p.latency_us[2], max: p.latency_us[3] },
                steps_per_s: self.rate.back().map_or(0.0, |r| r[1]),
            }),
            rate: self.rate.back().copied().into_iter().collect(),
            processes,
            streams,
            served,
            events,
            combos,
            live,
            training: self.plugs.values().cloned().collect(),
        }
    }

    /// The steps/s history.
    pub fn rate_history(&self) -> Vec<[f64; 2]> {
        self.rate.iter().copied().collect()
    }

    /// Every run's curves, thinned to about [`CURVE_POINTS`] points each.
    pub fn curves(&self) -> Vec<RunView> {
        self.runs
            .iter()
            .map(|(dir, r)| {
                let every = r.tail.steps.len().div_ceil(CURVE_POINTS).max(1);
                let point = |s: &StepRecord| -> Point { [s.step as f64, s.loss, s.accuracy, s.learning_rate] };
                let mut steps: Vec<Point> = r.tail.steps.iter().step_by(every).map(point).collect();
                if let Some(last) = r.tail.steps.last()
                    && steps.last().is_none_or(|p| p[0] != last.step as f64)
                {
                    steps.push(point(last));
                }
                RunView {
                    run: dir.display().to_string(),
                    source: r.source,
                    steps_per_epoch: r.tail.steps.iter().filter(|s| s.epoch == 1).map(|s| s.step).max(),
                    live: self.plugs.get(&dir.display().to_string()).is_some_and(|p| !p.done),
                    steps,
                    epochs: r.epochs.iter().map(|e| [e.epoch as f64, e.train_loss, e.validation_loss, e.validation_accuracy]).collect(),
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    pub graph: String,
    /// `waiting`, `starting`, `running`, `stopping`, `ended`, `failed` or `gone`.
    pub phase: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    pub launches: u32,
    pub unix_ms: u64,
    pub launch: Option<LaunchView>,
    pub progress: Option<ProgressView>,
    /// The newest point of steps/s, `[ms since the epoch, steps/s]` (all of them in
    /// `/api/snapshot`).
    pub rate: Vec<[f64; 2]>,
    pub processes: Vec<ProcessView>,
    pub streams: Vec<StreamView>,
    pub served: Vec<ServedView>,
    pub events: Vec<TimelineEvent>,
    pub combos: Vec<ComboView>,
    pub live: Vec<LiveView>,
    /// `coin plug train` runs against the graph, their newest step.
    pub training: Vec<PlugStatus>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LaunchView {
    pub run: String,
    pub episodes: usize,
    pub envs: usize,
    pub started_unix_ms: u64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct ProgressView {
    pub steps: u64,
    pub finished: u32,
    pub succeeded: u32,
    pub total: u32,
    pub waiting: u32,
    pub interrupted: u32,
    pub resent: u32,
    pub duplicates: u32,
    pub rejected: u32,
    pub lost: u32,
    pub latency_us: LatencyView,
    pub steps_per_s: f64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct LatencyView {
    pub p50: u32,
    pub p90: u32,
    pub p99: u32,
    pub max: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProcessView {
    pub name: String,
    pub role: String,
    pub space: Option<String>,
    pub host: Option<String>,
    pub state: String,
    pub pid: Option<u32>,
    pub restarts: u32,
    pub cpu_percent: Option<f64>,
    pub rss_kib: Option<u64>,
    /// Rows a second through its forwards (the env worker: steps a second).
    pub rate: Option<f64>,
    /// A forward's time (the env worker: a step's round trip), over the last second or so.
    pub latency_p50_us: Option<u32>,
    pub latency_p99_us: Option<u32>,
    pub received: Option<u64>,
    pub lost: Option<u64>,
    pub resent: Option<u32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StreamView {
    pub from: String,
    pub to: String,
    pub stream: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServedView {
    pub space: String,
    /// The serving module's sender id, none when the space is not served.
    pub sender: Option<String>,
    pub checkpoint: Option<String>,
    pub since_unix_ms: Option<u64>,
    pub process: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ComboView {
    pub combo: String,
    pub seen: bool,
    pub finished: u32,
    pub succeeded: u32,
    pub episodes: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct LiveView {
    pub space: String,
    pub combo: String,
    pub episode: u32,
    pub env: u32,
    pub step: u32,
    pub instruction: String,
    pub action: Option<String>,
    /// Its frames: the world from above, and what the agent sees.
    pub world: String,
    pub agent: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunView {
    pub run: String,
    pub source: &'static str,
    /// Training now (a `coin plug train` run that has not finished).
    pub live: bool,
    /// Steps of its first epoch, once it is logged: where the epochs fall on the steps' axis.
    pub steps_per_epoch: Option<usize>,
    /// `[step, loss, accuracy, learning rate]`, thinned.
    pub steps: Vec<[f64; 4]>,
    /// `[epoch, train loss, validation loss, validation accuracy]`.
    pub epochs: Vec<[f64; 4]>,
}
