//! `coin watch`: a live web view of a running graph (see `coin_watch`).

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;
use coin_watch::{WatchOptions, bind, run};

use crate::UsageError;

/// Where `coin watch` listens unless told otherwise.
pub const DEFAULT_PORT: u16 = 8340;

#[derive(Args)]
pub struct WatchArgs {
    /// The graph id to watch (`coin launch --graph`); the watcher waits for it to be launched,
    /// and attaches to every launch of it.
    #[arg(long, default_value = "coin")]
    graph: String,
    /// Where to serve the page; loopback unless you choose otherwise.
    #[arg(long, default_value_t = SocketAddr::from(([127, 0, 0, 1], DEFAULT_PORT)))]
    bind: SocketAddr,
    /// A training run whose curves to show too (repeatable); the graph's own run and the runs
    /// of `coin plug train` against it are shown anyway.
    #[arg(long = "run", value_name = "RUN")]
    runs: Vec<PathBuf>,
}

pub fn run_watch(a: WatchArgs) -> anyhow::Result<()> {
    // Below the graph's processes, on every thread (the threads it starts inherit it).
    // SAFETY: setpriority has no memory-safety preconditions.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
    coin_runtime::graph::check_id(&a.graph).map_err(|e| UsageError(format!("--graph: {e}")))?;
    if !a.bind.ip().is_loopback() {
        eprintln!("note: serving on {}, beyond this machine: the page is read-only, but shows the graph's run folders to whoever reaches it", a.bind);
    }
    let listener = bind(a.bind).map_err(|e| UsageError(format!("--bind: {e:#}")))?;
    let stop = crate::stop_on_ctrl_c();
    crate::stop_on_signal(libc::SIGTERM, stop.clone())?;
    let opts = WatchOptions { graph: a.graph.clone(), bind: a.bind, runs: a.runs };
    run(&opts, listener, &stop, |addr| {
        // The first line on stdout, which `coin launch --watch` waits for.
        println!("{}{addr}/", coin_watch::URL_PREFIX);
        eprintln!("watching graph '{}' at http://{addr}/ (Ctrl-C ends it)", a.graph);
    })
}

/// A `coin watch` started beside a launch (`coin launch --watch`), ended with it.
pub struct Watcher {
    child: std::process::Child,
    pub url: String,
}

impl Watcher {
    /// Starts `coin watch --graph GRAPH` on loopback port `port` and waits until it serves.
    pub fn start(graph: &str, port: u16) -> anyhow::Result<Watcher> {
        use std::io::{BufRead, Read};
        use std::os::unix::process::CommandExt;
        let mut c = std::process::Command::new(std::env::current_exe()?);
        c.args(["watch", "--graph", graph, "--bind", &format!("127.0.0.1:{port}")]);
        c.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
        // Its own process group, so a terminal's Ctrl-C reaches only the launcher; SIGTERM
        // when the launcher dies.
        c.process_group(0);
        // SAFETY: prctl is async-signal-safe; this runs in the child between fork and exec.
        unsafe {
            c.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut child = c.spawn()?;
        let stdout = child.stdout.take().expect("piped");
        let mut line = String::new();
        let _ = std::io::BufReader::new(stdout).read_line(&mut line);
        let Some(addr) = line.trim().strip_prefix(coin_watch::URL_PREFIX) else {
            let mut why = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = e.read_to_string(&mut why);
            }
            let _ = child.wait();
            let why = why.trim().strip_prefix("error: ").unwrap_or(why.trim()).to_string();
            return Err(UsageError(format!("--watch {port}: the watcher did not start: {why}")).into());
        };
        // What it says from now on (only its errors) goes where the launch's own messages go.
        if let Some(err) = child.stderr.take() {
            std::thread::spawn(move || {
                // Its greeting repeats the launch's own line.
                for line in std::io::BufReader::new(err).lines().map_while(Result::ok).filter(|l| !l.starts_with("watching graph")) {
                    eprintln!("[watch] {line}");
                }
            });
        }
        Ok(Watcher { url: format!("http://{addr}"), child })
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        // SAFETY: kill only signals our own child.
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let _ = self.child.wait();
    }
}
