//! A new observation space for a trained agent, end to end and in one process (paper §5.3): a
//! perception module for a space the agent has no module for is trained against the agent's
//! frozen controller and action head, which only answer questions (their action embeddings,
//! the heads' losses and gradients), then it is measured on the validation split.
//!
//! Here the new space is List, for the agent `examples/demo.rs` trained on Grid and Text:
//!
//! ```sh
//! cargo build --release && cargo run --release -p coin-examples --example demo
//! cargo run --release -p coin-examples --example new_observation [RUN] [OUT]
//! ```
//!
//! A space the world does not have yet takes, before this program can train a module for it:
//! the observation itself in `coin-env` (its variant of `ObservationSpace` in `env/src/spaces.rs`
//! and its encoding in `env/src/observation/`), its tensors in `coin-modules`
//! (`modules/src/batch.rs`) and its module (`modules/src/perception/`); ARCHITECTURE.md,
//! "Adding a space", lists every file. The training below is then the same, and so is plugging
//! the module into a running graph (`coin plug train`, which asks the same questions of the
//! graph's processes through their gradient services instead of [`LocalRest`]).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use candle_core::Device;
use coin_env::dataset::{DatasetSpec, generate};
use coin_env::{ActionSpace, ObservationSpace, Split, parse_spec};
use coin_modules::checkpoint::RunDir;
use coin_modules::model::{load_action_head, load_controller};
use coin_modules::plug::{LocalRest, PlugSpec, state_decoder_of, train_plugged};
use coin_modules::train::{Event, RunManifest};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let run = RunDir(PathBuf::from(args.next().unwrap_or_else(|| "runs/example-demo/run".into())));
    let out = PathBuf::from(args.next().unwrap_or_else(|| "runs/example-new-observation".into()));
    let stop = AtomicBool::new(false);
    let manifest =
        RunManifest::read(&run).map_err(|e| anyhow::anyhow!("{e}; train the agent first with `cargo run --release -p coin-examples --example demo`"))?;
    let modules = manifest.modules(&run)?;

    println!("== 1. The agent's controller and Cardinals head, frozen");
    let (controller, _) = load_controller(&modules.module("controller", None), &Device::Cpu, true, &manifest.config.model, 0)?;
    let (head, _) = load_action_head(&modules.module("action_head", Some("cardinals")), &Device::Cpu, true)?;
    let heads = BTreeMap::from([(ActionSpace::Cardinals, head)]);

    println!("\n== 2. Expert episodes of the new observation space");
    let combos = parse_spec("list:cardinals:go_to")?;
    let data = out.join("data");
    generate(&data, &DatasetSpec { combos: combos.clone(), episodes: 300, split: Split::Train }, 2, &|_| {}, &stop)?;

    println!("\n== 3. A List module trained against the frozen rest of the agent");
    let mut config = manifest.config.clone();
    config.train.epochs = 8;
    let module_run = out.join("list-module");
    let spec = PlugSpec {
        space: ObservationSpace::List,
        data,
        combos,
        episodes: None,
        config,
        tokenizer: run.tokenizer(),
        out: module_run.clone(),
        resume: module_run.join("run.json").exists(),
        device: Device::Cpu,
        token_embeddings: None,
        state_decoder: state_decoder_of(&run, &manifest, &Device::Cpu)?,
    };
    let mut rest = LocalRest { controller: &controller, heads: &heads };
    let mut on_event = |e: Event| {
        if let Event::Epoch(r) = e {
            println!("epoch {}: validation loss {:.4}, accuracy {:.1} %", r.epoch, r.validation_loss, 100.0 * r.validation_accuracy);
        }
    };
    let trained = train_plugged(&spec, &mut rest, &mut on_event, &stop)?;
    println!(
        "{}: the List module, {} epochs; `coin plug load --space list --run {} --graph G` plugs it into a running graph of this agent",
        module_run.display(),
        trained.epochs_done,
        module_run.display()
    );
    Ok(())
}
