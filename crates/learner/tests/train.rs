//! The training loop on tiny configurations: refusal of an existing run,
//! checkpoint round trip, exact resume, and learning on an easy task.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use expo_algos::expo_ft::{ExpoFt, Layout};
use expo_core::Env;
use expo_learner::metrics::read_lines;
use expo_learner::train::{evaluate_observed, EvalEvent};
use expo_learner::{checkpoint, Limits, Schedule, TrainConfig, Trainer};
use expo_sim::CubePick;
use tch::Tensor;

/// libtorch's random generator is global to the process: tests that train
/// take turns, or their draws interleave and runs stop being reproducible.
static TORCH: Mutex<()> = Mutex::new(());

fn torch_lock() -> MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

fn tiny() -> TrainConfig {
    TrainConfig::tiny()
}

fn vars(agent: &ExpoFt) -> HashMap<String, Tensor> {
    let mut out = HashMap::new();
    for (name, vs) in agent.var_stores() {
        for (k, t) in vs.variables() {
            out.insert(format!("{name}/{k}"), t);
        }
    }
    out
}

#[test]
fn an_existing_run_is_not_overwritten_without_resume() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    drop(t);
    let err = Trainer::open(tiny(), dir.path(), false, false)
        .err()
        .unwrap();
    assert!(err.to_string().contains("--resume"), "{err}");
}

#[test]
fn a_checkpoint_round_trip_is_bit_exact() {
    let _run = assert_round_trip_is_bit_exact(tiny());
}

/// The tiny pi0.5 under LoRA (a frozen vision tower and Gemma weights) as
/// the base policy, from `checkpoint` or random weights.
fn pi05_tiny(checkpoint: Option<std::path::PathBuf>) -> TrainConfig {
    let mut cfg = tiny();
    let mut model = expo_pi05::Pi05Config {
        vocab_size: 480,
        max_token_len: 32,
        gradient_checkpointing: true,
        freeze_vision: true,
        ..expo_pi05::Pi05Config::tiny()
    };
    let lora = expo_pi05::LoraConfig {
        rank: 2,
        alpha: 2.0,
        zero_init_b: true,
    };
    model.vlm_lora = Some(lora.clone());
    model.expert_lora = Some(lora);
    cfg.agent.pi05 = Some(expo_pi05::policy::Pi05PolicyConfig {
        model,
        checkpoint,
        tokenizer: Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../pi05/tests/data/tok/tiny_bpe.model"),
        norm_stats: None,
        prompt: "pick up the cube".into(),
        image_slots: 3,
        bf16: false,
    });
    cfg
}

/// pi0.5 (tiny, random weights, the test tokenizer) as the base policy:
/// the learner trains it and its checkpoint holds every weight and adapter.
#[test]
fn a_pi05_base_trains_and_its_checkpoint_round_trip_is_bit_exact() {
    let _run = assert_round_trip_is_bit_exact(pi05_tiny(None));
}

/// Writes a tiny pi0.5 checkpoint of freshly drawn weights for `cfg`'s
/// base policy.
fn write_base_checkpoint(cfg: &TrainConfig, seed: i64, path: &Path) {
    let mut model = cfg.agent.pi05.as_ref().unwrap().model.clone();
    model.action_horizon = cfg.agent.horizon;
    tch::manual_seed(seed);
    let source = expo_pi05::Pi05::new(model, tch::Device::Cpu).unwrap();
    expo_pi05::load::save_weights(&source, path).unwrap();
}

/// From a base checkpoint, a run's checkpoint holds only what trains and
/// names the base file by hash; it resumes bit-exact from that file and
/// from no other.
#[test]
fn a_pi05_run_from_a_base_checkpoint_saves_only_what_trains_and_resumes_from_that_file_only() {
    let base_dir = tempfile::tempdir().unwrap();
    let base = base_dir.path().join("pi05.safetensors");
    let cfg = pi05_tiny(Some(base.clone()));
    {
        let _torch = torch_lock();
        write_base_checkpoint(&cfg, 7, &base);
    }
    let run = assert_round_trip_is_bit_exact(cfg.clone());
    let ckpt = checkpoint::locate(&run.path().join("checkpoint")).unwrap();
    let _torch = torch_lock();
    let env = CubePick::new(cfg.task.clone()).unwrap();
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let agent = ExpoFt::new(cfg.agent.clone(), layout.clone(), 1, tch::Device::Cpu).unwrap();
    let frozen = agent.frozen_names().clone();
    assert!(
        frozen.iter().any(|k| k.contains("vision_tower")),
        "{frozen:?}"
    );
    assert!(frozen
        .iter()
        .any(|k| k.contains("gemma_expert") && k.contains("q_proj")));
    let saved: Vec<String> = Tensor::read_safetensors(ckpt.join("base.safetensors"))
        .unwrap()
        .into_iter()
        .map(|(k, _)| k)
        .collect();
    assert!(saved.iter().all(|k| !frozen.contains(k)));
    assert!(saved.iter().any(|k| k.contains("lora")), "{saved:?}");
    let base_vars = agent
        .var_stores()
        .into_iter()
        .find(|(n, _)| *n == "base")
        .map(|(_, vs)| vs.variables().len());
    assert_eq!(Some(saved.len() + frozen.len()), base_vars);
    let state = std::fs::read_to_string(ckpt.join("state.json")).unwrap();
    assert!(
        state.contains("frozen_base") && state.contains("sha256"),
        "{state}"
    );
    let (ckpt_bytes, base_bytes) = (
        std::fs::metadata(ckpt.join("base.safetensors"))
            .unwrap()
            .len(),
        std::fs::metadata(&base).unwrap().len(),
    );
    assert!(
        ckpt_bytes < base_bytes / 2,
        "{ckpt_bytes} of {base_bytes} bytes"
    );
    // Another base file under the same name: refused, by hash.
    write_base_checkpoint(&cfg, 8, &base);
    let mut other = ExpoFt::new(cfg.agent.clone(), layout.clone(), 1, tch::Device::Cpu).unwrap();
    let err = checkpoint::load(&ckpt, &mut other).unwrap_err().to_string();
    assert!(
        err.contains("sha256") && err.contains("resume with the file"),
        "{err}"
    );
    // And a base policy without a base checkpoint cannot fill the gap.
    let mut none = ExpoFt::new(pi05_tiny(None).agent, layout, 1, tch::Device::Cpu).unwrap();
    let err = checkpoint::load(&ckpt, &mut none).unwrap_err().to_string();
    assert!(err.contains("no base checkpoint"), "{err}");
}

/// Trains two episodes, then checks that the checkpoint restores every
/// weight, optimiser state and counter; returns the run directory.
fn assert_round_trip_is_bit_exact(cfg0: TrainConfig) -> tempfile::TempDir {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg0.clone(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(2) }).unwrap();
    assert!(t.updates() > 0, "no update round ran");
    let ckpt = checkpoint::locate(&dir.path().join("checkpoint")).unwrap();
    let cfg = checkpoint::load_config(&ckpt).unwrap();
    assert_eq!(cfg, cfg0);
    let env = expo_learner::task::make_env(&cfg).unwrap();
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    // Another seed: every weight differs until the checkpoint is loaded.
    let mut fresh = ExpoFt::new(cfg.agent.clone(), layout, 99, tch::Device::Cpu).unwrap();
    let mut state = checkpoint::load(&ckpt, &mut fresh).unwrap();
    assert!(state.wall_s > 0.0);
    state.wall_s = t.state().wall_s; // the live state counts wall time separately
    assert_eq!(&state, t.state());
    let (a, b) = (vars(&t.agent()), vars(&fresh));
    assert_eq!(a.len(), b.len());
    for (k, v) in &a {
        assert!(v.equal(&b[k]), "{k} differs after the round trip");
    }
    for ((name, x), (_, y)) in t.agent().optimizers().iter().zip(fresh.optimizers().iter()) {
        let ((sx, nx), (sy, ny)) = (x.state(), y.state());
        assert_eq!(nx, ny, "optimiser {name} step count");
        for (k, v) in &sx {
            assert!(v.equal(&sy[k]), "optimiser {name} {k} differs");
        }
    }
    let (ca, cb) = (t.agent().counters(), fresh.counters());
    assert_eq!(ca.updates, cb.updates);
    assert_eq!(ca.rng, cb.rng);
    drop(t);
    dir
}

fn metric_lines(dir: &Path) -> Vec<serde_json::Value> {
    read_lines(&dir.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .map(|mut v| {
            v.as_object_mut().unwrap().remove("wall_s");
            v
        })
        .collect()
}

#[test]
fn a_resumed_run_continues_exactly_like_an_uninterrupted_one() {
    let _torch = torch_lock();
    let straight = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), straight.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(3) }).unwrap();
    drop(t);

    let paused = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), paused.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    drop(t);
    // A new process: everything comes back from the run directory.
    let mut t = Trainer::open(TrainConfig::default(), paused.path(), true, false).unwrap();
    t.run(Limits { episodes: Some(2) }).unwrap();

    let (a, b) = (metric_lines(straight.path()), metric_lines(paused.path()));
    assert_eq!(a.len(), 3);
    assert_eq!(
        a, b,
        "losses, Q statistics and outcomes after the resume differ"
    );
    assert!(a[2]["critic_loss"].as_f64().unwrap() > 0.0);
}

#[test]
fn sft_on_an_easy_task_measurably_improves_the_policy() {
    let _torch = torch_lock();
    // Easy: the cube always at the same spot, the gripper starting above it.
    let mut cfg = tiny();
    cfg.task.workspace_half = 0.005;
    cfg.task.time_limit = 40;
    cfg.demos.episodes = 6;
    cfg.sft.steps = 300;
    cfg.agent.batch_size = 32;
    cfg.agent.base.hidden = vec![128, 128];
    cfg.eval.trials = 6;
    let env = CubePick::new(cfg.task.clone()).unwrap();
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let mut untrained = ExpoFt::new(cfg.agent.clone(), layout, cfg.seed, tch::Device::Cpu).unwrap();
    let mut eval_env = CubePick::new(cfg.task.clone()).unwrap();
    // The observed evaluation shows every observation of every trial and
    // each trial's end, in order, agreeing with the outcome it returns.
    let (mut frames, mut ends) = (0usize, Vec::new());
    let before = evaluate_observed(
        &mut untrained,
        &mut eval_env,
        cfg.eval.trials,
        true,
        &mut |event| match event {
            EvalEvent::Observation { trial, .. } => {
                assert_eq!(trial, ends.len());
                frames += 1;
            }
            EvalEvent::End { trial, success, .. } => ends.push((trial, success)),
        },
    )
    .unwrap();
    assert_eq!(ends.len(), cfg.eval.trials);
    assert!(ends.iter().enumerate().all(|(i, (t, _))| i == *t));
    assert_eq!(ends.iter().filter(|(_, ok)| *ok).count(), before.successes);
    // One observation per step plus each trial's first.
    let steps = (before.mean_length * cfg.eval.trials as f64).round() as usize;
    assert_eq!(frames, steps + cfg.eval.trials);

    cfg.online.steps = 0;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg.clone(), dir.path(), false, false).unwrap();
    let summary = t.run(Limits::default()).unwrap();
    let after = summary.sft.unwrap();
    // Progress (0 far away .. 4 lifted) at the end of each trial: the SFT
    // policy gets much further than the untrained one.
    assert!(
        after.mean_progress > before.mean_progress + 0.25,
        "progress before SFT {:.2}, after {:.2}",
        before.mean_progress,
        after.mean_progress
    );
    assert!(after.successes >= before.successes);
    // Every failed trial is listed once, in order, with how far it got.
    assert!(
        !before.failed.is_empty(),
        "the untrained policy never fails?"
    );
    assert_eq!(before.failed.len(), cfg.eval.trials - before.successes);
    assert!(before.failed.windows(2).all(|w| w[0].0 < w[1].0));
    assert!(before
        .failed
        .iter()
        .all(|(i, p)| *i < cfg.eval.trials && (0.0..=4.0).contains(p)));
    assert_eq!(after.failed.len(), cfg.eval.trials - after.successes);
}

#[test]
fn the_asynchronous_schedule_updates_beside_acting_within_its_budget() {
    let _torch = torch_lock();
    let mut cfg = tiny();
    cfg.online.steps = 240;
    cfg.eval.every = 120;
    cfg.online.schedule = Schedule::Async { every: 8 };
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg.clone(), dir.path(), false, false).unwrap();
    let summary = t.run(Limits::default()).unwrap();
    assert!(summary.online_steps >= 240);
    // The summary's best is the first online evaluation with the most
    // successes.
    let evals = read_lines(&dir.path().join("evals.jsonl")).unwrap();
    let online: Vec<_> = evals.iter().filter(|e| e["policy"] == "expo-ft").collect();
    assert!(online.len() >= 2, "evaluations at 120 and 240 steps");
    let most = online
        .iter()
        .map(|e| e["successes"].as_u64().unwrap())
        .max();
    let first = online
        .iter()
        .find(|e| e["successes"].as_u64() == most)
        .unwrap();
    let best = summary.best.as_ref().unwrap();
    assert_eq!(Some(best.successes as u64), most);
    assert_eq!(Some(best.online_steps), first["online_steps"].as_u64());
    let updates = t.updates();
    // Rate-capped: never more than one round per 8 recorded steps.
    assert!(updates >= 1, "the update thread ran no round");
    assert!(
        updates <= summary.online_steps / 8,
        "{updates} rounds for {} steps",
        summary.online_steps
    );
    let lines = read_lines(&dir.path().join("metrics.jsonl")).unwrap();
    let get = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap();
    for w in lines.windows(2) {
        assert!(get(&w[0], "updates") <= get(&w[1], "updates"));
    }
    // Acting used published weights, never newer than the agent's.
    assert!(lines
        .iter()
        .all(|l| get(l, "acting_version") <= get(l, "updates")));
    assert!(lines.iter().any(|l| get(l, "acting_version") > 0));
    // The episode-level flag agrees with the rate, and the simulated human
    // did step in.
    for l in &lines {
        let rate = l["intervention_rate"].as_f64().unwrap();
        assert_eq!(l["intervened"].as_bool().unwrap(), rate > 0.0);
    }
    assert!(lines.iter().any(|l| l["intervened"] == true));
    // The last checkpoint holds the agent as it ended.
    let env = CubePick::new(cfg.task.clone()).unwrap();
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let mut fresh = ExpoFt::new(cfg.agent.clone(), layout, 99, tch::Device::Cpu).unwrap();
    let state = checkpoint::load(&dir.path().join("checkpoint"), &mut fresh).unwrap();
    assert_eq!(fresh.updates(), updates);
    assert_eq!(state.online_steps, summary.online_steps);
    drop(t);
    // A paused asynchronous run resumes from its checkpoint.
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg.clone(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(4) }).unwrap();
    let (steps, rounds) = (t.state().online_steps, t.updates());
    drop(t);
    let mut t = Trainer::open(cfg, dir.path(), true, false).unwrap();
    assert_eq!(t.state().online_steps, steps);
    assert_eq!(t.updates(), rounds);
    let summary = t.run(Limits::default()).unwrap();
    assert!(summary.online_steps >= 240 && t.updates() >= rounds);
}

#[test]
fn a_run_directory_has_one_trainer_at_a_time() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let first = Trainer::open(tiny(), dir.path(), false, false).unwrap();
    let err = Trainer::open(tiny(), dir.path(), true, false)
        .err()
        .expect("a second trainer on the same run directory");
    assert!(err.to_string().contains("in use by another"), "{err}");
    drop(first);
    Trainer::open(tiny(), dir.path(), true, false).unwrap();
}

#[test]
fn a_discarded_episode_never_reaches_the_replay() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    // A keyboard recording: nothing for two ticks, then Tab (discard).
    let rec = dir.path().join("keys.txt");
    std::fs::write(&rec, "\n\n09\n").unwrap();
    let mut cfg = tiny();
    cfg.actor.device.kind = expo_learner::actor::DeviceKind::Keyboard;
    cfg.actor.device.replay = Some(rec);
    let run = dir.path().join("run");
    let mut t = Trainer::open(cfg, &run, false, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    let buffer = t.buffer();
    let online: Vec<_> = buffer
        .episodes()
        .iter()
        .filter(|e| e.meta.kind == expo_core::EpisodeKind::Online)
        .collect();
    assert_eq!(t.state().discarded_episodes, 1);
    assert_eq!(
        online.len(),
        1,
        "the discarded episode is not in the replay"
    );
    // Only the kept episode's steps count.
    assert_eq!(t.state().online_steps, online[0].len() as u64);
    let store = expo_replay::EpisodeStore::open(&run.join("replay")).unwrap();
    let (stored, incomplete) = store.load_complete().unwrap();
    assert!(
        incomplete.is_empty(),
        "no file of the discarded episode is left"
    );
    assert_eq!(stored.len(), buffer.episodes().len());
    let lines = metric_lines(&run);
    assert_eq!(lines.len(), 1);
    // The keyboard never engaged: no human step.
    assert_eq!(lines[0]["intervened"], false);
    assert_eq!(lines[0]["intervention_rate"], 0.0);
}

/// The bridge fixture env (python/tests/tiny_env.py), or `None` after
/// saying why when Python or `.deps/gym` is missing.
fn gym_fixture() -> Option<expo_gym::GymConfig> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let deps = root.join(".deps/gym");
    if !deps.join("gymnasium").is_dir() {
        eprintln!(
            "SKIPPED: gymnasium not installed in {}; run scripts/setup.sh",
            deps.display()
        );
        return None;
    }
    let mut cfg = expo_gym::GymConfig::from_toml_str(
        r#"
        env_id = "ExpoTiny-v0"
        imports = ["tiny_env"]
        state_keys = ["state"]
        success_key = "is_success"
        forward_stderr = false
        cameras = { "pixels/top" = "top" }
        "#,
    )
    .unwrap();
    cfg.pythonpath = vec![deps, root.join("python/tests")];
    let runs = std::process::Command::new(cfg.python_executable())
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !runs {
        eprintln!("SKIPPED: no Python 3 for the gym bridge");
        return None;
    }
    Some(cfg)
}

#[test]
fn the_learner_trains_on_a_gymnasium_env_through_the_bridge() {
    let Some(mut bridge) = gym_fixture() else {
        return;
    };
    let _torch = torch_lock();
    let made = tempfile::NamedTempFile::new().unwrap();
    bridge.kwargs.insert(
        "made_log".into(),
        toml::Value::String(made.path().display().to_string()),
    );
    let mut cfg = tiny();
    // The fixture succeeds after 3 steps whose actions are positive in both
    // dimensions: the scripted pick toward a far target does that.
    cfg.gym = Some(expo_learner::task::GymTask {
        bridge,
        demo: Some(expo_learner::task::ScriptedPick {
            target: [50.0, 50.0, 0.0],
            tcp: [0, 1, 2],
            step_m: 0.1,
            gripper_open: 0.0,
            gripper_close: 0.0,
            close_ticks: 6,
            reach_tol: 0.01,
            noise: 0.0,
        }),
    });
    cfg.actor.device.kind = expo_learner::actor::DeviceKind::None;
    cfg.online.steps = 40;
    cfg.eval.every = 20;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg.clone(), dir.path(), false, false).unwrap();
    let summary = t.run(Limits::default()).unwrap();
    assert!(summary.online_steps >= 40);
    let (obs, act) = t.specs();
    assert_eq!((obs.cameras[0].height, act.dim()), (16, 2));
    let buffer = t.buffer();
    let demos: Vec<_> = buffer
        .episodes()
        .iter()
        .filter(|e| e.meta.kind == expo_core::EpisodeKind::Demonstration)
        .collect();
    assert_eq!(demos.len(), 2);
    assert!(demos
        .iter()
        .all(|e| e.success() && e.meta.task == "ExpoTiny-v0"));
    // The demonstrator's actions are stored in the policy's units: both
    // positive and within [-1, 1].
    assert!(demos[0].steps.iter().all(|s| s
        .action
        .as_slice()
        .iter()
        .all(|v| *v > 0.0 && *v <= 1.0)));
    let online = buffer.num_episodes(expo_replay::SampleFrom::Online);
    assert!(online >= 1);
    assert_eq!(metric_lines(dir.path()).len(), online);
    // Demonstrations, evaluations and episodes all ran on one env: one
    // bridge child (a robot takes one connection).
    let children = std::fs::read_to_string(made.path()).unwrap();
    assert_eq!(children.lines().count(), 1, "{children}");
    // The config, with its [gym] section, reads back for --resume.
    drop(buffer);
    drop(t);
    let again = Trainer::open(TrainConfig::default(), dir.path(), true, false).unwrap();
    assert_eq!(again.config().gym, cfg.gym);
    drop(again);
    // A task without a demonstrator (a real robot) needs a LeRobotDataset,
    // and says so.
    let mut no_demo = cfg.clone();
    if let Some(g) = no_demo.gym.as_mut() {
        g.demo = None;
    }
    let dir = tempfile::tempdir().unwrap();
    let err = match Trainer::open(no_demo, dir.path(), false, false) {
        Err(e) => e.to_string(),
        Ok(mut t) => t
            .run(Limits::default())
            .expect_err("trained without demonstrations")
            .to_string(),
    };
    assert!(err.contains("demos.lerobot"), "{err}");
}

/// The tiny run on the insert task: the same small nets and schedule.
fn insert_tiny() -> TrainConfig {
    let mut cfg = tiny();
    cfg.insert = Some(expo_sim::InsertConfig {
        image_size: 16,
        time_limit: 24,
        ..expo_sim::InsertConfig::default()
    });
    cfg
}

#[test]
fn the_insert_task_trains_with_its_own_expert_and_human_and_resumes_bit_exactly() {
    let dir = assert_round_trip_is_bit_exact(insert_tiny());
    let _torch = torch_lock();
    let mut cfg = insert_tiny();
    cfg.human.watch = expo_sim::Watch::Always;
    cfg.human.patience = 2;
    let mut t = Trainer::open(cfg, dir.path(), true, false).unwrap();
    t.run(Limits { episodes: Some(6) }).unwrap();
    let buffer = t.buffer();
    let episodes = buffer.episodes();
    assert!(episodes.iter().all(|e| e.meta.task == "insert"));
    assert!(episodes
        .iter()
        .flat_map(|e| &e.steps)
        .all(|s| s.action.as_slice().len() == 4 && s.observation.proprio.len() == 4));
    let demos = demonstrations(&t);
    assert!(!demos.is_empty() && demos.iter().all(|e| e.success()));
    // The watching human (the insert expert) stepped in on a stalled policy.
    assert!(
        t.recent_outcomes().human_steps > 0,
        "no human step on insert"
    );
}

#[test]
fn the_pool_shot_task_trains_with_its_own_expert_and_resumes_bit_exactly() {
    let mut cfg = tiny();
    cfg.pool_shot = Some(expo_sim::PoolShotConfig {
        image_size: 16,
        time_limit: 80,
        ..expo_sim::PoolShotConfig::default()
    });
    let dir = assert_round_trip_is_bit_exact(cfg.clone());
    let _torch = torch_lock();
    let mut t = Trainer::open(cfg, dir.path(), true, false).unwrap();
    t.run(Limits { episodes: Some(4) }).unwrap();
    let buffer = t.buffer();
    let episodes = buffer.episodes();
    assert!(episodes.iter().all(|e| e.meta.task == "pool-shot"));
    assert!(episodes
        .iter()
        .flat_map(|e| &e.steps)
        .all(|s| s.action.as_slice().len() == 3 && s.observation.proprio.len() == 3));
    let demos = demonstrations(&t);
    assert!(!demos.is_empty() && demos.iter().all(|e| e.success()));
}

/// The tiny run of a SAC baseline (`algorithm`): both train, evaluate and
/// resume bit-exactly through the generic trainer.
fn sac_tiny(algorithm: expo_algos::Algorithm) -> TrainConfig {
    let mut cfg = tiny();
    cfg.algorithm = algorithm;
    cfg.sac.utd = 2;
    cfg.sac.actor.hidden = vec![16];
    if algorithm == expo_algos::Algorithm::HilSerl {
        cfg.sft.steps = 0;
    }
    cfg
}

#[test]
fn the_sac_baselines_train_and_resume_bit_exactly() {
    use expo_algos::{Algorithm, SacAgent};
    for algorithm in [Algorithm::HilSerl, Algorithm::Dsrl] {
        let cfg = sac_tiny(algorithm);
        let _torch = torch_lock();
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let whole = {
            let mut t = Trainer::<SacAgent>::open_sac(cfg.clone(), a.path(), false, false).unwrap();
            t.run(Limits::default()).unwrap()
        };
        let halves = {
            let mut t = Trainer::<SacAgent>::open_sac(cfg.clone(), b.path(), false, false).unwrap();
            t.run(Limits { episodes: Some(3) }).unwrap();
            drop(t);
            let mut t = Trainer::<SacAgent>::open_sac(cfg.clone(), b.path(), true, false).unwrap();
            t.run(Limits::default()).unwrap()
        };
        assert!(whole.online_steps >= cfg.online.steps, "{algorithm}");
        assert_eq!(whole.online_steps, halves.online_steps, "{algorithm}");
        let read = |d: &std::path::Path| std::fs::read_to_string(d.join("evals.jsonl")).unwrap();
        let strip = |s: String| {
            s.lines()
                .map(|l| l.split("\"wall_s\"").next().unwrap_or_default().to_string())
                .collect::<Vec<_>>()
        };
        assert_eq!(strip(read(a.path())), strip(read(b.path())), "{algorithm}");
        let metrics = std::fs::read_to_string(a.path().join("metrics.jsonl")).unwrap();
        assert!(
            metrics.contains("\"actor_loss\""),
            "{algorithm}: rounds ran"
        );
        // EXPO-FT's opener refuses the run by name.
        let err = Trainer::open(cfg.clone(), a.path(), true, false)
            .err()
            .expect("an EXPO-FT opener on a baseline's run")
            .to_string();
        assert!(err.contains(&format!("algorithm is {algorithm}")), "{err}");
    }
}

#[test]
fn update_rounds_start_after_the_warm_up_episodes_and_count_steps_from_there() {
    let _torch = torch_lock();
    for schedule in [
        Schedule::PerEpisode { rounds: 1 },
        Schedule::PerStep { every: 5 },
    ] {
        let mut cfg = tiny();
        cfg.online.updates_after_episodes = 3;
        cfg.online.schedule = schedule.clone();
        let dir = tempfile::tempdir().unwrap();
        let mut t = Trainer::open(cfg, dir.path(), false, false).unwrap();
        t.run(Limits { episodes: Some(6) }).unwrap();
        let from = t.state().updates_from_step.expect("rounds began");
        let lines = metric_lines(dir.path());
        let get = |l: &serde_json::Value, k: &str| l[k].as_u64().unwrap();
        // None in the three warm-up episodes; the third marks the start.
        assert!(
            lines[..3].iter().all(|l| get(l, "updates") == 0),
            "{schedule:?}"
        );
        assert_eq!(from, get(&lines[2], "online_steps"), "{schedule:?}");
        let steps = get(&lines[5], "online_steps");
        let want = match schedule {
            Schedule::PerEpisode { .. } => 3,
            _ => (steps - from) / 5,
        };
        assert_eq!(get(&lines[5], "updates"), want, "{schedule:?}");
    }
}

#[test]
fn the_simulated_human_follows_the_replays_recent_failures_and_human_steps() {
    let _torch = torch_lock();
    let mut cfg = tiny();
    cfg.human.window = 4;
    cfg.human.watch = expo_sim::Watch::Always;
    let budget = cfg.human.budget_steps;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(cfg, dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(6) }).unwrap();
    let lines = metric_lines(dir.path());
    let recent = t.recent_outcomes();
    let failed = |l: &serde_json::Value| {
        !l["success"].as_bool().unwrap() || l["intervention_rate"].as_f64().unwrap() > 0.0
    };
    assert_eq!(recent.episodes, 4);
    assert_eq!(
        recent.failures as usize,
        lines[2..].iter().filter(|l| failed(l)).count()
    );
    let human: f64 = lines
        .iter()
        .map(|l| l["intervention_rate"].as_f64().unwrap() * l["length"].as_f64().unwrap())
        .sum();
    assert_eq!(recent.human_steps, human.round() as u64);
    // Within the budget, `watch = "always"` watches every episode.
    assert!(recent.human_steps < budget);
    assert!(
        lines.iter().all(|l| l["watched"].as_bool().unwrap()),
        "{lines:?}"
    );
}

/// Every file under `dir` with its bytes.
fn snapshot(dir: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn resume_without_the_checkpoint_state_is_refused_and_touches_no_episode() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(2) }).unwrap();
    drop(t);
    std::fs::remove_file(dir.path().join("checkpoint/state.json")).unwrap();
    let replay = dir.path().join("replay");
    let before = snapshot(&replay);
    for resume in [true, false] {
        let err = Trainer::open(tiny(), dir.path(), resume, false)
            .err()
            .expect("a run without its checkpoint state started over");
        let msg = err.to_string();
        assert!(msg.contains("state.json is missing"), "{msg}");
        assert!(msg.contains("2 online episodes"), "{msg}");
    }
    assert_eq!(snapshot(&replay), before, "the replay changed");
}

#[test]
fn a_damaged_episode_blocks_resume_until_quarantined_and_then_the_run_goes_on() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(2) }).unwrap();
    drop(t);
    let store = expo_replay::EpisodeStore::open(&dir.path().join("replay")).unwrap();
    let last = *store.episode_ids().unwrap().last().unwrap();
    let path = store.episode_path(last);
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0x40; // inside the End record
    std::fs::write(&path, &bytes).unwrap();

    let err = Trainer::open(tiny(), dir.path(), true, false)
        .err()
        .unwrap();
    assert!(err.is_damaged_episode(), "{err}");
    assert_eq!(
        std::fs::read(&path).unwrap(),
        bytes,
        "the damaged file changed"
    );

    let moved = expo_learner::quarantine_damaged(dir.path()).unwrap();
    assert_eq!(moved.len(), 1);
    assert_eq!(moved[0].id, last);
    assert_eq!(std::fs::read(&moved[0].to).unwrap(), bytes);
    assert!(moved[0].intact_steps > 0);
    let mut t = Trainer::open(tiny(), dir.path(), true, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    assert!(t.state().online_episodes >= 2);
}

#[test]
fn a_damaged_or_non_finite_checkpoint_is_refused_by_name() {
    let _torch = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(tiny(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    let ckpt = dir.path().join("checkpoint");
    let fresh = || {
        let cfg = tiny();
        let env = CubePick::new(cfg.task.clone()).unwrap();
        let layout = Layout::new(env.observation_spec(), env.action_spec());
        ExpoFt::new(cfg.agent.clone(), layout, 7, tch::Device::Cpu).unwrap()
    };
    assert!(checkpoint::load(&ckpt, &mut fresh()).is_ok());

    // One flipped byte in a tensor file: the checksum refuses it.
    let file = ckpt.join("critic.safetensors");
    let good = std::fs::read(&file).unwrap();
    let mut bad = good.clone();
    let n = bad.len();
    bad[n - 5] ^= 0x01;
    std::fs::write(&file, &bad).unwrap();
    let err = checkpoint::load(&ckpt, &mut fresh()).err().unwrap();
    assert!(
        err.to_string().contains("critic.safetensors is damaged"),
        "{err}"
    );
    std::fs::write(&file, &good).unwrap();

    // A diverged agent's checkpoint (checksums consistent, values NaN).
    let other = tempfile::tempdir().unwrap();
    let agent = fresh();
    let (_, vs) = agent.var_stores()[3]; // the edit policy
    let (name, w) = vs.variables().into_iter().next().unwrap();
    tch::no_grad(|| {
        let _ = w.view([-1]).get(0).fill_(f64::NAN);
    });
    let state = t.state().clone();
    checkpoint::save(&other.path().join("checkpoint"), &agent, &state, &tiny()).unwrap();
    let err = checkpoint::load(&other.path().join("checkpoint"), &mut fresh())
        .err()
        .unwrap();
    let msg = err.to_string();
    assert!(
        msg.contains("edit.safetensors") && msg.contains(&name),
        "{msg}"
    );
    assert!(msg.contains("NaN or infinite"), "{msg}");
}

fn demonstrations(t: &Trainer) -> Vec<expo_core::Episode> {
    t.buffer()
        .episodes()
        .iter()
        .filter(|e| e.meta.kind == expo_core::EpisodeKind::Demonstration)
        .cloned()
        .collect()
}

#[test]
fn demonstrations_can_come_from_a_lerobot_dataset() {
    let _torch = torch_lock();
    // The scripted expert's demos of one tiny run, as a LeRobotDataset...
    let first = tempfile::tempdir().unwrap();
    let cfg = tiny();
    let mut t = Trainer::open(cfg.clone(), first.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(0) }).unwrap();
    let demos = demonstrations(&t);
    assert!(!demos.is_empty());
    drop(t);
    let store = expo_replay::EpisodeStore::open(&first.path().join("replay")).unwrap();
    let (obs, act) = (
        store.header().observation_spec.clone(),
        store.header().action_spec.clone(),
    );
    let dataset = first.path().join("lerobot");
    expo_lerobot::write(&demos, &obs, &act, 10.0, None, &dataset, &|_| "pick".into()).unwrap();
    // ... are the demonstrations of a second run, step for step.
    let second = tempfile::tempdir().unwrap();
    let mut cfg2 = cfg.clone();
    cfg2.demos.lerobot = Some(dataset.clone());
    cfg2.demos.episodes = 0;
    let mut t = Trainer::open(cfg2, second.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(0) }).unwrap();
    let got = demonstrations(&t);
    assert_eq!(got.len(), demos.len());
    for (a, b) in demos.iter().zip(&got) {
        assert_eq!(a.steps.len(), b.steps.len());
        for (x, y) in a.steps.iter().zip(&b.steps) {
            assert_eq!(x.observation, y.observation);
            assert_eq!(x.action, y.action);
            assert_eq!(y.source, expo_core::Source::Demonstration);
        }
        assert!(b.success());
    }
    // A dataset whose actions do not fit the task is refused by name.
    let wrong = second.path().join("wrong");
    let narrow = expo_core::ActionSpec::symmetric_unit(&["a", "b"]);
    let mut short = demos[0].clone();
    for s in &mut short.steps {
        s.action = expo_core::Action::new(s.action.as_slice()[..2].to_vec());
    }
    expo_lerobot::write(&[short], &obs, &narrow, 10.0, None, &wrong, &|_| {
        "pick".into()
    })
    .unwrap();
    let third = tempfile::tempdir().unwrap();
    let mut cfg3 = cfg;
    cfg3.demos.lerobot = Some(wrong);
    let Err(err) = Trainer::open(cfg3, third.path(), false, false)
        .and_then(|mut t| t.run(Limits { episodes: Some(0) }))
    else {
        panic!("a 2-d action dataset for a 5-d task was accepted");
    };
    assert!(err.to_string().contains("action"), "{err}");
}
