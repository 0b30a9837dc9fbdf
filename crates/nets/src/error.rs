//! The one error type of this crate.

use tch::TchError;

/// What can go wrong building or running a network of this crate.
#[derive(Debug, thiserror::Error)]
pub enum NetsError {
    /// A hyperparameter (or constructor argument) is out of range.
    #[error("{component}: invalid `{field}`: {reason}")]
    Config {
        component: &'static str,
        field: &'static str,
        reason: String,
    },
    /// A tensor passed in does not have the documented shape.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape {
        what: String,
        expected: String,
        got: Vec<i64>,
    },
    /// A tensor passed in has the wrong element kind or sits on the wrong device.
    #[error("{what}: expected a {expected} tensor, got {got}")]
    Kind {
        what: String,
        expected: String,
        got: String,
    },
    /// A variable of one var store has no namesake in the other.
    #[error("variable `{name}` is in the {present} var store but not in the {absent} one")]
    MissingVariable {
        name: String,
        present: &'static str,
        absent: &'static str,
    },
    /// Namesake variables of two var stores differ in shape.
    #[error("variable `{name}`: target shape {target:?}, online shape {online:?}")]
    VariableShape {
        name: String,
        target: Vec<i64>,
        online: Vec<i64>,
    },
    /// libtorch refused an operation whose inputs this crate had not validated.
    #[error(transparent)]
    Torch(#[from] TchError),
}

pub type Result<T, E = NetsError> = std::result::Result<T, E>;
