//! `qphil finetune`: a trained QPHIL agent fine-tuned online through the runtime.
//!
//! Rollouts run in rounds of whole training episodes through the same path as evaluation
//! ([`crate::eval::evaluate`]: in process or W worker processes of M envs, batched inference
//! in this process, actions written back in place). The controller acts with the latest
//! policy snapshot (an atomic version number checked once per batch; the lock behind it is
//! taken only when the version changed) and records each slot's transitions; an episode goes
//! to the replay only when it ended (`Controller::finish`), so an episode cut short by a
//! worker's death (the runtime runs it again from its start) is never half-appended, and an
//! episode that ended on a physics error is dropped. Training episodes may add Gaussian
//! noise (`explore_noise`, seeded by the task) to the actions they execute and record;
//! evaluation acts deterministically.
//!
//! - default: a training thread owns the learner ([`learner::finetune::OnlineQphil`]) and
//!   the replay, receives finished episodes, updates while it owes updates
//!   (`updates_per_step` x env steps received), and publishes a snapshot every
//!   `snapshot_every` updates; rollouts never wait for it.
//! - `--sync`: a fixed schedule for tests and for bit-exact runs: one round of episodes with
//!   the policy of the round's start, the round's episodes appended in task order, then the
//!   updates owed, then the next round. The same seed gives identical bytes whatever W and
//!   M (with a fixed `round_episodes`) or the path, and a resumed run the bytes of an
//!   uninterrupted one.
//!
//! With `planner_every` set, the learner also retrains the planner when that many more env
//! steps have been received (`--sync`: before the round's updates), on the offline sequences
//! mixed with the successful online episodes' landmark sequences, and publishes a snapshot
//! with it at once.
//!
//! Every `eval_every` env steps (at a round's end) the snapshot is evaluated on one fixed set
//! of random pairs drawn apart from the training tasks; the curve goes to `metrics.csv`
//! (stage `finetune`, step = online env steps) and `curve.png`. Every `checkpoint_every` env
//! steps, at the end and on SIGINT/SIGTERM the folder is checkpointed: `replay.npz`, both
//! policies and the planner, then `finetune_state.safetensors` (optimisers, random stream, counters, and
//! checksums of the files before it), each written through a temporary name.
//!
//! The agent acts as its folder's `[agent]` settings say, with the run's overrides
//! (`--approach-step`, `--replan`, ..., as in `qphil eval`) over them; the fine-tuned folder's
//! `config.toml` records the settings it acted with, so `qphil eval --checkpoint` on it
//! evaluates the agent the curve measured.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use ipc_schemas::{EnvStatus, TaskSpec};
use learner::agents::qphil::{load_agent, QphilConfig};
use learner::agents::{AgentOverrides, SlotPolicy};
use learner::finetune::{FinetuneConfig, OnlineQphil, Replay};
use learner::navigation::{Agent, SlotAgent};
use learner::run_dir::Metrics;
use qphil_data::dataset::Dataset;
use qphil_data::rng::{derive_seed, Rng};
use serde::{Deserialize, Serialize};
use sim_workers::{sample_tasks, EnvSpec, TaskSet};

use crate::eval::{Controller, EvalRun, Execution, Report};
use crate::plot::{success_curves, SuccessPoint, SuccessSeries};

/// What `qphil finetune` was asked to do.
pub struct FinetuneRun {
    /// The `qphil train qphil` folder to start from.
    pub checkpoint: PathBuf,
    /// The offline dataset the agent was trained on (the offline half of every batch).
    pub offline: Dataset,
    pub out: PathBuf,
    pub spec: Arc<EnvSpec>,
    pub config: FinetuneConfig,
    pub execution: Execution,
    pub seed: u64,
    pub sync: bool,
    pub resume: bool,
    pub show_progress: bool,
    /// How the agent acts in the rollouts and evaluations, over the folder's `[agent]`
    /// settings; the fine-tuned folder's `config.toml` records the result.
    pub overrides: AgentOverrides,
}

/// One evaluation of the curve.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalPoint {
    pub env_steps: u64,
    pub updates: u64,
    pub success: f64,
    pub ci95: [f64; 2],
}

/// The run's counters, kept in the training state.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Counters {
    pub env_steps: u64,
    /// Training episodes run (task ids are drawn from this count).
    pub episodes: u64,
    /// Episodes in the replay.
    pub replay_episodes: u64,
    pub replay_rows: u64,
    /// Episodes dropped because they ended on a physics error.
    pub dropped: u64,
    pub rounds: u64,
    /// Updates owed but not yet done (`--sync`: the fraction carried to the next round).
    pub update_credit: f64,
    pub snapshots: u64,
    pub next_eval: u64,
    pub next_checkpoint: u64,
    pub evals: Vec<EvalPoint>,
    /// The training metrics at each evaluation: (env steps, name, value).
    pub train_metrics: Vec<(u64, String, f64)>,
    /// Times and worker restarts, kept apart from the state (`finetune_log.json`) so that
    /// a checkpoint's bytes depend on the seed, W and M alone.
    #[serde(skip)]
    pub log: RunLog,
}

/// What a run's checkpoint must not depend on: where the wall time went and how often a
/// worker was replaced (resumed runs continue the counts).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RunLog {
    pub worker_restarts: u64,
    pub wall_s: f64,
    /// Rollouts of the training rounds.
    pub rollout_s: f64,
    /// Updates (the training thread's busy time in the default mode).
    pub update_s: f64,
    pub eval_s: f64,
    /// The wall time of each evaluation of the curve.
    pub eval_wall_s: Vec<f64>,
}

/// The policy the rollouts act with: a version number and the agent behind a lock taken
/// only when the version changed.
pub struct Published {
    version: AtomicU64,
    agent: Mutex<Arc<Agent>>,
}

impl Published {
    fn new(agent: Arc<Agent>) -> Published {
        Published { version: AtomicU64::new(0), agent: Mutex::new(agent) }
    }
    fn set(&self, agent: Arc<Agent>) {
        *self.agent.lock().unwrap() = agent;
        self.version.fetch_add(1, Ordering::Release);
    }
    fn get(&self) -> (u64, Arc<Agent>) {
        let agent = self.agent.lock().unwrap();
        (self.version.load(Ordering::Acquire), agent.clone())
    }
}

/// A finished training episode.
pub struct OnlineEpisode {
    pub task_id: u64,
    pub goal: [f32; 2],
    /// T + 1 observations, T actions.
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub steps: u64,
    /// It ended within the success radius of its goal.
    pub success: bool,
}

/// One slot's episode so far.
#[derive(Default)]
struct Partial {
    task: Option<TaskSpec>,
    obs: Vec<f32>,
    actions: Vec<f32>,
    /// The episode's exploration noise, seeded by its task.
    noise: Option<Rng>,
}

/// The agent on env slots, switching to newer snapshots, recording episodes when `sink` is
/// set.
struct OnlineController {
    agent: SlotAgent,
    published: Arc<Published>,
    version: u64,
    sink: Option<Sender<Msg>>,
    partial: Vec<Partial>,
    dims: (usize, usize),
    /// The std of the Gaussian noise added to the recorded episodes' actions (0: none).
    noise: f32,
    seed: u64,
}

/// The stream of the training episodes' exploration noise.
const NOISE: u64 = 0x6e6f_6973;

impl OnlineController {
    fn new(
        published: Arc<Published>,
        slots: usize,
        seed: u64,
        sink: Option<Sender<Msg>>,
        dims: (usize, usize),
        noise: f32,
    ) -> Self {
        let (version, agent) = published.get();
        let partial = (0..slots).map(|_| Partial::default()).collect();
        let agent = SlotAgent::new(agent, slots, seed);
        OnlineController { agent, published, version, sink, partial, dims, noise, seed: derive_seed(seed, NOISE) }
    }
}

impl Controller for OnlineController {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.agent.start(slot, task.task_id, task.goal);
        let p = &mut self.partial[slot];
        // Whatever the slot held (an episode of a worker that died) is dropped here.
        p.task = Some(*task);
        p.obs.clear();
        p.actions.clear();
        p.noise = (self.noise > 0.0).then(|| Rng::new(derive_seed(self.seed, task.task_id)));
    }
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        self.act_batch(slot, &[true], obs, action);
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        if self.published.version.load(Ordering::Acquire) != self.version {
            let (version, agent) = self.published.get();
            self.agent.set_agent(agent);
            self.version = version;
        }
        self.agent.act_batch(first, running, obs, actions);
        if self.sink.is_some() {
            let (od, ad) = self.dims;
            for (i, _) in running.iter().enumerate().filter(|(_, r)| **r) {
                let p = &mut self.partial[first + i];
                let a = &mut actions[i * ad..(i + 1) * ad];
                if let Some(rng) = p.noise.as_mut() {
                    for v in a.iter_mut() {
                        *v = (*v + self.noise * rng.normal() as f32).clamp(-1.0, 1.0);
                    }
                }
                p.obs.extend_from_slice(&obs[i * od..(i + 1) * od]);
                p.actions.extend_from_slice(a);
            }
        }
    }
    fn finish(&mut self, slot: usize, task: &TaskSpec, status: &EnvStatus, final_obs: &[f32]) {
        let _ = self.agent.finish(slot, [final_obs[0], final_obs[1]]);
        let Some(sink) = &self.sink else { return };
        let p = &mut self.partial[slot];
        if p.task.map(|t| t.task_id) != Some(task.task_id) || status.physics_error() || p.actions.is_empty() {
            return;
        }
        let mut obs = std::mem::take(&mut p.obs);
        obs.extend_from_slice(final_obs);
        let actions = std::mem::take(&mut p.actions);
        let goal = [task.goal[0] as f32, task.goal[1] as f32];
        let steps = (actions.len() / self.dims.1) as u64;
        // The receiver outlives every round; a send fails only when it has stopped.
        let success = status.success();
        let _ = sink.send(Msg::Episode(OnlineEpisode { task_id: task.task_id, goal, obs, actions, steps, success }));
    }
}

/// Runs `tasks` with the published policy, recording into `sink` when given.
fn rollout(
    spec: &Arc<EnvSpec>,
    tasks: &[TaskSpec],
    execution: &Execution,
    published: &Arc<Published>,
    sink: Option<Sender<Msg>>,
    seed: u64,
    noise: f64,
) -> Result<EvalRun> {
    let dims = (spec.obs_dim(), spec.act_dim());
    let sink = Mutex::new(sink);
    let make = |_: &EnvSpec, slots| {
        OnlineController::new(published.clone(), slots, seed, sink.lock().unwrap().clone(), dims, noise as f32)
    };
    crate::eval::evaluate(spec.clone(), tasks, execution, make, false, &|_| {})
}

/// Streams of the run's seed.
const TRAIN_TASKS: u64 = 0x7472_6169;
const EVAL_TASKS: u64 = 0x6576_616c;

/// Round `round`'s training tasks: `n` random pairs, or the start and end of `n` random
/// offline episodes; task ids from `first`.
fn training_tasks(
    spec: &EnvSpec,
    offline: &Dataset,
    config: &FinetuneConfig,
    seed: u64,
    round: u64,
    first: u64,
    n: usize,
) -> Result<Vec<TaskSpec>> {
    let round_seed = derive_seed(derive_seed(seed, TRAIN_TASKS), round);
    let mut tasks = if config.tasks == "dataset" {
        let episodes = offline.episodes();
        let mut rng = Rng::new(round_seed);
        (0..n)
            .map(|i| {
                let e = &episodes[rng.below(episodes.len())];
                let (a, b) = (offline.observation(e.start), offline.observation(e.end - 1));
                TaskSpec {
                    task_id: 0,
                    seed: derive_seed(round_seed, i as u64),
                    start: [a[0] as f64, a[1] as f64],
                    goal: [b[0] as f64, b[1] as f64],
                    group: 0,
                    _pad: 0,
                }
            })
            .collect()
    } else {
        sample_tasks(&spec.maze, TaskSet::Random { count: n }, round_seed).map_err(anyhow::Error::msg)?
    };
    for (i, t) in tasks.iter_mut().enumerate() {
        t.task_id = first + i as u64;
    }
    Ok(tasks)
}

/// The files a fine-tuning folder starts with, copied from the offline run.
const COPIED: &[&str] =
    &["agent.json", "tokenizer.safetensors", "tokenizer.settings.json", "planner.safetensors", "planner.settings.json"];
const STATE: &str = "finetune_state.safetensors";
const REPLAY: &str = "replay.npz";
const SETTINGS: &str = "finetune.toml";
const LOG: &str = "finetune_log.json";
const OFFLINE_METRICS: &str = "offline_metrics.csv";
const POLICIES: [&str; 2] = ["landmark_policy", "goal_policy"];
const PLANNER: &str = "planner.safetensors";

/// Where a run ended.
pub struct FinetuneSummary {
    pub counters: Counters,
    pub updates: u64,
    pub complete: bool,
    pub final_report: Option<Report>,
}

/// Everything one run carries between rounds.
struct Session {
    spec: Arc<EnvSpec>,
    config: FinetuneConfig,
    base: Arc<Agent>,
    out: PathBuf,
    eval_tasks: Vec<TaskSpec>,
    seed: u64,
    execution: Execution,
    show: bool,
    t0: Instant,
    wall_before: f64,
}

impl Session {
    fn wall(&self) -> f64 {
        self.wall_before + self.t0.elapsed().as_secs_f64()
    }

    /// Evaluates the published policy on the fixed pairs; None when interrupted.
    fn evaluate(&self, published: &Arc<Published>, counters: &mut Counters, updates: u64) -> Result<Option<Report>> {
        let t = Instant::now();
        let run = rollout(&self.spec, &self.eval_tasks, &self.execution, published, None, self.seed, 0.0)?;
        counters.log.eval_s += t.elapsed().as_secs_f64();
        counters.log.worker_restarts += run.worker_restarts as u64;
        if !run.complete {
            return Ok(None);
        }
        // The pairs' seed is the one `qphil eval --pairs N --seed S` draws them with.
        let report = Report::new(
            &self.spec,
            &self.base.config.describe(&self.out.display().to_string()),
            &crate::eval::set_name(TaskSet::Random { count: self.eval_tasks.len() }),
            derive_seed(self.seed, EVAL_TASKS),
            run.results,
            t.elapsed().as_secs_f64(),
        );
        counters.evals.push(EvalPoint {
            env_steps: counters.env_steps,
            updates,
            success: report.success_rate,
            ci95: report.success_ci95,
        });
        counters.log.eval_wall_s.push(self.wall());
        if self.show {
            eprintln!(
                "[finetune] {} env steps, {} updates: success {:.1}% ({:.1}-{:.1}) on {} pairs",
                counters.env_steps,
                updates,
                100.0 * report.success_rate,
                100.0 * report.success_ci95[0],
                100.0 * report.success_ci95[1],
                report.episodes.len()
            );
        }
        Ok(Some(report))
    }

    /// `metrics.csv` (the offline run's rows, then the curve and the training metrics) and
    /// `curve.png` (success and its 95% interval against online env steps), rewritten whole.
    fn write_curve(&self, counters: &Counters) -> Result<()> {
        let mut text = std::fs::read_to_string(self.out.join(OFFLINE_METRICS)).unwrap_or_default();
        if text.is_empty() {
            text.push_str(qphil_data::metrics::HEADER);
        }
        for (k, e) in counters.evals.iter().enumerate() {
            let wall = counters.log.eval_wall_s.get(k).copied().unwrap_or(f64::NAN);
            for (name, v) in [
                ("eval/success", e.success),
                ("eval/ci_low", e.ci95[0]),
                ("eval/ci_high", e.ci95[1]),
                ("eval/updates", e.updates as f64),
                ("eval/wall_s", wall),
            ] {
                text.push_str(&qphil_data::metrics::line("finetune", e.env_steps, name, v));
            }
        }
        for (step, name, v) in &counters.train_metrics {
            text.push_str(&qphil_data::metrics::line("finetune", step, name, *v));
        }
        crate::write_atomically(&self.out.join("metrics.csv"), |w| Ok(std::io::Write::write_all(w, text.as_bytes())?))?;
        qphil_data::tensorboard::write_run_events(&self.out, &text).map_err(anyhow::Error::msg)?;
        let points = counters
            .evals
            .iter()
            .map(|e| SuccessPoint { x: e.env_steps as f64, rate: e.success, ci95: e.ci95 })
            .collect();
        let run = SuccessSeries { label: format!("seed {}", self.seed), points };
        let title = format!("{}: fine-tuning, {} pairs", self.spec.name, self.config.eval_pairs);
        let figure = success_curves(&[run], self.config.online_steps as f64, "online env steps", &title)?;
        figure.save(&self.out.join("curve.png"))
    }
}

/// Writes the checkpoint: replay, policies, then the state naming their checksums.
fn save_checkpoint(out: &Path, learner: &OnlineQphil, replay: &Replay, counters: &Counters) -> Result<()> {
    let mut counters = counters.clone();
    counters.replay_episodes = replay.episodes as u64;
    counters.replay_rows = replay.rows() as u64;
    let replay_crc = if replay.rows() > 0 {
        let bytes = replay.data.to_npz_bytes();
        save(out, REPLAY, &bytes)?;
        crc32fast::hash(&bytes)
    } else {
        let _ = std::fs::remove_file(out.join(REPLAY));
        0
    };
    let mut crcs = vec![replay_crc];
    for (name, p) in POLICIES.iter().zip([&learner.landmark_policy, &learner.goal_policy]) {
        let bytes = p.to_bytes(name);
        save(out, &format!("{name}.safetensors"), &bytes)?;
        crcs.push(crc32fast::hash(&bytes));
    }
    // The planner as it plans now (the offline one until a retraining).
    let bytes = learner.planner.to_bytes();
    save(out, PLANNER, &bytes)?;
    crcs.push(crc32fast::hash(&bytes));
    let meta = serde_json::json!({"counters": counters, "checksums": crcs});
    save(out, STATE, &learner.state_bytes(&meta))?;
    save(out, LOG, serde_json::to_string_pretty(&counters.log)?.as_bytes())
}

fn save(out: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    qphil_data::files::save_atomically(&out.join(name), bytes).map_err(anyhow::Error::msg)
}

/// The training thread's messages.
enum Msg {
    Episode(OnlineEpisode),
    /// Write a checkpoint with these counters, then answer.
    Checkpoint(Box<Counters>, Sender<Result<()>>),
    /// The training metrics of the last update, for the curve.
    Metrics(Sender<(u64, Metrics)>),
    /// Answer once the updates owed for the first N env steps received are done.
    WaitUpdates(u64, Sender<()>),
    /// Stop; with `true` after the updates still owed.
    Stop(bool),
}

/// Fine-tunes as `run` says; see the module comment.
pub fn finetune(run: FinetuneRun) -> Result<FinetuneSummary> {
    let FinetuneRun { checkpoint, offline, out, spec, config, execution, seed, sync, resume, show_progress, overrides } =
        run;
    let kind = learner::run_dir::kind_of(&checkpoint).map_err(anyhow::Error::msg)?;
    if kind != "qphil" {
        bail!("{} holds a {kind} agent: qphil finetune fine-tunes QPHIL agents only", checkpoint.display());
    }
    let qconfig_text = std::fs::read_to_string(checkpoint.join("config.toml"))
        .with_context(|| format!("{}: no config.toml", checkpoint.display()))?;
    let qconfig = QphilConfig::from_toml(&qconfig_text).map_err(anyhow::Error::msg)?;
    let has_state = out.join(STATE).exists();
    if resume && !has_state {
        bail!("--resume: {} holds no fine-tuning state ({STATE})", out.display());
    }
    if !resume && out.exists() && std::fs::read_dir(&out)?.next().is_some() {
        bail!(
            "{} is not empty: pass --resume to continue a fine-tuning run there, or choose another --out",
            out.display()
        );
    }
    // The agent (the offline run's, or the fine-tuned policies of the folder being resumed),
    // checked against the env and the dataset before anything is written.
    let mut base = load_agent(if resume { &out } else { &checkpoint }).map_err(anyhow::Error::msg)?;
    overrides.apply(&mut base.config).map_err(anyhow::Error::msg)?;
    let base = Arc::new(base);
    // The folder's settings as it acts: the offline run's, `[agent]` as overridden.
    let config_toml = QphilConfig { agent: base.config.clone(), ..qconfig.clone() }.to_toml();
    if base.goal_policy.obs_dim != spec.obs_dim() || base.goal_policy.act_dim != spec.act_dim() {
        bail!(
            "the agent was trained on {}-d states and {}-d actions; {} has {} and {}",
            base.goal_policy.obs_dim,
            base.goal_policy.act_dim,
            spec.name,
            spec.obs_dim(),
            spec.act_dim()
        );
    }
    let mut learner = OnlineQphil::new(&base, &qconfig, &offline, &config, seed).map_err(anyhow::Error::msg)?;
    if !resume {
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        for f in COPIED {
            let from = checkpoint.join(f);
            if from.exists() {
                let bytes = std::fs::read(&from)?;
                save(&out, f, &bytes)?;
            }
        }
        save(&out, "config.toml", config_toml.as_bytes())?;
        if let Ok(bytes) = std::fs::read(checkpoint.join("metrics.csv")) {
            save(&out, OFFLINE_METRICS, &bytes)?;
        }
        save(&out, SETTINGS, config.to_toml().as_bytes())?;
    } else {
        let before = std::fs::read_to_string(out.join(SETTINGS)).unwrap_or_default();
        let before =
            FinetuneConfig::from_toml(&before).map_err(|e| anyhow!("{}: {e}", out.join(SETTINGS).display()))?;
        if (FinetuneConfig { online_steps: config.online_steps, ..before.clone() }) != config {
            bail!("--resume: the settings differ from the run's ({}); only online_steps may change", SETTINGS);
        }
        save(&out, SETTINGS, config.to_toml().as_bytes())?;
        save(&out, "config.toml", config_toml.as_bytes())?;
    }
    let mut replay = Replay::new(spec.obs_dim(), spec.act_dim());
    let mut counters = Counters { next_eval: 0, next_checkpoint: config.checkpoint_every, ..Default::default() };
    if resume {
        let bytes = std::fs::read(out.join(STATE))?;
        let meta = learner.restore_state(&bytes).map_err(|e| anyhow!("{}: {e}", out.join(STATE).display()))?;
        counters = serde_json::from_value(meta["counters"].clone()).context("fine-tuning state: counters")?;
        if let Ok(text) = std::fs::read_to_string(out.join(LOG)) {
            counters.log = serde_json::from_str(&text).unwrap_or_default();
        }
        counters.log.eval_wall_s.truncate(counters.evals.len());
        let crcs: Vec<u32> =
            serde_json::from_value(meta["checksums"].clone()).context("fine-tuning state: checksums")?;
        let check = |name: &str, bytes: &[u8], crc: u32| -> Result<()> {
            if crc32fast::hash(bytes) != crc {
                bail!(
                    "{}: not the file the last checkpoint wrote (interrupted between files?)",
                    out.join(name).display()
                );
            }
            Ok(())
        };
        if counters.replay_rows > 0 {
            let bytes = std::fs::read(out.join(REPLAY)).with_context(|| format!("{}", out.join(REPLAY).display()))?;
            check(REPLAY, &bytes, crcs[0])?;
            let data = Dataset::from_npz_bytes(&bytes, REPLAY).map_err(|e| anyhow!("{e}"))?;
            replay = Replay::from_dataset(data, &base.landmarks.tokenizer)
                .map_err(|e| anyhow!("{}: {e}", out.join(REPLAY).display()))?;
        }
        for (k, name) in POLICIES.iter().enumerate() {
            let file = format!("{name}.safetensors");
            check(&file, &std::fs::read(out.join(&file))?, crcs[k + 1])?;
        }
        // States written before the planner was checkpointed name three files.
        if let Some(&crc) = crcs.get(3) {
            check(PLANNER, &std::fs::read(out.join(PLANNER))?, crc)?;
        }
        learner.refresh(&replay, &base.landmarks);
    }
    let eval_tasks =
        sample_tasks(&spec.maze, TaskSet::Random { count: config.eval_pairs }, derive_seed(seed, EVAL_TASKS))
            .map_err(anyhow::Error::msg)?;
    let session = Session {
        spec,
        config,
        base,
        out,
        eval_tasks,
        seed,
        execution,
        show: show_progress,
        t0: Instant::now(),
        wall_before: counters.log.wall_s,
    };
    runtime::process::install_termination_handler();
    if sync {
        run_sync(&session, &offline, learner, replay, counters)
    } else {
        run_async(&session, &offline, learner, replay, counters)
    }
}

/// The env slots of one round.
fn slots(execution: &Execution) -> usize {
    match execution {
        Execution::InProcess { jobs, envs } => jobs * envs,
        Execution::Workers { workers, envs, .. } => workers * envs,
    }
}

fn round_episodes(s: &Session) -> usize {
    if s.config.round_episodes > 0 {
        s.config.round_episodes
    } else {
        4 * slots(&s.execution)
    }
}

fn record_metrics(counters: &mut Counters, metrics: &Metrics) {
    let at = counters.env_steps;
    counters.train_metrics.extend(metrics.iter().map(|(n, v)| (at, n.to_string(), *v)));
}

/// Evaluates when due and checkpoints when due (`force` at the end). Returns false when
/// interrupted.
fn milestones(
    s: &Session,
    published: &Arc<Published>,
    counters: &mut Counters,
    updates: u64,
    force: bool,
    last_metrics: Option<&Metrics>,
    mut checkpoint: impl FnMut(&Counters) -> Result<()>,
) -> Result<(bool, Option<Report>)> {
    let mut report = None;
    let evaluated = counters.evals.last().map(|e| e.env_steps);
    if counters.env_steps >= counters.next_eval || (force && evaluated != Some(counters.env_steps)) {
        match s.evaluate(published, counters, updates)? {
            None => return Ok((false, None)),
            Some(r) => report = Some(r),
        }
        if let Some(m) = last_metrics {
            record_metrics(counters, m);
        }
        while counters.next_eval <= counters.env_steps {
            counters.next_eval += s.config.eval_every;
        }
        counters.log.wall_s = s.wall();
        s.write_curve(counters)?;
    }
    if counters.env_steps >= counters.next_checkpoint || force {
        while counters.next_checkpoint <= counters.env_steps {
            counters.next_checkpoint += s.config.checkpoint_every;
        }
        counters.log.wall_s = s.wall();
        checkpoint(counters)?;
    }
    Ok((true, report))
}

fn run_sync(
    s: &Session,
    offline: &Dataset,
    mut learner: OnlineQphil,
    mut replay: Replay,
    mut counters: Counters,
) -> Result<FinetuneSummary> {
    let published = Arc::new(Published::new(Arc::new(learner.snapshot(&s.base))));
    let mut last_metrics: Option<Metrics> = None;
    let mut report = None;
    let mut complete = true;
    let (ok, r) = milestones(s, &published, &mut counters, learner.updates, false, None, |_| Ok(()))?;
    report = r.or(report);
    if !ok {
        complete = false;
    }
    while complete && counters.env_steps < s.config.online_steps {
        let n = round_episodes(s);
        let tasks = training_tasks(&s.spec, offline, &s.config, s.seed, counters.rounds, counters.episodes, n)?;
        let (tx, rx) = channel();
        let t = Instant::now();
        let run = rollout(&s.spec, &tasks, &s.execution, &published, Some(tx), s.seed, s.config.explore_noise)?;
        if !run.complete || runtime::process::termination_requested() {
            // The round is dropped whole: a resumed run replays it from its start.
            complete = false;
            break;
        }
        counters.log.rollout_s += t.elapsed().as_secs_f64();
        counters.log.worker_restarts += run.worker_restarts as u64;
        let mut episodes: Vec<OnlineEpisode> =
            rx.try_iter().filter_map(|m| if let Msg::Episode(e) = m { Some(e) } else { None }).collect();
        episodes.sort_by_key(|e| e.task_id);
        counters.dropped += (run.results.len() - episodes.len()) as u64;
        for e in &episodes {
            replay
                .push_episode(&e.obs, &e.actions, e.goal, e.success, &s.base.landmarks.tokenizer)
                .map_err(|m| anyhow!("task {}: {m}", e.task_id))?;
        }
        counters.env_steps += run.results.iter().map(|r| r.steps as u64).sum::<u64>();
        counters.episodes += tasks.len() as u64;
        counters.rounds += 1;
        learner.refresh(&replay, &s.base.landmarks);
        counters.update_credit += s.config.updates_per_step * run.results.iter().map(|r| r.steps as f64).sum::<f64>();
        let owed = counters.update_credit.floor();
        counters.update_credit -= owed;
        let t = Instant::now();
        learner.retrain_planner_if_due(counters.env_steps, &replay).map_err(anyhow::Error::msg)?;
        for _ in 0..owed as u64 {
            last_metrics = Some(learner.update(offline, &replay).map_err(anyhow::Error::msg)?);
        }
        counters.log.update_s += t.elapsed().as_secs_f64();
        published.set(Arc::new(learner.snapshot(&s.base)));
        counters.snapshots += 1;
        if s.show {
            eprintln!(
                "[finetune] round {}: {} env steps, {} episodes in the replay, {} updates",
                counters.rounds, counters.env_steps, replay.episodes, learner.updates
            );
        }
        let done = counters.env_steps >= s.config.online_steps;
        let (ok, r) = milestones(s, &published, &mut counters, learner.updates, done, last_metrics.as_ref(), |c| {
            save_checkpoint(&s.out, &learner, &replay, c)
        })?;
        report = r.or(report);
        if !ok {
            complete = false;
        }
    }
    counters.replay_episodes = replay.episodes as u64;
    counters.replay_rows = replay.rows() as u64;
    if !complete {
        counters.log.wall_s = s.wall();
        save_checkpoint(&s.out, &learner, &replay, &counters)?;
    }
    Ok(FinetuneSummary { updates: learner.updates, counters, complete, final_report: report })
}

/// The training thread of the default mode: updates while it owes updates, publishes a
/// snapshot every `snapshot_every` updates, answers checkpoint and metric requests.
fn train_online(
    s: &Session,
    offline: &Dataset,
    learner: &mut OnlineQphil,
    replay: &mut Replay,
    env_steps: u64,
    rx: Receiver<Msg>,
    published: &Published,
) -> Result<(u64, f64)> {
    let mut received = env_steps;
    let mut busy = 0.0;
    let mut dirty = false;
    let mut snapshots = 0;
    let mut last: Metrics = Metrics::new();
    let mut waiters: Vec<(u64, Sender<()>)> = Vec::new();
    let owed = |received: u64, updates: u64| (s.config.updates_per_step * received as f64).floor() as u64 > updates;
    loop {
        waiters.retain(|(steps, reply)| {
            let waiting = owed((*steps).min(received), learner.updates);
            if !waiting {
                let _ = reply.send(());
            }
            waiting
        });
        let msg = if owed(received, learner.updates) {
            rx.try_recv().ok()
        } else {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(m) => Some(m),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => break,
            }
        };
        match msg {
            Some(Msg::Episode(e)) => {
                replay
                    .push_episode(&e.obs, &e.actions, e.goal, e.success, &s.base.landmarks.tokenizer)
                    .map_err(|m| anyhow!("task {}: {m}", e.task_id))?;
                received += e.steps;
                dirty = true;
                let t = Instant::now();
                if learner.retrain_planner_if_due(received, replay).map_err(anyhow::Error::msg)? {
                    published.set(Arc::new(learner.snapshot(&s.base)));
                    snapshots += 1;
                }
                busy += t.elapsed().as_secs_f64();
            }
            Some(Msg::Checkpoint(counters, reply)) => {
                let mut c = *counters;
                c.snapshots += snapshots;
                let _ = reply.send(save_checkpoint(&s.out, learner, replay, &c));
            }
            Some(Msg::Metrics(reply)) => {
                let _ = reply.send((learner.updates, last.clone()));
            }
            Some(Msg::WaitUpdates(steps, reply)) => waiters.push((steps, reply)),
            Some(Msg::Stop(finish)) => {
                learner.refresh(replay, &s.base.landmarks);
                let t = Instant::now();
                while finish && owed(received, learner.updates) {
                    learner.update(offline, replay).map_err(anyhow::Error::msg)?;
                }
                busy += t.elapsed().as_secs_f64();
                break;
            }
            None => {}
        }
        if owed(received, learner.updates) {
            if dirty && learner.updates.is_multiple_of(s.config.snapshot_every) {
                learner.refresh(replay, &s.base.landmarks);
                dirty = false;
            }
            let t = Instant::now();
            last = learner.update(offline, replay).map_err(anyhow::Error::msg)?;
            busy += t.elapsed().as_secs_f64();
            if learner.updates.is_multiple_of(s.config.snapshot_every) {
                published.set(Arc::new(learner.snapshot(&s.base)));
                snapshots += 1;
            }
        }
    }
    published.set(Arc::new(learner.snapshot(&s.base)));
    Ok((snapshots + 1, busy))
}

fn run_async(
    s: &Session,
    offline: &Dataset,
    mut learner: OnlineQphil,
    mut replay: Replay,
    mut counters: Counters,
) -> Result<FinetuneSummary> {
    let published = Arc::new(Published::new(Arc::new(learner.snapshot(&s.base))));
    let (tx, rx) = channel::<Msg>();
    let mut complete = true;
    let mut report = None;
    let start_steps = counters.env_steps;
    let result: Result<()> = std::thread::scope(|scope| {
        let trainer = {
            let (learner, replay, published) = (&mut learner, &mut replay, &*published);
            scope.spawn(move || train_online(s, offline, learner, replay, start_steps, rx, published))
        };
        let checkpoint = |c: &Counters| -> Result<()> {
            let (r, a) = channel();
            tx.send(Msg::Checkpoint(Box::new(c.clone()), r)).map_err(|_| anyhow!("the training thread stopped"))?;
            a.recv().map_err(|_| anyhow!("the training thread stopped"))?
        };
        let mut previous_round_end = counters.env_steps;
        let outcome = (|| -> Result<()> {
            let (ok, r) = milestones(s, &published, &mut counters, learner_state(&tx).0, false, None, |_| Ok(()))?;
            report = r.or(report.take());
            if !ok {
                complete = false;
                return Ok(());
            }
            while counters.env_steps < s.config.online_steps {
                // Rollouts run at most one round ahead of the updates they owe: this round
                // overlaps the updates on the last one, and the ratio holds through the run.
                let (r, a) = channel();
                tx.send(Msg::WaitUpdates(previous_round_end, r)).map_err(|_| anyhow!("the training thread stopped"))?;
                a.recv().map_err(|_| anyhow!("the training thread stopped"))?;
                previous_round_end = counters.env_steps;
                let n = round_episodes(s);
                let tasks = training_tasks(&s.spec, offline, &s.config, s.seed, counters.rounds, counters.episodes, n)?;
                let t = Instant::now();
                let run = rollout(
                    &s.spec,
                    &tasks,
                    &s.execution,
                    &published,
                    Some(tx.clone()),
                    s.seed,
                    s.config.explore_noise,
                )?;
                counters.log.rollout_s += t.elapsed().as_secs_f64();
                counters.log.worker_restarts += run.worker_restarts as u64;
                let steps: u64 = run.results.iter().map(|r| r.steps as u64).sum();
                counters.env_steps += steps;
                counters.episodes += tasks.len() as u64;
                counters.rounds += 1;
                counters.dropped += run.results.iter().filter(|r| r.physics_error).count() as u64;
                if !run.complete || runtime::process::termination_requested() {
                    complete = false;
                    return Ok(());
                }
                let done = counters.env_steps >= s.config.online_steps;
                let (updates, metrics) = learner_state(&tx);
                let (ok, r) = milestones(s, &published, &mut counters, updates, done, metrics.as_ref(), checkpoint)?;
                report = r.or(report.take());
                if !ok {
                    complete = false;
                    return Ok(());
                }
            }
            Ok(())
        })();
        let _ = tx.send(Msg::Stop(complete && outcome.is_ok()));
        let (snapshots, busy) = trainer.join().expect("training thread")?;
        counters.snapshots += snapshots;
        counters.log.update_s += busy;
        outcome
    });
    result?;
    counters.log.wall_s = s.wall();
    counters.replay_episodes = replay.episodes as u64;
    counters.replay_rows = replay.rows() as u64;
    // The last checkpoint: after the updates still owed at the end, or where SIGINT stopped.
    save_checkpoint(&s.out, &learner, &replay, &counters)?;
    Ok(FinetuneSummary { updates: learner.updates, counters, complete, final_report: report })
}

/// The training thread's update count and the metrics of its last update (0 and none
/// when it has stopped).
fn learner_state(tx: &Sender<Msg>) -> (u64, Option<Metrics>) {
    let (r, a) = channel();
    if tx.send(Msg::Metrics(r)).is_err() {
        return (0, None);
    }
    a.recv().map_or((0, None), |(u, m)| (u, Some(m)))
}
