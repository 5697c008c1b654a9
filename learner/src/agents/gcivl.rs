//! GCIVL (`qphil train gcivl`): goal-conditioned implicit V-learning, as OGBench's
//! `gcivl.py` does it. An action-free value V(s, g), an ensemble with a Polyak target, fitted
//! by expectile regression on the target's advantage (the IQL value loss of `iql.rs`); an
//! actor by advantage-weighted regression with A = V(s', g) - V(s, g). Value goals: the state
//! itself, its trajectory at a geometric offset, or anywhere (20 / 50 / 30%); actor goals: a
//! uniformly drawn later state of the trajectory. Goals (`goal`) are positions (the first two
//! entries of a state, the default: OGBench's point maze observes the position alone) or
//! whole observations (OGBench's ant goals; at evaluation the dataset's resting pose at the
//! goal position, [`crate::agents::resting_pose`]).
//!
//! One difference from OGBench's order, kept because QPHIL's policies share this code: the
//! target value takes its Polyak step after the update's Adam step (OGBench: before, toward
//! the value as it was). The agreement check measures its effect: 1.5e-5 in the target's
//! weights after 10 updates.
//!
//! OGBench's settings for AntMaze: expectile 0.9, AWR temperature (alpha) 10, discount 0.99,
//! Polyak 0.005, fixed std 1. The network shape and step budget are QPHIL's policies'.

use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler, Offset};
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agents::{no_plans, read_checkpoint, resting_pose, ActScratch, GoalActor, GoalForm, Kind, PositionAgent};
use crate::iql::{GoalPolicy, IqlConfig, Standardizer};
use crate::nn::activation::Activation;
use crate::nn::init::Init;
use crate::run_dir::{metric, Metrics, RunDir, TrainObserver, TrainOptions};

/// The kind's name, in `qphil train gcivl` and in the run folder's `agent.json`.
pub const KIND_NAME: &str = "gcivl";

/// GCIVL in the registry of agent kinds.
pub const KIND: Kind = Kind {
    name: KIND_NAME,
    about: "GCIVL: goal-conditioned implicit V-learning (value ensemble, AWR actor)",
    stages: &["policy"],
    train: |dataset, config, opts, observer| train(dataset, &GcivlConfig::parse(config)?, opts, observer).map(|_| ()),
    print_config: |text| Ok(GcivlConfig::parse(text)?.documented()),
    load: |dir, overrides| {
        no_plans(KIND_NAME, overrides)?;
        let actor = read_checkpoint(dir, STAGE, |b| GoalPolicy::from_bytes(b, STAGE))?;
        Ok(Arc::new(PositionAgent { actor, kind: KIND_NAME, dir: dir.display().to_string() }))
    },
};

/// Every setting of GCIVL (`--print-config` prints each with its comment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GcivlConfig {
    /// The value and the actor ([`IqlConfig::DOCS`]).
    pub iql: IqlConfig,
    /// Goals: `position` (a state's first two entries) or `observation` (the whole state).
    pub goal: GoalForm,
    /// Share of value goals that are the state itself.
    pub value_p_cur: f64,
    /// Share of value goals later on the same trajectory, at a geometric offset.
    pub value_p_traj: f64,
    /// Share of value goals drawn from anywhere in the dataset.
    pub value_p_random: f64,
}

const DOCS: &[(&str, &str)] = &[
    ("goal", "goals: position (a state's first two entries) or observation (the whole goal state, OGBench's)"),
    ("value_p_cur", "share of value goals that are the state itself"),
    ("value_p_traj", "share of value goals later on the same trajectory (geometric offset, p = 1 - discount)"),
    ("value_p_random", "share of value goals drawn from anywhere in the dataset"),
];

impl Default for GcivlConfig {
    /// OGBench's GCIVL for AntMaze at QPHIL's policy size and step budget (256 x 2, batch
    /// 256, 16,000 updates); OGBench's learning rate 3e-4.
    fn default() -> Self {
        GcivlConfig {
            iql: IqlConfig {
                hidden: vec![256, 256],
                discount: 0.99,
                expectile: 0.9,
                beta: 10.0,
                polyak: 0.005,
                lr: 3e-4,
                batch: 256,
                steps: 16000,
                ensemble: 2,
                awr_clip: 100.0,
                actor_std: 1.0,
                learn_actor_std: false,
                value_activation: Activation::Gelu,
                actor_activation: Activation::Gelu,
                standardize: true,
                init: Init::Torch,
            },
            goal: GoalForm::Position,
            value_p_cur: 0.2,
            value_p_traj: 0.5,
            value_p_random: 0.3,
        }
    }
}

impl GcivlConfig {
    /// Reads settings (None: the defaults); missing keys keep the defaults, unknown keys and
    /// impossible values are refused.
    pub fn parse(text: Option<&str>) -> Result<GcivlConfig, String> {
        let c = match text {
            None => GcivlConfig::default(),
            Some(t) => crate::config::read_over_defaults(&GcivlConfig::default(), t)?,
        };
        c.iql.check().map_err(|e| format!("config: iql: {e}"))?;
        c.value_goals().check().map_err(|e| format!("config: {e}"))?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }

    /// Every setting, defaults included, with its one-line comment.
    pub fn documented(&self) -> String {
        let mut docs: Vec<(String, &str)> = DOCS.iter().map(|&(k, v)| (k.to_string(), v)).collect();
        docs.extend(IqlConfig::DOCS.iter().map(|&(k, v)| (format!("iql.{k}"), v)));
        crate::config::annotate(&crate::config::with_every_key(|| self.to_toml()), &docs).0
    }

    fn value_goals(&self) -> GoalMix {
        GoalMix {
            p_cur: self.value_p_cur,
            p_traj: self.value_p_traj,
            p_random: self.value_p_random,
            offset: Offset::Geometric { discount: self.iql.discount },
        }
    }
}

/// The checkpoint's name (the policy's tensors are `policy.value.*`, `policy.actor.*`).
const STAGE: &str = "policy";

/// Trains GCIVL into `opts.out` (one stage, `policy`).
pub fn train(
    dataset: &Dataset,
    config: &GcivlConfig,
    opts: &TrainOptions,
    observer: &mut (dyn TrainObserver + Send),
) -> Result<GoalPolicy, String> {
    let dir = RunDir::open(opts, KIND_NAME, &[STAGE], dataset, &config.to_toml())?;
    let settings = serde_json::to_value(config).expect("settings serialise");
    if let Some(bytes) = dir.reuse(STAGE, &settings, |line| observer.note(STAGE, line))? {
        return GoalPolicy::from_bytes(&bytes, STAGE).map_err(|e| format!("{STAGE}.safetensors: {e}"));
    }
    let goal_dim = config.goal.dims(dataset.obs_dim);
    let sampler = GoalSampler::new(dataset, goal_dim).map_err(|e| format!("gcivl: {e}"))?;
    let c = &config.iql;
    let norm = Standardizer::fit_if(c.standardize, &dataset.observations, dataset.obs_dim);
    let mut p = GoalPolicy::new(c, dataset.obs_dim, goal_dim, dataset.act_dim, norm, opts.seed);
    p.goal_pose = resting_pose(dataset)[..goal_dim].to_vec();
    let mut trainer = p.trainer();
    let (value_goals, actor_goals) = (config.value_goals(), GoalMix::actor_to_end());
    let mut rng = Rng::new(opts.seed ^ 0x6763_6976_6c00);
    let (mut vb, mut ab) = (GoalBatch::default(), GoalBatch::default());
    let update = |p: &mut GoalPolicy| {
        sampler.fill(dataset, c.batch, &value_goals, &mut rng, &mut vb);
        sampler.fill(dataset, c.batch, &actor_goals, &mut rng, &mut ab);
        p.update(&vb, &ab, &mut trainer)
    };
    let status = |m: &Metrics| {
        format!(
            "value loss {:.4}  actor loss {:.3}  V {:.1}",
            metric(m, "value/loss"),
            metric(m, "actor/loss"),
            metric(m, "value/v_mean")
        )
    };
    let to_bytes = |p: &GoalPolicy| p.to_bytes(STAGE);
    dir.train_stage(STAGE, &settings, c.steps, &mut p, observer, update, status, to_bytes)?;
    Ok(p)
}

impl GoalActor for GoalPolicy {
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
        GoalPolicy::act(self, obs, goals, &mut scratch.input, &mut scratch.cache, actions)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_print_with_comments_and_read_back() {
        let c = GcivlConfig::parse(Some("[iql]\nsteps = 5\n")).unwrap();
        assert_eq!((c.iql.steps, c.iql.expectile, c.iql.beta), (5, 0.9, 10.0), "missing keys keep GCIVL's defaults");
        let text = c.documented();
        assert!(text.contains("# AWR inverse temperature: weight exp(beta adv)\nbeta = 10.0\n"), "{text}");
        assert!(text.contains("# share of value goals drawn from anywhere in the dataset\nvalue_p_random = 0.3\n"));
        assert_eq!(GcivlConfig::parse(Some(&text)).unwrap(), c);
        assert!(GcivlConfig::parse(Some("value_p_cur = 0.9\n")).unwrap_err().contains("sum to 1"));
        assert!(GcivlConfig::parse(Some("[iql]\nbetta = 1.0\n")).unwrap_err().contains("betta"));
    }
}
