//! `expo-ft bench`: throughput figures, measured, never asserted in tests.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use expo_core::Env;
use expo_sim::{CubePick, CubePickConfig, ScriptedExpert};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Target {
    /// Env steps per second of cube-pick, with and without the two cameras.
    Sim,
    /// The learner: one update round (UTD 20, batch 64, two 64x64 cameras,
    /// default nets), its parts, an SFT step, and OTF decision latency (8+8).
    Learner,
    /// The network path on loopback: decision latency over both routes,
    /// step ingestion, dead-peer detection, resume time.
    Serve,
    /// One actor over /actor, the synchronous per-step schedule against the
    /// asynchronous one (default nets, one round per 40 steps): the actor's
    /// wall time and decision latency, and the rounds done.
    Schedules,
    /// A gymnasium env through the bridge against the same env stepped in
    /// Python alone (`--gym-config`, e.g. crates/gym/examples/tiny.toml).
    Gym,
    /// pi0.5: decision latency for N samples with the shared prefix cache
    /// (and without), one LoRA training step (`--pi05-preset`, `--cuda`).
    Pi05,
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(value_enum, default_value = "sim")]
    pub target: Target,
    /// Env steps per measurement.
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// The bridge config (`bench gym`).
    #[arg(long, default_value = "crates/gym/examples/tiny.toml")]
    pub gym_config: std::path::PathBuf,
    /// Online steps per schedule (`bench schedules`).
    #[arg(long, default_value_t = 800)]
    pub online_steps: u64,
    /// Camera image side for the rendering run.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// pi0.5 size (`bench pi05`).
    #[arg(long, value_enum, default_value = "tiny")]
    pub pi05_preset: crate::bench_pi05::Pi05Preset,
    /// Run `bench pi05` on CUDA device 0.
    #[arg(long)]
    pub cuda: bool,
    /// bf16 weights (`bench pi05`).
    #[arg(long)]
    pub bf16: bool,
    /// Samples per decision (`bench pi05`).
    #[arg(long, default_value_t = 8)]
    pub samples: i64,
    /// Cameras (`bench pi05`; pi0.5 has three image slots).
    #[arg(long, default_value_t = 3)]
    pub cameras: usize,
    /// Timed repetitions (`bench pi05`).
    #[arg(long, default_value_t = 10)]
    pub reps: usize,
    /// A pi0.5 checkpoint to load first (`bench pi05`; random weights time the same).
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// `bench pi05`: print the weights' sizes (frozen, trainable, what
    /// sharing the frozen ones saves) and stop.
    #[arg(long)]
    pub sizes_only: bool,
    /// `bench learner`: both image encoders' convolutions in bfloat16
    /// (`conv_bf16` of `[agent.critic_encoder.image]` and
    /// `[agent.base.encoder.image]`).
    #[arg(long)]
    pub conv_bf16: bool,
}

fn bench_gym(args: &BenchArgs) -> Result<()> {
    let path = &args.gym_config;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("read the bridge config {}", path.display()))?;
    let cfg = expo_gym::GymConfig::from_toml_str(&text)?;
    let report = expo_gym::bridge_overhead(&cfg, args.steps)?;
    println!("{} ({} steps, {})", cfg.env_id, args.steps, path.display());
    println!("{report}");
    Ok(())
}

pub fn run(args: &BenchArgs) -> Result<()> {
    match args.target {
        Target::Sim => bench_sim(args),
        Target::Learner => bench_learner(args),
        Target::Serve => crate::bench_serve::bench_serve(),
        Target::Schedules => crate::bench_serve::bench_schedules(args.online_steps),
        Target::Gym => bench_gym(args),
        Target::Pi05 => crate::bench_pi05::bench_pi05(&crate::bench_pi05::Pi05Bench {
            preset: args.pi05_preset,
            cuda: args.cuda,
            bf16: args.bf16,
            samples: args.samples,
            cameras: args.cameras,
            reps: args.reps,
            checkpoint: args.checkpoint.clone(),
            sizes_only: args.sizes_only,
        }),
    }
}

/// Steps of the noisy expert, resetting on episode end; returns steps/s.
fn steps_per_second(cfg: CubePickConfig, steps: usize) -> Result<f64> {
    let mut env = CubePick::new(cfg)?;
    let mut expert = ScriptedExpert::new(0.1, 7)?;
    let mut seed = 0;
    env.reset(seed)?;
    let start = Instant::now();
    for _ in 0..steps {
        let action = expert.act(&env);
        let t = env.step(&action)?;
        if t.terminated || t.truncated {
            seed += 1;
            env.reset(seed)?;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

fn bench_sim(args: &BenchArgs) -> Result<()> {
    let base = CubePickConfig {
        image_size: args.image_size,
        ..CubePickConfig::default()
    };
    let physics_hz = base.physics_hz;
    let without = steps_per_second(
        CubePickConfig {
            render: false,
            ..base.clone()
        },
        args.steps,
    )?;
    let with = steps_per_second(base, args.steps)?;
    let size = args.image_size;
    println!(
        "cube-pick, {} steps each, physics {physics_hz} Hz, 10 Hz control",
        args.steps
    );
    println!(
        "  physics only:              {without:>8.0} steps/s  ({:.3} ms/step)",
        1e3 / without
    );
    println!(
        "  physics + 2 cameras {size}x{size}: {with:>8.0} steps/s  ({:.3} ms/step)",
        1e3 / with
    );
    println!(
        "  rendering costs {:.1}x; real time is 10 steps/s, so {:.0}x faster than real time with cameras",
        without / with,
        with / 10.0
    );
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Decisions timed by `bench learner` (each a few milliseconds).
const DECISION_REPS: usize = 50;

fn bench_learner(args: &BenchArgs) -> Result<()> {
    use expo_algos::expo_ft::{ChunkBatch, ExpoFt, ExpoFtConfig, Layout};
    use expo_core::{EpisodeKind, EpisodeMeta};
    use expo_replay::{ReplayBuffer, SampleFrom};
    use rand::SeedableRng;

    let cfg = CubePickConfig {
        image_size: args.image_size,
        ..CubePickConfig::default()
    };
    let mut env = CubePick::new(cfg)?;
    let mut buffer = ReplayBuffer::in_memory();
    for i in 0..10u64 {
        let mut expert = ScriptedExpert::new(0.1, i)?;
        let meta = EpisodeMeta {
            id: i,
            task: "cube-pick".into(),
            kind: EpisodeKind::Demonstration,
            seed: i,
            actor: None,
        };
        buffer.insert(expo_sim::expert_episode(&mut env, &mut expert, meta)?)?;
    }
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    // C = 8, the paper's Cube Pick value and the shapes of the JAX reference
    // round the figures were compared with (the default is 4 now; the round's
    // FLOPs differ by under 1%).
    let mut agent_cfg = ExpoFtConfig {
        replan: 8,
        ..ExpoFtConfig::default()
    };
    agent_cfg.critic_encoder.image.conv_bf16 = args.conv_bf16;
    agent_cfg.base.encoder.image.conv_bf16 = args.conv_bf16;
    let spec = agent_cfg.chunk_spec();
    let cameras = layout.cameras.clone();
    let mut agent = ExpoFt::new(agent_cfg.clone(), layout, 0, tch::Device::Cpu)?;
    // Under torchrun's variables (WORLD_SIZE, RANK, MASTER_ADDR,
    // MASTER_PORT) the ranks learn data-parallel over a Gloo group: each
    // round is one of batch WORLD_SIZE x 64.
    let rendezvous = expo_dist::Rendezvous::from_env()?;
    if let Some(r) = &rendezvous {
        let group = expo_dist::ProcessGroup::new(r, std::time::Duration::from_secs(600))?;
        agent.join_group(std::sync::Arc::new(group), 0)?;
    }
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(rendezvous.as_ref().map_or(0, |r| r.rank as u64));
    let batch = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| {
        let starts = buffer.sample_starts(n, SampleFrom::All, rng)?;
        let ts = starts
            .iter()
            .map(|s| buffer.chunk(*s, &spec))
            .collect::<Result<Vec<_>, _>>()?;
        ChunkBatch::from_transitions(&ts, &cameras, tch::Device::Cpu)
    };
    let reps = 5;
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        f()?; // warm-up
        let mut v = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            f()?;
            v.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(v))
    };
    let n = agent_cfg.batch_size;
    let assemble = time(&mut || {
        batch(&mut rng, n)?;
        Ok(())
    })?;
    let b = batch(&mut rng, n)?;
    let sft = time(&mut || {
        agent.sft_step(&b)?;
        Ok(())
    })?;
    let obs = env.reset(0)?;
    // Decisions are short: more repetitions, and the parts of the median one.
    let mut decisions = Vec::new();
    agent.act(&obs)?; // warm-up
    for _ in 0..DECISION_REPS {
        agent.act(&obs)?;
        decisions.push(agent.last_decision_timings().clone());
    }
    decisions.sort_by(|a, b| a.total().total_cmp(&b.total()));
    let d = decisions[decisions.len() / 2].clone();
    let act = d.total();
    // A published copy: what actors, replicas and evaluations act with.
    let mut published = agent.acting_copy(0)?;
    let mut copy_decisions = Vec::new();
    expo_algos::Policy::act(&mut published, &obs)?; // warm-up
    for _ in 0..DECISION_REPS {
        expo_algos::Policy::act(&mut published, &obs)?;
        copy_decisions.push(published.last_decision_timings().clone());
    }
    copy_decisions.sort_by(|a, b| a.total().total_cmp(&b.total()));
    let pd = copy_decisions[copy_decisions.len() / 2].clone();
    let mut parts = Vec::new();
    let round = time(&mut || {
        agent.update(|r, n, _| batch(r, n))?;
        parts.push(agent.last_round_timings().clone());
        Ok(())
    })?;
    // The parts of the median round (by total), measured inside it.
    parts.sort_by(|a, b| a.total().total_cmp(&b.total()));
    let p = parts[parts.len() / 2].clone();
    println!(
        "learner, default nets (critic 10x3x256 + encoder {:?}x{}, flow 3x256, edit 3x256), \
         batch {n}, two {size}x{size} cameras, {threads} libtorch threads, convolutions in {conv}, \
         median of {reps}",
        agent_cfg.critic_encoder.image.stage_depths,
        agent_cfg.critic_encoder.image.filters,
        size = args.image_size,
        threads = tch::get_num_threads(),
        conv = if args.conv_bf16 {
            "bfloat16"
        } else {
            "float32"
        },
    );
    if let Some(r) = &rendezvous {
        println!(
            "  data-parallel rank {} of {} (Gloo, {}:{}): every figure below is this rank's; \
             a round's batch is {} x {n}",
            r.rank, r.world, r.addr, r.port, r.world
        );
    }
    println!("  batch assembly (64 chunk transitions -> tensors): {assemble:>8.1} ms");
    println!("  SFT step (flow-matching, batch 64):               {sft:>8.1} ms");
    println!(
        "  update round (UTD {}: critic x{} + base x{} + edit + alpha): {round:>8.1} ms",
        agent_cfg.utd, agent_cfg.utd, agent_cfg.base_steps
    );
    println!(
        "  OTF decision ({}+{} candidates, {} Euler steps):    {act:>8.2} ms",
        agent_cfg.num_samples, agent_cfg.num_samples, agent_cfg.flow_steps
    );
    println!(
        "  OTF decision of a published copy (actors, evaluation): {:>8.2} ms",
        pd.total()
    );
    for (whose, d) in [("the agent's", &d), ("a published copy's", &pd)] {
        println!("  where {whose} decision goes (median of {DECISION_REPS}, ms and share):");
        let encoders = if d.fused_encoders {
            "base + critic encoders, fused"
        } else {
            "base + critic encoders, one by one"
        };
        let parts = [
            ("observation -> tensors", d.input),
            (encoders, d.encoders),
            ("N flow samples", d.propose),
            ("edits, 2N candidates' Q heads, choice", d.edit_and_score),
            ("chunk read back", d.output),
        ];
        for (name, ms) in parts {
            print_share(name, ms, d.total(), 2);
        }
    }
    let flops = Flops::of(&agent, &agent_cfg, args.image_size);
    let peak = cpu_peak_flops(i64::from(tch::get_num_threads()));
    let rate = |f: f64, ms: f64| f / (ms * 1e-3);
    println!("  FLOPs counted from the shapes (convolutions and Linears; 2 per multiply-add):");
    println!(
        "    update round {:.1} GFLOP: {:.1} GFLOP/s; decision {:.1} MFLOP: {:.2} GFLOP/s",
        flops.round * 1e-9,
        rate(flops.round, round) * 1e-9,
        flops.decision * 1e-6,
        rate(flops.decision, act) * 1e-9,
    );
    match peak {
        Some((p, how)) => println!(
            "    float32 peak {:.0} GFLOP/s ({how}): round at {:.1}%, decision at {:.2}%",
            p * 1e-9,
            100.0 * rate(flops.round, round) / p,
            100.0 * rate(flops.decision, act) / p,
        ),
        None => println!("    float32 peak: unknown on this machine (no /proc/cpuinfo)"),
    }
    println!("  where a round goes (median round, ms and share):");
    for (name, ms) in [
        ("batch assembly", p.assembly),
        ("augmentation", p.augment),
        ("TD target: encoders on s'", p.td_encoders),
        ("TD target: N base samples", p.td_propose),
        (
            "TD target: edits, 2N candidates scored, winner valued",
            p.td_score,
        ),
        (
            "critic forward (encoder s, Q heads, loss)",
            p.critic_forward,
        ),
        ("critic backward", p.critic_backward),
        ("critic Adam + Polyak", p.critic_optimiser),
        ("base steps (forward, backward, Adam)", p.base),
        ("edit + temperature steps", p.edit),
    ] {
        print_share(name, ms, p.total(), 1);
    }
    Ok(())
}

/// One row of a "where the time goes" table: milliseconds and share.
fn print_share(name: &str, ms: f64, total: f64, decimals: usize) {
    println!(
        "    {name:<56} {ms:>8.decimals$}  {:>5.1}%",
        100.0 * ms / total.max(1e-9)
    );
}

/// FLOPs of one update round and one decision, counted from the networks'
/// shapes: every convolution at its output size (see
/// `EncoderConfig::conv_flops`) and every Linear (2 x its weight's elements
/// per row, read off the var stores); backward passes count twice their
/// forward. Elementwise work (norms, activations, Adam, augmentation) is
/// not counted, so the achieved rate is a lower bound.
struct Flops {
    round: f64,
    decision: f64,
}

impl Flops {
    fn of(
        agent: &expo_algos::expo_ft::ExpoFt,
        cfg: &expo_algos::expo_ft::ExpoFtConfig,
        size: u32,
    ) -> Self {
        let stores: std::collections::BTreeMap<&str, &tch::nn::VarStore> =
            agent.var_stores().into_iter().collect();
        let linears = |store: &str, keep: &dyn Fn(&str) -> bool| -> f64 {
            stores[store]
                .variables()
                .iter()
                .filter(|(k, t)| k.ends_with("weight") && (2..=3).contains(&t.dim()) && keep(k))
                .map(|(_, t)| 2.0 * t.numel() as f64)
                .sum()
        };
        let cams = agent.layout().cameras.len() as f64;
        let img = i64::from(size);
        // Per observation (row) of each network's forward pass.
        let critic_encoder =
            cams * cfg.critic_encoder.image.conv_flops(img, img) + linears("encoder", &|_| true);
        let base_encoder = cams * cfg.base.encoder.image.conv_flops(img, img)
            + linears("base", &|k| k.contains("encoder"));
        let velocity = linears("base", &|k| !k.contains("encoder"));
        let heads = linears("critic", &|_| true); // every member
        let member = heads / cfg.critic.members as f64;
        let edit = linears("edit", &|_| true);
        let (b, n) = (cfg.batch_size as f64, cfg.num_samples as f64);
        let (steps, k) = (cfg.flow_steps as f64, cfg.target_subsample as f64);
        // At one state: encoders, N flow samples, N edits, 2N candidates
        // scored by the choosing members, the winner by the valuing ones.
        let proposals = critic_encoder + base_encoder + n * steps * velocity + n * edit;
        let decision = proposals + 2.0 * n * k * member;
        let td_target = b * (proposals + 2.0 * n * k * member + k * member);
        let critic = 3.0 * b * (critic_encoder + heads);
        let edit_step = 3.0 * b * (edit + heads);
        let base = 3.0 * b * cfg.base_steps as f64 * (base_encoder + velocity);
        Self {
            round: cfg.utd as f64 * (td_target + critic) + edit_step + base,
            decision,
        }
    }
}

/// The nominal float32 peak of `threads` cores: clock x SIMD lanes x 2
/// (fused multiply-add) x 2 FMA units, from /proc/cpuinfo.
fn cpu_peak_flops(threads: i64) -> Option<(f64, String)> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz = info
        .lines()
        .filter(|l| l.starts_with("cpu MHz"))
        .filter_map(|l| l.split(':').nth(1)?.trim().parse::<f64>().ok())
        .fold(0.0, f64::max);
    let flags = info.lines().find(|l| l.starts_with("flags"))?;
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let (lanes, isa) = if has("avx512f") {
        (16.0, "AVX-512")
    } else if has("avx2") && has("fma") {
        (8.0, "AVX2 + FMA")
    } else {
        (4.0, "SSE")
    };
    if mhz <= 0.0 {
        return None;
    }
    let per_core = mhz * 1e6 * lanes * 2.0 * 2.0;
    Some((
        per_core * threads as f64,
        format!(
            "{threads} cores x {:.2} GHz x {isa} x 2 FMA units",
            mhz / 1e3
        ),
    ))
}
