//! One graph across two hosts, the hosts made on this machine: two network namespaces joined by
//! a veth pair (addresses in 10.231.0.0/16, which exist only inside them), each with its own
//! mount namespace holding a private tmpfs on `/dev/shm` and `/tmp`, so the hosts share no
//! memory and talk only over the link. Processes enter them with `nsenter` on the persisted
//! namespace files. Needs root (CI runs as root); elsewhere each test says it is skipped. The
//! namespaces are removed at the end of each test, pass or fail.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use coin_tests::{coin, coin_binary};

/// Two hosts, `a` and `b`, for one test.
struct TwoHosts {
    /// Namespace and interface names start with it (`coin<tag>a`, ...).
    tag: String,
    /// Where the mount namespaces are persisted.
    dir: PathBuf,
    subnet: u8,
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn sh(script: &str) -> Output {
    run(Command::new("sh").args(["-c", script]))
}

impl TwoHosts {
    /// Makes the hosts; `None` (and a line saying why) where this machine cannot.
    fn new(test: &str, subnet: u8) -> Option<TwoHosts> {
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("skipped {test}: making network namespaces needs root (CI runs as root)");
            return None;
        }
        for tool in ["ip", "unshare", "nsenter", "mount"] {
            if Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().map_or(true, |o| !o.status.success()) {
                eprintln!("skipped {test}: `{tool}` is not installed");
                return None;
            }
        }
        let tag = format!("{}{subnet}", std::process::id() % 10_000);
        let dir = PathBuf::from(format!("/run/coin-hosts-{tag}"));
        let hosts = TwoHosts { tag, dir, subnet };
        let (d, t, s) = (hosts.dir.display(), &hosts.tag, subnet);
        // The folder holding the namespace files must not propagate mounts.
        sh(&format!("mkdir -p {d} && mount --bind {d} {d} && mount --make-private {d}"));
        for h in ["a", "b"] {
            sh(&format!(
                "ip netns add coin{t}{h} && touch {d}/{h}.mnt && \
                 unshare --mount={d}/{h}.mnt --propagation private sh -c 'mount -t tmpfs tmpfs /dev/shm && mount -t tmpfs tmpfs /tmp'"
            ));
        }
        sh(&format!(
            "ip link add cv{t}a type veth peer name cv{t}b && ip link set cv{t}a netns coin{t}a && ip link set cv{t}b netns coin{t}b && \
             ip -n coin{t}a addr add 10.231.{s}.1/30 dev cv{t}a && ip -n coin{t}b addr add 10.231.{s}.2/30 dev cv{t}b && \
             ip -n coin{t}a link set lo up && ip -n coin{t}b link set lo up && ip -n coin{t}a link set cv{t}a up && ip -n coin{t}b link set cv{t}b up"
        ));
        Some(hosts)
    }

    fn endpoint(&self, host: &str) -> String {
        format!("tcp/10.231.{}.{}:7447", self.subnet, if host == "a" { 1 } else { 2 })
    }

    /// `program args..` to run on `host`.
    fn on(&self, host: &str, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.arg(format!("--net=/run/netns/coin{}{host}", self.tag)).arg(format!("--mount={}/{host}.mnt", self.dir.display())).arg("--").arg(program);
        c
    }

    /// What `host`'s `/dev/shm` and iceoryx2 folders hold: the files iceoryx2 keeps for every
    /// user of it (its global management file, its empty folders) left out.
    fn leftovers(&self, host: &str) -> Vec<String> {
        let out = run(self.on(host, Path::new("sh")).args(["-c", "ls -A /dev/shm; find /tmp/iceoryx2 -mindepth 2 2>/dev/null"]));
        String::from_utf8_lossy(&out.stdout).lines().filter(|l| !l.ends_with("global_mgmt")).map(str::to_string).collect()
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        let (d, t) = (self.dir.display(), &self.tag);
        // Whatever still runs in them first, then the namespaces, the mounts and the folder.
        let _ = Command::new("sh")
            .args([
                "-c",
                &format!(
                    "for h in a b; do ip netns pids coin{t}$h 2>/dev/null | xargs -r kill -9; ip netns del coin{t}$h 2>/dev/null; \
                     umount {d}/$h.mnt 2>/dev/null; done; umount {d} 2>/dev/null; rm -rf {d}"
                ),
            ])
            .status();
    }
}

/// Waits for `child` up to `limit`; kills it past that.
fn wait(child: &mut Child, limit: Duration, what: &str) -> std::process::ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A small GoTo agent in a folder both hosts see (`/tmp` is each host's own), made once.
fn agent() -> &'static Path {
    static RUN: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("scaleout-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        run(coin().args(["data", "gen", "--combos", "grid:cardinals:go_to", "--episodes", "300", "--out"]).arg(dir.join("data")));
        run(coin().args(["train", "--combos", "grid:cardinals:go_to", "--preset", "tiny", "--epochs", "10", "--data"]).arg(dir.join("data")).arg("--out").arg(dir.join("run")));
        dir.join("run")
    })
}

const EPISODES: usize = 24;

fn graph_file(hosts: &TwoHosts, graph: &str, dir: &Path) -> PathBuf {
    let text = format!(
        "graph = \"{graph}\"\nrun = \"{}\"\ncombos = \"grid:cardinals:go_to\"\nepisodes = {EPISODES}\nenvs = 8\n\n\
         [[host]]\nname = \"a\"\nendpoint = \"{}\"\n[[host]]\nname = \"b\"\nendpoint = \"{}\"\n\n\
         [[process]]\nname = \"perception-grid\"\nrole = \"perception\"\nspace = \"grid\"\nhost = \"b\"\n",
        agent().display(),
        hosts.endpoint("a"),
        hosts.endpoint("b")
    );
    let path = dir.join(format!("{graph}.toml"));
    std::fs::write(&path, text).expect("the graph file");
    path
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn a_perception_module_on_another_host_plays_exactly_the_episodes_of_one_host_and_of_coin_eval() {
    let Some(hosts) = TwoHosts::new("T1", 1) else { return };
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("scaleout-t1-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a folder");
    let graph = graph_file(&hosts, "t1", &dir);
    let mut b = hosts.on("b", &coin_binary()).args(["host", "--join", &hosts.endpoint("a"), "--patience", "60"]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().expect("coin host");
    let across = dir.join("across.jsonl");
    let stats = dir.join("stats.json");
    let mut a = hosts
        .on("a", &coin_binary())
        .arg("launch")
        .arg(&graph)
        .arg("--episodes-out")
        .arg(&across)
        .arg("--stats")
        .arg(&stats)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("coin launch");
    let launched = wait(&mut a, Duration::from_secs(120), "the launch");
    let joined = wait(&mut b, Duration::from_secs(30), "coin host");
    let log = |c: &mut Child| {
        let mut s = String::new();
        std::io::Read::read_to_string(c.stderr.as_mut().expect("stderr"), &mut s).expect("a log");
        s
    };
    let (a_log, b_log) = (log(&mut a), log(&mut b));
    assert!(launched.success(), "the launch failed ({launched}):\n{a_log}\nhost b:\n{b_log}");
    assert!(joined.success(), "coin host failed ({joined}):\n{b_log}");
    assert!(b_log.contains("plugged the grid module"), "the module ran on host b:\n{b_log}");

    let one_host = dir.join("one-host.jsonl");
    let local = dir.join("local.toml");
    std::fs::write(&local, read(&graph).split("[[host]]").next().unwrap().replace("\"t1\"", "\"t1local\"")).expect("a graph file");
    run(coin().arg("launch").arg(&local).arg("--episodes-out").arg(&one_host));
    let eval = dir.join("eval.jsonl");
    run(coin().arg("eval").arg("--run").arg(agent()).args(["--combos", "grid:cardinals:go_to", "--episodes", &EPISODES.to_string(), "--episodes-out"]).arg(&eval));
    let episodes = read(&across);
    assert_eq!(episodes.lines().count(), EPISODES);
    // Played, not just ended: the agent completes GoTo episodes.
    assert!(episodes.contains("\"success\":true"), "no episode succeeded:\n{episodes}");
    assert_eq!(episodes, read(&one_host), "two hosts and one play the same episodes");
    assert_eq!(episodes, read(&eval), "and coin eval's");
    let stats: serde_json::Value = serde_json::from_str(&read(&stats)).expect("the stats");
    let lost: u64 = stats["messages"].as_object().expect("messages by process").values().map(|m| m["lost"].as_u64().expect("lost")).sum();
    assert_eq!(lost, 0, "no message lost: {}", stats["messages"]);
    assert!(stats["messages"]["perception:grid"]["received"].as_u64().is_some_and(|n| n > 0), "host b's process reported: {}", stats["messages"]);
    for h in ["a", "b"] {
        assert_eq!(hosts.leftovers(h), Vec::<String>::new(), "nothing of the graph is left on host {h}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
