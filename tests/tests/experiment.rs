//! The paper's experiments at the `tiny` preset, with the real `coin` binary: they run to the
//! end, write their results, and a second run reuses everything it has.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Stdio;
use std::sync::{Mutex, MutexGuard};

use coin_testkit::coin;
use serde_json::Value;

/// `coin ARGS --out OUT` on one thread, as a command of its own on each core would run.
fn experiment(args: &[&str], out: &Path) -> std::process::Command {
    let mut c = coin();
    c.args(args).arg("--out").arg(out).env("RAYON_NUM_THREADS", "1").stderr(Stdio::null()).stdout(Stdio::piped());
    c
}

/// What a finished `coin` printed, which must have succeeded.
fn printed(args: &[&str], o: std::process::Output) -> String {
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "coin {args:?}: {stdout}");
    stdout
}

/// Runs `coin ARGS`, which must succeed, and returns what it printed.
fn run_ok(args: &[&str], out: &Path) -> String {
    printed(args, experiment(args, out).output().unwrap())
}

/// One experiment at a time: each trains on every core, and candle's worker threads spin
/// between operations, so two at once took longer than one after the other (250 s against 185).
fn alone() -> MutexGuard<'static, ()> {
    static ONE: Mutex<()> = Mutex::new(());
    ONE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn results(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
}

#[test]
fn new_observation_at_the_tiny_preset_runs_and_resumes_from_what_it_has() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let run = || {
        let o =
            coin().args(["experiment", "new-observation", "--preset", "tiny", "--spaces", "grid", "--out"]).arg(&out).stderr(Stdio::null()).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    run();
    let results: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("new_observation.json")).unwrap()).unwrap();
    let grid = &results["spaces"]["grid"];
    let rate = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("not a completion rate: {v}"));
    for way in [&grid["live"]["all"], &grid["live"]["half"], &grid["live"]["quarter"], &grid["scratch"], &grid["finetune"]] {
        assert!((0.0..=1.0).contains(&rate(way)), "{results}");
    }
    // Trained on its two GoTo combinations, a grid agent completes many of their episodes; a
    // grid module trained live against the frozen agent does too.
    assert!(rate(&grid["scratch"]) > 0.3, "{results}");
    assert!(rate(&grid["live"]["all"]) > 0.2, "{results}");
    let table = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(table.lines().any(|l| l.starts_with("| grid |")), "{table}");

    // Again: every step is found done, nothing is trained or played anew.
    let again = run();
    assert!(!again.contains("$ coin train") && !again.contains("$ coin plug") && !again.contains("$ coin eval"), "{again}");
    let same: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("new_observation.json")).unwrap()).unwrap();
    assert_eq!(same, results);
}

#[test]
fn the_hold_out_experiments_at_the_tiny_preset_share_their_agents_resume_and_report() {
    let _alone = alone();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let hard = ["side_view:cardinals:bring_object", "side_view:move_nw:bring_object", "top_view:cardinals:bring_object", "top_view:move_nw:bring_object"];
    fn tiny(e: &str) -> Vec<&str> {
        vec!["experiment", e, "--preset", "tiny"]
    }
    // Two commands at once on one folder: the random 25 % agent, which both need, is
    // trained once, and both commands' agents reach the results.
    let (hard_args, random_args) = (tiny("hard-holdout"), tiny("random-holdout"));
    let (a, b) = (experiment(&hard_args, &out).spawn().unwrap(), experiment(&random_args, &out).spawn().unwrap());
    let (a, b) = (printed(&hard_args, a.wait_with_output().unwrap()), printed(&random_args, b.wait_with_output().unwrap()));
    let trains = |o: &str| o.matches("$ coin train").count();
    let combos = |v: &Value| v.as_object().unwrap().keys().cloned().collect::<BTreeSet<String>>();
    let trained_on = |v: &Value| v["trained_on"].as_array().unwrap().iter().map(|c| c.as_str().unwrap().to_string()).collect::<BTreeSet<_>>();
    let r25 = &results(&out)["runs"]["random-25/seed-0"];
    let unseen: BTreeSet<String> = combos(&r25["completion"]).difference(&trained_on(r25)).cloned().collect();
    assert_eq!(unseen.len(), 3, "25 % of 12");
    // hard-8, hard-55, random-25, random-75, and one agent for each hard combination and each
    // combination random-25 held out, each once.
    let singles: BTreeSet<String> = hard.iter().map(|c| c.to_string()).chain(unseen.iter().cloned()).collect();
    assert_eq!(trains(&a) + trains(&b), 4 + singles.len(), "{a}\n{b}");
    run_ok(&tiny("fixed-budget"), &out);
    run_ok(&[&tiny("individual")[..], &["--combos", "grid:cardinals:go_to"]].concat(), &out);

    let r = results(&out);
    let runs = r["runs"].as_object().unwrap();
    let mut expected: BTreeSet<String> =
        ["random-25", "random-75", "budget-75", "budget-25", "hard-8", "hard-55"].iter().map(|g| format!("{g}/seed-0")).collect();
    for c in singles.iter().map(String::as_str).chain(["grid:cardinals:go_to"]) {
        expected.insert(format!("individual/{}/seed-0", c.replace(':', "-")));
    }
    assert_eq!(runs.keys().cloned().collect::<BTreeSet<_>>(), expected);
    for (name, run) in runs {
        for (combo, rate) in run["completion"].as_object().unwrap() {
            assert!((0.0..=1.0).contains(&rate.as_f64().unwrap()), "{name} {combo}: {rate}");
        }
        if name.starts_with("individual/") {
            assert_eq!(combos(&run["completion"]), trained_on(run), "{name} plays its own combination");
        } else {
            // Every hold-out agent plays all 12 combinations, seen and unseen.
            assert_eq!(combos(&run["completion"]).len(), 12, "{name}");
            assert!(trained_on(run).len() < 12, "{name}");
        }
    }
    for level in ["hard-8/seed-0", "hard-55/seed-0"] {
        assert!(hard.iter().all(|h| !trained_on(&runs[level]).contains(*h)), "{level} trained on a hard combination");
    }
    assert_eq!(runs["hard-55/seed-0"]["trained_on"].as_array().unwrap().len(), 5);
    let episodes: Vec<u64> = ["budget-75", "budget-25"].iter().map(|b| runs[&format!("{b}/seed-0")]["episodes"].as_u64().unwrap()).collect();
    assert_eq!(episodes, [8, 24]);

    // Again: nothing is trained or played anew. Without one agent's report it plays that
    // agent again, without training it again.
    let again = run_ok(&tiny("hard-holdout"), &out);
    assert!(!again.contains("$ coin train") && !again.contains("$ coin eval"), "{again}");
    let mut edited = r.clone();
    edited["runs"].as_object_mut().unwrap().remove("hard-8/seed-0");
    std::fs::write(out.join("results.json"), edited.to_string()).unwrap();
    std::fs::remove_file(out.join("evals/hard-8/seed-0.json")).unwrap();
    let replay = run_ok(&tiny("hard-holdout"), &out);
    assert!(!replay.contains("$ coin train") && replay.matches("$ coin eval").count() == 1, "{replay}");
    assert_eq!(results(&out), r, "the same agent plays the same episodes");

    // `coin report` makes the tables and plots again from the results alone.
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    std::fs::remove_dir_all(out.join("plots")).unwrap();
    std::fs::remove_file(out.join("report.md")).unwrap();
    let o = coin().arg("report").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read_to_string(out.join("report.md")).unwrap(), report);
    for fig in ["fig3_random_holdout", "fig4_fixed_budget", "fig5_by_space", "fig6_hard"] {
        let png = std::fs::read(out.join("plots").join(format!("{fig}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{fig}");
        assert!(report.contains(&format!("(plots/{fig}.png)")), "{report}");
    }
    // The random hold-out's own single-combination agents fill its 25 % row.
    let row25 = report.lines().find(|l| l.starts_with("| 25 % |")).unwrap();
    assert_eq!(row25.matches(" (3) |").count(), 2, "unseen and single-combination agents on the 3 held out: {row25}");
    for row in ["| 25 % |", "| hard, 8 % (33 % here) |", "| single-combination agents |", "| 25 % × 24 |", "| top_view |"] {
        assert!(report.lines().any(|l| l.starts_with(row)), "no row {row} in\n{report}");
    }

    // A folder of another preset's results, and a folder without any, are refused.
    let o = coin().args(["experiment", "random-holdout", "--preset", "cpu", "--out"]).arg(&out).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("tiny preset"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = coin().arg("report").arg(dir.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds no results"), "{}", String::from_utf8_lossy(&o.stderr));
}
