//! Does the critic choose the strokes that pocket? Over evaluation trials of
//! a pool-shot checkpoint, at every decision whose candidates take the shot,
//! each of the 2N candidates is played out on a copy of the table (its C
//! actions, then the cue held still until the balls stop) and scored by
//! the outcome (a candidate that takes no shot within its chunk counts as
//! not pocketing, and stays out of the pairs below). Prints, per such decision, the pocketing share of the
//! candidates, how many take no shot, what the chosen one does, and how
//! often, of two candidates that shoot, the pocketing one outscores the
//! missing one (0.5: the critic cannot tell them apart; above: it prefers
//! the strokes that pocket); then the totals.
//! `cargo run -p expo-learner --example pool_critic -- runs/pool/checkpoint 30`

use expo_algos::expo_ft::Layout;
use expo_core::{Action, Env};
use expo_learner::{checkpoint, train::make_expo_ft, train::EVAL_SEED_BASE};
use expo_sim::{PoolShot, PoolState};

/// Plays `chunk` from `state` on `sim`, then holds the cue still: whether
/// the shot was taken within the chunk, and whether it pocketed.
fn play_out(sim: &mut PoolShot, state: PoolState, chunk: &[f32], a: usize) -> (bool, bool) {
    sim.set_state(state);
    let mut shot = false;
    for k in 0..chunk.len() / a {
        let t = sim
            .step(&Action::new(chunk[k * a..(k + 1) * a].to_vec()))
            .expect("a candidate's action is in the box");
        shot |= sim.state().shot;
        if t.terminated || t.truncated {
            return (shot, t.success);
        }
    }
    if !shot {
        return (false, false);
    }
    loop {
        let t = sim.step(&Action::new(vec![0.0; a])).expect("a still cue");
        if t.terminated || t.truncated {
            return (true, t.success);
        }
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = args
        .get(1)
        .ok_or("usage: pool_critic CHECKPOINT [TRIALS]")?;
    let dir = checkpoint::locate(std::path::Path::new(dir)).ok_or("no checkpoint there")?;
    let trials: u64 = args.get(2).map_or(Ok(30), |t| t.parse())?;
    let cfg = checkpoint::load_config(&dir)?;
    let pool = cfg.pool_shot.clone().ok_or("not a pool-shot run")?;
    let mut env = PoolShot::new(pool.clone())?;
    let mut sim = PoolShot::new(expo_sim::PoolShotConfig {
        render: false,
        time_limit: 200,
        ..pool.clone()
    })?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let a = layout.action_dim as usize;
    let mut agent = make_expo_ft(&cfg, layout)?;
    checkpoint::load(&dir, &mut agent)?;
    let mut policy = agent.acting_copy(EVAL_SEED_BASE)?;
    let (mut decisions, mut chosen_wins, mut any_wins) = (0, 0, 0);
    let (mut share_sum, mut pairs, mut ordered) = (0.0, 0u64, 0.0);
    let (mut episode_wins, mut chosen_waits) = (0, 0);
    let (mut both, mut shoot_q, mut wait_q) = (0, 0.0, 0.0);
    for i in 0..trials {
        let mut obs = env.reset(EVAL_SEED_BASE + i)?;
        'ep: loop {
            let cands = policy.candidates(&obs)?;
            let best = cands.chosen();
            let state = *env.state();
            if !state.shot {
                let outcomes: Vec<(bool, bool)> = cands
                    .chunks
                    .iter()
                    .map(|c| play_out(&mut sim, state, c, a))
                    .collect();
                if outcomes.iter().any(|o| o.0) {
                    let wins = outcomes.iter().filter(|o| o.1).count();
                    let share = wins as f64 / outcomes.len() as f64;
                    // Pairs (pockets, misses): how often the pocketing one
                    // scores higher (ties count half).
                    let (mut p, mut o) = (0u64, 0.0);
                    for (x, ox) in outcomes.iter().enumerate() {
                        for (y, oy) in outcomes.iter().enumerate() {
                            // Both take the shot: pocket against miss.
                            if ox.1 && oy.0 && !oy.1 {
                                p += 1;
                                let (sx, sy) = (cands.scores[x], cands.scores[y]);
                                o += if sx > sy {
                                    1.0
                                } else if sx == sy {
                                    0.5
                                } else {
                                    0.0
                                };
                            }
                        }
                    }
                    let waits = outcomes.iter().filter(|o| !o.0).count();
                    // Mean score of the candidates that shoot, of those
                    // that take no shot, where a decision has both.
                    let mean = |shoots: bool| {
                        let v: Vec<f32> = (0..outcomes.len())
                            .filter(|&k| outcomes[k].0 == shoots)
                            .map(|k| cands.scores[k])
                            .collect();
                        v.iter().sum::<f32>() as f64 / v.len().max(1) as f64
                    };
                    if waits > 0 && waits < outcomes.len() {
                        both += 1;
                        shoot_q += mean(true);
                        wait_q += mean(false);
                    }
                    decisions += 1;
                    chosen_waits += !outcomes[best].0 as u32;
                    share_sum += share;
                    chosen_wins += outcomes[best].1 as u32;
                    any_wins += (wins > 0) as u32;
                    pairs += p;
                    ordered += o;
                    println!(
                        "trial {i:>2}: {wins:>2}/{} candidates pocket, {waits:>2} take no shot, \
                         the chosen ({}{best}) {}; pocketing above missing in {}",
                        outcomes.len(),
                        if cands.edited[best] { "edit " } else { "base " },
                        match outcomes[best] {
                            (_, true) => "pockets",
                            (true, false) => "misses",
                            (false, _) => "takes no shot",
                        },
                        if p > 0 {
                            format!("{:.2} of {p} pairs", o / p as f64)
                        } else {
                            "no pairs".into()
                        }
                    );
                }
            }
            for k in 0..cfg.agent.replan {
                let t = env.step(&Action::new(
                    cands.chunks[best][k * a..(k + 1) * a].to_vec(),
                ))?;
                obs = t.observation;
                if t.terminated || t.truncated {
                    episode_wins += t.success as u32;
                    break 'ep;
                }
            }
        }
    }
    println!(
        "{decisions} stroke decisions over {trials} trials ({episode_wins} pocketed): \
         candidates pocket {:.1}% on average, the chosen {chosen_wins} ({:.1}%; \
         {chosen_waits} chosen take no shot), some candidate in {any_wins}; of two shots, \
         the pocketing one scores higher in {:.2} of {pairs} pairs",
        100.0 * share_sum / decisions.max(1) as f64,
        100.0 * chosen_wins as f64 / decisions.max(1) as f64,
        ordered / pairs.max(1) as f64
    );
    println!(
        "where some candidates shoot and some do not ({both} decisions), their mean \
         scores: {:.3} shooting, {:.3} not",
        shoot_q / both.max(1) as f64,
        wait_q / both.max(1) as f64
    );
    Ok(())
}
