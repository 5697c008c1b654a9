//! The subcommands of `qphil`, one module each: its clap arguments and its `run`. Shared
//! here: the env flags and the thread default.

pub mod bench;
pub mod collect;
pub mod demo;
pub mod eval;
pub mod finetune;
pub mod host;
pub mod info;
pub mod plot;
pub mod render;
pub mod train;

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::{Args, ValueEnum};
use qphil_data::dataset::Dataset;
use sim_workers::ant::Physics;
use sim_workers::EnvSpec;

#[derive(Clone, Copy, ValueEnum)]
pub enum PhysicsArg {
    /// D4RL / OGBench: timestep 0.02 s, frame_skip 5, 30 N m.
    D4rl,
    /// Gymnasium-Robotics: timestep 0.01 s, frame_skip 5, 150 N m.
    Gymnasium,
}

#[derive(Args)]
pub struct EnvArgs {
    /// antmaze-MAZE or pointmaze-MAZE; MAZE is a built-in (`qphil mazes`) or `custom`.
    pub env: String,
    /// A maze text file, for antmaze-custom / pointmaze-custom.
    #[arg(long)]
    pub maze_file: Option<PathBuf>,
    /// Ant physics variant (default d4rl).
    #[arg(long, value_enum)]
    pub physics: Option<PhysicsArg>,
}

impl EnvArgs {
    pub fn spec(&self) -> Result<EnvSpec> {
        env_spec(&self.env, self.maze_file.as_deref(), self.physics)
    }
}

pub fn physics_of(p: PhysicsArg) -> Physics {
    match p {
        PhysicsArg::D4rl => Physics::D4rl,
        PhysicsArg::Gymnasium => Physics::Gymnasium,
    }
}

pub fn env_spec(env: &str, maze_file: Option<&Path>, physics: Option<PhysicsArg>) -> Result<EnvSpec> {
    EnvSpec::parse(env, maze_file, physics.map(physics_of)).map_err(anyhow::Error::msg)
}

/// Writes a dataset as `.npz` through a temporary file; returns its size in bytes.
pub fn save_dataset(data: &Dataset, path: &Path) -> Result<usize> {
    let bytes = data.to_npz_bytes();
    qphil::write_atomically(path, |w| Ok(std::io::Write::write_all(w, &bytes)?))?;
    Ok(bytes.len())
}

/// Where episodes run on this machine: the flags `qphil eval` and `qphil host` share.
/// How a trained QPHIL agent acts, over its folder's `config.toml` (`[agent]`): the run-time
/// settings `qphil eval --checkpoint` and `qphil finetune` share.
#[derive(Args)]
pub struct AgentArgs {
    /// With --checkpoint: replanning off the plan: off, 1 (greedy) or 10 (shortest of 10
    /// samples). Default: the folder's config.toml.
    #[arg(long, requires = "checkpoint")]
    replan: Option<learner::navigation::Replan>,
    /// With --checkpoint: plan only along landmark pairs the dataset steps between.
    #[arg(long, requires = "checkpoint")]
    constrain_plans: bool,
    /// With --checkpoint: once inside the goal's landmark, keep the goal policy (true) or
    /// let the landmark policy take over when the agent drifts out of it (false). Default:
    /// the folder's config.toml (false unless set).
    #[arg(long, requires = "checkpoint")]
    keep_goal_policy: Option<bool>,
    /// With --checkpoint: back in an earlier landmark of its plan, the agent targets the
    /// landmark after that one (true) or keeps the one after the furthest it reached
    /// (false). Default: the folder's config.toml (false unless set).
    #[arg(long, requires = "checkpoint")]
    step_back: Option<bool>,
    /// With --checkpoint: the goal policy's reach in metres; farther from the goal, it aims
    /// this far along the straight line to it (0: at the goal). Default: the folder's
    /// config.toml (0 unless set).
    #[arg(long, requires = "checkpoint")]
    approach_step: Option<f64>,
}

impl AgentArgs {
    pub fn overrides(&self) -> learner::agents::AgentOverrides {
        learner::agents::AgentOverrides {
            replan: self.replan,
            constrain_plans: self.constrain_plans,
            keep_goal_policy: self.keep_goal_policy,
            step_back: self.step_back,
            approach_step: self.approach_step,
        }
    }
}

#[derive(Args)]
pub struct LocalRunArgs {
    /// Threads of the in-process path (`--workers 0`; default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Simulator worker processes (the iceoryx2 runtime); 0 runs in this process.
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
    /// Envs per worker process (or per thread in process).
    #[arg(long, alias = "envs-per-job", default_value_t = 16)]
    pub envs_per_worker: usize,
    /// Seconds a worker may stay silent before it is treated as dead and replaced.
    #[arg(long, default_value_t = 30.0)]
    pub worker_timeout: f64,
    /// Microseconds the learner and the workers poll shared memory for an answer before
    /// blocking on an event (0: block at once). Default: 50 when the learner and the
    /// workers have a core each, else 0 (polling processes would take turns on a core).
    #[arg(long)]
    pub spin_us: Option<u64>,
}

impl LocalRunArgs {
    /// Refuses flags that do not make a run.
    pub fn check(&self) -> Result<()> {
        if self.envs_per_worker == 0 {
            anyhow::bail!("--envs-per-worker must be at least 1");
        }
        if !(self.worker_timeout > 0.0 && self.worker_timeout.is_finite()) {
            anyhow::bail!("--worker-timeout must be a positive number of seconds");
        }
        if self.workers > 0 && self.jobs.is_some() {
            anyhow::bail!("--jobs is the thread count of the in-process path (--workers 0); with --workers the worker count sets the parallelism");
        }
        Ok(())
    }

    /// The run these flags describe (defaults filled in); call [`LocalRunArgs::check`] first.
    pub fn local(&self) -> qphil::eval::LocalRun {
        qphil::eval::LocalRun {
            workers: self.workers,
            jobs: self.jobs.unwrap_or_else(default_jobs),
            envs: self.envs_per_worker,
            worker_timeout: std::time::Duration::from_secs_f64(self.worker_timeout),
            spin: self
                .spin_us
                .map(std::time::Duration::from_micros)
                .unwrap_or_else(|| runtime::rollout::default_spin(self.workers)),
        }
    }
}

pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
