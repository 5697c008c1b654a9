//! QPHIL's online fine-tuning, the learner's half (`qphil finetune`; the loop through the
//! runtime is the root package's `finetune.rs`). The tokenizer stays frozen; the two
//! low-level policies keep training on mixed batches, and the planner, when `planner_every`
//! is set, is retrained now and then on the offline sequences mixed with the landmark
//! sequences of the successful online episodes:
//!
//! - [`Replay`]: the online episodes, appended whole (an episode cut short by a worker's
//!   death is never in it), as a dataset of OGBench's layout plus each row's landmark under
//!   the frozen tokenizer and each episode's success;
//! - [`OnlineQphil`]: one update of both policies from batches of which `online_ratio` comes
//!   from the replay and the rest from the offline dataset, each part drawn by the offline
//!   training's own samplers (landmark relabelling for the landmark policy, HIQL's hindsight
//!   goals for the goal policy); [`OnlineQphil::snapshot`] the agent the rollouts act with;
//!   its training state (optimisers, random stream, counters) as one checkpoint;
//!   [`OnlineQphil::retrain_planner_if_due`] the planner's retraining.
//!
//! Whole config at the top ([`FinetuneConfig`], a comment per knob in [`DOCS`]).

use std::collections::BTreeMap;

use qphil_data::dataset::Dataset;
use qphil_data::relabel::{GoalBatch, GoalMix, GoalSampler};
use qphil_data::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agents::qphil::{planner_sequences, QphilConfig};
use crate::iql::{GoalPolicy, IqlTrainer};
use crate::landmark_relabel::LandmarkSampler;
use crate::landmarks::{dataset_tokens, LandmarkGoal, Landmarks};
use crate::navigation::Agent;
use crate::nn::checkpoint::{self, Tensor};
use crate::planner::{Planner, PlannerTraining};
use crate::quantizer::Tokenizer;
use crate::run_dir::Metrics;
use crate::sequences::collapse;

/// Every setting of a fine-tuning run (`--config FILE.toml` over these defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinetuneConfig {
    pub online_steps: u64,
    pub online_ratio: f64,
    pub landmark_online: bool,
    pub mix: String,
    pub updates_per_step: f64,
    pub snapshot_every: u64,
    pub round_episodes: usize,
    pub tasks: String,
    pub explore_noise: f64,
    pub eval_every: u64,
    pub eval_pairs: usize,
    pub checkpoint_every: u64,
    pub lr: f64,
    pub planner_every: u64,
    pub planner_steps: usize,
    pub planner_online_ratio: f64,
    pub planner_lr: f64,
}

/// One line per knob, for `--print-config`.
pub const DOCS: &[(&str, &str)] = &[
    ("online_steps", "env steps to collect online (rounds of whole episodes: the last round may pass it)"),
    ("online_ratio", "share of every batch drawn from the online episodes (RLPD's 0.5); the rest is offline data"),
    ("landmark_online", "the landmark policy's batches mix in online episodes too (false: offline data only; the goal policy's always do)"),
    (
        "mix",
        "proportional: the online share is the replay's share of all rows, up to online_ratio; fixed: online_ratio from the first episode",
    ),
    ("updates_per_step", "updates of both low-level policies per online env step (the update-to-data ratio)"),
    ("snapshot_every", "updates between the policy snapshots the rollouts switch to"),
    ("round_episodes", "training episodes per rollout round (0: 4 per env slot)"),
    ("tasks", "training tasks: random (random start/goal pairs) or dataset (start and end of random offline episodes)"),
    ("explore_noise", "std of the Gaussian noise added to the training episodes' actions (clipped to [-1, 1]); 0: the deterministic policy"),
    ("eval_every", "online env steps between evaluations (at the end of a round)"),
    ("eval_pairs", "random pairs of every evaluation: one fixed set, drawn apart from the training tasks"),
    ("checkpoint_every", "online env steps between checkpoints (policies, training state, replay buffer)"),
    ("lr", "Adam's learning rate of both policies (0: the offline run's)"),
    ("planner_every", "online env steps between retrainings of the planner (0: the planner stays frozen)"),
    ("planner_steps", "training steps of each retraining (a fresh AdamW, from the planner's current weights)"),
    ("planner_online_ratio", "share of each planner batch from the successful online episodes' landmark sequences"),
    ("planner_lr", "AdamW's learning rate of the retrainings (0: the offline run's)"),
];

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            online_steps: 200_000,
            online_ratio: 0.5,
            landmark_online: true,
            mix: "proportional".into(),
            updates_per_step: 0.05,
            snapshot_every: 50,
            round_episodes: 0,
            tasks: "random".into(),
            explore_noise: 0.0,
            eval_every: 50_000,
            eval_pairs: 200,
            checkpoint_every: 100_000,
            lr: 0.0,
            planner_every: 0,
            planner_steps: 500,
            planner_online_ratio: 0.5,
            planner_lr: 3e-4,
        }
    }
}

impl FinetuneConfig {
    /// Reads settings over the defaults and refuses values no run can use.
    pub fn from_toml(text: &str) -> Result<FinetuneConfig, String> {
        let c: FinetuneConfig = crate::config::read_over_defaults(&FinetuneConfig::default(), text)?;
        c.check()?;
        Ok(c)
    }

    pub fn check(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.online_ratio) {
            return Err(format!("config: online_ratio {} is not in [0, 1]", self.online_ratio));
        }
        if !(self.updates_per_step.is_finite() && self.updates_per_step >= 0.0) {
            return Err(format!("config: updates_per_step {} must be finite and >= 0", self.updates_per_step));
        }
        if self.snapshot_every == 0 || self.eval_every == 0 || self.checkpoint_every == 0 || self.eval_pairs == 0 {
            return Err("config: snapshot_every, eval_every, checkpoint_every and eval_pairs must be positive".into());
        }
        if !(self.explore_noise.is_finite() && self.explore_noise >= 0.0) {
            return Err(format!("config: explore_noise {} must be finite and >= 0", self.explore_noise));
        }
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return Err(format!("config: lr {} must be finite and >= 0", self.lr));
        }
        if self.mix != "proportional" && self.mix != "fixed" {
            return Err(format!("config: mix `{}`: expected proportional or fixed", self.mix));
        }
        if !(0.0..=1.0).contains(&self.planner_online_ratio) {
            return Err(format!("config: planner_online_ratio {} is not in [0, 1]", self.planner_online_ratio));
        }
        if !(self.planner_lr.is_finite() && self.planner_lr >= 0.0) {
            return Err(format!("config: planner_lr {} must be finite and >= 0", self.planner_lr));
        }
        if self.planner_every > 0 && self.planner_steps == 0 {
            return Err("config: planner_steps must be positive when planner_every is set".into());
        }
        if self.tasks != "random" && self.tasks != "dataset" {
            return Err(format!("config: tasks `{}`: expected random or dataset", self.tasks));
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }

    /// Every setting with its one-line comment.
    pub fn documented(&self) -> String {
        crate::config::documented(&self.to_toml(), DOCS)
    }
}

/// The online episodes: a dataset of OGBench's layout (the last row of each episode
/// terminal, its action zeros), each row's landmark under the frozen tokenizer, and each
/// episode's success, kept in the dataset's metadata (`episode_success`) so that the
/// `.npz` carries it.
#[derive(Clone, Debug)]
pub struct Replay {
    pub data: Dataset,
    pub tokens: Vec<u32>,
    pub episodes: usize,
}

/// The metadata key of the episodes' successes.
const SUCCESS_KEY: &str = "episode_success";

impl Replay {
    pub fn new(obs_dim: usize, act_dim: usize) -> Replay {
        let data = Dataset {
            obs_dim,
            act_dim,
            observations: Vec::new(),
            actions: Vec::new(),
            terminals: Vec::new(),
            goals: Vec::new(),
            qpos: None,
            qvel: None,
            metadata: serde_json::json!({"source": "qphil finetune", SUCCESS_KEY: []}),
        };
        Replay { data, tokens: Vec::new(), episodes: 0 }
    }

    /// A replay read back from its `.npz` (`data.to_npz_bytes()`); refuses one whose
    /// metadata lacks a success per episode.
    pub fn from_dataset(data: Dataset, tokenizer: &dyn Tokenizer) -> Result<Replay, String> {
        let tokens = dataset_tokens(&data, tokenizer);
        let episodes = data.episodes().len();
        let replay = Replay { data, tokens, episodes };
        let successes = replay.successes()?;
        if successes.len() != episodes {
            return Err(format!("the replay holds {episodes} episodes but {} successes", successes.len()));
        }
        Ok(replay)
    }

    /// Each episode's success, in order, from the metadata.
    pub fn successes(&self) -> Result<Vec<bool>, String> {
        serde_json::from_value(self.data.metadata[SUCCESS_KEY].clone())
            .map_err(|_| format!("the replay's metadata has no `{SUCCESS_KEY}` list (written before qphil kept it?)"))
    }

    /// Appends one whole episode: `obs` its T + 1 observations (the last the one after its
    /// last step), `actions` its T actions, `goal` its task's goal, `success` whether it
    /// reached it. Refuses rows that are not finite and sizes that do not match, leaving
    /// the buffer as it was.
    pub fn push_episode(
        &mut self,
        obs: &[f32],
        actions: &[f32],
        goal: [f32; 2],
        success: bool,
        tokenizer: &dyn Tokenizer,
    ) -> Result<(), String> {
        let (od, ad) = (self.data.obs_dim, self.data.act_dim);
        let rows = obs.len() / od;
        if rows < 2 || obs.len() != rows * od || actions.len() != (rows - 1) * ad {
            return Err(format!(
                "an online episode of {} observation and {} action entries ({od}-d states, {ad}-d actions)",
                obs.len(),
                actions.len()
            ));
        }
        if obs.iter().chain(actions).any(|v| !v.is_finite()) {
            return Err("an online episode with a value that is not finite".into());
        }
        let d = &mut self.data;
        let Some(list) = d.metadata.get_mut(SUCCESS_KEY).and_then(|v| v.as_array_mut()) else {
            return Err(format!("the replay's metadata has no `{SUCCESS_KEY}` list"));
        };
        list.push(success.into());
        d.observations.extend_from_slice(obs);
        d.actions.extend_from_slice(actions);
        d.actions.extend(std::iter::repeat_n(0.0, ad));
        d.terminals.extend(std::iter::repeat_n(0.0, rows - 1));
        d.terminals.push(1.0);
        for _ in 0..rows {
            d.goals.extend_from_slice(&goal);
        }
        let xy: Vec<[f64; 2]> = obs.chunks_exact(od).map(|o| [o[0] as f64, o[1] as f64]).collect();
        let at = self.tokens.len();
        self.tokens.resize(at + rows, 0);
        tokenizer.tokens_of(&xy, &mut self.tokens[at..]);
        self.episodes += 1;
        Ok(())
    }

    /// The collapsed landmark sequences of the successful episodes.
    pub fn successful_sequences(&self) -> Result<Vec<Vec<u32>>, String> {
        let successes = self.successes()?;
        Ok(self
            .data
            .episodes()
            .into_iter()
            .zip(successes)
            .filter(|(_, s)| *s)
            .map(|(r, _)| collapse(&self.tokens[r]))
            .collect())
    }

    /// Rows (observations) in the buffer.
    pub fn rows(&self) -> usize {
        self.data.len()
    }

    /// Transitions in the buffer (rows with a next row in their episode).
    pub fn transitions(&self) -> usize {
        self.rows() - self.episodes
    }
}

/// The samplers of one dataset: the landmark policy's and the goal policy's.
struct Samplers {
    landmark: LandmarkSampler,
    goal: GoalSampler,
}

impl Samplers {
    /// None when the data has no transition toward a later landmark.
    fn new(data: &Dataset, tokens: &[u32], landmarks: &Landmarks, kind: LandmarkGoal) -> Option<Samplers> {
        let landmark = LandmarkSampler::new(data, tokens, landmarks, kind);
        let goal = GoalSampler::new(data, 2).ok()?;
        (!landmark.rows.is_empty()).then_some(Samplers { landmark, goal })
    }
}

/// QPHIL training online: the low-level policies, their optimisers, the offline samplers
/// and those of the replay as it was at the last [`OnlineQphil::refresh`]; the planner and
/// what its retrainings draw from.
pub struct OnlineQphil {
    pub landmark_policy: GoalPolicy,
    pub goal_policy: GoalPolicy,
    /// The planner the snapshots plan with (the offline one while it is not retrained).
    pub planner: Planner,
    planner_schedule: PlannerSchedule,
    /// The offline run's planner sequences (collapsed and stitched); empty while the
    /// planner is not retrained.
    offline_sequences: Vec<Vec<u32>>,
    /// The last retraining's metrics, reported with every update's.
    planner_metrics: Metrics,
    landmark_trainer: IqlTrainer,
    goal_trainer: IqlTrainer,
    offline: Samplers,
    /// The landmark policy's goals, as in its offline training.
    landmark_goal: LandmarkGoal,
    online: Option<Samplers>,
    /// The replay's rows when `online` was built.
    online_rows: usize,
    online_ratio: f64,
    /// The landmark policy's batches draw from the replay too.
    landmark_online: bool,
    /// The share follows the replay's size (`mix = "proportional"`).
    proportional: bool,
    /// Rows of the offline dataset.
    offline_rows: usize,
    value_goals: GoalMix,
    actor_goals: GoalMix,
    rng: Rng,
    /// Updates of both policies so far.
    pub updates: u64,
    scratch: [GoalBatch; 2],
    batches: [GoalBatch; 3],
}

/// When and how the planner is retrained, and how often it has been.
#[derive(Clone, Debug, PartialEq)]
struct PlannerSchedule {
    /// Online env steps between retrainings (0: never).
    every: u64,
    steps: usize,
    online_ratio: f64,
    lr: f64,
    /// Retrainings so far.
    retrains: u64,
    /// Online env steps at which the next is due.
    next_due: u64,
    /// The retrainings' seeds derive from it.
    seed: u64,
}

/// The stream the fine-tuning's batches are drawn from.
const FINETUNE_STREAM: u64 = 0x6669_6e65;
/// The stream of the planner's retrainings (stitching and batches).
const PLANNER_STREAM: u64 = 0x706c_616e;

impl OnlineQphil {
    /// The policies of `agent`, trained by the offline run of `config` on `offline`, now
    /// continuing with fresh optimisers (learning rate `finetune.lr`, or the offline one).
    pub fn new(
        agent: &Agent,
        config: &QphilConfig,
        offline: &Dataset,
        finetune: &FinetuneConfig,
        seed: u64,
    ) -> Result<OnlineQphil, String> {
        let (mut landmark_policy, mut goal_policy) = (agent.landmark_policy.clone(), agent.goal_policy.clone());
        if offline.obs_dim != goal_policy.obs_dim || offline.act_dim != goal_policy.act_dim {
            return Err(format!(
                "the offline dataset has {}-d states and {}-d actions, the agent {} and {}",
                offline.obs_dim, offline.act_dim, goal_policy.obs_dim, goal_policy.act_dim
            ));
        }
        if finetune.lr > 0.0 {
            landmark_policy.config.lr = finetune.lr;
            goal_policy.config.lr = finetune.lr;
        }
        let tokens = dataset_tokens(offline, &agent.landmarks.tokenizer);
        let samplers = Samplers::new(offline, &tokens, &agent.landmarks, agent.landmark_goal)
            .ok_or("the offline dataset has no step toward a later landmark")?;
        let actor_goal_horizon = config.goal_policy.actor_goal_horizon;
        let planner_seed = qphil_data::rng::derive_seed(seed, PLANNER_STREAM);
        let offline_sequences = if finetune.planner_every > 0 {
            planner_sequences(offline, &tokens, &config.augmentation, planner_seed).0
        } else {
            Vec::new()
        };
        let planner_schedule = PlannerSchedule {
            every: finetune.planner_every,
            steps: finetune.planner_steps,
            online_ratio: finetune.planner_online_ratio,
            lr: if finetune.planner_lr > 0.0 { finetune.planner_lr } else { agent.planner.config.lr },
            retrains: 0,
            next_due: finetune.planner_every,
            seed: planner_seed,
        };
        Ok(OnlineQphil {
            planner: agent.planner.clone(),
            planner_schedule,
            offline_sequences,
            planner_metrics: Metrics::new(),
            landmark_trainer: landmark_policy.trainer(),
            goal_trainer: goal_policy.trainer(),
            landmark_policy,
            goal_policy,
            offline: samplers,
            landmark_goal: agent.landmark_goal,
            online: None,
            online_rows: 0,
            online_ratio: finetune.online_ratio,
            landmark_online: finetune.landmark_online,
            proportional: finetune.mix == "proportional",
            offline_rows: offline.len(),
            value_goals: config.goal_policy.value_goals(),
            actor_goals: GoalMix::actor_within(actor_goal_horizon),
            rng: Rng::new(qphil_data::rng::derive_seed(seed, FINETUNE_STREAM)),
            updates: 0,
            scratch: Default::default(),
            batches: Default::default(),
        })
    }

    /// Rebuilds the replay's samplers when it has grown since the last call.
    pub fn refresh(&mut self, replay: &Replay, landmarks: &Landmarks) {
        if replay.rows() != self.online_rows {
            self.online = Samplers::new(&replay.data, &replay.tokens, landmarks, self.landmark_goal);
            self.online_rows = replay.rows();
        }
    }

    /// Rows of a batch of `n` drawn from the replay once it has samplers (else none):
    /// `online_ratio` of them, or with `mix = "proportional"` the replay's share of all
    /// rows when that is smaller (a small replay is not drawn from as often as half the
    /// batch would: measured on pointmaze-medium, RESULTS.md).
    fn online_rows_of(&self, n: usize) -> usize {
        if self.online.is_none() {
            return 0;
        }
        let share = if self.proportional {
            let own = self.online_rows as f64 / (self.online_rows + self.offline_rows) as f64;
            own.min(self.online_ratio)
        } else {
            self.online_ratio
        };
        (n as f64 * share).round() as usize
    }

    /// One update of both policies on mixed batches (the replay as at the last
    /// [`OnlineQphil::refresh`]). Metrics: the landmark policy's as `landmark/...`, the goal
    /// policy's as `goal/...`, and `batch/online_share`. A loss that is not finite is an
    /// error (training stops rather than act with broken policies).
    pub fn update(&mut self, offline: &Dataset, replay: &Replay) -> Result<Metrics, String> {
        let mut metrics = Metrics::new();
        // The landmark policy: one batch for its value and its actor.
        let n = self.landmark_policy.config.batch;
        let k = if self.landmark_online { self.online_rows_of(n) } else { 0 };
        let [b, _, _] = &mut self.batches;
        self.offline.landmark.fill(offline, n - k, &mut self.rng, b);
        if let (Some(on), true) = (&self.online, self.landmark_online) {
            on.landmark.fill(&replay.data, k, &mut self.rng, &mut self.scratch[0]);
            b.append(&self.scratch[0]);
        }
        let m = self.landmark_policy.update(b, b, &mut self.landmark_trainer);
        metrics.extend(m.into_iter().map(|(name, v)| (prefixed("landmark", name), v)));
        // The goal policy: a value batch and an actor batch.
        let n = self.goal_policy.config.batch;
        let k = self.online_rows_of(n);
        let [_, vb, ab] = &mut self.batches;
        for (batch, mix, scratch) in [(&mut *vb, self.value_goals, 0), (&mut *ab, self.actor_goals, 1)] {
            self.offline.goal.fill(offline, n - k, &mix, &mut self.rng, batch);
            if let Some(on) = &self.online {
                on.goal.fill(&replay.data, k, &mix, &mut self.rng, &mut self.scratch[scratch]);
                batch.append(&self.scratch[scratch]);
            }
        }
        let m = self.goal_policy.update(vb, ab, &mut self.goal_trainer);
        metrics.extend(m.into_iter().map(|(name, v)| (prefixed("goal", name), v)));
        metrics.push(("batch/online_share", k as f64 / n as f64));
        metrics.extend(self.planner_metrics.iter().cloned());
        self.updates += 1;
        for name in ["landmark/value/loss", "landmark/actor/loss", "goal/value/loss", "goal/actor/loss"] {
            let v = crate::run_dir::metric(&metrics, name);
            if !v.is_finite() {
                return Err(format!("fine-tuning diverged: {name} is {v} at update {}", self.updates));
            }
        }
        Ok(metrics)
    }

    /// Retrains the planner when `env_steps` online steps reach the next retraining
    /// (`planner_every`; never when it is 0): `planner_steps` steps with a fresh AdamW from
    /// its current weights, each example from the replay's successful episodes with
    /// probability `planner_online_ratio` (while it has one with two landmarks), else from
    /// the offline sequences. Returns whether it retrained. Metrics (`planner/...`) go with
    /// every later update's.
    pub fn retrain_planner_if_due(&mut self, env_steps: u64, replay: &Replay) -> Result<bool, String> {
        let schedule = &mut self.planner_schedule;
        if schedule.every == 0 || env_steps < schedule.next_due {
            return Ok(false);
        }
        let online = replay.successful_sequences()?;
        let how = PlannerTraining {
            extra: &online,
            extra_share: schedule.online_ratio,
            steps: schedule.steps,
            lr: schedule.lr,
        };
        let seed = qphil_data::rng::derive_seed(schedule.seed, schedule.retrains + 1);
        let (mut loss, mut accuracy) = (f64::NAN, f64::NAN);
        self.planner.train_mixed(&self.offline_sequences, &how, seed, schedule.steps, |p| {
            (loss, accuracy) = (p.loss, p.accuracy)
        })?;
        if !loss.is_finite() {
            return Err(format!(
                "fine-tuning diverged: planner/loss is {loss} at retraining {}",
                schedule.retrains + 1
            ));
        }
        // Retrainings missed by a long round are not made up: the next is due at the next
        // multiple of the interval.
        schedule.retrains += 1;
        schedule.next_due = (env_steps / schedule.every + 1) * schedule.every;
        self.planner_metrics = vec![
            ("planner/loss", loss),
            ("planner/next_token_accuracy", accuracy),
            ("planner/online_sequences", online.len() as f64),
            ("planner/retrains", schedule.retrains as f64),
        ];
        Ok(true)
    }

    /// The agent the rollouts act with: `base`'s tokenizer and run-time settings with the
    /// planner and the policies as they are now.
    pub fn snapshot(&self, base: &Agent) -> Agent {
        Agent {
            landmarks: base.landmarks.clone(),
            planner: self.planner.clone(),
            landmark_policy: self.landmark_policy.clone(),
            goal_policy: self.goal_policy.clone(),
            landmark_goal: base.landmark_goal,
            config: base.config.clone(),
        }
    }

    /// The training state beside the policies' checkpoints: both optimisers, the random
    /// stream and the update count (`counters` is the caller's, kept in the metadata).
    pub fn state_bytes(&self, counters: &serde_json::Value) -> Vec<u8> {
        let (mut tensors, landmark_steps) = self.landmark_trainer.state_tensors("landmark_policy");
        let (goal, goal_steps) = self.goal_trainer.state_tensors("goal_policy");
        tensors.extend(goal);
        let rng: Vec<String> = self.rng.state().iter().map(|w| w.to_string()).collect();
        let meta = serde_json::json!({
            "kind": "qphil-finetune-state",
            "updates": self.updates,
            "rng": rng,
            "landmark_policy_steps": landmark_steps,
            "goal_policy_steps": goal_steps,
            "planner_retrains": self.planner_schedule.retrains,
            "planner_next_due": self.planner_schedule.next_due,
            "counters": counters,
        });
        checkpoint::to_bytes(&tensors, &meta)
    }

    /// Continues from [`OnlineQphil::state_bytes`]; returns the caller's counters.
    pub fn restore_state(&mut self, bytes: &[u8]) -> Result<serde_json::Value, String> {
        let (tensors, meta) = checkpoint::from_bytes(bytes).map_err(|e| e.to_string())?;
        if meta["kind"] != "qphil-finetune-state" {
            return Err("not a fine-tuning state (metadata kind differs)".into());
        }
        let mut map: BTreeMap<String, Tensor> = tensors.into_iter().map(|t| (t.name.clone(), t)).collect();
        let steps = |k: &str| -> Result<Vec<u64>, String> {
            serde_json::from_value(meta[k].clone()).map_err(|e| format!("fine-tuning state: {k}: {e}"))
        };
        self.landmark_trainer.load_state(&mut map, "landmark_policy", &steps("landmark_policy_steps")?)?;
        self.goal_trainer.load_state(&mut map, "goal_policy", &steps("goal_policy_steps")?)?;
        if let Some(extra) = map.keys().next() {
            return Err(format!("fine-tuning state: unexpected tensor {extra}"));
        }
        let words: Vec<String> =
            serde_json::from_value(meta["rng"].clone()).map_err(|e| format!("fine-tuning state: rng: {e}"))?;
        let words: Vec<u64> =
            words.iter().map(|w| w.parse::<u64>()).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
        let state: [u64; 5] = words.try_into().map_err(|_| "fine-tuning state: rng: expected 5 words".to_string())?;
        self.rng = Rng::from_state(state);
        self.updates = meta["updates"].as_u64().ok_or("fine-tuning state: no update count")?;
        // States written before the planner could be retrained have none.
        self.planner_schedule.retrains = meta["planner_retrains"].as_u64().unwrap_or(0);
        self.planner_schedule.next_due = meta["planner_next_due"].as_u64().unwrap_or(self.planner_schedule.every);
        Ok(meta["counters"].clone())
    }
}

/// `landmark/value/loss` from `value/loss`: metric names live as long as the program.
fn prefixed(policy: &'static str, name: &'static str) -> &'static str {
    use std::sync::{Mutex, OnceLock};
    static NAMES: OnceLock<Mutex<BTreeMap<(&'static str, &'static str), &'static str>>> = OnceLock::new();
    let mut names = NAMES.get_or_init(Default::default).lock().unwrap();
    names.entry((policy, name)).or_insert_with(|| Box::leak(format!("{policy}/{name}").into_boxed_str()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::landmarks::{LandmarkMap, TrainedTokenizer};
    use crate::quantizer::GridTokenizer;

    fn grid() -> GridTokenizer {
        GridTokenizer { min: [0.0, -1.0], max: [5.0, 1.0], nx: 3, ny: 1 }
    }

    #[test]
    fn episodes_are_appended_whole_with_terminals_and_tokens() {
        let mut r = Replay::new(2, 1);
        let obs: Vec<f32> = (0..6).flat_map(|x| [x as f32, 0.0]).collect();
        let act = vec![1.0; 5];
        r.push_episode(&obs, &act, [5.0, 0.0], true, &grid()).unwrap();
        r.push_episode(&obs[..6], &act[..2], [2.0, 0.0], false, &grid()).unwrap();
        assert_eq!((r.rows(), r.episodes, r.transitions()), (9, 2, 7));
        assert_eq!(r.data.terminals, vec![0., 0., 0., 0., 0., 1., 0., 0., 1.]);
        assert_eq!(r.data.actions[5], 0.0, "the last row's action is zero");
        assert_eq!(r.tokens, vec![0, 0, 1, 1, 2, 2, 0, 0, 1]);
        assert_eq!(r.data.episodes(), vec![0..6, 6..9]);
        // Bad episodes leave the buffer as it was.
        assert!(r.push_episode(&obs[..6], &act[..1], [0.0, 0.0], true, &grid()).is_err());
        let mut nan = obs.clone();
        nan[3] = f32::NAN;
        assert!(r.push_episode(&nan, &act, [0.0, 0.0], true, &grid()).is_err());
        assert_eq!(r.rows(), 9);
        // The npz round trip keeps it.
        let back = Dataset::from_npz_bytes(&r.data.to_npz_bytes(), "replay").unwrap();
        let r2 = Replay::from_dataset(back, &grid()).unwrap();
        assert_eq!((r2.data.clone(), r2.tokens.clone(), r2.episodes), (r.data.clone(), r.tokens.clone(), 2));
        assert_eq!(r2.successes().unwrap(), [true, false]);
        assert_eq!(r.successful_sequences().unwrap(), [vec![0, 1, 2]]);
        // A replay without its successes is refused.
        let mut bare = r.data.clone();
        bare.metadata = serde_json::json!({"source": "qphil finetune"});
        assert!(Replay::from_dataset(bare, &grid()).unwrap_err().contains("episode_success"));
    }

    /// A line world: episodes along x in [0, 5] both ways, a grid of 3 landmarks.
    fn line_world() -> (Dataset, Agent, QphilConfig) {
        let mut r = Replay::new(2, 1);
        for k in 0..20 {
            let dir = if k % 2 == 0 { 1.0 } else { -1.0 };
            let obs: Vec<f32> =
                (0..11).flat_map(|i| [if dir > 0.0 { i as f32 * 0.5 } else { 5.0 - i as f32 * 0.5 }, 0.0]).collect();
            r.push_episode(&obs, &[dir; 10], [0.0, 0.0], true, &grid()).unwrap();
        }
        let data = r.data;
        let tokens = dataset_tokens(&data, &grid());
        let landmarks =
            Landmarks { map: LandmarkMap::new(&data, &tokens, 3), tokenizer: TrainedTokenizer::Grid(grid()) };
        let mut config = QphilConfig::default();
        for c in [&mut config.landmark_policy, &mut config.goal_policy.iql] {
            c.hidden = vec![8];
            c.batch = 16;
        }
        let norm = crate::iql::Standardizer::fit(&data.observations, 2);
        let policy = |c: &crate::iql::IqlConfig, s| GoalPolicy::new(c, 2, 2, 1, norm.clone(), s);
        let planner = crate::planner::Planner::new(
            &crate::planner::PlannerConfig { layers: 1, dim: 16, heads: 1, context: 8, ..Default::default() },
            3,
            0,
        )
        .unwrap();
        let agent = Agent {
            landmarks,
            planner,
            landmark_policy: policy(&config.landmark_policy, 1),
            goal_policy: policy(&config.goal_policy.iql, 2),
            landmark_goal: Default::default(),
            config: Default::default(),
        };
        (data, agent, config)
    }

    #[test]
    fn batches_mix_offline_and_online_rows_by_the_ratio() {
        let (data, agent, config) = line_world();
        let ft = FinetuneConfig { online_ratio: 0.25, mix: "fixed".into(), ..Default::default() };
        let mut learner = OnlineQphil::new(&agent, &config, &data, &ft, 0).unwrap();
        let mut replay = Replay::new(2, 1);
        // No online data yet: whole offline batches.
        let m = learner.update(&data, &replay).unwrap();
        assert_eq!(crate::run_dir::metric(&m, "batch/online_share"), 0.0);
        // Online episodes at y = 0.5 (no offline row has it): a quarter of each batch.
        let obs: Vec<f32> = (0..11).flat_map(|i| [i as f32 * 0.5, 0.5]).collect();
        replay.push_episode(&obs, &[1.0; 10], [5.0, 0.5], true, &agent.landmarks.tokenizer).unwrap();
        learner.refresh(&replay, &agent.landmarks);
        let m = learner.update(&data, &replay).unwrap();
        assert_eq!(crate::run_dir::metric(&m, "batch/online_share"), 0.25);
        for b in &learner.batches {
            let online = b.obs.chunks(2).filter(|o| o[1] == 0.5).count();
            assert_eq!(online, 4, "4 of 16 rows from the replay");
            assert_eq!(b.len(), 16);
        }
        for name in ["landmark/value/loss", "goal/actor/loss"] {
            assert!(crate::run_dir::metric(&m, name).is_finite(), "{name}");
        }
        assert_eq!(learner.updates, 2);
        // Proportional: the replay's 11 of 231 rows give 1 of 16 rows (not the ratio's 4).
        let ft = FinetuneConfig { online_ratio: 0.25, ..Default::default() };
        let mut learner = OnlineQphil::new(&agent, &config, &data, &ft, 0).unwrap();
        learner.refresh(&replay, &agent.landmarks);
        let m = learner.update(&data, &replay).unwrap();
        assert_eq!(crate::run_dir::metric(&m, "batch/online_share"), 1.0 / 16.0);
        // The landmark policy on offline data only: its batch has no replay row, the goal
        // policy's have their quarter.
        let ft =
            FinetuneConfig { online_ratio: 0.25, mix: "fixed".into(), landmark_online: false, ..Default::default() };
        let mut learner = OnlineQphil::new(&agent, &config, &data, &ft, 0).unwrap();
        learner.refresh(&replay, &agent.landmarks);
        learner.update(&data, &replay).unwrap();
        let online: Vec<usize> =
            learner.batches.iter().map(|b| b.obs.chunks(2).filter(|o| o[1] == 0.5).count()).collect();
        assert_eq!(online, [0, 4, 4]);
        assert_eq!(learner.batches[0].len(), 16);
    }

    #[test]
    fn the_training_state_restores_bit_for_bit() {
        let (data, agent, config) = line_world();
        let ft = FinetuneConfig::default();
        let mut a = OnlineQphil::new(&agent, &config, &data, &ft, 7).unwrap();
        let replay = Replay::new(2, 1);
        for _ in 0..3 {
            a.update(&data, &replay).unwrap();
        }
        let state = a.state_bytes(&serde_json::json!({"env_steps": 42}));
        // A second learner from the policies as saved and the state continues identically.
        let saved = a.snapshot(&agent);
        let mut b = OnlineQphil::new(&saved, &config, &data, &ft, 999).unwrap();
        assert_eq!(b.restore_state(&state).unwrap()["env_steps"], 42);
        assert_eq!(b.updates, 3);
        for _ in 0..2 {
            a.update(&data, &replay).unwrap();
            b.update(&data, &replay).unwrap();
        }
        assert_eq!(a.landmark_policy.to_bytes("landmark_policy"), b.landmark_policy.to_bytes("landmark_policy"));
        assert_eq!(a.goal_policy.to_bytes("goal_policy"), b.goal_policy.to_bytes("goal_policy"));
        // A truncated state is refused.
        assert!(b.restore_state(&state[..state.len() / 2]).is_err());
    }

    /// The planner is retrained at its schedule's points only, from the successful online
    /// episodes (counted in its metrics), deterministically by seed; a failed episode's
    /// sequence is not drawn.
    #[test]
    fn the_planner_retrains_on_schedule_from_successful_episodes() {
        let (data, agent, config) = line_world();
        let ft = FinetuneConfig { planner_every: 20, planner_steps: 5, ..Default::default() };
        let mut learner = OnlineQphil::new(&agent, &config, &data, &ft, 0).unwrap();
        let mut replay = Replay::new(2, 1);
        let obs: Vec<f32> = (0..11).flat_map(|i| [i as f32 * 0.5, 0.0]).collect();
        replay.push_episode(&obs, &[1.0; 10], [5.0, 0.0], true, &agent.landmarks.tokenizer).unwrap();
        replay.push_episode(&obs, &[1.0; 10], [5.0, 0.0], false, &agent.landmarks.tokenizer).unwrap();
        let before = learner.planner.to_bytes();
        let offline = (learner.planner.config.steps, learner.planner.config.lr);
        assert!(!learner.retrain_planner_if_due(19, &replay).unwrap());
        assert_eq!(learner.planner.to_bytes(), before);
        assert!(learner.retrain_planner_if_due(20, &replay).unwrap());
        assert_ne!(learner.planner.to_bytes(), before);
        // The saved planner still records its offline training settings.
        assert_ne!(offline.0, ft.planner_steps);
        assert_eq!((learner.planner.config.steps, learner.planner.config.lr), offline);
        assert_eq!(learner.snapshot(&agent).planner.to_bytes(), learner.planner.to_bytes());
        let m = learner.update(&data, &replay).unwrap();
        assert_eq!(crate::run_dir::metric(&m, "planner/online_sequences"), 1.0);
        assert_eq!(crate::run_dir::metric(&m, "planner/retrains"), 1.0);
        assert!(crate::run_dir::metric(&m, "planner/loss").is_finite());
        // The next is due at 40; a round ending at 65 retrains once, the next due at 80.
        assert!(!learner.retrain_planner_if_due(39, &replay).unwrap());
        assert!(learner.retrain_planner_if_due(65, &replay).unwrap());
        assert!(!learner.retrain_planner_if_due(79, &replay).unwrap());
        // The schedule survives the training state; the same seed retrains to the same bytes.
        let state = learner.state_bytes(&serde_json::json!({}));
        let mut again = OnlineQphil::new(&agent, &config, &data, &ft, 0).unwrap();
        again.retrain_planner_if_due(20, &replay).unwrap();
        again.retrain_planner_if_due(65, &replay).unwrap();
        assert_eq!(again.planner.to_bytes(), learner.planner.to_bytes());
        let mut restored = OnlineQphil::new(&learner.snapshot(&agent), &config, &data, &ft, 0).unwrap();
        restored.restore_state(&state).unwrap();
        assert!(!restored.retrain_planner_if_due(79, &replay).unwrap());
        assert!(restored.retrain_planner_if_due(80, &replay).unwrap());
        assert!(learner.retrain_planner_if_due(80, &replay).unwrap());
        assert_eq!(restored.planner.to_bytes(), learner.planner.to_bytes());
        // planner_every = 0 (the default): never.
        let mut frozen = OnlineQphil::new(&agent, &config, &data, &FinetuneConfig::default(), 0).unwrap();
        assert!(!frozen.retrain_planner_if_due(u64::MAX, &replay).unwrap());
    }

    #[test]
    fn settings_read_from_toml_and_refuse_bad_values() {
        let c = FinetuneConfig::from_toml("online_ratio = 0.3\n").unwrap();
        assert_eq!(c.online_ratio, 0.3);
        assert_eq!(FinetuneConfig::from_toml(&c.documented()).unwrap(), c);
        for bad in [
            "online_ratio = 1.5\n",
            "mix = \"half\"\n",
            "tasks = \"mine\"\n",
            "eval_every = 0\n",
            "unknown = 1\n",
            "planner_online_ratio = 2.0\n",
            "planner_every = 10\nplanner_steps = 0\n",
        ] {
            assert!(FinetuneConfig::from_toml(bad).is_err(), "{bad}");
        }
    }
}
