//! Target networks: Polyak averaging and hard copies between var stores.
//!
//! Both functions pair the variables of two var stores by name (so a target
//! built with the same code under the same paths as its online network
//! matches it), check that the two name sets and all shapes agree before
//! touching anything, and then update the target in place under `no_grad`.
//! Every named variable takes part, trainable or frozen.

use std::collections::HashMap;

use tch::{nn, Tensor};

use crate::error::{NetsError, Result};

/// The pairs `(name, target, online)`, sorted by name, after checking that
/// both stores hold the same names with the same shapes.
fn pair(target: &nn::VarStore, online: &nn::VarStore) -> Result<Vec<(String, Tensor, Tensor)>> {
    let target_vars = target.variables();
    let mut online_vars: HashMap<String, Tensor> = online.variables();
    let mut names: Vec<&String> = target_vars.keys().collect();
    names.sort();
    let mut extra: Vec<&String> = online_vars
        .keys()
        .filter(|n| !target_vars.contains_key(*n))
        .collect();
    extra.sort();
    if let Some(name) = extra.first() {
        return Err(NetsError::MissingVariable {
            name: name.to_string(),
            present: "online",
            absent: "target",
        });
    }
    let mut pairs = Vec::with_capacity(names.len());
    for name in names {
        let t = &target_vars[name];
        let Some(o) = online_vars.remove(name) else {
            return Err(NetsError::MissingVariable {
                name: name.clone(),
                present: "target",
                absent: "online",
            });
        };
        if t.size() != o.size() {
            return Err(NetsError::VariableShape {
                name: name.clone(),
                target: t.size(),
                online: o.size(),
            });
        }
        if t.kind() != o.kind() {
            return Err(NetsError::Kind {
                what: format!("online variable `{name}`"),
                expected: format!("{:?} (the target's kind)", t.kind()),
                got: format!("{:?}", o.kind()),
            });
        }
        pairs.push((name.clone(), t.shallow_clone(), o));
    }
    Ok(pairs)
}

fn check_tau(tau: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&tau) {
        return Err(NetsError::Config {
            component: "polyak_update",
            field: "tau",
            reason: format!("must be in [0, 1], got {tau}"),
        });
    }
    Ok(())
}

/// `target <- (1 - tau) * target + tau * online` for every variable, paired
/// by name. Errors (leaving the target untouched) if `tau` is outside
/// `[0, 1]`, or a name is in one store only, or two namesakes differ in
/// shape or element kind.
pub fn polyak_update(target: &nn::VarStore, online: &nn::VarStore, tau: f64) -> Result<()> {
    check_tau(tau)?;
    let pairs = pair(target, online)?;
    tch::no_grad(|| -> Result<()> {
        for (_, mut t, o) in pairs {
            let o = o.f_to_device(t.device())?;
            let _ = t.f_lerp_(&o, tau)?;
        }
        Ok(())
    })
}

/// `target <- online` for every variable, paired by name; errors as
/// [`polyak_update`] does.
pub fn hard_copy(target: &nn::VarStore, online: &nn::VarStore) -> Result<()> {
    let pairs = pair(target, online)?;
    tch::no_grad(|| -> Result<()> {
        for (_, mut t, o) in pairs {
            t.f_copy_(&o)?;
        }
        Ok(())
    })
}
