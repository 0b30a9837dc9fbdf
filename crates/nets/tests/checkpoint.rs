//! Weight names follow the struct paths, and a safetensors checkpoint loads
//! back into networks built by the same constructors.

mod common;

use expo_nets::{
    EncoderConfig, EnsembleConfig, EnsembleMlp, FlowConfig, FlowPolicy, ObsEncoderConfig,
    Temperature, TemperatureConfig,
};
use tch::{nn, Device, Kind, Tensor};

struct Learner {
    critic: EnsembleMlp,
    temperature: Temperature,
    base: FlowPolicy,
}

fn build(vs: &nn::VarStore) -> Learner {
    let root = vs.root();
    let critic_config = EnsembleConfig {
        members: 2,
        hidden: vec![8],
        ..Default::default()
    };
    let flow_config = FlowConfig {
        horizon: 2,
        encoder: ObsEncoderConfig {
            image: EncoderConfig {
                stage_depths: vec![1],
                filters: 4,
                out_dim: 8,
                ..Default::default()
            },
            proprio_dim_out: 4,
        },
        hidden: vec![8],
        time_embed_dim: 4,
        ..Default::default()
    };
    Learner {
        critic: EnsembleMlp::new(&root / "critic", 6, 1, &critic_config).unwrap(),
        temperature: Temperature::new(
            &root / "temperature",
            &TemperatureConfig { initial_alpha: 0.5 },
        )
        .unwrap(),
        base: FlowPolicy::new(&root / "base", &["side"], 3, 2, &flow_config).unwrap(),
    }
}

#[test]
fn safetensors_keys_are_struct_paths_and_load_back() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let learner = build(&vs);
    let file =
        std::env::temp_dir().join(format!("expo-nets-ckpt-{}.safetensors", std::process::id()));
    vs.save(&file).unwrap();

    let saved = Tensor::read_safetensors(&file).unwrap();
    let names: Vec<&str> = saved.iter().map(|(n, _)| n.as_str()).collect();
    for name in [
        "critic.hidden0.weight",
        "critic.norm0.bias",
        "critic.out.weight",
        "temperature.log_alpha",
        "base.encoder.side.stem.conv.weight",
        "base.encoder.side.head.norm.weight",
        "base.encoder.proprio.linear.weight",
        "base.velocity.hidden0.weight",
        "base.velocity.out.bias",
    ] {
        assert!(names.contains(&name), "{name} not in {names:?}");
    }
    // No name was renamed to dodge a collision (tch appends `__N`).
    assert!(names.iter().all(|n| !n.contains("__")), "{names:?}");

    // A learner built from another seed, then loaded, computes the same.
    tch::manual_seed(1);
    let mut vs2 = nn::VarStore::new(Device::Cpu);
    let learner2 = build(&vs2);
    let x = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
    let before = learner2.critic.forward(&x).unwrap();
    vs2.load(&file).unwrap();
    std::fs::remove_file(&file).unwrap();
    let q1 = learner.critic.forward(&x).unwrap();
    let q2 = learner2.critic.forward(&x).unwrap();
    assert!(!q1.allclose(&before, 1e-4, 1e-4, false));
    assert!(q1.equal(&q2));
    assert!((learner2.temperature.value() - 0.5).abs() < 1e-6);
    let features = Tensor::randn([2, learner.base.feature_dim()], (Kind::Float, Device::Cpu));
    let noise = Tensor::randn([2, 4], (Kind::Float, Device::Cpu));
    let a1 = learner.base.sample(&features, &noise, 3).unwrap();
    let a2 = learner2.base.sample(&features, &noise, 3).unwrap();
    assert!(a1.equal(&a2));
}
