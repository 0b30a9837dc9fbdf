//! Prints what a cube-pick reset asks of the grasp, per reset seed: the turn
//! the gripper needs to put its fingers within 15 degrees of a cube face
//! (`wrap_quarter(cube yaw - gripper yaw)`, in +-45 degrees: near +-45 the
//! two ways to turn are equally short), the horizontal distance from the
//! gripper to the cube, the gripper's start height and the cube's position
//! on the plate (x, y). Evaluation trial `i`
//! resets with seed 10,000,000 + i.
//!
//! `cargo run -p expo-sim --example start_yaw -- SEED...` or `-- FIRST..END`

use expo_core::Env;
use expo_sim::cube_pick::wrap_quarter;
use expo_sim::{CubePick, CubePickConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut seeds = Vec::new();
    for a in std::env::args().skip(1) {
        match a.split_once("..") {
            Some((lo, hi)) => seeds.extend(lo.parse::<u64>()?..hi.parse::<u64>()?),
            None => seeds.push(a.parse::<u64>().map_err(|e| format!("seed {a:?}: {e}"))?),
        }
    }
    if seeds.is_empty() {
        return Err("give reset seeds (or FIRST..END)".into());
    }
    let mut env = CubePick::new(CubePickConfig {
        render: false,
        ..CubePickConfig::default()
    })?;
    println!("seed turn_deg dist_cm height_cm cube_x_cm cube_y_cm");
    for seed in seeds {
        env.reset(seed)?;
        let s = env.state();
        let turn = wrap_quarter(s.cube_yaw() - s.yaw).to_degrees();
        let dist = s.cube_distance() * 100.0;
        println!(
            "{seed} {turn:.1} {dist:.1} {:.1} {:.1} {:.1}",
            s.tcp.z * 100.0,
            s.cube_pos.x * 100.0,
            s.cube_pos.y * 100.0
        );
    }
    Ok(())
}
