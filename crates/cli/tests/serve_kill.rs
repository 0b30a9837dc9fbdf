//! `kill -9` of `expo-ft serve` mid-run, then `serve --resume`: the actor
//! reconnects, re-joins its episode, and at the end every step the server
//! counted is stored exactly once.

use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const TINY: &str = r#"
seed = 4
[task]
image_size = 16
time_limit = 24
[demos]
episodes = 2
[sft]
steps = 2
[online]
steps = 480
schedule = { kind = "per-episode", rounds = 1 }
[eval]
trials = 1
every = 10000
[agent]
horizon = 4
replan = 4
num_samples = 2
utd = 1
batch_size = 4
base_steps = 1
flow_steps = 2
[agent.critic]
members = 2
hidden = [16]
[agent.edit]
hidden = [16]
[agent.critic_encoder]
proprio_dim_out = 8
[agent.critic_encoder.image]
filters = 4
out_dim = 8
[agent.base]
horizon = 4
hidden = [16]
[agent.base.encoder]
proprio_dim_out = 8
[agent.base.encoder.image]
filters = 4
out_dim = 8
"#;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn(args: &[&str], log: &Path) -> Child {
    let f = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_expo-ft"))
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(f)
        .spawn()
        .unwrap()
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p).map_or(0, |t| t.lines().count())
}

fn wait(child: &mut Child, limit: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < limit {
        if let Some(status) = child.try_wait().unwrap() {
            return status.success();
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    false
}

#[test]
fn kill_9_of_the_server_loses_no_acknowledged_step() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, TINY).unwrap();
    let run = tmp.path().join("run");
    let port = free_port().to_string();
    let url = format!("ws://127.0.0.1:{port}");
    let (cfg_s, run_s) = (cfg.to_str().unwrap(), run.to_str().unwrap());
    let serve = |resume: bool, log: &str| {
        let mut args = vec![
            "serve", "--config", cfg_s, "--out", run_s, "--port", &port, "--quiet",
        ];
        if resume {
            args.push("--resume");
        }
        spawn(&args, &tmp.path().join(log))
    };
    let mut server = serve(false, "serve1.log");
    let mut actor = spawn(
        &["act", "--server", &url, "--config", cfg_s, "--actor", "a"],
        &tmp.path().join("act.log"),
    );
    // Let it store a few episodes, then kill the server without warning.
    let t = Instant::now();
    while lines(&run.join("metrics.jsonl")) < 4 && t.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(lines(&run.join("metrics.jsonl")) >= 4, "training started");
    std::thread::sleep(Duration::from_millis(137));
    server.kill().unwrap(); // SIGKILL
    server.wait().unwrap();
    let mut server = serve(true, "serve2.log");
    let actor_ok = wait(&mut actor, Duration::from_secs(240));
    let server_ok = wait(&mut server, Duration::from_secs(60));
    let act_log = std::fs::read_to_string(tmp.path().join("act.log")).unwrap();
    let serve_log = std::fs::read_to_string(tmp.path().join("serve2.log")).unwrap();
    assert!(actor_ok, "actor: {act_log}");
    assert!(server_ok, "server: {serve_log}");
    assert!(act_log.contains("reconnecting"), "{act_log}");

    let store = expo_replay::EpisodeStore::open(&run.join("replay")).unwrap();
    let (episodes, incomplete) = store.load_complete().unwrap();
    assert!(incomplete.is_empty(), "open episodes left: {incomplete:?}");
    let mine: Vec<_> = episodes
        .iter()
        .filter_map(|e| e.meta.actor.as_ref().map(|a| (a.episode, e.len())))
        .collect();
    // Each of the actor's episodes stored once, in order, none skipped.
    let numbers: Vec<u64> = mine.iter().map(|m| m.0).collect();
    assert_eq!(numbers, (0..numbers.len() as u64).collect::<Vec<_>>());
    let stored: usize = mine.iter().map(|m| m.1).sum();
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!(
        state["trainer"]["online_steps"].as_u64().unwrap(),
        stored as u64,
        "the server's step count matches the stored steps exactly"
    );
    assert!(stored >= 480);
}
