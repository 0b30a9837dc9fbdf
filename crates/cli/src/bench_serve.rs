//! `expo-ft bench serve`: the network path on loopback, measured.

use std::io::Read;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use expo_core::{Action, Env, Source, StepRecord};
use expo_learner::actor::Link;
use expo_learner::{Schedule, TrainConfig, Trainer};
use expo_serve::{fingerprint, ActorOptions, OpenpiClient, RemoteLink, ServeOptions, Server};
use expo_sim::CubePick;
use expo_wire::openpi::{self, ObservationKeys};

fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[(v.len() * 9) / 10])
}

pub fn bench_serve() -> Result<()> {
    let dir = tempfile_dir()?;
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

    // Ingestion: batches of C steps, each acknowledged once fsynced.
    let ticket = link.begin_episode(&|_| 3)?;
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
    let ingest = t.elapsed().as_secs_f64();
    let steps = batches * ticket.replan;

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
        ticket.replan,
        steps as f64 / ingest
    );
    println!("  dead peer dropped after:              {dead:>7.2} s (dead_after 5 s)");
    println!("  resume (open run with a {steps}-step open episode + bind): {resume:>6.2} s");
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("expo-ft-bench-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
    Ok(dir)
}
