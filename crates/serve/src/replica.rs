//! `expo-ft serve --role inference`: an inference replica beside the robots.
//!
//! A replica holds an acting copy of the policy and answers the same two
//! routes as the learner: openpi clients on `/`, our actors on `/actor`.
//! Decisions are its own; everything else an actor sends (episodes, steps,
//! episode ends, discards, stats) is forwarded verbatim to the learner over
//! one upstream `/actor` connection per actor, under the actor's own name and
//! session, and the learner's answer goes back unchanged. Acknowledgements
//! therefore come from the learner alone, once the steps are on its disk: a
//! replica holds nothing an actor could lose, and a replica that restarts
//! (or a learner that does) only makes the actor reconnect and resend what
//! was not acknowledged, exactly as with a direct connection.
//!
//! Its weights come from the learner's `/weights` route: every
//! `poll_every` it asks for the acting weights newer than its own and gets
//! only the ones that train (frozen base weights stay on each side), as
//! one safetensors buffer ([`expo_algos::weights`]). Until the first
//! snapshot arrives it refuses decisions rather than act on untrained
//! weights.

use std::collections::BTreeMap;
use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use expo_algos::Published;
use expo_core::ObservationSpec;
use expo_learner::TrainConfig;
use expo_wire::actor::{ActorMessage, ErrorCode, ServerMessage, PROTOCOL_VERSION};

use crate::client::{describe, dial, request_reply, Dial, Failure};
use crate::conn::Conn;
use crate::server::{
    accept_loop, fingerprint, listen, name_in_use, ConnCtx, HelloRefused, Job, Role, ServeOptions,
    Welcomed,
};
use crate::ServeError;

/// How a replica serves and where its learner is.
#[derive(Clone, Debug)]
pub struct ReplicaOptions {
    /// Its own listening side (address, API key its clients must send,
    /// deadlines, observation keys, connection cap).
    pub serve: ServeOptions,
    /// The learner, `ws://host:port`.
    pub learner: String,
    /// Sent to the learner on every upstream connection.
    pub learner_api_key: Option<String>,
    /// The replica's name in its hello on the learner's `/weights` route.
    pub name: String,
    /// How often it asks the learner for newer weights.
    pub poll_every: Duration,
    /// The longest wait for one answer of the learner (an update round may
    /// run before it).
    pub reply_timeout: Duration,
    /// Frames from the learner up to this size (a weights snapshot of the
    /// default networks is ~10 MB; pi0.5's LoRA adapters and heads more).
    pub max_weights_frame: usize,
}

impl ReplicaOptions {
    /// A replica on loopback `port` for the learner at `learner`.
    pub fn loopback(port: u16, learner: &str) -> Self {
        Self {
            serve: ServeOptions::loopback(port),
            learner: learner.to_string(),
            learner_api_key: None,
            name: "replica-0".into(),
            poll_every: Duration::from_millis(500),
            reply_timeout: Duration::from_secs(600),
            max_weights_frame: 1 << 30,
        }
    }
}

/// What the threads of a replica share.
struct Shared<P> {
    policy: Mutex<P>,
    /// The learner's update rounds behind the weights held, once any are
    /// (shared with [`ReplicaHandle`]s).
    version: Arc<AtomicU64>,
    ready: Arc<AtomicBool>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

pub struct Replica<P: Published> {
    listener: TcpListener,
    ctx: Arc<ConnCtx>,
    jobs: Sender<Job>,
    stop: Arc<AtomicBool>,
    shared: Arc<Shared<P>>,
    threads: Vec<JoinHandle<()>>,
}

/// Watches and stops a running replica from another thread.
#[derive(Clone)]
pub struct ReplicaHandle {
    stop: Arc<AtomicBool>,
    version: Arc<AtomicU64>,
    ready: Arc<AtomicBool>,
    pub addr: SocketAddr,
}

impl ReplicaHandle {
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// The learner's update rounds behind the weights the replica acts
    /// with; `None` before the first snapshot.
    pub fn version(&self) -> Option<u64> {
        self.ready
            .load(Ordering::SeqCst)
            .then(|| self.version.load(Ordering::SeqCst))
    }
}

/// The learner's side of a replica: where it is and how to talk to it.
struct Upstream {
    url: String,
    api_key: Option<String>,
    fingerprint: String,
    dead_after: Duration,
    ping_every: Duration,
    reply_timeout: Duration,
    max_frame: usize,
}

impl Upstream {
    /// Opens `path` on the learner and says hello as `name`; returns the
    /// connection and the learner's answer to the hello.
    fn hello(
        &self,
        path: &str,
        name: &str,
        session: Option<u64>,
    ) -> Result<(Conn, ServerMessage), Failure> {
        let mut conn = dial(&Dial {
            url: &self.url,
            path,
            api_key: self.api_key.as_deref(),
            max_frame: self.max_frame,
            dead_after: self.dead_after,
            ping_every: self.ping_every,
        })?;
        let hello = ActorMessage::Hello {
            protocol: PROTOCOL_VERSION,
            fingerprint: self.fingerprint.clone(),
            actor: name.to_string(),
            session,
        };
        let m = request_reply(&mut conn, &hello, self.max_frame, self.reply_timeout)?;
        Ok((conn, m))
    }
}

impl<P: Published> Replica<P> {
    /// Binds and starts the replica's threads. `policy` is an acting copy
    /// built from `cfg` (the learner's config: the same task, chunking and
    /// networks); its weights are replaced by the learner's before it
    /// decides anything.
    pub fn bind(
        policy: P,
        cfg: &TrainConfig,
        spec: ObservationSpec,
        action_dim: usize,
        opts: ReplicaOptions,
    ) -> Result<Self, ServeError> {
        let so = &opts.serve;
        if !opts.learner.starts_with("ws://") {
            return Err(ServeError::Config(format!(
                "--learner {} must be a ws://host:port URL",
                opts.learner
            )));
        }
        so.observation_keys.check(&spec)?;
        let listener = listen(so)?;
        let fingerprint = fingerprint(cfg);
        let ctx = Arc::new(ConnCtx {
            opts: so.clone(),
            spec,
            action_dim,
            replan: cfg.agent.replan,
            fingerprint: fingerprint.clone(),
            generations: Arc::default(),
            role: Role::Inference,
        });
        let up = Arc::new(Upstream {
            url: opts.learner.trim_end_matches('/').to_string(),
            api_key: opts.learner_api_key.clone(),
            fingerprint,
            dead_after: so.dead_after,
            ping_every: so.ping_every,
            reply_timeout: opts.reply_timeout,
            max_frame: opts.max_weights_frame.max(so.max_frame),
        });
        let shared = Arc::new(Shared {
            policy: Mutex::new(policy),
            version: Arc::new(AtomicU64::new(0)),
            ready: Arc::new(AtomicBool::new(false)),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = mpsc::channel();
        let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(name.into())
                .spawn(f)
                .map_err(|e| ServeError::Io {
                    what: format!("spawn the {name} thread"),
                    source: e,
                })
        };
        let backend = {
            let (shared, up, stop) = (shared.clone(), up.clone(), stop.clone());
            spawn(
                "replica",
                Box::new(move || backend(&shared, &rx, &up, &stop)),
            )?
        };
        let weights = {
            let (shared, up, stop) = (shared.clone(), up.clone(), stop.clone());
            let (name, every) = (opts.name.clone(), opts.poll_every);
            spawn(
                "weights",
                Box::new(move || follow_weights(&shared, &up, &name, every, &stop)),
            )?
        };
        Ok(Self {
            listener,
            ctx,
            jobs: tx,
            stop,
            shared,
            threads: vec![backend, weights],
        })
    }

    pub fn handle(&self) -> Result<ReplicaHandle, ServeError> {
        Ok(ReplicaHandle {
            stop: self.stop.clone(),
            version: self.shared.version.clone(),
            ready: self.shared.ready.clone(),
            addr: self.local_addr()?,
        })
    }

    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener.local_addr().map_err(|e| ServeError::Io {
            what: "local address".into(),
            source: e,
        })
    }

    /// Serves until [`ReplicaHandle::stop`].
    pub fn run(self) -> Result<(), ServeError> {
        accept_loop(&self.listener, &self.ctx, &self.jobs, &self.stop, &|| false);
        self.stop.store(true, Ordering::SeqCst);
        drop(self.jobs);
        for t in self.threads {
            if t.join().is_err() {
                return Err(ServeError::LearnerGone);
            }
        }
        Ok(())
    }
}

/// One actor's requests on their way to the learner: the message and where
/// its answer goes.
type Forward = (ActorMessage, Sender<ServerMessage>);

/// A live upstream forwarder: its connection generation, the actor's
/// session and the channel into it.
struct Forwarder {
    generation: u64,
    session: Option<u64>,
    tx: Sender<Forward>,
}

/// Serves the connection threads' jobs: decisions on the replica's own
/// weights, hellos and actor messages through one forwarder per actor.
fn backend<P: Published>(
    shared: &Shared<P>,
    jobs: &Receiver<Job>,
    up: &Arc<Upstream>,
    stop: &AtomicBool,
) {
    let mut forwarders: BTreeMap<String, Forwarder> = BTreeMap::new();
    while !stop.load(Ordering::SeqCst) {
        let job = match jobs.recv_timeout(Duration::from_millis(50)) {
            Ok(j) => j,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        match job {
            Job::Decide { obs, reply } => {
                let decision = if shared.ready.load(Ordering::SeqCst) {
                    lock(&shared.policy).act(&obs).map_err(|e| e.to_string())
                } else {
                    Err(format!(
                        "this inference replica has no weights from its learner ({}) yet; \
                         it refuses to act on untrained ones",
                        up.url
                    ))
                };
                let _ = reply.send(decision);
            }
            Job::Hello {
                actor,
                generation,
                session,
                reply,
            } => {
                if let Some(live) = forwarders.get(&actor) {
                    if live.session.is_some() && live.session != session {
                        let _ = reply.send(Err(name_in_use(&actor)));
                        continue;
                    }
                }
                let (tx, rx) = mpsc::channel();
                let up = up.clone();
                let name = actor.clone();
                let spawned = std::thread::Builder::new()
                    .name(format!("forward-{actor}"))
                    .spawn(move || forward(&up, &name, session, reply, &rx));
                if let Err(e) = spawned {
                    eprintln!("cannot forward actor {actor}: {e}");
                    continue;
                }
                forwarders.insert(
                    actor,
                    Forwarder {
                        generation,
                        session,
                        tx,
                    },
                );
            }
            Job::Actor { actor, msg, reply } => {
                // Without a forwarder the reply is dropped: the actor's
                // connection closes and it says hello again.
                if let Some(f) = forwarders.get(&actor) {
                    let _ = f.tx.send((msg, reply));
                }
            }
            Job::Gone {
                actor, generation, ..
            } => {
                if forwarders.get(&actor).map(|f| f.generation) == Some(generation) {
                    forwarders.remove(&actor);
                }
            }
            Job::Weights { reply, .. } => {
                let _ = reply.send(Err("an inference replica serves no weights".into()));
            }
        }
    }
}

/// One actor's upstream connection: the hello, then its requests one at a
/// time. Any upstream failure ends it with the pending answer dropped, so
/// the actor's own connection closes and it reconnects and resends what
/// the learner has not acknowledged.
fn forward(
    up: &Upstream,
    actor: &str,
    session: Option<u64>,
    welcome: Sender<Result<Welcomed, HelloRefused>>,
    requests: &Receiver<Forward>,
) {
    let mut conn = match up.hello("/actor", actor, session) {
        Ok((
            conn,
            ServerMessage::Welcome {
                durable,
                next_episode,
                ..
            },
        )) => {
            let _ = welcome.send(Ok(Welcomed {
                durable,
                next_episode,
            }));
            conn
        }
        Ok((_, m @ ServerMessage::Error { .. })) => {
            let _ = welcome.send(Err(HelloRefused::Reply(m)));
            return;
        }
        Ok((_, other)) => {
            let m = ServerMessage::error(
                ErrorCode::Internal,
                format!("the learner answered the hello with {}", describe(&other)),
                true,
            );
            let _ = welcome.send(Err(HelloRefused::Reply(m)));
            return;
        }
        Err(Failure::Refused(why) | Failure::NameInUse(why)) => {
            let m = ServerMessage::error(
                ErrorCode::Unauthorized,
                format!("the learner {} refused this replica: {why}", up.url),
                true,
            );
            let _ = welcome.send(Err(HelloRefused::Reply(m)));
            return;
        }
        Err(Failure::Conn(why)) => {
            let why = format!("the learner {} cannot be reached: {why}", up.url);
            eprintln!("actor {actor}: {why}");
            let _ = welcome.send(Err(HelloRefused::Unreachable(why)));
            return;
        }
    };
    loop {
        match requests.recv_timeout(Duration::from_millis(50)) {
            Ok((msg, reply)) => {
                match request_reply(&mut conn, &msg, up.max_frame, up.reply_timeout) {
                    Ok(m) => {
                        let _ = reply.send(m);
                    }
                    Err(Failure::Refused(e) | Failure::NameInUse(e) | Failure::Conn(e)) => {
                        eprintln!("actor {actor}: the learner's connection failed: {e}");
                        return;
                    }
                }
            }
            // Between requests the upstream is kept alive (pings answered).
            Err(RecvTimeoutError::Timeout) => {
                if let Err(e) = conn.poll() {
                    eprintln!("actor {actor}: the learner's connection failed: {e}");
                    return;
                }
            }
            Err(RecvTimeoutError::Disconnected) => {
                conn.close("the actor left the replica");
                return;
            }
        }
    }
}

/// Asks the learner for newer weights every `every` and loads them into the
/// acting copy; reconnects with backoff while the learner is away (the
/// replica keeps acting on the weights it has).
fn follow_weights<P: Published>(
    shared: &Shared<P>,
    up: &Upstream,
    name: &str,
    every: Duration,
    stop: &AtomicBool,
) {
    let mut conn: Option<Conn> = None;
    let mut wait = Duration::from_millis(50);
    // Each distinct trouble is said once, not once per try.
    let mut said: Option<String> = None;
    let complain = |m: String, said: &mut Option<String>| {
        if said.as_ref() != Some(&m) {
            eprintln!("replica {name}: {m}");
            *said = Some(m);
        }
    };
    while !stop.load(Ordering::SeqCst) {
        let Some(c) = conn.as_mut() else {
            match up.hello("/weights", name, None) {
                Ok((c, ServerMessage::Welcome { .. })) => {
                    conn = Some(c);
                    wait = Duration::from_millis(50);
                }
                Ok((_, m)) => {
                    complain(format!("the learner refused: {}", describe(&m)), &mut said);
                    sleep_unless(stop, Duration::from_secs(2));
                }
                Err(Failure::Refused(m) | Failure::NameInUse(m)) => {
                    complain(format!("the learner refused: {m}"), &mut said);
                    sleep_unless(stop, Duration::from_secs(2));
                }
                Err(Failure::Conn(m)) => {
                    complain(
                        format!("waiting for the learner {}: {m}", up.url),
                        &mut said,
                    );
                    sleep_unless(stop, wait);
                    wait = (wait * 2).min(Duration::from_secs(2));
                }
            }
            continue;
        };
        let have = shared
            .ready
            .load(Ordering::SeqCst)
            .then(|| shared.version.load(Ordering::SeqCst));
        let asked = Instant::now();
        match request_reply(
            c,
            &ActorMessage::WeightsRequest { have },
            up.max_frame,
            up.reply_timeout,
        ) {
            Ok(ServerMessage::Weights {
                version,
                safetensors,
            }) => match load(shared, &safetensors, version) {
                Ok(()) => {
                    said = None;
                    eprintln!(
                        "replica {name}: weights of version {version} ({:.1} MB, {:.0} ms)",
                        safetensors.len() as f64 / 1e6,
                        asked.elapsed().as_secs_f64() * 1e3
                    );
                }
                Err(e) => complain(
                    format!("weights of version {version} refused: {e}"),
                    &mut said,
                ),
            },
            Ok(ServerMessage::WeightsCurrent { .. }) => {}
            Ok(other) => complain(
                format!("unexpected answer: {}", describe(&other)),
                &mut said,
            ),
            Err(Failure::Refused(m) | Failure::NameInUse(m) | Failure::Conn(m)) => {
                complain(format!("the learner's connection failed: {m}"), &mut said);
                conn = None;
                continue;
            }
        }
        sleep_unless(stop, every);
    }
}

/// Decodes a snapshot outside the policy's lock, then copies it in whole.
fn load<P: Published>(
    shared: &Shared<P>,
    bytes: &[u8],
    version: u64,
) -> Result<(), expo_algos::AgentError> {
    let named = expo_algos::weights::decode(bytes)?;
    lock(&shared.policy).load_trainable_weights(&named, version)?;
    shared.version.store(version, Ordering::SeqCst);
    shared.ready.store(true, Ordering::SeqCst);
    Ok(())
}

fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let until = Instant::now() + d;
    while !stop.load(Ordering::SeqCst) {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}
