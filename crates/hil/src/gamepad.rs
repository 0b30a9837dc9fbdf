//! A gamepad over the Linux joystick API (`/dev/input/js*`).
//!
//! Each event is 8 bytes: `u32` time (ms), `i16` value, `u8` type (1
//! button, 2 axis; `| 0x80` for the initial state the kernel sends on
//! open), `u8` number. Axes are scaled to [-1, 1].
//!
//! Default mapping, for the Xbox layout of Linux's xpad driver (axes: 0 left
//! x, 1 left y, 2 left trigger, 3 right x, 4 right y, 5 right trigger;
//! buttons: 0 A, 1 B, 2 X, 3 Y, 4 LB, 5 RB, 6 back, 7 start): hold RB to
//! intervene; left stick moves in x/y, right stick y moves in z and right
//! stick x turns (yaw); A toggles the gripper; Y labels success, B failure,
//! X discards; back is the e-stop.

use std::collections::BTreeMap;
use std::path::Path;

use crate::device::{
    AxisMap, Device, DeviceInput, EngageMode, GripperMap, Mapping, MappingConfig, RawState, World,
};
use crate::source::{DeviceFile, Source};
use crate::HilError;

pub const EVENT_BYTES: usize = 8;
const BUTTON: u8 = 0x01;
const AXIS: u8 = 0x02;
const INIT: u8 = 0x80;

pub fn default_mapping() -> MappingConfig {
    let m = |axis, scale| AxisMap { axis, scale };
    let twist: BTreeMap<String, AxisMap> = [
        ("x", m(1, -1.0)),
        ("y", m(0, -1.0)),
        ("z", m(4, -1.0)),
        ("yaw", m(3, -1.0)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    MappingConfig {
        twist,
        dead_zone: 0.15,
        engage: EngageMode::Hold,
        engage_button: Some(5),
        gripper: Some(GripperMap::Toggle { button: 0 }),
        success_button: Some(3),
        failure_button: Some(1),
        discard_button: Some(2),
        estop_button: Some(6),
    }
}

/// Applies the events in one read (a multiple of 8 bytes; a torn tail is
/// ignored). Returns how many events were applied.
pub fn apply_events(state: &mut RawState, bytes: &[u8]) -> usize {
    let mut n = 0;
    for e in bytes.chunks_exact(EVENT_BYTES) {
        let value = i16::from_le_bytes([e[4], e[5]]);
        let (kind, number) = (e[6] & !INIT, usize::from(e[7]));
        match kind {
            BUTTON => state.set_button(number, value != 0),
            AXIS => state.set_axis(number, (f32::from(value) / 32767.0).clamp(-1.0, 1.0)),
            _ => continue,
        }
        n += 1;
    }
    n
}

/// Encodes one event (recordings and tests).
pub fn event(time_ms: u32, value: i16, button: bool, number: u8) -> [u8; EVENT_BYTES] {
    let mut e = [0u8; EVENT_BYTES];
    e[..4].copy_from_slice(&time_ms.to_le_bytes());
    e[4..6].copy_from_slice(&value.to_le_bytes());
    e[6] = if button { BUTTON } else { AXIS };
    e[7] = number;
    e
}

pub struct Gamepad<S: Source> {
    source: S,
    raw: RawState,
    mapping: Mapping,
}

impl Gamepad<DeviceFile> {
    /// Opens `path` (default `/dev/input/js0`).
    pub fn open(path: Option<&Path>, mapping: MappingConfig) -> Result<Self, HilError> {
        let path = path.unwrap_or(Path::new("/dev/input/js0"));
        Self::new(DeviceFile::open(path)?, mapping)
    }
}

impl<S: Source> Gamepad<S> {
    pub fn new(source: S, mapping: MappingConfig) -> Result<Self, HilError> {
        Ok(Self {
            source,
            raw: RawState::default(),
            mapping: Mapping::new(mapping)?,
        })
    }
}

impl<S: Source> Device for Gamepad<S> {
    fn name(&self) -> &str {
        "gamepad"
    }

    fn begin_episode(&mut self, _start: &crate::EpisodeStart) -> Result<(), HilError> {
        self.mapping.reset();
        Ok(())
    }

    fn tick(&mut self, _world: &World<'_>) -> Result<DeviceInput, HilError> {
        for read in self.source.drain()? {
            apply_events(&mut self.raw, &read);
        }
        Ok(self.mapping.apply(&self.raw))
    }
}
