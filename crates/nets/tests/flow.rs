//! The flow-matching policy: loss and sampler against the velocity net's own
//! outputs, the time distribution, and a tiny fit.

mod common;

use std::time::Instant;

use expo_nets::flow::{repeat_rows, sample_flow_time, time_embedding};
use expo_nets::{EncoderConfig, FlowConfig, FlowPolicy, NetsError, ObsEncoderConfig};
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

const CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

/// H = 2 actions of A = 2, one 8x8 camera through a one-block encoder.
fn tiny_config() -> FlowConfig {
    FlowConfig {
        horizon: 2,
        encoder: ObsEncoderConfig {
            image: EncoderConfig {
                stage_depths: vec![1],
                filters: 4,
                stem_stride: 1,
                out_dim: 8,
                // The fit thresholds below were calibrated over 16 seeds
                // with average pooling.
                pooling: expo_nets::Pooling::Average,
                ..Default::default()
            },
            proprio_dim_out: 8,
        },
        hidden: vec![64, 64],
        layer_norm: true,
        time_embed_dim: 16,
        ..Default::default()
    }
}

fn tiny(vs: &nn::VarStore) -> FlowPolicy {
    FlowPolicy::new(vs.root() / "base", &["cam"], 3, 2, &tiny_config()).unwrap()
}

#[test]
fn loss_is_the_mse_of_the_velocity_against_noise_minus_action() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = tiny(&vs);
    assert_eq!(policy.chunk_dim(), 4);
    assert_eq!(policy.feature_dim(), 16);
    let features = policy
        .encode(
            &[Tensor::rand([5, 3, 8, 8], CPU)],
            &Tensor::randn([5, 3], CPU),
        )
        .unwrap();
    assert_eq!(features.size(), vec![5, 16]);
    let actions = Tensor::rand([5, 4], CPU) * 2.0 - 1.0;
    let noise = Tensor::randn([5, 4], CPU);
    let t = Tensor::from_slice(&[0.1f32, 0.3, 0.5, 0.9, 1.0]);

    let loss = policy.loss(&features, &actions, &noise, &t).unwrap();
    assert_eq!(loss.size(), Vec::<i64>::new());
    let tt = t.unsqueeze(1);
    let x_t = &tt * &noise + (1.0 - &tt) * &actions;
    let v = policy.velocity(&features, &x_t, &t).unwrap();
    let by_hand = (v - (&noise - &actions)).square().mean(None);
    let diff = (loss.double_value(&[]) - by_hand.double_value(&[])).abs();
    assert!(diff < 1e-6, "{diff}");

    // The convenience draws its own noise and t.
    let l = policy.loss_sampled(&features, &actions).unwrap();
    assert!(l.double_value(&[]).is_finite());
    assert!(policy
        .loss(&features, &actions.narrow(1, 0, 3), &noise, &t)
        .is_err());
}

#[test]
fn euler_sampler_steps_from_noise_at_t1_to_t0_and_clamps() {
    let _rng = common::seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = tiny(&vs);
    let features = Tensor::randn([3, 16], CPU).tanh();
    let noise = Tensor::randn([3, 4], CPU) * 2.0;

    // One step: noise - v(noise, 1), clamped.
    let ones = Tensor::ones([3], CPU);
    let v1 = policy.velocity(&features, &noise, &ones).unwrap();
    let one = policy.sample(&features, &noise, 1).unwrap();
    let expected = (&noise - &v1).clamp(-1.0, 1.0);
    assert!(one.allclose(&expected, 1e-6, 1e-6, false));
    // noise * 2 puts some entries outside [-1, 1] before the clamp.
    assert!((&noise - &v1).abs().max().double_value(&[]) > 1.0);
    assert!(one.abs().max().double_value(&[]) <= 1.0);

    // Two steps: t = 1 then t = 0.5, dt = -0.5.
    let x1 = &noise - &v1 * 0.5;
    let half = Tensor::full([3], 0.5, CPU);
    let x2 = &x1 - policy.velocity(&features, &x1, &half).unwrap() * 0.5;
    let two = policy.sample(&features, &noise, 2).unwrap();
    assert!(two.allclose(&x2.clamp(-1.0, 1.0), 1e-5, 1e-5, false));

    let err = policy.sample(&features, &noise, 0).unwrap_err();
    assert!(matches!(err, NetsError::Config { .. }), "{err}");
}

#[test]
fn sample_n_lays_out_sample_i_of_obs_b_at_row_b_n_plus_i() {
    let _rng = common::seed(2);
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = tiny(&vs);
    let features = Tensor::randn([2, 16], CPU).tanh();
    let n = 3;

    tch::manual_seed(7);
    let drawn = policy.sample_n(&features, n, 4).unwrap();
    assert_eq!(drawn.size(), vec![6, 4]);
    // The same noise, as sample_n draws it, through the plain sampler one row
    // at a time.
    tch::manual_seed(7);
    let noise = Tensor::randn([6, 4], CPU);
    for b in 0..2 {
        for i in 0..n {
            let row = b * n + i;
            let one = policy
                .sample(&features.narrow(0, b, 1), &noise.narrow(0, row, 1), 4)
                .unwrap();
            assert!(
                drawn.narrow(0, row, 1).allclose(&one, 1e-5, 1e-5, false),
                "row {row}"
            );
        }
    }
    let r = repeat_rows(&Tensor::from_slice(&[1i64, 2]), 3).unwrap();
    assert_eq!(Vec::<i64>::try_from(&r).unwrap(), [1, 1, 1, 2, 2, 2]);
}

#[test]
fn training_times_follow_beta_1_5_1() {
    let _rng = common::seed(3);
    let t = sample_flow_time(200_000, Device::Cpu);
    assert!(t.min().double_value(&[]) >= 0.001);
    assert!(t.max().double_value(&[]) <= 1.0);
    // s ~ Beta(1.5, 1): E[s] = 1.5 / 2.5 = 0.6, so E[t] = 0.999 * 0.6 + 0.001.
    let mean = t.mean(None).double_value(&[]);
    assert!((mean - 0.6004).abs() < 0.005, "{mean}");
    // CDF: P(t <= 0.5) = ((0.5 - 0.001) / 0.999)^1.5 = 0.35302.
    let below = t.le(0.5).to_kind(Kind::Float).mean(None).double_value(&[]);
    assert!((below - 0.35302).abs() < 0.005, "{below}");
}

#[test]
fn time_embedding_is_sin_then_cos_over_log_spaced_periods() {
    // dim 4: periods 4e-3 and 4. At t = 0.25: 2π t / 4 = π/8 and
    // 2π t / 4e-3 = 125π.
    let e = time_embedding(&Tensor::from_slice(&[0.25f32, 0.0]), 4).unwrap();
    assert_eq!(e.size(), vec![2, 4]);
    let got: Vec<f64> = (0..4).map(|j| e.double_value(&[0, j])).collect();
    let pi8 = std::f64::consts::PI / 8.0;
    let expected = [0.0, pi8.sin(), -1.0, pi8.cos()];
    for (g, x) in got.iter().zip(expected) {
        assert!((g - x).abs() < 1e-3, "{got:?}");
    }
    // t = 0: sin 0, cos 1.
    assert_eq!(
        (0..4).map(|j| e.double_value(&[1, j])).collect::<Vec<_>>(),
        [0.0, 0.0, 1.0, 1.0]
    );
    assert!(time_embedding(&Tensor::zeros([2], CPU), 3).is_err());
}

#[test]
fn five_hundred_adam_steps_fit_two_observations() {
    let _rng = common::seed(4);
    // One intra-op thread: the same numbers on any machine, and no thread
    // oversubscription when other test binaries share the CPU.
    tch::set_num_threads(1);
    let start = Instant::now();
    let vs = nn::VarStore::new(Device::Cpu);
    let policy = tiny(&vs);
    let mut opt = nn::Adam::default().build(&vs, 1e-3).unwrap();

    // Observation 0: dark image, proprio (1, 0, 0) -> chunk0;
    // observation 1: bright image, proprio (0, 1, 0) -> chunk1.
    let image0 = Tensor::full([1, 3, 8, 8], 0.1, CPU);
    let image1 = Tensor::full([1, 3, 8, 8], 0.9, CPU);
    let p0 = Tensor::from_slice(&[1.0f32, 0.0, 0.0]).view([1, 3]);
    let p1 = Tensor::from_slice(&[0.0f32, 1.0, 0.0]).view([1, 3]);
    let chunk0 = Tensor::from_slice(&[0.5f32, -0.5, 0.3, 0.1]).view([1, 4]);
    let chunk1 = Tensor::from_slice(&[-0.4f32, 0.6, -0.2, -0.7]).view([1, 4]);
    let half = 128;
    let batch_images = Tensor::cat(
        &[
            image0.repeat([half, 1, 1, 1]),
            image1.repeat([half, 1, 1, 1]),
        ],
        0,
    );
    let batch_proprio = Tensor::cat(&[p0.repeat([half, 1]), p1.repeat([half, 1])], 0);
    let batch_actions = Tensor::cat(&[chunk0.repeat([half, 1]), chunk1.repeat([half, 1])], 0);

    // A fixed evaluation set of noise and times, so the two losses compare.
    let eval_noise = Tensor::randn([2 * half, 4], CPU);
    let eval_t = sample_flow_time(2 * half, Device::Cpu);
    let eval = |policy: &FlowPolicy| -> f64 {
        tch::no_grad(|| {
            let f = policy
                .encode(std::slice::from_ref(&batch_images), &batch_proprio)
                .unwrap();
            policy
                .loss(&f, &batch_actions, &eval_noise, &eval_t)
                .unwrap()
                .double_value(&[])
        })
    };
    let before = eval(&policy);
    for _ in 0..500 {
        let f = policy
            .encode(std::slice::from_ref(&batch_images), &batch_proprio)
            .unwrap();
        let loss = policy.loss_sampled(&f, &batch_actions).unwrap();
        opt.backward_step(&loss);
    }
    let after = eval(&policy);
    assert!(after * 5.0 < before, "loss {before} -> {after}");

    let images = Tensor::cat(&[&image0, &image1], 0);
    let proprio = Tensor::cat(&[&p0, &p1], 0);
    let targets = Tensor::cat(&[&chunk0, &chunk1], 0);
    let drawn = tch::no_grad(|| {
        let f = policy.encode(&[images], &proprio).unwrap();
        policy.sample_n(&f, 4, 10).unwrap()
    });
    // 8 chunks (4 per observation), each scored by its largest |error|.
    // Over 16 seeds of this set-up the mean of that score was at most 0.054
    // and the worst single chunk 0.21: the tails of the noise are where a
    // small net fits least.
    let diff = (drawn - repeat_rows(&targets, 4).unwrap()).abs();
    let per_chunk = diff.amax([1i64].as_slice(), false);
    let mean_err = per_chunk.mean(None).double_value(&[]);
    let worst = per_chunk.max().double_value(&[]);
    eprintln!(
        "flow fit: loss {before:.4} -> {after:.4}; chunk error mean {mean_err:.4}, worst {worst:.4}; {:?}",
        start.elapsed()
    );
    assert!(
        mean_err < 0.1,
        "sampled chunks miss their targets by {mean_err} on average"
    );
    assert!(worst < 0.4, "a sampled chunk misses its target by {worst}");
}
