//! GCIQL (`qphil train gciql`): goal-conditioned implicit Q-learning with a DDPG+BC actor, as
//! OGBench's `gciql.py` does it. A value V(s, g), a critic Q(s, g, a) (an ensemble of two with
//! a Polyak target) and an actor pi(s, g), one Adam step each per update, all three losses on
//! the parameters before the step:
//!
//!   L_V  = mean |expectile - 1(q - V < 0)| (q - V(s, g))^2,  q = min_k Q'_k(s, g, a)   ([`Gciql::value_loss`])
//!   L_Q  = mean sum_k (Q_k(s, g, a) - r - discount m V(s', g))^2                      ([`Gciql::critic_loss`])
//!   L_pi = -mean q(pi) / sg(mean |q(pi)|) - alpha mean log N(a; pi(s, g), actor_std^2),
//!          q(pi) = min_k Q_k(s, g, clip(pi(s, g), -1, 1))  (the critic held fixed)    ([`Gciql::actor_loss`])
//!
//! Value and critic goals: the state itself, its trajectory at a geometric offset, or
//! anywhere (20 / 50 / 30%); actor goals: a uniformly drawn later state of the trajectory.
//! Goals (`goal`) are positions (a state's first two entries, the default: OGBench's point
//! maze observes the position alone) or whole observations (OGBench's ant goals; at
//! evaluation the dataset's resting pose at the goal position). States
//! and goals are standardised as in `iql.rs` (raw with `standardize = false`); actions enter
//! the critic as they are. The networks start as PyTorch's do, or as flax's with
//! `init = "flax"` (OGBench's start, [`crate::nn::init`]).

use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler, Offset};
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agents::{
    goal_pose_of, no_plans, read_checkpoint, resting_pose, ActScratch, GoalActor, GoalForm, Kind, PositionAgent,
};
use crate::iql::Standardizer;
use crate::nn::activation::Activation;
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::checkpoint::{self, CheckpointError};
use crate::nn::init::{Init, FLAX_ACTOR_OUTPUT_SCALE};
use crate::nn::loss::{expectile, weighted_gaussian_nll};
use crate::nn::mlp::{Ensemble, Mlp, MlpCache, MlpConfig};
use crate::nn::Params;
use crate::run_dir::{metric, Metrics, RunDir, TrainObserver, TrainOptions};

/// The kind's name, in `qphil train gciql` and in the run folder's `agent.json`.
pub const KIND_NAME: &str = "gciql";

/// GCIQL in the registry of agent kinds.
pub const KIND: Kind = Kind {
    name: KIND_NAME,
    about: "GCIQL: goal-conditioned IQL (value, twin critic) with a DDPG+BC actor",
    stages: &["policy"],
    train: |dataset, config, opts, observer| train(dataset, &GciqlConfig::parse(config)?, opts, observer).map(|_| ()),
    print_config: |text| Ok(GciqlConfig::parse(text)?.documented()),
    load: |dir, overrides| {
        no_plans(KIND_NAME, overrides)?;
        let actor = read_checkpoint(dir, STAGE, Gciql::from_bytes)?;
        Ok(Arc::new(PositionAgent { actor, kind: KIND_NAME, dir: dir.display().to_string() }))
    },
};

/// Every setting of GCIQL (`--print-config` prints each with its comment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GciqlConfig {
    /// Hidden widths of the value, critic and actor MLPs.
    pub hidden: Vec<usize>,
    /// Activation of their hidden layers: gelu or relu.
    pub activation: Activation,
    /// Discount of the goal-reaching reward (-1 per step until the goal).
    pub discount: f64,
    /// Expectile of the value's regression toward the target critic.
    pub expectile: f64,
    /// Weight of the behaviour-cloning term of the actor loss.
    pub alpha: f64,
    /// Polyak rate of the target critic.
    pub polyak: f64,
    /// The actor's fixed standard deviation.
    pub actor_std: f64,
    /// Adam's learning rate, for all three networks.
    pub lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Updates.
    pub steps: usize,
    /// Goals: `position` (a state's first two entries) or `observation` (the whole state).
    pub goal: GoalForm,
    /// Shares of value goals that are the state itself, later on its trajectory, anywhere.
    pub value_p_cur: f64,
    pub value_p_traj: f64,
    pub value_p_random: f64,
    /// Standardise states and goals by the dataset's mean and spread (qphil's); false feeds
    /// them raw, as OGBench does.
    #[serde(skip_serializing_if = "crate::config::hide_standardize", default = "crate::config::standardize_default")]
    pub standardize: bool,
    /// How the networks start: PyTorch's uniform (qphil's default) or flax's (OGBench's).
    #[serde(skip_serializing_if = "crate::nn::init::hide_init", default)]
    pub init: Init,
}

const DOCS: &[(&str, &str)] = &[
    ("hidden", "hidden widths of the value, critic and actor MLPs"),
    ("activation", "activation of their hidden layers: gelu or relu"),
    ("discount", "discount of the goal-reaching reward (-1 per step until the goal)"),
    ("expectile", "expectile of the value's regression toward the target critic"),
    ("alpha", "weight of the behaviour-cloning term of the DDPG+BC actor loss"),
    ("polyak", "Polyak rate of the target critic"),
    ("actor_std", "the actor's fixed standard deviation"),
    ("lr", "Adam's learning rate, for all three networks"),
    ("batch", "transitions per update"),
    ("steps", "updates"),
    ("goal", "goals: position (a state's first two entries) or observation (the whole goal state, OGBench's)"),
    ("value_p_cur", "share of value goals that are the state itself"),
    ("value_p_traj", "share of value goals later on the same trajectory (geometric offset, p = 1 - discount)"),
    ("value_p_random", "share of value goals drawn from anywhere in the dataset"),
    ("standardize", "standardise states and goals by the dataset's mean and spread (false: raw, as OGBench)"),
    ("init", "how the networks start: torch (PyTorch's uniform) or flax (OGBench's: fan-average, zero biases, actor outputs x 0.01)"),
];

impl Default for GciqlConfig {
    /// OGBench's GCIQL for AntMaze at QPHIL's policy size and step budget (256 x 2, batch
    /// 256, 16,000 updates).
    fn default() -> Self {
        GciqlConfig {
            hidden: vec![256, 256],
            activation: Activation::Gelu,
            discount: 0.99,
            expectile: 0.9,
            alpha: 0.3,
            polyak: 0.005,
            actor_std: 1.0,
            lr: 3e-4,
            batch: 256,
            steps: 16000,
            goal: GoalForm::Position,
            value_p_cur: 0.2,
            value_p_traj: 0.5,
            value_p_random: 0.3,
            standardize: true,
            init: Init::Torch,
        }
    }
}

impl GciqlConfig {
    /// Reads settings (None: the defaults); missing keys keep the defaults, unknown keys and
    /// impossible values are refused.
    pub fn parse(text: Option<&str>) -> Result<GciqlConfig, String> {
        let c = match text {
            None => GciqlConfig::default(),
            Some(t) => crate::config::read_over_defaults(&GciqlConfig::default(), t)?,
        };
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if c.hidden.contains(&0) || c.batch == 0 || !positive(c.actor_std) || !positive(c.lr) || c.alpha < 0.0 {
            return Err("config: hidden widths, batch, actor_std and lr must be positive, alpha not negative".into());
        }
        if !(0.0..1.0).contains(&c.discount) || !(0.0..1.0).contains(&c.expectile) {
            return Err(format!("config: discount {} and expectile {} must be in [0, 1)", c.discount, c.expectile));
        }
        c.value_goals().check().map_err(|e| format!("config: {e}"))?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }

    /// Every setting with its one-line comment.
    pub fn documented(&self) -> String {
        crate::config::documented(&self.to_toml(), DOCS)
    }

    fn value_goals(&self) -> GoalMix {
        GoalMix {
            p_cur: self.value_p_cur,
            p_traj: self.value_p_traj,
            p_random: self.value_p_random,
            offset: Offset::Geometric { discount: self.discount },
        }
    }
}

/// The three networks and their parameters.
#[derive(Clone, Debug)]
pub struct Gciql {
    pub config: GciqlConfig,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
    /// The observation an evaluation goal stands for (`goal_dim` entries, the position first).
    pub goal_pose: Vec<f32>,
    pub norm: Standardizer,
    value: Mlp,
    value_params: Params<f32>,
    critic: Ensemble,
    critic_params: Params<f32>,
    target_params: Params<f32>,
    actor: Mlp,
    actor_params: Params<f32>,
}

/// Optimisers and buffers of [`Gciql::update`].
pub struct GciqlTrainer {
    optim_value: Adam<f32>,
    optim_critic: Adam<f32>,
    optim_actor: Adam<f32>,
    x: Vec<f32>,
    x_next: Vec<f32>,
    xa: Vec<f32>,
    v: MlpCache<f32>,
    v_next: MlpCache<f32>,
    q: Vec<MlpCache<f32>>,
    actor: MlpCache<f32>,
    targets: Vec<f32>,
    grad: Vec<f32>,
    dx: Vec<f32>,
    dmean: Vec<f32>,
    dbc: Vec<f32>,
    dlog_std: Vec<f32>,
}

/// `[(obs_dim + goal_dim + act_dim) x B]`: each column of `x` (`[(obs_dim + goal_dim) x B]`)
/// then its action.
fn with_actions(x: &[f32], actions: &[f32], act_dim: usize, out: &mut Vec<f32>) {
    let n = actions.len() / act_dim;
    let w = x.len() / n.max(1);
    out.clear();
    for b in 0..n {
        out.extend_from_slice(&x[b * w..(b + 1) * w]);
        out.extend_from_slice(&actions[b * act_dim..(b + 1) * act_dim]);
    }
}

impl Gciql {
    pub fn new(config: &GciqlConfig, obs_dim: usize, act_dim: usize, norm: Standardizer, seed: u64) -> Gciql {
        let mut rng = Rng::new(seed);
        let net = |inputs: usize, outputs: usize, layer_norm: bool| {
            let mut widths = vec![inputs];
            widths.extend(&config.hidden);
            widths.push(outputs);
            MlpConfig { widths, activation: config.activation, layer_norm }
        };
        let (mut value_params, mut critic_params, mut actor_params) = (Params::new(), Params::new(), Params::new());
        let goal_dim = config.goal.dims(obs_dim);
        let value = Mlp::new(&mut value_params, net(obs_dim + goal_dim, 1, true), &mut rng);
        let critic = Ensemble::new(&mut critic_params, net(obs_dim + goal_dim + act_dim, 1, true), 2, &mut rng);
        let actor = Mlp::new(&mut actor_params, net(obs_dim + goal_dim, act_dim, false), &mut rng);
        if config.init == Init::Flax {
            value.init_flax(&mut value_params.values, 1.0, &mut rng);
            critic.init_flax(&mut critic_params.values, 1.0, &mut rng);
            actor.init_flax(&mut actor_params.values, FLAX_ACTOR_OUTPUT_SCALE, &mut rng);
        }
        let target_params = critic_params.clone();
        Gciql {
            config: config.clone(),
            obs_dim,
            goal_dim,
            act_dim,
            goal_pose: vec![0.0; goal_dim],
            norm,
            value,
            value_params,
            critic,
            critic_params,
            target_params,
            actor,
            actor_params,
        }
    }

    /// Optimiser state and buffers for [`Gciql::update`].
    pub fn trainer(&self) -> GciqlTrainer {
        let opt = |p: &Params<f32>| Adam::new(AdamConfig { lr: self.config.lr, ..Default::default() }, p);
        GciqlTrainer {
            optim_value: opt(&self.value_params),
            optim_critic: opt(&self.critic_params),
            optim_actor: opt(&self.actor_params),
            x: Vec::new(),
            x_next: Vec::new(),
            xa: Vec::new(),
            v: MlpCache::default(),
            v_next: MlpCache::default(),
            q: Vec::new(),
            actor: MlpCache::default(),
            targets: Vec::new(),
            grad: Vec::new(),
            dx: Vec::new(),
            dmean: Vec::new(),
            dbc: Vec::new(),
            dlog_std: Vec::new(),
        }
    }

    /// L_V on the value batch: writes the value's gradients. Metrics: `value/loss`,
    /// `value/v_mean`, `value/v_max`, `value/v_min`.
    pub fn value_loss(&mut self, batch: &GoalBatch, s: &mut GciqlTrainer) -> (f64, Metrics) {
        let n = batch.len();
        self.norm.input(&batch.obs, &batch.goals, self.goal_dim, &mut s.x);
        with_actions(&s.x, &batch.actions, self.act_dim, &mut s.xa);
        let q = self.critic.forward_inference(&self.target_params.values, &s.xa, n, &mut s.q);
        s.targets.clear();
        s.targets.extend((0..n).map(|b| q[0][b].min(q[1][b])));
        self.value_params.zero_grad();
        let v = self.value.forward(&self.value_params.values, &s.x, n, &mut s.v).to_vec();
        s.grad.resize(n, 0.0);
        let loss = expectile(&v, &s.targets, self.config.expectile, None, &mut s.grad) as f64;
        let Params { values, grads } = &mut self.value_params;
        self.value.backward(values, grads, &s.x, n, &mut s.v, &s.grad, None);
        let stats = |f: fn(f64, f64) -> f64, init: f64| v.iter().map(|&x| x as f64).fold(init, f);
        let metrics = vec![
            ("value/loss", loss),
            ("value/v_mean", stats(|a, x| a + x, 0.0) / n as f64),
            ("value/v_max", stats(f64::max, f64::NEG_INFINITY)),
            ("value/v_min", stats(f64::min, f64::INFINITY)),
        ];
        (loss, metrics)
    }

    /// L_Q on the value batch, bootstrapping from the value before its step: writes the
    /// critic's gradients. Metrics: `critic/loss`, `critic/q_mean`, `critic/q_max`, `critic/q_min`.
    pub fn critic_loss(&mut self, batch: &GoalBatch, s: &mut GciqlTrainer) -> (f64, Metrics) {
        let n = batch.len();
        self.norm.input(&batch.obs, &batch.goals, self.goal_dim, &mut s.x);
        self.norm.input(&batch.next_obs, &batch.goals, self.goal_dim, &mut s.x_next);
        with_actions(&s.x, &batch.actions, self.act_dim, &mut s.xa);
        let next_v = self.value.forward_inference(&self.value_params.values, &s.x_next, n, &mut s.v_next);
        let gamma = self.config.discount as f32;
        s.targets.clear();
        s.targets.extend((0..n).map(|b| batch.rewards[b] + gamma * batch.masks[b] * next_v[b]));
        self.critic_params.zero_grad();
        let q: Vec<Vec<f32>> = self
            .critic
            .forward(&self.critic_params.values, &s.xa, n, &mut s.q)
            .into_iter()
            .map(<[f32]>::to_vec)
            .collect();
        s.grad.resize(n, 0.0);
        let mut loss = 0.0f64;
        for (k, qk) in q.iter().enumerate() {
            for b in 0..n {
                let d = qk[b] - s.targets[b];
                loss += (d * d) as f64 / n as f64;
                s.grad[b] = 2.0 * d / n as f32;
            }
            let Params { values, grads } = &mut self.critic_params;
            self.critic.backward_member(k, values, grads, &s.xa, n, &mut s.q, &s.grad);
        }
        let t = s.targets.iter().map(|&x| x as f64);
        let metrics = vec![
            ("critic/loss", loss),
            ("critic/q_mean", t.clone().sum::<f64>() / n as f64),
            ("critic/q_max", t.clone().fold(f64::NEG_INFINITY, f64::max)),
            ("critic/q_min", t.fold(f64::INFINITY, f64::min)),
        ];
        (loss, metrics)
    }

    /// L_pi (DDPG+BC) on the actor batch, the critic held fixed: writes the actor's
    /// gradients. Metrics: `actor/loss`, `actor/q_loss`, `actor/bc_loss`, `actor/q_mean`,
    /// `actor/q_abs_mean`, `actor/bc_log_prob`, `actor/mse`, `actor/std`.
    pub fn actor_loss(&mut self, batch: &GoalBatch, s: &mut GciqlTrainer) -> (f64, Metrics) {
        let (n, ad) = (batch.len(), self.act_dim);
        self.norm.input(&batch.obs, &batch.goals, self.goal_dim, &mut s.x);
        self.actor_params.zero_grad();
        let mean = self.actor.forward(&self.actor_params.values, &s.x, n, &mut s.actor).to_vec();
        let clipped: Vec<f32> = mean.iter().map(|m| m.clamp(-1.0, 1.0)).collect();
        with_actions(&s.x, &clipped, ad, &mut s.xa);
        let q: Vec<Vec<f32>> = self
            .critic
            .forward(&self.critic_params.values, &s.xa, n, &mut s.q)
            .into_iter()
            .map(<[f32]>::to_vec)
            .collect();
        let q_min: Vec<f32> = (0..n).map(|b| q[0][b].min(q[1][b])).collect();
        let q_mean = q_min.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let q_abs = q_min.iter().map(|&v| v.abs() as f64).sum::<f64>() / n as f64;
        let q_loss = -q_mean / (q_abs + 1e-6);
        // dq_loss / dQ_k(b): -1 / (n (mean |q| + 1e-6)) on the member holding the min.
        let dq = (-1.0 / (n as f64 * (q_abs + 1e-6))) as f32;
        let width = s.xa.len() / n;
        s.dmean.clear();
        s.dmean.resize(n * ad, 0.0);
        s.dx.resize(n * ad, 0.0);
        for k in 0..2 {
            s.grad.clear();
            s.grad.extend((0..n).map(|b| if (k == 0) == (q[0][b] <= q[1][b]) { dq } else { 0.0 }));
            // Only the actor's parameters learn from this loss: through the critic, the
            // gradient of its action inputs alone.
            let member = &self.critic.members[k];
            member.input_gradient(&self.critic_params.values, n, &mut s.q[k], &s.grad, width - ad..width, &mut s.dx);
            for b in 0..n {
                for d in 0..ad {
                    if mean[b * ad + d].abs() <= 1.0 {
                        s.dmean[b * ad + d] += s.dx[b * ad + d];
                    }
                }
            }
        }
        let alpha = self.config.alpha as f32;
        let log_std = vec![self.config.actor_std.ln() as f32; ad];
        let weights = vec![alpha; n];
        s.dbc.resize(n * ad, 0.0);
        s.dlog_std.resize(ad, 0.0);
        let bc_loss =
            weighted_gaussian_nll(&mean, &log_std, &batch.actions, &weights, &mut s.dbc, &mut s.dlog_std) as f64;
        for (g, &b) in s.dmean.iter_mut().zip(&s.dbc) {
            *g += b;
        }
        let Params { values, grads } = &mut self.actor_params;
        self.actor.backward(values, grads, &s.x, n, &mut s.actor, &s.dmean, None);
        let sq: f64 = mean.iter().zip(&batch.actions).map(|(&m, &a)| ((a - m) as f64).powi(2)).sum();
        let loss = q_loss + bc_loss;
        let metrics = vec![
            ("actor/loss", loss),
            ("actor/q_loss", q_loss),
            ("actor/bc_loss", bc_loss),
            ("actor/q_mean", q_mean),
            ("actor/q_abs_mean", q_abs),
            ("actor/bc_log_prob", if alpha > 0.0 { -bc_loss / alpha as f64 } else { f64::NAN }),
            ("actor/mse", sq / (n * ad) as f64),
            ("actor/std", self.config.actor_std),
        ];
        (loss, metrics)
    }

    /// One update: the three losses on the parameters before the step, then the three Adam
    /// steps and the target critic's Polyak step.
    pub fn update(&mut self, value_batch: &GoalBatch, actor_batch: &GoalBatch, s: &mut GciqlTrainer) -> Metrics {
        let (_, mut metrics) = self.value_loss(value_batch, s);
        // The critic bootstraps from the value before its step: its gradients wait.
        let (_, critic) = self.critic_loss(value_batch, s);
        let (_, actor) = self.actor_loss(actor_batch, s);
        metrics.extend(critic);
        metrics.extend(actor);
        s.optim_value.step(&mut self.value_params);
        s.optim_critic.step(&mut self.critic_params);
        s.optim_actor.step(&mut self.actor_params);
        self.target_params.polyak_from(&self.critic_params, self.config.polyak as f32);
        metrics
    }

    /// Actions `[act_dim x B]` for states and goal positions: the actor's mean clipped to
    /// [-1, 1].
    pub fn act(
        &self,
        obs: &[f32],
        goals: &[f32],
        input: &mut Vec<f32>,
        cache: &mut MlpCache<f32>,
        actions: &mut [f32],
    ) {
        let n = goals.len() / self.goal_dim;
        self.norm.input(obs, goals, self.goal_dim, input);
        let mean = self.actor.forward(&self.actor_params.values, input, n, cache);
        for (a, &m) in actions.iter_mut().zip(mean) {
            *a = m.clamp(-1.0, 1.0);
        }
    }

    /// Checkpoint: value, critic, target critic and actor tensors; settings in metadata.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut t = self.value.tensors(&self.value_params.values, "value");
        for (k, m) in self.critic.members.iter().enumerate() {
            t.extend(m.tensors(&self.critic_params.values, &format!("critic.{k}")));
            t.extend(m.tensors(&self.target_params.values, &format!("target_critic.{k}")));
        }
        t.extend(self.actor.tensors(&self.actor_params.values, "actor"));
        let mut meta = serde_json::json!({"kind": KIND_NAME, "gciql": self.config, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "norm": self.norm});
        if self.goal_dim != 2 {
            meta["goal_pose"] = serde_json::json!(self.goal_pose);
        }
        checkpoint::to_bytes(&t, &meta)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Gciql, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some(KIND_NAME) {
            return Err(bad("not a gciql checkpoint (metadata kind differs)".into()));
        }
        let config: GciqlConfig =
            serde_json::from_value(meta["gciql"].clone()).map_err(|e| bad(format!("settings: {e}")))?;
        let norm: Standardizer =
            serde_json::from_value(meta["norm"].clone()).map_err(|e| bad(format!("standardizer: {e}")))?;
        let dim = |k: &str| meta[k].as_u64().map(|v| v as usize).ok_or_else(|| bad(format!("no {k}")));
        let (od, ad) = (dim("obs_dim")?, dim("act_dim")?);
        if norm.mean.len() != od || od < 2 {
            return Err(bad(format!("standardizer of {} entries for {od}-d states", norm.mean.len())));
        }
        let pose = goal_pose_of(&meta, config.goal.dims(od)).map_err(bad)?;
        let mut g = Gciql::new(&config, od, ad, norm, 0);
        g.goal_pose = pose;
        let mut shapes = g.value.tensor_shapes("value");
        for (k, m) in g.critic.members.iter().enumerate() {
            shapes.extend(m.tensor_shapes(&format!("critic.{k}")));
            shapes.extend(m.tensor_shapes(&format!("target_critic.{k}")));
        }
        shapes.extend(g.actor.tensor_shapes("actor"));
        let map = checkpoint::expect_tensors(tensors, &shapes)?;
        g.value.load_tensors(&mut g.value_params.values, &map, "value");
        for (k, m) in g.critic.members.iter().enumerate() {
            m.load_tensors(&mut g.critic_params.values, &map, &format!("critic.{k}"));
            m.load_tensors(&mut g.target_params.values, &map, &format!("target_critic.{k}"));
        }
        g.actor.load_tensors(&mut g.actor_params.values, &map, "actor");
        Ok(g)
    }
}

/// The checkpoint's stage name.
const STAGE: &str = "policy";

/// Trains GCIQL into `opts.out` (one stage, `policy`).
pub fn train(
    dataset: &Dataset,
    config: &GciqlConfig,
    opts: &TrainOptions,
    observer: &mut (dyn TrainObserver + Send),
) -> Result<Gciql, String> {
    let dir = RunDir::open(opts, KIND_NAME, &[STAGE], dataset, &config.to_toml())?;
    let settings = serde_json::to_value(config).expect("settings serialise");
    if let Some(bytes) = dir.reuse(STAGE, &settings, |line| observer.note(STAGE, line))? {
        return Gciql::from_bytes(&bytes).map_err(|e| format!("{STAGE}.safetensors: {e}"));
    }
    let norm = Standardizer::fit_if(config.standardize, &dataset.observations, dataset.obs_dim);
    let mut agent = Gciql::new(config, dataset.obs_dim, dataset.act_dim, norm, opts.seed);
    agent.goal_pose = resting_pose(dataset)[..agent.goal_dim].to_vec();
    let sampler = GoalSampler::new(dataset, agent.goal_dim).map_err(|e| format!("gciql: {e}"))?;
    let mut trainer = agent.trainer();
    let (value_goals, actor_goals) = (config.value_goals(), GoalMix::actor_to_end());
    let mut rng = Rng::new(opts.seed ^ 0x6763_6971_6c00);
    let (mut vb, mut ab) = (GoalBatch::default(), GoalBatch::default());
    let update = |agent: &mut Gciql| {
        sampler.fill(dataset, config.batch, &value_goals, &mut rng, &mut vb);
        sampler.fill(dataset, config.batch, &actor_goals, &mut rng, &mut ab);
        agent.update(&vb, &ab, &mut trainer)
    };
    let status = |m: &Metrics| {
        format!(
            "critic loss {:.4}  actor loss {:.3}  V {:.1}",
            metric(m, "critic/loss"),
            metric(m, "actor/loss"),
            metric(m, "value/v_mean")
        )
    };
    dir.train_stage(STAGE, &settings, config.steps, &mut agent, observer, update, status, Gciql::to_bytes)?;
    Ok(agent)
}

impl GoalActor for Gciql {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn goal_pose(&self) -> &[f32] {
        &self.goal_pose
    }
    fn act(&self, obs: &[f32], goals: &[f32], scratch: &mut ActScratch, actions: &mut [f32]) {
        Gciql::act(self, obs, goals, &mut scratch.input, &mut scratch.cache, actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::flax_limit;

    fn tiny_batch() -> GoalBatch {
        GoalBatch {
            obs: vec![0.1, -0.2, 1.0, 0.5, -1.0, 0.0],
            next_obs: vec![0.2, -0.1, 1.1, 0.4, -0.9, 0.1],
            goals: vec![0.5, -0.3, 1.0, 0.0, 0.2, 0.9],
            actions: vec![0.5, -0.5, 0.2, 0.1, -1.0, 0.9],
            rewards: vec![-1.0, -1.0, 0.0],
            masks: vec![1.0, 1.0, 0.0],
        }
    }

    /// The actor's gradient through the fixed critic matches finite differences of L_pi in
    /// the actor's output (the clip inside, alpha's BC term added).
    #[test]
    fn the_actor_gradient_through_the_critic_matches_finite_differences() {
        let config = GciqlConfig { hidden: vec![8], alpha: 0.3, ..Default::default() };
        let norm = Standardizer { mean: vec![0.0; 2], std: vec![1.0; 2] };
        let mut g = Gciql::new(&config, 2, 2, norm, 5);
        let mut s = g.trainer();
        let b = tiny_batch();
        let (loss, m) = g.actor_loss(&b, &mut s);
        let names: Vec<&str> = m.iter().map(|(n, _)| *n).collect();
        assert_eq!(names[..3], ["actor/loss", "actor/q_loss", "actor/bc_loss"]);
        // L_pi as a function of the actor's output row `mean` (the denominator held fixed).
        let mut x = Vec::new();
        g.norm.input(&b.obs, &b.goals, 2, &mut x);
        let mean = g.actor.forward(&g.actor_params.values, &x, 3, &mut MlpCache::default()).to_vec();
        let q_of = |mean: &[f32]| -> Vec<f64> {
            let clipped: Vec<f32> = mean.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
            let mut xa = Vec::new();
            with_actions(&x, &clipped, 2, &mut xa);
            let mut caches = Vec::new();
            let q = g.critic.forward(&g.critic_params.values, &xa, 3, &mut caches);
            (0..3).map(|r| q[0][r].min(q[1][r]) as f64).collect()
        };
        let q0 = q_of(&mean);
        let denom = q0.iter().map(|v| v.abs()).sum::<f64>() / 3.0 + 1e-6;
        let objective = |mean: &[f32]| -> f64 {
            let q = q_of(mean).iter().sum::<f64>() / 3.0;
            let bc: f64 = (0..6)
                .map(|i| 0.5 * ((b.actions[i] - mean[i]) as f64).powi(2) + 0.5 * (2.0 * std::f64::consts::PI).ln())
                .sum::<f64>()
                / 3.0;
            -q / denom + 0.3 * bc
        };
        assert!((objective(&mean) - loss).abs() < 1e-4, "{} vs {loss}", objective(&mean));
        for i in 0..6 {
            let h = 1e-2f32;
            let (mut up, mut down) = (mean.clone(), mean.clone());
            up[i] += h;
            down[i] -= h;
            let numeric = (objective(&up) - objective(&down)) / (2.0 * h as f64);
            assert!((numeric - s.dmean[i] as f64).abs() < 2e-3, "output {i}: {numeric} vs {}", s.dmean[i]);
        }
    }

    #[test]
    fn the_value_and_critic_losses_match_their_formulas() {
        let config = GciqlConfig { hidden: vec![8], ..Default::default() };
        let norm = Standardizer { mean: vec![0.0; 2], std: vec![1.0; 2] };
        let mut g = Gciql::new(&config, 2, 2, norm, 6);
        for v in g.target_params.values.iter_mut() {
            *v *= 0.8;
        }
        let mut s = g.trainer();
        let b = tiny_batch();
        let (lv, _) = g.value_loss(&b, &mut s);
        let (lq, m) = g.critic_loss(&b, &mut s);
        let (mut x, mut xn, mut xa) = (Vec::new(), Vec::new(), Vec::new());
        g.norm.input(&b.obs, &b.goals, 2, &mut x);
        g.norm.input(&b.next_obs, &b.goals, 2, &mut xn);
        with_actions(&x, &b.actions, 2, &mut xa);
        let tq = g
            .critic
            .forward(&g.target_params.values, &xa, 3, &mut Vec::new())
            .into_iter()
            .map(<[f32]>::to_vec)
            .collect::<Vec<_>>();
        let q = g
            .critic
            .forward(&g.critic_params.values, &xa, 3, &mut Vec::new())
            .into_iter()
            .map(<[f32]>::to_vec)
            .collect::<Vec<_>>();
        let v = g.value.forward(&g.value_params.values, &x, 3, &mut MlpCache::default()).to_vec();
        let vn = g.value.forward(&g.value_params.values, &xn, 3, &mut MlpCache::default()).to_vec();
        let (mut want_v, mut want_q) = (0.0f64, 0.0f64);
        for r in 0..3 {
            let u = tq[0][r].min(tq[1][r]) as f64 - v[r] as f64;
            want_v += if u < 0.0 { 0.1 } else { 0.9 } * u * u / 3.0;
            let target = b.rewards[r] as f64 + 0.99 * b.masks[r] as f64 * vn[r] as f64;
            want_q += ((q[0][r] as f64 - target).powi(2) + (q[1][r] as f64 - target).powi(2)) / 3.0;
        }
        assert!((lv - want_v).abs() < 1e-5 * want_v.max(1.0), "{lv} vs {want_v}");
        assert!((lq - want_q).abs() < 1e-5 * want_q.max(1.0), "{lq} vs {want_q}");
        assert_eq!(m[0].0, "critic/loss");
        // A checkpoint round-trips; a truncated one is refused.
        let bytes = g.to_bytes();
        let h = Gciql::from_bytes(&bytes).unwrap();
        assert_eq!(h.to_bytes(), bytes);
        assert!(Gciql::from_bytes(&bytes[..bytes.len() / 2]).is_err());
        assert!(GciqlConfig::parse(Some("alpah = 1.0\n")).unwrap_err().contains("alpah"));
        assert!(GciqlConfig::parse(Some("alpha = 1.0\n"))
            .unwrap()
            .documented()
            .contains("# weight of the behaviour-cloning term"));
    }

    #[test]
    fn flax_start_zeroes_every_bias_and_the_target_starts_as_the_critic() {
        assert_eq!(GciqlConfig::parse(None).unwrap().init, Init::Torch, "the default stays PyTorch's");
        let flax = GciqlConfig::parse(Some("init = \"flax\"\nhidden = [8]\n")).unwrap();
        let norm = Standardizer { mean: vec![0.0; 2], std: vec![1.0; 2] };
        let g = Gciql::new(&flax, 2, 2, norm.clone(), 3);
        let t = Gciql::new(&GciqlConfig { init: Init::Torch, ..flax.clone() }, 2, 2, norm, 3);
        let biases = |m: &Mlp, p: &[f32]| -> Vec<f32> {
            m.linears().iter().flat_map(|l| p[l.offset + l.inputs * l.outputs..][..l.outputs].to_vec()).collect()
        };
        assert!(biases(&g.actor, &g.actor_params.values).iter().all(|&v| v == 0.0));
        assert!(biases(&g.value, &g.value_params.values).iter().all(|&v| v == 0.0));
        assert!(biases(&g.critic.members[1], &g.critic_params.values).iter().all(|&v| v == 0.0));
        assert!(biases(&t.actor, &t.actor_params.values).iter().any(|&v| v != 0.0));
        assert_eq!(g.critic_params.values, g.target_params.values, "the target starts as the critic");
        let out = g.actor.linears().last().unwrap();
        let limit = flax_limit(out.inputs, out.outputs, FLAX_ACTOR_OUTPUT_SCALE) as f32;
        let w = &g.actor_params.values[out.offset..out.offset + out.inputs * out.outputs];
        assert!(w.iter().all(|v| v.abs() <= limit), "the actor's outputs start small");
    }
}
