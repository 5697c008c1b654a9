//! The simulator side of qphil: maze grids, the rapier3d multibody ant and the point mass,
//! goal-reaching envs, batches of envs writing into caller-owned buffers, and task samplers.

pub mod ant;
pub mod batch;
pub mod collect;
pub mod env;
pub mod expert;
pub mod maze;
pub mod point;
pub mod task;

pub use batch::EnvBatch;
pub use env::{Embodiment, Env, EnvSpec};
pub use maze::{Cell, Maze, MazeError};
pub use task::{sample_tasks, TaskSet, TaskSpec};
