//! `coin-bench`: benchmarks that print machine-readable results and, where a peer exists, our
//! ratio to it measured in the same run.

mod env;
mod graph;
mod hotplug;
mod learn;
mod mistakes;
mod python;
mod scaleout;
mod soak;
mod tables;
mod train;
mod watch;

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
    /// The process graph: per-hop latency beside raw iceoryx2 and a Unix socket; steps/s beside
    /// the in-process evaluator.
    Graph(graph::GraphArgs),
    /// Hot-plug: a module's start to its first served step, the gradient round trip beside
    /// in-process autograd, the other environments' step rate with a trainer beside without.
    Hotplug(hotplug::HotplugArgs),
    /// Load: the largest environment count the machine sustains, then minutes at it: memory of
    /// every process over time, messages lost, step latency percentiles.
    Soak(soak::SoakArgs),
    /// Learning: a fixed probe trained with several seeds; validation loss per space over
    /// training, completion, input dependence; JSON and a PNG of the curves.
    Learn(learn::LearnArgs),
    /// Python: `coin_gym` through Gymnasium beside MiniGrid and `SyncVectorEnv`, and
    /// `Agent.act` beside `coin eval`.
    Python(python::PythonArgs),
    /// A graph across two hosts made on this machine (network namespaces, needs root): per-hop
    /// latency through the bridges beside one host, steps/s with perception on the other host
    /// beside all on one, the bridges' CPU.
    Scaleout(scaleout::ScaleoutArgs),
    /// `coin watch`: the graph's steps/s and step latency with a watcher and 50 clients beside
    /// the same graph without, in paired rounds.
    Watch(watch::WatchArgs),
    /// A markdown table (mean ± std over seeds, minimum) of `learn` results.
    LearnTable(learn::TableArgs),
    /// The performance guide's tables, made from bench/results/*.json.
    Tables(tables::TablesArgs),
    /// (Internal) the far end of the per-hop measurement.
    #[command(hide = true)]
    GraphEcho(graph::EchoArgs),
    /// (Internal) an end of the scale-out per-hop measurement.
    #[command(hide = true)]
    ScaleoutHop(scaleout::HopArgs),
}

fn main() -> anyhow::Result<()> {
    coin_modules::runtime_setup();
    match Cli::parse().command {
        Command::Env(a) => env::run(a),
        Command::Train(a) => train::run(a),
        Command::Graph(a) => graph::run(a),
        Command::Hotplug(a) => hotplug::run(a),
        Command::Soak(a) => soak::run(a),
        Command::Python(a) => python::run(a),
        Command::Learn(a) => learn::run(a),
        Command::LearnTable(a) => learn::table(a),
        Command::Tables(a) => tables::run(a),
        Command::Watch(a) => watch::run(a),
        Command::GraphEcho(a) => graph::echo(a),
        Command::Scaleout(a) => scaleout::run(a),
        Command::ScaleoutHop(a) => scaleout::hop(a),
    }
}
