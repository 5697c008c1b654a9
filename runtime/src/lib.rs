//! The rollout runtime: simulator worker processes step batches of envs and write observations
//! straight into iceoryx2 shared memory; the learner process reads them in place and writes
//! its actions back the same way.
//!
//! - [`transport`]: the run's iceoryx2 services and the two ends of one worker's channel.
//! - [`process`]: spawning, watching (pidfd) and stopping worker processes; signals.
//! - [`serve`]: the worker's serve loop.
//! - [`schedule`]: the task queue and the exactly-once record of results.
//! - [`rollout`]: the learner's loop over W workers.
//! - [`local`]: the same over T threads in this process (no workers, no shared memory).
//! - [`lockstep`]: W workers stepped as one batch by a caller that owns the episodes (the
//!   Python package's vector env).
//! - `slots`: one batch's env slots, shared by both paths: record what ended, write the
//!   next commands.
//!
//! The runtime knows tasks and batches only as `ipc_schemas` types; it never depends on the
//! simulator or on the learner's networks.

pub mod local;
pub mod lockstep;
pub mod process;
pub mod rollout;
pub mod schedule;
pub mod serve;
mod slots;
pub mod transport;

pub use local::{run_in_process, run_in_process_feed, LocalConfig};
pub use lockstep::{Lockstep, LockstepConfig};
pub use process::WorkerCommand;
pub use rollout::{
    run_episodes, run_feed, Controller, FixedTasks, Outcome, RolloutConfig, RunProgress, RunSummary, TaskFeed,
};
pub use serve::{serve, ServeEnd, WorkerArgs, MAX_WORKER_ENVS};
pub use transport::{RunId, Shape};

/// What can go wrong in the runtime; each message names the worker or field at fault.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error("iceoryx2: {0}")]
    Transport(String),
    #[error("worker: {0}")]
    Worker(String),
    #[error("protocol: {0}")]
    Protocol(String),
    #[error("arguments: {0}")]
    Arguments(String),
}

impl From<ipc_schemas::SchemaError> for RuntimeError {
    fn from(e: ipc_schemas::SchemaError) -> Self {
        RuntimeError::Protocol(e.to_string())
    }
}

impl RuntimeError {
    fn transport(what: &str, e: impl std::fmt::Debug) -> RuntimeError {
        RuntimeError::Transport(format!("{what}: {e:?}"))
    }
}
