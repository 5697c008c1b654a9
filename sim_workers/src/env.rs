//! One goal-reaching env: an embodiment (ant or point mass) in a maze, running one task at a
//! time. Env ids are `antmaze-MAZE` and `pointmaze-MAZE`; `-custom` with a maze file.
//!
//! Episode rules: the episode ends with success when the agent's (x, y) is within
//! `success_radius` (0.5 m) of the goal, and is truncated at the maze's episode limit. An
//! action with a NaN or an infinity ends the episode with an action error and is never fed to
//! the physics; a physics blow-up ends it with a physics error and rebuilds the body at the
//! task's start. An env whose episode ended is idle until it is given a new task.

use std::path::Path;
use std::sync::Arc;

use ipc_schemas::{status, EnvStatus};

use crate::ant::{Ant, AntConfig, AntState, Physics};
use crate::maze::Maze;
use crate::point::PointMass;
use crate::task::TaskSpec;
use crate::{ant, point};
use qphil_data::rng::Rng;

/// Success radius around the goal, metres (both embodiments).
pub const SUCCESS_RADIUS: f64 = 0.5;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Embodiment {
    Ant,
    Point,
}

impl Embodiment {
    pub fn prefix(self) -> &'static str {
        match self {
            Embodiment::Ant => "antmaze",
            Embodiment::Point => "pointmaze",
        }
    }
}

/// Everything that defines an env: embodiment, maze, physics, episode rules.
#[derive(Clone, Debug)]
pub struct EnvSpec {
    /// `antmaze-medium`, `pointmaze-custom`, ...
    pub name: String,
    pub embodiment: Embodiment,
    pub maze: Arc<Maze>,
    /// Ant physics (ignored by the point mass).
    pub ant: AntConfig,
    pub episode_limit: u32,
    pub success_radius: f64,
    /// End the episode on success (evaluation). Dataset collection turns this off to keep
    /// walking after arrival, as D4RL's fixed-length episodes do.
    pub end_on_success: bool,
}

impl EnvSpec {
    /// Parses an env id. `maze_file` is required by (and only allowed with) `*-custom`;
    /// `physics` only applies to the ant (default `d4rl`).
    pub fn parse(env: &str, maze_file: Option<&Path>, physics: Option<Physics>) -> Result<EnvSpec, String> {
        let (embodiment, maze_name) = if let Some(m) = env.strip_prefix("antmaze-") {
            (Embodiment::Ant, m)
        } else if let Some(m) = env.strip_prefix("pointmaze-") {
            (Embodiment::Point, m)
        } else {
            return Err(format!("unknown env `{env}`: expected antmaze-MAZE or pointmaze-MAZE, MAZE one of {} or custom (with --maze-file)", builtin_names()));
        };
        if embodiment == Embodiment::Point && physics.is_some() {
            return Err(format!("--physics applies to antmaze envs only, not `{env}`"));
        }
        let maze = match (maze_name, maze_file) {
            ("custom", Some(path)) => Maze::from_file(path).map_err(|e| e.to_string())?,
            ("custom", None) => return Err(format!("`{env}` needs --maze-file PATH")),
            (_, Some(_)) => return Err(format!("--maze-file goes with {}-custom, not `{env}`", embodiment.prefix())),
            (name, None) => Maze::named(name)
                .ok_or_else(|| format!("unknown maze `{name}` in `{env}`: built-in mazes are {}", builtin_names()))?,
        };
        Ok(EnvSpec::new(embodiment, maze, AntConfig::new(physics.unwrap_or(Physics::D4rl))))
    }

    /// A spec for `maze` with the maze's episode limit.
    pub fn new(embodiment: Embodiment, maze: Maze, ant: AntConfig) -> EnvSpec {
        let name = format!("{}-{}", embodiment.prefix(), if maze.builtin().is_some() { maze.name() } else { "custom" });
        EnvSpec {
            name,
            embodiment,
            episode_limit: maze.episode_limit(),
            maze: Arc::new(maze),
            ant,
            success_radius: SUCCESS_RADIUS,
            end_on_success: true,
        }
    }

    pub fn obs_dim(&self) -> usize {
        match self.embodiment {
            Embodiment::Ant => ant::OBS_DIM,
            Embodiment::Point => point::OBS_DIM,
        }
    }
    pub fn act_dim(&self) -> usize {
        match self.embodiment {
            Embodiment::Ant => ant::ACT_DIM,
            Embodiment::Point => point::ACT_DIM,
        }
    }
    /// Physics timestep, s.
    pub fn timestep(&self) -> f64 {
        match self.embodiment {
            // Through the shortest decimal form of the f32, so 0.02 reads as 0.02.
            Embodiment::Ant => self.ant.timestep.to_string().parse().unwrap_or(self.ant.timestep as f64),
            Embodiment::Point => point::CONTROL_DT / point::SUBSTEPS as f64,
        }
    }
    /// Physics steps per env step.
    pub fn frame_skip(&self) -> u32 {
        match self.embodiment {
            Embodiment::Ant => self.ant.frame_skip,
            Embodiment::Point => point::SUBSTEPS,
        }
    }
    /// Physics variant name (`d4rl`, `gymnasium`, or `point` for the point mass).
    pub fn physics_name(&self) -> &'static str {
        match self.embodiment {
            Embodiment::Ant => self.ant.physics.name(),
            Embodiment::Point => "point",
        }
    }
}

fn builtin_names() -> String {
    crate::maze::BUILTIN_MAZES.iter().map(|b| b.name).collect::<Vec<_>>().join(", ")
}

enum Body {
    Ant(Box<Ant>),
    Point(PointMass),
}

/// One env. Holds its physics world; `reset` starts a task, `step` advances it.
pub struct Env {
    spec: Arc<EnvSpec>,
    /// The body, built by the first `reset` (each reset builds a fresh one at the task's start).
    body: Option<Body>,
    task: Option<TaskSpec>,
    rng: Rng,
    status: EnvStatus,
}

impl Env {
    /// An idle env with no body yet: the first `reset` builds it (an env never reset observes
    /// zeros and does not move).
    pub fn new(spec: Arc<EnvSpec>) -> Env {
        Env { spec, body: None, task: None, rng: Rng::new(0), status: EnvStatus::default() }
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    pub fn task(&self) -> Option<&TaskSpec> {
        self.task.as_ref()
    }
    /// The status after the last step or reset.
    pub fn status(&self) -> EnvStatus {
        self.status
    }
    /// The ant, for tests and tools that need its full state.
    pub fn ant(&self) -> Option<&Ant> {
        match &self.body {
            Some(Body::Ant(a)) => Some(a),
            _ => None,
        }
    }

    /// The agent's planar position.
    pub fn xy(&self) -> [f64; 2] {
        match &self.body {
            Some(Body::Ant(a)) => {
                let p = a.torso_position();
                [p[0] as f64, p[1] as f64]
            }
            Some(Body::Point(p)) => p.position(),
            None => [0.0, 0.0],
        }
    }

    fn goal_distance(&self) -> f64 {
        match &self.task {
            Some(t) => {
                let [x, y] = self.xy();
                ((x - t.goal[0]).powi(2) + (y - t.goal[1]).powi(2)).sqrt()
            }
            None => 0.0,
        }
    }

    fn rebuild_body(&mut self) {
        let [x, y] = self.task.as_ref().map(|t| t.start).unwrap_or([0.0, 0.0]);
        self.body = Some(match self.spec.embodiment {
            Embodiment::Ant => Body::Ant(Box::new(Ant::new(
                &self.spec.maze,
                &self.spec.ant,
                &AntState::d4rl_reset(x as f32, y as f32, &mut self.rng),
            ))),
            Embodiment::Point => Body::Point(PointMass::reset(&self.spec.maze, x, y, &mut self.rng)),
        });
    }

    /// Starts `task`: the body is rebuilt at its start with D4RL-style reset noise drawn from
    /// the task's seed. Writes the first observation into `obs`.
    pub fn reset(&mut self, task: TaskSpec, obs: &mut [f32]) {
        self.rng = Rng::new(task.seed);
        self.task = Some(task);
        self.rebuild_body();
        self.status = EnvStatus {
            task_id: task.task_id,
            steps: 0,
            flags: status::ACTIVE,
            goal_distance: self.goal_distance() as f32,
            _pad: 0,
        };
        self.observe(obs);
    }

    /// The observation of the agent standing still at `goal`: the ant in its noise-free reset
    /// pose ([`AntState::reset_pose`]), the point mass at rest. What the Python package's
    /// `info["goal"]` holds (OGBench's goal observation, without its few random steps).
    pub fn goal_observation(spec: &EnvSpec, goal: [f64; 2]) -> Vec<f32> {
        let mut obs = vec![0.0; spec.obs_dim()];
        match spec.embodiment {
            Embodiment::Ant => {
                Ant::new(&spec.maze, &spec.ant, &AntState::reset_pose(goal[0] as f32, goal[1] as f32)).observe(&mut obs)
            }
            Embodiment::Point => PointMass::at(goal[0], goal[1]).observe(&mut obs),
        }
        obs
    }

    /// Moves the running episode's goal (navigate-style collection: a new goal on arrival).
    pub fn set_goal(&mut self, goal: [f64; 2]) {
        if let Some(t) = &mut self.task {
            t.goal = goal;
        }
        self.status.goal_distance = self.goal_distance() as f32;
    }

    /// Writes the current observation into `obs` (`obs_dim` values).
    pub fn observe(&self, obs: &mut [f32]) {
        match &self.body {
            Some(Body::Ant(a)) => a.observe(obs),
            Some(Body::Point(p)) => p.observe(obs),
            None => obs.fill(0.0),
        }
    }

    /// One env step with `action` (`act_dim` values; clipped to [-1, 1]). Writes the new
    /// observation into `obs`. An idle env does not move and reports flags 0.
    pub fn step(&mut self, action: &[f32], obs: &mut [f32]) -> EnvStatus {
        if !self.status.is_active() {
            self.status.flags = 0;
            self.observe(obs);
            return self.status;
        }
        if action.iter().any(|a| !a.is_finite()) {
            self.status.flags = status::ACTION_ERROR;
            self.observe(obs);
            return self.status;
        }
        let mut clipped = [0.0f32; 8];
        let clipped = &mut clipped[..action.len()];
        for (c, a) in clipped.iter_mut().zip(action) {
            *c = a.clamp(-1.0, 1.0);
        }
        // The new observation goes straight into `obs`; the ant's health is read from it.
        let body = self.body.as_mut().expect("an active env has a body (reset builds it)");
        let healthy = match body {
            Body::Ant(a) => {
                a.step(clipped);
                a.observe(obs);
                ant::check_observation(obs).is_ok()
            }
            Body::Point(p) => {
                p.step(&self.spec.maze, clipped);
                p.observe(obs);
                true
            }
        };
        self.status.steps += 1;
        if !healthy {
            self.rebuild_body();
            self.status.flags = status::PHYSICS_ERROR;
            self.status.goal_distance = self.goal_distance() as f32;
            self.observe(obs);
            return self.status;
        }
        let dist = self.goal_distance();
        self.status.goal_distance = dist as f32;
        self.status.flags = if self.spec.end_on_success && dist <= self.spec.success_radius {
            status::SUCCESS
        } else if self.status.steps >= self.spec.episode_limit {
            status::TRUNCATED
        } else {
            status::ACTIVE
        };
        self.status
    }
}
