//! A scripted pick on gym-hil's PandaPickCube through the bridge: shows that
//! the sparse success (`info["succeed"]`) and the termination arrive.
//!
//! ```text
//! cargo run --release -p expo-gym --example panda_scripted_pick -- crates/gym/examples/panda-pick-cube.toml
//! ```
//! The cube starts at (0.5, 0, 0.02) (gym-hil's default, no random
//! placement); the tool-centre point is the last three values of
//! `agent_pos`. Reach it with the gripper open, close for six steps, lift.

use expo_core::{Action, Env};
use expo_gym::{GymConfig, GymEnv};

const CUBE: [f32; 3] = [0.5, 0.0, 0.02];
/// gym-hil moves the target by 0.025 m per unit of action.
const STEP_M: f32 = 0.025;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: panda_scripted_pick CONFIG.toml")?;
    let cfg = GymConfig::from_toml_str(&std::fs::read_to_string(path)?)?;
    let mut env = GymEnv::spawn(&cfg)?;
    let mut obs = env.reset(0)?;
    let mut closing = 0;
    for t in 0..100 {
        let tcp = &obs.proprio[15..18];
        let to_cube: Vec<f32> = CUBE.iter().zip(tcp).map(|(c, p)| c - p).collect();
        let distance = to_cube.iter().map(|d| d * d).sum::<f32>().sqrt();
        // [dx, dy, dz] in [-1, 1], gripper in [0, 2]: 0 opens, 2 closes.
        let action = if closing == 0 && distance > 0.01 {
            let mut a: Vec<f32> = to_cube
                .iter()
                .map(|d| (d / STEP_M).clamp(-1.0, 1.0))
                .collect();
            a.push(0.0);
            a
        } else if closing < 6 {
            closing += 1;
            vec![0.0, 0.0, 0.0, 2.0]
        } else {
            vec![0.0, 0.0, 1.0, 2.0]
        };
        let step = env.step(&Action::new(action))?;
        obs = step.observation;
        if step.terminated || step.truncated {
            println!(
                "step {t}: reward {}, terminated {}, truncated {}, success {}; tcp z {:.3}",
                step.reward, step.terminated, step.truncated, step.success, obs.proprio[17]
            );
            env.close()?;
            return if step.success {
                Ok(())
            } else {
                Err("the episode ended without success".into())
            };
        }
    }
    Err("no success within 100 steps".into())
}
