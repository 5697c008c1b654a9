//! `qphil finetune`: a trained QPHIL agent fine-tuned online through the runtime's simulator
//! workers (`qphil::finetune`), into a run folder that `qphil eval --checkpoint` reads.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use learner::finetune::FinetuneConfig;
use qphil::eval::Execution;
use qphil::finetune::{finetune, FinetuneRun};
use qphil_data::dataset::Dataset;

use super::{default_jobs, env_spec, physics_of, AgentArgs, PhysicsArg};

#[derive(Args)]
pub struct FinetuneArgs {
    /// The `qphil train qphil` folder to start from.
    #[arg(long, required_unless_present = "print_config")]
    checkpoint: Option<PathBuf>,
    /// The offline dataset the agent was trained on: the offline share of every batch.
    #[arg(long, required_unless_present = "print_config")]
    dataset: Option<PathBuf>,
    /// antmaze-MAZE or pointmaze-MAZE.
    #[arg(long, required_unless_present = "print_config")]
    env: Option<String>,
    /// A maze text file, for antmaze-custom / pointmaze-custom.
    #[arg(long)]
    maze_file: Option<PathBuf>,
    /// Ant physics variant (default d4rl).
    #[arg(long, value_enum)]
    physics: Option<PhysicsArg>,
    #[command(flatten)]
    agent: AgentArgs,
    /// Output folder: the fine-tuned agent (a QPHIL run folder), metrics.csv, curve.png,
    /// replay.npz and the training state.
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Settings (TOML over the defaults: `qphil finetune --print-config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Simulator worker processes (the iceoryx2 runtime); 0 runs the envs in this process.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Envs per worker process (or per thread in process).
    #[arg(long, default_value_t = 16)]
    envs_per_worker: usize,
    /// Threads of the in-process path (`--workers 0`; default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Online env steps (overrides the settings' online_steps).
    #[arg(long)]
    online_steps: Option<u64>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// A fixed schedule (a round of episodes, then its updates): the same seed, W and M give
    /// identical bytes.
    #[arg(long)]
    sync: bool,
    /// Seconds a worker may stay silent before it is treated as dead and replaced.
    #[arg(long, default_value_t = 30.0)]
    worker_timeout: f64,
    /// Microseconds to poll shared memory before blocking (default as `qphil eval`).
    #[arg(long)]
    spin_us: Option<u64>,
    /// Print the settings in use (defaults merged with --config) and exit.
    #[arg(long)]
    print_config: bool,
}

pub fn run(a: FinetuneArgs) -> Result<()> {
    let mut config = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            FinetuneConfig::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => FinetuneConfig::default(),
    };
    if let Some(n) = a.online_steps {
        config.online_steps = n;
    }
    if a.print_config {
        print!("{}", config.documented());
        return Ok(());
    }
    if a.envs_per_worker == 0 {
        bail!("--envs-per-worker must be at least 1");
    }
    if a.workers > 0 && a.jobs.is_some() {
        bail!("--jobs is the thread count of the in-process path (--workers 0)");
    }
    let env = a.env.clone().expect("clap requires it");
    let spec = Arc::new(env_spec(&env, a.maze_file.as_deref(), a.physics)?);
    let execution = if a.workers == 0 {
        Execution::InProcess { jobs: a.jobs.unwrap_or_else(default_jobs), envs: a.envs_per_worker }
    } else {
        let env_args = qphil::sim_worker::env_args(&env, a.maze_file.as_deref(), a.physics.map(physics_of));
        Execution::workers(
            a.workers,
            a.envs_per_worker,
            env_args,
            Duration::from_secs_f64(a.worker_timeout),
            a.spin_us.map(Duration::from_micros).unwrap_or_else(|| runtime::rollout::default_spin(a.workers)),
        )?
    };
    let dataset_path = a.dataset.clone().expect("clap requires it");
    let offline = Dataset::read(&dataset_path)?;
    let out = a.out.clone().expect("clap requires it");
    eprintln!(
        "fine-tuning {} on {} ({}), {} online env steps{}",
        a.checkpoint.as_ref().unwrap().display(),
        spec.name,
        execution.describe(),
        config.online_steps,
        if a.sync { ", fixed schedule" } else { "" }
    );
    let summary = finetune(FinetuneRun {
        checkpoint: a.checkpoint.clone().expect("clap requires it"),
        offline,
        out: out.clone(),
        spec,
        config,
        execution,
        seed: a.seed,
        sync: a.sync,
        resume: a.resume,
        show_progress: true,
        overrides: a.agent.overrides(),
    })?;
    let c = &summary.counters;
    let rate = |n: f64, s: f64| if s > 0.0 { n / s } else { 0.0 };
    println!(
        "{} env steps ({:.0}/s in rollouts, {:.0}/s overall), {} updates ({:.1}/s overall, {:.1}/s while updating), {} policy snapshots, {} episodes in the replay ({} dropped on physics errors), {} worker restarts, {:.0}s",
        c.env_steps,
        rate(c.env_steps as f64, c.log.rollout_s),
        rate(c.env_steps as f64, c.log.wall_s),
        summary.updates,
        rate(summary.updates as f64, c.log.wall_s),
        rate(summary.updates as f64, c.log.update_s),
        c.snapshots,
        c.replay_episodes,
        c.dropped,
        c.log.worker_restarts,
        c.log.wall_s
    );
    if let (Some(first), Some(last)) = (c.evals.first(), c.evals.last()) {
        println!(
            "success on the {} evaluation pairs: {:.1}% at {} env steps -> {:.1}% ({:.1}-{:.1}) at {}; wrote {}",
            summary.final_report.as_ref().map_or(0, |r| r.episodes.len()),
            100.0 * first.success,
            first.env_steps,
            100.0 * last.success,
            100.0 * last.ci95[0],
            100.0 * last.ci95[1],
            last.env_steps,
            out.display()
        );
    }
    if let Some(r) = &summary.final_report {
        r.save(&out.join("results.json"))?;
    }
    if !summary.complete {
        eprintln!("interrupted: checkpoint written; `--resume` continues");
        std::process::exit(130);
    }
    Ok(())
}
