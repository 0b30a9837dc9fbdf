//! Metrics as JSON lines: one object per line, flushed as written, so a
//! crashed run keeps everything up to its last line and `tail -f` works.

use std::fs::{File, OpenOptions};
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

pub struct MetricsLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl MetricsLog {
    /// Opens `path` for appending (creating it): a resumed run continues the file.
    pub fn append(path: &Path) -> io::Result<Self> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            out: BufWriter::new(file),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn write<T: Serialize>(&mut self, record: &T) -> io::Result<()> {
        serde_json::to_writer(&mut self.out, record).map_err(io::Error::other)?;
        self.out.write_all(b"\n")?;
        self.out.flush()
    }
}

/// Reads every well-formed line; a torn last line (a crash mid-write) is skipped.
pub fn read_lines(path: &Path) -> io::Result<Vec<serde_json::Value>> {
    let mut out = Vec::new();
    for line in BufReader::new(File::open(path)?).lines() {
        if let Ok(v) = serde_json::from_str(&line?) {
            out.push(v);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Row {
        step: u64,
        loss: f32,
    }

    #[test]
    fn lines_append_across_reopen_and_torn_tail_is_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.jsonl");
        let mut log = MetricsLog::append(&path).unwrap();
        log.write(&Row { step: 1, loss: 0.5 }).unwrap();
        drop(log);
        let mut log = MetricsLog::append(&path).unwrap();
        log.write(&Row {
            step: 2,
            loss: 0.25,
        })
        .unwrap();
        drop(log);
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"step\": 3, \"lo").unwrap();
        let rows = read_lines(&path).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1]["step"], 2);
        assert_eq!(rows[1]["loss"], 0.25);
    }
}
