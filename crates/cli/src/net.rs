//! `expo-ft serve` and `expo-ft act`: the learner server and a remote actor.

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use expo_learner::actor::{build_device, Actor, DeviceKind, EpisodeOutcome};
use expo_learner::TrainConfig;
use expo_serve::{
    fingerprint, ActorOptions, RemoteLink, Replica, ReplicaOptions, ServeOptions, Server,
};

#[derive(Args)]
pub struct ServeArgs {
    /// Training config (TOML); the built-in cube-pick preset when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory: replay, checkpoint, metrics, curves.
    #[arg(long, default_value = "runs/serve")]
    pub out: PathBuf,
    /// Continue the run in --out (models, optimisers, every stored step).
    #[arg(long)]
    pub resume: bool,
    /// Address to listen on; anything but loopback needs --api-key.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Clients must send `Authorization: Api-Key <key>` (or set EXPO_FT_API_KEY).
    #[arg(long, env = "EXPO_FT_API_KEY")]
    pub api_key: Option<String>,
    /// Seconds of silence after which a peer counts as dead.
    #[arg(long, default_value_t = 5.0)]
    pub dead_after: f64,
    /// Seconds a vanished actor has to come back before its open episode
    /// is stored as truncated.
    #[arg(long, default_value_t = 30.0)]
    pub actor_grace: f64,
    /// Keep serving inference (the openpi route) after the run is done.
    #[arg(long)]
    pub keep_serving: bool,
    /// Connections served at once; more are answered HTTP 503.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// With --resume: move episode files damaged past a torn write to
    /// replay/quarantine/ (every byte kept) and go on without them.
    #[arg(long, requires = "resume")]
    pub quarantine_damaged: bool,
    #[arg(long)]
    pub quiet: bool,
    /// `learner` (the default: the trainer itself) or `inference`: a
    /// replica that holds an acting copy, takes the learner's weights after
    /// each round, answers `/` and `/actor` itself and forwards the actors'
    /// steps to the learner (`--learner`). It keeps no run directory.
    #[arg(long, value_enum, default_value_t = Role::Learner)]
    pub role: Role,
    /// With `--role inference`: the learner, `ws://host:port` (the API key,
    /// when set, is sent to it as well).
    #[arg(long, required_if_eq("role", "inference"))]
    pub learner: Option<String>,
    /// With `--role inference`: the replica's name in the learner's log.
    #[arg(long, default_value = "replica-0")]
    pub name: String,
    /// With `--role inference`: seconds between asking the learner for
    /// newer weights.
    #[arg(long, default_value_t = 0.5)]
    pub poll_every: f64,
    /// With `--role inference`: seeds the replica's acting RNG (replicas
    /// beside each other should differ).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Which part of a deployment `expo-ft serve` is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    Learner,
    Inference,
}

fn load_config(path: &Option<PathBuf>) -> Result<TrainConfig> {
    Ok(match path {
        Some(p) => TrainConfig::from_file(p)?,
        None => TrainConfig::default(),
    })
}

fn seconds(s: f64, what: &str) -> Result<std::time::Duration> {
    if !(s.is_finite() && s > 0.0) {
        bail!("{what} must be a positive number of seconds, got {s}");
    }
    Ok(std::time::Duration::from_secs_f64(s))
}

/// The listening side both roles share.
fn serve_options(args: &ServeArgs) -> Result<ServeOptions> {
    let mut opts = ServeOptions::loopback(args.port);
    opts.bind = SocketAddr::new(args.host, args.port);
    opts.api_key = args.api_key.clone();
    opts.dead_after = seconds(args.dead_after, "--dead-after")?;
    opts.actor_grace = seconds(args.actor_grace, "--actor-grace")?;
    opts.exit_when_done = !args.keep_serving;
    if args.max_connections == 0 {
        bail!("--max-connections must be at least 1");
    }
    opts.max_connections = args.max_connections;
    Ok(opts)
}

/// `serve --role inference`: the replica, its policy built from the
/// learner's config (weights from the learner before the first decision).
fn serve_replica(args: &ServeArgs, learner: &str) -> Result<()> {
    if args.resume || args.quarantine_damaged {
        bail!("--resume and --quarantine-damaged are the learner's: a replica keeps no run");
    }
    if !learner.starts_with("ws://") {
        bail!("--learner {learner} must be a ws://host:port URL");
    }
    let cfg = load_config(&args.config)?;
    cfg.validate()?;
    let env = expo_learner::task::make_env(&cfg)?;
    let (spec, act) = (env.observation_spec().clone(), env.action_spec().clone());
    let layout = expo_algos::expo_ft::Layout::new(&spec, &act);
    let agent = expo_learner::train::make_expo_ft(&cfg, layout)?;
    let policy = expo_algos::Agent::acting_copy(&agent, args.seed)?;
    drop(agent);
    let mut opts = ReplicaOptions::loopback(args.port, learner);
    opts.serve = serve_options(args)?;
    opts.learner_api_key = args.api_key.clone();
    opts.name = args.name.clone();
    opts.poll_every = seconds(args.poll_every, "--poll-every")?;
    let replica = Replica::bind(policy, &cfg, spec, act.dim(), opts)?;
    let addr = replica.local_addr()?;
    eprintln!(
        "inference replica on ws://{addr}: / (openpi inference), /actor (forwarded to \
         {learner}); weights from {learner}/weights"
    );
    replica.run()?;
    Ok(())
}

pub fn serve(args: &ServeArgs) -> Result<()> {
    if expo_dist::Rendezvous::from_env()?.is_some_and(|r| r.world > 1) {
        anyhow::bail!(
            "serve runs as one process (WORLD_SIZE > 1 is set): a data-parallel learner is \
             `expo-ft train` under torchrun's variables, each rank with its own actor; put \
             inference replicas (`serve --role inference`) in front of a learner for more robots"
        );
    }
    if args.role == Role::Inference {
        let learner = args
            .learner
            .as_deref()
            .context("--role inference needs --learner ws://HOST:PORT")?;
        return serve_replica(args, learner);
    }
    let cfg = load_config(&args.config)?;
    let trainer = crate::train::open_run(
        cfg,
        &args.out,
        crate::train::Opening {
            resume: args.resume,
            config_given: args.config.is_some(),
            quarantine_damaged: args.quarantine_damaged,
            progress: !args.quiet,
        },
        &expo_learner::train::make_expo_ft,
    )?;
    let server = Server::bind(trainer, serve_options(args)?)?;
    let addr = server.local_addr()?;
    eprintln!(
        "serving on ws://{addr}: / (openpi inference), /actor (expo-ft act --server ws://{addr}), \
         /weights (expo-ft serve --role inference --learner ws://{addr})"
    );
    server.run()?;
    eprintln!("run finished; files in {}", args.out.display());
    Ok(())
}

#[derive(Args)]
pub struct ActArgs {
    /// The server, `ws://host:port`.
    #[arg(long, default_value = "ws://127.0.0.1:8000")]
    pub server: String,
    /// The task to act on (a built-in simulator); the config must train on it.
    #[arg(long, value_enum, default_value_t = crate::Task::CubePick)]
    pub task: crate::Task,
    /// The server's training config (task, chunking and the simulated
    /// human must match); the built-in preset when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// This actor's name (unique per server; a reconnect under the same
    /// name re-joins its open episode).
    #[arg(long, default_value = "sim-0")]
    pub actor: String,
    /// Seeds this actor's episodes (different actors, different episodes).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The actor's first episode number at least (the server's next number
    /// for this actor wins when larger, so a restart needs no flag).
    #[arg(long, default_value_t = 0)]
    pub first_episode: u64,
    /// Stop after this many episodes (default: until the server's run ends).
    #[arg(long)]
    pub episodes: Option<u64>,
    #[arg(long, env = "EXPO_FT_API_KEY")]
    pub api_key: Option<String>,
    /// Who intervenes (overrides `[actor.device] kind`): the scripted
    /// `expert`, the `keyboard` in this terminal, a `spacemouse`, a
    /// `gamepad`, or `none`.
    #[arg(long, value_enum)]
    pub device: Option<DeviceArg>,
    /// The device node (`/dev/hidrawN`, `/dev/input/jsN`).
    #[arg(long)]
    pub device_path: Option<PathBuf>,
    /// Replay a recorded device stream instead of reading the device.
    #[arg(long)]
    pub device_replay: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum DeviceArg {
    Expert,
    Keyboard,
    Spacemouse,
    Gamepad,
    None,
}

impl From<DeviceArg> for DeviceKind {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::Expert => DeviceKind::Expert,
            DeviceArg::Keyboard => DeviceKind::Keyboard,
            DeviceArg::Spacemouse => DeviceKind::Spacemouse,
            DeviceArg::Gamepad => DeviceKind::Gamepad,
            DeviceArg::None => DeviceKind::None,
        }
    }
}

pub fn act(args: &ActArgs) -> Result<()> {
    let cfg = load_config(&args.config)?;
    let task = expo_learner::task::task_name(&cfg);
    if cfg.gym.is_none() && task != args.task.name() {
        anyhow::bail!(
            "--task {} but the config trains on {task}: pass the server's config \
             (configs/train-insert.toml for insert, configs/train-pool-shot.toml for \
             pool-shot)",
            args.task.name()
        );
    }
    let mut opts = ActorOptions::new(
        &args.server,
        &args.actor,
        &fingerprint(&cfg),
        cfg.agent.replan,
    );
    opts.api_key = args.api_key.clone();
    let mut link = RemoteLink::connect(opts, args.first_episode)
        .with_context(|| format!("connecting to {}", args.server))?;
    let env = expo_learner::task::make_env(&cfg)?;
    let mut device_cfg = cfg.actor.device.clone();
    if let Some(d) = args.device {
        device_cfg.kind = d.into();
    }
    if let Some(p) = &args.device_path {
        device_cfg.path = Some(p.clone());
    }
    if let Some(p) = &args.device_replay {
        device_cfg.replay = Some(p.clone());
    }
    let device = build_device(&device_cfg, &cfg.human, args.seed).context("the device")?;
    eprintln!(
        "actor {}: interventions from the {}",
        args.actor,
        device.name()
    );
    let mut actor = Actor::new(env, &cfg.actor, device, args.seed)?;
    let mut done = 0u64;
    while args.episodes.is_none_or(|n| done < n) {
        match actor.run_episode(&mut link) {
            Ok(EpisodeOutcome::EStopped) => {
                eprintln!(
                    "actor {}: e-stop: halted, episode stored as cut short",
                    args.actor
                );
                break;
            }
            Ok(_) => done += 1,
            Err(_) if link.finished() => break,
            Err(e) => return Err(e).context("acting"),
        }
    }
    eprintln!(
        "actor {}: {done} episodes, {} steps acknowledged, {} reconnects, {} steps the server \
         already held after a reconnect",
        args.actor, link.acknowledged, link.reconnects, link.already_held
    );
    Ok(())
}
