//! Load: the process graph of every observation and action space driven for 25 s
//! at 256 environments (`coin-bench soak` runs it for 10 minutes and finds the largest count
//! the machine sustains). No message may be lost, no process's resident memory may keep
//! growing once it has warmed up, and the step latency percentiles must be there and ordered.

use coin_runtime::launcher::{MemorySample, memory_growth};
use coin_testkit::{assert_graph_gone, coin, every_space, graph_name, tiny_run};

#[test]
fn under_sustained_load_no_message_is_lost_and_no_process_grows() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("soak");
    let stats_path = dir.path().join("stats.json");
    let out = coin()
        .args(["launch", "--graph", &graph, "--combos", &every_space(), "--episodes", "100000", "--envs", "256", "--for", "25"])
        .arg("--run")
        .arg(tiny_run())
        .arg("--stats")
        .arg(&stats_path)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    assert_eq!(s["complete"], false, "the time limit stops it: {s}");
    assert!(s["steps"].as_u64().unwrap() > 10_000, "{}", s["steps"]);
    assert_eq!(s["restarts"], serde_json::json!({}), "{log}");
    assert_eq!(s["rejected"], 0);

    let messages = s["messages"].as_object().unwrap();
    // The launcher, the env worker, 6 perception processes, the controller, 5 action heads.
    assert_eq!(messages.len(), 14, "{messages:?}");
    for (process, m) in messages {
        assert!(m["received"].as_u64().unwrap() > 0, "{process} received nothing");
        assert_eq!(m["lost"], 0, "{process} lost messages");
    }

    let l = &s["latency_us"];
    let p = |k: &str| l[k].as_u64().unwrap();
    assert!(0 < p("p50") && p("p50") <= p("p90") && p("p90") <= p("p99") && p("p99") <= p("max"), "{l}");

    let samples: Vec<MemorySample> = serde_json::from_value(s["memory"].clone()).unwrap();
    assert!(samples.len() >= 10, "{} memory samples", samples.len());
    let growth = memory_growth(&samples);
    eprintln!("soak: {} steps/s, latency {l}, memory growth {}", s["steps_per_s"], serde_json::to_string(&growth).unwrap());
    assert_eq!(growth.len(), 14, "every process's memory was read: {growth:?}");
    for (process, g) in &growth {
        // Flat: what an allocator settles by, not a leak (a leak of one row per step would be
        // hundreds of MiB here). An image module first meeting the largest batch after the
        // warm-up point allocates its f32 input then (256 × 3 × 64 × 64 × 4 B = 12 MiB; seen
        // once, side_view +11.6 MiB, when the other graph tests loaded the machine).
        let allowed = (g.warm_kib / 10).max(16 * 1024) as i64;
        assert!(g.growth_kib <= allowed, "{process} grew from {} to {} KiB after warming up", g.warm_kib, g.end_kib);
    }
    assert_graph_gone(&graph);
}
