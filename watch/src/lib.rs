//! `coin watch`: a live web view of a running graph. One thread reads the graph's streams of
//! state ([`reader`]) into a [`model::Model`]; an HTTP server on another ([`server`]) shows it
//! as a page, a JSON API and server-sent events, and draws the live episodes ([`frames`]).
//!
//! It only reads streams of state, with subscribers no sender wakes, so nothing in the graph
//! ever waits for it: killed or stopped, it costs the graph nothing. It outlives the graph's
//! launches, and attaches to each new launch of the same graph id.

pub mod frames;
pub mod model;
pub mod reader;
pub mod server;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;

/// What `coin watch` prints first on its standard output, followed by its address.
pub const URL_PREFIX: &str = "watching at http://";

pub struct WatchOptions {
    /// The graph id (`coin launch --graph`).
    pub graph: String,
    pub bind: SocketAddr,
    /// Training runs whose curves to show besides the graph's own.
    pub runs: Vec<PathBuf>,
}

/// Binds `addr`, saying plainly why it cannot be.
pub fn bind(addr: SocketAddr) -> anyhow::Result<std::net::TcpListener> {
    std::net::TcpListener::bind(addr).map_err(|e| match e.kind() {
        std::io::ErrorKind::AddrInUse => anyhow::anyhow!("{addr} is busy: another program listens there; choose another with --bind (port 0 picks a free one)"),
        std::io::ErrorKind::AddrNotAvailable => anyhow::anyhow!("{addr} is not an address of this machine; choose another with --bind"),
        std::io::ErrorKind::PermissionDenied => anyhow::anyhow!("{addr}: binding a port below 1024 needs privileges; choose another with --bind"),
        _ => anyhow::anyhow!("binding {addr}: {e}"),
    })
}

/// Watches graph `opts.graph` on `listener` until `stop`; `on_ready` is told the address served.
pub fn run(opts: &WatchOptions, listener: std::net::TcpListener, stop: &AtomicBool, on_ready: impl FnOnce(SocketAddr)) -> anyhow::Result<()> {
    coin_runtime::graph::check_id(&opts.graph).map_err(|e| anyhow::anyhow!("--graph: {e}"))?;
    let addr = listener.local_addr()?;
    listener.set_nonblocking(true)?;
    let model = Arc::new(Mutex::new(model::Model::new(&opts.graph, &opts.runs)));
    let (tick, _) = tokio::sync::watch::channel(server::Tick::default());
    let shared = Arc::new(server::Shared { graph: opts.graph.clone(), model: model.clone(), frames: Mutex::new(frames::Frames::new()), tick });
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let (shared, done, graph) = (shared.clone(), done.clone(), opts.graph.clone());
        std::thread::Builder::new().name("watch-reader".into()).spawn(move || -> anyhow::Result<()> {
            let ports = coin_runtime::transport::Ports::new(&graph, &format!("watch-{}", std::process::id()))?;
            reader::run(&ports, &shared.model, &done, &|| shared.publish());
            Ok(())
        })?
    };
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().context("the watcher's event loop")?;
    let served = runtime.block_on(async {
        let listener = tokio::net::TcpListener::from_std(listener)?;
        on_ready(addr);
        let server = std::pin::pin!(axum::serve(listener, server::router(shared.clone())).into_future());
        let stopped = std::pin::pin!(async {
            while !stop.load(Ordering::Relaxed) && !reader.is_finished() {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        });
        match futures_util::future::select(server, stopped).await {
            futures_util::future::Either::Left((r, _)) => r.context("serving"),
            futures_util::future::Either::Right(_) => Ok(()),
        }
    });
    done.store(true, Ordering::Relaxed);
    // Open event streams end with the runtime.
    drop(runtime);
    let read = reader.join().map_err(|_| anyhow::anyhow!("the watcher's reader panicked"))?;
    served.and(read)
}
