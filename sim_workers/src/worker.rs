//! The simulator worker process (`qphil-sim-worker`, also `qphil sim-worker`): owns M envs of
//! one env id and serves the runtime's action messages, stepping the envs straight into the
//! loaned shared-memory observation sample.
//!
//! Command line: `--env ENV [--maze-file PATH] [--physics d4rl|gymnasium]`, then the runtime's
//! own arguments (see [`runtime::WorkerArgs`]).

use std::path::PathBuf;
use std::sync::Arc;

use ipc_schemas::{command, Actions, EnvCommand, EnvStatus, ObservationsMut, TaskSpec};
use runtime::{serve, ServeEnd, Shape, WorkerArgs};

use crate::ant::Physics;
use crate::env::{Env, EnvSpec};
use crate::task::Task;

impl From<Task> for TaskSpec {
    fn from(t: Task) -> TaskSpec {
        TaskSpec { task_id: t.id, seed: t.seed, start: t.start, goal: t.goal, group: t.group, _pad: 0 }
    }
}

impl From<TaskSpec> for Task {
    fn from(t: TaskSpec) -> Task {
        Task { id: t.task_id, seed: t.seed, start: t.start, goal: t.goal, group: t.group }
    }
}

/// The env flags the worker passes on, as given to the learner (`--env`, `--maze-file`,
/// `--physics`), so both build the same [`EnvSpec`].
pub fn env_args(env: &str, maze_file: Option<&std::path::Path>, physics: Option<Physics>) -> Vec<String> {
    let mut a = vec!["--env".to_string(), env.to_string()];
    if let Some(m) = maze_file {
        a.extend(["--maze-file".to_string(), m.display().to_string()]);
    }
    if let Some(p) = physics {
        a.extend(["--physics".to_string(), p.name().to_string()]);
    }
    a
}

fn parse_env(rest: &[String]) -> Result<EnvSpec, String> {
    let (mut env, mut maze, mut physics) = (None, None, None);
    let mut it = rest.iter();
    while let Some(a) = it.next() {
        let mut value = || it.next().cloned().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--env" => env = Some(value()?),
            "--maze-file" => maze = Some(PathBuf::from(value()?)),
            "--physics" => {
                let v = value()?;
                physics = Some(Physics::parse(&v).ok_or_else(|| format!("unknown physics `{v}`"))?);
            }
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    EnvSpec::parse(&env.ok_or("missing --env ENV")?, maze.as_deref(), physics)
}

/// Applies one action message to the envs: start, step or idle each, writing its status and
/// observation row.
fn apply(envs: &mut [Env], msg: Option<&Actions>, out: &mut ObservationsMut, obs_dim: usize, act_dim: usize) {
    for (i, env) in envs.iter_mut().enumerate() {
        let obs = &mut out.obs[i * obs_dim..(i + 1) * obs_dim];
        // The hello (no message) leaves every env idle.
        let cmd = msg.map(|m| m.commands[i]).unwrap_or(EnvCommand { kind: command::IDLE, ..Default::default() });
        out.statuses[i] = match cmd.kind {
            command::START => {
                env.reset(Task::from(cmd.task), obs);
                env.status()
            }
            command::STEP => env.step(&msg.unwrap().actions[i * act_dim..(i + 1) * act_dim], obs),
            _ => {
                env.observe(obs);
                EnvStatus { flags: 0, ..env.status() }
            }
        };
    }
}

/// The worker's main: parses `args` (without the program name), serves until terminated.
/// Returns the process exit code; errors go to stderr.
pub fn main_with_args(args: &[String]) -> i32 {
    let run = || -> Result<ServeEnd, String> {
        let (wargs, rest) = WorkerArgs::take(args).map_err(|e| e.to_string())?;
        let spec = Arc::new(parse_env(&rest)?);
        let shape = Shape { envs: wargs.envs, obs_dim: spec.obs_dim(), act_dim: spec.act_dim() };
        let mut envs: Vec<Env> = (0..wargs.envs).map(|_| Env::new(spec.clone())).collect();
        serve(&wargs, shape, |msg, out| apply(&mut envs, msg, out, shape.obs_dim, shape.act_dim))
            .map_err(|e| e.to_string())
    };
    match run() {
        Ok(_) => 0,
        Err(e) => {
            eprintln!("qphil-sim-worker: error: {e}");
            2
        }
    }
}
