//! The watcher's one thread on iceoryx2: it waits for a launch of its graph, reads the
//! graph's streams of state while it runs, and lets go of them as soon as the launch is over,
//! so that the next launch of the same id can create them anew.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use coin_runtime::roles::Served;
use coin_runtime::schema::{Kind, Progress};
use coin_runtime::status::{ControllerStatus, EnvStatus, LauncherStatus, PlugStatus, WHO, decode};
use coin_runtime::transport::{Ports, StateReader, alive_nodes, view};

use crate::model::Model;

/// How often the streams are read; the page is sent a new snapshot at most this often too.
pub const POLL: Duration = Duration::from_millis(250);
/// A launch whose launcher has said nothing for this long after the watcher attached is not
/// one to read (a launcher still creating its services, or one that is stuck): let go.
const FIRST_WORD: Duration = Duration::from_secs(1);

/// The streams a watcher reads.
struct Readers {
    progress: StateReader,
    served: StateReader,
    /// `status/<who>`, in [`WHO`]'s order.
    status: Vec<StateReader>,
}

impl Readers {
    fn open(ports: &Ports) -> anyhow::Result<Readers> {
        Ok(Readers {
            progress: ports.state_reader("progress", "all")?,
            served: ports.state_reader("served", "all")?,
            status: WHO.iter().map(|who| ports.state_reader("status", who)).collect::<anyhow::Result<_>>()?,
        })
    }

    /// Reads everything waiting into `m`, the launcher's status first (a new launch starts
    /// the model afresh).
    fn read(&self, graph: u64, m: &mut Model) -> anyhow::Result<()> {
        for (who, reader) in WHO.iter().zip(&self.status) {
            while let Some(s) = reader.receive()? {
                let Ok(v) = view(&s, graph, Kind::Status, None) else { continue };
                match *who {
                    "launcher" => decode::<LauncherStatus>(&v).map(|x| m.on_launcher(x)),
                    "env" => decode::<EnvStatus>(&v).map(|x| m.on_env(x)),
                    "controller" => decode::<ControllerStatus>(&v).map(|x| m.on_controller(x, v.header.sender)),
                    _ => decode::<PlugStatus>(&v).map(|x| m.on_plug(x)),
                };
            }
        }
        let mut progress = None;
        while let Some(s) = self.progress.receive()? {
            if let Some(p) = view(&s, graph, Kind::Progress, None).ok().and_then(|v| Progress::decode(v.data_u32())) {
                progress = Some(p);
            }
        }
        if let Some(p) = progress {
            m.on_progress(p);
        }
        while let Some(s) = self.served.receive()? {
            if let Some(t) = Served::decode(&s, graph) {
                m.on_served(t);
            }
        }
        Ok(())
    }
}

/// Whether the launcher of `graph` is alive on this host.
fn launcher_alive(graph: &str) -> bool {
    let name = format!("{graph}/launcher");
    alive_nodes().iter().any(|(_, n)| *n == name)
}

/// Runs until `stop`: attaches to each launch of the graph in turn. `changed` is called after
/// every read.
pub fn run(ports: &Ports, model: &Arc<Mutex<Model>>, stop: &AtomicBool, changed: &dyn Fn()) {
    let graph = ports.graph;
    let name = ports.graph_name.clone();
    let mut last_runs = Instant::now() - Duration::from_secs(1);
    let lock = || model.lock().unwrap_or_else(|e| e.into_inner());
    while !stop.load(Ordering::Relaxed) {
        // Curves of finished runs (and the ones named with --run) are drawn while no launch is on.
        if last_runs.elapsed() > Duration::from_secs(1) {
            lock().poll_runs();
            last_runs = Instant::now();
            changed();
        }
        if !launcher_alive(&name) {
            std::thread::sleep(POLL);
            continue;
        }
        let Ok(readers) = Readers::open(ports) else {
            // Its services are not there yet.
            std::thread::sleep(POLL);
            continue;
        };
        let attached = Instant::now();
        let mut heard = false;
        let mut last_alive = Instant::now();
        let outcome = loop {
            if stop.load(Ordering::Relaxed) {
                break Outcome::Stopped;
            }
            let mut m = lock();
            let launches = m.launches;
            if let Err(e) = readers.read(graph, &mut m) {
                eprintln!("[watch] reading graph '{name}': {e:#}");
                break Outcome::Stopped;
            }
            heard |= m.launches != launches;
            if last_runs.elapsed() > Duration::from_secs(1) {
                m.poll_runs();
                last_runs = Instant::now();
            }
            let over = heard && m.over();
            drop(m);
            changed();
            if over {
                break Outcome::Over;
            }
            if !heard && attached.elapsed() > FIRST_WORD {
                break Outcome::Silent;
            }
            if last_alive.elapsed() > Duration::from_millis(500) {
                last_alive = Instant::now();
                if !launcher_alive(&name) {
                    break Outcome::Gone;
                }
            }
            std::thread::sleep(POLL);
        };
        drop(readers);
        match outcome {
            Outcome::Over | Outcome::Gone => {
                lock().detached(outcome == Outcome::Gone);
                changed();
                // This launch is over: wait for its launcher to go before looking for the next.
                while launcher_alive(&name) && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
            // Services left by a crashed launch, which the new launcher cannot replace while
            // they are held: let go, and look again in a moment.
            Outcome::Silent => std::thread::sleep(Duration::from_millis(500)),
            Outcome::Stopped => {}
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    Over,
    Gone,
    Silent,
    Stopped,
}
