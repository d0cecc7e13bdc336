//! `coin experiment NAME`: the paper's experiments, one command each, and `coin report`, which
//! makes their tables and plots from the results they wrote.
//!
//! Every experiment runs the very `coin` commands a user would, printing each, and skips every
//! step whose output it already has: run it again after an interruption and it goes on, and
//! experiments sharing one `--out` share its dataset and the agents they have in common.

mod holdout;
mod new_observation;
mod report;

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use coin_env::ObservationSpace;
use coin_modules::Preset;

use super::{Combos, UsageError, combos_arg};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Experiment {
    /// §5.1: 25, 50 and 75 % of the combinations held out at random.
    RandomHoldout,
    /// §5.1: a constant number of training episodes over more or fewer combinations.
    FixedBudget,
    /// §5.2: the image observations with BringObject and PickupInOrder held out, alone and with
    /// random further hold-outs.
    HardHoldout,
    /// §5.3: a new observation space plugged into the live frozen agent.
    NewObservation,
    /// The baseline: one agent per combination, same architecture.
    Individual,
}

impl std::fmt::Display for Experiment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.to_possible_value().expect("no variant is skipped").get_name())
    }
}

#[derive(Args)]
pub struct ExperimentArgs {
    experiment: Experiment,
    #[arg(long)]
    preset: Preset,
    #[arg(long)]
    out: PathBuf,
    /// Seeds 0..K: each draws its own hold-out and initial weights; tables give mean ± standard
    /// deviation over combinations and seeds.
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// new-observation: only these observation spaces (all six by default).
    #[arg(long, value_delimiter = ',')]
    spaces: Vec<ObservationSpace>,
    /// individual: only the preset's combinations that this spec names (all by default).
    #[arg(long, value_parser = combos_arg)]
    combos: Option<Combos>,
    /// Expert episodes per combination of the hold-out and single-combination agents (the
    /// preset's scale by default); fixed-budget's agents keep their budgets.
    #[arg(long)]
    episodes: Option<usize>,
    /// A run configuration (JSON, any subset of `controller`, `model`, `train`) over the
    /// preset's for every agent trained, e.g. `configs/paper-recipe.json` for the paper's recipe.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Args)]
pub struct ReportArgs {
    /// An experiment's --out folder.
    dir: PathBuf,
}

pub fn run(a: ExperimentArgs) -> anyhow::Result<()> {
    if a.seeds == 0 {
        return Err(UsageError("--seeds 0 asks for nothing; give at least 1".into()).into());
    }
    if !a.spaces.is_empty() && a.experiment != Experiment::NewObservation {
        return Err(UsageError(format!("--spaces is for new-observation, not {}", a.experiment)).into());
    }
    if a.episodes.is_some() && a.experiment == Experiment::NewObservation {
        return Err(UsageError("--episodes is for the hold-out experiments and individual, not new-observation".into()).into());
    }
    if a.episodes == Some(0) {
        return Err(UsageError("--episodes 0 trains on nothing; give at least 1".into()).into());
    }
    if a.combos.is_some() && a.experiment != Experiment::Individual {
        return Err(UsageError(format!("--combos is for individual, not {}", a.experiment)).into());
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // Passed to every `coin train` of the experiment.
    let config: Vec<String> = a.config.iter().flat_map(|c| ["--config".to_string(), c.display().to_string()]).collect();
    match a.experiment {
        Experiment::NewObservation => {
            if a.seeds > 1 {
                return Err(UsageError("new-observation runs one seed; drop --seeds".into()).into());
            }
            new_observation::run(a.preset, &a.out, &a.spaces, &config)?
        }
        e => {
            let only = a.combos.map(|c| c.0).unwrap_or_default();
            holdout::run(e, a.preset, a.episodes, &a.out, a.seeds, &only, &config)?
        }
    }
    report::write(&a.out)
}

pub fn run_report(a: ReportArgs) -> anyhow::Result<()> {
    report::write(&a.dir)
}
