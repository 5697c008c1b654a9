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

/// `qphil eval --checkpoint DIR`: the agent trained in `dir` over the request's tasks.
pub fn evaluate_checkpoint(request: EvalRequest, dir: &Path, overrides: AgentOverrides) -> anyhow::Result<Report> {
    let agent = learner::agents::load(dir, &overrides).map_err(anyhow::Error::msg)?;
    let spec = &request.spec;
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
    let plans: Plans = Arc::default();
    let seed = request.seed;
    let make =
        |_: &EnvSpec, slots: usize| AgentController { policy: agent.clone().policy(slots, seed), plans: plans.clone() };
    let finish = |results: &mut [EpisodeResult]| {
        let plans = plans.lock().unwrap();
        for r in results.iter_mut() {
            r.plan = plans.get(&r.task_id).cloned();
        }
    };
    crate::eval::evaluate_tasks(request, &agent.describe(), make, finish)
}
