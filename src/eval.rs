//! Evaluation: run a policy over a list of tasks and gather one result per task, either in
//! this process (batches of envs, one per thread) or through the runtime's worker processes
//! ([`Execution`]), both on the runtime's one schedule and the simulator's one stepping path.
//! Each task's episode depends only on the task (its reset noise comes from the task seed)
//! and on the policy, never on which thread, worker or env slot ran it, so results do not
//! depend on `--jobs`, `--workers` or the batch size.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ipc_schemas::{EnvCommand, EnvStatus, TaskSpec};
use learner::agents::EpisodePlan;
use serde::{Deserialize, Serialize};
use sim_workers::expert::Expert;
use sim_workers::maze::{Cell, Maze};
use sim_workers::{sample_tasks, EnvBatch, EnvSpec, TaskSet};

use crate::progress::ProgressLine;

/// The outcome of one task's episode.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeResult {
    pub task_id: u64,
    /// OGBench task number (1..=5), 0 otherwise.
    pub group: u32,
    pub start: [f64; 2],
    pub goal: [f64; 2],
    pub success: bool,
    pub steps: u32,
    pub final_distance: f32,
    /// The episode ended on a physics blow-up (its result is void).
    pub physics_error: bool,
    pub final_position: [f32; 2],
    /// A planning agent's plan and how far along it the episode got (absent for the expert).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan: Option<EpisodePlan>,
    /// A trained agent's position [`crate::agents::TRAIL`] steps before the episode's end
    /// (absent for the expert and for shorter episodes): [`FailureMotion`] tells from it
    /// whether a failed episode stalled or was still moving toward the goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_before_end: Option<[f32; 2]>,
}

impl EpisodeResult {
    /// The result of `task` from the status of the step that ended it and the observation
    /// after that step.
    pub fn new(task: &TaskSpec, s: &EnvStatus, obs: &[f32]) -> EpisodeResult {
        EpisodeResult {
            task_id: task.task_id,
            group: task.group,
            start: task.start,
            goal: task.goal,
            success: s.success(),
            steps: s.steps,
            final_distance: s.goal_distance,
            physics_error: s.physics_error(),
            final_position: [obs[0], obs[1]],
            plan: None,
            position_before_end: None,
        }
    }
}

/// The policy side of both paths is the runtime's [`Controller`]: told when env slot `i`
/// starts a task, asked for the actions of a batch of slots.
pub use runtime::Controller;

/// Splits a run's `tasks` into those still to run and the results of an earlier report of
/// the same run (`--resume`). Refuses a report whose episodes are not this run's tasks: an
/// unknown task id, a start or goal other than the task's, or a task recorded twice.
pub fn resumed(
    episodes: Vec<EpisodeResult>,
    tasks: &[TaskSpec],
) -> anyhow::Result<(Vec<TaskSpec>, Vec<EpisodeResult>)> {
    let by_id: std::collections::HashMap<u64, &TaskSpec> = tasks.iter().map(|t| (t.task_id, t)).collect();
    let mut done = HashSet::new();
    for e in &episodes {
        let t = by_id.get(&e.task_id).ok_or_else(|| {
            anyhow::anyhow!("cannot resume: the results file has task {}, which this run does not have", e.task_id)
        })?;
        if t.start != e.start || t.goal != e.goal || t.group != e.group {
            anyhow::bail!(
                "cannot resume: task {} of the results file goes from {:?} to {:?} (group {}), this run's from {:?} to {:?} (group {})",
                e.task_id, e.start, e.goal, e.group, t.start, t.goal, t.group
            );
        }
        if !done.insert(e.task_id) {
            anyhow::bail!("cannot resume: the results file records task {} twice", e.task_id);
        }
    }
    let left = tasks.iter().filter(|t| !done.contains(&t.task_id)).copied().collect();
    Ok((left, episodes))
}

/// The scripted expert, one per env slot.
pub struct ExpertPolicy {
    experts: Vec<Expert>,
}

impl ExpertPolicy {
    pub fn new(spec: &EnvSpec, envs: usize) -> ExpertPolicy {
        ExpertPolicy { experts: (0..envs).map(|_| Expert::new(spec)).collect() }
    }
}

impl Controller for ExpertPolicy {
    fn start(&mut self, i: usize, task: &TaskSpec) {
        self.experts[i].reset(task.goal);
    }
    fn act(&mut self, i: usize, obs: &[f32], action: &mut [f32]) {
        self.experts[i].act(obs, action);
    }
}

/// Where the episodes run.
#[derive(Clone, Debug)]
pub enum Execution {
    /// In this process: `jobs` threads of `envs` envs each.
    InProcess { jobs: usize, envs: usize },
    /// Through the runtime: `workers` worker processes of `envs` envs each, started with
    /// `command`; a worker silent for `reply_timeout` is replaced; both sides poll for an
    /// answer for `spin` before they block.
    Workers { workers: usize, envs: usize, command: runtime::WorkerCommand, reply_timeout: Duration, spin: Duration },
}

impl Execution {
    /// The worker command for `spec`'s env: this program's `sim-worker` subcommand.
    pub fn workers(
        workers: usize,
        envs: usize,
        env_args: Vec<String>,
        reply_timeout: Duration,
        spin: Duration,
    ) -> anyhow::Result<Execution> {
        let program = std::env::current_exe()?;
        let mut args = vec!["sim-worker".to_string()];
        args.extend(env_args);
        Ok(Execution::Workers { workers, envs, command: runtime::WorkerCommand { program, args }, reply_timeout, spin })
    }

    pub fn describe(&self) -> String {
        match self {
            Execution::InProcess { jobs, envs } => format!("in process, {jobs} threads x {envs} envs"),
            Execution::Workers { workers, envs, .. } => format!("{workers} worker processes x {envs} envs"),
        }
    }

    /// The env slots stepped at once: threads or workers times their envs.
    pub fn slots(&self) -> usize {
        match self {
            Execution::InProcess { jobs, envs } => jobs * envs,
            Execution::Workers { workers, envs, .. } => workers * envs,
        }
    }
}

/// Where episodes run on this machine, before the env is known (`qphil eval`'s and `qphil
/// host`'s flags): `workers` worker processes of `envs` envs, or, with none, `jobs` threads.
#[derive(Clone, Debug)]
pub struct LocalRun {
    pub workers: usize,
    pub jobs: usize,
    pub envs: usize,
    pub worker_timeout: Duration,
    pub spin: Duration,
}

impl LocalRun {
    /// The execution for the env that the worker arguments `env_args` build.
    pub fn execution(&self, env_args: Vec<String>) -> anyhow::Result<Execution> {
        if self.workers == 0 {
            Ok(Execution::InProcess { jobs: self.jobs, envs: self.envs })
        } else {
            Execution::workers(self.workers, self.envs, env_args, self.worker_timeout, self.spin)
        }
    }
}

/// The episodes of a run: in task order; `complete` is false when SIGINT/SIGTERM stopped it.
pub struct EvalRun {
    pub results: Vec<EpisodeResult>,
    pub complete: bool,
    pub worker_restarts: usize,
}

/// Runs every task once as `execution` says: both paths go through the runtime's one
/// schedule and the simulator's one stepping path ([`EnvBatch::apply`]), so they differ only
/// in where the envs live. `make_policy(spec, slots)` builds a controller of `slots` env
/// slots (one per thread in process, one for all workers).
/// `on_tick` is called with every progress report (about every 100 ms, and at the end).
pub fn evaluate<P: Controller>(
    spec: Arc<EnvSpec>,
    tasks: &[TaskSpec],
    execution: &Execution,
    make_policy: impl Fn(&EnvSpec, usize) -> P + Sync,
    show_progress: bool,
    on_tick: &(dyn Fn(&runtime::RunProgress) + Sync),
) -> anyhow::Result<EvalRun> {
    let mut feed = runtime::FixedTasks::new(tasks);
    evaluate_feed(spec, &mut feed, execution, make_policy, show_progress, on_tick)
}

/// [`evaluate`] over the tasks of `feed` as they arrive (a host's chunks): the envs, threads
/// and workers stay up until the feed is closed and its last task has finished.
pub fn evaluate_feed<P: Controller>(
    spec: Arc<EnvSpec>,
    feed: &mut (dyn runtime::TaskFeed + Send),
    execution: &Execution,
    make_policy: impl Fn(&EnvSpec, usize) -> P + Sync,
    show_progress: bool,
    on_tick: &(dyn Fn(&runtime::RunProgress) + Sync),
) -> anyhow::Result<EvalRun> {
    let line = ProgressLine::new();
    let report = |p: &runtime::RunProgress| {
        on_tick(p);
        if show_progress {
            let pct = if p.done > 0 { 100.0 * p.successes as f64 / p.done as f64 } else { 0.0 };
            let restarts = if p.restarts > 0 { format!("  {} worker restarts", p.restarts) } else { String::new() };
            let rate = p.env_steps as f64 / line.elapsed().max(1e-9);
            line.update("tasks", p.done, p.total, &format!("success {pct:.1}%  {rate:.0} env steps/s{restarts}"));
        }
    };
    let summary = match execution {
        Execution::InProcess { jobs, envs } => {
            let config = runtime::LocalConfig {
                threads: (*jobs).max(1),
                envs_per_thread: *envs,
                obs_dim: spec.obs_dim(),
                act_dim: spec.act_dim(),
            };
            let make = |_thread: usize| {
                let mut batch = EnvBatch::new(spec.clone(), *envs);
                let step = move |c: &[EnvCommand], a: &[f32], o: &mut [f32], s: &mut [EnvStatus]| {
                    batch.apply(c, a, o, s).expect("the runtime sized the buffers")
                };
                (step, make_policy(&spec, *envs))
            };
            runtime::run_in_process_feed(&config, feed, make, report)?
        }
        Execution::Workers { workers, envs, command, reply_timeout, spin } => {
            let config = runtime::RolloutConfig {
                workers: *workers,
                envs_per_worker: *envs,
                obs_dim: spec.obs_dim(),
                act_dim: spec.act_dim(),
                reply_timeout: *reply_timeout,
                max_failures: 3,
                spin: *spin,
            };
            let mut controller = make_policy(&spec, workers * envs);
            runtime::run_feed(&config, command, feed, &mut controller, report)?
        }
    };
    let results = summary.outcomes.iter().map(|o| EpisodeResult::new(&o.task, &o.status, &o.final_obs)).collect();
    Ok(EvalRun { results, complete: summary.complete, worker_restarts: summary.progress.restarts })
}

/// One evaluation: the env, the tasks (drawn from `set` with `seed`), where they run, and
/// an earlier report of the same run to finish (`--resume`).
pub struct EvalRequest {
    pub spec: Arc<EnvSpec>,
    pub set: TaskSet,
    pub seed: u64,
    pub execution: Execution,
    pub resume: Option<Report>,
    pub show_progress: bool,
    /// Where to write the report of the episodes finished so far (`"complete": false`)
    /// while the run goes on: every [`PARTIAL_EVERY`] or every 1% of the tasks, whichever
    /// comes first (but not more often than every [`PARTIAL_MIN_GAP`]), so a killed run
    /// loses at most that much (`--resume` finishes it).
    pub partial: Option<std::path::PathBuf>,
}

/// The longest time between two writes of a run's partial report.
pub const PARTIAL_EVERY: Duration = Duration::from_secs(30);

/// The shortest: a run that finishes 1% of its tasks faster than this (100,000 point-mass
/// pairs do, every 50 ms) writes once per gap instead, so its partial writes cost little
/// (measured: every 1% made such a run 1.55x slower) and a kill loses at most this long.
pub const PARTIAL_MIN_GAP: Duration = Duration::from_secs(1);

impl EvalRequest {
    /// A request over `set` with `seed`, in `execution`, with no earlier report and no
    /// progress line.
    pub fn new(spec: Arc<EnvSpec>, set: TaskSet, seed: u64, execution: Execution) -> EvalRequest {
        EvalRequest { spec, set, seed, execution, resume: None, show_progress: false, partial: None }
    }
}

/// How `results.json` names a task set.
pub fn set_name(set: TaskSet) -> String {
    match set {
        TaskSet::D4rl { episodes } => format!("d4rl x {episodes}"),
        TaskSet::Ogbench { episodes } => format!("ogbench 5 x {episodes}"),
        TaskSet::Random { count } => format!("random pairs x {count}"),
    }
}

/// Whether `set` extends the task set a `results.json` names `earlier`: random pairs (or
/// D4RL episodes) with at most as many tasks. Task `k` of those samplers depends on the seed
/// and `k` alone, so the smaller run's tasks are the first of the larger one's, and
/// `--resume` with a larger `--pairs` runs only the new ones. OGBench's task ids depend on
/// the episodes per task, so its sets extend none.
pub fn extends(set: TaskSet, earlier: &str) -> bool {
    let Some(m) = earlier.rsplit(' ').next().and_then(|m| m.parse::<usize>().ok()) else { return false };
    let (smaller, n) = match set {
        TaskSet::D4rl { episodes } => (TaskSet::D4rl { episodes: m }, episodes),
        TaskSet::Random { count } => (TaskSet::Random { count: m }, count),
        TaskSet::Ogbench { .. } => return false,
    };
    m <= n && set_name(smaller) == earlier
}

/// Runs the scripted expert over the request's tasks: the report of
/// `qphil eval --policy expert` (and of the demo).
pub fn evaluate_expert(request: EvalRequest) -> anyhow::Result<Report> {
    evaluate_tasks(request, "expert", ExpertPolicy::new, |_| {})
}

/// The bookkeeping of one evaluation whatever runs its episodes: its tasks (drawn from the
/// set and seed, less those an earlier report of the same run holds) and how a report is
/// made of the episodes finished so far.
pub struct RunRecord {
    spec: Arc<EnvSpec>,
    policy: String,
    tasks_name: String,
    seed: u64,
    /// Where the episodes ran, as the report says.
    pub execution: String,
    /// The earlier report's episodes, wall time, worker restarts and lost hosts
    /// (`--resume`): a resumed report counts the whole run's.
    earlier: Vec<EpisodeResult>,
    earlier_wall: f64,
    earlier_restarts: usize,
    earlier_hosts_lost: usize,
    started: std::time::Instant,
    /// The tasks still to run, in task order.
    pub tasks: Vec<TaskSpec>,
    /// Every task of the run, including the earlier report's.
    pub total: usize,
}

impl RunRecord {
    /// Draws the tasks of `set` with `seed`; with `resume`, keeps the earlier report's
    /// episodes (refused unless it is of the same env, policy and seed, and of `set`'s tasks
    /// or of fewer that `set` [`extends`]).
    pub fn start(
        spec: Arc<EnvSpec>,
        set: TaskSet,
        seed: u64,
        policy: &str,
        execution: String,
        resume: Option<Report>,
    ) -> anyhow::Result<RunRecord> {
        let tasks_name = set_name(set);
        let mut tasks = sample_tasks(&spec.maze, set, seed).map_err(anyhow::Error::msg)?;
        let total = tasks.len();
        let (mut earlier, mut earlier_wall, mut earlier_restarts, mut earlier_hosts_lost) = (Vec::new(), 0.0, 0, 0);
        if let Some(prev) = resume {
            prev.check_same_run(&spec, policy, set, seed)?;
            (earlier_wall, earlier_restarts, earlier_hosts_lost) =
                (prev.wall_seconds, prev.worker_restarts, prev.hosts_lost);
            (tasks, earlier) = resumed(prev.episodes, &tasks)?;
        }
        Ok(RunRecord {
            spec,
            policy: policy.into(),
            tasks_name,
            seed,
            execution,
            earlier,
            earlier_wall,
            earlier_restarts,
            earlier_hosts_lost,
            started: std::time::Instant::now(),
            tasks,
            total,
        })
    }

    /// The report of the earlier episodes and `new` ones; its worker restarts and lost hosts
    /// are the earlier report's plus this run's so far (`restarts`, `hosts_lost`), in the
    /// partial reports as in the final one.
    pub fn report(&self, new: Vec<EpisodeResult>, complete: bool, restarts: usize, hosts_lost: usize) -> Report {
        let mut episodes = self.earlier.clone();
        episodes.extend(new);
        episodes.sort_by_key(|e| e.task_id);
        let wall = self.earlier_wall + self.started.elapsed().as_secs_f64();
        let mut report = Report::new(&self.spec, &self.policy, &self.tasks_name, self.seed, episodes, wall);
        report.complete = complete;
        report.execution = self.execution.clone();
        report.worker_restarts = self.earlier_restarts + restarts;
        report.hosts_lost = self.earlier_hosts_lost + hosts_lost;
        report
    }
}

/// When a running evaluation rewrites its partial report: `done` of `total` tasks finished,
/// `last` of them in the last write, `since` ago (see [`EvalRequest::partial`]).
fn partial_due(done: usize, last: usize, since: Duration, total: usize) -> bool {
    let every_tasks = total.div_ceil(100).max(1);
    done > last && (since >= PARTIAL_EVERY || (done >= last + every_tasks && since >= PARTIAL_MIN_GAP))
}

/// The partial reports of a running evaluation (`EvalRequest::partial`, and the same for
/// `qphil eval --hosts`): made when due, serialised and written on a thread of their own,
/// off the rollouts' path. One waits at most; a newer one replaces any that could not be
/// queued. A failed write is reported once and the run goes on (its final write says more).
pub struct PartialWriter {
    queue: Option<std::sync::mpsc::SyncSender<Report>>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// When the last report was queued, and with how many finished tasks.
    written: Mutex<(std::time::Instant, usize)>,
}

impl PartialWriter {
    /// A writer to `path`; with none, it writes nothing.
    pub fn start(path: Option<std::path::PathBuf>) -> PartialWriter {
        let (queue, thread) = match path {
            Some(path) => {
                let (queue, queued) = std::sync::mpsc::sync_channel::<Report>(1);
                let thread = std::thread::spawn(move || {
                    let mut warned = false;
                    for report in queued {
                        if let Err(e) = report.save_compact(&path) {
                            if !warned {
                                eprintln!("warning: writing the partial results to {}: {e:#}", path.display());
                            }
                            warned = true;
                        }
                    }
                });
                (Some(queue), Some(thread))
            }
            None => (None, None),
        };
        PartialWriter { queue, thread, written: Mutex::new((std::time::Instant::now(), 0)) }
    }

    /// With `done` of `total` tasks finished: queues `report()` when a write is due.
    pub fn offer(&self, done: usize, total: usize, report: impl FnOnce() -> Report) {
        let Some(queue) = &self.queue else { return };
        let mut w = self.written.lock().unwrap();
        if !partial_due(done, w.1, w.0.elapsed(), total) {
            return;
        }
        *w = (std::time::Instant::now(), done);
        let _ = queue.try_send(report());
    }

    /// Waits for the last queued write: call before the final report is written.
    pub fn finish(mut self) {
        self.queue = None;
        if let Some(t) = self.thread.take() {
            t.join().expect("the partial results writer");
        }
    }
}

/// Draws the request's tasks and runs `make_policy`'s policy over them into a report under
/// the name `policy`; `finish` adds to the new episodes' results (a plan) before a report
/// is made of them (the final one, and each partial one). With `resume`, the tasks the
/// earlier report holds are kept.
pub fn evaluate_tasks<P: Controller>(
    request: EvalRequest,
    policy: &str,
    make_policy: impl Fn(&EnvSpec, usize) -> P + Sync,
    finish: impl Fn(&mut [EpisodeResult]) + Sync,
) -> anyhow::Result<Report> {
    let EvalRequest { spec, set, seed, execution, resume, show_progress, partial } = request;
    let record = RunRecord::start(spec.clone(), set, seed, policy, execution.describe(), resume)?;
    // Every finished episode's result, as the controllers are told of it, for the partial
    // reports.
    let finished: Arc<Mutex<Vec<EpisodeResult>>> = Arc::default();
    let writer = PartialWriter::start(partial);
    let tick = |progress: &runtime::RunProgress| {
        let n = finished.lock().unwrap().len();
        writer.offer(n, record.total, || {
            let mut new = finished.lock().unwrap().clone();
            finish(&mut new);
            record.report(new, false, progress.restarts, 0)
        });
    };
    let make = |spec: &EnvSpec, slots: usize| {
        let finished = finished.clone();
        Recorded::new(make_policy(spec, slots), move |r| finished.lock().unwrap().push(r))
    };
    let run = evaluate(spec.clone(), &record.tasks, &execution, make, show_progress, &tick);
    writer.finish();
    let run = run?;
    let mut results = run.results;
    finish(&mut results);
    Ok(record.report(results, run.complete, run.worker_restarts, 0))
}

/// A controller that also hands the result of each episode it is told has finished to
/// `on_finish` (after the inner controller's own `finish`, so an agent's plan is there).
pub struct Recorded<P, F> {
    inner: P,
    on_finish: F,
}

impl<P: Controller, F: FnMut(EpisodeResult)> Recorded<P, F> {
    pub fn new(inner: P, on_finish: F) -> Recorded<P, F> {
        Recorded { inner, on_finish }
    }
}

impl<P: Controller, F: FnMut(EpisodeResult)> Controller for Recorded<P, F> {
    fn start(&mut self, slot: usize, task: &TaskSpec) {
        self.inner.start(slot, task)
    }
    fn finish(&mut self, slot: usize, task: &TaskSpec, status: &EnvStatus, final_obs: &[f32]) {
        self.inner.finish(slot, task, status, final_obs);
        (self.on_finish)(EpisodeResult::new(task, status, final_obs));
    }
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
        self.inner.act(slot, obs, action)
    }
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        self.inner.act_batch(first, running, obs, actions)
    }
}

/// Wilson 95% interval of a success rate.
pub fn wilson_interval(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054;
    let (p, n) = (successes as f64 / n as f64, n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// `results.json`: the run's settings, the success rate with its 95% interval, and one entry
/// per episode in task order.
#[derive(Debug, Serialize, Deserialize)]
pub struct Report {
    /// False when the run was interrupted (SIGINT/SIGTERM): `--resume` finishes it.
    pub complete: bool,
    pub env: String,
    pub physics: String,
    pub policy: String,
    pub tasks: String,
    pub seed: u64,
    pub success_rate: f64,
    pub success_ci95: [f64; 2],
    pub successes: usize,
    pub physics_errors: usize,
    /// Median episode length of the successful episodes, env steps.
    pub median_steps_success: Option<u32>,
    pub wall_seconds: f64,
    pub env_steps: u64,
    /// Where the episodes ran (in process, or worker processes).
    pub execution: String,
    /// Worker processes that died or stopped answering and were replaced, over every run
    /// of a report finished or extended with `--resume`.
    pub worker_restarts: usize,
    /// Hosts of `qphil eval --hosts` that were lost during the run (their unfinished
    /// chunks ran on the others), over every run as `worker_restarts`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub hosts_lost: usize,
    /// Where a planning agent's episodes succeed and fail (absent for the expert).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diagnostics: Option<Diagnostics>,
    /// How a trained agent's failed episodes ended: near the goal, stalled, or still moving
    /// (absent for the expert).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure_motion: Option<FailureMotion>,
    pub episodes: Vec<EpisodeResult>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Plan and landmark diagnostics over the episodes that have a plan.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Diagnostics {
    /// Share of plans whose consecutive landmarks are neighbours in the dataset's graph.
    pub plan_validity: f64,
    /// Share of plans that reach the goal's landmark.
    pub plans_reaching_goal: f64,
    /// Mean over episodes of the share of plan landmarks (after the start's) reached.
    pub landmark_reaching: f64,
    /// Mean plan length, landmarks.
    pub mean_plan_length: f64,
    pub failures: usize,
    /// Failed episodes that ended inside the goal's landmark (the final approach failed).
    pub failures_in_goal_landmark: usize,
    /// Failed episodes whose plan was not valid or did not reach the goal (planning failed).
    pub failures_with_a_bad_plan: usize,
    /// The rest: a good plan, and the agent stopped on the way (landmark reaching failed).
    pub failures_on_the_way: usize,
    /// Of those, the ones that ended outside their plan's landmarks: the agent had left the
    /// plan (absent for results written before the final landmark was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failures_on_the_way_off_plan: Option<usize>,
}

impl Diagnostics {
    pub fn of(episodes: &[EpisodeResult]) -> Option<Diagnostics> {
        let planned: Vec<(&EpisodeResult, &EpisodePlan)> =
            episodes.iter().filter_map(|e| e.plan.as_ref().map(|p| (e, p))).collect();
        if planned.is_empty() {
            return None;
        }
        let n = planned.len() as f64;
        let share = |f: &dyn Fn(&EpisodePlan) -> bool| planned.iter().filter(|(_, p)| f(p)).count() as f64 / n;
        let failed: Vec<&(&EpisodeResult, &EpisodePlan)> = planned.iter().filter(|(e, _)| !e.success).collect();
        let in_goal = failed.iter().filter(|(_, p)| p.ended_in_goal_landmark).count();
        let bad_plan = |p: &EpisodePlan| !(p.ended_in_goal_landmark || p.valid && p.reaches_goal);
        let on_the_way: Vec<&EpisodePlan> =
            failed.iter().map(|(_, p)| *p).filter(|p| !p.ended_in_goal_landmark && !bad_plan(p)).collect();
        let off_plan = on_the_way.iter().map(|p| p.ended_on_plan().map(|on| !on as usize)).sum::<Option<usize>>();
        let bad_plan = failed.iter().filter(|(_, p)| bad_plan(p)).count();
        Some(Diagnostics {
            plan_validity: share(&|p| p.valid),
            plans_reaching_goal: share(&|p| p.reaches_goal),
            landmark_reaching: planned
                .iter()
                .map(|(_, p)| {
                    if p.landmarks.len() > 1 {
                        (p.landmarks_reached.len() as f64 / (p.landmarks.len() - 1) as f64).min(1.0)
                    } else {
                        1.0
                    }
                })
                .sum::<f64>()
                / n,
            mean_plan_length: planned.iter().map(|(_, p)| p.landmarks.len() as f64).sum::<f64>() / n,
            failures: failed.len(),
            failures_in_goal_landmark: in_goal,
            failures_with_a_bad_plan: bad_plan,
            failures_on_the_way: on_the_way.len(),
            failures_on_the_way_off_plan: off_plan,
        })
    }
}

/// How the failed episodes of a trained agent ended, from the maze's cell distance (BFS over
/// free cells) to the goal's cell at the end and [`crate::agents::TRAIL`] steps before it.
/// Each failure that timed out is in exactly one of the last four counts.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FailureMotion {
    /// Failed episodes, physics errors left out.
    pub failures: usize,
    /// Ended in the goal's cell, outside the success radius (the final approach failed).
    pub in_goal_cell: usize,
    /// Ended elsewhere, and the cell distance to the goal shrank by less than one cell over
    /// the last [`crate::agents::TRAIL`] steps: no progress toward the goal.
    pub stalled: usize,
    /// Ended elsewhere, still getting closer: the time limit cut a walk that was going on.
    pub moving: usize,
    /// Shorter than [`crate::agents::TRAIL`] steps, or a position outside the free cells.
    pub unclassified: usize,
}

impl FailureMotion {
    /// The breakdown of `episodes` on `maze`; `None` when no episode records its position
    /// before the end (the expert's).
    pub fn of(maze: &Maze, episodes: &[EpisodeResult]) -> Option<FailureMotion> {
        if episodes.iter().all(|e| e.position_before_end.is_none()) {
            return None;
        }
        let mut m = FailureMotion { failures: 0, in_goal_cell: 0, stalled: 0, moving: 0, unclassified: 0 };
        let mut from_goal: HashMap<Cell, Vec<Option<u32>>> = HashMap::new();
        let cell = |p: [f32; 2]| maze.free_cell_of([p[0] as f64, p[1] as f64]);
        for e in episodes.iter().filter(|e| !e.success && !e.physics_error) {
            m.failures += 1;
            let Some(goal) = maze.free_cell_of(e.goal) else {
                m.unclassified += 1;
                continue;
            };
            let end = cell(e.final_position);
            if end == Some(goal) {
                m.in_goal_cell += 1;
                continue;
            }
            let dist = from_goal.entry(goal).or_insert_with(|| maze.distances_from(goal));
            let d = |c: Option<Cell>| c.and_then(|(i, j)| dist[i * maze.cols() + j]);
            match (d(e.position_before_end.and_then(cell)), d(end)) {
                (Some(before), Some(after)) if before > after => m.moving += 1,
                (Some(_), Some(_)) => m.stalled += 1,
                _ => m.unclassified += 1,
            }
        }
        Some(m)
    }
}

impl Report {
    pub fn new(
        spec: &EnvSpec,
        policy: &str,
        tasks: &str,
        seed: u64,
        episodes: Vec<EpisodeResult>,
        wall_seconds: f64,
    ) -> Report {
        let successes = episodes.iter().filter(|e| e.success).count();
        let n = episodes.len();
        let mut steps: Vec<u32> = episodes.iter().filter(|e| e.success).map(|e| e.steps).collect();
        steps.sort_unstable();
        Report {
            complete: true,
            env: spec.name.clone(),
            physics: spec.physics_name().into(),
            policy: policy.into(),
            tasks: tasks.into(),
            seed,
            success_rate: if n > 0 { successes as f64 / n as f64 } else { 0.0 },
            success_ci95: wilson_interval(successes, n),
            successes,
            physics_errors: episodes.iter().filter(|e| e.physics_error).count(),
            median_steps_success: steps.get(steps.len() / 2).copied(),
            wall_seconds,
            env_steps: episodes.iter().map(|e| e.steps as u64).sum(),
            execution: String::new(),
            worker_restarts: 0,
            hosts_lost: 0,
            diagnostics: Diagnostics::of(&episodes),
            failure_motion: FailureMotion::of(&spec.maze, &episodes),
            episodes,
        }
    }

    /// One line: success rate, its interval, episodes, median steps, physics errors, time.
    pub fn summary(&self) -> String {
        format!(
            "{} ({}): success {:.1}% (95% interval {:.1}-{:.1}) over {} episodes, median steps to goal {}, {} physics errors, {:.0}s",
            self.env,
            self.policy,
            100.0 * self.success_rate,
            100.0 * self.success_ci95[0],
            100.0 * self.success_ci95[1],
            self.episodes.len(),
            self.median_steps_success.map(|m| m.to_string()).unwrap_or("-".into()),
            self.physics_errors,
            self.wall_seconds
        )
    }

    /// Reads a `results.json` written by [`Report::save`].
    pub fn load(path: &std::path::Path) -> anyhow::Result<Report> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{} is not a qphil results file: {e}", path.display()))
    }

    /// Fails unless this report is of the same env, policy and seed, and of the tasks of
    /// `set` or of a smaller set of the same kind that `set` extends (see [`extends`]).
    pub fn check_same_run(&self, spec: &EnvSpec, policy: &str, set: TaskSet, seed: u64) -> anyhow::Result<()> {
        let tasks = if extends(set, &self.tasks) { self.tasks.clone() } else { set_name(set) };
        let mine = (self.env.as_str(), self.physics.as_str(), self.policy.as_str(), self.tasks.as_str(), self.seed);
        let theirs = (spec.name.as_str(), spec.physics_name(), policy, tasks.as_str(), seed);
        if mine != theirs {
            anyhow::bail!("cannot resume: the results file is of {mine:?} (env, physics, policy, tasks, seed), this run is {theirs:?}");
        }
        Ok(())
    }

    /// Writes the report as JSON through a temporary file.
    pub fn save(&self, path: &std::path::Path) -> anyhow::Result<()> {
        crate::write_atomically(path, |w| Ok(serde_json::to_writer_pretty(w, self)?))
    }

    /// [`Report::save`] without the indentation: the partial reports of a running
    /// evaluation, rewritten every 1% of its tasks, at about half the bytes.
    pub fn save_compact(&self, path: &std::path::Path) -> anyhow::Result<()> {
        crate::write_atomically(path, |w| Ok(serde_json::to_writer(w, self)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_pairs_and_d4rl_episodes_extend_smaller_sets_of_their_kind() {
        assert!(extends(TaskSet::Random { count: 1000 }, "random pairs x 500"));
        assert!(extends(TaskSet::Random { count: 500 }, "random pairs x 500"));
        assert!(!extends(TaskSet::Random { count: 499 }, "random pairs x 500"));
        assert!(extends(TaskSet::D4rl { episodes: 50 }, "d4rl x 10"));
        assert!(!extends(TaskSet::D4rl { episodes: 50 }, "random pairs x 10"));
        assert!(!extends(TaskSet::Random { count: 50 }, "d4rl x 10"));
        assert!(!extends(TaskSet::Ogbench { episodes: 50 }, "ogbench 5 x 10"));
        assert!(!extends(TaskSet::Random { count: 50 }, "random pairs x ten"));
    }

    #[test]
    fn a_resumed_report_counts_the_earlier_runs_restarts_and_lost_hosts() {
        let spec = Arc::new(EnvSpec::parse("pointmaze-umaze", None, None).unwrap());
        let first = RunRecord::start(spec.clone(), TaskSet::Random { count: 2 }, 7, "expert", String::new(), None);
        let earlier = first.unwrap().report(Vec::new(), true, 3, 1);
        assert_eq!((earlier.worker_restarts, earlier.hosts_lost), (3, 1));
        let set = TaskSet::Random { count: 4 };
        let again = RunRecord::start(spec, set, 7, "expert", String::new(), Some(earlier)).unwrap();
        let r = again.report(Vec::new(), false, 2, 1);
        assert_eq!((r.worker_restarts, r.hosts_lost, again.tasks.len()), (5, 2, 4));
    }

    fn episode(
        success: bool,
        landmarks: &[u32],
        reaches_goal: bool,
        final_landmark: Option<u32>,
        goal: u32,
    ) -> EpisodeResult {
        EpisodeResult {
            task_id: 0,
            group: 0,
            start: [0.0; 2],
            goal: [0.0; 2],
            success,
            steps: 10,
            final_distance: 1.0,
            physics_error: false,
            final_position: [0.0; 2],
            plan: Some(EpisodePlan {
                landmarks: landmarks.to_vec(),
                valid: true,
                reaches_goal,
                landmarks_reached: vec![],
                replans: 0,
                ended_in_goal_landmark: final_landmark == Some(goal),
                final_landmark,
            }),
            position_before_end: None,
        }
    }

    #[test]
    fn failures_on_the_way_split_by_where_the_agent_ended() {
        let plan = [1, 2, 3, 9];
        let episodes = [
            episode(true, &plan, true, Some(9), 9),
            episode(false, &plan, true, Some(2), 9),  // on the way, on the plan
            episode(false, &plan, true, Some(5), 9),  // on the way, off the plan
            episode(false, &plan, true, Some(7), 9),  // on the way, off the plan
            episode(false, &plan, true, Some(9), 9),  // in the goal's landmark
            episode(false, &plan, false, Some(3), 9), // a plan that misses the goal
        ];
        let d = Diagnostics::of(&episodes).unwrap();
        assert_eq!((d.failures, d.failures_in_goal_landmark, d.failures_with_a_bad_plan), (5, 1, 1));
        assert_eq!(d.failures_on_the_way, 3);
        assert_eq!(d.failures_on_the_way_off_plan, Some(2));
        // Results written before the final landmark was recorded give no split.
        let mut old = episodes.to_vec();
        old[2].plan.as_mut().unwrap().final_landmark = None;
        assert_eq!(Diagnostics::of(&old).unwrap().failures_on_the_way_off_plan, None);
        let json = serde_json::to_string(&old[2]).unwrap();
        assert!(!json.contains("final_landmark"), "{json}");
        let back: EpisodeResult = serde_json::from_str(&json).unwrap();
        assert_eq!(back.plan.unwrap().final_landmark, None);
    }
}
