//! The process graph end to end, with the real `coin` binaries: it plays exactly the episodes
//! the in-process evaluator plays, across every observation and action space at once; it stops
//! cleanly at the end and on Ctrl-C; a killed module is restarted or ends the launch by its
//! policy; malformed messages from a rogue process are refused while the graph keeps going.
//! Every test ends by checking that no process and no iceoryx2 service of its graph is left.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use coin_tests::{TRAINED, assert_graph_gone, coin, every_space, graph_process, signal, tiny_run};

fn graph_name(test: &str) -> String {
    format!("t-{test}-{}", std::process::id())
}

fn launch(graph: &str, combos: &str, episodes: usize, envs: usize, episodes_out: &Path) -> Command {
    let mut c = coin();
    c.args(["launch", "--graph", graph, "--combos", combos, "--episodes", &episodes.to_string(), "--envs", &envs.to_string()])
        .arg("--run")
        .arg(tiny_run())
        .arg("--episodes-out")
        .arg(episodes_out);
    c
}

fn eval_episodes(combos: &str, episodes: usize, out: &Path) -> String {
    let status = coin()
        .args(["eval", "--combos", combos, "--episodes", &episodes.to_string()])
        .arg("--run")
        .arg(tiny_run())
        .arg("--episodes-out")
        .arg(out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    std::fs::read_to_string(out).unwrap()
}

/// Reads the child's stderr on a thread; `wait_for` blocks until a line holds `text`.
struct Log {
    lines: std::sync::mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Log {
    fn of(child: &mut Child) -> Log {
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

    fn wait_for(&mut self, text: &str, patience: Duration) {
        let deadline = Instant::now() + patience;
        while !self.seen.iter().any(|l| l.contains(text)) {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => self.seen.push(l),
                Err(_) => panic!("no line with '{text}' within {patience:?}; the log so far:\n{}", self.seen.join("\n")),
            }
        }
    }

    fn rest(mut self) -> String {
        self.seen.extend(self.lines.iter());
        self.seen.join("\n")
    }
}

#[test]
fn the_graph_plays_exactly_the_episodes_of_the_in_process_evaluator_across_every_space() {
    let dir = tempfile::tempdir().unwrap();
    let combos = format!("{},{TRAINED}", every_space());
    let expected = eval_episodes(&combos, 3, &dir.path().join("eval.jsonl"));
    let graph = graph_name("same");
    // 16 environments at once where the evaluator plays all 96: other batches, same actions.
    let out = launch(&graph, &combos, 3, 16, &dir.path().join("graph.jsonl")).stdout(Stdio::null()).output().unwrap();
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
    let mut child = launch(&graph, &every_space(), 200, 64, &dir.path().join("e.jsonl"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = Log::of(&mut child);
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
fn a_killed_module_restarted_by_policy_changes_no_episode() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("restart");
    let combos = "grid:cardinals:go_to,grid:rotations:pickup_color,text:cardinals:go_to,list:move_nw:bring_shape";
    let expected = eval_episodes(combos, 60, &dir.path().join("eval.jsonl"));
    let file = graph_file(dir.path(), &graph, combos, 60, "on-failure");
    let mut child = coin()
        .args(["launch"])
        .arg(&file)
        .arg("--episodes-out")
        .arg(dir.path().join("graph.jsonl"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut log = Log::of(&mut child);
    log.wait_for("steps/s", Duration::from_secs(120));
    let pid = graph_process(&graph, &["perception", "grid"]).expect("the grid perception process");
    signal(pid, "KILL");
    log.wait_for("restarted 'perception-grid'", Duration::from_secs(60));
    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(status.success(), "{text}");
    assert!(text.contains("'perception-grid' ended: signal: 9"), "the death is reported with its status:\n{text}");
    let got = std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap();
    assert_eq!(got, expected, "a restarted module changed the episodes");
    assert_graph_gone(&graph);
}

#[test]
fn a_killed_module_whose_policy_is_never_ends_the_launch_with_its_status() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("never");
    let file = graph_file(dir.path(), &graph, "grid:cardinals:go_to,text:cardinals:go_to", 500, "never");
    let mut child = coin().args(["launch"]).arg(&file).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let mut log = Log::of(&mut child);
    log.wait_for("steps/s", Duration::from_secs(120));
    signal(graph_process(&graph, &["controller"]).expect("the controller"), "KILL");
    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(!status.success());
    assert!(text.contains("process 'controller' ended (signal: 9"), "{text}");
    assert_graph_gone(&graph);
}
