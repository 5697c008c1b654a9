//! Minimal reproducer for the upstream report in BENCHMARKS.md ("What stays inside rapier"):
//! the cost of rapier3d 0.36's multibody mass-matrix update, which runs once per solver
//! substep, on a 14-DoF ant-shaped multibody with no contacts at all.
//!
//!     cargo bench --bench rapier_multibody            (or: taskset -c 0 cargo bench ...)
//!
//! It prints two things:
//! 1. microseconds per `PhysicsWorld::step` of one free-floating multibody (a root sphere with
//!    4 legs of 2 revolute links: 6 + 8 DoFs, no floor, no gravity, so no contact and no
//!    limit is active) at 1, 2, 3 and 4 solver iterations: the cost is linear in the
//!    iterations because `Multibody::update_mass_matrix` (two dynamically sized `quadform`s per
//!    link and two LU factorisations with fresh allocations) reruns at every substep;
//! 2. microseconds per call of the product that dominates it, `M += J^T I J` with a link's
//!    6 x 14 body Jacobian `J` and 6 x 6 spatial inertia `I`, as rapier computes it
//!    (`DMatrix::quadform`, a workspace allocated per call, all 14 columns) beside a version
//!    that uses the Jacobian's sparsity (a link moves only with its ancestors' DoFs: at most
//!    8 of 14 columns are non-zero here) and fixed-size 6-vectors; both give the same matrix.
//!
//! Depends only on rapier3d (and its re-exported nalgebra), nothing of qphil.

use std::hint::black_box;
use std::time::Instant;

use rapier3d::na::{DMatrix, SMatrix, SVector};
use rapier3d::prelude::*;

/// One world with a free-floating ant-shaped multibody.
fn ant_world(iterations: usize) -> PhysicsWorld {
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::ZERO;
    world.integration_parameters.dt = 0.02;
    world.integration_parameters.num_solver_iterations = iterations;
    let torso = world.insert_body(RigidBodyBuilder::dynamic().can_sleep(false));
    world.insert_collider(ColliderBuilder::ball(0.25).density(5.0), Some(torso));
    for (dx, dy) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
        let d = Vector::new(dx, dy, 0.0);
        let thigh = world.insert_body(RigidBodyBuilder::dynamic().translation(0.2 * d).can_sleep(false));
        world.insert_collider(
            ColliderBuilder::capsule_from_endpoints(Vector::ZERO, 0.2 * d, 0.08).density(5.0),
            Some(thigh),
        );
        let shin = world.insert_body(RigidBodyBuilder::dynamic().translation(0.4 * d).can_sleep(false));
        world.insert_collider(
            ColliderBuilder::capsule_from_endpoints(Vector::ZERO, 0.4 * d, 0.08).density(5.0),
            Some(shin),
        );
        let hip = RevoluteJointBuilder::new(Vector::Z).local_anchor1(0.2 * d).local_anchor2(Vector::ZERO);
        let ankle = RevoluteJointBuilder::new(Vector::new(-dy, dx, 0.0).normalize())
            .local_anchor1(0.2 * d)
            .local_anchor2(Vector::ZERO);
        world.multibody_joints.insert(torso, thigh, hip, true).expect("hip");
        world.multibody_joints.insert(thigh, shin, ankle, true).expect("ankle");
    }
    // Some motion, so that the velocity-dependent (gyroscopic, Coriolis) terms are not zero.
    world.bodies[torso].set_angvel(Vector::new(0.3, -0.2, 0.5), true);
    world
}

fn us_per_call(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..reps / 10 {
        f();
    }
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t0 = Instant::now();
        for _ in 0..reps {
            f();
        }
        best = best.min(t0.elapsed().as_secs_f64() * 1e6 / reps as f64);
    }
    best
}

/// `m += J^T I J` over the non-zero columns `cols` of `j` only, with fixed-size 6-vectors.
fn sparse_quadform(m: &mut DMatrix<f32>, inertia: &SMatrix<f32, 6, 6>, j: &DMatrix<f32>, cols: &[usize]) {
    let mut ij = [SVector::<f32, 6>::zeros(); 14];
    for (k, &c) in cols.iter().enumerate() {
        let jc = SVector::<f32, 6>::from_fn(|r, _| j[(r, c)]);
        ij[k] = inertia * jc;
    }
    for (a, &ca) in cols.iter().enumerate() {
        let ja = SVector::<f32, 6>::from_fn(|r, _| j[(r, ca)]);
        for (b, &cb) in cols.iter().enumerate().skip(a) {
            let v = ja.dot(&ij[b]);
            m[(ca, cb)] += v;
            if a != b {
                m[(cb, ca)] += v;
            }
        }
    }
}

fn main() {
    println!("rapier3d 0.36 multibody, 14 DoFs, no contacts: us per PhysicsWorld::step");
    for iterations in 1..=4 {
        let mut world = ant_world(iterations);
        let us = us_per_call(2000, || world.step());
        println!("  {iterations} solver iteration(s): {us:8.2} us");
    }

    // A shin's body Jacobian: the 6 root DoFs, its hip and its ankle (8 of 14 columns).
    let cols = [0, 1, 2, 3, 4, 5, 6, 7];
    let mut j = DMatrix::<f32>::zeros(6, 14);
    let mut x = 0.37f32;
    for &c in &cols {
        for r in 0..6 {
            x = (x * 7.13 + 0.31).fract();
            j[(r, c)] = x - 0.5;
        }
    }
    let mut inertia = SMatrix::<f32, 6, 6>::zeros();
    for k in 0..3 {
        inertia[(k, k)] = 0.1;
    }
    inertia
        .fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&SMatrix::<f32, 3, 3>::new(2e-3, 1e-4, 0.0, 1e-4, 2e-3, 0.0, 0.0, 0.0, 1e-3));
    let inertia_dyn = DMatrix::<f32>::from_fn(6, 6, |r, c| inertia[(r, c)]);
    let (mut dense, mut sparse) = (DMatrix::<f32>::zeros(14, 14), DMatrix::<f32>::zeros(14, 14));
    dense.quadform(1.0, &inertia_dyn, &j, 1.0);
    sparse_quadform(&mut sparse, &inertia, &j, &cols);
    let diff = (&dense - &sparse).abs().max();
    assert!(diff < 1e-6, "the two products differ by {diff}");
    let mut m = DMatrix::<f32>::zeros(14, 14);
    let t_dense = us_per_call(200_000, || black_box(&mut m).quadform(1.0, black_box(&inertia_dyn), black_box(&j), 1.0));
    let t_sparse =
        us_per_call(200_000, || sparse_quadform(black_box(&mut m), black_box(&inertia), black_box(&j), &cols));
    println!("M += J^T I J for one link (6 x 14 Jacobian, 8 non-zero columns), us per call:");
    println!("  nalgebra DMatrix::quadform (rapier's call):   {t_dense:.3}");
    println!(
        "  sparse columns, fixed-size 6-vectors:          {t_sparse:.3}  ({:.1}x faster, max difference {diff:.1e})",
        t_dense / t_sparse
    );
    println!("rapier calls it twice per link (the mass matrix and its gyroscopic variant), 9 links, once per substep.");
}
