//! The trainable acting weights as one safetensors buffer: what an inference
//! replica receives from the learner (`expo-ft serve --role inference`).
//!
//! Names are `<store>/<variable>` (`base/flow.l0.weight`, `edit/...`); frozen
//! base weights (pi0.5's vision tower and Gemma weights under LoRA) never
//! cross: each side loads them from the same base checkpoint. Loading checks
//! that every trainable variable arrives once, with its shape and dtype, and
//! that nothing else does, so a replica built from another config is refused
//! by name instead of acting on a mix.

use std::collections::{BTreeMap, BTreeSet};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::AgentError;

/// The named tensors of `stores` (`(stem, store)`), `<stem>/<variable>`,
/// leaving out `frozen` (names within the store called `frozen.0`).
pub fn named_trainable(
    stores: &[(&str, &VarStore)],
    frozen: (&str, &BTreeSet<String>),
) -> BTreeMap<String, Tensor> {
    let mut out = BTreeMap::new();
    for (stem, vs) in stores {
        for (name, t) in vs.variables() {
            if *stem == frozen.0 && frozen.1.contains(&name) {
                continue;
            }
            out.insert(format!("{stem}/{name}"), t);
        }
    }
    out
}

/// Copies `named` into `stores` in place (see [`named_trainable`]): every
/// trainable variable must be there with its shape and dtype, and no name
/// may be left over.
pub fn load_trainable(
    stores: &[(&str, &VarStore)],
    frozen: (&str, &BTreeSet<String>),
    named: &BTreeMap<String, Tensor>,
) -> Result<(), AgentError> {
    let want = named_trainable(stores, frozen);
    let bad = |m: String| Err(AgentError::Checkpoint(format!("acting weights: {m}")));
    if let Some(extra) = named.keys().find(|k| !want.contains_key(*k)) {
        return bad(format!(
            "{extra} is not a trainable variable of this policy (a snapshot of another config?)"
        ));
    }
    // Checked whole before any copy, so a refused snapshot changes nothing.
    for (name, dst) in &want {
        let Some(src) = named.get(name) else {
            return bad(format!("{name} is missing ({} sent)", named.len()));
        };
        if src.size() != dst.size() || src.kind() != dst.kind() {
            return bad(format!(
                "{name} is {:?} {:?}, expected {:?} {:?}",
                src.kind(),
                src.size(),
                dst.kind(),
                dst.size()
            ));
        }
    }
    tch::no_grad(|| {
        for (name, dst) in &want {
            let mut dst = dst.shallow_clone();
            dst.copy_(&named[name]);
        }
    });
    Ok(())
}

fn dtype_of(kind: Kind) -> Result<Dtype, AgentError> {
    Ok(match kind {
        Kind::Float => Dtype::F32,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Half => Dtype::F16,
        Kind::Double => Dtype::F64,
        Kind::Int64 => Dtype::I64,
        other => {
            return Err(AgentError::Checkpoint(format!(
                "acting weights: tensors of kind {other:?} are not sent"
            )))
        }
    })
}

fn kind_of(dtype: Dtype) -> Result<Kind, AgentError> {
    Ok(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::F16 => Kind::Half,
        Dtype::F64 => Kind::Double,
        Dtype::I64 => Kind::Int64,
        other => {
            return Err(AgentError::Checkpoint(format!(
                "acting weights: a tensor of dtype {other:?}, expected F32, BF16, F16, F64 or I64"
            )))
        }
    })
}

/// `named` as a safetensors buffer (tensors copied to the CPU first).
pub fn encode(named: &BTreeMap<String, Tensor>) -> Result<Vec<u8>, AgentError> {
    let mut raw: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(named.len());
    for (name, t) in named {
        let t = t.detach().to_device(Device::Cpu).contiguous();
        let dtype = dtype_of(t.kind())?;
        let numel = t.numel();
        let mut bytes = vec![0u8; numel * t.kind().elt_size_in_bytes()];
        t.copy_data_u8(&mut bytes, numel);
        let shape = t.size().iter().map(|&d| d as usize).collect();
        raw.push((name.clone(), dtype, shape, bytes));
    }
    let views = raw
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.as_str(), v))
                .map_err(|e| AgentError::Checkpoint(format!("acting weights: {name}: {e:?}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::tensor::serialize(views, &None)
        .map_err(|e| AgentError::Checkpoint(format!("acting weights: serialise: {e:?}")))
}

/// A safetensors buffer back as named tensors on the CPU ([`load_trainable`]
/// copies them to the policy's device); a malformed buffer is refused, not
/// half read.
pub fn decode(bytes: &[u8]) -> Result<BTreeMap<String, Tensor>, AgentError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| {
        AgentError::Checkpoint(format!(
            "acting weights: not a safetensors buffer ({} bytes): {e:?}",
            bytes.len()
        ))
    })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let kind = kind_of(view.dtype())?;
        let size: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_data_size(view.data(), &size, kind)
            .map_err(|e| AgentError::Checkpoint(format!("acting weights: {name}: {e}")))?;
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store(seed: i64) -> VarStore {
        tch::manual_seed(seed);
        let vs = VarStore::new(Device::Cpu);
        let root = vs.root();
        let _ = root.randn("w", &[3, 4], 0.0, 1.0);
        let _ = root.randn("frozen_w", &[2], 0.0, 1.0);
        vs
    }

    #[test]
    fn weights_cross_exactly_and_frozen_ones_stay_behind() {
        let _rng = crate::torch_rng_lock();
        let (a, b) = (store(1), store(2));
        let frozen: BTreeSet<String> = ["frozen_w".to_string()].into();
        let named = named_trainable(&[("base", &a)], ("base", &frozen));
        assert_eq!(named.keys().collect::<Vec<_>>(), ["base/w"]);
        let bytes = encode(&named).unwrap();
        let back = decode(&bytes).unwrap();
        load_trainable(&[("base", &b)], ("base", &frozen), &back).unwrap();
        let (va, vb) = (a.variables(), b.variables());
        assert!(va["w"].equal(&vb["w"]));
        assert!(
            !va["frozen_w"].equal(&vb["frozen_w"]),
            "frozen ones are not sent"
        );
    }

    #[test]
    fn a_snapshot_of_another_shape_or_set_is_refused_and_changes_nothing() {
        let _rng = crate::torch_rng_lock();
        let b = store(2);
        let before = b.variables()["w"].copy();
        let none = BTreeSet::new();
        let mut named = BTreeMap::new();
        named.insert(
            "base/w".to_string(),
            Tensor::zeros([4, 3], (Kind::Float, Device::Cpu)),
        );
        named.insert(
            "base/frozen_w".to_string(),
            Tensor::zeros([2], (Kind::Float, Device::Cpu)),
        );
        let e = load_trainable(&[("base", &b)], ("base", &none), &named).unwrap_err();
        assert!(
            e.to_string().contains("base/w") && e.to_string().contains("[4, 3]"),
            "{e}"
        );
        named.insert(
            "edit/x".to_string(),
            Tensor::zeros([1], (Kind::Float, Device::Cpu)),
        );
        let e = load_trainable(&[("base", &b)], ("base", &none), &named).unwrap_err();
        assert!(e.to_string().contains("edit/x"), "{e}");
        named.clear();
        let e = load_trainable(&[("base", &b)], ("base", &none), &named).unwrap_err();
        assert!(e.to_string().contains("missing"), "{e}");
        assert!(b.variables()["w"].equal(&before));
        let e = decode(b"not safetensors").unwrap_err();
        assert!(e.to_string().contains("not a safetensors buffer"), "{e}");
    }
}
