//! The launcher: creates a graph's services with limits sized for it, starts every process,
//! waits until each reports ready, lets the environments go, shows progress, restarts a process
//! that dies if its policy says so, and at the end (or on Ctrl-C) stops everything cleanly:
//! every child reaped, no iceoryx2 resource of the graph left.

use std::collections::{BTreeMap, BTreeSet};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use coin_env::Combination;
use coin_modules::checkpoint::RunDir;
use coin_modules::eval::{ComboResult, EvalReport};
use coin_modules::train::RunManifest;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

use crate::graph::{Graph, ProcessSpec, Role};
use crate::roles::env_worker::{DONE_WIDTH, EpisodeResult};
use crate::schema::{DType, Header, Kind, Stats};
use crate::status::{LauncherStatus, Phase, ProcessState, ProcessStatus, StatusOut};
use crate::supervisor::{LookState, Supervisor};
use crate::transport::{Inbox, Ipc, Limits, MessageCounts, Outbox, Ports, Stream, view};

pub struct LaunchOptions {
    /// The `coin` binary the processes run.
    pub binary: PathBuf,
    pub device: String,
    /// Longest wait for every process to be ready.
    pub ready_timeout: Duration,
    /// How long an episode waits for a module of its observation space (see `coin plug`).
    pub unserved_timeout: Duration,
    /// Stop the graph after this long even if episodes are left (a soak run).
    pub time_limit: Option<Duration>,
    /// How often every process's resident memory is read.
    pub memory_every: Duration,
}

impl LaunchOptions {
    pub fn new(binary: PathBuf, device: &str) -> LaunchOptions {
        LaunchOptions {
            binary,
            device: device.to_string(),
            ready_timeout: Duration::from_secs(120),
            unserved_timeout: Duration::from_secs(120),
            time_limit: None,
            memory_every: Duration::from_secs(2),
        }
    }
}

/// A process restarted more often than this ends the launch: it is failing, not crashing.
pub const MAX_RESTARTS: u32 = 5;

/// What the env worker's progress messages say.
pub use crate::schema::Progress as Counters;

/// What a launch did.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    /// Every episode played (empty when the time limit stopped the graph first).
    pub report: EvalReport,
    pub episodes: Vec<EpisodeResult>,
    /// Whether every episode was played (not stopped by the time limit).
    pub complete: bool,
    pub seconds: f64,
    /// Steps over every incarnation of the env worker.
    pub steps: u64,
    /// The env worker's last counters.
    pub counters: Counters,
    pub restarts: BTreeMap<String, u32>,
    /// Messages each process received and lost, over all its incarnations (the launcher's own
    /// under "launcher").
    pub messages: BTreeMap<String, MessageCounts>,
    /// Resident memory of every process over time.
    pub memory: Vec<MemorySample>,
}

/// Resident memory (KiB) of each process, `seconds` after the start.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct MemorySample {
    pub seconds: f64,
    pub rss_kib: BTreeMap<String, u64>,
}

/// How much a process's resident memory grew once the graph had warmed up: from its first
/// sample after the first quarter of the run to its largest in the last quarter.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MemoryGrowth {
    pub warm_kib: u64,
    pub end_kib: u64,
    pub growth_kib: i64,
}

/// [`MemoryGrowth`] of every process sampled throughout `samples`.
pub fn memory_growth(samples: &[MemorySample]) -> BTreeMap<String, MemoryGrowth> {
    let Some(last) = samples.last() else { return BTreeMap::new() };
    let (warm_from, end_from) = (last.seconds * 0.25, last.seconds * 0.75);
    let mut out = BTreeMap::new();
    for name in last.rss_kib.keys() {
        let of = |s: &MemorySample| s.rss_kib.get(name).copied();
        let warm = samples.iter().filter(|s| s.seconds >= warm_from).find_map(of);
        let end = samples.iter().filter(|s| s.seconds >= end_from).filter_map(of).max();
        if let (Some(warm_kib), Some(end_kib)) = (warm, end) {
            out.insert(name.clone(), MemoryGrowth { warm_kib, end_kib, growth_kib: end_kib as i64 - warm_kib as i64 });
        }
    }
    out
}

/// Resident memory of process `pid` in KiB (from /proc), if it is alive.
pub fn rss_kib(pid: u32) -> Option<u64> {
    let statm = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as u64;
    Some(pages * page / 1024)
}

/// Removes what crashed processes of any graph left in shared memory.
pub fn clean_dead_nodes() -> usize {
    crate::transport::quiet_iceoryx2();
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::<Ipc>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The iceoryx2 nodes of `graph`'s processes, alive or dead (none once it has stopped).
pub fn nodes_of(graph: &str) -> Vec<String> {
    crate::transport::quiet_iceoryx2();
    let prefix = format!("{graph}/");
    let mut names = Vec::new();
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        let name = match &state {
            NodeState::<Ipc>::Alive(v) => v.details().as_ref().map(|d| d.name().as_str().to_string()),
            NodeState::<Ipc>::Dead(v) => v.details().as_ref().map(|d| d.name().as_str().to_string()),
            _ => None,
        };
        if let Some(n) = name.filter(|n| n.starts_with(&prefix)) {
            names.push(n);
        }
        CallbackProgression::Continue
    });
    names.sort();
    names
}

fn scratch_prefix(graph: &str) -> String {
    format!("coin-launch-{graph}-")
}

/// The scratch folders of `graph`'s launchers in the temporary folder, with the launcher's pid.
pub fn scratch_dirs(graph: &str) -> Vec<(PathBuf, u32)> {
    let prefix = scratch_prefix(graph);
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else { return vec![] };
    entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let pid = name.strip_prefix(&prefix)?.split('-').next()?.parse().ok()?;
            Some((e.path(), pid))
        })
        .collect()
}

/// The names of the iceoryx2 services of `graph` that exist now (none once it has stopped).
pub fn services_of(graph: &str) -> Vec<String> {
    crate::transport::quiet_iceoryx2();
    let prefix = format!("coin/{graph}/");
    let mut names = Vec::new();
    let _ = <Ipc as iceoryx2::service::Service>::list(Config::global_config(), |s| {
        let name = s.static_details.name().as_str().to_string();
        if name.starts_with(&prefix) {
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names.sort();
    names.dedup();
    names
}

/// What a process is started with besides its spec: where the env worker journals episodes,
/// and how often the process has been restarted.
pub struct Incarnation<'a> {
    pub journal: &'a std::path::Path,
    pub restarts: u32,
}

pub fn command(graph: &Graph, p: &ProcessSpec, opts: &LaunchOptions, image_size: usize, inc: Incarnation) -> Command {
    let mut c = Command::new(&opts.binary);
    let run = p.run.clone().unwrap_or_else(|| graph.run.clone());
    c.arg("serve");
    match p.role {
        Role::Env => {
            c.args(["env", "--combos", &coin_env::spaces::format_spec(&graph.combos)]);
            c.args(["--episodes", &graph.episodes.to_string(), "--envs", &graph.envs.to_string()]);
            c.args(["--image-size", &image_size.to_string()]);
            c.args(["--unserved-timeout", &opts.unserved_timeout.as_secs_f64().to_string()]);
            c.arg("--journal").arg(inc.journal);
            c.args(["--first-env-id", &(inc.restarts << 24).to_string()]);
        }
        Role::Perception => {
            c.args(["perception", "--space", p.space.as_deref().unwrap_or_default()]).arg("--run").arg(&run);
        }
        Role::Controller => {
            let acts: Vec<&str> = graph.action_spaces().iter().map(|s| s.name()).collect();
            c.args(["controller", "--action-spaces", &acts.join(",")]).arg("--run").arg(&run);
        }
        Role::ActionHead => {
            c.args(["action-head", "--space", p.space.as_deref().unwrap_or_default()]).arg("--run").arg(&run);
        }
    }
    c.args(["--graph", &graph.name]);
    if p.role != Role::Env {
        c.args(["--device", &opts.device]);
    }
    // The graph's parallelism is its processes: one compute thread each is measured to be 1.7 to
    // 1.9 × faster on 2 cores than every process spreading over all of them.
    // `COIN_PROCESS_THREADS` overrides it.
    c.env("RAYON_NUM_THREADS", std::env::var("COIN_PROCESS_THREADS").unwrap_or_else(|_| "1".into()));
    // Its own process group: a terminal's Ctrl-C reaches only the launcher, which stops the
    // graph in order; and the child ends if the launcher dies (SIGKILL: a handler someone
    // installs for SIGTERM could keep it waiting for a Stop that never comes).
    c.process_group(0);
    // SAFETY: prctl is async-signal-safe; this runs in the child between fork and exec.
    unsafe {
        c.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
    c
}

/// Starts this host's `coin bridge` for a graph that spans hosts, as a child that dies with
/// this process, and waits up to `patience` for it to say the other hosts' bridges are there.
pub fn start_bridge(binary: &std::path::Path, graph_file: &std::path::Path, host: &str, patience: Duration, stop: &AtomicBool) -> anyhow::Result<Child> {
    let mut c = Command::new(binary);
    c.arg("bridge").arg("--graph-file").arg(graph_file).args(["--host", host]);
    c.stdout(std::process::Stdio::piped());
    c.process_group(0);
    // SIGTERM, not SIGKILL, when this process dies: the bridge then stops the other hosts and
    // removes what the graph left on this one.
    // SAFETY: prctl is async-signal-safe; this runs in the child between fork and exec.
    unsafe {
        c.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = c.spawn().context("starting coin bridge")?;
    let stdout = child.stdout.take().context("the bridge's output")?;
    let (tx, rx) = crossbeam_channel::bounded(1);
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            if line == READY_LINE {
                let _ = tx.send(());
            }
        }
    });
    let deadline = Instant::now() + patience;
    loop {
        if rx.recv_timeout(Duration::from_millis(100)).is_ok() {
            return Ok(child);
        }
        if let Some(status) = child.try_wait()? {
            bail!("the bridge of host '{host}' ended before it was ready ({status})");
        }
        if stop.load(Ordering::Relaxed) || Instant::now() > deadline {
            signal(&child, libc::SIGKILL);
            let _ = child.wait();
            if stop.load(Ordering::Relaxed) {
                bail!("interrupted while the bridge of host '{host}' waited for the other hosts");
            }
            bail!("the bridge of host '{host}' did not reach the other hosts' bridges within {patience:?}; are they up (`coin host --join` on each)?");
        }
    }
}

/// What `coin bridge` prints on its standard output once the other hosts' bridges subscribe
/// to what they read from this host; its starter waits for it before starting processes.
pub const READY_LINE: &str = "bridge ready";

/// Ends a bridge child: SIGTERM, then SIGKILL after a few seconds.
pub fn stop_bridge(child: &mut Child) {
    signal(child, libc::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(child, libc::SIGKILL);
    let _ = child.wait();
}

/// The services of a graph, created by the launcher and held open until the launch ends.
pub struct Services {
    _streams: Vec<Stream>,
    _services: Vec<crate::transport::Service>,
}

/// A stream of a graph: its name and space, and whether it is a stream of state (only the
/// newest message matters).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamName {
    pub stream: String,
    pub space: String,
    pub state: bool,
}

/// Every stream of `graph`: control, the state streams (`status/<who>` among them), and the
/// data and error streams of every observation space (so a module can be plugged in for any of
/// them later) and of the graph's action spaces.
pub fn streams_of(graph: &Graph) -> Vec<StreamName> {
    let name = |stream: &str, space: &str, state: bool| StreamName { stream: stream.into(), space: space.into(), state };
    let mut s = vec![name("control", "down", false), name("control", "up", false), name("served", "all", true), name("progress", "all", true)];
    s.extend(crate::status::WHO.iter().map(|who| name("status", who, true)));
    let data = |s: &mut Vec<StreamName>, streams: [&str; 2], space: &str| {
        for stream in streams {
            s.push(name(stream, space, false));
            s.push(name("error", &format!("{stream}-{space}"), false));
        }
    };
    for o in coin_env::ObservationSpace::ALL {
        data(&mut s, ["obs", "emb"], o.name());
    }
    for a in graph.action_spaces() {
        data(&mut s, ["actemb", "action"], a.name());
    }
    s
}

/// Every request–response service of `graph` (service, space): registration and gradients.
pub fn rpc_services_of(graph: &Graph) -> Vec<(String, String)> {
    let mut rpc = vec![("register".to_string(), "controller".to_string()), ("grad".to_string(), "controller".to_string())];
    rpc.extend(graph.action_spaces().iter().map(|a| ("grad".to_string(), format!("head/{}", a.name()))));
    rpc
}

/// Creates `graph`'s services ([`streams_of`], [`rpc_services_of`]) with its limits. Room is
/// left for processes plugged in, tools and a bridge.
pub fn create_services(ports: &Ports, graph: &Graph) -> anyhow::Result<Services> {
    let limits = Limits::for_graph(graph.processes.len() + 1 + 12);
    let mut streams = Vec::new();
    for n in streams_of(graph) {
        streams.push(if n.state { ports.create_state(&n.stream, &n.space, limits)? } else { ports.create(&n.stream, &n.space, limits)? });
    }
    // This host's view of the others' nodes, which its bridge (if any) publishes: not bridged.
    streams.push(ports.create_state("nodes", "remote", limits)?);
    let services = rpc_services_of(graph).iter().map(|(s, space)| ports.create_service(s, space, limits)).collect::<anyhow::Result<_>>()?;
    Ok(Services { _streams: streams, _services: services })
}

pub(crate) fn signal(child: &Child, sig: i32) {
    // SAFETY: kill only sends a signal to our own child's pid.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

fn control(out: &Outbox, ports: &Ports, kind: Kind) -> anyhow::Result<()> {
    let mut h = Header::new(kind, ports.graph, ports.sender, 0);
    h.dtype = DType::U8 as u32;
    out.send(h, |_| {})?;
    Ok(())
}

/// What the processes have said on `control/up`.
#[derive(Default)]
struct Heard {
    /// The names of the processes that said they are ready, by sender (every incarnation).
    names: BTreeMap<u64, String>,
    /// The newest accounting of each sender.
    stats: BTreeMap<u64, Stats>,
    /// The sender of each name's newest incarnation.
    current: BTreeMap<String, u64>,
    counters: Counters,
    done: Option<Vec<EpisodeResult>>,
    /// Senders that said ready since the last look (a restarted process among them).
    new_ready: Vec<String>,
}

impl Heard {
    /// Reads what has come; `shape` is the graph's (combinations, episodes per combination).
    fn read(&mut self, up: &Inbox, graph: u64, shape: (usize, usize), progress: &mut dyn FnMut(&Counters)) -> anyhow::Result<()> {
        while let Some(s) = up.receive()? {
            let sender = s.user_header().sender;
            match Kind::from_u32(s.user_header().kind) {
                Some(Kind::Ready) => {
                    if let Ok(v) = view(&s, graph, Kind::Ready, None) {
                        let name = String::from_utf8_lossy(v.data_u8()).into_owned();
                        self.names.insert(sender, name.clone());
                        self.current.insert(name.clone(), sender);
                        self.new_ready.push(name);
                    }
                }
                Some(Kind::Progress) => {
                    if let Some(c) = view(&s, graph, Kind::Progress, None).ok().and_then(|v| Counters::decode(v.data_u32())) {
                        self.counters = c;
                        progress(&c);
                    }
                }
                Some(Kind::Stats) => {
                    if let Ok(v) = view(&s, graph, Kind::Stats, None)
                        && v.expect_data(DType::U32, &[Stats::WIDTH as u32]).is_ok()
                        && let Some(stats) = Stats::decode(v.data_u32())
                    {
                        self.stats.insert(sender, stats);
                    }
                }
                // Only the env worker's, and only with every episode of the graph once.
                Some(Kind::Done) if self.names.get(&sender).is_some_and(|n| n == "env") => match view(&s, graph, Kind::Done, None) {
                    Ok(v) if v.expect_data(DType::U32, &[DONE_WIDTH as u32]).is_ok() => {
                        let episodes: Vec<EpisodeResult> = v.data_u32().chunks_exact(DONE_WIDTH).map(EpisodeResult::decode).collect();
                        let distinct: BTreeSet<(u32, u32)> = episodes.iter().map(|e| (e.combo, e.episode)).collect();
                        let fits = episodes.iter().all(|e| (e.combo as usize) < shape.0 && (e.episode as usize) < shape.1);
                        if fits && distinct.len() == episodes.len() && episodes.len() == shape.0 * shape.1 {
                            self.done = Some(episodes);
                        } else {
                            eprintln!("[launcher] ignored a Done message that does not hold each of the graph's episodes once");
                        }
                    }
                    _ => eprintln!("[launcher] ignored a malformed Done message"),
                },
                _ => {}
            }
        }
        Ok(())
    }

    /// Each process's accounting summed over its incarnations.
    fn messages(&self) -> BTreeMap<String, MessageCounts> {
        let mut by_name: BTreeMap<String, MessageCounts> = BTreeMap::new();
        for (sender, c) in &self.stats {
            let Some(name) = self.names.get(sender) else { continue };
            let t = by_name.entry(name.clone()).or_default();
            t.received += c.received;
            t.lost += c.lost;
        }
        by_name
    }
}

/// Runs `graph` to the end (or to `opts.time_limit`); `progress` is called with the counters
/// as they come. A process that dies is restarted by its policy: the dead node's iceoryx2
/// resources are removed first, and a restarted env worker plays only the episodes its
/// journal does not hold as finished.
pub fn launch(graph: &Graph, opts: &LaunchOptions, progress: &mut dyn FnMut(&Counters), stop: &AtomicBool) -> anyhow::Result<LaunchReport> {
    let run = RunDir(graph.run.clone());
    let manifest = RunManifest::read(&run).with_context(|| format!("the graph's run {}", graph.run.display()))?;
    // What crashed graphs left (this one's id included) goes first.
    let stale = clean_dead_nodes();
    if stale > 0 {
        eprintln!("[launcher] removed the resources of {stale} dead iceoryx2 nodes");
    }
    let ports = Ports::new(&graph.name, "launcher")?;
    // Another launcher may be removing the same leftovers at this moment: give it a little time.
    let patience = Instant::now() + Duration::from_secs(3);
    let _services = loop {
        match create_services(&ports, graph) {
            Ok(s) => break s,
            Err(_) if Instant::now() < patience => {
                clean_dead_nodes();
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => anyhow::bail!("{e:#}; is a graph named '{}' already running? Stop it, or choose another --graph", graph.name),
        }
    };
    let mut board = Board::new(&ports, graph, &manifest)?;
    let result = run_launch(graph, opts, &manifest, &ports, &mut board, progress, stop);
    let (phase, message) = match &result {
        Ok(_) => (Phase::Ended, None),
        Err(e) => (Phase::Failed, Some(format!("{e:#}"))),
    };
    board.finish(phase, message);
    result
}

/// [`launch`] once the graph's services exist.
fn run_launch(
    graph: &Graph,
    opts: &LaunchOptions,
    manifest: &RunManifest,
    ports: &Ports,
    board: &mut Board,
    progress: &mut dyn FnMut(&Counters),
    stop: &AtomicBool,
) -> anyhow::Result<LaunchReport> {
    let seen: BTreeSet<Combination> = manifest.seen();
    // The env worker's episode journal lives as long as the launch (the folder names this
    // launcher, so one left by a launcher that was killed can be told and removed).
    for (dir, pid) in scratch_dirs(&graph.name) {
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
    let scratch = tempfile::Builder::new()
        .prefix(&format!("{}{}-", scratch_prefix(&graph.name), std::process::id()))
        .tempdir()
        .context("a folder for the episode journal")?;
    let journal = scratch.path().join("episodes.journal");
    let image = manifest.config.model.image_size;
    let mut s = Session {
        down: ports.outbox(&ports.open("control", "down", Duration::from_secs(1))?, 4096)?,
        up: ports.inbox(&ports.open("control", "up", Duration::from_secs(1))?)?,
        ports,
        heard: Heard::default(),
        shape: (graph.combos.len(), graph.episodes),
        supervisor: Supervisor::new(graph, opts, image, &journal, "[launcher]", false),
        shut_down: false,
    };
    // A graph across hosts: this host's bridge first, which waits for the others'.
    let here = graph.first_host().map(|h| h.name.clone());
    if let Some(h) = &here {
        let file = scratch.path().join("graph.toml");
        std::fs::write(&file, graph.to_toml()).with_context(|| format!("writing {}", file.display()))?;
        s.supervisor.start_bridge(&file, h, stop)?;
    }
    s.supervisor.start(graph.processes_on(here.as_deref()))?;

    // Every process says it is ready.
    let expected: BTreeSet<String> = graph.processes.iter().map(role_name).collect();
    let started = Instant::now();
    loop {
        s.heard.read(&s.up, ports.graph, s.shape, progress)?;
        board.tick(graph, &mut s.supervisor, &s.heard, Phase::Starting);
        let ready: BTreeSet<String> = s.heard.new_ready.iter().cloned().collect();
        if expected.is_subset(&ready) {
            break;
        }
        s.supervisor.none_ended()?;
        if stop.load(Ordering::Relaxed) {
            bail!("interrupted before the graph was ready");
        }
        if started.elapsed() > opts.ready_timeout {
            let missing: Vec<&String> = expected.difference(&ready).collect();
            bail!("not ready after {:?}: {missing:?}", opts.ready_timeout);
        }
        let _ = s.up.listener.timed_wait(|_| {}, Duration::from_millis(50));
    }
    s.heard.new_ready.clear();
    control(&s.down, ports, Kind::Start)?;

    let t0 = Instant::now();
    let mut restarts: BTreeMap<String, u32> = BTreeMap::new();
    // Steps of the env worker's earlier incarnations.
    let mut steps_before = 0;
    let mut last_memory: Option<Instant> = None;
    let mut memory: Vec<MemorySample> = Vec::new();
    while s.heard.done.is_none() {
        if stop.load(Ordering::Relaxed) {
            bail!("interrupted after {} of {} episodes", s.heard.counters.finished, s.heard.counters.total);
        }
        if opts.time_limit.is_some_and(|t| t0.elapsed() >= t) {
            break;
        }
        s.heard.read(&s.up, ports.graph, s.shape, progress)?;
        board.tick(graph, &mut s.supervisor, &s.heard, Phase::Running);
        // A restarted env worker waits for the go, as the first did.
        if s.heard.new_ready.drain(..).any(|n| n == "env") {
            control(&s.down, ports, Kind::Start)?;
        }
        if last_memory.is_none_or(|t| t.elapsed() >= opts.memory_every) {
            last_memory = Some(Instant::now());
            let mut rss = s.supervisor.memory();
            rss.extend(rss_kib(std::process::id()).map(|k| ("launcher".to_string(), k)));
            memory.push(MemorySample { seconds: t0.elapsed().as_secs_f64(), rss_kib: rss });
        }
        for p in s.supervisor.restart_the_dead(stop)? {
            if p.role == Role::Env {
                steps_before += s.heard.counters.steps;
            }
            // Not ready until its new incarnation says so.
            s.heard.current.remove(&role_name(&p));
            *restarts.entry(p.name).or_default() += 1;
        }
        let _ = s.up.listener.timed_wait(|_| {}, Duration::from_millis(100));
    }
    let seconds = t0.elapsed().as_secs_f64();
    let complete = s.heard.done.is_some();
    let episodes = s.heard.done.take().unwrap_or_default();
    let mut per: Vec<(usize, usize, usize)> = vec![(0, 0, 0); graph.combos.len()];
    for e in &episodes {
        let p = &mut per[e.combo as usize];
        p.0 += 1;
        if e.success {
            p.1 += 1;
            p.2 += e.steps as usize;
        }
    }
    let combos = graph
        .combos
        .iter()
        .zip(&per)
        .map(|(c, &(n, wins, steps))| ComboResult {
            combo: c.to_string(),
            seen: seen.contains(c),
            episodes: n,
            completion: wins as f64 / n.max(1) as f64,
            mean_steps: (wins > 0).then(|| steps as f64 / wins as f64),
            looped: None,
        })
        .collect();
    board.tick_now(graph, &mut s.supervisor, &s.heard, Phase::Stopping);
    let steps = steps_before + s.heard.counters.steps;
    let counters = s.heard.counters;
    let messages = s.finish();
    Ok(LaunchReport { report: EvalReport::new(combos), episodes, complete, seconds, steps, counters, restarts, messages, memory })
}

/// A launch in progress: its control streams, what the processes said, and the supervisor of
/// this host's processes. However the launch ends, dropping it stops the graph in order.
struct Session<'a> {
    down: Outbox,
    up: Inbox,
    ports: &'a Ports,
    heard: Heard,
    /// Combinations and episodes per combination, for reading the env worker's results.
    shape: (usize, usize),
    supervisor: Supervisor<'a>,
    shut_down: bool,
}

impl Session<'_> {
    /// Stop to every process; waits for each (reading its last accounting as it comes) and
    /// kills it past 10 s; then, across hosts, the bridge, once the other hosts' last
    /// accounting has crossed it.
    fn shut_down(&mut self) {
        if std::mem::replace(&mut self.shut_down, true) {
            return;
        }
        let _ = control(&self.down, self.ports, Kind::Stop);
        let (heard, up, graph, shape) = (&mut self.heard, &self.up, self.ports.graph, self.shape);
        let mut drain = || {
            let _ = heard.read(up, graph, shape, &mut |_| {});
        };
        self.supervisor.wait_all(Duration::from_secs(10), &mut drain);
        self.supervisor.stop_bridge(Duration::from_secs(2), &mut drain);
        drain();
    }

    /// Shuts down and gives every process's accounting (the launcher's own included).
    fn finish(mut self) -> BTreeMap<String, MessageCounts> {
        self.shut_down();
        let mut messages = self.heard.messages();
        messages.insert("launcher".into(), crate::transport::message_counts());
        messages
    }
}

impl Drop for Session<'_> {
    fn drop(&mut self) {
        self.shut_down();
        clean_dead_nodes();
    }
}

/// The name a process announces itself with.
pub fn role_name(p: &ProcessSpec) -> String {
    match p.role {
        Role::Env => "env".into(),
        Role::Perception => format!("perception:{}", p.space.as_deref().unwrap_or("")),
        Role::Controller => "controller".into(),
        Role::ActionHead => format!("action_head:{}", p.space.as_deref().unwrap_or("")),
    }
}

/// The launcher's `status/launcher` ([`LauncherStatus`]), sent twice a second and when the
/// phase changes.
struct Board {
    out: StatusOut,
    status: LauncherStatus,
    /// Each pid's CPU time (clock ticks) at the previous look.
    cpu: BTreeMap<u32, (u64, Instant)>,
    last: Option<(Instant, Phase)>,
    /// Whether anyone ever watched, so the last status is worth waiting a moment for.
    watched: bool,
}

impl Board {
    const EVERY: Duration = Duration::from_millis(500);

    fn new(ports: &Ports, graph: &Graph, manifest: &RunManifest) -> anyhow::Result<Board> {
        let seen = manifest.seen();
        let status = LauncherStatus {
            graph: graph.name.clone(),
            run: std::fs::canonicalize(&graph.run).unwrap_or(graph.run.clone()).display().to_string(),
            combos: graph.combos.iter().map(|c| c.to_string()).collect(),
            seen: graph.combos.iter().map(|c| seen.contains(c)).collect(),
            episodes: graph.episodes,
            envs: graph.envs,
            image_size: manifest.config.model.image_size,
            phase: Phase::Starting,
            message: None,
            started_unix_ms: crate::status::unix_ms(),
            unix_ms: crate::status::unix_ms(),
            processes: Vec::new(),
        };
        let out = StatusOut::open(ports, "launcher")?;
        Ok(Board { out, status, cpu: BTreeMap::new(), last: None, watched: false })
    }

    /// Sends the status if it is due or the phase changed.
    fn tick(&mut self, graph: &Graph, sup: &mut Supervisor, heard: &Heard, phase: Phase) {
        if self.last.is_none_or(|(t, p)| p != phase || t.elapsed() >= Board::EVERY) {
            self.tick_now(graph, sup, heard, phase);
        }
    }

    fn tick_now(&mut self, graph: &Graph, sup: &mut Supervisor, heard: &Heard, phase: Phase) {
        let looks = sup.look();
        let now = Instant::now();
        let mut processes = Vec::new();
        for p in &graph.processes {
            let announces = role_name(p);
            let sender = heard.current.get(&announces);
            let look = looks.get(&p.name);
            let state = match look.map(|l| l.state) {
                Some(LookState::Finished) => ProcessState::Finished,
                Some(LookState::Dead) => ProcessState::Dead,
                _ if sender.is_some() => ProcessState::Ready,
                _ => ProcessState::Starting,
            };
            let pid = look.map(|l| l.pid).filter(|_| state != ProcessState::Dead);
            let cpu_percent = pid.and_then(|pid| {
                let ticks = cpu_ticks(pid)?;
                let before = self.cpu.insert(pid, (ticks, now));
                let (t0, at) = before?;
                // SAFETY: sysconf has no preconditions.
                let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
                let dt = now.duration_since(at).as_secs_f64();
                (dt > 0.0).then(|| 100.0 * ticks.saturating_sub(t0) as f64 / hz / dt)
            });
            processes.push(ProcessStatus {
                name: p.name.clone(),
                announces,
                role: p.role.name().to_string(),
                space: p.space.clone(),
                host: p.host.clone(),
                state,
                pid,
                restarts: look.map_or(0, |l| l.restarts),
                stats: sender.and_then(|s| heard.stats.get(s)).map(|&s| s.into()),
                rss_kib: pid.and_then(rss_kib),
                cpu_percent,
                inputs: p.inputs.clone(),
                outputs: p.outputs.clone(),
            });
        }
        self.status.processes = processes;
        self.status.phase = phase;
        self.send();
        self.last = Some((now, phase));
    }

    fn send(&mut self) {
        self.status.unix_ms = crate::status::unix_ms();
        self.watched |= self.out.watched();
        // Nobody in the graph reads it; a failure to tell a watcher must not end the launch.
        if let Err(e) = self.out.send(&self.status) {
            eprintln!("[launcher] could not send the graph's status: {e:#}");
        }
    }

    /// The last status: how the launch ended. A watcher, if there is one, gets a moment to
    /// read it before the services go.
    fn finish(&mut self, phase: Phase, message: Option<String>) {
        self.status.phase = phase;
        self.status.message = message;
        for p in &mut self.status.processes {
            if matches!(p.state, ProcessState::Ready | ProcessState::Starting) {
                p.state = ProcessState::Finished;
            }
            p.pid = None;
            p.cpu_percent = None;
            p.rss_kib = None;
        }
        self.send();
        if self.watched {
            std::thread::sleep(Duration::from_millis(300));
        }
    }
}

/// User and system CPU time of process `pid` in clock ticks (from /proc), if it is alive.
fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (in parentheses) may hold spaces: fields count from after it.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}
