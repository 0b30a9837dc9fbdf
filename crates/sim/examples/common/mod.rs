//! What the pool-shot examples share.

use expo_sim::{PoolShot, PoolShotConfig};

/// The pool-shot task without rendering; `POOL_CONFIG=file.toml` changes
/// fields of its config.
pub fn pool_env() -> PoolShot {
    let cfg = match std::env::var("POOL_CONFIG") {
        Ok(path) => PoolShotConfig::from_file(std::path::Path::new(&path)).expect("a valid config"),
        Err(_) => PoolShotConfig::default(),
    };
    PoolShot::new(PoolShotConfig {
        render: false,
        ..cfg
    })
    .expect("the config is valid")
}
