//! The entropy temperature: gradient and sign convention.

use expo_nets::{Temperature, TemperatureConfig};
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

#[test]
fn gradient_wrt_log_alpha_is_alpha_times_entropy_gap() {
    let vs = nn::VarStore::new(Device::Cpu);
    let config = TemperatureConfig { initial_alpha: 2.0 };
    let temp = Temperature::new(vs.root() / "temperature", &config).unwrap();
    assert!((temp.value() - 2.0).abs() < 1e-6);
    assert!((temp.log_alpha().double_value(&[]) - 2f64.ln()).abs() < 1e-6);

    // entropy = (1, -2), target = -1.5: gaps (2.5, -0.5), mean 1.
    // loss = 2 * 1 = 2; d loss / d log_alpha = alpha * mean gap = 2.
    let entropy = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
    let loss = temp.loss(&entropy, -1.5).unwrap();
    assert!((loss.double_value(&[]) - 2.0).abs() < 1e-6);
    loss.backward();
    let g = temp.log_alpha().grad().double_value(&[]);
    assert!((g - 2.0).abs() < 1e-6, "{g}");
    // The entropy estimate is detached: no gradient reaches it.
    assert!(!entropy.grad().defined());
}

#[test]
fn minimising_raises_alpha_when_entropy_is_below_target() {
    let vs = nn::VarStore::new(Device::Cpu);
    let temp = Temperature::new(vs.root(), &TemperatureConfig::default()).unwrap();
    assert!((temp.value() - 1.0).abs() < 1e-9);
    let mut opt = nn::Sgd::default().build(&vs, 0.1).unwrap();
    let low = Tensor::full([4], -3.0, (Kind::Float, Device::Cpu));
    for _ in 0..5 {
        let loss = temp.loss(&low, -1.0).unwrap();
        opt.backward_step(&loss);
    }
    assert!(temp.value() > 1.0, "{}", temp.value());
    let high = Tensor::full([4], 3.0, (Kind::Float, Device::Cpu));
    let before = temp.value();
    for _ in 0..5 {
        let loss = temp.loss(&high, -1.0).unwrap();
        opt.backward_step(&loss);
    }
    assert!(temp.value() < before);
    // alpha() is detached and equals exp(log_alpha).
    assert!(!temp.alpha().requires_grad());
    assert!((temp.alpha().double_value(&[]) - temp.value()).abs() < 1e-12);
    let by_hand = temp.log_alpha().double_value(&[]).exp();
    assert!((temp.value() - by_hand).abs() < 1e-6);
}

#[test]
fn bad_inputs_are_errors() {
    let vs = nn::VarStore::new(Device::Cpu);
    for a0 in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let config = TemperatureConfig { initial_alpha: a0 };
        assert!(Temperature::new(vs.root() / "t", &config).is_err(), "{a0}");
    }
    let temp = Temperature::new(vs.root(), &TemperatureConfig::default()).unwrap();
    let wrong = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
    assert!(temp.loss(&wrong, 0.0).is_err());
    let empty = Tensor::zeros([0], (Kind::Float, Device::Cpu));
    assert!(temp.loss(&empty, 0.0).is_err());
}
