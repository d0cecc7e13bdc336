//! The paper's experiments with agents trained on part of the grid and played on all of it
//! (§5.1–5.2 and appendix A.3): random hold-outs, a fixed budget of episodes, the hard
//! hold-out, and one agent per combination. Every agent is a `coin train` run under
//! `DIR/runs/`, every evaluation a `coin eval` report under `DIR/evals/`, and the completion
//! rates of all of them go into `DIR/results.json`, from which `coin report` makes the tables
//! and plots.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use coin_env::spaces::{format_spec, random_split};
use coin_env::{ActionSpace, Combination, InstructionSpace, ObservationSpace};
use coin_modules::Preset;
use coin_modules::eval::EvalReport;
use serde::{Deserialize, Serialize};

use crate::{Coin, Experiment, UsageError, trained};

/// The grid and budgets an experiment runs at, per preset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scale {
    pub observations: Vec<ObservationSpace>,
    pub actions: Vec<ActionSpace>,
    pub instructions: Vec<InstructionSpace>,
    /// Expert episodes per combination for the hold-out agents and the single-combination ones.
    pub episodes: usize,
    pub epochs: usize,
    /// Epochs of a single-combination agent (its data is one combination's, so it gets more).
    pub individual_epochs: usize,
    /// Evaluation episodes per combination.
    pub eval_episodes: usize,
    /// Every space is in at least this many training combinations (the paper: 4).
    pub min_per_space: usize,
    /// Random hold-outs, % of the grid held out.
    pub holdouts: Vec<u32>,
    /// Fixed budget: (% of the grid trained on, episodes per combination).
    pub budget: Vec<(u32, usize)>,
    /// Hard hold-outs, % of the grid held out in all (the hard combinations at least).
    pub hard_levels: Vec<u32>,
}

impl Scale {
    /// `paper` is the paper's grid and budgets (episodes and epochs as the `paper` preset).
    /// `cpu` is a documented sub-grid that runs on 2 cores in one to two hours per experiment:
    /// every observation space, Cardinals and MoveNW, GoTo, PickupColor and the two hard
    /// instructions (48 combinations). `tiny` runs in the tests.
    pub fn of(preset: Preset) -> Scale {
        use {ActionSpace as A, InstructionSpace as I, ObservationSpace as O};
        match preset {
            Preset::Tiny => Scale {
                observations: vec![O::Grid, O::TopView, O::SideView],
                actions: vec![A::Cardinals, A::MoveNw],
                instructions: vec![I::GoTo, I::BringObject],
                episodes: 16,
                epochs: 1,
                individual_epochs: 1,
                eval_episodes: 3,
                min_per_space: 1,
                // Two levels each keep the tests short; 20 % of 12 combinations cannot hold all
                // three observation spaces.
                holdouts: vec![25, 75],
                budget: vec![(75, 8), (25, 24)],
                hard_levels: vec![8, 55],
            },
            Preset::Cpu => Scale {
                observations: ObservationSpace::ALL.to_vec(),
                actions: vec![A::Cardinals, A::MoveNw],
                instructions: vec![I::GoTo, I::PickupColor, I::BringObject, I::PickupInOrder],
                // 600 and not 200: six passes over 600 episodes reached 0.64 seen on the `cpu`
                // probe (2 seeds), over 200 0.46, and 18 passes over 200 0.58 (overfitting).
                episodes: 600,
                epochs: 6,
                individual_epochs: 12,
                eval_episodes: 30,
                min_per_space: 1,
                holdouts: vec![25, 50, 75],
                budget: vec![(80, 100), (40, 200), (20, 400)],
                hard_levels: vec![8, 32, 55],
            },
            Preset::Paper => Scale {
                observations: ObservationSpace::ALL.to_vec(),
                actions: ActionSpace::ALL.to_vec(),
                instructions: InstructionSpace::ALL.to_vec(),
                episodes: 2048,
                epochs: 80,
                individual_epochs: 80,
                eval_episodes: 100,
                min_per_space: 4,
                holdouts: vec![25, 50, 75],
                budget: vec![(80, 1 << 10), (40, 1 << 11), (20, 1 << 12)],
                hard_levels: vec![8, 32, 55],
            },
        }
    }

    /// Every combination of the grid, in index order.
    pub fn combos(&self) -> Vec<Combination> {
        let mut out: Vec<Combination> = (self.observations.iter())
            .flat_map(|&obs| {
                self.actions.iter().flat_map(move |&action| self.instructions.iter().map(move |&instruction| Combination { obs, action, instruction }))
            })
            .collect();
        out.sort();
        out
    }

    /// The paper's hard combinations within the grid: the image observations with BringObject
    /// and PickupInOrder (§5.2: 20 of the 240).
    pub fn hard(&self) -> Vec<Combination> {
        let hard_obs = [ObservationSpace::TopView, ObservationSpace::SideView];
        let hard_instr = [InstructionSpace::BringObject, InstructionSpace::PickupInOrder];
        self.combos().into_iter().filter(|c| hard_obs.contains(&c.obs) && hard_instr.contains(&c.instruction)).collect()
    }

    /// The dataset holds enough episodes for every agent.
    fn data_episodes(&self) -> usize {
        self.budget.iter().map(|b| b.1).chain([self.episodes]).max().unwrap_or(self.episodes)
    }
}

/// One trained agent and its completion rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub experiment: String,
    /// What it is within its experiment: `random-25`, `budget-80`, `hard-32`, or the
    /// combination of a single-combination agent.
    pub group: String,
    pub seed: u64,
    pub trained_on: Vec<String>,
    pub episodes: usize,
    pub epochs: usize,
    /// Completion per combination played (every combination of the grid; a single-combination
    /// agent plays its own).
    pub completion: BTreeMap<String, f64>,
}

/// `DIR/results.json`: every agent's rates, keyed by its run's name.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Results {
    pub preset: String,
    pub scale: Scale,
    pub runs: BTreeMap<String, RunResult>,
}

impl Results {
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("results.json")
    }

    pub fn read(dir: &Path) -> anyhow::Result<Option<Results>> {
        let path = Results::path(dir);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let r = serde_json::from_str(&text).with_context(|| format!("{} is not a results file of `coin experiment`", path.display()))?;
        Ok(Some(r))
    }

    /// The results in `dir`, or new ones; a folder of another preset or scale is refused, as
    /// its runs would mix with these.
    fn open(dir: &Path, preset: Preset, scale: Scale) -> anyhow::Result<Results> {
        match Results::read(dir)? {
            // Only the episodes per combination differ: say which, and how to go on.
            Some(r) if r.preset == preset.to_string() && r.scale != scale && Scale { episodes: scale.episodes, ..r.scale.clone() } == scale => {
                Err(UsageError(format!(
                    "{} holds agents trained on {} episodes per combination, and this asks for {}; give --episodes {} or another --out",
                    dir.display(),
                    r.scale.episodes,
                    scale.episodes,
                    r.scale.episodes
                ))
                .into())
            }
            Some(r) if r.preset != preset.to_string() || r.scale != scale => {
                Err(UsageError(format!("{} holds results of the {} preset at another scale; give another --out", dir.display(), r.preset)).into())
            }
            Some(r) => Ok(r),
            None => Ok(Results { preset: preset.to_string(), scale, runs: BTreeMap::new() }),
        }
    }
}

/// One agent to train and play.
struct Agent {
    name: String,
    experiment: Experiment,
    group: String,
    seed: u64,
    train: Vec<Combination>,
    episodes: usize,
    epochs: usize,
    play: Vec<Combination>,
}

/// Whether an instruction space names what the agent must find (a colour, a shape, an
/// object): all but GoTo (a cell) and PickupN (a count).
fn names_an_object(i: InstructionSpace) -> bool {
    !matches!(i, InstructionSpace::GoTo | InstructionSpace::PickupN)
}

/// How many redraws [`hard_split`] tries before it gives up.
const HARD_REDRAWS: u64 = 100;

/// A hard hold-out's training combinations, `train` of `easy`: the seed's random draw, or, if
/// it leaves an image space no combination whose instruction names an object, the first draw
/// of seeds `seed + 1000 k` (k = 1, 2, ...) that does not. An image module that never tells
/// objects apart cannot compose the hard combinations; the paper's 240-combination grid keeps
/// object tasks for both image spaces at every level, the `cpu` sub-grid's draws at 32 and
/// 55 % need not.
fn hard_split(easy: &[Combination], train: usize, min_per_space: usize, seed: u64) -> Option<Vec<Combination>> {
    let images = [ObservationSpace::TopView, ObservationSpace::SideView];
    let keeps_objects = |t: &[Combination]| {
        images
            .iter()
            .all(|&o| !easy.iter().any(|c| c.obs == o && names_an_object(c.instruction)) || t.iter().any(|c| c.obs == o && names_an_object(c.instruction)))
    };
    (0..HARD_REDRAWS).filter_map(|k| random_split(easy, train, min_per_space, seed + 1000 * k)).map(|(t, _)| t).find(|t| keeps_objects(t))
}

/// The agents of `experiment` for `seed`, in the order they run.
fn agents(experiment: Experiment, scale: &Scale, seed: u64, only: &[Combination]) -> anyhow::Result<Vec<Agent>> {
    let all = scale.combos();
    let n = all.len();
    let split = |from: &[Combination], train: usize, what: &str| {
        random_split(from, train, scale.min_per_space, seed)
            .ok_or_else(|| UsageError(format!("{what}: no choice of {train} of {n} combinations holds every space {} times", scale.min_per_space)))
    };
    let agent = |experiment: Experiment, group: String, train: Vec<Combination>, episodes: usize| Agent {
        name: format!("{group}/seed-{seed}"),
        experiment,
        group,
        seed,
        train,
        episodes,
        epochs: scale.epochs,
        play: all.clone(),
    };
    let random = |pct: u32| -> anyhow::Result<Agent> {
        let held = (pct as usize * n + 50) / 100;
        let (train, _) = split(&all, n - held, &format!("a {pct} % hold-out"))?;
        Ok(agent(Experiment::RandomHoldout, format!("random-{pct}"), train, scale.episodes))
    };
    let individual = |c: Combination| Agent {
        name: format!("individual/{}/seed-{seed}", c.to_string().replace(':', "-")),
        experiment: Experiment::Individual,
        group: c.to_string(),
        seed,
        train: vec![c],
        episodes: scale.episodes,
        epochs: scale.individual_epochs,
        play: vec![c],
    };
    Ok(match experiment {
        Experiment::RandomHoldout => {
            let mut out: Vec<Agent> = scale.holdouts.iter().map(|&p| random(p)).collect::<anyhow::Result<_>>()?;
            // The paper's comparison on the unseen: one agent per combination the smallest
            // hold-out held out (its draw is the seed's, so each seed has its own).
            if let Some(first) = out.first() {
                let unseen: Vec<Combination> = all.iter().filter(|c| !first.train.contains(c)).copied().collect();
                out.extend(unseen.into_iter().map(individual));
            }
            out
        }
        Experiment::FixedBudget => (scale.budget.iter())
            .map(|&(pct, episodes)| {
                let (train, _) = split(&all, (pct as usize * n + 50) / 100, &format!("training on {pct} %"))?;
                Ok(agent(experiment, format!("budget-{pct}"), train, episodes))
            })
            .collect::<anyhow::Result<_>>()?,
        Experiment::HardHoldout => {
            let hard = scale.hard();
            let easy: Vec<Combination> = all.iter().filter(|c| !hard.contains(c)).copied().collect();
            let mut out = Vec::new();
            for &level in &scale.hard_levels {
                let held = ((level as usize * n + 50) / 100).max(hard.len());
                let train = hard_split(&easy, n - held, scale.min_per_space, seed).ok_or_else(|| {
                    UsageError(format!(
                        "a {level} % hard hold-out: no choice of {} of {n} combinations holds every space and an object task for each image space",
                        n - held
                    ))
                })?;
                out.push(agent(experiment, format!("hard-{level}"), train, scale.episodes));
            }
            // The paper's comparisons: a random 25 % hold-out, one agent per hard combination.
            out.push(random(25)?);
            out.extend(hard.into_iter().map(individual));
            out
        }
        Experiment::Individual => all.into_iter().filter(|c| only.is_empty() || only.contains(c)).map(individual).collect(),
        Experiment::NewObservation => unreachable!("new-observation has its own runner"),
    })
}

/// Runs `experiment` for every seed into `dir`, skipping what is done there; `only`, if not
/// empty, keeps those of the grid's combinations (for `individual`).
/// `episodes` replaces the scale's episodes per combination of the hold-out and
/// single-combination agents.
///
/// Several `coin experiment` commands may share `dir` (one per core): each agent is trained
/// by whichever takes its lock first, an agent another command is training is left for last
/// and then waited for, and every result is merged into `results.json` under a lock.
#[allow(clippy::too_many_arguments)]
pub fn run(
    coin: &Coin,
    experiment: Experiment,
    preset: Preset,
    episodes: Option<usize>,
    dir: &Path,
    seeds: u64,
    only: &[Combination],
    config: &[String],
) -> anyhow::Result<()> {
    let mut scale = Scale::of(preset);
    if let Some(n) = episodes {
        scale.episodes = n;
    }
    let scale = Results::open(dir, preset, scale)?.scale;
    if !only.is_empty() && !scale.combos().iter().any(|c| only.contains(c)) {
        return Err(UsageError(format!("--combos names none of the {preset} scale's combinations ({})", format_spec(&scale.combos()))).into());
    }
    let all = scale.combos();
    println!("== expert episodes of the {} combinations of the {preset} scale", all.len());
    let data = dir.join("data").display().to_string();
    coin.run(&["data", "gen", "--out", &data, "--combos", &format_spec(&all), "--episodes", &scale.data_episodes().to_string()])?;
    let ctx = AgentContext { coin, dir, preset, scale: &scale, data: &data, config };
    let mut busy = Vec::new();
    for seed in 0..seeds {
        for a in agents(experiment, &scale, seed, only)? {
            match Lock::try_take(&ctx.lock_path(&a))? {
                Some(lock) => ctx.play(a, lock)?,
                None => busy.push(a),
            }
        }
    }
    for a in busy {
        println!("\n== {}: another `coin experiment` on {} is training it; waiting", a.name, dir.display());
        let lock = Lock::take(&ctx.lock_path(&a))?;
        ctx.play(a, lock)?;
    }
    Ok(())
}

/// What every agent of one `coin experiment` shares.
struct AgentContext<'a> {
    coin: &'a Coin,
    dir: &'a Path,
    preset: Preset,
    scale: &'a Scale,
    data: &'a str,
    config: &'a [String],
}

impl AgentContext<'_> {
    fn lock_path(&self, a: &Agent) -> PathBuf {
        self.dir.join("runs").join(format!("{}.lock", a.name))
    }

    /// Trains, evaluates and records `a`, unless `results.json` has it; `_lock` is its lock.
    fn play(&self, a: Agent, _lock: Lock) -> anyhow::Result<()> {
        let (coin, s) = (self.coin, |p: &Path| p.display().to_string());
        if Results::read(self.dir)?.is_some_and(|r| r.runs.contains_key(&a.name)) {
            return Ok(());
        }
        let run = self.dir.join("runs").join(&a.name);
        println!("\n== {}: trained on {} combinations, {} episodes each", a.name, a.train.len(), a.episodes);
        if trained(&run, a.epochs) {
            println!("{} is trained already", run.display());
        } else if run.join("run.json").exists() {
            coin.run(&["train", "--resume", "--data", self.data, "--epochs", &a.epochs.to_string(), "--out", &s(&run)])?;
        } else {
            let (episodes, epochs, seed) = (a.episodes.to_string(), a.epochs.to_string(), a.seed.to_string());
            let (train, preset, run) = (format_spec(&a.train), self.preset.to_string(), s(&run));
            let mut args = vec![
                "train",
                "--data",
                self.data,
                "--combos",
                &train,
                "--episodes",
                &episodes,
                "--preset",
                &preset,
                "--epochs",
                &epochs,
                "--seed",
                &seed,
                "--out",
                &run,
            ];
            args.extend(self.config.iter().map(String::as_str));
            coin.run(&args)?;
        }
        let json = self.dir.join("evals").join(format!("{}.json", a.name));
        if !json.exists() {
            std::fs::create_dir_all(json.parent().expect("a file has a parent")).with_context(|| format!("creating {}", json.display()))?;
            let n = self.scale.eval_episodes.to_string();
            coin.run(&["eval", "--run", &s(&run), "--combos", &format_spec(&a.play), "--episodes", &n, "--json", &s(&json)])?;
        }
        let report: EvalReport = coin_modules::checkpoint::read_json(&json, "evaluation report")?;
        let r = RunResult {
            experiment: a.experiment.to_string(),
            group: a.group,
            seed: a.seed,
            trained_on: a.train.iter().map(|c| c.to_string()).collect(),
            episodes: a.episodes,
            epochs: a.epochs,
            completion: report.combos.iter().map(|c| (c.combo.clone(), c.completion)).collect(),
        };
        // Another command may have added its agents since this one read the file.
        let _merge = Lock::take(&self.dir.join("results.lock"))?;
        let mut results = Results::open(self.dir, self.preset, self.scale.clone())?;
        results.runs.insert(a.name, r);
        coin_modules::checkpoint::write_json(&results, &Results::path(self.dir))?;
        Ok(())
    }
}

/// An exclusive lock on a file, held until dropped (the system frees it when a process dies).
struct Lock {
    _file: std::fs::File,
}

impl Lock {
    fn open(path: &Path) -> anyhow::Result<std::fs::File> {
        std::fs::create_dir_all(path.parent().expect("a lock has a parent")).with_context(|| format!("creating {}", path.display()))?;
        std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path).with_context(|| format!("opening {}", path.display()))
    }

    /// Waits for the lock.
    fn take(path: &Path) -> anyhow::Result<Lock> {
        let f = Lock::open(path)?;
        f.lock().with_context(|| format!("locking {}", path.display()))?;
        Ok(Lock { _file: f })
    }

    /// The lock, or `None` where another process holds it.
    fn try_take(path: &Path) -> anyhow::Result<Option<Lock>> {
        let f = Lock::open(path)?;
        match f.try_lock() {
            Ok(()) => Ok(Some(Lock { _file: f })),
            Err(std::fs::TryLockError::WouldBlock) => Ok(None),
            Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("locking {}", path.display())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_has_feasible_splits_with_the_hard_combinations_held_out() {
        for preset in [Preset::Tiny, Preset::Cpu, Preset::Paper] {
            let scale = Scale::of(preset);
            let n = scale.combos().len();
            for e in [Experiment::RandomHoldout, Experiment::FixedBudget, Experiment::HardHoldout] {
                for seed in 0..3 {
                    let agents = agents(e, &scale, seed, &[]).unwrap_or_else(|err| panic!("{preset} {e}: {err}"));
                    for a in agents.iter().filter(|a| a.experiment == e) {
                        assert!(!a.train.is_empty() && a.train.len() < n, "{}", a.name);
                        for &o in &scale.observations {
                            assert!(a.train.iter().filter(|c| c.obs == o).count() >= scale.min_per_space, "{} lacks {o}", a.name);
                        }
                        if e == Experiment::HardHoldout {
                            assert!(scale.hard().iter().all(|h| !a.train.contains(h)), "{} trains on a hard combination", a.name);
                            // Each image space still learns to tell objects apart.
                            for o in [ObservationSpace::TopView, ObservationSpace::SideView].into_iter().filter(|o| scale.observations.contains(o)) {
                                let objects =
                                    scale.instructions.iter().any(|&i| names_an_object(i) && !scale.hard().iter().any(|h| h.obs == o && h.instruction == i));
                                assert!(
                                    !objects || a.train.iter().any(|c| c.obs == o && names_an_object(c.instruction)),
                                    "{} leaves {o} no object task",
                                    a.name
                                );
                            }
                        }
                    }
                }
            }
        }
        assert_eq!(Scale::of(Preset::Paper).hard().len(), 20);
        assert_eq!(Scale::of(Preset::Cpu).hard().len(), 8);
    }

    #[test]
    fn a_folder_of_agents_trained_on_other_episodes_is_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let at = |episodes| Scale { episodes, ..Scale::of(Preset::Cpu) };
        let results = Results { preset: "cpu".into(), scale: at(200), runs: BTreeMap::new() };
        coin_modules::checkpoint::write_json(&results, &Results::path(dir.path())).unwrap();
        let err = Results::open(dir.path(), Preset::Cpu, at(600)).unwrap_err().to_string();
        assert!(err.contains("trained on 200 episodes") && err.contains("asks for 600") && err.contains("--episodes 200"), "{err}");
        assert_eq!(Results::open(dir.path(), Preset::Cpu, at(200)).unwrap().scale, at(200));
        let err = Results::open(dir.path(), Preset::Tiny, Scale::of(Preset::Tiny)).unwrap_err().to_string();
        assert!(err.contains("cpu preset at another scale"), "{err}");
    }

    #[test]
    fn hold_outs_are_seeded_and_sized_as_asked() {
        let scale = Scale::of(Preset::Cpu);
        let all = agents(Experiment::RandomHoldout, &scale, 0, &[]).unwrap();
        let (a, singles): (Vec<Agent>, Vec<Agent>) = all.into_iter().partition(|a| a.experiment == Experiment::RandomHoldout);
        assert_eq!(a.iter().map(|a| a.train.len()).collect::<Vec<_>>(), [36, 24, 12]);
        // One single-combination agent on each of the 12 the 25 % hold-out held out.
        let unseen: Vec<Combination> = scale.combos().into_iter().filter(|c| !a[0].train.contains(c)).collect();
        assert_eq!(singles.iter().map(|s| s.train.clone()).collect::<Vec<_>>(), unseen.iter().map(|&c| vec![c]).collect::<Vec<_>>());
        assert_eq!(unseen.len(), 12);
        let again = agents(Experiment::RandomHoldout, &scale, 0, &[]).unwrap();
        assert_eq!(a[0].train, again[0].train);
        assert_ne!(a[0].train, agents(Experiment::RandomHoldout, &scale, 1, &[]).unwrap()[0].train);
        // The hard hold-out's random 25 % agent is the random hold-out's: trained once.
        let hard = agents(Experiment::HardHoldout, &scale, 0, &[]).unwrap();
        let r25 = hard.iter().find(|h| h.name == "random-25/seed-0").unwrap();
        assert_eq!(r25.train, a[0].train);
        assert_eq!(hard.iter().filter(|h| h.experiment == Experiment::HardHoldout).map(|h| 48 - h.train.len()).collect::<Vec<_>>(), [8, 15, 26]);
        let budget = agents(Experiment::FixedBudget, &scale, 0, &[]).unwrap();
        assert_eq!(budget.iter().map(|b| b.train.len() * b.episodes).collect::<Vec<_>>(), [3800, 3800, 4000]);
    }
}
