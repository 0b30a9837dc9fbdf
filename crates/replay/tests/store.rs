//! The episode store: round trips, crash tolerance, refusals.

use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::Write;

use expo_core::{
    Action, ActionSpec, CameraSpec, Episode, EpisodeKind, EpisodeMeta, Image, Observation,
    ObservationSpec, Source, StepRecord,
};
use expo_replay::{EpisodeFile, EpisodeStore, StoreError, StoreHeader};

fn header() -> StoreHeader {
    StoreHeader::new(
        "test",
        ObservationSpec {
            cameras: vec![CameraSpec::new("side", 16, 16).unwrap()],
            proprio_dim: 2,
            proprio_names: vec!["a".into(), "b".into()],
        },
        ActionSpec::symmetric_unit(&["x", "y"]),
    )
}

fn obs(k: u8) -> Observation {
    let mut cameras = BTreeMap::new();
    let data = (0..16 * 16 * 3)
        .map(|i| (i as u8).wrapping_add(k))
        .collect();
    cameras.insert("side".into(), Image::new(16, 16, data).unwrap());
    Observation {
        cameras,
        proprio: vec![k as f32, -(k as f32) * 0.5],
    }
}

fn episode(id: u64, len: usize) -> Episode {
    let steps = (0..len)
        .map(|t| StepRecord {
            observation: obs(t as u8),
            action: Action::new(vec![0.1 * t as f32, -0.2]),
            source: if t % 3 == 0 {
                Source::Human
            } else {
                Source::Policy
            },
            reward: if t + 1 == len { 1.0 } else { 0.0 },
            terminated: t + 1 == len,
            truncated: false,
            success: t + 1 == len,
        })
        .collect();
    Episode {
        meta: EpisodeMeta {
            id,
            task: "test".into(),
            kind: EpisodeKind::Online,
            seed: 40 + id,
            actor: None,
        },
        steps,
        final_observation: obs(200),
    }
}

#[test]
fn episodes_round_trip_exactly_and_survive_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let (a, b) = (episode(0, 5), episode(1, 9));
    store.write_episode(&a).unwrap();
    store.write_episode(&b).unwrap();
    drop(store);
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    assert_eq!(store.episode_ids().unwrap(), vec![0, 1]);
    assert_eq!(store.next_id().unwrap(), 2);
    let (complete, incomplete) = store.load_complete().unwrap();
    assert!(incomplete.is_empty());
    assert_eq!(complete, vec![a, b]);
}

#[test]
fn an_unfinished_episode_reads_back_incomplete_with_its_steps() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let e = episode(3, 6);
    let mut w = store.begin(e.meta.clone()).unwrap();
    for s in &e.steps[..4] {
        w.append(s).unwrap();
    }
    w.sync().unwrap();
    drop(w); // the process "dies" here: no End record
    match store.read(3).unwrap() {
        EpisodeFile::Incomplete { meta, steps, .. } => {
            assert_eq!(meta, e.meta);
            assert_eq!(steps, e.steps[..4].to_vec());
        }
        EpisodeFile::Complete(_) => panic!("an episode without End read back complete"),
    }
    let (complete, incomplete) = store.load_complete().unwrap();
    assert!(complete.is_empty());
    assert_eq!(incomplete, vec![3]);
}

#[test]
fn a_torn_last_write_drops_only_the_torn_record() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let e = episode(0, 4);
    store.write_episode(&e).unwrap();
    let path = store.episode_path(0);
    let len = std::fs::metadata(&path).unwrap().len();
    // Cut into the End record, as a crash mid-write would.
    OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(len - 10)
        .unwrap();
    match store.read(0).unwrap() {
        EpisodeFile::Incomplete { steps, .. } => assert_eq!(steps, e.steps),
        EpisodeFile::Complete(_) => panic!("torn file read back complete"),
    }
}

#[test]
fn a_flipped_byte_before_the_tail_is_reported_with_its_offset() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    store.write_episode(&episode(0, 4)).unwrap();
    let path = store.episode_path(0);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[200] ^= 0xff; // inside an early step record
    std::fs::write(&path, &bytes).unwrap();
    let err = store.read(0).unwrap_err();
    assert!(matches!(err, StoreError::Corrupt { .. }), "{err}");
    assert!(err.to_string().contains("checksum mismatch"), "{err}");
    assert!(err.to_string().contains("at byte"), "{err}");
}

#[test]
fn reopening_with_other_specs_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let mut other = header();
    other.action_spec = ActionSpec::symmetric_unit(&["x", "y", "z"]);
    let err = EpisodeStore::create_or_open(dir.path(), other)
        .err()
        .unwrap();
    assert!(
        matches!(
            err,
            StoreError::SpecMismatch {
                what: "action specs",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn an_existing_episode_is_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    store.write_episode(&episode(0, 3)).unwrap();
    let err = store.write_episode(&episode(0, 5)).unwrap_err();
    assert!(matches!(err, StoreError::Exists { id: 0, .. }), "{err}");
    match store.read(0).unwrap() {
        EpisodeFile::Complete(e) => assert_eq!(e.len(), 3),
        EpisodeFile::Incomplete { .. } => panic!("original episode damaged"),
    }
}

#[test]
fn steps_that_break_the_spec_are_refused_before_writing() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let mut e = episode(0, 3);
    e.steps[1].action = Action::new(vec![f32::NAN, 0.0]);
    let err = store.write_episode(&e).unwrap_err();
    assert!(matches!(err, StoreError::BadStep { index: 1, .. }), "{err}");
    assert!(err.to_string().contains("NaN"), "{err}");
    let mut e = episode(1, 3);
    e.steps[0]
        .observation
        .cameras
        .insert("side".into(), Image::black(8, 8));
    let err = store.write_episode(&e).unwrap_err();
    assert!(err.to_string().contains("8x8, expected 16x16"), "{err}");
}

#[test]
fn a_directory_that_is_not_a_store_is_named_in_the_error() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("store.json"),
        b"{\"format\": \"something else\"}",
    )
    .unwrap();
    let err = EpisodeStore::open(dir.path()).err().unwrap();
    assert!(matches!(err, StoreError::Format { .. }), "{err}");
    let mut f = std::fs::File::create(dir.path().join("store.json")).unwrap();
    f.write_all(b"not json").unwrap();
    assert!(EpisodeStore::open(dir.path()).is_err());
}

#[test]
fn an_unfinished_episode_is_continued_after_its_torn_tail_and_a_complete_one_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let e = episode(0, 5);
    let mut w = store.begin(e.meta.clone()).unwrap();
    for s in &e.steps[..3] {
        w.append(s).unwrap();
    }
    w.sync().unwrap();
    drop(w);
    // Half a record at the tail, as a crash mid-write leaves it.
    let path = store.episode_path(0);
    let intact = std::fs::read(&path).unwrap();
    OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap()
        .write_all(&[200, 0, 0, 0, 1, 2, 3])
        .unwrap();
    let (mut w, meta, steps) = store.reopen(0).unwrap();
    assert_eq!(meta, e.meta);
    assert_eq!(steps, e.steps[..3]);
    assert_eq!(
        std::fs::read(&path).unwrap(),
        intact,
        "torn tail cut, nothing else"
    );
    for s in &e.steps[3..] {
        w.append(s).unwrap();
    }
    w.finish(&e.final_observation).unwrap();
    match store.read(0).unwrap() {
        EpisodeFile::Complete(back) => assert_eq!(back, e),
        EpisodeFile::Incomplete { .. } => panic!("continued episode not complete"),
    }
    let err = store.reopen(0).err().unwrap();
    assert!(matches!(err, StoreError::Exists { id: 0, .. }), "{err}");
}

/// Offsets of every record frame in an episode file.
fn frames(bytes: &[u8]) -> Vec<usize> {
    let mut at = 0;
    let mut out = Vec::new();
    while at < bytes.len() {
        out.push(at);
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        at += 8 + len;
    }
    out
}

/// A complete episode file and an unfinished one (no End record), as bytes.
fn written_files(dir: &std::path::Path) -> (EpisodeStore, Vec<u8>, Vec<u8>) {
    let store = EpisodeStore::create_or_open(dir, header()).unwrap();
    store.write_episode(&episode(0, 4)).unwrap();
    let e = episode(1, 4);
    let mut w = store.begin(e.meta.clone()).unwrap();
    for s in &e.steps[..3] {
        w.append(s).unwrap();
    }
    w.sync().unwrap();
    drop(w);
    let complete = std::fs::read(store.episode_path(0)).unwrap();
    let open = std::fs::read(store.episode_path(1)).unwrap();
    (store, complete, open)
}

#[test]
fn any_flipped_bit_in_any_record_is_corruption_and_reopening_cuts_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (store, complete, open) = written_files(dir.path());
    assert_eq!(frames(&complete).len(), 6, "Begin, 4 Steps, End");
    for (id, original) in [(0u64, &complete), (1, &open)] {
        let path = store.episode_path(id);
        // Every byte of every record: frame header (length, checksum) and
        // payload, low bit and high bit.
        for at in 0..original.len() {
            for bit in [0x01u8, 0x80] {
                let mut bytes = original.clone();
                bytes[at] ^= bit;
                std::fs::write(&path, &bytes).unwrap();
                let err = match store.read(id) {
                    Err(e) => e,
                    Ok(_) => panic!("episode {id}: bit {bit:#x} of byte {at} flipped, read back"),
                };
                assert!(
                    matches!(err, StoreError::Corrupt { .. }),
                    "byte {at}: {err}"
                );
                if id == 1 {
                    assert!(store.reopen(id).is_err(), "byte {at}: reopened");
                    assert_eq!(
                        std::fs::read(&path).unwrap(),
                        bytes,
                        "byte {at}: file changed"
                    );
                }
            }
        }
        std::fs::write(&path, original).unwrap();
    }
}

#[test]
fn a_length_that_points_past_the_end_is_corruption_wherever_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _, open) = written_files(dir.path());
    let path = store.episode_path(1);
    for frame in frames(&open) {
        let mut bytes = open.clone();
        let past = (open.len() - frame) as u32 + 1000;
        bytes[frame..frame + 4].copy_from_slice(&past.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        let err = store.read(1).expect_err("damaged length read back");
        assert!(err.to_string().contains("points past the end"), "{err}");
        assert!(store.reopen(1).is_err());
        assert_eq!(std::fs::read(&path).unwrap(), bytes, "reopen cut bytes");
    }
}

#[test]
fn a_torn_write_at_any_point_of_the_last_record_keeps_every_intact_step_and_every_byte() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _, open) = written_files(dir.path());
    let e = episode(1, 4);
    let path = store.episode_path(1);
    let last = *frames(&open).last().unwrap();
    // The last step record's write torn after k of its bytes.
    for k in (1..open.len() - last).step_by(37).chain([1, 4, 7, 8, 9]) {
        let cut = last + k;
        std::fs::write(&path, &open[..cut]).unwrap();
        match store.read(1).unwrap() {
            EpisodeFile::Incomplete {
                steps, valid_len, ..
            } => {
                assert_eq!(steps, e.steps[..2], "cut at {cut}");
                assert_eq!(valid_len, last as u64);
            }
            EpisodeFile::Complete(_) => panic!("torn file read back complete"),
        }
        let (w, _, steps) = store.reopen(1).unwrap();
        drop(w);
        assert_eq!(steps.len(), 2);
        let sidecar = format!("{}.torn", path.display());
        let kept = std::fs::read(&sidecar).unwrap();
        let now = std::fs::read(&path).unwrap();
        assert_eq!(
            [now, kept].concat(),
            open[..cut],
            "cut at {cut}: bytes lost"
        );
        std::fs::remove_file(&sidecar).unwrap();
    }
}

#[test]
fn a_second_cut_keeps_the_first_sidecar() {
    let dir = tempfile::tempdir().unwrap();
    let (store, _, open) = written_files(dir.path());
    let path = store.episode_path(1);
    for _ in 0..2 {
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.extend_from_slice(&[9, 0, 0, 0, 1]);
        std::fs::write(&path, &bytes).unwrap();
        drop(store.reopen(1).unwrap());
    }
    assert_eq!(std::fs::read(&path).unwrap(), open);
    let first = std::fs::read(format!("{}.torn", path.display())).unwrap();
    let second = std::fs::read(format!("{}.torn.1", path.display())).unwrap();
    assert_eq!((first.len(), second.len()), (5, 5));
}

#[test]
fn quarantine_moves_a_damaged_file_aside_whole_and_counts_what_it_held() {
    let dir = tempfile::tempdir().unwrap();
    let (store, complete, _) = written_files(dir.path());
    let mut bytes = complete.clone();
    let frames = frames(&complete);
    bytes[frames[3] + 20] ^= 0x10; // inside the third step
    std::fs::write(store.episode_path(0), &bytes).unwrap();
    assert!(store.load_complete().is_err());
    let q = store.quarantine(0).unwrap();
    assert_eq!(q.intact_steps, 2);
    assert_eq!(q.bytes, bytes.len() as u64);
    assert_eq!(std::fs::read(&q.to).unwrap(), bytes);
    assert!(!store.episode_path(0).exists());
    let (complete, incomplete) = store.load_complete().unwrap();
    assert!(complete.is_empty());
    assert_eq!(incomplete, vec![1]);
}

#[test]
fn a_begun_episode_is_on_disk_with_its_begin_record_before_any_step() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let meta = episode(5, 0).meta;
    // A process killed right after begin(): the writer is gone unflushed.
    let writer = store.begin(meta.clone()).unwrap();
    std::mem::forget(writer);
    match store.read(5).unwrap() {
        EpisodeFile::Incomplete { meta: m, steps, .. } => {
            assert_eq!(m, meta);
            assert!(steps.is_empty());
        }
        EpisodeFile::Complete(_) => panic!("a begun episode reads complete"),
    }
    assert_eq!(store.episode_ids().unwrap(), vec![5]);
    let names: Vec<String> = std::fs::read_dir(dir.path().join("episodes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["00000005.ep"], "no temporary file is left");
}

#[test]
fn a_begin_cut_short_leaves_no_episode_and_does_not_block_the_id() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    // What a process killed inside begin() leaves: the temporary file, empty
    // or part-written, never under the episode's name.
    let tmp = dir.path().join("episodes/00000007.ep.begin");
    std::fs::write(&tmp, [1u8, 2, 3]).unwrap();
    assert!(store.episode_ids().unwrap().is_empty());
    assert_eq!(store.next_id().unwrap(), 0);
    let ep = episode(7, 3);
    store.write_episode(&ep).unwrap();
    match store.read(7).unwrap() {
        EpisodeFile::Complete(e) => assert_eq!(e, ep),
        EpisodeFile::Incomplete { .. } => panic!("incomplete"),
    }
    assert!(!tmp.exists());
    // And begin() still refuses an id that exists.
    assert!(matches!(
        store.begin(ep.meta.clone()),
        Err(StoreError::Exists { id: 7, .. })
    ));
}
