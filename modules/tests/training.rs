//! Training end to end, in process: an interrupted run resumed ends bit-identical to one never
//! interrupted, with DAgger rounds and other instructions too; the expert labels the states a
//! learner visits, and the expert's states under other instructions; frozen
//! modules do not move. That a `tiny` agent learns GoTo is checked where the same agent is
//! trained for the process graph's tests (`tests/tests/graph.rs`), and by `goto3` in
//! `bench/src/learn.rs`.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::Device;
use coin_env::dataset::{DatasetSpec, generate};
use coin_env::{Combination, Split, expert_action, parse_spec};
use coin_modules::batch::BatchEncoder;
use coin_modules::checkpoint::RunDir;
use coin_modules::dagger::{LearnerEpisode, add_to};
use coin_modules::data::SampleSet;
use coin_modules::model::{CoinModel, Learning, Source};
use coin_modules::train::{Event, RunManifest, TrainSpec, train};
use coin_modules::{CoinTokenizer, ModelError, Preset};

fn dataset(dir: &Path, spec: &str, episodes: u64) -> Vec<Combination> {
    let combos = parse_spec(spec).unwrap();
    let s = DatasetSpec { combos: combos.clone(), episodes, split: Split::Train };
    generate(dir, &s, 0, &|_| {}, &AtomicBool::new(false)).unwrap();
    combos
}

fn spec(data: &Path, combos: &[Combination], out: &Path, epochs: usize) -> TrainSpec {
    let mut config = Preset::Tiny.config(0);
    config.train.epochs = epochs;
    TrainSpec::new(data, combos, config, out)
}

fn load(run: &Path, combos: &[Combination]) -> (CoinModel, BatchEncoder, RunManifest) {
    let run = RunDir(run.to_path_buf());
    let m = RunManifest::read(&run).unwrap();
    let obs: BTreeSet<_> = combos.iter().map(|c| c.obs).collect();
    let acts: BTreeSet<_> = combos.iter().map(|c| c.action).collect();
    let dir = m.modules(&run).unwrap();
    let model = CoinModel::build(&m.config, &obs, &acts, Source::Run { dir: &dir, fill: false }, &Learning::none(), &Device::Cpu).unwrap();
    let encoder = BatchEncoder::new(CoinTokenizer::from_file(&run.tokenizer()).unwrap(), m.config.model.image_size).unwrap();
    (model, encoder, m)
}

/// Every parameter of every module, as bits.
fn weights(model: &CoinModel) -> Vec<(String, Vec<u32>)> {
    model
        .stores
        .iter()
        .flat_map(|(id, s)| {
            s.vars()
                .into_iter()
                .map(move |(n, v)| (format!("{}/{n}", id.name()), v.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()))
        })
        .collect()
}

#[test]
fn an_interrupted_run_resumed_ends_where_an_uninterrupted_one_does() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let combos = dataset(&data, "grid:rotations:pickup_color", 24);
    let whole = dir.path().join("whole");
    train(&spec(&data, &combos, &whole, 3), &mut |_| {}, &AtomicBool::new(false)).unwrap();

    let cut = dir.path().join("cut");
    let stop = AtomicBool::new(false);
    let mut on_event = |e: Event| {
        if let Event::Step { epoch: 2, step: 3, .. } = e {
            stop.store(true, Ordering::Relaxed);
        }
    };
    let e = train(&spec(&data, &combos, &cut, 3), &mut on_event, &stop).unwrap_err();
    assert!(matches!(e, ModelError::Interrupted), "{e}");
    assert_eq!(RunManifest::read(&RunDir(cut.clone())).unwrap().epochs_done, 1, "the complete epoch is kept");
    // Starting again over it is refused; resuming goes on.
    assert!(train(&spec(&data, &combos, &cut, 3), &mut |_| {}, &AtomicBool::new(false)).unwrap_err().to_string().contains("--resume"));
    let mut resume = spec(&data, &combos, &cut, 3);
    resume.resume = true;
    let m = train(&resume, &mut |_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(m.epochs_done, 3);
    assert_eq!(weights(&load(&cut, &combos).0), weights(&load(&whole, &combos).0));
}

#[test]
fn with_dagger_rounds_and_other_instructions_an_interrupted_run_resumed_ends_where_an_uninterrupted_one_does() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let combos = dataset(&data, "grid:rotations:pickup_color", 24);
    let dagger = |out: &Path| {
        let mut s = spec(&data, &combos, out, 3);
        (s.config.train.dagger_from, s.config.train.dagger_episodes, s.config.train.relabel) = (2, 10, 0.5);
        s
    };
    let whole = dir.path().join("whole");
    let mut rounds = Vec::new();
    let mut on_event = |e: Event| {
        if let Event::Dagger { epoch, episodes, samples, .. } = e {
            rounds.push((epoch, episodes, samples));
        }
    };
    train(&dagger(&whole), &mut on_event, &AtomicBool::new(false)).unwrap();
    assert_eq!(rounds.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>(), [(2, 10), (3, 10)], "a round of 10 episodes before epochs 2 and 3");
    assert!(rounds.iter().all(|r| r.2 > 0), "{rounds:?}");

    // Cut in epoch 3: epoch 2's round comes back from its file, epoch 3's is played again.
    let cut = dir.path().join("cut");
    let stop = AtomicBool::new(false);
    let mut on_event = |e: Event| {
        if let Event::Step { epoch: 3, step: 3, .. } = e {
            stop.store(true, Ordering::Relaxed);
        }
    };
    assert!(matches!(train(&dagger(&cut), &mut on_event, &stop).unwrap_err(), ModelError::Interrupted));
    let mut resume = dagger(&cut);
    resume.resume = true;
    train(&resume, &mut |_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(weights(&load(&cut, &combos).0), weights(&load(&whole, &combos).0));
}

#[test]
fn the_expert_labels_the_states_of_its_own_episodes_with_its_own_actions() {
    let dir = tempfile::tempdir().unwrap();
    let combos = dataset(dir.path(), "grid:rotations:pickup_color,text:move_nw:bring_object,symbol:cardinals:pickup_in_order", 20);
    let mut encoder = BatchEncoder::new(CoinTokenizer::train_world().unwrap(), 64).unwrap();
    encoder.subgoal_targets = true;
    let set = SampleSet::load(&coin_env::dataset::Dataset::open(dir.path()).unwrap(), &combos, &encoder).unwrap();
    let mut grown = set.clone();
    for e in 0..set.instructions.len() as u32 {
        let steps: Vec<usize> = (0..set.samples.len()).filter(|&i| set.samples[i].episode == e).collect();
        let learner = LearnerEpisode { episode: e, actions: steps.iter().map(|&i| set.samples[i].action).collect() };
        let added = add_to(&mut grown, &learner, &encoder).unwrap();
        // The expert's episodes visit no state twice, so every one of its steps comes back.
        assert_eq!(added.len(), steps.len(), "episode {e}");
        for (&new, &old) in added.iter().zip(&steps) {
            let (a, b) = (grown.item(new), set.item(old));
            assert!(a.state == b.state && a.target == b.target && a.obs_tokens == b.obs_tokens && a.instruction == b.instruction, "episode {e}");
            assert!(a.subgoal.is_some() && a.subgoal == b.subgoal, "episode {e}");
        }
    }
}

#[test]
fn frozen_modules_are_bit_identical_after_training_and_new_spaces_get_fresh_modules() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let base = dataset(&data, "grid:cardinals:go_to", 40);
    let first = dir.path().join("first");
    train(&spec(&data, &base, &first, 1), &mut |_| {}, &AtomicBool::new(false)).unwrap();
    let more = dataset(&data, "symbol:cardinals:go_to", 40);
    let second = dir.path().join("second");
    let mut s = spec(&data, &more, &second, 1);
    s.init = Some(first.clone());
    s.learning = Learning { train: None, freeze: vec!["controller".parse().unwrap(), "action_heads".parse().unwrap()] };
    let m = train(&s, &mut |_| {}, &AtomicBool::new(false)).unwrap();
    assert!(m.observation_spaces.contains(&coin_env::ObservationSpace::Grid), "the starting run's modules are kept");
    let all: Vec<Combination> = base.iter().chain(&more).copied().collect();
    let (before, after) = (weights(&load(&first, &base).0), weights(&load(&second, &all).0));
    let frozen = |n: &str| n.starts_with("controller/") || n.starts_with("action_head:");
    let before: Vec<_> = before.into_iter().filter(|(n, _)| frozen(n)).collect();
    let after_frozen: Vec<_> = after.iter().filter(|(n, _)| frozen(n)).cloned().collect();
    assert!(!before.is_empty());
    assert_eq!(before, after_frozen);
    assert!(after.iter().any(|(n, _)| n.starts_with("perception:symbol/")), "a fresh symbol module");
}

#[test]
fn other_instructions_label_the_experts_states_with_the_experts_action_for_them() {
    let dir = tempfile::tempdir().unwrap();
    let combos = dataset(dir.path(), "grid:rotations:pickup_color,text:move_nw:bring_object,symbol:cardinals:pickup_in_order,list:cardinals:go_to", 20);
    let mut encoder = BatchEncoder::new(CoinTokenizer::train_world().unwrap(), 64).unwrap();
    encoder.subgoal_targets = true;
    let set = SampleSet::load(&coin_env::dataset::Dataset::open(dir.path()).unwrap(), &combos, &encoder).unwrap();
    let all: Vec<usize> = (0..set.samples.len()).collect();
    let mut grown = set.clone();
    let added = grown.relabel(&all, 0.5, 7, &encoder).unwrap();
    assert_eq!(grown.samples.len(), set.samples.len() + added.len(), "the expert's samples stay as they were");
    // About half are drawn; a few draws give the sample's own instruction and are dropped.
    assert!(added.len() > all.len() / 4 && added.len() < all.len() * 6 / 10, "{} of {}", added.len(), all.len());
    let mut from = BTreeSet::new();
    for &new in &added {
        let s = grown.samples[new];
        let goal = &grown.goals[s.episode as usize];
        let old = (0..set.samples.len()).find(|&i| set.samples[i].combo == s.combo && set.samples[i].state == s.state).expect("the state of an expert sample");
        from.insert(set.samples[old].combo.instruction);
        assert_eq!(goal.space(), s.combo.instruction);
        assert_ne!(goal, &set.goals[set.samples[old].episode as usize], "another instruction");
        assert!(!goal.is_satisfied(&s.state), "{goal:?} already holds");
        assert_eq!(Some(s.action), expert_action(&s.state, goal, s.combo.action), "the expert's action for the new instruction");
        let subgoal = coin_env::subgoal(&s.state, goal, s.combo.action).expect("a plan");
        assert_eq!(s.subgoal, subgoal.cell() as u8, "the subgoal of the new instruction");
        let (a, b) = (grown.item(new), set.item(old));
        assert_eq!(a.obs_tokens, b.obs_tokens, "the same observation");
        assert_eq!(a.instruction, &encoder.tokenizer.encode(&goal.text()).unwrap()[..]);
    }
    assert_eq!(from.len(), 4, "every instruction space gets other instructions");
    // The same seed draws the same; another draws others.
    assert_eq!(set.clone().relabel(&all, 0.5, 7, &encoder).unwrap(), added);
    assert_ne!(set.clone().relabel(&all, 0.5, 8, &encoder).unwrap(), added);
}

#[test]
fn attribute_swaps_trade_the_named_object_s_colour_or_shape_with_a_distractor_s_and_relabel() {
    use coin_env::InstructionSpace as I;
    let dir = tempfile::tempdir().unwrap();
    let combos = dataset(dir.path(), "grid:rotations:pickup_color,text:move_nw:bring_object,symbol:cardinals:pickup_in_order,list:cardinals:go_to", 20);
    let encoder = BatchEncoder::new(CoinTokenizer::train_world().unwrap(), 64).unwrap();
    let set = SampleSet::load(&coin_env::dataset::Dataset::open(dir.path()).unwrap(), &combos, &encoder).unwrap();
    let all: Vec<usize> = (0..set.samples.len()).collect();
    let mut grown = set.clone();
    let added = grown.swap_attributes(&all, 0.5, 7, &encoder).unwrap();
    assert_eq!(grown.samples.len(), set.samples.len() + added.len(), "the expert's samples stay as they were");
    let mut from = BTreeSet::new();
    let mut moved = 0;
    for &new in &added {
        let s = grown.samples[new];
        let goal = &grown.goals[s.episode as usize];
        assert!(s.combo.instruction != I::GoTo, "GoTo names no object");
        from.insert(s.combo.instruction);
        // An expert state with the same cells, the same instruction, and two objects changed.
        let old = (0..set.samples.len())
            .find(|&i| {
                let o = &set.samples[i];
                o.combo == s.combo
                    && o.state.agent == s.state.agent
                    && o.state.dir == s.state.dir
                    && &set.goals[o.episode as usize] == goal
                    && o.state.items().iter().zip(s.state.items()).all(|(a, b)| a.place == b.place)
                    && o.state.items().iter().zip(s.state.items()).filter(|(a, b)| a.object != b.object).count() == 2
            })
            .expect("the expert sample it was swapped from");
        assert_eq!(Some(s.action), expert_action(&s.state, goal, s.combo.action), "the expert's action in the swapped state");
        if matches!(s.combo.instruction, I::BringObject | I::PickupInOrder) {
            // The instruction names whole objects: the two changed ones traded places, so the
            // named object is still there.
            let changed: Vec<usize> = (0..s.state.items().len()).filter(|&k| set.samples[old].state.items()[k].object != s.state.items()[k].object).collect();
            let (was, now) = (set.samples[old].state.items(), s.state.items());
            assert_eq!((now[changed[0]].object, now[changed[1]].object), (was[changed[1]].object, was[changed[0]].object));
        }
        moved += usize::from(s.action != set.samples[old].action);
        if s.combo.obs.is_text() {
            assert_eq!(grown.item(new).obs_tokens.unwrap(), &encoder.observation_tokens(s.combo.obs, &s.state).unwrap()[..], "the swapped state's tokens");
        }
    }
    assert_eq!(from, BTreeSet::from([I::PickupColor, I::BringObject, I::PickupInOrder]), "every object task gets swaps");
    assert!(moved > added.len() / 4, "the swap changes where the expert goes: {moved} of {}", added.len());
    // The same seed draws the same; another draws others.
    assert_eq!(set.clone().swap_attributes(&all, 0.5, 7, &encoder).unwrap(), added);
    assert_ne!(set.clone().swap_attributes(&all, 0.5, 8, &encoder).unwrap(), added);
}
