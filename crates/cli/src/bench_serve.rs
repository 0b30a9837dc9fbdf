//! `expo-ft bench serve`: the network path on loopback, measured.

use std::io::Read;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use expo_algos::expo_ft::Decision;
use expo_core::Observation;
use expo_core::{Action, Env, Source, StepRecord};
use expo_learner::actor::{EpisodeEnd, EpisodeTicket, Link, SimActor};
use expo_learner::LearnerError;
use expo_learner::{Schedule, TrainConfig, Trainer};
use expo_serve::{fingerprint, ActorOptions, OpenpiClient, RemoteLink, ServeOptions, Server};
use expo_sim::CubePick;
use expo_wire::openpi::{self, ObservationKeys};

fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[(v.len() * 9) / 10])
}

pub fn bench_serve() -> Result<()> {
    let dir = tempfile_dir("serve")?;
    let mut cfg = TrainConfig::default();
    cfg.demos.episodes = 1;
    cfg.sft.steps = 1;
    // No update rounds and no evaluations while measuring the network path.
    cfg.online.schedule = Schedule::EveryEpisodes {
        episodes: 1_000_000,
        rounds: 1,
    };
    cfg.eval.every = u64::MAX / 2;
    let mut env = CubePick::new(cfg.task.clone())?;
    let obs = env.reset(3)?;
    let reps = 50;

    let mut trainer = Trainer::open(cfg.clone(), &dir, false, false)?;
    trainer.prepare()?;
    let mut local = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        trainer.decide(&obs)?;
        local.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let server = Server::bind(trainer, ServeOptions::loopback(0))?;
    let handle = server.handle()?;
    let url = format!("ws://{}", handle.addr);
    let thread = std::thread::spawn(move || server.run());

    let mut link = RemoteLink::connect(
        ActorOptions::new(&url, "bench", &fingerprint(&cfg), cfg.agent.replan),
        0,
    )?;
    let mut actor_route = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        link.decide(&obs)?;
        actor_route.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut client = OpenpiClient::connect(&url, None)?;
    let frame = openpi::observation_to_value(&obs, &ObservationKeys::cube_pick(), Some("pick"))?;
    let mut openpi_route = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        client.infer(&frame)?;
        openpi_route.push(t.elapsed().as_secs_f64() * 1e3);
    }

    // An inference replica in front of the same learner: its first
    // snapshot, its decisions, and steps forwarded through it.
    let rep = bench_replica(&cfg, &url, &obs, reps)?;

    // Ingestion: batches of C steps, each acknowledged once fsynced.
    let (steps, ingest) = ingest_steps(&mut link, &obs, 3)?;

    // A peer that stops answering: time until the server hangs up.
    let mut silent = TcpStream::connect(handle.addr)?;
    let key = "dGhlIHNhbXBsZSBub25jZQ==";
    let req = format!(
        "GET /actor HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n",
        handle.addr
    );
    std::io::Write::write_all(&mut silent, req.as_bytes())?;
    let t = Instant::now();
    silent.set_read_timeout(Some(Duration::from_secs(30)))?;
    let mut buf = [0u8; 4096];
    loop {
        match silent.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
    }
    let dead = t.elapsed().as_secs_f64();

    drop(link);
    drop(client);
    handle.stop();
    thread
        .join()
        .map_err(|_| anyhow::anyhow!("server thread panicked"))??;
    // The run directory now holds an open (unfinished) episode of 1200
    // steps, as after kill -9: time a resume.
    let t = Instant::now();
    let trainer = Trainer::open(cfg.clone(), &dir, true, false)?;
    let server = Server::bind(trainer, ServeOptions::loopback(0))?;
    let resume = t.elapsed().as_secs_f64();
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);

    let (lm, lp) = quantiles(local);
    let (am, ap) = quantiles(actor_route);
    let (om, op) = quantiles(openpi_route);
    println!(
        "serve on loopback, default nets, two 64x64 cameras, {} libtorch threads, {reps} requests each",
        tch::get_num_threads()
    );
    println!("  decision in-process (OTF 8+8):        median {lm:>7.2} ms  p90 {lp:>7.2} ms");
    println!("  decision over /actor (round trip):    median {am:>7.2} ms  p90 {ap:>7.2} ms");
    println!("  decision over / (openpi round trip):  median {om:>7.2} ms  p90 {op:>7.2} ms");
    println!(
        "  step ingestion (batches of {}, fsync per batch): {:>7.0} steps/s ({steps} steps in {ingest:.2} s)",
        cfg.agent.replan,
        steps as f64 / ingest
    );
    println!(
        "  replica: first snapshot ({:.1} MB of trainable weights, encode + send + load) in {:.0} ms",
        rep.snapshot_mb, rep.first_snapshot_ms
    );
    let (am, ap) = quantiles(rep.actor_ms);
    let (om, op) = quantiles(rep.openpi_ms);
    println!("  replica decision over /actor:         median {am:>7.2} ms  p90 {ap:>7.2} ms");
    println!("  replica decision over /:              median {om:>7.2} ms  p90 {op:>7.2} ms");
    println!(
        "  replica step forwarding (batches of {}, acknowledged by the learner): {:>7.0} steps/s",
        cfg.agent.replan, rep.forward_steps_per_s
    );
    println!("  dead peer dropped after:              {dead:>7.2} s (dead_after 5 s)");
    println!("  resume (open run with a {steps}-step open episode + bind): {resume:>6.2} s");
    Ok(())
}

/// 150 batches of `C` steps of `obs` into a new episode (seeded `seed`), each
/// batch sent and acknowledged before the next: (steps, seconds).
fn ingest_steps(link: &mut RemoteLink, obs: &Observation, seed: u64) -> Result<(usize, f64)> {
    let ticket = link.begin_episode(&|_| seed)?;
    let step = StepRecord {
        observation: obs.clone(),
        action: Action::zeros(5),
        source: Source::Policy,
        reward: 0.0,
        terminated: false,
        truncated: false,
        success: false,
    };
    let batches = 150;
    let t = Instant::now();
    for _ in 0..batches {
        for _ in 0..ticket.replan {
            link.record(step.clone())?;
        }
        link.flush_steps()?;
    }
    Ok((batches * ticket.replan, t.elapsed().as_secs_f64()))
}

/// What `bench serve` measures of an inference replica.
struct ReplicaFigures {
    snapshot_mb: f64,
    first_snapshot_ms: f64,
    actor_ms: Vec<f64>,
    openpi_ms: Vec<f64>,
    forward_steps_per_s: f64,
}

/// A replica of `cfg`'s policy in front of the learner at `url`: the time to
/// its first snapshot, `reps` decisions over each of its routes, and 150
/// batches of `C` steps forwarded (a second actor name, "bench-replica").
fn bench_replica(
    cfg: &TrainConfig,
    url: &str,
    obs: &Observation,
    reps: usize,
) -> Result<ReplicaFigures> {
    use expo_algos::Published;
    let env = CubePick::new(cfg.task.clone())?;
    let layout = expo_algos::expo_ft::Layout::new(env.observation_spec(), env.action_spec());
    let agent = expo_learner::train::make_expo_ft(cfg, layout)?;
    let policy = agent.acting_copy(5)?;
    let snapshot_mb = expo_algos::weights::encode(&policy.trainable_weights())?.len() as f64 / 1e6;
    drop(agent);
    let mut opts = expo_serve::ReplicaOptions::loopback(0, url);
    opts.poll_every = Duration::from_millis(10);
    let t = Instant::now();
    let replica = expo_serve::Replica::bind(
        policy,
        cfg,
        env.observation_spec().clone(),
        env.action_spec().dim(),
        opts,
    )?;
    let handle = replica.handle()?;
    let thread = std::thread::spawn(move || replica.run());
    while handle.version().is_none() {
        if t.elapsed() > Duration::from_secs(60) {
            anyhow::bail!("the replica got no weights from the learner within 60 s");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let first_snapshot_ms = t.elapsed().as_secs_f64() * 1e3;
    let rurl = format!("ws://{}", handle.addr);
    let mut link = RemoteLink::connect(
        ActorOptions::new(&rurl, "bench-replica", &fingerprint(cfg), cfg.agent.replan),
        0,
    )?;
    let mut actor_ms = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        link.decide(obs)?;
        actor_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let mut client = OpenpiClient::connect(&rurl, None)?;
    let frame = openpi::observation_to_value(obs, &ObservationKeys::cube_pick(), Some("pick"))?;
    let mut openpi_ms = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        client.infer(&frame)?;
        openpi_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (steps, seconds) = ingest_steps(&mut link, obs, 4)?;
    let forward_steps_per_s = steps as f64 / seconds;
    drop(link);
    drop(client);
    handle.stop();
    thread
        .join()
        .map_err(|_| anyhow::anyhow!("replica thread panicked"))??;
    Ok(ReplicaFigures {
        snapshot_mb,
        first_snapshot_ms,
        actor_ms,
        openpi_ms,
        forward_steps_per_s,
    })
}

/// A link that times every decision.
struct Timed<'a> {
    inner: &'a mut RemoteLink,
    decisions_ms: Vec<f64>,
}

impl Link for Timed<'_> {
    fn begin_episode(
        &mut self,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError> {
        self.inner.begin_episode(seed_of)
    }
    fn decide(&mut self, obs: &Observation) -> Result<Decision, LearnerError> {
        let t = Instant::now();
        let d = self.inner.decide(obs);
        self.decisions_ms.push(t.elapsed().as_secs_f64() * 1e3);
        d
    }
    fn record(&mut self, step: StepRecord) -> Result<(), LearnerError> {
        self.inner.record(step)
    }
    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), LearnerError> {
        self.inner.end_episode(end)
    }
    fn discard_episode(&mut self) -> Result<(), LearnerError> {
        self.inner.discard_episode()
    }
}

/// `expo-ft bench schedules`: one simulated actor over /actor for
/// `online_steps` steps, under the synchronous per-step schedule and under
/// the asynchronous one, both at one round per 40 steps.
pub fn bench_schedules(online_steps: u64) -> Result<()> {
    let every = 40;
    println!(
        "one actor over /actor, default nets, two 64x64 cameras, {online_steps} online steps, \
         one round per {every} steps at most, {} libtorch threads",
        tch::get_num_threads()
    );
    for (name, schedule) in [
        ("sync per-step", Schedule::PerStep { every }),
        ("async", Schedule::Async { every }),
    ] {
        let dir = tempfile_dir(name)?;
        let mut cfg = TrainConfig::default();
        cfg.demos.episodes = 2;
        cfg.sft.steps = 20;
        cfg.online.steps = online_steps;
        cfg.online.schedule = schedule;
        cfg.online.updates_after_episodes = 0;
        cfg.eval.trials = 1;
        cfg.eval.every = u64::MAX / 2;
        let trainer = Trainer::open(cfg.clone(), &dir, false, false)?;
        let server = Server::bind(trainer, ServeOptions::loopback(0))?;
        let url = format!("ws://{}", server.handle()?.addr);
        let thread = std::thread::spawn(move || server.run());
        let mut link = RemoteLink::connect(
            ActorOptions::new(&url, "bench", &fingerprint(&cfg), cfg.agent.replan),
            0,
        )?;
        let mut actor = SimActor::sim(CubePick::new(cfg.task.clone())?, cfg.human.clone(), 1)?;
        let mut timed = Timed {
            inner: &mut link,
            decisions_ms: Vec::new(),
        };
        let t = Instant::now();
        loop {
            match actor.run_episode(&mut timed) {
                Ok(_) => {}
                Err(_) if timed.inner.finished() => break,
                Err(e) => return Err(e.into()),
            }
        }
        let wall = t.elapsed().as_secs_f64();
        let mut ms = std::mem::take(&mut timed.decisions_ms);
        drop(link);
        thread
            .join()
            .map_err(|_| anyhow::anyhow!("server thread panicked"))??;
        let ckpt = expo_learner::checkpoint::locate(&dir.join("checkpoint"))
            .context("the run left no checkpoint")?;
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ckpt.join("state.json"))?)?;
        let rounds = state["agent"]["updates"].as_u64().unwrap_or(0);
        let _ = std::fs::remove_dir_all(&dir);
        ms.sort_by(|a, b| a.total_cmp(b));
        let q = |f: f64| ms[((ms.len() - 1) as f64 * f) as usize];
        println!(
            "  {name:<14} actor wall {wall:>6.1} s ({:>5.1} steps/s), {rounds:>3} rounds; \
             decision median {:>6.1} ms, p99 {:>7.1} ms, max {:>7.1} ms ({} decisions)",
            online_steps as f64 / wall,
            q(0.5),
            q(0.99),
            q(1.0),
            ms.len()
        );
    }
    Ok(())
}

fn tempfile_dir(tag: &str) -> Result<std::path::PathBuf> {
    let tag: String = tag.chars().filter(char::is_ascii_alphanumeric).collect();
    let dir =
        std::env::temp_dir().join(format!("expo-ft-bench-serve-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
    Ok(dir)
}
