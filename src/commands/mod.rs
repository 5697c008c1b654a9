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

pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
