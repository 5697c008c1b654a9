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
pub mod hiql;
pub mod qphil;
pub mod speed;
pub mod trace;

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
pub const KINDS: &[Kind] = &[qphil::KIND, hiql::KIND, gcbc::KIND, gcivl::KIND, gciql::KIND];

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

/// The files of run folder `dir` that its agent is loaded from (what `qphil eval --hosts`
/// sends to each host): its kind record and settings where present, and the checkpoint of
/// each of its kind's stages. A folder without any stage checkpoint is an error.
pub fn checkpoint_files(dir: &Path) -> Result<Vec<String>, String> {
    let name = crate::run_dir::kind_of(dir)?;
    let k = kind(&name).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut files: Vec<String> = [crate::run_dir::KIND_FILE, "config.toml"]
        .into_iter()
        .filter(|f| dir.join(f).is_file())
        .map(str::to_string)
        .collect();
    let stages: Vec<String> = k.stages.iter().map(|s| format!("{s}.safetensors")).collect();
    if !stages.iter().any(|f| dir.join(f).is_file()) {
        return Err(format!("{} holds no checkpoint of a `{name}` run ({})", dir.display(), stages.join(", ")));
    }
    files.extend(stages.into_iter().filter(|f| dir.join(f).is_file()));
    Ok(files)
}

/// Run-time settings of `qphil eval --checkpoint` that override a folder's own. They are
/// QPHIL's; a kind without plans refuses any of them. Host jobs carry them as they are
/// (flattened into the job's policy); a field absent from a job reads as not overridden.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AgentOverrides {
    pub replan: Option<crate::navigation::Replan>,
    /// Plan only along landmark pairs the dataset steps between (adds to the folder's).
    pub constrain_plans: bool,
    pub keep_goal_policy: Option<bool>,
    /// Back in an earlier plan landmark, target the one after it ([`crate::navigation::AgentConfig::step_back`]).
    pub step_back: Option<bool>,
    /// The goal policy's reach in metres ([`crate::navigation::AgentConfig::approach_step`]).
    pub approach_step: Option<f64>,
}

impl AgentOverrides {
    /// `config` with these settings over it, checked ([`crate::navigation::AgentConfig::check`]).
    pub fn apply(&self, config: &mut crate::navigation::AgentConfig) -> Result<(), String> {
        if let Some(r) = self.replan {
            config.replan = r;
        }
        config.constrain_plans |= self.constrain_plans;
        if let Some(k) = self.keep_goal_policy {
            config.keep_goal_policy = k;
        }
        if let Some(b) = self.step_back {
            config.step_back = b;
        }
        if let Some(m) = self.approach_step {
            config.approach_step = m;
        }
        config.check()
    }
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

/// What a goal-conditioned baseline takes as its goal, the choice OGBench's agents leave to
/// the dataset: the goal state's position, or the whole goal observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalForm {
    /// The first two entries of the goal state (what an evaluation task gives).
    Position,
    /// The whole goal observation, as OGBench's agents take it; at evaluation the entries
    /// after the position are the dataset's resting pose ([`resting_pose`]).
    Observation,
}

impl GoalForm {
    /// Goal entries on `obs_dim`-d states.
    pub fn dims(self, obs_dim: usize) -> usize {
        match self {
            GoalForm::Position => 2,
            GoalForm::Observation => obs_dim,
        }
    }
}

/// The observation an evaluation goal stands for, beyond its position: the mean of the
/// dataset's episode-start observations (episodes start at rest, the ant in its initial pose
/// and still), as OGBench builds a goal observation by placing the robot at the goal in its
/// initial pose with zero velocity. Its first two entries are replaced by the goal position.
pub fn resting_pose(dataset: &Dataset) -> Vec<f32> {
    let starts: Vec<usize> = dataset.episodes().iter().map(|r| r.start).collect();
    let mut mean = vec![0.0f64; dataset.obs_dim];
    for &t in &starts {
        for (m, &v) in mean.iter_mut().zip(dataset.observation(t)) {
            *m += v as f64 / starts.len().max(1) as f64;
        }
    }
    mean.into_iter().map(|v| v as f32).collect()
}

/// The goal `[pose.len()]` an evaluation task's position stands for: the pose with the
/// position in its first two entries.
pub fn pose_at(pose: &[f32], position: [f64; 2], goal: &mut [f32]) {
    goal.copy_from_slice(pose);
    goal[0] = position[0] as f32;
    goal[1] = position[1] as f32;
}

/// A checkpoint's goal pose (`goal_pose` in its metadata) for goals of `goal_dim` entries;
/// position goals need none.
pub fn goal_pose_of(meta: &serde_json::Value, goal_dim: usize) -> Result<Vec<f32>, String> {
    match meta.get("goal_pose") {
        None if goal_dim == 2 => Ok(vec![0.0; 2]),
        None => Err(format!("goals of {goal_dim} entries but no goal_pose")),
        Some(v) => {
            let pose: Vec<f32> = serde_json::from_value(v.clone()).map_err(|e| format!("goal_pose: {e}"))?;
            if pose.len() != goal_dim {
                return Err(format!("goal_pose of {} entries for goals of {goal_dim}", pose.len()));
            }
            Ok(pose)
        }
    }
}

/// Buffers a [`GoalActor`] reuses between calls.
#[derive(Default)]
pub struct ActScratch {
    pub input: Vec<f32>,
    pub cache: MlpCache<f32>,
    /// A hierarchical actor's high level (HIQL's subgoal).
    pub high: MlpCache<f32>,
    pub subgoal: Vec<f32>,
}

/// A policy that acts from the state and a goal alone (GCBC, GCIVL, GCIQL, HIQL): no plan, no
/// state per episode beyond its goal.
pub trait GoalActor: Send + Sync + 'static {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// The observation an evaluation goal stands for (`goal_dim` entries; the position first,
    /// replaced by each task's goal position).
    fn goal_pose(&self) -> &[f32];
    /// Entries of a goal (2: the position).
    fn goal_dim(&self) -> usize {
        self.goal_pose().len()
    }
    /// The goal `[goal_dim]` an evaluation task's goal position stands for.
    fn goal_at(&self, position: [f64; 2], goal: &mut [f32]) {
        pose_at(self.goal_pose(), position, goal)
    }
    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goals `[goal_dim x B]`,
    /// clipped to [-1, 1]; `scratch` is reused between calls.
    fn act(&self, obs: &[f32], goals: &[f32], scratch: &mut ActScratch, actions: &mut [f32]);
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
        let goals = vec![0.0; self.actor.goal_dim() * slots];
        Box::new(GoalSlots { agent: self, goals, scratch: ActScratch::default() })
    }
}

/// A [`PositionAgent`] driving env slots: each slot's goal, one pass per batch.
struct GoalSlots<A> {
    agent: Arc<PositionAgent<A>>,
    goals: Vec<f32>,
    scratch: ActScratch,
}

impl<A: GoalActor> SlotPolicy for GoalSlots<A> {
    fn start(&mut self, slot: usize, _task_id: u64, goal: [f64; 2]) {
        let gd = self.agent.actor.goal_dim();
        self.agent.actor.goal_at(goal, &mut self.goals[gd * slot..gd * (slot + 1)]);
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        // One pass over every row (each column's output depends on that column alone); the
        // rows not running are ignored by the caller.
        let gd = self.agent.actor.goal_dim();
        let goals = &self.goals[gd * first..gd * (first + running.len())];
        self.agent.actor.act(obs, goals, &mut self.scratch, actions);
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
    /// The agent's landmark at the end (absent in results written before 2026-12-23).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_landmark: Option<u32>,
}

impl EpisodePlan {
    /// Whether the episode ended in a landmark of its (last) plan: an agent that stopped
    /// there was following the plan; one that did not had left it.
    pub fn ended_on_plan(&self) -> Option<bool> {
        self.final_landmark.map(|t| self.landmarks.contains(&t))
    }
}
