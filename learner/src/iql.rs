//! Goal-conditioned implicit Q-learning for a low-level policy pi(a | s, g), as HIQL's low
//! level does it: an action-free value V(s, g), an ensemble with a Polyak target copy, fitted
//! by expectile regression; then advantage-weighted regression (AWR) of the actor. QPHIL
//! trains two of these: the landmark policy (g is the centroid of the target landmark) and
//! the goal policy (g is a goal position). The relabelling that makes their batches lives in
//! `qphil_data::relabel` and `landmark_relabel.rs`; this file only sees batches.
//!
//! Per batch (s, a, s', g, r, m), with V' the target ensemble (K members) and m = 0 where s'
//! ends the episode of the goal:
//!   q_k  = r + discount m V'_k(s', g);  adv = r + discount m min_k V'_k(s', g) - mean_k V'_k(s, g)
//!   L_V  = sum_k mean |expectile - 1(adv < 0)| (q_k - V_k(s, g))^2           ([`GoalPolicy::value_loss`])
//!   L_pi = mean -min(exp(beta (mean_k V_k(s', g) - mean_k V_k(s, g))), awr_clip)
//!          log N(a; pi(s, g), actor_std^2)                                    ([`GoalPolicy::actor_loss`])
//! States are standardised by the dataset's mean and spread, a goal's entries like the
//! state's first `goal_dim` entries (the position for QPHIL); actions are the actor's mean
//! clipped to [-1, 1].

use qphil_data::relabel::GoalBatch;
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::config::hide;
use crate::nn::activation::Activation;
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::checkpoint::{self, CheckpointError, Tensor};
use crate::nn::init::{Init, FLAX_ACTOR_OUTPUT_SCALE};
use crate::nn::loss::{expectile, weighted_gaussian_nll};
use crate::nn::mlp::{Ensemble, Mlp, MlpCache, MlpConfig};
use crate::nn::Params;
use crate::run_dir::Metrics;

/// The settings of one goal-conditioned IQL policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IqlConfig {
    /// Hidden widths of the value and actor MLPs.
    pub hidden: Vec<usize>,
    /// Discount of the goal-reaching reward.
    pub discount: f64,
    /// Expectile of the value regression (0.5: mean regression).
    pub expectile: f64,
    /// AWR inverse temperature.
    pub beta: f64,
    /// Polyak rate of the target value.
    pub polyak: f64,
    /// Adam's learning rate, for the value and the actor.
    pub lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Updates.
    pub steps: usize,
    /// Members of the value ensemble (the target takes their min for the next state).
    #[serde(skip_serializing_if = "ensemble_is_default")]
    pub ensemble: usize,
    /// Cap on the AWR weight exp(beta adv).
    #[serde(skip_serializing_if = "awr_clip_is_default")]
    pub awr_clip: f64,
    /// The actor's standard deviation: fixed, or where a learned one starts.
    #[serde(skip_serializing_if = "actor_std_is_default")]
    pub actor_std: f64,
    /// Learn a state-independent log-std (trained with the actor), instead of fixing it.
    #[serde(skip_serializing_if = "learn_std_is_default")]
    pub learn_actor_std: bool,
    /// Activation of the value MLP's hidden layers (`gelu` or `relu`).
    #[serde(skip_serializing_if = "activation_is_default")]
    pub value_activation: Activation,
    /// Activation of the actor MLP's hidden layers (`gelu` or `relu`).
    #[serde(skip_serializing_if = "activation_is_default")]
    pub actor_activation: Activation,
    /// Standardise states and goals by the dataset's mean and spread (false: feed them raw).
    #[serde(skip_serializing_if = "standardize_is_default")]
    pub standardize: bool,
    /// How the networks start: torch (PyTorch's uniform) or flax (OGBench's fan-average
    /// uniform, zero biases, the actor's output scaled by 0.01).
    #[serde(skip_serializing_if = "crate::nn::init::hide_init")]
    pub init: Init,
}

const DEFAULT_ENSEMBLE: usize = 2;
const DEFAULT_AWR_CLIP: f64 = 100.0;
const DEFAULT_ACTIVATION: Activation = Activation::Gelu;

fn ensemble_is_default(v: &usize) -> bool {
    hide(*v == DEFAULT_ENSEMBLE)
}
fn awr_clip_is_default(v: &f64) -> bool {
    hide(*v == DEFAULT_AWR_CLIP)
}
fn actor_std_is_default(v: &f64) -> bool {
    hide(*v == 1.0)
}
fn learn_std_is_default(v: &bool) -> bool {
    hide(!*v)
}
fn activation_is_default(v: &Activation) -> bool {
    hide(*v == DEFAULT_ACTIVATION)
}
fn standardize_is_default(v: &bool) -> bool {
    hide(*v)
}

impl Default for IqlConfig {
    /// The component's own defaults: what a checkpoint's settings lacking a newer knob are
    /// read with, and the base of tests. An agent's run defaults are in its file
    /// (`agents/*.rs`: QPHIL's in `QphilConfig::default`).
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
            ensemble: DEFAULT_ENSEMBLE,
            awr_clip: DEFAULT_AWR_CLIP,
            actor_std: 1.0,
            learn_actor_std: false,
            value_activation: DEFAULT_ACTIVATION,
            actor_activation: DEFAULT_ACTIVATION,
            standardize: true,
            init: Init::Torch,
        }
    }
}

impl IqlConfig {
    /// Every knob with its one-line comment, for `--print-config`.
    pub const DOCS: &[(&str, &str)] = &[
        ("hidden", "hidden widths of the value and actor MLPs"),
        ("discount", "discount of the goal-reaching reward (-1 per step until the goal)"),
        ("expectile", "expectile of the value regression (0.5: mean regression)"),
        ("beta", "AWR inverse temperature: weight exp(beta adv)"),
        ("polyak", "Polyak rate of the target value"),
        ("lr", "Adam's learning rate, value and actor"),
        ("batch", "transitions per update"),
        ("steps", "updates"),
        ("ensemble", "members of the value ensemble (the target takes their min at the next state)"),
        ("awr_clip", "cap on the AWR weight"),
        ("actor_std", "the actor's standard deviation: fixed, or where a learned one starts"),
        ("learn_actor_std", "learn a state-independent log-std with the actor instead of fixing it"),
        ("value_activation", "activation of the value MLP's hidden layers: gelu or relu"),
        ("actor_activation", "activation of the actor MLP's hidden layers: gelu or relu"),
        ("standardize", "standardise states and goals by the dataset's mean and spread (false: raw)"),
        ("init", "how the networks start: torch (PyTorch's uniform) or flax (OGBench's: fan-average, zero biases, actor output x 0.01)"),
    ];

    /// Refuses settings no policy can be built or trained with.
    pub fn check(&self) -> Result<(), String> {
        let bad = |m: String| Err(m);
        if self.ensemble == 0 || self.batch == 0 || self.hidden.contains(&0) {
            return bad(format!("ensemble {}, batch {} and hidden widths must be positive", self.ensemble, self.batch));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.actor_std) || !positive(self.awr_clip) {
            return bad(format!("actor_std {} and awr_clip {} must be positive", self.actor_std, self.awr_clip));
        }
        if !(0.0..1.0).contains(&self.discount) || !(0.0..1.0).contains(&self.expectile) {
            return bad(format!("discount {} and expectile {} must be in [0, 1)", self.discount, self.expectile));
        }
        Ok(())
    }
}

/// Mean and spread of each state entry, for standardising.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Standardizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Standardizer {
    /// A goal-conditioned network's input `[(obs_dim + goal_dim) x B]` for states
    /// `[obs_dim x B]` and goals `[goal_dim x B]`: the standardised state, then the goal
    /// standardised like the state's first `goal_dim` entries.
    pub fn input(&self, obs: &[f32], goals: &[f32], goal_dim: usize, out: &mut Vec<f32>) {
        let (od, gd) = (self.mean.len(), goal_dim);
        let n = goals.len() / gd;
        out.resize((od + gd) * n, 0.0);
        for b in 0..n {
            let col = &mut out[b * (od + gd)..(b + 1) * (od + gd)];
            for d in 0..od {
                col[d] = (obs[b * od + d] - self.mean[d]) / self.std[d];
            }
            for d in 0..gd {
                col[od + d] = (goals[gd * b + d] - self.mean[d]) / self.std[d];
            }
        }
    }

    /// The identity: inputs fed raw.
    pub fn identity(dims: usize) -> Standardizer {
        Standardizer { mean: vec![0.0; dims], std: vec![1.0; dims] }
    }

    /// [`Standardizer::fit`] over `rows`, or the identity when `standardize` is off.
    pub fn fit_if(standardize: bool, rows: &[f32], dims: usize) -> Standardizer {
        if standardize {
            Standardizer::fit(rows, dims)
        } else {
            Standardizer::identity(dims)
        }
    }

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

/// A goal-conditioned IQL policy: value ensemble, its target, the actor (and its log-std).
#[derive(Clone, Debug)]
pub struct GoalPolicy {
    pub config: IqlConfig,
    pub obs_dim: usize,
    /// Goal entries: the first `goal_dim` entries of a state.
    pub goal_dim: usize,
    pub act_dim: usize,
    pub norm: Standardizer,
    /// The observation an evaluation goal stands for, for goals wider than the position
    /// (`goal_dim` entries, the position first; see `agents::resting_pose`).
    pub goal_pose: Vec<f32>,
    value: Ensemble,
    value_params: Params<f32>,
    target_params: Params<f32>,
    actor: Mlp,
    actor_params: Params<f32>,
    /// The actor's state-independent log-std `[act_dim]` (learned or fixed).
    log_std: Params<f32>,
}

/// Training state of one [`GoalPolicy`]: its optimisers and the buffers kept between steps.
pub struct IqlTrainer {
    optim_value: Adam<f32>,
    optim_actor: Adam<f32>,
    optim_log_std: Option<Adam<f32>>,
    x: Vec<f32>,
    x_next: Vec<f32>,
    v: Vec<MlpCache<f32>>,
    v_next: Vec<MlpCache<f32>>,
    t: Vec<MlpCache<f32>>,
    t_next: Vec<MlpCache<f32>>,
    actor: MlpCache<f32>,
    /// The online values V_k(s, g) of the value batch, before the update.
    values: Vec<Vec<f32>>,
    targets: Vec<f32>,
    adv: Vec<f32>,
    dv: Vec<f32>,
    dmean: Vec<f32>,
    dlog_std: Vec<f32>,
    weights: Vec<f32>,
}

impl IqlTrainer {
    /// The optimisers' moments as tensors `NAME.adam.NET.m` / `.v` (NET: value, actor and a
    /// learned log-std) and their step counts in that order: what a training run needs
    /// beside the policy's checkpoint to continue bit for bit.
    pub fn state_tensors(&self, name: &str) -> (Vec<Tensor>, Vec<u64>) {
        let (mut tensors, mut steps) = (Vec::new(), Vec::new());
        for (net, o) in self.optimisers() {
            let (m, v, t) = o.state();
            for (part, data) in [("m", m), ("v", v)] {
                tensors.push(Tensor {
                    name: format!("{name}.adam.{net}.{part}"),
                    shape: vec![data.len()],
                    data: data.to_vec(),
                });
            }
            steps.push(t);
        }
        (tensors, steps)
    }

    /// Continues from [`IqlTrainer::state_tensors`] (taken out of `tensors` by name).
    pub fn load_state(
        &mut self,
        tensors: &mut std::collections::BTreeMap<String, Tensor>,
        name: &str,
        steps: &[u64],
    ) -> Result<(), String> {
        let nets = self.optimisers().len();
        if steps.len() != nets {
            return Err(format!("{name}: {} optimiser step counts, expected {nets}", steps.len()));
        }
        for (k, (net, o)) in self.optimisers_mut().into_iter().enumerate() {
            let mut take = |part: &str| {
                let key = format!("{name}.adam.{net}.{part}");
                tensors.remove(&key).map(|t| t.data).ok_or_else(|| format!("optimiser state: no tensor {key}"))
            };
            let (m, v) = (take("m")?, take("v")?);
            o.set_state(m, v, steps[k]).map_err(|e| format!("{name}.adam.{net}: {e}"))?;
        }
        Ok(())
    }

    fn optimisers(&self) -> Vec<(&'static str, &Adam<f32>)> {
        let mut o = vec![("value", &self.optim_value), ("actor", &self.optim_actor)];
        o.extend(self.optim_log_std.as_ref().map(|a| ("log_std", a)));
        o
    }

    fn optimisers_mut(&mut self) -> Vec<(&'static str, &mut Adam<f32>)> {
        let mut o = vec![("value", &mut self.optim_value), ("actor", &mut self.optim_actor)];
        o.extend(self.optim_log_std.as_mut().map(|a| ("log_std", a)));
        o
    }
}

impl GoalPolicy {
    /// A fresh policy on `obs_dim`-d states, goals of the states' first `goal_dim` entries
    /// and `act_dim`-d actions.
    pub fn new(
        config: &IqlConfig,
        obs_dim: usize,
        goal_dim: usize,
        act_dim: usize,
        norm: Standardizer,
        seed: u64,
    ) -> GoalPolicy {
        assert!(goal_dim <= obs_dim, "a goal is the first entries of a state");
        let mut rng = Rng::new(seed);
        let mut widths = vec![obs_dim + goal_dim];
        widths.extend(&config.hidden);
        let mut vw = widths.clone();
        vw.push(1);
        widths.push(act_dim);
        let mut value_params = Params::new();
        let value_net = MlpConfig { widths: vw, activation: config.value_activation, layer_norm: true };
        let value = Ensemble::new(&mut value_params, value_net, config.ensemble, &mut rng);
        let mut actor_params = Params::new();
        let actor_net = MlpConfig { widths, activation: config.actor_activation, layer_norm: false };
        let actor = Mlp::new(&mut actor_params, actor_net, &mut rng);
        if config.init == Init::Flax {
            value.init_flax(&mut value_params.values, 1.0, &mut rng);
            actor.init_flax(&mut actor_params.values, FLAX_ACTOR_OUTPUT_SCALE, &mut rng);
        }
        let target_params = value_params.clone();
        let mut log_std = Params::new();
        log_std.values = vec![config.actor_std.ln() as f32; act_dim];
        log_std.grads = vec![0.0; act_dim];
        GoalPolicy {
            config: config.clone(),
            obs_dim,
            goal_dim,
            act_dim,
            norm,
            goal_pose: vec![0.0; goal_dim],
            value,
            value_params,
            target_params,
            actor,
            actor_params,
            log_std,
        }
    }

    /// Network input `[(obs_dim + goal_dim) x B]`: the standardised state, then the goal
    /// standardised like the state's first entries.
    fn input(&self, obs: &[f32], goals: &[f32], out: &mut Vec<f32>) {
        self.norm.input(obs, goals, self.goal_dim, out);
    }

    /// The value loss L_V on `batch` (module comment): writes the members' gradients into
    /// the value's gradient buffer and keeps the online values for [`GoalPolicy::actor_loss`].
    /// Metrics: `value/loss`, `value/v_mean`, `value/v_max`, `value/v_min`.
    pub fn value_loss(&mut self, batch: &GoalBatch, s: &mut IqlTrainer) -> (f64, Metrics) {
        let c = &self.config;
        let n = batch.len();
        self.input(&batch.obs, &batch.goals, &mut s.x);
        self.input(&batch.next_obs, &batch.goals, &mut s.x_next);
        let tn = self.value.outputs(&self.target_params.values, &s.x_next, n, &mut s.t_next, false);
        let tc = self.value.outputs(&self.target_params.values, &s.x, n, &mut s.t, false);
        s.values = self.value.outputs(&self.value_params.values, &s.x, n, &mut s.v, true);
        let gamma = c.discount as f32;
        s.adv.resize(n, 0.0);
        for b in 0..n {
            let next = tn.iter().map(|m| m[b]).reduce(f32::min).unwrap_or(0.0);
            s.adv[b] = batch.rewards[b] + gamma * batch.masks[b] * next - Ensemble::mean_of(&tc, b);
        }
        // Each member regresses toward its own target's bootstrap, on the side the target
        // ensemble's advantage picks.
        self.value_params.zero_grad();
        s.dv.resize(n, 0.0);
        s.targets.resize(n, 0.0);
        let mut loss = 0.0f64;
        for (k, next) in tn.iter().enumerate() {
            for b in 0..n {
                s.targets[b] = batch.rewards[b] + gamma * batch.masks[b] * next[b];
            }
            loss += expectile(&s.values[k], &s.targets, c.expectile, Some(&s.adv), &mut s.dv) as f64;
            let Params { values, grads } = &mut self.value_params;
            self.value.backward_member(k, values, grads, &s.x, n, &mut s.v, &s.dv);
        }
        let v: Vec<f64> = (0..n).map(|b| Ensemble::mean_of(&s.values, b) as f64).collect();
        let metrics = vec![
            ("value/loss", loss),
            ("value/v_mean", v.iter().sum::<f64>() / n as f64),
            ("value/v_max", v.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
            ("value/v_min", v.iter().copied().fold(f64::INFINITY, f64::min)),
        ];
        (loss, metrics)
    }

    /// The actor loss L_pi on `actor_batch` (module comment), with the online value before
    /// the update; `same` says it is the value batch of the last [`GoalPolicy::value_loss`]
    /// (whose values are reused). Writes the actor's (and a learned log-std's) gradients.
    /// Metrics: `actor/loss`, `actor/adv`, `actor/bc_log_prob`, `actor/mse`, `actor/std`.
    pub fn actor_loss(&mut self, actor_batch: &GoalBatch, same: bool, s: &mut IqlTrainer) -> (f64, Metrics) {
        let n = actor_batch.len();
        if !same {
            self.input(&actor_batch.obs, &actor_batch.goals, &mut s.x);
            self.input(&actor_batch.next_obs, &actor_batch.goals, &mut s.x_next);
            s.values = self.value.outputs(&self.value_params.values, &s.x, n, &mut s.v, false);
        }
        assert_eq!(s.values[0].len(), n, "the actor batch has the value batch's size");
        let vn = self.value.outputs(&self.value_params.values, &s.x_next, n, &mut s.v_next, false);
        s.weights.resize(n, 0.0);
        let (beta, clip) = (self.config.beta as f32, self.config.awr_clip as f32);
        let mut mean_adv = 0.0f64;
        for b in 0..n {
            let a = Ensemble::mean_of(&vn, b) - Ensemble::mean_of(&s.values, b);
            mean_adv += a as f64 / n as f64;
            s.weights[b] = (beta * a).exp().min(clip);
        }
        self.actor_params.zero_grad();
        let mean = self.actor.forward(&self.actor_params.values, &s.x, n, &mut s.actor).to_vec();
        s.dmean.resize(mean.len(), 0.0);
        s.dlog_std.resize(self.act_dim, 0.0);
        let log_std = &self.log_std.values;
        let loss =
            weighted_gaussian_nll(&mean, log_std, &actor_batch.actions, &s.weights, &mut s.dmean, &mut s.dlog_std);
        let Params { values, grads } = &mut self.actor_params;
        self.actor.backward(values, grads, &s.x, n, &mut s.actor, &s.dmean, None);
        if self.config.learn_actor_std {
            self.log_std.grads.copy_from_slice(&s.dlog_std);
        }
        // Unweighted behaviour-cloning figures, for the metrics only.
        let ad = self.act_dim;
        let (mut log_prob, mut sq) = (0.0f64, 0.0f64);
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        for b in 0..n {
            for d in 0..ad {
                let z = (actor_batch.actions[b * ad + d] - mean[b * ad + d]) as f64;
                let ls = log_std[d] as f64;
                log_prob += -0.5 * z * z * (-2.0 * ls).exp() - ls - half_log_2pi;
                sq += z * z;
            }
        }
        let metrics = vec![
            ("actor/loss", loss as f64),
            ("actor/adv", mean_adv),
            ("actor/bc_log_prob", log_prob / n as f64),
            ("actor/mse", sq / (n * ad) as f64),
            ("actor/std", log_std.iter().map(|&l| (l as f64).exp()).sum::<f64>() / ad as f64),
        ];
        (loss as f64, metrics)
    }

    /// One update: the value loss on `batch`, the actor loss on `actor_batch` (which may be
    /// the same batch; its goals are what the actor is trained toward), then both optimiser
    /// steps and the target's Polyak step. Returns both losses' metrics.
    pub fn update(&mut self, batch: &GoalBatch, actor_batch: &GoalBatch, s: &mut IqlTrainer) -> Metrics {
        let (_, mut metrics) = self.value_loss(batch, s);
        let (_, actor) = self.actor_loss(actor_batch, std::ptr::eq(batch, actor_batch), s);
        metrics.extend(actor);
        s.optim_value.step(&mut self.value_params);
        s.optim_actor.step(&mut self.actor_params);
        if let Some(o) = s.optim_log_std.as_mut() {
            o.step(&mut self.log_std);
        }
        self.target_params.polyak_from(&self.value_params, self.config.polyak as f32);
        metrics
    }

    /// Optimiser state and buffers for [`GoalPolicy::update`].
    pub fn trainer(&self) -> IqlTrainer {
        let opt = |p: &Params<f32>| Adam::new(AdamConfig { lr: self.config.lr, ..Default::default() }, p);
        IqlTrainer {
            optim_value: opt(&self.value_params),
            optim_actor: opt(&self.actor_params),
            optim_log_std: self.config.learn_actor_std.then(|| opt(&self.log_std)),
            x: Vec::new(),
            x_next: Vec::new(),
            v: Vec::new(),
            v_next: Vec::new(),
            t: Vec::new(),
            t_next: Vec::new(),
            actor: MlpCache::default(),
            values: Vec::new(),
            targets: Vec::new(),
            adv: Vec::new(),
            dv: Vec::new(),
            dmean: Vec::new(),
            dlog_std: Vec::new(),
            weights: Vec::new(),
        }
    }

    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goals `[goal_dim x B]`: the
    /// actor's mean clipped to [-1, 1]. `cache` and `input` are reused between calls.
    pub fn act(
        &self,
        obs: &[f32],
        goals: &[f32],
        input: &mut Vec<f32>,
        cache: &mut MlpCache<f32>,
        actions: &mut [f32],
    ) {
        let n = goals.len() / self.goal_dim;
        self.input(obs, goals, input);
        let mean = self.actor.forward(&self.actor_params.values, input, n, cache);
        for (a, &m) in actions.iter_mut().zip(mean) {
            *a = m.clamp(-1.0, 1.0);
        }
    }

    /// The value V(s, g) (mean of the ensemble) of states and goals.
    pub fn value(&self, obs: &[f32], goals: &[f32]) -> Vec<f32> {
        let n = goals.len() / self.goal_dim;
        let mut x = Vec::new();
        self.input(obs, goals, &mut x);
        let v = self.value.outputs(&self.value_params.values, &x, n, &mut Vec::new(), false);
        (0..n).map(|b| Ensemble::mean_of(&v, b)).collect()
    }

    /// Every network's parameters, or with `grads` their gradients from the last losses,
    /// as tensors named like the checkpoint's (`NAME.value.K`, `NAME.target_value.K`,
    /// `NAME.actor`); for the agreement check against OGBench (`agents/trace.rs`).
    pub fn named(&self, name: &str, grads: bool) -> Vec<Tensor> {
        let pick = |p: &'_ Params<f32>| if grads { p.grads.clone() } else { p.values.clone() };
        let (value, target, actor) = (pick(&self.value_params), pick(&self.target_params), pick(&self.actor_params));
        let mut t = Vec::new();
        for (k, m) in self.value.members.iter().enumerate() {
            t.extend(m.tensors(&value, &format!("{name}.value.{k}")));
            if !grads {
                t.extend(m.tensors(&target, &format!("{name}.target_value.{k}")));
            }
        }
        t.extend(self.actor.tensors(&actor, &format!("{name}.actor")));
        t
    }

    /// Checkpoint: value, target value and actor (and a learned log-std) under `name`,
    /// settings in metadata (the goal width only when it is not QPHIL's 2).
    pub fn to_bytes(&self, name: &str) -> Vec<u8> {
        let mut t = Vec::new();
        for (k, m) in self.value.members.iter().enumerate() {
            t.extend(m.tensors(&self.value_params.values, &format!("{name}.value.{k}")));
            t.extend(m.tensors(&self.target_params.values, &format!("{name}.target_value.{k}")));
        }
        t.extend(self.actor.tensors(&self.actor_params.values, &format!("{name}.actor")));
        if self.config.learn_actor_std {
            t.push(Tensor {
                name: format!("{name}.actor.log_std"),
                shape: vec![self.act_dim],
                data: self.log_std.values.clone(),
            });
        }
        let mut meta = serde_json::json!({"kind": "iql", "name": name, "iql": serde_json::to_value(&self.config).unwrap(), "obs_dim": self.obs_dim, "act_dim": self.act_dim, "norm": serde_json::to_value(&self.norm).unwrap()});
        if self.goal_dim != 2 {
            meta["goal_dim"] = self.goal_dim.into();
            meta["goal_pose"] = serde_json::json!(self.goal_pose);
        }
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
        config.check().map_err(|e| bad(format!("settings: {e}")))?;
        let norm: Standardizer =
            serde_json::from_value(meta["norm"].clone()).map_err(|e| bad(format!("standardizer: {e}")))?;
        let dim = |k: &str| meta[k].as_u64().map(|v| v as usize).ok_or_else(|| bad(format!("no {k}")));
        let (od, ad) = (dim("obs_dim")?, dim("act_dim")?);
        let gd = if meta.get("goal_dim").is_some() { dim("goal_dim")? } else { 2 };
        if norm.mean.len() != od || norm.std.len() != od {
            return Err(bad(format!("standardizer has {} entries, the state {od}", norm.mean.len())));
        }
        if gd == 0 || gd > od {
            return Err(bad(format!("goal width {gd} for {od}-d states")));
        }
        let mut p = GoalPolicy::new(&config, od, gd, ad, norm, 0);
        if meta.get("goal_pose").is_some() {
            p.goal_pose = crate::agents::goal_pose_of(&meta, gd).map_err(bad)?;
        }
        let mut shapes = Vec::new();
        for (k, m) in p.value.members.iter().enumerate() {
            shapes.extend(m.tensor_shapes(&format!("{name}.value.{k}")));
            shapes.extend(m.tensor_shapes(&format!("{name}.target_value.{k}")));
        }
        shapes.extend(p.actor.tensor_shapes(&format!("{name}.actor")));
        let log_std = format!("{name}.actor.log_std");
        if config.learn_actor_std {
            shapes.push((log_std.clone(), vec![ad]));
        }
        let map = checkpoint::expect_tensors(tensors, &shapes)?;
        for (k, m) in p.value.members.iter().enumerate() {
            m.load_tensors(&mut p.value_params.values, &map, &format!("{name}.value.{k}"));
            m.load_tensors(&mut p.target_params.values, &map, &format!("{name}.target_value.{k}"));
        }
        p.actor.load_tensors(&mut p.actor_params.values, &map, &format!("{name}.actor"));
        if let Some(t) = map.get(&log_std) {
            p.log_std.values.copy_from_slice(&t.data);
        }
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
        let mut p = GoalPolicy::new(&cfg, 2, 2, 1, norm, 3);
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

    /// A 3-row batch on 3-d states with 1-d goals (the first entry), for hand checks.
    fn tiny_batch() -> GoalBatch {
        GoalBatch {
            obs: vec![0.1, -0.2, 0.3, 1.0, 0.5, -0.5, -1.0, 0.0, 0.2],
            next_obs: vec![0.2, -0.1, 0.3, 1.1, 0.4, -0.5, -0.9, 0.1, 0.2],
            goals: vec![0.5, -0.3, 1.0],
            actions: vec![0.5, -0.5, 0.2, 0.1, -1.0, 0.9],
            rewards: vec![-1.0, -1.0, 0.0],
            masks: vec![1.0, 1.0, 0.0],
        }
    }

    #[test]
    fn losses_match_their_formulas_on_a_tiny_batch() {
        let cfg = IqlConfig {
            hidden: vec![8],
            ensemble: 3,
            expectile: 0.8,
            beta: 2.0,
            awr_clip: 1.5,
            actor_std: 0.5,
            ..Default::default()
        };
        let norm = Standardizer { mean: vec![0.0, 0.1, 0.0], std: vec![1.0, 2.0, 0.5] };
        let mut p = GoalPolicy::new(&cfg, 3, 1, 2, norm, 9);
        // Move the target away from the online value, as training would.
        for v in p.target_params.values.iter_mut() {
            *v *= 0.9;
        }
        let mut s = p.trainer();
        let b = tiny_batch();
        let (loss, m) = p.value_loss(&b, &mut s);
        let (mut x, mut xn) = (Vec::new(), Vec::new());
        p.input(&b.obs, &b.goals, &mut x);
        p.input(&b.next_obs, &b.goals, &mut xn);
        let value = p.value.clone();
        let out = |params: &Params<f32>, x: &[f32]| value.outputs(&params.values, x, 3, &mut Vec::new(), true);
        let (tn, tc, vc) = (out(&p.target_params, &xn), out(&p.target_params, &x), out(&p.value_params, &x));
        let mut want = 0.0f64;
        for k in 0..3 {
            for r in 0..3 {
                let next_min = (0..3).map(|j| tn[j][r]).fold(f32::INFINITY, f32::min) as f64;
                let mean_cur = (0..3).map(|j| tc[j][r] as f64).sum::<f64>() / 3.0;
                let adv = b.rewards[r] as f64 + 0.99 * b.masks[r] as f64 * next_min - mean_cur;
                let u = b.rewards[r] as f64 + 0.99 * b.masks[r] as f64 * tn[k][r] as f64 - vc[k][r] as f64;
                let w = if adv < 0.0 { 0.2 } else { 0.8 };
                want += w * u * u / 3.0;
            }
        }
        assert!((loss - want).abs() < 1e-5 * want.max(1.0), "value loss {loss} vs {want}");
        let names: Vec<&str> = m.iter().map(|(n, _)| *n).collect();
        assert_eq!(names, ["value/loss", "value/v_mean", "value/v_max", "value/v_min"]);
        let v_mean = (0..3).map(|r| (0..3).map(|k| vc[k][r] as f64).sum::<f64>() / 3.0).sum::<f64>() / 3.0;
        assert!((m[1].1 - v_mean).abs() < 1e-5 && m[2].1 >= m[1].1 && m[3].1 <= m[1].1);

        let (loss, m) = p.actor_loss(&b, true, &mut s);
        let vn = out(&p.value_params, &xn);
        let mean = p.actor.forward(&p.actor_params.values, &x, 3, &mut MlpCache::default()).to_vec();
        let (mut want, mut adv_sum) = (0.0f64, 0.0f64);
        let log_2pi = (2.0 * std::f64::consts::PI).ln();
        for r in 0..3 {
            let a = (0..3).map(|k| (vn[k][r] - vc[k][r]) as f64).sum::<f64>() / 3.0;
            adv_sum += a;
            let w = (2.0 * a).exp().min(1.5);
            let log_p: f64 = (0..2)
                .map(|d| {
                    let z = (b.actions[2 * r + d] - mean[2 * r + d]) as f64;
                    -0.5 * z * z / 0.25 - 0.5f64.ln() - 0.5 * log_2pi
                })
                .sum();
            want -= w * log_p / 3.0;
        }
        assert!((loss - want).abs() < 1e-4 * want.abs().max(1.0), "actor loss {loss} vs {want}");
        let names: Vec<&str> = m.iter().map(|(n, _)| *n).collect();
        assert_eq!(names, ["actor/loss", "actor/adv", "actor/bc_log_prob", "actor/mse", "actor/std"]);
        assert!((m[1].1 - adv_sum / 3.0).abs() < 1e-5, "{} vs {}", m[1].1, adv_sum / 3.0);
        assert!((m[4].1 - 0.5).abs() < 1e-6, "fixed std");
    }

    #[test]
    fn a_learned_std_trains_and_round_trips_with_a_wider_goal() {
        let cfg = IqlConfig {
            hidden: vec![8],
            learn_actor_std: true,
            value_activation: Activation::Relu,
            ..Default::default()
        };
        let norm = Standardizer { mean: vec![0.0; 3], std: vec![1.0; 3] };
        let mut p = GoalPolicy::new(&cfg, 3, 1, 2, norm, 1);
        let mut s = p.trainer();
        let b = tiny_batch();
        for _ in 0..20 {
            p.update(&b, &b, &mut s);
        }
        assert!(p.log_std.values.iter().all(|&l| l != 0.0), "the log-std moved: {:?}", p.log_std.values);
        let bytes = p.to_bytes("goal_policy");
        let q = GoalPolicy::from_bytes(&bytes, "goal_policy").unwrap();
        assert_eq!((q.goal_dim, q.log_std.values.clone(), q.config.clone()), (1, p.log_std.values.clone(), cfg));
        assert_eq!(q.value(&b.obs, &b.goals), p.value(&b.obs, &b.goals));
        // The settings QPHIL's checkpoints were written with serialise as they did.
        let keys: Vec<String> =
            serde_json::to_value(IqlConfig::default()).unwrap().as_object().unwrap().keys().cloned().collect();
        assert_eq!(keys, ["batch", "beta", "discount", "expectile", "hidden", "lr", "polyak", "steps"]);
        assert!(crate::config::with_every_key(|| serde_json::to_value(IqlConfig::default()).unwrap())
            .get("awr_clip")
            .is_some());
    }
}
