//! Trained agents as the runtime's [`Controller`]: `qphil eval --checkpoint DIR` loads the
//! agent of the kind the folder records (`learner::agents`) and drives the env slots with it
//! on either path; what an agent adds to an episode's result (QPHIL: its plan; every agent:
//! where it was [`TRAIL`] steps before the end) is recorded once, when the episode ends.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ipc_schemas::{EnvStatus, TaskSpec};
use learner::agents::{AgentOverrides, EpisodePlan, SlotPolicy};
use sim_workers::EnvSpec;

use crate::eval::{Controller, EpisodeResult, EvalRequest, Report};

/// How many steps before an episode's end its earlier position is recorded
/// ([`EpisodeResult::position_before_end`]: did a failed episode stall, or was it still
/// moving toward the goal?).
pub const TRAIL: usize = 200;

/// What a finished episode adds to its result, by task id.
type Extras = Arc<Mutex<HashMap<u64, EpisodeExtras>>>;

/// What an agent adds to an episode's result.
#[derive(Clone, Default)]
struct EpisodeExtras {
    plan: Option<EpisodePlan>,
    position_before_end: Option<[f32; 2]>,
}

impl EpisodeExtras {
    fn apply(self, result: &mut EpisodeResult) {
        result.plan = self.plan;
        result.position_before_end = self.position_before_end;
    }
}

/// The last [`TRAIL`] positions of one env slot's episode (a ring; no allocation per step).
struct Trail {
    positions: Vec<[f32; 2]>,
    /// Positions seen this episode.
    seen: usize,
}

impl Trail {
    fn new() -> Trail {
        Trail { positions: vec![[0.0; 2]; TRAIL], seen: 0 }
    }
    fn push(&mut self, obs: &[f32]) {
        self.positions[self.seen % TRAIL] = [obs[0], obs[1]];
        self.seen += 1;
    }
    /// Where the episode was [`TRAIL`] steps before its end, the end being one step after
    /// the last position pushed; `None` for an episode shorter than that.
    fn before_end(&self) -> Option<[f32; 2]> {
        (self.seen >= TRAIL).then(|| self.positions[self.seen % TRAIL])
    }
}

/// A trained agent driving env slots.
pub struct AgentController {
    policy: Box<dyn SlotPolicy>,
    trails: Vec<Trail>,
    extras: Extras,
    obs_dim: usize,
}

impl Controller for AgentController {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.trails[slot].seen = 0;
        self.policy.start(slot, task.task_id, task.goal);
    }
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        self.trails[slot].push(obs);
        self.policy.act_batch(slot, &[true], obs, action);
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        for (k, _) in running.iter().enumerate().filter(|(_, &r)| r) {
            self.trails[first + k].push(&obs[k * self.obs_dim..]);
        }
        self.policy.act_batch(first, running, obs, actions);
    }
    fn finish(&mut self, slot: usize, task: &TaskSpec, _status: &EnvStatus, final_obs: &[f32]) {
        let plan = self.policy.finish(slot, [final_obs[0], final_obs[1]]);
        let extras = EpisodeExtras { plan, position_before_end: self.trails[slot].before_end() };
        self.extras.lock().unwrap().insert(task.task_id, extras);
    }
}

/// The agent trained in `dir` with `overrides` applied, checked to fit `spec`'s states and
/// actions.
pub fn load_for(
    dir: &Path,
    overrides: &AgentOverrides,
    spec: &EnvSpec,
) -> anyhow::Result<Arc<dyn learner::agents::TrainedAgent>> {
    let agent = learner::agents::load(dir, overrides).map_err(anyhow::Error::msg)?;
    if agent.obs_dim() != spec.obs_dim() || agent.act_dim() != spec.act_dim() {
        anyhow::bail!(
            "{} was trained on {}-d states and {}-d actions; {} has {} and {}",
            dir.display(),
            agent.obs_dim(),
            agent.act_dim(),
            spec.name,
            spec.obs_dim(),
            spec.act_dim()
        );
    }
    Ok(agent)
}

/// One evaluation's use of a trained agent: controllers of any number of slots (all
/// seeded with the evaluation's seed) and the plans they recorded, added to the results.
pub struct AgentRun {
    agent: Arc<dyn learner::agents::TrainedAgent>,
    seed: u64,
    extras: Extras,
}

impl AgentRun {
    pub fn new(agent: Arc<dyn learner::agents::TrainedAgent>, seed: u64) -> AgentRun {
        AgentRun { agent, seed, extras: Arc::default() }
    }

    /// A controller of `slots` env slots.
    pub fn controller(&self, slots: usize) -> AgentController {
        AgentController {
            policy: self.agent.clone().policy(slots, self.seed),
            trails: (0..slots).map(|_| Trail::new()).collect(),
            extras: self.extras.clone(),
            obs_dim: self.agent.obs_dim(),
        }
    }

    /// Moves what a finished episode added (its plan, its position before the end) into its
    /// result; it is kept no longer (for a run that goes on, a host's).
    pub fn take_extras(&self, result: &mut EpisodeResult) {
        if let Some(extras) = self.extras.lock().unwrap().remove(&result.task_id) {
            extras.apply(result);
        }
    }

    /// Adds what each finished episode added to its result.
    pub fn finish(&self, results: &mut [EpisodeResult]) {
        let extras = self.extras.lock().unwrap();
        for r in results.iter_mut() {
            if let Some(e) = extras.get(&r.task_id) {
                e.clone().apply(r);
            }
        }
    }
}

/// `qphil eval --checkpoint DIR`: the agent trained in `dir` over the request's tasks.
pub fn evaluate_checkpoint(request: EvalRequest, dir: &Path, overrides: AgentOverrides) -> anyhow::Result<Report> {
    let agent = load_for(dir, &overrides, &request.spec)?;
    let name = agent.describe();
    let run = AgentRun::new(agent, request.seed);
    crate::eval::evaluate_tasks(request, &name, |_: &EnvSpec, slots| run.controller(slots), |r| run.finish(r))
}
