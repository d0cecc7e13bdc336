//! `coin bridge`: one per host of a graph that spans hosts. iceoryx2 ends at the machine; the
//! bridge carries the graph's streams between machines over zenoh, one zenoh peer per host
//! with the endpoints of the graph file (no scouting).
//!
//! - **Out:** it subscribes to every stream of the graph on its host and forwards each message
//!   a process of this host published (header and payload unchanged) under the stream's
//!   service name, `coin/<graph>/<stream>/<space>`: one reliable publisher per key with
//!   blocking congestion control, so order per stream holds and nothing is dropped.
//! - **In:** for every stream a process of its host reads (by the graph's placement, or
//!   because a process such as `coin plug` subscribed later), it subscribes to the key on
//!   the other hosts and publishes what comes through iceoryx2: loan, write, notify. It
//!   never sends back what it published itself (its samples' origin is its own publisher).
//! - **Backpressure:** a full local subscriber makes the inbound publish wait, which stops
//!   the zenoh receive side, which stops the far side's blocking put, which stops its bridge
//!   reading, which makes the real publisher wait: a slow far side slows the graph, and the
//!   session stays open (`wait_before_close` is set far beyond the lease).
//!
//! - **Requests:** registration and gradients whose server is on another host are served here
//!   by the bridge, which asks the server's host as a zenoh query under
//!   `coin/<graph>/rpc/<service>/<space>`; that host's bridge asks the real server as a client
//!   and replies with its answer, header and payload unchanged, so the client matches it by
//!   sender and sequence as any answer.
//! - **Liveness:** the bridge holds a zenoh liveliness token for every node of the graph alive
//!   on its host, and publishes the other hosts' (`coin/<graph>/alive/<host>/<node id>`) on the
//!   host-local `nodes/remote` stream, which the controller reads beside `Node::list`.
//! - **The graph:** the first host's bridge answers `coin/<graph>/graph` with the graph file,
//!   which `coin host --join` asks for.
//!
//! The receivers validate every forwarded message as any other (`View::new`, `MAX_PAYLOAD`);
//! the bridge itself only refuses what cannot be a message at all.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, bail};
use iceoryx2::prelude::*;
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::Locality;

use coin_runtime::graph::{Graph, Role};
use coin_runtime::launcher::{StreamName, rpc_services_of, streams_of};
use coin_runtime::schema::{DType, Header, Kind, MAX_PAYLOAD, service_name};
use coin_runtime::transport::{Inbox, Outbox, Ports};

/// How long a host may stay silent before the others take it (and its processes) for gone.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(5);

/// What the bridges of a graph agree on, besides the graph file.
#[derive(Debug, Clone)]
pub struct BridgeOptions {
    pub lease: Duration,
}

impl Default for BridgeOptions {
    fn default() -> Self {
        BridgeOptions { lease: DEFAULT_LEASE }
    }
}

/// The zenoh configuration of host `host`'s bridge: a peer listening on the host's endpoint,
/// connecting to every other host's, with multicast scouting and gossip off; with the graph's
/// `tls`, TLS only, mutual authentication and an access-control list (see [`access_control`]).
pub fn zenoh_config(graph: &Graph, host: &str, opts: &BridgeOptions) -> anyhow::Result<zenoh::Config> {
    let me = graph
        .hosts
        .iter()
        .find(|h| h.name == host)
        .with_context(|| format!("host '{host}' is not in the graph; its hosts are {:?}", graph.hosts.iter().map(|h| &h.name).collect::<Vec<_>>()))?;
    let others: Vec<&str> = graph.hosts.iter().filter(|h| h.name != host).map(|h| h.endpoint.as_str()).collect();
    let mut c = peer_config(&[&me.endpoint], &others, graph.tls.as_deref())?;
    set(&mut c, "transport/link/tx/lease", opts.lease.as_millis().to_string())?;
    // A blocked put closes the link after this long: far beyond any stall a graph has, so that
    // only the lease (a silent host) ends a session.
    set(&mut c, "transport/link/tx/queue/congestion_control/block/wait_before_close", (3_600u64 * 1_000_000).to_string())?;
    // Messages up to the schema's limit, in one piece after defragmentation.
    set(&mut c, "transport/link/rx/max_message_size", (MAX_PAYLOAD + Header::WIRE_LEN).to_string())?;
    if graph.tls.is_some() {
        set(&mut c, "access_control", access_control(graph).to_string())?;
    }
    Ok(c)
}

/// A zenoh peer listening on `listen` and connecting to `connect`, and to nothing it would
/// find by itself (no multicast scouting, no gossip). With `tls` (a folder holding this host's
/// `ca.pem`, `cert.pem` and `key.pem`), its links are TLS only, and both ends of each link
/// show a certificate the common CA signed (mutual authentication).
pub fn peer_config(listen: &[&str], connect: &[&str], tls: Option<&std::path::Path>) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "listen/endpoints", serde_json::to_string(listen)?)?;
    set(&mut c, "connect/endpoints", serde_json::to_string(connect)?)?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    if let Some(dir) = tls {
        let file = |name: &str| -> anyhow::Result<String> {
            let path = dir.join(name);
            if !path.is_file() {
                bail!(
                    "the tls folder {} has no {name}: it holds this host's ca.pem (the CA every host's certificate is signed by), cert.pem and key.pem",
                    dir.display()
                );
            }
            Ok(serde_json::to_string(&path.to_string_lossy())?)
        };
        let (ca, cert, key) = (file("ca.pem")?, file("cert.pem")?, file("key.pem")?);
        set(&mut c, "transport/link/protocols", "[\"tls\"]".into())?;
        set(&mut c, "transport/link/tls/root_ca_certificate", ca)?;
        for side in ["listen", "connect"] {
            set(&mut c, &format!("transport/link/tls/{side}_certificate"), cert.clone())?;
            set(&mut c, &format!("transport/link/tls/{side}_private_key"), key.clone())?;
        }
        set(&mut c, "transport/link/tls/enable_mtls", "true".into())?;
    }
    Ok(c)
}

/// The bridge's access-control list for a graph with `tls`: every message on `coin/<graph>/**`
/// (and the query for the graph that `coin host --join` sends) is allowed, in and out, over TLS
/// links whose far end's certificate names one of the graph's hosts (its common name); anything
/// else is denied.
pub fn access_control(graph: &Graph) -> serde_json::Value {
    let hosts: Vec<&str> = graph.hosts.iter().map(|h| h.name.as_str()).collect();
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": [{
            "id": "graph",
            "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [format!("coin/{}/**", graph.name), "coin/*/graph".to_string()],
        }],
        "subjects": [{"id": "hosts", "cert_common_names": hosts, "link_protocols": ["tls"]}],
        "policies": [{"id": "hosts-on-the-graph", "rules": ["graph"], "subjects": ["hosts"]}],
    })
}

/// Sets `key` to the JSON5 `value`.
fn set(c: &mut zenoh::Config, key: &str, value: String) -> anyhow::Result<()> {
    c.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
}

/// The streams processes of `host` read, by the graph's placement: their inputs, the error
/// streams of their outputs, control and the served table; the launcher's host also reads
/// what goes up to the launcher and the other processes' status.
pub fn reads_on(graph: &Graph, host: &str) -> BTreeSet<String> {
    let name = |s: &str| {
        let (stream, space) = s.split_once('/').expect("stream/space");
        service_name(&graph.name, stream, space)
    };
    let mut reads = BTreeSet::new();
    for p in graph.processes_on(Some(host)) {
        reads.extend(p.inputs.iter().map(|s| name(s)));
        for out in &p.outputs {
            let (stream, space) = out.split_once('/').expect("stream/space");
            reads.insert(service_name(&graph.name, "error", &format!("{stream}-{space}")));
        }
        reads.insert(name("control/down"));
        if matches!(p.role, Role::Env | Role::Perception) {
            reads.insert(name("served/all"));
        }
    }
    if graph.first_host().is_some_and(|h| h.name == host) {
        reads.insert(name("control/up"));
        reads.insert(name("progress/all"));
        // What `coin watch`, beside the launcher, shows (the launcher's own is local).
        for who in coin_runtime::status::WHO.iter().filter(|&&w| w != "launcher") {
            reads.insert(name(&format!("status/{who}")));
        }
    }
    reads
}

/// What a bridge has carried, for its stats.
#[derive(Debug, Default)]
pub struct Carried {
    pub out: AtomicU64,
    pub r#in: AtomicU64,
    /// Messages from the far side that could not be messages (too short, too long).
    pub refused: AtomicU64,
}

/// Runs host `host`'s bridge of `graph` until `stop` is set: the graph's services must exist
/// on this host (the launcher or `coin host` made them).
pub fn run(graph: &Graph, host: &str, opts: &BridgeOptions, stop: &AtomicBool, carried: &Carried) -> anyhow::Result<()> {
    let config = zenoh_config(graph, host, opts)?;
    let session = zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("opening the zenoh session of host '{host}': {e}"))?;
    let streams = streams_of(graph);
    let wanted = reads_on(graph, host);
    // The inbound side's publishers, whose samples the outbound side must not send back.
    let (ids_tx, ids_rx) = crossbeam_channel::bounded(1);
    // The first host tells the others the graph.
    let _graph_service = match graph.first_host() {
        Some(first) if first.name == host => {
            let text = graph.to_toml();
            let key = format!("coin/{}/graph", graph.name);
            Some(
                session
                    .declare_queryable(key.clone())
                    .callback(move |q| {
                        let _ = q.reply(q.key_expr().clone(), text.clone()).wait();
                    })
                    .wait()
                    .map_err(|e| anyhow::anyhow!("a zenoh queryable on {key}: {e}"))?,
            )
        }
        _ => None,
    };
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let sides = [
            scope.spawn(|| inbound(graph, host, &session, &streams, &wanted, stop, carried, ids_tx)),
            scope.spawn(|| requests_out(graph, host, &session, stop)),
            scope.spawn(|| requests_in(graph, host, &session, stop)),
            scope.spawn(|| liveness(graph, host, &session, stop)),
        ];
        let ids = ids_rx.recv().map_err(|_| anyhow::anyhow!("the inbound side of the bridge did not start"));
        let mut result = ids.and_then(|ids| outbound(graph, host, &session, &streams, &ids, stop, carried));
        stop.store(true, Ordering::Relaxed);
        for side in sides {
            let r = side.join().map_err(|_| anyhow::anyhow!("a side of the bridge panicked"))?;
            result = result.and(r);
        }
        result
    })?;
    session.close().wait().map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}

/// Local → far: every message this host's processes publish, to the key of its stream.
fn outbound(
    graph: &Graph,
    host: &str,
    session: &zenoh::Session,
    streams: &[StreamName],
    own: &HashSet<iceoryx2::identifiers::UniquePublisherId>,
    stop: &AtomicBool,
    carried: &Carried,
) -> anyhow::Result<()> {
    let ports = Ports::new(&graph.name, &format!("bridge-{host}-out"))?;
    let patience = Duration::from_secs(10);
    let mut ends = Vec::new();
    for s in streams {
        let inbox = ports.inbox(&ports.open(&s.stream, &s.space, patience)?)?;
        let key = service_name(&graph.name, &s.stream, &s.space);
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .allowed_destination(Locality::Remote)
            .wait()
            .map_err(|e| anyhow::anyhow!("a zenoh publisher on {key}: {e}"))?;
        ends.push((inbox, publisher));
    }
    let waitset = WaitSetBuilder::new()
        // SIGTERM is the bridge's to handle (it stops it), not iceoryx2's.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<coin_runtime::transport::Ipc>()
        .map_err(|e| anyhow::anyhow!("a waitset: {e:?}"))?;
    let _guards = ends
        .iter()
        .map(|(i, _)| waitset.attach_notification(&i.listener).map_err(|e| anyhow::anyhow!("attaching {}: {e:?}", i.name)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let inboxes: Vec<&Inbox> = ends.iter().map(|(i, _)| i).collect();
    // Ready once every stream that another host's processes read has its subscriber there,
    // so the first message of each reaches it (a put nobody matches goes nowhere).
    let remote_reads: BTreeSet<String> = graph.hosts.iter().filter(|h| h.name != host).flat_map(|h| reads_on(graph, &h.name)).collect();
    loop {
        let unmatched: Vec<&str> = ends
            .iter()
            .map(|(_, p)| p)
            .filter(|p| remote_reads.contains(p.key_expr().as_str()))
            .filter(|p| !p.matching_status().wait().is_ok_and(|m| m.matching()))
            .map(|p| p.key_expr().as_str())
            .collect();
        if unmatched.is_empty() {
            break;
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        writeln!(out, "{}", coin_runtime::launcher::READY_LINE)?;
        out.flush()?;
    }
    while !stop.load(Ordering::Relaxed) {
        coin_runtime::roles::wait(&waitset, &inboxes, Duration::from_millis(100))?;
        for (inbox, publisher) in &ends {
            while let Some(sample) = inbox.receive()? {
                if own.contains(&sample.origin()) {
                    continue;
                }
                let mut wire = Vec::with_capacity(Header::WIRE_LEN + sample.payload().len());
                wire.extend_from_slice(&sample.user_header().to_wire());
                wire.extend_from_slice(sample.payload());
                publisher.put(wire).wait().map_err(|e| anyhow::anyhow!("forwarding on {}: {e}", inbox.name))?;
                carried.out.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
    // The first host's bridge ends with its launcher: it tells the other hosts' processes and
    // agents to stop, so a launcher that died leaves nothing running anywhere (after an
    // orderly end they have had their Stop already, and a second changes nothing).
    if graph.first_host().is_some_and(|h| h.name == host) {
        let down = service_name(&graph.name, "control", "down");
        if let Some((_, publisher)) = ends.iter().find(|(_, p)| p.key_expr().as_str() == down) {
            let mut h = Header::new(Kind::Stop, ports.graph, ports.sender, 0);
            h.dtype = DType::U8 as u32;
            h.seq = 1;
            let _ = publisher.put(h.to_wire().to_vec()).wait();
            // Puts are sent by zenoh's own threads: give them the time to leave.
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    Ok(())
}

/// Messages waiting between zenoh's receive side and the local publishers: past it zenoh's
/// receiving stops, and so, through the link, the far side's sending.
const INBOUND_QUEUE: usize = 64;

/// Far → local: what the other hosts forward on the streams this host reads.
#[allow(clippy::too_many_arguments)]
fn inbound(
    graph: &Graph,
    host: &str,
    session: &zenoh::Session,
    streams: &[StreamName],
    wanted: &BTreeSet<String>,
    stop: &AtomicBool,
    carried: &Carried,
    ids: crossbeam_channel::Sender<HashSet<iceoryx2::identifiers::UniquePublisherId>>,
) -> anyhow::Result<()> {
    let ports = Ports::new(&graph.name, &format!("bridge-{host}-in"))?;
    let patience = Duration::from_secs(10);
    let mut outs = Vec::new();
    let mut local = Vec::new();
    for s in streams {
        let stream = ports.open(&s.stream, &s.space, patience)?;
        outs.push(ports.outbox(&stream, 4096)?);
        local.push(stream);
    }
    let _ = ids.send(outs.iter().map(Outbox::publisher_id).collect());
    let (tx, rx) = crossbeam_channel::bounded::<(usize, zenoh::bytes::ZBytes)>(INBOUND_QUEUE);
    let stop_flag = Arc::new(AtomicBool::new(false));
    // A stream is subscribed while a process of this host reads it: by placement from the
    // start, or once a later process (a plugged module, a tool) subscribes to it here.
    let mut subscribers: Vec<Option<zenoh::pubsub::Subscriber<()>>> = (0..streams.len()).map(|_| None).collect();
    let mut refresh = || -> anyhow::Result<()> {
        for (k, s) in streams.iter().enumerate() {
            let key = service_name(&graph.name, &s.stream, &s.space);
            // The bridge's own outbound subscriber is one of them.
            let readers = local[k].pubsub.dynamic_config().number_of_subscribers().saturating_sub(1);
            let want = wanted.contains(&key) || readers > 0;
            if want && subscribers[k].is_none() {
                let (tx, stop_flag) = (tx.clone(), stop_flag.clone());
                let sub = session
                    .declare_subscriber(key.clone())
                    .allowed_origin(Locality::Remote)
                    .callback(move |sample| {
                        // Blocks when the queue is full: that is the backpressure.
                        if !stop_flag.load(Ordering::Relaxed) {
                            let _ = tx.send((k, sample.payload().clone()));
                        }
                    })
                    .wait()
                    .map_err(|e| anyhow::anyhow!("a zenoh subscriber on {key}: {e}"))?;
                subscribers[k] = Some(sub);
            } else if !want && let Some(sub) = subscribers[k].take() {
                sub.undeclare().wait().map_err(|e| anyhow::anyhow!("undeclaring the zenoh subscriber on {key}: {e}"))?;
            }
        }
        Ok(())
    };
    refresh()?;
    let mut last_refresh = std::time::Instant::now();
    let result = (|| -> anyhow::Result<()> {
        while !stop.load(Ordering::Relaxed) {
            if last_refresh.elapsed() > Duration::from_millis(100) {
                refresh()?;
                last_refresh = std::time::Instant::now();
            }
            let Ok((k, bytes)) = rx.recv_timeout(Duration::from_millis(50)) else { continue };
            let bytes = bytes.to_bytes();
            let Some(header) = Header::from_wire(&bytes) else {
                carried.refused.fetch_add(1, Ordering::Relaxed);
                eprintln!("[bridge {host}] refused a message of {} bytes on {}: shorter than a header", bytes.len(), outs[k].name);
                continue;
            };
            let payload = &bytes[Header::WIRE_LEN..];
            if payload.len() > MAX_PAYLOAD {
                carried.refused.fetch_add(1, Ordering::Relaxed);
                eprintln!("[bridge {host}] refused a message of {} bytes on {}: past the {MAX_PAYLOAD} a message holds", payload.len(), outs[k].name);
                continue;
            }
            outs[k].forward(&header, payload)?;
            carried.r#in.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    })();
    // Callbacks still running see the flag and drop what they hold; then the subscribers go.
    stop_flag.store(true, Ordering::Relaxed);
    while rx.try_recv().is_ok() {}
    drop(subscribers);
    result
}

/// How long a request may wait for its answer from another host: the longest any client
/// waits (a gradient request, 60 s).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(60);

/// The host of the server of request–response service `service/space`: the controller's for
/// registration and its gradients, the action head's for its gradients.
fn server_host<'a>(graph: &'a Graph, service: &str, space: &str) -> Option<&'a str> {
    let serves = |p: &&coin_runtime::graph::ProcessSpec| match space.strip_prefix("head/") {
        Some(head) => p.role == Role::ActionHead && p.space.as_deref() == Some(head),
        None => p.role == Role::Controller && (service == "register" || service == "grad"),
    };
    graph.processes.iter().find(serves).and_then(|p| p.host.as_deref())
}

fn rpc_key(graph: &Graph, service: &str, space: &str) -> String {
    format!("coin/{}/rpc/{service}/{space}", graph.name)
}

/// This host's clients → servers on other hosts: the bridge serves those services here.
fn requests_out(graph: &Graph, host: &str, session: &zenoh::Session, stop: &AtomicBool) -> anyhow::Result<()> {
    let ports = Ports::new(&graph.name, &format!("bridge-{host}-ask"))?;
    let patience = Duration::from_secs(10);
    let mut servers = Vec::new();
    for (service, space) in rpc_services_of(graph) {
        let Some(there) = server_host(graph, &service, &space).filter(|h| *h != host) else { continue };
        let server = ports.server(&ports.open_service(&service, &space, patience)?)?;
        servers.push((rpc_key(graph, &service, &space), there.to_string(), server));
    }
    let waitset = WaitSetBuilder::new()
        // SIGTERM is the bridge's to handle (it stops it), not iceoryx2's.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<coin_runtime::transport::Ipc>()
        .map_err(|e| anyhow::anyhow!("a waitset: {e:?}"))?;
    let _guards = servers
        .iter()
        .map(|(_, _, s)| waitset.attach_notification(&s.listener).map_err(|e| anyhow::anyhow!("attaching {}: {e:?}", s.name)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    while !stop.load(Ordering::Relaxed) {
        if servers.is_empty() {
            // Every server is on this host: nothing to relay (a wait set with nothing attached
            // does not wait).
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        let _ = waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, Duration::from_millis(100));
        for (key, there, server) in &servers {
            server.drain_events();
            while let Some(request) = server.receive()? {
                let mut wire = request.user_header().to_wire().to_vec();
                wire.extend_from_slice(request.payload());
                let answer = ask(session, key, wire);
                let h = request.user_header();
                let answered = match answer.as_deref().map(|b| (Header::from_wire(b), b)) {
                    Ok((Some(header), bytes)) => server.respond_forwarded(&request, &header, &bytes[Header::WIRE_LEN..]),
                    Ok((None, bytes)) => server.refuse(&request, h.graph, h.sender, &format!("host '{there}' answered {} bytes, not a message", bytes.len())),
                    // "nothing serves" is what a client waits out while the graph starts.
                    Err(why) => server.refuse(&request, h.graph, h.sender, &format!("nothing serves {key} on host '{there}' ({why})")),
                };
                if let Err(e) = answered {
                    eprintln!("[bridge {host}] could not answer a request on {} (its client gone?): {e:#}", server.name);
                }
            }
        }
    }
    Ok(())
}

/// Asks `key` (another host's bridge) with `wire`; its answer's bytes, or why none came.
fn ask(session: &zenoh::Session, key: &str, wire: Vec<u8>) -> Result<Vec<u8>, String> {
    let replies = session.get(key).payload(wire).timeout(REQUEST_TIMEOUT).wait().map_err(|e| e.to_string())?;
    match replies.recv() {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => Err(e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_else(|_| "an unreadable error".into())),
        },
        Err(_) => Err("no bridge answered".into()),
    }
}

/// Other hosts' clients → this host's servers: the bridge asks them as a client.
fn requests_in(graph: &Graph, host: &str, session: &zenoh::Session, stop: &AtomicBool) -> anyhow::Result<()> {
    let ports = Ports::new(&graph.name, &format!("bridge-{host}-answer"))?;
    let patience = Duration::from_secs(30);
    let (tx, rx) = crossbeam_channel::bounded::<(usize, zenoh::query::Query)>(16);
    let mut ends = Vec::new();
    for (service, space) in rpc_services_of(graph) {
        if server_host(graph, &service, &space) != Some(host) {
            continue;
        }
        let client = ports.client(&ports.open_service(&service, &space, patience)?)?;
        let key = rpc_key(graph, &service, &space);
        let (tx, k) = (tx.clone(), ends.len());
        let queryable = session
            .declare_queryable(key.clone())
            .callback(move |q| {
                let _ = tx.send((k, q));
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("a zenoh queryable on {key}: {e}"))?;
        ends.push((client, queryable));
    }
    while !stop.load(Ordering::Relaxed) {
        let Ok((k, query)) = rx.recv_timeout(Duration::from_millis(100)) else { continue };
        let client = &ends[k].0;
        let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let answer = match Header::from_wire(&bytes) {
            None => Err(format!("a request of {} bytes is not a message", bytes.len())),
            Some(header) => client.call_forwarded(&header, &bytes[Header::WIRE_LEN..], REQUEST_TIMEOUT).map_err(|e| format!("{e:#}")).map(|reply| {
                let mut wire = reply.user_header().to_wire().to_vec();
                wire.extend_from_slice(reply.payload());
                wire
            }),
        };
        let sent = match answer {
            Ok(wire) => query.reply(query.key_expr().clone(), wire).wait(),
            Err(why) => query.reply_err(why).wait(),
        };
        if let Err(e) = sent {
            eprintln!("[bridge {host}] could not answer a request from another host on {}: {e}", client.name);
        }
    }
    Ok(())
}

/// How often the bridge looks at its host's nodes and tells the controller about the others'.
const LIVENESS_EVERY: Duration = Duration::from_millis(100);

/// A liveliness token per node of the graph alive on this host; the other hosts' nodes on the
/// local `nodes/remote` stream.
fn liveness(graph: &Graph, host: &str, session: &zenoh::Session, stop: &AtomicBool) -> anyhow::Result<()> {
    let ports = Ports::new(&graph.name, &format!("bridge-{host}-alive"))?;
    let out = ports.outbox(&ports.open("nodes", "remote", Duration::from_secs(10))?, 4096)?;
    let prefix = format!("coin/{}/alive/", graph.name);
    let remote: Arc<Mutex<BTreeMap<String, String>>> = Arc::default();
    let seen = remote.clone();
    let (me, strip) = (host.to_string(), prefix.clone());
    let _watch = session
        .liveliness()
        .declare_subscriber(format!("{prefix}**"))
        .history(true)
        .callback(move |sample| {
            let Some((h, id)) = sample.key_expr().as_str().strip_prefix(&strip).and_then(|rest| rest.split_once('/')) else { return };
            if h == me {
                return;
            }
            let mut seen = seen.lock().expect("the remote nodes");
            match sample.kind() {
                zenoh::sample::SampleKind::Put => seen.insert(id.to_string(), h.to_string()),
                zenoh::sample::SampleKind::Delete => seen.remove(id),
            };
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("watching {prefix}**: {e}"))?;
    let ours = format!("{}/", graph.name);
    let mut tokens: BTreeMap<String, zenoh::liveliness::LivelinessToken> = BTreeMap::new();
    while !stop.load(Ordering::Relaxed) {
        let alive: BTreeSet<String> =
            coin_runtime::transport::alive_nodes().into_iter().filter(|(_, name)| name.starts_with(&ours)).map(|(id, _)| id).collect();
        tokens.retain(|id, _| alive.contains(id));
        for id in alive {
            if let std::collections::btree_map::Entry::Vacant(slot) = tokens.entry(id) {
                let key = format!("{prefix}{host}/{}", slot.key());
                let token = session.liveliness().declare_token(key.clone()).wait().map_err(|e| anyhow::anyhow!("a liveliness token {key}: {e}"))?;
                slot.insert(token);
            }
        }
        let text: String = remote.lock().expect("the remote nodes").keys().map(|id| format!("{id}\n")).collect();
        let h = Header::text(Kind::RemoteNodes, ports.graph, ports.sender, 0, text.len());
        out.send(h, |w| w.data_u8_mut().copy_from_slice(text.as_bytes()))?;
        std::thread::sleep(LIVENESS_EVERY);
    }
    Ok(())
}

/// Checks that `host` is one of `graph`'s hosts.
pub fn check_host(graph: &Graph, host: &str) -> anyhow::Result<()> {
    if graph.hosts.is_empty() {
        bail!("graph '{}' lists no [[host]]: it runs on one host and needs no bridge", graph.name);
    }
    if !graph.hosts.iter().any(|h| h.name == host) {
        bail!("host '{host}' is not in graph '{}'; its hosts are {:?}", graph.name, graph.hosts.iter().map(|h| &h.name).collect::<Vec<_>>());
    }
    Ok(())
}
