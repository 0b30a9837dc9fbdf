//! [`GymEnv`]: a gymnasium env in a Python child, seen as an [`Env`].
//!
//! The Python side reports every array leaf of the observation space; the
//! config picks which leaves are cameras and which are concatenated into
//! proprio, and [`GymEnv::spawn`] checks that choice against the spec once,
//! so a step only has to check that each reply carries what the spec said.

use std::collections::HashMap;

use expo_core::{
    Action, ActionSpec, CameraSpec, Env, EnvError, Image, Observation, ObservationSpec, Transition,
};
use serde_json::{Map, Value};

use crate::child::Bridge;
use crate::config::Timeouts;
use crate::protocol::{Blob, BlobMeta, Dtype, Reply, Request, PROTOCOL_VERSION};
use crate::{GymConfig, GymError};

pub struct GymEnv {
    bridge: Bridge,
    timeouts: Timeouts,
    env_id: String,
    /// Every observation leaf the Python side sends, in its order.
    keys: Vec<BlobMeta>,
    /// (observation key, camera name), in the order of `observation_spec.cameras`.
    cameras: Vec<(String, String)>,
    state_keys: Vec<String>,
    observation_spec: ObservationSpec,
    action_spec: ActionSpec,
    control_hz: f32,
    max_episode_steps: Option<u64>,
    /// Between a reset and the end of its episode.
    live: bool,
    last_info: Map<String, Value>,
}

impl GymEnv {
    /// Starts the Python side, makes the env and builds the specs from its
    /// reply. Fails if the env's spaces do not fit the config.
    pub fn spawn(cfg: &GymConfig) -> Result<Self, GymError> {
        let timeouts = cfg.validate()?;
        let make = Request::Make {
            protocol: PROTOCOL_VERSION,
            env_id: cfg.env_id.clone(),
            imports: cfg.imports.clone(),
            kwargs: cfg.kwargs_json()?,
            wrappers: cfg.wrappers.clone(),
            success_key: cfg.success_key.clone(),
        };
        let mut bridge = Bridge::spawn(cfg)?;
        let (reply, blobs) = bridge.request(&make, &[], timeouts.make)?;
        let Reply::Spec {
            protocol,
            observation: keys,
            action_shape,
            render_fps,
            max_episode_steps,
        } = reply
        else {
            return Err(GymError::Mapping(format!(
                "make answered with a {} reply, expected spec",
                reply.kind()
            )));
        };
        if protocol != PROTOCOL_VERSION {
            return Err(GymError::Mapping(format!(
                "the bridge speaks protocol {protocol}, expected {PROTOCOL_VERSION}"
            )));
        }
        let observation_spec = observation_spec(cfg, &keys)?;
        let action_spec = action_spec(cfg, &action_shape, &blobs)?;
        let control_hz = match (cfg.control_hz, render_fps) {
            (Some(hz), _) => hz,
            (None, Some(fps)) if fps.is_finite() && fps > 0.0 => fps as f32,
            _ => {
                return Err(GymError::Mapping(
                    "control_hz is not set and the env's metadata has no render_fps".into(),
                ))
            }
        };
        Ok(Self {
            bridge,
            timeouts,
            env_id: cfg.env_id.clone(),
            cameras: cfg
                .cameras
                .iter()
                .map(|(k, c)| (k.clone(), c.clone()))
                .collect(),
            state_keys: cfg.state_keys.clone(),
            keys,
            observation_spec,
            action_spec,
            control_hz,
            max_episode_steps,
            live: false,
            last_info: Map::new(),
        })
    }

    pub fn env_id(&self) -> &str {
        &self.env_id
    }

    /// Every array leaf of the env's observation space, as the Python side
    /// sends it, including those the config does not use.
    pub fn observation_keys(&self) -> &[BlobMeta] {
        &self.keys
    }

    /// The time limit gymnasium registered for the env, if any.
    pub fn max_episode_steps(&self) -> Option<u64> {
        self.max_episode_steps
    }

    /// The scalar entries of the last reset's or step's info dict (bools,
    /// numbers, strings; a non-finite number is null).
    pub fn last_info(&self) -> &Map<String, Value> {
        &self.last_info
    }

    /// The child's process id (for tests and logs).
    pub fn pid(&self) -> u32 {
        self.bridge.pid()
    }

    /// [`Env::reset`] with the bridge's own error type.
    pub fn try_reset(&mut self, seed: u64) -> Result<Observation, GymError> {
        self.live = false;
        let (reply, blobs) =
            self.bridge
                .request(&Request::Reset { seed }, &[], self.timeouts.reset)?;
        let Reply::Observation { info } = reply else {
            return Err(self.unexpected("reset", &reply));
        };
        let observation = self.observation(blobs)?;
        self.last_info = info;
        self.live = true;
        Ok(observation)
    }

    /// [`Env::step`] with the bridge's own error type.
    pub fn try_step(&mut self, action: &Action) -> Result<Transition, GymError> {
        self.action_spec.validate(action)?;
        if !self.live {
            return Err(GymError::NotReset);
        }
        // Whatever happens below, the episode is over unless the step says otherwise.
        self.live = false;
        let action = self.action_spec.clamp(action);
        let blob = Blob::from_f32("action", action.as_slice());
        let (reply, blobs) = self
            .bridge
            .request(&Request::Step, &[blob], self.timeouts.step)?;
        let Reply::Step {
            reward,
            terminated,
            truncated,
            success,
            info,
        } = reply
        else {
            return Err(self.unexpected("step", &reply));
        };
        let observation = self.observation(blobs)?;
        self.last_info = info;
        self.live = !(terminated || truncated);
        Ok(Transition {
            observation,
            reward: reward as f32,
            terminated,
            truncated,
            success,
        })
    }

    /// Runs `steps` steps inside Python with seeded random actions and
    /// returns the seconds its own loop took. Each step gets the step timeout.
    pub(crate) fn bench_in_python(&mut self, steps: usize, seed: u64) -> Result<f64, GymError> {
        self.live = false;
        let timeout = self
            .timeouts
            .step
            .saturating_mul(steps.min(u32::MAX as usize) as u32);
        let (reply, _) = self
            .bridge
            .request(&Request::Bench { steps, seed }, &[], timeout)?;
        match reply {
            Reply::Bench { seconds, .. } if seconds.is_finite() && seconds >= 0.0 => Ok(seconds),
            other => Err(self.unexpected("bench", &other)),
        }
    }

    /// Closes the env in Python and waits for the child to exit.
    /// (Dropping a `GymEnv` also ends the child, without asking the env to close.)
    pub fn close(mut self) -> Result<(), GymError> {
        self.bridge.close(self.timeouts.reset)
    }

    fn unexpected(&self, request: &'static str, reply: &Reply) -> GymError {
        GymError::Protocol {
            request,
            detail: format!("a {} reply", reply.kind()),
            stderr: String::new(),
        }
    }

    /// Builds the observation from a reply's blobs and checks it against the spec.
    fn observation(&self, blobs: Vec<Blob>) -> Result<Observation, GymError> {
        let mut by_name: HashMap<String, Blob> = blobs
            .into_iter()
            .map(|b| (b.meta.name.clone(), b))
            .collect();
        let mut take = |key: &str| {
            let expected = self.keys.iter().find(|k| k.name == key);
            match (by_name.remove(key), expected) {
                (Some(blob), Some(meta)) if &blob.meta == meta => Ok(blob),
                (got, _) => Err(GymError::Protocol {
                    request: "reset/step",
                    detail: format!(
                        "observation {key} arrived as {}, the spec said {}",
                        got.map_or("nothing".to_string(), |b| b.meta.to_string()),
                        expected.map_or("nothing".to_string(), |m| m.to_string())
                    ),
                    stderr: String::new(),
                }),
            }
        };
        let mut cameras = std::collections::BTreeMap::new();
        for ((key, name), spec) in self.cameras.iter().zip(&self.observation_spec.cameras) {
            let blob = take(key)?;
            cameras.insert(
                name.clone(),
                Image::new(spec.height, spec.width, blob.data)?,
            );
        }
        let mut proprio = Vec::with_capacity(self.observation_spec.proprio_dim);
        for key in &self.state_keys {
            proprio.extend(take(key)?.to_f32().unwrap_or_default());
        }
        let observation = Observation { cameras, proprio };
        self.observation_spec.validate(&observation)?;
        Ok(observation)
    }
}

fn available(keys: &[BlobMeta]) -> String {
    let listed: Vec<String> = keys.iter().map(|k| k.to_string()).collect();
    listed.join(", ")
}

fn find<'a>(keys: &'a [BlobMeta], key: &str, role: &str) -> Result<&'a BlobMeta, GymError> {
    keys.iter().find(|k| k.name == key).ok_or_else(|| {
        GymError::Mapping(format!(
            "{role} key '{key}' is not in the observation; it has: {}",
            available(keys)
        ))
    })
}

fn observation_spec(cfg: &GymConfig, keys: &[BlobMeta]) -> Result<ObservationSpec, GymError> {
    let mut cameras = Vec::new();
    for (key, name) in &cfg.cameras {
        let meta = find(keys, key, "camera")?;
        let (height, width) = match (meta.dtype, meta.shape.as_slice()) {
            (Dtype::Uint8, &[h, w, 3]) => (h, w),
            _ => {
                return Err(GymError::Mapping(format!(
                    "camera '{name}' maps {meta}, expected uint8 [height, width, 3]"
                )))
            }
        };
        let side = |s: usize| u32::try_from(s).unwrap_or(u32::MAX);
        cameras.push(CameraSpec::new(name.clone(), side(height), side(width))?);
    }
    let mut proprio_names = Vec::new();
    for key in &cfg.state_keys {
        let meta = find(keys, key, "state")?;
        if meta.dtype != Dtype::Float32 {
            return Err(GymError::Mapping(format!(
                "state key {meta} is not float32 (uint8 leaves are images: map them under cameras)"
            )));
        }
        match meta.elements() {
            Some(1) if meta.shape.is_empty() => proprio_names.push(key.clone()),
            Some(n) => proprio_names.extend((0..n).map(|i| format!("{key}[{i}]"))),
            None => return Err(GymError::Mapping(format!("state key {meta} is too large"))),
        }
    }
    Ok(ObservationSpec {
        cameras,
        proprio_dim: proprio_names.len(),
        proprio_names,
    })
}

fn action_spec(cfg: &GymConfig, shape: &[usize], blobs: &[Blob]) -> Result<ActionSpec, GymError> {
    let bound = |name: &str| {
        blobs
            .iter()
            .find(|b| b.meta.name == name)
            .and_then(Blob::to_f32)
            .ok_or_else(|| GymError::Mapping(format!("the spec reply has no float32 {name}")))
    };
    let (low, high) = (bound("action_low")?, bound("action_high")?);
    let dim: usize = shape.iter().product();
    if low.len() != dim || high.len() != dim {
        return Err(GymError::Mapping(format!(
            "action shape {shape:?} has {dim} values but the bounds have {} and {}",
            low.len(),
            high.len()
        )));
    }
    let names = if cfg.action_names.is_empty() {
        (0..dim).map(|i| format!("action[{i}]")).collect()
    } else if cfg.action_names.len() == dim {
        cfg.action_names.clone()
    } else {
        return Err(GymError::Mapping(format!(
            "action_names has {} names, the action space {shape:?} has {dim} dimensions",
            cfg.action_names.len()
        )));
    };
    ActionSpec::new(names, low, high).map_err(|e| {
        GymError::Mapping(format!(
            "{e} (an expo action needs finite bounds on every dimension)"
        ))
    })
}

impl Env for GymEnv {
    fn observation_spec(&self) -> &ObservationSpec {
        &self.observation_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn control_hz(&self) -> f32 {
        self.control_hz
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        Ok(self.try_reset(seed)?)
    }

    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        Ok(self.try_step(action)?)
    }
}
