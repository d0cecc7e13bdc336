//! Hot-plug end to end, with the real `coin` processes: the gradient services of a running
//! graph's frozen controller and heads equal in-process autograd; a module trained against the
//! live graph plugs in while the other spaces keep stepping, and no weight of the controller
//! changes; one trained against a controller with a pointer learns to be pointed at; replacing, removing and killing a module under load lose no episode; a space left
//! without a module ends its episodes with an explicit status, not a hang.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor, Var};
use coin_env::dataset::Dataset;
use coin_env::{ActionSpace, Combination, ObservationSpace};
use coin_modules::batch::BatchEncoder;
use coin_modules::checkpoint::RunDir;
use coin_modules::data::SampleSet;
use coin_modules::plug::loss_grad;
use coin_modules::train::RunManifest;
use coin_runtime::plug::Remote;
use coin_runtime::schema::Progress;
use coin_testkit::{KillOnDrop, Log, assert_graph_gone, coin, eval_episodes, graph_name, graph_process, pointer_run, signal, spawn_logged, tiny_run};

/// The GoTo dataset the tiny agent learned from (grid, text and list with cardinals).
fn goto_data() -> PathBuf {
    tiny_run().parent().unwrap().join("goto")
}

fn launch(run: &Path, graph: &str, combos: &str, episodes: usize, extra: &[&str], episodes_out: &Path) -> Command {
    let mut c = coin();
    c.args(["launch", "--graph", graph, "--combos", combos, "--episodes", &episodes.to_string(), "--envs", "32"])
        .args(extra)
        .arg("--run")
        .arg(run)
        .arg("--episodes-out")
        .arg(episodes_out);
    c
}

fn started(graph: &str, combos: &str, episodes: usize, extra: &[&str], out: &Path) -> (KillOnDrop, Log, Remote) {
    started_run(tiny_run(), graph, combos, episodes, extra, out)
}

fn started_run(run: &Path, graph: &str, combos: &str, episodes: usize, extra: &[&str], out: &Path) -> (KillOnDrop, Log, Remote) {
    let (child, mut log) = spawn_logged(&mut launch(run, graph, combos, episodes, extra, out));
    let child = KillOnDrop(child);
    log.wait_for("steps/s", Duration::from_secs(120));
    let remote = Remote::connect(graph, Duration::from_secs(10)).unwrap();
    (child, log, remote)
}

/// Runs `coin plug ...` to its end and returns its stderr; it must succeed.
fn plug(args: &[&str]) -> String {
    let out = coin().arg("plug").args(args).stdout(Stdio::null()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "coin plug {args:?}: {err}");
    err
}

/// The newest progress of the env worker, waiting for one.
fn progress(remote: &Remote) -> Progress {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(p) = remote.progress().unwrap() {
            return p;
        }
        assert!(Instant::now() < deadline, "no progress from the env worker");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits until `ok` holds for the newest progress.
fn progress_until(remote: &Remote, what: &str, ok: impl Fn(&Progress) -> bool) -> Progress {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let p = progress(remote);
        if ok(&p) {
            return p;
        }
        assert!(Instant::now() < deadline, "{what}: never happened; last progress {p:?}");
    }
}

fn relative_error(want: &[f32], got: &[f32]) -> f32 {
    assert_eq!(want.len(), got.len());
    let diff: f32 = want.iter().zip(got).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
    let norm: f32 = want.iter().map(|a| a * a).sum::<f32>().sqrt();
    diff / norm.max(1e-12)
}

#[test]
fn the_gradient_services_equal_in_process_autograd_through_the_same_frozen_modules() {
    gradients_equal_in_process_autograd(tiny_run(), "grad");
}

/// With a pointer, what a module sends holds its slots, and the loss has the pointer's term.
#[test]
fn the_gradient_services_carry_the_slots_and_the_pointer_s_loss() {
    gradients_equal_in_process_autograd(pointer_run(), "gradptr");
}

fn gradients_equal_in_process_autograd(run_dir: &Path, name: &str) {
    use coin_modules::perception::Observation;
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name(name);
    // Untrained combinations play all their steps: the graph serves inference meanwhile.
    let (mut child, log, mut remote) =
        started_run(run_dir, &graph, "text:cardinals:bring_shape,list:rotations:pickup_n", 400, &[], &dir.path().join("e.jsonl"));

    // The same frozen modules, in this process.
    let run = RunDir(run_dir.to_path_buf());
    let manifest = RunManifest::read(&run).unwrap();
    let modules = manifest.modules(&run).unwrap();
    let m = &manifest.config.model;
    let (controller, store) = coin_modules::model::load_controller(&modules.module("controller", None), &Device::Cpu, true, m, 0).unwrap();
    let (head, _) = coin_modules::model::load_action_head(&modules.module("action_head", Some("cardinals")), &Device::Cpu, true).unwrap();
    let (grid, _) = coin_modules::model::load_perception(&modules.module("perception", Some("grid")), &Device::Cpu, true).unwrap();
    assert_eq!(remote.describe().unwrap().weights_sha256, store.digest(), "the controller serves the weights of its checkpoint");

    let encoder = BatchEncoder::new(coin_modules::CoinTokenizer::from_file(&run.tokenizer()).unwrap(), m.image_size).unwrap().for_pointer_of(m);
    let combo: Combination = "grid:cardinals:go_to".parse().unwrap();
    let set = SampleSet::load_first(&Dataset::open(&goto_data()).unwrap(), &[combo], &encoder, Some(8)).unwrap();
    let items: Vec<_> = (0..set.samples.len().min(24)).map(|i| set.item(i)).collect();
    let batch = encoder.encode(&items).unwrap();
    let obs = grid.observe(&batch.groups[0].1, &Device::Cpu, m.pointer).unwrap();
    assert_eq!(obs.slots.is_some(), m.pointer);

    // Autograd through the frozen controller and head.
    let x = Var::from_tensor(&obs.joined().unwrap()).unwrap();
    let at = Observation::split(x.as_tensor(), m.obs_tokens, obs.slots.as_ref().map(|(_, mask)| mask.clone())).unwrap();
    let (emb, pointer) = controller.forward_observed(&at, &batch.prompts).unwrap();
    let logits = head.forward(&emb).unwrap();
    let targets = Tensor::from_slice(&batch.targets, batch.rows(), &Device::Cpu).unwrap();
    let mut loss = (candle_nn::loss::cross_entropy(&logits, &targets).unwrap() * batch.rows() as f64).unwrap();
    if let Some(p) = &pointer {
        let term = coin_modules::pointer::batch_loss(p, &batch, m.pointer_loss).unwrap().expect("a GoTo names a cell of Grid");
        loss = (loss + (term * batch.rows() as f64).unwrap()).unwrap();
    }
    let want = loss.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let want_loss = loss.to_scalar::<f32>().unwrap() as f64;

    // The same through the graph's services: forward, head, vector–Jacobian product.
    let (total, _, got) = loss_grad(&mut remote, &obs, &batch, m.pointer_loss).unwrap();
    let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!((total - want_loss).abs() <= 1e-5 * want_loss.abs(), "loss {total} vs {want_loss}");
    let err = relative_error(&want, &got);
    assert!(err <= 1e-5, "∂loss/∂obs: relative error {err}");
    assert!(want.iter().any(|v| v.abs() > 1e-6), "the gradient is not trivially zero");
    if m.pointer {
        let slots = &want[batch.rows() * m.obs_tokens * manifest.config.d()..];
        assert!(slots.iter().any(|v| v.abs() > 1e-6), "the slots get a gradient");
    }

    // Bad requests are answered with the reason, and the services go on.
    use coin_modules::plug::FrozenRest;
    let (emb, _) = remote.forward(&obs, &batch.prompts, &batch.action_spaces).unwrap();
    let e = remote.head(ActionSpace::Cardinals, &emb, &vec![99; batch.rows()]).err().unwrap().to_string();
    assert!(e.contains("action 99"), "{e}");
    let e = remote.head(ActionSpace::MoveNw, &emb, &batch.targets).err().unwrap().to_string();
    assert!(e.contains("no action head for move_nw"), "{e}");
    let wrong = Tensor::zeros((batch.rows(), 1, 1), candle_core::DType::F32, &Device::Cpu).unwrap();
    let e = remote.vjp(&obs, &batch.prompts, &batch.action_spaces, &wrong, None).err().unwrap().to_string();
    assert!(e.contains("upstream gradient"), "{e}");
    // What a controller with a pointer needs, or one without refuses: the other kind of rows.
    let other = match &obs.slots {
        Some(_) => Observation { pooled: obs.pooled.clone(), slots: None },
        None => grid.observe(&batch.groups[0].1, &Device::Cpu, true).unwrap(),
    };
    let e = remote.forward(&other, &batch.prompts, &batch.action_spaces).err().unwrap().to_string();
    assert!(e.contains("pointer"), "{e}");
    assert!(loss_grad(&mut remote, &obs, &batch, m.pointer_loss).is_ok());
    // The token table a new Text or Symbol module starts from is the controller's own.
    let table = remote.token_embeddings().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(table, controller.token_embeddings().flatten_all().unwrap().to_vec1::<f32>().unwrap());

    signal(child.id(), "INT");
    let _ = child.wait().unwrap();
    drop(log);
    drop(remote);
    assert_graph_gone(&graph);
}

#[test]
fn a_module_trained_against_the_live_graph_plugs_in_while_the_other_spaces_keep_stepping() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("train");
    // Untrained grid and text combinations play all 100 steps of each episode: they keep the
    // graph busy while the list module trains.
    let others = "grid:rotations:bring_shape,text:move_nw:pickup_n";
    let combos = format!("{others},list:cardinals:go_to");
    let extra = ["--unplugged", "list", "--unserved-timeout", "600"];
    let (mut child, log, mut remote) = started(&graph, &combos, 150, &extra, &dir.path().join("graph.jsonl"));
    let weights = remote.describe().unwrap().weights_sha256;
    assert_eq!(remote.served().unwrap()[ObservationSpace::List.index()], 0, "list starts unplugged");

    let (grid, text, list) = (ObservationSpace::Grid.index(), ObservationSpace::Text.index(), ObservationSpace::List.index());
    let before = progress(&remote);
    assert_eq!(before.waiting, 150, "the list episodes wait for a module: {before:?}");
    let mut trainer = coin()
        .args(["plug", "train", "--space", "list", "--graph", &graph, "--epochs", "2", "--episodes", "100", "--watch", "0"])
        .arg("--data")
        .arg(goto_data())
        .arg("--out")
        .arg(dir.path().join("plug-list"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut trainer_log = Log::of(&mut trainer);
    let mut trainer = KillOnDrop(trainer);
    trainer_log.wait_for("epoch 2:", Duration::from_secs(300));
    let trained = progress(&remote);
    trainer_log.wait_for("plugged in: list", Duration::from_secs(60));
    assert!(trainer.wait().unwrap().success(), "{}", trainer_log.rest());
    assert!(trained.steps_by_space[grid] > before.steps_by_space[grid] + 200, "grid kept stepping during training: {before:?} → {trained:?}");
    assert!(trained.steps_by_space[text] > before.steps_by_space[text] + 200, "text kept stepping during training: {before:?} → {trained:?}");
    assert_eq!(trained.steps_by_space[list], 0, "no list step before the plug");

    progress_until(&remote, "list episodes play", |p| p.steps_by_space[list] > 0);
    assert_eq!(remote.describe().unwrap().weights_sha256, weights, "the controller's weights are bit-identical after serving the trainer");
    let status = child.wait().unwrap();
    let text_log = log.rest();
    assert!(status.success(), "{text_log}");
    let last = text_log.lines().rev().find(|l| l.contains("episodes,")).unwrap_or("");
    assert!(!text_log.contains("messages refused"), "{text_log}");
    // The grid and text episodes are exactly the in-process evaluator's: no step was lost.
    let got = std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap();
    let expected = eval_episodes(others, 150, &dir.path().join("eval.jsonl"));
    let played: String = got.lines().filter(|l| !l.contains("list:")).map(|l| format!("{l}\n")).collect();
    assert_eq!(played, expected, "the training changed the other spaces' episodes ({last})");
    assert_eq!(got.lines().filter(|l| l.contains("list:")).count(), 150, "every list episode was played");
    drop(remote);
    assert_graph_gone(&graph);
}

/// The share of `batch`'s rows with a target whose pointer, reading `module`'s slots, points
/// at a target slot.
fn pointed_at(
    controller: &coin_modules::controller::Controller,
    module: &coin_modules::perception::PerceptionModule,
    batch: &coin_modules::batch::Batch,
) -> f64 {
    let obs = module.observe(&batch.groups[0].1, &Device::Cpu, true).unwrap();
    let (_, logits) = controller.forward_observed(&obs, &batch.prompts).unwrap();
    let best = logits.unwrap().argmax(1).unwrap().to_vec1::<u32>().unwrap();
    let (rows, slots) = batch.pointer_targets.as_ref().unwrap();
    rows.iter().zip(slots).filter(|&(&r, s)| s.contains(&best[r])).count() as f64 / rows.len().max(1) as f64
}

/// A Grid module trained against a live graph whose controller points (the pointer's loss
/// coming back through the gradient services) learns to be pointed at: on GoTo episodes it
/// did not learn from, the frozen pointer finds the named cell among its slots.
#[test]
fn a_module_trained_against_a_pointing_graph_learns_to_be_pointed_at() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("pointed");
    let extra = ["--unplugged", "grid", "--unserved-timeout", "600"];
    let (mut child, log, remote) =
        started_run(pointer_run(), &graph, "text:cardinals:go_to,grid:cardinals:go_to", 100, &extra, &dir.path().join("graph.jsonl"));
    let out = dir.path().join("plug-grid");
    plug(&[
        "train",
        "--space",
        "grid",
        "--graph",
        &graph,
        "--epochs",
        "3",
        "--episodes",
        "100",
        "--watch",
        "0",
        "--data",
        &goto_data().display().to_string(),
        "--out",
        &out.display().to_string(),
    ]);

    let run = RunDir(pointer_run().to_path_buf());
    let manifest = RunManifest::read(&run).unwrap();
    let m = &manifest.config.model;
    let modules = manifest.modules(&run).unwrap();
    let (controller, _) = coin_modules::model::load_controller(&modules.module("controller", None), &Device::Cpu, true, m, 0).unwrap();
    let plugged_run = RunDir(out);
    let plugged_manifest = RunManifest::read(&plugged_run).unwrap();
    let (plugged, _) =
        coin_modules::model::load_perception(&plugged_manifest.modules(&plugged_run).unwrap().module("perception", Some("grid")), &Device::Cpu, true).unwrap();
    let (own, _) = coin_modules::model::load_perception(&modules.module("perception", Some("grid")), &Device::Cpu, true).unwrap();
    let fresh = {
        let store = coin_modules::params::ParamStore::seeded("perception.grid", 7, &Device::Cpu);
        coin_modules::perception::PerceptionModule::new(
            store.var_builder(),
            ObservationSpace::Grid,
            manifest.config.d(),
            manifest.config.controller.vocab_size,
            m,
        )
        .unwrap()
    };

    // Episodes 200..240 of the GoTo data: neither module learned from them.
    let encoder = BatchEncoder::new(coin_modules::CoinTokenizer::from_file(&run.tokenizer()).unwrap(), m.image_size).unwrap().for_pointer_of(m);
    let set = SampleSet::load_first(&Dataset::open(&goto_data()).unwrap(), &["grid:cardinals:go_to".parse().unwrap()], &encoder, Some(240)).unwrap();
    let held: Vec<_> = (0..set.samples.len()).filter(|&i| set.samples[i].episode >= 200).map(|i| set.item(i)).collect();
    let batch = encoder.encode(&held).unwrap();
    let (plugged, own, fresh) = (pointed_at(&controller, &plugged, &batch), pointed_at(&controller, &own, &batch), pointed_at(&controller, &fresh, &batch));
    // Measured: 0.46 plugged, 0.44 the graph's own module (a short training), 0 fresh.
    assert!(own >= 0.25, "the pointer run's own Grid module is pointed at the named cell: {own}");
    assert!(plugged >= 0.8 * own && plugged >= fresh + 0.2, "the plugged module {plugged}, a fresh one {fresh}, the graph's own {own}");

    assert!(child.wait().unwrap().success(), "{}", log.rest());
    drop(remote);
    assert_graph_gone(&graph);
}

#[test]
fn replacing_removing_and_killing_a_module_under_load_lose_no_episode() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("swap");
    let combos = "grid:cardinals:go_to,grid:rotations:bring_shape,text:move_nw:pickup_n";
    let (mut child, mut log, mut remote) = started(&graph, combos, 150, &["--unserved-timeout", "600"], &dir.path().join("graph.jsonl"));
    let grid = ObservationSpace::Grid.index();
    let run = tiny_run().display().to_string();
    let load = ["load", "--space", "grid", "--graph", &graph, "--watch", "0", "--run", &run];

    // Replace: the launcher's grid module hands over to a new one and ends.
    let first = remote.served().unwrap()[grid];
    assert_ne!(first, 0);
    plug(&load);
    let second = remote.served().unwrap()[grid];
    assert!(second != 0 && second != first, "replaced: {first:#x} → {second:#x}");
    log.wait_for("process 'perception-grid' ended: exit status: 0", Duration::from_secs(30));
    let p = progress_until(&remote, "grid steps from the new module", |p| p.steps_by_space[grid] > 0);

    // Remove: the grid episodes stop and wait.
    plug(&["remove", "--space", "grid", "--graph", &graph]);
    let stopped = progress_until(&remote, "grid episodes waiting", |q| q.waiting > 0 && q.steps > p.steps);
    std::thread::sleep(Duration::from_millis(800));
    let later = progress(&remote);
    assert!(later.steps_by_space[grid] <= stopped.steps_by_space[grid] + 64, "grid stops stepping once removed: {stopped:?} → {later:?}");
    assert_eq!(remote.served().unwrap()[grid], 0);

    // Plugged in again, then killed mid-step: its space is unplugged and its episodes wait.
    plug(&load);
    progress_until(&remote, "grid steps again", |q| q.steps_by_space[grid] > later.steps_by_space[grid] + 100);
    let pid = graph_process(&graph, &["perception", "grid"]).expect("the plugged grid module");
    signal(pid, "KILL");
    progress_until(&remote, "the dead module's space unplugged", |q| q.interrupted > stopped.interrupted && q.waiting > 0);
    assert_eq!(remote.served().unwrap()[grid], 0, "a dead module's space is unplugged");
    plug(&load);

    let status = child.wait().unwrap();
    let text = log.rest();
    assert!(status.success(), "{text}");
    let got = std::fs::read_to_string(dir.path().join("graph.jsonl")).unwrap();
    let expected = eval_episodes(combos, 150, &dir.path().join("eval.jsonl"));
    assert_eq!(got, expected, "replacing, removing and killing the module changed the episodes");
    drop(remote);
    assert_graph_gone(&graph);
}

#[test]
fn a_space_without_a_module_ends_its_episodes_as_unserved_not_in_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    let graph = graph_name("unserved");
    let out = launch(
        tiny_run(),
        &graph,
        "grid:cardinals:go_to,text:cardinals:go_to",
        20,
        &["--unplugged", "text", "--unserved-timeout", "3"],
        &dir.path().join("e.jsonl"),
    )
    .stdout(Stdio::null())
    .output()
    .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("20 episodes were never served"), "{err}");
    let got = std::fs::read_to_string(dir.path().join("e.jsonl")).unwrap();
    assert_eq!(got.lines().filter(|l| l.contains("grid:")).count(), 20, "the served space played every episode");
    assert_graph_gone(&graph);
}
