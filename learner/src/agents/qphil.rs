//! QPHIL (`qphil train qphil`): its settings and its four training stages in order, each
//! saved as a safetensors checkpoint in the run folder ([`RunDir`]), with its metrics
//! appended to `metrics.csv`; and the trained agent loaded back for evaluation.
//!
//! 1. `tokenizer`: the VQ-VAE (or the uniform grid) over the dataset's positions, and its
//!    landmark map (`tokenizer.safetensors`).
//! 2. `planner`: the dataset's episodes as collapsed landmark sequences, plus stitched ones
//!    when augmentation is on, teach the GPT planner (`planner.safetensors`).
//! 3. `landmark_policy`: IQL on (s_t, a_t, s_t+1) with the goal the first later landmark
//!    that differs from s_t's, given as its centroid or as the gateway into it
//!    (`landmark_goal`); reward -1 per step, the episode of that goal ending when s_t+1 is
//!    inside it (`landmark_policy.safetensors`).
//! 4. `goal_policy`: IQL toward positions, HIQL's way: value goals are the state itself
//!    (20%, reward 0 and the end), a state of the same trajectory a geometric number of
//!    steps later (50%) or a random dataset state (30%); actor goals are the state 1 to
//!    `actor_goal_horizon` steps later on the trajectory (`goal_policy.safetensors`).
//!
//! Every stage is deterministic given the seed (each stage draws from its own stream).
//! `--resume` keeps the stages whose checkpoint exists and was trained from the same
//! dataset (by a fingerprint of its contents), seed and stage settings, recorded beside it
//! in `STAGE.settings.json`; a stage can also be rerun alone (the ones before it must exist).
//! A tokenizer trained anew retrains the two stages that learn from its tokens (planner and
//! landmark policy) whatever their stamps say. Resuming is per stage: a stage interrupted
//! part-way starts again.

use std::path::Path;
use std::sync::Arc;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler, Offset};
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agents::{read_checkpoint, AgentOverrides, Kind, SlotPolicy, TrainedAgent};
use crate::iql::{GoalPolicy, IqlConfig, Standardizer};
use crate::landmark_relabel::LandmarkSampler;
use crate::landmarks::{dataset_tokens, LandmarkGoal, LandmarkMap, Landmarks, TrainedTokenizer};
use crate::navigation::{Agent, AgentConfig, Replan, SlotAgent};
use crate::nn::activation::Activation;
use crate::nn::init::Init;
use crate::planner::{Planner, PlannerConfig};
use crate::quantizer::{GridTokenizer, VqConfig, VqTokenizer};
use crate::run_dir::{metric, Metrics, Rows, RunDir, TrainObserver, TrainOptions};
use crate::sequences::{collapse, stitch, StitchConfig, StitchReport};

/// The kind's name, in `qphil train qphil` and in the run folder's `agent.json`.
pub const KIND_NAME: &str = "qphil";

/// Every setting of QPHIL with its one-line comment (`--print-config` prints them above
/// their defaults); the IQL policies' knobs are [`IqlConfig::DOCS`], under `landmark_policy`
/// and `goal_policy.iql`.
const DOCS: &[(&str, &str)] = &[
    (
        "landmark_goal",
        "the landmark policy's goal for a target landmark: centroid, or gateway (where the data enters it from the agent's landmark)",
    ),
    ("tokenizer.kind", "vq (QPHIL's VQ-VAE with the time-contrastive loss) or grid (the uniform grid ablation)"),
    ("tokenizer.grid_tokens", "cells of the grid tokenizer"),
    ("tokenizer.vq.codes", "codebook size K: the most landmarks there can be"),
    ("tokenizer.vq.latent", "width of the encoder's output and of each code"),
    ("tokenizer.vq.hidden", "hidden widths of the encoder (the decoder mirrors them)"),
    ("tokenizer.vq.commitment", "weight of the commitment term |z - sg(e(z))|^2"),
    ("tokenizer.vq.contrastive", "weight of the time-contrastive term"),
    ("tokenizer.vq.delta", "positives are at most this many steps apart on one trajectory; negatives farther"),
    ("tokenizer.vq.margin", "negatives closer than this in latent space are pushed apart"),
    ("tokenizer.vq.steps", "training steps"),
    ("tokenizer.vq.batch", "anchors per step (each with a positive and a negative)"),
    ("tokenizer.vq.lr", "Adam's learning rate"),
    ("tokenizer.vq.reseed_every", "codes unused this many steps are re-seeded at random encoder outputs"),
    ("tokenizer.vq.sample_tries", "draws per positive (and per negative) before the sampler settles"),
    ("augmentation.enabled", "stitch new landmark sequences from the dataset's (the paper's augmentation)"),
    ("augmentation.factor", "new sequences, as a multiple of the dataset's episode count"),
    ("augmentation.tries", "draws per new sequence before it counts as failed"),
    ("planner.layers", "transformer blocks of the GPT planner"),
    ("planner.dim", "model width"),
    ("planner.heads", "attention heads"),
    ("planner.context", "positions: the goal plus at most context - 1 plan landmarks"),
    ("planner.steps", "training steps"),
    ("planner.batch", "sequences per step"),
    ("planner.lr", "AdamW's learning rate"),
    ("planner.weight_decay", "AdamW's weight decay"),
    ("planner.temperature", "0: greedy decoding; above 0: sampling at this temperature"),
    ("planner.clip_norm", "global gradient-norm clip"),
    ("goal_policy.actor_goal_horizon", "actor goals lie 1 to this many steps ahead on the trajectory"),
    ("goal_policy.value_p_cur", "share of value goals that are the state itself"),
    (
        "goal_policy.value_p_traj",
        "share of value goals later on the same trajectory (geometric offset, p = 1 - discount)",
    ),
    ("goal_policy.value_p_random", "share of value goals drawn from anywhere in the dataset"),
    ("agent.replan", "replanning off the plan: off (the paper's), 1 (one greedy plan) or 10 (shortest of 10 samples)"),
    ("agent.constrain_plans", "decode only landmark pairs the dataset steps between (qphil's option)"),
    ("agent.keep_goal_policy", "once inside the goal's landmark, keep the goal policy even if the agent drifts out"),
    (
        "agent.step_back",
        "back in an earlier landmark of its plan, target the one after it (off: the one after the furthest reached)",
    ),
    (
        "agent.approach_step",
        "farther than this many metres from the goal, the goal policy aims this far along the line to it (0: at the goal)",
    ),
];

/// The IQL settings of both of QPHIL's policies.
fn iql_defaults() -> IqlConfig {
    IqlConfig {
        hidden: vec![256, 256],
        discount: 0.99,
        expectile: 0.7,
        beta: 3.0,
        polyak: 0.005,
        lr: 1e-3,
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
    }
}

impl Default for QphilConfig {
    /// QPHIL's defaults, every value in this one place (each knob's comment is in [`DOCS`];
    /// `qphil train qphil --print-config` prints both).
    fn default() -> Self {
        QphilConfig {
            landmark_goal: LandmarkGoal::Centroid,
            tokenizer: TokenizerConfig {
                kind: "vq".into(),
                grid_tokens: 48,
                vq: VqConfig {
                    codes: 48,
                    latent: 8,
                    hidden: vec![128, 128],
                    commitment: 0.25,
                    contrastive: 10.0,
                    delta: 15,
                    margin: 1.0,
                    steps: 3000,
                    batch: 256,
                    lr: 1e-3,
                    reseed_every: 250,
                    sample_tries: 8,
                },
            },
            augmentation: AugmentConfig { enabled: true, factor: 4.0, tries: 20 },
            planner: PlannerConfig {
                layers: 2,
                dim: 64,
                heads: 4,
                context: 32,
                steps: 2000,
                batch: 64,
                lr: 1e-3,
                weight_decay: 0.01,
                temperature: 0.0,
                clip_norm: 1.0,
            },
            landmark_policy: iql_defaults(),
            goal_policy: GoalPolicyConfig {
                iql: iql_defaults(),
                actor_goal_horizon: 25,
                value_p_cur: 0.2,
                value_p_traj: 0.5,
                value_p_random: 0.3,
            },
            agent: AgentConfig {
                replan: Replan::Off,
                constrain_plans: false,
                keep_goal_policy: false,
                step_back: false,
                approach_step: 0.0,
            },
        }
    }
}

/// [`DOCS`] with the IQL knobs of both policies.
fn docs() -> Vec<(String, &'static str)> {
    let mut d: Vec<(String, &'static str)> = DOCS.iter().map(|&(k, v)| (k.to_string(), v)).collect();
    for prefix in ["landmark_policy", "goal_policy.iql"] {
        d.extend(IqlConfig::DOCS.iter().map(|&(k, v)| (format!("{prefix}.{k}"), v)));
    }
    d
}

/// QPHIL in the registry of agent kinds.
pub const KIND: Kind = Kind {
    name: KIND_NAME,
    about: "QPHIL: tokenizer, planner, landmark policy, goal policy, in order",
    stages: &["tokenizer", "planner", "landmark_policy", "goal_policy"],
    train: |dataset, config, opts, observer| {
        let config = match config {
            Some(text) => QphilConfig::from_toml(text)?,
            None => QphilConfig::default(),
        };
        train(dataset, &config, opts, observer).map(|_| ())
    },
    print_config: |text| Ok(text.map(QphilConfig::from_toml).transpose()?.unwrap_or_default().documented()),
    load: |dir, overrides| Ok(Arc::new(Trained::load(dir, overrides)?)),
};

/// Which tokenizer, and its settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenizerConfig {
    /// `vq` (QPHIL's) or `grid` (the ablation).
    pub kind: String,
    /// Cells of the grid tokenizer.
    pub grid_tokens: usize,
    pub vq: VqConfig,
}

/// Stitching augmentation of the planner's sequences.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    pub enabled: bool,
    /// New sequences, as a multiple of the dataset's episode count.
    pub factor: f64,
    pub tries: usize,
}

/// The goal policy's relabelling beyond IQL's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalPolicyConfig {
    pub iql: IqlConfig,
    pub actor_goal_horizon: usize,
    #[serde(skip_serializing_if = "p_cur_is_default")]
    pub value_p_cur: f64,
    #[serde(skip_serializing_if = "p_traj_is_default")]
    pub value_p_traj: f64,
    #[serde(skip_serializing_if = "p_random_is_default")]
    pub value_p_random: f64,
}

fn landmark_goal_is_default(v: &LandmarkGoal) -> bool {
    crate::config::hide(*v == LandmarkGoal::Centroid)
}
fn p_cur_is_default(v: &f64) -> bool {
    crate::config::hide(*v == 0.2)
}
fn p_traj_is_default(v: &f64) -> bool {
    crate::config::hide(*v == 0.5)
}
fn p_random_is_default(v: &f64) -> bool {
    crate::config::hide(*v == 0.3)
}

impl GoalPolicyConfig {
    /// The value goals' mix: these shares, trajectory goals at geometric offsets.
    pub fn value_goals(&self) -> GoalMix {
        GoalMix {
            p_cur: self.value_p_cur,
            p_traj: self.value_p_traj,
            p_random: self.value_p_random,
            offset: Offset::Geometric { discount: self.iql.discount },
        }
    }
}

/// Every setting of a QPHIL training run (`--config FILE.toml`; missing keys keep the
/// defaults of [`QphilConfig::default`], unknown keys are refused).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QphilConfig {
    #[serde(skip_serializing_if = "landmark_goal_is_default")]
    pub landmark_goal: LandmarkGoal,
    pub tokenizer: TokenizerConfig,
    pub augmentation: AugmentConfig,
    pub planner: PlannerConfig,
    pub landmark_policy: IqlConfig,
    pub goal_policy: GoalPolicyConfig,
    pub agent: AgentConfig,
}

impl QphilConfig {
    /// Reads settings (missing keys keep their defaults) and refuses unknown keys and values
    /// no run can use.
    pub fn from_toml(text: &str) -> Result<QphilConfig, String> {
        let c = crate::config::read_over_defaults(&QphilConfig::default(), text)?;
        c.landmark_policy.check().map_err(|e| format!("config: landmark_policy: {e}"))?;
        c.goal_policy.iql.check().map_err(|e| format!("config: goal_policy.iql: {e}"))?;
        c.goal_policy.value_goals().check().map_err(|e| format!("config: goal_policy: {e}"))?;
        c.agent.check().map_err(|e| format!("config: agent: {e}"))?;
        Ok(c)
    }
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }

    /// Every setting, defaults included, each with its one-line comment ([`DOCS`]).
    pub fn documented(&self) -> String {
        crate::config::annotate(&crate::config::with_every_key(|| self.to_toml()), &docs()).0
    }
}

/// The stages, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    Tokenizer,
    Planner,
    LandmarkPolicy,
    GoalPolicy,
}

impl Stage {
    pub const ALL: [Stage; 4] = [Stage::Tokenizer, Stage::Planner, Stage::LandmarkPolicy, Stage::GoalPolicy];
    pub fn name(self) -> &'static str {
        match self {
            Stage::Tokenizer => "tokenizer",
            Stage::Planner => "planner",
            Stage::LandmarkPolicy => "landmark_policy",
            Stage::GoalPolicy => "goal_policy",
        }
    }
    pub fn file(self) -> String {
        format!("{}.safetensors", self.name())
    }
    fn settings(self, c: &QphilConfig) -> serde_json::Value {
        match self {
            Stage::Tokenizer => serde_json::to_value(&c.tokenizer).unwrap(),
            Stage::Planner => serde_json::json!({"planner": c.planner, "augmentation": c.augmentation}),
            // The bare IQL settings while the goal is the centroid, as before the choice
            // existed, so earlier runs' stamps still match.
            Stage::LandmarkPolicy => match c.landmark_goal {
                LandmarkGoal::Centroid => serde_json::to_value(&c.landmark_policy).unwrap(),
                g => serde_json::json!({"iql": c.landmark_policy, "landmark_goal": g}),
            },
            Stage::GoalPolicy => serde_json::to_value(&c.goal_policy).unwrap(),
        }
    }
}

/// The per-stage seed: one stream per stage from the run's seed.
fn stage_seed(seed: u64, stage: Stage) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (stage as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// What every stage needs: the inputs, the run folder and the (shared) observer.
struct Run<'a> {
    dataset: &'a Dataset,
    config: &'a QphilConfig,
    seed: u64,
    dir: &'a RunDir,
    observer: std::sync::Mutex<&'a mut (dyn TrainObserver + Send)>,
}

impl Run<'_> {
    fn note(&self, stage: Stage, line: &str) {
        self.observer.lock().unwrap().note(stage.name(), line);
    }
    fn progress(&self, stage: Stage, step: usize, total: usize, status: &str) {
        self.observer.lock().unwrap().progress(stage.name(), step, total, status);
    }
    fn seed(&self, stage: Stage) -> u64 {
        stage_seed(self.seed, stage)
    }

    /// The stage's earlier checkpoint, when it is to be kept.
    fn reuse(&self, stage: Stage) -> Result<Option<Vec<u8>>, String> {
        self.dir.reuse(stage.name(), &stage.settings(self.config), |line| self.note(stage, line))
    }

    /// [`Run::reuse`] for a stage that learns from the tokens: never kept when the tokenizer
    /// was trained anew in this run.
    fn reuse_after_tokens(&self, stage: Stage, tokens_kept: bool) -> Result<Option<Vec<u8>>, String> {
        if tokens_kept {
            return self.reuse(stage);
        }
        self.note(stage, "trained anew, as the tokenizer was");
        Ok(None)
    }

    fn save(&self, stage: Stage, bytes: &[u8], rows: &Rows) -> Result<(), String> {
        self.dir.save(stage.name(), &stage.settings(self.config), bytes, rows)
    }
}

/// Runs the stages (see the module comment): the tokenizer first, then the planner and the
/// two policies side by side on their own threads (they depend only on the tokenizer).
/// Returns the trained agent.
pub fn train(
    dataset: &Dataset,
    config: &QphilConfig,
    opts: &TrainOptions,
    observer: &mut (dyn TrainObserver + Send),
) -> Result<Agent, String> {
    if dataset.obs_dim < 2 || dataset.is_empty() {
        return Err("dataset: needs observations with a position (x, y) first".into());
    }
    let names = Stage::ALL.map(Stage::name);
    let dir = RunDir::open(opts, KIND_NAME, &names, dataset, &config.to_toml())?;
    let run = Run { dataset, config, seed: opts.seed, dir: &dir, observer: std::sync::Mutex::new(observer) };
    let mut rows = Rows::default();
    let (landmarks, tokenizer_kept) = tokenizer_stage(&run, &mut rows)?;
    // The planner and the landmark policy learn from the tokens: a tokenizer trained anew
    // (its settings changed, or it had no checkpoint) retrains them too.
    let tokens_kept = tokenizer_kept || !run.dir.resumes();
    let tokens = dataset_tokens(dataset, &landmarks.tokenizer);
    let norm = Standardizer::fit(&dataset.observations, dataset.obs_dim);
    let mut r = [Rows::default(), Rows::default(), Rows::default()];
    let [r1, r2, r3] = &mut r;
    let (planner, landmark_policy, goal_policy) = std::thread::scope(|scope| {
        let p = scope.spawn(|| planner_stage(&run, &tokens, &landmarks, tokens_kept, r1));
        let l = scope.spawn(|| landmark_stage(&run, &tokens, &landmarks, &norm, tokens_kept, r2));
        let g = goal_stage(&run, &norm, r3);
        (p.join().expect("planner thread"), l.join().expect("landmark policy thread"), g)
    });
    let (planner, landmark_policy, goal_policy) = (planner?, landmark_policy?, goal_policy?);
    dir.finish_snapshots()?;
    Ok(Agent {
        landmarks,
        planner,
        landmark_policy,
        goal_policy,
        landmark_goal: config.landmark_goal,
        config: config.agent.clone(),
    })
}

/// The landmarks, and whether they were kept from an earlier run.
fn tokenizer_stage(run: &Run, rows: &mut Rows) -> Result<(Landmarks, bool), String> {
    let stage = Stage::Tokenizer;
    if let Some(bytes) = run.reuse(stage)? {
        let mut l = Landmarks::from_bytes(&bytes).map_err(|e| format!("{}: {e}", stage.file()))?;
        if !l.map.has_gateways() {
            // Written before gateways were kept: add them from the same data (the stamp
            // says it is the same dataset), checking the rest of the map comes out equal.
            let tokens = dataset_tokens(run.dataset, &l.tokenizer);
            let map = LandmarkMap::new(run.dataset, &tokens, crate::quantizer::Tokenizer::tokens(&l.tokenizer));
            if (&map.centroids, &map.counts, &map.edges) != (&l.map.centroids, &l.map.counts, &l.map.edges) {
                return Err(format!("{}: its landmark map does not match the dataset's", stage.file()));
            }
            l.map = map;
            run.dir.replace_checkpoint(stage.name(), &l.to_bytes())?;
            run.note(stage, "gateways added to the kept checkpoint");
        }
        return Ok((l, true));
    }
    let (dataset, tc) = (run.dataset, &run.config.tokenizer);
    let tokenizer = match tc.kind.as_str() {
        "vq" => {
            let total = tc.vq.steps;
            run.progress(stage, 0, total, "started");
            let t = VqTokenizer::train(dataset, &tc.vq, run.seed(stage), (total / 50).max(1), |p| {
                run.progress(stage, p.step, total, &format!("loss {:.4}  codes used {}", p.losses.total, p.codes_used));
                for (name, v) in [
                    ("loss", p.losses.total),
                    ("reconstruction", p.losses.reconstruction),
                    ("codebook", p.losses.codebook),
                    ("pull", p.losses.pull),
                    ("push", p.losses.push),
                    ("codes_used", p.codes_used as f64),
                    ("codes_reseeded", p.reseeded as f64),
                ] {
                    rows.add(p.step, name, v);
                }
            })?;
            TrainedTokenizer::Vq(t)
        }
        "grid" => TrainedTokenizer::Grid(GridTokenizer::for_dataset(dataset, tc.grid_tokens)?),
        other => return Err(format!("tokenizer kind `{other}`: expected vq or grid")),
    };
    let tokens = dataset_tokens(dataset, &tokenizer);
    let k = crate::quantizer::Tokenizer::tokens(&tokenizer);
    let map = LandmarkMap::new(dataset, &tokens, k);
    rows.add(tc.vq.steps, "landmarks_used", map.used() as f64);
    run.note(stage, &format!("{} of {k} tokens used by the dataset, {} landmark edges", map.used(), map.edges.len()));
    let l = Landmarks { tokenizer, map };
    run.save(stage, &l.to_bytes(), rows)?;
    Ok((l, false))
}

/// The planner's training sequences: each episode of `dataset` as its collapsed landmark
/// sequence (`tokens` per row), plus the stitched ones when `augmentation` is on (drawn with
/// `seed`; the report says how many were made).
pub fn planner_sequences(
    dataset: &Dataset,
    tokens: &[u32],
    augmentation: &AugmentConfig,
    seed: u64,
) -> (Vec<Vec<u32>>, Option<StitchReport>) {
    let mut seqs: Vec<Vec<u32>> = dataset.episodes().into_iter().map(|r| collapse(&tokens[r])).collect();
    if !augmentation.enabled {
        return (seqs, None);
    }
    let count = (augmentation.factor * seqs.len() as f64).round() as usize;
    let (more, report) = stitch(&seqs, &StitchConfig { count, tries: augmentation.tries, seed });
    seqs.extend(more);
    (seqs, Some(report))
}

fn planner_stage(
    run: &Run,
    tokens: &[u32],
    landmarks: &Landmarks,
    tokens_kept: bool,
    rows: &mut Rows,
) -> Result<Planner, String> {
    let stage = Stage::Planner;
    if let Some(bytes) = run.reuse_after_tokens(stage, tokens_kept)? {
        return Planner::from_bytes(&bytes).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let config = run.config;
    let (seqs, report) = planner_sequences(run.dataset, tokens, &config.augmentation, run.seed(stage) ^ 1);
    if let Some(report) = report {
        run.note(
            stage,
            &format!(
                "stitching: {} sequences before, {} made, {} failed, {} after",
                report.before,
                report.made,
                report.failed,
                seqs.len()
            ),
        );
        rows.add(0, "sequences_before", report.before as f64);
        rows.add(0, "sequences_after", seqs.len() as f64);
    } else {
        run.note(stage, &format!("{} sequences (no augmentation)", seqs.len()));
    }
    let k = crate::quantizer::Tokenizer::tokens(&landmarks.tokenizer);
    let mut p = Planner::new(&config.planner, k, run.seed(stage))?;
    let total = config.planner.steps;
    run.progress(stage, 0, total, "started");
    p.train(&seqs, run.seed(stage) ^ 2, (total / 50).max(1), |r| {
        run.progress(stage, r.step, total, &format!("loss {:.3}  next-token accuracy {:.3}", r.loss, r.accuracy));
        rows.add(r.step, "loss", r.loss);
        rows.add(r.step, "next_token_accuracy", r.accuracy);
    })?;
    run.save(stage, &p.to_bytes(), rows)?;
    Ok(p)
}

fn landmark_stage(
    run: &Run,
    tokens: &[u32],
    landmarks: &Landmarks,
    norm: &Standardizer,
    tokens_kept: bool,
    rows: &mut Rows,
) -> Result<GoalPolicy, String> {
    let stage = Stage::LandmarkPolicy;
    if let Some(bytes) = run.reuse_after_tokens(stage, tokens_kept)? {
        return GoalPolicy::from_bytes(&bytes, stage.name()).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let dataset = run.dataset;
    let sampler = LandmarkSampler::new(dataset, tokens, landmarks, run.config.landmark_goal);
    if sampler.rows.is_empty() {
        return Err("landmark policy: no dataset step has a later landmark (one landmark only?)".into());
    }
    run.note(stage, &format!("{} steps with a next landmark", sampler.rows.len()));
    let c = &run.config.landmark_policy;
    c.check().map_err(|e| format!("landmark_policy: {e}"))?;
    let norm = if c.standardize { norm.clone() } else { Standardizer::identity(dataset.obs_dim) };
    let mut p = GoalPolicy::new(c, dataset.obs_dim, 2, dataset.act_dim, norm, run.seed(stage));
    let mut trainer = p.trainer();
    let mut rng = Rng::new(run.seed(stage) ^ 3);
    let mut batch = GoalBatch::default();
    let every = (c.steps / 50).max(1);
    run.progress(stage, 0, c.steps, "started");
    for step in 0..c.steps {
        sampler.fill(dataset, c.batch, &mut rng, &mut batch);
        let l = p.update(&batch, &batch, &mut trainer);
        if (step + 1) % every == 0 || step + 1 == c.steps {
            report_iql(run, stage, step + 1, c.steps, &l, rows);
        }
        run.dir.snapshot(stage.name(), step + 1, c.steps, || p.to_bytes(stage.name()))?;
    }
    run.save(stage, &p.to_bytes(stage.name()), rows)?;
    Ok(p)
}

fn goal_stage(run: &Run, norm: &Standardizer, rows: &mut Rows) -> Result<GoalPolicy, String> {
    let stage = Stage::GoalPolicy;
    if let Some(bytes) = run.reuse(stage)? {
        return GoalPolicy::from_bytes(&bytes, stage.name()).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let dataset = run.dataset;
    let gc = &run.config.goal_policy;
    let c = &gc.iql;
    let sampler = GoalSampler::new(dataset, 2).map_err(|e| format!("goal policy: {e}"))?;
    let (value_goals, actor_goals) = (gc.value_goals(), GoalMix::actor_within(gc.actor_goal_horizon));
    value_goals.check().map_err(|e| format!("goal_policy: {e}"))?;
    c.check().map_err(|e| format!("goal_policy.iql: {e}"))?;
    let norm = if c.standardize { norm.clone() } else { Standardizer::identity(dataset.obs_dim) };
    let mut p = GoalPolicy::new(c, dataset.obs_dim, 2, dataset.act_dim, norm, run.seed(stage));
    let mut trainer = p.trainer();
    let mut rng = Rng::new(run.seed(stage) ^ 4);
    let (mut vb, mut ab) = (GoalBatch::default(), GoalBatch::default());
    let every = (c.steps / 50).max(1);
    run.progress(stage, 0, c.steps, "started");
    for step in 0..c.steps {
        sampler.fill(dataset, c.batch, &value_goals, &mut rng, &mut vb);
        sampler.fill(dataset, c.batch, &actor_goals, &mut rng, &mut ab);
        let l = p.update(&vb, &ab, &mut trainer);
        if (step + 1) % every == 0 || step + 1 == c.steps {
            report_iql(run, stage, step + 1, c.steps, &l, rows);
        }
        run.dir.snapshot(stage.name(), step + 1, c.steps, || p.to_bytes(stage.name()))?;
    }
    run.save(stage, &p.to_bytes(stage.name()), rows)?;
    Ok(p)
}

fn report_iql(run: &Run, stage: Stage, step: usize, total: usize, metrics: &Metrics, rows: &mut Rows) {
    let status = format!(
        "value loss {:.4}  actor loss {:.3}  V {:.1}",
        metric(metrics, "value/loss"),
        metric(metrics, "actor/loss"),
        metric(metrics, "value/v_mean")
    );
    run.progress(stage, step, total, &status);
    rows.extend(step, metrics);
}

/// Loads a trained agent from the checkpoints in `dir` (its `config.toml` gives the agent's
/// run-time settings).
pub fn load_agent(dir: &Path) -> Result<Agent, String> {
    let policy = |stage: Stage| read_checkpoint(dir, stage.name(), |b| GoalPolicy::from_bytes(b, stage.name()));
    let landmarks = read_checkpoint(dir, Stage::Tokenizer.name(), Landmarks::from_bytes)?;
    let planner = read_checkpoint(dir, Stage::Planner.name(), Planner::from_bytes)?;
    let (landmark_policy, goal_policy) = (policy(Stage::LandmarkPolicy)?, policy(Stage::GoalPolicy)?);
    let k = crate::quantizer::Tokenizer::tokens(&landmarks.tokenizer);
    if planner.landmarks != k {
        return Err(format!("{}: the planner knows {} landmarks, the tokenizer {k}", dir.display(), planner.landmarks));
    }
    if landmark_policy.obs_dim != goal_policy.obs_dim || landmark_policy.act_dim != goal_policy.act_dim {
        return Err(format!(
            "{}: the landmark and goal policies were trained on different state or action sizes",
            dir.display()
        ));
    }
    let (landmark_goal, config) = match std::fs::read_to_string(dir.join("config.toml")) {
        Ok(text) => {
            let c = QphilConfig::from_toml(&text)?;
            (c.landmark_goal, c.agent)
        }
        Err(_) => (LandmarkGoal::default(), AgentConfig::default()),
    };
    if landmark_goal == LandmarkGoal::Gateway && !landmarks.map.has_gateways() {
        return Err(format!(
            "{}: the landmark policy was trained toward gateways, but tokenizer.safetensors has none \
             (written before gateways were kept; `qphil train qphil --resume` on the same data adds them)",
            dir.display()
        ));
    }
    Ok(Agent { landmarks, planner, landmark_policy, goal_policy, landmark_goal, config })
}

/// A trained QPHIL agent for evaluation: the agent of a run folder with the evaluation's
/// overrides applied.
pub struct Trained {
    pub agent: Arc<Agent>,
    dir: String,
}

impl Trained {
    /// The agent in `dir` ([`load_agent`]), `overrides` applied.
    pub fn load(dir: &Path, overrides: &AgentOverrides) -> Result<Trained, String> {
        let mut agent = load_agent(dir)?;
        overrides.apply(&mut agent.config)?;
        Ok(Trained { agent: Arc::new(agent), dir: dir.display().to_string() })
    }
}

impl TrainedAgent for Trained {
    fn obs_dim(&self) -> usize {
        self.agent.goal_policy.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.agent.goal_policy.act_dim
    }
    fn describe(&self) -> String {
        self.agent.config.describe(&self.dir)
    }
    fn policy(self: Arc<Self>, slots: usize, seed: u64) -> Box<dyn SlotPolicy> {
        Box::new(SlotAgent::new(self.agent.clone(), slots, seed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_registry_names_the_stages_in_order() {
        assert_eq!(KIND.stages, Stage::ALL.map(Stage::name));
    }

    #[test]
    fn every_setting_is_printed_with_its_comment_and_reads_back() {
        let c = QphilConfig { planner: PlannerConfig { steps: 7, ..Default::default() }, ..Default::default() };
        let full = crate::config::with_every_key(|| c.to_toml());
        let (text, undocumented) = crate::config::annotate(&full, &docs());
        assert!(undocumented.is_empty(), "settings without a comment: {undocumented:?}");
        assert_eq!(text, c.documented());
        assert!(text.contains("# global gradient-norm clip\nclip_norm = 1.0\n"), "{text}");
        assert!(text.contains("steps = 7"));
        assert_eq!(QphilConfig::from_toml(&text).unwrap(), c, "the printed settings read back");
        // Every documented key is a setting.
        for (k, _) in docs() {
            match k.rsplit_once('.') {
                Some((section, key)) => {
                    assert!(full.contains(&format!("[{section}]\n")) && full.contains(&format!("\n{key} = ")), "{k}")
                }
                None => assert!(full.starts_with(&format!("{k} = ")), "top-level {k}"),
            }
        }
    }

    #[test]
    fn settings_read_from_toml_and_refuse_unknown_keys() {
        let c = QphilConfig::from_toml("[planner]\nsteps = 5\n[goal_policy.iql]\nbeta = 1.0\n").unwrap();
        assert_eq!(c.planner.steps, 5);
        assert_eq!(c.planner.dim, PlannerConfig::default().dim, "missing keys keep their defaults");
        assert_eq!(c.goal_policy.iql.beta, 1.0);
        assert_eq!(QphilConfig::from_toml(&c.to_toml()).unwrap(), c, "round trip");
        let e = QphilConfig::from_toml("[planer]\nsteps = 5\n").unwrap_err();
        assert!(e.contains("planer"), "{e}");
    }
}
