//! Image augmentation for critic updates, after the paper: a random crop of
//! 95% resized back, a rotation in [-5, 5] degrees, and colour jitter of
//! brightness, contrast and saturation by up to +-0.1. Each image of a batch
//! draws its own transform; callers augment every view, and `s` and `s'`,
//! with separate calls so each gets independent draws. Randomness comes from
//! libtorch's generator, which the agent seeds from its own saved RNG.

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    pub enabled: bool,
    /// Side of the random crop as a fraction of the image (then resized back).
    pub crop: f64,
    /// Maximum rotation, degrees (uniform in [-r, r]).
    pub rotation_deg: f64,
    /// Brightness, contrast and saturation factors are uniform in [1-j, 1+j].
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            crop: 0.95,
            rotation_deg: 5.0,
            brightness: 0.1,
            contrast: 0.1,
            saturation: 0.1,
        }
    }
}

/// Uniform in [lo, hi], one value per batch row, shaped `[B, 1, 1, 1]`.
fn uniform(b: i64, lo: f64, hi: f64) -> Tensor {
    Tensor::rand([b, 1, 1, 1], (Kind::Float, tch::Device::Cpu)) * (hi - lo) + lo
}

/// Augments `[B, 3, H, W]` float images in [0, 1]; returns the same shape.
pub fn augment(images: &Tensor, cfg: &AugmentConfig) -> Tensor {
    if !cfg.enabled {
        return images.shallow_clone();
    }
    let size = images.size();
    let b = size[0];
    let device = images.device();

    // Crop + rotation as one affine resampling (border padding, no black corners).
    let s = cfg.crop;
    let angle =
        uniform(b, -cfg.rotation_deg, cfg.rotation_deg).view([b]) * (std::f64::consts::PI / 180.0);
    let tx = uniform(b, -(1.0 - s), 1.0 - s).view([b]);
    let ty = uniform(b, -(1.0 - s), 1.0 - s).view([b]);
    let (cos, sin) = (angle.cos() * s, angle.sin() * s);
    let theta = Tensor::stack(&[&cos, &(-&sin), &tx, &sin, &cos, &ty], 1)
        .view([b, 2, 3])
        .to_device(device);
    let grid = Tensor::affine_grid_generator(&theta, size.as_slice(), false);
    let x = images.grid_sampler(&grid, 0, 1, false);
    if cfg.brightness == 0.0 && cfg.contrast == 0.0 && cfg.saturation == 0.0 {
        return x;
    }
    let factor = |j: f64| {
        uniform(b, 1.0 - j, 1.0 + j)
            .view([b, 1, 1])
            .to_device(device)
    };
    let bright = factor(cfg.brightness);
    let contrast = factor(cfg.contrast);
    let sat = factor(cfg.saturation);
    colour_jitter(&x, &bright, &contrast, &sat)
}

/// Colour jitter of `[B, 3, H, W]` images by per-image brightness,
/// contrast and saturation factors (each `[B, 1, 1]`), then clamped to
/// [0, 1]. The three compose into one affine map per image,
/// x -> A x + o with A = c b (s I + (1-s) 1 w^T) (w: the grey weights) and
/// o = (1-c) b m, m the image's mean grey level: one reduction, one batched
/// 3x3 matmul and a clamp, instead of a dozen full-image passes (the same
/// values up to float rounding as the step-by-step form the tests hold).
fn colour_jitter(x: &Tensor, bright: &Tensor, contrast: &Tensor, sat: &Tensor) -> Tensor {
    let size = x.size();
    let (b, h, wd) = (size[0], size[2], size[3]);
    let device = x.device();
    let w = Tensor::from_slice(&GREY).view([1, 1, 3]).to_device(device);
    let flat = x.view([b, 3, h * wd]);
    let mean_grey = (flat
        .mean_dim([2].as_slice(), false, Kind::Float)
        .view([b, 1, 3])
        * &w)
        .sum_dim_intlist([2].as_slice(), true, Kind::Float);
    let eye = Tensor::eye(3, (Kind::Float, device)).unsqueeze(0);
    let m: Tensor = &eye * sat + (1.0 - sat) * w.expand([b, 3, 3], false);
    let a: Tensor = m * (contrast * bright);
    let offset: Tensor = (1.0 - contrast) * bright * mean_grey;
    let mut y: Tensor = a.bmm(&flat) + offset;
    let _ = y.clamp_(0.0, 1.0);
    y.view([b, 3, h, wd])
}

/// Luma weights of the grey level that contrast and saturation use.
const GREY: [f32; 3] = [0.299, 0.587, 0.114];

#[cfg(test)]
mod tests {
    use super::*;

    fn images() -> Tensor {
        tch::manual_seed(0);
        Tensor::rand([4, 3, 16, 16], (Kind::Float, tch::Device::Cpu)) * 0.8 + 0.1
    }

    fn max_abs(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

    #[test]
    fn the_identity_settings_leave_images_unchanged() {
        let _rng = crate::torch_rng_lock();
        let x = images();
        let cfg = AugmentConfig {
            crop: 1.0,
            rotation_deg: 0.0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            ..AugmentConfig::default()
        };
        let y = augment(&x, &cfg);
        assert!(max_abs(&(y - &x)) < 1e-5);
        let off = AugmentConfig {
            enabled: false,
            ..AugmentConfig::default()
        };
        assert_eq!(max_abs(&(augment(&x, &off) - &x)), 0.0);
    }

    #[test]
    fn brightness_scales_each_image_by_one_factor_within_bounds() {
        let _rng = crate::torch_rng_lock();
        let x = images();
        let cfg = AugmentConfig {
            crop: 1.0,
            rotation_deg: 0.0,
            brightness: 0.1,
            contrast: 0.0,
            saturation: 0.0,
            ..AugmentConfig::default()
        };
        let ratio = augment(&x, &cfg) / &x;
        for i in 0..4 {
            let r = ratio.get(i);
            let (lo, hi) = (r.min().double_value(&[]), r.max().double_value(&[]));
            assert!(
                hi - lo < 1e-4,
                "image {i}: one factor per image, got [{lo}, {hi}]"
            );
            assert!((0.9 - 1e-5..=1.1 + 1e-5).contains(&lo), "factor {lo}");
        }
    }

    /// The colour jitter step by step (brightness, then contrast about the
    /// mean grey level, then saturation about each pixel's grey level).
    fn colour_jitter_reference(
        x: &Tensor,
        bright: &Tensor,
        contrast: &Tensor,
        sat: &Tensor,
    ) -> Tensor {
        let b = x.size()[0];
        let per_image = |f: &Tensor| f.view([b, 1, 1, 1]);
        let grey = |t: &Tensor| {
            let w = Tensor::from_slice(&GREY).view([1, 3, 1, 1]);
            (t * w).sum_dim_intlist([1].as_slice(), true, Kind::Float)
        };
        let x = x * per_image(bright);
        let mean = grey(&x).mean_dim([1, 2, 3].as_slice(), true, Kind::Float);
        let x = (&x - &mean) * per_image(contrast) + &mean;
        let g = grey(&x);
        let x = &g + (&x - &g) * per_image(sat);
        x.clamp(0.0, 1.0)
    }

    #[test]
    fn the_fused_colour_jitter_is_the_step_by_step_one() {
        let _rng = crate::torch_rng_lock();
        let x = images();
        let f = |v: [f32; 4]| Tensor::from_slice(&v).view([4, 1, 1]);
        let (bright, contrast, sat) = (
            f([0.7, 1.0, 1.3, 1.1]),
            f([1.25, 0.8, 1.0, 0.9]),
            f([0.75, 1.3, 1.1, 1.0]),
        );
        let got = colour_jitter(&x, &bright, &contrast, &sat);
        let want = colour_jitter_reference(&x, &bright, &contrast, &sat);
        assert!(
            max_abs(&(&got - &want)) < 1e-5,
            "{}",
            max_abs(&(&got - &want))
        );
        // The jitter did something, and clamped where it had to.
        assert!(max_abs(&(&want - &x)) > 1e-2);
        assert!(got.max().double_value(&[]) <= 1.0 && got.min().double_value(&[]) >= 0.0);
    }

    #[test]
    fn default_augmentation_changes_images_differently_and_keeps_range() {
        let _rng = crate::torch_rng_lock();
        let x = images();
        let y = augment(&x, &AugmentConfig::default());
        assert_eq!(y.size(), x.size());
        assert!(y.min().double_value(&[]) >= 0.0 && y.max().double_value(&[]) <= 1.0);
        let d0 = max_abs(&(y.get(0) - x.get(0)));
        assert!(d0 > 1e-3, "augmentation did nothing");
        // Two calls draw independent transforms.
        let z = augment(&x, &AugmentConfig::default());
        assert!(max_abs(&(z - &y)) > 1e-3);
    }
}
