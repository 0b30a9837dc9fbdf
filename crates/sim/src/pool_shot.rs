//! Pool shot: the gripper holds a cue at ball height and must strike the
//! white cue ball so that it sends the black ball into a corner pocket, the
//! simulated counterpart of the paper's Pool Shot. The black ball starts on
//! a fixed line (its position along it is random); the cue ball and the
//! gripper start in the same place every episode.
//!
//! Balls are rapier spheres sliding on the plate (no friction, so no spin;
//! linear damping stands in for the cloth) inside cushions that bounce
//! them back. A ball whose centre enters the pocket drops, unless it is
//! faster than `pocket_speed` (it rattles out and runs on). Success, as in
//! the paper: the black ball is pocketed, the cue ball is not, and the cue
//! never touched the black ball. The episode ends once the cue ball has
//! been struck and both balls have stopped or dropped.
//!
//! The scripted expert (ghost-ball aim, a stroke speed from the distances
//! and the cloth's damping) pockets the black ball from 50 of 50 starts
//! with action noise 0, 0.05 and 0.1. Balls never sleep: a sleeping ball
//! let the kinematic cue pass through it. `configs/train-pool-shot.toml`
//! is the paper's Pool Shot preset.

use std::collections::BTreeMap;
use std::f32::consts::PI;
use std::path::Path;

use expo_core::{
    Action, ActionSpec, CameraSpec, Env, EnvError, Observation, ObservationSpec, Transition,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, SideCamera};
use crate::cube_pick::{gripper_boxes, scene_with, side_camera};
use crate::render::{self, BoxPrim, Camera, Scene, SpherePrim};
use crate::task::{ExpertPlan, ScriptedTask};

const CUE_COLOR: Vec3 = Vec3::new(0.80, 0.66, 0.42);
const CUSHION_COLOR: Vec3 = Vec3::new(0.16, 0.42, 0.24);
const WHITE: Vec3 = Vec3::new(0.95, 0.95, 0.92);
const BLACK: Vec3 = Vec3::new(0.06, 0.06, 0.07);
const POCKET_COLOR: Vec3 = Vec3::new(0.01, 0.01, 0.01);
/// Half-length of the cue; it reaches `CUE_REACH` in front of the grip.
const CUE_HALF: Vec3 = Vec3::new(0.07, 0.005, 0.005);
const CUE_REACH: f32 = 0.08;
/// Cushions: their inner faces are this far from the plate's centre.
const CUSHION_AT: f32 = 0.19;
const CUSHION_HALF_WIDTH: f32 = 0.01;
/// Balls slower than this are at rest, m/s.
const AT_REST: f32 = 0.005;

/// The pool-shot task's configuration. Every field has a default; a TOML
/// file overrides any subset, and unknown fields are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoolShotConfig {
    /// Side of both square camera images, in pixels (16..=224).
    pub image_size: u32,
    /// Render the two cameras (off only for benchmarks).
    pub render: bool,
    pub physics_hz: u32,
    pub control_hz: u32,
    /// Episode length limit in control ticks (then `truncated`).
    pub time_limit: u32,
    pub ball_radius: f32,
    /// Where the cue ball starts, metres.
    pub cue_ball: [f32; 2],
    /// The pocket's centre (a corner of the cushions), metres.
    pub pocket: [f32; 2],
    pub pocket_radius: f32,
    /// A ball faster than this rattles out of the pocket, m/s.
    pub pocket_speed: f32,
    /// The black ball starts at `black_line_mid + t * black_line_dir`,
    /// `t` uniform in +-`black_line_half`, metres.
    pub black_line_mid: [f32; 2],
    pub black_line_dir: [f32; 2],
    pub black_line_half: f32,
    /// Where the grip of the cue starts, metres, and its yaw, radians.
    pub grip_start: [f32; 2],
    pub yaw_start: f32,
    /// Velocity decay of a rolling ball, 1/s (the cloth).
    pub damping: f32,
    /// Restitution of ball-ball and cue-ball contacts.
    pub restitution: f32,
    /// Grip speed at action 1.0, m/s.
    pub max_speed: f32,
    /// Yaw rate at action 1.0, rad/s.
    pub max_yaw_rate: f32,
    pub side_camera: SideCamera,
    /// Append the episode clock, `ticks / time_limit` (0 at reset, 1 at the
    /// limit), to the proprio as a fourth entry named `clock`. Without it a
    /// cue resting behind the white ball looks the same at every tick, so a
    /// critic whose target is biased upwards can value waiting above the
    /// stroke (waiting's value is then its own discounted maximum); with the
    /// clock and `agent.timeout = "terminal"` a wait runs out of value as
    /// the limit nears (configs/ablations/pool-shot-clock.toml). Measured:
    /// it does not stop the preset's collapse (docs/results.md), so off.
    pub clock: bool,
}

impl Default for PoolShotConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            render: true,
            physics_hz: 200,
            control_hz: 10,
            time_limit: 80,
            ball_radius: 0.015,
            cue_ball: [0.02, -0.02],
            pocket: [-0.16, 0.16],
            pocket_radius: 0.035,
            pocket_speed: 0.6,
            black_line_mid: [-0.06, 0.06],
            black_line_dir: [std::f32::consts::FRAC_1_SQRT_2; 2],
            black_line_half: 0.01,
            grip_start: [0.16, -0.16],
            yaw_start: 0.75 * PI,
            damping: 0.5,
            restitution: 0.9,
            max_speed: 0.35,
            max_yaw_rate: 1.5,
            side_camera: SideCamera::default(),
            clock: false,
        }
    }
}

impl PoolShotConfig {
    /// Reads a TOML file; fields not given keep their defaults.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = crate::config::read_toml(path)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The two camera specs (side, wrist) at the configured size.
    pub fn camera_specs(&self) -> Result<Vec<CameraSpec>, ConfigError> {
        Ok(crate::config::side_and_wrist(self.image_size)?)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.camera_specs()?;
        crate::config::validate_side_camera(&self.side_camera)?;
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.control_hz == 0 || self.physics_hz < self.control_hz || self.time_limit == 0 {
            return bad("pool_shot: need physics_hz >= control_hz >= 1 and time_limit >= 1".into());
        }
        if !self.physics_hz.is_multiple_of(self.control_hz) {
            return bad(format!(
                "pool_shot: physics_hz ({}) must be a multiple of control_hz ({})",
                self.physics_hz, self.control_hz
            ));
        }
        let positive = [
            ("ball_radius", self.ball_radius),
            ("pocket_radius", self.pocket_radius),
            ("pocket_speed", self.pocket_speed),
            ("max_speed", self.max_speed),
            ("max_yaw_rate", self.max_yaw_rate),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!(
                    "pool_shot.{name} must be a positive number, got {v}"
                ));
            }
        }
        let finite = [
            ("damping", self.damping),
            ("restitution", self.restitution),
            ("black_line_half", self.black_line_half),
            ("yaw_start", self.yaw_start),
        ];
        for (name, v) in finite {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("pool_shot.{name} must be a number >= 0, got {v}"));
            }
        }
        if self.restitution > 1.0 {
            return bad(format!(
                "pool_shot.restitution must be in [0, 1], got {}",
                self.restitution
            ));
        }
        let inside = |p: [f32; 2]| {
            p.iter()
                .all(|v| v.is_finite() && v.abs() < CUSHION_AT - self.ball_radius)
        };
        for (name, p) in [
            ("cue_ball", self.cue_ball),
            ("pocket", self.pocket),
            ("black_line_mid", self.black_line_mid),
            ("grip_start", self.grip_start),
        ] {
            if !inside(p) {
                return bad(format!(
                    "pool_shot.{name} must lie inside the cushions (|x|, |y| < {}), got {p:?}",
                    CUSHION_AT - self.ball_radius
                ));
            }
        }
        let [dx, dy] = self.black_line_dir;
        if !(dx.hypot(dy) - 1.0).abs().lt(&1e-3) {
            return bad(format!(
                "pool_shot.black_line_dir must be a unit vector, got {:?}",
                self.black_line_dir
            ));
        }
        Ok(())
    }
}

/// The task's privileged state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoolState {
    /// The cue's grip (where the fingers hold it), at ball height.
    pub grip: Vec3,
    pub yaw: f32,
    pub white: Vec3,
    pub black: Vec3,
    pub white_pocketed: bool,
    pub black_pocketed: bool,
    /// The cue has touched the cue ball.
    pub struck: bool,
    /// The cue ball has left its spot (more than 5 mm): the shot is taken.
    pub shot: bool,
    /// The cue has touched the black ball (a foul).
    pub foul: bool,
}

impl PoolState {
    /// Unit vector along the cue, towards its tip.
    pub fn cue_dir(&self) -> Vec3 {
        Vec3::new(self.yaw.cos(), self.yaw.sin(), 0.0)
    }

    pub fn cue_tip(&self) -> Vec3 {
        self.grip + self.cue_dir() * CUE_REACH
    }

    /// The cue's back end.
    pub fn tip_back(&self) -> Vec3 {
        self.grip + self.cue_dir() * (CUE_REACH - 2.0 * CUE_HALF.x)
    }

    fn cue_center(&self) -> Vec3 {
        self.grip + self.cue_dir() * (CUE_REACH - CUE_HALF.x)
    }
}

/// The paper's rule: black pocketed, white not, no cue contact with black.
pub fn pool_success(s: &PoolState) -> bool {
    s.black_pocketed && !s.white_pocketed && !s.foul
}

struct Handles {
    cue: (RigidBodyHandle, ColliderHandle),
    white: (RigidBodyHandle, ColliderHandle),
    black: (RigidBodyHandle, ColliderHandle),
}

/// The pool-shot environment.
pub struct PoolShot {
    cfg: PoolShotConfig,
    obs_spec: ObservationSpec,
    action_spec: ActionSpec,
    world: PhysicsWorld,
    handles: Handles,
    state: PoolState,
    ticks: u32,
    active: bool,
}

impl PoolShot {
    pub fn new(cfg: PoolShotConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let cameras = if cfg.render {
            cfg.camera_specs()?
        } else {
            Vec::new()
        };
        let proprio_names = crate::config::proprio_names(&["grip_x", "grip_y", "yaw"], cfg.clock);
        let obs_spec = ObservationSpec {
            cameras,
            proprio_dim: proprio_names.len(),
            proprio_names,
        };
        let action_spec = ActionSpec::symmetric_unit(&["vx", "vy", "yaw_rate"]);
        let r = cfg.ball_radius;
        let state = PoolState {
            grip: Vec3::new(cfg.grip_start[0], cfg.grip_start[1], r),
            yaw: cfg.yaw_start,
            white: Vec3::new(cfg.cue_ball[0], cfg.cue_ball[1], r),
            black: Vec3::new(cfg.black_line_mid[0], cfg.black_line_mid[1], r),
            white_pocketed: false,
            black_pocketed: false,
            struck: false,
            shot: false,
            foul: false,
        };
        let (world, handles) = build_world(&cfg, &state);
        Ok(Self {
            cfg,
            obs_spec,
            action_spec,
            world,
            handles,
            state,
            ticks: 0,
            active: false,
        })
    }

    pub fn config(&self) -> &PoolShotConfig {
        &self.cfg
    }

    pub fn state(&self) -> &PoolState {
        &self.state
    }

    /// Places the scene with both balls at rest (for tests and tools).
    pub fn set_state(&mut self, state: PoolState) {
        let (world, handles) = build_world(&self.cfg, &state);
        self.world = world;
        self.handles = handles;
        self.state = PoolState {
            struck: false,
            shot: false,
            foul: false,
            white_pocketed: false,
            black_pocketed: false,
            ..state
        };
        self.ticks = 0;
        self.active = true;
    }

    /// Speeds of the (white, black) balls, m/s (0 once pocketed).
    pub fn ball_speeds(&self) -> (f32, f32) {
        let speed = |h: RigidBodyHandle| self.world.bodies[h].linvel().length();
        (
            if self.state.white_pocketed {
                0.0
            } else {
                speed(self.handles.white.0)
            },
            if self.state.black_pocketed {
                0.0
            } else {
                speed(self.handles.black.0)
            },
        )
    }

    fn touching(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        self.world
            .contact_pair(a, b)
            .is_some_and(|p| p.has_any_active_contact())
    }

    fn substep(&mut self, vel: Vec3, yaw_rate: f32, dt: f32) {
        let s = &mut self.state;
        let reach = CUSHION_AT - 0.01;
        s.grip.x = (s.grip.x + vel.x * dt).clamp(-reach, reach);
        s.grip.y = (s.grip.y + vel.y * dt).clamp(-reach, reach);
        s.yaw += yaw_rate * dt;
        let s = self.state;
        let cue = self.handles.cue.0;
        self.world.bodies[cue].set_next_kinematic_position(Pose::from_parts(
            s.cue_center(),
            Quat::from_rotation_z(s.yaw),
        ));
        self.world.step();
        let (cue_c, white_c, black_c) = (
            self.handles.cue.1,
            self.handles.white.1,
            self.handles.black.1,
        );
        self.state.struck |= self.touching(cue_c, white_c);
        self.state.foul |= self.touching(cue_c, black_c);
        for white in [true, false] {
            let (h, pocketed) = if white {
                (self.handles.white.0, self.state.white_pocketed)
            } else {
                (self.handles.black.0, self.state.black_pocketed)
            };
            if pocketed {
                continue;
            }
            let body = &mut self.world.bodies[h];
            let p = body.translation();
            let d = (p.x - self.cfg.pocket[0]).hypot(p.y - self.cfg.pocket[1]);
            let drops =
                d < self.cfg.pocket_radius && body.linvel().length() <= self.cfg.pocket_speed;
            if drops {
                body.set_enabled(false);
            }
            if white {
                self.state.white = p;
                self.state.white_pocketed = drops;
                let start = Vec3::new(self.cfg.cue_ball[0], self.cfg.cue_ball[1], p.z);
                self.state.shot |= drops || (p - start).length() > 0.005;
            } else {
                self.state.black = p;
                self.state.black_pocketed = drops;
            }
        }
    }

    pub fn observe(&self) -> Observation {
        let s = &self.state;
        let mut cameras = BTreeMap::new();
        if self.cfg.render {
            let scene = self.scene();
            let n = self.cfg.image_size;
            let side = render::render(&scene, &side_camera(&self.cfg.side_camera), n, n);
            let wrist = render::render(&scene, &cue_camera(s), n, n);
            cameras.insert("side".to_string(), side);
            cameras.insert("wrist".to_string(), wrist);
        }
        let mut proprio = vec![s.grip.x, s.grip.y, s.yaw];
        if self.cfg.clock {
            proprio.push(crate::config::clock(self.ticks, self.cfg.time_limit));
        }
        Observation { cameras, proprio }
    }

    /// The scene as drawn: cushions, pocket, balls, the cue and the gripper
    /// holding it.
    pub fn scene(&self) -> Scene {
        let s = &self.state;
        let c = &self.cfg;
        let at = CUSHION_AT + CUSHION_HALF_WIDTH;
        let h = Vec3::new(CUSHION_HALF_WIDTH, at + CUSHION_HALF_WIDTH, 0.012);
        let cushion = |center: Vec3, half: Vec3| BoxPrim {
            center,
            rotation: Quat::IDENTITY,
            half,
            color: CUSHION_COLOR,
        };
        let mut boxes = vec![
            cushion(Vec3::new(at, 0.0, h.z), h),
            cushion(Vec3::new(-at, 0.0, h.z), h),
            cushion(Vec3::new(0.0, at, h.z), Vec3::new(h.y, h.x, h.z)),
            cushion(Vec3::new(0.0, -at, h.z), Vec3::new(h.y, h.x, h.z)),
            BoxPrim {
                center: Vec3::new(c.pocket[0], c.pocket[1], 0.0005),
                rotation: Quat::from_rotation_z(PI / 4.0),
                half: Vec3::new(c.pocket_radius, c.pocket_radius, 0.0005),
                color: POCKET_COLOR,
            },
            BoxPrim {
                center: s.cue_center(),
                rotation: Quat::from_rotation_z(s.yaw),
                half: CUE_HALF,
                color: CUE_COLOR,
            },
        ];
        // The fingers close across the cue, the palm above its grip.
        boxes.extend(gripper_boxes(
            s.grip - Vec3::Z * 0.01,
            s.yaw,
            2.0 * CUE_HALF.y,
        ));
        let mut scene = scene_with(boxes);
        for (p, pocketed, color) in [
            (s.white, s.white_pocketed, WHITE),
            (s.black, s.black_pocketed, BLACK),
        ] {
            if !pocketed {
                scene.spheres.push(SpherePrim {
                    center: p,
                    radius: c.ball_radius,
                    color,
                });
            }
        }
        scene
    }

    /// Where the expert sets the grip before the stroke, and the stroke's
    /// direction: behind the cue ball on the line through the ghost ball
    /// (where the cue ball must be when it meets the black ball to send it
    /// at the pocket).
    pub fn aim(&self) -> (Vec3, Vec3) {
        let s = &self.state;
        let r = self.cfg.ball_radius;
        let pocket = Vec3::new(self.cfg.pocket[0], self.cfg.pocket[1], r);
        let to_pocket = (pocket - s.black).normalize_or_zero();
        let ghost = s.black - to_pocket * 2.0 * r;
        let dir = (ghost - s.white).normalize_or_zero();
        let setup = s.white - dir * (r + 0.02 + CUE_REACH);
        (setup, dir)
    }

    /// The stroke speed the expert uses: enough for the black ball to reach
    /// the pocket at about half of `pocket_speed` (the cloth slows a ball
    /// linearly with the distance run: dv/ds = -damping).
    pub fn stroke_speed(&self) -> f32 {
        let s = &self.state;
        let c = &self.cfg;
        let r = c.ball_radius;
        let pocket = Vec3::new(c.pocket[0], c.pocket[1], r);
        let (_, dir) = self.aim();
        let to_pocket = (pocket - s.black).normalize_or_zero();
        let ghost = s.black - to_pocket * 2.0 * r;
        let cut = dir.dot(to_pocket).clamp(0.2, 1.0);
        let black_v0 = 0.5 * c.pocket_speed + c.damping * (pocket - s.black).length();
        let white_at_hit = black_v0 / (cut * 0.5 * (1.0 + c.restitution));
        let white_v0 = white_at_hit + c.damping * (ghost - s.white).length();
        white_v0 / (1.0 + c.restitution)
    }
}

/// The camera on the wrist: above the grip, looking along the cue.
pub fn cue_camera(s: &PoolState) -> Camera {
    let d = s.cue_dir();
    Camera {
        eye: s.grip - d * 0.04 + Vec3::Z * 0.09,
        forward: (d - Vec3::Z * 0.45).normalize(),
        up: Vec3::Z,
        fov_y_deg: 70.0,
    }
}

/// Proportional gains, 1/s.
const GAIN_POS: f32 = 6.0;
const GAIN_YAW: f32 = 6.0;
/// How far off the aiming line (m) and off its heading (rad) a stroke under
/// way may drift and still run on.
const STROKE_ACROSS: f32 = 0.006;
const STROKE_YAW: f32 = 0.04;
/// How far behind the set-up point the expert squares up before a stroke
/// off the line, m.
const RUN_UP: f32 = 0.04;
/// The cue is off course once it is this close to the cue ball (its nearest
/// point to the ball's surface, m) without being on the aiming line: nearer
/// than the run-up point puts it (6 cm), so only a stroke under way counts.
const OFF_COURSE_GAP: f32 = 0.04;

impl ScriptedTask for PoolShot {
    /// Off the aiming line, square up on it at the run-up point behind the
    /// set-up point; on it, stroke along it at the computed speed without
    /// stopping; once the cue ball is struck, stop.
    fn expert_plan(&self) -> ExpertPlan {
        let s = &self.state;
        let c = &self.cfg;
        if s.shot {
            return ExpertPlan {
                action: vec![0.0, 0.0, 0.0],
                on_track: true,
            };
        }
        let (setup, dir) = self.aim();
        let want_yaw = dir.y.atan2(dir.x);
        let yaw_err = wrap_pi(want_yaw - s.yaw);
        let yaw_cmd = (yaw_err * GAIN_YAW / c.max_yaw_rate).clamp(-1.0, 1.0);
        // Turning with the tip near the cue ball would swipe it: back off
        // along the cue first.
        let r = c.ball_radius;
        let (back, tip) = (s.tip_back(), s.cue_tip());
        let near = segment_distance(s.white, back, tip) < r + 0.012;
        let err = setup - s.grip;
        let along = err.dot(dir);
        let across = (err - dir * along).length();
        // Square to the line before the stroke; once the stroke is under
        // way (the grip within the run-up of the set-up point), a looser
        // tolerance lets it run on through the action noise rather than
        // turn back with the tip near the ball (a weak nudge ends the shot).
        let on_line = if along < RUN_UP - 0.004 {
            across < STROKE_ACROSS && yaw_err.abs() < STROKE_YAW
        } else {
            across < 0.005 && yaw_err.abs() < 0.035
        };
        if near && !on_line {
            let d = s.cue_dir();
            return ExpertPlan {
                action: vec![-d.x * 0.5, -d.y * 0.5, yaw_cmd],
                on_track: false,
            };
        }
        // On the line behind the ball: the stroke, at its speed from
        // wherever it starts (no stop at the set-up point: a stop there and
        // a step up to the stroke speed is what a small policy blurs into a
        // slow push that nudges the ball off the line).
        if on_line {
            let v = (self.stroke_speed() / c.max_speed).min(1.0);
            let side = (err - dir * along) * (GAIN_POS / c.max_speed);
            return ExpertPlan {
                action: vec![
                    (dir.x * v + side.x).clamp(-1.0, 1.0),
                    (dir.y * v + side.y).clamp(-1.0, 1.0),
                    yaw_cmd,
                ],
                on_track: true,
            };
        }
        // Off the line: to the run-up point behind the set-up point (the
        // tip well clear of the ball), square to the line there.
        let err = err - dir * RUN_UP;
        let speed = |e: f32| (e * GAIN_POS / c.max_speed).clamp(-1.0, 1.0);
        ExpertPlan {
            action: vec![speed(err.x), speed(err.y), yaw_cmd],
            on_track: false,
        }
    }

    /// 0 far from the set-up point, 1 there, 2 once the shot is taken
    /// cleanly, 3 once the black ball is pocketed.
    fn progress(&self) -> f32 {
        let s = &self.state;
        if s.shot && !s.foul {
            return if s.black_pocketed { 3.0 } else { 2.0 };
        }
        let (setup, _) = self.aim();
        1.0 - ((setup - s.grip).length() / 0.2).clamp(0.0, 1.0)
    }

    fn progress_max(&self) -> f32 {
        3.0
    }

    /// The shot is taken (cleanly).
    fn secured(&self, _share: f32) -> bool {
        self.state.shot && !self.state.foul
    }

    /// Closing on the cue ball, before the shot, off the aiming line (more
    /// than the stroke's tolerances across it or off its heading): a stroke
    /// about to send the cue ball wide, the trained policy's most common
    /// failure (docs/results.md). Where a person watching would step in.
    fn off_course(&self) -> bool {
        let s = &self.state;
        if s.shot || s.foul {
            return false;
        }
        let r = self.cfg.ball_radius;
        if segment_distance(s.white, s.tip_back(), s.cue_tip()) - r > OFF_COURSE_GAP {
            return false;
        }
        let (setup, dir) = self.aim();
        let err = setup - s.grip;
        let across = (err - dir * err.dot(dir)).length();
        let yaw_err = wrap_pi(dir.y.atan2(dir.x) - s.yaw);
        across > STROKE_ACROSS || yaw_err.abs() > STROKE_YAW
    }
}

/// Distance from `p` to the segment `a`-`b` (in the table plane).
fn segment_distance(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let (p, a, b) = (p.truncate(), a.truncate(), b.truncate());
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (a + ab * t - p).length()
}

/// Wraps an angle into [-pi, pi).
fn wrap_pi(a: f32) -> f32 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for PoolShot {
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
        let c = &self.cfg;
        let t = if c.black_line_half > 0.0 {
            rng.random_range(-c.black_line_half..c.black_line_half)
        } else {
            0.0
        };
        let r = c.ball_radius;
        let black = Vec3::new(
            c.black_line_mid[0] + t * c.black_line_dir[0],
            c.black_line_mid[1] + t * c.black_line_dir[1],
            r,
        );
        self.set_state(PoolState {
            grip: Vec3::new(c.grip_start[0], c.grip_start[1], r),
            yaw: c.yaw_start,
            white: Vec3::new(c.cue_ball[0], c.cue_ball[1], r),
            black,
            white_pocketed: false,
            black_pocketed: false,
            struck: false,
            shot: false,
            foul: false,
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
        let vel = Vec3::new(a[0], a[1], 0.0) * self.cfg.max_speed;
        let yaw_rate = a[2] * self.cfg.max_yaw_rate;
        let substeps = self.cfg.physics_hz / self.cfg.control_hz;
        let dt = 1.0 / self.cfg.physics_hz as f32;
        for _ in 0..substeps {
            self.substep(vel, yaw_rate, dt);
        }
        self.ticks += 1;
        let s = self.state;
        let (vw, vb) = self.ball_speeds();
        let settled = s.shot && vw < AT_REST && vb < AT_REST;
        let terminated = settled || s.foul || s.white_pocketed;
        let success = terminated && pool_success(&s);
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

fn build_world(cfg: &PoolShotConfig, s: &PoolState) -> (PhysicsWorld, Handles) {
    let mut world = PhysicsWorld::new();
    world.gravity = Vec3::new(0.0, 0.0, -9.81);
    world.integration_parameters.dt = 1.0 / cfg.physics_hz as f32;
    world.insert(
        RigidBodyBuilder::fixed().translation(Vec3::new(0.0, 0.0, -0.05)),
        ColliderBuilder::cuboid(0.5, 0.5, 0.05).friction(0.0),
    );
    let at = CUSHION_AT + CUSHION_HALF_WIDTH;
    let long = at + CUSHION_HALF_WIDTH;
    for (center, half) in [
        (
            Vec3::new(at, 0.0, 0.02),
            Vec3::new(CUSHION_HALF_WIDTH, long, 0.02),
        ),
        (
            Vec3::new(-at, 0.0, 0.02),
            Vec3::new(CUSHION_HALF_WIDTH, long, 0.02),
        ),
        (
            Vec3::new(0.0, at, 0.02),
            Vec3::new(long, CUSHION_HALF_WIDTH, 0.02),
        ),
        (
            Vec3::new(0.0, -at, 0.02),
            Vec3::new(long, CUSHION_HALF_WIDTH, 0.02),
        ),
    ] {
        world.insert(
            RigidBodyBuilder::fixed().translation(center),
            ColliderBuilder::cuboid(half.x, half.y, half.z)
                .friction(0.0)
                .restitution(0.7),
        );
    }
    let ball = |world: &mut PhysicsWorld, p: Vec3| {
        world.insert(
            // Never asleep: a sleeping ball lets the kinematic cue pass
            // through it without a push.
            RigidBodyBuilder::dynamic()
                .translation(p)
                .linear_damping(cfg.damping)
                .lock_rotations()
                .can_sleep(false),
            ColliderBuilder::ball(cfg.ball_radius)
                .density(1700.0)
                .friction(0.0)
                .restitution(cfg.restitution),
        )
    };
    let white = ball(&mut world, s.white);
    let black = ball(&mut world, s.black);
    let cue = world.insert(
        RigidBodyBuilder::kinematic_position_based().pose(Pose::from_parts(
            s.cue_center(),
            Quat::from_rotation_z(s.yaw),
        )),
        ColliderBuilder::cuboid(CUE_HALF.x, CUE_HALF.y, CUE_HALF.z)
            .friction(0.0)
            .restitution(cfg.restitution),
    );
    (world, Handles { cue, white, black })
}
