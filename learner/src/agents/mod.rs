//! The agent kinds qphil trains and evaluates, one file each (OGBench's `agents/*.py`
//! shape: the whole config at the top, a comment per knob, each loss a function returning
//! its metrics), and the registry that names them.
//!
//! Adding a goal-conditioned agent: write `agents/NAME.rs` with its config, its training
//! (stages through [`crate::run_dir::RunDir`], metrics into `metrics.csv`) and a
//! [`TrainedAgent`] loaded from its run folder, export a `pub const KIND: Kind`, and add
//! `NAME::KIND` to [`KINDS`]. `qphil train NAME`, `--print-config` and
//! `qphil eval --checkpoint DIR` then find it by the name recorded in the folder.

pub mod gcbc;
pub mod gciql;
pub mod gcivl;
pub mod qphil;

use std::path::Path;
use std::sync::Arc;

use qphil_data::dataset::Dataset;
use serde::{Deserialize, Serialize};

use crate::nn::mlp::MlpCache;
use crate::run_dir::{TrainObserver, TrainOptions};

/// Trains an agent kind: the dataset, the settings file's text (None: the defaults), the
/// run options, the observer of its progress.
pub type TrainFn = fn(&Dataset, Option<&str>, &TrainOptions, &mut (dyn TrainObserver + Send)) -> Result<(), String>;

/// Loads the trained agent of a run folder, with the evaluation's overrides applied.
pub type LoadFn = fn(&Path, &AgentOverrides) -> Result<Arc<dyn TrainedAgent>, String>;

/// One agent kind: how the command line trains, describes and loads it.
pub struct Kind {
    /// The name of `qphil train NAME` and of the run folder's `agent.json`.
    pub name: &'static str,
    /// One line for `qphil train --help`.
    pub about: &'static str,
    /// The training stages, in order (the names `--stage` takes).
    pub stages: &'static [&'static str],
    /// Trains into `opts.out` from the dataset with the settings file's text (None: the
    /// defaults).
    pub train: TrainFn,
    /// Every setting (the defaults merged with the settings file's text) as TOML, each with
    /// its one-line comment.
    pub print_config: fn(Option<&str>) -> Result<String, String>,
    /// The trained agent in a run folder, with the evaluation's overrides applied.
    pub load: LoadFn,
}

/// Every agent kind.
pub const KINDS: &[Kind] = &[qphil::KIND, gcbc::KIND, gcivl::KIND, gciql::KIND];

/// The kind called `name`.
pub fn kind(name: &str) -> Result<&'static Kind, String> {
    KINDS.iter().find(|k| k.name == name).ok_or_else(|| {
        let names: Vec<&str> = KINDS.iter().map(|k| k.name).collect();
        format!("agent kind `{name}`: expected one of {}", names.join(", "))
    })
}

/// The trained agent in run folder `dir`, by the kind the folder records (QPHIL for a folder
/// without `agent.json`).
pub fn load(dir: &Path, overrides: &AgentOverrides) -> Result<Arc<dyn TrainedAgent>, String> {
    let name = crate::run_dir::kind_of(dir)?;
    let k = kind(&name).map_err(|e| format!("{}: {e}", dir.display()))?;
    (k.load)(dir, overrides)
}

/// Run-time settings of `qphil eval --checkpoint` that override a folder's own. They are
/// QPHIL's; a kind without plans refuses any of them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AgentOverrides {
    pub replan: Option<crate::navigation::Replan>,
    /// Plan only along landmark pairs the dataset steps between (adds to the folder's).
    pub constrain_plans: bool,
    pub keep_goal_policy: Option<bool>,
}

/// A trained agent at evaluation time.
pub trait TrainedAgent: Send + Sync {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// The policy's name in `results.json` (its kind, folder and run-time settings).
    fn describe(&self) -> String;
    /// A policy driving `slots` env slots; `seed` is the evaluation's (for sampled plans).
    fn policy(self: Arc<Self>, slots: usize, seed: u64) -> Box<dyn SlotPolicy>;
}

/// A trained agent driving env slots, as evaluation calls it (the learner-side twin of the
/// runtime's `Controller`, which the learner does not link).
pub trait SlotPolicy: Send {
    /// Slot `slot` starts task `task_id`: an episode toward `goal`.
    fn start(&mut self, slot: usize, task_id: u64, goal: [f64; 2]);
    /// The actions `[n x act_dim]` of slots `first..first + n` for their observations
    /// `[n x obs_dim]`; only rows with `running[i]` are read.
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]);
    /// Slot `slot`'s episode ended at `final_position`: what the agent adds to its result
    /// (QPHIL: its plan), once per episode.
    fn finish(&mut self, slot: usize, final_position: [f32; 2]) -> Option<EpisodePlan>;
}

/// Refuses the evaluation overrides (all QPHIL's) for a kind that makes no plans.
pub fn no_plans(kind: &str, overrides: &AgentOverrides) -> Result<(), String> {
    if *overrides != AgentOverrides::default() {
        return Err(format!("{kind} makes no plans: --replan, --constrain-plans and --keep-goal-policy do not apply"));
    }
    Ok(())
}

/// Reads `dir/STAGE.safetensors` through `from_bytes`, naming the file in any error.
pub fn read_checkpoint<T>(
    dir: &Path,
    stage: &str,
    from_bytes: impl FnOnce(&[u8]) -> Result<T, crate::nn::checkpoint::CheckpointError>,
) -> Result<T, String> {
    let path = dir.join(format!("{stage}.safetensors"));
    let bytes = std::fs::read(&path)
        .map_err(|e| format!("{}: {e} (is {} a `qphil train` output folder?)", path.display(), dir.display()))?;
    from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// A policy that acts from the state and the goal position alone (GCBC, GCIVL, GCIQL): no
/// plan, no state per episode beyond its goal.
pub trait GoalActor: Send + Sync + 'static {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goal positions `[2 x B]`,
    /// clipped to [-1, 1]; `input` and `cache` are reused between calls.
    fn act(&self, obs: &[f32], goals: &[f32], input: &mut Vec<f32>, cache: &mut MlpCache<f32>, actions: &mut [f32]);
}

/// A trained [`GoalActor`] of kind `kind`, loaded from the folder `dir`.
pub struct PositionAgent<A> {
    pub actor: A,
    pub kind: &'static str,
    pub dir: String,
}

impl<A: GoalActor> TrainedAgent for PositionAgent<A> {
    fn obs_dim(&self) -> usize {
        self.actor.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.actor.act_dim()
    }
    fn describe(&self) -> String {
        format!("{} {}", self.kind, self.dir)
    }
    fn policy(self: Arc<Self>, slots: usize, _seed: u64) -> Box<dyn SlotPolicy> {
        Box::new(GoalSlots { agent: self, goals: vec![0.0; 2 * slots], input: Vec::new(), cache: MlpCache::default() })
    }
}

/// A [`PositionAgent`] driving env slots: each slot's goal position, one pass per batch.
struct GoalSlots<A> {
    agent: Arc<PositionAgent<A>>,
    goals: Vec<f32>,
    input: Vec<f32>,
    cache: MlpCache<f32>,
}

impl<A: GoalActor> SlotPolicy for GoalSlots<A> {
    fn start(&mut self, slot: usize, _task_id: u64, goal: [f64; 2]) {
        self.goals[2 * slot..2 * slot + 2].copy_from_slice(&[goal[0] as f32, goal[1] as f32]);
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        // One pass over every row (each column's output depends on that column alone); the
        // rows not running are ignored by the caller.
        let goals = &self.goals[2 * first..2 * (first + running.len())];
        self.agent.actor.act(obs, goals, &mut self.input, &mut self.cache, actions);
    }
    fn finish(&mut self, _slot: usize, _final_position: [f32; 2]) -> Option<EpisodePlan> {
        None
    }
}

/// One episode's plan: its landmarks, whether consecutive landmarks are neighbours in the
/// dataset's landmark graph, whether it reaches the goal's landmark, and the plan landmarks
/// the agent reached.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodePlan {
    pub landmarks: Vec<u32>,
    pub valid: bool,
    pub reaches_goal: bool,
    /// The plan landmarks reached after the start's, in order, the goal's included.
    pub landmarks_reached: Vec<u32>,
    pub replans: u32,
    /// The episode ended inside the goal's landmark.
    pub ended_in_goal_landmark: bool,
}
