//! The scripted cube-pick expert. It reads privileged state and decides from
//! that state alone (no memory), so it can take over at any tick: it records
//! demonstrations and plays the human who intervenes in simulation (through
//! [`crate::ScriptedTask`]).

use std::f32::consts::FRAC_PI_2;

use crate::config::CubePickConfig;
use crate::cube_pick::{wrap_quarter, CubePickState};

/// Fingertip height while hovering above the cube before descending.
const HOVER_Z: f32 = 0.085;
/// Fingertip height at which the fingers close.
const GRASP_Z: f32 = 0.008;
/// Below this fingertip height, moving sideways risks hitting the cube.
const CLEAR_Z: f32 = 0.05;
/// Below `CLEAR_Z`, further than this beside the cube (horizontally) is off
/// course: a trained policy that spends a few ticks there has usually shoved
/// the cube (docs/results.md).
pub const OFF_COURSE_DIST: f32 = 0.02;
/// Proportional gains, 1/s.
const GAIN_POS: f32 = 5.0;
const GAIN_YAW: f32 = 5.0;

/// What the expert is doing at a tick (for logs and tests).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
    Retry,
}

/// The cube-pick expert's decisions.
pub struct CubePickExpert;

impl CubePickExpert {
    /// The gripper is below the height where moving sideways risks hitting
    /// the cube and more than [`OFF_COURSE_DIST`] beside it (so not about to
    /// close on it): a low approach, which shoves the cube away.
    pub fn off_course(s: &CubePickState) -> bool {
        !s.grasped && s.tcp.z < CLEAR_Z && s.cube_distance() > OFF_COURSE_DIST
    }

    /// The noise-free decision: the phase and the action.
    pub fn plan(s: &CubePickState, cfg: &CubePickConfig) -> (Phase, [f32; 5]) {
        let speed = |err: f32| (err * GAIN_POS / cfg.max_speed).clamp(-1.0, 1.0);
        let cube_size = cfg.cube_size;
        if s.grasped {
            return (Phase::Lift, [0.0, 0.0, 1.0, 0.0, -1.0]);
        }
        if s.opening < cube_size - 0.01 {
            // Shut on nothing: open and back off upwards.
            return (Phase::Retry, [0.0, 0.0, speed(HOVER_Z - s.tcp.z), 0.0, 1.0]);
        }

        // Align the closing axis with the nearest pair of cube faces.
        let yaw_err = wrap_quarter(s.cube_yaw() - s.yaw);
        let target_yaw = (s.yaw + yaw_err).clamp(-FRAC_PI_2, FRAC_PI_2);
        let yaw_cmd = ((target_yaw - s.yaw) * GAIN_YAW / cfg.max_yaw_rate).clamp(-1.0, 1.0);
        let dx = s.cube_pos.x - s.tcp.x;
        let dy = s.cube_pos.y - s.tcp.y;
        let dist = s.cube_distance();
        let low = s.tcp.z < HOVER_Z - 0.015;
        let tolerance = if low { 0.012 } else { 0.005 };
        let aligned = dist < tolerance && yaw_err.abs() < 0.06;
        let open = 1.0;

        if !aligned {
            // Rise clear of the cube first, then travel at hover height.
            let (vx, vy) = if s.tcp.z > CLEAR_Z || dist < 0.012 {
                (speed(dx), speed(dy))
            } else {
                (0.0, 0.0)
            };
            let vz = speed(HOVER_Z - s.tcp.z);
            return (Phase::Approach, [vx, vy, vz, yaw_cmd, open]);
        }
        if s.tcp.z > GRASP_Z + 0.003 {
            return (
                Phase::Descend,
                [
                    speed(dx),
                    speed(dy),
                    speed(GRASP_Z - s.tcp.z),
                    yaw_cmd,
                    open,
                ],
            );
        }
        (Phase::Close, [speed(dx), speed(dy), 0.0, yaw_cmd, -1.0])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quarter_wrap_picks_the_nearest_face() {
        assert!((wrap_quarter(0.1) - 0.1).abs() < 1e-6);
        assert!((wrap_quarter(FRAC_PI_2 + 0.1) - 0.1).abs() < 1e-6);
        assert!((wrap_quarter(-FRAC_PI_2 - 0.1) + 0.1).abs() < 1e-6);
    }
}
