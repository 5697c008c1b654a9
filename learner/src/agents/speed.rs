//! The per-update speed of each baseline agent (`qphil bench agents`): one update on a fixed
//! random batch with OGBench's ant shapes (29-d states, whole-observation goals, 8-d
//! actions), timed on one thread,
//! with the FLOPs of its matrix products (counted as they run) and a floor: the same products
//! replayed alone. OGBench's own JAX agents are timed the same way by
//! `../shared/peers/ogbench_agent_step.py` (`benches/agents_vs_jax.sh` pairs the two).

use std::time::Instant;

use qphil_data::relabel::GoalBatch;
use qphil_data::rng::Rng;
use serde::Serialize;

use crate::agents::gcbc::{Gcbc, GcbcConfig, GcbcScratch};
use crate::agents::gciql::{Gciql, GciqlConfig};
use crate::agents::gcivl::GcivlConfig;
use crate::agents::hiql::{Hiql, HiqlBatch, HiqlConfig};
use crate::agents::GoalForm;
use crate::iql::{GoalPolicy, Standardizer};
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::products;

/// The shape of the timed updates.
#[derive(Clone, Debug, Serialize)]
pub struct SpeedSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    pub batch: usize,
}

/// One agent's timing.
#[derive(Clone, Debug, Serialize)]
pub struct AgentSpeed {
    pub agent: String,
    /// Entries of a goal (the kind's own goal form at this shape).
    pub goal_dim: usize,
    pub ms_per_update: f64,
    pub ms_min: f64,
    pub ms_max: f64,
    /// FLOPs of the update's matrix products (2 per multiply-add).
    pub gflop_per_update: f64,
    pub gflops: f64,
    /// The same products alone, one thread.
    pub floor_ms: f64,
    /// floor_ms / ms_per_update.
    pub floor_share: f64,
}

fn normal(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32).collect()
}

fn goal_batch(rng: &mut Rng, od: usize, gd: usize, ad: usize, n: usize) -> GoalBatch {
    GoalBatch {
        obs: normal(rng, od * n),
        next_obs: normal(rng, od * n),
        goals: normal(rng, gd * n),
        actions: normal(rng, ad * n).into_iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
        rewards: vec![-1.0; n],
        masks: vec![1.0; n],
    }
}

/// One update on a fixed batch.
type Update = Box<dyn FnMut()>;

/// One update of `kind` on a fixed batch, as a closure, and its goal width.
fn updater(kind: &str, spec: &SpeedSpec) -> Result<(Update, usize), String> {
    let (od, ad, n) = (spec.obs_dim, spec.act_dim, spec.batch);
    let norm = Standardizer { mean: vec![0.0; od], std: vec![1.0; od] };
    let mut rng = Rng::new(1);
    Ok(match kind {
        "hiql" => {
            let c = HiqlConfig {
                value_hidden: spec.hidden.clone(),
                actor_hidden: spec.hidden.clone(),
                goal: GoalForm::Observation,
                batch: n,
                ..HiqlConfig::default()
            };
            let mut agent = Hiql::new(&c, (od, od, ad), norm, vec![0.0; od], 0);
            let mut t = agent.trainer();
            let mut r = |k: usize| normal(&mut rng, k);
            let b = HiqlBatch {
                obs: r(od * n),
                next_obs: r(od * n),
                actions: r(ad * n).into_iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
                value_goals: r(od * n),
                rewards: vec![-1.0; n],
                masks: vec![1.0; n],
                low_goals: r(od * n),
                high_goals: r(od * n),
                high_targets: r(od * n),
            };
            (
                Box::new(move || {
                    agent.update(&b, &mut t);
                }),
                od,
            )
        }
        "gcivl" => {
            let mut c = GcivlConfig::default();
            c.iql.hidden = spec.hidden.clone();
            c.iql.batch = n;
            c.goal = GoalForm::Observation;
            let gd = c.goal.dims(od);
            let mut p = GoalPolicy::new(&c.iql, od, gd, ad, norm, 0);
            let mut t = p.trainer();
            let vb = goal_batch(&mut rng, od, gd, ad, n);
            let ab = GoalBatch { goals: normal(&mut rng, gd * n), ..vb.clone() };
            (
                Box::new(move || {
                    p.update(&vb, &ab, &mut t);
                }),
                gd,
            )
        }
        "gciql" => {
            let c = GciqlConfig {
                hidden: spec.hidden.clone(),
                batch: n,
                goal: GoalForm::Observation,
                ..GciqlConfig::default()
            };
            let gd = c.goal.dims(od);
            let mut g = Gciql::new(&c, od, ad, norm, 0);
            let mut t = g.trainer();
            let vb = goal_batch(&mut rng, od, gd, ad, n);
            let ab = GoalBatch { goals: normal(&mut rng, gd * n), ..vb.clone() };
            (
                Box::new(move || {
                    g.update(&vb, &ab, &mut t);
                }),
                gd,
            )
        }
        "gcbc" => {
            let c = GcbcConfig {
                hidden: spec.hidden.clone(),
                batch: n,
                goal: GoalForm::Observation,
                ..GcbcConfig::default()
            };
            let gd = c.goal.dims(od);
            let mut g = Gcbc::new(&c, od, ad, norm, 0);
            let mut optim = Adam::new(AdamConfig { lr: c.lr, ..Default::default() }, g.params());
            let (b, mut s) = (goal_batch(&mut rng, od, gd, ad, n), GcbcScratch::default());
            (
                Box::new(move || {
                    g.actor_loss(&b, &mut s);
                    optim.step(g.params_mut());
                }),
                gd,
            )
        }
        other => return Err(format!("bench agents: `{other}`: expected hiql, gciql, gcivl or gcbc")),
    })
}

/// Times `kind`: 3 warm-up updates, then the median of `reps` blocks of `steps` updates.
pub fn measure(kind: &str, spec: &SpeedSpec, reps: usize, steps: usize) -> Result<AgentSpeed, String> {
    let (mut update, goal_dim) = updater(kind, spec)?;
    for _ in 0..3 {
        update();
    }
    let ((), recorded) = products::record(&mut update);
    let mut times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..steps.max(1) {
                update();
            }
            t.elapsed().as_secs_f64() * 1e3 / steps.max(1) as f64
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let ms = times[times.len() / 2];
    let flops: f64 = recorded.iter().map(|p| p.flops()).sum();
    let floor_ms = products::replay(&recorded, reps, steps) * 1e3;
    Ok(AgentSpeed {
        agent: kind.to_string(),
        goal_dim,
        ms_per_update: ms,
        ms_min: times[0],
        ms_max: times[times.len() - 1],
        gflop_per_update: flops / 1e9,
        gflops: flops / 1e9 / (ms / 1e3),
        floor_ms,
        floor_share: floor_ms / ms,
    })
}
