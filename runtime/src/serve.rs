//! The worker's side of the protocol: open the run's services, say hello, then wait for the
//! next action message (polling shared memory for `--spin-us` microseconds, then blocking on
//! the action listener), let the caller step its batch straight into a loaned shared-memory
//! sample, send, notify; until SIGTERM, or the learner's death.
//!
//! A worker exits when its learner dies: the spawn set SIGTERM as its parent-death signal, and
//! between waits it also checks that its parent is still the learner. On its way out it runs
//! iceoryx2's dead-node cleanup, which removes what a killed learner left in shared memory.

use std::time::Duration;

use ipc_schemas::{message, Actions, ObservationsMut};

use crate::process::{install_termination_handler, parent_pid, termination_requested};
use crate::transport::{node, Port, RunId, Shape};
use crate::RuntimeError;

/// The arguments the runtime appends to a worker's command line.
#[derive(Clone, Debug, PartialEq)]
pub struct WorkerArgs {
    pub run: RunId,
    pub worker: u32,
    pub generation: u64,
    pub envs: usize,
    /// The learner's pid; 0 skips the parent check (a worker inside a test process).
    pub learner_pid: u32,
    /// Microseconds the worker polls for the next action message before blocking.
    pub spin_us: u64,
}

impl WorkerArgs {
    pub fn to_args(&self) -> Vec<String> {
        vec![
            "--run".into(),
            self.run.as_str().into(),
            "--worker".into(),
            self.worker.to_string(),
            "--generation".into(),
            self.generation.to_string(),
            "--envs".into(),
            self.envs.to_string(),
            "--learner-pid".into(),
            self.learner_pid.to_string(),
            "--spin-us".into(),
            self.spin_us.to_string(),
        ]
    }

    /// Takes the runtime's arguments out of `args`; returns them and the rest.
    pub fn take(args: &[String]) -> Result<(WorkerArgs, Vec<String>), RuntimeError> {
        let mut rest = Vec::new();
        let (mut run, mut worker, mut generation, mut envs, mut learner, mut spin) =
            (None, None, None, None, None, None);
        let mut it = args.iter();
        while let Some(a) = it.next() {
            let slot = match a.as_str() {
                "--run" => &mut run,
                "--worker" => &mut worker,
                "--generation" => &mut generation,
                "--envs" => &mut envs,
                "--learner-pid" => &mut learner,
                "--spin-us" => &mut spin,
                _ => {
                    rest.push(a.clone());
                    continue;
                }
            };
            *slot = Some(it.next().ok_or_else(|| RuntimeError::Arguments(format!("{a} needs a value")))?.clone());
        }
        fn need<T: std::str::FromStr>(v: Option<String>, flag: &str) -> Result<T, RuntimeError> {
            let v = v.ok_or_else(|| RuntimeError::Arguments(format!("missing {flag}")))?;
            v.parse().map_err(|_| RuntimeError::Arguments(format!("{flag}: cannot read `{v}`")))
        }
        let args = WorkerArgs {
            run: RunId::parse(&run.ok_or_else(|| RuntimeError::Arguments("missing --run".into()))?)?,
            worker: need(worker, "--worker")?,
            generation: need(generation, "--generation")?,
            envs: need(envs, "--envs")?,
            learner_pid: need(learner, "--learner-pid")?,
            spin_us: need(spin, "--spin-us")?,
        };
        if args.envs == 0 {
            return Err(RuntimeError::Arguments("--envs must be at least 1".into()));
        }
        Ok((args, rest))
    }
}

/// Why [`serve`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServeEnd {
    /// SIGTERM or SIGINT.
    Terminated,
    /// The learner process is gone.
    LearnerGone,
}

/// How often a blocked worker looks up from its wait to check for a signal or a dead learner.
const CHECK_EVERY: Duration = Duration::from_millis(100);

/// Serves action messages until terminated. `step` gets each message's commands and actions
/// (`None` for the hello, when every env is idle) and writes statuses and observations in
/// place. A message of the wrong shape, worker, generation or sequence number ends the worker
/// with an error naming the field.
pub fn serve(
    args: &WorkerArgs,
    shape: Shape,
    mut step: impl FnMut(Option<&Actions>, &mut ObservationsMut),
) -> Result<ServeEnd, RuntimeError> {
    install_termination_handler();
    if args.learner_pid != 0 {
        // SAFETY: plain syscall; repeats the spawn's setting for a worker started by hand.
        unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) };
    }
    let learner_alive = || args.learner_pid == 0 || parent_pid() == args.learner_pid;
    if !learner_alive() {
        return Ok(ServeEnd::LearnerGone);
    }
    let node = node(&args.run, &format!("worker{}", args.worker))?;
    let end = {
        let port =
            Port::worker(&node, &args.run, args.worker, args.generation, shape, Duration::from_micros(args.spin_us))?;
        let mut hello = port.loan(message::HELLO, 0)?;
        step(None, &mut ObservationsMut::view(hello.words(), shape.envs, shape.obs_dim)?);
        port.send(hello)?;
        let mut seq = 1u64;
        loop {
            if termination_requested() {
                break ServeEnd::Terminated;
            }
            if !learner_alive() {
                break ServeEnd::LearnerGone;
            }
            let Some(msg) = port.wait(CHECK_EVERY)? else { continue };
            msg.header().check(&shape.header(message::ACTIONS, args.worker, args.generation, seq)).map_err(|e| {
                RuntimeError::Protocol(format!("worker {} received a bad action message: {e}", args.worker))
            })?;
            let actions = Actions::view(msg.words(), shape.envs, shape.act_dim).map_err(|e| {
                RuntimeError::Protocol(format!("worker {} received a bad action message: {e}", args.worker))
            })?;
            let mut out = port.loan(message::OBSERVATIONS, seq)?;
            step(Some(&actions), &mut ObservationsMut::view(out.words(), shape.envs, shape.obs_dim)?);
            drop(msg);
            port.send(out)?;
            seq += 1;
        }
    };
    // Removes what dead nodes of the run (a killed learner) left behind.
    node.try_cleanup_dead_nodes();
    Ok(end)
}
