//! Task **cube-pick**, after the paper's: a cube lies anywhere on the dark
//! workspace plate, the gripper starts at a random pose, and the episode
//! succeeds when the fingertips rise above a height threshold while partly
//! closed on the lifted cube.
//!
//! Action (5-D, each in [-1, 1]): end-effector velocity x, y, z, yaw rate,
//! and finger opening velocity (+ opens). Held for one 10 Hz tick, integrated
//! over the physics substeps. Proprio: fingertip centre x, y, z (metres),
//! yaw (radians), finger opening (metres).
//!
//! The gripper is kinematic (a position-controlled arm); the cube is a
//! dynamic rapier body. Closing stops once a finger presses into the cube by
//! [`SQUEEZE`], as a force-limited gripper stalls on contact; friction on the
//! squeezed faces holds the cube.

use std::collections::BTreeMap;
use std::f32::consts::{FRAC_PI_2, FRAC_PI_4};

use expo_core::{
    Action, ActionSpec, Env, EnvError, Image, Observation, ObservationSpec, Transition,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::parry::query;
use rapier3d::parry::shape::Cuboid;
use rapier3d::prelude::*;

use crate::config::{ConfigError, CubePickConfig, SideCamera};
use crate::expert::{CubePickExpert, Phase};
use crate::render::{self, BoxPrim, Camera, Scene, Table};
use crate::task::{ExpertPlan, ScriptedTask};

/// Half extents of the palm (x: finger width direction, y: closing direction).
pub const PALM_HALF: Vec3 = Vec3::new(0.02, 0.055, 0.015);
/// Half extents of one finger.
pub const FINGER_HALF: Vec3 = Vec3::new(0.01, 0.005, 0.025);
/// Finger length: from the fingertips (the tool centre point) to the palm.
pub const FINGER_LEN: f32 = 2.0 * FINGER_HALF.z;
/// How far a closing finger may press into the cube before it stalls.
pub const SQUEEZE: f32 = 0.003;
/// Lowest and highest fingertip height, metres.
pub const TCP_Z_RANGE: (f32, f32) = (0.002, 0.25);
/// The wrist turns within +-90 degrees.
pub const YAW_LIMIT: f32 = FRAC_PI_2;
/// Fingertips may move this far past the randomisation area.
const REACH_MARGIN: f32 = 0.06;

const CUBE_COLOR: Vec3 = Vec3::new(0.85, 0.16, 0.10);
const FINGER_COLOR: Vec3 = Vec3::new(0.80, 0.80, 0.82);
const PALM_COLOR: Vec3 = Vec3::new(0.28, 0.33, 0.45);
const ARM_COLOR: Vec3 = Vec3::new(0.55, 0.56, 0.60);

/// The task's privileged state: what the scripted expert and the success
/// detector read, and what the renderer draws.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CubePickState {
    /// Tool centre point: midway between the fingertips.
    pub tcp: Vec3,
    pub yaw: f32,
    pub opening: f32,
    pub cube_pos: Vec3,
    pub cube_rot: Quat,
    pub cube_half: f32,
    /// The fingers were told to close but stalled on the cube in the last
    /// physics substep (what a real gripper reports as "object detected").
    pub stalled: bool,
    /// The cube is held by the fingers (see `CubePick::update_grasp`).
    pub grasped: bool,
}

impl CubePickState {
    pub fn gripper_rotation(&self) -> Quat {
        Quat::from_rotation_z(self.yaw)
    }

    /// The gripper frame: origin at the TCP, yawed; y is the closing axis.
    pub fn gripper_pose(&self) -> Pose {
        Pose::from_parts(self.tcp, self.gripper_rotation())
    }

    fn palm_center(&self) -> Vec3 {
        self.tcp + Vec3::Z * (FINGER_LEN + PALM_HALF.z)
    }

    /// Centres of the two fingers at a given opening.
    fn finger_centers(&self, opening: f32) -> [Vec3; 2] {
        let r = self.gripper_rotation();
        let off = opening * 0.5 + FINGER_HALF.y;
        [-1.0f32, 1.0].map(|s| self.tcp + r * Vec3::new(0.0, s * off, FINGER_HALF.z))
    }

    /// The cube centre in the gripper frame (origin at the TCP, y = closing axis).
    pub fn cube_in_gripper_frame(&self) -> Vec3 {
        self.gripper_rotation().inverse() * (self.cube_pos - self.tcp)
    }

    /// Whether the cube sits between the fingers, within their length.
    pub fn cube_between_fingers(&self) -> bool {
        let l = self.cube_in_gripper_frame();
        l.x.abs() < FINGER_HALF.x + self.cube_half * 0.5
            && l.y.abs() < self.opening * 0.5
            && l.z > -self.cube_half
            && l.z < FINGER_LEN
    }

    /// Horizontal distance from the tool centre point to the cube's centre.
    pub fn cube_distance(&self) -> f32 {
        (self.cube_pos.x - self.tcp.x).hypot(self.cube_pos.y - self.tcp.y)
    }

    /// Yaw of the cube's x axis, in (-pi, pi].
    pub fn cube_yaw(&self) -> f32 {
        let ax = self.cube_rot * Vec3::X;
        ax.y.atan2(ax.x)
    }

    pub fn success_inputs(&self) -> SuccessInputs {
        SuccessInputs {
            tcp_height: self.tcp.z,
            opening: self.opening,
            cube_height: self.cube_pos.z,
            cube_between_fingers: self.cube_between_fingers(),
        }
    }
}

/// What the success detector looks at.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuccessInputs {
    pub tcp_height: f32,
    pub opening: f32,
    pub cube_height: f32,
    pub cube_between_fingers: bool,
}

/// The paper's rule: the gripper rises above a height threshold while partly
/// closed (not open, not shut on nothing), with the cube off the table and
/// between the fingers.
pub fn is_success(s: &SuccessInputs, cfg: &CubePickConfig) -> bool {
    let cube_half = cfg.cube_size * 0.5;
    let partly_closed = s.opening > cfg.cube_size * 0.5 && s.opening < cfg.max_opening * 0.9;
    let lifted = s.tcp_height > cfg.lift_height && s.cube_height > cube_half + 0.03;
    lifted && partly_closed && s.cube_between_fingers
}

struct Bodies {
    cube: RigidBodyHandle,
    palm: RigidBodyHandle,
    fingers: [RigidBodyHandle; 2],
}

/// The cube-pick environment.
pub struct CubePick {
    cfg: CubePickConfig,
    obs_spec: ObservationSpec,
    action_spec: ActionSpec,
    world: PhysicsWorld,
    bodies: Bodies,
    state: CubePickState,
    /// Cube pose in the gripper frame while it is held.
    grasp: Option<Pose>,
    ticks: u32,
    active: bool,
}

impl CubePick {
    pub fn new(cfg: CubePickConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let cameras = if cfg.render {
            cfg.camera_specs()?
        } else {
            Vec::new()
        };
        let obs_spec = ObservationSpec {
            cameras,
            proprio_dim: 5,
            proprio_names: ["tcp_x", "tcp_y", "tcp_z", "yaw", "opening"]
                .map(String::from)
                .to_vec(),
        };
        let action_spec = ActionSpec::symmetric_unit(&["vx", "vy", "vz", "yaw_rate", "grip"]);
        let state = CubePickState {
            tcp: Vec3::new(0.0, 0.0, 0.15),
            yaw: 0.0,
            opening: cfg.max_opening,
            cube_pos: Vec3::new(0.0, 0.0, cfg.cube_size * 0.5),
            cube_rot: Quat::IDENTITY,
            cube_half: cfg.cube_size * 0.5,
            stalled: false,
            grasped: false,
        };
        let (world, bodies) = build_world(&cfg, &state);
        Ok(Self {
            cfg,
            obs_spec,
            action_spec,
            world,
            bodies,
            state,
            grasp: None,
            ticks: 0,
            active: false,
        })
    }

    pub fn config(&self) -> &CubePickConfig {
        &self.cfg
    }

    pub fn state(&self) -> &CubePickState {
        &self.state
    }

    /// Control ticks since the last reset.
    pub fn ticks(&self) -> u32 {
        self.ticks
    }

    /// Places the scene in a given state (for tests and tools). The cube rests
    /// where it is put; physics resumes from there.
    pub fn set_state(&mut self, state: CubePickState) {
        let (world, bodies) = build_world(&self.cfg, &state);
        self.world = world;
        self.bodies = bodies;
        self.state = CubePickState {
            stalled: false,
            grasped: false,
            ..state
        };
        self.grasp = None;
        self.ticks = 0;
        self.active = true;
    }

    pub fn observe(&self) -> Observation {
        let s = &self.state;
        let mut cameras = BTreeMap::new();
        if self.cfg.render {
            let (side, wrist) = render_cameras(s, self.cfg.image_size, &self.cfg.side_camera);
            cameras.insert("side".to_string(), side);
            cameras.insert("wrist".to_string(), wrist);
        }
        Observation {
            cameras,
            proprio: vec![s.tcp.x, s.tcp.y, s.tcp.z, s.yaw, s.opening],
        }
    }

    fn reach(&self) -> f32 {
        self.cfg.workspace_half + REACH_MARGIN
    }

    /// One physics substep under the commanded velocities.
    fn substep(&mut self, vel: Vec3, yaw_rate: f32, grip_rate: f32, dt: f32) {
        let reach = self.reach();
        let s = &mut self.state;
        let mut tcp = s.tcp + vel * dt;
        tcp.x = tcp.x.clamp(-reach, reach);
        tcp.y = tcp.y.clamp(-reach, reach);
        let mut z_min = TCP_Z_RANGE.0;
        if let Some(rel) = self.grasp {
            // A held cube may touch the table but not sink into it.
            z_min = z_min.max(s.cube_half - rel.translation.z);
        }
        tcp.z = tcp.z.clamp(z_min, TCP_Z_RANGE.1);
        s.tcp = tcp;
        s.yaw = (s.yaw + yaw_rate * dt).clamp(-YAW_LIMIT, YAW_LIMIT);

        let target = (s.opening + grip_rate * dt).clamp(0.0, self.cfg.max_opening);
        let stalled = target < s.opening && self.finger_blocked(target);
        if !stalled {
            self.state.opening = target;
        }
        self.state.stalled = stalled;
        self.update_grasp(grip_rate, vel);

        let s = self.state;
        let r = s.gripper_rotation();
        let bodies = &mut self.world.bodies;
        bodies[self.bodies.palm].set_next_kinematic_position(Pose::from_parts(s.palm_center(), r));
        for (h, c) in self.bodies.fingers.iter().zip(s.finger_centers(s.opening)) {
            bodies[*h].set_next_kinematic_position(Pose::from_parts(c, r));
        }
        if let Some(rel) = self.grasp {
            bodies[self.bodies.cube].set_next_kinematic_position(s.gripper_pose() * rel);
        }
        self.world.step();
        let cube = &self.world.bodies[self.bodies.cube];
        self.state.cube_pos = cube.translation();
        self.state.cube_rot = *cube.rotation();
        self.state.grasped = self.grasp.is_some();
    }

    /// Friction grasp, modelled as a rigid hold: a stalled grip on a cube that
    /// sits well between the fingers (centred on them, at least 1 cm of finger
    /// on it, faces within 15 degrees of parallel) carries the cube with the
    /// gripper; opening the fingers releases it. A poor grip stalls without
    /// holding, and the cube stays behind when the gripper lifts.
    fn update_grasp(&mut self, grip_rate: f32, vel: Vec3) {
        let s = &self.state;
        let cube = &mut self.world.bodies[self.bodies.cube];
        if self.grasp.is_some() {
            if grip_rate > 0.0 {
                self.grasp = None;
                cube.set_body_type(RigidBodyType::Dynamic, true);
                cube.set_linvel(vel, true);
            }
            return;
        }
        let l = s.cube_in_gripper_frame();
        let faces_parallel = wrap_quarter(s.cube_yaw() - s.yaw).abs() < 15f32.to_radians();
        let good = s.stalled
            && s.cube_between_fingers()
            && l.x.abs() < FINGER_HALF.x + s.cube_half * 0.5
            && l.z > -s.cube_half + 0.01
            && faces_parallel;
        if good {
            self.grasp = Some(
                s.gripper_pose()
                    .inv_mul(&Pose::from_parts(s.cube_pos, s.cube_rot)),
            );
            cube.set_body_type(RigidBodyType::KinematicPositionBased, true);
        }
    }

    /// Whether closing to `opening` would squeeze the cube: both fingers press
    /// into it, or one presses deeper than twice [`SQUEEZE`] (the cube cannot
    /// give way). One finger alone pushing the cube keeps closing.
    fn finger_blocked(&self, opening: f32) -> bool {
        let s = &self.state;
        let finger = Cuboid::new(FINGER_HALF);
        let cube = Cuboid::new(Vec3::splat(s.cube_half));
        let cube_pose = Pose::from_parts(s.cube_pos, s.cube_rot);
        let depth = s.finger_centers(opening).map(|c| {
            let pose = Pose::from_parts(c, s.gripper_rotation());
            match query::contact(&pose, &finger, &cube_pose, &cube, 0.0) {
                Ok(Some(contact)) => -contact.dist,
                _ => 0.0,
            }
        });
        let (shallow, deep) = (depth[0].min(depth[1]), depth[0].max(depth[1]));
        (shallow > SQUEEZE * 0.5 && deep > SQUEEZE) || deep > 2.0 * SQUEEZE
    }
}

impl Env for CubePick {
    fn observation_spec(&self) -> &ObservationSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn control_hz(&self) -> f32 {
        self.cfg.control_hz as f32
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = self.cfg.workspace_half;
        let half = self.cfg.cube_size * 0.5;
        let cube_pos = Vec3::new(rng.random_range(-w..w), rng.random_range(-w..w), half);
        let cube_rot = Quat::from_rotation_z(rng.random_range(-FRAC_PI_4..FRAC_PI_4));
        let tcp = Vec3::new(
            rng.random_range(-w..w),
            rng.random_range(-w..w),
            rng.random_range(0.10..0.20),
        );
        let yaw = rng.random_range(-FRAC_PI_4..FRAC_PI_4);
        self.set_state(CubePickState {
            tcp,
            yaw,
            opening: self.cfg.max_opening,
            cube_pos,
            cube_rot,
            cube_half: half,
            stalled: false,
            grasped: false,
        });
        Ok(self.observe())
    }

    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        if !self.active {
            return Err(EnvError::NotReset);
        }
        self.action_spec.validate(action)?;
        let a = self.action_spec.clamp(action);
        let a = a.as_slice();
        let vel = Vec3::new(a[0], a[1], a[2]) * self.cfg.max_speed;
        let yaw_rate = a[3] * self.cfg.max_yaw_rate;
        let grip_rate = a[4] * self.cfg.max_grip_speed;
        let dt = 1.0 / self.cfg.physics_hz as f32;
        for _ in 0..self.cfg.substeps() {
            self.substep(vel, yaw_rate, grip_rate, dt);
        }
        self.ticks += 1;

        let success = is_success(&self.state.success_inputs(), &self.cfg);
        let c = self.state.cube_pos;
        let table = Table::default().half;
        let cube_lost = c.z < -0.02 || c.x.abs() > table || c.y.abs() > table;
        let terminated = success || cube_lost;
        let truncated = !terminated && self.ticks >= self.cfg.time_limit;
        if terminated || truncated {
            self.active = false;
        }
        Ok(Transition {
            observation: self.observe(),
            reward: if success { 1.0 } else { 0.0 },
            terminated,
            truncated,
            success,
        })
    }

    fn sim(&self) -> Option<&dyn std::any::Any> {
        Some(self)
    }
}

impl ScriptedTask for CubePick {
    fn expert_plan(&self) -> ExpertPlan {
        let (phase, action) = CubePickExpert::plan(&self.state, &self.cfg);
        ExpertPlan {
            action: action.to_vec(),
            on_track: matches!(phase, Phase::Descend | Phase::Close | Phase::Lift),
        }
    }

    fn progress(&self) -> f32 {
        progress(&self.state, &self.cfg)
    }

    /// Low beside the cube, where the fingers shove it (how most failures
    /// of a trained policy start, docs/results.md).
    fn off_course(&self) -> bool {
        CubePickExpert::off_course(&self.state)
    }

    fn progress_max(&self) -> f32 {
        4.0
    }

    /// Held and lifted `share` of the lift height (progress is 3 + the lifted
    /// share once held).
    fn secured(&self, share: f32) -> bool {
        self.state.grasped && self.progress() >= 3.0 + share
    }
}

/// How far along the task is, from the privileged state: 0 far away, 1 above
/// the cube, 2 down at grasp height, 3 holding, 4 lifted.
pub fn progress(s: &CubePickState, cfg: &CubePickConfig) -> f32 {
    if s.grasped {
        return 3.0 + (s.tcp.z / cfg.lift_height).clamp(0.0, 1.0);
    }
    let dist = s.cube_distance();
    let mut p = 1.0 - (dist / 0.2).clamp(0.0, 1.0);
    if dist < 0.012 {
        p += 1.0 - ((s.tcp.z - 0.008) / 0.08).clamp(0.0, 1.0);
    }
    p
}

fn build_world(cfg: &CubePickConfig, s: &CubePickState) -> (PhysicsWorld, Bodies) {
    let mut world = PhysicsWorld::new();
    world.gravity = Vec3::new(0.0, 0.0, -9.81);
    world.integration_parameters.dt = 1.0 / cfg.physics_hz as f32;
    // The table: a fixed slab whose top is z = 0.
    world.insert(
        RigidBodyBuilder::fixed().translation(Vec3::new(0.0, 0.0, -0.05)),
        ColliderBuilder::cuboid(0.5, 0.5, 0.05).friction(0.8),
    );
    let half = s.cube_half;
    let volume = (2.0 * half).powi(3);
    let (cube, _) = world.insert(
        RigidBodyBuilder::dynamic().pose(Pose::from_parts(s.cube_pos, s.cube_rot)),
        ColliderBuilder::cuboid(half, half, half)
            .density(cfg.cube_mass / volume)
            .friction(1.0),
    );
    let r = s.gripper_rotation();
    let (palm, _) = world.insert(
        RigidBodyBuilder::kinematic_position_based().pose(Pose::from_parts(s.palm_center(), r)),
        ColliderBuilder::cuboid(PALM_HALF.x, PALM_HALF.y, PALM_HALF.z).friction(0.5),
    );
    let fingers = s.finger_centers(s.opening).map(|c| {
        world
            .insert(
                RigidBodyBuilder::kinematic_position_based().pose(Pose::from_parts(c, r)),
                ColliderBuilder::cuboid(FINGER_HALF.x, FINGER_HALF.y, FINGER_HALF.z).friction(2.0),
            )
            .0
    });
    (
        world,
        Bodies {
            cube,
            palm,
            fingers,
        },
    )
}

/// The scene as the renderer sees it.
pub fn scene_of(s: &CubePickState) -> Scene {
    let mut boxes = vec![BoxPrim {
        center: s.cube_pos,
        rotation: s.cube_rot,
        half: Vec3::splat(s.cube_half),
        color: CUBE_COLOR,
    }];
    boxes.extend(gripper_boxes(s.tcp, s.yaw, s.opening));
    scene_with(boxes)
}

/// The gripper as drawn: palm, the arm above it (drawn, not simulated) and
/// the two fingers at `opening`, fingertips at `tcp`.
pub fn gripper_boxes(tcp: Vec3, yaw: f32, opening: f32) -> Vec<BoxPrim> {
    let s = CubePickState {
        tcp,
        yaw,
        opening,
        cube_pos: Vec3::ZERO,
        cube_rot: Quat::IDENTITY,
        cube_half: 0.0,
        stalled: false,
        grasped: false,
    };
    let r = s.gripper_rotation();
    let palm = s.palm_center();
    let mut boxes = vec![
        BoxPrim {
            center: palm,
            rotation: r,
            half: PALM_HALF,
            color: PALM_COLOR,
        },
        BoxPrim {
            center: palm + Vec3::Z * (PALM_HALF.z + 0.2),
            rotation: r,
            half: Vec3::new(0.018, 0.018, 0.2),
            color: ARM_COLOR,
        },
    ];
    for c in s.finger_centers(opening) {
        boxes.push(BoxPrim {
            center: c,
            rotation: r,
            half: FINGER_HALF,
            color: FINGER_COLOR,
        });
    }
    boxes
}

/// `boxes` on the table with the plate, under the tasks' one light.
pub fn scene_with(boxes: Vec<BoxPrim>) -> Scene {
    Scene {
        table: Table::default(),
        boxes,
        spheres: Vec::new(),
        light: Vec3::new(0.35, -0.45, 1.0).normalize(),
        ambient: 0.35,
    }
}

/// The fixed side camera, by default looking at the plate from the front right.
pub fn side_camera(cam: &SideCamera) -> Camera {
    Camera::look_at(
        Vec3::from_array(cam.eye),
        Vec3::from_array(cam.target),
        Vec3::Z,
        cam.fov_deg,
    )
}

/// The wrist camera: on the palm's front face, looking down between the fingers.
pub fn wrist_camera(s: &CubePickState) -> Camera {
    wrist_camera_at(s.tcp, s.yaw)
}

/// The wrist camera of a gripper with its fingertips at `tcp`, turned `yaw`.
pub fn wrist_camera_at(tcp: Vec3, yaw: f32) -> Camera {
    let r = Quat::from_rotation_z(yaw);
    let eye = tcp + r * Vec3::new(0.05, 0.0, FINGER_LEN + 0.01);
    Camera {
        eye,
        forward: r * Vec3::new(-0.55, 0.0, -1.0).normalize(),
        up: r * Vec3::X,
        fov_y_deg: 75.0,
    }
}

/// Renders (side, wrist) images of a state.
pub fn render_cameras(s: &CubePickState, size: u32, side: &SideCamera) -> (Image, Image) {
    let scene = scene_of(s);
    (
        render::render(&scene, &side_camera(side), size, size),
        render::render(&scene, &wrist_camera(s), size, size),
    )
}

/// Wraps an angle into [-pi/4, pi/4): cube faces repeat every 90 degrees.
pub fn wrap_quarter(a: f32) -> f32 {
    (a + FRAC_PI_4).rem_euclid(FRAC_PI_2) - FRAC_PI_4
}
