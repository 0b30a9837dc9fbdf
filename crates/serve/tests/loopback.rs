//! One server on loopback with real sockets: actors training together,
//! resends, bad input, the openpi route, API keys and dead peers.

mod common;

use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::tiny;
use expo_core::{Action, Env, Observation, Source, StepRecord};
use expo_learner::actor::SimActor;
use expo_learner::{TrainConfig, Trainer};
use expo_replay::{EpisodeFile, EpisodeStore};
use expo_serve::{fingerprint, ActorOptions, RemoteLink, ServeError, ServeOptions, Server};
use expo_sim::CubePick;
use expo_wire::actor::{
    ActorMessage, EpisodeStats, ErrorCode, Outcome, ServerMessage, PROTOCOL_VERSION,
};
use expo_wire::openpi::{self, ObservationKeys};
use rmpv::Value;
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

/// libtorch's generator is process-global: servers of different tests
/// take turns.
static TORCH: Mutex<()> = Mutex::new(());

fn torch_lock() -> MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

struct Running {
    addr: SocketAddr,
    handle: expo_serve::ServerHandle,
    thread: JoinHandle<Result<(), ServeError>>,
}

fn start(cfg: &TrainConfig, dir: &Path, tweak: impl FnOnce(&mut ServeOptions)) -> Running {
    let trainer = Trainer::open(cfg.clone(), dir, true, false).unwrap();
    let mut opts = ServeOptions::loopback(0);
    opts.dead_after = Duration::from_secs(2);
    opts.ping_every = Duration::from_millis(200);
    tweak(&mut opts);
    let server = Server::bind(trainer, opts).unwrap();
    let handle = server.handle().unwrap();
    let addr = handle.addr;
    let thread = std::thread::spawn(move || server.run());
    Running {
        addr,
        handle,
        thread,
    }
}

impl Running {
    fn stop(self) {
        self.handle.stop();
        self.thread.join().unwrap().unwrap();
    }
}

type Ws = WebSocket<TcpStream>;

fn raw(addr: SocketAddr, path: &str, key: Option<&str>) -> Result<Ws, tungstenite::Error> {
    let stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    let mut req = format!("ws://{addr}{path}").into_client_request().unwrap();
    if let Some(k) = key {
        req.headers_mut()
            .insert("Authorization", format!("Api-Key {k}").parse().unwrap());
    }
    tungstenite::client::client(req, stream)
        .map(|(ws, _)| ws)
        .map_err(|e| match e {
            tungstenite::HandshakeError::Failure(e) => e,
            other => panic!("handshake: {other}"),
        })
}

fn recv(ws: &mut Ws) -> Message {
    loop {
        match ws.read().unwrap() {
            Message::Ping(_) | Message::Pong(_) => continue,
            m => return m,
        }
    }
}

fn ask(ws: &mut Ws, m: &ActorMessage) -> ServerMessage {
    ws.send(Message::binary(m.encode())).unwrap();
    reply(ws)
}

fn reply(ws: &mut Ws) -> ServerMessage {
    match recv(ws) {
        Message::Binary(b) => ServerMessage::decode(&b, 1 << 30).unwrap(),
        other => panic!("expected a binary reply, got {other:?}"),
    }
}

fn hello(ws: &mut Ws, cfg: &TrainConfig, actor: &str) -> ServerMessage {
    ask(
        ws,
        &ActorMessage::Hello {
            protocol: PROTOCOL_VERSION,
            fingerprint: fingerprint(cfg),
            actor: actor.into(),
            session: None,
        },
    )
}

/// `n` executed steps from the sim (zero actions), valid for the task.
fn sim_steps(cfg: &TrainConfig, n: usize) -> (Vec<StepRecord>, Observation) {
    let mut env = CubePick::new(cfg.task.clone()).unwrap();
    let mut obs = env.reset(5).unwrap();
    let mut steps = Vec::new();
    for _ in 0..n {
        let t = env.step(&Action::zeros(5)).unwrap();
        steps.push(StepRecord {
            observation: std::mem::replace(&mut obs, t.observation),
            action: Action::zeros(5),
            source: Source::Policy,
            reward: 0.0,
            terminated: false,
            truncated: false,
            success: false,
        });
    }
    (steps, obs)
}

fn error_code(m: &ServerMessage) -> Option<(ErrorCode, String, bool)> {
    match m {
        ServerMessage::Error {
            code,
            message,
            fatal,
        } => Some((*code, message.clone(), *fatal)),
        _ => None,
    }
}

/// Actor `name`'s link to the server at `addr`.
fn connect(addr: SocketAddr, cfg: &TrainConfig, name: &str) -> RemoteLink {
    let opts = ActorOptions::new(
        &format!("ws://{addr}"),
        name,
        &fingerprint(cfg),
        cfg.agent.replan,
    );
    RemoteLink::connect(opts, 0).unwrap()
}

fn run_actor(addr: SocketAddr, cfg: &TrainConfig, name: &str, seed: u64) -> (u64, RemoteLink) {
    let mut link = connect(addr, cfg, name);
    let mut actor = SimActor::sim(
        CubePick::new(cfg.task.clone()).unwrap(),
        cfg.human.clone(),
        seed,
    )
    .unwrap();
    let mut episodes = 0;
    loop {
        match actor.run_episode(&mut link) {
            Ok(_) => episodes += 1,
            Err(_) if link.finished() => return (episodes, link),
            Err(e) => panic!("actor {name}: {e}"),
        }
    }
}

/// The run's checkpointed state (`state.json`).
fn checkpoint_state(dir: &Path) -> serde_json::Value {
    let ckpt = expo_learner::checkpoint::locate(&dir.join("checkpoint")).unwrap();
    serde_json::from_slice(&std::fs::read(ckpt.join("state.json")).unwrap()).unwrap()
}

/// What two actors left behind once `cfg`'s run is done.
struct TwoActors {
    /// Steps in stored online episodes.
    stored: u64,
    state: serde_json::Value,
    metrics: Vec<serde_json::Value>,
}

/// Two actors ("left", "right") train together until the run is done;
/// checks what every schedule must hold: both stored episodes, each
/// counted under its own name, every counted step in exactly one stored
/// episode, one metrics line per episode.
fn train_two_actors(cfg: &TrainConfig, dir: &Path) -> TwoActors {
    let s = start(cfg, dir, |_| {});
    let addr = s.addr;
    let (c1, c2) = (cfg.clone(), cfg.clone());
    let a = std::thread::spawn(move || run_actor(addr, &c1, "left", 1));
    let b = std::thread::spawn(move || run_actor(addr, &c2, "right", 2));
    let (na, _) = a.join().unwrap();
    let (nb, _) = b.join().unwrap();
    // The run is done and both actors left: the server stops by itself.
    s.thread.join().unwrap().unwrap();
    assert!(
        na >= 1 && nb >= 1,
        "both actors stored episodes: {na}, {nb}"
    );
    let store = EpisodeStore::open(&dir.join("replay")).unwrap();
    let (episodes, incomplete) = store.load_complete().unwrap();
    assert!(incomplete.is_empty());
    let online: Vec<_> = episodes.iter().filter(|e| e.meta.actor.is_some()).collect();
    let by = |name: &str| {
        online
            .iter()
            .filter(|e| e.meta.actor.as_ref().unwrap().actor == name)
            .count() as u64
    };
    assert_eq!((by("left"), by("right")), (na, nb));
    let stored = online.iter().map(|e| e.len() as u64).sum();
    let state = checkpoint_state(dir);
    assert_eq!(state["trainer"]["online_steps"].as_u64().unwrap(), stored);
    let metrics = expo_learner::metrics::read_lines(&dir.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.len() as u64, na + nb);
    assert!(metrics.iter().any(|m| m["actor"] == "left"));
    assert!(metrics.iter().any(|m| m["actor"] == "right"));
    TwoActors {
        stored,
        state,
        metrics,
    }
}

#[test]
fn two_actors_train_together_into_one_replay() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let run = train_two_actors(&tiny(150), dir.path());
    assert!(run.stored >= 150);
}

#[test]
fn resent_steps_are_deduplicated_and_a_reconnect_rejoins_the_episode() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let (steps, last_obs) = sim_steps(&cfg, 8);
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    assert!(
        matches!(hello(&mut ws, &cfg, "r1"), ServerMessage::Welcome { ref durable, .. } if durable.is_empty())
    );
    let begun = ask(
        &mut ws,
        &ActorMessage::BeginEpisode {
            episode: 0,
            seed: 9,
        },
    );
    assert!(
        matches!(begun, ServerMessage::Begun { durable: 0, .. }),
        "{begun:?}"
    );
    let send = |ws: &mut Ws, from: usize, to: usize| {
        ask(
            ws,
            &ActorMessage::Steps {
                episode: 0,
                first_seq: from as u64,
                steps: steps[from..to].to_vec(),
            },
        )
    };
    assert_eq!(
        send(&mut ws, 0, 5),
        ServerMessage::Ack {
            episode: 0,
            durable: 5
        }
    );
    // Steps 3 and 4 again (as after a lost ack), then 5..8: only 5..8 are new.
    assert_eq!(
        send(&mut ws, 3, 8),
        ServerMessage::Ack {
            episode: 0,
            durable: 8
        }
    );
    // A pure duplicate is acknowledged without storing anything.
    assert_eq!(
        send(&mut ws, 7, 8),
        ServerMessage::Ack {
            episode: 0,
            durable: 8
        }
    );
    // A gap is refused and names where to resume.
    let gap = ask(
        &mut ws,
        &ActorMessage::Steps {
            episode: 0,
            first_seq: 10,
            steps: steps[0..1].to_vec(),
        },
    );
    let (code, msg, fatal) = error_code(&gap).unwrap();
    assert_eq!(code, ErrorCode::OutOfOrder);
    assert!(msg.contains("resend from 8") && !fatal, "{msg}");
    // The connection drops mid-episode; the actor comes back.
    drop(ws);
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    match hello(&mut ws, &cfg, "r1") {
        ServerMessage::Welcome { durable, .. } => assert_eq!(durable, vec![(0, 8)]),
        other => panic!("{other:?}"),
    }
    let again = ask(
        &mut ws,
        &ActorMessage::BeginEpisode {
            episode: 0,
            seed: 9,
        },
    );
    assert!(
        matches!(again, ServerMessage::Begun { durable: 8, .. }),
        "{again:?}"
    );
    let end = ask(
        &mut ws,
        &ActorMessage::EpisodeEnd {
            episode: 0,
            steps: 8,
            outcome: Outcome::Failure,
            final_observation: last_obs.clone(),
            stats: EpisodeStats::default(),
        },
    );
    let ServerMessage::EpisodeStored { id, .. } = end else {
        panic!("{end:?}")
    };
    // Ending it twice (a lost EpisodeStored) is answered, not stored twice.
    let twice = ask(
        &mut ws,
        &ActorMessage::EpisodeEnd {
            episode: 0,
            steps: 8,
            outcome: Outcome::Failure,
            final_observation: last_obs,
            stats: EpisodeStats::default(),
        },
    );
    assert_eq!(twice, ServerMessage::EpisodeStored { episode: 0, id });
    // The server's own count: 8 stored, 3 resent steps dropped.
    match ask(&mut ws, &ActorMessage::StatsRequest) {
        ServerMessage::Stats {
            online_steps,
            online_episodes,
            actors,
            ..
        } => {
            assert_eq!((online_steps, online_episodes), (8, 1));
            assert_eq!(actors.len(), 1);
            let a = &actors[0];
            assert_eq!(
                (a.actor.as_str(), a.steps, a.duplicates, a.episodes),
                ("r1", 8, 3, 1)
            );
        }
        other => panic!("{other:?}"),
    }
    drop(ws);
    s.stop();
    let store = EpisodeStore::open(&dir.path().join("replay")).unwrap();
    match store.read(id).unwrap() {
        EpisodeFile::Complete(e) => {
            assert_eq!(e.steps, steps);
            assert_eq!(e.meta.seed, 9);
        }
        EpisodeFile::Incomplete { .. } => panic!("episode {id} not closed"),
    }
}

#[test]
fn bad_input_is_named_and_other_clients_keep_being_served() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |o| o.max_frame = 64 << 10);
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    assert!(matches!(
        hello(&mut ws, &cfg, "bad"),
        ServerMessage::Welcome { .. }
    ));
    // Malformed msgpack: named, connection kept.
    ws.send(Message::binary(vec![0xc1, 0x00, 0xff])).unwrap();
    let (code, _, fatal) = error_code(&reply(&mut ws)).unwrap();
    assert_eq!((code, fatal), (ErrorCode::Malformed, false));
    // An unknown message type.
    let unknown = openpi::encode_value(&Value::Map(vec![(
        Value::from("Teleport"),
        Value::Map(vec![]),
    )]));
    ws.send(Message::binary(unknown)).unwrap();
    let (code, msg, _) = error_code(&reply(&mut ws)).unwrap();
    assert_eq!(code, ErrorCode::UnknownMessage, "{msg}");
    assert!(msg.contains("Teleport"), "{msg}");
    // A wrong image shape.
    let (steps, _) = sim_steps(&cfg, 2);
    let mut obs = steps[0].observation.clone();
    obs.cameras
        .insert("side".into(), expo_core::Image::black(20, 16));
    let r = ask(
        &mut ws,
        &ActorMessage::ChunkRequest {
            id: 1,
            observation: obs,
        },
    );
    let (code, msg, _) = error_code(&r).unwrap();
    assert_eq!(code, ErrorCode::BadObservation);
    assert!(msg.contains("20x16") && msg.contains("16x16"), "{msg}");
    // A NaN action in an executed step never reaches the replay.
    assert!(matches!(
        ask(
            &mut ws,
            &ActorMessage::BeginEpisode {
                episode: 0,
                seed: 1
            }
        ),
        ServerMessage::Begun { .. }
    ));
    let mut nan = steps.clone();
    nan[1].action = Action::new(vec![0.0, f32::NAN, 0.0, 0.0, 0.0]);
    let r = ask(
        &mut ws,
        &ActorMessage::Steps {
            episode: 0,
            first_seq: 0,
            steps: nan,
        },
    );
    let (code, msg, _) = error_code(&r).unwrap();
    assert_eq!(code, ErrorCode::BadStep);
    assert!(
        msg.contains("step 1") && msg.contains("action[1]") && msg.contains("NaN"),
        "{msg}"
    );
    // Still served: a valid chunk request works on the same connection.
    let r = ask(
        &mut ws,
        &ActorMessage::ChunkRequest {
            id: 2,
            observation: steps[0].observation.clone(),
        },
    );
    assert!(
        matches!(r, ServerMessage::Chunk { id: 2, ref actions, .. } if actions.len() == 4 * 5),
        "{r:?}"
    );
    // An oversized frame closes that connection only.
    let mut other = raw(s.addr, "/actor", None).unwrap();
    assert!(matches!(
        hello(&mut other, &cfg, "other"),
        ServerMessage::Welcome { .. }
    ));
    let _ = ws.send(Message::binary(vec![0u8; 100 << 10]));
    // Closed with 1009 (message too big), not reset.
    let close = (0..50).find_map(|_| match ws.read() {
        Ok(Message::Close(frame)) => Some(Ok(frame)),
        Err(e) => Some(Err(e.to_string())),
        Ok(_) => None,
    });
    match close {
        Some(Ok(Some(frame))) => {
            assert_eq!(
                frame.code,
                tungstenite::protocol::frame::coding::CloseCode::Size
            );
        }
        other => panic!("the oversized sender was not closed with 1009: {other:?}"),
    }
    let r = ask(&mut other, &ActorMessage::Ping { nonce: 7 });
    assert_eq!(r, ServerMessage::Pong { nonce: 7 });
    // Version and fingerprint mismatches are fatal, with the reason.
    let mut v = raw(s.addr, "/actor", None).unwrap();
    let r = ask(
        &mut v,
        &ActorMessage::Hello {
            protocol: 99,
            fingerprint: fingerprint(&cfg),
            actor: "v".into(),
            session: None,
        },
    );
    let (code, msg, fatal) = error_code(&r).unwrap();
    assert_eq!((code, fatal), (ErrorCode::Version, true));
    assert!(
        msg.contains("99") && msg.contains(&PROTOCOL_VERSION.to_string()),
        "{msg}"
    );
    let mut f = raw(s.addr, "/actor", None).unwrap();
    let r = ask(
        &mut f,
        &ActorMessage::Hello {
            protocol: PROTOCOL_VERSION,
            fingerprint: "deadbeef".into(),
            actor: "f".into(),
            session: None,
        },
    );
    let (code, msg, _) = error_code(&r).unwrap();
    assert_eq!(code, ErrorCode::Fingerprint);
    assert!(msg.contains("deadbeef"), "{msg}");
    drop((other, v, f));
    s.stop();
}

#[test]
fn openpi_route_sends_metadata_then_actions_and_names_bad_observations() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let mut ws = raw(s.addr, "/", None).unwrap();
    let Message::Binary(meta) = recv(&mut ws) else {
        panic!("metadata first")
    };
    let meta = openpi::decode_frame(&meta, 1 << 20).unwrap();
    let get = |k: &str| expo_wire::ndarray::lookup(meta.as_map().unwrap(), k).cloned();
    assert_eq!(get("action_dim").and_then(|v| v.as_u64()), Some(5));
    assert_eq!(get("action_horizon").and_then(|v| v.as_u64()), Some(4));
    let (steps, _) = sim_steps(&cfg, 1);
    let keys = ObservationKeys::cube_pick();
    let obs = openpi::observation_to_value(&steps[0].observation, &keys, Some("pick")).unwrap();
    ws.send(Message::binary(openpi::encode_value(&obs)))
        .unwrap();
    let Message::Binary(b) = recv(&mut ws) else {
        panic!("actions")
    };
    let (actions, rows, dim) =
        openpi::actions_from_reply(&openpi::decode_frame(&b, 1 << 20).unwrap()).unwrap();
    assert_eq!((rows, dim), (4, 5));
    assert!(actions.iter().all(|a| a.is_finite() && a.abs() <= 1.0));
    // A CHW image is named in a text frame (openpi-client raises it).
    let mut bad = steps[0].observation.clone();
    bad.cameras.remove("wrist");
    let v = openpi::observation_to_value(&bad, &keys, None).unwrap();
    ws.send(Message::binary(openpi::encode_value(&v))).unwrap();
    match recv(&mut ws) {
        Message::Text(t) => assert!(t.contains("observation/wrist_image"), "{t}"),
        other => panic!("expected a text error, got {other:?}"),
    }
    // ... and the connection goes on serving.
    ws.send(Message::binary(openpi::encode_value(&obs)))
        .unwrap();
    assert!(matches!(recv(&mut ws), Message::Binary(_)));
    drop(ws);
    s.stop();
}

#[test]
fn api_keys_are_required_off_loopback_and_checked_when_set() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let trainer = Trainer::open(cfg.clone(), dir.path(), true, false).unwrap();
    let mut opts = ServeOptions::loopback(0);
    opts.bind = "0.0.0.0:0".parse().unwrap();
    let err = Server::bind(trainer, opts.clone()).err().unwrap();
    assert!(err.to_string().contains("requires an API key"), "{err}");
    // An empty key is no key (every client would be refused).
    opts.api_key = Some(String::new());
    let trainer = Trainer::open(cfg.clone(), dir.path(), true, false).unwrap();
    let err = Server::bind(trainer, opts).err().unwrap();
    assert!(err.to_string().contains("requires an API key"), "{err}");
    let s = start(&cfg, dir.path(), |o| o.api_key = Some("s3cret".into()));
    let refused = raw(s.addr, "/", None).err().unwrap();
    assert!(refused.to_string().contains("401"), "{refused}");
    let wrong = raw(s.addr, "/actor", Some("guess")).err().unwrap();
    assert!(wrong.to_string().contains("401"), "{wrong}");
    let mut ok = raw(s.addr, "/actor", Some("s3cret")).unwrap();
    assert!(matches!(
        hello(&mut ok, &cfg, "k"),
        ServerMessage::Welcome { .. }
    ));
    drop(ok);
    s.stop();
}

#[test]
fn a_silent_peer_is_dropped_within_the_deadline() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |o| {
        o.dead_after = Duration::from_millis(800)
    });
    // A peer that completes the handshake, then never reads or answers pings.
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    assert!(matches!(
        hello(&mut ws, &cfg, "mute"),
        ServerMessage::Welcome { .. }
    ));
    std::thread::sleep(Duration::from_millis(1500));
    let started = Instant::now();
    let closed = loop {
        match ws.read() {
            Ok(Message::Close(_)) | Err(_) => break true,
            Ok(_) if started.elapsed() > Duration::from_secs(5) => break false,
            Ok(_) => continue,
        }
    };
    assert!(closed, "the server hung up on the silent peer");
    s.stop();
}

#[test]
fn an_actor_that_does_not_come_back_has_its_episode_stored_as_cut_short() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |o| {
        o.actor_grace = Duration::from_millis(300)
    });
    let (steps, _) = sim_steps(&cfg, 6);
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    assert!(matches!(
        hello(&mut ws, &cfg, "gone"),
        ServerMessage::Welcome { .. }
    ));
    ask(
        &mut ws,
        &ActorMessage::BeginEpisode {
            episode: 0,
            seed: 3,
        },
    );
    let ack = ask(
        &mut ws,
        &ActorMessage::Steps {
            episode: 0,
            first_seq: 0,
            steps: steps.clone(),
        },
    );
    assert_eq!(
        ack,
        ServerMessage::Ack {
            episode: 0,
            durable: 6
        }
    );
    drop(ws); // the actor dies mid-episode
    let store = EpisodeStore::open(&dir.path().join("replay")).unwrap();
    let t = Instant::now();
    let stored = loop {
        let (episodes, _) = store.load_complete().unwrap();
        if let Some(e) = episodes.into_iter().find(|e| e.meta.actor.is_some()) {
            break Some(e);
        }
        if t.elapsed() > Duration::from_secs(20) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let e = stored.expect("the episode was closed after the grace period");
    assert_eq!(e.steps, steps, "every acknowledged step kept");
    assert_eq!(e.final_observation, steps[5].observation);
    s.stop();
}

#[test]
fn a_write_error_is_reported_and_earlier_episodes_stay_intact() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let (steps, last) = sim_steps(&cfg, 4);
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    assert!(matches!(
        hello(&mut ws, &cfg, "w"),
        ServerMessage::Welcome { .. }
    ));
    let episode = |ws: &mut Ws, n: u64| {
        ask(
            ws,
            &ActorMessage::BeginEpisode {
                episode: n,
                seed: n,
            },
        );
        ask(
            ws,
            &ActorMessage::Steps {
                episode: n,
                first_seq: 0,
                steps: steps.clone(),
            },
        )
    };
    assert_eq!(
        episode(&mut ws, 0),
        ServerMessage::Ack {
            episode: 0,
            durable: 4
        }
    );
    let stored = ask(
        &mut ws,
        &ActorMessage::EpisodeEnd {
            episode: 0,
            steps: 4,
            outcome: Outcome::Failure,
            final_observation: last.clone(),
            stats: EpisodeStats::default(),
        },
    );
    let ServerMessage::EpisodeStored { id, .. } = stored else {
        panic!("{stored:?}")
    };
    let episodes = dir.path().join("replay/episodes");
    let before = std::fs::read(episodes.join(format!("{id:08}.ep"))).unwrap();
    // Make the next episode's file impossible to create.
    std::fs::create_dir(episodes.join(format!("{:08}.ep", id + 1))).unwrap();
    let r = episode(&mut ws, 1);
    let (code, msg, _) = error_code(&r).unwrap();
    assert_eq!(code, ErrorCode::Storage);
    assert!(msg.contains(&format!("{:08}.ep", id + 1)), "{msg}");
    // The server stops taking data instead of acknowledging it.
    let err = s.thread.join().unwrap().unwrap_err();
    assert!(
        err.to_string().contains(&format!("{:08}.ep", id + 1)),
        "{err}"
    );
    assert_eq!(
        std::fs::read(episodes.join(format!("{id:08}.ep"))).unwrap(),
        before
    );
    drop(ws);
}

#[test]
fn two_actors_train_with_the_asynchronous_schedule() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny(150);
    cfg.online.schedule = expo_learner::Schedule::Async { every: 10 };
    let run = train_two_actors(&cfg, dir.path());
    // Rounds ran on their own thread, within the budget of one per 10 steps.
    let updates = run.state["agent"]["updates"].as_u64().unwrap();
    assert!(
        updates >= 1 && updates <= run.stored / 10,
        "{updates} rounds, {} steps",
        run.stored
    );
    assert!(run
        .metrics
        .iter()
        .all(|m| m["acting_version"].as_u64() <= m["updates"].as_u64()));
}

#[test]
fn a_remote_actor_discards_an_episode_and_the_server_keeps_nothing_of_it() {
    use expo_hil::keyboard::{default_mapping, Keyboard};
    use expo_hil::source::Replay;
    use expo_learner::actor::{ActorConfig, EpisodeOutcome};
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(60);
    let s = start(&cfg, dir.path(), |_| {});
    let mut link = connect(s.addr, &cfg, "person");
    // Tab at tick 6: the first chunk's 4 steps were sent (and made durable)
    // with the second decision, two more are unsent.
    let keys = Replay::parse("\n\n\n\n\n\n09\n").unwrap();
    let device = Keyboard::new(keys, default_mapping(), 6).unwrap();
    let env = CubePick::new(cfg.task.clone()).unwrap();
    let mut actor = SimActor::new(env, &ActorConfig::default(), Box::new(device), 1).unwrap();
    assert_eq!(
        actor.run_episode(&mut link).unwrap(),
        EpisodeOutcome::Discarded
    );
    loop {
        match actor.run_episode(&mut link) {
            Ok(_) => {}
            Err(_) if link.finished() => break,
            Err(e) => panic!("{e}"),
        }
    }
    drop(link);
    s.thread.join().unwrap().unwrap();
    let store = EpisodeStore::open(&dir.path().join("replay")).unwrap();
    let (episodes, incomplete) = store.load_complete().unwrap();
    assert!(
        incomplete.is_empty(),
        "the discarded episode's file is gone"
    );
    let numbers: Vec<u64> = episodes
        .iter()
        .filter_map(|e| e.meta.actor.as_ref().map(|a| a.episode))
        .collect();
    assert!(!numbers.is_empty() && !numbers.contains(&0), "{numbers:?}");
    assert_eq!(numbers[0], 1, "the actor went on with its next episode");
    let state = checkpoint_state(dir.path());
    assert_eq!(state["trainer"]["discarded_episodes"].as_u64(), Some(1));
    let stored: u64 = episodes
        .iter()
        .filter(|e| e.meta.actor.is_some())
        .map(|e| e.len() as u64)
        .sum();
    assert_eq!(state["trainer"]["online_steps"].as_u64(), Some(stored));
}

#[test]
fn a_diverged_policy_answers_with_an_error_never_with_non_finite_actions() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    start(&cfg, dir.path(), |_| {}).stop(); // demos, SFT, checkpoint
    let trainer = Trainer::open(cfg.clone(), dir.path(), true, false).unwrap();
    {
        // The base policy diverges: every chunk it proposes is NaN.
        let agent = trainer.agent();
        let (name, vs) = agent.var_stores()[5];
        assert_eq!(name, "base");
        tch::no_grad(|| {
            for (_, w) in vs.variables() {
                let _ = w.shallow_clone().fill_(f64::NAN);
            }
        });
    }
    let mut opts = ServeOptions::loopback(0);
    opts.dead_after = Duration::from_secs(2);
    let server = Server::bind(trainer, opts).unwrap();
    let handle = server.handle().unwrap();
    let thread = std::thread::spawn(move || server.run());
    let s = Running {
        addr: handle.addr,
        handle,
        thread,
    };
    let (steps, _) = sim_steps(&cfg, 1);
    // The openpi route: a text error, not rows of NaN.
    let mut ws = raw(s.addr, "/", None).unwrap();
    assert!(
        matches!(recv(&mut ws), Message::Binary(_)),
        "metadata first"
    );
    let keys = ObservationKeys::cube_pick();
    let obs = openpi::observation_to_value(&steps[0].observation, &keys, Some("pick")).unwrap();
    ws.send(Message::binary(openpi::encode_value(&obs)))
        .unwrap();
    match recv(&mut ws) {
        Message::Text(t) => assert!(t.contains("non-finite"), "{t}"),
        Message::Binary(b) => panic!(
            "actions served: {:?}",
            openpi::actions_from_reply(&openpi::decode_frame(&b, 1 << 20).unwrap())
        ),
        other => panic!("expected a text error, got {other:?}"),
    }
    drop(ws);
    // The actor route: an error reply, not a chunk.
    let mut ws = raw(s.addr, "/actor", None).unwrap();
    hello(&mut ws, &cfg, "sim-0");
    let r = ask(
        &mut ws,
        &ActorMessage::ChunkRequest {
            id: 1,
            observation: steps[0].observation.clone(),
        },
    );
    let (code, msg, _) = error_code(&r).unwrap_or_else(|| panic!("chunk served: {r:?}"));
    assert_eq!(code, ErrorCode::Internal);
    assert!(msg.contains("non-finite"), "{msg}");
    drop(ws);
    s.stop();
}

fn hello_as(ws: &mut Ws, cfg: &TrainConfig, actor: &str, session: u64) -> ServerMessage {
    ask(
        ws,
        &ActorMessage::Hello {
            protocol: PROTOCOL_VERSION,
            fingerprint: fingerprint(cfg),
            actor: actor.into(),
            session: Some(session),
        },
    )
}

/// Says hello as `session` until the server has let go of the actor
/// name's earlier connection (it sees a closed socket within moments).
fn welcomed(addr: SocketAddr, cfg: &TrainConfig, actor: &str, session: u64) -> (Ws, ServerMessage) {
    let started = Instant::now();
    loop {
        let mut ws = raw(addr, "/actor", None).unwrap();
        let m = hello_as(&mut ws, cfg, actor, session);
        if matches!(m, ServerMessage::Welcome { .. }) {
            return (ws, m);
        }
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "never welcomed: {m:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn begin(ws: &mut Ws, episode: u64) -> ServerMessage {
    ask(ws, &ActorMessage::BeginEpisode { episode, seed: 9 })
}

fn send_steps(ws: &mut Ws, episode: u64, first_seq: u64, steps: &[StepRecord]) -> ServerMessage {
    ask(
        ws,
        &ActorMessage::Steps {
            episode,
            first_seq,
            steps: steps.to_vec(),
        },
    )
}

/// Stored online episodes of `actor`: (its episode number, steps).
fn stored_of(dir: &Path, actor: &str) -> Vec<(u64, usize)> {
    let store = EpisodeStore::open(&dir.join("replay")).unwrap();
    let (episodes, _) = store.load_complete().unwrap();
    episodes
        .iter()
        .filter_map(|e| {
            let a = e.meta.actor.as_ref()?;
            (a.actor == actor).then_some((a.episode, e.len()))
        })
        .collect()
}

#[test]
fn a_second_live_session_under_a_connected_name_is_refused_and_the_first_goes_on() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let (steps, last) = sim_steps(&cfg, 6);
    let (mut first, _) = welcomed(s.addr, &cfg, "dup", 1);
    assert!(matches!(begin(&mut first, 0), ServerMessage::Begun { .. }));
    assert!(matches!(
        send_steps(&mut first, 0, 0, &steps[..3]),
        ServerMessage::Ack { durable: 3, .. }
    ));
    // A second process under the same name, while the first is live.
    let mut second = raw(s.addr, "/actor", None).unwrap();
    let r = hello_as(&mut second, &cfg, "dup", 2);
    let (code, msg, fatal) = error_code(&r).unwrap_or_else(|| panic!("welcomed: {r:?}"));
    assert_eq!(code, ErrorCode::NameInUse);
    assert!(fatal && msg.contains("--actor"), "{msg}");
    // The first goes on; everything acknowledged to it is stored, once.
    assert!(matches!(
        send_steps(&mut first, 0, 3, &steps[3..]),
        ServerMessage::Ack { durable: 6, .. }
    ));
    let end = ask(
        &mut first,
        &ActorMessage::EpisodeEnd {
            episode: 0,
            steps: 6,
            outcome: Outcome::Failure,
            final_observation: last,
            stats: EpisodeStats::default(),
        },
    );
    assert!(
        matches!(end, ServerMessage::EpisodeStored { .. }),
        "{end:?}"
    );
    assert_eq!(stored_of(dir.path(), "dup"), vec![(0, 6)]);
    drop((first, second));
    s.stop();
}

#[test]
fn a_restarted_actor_never_continues_the_old_processes_rollout() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let (steps, _) = sim_steps(&cfg, 5);
    let (mut old, _) = welcomed(s.addr, &cfg, "arm", 1);
    assert!(matches!(begin(&mut old, 0), ServerMessage::Begun { .. }));
    send_steps(&mut old, 0, 0, &steps);
    drop(old); // the process dies mid-episode
               // The same process reconnecting would rejoin; a new one must not.
    let (mut new, welcome) = welcomed(s.addr, &cfg, "arm", 2);
    match welcome {
        ServerMessage::Welcome {
            durable,
            next_episode,
            ..
        } => {
            assert!(durable.is_empty(), "offered the old rollout: {durable:?}");
            assert_eq!(next_episode, Some(1));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        stored_of(dir.path(), "arm"),
        vec![(0, 5)],
        "old rollout kept whole"
    );
    assert!(matches!(
        begin(&mut new, 0),
        ServerMessage::EpisodeStored { episode: 0, .. }
    ));
    assert!(matches!(
        begin(&mut new, 1),
        ServerMessage::Begun { durable: 0, .. }
    ));
    drop(new);
    s.stop();
}

#[test]
fn a_restarted_actor_process_goes_on_from_the_servers_episode_number() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let mut actor = SimActor::sim(
        CubePick::new(cfg.task.clone()).unwrap(),
        cfg.human.clone(),
        4,
    )
    .unwrap();
    let mut link = connect(s.addr, &cfg, "solo");
    actor.run_episode(&mut link).unwrap();
    drop(link);
    // A new process, with no --first-episode: it must not redo episode 0.
    let started = Instant::now();
    let mut link = loop {
        let opts = ActorOptions::new(
            &format!("ws://{}", s.addr),
            "solo",
            &fingerprint(&cfg),
            cfg.agent.replan,
        );
        match RemoteLink::connect(opts, 0) {
            Ok(l) => break l,
            Err(e) => {
                assert!(started.elapsed() < Duration::from_secs(15), "{e}");
            }
        }
    };
    actor.run_episode(&mut link).unwrap();
    drop(link);
    let numbers: Vec<u64> = stored_of(dir.path(), "solo").iter().map(|e| e.0).collect();
    assert_eq!(numbers, vec![0, 1]);
    s.stop();
}

#[test]
fn an_episode_reopened_at_start_up_is_closed_when_its_actor_never_returns() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |_| {});
    let (steps, _) = sim_steps(&cfg, 4);
    let (mut ws, _) = welcomed(s.addr, &cfg, "gone", 1);
    begin(&mut ws, 0);
    send_steps(&mut ws, 0, 0, &steps);
    s.stop(); // the server goes down with the episode open
    drop(ws);
    assert!(stored_of(dir.path(), "gone").is_empty());
    let s = start(&cfg, dir.path(), |o| {
        o.actor_grace = Duration::from_millis(500)
    });
    let started = Instant::now();
    while stored_of(dir.path(), "gone").is_empty() {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the reopened episode was never closed"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(stored_of(dir.path(), "gone"), vec![(0, 4)]);
    s.stop();
}

#[test]
fn a_handshake_trickled_byte_by_byte_is_cut_off_at_the_deadline() {
    use std::io::{Read, Write};
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |o| o.dead_after = Duration::from_secs(1));
    let mut tcp = TcpStream::connect(s.addr).unwrap();
    tcp.set_read_timeout(Some(Duration::from_millis(250)))
        .unwrap();
    let request = b"GET /actor HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n";
    let started = Instant::now();
    let mut closed_at = None;
    // One byte every 250 ms: each read of the server's gets something
    // well within any per-read timeout.
    for &b in request.iter().cycle().take(40) {
        if tcp.write_all(&[b]).is_err() {
            closed_at = Some(started.elapsed());
            break;
        }
        let mut buf = [0u8; 256];
        match tcp.read(&mut buf) {
            Ok(0) => {
                closed_at = Some(started.elapsed());
                break;
            }
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(_) => {
                closed_at = Some(started.elapsed());
                break;
            }
        }
    }
    let at = closed_at.expect("a trickling handshake held its connection for 10 s");
    assert!(at < Duration::from_secs(3), "cut off after {at:?}");
    s.stop();
}

#[test]
fn connections_over_the_cap_get_503_and_a_freed_slot_serves_again() {
    use std::io::Read;
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    let s = start(&cfg, dir.path(), |o| {
        o.max_connections = 3;
        o.dead_after = Duration::from_secs(1);
    });
    // Three silent peers hold every slot (until the handshake deadline).
    let silent: Vec<TcpStream> = (0..3)
        .map(|_| TcpStream::connect(s.addr).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let mut fourth = TcpStream::connect(s.addr).unwrap();
    fourth
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let mut reply = String::new();
    let _ = fourth.read_to_string(&mut reply);
    assert!(reply.starts_with("HTTP/1.1 503"), "{reply:?}");
    assert!(reply.contains("limit of 3 connections"), "{reply:?}");
    // The silent ones are cut off at the deadline; the slots serve again.
    std::thread::sleep(Duration::from_millis(1500));
    let (mut ws, _) = welcomed(s.addr, &cfg, "after", 1);
    assert!(matches!(
        ask(&mut ws, &ActorMessage::Ping { nonce: 3 }),
        ServerMessage::Pong { nonce: 3 }
    ));
    drop((silent, ws));
    s.stop();
}

#[test]
fn the_grace_of_a_silent_actor_counts_from_when_it_was_last_heard() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(10_000);
    // Dropped as dead 2 s after its last frame; 3 s to come back from then.
    let s = start(&cfg, dir.path(), |o| {
        o.dead_after = Duration::from_secs(2);
        o.actor_grace = Duration::from_secs(3);
    });
    let (steps, _) = sim_steps(&cfg, 3);
    let (mut ws, _) = welcomed(s.addr, &cfg, "mute", 1);
    begin(&mut ws, 0);
    send_steps(&mut ws, 0, 0, &steps);
    let last_heard = Instant::now();
    // The actor hangs: its socket stays open, nothing more is read or sent.
    while stored_of(dir.path(), "mute").is_empty() {
        assert!(
            last_heard.elapsed() < Duration::from_secs(10),
            "never closed"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let at = last_heard.elapsed();
    // From when it was last heard: ~3 s; from when it was found dead: ~5 s.
    assert!(
        at > Duration::from_millis(2900) && at < Duration::from_millis(4300),
        "closed {at:?} after the actor was last heard"
    );
    drop(ws);
    s.stop();
}
