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
use iceoryx2::prelude::*;

use crate::graph::{Graph, ProcessSpec, Restart, Role};
use crate::roles::env_worker::{DONE_WIDTH, EpisodeResult};
use crate::schema::{DType, Header, Kind};
use crate::transport::{Inbox, Ipc, Limits, Outbox, Ports, Stream, view};

pub struct LaunchOptions {
    /// The `coin` binary the processes run.
    pub binary: PathBuf,
    pub device: String,
    /// Longest wait for every process to be ready.
    pub ready_timeout: Duration,
    /// How long an episode waits for a module of its observation space (see `coin plug`).
    pub unserved_timeout: Duration,
}

/// What the env worker's progress messages say.
pub use crate::schema::Progress as Counters;

/// What a launch did.
#[derive(Debug, Clone)]
pub struct LaunchReport {
    pub report: EvalReport,
    pub episodes: Vec<EpisodeResult>,
    pub seconds: f64,
    pub steps: u64,
    pub restarts: BTreeMap<String, u32>,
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

struct Running {
    spec: ProcessSpec,
    child: Child,
    restarts: u32,
}

fn command(graph: &Graph, p: &ProcessSpec, opts: &LaunchOptions, image_size: usize) -> Command {
    let mut c = Command::new(&opts.binary);
    let run = p.run.clone().unwrap_or_else(|| graph.run.clone());
    c.arg("serve");
    match p.role {
        Role::Env => {
            c.args(["env", "--combos", &coin_env::spaces::format_spec(&graph.combos)]);
            c.args(["--episodes", &graph.episodes.to_string(), "--envs", &graph.envs.to_string()]);
            c.args(["--image-size", &image_size.to_string()]);
            c.args(["--unserved-timeout", &opts.unserved_timeout.as_secs_f64().to_string()]);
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

/// The services of a graph, created by the launcher and held open until the launch ends.
pub struct Services {
    _streams: Vec<Stream>,
    _services: Vec<crate::transport::Service>,
}

/// Creates `graph`'s services with its limits: the streams of every observation space (so a
/// module can be plugged in for any of them later), the graph's action spaces, registration
/// and the gradient services. Room is left for processes plugged in and tools.
pub fn create_services(ports: &Ports, graph: &Graph) -> anyhow::Result<Services> {
    let limits = Limits::for_graph(graph.processes.len() + 1 + 12);
    let mut s = vec![ports.create("control", "down", limits)?, ports.create("control", "up", limits)?, ports.create_state("served", "all", limits)?, ports.create_state("progress", "all", limits)?];
    for o in coin_env::ObservationSpace::ALL {
        for stream in ["obs", "emb"] {
            s.push(ports.create(stream, o.name(), limits)?);
            s.push(ports.create("error", &format!("{stream}-{}", o.name()), limits)?);
        }
    }
    let mut rpc = vec![ports.create_service("register", "controller", limits)?, ports.create_service("grad", "controller", limits)?];
    for a in graph.action_spaces() {
        for stream in ["actemb", "action"] {
            s.push(ports.create(stream, a.name(), limits)?);
            s.push(ports.create("error", &format!("{stream}-{}", a.name()), limits)?);
        }
        rpc.push(ports.create_service("grad", &format!("head/{}", a.name()), limits)?);
    }
    Ok(Services { _streams: s, _services: rpc })
}

fn signal(child: &Child, sig: i32) {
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

/// Runs `graph` to the end; `progress` is called with the counters as they come.
pub fn launch(graph: &Graph, opts: &LaunchOptions, progress: &mut dyn FnMut(&Counters), stop: &AtomicBool) -> anyhow::Result<LaunchReport> {
    let run = RunDir(graph.run.clone());
    let manifest = RunManifest::read(&run).with_context(|| format!("the graph's run {}", graph.run.display()))?;
    let seen: BTreeSet<Combination> = manifest.seen();
    clean_dead_nodes();
    let ports = Ports::new(&graph.name, "launcher")?;
    let _services = create_services(&ports, graph).map_err(|e| {
        anyhow::anyhow!("{e:#}; is a graph named '{}' already running? Stop it, or choose another --graph", graph.name)
    })?;
    let down_stream = ports.open("control", "down", Duration::from_secs(1))?;
    let up_stream = ports.open("control", "up", Duration::from_secs(1))?;
    let down = ports.outbox(&down_stream, 4096)?;
    let up: Inbox = ports.inbox(&up_stream)?;

    let image = manifest.config.model.image_size;
    let mut running: Vec<Running> = Vec::new();
    let spawn = |p: &ProcessSpec| -> anyhow::Result<Child> {
        command(graph, p, opts, image).spawn().with_context(|| format!("starting process '{}'", p.name))
    };
    let result = (|| -> anyhow::Result<LaunchReport> {
        for p in &graph.processes {
            running.push(Running { spec: p.clone(), child: spawn(p)?, restarts: 0 });
        }
        // Every process says it is ready.
        let expected: BTreeSet<String> = graph.processes.iter().map(|p| role_name(p)).collect();
        let mut ready = BTreeSet::new();
        let started = Instant::now();
        while ready != expected {
            while let Some(s) = up.receive()? {
                if let Ok(v) = view(&s, ports.graph, Kind::Ready, None) {
                    ready.insert(String::from_utf8_lossy(v.data_u8()).into_owned());
                }
            }
            for r in &mut running {
                if let Some(status) = r.child.try_wait()? {
                    bail!("process '{}' ended before it was ready ({status})", r.spec.name);
                }
            }
            if stop.load(Ordering::Relaxed) {
                bail!("interrupted before the graph was ready");
            }
            if started.elapsed() > opts.ready_timeout {
                let missing: Vec<&String> = expected.difference(&ready).collect();
                bail!("not ready after {:?}: {missing:?}", opts.ready_timeout);
            }
            let _ = up.listener.timed_wait(|_| {}, Duration::from_millis(50));
        }
        control(&down, &ports, Kind::Start)?;
        let t0 = Instant::now();
        let mut counters = Counters::default();
        let mut episodes: Option<Vec<EpisodeResult>> = None;
        let mut restarts: BTreeMap<String, u32> = BTreeMap::new();
        while episodes.is_none() {
            if stop.load(Ordering::Relaxed) {
                bail!("interrupted after {} of {} episodes", counters.finished, counters.total);
            }
            while let Some(s) = up.receive()? {
                let h = *s.user_header();
                match Kind::from_u32(h.kind) {
                    Some(Kind::Progress) => {
                        if let Some(c) = view(&s, ports.graph, Kind::Progress, None).ok().and_then(|v| Counters::decode(v.data_u32())) {
                            counters = c;
                            progress(&counters);
                        }
                    }
                    Some(Kind::Done) => {
                        if let Ok(v) = view(&s, ports.graph, Kind::Done, None) {
                            let d = v.data_u32();
                            episodes = Some(
d.chunks_exact(DONE_WIDTH).map(EpisodeResult::decode).collect(),
                            );
                        }
                    }
                    _ => {}
                }
            }
            for r in &mut running {
                if let Some(status) = r.child.try_wait()? {
                    eprintln!("[launcher] process '{}' ended: {status}", r.spec.name);
                    if r.spec.restart == Restart::OnFailure && !status.success() {
                        r.child = spawn(&r.spec)?;
                        r.restarts += 1;
                        *restarts.entry(r.spec.name.clone()).or_default() += 1;
                        eprintln!("[launcher] restarted '{}' ({} restarts)", r.spec.name, r.restarts);
                    } else if r.spec.role == Role::Env || !status.success() {
                        bail!("process '{}' ended ({status}) and its policy is not to restart it", r.spec.name);
                    }
                }
            }
            let _ = up.listener.timed_wait(|_| {}, Duration::from_millis(100));
        }
        let episodes = episodes.expect("the loop ends with them");
        let seconds = t0.elapsed().as_secs_f64();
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
            })
            .collect();
        Ok(LaunchReport { report: EvalReport::new(combos), episodes, seconds, steps: counters.steps, restarts })
    })();
    // Whatever happened: stop, wait, and if need be end every child.
    let _ = control(&down, &ports, Kind::Stop);
    let deadline = Instant::now() + Duration::from_secs(10);
    for r in &mut running {
        loop {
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
    drop(up);
    drop(down);
    clean_dead_nodes();
    result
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
