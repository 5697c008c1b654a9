//! The env slots of one batch (a worker's M envs, or one in-process thread's): which task
//! each runs, and the two halves of every step that both rollout paths share: recording the
//! episodes that ended (once, in the [`Schedule`]) and writing the next commands (start a
//! task in a free slot, step a running one, leave the rest idle) with the controller's
//! actions.

use ipc_schemas::{command, EnvCommand, EnvStatus, TaskSpec};

use crate::rollout::{Controller, Outcome, RunProgress};
use crate::schedule::Schedule;

pub(crate) struct Slots {
    /// The controller's slot number of env 0.
    first: usize,
    /// The task running in each env.
    pub tasks: Vec<Option<TaskSpec>>,
    /// Which envs the command being written steps (reused, so a step allocates nothing).
    running: Vec<bool>,
}

impl Slots {
    pub fn new(first: usize, envs: usize) -> Slots {
        Slots { first, tasks: vec![None; envs], running: vec![false; envs] }
    }

    /// The ids of the tasks running now.
    pub fn in_flight(&self) -> Vec<u64> {
        self.tasks.iter().flatten().map(|t| t.task_id).collect()
    }

    /// Reads the statuses `[M]` and observations `[M x obs_dim]` after a step: counts the
    /// steps, and records each episode that ended (telling the controller) and frees its
    /// slot. An env reporting another task than its own is an error.
    pub fn record(
        &mut self,
        statuses: &[EnvStatus],
        obs: &[f32],
        schedule: &mut Schedule<Outcome>,
        controller: &mut dyn Controller,
        progress: &mut RunProgress,
    ) -> Result<(), String> {
        let obs_dim = obs.len() / self.tasks.len().max(1);
        for (i, slot) in self.tasks.iter_mut().enumerate() {
            let Some(task) = *slot else { continue };
            let s = statuses[i];
            if s.task_id != task.task_id {
                return Err(format!("env {i} reports task {}, expected {}", s.task_id, task.task_id));
            }
            progress.env_steps += (s.steps > 0 && (s.is_active() || s.is_done())) as u64;
            if s.is_done() {
                let final_obs = &obs[i * obs_dim..(i + 1) * obs_dim];
                controller.finish(self.first + i, &task, &s, final_obs);
                schedule.record(task.task_id, Outcome { task, status: s, final_obs: final_obs.to_vec() })?;
                progress.done += 1;
                progress.successes += s.success() as usize;
                *slot = None;
            }
        }
        Ok(())
    }

    /// Gives each free slot the next task of the schedule; false when no slot has a task
    /// (nothing to run until tasks are re-queued).
    pub fn take_tasks(&mut self, schedule: &mut Schedule<Outcome>) -> bool {
        for slot in self.tasks.iter_mut().filter(|t| t.is_none()) {
            *slot = schedule.next_task();
        }
        self.tasks.iter().any(Option::is_some)
    }

    /// Writes one command per env into `commands` and the running envs' actions into
    /// `actions` (`[M x act_dim]`, in place). A slot whose env runs its task (by `statuses`,
    /// the last step's, or none before the first) steps; a slot with a task not yet started
    /// starts it (the controller is told); the others idle.
    pub fn write_commands(
        &mut self,
        last: Option<(&[EnvStatus], &[f32])>,
        commands: &mut [EnvCommand],
        actions: &mut [f32],
        controller: &mut dyn Controller,
    ) {
        for (i, cmd) in commands.iter_mut().enumerate() {
            self.running[i] = false;
            match self.tasks[i] {
                None => cmd.kind = command::IDLE,
                Some(task) => {
                    if last.is_some_and(|(s, _)| s[i].task_id == task.task_id && s[i].is_active()) {
                        cmd.kind = command::STEP;
                        self.running[i] = true;
                    } else {
                        cmd.kind = command::START;
                        cmd.task = task;
                        controller.start(self.first + i, &task);
                    }
                }
            }
        }
        if let (Some((_, obs)), true) = (last, self.running.iter().any(|&r| r)) {
            controller.act_batch(self.first, &self.running, obs, actions);
        }
    }
}
