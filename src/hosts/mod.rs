//! Evaluation across hosts on zenoh: `qphil host` serves chunks of tasks with the local
//! runtime, `qphil eval --hosts` hands them out and writes one `results.json`.
//!
//! The protocol, all request/reply on zenoh queryables under the host's own key (its zenoh
//! id), every message JSON but the checkpoint:
//! - `qphil/host/<zid>` is the host's liveliness token: its loss (the process died, the
//!   link broke, or the host stopped answering zenoh's keep-alives) tells the coordinator
//!   to hand the host's unfinished chunks to the others.
//! - `qphil/host/<zid>/job` takes a [`Job`] (the env, the policy, the seed, the run's id)
//!   and answers [`Ready`] or an error that names the difference (another qphil version,
//!   another env, a host pinned to another checkpoint, a host busy with another run).
//! - `qphil/host/<zid>/checkpoint` takes the run's [`bundle::Bundle`] when the host does
//!   not hold it yet: each host receives a checkpoint once, and keeps it under its content
//!   hash (SHA3-256), which it checks on arrival.
//! - `qphil/host/<zid>/chunk` takes a [`Chunk`] of tasks and answers [`ChunkDone`], one
//!   result per task, when all of them have finished. A host runs one rollout per run and
//!   feeds it every chunk as it arrives ([`stream`]).
//! - `qphil/run/<run>` is the coordinator's token: a host ends the run of a coordinator that
//!   is gone (it takes no more of its chunks and stops its workers once the tasks it has
//!   finish).
//!
//! An episode depends only on its task and the policy, so the results do not depend on the
//! hosts, the chunking or a host lost on the way ([`coordinator`]).

pub mod bundle;
pub mod coordinator;
pub mod host;
pub mod stream;

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{anyhow, Context, Result};
use ipc_schemas::TaskSpec;
use serde::{Deserialize, Serialize};
use sha3::{Digest, Sha3_256};
use sim_workers::ant::Physics;
use sim_workers::EnvSpec;

use crate::eval::EpisodeResult;

/// Bumped whenever a message changes shape (2: the agent's `step_back` in a job's policy, so
/// a host that would ignore it refuses the job; 3: its `approach_step`).
pub const PROTOCOL: u32 = 3;

/// The qphil version a host and a coordinator must share (the physics and the networks are
/// this version's).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The liveliness key of every host.
pub const ANY_HOST: &str = "qphil/host/*";

/// The liveliness key of the host whose zenoh id is `zid`; its queryables live under it.
pub fn host_key(zid: &str) -> String {
    format!("qphil/host/{zid}")
}

/// The liveliness key of a run's coordinator.
pub fn run_key(run: &str) -> String {
    format!("qphil/run/{run}")
}

/// zenoh's lease: a host that has not been heard from for this long is lost. Keep-alives go
/// every quarter of it.
pub const LEASE: Duration = Duration::from_secs(5);

/// The zenoh settings of both sides: the file's (a zenoh JSON5 config), or none; then the
/// mode, the endpoints given on the command line, and, without a file, multicast scouting
/// and gossip off (only the endpoints named are used) and the [`LEASE`].
pub fn zenoh_config(file: Option<&Path>, mode: &str, listen: &[String], connect: &[String]) -> Result<zenoh::Config> {
    let mut c = match file {
        Some(f) => zenoh::Config::from_file(f).map_err(|e| anyhow!("zenoh config {}: {e}", f.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value).map_err(|e| anyhow!("zenoh setting {key} = {value}: {e}"))
    };
    set(&mut c, "mode", format!("\"{mode}\""))?;
    if file.is_none() {
        set(&mut c, "scouting/multicast/enabled", "false".into())?;
        set(&mut c, "scouting/gossip/enabled", "false".into())?;
        set(&mut c, "transport/link/tx/lease", LEASE.as_millis().to_string())?;
    }
    if !listen.is_empty() {
        set(&mut c, "listen/endpoints", serde_json::to_string(listen)?)?;
    }
    if !connect.is_empty() {
        set(&mut c, "connect/endpoints", serde_json::to_string(connect)?)?;
    }
    Ok(c)
}

/// An env as it travels: its id, its maze's text for `*-custom`, its physics.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EnvWire {
    pub env: String,
    #[serde(default)]
    pub maze: Option<String>,
    #[serde(default)]
    pub physics: Option<String>,
}

impl EnvWire {
    /// The env of `qphil eval`'s flags.
    pub fn new(env: &str, maze_file: Option<&Path>, physics: Option<Physics>) -> Result<EnvWire> {
        let maze = match maze_file {
            Some(f) => Some(std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?),
            None => None,
        };
        Ok(EnvWire { env: env.into(), maze, physics: physics.map(|p| p.name().to_string()) })
    }

    /// Builds the env on this host (a custom maze is written under `cache` first) and the
    /// worker arguments that build it again.
    pub fn build(&self, cache: &Path) -> Result<(EnvSpec, Vec<String>)> {
        let physics = match &self.physics {
            Some(p) => Some(Physics::parse(p).ok_or_else(|| anyhow!("unknown physics `{p}`"))?),
            None => None,
        };
        let maze_file: Option<PathBuf> = match &self.maze {
            Some(text) => {
                let path = cache.join("mazes").join(format!("{}.txt", &hex_sha3(text.as_bytes())[..16]));
                if !path.exists() {
                    crate::write_atomically(&path, |w| Ok(std::io::Write::write_all(w, text.as_bytes())?))?;
                }
                Some(path)
            }
            None => None,
        };
        let spec = EnvSpec::parse(&self.env, maze_file.as_deref(), physics).map_err(anyhow::Error::msg)?;
        Ok((spec, crate::sim_worker::env_args(&self.env, maze_file.as_deref(), physics)))
    }
}

/// What makes two builds of an env the same env: its id, embodiment, maze cells, physics
/// settings and episode rules (not the maze file's name), as a SHA3-256 hex string.
pub fn env_fingerprint(spec: &EnvSpec) -> String {
    let text = format!(
        "{}|{:?}|{}|{:?}|{}|{}|{}",
        spec.name,
        spec.embodiment,
        spec.maze.to_text(),
        spec.ant,
        spec.episode_limit,
        spec.success_radius,
        spec.end_on_success
    );
    hex_sha3(text.as_bytes())
}

/// SHA3-256 of `bytes`, lowercase hex.
pub fn hex_sha3(bytes: &[u8]) -> String {
    Sha3_256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// The policy of a run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub enum PolicyWire {
    /// The scripted expert.
    Expert,
    /// A trained agent: its checkpoint bundle's hash and the evaluation's overrides (their
    /// fields inline, as before; an override absent from a job is the folder's setting).
    Checkpoint {
        hash: String,
        #[serde(flatten)]
        overrides: learner::agents::AgentOverrides,
    },
}

/// The first message of a run to each host.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Job {
    pub protocol: u32,
    pub version: String,
    /// The run's id (unique per coordinator run).
    pub run: String,
    pub env: EnvWire,
    /// The coordinator's [`env_fingerprint`] of the env.
    pub env_fingerprint: String,
    pub policy: PolicyWire,
    /// The evaluation's seed (an agent's sampled plans).
    pub seed: u64,
}

/// A host's answer to a [`Job`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Ready {
    /// The host's name and where it runs episodes, for the coordinator's messages.
    pub host: String,
    /// The host does not hold the run's checkpoint: send it.
    pub needs_checkpoint: bool,
    /// The env slots the host steps at once (workers x envs, or threads x envs): the
    /// coordinator keeps at least twice as many tasks in flight there.
    #[serde(default)]
    pub slots: usize,
}

/// One task as it travels.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct TaskWire {
    pub task_id: u64,
    pub seed: u64,
    pub start: [f64; 2],
    pub goal: [f64; 2],
    pub group: u32,
}

impl From<&TaskSpec> for TaskWire {
    fn from(t: &TaskSpec) -> TaskWire {
        TaskWire { task_id: t.task_id, seed: t.seed, start: t.start, goal: t.goal, group: t.group }
    }
}

impl From<&TaskWire> for TaskSpec {
    fn from(t: &TaskWire) -> TaskSpec {
        TaskSpec { task_id: t.task_id, seed: t.seed, start: t.start, goal: t.goal, group: t.group, _pad: 0 }
    }
}

/// Tasks for a host to run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Chunk {
    pub run: String,
    pub tasks: Vec<TaskWire>,
}

/// A chunk's results, one per task.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ChunkDone {
    pub episodes: Vec<EpisodeResult>,
    /// The host's worker processes replaced while it ran the chunk.
    pub worker_restarts: usize,
    /// The chunk's time at the host, from its arrival to its last episode's end.
    pub seconds: f64,
}

/// Parses a message, naming it in the error.
pub fn parse<T: serde::de::DeserializeOwned>(what: &str, bytes: &[u8]) -> Result<T> {
    serde_json::from_slice(bytes).map_err(|e| anyhow!("a malformed {what} message: {e}"))
}

/// The default folder where a host keeps checkpoints and mazes:
/// `$XDG_CACHE_HOME/qphil/host`, else `~/.cache/qphil/host`.
pub fn default_cache() -> PathBuf {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("qphil").join("host")
}

#[cfg(test)]
mod tests {
    use super::PolicyWire;
    use learner::agents::AgentOverrides;

    #[test]
    fn a_jobs_overrides_sit_inline_and_absent_ones_are_the_folders() {
        let overrides = AgentOverrides { constrain_plans: true, approach_step: Some(1.5), ..Default::default() };
        let wire = PolicyWire::Checkpoint { hash: "ab".into(), overrides };
        let text = serde_json::to_string(&wire).unwrap();
        assert_eq!(
            text,
            r#"{"Checkpoint":{"hash":"ab","replan":null,"constrain_plans":true,"keep_goal_policy":null,"step_back":null,"approach_step":1.5}}"#
        );
        assert_eq!(serde_json::from_str::<PolicyWire>(&text).unwrap(), wire);
        let old = r#"{"Checkpoint":{"hash":"ab","replan":null,"constrain_plans":false,"keep_goal_policy":true}}"#;
        let PolicyWire::Checkpoint { overrides, .. } = serde_json::from_str(old).unwrap() else {
            panic!("not a checkpoint")
        };
        assert_eq!(overrides, AgentOverrides { keep_goal_policy: Some(true), ..Default::default() });
    }
}
