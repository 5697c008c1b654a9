//! `qphil`: the command-line program. One subcommand per job, each in its own module under
//! `src/commands/`; see `qphil --help`.

mod commands;

use anyhow::Result;
use clap::{Parser, Subcommand};

use commands::{bench, collect, demo, eval, finetune, host, info, plot, render, train};

#[derive(Parser)]
#[command(
    name = "qphil",
    version,
    about = "Offline goal-conditioned RL for long-range navigation (QPHIL) on a rapier AntMaze"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The small built-in default job on the medium maze: a point-mass dataset from the noisy
    /// expert, QPHIL trained on it, the agent and the expert evaluated over 1,000 random
    /// pairs through two simulator worker processes, token and results maps; the ant expert
    /// on OGBench's tasks.
    Demo(demo::DemoArgs),
    /// List the built-in mazes.
    Mazes(info::MazesArgs),
    /// Facts about an env.
    Env {
        #[command(subcommand)]
        command: info::EnvCommand,
    },
    /// Draw a maze top-down as PNG, optionally with trajectories over it.
    Render(render::RenderArgs),
    /// Collect an offline dataset with the noisy scripted expert (.npz, OGBench's keys).
    Collect(collect::CollectArgs),
    /// Facts about a dataset file.
    Dataset {
        #[command(subcommand)]
        command: info::DatasetCommand,
    },
    /// Train an agent on an offline dataset.
    Train(train::TrainArgs),
    /// Evaluate a policy over tasks and write results.json (success rate with a 95% interval,
    /// one entry per episode).
    Eval(eval::EvalArgs),
    /// Serve chunks of evaluation tasks to `qphil eval --hosts` over zenoh, running them with
    /// the local runtime.
    Host(host::HostArgs),
    /// Fine-tune a trained QPHIL agent online through the simulator workers (replay of
    /// online episodes, mixed offline/online batches, periodic evaluation, checkpoints).
    Finetune(finetune::FinetuneArgs),
    /// The trivial worker of `qphil bench ipc` (started by the bench, not by hand).
    #[command(hide = true)]
    IpcEchoWorker {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// A simulator worker process (started by the runtime, not by hand).
    #[command(hide = true)]
    SimWorker {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Figures as PNG: training curves (metrics.csv) and success rates (results.json).
    Plot {
        #[command(subcommand)]
        command: plot::PlotCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Mazes(a) => info::mazes_command(a),
        Command::Env { command } => info::env_command(command),
        Command::Render(a) => render::run(a),
        Command::Collect(a) => collect::run(a),
        Command::Dataset { command } => info::dataset_command(command),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Host(a) => host::run(a),
        Command::Finetune(a) => finetune::run(a),
        Command::Plot { command } => plot::run(command),
        Command::Bench { command } => bench::run(command),
        Command::IpcEchoWorker { args } => std::process::exit(qphil::bench::ipc::echo_worker(&args)),
        Command::SimWorker { args } => std::process::exit(qphil::sim_worker::main_with_args(&args)),
    }
}
