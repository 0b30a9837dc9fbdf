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

/// Reads every episode file of a store with nothing of the project's
/// store code: frames `[u32 LE length][u32 LE CRC-32][msgpack]`, checked,
/// then `{"Begin": meta}`, `{"Step": ...}`..., `{"End": ...}`. Returns
/// ((actor, actor episode), steps) per complete episode, and the number
/// of files without an End.
/// (actor, its episode number) of a stored episode.
type Who = (String, u64);

fn independent_read(episodes: &Path) -> (Vec<(Who, usize)>, usize) {
    use rmpv::Value;
    let key = |v: &Value, k: &str| -> Option<Value> {
        v.as_map()?
            .iter()
            .find(|(kk, _)| kk.as_str() == Some(k))
            .map(|(_, vv)| vv.clone())
    };
    let mut out = Vec::new();
    let mut open = 0;
    let mut files: Vec<_> = std::fs::read_dir(episodes)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "ep"))
        .collect();
    files.sort();
    for path in files {
        let bytes = std::fs::read(&path).unwrap();
        let (mut at, mut who, mut steps, mut ended) = (0usize, None, 0usize, false);
        while at + 8 <= bytes.len() {
            let len = u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().unwrap());
            let Some(payload) = bytes.get(at + 8..at + 8 + len) else {
                break; // a torn tail
            };
            assert_eq!(
                crc32fast::hash(payload),
                crc,
                "{}: bad checksum at {at}",
                path.display()
            );
            let v = rmpv::decode::read_value(&mut &payload[..]).unwrap();
            if let Some(meta) = key(&v, "Begin") {
                who = key(&meta, "actor").and_then(|a| {
                    Some((
                        key(&a, "actor")?.as_str()?.to_string(),
                        key(&a, "episode")?.as_u64()?,
                    ))
                });
            } else if key(&v, "Step").is_some() {
                steps += 1;
            } else if key(&v, "End").is_some() {
                ended = true;
            }
            at += 8 + len;
        }
        match (who, ended) {
            (Some(w), true) => out.push((w, steps)),
            (_, false) => open += 1,
            (None, true) => {} // demos and evaluations
        }
    }
    (out, open)
}

/// The number an actor's summary line gives before `what`.
fn reported(log: &str, what: &str) -> u64 {
    let line = log
        .lines()
        .rev()
        .find(|l| l.contains(what))
        .unwrap_or_else(|| panic!("{log}"));
    let before = &line[..line.find(what).unwrap()];
    before
        .split(|c: char| !c.is_ascii_digit())
        .rfind(|s| !s.is_empty())
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn twenty_kills_of_the_server_under_two_actors_lose_and_duplicate_nothing() {
    use rand::{Rng, SeedableRng};
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.toml");
    std::fs::write(&cfg, TINY.replace("steps = 480", "steps = 9600")).unwrap();
    let run = tmp.path().join("run");
    let port = free_port().to_string();
    let url = format!("ws://127.0.0.1:{port}");
    let (cfg_s, run_s) = (cfg.to_str().unwrap(), run.to_str().unwrap());
    let serve = |k: usize| {
        let mut args = vec![
            "serve", "--config", cfg_s, "--out", run_s, "--port", &port, "--quiet",
        ];
        if k > 0 {
            args.retain(|a| *a != "--config" && *a != cfg_s);
            args.push("--resume");
        }
        spawn(&args, &tmp.path().join(format!("serve{k}.log")))
    };
    let mut server = serve(0);
    let mut actors: Vec<Child> = ["a", "b"]
        .iter()
        .map(|name| {
            spawn(
                &["act", "--server", &url, "--config", cfg_s, "--actor", name],
                &tmp.path().join(format!("act-{name}.log")),
            )
        })
        .collect();
    let t = Instant::now();
    while lines(&run.join("metrics.jsonl")) < 2 && t.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(20));
    }
    // Twenty kills at random moments: mid-episode, mid-round, mid-start-up.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
    let mut kills = 0;
    for k in 1..=20 {
        std::thread::sleep(Duration::from_millis(rng.random_range(100..1200)));
        if let Some(status) = server.try_wait().unwrap() {
            let log = std::fs::read_to_string(tmp.path().join(format!("serve{}.log", k - 1)));
            panic!(
                "server {} exited by itself ({status}) after {kills} kills: {log:?}",
                k - 1
            );
        }
        server.kill().unwrap(); // SIGKILL
        server.wait().unwrap();
        kills += 1;
        server = serve(k);
    }
    let actors_ok: Vec<bool> = actors
        .iter_mut()
        .map(|a| wait(a, Duration::from_secs(300)))
        .collect();
    let server_ok = wait(&mut server, Duration::from_secs(60));
    let logs: Vec<String> = ["a", "b"]
        .iter()
        .map(|n| std::fs::read_to_string(tmp.path().join(format!("act-{n}.log"))).unwrap())
        .collect();
    assert!(actors_ok.iter().all(|&ok| ok), "actors: {logs:?}");
    assert!(server_ok, "last server failed");

    let (episodes, open) = independent_read(&run.join("replay/episodes"));
    assert_eq!(open, 0, "episodes left without an end record");
    let mut seen = std::collections::BTreeSet::new();
    for (who, steps) in &episodes {
        assert!(seen.insert(who.clone()), "episode {who:?} stored twice");
        assert!(
            *steps <= 24,
            "episode {who:?} holds {steps} steps: rollouts spliced"
        );
    }
    for (name, log) in ["a", "b"].iter().zip(&logs) {
        let stored: u64 = episodes
            .iter()
            .filter(|((a, _), _)| a == name)
            .map(|(_, s)| *s as u64)
            .sum();
        assert_eq!(
            reported(log, "steps acknowledged"),
            stored,
            "actor {name}: acknowledged steps against stored ones"
        );
        // Kills during a start-up are bridged by one reconnect; some must
        // have hit the actor mid-run.
        assert!(reported(log, "reconnects") >= 2, "{log}");
    }
    eprintln!("survived {kills} kills; {} episodes stored", episodes.len());
}
