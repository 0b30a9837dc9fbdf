//! The keyboard, in the terminal the actor runs in.
//!
//! A terminal reports key presses (and auto-repeats while a key is held)
//! but never releases, so `hold` cannot work here: engaging is `toggle`
//! (space) or `motion` (any movement key), and a movement key moves for
//! `hold_ticks` control ticks after its last press or repeat (long enough
//! to bridge the terminal's initial auto-repeat delay).
//!
//! Keys: `w`/`s` +x/-x, `a`/`d` +y/-y, `r`/`f` +z/-z, `q`/`e` +yaw/-yaw
//! (arrow keys: x and y); space engages or hands back; `g` toggles the
//! gripper; Enter labels success, Backspace failure, Tab discards the
//! episode; Esc or Ctrl-C is the e-stop.
//!
//! Raw state: axes `[x, y, z, roll, pitch, yaw]`; buttons 0 engage, 1
//! gripper, 2 success, 3 failure, 4 discard, 5 e-stop, each down for the one
//! tick its key arrived in.

use std::collections::BTreeMap;

use crate::device::{
    AxisMap, Device, DeviceInput, EngageMode, GripperMap, Mapping, MappingConfig, RawState, World,
};
use crate::source::Source;
use crate::HilError;

pub const ENGAGE: usize = 0;
pub const GRIPPER: usize = 1;
pub const SUCCESS: usize = 2;
pub const FAILURE: usize = 3;
pub const DISCARD: usize = 4;
pub const ESTOP: usize = 5;

pub fn default_mapping() -> MappingConfig {
    let twist: BTreeMap<String, AxisMap> = ["x", "y", "z", "roll", "pitch", "yaw"]
        .iter()
        .enumerate()
        .map(|(axis, k)| (k.to_string(), AxisMap { axis, scale: 1.0 }))
        .collect();
    MappingConfig {
        twist,
        dead_zone: 0.0,
        engage: EngageMode::Toggle,
        engage_button: Some(ENGAGE),
        gripper: Some(GripperMap::Toggle { button: GRIPPER }),
        success_button: Some(SUCCESS),
        failure_button: Some(FAILURE),
        discard_button: Some(DISCARD),
        estop_button: Some(ESTOP),
    }
}

/// What one key means.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Key {
    Axis(usize, f32),
    Button(usize),
}

/// Decodes terminal bytes into keys; unknown bytes are ignored.
fn keys(bytes: &[u8]) -> Vec<Key> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let b = bytes[i];
        i += 1;
        let key = match b {
            b'w' | b'W' => Key::Axis(0, 1.0),
            b's' | b'S' => Key::Axis(0, -1.0),
            b'a' | b'A' => Key::Axis(1, 1.0),
            b'd' | b'D' => Key::Axis(1, -1.0),
            b'r' | b'R' => Key::Axis(2, 1.0),
            b'f' | b'F' => Key::Axis(2, -1.0),
            b'q' | b'Q' => Key::Axis(5, 1.0),
            b'e' | b'E' => Key::Axis(5, -1.0),
            b' ' => Key::Button(ENGAGE),
            b'g' | b'G' => Key::Button(GRIPPER),
            b'\r' | b'\n' => Key::Button(SUCCESS),
            0x7f | 0x08 => Key::Button(FAILURE),
            b'\t' => Key::Button(DISCARD),
            0x03 => Key::Button(ESTOP),
            0x1b => {
                // ESC [ A..D are the arrows; ESC alone is the e-stop.
                if bytes.get(i) == Some(&b'[') {
                    let code = bytes.get(i + 1).copied();
                    i += 2;
                    match code {
                        Some(b'A') => Key::Axis(0, 1.0),
                        Some(b'B') => Key::Axis(0, -1.0),
                        Some(b'C') => Key::Axis(1, -1.0),
                        Some(b'D') => Key::Axis(1, 1.0),
                        _ => continue,
                    }
                } else {
                    Key::Button(ESTOP)
                }
            }
            _ => continue,
        };
        out.push(key);
    }
    out
}

pub struct Keyboard<S: Source> {
    source: S,
    mapping: Mapping,
    hold_ticks: u32,
    /// Per axis: value and ticks left.
    held: [(f32, u32); 6],
}

impl<S: Source> Keyboard<S> {
    pub fn new(source: S, mapping: MappingConfig, hold_ticks: u32) -> Result<Self, HilError> {
        if mapping.engage == EngageMode::Hold {
            return Err(HilError::Config(
                "keyboard: engage = hold cannot work in a terminal, which reports presses \
                 but not releases; use toggle (space) or motion"
                    .into(),
            ));
        }
        Ok(Self {
            source,
            mapping: Mapping::new(mapping)?,
            hold_ticks: hold_ticks.max(1),
            held: [(0.0, 0); 6],
        })
    }
}

impl<S: Source> Device for Keyboard<S> {
    fn name(&self) -> &str {
        "keyboard"
    }

    fn begin_episode(&mut self, _start: &crate::EpisodeStart) -> Result<(), HilError> {
        self.mapping.reset();
        self.held = [(0.0, 0); 6];
        Ok(())
    }

    fn tick(&mut self, _world: &World<'_>) -> Result<DeviceInput, HilError> {
        let mut raw = RawState {
            axes: vec![0.0; 6],
            buttons: vec![false; 6],
        };
        for h in &mut self.held {
            h.1 = h.1.saturating_sub(1);
        }
        for read in self.source.drain()? {
            for key in keys(&read) {
                match key {
                    Key::Axis(a, v) => self.held[a] = (v, self.hold_ticks),
                    Key::Button(b) => raw.set_button(b, true),
                }
            }
        }
        for (a, (v, left)) in self.held.iter().enumerate() {
            if *left > 0 {
                raw.set_axis(a, *v);
            }
        }
        Ok(self.mapping.apply(&raw))
    }
}

/// The controlling terminal in a raw-ish mode (no echo, no line buffering,
/// Ctrl-C as a byte so it reaches the e-stop), read without blocking;
/// restored on drop.
pub struct Terminal {
    saved: libc::termios,
}

impl Terminal {
    pub fn open() -> Result<Self, HilError> {
        // SAFETY: isatty/tcgetattr/tcsetattr on fd 0 with a valid termios.
        unsafe {
            if libc::isatty(0) != 1 {
                return Err(HilError::NotFound(
                    "the keyboard device needs a terminal on stdin".into(),
                ));
            }
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(0, &mut t) != 0 {
                return Err(HilError::Io {
                    what: "read the terminal's settings".into(),
                    source: std::io::Error::last_os_error(),
                });
            }
            let saved = t;
            t.c_lflag &= !(libc::ICANON | libc::ECHO | libc::ISIG);
            t.c_cc[libc::VMIN] = 0;
            t.c_cc[libc::VTIME] = 0;
            if libc::tcsetattr(0, libc::TCSANOW, &t) != 0 {
                return Err(HilError::Io {
                    what: "set the terminal to raw input".into(),
                    source: std::io::Error::last_os_error(),
                });
            }
            Ok(Self { saved })
        }
    }
}

impl Source for Terminal {
    fn drain(&mut self) -> Result<Vec<Vec<u8>>, HilError> {
        let mut out = Vec::new();
        let mut buf = [0u8; 64];
        for _ in 0..64 {
            // SAFETY: reading into a stack buffer of the stated length.
            let n = unsafe { libc::read(0, buf.as_mut_ptr().cast(), buf.len()) };
            match n {
                n if n > 0 => out.push(buf[..n as usize].to_vec()),
                0 => break, // VMIN = 0: nothing pending
                _ => {
                    let e = std::io::Error::last_os_error();
                    match e.kind() {
                        std::io::ErrorKind::WouldBlock => break,
                        std::io::ErrorKind::Interrupted => continue,
                        _ => {
                            return Err(HilError::Io {
                                what: "read the terminal".into(),
                                source: e,
                            })
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

impl Drop for Terminal {
    fn drop(&mut self) {
        // SAFETY: restores the settings read in `open`.
        unsafe {
            libc::tcsetattr(0, libc::TCSANOW, &self.saved);
        }
    }
}
