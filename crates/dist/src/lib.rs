//! Data-parallel learning on libtorch's own distributed layer: a c10d
//! `TCPStore` rendezvous and a Gloo process group (both in `libtorch_cpu`),
//! reached through a small C++ shim (`src/shim.cpp`) because tch does not
//! expose them. Ranks find each other with torchrun's variables
//! (`MASTER_ADDR`, `MASTER_PORT`, `RANK`, `WORLD_SIZE`); every collective
//! gives up after the group's timeout with the error libtorch raised, so a
//! rank that dies makes the others fail rather than hang.
//!
//! NCCL (CUDA) groups are not built, and the Gloo group has not been tried
//! on CUDA tensors (no GPU has been at hand).

use std::ffi::{c_char, c_int, CStr, CString};
use std::time::Duration;

use tch::{Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum DistError {
    #[error("distributed set-up: {0}")]
    Config(String),
    /// What libtorch's c10d raised (a peer gone, a timeout, a refused
    /// connection), with the collective that raised it.
    #[error("{op} on rank {rank} of {world}: {message}")]
    Collective {
        op: &'static str,
        rank: usize,
        world: usize,
        message: String,
    },
}

#[repr(C)]
struct RawPg {
    _private: [u8; 0],
}

// The tensor handles tch passes are `at::Tensor*` (torch-sys's C_tensor).
type RawTensor = *mut std::ffi::c_void;

extern "C" {
    fn expo_dist_has_gloo() -> c_int;
    fn expo_dist_free_str(s: *mut c_char);
    fn expo_pg_new(
        addr: *const c_char,
        port: u16,
        rank: c_int,
        world: c_int,
        timeout_ms: i64,
        err: *mut *mut c_char,
    ) -> *mut RawPg;
    fn expo_pg_free(pg: *mut RawPg);
    fn expo_pg_all_reduce_mean(
        pg: *mut RawPg,
        tensors: *const RawTensor,
        n: usize,
        err: *mut *mut c_char,
    ) -> c_int;
    fn expo_pg_broadcast(
        pg: *mut RawPg,
        tensors: *const RawTensor,
        n: usize,
        root: c_int,
        err: *mut *mut c_char,
    ) -> c_int;
    fn expo_pg_barrier(pg: *mut RawPg, err: *mut *mut c_char) -> c_int;
}

/// Whether this build has the Gloo process group (it needs Gloo's headers
/// at build time: Debian's libgloo-dev).
pub fn has_gloo() -> bool {
    // SAFETY: a constant of the shim.
    unsafe { expo_dist_has_gloo() == 1 }
}

/// Takes the shim's error message (and frees it).
fn take(err: *mut c_char) -> String {
    if err.is_null() {
        return "no message".into();
    }
    // SAFETY: the shim hands back a NUL-terminated malloc'ed string.
    let text = unsafe { CStr::from_ptr(err) }
        .to_string_lossy()
        .into_owned();
    unsafe { expo_dist_free_str(err) };
    // libtorch's messages carry a C++ backtrace after the first lines.
    text.lines()
        .take_while(|l| !l.starts_with("Exception raised from"))
        .collect::<Vec<_>>()
        .join(" ")
        .trim()
        .to_string()
}

/// Where the ranks meet and who this one is: torchrun's variables.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rendezvous {
    pub addr: String,
    pub port: u16,
    pub rank: usize,
    pub world: usize,
}

impl Rendezvous {
    /// From `MASTER_ADDR`, `MASTER_PORT`, `RANK` and `WORLD_SIZE`; `None`
    /// where `WORLD_SIZE` is unset (a single process).
    pub fn from_env() -> Result<Option<Self>, DistError> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// As [`Self::from_env`], from any lookup (tests pass their own).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, DistError> {
        let Some(world) = var("WORLD_SIZE") else {
            return Ok(None);
        };
        // torchrun's agent holds a store on MASTER_PORT and has its workers
        // join it; here rank 0 hosts the store itself, so it could not.
        if var("TORCHELASTIC_USE_AGENT_STORE").is_some_and(|v| v.trim() == "True") {
            return Err(DistError::Config(
                "launched by torchrun, whose agent holds the rendezvous store on MASTER_PORT: \
                 expo-dist's rank 0 hosts its own, so start each rank yourself with \
                 MASTER_ADDR, MASTER_PORT, RANK and WORLD_SIZE set (docs/scale.md)"
                    .into(),
            ));
        }
        let num = |name: &str, text: Option<String>| -> Result<u64, DistError> {
            let text = text
                .ok_or_else(|| DistError::Config(format!("WORLD_SIZE is set but {name} is not")))?;
            text.trim().parse::<u64>().map_err(|_| {
                DistError::Config(format!("{name} = {text:?}: expected a whole number"))
            })
        };
        let world = num("WORLD_SIZE", Some(world))? as usize;
        let rank = num("RANK", var("RANK"))? as usize;
        let port = num("MASTER_PORT", var("MASTER_PORT"))?;
        let addr = var("MASTER_ADDR").unwrap_or_else(|| "127.0.0.1".into());
        let r = Rendezvous {
            addr,
            port: u16::try_from(port).map_err(|_| {
                DistError::Config(format!("MASTER_PORT = {port}: expected 1..65535"))
            })?,
            rank,
            world,
        };
        r.validate()?;
        Ok(Some(r))
    }

    fn validate(&self) -> Result<(), DistError> {
        if self.world == 0 || self.rank >= self.world {
            return Err(DistError::Config(format!(
                "RANK = {} of WORLD_SIZE = {}: expected 0 <= RANK < WORLD_SIZE",
                self.rank, self.world
            )));
        }
        if self.port == 0 {
            return Err(DistError::Config(
                "MASTER_PORT = 0: expected 1..65535".into(),
            ));
        }
        Ok(())
    }
}

/// A Gloo process group of `world` ranks.
pub struct ProcessGroup {
    raw: *mut RawPg,
    rank: usize,
    world: usize,
}

// SAFETY: the handle owns its c10d store and group, which nothing else
// points at; libtorch's process groups may be called from any thread, and
// every method here waits for its own collective. (Collectives issued from
// several threads at once would have to be issued in the same order on
// every rank; the learner issues them from one thread.)
unsafe impl Send for ProcessGroup {}
unsafe impl Sync for ProcessGroup {}

/// Turns libtorch's flight recorder off (`TORCH_FR_BUFFER_SIZE=0`) before
/// the first group, unless either of its variables is set. The recorder (a
/// trace of collectives in one process-wide buffer, for dumps after a hang)
/// writes its map of group statuses before it takes its lock
/// (`FlightRecorder::recordWithResetEnabled`), so two groups in one process
/// that start collectives at once can corrupt the map: the two-rank tests,
/// whose ranks are threads, died with SIGSEGV in it about once in 800 runs
/// (the core's backtrace: `_M_release` under `recordWithResetEnabled` under
/// `ProcessGroupGloo::enqueue`). Nothing here reads its trace.
fn disable_flight_recorder() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let set = |k: &str| std::env::var_os(k).is_some();
        if !set("TORCH_FR_BUFFER_SIZE") && !set("TORCH_NCCL_TRACE_BUFFER_SIZE") {
            std::env::set_var("TORCH_FR_BUFFER_SIZE", "0");
        }
    });
}

impl ProcessGroup {
    /// Joins the group (blocks until every rank has, or `timeout`). Rank 0
    /// hosts the rendezvous store on `addr:port`.
    pub fn new(r: &Rendezvous, timeout: Duration) -> Result<Self, DistError> {
        r.validate()?;
        disable_flight_recorder();
        let addr = CString::new(r.addr.as_str())
            .map_err(|_| DistError::Config(format!("MASTER_ADDR {:?} holds a NUL", r.addr)))?;
        let mut err = std::ptr::null_mut();
        // SAFETY: valid C string; the shim catches every exception.
        let raw = unsafe {
            expo_pg_new(
                addr.as_ptr(),
                r.port,
                r.rank as c_int,
                r.world as c_int,
                timeout.as_millis().min(i64::MAX as u128) as i64,
                &mut err,
            )
        };
        if raw.is_null() {
            return Err(DistError::Collective {
                op: "joining the process group",
                rank: r.rank,
                world: r.world,
                message: format!("{} (rendezvous {}:{})", take(err), r.addr, r.port),
            });
        }
        Ok(Self {
            raw,
            rank: r.rank,
            world: r.world,
        })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world(&self) -> usize {
        self.world
    }

    fn check(&self, op: &'static str, rc: c_int, err: *mut c_char) -> Result<(), DistError> {
        if rc == 0 {
            return Ok(());
        }
        Err(DistError::Collective {
            op,
            rank: self.rank,
            world: self.world,
            message: take(err),
        })
    }

    /// Groups tensors by element type (one flat buffer per type).
    fn by_kind(tensors: &[Tensor]) -> Vec<Vec<RawTensor>> {
        let mut groups: Vec<(Kind, Vec<RawTensor>)> = Vec::new();
        for t in tensors {
            let kind = t.kind();
            let ptr = t.as_ptr() as RawTensor;
            match groups.iter_mut().find(|(k, _)| *k == kind) {
                Some((_, g)) => g.push(ptr),
                None => groups.push((kind, vec![ptr])),
            }
        }
        groups.into_iter().map(|(_, g)| g).collect()
    }

    /// Replaces every tensor (in place) by its mean over the ranks. Every
    /// rank must pass tensors of the same shapes in the same order.
    pub fn all_reduce_mean(&self, tensors: &[Tensor]) -> Result<(), DistError> {
        for group in Self::by_kind(tensors) {
            let mut err = std::ptr::null_mut();
            // SAFETY: the handles are live tch tensors borrowed for the call.
            let rc =
                unsafe { expo_pg_all_reduce_mean(self.raw, group.as_ptr(), group.len(), &mut err) };
            self.check("all-reduce", rc, err)?;
        }
        Ok(())
    }

    /// Every rank's tensors become (in place) those of rank `root`.
    pub fn broadcast(&self, tensors: &[Tensor], root: usize) -> Result<(), DistError> {
        if root >= self.world {
            return Err(DistError::Config(format!(
                "broadcast from rank {root}: expected a rank below {}",
                self.world
            )));
        }
        for group in Self::by_kind(tensors) {
            let mut err = std::ptr::null_mut();
            // SAFETY: as above.
            let rc = unsafe {
                expo_pg_broadcast(
                    self.raw,
                    group.as_ptr(),
                    group.len(),
                    root as c_int,
                    &mut err,
                )
            };
            self.check("broadcast", rc, err)?;
        }
        Ok(())
    }

    /// Waits until every rank has reached it.
    pub fn barrier(&self) -> Result<(), DistError> {
        let mut err = std::ptr::null_mut();
        // SAFETY: a live group.
        let rc = unsafe { expo_pg_barrier(self.raw, &mut err) };
        self.check("barrier", rc, err)
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: created by expo_pg_new, freed once.
        unsafe { expo_pg_free(self.raw) }
    }
}
