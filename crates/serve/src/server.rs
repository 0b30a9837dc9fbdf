//! `expo-ft serve`: the learner thread and one I/O thread per connection.

use std::collections::BTreeMap;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use expo_algos::expo_ft::Decision;
use expo_algos::Agent;
use expo_core::{Observation, ObservationSpec, StepRecord};
use expo_learner::actor::{ActingStats, EpisodeEnd, Link};
use expo_learner::train::Phase;
use expo_learner::{TrainConfig, Trainer};
use expo_wire::actor::{
    ActorMessage, ActorStats, ErrorCode, Outcome, ServerMessage, PROTOCOL_VERSION,
};
use expo_wire::openpi::{self, ObservationKeys};
use rmpv::Value;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::StatusCode;
use tungstenite::Message;

use crate::conn::{ws_config, Conn, ConnError, Stream};
use crate::ServeError;

/// How the server listens and how long it waits.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    pub bind: SocketAddr,
    /// Required from every client when set (`Authorization: Api-Key <key>`);
    /// binding to anything but loopback requires one.
    pub api_key: Option<String>,
    pub max_frame: usize,
    /// A peer silent this long is dropped.
    pub dead_after: Duration,
    pub ping_every: Duration,
    /// A vanished actor's open episode is closed as truncated after this.
    pub actor_grace: Duration,
    /// Where the inference route finds cameras and state.
    pub observation_keys: ObservationKeys,
    /// Stop once the run is done and every actor has left (otherwise keep
    /// serving inference with the final policy).
    pub exit_when_done: bool,
    /// Connections served at once; more are answered HTTP 503 and closed.
    /// (The WebSocket handshake of each must complete within `dead_after`.)
    pub max_connections: usize,
}

impl ServeOptions {
    pub fn loopback(port: u16) -> Self {
        Self {
            bind: SocketAddr::from(([127, 0, 0, 1], port)),
            api_key: None,
            max_frame: expo_wire::actor::DEFAULT_MAX_FRAME,
            dead_after: Duration::from_secs(5),
            ping_every: Duration::from_millis(500),
            actor_grace: Duration::from_secs(30),
            observation_keys: ObservationKeys::cube_pick(),
            exit_when_done: true,
            max_connections: 64,
        }
    }
}

/// What actor and server must agree on: the task (cameras, image size,
/// dynamics) and the chunking. Hex of a CRC-32 over their TOML.
pub fn fingerprint(cfg: &TrainConfig) -> String {
    let task = match (&cfg.gym, &cfg.insert) {
        (Some(g), _) => toml_of(&g.bridge),
        (None, Some(insert)) => toml_of(insert),
        (None, None) => toml_of(&cfg.task),
    };
    let chunk = format!("horizon={} replan={}", cfg.agent.horizon, cfg.agent.replan);
    format!(
        "{:08x}",
        crc32fast::hash(format!("{task}\n{chunk}").as_bytes())
    )
}

fn toml_of<T: serde::Serialize>(v: &T) -> String {
    toml::to_string(v).unwrap_or_default()
}

/// A request from a connection thread to the learner thread (or, in an
/// inference replica, to its backend: see `crate::replica`).
pub(crate) enum Job {
    Decide {
        obs: Observation,
        reply: Sender<Result<Decision, String>>,
    },
    /// An actor said hello: what is durable of its open episode and the
    /// episode number it goes on from, or why it is refused.
    Hello {
        actor: String,
        generation: u64,
        session: Option<u64>,
        reply: Sender<Result<Welcomed, HelloRefused>>,
    },
    Actor {
        actor: String,
        msg: ActorMessage,
        reply: Sender<ServerMessage>,
    },
    /// An actor's connection ended; it was last heard at `last_heard`
    /// (the grace to come back counts from then).
    Gone {
        actor: String,
        generation: u64,
        last_heard: Instant,
    },
    /// An inference replica asks for the acting weights newer than `have`.
    Weights {
        have: Option<u64>,
        reply: Sender<Result<WeightsReply, String>>,
    },
}

/// Why a hello gets no welcome.
pub(crate) enum HelloRefused {
    /// Sent to the actor, then the connection closes.
    Reply(ServerMessage),
    /// The connection closes without an answer, so the actor retries (a
    /// replica whose learner cannot be reached right now).
    Unreachable(String),
}

/// The refusal of a second live session under `actor`'s name.
pub(crate) fn name_in_use(actor: &str) -> HelloRefused {
    let why = format!(
        "actor name {actor} is in use by another live session; give each actor process its \
         own --actor name"
    );
    HelloRefused::Reply(ServerMessage::error(ErrorCode::NameInUse, why, true))
}

/// The answer to a [`Job::Weights`].
pub(crate) enum WeightsReply {
    Current(u64),
    New(u64, Arc<Vec<u8>>),
}

pub struct Server {
    listener: TcpListener,
    opts: ServeOptions,
    jobs: Sender<Job>,
    learner: JoinHandle<Result<(), ServeError>>,
    stop: Arc<AtomicBool>,
    spec: ObservationSpec,
    action_dim: usize,
    replan: usize,
    fingerprint: String,
    generations: Arc<std::sync::Mutex<BTreeMap<String, u64>>>,
}

/// Stops a running server from another thread.
#[derive(Clone)]
pub struct ServerHandle {
    stop: Arc<AtomicBool>,
    pub addr: SocketAddr,
}

impl ServerHandle {
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

impl Server {
    /// Binds, prepares the learner (demos, SFT when the run is new) and
    /// starts the learner thread. Refuses a non-loopback address without an
    /// API key.
    pub fn bind<A: Agent>(mut trainer: Trainer<A>, opts: ServeOptions) -> Result<Self, ServeError> {
        let listener = listen(&opts)?;
        trainer.prepare()?;
        let cfg = trainer.config().clone();
        let (spec, action_dim) = {
            let (obs, act) = trainer.specs();
            (obs.clone(), act.dim())
        };
        opts.observation_keys.check(&spec)?;
        let (tx, rx) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let (grace, exit) = (opts.actor_grace, opts.exit_when_done);
        let stop2 = stop.clone();
        let learner = std::thread::Builder::new()
            .name("learner".into())
            .spawn(move || learner_thread(trainer, rx, grace, exit, stop2))
            .map_err(|e| ServeError::Io {
                what: "spawn the learner thread".into(),
                source: e,
            })?;
        Ok(Self {
            listener,
            opts,
            jobs: tx,
            learner,
            stop,
            spec,
            action_dim,
            replan: cfg.agent.replan,
            fingerprint: fingerprint(&cfg),
            generations: Arc::default(),
        })
    }

    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener.local_addr().map_err(|e| ServeError::Io {
            what: "local address".into(),
            source: e,
        })
    }

    pub fn handle(&self) -> Result<ServerHandle, ServeError> {
        Ok(ServerHandle {
            stop: self.stop.clone(),
            addr: self.local_addr()?,
        })
    }

    /// Accepts connections until the run is done (or [`ServerHandle::stop`]).
    pub fn run(self) -> Result<(), ServeError> {
        let ctx = Arc::new(ConnCtx {
            opts: self.opts.clone(),
            spec: self.spec.clone(),
            action_dim: self.action_dim,
            replan: self.replan,
            fingerprint: self.fingerprint.clone(),
            generations: self.generations.clone(),
            role: Role::Learner,
        });
        accept_loop(&self.listener, &ctx, &self.jobs, &self.stop, &|| {
            self.learner.is_finished()
        });
        self.stop.store(true, Ordering::SeqCst);
        drop(self.jobs);
        match self.learner.join() {
            Ok(r) => r,
            Err(_) => Err(ServeError::LearnerGone),
        }
    }
}

/// A non-blocking listener on `opts.bind`; anything but loopback without an
/// API key is refused.
pub(crate) fn listen(opts: &ServeOptions) -> Result<TcpListener, ServeError> {
    if !opts.bind.ip().is_loopback() && opts.api_key.as_deref().is_none_or(str::is_empty) {
        return Err(ServeError::Config(format!(
            "listening on {} (not loopback) requires an API key (--api-key or \
             EXPO_FT_API_KEY); clients send it as `Authorization: Api-Key <key>`",
            opts.bind
        )));
    }
    let listener = TcpListener::bind(opts.bind).map_err(|e| ServeError::Io {
        what: format!("bind {}", opts.bind),
        source: e,
    })?;
    listener.set_nonblocking(true).map_err(|e| ServeError::Io {
        what: "listener".into(),
        source: e,
    })?;
    Ok(listener)
}

/// Accepts connections, one thread each (at most `max_connections`), until
/// `stop` is set or `done()` says so.
pub(crate) fn accept_loop(
    listener: &TcpListener,
    ctx: &Arc<ConnCtx>,
    jobs: &Sender<Job>,
    stop: &Arc<AtomicBool>,
    done: &dyn Fn() -> bool,
) {
    let live = Arc::new(AtomicUsize::new(0));
    let mut backoff = AcceptBackoff::default();
    while !stop.load(Ordering::SeqCst) && !done() {
        match listener.accept() {
            Ok((stream, peer)) => {
                backoff.ok();
                if live.load(Ordering::SeqCst) >= ctx.opts.max_connections {
                    refuse_busy(stream, ctx.opts.max_connections);
                    continue;
                }
                let ctx = ctx.clone();
                let jobs = jobs.clone();
                let stop = stop.clone();
                let slot = Slot::take(&live);
                let spawned = std::thread::Builder::new()
                    .name(format!("conn-{peer}"))
                    .spawn(move || {
                        let _slot = slot;
                        connection(stream, peer, &ctx, jobs, &stop)
                    });
                if let Err(e) = spawned {
                    eprintln!("cannot serve {peer}: {e}");
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => backoff.failed(&e),
        }
    }
}

/// What the learner thread answers a hello with.
pub(crate) struct Welcomed {
    pub(crate) durable: Vec<(u64, u64)>,
    pub(crate) next_episode: Option<u64>,
}

/// One of `max_connections`, held by a connection thread while it lives.
struct Slot(Arc<AtomicUsize>);

impl Slot {
    fn take(live: &Arc<AtomicUsize>) -> Self {
        live.fetch_add(1, Ordering::SeqCst);
        Self(live.clone())
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Answers a connection over the cap with HTTP 503 (best effort, without
/// waiting on the peer) and closes it.
fn refuse_busy(mut stream: TcpStream, cap: usize) {
    use std::io::Write;
    let body = format!("the server is at its limit of {cap} connections; retry shortly\n");
    let _ = stream.set_nonblocking(true);
    let _ = write!(
        stream,
        "HTTP/1.1 503 Service Unavailable\r\nRetry-After: 1\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    );
}

/// Failing accepts (out of file descriptors, most often) back off, from
/// 10 ms to 1 s, and are reported once per backoff, not once per try.
#[derive(Default)]
struct AcceptBackoff {
    wait: Duration,
    failures: u64,
}

impl AcceptBackoff {
    fn ok(&mut self) {
        if self.failures > 0 {
            eprintln!("accept: recovered after {} failed tries", self.failures);
        }
        *self = Self::default();
    }

    fn failed(&mut self, e: &std::io::Error) {
        self.failures += 1;
        self.wait = (self.wait * 2).clamp(Duration::from_millis(10), Duration::from_secs(1));
        if self.failures.is_power_of_two() {
            eprintln!(
                "accept: {e} ({} tries so far; waiting {} ms between tries)",
                self.failures,
                self.wait.as_millis()
            );
        }
        std::thread::sleep(self.wait);
    }
}

/// What every connection thread needs.
pub(crate) struct ConnCtx {
    pub(crate) opts: ServeOptions,
    pub(crate) spec: ObservationSpec,
    pub(crate) action_dim: usize,
    pub(crate) replan: usize,
    pub(crate) fingerprint: String,
    pub(crate) generations: Arc<std::sync::Mutex<BTreeMap<String, u64>>>,
    pub(crate) role: Role,
}

/// Which process the connections belong to.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Role {
    /// The learner: every route, `/weights` included.
    Learner,
    /// An inference replica: `/` and `/actor` (forwarded to its learner).
    Inference,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Route {
    Inference,
    Actor,
    Weights,
}

fn connection(
    stream: TcpStream,
    peer: SocketAddr,
    ctx: &ConnCtx,
    jobs: Sender<Job>,
    stop: &AtomicBool,
) {
    // The handshake must complete within dead_after, however slowly the
    // peer sends it.
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_write_timeout(Some(ctx.opts.dead_after));
    let stream = Stream::with_deadline(stream, ctx.opts.dead_after);
    let mut route = Route::Inference;
    let key = ctx.opts.api_key.clone();
    let callback = |req: &Request, resp: Response| -> Result<Response, ErrorResponse> {
        if let Some(key) = &key {
            let want = format!("Api-Key {key}");
            let got = req
                .headers()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            if !same_secret(got.unwrap_or("").as_bytes(), want.as_bytes()) {
                let mut r = ErrorResponse::new(Some(
                    "missing or wrong API key: send `Authorization: Api-Key <key>`".into(),
                ));
                *r.status_mut() = StatusCode::UNAUTHORIZED;
                return Err(r);
            }
        }
        route = match req.uri().path() {
            "/" | "" => Route::Inference,
            "/actor" => Route::Actor,
            "/weights" if ctx.role == Role::Learner => Route::Weights,
            other => {
                let routes = match ctx.role {
                    Role::Learner => "/ (openpi inference), /actor or /weights (replicas)",
                    Role::Inference => "/ (openpi inference) or /actor",
                };
                let mut r = ErrorResponse::new(Some(format!("no route {other}: use {routes}")));
                *r.status_mut() = StatusCode::NOT_FOUND;
                return Err(r);
            }
        };
        Ok(resp)
    };
    let ws = match tungstenite::accept_hdr_with_config(
        stream,
        callback,
        Some(ws_config(ctx.opts.max_frame)),
    ) {
        Ok(ws) => ws,
        Err(e) => {
            eprintln!("refused {peer}: {e}");
            return;
        }
    };
    let conn = match Conn::new(ws, ctx.opts.dead_after, ctx.opts.ping_every) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{peer}: {e}");
            return;
        }
    };
    let result = match route {
        Route::Inference => inference(conn, ctx, &jobs, stop),
        Route::Actor => actor_route(conn, peer, ctx, &jobs, stop),
        Route::Weights => weights_route(conn, peer, ctx, &jobs, stop),
    };
    if let Err(e) = result {
        eprintln!("{peer}: {e}");
    }
}

/// Waits for a learner reply while keeping the connection alive: the
/// reply channel is watched in slices of [`REPLY_SLICE`], the socket
/// between them with a 1 ms read, so a ready reply goes out at once.
fn await_reply<T>(conn: &mut Conn, rx: &Receiver<T>, stop: &AtomicBool) -> Result<T, ConnError> {
    conn.set_poll(Duration::from_millis(1))?;
    let r = await_reply_polled(conn, rx, stop);
    conn.set_poll(crate::conn::POLL)?;
    r
}

fn await_reply_polled<T>(
    conn: &mut Conn,
    rx: &Receiver<T>,
    stop: &AtomicBool,
) -> Result<T, ConnError> {
    loop {
        match rx.recv_timeout(REPLY_SLICE) {
            Ok(v) => return Ok(v),
            Err(RecvTimeoutError::Disconnected) => {
                return Err(ConnError::Other("the learner stopped".into()))
            }
            Err(RecvTimeoutError::Timeout) => {}
        }
        if stop.load(Ordering::SeqCst) {
            return Err(ConnError::Other("server stopping".into()));
        }
        // Frames that arrive meanwhile are protocol errors for a strictly
        // request/reply peer; keepalives are handled inside poll.
        if conn.poll()?.is_some() {
            return Err(ConnError::Other(
                "a second request arrived before the reply to the first".into(),
            ));
        }
    }
}

/// How long a connection thread waits on the learner's reply before it
/// looks at its socket (keepalives). A ready reply is taken at once; the
/// slice only sets how often the thread wakes meanwhile, and each wake-up
/// on a 2-core machine can stall libtorch's worker threads.
const REPLY_SLICE: Duration = Duration::from_millis(50);

/// The openpi route: metadata on connect, then observation -> actions.
fn inference(
    mut conn: Conn,
    ctx: &ConnCtx,
    jobs: &Sender<Job>,
    stop: &AtomicBool,
) -> Result<(), ConnError> {
    let keys = &ctx.opts.observation_keys;
    let cams: Vec<Value> = ctx
        .spec
        .cameras
        .iter()
        .map(|c| {
            Value::Map(vec![
                (Value::from("name"), Value::from(c.name.as_str())),
                (
                    Value::from("key"),
                    Value::from(keys.cameras.get(&c.name).map_or("", String::as_str)),
                ),
                (Value::from("height"), Value::from(c.height)),
                (Value::from("width"), Value::from(c.width)),
            ])
        })
        .collect();
    let meta = openpi::metadata(&[
        ("server", Value::from("expo-ft")),
        (
            "policy",
            Value::from("expo-ft (OTF over base and edited chunks)"),
        ),
        ("action_horizon", Value::from(ctx.replan as u64)),
        ("action_dim", Value::from(ctx.action_dim as u64)),
        ("cameras", Value::Array(cams)),
        ("state_key", Value::from(keys.state.as_str())),
        ("state_dim", Value::from(ctx.spec.proprio_dim as u64)),
    ]);
    conn.send_binary(openpi::encode_value(&meta))?;
    let mut prev_total: Option<f64> = None;
    while !stop.load(Ordering::SeqCst) {
        let Some(msg) = conn.poll()? else { continue };
        let started = Instant::now();
        let bytes = match msg {
            Message::Binary(b) => b,
            _ => {
                conn.send(Message::text(
                    "expected a binary msgpack observation, got a text frame",
                ))?;
                continue;
            }
        };
        let obs = openpi::decode_frame(&bytes, ctx.opts.max_frame)
            .and_then(|v| openpi::observation_from_value(&v, keys, &ctx.spec));
        let obs = match obs {
            Ok(o) => o,
            Err(e) => {
                conn.send(Message::text(format!("bad observation: {e}")))?;
                continue;
            }
        };
        let (tx, rx) = mpsc::channel();
        if jobs.send(Job::Decide { obs, reply: tx }).is_err() {
            conn.send(Message::text("the learner has stopped"))?;
            break;
        }
        let infer_started = Instant::now();
        let decision = await_reply(&mut conn, &rx, stop)?;
        let infer_ms = infer_started.elapsed().as_secs_f64() * 1e3;
        match decision.and_then(|d| {
            openpi::actions_reply(&d.chunk, ctx.action_dim, infer_ms, prev_total)
                .map_err(|e| e.to_string())
        }) {
            Ok(v) => conn.send_binary(openpi::encode_value(&v))?,
            Err(e) => conn.send(Message::text(format!("inference failed: {e}")))?,
        }
        prev_total = Some(started.elapsed().as_secs_f64() * 1e3);
    }
    conn.close("server stopping");
    Ok(())
}

fn send_msg(conn: &mut Conn, m: &ServerMessage) -> Result<(), ConnError> {
    conn.send_binary(m.encode())
}

/// The actor route: hello first, then request/reply.
fn actor_route(
    mut conn: Conn,
    peer: SocketAddr,
    ctx: &ConnCtx,
    jobs: &Sender<Job>,
    stop: &AtomicBool,
) -> Result<(), ConnError> {
    let Some((actor, session)) = read_hello(&mut conn, ctx, stop)? else {
        return Ok(());
    };
    let generation = {
        let mut gens = ctx.generations.lock().unwrap_or_else(|e| e.into_inner());
        let g = gens.entry(actor.clone()).or_insert(0);
        *g += 1;
        *g
    };
    eprintln!("actor {actor} connected from {peer}");
    let result = serve_actor(&mut conn, &actor, generation, session, ctx, jobs, stop);
    let _ = jobs.send(Job::Gone {
        actor: actor.clone(),
        generation,
        last_heard: conn.last_heard(),
    });
    match result {
        Ok(()) | Err(ConnError::Closed) => {
            eprintln!("actor {actor} left");
            Ok(())
        }
        Err(e) => {
            eprintln!("actor {actor} dropped: {e}");
            Err(e)
        }
    }
}

/// The first message (within `dead_after`), checked: the peer's name and
/// session, or `None` once a refusal was sent (or the server is stopping).
fn read_hello(
    conn: &mut Conn,
    ctx: &ConnCtx,
    stop: &AtomicBool,
) -> Result<Option<(String, Option<u64>)>, ConnError> {
    let hello = loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(None);
        }
        if let Some(m) = conn.poll()? {
            break m;
        }
    };
    match check_hello(&hello, ctx) {
        Ok(who) => Ok(Some(who)),
        Err((code, why, reason)) => {
            send_msg(conn, &ServerMessage::error(code, why, true))?;
            conn.close_ref(reason);
            Ok(None)
        }
    }
}

/// Compares a presented secret with the expected one in time that does
/// not depend on where they differ.
fn same_secret(got: &[u8], want: &[u8]) -> bool {
    let mut diff = got.len() ^ want.len();
    for (i, w) in want.iter().enumerate() {
        diff |= usize::from(got.get(i).copied().unwrap_or(!w) ^ w);
    }
    diff == 0
}

/// The actor's name and session from a valid first message, or why it is
/// refused: (code, message for the peer, close reason).
fn check_hello(
    hello: &Message,
    ctx: &ConnCtx,
) -> Result<(String, Option<u64>), (ErrorCode, String, &'static str)> {
    let Message::Binary(b) = hello else {
        return Err((
            ErrorCode::Malformed,
            "expected a binary Hello".into(),
            "text frame",
        ));
    };
    match ActorMessage::decode(b, ctx.opts.max_frame) {
        Ok(ActorMessage::Hello {
            protocol,
            fingerprint,
            actor,
            session,
        }) => {
            if protocol != PROTOCOL_VERSION {
                let e = expo_wire::WireError::Version {
                    got: protocol,
                    expected: PROTOCOL_VERSION,
                };
                return Err((ErrorCode::Version, e.to_string(), "protocol version"));
            }
            if fingerprint != ctx.fingerprint {
                let e = format!(
                    "config fingerprint {fingerprint} differs from the server's {}: run the \
                     actor with the server's task config (same task, image size, H and C)",
                    ctx.fingerprint
                );
                return Err((ErrorCode::Fingerprint, e, "fingerprint"));
            }
            if actor.is_empty() || actor.len() > 64 {
                let e = "actor id must be 1 to 64 characters".to_string();
                return Err((ErrorCode::Malformed, e, "actor id"));
            }
            Ok((actor, session))
        }
        Ok(_) => Err((
            ErrorCode::Malformed,
            "the first message must be Hello".into(),
            "no hello",
        )),
        Err(e) => Err((ErrorCode::Malformed, e.to_string(), "malformed hello")),
    }
}

fn serve_actor(
    conn: &mut Conn,
    actor: &str,
    generation: u64,
    session: Option<u64>,
    ctx: &ConnCtx,
    jobs: &Sender<Job>,
    stop: &AtomicBool,
) -> Result<(), ConnError> {
    let limit = ctx.opts.max_frame;
    // Welcome, with what is durable of this actor's open episode.
    let (tx, rx) = mpsc::channel();
    jobs.send(Job::Hello {
        actor: actor.to_string(),
        generation,
        session,
        reply: tx,
    })
    .map_err(|_| ConnError::Other("the learner stopped".into()))?;
    let welcomed = match await_reply(conn, &rx, stop)? {
        Ok(w) => w,
        // Fatal: the connection ends here.
        Err(HelloRefused::Reply(m)) => return send_msg(conn, &m),
        Err(HelloRefused::Unreachable(why)) => return Err(ConnError::Other(why)),
    };
    send_msg(
        conn,
        &ServerMessage::Welcome {
            protocol: PROTOCOL_VERSION,
            server: format!("expo-ft {}", env!("CARGO_PKG_VERSION")),
            durable: welcomed.durable,
            next_episode: welcomed.next_episode,
        },
    )?;
    while !stop.load(Ordering::SeqCst) {
        let Some(msg) = conn.poll()? else { continue };
        let bytes = match msg {
            Message::Binary(b) => b,
            _ => {
                let e = "expected binary msgpack, got a text frame";
                send_msg(conn, &ServerMessage::error(ErrorCode::Malformed, e, false))?;
                continue;
            }
        };
        let msg = match ActorMessage::decode(&bytes, limit) {
            Ok(m) => m,
            Err(e) => {
                let code = if e.to_string().contains("unknown variant") {
                    ErrorCode::UnknownMessage
                } else {
                    ErrorCode::Malformed
                };
                send_msg(conn, &ServerMessage::error(code, e, false))?;
                continue;
            }
        };
        let reply = match msg {
            ActorMessage::Ping { nonce } => ServerMessage::Pong { nonce },
            ActorMessage::Hello { .. } => ServerMessage::error(
                ErrorCode::Malformed,
                "Hello was already received on this connection",
                false,
            ),
            ActorMessage::ChunkRequest { id, observation } => {
                match ctx.spec.validate(&observation) {
                    Err(e) => ServerMessage::error(ErrorCode::BadObservation, e, false),
                    Ok(()) => {
                        let started = Instant::now();
                        let (tx, rx) = mpsc::channel();
                        if jobs
                            .send(Job::Decide {
                                obs: observation,
                                reply: tx,
                            })
                            .is_err()
                        {
                            return Err(ConnError::Other("the learner stopped".into()));
                        }
                        match await_reply(conn, &rx, stop)? {
                            Ok(d) => ServerMessage::Chunk {
                                id,
                                actions: d.chunk,
                                action_dim: ctx.action_dim as u32,
                                edited: d.edited,
                                q: d.q,
                                infer_ms: started.elapsed().as_secs_f64() * 1e3,
                            },
                            Err(e) => ServerMessage::error(ErrorCode::Internal, e, false),
                        }
                    }
                }
            }
            ActorMessage::Steps {
                episode,
                first_seq,
                steps,
            } => match check_steps(&steps, &ctx.spec, ctx.action_dim) {
                Err(e) => ServerMessage::error(ErrorCode::BadStep, e, false),
                Ok(()) => ask(
                    conn,
                    jobs,
                    actor,
                    ActorMessage::Steps {
                        episode,
                        first_seq,
                        steps,
                    },
                    stop,
                )?,
            },
            ActorMessage::EpisodeEnd {
                final_observation, ..
            } if ctx.spec.validate(&final_observation).is_err() => {
                let e = ctx.spec.validate(&final_observation).err();
                ServerMessage::error(
                    ErrorCode::BadObservation,
                    format!(
                        "final_observation: {}",
                        e.map(|e| e.to_string()).unwrap_or_default()
                    ),
                    false,
                )
            }
            other => ask(conn, jobs, actor, other, stop)?,
        };
        let fatal = matches!(reply, ServerMessage::Error { fatal: true, .. });
        send_msg(conn, &reply)?;
        if fatal {
            break;
        }
    }
    Ok(())
}

fn ask(
    conn: &mut Conn,
    jobs: &Sender<Job>,
    actor: &str,
    msg: ActorMessage,
    stop: &AtomicBool,
) -> Result<ServerMessage, ConnError> {
    let (tx, rx) = mpsc::channel();
    jobs.send(Job::Actor {
        actor: actor.to_string(),
        msg,
        reply: tx,
    })
    .map_err(|_| ConnError::Other("the learner stopped".into()))?;
    await_reply(conn, &rx, stop)
}

/// The learner thread: owns the trainer; serves jobs in arrival order.
fn learner_thread<A: Agent>(
    mut trainer: Trainer<A>,
    jobs: Receiver<Job>,
    grace: Duration,
    exit_when_done: bool,
    stop: Arc<AtomicBool>,
) -> Result<(), ServeError> {
    let mut stats: BTreeMap<String, ActorStats> = BTreeMap::new();
    let mut gone: BTreeMap<String, Instant> = BTreeMap::new();
    // Live actor connections: name -> (generation, session).
    let mut connected: BTreeMap<String, (u64, Option<u64>)> = BTreeMap::new();
    let mut snapshot = Snapshot::default();
    // Episodes reopened at start-up wait for their actors like ones whose
    // actor just vanished: closed as cut short if none comes back in time.
    for actor in trainer.open_remote_actors() {
        gone.insert(actor, Instant::now());
    }
    let result = loop {
        if stop.load(Ordering::SeqCst) {
            break Ok(());
        }
        if exit_when_done && connected.is_empty() && trainer.state().phase == Phase::Done {
            break Ok(());
        }
        // Actors that vanished and did not come back: close their episodes.
        let expired: Vec<String> = gone
            .iter()
            .filter(|(_, t)| t.elapsed() >= grace)
            .map(|(a, _)| a.clone())
            .collect();
        for a in expired {
            gone.remove(&a);
            match trainer.close_truncated(&a) {
                Ok(Some(id)) => {
                    eprintln!("actor {a} did not come back: episode {id} stored as truncated")
                }
                Ok(None) => {}
                Err(e) => eprintln!("closing actor {a}'s episode failed: {e}"),
            }
        }
        let job = match jobs.recv_timeout(Duration::from_millis(50)) {
            Ok(j) => j,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break Ok(()),
        };
        match job {
            Job::Decide { obs, reply } => {
                let decision = trainer.decide(&obs).map_err(|e| e.to_string());
                if let Err(e) = &decision {
                    eprintln!("decision refused: {e}");
                }
                let _ = reply.send(decision);
            }
            Job::Hello {
                actor,
                generation,
                session,
                reply,
            } => {
                if let Some(&(_, Some(live))) = connected.get(&actor) {
                    if session != Some(live) {
                        eprintln!("refused a second session for actor {actor}");
                        let _ = reply.send(Err(name_in_use(&actor)));
                        continue;
                    }
                }
                gone.remove(&actor);
                connected.insert(actor.clone(), (generation, session));
                let started = match trainer.begin_session(&actor, session) {
                    Ok(s) => s,
                    Err(e) => {
                        eprintln!("actor {actor}: {e}");
                        let m = ServerMessage::error(ErrorCode::Internal, &e, true);
                        let _ = reply.send(Err(HelloRefused::Reply(m)));
                        break Err(ServeError::Learner(e));
                    }
                };
                if let Some(id) = started.closed {
                    eprintln!(
                        "actor {actor} is a new process: its earlier open episode is stored \
                         as cut short (id {id})"
                    );
                }
                let durable = trainer
                    .open_episode(&actor)
                    .and_then(|(ep, steps)| ep.map(|e| (e, steps)))
                    .into_iter()
                    .collect();
                let _ = reply.send(Ok(Welcomed {
                    durable,
                    next_episode: Some(started.next_episode),
                }));
            }
            Job::Gone {
                actor,
                generation,
                last_heard,
            } => {
                if connected.get(&actor).map(|c| c.0) == Some(generation) {
                    connected.remove(&actor);
                    gone.insert(actor, last_heard);
                }
            }
            Job::Weights { have, reply } => {
                let _ = reply.send(snapshot.answer(&trainer, have));
            }
            Job::Actor { actor, msg, reply } => {
                let out = handle(&mut trainer, &actor, msg, &mut stats);
                match out {
                    Ok(m) => {
                        let _ = reply.send(m);
                    }
                    Err(e) => {
                        let code = match &e {
                            expo_learner::LearnerError::Store(_)
                            | expo_learner::LearnerError::Buffer(_)
                            | expo_learner::LearnerError::Io { .. } => ErrorCode::Storage,
                            expo_learner::LearnerError::Link(_) => ErrorCode::BadStep,
                            _ => ErrorCode::Internal,
                        };
                        let fatal = code == ErrorCode::Storage || code == ErrorCode::Internal;
                        eprintln!("actor {actor}: {e}");
                        // Fatal ones stop the server: the actor hears so.
                        let _ = reply.send(ServerMessage::error(code, &e, fatal));
                        if fatal {
                            // Storage failed: stop taking data rather than lose it.
                            break Err(ServeError::Learner(e));
                        }
                    }
                }
            }
        }
    };
    for (a, s) in &stats {
        eprintln!(
            "actor {a}: {} steps ({} duplicates dropped), {} episodes, {} successes, {} decisions",
            s.steps, s.duplicates, s.episodes, s.successes, s.decisions
        );
    }
    stop.store(true, Ordering::SeqCst);
    trainer.finish()?;
    result
}

/// The newest acting weights as replicas receive them, encoded once per
/// version however many replicas ask.
#[derive(Default)]
struct Snapshot {
    held: Option<(u64, Arc<Vec<u8>>)>,
}

impl Snapshot {
    fn answer<A: Agent>(
        &mut self,
        trainer: &Trainer<A>,
        have: Option<u64>,
    ) -> Result<WeightsReply, String> {
        let version = trainer.acting_version();
        if have == Some(version) {
            return Ok(WeightsReply::Current(version));
        }
        if self.held.as_ref().map(|h| h.0) != Some(version) {
            let (v, bytes) = trainer.acting_weights().map_err(|e| e.to_string())?;
            self.held = Some((v, Arc::new(bytes)));
        }
        match &self.held {
            Some((v, _)) if have == Some(*v) => Ok(WeightsReply::Current(*v)),
            Some((v, bytes)) => Ok(WeightsReply::New(*v, bytes.clone())),
            None => Err("no acting weights".into()),
        }
    }
}

/// The `/weights` route: an inference replica's hello (same checks as an
/// actor's), then `WeightsRequest`s answered with the acting weights that
/// train whenever they are newer than the replica's.
fn weights_route(
    mut conn: Conn,
    peer: SocketAddr,
    ctx: &ConnCtx,
    jobs: &Sender<Job>,
    stop: &AtomicBool,
) -> Result<(), ConnError> {
    let Some((replica, _)) = read_hello(&mut conn, ctx, stop)? else {
        return Ok(());
    };
    send_msg(
        &mut conn,
        &ServerMessage::Welcome {
            protocol: PROTOCOL_VERSION,
            server: format!("expo-ft {}", env!("CARGO_PKG_VERSION")),
            durable: Vec::new(),
            next_episode: None,
        },
    )?;
    eprintln!("inference replica {replica} connected from {peer}");
    while !stop.load(Ordering::SeqCst) {
        let Some(msg) = conn.poll()? else { continue };
        let msg = match &msg {
            Message::Binary(b) => ActorMessage::decode(b, ctx.opts.max_frame),
            _ => {
                let e = "expected binary msgpack, got a text frame";
                send_msg(
                    &mut conn,
                    &ServerMessage::error(ErrorCode::Malformed, e, false),
                )?;
                continue;
            }
        };
        let reply = match msg {
            Ok(ActorMessage::WeightsRequest { have }) => {
                let (tx, rx) = mpsc::channel();
                jobs.send(Job::Weights { have, reply: tx })
                    .map_err(|_| ConnError::Other("the learner stopped".into()))?;
                match await_reply(&mut conn, &rx, stop)? {
                    Ok(WeightsReply::Current(version)) => ServerMessage::WeightsCurrent { version },
                    Ok(WeightsReply::New(version, bytes)) => ServerMessage::Weights {
                        version,
                        safetensors: bytes.as_ref().clone(),
                    },
                    Err(e) => ServerMessage::error(ErrorCode::Internal, e, false),
                }
            }
            Ok(ActorMessage::Ping { nonce }) => ServerMessage::Pong { nonce },
            Ok(_) => ServerMessage::error(
                ErrorCode::UnknownMessage,
                "the /weights route takes WeightsRequest and Ping only",
                false,
            ),
            Err(e) => ServerMessage::error(ErrorCode::Malformed, e, false),
        };
        send_msg(&mut conn, &reply)?;
    }
    Ok(())
}

fn handle<A: Agent>(
    trainer: &mut Trainer<A>,
    actor: &str,
    msg: ActorMessage,
    stats: &mut BTreeMap<String, ActorStats>,
) -> Result<ServerMessage, expo_learner::LearnerError> {
    if let ActorMessage::StatsRequest = msg {
        let s = trainer.state();
        return Ok(ServerMessage::Stats {
            online_steps: s.online_steps,
            online_episodes: s.online_episodes,
            updates: trainer.updates(),
            actors: stats.values().cloned().collect(),
        });
    }
    let st = stats
        .entry(actor.to_string())
        .or_insert_with(|| ActorStats {
            actor: actor.to_string(),
            ..ActorStats::default()
        });
    Ok(match msg {
        ActorMessage::BeginEpisode { episode, seed } => {
            let rejoin = matches!(trainer.open_episode(actor), Some((Some(e), _)) if e == episode);
            if !rejoin
                && trainer.stored_episode(actor, episode).is_none()
                && trainer.done_or_finish()?
            {
                return Ok(ServerMessage::Finished);
            }
            match trainer.open_episode(actor) {
                Some((Some(e), steps)) if e == episode => {
                    let recent = trainer.recent_outcomes();
                    ServerMessage::Begun {
                        episode,
                        online_steps: trainer.state().online_steps,
                        durable: steps,
                        recent_episodes: recent.episodes,
                        recent_failures: recent.failures,
                        human_steps: recent.human_steps,
                    }
                }
                _ => {
                    if let Some(id) = trainer.stored_episode(actor, episode) {
                        return Ok(ServerMessage::EpisodeStored { episode, id });
                    }
                    let t = trainer.begin_episode_for(actor, Some(episode), &|_| seed)?;
                    ServerMessage::Begun {
                        episode,
                        online_steps: t.online_steps,
                        durable: 0,
                        recent_episodes: t.recent_episodes,
                        recent_failures: t.recent_failures,
                        human_steps: t.human_steps,
                    }
                }
            }
        }
        ActorMessage::Steps {
            episode,
            first_seq,
            steps,
        } => {
            let held = match trainer.open_episode(actor) {
                Some((Some(e), held)) if e == episode => held,
                _ => {
                    return Ok(ServerMessage::error(
                        ErrorCode::OutOfOrder,
                        format!(
                        "steps for episode {episode}, which is not open: send BeginEpisode first"
                    ),
                        false,
                    ))
                }
            };
            if first_seq > held {
                return Ok(ServerMessage::error(
                    ErrorCode::OutOfOrder,
                    format!(
                        "steps from {first_seq} leave a gap: {held} are held; resend from {held}"
                    ),
                    false,
                ));
            }
            let skip = (held - first_seq) as usize;
            st.duplicates += skip.min(steps.len()) as u64;
            for step in steps.into_iter().skip(skip) {
                trainer.record_for(actor, step)?;
                st.steps += 1;
            }
            let durable = trainer.sync_for(actor)?;
            ServerMessage::Ack { episode, durable }
        }
        ActorMessage::EpisodeEnd {
            episode,
            steps,
            outcome,
            final_observation,
            stats,
        } => {
            if let Some(id) = trainer.stored_episode(actor, episode) {
                return Ok(ServerMessage::EpisodeStored { episode, id });
            }
            match trainer.open_episode(actor) {
                Some((Some(e), held)) if e == episode && held == steps => {}
                Some((Some(e), held)) if e == episode => {
                    return Ok(ServerMessage::error(
                        ErrorCode::OutOfOrder,
                        format!("episode {episode} ends after {steps} steps but {held} are held; resend from {held}"),
                        false,
                    ))
                }
                _ => {
                    return Ok(ServerMessage::error(
                        ErrorCode::OutOfOrder,
                        format!("episode {episode} is not open"),
                        false,
                    ))
                }
            }
            let id = trainer.end_episode_for(
                actor,
                EpisodeEnd {
                    final_observation,
                    stats: ActingStats {
                        decisions: stats.decisions as usize,
                        edited: stats.edited as usize,
                        q_sum: stats.q_sum,
                        watched: stats.watched,
                        clamps: stats.clamps,
                        estop: stats.estop,
                        labelled: stats.labelled,
                    },
                },
            )?;
            st.episodes += 1;
            st.successes += u64::from(outcome == Outcome::Success);
            st.decisions += stats.decisions;
            ServerMessage::EpisodeStored { episode, id }
        }
        ActorMessage::DiscardEpisode { episode } => match trainer.open_episode(actor) {
            Some((Some(e), _)) if e == episode => {
                let steps = trainer.discard_for(actor)?;
                ServerMessage::Discarded { episode, steps }
            }
            _ if trainer.stored_episode(actor, episode).is_some() => ServerMessage::error(
                ErrorCode::OutOfOrder,
                format!("episode {episode} is stored already; it cannot be discarded"),
                false,
            ),
            // Nothing held (a resend after the discard went through).
            _ => ServerMessage::Discarded { episode, steps: 0 },
        },
        ActorMessage::Hello { .. }
        | ActorMessage::ChunkRequest { .. }
        | ActorMessage::Ping { .. }
        | ActorMessage::WeightsRequest { .. }
        | ActorMessage::StatsRequest => ServerMessage::error(
            ErrorCode::Internal,
            "routed to the learner by mistake",
            false,
        ),
    })
}

/// Executed steps must match the task and be finite: nothing else reaches
/// the replay (or its files).
fn check_steps(
    steps: &[StepRecord],
    spec: &ObservationSpec,
    action_dim: usize,
) -> Result<(), String> {
    for (k, step) in steps.iter().enumerate() {
        spec.validate(&step.observation)
            .map_err(|e| format!("step {k}: observation: {e}"))?;
        if step.action.len() != action_dim {
            return Err(format!(
                "step {k}: action has {} values, expected {action_dim}",
                step.action.len()
            ));
        }
        if let Some((i, v)) = step
            .action
            .as_slice()
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(format!(
                "step {k}: action[{i}] is {v}, expected a finite number"
            ));
        }
        if !step.reward.is_finite() {
            return Err(format!(
                "step {k}: reward is {}, expected a finite number",
                step.reward
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::same_secret;

    #[test]
    fn secrets_match_only_when_equal() {
        assert!(same_secret(b"Api-Key s3cret", b"Api-Key s3cret"));
        assert!(!same_secret(b"Api-Key s3cre", b"Api-Key s3cret"));
        assert!(!same_secret(b"Api-Key s3cretX", b"Api-Key s3cret"));
        assert!(!same_secret(b"Api-Key s3creT", b"Api-Key s3cret"));
        assert!(!same_secret(b"", b"Api-Key s3cret"));
        // A byte that equals the complement of the expected one is no match.
        assert!(!same_secret(&[!b'A'], b"AB"));
    }
}
