use std::sync::atomic::AtomicBool;

use super::*;
use crate::episode::Status;
use crate::export::EpisodeJson;
use crate::spaces::parse_spec;

fn spec(combos: &str, episodes: u64, split: Split) -> DatasetSpec {
    DatasetSpec { combos: parse_spec(combos).unwrap(), episodes, split }
}

fn quiet(_: u64) {}

#[test]
fn records_round_trip_through_the_file_format() {
    for combo in parse_spec("grid:*:*").unwrap() {
        let records: Vec<_> = (0..6).map(|i| expert_episode(combo, Split::Eval, i)).collect();
        let bytes = record::encode(combo, Split::Eval, Split::Eval.seed(0), &records);
        let (h, back) = record::decode(&bytes).unwrap();
        assert_eq!(h.combo, combo);
        assert_eq!(back, records);
        // Every corruption is caught: a flipped byte, a cut file.
        for k in [0, 9, bytes.len() / 2, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[k] ^= 0x40;
            assert!(record::decode(&bad).is_err(), "{combo}: flipped byte {k}");
        }
        assert!(record::decode(&bytes[..bytes.len() - 3]).is_err());
    }
}

#[test]
fn generation_is_deterministic_across_thread_counts_and_resumes() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let s = spec("text:rotations:go_to,list:*:bring_object,side_view:knight_rotations:sort_by_property", 12, Split::Train);
    let stop = AtomicBool::new(false);
    let r = generate(a.path(), &s, 1, &quiet, &stop).unwrap();
    assert_eq!((r.written, r.kept, r.episodes), (7, 0, 84));
    generate(b.path(), &s, 2, &quiet, &stop).unwrap();
    let ma = fs::read(a.path().join(MANIFEST)).unwrap();
    assert_eq!(ma, fs::read(b.path().join(MANIFEST)).unwrap(), "same bytes whatever the thread count");
    // A rerun keeps everything.
    let again = generate(a.path(), &s, 2, &quiet, &stop).unwrap();
    assert_eq!((again.written, again.kept), (0, 7));
    assert_eq!(fs::read(a.path().join(MANIFEST)).unwrap(), ma);
    // Adding combinations keeps the old ones and lists all.
    let more = generate(a.path(), &spec("grid:cardinals:go_to", 12, Split::Train), 2, &quiet, &stop).unwrap();
    assert_eq!((more.written, more.kept), (1, 7));
    assert_eq!(Dataset::open(a.path()).unwrap().combos().len(), 8);
}

#[test]
fn generations_into_one_folder_at_once_both_succeed_and_write_it_once() {
    let dir = tempfile::tempdir().unwrap();
    let s = spec("grid:cardinals:*,top_view:move_nw:go_to", 8, Split::Train);
    let stop = AtomicBool::new(false);
    let reports: Vec<GenReport> = std::thread::scope(|t| {
        let runs: Vec<_> = (0..2).map(|_| t.spawn(|| generate(dir.path(), &s, 1, &quiet, &stop).unwrap())).collect();
        runs.into_iter().map(|r| r.join().unwrap()).collect()
    });
    // One wrote the 9 files; the other, waiting for it, found them complete.
    let mut counts: Vec<(usize, usize)> = reports.iter().map(|r| (r.written, r.kept)).collect();
    counts.sort();
    assert_eq!(counts, [(0, 9), (9, 0)]);
    assert_eq!(Dataset::open(dir.path()).unwrap().combos().len(), 9);
}

#[test]
fn an_interrupted_run_leaves_nothing_that_looks_complete_and_a_rerun_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let s = spec("grid:cardinals:*", 10, Split::Eval);
    let stop = AtomicBool::new(true);
    assert!(matches!(generate(dir.path(), &s, 2, &quiet, &stop), Err(DatasetError::Interrupted)));
    assert!(matches!(Dataset::open(dir.path()), Err(DatasetError::NotADataset(_))));
    // A half-written file from a killed process, and a complete-looking but truncated one.
    let episodes = dir.path().join(EPISODES_DIR);
    fs::write(episodes.join("grid-cardinals-go_to.bin.tmp"), b"partial").unwrap();
    let good = record::encode(s.combos[1], Split::Eval, Split::Eval.seed(0), &(0..10).map(|i| expert_episode(s.combos[1], Split::Eval, i)).collect::<Vec<_>>());
    fs::write(dir.path().join(file_name(s.combos[1])), &good[..good.len() - 5]).unwrap();
    let stop = AtomicBool::new(false);
    let r = generate(dir.path(), &s, 2, &quiet, &stop).unwrap();
    assert_eq!(r.written, 8, "the truncated file is written again");
    assert!(!episodes.join("grid-cardinals-go_to.bin.tmp").exists());
    let d = Dataset::open(dir.path()).unwrap();
    for &c in &s.combos {
        assert_eq!(d.episodes(c).unwrap().len(), 10);
    }
}

#[test]
fn other_format_versions_and_settings_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let s = spec("text:cardinals:go_to", 4, Split::Train);
    let stop = AtomicBool::new(false);
    generate(dir.path(), &s, 1, &quiet, &stop).unwrap();
    let e = generate(dir.path(), &spec("text:cardinals:go_to", 5, Split::Train), 1, &quiet, &stop).unwrap_err();
    assert!(e.to_string().contains("4 episodes per combination"), "{e}");
    let e = generate(dir.path(), &spec("text:cardinals:go_to", 4, Split::Eval), 1, &quiet, &stop).unwrap_err();
    assert!(e.to_string().contains("train dataset"), "{e}");
    let path = dir.path().join(MANIFEST);
    let text = fs::read_to_string(&path).unwrap().replace("\"format_version\": 1", "\"format_version\": 99");
    fs::write(&path, text).unwrap();
    let e = generate(dir.path(), &s, 1, &quiet, &stop).unwrap_err();
    assert!(matches!(e, DatasetError::OtherFormat { found: 99, .. }), "{e}");
    assert!(e.to_string().contains("format version 99"));
    assert!(matches!(Dataset::open(dir.path()), Err(DatasetError::OtherFormat { .. })));
    fs::write(&path, "{not json").unwrap();
    assert!(matches!(Dataset::open(dir.path()), Err(DatasetError::BadManifest { .. })));
}

#[test]
fn a_damaged_file_is_named_when_read() {
    let dir = tempfile::tempdir().unwrap();
    let s = spec("symbol:move_nw:pickup_n", 5, Split::Train);
    generate(dir.path(), &s, 1, &quiet, &AtomicBool::new(false)).unwrap();
    let path = dir.path().join(file_name(s.combos[0]));
    let mut bytes = fs::read(&path).unwrap();
    bytes[40] ^= 1;
    fs::write(&path, bytes).unwrap();
    let e = Dataset::open(dir.path()).unwrap().episodes(s.combos[0]).unwrap_err();
    assert!(e.to_string().contains("symbol-move_nw-pickup_n.bin"), "{e}");
}

#[test]
fn exported_episodes_replay_to_success_under_the_rules() {
    for combo in parse_spec("top_view:*:*").unwrap() {
        for i in 0..8 {
            let r = expert_episode(combo, Split::Train, i);
            let json = serde_json::to_string(&EpisodeJson::of(&r)).unwrap();
            let back: EpisodeJson = serde_json::from_str(&json).unwrap();
            assert_eq!(back.replay().unwrap(), Status::Succeeded, "{combo} {i}: {json}");
        }
    }
}

#[test]
fn the_json_matches_the_spec_example_shape() {
    let r = expert_episode("text:rotations:bring_object".parse().unwrap(), Split::Train, 17);
    let v: serde_json::Value = serde_json::to_value(EpisodeJson::of(&r)).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    for k in ["obs_space", "action_space", "instruction_space", "seed", "instruction", "initial_state", "actions", "success"] {
        assert!(keys.contains(&k), "{k} missing from {v}");
    }
    assert_eq!(v["obs_space"], "text");
    assert_eq!(v["action_space"], "rotations");
    assert_eq!(v["instruction_space"], "bring_object");
    assert_eq!(v["seed"], 17);
    assert!(v["initial_state"]["agent"]["dir"].as_str().unwrap().len() == 1);
    assert_eq!(v["initial_state"]["inventory"], serde_json::json!([]));
}

#[test]
fn writers_of_one_file_at_once_each_leave_it_complete() {
    // Two runs opening one finished dataset both rewrite its manifest.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("manifest.json");
    std::thread::scope(|s| {
        for i in 0..8u8 {
            let path = &path;
            s.spawn(move || {
                for _ in 0..50 {
                    write_atomically(path, &[i; 4096]).unwrap();
                }
            });
        }
    });
    let bytes = fs::read(&path).unwrap();
    assert_eq!(bytes.len(), 4096);
    assert!(bytes.iter().all(|&b| b == bytes[0]), "one writer's whole copy");
    let left: Vec<_> = fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(left.len(), 1, "no temporary file is left: {left:?}");
}
