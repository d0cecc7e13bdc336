//! `coin`: the command-line tool. Thin by design: every subcommand parses its arguments and
//! calls into the libraries, which do the work and can be tested alone.

use coin_cli as cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "coin", version, about = "COIN: compositional interfaces for compositional generalization")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Expert datasets: generate, export, summarise.
    #[command(subcommand)]
    Data(cli::data::DataCommand),
    /// Look at the world: render an observation, play an episode.
    #[command(subcommand)]
    Env(cli::env::EnvCommand),
    /// Train a COIN agent by behavioural cloning on a dataset.
    Train(cli::train::TrainArgs),
    /// Evaluate a trained agent greedily, or a program asked in context, on evaluation seeds.
    Eval(cli::train::EvalArgs),
    /// Write what an outside model needs: the in-context prompts.
    #[command(subcommand)]
    Export(cli::icl::ExportCommand),
    /// Run one process of a graph (the launcher starts these).
    #[command(subcommand)]
    Serve(cli::serve::ServeCommand),
    /// Start a graph of processes, play its episodes and stop it cleanly.
    Launch(cli::launch::LaunchArgs),
    /// A live web view of a running graph: its processes, served modules, episodes and
    /// training curves, with a JSON API.
    Watch(cli::watch::WatchArgs),
    /// Hot-plug: train a perception module against a running graph, plug it in, remove it.
    #[command(subcommand)]
    Plug(cli::plug::PlugCommand),
    /// The paper's experiments, one command each; they resume where they stopped.
    Experiment(cli::experiment::ExperimentArgs),
    /// The tables and plots of the experiments in a folder, made again from their results.
    Report(cli::experiment::ReportArgs),
    /// The main job: the world, its expert and its datasets, end to end.
    Demo(cli::demo::DemoArgs),
    /// Carry a graph's streams between its hosts over zenoh (one per host; needs the
    /// `scaleout` feature).
    Bridge(cli::bridge::BridgeArgs),
    /// Run this machine's share of a graph that spans hosts (needs the `scaleout` feature).
    Host(cli::host::HostArgs),
}

fn main() -> ExitCode {
    coin_modules::runtime_setup();
    coin_runtime::transport::quiet_iceoryx2();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Data(c) => cli::data::run(c),
        Command::Env(c) => cli::env::run(c),
        Command::Train(a) => cli::train::run_train(a),
        Command::Eval(a) => cli::train::run_eval(a),
        Command::Export(c) => cli::icl::run(c),
        Command::Serve(c) => cli::serve::run(c),
        Command::Launch(a) => cli::launch::run(a),
        Command::Watch(a) => cli::watch::run_watch(a),
        Command::Plug(c) => cli::plug::run(c),
        Command::Experiment(a) => cli::experiment::run(a),
        Command::Report(a) => cli::experiment::run_report(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::Bridge(a) => cli::bridge::run(a),
        Command::Host(a) => cli::host::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => cli::report(&e),
    }
}
