//! A maze of your own: parse it from text (the format of `--maze-file`), check what qphil
//! makes of it, and run the scripted expert over random pairs on it, point mass and ant.
//!
//!     cargo run --release --example custom_maze

use std::sync::Arc;

use qphil::eval::{EvalRequest, Execution};
use sim_workers::ant::{AntConfig, Physics};
use sim_workers::{Embodiment, EnvSpec, Maze, TaskSet};

/// `#` wall, `.` free, `r` the standard start, `g` a goal; row 0 is the smallest y.
const MAZE: &str = "\
#########
#r..#...#
#.#.#.#.#
#.#...#g#
#########
";

fn main() -> anyhow::Result<()> {
    let maze = Maze::parse("corridors", MAZE)?;
    println!(
        "{} x {} grid, {} free cells, episode limit {} steps",
        maze.rows(),
        maze.cols(),
        maze.free_cells().len(),
        maze.episode_limit()
    );
    // A malformed map is refused with the line and column at fault.
    if let Err(e) = Maze::parse("broken", "#####\n#r.x#\n#####\n") {
        println!("refused as expected: {e}");
    }
    for embodiment in [Embodiment::Point, Embodiment::Ant] {
        let spec = Arc::new(EnvSpec::new(embodiment, maze.clone(), AntConfig::new(Physics::D4rl)));
        let request =
            EvalRequest::new(spec, TaskSet::Random { count: 40 }, 0, Execution::InProcess { jobs: 2, envs: 8 });
        let report = qphil::eval::evaluate_expert(request)?;
        println!("{}", report.summary());
    }
    Ok(())
}
