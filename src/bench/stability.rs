//! `qphil bench stability`: the ant's stability sweep. Many episodes from random start/goal
//! pairs under uniformly random or scripted-expert actions, counting what a physics setting
//! must never do (blow-ups, launches, flips) and the gait and expert figures it must keep.
//!
//! Each episode depends only on its task (the env rebuilds its world at every reset), so the
//! episodes are split over threads and the report is the same for any thread count.

use std::sync::Arc;

use qphil_data::rng::Rng;
use serde::Serialize;
use sim_workers::expert::Expert;
use sim_workers::{ant, sample_tasks, Embodiment, Env, EnvSpec, TaskSet};

use super::AntFidelity;

/// Torso height above which an episode counts as launched, m. The ant stands at 0.75; random
/// actions lift it to 0.79-0.98 (qphil, 3 and 4 substeps) and 0.83 (MuJoCo) without a launch;
/// the launch BENCHMARKS.md records at 2 substeps reached 1.08 and flipped the ant.
pub const LAUNCH_Z: f32 = 1.0;

/// Steps after each reset that the fidelity figures skip (the drop onto the floor).
const SETTLE_STEPS: u32 = 20;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    Random,
    Expert,
}

impl Policy {
    pub fn parse(s: &str) -> Option<Policy> {
        match s {
            "random" => Some(Policy::Random),
            "expert" => Some(Policy::Expert),
            _ => None,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Policy::Random => "random",
            Policy::Expert => "expert",
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Stability {
    pub env: String,
    pub physics: String,
    pub policy: String,
    pub solver_iterations: usize,
    pub pgs_iterations: usize,
    pub stabilization_iterations: usize,
    pub episodes: usize,
    pub seed: u64,
    pub env_steps: u64,
    pub seconds: f64,
    /// Episodes ended by a physics blow-up (non-finite or implausible state).
    pub physics_errors: usize,
    /// Episodes whose torso rose above [`LAUNCH_Z`].
    pub launched_episodes: usize,
    /// Episodes with at least one step upside down, and the steps.
    pub flipped_episodes: usize,
    pub flipped_steps: u64,
    pub torso_z_band: [f32; 2],
    pub max_limit_overshoot_deg: f32,
    pub overshoot_p99_deg: f32,
    pub overshoot_p999_deg: f32,
    /// Mean planar torso speed over all measured steps, m/s.
    pub mean_planar_speed: f64,
    /// Mean torso height over all measured steps, m.
    pub mean_torso_z: f64,
    /// Expert only: the success rate and the median steps of the successful episodes.
    pub success_rate: Option<f64>,
    pub median_steps_success: Option<u32>,
}

/// One episode's figures, summed in task order.
#[derive(Default)]
struct EpisodeFigures {
    steps: u64,
    physics_error: bool,
    launched: bool,
    /// Joint limits, torso height band and flipped steps of the measured steps.
    fidelity: AntFidelity,
    speed_sum: f64,
    z_sum: f64,
    measured: u64,
    success: bool,
}

/// One episode of `task` in `env`: the expert's actions when there is one (reset here), else
/// uniformly random ones drawn from the task's seed.
fn run_episode(env: &mut Env, task: sim_workers::TaskSpec, mut expert: Option<&mut Expert>) -> EpisodeFigures {
    let mut obs = [0.0f32; ant::OBS_DIM];
    let mut action = [0.0f32; ant::ACT_DIM];
    let mut rng = Rng::new(task.seed ^ 0x5EED_AC71_0000_0000);
    env.reset(task, &mut obs);
    if let Some(e) = expert.as_deref_mut() {
        e.reset(task.goal);
    }
    let mut f = EpisodeFigures::default();
    loop {
        match expert.as_deref_mut() {
            Some(e) => e.act(&obs, &mut action),
            None => action.iter_mut().for_each(|a| *a = rng.uniform(-1.0, 1.0) as f32),
        }
        let st = env.step(&action, &mut obs);
        f.steps += 1;
        if st.physics_error() {
            f.physics_error = true;
            break;
        }
        if st.steps > SETTLE_STEPS {
            f.fidelity.observe(&obs);
            f.launched |= obs[2] > LAUNCH_Z;
            f.speed_sum += (obs[15] as f64).hypot(obs[16] as f64);
            f.z_sum += obs[2] as f64;
            f.measured += 1;
        }
        if st.is_done() {
            f.success = st.success();
            break;
        }
    }
    f
}

/// Runs `episodes` episodes of `policy` from random pairs drawn with `seed`, on `threads` threads.
pub fn stability(
    spec: EnvSpec,
    policy: Policy,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Result<Stability, String> {
    if spec.embodiment != Embodiment::Ant {
        return Err(format!("the stability sweep is for the ant, not `{}`", spec.name));
    }
    let mut spec = spec;
    // Random actions run every episode to its limit; the expert ends on success.
    spec.end_on_success = policy == Policy::Expert;
    let spec = Arc::new(spec);
    let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: episodes }, seed)?;
    let threads = threads.clamp(1, episodes.max(1));
    let t0 = std::time::Instant::now();
    let chunk = episodes.div_ceil(threads);
    let figures: Vec<EpisodeFigures> = std::thread::scope(|s| {
        let handles: Vec<_> = tasks
            .chunks(chunk.max(1))
            .map(|part| {
                let spec = spec.clone();
                s.spawn(move || {
                    let mut env = Env::new(spec.clone());
                    let mut expert = (policy == Policy::Expert).then(|| Expert::new(&spec));
                    part.iter().map(|&t| run_episode(&mut env, t, expert.as_mut())).collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("stability thread")).collect()
    });
    let seconds = t0.elapsed().as_secs_f64();
    let mut overshoot: Vec<f32> = figures.iter().flat_map(|f| f.fidelity.per_step.iter().copied()).collect();
    overshoot.sort_by(f32::total_cmp);
    let quantile = |q: f64| super::quantile(&overshoot, q).to_degrees();
    let measured: u64 = figures.iter().map(|f| f.measured).sum::<u64>().max(1);
    let mut success_steps: Vec<u32> = figures.iter().filter(|f| f.success).map(|f| f.steps as u32).collect();
    success_steps.sort_unstable();
    let expert = policy == Policy::Expert;
    Ok(Stability {
        env: spec.name.clone(),
        physics: spec.physics_name().to_string(),
        policy: policy.name().to_string(),
        solver_iterations: spec.ant.solver_iterations,
        pgs_iterations: spec.ant.pgs_iterations,
        stabilization_iterations: spec.ant.stabilization_iterations,
        episodes,
        seed,
        env_steps: figures.iter().map(|f| f.steps).sum(),
        seconds,
        physics_errors: figures.iter().filter(|f| f.physics_error).count(),
        launched_episodes: figures.iter().filter(|f| f.launched).count(),
        flipped_episodes: figures.iter().filter(|f| f.fidelity.flipped > 0).count(),
        flipped_steps: figures.iter().map(|f| f.fidelity.flipped as u64).sum(),
        torso_z_band: [
            figures.iter().map(|f| f.fidelity.z_min).fold(f32::INFINITY, f32::min),
            figures.iter().map(|f| f.fidelity.z_max).fold(f32::NEG_INFINITY, f32::max),
        ],
        max_limit_overshoot_deg: overshoot.last().map_or(0.0, |o| o.to_degrees()),
        overshoot_p99_deg: quantile(0.99),
        overshoot_p999_deg: quantile(0.999),
        mean_planar_speed: figures.iter().map(|f| f.speed_sum).sum::<f64>() / measured as f64,
        mean_torso_z: figures.iter().map(|f| f.z_sum).sum::<f64>() / measured as f64,
        success_rate: expert.then(|| figures.iter().filter(|f| f.success).count() as f64 / episodes.max(1) as f64),
        median_steps_success: expert.then(|| success_steps.get(success_steps.len() / 2).copied()).flatten(),
    })
}
