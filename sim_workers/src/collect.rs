//! Offline dataset generation: the scripted expert with Gaussian action noise, in the styles
//! of D4RL (`diverse`, `play`) and OGBench (`navigate`, `stitch`).
//!
//! Episode `e` depends only on the seed and `e` (its own random stream), so the dataset is the
//! same, byte for byte, whatever the number of threads. Each episode starts at a random free
//! cell (centre + U(-1, 1) m per axis, then the env's reset noise) and records, per step, the
//! observation before the action, the noisy action (N(0, noise) added to the expert's, clipped
//! to [-1, 1]) and the goal the expert walks toward.
//!
//! - `diverse`: a random free goal cell per episode, kept after arrival (D4RL).
//! - `play`: as diverse, with goals from the maze's `g` cells (D4RL).
//! - `navigate`: random vertex-cell goals, a new one on each arrival (OGBench).
//! - `stitch`: short episodes toward a cell exactly 4 BFS steps away (OGBench).
//!
//! With `corner_visits` above 0 the expert also walks onto wall corners now and then, so the
//! data holds the states a policy gets into when it cuts a corner and hooks a leg on it, and
//! the walk off the corner (the expert's waypoints otherwise keep the torso a metre or more
//! from every wall): at each step, with probability `corner_visits / 1000`, it turns to a
//! point [`CORNER_INSET`] from a convex wall corner of its cell (a corner whose diagonal
//! cell is a wall and whose two side cells are free) for [`VISIT_STEPS`] steps, then
//! resumes toward its goal. Visits draw from their own stream, so `corner_visits = 0` gives
//! the datasets of before, byte for byte.
//!
//! An episode whose physics blows up is collected again from a fresh stream (counted in the
//! metadata as `physics_retries`).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::env::{Embodiment, Env, EnvSpec};
use crate::expert::Expert;
use crate::maze::{Cell, Maze};
use crate::task::{noisy_position, TaskSpec};
use qphil_data::dataset::Dataset;
use qphil_data::rng::{derive_seed, Rng};

/// Written into every dataset's metadata. 2: the ant's physics of 2026-12-16 (one solver
/// substep with two stabilization passes, a half-space floor, no CCD); 1 was three substeps.
pub const GENERATOR_VERSION: &str = "qphil-collect/2";
/// Retries of an episode whose physics blew up, before giving up.
const MAX_RETRIES: u64 = 10;
/// BFS distance of stitch goals, in cells.
const STITCH_DISTANCE: u32 = 4;
/// Steps of one corner visit (the walk to the corner and the push against it).
pub const VISIT_STEPS: usize = 100;
/// How far inside the cell, along each axis, a visit's target lies from the corner, m.
pub const CORNER_INSET: f64 = 0.15;
/// The stream of an episode's corner visits, apart from its other draws.
const VISIT_STREAM: u64 = 0x7761_6c6c;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    Diverse,
    Play,
    Navigate,
    Stitch,
}

impl Style {
    pub fn name(self) -> &'static str {
        match self {
            Style::Diverse => "diverse",
            Style::Play => "play",
            Style::Navigate => "navigate",
            Style::Stitch => "stitch",
        }
    }
    pub fn parse(s: &str) -> Option<Style> {
        [Style::Diverse, Style::Play, Style::Navigate, Style::Stitch].into_iter().find(|st| st.name() == s)
    }

    /// The benchmark-like size (episodes, steps per episode) on a maze. D4RL and OGBench:
    /// 999 x 1001 (1M transitions) for diverse, play and navigate on umaze, medium and large;
    /// OGBench's giant: 500 x 2001. qphil's choices: ultra as D4RL's mazes (TAP's ultra sets
    /// are 1M transitions), extreme as giant (its routes are longer still). Stitch: 5000 x 201
    /// everywhere (OGBench).
    pub fn default_size(self, maze: &str) -> (usize, usize) {
        match (self, maze) {
            (Style::Stitch, _) => (5000, 201),
            (_, "giant" | "extreme") => (500, 2001),
            _ => (999, 1001),
        }
    }
}

/// What to collect.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectConfig {
    pub style: Style,
    pub episodes: usize,
    pub steps: usize,
    /// Standard deviation of the Gaussian action noise.
    pub noise: f64,
    pub seed: u64,
    /// Expected excursions of the expert onto a convex wall corner per 1,000 steps (0: none).
    pub corner_visits: f64,
}

/// For each convex wall corner of `cell` (its diagonal cell a wall, its two side cells
/// free), the point [`CORNER_INSET`] inside the cell from it along each axis.
fn corner_points(maze: &Maze, (i, j): Cell) -> Vec<[f64; 2]> {
    let cell = |di: i64, dj: i64| ((i as i64 + di) as usize, (j as i64 + dj) as usize);
    let c = Maze::cell_center((i, j));
    let to_corner = crate::maze::CELL_SIZE / 2.0 - CORNER_INSET;
    // (row step, column step) toward each corner; a row is y, a column x.
    [(1, 1), (1, -1), (-1, 1), (-1, -1)]
        .into_iter()
        .filter(|&(di, dj)| maze.is_wall(cell(di, dj)) && maze.is_free(cell(di, 0)) && maze.is_free(cell(0, dj)))
        .map(|(di, dj)| [c[0] + dj as f64 * to_corner, c[1] + di as f64 * to_corner])
        .collect()
}

/// One episode's rows.
#[derive(Clone, Debug, Default)]
struct EpisodeData {
    obs: Vec<f32>,
    actions: Vec<f32>,
    goals: Vec<f32>,
    retries: u64,
}

/// Checks that `style` can run on `maze`.
pub fn check_style(style: Style, maze: &Maze) -> Result<(), String> {
    match style {
        Style::Play if maze.goal_cells().is_empty() => {
            Err(format!("maze `{}` has no goal cells 'g', which the play style draws goals from", maze.name()))
        }
        Style::Navigate if maze.vertex_cells().len() < 2 => {
            Err(format!("maze `{}` has fewer than 2 vertex cells for navigate goals", maze.name()))
        }
        Style::Stitch
            if !maze.free_cells().iter().any(|&c| maze.distances_from(c).contains(&Some(STITCH_DISTANCE))) =>
        {
            Err(format!(
                "maze `{}` has no two cells {STITCH_DISTANCE} BFS steps apart, which stitch needs",
                maze.name()
            ))
        }
        Style::Diverse if maze.free_cells().len() < 2 => {
            Err(format!("maze `{}` needs at least 2 free cells", maze.name()))
        }
        _ => Ok(()),
    }
}

/// A goal cell for `style` from `from` (None: this start has no valid goal, draw another).
fn goal_cell(style: Style, maze: &Maze, from: Cell, rng: &mut Rng) -> Option<Cell> {
    let pick = |cells: Vec<Cell>, rng: &mut Rng| -> Option<Cell> {
        let others: Vec<Cell> = cells.iter().copied().filter(|&c| c != from).collect();
        let pool = if others.is_empty() { cells } else { others };
        (!pool.is_empty()).then(|| pool[rng.below(pool.len())])
    };
    match style {
        Style::Diverse => pick(maze.free_cells(), rng),
        Style::Play => pick(maze.goal_cells().to_vec(), rng),
        Style::Navigate => pick(maze.vertex_cells(), rng),
        Style::Stitch => {
            let d = maze.distances_from(from);
            let at4: Vec<Cell> =
                maze.free_cells().into_iter().filter(|c| d[c.0 * maze.cols() + c.1] == Some(STITCH_DISTANCE)).collect();
            (!at4.is_empty()).then(|| at4[rng.below(at4.len())])
        }
    }
}

fn collect_episode(spec: &Arc<EnvSpec>, cfg: &CollectConfig, index: usize) -> EpisodeData {
    let (od, ad) = (spec.obs_dim(), spec.act_dim());
    let free = spec.maze.free_cells();
    let episode_seed = derive_seed(cfg.seed, index as u64);
    'attempt: for attempt in 0..=MAX_RETRIES {
        let mut rng = Rng::new(derive_seed(episode_seed, attempt));
        let (start_cell, goal) = loop {
            let s = free[rng.below(free.len())];
            if let Some(g) = goal_cell(cfg.style, &spec.maze, s, &mut rng) {
                break (s, g);
            }
        };
        let start = noisy_position(start_cell, &mut rng);
        let mut goal_xy = noisy_position(goal, &mut rng);
        let task = TaskSpec { task_id: index as u64, start, goal: goal_xy, seed: rng.next_u64(), group: 0, _pad: 0 };
        let mut env = Env::new(spec.clone());
        let mut expert = Expert::new(spec);
        let mut obs = vec![0.0f32; od];
        let mut action = vec![0.0f32; ad];
        env.reset(task, &mut obs);
        expert.reset(goal_xy);
        let mut visits = Rng::new(derive_seed(derive_seed(episode_seed, attempt), VISIT_STREAM));
        let mut visit_left = 0usize;
        let mut data = EpisodeData { retries: attempt, ..Default::default() };
        data.obs.reserve(cfg.steps * od);
        data.actions.reserve(cfg.steps * ad);
        data.goals.reserve(cfg.steps * 2);
        for _ in 0..cfg.steps {
            if cfg.corner_visits > 0.0 {
                if visit_left > 0 {
                    visit_left -= 1;
                    if visit_left == 0 {
                        expert.set_goal(goal_xy);
                    }
                } else if visits.uniform(0.0, 1.0) < cfg.corner_visits / 1000.0 {
                    let corners = spec.maze.cell_of(env.xy()).map(|c| corner_points(&spec.maze, c)).unwrap_or_default();
                    if !corners.is_empty() {
                        let p = corners[visits.below(corners.len())];
                        expert.set_goal(p);
                        visit_left = VISIT_STEPS;
                    }
                }
            }
            expert.act(&obs, &mut action);
            for a in action.iter_mut() {
                *a = (*a as f64 + cfg.noise * rng.normal()).clamp(-1.0, 1.0) as f32;
            }
            data.obs.extend_from_slice(&obs);
            data.actions.extend_from_slice(&action);
            data.goals.extend_from_slice(&[goal_xy[0] as f32, goal_xy[1] as f32]);
            let st = env.step(&action, &mut obs);
            if st.physics_error() {
                continue 'attempt;
            }
            if cfg.style == Style::Navigate && st.goal_distance as f64 <= spec.success_radius {
                let here = spec.maze.cell_of(env.xy()).unwrap_or(goal);
                let next = goal_cell(Style::Navigate, &spec.maze, here, &mut rng).expect("navigate has vertex cells");
                goal_xy = noisy_position(next, &mut rng);
                expert.set_goal(goal_xy);
                env.set_goal(goal_xy);
            }
        }
        return data;
    }
    panic!("episode {index}: the physics blew up in {} attempts in a row", MAX_RETRIES + 1);
}

/// Collects `cfg.episodes` episodes on `jobs` threads. `on_episode(done, total)` is called
/// after each episode (from worker threads).
pub fn collect(
    spec: &EnvSpec,
    cfg: &CollectConfig,
    jobs: usize,
    on_episode: &(dyn Fn(usize, usize) + Sync),
) -> Result<Dataset, String> {
    check_style(cfg.style, &spec.maze)?;
    if cfg.episodes == 0 || cfg.steps == 0 {
        return Err("episodes and steps must be at least 1".into());
    }
    if !(cfg.noise.is_finite() && cfg.noise >= 0.0) {
        return Err(format!("noise must be a finite number >= 0, got {}", cfg.noise));
    }
    if !(cfg.corner_visits.is_finite() && (0.0..=1000.0).contains(&cfg.corner_visits)) {
        return Err(format!(
            "corner visits must be a number of visits per 1,000 steps in [0, 1000], got {}",
            cfg.corner_visits
        ));
    }
    let mut spec = spec.clone();
    spec.end_on_success = false;
    spec.episode_limit = u32::try_from(cfg.steps).map_err(|_| "steps per episode too large")?;
    let spec = Arc::new(spec);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<EpisodeData>>> = (0..cfg.episodes).map(|_| Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            scope.spawn(|| loop {
                let e = next.fetch_add(1, Ordering::Relaxed);
                if e >= cfg.episodes {
                    return;
                }
                let data = collect_episode(&spec, cfg, e);
                *slots[e].lock().unwrap() = Some(data);
                on_episode(done.fetch_add(1, Ordering::Relaxed) + 1, cfg.episodes);
            });
        }
    });
    let (od, ad) = (spec.obs_dim(), spec.act_dim());
    let n = cfg.episodes * cfg.steps;
    let mut ds = Dataset {
        obs_dim: od,
        act_dim: ad,
        observations: Vec::with_capacity(n * od),
        actions: Vec::with_capacity(n * ad),
        terminals: Vec::with_capacity(n),
        goals: Vec::with_capacity(n * 2),
        qpos: None,
        qvel: None,
        metadata: serde_json::Value::Null,
    };
    let mut retries = 0;
    for slot in slots {
        let ep = slot.into_inner().unwrap().expect("every episode collected");
        retries += ep.retries;
        ds.observations.extend_from_slice(&ep.obs);
        ds.actions.extend_from_slice(&ep.actions);
        ds.goals.extend_from_slice(&ep.goals);
        ds.terminals.extend((0..cfg.steps).map(|t| if t + 1 == cfg.steps { 1.0 } else { 0.0 }));
    }
    if spec.embodiment == Embodiment::Ant {
        let rows = ds.observations.chunks_exact(od);
        ds.qpos = Some(rows.clone().flat_map(|r| r[..15].iter().copied()).collect());
        ds.qvel = Some(rows.flat_map(|r| r[15..29].iter().copied()).collect());
    }
    ds.metadata = serde_json::json!({
        "env": spec.name,
        "maze": spec.maze.name(),
        "maze_grid": spec.maze.to_text(),
        "embodiment": spec.embodiment.prefix(),
        "physics": spec.physics_name(),
        "timestep": spec.timestep(),
        "frame_skip": spec.frame_skip(),
        "solver_iterations": (spec.embodiment == Embodiment::Ant).then_some(spec.ant.solver_iterations),
        "pgs_iterations": (spec.embodiment == Embodiment::Ant).then_some(spec.ant.pgs_iterations),
        "stabilization_iterations": (spec.embodiment == Embodiment::Ant).then_some(spec.ant.stabilization_iterations),
        "style": cfg.style.name(),
        "episodes": cfg.episodes,
        "steps_per_episode": cfg.steps,
        "noise": cfg.noise,
        "seed": cfg.seed,
        "success_radius": spec.success_radius,
        "physics_retries": retries,
        "generator": GENERATOR_VERSION,
        "policy": "scripted expert (BFS waypoints)",
    });
    if cfg.corner_visits > 0.0 {
        ds.metadata["corner_visits"] = serde_json::json!(cfg.corner_visits);
        ds.metadata["corner_visit_steps"] = serde_json::json!(VISIT_STEPS);
    }
    Ok(ds)
}
