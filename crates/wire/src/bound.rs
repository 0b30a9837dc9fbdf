//! A walk over a msgpack frame's headers, before anything is decoded, that
//! bounds what decoding it would build: a frame of 30 MiB of one-byte nils
//! is 31 million values (over 1 GB as a value tree) though it passes any
//! byte limit. No allocation grows with the frame; the walk is iterative.

use crate::WireError;

/// Values a frame may hold (an observation or a batch of 64 steps holds a
/// few thousand; images travel as one bin value each).
pub const MAX_ELEMENTS: usize = 1 << 20;
/// Nesting depth a frame may reach.
pub const MAX_DEPTH: usize = 64;

/// Checks that `bytes` is one msgpack value of at most `max_elements`
/// values and `MAX_DEPTH` levels, every length inside the frame; returns
/// the number of values.
pub fn check(bytes: &[u8], max_elements: usize) -> Result<usize, WireError> {
    let bad = |m: String| WireError::Msgpack(m);
    let mut at = 0usize;
    let mut elements = 0usize;
    // Values still to read at each open level.
    let mut open: Vec<u64> = vec![1];
    while let Some(left) = open.last_mut() {
        if *left == 0 {
            open.pop();
            continue;
        }
        *left -= 1;
        elements += 1;
        if elements > max_elements {
            return Err(WireError::TooComplex {
                limit: max_elements,
            });
        }
        let marker = *bytes
            .get(at)
            .ok_or_else(|| bad(format!("frame ends at byte {at} inside a value")))?;
        at += 1;
        let mut take = |n: usize| -> Result<u64, WireError> {
            let b = bytes
                .get(at..at + n)
                .ok_or_else(|| bad(format!("frame ends at byte {at} inside a header")))?;
            at += n;
            Ok(b.iter().fold(0u64, |v, &x| (v << 8) | u64::from(x)))
        };
        let (skip, children): (u64, u64) = match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
            0x80..=0x8f => (0, 2 * u64::from(marker & 0x0f)),
            0x90..=0x9f => (0, u64::from(marker & 0x0f)),
            0xa0..=0xbf => (u64::from(marker & 0x1f), 0),
            0xc4 | 0xd9 => (take(1)?, 0),
            0xc5 | 0xda => (take(2)?, 0),
            0xc6 | 0xdb => (take(4)?, 0),
            0xc7 => (take(1)? + 1, 0),
            0xc8 => (take(2)? + 1, 0),
            0xc9 => (take(4)? + 1, 0),
            0xca => (4, 0),
            0xcb => (8, 0),
            0xcc | 0xd0 => (1, 0),
            0xcd | 0xd1 => (2, 0),
            0xce | 0xd2 => (4, 0),
            0xcf | 0xd3 => (8, 0),
            0xd4 => (2, 0),
            0xd5 => (3, 0),
            0xd6 => (5, 0),
            0xd7 => (9, 0),
            0xd8 => (17, 0),
            0xdc => (0, take(2)?),
            0xdd => (0, take(4)?),
            0xde => (0, 2 * take(2)?),
            0xdf => (0, 2 * take(4)?),
            0xc1 => return Err(bad(format!("reserved marker 0xc1 at byte {}", at - 1))),
        };
        let end = at as u64 + skip;
        if end > bytes.len() as u64 {
            return Err(bad(format!(
                "a value at byte {at} claims {skip} bytes; the frame has {} left",
                bytes.len() - at
            )));
        }
        at = end as usize;
        // A container cannot hold more values than bytes are left (each
        // takes one at least), nor more than the limit allows.
        if children > 0 {
            if children > (bytes.len() - at) as u64 {
                return Err(bad(format!(
                    "a container at byte {at} claims {children} values; the frame has {} bytes left",
                    bytes.len() - at
                )));
            }
            if open.len() >= MAX_DEPTH {
                return Err(bad(format!("nesting deeper than {MAX_DEPTH} levels")));
            }
            open.push(children);
        }
    }
    if at != bytes.len() {
        return Err(bad(format!(
            "{} trailing bytes after the message",
            bytes.len() - at
        )));
    }
    Ok(elements)
}
