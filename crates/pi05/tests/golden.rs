//! Parity with the reference implementation: openpi's PyTorch pi0.5
//! (commit 15a9616, transformers 4.53.2 with openpi's patched files) at the
//! tiny configuration (`Pi05Config::tiny()`), random weights, fp32. The
//! weights and tensors in `tests/data/` were produced once by
//! `scripts/pi05_golden.py` in a throwaway environment; its README says
//! exactly how. Tolerance: 1e-4 of each tensor's largest magnitude (the
//! reference's own fp32-against-fp64 difference is at most 4.7e-7 of it).

use std::collections::HashMap;
use std::path::PathBuf;

use expo_pi05::load::{load_checkpoint, Layout};
use expo_pi05::{Pi05, Pi05Config, Pi05Observation};
use tch::{Device, Kind, Tensor};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

struct Golden {
    t: HashMap<String, Tensor>,
}

impl Golden {
    fn load() -> Self {
        let t = Tensor::read_safetensors(data("tiny_golden.safetensors"))
            .unwrap()
            .into_iter()
            .collect();
        Self { t }
    }

    fn get(&self, k: &str) -> &Tensor {
        self.t
            .get(k)
            .unwrap_or_else(|| panic!("golden tensor {k} missing"))
    }

    fn mask(&self, k: &str) -> Tensor {
        self.get(k).to_kind(Kind::Bool)
    }

    fn observation(&self) -> Pi05Observation {
        let m = self.mask("image_masks");
        Pi05Observation {
            images: vec![
                self.get("image_0").shallow_clone(),
                self.get("image_1").shallow_clone(),
            ],
            image_masks: vec![m.select(1, 0), m.select(1, 1)],
            tokens: self.get("tokens").shallow_clone(),
            token_mask: self.mask("token_mask"),
        }
    }
}

/// Asserts `got` matches golden `key` to 1e-4 of the golden's largest
/// magnitude; returns the relative error.
fn close(golden: &Golden, key: &str, got: &Tensor) -> f64 {
    let want = golden.get(key);
    assert_eq!(got.size(), want.size(), "{key}: shape");
    let scale = want.abs().max().double_value(&[]).max(1e-12);
    let err = (got.to_kind(Kind::Float) - want)
        .abs()
        .max()
        .double_value(&[])
        / scale;
    assert!(err < 1e-4, "{key}: relative error {err:.3e}");
    eprintln!("{key}: relative error {err:.2e}");
    err
}

fn model() -> Pi05 {
    let mut m = Pi05::new(Pi05Config::tiny(), Device::Cpu).unwrap();
    let report = load_checkpoint(&mut m, &data("tiny_weights.safetensors")).unwrap();
    assert_eq!(report.layout, Layout::Openpi);
    // Every model weight came from the file (the token embedding from the
    // tied lm_head); the expert's head is the one key skipped.
    assert_eq!(report.loaded, m.weights().variables().len());
    assert_eq!(
        report.skipped,
        vec!["paligemma_with_expert.gemma_expert.lm_head.weight".to_string()]
    );
    m
}

#[test]
fn embeddings_match_the_reference() {
    let m = model();
    let g = Golden::load();
    tch::no_grad(|| {
        close(
            &g,
            "vision_last_hidden_0",
            &m.vision_features(g.get("image_0")),
        );
        close(&g, "image_emb_0", &m.embed_image(g.get("image_0")));
        let prefix = m.embed_prefix(&g.observation()).unwrap();
        close(&g, "prefix_embs", &prefix.embs);
        assert!(prefix.pad_masks.equal(&g.mask("prefix_pad_masks")));
        assert!(prefix.att_masks.equal(&g.mask("prefix_att_masks")));
        let suffix = m.embed_suffix(g.get("x_t"), g.get("time")).unwrap();
        close(&g, "suffix_embs", &suffix.embs);
        close(&g, "adarms_cond", &suffix.cond);
    });
}

#[test]
fn attention_velocity_and_loss_match_the_reference() {
    let m = model();
    let g = Golden::load();
    tch::no_grad(|| {
        let obs = g.observation();
        let prefix = m.embed_prefix(&obs).unwrap();
        let suffix = m.embed_suffix(g.get("x_t"), g.get("time")).unwrap();
        let out = m.forward_joint(&prefix, &suffix).unwrap();
        let layer0 = &out.attention[0];
        // Padded prefix rows included: the reference's uniform rows too.
        close(&g, "attn_in_vlm_0", &layer0[0].attention);
        close(&g, "attn_out_vlm_0", &layer0[0].projected);
        close(&g, "attn_in_expert_0", &layer0[1].attention);
        close(&g, "attn_out_expert_0", &layer0[1].projected);
        close(&g, "suffix_out", &out.suffix);
        let v = m.velocity(&prefix, g.get("x_t"), g.get("time")).unwrap();
        close(&g, "v_t", &v);
        let loss = m
            .loss(&obs, g.get("actions"), g.get("noise"), g.get("time"))
            .unwrap();
        close(&g, "loss", &loss);
    });
}

#[test]
fn the_cached_sampler_matches_the_reference() {
    let m = model();
    let g = Golden::load();
    tch::no_grad(|| {
        let obs = g.observation();
        let cache = m.prefix_cache(&obs).unwrap();
        close(&g, "prefix_k_0", &cache.layers[0].k);
        close(&g, "prefix_v_0", &cache.layers[0].v);
        let t1 = Tensor::ones([2], (Kind::Float, Device::Cpu));
        close(
            &g,
            "velocity_t1",
            &m.velocity_cached(&cache, g.get("noise"), &t1).unwrap(),
        );
        // Each step's velocity at the reference's float32 times.
        let times = g.get("sample_times");
        let mut x = g.get("noise").shallow_clone();
        for k in 0..10 {
            let t = times.double_value(&[k]) as f32;
            let v = m
                .velocity_cached(
                    &cache,
                    &x,
                    &Tensor::full([2], t as f64, (Kind::Float, Device::Cpu)),
                )
                .unwrap();
            let want = g.get("sample_velocities").get(k);
            let err =
                (&v - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]);
            assert!(err < 1e-4, "step {k}: {err:.3e}");
            let next = &x + v * -0.1f32 as f64;
            x = next;
        }
        close(&g, "sample", &m.sample(&obs, g.get("noise")).unwrap());
    });
}
