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

/// Of two candidates that both strike, one pocketing and one missing: the
/// number of such pairs and how many the pocketing one outscores (ties
/// count half).
fn ranking(outcomes: &[(bool, bool)], scores: &[f32]) -> (u64, f64) {
    let (mut pairs, mut ordered) = (0u64, 0.0);
    for (x, ox) in outcomes.iter().enumerate() {
        for (y, oy) in outcomes.iter().enumerate() {
            if ox.1 && oy.0 && !oy.1 {
                pairs += 1;
                ordered += match scores[x].total_cmp(&scores[y]) {
                    std::cmp::Ordering::Greater => 1.0,
                    std::cmp::Ordering::Equal => 0.5,
                    std::cmp::Ordering::Less => 0.0,
                };
            }
        }
    }
    (pairs, ordered)
}

/// The mean score of the candidates that strike (`shoots`) or do not.
fn mean_score(outcomes: &[(bool, bool)], scores: &[f32], shoots: bool) -> f64 {
    let v: Vec<f64> = outcomes
        .iter()
        .zip(scores)
        .filter(|(o, _)| o.0 == shoots)
        .map(|(_, s)| *s as f64)
        .collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Sums over the stroke decisions of a checkpoint's trials.
#[derive(Default)]
struct Totals {
    decisions: u32,
    pocketing_share: f64,
    chosen_wins: u32,
    chosen_waits: u32,
    any_wins: u32,
    pairs: u64,
    ordered: f64,
    /// Decisions with candidates that strike and candidates that do not,
    /// and the sums of their mean scores.
    mixed: u32,
    shoot_q: f64,
    wait_q: f64,
    episode_wins: u32,
}

impl Totals {
    /// Adds one decision's outcomes (per candidate: shot taken, pocketed);
    /// `best` is the chosen candidate.
    fn add(&mut self, i: u64, outcomes: &[(bool, bool)], scores: &[f32], best: usize, edit: bool) {
        let wins = outcomes.iter().filter(|o| o.1).count();
        let waits = outcomes.iter().filter(|o| !o.0).count();
        let (p, o) = ranking(outcomes, scores);
        if waits > 0 && waits < outcomes.len() {
            self.mixed += 1;
            self.shoot_q += mean_score(outcomes, scores, true);
            self.wait_q += mean_score(outcomes, scores, false);
        }
        self.decisions += 1;
        self.pocketing_share += wins as f64 / outcomes.len() as f64;
        self.chosen_wins += outcomes[best].1 as u32;
        self.chosen_waits += !outcomes[best].0 as u32;
        self.any_wins += (wins > 0) as u32;
        self.pairs += p;
        self.ordered += o;
        println!(
            "trial {i:>2}: {wins:>2}/{} candidates pocket, {waits:>2} take no shot, \
             the chosen ({}{best}) {}; pocketing above missing in {}",
            outcomes.len(),
            if edit { "edit " } else { "base " },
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

    fn print(&self, trials: u64) {
        let per = |x: f64| x / self.decisions.max(1) as f64;
        println!(
            "{} stroke decisions over {trials} trials ({} pocketed): candidates pocket \
             {:.1}% on average, the chosen {} ({:.1}%; {} chosen take no shot), some \
             candidate in {}; of two shots, the pocketing one scores higher in {:.2} of {} pairs",
            self.decisions,
            self.episode_wins,
            100.0 * per(self.pocketing_share),
            self.chosen_wins,
            100.0 * per(self.chosen_wins as f64),
            self.chosen_waits,
            self.any_wins,
            self.ordered / self.pairs.max(1) as f64,
            self.pairs
        );
        println!(
            "where some candidates shoot and some do not ({} decisions), their mean \
             scores: {:.3} shooting, {:.3} not",
            self.mixed,
            self.shoot_q / self.mixed.max(1) as f64,
            self.wait_q / self.mixed.max(1) as f64
        );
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
    let mut totals = Totals::default();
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
                    totals.add(i, &outcomes, &cands.scores, best, cands.edited(best));
                }
            }
            for k in 0..cfg.agent.replan {
                let t = env.step(&Action::new(
                    cands.chunks[best][k * a..(k + 1) * a].to_vec(),
                ))?;
                obs = t.observation;
                if t.terminated || t.truncated {
                    totals.episode_wins += t.success as u32;
                    break 'ep;
                }
            }
        }
    }
    totals.print(trials);
    Ok(())
}
