//! The worker's side of the protocol: open the run's services, say hello, then wait for the
//! next action message (polling shared memory for `--spin-us` microseconds, then blocking on
//! the action listener), let the caller step its batch straight into a loaned shared-memory
//! sample, send, notify; until SIGTERM, or the learner's death.
//!
//! A worker exits when its learner dies: the spawn set SIGUSR2 as its parent-death signal
//! ([`crate::process::LEARNER_DEATH_SIGNAL`]), and between waits it also checks that its
//! parent is still the learner. On its way out it runs iceoryx2's dead-node cleanup, which
//! removes what a killed learner left in shared memory, once the learner is gone whole.

use std::time::Duration;

use ipc_schemas::{message, Actions, ObservationsMut};

use crate::process::{
    install_termination_handler, learner_died, parent_pid, termination_requested, wait_for_exit, LEARNER_DEATH_SIGNAL,
};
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

/// The most envs one worker process steps (a cap on what its command line may ask for).
pub const MAX_WORKER_ENVS: usize = 65_536;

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
        if args.envs == 0 || args.envs > MAX_WORKER_ENVS {
            return Err(RuntimeError::Arguments(format!("--envs must be 1 to {MAX_WORKER_ENVS}, not {}", args.envs)));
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

/// How long an exiting worker waits for its dying learner to be gone, and then for another
/// worker's cleanup of it.
const LEARNER_EXIT_WAIT: Duration = Duration::from_secs(2);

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
        unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, LEARNER_DEATH_SIGNAL) };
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
    // Removes what dead nodes of the run (a killed learner) left behind. A dying learner is
    // waited for first: until its last thread is gone its node reads alive and would be
    // skipped; then the other workers' cleanup of it, if one started first, is waited for.
    if args.learner_pid != 0 && (learner_died() || end == ServeEnd::LearnerGone) {
        wait_for_exit(args.learner_pid, LEARNER_EXIT_WAIT);
        node.blocking_cleanup_dead_nodes(LEARNER_EXIT_WAIT);
    } else {
        node.try_cleanup_dead_nodes();
    }
    Ok(end)
}
