//! `qphil train qphil`: QPHIL's four stages on a dataset into a checkpoint folder.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use learner::qphil::{QphilConfig, Stage, TrainObserver, TrainOptions};
use qphil::progress::ProgressLine;
use qphil_data::dataset::Dataset;

#[derive(Subcommand)]
pub enum TrainCommand {
    /// QPHIL: tokenizer, planner, landmark policy, goal policy, in order; checkpoints
    /// (safetensors) and metrics.csv in --out.
    Qphil(QphilArgs),
}

#[derive(Args)]
pub struct QphilArgs {
    /// The offline dataset (.npz, OGBench's keys; `qphil collect` writes one).
    #[arg(long)]
    dataset: PathBuf,
    /// Output folder for checkpoints, config.toml and metrics.csv.
    #[arg(long)]
    out: PathBuf,
    /// Settings (TOML; missing keys keep their defaults: `qphil train qphil --print-config`).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Keep the stages already trained in --out with the same settings; train the rest.
    #[arg(long)]
    resume: bool,
    /// Rerun one stage alone (tokenizer, planner, landmark_policy, goal_policy); the
    /// stages before it must be in --out.
    #[arg(long)]
    stage: Option<String>,
    /// Print the settings in use (defaults merged with --config) and exit.
    #[arg(long)]
    print_config: bool,
}

pub fn run(c: TrainCommand) -> Result<()> {
    match c {
        TrainCommand::Qphil(a) => train_qphil(a),
    }
}

/// Progress bars per stage on stderr, notes on stdout.
#[derive(Default)]
pub struct Console {
    lines: HashMap<Stage, ProgressLine>,
}

impl TrainObserver for Console {
    fn progress(&mut self, stage: Stage, step: usize, total: usize, status: &str) {
        self.lines.entry(stage).or_default().update(stage.name(), step, total, status);
    }
    fn note(&mut self, stage: Stage, line: &str) {
        println!("{}: {line}", stage.name());
    }
}

pub fn load_config(path: Option<&Path>) -> Result<QphilConfig> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            QphilConfig::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
        }
        None => Ok(QphilConfig::default()),
    }
}

fn train_qphil(a: QphilArgs) -> Result<()> {
    let config = load_config(a.config.as_deref())?;
    if a.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let only = a.stage.as_deref().map(Stage::parse).transpose().map_err(anyhow::Error::msg)?;
    let dataset = Dataset::read(&a.dataset)?;
    println!(
        "{}: {} transitions, {} episodes, {}-d states, {}-d actions",
        a.dataset.display(),
        dataset.len(),
        dataset.episodes().len(),
        dataset.obs_dim,
        dataset.act_dim
    );
    let t0 = std::time::Instant::now();
    let opts = TrainOptions { out: a.out.clone(), seed: a.seed, resume: a.resume, only };
    learner::qphil::train(&dataset, &config, &opts, &mut Console::default()).map_err(anyhow::Error::msg)?;
    println!(
        "trained in {:.0} s; checkpoints, config.toml and metrics.csv in {}",
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
