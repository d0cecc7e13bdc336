//! `coin_gym._core`: the COIN world for Python, the same `coin-env` code the Rust tools run.
//!
//! Two classes: [`World`], one episode at a time (under `coin_gym.CoinEnv`), and
//! [`VectorWorld`], N episodes of one combination stepped in one call with the GIL released
//! (under `coin_gym.CoinVectorEnv`). Gymnasium's semantics (spaces, `np_random`, info batching)
//! live in the Python package; what decides an episode (which one a seed plays, the reward,
//! the end, the observation) lives here once, for both classes.

mod agent;
mod data;

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use coin_env::observation::{
    GRID_LEN, INVENTORY_LEN, INVENTORY_ROWS, LIST_LEN, LIST_ROWS, symbol, text, write_grid,
    write_inventory, write_list,
};
use coin_env::render::{Layout, MAX_SIZE, MIN_SIZE};
use coin_env::{
    ActionSpace, Combination, Env, MAX_STEPS, ObservationSpace, Observer, Split, Status,
    expert_action,
};
use numpy::ndarray::{Array, IxDyn};
use numpy::{IntoPyArray, PyReadonlyArray1};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// Seeds a reset takes: each split has 2^32 episodes.
const SEEDS: u64 = 1 << 32;
/// `strings="bytes"` pads a Text or Symbol observation to this many bytes (the longest is
/// about 220) and an instruction to [`INSTRUCTION_BYTES`] (the longest is about 80).
const OBSERVATION_BYTES: usize = 256;
const INSTRUCTION_BYTES: usize = 128;
/// Every character the world writes (Text, Symbol, instructions), for Gymnasium's `Text`.
const CHARSET: &str = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 .,:;()@-";

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// The episode index the `k`-th reset after `reset(seed=seed)` plays: `seed` itself, so that
/// `reset(seed=i)` on the evaluation split is `coin eval`'s episode `i`, then a hash of `seed`
/// and `k` over the split's 2^32 episodes (no run of neighbouring seeds shares episodes).
#[pyfunction]
fn episode_index(seed: u64, k: u64) -> PyResult<u64> {
    check_seed(seed)?;
    Ok(continuation(seed, k))
}

fn check_seed(seed: u64) -> PyResult<()> {
    if seed >= SEEDS {
        return Err(PyValueError::new_err(format!(
            "seed {seed} is past the world's 2^32 episodes per split; use 0 <= seed < {SEEDS}"
        )));
    }
    Ok(())
}

fn continuation(seed: u64, k: u64) -> u64 {
    if k == 0 {
        return seed;
    }
    // splitmix64's finaliser over the pair.
    let mut z = seed ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) % SEEDS
}

/// One observer (its renderer's sprite sheets) per image size, shared by every world.
fn observer(image_size: usize) -> PyResult<Arc<Observer>> {
    static CACHE: OnceLock<Mutex<HashMap<usize, Arc<Observer>>>> = OnceLock::new();
    let mut cache = CACHE.get_or_init(Default::default).lock().expect("observer cache");
    if let Some(o) = cache.get(&image_size) {
        return Ok(o.clone());
    }
    let o = Arc::new(Observer::new(image_size).map_err(|_| {
        PyValueError::new_err(format!(
            "image_size {image_size} is out of range; use {MIN_SIZE}..={MAX_SIZE}"
        ))
    })?);
    cache.insert(image_size, o.clone());
    Ok(o)
}

/// How the worlds of one Python env are set up.
#[derive(Clone)]
struct Setup {
    combo: Combination,
    split: Split,
    binary_reward: bool,
    bytes_strings: bool,
    observer: Arc<Observer>,
    /// Steps after which an episode is truncated (Gymnasium's `max_episode_steps`).
    limit: usize,
}

impl Setup {
    fn new(combination: &str, split: &str, reward: &str, strings: &str, image_size: usize, limit: usize) -> PyResult<Setup> {
        if !(1..=MAX_STEPS).contains(&limit) {
            return Err(PyValueError::new_err(format!(
                "max_episode_steps {limit} is out of range; the world ends every episode by step {MAX_STEPS}, so use 1..={MAX_STEPS}"
            )));
        }
        let combo: Combination = combination.parse().map_err(value_error)?;
        let split: Split = split.parse().map_err(value_error)?;
        let binary_reward = match reward {
            "minigrid" => false,
            "binary" => true,
            _ => return Err(PyValueError::new_err(format!("unknown reward '{reward}'; expected minigrid or binary"))),
        };
        let bytes_strings = match strings {
            "text" => false,
            "bytes" => true,
            _ => return Err(PyValueError::new_err(format!("unknown strings '{strings}'; expected text or bytes"))),
        };
        Ok(Setup {
            combo,
            split,
            binary_reward,
            bytes_strings,
            observer: observer(image_size)?,
            limit,
        })
    }

    fn image_size(&self) -> usize {
        self.observer.renderer().size()
    }
}

/// One world in a Python env: the episode, which seed stream it came from, and what a
/// step returned.
struct Slot {
    env: Env,
    seed: u64,
    /// Resets since `reset(seed=seed)`.
    k: u64,
    index: u64,
}

impl Slot {
    fn new(combo: Combination, split: Split, seed: u64) -> Slot {
        let index = continuation(seed, 0);
        Slot {
            env: Env::new(combo, split.seed(index)),
            seed,
            k: 0,
            index,
        }
    }

    /// `reset(seed=Some(s))` starts stream `s`; `reset()` plays the stream's next episode.
    fn reset(&mut self, split: Split, seed: Option<u64>) {
        match seed {
            Some(s) => (self.seed, self.k) = (s, 0),
            None => self.k += 1,
        }
        self.index = continuation(self.seed, self.k);
        self.env = Env::new(self.env.combo(), split.seed(self.index));
    }

    fn info(&self, expert: bool) -> Info {
        Info {
            success: self.env.status() == Status::Succeeded,
            steps: self.env.steps() as i64,
            episode: self.index as i64,
            seed: self.env.episode().seed as i64,
            expert_action: expert.then(|| self.expert_action()),
        }
    }

    /// The expert's next action, or -1 once the episode is over.
    fn expert_action(&self) -> i64 {
        if self.env.status() != Status::Running {
            return -1;
        }
        let e = &self.env;
        expert_action(e.state(), e.instruction(), e.combo().action).map_or(-1, i64::from)
    }
}

/// What `info` holds after a reset or a step.
#[derive(Clone, Copy)]
struct Info {
    success: bool,
    steps: i64,
    episode: i64,
    seed: i64,
    expert_action: Option<i64>,
}

/// A step's outcome in Gymnasium's terms.
#[derive(Clone, Copy, Default)]
struct Outcome {
    reward: f64,
    terminated: bool,
    truncated: bool,
}

fn step_slot(slot: &mut Slot, setup: &Setup, action: i64) -> Result<Outcome, String> {
    let n = setup.combo.action.num_actions();
    let id = u8::try_from(action)
        .ok()
        .filter(|&id| (id as usize) < n)
        .ok_or_else(|| format!("action {action} is not in the {} action space (0..{n})", setup.combo.action))?;
    let succeeded = slot.env.step(id).map_err(|e| e.to_string())? == Status::Succeeded;
    let reward = match (succeeded, setup.binary_reward) {
        (false, _) => 0.0,
        (true, true) => 1.0,
        (true, false) => 1.0 - 0.9 * slot.env.steps() as f64 / MAX_STEPS as f64,
    };
    // Truncated as Gymnasium's TimeLimit truncates: at the limit, even on a success there.
    Ok(Outcome { reward, terminated: succeeded, truncated: slot.env.steps() >= setup.limit })
}

/// The observations of N worlds, as the contiguous arrays Python gets. Which fields are used
/// depends on the observation space; the others stay empty.
struct Observations {
    n: usize,
    space: ObservationSpace,
    image_size: usize,
    /// List: `[n, 5, 28]` and `[n, 5]`.
    rows: Vec<f32>,
    mask: Vec<f32>,
    /// Grid: `[n, 13, 7, 7]`.
    cells: Vec<f32>,
    /// TopView and SideView: `[n, size, size, 3]`, channels last as Gymnasium's images.
    image: Vec<u8>,
    /// Every tensor and image space: `[n, 4, 8]` and `[n, 4]`.
    inventory: Vec<f32>,
    inventory_mask: Vec<f32>,
    /// Text and Symbol.
    observation: Vec<String>,
    instruction: Vec<String>,
}

impl Observations {
    fn new(setup: &Setup, n: usize) -> Observations {
        use ObservationSpace as O;
        let space = setup.combo.obs;
        let size = setup.image_size();
        let tensor = !space.is_text();
        let zeros = |used: bool, len: usize| if used { vec![0.0; n * len] } else { Vec::new() };
        Observations {
            n,
            space,
            image_size: size,
            rows: zeros(space == O::List, LIST_LEN),
            mask: zeros(space == O::List, LIST_ROWS),
            cells: zeros(space == O::Grid, GRID_LEN),
            image: if space.is_image() { vec![0; n * 3 * size * size] } else { Vec::new() },
            inventory: zeros(tensor, INVENTORY_LEN),
            inventory_mask: zeros(tensor, INVENTORY_ROWS),
            observation: vec![String::new(); if space.is_text() { n } else { 0 }],
            instruction: vec![String::new(); n],
        }
    }

    /// Writes world `i`'s observation.
    fn write(&mut self, setup: &Setup, i: usize, env: &Env) {
        use ObservationSpace as O;
        let s = env.state();
        let at = |len: usize| i * len..(i + 1) * len;
        match self.space {
            O::Text => self.observation[i] = text(s),
            O::Symbol => self.observation[i] = symbol(s),
            O::List => write_list(s, &mut self.rows[at(LIST_LEN)], &mut self.mask[at(LIST_ROWS)]),
            O::Grid => write_grid(s, &mut self.cells[at(GRID_LEN)]),
            O::TopView | O::SideView => {
                let view = self.space.view().expect("an image space");
                let frame = 3 * self.image_size * self.image_size;
                setup.observer.renderer().render_as(view, s, &mut self.image[at(frame)], Layout::Hwc);
            }
        }
        if !self.space.is_text() {
            write_inventory(s, &mut self.inventory[at(INVENTORY_LEN)], &mut self.inventory_mask[at(INVENTORY_ROWS)]);
        }
        self.instruction[i] = env.instruction().text();
    }

    /// The observation `Dict` as Python values: with `batched`, every array has the leading
    /// `n` axis and strings are a tuple of `n` (Gymnasium's batching of `Text`); without, the
    /// one world's values. `bytes` gives strings as zero-padded `uint8` arrays instead.
    /// The buffers go to Python as they are (no copy); fresh ones take their place.
    fn to_dict<'py>(&mut self, py: Python<'py>, batched: bool, bytes: bool) -> PyResult<Bound<'py, PyDict>> {
        use ObservationSpace as O;
        let d = PyDict::new(py);
        let lead = |shape: &[usize]| -> Vec<usize> {
            if batched { [&[self.n], shape].concat() } else { shape.to_vec() }
        };
        fn handed_over<T: Clone + Default>(v: &mut Vec<T>) -> Vec<T> {
            let len = v.len();
            std::mem::replace(v, vec![T::default(); len])
        }
        let floats = |key: &str, shape: &[usize], v: &mut Vec<f32>| -> PyResult<()> {
            let a = Array::from_shape_vec(IxDyn(&lead(shape)), handed_over(v)).expect("buffer fits its shape");
            d.set_item(key, a.into_pyarray(py))
        };
        let strings = |key: &str, width: usize, v: &[String]| -> PyResult<()> {
            if bytes {
                let mut buf = vec![0u8; v.len() * width];
                for (k, s) in v.iter().enumerate() {
                    assert!(s.len() <= width, "a {key} of {} bytes is longer than {width}: {s}", s.len());
                    buf[k * width..k * width + s.len()].copy_from_slice(s.as_bytes());
                }
                let a = Array::from_shape_vec(IxDyn(&lead(&[width])), buf).expect("buffer fits its shape");
                d.set_item(key, a.into_pyarray(py))
            } else if batched {
                d.set_item(key, pyo3::types::PyTuple::new(py, v)?)
            } else {
                d.set_item(key, &v[0])
            }
        };
        match self.space {
            O::Text | O::Symbol => strings("observation", OBSERVATION_BYTES, &self.observation)?,
            O::List => {
                floats("rows", &[LIST_ROWS, LIST_LEN / LIST_ROWS], &mut self.rows)?;
                floats("mask", &[LIST_ROWS], &mut self.mask)?;
            }
            O::Grid => floats("cells", &[13, 7, 7], &mut self.cells)?,
            O::TopView | O::SideView => {
                let s = self.image_size;
                let a = Array::from_shape_vec(IxDyn(&lead(&[s, s, 3])), handed_over(&mut self.image)).expect("buffer fits its shape");
                d.set_item("image", a.into_pyarray(py))?;
            }
        }
        if !self.space.is_text() {
            floats("inventory", &[INVENTORY_ROWS, INVENTORY_LEN / INVENTORY_ROWS], &mut self.inventory)?;
            floats("inventory_mask", &[INVENTORY_ROWS], &mut self.inventory_mask)?;
        }
        strings("instruction", INSTRUCTION_BYTES, &self.instruction)?;
        Ok(d)
    }
}

/// The world's state as a picture in characters: one cell per pair of characters, the agent as
/// an arrow, an object as its colour's and its shape's symbol (`yS`: yellow snake).
fn ansi(env: &Env) -> String {
    let s = env.state();
    let mut out = String::new();
    for y in 0..7u8 {
        for x in 0..7u8 {
            let p = coin_env::Pos::new(x, y);
            let cell = match s.floor_object_at(p) {
                Some(o) => format!("{}{}", o.color.symbol(), o.shape.symbol()),
                None if s.agent == p => ["^ ", "> ", "v ", "< "][s.dir.index()].to_string(),
                None => ". ".to_string(),
            };
            out.push_str(&cell);
            out.push(if x == 6 { '\n' } else { ' ' });
        }
    }
    let inventory: Vec<String> = s.inventory().iter().map(|o| o.words()).collect();
    out.push_str(&format!(
        "agent at {} facing {}; holding: {}\n{}\nstep {}/{MAX_STEPS}\n",
        s.agent,
        s.dir.word(),
        if inventory.is_empty() { "nothing".to_string() } else { inventory.join(", ") },
        env.instruction().text(),
        env.steps()
    ));
    out
}

fn info_dict<'py>(py: Python<'py>, info: &Info) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("success", info.success)?;
    d.set_item("steps", info.steps)?;
    d.set_item("episode", info.episode)?;
    d.set_item("seed", info.seed)?;
    if let Some(a) = info.expert_action {
        d.set_item("expert_action", a)?;
    }
    Ok(d)
}

/// Per-world info values as arrays of `n` (Gymnasium's batching of int and bool values).
fn info_arrays<'py>(py: Python<'py>, infos: &[Info]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("success", infos.iter().map(|i| i.success).collect::<Vec<_>>().into_pyarray(py))?;
    d.set_item("steps", infos.iter().map(|i| i.steps).collect::<Vec<_>>().into_pyarray(py))?;
    d.set_item("episode", infos.iter().map(|i| i.episode).collect::<Vec<_>>().into_pyarray(py))?;
    d.set_item("seed", infos.iter().map(|i| i.seed).collect::<Vec<_>>().into_pyarray(py))?;
    if infos.first().is_some_and(|i| i.expert_action.is_some()) {
        let a: Vec<i64> = infos.iter().map(|i| i.expert_action.unwrap_or(-1)).collect();
        d.set_item("expert_action", a.into_pyarray(py))?;
    }
    Ok(d)
}

/// One world, one episode at a time: what `coin_gym.CoinEnv` steps.
#[pyclass(module = "coin_gym._core")]
struct World {
    setup: Setup,
    slot: Slot,
    obs: Observations,
    /// Actions since the last reset, for pickling by replay.
    history: Vec<u8>,
}

#[pymethods]
impl World {
    #[new]
    #[pyo3(signature = (combination, split = "train", reward = "minigrid", strings = "text", image_size = 64))]
    fn new(combination: &str, split: &str, reward: &str, strings: &str, image_size: usize) -> PyResult<World> {
        let setup = Setup::new(combination, split, reward, strings, image_size, MAX_STEPS)?;
        let obs = Observations::new(&setup, 1);
        Ok(World {
            slot: Slot::new(setup.combo, setup.split, 0),
            setup,
            obs,
            history: Vec::new(),
        })
    }

    /// Starts the next episode: stream `seed`'s first with a seed, else the stream's next.
    #[pyo3(signature = (seed = None))]
    fn reset(&mut self, seed: Option<u64>) -> PyResult<()> {
        if let Some(s) = seed {
            check_seed(s)?;
        }
        self.slot.reset(self.setup.split, seed);
        self.history.clear();
        Ok(())
    }

    /// Takes `action`; returns Gymnasium's (observation, reward, terminated, truncated, info),
    /// in one call, as a step is most of what an env does.
    #[pyo3(signature = (action, expert = false))]
    fn step<'py>(&mut self, py: Python<'py>, action: i64, expert: bool) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
        let out = step_slot(&mut self.slot, &self.setup, action).map_err(|e| {
            if self.slot.env.status() == Status::Running { PyValueError::new_err(e) } else { PyRuntimeError::new_err(e) }
        })?;
        self.history.push(action as u8);
        let obs = self.observation(py)?;
        let info = self.info(py, expert)?;
        (obs, out.reward, out.terminated, out.truncated, info).into_pyobject(py)
    }

    fn observation<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.obs.write(&self.setup, 0, &self.slot.env);
        self.obs.to_dict(py, false, self.setup.bytes_strings)
    }

    #[pyo3(signature = (expert = false))]
    fn info<'py>(&self, py: Python<'py>, expert: bool) -> PyResult<Bound<'py, PyDict>> {
        info_dict(py, &self.slot.info(expert))
    }

    /// The expert's next action, -1 once the episode is over.
    fn expert_action(&self) -> i64 {
        self.slot.expert_action()
    }

    /// The TopView frame, `[size, size, 3]` uint8.
    fn render_rgb<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let size = self.setup.image_size();
        let mut hwc = vec![0u8; 3 * size * size];
        self.setup.observer.renderer().render_as(coin_env::View::Top, self.slot.env.state(), &mut hwc, Layout::Hwc);
        let a = Array::from_shape_vec(IxDyn(&[size, size, 3]), hwc).expect("buffer fits its shape");
        Ok(a.into_pyarray(py).into_any())
    }

    fn render_ansi(&self) -> String {
        ansi(&self.slot.env)
    }

    /// The state as `coin data export` writes an `initial_state`.
    fn state_json<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        data::state_json(py, &coin_env::export::StateJson::of(self.slot.env.state()))
    }

    /// (stream seed, resets since it, actions since the last reset): enough to rebuild the
    /// world exactly, as it is deterministic.
    fn state(&self) -> (u64, u64, Vec<u8>) {
        (self.slot.seed, self.slot.k, self.history.clone())
    }

    /// Rebuilds the world from [`World::state`].
    fn restore(&mut self, seed: u64, k: u64, actions: Vec<u8>) -> PyResult<()> {
        check_seed(seed)?;
        self.slot.seed = seed;
        self.slot.k = k;
        self.slot.index = continuation(seed, k);
        self.slot.env = Env::new(self.setup.combo, self.setup.split.seed(self.slot.index));
        self.history.clear();
        for a in actions {
            step_slot(&mut self.slot, &self.setup, a as i64).map_err(PyValueError::new_err)?;
            self.history.push(a);
        }
        Ok(())
    }
}

/// How a vector env starts the next episode of a world that ended (Gymnasium's
/// `AutoresetMode`).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Autoreset {
    NextStep,
    SameStep,
    Disabled,
}

/// N worlds of one combination, stepped together: what `coin_gym.CoinVectorEnv` steps. Every
/// world plays exactly what a `World` reset and stepped the same way would.
#[pyclass(module = "coin_gym._core")]
struct VectorWorld {
    setup: Setup,
    slots: Vec<Slot>,
    /// Worlds whose episode ended on the last step (the next step resets them in NextStep).
    ended: Vec<bool>,
    mode: Autoreset,
    expert: bool,
    obs: Observations,
}

#[pymethods]
impl VectorWorld {
    #[new]
    #[pyo3(signature = (combination, num_envs, autoreset = "NextStep", expert = false, split = "train", reward = "minigrid", strings = "text", image_size = 64, max_episode_steps = MAX_STEPS))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        combination: &str,
        num_envs: usize,
        autoreset: &str,
        expert: bool,
        split: &str,
        reward: &str,
        strings: &str,
        image_size: usize,
        max_episode_steps: usize,
    ) -> PyResult<VectorWorld> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs 0: a vector env needs at least one world"));
        }
        let mode = match autoreset {
            "NextStep" => Autoreset::NextStep,
            "SameStep" => Autoreset::SameStep,
            "Disabled" => Autoreset::Disabled,
            _ => return Err(PyValueError::new_err(format!("unknown autoreset mode '{autoreset}'; expected NextStep, SameStep or Disabled"))),
        };
        let setup = Setup::new(combination, split, reward, strings, image_size, max_episode_steps)?;
        let obs = Observations::new(&setup, num_envs);
        Ok(VectorWorld {
            slots: (0..num_envs).map(|_| Slot::new(setup.combo, setup.split, 0)).collect(),
            ended: vec![false; num_envs],
            mode,
            expert,
            setup,
            obs,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Resets the worlds `mask` picks (all without one), world `i` with `seeds[i]` (`None`:
    /// its stream's next episode). Returns (observations of all worlds, info arrays, which
    /// worlds the info holds).
    #[pyo3(signature = (seeds, mask = None))]
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<Option<u64>>, mask: Option<Vec<bool>>) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let n = self.slots.len();
        if seeds.len() != n {
            return Err(PyValueError::new_err(format!("{} seeds for {n} worlds", seeds.len())));
        }
        for s in seeds.iter().flatten() {
            check_seed(*s)?;
        }
        let mask = mask.unwrap_or_else(|| vec![true; n]);
        if mask.len() != n {
            return Err(PyValueError::new_err(format!("a reset_mask of {} for {n} worlds", mask.len())));
        }
        let (setup, slots, ended) = (&self.setup, &mut self.slots, &mut self.ended);
        py.detach(|| {
            for i in (0..n).filter(|&i| mask[i]) {
                slots[i].reset(setup.split, seeds[i]);
                ended[i] = false;
            }
        });
        let infos: Vec<Info> = self.slots.iter().map(|s| s.info(self.expert)).collect();
        let obs = self.observe(py)?;
        Ok((obs, info_arrays(py, &infos)?))
    }

    /// Steps every world. Returns (observations, rewards, terminated, truncated, info arrays,
    /// final) where `final`, in SameStep mode when a world's episode ended on this step, is
    /// `(indices, observations, info arrays)` of those worlds before their reset; else `None`.
    fn step<'py>(&mut self, py: Python<'py>, actions: PyReadonlyArray1<'py, i64>) -> PyResult<Bound<'py, pyo3::types::PyTuple>> {
        let n = self.slots.len();
        let actions = actions.as_slice()?.to_vec();
        if actions.len() != n {
            return Err(PyValueError::new_err(format!("{} actions for {n} worlds", actions.len())));
        }
        if self.mode == Autoreset::Disabled {
            if let Some(i) = self.ended.iter().position(|&e| e) {
                return Err(PyRuntimeError::new_err(format!(
                    "world {i}'s episode is over and autoreset is Disabled; reset it with reset(options={{'reset_mask': ...}}) first"
                )));
            }
        }
        // Every action is checked before any world moves, so a bad one changes nothing.
        let num_actions = self.setup.combo.action.num_actions() as i64;
        if let Some(i) = actions.iter().position(|a| !(0..num_actions).contains(a)) {
            return Err(PyValueError::new_err(format!(
                "world {i}: action {} is not in the {} action space (0..{num_actions})",
                actions[i], self.setup.combo.action
            )));
        }
        let (setup, mode, expert) = (&self.setup, self.mode, self.expert);
        let (slots, ended) = (&mut self.slots, &mut self.ended);
        let mut outcomes = vec![Outcome::default(); n];
        // For SameStep: the ended worlds' last observation and info, before their reset.
        let mut finals: Vec<(usize, Info)> = Vec::new();
        // Made when the first world ends, not on every step.
        let mut final_obs: Option<Observations> = None;
        let mut final_dicts = Vec::new();
        let result: Result<(), String> = py.detach(|| {
            for i in 0..n {
                if mode == Autoreset::NextStep && ended[i] {
                    slots[i].reset(setup.split, None);
                    continue;
                }
                outcomes[i] = step_slot(&mut slots[i], setup, actions[i]).map_err(|e| format!("world {i}: {e}"))?;
            }
            Ok(())
        });
        result.map_err(PyValueError::new_err)?;
        for i in 0..n {
            let o = outcomes[i];
            let over = o.terminated || o.truncated;
            if mode == Autoreset::SameStep && over {
                finals.push((i, slots[i].info(expert)));
                let o = final_obs.get_or_insert_with(|| Observations::new(setup, 1));
                o.write(setup, 0, &slots[i].env);
                final_dicts.push(o.to_dict(py, false, setup.bytes_strings)?);
                slots[i].reset(setup.split, None);
            }
            ended[i] = over;
        }
        let infos: Vec<Info> = self.slots.iter().map(|s| s.info(expert)).collect();
        let obs = self.observe(py)?;
        let rewards: Vec<f64> = outcomes.iter().map(|o| o.reward).collect();
        let terminated: Vec<bool> = outcomes.iter().map(|o| o.terminated).collect();
        let truncated: Vec<bool> = outcomes.iter().map(|o| o.truncated).collect();
        let finals_py = if !finals.is_empty() {
            let mut all = vec![Info { success: false, steps: 0, episode: 0, seed: 0, expert_action: expert.then_some(0) }; n];
            for &(i, info) in &finals {
                all[i] = info;
            }
            let indices: Vec<usize> = finals.iter().map(|f| f.0).collect();
            (indices, PyList::new(py, final_dicts)?, info_arrays(py, &all)?).into_pyobject(py)?.into_any()
        } else {
            py.None().into_bound(py)
        };
        (obs, rewards.into_pyarray(py), terminated.into_pyarray(py), truncated.into_pyarray(py), info_arrays(py, &infos)?, finals_py).into_pyobject(py)
    }

    /// Every world's expert action, -1 where its episode is over.
    fn expert_actions<'py>(&self, py: Python<'py>) -> Bound<'py, numpy::PyArray1<i64>> {
        self.slots.iter().map(Slot::expert_action).collect::<Vec<_>>().into_pyarray(py)
    }
}

impl VectorWorld {
    fn observe<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (setup, slots, obs) = (&self.setup, &self.slots, &mut self.obs);
        py.detach(|| {
            for (i, s) in slots.iter().enumerate() {
                obs.write(setup, i, &s.env);
            }
        });
        obs.to_dict(py, true, setup.bytes_strings)
    }
}

/// The world's names and sizes, for the Python package to build its spaces from.
#[pyfunction]
fn combinations() -> Vec<String> {
    Combination::all().map(|c| c.to_string()).collect()
}

#[pyfunction]
fn action_names(action_space: &str) -> PyResult<Vec<String>> {
    let space: ActionSpace = action_space.parse().map_err(value_error)?;
    Ok(space.actions().map(|a| a.label()).collect())
}

#[pymodule]
#[pyo3(name = "_core")]
fn core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<World>()?;
    m.add_class::<VectorWorld>()?;
    m.add_class::<agent::Agent>()?;
    m.add_class::<data::Dataset>()?;
    m.add_function(wrap_pyfunction!(data::generate, m)?)?;
    m.add_function(wrap_pyfunction!(combinations, m)?)?;
    m.add_function(wrap_pyfunction!(action_names, m)?)?;
    m.add_function(wrap_pyfunction!(episode_index, m)?)?;
    m.add("CHARSET", CHARSET)?;
    m.add("OBSERVATION_BYTES", OBSERVATION_BYTES)?;
    m.add("INSTRUCTION_BYTES", INSTRUCTION_BYTES)?;
    m.add("MAX_STEPS", MAX_STEPS)?;
    m.add("EVAL_SEED_BASE", coin_env::rng::EVAL_SEED_BASE)?;
    Ok(())
}
