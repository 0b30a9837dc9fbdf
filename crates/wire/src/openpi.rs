//! The inference route, in openpi's policy-server convention.
//!
//! On connect the server sends one metadata map. Then every binary frame
//! from the client is an observation map (numpy arrays packed as in
//! [`crate::ndarray`], plus anything else such as a `prompt` string), and the
//! server answers each with a map holding `actions` (`[C, action_dim]`
//! float32) and `server_timing` (`infer_ms`). A request the server cannot
//! serve is answered with a text frame naming the problem; openpi's client
//! raises it as `RuntimeError("Error in inference server: ...")`.
//!
//! Which observation keys a policy reads is part of its config
//! ([`ObservationKeys`]): openpi's examples use flat keys with slashes
//! (`observation/image`) or nested maps (`images` -> `cam_high`); a key is
//! looked up as given first, then as a path split at `/`.

use std::collections::BTreeMap;

use expo_core::{Image, Observation, ObservationSpec};
use rmpv::Value;
use serde::{Deserialize, Serialize};

use crate::error::WireError;
use crate::ndarray::{key_str, kind_of, lookup, NdArray};

/// Where each camera and the proprio vector sit in an openpi observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationKeys {
    /// Our camera name -> the client's key.
    pub cameras: BTreeMap<String, String>,
    /// The client's key of the proprio vector.
    pub state: String,
}

impl ObservationKeys {
    /// The keys of openpi's LIBERO example, our side camera as the main image.
    pub fn cube_pick() -> Self {
        Self {
            cameras: BTreeMap::from([
                ("side".to_string(), "observation/image".to_string()),
                ("wrist".to_string(), "observation/wrist_image".to_string()),
            ]),
            state: "observation/state".to_string(),
        }
    }

    /// Checks that every camera of `spec` has a key and no key names an
    /// unknown camera.
    pub fn check(&self, spec: &ObservationSpec) -> Result<(), WireError> {
        for cam in &spec.cameras {
            if !self.cameras.contains_key(&cam.name) {
                return Err(WireError::Field {
                    field: format!("observation_keys.cameras.{}", cam.name),
                    expected: "a key for every camera of the task".into(),
                    got: "none".into(),
                });
            }
        }
        if let Some(name) = self
            .cameras
            .keys()
            .find(|n| !spec.cameras.iter().any(|c| &c.name == *n))
        {
            return Err(WireError::Field {
                field: format!("observation_keys.cameras.{name}"),
                expected: "a camera of the task".into(),
                got: "an unknown camera".into(),
            });
        }
        Ok(())
    }
}

/// Decodes one frame into a msgpack value, refusing frames over `limit`.
pub fn decode_frame(bytes: &[u8], limit: usize) -> Result<Value, WireError> {
    if bytes.len() > limit {
        return Err(WireError::TooLarge {
            got: bytes.len(),
            limit,
        });
    }
    crate::bound::check(bytes, crate::bound::MAX_ELEMENTS)?;
    let mut rd = bytes;
    rmpv::decode::read_value(&mut rd).map_err(|e| WireError::Msgpack(e.to_string()))
}

/// Encodes a msgpack value.
pub fn encode_value(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

fn find<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    if let Some(v) = lookup(map, key) {
        return Some(v);
    }
    let mut parts = key.split('/');
    let first = parts.next()?;
    let mut cur = lookup(map, first)?;
    for p in parts {
        cur = lookup(cur.as_map()?, p)?;
    }
    Some(cur)
}

/// An openpi observation map -> our [`Observation`], checked against `spec`
/// (image sizes, proprio length, finite values).
pub fn observation_from_value(
    v: &Value,
    keys: &ObservationKeys,
    spec: &ObservationSpec,
) -> Result<Observation, WireError> {
    let map = v.as_map().ok_or_else(|| WireError::Field {
        field: "observation".into(),
        expected: "a map".into(),
        got: kind_of(v).into(),
    })?;
    let missing = |key: &str| {
        let have: Vec<&str> = map.iter().filter_map(|(k, _)| key_str(k)).collect();
        WireError::Field {
            field: key.to_string(),
            expected: "present in the observation".into(),
            got: format!("missing (keys sent: {})", have.join(", ")),
        }
    };
    let mut cameras = BTreeMap::new();
    for cam in &spec.cameras {
        let key = keys
            .cameras
            .get(&cam.name)
            .ok_or_else(|| WireError::Field {
                field: format!("observation_keys.cameras.{}", cam.name),
                expected: "a key for every camera of the task".into(),
                got: "none".into(),
            })?;
        let arr = NdArray::from_value(find(map, key).ok_or_else(|| missing(key))?, key)?;
        let shape = arr.shape().to_vec();
        let want = [cam.height as usize, cam.width as usize, 3];
        if shape != want || arr.dtype() != crate::ndarray::DType::U8 {
            return Err(WireError::Field {
                field: key.clone(),
                expected: format!("a uint8 image of shape {want:?} (HWC, RGB)"),
                got: format!("{} of shape {shape:?}", arr.dtype().as_str()),
            });
        }
        let image = Image::new(cam.height, cam.width, arr.into_u8()?)?;
        cameras.insert(cam.name.clone(), image);
    }
    let state = NdArray::from_value(
        find(map, &keys.state).ok_or_else(|| missing(&keys.state))?,
        &keys.state,
    )?;
    if state.dtype() == crate::ndarray::DType::U8 || state.dtype() == crate::ndarray::DType::Bool {
        return Err(WireError::Field {
            field: keys.state.clone(),
            expected: "a float array".into(),
            got: state.dtype().as_str().into(),
        });
    }
    let obs = Observation {
        cameras,
        proprio: state.to_f32(),
    };
    spec.validate(&obs)?;
    Ok(obs)
}

/// Our [`Observation`] -> an openpi observation map under `keys` (flat keys,
/// as openpi's LIBERO example sends them), plus an optional prompt.
pub fn observation_to_value(
    obs: &Observation,
    keys: &ObservationKeys,
    prompt: Option<&str>,
) -> Result<Value, WireError> {
    let mut entries = Vec::new();
    for (name, image) in &obs.cameras {
        let key = keys.cameras.get(name).ok_or_else(|| WireError::Field {
            field: format!("observation_keys.cameras.{name}"),
            expected: "a key for every camera".into(),
            got: "none".into(),
        })?;
        let arr = NdArray::from_u8(
            vec![image.height as usize, image.width as usize, 3],
            image.data.clone(),
        )?;
        entries.push((Value::from(key.as_str()), arr.to_value()));
    }
    let state = NdArray::from_f32(vec![obs.proprio.len()], &obs.proprio)?;
    entries.push((Value::from(keys.state.as_str()), state.to_value()));
    if let Some(p) = prompt {
        entries.push((Value::from("prompt"), Value::from(p)));
    }
    Ok(Value::Map(entries))
}

/// The reply to one observation: `actions` `[rows, dim]` float32 and
/// `server_timing.infer_ms` (and `prev_total_ms` when known, as openpi sends).
pub fn actions_reply(
    actions: &[f32],
    dim: usize,
    infer_ms: f64,
    prev_total_ms: Option<f64>,
) -> Result<Value, WireError> {
    if dim == 0 || !actions.len().is_multiple_of(dim) {
        return Err(WireError::Array(format!(
            "{} action values do not split into rows of {dim}",
            actions.len()
        )));
    }
    let arr = NdArray::from_f32(vec![actions.len() / dim, dim], actions)?;
    let mut timing = vec![(Value::from("infer_ms"), Value::F64(infer_ms))];
    if let Some(t) = prev_total_ms {
        timing.push((Value::from("prev_total_ms"), Value::F64(t)));
    }
    Ok(Value::Map(vec![
        (Value::from("actions"), arr.to_value()),
        (Value::from("server_timing"), Value::Map(timing)),
    ]))
}

/// Reads a reply's `actions` back: (values row-major, rows, dim).
pub fn actions_from_reply(v: &Value) -> Result<(Vec<f32>, usize, usize), WireError> {
    let map = v.as_map().ok_or_else(|| WireError::Field {
        field: "reply".into(),
        expected: "a map".into(),
        got: kind_of(v).into(),
    })?;
    let arr = NdArray::from_value(
        lookup(map, "actions").ok_or_else(|| WireError::Field {
            field: "actions".into(),
            expected: "present".into(),
            got: "missing".into(),
        })?,
        "actions",
    )?;
    match arr.shape() {
        [rows, dim] => Ok((arr.to_f32(), *rows, *dim)),
        other => Err(WireError::Field {
            field: "actions".into(),
            expected: "a 2-D array [horizon, action_dim]".into(),
            got: format!("shape {other:?}"),
        }),
    }
}

/// The metadata map sent on connect.
pub fn metadata(entries: &[(&str, Value)]) -> Value {
    Value::Map(
        entries
            .iter()
            .map(|(k, v)| (Value::from(*k), v.clone()))
            .collect(),
    )
}
