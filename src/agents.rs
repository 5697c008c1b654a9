//! Trained agents as the runtime's [`Controller`]: `qphil eval --checkpoint DIR` loads the
//! agent of the kind the folder records (`learner::agents`) and drives the env slots with it
//! on either path; what an agent adds to an episode's result (QPHIL: its plan) is recorded
//! once, when the episode ends.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ipc_schemas::{EnvStatus, TaskSpec};
use learner::agents::{AgentOverrides, EpisodePlan, SlotPolicy};
use sim_workers::EnvSpec;

use crate::eval::{Controller, EpisodeResult, EvalRequest, Report};

/// The plans of finished episodes by task id.
type Plans = Arc<Mutex<HashMap<u64, EpisodePlan>>>;

/// A trained agent driving env slots.
pub struct AgentController {
    policy: Box<dyn SlotPolicy>,
    plans: Plans,
}

impl Controller for AgentController {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.policy.start(slot, task.task_id, task.goal);
    }
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        self.policy.act_batch(slot, &[true], obs, action);
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        self.policy.act_batch(first, running, obs, actions);
    }
    fn finish(&mut self, slot: usize, task: &TaskSpec, _status: &EnvStatus, final_obs: &[f32]) {
        if let Some(plan) = self.policy.finish(slot, [final_obs[0], final_obs[1]]) {
            self.plans.lock().unwrap().insert(task.task_id, plan);
        }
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
    plans: Plans,
}

impl AgentRun {
    pub fn new(agent: Arc<dyn learner::agents::TrainedAgent>, seed: u64) -> AgentRun {
        AgentRun { agent, seed, plans: Arc::default() }
    }

    /// A controller of `slots` env slots.
    pub fn controller(&self, slots: usize) -> AgentController {
        AgentController { policy: self.agent.clone().policy(slots, self.seed), plans: self.plans.clone() }
    }

    /// Moves a finished episode's plan into its result (the plan is kept no longer: for a
    /// run that goes on, a host's).
    pub fn take_plan(&self, result: &mut EpisodeResult) {
        result.plan = self.plans.lock().unwrap().remove(&result.task_id);
    }

    /// Adds each finished episode's plan to its result.
    pub fn finish(&self, results: &mut [EpisodeResult]) {
        let plans = self.plans.lock().unwrap();
        for r in results.iter_mut() {
            r.plan = plans.get(&r.task_id).cloned();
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
