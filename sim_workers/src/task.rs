//! Tasks (start and goal positions) and the samplers that make them, deterministic by seed:
//! the D4RL evaluation pair, OGBench's five evaluation tasks, and random pairs.
//!
//! TaskSpec `k` of a sampler depends only on the sampler's seed and `k`, never on how many tasks
//! are drawn, so a run over 1,000 pairs and one over 10 share their first 10 tasks.

use crate::maze::{Cell, Maze};
use qphil_data::rng::{derive_seed, Rng};

/// Noise on random-pair and OGBench positions: U(-1, 1) m per axis.
pub const POSITION_NOISE: f64 = 1.0;

/// A task is [`TaskSpec`], the runtime's message type (the one task type of the workspace):
/// start at `start` (the env's reset adds its own small noise on top), reach `goal`.
pub use ipc_schemas::TaskSpec;

/// Which tasks to draw.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskSet {
    /// The standard D4RL start/goal pair, `episodes` times (goal noise U(-1, 1) m per axis).
    D4rl { episodes: usize },
    /// OGBench's 5 evaluation tasks, `episodes` each (noise on start and goal).
    Ogbench { episodes: usize },
    /// `count` random pairs of distinct free cells (noise on start and goal).
    Random { count: usize },
}

/// The centre of `cell` plus U(-1, 1) m per axis ([`POSITION_NOISE`]).
pub fn noisy_position(cell: Cell, rng: &mut Rng) -> [f64; 2] {
    let c = Maze::cell_center(cell);
    [c[0] + rng.uniform(-POSITION_NOISE, POSITION_NOISE), c[1] + rng.uniform(-POSITION_NOISE, POSITION_NOISE)]
}

fn task(id: u64, start: [f64; 2], goal: [f64; 2], seed: u64, group: u32) -> TaskSpec {
    TaskSpec { task_id: id, start, goal, seed: derive_seed(seed ^ 0x7A5C_0000_0000_0001, id), group, _pad: 0 }
}

/// Draws the tasks of `set` on `maze` with `seed`.
pub fn sample_tasks(maze: &Maze, set: TaskSet, seed: u64) -> Result<Vec<TaskSpec>, String> {
    match set {
        TaskSet::D4rl { episodes } => {
            let (s, g) = maze.d4rl_cells()?;
            Ok((0..episodes as u64)
                .map(|id| {
                    let mut rng = Rng::new(derive_seed(seed, id));
                    task(id, Maze::cell_center(s), noisy_position(g, &mut rng), seed, 0)
                })
                .collect())
        }
        TaskSet::Ogbench { episodes } => {
            let tasks = maze.builtin().map(|b| b.ogbench_tasks).filter(|t| !t.is_empty()).ok_or_else(|| {
                format!(
                    "maze `{}` has no OGBench evaluation tasks (OGBench defines them for medium, large and giant)",
                    maze.name()
                )
            })?;
            let mut out = Vec::with_capacity(tasks.len() * episodes);
            for (t, &(s, g)) in tasks.iter().enumerate() {
                for e in 0..episodes {
                    let id = (t * episodes + e) as u64;
                    let mut rng = Rng::new(derive_seed(seed, id));
                    let start = noisy_position(s, &mut rng);
                    out.push(task(id, start, noisy_position(g, &mut rng), seed, t as u32 + 1));
                }
            }
            Ok(out)
        }
        TaskSet::Random { count } => {
            let free = maze.free_cells();
            if free.len() < 2 {
                return Err(format!("maze `{}` has {} free cell(s); random pairs need two", maze.name(), free.len()));
            }
            Ok((0..count as u64)
                .map(|id| {
                    let mut rng = Rng::new(derive_seed(seed, id));
                    let s = free[rng.below(free.len())];
                    let g = loop {
                        let g = free[rng.below(free.len())];
                        if g != s {
                            break g;
                        }
                    };
                    let start = noisy_position(s, &mut rng);
                    task(id, start, noisy_position(g, &mut rng), seed, 0)
                })
                .collect())
        }
    }
}
