//! Tests of the assembled model: gradients reach every parameter, checkpoints round-trip
//! bit-exactly, frozen modules stay put, rows do not depend on their batch.

mod gpt2_reference;

use std::collections::BTreeSet;
use std::sync::OnceLock;

use candle_core::{Device, Tensor};
use coin_env::{ActionSpace, Combination, Episode, ObservationSpace, Split, State};

use crate::batch::{Batch, BatchEncoder, Item};
use crate::config::{Preset, RunConfig};
use crate::model::{CoinModel, Learning, Source};
use crate::perception::ObsInput;
use crate::pointer::PointerRead;
use crate::tokenizer::CoinTokenizer;

pub fn tokenizer() -> &'static CoinTokenizer {
    static T: OnceLock<CoinTokenizer> = OnceLock::new();
    T.get_or_init(|| CoinTokenizer::train_world().unwrap())
}

pub fn tiny_config() -> RunConfig {
    Preset::Tiny.config(tokenizer().vocab_size())
}

pub fn all_spaces() -> (BTreeSet<ObservationSpace>, BTreeSet<ActionSpace>) {
    (ObservationSpace::ALL.iter().copied().collect(), ActionSpace::ALL.iter().copied().collect())
}

/// States from episodes of every combination, some with objects held, with the expert's actions
/// and subgoals.
/// A state of a combination, its instruction's tokens, the expert's action and its subgoal.
pub type Row = (Combination, State, Vec<u32>, u8, Option<u8>);

pub struct Rows {
    pub states: Vec<Row>,
}

impl Rows {
    pub fn new(per_combo: usize) -> Rows {
        let t = tokenizer();
        let mut states: Vec<Row> = Vec::new();
        for (k, combo) in Combination::all().enumerate() {
            let e = Episode::sample(combo, Split::Train.seed(k as u64));
            let actions = e.expert_actions();
            let mut s = e.initial;
            let instr = t.encode(&e.instruction.text()).unwrap();
            for (step, &a) in actions.iter().enumerate() {
                if step % (actions.len() / per_combo.max(1)).max(1) == 0 && states.iter().filter(|(c, ..)| *c == combo).count() < per_combo {
                    let subgoal = coin_env::subgoal(&s, &e.instruction, combo.action).map(|p| p.cell() as u8);
                    states.push((combo, s, instr.clone(), a, subgoal));
                }
                coin_env::rules::apply(&mut s, combo.action.action(a).unwrap());
            }
        }
        Rows { states }
    }

    pub fn items(&self) -> Vec<Item<'_>> {
        self.states
            .iter()
            .map(|(c, s, instr, a, subgoal)| Item {
                obs: c.obs,
                action: c.action,
                state: s,
                instruction: instr,
                obs_tokens: None,
                target: *a,
                subgoal: *subgoal,
            })
            .collect()
    }
}

pub fn encoder() -> BatchEncoder {
    BatchEncoder::new(tokenizer().clone(), 64).unwrap()
}

fn batch(rows: &Rows) -> Batch {
    encoder().encode(&rows.items()).unwrap()
}

/// The preset's configuration, one with every model option the paper lacks switched on, and
/// one with the image CNN on raw pixels.
fn every_variant() -> Vec<RunConfig> {
    let mut all_on = tiny_config();
    let m = &mut all_on.model;
    m.token_order = crate::controller::TokenOrder::PromptFirst;
    (m.zero_encoder_biases, m.encoder_norm, m.token_embedding_scale, m.state_loss, m.align_loss, m.subgoal_loss) = (true, true, 50.0, 1.0, 1.0, 1.0);
    m.action_query_std = Some(0.0);
    m.prefix_attention = true;
    (m.fixed_positions, m.film) = (true, true);
    (m.pointer, m.pointer_loss) = (true, 1.0);
    let mut token = all_on.clone();
    (token.model.pointer_read, token.model.adapter_competition) = (PointerRead::Token, true);
    let mut cnn = tiny_config();
    (cnn.model.image_encoder, cnn.model.image_subtract_background) = (crate::perception::image::ImageBackbone::Cnn, false);
    vec![tiny_config(), all_on, token, cnn]
}

#[test]
fn every_trainable_tensor_gets_a_nonzero_gradient() {
    let (obs, act) = all_spaces();
    let rows = Rows::new(2);
    for cfg in every_variant() {
        let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
        let encoder = encoder().for_losses_of(&cfg.model);
        let b = encoder.encode(&rows.items()).unwrap();
        let (loss, _) = model.loss(&b).unwrap();
        let grads = loss.backward().unwrap();
        let mut missing = Vec::new();
        for (name, var) in model.trainable() {
            // The pointer's output projection starts at zero, so its values learn from the
            // second step on.
            if name.starts_with("controller/pointer.value.") && cfg.model.pointer_read == PointerRead::Output {
                continue;
            }
            match grads.get(var.as_tensor()) {
                Some(g) => {
                    let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
                    if !(norm > 0.0 && norm.is_finite()) {
                        missing.push(format!("{name} (norm {norm})"));
                    }
                }
                None => missing.push(format!("{name} (none)")),
            }
        }
        assert!(model.trainable().len() > 60);
        assert!(missing.is_empty(), "no gradient for: {missing:?} with {:?}", cfg.model);
    }
}

#[test]
fn the_alignment_loss_moves_the_other_spaces_toward_grid_and_not_grid() {
    let mut cfg = tiny_config();
    cfg.model.align_loss = 1.0;
    let (obs, act) = all_spaces();
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let rows = Rows::new(1);
    let mut encoder = encoder();
    let plain = model.loss(&encoder.encode(&rows.items()).unwrap()).unwrap().0;
    encoder.grid_anchor = true;
    let b = encoder.encode(&rows.items()).unwrap();
    let (anchor_rows, _) = b.grid_anchor.as_ref().unwrap();
    assert_eq!(anchor_rows.len(), b.rows() - rows.states.iter().filter(|(c, ..)| c.obs == ObservationSpace::Grid).count());
    assert!(anchor_rows.iter().all(|&r| rows.states[b.order[r]].0.obs != ObservationSpace::Grid));
    // The same batch with and without the anchors: the difference is the alignment term.
    let align = (model.loss(&b).unwrap().0 - plain).unwrap();
    assert!(align.to_scalar::<f32>().unwrap() > 0.0);
    let grads = align.backward().unwrap();
    let norm = |prefix: &str| -> f32 {
        (model.trainable().iter().filter(|(n, _)| n.starts_with(prefix)))
            .filter_map(|(_, v)| grads.get(v.as_tensor()))
            .map(|g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
            .sum()
    };
    for space in ["perception:text", "perception:symbol", "perception:list", "perception:top_view", "perception:side_view"] {
        assert!(norm(space) > 0.0, "{space} gets no gradient from the alignment");
    }
    assert!(norm("perception:grid") <= 1e-9 * norm("perception:text"), "the alignment moved Grid: {}", norm("perception:grid"));
    assert!(norm("controller") <= 1e-9 * norm("perception:text"), "the alignment moved the controller");
}

/// A module with FiLM plays where it is given the instruction, and is refused by name where
/// it is not (a perception process of the graph, which has none to give).
#[test]
fn a_module_that_reads_the_instruction_is_refused_without_one() {
    let mut cfg = tiny_config();
    cfg.model.film = true;
    let (obs, act) = all_spaces();
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let b = encoder().encode(&Rows::new(1).items()).unwrap();
    assert_eq!(model.logits(&b).unwrap().iter().map(|(_, rows, _)| rows.len()).sum::<usize>(), b.rows());
    for (space, input) in &b.groups {
        assert!(model.perception[space].reads_instruction());
        let err = model.perception[space].observe(input, &Device::Cpu, false).unwrap_err().to_string();
        assert!(err.contains("model.film") && err.contains(space.name()), "{err}");
    }
}

#[test]
fn frozen_modules_get_no_gradient_and_stay_out_of_the_graph() {
    let cfg = tiny_config();
    let (obs, act) = all_spaces();
    let learning = Learning { train: None, freeze: vec!["controller".parse().unwrap(), "action_heads".parse().unwrap()] };
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &learning, &Device::Cpu).unwrap();
    let names: Vec<String> = model.trainable().into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().all(|n| n.starts_with("perception:")), "{names:?}");
    let only = Learning { train: Some(vec!["adapter:side_view".parse().unwrap()]), freeze: vec![] };
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &only, &Device::Cpu).unwrap();
    let names: Vec<String> = model.trainable().into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().all(|n| n.starts_with("perception:side_view/adapter.")), "{names:?}");
    assert!(names.contains(&"perception:side_view/adapter.queries".to_string()) && names.len() == 4, "{names:?}");
    let rows = Rows::new(1);
    let (loss, _) = model.loss(&batch(&rows)).unwrap();
    let grads = loss.backward().unwrap();
    // Only the two adapter tensors (and the activations that lead to them) are in the graph.
    for (id, store) in &model.stores {
        for (name, var) in store.vars() {
            let has = grads.get(var.as_tensor()).is_some();
            let learns = id.name() == "perception:side_view" && name.starts_with("adapter.");
            assert_eq!(has, learns, "{} {name}", id.name());
        }
    }
}

#[test]
fn the_same_seed_gives_bit_identical_weights_and_outputs() {
    let cfg = tiny_config();
    let (obs, act) = all_spaces();
    let a = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let b = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    for ((ia, sa), (_, sb)) in a.stores.iter().zip(&b.stores) {
        for ((n, va), (_, vb)) in sa.vars().iter().zip(sb.vars()) {
            let (x, y) = (va.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vb.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            assert!(x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()), "{} {n}", ia.name());
        }
    }
    let mut other = cfg.clone();
    other.train.seed = 1;
    let c = CoinModel::build(&other, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let w = |m: &CoinModel| m.stores.values().next().unwrap().vars().values().next().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_ne!(w(&a), w(&c));
}

#[test]
fn save_then_load_is_bit_exact_and_modules_load_alone() {
    for cfg in every_variant() {
        save_then_load(&cfg);
    }
}

/// A fresh pointer's output projection is zero and its read changes nothing; this draws it
/// (deterministically), so that what the pointer reads shows in the logits.
fn with_live_pointer(model: CoinModel) -> CoinModel {
    if model.controller.pointer.as_ref().is_some_and(|p| p.read() == PointerRead::Output) {
        let d = model.config.d();
        let w = (Tensor::arange(0f32, (d * d) as f32, &Device::Cpu).unwrap().sin().unwrap() * 0.2).unwrap().reshape((d, d)).unwrap();
        model.stores[&crate::model::ModuleId::Controller].set("pointer.out.weight", &w).unwrap();
    }
    model
}

fn save_then_load(cfg: &RunConfig) {
    let (obs, act) = all_spaces();
    let rows = Rows::new(1);
    let b = batch(&rows);
    let bits = |m: &CoinModel| -> Vec<u32> {
        m.logits(&b).unwrap().iter().flat_map(|(_, _, l)| l.flatten_all().unwrap().to_vec1::<f32>().unwrap()).map(f32::to_bits).collect()
    };
    let model = CoinModel::build(cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let fresh = bits(&model);
    let model = with_live_pointer(model);
    let projected = cfg.model.pointer && cfg.model.pointer_read == PointerRead::Output;
    assert_eq!(fresh != bits(&model), projected, "a live pointer's read reaches the logits");
    let dir = tempfile::tempdir().unwrap();
    let run = crate::checkpoint::ModuleDir(dir.path().to_path_buf());
    model.save(&run).unwrap();
    let back = CoinModel::build(cfg, &obs, &act, Source::Run { dir: &run, fill: false }, &Learning::default(), &Device::Cpu).unwrap();
    assert_eq!(bits(&model), bits(&back));
    let (head, _) = crate::model::load_action_head(&run.module("action_head", Some("rotations")), &Device::Cpu, true).unwrap();
    assert_eq!(head.space, ActionSpace::Rotations);
    let (p, _) = crate::model::load_perception(&run.module("perception", Some("top_view")), &Device::Cpu, true).unwrap();
    assert_eq!(p.space, ObservationSpace::TopView);
    // The controller alone keeps its token order and mask.
    let (c, _) = crate::model::load_controller(&run.module("controller", None), &Device::Cpu, true, &Preset::Tiny.config(0).model, 0).unwrap();
    assert_eq!(c.token_order, cfg.model.token_order);
    assert_eq!(c.prefix_attention, cfg.model.prefix_attention);
    assert_eq!(c.pointer.as_ref().map(|p| p.read()), cfg.model.pointer.then_some(cfg.model.pointer_read));
}

#[test]
fn a_row_does_not_depend_on_the_rest_of_its_batch() {
    for cfg in every_variant() {
        row_independence(&cfg);
    }
}

fn row_independence(cfg: &RunConfig) {
    let (obs, act) = all_spaces();
    let model = with_live_pointer(CoinModel::build(cfg, &obs, &act, Source::Fresh, &Learning::none(), &Device::Cpu).unwrap());
    let rows = Rows::new(2);
    let items = rows.items();
    let all = encoder().encode(&items).unwrap();
    let full = model.logits(&all).unwrap();
    // Each row alone gives the same logits as within the whole batch (within float noise).
    for (k, item) in items.iter().enumerate().step_by(37) {
        let alone = model.logits(&encoder().encode(std::slice::from_ref(item)).unwrap()).unwrap();
        let row = all.order.iter().position(|&i| i == k).unwrap();
        let (_, rs, logits) = full.iter().find(|(_, rs, _)| rs.contains(&row)).unwrap();
        let at = rs.iter().position(|&r| r == row).unwrap();
        let a = logits.get(at).unwrap().to_vec1::<f32>().unwrap();
        let b = alone[0].2.get(0).unwrap().to_vec1::<f32>().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-4 * (1.0 + x.abs()), "row {k}: {a:?} vs {b:?}");
        }
    }
}

#[test]
fn image_modules_take_a_frozen_resnet18_trunk_from_torchvision_weights() {
    use std::collections::HashMap;
    // A ResNet-18 checkpoint with torchvision's names and shapes (random values), as a user
    // would convert one: the trunk up to layer3 plus what the module does not use.
    let dev = Device::Cpu;
    let mut t: HashMap<String, candle_core::Tensor> = HashMap::new();
    let mut add = |name: String, shape: &[usize]| {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.13).sin() * 0.05).collect();
        t.insert(name, candle_core::Tensor::from_vec(v, shape, &dev).unwrap());
    };
    let bn = |add: &mut dyn FnMut(String, &[usize]), p: &str, c: usize| {
        for f in ["weight", "bias", "running_mean"] {
            add(format!("{p}.{f}"), &[c]);
        }
        add(format!("{p}.running_var"), &[c]);
    };
    add("conv1.weight".into(), &[64, 3, 7, 7]);
    bn(&mut add, "bn1", 64);
    for (l, (ci, co)) in [(64, 64), (64, 128), (128, 256), (256, 512)].into_iter().enumerate() {
        for b in 0..2 {
            let p = format!("layer{}.{b}", l + 1);
            let cin = if b == 0 { ci } else { co };
            add(format!("{p}.conv1.weight"), &[co, cin, 3, 3]);
            bn(&mut add, &format!("{p}.bn1"), co);
            add(format!("{p}.conv2.weight"), &[co, co, 3, 3]);
            bn(&mut add, &format!("{p}.bn2"), co);
            if b == 0 && ci != co {
                add(format!("{p}.downsample.0.weight"), &[co, ci, 1, 1]);
                bn(&mut add, &format!("{p}.downsample.1"), co);
            }
        }
    }
    add("fc.weight".into(), &[1000, 512]);
    // Running variances must be positive.
    for (k, v) in t.iter_mut() {
        if k.ends_with("running_var") {
            *v = (v.abs().unwrap() + 1.0).unwrap();
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    crate::checkpoint::write_safetensors(&t, &path).unwrap();

    let mut cfg = tiny_config();
    cfg.model.resnet18_weights = Some(path.display().to_string());
    let obs: BTreeSet<_> = [ObservationSpace::TopView].into_iter().collect();
    let act: BTreeSet<_> = [ActionSpace::Cardinals].into_iter().collect();
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let names: Vec<String> = model.trainable().into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().all(|n| !n.contains("backbone")), "the trunk does not learn");
    assert!(names.iter().any(|n| n.contains("encoder.proj")), "its projection does");
    let rows = Rows::new(1);
    let items: Vec<_> = rows.items().into_iter().filter(|i| i.obs == ObservationSpace::TopView && i.action == ActionSpace::Cardinals).collect();
    let b = encoder().encode(&items).unwrap();
    let (loss, _) = model.loss(&b).unwrap();
    let grads = loss.backward().unwrap();
    for (n, v) in model.trainable() {
        assert!(grads.get(v.as_tensor()).is_some(), "{n}");
    }
    // Saved and loaded alone, the module brings its trunk along.
    let out = tempfile::tempdir().unwrap();
    model.save(&crate::checkpoint::ModuleDir(out.path().to_path_buf())).unwrap();
    let (m, store) = crate::model::load_perception(&out.path().join("perception/top_view"), &Device::Cpu, true).unwrap();
    assert_eq!(m.space, ObservationSpace::TopView);
    assert!(store.vars().keys().any(|k| k == "encoder.backbone.layer3.1.bn2.running_var"));
}

/// With and without a pointer: a plugged module's gradients, chained from the frozen
/// modules' answers over what it sends (the slots too), are the in-process ones.
#[test]
fn gradients_through_the_frozen_controller_and_heads_equal_in_process_autograd() {
    use crate::perception::Observation;
    use crate::plug::{LocalRest, loss_grad};
    for pointer in [false, true] {
        let mut cfg = tiny_config();
        (cfg.model.pointer, cfg.model.pointer_loss) = (pointer, if pointer { 0.7 } else { 0.0 });
        let (obs, act) = all_spaces();
        let learning = Learning { train: None, freeze: vec!["controller".parse().unwrap(), "action_heads".parse().unwrap()] };
        let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &learning, &Device::Cpu).unwrap();
        let rows = Rows::new(1);
        let b = encoder().for_pointer_of(&cfg.model).encode(&rows.items()).unwrap();
        assert_eq!(b.pointer_targets.as_ref().is_some_and(|(r, _)| !r.is_empty()), pointer, "the pointer's term is in the loss");
        let (loss, _) = model.loss(&b).unwrap();
        let reference = loss.backward().unwrap();

        // The same loss, assembled from the frozen modules' answers.
        let parts: Vec<Observation> = b.groups.iter().map(|(s, input)| model.perception[s].observe(input, &Device::Cpu, pointer).unwrap()).collect();
        let sent = Observation::cat(&parts).unwrap();
        assert_eq!(sent.slots.is_some(), pointer);
        let n = b.rows();
        let mut rest = LocalRest { controller: &model.controller, heads: &model.heads };
        let (total, _, d_obs) = loss_grad(&mut rest, &sent.detach(), &b, cfg.model.pointer_loss).unwrap();
        let loss_ref = loss.to_scalar::<f32>().unwrap() as f64;
        assert!((total / n as f64 - loss_ref).abs() <= 1e-5 * loss_ref.abs(), "pointer {pointer}: {} vs {loss_ref}", total / n as f64);
        let d_obs = (d_obs / n as f64).unwrap();
        let chained = (sent.joined().unwrap() * d_obs).unwrap().sum_all().unwrap().backward().unwrap();
        let trainable = model.trainable();
        assert!(trainable.len() > 30, "{} tensors", trainable.len());
        assert_same_gradients(&reference, &chained, &trainable, &format!("pointer {pointer}"));
    }
}

/// Every variable's gradient in `got` is `want`'s, to a relative 1e-5.
fn assert_same_gradients(want: &candle_core::backprop::GradStore, got: &candle_core::backprop::GradStore, vars: &[(String, candle_core::Var)], what: &str) {
    for (name, var) in vars {
        let want = want.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = got.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let diff: f32 = want.iter().zip(&got).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        let norm: f32 = want.iter().map(|a| a * a).sum::<f32>().sqrt();
        assert!(diff <= 1e-5 * norm.max(1e-12), "{what}, {name}: relative error {}", diff / norm);
    }
}

/// A module trained against the frozen rest of an agent learns from the loss the agent's own
/// modules learned from, the state loss through the agent's saved and reloaded state decoder
/// included: the same value and the same gradients as in process.
#[test]
fn a_plugged_module_learns_from_the_agent_s_own_loss_the_state_loss_included() {
    use crate::model::{ModuleId, PerceptionConfig, load_state_decoder};
    use crate::plug::{LocalRest, PluggedModule};
    use crate::train::Trainee;
    let mut cfg = tiny_config();
    (cfg.model.pointer, cfg.model.pointer_loss, cfg.model.state_loss) = (true, 0.7, 0.5);
    (cfg.model.align_loss, cfg.model.subgoal_loss, cfg.model.film) = (0.0, 0.0, false);
    let space = ObservationSpace::List;
    let learning = Learning { train: None, freeze: vec!["controller".parse().unwrap(), "action_heads".parse().unwrap()] };
    let model = CoinModel::build(&cfg, &BTreeSet::from([space]), &all_spaces().1, Source::Fresh, &learning, &Device::Cpu).unwrap();
    let rows = Rows::new(1);
    let items: Vec<Item> = rows.items().into_iter().filter(|i| i.obs == space).collect();
    let b = encoder().for_losses_of(&cfg.model).encode(&items).unwrap();
    assert!(b.state_targets.is_some(), "the batch carries the state targets");
    let (loss, _) = model.loss(&b).unwrap();
    let reference = loss.backward().unwrap();

    let saved = tempfile::tempdir().unwrap();
    model.save(&crate::checkpoint::ModuleDir(saved.path().to_path_buf())).unwrap();
    let decoder = load_state_decoder(&saved.path().join("state_decoder"), &Device::Cpu).unwrap();
    let store = model.stores[&ModuleId::Perception(space)].clone();
    let config = PerceptionConfig { space, d: cfg.d(), vocab_size: cfg.controller.vocab_size, model: cfg.model.clone() };
    let mut rest = LocalRest { controller: &model.controller, heads: &model.heads };
    let mut plugged = PluggedModule { module: model.perception[&space].clone(), store: store.clone(), config, rest: &mut rest, state_decoder: Some(&decoder) };
    let (got, _) = plugged.loss(&b).unwrap();
    let (want, got_value) = (loss.to_scalar::<f32>().unwrap(), got.to_scalar::<f32>().unwrap());
    assert!((got_value - want).abs() <= 1e-5 * want.abs(), "{got_value} vs {want}");
    let chained = got.backward().unwrap();
    let trainable = store.trainable();
    assert!(trainable.len() > 4, "{} tensors", trainable.len());
    assert_same_gradients(&reference, &chained, &trainable, "the plugged module");
    // Without the decoder the loss lacks the state term.
    plugged.state_decoder = None;
    let without = plugged.loss(&b).unwrap().0.to_scalar::<f32>().unwrap();
    assert!(want - without > 1e-3, "the state term: {want} with, {without} without");
}

/// A fresh `tiny` model over every space, and a GoTo and an object task to play.
fn untrained_agent_and_two_combinations() -> (CoinModel, Vec<Combination>) {
    let (obs, act) = all_spaces();
    let model = CoinModel::build(&tiny_config(), &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    (model, ["grid:cardinals:go_to", "text:rotations:pickup_color"].iter().map(|c| c.parse().unwrap()).collect())
}

#[test]
fn every_failure_of_an_untrained_greedy_agent_is_counted_as_a_loop() {
    // An untrained agent's action is some fixed function of the state, so within 100 steps it
    // comes back to a state it was in (all but surely: the world has a few hundred states per
    // episode) and then goes round to the step limit. Its successes, if any, are not loops.
    let (model, combos) = untrained_agent_and_two_combinations();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let (report, records) =
        crate::eval::evaluate(&model, &encoder(), &combos, 6, &BTreeSet::new(), 4, crate::eval::Policy::Greedy, &mut |_, _| {}, &stop).unwrap();
    let failed = records.iter().filter(|r| !r.success).count();
    assert!(failed > 0, "an untrained agent failed nothing: {report:?}");
    assert!(records.iter().filter(|r| !r.success).all(|r| r.steps == coin_env::MAX_STEPS), "a failure ends at the step limit");
    assert_eq!(report.failures_looped(), Some((failed, failed)), "{report:?}");
    for (k, c) in report.combos.iter().enumerate() {
        assert_eq!(c.looped, Some(records.iter().filter(|r| r.combo == k && !r.success).count()), "{c:?}");
    }
}

#[test]
fn a_sampled_policy_plays_the_same_episodes_however_they_are_batched() {
    use crate::eval::{Policy, evaluate};
    let (model, combos) = untrained_agent_and_two_combinations();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let play = |parallel, policy| {
        let (_, mut records) = evaluate(&model, &encoder(), &combos, 5, &BTreeSet::new(), parallel, policy, &mut |_, _| {}, &stop).unwrap();
        records.sort_by_key(|r| (r.combo, r.episode));
        records.iter().map(|r| (r.combo, r.episode, r.success, r.steps, r.actions)).collect::<Vec<_>>()
    };
    let sampled = Policy::with_temperature(1.0).unwrap();
    assert_eq!(play(1, sampled), play(7, sampled), "the draw depends on the batch");
    let greedy = play(3, Policy::Greedy);
    assert_ne!(play(3, sampled), greedy, "sampling at temperature 1 played the greedy episodes");
    // As the temperature falls the draw becomes the most likely action.
    assert_eq!(play(3, Policy::with_temperature(1e-6).unwrap()), greedy);
}

#[test]
fn a_temperature_must_be_zero_or_a_positive_number() {
    use crate::eval::Policy;
    assert_eq!(Policy::with_temperature(0.0).unwrap(), Policy::Greedy);
    assert_eq!(Policy::with_temperature(0.5).unwrap(), Policy::Sampled { temperature: 0.5 });
    for bad in [-1.0, f64::NAN, f64::INFINITY] {
        let err = Policy::with_temperature(bad).unwrap_err().to_string();
        assert!(err.contains(&format!("temperature {bad}")), "{err}");
    }
}

#[test]
fn zero_residual_branches_start_every_block_as_the_identity() {
    // Then a query position sees only itself: the two states of one episode (same prompt, same
    // positions) give the same logits, where GPT-2's draw tells them apart.
    let (obs, act) = all_spaces();
    let rows = Rows::new(2);
    let b = batch(&rows);
    let pairs_equal = |zero: bool| {
        let mut cfg = tiny_config();
        cfg.model.zero_residual_branches = zero;
        let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
        let rows_logits = model.row_logits(&b).unwrap();
        let logits: Vec<&Vec<f32>> = (0..rows.states.len()).map(|k| &rows_logits[b.order.iter().position(|&i| i == k).unwrap()]).collect();
        let pairs: Vec<bool> = logits.chunks(2).map(|p| p[0] == p[1]).collect();
        assert_eq!(pairs.len(), Combination::all().count());
        pairs.iter().filter(|&&same| same).count()
    };
    assert_eq!(pairs_equal(true), Combination::all().count());
    assert_eq!(pairs_equal(false), 0);
}

#[test]
fn a_head_started_at_the_prior_shifts_its_logits_by_the_change_of_its_bias() {
    let (obs, act) = all_spaces();
    let model = CoinModel::build(&tiny_config(), &obs, &act, Source::Fresh, &Learning::default(), &Device::Cpu).unwrap();
    let rows = Rows::new(1);
    let b = batch(&rows);
    let in_item_order =
        |l: Vec<Vec<f32>>| -> Vec<Vec<f32>> { (0..rows.states.len()).map(|k| l[b.order.iter().position(|&i| i == k).unwrap()].clone()).collect() };
    let before = in_item_order(model.row_logits(&b).unwrap());
    let space = ActionSpace::Cardinals;
    let bias_of = |m: &CoinModel| {
        let store = &m.stores[&crate::model::ModuleId::ActionHead(space)];
        store.vars()["out.bias"].as_tensor().to_vec1::<f32>().unwrap()
    };
    let old = bias_of(&model);
    let prior: Vec<f32> = (0..space.num_actions()).map(|a| -(a as f32 + 1.0)).collect();
    model.start_heads_at(&[(space, prior.clone())].into_iter().collect()).unwrap();
    assert_eq!(bias_of(&model), prior);
    let after = in_item_order(model.row_logits(&b).unwrap());
    for (k, (c, ..)) in rows.states.iter().enumerate() {
        let shift: Vec<f32> = after[k].iter().zip(&before[k]).map(|(a, b)| a - b).collect();
        if c.action == space {
            for (s, (p, o)) in shift.iter().zip(prior.iter().zip(&old)) {
                assert!((s - (p - o)).abs() < 1e-5, "{c}: {shift:?}");
            }
        } else {
            assert!(shift.iter().all(|&s| s == 0.0), "{c}: another space's head moved");
        }
    }
}

#[test]
fn the_inspection_reports_attention_shares_that_sum_to_one_and_bounded_entropies() {
    let (obs, act) = all_spaces();
    let rows = Rows::new(2);
    let b = batch(&rows);
    for cfg in every_variant() {
        let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::none(), &Device::Cpu).unwrap();
        let inside = model.inspect(&b).unwrap();
        assert_eq!(inside.controller.len(), cfg.controller.n_layer);
        for layer in &inside.controller {
            assert_eq!(layer.query_entropy.len(), cfg.controller.n_head);
            for h in 0..cfg.controller.n_head {
                let total = layer.to_observation[h] + layer.to_prompt[h] + layer.to_queries[h];
                assert!((total - 1.0).abs() < 1e-4, "shares sum to {total}");
                assert!(layer.to_observation[h] > 0.0 && layer.to_prompt[h] > 0.0 && layer.to_queries[h] > 0.0);
                assert!(layer.query_entropy[h] > 0.0 && layer.query_entropy[h] <= 1.0 + 1e-6);
            }
            assert!((0.0..=1.0).contains(&layer.dead_units));
        }
        // Every space pools several positions in some row.
        assert_eq!(inside.adapter_entropy.len(), ObservationSpace::ALL.len(), "{:?}", inside.adapter_entropy);
        assert!(inside.adapter_entropy.values().all(|e| *e > 0.0 && *e <= 1.0 + 1e-6), "{:?}", inside.adapter_entropy);
    }
}

/// The pointer's targets are the slots that show the subgoal cell: Grid's and the cell-wise
/// images' cell, List's row of the object there, Text's and Symbol's sentence of that object
/// (the slot that averages the tokens naming its colour, shape and position).
#[test]
fn the_pointer_targets_the_slots_of_the_subgoal_cell_in_every_space() {
    let mut cfg = tiny_config();
    (cfg.model.pointer, cfg.model.pointer_loss) = (true, 1.0);
    let enc = encoder().for_losses_of(&cfg.model);
    let layout = enc.pointer_targets.expect("a pointer's encoder makes targets");
    let rows = Rows::new(4);
    let (mut objects, mut checked) = (0, 0);
    for it in rows.items() {
        let Some(cell) = it.subgoal else { continue };
        let slots = enc.pointer_slots(&it, layout);
        let object = it.state.floor_objects_row_major().into_iter().position(|(_, p)| p.cell() == cell as usize);
        match it.obs {
            ObservationSpace::Grid | ObservationSpace::TopView | ObservationSpace::SideView => assert_eq!(slots, [cell as u32]),
            ObservationSpace::List => assert_eq!(slots, object.map(|k| vec![1 + k as u32]).unwrap_or_default()),
            ObservationSpace::Text | ObservationSpace::Symbol => {
                let Some(k) = object else {
                    assert!(slots.is_empty());
                    continue;
                };
                assert_eq!(slots, [1 + k as u32]);
                let (o, p) = it.state.floor_objects_row_major()[k];
                let sentence = match it.obs {
                    ObservationSpace::Text => format!("There is a {} at {p}.", o.words()),
                    _ => format!("{} {} @ x{}y{}.", o.color.symbol(), o.shape.symbol(), p.x, p.y),
                };
                let tokens = enc.observation_tokens(it.obs, it.state).unwrap();
                let ObsInput::Tokens { sentence: of_token, .. } = ObsInput::tokens(std::slice::from_ref(&tokens), 0, tokenizer().period_id()) else {
                    unreachable!()
                };
                let got: Vec<u32> = tokens.iter().zip(&of_token).filter(|&(_, &s)| s == slots[0]).map(|(&t, _)| t).collect();
                assert_eq!(got, tokenizer().encode(&sentence).unwrap(), "the tokens of {sentence:?}");
                objects += 1;
            }
        }
        checked += 1;
    }
    assert!(checked > 100 && objects > 20, "{checked} rows, {objects} object sentences");
}

/// Text's and Symbol's slots are one per sentence: the agent's, one per floor object, the
/// inventory's, and empty (zero) ones to the fixed count.
#[test]
fn text_and_symbol_read_one_slot_per_sentence() {
    let mut cfg = tiny_config();
    cfg.model.pointer = true;
    let (obs, act) = all_spaces();
    let model = CoinModel::build(&cfg, &obs, &act, Source::Fresh, &Learning::none(), &Device::Cpu).unwrap();
    let enc = encoder();
    let rows = Rows::new(1);
    let mut checked = 0;
    let texts: Vec<Item> = rows.items().into_iter().filter(|it| it.obs.is_text()).collect();
    for pair in texts.windows(2).filter(|p| p[0].obs == p[1].obs).take(40) {
        let tokens: Vec<Vec<u32>> = pair.iter().map(|it| enc.observation_tokens(it.obs, it.state).unwrap()).collect();
        let sentences: Vec<usize> = pair.iter().map(|it| 2 + it.state.floor_objects_row_major().len()).collect();
        let input = ObsInput::tokens(&tokens, 0, tokenizer().period_id());
        let o = model.perception[&pair[0].obs].observe(&input, &Device::Cpu, true).unwrap();
        let (slots, mask) = o.slots.unwrap();
        let most = crate::perception::SENTENCE_SLOTS;
        assert_eq!(mask.dims(), [2, most]);
        for (r, &n) in sentences.iter().enumerate() {
            let held = mask.get(r).unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(held, (0..most).map(|k| f32::from(k < n)).collect::<Vec<_>>(), "{:?}", tokens[r]);
            let norms = slots.get(r).unwrap().sqr().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
            assert!(norms.iter().enumerate().all(|(k, &x)| (k < n) == (x > 0.0)), "{norms:?} with {n} sentences");
        }
        checked += 1;
    }
    assert!(checked >= 20, "{checked} pairs of Text and Symbol rows");
}
