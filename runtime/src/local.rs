//! The in-process rollout path: T threads in this process, each stepping its own batch of M
//! envs, take tasks from one [`Schedule`] (the same one the worker path uses) and write and
//! read the same per-env commands and statuses as a worker's messages ([`Slots`]), without
//! processes or shared memory. The caller supplies each thread's stepping function (the
//! simulator's `EnvBatch::apply`) and controller, so the runtime stays free of the simulator.
//!
//! Results are the same, task for task, as through worker processes: each task's episode
//! depends only on its task seed and the controller.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use ipc_schemas::{EnvCommand, EnvStatus, TaskSpec};

use crate::process::termination_requested;
use crate::rollout::{Controller, Outcome, RunProgress, RunSummary};
use crate::schedule::Schedule;
use crate::slots::Slots;
use crate::RuntimeError;

/// Settings of [`run_in_process`].
#[derive(Clone, Copy, Debug)]
pub struct LocalConfig {
    pub threads: usize,
    pub envs_per_thread: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

struct Shared {
    schedule: Schedule<Outcome>,
    progress: RunProgress,
    last_report: Instant,
}

/// Runs every task once on `config.threads` threads. `make(thread)` builds a thread's
/// stepping function and controller (slots `0..envs_per_thread`); the stepping function
/// applies one command per env to the thread's envs, reading the actions `[M x act_dim]`
/// and writing observations `[M x obs_dim]` and statuses `[M]`. `on_progress` is called
/// about every 100 ms and at the end. Returns early (complete = false) on SIGINT/SIGTERM
/// once a handler is installed.
pub fn run_in_process<S, C>(
    config: &LocalConfig,
    tasks: &[TaskSpec],
    make: impl Fn(usize) -> (S, C) + Sync,
    on_progress: impl Fn(&RunProgress) + Sync,
) -> Result<RunSummary, RuntimeError>
where
    S: FnMut(&[EnvCommand], &[f32], &mut [f32], &mut [EnvStatus]),
    C: Controller,
{
    if config.threads == 0 || config.envs_per_thread == 0 {
        return Err(RuntimeError::Arguments(
            "the in-process path needs at least one thread of at least one env".into(),
        ));
    }
    let schedule = Schedule::<Outcome>::new(tasks).map_err(RuntimeError::Arguments)?;
    let progress = RunProgress { total: tasks.len(), ..Default::default() };
    let shared = Mutex::new(Shared { schedule, progress, last_report: Instant::now() });
    let ended: Vec<Result<(), RuntimeError>> = std::thread::scope(|scope| {
        let threads: Vec<_> = (0..config.threads)
            .map(|t| {
                let (make, shared, on_progress) = (&make, &shared, &on_progress);
                scope.spawn(move || run_thread(config, t, make, shared, on_progress))
            })
            .collect();
        threads.into_iter().map(|h| h.join().expect("an in-process rollout thread panicked")).collect()
    });
    ended.into_iter().collect::<Result<Vec<()>, _>>()?;
    let Shared { schedule, progress, .. } = shared.into_inner().expect("rollout threads ended");
    on_progress(&progress);
    Ok(RunSummary { complete: schedule.is_complete(), outcomes: schedule.into_results(), progress })
}

fn run_thread<S, C>(
    config: &LocalConfig,
    thread: usize,
    make: &(impl Fn(usize) -> (S, C) + Sync),
    shared: &Mutex<Shared>,
    on_progress: &(impl Fn(&RunProgress) + Sync),
) -> Result<(), RuntimeError>
where
    S: FnMut(&[EnvCommand], &[f32], &mut [f32], &mut [EnvStatus]),
    C: Controller,
{
    let (mut step, mut controller) = make(thread);
    let n = config.envs_per_thread;
    let mut slots = Slots::new(0, n);
    let mut commands = vec![EnvCommand::default(); n];
    let mut actions = vec![0.0f32; n * config.act_dim];
    let mut obs = vec![0.0f32; n * config.obs_dim];
    let mut statuses = vec![EnvStatus::default(); n];
    let mut stepped = false;
    loop {
        if termination_requested() {
            return Ok(());
        }
        {
            let mut guard = shared.lock().expect("no rollout thread panicked");
            let Shared { schedule, progress, last_report } = &mut *guard;
            if stepped {
                let what = |e: String| RuntimeError::Protocol(format!("thread {thread}: {e}"));
                slots.record(&statuses, &obs, schedule, &mut controller, progress).map_err(what)?;
            }
            let busy = slots.take_tasks(schedule);
            if last_report.elapsed() > Duration::from_millis(100) {
                on_progress(progress);
                *last_report = Instant::now();
            }
            if !busy {
                return Ok(());
            }
        }
        slots.write_commands(
            stepped.then_some((&statuses[..], &obs[..])),
            &mut commands,
            &mut actions,
            &mut controller,
        );
        step(&commands, &actions, &mut obs, &mut statuses);
        stepped = true;
    }
}
