//! Scripted experts: walk toward a waypoint from a breadth-first search over maze cells
//! (the next cell on a shortest path to the goal's cell, or the goal itself once in that
//! cell), as D4RL's and OGBench's data collectors do.
//!
//! - Ant: the trot of the reference (section 5 of `antmaze.md`): diagonal leg pairs in phase,
//!   hips swinging along the travel direction expressed in the torso frame, ankles lifting in
//!   swing; a PD law turns joint targets into actions. The travel direction is corrected by
//!   the heading error of the (low-passed) measured velocity, which removes the trot's drift.
//! - Point mass: a proportional-derivative controller toward the waypoint.

use std::f64::consts::PI;
use std::sync::Arc;

use crate::ant::{hinge_range, ACTUATOR_HINGE};
use crate::env::{Embodiment, EnvSpec};
use crate::maze::{Cell, Maze};

/// Shortest-path waypoints toward one goal.
#[derive(Clone, Debug)]
pub struct Waypoints {
    maze: Arc<Maze>,
    goal: [f64; 2],
    goal_cell: Cell,
    to_goal: Vec<Option<u32>>,
}

impl Waypoints {
    /// Waypoints toward `goal`. A goal outside the free cells (off the grid or inside a wall)
    /// is walked toward through the free cell whose centre is nearest to it.
    pub fn new(maze: Arc<Maze>, goal: [f64; 2]) -> Waypoints {
        let goal_cell = maze.free_cell_of(goal).unwrap_or_else(|| {
            let d = |c: &Cell| {
                let m = Maze::cell_center(*c);
                (m[0] - goal[0]).powi(2) + (m[1] - goal[1]).powi(2)
            };
            maze.free_cells().into_iter().min_by(|a, b| d(a).total_cmp(&d(b))).expect("a maze has free cells")
        });
        let to_goal = maze.distances_from(goal_cell);
        Waypoints { maze, goal, goal_cell, to_goal }
    }

    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// The point to walk toward from `pos`: the goal inside its cell, else the centre of the
    /// next cell on a shortest path. From a wall cell (pushed into one by noise) or outside
    /// the maze, the nearest free neighbour's centre.
    pub fn target(&self, pos: [f64; 2]) -> [f64; 2] {
        let Some(cell) = self.maze.cell_of(pos) else { return self.goal };
        if cell == self.goal_cell {
            return self.goal;
        }
        match self.maze.next_cell_toward(cell, &self.to_goal) {
            Some(next) => Maze::cell_center(next),
            None => {
                // In a wall cell: step back to the best free neighbour.
                let (i, j) = cell;
                let cand = [(i + 1, j), (i.wrapping_sub(1), j), (i, j + 1), (i, j.wrapping_sub(1))];
                cand.into_iter()
                    .filter(|&c| self.maze.is_free(c))
                    .min_by_key(|c| self.to_goal[c.0 * self.maze.cols() + c.1].unwrap_or(u32::MAX))
                    .map(Maze::cell_center)
                    .unwrap_or(self.goal)
            }
        }
    }

    /// Remaining shortest-path length in cells from `pos`'s cell.
    pub fn cells_to_go(&self, pos: [f64; 2]) -> Option<u32> {
        let (i, j) = self.maze.cell_of(pos)?;
        self.to_goal[i * self.maze.cols() + j]
    }
}

/// The trot's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct TrotParams {
    /// Gait frequency, Hz (1.5 or more aliases at 10 Hz control).
    pub frequency: f64,
    /// Hip swing amplitude, degrees (the hips' range is +-30).
    pub hip_amplitude: f64,
    /// Ankle magnitude in stance and at the top of swing, degrees.
    pub stance: f64,
    pub swing: f64,
    /// PD gains of the joint targets (action units per radian, per radian/s).
    pub kp: f64,
    pub kd: f64,
    /// Gain of the heading correction (rad of command per rad of heading error), and its limit.
    pub heading_gain: f64,
    pub heading_limit_deg: f64,
    /// Time constant of the velocity low-pass, in env steps.
    pub velocity_filter_steps: f64,
}

impl Default for TrotParams {
    fn default() -> Self {
        TrotParams {
            frequency: 1.0,
            hip_amplitude: 30.0,
            stance: 70.0,
            swing: 40.0,
            kp: 1.0,
            kd: 0.05,
            heading_gain: 0.8,
            heading_limit_deg: 60.0,
            velocity_filter_steps: 10.0,
        }
    }
}

/// The ant's trot, with its per-episode state (gait clock, filtered velocity, heading offset).
#[derive(Clone, Debug)]
pub struct AntTrot {
    pub params: TrotParams,
    control_dt: f64,
    step: u64,
    velocity: [f64; 2],
}

/// Torso yaw from the observation's quaternion (w, x, y, z at obs[3..7]).
pub fn yaw(obs: &[f32]) -> f64 {
    let (w, x, y, z) = (obs[3] as f64, obs[4] as f64, obs[5] as f64, obs[6] as f64);
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

impl AntTrot {
    pub fn new(params: TrotParams, control_dt: f64) -> AntTrot {
        AntTrot { params, control_dt, step: 0, velocity: [0.0; 2] }
    }

    /// Restarts the gait clock and filters for a new episode.
    pub fn reset(&mut self) {
        self.step = 0;
        self.velocity = [0.0; 2];
    }

    /// The action that walks along world direction `dir` (any length > 0) from `obs`.
    pub fn act(&mut self, obs: &[f32], dir: [f64; 2], action: &mut [f32]) {
        let p = &self.params;
        let alpha = 1.0 / p.velocity_filter_steps.max(1.0);
        for d in 0..2 {
            self.velocity[d] += alpha * (obs[15 + d] as f64 - self.velocity[d]);
        }
        let want = dir[1].atan2(dir[0]);
        let speed = self.velocity[0].hypot(self.velocity[1]);
        let mut heading = want;
        if speed > 0.15 && self.step as f64 > p.velocity_filter_steps {
            let err = wrap(want - self.velocity[1].atan2(self.velocity[0]));
            let lim = p.heading_limit_deg.to_radians();
            heading += (p.heading_gain * err).clamp(-lim, lim);
        }
        // Command in the torso frame.
        let rel = heading - yaw(obs);
        let ub = [rel.cos(), rel.sin()];
        let t = self.step as f64 * self.control_dt;
        let mut target = [0.0f64; 8];
        for leg in 0..4 {
            let phi = PI / 4.0 + leg as f64 * PI / 2.0;
            let tangent = [-phi.sin(), phi.cos()];
            let theta = 2.0 * PI * p.frequency * t + if leg % 2 == 1 { PI } else { 0.0 };
            let hip_lim = 30f64.to_radians();
            let hip = (p.hip_amplitude.to_radians() * (ub[0] * tangent[0] + ub[1] * tangent[1]))
                .clamp(-hip_lim, hip_lim)
                * theta.cos();
            let swing = (-theta.sin()).max(0.0);
            let ankle = (p.stance + (p.swing - p.stance) * swing).to_radians();
            let sign = if hinge_range(2 * leg + 1)[0] > 0.0 { 1.0 } else { -1.0 };
            target[2 * leg] = hip;
            target[2 * leg + 1] = sign * ankle;
        }
        for (a, &k) in action.iter_mut().zip(ACTUATOR_HINGE.iter()) {
            let q = obs[7 + k] as f64;
            let qd = obs[21 + k] as f64;
            *a = (p.kp * (target[k] - q) - p.kd * qd).clamp(-1.0, 1.0) as f32;
        }
        self.step += 1;
    }
}

/// Point-mass controller settings: action = clip(gain * (target - pos) - damping * vel).
#[derive(Clone, Debug, PartialEq)]
pub struct PointParams {
    pub gain: f64,
    pub damping: f64,
}

impl Default for PointParams {
    fn default() -> Self {
        PointParams { gain: 1.0, damping: 0.1 }
    }
}

enum Controller {
    Ant(AntTrot),
    Point(PointParams),
}

/// The scripted expert of one env: waypoints toward the current goal and a controller.
pub struct Expert {
    waypoints: Option<Waypoints>,
    maze: Arc<Maze>,
    controller: Controller,
}

impl Expert {
    pub fn new(spec: &EnvSpec) -> Expert {
        let controller = match spec.embodiment {
            Embodiment::Ant => Controller::Ant(AntTrot::new(TrotParams::default(), spec.ant.control_dt() as f64)),
            Embodiment::Point => Controller::Point(PointParams::default()),
        };
        Expert { waypoints: None, maze: spec.maze.clone(), controller }
    }

    /// Starts an episode toward `goal` (gait clock and filters restart).
    pub fn reset(&mut self, goal: [f64; 2]) {
        self.set_goal(goal);
        if let Controller::Ant(t) = &mut self.controller {
            t.reset();
        }
    }

    /// Changes the goal without restarting the gait (OGBench "navigate": a new goal on arrival).
    pub fn set_goal(&mut self, goal: [f64; 2]) {
        self.waypoints = Some(Waypoints::new(self.maze.clone(), goal));
    }

    /// The noise-free action toward the goal from `obs`.
    pub fn act(&mut self, obs: &[f32], action: &mut [f32]) {
        let wp = self.waypoints.as_ref().expect("Expert::reset before act");
        let pos = [obs[0] as f64, obs[1] as f64];
        let target = wp.target(pos);
        let dir = [target[0] - pos[0], target[1] - pos[1]];
        match &mut self.controller {
            Controller::Ant(trot) => {
                let d = if dir[0].hypot(dir[1]) < 1e-9 { [1.0, 0.0] } else { dir };
                trot.act(obs, d, action);
            }
            Controller::Point(p) => {
                for k in 0..2 {
                    action[k] = (p.gain * dir[k] - p.damping * obs[2 + k] as f64).clamp(-1.0, 1.0) as f32;
                }
            }
        }
    }
}
