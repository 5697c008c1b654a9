//! The simulator worker process (`qphil sim-worker`, started by the runtime): owns a batch
//! of M envs of one env id and serves the runtime's action messages, applying each env's
//! command straight into the loaned shared-memory observation sample ([`EnvBatch::apply`],
//! the same stepping path as in-process evaluation).
//!
//! Command line: `--env ENV [--maze-file PATH] [--physics d4rl|gymnasium]`, then the runtime's
//! own arguments (see [`runtime::WorkerArgs`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ipc_schemas::{command, EnvCommand};
use runtime::{serve, ServeEnd, Shape, WorkerArgs};
use sim_workers::ant::Physics;
use sim_workers::{EnvBatch, EnvSpec};

/// The env flags the worker passes on, as given to the learner (`--env`, `--maze-file`,
/// `--physics`), so both build the same [`EnvSpec`].
pub fn env_args(env: &str, maze_file: Option<&Path>, physics: Option<Physics>) -> Vec<String> {
    let mut a = vec!["--env".to_string(), env.to_string()];
    if let Some(m) = maze_file {
        a.extend(["--maze-file".to_string(), m.display().to_string()]);
    }
    if let Some(p) = physics {
        a.extend(["--physics".to_string(), p.name().to_string()]);
    }
    a
}

/// Parses the worker's whole command line (without the program name): the runtime's
/// arguments and the env's.
pub fn parse_args(args: &[String]) -> Result<(WorkerArgs, EnvSpec), String> {
    let (wargs, rest) = WorkerArgs::take(args).map_err(|e| e.to_string())?;
    Ok((wargs, parse_env(&rest)?))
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

/// The worker's main: parses `args` (without the program name), serves until terminated.
/// Returns the process exit code; errors go to stderr.
pub fn main_with_args(args: &[String]) -> i32 {
    let run = || -> Result<ServeEnd, String> {
        let (wargs, spec) = parse_args(args)?;
        let spec = Arc::new(spec);
        let shape = Shape { envs: wargs.envs, obs_dim: spec.obs_dim(), act_dim: spec.act_dim() };
        let mut batch = EnvBatch::new(spec, wargs.envs);
        // The hello (no message yet) leaves every env idle.
        let idle = vec![EnvCommand { kind: command::IDLE, ..Default::default() }; shape.envs];
        let no_actions = vec![0.0f32; shape.envs * shape.act_dim];
        serve(&wargs, shape, |msg, out| {
            let (commands, actions) = msg.map_or((&idle[..], &no_actions[..]), |m| (m.commands, m.actions));
            batch.apply(commands, actions, out.obs, out.statuses).expect("the runtime checked the message's shape");
        })
        .map_err(|e| e.to_string())
    };
    match run() {
        Ok(_) => 0,
        Err(e) => {
            eprintln!("qphil sim-worker: error: {e}");
            2
        }
    }
}
