//! Argument checks shared by the networks: they turn what would be a libtorch
//! panic deep inside a forward pass into a [`NetsError`] that names the input.

use tch::Tensor;

use crate::error::{NetsError, Result};

/// Checks `x` against a shape pattern (`None` = any size) and returns its
/// size. `pattern` is printed in the error, e.g. `"[B, 64]"`.
pub(crate) fn shape(
    what: &str,
    x: &Tensor,
    dims: &[Option<i64>],
    pattern: &str,
) -> Result<Vec<i64>> {
    let got = x.size();
    let ok =
        got.len() == dims.len() && got.iter().zip(dims).all(|(g, d)| d.is_none_or(|d| d == *g));
    if ok {
        Ok(got)
    } else {
        Err(NetsError::Shape {
            what: what.to_string(),
            expected: pattern.to_string(),
            got,
        })
    }
}

/// Checks that `x` has the element kind and device of `like` (a weight of the
/// network it is fed to).
pub(crate) fn kind_device(what: &str, x: &Tensor, like: &Tensor) -> Result<()> {
    if x.kind() != like.kind() || x.device() != like.device() {
        return Err(NetsError::Kind {
            what: what.to_string(),
            expected: format!("{:?} on {:?}", like.kind(), like.device()),
            got: format!("{:?} on {:?}", x.kind(), x.device()),
        });
    }
    Ok(())
}

/// A dimension argument that must be at least `min`.
pub(crate) fn at_least(
    component: &'static str,
    field: &'static str,
    value: i64,
    min: i64,
) -> Result<()> {
    if value < min {
        return Err(NetsError::Config {
            component,
            field,
            reason: format!("must be at least {min}, got {value}"),
        });
    }
    Ok(())
}

/// Hidden widths: each at least 1 (an empty list is allowed: no hidden layer).
pub(crate) fn widths(component: &'static str, field: &'static str, hidden: &[i64]) -> Result<()> {
    if let Some(w) = hidden.iter().find(|&&w| w < 1) {
        return Err(NetsError::Config {
            component,
            field,
            reason: format!("every width must be at least 1, got {w} in {hidden:?}"),
        });
    }
    Ok(())
}
