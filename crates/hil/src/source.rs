//! Where a device's bytes come from: a character device opened without
//! blocking (`/dev/hidraw*`, `/dev/input/js*`, the terminal), or a recorded
//! or synthetic stream replayed tick by tick (tests, `--device-replay`).

use std::collections::VecDeque;
use std::fs::File;
use std::io::{ErrorKind, Read};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use crate::HilError;

/// Everything a device sent since the last call, one entry per `read()`
/// (for HID one report per read; for the joystick API a multiple of its
/// 8-byte events; for a terminal, bytes).
pub trait Source: Send {
    fn drain(&mut self) -> Result<Vec<Vec<u8>>, HilError>;
}

/// A character device read without blocking.
pub struct DeviceFile {
    path: PathBuf,
    file: File,
}

impl DeviceFile {
    pub fn open(path: &Path) -> Result<Self, HilError> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(|e| HilError::Io {
                what: format!(
                    "open {} (is the device plugged in, and readable by this user? \
                     see docs/hil.md for the udev rule)",
                    path.display()
                ),
                source: e,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }
}

impl Source for DeviceFile {
    fn drain(&mut self) -> Result<Vec<Vec<u8>>, HilError> {
        let mut out = Vec::new();
        let mut buf = [0u8; 256];
        // Bounded: a device that floods cannot hold the control tick.
        for _ in 0..1024 {
            match self.file.read(&mut buf) {
                Ok(0) => {
                    return Err(HilError::Disconnected(self.path.display().to_string()));
                }
                Ok(n) => out.push(buf[..n].to_vec()),
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => {
                    return Err(HilError::Io {
                        what: format!("read {}", self.path.display()),
                        source: e,
                    })
                }
            }
        }
        Ok(out)
    }
}

/// A stream replayed tick by tick: tick `k` yields the reads recorded for
/// it; after the last tick nothing more arrives.
#[derive(Clone, Debug, Default)]
pub struct Replay {
    ticks: VecDeque<Vec<Vec<u8>>>,
}

impl Replay {
    pub fn new(ticks: Vec<Vec<Vec<u8>>>) -> Self {
        Self {
            ticks: ticks.into(),
        }
    }

    /// A recording file: one line per tick, each line the reads of that
    /// tick as space-separated hex strings (an empty line: nothing came).
    pub fn parse(text: &str) -> Result<Self, HilError> {
        let mut ticks = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            let mut reads = Vec::new();
            for word in line.split_whitespace() {
                let bytes = hex(word).ok_or_else(|| {
                    HilError::Config(format!(
                        "recording line {}: '{word}' is not an even-length hex string",
                        n + 1
                    ))
                })?;
                reads.push(bytes);
            }
            ticks.push(reads);
        }
        Ok(Self::new(ticks))
    }

    pub fn remaining(&self) -> usize {
        self.ticks.len()
    }
}

fn hex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

impl Source for Replay {
    fn drain(&mut self) -> Result<Vec<Vec<u8>>, HilError> {
        Ok(self.ticks.pop_front().unwrap_or_default())
    }
}

impl<S: Source + ?Sized> Source for Box<S> {
    fn drain(&mut self) -> Result<Vec<Vec<u8>>, HilError> {
        (**self).drain()
    }
}
