//! Observation and action specs, and the validation that guards every entry
//! point (env step, replay ingest, the wire).

use serde::{Deserialize, Serialize};

use crate::{Action, Image, Observation, SpecError};

/// Smallest and largest image side the simulator and the networks accept.
pub const MIN_IMAGE_SIDE: u32 = 16;
pub const MAX_IMAGE_SIDE: u32 = 224;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub name: String,
    pub height: u32,
    pub width: u32,
}

impl CameraSpec {
    pub fn new(name: impl Into<String>, height: u32, width: u32) -> Result<Self, SpecError> {
        let spec = Self {
            name: name.into(),
            height,
            width,
        };
        spec.validate()?;
        Ok(spec)
    }

    /// Checks that both sides lie in `[MIN_IMAGE_SIDE, MAX_IMAGE_SIDE]`.
    pub fn validate(&self) -> Result<(), SpecError> {
        let ok = |s: u32| (MIN_IMAGE_SIDE..=MAX_IMAGE_SIDE).contains(&s);
        if ok(self.height) && ok(self.width) {
            Ok(())
        } else {
            Err(SpecError::ImageSideOutOfRange {
                camera: self.name.clone(),
                height: self.height,
                width: self.width,
                min: MIN_IMAGE_SIDE,
                max: MAX_IMAGE_SIDE,
            })
        }
    }

    pub fn check_image(&self, image: &Image) -> Result<(), SpecError> {
        if image.height != self.height || image.width != self.width {
            return Err(SpecError::ImageSize {
                camera: self.name.clone(),
                expected_h: self.height,
                expected_w: self.width,
                got_h: image.height,
                got_w: image.width,
            });
        }
        let expected = self.height as usize * self.width as usize * 3;
        if image.data.len() != expected {
            return Err(SpecError::ImageBuffer {
                height: image.height,
                width: image.width,
                expected,
                got: image.data.len(),
            });
        }
        Ok(())
    }
}

/// Which cameras an observation carries, at which sizes, and how many proprio values.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    pub cameras: Vec<CameraSpec>,
    pub proprio_dim: usize,
    /// Names of the proprio values, for logs and docs.
    pub proprio_names: Vec<String>,
}

impl ObservationSpec {
    fn camera_names(&self) -> String {
        let names: Vec<&str> = self.cameras.iter().map(|c| c.name.as_str()).collect();
        names.join(", ")
    }

    /// Checks cameras (names and sizes) and proprio (length, finiteness).
    pub fn validate(&self, obs: &Observation) -> Result<(), SpecError> {
        for cam in &self.cameras {
            let image = obs
                .cameras
                .get(&cam.name)
                .ok_or_else(|| SpecError::MissingCamera {
                    camera: cam.name.clone(),
                    expected: self.camera_names(),
                })?;
            cam.check_image(image)?;
        }
        if let Some(name) = obs
            .cameras
            .keys()
            .find(|name| !self.cameras.iter().any(|c| &c.name == *name))
        {
            return Err(SpecError::UnexpectedCamera {
                camera: name.clone(),
                expected: self.camera_names(),
            });
        }
        if obs.proprio.len() != self.proprio_dim {
            return Err(SpecError::ProprioDim {
                expected: self.proprio_dim,
                got: obs.proprio.len(),
            });
        }
        check_finite("proprio", &obs.proprio)
    }
}

/// Action dimension and per-dimension bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    pub names: Vec<String>,
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl ActionSpec {
    pub fn new(names: Vec<String>, low: Vec<f32>, high: Vec<f32>) -> Result<Self, SpecError> {
        if names.len() != low.len() || low.len() != high.len() {
            return Err(SpecError::Bounds(format!(
                "names, low and high must have one entry per dimension, got {}, {} and {}",
                names.len(),
                low.len(),
                high.len()
            )));
        }
        let ordered = |i: usize| low[i].is_finite() && high[i].is_finite() && low[i] < high[i];
        if let Some(i) = (0..low.len()).find(|&i| !ordered(i)) {
            return Err(SpecError::Bounds(format!(
                "dimension {i} ('{}') needs finite low < high, got [{}, {}]",
                names[i], low[i], high[i]
            )));
        }
        Ok(Self { names, low, high })
    }

    /// A spec with every dimension in `[-1, 1]`.
    pub fn symmetric_unit(names: &[&str]) -> Self {
        let dim = names.len();
        Self {
            names: names.iter().map(|n| n.to_string()).collect(),
            low: vec![-1.0; dim],
            high: vec![1.0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Checks length and finiteness; bounds are left to [`Self::clamp`] or
    /// [`Self::check_bounds`].
    pub fn validate(&self, action: &Action) -> Result<(), SpecError> {
        if action.len() != self.dim() {
            return Err(SpecError::ActionDim {
                expected: self.dim(),
                got: action.len(),
            });
        }
        check_finite("action", action.as_slice())
    }

    /// [`Self::validate`] plus a strict bounds check.
    pub fn check_bounds(&self, action: &Action) -> Result<(), SpecError> {
        self.validate(action)?;
        for (index, &value) in action.as_slice().iter().enumerate() {
            let (low, high) = (self.low[index], self.high[index]);
            if value < low || value > high {
                return Err(SpecError::ActionOutOfBounds {
                    index,
                    value,
                    low,
                    high,
                });
            }
        }
        Ok(())
    }

    /// Clamps each value into its bounds (callers validate first).
    pub fn clamp(&self, action: &Action) -> Action {
        Action(
            action
                .as_slice()
                .iter()
                .zip(self.low.iter().zip(&self.high))
                .map(|(&v, (&lo, &hi))| v.clamp(lo, hi))
                .collect(),
        )
    }
}

fn check_finite(what: &'static str, values: &[f32]) -> Result<(), SpecError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(SpecError::NonFinite {
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;

    fn spec() -> ObservationSpec {
        ObservationSpec {
            cameras: vec![
                CameraSpec::new("side", 32, 32).unwrap(),
                CameraSpec::new("wrist", 32, 32).unwrap(),
            ],
            proprio_dim: 2,
            proprio_names: vec!["a".into(), "b".into()],
        }
    }

    fn obs(side: (u32, u32)) -> Observation {
        let mut cameras = BTreeMap::new();
        cameras.insert("side".to_string(), Image::black(side.0, side.1));
        cameras.insert("wrist".to_string(), Image::black(32, 32));
        Observation {
            cameras,
            proprio: vec![0.0, 1.0],
        }
    }

    #[test]
    fn wrong_length_action_names_both_lengths() {
        let spec = ActionSpec::symmetric_unit(&["x", "y", "z"]);
        let err = spec.validate(&Action::new(vec![0.0, 0.0])).unwrap_err();
        assert_eq!(
            err,
            SpecError::ActionDim {
                expected: 3,
                got: 2
            }
        );
        let msg = err.to_string();
        assert!(
            msg.contains("2 values") && msg.contains("expected 3"),
            "{msg}"
        );
    }

    #[test]
    fn nan_and_inf_actions_are_rejected_with_their_index() {
        let spec = ActionSpec::symmetric_unit(&["x", "y", "z"]);
        let err = spec
            .validate(&Action::new(vec![0.0, f32::NAN, 0.0]))
            .unwrap_err();
        assert!(
            matches!(err, SpecError::NonFinite { index: 1, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("action[1] is NaN"), "{err}");
        let err = spec
            .validate(&Action::new(vec![0.0, 0.0, f32::INFINITY]))
            .unwrap_err();
        assert!(
            matches!(err, SpecError::NonFinite { index: 2, .. }),
            "{err}"
        );
    }

    #[test]
    fn bounds_are_checked_strictly_or_clamped() {
        let spec = ActionSpec::symmetric_unit(&["x", "y"]);
        let a = Action::new(vec![0.5, 1.5]);
        assert!(spec.validate(&a).is_ok());
        let err = spec.check_bounds(&a).unwrap_err();
        assert!(matches!(err, SpecError::ActionOutOfBounds { index: 1, .. }));
        assert_eq!(spec.clamp(&a), Action::new(vec![0.5, 1.0]));
    }

    #[test]
    fn out_of_range_image_size_is_rejected_with_the_limits() {
        let err = CameraSpec::new("side", 300, 300).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("300x300") && msg.contains("[16, 224]"),
            "{msg}"
        );
        assert!(CameraSpec::new("side", 8, 64).is_err());
        assert!(CameraSpec::new("side", 224, 224).is_ok());
    }

    #[test]
    fn observation_validation_catches_size_camera_and_proprio_errors() {
        let spec = spec();
        assert!(spec.validate(&obs((32, 32))).is_ok());

        let err = spec.validate(&obs((32, 48))).unwrap_err();
        assert!(err.to_string().contains("32x48, expected 32x32"), "{err}");

        let mut o = obs((32, 32));
        o.cameras.remove("wrist");
        assert!(matches!(
            spec.validate(&o).unwrap_err(),
            SpecError::MissingCamera { .. }
        ));

        let mut o = obs((32, 32));
        o.cameras.insert("top".into(), Image::black(32, 32));
        assert!(matches!(
            spec.validate(&o).unwrap_err(),
            SpecError::UnexpectedCamera { .. }
        ));

        let mut o = obs((32, 32));
        o.proprio = vec![0.0, f32::NAN];
        assert!(matches!(
            spec.validate(&o).unwrap_err(),
            SpecError::NonFinite {
                what: "proprio",
                index: 1,
                ..
            }
        ));

        let mut o = obs((32, 32));
        o.cameras.get_mut("side").unwrap().data.pop();
        assert!(matches!(
            spec.validate(&o).unwrap_err(),
            SpecError::ImageBuffer { .. }
        ));
    }

    #[test]
    fn inconsistent_action_bounds_are_rejected() {
        let err = ActionSpec::new(vec!["x".into()], vec![1.0], vec![-1.0]).unwrap_err();
        assert!(err.to_string().contains("low < high"), "{err}");
        assert!(ActionSpec::new(vec!["x".into()], vec![-1.0, 0.0], vec![1.0]).is_err());
    }
}
