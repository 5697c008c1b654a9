//! Plain `#[repr(C)]` message types shared by the simulator workers, the runtime and the
//! learner. No pointers, no heap: every type here can live in shared memory as is.
//!
//! The zero-copy transport (iceoryx2 services, step headers, reset commands) arrives with
//! the runtime issue; for now this crate holds the per-env status that a batch of envs
//! writes after each step.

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

#[cfg(test)]
mod tests {
    #[test]
    fn env_status_layout_is_fixed() {
        assert_eq!(std::mem::size_of::<super::EnvStatus>(), 24);
        assert_eq!(std::mem::align_of::<super::EnvStatus>(), 8);
    }
}
