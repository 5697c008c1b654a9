//! GCBC (`qphil train gcbc`): goal-conditioned behaviour cloning, as OGBench's `gcbc.py`
//! does it. One actor pi(a | s, g), a Gaussian with a fixed state-independent std, fitted by
//! maximum likelihood of the dataset's action; the goal of each transition is a later state
//! of its own trajectory, drawn uniformly. No value function. At evaluation the action is the
//! actor's mean clipped to [-1, 1].
//!
//! Goals (`goal`): the position (a state's first two entries, the default: OGBench's point
//! maze observes the position alone) or the whole observation (OGBench's ant goals); an
//! evaluation goal observation is the dataset's resting pose at the goal position
//! ([`crate::agents::resting_pose`]). The actor starts as PyTorch's does, or as flax's with
//! `init = "flax"` (OGBench's start, [`crate::nn::init`]).
//!
//!   L = mean_b -log N(a_b; pi(s_b, g_b), actor_std^2)          ([`Gcbc::actor_loss`])

use std::path::Path;
use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler};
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
use crate::nn::loss::weighted_gaussian_nll;
use crate::nn::mlp::{Mlp, MlpCache, MlpConfig};
use crate::nn::Params;
use crate::run_dir::{metric, Metrics, RunDir, TrainObserver, TrainOptions};

/// The kind's name, in `qphil train gcbc` and in the run folder's `agent.json`.
pub const KIND_NAME: &str = "gcbc";

/// GCBC in the registry of agent kinds.
pub const KIND: Kind = Kind {
    name: KIND_NAME,
    about: "GCBC: goal-conditioned behaviour cloning (one actor, no value)",
    stages: &["actor"],
    train: |dataset, config, opts, observer| train(dataset, &GcbcConfig::parse(config)?, opts, observer).map(|_| ()),
    print_config: |text| Ok(GcbcConfig::parse(text)?.documented()),
    load: |dir, overrides| {
        no_plans(KIND_NAME, overrides)?;
        Ok(Arc::new(PositionAgent { actor: load(dir)?, kind: KIND_NAME, dir: dir.display().to_string() }))
    },
};

/// Every setting of GCBC, each with its comment (`--print-config` prints both).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GcbcConfig {
    /// Hidden widths of the actor MLP.
    pub hidden: Vec<usize>,
    /// Activation of its hidden layers: gelu or relu.
    pub activation: Activation,
    /// The actor's fixed standard deviation.
    pub actor_std: f64,
    /// Goals: `position` (a state's first two entries) or `observation` (the whole state).
    pub goal: GoalForm,
    /// Adam's learning rate.
    pub lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Updates.
    pub steps: usize,
    /// Standardise states and goals by the dataset's mean and spread (qphil's); false feeds
    /// them raw, as OGBench does.
    #[serde(skip_serializing_if = "crate::config::hide_standardize", default = "crate::config::standardize_default")]
    pub standardize: bool,
    /// How the actor starts: PyTorch's uniform (qphil's default) or flax's (OGBench's).
    #[serde(skip_serializing_if = "crate::nn::init::hide_init", default)]
    pub init: Init,
}

const DOCS: &[(&str, &str)] = &[
    ("hidden", "hidden widths of the actor MLP"),
    ("activation", "activation of its hidden layers: gelu or relu"),
    ("actor_std", "the actor's fixed standard deviation"),
    ("goal", "goals: position (a state's first two entries) or observation (the whole goal state, OGBench's)"),
    ("lr", "Adam's learning rate"),
    ("batch", "transitions per update"),
    ("steps", "updates"),
    ("standardize", "standardise states and goals by the dataset's mean and spread (false: raw, as OGBench)"),
    (
        "init",
        "how the actor starts: torch (PyTorch's uniform) or flax (OGBench's: fan-average, zero biases, outputs x 0.01)",
    ),
];

impl Default for GcbcConfig {
    /// QPHIL's policy size and step budget (256 x 2, batch 256, 16,000 updates), OGBench's
    /// learning rate, activation and fixed std.
    fn default() -> Self {
        GcbcConfig {
            hidden: vec![256, 256],
            activation: Activation::Gelu,
            actor_std: 1.0,
            goal: GoalForm::Position,
            lr: 3e-4,
            batch: 256,
            steps: 16000,
            standardize: true,
            init: Init::Torch,
        }
    }
}

impl GcbcConfig {
    /// Reads settings (None: the defaults); missing keys keep the defaults, unknown keys and
    /// impossible values are refused.
    pub fn parse(text: Option<&str>) -> Result<GcbcConfig, String> {
        let c: GcbcConfig = match text {
            None => GcbcConfig::default(),
            Some(t) => crate::config::read_over_defaults(&GcbcConfig::default(), t)?,
        };
        if c.hidden.contains(&0) || c.batch == 0 || !(c.actor_std.is_finite() && c.actor_std > 0.0) {
            return Err("config: hidden widths, batch and actor_std must be positive".into());
        }
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }

    /// Every setting with its one-line comment.
    pub fn documented(&self) -> String {
        crate::config::documented(&self.to_toml(), DOCS)
    }
}

/// The GCBC actor: an MLP from the standardised (state, goal) to the action's mean.
#[derive(Clone, Debug)]
pub struct Gcbc {
    pub config: GcbcConfig,
    pub obs_dim: usize,
    pub goal_dim: usize,
    pub act_dim: usize,
    pub norm: Standardizer,
    /// The observation an evaluation goal stands for (`goal_dim` entries, the position first).
    pub goal_pose: Vec<f32>,
    actor: Mlp,
    params: Params<f32>,
}

/// Training buffers of [`Gcbc::actor_loss`].
#[derive(Default)]
pub struct GcbcScratch {
    x: Vec<f32>,
    cache: MlpCache<f32>,
    dmean: Vec<f32>,
    dlog_std: Vec<f32>,
    ones: Vec<f32>,
}

impl Gcbc {
    pub fn new(config: &GcbcConfig, obs_dim: usize, act_dim: usize, norm: Standardizer, seed: u64) -> Gcbc {
        let goal_dim = config.goal.dims(obs_dim);
        let mut widths = vec![obs_dim + goal_dim];
        widths.extend(&config.hidden);
        widths.push(act_dim);
        let mut params = Params::new();
        let net = MlpConfig { widths, activation: config.activation, layer_norm: false };
        let mut rng = Rng::new(seed);
        let actor = Mlp::new(&mut params, net, &mut rng);
        if config.init == Init::Flax {
            actor.init_flax(&mut params.values, FLAX_ACTOR_OUTPUT_SCALE, &mut rng);
        }
        let goal_pose = vec![0.0; goal_dim];
        Gcbc { config: config.clone(), obs_dim, goal_dim, act_dim, norm, goal_pose, actor, params }
    }

    /// The actor's parameters (for an optimiser outside [`train`]).
    pub fn params(&self) -> &Params<f32> {
        &self.params
    }
    pub fn params_mut(&mut self) -> &mut Params<f32> {
        &mut self.params
    }

    /// The behaviour-cloning loss on `batch` (module comment): writes the actor's gradients.
    /// Metrics: `actor/loss`, `actor/bc_log_prob` (its negative), `actor/mse`, `actor/std`.
    pub fn actor_loss(&mut self, batch: &GoalBatch, s: &mut GcbcScratch) -> (f64, Metrics) {
        let n = batch.len();
        self.norm.input(&batch.obs, &batch.goals, self.goal_dim, &mut s.x);
        self.params.zero_grad();
        let mean = self.actor.forward(&self.params.values, &s.x, n, &mut s.cache).to_vec();
        let log_std = vec![self.config.actor_std.ln() as f32; self.act_dim];
        s.ones.resize(n, 1.0);
        s.dmean.resize(mean.len(), 0.0);
        s.dlog_std.resize(self.act_dim, 0.0);
        let loss =
            weighted_gaussian_nll(&mean, &log_std, &batch.actions, &s.ones, &mut s.dmean, &mut s.dlog_std) as f64;
        let Params { values, grads } = &mut self.params;
        self.actor.backward(values, grads, &s.x, n, &mut s.cache, &s.dmean, None);
        let sq: f64 = mean.iter().zip(&batch.actions).map(|(&m, &a)| ((a - m) as f64).powi(2)).sum();
        let metrics = vec![
            ("actor/loss", loss),
            ("actor/bc_log_prob", -loss),
            ("actor/mse", sq / mean.len() as f64),
            ("actor/std", self.config.actor_std),
        ];
        (loss, metrics)
    }

    /// Actions `[act_dim x B]` for states `[obs_dim x B]` and goals `[goal_dim x B]`: the
    /// actor's mean clipped to [-1, 1].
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
        let mean = self.actor.forward(&self.params.values, input, n, cache);
        for (a, &m) in actions.iter_mut().zip(mean) {
            *a = m.clamp(-1.0, 1.0);
        }
    }

    /// Checkpoint: the actor's tensors, the settings, sizes and standardiser in metadata.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut meta = serde_json::json!({"kind": KIND_NAME, "gcbc": self.config, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "norm": self.norm});
        if self.goal_dim != 2 {
            meta["goal_pose"] = serde_json::json!(self.goal_pose);
        }
        checkpoint::to_bytes(&self.actor.tensors(&self.params.values, "actor"), &meta)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Gcbc, CheckpointError> {
        let (tensors, meta) = checkpoint::from_bytes(bytes)?;
        let bad = |m: String| CheckpointError::Config(m);
        if meta.get("kind").and_then(|k| k.as_str()) != Some(KIND_NAME) {
            return Err(bad("not a gcbc checkpoint (metadata kind differs)".into()));
        }
        let config: GcbcConfig =
            serde_json::from_value(meta["gcbc"].clone()).map_err(|e| bad(format!("settings: {e}")))?;
        let norm: Standardizer =
            serde_json::from_value(meta["norm"].clone()).map_err(|e| bad(format!("standardizer: {e}")))?;
        let dim = |k: &str| meta[k].as_u64().map(|v| v as usize).ok_or_else(|| bad(format!("no {k}")));
        let (od, ad) = (dim("obs_dim")?, dim("act_dim")?);
        if norm.mean.len() != od || od < 2 {
            return Err(bad(format!("standardizer of {} entries, {od}-d states", norm.mean.len())));
        }
        let pose = goal_pose_of(&meta, config.goal.dims(od)).map_err(bad)?;
        let mut g = Gcbc::new(&config, od, ad, norm, 0);
        g.goal_pose = pose;
        let map = checkpoint::expect_tensors(tensors, &g.actor.tensor_shapes("actor"))?;
        g.actor.load_tensors(&mut g.params.values, &map, "actor");
        Ok(g)
    }
}

/// Trains GCBC into `opts.out` (one stage, `actor`).
pub fn train(
    dataset: &Dataset,
    config: &GcbcConfig,
    opts: &TrainOptions,
    observer: &mut (dyn TrainObserver + Send),
) -> Result<Gcbc, String> {
    let stage = "actor";
    let dir = RunDir::open(opts, KIND_NAME, &[stage], dataset, &config.to_toml())?;
    let settings = serde_json::to_value(config).expect("settings serialise");
    if let Some(bytes) = dir.reuse(stage, &settings, |line| observer.note(stage, line))? {
        return Gcbc::from_bytes(&bytes).map_err(|e| format!("actor.safetensors: {e}"));
    }
    let norm = Standardizer::fit_if(config.standardize, &dataset.observations, dataset.obs_dim);
    let mut actor = Gcbc::new(config, dataset.obs_dim, dataset.act_dim, norm, opts.seed);
    actor.goal_pose = resting_pose(dataset)[..actor.goal_dim].to_vec();
    let sampler = GoalSampler::new(dataset, actor.goal_dim).map_err(|e| format!("gcbc: {e}"))?;
    let mut optim = Adam::new(AdamConfig { lr: config.lr, ..Default::default() }, &actor.params);
    let (mut rng, goals) = (Rng::new(opts.seed ^ 0x6763_6263), GoalMix::actor_to_end());
    let (mut batch, mut scratch) = (GoalBatch::default(), GcbcScratch::default());
    let update = |actor: &mut Gcbc| {
        sampler.fill(dataset, config.batch, &goals, &mut rng, &mut batch);
        let (_, metrics) = actor.actor_loss(&batch, &mut scratch);
        optim.step(&mut actor.params);
        metrics
    };
    let status = |m: &Metrics| format!("actor loss {:.3}", metric(m, "actor/loss"));
    dir.train_stage(stage, &settings, config.steps, &mut actor, observer, update, status, Gcbc::to_bytes)?;
    Ok(actor)
}

/// The trained actor in `dir`.
fn load(dir: &Path) -> Result<Gcbc, String> {
    read_checkpoint(dir, "actor", Gcbc::from_bytes)
}

impl GoalActor for Gcbc {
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
        Gcbc::act(self, obs, goals, &mut scratch.input, &mut scratch.cache, actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::AgentOverrides;
    use crate::nn::init::flax_limit;

    /// One episode on a line, x = 0..=9, always stepping right (+1).
    fn line() -> Dataset {
        let mut terminals = vec![0.0; 10];
        terminals[9] = 1.0;
        Dataset {
            obs_dim: 2,
            act_dim: 1,
            observations: (0..10).flat_map(|x| [x as f32, 0.0]).collect(),
            actions: vec![0.6; 10],
            terminals,
            goals: vec![0.0; 20],
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({}),
        }
    }

    #[test]
    fn the_loss_is_the_gaussian_likelihood_and_training_fits_the_actions() {
        let config =
            GcbcConfig { hidden: vec![16], actor_std: 0.5, lr: 3e-3, batch: 32, steps: 300, ..Default::default() };
        let d = line();
        let norm = Standardizer::fit(&d.observations, 2);
        let mut g = Gcbc::new(&config, 2, 1, norm, 1);
        let b = GoalBatch {
            obs: vec![0.0, 0.0, 3.0, 0.0],
            next_obs: vec![1.0, 0.0, 4.0, 0.0],
            goals: vec![5.0, 0.0, 9.0, 0.0],
            actions: vec![0.6, -0.2],
            rewards: vec![-1.0; 2],
            masks: vec![1.0; 2],
        };
        let mut s = GcbcScratch::default();
        let (loss, m) = g.actor_loss(&b, &mut s);
        let mut mean = vec![0.0; 2];
        g.act(&b.obs, &b.goals, &mut Vec::new(), &mut MlpCache::default(), &mut mean);
        let want: f64 = (0..2)
            .map(|i| {
                let z = (b.actions[i] - mean[i]) as f64;
                0.5 * z * z / 0.25 + 0.5f64.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln()
            })
            .sum::<f64>()
            / 2.0;
        assert!((loss - want).abs() < 1e-5, "{loss} vs {want}");
        assert_eq!(
            m.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
            ["actor/loss", "actor/bc_log_prob", "actor/mse", "actor/std"]
        );
        // Trained on the line, it steps right (0.6) from everywhere toward any later goal.
        let dir = std::env::temp_dir().join(format!("qphil-gcbc-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        /// The steps reported, in order.
        struct Steps(Vec<usize>);
        impl TrainObserver for Steps {
            fn progress(&mut self, _: &str, step: usize, _: usize, _: &str) {
                self.0.push(step);
            }
            fn note(&mut self, _: &str, _: &str) {}
        }
        let opts = TrainOptions { out: dir.clone(), seed: 2, resume: false, only: None, save_every: None };
        let mut steps = Steps(Vec::new());
        let g = train(&d, &config, &opts, &mut steps).unwrap();
        // Step 0 marks the start of the updates (the clock of the time left), then every
        // fiftieth of the run.
        assert_eq!(steps.0, (0..=300).step_by(6).collect::<Vec<_>>());
        let mut a = vec![0.0; 3];
        g.act(
            &[1.0, 0.0, 4.0, 0.0, 7.0, 0.0],
            &[8.0, 0.0, 9.0, 0.0, 9.0, 0.0],
            &mut Vec::new(),
            &mut MlpCache::default(),
            &mut a,
        );
        assert!(a.iter().all(|&v| (v - 0.6).abs() < 0.1), "{a:?}");
        // Its folder loads back as the same actor, by the kind it records.
        let t = crate::agents::load(&dir, &AgentOverrides::default()).unwrap();
        assert_eq!((t.obs_dim(), t.act_dim()), (2, 1));
        let mut p = t.policy(1, 0);
        p.start(0, 0, [9.0, 0.0]);
        let mut b = [0.0f32];
        p.act_batch(0, &[true], &[1.0, 0.0], &mut b);
        let mut want = [0.0f32];
        g.act(&[1.0, 0.0], &[9.0, 0.0], &mut Vec::new(), &mut MlpCache::default(), &mut want);
        assert_eq!(b, want);
        let bytes = std::fs::read(dir.join("actor.safetensors")).unwrap();
        assert!(Gcbc::from_bytes(&bytes[..bytes.len() - 10]).is_err(), "a truncated checkpoint is refused");
        let planning = AgentOverrides { constrain_plans: true, ..Default::default() };
        assert!(crate::agents::load(&dir, &planning).err().unwrap().contains("no plans"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn settings_print_with_comments_and_bad_ones_are_refused() {
        let text = GcbcConfig::parse(Some("steps = 5\n")).unwrap().documented();
        assert!(text.contains("# updates\nsteps = 5\n"), "{text}");
        assert_eq!(GcbcConfig::parse(Some(&text)).unwrap().steps, 5);
        assert!(GcbcConfig::parse(Some("stepz = 5\n")).unwrap_err().contains("stepz"));
        assert!(GcbcConfig::parse(Some("actor_std = 0.0\n")).is_err());
    }

    #[test]
    fn flax_start_is_opt_in_and_gives_zero_biases_and_a_small_output_layer() {
        let torch = GcbcConfig::parse(None).unwrap();
        assert_eq!(torch.init, Init::Torch, "the default stays PyTorch's, what every GCBC row used");
        assert!(!torch.to_toml().contains("init"), "a saved torch start reads back without the key");
        let flax = GcbcConfig::parse(Some("init = \"flax\"\n")).unwrap();
        assert!(flax.to_toml().contains("init = \"flax\""));
        let g = |c: &GcbcConfig| Gcbc::new(c, 6, 2, Standardizer::identity(6), 1);
        let (f, t) = (g(&flax), g(&torch));
        let last = f.actor.linears().last().unwrap();
        let weights = last.offset..last.offset + last.inputs * last.outputs;
        let biases = weights.end..weights.end + last.outputs;
        let max = |a: &Gcbc| a.params.values[weights.clone()].iter().fold(0f32, |m, v| m.max(v.abs()));
        let limit = flax_limit(last.inputs, last.outputs, FLAX_ACTOR_OUTPUT_SCALE) as f32;
        assert!(max(&f) <= limit && max(&f) > 0.8 * limit, "{} against flax's limit {limit}", max(&f));
        assert!(max(&t) > 2.0 * limit, "PyTorch's start is wider");
        assert!(f.params.values[biases.clone()].iter().all(|&v| v == 0.0));
        assert!(t.params.values[biases].iter().any(|&v| v != 0.0));
    }
}
