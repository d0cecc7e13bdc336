//! Where a greedy agent's episodes first go wrong: the first step at which its action does
//! not bring the expert's plan one step closer (the expert is optimal on the `cpu` probes'
//! instructions, so a plan that does not shrink means a wasted or wrong step), and what the
//! expert would have done there instead.

use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap};

use coin_env::{Action, Combination, Env, Instruction, Pos, Split, State, Status, plan, subgoal};
use coin_modules::batch::BatchEncoder;
use coin_modules::eval::{Policy, actions};
use coin_modules::model::CoinModel;
use rayon::prelude::*;
use serde_json::{Value, json};

/// The kind of an action: the movements are one kind, whatever the space.
fn kind(action: Action) -> &'static str {
    match action {
        Action::Pick => "pick",
        Action::Drop => "drop",
        Action::Done => "done",
        _ => "move",
    }
}

struct Play {
    combo: Combination,
    env: Env,
    /// The plan from the present state, until the first mistake.
    plan: Option<Vec<u8>>,
    first: usize,
    mistake: Option<Mistake>,
    /// Whether the episode's first pick took the object the expert would have picked (`None`
    /// before it picks), and whether its first move brought the expert's plan closer: before
    /// any pick, toward the object the instruction names.
    first_pick_named: Option<bool>,
    first_move_toward: Option<bool>,
}

struct Mistake {
    step: usize,
    expert: &'static str,
    agent: &'static str,
    /// Share of the plan from the start done before the mistake.
    progress: f64,
    holding: bool,
    /// Where the wrong step heads (see [`heading`]).
    heading: &'static str,
}

/// The headings of a wrong step that goes for an object other than the expert's (see [`heading`]).
pub const FOR_ANOTHER_OBJECT: [&str; 2] = ["toward another object", "picks another object"];

/// Steps from `state` to standing on `cell` (the expert's GoTo plan, less its `done`).
fn steps_to(state: &State, cell: Pos, space: coin_env::ActionSpace) -> Option<usize> {
    plan(state, &Instruction::GoTo { target: cell }, space).map(|p| p.actions.len() - 1)
}

/// Where a wrong step from `before` to `after` heads, against the cell where the expert next
/// picks, drops or says done (`coin_env::subgoal`): whether it reads the instruction's object
/// off the observation. A move is `toward the target` (closer to it, by another route than
/// the expert's, or a detour that still nears it), `toward another object` (a floor object
/// other than the target comes closer and the target does not) or `toward no object`; a pick
/// is `picks another object` or `picks on an empty cell`.
fn heading(before: &State, after: &State, instruction: &Instruction, space: coin_env::ActionSpace, agent: Action) -> &'static str {
    if agent == Action::Pick {
        return if before.floor_object_at(before.agent).is_some() { FOR_ANOTHER_OBJECT[1] } else { "picks on an empty cell" };
    }
    if kind(agent) != "move" {
        return kind(agent);
    }
    let Some(target) = subgoal(before, instruction, space) else { return "no plan" };
    let nearer = |cell: Pos| matches!((steps_to(after, cell, space), steps_to(before, cell, space)), (Some(a), Some(b)) if a < b);
    if nearer(target) {
        "toward the target"
    } else if before.floor_objects().any(|(_, cell)| cell != target && nearer(cell)) {
        FOR_ANOTHER_OBJECT[0]
    } else {
        "toward no object"
    }
}

/// The greedy agent's first mistakes in `episodes` evaluation episodes of each combination.
pub fn of_agent(model: &CoinModel, encoder: &BatchEncoder, combos: &[Combination], episodes: usize) -> anyhow::Result<Value> {
    // Each episode's instruction is tokenized once, not at every step.
    let mut tokens: HashMap<(Combination, u64), Vec<u32>> = HashMap::new();
    first_mistakes(combos, episodes, &mut |envs| {
        for e in envs {
            if let Entry::Vacant(slot) = tokens.entry((e.combo(), e.episode().seed)) {
                slot.insert(encoder.tokenizer.encode(&e.instruction().text())?);
            }
        }
        let prompts = envs.iter().map(|e| (*e, &tokens[&(e.combo(), e.episode().seed)][..]));
        Ok(actions(model, encoder, prompts, Policy::Greedy, &[])?)
    })
}

/// Plays `episodes` evaluation episodes of each combination by `act` (one action per
/// environment) and counts, for the failed and the completed ones, the first mistake by (the
/// expert's action kind, the agent's).
fn first_mistakes(combos: &[Combination], episodes: usize, act: &mut dyn FnMut(&[&Env]) -> anyhow::Result<Vec<u8>>) -> anyhow::Result<Value> {
    let plan_of = |env: &Env| plan(env.state(), env.instruction(), env.combo().action).map(|p| p.actions);
    let mut queue: Vec<(Combination, u64)> = combos.iter().flat_map(|&c| (0..episodes as u64).map(move |i| (c, i))).rev().collect();
    let mut finished: Vec<(Play, bool)> = Vec::new();
    let mut running: Vec<Play> = Vec::new();
    loop {
        while running.len() < 256 {
            let Some((combo, i)) = queue.pop() else { break };
            let env = Env::new(combo, Split::Eval.seed(i));
            let plan = plan_of(&env);
            let first = plan.as_ref().map_or(0, Vec::len);
            running.push(Play { combo, env, plan, first, mistake: None, first_pick_named: None, first_move_toward: None });
        }
        if running.is_empty() {
            break;
        }
        let chosen = act(&running.iter().map(|p| &p.env).collect::<Vec<_>>())?;
        let statuses: Vec<Status> = running
            .par_iter_mut()
            .zip(chosen)
            .map(|(p, a)| {
                let before = p.plan.take();
                let state = *p.env.state();
                let space = p.combo.action;
                let action = space.action(a);
                let first_pick = p.first_pick_named.is_none() && action == Some(Action::Pick);
                let first_move = p.first_move_toward.is_none() && action.is_some_and(|x| kind(x) == "move");
                let target = first_pick.then(|| subgoal(&state, p.env.instruction(), space)).flatten();
                // Until the first mistake the plan from here is at hand already.
                let plan_before = first_move.then(|| before.as_ref().map(Vec::len).or_else(|| plan_of(&p.env).map(|l| l.len()))).flatten();
                let status = p.env.step(a).expect("the policy's actions are the space's");
                if let Some(target) = target {
                    p.first_pick_named = Some(state.agent == target);
                }
                // Toward the named object: the expert's plan, which goes there first, shrank.
                if let Some(before) = plan_before {
                    p.first_move_toward = Some(plan_of(&p.env).is_some_and(|after| after.len() < before) || status == Status::Succeeded);
                }
                if let Some(before) = before {
                    let after = plan_of(&p.env);
                    let shrank = after.as_ref().is_some_and(|l| l.len() + 1 == before.len()) || status == Status::Succeeded;
                    if a != before[0] && !shrank {
                        let space = p.combo.action;
                        let agent = space.action(a).expect("checked by the step");
                        p.mistake = Some(Mistake {
                            step: p.env.steps() - 1,
                            expert: kind(space.action(before[0]).expect("a plan's ids are the space's")),
                            agent: kind(agent),
                            progress: (p.first - before.len()) as f64 / p.first.max(1) as f64,
                            holding: p.env.state().inventory_len() > 0,
                            heading: heading(&state, p.env.state(), p.env.instruction(), space, agent),
                        });
                    } else {
                        p.plan = after;
                    }
                }
                status
            })
            .collect();
        let mut k = statuses.len();
        while k > 0 {
            k -= 1;
            if statuses[k] != Status::Running {
                finished.push((running.swap_remove(k), statuses[k] == Status::Succeeded));
            }
        }
    }
    let summary = |won: bool| {
        let plays: Vec<&Play> = finished.iter().filter(|(_, w)| *w == won).map(|(p, _)| p).collect();
        let mistaken: Vec<&Mistake> = plays.iter().filter_map(|p| p.mistake.as_ref()).collect();
        let mut by_kind: BTreeMap<String, usize> = BTreeMap::new();
        let mut by_instruction: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
        let mut heading: BTreeMap<String, BTreeMap<&str, usize>> = BTreeMap::new();
        for p in &plays {
            let Some(m) = &p.mistake else { continue };
            let key = format!("expert {} / agent {}", m.expert, m.agent);
            *by_kind.entry(key.clone()).or_default() += 1;
            let instruction = p.combo.instruction.name().to_string();
            *by_instruction.entry(instruction.clone()).or_default().entry(key).or_default() += 1;
            *heading.entry(instruction).or_default().entry(m.heading).or_default() += 1;
        }
        let mean = |f: &dyn Fn(&Mistake) -> f64| (!mistaken.is_empty()).then(|| mistaken.iter().map(|m| f(m)).sum::<f64>() / mistaken.len() as f64);
        json!({
            "episodes": plays.len(),
            "with_a_mistake": mistaken.len(),
            "by_kind": by_kind,
            "by_instruction": by_instruction,
            "heading_by_instruction": heading,
            "mean_step": mean(&|m| m.step as f64),
            "mean_progress": mean(&|m| m.progress),
            "holding_after": mean(&|m| m.holding as u8 as f64),
        })
    };
    // Per `obs:instruction`, over every episode: whether the agent finds the named object.
    let mut named: BTreeMap<String, [usize; 4]> = BTreeMap::new();
    for (p, _) in &finished {
        let e = named.entry(format!("{}:{}", p.combo.obs, p.combo.instruction)).or_default();
        if let Some(ok) = p.first_pick_named {
            e[0] += ok as usize;
            e[1] += 1;
        }
        if let Some(ok) = p.first_move_toward {
            e[2] += ok as usize;
            e[3] += 1;
        }
    }
    let share = |k: usize, n: usize| if n == 0 { Value::Null } else { json!(k as f64 / n as f64) };
    let named: BTreeMap<String, Value> = named
        .into_iter()
        .map(|(k, [picked, picks, toward, moves])| {
            (k, json!({"first_pick_named": share(picked, picks), "picks": picks, "first_move_toward": share(toward, moves), "moves": moves}))
        })
        .collect();
    Ok(json!({"failed": summary(false), "completed": summary(true), "named_object": named}))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn combos() -> Vec<Combination> {
        ["grid:cardinals:pickup_color", "text:rotations:bring_object"].iter().map(|c| c.parse().unwrap()).collect()
    }

    #[test]
    fn the_expert_makes_no_mistake_and_a_policy_that_only_says_done_makes_one_at_once() {
        let expert = |envs: &[&Env]| Ok(envs.iter().map(|e| plan(e.state(), e.instruction(), e.combo().action).unwrap().actions[0]).collect());
        let r = first_mistakes(&combos(), 5, &mut { expert }).unwrap();
        assert_eq!(r["completed"]["episodes"], 10, "{r}");
        assert_eq!(r["completed"]["with_a_mistake"], 0, "{r}");
        assert_eq!(r["failed"]["episodes"], 0, "{r}");
        // The expert's first pick takes the named object, and its first move nears it.
        for (space, n) in r["named_object"].as_object().unwrap() {
            assert_eq!(n["first_pick_named"], 1.0, "{space}: {r}");
            assert!(n["first_move_toward"].is_null() || n["first_move_toward"] == 1.0, "{space}: {r}");
            assert!(n["picks"].as_u64().unwrap() > 0, "{space}: {r}");
        }

        let done = |envs: &[&Env]| Ok(envs.iter().map(|e| e.combo().action.num_actions() as u8 - 1).collect());
        let r = first_mistakes(&combos(), 5, &mut { done }).unwrap();
        assert_eq!(r["failed"]["episodes"], 10, "{r}");
        assert_eq!(r["failed"]["with_a_mistake"], 10, "{r}");
        assert_eq!(r["failed"]["mean_step"], 0.0, "{r}");
        assert_eq!(r["failed"]["mean_progress"], 0.0, "{r}");
        // No episode of these instructions starts with the expert saying done or dropping.
        let kinds = r["failed"]["by_kind"].as_object().unwrap();
        assert!(kinds.keys().all(|k| k.ends_with("/ agent done") && !k.starts_with("expert done")), "{r}");
        assert_eq!(kinds.values().map(|v| v.as_u64().unwrap()).sum::<u64>(), 10, "{r}");
    }

    #[test]
    fn a_wrong_step_is_told_apart_by_the_object_it_heads_for() {
        use coin_env::{ActionSpace, Color, Direction, Item, Object, Place, Shape};
        let at = |x, y| Pos { x, y };
        let red_ball = Object { shape: Shape::Ball, color: Color::Red };
        let blue_key = Object { shape: Shape::Key, color: Color::Blue };
        // The red ball two cells east of the agent, the blue key two cells west.
        let items = [Item { object: red_ball, place: Place::Floor(at(5, 3)) }, Item { object: blue_key, place: Place::Floor(at(1, 3)) }];
        let state = State::new(at(3, 3), Direction::N, &items).unwrap();
        let moved = |x, y| State::new(at(x, y), Direction::N, &items).unwrap();
        let pick_red = Instruction::PickupColor { color: Color::Red };
        let c = ActionSpace::Cardinals;
        assert_eq!(heading(&state, &moved(2, 3), &pick_red, c, Action::Move(Direction::W)), "toward another object");
        assert_eq!(heading(&state, &moved(3, 2), &pick_red, c, Action::Move(Direction::N)), "toward no object");
        assert_eq!(heading(&state, &moved(4, 3), &pick_red, c, Action::Move(Direction::E)), "toward the target");
        assert_eq!(heading(&state, &state, &pick_red, c, Action::Pick), "picks on an empty cell");
        let on_key = State::new(at(1, 3), Direction::N, &items).unwrap();
        assert_eq!(heading(&on_key, &on_key, &pick_red, c, Action::Pick), "picks another object");
    }
}
