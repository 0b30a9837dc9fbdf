//! Insert: the gripper holds a square peg from the start and must push it
//! into a square hole with tight clearance, the simulated counterpart of the
//! paper's Flower Insert (the gripper stays closed; the robot starts at a
//! random pose). The hole also moves a little (+-3 cm) at every reset: with
//! a fixed hole the policy could aim from its proprioception alone, and
//! imitation of 10 demonstrations already scored 30/30.
//!
//! The peg is held rigidly, so the task needs no dynamics: each control
//! tick is split into substeps, and a substep's motion is kept only where
//! the peg does not pass into the block; otherwise the largest part of it
//! that keeps the peg out (sliding on the block's top or along a wall of
//! the hole) is taken. A peg a few millimetres or degrees off the hole rests
//! on the block's top; one in the hole is held by its walls.

use std::collections::BTreeMap;
use std::path::Path;

use expo_core::{
    Action, ActionSpec, CameraSpec, Env, EnvError, Observation, ObservationSpec, Transition,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, SideCamera};
use crate::cube_pick::{gripper_boxes, scene_with, side_camera, wrap_quarter, wrist_camera_at};
use crate::render::{self, BoxPrim, Scene};
use crate::task::{ExpertPlan, ScriptedTask};

const PEG_COLOR: Vec3 = Vec3::new(0.20, 0.68, 0.30);
const BLOCK_COLOR: Vec3 = Vec3::new(0.86, 0.84, 0.78);
/// How far the peg's top reaches in between the fingers, metres.
const PEG_IN_FINGERS: f32 = 0.02;
/// The wrist turns within +-90 degrees.
const YAW_LIMIT: f32 = std::f32::consts::FRAC_PI_2;
/// Highest peg-tip height, metres.
const TIP_Z_MAX: f32 = 0.25;
/// The peg's tip may move this far past the start area.
const REACH_MARGIN: f32 = 0.06;

/// The insert task's configuration. Every field has a default; a TOML file
/// overrides any subset, and unknown fields are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InsertConfig {
    /// Side of both square camera images, in pixels (16..=224).
    pub image_size: u32,
    /// Render the two cameras (off only for benchmarks).
    pub render: bool,
    /// Control ticks per second; each action is held for one tick.
    pub control_hz: u32,
    /// Collision substeps per control tick.
    pub substeps: u32,
    /// Episode length limit in control ticks (then `truncated`).
    pub time_limit: u32,
    /// Half the side of the peg's square cross-section, metres.
    pub peg_half: f32,
    /// Length of the peg below the fingertips, metres.
    pub peg_length: f32,
    /// Gap between peg and hole on each side, metres.
    pub clearance: f32,
    /// Half the side of the square block that holds the hole, metres.
    pub block_half: f32,
    /// Height of the block (the hole goes through it), metres.
    pub block_height: f32,
    /// Where the hole's centre is on the table (the middle of its range),
    /// metres.
    pub hole: [f32; 2],
    /// The hole (with its block) is placed uniformly within +-this of
    /// `hole` in x and y at reset, metres: the policy must find it by eye.
    pub hole_range: f32,
    /// Success: the peg's tip this far below the block's top, metres.
    pub insert_depth: f32,
    /// Half-extent of the square area (around the hole) where the peg's tip
    /// starts, metres.
    pub start_half: f32,
    /// Lowest and highest start height of the peg's tip, metres.
    pub start_height: [f32; 2],
    /// The start yaw is uniform in +-this, radians.
    pub start_yaw: f32,
    /// Tip speed at action 1.0, m/s.
    pub max_speed: f32,
    /// Yaw rate at action 1.0, rad/s.
    pub max_yaw_rate: f32,
    pub side_camera: SideCamera,
    /// Append the episode clock, `ticks / time_limit`, to the proprio as a
    /// fifth entry named `clock` (as pool-shot's `clock`: without it a peg
    /// resting on the block's top is the same state at every tick).
    pub clock: bool,
}

impl Default for InsertConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            render: true,
            control_hz: 10,
            substeps: 20,
            time_limit: 60,
            peg_half: 0.012,
            peg_length: 0.07,
            clearance: 0.002,
            block_half: 0.05,
            block_height: 0.05,
            hole: [0.0, 0.0],
            hole_range: 0.03,
            insert_depth: 0.03,
            start_half: 0.12,
            start_height: [0.10, 0.18],
            start_yaw: 0.5,
            max_speed: 0.15,
            max_yaw_rate: 1.5,
            side_camera: SideCamera::default(),
            clock: false,
        }
    }
}

impl InsertConfig {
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

    /// Half the side of the hole, metres.
    pub fn hole_half(&self) -> f32 {
        self.peg_half + self.clearance
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.camera_specs()?;
        crate::config::validate_side_camera(&self.side_camera)?;
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.control_hz == 0 || self.substeps == 0 || self.time_limit == 0 {
            return bad("insert: control_hz, substeps and time_limit must be >= 1".into());
        }
        let positive = [
            ("peg_half", self.peg_half),
            ("peg_length", self.peg_length),
            ("clearance", self.clearance),
            ("block_half", self.block_half),
            ("block_height", self.block_height),
            ("insert_depth", self.insert_depth),
            ("start_half", self.start_half),
            ("max_speed", self.max_speed),
            ("max_yaw_rate", self.max_yaw_rate),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("insert.{name} must be a positive number, got {v}"));
            }
        }
        if !(self.start_yaw.is_finite() && (0.0..=YAW_LIMIT).contains(&self.start_yaw)) {
            return bad(format!(
                "insert.start_yaw must be in [0, pi/2], got {}",
                self.start_yaw
            ));
        }
        if self.block_half < self.hole_half() + 0.01 {
            return bad(format!(
                "insert.block_half ({}) must leave at least 1 cm of block around the hole \
                 (peg_half + clearance = {})",
                self.block_half,
                self.hole_half()
            ));
        }
        if self.insert_depth >= self.block_height || self.peg_length <= self.block_height {
            return bad(format!(
                "insert: need insert_depth ({}) < block_height ({}) < peg_length ({})",
                self.insert_depth, self.block_height, self.peg_length
            ));
        }
        let [lo, hi] = self.start_height;
        if !(lo.is_finite()
            && hi.is_finite()
            && lo > self.block_height
            && lo <= hi
            && hi <= TIP_Z_MAX)
        {
            return bad(format!(
                "insert.start_height must be [low, high] with block_height ({}) < low <= high <= {TIP_Z_MAX}, got {:?}",
                self.block_height, self.start_height
            ));
        }
        if !(self.hole_range.is_finite() && (0.0..=0.05).contains(&self.hole_range)) {
            return bad(format!(
                "insert.hole_range must be in [0, 0.05] m, got {}",
                self.hole_range
            ));
        }
        if !self.hole.iter().all(|v| v.is_finite() && v.abs() <= 0.1) {
            return bad(format!(
                "insert.hole must lie within 0.1 m of the plate's centre, got {:?}",
                self.hole
            ));
        }
        Ok(())
    }
}

/// The task's privileged state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InsertState {
    /// Centre of the peg's lower face.
    pub tip: Vec3,
    pub yaw: f32,
    /// Where the hole's centre is.
    pub hole: [f32; 2],
}

/// The insert environment.
pub struct Insert {
    cfg: InsertConfig,
    obs_spec: ObservationSpec,
    action_spec: ActionSpec,
    state: InsertState,
    ticks: u32,
    active: bool,
}

impl Insert {
    pub fn new(cfg: InsertConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let cameras = if cfg.render {
            cfg.camera_specs()?
        } else {
            Vec::new()
        };
        let proprio_names =
            crate::config::proprio_names(&["tip_x", "tip_y", "tip_z", "yaw"], cfg.clock);
        let obs_spec = ObservationSpec {
            cameras,
            proprio_dim: proprio_names.len(),
            proprio_names,
        };
        let action_spec = ActionSpec::symmetric_unit(&["vx", "vy", "vz", "yaw_rate"]);
        let state = InsertState {
            tip: Vec3::new(0.0, 0.0, cfg.start_height[1]),
            yaw: 0.0,
            hole: cfg.hole,
        };
        Ok(Self {
            cfg,
            obs_spec,
            action_spec,
            state,
            ticks: 0,
            active: false,
        })
    }

    pub fn config(&self) -> &InsertConfig {
        &self.cfg
    }

    pub fn state(&self) -> &InsertState {
        &self.state
    }

    /// Places the peg (for tests and tools). A pose inside the block is an
    /// error.
    pub fn set_state(&mut self, state: InsertState) -> Result<(), EnvError> {
        let before = std::mem::replace(&mut self.state, state);
        if !self.free(state.tip, state.yaw) {
            self.state = before;
            return Err(EnvError::Backend(format!(
                "insert: the peg at {:?} (yaw {}) would be inside the block at {:?}",
                state.tip, state.yaw, state.hole
            )));
        }
        self.ticks = 0;
        self.active = true;
        Ok(())
    }

    /// The peg's lower face in the hole's frame: its four corners (x, y).
    fn corners(&self, tip: Vec3, yaw: f32) -> [[f32; 2]; 4] {
        let (s, c) = yaw.sin_cos();
        let h = self.cfg.peg_half;
        let [hx, hy] = self.state.hole;
        let (x0, y0) = (tip.x - hx, tip.y - hy);
        [[-h, -h], [h, -h], [h, h], [-h, h]].map(|[u, v]| [x0 + c * u - s * v, y0 + s * u + c * v])
    }

    /// Whether the whole peg cross-section lies inside the hole.
    pub fn in_hole_footprint(&self, tip: Vec3, yaw: f32) -> bool {
        let q = self.cfg.hole_half();
        self.corners(tip, yaw)
            .iter()
            .all(|[x, y]| x.abs() <= q && y.abs() <= q)
    }

    /// Whether the peg's cross-section overlaps the block's square (a
    /// separating-axis test between two squares).
    fn over_block(&self, tip: Vec3, yaw: f32) -> bool {
        let b = self.cfg.block_half;
        let corners = self.corners(tip, yaw);
        // The block's axes.
        for axis in 0..2 {
            let (lo, hi) = corners.iter().fold((f32::MAX, f32::MIN), |(lo, hi), p| {
                (lo.min(p[axis]), hi.max(p[axis]))
            });
            if lo > b || hi < -b {
                return false;
            }
        }
        // The peg's axes.
        let (s, c) = yaw.sin_cos();
        let [hx, hy] = self.state.hole;
        let centre = [tip.x - hx, tip.y - hy];
        for axis in [[c, s], [-s, c]] {
            let proj = |p: [f32; 2]| p[0] * axis[0] + p[1] * axis[1];
            let peg_mid = proj(centre);
            let reach = b * (axis[0].abs() + axis[1].abs());
            if (peg_mid).abs() > self.cfg.peg_half + reach {
                return false;
            }
        }
        true
    }

    /// Whether the peg at this pose is clear of the block and the table.
    pub fn free(&self, tip: Vec3, yaw: f32) -> bool {
        if tip.z < 0.0 {
            return false;
        }
        tip.z >= self.cfg.block_height
            || self.in_hole_footprint(tip, yaw)
            || !self.over_block(tip, yaw)
    }

    /// The peg is in the hole with its tip `insert_depth` below the top.
    pub fn inserted(&self) -> bool {
        let s = &self.state;
        s.tip.z <= self.cfg.block_height - self.cfg.insert_depth
            && self.in_hole_footprint(s.tip, s.yaw)
    }

    fn reach(&self) -> f32 {
        self.cfg.start_half + REACH_MARGIN
    }

    /// One substep: the commanded motion, or its largest part that keeps
    /// the peg free (sliding on a surface), or none.
    fn substep(&mut self, vel: Vec3, yaw_rate: f32, dt: f32) {
        let s = self.state;
        let reach = self.reach();
        let [hx, hy] = self.cfg.hole;
        let d = vel * dt;
        let dyaw = yaw_rate * dt;
        let z = Vec3::Z * d.z;
        let (x, y) = (Vec3::X * d.x, Vec3::Y * d.y);
        let candidates = [
            (d, dyaw),
            (x + y, dyaw),
            (z, dyaw),
            (x + y + z, 0.0),
            (x + y, 0.0),
            (x + z, 0.0),
            (y + z, 0.0),
            (z, 0.0),
            (x, 0.0),
            (y, 0.0),
            (Vec3::ZERO, dyaw),
        ];
        for (m, r) in candidates {
            let mut tip = s.tip + m;
            tip.x = tip.x.clamp(hx - reach, hx + reach);
            tip.y = tip.y.clamp(hy - reach, hy + reach);
            tip.z = tip.z.min(TIP_Z_MAX);
            let yaw = (s.yaw + r).clamp(-YAW_LIMIT, YAW_LIMIT);
            if self.free(tip, yaw) {
                self.state = InsertState { tip, yaw, ..s };
                return;
            }
        }
    }

    pub fn observe(&self) -> Observation {
        let s = &self.state;
        let mut cameras = BTreeMap::new();
        if self.cfg.render {
            let scene = self.scene();
            let n = self.cfg.image_size;
            let fingertips = s.tip + Vec3::Z * (self.cfg.peg_length - PEG_IN_FINGERS);
            let side = render::render(&scene, &side_camera(&self.cfg.side_camera), n, n);
            let wrist = render::render(&scene, &wrist_camera_at(fingertips, s.yaw), n, n);
            cameras.insert("side".to_string(), side);
            cameras.insert("wrist".to_string(), wrist);
        }
        let mut proprio = vec![s.tip.x, s.tip.y, s.tip.z, s.yaw];
        if self.cfg.clock {
            proprio.push(crate::config::clock(self.ticks, self.cfg.time_limit));
        }
        Observation { cameras, proprio }
    }

    /// The scene as drawn: the block as four walls around the hole, the peg,
    /// and the gripper closed on the peg's top.
    pub fn scene(&self) -> Scene {
        let c = &self.cfg;
        let s = &self.state;
        let (q, b, h) = (c.hole_half(), c.block_half, c.block_height * 0.5);
        let [hx, hy] = s.hole;
        let wall = |dx: f32, dy: f32, half: Vec3| BoxPrim {
            center: Vec3::new(hx + dx, hy + dy, h),
            rotation: Quat::IDENTITY,
            half,
            color: BLOCK_COLOR,
        };
        let side = (b + q) * 0.5;
        let mut boxes = vec![
            wall(side, 0.0, Vec3::new((b - q) * 0.5, b, h)),
            wall(-side, 0.0, Vec3::new((b - q) * 0.5, b, h)),
            wall(0.0, side, Vec3::new(q, (b - q) * 0.5, h)),
            wall(0.0, -side, Vec3::new(q, (b - q) * 0.5, h)),
            BoxPrim {
                center: s.tip + Vec3::Z * (c.peg_length * 0.5),
                rotation: Quat::from_rotation_z(s.yaw),
                half: Vec3::new(c.peg_half, c.peg_half, c.peg_length * 0.5),
                color: PEG_COLOR,
            },
        ];
        let fingertips = s.tip + Vec3::Z * (c.peg_length - PEG_IN_FINGERS);
        boxes.extend(gripper_boxes(fingertips, s.yaw, 2.0 * c.peg_half));
        scene_with(boxes)
    }
}

/// Hover height of the peg's tip above the block's top before descending.
const HOVER_ABOVE: f32 = 0.03;
/// Proportional gains, 1/s.
const GAIN_POS: f32 = 8.0;
const GAIN_YAW: f32 = 8.0;

impl ScriptedTask for Insert {
    /// Rise clear of the block, travel above the hole while turning the peg
    /// square to it, then descend, centring all the way down.
    fn expert_plan(&self) -> ExpertPlan {
        let c = &self.cfg;
        let s = &self.state;
        let speed = |err: f32| (err * GAIN_POS / c.max_speed).clamp(-1.0, 1.0);
        let yaw_err = wrap_quarter(-s.yaw);
        let yaw_cmd = (yaw_err * GAIN_YAW / c.max_yaw_rate).clamp(-1.0, 1.0);
        let dx = s.hole[0] - s.tip.x;
        let dy = s.hole[1] - s.tip.y;
        let dist = dx.hypot(dy);
        let top = c.block_height;
        let in_hole = s.tip.z < top && self.in_hole_footprint(s.tip, s.yaw);
        let aligned = dist < 0.6 * c.clearance && yaw_err.abs() < 0.03;
        let goal = top - c.insert_depth - 0.005;
        if in_hole || aligned {
            return ExpertPlan {
                action: vec![speed(dx), speed(dy), speed(goal - s.tip.z), yaw_cmd],
                on_track: true,
            };
        }
        let resting = s.tip.z < top + 0.005 && self.over_block(s.tip, s.yaw);
        if resting && dist < 3.0 * c.clearance {
            // On the block's top next to the hole: slide over, pressing lightly.
            return ExpertPlan {
                action: vec![speed(dx), speed(dy), -0.2, yaw_cmd],
                on_track: false,
            };
        }
        // Travel only once clear of the block's top (or beside the block).
        let (vx, vy) = if resting {
            (0.0, 0.0)
        } else {
            (speed(dx), speed(dy))
        };
        ExpertPlan {
            action: vec![vx, vy, speed(top + HOVER_ABOVE - s.tip.z), yaw_cmd],
            on_track: false,
        }
    }

    /// 0 far away, 1 above the hole, up to 2 as the aligned peg goes in.
    fn progress(&self) -> f32 {
        let c = &self.cfg;
        let s = &self.state;
        let dist = (s.hole[0] - s.tip.x).hypot(s.hole[1] - s.tip.y);
        let mut p = 1.0 - (dist / 0.2).clamp(0.0, 1.0);
        if self.in_hole_footprint(s.tip, s.yaw) {
            let span = HOVER_ABOVE + c.insert_depth;
            p += ((c.block_height + HOVER_ABOVE - s.tip.z) / span).clamp(0.0, 1.0);
        }
        p
    }

    fn progress_max(&self) -> f32 {
        2.0
    }

    /// In the hole and `share` of the insertion depth down.
    fn secured(&self, share: f32) -> bool {
        let c = &self.cfg;
        let s = &self.state;
        s.tip.z < c.block_height - share * c.insert_depth
            && s.tip.z < c.block_height
            && self.in_hole_footprint(s.tip, s.yaw)
    }
}

impl Env for Insert {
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
        let w = c.start_half;
        let [lo, hi] = c.start_height;
        let j = c.hole_range;
        let hole = if j > 0.0 {
            [
                c.hole[0] + rng.random_range(-j..j),
                c.hole[1] + rng.random_range(-j..j),
            ]
        } else {
            c.hole
        };
        let tip = Vec3::new(
            c.hole[0] + rng.random_range(-w..w),
            c.hole[1] + rng.random_range(-w..w),
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            },
        );
        let yaw = if c.start_yaw > 0.0 {
            rng.random_range(-c.start_yaw..c.start_yaw)
        } else {
            0.0
        };
        // A start above the block's footprint is above its top (the start
        // heights are), so every start is free.
        self.set_state(InsertState { tip, yaw, hole })?;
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
        let dt = 1.0 / (self.cfg.control_hz * self.cfg.substeps) as f32;
        for _ in 0..self.cfg.substeps {
            self.substep(vel, yaw_rate, dt);
        }
        self.ticks += 1;
        let success = self.inserted();
        let truncated = !success && self.ticks >= self.cfg.time_limit;
        if success || truncated {
            self.active = false;
        }
        Ok(Transition {
            observation: self.observe(),
            reward: if success { 1.0 } else { 0.0 },
            terminated: success,
            truncated,
            success,
        })
    }

    fn sim(&self) -> Option<&dyn std::any::Any> {
        Some(self)
    }
}
