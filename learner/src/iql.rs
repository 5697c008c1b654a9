//! Implicit Q-learning for a goal-conditioned low-level policy pi(a | s, g), as HIQL's
//! low level does it: an action-free value V(s, g), an ensemble of two with a Polyak target
//! copy, fitted by expectile regression; then advantage-weighted regression of the actor.
//! QPHIL trains two of these: the landmark policy (g is the centroid of the target
//! landmark) and the goal policy (g is a goal position). The relabelling that makes their
//! batches lives in `qphil.rs`; this file only sees batches.
//!
//! Per batch (s, a, s', g, r, m), with V' the target ensemble and m = 0 where s' ends the
//! episode of the goal:
//!   q_k  = r + discount m V'_k(s', g);  adv = r + discount m min_k V'_k(s', g) - mean_k V'_k(s, g)
//!   L_V  = sum_k mean |expectile - 1(adv < 0)| (q_k - V_k(s, g))^2
//!   L_pi = mean -min(exp(beta (mean_k V_k(s', g) - mean_k V_k(s, g))), 100) log N(a; pi(s, g), 1)
//! States and goals are standardised by the dataset's mean and spread (goals by the x, y
//! entries'), actions are the actor's mean clipped to [-1, 1].

use qphil_data::relabel::GoalBatch;
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::nn::activation::Activation;
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::checkpoint::{self, CheckpointError};
use crate::nn::loss::weighted_gaussian_nll;
use crate::nn::mlp::{Ensemble, Mlp, MlpCache, MlpConfig};
use crate::nn::Params;

/// The settings of one goal-conditioned IQL policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IqlConfig {
    pub hidden: Vec<usize>,
    pub discount: f64,
    pub expectile: f64,
    /// AWR inverse temperature.
    pub beta: f64,
    /// Polyak rate of the target value.
    pub polyak: f64,
    pub lr: f64,
    pub batch: usize,
    pub steps: usize,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            hidden: vec![256, 256],
            discount: 0.99,
            expectile: 0.7,
            beta: 3.0,
            polyak: 0.005,
            lr: 1e-3,
            batch: 256,
            steps: 16000,
        }
    }
}

/// Mean and spread of each state entry, for standardising.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Standardizer {
    /// Over the rows of a flat `[n x dims]` buffer (spread floored at 1e-3).
    pub fn fit(rows: &[f32], dims: usize) -> Standardizer {
        let n = (rows.len() / dims).max(1) as f64;
        let mut mean = vec![0.0f64; dims];
        let mut sq = vec![0.0f64; dims];
        for r in rows.chunks_exact(dims) {
            for d in 0..dims {
                mean[d] += r[d] as f64 / n;
            }
        }
        for r in rows.chunks_exact(dims) {
            for d in 0..dims {
                sq[d] += (r[d] as f64 - mean[d]).powi(2) / n;
            }
        }
        Standardizer {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: sq.iter().map(|&v| (v.sqrt() as f32).max(1e-3)).collect(),
        }
    }
}

/// Losses of one step.
#[derive(Clone, Copy, Debug, Default)]
pub struct IqlLosses {
    pub value: f64,
    pub actor: f64,
    pub mean_value: f64,
    pub mean_advantage: f64,
}

/// A goal-conditioned IQL policy: value ensemble, its target, the actor.
#[derive(Clone, Debug)]
pub struct GoalPolicy {
    pub config: IqlConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub norm: Standardizer,
    value: Ensemble,
    value_params: Params<f32>,
    target_params: Params<f32>,
    actor: Mlp,
    actor_params: Params<f32>,
}

/// Each ensemble member's output on `x` (`[inputs x n]`), copied out of the caches.
fn members(
    value: &Ensemble,
    params: &Params<f32>,
    x: &[f32],
    n: usize,
    caches: &mut Vec<MlpCache<f32>>,
) -> Vec<Vec<f32>> {
    value.forward(&params.values, x, n, caches).into_iter().map(|v| v.to_vec()).collect()
}

/// Training state of one [`GoalPolicy`]: its two optimisers and the buffers kept between
/// steps.
pub struct IqlTrainer {
    optim_value: Adam<f32>,
    optim_actor: Adam<f32>,
    x: Vec<f32>,
    x_next: Vec<f32>,
    v: Vec<MlpCache<f32>>,
    v_next: Vec<MlpCache<f32>>,
    t: Vec<MlpCache<f32>>,
    t_next: Vec<MlpCache<f32>>,
    actor: MlpCache<f32>,
    dv: Vec<f32>,
    dmean: Vec<f32>,
    dlog_std: Vec<f32>,
    weights: Vec<f32>,
}

impl GoalPolicy {
    pub fn new(config: &IqlConfig, obs_dim: usize, act_dim: usize, norm: Standardizer, seed: u64) -> GoalPolicy {
        let mut rng = Rng::new(seed);
        let mut widths = vec![obs_dim + 2];
        widths.extend(&config.hidden);
        let mut vw = widths.clone();
        vw.push(1);
        widths.push(act_dim);
        let mut value_params = Params::new();
        let value = Ensemble::new(
            &mut value_params,
            MlpConfig { widths: vw, activation: Activation::Gelu, layer_norm: true },
            2,
            &mut rng,
        );
        let target_params = value_params.clone();
        let mut actor_params = Params::new();
        let actor = Mlp::new(
            &mut actor_params,
            MlpConfig { widths, activation: Activation::Gelu, layer_norm: false },
            &mut rng,
        );
        GoalPolicy {
            config: config.clone(),
            obs_dim,
            act_dim,
            norm,
            value,
            value_params,
            target_params,
            actor,
            actor_params,
        }
    }

    /// Network input `[(obs_dim + 2) x B]`: the standardised state, then the goal position
    /// standardised like the state's x, y.
    fn input(&self, obs: &[f32], goals: &[f32], out: &mut Vec<f32>) {
        let (od, n) = (self.obs_dim, goals.len() / 2);
        out.resize((od + 2) * n, 0.0);
        for b in 0..n {
            let col = &mut out[b * (od + 2)..(b + 1) * (od + 2)];
            for d in 0..od {
                col[d] = (obs[b * od + d] - self.norm.mean[d]) / self.norm.std[d];
            }
            for d in 0..2 {
                col[od + d] = (goals[2 * b + d] - self.norm.mean[d]) / self.norm.std[d];
            }
        }
    }

    /// One step: the value on `batch`, the actor on `actor_batch` (which may be the same
    /// batch; its goals are what the actor is trained toward).
    pub fn update(&mut self, batch: &GoalBatch, actor_batch: &GoalBatch, s: &mut IqlTrainer) -> IqlLosses {
        let c = self.config.clone();
        let n = batch.rewards.len();
        self.input(&batch.obs, &batch.goals, &mut s.x);
        self.input(&batch.next_obs, &batch.goals, &mut s.x_next);
        let tn = members(&self.value, &self.target_params, &s.x_next, n, &mut s.t_next);
        let tc = members(&self.value, &self.target_params, &s.x, n, &mut s.t);
        let vc = members(&self.value, &self.value_params, &s.x, n, &mut s.v);
        let gamma = c.discount as f32;
        let mut adv = vec![0.0f32; n];
        for b in 0..n {
            let next = tn[0][b].min(tn[1][b]);
            adv[b] = batch.rewards[b] + gamma * batch.masks[b] * next - 0.5 * (tc[0][b] + tc[1][b]);
        }
        // Value: expectile regression of each member toward its own target.
        self.value_params.zero_grad();
        s.dv.resize(n, 0.0);
        let mut value_loss = 0.0f64;
        for k in 0..2 {
            for b in 0..n {
                let q = batch.rewards[b] + gamma * batch.masks[b] * tn[k][b];
                let u = q - vc[k][b];
                let w = if adv[b] < 0.0 { 1.0 - c.expectile as f32 } else { c.expectile as f32 };
                value_loss += (w * u * u) as f64 / n as f64;
                s.dv[b] = -2.0 * w * u / n as f32;
            }
            let Params { values, grads } = &mut self.value_params;
            self.value.backward_member(k, values, grads, &s.x, n, &mut s.v, &s.dv);
        }
        // Actor: advantage-weighted regression with the online value (the value step above
        // changed only gradients, so these are the values before the update).
        let vc = if std::ptr::eq(batch, actor_batch) {
            vc
        } else {
            self.input(&actor_batch.obs, &actor_batch.goals, &mut s.x);
            self.input(&actor_batch.next_obs, &actor_batch.goals, &mut s.x_next);
            members(&self.value, &self.value_params, &s.x, n, &mut s.v)
        };
        let vn = members(&self.value, &self.value_params, &s.x_next, n, &mut s.v_next);
        assert_eq!(actor_batch.rewards.len(), n, "the actor batch has the value batch's size");
        s.weights.resize(n, 0.0);
        let mut mean_adv = 0.0f64;
        for b in 0..n {
            let a = 0.5 * (vn[0][b] + vn[1][b]) - 0.5 * (vc[0][b] + vc[1][b]);
            mean_adv += a as f64 / n as f64;
            s.weights[b] = (c.beta as f32 * a).exp().min(100.0);
        }
        self.actor_params.zero_grad();
        let mean = self.actor.forward(&self.actor_params.values, &s.x, n, &mut s.actor).to_vec();
        s.dmean.resize(mean.len(), 0.0);
        s.dlog_std.resize(self.act_dim, 0.0);
        let log_std = vec![0.0f32; self.act_dim];
        let actor_loss =
            weighted_gaussian_nll(&mean, &log_std, &actor_batch.actions, &s.weights, &mut s.dmean, &mut s.dlog_std);
        let Params { values, grads } = &mut self.actor_params;
        self.actor.backward(values, grads, &s.x, n, &mut s.actor, &s.dmean, None);
        s.optim_value.step(&mut self.value_params);
        s.optim_actor.step(&mut self.actor_params);
        self.target_params.polyak_from(&self.value_params, c.polyak as f32);
        let mean_value = (0..n).map(|b| 0.5 * (vc[0][b] + vc[1][b]) as f64).sum::<f64>() / n as f64;
        IqlLosses { value: value_loss, actor: actor_loss as f64, mean_value, mean_advantage: mean_adv }
    }

    /// Optimiser state and buffers for [`GoalPolicy::update`].
    pub fn trainer(&self) -> IqlTrainer {
        let opt = |p: &Params<f32>| Adam::new(AdamConfig { lr: self.config.lr, ..Default::default() }, p);
        IqlTrainer {
            optim_value: opt(&self.value_params),
            optim_actor: opt(&self.actor_params),
            x: Vec::new(),
            x_next: Vec::new(),
            v: Vec::new(),
            v_next: Vec::new(),
            t: Vec::new(),
            t_next: Vec::new(),
            actor: MlpCache::default(),
            dv: Vec::new(),
            dmean: Vec::new(),
            dlog_std: Vec::new(),
            weights: Vec::new(),
        }
    }

    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goal positions `[2 x B]`:
    /// the actor's mean clipped to [-1, 1]. `cache` and `input` are reused between calls.
    pub fn act(
        &self,
        obs: &[f32],
        goals: &[f32],
        input: &mut Vec<f32>,
        cache: &mut MlpCache<f32>,
        actions: &mut [f32],
    ) {
        let n = goals.len() / 2;
        self.input(obs, goals, input);
        let mean = self.actor.forward(&self.actor_params.values, input, n, cache);
        for (a, &m) in actions.iter_mut().zip(mean) {
            *a = m.clamp(-1.0, 1.0);
        }
    }

    /// The value V(s, g) (mean of the ensemble) of states and goal positions.
    pub fn value(&self, obs: &[f32], goals: &[f32]) -> Vec<f32> {
        let n = goals.len() / 2;
        let mut x = Vec::new();
        self.input(obs, goals, &mut x);
        let v = members(&self.value, &self.value_params, &x, n, &mut Vec::new());
        (0..n).map(|b| 0.5 * (v[0][b] + v[1][b])).collect()
    }

    /// Checkpoint: value, target value and actor under `name`, settings in metadata.
    pub fn to_bytes(&self, name: &str) -> Vec<u8> {
        let mut t = Vec::new();
        for (k, m) in self.value.members.iter().enumerate() {
            t.extend(m.tensors(&self.value_params.values, &format!("{name}.value.{k}")));
            t.extend(m.tensors(&self.target_params.values, &format!("{name}.target_value.{k}")));
        }
        t.extend(self.actor.tensors(&self.actor_params.values, &format!("{name}.actor")));
        let meta = serde_json::json!({"kind": "iql", "name": name, "iql": serde_json::to_value(&self.config).unwrap(), "obs_dim": self.obs_dim, "act_dim": self.act_dim, "norm": serde_json::to_value(&self.norm).unwrap()});
        checkpoint::to_bytes(&t, &meta)
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<GoalPolicy, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some("iql")
            || meta.get("name").and_then(|k| k.as_str()) != Some(name)
        {
            return Err(bad(format!("not a {name} checkpoint (metadata kind/name differ)")));
        }
        let config: IqlConfig =
            serde_json::from_value(meta["iql"].clone()).map_err(|e| bad(format!("settings: {e}")))?;
        let norm: Standardizer =
            serde_json::from_value(meta["norm"].clone()).map_err(|e| bad(format!("standardizer: {e}")))?;
        let dim = |k: &str| meta[k].as_u64().map(|v| v as usize).ok_or_else(|| bad(format!("no {k}")));
        let (od, ad) = (dim("obs_dim")?, dim("act_dim")?);
        if norm.mean.len() != od || norm.std.len() != od {
            return Err(bad(format!("standardizer has {} entries, the state {od}", norm.mean.len())));
        }
        let mut p = GoalPolicy::new(&config, od, ad, norm, 0);
        let mut shapes = Vec::new();
        for (k, m) in p.value.members.iter().enumerate() {
            shapes.extend(m.tensor_shapes(&format!("{name}.value.{k}")));
            shapes.extend(m.tensor_shapes(&format!("{name}.target_value.{k}")));
        }
        shapes.extend(p.actor.tensor_shapes(&format!("{name}.actor")));
        let map = checkpoint::expect_tensors(tensors, &shapes)?;
        for (k, m) in p.value.members.iter().enumerate() {
            m.load_tensors(&mut p.value_params.values, &map, &format!("{name}.value.{k}"));
            m.load_tensors(&mut p.target_params.values, &map, &format!("{name}.target_value.{k}"));
        }
        p.actor.load_tensors(&mut p.actor_params.values, &map, &format!("{name}.actor"));
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1-d chain: states x in 0..10, the goal at 9; the data moves left or right at
    /// random (action -1 or +1). IQL's value orders the states by distance to the goal and
    /// the actor learns to move right everywhere, though half the data moves left.
    #[test]
    fn iql_prefers_the_actions_that_reach_the_goal() {
        let cfg = IqlConfig {
            hidden: vec![64, 64],
            steps: 1500,
            batch: 128,
            lr: 1e-3,
            expectile: 0.9,
            beta: 3.0,
            polyak: 0.05,
            ..Default::default()
        };
        let norm = Standardizer { mean: vec![4.5, 0.0], std: vec![3.0, 1.0] };
        let mut p = GoalPolicy::new(&cfg, 2, 1, norm, 3);
        let mut scratch = p.trainer();
        let mut rng = Rng::new(4);
        let mut batch = GoalBatch::default();
        for _ in 0..cfg.steps {
            batch = GoalBatch::default();
            for _ in 0..cfg.batch {
                let x = rng.below(10) as f32;
                let a = if rng.below(2) == 0 { -1.0f32 } else { 1.0 };
                let nx = (x + a).clamp(0.0, 9.0);
                let at_goal = x == 9.0;
                batch.obs.extend([x, 0.0]);
                batch.next_obs.extend([nx, 0.0]);
                batch.goals.extend([9.0, 0.0]);
                batch.actions.push(a);
                batch.rewards.push(if at_goal { 0.0 } else { -1.0 });
                batch.masks.push(if at_goal { 0.0 } else { 1.0 });
            }
            p.update(&batch, &batch, &mut scratch);
        }
        let obs: Vec<f32> = (0..9).flat_map(|x| [x as f32, 0.0]).collect();
        let goals: Vec<f32> = (0..9).flat_map(|_| [9.0f32, 0.0]).collect();
        let v = p.value(&obs, &goals);
        assert!(v.windows(2).all(|w| w[1] > w[0]), "values rise toward the goal: {v:?}");
        let mut actions = vec![0.0f32; 9];
        p.act(&obs, &goals, &mut Vec::new(), &mut MlpCache::default(), &mut actions);
        assert!(actions.iter().all(|&a| a > 0.3), "moves right: {actions:?}");
        // Checkpoints round-trip and refuse a truncated file.
        let bytes = p.to_bytes("goal_policy");
        let q = GoalPolicy::from_bytes(&bytes, "goal_policy").unwrap();
        let mut again = vec![0.0f32; 9];
        q.act(&obs, &goals, &mut Vec::new(), &mut MlpCache::default(), &mut again);
        assert_eq!(actions, again);
        assert!(GoalPolicy::from_bytes(&bytes[..bytes.len() / 2], "goal_policy").is_err());
        assert!(GoalPolicy::from_bytes(&bytes, "landmark_policy").is_err(), "the wrong stage's file is refused");
        let _ = batch;
    }
}
