//! A trace of an agent's first updates on fixed random batches, for the agreement check with
//! OGBench's own JAX agents (`benches/ogbench_agreement.py`): the initial weights, every
//! batch, the first update's metrics and gradients, and the weights after the last update,
//! in one safetensors file (`qphil bench trace KIND`). The check loads the initial weights
//! into the JAX agent's parameter tree, feeds it the same batches and compares.
//!
//! The traced agents use OGBench's conventions where qphil's runs differ: goals are whole
//! observations, the standardiser is the identity, and the batches are ant-shaped random data
//! (29-d states, 8-d actions, a tenth of the rows at their goal: reward 0, mask 0).

use qphil_data::relabel::GoalBatch;
use qphil_data::rng::Rng;
use serde_json::json;

use crate::agents::hiql::{Hiql, HiqlBatch, HiqlConfig};
use crate::agents::{gcivl::GcivlConfig, GoalForm};
use crate::iql::{GoalPolicy, Standardizer};
use crate::nn::checkpoint::{self, Tensor};
use crate::run_dir::Metrics;

/// What to trace: the network shape, the batch and the number of updates.
#[derive(Clone, Debug)]
pub struct TraceSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    pub batch: usize,
    pub updates: usize,
    pub seed: u64,
}

fn normal(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32).collect()
}

/// Rewards and masks: a tenth of the rows at their goal.
fn outcomes(rng: &mut Rng, n: usize) -> (Vec<f32>, Vec<f32>) {
    let success: Vec<bool> = (0..n).map(|_| rng.below(10) == 0).collect();
    (
        success.iter().map(|&s| if s { 0.0 } else { -1.0 }).collect(),
        success.iter().map(|&s| (!s) as u8 as f32).collect(),
    )
}

fn tensor(name: String, rows: usize, data: &[f32]) -> Tensor {
    Tensor { shape: vec![rows, data.len() / rows], name, data: data.to_vec() }
}

fn renamed(prefix: &str, tensors: Vec<Tensor>) -> impl Iterator<Item = Tensor> + '_ {
    tensors.into_iter().map(move |t| Tensor { name: format!("{prefix}{}", t.name), ..t })
}

fn metrics_json(m: &Metrics) -> serde_json::Value {
    m.iter().map(|&(k, v)| (k.to_string(), json!(v))).collect::<serde_json::Map<_, _>>().into()
}

/// The trace of `kind` (`hiql`, `hiql-norep` or `gcivl`) as safetensors bytes.
pub fn trace(kind: &str, spec: &TraceSpec) -> Result<Vec<u8>, String> {
    let (od, ad, n) = (spec.obs_dim, spec.act_dim, spec.batch);
    let norm = Standardizer { mean: vec![0.0; od], std: vec![1.0; od] };
    let mut rng = Rng::new(spec.seed ^ 0x0074_7261_6365);
    let mut t: Vec<Tensor> = Vec::new();
    let (first, config) = match kind {
        "hiql" | "hiql-norep" => {
            let c = HiqlConfig {
                value_hidden: spec.hidden.clone(),
                actor_hidden: spec.hidden.clone(),
                use_rep: kind == "hiql",
                goal: GoalForm::Observation,
                batch: n,
                steps: spec.updates,
                ..HiqlConfig::default()
            };
            let mut agent = Hiql::new(&c, (od, od, ad), norm, vec![0.0; od], spec.seed);
            let mut trainer = agent.trainer();
            t.extend(renamed("init.", agent.named(false)));
            let mut first = None;
            for k in 0..spec.updates {
                let (rewards, masks) = outcomes(&mut rng, n);
                let b = HiqlBatch {
                    obs: normal(&mut rng, od * n),
                    next_obs: normal(&mut rng, od * n),
                    actions: normal(&mut rng, ad * n).into_iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
                    value_goals: normal(&mut rng, od * n),
                    rewards,
                    masks,
                    low_goals: normal(&mut rng, od * n),
                    high_goals: normal(&mut rng, od * n),
                    high_targets: normal(&mut rng, od * n),
                };
                for (field, v, dims) in [
                    ("observations", &b.obs, od),
                    ("next_observations", &b.next_obs, od),
                    ("actions", &b.actions, ad),
                    ("rewards", &b.rewards, 1),
                    ("masks", &b.masks, 1),
                    ("value_goals", &b.value_goals, od),
                    ("low_actor_goals", &b.low_goals, od),
                    ("high_actor_goals", &b.high_goals, od),
                    ("high_actor_targets", &b.high_targets, od),
                ] {
                    t.push(tensor(format!("batch.{k}.{field}"), v.len() / dims, v));
                }
                let m = agent.update(&b, &mut trainer);
                if k == 0 {
                    t.extend(renamed("grad.", agent.named(true)));
                    first = Some(m);
                }
            }
            t.extend(renamed("final.", agent.named(false)));
            (first, serde_json::to_value(&c).expect("settings serialise"))
        }
        "gcivl" => {
            let mut c = GcivlConfig::default();
            c.iql.hidden = spec.hidden.clone();
            c.iql.batch = n;
            c.iql.steps = spec.updates;
            let mut p = GoalPolicy::new(&c.iql, od, od, ad, norm, spec.seed);
            let mut trainer = p.trainer();
            t.extend(renamed("init.", p.named("policy", false)));
            let mut first = None;
            for k in 0..spec.updates {
                let (rewards, masks) = outcomes(&mut rng, n);
                let obs = normal(&mut rng, od * n);
                let next_obs = normal(&mut rng, od * n);
                let actions: Vec<f32> = normal(&mut rng, ad * n).into_iter().map(|a| a.clamp(-1.0, 1.0)).collect();
                let vb = GoalBatch {
                    obs: obs.clone(),
                    next_obs: next_obs.clone(),
                    goals: normal(&mut rng, od * n),
                    actions: actions.clone(),
                    rewards: rewards.clone(),
                    masks: masks.clone(),
                };
                let ab = GoalBatch { goals: normal(&mut rng, od * n), ..vb.clone() };
                for (field, v, dims) in [
                    ("observations", &obs, od),
                    ("next_observations", &next_obs, od),
                    ("actions", &actions, ad),
                    ("rewards", &rewards, 1),
                    ("masks", &masks, 1),
                    ("value_goals", &vb.goals, od),
                    ("actor_goals", &ab.goals, od),
                ] {
                    t.push(tensor(format!("batch.{k}.{field}"), v.len() / dims, v));
                }
                let m = p.update(&vb, &ab, &mut trainer);
                if k == 0 {
                    t.extend(renamed("grad.", p.named("policy", true)));
                    first = Some(m);
                }
            }
            t.extend(renamed("final.", p.named("policy", false)));
            (first, serde_json::to_value(&c).expect("settings serialise"))
        }
        other => return Err(format!("trace: agent `{other}`: expected hiql, hiql-norep or gcivl")),
    };
    let first = first.ok_or("trace: at least one update")?;
    let meta = json!({"kind": kind, "config": config, "obs_dim": od, "act_dim": ad, "batch": n,
        "updates": spec.updates, "metrics": metrics_json(&first)});
    Ok(checkpoint::to_bytes(&t, &meta))
}
