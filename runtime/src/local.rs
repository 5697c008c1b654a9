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
use crate::rollout::{take_arrived, Controller, FixedTasks, Outcome, RunProgress, RunSummary, TaskFeed, FEED_POLL};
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

struct Shared<'f> {
    schedule: Schedule<Outcome>,
    feed: &'f mut (dyn TaskFeed + Send),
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
    run_in_process_feed(config, &mut FixedTasks::new(tasks), make, on_progress)
}

/// [`run_in_process`] over the tasks of `feed`, as they arrive: the threads wait (polling
/// every [`FEED_POLL`]) while there is nothing to run, until the feed is closed and its
/// last task has finished.
pub fn run_in_process_feed<S, C>(
    config: &LocalConfig,
    feed: &mut (dyn TaskFeed + Send),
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
    let mut schedule = Schedule::<Outcome>::new(&[]).map_err(RuntimeError::Arguments)?;
    let mut progress = RunProgress::default();
    take_arrived(feed, &mut schedule, &mut progress)?;
    let shared = Mutex::new(Shared { schedule, feed, progress, last_report: Instant::now() });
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
    let Shared { schedule, feed, progress, .. } = shared.into_inner().expect("rollout threads ended");
    on_progress(&progress);
    let complete = schedule.is_complete() && feed.closed();
    Ok(RunSummary { complete, outcomes: schedule.into_results(), progress })
}

fn run_thread<S, C>(
    config: &LocalConfig,
    thread: usize,
    make: &(impl Fn(usize) -> (S, C) + Sync),
    shared: &Mutex<Shared<'_>>,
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
            let Shared { schedule, feed, progress, last_report } = &mut *guard;
            if stepped {
                let what = |e: String| RuntimeError::Protocol(format!("thread {thread}: {e}"));
                slots.record(&statuses, &obs, schedule, &mut controller, progress).map_err(what)?;
            }
            take_arrived(&mut **feed, schedule, progress)?;
            let busy = slots.take_tasks(schedule);
            if last_report.elapsed() > Duration::from_millis(100) {
                on_progress(progress);
                *last_report = Instant::now();
            }
            if !busy {
                if feed.closed() {
                    return Ok(());
                }
                // Nothing to run yet: wait for the feed, with no step in between.
                drop(guard);
                stepped = false;
                std::thread::sleep(FEED_POLL);
                continue;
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

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use ipc_schemas::{command, status};

    use super::*;

    /// Envs whose episode of task k lasts k % 5 + 1 steps and succeeds when k is even; the
    /// observation is [task id, steps, action seen].
    fn step(commands: &[EnvCommand], actions: &[f32], obs: &mut [f32], statuses: &mut [EnvStatus]) {
        for (i, c) in commands.iter().enumerate() {
            let s = &mut statuses[i];
            match c.kind {
                command::START => {
                    *s = EnvStatus { task_id: c.task.task_id, flags: status::ACTIVE, ..Default::default() }
                }
                command::STEP => {
                    s.steps += 1;
                    if s.steps as u64 == s.task_id % 5 + 1 {
                        s.flags = if s.task_id.is_multiple_of(2) { status::SUCCESS } else { status::TRUNCATED };
                    }
                }
                _ => s.flags &= !status::DONE,
            }
            obs[3 * i..3 * i + 3].copy_from_slice(&[s.task_id as f32, s.steps as f32, actions[i]]);
        }
    }

    /// Acts with the slot's task id and counts starts and finishes per task.
    #[derive(Default)]
    struct Counting {
        tasks: HashMap<usize, u64>,
        started: HashMap<u64, usize>,
        finished: HashMap<u64, usize>,
    }

    impl Controller for Counting {
        fn start(&mut self, slot: usize, task: &TaskSpec) {
            self.tasks.insert(slot, task.task_id);
            *self.started.entry(task.task_id).or_default() += 1;
        }
        fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
            assert_eq!(obs[0], self.tasks[&slot] as f32, "the row is the slot's own episode");
            action[0] = self.tasks[&slot] as f32;
        }
        fn finish(&mut self, slot: usize, task: &TaskSpec, s: &EnvStatus, final_obs: &[f32]) {
            assert_eq!((self.tasks[&slot], s.task_id), (task.task_id, task.task_id));
            assert_eq!(final_obs[2], task.task_id as f32, "the last action was the controller's");
            *self.finished.entry(task.task_id).or_default() += 1;
        }
    }

    #[test]
    fn every_task_runs_once_in_task_order_with_one_finish_each() {
        let tasks: Vec<TaskSpec> = (0..37).map(|k| TaskSpec { task_id: 100 + k, ..Default::default() }).collect();
        let config = LocalConfig { threads: 3, envs_per_thread: 4, obs_dim: 3, act_dim: 1 };
        let counts = Mutex::new(Vec::new());
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let summary = run_in_process(
            &config,
            &tasks,
            |_| {
                struct Reporting<'a>(Counting, &'a Mutex<Vec<Counting>>);
                impl Controller for Reporting<'_> {
                    fn start(&mut self, slot: usize, task: &TaskSpec) {
                        self.0.start(slot, task)
                    }
                    fn act(&mut self, slot: usize, obs: &[f32], action: &mut [f32]) {
                        self.0.act(slot, obs, action)
                    }
                    fn finish(&mut self, slot: usize, task: &TaskSpec, s: &EnvStatus, obs: &[f32]) {
                        self.0.finish(slot, task, s, obs)
                    }
                }
                impl Drop for Reporting<'_> {
                    fn drop(&mut self) {
                        self.1.lock().unwrap().push(std::mem::take(&mut self.0));
                    }
                }
                (step, Reporting(Counting::default(), &counts))
            },
            |_| {
                calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            },
        )
        .unwrap();
        assert!(summary.complete);
        let ids: Vec<u64> = summary.outcomes.iter().map(|o| o.task.task_id).collect();
        assert_eq!(ids, (100..137).collect::<Vec<u64>>(), "results in task order");
        for o in &summary.outcomes {
            assert_eq!(o.status.steps as u64, o.task.task_id % 5 + 1);
            assert_eq!(o.status.success(), o.task.task_id.is_multiple_of(2));
        }
        assert_eq!(summary.progress.done, 37);
        assert_eq!(summary.progress.successes, (100..137u64).filter(|k| k.is_multiple_of(2)).count());
        assert_eq!(summary.progress.env_steps, (100..137u64).map(|k| k % 5 + 1).sum::<u64>());
        let counts = counts.into_inner().unwrap();
        assert_eq!(counts.len(), 3, "one controller per thread");
        for k in 100..137 {
            let starts: usize = counts.iter().map(|c| c.started.get(&k).copied().unwrap_or(0)).sum();
            let finishes: usize = counts.iter().map(|c| c.finished.get(&k).copied().unwrap_or(0)).sum();
            assert_eq!((starts, finishes), (1, 1), "task {k}");
        }
        assert!(calls.load(std::sync::atomic::Ordering::Relaxed) >= 1, "progress is reported at the end");
        assert!(run_in_process(&LocalConfig { threads: 0, ..config }, &tasks, |_| (step, Counting::default()), |_| {})
            .is_err());
    }

    /// Tasks in batches, one batch per `every` polls, closed after the last.
    struct Batches {
        batches: Vec<Vec<TaskSpec>>,
        polls: usize,
        every: usize,
    }

    impl TaskFeed for Batches {
        fn poll(&mut self) -> Vec<TaskSpec> {
            self.polls += 1;
            if self.polls.is_multiple_of(self.every) && !self.batches.is_empty() {
                self.batches.remove(0)
            } else {
                Vec::new()
            }
        }
        fn closed(&self) -> bool {
            self.batches.is_empty()
        }
    }

    #[test]
    fn tasks_fed_in_batches_give_the_results_of_the_whole_list() {
        let tasks: Vec<TaskSpec> = (0..41).map(|k| TaskSpec { task_id: 7 + k, ..Default::default() }).collect();
        let config = LocalConfig { threads: 2, envs_per_thread: 3, obs_dim: 3, act_dim: 1 };
        let whole = run_in_process(&config, &tasks, |_| (step, Counting::default()), |_| {}).unwrap();
        // Batches arrive while the threads are busy and while they wait with nothing to run.
        let mut feed = Batches { batches: tasks.chunks(6).map(<[TaskSpec]>::to_vec).collect(), polls: 0, every: 9 };
        let fed = run_in_process_feed(&config, &mut feed, |_| (step, Counting::default()), |_| {}).unwrap();
        assert!(fed.complete && feed.closed());
        assert_eq!(fed.outcomes, whole.outcomes);
        assert_eq!((fed.progress.total, fed.progress.done), (41, 41));
        let mut twice = Batches { batches: vec![tasks[..3].to_vec(), tasks[2..4].to_vec()], polls: 0, every: 1 };
        let e = run_in_process_feed(&config, &mut twice, |_| (step, Counting::default()), |_| {}).unwrap_err();
        assert!(e.to_string().contains("appears twice"), "{e}");
    }
}
