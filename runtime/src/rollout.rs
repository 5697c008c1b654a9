//! The learner process's loop: spawn W worker processes of M envs each, serve whichever worker
//! has answered (so the policy's computation for one overlaps the others' physics), hand tasks
//! to free env slots, record each task's result once, and replace a worker that died or stopped
//! answering, re-running its unfinished tasks from their start.
//!
//! Slot `w * M + i` is env `i` of worker `w`; the [`Controller`] keeps per-slot state (the
//! expert's waypoints, an agent's plan) and is told when a slot starts a task. Each task's
//! episode depends only on its task seed and the controller, never on W, M, which slot ran it
//! or whether a worker crashed on the way.

use std::time::{Duration, Instant};

use ipc_schemas::{message, EnvStatus, Observations, TaskSpec};

/// How long a new worker may take to start and say hello, whatever the reply timeout.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(10);

/// The poll-before-block time when every process has a core, measured with `qphil bench ipc`
/// and `benches/runtime_throughput.sh` (BENCHMARKS.md).
pub const DEFAULT_SPIN: Duration = Duration::from_micros(50);

/// [`DEFAULT_SPIN`] when the learner and `workers` workers fit on the machine's cores, else
/// zero: processes that poll while sharing a core only take turns (measured: 2 workers on
/// 2 cores ran the point mass 1.6x faster blocking at once than polling).
pub fn default_spin(workers: usize) -> Duration {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    if workers < cores {
        DEFAULT_SPIN
    } else {
        Duration::ZERO
    }
}

use crate::process::{
    install_termination_handler, poll_readable, termination_requested, watch, WorkerCommand, WorkerProcess,
};
use crate::schedule::Schedule;
use crate::serve::WorkerArgs;
use crate::slots::Slots;
use crate::transport::{node, Ipc, Port, RunId, Shape};
use crate::RuntimeError;

/// The learner-side policy, acting in place on shared-memory rows.
pub trait Controller {
    /// Slot `slot` starts `task` (its first observation comes with the next message).
    fn start(&mut self, slot: usize, task: &TaskSpec);
    /// Slot `slot`'s episode of `task` ended with `status`; `final_obs` is the observation
    /// after its last step. Called once per finished episode, before the result is recorded
    /// (an episode cut short by a worker's death is not finished: it starts again, on
    /// whichever slot, with [`Controller::start`]).
    fn finish(&mut self, slot: usize, task: &TaskSpec, status: &EnvStatus, final_obs: &[f32]) {
        let _ = (slot, task, status, final_obs);
    }
    /// Writes the action of `slot` for observation `obs`.
    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]);
    /// Writes the actions of one worker's batch in place: slots `first..first + n`, `obs`
    /// `[n x obs_dim]` and `actions` `[n x act_dim]` straight in shared memory; only rows with
    /// `running[i]` are read by the worker. The default calls [`Controller::act`] per running
    /// row; a network policy overrides it with one batched forward pass.
    fn act_batch(&mut self, first: usize, running: &[bool], obs: &[f32], actions: &mut [f32]) {
        let n = running.len();
        let (od, ad) = (obs.len() / n.max(1), actions.len() / n.max(1));
        for (i, _) in running.iter().enumerate().filter(|(_, r)| **r) {
            self.act(first + i, &obs[i * od..(i + 1) * od], &mut actions[i * ad..(i + 1) * ad]);
        }
    }
}

/// Where a run's tasks come from: a fixed list ([`FixedTasks`]), or tasks that arrive
/// while the run goes (a host's chunks); the run ends once the feed is closed and every task
/// it gave has finished.
pub trait TaskFeed {
    /// The tasks that arrived since the last call; never blocks.
    fn poll(&mut self) -> Vec<TaskSpec>;
    /// True once no task will arrive after those [`TaskFeed::poll`] has returned.
    fn closed(&self) -> bool;
}

/// A fixed list of tasks, all given at once.
pub struct FixedTasks<'a>(Option<&'a [TaskSpec]>);

impl<'a> FixedTasks<'a> {
    pub fn new(tasks: &'a [TaskSpec]) -> FixedTasks<'a> {
        FixedTasks(Some(tasks))
    }
}

impl TaskFeed for FixedTasks<'_> {
    fn poll(&mut self) -> Vec<TaskSpec> {
        self.0.take().map(<[TaskSpec]>::to_vec).unwrap_or_default()
    }
    fn closed(&self) -> bool {
        self.0.is_none()
    }
}

/// How often a run with nothing to do looks for new tasks while its feed is open.
pub const FEED_POLL: Duration = Duration::from_millis(2);

/// Queues the tasks that arrived from `feed` (both rollout loops call it each round, and
/// once before they start, so a bad task list fails before any worker or thread does).
pub(crate) fn take_arrived(
    feed: &mut (impl TaskFeed + ?Sized),
    schedule: &mut Schedule<Outcome>,
    progress: &mut RunProgress,
) -> Result<(), RuntimeError> {
    let arrived = feed.poll();
    if !arrived.is_empty() {
        schedule.extend(&arrived).map_err(RuntimeError::Arguments)?;
        progress.total = schedule.total();
    }
    Ok(())
}

/// Settings of [`run_episodes`].
#[derive(Clone, Debug)]
pub struct RolloutConfig {
    pub workers: usize,
    pub envs_per_worker: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// A worker that has not answered a step within this is killed and replaced (its hello
    /// gets at least [`STARTUP_TIMEOUT`]).
    pub reply_timeout: Duration,
    /// A worker slot that fails this many times in a row without completing a step ends the
    /// run with an error.
    pub max_failures: usize,
    /// How long the learner and the workers poll for an answer before blocking (0: block at
    /// once). See `transport`'s `Inbox::wait`.
    pub spin: Duration,
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub task: TaskSpec,
    /// The status of the step that ended it.
    pub status: EnvStatus,
    /// The observation after that step.
    pub final_obs: Vec<f32>,
}

/// Live counters, for a progress line.
#[derive(Clone, Copy, Debug, Default)]
pub struct RunProgress {
    pub done: usize,
    pub total: usize,
    pub successes: usize,
    pub env_steps: u64,
    pub restarts: usize,
}

/// How a run ended.
#[derive(Debug)]
pub struct RunSummary {
    /// False when SIGINT/SIGTERM stopped the run before every task finished.
    pub complete: bool,
    /// In task order: every task when complete, those finished otherwise.
    pub outcomes: Vec<Outcome>,
    pub progress: RunProgress,
}

enum Phase {
    /// Spawned; waiting for its hello.
    Starting,
    /// Sent action message `seq`; waiting for its answer.
    Waiting { seq: u64 },
    /// Nothing left to run; wakes up if tasks are re-queued.
    Idle { next_seq: u64 },
}

struct Worker {
    index: u32,
    generation: u64,
    port: Port,
    process: WorkerProcess,
    phase: Phase,
    since: Instant,
    /// The task running in each env.
    slots: Slots,
    failures_in_a_row: usize,
}

impl Worker {
    /// How long the worker may stay silent in its phase (none while idle).
    fn deadline(&self, reply_timeout: Duration) -> Option<Duration> {
        match self.phase {
            Phase::Starting => Some(reply_timeout.max(STARTUP_TIMEOUT)),
            Phase::Waiting { .. } => Some(reply_timeout),
            Phase::Idle { .. } => None,
        }
    }
}

/// Runs every task once through `config.workers` worker processes started with `command`.
/// Returns early (complete = false) on SIGINT/SIGTERM, after stopping the workers.
pub fn run_episodes(
    config: &RolloutConfig,
    command: &WorkerCommand,
    tasks: &[TaskSpec],
    controller: &mut dyn Controller,
    on_progress: impl FnMut(&RunProgress),
) -> Result<RunSummary, RuntimeError> {
    run_feed(config, command, &mut FixedTasks::new(tasks), controller, on_progress)
}

/// [`run_episodes`] over the tasks of `feed`, as they arrive: the workers stay up (idle
/// while there is nothing to run) until the feed is closed and its last task has finished.
pub fn run_feed(
    config: &RolloutConfig,
    command: &WorkerCommand,
    feed: &mut dyn TaskFeed,
    controller: &mut dyn Controller,
    mut on_progress: impl FnMut(&RunProgress),
) -> Result<RunSummary, RuntimeError> {
    check_workers("the runtime", config.workers, config.envs_per_worker)?;
    install_termination_handler();
    let shape = Shape { envs: config.envs_per_worker, obs_dim: config.obs_dim, act_dim: config.act_dim };
    let mut schedule = Schedule::<Outcome>::new(&[]).map_err(RuntimeError::Arguments)?;
    let mut progress = RunProgress::default();
    take_arrived(feed, &mut schedule, &mut progress)?;
    let run = RunId::new();
    let node = node(&run, "learner")?;
    let mut workers = Vec::with_capacity(config.workers);
    for w in 0..config.workers as u32 {
        workers.push(start_worker(&node, &run, command, w, 1, shape, config.spin)?);
    }
    let mut last_report = Instant::now();
    // Per worker: its observation listener, then its pidfd (entries 2k and 2k + 1).
    let mut fds: Vec<libc::pollfd> = Vec::with_capacity(2 * workers.len());
    // Per worker: an error met while serving it, handled after the poll.
    let mut failed: Vec<Option<RuntimeError>> = (0..workers.len()).map(|_| None).collect();
    let complete = loop {
        take_arrived(feed, &mut schedule, &mut progress)?;
        if schedule.is_complete() && feed.closed() {
            break true;
        }
        if termination_requested() {
            break false;
        }
        // 1. Serve what has arrived (a shared-memory check, no system call); with nothing
        // there, poll for up to `spin` before blocking.
        let mut served = serve_arrived(&mut workers, &mut failed, shape, &mut schedule, controller, &mut progress);
        if !served && !config.spin.is_zero() && workers.iter().any(|w| !matches!(w.phase, Phase::Idle { .. })) {
            let t0 = Instant::now();
            while !served && t0.elapsed() < config.spin {
                std::hint::spin_loop();
                served = serve_arrived(&mut workers, &mut failed, shape, &mut schedule, controller, &mut progress);
            }
        }
        // 2. Deaths, wake-ups and deadlines: a quick look after progress, else block until
        // an answer, a death, or the earliest deadline.
        fds.clear();
        let mut wait =
            if served || failed.iter().any(Option::is_some) { Duration::ZERO } else { Duration::from_millis(200) };
        if !feed.closed() {
            wait = wait.min(FEED_POLL);
        }
        if !wait.is_zero() {
            // Before blocking: rearm every listener, then look once more (transport.rs).
            for (w, f) in workers.iter().zip(failed.iter_mut()) {
                if f.is_none() {
                    if let Err(e) = w.port.rearm_wakeup() {
                        *f = Some(e);
                    }
                }
            }
            served = serve_arrived(&mut workers, &mut failed, shape, &mut schedule, controller, &mut progress);
            if served || failed.iter().any(Option::is_some) {
                wait = Duration::ZERO;
            }
        }
        for w in &workers {
            fds.push(watch(w.port.wakeup_fd()));
            fds.push(watch(w.process.pidfd()));
            if let Some(deadline) = w.deadline(config.reply_timeout) {
                wait = wait.min(deadline.saturating_sub(w.since.elapsed()));
            }
        }
        poll_readable(&mut fds, wait)?;
        for k in 0..workers.len() {
            let died = fds[2 * k + 1].revents != 0;
            let deadline = workers[k].deadline(config.reply_timeout);
            let late = deadline.is_some_and(|d| workers[k].since.elapsed() >= d);
            let result = if let Some(e) = failed[k].take() {
                Err(e)
            } else if died || late {
                let why = if died {
                    "died".to_string()
                } else {
                    format!("did not answer within {:.1}s", deadline.unwrap_or_default().as_secs_f64())
                };
                Err(RuntimeError::Worker(why))
            } else {
                Ok(())
            };
            if let Err(e) = result {
                let w = &mut workers[k];
                let in_flight = w.slots.in_flight();
                let status = w.process.kill();
                schedule.requeue(&in_flight);
                let failures = w.failures_in_a_row + 1;
                let what = match status {
                    Some(s) if died => format!("{e} ({s})"),
                    _ => e.to_string(),
                };
                eprintln!(
                    "worker {k} (pid {}, generation {}): {what}; re-queued {} tasks",
                    w.process.pid(),
                    w.generation,
                    in_flight.len()
                );
                if failures >= config.max_failures {
                    return Err(RuntimeError::Worker(format!(
                        "worker {k} failed {failures} times in a row without completing a step; last: {what}"
                    )));
                }
                node.try_cleanup_dead_nodes();
                let generation = w.generation + 1;
                let mut fresh = start_worker(&node, &run, command, k as u32, generation, shape, config.spin)?;
                fresh.failures_in_a_row = failures;
                workers[k] = fresh;
                progress.restarts += 1;
            }
        }
        // Re-queued and newly arrived tasks wake idle workers.
        for w in workers.iter_mut() {
            if let Phase::Idle { next_seq } = w.phase {
                if schedule.has_pending() {
                    send_actions(w, shape, next_seq, None, &mut schedule, controller)?;
                }
            }
        }
        if last_report.elapsed() > Duration::from_millis(100) {
            on_progress(&progress);
            last_report = Instant::now();
        }
    };
    on_progress(&progress);
    for w in workers.iter_mut() {
        w.process.terminate(Duration::from_secs(1));
    }
    drop(workers);
    node.try_cleanup_dead_nodes();
    Ok(RunSummary { complete, outcomes: schedule.into_results(), progress })
}

fn start_worker(
    node: &iceoryx2::prelude::Node<Ipc>,
    run: &RunId,
    command: &WorkerCommand,
    index: u32,
    generation: u64,
    shape: Shape,
    spin: Duration,
) -> Result<Worker, RuntimeError> {
    let (port, process) = spawn_worker(node, run, command, index, generation, shape, spin)?;
    Ok(Worker {
        index,
        generation,
        port,
        process,
        phase: Phase::Starting,
        since: Instant::now(),
        slots: Slots::new(index as usize * shape.envs, shape.envs),
        failures_in_a_row: 0,
    })
}

/// Refuses a worker set the runtime cannot run: no worker, or a worker of no env or of more
/// than [`crate::MAX_WORKER_ENVS`] (its command line would be refused). `what` names the
/// caller in the error. Both learner loops check their settings through it.
pub(crate) fn check_workers(what: &str, workers: usize, envs_per_worker: usize) -> Result<(), RuntimeError> {
    if workers == 0 || envs_per_worker == 0 || envs_per_worker > crate::MAX_WORKER_ENVS {
        return Err(RuntimeError::Arguments(format!(
            "{what} needs at least one worker of 1 to {} envs",
            crate::MAX_WORKER_ENVS
        )));
    }
    Ok(())
}

/// Creates the services of worker `index`'s `generation` with the learner's port, then
/// spawns the worker process with the runtime's arguments (the services exist before the
/// worker does). Both learner loops start their workers through it.
pub(crate) fn spawn_worker(
    node: &iceoryx2::prelude::Node<Ipc>,
    run: &RunId,
    command: &WorkerCommand,
    index: u32,
    generation: u64,
    shape: Shape,
    spin: Duration,
) -> Result<(Port, WorkerProcess), RuntimeError> {
    let port = Port::learner(node, run, index, generation, shape, spin)?;
    let args = WorkerArgs {
        run: run.clone(),
        worker: index,
        generation,
        envs: shape.envs,
        learner_pid: std::process::id(),
        spin_us: spin.as_micros() as u64,
    };
    let process = WorkerProcess::spawn(command, &args.to_args())?;
    Ok((port, process))
}

/// Serves every worker's messages that have arrived; records a worker's error in `failed`.
/// True if any message was served.
fn serve_arrived(
    workers: &mut [Worker],
    failed: &mut [Option<RuntimeError>],
    shape: Shape,
    schedule: &mut Schedule<Outcome>,
    controller: &mut dyn Controller,
    progress: &mut RunProgress,
) -> bool {
    let mut served = false;
    for (w, f) in workers.iter_mut().zip(failed.iter_mut()) {
        if f.is_some() || matches!(w.phase, Phase::Idle { .. }) {
            continue;
        }
        match serve_worker(w, shape, schedule, controller, progress) {
            Ok(n) => served |= n > 0,
            Err(e) => *f = Some(e),
        }
    }
    served
}

/// Handles every message the worker has sent since the last call; returns how many.
fn serve_worker(
    w: &mut Worker,
    shape: Shape,
    schedule: &mut Schedule<Outcome>,
    controller: &mut dyn Controller,
    progress: &mut RunProgress,
) -> Result<usize, RuntimeError> {
    let mut n = 0;
    while let Some(msg) = w.port.receive()? {
        n += 1;
        let (kind, seq) = match w.phase {
            Phase::Starting => (message::HELLO, 0),
            Phase::Waiting { seq } => (message::OBSERVATIONS, seq),
            Phase::Idle { .. } => {
                return Err(RuntimeError::Protocol(format!("worker {} sent a message while idle", w.index)))
            }
        };
        let bad = |e: String| RuntimeError::Protocol(format!("bad message from worker {}: {e}", w.index));
        msg.header().check(&shape.header(kind, w.index, w.generation, seq)).map_err(|e| bad(e.to_string()))?;
        let view = Observations::view(msg.words(), shape.envs, shape.obs_dim).map_err(|e| bad(e.to_string()))?;
        if kind == message::OBSERVATIONS {
            w.failures_in_a_row = 0;
            w.slots.record(view.statuses, view.obs, schedule, controller, progress).map_err(bad)?;
        }
        send_actions(w, shape, seq + 1, Some(&view), schedule, controller)?;
    }
    Ok(n)
}

/// Writes and sends action message `seq`: new tasks into free envs, the controller's actions
/// for running ones. With no task running or left, the worker goes idle instead.
fn send_actions(
    w: &mut Worker,
    shape: Shape,
    seq: u64,
    view: Option<&Observations>,
    schedule: &mut Schedule<Outcome>,
    controller: &mut dyn Controller,
) -> Result<(), RuntimeError> {
    if !w.slots.take_tasks(schedule) {
        w.phase = Phase::Idle { next_seq: seq };
        return Ok(());
    }
    let mut out = w.port.loan(message::ACTIONS, seq)?;
    let msg = ipc_schemas::ActionsMut::view(out.words(), shape.envs, shape.act_dim)
        .map_err(|e| RuntimeError::Protocol(e.to_string()))?;
    w.slots.write_commands(view.map(|v| (v.statuses, v.obs)), msg.commands, msg.actions, controller);
    w.port.send(out)?;
    w.phase = Phase::Waiting { seq };
    w.since = Instant::now();
    Ok(())
}
