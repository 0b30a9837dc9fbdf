//! EXPO-FT's pieces on small tensors with hand-checked values.

use expo_algos::expo_ft::{
    otf_select, scaled_edit_log_prob, td_target, ExpoFt, ExpoFtConfig, Layout,
};
use expo_nets::tanh_gaussian_log_prob;
use tch::{Device, Tensor};

/// libtorch's generator is global to the process: tests that draw from it
/// take turns, so a reseeded draw is the draw the test expects.
static TORCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn torch_lock() -> std::sync::MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

fn t(v: &[f32]) -> Tensor {
    Tensor::from_slice(v)
}

#[test]
fn otf_picks_the_argmax_of_the_members_minimum() {
    // scores[e][b][k] for 3 members, 2 observations, 3 candidates.
    let scores = t(&[
        // member 0
        1.0, 5.0, 3.0, /* */ 0.0, 2.0, 9.0, //
        // member 1 (not used)
        -9.0, -9.0, -9.0, /* */ -9.0, -9.0, -9.0, //
        // member 2
        2.0, 1.0, 2.5, /* */ 4.0, 1.0, 8.0,
    ])
    .view([3, 2, 3]);
    let members = Tensor::from_slice(&[0i64, 2]);
    let (best, value) = otf_select(&scores, &members);
    // Row 0: minima (1, 1, 2.5) -> candidate 2 with 2.5.
    // Row 1: minima (0, 1, 8)   -> candidate 2 with 8.
    assert_eq!(Vec::<i64>::try_from(&best).unwrap(), vec![2, 2]);
    assert_eq!(Vec::<f32>::try_from(&value).unwrap(), vec![2.5, 8.0]);
    // With member 1 in the subset every minimum is -9 and the first wins.
    let (best, value) = otf_select(&scores, &Tensor::from_slice(&[0i64, 1]));
    assert_eq!(Vec::<i64>::try_from(&best).unwrap(), vec![0, 0]);
    assert_eq!(Vec::<f32>::try_from(&value).unwrap(), vec![-9.0, -9.0]);
}

#[test]
fn td_target_matches_a_hand_computation_with_gamma_to_the_c_and_done() {
    let g8 = 0.99f32.powi(8);
    let y = td_target(
        &t(&[0.0, 1.0, 0.5]),
        &t(&[g8, g8, 0.99f32.powi(3)]),
        &t(&[0.0, 1.0, 0.0]),
        &t(&[2.0, 3.0, 4.0]),
    );
    let y = Vec::<f32>::try_from(&y).unwrap();
    assert!((y[0] - 2.0 * 0.922_744_7).abs() < 1e-5, "{y:?}");
    assert_eq!(y[1], 1.0, "done: no bootstrap");
    assert!((y[2] - (0.5 + 4.0 * 0.970_299)).abs() < 1e-5, "{y:?}");
}

#[test]
fn edit_log_prob_matches_its_closed_form() {
    // D = 2: z = (0.3, -1.2), mean = (0.1, -1.0), log_std = (-0.5, 0.2), beta = 0.2.
    let z = t(&[0.3, -1.2]).view([1, 2]);
    let mean = t(&[0.1, -1.0]).view([1, 2]);
    let log_std = t(&[-0.5, 0.2]).view([1, 2]);
    let tanh_lp = tanh_gaussian_log_prob(&z, &mean, &log_std).unwrap();
    let got = scaled_edit_log_prob(&tanh_lp, 2, 0.2).double_value(&[0]);
    let mut want = 0.0f64;
    for (z, m, ls) in [(0.3f64, 0.1f64, -0.5f64), (-1.2, -1.0, 0.2)] {
        let s = ls.exp();
        let gauss = -0.5 * ((z - m) / s).powi(2) - ls - 0.5 * (2.0 * std::f64::consts::PI).ln();
        want += gauss - (1.0 - z.tanh().powi(2)).ln();
    }
    want -= 2.0 * 0.2f64.ln();
    assert!((got - want).abs() < 1e-5, "got {got}, closed form {want}");
}

fn tiny_config() -> ExpoFtConfig {
    let mut cfg = ExpoFtConfig {
        horizon: 4,
        replan: 2,
        num_samples: 3,
        utd: 2,
        batch_size: 4,
        flow_steps: 2,
        ..ExpoFtConfig::default()
    };
    cfg.base.horizon = 4;
    cfg.critic.members = 4;
    cfg.critic.hidden = vec![16, 16];
    cfg.edit.hidden = vec![16];
    cfg.base.hidden = vec![16];
    cfg.critic_encoder.image.filters = 4;
    cfg.critic_encoder.image.out_dim = 8;
    cfg.base.encoder = cfg.critic_encoder.clone();
    cfg
}

#[test]
fn inconsistent_configs_are_refused_with_the_reason() {
    let mut cfg = tiny_config();
    cfg.replan = 5;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(
        err.contains("replan (C = 5) must not exceed horizon (H = 4)"),
        "{err}"
    );
    let mut cfg = tiny_config();
    cfg.target_subsample = 9;
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("target_subsample"));
    let mut cfg = tiny_config();
    cfg.base.horizon = 3;
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("base.horizon"));
}

/// One 16x16 camera, 3-d proprio, 2-d actions.
fn tiny_layout() -> Layout {
    Layout {
        cameras: vec!["side".into()],
        proprio_dim: 3,
        action_dim: 2,
    }
}

/// A tiny agent (one 16x16 camera, 3-d proprio, 2-d actions) and an
/// observation for it.
fn tiny_agent() -> (ExpoFt, expo_core::Observation) {
    let layout = tiny_layout();
    let agent = ExpoFt::new(tiny_config(), layout, 0, Device::Cpu).unwrap();
    let mut cameras = std::collections::BTreeMap::new();
    cameras.insert("side".to_string(), expo_core::Image::black(16, 16));
    let obs = expo_core::Observation {
        cameras,
        proprio: vec![0.1, 0.2, 0.3],
    };
    (agent, obs)
}

#[test]
fn acting_returns_c_actions_within_bounds() {
    let _t = torch_lock();
    let (mut agent, obs) = tiny_agent();
    let d = agent.act(&obs).unwrap();
    assert_eq!(d.chunk.len(), 2 * 2);
    assert!(d.chunk.iter().all(|v| (-1.0..=1.0).contains(v)));
    assert!(d.q.is_finite());
    // Acting twice draws fresh samples from the agent's RNG.
    let d2 = agent.act(&obs).unwrap();
    assert_ne!(d.chunk, d2.chunk);
}

/// A one-step batch of `n` copies of one transition with a 16x16 camera.
fn tiny_batch(n: usize) -> expo_algos::expo_ft::ChunkBatch {
    use expo_algos::expo_ft::{ChunkBatch, ObsTensors};
    let obs = || ObsTensors {
        images: vec![Tensor::rand(
            [n as i64, 3, 16, 16],
            (tch::Kind::Float, Device::Cpu),
        )],
        proprio: Tensor::zeros([n as i64, 3], (tch::Kind::Float, Device::Cpu)),
    };
    let col = |v: f32| Tensor::full([n as i64], v as f64, (tch::Kind::Float, Device::Cpu));
    ChunkBatch {
        obs: obs(),
        next_obs: obs(),
        actions: Tensor::zeros([n as i64, 4], (tch::Kind::Float, Device::Cpu)),
        reward: col(0.0),
        discount: col(0.98),
        done: col(0.0),
        base_actions: Tensor::zeros([n as i64, 8], (tch::Kind::Float, Device::Cpu)),
    }
}

#[test]
fn the_base_steps_draw_their_own_batches_except_the_first_on_all_data() {
    let _t = torch_lock();
    use expo_algos::expo_ft::{BaseData, BatchPurpose};
    let cases = [BaseData::All, BaseData::Successful, BaseData::DemosAndHuman];
    for (base_data, base_steps) in cases.into_iter().flat_map(|d| [(d, 1), (d, 3)]) {
        let mut cfg = tiny_config();
        cfg.base_data = base_data;
        cfg.base_steps = base_steps;
        let layout = tiny_layout();
        let mut agent = ExpoFt::new(cfg, layout, 0, Device::Cpu).unwrap();
        let mut asked = Vec::new();
        let info = agent
            .update(|_, n, purpose| {
                asked.push(purpose);
                Ok(tiny_batch(n))
            })
            .unwrap();
        let base_batches = asked.iter().filter(|p| **p == BatchPurpose::Base).count();
        // On all data the first base step reuses the critic's last minibatch.
        let own = base_steps - usize::from(base_data == BaseData::All);
        assert_eq!(base_batches, own, "{base_data:?} {base_steps}");
        assert_eq!(asked.len(), 2 + base_batches, "utd = 2 critic batches");
        assert!(info.critic_loss.is_finite() && info.base_loss > 0.0);
    }
}

/// The fused acting encoders decide as the encoders one by one (same
/// seeds: the same chunk and Q up to float rounding), for the agent and a
/// published copy, with the base's and critic's encoders alike (both
/// fused) and different (the critic's alone).
#[test]
fn fused_acting_encoders_decide_as_the_unfused_ones() {
    use expo_algos::Policy;
    let _t = torch_lock();
    let (_, obs) = tiny_agent();
    let mut wider = tiny_config();
    wider.base.encoder.image.filters = 8;
    for cfg in [tiny_config(), wider] {
        let unfused_cfg = ExpoFtConfig {
            fuse_acting_encoders: false,
            ..cfg.clone()
        };
        let mut fused = ExpoFt::new(cfg, tiny_layout(), 3, Device::Cpu).unwrap();
        let mut unfused = ExpoFt::new(unfused_cfg, tiny_layout(), 3, Device::Cpu).unwrap();
        let mut copy = fused.acting_copy(5).unwrap();
        let mut unfused_copy = unfused.acting_copy(5).unwrap();
        for _ in 0..3 {
            let (a, b) = (fused.act(&obs).unwrap(), unfused.act(&obs).unwrap());
            assert!(fused.last_decision_timings().fused_encoders);
            assert!(!unfused.last_decision_timings().fused_encoders);
            let (c, d) = (
                Policy::act(&mut copy, &obs).unwrap(),
                Policy::act(&mut unfused_copy, &obs).unwrap(),
            );
            assert!(copy.last_decision_timings().fused_encoders);
            assert!(!unfused_copy.last_decision_timings().fused_encoders);
            for ((x, y), who) in [((&a, &b), "agent"), ((&c, &d), "copy")] {
                assert_eq!(x.edited, y.edited, "{who}");
                assert!((x.q - y.q).abs() < 1e-5, "{who}: Q {} vs {}", x.q, y.q);
                let diff = x
                    .chunk
                    .iter()
                    .zip(&y.chunk)
                    .map(|(p, q)| (p - q).abs())
                    .fold(0.0f32, f32::max);
                assert!(diff < 1e-5, "{who}: chunks differ by {diff}");
            }
        }
    }
}

#[test]
fn a_published_copy_acts_like_the_agent_until_the_agent_updates() {
    use expo_algos::Policy;
    let _t = torch_lock();
    let (mut agent, obs) = tiny_agent();
    let mut copy = agent.acting_copy(7).unwrap();
    assert_eq!(copy.version(), 0);
    // Same weights and the same RNG state: the same decision, bit for bit.
    let same = |agent: &mut ExpoFt, copy: &mut expo_algos::expo_ft::OtfPolicy| {
        *copy.rng_mut() = agent.rng().clone();
        let (a, b) = (agent.act(&obs).unwrap(), Policy::act(copy, &obs).unwrap());
        (a.chunk == b.chunk && a.q == b.q, a.chunk, b.chunk)
    };
    let (eq, a, b) = same(&mut agent, &mut copy);
    assert!(eq, "{a:?} vs {b:?}");
    agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
    let (eq, _, _) = same(&mut agent, &mut copy);
    assert!(!eq, "the copy must keep the old weights until published");
    agent.publish_into(&mut copy).unwrap();
    assert_eq!(copy.version(), 1);
    let (eq, a, b) = same(&mut agent, &mut copy);
    assert!(eq, "after publishing: {a:?} vs {b:?}");
    // A copy of the copy carries the weights and the version.
    let mut second = agent.acting_copy(9).unwrap();
    agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
    second.copy_from(&copy).unwrap();
    assert_eq!(second.version(), 1);
    *second.rng_mut() = copy.rng_mut().clone();
    let (x, y) = (
        Policy::act(&mut second, &obs).unwrap(),
        Policy::act(&mut copy, &obs).unwrap(),
    );
    assert_eq!(x.chunk, y.chunk);
}

/// The candidates a decision chooses among, from the same RNG state: the
/// decision's chunk is the highest-scored one and its `q` that score; the
/// last N are edits of the first N, within `edit_scale` of them.
#[test]
fn a_decisions_candidates_hold_its_chunk_as_the_best_scored() {
    use expo_algos::Policy;
    let _t = torch_lock();
    let (agent, obs) = tiny_agent();
    let mut copy = agent.acting_copy(3).unwrap();
    let mut twin = agent.acting_copy(4).unwrap();
    agent_rng_align(&mut copy, &mut twin);
    let decision = Policy::act(&mut copy, &obs).unwrap();
    let cands = twin.candidates(&obs).unwrap();
    let cfg = tiny_config();
    let n = cfg.num_samples;
    assert_eq!(cands.chunks.len(), 2 * n);
    assert_eq!(cands.scores.len(), 2 * n);
    assert!((0..2 * n).all(|i| cands.edited(i) == (i >= n)));
    let best = cands.chosen();
    assert_eq!(cands.chunks[best], decision.chunk);
    assert_eq!(cands.scores[best], decision.q);
    assert_eq!(cands.edited(best), decision.edited);
    let beta = cfg.edit_scale as f32;
    for i in 0..n {
        let (b, e) = (&cands.chunks[i], &cands.chunks[n + i]);
        assert!(b.iter().zip(e).all(|(x, y)| (x - y).abs() <= beta + 1e-6));
        assert_ne!(b, e, "candidate {i}: the edit changed nothing");
    }
    // Scores differ between candidates (a constant critic would make the
    // choice the first by default).
    assert!(cands.scores.iter().any(|s| *s != cands.scores[0]));
    // An imitation-only policy has none.
    let imitation = ExpoFt::new(
        ExpoFtConfig {
            imitation_only: true,
            ..tiny_config()
        },
        tiny_layout(),
        0,
        Device::Cpu,
    )
    .unwrap();
    let err = imitation
        .acting_copy(3)
        .unwrap()
        .candidates(&obs)
        .unwrap_err();
    assert!(err.to_string().contains("no candidates"), "{err}");
}

fn agent_rng_align(a: &mut expo_algos::expo_ft::OtfPolicy, b: &mut expo_algos::expo_ft::OtfPolicy) {
    *b.rng_mut() = a.rng_mut().clone();
}

#[test]
fn the_entropy_target_is_in_the_scaled_edits_units() {
    // D = 40 (C = 8, A = 5), beta = 0.2: -20 + 40 ln 0.2 = -84.3775; the
    // largest entropy of an edit on the [-0.2, 0.2]^40 box is 40 ln 0.4 =
    // -36.65, above it; the unadjusted -20 lies above that maximum.
    let cfg = ExpoFtConfig::default();
    assert!((cfg.target_entropy(40) - (-84.377_516)).abs() < 1e-5);
    let unadjusted = ExpoFtConfig {
        adjust_target_entropy: false,
        ..ExpoFtConfig::default()
    };
    assert_eq!(unadjusted.target_entropy(40), -20.0);
    assert!(unadjusted.target_entropy(40) > 40.0 * (2.0 * 0.2f64).ln());
    assert!(cfg.target_entropy(40) < 40.0 * (2.0 * 0.2f64).ln());
}

#[test]
fn a_reachable_entropy_target_lowers_alpha_and_an_unreachable_one_raises_it() {
    let _t = torch_lock();
    let layout = tiny_layout();
    for adjust in [true, false] {
        let cfg = ExpoFtConfig {
            adjust_target_entropy: adjust,
            ..tiny_config()
        };
        // D = C * A = 4: the fresh edit policy's entropy lies between the
        // adjusted target (-2 + 4 ln 0.2 = -8.44) and the box's maximum
        // (4 ln 0.4 = -3.67), which is below the unadjusted -2.
        let entropy_max = 4.0 * (0.4f64).ln();
        let mut agent = ExpoFt::new(cfg, layout.clone(), 0, Device::Cpu).unwrap();
        let info = agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
        assert!(
            info.edit_entropy < entropy_max && info.edit_entropy > -8.44,
            "{}",
            info.edit_entropy
        );
        if adjust {
            assert!(info.alpha < 1.0, "alpha {} should fall", info.alpha);
        } else {
            assert!(info.alpha > 1.0, "alpha {} should rise", info.alpha);
        }
    }
}

/// Adds `scale * noise` to every weight of the agent's store `name`.
fn perturb(agent: &ExpoFt, name: &str, scale: f64) {
    let (_, vs) = agent
        .var_stores()
        .into_iter()
        .find(|(n, _)| *n == name)
        .unwrap();
    tch::no_grad(|| {
        for (_, mut t) in vs.variables() {
            let _ = t.g_add_(&(t.randn_like() * scale));
        }
    });
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn the_td_target_proposes_from_the_online_base_policy() {
    let _t = torch_lock();
    let (agent, _) = tiny_agent();
    // No base-policy target is kept at all: only the Q heads have one.
    let names: Vec<&str> = agent.var_stores().iter().map(|(n, _)| *n).collect();
    assert!(!names.iter().any(|n| n.starts_with("base_")), "{names:?}");
    let batch = tiny_batch(8);
    let y = |agent: &ExpoFt| {
        tch::manual_seed(11);
        agent.td_target_with(&batch, &[0, 1], &[2, 3]).unwrap()
    };
    let before = y(&agent);
    assert_eq!(max_diff(&before, &y(&agent)), 0.0, "seeded: repeatable");
    // Moving the online base moves the proposals, so the target.
    perturb(&agent, "base", 0.5);
    assert!(max_diff(&before, &y(&agent)) > 1e-4);
    let err = agent.td_target_with(&batch, &[0, 4], &[1]).unwrap_err();
    assert!(err.to_string().contains("0..4"), "{err}");
}

#[test]
fn the_winner_is_chosen_by_one_pair_and_valued_by_another() {
    let _t = torch_lock();
    let (agent, _) = tiny_agent();
    // Make the members disagree so that the pair matters.
    perturb(&agent, "critic_target", 1.0);
    let batch = tiny_batch(8);
    let y = |choose: &[i64], value: &[i64]| {
        tch::manual_seed(5);
        agent.td_target_with(&batch, choose, value).unwrap()
    };
    // The value depends on the valuing pair for a fixed choosing pair ...
    assert!(max_diff(&y(&[0, 1], &[0, 1]), &y(&[0, 1], &[2, 3])) > 1e-5);
    // ... and the winner on the choosing pair for a fixed valuing pair.
    assert!(max_diff(&y(&[0, 1], &[1, 2]), &y(&[2, 3], &[1, 2])) > 1e-7);
    // Choosing and valuing with the same pair is the max of the minimum:
    // never below valuing another pair's winner with that pair.
    let biased = y(&[2, 3], &[2, 3]);
    let double = y(&[0, 1], &[2, 3]);
    let gap = (&biased - &double).min().double_value(&[]);
    assert!(
        gap >= -1e-6,
        "max-of-min below the double estimate by {gap}"
    );
}

#[test]
fn the_edit_step_edits_the_batchs_stored_chunk() {
    use expo_algos::expo_ft::ObsTensors;
    let _t = torch_lock();
    let batch = tiny_batch(6);
    let obs = ObsTensors {
        images: batch.obs.images.iter().map(|i| i.copy()).collect(),
        proprio: batch.obs.proprio.copy(),
    };
    let loss = |actions: &Tensor| {
        let (mut agent, _) = tiny_agent();
        tch::manual_seed(3);
        agent.edit_and_alpha_step(&obs, actions).unwrap().0
    };
    let zeros = Tensor::zeros([6, 4], (tch::Kind::Float, Device::Cpu));
    let other = Tensor::full([6, 4], 0.7, (tch::Kind::Float, Device::Cpu));
    // The same stored chunk: the same step, bit for bit; another chunk:
    // another loss (a freshly sampled base chunk would ignore it).
    assert_eq!(loss(&zeros), loss(&zeros));
    assert_ne!(loss(&zeros), loss(&other));
}

#[test]
fn a_round_accounts_for_its_wall_time_part_by_part() {
    let _t = torch_lock();
    let (mut agent, _) = tiny_agent();
    let start = std::time::Instant::now();
    agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
    let wall = start.elapsed().as_secs_f64() * 1e3;
    let t = agent.last_round_timings().clone();
    for (name, ms) in [
        ("assembly", t.assembly),
        ("augment", t.augment),
        ("td_encoders", t.td_encoders),
        ("td_propose", t.td_propose),
        ("td_score", t.td_score),
        ("critic_forward", t.critic_forward),
        ("critic_backward", t.critic_backward),
        ("critic_optimiser", t.critic_optimiser),
        ("base", t.base),
        ("edit", t.edit),
    ] {
        assert!(ms > 0.0, "{name} not measured: {t:?}");
    }
    assert!(t.total() <= wall, "{} ms of parts in {wall} ms", t.total());
    // The next round starts its own account (not the sum of both).
    let start = std::time::Instant::now();
    agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
    let wall = start.elapsed().as_secs_f64() * 1e3;
    assert!(agent.last_round_timings().total() <= wall);
}

#[test]
fn an_imitation_only_agent_acts_with_its_base_and_trains_nothing_else() {
    use expo_algos::expo_ft::BatchPurpose;
    let _t = torch_lock();
    let mut cfg = tiny_config();
    cfg.imitation_only = true;
    cfg.base_steps = 3;
    let layout = tiny_layout();
    let mut agent = ExpoFt::new(cfg, layout, 0, Device::Cpu).unwrap();
    let (_, obs) = tiny_agent();
    let snapshot = |a: &ExpoFt| -> std::collections::BTreeMap<String, Tensor> {
        a.var_stores()
            .iter()
            .flat_map(|(name, vs)| {
                vs.variables()
                    .into_iter()
                    .map(move |(k, t)| (format!("{name}/{k}"), t.copy()))
            })
            .collect()
    };
    let before = snapshot(&agent);
    let mut asked = Vec::new();
    let info = agent
        .update(|_, n, purpose| {
            asked.push(purpose);
            Ok(tiny_batch(n))
        })
        .unwrap();
    assert_eq!(asked, vec![BatchPurpose::Base; 3], "base batches only");
    assert!(info.base_loss > 0.0 && info.critic_loss == 0.0);
    assert_eq!(agent.updates(), 1);
    let after = snapshot(&agent);
    assert_eq!(before.len(), after.len());
    let changed: Vec<&String> = before
        .iter()
        .filter(|(name, a)| !a.equal(&after[*name]))
        .map(|(name, _)| name)
        .collect();
    // Only base weights moved (not every one: the batch's proprio is zero).
    assert!(changed.len() > 3, "{changed:?}");
    assert!(
        changed.iter().all(|n| n.starts_with("base/")),
        "{changed:?}"
    );
    // Acting is the base policy's own sample: the same draw as act_base.
    let mut twin = ExpoFt::new(
        agent.config().clone(),
        agent.layout().clone(),
        7,
        Device::Cpu,
    )
    .unwrap();
    let mut again = ExpoFt::new(
        agent.config().clone(),
        agent.layout().clone(),
        7,
        Device::Cpu,
    )
    .unwrap();
    let d = twin.act(&obs).unwrap();
    assert_eq!(d.chunk, again.act_base(&obs).unwrap());
    assert!(!d.edited && d.q.is_nan());
}

#[test]
fn a_frozen_base_takes_no_base_step_and_an_empty_imitation_round_is_refused() {
    use expo_algos::expo_ft::BatchPurpose;
    let _t = torch_lock();
    let mut cfg = tiny_config();
    cfg.base_steps = 0;
    let layout = tiny_layout();
    let mut agent = ExpoFt::new(cfg.clone(), layout, 0, Device::Cpu).unwrap();
    let base_before: Vec<(String, Tensor)> = {
        let mut v: Vec<_> = agent.var_stores()[5].1.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v.into_iter().map(|(k, t)| (k, t.copy())).collect()
    };
    let mut asked = Vec::new();
    let info = agent
        .update(|_, n, purpose| {
            asked.push(purpose);
            Ok(tiny_batch(n))
        })
        .unwrap();
    assert!(
        asked.iter().all(|p| *p == BatchPurpose::Critic),
        "{asked:?}"
    );
    assert!(info.base_loss.is_nan() && info.critic_loss.is_finite());
    let base = agent.var_stores()[5].1.variables();
    for (k, t) in &base_before {
        assert!(t.equal(&base[k]), "frozen base weight {k} moved");
    }
    cfg.imitation_only = true;
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("imitation_only needs base_steps"), "{err}");
}

/// Every network's weights, flattened, by store and variable name.
fn all_weights(agent: &ExpoFt) -> Vec<(String, Vec<f32>)> {
    let mut out = Vec::new();
    for (store, vs) in agent.var_stores() {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in vars {
            let v = Vec::<f32>::try_from(t.detach().flatten(0, -1)).unwrap();
            out.push((format!("{store}/{name}"), v));
        }
    }
    out
}

/// Two update rounds on `world` ranks (threads), each rank on batches of
/// its own; `sync` joins them into one Gloo group.
fn rounds_on_ranks(world: usize, sync: bool) -> Vec<Vec<(String, Vec<f32>)>> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    std::thread::scope(|s| {
        let ranks: Vec<_> = (0..world)
            .map(|rank| {
                s.spawn(move || {
                    // Rank 1 starts from other weights: joining makes them rank 0's.
                    let seed = if sync { 0 } else { rank as u64 };
                    let mut agent =
                        ExpoFt::new(tiny_config(), tiny_layout(), seed, Device::Cpu).unwrap();
                    if sync {
                        let r = expo_dist::Rendezvous {
                            addr: "127.0.0.1".into(),
                            port,
                            rank,
                            world,
                        };
                        let group =
                            expo_dist::ProcessGroup::new(&r, std::time::Duration::from_secs(30))
                                .unwrap();
                        agent.join_group(std::sync::Arc::new(group), 0).unwrap();
                    }
                    for _ in 0..2 {
                        // Each rank's batches differ (fresh random images).
                        agent.update(|_, n, _| Ok(tiny_batch(n))).unwrap();
                    }
                    all_weights(&agent)
                })
            })
            .collect();
        ranks.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn data_parallel_ranks_keep_one_set_of_weights_through_every_optimiser() {
    let _t = torch_lock();
    let initial = {
        let agent = ExpoFt::new(tiny_config(), tiny_layout(), 0, Device::Cpu).unwrap();
        all_weights(&agent)
    };
    let synced = rounds_on_ranks(2, true);
    assert_eq!(synced[0].len(), initial.len());
    for ((name, a), (_, b)) in synced[0].iter().zip(&synced[1]) {
        assert_eq!(a, b, "{name} differs between the ranks");
    }
    // Every trained store moved (the temperature and the edit policy too).
    for store in [
        "encoder",
        "critic",
        "critic_target",
        "edit",
        "temperature",
        "base",
    ] {
        let moved = synced[0]
            .iter()
            .zip(&initial)
            .filter(|((n, _), _)| n.starts_with(&format!("{store}/")))
            .any(|((_, a), (_, b))| a != b);
        assert!(moved, "{store} did not train");
    }
    // Without the group the same two ranks drift apart.
    let apart = rounds_on_ranks(2, false);
    assert!(apart[0]
        .iter()
        .zip(&apart[1])
        .any(|((_, a), (_, b))| a != b));
}
