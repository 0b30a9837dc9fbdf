//! One small trait for everything a person (or the scripted expert playing
//! one) intervenes with, and the mapping from a device's raw axes and
//! buttons to what the actor needs each control tick.
//!
//! Hardware devices report raw axes in [-1, 1] and buttons; a [`Mapping`]
//! (from config) turns them into a [`DeviceInput`]: engaged or not, a
//! Cartesian twist and a gripper command, and the label and e-stop buttons.
//! How engagement works is the part users of other stacks found confusing,
//! so it is one explicit setting, [`EngageMode`]:
//!
//! - `hold`: engaged while the engage button is held down (SpaceMouse,
//!   gamepad; a dead-man switch: let go and the policy acts again).
//! - `toggle`: each press of the engage button flips engaged on or off (any
//!   device; the only button mode a terminal keyboard can do, since
//!   terminals report presses but not releases).
//! - `motion`: engaged while any mapped axis is outside the dead zone (the
//!   HIL-SERL SpaceMouse convention: touch the knob and you have control).

use serde::{Deserialize, Serialize};

use crate::HilError;

/// Cartesian twist components, in order.
pub const TWIST: [&str; 6] = ["x", "y", "z", "roll", "pitch", "yaw"];

/// A manual episode label.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Label {
    /// End the episode now as a success (overrides the detector).
    Success,
    /// End the episode now as a failure.
    Failure,
    /// Throw the episode away: nothing of it reaches the replay.
    Discard,
}

/// What a device says at one control tick.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DeviceInput {
    /// The person has control this tick.
    pub engaged: bool,
    /// Cartesian command `[x, y, z, roll, pitch, yaw]`, each in [-1, 1].
    pub twist: [f32; 6],
    /// Gripper command in [-1, 1] (the env's convention; cube-pick: +1 closes).
    pub gripper: f32,
    /// A device that speaks the env's action space directly (the scripted
    /// expert, a leader arm): used as is instead of the twist.
    pub action: Option<Vec<f32>>,
    /// A label button was pressed this tick.
    pub label: Option<Label>,
    /// The e-stop was pressed: halt now.
    pub estop: bool,
}

/// What the actor shows the device each tick: the observation, and the
/// simulator itself where there is one (the scripted expert reads its
/// privileged state; hardware ignores both).
pub struct World<'a> {
    pub observation: &'a expo_core::Observation,
    pub sim: Option<&'a dyn std::any::Any>,
}

/// What a device is told when an episode starts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeStart {
    /// The actor's episode number.
    pub index: u64,
    /// The run's online steps so far.
    pub online_steps: u64,
    /// The run's last online episodes (the simulated human's window) ...
    pub recent_episodes: u32,
    /// ... and how many of them the policy failed (no success, or a person
    /// stepped in).
    pub recent_failures: u32,
    /// Steps a person controlled over the run so far.
    pub human_steps: u64,
}

/// An intervention device, polled once per control tick.
pub trait Device: Send {
    /// A short name for logs (`spacemouse`, `gamepad`, `keyboard`, `expert`).
    fn name(&self) -> &str;
    /// Called when an episode starts.
    fn begin_episode(&mut self, _start: &EpisodeStart) -> Result<(), HilError> {
        Ok(())
    }
    /// Everything the device said since the last tick; never blocks for
    /// more than a millisecond or so.
    fn tick(&mut self, world: &World<'_>) -> Result<DeviceInput, HilError>;
    /// Whether a person watched this episode (the simulated human watches
    /// some episodes only; a person at a device always does).
    fn watching(&self) -> bool {
        true
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EngageMode {
    Hold,
    Toggle,
    Motion,
}

/// One twist component from one raw axis.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisMap {
    /// Which raw axis (the device's numbering).
    pub axis: usize,
    /// Multiplies the axis (negative flips it); the result is clamped to [-1, 1].
    #[serde(default = "one")]
    pub scale: f32,
}

fn one() -> f32 {
    1.0
}

/// How the gripper is commanded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "kebab-case")]
pub enum GripperMap {
    /// Held buttons: `close` gives +1, `open` gives -1, neither 0.
    Buttons { close: usize, open: usize },
    /// Each press of `button` flips between closed (+1) and open (-1).
    Toggle { button: usize },
    /// A raw axis, scaled like a twist axis.
    Axis { axis: usize, scale: f32 },
}

/// A device's raw axes and buttons -> [`DeviceInput`]. Every field has a
/// default per device kind (see each device's `default_mapping`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MappingConfig {
    /// Twist components by name (`x`, `y`, `z`, `roll`, `pitch`, `yaw`);
    /// those not listed stay 0.
    pub twist: std::collections::BTreeMap<String, AxisMap>,
    /// Raw axis magnitudes below this count as 0 (then the rest is
    /// rescaled so the output still reaches 1).
    pub dead_zone: f32,
    pub engage: EngageMode,
    /// The engage button (`hold` and `toggle`).
    pub engage_button: Option<usize>,
    pub gripper: Option<GripperMap>,
    pub success_button: Option<usize>,
    pub failure_button: Option<usize>,
    pub discard_button: Option<usize>,
    pub estop_button: Option<usize>,
}

impl MappingConfig {
    pub fn validate(&self) -> Result<(), HilError> {
        let bad = |m: String| Err(HilError::Config(m));
        for name in self.twist.keys() {
            if !TWIST.contains(&name.as_str()) {
                return bad(format!(
                    "mapping.twist.{name}: unknown component, expected one of {TWIST:?}"
                ));
            }
        }
        for (name, a) in &self.twist {
            if !a.scale.is_finite() {
                return bad(format!("mapping.twist.{name}.scale must be finite"));
            }
        }
        if !(0.0..1.0).contains(&self.dead_zone) {
            return bad(format!(
                "mapping.dead_zone must be in [0, 1), got {}",
                self.dead_zone
            ));
        }
        match (self.engage, self.engage_button) {
            (EngageMode::Hold | EngageMode::Toggle, None) => bad(format!(
                "mapping.engage = {:?} needs mapping.engage_button",
                self.engage
            )
            .to_lowercase()),
            (EngageMode::Motion, _) if self.twist.is_empty() => {
                bad("mapping.engage = motion needs at least one mapped twist axis".into())
            }
            _ => Ok(()),
        }
    }
}

/// Raw device state: axes in [-1, 1] and buttons, as last reported.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawState {
    pub axes: Vec<f32>,
    pub buttons: Vec<bool>,
}

impl RawState {
    pub fn axis(&self, i: usize) -> f32 {
        self.axes.get(i).copied().unwrap_or(0.0)
    }

    pub fn button(&self, i: usize) -> bool {
        self.buttons.get(i).copied().unwrap_or(false)
    }

    pub fn set_axis(&mut self, i: usize, v: f32) {
        if self.axes.len() <= i {
            self.axes.resize(i + 1, 0.0);
        }
        self.axes[i] = v;
    }

    pub fn set_button(&mut self, i: usize, down: bool) {
        if self.buttons.len() <= i {
            self.buttons.resize(i + 1, false);
        }
        self.buttons[i] = down;
    }
}

/// The stateful part of a mapping: toggles and button edges.
#[derive(Clone, Debug)]
pub struct Mapping {
    cfg: MappingConfig,
    toggled: bool,
    gripper_closed: bool,
    before: RawState,
}

impl Mapping {
    pub fn new(cfg: MappingConfig) -> Result<Self, HilError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            toggled: false,
            gripper_closed: false,
            before: RawState::default(),
        })
    }

    pub fn config(&self) -> &MappingConfig {
        &self.cfg
    }

    /// Drops toggled state (a new episode starts with the policy in control).
    pub fn reset(&mut self) {
        self.toggled = false;
    }

    fn pressed(&self, now: &RawState, b: Option<usize>) -> bool {
        b.is_some_and(|b| now.button(b) && !self.before.button(b))
    }

    fn shaped(&self, v: f32) -> f32 {
        let v = if v.is_finite() {
            v.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let dz = self.cfg.dead_zone;
        if v.abs() <= dz {
            0.0
        } else {
            v.signum() * (v.abs() - dz) / (1.0 - dz)
        }
    }

    /// The input for this tick from the raw state now.
    pub fn apply(&mut self, now: &RawState) -> DeviceInput {
        let mut twist = [0.0f32; 6];
        for (name, m) in &self.cfg.twist {
            if let Some(k) = TWIST.iter().position(|t| t == name) {
                twist[k] = (self.shaped(now.axis(m.axis)) * m.scale).clamp(-1.0, 1.0);
            }
        }
        if self.pressed(now, self.cfg.engage_button) {
            self.toggled = !self.toggled;
        }
        let engaged = match self.cfg.engage {
            EngageMode::Hold => self.cfg.engage_button.is_some_and(|b| now.button(b)),
            EngageMode::Toggle => self.toggled,
            EngageMode::Motion => twist.iter().any(|v| *v != 0.0),
        };
        let gripper = match &self.cfg.gripper {
            None => 0.0,
            Some(GripperMap::Buttons { close, open }) => {
                f32::from(u8::from(now.button(*close))) - f32::from(u8::from(now.button(*open)))
            }
            Some(GripperMap::Toggle { button }) => {
                if self.pressed(now, Some(*button)) {
                    self.gripper_closed = !self.gripper_closed;
                }
                if self.gripper_closed {
                    1.0
                } else {
                    -1.0
                }
            }
            Some(GripperMap::Axis { axis, scale }) => {
                (self.shaped(now.axis(*axis)) * scale).clamp(-1.0, 1.0)
            }
        };
        let label = if self.pressed(now, self.cfg.discard_button) {
            Some(Label::Discard)
        } else if self.pressed(now, self.cfg.failure_button) {
            Some(Label::Failure)
        } else if self.pressed(now, self.cfg.success_button) {
            Some(Label::Success)
        } else {
            None
        };
        // The e-stop is level-triggered: held or pressed, it halts.
        let estop = self.cfg.estop_button.is_some_and(|b| now.button(b));
        self.before = now.clone();
        DeviceInput {
            engaged,
            twist,
            gripper,
            action: None,
            label,
            estop,
        }
    }
}

/// Which env action dimension takes which command.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionSource {
    /// A twist component by name (`x` ... `yaw`).
    Twist(String),
    Gripper,
    Zero,
}

/// A device's command -> the env's action vector: one source per action
/// dimension, with a scale. cube-pick: `[x, y, z, yaw, gripper]`; gym-hil's
/// PandaPickCube: `[x, y, z, gripper]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionMap {
    pub dims: Vec<ActionSource>,
    /// Per dimension; missing entries are 1.
    #[serde(default)]
    pub scale: Vec<f32>,
}

impl Default for ActionMap {
    fn default() -> Self {
        Self::cube_pick()
    }
}

impl ActionMap {
    /// cube-pick's `[vx, vy, vz, yaw_rate, grip]`.
    pub fn cube_pick() -> Self {
        let t = |s: &str| ActionSource::Twist(s.into());
        Self {
            dims: vec![t("x"), t("y"), t("z"), t("yaw"), ActionSource::Gripper],
            scale: Vec::new(),
        }
    }

    pub fn validate(&self, action_dim: usize) -> Result<(), HilError> {
        if self.dims.len() != action_dim {
            return Err(HilError::Config(format!(
                "action_map has {} dimensions, the env's action has {action_dim}",
                self.dims.len()
            )));
        }
        for d in &self.dims {
            if let ActionSource::Twist(name) = d {
                if !TWIST.contains(&name.as_str()) {
                    return Err(HilError::Config(format!(
                        "action_map: unknown twist component {name}, expected one of {TWIST:?}"
                    )));
                }
            }
        }
        if self.scale.len() > self.dims.len() || self.scale.iter().any(|s| !s.is_finite()) {
            return Err(HilError::Config(
                "action_map.scale: at most one finite value per dimension".into(),
            ));
        }
        Ok(())
    }

    /// The env action for an engaged input.
    pub fn action(&self, input: &DeviceInput) -> Vec<f32> {
        if let Some(a) = &input.action {
            return a.clone();
        }
        self.dims
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let v = match d {
                    ActionSource::Twist(name) => TWIST
                        .iter()
                        .position(|t| t == name)
                        .map_or(0.0, |k| input.twist[k]),
                    ActionSource::Gripper => input.gripper,
                    ActionSource::Zero => 0.0,
                };
                v * self.scale.get(i).copied().unwrap_or(1.0)
            })
            .collect()
    }
}
