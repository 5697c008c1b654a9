//! Fidelity tests of the rapier ant against the MuJoCo model's facts.

use qphil_data::rng::Rng;
use sim_workers::ant::{hinge_range, Ant, AntConfig, AntState, Physics, ACTUATOR_HINGE, OBS_DIM};
use sim_workers::expert::{AntTrot, TrotParams};
use sim_workers::maze::Maze;
use sim_workers::{sample_tasks, EnvBatch, EnvSpec, TaskSet};
use std::sync::Arc;

fn d4rl() -> AntConfig {
    AntConfig::new(Physics::D4rl)
}

/// Joint-limit overshoot bound under random actions, degrees: MuJoCo's own worst overshoot on
/// the same protocol plus a 1-degree margin. `benches/mujoco_limit_overshoot.py large 16 2500
/// SEED` (OGBench's D4RL ant, its soft limits: solref 0.02 at a 0.02 s timestep) measured
/// 7.11 and 7.74 degrees for seeds 1 and 2, and 7.62 over 500 episodes of 1,000 steps
/// (BENCHMARKS.md); qphil's rigid limits solved once per physics step land at 7.4-8.2.
const MAX_OVERSHOOT_DEG: f32 = 7.74 + 1.0;
/// The same for the 99th percentile of the per-step worst overshoot: MuJoCo 4.94-4.98.
const P99_OVERSHOOT_DEG: f32 = 4.98 + 0.5;

fn random_action(rng: &mut Rng) -> [f32; 8] {
    std::array::from_fn(|_| rng.uniform(-1.0, 1.0) as f32)
}

#[test]
fn mass_and_degrees_of_freedom() {
    let maze = Maze::named("medium").unwrap();
    let ant = Ant::new(&maze, &d4rl(), &AntState::rest(0.0, 0.0));
    assert!((ant.total_mass() - 0.9109).abs() < 0.001, "mass {}", ant.total_mass());
    assert_eq!(ant.ndofs(), 14);
}

#[test]
fn observation_reads_back_the_state_it_was_given() {
    let maze = Maze::named("medium").unwrap();
    let mut qpos = [0.0f32; 15];
    qpos[..3].copy_from_slice(&[4.0, 8.0, 0.8]);
    // A 90 deg yaw: (w, x, y, z) = (cos 45, 0, 0, sin 45).
    let h = std::f32::consts::FRAC_1_SQRT_2;
    qpos[3..7].copy_from_slice(&[h, 0.0, 0.0, h]);
    let hinges = [0.1, 0.6, -0.2, -0.7, 0.3, -0.9, -0.25, 1.0];
    qpos[7..].copy_from_slice(&hinges);
    let mut qvel = [0.0f32; 14];
    qvel[..3].copy_from_slice(&[0.3, -0.2, 0.1]);
    qvel[3..6].copy_from_slice(&[0.5, 0.0, -0.4]); // body frame
    for k in 0..8 {
        qvel[6 + k] = 0.1 * (k as f32 + 1.0) * if k % 2 == 0 { 1.0 } else { -1.0 };
    }
    let state = AntState { qpos, qvel };
    let ant = Ant::new(&maze, &d4rl(), &state);
    let mut obs = [0.0f32; OBS_DIM];
    ant.observe(&mut obs);
    for i in 0..15 {
        assert!((obs[i] - qpos[i]).abs() < 1e-5, "qpos[{i}]: {} vs {}", obs[i], qpos[i]);
    }
    for i in 0..14 {
        assert!((obs[15 + i] - qvel[i]).abs() < 1e-4, "qvel[{i}]: {} vs {}", obs[15 + i], qvel[i]);
    }
    // Where the bodies are: with the 90 deg yaw, leg 1's thigh (direction (+1, +1) in the
    // torso frame) starts at torso + R (0.2, 0.2, 0) = torso + (-0.2, 0.2, 0).
    let thigh1 = ant.body_positions()[1];
    assert!(
        (thigh1[0] - 3.8).abs() < 1e-5 && (thigh1[1] - 8.2).abs() < 1e-5 && (thigh1[2] - 0.8).abs() < 1e-5,
        "{thigh1:?}"
    );
}

#[test]
fn quaternion_is_canonical() {
    let maze = Maze::named("medium").unwrap();
    let mut s = AntState::rest(0.0, 0.0);
    // A 20 deg yaw written as -q (w < 0) must read back as q (w >= 0), the same rotation.
    let half = 20f32.to_radians() / 2.0;
    s.qpos[3..7].copy_from_slice(&[-half.cos(), 0.0, 0.0, -half.sin()]);
    let ant = Ant::new(&maze, &d4rl(), &s);
    let mut obs = [0.0f32; OBS_DIM];
    ant.observe(&mut obs);
    assert!(obs[3] >= 0.0);
    assert!((obs[3] - half.cos().abs()).abs() < 1e-5 && (obs[6] - half.sin()).abs() < 1e-5, "{:?}", &obs[3..7]);
}

#[test]
fn positive_torque_increases_each_hinge_angle() {
    let maze = Maze::named("medium").unwrap();
    for k in 0..8 {
        // Start the hinge mid-range so that both directions are free.
        let r = hinge_range(k);
        let mut s = AntState::rest(0.0, 0.0);
        s.qpos[7 + k] = 0.5 * (r[0] + r[1]);
        let mut ant = Ant::new(&maze, &d4rl(), &s);
        let before = ant.hinge_angles()[k];
        let actuator = ACTUATOR_HINGE.iter().position(|&h| h == k).unwrap();
        let mut a = [0.0f32; 8];
        a[actuator] = 0.5;
        ant.step(&a);
        let after = ant.hinge_angles()[k];
        assert!(after > before + 0.01, "hinge {k}: {before} -> {after}");
    }
}

#[test]
fn random_actions_keep_limits_never_flip_and_stay_in_height_band() {
    let maze = Maze::named("large").unwrap();
    for seed in 0..3u64 {
        let mut rng = Rng::new(seed);
        let mut ant = Ant::new(&maze, &d4rl(), &AntState::d4rl_reset(0.0, 0.0, &mut rng));
        let (mut zmin, mut zmax, mut overshoot) = (f32::MAX, f32::MIN, 0.0f32);
        let mut obs = [0.0f32; OBS_DIM];
        for step in 0..10_000 {
            ant.step(&random_action(&mut rng));
            ant.check().unwrap_or_else(|e| panic!("seed {seed} step {step}: {e}"));
            ant.observe(&mut obs);
            // Up-vector z of the torso: 1 - 2 (qx^2 + qy^2). Flipped means below 0.
            let up_z = 1.0 - 2.0 * (obs[4] * obs[4] + obs[5] * obs[5]);
            assert!(up_z > 0.0, "seed {seed} step {step}: flipped (up_z {up_z})");
            if step > 20 {
                zmin = zmin.min(obs[2]);
                zmax = zmax.max(obs[2]);
            }
            for k in 0..8 {
                let r = hinge_range(k);
                overshoot = overshoot.max(r[0] - obs[7 + k]).max(obs[7 + k] - r[1]);
            }
        }
        assert!(zmin > 0.25 && zmax < 1.0, "seed {seed}: torso z in [{zmin}, {zmax}]");
        assert!(
            overshoot.to_degrees() < MAX_OVERSHOOT_DEG,
            "seed {seed}: joint limit overshoot {} deg",
            overshoot.to_degrees()
        );
    }
}

#[test]
fn ant_driven_into_a_wall_never_enters_the_wall_cell() {
    // medium: cell (1, 1) has a wall at (0, 1) below it (y = -4) and (1, 0) to its left.
    let maze = Maze::named("medium").unwrap();
    let spec = Arc::new(EnvSpec::parse("antmaze-medium", None, None).unwrap());
    let mut env = sim_workers::Env::new(spec);
    let mut obs = vec![0.0f32; OBS_DIM];
    let task = sample_tasks(&maze, TaskSet::D4rl { episodes: 1 }, 0).unwrap()[0];
    env.reset(task, &mut obs);
    // The expert's trot (the reference's, section 5), driven toward -y, then toward -x.
    let mut trot = AntTrot::new(TrotParams::default(), 0.1);
    for (dir, steps) in [([0.0f64, -1.0f64], 300), ([-1.0, 0.0], 300)] {
        for _ in 0..steps {
            let mut action = [0.0f32; 8];
            trot.act(&obs, dir, &mut action);
            let st = env.step(&action, &mut obs);
            assert!(!st.physics_error());
            let ant = env.ant().unwrap();
            for p in ant.body_positions() {
                let cell = maze.cell_of([p[0] as f64, p[1] as f64]).unwrap();
                assert!(maze.is_free(cell), "a body entered wall cell {cell:?} at {p:?}");
            }
        }
        // It did push: the torso ended against the wall it was driven into (the wall face is
        // at -2 m; the legs keep the torso about 1 m off it).
        let xy = env.xy();
        let along = if dir[0] != 0.0 { xy[0] } else { xy[1] };
        assert!(along < -0.9, "driven along {dir:?}, torso at {xy:?}");
    }
}

#[test]
fn same_seed_and_actions_give_bitwise_identical_trajectories() {
    let run = || {
        let spec = Arc::new(EnvSpec::parse("antmaze-umaze", None, None).unwrap());
        let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: 2 }, 11).unwrap();
        let mut batch = EnvBatch::new(spec, 2);
        let mut obs = vec![0.0f32; 2 * OBS_DIM];
        let mut status = vec![Default::default(); 2];
        for (i, t) in tasks.into_iter().enumerate() {
            batch.reset(i, t, &mut obs).unwrap();
        }
        let mut rng = Rng::new(5);
        let mut trace = Vec::new();
        for _ in 0..200 {
            let a: Vec<f32> = (0..16).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            batch.step(&a, &mut obs, &mut status).unwrap();
            trace.extend(obs.iter().map(|v| v.to_bits()));
        }
        trace
    };
    assert_eq!(run(), run());
}

#[test]
fn nan_action_ends_the_episode_and_never_reaches_the_physics() {
    let spec = Arc::new(EnvSpec::parse("antmaze-medium", None, None).unwrap());
    let task = sample_tasks(&spec.maze, TaskSet::D4rl { episodes: 1 }, 0).unwrap()[0];
    let mut env = sim_workers::Env::new(spec);
    let mut obs = vec![0.0f32; OBS_DIM];
    env.reset(task, &mut obs);
    let before = env.ant().unwrap().state();
    let mut a = [0.1f32; 8];
    a[3] = f32::NAN;
    let st = env.step(&a, &mut obs);
    assert!(st.action_error() && st.is_done() && !st.is_active());
    assert_eq!(env.ant().unwrap().state(), before, "the state moved");
    a[3] = f32::INFINITY;
    // The env is idle now: further steps do nothing and report no flags.
    let st = env.step(&a, &mut obs);
    assert_eq!(st.flags, 0);
    assert_eq!(env.ant().unwrap().state(), before);
}

#[test]
fn absurd_state_is_a_physics_blow_up() {
    let maze = Maze::named("medium").unwrap();
    let mut s = AntState::rest(0.0, 0.0);
    s.qvel[0] = 1e4;
    assert!(Ant::new(&maze, &d4rl(), &s).check().is_err());
    let mut s = AntState::rest(0.0, 0.0);
    s.qpos[2] = f32::NAN;
    s.qpos[2] = 0.75;
    s.qvel[7] = f32::NAN;
    assert!(Ant::new(&maze, &d4rl(), &s).check().is_err());
    assert!(Ant::new(&maze, &d4rl(), &AntState::rest(0.0, 0.0)).check().is_ok());
}

#[test]
fn gymnasium_variant_has_its_timestep_and_torque() {
    let c = AntConfig::new(Physics::Gymnasium);
    assert_eq!((c.timestep, c.frame_skip, c.max_torque), (0.01, 5, 150.0));
    let d = d4rl();
    assert_eq!((d.timestep, d.frame_skip, d.max_torque), (0.02, 5, 30.0));
}

#[test]
fn d4rl_reset_noise_keeps_ankles_in_range() {
    let mut rng = Rng::new(42);
    for _ in 0..1000 {
        let s = AntState::d4rl_reset(0.0, 0.0, &mut rng);
        for k in 0..8 {
            let r = hinge_range(k);
            if k % 2 == 1 {
                assert!(s.qpos[7 + k] >= r[0] && s.qpos[7 + k] <= r[1], "ankle {k} at {}", s.qpos[7 + k]);
            }
        }
        assert!((s.qpos[0]).abs() <= 0.1 && (s.qpos[2] - 0.75).abs() <= 0.1);
        let n: f32 = s.qpos[3..7].iter().map(|q| q * q).sum();
        assert!((n - 1.0).abs() < 1e-5);
    }
}

#[test]
fn a_physics_blow_up_ends_only_that_episode_and_resets_the_env() {
    // An absurd torque (1e4 N m, 333x the ant's) on env 0 only; env 1 gets zero action. (Far
    // larger torques, 1e7 N m at one substep or 1e5 at three, leave rapier's multibody frozen
    // with zero velocities instead of blowing up; the ant's own torques never come near.)
    let mut spec = EnvSpec::parse("antmaze-medium", None, None).unwrap();
    spec.ant.max_torque = 1e4;
    let spec = Arc::new(spec);
    let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: 2 }, 3).unwrap();
    let mut batch = EnvBatch::new(spec, 2);
    let mut obs = vec![0.0f32; 2 * OBS_DIM];
    let mut status = vec![Default::default(); 2];
    for (i, t) in tasks.iter().enumerate() {
        batch.reset(i, *t, &mut obs).unwrap();
    }
    let mut actions = [0.0f32; 16];
    actions[..8].copy_from_slice(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0]);
    let mut hit = None;
    for step in 0..50 {
        batch.step(&actions, &mut obs, &mut status).unwrap();
        if status[0].physics_error() {
            hit = Some(step);
            break;
        }
        assert!(!status[0].is_done());
    }
    assert!(hit.is_some(), "no blow-up flagged");
    assert!(status[0].is_done() && !status[0].is_active());
    assert!(status[1].is_active() && !status[1].is_done(), "{:?}", status[1]);
    // Env 0 was rebuilt at its task's start, with a finite observation.
    assert!(obs[..OBS_DIM].iter().all(|v| v.is_finite()));
    let s = tasks[0].start;
    assert!((obs[0] as f64 - s[0]).abs() <= 0.11 && (obs[1] as f64 - s[1]).abs() <= 0.11);
    assert!(batch.env(0).ant().unwrap().check().is_ok());
}

/// Random actions from random starts all over the maze (near walls too), through the path
/// `qphil bench sim antmaze-large --envs 16 --steps 2500 --seed 2` runs: no flip, no launch,
/// and joint limits held as MuJoCo holds them on the same protocol. With 2 substeps and one
/// PGS iteration each this very run launched an ant to z 1.08 and flipped it (1220 flipped
/// steps); the default holds. (MuJoCo flips too under random actions: 328 steps of seed 2 at
/// 0.1 m start noise; the long sweep of BENCHMARKS.md compares the rates.)
#[test]
fn random_actions_from_random_starts_never_flip_or_launch() {
    let spec = Arc::new(EnvSpec::parse("antmaze-large", None, None).unwrap());
    let r = qphil::bench::sim(spec, 16, 2500, 2).unwrap();
    assert_eq!(r.physics_errors, 0);
    assert_eq!(r.flipped_steps, Some(0), "{r:?}");
    let [lo, hi] = r.torso_z_band.unwrap();
    assert!(lo > 0.25 && hi < 0.95, "torso z in [{lo}, {hi}]");
    assert!(r.max_limit_overshoot_deg.unwrap() < MAX_OVERSHOOT_DEG, "{r:?}");
    assert!(r.overshoot_p99_deg.unwrap() < P99_OVERSHOOT_DEG, "{r:?}");
}

#[test]
fn an_episode_depends_only_on_its_task_not_on_the_slot_history() {
    // The same task in an env slot after different predecessor episodes (none, one random
    // episode, one cut short by a NaN action) gives the same bits.
    let spec = Arc::new(EnvSpec::parse("antmaze-medium", None, None).unwrap());
    let tasks = sample_tasks(&spec.maze, TaskSet::Random { count: 3 }, 21).unwrap();
    let actions: Vec<[f32; 8]> = {
        let mut rng = Rng::new(9);
        (0..150).map(|_| random_action(&mut rng)).collect()
    };
    type History<'a> = &'a dyn Fn(&mut EnvBatch, &mut [f32], &mut [ipc_schemas::EnvStatus]);
    let run = |history: History| {
        let mut batch = EnvBatch::new(spec.clone(), 1);
        let mut obs = vec![0.0f32; OBS_DIM];
        let mut status = vec![Default::default(); 1];
        history(&mut batch, &mut obs, &mut status);
        batch.reset(0, tasks[0], &mut obs).unwrap();
        let mut trace: Vec<u32> = obs.iter().map(|v| v.to_bits()).collect();
        for a in &actions {
            batch.step(a, &mut obs, &mut status).unwrap();
            trace.extend(obs.iter().map(|v| v.to_bits()));
        }
        trace
    };
    let fresh = run(&|_, _, _| {});
    let after_random = run(&|batch, obs, status| {
        batch.reset(0, tasks[1], obs).unwrap();
        let mut rng = Rng::new(3);
        for _ in 0..300 {
            batch.step(&random_action(&mut rng), obs, status).unwrap();
        }
    });
    let after_nan = run(&|batch, obs, status| {
        batch.reset(0, tasks[2], obs).unwrap();
        batch.step(&[0.5; 8], obs, status).unwrap();
        batch.step(&[f32::NAN; 8], obs, status).unwrap();
    });
    assert_eq!(fresh, after_random, "a random predecessor episode changed the task's trajectory");
    assert_eq!(fresh, after_nan, "an errored predecessor episode changed the task's trajectory");
}

#[test]
fn stability_sweep_is_the_same_for_any_thread_count() {
    use qphil::bench::stability::{stability, Policy};
    let spec = || EnvSpec::parse("antmaze-umaze", None, None).unwrap();
    for policy in [Policy::Random, Policy::Expert] {
        let a = stability(spec(), policy, 5, 3, 1).unwrap();
        let b = stability(spec(), policy, 5, 3, 2).unwrap();
        let key = |r: &qphil::bench::stability::Stability| {
            let mut v = serde_json::to_value(r).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        };
        assert_eq!(key(&a), key(&b), "{policy:?}");
        assert_eq!(a.physics_errors, 0);
        if policy == Policy::Expert {
            assert_eq!(a.success_rate, Some(1.0), "{a:?}");
            assert!(a.env_steps < 5 * 700, "the expert's episodes end on success: {a:?}");
        } else {
            assert_eq!(a.env_steps, 5 * 700, "random episodes run to umaze's limit: {a:?}");
            assert!(a.mean_planar_speed > 0.05, "{a:?}");
        }
    }
    assert!(stability(EnvSpec::parse("pointmaze-umaze", None, None).unwrap(), Policy::Random, 1, 0, 1).is_err());
}
