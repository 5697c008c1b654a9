//! The point mass, env episode rules, batches and task samplers.

use std::sync::Arc;

use ipc_schemas::EnvStatus;
use qphil_data::rng::Rng;
use sim_workers::maze::Maze;
use sim_workers::point::{PointMass, RADIUS};
use sim_workers::{sample_tasks, Env, EnvBatch, EnvSpec, TaskSet, TaskSpec};

fn spec(name: &str) -> Arc<EnvSpec> {
    Arc::new(EnvSpec::parse(name, None, None).unwrap())
}

#[test]
fn point_mass_is_blocked_by_walls() {
    let maze = Maze::named("medium").unwrap();
    let mut rng = Rng::new(0);
    // From (1,1) push into the walls below, to the left and into the corner, then randomly.
    for action in [[0.0f32, -1.0], [-1.0, 0.0], [-1.0, -1.0], [1.0, -1.0]] {
        let mut p = PointMass::at(0.0, 0.0);
        for _ in 0..200 {
            p.step(&maze, &action);
            assert!(p.wall_clearance(&maze) >= RADIUS - 1e-9, "overlaps a wall at {:?}", p.position());
        }
        let [x, y] = p.position();
        if action[1] < 0.0 {
            assert!((y - (-2.0 + RADIUS)).abs() < 1e-6, "pressed against the wall below: y {y}");
            assert!(p.velocity()[1].abs() < 1e-9);
        }
        if action[0] < 0.0 {
            assert!((x - (-2.0 + RADIUS)).abs() < 1e-6, "pressed against the wall on the left: x {x}");
        }
    }
    let mut p = PointMass::at(0.0, 0.0);
    for _ in 0..20_000 {
        let a = [rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32];
        p.step(&maze, &a);
        assert!(p.wall_clearance(&maze) >= RADIUS - 1e-9, "overlaps a wall at {:?}", p.position());
        assert!(maze.is_free(maze.cell_of(p.position()).unwrap()));
    }
    // It moves: 1 s of full action along a free corridor covers more than 1 m.
    let mut p = PointMass::at(0.0, 0.0);
    for _ in 0..10 {
        p.step(&maze, &[1.0, 0.0]);
    }
    assert!(p.position()[0] > 1.0, "{:?}", p.position());
}

#[test]
fn success_ends_the_episode_within_half_a_metre() {
    let s = spec("pointmaze-medium");
    let mut env = Env::new(s.clone());
    let mut obs = [0.0f32; 4];
    let task = TaskSpec { task_id: 7, start: [0.0, 0.0], goal: [3.0, 0.0], seed: 1, group: 0, _pad: 0 };
    env.reset(task, &mut obs);
    let mut last = EnvStatus::default();
    for _ in 0..100 {
        last = env.step(&[1.0, 0.0], &mut obs);
        if last.is_done() {
            break;
        }
    }
    assert!(last.success() && !last.truncated(), "{last:?}");
    assert!(last.goal_distance <= 0.5 && last.goal_distance > 0.3, "{last:?}");
    assert_eq!(last.task_id, 7);
    assert!(last.steps > 10 && last.steps < 40, "{last:?}");
    // Idle afterwards.
    let st = env.step(&[1.0, 0.0], &mut obs);
    assert_eq!(st.flags, 0);
}

#[test]
fn truncation_at_the_episode_limit() {
    let s = spec("pointmaze-umaze");
    assert_eq!(s.episode_limit, 700);
    let mut env = Env::new(s.clone());
    let mut obs = [0.0f32; 4];
    env.reset(TaskSpec { task_id: 0, start: [0.0, 0.0], goal: [0.0, 8.0], seed: 1, group: 0, _pad: 0 }, &mut obs);
    let mut n = 0;
    loop {
        let st = env.step(&[0.0, -1.0], &mut obs);
        n += 1;
        assert!(!st.success());
        if st.is_done() {
            assert!(st.truncated());
            assert_eq!(st.steps, 700);
            break;
        }
    }
    assert_eq!(n, 700);
}

#[test]
fn batch_writes_in_place_and_checks_buffer_sizes() {
    let s = spec("pointmaze-large");
    let tasks = sample_tasks(&s.maze, TaskSet::Random { count: 3 }, 4).unwrap();
    let mut batch = EnvBatch::new(s.clone(), 3);
    let mut obs = vec![f32::NAN; 12];
    let mut st = vec![EnvStatus::default(); 3];
    for (i, t) in tasks.iter().enumerate() {
        batch.reset(i, *t, &mut obs).unwrap();
    }
    for (i, t) in tasks.iter().enumerate() {
        assert!((obs[4 * i] as f64 - t.start[0]).abs() <= 0.11 && (obs[4 * i + 1] as f64 - t.start[1]).abs() <= 0.11);
    }
    let actions = vec![0.5f32; 6];
    batch.step(&actions, &mut obs, &mut st).unwrap();
    assert!(st.iter().zip(&tasks).all(|(s, t)| s.task_id == t.task_id && s.steps == 1 && s.is_active()));
    let e = batch.step(&actions[..5], &mut obs, &mut st).unwrap_err();
    assert_eq!(e.to_string(), "action buffer has 5 values, expected 6 (3 envs x 2)");
    assert!(batch.step(&actions, &mut obs[..11], &mut st).is_err());
    assert!(batch.step(&actions, &mut obs, &mut st[..2]).is_err());
    // One env's NaN action ends only its own episode.
    let mut bad = actions.clone();
    bad[2] = f32::NAN;
    batch.step(&bad, &mut obs, &mut st).unwrap();
    assert!(st[1].action_error() && st[0].is_active() && st[2].is_active());
}

/// `EnvBatch::apply` (the stepping path of workers and of in-process evaluation) starts,
/// steps and idles each env as one `Env` driven by hand would.
#[test]
fn batch_commands_start_step_and_idle_like_single_envs() {
    use ipc_schemas::{command, EnvCommand};
    for name in ["pointmaze-medium", "antmaze-umaze"] {
        let s = spec(name);
        let (od, ad) = (s.obs_dim(), s.act_dim());
        let tasks = sample_tasks(&s.maze, TaskSet::Random { count: 2 }, 5).unwrap();
        let mut batch = EnvBatch::new(s.clone(), 2);
        let mut envs = [Env::new(s.clone()), Env::new(s.clone())];
        let (mut obs, mut statuses) = (vec![0.0f32; 2 * od], vec![EnvStatus::default(); 2]);
        let mut rng = Rng::new(1);
        let cmd = |kind, task| EnvCommand { kind, task, ..Default::default() };
        // Both start; then env 0 steps while env 1 idles for 3 steps, then both step.
        batch
            .apply(
                &[cmd(command::START, tasks[0]), cmd(command::START, tasks[1])],
                &vec![0.0; 2 * ad],
                &mut obs,
                &mut statuses,
            )
            .unwrap();
        let mut want = vec![0.0f32; od];
        for (i, env) in envs.iter_mut().enumerate() {
            env.reset(tasks[i], &mut want);
            assert_eq!(&obs[i * od..(i + 1) * od], &want[..], "{name}: start of env {i}");
            assert_eq!((statuses[i].task_id, statuses[i].steps, statuses[i].is_active()), (tasks[i].task_id, 0, true));
        }
        for t in 0..6 {
            let actions: Vec<f32> = (0..2 * ad).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            let idle = t < 3;
            let kinds = [command::STEP, if idle { command::IDLE } else { command::STEP }];
            batch
                .apply(&[cmd(kinds[0], tasks[0]), cmd(kinds[1], tasks[1])], &actions, &mut obs, &mut statuses)
                .unwrap();
            for (i, env) in envs.iter_mut().enumerate() {
                let st = if kinds[i] == command::STEP {
                    env.step(&actions[i * ad..(i + 1) * ad], &mut want)
                } else {
                    env.observe(&mut want);
                    EnvStatus { flags: 0, ..env.status() }
                };
                assert_eq!(&obs[i * od..(i + 1) * od], &want[..], "{name}: step {t}, env {i}");
                assert_eq!(statuses[i], st, "{name}: step {t}, env {i}");
            }
        }
        assert_eq!((statuses[0].steps, statuses[1].steps), (6, 3), "{name}: the idle env did not move");
        let short = batch.apply(&[cmd(command::IDLE, tasks[0])], &vec![0.0; 2 * ad], &mut obs, &mut statuses);
        assert!(short.unwrap_err().to_string().contains("command buffer has 1 values"));
    }
}

#[test]
fn task_samplers_are_deterministic_and_prefix_stable() {
    let maze = Maze::named("large").unwrap();
    let a = sample_tasks(&maze, TaskSet::Random { count: 1000 }, 9).unwrap();
    let b = sample_tasks(&maze, TaskSet::Random { count: 10 }, 9).unwrap();
    assert_eq!(&a[..10], &b[..]);
    assert_ne!(a, sample_tasks(&maze, TaskSet::Random { count: 1000 }, 10).unwrap());
    for t in &a {
        let (s, g) = (maze.cell_of(t.start).unwrap(), maze.cell_of(t.goal).unwrap());
        assert!(maze.is_free(s) && maze.is_free(g) && s != g);
        let c = Maze::cell_center(s);
        assert!((t.start[0] - c[0]).abs() <= 1.0 && (t.start[1] - c[1]).abs() <= 1.0);
    }
    // Every free cell shows up as a start over 1,000 pairs.
    let starts: std::collections::HashSet<_> = a.iter().map(|t| maze.cell_of(t.start).unwrap()).collect();
    assert_eq!(starts.len(), maze.free_cells().len());

    let og = sample_tasks(&Maze::named("medium").unwrap(), TaskSet::Ogbench { episodes: 2 }, 0).unwrap();
    assert_eq!(og.len(), 10);
    assert_eq!(og.iter().map(|t| t.group).collect::<Vec<_>>(), vec![1, 1, 2, 2, 3, 3, 4, 4, 5, 5]);
    let m = Maze::named("medium").unwrap();
    assert_eq!(m.cell_of(og[2].start), Some((6, 1)));
    assert_eq!(m.cell_of(og[2].goal), Some((1, 6)));
    let d4 = sample_tasks(&m, TaskSet::D4rl { episodes: 3 }, 0).unwrap();
    assert!(d4.iter().all(|t| t.start == [0.0, 0.0] && m.cell_of(t.goal) == Some((6, 6))));
    assert!(sample_tasks(&Maze::named("giant").unwrap(), TaskSet::D4rl { episodes: 1 }, 0).is_err());
    assert!(sample_tasks(&Maze::named("ultra").unwrap(), TaskSet::Ogbench { episodes: 1 }, 0).is_err());
}

#[test]
fn env_ids_parse_with_clear_errors() {
    let s = EnvSpec::parse("antmaze-large", None, Some(sim_workers::ant::Physics::Gymnasium)).unwrap();
    assert_eq!((s.obs_dim(), s.act_dim(), s.episode_limit), (29, 8, 1000));
    assert_eq!(s.physics_name(), "gymnasium");
    assert_eq!(EnvSpec::parse("pointmaze-giant", None, None).unwrap().obs_dim(), 4);
    let e = EnvSpec::parse("antmaze-huge", None, None).unwrap_err();
    assert!(e.contains("unknown maze `huge`") && e.contains("extreme"), "{e}");
    assert!(EnvSpec::parse("antmaze-custom", None, None).unwrap_err().contains("--maze-file"));
    assert!(EnvSpec::parse("walker-medium", None, None).is_err());
    assert!(EnvSpec::parse("pointmaze-medium", None, Some(sim_workers::ant::Physics::D4rl)).is_err());
    let dir = std::env::temp_dir().join(format!("qphil-env-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("mine.txt");
    std::fs::write(&f, "#######\n#r...g#\n#######\n").unwrap();
    let s = EnvSpec::parse("pointmaze-custom", Some(&f), None).unwrap();
    assert_eq!(s.name, "pointmaze-custom");
    assert_eq!(s.maze.d4rl_cells().unwrap(), ((1, 1), (1, 5)));
    std::fs::write(&f, "#######\n#r.#.g#\n#######\n").unwrap();
    let e = EnvSpec::parse("pointmaze-custom", Some(&f), None).unwrap_err();
    assert!(e.contains("connected components"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn expert_waypoints_handle_goals_off_the_free_cells() {
    use sim_workers::expert::Waypoints;
    let maze = Arc::new(Maze::named("umaze").unwrap());
    // Inside the wall cell (2, 1) between the start row and the goal row: walk to the
    // nearest free cell, here (1, 1) or (3, 1) at equal distance, whichever comes first.
    let w = Waypoints::new(maze.clone(), [0.0, 4.0]);
    assert!(w.cells_to_go([0.0, 0.0]).is_some());
    // Off the grid entirely.
    let w = Waypoints::new(maze, [100.0, -50.0]);
    let t = w.target([0.0, 0.0]);
    assert!(t[0].is_finite() && t[1].is_finite());
}
