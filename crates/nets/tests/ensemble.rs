//! The batched ensemble against a member-by-member computation by hand.

mod common;

use std::collections::HashMap;

use expo_nets::{EnsembleConfig, EnsembleMlp, NetsError};
use tch::{nn, Device, Kind, Tensor};

const E: i64 = 3;

fn build(vs: &nn::VarStore) -> EnsembleMlp {
    let config = EnsembleConfig {
        members: E,
        hidden: vec![5, 4],
        layer_norm: true,
        ..Default::default()
    };
    EnsembleMlp::new(vs.root() / "critic", 3, 2, &config).unwrap()
}

/// Member `k` of the ensemble as a plain MLP, written out with `matmul` on
/// the weights taken from the var store by name.
fn member_by_hand(vars: &HashMap<String, Tensor>, k: i64, x: &Tensor) -> Tensor {
    let w = |name: &str| vars[&format!("critic.{name}")].get(k);
    let mut h = x.shallow_clone();
    for i in 0..2 {
        h = h.matmul(&w(&format!("hidden{i}.weight"))) + w(&format!("hidden{i}.bias"));
        let mean = h.mean_dim(-1, true, Kind::Float);
        let var = (&h - &mean).square().mean_dim(-1, true, Kind::Float);
        h = (&h - mean) / (var + 1e-5).sqrt();
        h = h * w(&format!("norm{i}.weight")) + w(&format!("norm{i}.bias"));
        h = h.relu();
    }
    h.matmul(&w("out.weight")) + w("out.bias")
}

#[test]
fn batched_members_equal_the_plain_computation() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let ens = build(&vs);
    // Move the LayerNorm affine off (1, 0) so its per-member use is tested.
    tch::no_grad(|| {
        for (name, mut v) in vs.variables() {
            if name.contains("norm") {
                let _ = v.g_add_(&(Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * 0.5));
            }
        }
    });
    let vars = vs.variables();
    let mut names: Vec<_> = vars.keys().cloned().collect();
    names.sort();
    assert_eq!(
        names,
        [
            "critic.hidden0.bias",
            "critic.hidden0.weight",
            "critic.hidden1.bias",
            "critic.hidden1.weight",
            "critic.norm0.bias",
            "critic.norm0.weight",
            "critic.norm1.bias",
            "critic.norm1.weight",
            "critic.out.bias",
            "critic.out.weight",
        ]
    );
    assert_eq!(vars["critic.hidden0.weight"].size(), vec![E, 3, 5]);
    assert_eq!(vars["critic.hidden0.bias"].size(), vec![E, 1, 5]);
    assert_eq!(vars["critic.norm1.weight"].size(), vec![E, 1, 4]);

    let x = Tensor::randn([7, 3], (Kind::Float, Device::Cpu));
    let y = ens.forward(&x).unwrap();
    assert_eq!(y.size(), vec![E, 7, 2]);
    for k in 0..E {
        let by_hand = member_by_hand(&vars, k, &x);
        let diff = (y.get(k) - by_hand).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "member {k}: {diff}");
    }
    // The members are different functions.
    for k in 1..E {
        let d = (y.get(0) - y.get(k)).abs().max().double_value(&[]);
        assert!(d > 1e-2, "members 0 and {k} agree ({d})");
    }

    // One input per member: member k reads x3[k].
    let x3 = Tensor::randn([E, 4, 3], (Kind::Float, Device::Cpu));
    let y3 = ens.forward(&x3).unwrap();
    assert_eq!(y3.size(), vec![E, 4, 2]);
    for k in 0..E {
        let by_hand = member_by_hand(&vars, k, &x3.get(k));
        assert!(
            y3.get(k).allclose(&by_hand, 1e-5, 1e-5, false),
            "member {k}"
        );
    }
}

#[test]
fn init_is_uniform_within_one_over_sqrt_fan_in() {
    let _rng = common::seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = EnsembleConfig::default();
    assert_eq!(config.members, 10);
    assert_eq!(config.hidden, vec![256, 256, 256]);
    assert!(config.layer_norm);
    EnsembleMlp::new(vs.root() / "critic", 100, 1, &config).unwrap();
    let vars = vs.variables();
    let w0 = &vars["critic.hidden0.weight"];
    let bound = 1.0 / 100f64.sqrt();
    assert!(w0.abs().max().double_value(&[]) <= bound);
    // Uniform on [-b, b] has standard deviation b / sqrt(3).
    let std = w0.std(true).double_value(&[]);
    assert!((std - bound / 3f64.sqrt()).abs() < 0.002, "{std}");
    let w1 = &vars["critic.hidden1.weight"];
    assert!(w1.abs().max().double_value(&[]) <= 1.0 / 16.0);
    assert!(vars["critic.out.bias"].abs().max().double_value(&[]) <= 1.0 / 16.0);
}

#[test]
fn gradients_reach_every_member() {
    let _rng = common::seed(2);
    let vs = nn::VarStore::new(Device::Cpu);
    let ens = build(&vs);
    let x = Tensor::randn([6, 3], (Kind::Float, Device::Cpu));
    ens.forward(&x).unwrap().square().sum(None).backward();
    for (name, var) in vs.variables() {
        let g = var.grad();
        assert!(g.defined(), "{name}");
        for k in 0..E {
            let norm = g.get(k).abs().sum(None).double_value(&[]);
            assert!(norm > 0.0, "{name}: member {k} got no gradient");
        }
    }
}

#[test]
fn wrong_shapes_are_errors() {
    let vs = nn::VarStore::new(Device::Cpu);
    let ens = build(&vs);
    for size in [vec![7, 4], vec![2, 7, 3], vec![7], vec![E, 1, 7, 3]] {
        let x = Tensor::zeros(size.as_slice(), (Kind::Float, Device::Cpu));
        let err = ens.forward(&x).unwrap_err();
        assert!(matches!(err, NetsError::Shape { .. }), "{size:?}: {err}");
    }
    let x = Tensor::zeros([2, 3], (Kind::Double, Device::Cpu));
    assert!(matches!(ens.forward(&x), Err(NetsError::Kind { .. })));
    let bad = EnsembleConfig {
        members: 0,
        ..Default::default()
    };
    assert!(EnsembleMlp::new(vs.root() / "x", 3, 1, &bad).is_err());
}

#[test]
fn a_subset_of_members_equals_those_rows_of_the_full_ensemble() {
    let vs = nn::VarStore::new(Device::Cpu);
    let ens = build(&vs);
    let x = Tensor::randn([5, ens.in_dim()], (Kind::Float, Device::Cpu));
    let full = ens.forward(&x).unwrap();
    let members = Tensor::from_slice(&[2i64, 0]);
    let part = ens.forward_members(&x, &members).unwrap();
    assert_eq!(part.size(), vec![2, 5, ens.out_dim()]);
    let want = full.index_select(0, &members);
    assert!(part.allclose(&want, 1e-6, 1e-6, false));
    // Bad member indices are errors, not panics.
    assert!(ens
        .forward_members(&x, &Tensor::from_slice(&[0i64, 99]))
        .is_err());
    assert!(ens
        .forward_members(&x, &Tensor::from_slice(&[0.5f32]))
        .is_err());
}
