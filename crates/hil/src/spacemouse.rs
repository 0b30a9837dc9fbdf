//! 3Dconnexion SpaceMouse over Linux hidraw (no driver, no spacenavd).
//!
//! HID input reports, all little-endian i16 axes of about +-350 at full
//! deflection:
//! - report 1: translation x, y, z (bytes 1..7); newer devices (SpaceMouse
//!   Compact, Wireless) append rotation rx, ry, rz (bytes 7..13);
//! - report 2: rotation rx, ry, rz (bytes 1..7), on older devices;
//! - report 3: the buttons as a bitmask (byte 1 upward).
//!
//! Raw axes are `[tx, ty, tz, rx, ry, rz]` scaled to [-1, 1] by
//! `full_scale`; buttons are `[left, right, ...]`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::device::{
    AxisMap, Device, DeviceInput, EngageMode, GripperMap, Mapping, MappingConfig, RawState, World,
};
use crate::source::{DeviceFile, Source};
use crate::HilError;

/// USB vendor ids of 3Dconnexion devices (Logitech's era and their own).
const VENDORS: [&str; 2] = ["0000046D", "0000256F"];

/// Raw axis magnitude at full deflection.
pub const FULL_SCALE: f32 = 350.0;

/// The HIL-SERL convention: touch the knob and you have control; left
/// button closes the gripper, right opens it. Axis signs follow the
/// device's frame to a right-handed robot base frame (y and z flipped).
pub fn default_mapping() -> MappingConfig {
    let m = |axis, scale| AxisMap { axis, scale };
    let twist: BTreeMap<String, AxisMap> = [
        ("x", m(0, 1.0)),
        ("y", m(1, -1.0)),
        ("z", m(2, -1.0)),
        ("roll", m(3, -1.0)),
        ("pitch", m(4, -1.0)),
        ("yaw", m(5, 1.0)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    MappingConfig {
        twist,
        dead_zone: 0.1,
        engage: EngageMode::Motion,
        engage_button: None,
        gripper: Some(GripperMap::Buttons { close: 0, open: 1 }),
        success_button: None,
        failure_button: None,
        discard_button: None,
        estop_button: None,
    }
}

fn i16_at(r: &[u8], i: usize) -> Option<f32> {
    Some(f32::from(i16::from_le_bytes([*r.get(i)?, *r.get(i + 1)?])))
}

/// Applies one HID report to the raw state. Unknown or short reports are
/// ignored (devices send vendor reports we do not use); returns whether
/// the report was understood.
pub fn apply_report(state: &mut RawState, report: &[u8], full_scale: f32) -> bool {
    let axis = |i| i16_at(report, i).map(|v| (v / full_scale).clamp(-1.0, 1.0));
    match report.first() {
        Some(1) => {
            let (Some(x), Some(y), Some(z)) = (axis(1), axis(3), axis(5)) else {
                return false;
            };
            for (k, v) in [x, y, z].into_iter().enumerate() {
                state.set_axis(k, v);
            }
            if let (Some(a), Some(b), Some(c)) = (axis(7), axis(9), axis(11)) {
                for (k, v) in [a, b, c].into_iter().enumerate() {
                    state.set_axis(3 + k, v);
                }
            }
            true
        }
        Some(2) => {
            let (Some(a), Some(b), Some(c)) = (axis(1), axis(3), axis(5)) else {
                return false;
            };
            for (k, v) in [a, b, c].into_iter().enumerate() {
                state.set_axis(3 + k, v);
            }
            true
        }
        Some(3) if report.len() >= 2 => {
            for (byte, bits) in report[1..].iter().enumerate() {
                for bit in 0..8 {
                    state.set_button(byte * 8 + bit, bits & (1 << bit) != 0);
                }
            }
            true
        }
        _ => false,
    }
}

/// The first hidraw node whose USB vendor is 3Dconnexion's.
pub fn find_hidraw() -> Result<PathBuf, HilError> {
    let sys = Path::new("/sys/class/hidraw");
    let entries = std::fs::read_dir(sys).map_err(|e| HilError::Io {
        what: format!("list {}", sys.display()),
        source: e,
    })?;
    let mut names: Vec<String> = entries
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for name in names {
        let uevent = sys.join(&name).join("device/uevent");
        let Ok(text) = std::fs::read_to_string(&uevent) else {
            continue;
        };
        let hid_id = text.lines().find_map(|l| l.strip_prefix("HID_ID="));
        if hid_id.is_some_and(|id| VENDORS.iter().any(|v| id.to_uppercase().contains(v))) {
            return Ok(Path::new("/dev").join(name));
        }
    }
    Err(HilError::NotFound(
        "no 3Dconnexion device among /sys/class/hidraw/*: plug it in, or pass its \
         /dev/hidrawN path"
            .into(),
    ))
}

pub struct SpaceMouse<S: Source> {
    source: S,
    raw: RawState,
    mapping: Mapping,
    full_scale: f32,
}

impl SpaceMouse<DeviceFile> {
    /// Opens `path`, or the first 3Dconnexion hidraw node when `None`.
    pub fn open(path: Option<&Path>, mapping: MappingConfig) -> Result<Self, HilError> {
        let path = match path {
            Some(p) => p.to_path_buf(),
            None => find_hidraw()?,
        };
        Self::new(DeviceFile::open(&path)?, mapping)
    }
}

impl<S: Source> SpaceMouse<S> {
    pub fn new(source: S, mapping: MappingConfig) -> Result<Self, HilError> {
        Ok(Self {
            source,
            raw: RawState {
                axes: vec![0.0; 6],
                buttons: vec![false; 2],
            },
            mapping: Mapping::new(mapping)?,
            full_scale: FULL_SCALE,
        })
    }
}

impl<S: Source> Device for SpaceMouse<S> {
    fn name(&self) -> &str {
        "spacemouse"
    }

    fn begin_episode(&mut self, _start: &crate::EpisodeStart) -> Result<(), HilError> {
        self.mapping.reset();
        Ok(())
    }

    fn tick(&mut self, _world: &World<'_>) -> Result<DeviceInput, HilError> {
        for report in self.source.drain()? {
            apply_report(&mut self.raw, &report, self.full_scale);
        }
        Ok(self.mapping.apply(&self.raw))
    }
}
