//! `coin host --join ENDPOINT`: runs one host's share of a graph that spans hosts. It asks the
//! first host's bridge for the graph, creates this host's services with the graph's limits,
//! starts this host's bridge and, once the bridges see each other, this host's processes.
//! The launcher on the first host drives them through the bridged control streams (their
//! ready, stats and Stop cross like any message); this agent restarts a process that dies by
//! its policy, and when Stop comes (or Ctrl-C) it stops them, then the bridge, and leaves no
//! iceoryx2 resource of the graph on this host.

use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use coin_modules::checkpoint::RunDir;
use coin_modules::train::RunManifest;
use zenoh::Wait;

use crate::graph::{Graph, ProcessSpec, Restart};
use crate::launcher::{Incarnation, LaunchOptions, MAX_RESTARTS, clean_dead_nodes, command, create_services, start_bridge, stop_bridge};
use crate::schema::Kind;
use crate::transport::Ports;

/// Asks the bridge at `endpoint` for its graph (the first graph that answers), for up to
/// `patience`; over TLS with this host's certificates in `tls` (see [`Graph::tls`]).
pub fn fetch_graph(endpoint: &str, tls: Option<&std::path::Path>, patience: Duration, stop: &AtomicBool) -> anyhow::Result<Graph> {
    let c = crate::bridge::peer_config(&[], &[endpoint], tls)?;
    let session = zenoh::open(c).wait().map_err(|e| anyhow::anyhow!("a zenoh session to {endpoint}: {e}"))?;
    let deadline = Instant::now() + patience;
    let graph = loop {
        if stop.load(Ordering::Relaxed) {
            bail!("interrupted while asking {endpoint} for its graph");
        }
        let replies = session.get("coin/*/graph").timeout(Duration::from_secs(1)).wait().map_err(|e| anyhow::anyhow!("asking {endpoint}: {e}"))?;
        if let Some(Ok(sample)) = replies.recv().ok().map(|r| r.into_result()) {
            let text = sample.payload().try_to_string().map_err(|e| anyhow::anyhow!("the graph from {endpoint} is not text: {e}"))?.into_owned();
            break Graph::from_toml(&text).map_err(|e| anyhow::anyhow!("the graph from {endpoint}: {e}"))?;
        }
        if Instant::now() > deadline {
            bail!("no graph's first host answered at {endpoint} within {patience:?}; is `coin launch` running there?");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let _ = session.close().wait();
    Ok(graph)
}

/// This machine's host in `graph`: `name` if given, else the host whose endpoint address is
/// one of this machine's.
pub fn which_host(graph: &Graph, name: Option<&str>) -> anyhow::Result<String> {
    let names: Vec<&str> = graph.hosts.iter().map(|h| h.name.as_str()).collect();
    if let Some(n) = name {
        if !names.contains(&n) {
            bail!("host '{n}' is not in graph '{}'; its hosts are {names:?}", graph.name);
        }
        return Ok(n.to_string());
    }
    let mine = local_addresses();
    let matching: Vec<&str> = graph
        .hosts
        .iter()
        .filter(|h| endpoint_address(&h.endpoint).is_some_and(|a| mine.contains(&a)))
        .map(|h| h.name.as_str())
        .collect();
    match matching[..] {
        [one] => Ok(one.to_string()),
        [] => bail!("none of graph '{}''s hosts {names:?} has an address of this machine; name it with --host", graph.name),
        _ => bail!("hosts {matching:?} of graph '{}' all have addresses of this machine; name one with --host", graph.name),
    }
}

/// The IP address of `tcp/ADDRESS:PORT` (or `tls/...`).
fn endpoint_address(endpoint: &str) -> Option<std::net::IpAddr> {
    let (_, rest) = endpoint.split_once('/')?;
    let rest = rest.split('#').next()?;
    rest.parse::<std::net::SocketAddr>().ok().map(|a| a.ip())
}

/// Every IP address of this machine's interfaces.
fn local_addresses() -> Vec<std::net::IpAddr> {
    let mut out = Vec::new();
    let mut list: *mut libc::ifaddrs = std::ptr::null_mut();
    // SAFETY: getifaddrs fills `list`, which is walked read-only and freed once.
    unsafe {
        if libc::getifaddrs(&mut list) != 0 {
            return out;
        }
        let mut at = list;
        while !at.is_null() {
            let addr = (*at).ifa_addr;
            if !addr.is_null() {
                match (*addr).sa_family as i32 {
                    libc::AF_INET => {
                        let a = &*(addr as *const libc::sockaddr_in);
                        out.push(std::net::IpAddr::from(u32::from_be(a.sin_addr.s_addr).to_be_bytes()));
                    }
                    libc::AF_INET6 => {
                        let a = &*(addr as *const libc::sockaddr_in6);
                        out.push(std::net::IpAddr::from(a.sin6_addr.s6_addr));
                    }
                    _ => {}
                }
            }
            at = (*at).ifa_next;
        }
        libc::freeifaddrs(list);
    }
    out
}

struct Local {
    spec: ProcessSpec,
    child: Child,
    restarts: u32,
    done: bool,
}

/// Runs host `host`'s share of `graph` until the launcher's Stop (or `stop`).
pub fn run(graph: &Graph, host: &str, opts: &LaunchOptions, stop: &AtomicBool) -> anyhow::Result<()> {
    let stale = clean_dead_nodes();
    if stale > 0 {
        eprintln!("[host {host}] removed the resources of {stale} dead iceoryx2 nodes");
    }
    let ports = Ports::new(&graph.name, &format!("host-{host}"))?;
    let services = create_services(&ports, graph).with_context(|| format!("creating graph '{}''s services on host '{host}'", graph.name))?;
    let down = ports.inbox(&ports.open("control", "down", Duration::from_secs(1))?)?;
    let scratch = tempfile::Builder::new().prefix(&format!("coin-host-{}-{}-", graph.name, std::process::id())).tempdir().context("a scratch folder")?;
    let file = scratch.path().join("graph.toml");
    std::fs::write(&file, graph.to_toml()).with_context(|| format!("writing {}", file.display()))?;
    let journal = scratch.path().join("episodes.journal");
    let image = RunManifest::read(&RunDir(graph.run.clone())).with_context(|| format!("the graph's run {}", graph.run.display()))?.config.model.image_size;
    let mut bridge = start_bridge(&opts.binary, &file, host, opts.ready_timeout, stop)?;
    eprintln!("[host {host}] the bridge reaches the other hosts; starting {} processes", graph.processes_on(Some(host)).len());
    let spawn = |p: &ProcessSpec, restarts: u32| command(graph, p, opts, image, Incarnation { journal: &journal, restarts }).spawn().with_context(|| format!("starting process '{}'", p.name));
    let mut local = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        for p in graph.processes_on(Some(host)) {
            local.push(Local { spec: p.clone(), child: spawn(p, 0)?, restarts: 0, done: false });
        }
        let mut bridge_restarts = 0;
        loop {
            while let Some(s) = down.receive()? {
                if s.user_header().graph == ports.graph && s.user_header().kind == Kind::Stop as u32 {
                    eprintln!("[host {host}] the launcher stopped the graph");
                    return Ok(());
                }
            }
            if stop.load(Ordering::Relaxed) {
                bail!("interrupted");
            }
            if let Some(status) = bridge.try_wait()? {
                if bridge_restarts >= MAX_RESTARTS {
                    bail!("the bridge ended ({status}) after {MAX_RESTARTS} restarts; not restarting it again");
                }
                bridge_restarts += 1;
                // Its ports stay in the services until removed, and could hold publishers up.
                let cleaned = clean_dead_nodes();
                eprintln!("[host {host}] the bridge ended ({status}); removed {cleaned} dead nodes' resources; restarting it");
                bridge = start_bridge(&opts.binary, &file, host, opts.ready_timeout, stop)?;
            }
            for l in local.iter_mut().filter(|l| !l.done) {
                let Some(status) = l.child.try_wait()? else { continue };
                eprintln!("[host {host}] process '{}' ended: {status}", l.spec.name);
                if status.success() {
                    l.done = true;
                    continue;
                }
                let cleaned = clean_dead_nodes();
                if l.spec.restart == Restart::Never || l.restarts >= MAX_RESTARTS {
                    bail!("process '{}' ended ({status}) and is not restarted", l.spec.name);
                }
                l.restarts += 1;
                l.child = spawn(&l.spec, l.restarts)?;
                eprintln!("[host {host}] removed {cleaned} dead nodes' resources; restarted '{}' ({} restarts)", l.spec.name, l.restarts);
            }
            let _ = down.listener.timed_wait(|_| {}, Duration::from_millis(100));
        }
    })();
    // Whatever happened: the processes first (they got Stop, or get SIGTERM), then the bridge.
    let deadline = Instant::now() + Duration::from_secs(10);
    for l in &mut local {
        if result.is_err() {
            // SAFETY: kill only signals our own child.
            unsafe { libc::kill(l.child.id() as i32, libc::SIGTERM) };
        }
        while Instant::now() < deadline && matches!(l.child.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = l.child.kill();
        let _ = l.child.wait();
    }
    // Their last messages (accounting) are still crossing.
    std::thread::sleep(Duration::from_secs(1));
    stop_bridge(&mut bridge);
    drop(down);
    drop(services);
    drop(ports);
    clean_dead_nodes();
    result
}
