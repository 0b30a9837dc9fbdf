//! The plain MLP and the TOML form of the configs.

mod common;

use expo_nets::{
    Activation, EncoderConfig, EnsembleConfig, FlowConfig, Mlp, MlpConfig, NetsError,
    ObsEncoderConfig, TanhGaussianConfig, TemperatureConfig,
};
use tch::{nn, Device, Kind, Tensor};

#[test]
fn forward_matches_the_layers_written_out() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let mlp = Mlp::new(vs.root() / "net", 3, &[4], 2, true).unwrap();
    let v = vs.variables();
    let mut names: Vec<_> = v.keys().cloned().collect();
    names.sort();
    assert_eq!(
        names,
        [
            "net.hidden0.bias",
            "net.hidden0.weight",
            "net.norm0.bias",
            "net.norm0.weight",
            "net.out.bias",
            "net.out.weight"
        ]
    );
    // PyTorch nn.Linear init: |w|, |b| <= 1/sqrt(fan_in).
    assert!(v["net.hidden0.weight"].abs().max().double_value(&[]) <= 1.0 / 3f64.sqrt());
    assert!(v["net.out.bias"].abs().max().double_value(&[]) <= 0.5);

    let x = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
    let h = x.matmul(&v["net.hidden0.weight"].tr()) + &v["net.hidden0.bias"];
    let mean = h.mean_dim(-1, true, Kind::Float);
    let var = (&h - &mean).square().mean_dim(-1, true, Kind::Float);
    let h = ((&h - mean) / (var + 1e-5).sqrt()).relu();
    let expected = h.matmul(&v["net.out.weight"].tr()) + &v["net.out.bias"];
    let y = mlp.forward(&x).unwrap();
    assert!(y.allclose(&expected, 1e-5, 1e-5, false));

    // Leading dimensions pass through.
    let y3 = mlp.forward(&x.view([5, 1, 3])).unwrap();
    assert_eq!(y3.size(), vec![5, 1, 2]);
    let err = mlp.forward(&Tensor::zeros([5, 4], (Kind::Float, Device::Cpu)));
    assert!(matches!(err, Err(NetsError::Shape { .. })));
}

#[test]
fn final_activation_and_no_hidden_layers() {
    let _rng = common::seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = MlpConfig {
        hidden: vec![],
        layer_norm: false,
        activation: Activation::Relu,
        final_activation: Some(Activation::Tanh),
    };
    let mlp = Mlp::from_config(vs.root(), 2, 3, &config).unwrap();
    assert_eq!(vs.variables().len(), 2);
    let x = Tensor::randn([4, 2], (Kind::Float, Device::Cpu)) * 100.0;
    let y = mlp.forward(&x).unwrap();
    assert!(y.abs().max().double_value(&[]) <= 1.0);
    assert!(Mlp::new(vs.root() / "bad", 2, &[0], 1, false).is_err());
    assert!(Mlp::new(vs.root() / "bad", 0, &[], 1, false).is_err());
}

#[test]
fn configs_read_from_toml_with_defaults_and_reject_unknown_fields() {
    let enc: EncoderConfig = toml::from_str("stage_depths = [2]\nfilters = 8").unwrap();
    assert_eq!(enc.stage_depths, vec![2]);
    assert_eq!(enc.filters, 8);
    assert_eq!(enc.out_dim, EncoderConfig::default().out_dim);
    let err = toml::from_str::<EncoderConfig>("filter = 8").unwrap_err();
    assert!(err.to_string().contains("unknown field"), "{err}");

    let text = "horizon = 4\n[encoder]\nproprio_dim_out = 16\n[encoder.image]\nfilters = 4";
    let flow: FlowConfig = toml::from_str(text).unwrap();
    assert_eq!(flow.horizon, 4);
    assert_eq!(flow.encoder.image.filters, 4);
    assert_eq!(flow.encoder.proprio_dim_out, 16);
    assert!(toml::from_str::<FlowConfig>("[encoder]\nimage_size = 64").is_err());

    let mlp: MlpConfig = toml::from_str("activation = \"gelu\"").unwrap();
    assert_eq!(mlp.activation, Activation::Gelu);
    assert!(toml::from_str::<EnsembleConfig>("member = 2").is_err());
    assert!(toml::from_str::<TanhGaussianConfig>("log_std = 1.0").is_err());
    assert!(toml::from_str::<TemperatureConfig>("alpha = 1.0").is_err());
    assert!(toml::from_str::<ObsEncoderConfig>("proprio = 1").is_err());

    // What is saved next to an artifact reads back the same.
    let paper = ObsEncoderConfig::paper();
    let text = toml::to_string(&paper).unwrap();
    assert_eq!(toml::from_str::<ObsEncoderConfig>(&text).unwrap(), paper);
}
