//! How a pool-shot policy's shots go wrong: for each evaluation trial, the
//! white ball's direction and speed just after the stroke against the
//! expert's (the ghost-ball aim from the balls' start), and where the black
//! ball ends.
//! `cargo run -p expo-learner --example pool_diagnose -- runs/pool/checkpoint 30`

use expo_algos::expo_ft::Layout;
use expo_core::{Action, Env};
use expo_learner::{checkpoint, train::load_policy, train::EVAL_SEED_BASE};
use expo_sim::PoolShot;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = checkpoint::locate(std::path::Path::new(&args[1])).ok_or("no checkpoint there")?;
    let trials: u64 = args.get(2).map_or(Ok(30), |t| t.parse())?;
    let cfg = checkpoint::load_config(&dir)?;
    let pool = cfg.pool_shot.clone().ok_or("not a pool-shot run")?;
    let mut env = PoolShot::new(pool.clone())?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let (mut policy, _) = load_policy(&dir, &cfg, layout)?;
    let c = policy.replan();
    // TRACE=i: every tick of trial i (grip, yaw, the policy's action and
    // what the expert would do there).
    let trace: Option<u64> = std::env::var("TRACE").ok().and_then(|t| t.parse().ok());
    let (mut ang, mut spd) = (Vec::new(), Vec::new());
    for i in 0..trials {
        let mut obs = env.reset(EVAL_SEED_BASE + i)?;
        let (_, want_dir) = env.aim();
        let want_speed = env.stroke_speed();
        let mut before = *env.state();
        let mut stroke: Option<(f32, f32)> = None;
        let mut min_black = f32::MAX;
        let pocket = pool.pocket;
        let outcome = 'ep: loop {
            let chunk = policy.act_eval(&obs)?.chunk;
            for k in 0..c {
                let act = &chunk[k * 3..(k + 1) * 3];
                if trace == Some(i) {
                    use expo_sim::ScriptedTask;
                    let s = env.state();
                    let e = env.expert_plan().action;
                    println!(
                        "  grip ({:.3}, {:.3}) yaw {:.3} white ({:.3}, {:.3}) | policy \
                         [{:.2} {:.2} {:.2}] expert [{:.2} {:.2} {:.2}]",
                        s.grip.x,
                        s.grip.y,
                        s.yaw,
                        s.white.x,
                        s.white.y,
                        act[0],
                        act[1],
                        act[2],
                        e[0],
                        e[1],
                        e[2]
                    );
                }
                let t = env.step(&Action::new(act.to_vec()))?;
                obs = t.observation;
                let s = *env.state();
                min_black = min_black.min((s.black.x - pocket[0]).hypot(s.black.y - pocket[1]));
                if stroke.is_none() && (s.white - before.white).length() > 1e-4 {
                    let v = (s.white - before.white) * pool.control_hz as f32;
                    let got = v.normalize_or_zero();
                    let a = got.y.atan2(got.x) - want_dir.y.atan2(want_dir.x);
                    let a = (a + std::f32::consts::PI).rem_euclid(2.0 * std::f32::consts::PI)
                        - std::f32::consts::PI;
                    stroke = Some((a.to_degrees(), v.length() / want_speed));
                }
                before = s;
                if t.terminated || t.truncated {
                    let how = if t.success {
                        "pocketed"
                    } else if s.foul {
                        "foul"
                    } else if s.white_pocketed {
                        "white pocketed"
                    } else if t.truncated {
                        "time-out"
                    } else {
                        "missed"
                    };
                    break 'ep how;
                }
            }
        };
        let (a, v) = stroke.unwrap_or((f32::NAN, f32::NAN));
        if a.is_finite() {
            ang.push(a.abs());
            spd.push(v);
        }
        println!(
            "trial {i:>2}: {outcome:<14} white off the expert's line {a:>6.1} deg, \
             speed x{v:.2} of the expert's (after one tick), black's closest {:.1} cm",
            min_black * 100.0
        );
    }
    ang.sort_by(f32::total_cmp);
    spd.sort_by(f32::total_cmp);
    if !ang.is_empty() {
        println!(
            "median |angle| {:.1} deg, median speed ratio {:.2} over {} strokes",
            ang[ang.len() / 2],
            spd[spd.len() / 2],
            ang.len()
        );
    }
    Ok(())
}
