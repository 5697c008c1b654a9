//! The MuJoCo ant (D4RL / OGBench / Gymnasium `ant.xml`) rebuilt on rapier3d with
//! reduced-coordinate multibody joints, in a maze of static wall boxes.
//!
//! Model: a torso sphere (r 0.25) with four welded "aux" capsules, and four legs of a thigh
//! and a shin capsule (r 0.08), all of density 5 (0.9109 kg in total). Hips are hinges about
//! +Z (+-30 deg); ankles hinge about the axes of the reference with its ranges. Every hinge has
//! armature 1 and damping 1; the free root has none. The ant's colliders touch only the floor
//! and the walls. Torque motors act on the hinges in MuJoCo's actuator order.
//!
//! Observation (29): `[x, y, z, qw, qx, qy, qz, 8 hinge angles (qpos order), vx, vy, vz
//! (world), wx, wy, wz (torso frame), 8 hinge rates]`. The quaternion is put in the
//! canonical form qw >= 0 (MuJoCo does not; q and -q are the same rotation, and the sign flip
//! after a net turn of 360 deg confuses learned policies).

use rapier3d::prelude::*;

use crate::maze::{Maze, CELL_SIZE};
use qphil_data::rng::Rng;

pub const OBS_DIM: usize = 29;
pub const ACT_DIM: usize = 8;
/// Density of every geom (MuJoCo's ant default class).
pub const DENSITY: f32 = 5.0;
const TORSO_RADIUS: f32 = 0.25;
const LIMB_RADIUS: f32 = 0.08;
/// Torso height of MuJoCo's qpos0.
pub const TORSO_Z0: f32 = 0.75;
const HINGE_ARMATURE: f32 = 1.0;
const HINGE_DAMPING: f32 = 1.0;
const FRICTION: f32 = 1.0;
/// Wall boxes: 4 x 4 m in plan, 2 m tall, standing on the floor.
pub const WALL_HEIGHT: f32 = 2.0;

/// Limits past which the state counts as a physics blow-up.
const MAX_LINEAR_SPEED: f32 = 50.0; // m/s; the ant walks below 1
const MAX_ANGULAR_SPEED: f32 = 200.0; // rad/s, torso and hinges
const Z_BAND: (f32, f32) = (-0.5, 10.0); // torso height, m

/// The two physics settings the benchmarks use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Physics {
    /// D4RL and OGBench: timestep 0.02 s, frame_skip 5 (10 Hz control), 30 N m per joint.
    D4rl,
    /// Gymnasium / Gymnasium-Robotics: timestep 0.01 s, frame_skip 5 (20 Hz), 150 N m.
    Gymnasium,
}

impl Physics {
    pub fn name(self) -> &'static str {
        match self {
            Physics::D4rl => "d4rl",
            Physics::Gymnasium => "gymnasium",
        }
    }
    pub fn parse(s: &str) -> Option<Physics> {
        match s {
            "d4rl" => Some(Physics::D4rl),
            "gymnasium" => Some(Physics::Gymnasium),
            _ => None,
        }
    }
}

/// Physics settings of one ant world.
#[derive(Clone, Debug, PartialEq)]
pub struct AntConfig {
    pub physics: Physics,
    /// Physics timestep in seconds.
    pub timestep: f32,
    /// Physics steps per env step.
    pub frame_skip: u32,
    /// Torque at action 1, N m.
    pub max_torque: f32,
    /// rapier solver iterations (substeps) per physics step. rapier rebuilds the multibody
    /// mass matrix at every substep (MuJoCo once per physics step), so this sets the cost.
    /// Chosen by measurement, see BENCHMARKS.md ("Choosing the substeps"): 1 (with 2
    /// stabilization iterations) is about 2.2x as fast as 3 and holds joint limits as MuJoCo's
    /// soft limits do on the same random actions, with no launch or flip and the expert's
    /// success unchanged.
    pub solver_iterations: usize,
    /// rapier's internal PGS iterations per substep (`num_internal_pgs_iterations`).
    pub pgs_iterations: usize,
    /// rapier's stabilization iterations per substep (`num_internal_stabilization_iterations`):
    /// the position-correction passes. 2 (rapier's default is 1) took random-action flips at
    /// one substep from 41 of 2,000 episodes to none, for about 2% of the step's time.
    pub stabilization_iterations: usize,
    /// Merge wall cells into rectangles, one box each (fewer colliders; [`Maze::wall_rects`]).
    pub merge_walls: bool,
}

/// Default solver iterations (see [`AntConfig::solver_iterations`]).
pub const DEFAULT_SOLVER_ITERATIONS: usize = 1;
/// Default internal PGS iterations per substep (see [`AntConfig::pgs_iterations`]).
pub const DEFAULT_PGS_ITERATIONS: usize = 1;
/// Default stabilization iterations per substep (see [`AntConfig::stabilization_iterations`]).
pub const DEFAULT_STABILIZATION_ITERATIONS: usize = 2;

impl AntConfig {
    pub fn new(physics: Physics) -> AntConfig {
        let (timestep, frame_skip, max_torque) = match physics {
            Physics::D4rl => (0.02, 5, 30.0),
            Physics::Gymnasium => (0.01, 5, 150.0),
        };
        AntConfig {
            physics,
            timestep,
            frame_skip,
            max_torque,
            solver_iterations: DEFAULT_SOLVER_ITERATIONS,
            pgs_iterations: DEFAULT_PGS_ITERATIONS,
            stabilization_iterations: DEFAULT_STABILIZATION_ITERATIONS,
            merge_walls: true,
        }
    }
    /// Seconds per env step.
    pub fn control_dt(&self) -> f32 {
        self.timestep * self.frame_skip as f32
    }
}

/// One leg of the reference model.
struct Leg {
    /// Direction of the leg in the torso's xy plane (components +-1).
    dir: [f32; 2],
    /// Ankle hinge axis (unnormalised, as in ant.xml).
    ankle_axis: [f32; 3],
    /// Ankle range in degrees.
    ankle_range: [f32; 2],
}

/// Legs in qpos order: front left, front right, back, right back.
const LEGS: [Leg; 4] = [
    Leg { dir: [1.0, 1.0], ankle_axis: [-1.0, 1.0, 0.0], ankle_range: [30.0, 70.0] },
    Leg { dir: [-1.0, 1.0], ankle_axis: [1.0, 1.0, 0.0], ankle_range: [-70.0, -30.0] },
    Leg { dir: [-1.0, -1.0], ankle_axis: [-1.0, 1.0, 0.0], ankle_range: [-70.0, -30.0] },
    Leg { dir: [1.0, -1.0], ankle_axis: [1.0, 1.0, 0.0], ankle_range: [30.0, 70.0] },
];
const HIP_RANGE: [f32; 2] = [-30.0, 30.0];

/// Hinge names in qpos order.
pub const HINGE_NAMES: [&str; 8] = ["hip_1", "ankle_1", "hip_2", "ankle_2", "hip_3", "ankle_3", "hip_4", "ankle_4"];

/// Actuator k drives hinge `ACTUATOR_HINGE[k]` (qpos order). MuJoCo's actuator order is
/// `[hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3]`.
pub const ACTUATOR_HINGE: [usize; 8] = [6, 7, 0, 1, 2, 3, 4, 5];

/// Range of hinge `k` (qpos order) in radians.
pub fn hinge_range(k: usize) -> [f32; 2] {
    let deg = if k.is_multiple_of(2) { HIP_RANGE } else { LEGS[k / 2].ankle_range };
    [deg[0].to_radians(), deg[1].to_radians()]
}

/// The full simulator state of an ant, in MuJoCo's qpos / qvel layout.
#[derive(Clone, Debug, PartialEq)]
pub struct AntState {
    /// qpos: x, y, z, qw, qx, qy, qz, 8 hinge angles.
    pub qpos: [f32; 15],
    /// qvel: world linear velocity, torso-frame angular velocity, 8 hinge rates.
    pub qvel: [f32; 14],
}

impl AntState {
    /// Standing still at (x, y): MuJoCo's qpos0 there, except that the ankles sit at the
    /// limit nearest to zero (MuJoCo's qpos0 has them at 0, outside their range).
    pub fn rest(x: f32, y: f32) -> AntState {
        let mut qpos = [0.0; 15];
        qpos[0] = x;
        qpos[1] = y;
        qpos[2] = TORSO_Z0;
        qpos[3] = 1.0;
        for k in (1..8).step_by(2) {
            let r = hinge_range(k);
            qpos[7 + k] = if r[0] > 0.0 { r[0] } else { r[1] };
        }
        AntState { qpos, qvel: [0.0; 14] }
    }

    /// The noise-free centre of [`AntState::d4rl_reset`]: at rest, each ankle 0.1 rad inside
    /// its limit nearest to zero. The pose a goal observation shows (OGBench places the ant
    /// at the goal in its initial pose).
    pub fn reset_pose(x: f32, y: f32) -> AntState {
        let mut s = AntState::rest(x, y);
        for k in (1..8).step_by(2) {
            let r = hinge_range(k);
            s.qpos[7 + k] = if r[0] > 0.0 { r[0] + 0.1 } else { r[1] - 0.1 };
        }
        s
    }

    /// The D4RL / OGBench reset at (x, y): qpos0 + U(-0.1, 0.1) on every qpos entry (the
    /// quaternion renormalised) and 0.1 N(0, 1) on every qvel entry. Deviation from MuJoCo:
    /// each ankle starts 0.1 rad inside its limit nearest to zero, plus the same U(-0.1, 0.1)
    /// noise, so it is always within range (MuJoCo starts it at 0, outside [30, 70] deg).
    pub fn d4rl_reset(x: f32, y: f32, rng: &mut Rng) -> AntState {
        let mut s = AntState::reset_pose(x, y);
        for v in s.qpos.iter_mut() {
            *v += rng.uniform(-0.1, 0.1) as f32;
        }
        let n = s.qpos[3..7].iter().map(|q| q * q).sum::<f32>().sqrt();
        for q in s.qpos[3..7].iter_mut() {
            *q /= n;
        }
        for v in s.qvel.iter_mut() {
            *v = 0.1 * rng.normal() as f32;
        }
        s
    }
}

/// Why a state is not physical any more.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("physics blow-up: {0}")]
pub struct PhysicsBlowUp(pub String);

/// One ant in one rapier world with the maze walls.
pub struct Ant {
    world: PhysicsWorld,
    torso: RigidBodyHandle,
    /// Child body of each hinge (qpos order): thigh_1, shin_1, thigh_2, ...
    links: [RigidBodyHandle; 8],
    /// Parent body of each hinge.
    parents: [RigidBodyHandle; 8],
    /// Hinge axis in the parent's frame (unit).
    axes: [Vector; 8],
    multibody: MultibodyIndex,
    link_ids: [usize; 8],
    dofs: [usize; 8],
    max_torque: f32,
    frame_skip: u32,
}

/// Anchor of hinge `k` in its parent's frame: the end of the aux stub (hip) or of the thigh
/// (ankle), both 0.2 * (+-1, +-1, 0).
fn hinge_anchor(k: usize) -> Vector {
    let d = LEGS[k / 2].dir;
    0.2 * Vector::new(d[0], d[1], 0.0)
}

fn ant_groups() -> InteractionGroups {
    InteractionGroups::new(Group::GROUP_1, Group::GROUP_2, InteractionTestMode::And)
}

fn world_groups() -> InteractionGroups {
    InteractionGroups::new(Group::GROUP_2, Group::ALL, InteractionTestMode::And)
}

fn limb(from: Vector, to: Vector) -> ColliderBuilder {
    ColliderBuilder::capsule_from_endpoints(from, to, LIMB_RADIUS)
        .density(DENSITY)
        .friction(FRICTION)
        .collision_groups(ant_groups())
}

impl Ant {
    /// Builds a world with the maze and an ant in `state`.
    pub fn new(maze: &Maze, cfg: &AntConfig, state: &AntState) -> Ant {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = cfg.timestep;
        world.integration_parameters.num_solver_iterations = cfg.solver_iterations.max(1);
        world.integration_parameters.num_internal_pgs_iterations = cfg.pgs_iterations.max(1);
        world.integration_parameters.num_internal_stabilization_iterations = cfg.stabilization_iterations;
        // No continuous collision detection (MuJoCo has none either): the ant never moves fast
        // enough to tunnel through a 4 m wall in one 0.02 s step, and rapier's CCD pass cost
        // 3-5% of the step (BENCHMARKS.md).
        world.integration_parameters.max_ccd_substeps = 0;
        add_maze(&mut world, maze, cfg.merge_walls);

        let q = &state.qpos;
        let root_rot = Rotation::from_xyzw(q[4], q[5], q[6], q[3]).normalize();
        let root_pos = Vector::new(q[0], q[1], q[2]);
        let torso =
            world.insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(root_pos, root_rot)).can_sleep(false));
        world.insert_collider(
            ColliderBuilder::ball(TORSO_RADIUS).density(DENSITY).friction(FRICTION).collision_groups(ant_groups()),
            Some(torso),
        );

        let mut links = [torso; 8];
        let mut parents = [torso; 8];
        let mut axes = [Vector::Z; 8];
        for (l, leg) in LEGS.iter().enumerate() {
            let d = Vector::new(leg.dir[0], leg.dir[1], 0.0);
            // Aux stub welded to the torso.
            world.insert_collider(limb(Vector::ZERO, 0.2 * d), Some(torso));
            // Thigh, at the stub's end; shin at the thigh's end. Placed at rest; forward
            // kinematics puts them where the state says below.
            let thigh_pos = root_pos + root_rot * (0.2 * d);
            let thigh = world
                .insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(thigh_pos, root_rot)).can_sleep(false));
            world.insert_collider(limb(Vector::ZERO, 0.2 * d), Some(thigh));
            let shin_pos = thigh_pos + root_rot * (0.2 * d);
            let shin = world
                .insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(shin_pos, root_rot)).can_sleep(false));
            world.insert_collider(limb(Vector::ZERO, 0.4 * d), Some(shin));

            let hip_k = 2 * l;
            let ankle_k = 2 * l + 1;
            let ankle_axis = Vector::from_array(leg.ankle_axis).normalize();
            let hip = RevoluteJointBuilder::new(Vector::Z)
                .local_anchor1(hinge_anchor(hip_k))
                .local_anchor2(Vector::ZERO)
                .limits(hinge_range(hip_k));
            let ankle = RevoluteJointBuilder::new(ankle_axis)
                .local_anchor1(hinge_anchor(ankle_k))
                .local_anchor2(Vector::ZERO)
                .limits(hinge_range(ankle_k));
            world.multibody_joints.insert(torso, thigh, hip, true).expect("hip joint");
            world.multibody_joints.insert(thigh, shin, ankle, true).expect("ankle joint");
            links[hip_k] = thigh;
            parents[hip_k] = torso;
            axes[hip_k] = Vector::Z;
            links[ankle_k] = shin;
            parents[ankle_k] = thigh;
            axes[ankle_k] = ankle_axis;
        }

        let root_link = *world.multibody_joints.rigid_body_link(torso).expect("torso is in the multibody");
        let multibody = root_link.multibody;
        let mut link_ids = [0; 8];
        for k in 0..8 {
            let id = world.multibody_joints.rigid_body_link(links[k]).expect("link");
            assert_eq!(id.multibody, multibody, "the ant is one multibody");
            link_ids[k] = id.id;
        }

        let mut ant = Ant {
            world,
            torso,
            links,
            parents,
            axes,
            multibody,
            link_ids,
            dofs: [0; 8],
            max_torque: cfg.max_torque,
            frame_skip: cfg.frame_skip,
        };
        ant.set_state(state);
        ant
    }

    fn multibody(&self) -> &Multibody {
        self.world.multibody_joints.get_multibody(self.multibody).expect("ant multibody")
    }

    /// Puts the ant in `state` (pose, hinge angles and all velocities).
    fn set_state(&mut self, state: &AntState) {
        let q = &state.qpos;
        let v = &state.qvel;
        let root_rot = Rotation::from_xyzw(q[4], q[5], q[6], q[3]).normalize();
        let link_ids = self.link_ids;
        let PhysicsWorld { bodies, multibody_joints, .. } = &mut self.world;
        let mb = multibody_joints.get_multibody_mut(self.multibody).expect("ant multibody");
        let n = mb.ndofs();
        assert_eq!(n, 14, "the ant has 6 root + 8 hinge DoFs");
        let mut dofs = [0; 8];
        for k in 0..8 {
            dofs[k] = mb.link(link_ids[k]).expect("link").assembly_id();
        }
        // Generalized coordinates start at zero for the hinges: displace to the target angles.
        let mut disp = [0.0; 14];
        for k in 0..8 {
            disp[dofs[k]] = q[7 + k] - mb.link(link_ids[k]).unwrap().joint().coords()[3];
        }
        mb.apply_displacements(&disp);
        {
            let mut vel = mb.generalized_velocity_mut();
            vel[0] = v[0];
            vel[1] = v[1];
            vel[2] = v[2];
            // The free root's angular DoFs are in the world frame; qvel has them in the body frame.
            let w = root_rot * Vector::new(v[3], v[4], v[5]);
            vel[3] = w.x;
            vel[4] = w.y;
            vel[5] = w.z;
            for k in 0..8 {
                vel[dofs[k]] = v[14 - 8 + k];
            }
        }
        for d in 0..n {
            let is_hinge = dofs.contains(&d);
            mb.armature_mut()[d] = if is_hinge { HINGE_ARMATURE } else { 0.0 };
            mb.damping_mut()[d] = if is_hinge { HINGE_DAMPING } else { 0.0 };
        }
        mb.forward_kinematics(bodies, true);
        mb.update_rigid_bodies(bodies, true);
        self.dofs = dofs;
        // The rigid bodies' velocities are what the observation reads (rapier derives them from
        // the generalized velocities inside each step): set them to match the state now.
        let w_root = root_rot * Vector::new(v[3], v[4], v[5]);
        bodies[self.torso].set_linvel(Vector::new(v[0], v[1], v[2]), false);
        bodies[self.torso].set_angvel(w_root, false);
        for k in 0..8 {
            let (parent, child) = (self.parents[k], self.links[k]);
            let p = &bodies[parent];
            let axis = *p.rotation() * self.axes[k];
            let anchor = p.position() * hinge_anchor(k);
            let (pv, pw, pc) = (p.linvel(), p.angvel(), p.center_of_mass());
            let c = bodies[child].center_of_mass();
            let w_rel = v[6 + k] * axis;
            bodies[child].set_linvel(pv + pw.cross(c - pc) + w_rel.cross(c - anchor), false);
            bodies[child].set_angvel(pw + w_rel, false);
        }
    }

    /// Applies `action` (8 values in [-1, 1], MuJoCo actuator order; the caller has checked
    /// they are finite and clipped them) for one env step of `frame_skip` physics steps.
    pub fn step(&mut self, action: &[f32]) {
        let mut torque = [0.0f32; 8];
        for (a, &k) in action.iter().zip(ACTUATOR_HINGE.iter()) {
            torque[k] = a * self.max_torque;
        }
        for _ in 0..self.frame_skip {
            for &h in [self.torso].iter().chain(self.links.iter()) {
                self.world.bodies[h].reset_torques(false);
            }
            for k in 0..8 {
                let axis = *self.world.bodies[self.parents[k]].rotation() * self.axes[k];
                let t = torque[k] * axis;
                self.world.bodies[self.links[k]].add_torque(t, false);
                self.world.bodies[self.parents[k]].add_torque(-t, false);
            }
            self.world.step();
        }
    }

    /// Hinge angles in qpos order.
    pub fn hinge_angles(&self) -> [f32; 8] {
        let mb = self.multibody();
        std::array::from_fn(|k| mb.link(self.link_ids[k]).unwrap().joint().coords()[3])
    }

    /// Hinge rates in qpos order: the child's angular velocity relative to its parent, about
    /// the hinge axis.
    pub fn hinge_rates(&self) -> [f32; 8] {
        let b = &self.world.bodies;
        std::array::from_fn(|k| {
            let p = &b[self.parents[k]];
            let axis = *p.rotation() * self.axes[k];
            (b[self.links[k]].angvel() - p.angvel()).dot(axis)
        })
    }

    /// Torso position.
    pub fn torso_position(&self) -> [f32; 3] {
        self.world.bodies[self.torso].translation().to_array()
    }

    /// The full state in qpos / qvel layout (quaternion canonical, qw >= 0).
    pub fn state(&self) -> AntState {
        let mut obs = [0.0; OBS_DIM];
        self.observe(&mut obs);
        let mut qpos = [0.0; 15];
        let mut qvel = [0.0; 14];
        qpos.copy_from_slice(&obs[..15]);
        qvel.copy_from_slice(&obs[15..]);
        AntState { qpos, qvel }
    }

    /// Writes the 29-d observation into `out`.
    pub fn observe(&self, out: &mut [f32]) {
        let torso = &self.world.bodies[self.torso];
        let p = torso.translation();
        let r = *torso.rotation();
        let s = if r.w < 0.0 { -1.0 } else { 1.0 };
        let lin = torso.linvel();
        let ang = r.inverse() * torso.angvel();
        out[0] = p.x;
        out[1] = p.y;
        out[2] = p.z;
        out[3] = s * r.w;
        out[4] = s * r.x;
        out[5] = s * r.y;
        out[6] = s * r.z;
        out[7..15].copy_from_slice(&self.hinge_angles());
        out[15] = lin.x;
        out[16] = lin.y;
        out[17] = lin.z;
        out[18] = ang.x;
        out[19] = ang.y;
        out[20] = ang.z;
        out[21..29].copy_from_slice(&self.hinge_rates());
    }

    /// Checks the state is finite and plausible.
    pub fn check(&self) -> Result<(), PhysicsBlowUp> {
        let mut obs = [0.0; OBS_DIM];
        self.observe(&mut obs);
        check_observation(&obs)
    }

    /// Total mass of the ant's bodies.
    pub fn total_mass(&self) -> f32 {
        [self.torso].iter().chain(self.links.iter()).map(|&h| self.world.bodies[h].mass()).sum()
    }

    /// Degrees of freedom of the ant's multibody.
    pub fn ndofs(&self) -> usize {
        self.multibody().ndofs()
    }

    /// Positions of all ant bodies (torso then links), for tests and rendering.
    pub fn body_positions(&self) -> Vec<[f32; 3]> {
        [self.torso].iter().chain(self.links.iter()).map(|&h| self.world.bodies[h].translation().to_array()).collect()
    }

    /// Number of static colliders of the maze (floor included).
    pub fn static_colliders(&self) -> usize {
        self.world.colliders.iter().filter(|(_, c)| c.parent().is_none()).count()
    }
}

/// The floor and the wall boxes of `maze`.
fn add_maze(world: &mut PhysicsWorld, maze: &Maze, merge: bool) {
    // The floor is a half-space through z = 0, as MuJoCo's plane geom: capsule-plane contacts
    // cost less than capsule-box ones (about 10-15% of the env step, BENCHMARKS.md).
    world.insert_collider(
        ColliderBuilder::halfspace(rapier3d::na::Unit::new_unchecked(Vector::Z))
            .friction(FRICTION)
            .collision_groups(world_groups()),
        None,
    );
    // Each wall box covers a rectangle of cells, (first row, first column, last row, last
    // column): merged rectangles, or one cell each.
    let rects = if merge {
        maze.wall_rects()
    } else {
        (0..maze.rows())
            .flat_map(|i| (0..maze.cols()).map(move |j| (i, j)))
            .filter(|&c| maze.is_wall(c))
            .map(|(i, j)| (i, j, i, j))
            .collect()
    };
    let h = (CELL_SIZE / 2.0) as f32;
    for (i0, j0, i1, j1) in rects {
        let a = Maze::cell_center((i0, j0));
        let b = Maze::cell_center((i1, j1));
        let (x, y) = (((a[0] + b[0]) / 2.0) as f32, ((a[1] + b[1]) / 2.0) as f32);
        let (half_x, half_y) = (((b[0] - a[0]) / 2.0) as f32 + h, ((b[1] - a[1]) / 2.0) as f32 + h);
        world.insert_collider(
            ColliderBuilder::cuboid(half_x, half_y, WALL_HEIGHT / 2.0)
                .translation(Vector::new(x, y, WALL_HEIGHT / 2.0))
                .friction(FRICTION)
                .collision_groups(world_groups()),
            None,
        );
    }
}

/// The worst hinge's excursion past its range in a 29-d observation, radians (0 within limits).
pub fn limit_overshoot(obs: &[f32]) -> f32 {
    (0..8).fold(0.0f32, |worst, k| {
        let r = hinge_range(k);
        worst.max(r[0] - obs[7 + k]).max(obs[7 + k] - r[1])
    })
}

/// Whether the torso of a 29-d observation is upside down: its up axis, whose z is
/// 1 - 2 (qx^2 + qy^2), below the horizon.
pub fn is_flipped(obs: &[f32]) -> bool {
    1.0 - 2.0 * (obs[4] * obs[4] + obs[5] * obs[5]) < 0.0
}

/// Checks that a 29-d ant observation is finite and plausible (speeds, torso height).
pub fn check_observation(obs: &[f32]) -> Result<(), PhysicsBlowUp> {
    if let Some(i) = obs.iter().position(|v| !v.is_finite()) {
        return Err(PhysicsBlowUp(format!("observation entry {i} is {}", obs[i])));
    }
    let lin = (obs[15] * obs[15] + obs[16] * obs[16] + obs[17] * obs[17]).sqrt();
    if lin > MAX_LINEAR_SPEED {
        return Err(PhysicsBlowUp(format!("torso speed {lin:.1} m/s")));
    }
    if let Some(i) = obs[18..29].iter().position(|w| w.abs() > MAX_ANGULAR_SPEED) {
        return Err(PhysicsBlowUp(format!("angular rate {:.1} rad/s at observation entry {}", obs[18 + i], 18 + i)));
    }
    if obs[2] < Z_BAND.0 || obs[2] > Z_BAND.1 {
        return Err(PhysicsBlowUp(format!("torso height {:.2} m", obs[2])));
    }
    Ok(())
}
