//! What COIN's end-to-end tests and benchmarks share, and no product crate depends on: the
//! real `coin` binary ([`coin_binary`]), the `tiny` agent trained once per build of it
//! ([`tiny_run`]), helpers to watch and stop the processes a test starts, two hosts made of
//! network namespaces ([`twohosts`]), HTTP for `coin watch` ([`http`]) and a headless browser
//! ([`browser`]).

pub mod browser;
pub mod http;
pub mod twohosts;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant, UNIX_EPOCH};

use anyhow::Context;

/// The `coin` binary that cargo built beside the running test or benchmark binary
/// (`target/<profile>/coin`, the running one being in `target/<profile>` or its `deps/`).
pub fn find_coin_binary() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("this program's path")?;
    let dir = exe.parent().context("no folder around this program")?;
    let profile = if dir.ends_with("deps") { dir.parent().context("target/<profile>")? } else { dir };
    let bin = profile.join("coin");
    anyhow::ensure!(bin.exists(), "{} is missing: build it first with `cargo build --release`", bin.display());
    Ok(bin)
}

/// [`find_coin_binary`], for tests: a missing binary fails the test.
pub fn coin_binary() -> PathBuf {
    find_coin_binary().unwrap_or_else(|e| panic!("{e:#}"))
}

pub fn coin() -> Command {
    Command::new(coin_binary())
}

/// Sends `signal` (e.g. "INT", "KILL") to a process.
pub fn signal(pid: u32, signal: &str) {
    let status = Command::new("kill").arg(format!("-{signal}")).arg(pid.to_string()).status().expect("kill runs");
    assert!(status.success(), "kill -{signal} {pid}");
}

/// The GoTo combinations [`tiny_run`] learned well.
pub const TRAINED: &str = "grid:cardinals:go_to,text:cardinals:go_to,list:cardinals:go_to";

/// [`coin_env::spaces::every_space_pair`] as a spec.
pub fn every_space() -> String {
    coin_env::spaces::format_spec(&coin_env::spaces::every_space_pair())
}

/// A `tiny` agent, the way a user extends one: trained on the [`TRAINED`] GoTo combinations
/// (it completes nearly all of their episodes, and its actions differ from episode to episode),
/// then given modules for every other space by a short run `--init` from it with the trained
/// modules frozen. Its folder also holds `goto` (the GoTo dataset), `goto-run` and `all`.
///
/// It is made once per build of the `coin` binary, not once per test binary: see [`made_once`].
pub fn tiny_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        made_once("tiny-run", |dir| {
            let p = |name: &str| dir.join(name);
            let ok = |c: &mut Command| {
                let out = c.output().expect("coin runs");
                assert!(out.status.success(), "{c:?}: {}", String::from_utf8_lossy(&out.stderr));
            };
            ok(coin().args(["data", "gen", "--combos", TRAINED, "--episodes", "300", "--out"]).arg(p("goto")));
            ok(coin().args(["train", "--combos", TRAINED, "--preset", "tiny", "--epochs", "10", "--data"]).arg(p("goto")).arg("--out").arg(p("goto-run")));
            ok(coin().args(["data", "gen", "--combos", &every_space(), "--episodes", "2", "--out"]).arg(p("all")));
            ok(coin()
                .args(["train", "--combos", &every_space(), "--preset", "tiny", "--epochs", "1"])
                .args(["--freeze", "controller,perception:grid,perception:text,perception:list,adapter:grid,adapter:text,adapter:list,action_head:cardinals"])
                .arg("--init")
                .arg(p("goto-run"))
                .arg("--data")
                .arg(p("all"))
                .arg("--out")
                .arg(p("run")));
        })
        .join("run")
    })
}

/// A `tiny` agent with the pointer and its loss (`configs/pointer.json`), made as [`tiny_run`]
/// is from its datasets: the [`TRAINED`] GoTo combinations (200 episodes each, 4 epochs), then
/// modules for every other space, trained with the rest frozen. Its pointer has learned to
/// point at the cell a GoTo names (Grid's slots are cells).
pub fn pointer_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let data = tiny_run().parent().expect("the tiny run's folder").to_path_buf();
        made_once("pointer-run", |dir| {
            let ok = |c: &mut Command| {
                let out = c.output().expect("coin runs");
                assert!(out.status.success(), "{c:?}: {}", String::from_utf8_lossy(&out.stderr));
            };
            let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/pointer.json");
            let train = |c: &mut Command| {
                c.args(["train", "--preset", "tiny", "--config"]).arg(&config);
            };
            let mut goto = coin();
            train(&mut goto);
            ok(goto.args(["--combos", TRAINED, "--episodes", "200", "--epochs", "4", "--data"]).arg(data.join("goto")).arg("--out").arg(dir.join("goto-run")));
            let mut all = coin();
            train(&mut all);
            ok(all
                .args(["--combos", &every_space(), "--epochs", "1"])
                .args(["--freeze", "controller,perception:grid,perception:text,perception:list,adapter:grid,adapter:text,adapter:list,action_head:cardinals"])
                .arg("--init")
                .arg(dir.join("goto-run"))
                .arg("--data")
                .arg(data.join("all"))
                .arg("--out")
                .arg(dir.join("run")));
        })
        .join("run")
    })
}

/// The folder `make` fills, made once per build of the `coin` binary and kept beside it
/// (`target/<profile>/testkit/NAME-KEY`, the key being the binary's size and modification
/// time): test binaries run one after another, and each would otherwise make it again. It is
/// made under a file lock (so test processes running at once make it once) in a scratch folder
/// that is renamed into place when complete (so an interrupted run leaves nothing half-made),
/// and what was made for an earlier binary is removed.
pub fn made_once(name: &str, make: impl FnOnce(&Path)) -> PathBuf {
    let bin = coin_binary();
    let meta = std::fs::metadata(&bin).expect("the coin binary's metadata");
    let modified = meta.modified().expect("a modification time").duration_since(UNIX_EPOCH).expect("after 1970").as_nanos();
    let root = bin.parent().expect("target/<profile>").join("testkit");
    std::fs::create_dir_all(&root).expect("target/<profile>/testkit");
    let lock = std::fs::File::create(root.join(format!("{name}.lock"))).expect("the lock file");
    // SAFETY: flock on a file this function holds open; the lock goes with the file.
    assert_eq!(unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX) }, 0, "locking {name}");
    let done = root.join(format!("{name}-{}-{modified}", meta.len()));
    if !done.exists() {
        for entry in std::fs::read_dir(&root).expect("target/<profile>/testkit").flatten() {
            let file = entry.file_name().to_string_lossy().into_owned();
            if file.starts_with(&format!("{name}-")) || file == format!("{name}.partial") {
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
        let partial = root.join(format!("{name}.partial"));
        std::fs::create_dir_all(&partial).expect("a scratch folder");
        make(&partial);
        std::fs::rename(&partial, &done).expect("moving the finished folder into place");
    }
    drop(lock);
    done
}

/// Processes whose command line names `--graph graph`: `(pid, command line)`.
pub fn graph_processes(graph: &str) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else { continue };
        let args: Vec<String> = raw.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        if args.windows(2).any(|w| w[0] == "--graph" && w[1] == graph) && args.iter().any(|a| a == "serve") {
            // A zombie is gone but for its entry; it does not count as left running.
            let state = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
            if state.rsplit(')').next().is_some_and(|s| s.trim_start().starts_with('Z')) {
                continue;
            }
            found.push((pid, args.join(" ")));
        }
    }
    found
}

/// The pid of the graph's process whose command line holds every one of `words`.
pub fn graph_process(graph: &str, words: &[&str]) -> Option<u32> {
    graph_processes(graph).into_iter().find(|(_, cmd)| words.iter().all(|w| cmd.split(' ').any(|a| a == *w))).map(|(pid, _)| pid)
}

/// Asserts that nothing of `graph` is left: no process, no iceoryx2 service or node (alive
/// or dead), no scratch folder of its launcher.
pub fn assert_graph_gone(graph: &str) {
    let procs = graph_processes(graph);
    assert!(procs.is_empty(), "processes of graph {graph} left running: {procs:?}");
    let services = coin_runtime::launcher::services_of(graph);
    assert!(services.is_empty(), "iceoryx2 services of graph {graph} left: {services:?}");
    let nodes = coin_runtime::launcher::nodes_of(graph);
    assert!(nodes.is_empty(), "iceoryx2 nodes of graph {graph} left: {nodes:?}");
    let scratch = coin_runtime::launcher::scratch_dirs(graph);
    assert!(scratch.is_empty(), "scratch folders of graph {graph} left: {scratch:?}");
}

/// A graph id unique to this test and run.
pub fn graph_name(test: &str) -> String {
    format!("t-{test}-{}", std::process::id())
}

/// Reads the child's stderr on a thread; `wait_for` blocks until a line holds `text`.
pub struct Log {
    lines: std::sync::mpsc::Receiver<String>,
    seen: Vec<String>,
}

/// Starts `c` with its stderr read by a [`Log`].
pub fn spawn_logged(c: &mut Command) -> (Child, Log) {
    let mut child = c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let log = Log::of(&mut child);
    (child, log)
}

impl Log {
    pub fn of(child: &mut Child) -> Log {
        let (tx, lines) = std::sync::mpsc::channel();
        let err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Log { lines, seen: Vec::new() }
    }

    /// Waits for a line holding `text`, among those seen so far or to come.
    pub fn wait_for(&mut self, text: &str, patience: Duration) {
        self.wait_from(0, text, patience);
    }

    /// Where the log is now, for [`Log::wait_since`].
    pub fn mark(&self) -> usize {
        self.seen.len()
    }

    /// Waits for a line holding `text` that came after `mark`.
    pub fn wait_since(&mut self, mark: usize, text: &str, patience: Duration) {
        self.wait_from(mark, text, patience);
    }

    fn wait_from(&mut self, from: usize, text: &str, patience: Duration) {
        let deadline = Instant::now() + patience;
        while !self.seen[from..].iter().any(|l| l.contains(text)) {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => self.seen.push(l),
                Err(_) => panic!("no line with '{text}' within {patience:?}; the log so far:\n{}", self.seen.join("\n")),
            }
        }
    }

    pub fn rest(mut self) -> String {
        self.seen.extend(self.lines.iter());
        self.seen.join("\n")
    }
}

/// A child process killed when dropped, so a failing test leaves no graph running (the
/// launcher's children die with it).
pub struct KillOnDrop(pub Child);

impl std::ops::Deref for KillOnDrop {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl KillOnDrop {
    /// Waits for the process to end; fails the test if it runs past `patience` (a hang).
    pub fn wait_within(&mut self, patience: Duration) -> std::process::ExitStatus {
        let deadline = Instant::now() + patience;
        loop {
            if let Some(status) = self.0.try_wait().expect("waiting on the child") {
                return status;
            }
            assert!(Instant::now() < deadline, "process {} still running after {patience:?}: it hangs", self.0.id());
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The episodes `coin eval` plays with the [`tiny_run`] agent, one JSON line each.
pub fn eval_episodes(combos: &str, episodes: usize, out: &Path) -> String {
    eval_episodes_of(tiny_run(), combos, episodes, out)
}

/// The episodes `coin eval` plays with the agent of `run`, one JSON line each.
pub fn eval_episodes_of(run: &Path, combos: &str, episodes: usize, out: &Path) -> String {
    let status = coin()
        .args(["eval", "--combos", combos, "--episodes", &episodes.to_string()])
        .arg("--run")
        .arg(run)
        .arg("--episodes-out")
        .arg(out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    std::fs::read_to_string(out).unwrap()
}
