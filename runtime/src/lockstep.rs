//! W worker processes stepped in lockstep as one batch of `W x M` envs: the caller writes one
//! command and one action row per env, [`Lockstep::step`] hands each worker its share of the
//! rows through shared memory, waits for every answer and copies the statuses and
//! observations out. This is the path of a caller that owns the episode logic itself (the
//! Python package's vector env, the learner side of a Gymnasium loop), where the scheduler of
//! [`crate::rollout`] owns it for evaluation.
//!
//! A worker that dies or stays silent past the reply timeout ends the step with an error
//! naming it; its episodes cannot be resumed by this path, so the batch is dropped (the other
//! workers are stopped and the shared memory removed).

use std::time::{Duration, Instant};

use ipc_schemas::{message, ActionsMut, EnvCommand, EnvStatus, Observations};

use crate::process::{poll_readable, watch, WorkerCommand, WorkerProcess};
use crate::rollout::{check_workers, spawn_worker, STARTUP_TIMEOUT};
use crate::transport::{node, Ipc, Port, RunId, Shape};
use crate::RuntimeError;

/// Settings of a [`Lockstep`] batch.
#[derive(Clone, Debug)]
pub struct LockstepConfig {
    pub workers: usize,
    pub envs_per_worker: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// A worker that has not answered a step within this ends the step with an error.
    pub reply_timeout: Duration,
    /// How long both sides poll for an answer before blocking.
    pub spin: Duration,
}

struct Worker {
    port: Port,
    process: WorkerProcess,
    /// The sequence number of the next action message.
    seq: u64,
}

/// A batch of envs spread over worker processes, stepped all at once.
pub struct Lockstep {
    node: iceoryx2::prelude::Node<Ipc>,
    workers: Vec<Worker>,
    shape: Shape,
    reply_timeout: Duration,
}

impl Lockstep {
    /// Spawns the workers with `command` and waits for each one's hello; every env starts
    /// idle.
    pub fn start(config: &LockstepConfig, command: &WorkerCommand) -> Result<Lockstep, RuntimeError> {
        check_workers("a lockstep batch", config.workers, config.envs_per_worker)?;
        let shape = Shape { envs: config.envs_per_worker, obs_dim: config.obs_dim, act_dim: config.act_dim };
        let run = RunId::new();
        let node = node(&run, "learner")?;
        let mut batch = Lockstep { node, workers: Vec::new(), shape, reply_timeout: config.reply_timeout };
        for w in 0..config.workers as u32 {
            let (port, process) = spawn_worker(&batch.node, &run, command, w, 1, shape, config.spin)?;
            batch.workers.push(Worker { port, process, seq: 0 });
        }
        let timeout = config.reply_timeout.max(STARTUP_TIMEOUT);
        for w in 0..batch.workers.len() {
            batch.receive(w, message::HELLO, timeout, |_| Ok(()))?;
        }
        Ok(batch)
    }

    /// Envs in the batch (`workers x envs_per_worker`; env `w * M + i` is env `i` of worker
    /// `w`).
    pub fn len(&self) -> usize {
        self.workers.len() * self.shape.envs
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The worker processes' ids, in worker order.
    pub fn pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.process.pid()).collect()
    }

    /// One step of every env: `commands[len]`, `actions[len x act_dim]` in, `statuses[len]`,
    /// `obs[len x obs_dim]` out (the rows `EnvBatch::apply` would write in this process).
    pub fn step(
        &mut self,
        commands: &[EnvCommand],
        actions: &[f32],
        statuses: &mut [EnvStatus],
        obs: &mut [f32],
    ) -> Result<(), RuntimeError> {
        let (n, m, od, ad) = (self.len(), self.shape.envs, self.shape.obs_dim, self.shape.act_dim);
        if commands.len() != n || actions.len() != n * ad || statuses.len() != n || obs.len() != n * od {
            return Err(RuntimeError::Arguments(format!(
                "a step of {n} envs takes {n} commands and {n} x {ad} actions and writes {n} statuses and {n} x {od} \
                 observations; got {}, {}, {} and {}",
                commands.len(),
                actions.len(),
                statuses.len(),
                obs.len()
            )));
        }
        for (w, worker) in self.workers.iter_mut().enumerate() {
            worker.seq += 1;
            let mut out = worker.port.loan(message::ACTIONS, worker.seq)?;
            let msg = ActionsMut::view(out.words(), m, ad)?;
            msg.commands.copy_from_slice(&commands[w * m..(w + 1) * m]);
            msg.actions.copy_from_slice(&actions[w * m * ad..(w + 1) * m * ad]);
            worker.port.send(out)?;
        }
        for w in 0..self.workers.len() {
            let (s, o) = (&mut statuses[w * m..(w + 1) * m], &mut obs[w * m * od..(w + 1) * m * od]);
            self.receive(w, message::OBSERVATIONS, self.reply_timeout, |view| {
                s.copy_from_slice(view.statuses);
                o.copy_from_slice(view.obs);
                Ok(())
            })?;
        }
        Ok(())
    }

    /// Waits for worker `w`'s next message, of `kind` with its current sequence number, and
    /// hands its view to `read`.
    fn receive(
        &mut self,
        w: usize,
        kind: u32,
        timeout: Duration,
        read: impl FnOnce(&Observations) -> Result<(), RuntimeError>,
    ) -> Result<(), RuntimeError> {
        let shape = self.shape;
        let worker = &mut self.workers[w];
        let t0 = Instant::now();
        let mut died = false;
        loop {
            // Before blocking: rearm the wake-up, then look once more (transport.rs).
            let mut msg = worker.port.receive()?;
            if msg.is_none() && !died {
                worker.port.rearm_wakeup()?;
                msg = worker.port.receive()?;
            }
            if let Some(msg) = msg {
                let expected = shape.header(kind, w as u32, 1, worker.seq);
                let bad = |e: String| RuntimeError::Protocol(format!("bad message from worker {w}: {e}"));
                msg.header().check(&expected).map_err(|e| bad(e.to_string()))?;
                let view =
                    Observations::view(msg.words(), shape.envs, shape.obs_dim).map_err(|e| bad(e.to_string()))?;
                return read(&view);
            }
            if died {
                // Its answer, if it sent one before it died, was taken above.
                let status = worker.process.kill();
                let how = status.map(|s| format!(" ({s})")).unwrap_or_default();
                return Err(RuntimeError::Worker(format!("worker {w} (pid {}) died{how}", worker.process.pid())));
            }
            let left = timeout.saturating_sub(t0.elapsed());
            if left.is_zero() {
                return Err(RuntimeError::Worker(format!(
                    "worker {w} (pid {}) did not answer within {:.1}s",
                    worker.process.pid(),
                    timeout.as_secs_f64()
                )));
            }
            let mut fds = [watch(worker.port.wakeup_fd()), watch(worker.process.pidfd())];
            poll_readable(&mut fds, left.min(Duration::from_millis(100)))?;
            died = fds[1].revents != 0;
        }
    }
}

impl Drop for Lockstep {
    fn drop(&mut self) {
        for w in self.workers.iter_mut() {
            w.process.terminate(Duration::from_secs(1));
        }
        self.workers.clear();
        self.node.try_cleanup_dead_nodes();
    }
}
