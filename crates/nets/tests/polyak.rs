//! Target-network updates between var stores.

mod common;

use expo_nets::{hard_copy, hard_copy_except, polyak_update, share_variables, Mlp, NetsError};
use tch::{nn, Device, Kind, Tensor};

/// Callers hold the RNG lock ([`common::seed`]).
fn net(seed: i64) -> nn::VarStore {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    Mlp::new(vs.root() / "q", 3, &[4], 2, true).unwrap();
    vs
}

fn snapshot(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<_> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn polyak_mixes_every_variable() {
    let _rng = common::seed(0);
    let target = net(1);
    let online = net(2);
    // LayerNorm starts at weight 1, bias 0 in both: move the online ones so
    // every variable has something to mix.
    tch::no_grad(|| {
        for (_, mut v) in online.variables() {
            let _ = v.g_add_(&Tensor::randn(v.size(), (Kind::Float, Device::Cpu)));
        }
    });
    let old_target = snapshot(&target);
    let online_vals = snapshot(&online);
    assert_eq!(old_target.len(), 6); // hidden0 w/b, norm0 w/b, out w/b
    polyak_update(&target, &online, 0.25).unwrap();
    let new_target = snapshot(&target);
    for ((name, old), ((_, on), (_, new))) in old_target
        .iter()
        .zip(online_vals.iter().zip(new_target.iter()))
    {
        let expected = old * 0.75 + on * 0.25;
        let diff = (new - &expected).abs().max().double_value(&[]);
        assert!(diff < 1e-6, "{name}: {diff}");
        assert!(
            (new - old).abs().max().double_value(&[]) > 1e-3,
            "{name} moved"
        );
    }
    // The online network is untouched.
    for ((_, a), (_, b)) in online_vals.iter().zip(snapshot(&online).iter()) {
        assert!(a.equal(b));
    }
}

#[test]
fn hard_copy_makes_the_target_equal() {
    let _rng = common::seed(0);
    let target = net(1);
    let online = net(2);
    hard_copy(&target, &online).unwrap();
    for ((na, a), (nb, b)) in snapshot(&target).iter().zip(snapshot(&online).iter()) {
        assert_eq!(na, nb);
        assert!(a.equal(b), "{na}");
    }
    // Still separate storage: a later update of online leaves target alone.
    tch::no_grad(|| {
        for (_, mut v) in online.variables() {
            let _ = v.g_add_scalar_(1.0);
        }
    });
    let t = snapshot(&target);
    let o = snapshot(&online);
    assert!(!t[0].1.equal(&o[0].1));
}

#[test]
fn mismatched_stores_are_errors_that_name_the_variable() {
    let _rng = common::seed(0);
    let target = net(1);
    let before = snapshot(&target);

    // An extra variable in the online store.
    let online = net(2);
    let _ = online.root().zeros("extra", &[1]);
    let err = polyak_update(&target, &online, 0.5).unwrap_err();
    assert!(matches!(err, NetsError::MissingVariable { .. }), "{err}");
    assert!(err.to_string().contains("`extra`"), "{err}");

    // A variable missing from the online store.
    let online = nn::VarStore::new(Device::Cpu);
    Mlp::new(online.root() / "q", 3, &[4], 2, false).unwrap();
    let err = hard_copy(&target, &online).unwrap_err();
    assert!(err.to_string().contains("q.norm0."), "{err}");

    // Same names, another shape.
    let online = nn::VarStore::new(Device::Cpu);
    Mlp::new(online.root() / "q", 3, &[5], 2, true).unwrap();
    let err = polyak_update(&target, &online, 0.5).unwrap_err();
    assert!(matches!(err, NetsError::VariableShape { .. }), "{err}");
    assert!(err.to_string().contains("`q.hidden0."), "{err}");

    // tau outside [0, 1].
    let online = net(2);
    assert!(polyak_update(&target, &online, 1.5).is_err());
    assert!(polyak_update(&target, &online, f64::NAN).is_err());

    // No failed call changed the target.
    for ((n, a), (_, b)) in before.iter().zip(snapshot(&target).iter()) {
        assert!(a.equal(b), "{n}");
    }
}

#[test]
fn shared_variables_are_one_storage_and_a_copy_except_them_leaves_them_alone() {
    let _rng = common::seed(0);
    let source = net(1);
    let target = net(2);
    let names: std::collections::BTreeSet<String> = source
        .variables()
        .into_keys()
        .filter(|n| n.contains("hidden0"))
        .collect();
    assert_eq!(names.len(), 2);
    share_variables(&target, &source.variables(), &names).unwrap();
    let (s, t) = (source.variables(), target.variables());
    for (name, tv) in &t {
        let same = tv.data_ptr() == s[name].data_ptr();
        assert_eq!(same, names.contains(name), "{name}");
    }
    // A change of a shared weight shows in both; a copy that skips the
    // shared ones copies the rest.
    tch::no_grad(|| {
        for (_, mut v) in source.variables() {
            let _ = v.g_add_(&Tensor::ones(v.size(), (Kind::Float, Device::Cpu)));
        }
    });
    for name in &names {
        assert!(t[name].equal(&s[name]));
    }
    let before = snapshot(&target);
    hard_copy_except(&target, &source, &names).unwrap();
    for (name, old) in before {
        assert!(
            target.variables()[&name].equal(&source.variables()[&name]),
            "{name}"
        );
        if !names.contains(&name) {
            assert!(
                !old.equal(&target.variables()[&name]),
                "{name} was not copied"
            );
        }
    }
    // A name the source lacks is refused before anything changes.
    let mut bad = names.clone();
    bad.insert("q.nope.weight".into());
    let err = share_variables(&target, &source.variables(), &bad).unwrap_err();
    assert!(err.to_string().contains("q.nope.weight"), "{err}");
}
