//! Training samples: every step of every expert episode of a dataset, replayed into the state
//! the expert acted in, with the instruction's and (Text, Symbol) observation's tokens computed
//! once up front so batching only encodes tensors.

use std::collections::BTreeSet;

use coin_env::dataset::{Dataset, EpisodeRecord};
use coin_env::rng::EpisodeRng;
use coin_env::{Combination, Instruction, ObservationSpace, State, expert_action, rules::apply, subgoal};
use rayon::prelude::*;

use crate::batch::{BatchEncoder, Item};
use crate::error::{ModelError, Result};

/// One step of an expert episode.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub combo: Combination,
    pub state: State,
    pub action: u8,
    /// Index of its episode in the set.
    pub episode: u32,
    /// The cell of the expert's next pick, drop or `done` from here ([`coin_env::subgoal`]),
    /// where the encoder makes subgoal targets; else [`NO_SUBGOAL`].
    pub subgoal: u8,
    /// Its observation's tokens in the set's token store (Text, Symbol).
    tokens: (u32, u16),
}

/// A sample's subgoal when none was asked for or the expert has no plan.
pub const NO_SUBGOAL: u8 = u8::MAX;

#[derive(Debug, Clone, Default)]
pub struct SampleSet {
    pub samples: Vec<Sample>,
    /// Instruction tokens per episode.
    pub instructions: Vec<Vec<u32>>,
    /// The instruction itself per episode (the expert's input, to label other states).
    pub goals: Vec<Instruction>,
    /// The index of each episode's first step.
    starts: Vec<usize>,
    tokens: Vec<u32>,
}

/// A hash of `seed` and `x`, uniform in [0, 1).
pub(crate) fn unit_hash(seed: u64, x: u64) -> f64 {
    let mut h = seed ^ x.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    h ^= h >> 31;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

impl SampleSet {
    /// Every step of the dataset's episodes of `combos`.
    pub fn load(data: &Dataset, combos: &[Combination], encoder: &BatchEncoder) -> Result<SampleSet> {
        SampleSet::load_first(data, combos, encoder, None)
    }

    /// Every step of the first `episodes` episodes per combination (all, if `None`).
    pub fn load_first(data: &Dataset, combos: &[Combination], encoder: &BatchEncoder, episodes: Option<usize>) -> Result<SampleSet> {
        let have: BTreeSet<Combination> = data.combos().into_iter().collect();
        if let Some(c) = combos.iter().find(|c| !have.contains(c)) {
            return Err(ModelError::Invalid(format!(
                "the dataset in {} has no {c}; generate it with `coin data gen --out {} --combos {c} --episodes {}`",
                data.dir.display(),
                data.dir.display(),
                data.manifest.episodes_per_combination
            )));
        }
        let parts: Vec<Result<SampleSet>> = combos
            .par_iter()
            .map(|&combo| {
                let mut records = data.episodes(combo)?;
                records.truncate(episodes.unwrap_or(usize::MAX));
                SampleSet::from_records(&records, encoder)
            })
            .collect();
        let mut out = SampleSet::default();
        for part in parts {
            out.append(part?);
        }
        Ok(out)
    }

    /// Every step of these expert episodes.
    pub fn from_records(records: &[EpisodeRecord], encoder: &BatchEncoder) -> Result<SampleSet> {
        let mut part = SampleSet::default();
        for r in records {
            let combo = r.episode.combo;
            let episode = part.instructions.len() as u32;
            part.instructions.push(encoder.tokenizer.encode(&r.episode.instruction.text())?);
            part.goals.push(r.episode.instruction.clone());
            part.starts.push(part.samples.len());
            let mut s = r.episode.initial;
            for &a in &r.actions {
                part.push_step(combo, s, a, episode, encoder)?;
                apply(&mut s, combo.action.action(a).expect("dataset actions are checked on read"));
            }
        }
        Ok(part)
    }

    /// Adds one step of episode `episode`: `action` taught in `state`. Returns its index.
    pub fn push_step(&mut self, combo: Combination, state: State, action: u8, episode: u32, encoder: &BatchEncoder) -> Result<usize> {
        let tokens = if combo.obs.is_text() {
            let t = encoder.observation_tokens(combo.obs, &state)?;
            let at = (self.tokens.len() as u32, t.len() as u16);
            self.tokens.extend(t);
            at
        } else {
            (0, 0)
        };
        let subgoal = Self::subgoal_of(&state, &self.goals[episode as usize], combo, encoder);
        self.samples.push(Sample { combo, state, action, episode, subgoal, tokens });
        Ok(self.samples.len() - 1)
    }

    /// Opens an episode of `goal` (its instruction's `tokens`) whose first step is the next
    /// sample pushed, and returns its index.
    fn new_episode(&mut self, tokens: Vec<u32>, goal: Instruction) -> u32 {
        self.instructions.push(tokens);
        self.goals.push(goal);
        self.starts.push(self.samples.len());
        self.instructions.len() as u32 - 1
    }

    fn subgoal_of(state: &State, goal: &Instruction, combo: Combination, encoder: &BatchEncoder) -> u8 {
        let cell = encoder.subgoal_targets.then(|| subgoal(state, goal, combo.action)).flatten();
        cell.map_or(NO_SUBGOAL, |p| p.cell() as u8)
    }

    /// The first step of episode `episode`: its combination and initial state.
    pub fn first_step(&self, episode: u32) -> &Sample {
        &self.samples[self.starts[episode as usize]]
    }

    /// The episodes whose steps are all among `indices` (a split's side), in order.
    pub fn episodes_of(&self, indices: &[usize]) -> Vec<u32> {
        let mut episodes: Vec<u32> = indices.iter().map(|&i| self.samples[i].episode).collect();
        episodes.dedup();
        episodes
    }

    fn append(&mut self, mut other: SampleSet) {
        let (e0, t0) = (self.instructions.len() as u32, self.tokens.len() as u32);
        self.starts.extend(other.starts.iter().map(|s| s + self.samples.len()));
        for s in &mut other.samples {
            s.episode += e0;
            s.tokens.0 += t0;
        }
        self.samples.extend(other.samples);
        self.instructions.extend(other.instructions);
        self.goals.extend(other.goals);
        self.tokens.extend(other.tokens);
    }

    /// Splits off a fraction of the episodes (chosen by a hash of the seed and episode) for
    /// validation: `(training, validation)`.
    pub fn split(&self, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        (0..self.samples.len()).partition(|&i| unit_hash(seed, self.samples[i].episode as u64) > fraction)
    }

    /// For a `share` of the samples `indices` (chosen by a hash of `seed` and the index), adds
    /// the sample's state with another instruction of its space, drawn for that state as an
    /// episode's first one is, labelled with the expert's action for it. Each is an episode of
    /// one step. A state with no object on the floor, a draw that gives the sample's own
    /// instruction and one the expert has no action for add nothing. Returns the new samples'
    /// indices, in the order of `indices`.
    pub fn relabel(&mut self, indices: &[usize], share: f64, seed: u64, encoder: &BatchEncoder) -> Result<Vec<usize>> {
        // Apart from the validation split's hash, so which samples get another instruction
        // does not follow which episodes are held out.
        let seed = seed ^ 0x5245_4c41_4245_4c00;
        let drawn: Vec<(usize, Instruction, u8)> = indices
            .par_iter()
            .filter(|&&i| unit_hash(seed, i as u64) < share)
            .filter_map(|&i| {
                let s = &self.samples[i];
                // Instructions are drawn over the floor's objects, as for a first state.
                s.state.floor_objects().next()?;
                let mut rng = EpisodeRng::for_episode(s.combo, seed ^ i as u64);
                let goal = Instruction::sample(s.combo.instruction, &s.state, &mut rng)?;
                if goal == self.goals[s.episode as usize] || goal.is_satisfied(&s.state) {
                    return None;
                }
                let label = expert_action(&s.state, &goal, s.combo.action)?;
                Some((i, goal, label))
            })
            .collect();
        let tokens: Vec<Vec<u32>> = drawn.par_iter().map(|(_, goal, _)| encoder.tokenizer.encode(&goal.text())).collect::<Result<_>>()?;
        let mut added = Vec::with_capacity(drawn.len());
        for ((i, goal, label), tokens) in drawn.into_iter().zip(tokens) {
            // The same state: the observation's tokens are the sample's own.
            let subgoal = Self::subgoal_of(&self.samples[i].state, &goal, self.samples[i].combo, encoder);
            let episode = self.new_episode(tokens, goal);
            let s = Sample { action: label, episode, subgoal, ..self.samples[i] };
            self.samples.push(s);
            added.push(self.samples.len() - 1);
        }
        Ok(added)
    }

    /// Attribute-swap counterfactuals: for a `share` of the samples `indices` (chosen by a hash
    /// of `seed` and the index) whose instruction names what to find by colour or shape
    /// (PickupColor, BringShape, BringObject, PickupInOrder), the sample's state with the colour
    /// (PickupColor), the shape (BringShape) or either (the others, by the hash) of the object
    /// the expert goes for next swapped with another floor object's (for BringObject and
    /// PickupInOrder, one that differs from it in that attribute alone), under the same
    /// instruction, labelled with the expert's action there. The named object and a distractor
    /// trade places, so where the expert goes no longer follows from the scene alone. Each is an
    /// episode of one step. A sample without such a distractor, a swap that leaves two objects
    /// alike or the goal met, and a state the expert has no action for, add nothing. Returns
    /// the new samples' indices, in the order of `indices`.
    pub fn swap_attributes(&mut self, indices: &[usize], share: f64, seed: u64, encoder: &BatchEncoder) -> Result<Vec<usize>> {
        use coin_env::InstructionSpace as I;
        let seed = seed ^ 0x5357_4150_4154_5452;
        let drawn: Vec<(usize, State, u8)> = indices
            .par_iter()
            .filter(|&&i| unit_hash(seed, i as u64) < share)
            .filter_map(|&i| {
                let s = &self.samples[i];
                let goal = &self.goals[s.episode as usize];
                let h = unit_hash(seed ^ 1, i as u64);
                let colour = match s.combo.instruction {
                    I::PickupColor => true,
                    I::BringShape => false,
                    I::BringObject | I::PickupInOrder => h < 0.5,
                    _ => return None,
                };
                let named = s.state.floor_item_at(subgoal(&s.state, goal, s.combo.action)?)?;
                let a = s.state.items()[named].object;
                // Where the instruction names the whole object, the distractor shares the other
                // attribute, so that it becomes the named object: otherwise none is left, and
                // the expert's search for a plan exhausts its budget to find there is none.
                let whole = matches!(s.combo.instruction, I::BringObject | I::PickupInOrder);
                let swaps_with = |b: coin_env::Object| match colour {
                    true => b.color != a.color && (!whole || b.shape == a.shape),
                    false => b.shape != a.shape && (!whole || b.color == a.color),
                };
                let others: Vec<usize> = (0..s.state.items().len())
                    .filter(|&k| k != named && matches!(s.state.items()[k].place, coin_env::Place::Floor(_)) && swaps_with(s.state.items()[k].object))
                    .collect();
                let other = *others.get((unit_hash(seed ^ 2, i as u64) * others.len() as f64) as usize)?;
                let mut items = s.state.items().to_vec();
                let b = items[other].object;
                if colour {
                    (items[named].object.color, items[other].object.color) = (b.color, a.color);
                } else {
                    (items[named].object.shape, items[other].object.shape) = (b.shape, a.shape);
                }
                let state = State::new(s.state.agent, s.state.dir, &items).ok()?;
                if goal.is_satisfied(&state) {
                    return None;
                }
                let label = expert_action(&state, goal, s.combo.action)?;
                Some((i, state, label))
            })
            .collect();
        let mut added = Vec::with_capacity(drawn.len());
        for (i, state, label) in drawn {
            let (combo, episode) = (self.samples[i].combo, self.samples[i].episode as usize);
            let new = self.new_episode(self.instructions[episode].clone(), self.goals[episode].clone());
            added.push(self.push_step(combo, state, label, new, encoder)?);
        }
        Ok(added)
    }

    pub fn item(&self, i: usize) -> Item<'_> {
        let s = &self.samples[i];
        let obs_tokens = s.combo.obs.is_text().then(|| &self.tokens[s.tokens.0 as usize..(s.tokens.0 as usize + s.tokens.1 as usize)]);
        Item {
            obs: s.combo.obs,
            action: s.combo.action,
            state: &s.state,
            instruction: &self.instructions[s.episode as usize],
            obs_tokens,
            target: s.action,
            subgoal: (s.subgoal != NO_SUBGOAL).then_some(s.subgoal),
        }
    }

    pub fn observation_spaces(&self) -> BTreeSet<ObservationSpace> {
        self.samples.iter().map(|s| s.combo.obs).collect()
    }
}
