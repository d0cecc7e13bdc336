//! The paper's experiments at the `tiny` preset, with the real `coin` binary: they run to the
//! end, write their results, and a second run reuses everything it has.

use std::process::Stdio;

use coin_tests::coin;

#[test]
fn new_observation_at_the_tiny_preset_runs_and_resumes_from_what_it_has() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exp");
    let run = || {
        let o = coin().args(["experiment", "new-observation", "--preset", "tiny", "--spaces", "grid", "--out"]).arg(&out).stderr(Stdio::null()).output().unwrap();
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
    let table = std::fs::read_to_string(out.join("new_observation.md")).unwrap();
    assert!(table.lines().any(|l| l.starts_with("| grid |")), "{table}");

    // Again: every step is found done, nothing is trained or played anew.
    let again = run();
    assert!(!again.contains("$ coin train") && !again.contains("$ coin plug") && !again.contains("$ coin eval"), "{again}");
    let same: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("new_observation.json")).unwrap()).unwrap();
    assert_eq!(same, results);
}
