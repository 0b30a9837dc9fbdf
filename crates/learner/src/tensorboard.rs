//! TensorBoard event files: every metric of `metrics.jsonl` and
//! `evals.jsonl` as scalars under `<run>/tb/`, so `tensorboard --logdir
//! runs/` (or `wandb sync --sync-tensorboard`) shows a run live.
//!
//! The format is TensorFlow's: a file of records, each framed as
//!
//! ```text
//! u64 length (little endian) | u32 masked CRC-32C of the length bytes
//! data (length bytes)        | u32 masked CRC-32C of the data
//! ```
//!
//! with `masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8`, and each
//! record's data an `Event` protobuf (`tensorboard/compat/proto/event.proto`):
//! field 1 `wall_time` (double), 2 `step` (int64), 3 `file_version`
//! (string, the first event: `brain.Event:2`), 5 `summary`, whose field 1
//! repeats `Value { 1: tag (string), 2: simple_value (float) }`. Only these
//! fields are written, so the encoder is a few lines rather than a protobuf
//! dependency; [`read_events`] decodes the same subset and checks every CRC.
//!
//! Tags: `train/<key>` for every numeric field of a metrics row (nested
//! objects joined by `/`, booleans as 0 or 1), `eval/<key>` for an
//! evaluation row plus `eval/success_rate`; the step is the row's
//! `online_steps`. The JSON files stay the record of a run: when a run opens
//! (fresh or resumed) its events file is rewritten from them, so the two
//! always agree, and `expo-ft tensorboard RUN` does the same for a run
//! written before this existed.

use std::fs::{self, File};
use std::io::{self, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde_json::Value;

/// The directory under a run that holds its events file.
pub const TB_DIR: &str = "tb";
/// Our events file's name ends so (TensorBoard reads any name containing
/// `tfevents`); a rewrite removes only files ending so.
const SUFFIX: &str = ".expo-ft";

/// An events file this module wrote (by its name).
fn is_ours(path: &Path) -> bool {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name.starts_with("events.out.tfevents.") && name.ends_with(SUFFIX)
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TFRecord uses.
pub fn crc32c(bytes: &[u8]) -> u32 {
    const fn table() -> [u32; 256] {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    }
    static TABLE: [u32; 256] = table();
    let mut c = !0u32;
    for &b in bytes {
        c = TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
    varint(out, (u64::from(field) << 3) | u64::from(wire));
}

fn bytes_field(out: &mut Vec<u8>, field: u32, data: &[u8]) {
    key(out, field, 2);
    varint(out, data.len() as u64);
    out.extend_from_slice(data);
}

/// One event as TensorBoard reads it (the subset written here).
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub file_version: Option<String>,
    /// `(tag, simple_value)` pairs of the event's summary.
    pub scalars: Vec<(String, f32)>,
}

impl Event {
    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        key(&mut out, 1, 1);
        out.extend_from_slice(&self.wall_time.to_le_bytes());
        if self.step != 0 {
            key(&mut out, 2, 0);
            varint(&mut out, self.step as u64);
        }
        if let Some(v) = &self.file_version {
            bytes_field(&mut out, 3, v.as_bytes());
        }
        if !self.scalars.is_empty() {
            let mut summary = Vec::new();
            for (tag, value) in &self.scalars {
                let mut v = Vec::new();
                bytes_field(&mut v, 1, tag.as_bytes());
                key(&mut v, 2, 5);
                v.extend_from_slice(&value.to_le_bytes());
                bytes_field(&mut summary, 1, &v);
            }
            bytes_field(&mut out, 5, &summary);
        }
        out
    }
}

/// Frames `data` as one TFRecord.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Appends events to one file; flushed after every row, so TensorBoard
/// sees a live run.
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates `<dir>/events.out.tfevents.<secs>.expo-ft` (the directory
    /// too), starting with the `file_version` event.
    pub fn create(dir: &Path, wall_time: f64) -> io::Result<Self> {
        fs::create_dir_all(dir)?;
        let path = dir.join(format!(
            "events.out.tfevents.{:010}{SUFFIX}",
            wall_time.max(0.0) as u64
        ));
        let mut w = Self {
            out: BufWriter::new(File::create(&path)?),
            path,
        };
        w.write_event(&Event {
            wall_time,
            step: 0,
            file_version: Some("brain.Event:2".into()),
            scalars: Vec::new(),
        })?;
        w.out.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_event(&mut self, e: &Event) -> io::Result<()> {
        self.out.write_all(&record(&e.encode()))
    }

    /// Writes every numeric field of `row` as `<prefix>/<key>` at the row's
    /// `online_steps` (a row without it is skipped); evaluation rows
    /// (`prefix == "eval"`) also get `eval/success_rate`. Returns how many
    /// scalars were written.
    pub fn row(&mut self, prefix: &str, row: &Value, wall_time: f64) -> io::Result<usize> {
        let Some(step) = row.get("online_steps").and_then(Value::as_i64) else {
            return Ok(0);
        };
        let mut scalars = Vec::new();
        flatten(prefix, row, &mut scalars);
        // The step is the event's own field, not a scalar.
        let step_tag = format!("{prefix}/online_steps");
        scalars.retain(|(tag, _)| *tag != step_tag);
        if prefix == "eval" {
            let get = |k: &str| row.get(k).and_then(Value::as_f64);
            if let (Some(s), Some(n)) = (get("successes"), get("trials")) {
                if n > 0.0 {
                    scalars.push(("eval/success_rate".into(), (s / n) as f32));
                }
            }
        }
        let n = scalars.len();
        self.write_event(&Event {
            wall_time,
            step,
            file_version: None,
            scalars,
        })?;
        self.out.flush()?;
        Ok(n)
    }

    /// [`EventWriter::row`] stamped now.
    pub fn row_now(&mut self, prefix: &str, row: &Value) -> io::Result<usize> {
        self.row(prefix, row, now())
    }
}

/// Numeric leaves of `v` as `(prefix/key/..., value)`; arrays and strings
/// are left out (a list of failed trials is not a scalar).
fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, f32)>) {
    match v {
        Value::Object(map) => {
            for (k, child) in map {
                flatten(&format!("{prefix}/{k}"), child, out);
            }
        }
        Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                out.push((prefix.to_string(), x as f32));
            }
        }
        Value::Bool(b) => out.push((prefix.to_string(), f32::from(u8::from(*b)))),
        _ => {}
    }
}

/// Rewrites `<run>/tb/` from the run's `metrics.jsonl` and `evals.jsonl`
/// (earlier files of ours there are removed; other files are left alone)
/// and returns the writer, open for the rows still to come. Rows are
/// stamped as if the run had started `wall_s` before now (each row's
/// `wall_s`, the run's own clock, keeps their spacing).
pub fn rewrite(run: &Path) -> io::Result<EventWriter> {
    let dir = run.join(TB_DIR);
    if dir.is_dir() {
        for entry in fs::read_dir(&dir)? {
            let path = entry?.path();
            if is_ours(&path) {
                fs::remove_file(&path)?;
            }
        }
    }
    let read = |name: &str| -> io::Result<Vec<Value>> {
        let path = run.join(name);
        if path.exists() {
            crate::metrics::read_lines(&path)
        } else {
            Ok(Vec::new())
        }
    };
    let (metrics, evals) = (read("metrics.jsonl")?, read("evals.jsonl")?);
    let wall = |r: &Value| r.get("wall_s").and_then(Value::as_f64).unwrap_or(0.0);
    let last = metrics.iter().chain(&evals).map(wall).fold(0.0, f64::max);
    let start = now() - last;
    let mut w = EventWriter::create(&dir, start)?;
    let mut rows: Vec<(&str, &Value)> = metrics
        .iter()
        .map(|r| ("train", r))
        .chain(evals.iter().map(|r| ("eval", r)))
        .collect();
    // In the order they were written (stable: a tie keeps train before eval).
    rows.sort_by(|a, b| wall(a.1).total_cmp(&wall(b.1)));
    for (prefix, r) in rows {
        w.row(prefix, r, start + wall(r))?;
    }
    Ok(w)
}

/// Why an events file does not read back.
#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    #[error("{0}")]
    Io(#[from] io::Error),
    #[error("record at byte {offset}: {reason}")]
    Corrupt { offset: u64, reason: String },
}

/// Reads every record of an events file, checking both CRCs of each, and
/// decodes the fields [`EventWriter`] writes.
pub fn read_events(path: &Path) -> Result<Vec<Event>, EventsError> {
    let mut data = Vec::new();
    File::open(path)?.read_to_end(&mut data)?;
    let mut events = Vec::new();
    let mut at = 0usize;
    let corrupt = |offset: usize, reason: &str| EventsError::Corrupt {
        offset: offset as u64,
        reason: reason.into(),
    };
    while at < data.len() {
        let header = data
            .get(at..at + 12)
            .ok_or_else(|| corrupt(at, "truncated header"))?;
        let (len_bytes, crc) = header.split_at(8);
        if masked_crc(len_bytes).to_le_bytes() != crc {
            return Err(corrupt(at, "length CRC mismatch"));
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(len_bytes);
        let len = usize::try_from(u64::from_le_bytes(len8))
            .map_err(|_| corrupt(at, "length does not fit in memory"))?;
        let body = at + 12;
        let end = body
            .checked_add(len)
            .and_then(|e| e.checked_add(4))
            .filter(|&e| e <= data.len())
            .ok_or_else(|| corrupt(at, "truncated data"))?;
        let payload = &data[body..body + len];
        if masked_crc(payload).to_le_bytes() != data[body + len..end] {
            return Err(corrupt(at, "data CRC mismatch"));
        }
        events.push(decode_event(payload).ok_or_else(|| corrupt(at, "malformed event"))?);
        at = end;
    }
    Ok(events)
}

/// A protobuf field: (number, varint or fixed value, or bytes).
enum Field<'a> {
    Varint(u64),
    Fixed64([u8; 8]),
    Fixed32([u8; 4]),
    Bytes(&'a [u8]),
}

fn read_varint(b: &[u8], at: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*at)?;
        *at += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

fn fields(b: &[u8]) -> Option<Vec<(u64, Field<'_>)>> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < b.len() {
        let k = read_varint(b, &mut at)?;
        let f = match k & 7 {
            0 => Field::Varint(read_varint(b, &mut at)?),
            1 => {
                let v = b.get(at..at + 8)?.try_into().ok()?;
                at += 8;
                Field::Fixed64(v)
            }
            2 => {
                let n = usize::try_from(read_varint(b, &mut at)?).ok()?;
                let v = b.get(at..at.checked_add(n)?)?;
                at += n;
                Field::Bytes(v)
            }
            5 => {
                let v = b.get(at..at + 4)?.try_into().ok()?;
                at += 4;
                Field::Fixed32(v)
            }
            _ => return None,
        };
        out.push((k >> 3, f));
    }
    Some(out)
}

fn decode_event(b: &[u8]) -> Option<Event> {
    let mut e = Event {
        wall_time: 0.0,
        step: 0,
        file_version: None,
        scalars: Vec::new(),
    };
    for (n, f) in fields(b)? {
        match (n, f) {
            (1, Field::Fixed64(v)) => e.wall_time = f64::from_le_bytes(v),
            (2, Field::Varint(v)) => e.step = v as i64,
            (3, Field::Bytes(v)) => e.file_version = Some(String::from_utf8(v.to_vec()).ok()?),
            (5, Field::Bytes(summary)) => {
                for (n, f) in fields(summary)? {
                    let (1, Field::Bytes(value)) = (n, f) else {
                        continue;
                    };
                    let (mut tag, mut x) = (None, None);
                    for (n, f) in fields(value)? {
                        match (n, f) {
                            (1, Field::Bytes(t)) => tag = Some(String::from_utf8(t.to_vec()).ok()?),
                            (2, Field::Fixed32(v)) => x = Some(f32::from_le_bytes(v)),
                            _ => {}
                        }
                    }
                    e.scalars.push((tag?, x?));
                }
            }
            _ => {}
        }
    }
    Some(e)
}

/// The events file of ours under `<run>/tb/`, if any.
pub fn events_file(run: &Path) -> io::Result<Option<PathBuf>> {
    let dir = run.join(TB_DIR);
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut found = Vec::new();
    for entry in fs::read_dir(&dir)? {
        let path = entry?.path();
        if is_ours(&path) {
            found.push(path);
        }
    }
    found.sort();
    Ok(found.pop())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_values() {
        // The CRC-32C check value (RFC 3720, B.4) and the iSCSI test vectors.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        let ascending: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&ascending), 0x46DD_794E);
    }

    #[test]
    fn events_round_trip_with_steps_tags_and_values() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), 1_700_000_000.5).unwrap();
        let row = serde_json::json!({
            "online_steps": 1234, "success": true, "return": 0.75,
            "update": {"critic_loss": 0.125, "alpha": 0.5}, "policy": "expo-ft",
            "failed": [1, 2]
        });
        assert_eq!(w.row("train", &row, 1_700_000_010.0).unwrap(), 4);
        let eval = serde_json::json!({"online_steps": 2000, "successes": 27, "trials": 30});
        assert_eq!(w.row("eval", &eval, 1_700_000_020.0).unwrap(), 3);
        // A row without a step is not an event.
        assert_eq!(
            w.row("train", &serde_json::json!({"x": 1}), 0.0).unwrap(),
            0
        );
        let events = read_events(w.path()).unwrap();
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(events[0].wall_time, 1_700_000_000.5);
        assert_eq!(events[1].step, 1234);
        let mut tags = events[1].scalars.clone();
        tags.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(
            tags,
            vec![
                ("train/return".into(), 0.75),
                ("train/success".into(), 1.0),
                ("train/update/alpha".into(), 0.5),
                ("train/update/critic_loss".into(), 0.125),
            ]
        );
        assert_eq!(events[2].step, 2000);
        assert!(events[2]
            .scalars
            .contains(&("eval/success_rate".into(), 0.9)));
    }

    #[test]
    fn a_flipped_bit_anywhere_is_caught_by_a_crc() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), 1.0).unwrap();
        w.row(
            "train",
            &serde_json::json!({"online_steps": 7, "x": 2.0}),
            2.0,
        )
        .unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let good = fs::read(&path).unwrap();
        for i in 0..good.len() {
            for bit in [0, 7] {
                let mut bad = good.clone();
                bad[i] ^= 1 << bit;
                fs::write(&path, &bad).unwrap();
                assert!(
                    read_events(&path).is_err(),
                    "byte {i} bit {bit} flipped read back"
                );
            }
        }
        fs::write(&path, &good[..good.len() - 1]).unwrap();
        assert!(matches!(
            read_events(&path),
            Err(EventsError::Corrupt { .. })
        ));
    }

    #[test]
    fn rewrite_mirrors_the_json_lines_and_replaces_only_our_file() {
        let run = tempfile::tempdir().unwrap();
        let lines =
            |rows: &[serde_json::Value]| rows.iter().map(|r| format!("{r}\n")).collect::<String>();
        fs::write(
            run.path().join("metrics.jsonl"),
            lines(&[
                serde_json::json!({"online_steps": 80, "wall_s": 10.0, "success": false}),
                serde_json::json!({"online_steps": 150, "wall_s": 20.0, "success": true}),
            ]),
        )
        .unwrap();
        fs::write(
            run.path().join("evals.jsonl"),
            lines(&[
                serde_json::json!({"online_steps": 0, "wall_s": 5.0, "successes": 3, "trials": 10}),
            ]),
        )
        .unwrap();
        fs::create_dir_all(run.path().join(TB_DIR)).unwrap();
        let other = run
            .path()
            .join(TB_DIR)
            .join("events.out.tfevents.1.someone-else");
        fs::write(&other, b"not ours").unwrap();
        let first = rewrite(run.path()).unwrap().path().to_path_buf();
        let mut w = rewrite(run.path()).unwrap();
        w.row_now(
            "train",
            &serde_json::json!({"online_steps": 230, "success": true}),
        )
        .unwrap();
        assert!(other.exists(), "a file not ours was removed");
        let ours = events_file(run.path()).unwrap().unwrap();
        assert_eq!(ours, w.path());
        if first != ours {
            assert!(
                !first.exists(),
                "the earlier rewrite was left beside the new one"
            );
        }
        let events = read_events(&ours).unwrap();
        // file_version, then the eval (wall 5), the two episodes, the live row.
        let steps: Vec<i64> = events.iter().skip(1).map(|e| e.step).collect();
        assert_eq!(steps, vec![0, 80, 150, 230]);
        assert!(events[1]
            .scalars
            .contains(&("eval/success_rate".into(), 0.3)));
        assert!(events[3].scalars.contains(&("train/success".into(), 1.0)));
        let dt = events[3].wall_time - events[2].wall_time;
        assert!((dt - 10.0).abs() < 1e-6, "row spacing lost: {dt}");
    }
}
