//! `qphil train KIND`: an agent kind's training stages on a dataset into a run folder
//! (checkpoints, `agent.json`, `config.toml`, `metrics.csv`); the kinds are
//! `learner::agents::KINDS`.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use learner::run_dir::{TrainObserver, TrainOptions};
use qphil::progress::ProgressLine;
use qphil_data::dataset::Dataset;

#[derive(Args)]
pub struct TrainArgs {
    /// The agent kind: qphil (tokenizer, planner, landmark policy, goal policy, in order),
    /// hiql (hierarchical IQL; `use_rep = false` in --config: HIQL w/o repr), gcbc
    /// (goal-conditioned behaviour cloning), gcivl (implicit V-learning, AWR actor) or gciql
    /// (implicit Q-learning, DDPG+BC actor).
    kind: String,
    /// The offline dataset (.npz, OGBench's keys; `qphil collect` writes one).
    #[arg(long, required_unless_present = "print_config")]
    dataset: Option<PathBuf>,
    /// Output folder for checkpoints, agent.json, config.toml and metrics.csv.
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Settings (TOML; missing keys keep their defaults: `qphil train KIND --print-config`).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Keep the stages already trained in --out with the same settings; train the rest.
    #[arg(long)]
    resume: bool,
    /// Rerun one stage alone (QPHIL: tokenizer, planner, landmark_policy, goal_policy); the
    /// stages before it must be in --out.
    #[arg(long)]
    stage: Option<String>,
    /// Also save the checkpoints every N steps of each stage as run folders DIR/steps-N/
    /// (`qphil eval --checkpoint DIR/steps-N`): learning curves from one run.
    #[arg(long)]
    save_every: Option<usize>,
    /// Print the settings in use (defaults merged with --config) and exit.
    #[arg(long)]
    print_config: bool,
}

/// Progress bars per stage on stderr, notes on stdout.
#[derive(Default)]
pub struct Console {
    lines: HashMap<String, ProgressLine>,
}

impl TrainObserver for Console {
    fn progress(&mut self, stage: &str, step: usize, total: usize, status: &str) {
        self.lines.entry(stage.to_string()).or_default().update(stage, step, total, status);
    }
    fn note(&mut self, stage: &str, line: &str) {
        println!("{stage}: {line}");
    }
}

pub fn run(a: TrainArgs) -> Result<()> {
    let kind = learner::agents::kind(&a.kind).map_err(anyhow::Error::msg)?;
    let text = match &a.config {
        Some(p) => Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?),
        None => None,
    };
    let at = |e: String| match &a.config {
        Some(p) => anyhow::anyhow!("{}: {e}", p.display()),
        None => anyhow::anyhow!(e),
    };
    // The settings and the stage name are checked before the dataset is read.
    let settings = (kind.print_config)(text.as_deref()).map_err(at)?;
    if a.print_config {
        print!("{settings}");
        return Ok(());
    }
    if let Some(stage) = a.stage.as_deref().filter(|s| !kind.stages.contains(s)) {
        anyhow::bail!("stage `{stage}`: expected {}", kind.stages.join(", "));
    }
    let (path, out) = (a.dataset.clone().expect("clap requires it"), a.out.clone().expect("clap requires it"));
    let dataset = Dataset::read(&path)?;
    println!(
        "{}: {} transitions, {} episodes, {}-d states, {}-d actions",
        path.display(),
        dataset.len(),
        dataset.episodes().len(),
        dataset.obs_dim,
        dataset.act_dim
    );
    let t0 = std::time::Instant::now();
    let opts = TrainOptions {
        out: out.clone(),
        seed: a.seed,
        resume: a.resume,
        only: a.stage.clone(),
        save_every: a.save_every,
    };
    (kind.train)(&dataset, text.as_deref(), &opts, &mut Console::default()).map_err(anyhow::Error::msg)?;
    println!(
        "trained {} in {:.0} s; checkpoints, config.toml and metrics.csv in {}",
        kind.name,
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
