//! The image and observation encoders.

mod common;

use expo_nets::encoder::group_count;
use expo_nets::{EncoderConfig, NetsError, ObsEncoder, ObsEncoderConfig, ResNetEncoder};
use tch::{nn, Device, Kind, Tensor};

fn images(b: i64, h: i64, w: i64) -> Tensor {
    Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu))
}

#[test]
fn default_encoder_maps_64x64_images_into_the_open_unit_interval() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = EncoderConfig::default();
    let enc = ResNetEncoder::new(vs.root() / "enc", &config).unwrap();
    assert_eq!(enc.out_dim(), 64);
    let x = images(4, 64, 64);
    let y = enc.forward(&x).unwrap();
    assert_eq!(y.size(), vec![4, 64]);
    assert!(y.abs().max().double_value(&[]) < 1.0);
    // Different images, different features.
    let d = (y.get(0) - y.get(1)).abs().max().double_value(&[]);
    assert!(d > 1e-3, "{d}");
    // GroupNorm, not BatchNorm: an image's features do not depend on the
    // rest of its batch.
    let alone = enc.forward(&x.narrow(0, 0, 1)).unwrap();
    assert!(alone.allclose(&y.narrow(0, 0, 1), 1e-5, 1e-5, false));
    // Other sizes work too (global average pooling).
    assert_eq!(enc.forward(&images(1, 48, 80)).unwrap().size(), vec![1, 64]);

    let vars = vs.variables();
    for name in [
        "enc.stem.conv.weight",
        "enc.stem.norm.weight",
        "enc.stage0.block0.conv1.weight",
        "enc.stage0.block0.norm2.bias",
        "enc.stage1.block0.proj.weight",
        "enc.stage1.block0.proj_norm.weight",
        "enc.head.linear.weight",
        "enc.head.norm.bias",
    ] {
        assert!(vars.contains_key(name), "{name} missing: {:?}", vars.keys());
    }
    // Stage 0 keeps the stem's 16 channels at stride 1: no projection.
    assert!(!vars.contains_key("enc.stage0.block0.proj.weight"));
    assert_eq!(
        vars["enc.stage1.block0.conv1.weight"].size(),
        vec![32, 16, 3, 3]
    );
    // Spatial-softmax pooling: x, y and mean of each of the 32 channels.
    assert_eq!(vars["enc.head.linear.weight"].size(), vec![64, 96]);
}

#[test]
fn paper_preset_builds_with_tens_of_millions_of_parameters() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = EncoderConfig::paper();
    assert_eq!(config.stage_depths, vec![3, 4, 6, 3]);
    let enc = ResNetEncoder::new(vs.root(), &config).unwrap();
    let params: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
    // ResNet-34's convolutions (21.3 M) + GroupNorm affines + the 512x512 head.
    eprintln!("paper encoder: {params} parameters");
    assert!(params > 1_000_000, "{params}");
    assert!((15_000_000..30_000_000).contains(&params), "{params}");
    assert_eq!(
        vs.variables()["stage3.block2.conv2.weight"].size(),
        vec![512, 512, 3, 3]
    );
    let y = tch::no_grad(|| enc.forward(&images(1, 64, 64))).unwrap();
    assert_eq!(y.size(), vec![1, 512]);
}

#[test]
fn obs_encoder_concatenates_cameras_then_proprio() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = ObsEncoderConfig::default();
    let enc = ObsEncoder::new(vs.root() / "encoder", &["side", "wrist"], 5, &config).unwrap();
    assert_eq!(enc.out_dim(), 2 * 64 + 64);
    assert_eq!(enc.cameras().collect::<Vec<_>>(), ["side", "wrist"]);
    let side = images(3, 64, 64);
    let wrist = images(3, 32, 32);
    let proprio = Tensor::randn([3, 5], (Kind::Float, Device::Cpu));
    let y = enc
        .forward(&[side.shallow_clone(), wrist.shallow_clone()], &proprio)
        .unwrap();
    assert_eq!(y.size(), vec![3, 192]);
    assert!(y.abs().max().double_value(&[]) < 1.0);

    // Each camera has its own weights: swapping the images changes the output.
    let same = enc
        .forward(&[side.shallow_clone(), side.shallow_clone()], &proprio)
        .unwrap();
    assert!(!same
        .narrow(1, 0, 64)
        .allclose(&same.narrow(1, 64, 64), 1e-3, 1e-3, false));
    // The side block depends only on the side image.
    assert!(same
        .narrow(1, 0, 64)
        .allclose(&y.narrow(1, 0, 64), 1e-6, 1e-6, false));

    let vars = vs.variables();
    for name in [
        "encoder.side.stem.conv.weight",
        "encoder.wrist.stem.conv.weight",
        "encoder.proprio.linear.weight",
        "encoder.proprio.norm.weight",
    ] {
        assert!(vars.contains_key(name), "{name}");
    }

    // Wrong inputs are errors, not panics.
    let err = enc
        .forward(std::slice::from_ref(&side), &proprio)
        .unwrap_err();
    assert!(matches!(err, NetsError::Shape { .. }), "{err}");
    let short = images(2, 64, 64);
    assert!(enc
        .forward(&[short, wrist.shallow_clone()], &proprio)
        .is_err());
    let p4 = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
    assert!(enc
        .forward(&[side.shallow_clone(), wrist.shallow_clone()], &p4)
        .is_err());
    let bytes = side.to_kind(Kind::Uint8);
    let err = enc.forward(&[bytes, wrist], &proprio).unwrap_err();
    assert!(matches!(err, NetsError::Kind { .. }), "{err}");
}

#[test]
fn proprio_only_and_bad_camera_names() {
    let _rng = common::seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = ObsEncoderConfig::default();
    let none: [&str; 0] = [];
    let enc = ObsEncoder::new(vs.root() / "p", &none, 3, &config).unwrap();
    let y = enc
        .forward(&[], &Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert_eq!(y.size(), vec![2, 64]);

    for bad in [
        vec!["a.b"],
        vec!["", "x"],
        vec!["side", "side"],
        vec!["proprio"],
    ] {
        let err = ObsEncoder::new(vs.root() / "bad", &bad, 3, &config).unwrap_err();
        assert!(matches!(err, NetsError::Config { .. }), "{bad:?}: {err}");
    }
    assert!(ObsEncoder::new(vs.root() / "bad", &["a"], 0, &config).is_err());
    let bad_image = ObsEncoderConfig {
        image: EncoderConfig {
            stem_kernel: 4,
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(ObsEncoder::new(vs.root() / "bad", &["a"], 3, &bad_image).is_err());
}

#[test]
fn encoder_rejects_bad_configs_and_inputs() {
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = ResNetEncoder::new(vs.root(), &EncoderConfig::default()).unwrap();
    for size in [vec![2, 1, 8, 8], vec![2, 3, 8], vec![3, 8, 8]] {
        let x = Tensor::zeros(size.as_slice(), (Kind::Float, Device::Cpu));
        assert!(
            matches!(enc.forward(&x), Err(NetsError::Shape { .. })),
            "{size:?}"
        );
    }
    let configs = [
        EncoderConfig {
            stage_depths: vec![],
            ..Default::default()
        },
        EncoderConfig {
            stage_depths: vec![1, 0],
            ..Default::default()
        },
        EncoderConfig {
            filters: 0,
            ..Default::default()
        },
        EncoderConfig {
            out_dim: 0,
            ..Default::default()
        },
    ];
    for c in &configs {
        assert!(ResNetEncoder::new(vs.root() / "bad", c).is_err(), "{c:?}");
    }
}

#[test]
fn group_count_is_the_largest_divisor_up_to_the_cap() {
    assert_eq!(group_count(64, 8), 8);
    assert_eq!(group_count(12, 8), 6);
    assert_eq!(group_count(3, 8), 3);
    assert_eq!(group_count(7, 8), 7);
    assert_eq!(group_count(9, 8), 3);
    assert_eq!(group_count(16, 1), 1);
}

#[test]
fn spatial_softmax_finds_where_a_channel_peaks() {
    // One channel, 5x5, a sharp peak at row 0, column 4: top right.
    let mut v = vec![0.0f32; 25];
    v[4] = 50.0;
    let h = Tensor::from_slice(&v).view([1, 1, 5, 5]);
    let out = expo_nets::spatial_softmax(&h);
    assert_eq!(out.size(), vec![1, 3]);
    let got: Vec<f32> = Vec::try_from(&out.view([-1])).unwrap();
    assert!((got[0] - 1.0).abs() < 1e-4, "x {got:?}");
    assert!((got[1] + 1.0).abs() < 1e-4, "y {got:?}");
    assert!((got[2] - 2.0).abs() < 1e-5, "mean {got:?}");
}

#[test]
fn conv_flops_count_each_convolution_once_at_its_output_size() {
    // The default at 64x64, by hand: stem 3x3 (3 -> 16) at 32x32, stage 0
    // two 3x3 (16 -> 16) at 32x32, stage 1 3x3 (16 -> 32) and 3x3 (32 -> 32)
    // and the 1x1 projection (16 -> 32) at 16x16; 2 FLOPs per multiply-add.
    let by_hand = 2.0
        * (9.0 * 3.0 * 16.0 * 1024.0
            + 2.0 * 9.0 * 16.0 * 16.0 * 1024.0
            + (9.0 * 16.0 * 32.0 + 9.0 * 32.0 * 32.0 + 16.0 * 32.0) * 256.0);
    assert_eq!(EncoderConfig::default().conv_flops(64, 64), by_hand);
    // The paper's layout is ResNet-34's: 3.6 G multiply-adds at 224x224
    // (He et al. 2016, Table 1), the fc layer not counted here.
    let resnet34 = EncoderConfig::paper().conv_flops(224, 224);
    assert!(
        (resnet34 / 7.2e9 - 1.0).abs() < 0.03,
        "{:.3e} FLOPs",
        resnet34
    );
}

#[test]
fn bf16_convolutions_keep_float32_weights_and_features_close_to_float32_ones() {
    let _rng = common::seed(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = EncoderConfig::default();
    let f32_enc = ResNetEncoder::new(vs.root() / "enc", &config).unwrap();
    let bf_vs = nn::VarStore::new(Device::Cpu);
    let bf_config = EncoderConfig {
        conv_bf16: true,
        ..EncoderConfig::default()
    };
    let bf_enc = ResNetEncoder::new(bf_vs.root() / "enc", &bf_config).unwrap();
    let mut bf_vs = bf_vs;
    bf_vs.copy(&vs).unwrap();
    let x = images(4, 64, 64);
    let (a, b) = (f32_enc.forward(&x).unwrap(), bf_enc.forward(&x).unwrap());
    assert_eq!(b.kind(), Kind::Float, "features come back in float32");
    let diff = (&a - &b).abs().max().double_value(&[]);
    // bfloat16 keeps 8 bits of mantissa: close, but not float32's numbers.
    assert!(diff < 0.05, "largest feature difference {diff}");
    assert!(diff > 0.0, "the bf16 path ran in float32");
    // Gradients reach the float32 weights.
    b.sum(Kind::Float).backward();
    for (name, t) in bf_vs.variables() {
        assert_eq!(t.kind(), Kind::Float, "{name}");
        if name.ends_with("conv1.weight") || name == "enc.stem.conv.weight" {
            let g = t.grad();
            assert!(
                g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                "{name}"
            );
        }
    }
    // Serialised only where on (configs written before it read the same).
    let text = toml::to_string(&config).unwrap();
    assert!(!text.contains("conv_bf16"), "{text}");
    assert!(toml::to_string(&bf_config)
        .unwrap()
        .contains("conv_bf16 = true"));
}
