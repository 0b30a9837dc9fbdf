//! Shared by the test binaries.

use std::sync::{Mutex, MutexGuard};

/// Seeds libtorch's global generator and holds a lock until the guard drops.
///
/// Tests in one binary run on parallel threads but share libtorch's single
/// generator; a test that checks a seeded draw (or trains from a seed) must
/// not have another test draw in between. Every seeding test takes this
/// lock, so they run one at a time.
pub fn seed(seed: i64) -> MutexGuard<'static, ()> {
    static RNG: Mutex<()> = Mutex::new(());
    let guard = RNG.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    tch::manual_seed(seed);
    guard
}
