//! `coin demo`: the main job. For now it shows the world end to end: a dataset of every
//! combination generated on all cores, its statistics, TopView and SideView frames, and expert
//! episodes stepped through the environment with their completion.

use std::path::PathBuf;

use clap::Args;
use coin_env::dataset::DatasetSpec;
use coin_env::observation::Observer;
use coin_env::render::View;
use coin_env::{Combination, Env, Split, Status, expert_action};

#[derive(Args)]
pub struct DemoArgs {
    /// Where the demo writes its dataset and pictures.
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    /// Episodes per combination in the demo dataset.
    #[arg(long, default_value_t = 16)]
    episodes: u64,
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let data = args.out.join("data");
    println!("== 1. A dataset of expert episodes for all 240 combinations");
    let spec = DatasetSpec {
        combos: Combination::all().collect(),
        episodes: args.episodes,
        split: Split::Train,
    };
    super::data::generate(&data, &spec, 0)?;
    println!("== 2. Its statistics");
    super::data::run(super::data::DataCommand::Stats { dir: data })?;

    println!("== 3. Frames of the two image spaces");
    let observer = Observer::new(256)?;
    // The first episode with four objects: the busiest kind of scene.
    let combo: Combination = "top_view:cardinals:bring_object".parse()?;
    let env = (0..)
        .map(|seed| Env::new(combo, seed))
        .find(|e| e.state().items().len() == 4)
        .expect("some seed has four objects");
    for (view, name) in [(View::Top, "top_view.png"), (View::Side, "side_view.png")] {
        let path = args.out.join(name);
        std::fs::write(&path, observer.renderer().png(view, env.state()))?;
        println!("{} ({})", path.display(), env.instruction().text());
    }
    println!(
        "The same scene in Text: {}",
        coin_env::observation::text(env.state())
    );

    println!("== 4. Expert episodes on unseen seeds of several combinations");
    for spec in [
        "text:rotations:go_to",
        "grid:knight_rotations:bring_conditional",
        "side_view:teleport_direction:pickup_in_order",
        "symbol:move_nw:sort_by_property",
    ] {
        let combo: Combination = spec.parse()?;
        let (mut done, mut steps) = (0, 0);
        let n = 20;
        for i in 0..n {
            let mut env = Env::new(combo, Split::Eval.seed(i));
            while env.status() == Status::Running {
                let a =
                    expert_action(env.state(), env.instruction(), combo.action).expect("a plan");
                env.step(a)?;
            }
            done += (env.status() == Status::Succeeded) as u32;
            steps += env.steps();
        }
        println!(
            "{combo:<48} completion {done}/{n}, mean length {:.1}",
            steps as f64 / n as f64
        );
    }
    Ok(())
}
