//! `coin watch` against real graphs, over HTTP: its snapshot agrees with what the launch
//! reports, its event stream and frames are live, bad requests and bad options get a sentence
//! naming the value; and the graph does not notice it: stopped or killed mid-run, the graph
//! still plays exactly the in-process evaluator's episodes. It outlives a launch, shows a
//! killed launcher as gone, and attaches to the next launch of the same id. The page in a real
//! browser is `watch_browser.rs`.

use std::net::SocketAddr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use coin_testkit::http::{Watcher, events, get, request, spawn_watcher};
use coin_testkit::{TRAINED, assert_graph_gone, coin, eval_episodes, graph_name, signal, spawn_logged, tiny_run};
use serde_json::Value;

fn launch(graph: &str, episodes: usize, out: &Path) -> Command {
    let mut c = coin();
    c.args(["launch", "--graph", graph, "--combos", TRAINED, "--episodes", &episodes.to_string(), "--envs", "16", "--run"]).arg(tiny_run());
    c.arg("--json").arg(out.join("report.json")).arg("--stats").arg(out.join("stats.json")).arg("--episodes-out").arg(out.join("episodes.jsonl"));
    c
}

fn watcher(graph: &str) -> Watcher {
    spawn_watcher(coin().args(["watch", "--graph", graph]))
}

fn snapshot(addr: SocketAddr) -> Value {
    let a = get(addr, "/api/snapshot").unwrap();
    assert_eq!(a.status, 200, "{}", a.text());
    assert_eq!(a.header("content-type"), Some("application/json"));
    a.json()
}

/// Asks for snapshots every 100 ms until `ok` holds, for at most `patience`.
fn snapshot_until(addr: SocketAddr, patience: Duration, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + patience;
    loop {
        let s = snapshot(addr);
        if ok(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "{what} not within {patience:?}; the last snapshot: {s}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_watcher_shows_a_live_graph_as_the_launch_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("watch");
    let w = watcher(&graph);
    let addr = w.addr;
    assert_eq!(snapshot(addr)["phase"], "waiting", "no graph yet");
    // Long enough (about 10 s here) that the live checks below run while it plays.
    let episodes = 3000;
    let (mut launched, _log) = spawn_logged(&mut launch(&graph, episodes, dir.path()));

    // Live: every process ready, every trained space served, steps going.
    let s = snapshot_until(addr, Duration::from_secs(120), "a running graph with steps", |s| {
        s["phase"] == "running" && s["progress"]["steps"].as_u64().unwrap_or(0) > 0 && s["live"].as_array().is_some_and(|l| l.len() == 3)
    });
    let states: Vec<&str> = s["processes"].as_array().unwrap().iter().map(|p| p["state"].as_str().unwrap()).collect();
    assert_eq!(states, ["ready"; 6], "{s}");
    let served: Vec<&str> = s["served"].as_array().unwrap().iter().filter(|r| !r["sender"].is_null()).map(|r| r["space"].as_str().unwrap()).collect();
    assert_eq!(served, ["text", "list", "grid"], "{s}");
    assert_eq!(s["streams"].as_array().unwrap().len(), 8, "obs and emb of each observation space, actemb and action of cardinals: {s}");
    let plugged = s["events"].as_array().unwrap().iter().filter(|e| e["what"] == "plugged").count();
    assert_eq!(plugged, 3, "{s}");
    // Server-sent events: the whole snapshot first, then ticks with the steps going up.
    let mut steps = Vec::new();
    let got = events(addr, "/events", Duration::from_secs(30), |e| {
        let v: Value = serde_json::from_str(&e.data).unwrap();
        if let Some(n) = v["progress"]["steps"].as_u64() {
            steps.push(n);
        }
        steps.len() >= 3 && steps.windows(2).any(|w| w[1] > w[0])
    })
    .unwrap();
    assert_eq!(got[0].event, "snapshot", "{:?}", got[0]);
    assert!(got[0].data.contains("\"runs\""), "the first event has the curves");
    assert!(got[1..].iter().all(|e| e.event == "tick" || e.event == "runs"), "{got:?}");
    assert!(steps.windows(2).all(|w| w[1] >= w[0]), "steps only go up: {steps:?}");

    // A frame of each live episode, while they are live.
    for live in s["live"].as_array().unwrap() {
        for which in ["world", "agent"] {
            let a = get(addr, live[which].as_str().unwrap()).unwrap();
            assert_eq!((a.status, a.header("content-type")), (200, Some("image/png")), "{}", a.text());
            let png = tiny_skia::Pixmap::decode_png(&a.body).expect("a PNG");
            assert!(png.width() >= 64 && png.height() >= 64, "{which} of {live}: {}x{}", png.width(), png.height());
        }
    }
    // Bad requests: a 4xx and a sentence naming the value.
    let refused = |method: &str, path: &str, status: u16, names: &str| {
        let a = request(addr, method, path).unwrap();
        assert_eq!(a.status, status, "{method} {path}: {}", a.text());
        assert!(a.text().contains(names), "{method} {path}: {}", a.text());
    };
    refused("GET", "/no/such/page", 404, "'/no/such/page'");
    refused("GET", "/frame/ascii_art/world.png", 400, "'ascii_art'");
    refused("GET", "/frame/grid/photo.png", 404, "'photo.png'");
    refused("GET", "/frame/top_view/world.png", 404, "top_view");
    refused("GET", "/api/snapshot?graph=another", 404, "'another'");
    refused("GET", "/api/snapshot?colour=red", 400, "'colour'");
    refused("POST", "/api/snapshot", 405, "read-only");
    refused("DELETE", "/events", 405, "read-only");

    // The end: the watcher's figures are the launch's own.
    let status = launched.wait().unwrap();
    assert!(status.success(), "{status}");
    let s = snapshot_until(addr, Duration::from_secs(10), "the graph's end", |s| s["phase"] == "ended");
    let stats = read(&dir.path().join("stats.json"));
    assert_eq!(s["progress"]["steps"], stats["steps"], "{s}");
    assert_eq!(s["progress"]["finished"], stats["episodes_finished"], "{s}");
    let report = read(&dir.path().join("report.json"));
    for (c, r) in s["combos"].as_array().unwrap().iter().zip(report["combos"].as_array().unwrap()) {
        assert_eq!(c["combo"], r["combo"]);
        assert_eq!(c["seen"], r["seen"]);
        assert_eq!(c["finished"], episodes);
        let completion = c["succeeded"].as_f64().unwrap() / episodes as f64;
        assert!((completion - r["completion"].as_f64().unwrap()).abs() < 1e-9, "{c} against {r}");
    }
    // The graph's run is trained: its curves are there, as steps.jsonl and run.json have them.
    let run = s["launch"]["run"].as_str().unwrap().to_string();
    let full = snapshot(addr);
    let curve = full["runs"].as_array().unwrap().iter().find(|r| r["run"] == run.as_str()).unwrap_or_else(|| panic!("no curves of {run}: {full}"));
    assert!(!curve["steps"].as_array().unwrap().is_empty() && !curve["epochs"].as_array().unwrap().is_empty(), "{curve}");
    assert!(w.stop(), "the watcher ends cleanly on SIGTERM");
    assert_graph_gone(&graph);
}

#[test]
fn a_stopped_then_killed_watcher_changes_no_episode_and_a_watcher_outlives_launches() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("watchkill");
    let w1 = watcher(&graph);
    let addr1 = w1.addr;

    // A launcher killed mid-run: the watcher says it is gone.
    let first = tempfile::tempdir().unwrap();
    let (mut killed, mut log) = spawn_logged(&mut launch(&graph, 5000, first.path()));
    log.wait_for("plugged the grid module", Duration::from_secs(120));
    snapshot_until(addr1, Duration::from_secs(30), "the first launch running", |s| s["phase"] == "running" && s["launches"] == 1);
    signal(killed.id(), "KILL");
    let _ = killed.wait();
    snapshot_until(addr1, Duration::from_secs(10), "the killed launcher shown as gone", |s| s["phase"] == "gone");

    // The next launch of the same id: the same watcher attaches; a second one is stopped,
    // then killed, while it streams to a client.
    // Enough episodes (about 4 s here) that the watcher is stopped and killed mid-run.
    let episodes = 1000;
    let expected = eval_episodes(TRAINED, episodes, &dir.path().join("eval.jsonl"));
    let mut w2 = watcher(&graph);
    let addr2 = w2.addr;
    let mut launched = launch(&graph, episodes, dir.path()).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    snapshot_until(addr1, Duration::from_secs(120), "the second launch", |s| s["launches"] == 2);
    let client = std::thread::spawn(move || events(addr2, "/events", Duration::from_secs(60), |e| e.event == "tick"));
    std::thread::sleep(Duration::from_millis(300));
    signal(w2.child.id(), "STOP");
    std::thread::sleep(Duration::from_secs(2));
    signal(w2.child.id(), "KILL");
    let _ = w2.child.wait();
    let _ = client.join();
    let status = launched.wait().unwrap();
    assert!(status.success(), "{status}");
    let got = std::fs::read_to_string(dir.path().join("episodes.jsonl")).unwrap();
    assert_eq!(got, expected, "the graph played other episodes with a watcher stopped and killed");
    let s = snapshot_until(addr1, Duration::from_secs(10), "the second launch's end", |s| s["phase"] == "ended");
    assert_eq!(s["launches"], 2, "{s}");
    assert!(w1.stop());
    // What the killed launcher and watcher left is removed by the next launcher of the id.
    assert_graph_gone(&graph);
}

#[test]
fn a_busy_port_and_a_bad_graph_id_are_refused_by_name() {
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = held.local_addr().unwrap();
    let out = coin().args(["watch", "--graph", "fine", "--bind", &port.to_string()]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("{port} is busy")), "{err}");
    let out = coin().args(["watch", "--graph", "no such/graph", "--bind", "127.0.0.1:0"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("'no such/graph'"), "{err}");
    // `coin launch --watch` on a busy port fails before it starts anything.
    let out = coin()
        .args(["launch", "--graph", "fine", "--combos", TRAINED, "--episodes", "1", "--run"])
        .arg(tiny_run())
        .args(["--watch", &port.port().to_string()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("--watch {}", port.port())) && err.contains("is busy"), "{err}");
    assert_graph_gone("fine");
}
