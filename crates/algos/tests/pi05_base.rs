//! EXPO-FT with pi0.5 as its base policy, at pi0.5's tiny configuration
//! (random weights, the test SentencePiece model of crates/pi05): acting,
//! an update round, SFT, the checkpoint, the published copy.

use std::path::PathBuf;

use expo_algos::expo_ft::{ChunkBatch, ExpoFt, ExpoFtConfig, Layout, ObsTensors};
use expo_algos::Policy;
use expo_pi05::policy::Pi05PolicyConfig;
use expo_pi05::{Pi05, Pi05Config};
use tch::{Device, Kind, Tensor};

static TORCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn torch_lock() -> std::sync::MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

fn tokenizer() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pi05/tests/data/tok/tiny_bpe.model")
}

fn pi05_model() -> Pi05Config {
    Pi05Config {
        vocab_size: 480, // the test tokenizer's
        max_token_len: 32,
        // The base steps back-propagate layer by layer, as on a GPU.
        gradient_checkpointing: true,
        ..Pi05Config::tiny()
    }
}

fn config(checkpoint: Option<PathBuf>) -> ExpoFtConfig {
    let mut cfg = ExpoFtConfig {
        horizon: 4,
        replan: 2,
        num_samples: 3,
        utd: 2,
        batch_size: 4,
        flow_steps: 2,
        ..ExpoFtConfig::default()
    };
    cfg.critic.members = 4;
    cfg.critic.hidden = vec![16, 16];
    cfg.edit.hidden = vec![16];
    cfg.critic_encoder.image.filters = 4;
    cfg.critic_encoder.image.out_dim = 8;
    cfg.pi05 = Some(Pi05PolicyConfig {
        model: pi05_model(),
        checkpoint,
        tokenizer: tokenizer(),
        norm_stats: None,
        prompt: "pick up the cube".into(),
        image_slots: 3,
        bf16: false,
    });
    cfg
}

fn layout() -> Layout {
    Layout {
        cameras: vec!["side".into()],
        proprio_dim: 3,
        action_dim: 2,
    }
}

fn observation() -> expo_core::Observation {
    let mut cameras = std::collections::BTreeMap::new();
    let mut img = expo_core::Image::black(16, 16);
    for (i, b) in img.data.iter_mut().enumerate() {
        *b = (i * 7 % 251) as u8;
    }
    cameras.insert("side".to_string(), img);
    expo_core::Observation {
        cameras,
        proprio: vec![0.1, -0.4, 0.9],
    }
}

/// `n` one-step transitions of a 16x16 camera whose base-policy targets are
/// one fixed chunk.
fn batch(n: i64) -> ChunkBatch {
    let obs = || ObsTensors {
        images: vec![Tensor::rand([n, 3, 16, 16], (Kind::Float, Device::Cpu))],
        proprio: Tensor::rand([n, 3], (Kind::Float, Device::Cpu)),
    };
    let col = |v: f64| Tensor::full([n], v, (Kind::Float, Device::Cpu));
    let chunk = Tensor::from_slice(&[0.5f32, -0.5, 0.2, 0.1, -0.3, 0.4, 0.0, 0.6]);
    ChunkBatch {
        obs: obs(),
        next_obs: obs(),
        actions: Tensor::zeros([n, 4], (Kind::Float, Device::Cpu)),
        reward: col(0.0),
        discount: col(0.98),
        done: col(0.0),
        base_actions: chunk.unsqueeze(0).repeat([n, 1]),
    }
}

#[test]
fn expo_ft_acts_and_updates_with_a_pi05_base() {
    let _t = torch_lock();
    let mut agent = ExpoFt::new(config(None), layout(), 0, Device::Cpu).unwrap();
    // The base store holds pi0.5 under the checkpoint's names, adapters
    // under `lora` (none at this config: it trains fully).
    let (_, base) = agent
        .var_stores()
        .into_iter()
        .find(|(n, _)| *n == "base")
        .unwrap();
    assert!(base.variables().contains_key(
        "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight"
    ));
    let d = agent.act(&observation()).unwrap();
    assert_eq!(d.chunk.len(), 2 * 2);
    assert!(d.chunk.iter().all(|v| (-1.0..=1.0).contains(v)));
    let info = agent.update(|_, n, _| Ok(batch(n as i64))).unwrap();
    assert!(info.critic_loss.is_finite() && info.base_loss > 0.0);
    // SFT on one chunk: the flow-matching loss falls.
    let b = batch(8);
    let first: f64 = (0..3).map(|_| agent.sft_step(&b).unwrap()).sum::<f64>() / 3.0;
    for _ in 0..40 {
        agent.sft_step(&b).unwrap();
    }
    let last: f64 = (0..3).map(|_| agent.sft_step(&b).unwrap()).sum::<f64>() / 3.0;
    assert!(last < 0.7 * first, "SFT loss {first} -> {last}");
    // The published copy acts like the agent with the same RNG.
    let mut copy = agent.acting_copy(5).unwrap();
    let mut copy2 = agent.acting_copy(5).unwrap();
    let (a, b2) = (
        copy.act(&observation()).unwrap(),
        copy2.act(&observation()).unwrap(),
    );
    assert_eq!(a.chunk, b2.chunk);
}

#[test]
fn a_pi05_checkpoint_loads_into_the_base() {
    let _t = torch_lock();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pi05.safetensors");
    tch::manual_seed(3);
    let mut cfg = pi05_model();
    cfg.action_horizon = 4;
    let source = Pi05::new(cfg, Device::Cpu).unwrap();
    expo_pi05::load::save_weights(&source, &path).unwrap();
    let agent = ExpoFt::new(config(Some(path.clone())), layout(), 0, Device::Cpu).unwrap();
    let stores = agent.var_stores();
    let key = "paligemma_with_expert.paligemma.model.language_model.layers.1.mlp.down_proj.weight";
    let want = &source.weights().variables()[key];
    let (_, vs) = stores.iter().find(|(n, _)| *n == "base").unwrap();
    assert!(vs.variables()[key].equal(want));
    // A checkpoint of another size is refused with the key and the shapes.
    let mut other = pi05_model();
    other.action_dim = 6;
    let wrong = Pi05::new(other, Device::Cpu).unwrap();
    expo_pi05::load::save_weights(&wrong, &path).unwrap();
    let msg = ExpoFt::new(config(Some(path)), layout(), 0, Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("action_in_proj.weight") && msg.contains("[32, 6]"),
        "{msg}"
    );
}

/// The tiny pi0.5 under LoRA on both Gemmas with a frozen vision tower.
fn lora_config() -> ExpoFtConfig {
    let mut cfg = config(None);
    let p = cfg.pi05.as_mut().unwrap();
    let lora = expo_pi05::LoraConfig {
        rank: 2,
        alpha: 4.0,
        zero_init_b: false,
    };
    p.model.vlm_lora = Some(lora.clone());
    p.model.expert_lora = Some(lora);
    p.model.freeze_vision = true;
    cfg
}

#[test]
fn acting_copies_share_the_frozen_pi05_weights_and_a_publish_copies_only_what_trains() {
    let _t = torch_lock();
    let mut agent = ExpoFt::new(lora_config(), layout(), 0, Device::Cpu).unwrap();
    let frozen = agent.frozen_names().clone();
    let (_, base) = agent
        .var_stores()
        .into_iter()
        .find(|(n, _)| *n == "base")
        .unwrap();
    let mine = base.variables();
    assert!(frozen.iter().any(|k| k.contains("vision_tower")));
    assert!(frozen
        .iter()
        .any(|k| k.contains("language_model") && k.contains("q_proj")));
    assert!(frozen.iter().all(|k| !k.starts_with("lora.")));
    assert!(!frozen.contains("action_in_proj.weight"));
    let mut copies: Vec<_> = (0..3).map(|s| agent.acting_copy(s).unwrap()).collect();
    for copy in &copies {
        for (k, v) in copy.base_variables() {
            let shared = v.data_ptr() == mine[&k].data_ptr();
            assert_eq!(shared, frozen.contains(&k), "{k}");
            assert!(v.equal(&mine[&k]), "{k}");
        }
    }
    // An update round moves what trains; a publish brings it over and the
    // frozen weights stay one storage.
    agent.update(|_, n, _| Ok(batch(n as i64))).unwrap();
    let before: Vec<(String, Tensor)> = copies[0]
        .base_variables()
        .into_iter()
        .map(|(k, v)| (k, v.copy()))
        .collect();
    let moved = before
        .iter()
        .filter(|(k, v)| !frozen.contains(k) && !v.equal(&mine[k]))
        .count();
    assert!(moved > 0, "the update round changed nothing that trains");
    let copy = &mut copies[0];
    agent.publish_into(copy).unwrap();
    for (k, v) in copy.base_variables() {
        assert!(v.equal(&mine[&k]), "{k}");
        assert_eq!(
            v.data_ptr() == mine[&k].data_ptr(),
            frozen.contains(&k),
            "{k}"
        );
    }
    // A copy acts as the agent's weights say: two copies, one seed, one chunk.
    let mut twin = agent.acting_copy(0).unwrap();
    assert_eq!(
        copy.act(&observation()).unwrap().chunk,
        twin.act(&observation()).unwrap().chunk
    );
    // On CPU the acting device may be named apart from the learner's: the
    // same code path (the frozen weights are the agent's there).
    agent.set_acting_device(Device::Cpu).unwrap();
    let c = agent.acting_copy(1).unwrap();
    assert_eq!(c.device(), Device::Cpu);
}
