//! `coin-bench`: benchmarks that print machine-readable results and, where a peer exists, our
//! ratio to it measured in the same run.

mod env;
mod train;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "coin-bench", about = "COIN benchmarks")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The world: steps/s per observation space, expert episodes/s, frames/s; MiniGrid beside it.
    Env(env::EnvArgs),
    /// Training and inference of the COIN model; PyTorch beside it.
    Train(train::TrainArgs),
}

fn main() -> anyhow::Result<()> {
    coin_modules::runtime_setup();
    match Cli::parse().command {
        Command::Env(a) => env::run(a),
        Command::Train(a) => train::run(a),
    }
}
