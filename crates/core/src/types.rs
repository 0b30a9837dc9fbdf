use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::SpecError;

/// An RGB image, row-major `height x width x 3` bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    pub height: u32,
    pub width: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Image {
    /// Wraps `data`, checking that it holds exactly `height * width * 3` bytes.
    pub fn new(height: u32, width: u32, data: Vec<u8>) -> Result<Self, SpecError> {
        let expected = height as usize * width as usize * 3;
        if data.len() != expected {
            return Err(SpecError::ImageBuffer {
                height,
                width,
                expected,
                got: data.len(),
            });
        }
        Ok(Self {
            height,
            width,
            data,
        })
    }

    pub fn black(height: u32, width: u32) -> Self {
        Self {
            height,
            width,
            data: vec![0; height as usize * width as usize * 3],
        }
    }

    /// The RGB value at row `y`, column `x`. Panics outside the image.
    pub fn pixel(&self, y: u32, x: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// What the policy sees at one control tick: named cameras plus proprioception.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Camera name -> image. A `BTreeMap` so iteration order (and bytes on
    /// disk) never depends on insertion order.
    pub cameras: BTreeMap<String, Image>,
    pub proprio: Vec<f32>,
}

impl Observation {
    pub fn camera(&self, name: &str) -> Option<&Image> {
        self.cameras.get(name)
    }
}

/// One action, `f32` per dimension, interpreted by the env's [`crate::ActionSpec`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Action(pub Vec<f32>);

impl Action {
    pub fn new(values: Vec<f32>) -> Self {
        Self(values)
    }

    pub fn zeros(dim: usize) -> Self {
        Self(vec![0.0; dim])
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.0
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}
