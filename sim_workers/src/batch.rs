//! A batch of N envs of one spec stepped from one action buffer `[N x act_dim]`, writing
//! observations `[N x obs_dim]` and statuses `[N]` into buffers the caller owns (EnvPool's
//! layout), so the runtime can point them at shared memory.
//!
//! [`EnvBatch::apply`] is the one stepping path of evaluation: the runtime's commands (start
//! a task, step, or stay idle, one per env) applied in place, by a worker process on its
//! shared-memory sample and by the in-process path on its own buffers alike.

use std::sync::Arc;

use ipc_schemas::{command, EnvCommand, EnvStatus};

use crate::env::{Env, EnvSpec};
use crate::task::TaskSpec;

/// A buffer of the wrong size for this batch.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{buffer} buffer has {got} values, expected {expected} ({envs} envs x {per_env})")]
pub struct BufferSizeError {
    pub buffer: &'static str,
    pub got: usize,
    pub expected: usize,
    pub envs: usize,
    pub per_env: usize,
}

pub struct EnvBatch {
    spec: Arc<EnvSpec>,
    envs: Vec<Env>,
}

impl EnvBatch {
    /// `n` idle envs.
    pub fn new(spec: Arc<EnvSpec>, n: usize) -> EnvBatch {
        let envs = (0..n).map(|_| Env::new(spec.clone())).collect();
        EnvBatch { spec, envs }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    pub fn env(&self, i: usize) -> &Env {
        &self.envs[i]
    }

    fn check(&self, buffer: &'static str, got: usize, per_env: usize) -> Result<(), BufferSizeError> {
        let expected = self.envs.len() * per_env;
        if got != expected {
            return Err(BufferSizeError { buffer, got, expected, envs: self.envs.len(), per_env });
        }
        Ok(())
    }

    /// Starts `task` in env `i`, writing its first observation into row `i` of `obs`.
    pub fn reset(&mut self, i: usize, task: TaskSpec, obs: &mut [f32]) -> Result<(), BufferSizeError> {
        let d = self.spec.obs_dim();
        self.check("observation", obs.len(), d)?;
        self.envs[i].reset(task, &mut obs[i * d..(i + 1) * d]);
        Ok(())
    }

    /// Steps every env with its row of `actions`; idle envs do not move.
    pub fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        statuses: &mut [EnvStatus],
    ) -> Result<(), BufferSizeError> {
        let (a, d) = (self.spec.act_dim(), self.spec.obs_dim());
        self.check("action", actions.len(), a)?;
        self.check("observation", obs.len(), d)?;
        self.check("status", statuses.len(), 1)?;
        for (((env, act), o), s) in
            self.envs.iter_mut().zip(actions.chunks_exact(a)).zip(obs.chunks_exact_mut(d)).zip(statuses.iter_mut())
        {
            *s = env.step(act, o);
        }
        Ok(())
    }

    /// Applies one command per env: `START` resets the env to its task (first observation,
    /// 0 steps), `STEP` steps it with its row of `actions`, `IDLE` leaves it as it is (its
    /// observation and status written again, with no flags). Every env writes its status
    /// and its observation row.
    pub fn apply(
        &mut self,
        commands: &[EnvCommand],
        actions: &[f32],
        obs: &mut [f32],
        statuses: &mut [EnvStatus],
    ) -> Result<(), BufferSizeError> {
        let (a, d) = (self.spec.act_dim(), self.spec.obs_dim());
        self.check("command", commands.len(), 1)?;
        self.check("action", actions.len(), a)?;
        self.check("observation", obs.len(), d)?;
        self.check("status", statuses.len(), 1)?;
        for (i, (env, cmd)) in self.envs.iter_mut().zip(commands).enumerate() {
            let o = &mut obs[i * d..(i + 1) * d];
            statuses[i] = match cmd.kind {
                command::START => {
                    env.reset(cmd.task, o);
                    env.status()
                }
                command::STEP => env.step(&actions[i * a..(i + 1) * a], o),
                _ => {
                    env.observe(o);
                    EnvStatus { flags: 0, ..env.status() }
                }
            };
        }
        Ok(())
    }
}
