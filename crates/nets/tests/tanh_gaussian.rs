//! The tanh-Gaussian head: its log-density against numbers worked out by
//! hand, and the reparameterised sampler.

mod common;

use expo_nets::{tanh_gaussian_log_prob, NetsError, TanhGaussian, TanhGaussianConfig};
use tch::{nn, Device, Kind, Tensor};

fn t(v: &[f64]) -> Tensor {
    Tensor::from_slice(v).to_kind(Kind::Float)
}

#[test]
fn log_prob_matches_the_closed_form_worked_by_hand() {
    // D = 2: z = (0.5, -1), mean = (0.2, -0.5), std = (1, 0.5).
    // log N(z; m, s) per dim = -((z-m)/s)^2 / 2 - ln s - ln(2π)/2:
    //   dim 0: -0.045 - 0 - 0.918938533 = -0.963938533
    //   dim 1: -0.5 + 0.693147181 - 0.918938533 = -0.725791353
    // log(1 - tanh(z)^2): dim 0: ln(1 - 0.462117157^2) = -0.240229014
    //                     dim 1: ln(1 - 0.761594156^2) = -0.867561661
    // log-prob = (-0.963938533 - 0.725791353) - (-0.240229014 - 0.867561661)
    //          = -1.689729886 + 1.107790675 = -0.581939211
    // (the same numbers from Python's math module: -0.5819392109667907)
    let z = t(&[0.5, -1.0]).view([1, 2]);
    let mean = t(&[0.2, -0.5]).view([1, 2]);
    let log_std = t(&[0.0, 0.5f64.ln()]).view([1, 2]);
    let lp = tanh_gaussian_log_prob(&z, &mean, &log_std).unwrap();
    assert_eq!(lp.size(), vec![1]);
    let got = lp.double_value(&[0]);
    assert!((got - -0.581_939_210_966_790_7).abs() < 1e-5, "{got}");
}

#[test]
fn log_prob_stays_finite_where_the_naive_formula_overflows() {
    // At z = 20, 1 - tanh(z)^2 is 0 in float32 and its log -inf; the stable
    // form gives 2 (ln 2 - 20 - softplus(-40)) = -38.613706.
    let z = t(&[20.0]).view([1, 1]);
    let mean = t(&[20.0]).view([1, 1]);
    let log_std = t(&[0.0]).view([1, 1]);
    let naive = z.tanh().square().neg() + 1.0;
    assert_eq!(naive.double_value(&[0, 0]), 0.0);
    let lp = tanh_gaussian_log_prob(&z, &mean, &log_std).unwrap();
    let expected = -0.918_938_533_204_672_7 + 38.613_705_638_880_11;
    assert!((lp.double_value(&[0]) - expected).abs() < 1e-4);
}

#[test]
fn log_prob_rejects_mismatched_shapes() {
    let z = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
    let bad = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
    let err = tanh_gaussian_log_prob(&z, &bad, &z).unwrap_err();
    assert!(matches!(err, NetsError::Shape { .. }), "{err}");
}

#[test]
fn sample_is_squashed_reparameterised_and_consistent_with_the_density() {
    let _rng = common::seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = TanhGaussianConfig {
        hidden: vec![16, 16],
        ..Default::default()
    };
    let head = TanhGaussian::new(vs.root() / "actor", 6, 3, &config).unwrap();
    let x = Tensor::randn([5, 6], (Kind::Float, Device::Cpu));

    let s = head.sample(&x, false).unwrap();
    assert_eq!(s.action.size(), vec![5, 3]);
    assert_eq!(s.log_prob.size(), vec![5]);
    assert!(s.action.abs().max().double_value(&[]) < 1.0);

    // Gradients reach the network through the sample (rsample).
    let loss = s.action.sum(None) + s.log_prob.sum(None);
    loss.backward();
    for (name, var) in vs.variables() {
        let g = var.grad();
        assert!(
            g.defined() && g.abs().sum(None).double_value(&[]) > 0.0,
            "{name}"
        );
    }

    // Deterministic: the mode of the pre-tanh Gaussian, log-prob at it.
    let p = head.params(&x).unwrap();
    let d = head.sample(&x, true).unwrap();
    assert!(d.action.allclose(&p.mean.tanh(), 1e-6, 1e-6, false));
    let lp = tanh_gaussian_log_prob(&p.mean, &p.mean, &p.log_std).unwrap();
    assert!(d.log_prob.allclose(&lp, 1e-6, 1e-6, false));

    // Two stochastic draws differ; the same seed repeats a draw.
    tch::manual_seed(9);
    let a = head.sample(&x, false).unwrap().action;
    let b = head.sample(&x, false).unwrap().action;
    tch::manual_seed(9);
    let a2 = head.sample(&x, false).unwrap().action;
    assert!(!a.allclose(&b, 1e-4, 1e-4, false));
    assert!(a.allclose(&a2, 0.0, 0.0, false));
}

#[test]
fn log_std_is_clamped_to_the_configured_range() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = TanhGaussianConfig {
        hidden: vec![8],
        log_std_min: -1.0,
        log_std_max: 0.5,
        ..Default::default()
    };
    let head = TanhGaussian::new(vs.root(), 2, 2, &config).unwrap();
    let x = Tensor::randn([64, 2], (Kind::Float, Device::Cpu)) * 1000.0;
    let p = head.params(&x).unwrap();
    assert!(p.log_std.min().double_value(&[]) >= -1.0);
    assert!(p.log_std.max().double_value(&[]) <= 0.5);
    // With such large inputs some rows hit the bounds.
    let at_bound = p.log_std.eq(-1.0).logical_or(&p.log_std.eq(0.5));
    assert!(at_bound.any().int64_value(&[]) == 1);

    let wrong = Tensor::zeros([3, 5], (Kind::Float, Device::Cpu));
    assert!(head.sample(&wrong, false).is_err());
    let bad = TanhGaussianConfig {
        log_std_min: 2.0,
        log_std_max: -2.0,
        ..Default::default()
    };
    assert!(TanhGaussian::new(vs.root() / "bad", 2, 2, &bad).is_err());
}

/// `sample_action` draws what `sample` does from the same generator state,
/// stochastic and deterministic.
#[test]
fn sample_action_is_samples_action_from_the_same_draw() {
    let _rng = common::seed(5);
    let vs = nn::VarStore::new(Device::Cpu);
    let head = TanhGaussian::new(vs.root() / "edit", 6, 3, &TanhGaussianConfig::default()).unwrap();
    let x = Tensor::randn([4, 6], (Kind::Float, Device::Cpu));
    for deterministic in [false, true] {
        tch::manual_seed(9);
        let full = head.sample(&x, deterministic).unwrap().action;
        tch::manual_seed(9);
        let alone = head.sample_action(&x, deterministic).unwrap();
        assert_eq!(full.size(), alone.size());
        let d = (&full - &alone).abs().max().double_value(&[]);
        assert_eq!(d, 0.0, "deterministic = {deterministic}");
    }
    // The next draw differs (the comparison above is not vacuous).
    tch::manual_seed(9);
    let first = head.sample_action(&x, false).unwrap();
    let next = head.sample_action(&x, false).unwrap();
    assert!((&next - &first).abs().max().double_value(&[]) > 1e-4);
}
