//! How a cube-pick policy's failures go: for each evaluation trial, the
//! start (gripper to cube distance and height), how far the cube was pushed
//! before any grasp, the closest the fingertips came, where the gripper ended,
//! the values the critic gave the chosen chunks, and the ticks spent off
//! course (low beside the cube: `ScriptedTask::off_course`).
//! `cargo run -p expo-learner --example cube_diagnose -- runs/x/checkpoint 100`
//! (`TRACE=i`: every tick of trial i, the policy's action beside the
//! expert's.)

use expo_algos::expo_ft::Layout;
use expo_core::{Action, Env};
use expo_learner::{checkpoint, train::load_policy, train::EVAL_SEED_BASE};
use expo_sim::{CubePick, ScriptedTask};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = checkpoint::locate(std::path::Path::new(
        args.get(1)
            .ok_or("usage: cube_diagnose CHECKPOINT [TRIALS]")?,
    ))
    .ok_or("no checkpoint there")?;
    let trials: u64 = args.get(2).map_or(Ok(100), |t| t.parse())?;
    let cfg = checkpoint::load_config(&dir)?;
    let mut env = CubePick::new(cfg.task.clone())?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let (mut policy, _) = load_policy(&dir, &cfg, layout)?;
    let c = policy.replan();
    let a = env.action_spec().dim();
    let trace: Option<u64> = std::env::var("TRACE").ok().and_then(|t| t.parse().ok());
    println!(
        "trial ok  start_d start_z | pushed  min_d  end_d  end_z  end_open | q_first q_last edited% | off-course ticks"
    );
    let mut failed = 0;
    for i in 0..trials {
        let mut obs = env.reset(EVAL_SEED_BASE + i)?;
        let s0 = *env.state();
        let (start_d, start_z) = (s0.cube_distance(), s0.tcp.z);
        let mut min_d = f32::MAX;
        let mut pushed = 0.0f32;
        let mut off_course = 0;
        let (mut qs, mut edited, mut decisions) = (Vec::new(), 0, 0);
        let ok = 'ep: loop {
            let d = policy.act_eval(&obs)?;
            qs.push(d.q);
            edited += usize::from(d.edited);
            decisions += 1;
            for k in 0..c {
                let act = &d.chunk[k * a..(k + 1) * a];
                if trace == Some(i) {
                    let s = env.state();
                    let e = env.expert_plan().action;
                    println!(
                        "  tcp ({:.3} {:.3} {:.3}) yaw {:.2} open {:.3} cube ({:.3} {:.3}) d {:.3} \
                         q {:.3}{} | policy [{}] expert [{}]",
                        s.tcp.x,
                        s.tcp.y,
                        s.tcp.z,
                        s.yaw,
                        s.opening,
                        s.cube_pos.x,
                        s.cube_pos.y,
                        s.cube_distance(),
                        d.q,
                        if d.edited { " edited" } else { "" },
                        act.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" "),
                        e.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" "),
                    );
                }
                off_course += usize::from(env.off_course());
                let t = env.step(&Action::new(act.to_vec()))?;
                obs = t.observation;
                let s = env.state();
                min_d = min_d.min(s.cube_distance());
                if !s.grasped {
                    let moved = (s.cube_pos.x - s0.cube_pos.x).hypot(s.cube_pos.y - s0.cube_pos.y);
                    pushed = pushed.max(moved);
                }
                if t.terminated || t.truncated {
                    break 'ep t.success;
                }
            }
        };
        let s = env.state();
        if !ok {
            failed += 1;
        }
        println!(
            "{i:5} {}  {start_d:.3}   {start_z:.3}  | {pushed:.3}  {min_d:.3}  {:.3}  {:.3}  {:.3}    | {:.3}  {:.3}  {:.0} | {off_course}",
            if ok { "yes" } else { "NO " },
            s.cube_distance(),
            s.tcp.z,
            s.opening,
            qs.first().copied().unwrap_or(f32::NAN),
            qs.last().copied().unwrap_or(f32::NAN),
            100.0 * edited as f64 / decisions.max(1) as f64,
        );
    }
    println!("{}/{} succeeded", trials - failed, trials);
    Ok(())
}
