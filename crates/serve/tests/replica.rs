//! Inference replicas on loopback: a replica takes the learner's weights
//! after its rounds, answers actors and openpi clients itself, forwards
//! every step to the learner, and a replica that restarts loses nothing
//! the learner acknowledged.

mod common;

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::tiny;
use expo_algos::expo_ft::{Layout, OtfPolicy};
use expo_algos::{Policy, Published};
use expo_core::{Action, Env};
use expo_learner::actor::SimActor;
use expo_learner::{TrainConfig, Trainer};
use expo_replay::EpisodeStore;
use expo_serve::{
    fingerprint, ActorOptions, RemoteLink, Replica, ReplicaHandle, ReplicaOptions, ServeError,
    ServeOptions, Server, ServerHandle,
};
use expo_sim::CubePick;
use expo_wire::actor::{ActorMessage, ServerMessage, PROTOCOL_VERSION};
use expo_wire::openpi::{self, ObservationKeys};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

/// libtorch's generator is process-global: tests take turns.
static TORCH: Mutex<()> = Mutex::new(());

fn torch_lock() -> MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

struct Learner {
    addr: SocketAddr,
    handle: ServerHandle,
    thread: JoinHandle<Result<(), ServeError>>,
}

/// The learner on loopback `port` (0: any), resuming the run in `dir`.
fn start_learner(cfg: &TrainConfig, dir: &Path, port: u16) -> Learner {
    start_learner_with(cfg, dir, port, None)
}

fn start_learner_with(cfg: &TrainConfig, dir: &Path, port: u16, key: Option<&str>) -> Learner {
    let trainer = Trainer::open(cfg.clone(), dir, true, false).unwrap();
    let mut opts = ServeOptions::loopback(port);
    opts.api_key = key.map(str::to_string);
    opts.dead_after = Duration::from_secs(2);
    opts.ping_every = Duration::from_millis(200);
    // Kept serving after the run, so the test can compare versions.
    opts.exit_when_done = false;
    let server = Server::bind(trainer, opts).unwrap();
    let handle = server.handle().unwrap();
    let addr = handle.addr;
    let thread = std::thread::spawn(move || server.run());
    Learner {
        addr,
        handle,
        thread,
    }
}

/// An acting copy built from `cfg` as `expo-ft serve --role inference`
/// builds it (its own initial weights, `seed` for its RNG).
fn replica_policy(cfg: &TrainConfig, seed: u64) -> OtfPolicy {
    let env = expo_learner::task::make_env(cfg).unwrap();
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let agent = expo_learner::train::make_expo_ft(cfg, layout).unwrap();
    agent.acting_copy(seed).unwrap()
}

struct RunningReplica {
    handle: ReplicaHandle,
    thread: JoinHandle<Result<(), ServeError>>,
}

impl RunningReplica {
    fn stop(self) {
        self.handle.stop();
        self.thread.join().unwrap().unwrap();
    }
}

fn start_replica(cfg: &TrainConfig, learner: &str, port: u16) -> RunningReplica {
    start_replica_with(cfg, learner, port, None)
}

fn start_replica_with(
    cfg: &TrainConfig,
    learner: &str,
    port: u16,
    key: Option<&str>,
) -> RunningReplica {
    let env = expo_learner::task::make_env(cfg).unwrap();
    let (spec, dim) = (env.observation_spec().clone(), env.action_spec().dim());
    let mut opts = ReplicaOptions::loopback(port, learner);
    opts.serve.dead_after = Duration::from_secs(2);
    opts.serve.ping_every = Duration::from_millis(200);
    opts.poll_every = Duration::from_millis(50);
    opts.learner_api_key = key.map(str::to_string);
    let replica = Replica::bind(replica_policy(cfg, 3), cfg, spec, dim, opts).unwrap();
    let handle = replica.handle().unwrap();
    let thread = std::thread::spawn(move || replica.run());
    RunningReplica { handle, thread }
}

fn wait_for(what: &str, within: Duration, mut ok: impl FnMut() -> bool) {
    let started = Instant::now();
    while !ok() {
        assert!(started.elapsed() < within, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

type Ws = WebSocket<TcpStream>;

fn raw(addr: SocketAddr, path: &str) -> Ws {
    let stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    let req = format!("ws://{addr}{path}").into_client_request().unwrap();
    tungstenite::client::client(req, stream).unwrap().0
}

fn recv(ws: &mut Ws) -> Message {
    loop {
        match ws.read().unwrap() {
            Message::Ping(_) | Message::Pong(_) => continue,
            m => return m,
        }
    }
}

/// The learner's update rounds, as its `/actor` route reports them.
fn learner_updates(addr: SocketAddr, cfg: &TrainConfig) -> u64 {
    let mut ws = raw(addr, "/actor");
    let mut ask = |m: &ActorMessage| {
        ws.send(Message::binary(m.encode())).unwrap();
        match recv(&mut ws) {
            Message::Binary(b) => ServerMessage::decode(&b, 1 << 30).unwrap(),
            other => panic!("{other:?}"),
        }
    };
    let hello = ActorMessage::Hello {
        protocol: PROTOCOL_VERSION,
        fingerprint: fingerprint(cfg),
        actor: "stats".into(),
        session: None,
    };
    assert!(matches!(ask(&hello), ServerMessage::Welcome { .. }));
    match ask(&ActorMessage::StatsRequest) {
        ServerMessage::Stats { updates, .. } => updates,
        other => panic!("{other:?}"),
    }
}

/// Runs actor `name` on `addr` until the run is over; returns its link.
fn run_actor(addr: SocketAddr, cfg: &TrainConfig, name: &str) -> RemoteLink {
    let opts = ActorOptions::new(
        &format!("ws://{addr}"),
        name,
        &fingerprint(cfg),
        cfg.agent.replan,
    );
    let mut link = RemoteLink::connect(opts, 0).unwrap();
    let mut actor = SimActor::sim(
        CubePick::new(cfg.task.clone()).unwrap(),
        cfg.human.clone(),
        1,
    )
    .unwrap();
    loop {
        match actor.run_episode(&mut link) {
            Ok(_) => {}
            Err(_) if link.finished() => return link,
            Err(e) => panic!("actor {name}: {e}"),
        }
    }
}

/// Steps of `actor`'s stored online episodes; every stored file complete.
fn stored_steps(dir: &Path, actor: &str) -> u64 {
    let store = EpisodeStore::open(&dir.join("replay")).unwrap();
    let (episodes, incomplete) = store.load_complete().unwrap();
    assert!(incomplete.is_empty(), "no torn episode");
    episodes
        .iter()
        .filter(|e| e.meta.actor.as_ref().is_some_and(|a| a.actor == actor))
        .map(|e| e.len() as u64)
        .sum()
}

fn online_steps(dir: &Path) -> u64 {
    let ckpt = expo_learner::checkpoint::locate(&dir.join("checkpoint")).unwrap();
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("state.json")).unwrap()).unwrap();
    state["trainer"]["online_steps"].as_u64().unwrap()
}

#[test]
fn a_replica_follows_the_learners_weights_and_forwards_every_step() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(120);
    let learner = start_learner(&cfg, dir.path(), 0);
    let replica = start_replica(&cfg, &format!("ws://{}", learner.addr), 0);
    wait_for("the first snapshot", Duration::from_secs(30), || {
        replica.handle.version() == Some(0)
    });
    let link = run_actor(replica.handle.addr, &cfg, "near-robot");
    // Every step went to the learner's replay, under the actor's own name,
    // and was acknowledged from there.
    let stored = stored_steps(dir.path(), "near-robot");
    assert!(stored >= 120, "{stored}");
    assert_eq!(link.acknowledged, stored);
    let updates = learner_updates(learner.addr, &cfg);
    assert!(updates >= 2, "the learner ran rounds: {updates}");
    wait_for("the replica to catch up", Duration::from_secs(30), || {
        replica.handle.version() == Some(updates)
    });
    // The replica answers openpi clients with its own copy.
    let mut ws = raw(replica.handle.addr, "/");
    assert!(
        matches!(recv(&mut ws), Message::Binary(_)),
        "metadata first"
    );
    let mut env = CubePick::new(cfg.task.clone()).unwrap();
    let obs = env.reset(4).unwrap();
    let keys = ObservationKeys::cube_pick();
    let v = openpi::observation_to_value(&obs, &keys, None).unwrap();
    ws.send(Message::binary(openpi::encode_value(&v))).unwrap();
    let Message::Binary(b) = recv(&mut ws) else {
        panic!("actions")
    };
    let (actions, rows, dim) =
        openpi::actions_from_reply(&openpi::decode_frame(&b, 1 << 20).unwrap()).unwrap();
    assert_eq!((rows, dim), (cfg.agent.replan, 5));
    assert!(actions.iter().all(|a| a.is_finite() && a.abs() <= 1.0));
    drop(ws);
    replica.stop();
    learner.handle.stop();
    learner.thread.join().unwrap().unwrap();
    assert_eq!(online_steps(dir.path()), stored);
}

#[test]
fn a_replica_restart_loses_nothing_the_learner_acknowledged() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(150);
    let learner = start_learner(&cfg, dir.path(), 0);
    let url = format!("ws://{}", learner.addr);
    let first = start_replica(&cfg, &url, 0);
    let addr = first.handle.addr;
    wait_for("the first snapshot", Duration::from_secs(30), || {
        first.handle.version().is_some()
    });
    let c = cfg.clone();
    let actor = std::thread::spawn(move || run_actor(addr, &c, "near-robot"));
    // Mid-run, the replica goes away and a new process takes its port.
    wait_for("steps to arrive", Duration::from_secs(60), || {
        stored_so_far(dir.path()) >= 30
    });
    first.stop();
    std::thread::sleep(Duration::from_millis(300));
    let second = start_replica(&cfg, &url, addr.port());
    let link = actor.join().unwrap();
    assert!(link.reconnects >= 1, "the actor reconnected");
    let stored = stored_steps(dir.path(), "near-robot");
    assert!(stored >= 150, "{stored}");
    // Every acknowledged step is stored once: resends were recognised.
    assert_eq!(link.acknowledged, stored);
    second.stop();
    learner.handle.stop();
    learner.thread.join().unwrap().unwrap();
    assert_eq!(online_steps(dir.path()), stored);
}

#[test]
fn a_learner_restart_behind_a_replica_loses_nothing_acknowledged() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(150);
    let learner = start_learner(&cfg, dir.path(), 0);
    let port = learner.addr.port();
    let replica = start_replica(&cfg, &format!("ws://{}", learner.addr), 0);
    wait_for("the first snapshot", Duration::from_secs(30), || {
        replica.handle.version().is_some()
    });
    let (c, addr) = (cfg.clone(), replica.handle.addr);
    let actor = std::thread::spawn(move || run_actor(addr, &c, "near-robot"));
    wait_for("steps to arrive", Duration::from_secs(60), || {
        stored_so_far(dir.path()) >= 30
    });
    // The learner stops mid-run (checkpoint, open episode kept) and a new
    // process resumes the run on the same port.
    learner.handle.stop();
    learner.thread.join().unwrap().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let learner = start_learner(&cfg, dir.path(), port);
    let link = actor.join().unwrap();
    assert!(
        link.reconnects >= 1,
        "the actor reconnected through the replica"
    );
    let stored = stored_steps(dir.path(), "near-robot");
    assert!(stored >= 150, "{stored}");
    assert_eq!(link.acknowledged, stored);
    let updates = learner_updates(learner.addr, &cfg);
    wait_for(
        "the replica to follow the resumed learner",
        Duration::from_secs(30),
        || replica.handle.version() == Some(updates),
    );
    replica.stop();
    learner.handle.stop();
    learner.thread.join().unwrap().unwrap();
    assert_eq!(online_steps(dir.path()), stored);
}

/// Steps of the learner's complete online episodes so far.
fn stored_so_far(dir: &Path) -> u64 {
    let Ok(store) = EpisodeStore::open(&dir.join("replay")) else {
        return 0;
    };
    let Ok((episodes, _open)) = store.load_complete() else {
        return 0;
    };
    episodes
        .iter()
        .filter(|e| e.meta.actor.is_some())
        .map(|e| e.len() as u64)
        .sum()
}

#[test]
fn a_replica_without_weights_refuses_to_act_and_says_why() {
    let _t = torch_lock();
    let cfg = tiny(100);
    // A learner address where nothing listens.
    let nowhere = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let replica = start_replica(&cfg, &format!("ws://{nowhere}"), 0);
    let mut ws = raw(replica.handle.addr, "/");
    assert!(matches!(recv(&mut ws), Message::Binary(_)));
    let mut env = CubePick::new(cfg.task.clone()).unwrap();
    let obs = env.reset(4).unwrap();
    let v = openpi::observation_to_value(&obs, &ObservationKeys::cube_pick(), None).unwrap();
    ws.send(Message::binary(openpi::encode_value(&v))).unwrap();
    match recv(&mut ws) {
        Message::Text(t) => assert!(t.contains("no weights from its learner"), "{t}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert_eq!(replica.handle.version(), None);
    drop(ws);
    replica.stop();
}

#[test]
fn a_replica_without_the_learners_api_key_gets_no_weights() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny(100);
    let learner = start_learner_with(&cfg, dir.path(), 0, Some("s3cret"));
    let url = format!("ws://{}", learner.addr);
    let keyless = start_replica_with(&cfg, &url, 0, None);
    let wrong = start_replica_with(&cfg, &url, 0, Some("guess"));
    let right = start_replica_with(&cfg, &url, 0, Some("s3cret"));
    wait_for(
        "the keyed replica's snapshot",
        Duration::from_secs(30),
        || right.handle.version() == Some(0),
    );
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(keyless.handle.version(), None);
    assert_eq!(wrong.handle.version(), None);
    for r in [keyless, wrong, right] {
        r.stop();
    }
    learner.handle.stop();
    learner.thread.join().unwrap().unwrap();
}

#[test]
fn weights_that_cross_give_the_same_decisions_for_the_same_rng() {
    let _t = torch_lock();
    let cfg = tiny(100);
    let mut learner_side = replica_policy(&cfg, 11);
    let mut other = cfg.clone();
    other.seed += 1; // other initial weights
    let mut replica_side = replica_policy(&other, 11);
    let mut env = CubePick::new(cfg.task.clone()).unwrap();
    let obs = env.reset(2).unwrap();
    let t = env.step(&Action::zeros(5)).unwrap();
    let decide = |p: &mut OtfPolicy, seed: u64| {
        use rand::SeedableRng;
        *p.rng_mut() = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (p.act(&obs).unwrap(), p.act(&t.observation).unwrap())
    };
    let before = decide(&mut replica_side, 5);
    let bytes = expo_algos::weights::encode(&learner_side.trainable_weights()).unwrap();
    let named = expo_algos::weights::decode(&bytes).unwrap();
    replica_side.load_trainable_weights(&named, 42).unwrap();
    assert_eq!(replica_side.version(), 42);
    let want = decide(&mut learner_side, 5);
    let got = decide(&mut replica_side, 5);
    assert_eq!(got.0.chunk, want.0.chunk);
    assert_eq!(got.1.chunk, want.1.chunk);
    assert_eq!(got.0.q.to_bits(), want.0.q.to_bits());
    assert_ne!(
        before.0.chunk, want.0.chunk,
        "the weights made the difference"
    );
}
