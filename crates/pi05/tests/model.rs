//! pi0.5 at the tiny configuration with random weights, on the CPU:
//! shapes, masks, the prefix cache, LoRA, save and load.

use expo_pi05::load::{load_adapters, load_checkpoint, load_tensors, save_adapters, save_weights};
use expo_pi05::{LoraConfig, Pi05, Pi05Config, Pi05Error, Pi05Observation};
use tch::{Device, Kind, Tensor};

/// libtorch's global RNG is shared by the tests of this binary.
fn torch_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

fn model(cfg: Pi05Config) -> Pi05 {
    tch::manual_seed(0);
    let m = Pi05::new(cfg, Device::Cpu).unwrap();
    // Draw every weight (fresh adaRMS dense layers are zero, which would
    // make the expert's layers the identity).
    tch::no_grad(|| {
        for (_, mut t) in m.weights().variables() {
            let r = Tensor::randn_like(&t) * 0.1;
            t.copy_(&r);
        }
    });
    m
}

/// Two observations: two cameras (the second one missing for element 1)
/// and 12 prompt tokens (the last 4 padding for element 1).
fn observation(cfg: &Pi05Config) -> Pi05Observation {
    let s = cfg.vision.image_size as i64;
    let img = || Tensor::rand([2, 3, s, s], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let mask = Tensor::from_slice(&[
        true, true, true, true, true, true, true, true, false, false, false, false,
    ]);
    let token_mask = Tensor::stack(&[Tensor::ones([12], (Kind::Bool, Device::Cpu)), mask], 0);
    Pi05Observation {
        images: vec![img(), img()],
        image_masks: vec![
            Tensor::from_slice(&[true, true]),
            Tensor::from_slice(&[true, false]),
        ],
        tokens: Tensor::randint(cfg.vocab_size as i64, [2, 12], (Kind::Int64, Device::Cpu)),
        token_mask,
    }
}

/// Whether two models sample exactly the same actions for one observation
/// batch and one noise.
fn same_samples(a: &Pi05, b: &Pi05, cfg: &Pi05Config) -> bool {
    let obs = observation(cfg);
    let noise = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    a.sample(&obs, &noise)
        .unwrap()
        .equal(&b.sample(&obs, &noise).unwrap())
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

#[test]
fn shapes_follow_the_config() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let obs = observation(&cfg);
    let prefix = m.embed_prefix(&obs).unwrap();
    // 2 cameras x 16 patches + 12 tokens.
    assert_eq!(prefix.embs.size(), [2, 2 * 16 + 12, 64]);
    assert_eq!(prefix.pad_masks.size(), [2, 44]);
    // Element 1: its second camera's 16 tokens and 4 prompt tokens are padding.
    assert_eq!(
        prefix.pad_masks.get(0).sum(Kind::Int64).int64_value(&[]),
        44
    );
    assert_eq!(
        prefix.pad_masks.get(1).sum(Kind::Int64).int64_value(&[]),
        44 - 16 - 4
    );
    let x = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[0.3f32, 0.9]);
    let suffix = m.embed_suffix(&x, &t).unwrap();
    assert_eq!(suffix.embs.size(), [2, 5, 32]);
    assert_eq!(suffix.cond.size(), [2, 32]);
    let v = m.velocity(&prefix, &x, &t).unwrap();
    assert_eq!(v.size(), [2, 5, 8]);
    let loss = m.loss(&obs, &x, &Tensor::randn_like(&x), &t).unwrap();
    assert_eq!(loss.size(), [2, 5, 8]);
    assert!(loss.isfinite().all().int64_value(&[]) == 1);
    let a = m
        .sample_n(
            &obs,
            3,
            &Tensor::randn([6, 5, 8], (Kind::Float, Device::Cpu)),
        )
        .unwrap();
    assert_eq!(a.size(), [6, 5, 8]);
}

#[test]
fn the_prefix_never_attends_to_the_suffix() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let obs = observation(&cfg);
    let prefix = m.embed_prefix(&obs).unwrap();
    let x1 = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let x2 = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu)) * 3.0;
    let t = Tensor::from_slice(&[0.3f32, 0.9]);
    let o1 = m
        .forward_joint(&prefix, &m.embed_suffix(&x1, &t).unwrap())
        .unwrap();
    let o2 = m
        .forward_joint(&prefix, &m.embed_suffix(&x2, &t).unwrap())
        .unwrap();
    let (p1, s1, kv1) = (o1.prefix, o1.suffix, o1.kvs);
    let (p2, s2, kv2) = (o2.prefix, o2.suffix, o2.kvs);
    // Other actions change the suffix's outputs but not one value of a
    // real prefix token (a padding token sees nothing, so its row of the
    // softmax is uniform over everything: garbage, as in the reference,
    // and masked out of every real token's view).
    assert!(max_abs_diff(&s1, &s2) > 1e-3);
    let real = prefix.pad_masks.unsqueeze(-1).to_kind(Kind::Float);
    assert_eq!(max_abs_diff(&(&p1 * &real), &(&p2 * &real)), 0.0);
    assert!(
        max_abs_diff(&p1, &p2) > 0.0,
        "padding rows do see the suffix"
    );
    // Nor the real prefix tokens' keys in any layer.
    let p = prefix.embs.size()[1];
    let real_k = prefix.pad_masks.view([2, 1, p, 1]).to_kind(Kind::Float);
    for (a, b) in kv1.iter().zip(&kv2) {
        let (ka, kb) = (a.k.narrow(2, 0, p), b.k.narrow(2, 0, p));
        assert_eq!(max_abs_diff(&(ka * &real_k), &(kb * &real_k)), 0.0);
    }
    // The suffix does attend to the prefix: other images change it.
    let mut obs2 = observation(&cfg);
    obs2.tokens = obs.tokens.shallow_clone();
    let prefix2 = m.embed_prefix(&obs2).unwrap();
    let s3 = m
        .forward_joint(&prefix2, &m.embed_suffix(&x1, &t).unwrap())
        .unwrap()
        .suffix;
    assert!(max_abs_diff(&s1, &s3) > 1e-3);
}

#[test]
fn padding_is_invisible() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let obs = observation(&cfg);
    let x = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[0.3f32, 0.9]);
    let v = m.velocity(&m.embed_prefix(&obs).unwrap(), &x, &t).unwrap();
    // Change what sits under element 1's masks: its missing camera and its
    // padded prompt tokens.
    let mut other = observation(&cfg);
    other.images[0] = obs.images[0].shallow_clone();
    let img1 = obs.images[1].copy();
    img1.get(1).copy_(&other.images[1].get(1));
    other.images[1] = img1;
    let tokens = obs.tokens.copy();
    tokens
        .get(1)
        .narrow(0, 8, 4)
        .copy_(&other.tokens.get(1).narrow(0, 8, 4));
    other.tokens = tokens;
    other.token_mask = obs.token_mask.shallow_clone();
    let v2 = m
        .velocity(&m.embed_prefix(&other).unwrap(), &x, &t)
        .unwrap();
    assert!(
        max_abs_diff(&v.get(1), &v2.get(1)) < 1e-5,
        "{}",
        max_abs_diff(&v, &v2)
    );
}

#[test]
fn cached_and_uncached_velocities_and_samples_agree() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let obs = observation(&cfg);
    let x = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[1.0f32, 0.45]);
    let uncached = m.velocity(&m.embed_prefix(&obs).unwrap(), &x, &t).unwrap();
    let cache = m.prefix_cache(&obs).unwrap();
    let cached = m.velocity_cached(&cache, &x, &t).unwrap();
    let scale = uncached.abs().max().double_value(&[]);
    assert!(scale > 1e-3);
    assert!(max_abs_diff(&uncached, &cached) < 1e-5 * scale.max(1.0));
    // A 10-step sample through the cache equals one that recomputes the
    // prefix every step.
    let noise = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let sampled = m.sample(&obs, &noise).unwrap();
    let prefix = m.embed_prefix(&obs).unwrap();
    let mut xt = noise.copy();
    let dt = -0.1f32;
    let mut time = 1.0f32;
    while time >= -dt / 2.0 {
        let v = m
            .velocity(
                &prefix,
                &xt,
                &Tensor::full([2], time as f64, (Kind::Float, Device::Cpu)),
            )
            .unwrap();
        let next = &xt + v * dt as f64;
        xt = next;
        time += dt;
    }
    assert!(max_abs_diff(&sampled, &xt) < 1e-4);
    // N samples per observation share one cache: sample k of observation b
    // equals a single sample of b with the same noise.
    let noise3 = Tensor::randn([6, 5, 8], (Kind::Float, Device::Cpu));
    let many = m.sample_n(&obs, 3, &noise3).unwrap();
    let one = m
        .sample(&obs, &Tensor::stack(&[noise3.get(2), noise3.get(5)], 0))
        .unwrap();
    assert!(max_abs_diff(&many.get(2), &one.get(0)) < 1e-5);
    assert!(max_abs_diff(&many.get(5), &one.get(1)) < 1e-5);
}

fn lora_config() -> Pi05Config {
    let mut cfg = Pi05Config::tiny();
    cfg.vlm_lora = Some(LoraConfig {
        rank: 4,
        alpha: 4.0,
        zero_init_b: true,
    });
    cfg.expert_lora = Some(LoraConfig {
        rank: 8,
        alpha: 8.0,
        zero_init_b: true,
    });
    cfg.freeze_vision = true;
    cfg
}

#[test]
fn lora_with_zero_b_leaves_outputs_unchanged_and_trains_only_adapters_and_heads() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let plain = model(Pi05Config::tiny());
    let path = dir.path().join("w.safetensors");
    save_weights(&plain, &path).unwrap();
    let mut adapted = Pi05::new(lora_config(), Device::Cpu).unwrap();
    load_checkpoint(&mut adapted, &path).unwrap();
    let cfg = Pi05Config::tiny();
    let obs = observation(&cfg);
    let x = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[0.3f32, 0.9]);
    let v0 = plain
        .velocity(&plain.embed_prefix(&obs).unwrap(), &x, &t)
        .unwrap();
    let v1 = adapted
        .velocity(&adapted.embed_prefix(&obs).unwrap(), &x, &t)
        .unwrap();
    // Equal up to libtorch choosing another matmul kernel for weights that
    // need no gradient.
    assert!(max_abs_diff(&v0, &v1) < 1e-6);
    // 7 adapted matrices per layer, 2 layers, 2 Gemmas, A and B each.
    assert_eq!(adapted.adapters().variables().len(), 7 * 2 * 2 * 2);
    let trainable: Vec<String> = {
        let ids: Vec<_> = adapted
            .trainable_variables()
            .iter()
            .map(|t| t.data_ptr())
            .collect();
        let mut names: Vec<String> = adapted
            .weights()
            .variables()
            .into_iter()
            .chain(adapted.adapters().variables())
            .filter(|(_, t)| ids.contains(&t.data_ptr()))
            .map(|(k, _)| k)
            .collect();
        names.sort();
        names
    };
    assert!(trainable
        .iter()
        .all(|k| k.contains("lora_") || k.starts_with("action_") || k.starts_with("time_mlp")));
    assert_eq!(trainable.iter().filter(|k| !k.contains("lora_")).count(), 8);
    // One gradient step on the adapters changes the output; the frozen
    // weights get no gradient.
    let mut opt_vars = adapted.trainable_variables();
    let loss = adapted
        .loss(&obs, &x, &Tensor::randn_like(&x), &t)
        .unwrap()
        .mean(Kind::Float);
    loss.backward();
    tch::no_grad(|| {
        for v in opt_vars.iter_mut() {
            let g = v.grad();
            if g.defined() {
                let step = g * 0.1;
                let _ = v.f_sub_(&step).unwrap();
            }
        }
    });
    let v2 = adapted
        .velocity(&adapted.embed_prefix(&obs).unwrap(), &x, &t)
        .unwrap();
    assert!(max_abs_diff(&v0, &v2) > 1e-6);
    let frozen = adapted
        .weights()
        .variables()
        .into_iter()
        .find(|(k, _)| k.ends_with("language_model.layers.0.self_attn.q_proj.weight"))
        .unwrap()
        .1;
    assert!(!frozen.grad().defined());
}

#[test]
fn weights_and_adapters_round_trip_bit_exactly() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let a = model(lora_config());
    // Give the adapters values of their own.
    tch::no_grad(|| {
        for (_, mut t) in a.adapters().variables() {
            let r = Tensor::randn_like(&t);
            t.copy_(&r);
        }
    });
    let (wp, ap) = (
        dir.path().join("w.safetensors"),
        dir.path().join("a.safetensors"),
    );
    save_weights(&a, &wp).unwrap();
    save_adapters(&a, &ap).unwrap();
    tch::manual_seed(7);
    let mut b = Pi05::new(lora_config(), Device::Cpu).unwrap();
    let report = load_checkpoint(&mut b, &wp).unwrap();
    assert_eq!(report.loaded, a.weights().variables().len());
    load_adapters(&mut b, &ap).unwrap();
    for (store_a, store_b) in [(a.weights(), b.weights()), (a.adapters(), b.adapters())] {
        let vb = store_b.variables();
        for (k, t) in store_a.variables() {
            assert!(t.equal(&vb[&k]), "{k}");
        }
    }
    assert!(same_samples(&a, &b, &lora_config()));
}

#[test]
fn a_checkpoint_that_does_not_fit_names_every_problem() {
    let _t = torch_lock();
    let m = model(Pi05Config::tiny());
    let mut tensors: Vec<(String, Tensor)> = m
        .weights()
        .variables()
        .into_iter()
        .map(|(k, t)| (k, t.copy()))
        .collect();
    tensors.sort_by(|x, y| x.0.cmp(&y.0));
    let drop = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    tensors.retain(|(k, _)| k != drop);
    tensors.push((
        "paligemma_with_expert.extra.weight".into(),
        Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    ));
    tensors.push((
        "paligemma_with_expert.paligemma.lm_head.weight".into(),
        Tensor::zeros([2], (Kind::Float, Device::Cpu)),
    ));
    for (k, t) in tensors.iter_mut() {
        if k == "action_in_proj.weight" {
            *t = Tensor::zeros([32, 7], (Kind::Float, Device::Cpu));
        }
    }
    let mut target = Pi05::new(Pi05Config::tiny(), Device::Cpu).unwrap();
    let err = load_tensors(
        &mut target,
        tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.shallow_clone()))
            .collect(),
        "ckpt",
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Pi05Error::Checkpoint { .. }));
    assert!(
        msg.contains("1 missing keys") && msg.contains(drop),
        "{msg}"
    );
    assert!(
        msg.contains("1 unexpected keys: paligemma_with_expert.extra.weight"),
        "{msg}"
    );
    assert!(
        msg.contains("action_in_proj.weight: checkpoint [32, 7], model [32, 8]"),
        "{msg}"
    );
    assert!(
        !msg.contains("lm_head"),
        "lm_head is skipped, not unexpected: {msg}"
    );
    // LeRobot's layout (keys under `model.`) loads.
    let lerobot: Vec<(String, Tensor)> = m
        .weights()
        .variables()
        .into_iter()
        .map(|(k, t)| (format!("model.{k}"), t.copy()))
        .collect();
    let report = load_tensors(&mut target, lerobot, "lerobot").unwrap();
    assert_eq!(report.layout, expo_pi05::load::Layout::Lerobot);
    assert!(same_samples(&m, &target, &Pi05Config::tiny()));
}

#[test]
fn bad_inputs_and_configs_are_refused_with_the_reason() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let mut obs = observation(&cfg);
    obs.images[0] = Tensor::zeros([2, 3, 224, 224], (Kind::Float, Device::Cpu));
    let msg = m.embed_prefix(&obs).err().unwrap().to_string();
    assert!(
        msg.contains("images[0]") && msg.contains("[2, 3, 56, 56]"),
        "{msg}"
    );
    let mut obs = observation(&cfg);
    obs.tokens = obs.tokens.fill(300);
    let msg = m.embed_prefix(&obs).err().unwrap().to_string();
    assert!(msg.contains("ids in [0, 300)"), "{msg}");
    let x = Tensor::zeros([2, 4, 8], (Kind::Float, Device::Cpu));
    let msg = m
        .embed_suffix(&x, &Tensor::zeros([2], (Kind::Float, Device::Cpu)))
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("[B, 5, 8]"), "{msg}");
    let mut bad = Pi05Config::tiny();
    bad.expert.depth = 3;
    let msg = bad.validate().unwrap_err().to_string();
    assert!(msg.contains("share every attention layer"), "{msg}");
}

#[test]
fn bfloat16_weights_stay_close_to_float32() {
    let _t = torch_lock();
    let cfg = Pi05Config::tiny();
    let m = model(cfg.clone());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    save_weights(&m, &path).unwrap();
    let mut half = Pi05::new(cfg.clone(), Device::Cpu).unwrap();
    load_checkpoint(&mut half, &path).unwrap();
    half.to_bfloat16();
    let kinds: std::collections::BTreeMap<String, Kind> = half
        .weights()
        .variables()
        .into_iter()
        .map(|(k, t)| (k, t.kind()))
        .collect();
    assert_eq!(kinds["paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"], Kind::BFloat16);
    assert_eq!(kinds["paligemma_with_expert.paligemma.model.language_model.layers.0.input_layernorm.weight"], Kind::Float);
    let obs = observation(&cfg);
    let noise = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
    let a = m.sample(&obs, &noise).unwrap();
    let b = half.sample(&obs, &noise).unwrap();
    assert_eq!(b.kind(), Kind::Float);
    let rel = max_abs_diff(&a, &b) / a.abs().max().double_value(&[]);
    assert!(rel < 0.1, "bf16 relative error {rel}");
    assert!(rel > 0.0, "bf16 must actually compute in bf16");
}

/// Every trainable variable's gradient by name (weights and adapters);
/// `None` where the loss does not reach it (the VLM's last-layer prefix
/// path and final norm: the loss reads only the suffix).
fn gradients(m: &Pi05) -> std::collections::BTreeMap<String, Option<Tensor>> {
    let ids: Vec<_> = m
        .trainable_variables()
        .iter()
        .map(|t| t.data_ptr())
        .collect();
    m.weights()
        .variables()
        .into_iter()
        .chain(m.adapters().variables())
        .filter(|(_, t)| ids.contains(&t.data_ptr()))
        .map(|(k, t)| {
            let g = t.grad();
            (k, g.defined().then(|| g.copy()))
        })
        .collect()
}

#[test]
fn gradient_checkpointing_gives_the_same_loss_and_gradients() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    for lora in [false, true] {
        let base = if lora {
            lora_config()
        } else {
            Pi05Config::tiny()
        };
        let plain = model(base.clone());
        let wp = dir.path().join("w.safetensors");
        let ap = dir.path().join("a.safetensors");
        // Non-zero adapters, so that their gradients are not trivially alike.
        tch::no_grad(|| {
            for (_, mut t) in plain.adapters().variables() {
                let r = Tensor::randn_like(&t) * 0.1;
                t.copy_(&r);
            }
        });
        save_weights(&plain, &wp).unwrap();
        save_adapters(&plain, &ap).unwrap();
        let mut cfg = base.clone();
        cfg.gradient_checkpointing = true;
        let mut ckpt = Pi05::new(cfg, Device::Cpu).unwrap();
        load_checkpoint(&mut ckpt, &wp).unwrap();
        load_adapters(&mut ckpt, &ap).unwrap();
        let obs = observation(&base);
        let actions = Tensor::randn([2, 5, 8], (Kind::Float, Device::Cpu));
        let noise = Tensor::randn_like(&actions);
        let t = Tensor::from_slice(&[0.3f32, 0.9]);
        let l0 = plain.loss_backward(&obs, &actions, &noise, &t).unwrap();
        let l1 = ckpt.loss_backward(&obs, &actions, &noise, &t).unwrap();
        assert!((l0 - l1).abs() < 1e-6 * l0.abs().max(1.0), "{l0} {l1}");
        let (g0, g1) = (gradients(&plain), gradients(&ckpt));
        assert_eq!(g0.len(), g1.len());
        let mut nonzero = 0;
        for (k, a) in &g0 {
            let (a, b) = match (a, &g1[k]) {
                (Some(a), Some(b)) => (a, b),
                (None, None) => continue,
                _ => panic!("{k}: a gradient on one side only"),
            };
            let scale = a.abs().max().double_value(&[]);
            if scale > 0.0 {
                nonzero += 1;
            }
            let err = (a - b).abs().max().double_value(&[]);
            assert!(
                err <= 1e-4 * scale.max(1e-6),
                "lora {lora} {k}: {err:e} of {scale:e}"
            );
        }
        // Vision, projector, every Gemma layer but the VLM's last, the
        // expert's adaRMS and the time MLP all got gradients (or their
        // adapters did).
        assert!(
            nonzero as f64 > 0.75 * g0.len() as f64,
            "{nonzero} of {}",
            g0.len()
        );
        let reached = if lora {
            "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.lora_b"
        } else {
            "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight"
        };
        for k in ["action_in_proj.weight", "time_mlp_in.weight", reached] {
            assert!(g1.get(k).is_some_and(Option::is_some), "{k}");
        }
    }
}
