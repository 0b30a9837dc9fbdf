//! The training run's config: one TOML file, every section typed, unknown
//! fields rejected. Presets per task live in `configs/`.

use std::path::Path;

use expo_algos::expo_ft::ExpoFtConfig;
use expo_algos::{Algorithm, SacConfig};
use expo_sim::{CubePickConfig, HumanConfig, InsertConfig, PoolShotConfig};
use serde::{Deserialize, Serialize};

use crate::actor::ActorConfig;
use crate::LearnerError;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Seeds networks, sampling, env episodes and the simulated human.
    pub seed: u64,
    /// Where the networks live and learn: `"cpu"`, `"cuda"` (device 0) or
    /// `"cuda:N"`.
    pub device: ComputeDevice,
    /// Where the acting copies live (the policy that drives the robots and
    /// the evaluations), when not `device`: e.g. `device = "cuda:0"`,
    /// `acting_device = "cuda:1"`. The weights that train are copied there
    /// after every update round; frozen base weights once.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acting_device: Option<ComputeDevice>,
    /// The method: `"expo-ft"` (the default), or one of the paper's RL
    /// baselines, `"hil-serl"` or `"dsrl"` (`expo_algos::sac`), which take
    /// what they share with EXPO-FT from `[agent]` and the rest from `[sac]`.
    #[serde(skip_serializing_if = "is_default")]
    pub algorithm: Algorithm,
    pub task: CubePickConfig,
    pub demos: DemoConfig,
    pub sft: SftConfig,
    pub online: OnlineConfig,
    pub eval: EvalConfig,
    pub human: HumanConfig,
    pub agent: ExpoFtConfig,
    /// The SAC baselines' own settings (unused by EXPO-FT).
    #[serde(skip_serializing_if = "is_default")]
    pub sac: SacConfig,
    /// The actor: intervention device, hand-back, safety clamps.
    pub actor: ActorConfig,
    /// Train on a gymnasium env through the bridge instead of cube-pick
    /// (`[task]` is then unused).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gym: Option<crate::task::GymTask>,
    /// Train on the built-in insert task instead of cube-pick (`[task]` is
    /// then unused; configs/train-insert.toml is its preset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub insert: Option<InsertConfig>,
    /// Train on the built-in pool-shot task instead of cube-pick (`[task]`
    /// is then unused; configs/train-pool-shot.toml is its preset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pool_shot: Option<PoolShotConfig>,
    /// Data-parallel runs (`expo-ft train` under torchrun's variables):
    /// how long a rank waits for the others.
    #[serde(skip_serializing_if = "is_default")]
    pub dist: crate::dist::DistConfig,
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

/// A tensor device: `"cpu"`, `"cuda"` (device 0) or `"cuda:N"`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ComputeDevice {
    #[default]
    Cpu,
    Cuda(usize),
}

impl ComputeDevice {
    /// The libtorch device; that CUDA device must be there.
    pub fn tch(self) -> Result<tch::Device, crate::LearnerError> {
        match self {
            ComputeDevice::Cpu => Ok(tch::Device::Cpu),
            ComputeDevice::Cuda(i) if tch::Cuda::is_available() => {
                let n = tch::Cuda::device_count();
                if (i as i64) < n {
                    Ok(tch::Device::Cuda(i))
                } else {
                    Err(crate::LearnerError::Config(format!(
                        "device \"{self}\" but libtorch sees {n} CUDA device(s)"
                    )))
                }
            }
            ComputeDevice::Cuda(_) => Err(crate::LearnerError::Config(format!(
                "device \"{self}\" but libtorch sees no CUDA device (a CPU build of libtorch, \
                 or no GPU here)"
            ))),
        }
    }
}

impl std::fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Cuda(0) => f.write_str("cuda"),
            ComputeDevice::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

impl std::str::FromStr for ComputeDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("expected \"cpu\", \"cuda\" or \"cuda:N\", got {s:?}");
        match s {
            "cpu" => Ok(ComputeDevice::Cpu),
            "cuda" => Ok(ComputeDevice::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(ComputeDevice::Cuda)
                .ok_or_else(bad),
        }
    }
}

impl Serialize for ComputeDevice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for ComputeDevice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemoConfig {
    /// Scripted-expert demonstrations recorded before SFT.
    pub episodes: usize,
    /// The expert's action noise while demonstrating.
    pub noise: f32,
    /// Demonstrations from a LeRobotDataset v3.0 directory instead of the
    /// scripted expert (`expo-ft train --demos lerobot:DIR`): every episode
    /// of it, cameras resized to the task's; `episodes` and `noise` are
    /// then unused.
    pub lerobot: Option<std::path::PathBuf>,
    /// Which features become cameras, state and action (a TOML file of
    /// `expo_lerobot::Mapping`); LeRobot's usual names when absent.
    pub lerobot_map: Option<std::path::PathBuf>,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            episodes: 10,
            noise: 0.1,
            lerobot: None,
            lerobot_map: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SftConfig {
    /// Flow-matching steps of the base policy on the demonstrations.
    pub steps: usize,
}

impl Default for SftConfig {
    fn default() -> Self {
        Self { steps: 1500 }
    }
}

/// When update rounds run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "kebab-case")]
pub enum Schedule {
    /// `rounds` update rounds after every episode (the paper's default).
    PerEpisode { rounds: usize },
    /// One update round every `every` env steps, during the episode.
    PerStep { every: usize },
    /// `rounds` update rounds after every `episodes` episodes.
    EveryEpisodes { episodes: usize, rounds: usize },
    /// Update rounds on their own thread while acting goes on; decisions
    /// use the newest published weights. At most one round per `every`
    /// online env steps (the per-step budget, without the wait).
    Async { every: usize },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineConfig {
    /// Online env steps of the whole run.
    pub steps: u64,
    pub schedule: Schedule,
    /// Stop early once an evaluation succeeds on every trial.
    pub stop_when_perfect: bool,
    /// Update rounds start once this many online episodes are stored (the
    /// authors' 10); the schedule counts its steps from there.
    pub updates_after_episodes: u64,
}

impl Default for OnlineConfig {
    fn default() -> Self {
        Self {
            steps: 8_000,
            schedule: Schedule::PerStep { every: 25 },
            stop_when_perfect: false,
            updates_after_episodes: 10,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Trials per evaluation (no interventions).
    pub trials: usize,
    /// Evaluate every this many online steps (and at the start and the end).
    pub every: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            trials: 30,
            every: 1000,
        }
    }
}

impl TrainConfig {
    /// A run of seconds for tests and smoke checks: 16x16 cameras,
    /// 24-tick episodes, 2 demonstrations, 3 SFT steps, one update round
    /// per episode of 2 minibatches of 4, nets of width 16 or less.
    pub fn tiny() -> Self {
        let mut cfg = Self::default();
        cfg.make_tiny();
        cfg
    }

    /// Shrinks this config to [`TrainConfig::tiny`]'s sizes, keeping its
    /// task (`expo-ft suite --smoke`).
    pub fn make_tiny(&mut self) {
        let cfg = self;
        cfg.task.image_size = 16;
        cfg.task.time_limit = 24;
        if let Some(insert) = &mut cfg.insert {
            insert.image_size = 16;
            insert.time_limit = 24;
        }
        if let Some(pool) = &mut cfg.pool_shot {
            pool.image_size = 16;
            pool.time_limit = 80;
        }
        cfg.demos.episodes = 2;
        cfg.sft.steps = 3;
        cfg.online.steps = cfg.online.steps.min(200);
        cfg.online.schedule = Schedule::PerEpisode { rounds: 1 };
        cfg.online.updates_after_episodes = 0;
        cfg.eval.trials = 1;
        cfg.eval.every = 40;
        let a = &mut cfg.agent;
        a.horizon = 4;
        a.replan = a.replan.min(4);
        a.num_samples = 2;
        a.utd = 2;
        a.batch_size = 4;
        a.base_steps = a.base_steps.min(8);
        a.flow_steps = 2;
        a.critic.members = 2;
        a.critic.hidden = vec![16];
        a.edit.hidden = vec![16];
        a.critic_encoder.image.filters = 4;
        a.critic_encoder.image.out_dim = 8;
        a.critic_encoder.proprio_dim_out = 8;
        a.base.horizon = 4;
        a.base.hidden = vec![16];
        a.base.encoder = a.critic_encoder.clone();
    }

    pub fn from_file(path: &Path) -> Result<Self, LearnerError> {
        let text = std::fs::read_to_string(path).map_err(|e| LearnerError::Io {
            what: format!("read config {}", path.display()),
            source: e,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            LearnerError::Config(m) => LearnerError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    pub fn from_toml(text: &str) -> Result<Self, LearnerError> {
        let cfg: Self = toml::from_str(text).map_err(|e| LearnerError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> Result<String, LearnerError> {
        toml::to_string_pretty(self).map_err(|e| LearnerError::Config(e.to_string()))
    }

    pub fn validate(&self) -> Result<(), LearnerError> {
        self.task
            .validate()
            .map_err(|e| LearnerError::Config(format!("task: {e}")))?;
        if let Some(insert) = &self.insert {
            insert
                .validate()
                .map_err(|e| LearnerError::Config(format!("insert: {e}")))?;
        }
        if let Some(pool) = &self.pool_shot {
            pool.validate()
                .map_err(|e| LearnerError::Config(format!("pool_shot: {e}")))?;
        }
        let chosen: Vec<&str> = [
            ("[insert]", self.insert.is_some()),
            ("[pool_shot]", self.pool_shot.is_some()),
            ("[gym]", self.gym.is_some()),
        ]
        .into_iter()
        .filter_map(|(name, set)| set.then_some(name))
        .collect();
        if chosen.len() > 1 {
            return Err(LearnerError::Config(format!(
                "{} each choose the task: give one of them",
                chosen.join(" and ")
            )));
        }
        self.human
            .validate()
            .map_err(|e| LearnerError::Config(format!("human: {e}")))?;
        self.dist.validate()?;
        self.agent
            .validate()
            .map_err(|e| LearnerError::Config(format!("agent: {e}")))?;
        let bad = |m: &str| Err(LearnerError::Config(m.to_string()));
        if self.algorithm != Algorithm::ExpoFt {
            self.sac
                .validate()
                .map_err(|e| LearnerError::Config(format!("{}: {e}", self.algorithm)))?;
        }
        if self.algorithm == Algorithm::HilSerl && self.sft.steps > 0 {
            return bad(
                "algorithm = \"hil-serl\" trains from scratch (RLPD) and takes no imitation \
                 steps: set sft.steps = 0 (the demonstrations still fill half of every critic \
                 batch)",
            );
        }
        if self.demos.episodes == 0 && self.demos.lerobot.is_none() {
            return bad(
                "demos.episodes must be at least 1 (or demos.lerobot a dataset): SFT needs \
                 demonstrations",
            );
        }
        if self.demos.lerobot_map.is_some() && self.demos.lerobot.is_none() {
            return bad("demos.lerobot_map is set without demos.lerobot");
        }
        if self.eval.trials == 0 || self.eval.every == 0 {
            return bad("eval.trials and eval.every must be at least 1");
        }
        match self.online.schedule {
            Schedule::PerEpisode { rounds: 0 } | Schedule::EveryEpisodes { rounds: 0, .. } => {
                bad("online.schedule.rounds must be at least 1")
            }
            Schedule::PerStep { every: 0 }
            | Schedule::Async { every: 0 }
            | Schedule::EveryEpisodes { episodes: 0, .. } => {
                bad("online.schedule.every / episodes must be at least 1")
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use expo_algos::expo_ft::BaseData;

    #[test]
    fn the_shipped_preset_is_the_default() {
        let text = include_str!("../../../configs/train-cube-pick.toml");
        assert_eq!(
            TrainConfig::from_toml(text).unwrap(),
            TrainConfig::default()
        );
    }

    /// Parses an ablation preset and checks that putting back the default's
    /// values of its one setting (`restore`) gives the default; returns the
    /// preset for checks of that setting.
    fn preset_differing_only_in(
        text: &str,
        restore: impl Fn(&mut TrainConfig, &TrainConfig),
    ) -> TrainConfig {
        differing_from_only_in(&TrainConfig::default(), text, restore)
    }

    /// Parses `text` and asserts that `restore`, which copies the settings
    /// it changes back from `base`, makes it `base`.
    fn differing_from_only_in(
        base: &TrainConfig,
        text: &str,
        restore: impl Fn(&mut TrainConfig, &TrainConfig),
    ) -> TrainConfig {
        let preset = TrainConfig::from_toml(text).unwrap();
        let mut back = preset.clone();
        restore(&mut back, base);
        assert_eq!(&back, base);
        preset
    }

    #[test]
    fn each_ablation_preset_differs_from_the_default_in_its_one_setting() {
        let default = TrainConfig::default();
        let fading = preset_differing_only_in(
            include_str!("../../../configs/ablations/fading-human.toml"),
            |c, d| c.human.mode = d.human.mode,
        );
        assert_eq!(fading.human.mode, expo_sim::HumanMode::Fading);
        let lifted = preset_differing_only_in(
            include_str!("../../../configs/ablations/adaptive-lifted.toml"),
            |c, d| c.human.hand_back = d.human.hand_back,
        );
        assert_eq!(lifted.human.hand_back, expo_sim::HandBack::Lifted);
        let watch = preset_differing_only_in(
            include_str!("../../../configs/ablations/watch-always.toml"),
            |c, d| c.human.watch = d.human.watch,
        );
        assert_eq!(watch.human.watch, expo_sim::Watch::Always);
        assert_eq!(default.human.watch, expo_sim::Watch::RecentFailures);
        let rate = preset_differing_only_in(
            include_str!("../../../configs/ablations/rate-40.toml"),
            |c, d| {
                c.online.schedule = d.online.schedule.clone();
                c.online.updates_after_episodes = d.online.updates_after_episodes;
            },
        );
        assert_eq!(rate.online.schedule, Schedule::PerStep { every: 40 });
        assert_eq!(rate.online.updates_after_episodes, 0);
        let terminal = preset_differing_only_in(
            include_str!("../../../configs/ablations/timeout-terminal.toml"),
            |c, d| c.agent.timeout = d.agent.timeout,
        );
        assert_eq!(terminal.agent.timeout, expo_replay::Timeout::Terminal);
        assert_eq!(default.agent.timeout, expo_replay::Timeout::Bootstrap);
        let camera = preset_differing_only_in(
            include_str!("../../../configs/ablations/camera-96.toml"),
            |c, d| c.task.image_size = d.task.image_size,
        );
        assert_eq!((camera.task.image_size, default.task.image_size), (96, 64));
        let stem3 = preset_differing_only_in(
            include_str!("../../../configs/ablations/camera-96-stem3.toml"),
            |c, d| {
                c.task.image_size = d.task.image_size;
                c.agent.critic_encoder.image = d.agent.critic_encoder.image.clone();
                c.agent.base.encoder.image = d.agent.base.encoder.image.clone();
            },
        );
        for image in [
            &stem3.agent.critic_encoder.image,
            &stem3.agent.base.encoder.image,
        ] {
            assert_eq!((image.stem_kernel, image.stem_stride), (5, 3));
            // 96x96 through the 5x5 stride-3 stem lands on the default's 32x32
            // map, so the stages cost what they cost at 64x64: only the stem
            // (2 x 5x5x3x16 against 2 x 3x3x3x16 multiply-adds per output) differs.
            let stem = |k: f64| 2.0 * k * k * 3.0 * 16.0 * 32.0 * 32.0;
            let default_image = &default.agent.critic_encoder.image;
            assert_eq!(
                image.conv_flops(96, 96) - stem(5.0),
                default_image.conv_flops(64, 64) - stem(3.0)
            );
        }
        assert_eq!(stem3.task.image_size, 96);
        let bf16 = preset_differing_only_in(
            include_str!("../../../configs/ablations/conv-bf16.toml"),
            |c, d| {
                c.agent.critic_encoder.image.conv_bf16 = d.agent.critic_encoder.image.conv_bf16;
                c.agent.base.encoder.image.conv_bf16 = d.agent.base.encoder.image.conv_bf16;
            },
        );
        assert!(
            bf16.agent.critic_encoder.image.conv_bf16 && bf16.agent.base.encoder.image.conv_bf16
        );
        assert!(!default.agent.critic_encoder.image.conv_bf16);
        let n_step = preset_differing_only_in(
            include_str!("../../../configs/ablations/n-step-3.toml"),
            |c, d| c.agent.n_step = d.agent.n_step,
        );
        assert_eq!((n_step.agent.n_step, default.agent.n_step), (3, 1));
        let base_data = preset_differing_only_in(
            include_str!("../../../configs/ablations/base-demos-and-human.toml"),
            |c, d| c.agent.base_data = d.agent.base_data,
        );
        assert_eq!(base_data.agent.base_data, BaseData::DemosAndHuman);
        assert_eq!(default.agent.base_data, BaseData::Successful);
        let off_course = preset_differing_only_in(
            include_str!("../../../configs/ablations/human-off-course.toml"),
            |c, d| {
                c.human.watch = d.human.watch;
                c.human.trigger = d.human.trigger;
            },
        );
        assert_eq!(off_course.human.watch, expo_sim::Watch::Always);
        assert_eq!(
            off_course.human.trigger,
            expo_sim::Trigger::StallOrOffCourse
        );
        assert_eq!(default.human.trigger, expo_sim::Trigger::Stall);
        let both = preset_differing_only_in(
            include_str!("../../../configs/ablations/human-off-course-base-demos.toml"),
            |c, d| {
                c.human.watch = d.human.watch;
                c.human.trigger = d.human.trigger;
                c.agent.base_data = d.agent.base_data;
            },
        );
        assert_eq!(
            (both.human.trigger, both.agent.base_data),
            (expo_sim::Trigger::StallOrOffCourse, BaseData::DemosAndHuman)
        );
    }

    #[test]
    fn the_real_robot_presets_parse_validate_and_bring_their_own_demonstrations() {
        for (name, text, env_id) in [
            (
                "robot-franka",
                include_str!("../../../configs/robot-franka.toml"),
                "expo_robots/Franka-v0",
            ),
            (
                "robot-so101-lerobot",
                include_str!("../../../configs/robot-so101-lerobot.toml"),
                "expo_robots/LeRobot-v0",
            ),
        ] {
            let cfg = TrainConfig::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            cfg.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            let gym = cfg.gym.as_ref().expect("a [gym] task");
            assert_eq!(gym.bridge.env_id, env_id);
            assert!(gym.demo.is_none(), "{name}: no scripted demonstrator");
            assert!(
                cfg.demos.lerobot.is_some(),
                "{name}: demos from a LeRobotDataset"
            );
            assert_eq!(cfg.agent, TrainConfig::default().agent, "{name}");
        }
    }

    #[test]
    fn the_insert_preset_is_the_papers_flower_insert_row() {
        let cfg =
            TrainConfig::from_toml(include_str!("../../../configs/train-insert.toml")).unwrap();
        let insert = cfg.insert.as_ref().expect("an [insert] task");
        assert_eq!(insert, &expo_sim::InsertConfig::default());
        assert_eq!(cfg.agent.edit_scale, 0.05);
        assert_eq!(cfg.agent.replan, 4);
        assert_eq!(cfg.online.schedule, Schedule::PerEpisode { rounds: 1 });
        assert_eq!(cfg.online.steps, 8000);
        assert_eq!(crate::task::task_name(&cfg), "insert");
        let mut both =
            TrainConfig::from_toml(include_str!("../../../configs/robot-franka.toml")).unwrap();
        both.insert = cfg.insert.clone();
        let err = both.validate().unwrap_err().to_string();
        assert!(err.contains("[insert] and [gym]"), "{err}");
    }

    #[test]
    fn the_pool_shot_preset_is_the_papers_pool_shot_row() {
        let cfg =
            TrainConfig::from_toml(include_str!("../../../configs/train-pool-shot.toml")).unwrap();
        let pool = cfg.pool_shot.as_ref().expect("a [pool_shot] task");
        assert_eq!(pool, &expo_sim::PoolShotConfig::default());
        assert_eq!(cfg.agent.edit_scale, 0.05);
        assert_eq!((cfg.agent.replan, cfg.agent.horizon), (8, 8));
        assert_eq!(cfg.online.schedule, Schedule::PerEpisode { rounds: 1 });
        assert_eq!(cfg.online.steps, 10_000);
        assert_eq!(crate::task::task_name(&cfg), "pool-shot");
        let mut both = cfg.clone();
        both.insert = Some(expo_sim::InsertConfig::default());
        let err = both.validate().unwrap_err().to_string();
        assert!(err.contains("[insert] and [pool_shot]"), "{err}");
    }

    /// The pool-shot and insert ablations differ from their task's preset
    /// (not the cube-pick default) in their one setting each.
    #[test]
    fn the_task_ablations_differ_from_their_tasks_preset_in_their_one_setting() {
        let preset =
            TrainConfig::from_toml(include_str!("../../../configs/train-pool-shot.toml")).unwrap();
        let clock = differing_from_only_in(
            &preset,
            include_str!("../../../configs/ablations/pool-shot-clock.toml"),
            |c, p| {
                c.pool_shot = p.pool_shot.clone();
                c.agent.timeout = p.agent.timeout;
            },
        );
        let pool = clock.pool_shot.as_ref().expect("a [pool_shot] task");
        assert!(pool.clock && !preset.pool_shot.as_ref().is_some_and(|p| p.clock));
        assert_eq!(clock.agent.timeout, expo_replay::Timeout::Terminal);
        let min10 = differing_from_only_in(
            &preset,
            include_str!("../../../configs/ablations/pool-shot-min10.toml"),
            |c, p| c.agent.target_subsample = p.agent.target_subsample,
        );
        assert_eq!(
            (min10.agent.target_subsample, preset.agent.target_subsample),
            (10, 2)
        );
        assert_eq!(
            min10.agent.target_subsample as i64,
            min10.agent.critic.members
        );
        let takeover = differing_from_only_in(
            &preset,
            include_str!("../../../configs/ablations/pool-shot-takeover-terminal.toml"),
            |c, p| c.agent.takeover = p.agent.takeover,
        );
        assert_eq!(
            (takeover.agent.takeover, preset.agent.takeover),
            (
                expo_replay::Takeover::Terminal,
                expo_replay::Takeover::Bootstrap
            )
        );
        assert_eq!(
            takeover.agent.chunk_spec().takeover,
            takeover.agent.takeover
        );
        let unrescued = differing_from_only_in(
            &preset,
            include_str!("../../../configs/ablations/pool-shot-unrescued.toml"),
            |c, p| c.agent.base_data = p.agent.base_data,
        );
        assert_eq!(
            unrescued.agent.base_data.sample_from(),
            expo_replay::SampleFrom::SuccessfulUnrescued
        );
        let insert =
            TrainConfig::from_toml(include_str!("../../../configs/train-insert.toml")).unwrap();
        let clock = differing_from_only_in(
            &insert,
            include_str!("../../../configs/ablations/insert-clock.toml"),
            |c, i| {
                c.insert = i.insert.clone();
                c.agent.timeout = i.agent.timeout;
            },
        );
        assert!(clock.insert.as_ref().is_some_and(|i| i.clock));
        assert!(!insert.insert.as_ref().is_some_and(|i| i.clock));
    }

    #[test]
    fn the_replan_8_preset_differs_from_the_default_in_replan_only() {
        let default = TrainConfig::default();
        assert_eq!(default.agent.replan, 4);
        let paper =
            TrainConfig::from_toml(include_str!("../../../configs/ablations/replan-8.toml"))
                .unwrap();
        assert_eq!(paper.agent.replan, 8);
        let mut back = paper.clone();
        back.agent.replan = default.agent.replan;
        assert_eq!(back, default);
    }

    #[test]
    fn the_pi05_presets_parse_with_the_papers_settings_and_read_back_equal() {
        for text in [
            include_str!("../../../configs/pi05-cube-pick.toml"),
            include_str!("../../../configs/pi05-cube-pick-c4.toml"),
        ] {
            let cfg = TrainConfig::from_toml(text).unwrap();
            assert_eq!(cfg.device, ComputeDevice::Cuda(0));
            assert_eq!(cfg.task.image_size, 224);
            let a = &cfg.agent;
            assert_eq!(a.num_samples, 8);
            assert!(a.replan == 8 || a.replan == 4);
            assert_eq!(a.critic_encoder, expo_nets::ObsEncoderConfig::paper());
            let p = a.pi05.as_ref().unwrap();
            assert_eq!(p.model, expo_pi05::Pi05Config::pi05());
            assert!(p.bf16);
            assert_eq!(
                TrainConfig::from_toml(&cfg.to_toml().unwrap()).unwrap(),
                cfg
            );
        }
    }

    #[test]
    fn cuda_without_a_gpu_is_an_error_that_says_so() {
        assert_eq!(ComputeDevice::Cpu.tch().unwrap(), tch::Device::Cpu);
        match ComputeDevice::Cuda(0).tch() {
            Ok(d) => assert!(tch::Cuda::is_available() && d == tch::Device::Cuda(0)),
            Err(e) => assert!(e.to_string().contains("no CUDA device"), "{e}"),
        }
        let err = TrainConfig::from_toml("device = \"tpu\"\n").unwrap_err();
        assert!(err.to_string().contains("tpu"), "{err}");
        assert!(err.to_string().contains("cuda:N"), "{err}");
        // Devices by number, and the learner's and the actors' apart.
        let cfg =
            TrainConfig::from_toml("device = \"cuda:0\"\nacting_device = \"cuda:1\"\n").unwrap();
        assert_eq!(cfg.device, ComputeDevice::Cuda(0));
        assert_eq!(cfg.acting_device, Some(ComputeDevice::Cuda(1)));
        assert_eq!(
            TrainConfig::from_toml(&cfg.to_toml().unwrap()).unwrap(),
            cfg
        );
        assert!(cfg.to_toml().unwrap().contains("device = \"cuda\"\n"));
        for bad in ["cuda:", "cuda:x", "cuda:-1", "gpu:1"] {
            let err = TrainConfig::from_toml(&format!("device = \"{bad}\"\n")).unwrap_err();
            assert!(err.to_string().contains("cuda:N"), "{bad}: {err}");
        }
        if !tch::Cuda::is_available() {
            let err = ComputeDevice::Cuda(3).tch().unwrap_err();
            assert!(err.to_string().contains("cuda:3"), "{err}");
        }
    }

    #[test]
    fn a_saved_config_reads_back_equal() {
        let cfg = TrainConfig::default();
        assert_eq!(
            TrainConfig::from_toml(&cfg.to_toml().unwrap()).unwrap(),
            cfg
        );
    }

    #[test]
    fn the_actor_sections_in_docs_hil_md_parse() {
        let doc = include_str!("../../../docs/hil.md");
        // Every ```toml block of the doc, as one config.
        let blocks: Vec<&str> = doc
            .split("```toml")
            .skip(1)
            .filter_map(|b| b.split("```").next())
            .collect();
        assert_eq!(blocks.len(), 2);
        let cfg = TrainConfig::from_toml(&blocks.join("\n")).unwrap();
        let d = &cfg.actor.device;
        assert_eq!(d.kind, crate::actor::DeviceKind::Gamepad);
        let m = d.mapping.as_ref().unwrap();
        assert_eq!(m.engage_button, Some(4));
        assert_eq!(m.twist["z"].scale, -0.5);
        assert_eq!(cfg.actor.safety.max_speed, Some(0.6));
        let text = "[actor]\naction_map = { dims = [{ twist = \"x\" }, { twist = \"y\" }, { twist = \"z\" }, \"gripper\"] }\n";
        let cfg = TrainConfig::from_toml(text).unwrap();
        assert_eq!(cfg.actor.action_map.dims.len(), 4);
        let err = TrainConfig::from_toml("[actor.device]\nkind = \"joystick\"\n").unwrap_err();
        assert!(err.to_string().contains("joystick"), "{err}");
    }

    #[test]
    fn inconsistent_or_unknown_fields_are_named() {
        let err = TrainConfig::from_toml("[agent]\nreplan = 9\n").unwrap_err();
        assert!(
            err.to_string()
                .contains("replan (C = 9) must not exceed horizon (H = 8)"),
            "{err}"
        );
        let err = TrainConfig::from_toml("[online]\nstepz = 5\n").unwrap_err();
        assert!(err.to_string().contains("stepz"), "{err}");
        let err =
            TrainConfig::from_toml("[online]\nschedule = { kind = \"per-step\", every = 0 }\n")
                .unwrap_err();
        assert!(err.to_string().contains("at least 1"), "{err}");
        let err = TrainConfig::from_toml("[task]\nimage_size = 500\n").unwrap_err();
        assert!(err.to_string().contains("500x500"), "{err}");
    }

    #[test]
    fn a_baselines_config_reads_back_and_its_misfits_are_named() {
        let text = "algorithm = \"dsrl\"\n[sac]\nnoise_scale = 1.5\nutd = 4\n";
        let cfg = TrainConfig::from_toml(text).unwrap();
        assert_eq!(cfg.algorithm, Algorithm::Dsrl);
        assert_eq!((cfg.sac.noise_scale, cfg.sac.utd), (1.5, 4));
        assert_eq!(
            TrainConfig::from_toml(&cfg.to_toml().unwrap()).unwrap(),
            cfg
        );
        // EXPO-FT's config.toml carries neither key.
        let plain = TrainConfig::default().to_toml().unwrap();
        assert!(
            !plain.contains("algorithm") && !plain.contains("[sac]"),
            "{plain}"
        );
        let err = TrainConfig::from_toml("algorithm = \"hil-serl\"\n").unwrap_err();
        assert!(err.to_string().contains("sft.steps = 0"), "{err}");
        let ok = "algorithm = \"hil-serl\"\n[sft]\nsteps = 0\n";
        assert_eq!(
            TrainConfig::from_toml(ok).unwrap().algorithm,
            Algorithm::HilSerl
        );
        let err = TrainConfig::from_toml("algorithm = \"dsrl\"\n[sac]\nutd = 0\n").unwrap_err();
        assert!(
            err.to_string()
                .contains("dsrl: invalid agent config: sac.utd"),
            "{err}"
        );
        let err = TrainConfig::from_toml("algorithm = \"sac\"\n").unwrap_err();
        assert!(err.to_string().contains("hil-serl"), "{err}");
    }
}
