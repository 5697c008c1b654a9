//! A trained QPHIL agent as the runtime's [`Controller`]: each env slot keeps its episode's
//! plan; one call per batch tokenizes, plans the slots that just started (in one batch) and
//! runs the landmark and goal policies batched. Each finished task's plan is recorded for
//! `results.json`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ipc_schemas::TaskSpec;
use learner::agent::{ActScratch, Agent, Episode, Replan};
use qphil_data::rng::{derive_seed, Rng};
use sim_workers::{EnvSpec, TaskSet};

use crate::eval::{Controller, EpisodePlan, EpisodeResult, Execution, Report};

/// Plans of started tasks by task id.
type Plans = Arc<Mutex<HashMap<u64, Episode>>>;

/// The agent driving `envs` env slots.
pub struct AgentPolicy {
    agent: Arc<Agent>,
    episodes: Vec<Episode>,
    tasks: Vec<Option<u64>>,
    plans: Plans,
    /// Each slot's stream for sampled plans, seeded by its task (so a task's plans do not
    /// depend on the batch or worker it runs in).
    rngs: Vec<Rng>,
    /// The seed the per-task planning streams derive from.
    planning_seed: u64,
    scratch: ActScratch,
}

/// The index of the planning streams among the streams derived from an evaluation's seed.
const PLANNING_STREAMS: u64 = 0x706c_616e;

impl AgentPolicy {
    fn new(agent: Arc<Agent>, envs: usize, plans: Plans, seed: u64) -> AgentPolicy {
        let blank = agent.begin([0.0, 0.0]);
        AgentPolicy {
            agent,
            episodes: vec![blank; envs],
            tasks: vec![None; envs],
            plans,
            rngs: vec![Rng::new(seed); envs],
            planning_seed: derive_seed(seed, PLANNING_STREAMS),
            scratch: ActScratch::default(),
        }
    }

    fn record(&mut self, slot: usize) {
        if let Some(id) = self.tasks[slot].take() {
            self.plans.lock().unwrap().insert(id, self.episodes[slot].clone());
        }
    }
}

impl Controller for AgentPolicy {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.record(slot);
        self.episodes[slot] = self.agent.begin(task.goal);
        self.rngs[slot] = Rng::new(derive_seed(self.planning_seed, task.task_id));
        self.tasks[slot] = Some(task.task_id);
    }
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        let mut one = [self.episodes[slot].clone()];
        self.agent.act(&mut one, &[true], obs, action, std::slice::from_mut(&mut self.rngs[slot]), &mut self.scratch);
        self.episodes[slot] = one[0].clone();
        // The latest state of the episode is what gets recorded.
        if let Some(id) = self.tasks[slot] {
            self.plans.lock().unwrap().insert(id, self.episodes[slot].clone());
        }
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        let n = running.len();
        self.agent.act(
            &mut self.episodes[first..first + n],
            running,
            obs,
            actions,
            &mut self.rngs[first..first + n],
            &mut self.scratch,
        );
        let mut plans = self.plans.lock().unwrap();
        for i in (0..n).filter(|&i| running[i]) {
            if let Some(id) = self.tasks[first + i] {
                plans.insert(id, self.episodes[first + i].clone());
            }
        }
    }
}

/// The plan entry of a finished episode.
fn episode_plan(agent: &Agent, e: &Episode) -> Option<EpisodePlan> {
    let plan = e.plan.as_ref()?;
    Some(EpisodePlan {
        landmarks: plan.landmarks.clone(),
        valid: agent.landmarks.map.plan_is_valid(&plan.landmarks),
        reaches_goal: plan.reaches_goal,
        landmarks_reached: e.reached.clone(),
        replans: e.replans,
        ended_in_goal_landmark: false,
    })
}

/// `qphil eval --checkpoint DIR`: the agent in `dir` over the tasks of `set`.
#[allow(clippy::too_many_arguments)]
/// `replan`, `constrain_plans` and `keep_goal_policy` override the folder's agent settings.
pub fn evaluate_checkpoint(
    spec: Arc<EnvSpec>,
    dir: &Path,
    replan: Option<Replan>,
    constrain_plans: bool,
    keep_goal_policy: Option<bool>,
    set: TaskSet,
    tasks_name: &str,
    seed: u64,
    execution: &Execution,
    resume: Option<Report>,
    show_progress: bool,
) -> anyhow::Result<Report> {
    let mut agent = learner::qphil::load_agent(dir).map_err(anyhow::Error::msg)?;
    if let Some(r) = replan {
        agent.config.replan = r;
    }
    agent.config.constrain_plans |= constrain_plans;
    if let Some(k) = keep_goal_policy {
        agent.config.keep_goal_policy = k;
    }
    let agent = Arc::new(agent);
    if agent.goal_policy.obs_dim != spec.obs_dim() || agent.goal_policy.act_dim != spec.act_dim() {
        anyhow::bail!(
            "{} was trained on {}-d states and {}-d actions; {} has {} and {}",
            dir.display(),
            agent.goal_policy.obs_dim,
            agent.goal_policy.act_dim,
            spec.name,
            spec.obs_dim(),
            spec.act_dim()
        );
    }
    let plans: Plans = Arc::default();
    let c = &agent.config;
    let name = format!(
        "qphil {} (replan {}{})",
        dir.display(),
        serde_json::to_value(c.replan).unwrap().as_str().unwrap_or("?"),
        if c.constrain_plans { ", constrained plans" } else { "" }
    ) + if c.keep_goal_policy { ", goal policy kept" } else { "" };
    let finish = |results: &mut [EpisodeResult]| {
        let plans = plans.lock().unwrap();
        for r in results.iter_mut() {
            if let Some(e) = plans.get(&r.task_id) {
                let mut p = episode_plan(&agent, e);
                if let Some(p) = p.as_mut() {
                    p.ended_in_goal_landmark = learner::quantizer::Tokenizer::token(
                        &agent.landmarks.tokenizer,
                        [r.final_position[0] as f64, r.final_position[1] as f64],
                    ) == e.goal_token;
                }
                r.plan = p;
            }
        }
    };
    let make = |_: &EnvSpec, envs: usize| AgentPolicy::new(agent.clone(), envs, plans.clone(), seed);
    crate::eval::evaluate_tasks(spec, set, tasks_name, seed, execution, resume, show_progress, &name, make, finish)
}
