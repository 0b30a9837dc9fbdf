//! numpy arrays inside msgpack, the way `openpi-client` packs them.
//!
//! An array is a map with four entries, keys as msgpack *bin* (Python
//! `bytes`): `__ndarray__: true`, `data: <raw bytes, C order>`, `dtype:
//! <numpy dtype.str, e.g. "<f4", "|u1">`, `shape: [d0, d1, ...]`. A numpy
//! scalar is `__npgeneric__: true, data: <value>, dtype`. We write bin keys
//! (openpi's decoder looks them up as `bytes`) and read bin or str keys.

use rmpv::Value;

use crate::error::WireError;

/// Element types we read and write. Little-endian only (numpy's `<`, or `|`
/// for one-byte types).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    U8,
    Bool,
    I32,
    I64,
    F32,
    F64,
}

impl DType {
    pub fn parse(s: &str) -> Result<Self, WireError> {
        Ok(match s {
            "|u1" | "u1" | "uint8" => Self::U8,
            "|b1" | "b1" | "bool" => Self::Bool,
            "<i4" | "int32" => Self::I32,
            "<i8" | "int64" => Self::I64,
            "<f4" | "float32" => Self::F32,
            "<f8" | "float64" => Self::F64,
            other => {
                return Err(WireError::DType {
                    got: other.to_string(),
                    expected: "one of |u1, |b1, <i4, <i8, <f4, <f8 (little-endian)",
                })
            }
        })
    }

    /// numpy's `dtype.str`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::U8 => "|u1",
            Self::Bool => "|b1",
            Self::I32 => "<i4",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    pub fn item_size(self) -> usize {
        match self {
            Self::U8 | Self::Bool => 1,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }
}

/// A decoded array: raw little-endian bytes with their type and shape,
/// checked to agree (`data.len() == product(shape) * item_size`).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// Largest element count we accept in one array (a 4-camera 224x224 batch is
/// far below it); bounds the memory a peer can make us allocate.
pub const MAX_ELEMENTS: usize = 64 << 20;

impl NdArray {
    pub fn new(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, WireError> {
        let elements = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .filter(|&n| n <= MAX_ELEMENTS)
            .ok_or_else(|| WireError::Array(format!("shape {shape:?} is too large")))?;
        let expected = elements * dtype.item_size();
        if data.len() != expected {
            return Err(WireError::Array(format!(
                "{} bytes of data for dtype {} and shape {shape:?}; expected {expected}",
                data.len(),
                dtype.as_str()
            )));
        }
        Ok(Self { dtype, shape, data })
    }

    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<Self, WireError> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::new(DType::F32, shape, data)
    }

    pub fn from_u8(shape: Vec<usize>, values: Vec<u8>) -> Result<Self, WireError> {
        Self::new(DType::U8, shape, values)
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.item_size()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The raw bytes of a `u8` array.
    pub fn as_u8(&self) -> Result<&[u8], WireError> {
        match self.dtype {
            DType::U8 => Ok(&self.data),
            other => Err(WireError::DType {
                got: other.as_str().to_string(),
                expected: "|u1 (uint8)",
            }),
        }
    }

    pub fn into_u8(self) -> Result<Vec<u8>, WireError> {
        self.as_u8()?;
        Ok(self.data)
    }

    /// Every element as `f32` (integers and `f64` converted; `bool` is 0/1).
    pub fn to_f32(&self) -> Vec<f32> {
        let d = &self.data;
        match self.dtype {
            DType::U8 | DType::Bool => d.iter().map(|&b| f32::from(b)).collect(),
            DType::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
                .collect(),
            DType::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            DType::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::F64 => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
        }
    }

    /// The openpi-client map.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (bin_key("__ndarray__"), Value::Boolean(true)),
            (bin_key("data"), Value::Binary(self.data.clone())),
            (bin_key("dtype"), Value::from(self.dtype.as_str())),
            (
                bin_key("shape"),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    /// Reads an openpi-client array map. `what` names the field in errors.
    pub fn from_value(v: &Value, what: &str) -> Result<Self, WireError> {
        let map = v.as_map().ok_or_else(|| WireError::Field {
            field: what.to_string(),
            expected: "a numpy array map (__ndarray__, data, dtype, shape)".into(),
            got: kind_of(v).into(),
        })?;
        if !is_true(lookup(map, "__ndarray__")) {
            return Err(WireError::Field {
                field: what.to_string(),
                expected: "a numpy array map with __ndarray__: true".into(),
                got: "a map without it".into(),
            });
        }
        let field = |k: &str| {
            lookup(map, k).ok_or_else(|| WireError::Field {
                field: format!("{what}.{k}"),
                expected: "present".into(),
                got: "missing".into(),
            })
        };
        let data = match field("data")? {
            Value::Binary(b) => b.clone(),
            other => {
                return Err(WireError::Field {
                    field: format!("{what}.data"),
                    expected: "bytes".into(),
                    got: kind_of(other).into(),
                })
            }
        };
        let dtype = match field("dtype")? {
            Value::String(s) => s.as_str().map(DType::parse),
            Value::Binary(b) => std::str::from_utf8(b).ok().map(DType::parse),
            _ => None,
        }
        .ok_or_else(|| WireError::Field {
            field: format!("{what}.dtype"),
            expected: "a numpy dtype string".into(),
            got: "something else".into(),
        })??;
        let shape = match field("shape")? {
            Value::Array(dims) => dims
                .iter()
                .map(|d| d.as_u64().map(|u| u as usize))
                .collect::<Option<Vec<usize>>>(),
            _ => None,
        }
        .ok_or_else(|| WireError::Field {
            field: format!("{what}.shape"),
            expected: "an array of non-negative integers".into(),
            got: "something else".into(),
        })?;
        Self::new(dtype, shape, data).map_err(|e| WireError::Field {
            field: what.to_string(),
            expected: "consistent data, dtype and shape".into(),
            got: e.to_string(),
        })
    }
}

/// A msgpack bin key, as Python `bytes` keys are packed.
pub fn bin_key(k: &str) -> Value {
    Value::Binary(k.as_bytes().to_vec())
}

/// The value under `key` in a msgpack map whose keys are str or bin.
pub fn lookup<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter().find_map(|(k, v)| match k {
        Value::String(s) if s.as_str() == Some(key) => Some(v),
        Value::Binary(b) if b.as_slice() == key.as_bytes() => Some(v),
        _ => None,
    })
}

/// The key as text, when it is str or UTF-8 bin.
pub fn key_str(k: &Value) -> Option<&str> {
    match k {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn is_true(v: Option<&Value>) -> bool {
    matches!(v, Some(Value::Boolean(true)))
}

/// A short name of a value's msgpack type, for errors.
pub fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "an array",
        Value::Map(m) if is_true(lookup(m, "__ndarray__")) => "a numpy array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}
