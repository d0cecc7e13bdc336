//! The process graph end to end, with the real `coin` binaries: it plays exactly the episodes
//! the in-process evaluator plays, across every observation and action space at once; it stops
//! cleanly at the end and on Ctrl-C; a killed module whose policy is never to restart it ends
//! the launch; malformed messages from a rogue process are refused while the graph keeps
//! going. Crashes and restarts are in `graph/crash.rs`, sustained load in `graph/soak.rs`,
//! hot-plug in `graph/hotplug.rs`. Every test ends by checking that nothing of its graph is left.

// In this test binary, so the agent every test needs is trained once (about 90 s).
#[path = "graph/crash.rs"]
mod crash;
#[path = "graph/hotplug.rs"]
mod hotplug;
#[path = "graph/soak.rs"]
mod soak;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use coin_testkit::{
    TRAINED, assert_graph_gone, coin, eval_episodes, eval_episodes_of, every_space, graph_name, graph_process, pointer_run, signal, spawn_logged, tiny_run,
};

fn launch(graph: &str, combos: &str, episodes: usize, envs: usize, episodes_out: &Path) -> Command {
    launch_run(tiny_run(), graph, combos, episodes, envs, episodes_out)
}

fn launch_run(run: &Path, graph: &str, combos: &str, episodes: usize, envs: usize, episodes_out: &Path) -> Command {
    let mut c = coin();
    c.args(["launch", "--graph", graph, "--combos", combos, "--episodes", &episodes.to_string(), "--envs", &envs.to_string()])
        .arg("--run")
        .arg(run)
        .arg("--episodes-out")
        .arg(episodes_out);
    c
}

/// The agent every test here plays with learned what it was trained on: the `tiny` preset's
/// GoTo recipe (300 episodes a combination, 10 epochs) completes 99 % of them here.
#[test]
fn the_tiny_agent_learns_its_go_to_combinations_and_completes_their_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("eval.json");
    let out = coin()
        .args(["eval", "--combos", TRAINED, "--episodes", "60", "--run"])
        .arg(tiny_run())
        .arg("--json")
        .arg(&report)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for c in report["combos"].as_array().unwrap() {
        assert_eq!(c["seen"], true, "{c}");
        assert!(c["completion"].as_f64().unwrap() >= 0.9, "{c}");
    }
    assert_eq!(report["combos"].as_array().unwrap().len(), 3, "{report}");
    // Its GoTo training, before the other spaces' modules were added.
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(tiny_run().parent().unwrap().join("goto-run/run.json")).unwrap()).unwrap();
    let history = run["history"].as_array().unwrap();
    let loss = |h: &serde_json::Value| h["train_loss"].as_f64().unwrap();
    assert!(loss(history.last().unwrap()) < 0.5 * loss(&history[0]), "the loss fell from {} to {}", loss(&history[0]), loss(history.last().unwrap()));
}

#[test]
fn the_graph_plays_exactly_the_episodes_of_the_in_process_evaluator_across_every_space() {
    same_episodes_as_the_evaluator(tiny_run(), "same");
}

/// With a pointer the perception processes send their slots and the controller's queries
/// read them: the same episodes again.
#[test]
fn a_graph_whose_controller_points_at_the_slots_plays_the_evaluator_s_episodes() {
    same_episodes_as_the_evaluator(pointer_run(), "pointed");
}

fn same_episodes_as_the_evaluator(run: &Path, name: &str) {
    let dir = tempfile::tempdir().unwrap();
    let combos = format!("{},{TRAINED}", every_space());
    let expected = eval_episodes_of(run, &combos, 3, &dir.path().join("eval.jsonl"));
    let graph = graph_name(name);
    // 16 environments at once where the evaluator plays all 96: other batches, same actions.
    let out = launch_run(run, &graph, &combos, 3, 16, &dir.path().join("graph.jsonl")).stdout(Stdio::null()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got = std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap();
    assert_eq!(got.lines().count(), 3 * 32, "3 episodes of each of the 32 distinct combinations");
    assert_eq!(got, expected, "the graph and the evaluator played different episodes");
    // The comparison means something only if the agent's episodes differ from each other.
    let distinct: std::collections::BTreeSet<&str> = got.lines().map(|l| &l[..l.find(",").unwrap()]).collect();
    assert!(distinct.len() >= 15, "only {} distinct action sequences", distinct.len());
    assert_graph_gone(&graph);
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_nothing_in_shared_memory() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("ctrlc");
    // Interrupted at its first progress line, so its length costs nothing: long enough anywhere.
    let (mut child, mut log) = spawn_logged(&mut launch(&graph, &every_space(), 5000, 64, &dir.path().join("e.jsonl")));
    log.wait_for("steps/s", Duration::from_secs(120));
    assert!(graph_process(&graph, &["controller"]).is_some(), "the graph runs");
    signal(child.id(), "INT");
    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(!status.success(), "an interrupted launch says so in its status");
    assert!(text.contains("interrupted"), "{text}");
    assert!(!dir.path().join("e.jsonl").exists(), "no results of an interrupted launch");
    assert_graph_gone(&graph);
}

fn graph_file(dir: &Path, graph: &str, combos: &str, episodes: usize, restart: &str) -> std::path::PathBuf {
    let text = format!(
        "graph = \"{graph}\"\nrun = \"{}\"\ncombos = \"{combos}\"\nepisodes = {episodes}\nenvs = 32\n\n\
         [[process]]\nname = \"perception-grid\"\nrole = \"perception\"\nspace = \"grid\"\nrestart = \"{restart}\"\n\n\
         [[process]]\nname = \"controller\"\nrole = \"controller\"\nrestart = \"{restart}\"\n",
        tiny_run().display()
    );
    let path = dir.join("graph.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_killed_module_whose_policy_is_never_ends_the_launch_with_its_status() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("never");
    // Untrained combinations play all 100 steps: the graph is still running when the kill comes.
    let file = graph_file(dir.path(), &graph, "grid:rotations:bring_shape,text:move_nw:pickup_n", 5000, "never");
    let (mut child, mut log) = spawn_logged(coin().arg("launch").arg(&file));
    log.wait_for("steps/s", Duration::from_secs(120));
    signal(graph_process(&graph, &["controller"]).expect("the controller"), "KILL");
    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(!status.success());
    assert!(text.contains("process 'controller' ended (signal: 9"), "{text}");
    assert_graph_gone(&graph);
}

/// Waits for the error replies addressed to `rogue`, by the seq of the refused message.
fn replies(inbox: &coin_runtime::transport::Inbox, rogue: &coin_runtime::transport::Ports, want: usize) -> Vec<(u64, String)> {
    use coin_runtime::schema::Kind;
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while got.len() < want && Instant::now() < deadline {
        while let Some(s) = inbox.receive().unwrap() {
            let v = coin_runtime::transport::view(&s, rogue.graph, Kind::Error, None).expect("a well-formed error reply");
            if v.header.about_sender == rogue.sender {
                got.push((v.header.about_seq, String::from_utf8_lossy(v.data_u8()).into_owned()));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    got
}

/// A Text observation of more sentences than the world makes has no pointer slot for some:
/// the Text module of a pointing graph refuses it, naming the count, and plays on.
#[test]
fn a_text_of_too_many_sentences_is_refused_by_a_pointing_graph() {
    use coin_runtime::schema::{DType, Header, Kind, Row};
    use coin_runtime::transport::Ports;

    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("sentences");
    // An untrained combination plays all its steps, 1000 episodes of them: the graph runs long
    // enough on a fast machine (100 ended before the rogue's services opened).
    let combos = "text:move_nw:pickup_n";
    let expected = eval_episodes_of(pointer_run(), combos, 1000, &dir.path().join("eval.jsonl"));
    let (mut child, mut log) = spawn_logged(&mut launch_run(pointer_run(), &graph, combos, 1000, 8, &dir.path().join("graph.jsonl")));
    log.wait_for("steps/s", Duration::from_secs(120));

    let rogue = Ports::new(&graph, "rogue").unwrap();
    let patience = Duration::from_secs(5);
    let obs = rogue.outbox(&rogue.open("obs", "text", patience).unwrap(), 1 << 16).unwrap();
    let errors = rogue.inbox(&rogue.open("error", "obs-text", patience).unwrap()).unwrap();
    let text = b"The agent is at (1, 1), facing north. A. B. C. D. E. F.";
    let mut h = Header::new(Kind::Observation, rogue.graph, rogue.sender, 0);
    (h.rows, h.prompt_width, h.dtype, h.rank) = (1, 8, DType::U8 as u32, 1);
    h.shape[0] = text.len() as u32;
    let seq = obs
        .send(h, |w| {
            w.rows_mut()[0] = Row { env: 7, step: 0, obs_space: 0, action_space: 0, prompt_len: 8, data_len: text.len() as u16 };
            w.prompt_u8_mut()[..8].copy_from_slice(b"go to it");
            w.data_u8_mut().copy_from_slice(text);
        })
        .unwrap();
    let got = replies(&errors, &rogue, 1);
    let why = got.iter().find(|(s, _)| *s == seq).map(|(_, r)| r.clone()).unwrap_or_else(|| panic!("no reply: {got:?}"));
    assert!(why.contains("7 sentences") && why.contains("at most 6"), "{why}");

    assert!(child.wait().unwrap().success(), "{}", log.rest());
    assert_eq!(std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap(), expected, "the refused text changed the episodes");
    drop((obs, errors, rogue));
    assert_graph_gone(&graph);
}

#[test]
fn malformed_messages_from_a_rogue_process_are_refused_with_a_reason_and_change_no_episode() {
    use coin_runtime::schema::{DType, Header, Kind, Row};
    use coin_runtime::transport::Ports;

    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("rogue");
    // Untrained combinations play all 100 steps: the graph runs long enough to be attacked.
    let combos = "grid:cardinals:go_to,grid:rotations:bring_shape,text:move_nw:pickup_n";
    let expected = eval_episodes(combos, 600, &dir.path().join("eval.jsonl"));
    let (mut child, mut log) = spawn_logged(&mut launch(&graph, combos, 600, 16, &dir.path().join("graph.jsonl")));
    log.wait_for("steps/s", Duration::from_secs(120));

    let rogue = Ports::new(&graph, "rogue").unwrap();
    let patience = Duration::from_secs(5);
    let obs = rogue.outbox(&rogue.open("obs", "grid", patience).unwrap(), 1 << 16).unwrap();
    let obs_errors = rogue.inbox(&rogue.open("error", "obs-grid", patience).unwrap()).unwrap();
    let act = rogue.outbox(&rogue.open("action", "cardinals", patience).unwrap(), 4096).unwrap();
    let act_errors = rogue.inbox(&rogue.open("error", "action-cardinals", patience).unwrap()).unwrap();

    // A grid observation as the env worker sends one, but for `rows` and with `edit` applied.
    let grid = |edit: &dyn Fn(&mut Header), poison: bool| {
        let mut h = Header::new(Kind::Observation, rogue.graph, rogue.sender, 3);
        h.rows = 1;
        h.prompt_width = 8;
        h.rank = 3;
        h.shape[..3].copy_from_slice(&[13, 7, 7]);
        h.aux_len = 36;
        edit(&mut h);
        obs.send(h, |w| {
            w.rows_mut()[0] = Row { env: 7, step: 0, obs_space: 3, action_space: 0, prompt_len: 8, data_len: 637 };
            w.prompt_u8_mut()[..8].copy_from_slice(b"go to it");
            if poison {
                w.data_f32_mut()[100] = f32::NAN;
            }
        })
        .unwrap()
    };
    let version = grid(&|h| h.schema_version = 99, false);
    let other_graph = grid(&|h| h.graph ^= 1, false);
    let shape = grid(&|h| h.shape[2] = 6, false);
    let nan = grid(&|_| {}, true);
    let mut a = Header::new(Kind::Action, rogue.graph, rogue.sender, 0);
    a.rows = 1;
    a.dtype = DType::U32 as u32;
    a.rank = 1;
    a.shape[0] = 1;
    let unknown = act.send(a, |w| w.rows_mut()[0] = Row { env: 999_999, ..Row::default() }).unwrap();

    let on_obs = replies(&obs_errors, &rogue, 4);
    let on_act = replies(&act_errors, &rogue, 1);
    let reason = |got: &[(u64, String)], seq: u64| {
        got.iter().find(|(s, _)| *s == seq).map(|(_, r)| r.clone()).unwrap_or_else(|| panic!("no reply for message {seq}: {got:?}"))
    };
    assert!(reason(&on_obs, version).contains("schema version 99"), "{on_obs:?}");
    assert!(reason(&on_obs, other_graph).contains("graph"), "{on_obs:?}");
    assert!(reason(&on_obs, shape).contains("[13, 7, 6]"), "{on_obs:?}");
    assert!(reason(&on_obs, nan).contains("not finite"), "{on_obs:?}");
    assert!(reason(&on_act, unknown).contains("environment 999999"), "{on_act:?}");

    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(status.success(), "{text}");
    assert!(text.contains("refused message"), "the refusals are logged:\n{text}");
    let results = std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap();
    assert_eq!(results, expected, "the rogue's messages changed the episodes");
    // The rogue's own ports hold the services it opened.
    drop((obs, obs_errors, act, act_errors, rogue));
    assert_graph_gone(&graph);
}
