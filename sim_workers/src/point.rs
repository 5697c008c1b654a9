//! The point-mass embodiment: a disc that slides on the maze floor, blocked by the walls.
//! It is the fast embodiment for planning experiments and CI-scale learning tests.
//!
//! Conventions (qphil's own; OGBench's pointmaze shares the maze grid, the 4 m cells and the
//! 2-d action in [-1, 1]):
//! - observation `[x, y, vx, vy]`, action `[ax, ay]` in [-1, 1] (clipped);
//! - 10 Hz control: one env step is 0.1 s, integrated in 5 substeps of 0.02 s;
//! - the action is a commanded velocity `MAX_SPEED * a` that the velocity tracks with time
//!   constant `TAU` (a first-order lag: the point has inertia, so velocity is part of its state);
//! - the disc has radius `RADIUS`; it never overlaps a wall box: on contact the position is
//!   projected out and the velocity component into the wall is removed (no bounce, no friction);
//! - success radius 0.5 m, as for the ant.

use crate::maze::{Maze, CELL_SIZE};
use qphil_data::rng::Rng;

pub const OBS_DIM: usize = 4;
pub const ACT_DIM: usize = 2;
/// Speed at |a| = 1 per axis, m/s.
pub const MAX_SPEED: f64 = 1.5;
/// Velocity time constant, s.
pub const TAU: f64 = 0.2;
/// Disc radius, m.
pub const RADIUS: f64 = 0.3;
/// Seconds per env step.
pub const CONTROL_DT: f64 = 0.1;
/// Substeps per env step.
pub const SUBSTEPS: u32 = 5;
/// Reset noise: U(-0.1, 0.1) on position, 0.1 N(0, 1) on velocity, as the ant.
const RESET_POS_NOISE: f64 = 0.1;
const RESET_VEL_NOISE: f64 = 0.1;

/// One point mass in one maze. State in f64, observation written as f32.
#[derive(Clone, Debug)]
pub struct PointMass {
    pos: [f64; 2],
    vel: [f64; 2],
}

impl PointMass {
    /// A point at (x, y), at rest.
    pub fn at(x: f64, y: f64) -> PointMass {
        PointMass { pos: [x, y], vel: [0.0; 2] }
    }

    /// The reset at (x, y) with the ant's D4RL-style noise; the position is then pushed out
    /// of any wall it overlaps.
    pub fn reset(maze: &Maze, x: f64, y: f64, rng: &mut Rng) -> PointMass {
        let mut p = PointMass::at(
            x + rng.uniform(-RESET_POS_NOISE, RESET_POS_NOISE),
            y + rng.uniform(-RESET_POS_NOISE, RESET_POS_NOISE),
        );
        p.vel = [RESET_VEL_NOISE * rng.normal(), RESET_VEL_NOISE * rng.normal()];
        p.resolve_walls(maze);
        p
    }

    pub fn position(&self) -> [f64; 2] {
        self.pos
    }
    pub fn velocity(&self) -> [f64; 2] {
        self.vel
    }

    /// One env step with a finite, clipped action.
    pub fn step(&mut self, maze: &Maze, action: &[f32]) {
        let h = CONTROL_DT / SUBSTEPS as f64;
        let k = 1.0 - (-h / TAU).exp();
        for _ in 0..SUBSTEPS {
            for d in 0..2 {
                let target = MAX_SPEED * action[d] as f64;
                self.vel[d] += k * (target - self.vel[d]);
                self.pos[d] += h * self.vel[d];
            }
            self.resolve_walls(maze);
        }
    }

    /// Projects the disc out of every wall box it overlaps (the 3 x 3 cells around it, twice
    /// so corners settle) and removes the velocity into the wall.
    fn resolve_walls(&mut self, maze: &Maze) {
        for _ in 0..2 {
            let Some((ci, cj)) = maze.cell_of(self.pos) else { return };
            for i in ci.saturating_sub(1)..=ci + 1 {
                for j in cj.saturating_sub(1)..=cj + 1 {
                    if i >= maze.rows() || j >= maze.cols() || !maze.is_wall((i, j)) {
                        continue;
                    }
                    let c = Maze::cell_center((i, j));
                    let h = CELL_SIZE / 2.0;
                    let closest = [self.pos[0].clamp(c[0] - h, c[0] + h), self.pos[1].clamp(c[1] - h, c[1] + h)];
                    let d = [self.pos[0] - closest[0], self.pos[1] - closest[1]];
                    let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
                    if dist >= RADIUS {
                        continue;
                    }
                    let (normal, push) = if dist > 1e-12 {
                        ([d[0] / dist, d[1] / dist], RADIUS - dist)
                    } else {
                        // Centre inside the box: leave along the axis of least penetration.
                        let off = [self.pos[0] - c[0], self.pos[1] - c[1]];
                        let pen = [h - off[0].abs(), h - off[1].abs()];
                        if pen[0] < pen[1] {
                            ([off[0].signum(), 0.0], pen[0] + RADIUS)
                        } else {
                            ([0.0, off[1].signum()], pen[1] + RADIUS)
                        }
                    };
                    self.pos[0] += normal[0] * push;
                    self.pos[1] += normal[1] * push;
                    let vn = self.vel[0] * normal[0] + self.vel[1] * normal[1];
                    if vn < 0.0 {
                        self.vel[0] -= vn * normal[0];
                        self.vel[1] -= vn * normal[1];
                    }
                }
            }
        }
    }

    pub fn observe(&self, out: &mut [f32]) {
        out[0] = self.pos[0] as f32;
        out[1] = self.pos[1] as f32;
        out[2] = self.vel[0] as f32;
        out[3] = self.vel[1] as f32;
    }

    /// Distance from the disc's centre to the nearest wall box (negative inside one).
    pub fn wall_clearance(&self, maze: &Maze) -> f64 {
        maze.wall_clearance(self.pos)
    }
}
