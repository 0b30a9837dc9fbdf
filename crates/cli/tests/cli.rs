//! The binary end to end on tiny inputs.

use std::path::Path;
use std::process::Command;

mod common;

fn expo_ft(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_expo-ft"))
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn episode_files(dir: &Path) -> usize {
    std::fs::read_dir(dir.join("episodes")).unwrap().count()
}

#[test]
fn collect_demos_is_idempotent_and_render_writes_a_gif() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("demos");
    let store_s = store.to_str().unwrap();
    let (ok, text) = expo_ft(&["collect-demos", "--episodes", "3", "--out", store_s]);
    assert!(ok, "{text}");
    assert_eq!(episode_files(&store), 3);
    let first = std::fs::read(store.join("episodes/00000000.ep")).unwrap();

    let (ok, text) = expo_ft(&["collect-demos", "--episodes", "3", "--out", store_s]);
    assert!(ok, "{text}");
    assert!(text.contains("nothing to do"), "{text}");
    assert_eq!(episode_files(&store), 3);

    // Asking for more appends, leaving the earlier episodes untouched.
    let (ok, text) = expo_ft(&["collect-demos", "--episodes", "4", "--out", store_s]);
    assert!(ok, "{text}");
    assert_eq!(episode_files(&store), 4);
    assert_eq!(
        std::fs::read(store.join("episodes/00000000.ep")).unwrap(),
        first
    );

    let gif = tmp.path().join("e.gif");
    let frames = tmp.path().join("frames");
    let (ok, text) = expo_ft(&[
        "render",
        store.join("episodes/00000000.ep").to_str().unwrap(),
        "--out",
        gif.to_str().unwrap(),
        "--frames",
        frames.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let bytes = std::fs::read(&gif).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    // One frame per step plus the final observation.
    let steps: usize = text
        .split('(')
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert_eq!(std::fs::read_dir(&frames).unwrap().count(), steps + 1);
}

#[test]
fn demos_are_deterministic_across_runs() {
    let tmp = tempfile::tempdir().unwrap();
    for name in ["a", "b"] {
        let out = tmp.path().join(name);
        let (ok, text) = expo_ft(&[
            "collect-demos",
            "--episodes",
            "2",
            "--out",
            out.to_str().unwrap(),
            "--seed",
            "9",
        ]);
        assert!(ok, "{text}");
    }
    for f in ["episodes/00000000.ep", "episodes/00000001.ep"] {
        assert_eq!(
            std::fs::read(tmp.path().join("a").join(f)).unwrap(),
            std::fs::read(tmp.path().join("b").join(f)).unwrap(),
            "{f} differs between two runs with one seed"
        );
    }
}

#[test]
fn bad_config_and_bad_arguments_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("bad.toml");
    std::fs::write(&cfg, "image_size = 512\n").unwrap();
    let (ok, text) = expo_ft(&[
        "collect-demos",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        tmp.path().join("d").to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        text.contains("512x512") && text.contains("[16, 224]"),
        "{text}"
    );

    std::fs::write(&cfg, "camera_size = 64\n").unwrap();
    let (ok, text) = expo_ft(&["collect-demos", "--config", cfg.to_str().unwrap()]);
    assert!(!ok);
    assert!(text.contains("camera_size"), "{text}");

    let (ok, text) = expo_ft(&["render", tmp.path().join("missing.ep").to_str().unwrap()]);
    assert!(!ok);
    assert!(text.contains("missing.ep"), "{text}");
}

#[test]
fn train_then_eval_a_tiny_run_and_resume_a_finished_one() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, common::TINY).unwrap();
    let out = tmp.path().join("run");
    let args = [
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    let (ok, text) = expo_ft(&args);
    assert!(ok, "{text}");
    assert!(
        text.contains("SFT policy:") && text.contains("/2"),
        "{text}"
    );
    for f in [
        "metrics.jsonl",
        "evals.jsonl",
        "curves.png",
        "checkpoint/state.json",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let png = std::fs::read(out.join("curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // A second run without --resume is refused; with it, the finished run reports.
    let (ok, text) = expo_ft(&args);
    assert!(!ok && text.contains("--resume"), "{text}");
    let mut resume = args.to_vec();
    resume.push("--resume");
    let (ok, text) = expo_ft(&resume);
    assert!(ok, "{text}");
    assert!(text.contains("40 steps"), "{text}");

    let (ok, text) = expo_ft(&[
        "eval",
        "--checkpoint",
        out.join("checkpoint").to_str().unwrap(),
        "--trials",
        "2",
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("/2 successes"), "{text}");
    // --failure-gifs draws exactly the failed trials it lists.
    let gifs = tmp.path().join("gifs");
    let (ok, text) = expo_ft(&[
        "eval",
        "--checkpoint",
        out.join("checkpoint").to_str().unwrap(),
        "--trials",
        "3",
        "--failure-gifs",
        gifs.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let successes: usize = text.split('/').next().unwrap().trim().parse().unwrap();
    let listed: Vec<String> = text
        .lines()
        .find(|l| l.starts_with("failed trials"))
        .map(|l| {
            let list = l.split("): ").nth(1).unwrap();
            list.split(", ")
                .map(|t| {
                    let i: usize = t.split(' ').next().unwrap().parse().unwrap();
                    format!("trial-{i:03}.gif")
                })
                .collect()
        })
        .unwrap_or_default();
    let mut drawn: Vec<String> = std::fs::read_dir(&gifs)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|name| name.starts_with("trial-"))
        .collect();
    drawn.sort();
    assert_eq!(drawn, listed, "{text}");
    assert_eq!(drawn.len(), 3 - successes, "{text}");
    for name in &drawn {
        let bytes = std::fs::read(gifs.join(name)).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a", "{name}");
    }
    // The contact sheet: a row of seven frames per failed trial.
    let sheet = gifs.join("failures.png");
    assert_eq!(sheet.exists(), successes < 3, "{text}");
    if successes < 3 {
        let png = std::fs::read(&sheet).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let dim = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap()) as usize;
        let (width, height) = (dim(16), dim(20));
        assert_eq!(width % 7, 0, "{width}x{height}");
        assert_eq!(height % (3 - successes), 0, "{width}x{height}");
    }
    let (ok, text) = expo_ft(&["eval", "--checkpoint", tmp.path().to_str().unwrap()]);
    assert!(!ok && text.contains("holds no checkpoint"), "{text}");

    // --resume with another config is refused, not silently ignored.
    let mut other_seed = resume.clone();
    other_seed.extend(["--seed", "5"]);
    let (ok, text) = expo_ft(&other_seed);
    assert!(
        !ok && text.contains("differs from the --config/--seed"),
        "{text}"
    );

    // A damaged episode: resume names it and the way forward, changes
    // nothing; --quarantine-damaged moves it aside and the run goes on.
    let store = out.join("replay/episodes");
    let mut files: Vec<_> = std::fs::read_dir(&store)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let victim = files[0].clone();
    let mut bytes = std::fs::read(&victim).unwrap();
    bytes[40] ^= 0x04;
    std::fs::write(&victim, &bytes).unwrap();
    let (ok, text) = expo_ft(&resume);
    assert!(!ok && text.contains("--quarantine-damaged"), "{text}");
    assert_eq!(std::fs::read(&victim).unwrap(), bytes);
    let mut quarantine = resume.clone();
    quarantine.push("--quarantine-damaged");
    let (ok, text) = expo_ft(&quarantine);
    assert!(ok, "{text}");
    assert!(text.contains("quarantined episode 0"), "{text}");
    assert_eq!(
        std::fs::read(
            out.join("replay/quarantine")
                .join(victim.file_name().unwrap())
        )
        .unwrap(),
        bytes
    );

    // A run that cannot start leaves no directory behind.
    let bad = tmp.path().join("bad.toml");
    // (valid as a config; fails once the run directory is made)
    std::fs::write(
        &bad,
        "[agent.pi05]\nprompt = \"x\"\ntokenizer = \"/nonexistent.model\"\n",
    )
    .unwrap();
    let never = tmp.path().join("never");
    let (ok, text) = expo_ft(&[
        "train",
        "--config",
        bad.to_str().unwrap(),
        "--out",
        never.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!ok && text.contains("nonexistent.model"), "{text}");
    assert!(
        !never.exists(),
        "a failed start left {} behind",
        never.display()
    );
}

#[test]
fn demos_go_out_to_lerobot_and_back_and_a_live_run_is_not_written() {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("demos");
    let (ok, text) = expo_ft(&[
        "collect-demos",
        "--episodes",
        "2",
        "--out",
        store.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let ds = tmp.path().join("ds");
    // A bare store has no config to take the rate from.
    let (ok, text) = expo_ft(&[
        "export-lerobot",
        store.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("--fps"), "{text}");
    let (ok, text) = expo_ft(&[
        "export-lerobot",
        store.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
        "--fps",
        "10",
    ]);
    assert!(ok && text.contains("wrote 2 episodes"), "{text}");
    let back = tmp.path().join("back");
    let (ok, text) = expo_ft(&[
        "import-lerobot",
        ds.to_str().unwrap(),
        "--out",
        back.to_str().unwrap(),
    ]);
    assert!(ok && text.contains("imported 2 episodes"), "{text}");
    assert_eq!(episode_files(&back), 2);
    // Every step's observation and action are the demonstrations' own.
    let read = |dir: &Path| {
        let s = expo_replay::EpisodeStore::open(dir).unwrap();
        s.load_complete().unwrap().0
    };
    let (a, b) = (read(&store), read(&back));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.steps.len(), y.steps.len());
        for (s, t) in x.steps.iter().zip(&y.steps) {
            assert_eq!((&s.observation, &s.action), (&t.observation, &t.action));
        }
    }
    // A run that a trainer holds is not written into.
    let run = tmp.path().join("run");
    std::fs::create_dir_all(run.join("replay/episodes")).unwrap();
    std::fs::copy(store.join("store.json"), run.join("replay/store.json")).unwrap();
    let lock = std::fs::File::create(run.join("LOCK")).unwrap();
    lock.try_lock().unwrap();
    let (ok, text) = expo_ft(&[
        "import-lerobot",
        ds.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("in use"), "{text}");
    drop(lock);
    let (ok, text) = expo_ft(&[
        "import-lerobot",
        ds.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(ok && text.contains("imported 2 episodes"), "{text}");
    // A v2.1 dataset is refused with the conversion command.
    let info = ds.join("meta/info.json");
    let text21 = std::fs::read_to_string(&info)
        .unwrap()
        .replace("\"v3.0\"", "\"v2.1\"");
    std::fs::write(&info, text21).unwrap();
    let (ok, text) = expo_ft(&[
        "import-lerobot",
        ds.to_str().unwrap(),
        "--out",
        tmp.path().join("x").to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("convert_dataset_v21_to_v30"), "{text}");
}

/// `expo-ft suite --smoke` over one seed: 2 final trials, 2 cells at a
/// time, into `out` (and `record` where given).
fn smoke_suite(
    task: &str,
    methods: &str,
    budget: &str,
    out: &Path,
    record: Option<&Path>,
) -> (bool, String) {
    let mut args = vec![
        "suite",
        "--tasks",
        task,
        "--methods",
        methods,
        "--seeds",
        "1",
        "--budget",
        budget,
        "--trials",
        "2",
        "--jobs",
        "2",
        "--smoke",
        "--out",
        out.to_str().unwrap(),
    ];
    if let Some(r) = record {
        args.extend(["--record", r.to_str().unwrap()]);
    }
    expo_ft(&args)
}

#[test]
fn a_smoke_suite_runs_every_cell_once_and_reports_them() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("suite");
    let record = tmp.path().join("record");
    let run = |out: &Path| smoke_suite("insert", "expo-ft,sft,hg-dagger", "30", out, Some(&record));
    let (ok, text) = run(&out);
    assert!(ok, "{text}");
    assert!(text.contains("3 to run"), "{text}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 4, "{csv}");
    assert!(rows[1].starts_with("insert,expo-ft,0,") && rows[2].starts_with("insert,sft,0,"));
    assert!(rows[3].starts_with("insert,hg-dagger,0,"), "{csv}");
    // The SFT cell has no online phase; the EXPO-FT cell ran its budget.
    let fields = |r: &str| r.split(',').map(String::from).collect::<Vec<_>>();
    assert_eq!(fields(rows[2])[12], "0");
    assert!(fields(rows[1])[12].parse::<u64>().unwrap() >= 30);
    assert_eq!(fields(rows[1])[9], "2");
    assert!(out.join("insert.png").is_file() && out.join("results.md").is_file());
    // A second run finds every cell finished and runs nothing.
    let (ok, text) = run(&out);
    assert!(ok, "{text}");
    assert!(text.contains("3 finished, 0 to run"), "{text}");
    // On another machine (a fresh --out) the record restores the finished
    // cells: nothing runs and the report is the same.
    let fresh = tmp.path().join("fresh");
    let (ok, text) = run(&fresh);
    assert!(ok, "{text}");
    assert!(text.contains("3 finished cell(s) restored"), "{text}");
    assert!(text.contains("3 finished, 0 to run"), "{text}");
    assert_eq!(
        std::fs::read_to_string(fresh.join("results.csv")).unwrap(),
        csv
    );
    assert_eq!(
        std::fs::read_to_string(record.join("results.csv")).unwrap(),
        csv
    );
    // A later suite of other cells, run without the record and then given
    // it: its finished cell goes into the record without running again;
    // its own report has its cells, the record's has all four.
    let later_out = tmp.path().join("later");
    let (ok, text) = smoke_suite("insert", "no-interventions", "30", &later_out, None);
    assert!(ok && text.contains("1 to run"), "{text}");
    let (ok, text) = smoke_suite(
        "insert",
        "no-interventions",
        "30",
        &later_out,
        Some(&record),
    );
    assert!(ok, "{text}");
    assert!(text.contains("1 finished cell(s) recorded into"), "{text}");
    assert!(text.contains("1 finished, 0 to run"), "{text}");
    let later = std::fs::read_to_string(later_out.join("results.csv")).unwrap();
    assert_eq!(later.lines().count(), 2, "{later}");
    let all = std::fs::read_to_string(record.join("results.csv")).unwrap();
    assert_eq!(all.lines().count(), 5, "{all}");
    assert!(
        all.contains("insert,no-interventions,0,") && all.contains("insert,sft,0,"),
        "{all}"
    );
    let (ok, text) = expo_ft(&[
        "suite",
        "--methods",
        "hil-sirl",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("unknown method"), "{text}");
}

#[test]
fn a_smoke_suite_trains_and_evaluates_the_rl_baselines() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("suite");
    let (ok, text) = smoke_suite("cube-pick", "hil-serl,dsrl", "40", &out, None);
    assert!(ok, "{text}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert!(rows[1].starts_with("cube-pick,hil-serl,0,"), "{csv}");
    assert!(rows[2].starts_with("cube-pick,dsrl,0,"), "{csv}");
    for (method, metric) in [("hil-serl", "actor_loss"), ("dsrl", "distill_loss")] {
        let run = out.join("cube-pick").join(method).join("s0/run");
        let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(
            config.contains(&format!("algorithm = \"{method}\"")),
            "{config}"
        );
        // Its update rounds ran and logged the method's own figures.
        let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert!(metrics.contains(metric), "{method}: {metrics}");
        let (ok, text) = expo_ft(&[
            "eval",
            "--checkpoint",
            run.join("checkpoint").to_str().unwrap(),
            "--trials",
            "1",
        ]);
        assert!(ok && text.contains(&format!("{method} policy")), "{text}");
    }
    // EXPO-FT's own commands refuse a baseline's run by name.
    let run = out.join("cube-pick/dsrl/s0/run");
    let (ok, text) = expo_ft(&["q-bias", "--run", run.to_str().unwrap()]);
    assert!(!ok && text.contains("algorithm is dsrl"), "{text}");
}

#[test]
fn plot_compare_draws_runs_into_one_figure_and_names_bad_arguments() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, successes: u32| {
        let d = tmp.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        let evals: String = (0..3)
            .map(|i| {
                format!(
                    "{{\"online_steps\":{},\"successes\":{},\"trials\":30}}\n",
                    i * 1000,
                    successes + i
                )
            })
            .collect();
        std::fs::write(d.join("evals.jsonl"), evals).unwrap();
        std::fs::write(
            d.join("metrics.jsonl"),
            "{\"online_steps\":100,\"intervention_rate\":0.2,\"length\":100}\n",
        )
        .unwrap();
        d.to_str().unwrap().to_string()
    };
    let (a, b) = (run("fp32", 20), run("bf16", 10));
    let out = tmp.path().join("compare.png");
    let out_s = out.to_str().unwrap();
    let compare = |labels: &str| {
        expo_ft(&[
            "plot",
            "--compare",
            &a,
            &b,
            "--labels",
            labels,
            "--out",
            out_s,
        ])
    };
    let (ok, text) = compare("float32,bfloat16");
    assert!(ok, "{text}");
    assert!(text.contains("2 runs"), "{text}");
    let png = std::fs::read(&out).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // Two panels side by side: IHDR's width is two panels'.
    let width = u32::from_be_bytes([png[16], png[17], png[18], png[19]]);
    assert_eq!(width, 2 * expo_learner::plot::PANEL_W);

    let (ok, text) = compare("one");
    assert!(
        !ok && text.contains("--labels names 1 line(s) for 2 run(s)"),
        "{text}"
    );
    let missing = tmp.path().join("nope");
    let (ok, text) = expo_ft(&[
        "plot",
        "--compare",
        missing.to_str().unwrap(),
        "--out",
        out_s,
    ]);
    assert!(!ok && text.contains("evals.jsonl"), "{text}");
    let (ok, text) = expo_ft(&["plot", "--compare", &a]);
    assert!(!ok && text.contains("--out"), "{text}");
    let (ok, text) = expo_ft(&["plot"]);
    assert!(!ok && text.contains("--run"), "{text}");
}
