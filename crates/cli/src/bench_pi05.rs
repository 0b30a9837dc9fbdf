//! `expo-ft bench pi05`: pi0.5 decision latency for N samples (one prefix
//! forward, its KV cache shared by every sample and denoising step) against
//! recomputing the prefix per sample, and one LoRA finetuning step.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use expo_pi05::{Pi05, Pi05Config, Pi05Observation};
use tch::{Device, Kind, Tensor};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Pi05Preset {
    /// The test configuration (random weights, a few hundred kB).
    Tiny,
    /// The public pi0.5 (SigLIP So400m/14 at 224, Gemma 2B, Gemma 300M
    /// expert, LoRA 16/32, frozen vision): a GPU job (13 GB of float32
    /// weights on a CPU).
    Full,
}

pub struct Pi05Bench {
    pub preset: Pi05Preset,
    pub cuda: bool,
    pub bf16: bool,
    pub samples: i64,
    pub cameras: usize,
    pub reps: usize,
    pub checkpoint: Option<std::path::PathBuf>,
    /// Print the weights' sizes and what sharing the frozen ones saves,
    /// then stop (no timing: the full preset's sizes on a CPU).
    pub sizes_only: bool,
}

fn observation(cfg: &Pi05Config, b: i64, cameras: usize, dev: Device) -> Pi05Observation {
    let s = cfg.vision.image_size as i64;
    let l = cfg.max_token_len as i64;
    Pi05Observation {
        images: (0..cameras)
            .map(|_| Tensor::rand([b, 3, s, s], (Kind::Float, dev)) * 2.0 - 1.0)
            .collect(),
        image_masks: (0..cameras)
            .map(|_| Tensor::ones([b], (Kind::Bool, dev)))
            .collect(),
        tokens: Tensor::randint(cfg.vocab_size as i64, [b, l], (Kind::Int64, dev)),
        token_mask: Tensor::ones([b, l], (Kind::Bool, dev)),
    }
}

fn sync(dev: Device) {
    if let Device::Cuda(i) = dev {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Median wall time of `f` in milliseconds over `reps` runs after one warm-up.
fn time_ms(dev: Device, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    sync(dev);
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        sync(dev);
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Ok(v[v.len() / 2])
}

/// Frozen and trainable weights: counts and bytes (in the kinds they are
/// held in), and what a learner holding one online model and three acting
/// copies (expo-ft's default) needs with the frozen weights shared, as
/// expo-ft shares them, against a full copy each.
fn print_sizes(model: &Pi05) {
    let mut frozen = (0i64, 0i64);
    let mut train = (0i64, 0i64);
    for vs in [model.weights(), model.adapters()] {
        for t in vs.variables().values() {
            let n = t.numel() as i64;
            let b = n * t.kind().elt_size_in_bytes() as i64;
            let slot = if t.requires_grad() {
                &mut train
            } else {
                &mut frozen
            };
            slot.0 += n;
            slot.1 += b;
        }
    }
    let mb = |b: i64| b as f64 / 1e6;
    println!(
        "  weights: {:.2} M frozen ({:.2} MB), {:.3} M trainable ({:.2} MB)",
        frozen.0 as f64 / 1e6,
        mb(frozen.1),
        train.0 as f64 / 1e6,
        mb(train.1)
    );
    let copies = 3;
    println!(
        "  online model + {copies} acting copies on one device: {:.2} MB with the frozen weights \
         shared, {:.2} MB with a full copy each; a run checkpoint's base file {:.2} MB \
         instead of {:.2} MB",
        mb(frozen.1 + (copies + 1) * train.1),
        mb((copies + 1) * (frozen.1 + train.1)),
        mb(train.1),
        mb(frozen.1 + train.1)
    );
}

fn resident_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

pub fn bench_pi05(args: &Pi05Bench) -> Result<()> {
    let dev = if args.cuda {
        if !tch::Cuda::is_available() {
            bail!("--cuda: libtorch sees no CUDA device (this build or machine has none)");
        }
        Device::Cuda(0)
    } else {
        Device::Cpu
    };
    let mut cfg = match args.preset {
        Pi05Preset::Tiny => Pi05Config::tiny(),
        Pi05Preset::Full => Pi05Config::pi05(),
    };
    if matches!(args.preset, Pi05Preset::Tiny) {
        cfg.vlm_lora = Some(expo_pi05::LoraConfig {
            rank: 4,
            alpha: 4.0,
            zero_init_b: true,
        });
        cfg.expert_lora = cfg.vlm_lora.clone();
        cfg.freeze_vision = true;
    }
    let t0 = Instant::now();
    let mut model = Pi05::new(cfg.clone(), dev)?;
    if let Some(path) = &args.checkpoint {
        let report = expo_pi05::load::load_checkpoint(&mut model, path)
            .with_context(|| format!("load {}", path.display()))?;
        println!(
            "loaded {} tensors ({:?} layout), skipped {}",
            report.loaded,
            report.layout,
            report.skipped.len()
        );
    }
    if args.bf16 {
        model.to_bfloat16();
    }
    let build_s = t0.elapsed().as_secs_f64();
    let count =
        |vs: &tch::nn::VarStore| -> i64 { vs.variables().values().map(|t| t.numel() as i64).sum() };
    let (params, lora) = (count(model.weights()), count(model.adapters()));
    let (h, a, n) = (
        cfg.action_horizon as i64,
        cfg.action_dim as i64,
        args.samples,
    );
    println!(
        "pi0.5 {:?} on {:?} ({}), {:.1} M weights + {:.2} M LoRA, {} cameras at {}x{}, {} prompt tokens, H = {h}, {} Euler steps, {} libtorch threads; built in {build_s:.1} s; median of {}",
        args.preset,
        dev,
        if args.bf16 { "bf16" } else { "fp32" },
        params as f64 / 1e6,
        lora as f64 / 1e6,
        args.cameras,
        cfg.vision.image_size,
        cfg.vision.image_size,
        cfg.max_token_len,
        cfg.num_steps,
        tch::get_num_threads(),
        args.reps
    );
    print_sizes(&model);
    if args.sizes_only {
        return Ok(());
    }
    let obs = observation(&cfg, 1, args.cameras, dev);
    let noise = Tensor::randn([n, h, a], (Kind::Float, dev));
    let (prefix_ms, cached_ms, uncached_ms) = tch::no_grad(|| -> Result<(f64, f64, f64)> {
        let prefix_ms = time_ms(dev, args.reps, || {
            model.prefix_cache(&obs)?;
            Ok(())
        })?;
        let cached_ms = time_ms(dev, args.reps, || {
            let _ = model.sample_n(&obs, n, &noise)?;
            Ok(())
        })?;
        // Without the cache: the prefix recomputed for every sample and
        // every denoising step (the joint forward of training).
        let obs_n = observation(&cfg, n, args.cameras, dev);
        let uncached_ms = time_ms(dev, args.reps.min(3), || {
            let prefix = model.embed_prefix(&obs_n)?;
            let mut x = noise.shallow_clone();
            for k in 0..cfg.num_steps {
                let t = 1.0 - k as f64 / cfg.num_steps as f64;
                let time = Tensor::full([n], t, (Kind::Float, dev));
                let v = model.velocity(&prefix, &x, &time)?;
                let next = &x - v / cfg.num_steps as f64;
                x = next;
            }
            Ok(())
        })?;
        Ok((prefix_ms, cached_ms, uncached_ms))
    })?;
    println!("  prefix forward (KV cache), 1 observation:   {prefix_ms:>9.1} ms");
    println!("  decision, N = {n} samples, shared cache:     {cached_ms:>9.1} ms");
    println!(
        "  decision, N = {n}, prefix per sample+step:   {uncached_ms:>9.1} ms ({:.1}x slower)",
        uncached_ms / cached_ms
    );
    // One finetuning step: flow-matching loss on a batch of 4, backward,
    // SGD on the trainable variables (LoRA + action/time projections).
    let b = 4;
    let obs_b = observation(&cfg, b, args.cameras, dev);
    let actions = Tensor::randn([b, h, a], (Kind::Float, dev));
    let vars = model.trainable_variables();
    let step_ms = time_ms(dev, args.reps.min(5), || {
        for v in &vars {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        let time = expo_pi05::model::Pi05Net::sample_time(b, dev);
        model.loss_backward(&obs_b, &actions, &Tensor::randn_like(&actions), &time)?;
        tch::no_grad(|| {
            for v in &vars {
                let g = v.grad();
                if g.defined() {
                    let mut v = v.shallow_clone();
                    let _ = v.f_sub_(&(g * 1e-4));
                }
            }
        });
        Ok(())
    })?;
    println!(
        "  training step, batch {b} ({}gradient checkpointing): {step_ms:>9.1} ms",
        if cfg.gradient_checkpointing {
            ""
        } else {
            "no "
        }
    );
    println!(
        "  peak resident memory (host):               {:>9.0} MB",
        resident_mb()
    );
    Ok(())
}
