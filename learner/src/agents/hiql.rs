//! HIQL (`qphil train hiql`): hierarchical implicit Q-learning, as OGBench's `hiql.py` does it.
//! One action-free value V(s, g) (an ensemble with a Polyak target), a high-level actor that
//! proposes a subgoal `subgoal_steps` ahead and a low-level actor that acts toward it, all
//! three losses on the parameters before the update and one Adam step on each network:
//!
//!   z(s, g)   = sqrt(rep_dim) phi([s; g]) / |phi([s; g])|     (the goal representation)
//!   L_V  = sum_k mean |expectile - 1(adv < 0)| (r + discount m V'_k(s', g) - V_k(s, g))^2,
//!          adv = r + discount m min_k V'_k(s', g) - mean_k V'_k(s, g)          ([`Hiql::value_loss`])
//!   L_lo = mean -min(exp(low_alpha (V(s', w) - V(s, w))), awr_clip) log N(a; pi_lo(s, z(s, w)), std^2)
//!                                                                               ([`Hiql::low_actor_loss`])
//!   L_hi = mean -min(exp(high_alpha (V(s_k, g) - V(s, g))), awr_clip) log N(z(s, s_k); pi_hi(s, g), std^2)
//!                                                                               ([`Hiql::high_actor_loss`])
//!
//! with V(s, g) = mean_k V_k(s, z(s, g)), w = s_k = the state `subgoal_steps` ahead (clamped
//! to the trajectory's end; for the high actor, clamped to its goal). As in OGBench, the
//! representation phi is one network shared by the value, its target and both actors, and
//! learns through the value loss alone (the low actor's gradient reaches it only with
//! `low_actor_rep_grad`); the target value is a Polyak copy of the value's MLPs only.
//!
//! Without representation (`use_rep = false`, the QPHIL paper's "HIQL w/o repr") z(s, g) is
//! the goal itself: V(s, g) on [s; g], the high actor predicts the subgoal's goal entries and
//! the low actor takes them.
//!
//! Goals (`goal`): the position (`position`, the default) or the whole observation
//! (`observation`, OGBench's choice for the ant). On the point mass the position is what
//! OGBench's point maze observes; qphil's point mass also observes its velocity, and a goal
//! observation at rest is far from the goals the data gives (pointmaze-medium, seed 0:
//! 76.6% with position goals, 3.3% with observation goals). Value goals: the state itself, its trajectory at a geometric
//! offset, or anywhere (20 / 50 / 30%); high-actor goals: a uniformly drawn later state of the
//! trajectory (OGBench's `actor_p_trajgoal = 1`). An evaluation goal observation is the
//! dataset's resting pose at the goal position ([`crate::agents::resting_pose`]).
//!
//! By default the networks see raw states and goals and start from flax's initialisation, as
//! OGBench's do: with PyTorch's init (`init = "torch"`, what qphil used before) the same data
//! and budget gave 0-0.4% on antmaze-medium-navigate against 27.6% (RESULTS.md, 2026-12-23).
//! `standardize = true` standardises states and goals by the dataset's mean and spread (a goal
//! like the state's first entries) before every network; the identity standardiser gives
//! OGBench's networks exactly (the agreement check in `benches/ogbench_agreement.py` uses it).
//! Acting: z = normalise(pi_hi(s, g)) (its mean), a = clip(pi_lo(s, z), -1, 1), every step.

use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalMix, GoalSampler, Offset};
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agents::{no_plans, read_checkpoint, resting_pose, ActScratch, GoalActor, GoalForm, Kind, PositionAgent};
use crate::iql::Standardizer;
use crate::nn::activation::Activation;
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::checkpoint::{self, CheckpointError, Tensor};
use crate::nn::init::{Init, FLAX_ACTOR_OUTPUT_SCALE};
use crate::nn::loss::{expectile, l2_normalize, l2_normalize_backward, weighted_gaussian_nll};
use crate::nn::mlp::{Ensemble, Mlp, MlpCache, MlpConfig};
use crate::nn::Params;
use crate::run_dir::{metric, Metrics, RunDir, TrainObserver, TrainOptions};

/// The kind's name, in `qphil train hiql` and in the run folder's `agent.json`.
pub const KIND_NAME: &str = "hiql";

/// HIQL in the registry of agent kinds.
pub const KIND: Kind = Kind {
    name: KIND_NAME,
    about: "HIQL: hierarchical IQL (value, subgoal actor, low-level actor; use_rep = false: w/o repr)",
    stages: &[STAGE],
    train: |dataset, config, opts, observer| train(dataset, &HiqlConfig::parse(config)?, opts, observer).map(|_| ()),
    print_config: |text| Ok(HiqlConfig::parse(text)?.documented()),
    load: |dir, overrides| {
        no_plans(KIND_NAME, overrides)?;
        let actor = read_checkpoint(dir, STAGE, Hiql::from_bytes)?;
        Ok(Arc::new(PositionAgent { actor, kind: KIND_NAME, dir: dir.display().to_string() }))
    },
};

/// The checkpoint's name.
const STAGE: &str = "policy";

/// Every setting of HIQL (`--print-config` prints each with its comment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HiqlConfig {
    /// Hidden widths of the value MLPs and of the goal representation's.
    pub value_hidden: Vec<usize>,
    /// Hidden widths of the high- and low-level actors.
    pub actor_hidden: Vec<usize>,
    /// Activation of every hidden layer: gelu or relu.
    pub activation: Activation,
    /// LayerNorm after each hidden layer of the value and representation MLPs.
    pub layer_norm: bool,
    /// Discount of the goal-reaching reward (-1 per step until the goal).
    pub discount: f64,
    /// Expectile of the value regression.
    pub expectile: f64,
    /// AWR inverse temperature of the low-level actor.
    pub low_alpha: f64,
    /// AWR inverse temperature of the high-level actor.
    pub high_alpha: f64,
    /// Cap on the AWR weights.
    pub awr_clip: f64,
    /// Steps ahead of a subgoal.
    pub subgoal_steps: usize,
    /// Learn the goal representation (false: HIQL w/o repr, subgoals are raw goals).
    pub use_rep: bool,
    /// Width of the goal representation.
    pub rep_dim: usize,
    /// Let the low actor's gradient train the representation too.
    pub low_actor_rep_grad: bool,
    /// Goals: `position` (a state's first two entries) or `observation` (the whole state).
    pub goal: GoalForm,
    /// The actors' fixed standard deviation.
    pub actor_std: f64,
    /// Polyak rate of the target value.
    pub polyak: f64,
    /// Adam's learning rate, every network.
    pub lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Updates.
    pub steps: usize,
    /// Shares of value goals that are the state itself, later on its trajectory, anywhere.
    pub value_p_cur: f64,
    pub value_p_traj: f64,
    pub value_p_random: f64,
    /// Standardise states and goals by the dataset's mean and spread; false (the default)
    /// feeds them raw, as OGBench does. Settings saved before the knob existed were
    /// standardised, so a missing key reads as true and true is the value left unwritten.
    #[serde(skip_serializing_if = "crate::config::hide_standardize", default = "crate::config::standardize_default")]
    pub standardize: bool,
    /// How the networks start: flax (the default: OGBench's fan-average uniform, zero biases,
    /// actor outputs scaled by 0.01) or torch (PyTorch's uniform, what runs before the knob
    /// used: a missing key reads as torch, and torch is the value left unwritten).
    #[serde(skip_serializing_if = "crate::nn::init::hide_init", default)]
    pub init: Init,
}

const DOCS: &[(&str, &str)] = &[
    ("value_hidden", "hidden widths of the value MLPs and of the goal representation's"),
    ("actor_hidden", "hidden widths of the high- and low-level actors"),
    ("activation", "activation of every hidden layer: gelu or relu"),
    ("layer_norm", "LayerNorm after each hidden layer of the value and representation MLPs"),
    ("discount", "discount of the goal-reaching reward (-1 per step until the goal)"),
    ("expectile", "expectile of the value regression"),
    ("low_alpha", "AWR inverse temperature of the low-level actor"),
    ("high_alpha", "AWR inverse temperature of the high-level actor"),
    ("awr_clip", "cap on the AWR weights"),
    ("subgoal_steps", "steps ahead of a subgoal"),
    ("use_rep", "learn the goal representation (false: HIQL w/o repr, subgoals are raw goals)"),
    ("rep_dim", "width of the goal representation"),
    ("low_actor_rep_grad", "let the low actor's gradient train the representation too"),
    ("goal", "goals: position (a state's first two entries) or observation (the whole goal state, OGBench's)"),
    ("actor_std", "the actors' fixed standard deviation"),
    ("polyak", "Polyak rate of the target value"),
    ("lr", "Adam's learning rate, every network"),
    ("batch", "transitions per update"),
    ("steps", "updates"),
    ("value_p_cur", "share of value goals that are the state itself"),
    ("value_p_traj", "share of value goals later on the same trajectory (geometric offset, p = 1 - discount)"),
    ("value_p_random", "share of value goals drawn from anywhere in the dataset"),
    ("standardize", "standardise states and goals by the dataset's mean and spread (false: raw, as OGBench)"),
    ("init", "how the networks start: flax (OGBench's: fan-average, zero biases, actor outputs x 0.01) or torch (PyTorch's uniform)"),
];

impl Default for HiqlConfig {
    /// OGBench's HIQL for AntMaze (expectile 0.7, alphas 3, subgoals 25 steps ahead, a
    /// 10-d representation, fixed std 1, lr 3e-4, raw inputs, flax's initialisation) at
    /// QPHIL's policy size and step budget (256 x 2, batch 256, 16,000 updates).
    fn default() -> Self {
        HiqlConfig {
            value_hidden: vec![256, 256],
            actor_hidden: vec![256, 256],
            activation: Activation::Gelu,
            layer_norm: true,
            discount: 0.99,
            expectile: 0.7,
            low_alpha: 3.0,
            high_alpha: 3.0,
            awr_clip: 100.0,
            subgoal_steps: 25,
            use_rep: true,
            rep_dim: 10,
            low_actor_rep_grad: false,
            goal: GoalForm::Position,
            actor_std: 1.0,
            polyak: 0.005,
            lr: 3e-4,
            batch: 256,
            steps: 16000,
            value_p_cur: 0.2,
            value_p_traj: 0.5,
            value_p_random: 0.3,
            standardize: false,
            init: Init::Flax,
        }
    }
}

impl HiqlConfig {
    /// Reads settings (None: the defaults); missing keys keep the defaults, unknown keys and
    /// impossible values are refused.
    pub fn parse(text: Option<&str>) -> Result<HiqlConfig, String> {
        let c: HiqlConfig = match text {
            None => HiqlConfig::default(),
            Some(t) => crate::config::read_over_defaults(&HiqlConfig::default(), t)?,
        };
        c.check().map_err(|e| format!("config: {e}"))?;
        Ok(c)
    }

    fn check(&self) -> Result<(), String> {
        if self.value_hidden.is_empty() || self.value_hidden.contains(&0) || self.actor_hidden.contains(&0) {
            return Err("value_hidden needs at least one layer; hidden widths must be positive".into());
        }
        if self.batch == 0 || self.subgoal_steps == 0 || self.rep_dim == 0 {
            return Err("batch, subgoal_steps and rep_dim must be positive".into());
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.actor_std) || !positive(self.awr_clip) || !positive(self.lr) {
            return Err("actor_std, awr_clip and lr must be positive".into());
        }
        if !(0.0..1.0).contains(&self.discount) || !(0.0..1.0).contains(&self.expectile) {
            return Err(format!("discount {} and expectile {} must be in [0, 1)", self.discount, self.expectile));
        }
        if !(0.0..=1.0).contains(&self.polyak) {
            return Err(format!("polyak {} must be in [0, 1]", self.polyak));
        }
        self.value_goals().check()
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

/// One HIQL batch, column-major like [`qphil_data::relabel::GoalBatch`]: per transition
/// (s, a, s'), its value goal (with reward and mask), its low-level subgoal w, its high-level
/// goal and the high level's target state s_k. Goals are `goal_dim` wide; `high_targets`
/// are whole states.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HiqlBatch {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub value_goals: Vec<f32>,
    pub rewards: Vec<f32>,
    pub masks: Vec<f32>,
    pub low_goals: Vec<f32>,
    pub high_goals: Vec<f32>,
    pub high_targets: Vec<f32>,
}

impl HiqlBatch {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// `n` transitions drawn as OGBench's `HGCDataset` draws them (module comment). Per row:
    /// the transition, its value goal, its high-level goal (uniform to the trajectory's end).
    pub fn fill(&mut self, dataset: &Dataset, sampler: &GoalSampler, c: &HiqlConfig, n: usize, rng: &mut Rng) {
        for v in [
            &mut self.obs,
            &mut self.next_obs,
            &mut self.actions,
            &mut self.value_goals,
            &mut self.rewards,
            &mut self.masks,
            &mut self.low_goals,
            &mut self.high_goals,
            &mut self.high_targets,
        ] {
            v.clear();
        }
        let (value_goals, high_goals) = (c.value_goals(), GoalMix::actor_to_end());
        let ad = dataset.act_dim;
        for _ in 0..n {
            let t = sampler.transition_row(rng);
            let g = sampler.goal_row(t, dataset.len(), &value_goals, rng);
            let h = sampler.goal_row(t, dataset.len(), &high_goals, rng);
            self.obs.extend_from_slice(dataset.observation(t));
            self.next_obs.extend_from_slice(dataset.observation(t + 1));
            self.actions.extend_from_slice(&dataset.actions[t * ad..(t + 1) * ad]);
            self.value_goals.extend_from_slice(sampler.goal_of(dataset, g));
            self.rewards.push(if g == t { 0.0 } else { -1.0 });
            self.masks.push(if g == t { 0.0 } else { 1.0 });
            self.low_goals.extend_from_slice(sampler.goal_of(dataset, sampler.subgoal_row(t, c.subgoal_steps)));
            self.high_goals.extend_from_slice(sampler.goal_of(dataset, h));
            self.high_targets.extend_from_slice(dataset.observation((t + c.subgoal_steps).min(h)));
        }
    }
}

/// The HIQL agent: representation, value ensemble and its target, the two actors.
#[derive(Clone, Debug)]
pub struct Hiql {
    pub config: HiqlConfig,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
    pub norm: Standardizer,
    /// The observation an evaluation goal stands for (its first two entries replaced by the
    /// goal position); `goal_dim` entries.
    pub goal_pose: Vec<f32>,
    rep: Option<Mlp>,
    rep_params: Params<f32>,
    value: Ensemble,
    value_params: Params<f32>,
    target_params: Params<f32>,
    low: Mlp,
    low_params: Params<f32>,
    high: Mlp,
    high_params: Params<f32>,
}

/// The goal representation's forward pass on one input, kept for its backward.
#[derive(Default)]
pub struct RepPass {
    /// The network's input [s; g], standardised.
    x: Vec<f32>,
    cache: MlpCache<f32>,
    /// Its raw output, before the length normalisation.
    raw: Vec<f32>,
    /// z: the normalised representation (or the goal itself without representation).
    z: Vec<f32>,
}

/// Training state: one Adam per network and the buffers kept between updates.
pub struct HiqlTrainer {
    optim_rep: Adam<f32>,
    optim_value: Adam<f32>,
    optim_low: Adam<f32>,
    optim_high: Adam<f32>,
    s: Vec<f32>,
    s_next: Vec<f32>,
    s_target: Vec<f32>,
    g_value: Vec<f32>,
    g_low: Vec<f32>,
    g_high: Vec<f32>,
    g_target: Vec<f32>,
    rep_value: RepPass,
    rep_value_next: RepPass,
    rep_low: RepPass,
    rep_low_next: RepPass,
    rep_high: RepPass,
    rep_high_target: RepPass,
    rep_target: RepPass,
    x: Vec<f32>,
    x_next: Vec<f32>,
    v: Vec<MlpCache<f32>>,
    t: Vec<MlpCache<f32>>,
    /// The actor pass of [`Hiql::awr_actor`]: the low actor's, and the high actor's (a shape
    /// of its own, so that neither reallocates the other's buffers every update).
    actor: MlpCache<f32>,
    high_actor: MlpCache<f32>,
    dv: Vec<f32>,
    dx: Vec<f32>,
    dz: Vec<f32>,
    targets: Vec<f32>,
    adv: Vec<f32>,
    weights: Vec<f32>,
    dmean: Vec<f32>,
    dlog_std: Vec<f32>,
}

/// `[a; b]` per column: `a` `[ad x n]`, `b` `[bd x n]` into `out` `[(ad + bd) x n]`.
fn concat(a: &[f32], ad: usize, b: &[f32], bd: usize, out: &mut Vec<f32>) {
    let n = a.len() / ad;
    out.resize((ad + bd) * n, 0.0);
    for (i, col) in out.chunks_exact_mut(ad + bd).enumerate() {
        col[..ad].copy_from_slice(&a[i * ad..(i + 1) * ad]);
        col[ad..].copy_from_slice(&b[i * bd..(i + 1) * bd]);
    }
}

/// Rows of `dims` entries standardised like a state's first `dims` entries.
fn standardise(norm: &Standardizer, rows: &[f32], dims: usize, out: &mut Vec<f32>) {
    out.resize(rows.len(), 0.0);
    for (o, r) in out.chunks_exact_mut(dims).zip(rows.chunks_exact(dims)) {
        for d in 0..dims {
            o[d] = (r[d] - norm.mean[d]) / norm.std[d];
        }
    }
}

impl Hiql {
    /// A fresh agent on `obs_dim`-d states, `goal_dim`-d goals (a state's first entries),
    /// `act_dim`-d actions.
    pub fn new(
        config: &HiqlConfig,
        dims: (usize, usize, usize),
        norm: Standardizer,
        goal_pose: Vec<f32>,
        seed: u64,
    ) -> Hiql {
        let (obs_dim, goal_dim, act_dim) = dims;
        assert!(goal_dim <= obs_dim && goal_pose.len() == goal_dim, "a goal is the first entries of a state");
        let c = config;
        let mut rng = Rng::new(seed);
        let z_dim = if c.use_rep { c.rep_dim } else { goal_dim };
        let widths = |input: usize, hidden: &[usize], output: usize| {
            let mut w = vec![input];
            w.extend(hidden);
            w.push(output);
            w
        };
        let mut rep_params = Params::new();
        let rep = c.use_rep.then(|| {
            let net = MlpConfig {
                widths: widths(obs_dim + goal_dim, &c.value_hidden, c.rep_dim),
                activation: c.activation,
                layer_norm: c.layer_norm,
            };
            Mlp::new(&mut rep_params, net, &mut rng)
        });
        let mut value_params = Params::new();
        let net = MlpConfig {
            widths: widths(obs_dim + z_dim, &c.value_hidden, 1),
            activation: c.activation,
            layer_norm: c.layer_norm,
        };
        let value = Ensemble::new(&mut value_params, net, 2, &mut rng);
        let actor = |input: usize, output: usize, params: &mut Params<f32>, rng: &mut Rng| {
            let net = MlpConfig {
                widths: widths(input, &c.actor_hidden, output),
                activation: c.activation,
                layer_norm: false,
            };
            Mlp::new(params, net, rng)
        };
        let (mut low_params, mut high_params) = (Params::new(), Params::new());
        let low = actor(obs_dim + z_dim, act_dim, &mut low_params, &mut rng);
        let high = actor(obs_dim + goal_dim, z_dim, &mut high_params, &mut rng);
        if c.init == Init::Flax {
            if let Some(rep) = &rep {
                rep.init_flax(&mut rep_params.values, 1.0, &mut rng);
            }
            value.init_flax(&mut value_params.values, 1.0, &mut rng);
            low.init_flax(&mut low_params.values, FLAX_ACTOR_OUTPUT_SCALE, &mut rng);
            high.init_flax(&mut high_params.values, FLAX_ACTOR_OUTPUT_SCALE, &mut rng);
        }
        let target_params = value_params.clone();
        Hiql {
            config: c.clone(),
            obs_dim,
            goal_dim,
            act_dim,
            norm,
            goal_pose,
            rep,
            rep_params,
            value,
            value_params,
            target_params,
            low,
            low_params,
            high,
            high_params,
        }
    }

    fn z_dim(&self) -> usize {
        if self.config.use_rep {
            self.config.rep_dim
        } else {
            self.goal_dim
        }
    }

    /// z(s, g) for standardised states `s` and goals `g` into `pass` (its cache kept for
    /// [`Hiql::rep_backward`]); the goal itself without representation.
    fn rep_forward(&self, s: &[f32], g: &[f32], pass: &mut RepPass, train: bool) {
        let (od, gd) = (self.obs_dim, self.goal_dim);
        let Some(rep) = &self.rep else {
            pass.z.clear();
            pass.z.extend_from_slice(g);
            return;
        };
        let n = s.len() / od;
        concat(s, od, g, gd, &mut pass.x);
        pass.raw.clear();
        let values = &self.rep_params.values;
        let raw = match train {
            true => rep.forward(values, &pass.x, n, &mut pass.cache),
            false => rep.forward_inference(values, &pass.x, n, &mut pass.cache),
        };
        pass.raw.extend_from_slice(raw);
        pass.z.resize(pass.raw.len(), 0.0);
        let d = self.config.rep_dim;
        l2_normalize(&pass.raw, d, (d as f64).sqrt(), &mut pass.z);
    }

    /// Accumulates the representation's gradients for dL/dz `dz` of the pass `pass`.
    fn rep_backward(&mut self, pass: &mut RepPass, dz: &[f32], draw: &mut Vec<f32>) {
        let Some(rep) = &self.rep else { return };
        let d = self.config.rep_dim;
        let n = pass.raw.len() / d;
        draw.resize(dz.len(), 0.0);
        l2_normalize_backward(&pass.raw, d, (d as f64).sqrt(), dz, draw);
        let Params { values, grads } = &mut self.rep_params;
        rep.backward(values, grads, &pass.x, n, &mut pass.cache, draw, None);
    }

    /// V(s, g) = mean_k V_k([s; z]) per column, online parameters.
    fn value_of(&self, s: &[f32], z: &[f32], x: &mut Vec<f32>, caches: &mut Vec<MlpCache<f32>>) -> Vec<f32> {
        let n = s.len() / self.obs_dim;
        concat(s, self.obs_dim, z, self.z_dim(), x);
        let v = self.value.outputs(&self.value_params.values, x, n, caches, false);
        (0..n).map(|b| Ensemble::mean_of(&v, b)).collect()
    }

    /// Standardises the batch's states and goals into the trainer's buffers.
    fn standardise_batch(&self, batch: &HiqlBatch, s: &mut HiqlTrainer) {
        let (od, gd) = (self.obs_dim, self.goal_dim);
        standardise(&self.norm, &batch.obs, od, &mut s.s);
        standardise(&self.norm, &batch.next_obs, od, &mut s.s_next);
        standardise(&self.norm, &batch.high_targets, od, &mut s.s_target);
        standardise(&self.norm, &batch.value_goals, gd, &mut s.g_value);
        standardise(&self.norm, &batch.low_goals, gd, &mut s.g_low);
        standardise(&self.norm, &batch.high_goals, gd, &mut s.g_high);
        s.g_target.clear();
        for col in s.s_target.chunks_exact(od) {
            s.g_target.extend_from_slice(&col[..gd]);
        }
    }

    /// L_V (module comment): writes the value's and the representation's gradients.
    /// Metrics: `value/loss`, `value/v_mean`, `value/v_max`, `value/v_min`.
    pub fn value_loss(&mut self, batch: &HiqlBatch, s: &mut HiqlTrainer) -> (f64, Metrics) {
        let (n, od, zd) = (batch.len(), self.obs_dim, self.z_dim());
        let gamma = self.config.discount as f32;
        let mut pass = std::mem::take(&mut s.rep_value);
        let mut next = std::mem::take(&mut s.rep_value_next);
        self.rep_forward(&s.s, &s.g_value, &mut pass, true);
        self.rep_forward(&s.s_next, &s.g_value, &mut next, false);
        concat(&s.s, od, &pass.z, zd, &mut s.x);
        concat(&s.s_next, od, &next.z, zd, &mut s.x_next);
        let tn = self.value.outputs(&self.target_params.values, &s.x_next, n, &mut s.t, false);
        let tc = self.value.outputs(&self.target_params.values, &s.x, n, &mut s.t, false);
        let v = self.value.outputs(&self.value_params.values, &s.x, n, &mut s.v, true);
        s.adv.resize(n, 0.0);
        for b in 0..n {
            let next_min = tn.iter().map(|m| m[b]).reduce(f32::min).unwrap_or(0.0);
            s.adv[b] = batch.rewards[b] + gamma * batch.masks[b] * next_min - Ensemble::mean_of(&tc, b);
        }
        self.value_params.zero_grad();
        s.dv.resize(n, 0.0);
        s.targets.resize(n, 0.0);
        s.dx.resize((od + zd) * n, 0.0);
        s.dz.clear();
        s.dz.resize(zd * n, 0.0);
        let mut loss = 0.0f64;
        for (k, next_k) in tn.iter().enumerate() {
            for b in 0..n {
                s.targets[b] = batch.rewards[b] + gamma * batch.masks[b] * next_k[b];
            }
            loss += expectile(&v[k], &s.targets, self.config.expectile, Some(&s.adv), &mut s.dv) as f64;
            let Params { values, grads } = &mut self.value_params;
            let member = &self.value.members[k];
            member.backward(values, grads, &s.x, n, &mut s.v[k], &s.dv, self.rep.is_some().then_some(&mut s.dx[..]));
            if self.rep.is_some() {
                for (dz, col) in s.dz.chunks_exact_mut(zd).zip(s.dx.chunks_exact(od + zd)) {
                    for (a, &g) in dz.iter_mut().zip(&col[od..]) {
                        *a += g;
                    }
                }
            }
        }
        if self.rep.is_some() {
            let dz = std::mem::take(&mut s.dz);
            let mut draw = std::mem::take(&mut s.dv);
            self.rep_backward(&mut pass, &dz, &mut draw);
            (s.dz, s.dv) = (dz, draw);
        }
        (s.rep_value, s.rep_value_next) = (pass, next);
        let vm: Vec<f64> = (0..n).map(|b| Ensemble::mean_of(&v, b) as f64).collect();
        let metrics = vec![
            ("value/loss", loss),
            ("value/v_mean", vm.iter().sum::<f64>() / n as f64),
            ("value/v_max", vm.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
            ("value/v_min", vm.iter().copied().fold(f64::INFINITY, f64::min)),
        ];
        (loss, metrics)
    }

    /// The AWR weights min(exp(alpha (V(s2, g) - V(s1, g))), awr_clip) into `s.weights`;
    /// returns the mean advantage.
    fn awr_weights(&self, alpha: f64, v: &[f32], nv: &[f32], weights: &mut Vec<f32>) -> f64 {
        let (alpha, clip) = (alpha as f32, self.config.awr_clip as f32);
        weights.resize(v.len(), 0.0);
        let mut mean_adv = 0.0f64;
        for (b, w) in weights.iter_mut().enumerate() {
            let a = nv[b] - v[b];
            mean_adv += a as f64 / v.len() as f64;
            *w = (alpha * a).exp().min(clip);
        }
        mean_adv
    }

    /// The weighted Gaussian loss of `net` on input `x` toward `targets`, its gradients
    /// written (dL/dx into `dx` when given); returns the loss and the actor metrics under
    /// `prefix` (`PREFIX/loss`, `adv`, `bc_log_prob`, `mse`, `std`).
    #[allow(clippy::too_many_arguments)]
    fn awr_actor(
        net: &Mlp,
        params: &mut Params<f32>,
        x: &[f32],
        targets: &[f32],
        std: f64,
        s: &mut HiqlTrainer,
        names: [&'static str; 5],
        mean_adv: f64,
        dx: Option<&mut [f32]>,
    ) -> (f64, Metrics) {
        let n = s.weights.len();
        let dims = net.outputs();
        params.zero_grad();
        let mean = net.forward(&params.values, x, n, &mut s.actor).to_vec();
        let log_std = vec![std.ln() as f32; dims];
        s.dmean.resize(mean.len(), 0.0);
        s.dlog_std.resize(dims, 0.0);
        let loss = weighted_gaussian_nll(&mean, &log_std, targets, &s.weights, &mut s.dmean, &mut s.dlog_std) as f64;
        let Params { values, grads } = params;
        net.backward(values, grads, x, n, &mut s.actor, &s.dmean, dx);
        let sq: f64 = mean.iter().zip(targets).map(|(&m, &a)| ((a - m) as f64).powi(2)).sum();
        let log_prob =
            -0.5 * sq / (std * std) / n as f64 - dims as f64 * (std.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
        let metrics = vec![
            (names[0], loss),
            (names[1], mean_adv),
            (names[2], log_prob),
            (names[3], sq / mean.len() as f64),
            (names[4], std),
        ];
        (loss, metrics)
    }

    /// L_lo (module comment): writes the low actor's gradients (and, with
    /// `low_actor_rep_grad`, the representation's). Metrics: `low_actor/loss`, `.../adv`,
    /// `.../bc_log_prob`, `.../mse`, `.../std`.
    pub fn low_actor_loss(&mut self, batch: &HiqlBatch, s: &mut HiqlTrainer) -> (f64, Metrics) {
        let (n, od, zd) = (batch.len(), self.obs_dim, self.z_dim());
        let mut pass = std::mem::take(&mut s.rep_low);
        let mut next = std::mem::take(&mut s.rep_low_next);
        let rep_grad = self.config.low_actor_rep_grad && self.rep.is_some();
        self.rep_forward(&s.s, &s.g_low, &mut pass, rep_grad);
        self.rep_forward(&s.s_next, &s.g_low, &mut next, false);
        let v = self.value_of(&s.s, &pass.z, &mut s.x, &mut s.v);
        let nv = self.value_of(&s.s_next, &next.z, &mut s.x_next, &mut s.v);
        let mean_adv = self.awr_weights(self.config.low_alpha, &v, &nv, &mut s.weights);
        // s.x is [s; z(s, w)] from the value above: the low actor's input.
        s.dx.resize((od + zd) * n, 0.0);
        let names = ["low_actor/loss", "low_actor/adv", "low_actor/bc_log_prob", "low_actor/mse", "low_actor/std"];
        let x = std::mem::take(&mut s.x);
        let mut dx = std::mem::take(&mut s.dx);
        let std = self.config.actor_std;
        let (loss, metrics) = Hiql::awr_actor(
            &self.low,
            &mut self.low_params,
            &x,
            &batch.actions,
            std,
            s,
            names,
            mean_adv,
            rep_grad.then_some(&mut dx[..]),
        );
        if rep_grad {
            let dz: Vec<f32> = dx.chunks_exact(od + zd).flat_map(|c| c[od..].to_vec()).collect();
            let mut draw = std::mem::take(&mut s.dv);
            self.rep_backward(&mut pass, &dz, &mut draw);
            s.dv = draw;
        }
        (s.x, s.dx) = (x, dx);
        (s.rep_low, s.rep_low_next) = (pass, next);
        (loss, metrics)
    }

    /// L_hi (module comment): writes the high actor's gradients. Metrics:
    /// `high_actor/loss`, `.../adv`, `.../bc_log_prob`, `.../mse`, `.../std`.
    pub fn high_actor_loss(&mut self, batch: &HiqlBatch, s: &mut HiqlTrainer) -> (f64, Metrics) {
        let (od, gd) = (self.obs_dim, self.goal_dim);
        let mut goal = std::mem::take(&mut s.rep_high);
        let mut at_target = std::mem::take(&mut s.rep_high_target);
        let mut target = std::mem::take(&mut s.rep_target);
        self.rep_forward(&s.s, &s.g_high, &mut goal, false);
        self.rep_forward(&s.s_target, &s.g_high, &mut at_target, false);
        self.rep_forward(&s.s, &s.g_target, &mut target, false);
        let v = self.value_of(&s.s, &goal.z, &mut s.x, &mut s.v);
        let nv = self.value_of(&s.s_target, &at_target.z, &mut s.x_next, &mut s.v);
        let mean_adv = self.awr_weights(self.config.high_alpha, &v, &nv, &mut s.weights);
        concat(&s.s, od, &s.g_high, gd, &mut s.x);
        let names = ["high_actor/loss", "high_actor/adv", "high_actor/bc_log_prob", "high_actor/mse", "high_actor/std"];
        let x = std::mem::take(&mut s.x);
        let std = self.config.actor_std;
        let (loss, metrics) = {
            std::mem::swap(&mut s.actor, &mut s.high_actor);
            let out = Hiql::awr_actor(&self.high, &mut self.high_params, &x, &target.z, std, s, names, mean_adv, None);
            std::mem::swap(&mut s.actor, &mut s.high_actor);
            out
        };
        s.x = x;
        (s.rep_high, s.rep_high_target, s.rep_target) = (goal, at_target, target);
        let _ = batch;
        (loss, metrics)
    }

    /// One update: the three losses on the parameters before it, the target's Polyak step
    /// toward the value as it was (OGBench's order), then every network's Adam step. Returns
    /// the losses' metrics.
    pub fn update(&mut self, batch: &HiqlBatch, s: &mut HiqlTrainer) -> Metrics {
        self.rep_params.zero_grad();
        self.standardise_batch(batch, s);
        let (_, mut metrics) = self.value_loss(batch, s);
        let (_, low) = self.low_actor_loss(batch, s);
        let (_, high) = self.high_actor_loss(batch, s);
        metrics.extend(low);
        metrics.extend(high);
        // OGBench's order: the target moves toward the value before this update's step.
        self.target_params.polyak_from(&self.value_params, self.config.polyak as f32);
        s.optim_rep.step(&mut self.rep_params);
        s.optim_value.step(&mut self.value_params);
        s.optim_low.step(&mut self.low_params);
        s.optim_high.step(&mut self.high_params);
        metrics
    }

    /// Optimisers and buffers for [`Hiql::update`].
    pub fn trainer(&self) -> HiqlTrainer {
        let opt = |p: &Params<f32>| Adam::new(AdamConfig { lr: self.config.lr, ..Default::default() }, p);
        HiqlTrainer {
            optim_rep: opt(&self.rep_params),
            optim_value: opt(&self.value_params),
            optim_low: opt(&self.low_params),
            optim_high: opt(&self.high_params),
            s: Vec::new(),
            s_next: Vec::new(),
            s_target: Vec::new(),
            g_value: Vec::new(),
            g_low: Vec::new(),
            g_high: Vec::new(),
            g_target: Vec::new(),
            rep_value: RepPass::default(),
            rep_value_next: RepPass::default(),
            rep_low: RepPass::default(),
            rep_low_next: RepPass::default(),
            rep_high: RepPass::default(),
            rep_high_target: RepPass::default(),
            rep_target: RepPass::default(),
            x: Vec::new(),
            x_next: Vec::new(),
            v: Vec::new(),
            t: Vec::new(),
            actor: MlpCache::default(),
            high_actor: MlpCache::default(),
            dv: Vec::new(),
            dx: Vec::new(),
            dz: Vec::new(),
            targets: Vec::new(),
            adv: Vec::new(),
            weights: Vec::new(),
            dmean: Vec::new(),
            dlog_std: Vec::new(),
        }
    }

    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goals `[goal_dim x B]`: the high
    /// actor's mean subgoal (normalised like a representation), then the low actor's mean
    /// action toward it, clipped to [-1, 1].
    pub fn act(&self, obs: &[f32], goals: &[f32], scratch: &mut ActScratch, actions: &mut [f32]) {
        let (od, gd, zd) = (self.obs_dim, self.goal_dim, self.z_dim());
        let n = goals.len() / gd;
        self.norm.input(obs, goals, gd, &mut scratch.input);
        let mut z = std::mem::take(&mut scratch.subgoal);
        z.clear();
        z.extend_from_slice(self.high.forward(&self.high_params.values, &scratch.input, n, &mut scratch.high));
        if self.config.use_rep {
            let raw = z.clone();
            l2_normalize(&raw, zd, (zd as f64).sqrt(), &mut z);
        }
        // The low actor's input: the standardised state (the first od entries of each column
        // of the high actor's input), then the subgoal.
        let input = std::mem::take(&mut scratch.input);
        let mut x = Vec::with_capacity((od + zd) * n);
        for (col, zc) in input.chunks_exact(od + gd).zip(z.chunks_exact(zd)) {
            x.extend_from_slice(&col[..od]);
            x.extend_from_slice(zc);
        }
        let mean = self.low.forward(&self.low_params.values, &x, n, &mut scratch.cache);
        for (a, &m) in actions.iter_mut().zip(mean) {
            *a = m.clamp(-1.0, 1.0);
        }
        (scratch.input, scratch.subgoal) = (input, z);
    }

    /// The value V(s, g) of states and goals (raw, not standardised).
    pub fn value(&self, obs: &[f32], goals: &[f32]) -> Vec<f32> {
        let (mut s, mut g, mut pass) = (Vec::new(), Vec::new(), RepPass::default());
        standardise(&self.norm, obs, self.obs_dim, &mut s);
        standardise(&self.norm, goals, self.goal_dim, &mut g);
        self.rep_forward(&s, &g, &mut pass, false);
        self.value_of(&s, &pass.z, &mut Vec::new(), &mut Vec::new())
    }

    /// Every network's tensors, named `policy.goal_rep`, `policy.value.K`,
    /// `policy.target_value.K`, `policy.low_actor`, `policy.high_actor`.
    fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut v = Vec::new();
        if let Some(rep) = &self.rep {
            v.extend(rep.tensor_shapes("policy.goal_rep"));
        }
        for (k, m) in self.value.members.iter().enumerate() {
            v.extend(m.tensor_shapes(&format!("policy.value.{k}")));
            v.extend(m.tensor_shapes(&format!("policy.target_value.{k}")));
        }
        v.extend(self.low.tensor_shapes("policy.low_actor"));
        v.extend(self.high.tensor_shapes("policy.high_actor"));
        v
    }

    /// Every network's parameters, or with `grads` their gradients from the last losses
    /// (the target has none), as named tensors: `policy.goal_rep`, `policy.value.K`,
    /// `policy.target_value.K`, `policy.low_actor`, `policy.high_actor`.
    pub fn named(&self, grads: bool) -> Vec<Tensor> {
        let pick = |p: &'_ Params<f32>| if grads { p.grads.clone() } else { p.values.clone() };
        let mut t: Vec<Tensor> = Vec::new();
        if let Some(rep) = &self.rep {
            t.extend(rep.tensors(&pick(&self.rep_params), "policy.goal_rep"));
        }
        let (value, target) = (pick(&self.value_params), pick(&self.target_params));
        for (k, m) in self.value.members.iter().enumerate() {
            t.extend(m.tensors(&value, &format!("policy.value.{k}")));
            if !grads {
                t.extend(m.tensors(&target, &format!("policy.target_value.{k}")));
            }
        }
        t.extend(self.low.tensors(&pick(&self.low_params), "policy.low_actor"));
        t.extend(self.high.tensors(&pick(&self.high_params), "policy.high_actor"));
        t
    }

    /// Checkpoint: every network's tensors ([`Hiql::named`]), the settings, sizes,
    /// standardiser and goal pose in metadata.
    pub fn to_bytes(&self) -> Vec<u8> {
        let meta = serde_json::json!({"kind": KIND_NAME, "hiql": self.config, "obs_dim": self.obs_dim,
            "goal_dim": self.goal_dim, "act_dim": self.act_dim, "norm": self.norm, "goal_pose": self.goal_pose});
        checkpoint::to_bytes(&self.named(false), &meta)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Hiql, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some(KIND_NAME) {
            return Err(bad("not a hiql checkpoint (metadata kind differs)".into()));
        }
        let config: HiqlConfig =
            serde_json::from_value(meta["hiql"].clone()).map_err(|e| bad(format!("settings: {e}")))?;
        config.check().map_err(|e| bad(format!("settings: {e}")))?;
        let norm: Standardizer =
            serde_json::from_value(meta["norm"].clone()).map_err(|e| bad(format!("standardizer: {e}")))?;
        let pose: Vec<f32> =
            serde_json::from_value(meta["goal_pose"].clone()).map_err(|e| bad(format!("goal pose: {e}")))?;
        let dim = |k: &str| meta[k].as_u64().map(|v| v as usize).ok_or_else(|| bad(format!("no {k}")));
        let (od, gd, ad) = (dim("obs_dim")?, dim("goal_dim")?, dim("act_dim")?);
        if norm.mean.len() != od || norm.std.len() != od || gd < 2 || gd > od || pose.len() != gd {
            return Err(bad(format!(
                "standardizer of {} entries, goal width {gd}, goal pose of {}, {od}-d states",
                norm.mean.len(),
                pose.len()
            )));
        }
        let mut h = Hiql::new(&config, (od, gd, ad), norm, pose, 0);
        let map = checkpoint::expect_tensors(tensors, &h.tensor_shapes())?;
        if let Some(rep) = &h.rep {
            rep.load_tensors(&mut h.rep_params.values, &map, "policy.goal_rep");
        }
        for (k, m) in h.value.members.iter().enumerate() {
            m.load_tensors(&mut h.value_params.values, &map, &format!("policy.value.{k}"));
            m.load_tensors(&mut h.target_params.values, &map, &format!("policy.target_value.{k}"));
        }
        h.low.load_tensors(&mut h.low_params.values, &map, "policy.low_actor");
        h.high.load_tensors(&mut h.high_params.values, &map, "policy.high_actor");
        Ok(h)
    }
}

/// Trains HIQL into `opts.out` (one stage, `policy`).
pub fn train(
    dataset: &Dataset,
    config: &HiqlConfig,
    opts: &TrainOptions,
    observer: &mut (dyn TrainObserver + Send),
) -> Result<Hiql, String> {
    let dir = RunDir::open(opts, KIND_NAME, &[STAGE], dataset, &config.to_toml())?;
    let settings = serde_json::to_value(config).expect("settings serialise");
    if let Some(bytes) = dir.reuse(STAGE, &settings, |line| observer.note(STAGE, line))? {
        return Hiql::from_bytes(&bytes).map_err(|e| format!("{STAGE}.safetensors: {e}"));
    }
    let goal_dim = config.goal.dims(dataset.obs_dim);
    let sampler = GoalSampler::new(dataset, goal_dim).map_err(|e| format!("hiql: {e}"))?;
    let norm = Standardizer::fit_if(config.standardize, &dataset.observations, dataset.obs_dim);
    let pose = resting_pose(dataset)[..goal_dim].to_vec();
    let dims = (dataset.obs_dim, goal_dim, dataset.act_dim);
    let mut agent = Hiql::new(config, dims, norm, pose, opts.seed);
    let mut trainer = agent.trainer();
    let mut rng = Rng::new(opts.seed ^ 0x6869_716c);
    let mut batch = HiqlBatch::default();
    let update = |agent: &mut Hiql| {
        batch.fill(dataset, &sampler, config, config.batch, &mut rng);
        agent.update(&batch, &mut trainer)
    };
    let status = |m: &Metrics| {
        format!(
            "value loss {:.4}  low {:.3}  high {:.3}  V {:.1}",
            metric(m, "value/loss"),
            metric(m, "low_actor/loss"),
            metric(m, "high_actor/loss"),
            metric(m, "value/v_mean")
        )
    };
    dir.train_stage(STAGE, &settings, config.steps, &mut agent, observer, update, status, Hiql::to_bytes)?;
    Ok(agent)
}

impl GoalActor for Hiql {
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
        Hiql::act(self, obs, goals, scratch, actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::init::flax_limit;

    /// A tiny agent: 3-d states and goals, 2-d actions, a 4-d representation.
    fn tiny(use_rep: bool, seed: u64) -> (Hiql, HiqlBatch) {
        let c = HiqlConfig {
            value_hidden: vec![6],
            actor_hidden: vec![5],
            rep_dim: 4,
            use_rep,
            low_alpha: 2.0,
            high_alpha: 1.5,
            awr_clip: 3.0,
            actor_std: 0.7,
            ..HiqlConfig::default()
        };
        let norm = Standardizer { mean: vec![0.1, -0.2, 0.0], std: vec![1.0, 2.0, 0.5] };
        let mut h = Hiql::new(&c, (3, 3, 2), norm, vec![0.0, 0.0, 0.3], seed);
        for v in h.target_params.values.iter_mut() {
            *v *= 0.9; // a target apart from the value, as training makes it
        }
        let mut rng = Rng::new(seed + 1);
        let mut r = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
        let b = HiqlBatch {
            obs: r(12),
            next_obs: r(12),
            actions: r(8).into_iter().map(|a| a.clamp(-1.0, 1.0)).collect(),
            value_goals: r(12),
            rewards: vec![-1.0, 0.0, -1.0, -1.0],
            masks: vec![1.0, 0.0, 1.0, 1.0],
            low_goals: r(12),
            high_goals: r(12),
            high_targets: r(12),
        };
        (h, b)
    }

    /// The three losses, each alone (gradients written as a side effect).
    fn losses(h: &mut Hiql, b: &HiqlBatch, s: &mut HiqlTrainer) -> [f64; 3] {
        h.rep_params.zero_grad();
        h.standardise_batch(b, s);
        [h.value_loss(b, s).0, h.low_actor_loss(b, s).0, h.high_actor_loss(b, s).0]
    }

    /// The value loss with its targets and advantages held at the current parameters (the
    /// stop-gradient of the target side), as a function of the online pass alone.
    fn online_value_loss(h: &Hiql, s: &HiqlTrainer, targets: &[Vec<f32>], adv: &[f32]) -> f64 {
        let mut pass = RepPass::default();
        h.rep_forward(&s.s, &s.g_value, &mut pass, false);
        let mut x = Vec::new();
        concat(&s.s, h.obs_dim, &pass.z, h.z_dim(), &mut x);
        let v = h.value.outputs(&h.value_params.values, &x, 4, &mut Vec::new(), true);
        let mut g = vec![0.0; 4];
        (0..2).map(|k| expectile(&v[k], &targets[k], h.config.expectile, Some(adv), &mut g) as f64).sum()
    }

    #[test]
    fn the_value_loss_is_the_formula_and_every_gradient_matches_finite_differences() {
        for use_rep in [true, false] {
            let (mut h, b) = tiny(use_rep, 3);
            let mut s = h.trainer();
            let l = losses(&mut h, &b, &mut s);
            // The value loss by hand from the networks' outputs.
            let mut z = RepPass::default();
            let mut zn = RepPass::default();
            h.rep_forward(&s.s, &s.g_value, &mut z, false);
            h.rep_forward(&s.s_next, &s.g_value, &mut zn, false);
            if use_rep {
                for col in z.z.chunks_exact(4) {
                    let norm: f32 = col.iter().map(|v| v * v).sum::<f32>().sqrt();
                    assert!((norm - 2.0).abs() < 1e-5, "z has length sqrt(rep_dim): {norm}");
                }
            } else {
                assert_eq!(z.z, s.g_value, "without representation z is the goal");
            }
            let (mut x, mut xn) = (Vec::new(), Vec::new());
            concat(&s.s, 3, &z.z, h.z_dim(), &mut x);
            concat(&s.s_next, 3, &zn.z, h.z_dim(), &mut xn);
            let out = |p: &Params<f32>, x: &[f32]| h.value.outputs(&p.values, x, 4, &mut Vec::new(), true);
            let (tn, tc, v) = (out(&h.target_params, &xn), out(&h.target_params, &x), out(&h.value_params, &x));
            let (mut want, mut targets, mut adv) = (0.0f64, vec![vec![0.0f32; 4]; 2], vec![0.0f32; 4]);
            for r in 0..4 {
                let (rw, m) = (b.rewards[r] as f64, b.masks[r] as f64);
                let a = rw + 0.99 * m * (tn[0][r].min(tn[1][r]) as f64) - (tc[0][r] + tc[1][r]) as f64 / 2.0;
                adv[r] = a as f32;
                for k in 0..2 {
                    let q = rw + 0.99 * m * tn[k][r] as f64;
                    targets[k][r] = q as f32;
                    let w = if a < 0.0 { 0.3 } else { 0.7 };
                    want += w * (q - v[k][r] as f64).powi(2) / 4.0;
                }
            }
            assert!((l[0] - want).abs() < 1e-5 * want.max(1.0), "value loss {} vs {want}", l[0]);

            // Finite differences, in f64 of f32 parameters: a few entries of every network.
            let eps = 1e-2f32;
            let check = |analytic: f32, plus: f64, minus: f64, what: &str| {
                let fd = (plus - minus) / (2.0 * eps as f64);
                let tol = 2e-2 * fd.abs().max(analytic.abs() as f64).max(1e-2);
                assert!((fd - analytic as f64).abs() < tol, "{what}: finite difference {fd} vs analytic {analytic}");
            };
            let (rep_grads, value_grads) = (h.rep_params.grads.clone(), h.value_params.grads.clone());
            let (low_grads, high_grads) = (h.low_params.grads.clone(), h.high_params.grads.clone());
            for i in (0..h.value_params.len()).step_by(7) {
                let v0 = h.value_params.values[i];
                h.value_params.values[i] = v0 + eps;
                let plus = online_value_loss(&h, &s, &targets, &adv);
                h.value_params.values[i] = v0 - eps;
                let minus = online_value_loss(&h, &s, &targets, &adv);
                h.value_params.values[i] = v0;
                check(value_grads[i], plus, minus, &format!("value parameter {i}"));
            }
            for i in (0..h.rep_params.len()).step_by(5) {
                let v0 = h.rep_params.values[i];
                h.rep_params.values[i] = v0 + eps;
                let plus = online_value_loss(&h, &s, &targets, &adv);
                h.rep_params.values[i] = v0 - eps;
                let minus = online_value_loss(&h, &s, &targets, &adv);
                h.rep_params.values[i] = v0;
                check(rep_grads[i], plus, minus, &format!("representation parameter {i}"));
            }
            for (net, grads) in [(1usize, &low_grads), (2, &high_grads)] {
                let len = if net == 1 { h.low_params.len() } else { h.high_params.len() };
                for i in (0..len).step_by(3) {
                    let mut at = |delta: f32| {
                        let p = if net == 1 { &mut h.low_params } else { &mut h.high_params };
                        p.values[i] += delta;
                        let l = losses(&mut h, &b, &mut s)[net];
                        let p = if net == 1 { &mut h.low_params } else { &mut h.high_params };
                        p.values[i] -= delta;
                        l
                    };
                    let (plus, minus) = (at(eps), at(-eps));
                    check(grads[i], plus, minus, &format!("actor {net} parameter {i}"));
                }
            }
        }
    }

    #[test]
    fn metrics_are_named_and_updates_move_the_target_toward_the_value() {
        let (mut h, b) = tiny(true, 5);
        let mut s = h.trainer();
        let (value0, target0) = (h.value_params.values.clone(), h.target_params.values.clone());
        let m = h.update(&b, &mut s);
        let names: Vec<&str> = m.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            names,
            [
                "value/loss",
                "value/v_mean",
                "value/v_max",
                "value/v_min",
                "low_actor/loss",
                "low_actor/adv",
                "low_actor/bc_log_prob",
                "low_actor/mse",
                "low_actor/std",
                "high_actor/loss",
                "high_actor/adv",
                "high_actor/bc_log_prob",
                "high_actor/mse",
                "high_actor/std"
            ]
        );
        // OGBench's order: target = tau value_before + (1 - tau) target_before.
        for i in (0..value0.len()).step_by(11) {
            let want = 0.005 * value0[i] + 0.995 * target0[i];
            assert!((h.target_params.values[i] - want).abs() < 1e-6, "{i}");
        }
        assert_ne!(h.value_params.values, value0, "the value moved");
    }

    #[test]
    fn checkpoints_round_trip_and_act_toward_the_goal_pose() {
        let (h, b) = tiny(true, 7);
        let bytes = h.to_bytes();
        let g = Hiql::from_bytes(&bytes).unwrap();
        let (mut a, mut c) = (vec![0.0; 8], vec![0.0; 8]);
        h.act(&b.obs, &b.high_goals, &mut ActScratch::default(), &mut a);
        g.act(&b.obs, &b.high_goals, &mut ActScratch::default(), &mut c);
        assert_eq!(a, c);
        assert!(a.iter().all(|v| v.abs() <= 1.0));
        assert_eq!(g.value(&b.obs, &b.value_goals), h.value(&b.obs, &b.value_goals));
        assert!(Hiql::from_bytes(&bytes[..bytes.len() - 7]).is_err(), "a truncated checkpoint is refused");
        let mut goal = vec![0.0; 3];
        GoalActor::goal_at(&g, [4.0, -1.0], &mut goal);
        assert_eq!(goal, [4.0, -1.0, 0.3], "the position, then the rest of the resting pose");
        let text = HiqlConfig::parse(Some("use_rep = false\n")).unwrap().documented();
        assert!(text.contains("# learn the goal representation (false: HIQL w/o repr"), "{text}");
        assert!(!HiqlConfig::parse(Some(&text)).unwrap().use_rep);
        assert!(HiqlConfig::parse(Some("subgoal_step = 3\n")).unwrap_err().contains("subgoal_step"));
        assert!(HiqlConfig::parse(Some("goal = \"velocity\"\n")).is_err());
        assert!(HiqlConfig::parse(Some("value_p_cur = 0.9\n")).unwrap_err().contains("sum to 1"));
    }

    #[test]
    fn the_defaults_are_ogbench_start_and_inputs_and_old_settings_keep_theirs() {
        let c = HiqlConfig::parse(None).unwrap();
        assert_eq!((c.init, c.standardize), (Init::Flax, false));
        // New runs write both knobs, so their stamps say what they used ...
        let saved = c.to_toml();
        assert!(saved.contains("init = \"flax\"") && saved.contains("standardize = false"), "{saved}");
        // ... and settings saved before the knobs existed (a checkpoint's metadata lacks
        // them) read as what those runs used: PyTorch's start, standardised inputs.
        let mut old = serde_json::to_value(&c).unwrap();
        old.as_object_mut().unwrap().remove("init");
        old.as_object_mut().unwrap().remove("standardize");
        let old: HiqlConfig = serde_json::from_value(old).unwrap();
        assert_eq!((old.init, old.standardize), (Init::Torch, true));
        assert!(!old.to_toml().contains("init") && !old.to_toml().contains("standardize"));
        // Flax's start: zero biases in every network, a small actor output layer.
        let h = Hiql::new(&c, (6, 6, 2), Standardizer::identity(6), vec![0.0; 6], 1);
        let torch = Hiql::new(
            &HiqlConfig { init: Init::Torch, ..c.clone() },
            (6, 6, 2),
            Standardizer::identity(6),
            vec![0.0; 6],
            1,
        );
        let last = |m: &Mlp, p: &[f32]| {
            let l = m.linears().last().unwrap();
            let max = p[l.offset..l.offset + l.inputs * l.outputs].iter().fold(0f32, |a, v| a.max(v.abs()));
            (max, flax_limit(l.inputs, l.outputs, FLAX_ACTOR_OUTPUT_SCALE) as f32)
        };
        let (flax_max, limit) = last(&h.low, &h.low_params.values);
        assert!(flax_max <= limit && flax_max > 0.8 * limit, "{flax_max} against flax's limit {limit}");
        assert!(last(&torch.low, &torch.low_params.values).0 > 2.0 * limit, "PyTorch's start is wider");
        let bias = |m: &Mlp, p: &[f32]| {
            let l = &m.linears()[0];
            p[l.offset + l.inputs * l.outputs..l.offset + l.inputs * l.outputs + l.outputs].to_vec()
        };
        assert!(bias(&h.value.members[1], &h.value_params.values).iter().all(|&v| v == 0.0));
        assert!(bias(&torch.value.members[1], &torch.value_params.values).iter().any(|&v| v != 0.0));
        assert_eq!(h.value_params.values, h.target_params.values, "the target starts as the value");
    }
}
