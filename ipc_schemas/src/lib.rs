//! Plain `#[repr(C)]` message types shared by the simulator workers, the runtime and the
//! learner. No pointers, no heap: every type here can live in shared memory as is.
//!
//! Two messages travel per env step between the learner and one worker (iceoryx2
//! publish-subscribe, payload `[u64]` words with a [`StepHeader`] user header):
//! - learner -> worker, the **action message**: one [`EnvCommand`] per env (step, start a
//!   task, or stay idle) followed by the action batch `[envs x act_dim]` of `f32`;
//! - worker -> learner, the **observation message**: one [`EnvStatus`] per env followed by
//!   the observation batch `[envs x obs_dim]` of `f32`.
//!
//! [`ActionsMut`] / [`Actions`] and [`ObservationsMut`] / [`Observations`] are the typed views
//! of those payloads: slices into the shared memory, never copies. Every field of every type
//! here is an integer or a float, so any bit pattern is a valid value and a view can be made
//! over any payload of the right length; the header checks ([`StepHeader::check`]) reject
//! messages of the wrong shape, worker or generation with an error naming the field.

use iceoryx2::prelude::ZeroCopySend;

/// Flags of [`EnvStatus::flags`].
pub mod status {
    /// The env runs an episode.
    pub const ACTIVE: u32 = 1 << 0;
    /// The episode ended on this step: the agent is within the success radius of its goal.
    pub const SUCCESS: u32 = 1 << 1;
    /// The episode ended on this step: it reached its episode limit.
    pub const TRUNCATED: u32 = 1 << 2;
    /// The episode ended on this step: the physics blew up (non-finite state or absurd
    /// velocity). The env was reset; the episode's result is void.
    pub const PHYSICS_ERROR: u32 = 1 << 3;
    /// The episode ended on this step: the action held a NaN or an infinity. It was not fed
    /// to the physics.
    pub const ACTION_ERROR: u32 = 1 << 4;
    /// Any of the flags that end an episode.
    pub const DONE: u32 = SUCCESS | TRUNCATED | PHYSICS_ERROR | ACTION_ERROR;
}

/// What one env reports after a step: 24 bytes, `#[repr(C)]`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EnvStatus {
    /// Id of the task the env runs (or ran, once done).
    pub task_id: u64,
    /// Env steps taken in the current episode.
    pub steps: u32,
    /// Bit set of [`status`] flags.
    pub flags: u32,
    /// Planar distance from the agent to its goal, in metres.
    pub goal_distance: f32,
    pub _pad: u32,
}

impl EnvStatus {
    pub fn is_active(&self) -> bool {
        self.flags & status::ACTIVE != 0
    }
    /// True on the step that ended the episode (and after, until the env is given a new task).
    pub fn is_done(&self) -> bool {
        self.flags & status::DONE != 0
    }
    pub fn success(&self) -> bool {
        self.flags & status::SUCCESS != 0
    }
    pub fn truncated(&self) -> bool {
        self.flags & status::TRUNCATED != 0
    }
    pub fn physics_error(&self) -> bool {
        self.flags & status::PHYSICS_ERROR != 0
    }
    pub fn action_error(&self) -> bool {
        self.flags & status::ACTION_ERROR != 0
    }
}

/// One episode to run, as the runtime hands it to an env: 56 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TaskSpec {
    pub task_id: u64,
    /// Seed of the episode's reset noise: the episode depends only on it and the policy.
    pub seed: u64,
    pub start: [f64; 2],
    pub goal: [f64; 2],
    /// Benchmark task number (OGBench 1..=5), 0 otherwise.
    pub group: u32,
    pub _pad: u32,
}

/// What an env does with the action message: [`EnvCommand::kind`].
pub mod command {
    /// Step the running episode with this env's row of the action batch.
    pub const STEP: u32 = 0;
    /// Start [`super::EnvCommand::task`]; the env does not step, its reply row is the task's
    /// first observation (status ACTIVE, 0 steps).
    pub const START: u32 = 1;
    /// Nothing to do (no task left for this env); its reply row repeats its last observation
    /// with flags 0.
    pub const IDLE: u32 = 2;
}

/// Per-env part of the action message: 64 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EnvCommand {
    /// One of [`command`].
    pub kind: u32,
    pub _pad: u32,
    /// The task to start, with [`command::START`].
    pub task: TaskSpec,
}

/// Kind of message: [`StepHeader::kind`].
pub mod message {
    /// Worker -> learner, once, right after the worker's ports exist: every env idle.
    pub const HELLO: u32 = 1;
    /// Learner -> worker: commands and actions.
    pub const ACTIONS: u32 = 2;
    /// Worker -> learner: statuses and observations after the step.
    pub const OBSERVATIONS: u32 = 3;
}

/// The user header of every message: 40 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("qphil::StepHeader")]
pub struct StepHeader {
    /// One of [`message`].
    pub kind: u32,
    /// The worker this message is for or from.
    pub worker: u32,
    /// The worker's generation: 1 for the first process in its slot, +1 per restart. A
    /// message of another generation is stale and rejected.
    pub generation: u64,
    /// Step sequence number: the learner's action message `n` is answered by the worker's
    /// observation message `n`; the hello is 0.
    pub seq: u64,
    pub envs: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub _pad: u32,
}

/// A message that does not fit what its receiver expects.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SchemaError {
    #[error("message header field `{field}` is {got}, expected {expected}")]
    Header { field: &'static str, got: u64, expected: u64 },
    #[error("message payload has {got} words, expected {expected} for {envs} envs")]
    PayloadLength { got: usize, expected: usize, envs: usize },
    #[error("env {env}: unknown command kind {kind}")]
    UnknownCommand { env: usize, kind: u32 },
}

impl StepHeader {
    /// Checks every field against `expected` (all fields are compared; `_pad` ignored).
    pub fn check(&self, expected: &StepHeader) -> Result<(), SchemaError> {
        let fields: [(&'static str, u64, u64); 7] = [
            ("kind", self.kind as u64, expected.kind as u64),
            ("worker", self.worker as u64, expected.worker as u64),
            ("generation", self.generation, expected.generation),
            ("seq", self.seq, expected.seq),
            ("envs", self.envs as u64, expected.envs as u64),
            ("obs_dim", self.obs_dim as u64, expected.obs_dim as u64),
            ("act_dim", self.act_dim as u64, expected.act_dim as u64),
        ];
        for (field, got, expected) in fields {
            if got != expected {
                return Err(SchemaError::Header { field, got, expected });
            }
        }
        Ok(())
    }
}

const WORD: usize = std::mem::size_of::<u64>();
const STATUS_WORDS: usize = std::mem::size_of::<EnvStatus>() / WORD;
const COMMAND_WORDS: usize = std::mem::size_of::<EnvCommand>() / WORD;

fn f32_words(n: usize) -> usize {
    n.div_ceil(2)
}

/// Payload length, in `u64` words, of an action message.
pub fn action_words(envs: usize, act_dim: usize) -> usize {
    envs * COMMAND_WORDS + f32_words(envs * act_dim)
}

/// Payload length, in `u64` words, of an observation message.
pub fn observation_words(envs: usize, obs_dim: usize) -> usize {
    envs * STATUS_WORDS + f32_words(envs * obs_dim)
}

fn check_len(got: usize, expected: usize, envs: usize) -> Result<(), SchemaError> {
    if got != expected {
        return Err(SchemaError::PayloadLength { got, expected, envs });
    }
    Ok(())
}

/// # Safety
/// `T` is `#[repr(C)]`, made only of integers and floats, with alignment at most 8 and a
/// size that is a multiple of 8 (or `T` is `f32`); `words` covers `n` values of `T`.
unsafe fn cast<T>(words: &[u64], n: usize) -> &[T] {
    debug_assert!(n * std::mem::size_of::<T>() <= words.len() * WORD);
    std::slice::from_raw_parts(words.as_ptr() as *const T, n)
}

/// # Safety
/// As [`cast`].
unsafe fn cast_mut<T>(words: &mut [u64], n: usize) -> &mut [T] {
    debug_assert!(n * std::mem::size_of::<T>() <= words.len() * WORD);
    std::slice::from_raw_parts_mut(words.as_mut_ptr() as *mut T, n)
}

/// The action message's payload, read side (the worker).
pub struct Actions<'a> {
    pub commands: &'a [EnvCommand],
    /// `[envs x act_dim]`.
    pub actions: &'a [f32],
}

/// The action message's payload, write side (the learner).
pub struct ActionsMut<'a> {
    pub commands: &'a mut [EnvCommand],
    pub actions: &'a mut [f32],
}

impl<'a> Actions<'a> {
    /// Views `words` as `envs` commands and actions; checks the length and every command kind.
    pub fn view(words: &'a [u64], envs: usize, act_dim: usize) -> Result<Actions<'a>, SchemaError> {
        check_len(words.len(), action_words(envs, act_dim), envs)?;
        let (c, a) = words.split_at(envs * COMMAND_WORDS);
        // SAFETY: EnvCommand and f32 are plain repr(C) numbers; lengths checked above.
        let view = unsafe { Actions { commands: cast(c, envs), actions: cast(a, envs * act_dim) } };
        if let Some((env, c)) = view.commands.iter().enumerate().find(|(_, c)| c.kind > command::IDLE) {
            return Err(SchemaError::UnknownCommand { env, kind: c.kind });
        }
        Ok(view)
    }
}

impl<'a> ActionsMut<'a> {
    pub fn view(words: &'a mut [u64], envs: usize, act_dim: usize) -> Result<ActionsMut<'a>, SchemaError> {
        check_len(words.len(), action_words(envs, act_dim), envs)?;
        let (c, a) = words.split_at_mut(envs * COMMAND_WORDS);
        // SAFETY: as in Actions::view.
        unsafe { Ok(ActionsMut { commands: cast_mut(c, envs), actions: cast_mut(a, envs * act_dim) }) }
    }
}

/// The observation message's payload, read side (the learner).
pub struct Observations<'a> {
    pub statuses: &'a [EnvStatus],
    /// `[envs x obs_dim]`.
    pub obs: &'a [f32],
}

/// The observation message's payload, write side (the worker).
pub struct ObservationsMut<'a> {
    pub statuses: &'a mut [EnvStatus],
    pub obs: &'a mut [f32],
}

impl<'a> Observations<'a> {
    pub fn view(words: &'a [u64], envs: usize, obs_dim: usize) -> Result<Observations<'a>, SchemaError> {
        check_len(words.len(), observation_words(envs, obs_dim), envs)?;
        let (s, o) = words.split_at(envs * STATUS_WORDS);
        // SAFETY: EnvStatus and f32 are plain repr(C) numbers; lengths checked above.
        unsafe { Ok(Observations { statuses: cast(s, envs), obs: cast(o, envs * obs_dim) }) }
    }
}

impl<'a> ObservationsMut<'a> {
    pub fn view(words: &'a mut [u64], envs: usize, obs_dim: usize) -> Result<ObservationsMut<'a>, SchemaError> {
        check_len(words.len(), observation_words(envs, obs_dim), envs)?;
        let (s, o) = words.split_at_mut(envs * STATUS_WORDS);
        // SAFETY: as in Observations::view.
        unsafe { Ok(ObservationsMut { statuses: cast_mut(s, envs), obs: cast_mut(o, envs * obs_dim) }) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_are_fixed() {
        assert_eq!(std::mem::size_of::<EnvStatus>(), 24);
        assert_eq!(std::mem::align_of::<EnvStatus>(), 8);
        assert_eq!(std::mem::size_of::<TaskSpec>(), 56);
        assert_eq!(std::mem::size_of::<EnvCommand>(), 64);
        assert_eq!(std::mem::size_of::<StepHeader>(), 40);
    }

    #[test]
    fn views_round_trip_and_check_lengths() {
        let (envs, act, obs) = (3, 8, 29);
        let mut words = vec![0u64; action_words(envs, act)];
        {
            let v = ActionsMut::view(&mut words, envs, act).unwrap();
            v.commands[1] = EnvCommand {
                kind: command::START,
                _pad: 0,
                task: TaskSpec { task_id: 7, seed: 9, start: [1.0, 2.0], goal: [3.0, 4.0], group: 2, _pad: 0 },
            };
            v.actions[envs * act - 1] = 0.5;
        }
        let v = Actions::view(&words, envs, act).unwrap();
        assert_eq!(v.commands[1].task.task_id, 7);
        assert_eq!(v.commands[1].task.goal, [3.0, 4.0]);
        assert_eq!(v.actions[envs * act - 1], 0.5);
        assert!(matches!(Actions::view(&words[1..], envs, act), Err(SchemaError::PayloadLength { .. })));

        let mut words = vec![0u64; observation_words(envs, obs)];
        ObservationsMut::view(&mut words, envs, obs).unwrap().statuses[2].steps = 11;
        assert_eq!(Observations::view(&words, envs, obs).unwrap().statuses[2].steps, 11);
        // 3 x 29 odd f32 count: rounded up to whole words.
        assert_eq!(observation_words(envs, obs), 3 * 3 + 44);
    }

    #[test]
    fn unknown_command_and_wrong_header_are_named() {
        let mut words = vec![0u64; action_words(2, 2)];
        ActionsMut::view(&mut words, 2, 2).unwrap().commands[1].kind = 9;
        let e = Actions::view(&words, 2, 2).err().unwrap();
        assert_eq!(e.to_string(), "env 1: unknown command kind 9");
        let want = StepHeader {
            kind: message::ACTIONS,
            worker: 0,
            generation: 2,
            seq: 5,
            envs: 4,
            obs_dim: 29,
            act_dim: 8,
            _pad: 0,
        };
        let got = StepHeader { generation: 1, ..want };
        assert_eq!(got.check(&want).unwrap_err().to_string(), "message header field `generation` is 1, expected 2");
        assert!(want.check(&want).is_ok());
    }
}
