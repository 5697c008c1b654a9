//! Training QPHIL: its four stages in order, each saved as a safetensors checkpoint in the
//! output folder, with its metrics appended to `metrics.csv`.
//!
//! 1. `tokenizer`: the VQ-VAE (or the uniform grid) over the dataset's positions, and its
//!    landmark map (`tokenizer.safetensors`).
//! 2. `planner`: the dataset's episodes as collapsed landmark sequences, plus stitched ones
//!    when augmentation is on, teach the GPT planner (`planner.safetensors`).
//! 3. `landmark_policy`: IQL on (s_t, a_t, s_t+1) with the goal the centroid of the first
//!    later landmark that differs from s_t's; reward -1 per step, the episode of that goal
//!    ending when s_t+1 is inside it (`landmark_policy.safetensors`).
//! 4. `goal_policy`: IQL toward positions, HIQL's way: value goals are the state itself
//!    (20%, reward 0 and the end), a state of the same trajectory a geometric number of
//!    steps later (50%) or a random dataset state (30%); actor goals are the state 1 to
//!    `actor_goal_horizon` steps later on the trajectory (`goal_policy.safetensors`).
//!
//! Every stage is deterministic given the seed (each stage draws from its own stream).
//! `--resume` keeps the stages whose checkpoint exists and was trained from the same
//! dataset (by a fingerprint of its contents), seed and stage settings, recorded beside it
//! in `STAGE.settings.json`; a stage can also be rerun alone (the ones before it must exist).
//! Resuming is per stage: a stage interrupted part-way starts again.

use std::io::Write;
use std::path::{Path, PathBuf};

use qphil_data::dataset::Dataset;
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentConfig};
use crate::iql::{GoalPolicy, IqlConfig, Standardizer};
use crate::planner::{Planner, PlannerConfig};
use crate::quantizer::{
    dataset_tokens, GridTokenizer, LandmarkMap, Landmarks, TrainedTokenizer, VqConfig, VqTokenizer,
};
use crate::sequences::{collapse, landmark_targets, stitch, StitchConfig};
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler};

/// Which tokenizer, and its settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TokenizerConfig {
    /// `vq` (QPHIL's) or `grid` (the ablation).
    pub kind: String,
    /// Cells of the grid tokenizer.
    pub grid_tokens: usize,
    pub vq: VqConfig,
}

impl Default for TokenizerConfig {
    fn default() -> Self {
        TokenizerConfig { kind: "vq".into(), grid_tokens: 48, vq: VqConfig::default() }
    }
}

/// Stitching augmentation of the planner's sequences.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    pub enabled: bool,
    /// New sequences, as a multiple of the dataset's episode count.
    pub factor: f64,
    pub tries: usize,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig { enabled: true, factor: 4.0, tries: 20 }
    }
}

/// The goal policy's relabelling beyond IQL's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalPolicyConfig {
    pub iql: IqlConfig,
    pub actor_goal_horizon: usize,
}

impl Default for GoalPolicyConfig {
    fn default() -> Self {
        GoalPolicyConfig { iql: IqlConfig::default(), actor_goal_horizon: 25 }
    }
}

/// Every setting of a QPHIL training run (`--config FILE.toml`; missing keys keep these
/// defaults, unknown keys are refused).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct QphilConfig {
    pub tokenizer: TokenizerConfig,
    pub augmentation: AugmentConfig,
    pub planner: PlannerConfig,
    pub landmark_policy: IqlConfig,
    pub goal_policy: GoalPolicyConfig,
    pub agent: AgentConfig,
}

impl QphilConfig {
    pub fn from_toml(text: &str) -> Result<QphilConfig, String> {
        toml::from_str(text).map_err(|e| format!("config: {e}"))
    }
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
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
    pub fn parse(s: &str) -> Result<Stage, String> {
        Stage::ALL
            .into_iter()
            .find(|st| st.name() == s)
            .ok_or_else(|| format!("stage `{s}`: expected tokenizer, planner, landmark_policy or goal_policy"))
    }
    pub fn file(self) -> String {
        format!("{}.safetensors", self.name())
    }
    fn settings(self, c: &QphilConfig) -> serde_json::Value {
        match self {
            Stage::Tokenizer => serde_json::to_value(&c.tokenizer).unwrap(),
            Stage::Planner => serde_json::json!({"planner": c.planner, "augmentation": c.augmentation}),
            Stage::LandmarkPolicy => serde_json::to_value(&c.landmark_policy).unwrap(),
            Stage::GoalPolicy => serde_json::to_value(&c.goal_policy).unwrap(),
        }
    }
}

/// What the caller sees of a run: progress per stage and notes (counts, skips).
pub trait TrainObserver {
    fn progress(&mut self, stage: Stage, step: usize, total: usize, status: &str);
    fn note(&mut self, stage: Stage, line: &str);
}

/// How to run [`train`].
pub struct TrainOptions {
    pub out: PathBuf,
    pub seed: u64,
    pub resume: bool,
    /// Rerun this stage alone.
    pub only: Option<Stage>,
}

/// Writes `bytes` to `path` through a temporary name in the same folder (this process's
/// own), flushed to disk before it is renamed into place, so a killed run or a full disk
/// never leaves a half-written file under the final name; the temporary file is removed
/// when the write fails.
pub fn save_atomically(path: &Path, bytes: &[u8]) -> Result<(), String> {
    use std::io::Write as _;
    let name = path.file_name().ok_or_else(|| format!("{} has no file name", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(format!("writing {}: {e}", tmp.display()));
    }
    std::fs::rename(&tmp, path).map_err(|e| format!("renaming {} to {}: {e}", tmp.display(), path.display()))
}

struct Metrics {
    file: std::fs::File,
}

impl Metrics {
    fn open(dir: &Path) -> Result<Metrics, String> {
        let path = dir.join("metrics.csv");
        let fresh = !path.exists();
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        if fresh {
            writeln!(file, "stage,step,metric,value").map_err(|e| e.to_string())?;
        }
        Ok(Metrics { file })
    }
    fn write(&mut self, stage: Stage, rows: &Rows) -> Result<(), String> {
        for (step, metric, value) in &rows.0 {
            writeln!(self.file, "{},{step},{metric},{value}", stage.name()).map_err(|e| format!("metrics.csv: {e}"))?;
        }
        self.file.flush().map_err(|e| format!("metrics.csv: {e}"))
    }
}

/// A fingerprint of a dataset's contents (FNV-1a over its observations, actions and
/// terminals), so that a checkpoint is kept only for the data it was trained on.
fn fingerprint(dataset: &Dataset) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in dataset.observations.iter().chain(&dataset.actions).chain(&dataset.terminals) {
        for b in v.to_bits().to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{h:016x}:{}", dataset.len())
}

/// What a stage's checkpoint was trained from: dataset, seed and the stage's settings.
fn stamp(dataset: &Dataset, stage: Stage, config: &QphilConfig, seed: u64) -> serde_json::Value {
    serde_json::json!({"dataset": fingerprint(dataset), "seed": seed, "settings": stage.settings(config)})
}

/// A stage's checkpoint, if it exists and was trained from this dataset with these settings
/// and seed.
fn existing(
    dir: &Path,
    dataset: &Dataset,
    stage: Stage,
    config: &QphilConfig,
    seed: u64,
) -> Result<Option<Vec<u8>>, String> {
    let path = dir.join(stage.file());
    let Ok(bytes) = std::fs::read(&path) else { return Ok(None) };
    let stamp_file = dir.join(format!("{}.settings.json", stage.name()));
    let want = stamp(dataset, stage, config, seed);
    let have: Option<serde_json::Value> = std::fs::read(&stamp_file).ok().and_then(|b| serde_json::from_slice(&b).ok());
    Ok(if have.as_ref() == Some(&want) { Some(bytes) } else { None })
}

fn save_stage(
    dir: &Path,
    dataset: &Dataset,
    stage: Stage,
    config: &QphilConfig,
    seed: u64,
    bytes: &[u8],
) -> Result<(), String> {
    save_atomically(&dir.join(stage.file()), bytes)?;
    let want = stamp(dataset, stage, config, seed);
    save_atomically(&dir.join(format!("{}.settings.json", stage.name())), want.to_string().as_bytes())
}

/// The per-stage seed: one stream per stage from the run's seed.
fn stage_seed(seed: u64, stage: Stage) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (stage as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// One stage's metric rows, written to `metrics.csv` in stage order once the stages are done.
#[derive(Default)]
struct Rows(Vec<(usize, &'static str, f64)>);

impl Rows {
    fn add(&mut self, step: usize, name: &'static str, value: f64) {
        self.0.push((step, name, value));
    }
}

/// What every stage needs: the inputs, the options and the (shared) observer.
struct Run<'a> {
    dataset: &'a Dataset,
    config: &'a QphilConfig,
    opts: &'a TrainOptions,
    observer: std::sync::Mutex<&'a mut (dyn TrainObserver + Send)>,
}

impl Run<'_> {
    fn note(&self, stage: Stage, line: &str) {
        self.observer.lock().unwrap().note(stage, line);
    }
    fn progress(&self, stage: Stage, step: usize, total: usize, status: &str) {
        self.observer.lock().unwrap().progress(stage, step, total, status);
    }
    fn seed(&self, stage: Stage) -> u64 {
        stage_seed(self.opts.seed, stage)
    }

    /// The stage's earlier checkpoint, when it is to be kept.
    fn reuse(&self, stage: Stage) -> Result<Option<Vec<u8>>, String> {
        let (dir, only) = (&self.opts.out, self.opts.only);
        if only == Some(stage) {
            return Ok(None);
        }
        if only.is_some() || self.opts.resume {
            let found = existing(dir, self.dataset, stage, self.config, self.opts.seed)?;
            if found.is_none() && only.is_some_and(|o| o > stage) {
                return Err(format!(
                    "stage {} has no checkpoint trained with these settings in {}: train it first",
                    stage.name(),
                    dir.display()
                ));
            }
            if found.is_some() {
                self.note(stage, "kept from an earlier run");
            }
            return Ok(found);
        }
        Ok(None)
    }

    fn save(&self, stage: Stage, bytes: &[u8]) -> Result<(), String> {
        save_stage(&self.opts.out, self.dataset, stage, self.config, self.opts.seed, bytes)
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
    let dir = &opts.out;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    if !opts.resume && opts.only.is_none() && Stage::ALL.iter().any(|s| dir.join(s.file()).exists()) {
        return Err(format!(
            "{} already holds checkpoints: pass --resume to keep them, --stage to rerun one, or choose another --out",
            dir.display()
        ));
    }
    save_atomically(&dir.join("config.toml"), config.to_toml().as_bytes())?;
    let mut metrics = Metrics::open(dir)?;
    let run = Run { dataset, config, opts, observer: std::sync::Mutex::new(observer) };
    let mut rows = Rows::default();
    let landmarks = tokenizer_stage(&run, &mut rows)?;
    metrics.write(Stage::Tokenizer, &rows)?;
    let tokens = dataset_tokens(dataset, &landmarks.tokenizer);
    let norm = Standardizer::fit(&dataset.observations, dataset.obs_dim);
    let mut r = [Rows::default(), Rows::default(), Rows::default()];
    let [r1, r2, r3] = &mut r;
    let (planner, landmark_policy, goal_policy) = std::thread::scope(|scope| {
        let p = scope.spawn(|| planner_stage(&run, &tokens, &landmarks, r1));
        let l = scope.spawn(|| landmark_stage(&run, &tokens, &landmarks, &norm, r2));
        let g = goal_stage(&run, &norm, r3);
        (p.join().expect("planner thread"), l.join().expect("landmark policy thread"), g)
    });
    for (stage, rows) in [Stage::Planner, Stage::LandmarkPolicy, Stage::GoalPolicy].into_iter().zip(&r) {
        metrics.write(stage, rows)?;
    }
    Ok(Agent {
        landmarks,
        planner: planner?,
        landmark_policy: landmark_policy?,
        goal_policy: goal_policy?,
        config: config.agent.clone(),
    })
}

fn tokenizer_stage(run: &Run, rows: &mut Rows) -> Result<Landmarks, String> {
    let stage = Stage::Tokenizer;
    if let Some(bytes) = run.reuse(stage)? {
        return Landmarks::from_bytes(&bytes).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let (dataset, tc) = (run.dataset, &run.config.tokenizer);
    let tokenizer = match tc.kind.as_str() {
        "vq" => {
            let total = tc.vq.steps;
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
    run.save(stage, &l.to_bytes())?;
    Ok(l)
}

fn planner_stage(run: &Run, tokens: &[u32], landmarks: &Landmarks, rows: &mut Rows) -> Result<Planner, String> {
    let stage = Stage::Planner;
    if let Some(bytes) = run.reuse(stage)? {
        return Planner::from_bytes(&bytes).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let config = run.config;
    let mut seqs: Vec<Vec<u32>> = run.dataset.episodes().into_iter().map(|r| collapse(&tokens[r])).collect();
    let before = seqs.len();
    if config.augmentation.enabled {
        let count = (config.augmentation.factor * before as f64).round() as usize;
        let (more, report) =
            stitch(&seqs, &StitchConfig { count, tries: config.augmentation.tries, seed: run.seed(stage) ^ 1 });
        seqs.extend(more);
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
        run.note(stage, &format!("{before} sequences (no augmentation)"));
    }
    let k = crate::quantizer::Tokenizer::tokens(&landmarks.tokenizer);
    let mut p = Planner::new(&config.planner, k, run.seed(stage))?;
    let total = config.planner.steps;
    p.train(&seqs, run.seed(stage) ^ 2, (total / 50).max(1), |r| {
        run.progress(stage, r.step, total, &format!("loss {:.3}  next-token accuracy {:.3}", r.loss, r.accuracy));
        rows.add(r.step, "loss", r.loss);
        rows.add(r.step, "next_token_accuracy", r.accuracy);
    })?;
    run.save(stage, &p.to_bytes())?;
    Ok(p)
}

fn landmark_stage(
    run: &Run,
    tokens: &[u32],
    landmarks: &Landmarks,
    norm: &Standardizer,
    rows: &mut Rows,
) -> Result<GoalPolicy, String> {
    let stage = Stage::LandmarkPolicy;
    if let Some(bytes) = run.reuse(stage)? {
        return GoalPolicy::from_bytes(&bytes, stage.name()).map_err(|e| format!("{}: {e}", stage.file()));
    }
    let dataset = run.dataset;
    let sampler = LandmarkSampler::new(dataset, tokens, landmarks);
    if sampler.rows.is_empty() {
        return Err("landmark policy: no dataset step has a later landmark (one landmark only?)".into());
    }
    run.note(stage, &format!("{} steps with a next landmark", sampler.rows.len()));
    let c = &run.config.landmark_policy;
    let mut p = GoalPolicy::new(c, dataset.obs_dim, dataset.act_dim, norm.clone(), run.seed(stage));
    let mut trainer = p.trainer();
    let mut rng = Rng::new(run.seed(stage) ^ 3);
    let mut batch = GoalBatch::default();
    let every = (c.steps / 50).max(1);
    for step in 0..c.steps {
        sampler.fill(dataset, c.batch, &mut rng, &mut batch);
        let l = p.update(&batch, &batch, &mut trainer);
        if (step + 1) % every == 0 || step + 1 == c.steps {
            report_iql(run, stage, step + 1, c.steps, &l, rows);
        }
    }
    run.save(stage, &p.to_bytes(stage.name()))?;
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
    let (value_goals, actor_goals) = (GoalMix::value(c.discount), GoalMix::actor_within(gc.actor_goal_horizon));
    let mut p = GoalPolicy::new(c, dataset.obs_dim, dataset.act_dim, norm.clone(), run.seed(stage));
    let mut trainer = p.trainer();
    let mut rng = Rng::new(run.seed(stage) ^ 4);
    let (mut vb, mut ab) = (GoalBatch::default(), GoalBatch::default());
    let every = (c.steps / 50).max(1);
    for step in 0..c.steps {
        sampler.fill(dataset, c.batch, &value_goals, &mut rng, &mut vb);
        sampler.fill(dataset, c.batch, &actor_goals, &mut rng, &mut ab);
        let l = p.update(&vb, &ab, &mut trainer);
        if (step + 1) % every == 0 || step + 1 == c.steps {
            report_iql(run, stage, step + 1, c.steps, &l, rows);
        }
    }
    run.save(stage, &p.to_bytes(stage.name()))?;
    Ok(p)
}

fn report_iql(run: &Run, stage: Stage, step: usize, total: usize, l: &crate::iql::IqlLosses, rows: &mut Rows) {
    run.progress(
        stage,
        step,
        total,
        &format!("value loss {:.4}  actor loss {:.3}  V {:.1}", l.value, l.actor, l.mean_value),
    );
    rows.add(step, "value_loss", l.value);
    rows.add(step, "actor_loss", l.actor);
    rows.add(step, "mean_value", l.mean_value);
    rows.add(step, "mean_advantage", l.mean_advantage);
}

/// Loads a trained agent from the checkpoints in `dir` (its `config.toml` gives the agent's
/// run-time settings).
pub fn load_agent(dir: &Path) -> Result<Agent, String> {
    let read = |stage: Stage| -> Result<Vec<u8>, String> {
        let path = dir.join(stage.file());
        std::fs::read(&path)
            .map_err(|e| format!("{}: {e} (is {} a `qphil train qphil` output folder?)", path.display(), dir.display()))
    };
    let ctx =
        |stage: Stage, e: crate::nn::checkpoint::CheckpointError| format!("{}: {e}", dir.join(stage.file()).display());
    let landmarks = Landmarks::from_bytes(&read(Stage::Tokenizer)?).map_err(|e| ctx(Stage::Tokenizer, e))?;
    let planner = Planner::from_bytes(&read(Stage::Planner)?).map_err(|e| ctx(Stage::Planner, e))?;
    let landmark_policy = GoalPolicy::from_bytes(&read(Stage::LandmarkPolicy)?, Stage::LandmarkPolicy.name())
        .map_err(|e| ctx(Stage::LandmarkPolicy, e))?;
    let goal_policy = GoalPolicy::from_bytes(&read(Stage::GoalPolicy)?, Stage::GoalPolicy.name())
        .map_err(|e| ctx(Stage::GoalPolicy, e))?;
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
    let config = match std::fs::read_to_string(dir.join("config.toml")) {
        Ok(text) => QphilConfig::from_toml(&text)?.agent,
        Err(_) => AgentConfig::default(),
    };
    Ok(Agent { landmarks, planner, landmark_policy, goal_policy, config })
}

/// The landmark policy's relabelling (see the module comment).
struct LandmarkSampler {
    rows: Vec<usize>,
    targets: Vec<u32>,
    reached: Vec<bool>,
    centroids: Vec<[f32; 2]>,
}

impl LandmarkSampler {
    fn new(dataset: &Dataset, tokens: &[u32], landmarks: &Landmarks) -> LandmarkSampler {
        let (mut rows, mut targets, mut reached) = (Vec::new(), Vec::new(), Vec::new());
        for r in dataset.episodes() {
            let tg = landmark_targets(&tokens[r.clone()]);
            for (k, t) in r.clone().enumerate() {
                if let (Some(w), true) = (tg[k], t + 1 < r.end) {
                    rows.push(t);
                    targets.push(w);
                    reached.push(tokens[t + 1] == w);
                }
            }
        }
        let centroids = landmarks.map.centroids.iter().map(|c| [c[0] as f32, c[1] as f32]).collect();
        LandmarkSampler { rows, targets, reached, centroids }
    }

    fn fill(&self, dataset: &Dataset, n: usize, rng: &mut Rng, b: &mut GoalBatch) {
        b.clear();
        for _ in 0..n {
            let i = rng.below(self.rows.len());
            b.push_transition(dataset, self.rows[i]);
            b.goals.extend_from_slice(&self.centroids[self.targets[i] as usize]);
            b.rewards.push(-1.0);
            b.masks.push(if self.reached[i] { 0.0 } else { 1.0 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quantizer::Tokenizer;

    #[test]
    fn saving_replaces_the_file_whole_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("qphil-save-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("stage.safetensors");
        save_atomically(&path, b"first").unwrap();
        save_atomically(&path, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second, longer");
        let names: Vec<String> =
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(names, vec!["stage.safetensors".to_string()]);
        let missing = dir.join("no-such-folder").join("stage.safetensors");
        let err = save_atomically(&missing, b"x").unwrap_err();
        assert!(err.contains("no-such-folder"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Two hand-made episodes on a line: x = 0..5 and x = 5..0, actions = +1 / -1.
    fn line_dataset() -> Dataset {
        let xs: Vec<f32> = (0..6).map(|x| x as f32).chain((0..6).rev().map(|x| x as f32)).collect();
        let mut terminals = vec![0.0; 12];
        terminals[5] = 1.0;
        terminals[11] = 1.0;
        Dataset {
            obs_dim: 2,
            act_dim: 1,
            observations: xs.iter().flat_map(|&x| [x, 0.0]).collect(),
            actions: (0..12).map(|i| if i < 6 { 1.0 } else { -1.0 }).collect(),
            terminals,
            goals: vec![0.0; 24],
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({}),
        }
    }

    #[test]
    fn landmark_relabelling_targets_the_next_landmark() {
        let d = line_dataset();
        // Three cells over x in [0, 5]: tokens 0 0 1 1 2 2 and 2 2 1 1 0 0.
        let grid = GridTokenizer { min: [0.0, -1.0], max: [5.0, 1.0], nx: 3, ny: 1 };
        let tokens = dataset_tokens(&d, &grid);
        assert_eq!(tokens, vec![0, 0, 1, 1, 2, 2, 2, 2, 1, 1, 0, 0]);
        let landmarks =
            Landmarks { map: LandmarkMap::new(&d, &tokens, grid.tokens()), tokenizer: TrainedTokenizer::Grid(grid) };
        let s = LandmarkSampler::new(&d, &tokens, &landmarks);
        // Rows with a later landmark and a next row in the episode.
        assert_eq!(s.rows, vec![0, 1, 2, 3, 6, 7, 8, 9]);
        assert_eq!(s.targets, vec![1, 1, 2, 2, 1, 1, 0, 0]);
        // The episode of the goal ends when the next state is inside the target landmark.
        assert_eq!(s.reached, vec![false, true, false, true, false, true, false, true]);
        let mut b = GoalBatch::default();
        s.fill(&d, 64, &mut Rng::new(0), &mut b);
        for i in 0..64 {
            let x = b.obs[2 * i];
            let row = s.rows.iter().position(|&r| d.observation(r)[0] == x && d.actions[r] == b.actions[i]).unwrap();
            assert_eq!(
                b.goals[2 * i],
                landmarks.map.centroids[s.targets[row] as usize][0] as f32,
                "goal = the target landmark's centroid"
            );
            assert_eq!(b.masks[i], if s.reached[row] { 0.0 } else { 1.0 });
            assert_eq!(b.rewards[i], -1.0);
            assert_eq!(b.next_obs[2 * i], x + b.actions[i], "the next state follows the action");
        }
        // Landmark 1's centroid is the mean of x = 2, 3, 3, 2.
        assert_eq!(landmarks.map.centroids[1], [2.5, 0.0]);
        assert!(landmarks.map.adjacent(0, 1) && landmarks.map.adjacent(1, 2) && !landmarks.map.adjacent(0, 2));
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
