//! What `kill -9` cannot show: the order of the syscalls that make data
//! durable, read from an `strace` of a tiny training run. Checked: an
//! episode file's Begin record is synced under a temporary name before the
//! file is linked under its own, the directory entry is fsynced after the
//! link and before any of its steps is synced (acknowledged), and every
//! checkpoint file, then the checkpoint directory, is fsynced before the
//! swap, and the run directory after it.

use std::path::Path;
use std::process::Command;

mod common;

/// (syscall, first argument's path) of each traced line, in order.
fn calls(trace: &str) -> Vec<(String, String)> {
    trace
        .lines()
        .filter_map(|l| {
            let l = l.split_once(' ').map_or(l, |(_, rest)| rest).trim_start();
            let (name, rest) = l.split_once('(')?;
            // fsync(6</abs/path>) with -y; rename("a", "b"); openat(AT_FDCWD</cwd>, "p", ...)
            let path = if let Some(p) = rest.split_once('<') {
                p.1.split('>').next()?.to_string()
            } else {
                rest.split('"').nth(1)?.to_string()
            };
            let path = match name {
                // The first path argument, not the directory fd before it.
                "openat" | "linkat" => rest.split('"').nth(1)?.to_string(),
                _ => path,
            };
            let created = name == "openat" && rest.contains("O_CREAT");
            let name = if created { "create" } else { name };
            Some((name.to_string(), path))
        })
        .filter(|(n, _)| n != "openat")
        .collect()
}

#[test]
fn durability_syscalls_come_in_the_order_that_makes_acknowledged_data_survive() {
    if Command::new("strace").arg("-V").output().is_err() {
        eprintln!("strace is not installed: the syscall-order check cannot run here");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    // Two online episodes or more, so that checkpoints are swapped twice.
    let tiny = common::TINY
        .replace("[online]\nsteps = 40", "[online]\nsteps = 80")
        .replace("trials = 2", "trials = 1");
    assert_ne!(tiny, common::TINY);
    std::fs::write(&cfg, tiny).unwrap();
    let run = tmp.path().join("run");
    let trace = tmp.path().join("trace.txt");
    let status = Command::new("strace")
        .args(["-f", "-y", "-o"])
        .arg(&trace)
        .args([
            "-e",
            "trace=openat,fsync,fdatasync,rename,renameat,renameat2,link,linkat",
        ])
        .arg(env!("CARGO_BIN_EXE_expo-ft"))
        .args(["train", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let calls = calls(&std::fs::read_to_string(&trace).unwrap());
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap().display().to_string();
    let episodes_dir = abs(&run.join("replay/episodes"));

    // Episodes: the Begin record written and synced as NNNNNNNN.ep.begin,
    // linked into place as NNNNNNNN.ep, the directory fsynced, and only
    // then a step synced. (After the link the temporary name is removed,
    // so strace shows the descriptor as "... .ep.begin (deleted)".)
    let mut checked = 0;
    for (i, (name, path)) in calls.iter().enumerate() {
        if name != "create" || !path.ends_with(".ep.begin") {
            continue;
        }
        let file = path.rsplit('/').next().unwrap();
        let syncs: Vec<usize> = calls[i..]
            .iter()
            .enumerate()
            .filter(|(_, (n, p))| (n == "fdatasync" || n == "fsync") && p.contains(file))
            .map(|(k, _)| i + k)
            .collect();
        let link = calls[i..]
            .iter()
            .position(|(n, p)| n.starts_with("link") && p.ends_with(file))
            .map(|k| i + k);
        let (Some(&begin_synced), Some(link)) = (syncs.first(), link) else {
            panic!("episode {file}: no sync of its Begin record or no link into place");
        };
        assert!(
            begin_synced < link,
            "episode {file}: linked into place before its Begin record was synced"
        );
        let Some(&step_synced) = syncs.get(1) else {
            continue;
        };
        let dir_synced = calls[link..step_synced]
            .iter()
            .any(|(n, p)| n == "fsync" && *p == episodes_dir);
        assert!(
            dir_synced,
            "episode {file}: a step synced before its directory entry"
        );
        checked += 1;
    }
    assert!(
        checked >= 3,
        "only {checked} episode files seen in the trace"
    );

    // Checkpoints: every file, then the directory, before the swap; the
    // run directory after it.
    let run_dir = abs(&run);
    let mut swaps = 0;
    let mut since = 0;
    for (i, (name, path)) in calls.iter().enumerate() {
        if !name.starts_with("rename") || !path.ends_with("checkpoint.tmp") {
            continue;
        }
        let before = &calls[since..i];
        for f in [
            "encoder.safetensors",
            "critic.safetensors",
            "critic_target.safetensors",
            "edit.safetensors",
            "temperature.safetensors",
            "base.safetensors",
            "optimizers.safetensors",
            "state.json",
            "config.toml",
        ] {
            assert!(
                before
                    .iter()
                    .any(|(n, p)| n == "fsync" && p.ends_with(&format!("checkpoint.tmp/{f}"))),
                "checkpoint swap {swaps}: {f} not fsynced before it"
            );
        }
        let dir_last = before
            .iter()
            .rposition(|(n, p)| n == "fsync" && p.ends_with("checkpoint.tmp"));
        let file_last = before
            .iter()
            .rposition(|(n, p)| n == "fsync" && p.contains("checkpoint.tmp/"));
        assert!(
            dir_last > file_last,
            "checkpoint swap {swaps}: directory fsynced before its files"
        );
        assert!(
            calls[i + 1..]
                .iter()
                .take(4)
                .any(|(n, p)| n == "fsync" && *p == run_dir),
            "checkpoint swap {swaps}: the run directory is not fsynced after it"
        );
        swaps += 1;
        since = i + 1;
    }
    assert!(swaps >= 2, "only {swaps} checkpoint swaps seen");
}
