//! A controller of your own through the rollout runtime: a point mass that heads straight
//! for its goal (no planning, so it stalls against walls), run through two simulator worker
//! processes that step their envs into shared memory while this process answers with
//! actions in place. This program is its own worker: the runtime starts it again with
//! `sim-worker` as its first argument.
//!
//!     cargo run --release --example own_controller

use std::sync::Arc;
use std::time::Duration;

use ipc_schemas::TaskSpec;
use qphil::eval::{evaluate_tasks, Controller, EvalRequest, Execution};
use sim_workers::{EnvSpec, TaskSet};

/// Per env slot: the goal of the episode it runs.
struct StraightToGoal {
    goals: Vec<[f64; 2]>,
}

impl Controller for StraightToGoal {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.goals[slot] = task.goal;
    }
    /// Observation: x, y, vx, vy; action: the commanded velocity, in [-1, 1] per axis.
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        let [gx, gy] = self.goals[slot];
        let (dx, dy) = (gx as f32 - obs[0], gy as f32 - obs[1]);
        let norm = (dx * dx + dy * dy).sqrt().max(1e-6);
        action[0] = dx / norm;
        action[1] = dy / norm;
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("sim-worker") {
        std::process::exit(qphil::sim_worker::main_with_args(&args[2..]));
    }
    let env = "pointmaze-medium";
    let spec = Arc::new(EnvSpec::parse(env, None, None).map_err(anyhow::Error::msg)?);
    let worker_args = qphil::sim_worker::env_args(env, None, None);
    let execution = Execution::workers(2, 8, worker_args, Duration::from_secs(30), Duration::ZERO)?;
    let request = EvalRequest::new(spec, TaskSet::Random { count: 100 }, 0, execution);
    let make = |_: &EnvSpec, slots: usize| StraightToGoal { goals: vec![[0.0; 2]; slots] };
    let report = evaluate_tasks(request, "straight to the goal", make, |_| {})?;
    println!("{} ({})", report.summary(), report.execution);
    Ok(())
}
