//! The actor's end of the actor route: [`RemoteLink`] implements
//! [`Link`], so the same control loop that trains in-process drives a
//! remote learner.
//!
//! Executed steps are kept until the server acknowledges them as durable;
//! they go out in one batch before each decision and at the episode's end.
//! On any connection failure the link reconnects with exponential backoff,
//! says hello again, re-joins its open episode, learns how many steps the
//! server holds, and resends only the rest: nothing is sent twice into the
//! replay, and nothing acknowledged is sent again.

use std::collections::VecDeque;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use expo_algos::expo_ft::Decision;
use expo_core::{Observation, StepRecord};
use expo_learner::actor::{EpisodeEnd, EpisodeTicket, Link};
use expo_learner::LearnerError;
use expo_wire::actor::{
    ActorMessage, EpisodeStats, ErrorCode, Outcome, ServerMessage, PROTOCOL_VERSION,
};
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::Message;

use crate::conn::{ws_config, Conn, ConnError, Stream};
use crate::ServeError;

#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// `ws://host:port` of the server (the `/actor` route is added).
    pub url: String,
    pub actor: String,
    pub fingerprint: String,
    pub api_key: Option<String>,
    pub max_frame: usize,
    /// A server silent this long is dead (it answers keepalives even while
    /// it runs an update round).
    pub dead_after: Duration,
    pub ping_every: Duration,
    /// The longest wait for one reply (an update round may run first).
    pub reply_timeout: Duration,
    /// Give up after failing to reconnect for this long.
    pub reconnect_for: Duration,
    /// Actions per decision, `C` (must match the server's).
    pub replan: usize,
    /// This process's session, drawn at start (see `Hello::session`): a
    /// reconnect keeps it, a restarted process draws a new one.
    pub session: u64,
}

impl ActorOptions {
    pub fn new(url: &str, actor: &str, fingerprint: &str, replan: usize) -> Self {
        Self {
            url: url.to_string(),
            actor: actor.to_string(),
            fingerprint: fingerprint.to_string(),
            api_key: None,
            max_frame: expo_wire::actor::DEFAULT_MAX_FRAME,
            dead_after: Duration::from_secs(5),
            ping_every: Duration::from_millis(500),
            reply_timeout: Duration::from_secs(600),
            reconnect_for: Duration::from_secs(120),
            replan,
            session: rand::random(),
        }
    }
}

/// Steps per message at most (64 two-camera 224x224 steps are ~19 MB,
/// below the default frame limit).
pub const MAX_BATCH: usize = 64;

/// The episode in progress, as the actor holds it.
struct Current {
    number: u64,
    seed: u64,
    /// Steps the server holds durably.
    durable: u64,
    /// Steps not yet acknowledged, from seq `durable` on.
    unacked: VecDeque<StepRecord>,
    /// How the last recorded step ended, for the episode's outcome.
    last_success: bool,
    last_truncated: bool,
}

pub struct RemoteLink {
    opts: ActorOptions,
    conn: Option<Conn>,
    next_episode: u64,
    current: Option<Current>,
    next_request: u64,
    /// Reconnections so far (for stats and tests).
    pub reconnects: u64,
    /// Steps the server already held after a reconnect (their ack was
    /// lost): not sent again.
    pub already_held: u64,
    /// Steps the server acknowledged as durable, over the link's life.
    pub acknowledged: u64,
    finished: bool,
}

/// The server's answer, or why there is none.
pub(crate) enum Failure {
    /// Connection-level: reconnect and retry.
    Conn(String),
    /// The server said no; retrying will not help.
    Refused(String),
    /// Another live session holds the actor name: this process's own
    /// earlier connection, until the server sees it dead, or a second
    /// process under the same name.
    NameInUse(String),
}

impl RemoteLink {
    /// Connects (with backoff) and says hello. The actor's first episode
    /// number is the larger of `first_episode` and the one the server
    /// says it goes on from (so a restarted actor needs no flag).
    pub fn connect(opts: ActorOptions, first_episode: u64) -> Result<Self, ServeError> {
        let mut link = Self {
            opts,
            conn: None,
            next_episode: first_episode,
            current: None,
            next_request: 0,
            reconnects: 0,
            already_held: 0,
            acknowledged: 0,
            finished: false,
        };
        link.reconnect()?;
        link.reconnects = 0;
        Ok(link)
    }

    /// True once the server said the run is over.
    pub fn finished(&self) -> bool {
        self.finished
    }

    fn open(&self) -> Result<(Conn, Option<u64>), Failure> {
        let o = &self.opts;
        let mut conn = dial(&Dial {
            url: &o.url,
            path: "/actor",
            api_key: o.api_key.as_deref(),
            max_frame: o.max_frame,
            dead_after: o.dead_after,
            ping_every: o.ping_every,
        })?;
        let hello = ActorMessage::Hello {
            protocol: PROTOCOL_VERSION,
            fingerprint: o.fingerprint.clone(),
            actor: o.actor.clone(),
            session: Some(o.session),
        };
        match roundtrip(&mut conn, &hello, o)? {
            ServerMessage::Welcome { next_episode, .. } => Ok((conn, next_episode)),
            ServerMessage::Error {
                code: ErrorCode::NameInUse,
                message,
                ..
            } => Err(Failure::NameInUse(message)),
            other => Err(Failure::Refused(describe(&other))),
        }
    }

    /// (Re)connects with exponential backoff, then re-joins the open
    /// episode and resends what the server does not hold. A connection lost
    /// again while re-joining (a server restarting twice in quick
    /// succession) is retried like the first; both give up once
    /// `reconnect_for` has passed.
    fn reconnect(&mut self) -> Result<(), ServeError> {
        let started = Instant::now();
        loop {
            self.open_with_backoff(started)?;
            match self.rejoin() {
                Ok(()) => return Ok(()),
                Err(Failure::Refused(m) | Failure::NameInUse(m)) => {
                    return Err(ServeError::Refused(m))
                }
                Err(Failure::Conn(m)) if started.elapsed() >= self.opts.reconnect_for => {
                    return Err(ServeError::Timeout {
                        what: format!(
                            "re-joining the open episode at {} (last error: {m})",
                            self.opts.url
                        ),
                        seconds: started.elapsed().as_secs_f64(),
                    })
                }
                Err(Failure::Conn(m)) => {
                    eprintln!(
                        "actor {}: {m} while re-joining; reconnecting",
                        self.opts.actor
                    );
                }
            }
        }
    }

    /// Opens a new connection with exponential backoff; gives up once
    /// `reconnect_for` has passed since `started`.
    fn open_with_backoff(&mut self, started: Instant) -> Result<(), ServeError> {
        self.conn = None;
        let mut wait = Duration::from_millis(50);
        loop {
            match self.open() {
                Ok((conn, next_episode)) => {
                    self.conn = Some(conn);
                    self.reconnects += 1;
                    if self.current.is_none() {
                        self.next_episode = self.next_episode.max(next_episode.unwrap_or(0));
                    }
                    return Ok(());
                }
                Err(Failure::Refused(m)) => return Err(ServeError::Refused(m)),
                // The server drops a dead connection within its dead_after;
                // past twice ours, the name is someone else's.
                Err(Failure::NameInUse(m)) if started.elapsed() >= self.opts.dead_after * 2 => {
                    return Err(ServeError::Refused(m))
                }
                Err(Failure::NameInUse(_)) => {
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(1));
                }
                Err(Failure::Conn(m)) => {
                    if started.elapsed() >= self.opts.reconnect_for {
                        return Err(ServeError::Timeout {
                            what: format!("reconnecting to {} (last error: {m})", self.opts.url),
                            seconds: started.elapsed().as_secs_f64(),
                        });
                    }
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// On a new connection: re-joins the episode in progress, if any, and
    /// drops the steps the server already holds.
    fn rejoin(&mut self) -> Result<(), Failure> {
        let Some(cur) = &self.current else {
            return Ok(());
        };
        let (number, seed) = (cur.number, cur.seed);
        match self.request_once(&ActorMessage::BeginEpisode {
            episode: number,
            seed,
        })? {
            ServerMessage::Begun { durable, .. } => {
                let n = self.acknowledge(durable);
                self.already_held += n;
                Ok(())
            }
            // Stored before the connection dropped: the retried end is
            // answered the same way.
            ServerMessage::EpisodeStored { .. } => Ok(()),
            other => Err(Failure::Refused(describe(&other))),
        }
    }

    /// Drops the steps the server now holds; returns how many.
    fn acknowledge(&mut self, durable: u64) -> u64 {
        let mut n = 0;
        if let Some(cur) = &mut self.current {
            while cur.durable < durable && cur.unacked.pop_front().is_some() {
                cur.durable += 1;
                n += 1;
            }
        }
        self.acknowledged += n;
        n
    }

    fn request_once(&mut self, msg: &ActorMessage) -> Result<ServerMessage, Failure> {
        let conn = self
            .conn
            .as_mut()
            .ok_or_else(|| Failure::Conn("not connected".into()))?;
        let r = roundtrip(conn, msg, &self.opts);
        if let Err(Failure::Conn(_)) = &r {
            self.conn = None;
        }
        r
    }

    /// Sends `make()` and returns the reply, reconnecting (and rebuilding
    /// the message, which may depend on what was acknowledged) on failure.
    fn request(
        &mut self,
        make: &dyn Fn(&Self) -> ActorMessage,
    ) -> Result<ServerMessage, ServeError> {
        loop {
            if self.conn.is_none() {
                self.reconnect()?;
            }
            let msg = make(self);
            match self.request_once(&msg) {
                Ok(ServerMessage::Error {
                    code,
                    message,
                    fatal,
                }) => {
                    return Err(ServeError::Refused(format!(
                        "{code:?}: {message}{}",
                        if fatal { " (connection closed)" } else { "" }
                    )))
                }
                Ok(m) => return Ok(m),
                Err(Failure::Refused(m) | Failure::NameInUse(m)) => {
                    return Err(ServeError::Refused(m))
                }
                Err(Failure::Conn(m)) => {
                    eprintln!("actor {}: {m}; reconnecting", self.opts.actor);
                }
            }
        }
    }

    /// Sends every unacknowledged step (in batches of at most
    /// [`MAX_BATCH`]); returns when the server holds them durably.
    pub fn flush_steps(&mut self) -> Result<(), ServeError> {
        loop {
            let Some(cur) = &self.current else {
                return Ok(());
            };
            if cur.unacked.is_empty() {
                return Ok(());
            }
            let reply = self.request(&|s: &Self| {
                let cur = s.current.as_ref();
                ActorMessage::Steps {
                    episode: cur.map_or(0, |c| c.number),
                    first_seq: cur.map_or(0, |c| c.durable),
                    steps: cur.map_or_else(Vec::new, |c| {
                        c.unacked.iter().take(MAX_BATCH).cloned().collect()
                    }),
                }
            })?;
            match reply {
                ServerMessage::Ack { durable, .. } => {
                    self.acknowledge(durable);
                }
                other => return Err(ServeError::Refused(describe(&other))),
            }
        }
    }
}

/// Sends one message and waits for its reply, keeping the connection
/// alive; a silent or closed server is a connection failure.
/// Where and how to open a WebSocket to the server.
pub(crate) struct Dial<'a> {
    /// `ws://host:port`.
    pub url: &'a str,
    /// The route, e.g. `/actor`.
    pub path: &'a str,
    pub api_key: Option<&'a str>,
    pub max_frame: usize,
    pub dead_after: Duration,
    pub ping_every: Duration,
}

/// Opens a WebSocket to `d.url` + `d.path` (with the API key when given);
/// a refused handshake is [`Failure::Refused`], anything else a connection
/// failure worth retrying.
pub(crate) fn dial(d: &Dial<'_>) -> Result<Conn, Failure> {
    let base = d.url.trim_end_matches('/');
    let url = format!("{base}{}", d.path);
    let hostport = base
        .strip_prefix("ws://")
        .ok_or_else(|| Failure::Refused(format!("server URL {base} must start with ws://")))?;
    let addr = hostport
        .to_socket_addrs()
        .map_err(|e| Failure::Conn(format!("resolve {hostport}: {e}")))?
        .next()
        .ok_or_else(|| Failure::Conn(format!("{hostport} resolves to nothing")))?;
    let stream = TcpStream::connect_timeout(&addr, d.dead_after)
        .map_err(|e| Failure::Conn(format!("connect {addr}: {e}")))?;
    let _ = stream.set_read_timeout(Some(d.dead_after));
    let _ = stream.set_write_timeout(Some(d.dead_after));
    let mut req = url
        .as_str()
        .into_client_request()
        .map_err(|e| Failure::Refused(format!("bad server URL {url}: {e}")))?;
    if let Some(key) = d.api_key {
        let v = HeaderValue::from_str(&format!("Api-Key {key}"))
            .map_err(|e| Failure::Refused(format!("API key: {e}")))?;
        req.headers_mut().insert("Authorization", v);
    }
    let stream = Stream::with_deadline(stream, d.dead_after);
    let (ws, _) =
        tungstenite::client::client_with_config(req, stream, Some(ws_config(d.max_frame)))
            .map_err(|e| match e {
                tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r)) => {
                    Failure::Refused(format!(
                        "handshake refused with HTTP {}: {}",
                        r.status(),
                        r.body()
                            .as_ref()
                            .map(|b| String::from_utf8_lossy(b).into_owned())
                            .unwrap_or_default()
                    ))
                }
                other => Failure::Conn(format!("handshake: {other}")),
            })?;
    Conn::new(ws, d.dead_after, d.ping_every).map_err(|e| Failure::Conn(e.to_string()))
}

fn roundtrip(
    conn: &mut Conn,
    msg: &ActorMessage,
    o: &ActorOptions,
) -> Result<ServerMessage, Failure> {
    request_reply(conn, msg, o.max_frame, o.reply_timeout)
}

/// Sends `msg` and waits up to `reply_timeout` for the server's reply
/// (keepalives answered meanwhile).
pub(crate) fn request_reply(
    conn: &mut Conn,
    msg: &ActorMessage,
    max_frame: usize,
    reply_timeout: Duration,
) -> Result<ServerMessage, Failure> {
    conn.send_binary(msg.encode())
        .map_err(|e| Failure::Conn(e.to_string()))?;
    let started = Instant::now();
    loop {
        match conn.poll() {
            Ok(Some(Message::Binary(b))) => {
                return ServerMessage::decode(&b, max_frame)
                    .map_err(|e| Failure::Conn(format!("undecodable reply: {e}")))
            }
            Ok(Some(_)) => return Err(Failure::Conn("unexpected text frame".into())),
            Ok(None) => {}
            Err(ConnError::TooLarge(m)) => return Err(Failure::Refused(m)),
            Err(e) => return Err(Failure::Conn(e.to_string())),
        }
        if started.elapsed() > reply_timeout {
            return Err(Failure::Conn(format!(
                "no reply within {:.0} s",
                reply_timeout.as_secs_f64()
            )));
        }
    }
}

pub(crate) fn describe(m: &ServerMessage) -> String {
    match m {
        ServerMessage::Error { code, message, .. } => format!("{code:?}: {message}"),
        other => format!("unexpected reply {other:?}"),
    }
}

fn link_err(e: ServeError) -> LearnerError {
    LearnerError::Link(e.to_string())
}

impl Link for RemoteLink {
    fn begin_episode(
        &mut self,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError> {
        let number = self.next_episode;
        let seed = seed_of(number);
        let reply = self
            .request(&|_| ActorMessage::BeginEpisode {
                episode: number,
                seed,
            })
            .map_err(link_err)?;
        match reply {
            ServerMessage::Begun {
                online_steps,
                durable,
                recent_episodes,
                recent_failures,
                human_steps,
                ..
            } => {
                self.current = Some(Current {
                    number,
                    seed,
                    durable,
                    unacked: VecDeque::new(),
                    last_success: false,
                    last_truncated: false,
                });
                Ok(EpisodeTicket {
                    index: number,
                    seed,
                    online_steps,
                    replan: self.opts.replan,
                    recent_episodes,
                    recent_failures,
                    human_steps,
                })
            }
            ServerMessage::Finished => {
                self.finished = true;
                Err(LearnerError::Link("the server's run is finished".into()))
            }
            other => Err(LearnerError::Link(describe(&other))),
        }
    }

    fn decide(&mut self, obs: &Observation) -> Result<Decision, LearnerError> {
        self.flush_steps().map_err(link_err)?;
        let id = self.next_request;
        self.next_request += 1;
        let observation = obs.clone();
        let reply = self
            .request(&|_| ActorMessage::ChunkRequest {
                id,
                observation: observation.clone(),
            })
            .map_err(link_err)?;
        match reply {
            ServerMessage::Chunk {
                actions, edited, q, ..
            } => Ok(Decision {
                chunk: actions,
                edited,
                q,
            }),
            other => Err(LearnerError::Link(describe(&other))),
        }
    }

    fn record(&mut self, step: StepRecord) -> Result<(), LearnerError> {
        let cur = self
            .current
            .as_mut()
            .ok_or_else(|| LearnerError::Link("a step outside an episode".into()))?;
        cur.last_success = step.success;
        cur.last_truncated = step.truncated;
        cur.unacked.push_back(step);
        Ok(())
    }

    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), LearnerError> {
        self.flush_steps().map_err(link_err)?;
        let (number, steps, outcome) = match &self.current {
            Some(c) => (
                c.number,
                c.durable,
                if c.last_success {
                    Outcome::Success
                } else if c.last_truncated || end.stats.estop {
                    Outcome::Truncated
                } else {
                    Outcome::Failure
                },
            ),
            None => return Err(LearnerError::Link("no episode to end".into())),
        };
        let s = end.stats;
        let fin = end.final_observation;
        let reply = self
            .request(&|_| ActorMessage::EpisodeEnd {
                episode: number,
                steps,
                outcome,
                final_observation: fin.clone(),
                stats: EpisodeStats {
                    decisions: s.decisions as u64,
                    edited: s.edited as u64,
                    q_sum: s.q_sum,
                    watched: s.watched,
                    clamps: s.clamps,
                    estop: s.estop,
                    labelled: s.labelled,
                },
            })
            .map_err(link_err)?;
        match reply {
            ServerMessage::EpisodeStored { .. } => {
                self.current = None;
                self.next_episode = number + 1;
                Ok(())
            }
            other => Err(LearnerError::Link(describe(&other))),
        }
    }

    fn discard_episode(&mut self) -> Result<(), LearnerError> {
        self.discard()
    }
}

impl RemoteLink {
    fn discard(&mut self) -> Result<(), LearnerError> {
        let number = match self.current.as_mut() {
            Some(c) => {
                // Unsent steps of a discarded episode never go out.
                c.unacked.clear();
                c.number
            }
            None => return Err(LearnerError::Link("no episode to discard".into())),
        };
        let reply = self
            .request(&|_| ActorMessage::DiscardEpisode { episode: number })
            .map_err(link_err)?;
        match reply {
            ServerMessage::Discarded { .. } => {
                self.current = None;
                self.next_episode = number + 1;
                Ok(())
            }
            other => Err(LearnerError::Link(describe(&other))),
        }
    }
}

impl Drop for RemoteLink {
    fn drop(&mut self) {
        if let Some(c) = self.conn.take() {
            c.close("actor done");
        }
    }
}

/// A client of the openpi inference route, for Rust programs and
/// benchmarks: the same frames `openpi-client` sends.
pub struct OpenpiClient {
    conn: Conn,
    metadata: rmpv::Value,
    max_frame: usize,
    reply_timeout: Duration,
}

impl OpenpiClient {
    pub fn connect(url: &str, api_key: Option<&str>) -> Result<Self, ServeError> {
        let hostport = url
            .trim_end_matches('/')
            .strip_prefix("ws://")
            .ok_or_else(|| ServeError::Config(format!("server URL {url} must start with ws://")))?;
        let addr = hostport
            .to_socket_addrs()
            .map_err(|e| ServeError::Io {
                what: format!("resolve {hostport}"),
                source: e,
            })?
            .next()
            .ok_or_else(|| ServeError::Config(format!("{hostport} resolves to nothing")))?;
        let dead_after = Duration::from_secs(5);
        let stream = TcpStream::connect_timeout(&addr, dead_after).map_err(|e| ServeError::Io {
            what: format!("connect {addr}"),
            source: e,
        })?;
        let mut req = format!("ws://{hostport}/")
            .into_client_request()
            .map_err(|e| ServeError::Config(e.to_string()))?;
        if let Some(key) = api_key {
            let v = HeaderValue::from_str(&format!("Api-Key {key}"))
                .map_err(|e| ServeError::Config(e.to_string()))?;
            req.headers_mut().insert("Authorization", v);
        }
        let max_frame = expo_wire::actor::DEFAULT_MAX_FRAME;
        let stream = Stream::with_deadline(stream, dead_after);
        let (ws, _) =
            tungstenite::client::client_with_config(req, stream, Some(ws_config(max_frame)))
                .map_err(|e| ServeError::WebSocket(e.to_string()))?;
        let mut conn = Conn::new(ws, dead_after, Duration::from_millis(500))
            .map_err(|e| ServeError::WebSocket(e.to_string()))?;
        let reply_timeout = Duration::from_secs(60);
        let metadata = Self::read_value(&mut conn, max_frame, reply_timeout)?;
        Ok(Self {
            conn,
            metadata,
            max_frame,
            reply_timeout,
        })
    }

    pub fn metadata(&self) -> &rmpv::Value {
        &self.metadata
    }

    fn read_value(
        conn: &mut Conn,
        max_frame: usize,
        timeout: Duration,
    ) -> Result<rmpv::Value, ServeError> {
        let started = Instant::now();
        loop {
            match conn
                .poll()
                .map_err(|e| ServeError::WebSocket(e.to_string()))?
            {
                Some(Message::Binary(b)) => {
                    return Ok(expo_wire::openpi::decode_frame(&b, max_frame)?)
                }
                Some(Message::Text(t)) => return Err(ServeError::Refused(t.to_string())),
                _ => {}
            }
            if started.elapsed() > timeout {
                return Err(ServeError::Timeout {
                    what: "the inference server".into(),
                    seconds: started.elapsed().as_secs_f64(),
                });
            }
        }
    }

    /// One observation map in, the reply map out (an error text from the
    /// server becomes [`ServeError::Refused`]).
    pub fn infer(&mut self, obs: &rmpv::Value) -> Result<rmpv::Value, ServeError> {
        self.conn
            .send_binary(expo_wire::openpi::encode_value(obs))
            .map_err(|e| ServeError::WebSocket(e.to_string()))?;
        Self::read_value(&mut self.conn, self.max_frame, self.reply_timeout)
    }
}
