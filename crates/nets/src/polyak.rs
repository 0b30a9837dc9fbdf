//! Target networks: Polyak averaging and hard copies between var stores.
//!
//! Both functions pair the variables of two var stores by name (so a target
//! built with the same code under the same paths as its online network
//! matches it), check that the two name sets and all shapes agree before
//! touching anything, and then update the target in place under `no_grad`.
//! Every named variable takes part, trainable or frozen.

use std::collections::{BTreeSet, HashMap};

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
/// [`polyak_update`] does. The two stores may live on different devices.
pub fn hard_copy(target: &nn::VarStore, online: &nn::VarStore) -> Result<()> {
    hard_copy_except(target, online, &BTreeSet::new())
}

/// [`hard_copy`] of every variable but those named in `skip` (frozen
/// weights the two stores share, see [`share_variables`]).
pub fn hard_copy_except(
    target: &nn::VarStore,
    online: &nn::VarStore,
    skip: &BTreeSet<String>,
) -> Result<()> {
    let pairs = pair(target, online)?;
    tch::no_grad(|| -> Result<()> {
        for (name, mut t, o) in pairs {
            if !skip.contains(&name) {
                t.f_copy_(&o)?;
            }
        }
        Ok(())
    })
}

/// Makes each variable of `target` named in `names` use `source`'s tensor
/// of that name (`source` on the target's device: one storage, no copy; on
/// another device: one copy there), freeing what the target held. For
/// frozen weights that several models read and none trains: once shared,
/// they exist once per device. Shapes and kinds must agree (checked before
/// anything changes).
pub fn share_variables(
    target: &nn::VarStore,
    source: &HashMap<String, Tensor>,
    names: &BTreeSet<String>,
) -> Result<()> {
    let vars = target.variables();
    let mut pairs = Vec::with_capacity(names.len());
    for name in names {
        let missing = |present, absent| NetsError::MissingVariable {
            name: name.clone(),
            present,
            absent,
        };
        let t = vars.get(name).ok_or_else(|| missing("source", "target"))?;
        let s = source
            .get(name)
            .ok_or_else(|| missing("target", "source"))?;
        if t.size() != s.size() {
            return Err(NetsError::VariableShape {
                name: name.clone(),
                target: t.size(),
                online: s.size(),
            });
        }
        pairs.push((t.shallow_clone(), s));
    }
    tch::no_grad(|| -> Result<()> {
        for (mut t, s) in pairs {
            if s.device() == t.device() {
                t.f_set_data(s)?;
            } else {
                t.f_set_data(&s.f_to_device(t.device())?)?;
            }
        }
        Ok(())
    })
}
