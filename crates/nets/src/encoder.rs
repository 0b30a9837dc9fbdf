//! Image and observation encoders.
//!
//! [`ResNetEncoder`]: a ResNet-style encoder with GroupNorm instead of
//! BatchNorm (RL minibatches are not iid, and a target network must not keep
//! running statistics of its own):
//!
//! ```text
//! x - 0.5
//! stem:   conv kxk (stride s) -> GroupNorm -> ReLU [-> max-pool 3x3 stride 2]
//! stage i (i = 0..): depth_i basic blocks with filters_i channels; the first
//!         block of stage i > 0 has stride 2
//!   block: conv3x3 (stride) -> GN -> ReLU -> conv3x3 -> GN, + skip, ReLU
//!          skip = identity, or conv1x1 (stride) -> GN when the shape changes
//! head:   global average pool -> Linear(filters_last, out_dim) -> LayerNorm -> tanh
//! ```
//!
//! `filters_i = filters * 2^i` when `double_filters` (the paper's ResNet:
//! 64, 128, 256, 512), else `filters` throughout. Every GroupNorm has the
//! largest group count `<= max_groups` that divides its channels (8 groups
//! for every width that is a multiple of 8). Convolutions have no bias (a
//! GroupNorm follows each); their weights keep tch's default Kaiming-uniform
//! initialisation (fan in, ReLU gain); GroupNorm starts at weight 1, bias 0.
//!
//! Weights, under the encoder's path: `stem.conv.weight`, `stem.norm.*`,
//! `stage{i}.block{j}.{conv1,norm1,conv2,norm2}.*`, and where the block
//! projects its skip `stage{i}.block{j}.{proj,proj_norm}.*`;
//! `head.linear.*`, `head.norm.*`.
//!
//! [`ObsEncoder`]: one `ResNetEncoder` per camera (path = the camera name)
//! plus a proprio embedding `Linear(P, 64) -> LayerNorm -> tanh` (path
//! `proprio.{linear,norm}`), concatenated in camera order, proprio last.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::check;
use crate::error::{NetsError, Result};
use crate::mlp::{layer_norm, torch_linear};

/// Hyperparameters of a [`ResNetEncoder`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// Basic blocks per stage; stage `i > 0` halves the resolution.
    pub stage_depths: Vec<i64>,
    /// Channels of the stem and of stage 0.
    pub filters: i64,
    /// Double the channels at every stage (`filters * 2^i`); else keep `filters`.
    pub double_filters: bool,
    /// Kernel size of the stem convolution (odd; padding `k / 2`).
    pub stem_kernel: i64,
    /// Stride of the stem convolution.
    pub stem_stride: i64,
    /// A 3x3, stride-2 max-pool after the stem (as in the ImageNet ResNet).
    pub stem_pool: bool,
    /// Upper bound on the GroupNorm group count.
    pub max_groups: i64,
    /// Width of the output features.
    pub out_dim: i64,
    /// How the last feature map becomes a vector before the head.
    pub pooling: Pooling,
    /// Run the convolutions in bfloat16 (inputs and weights cast, outputs
    /// back to float32; the weights, GroupNorm and everything after stay
    /// float32). Measured on an AVX-512 BF16 CPU: 2-4x faster per
    /// convolution but only ~10% off an update round, at bfloat16's 8-bit
    /// mantissa and with learning not yet compared: off by default.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub conv_bf16: bool,
}

/// Reduction of the final `[B, C, h, w]` feature map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pooling {
    /// Global average: `[B, C]`. Translation-invariant; forgets *where*.
    Average,
    /// Spatial softmax keypoints plus the average: per channel the expected
    /// (x, y) under a softmax over positions, and the mean, `[B, 3C]`. Keeps
    /// where things are, which picking an object needs.
    SpatialSoftmax,
}

impl Default for EncoderConfig {
    /// A small encoder for 64x64 images on a 2-core CPU: 3x3 stem of
    /// stride 2, stages (1, 1) of 16 and 32 channels, 64-d output. On a
    /// 64x64 image the stages run at 32x32 and 16x16.
    fn default() -> Self {
        Self {
            stage_depths: vec![1, 1],
            filters: 16,
            double_filters: true,
            stem_kernel: 3,
            stem_stride: 2,
            stem_pool: false,
            max_groups: 8,
            out_dim: 64,
            pooling: Pooling::SpatialSoftmax,
            conv_bf16: false,
        }
    }
}

impl EncoderConfig {
    /// The paper's encoder: ResNet-34 layout (stages 3, 4, 6, 3 of basic
    /// blocks; 64, 128, 256, 512 channels; 7x7 stride-2 stem and max-pool)
    /// with GroupNorm, 512-d output. About 21 M parameters.
    pub fn paper() -> Self {
        Self {
            stage_depths: vec![3, 4, 6, 3],
            filters: 64,
            double_filters: true,
            stem_kernel: 7,
            stem_stride: 2,
            stem_pool: true,
            max_groups: 8,
            out_dim: 512,
            pooling: Pooling::Average,
            conv_bf16: false,
        }
    }

    /// Floating-point operations of the convolutions of one forward pass
    /// over one `h x w` image (a multiply-add counts 2; GroupNorm, ReLU,
    /// pooling and the head's Linear are not counted).
    pub fn conv_flops(&self, h: i64, w: i64) -> f64 {
        let out = |x: i64, stride: i64| (x - 1) / stride + 1;
        let conv = |c_in: i64, c_out: i64, k: i64, ho: i64, wo: i64| {
            2.0 * (k * k * c_in * c_out) as f64 * (ho * wo) as f64
        };
        let (mut h, mut w) = (out(h, self.stem_stride), out(w, self.stem_stride));
        let mut total = conv(3, self.filters, self.stem_kernel, h, w);
        if self.stem_pool {
            (h, w) = (out(h, 2), out(w, 2));
        }
        let mut c_in = self.filters;
        for (i, &depth) in self.stage_depths.iter().enumerate() {
            let c_out = self.stage_filters(i);
            for j in 0..depth {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                let (ho, wo) = (out(h, stride), out(w, stride));
                total += conv(c_in, c_out, 3, ho, wo) + conv(c_out, c_out, 3, ho, wo);
                if stride != 1 || c_in != c_out {
                    total += conv(c_in, c_out, 1, ho, wo);
                }
                (h, w, c_in) = (ho, wo, c_out);
            }
        }
        total
    }

    /// Channels of stage `i`.
    pub fn stage_filters(&self, i: usize) -> i64 {
        if self.double_filters {
            self.filters << i
        } else {
            self.filters
        }
    }

    fn validate(&self) -> Result<()> {
        const C: &str = "EncoderConfig";
        if self.stage_depths.is_empty() {
            return Err(NetsError::Config {
                component: C,
                field: "stage_depths",
                reason: "needs at least one stage".into(),
            });
        }
        check::widths(C, "stage_depths", &self.stage_depths)?;
        if self.stage_depths.len() > 16 {
            return Err(NetsError::Config {
                component: C,
                field: "stage_depths",
                reason: format!("at most 16 stages, got {}", self.stage_depths.len()),
            });
        }
        check::at_least(C, "filters", self.filters, 1)?;
        check::at_least(C, "stem_stride", self.stem_stride, 1)?;
        check::at_least(C, "max_groups", self.max_groups, 1)?;
        check::at_least(C, "out_dim", self.out_dim, 1)?;
        check::at_least(C, "stem_kernel", self.stem_kernel, 1)?;
        if self.stem_kernel % 2 == 0 {
            return Err(NetsError::Config {
                component: C,
                field: "stem_kernel",
                reason: format!("must be odd, got {}", self.stem_kernel),
            });
        }
        Ok(())
    }
}

/// The largest divisor of `channels` that is at most `max_groups`.
pub fn group_count(channels: i64, max_groups: i64) -> i64 {
    (1..=max_groups.min(channels).max(1))
        .rev()
        .find(|g| channels % g == 0)
        .unwrap_or(1)
}

/// A bias-free `k x k` convolution (padding `k / 2`), in float32 or, where
/// `bf16`, in bfloat16.
#[derive(Debug)]
pub(crate) struct Conv {
    inner: nn::Conv2D,
    pub(crate) stride: i64,
    pub(crate) padding: i64,
    pub(crate) bf16: bool,
}

impl Conv {
    fn forward(&self, x: &Tensor) -> Tensor {
        if !self.bf16 {
            return self.inner.forward(x);
        }
        let bf = Kind::BFloat16;
        x.to_kind(bf)
            .conv2d(
                &self.inner.ws.to_kind(bf),
                None::<Tensor>,
                [self.stride; 2],
                [self.padding; 2],
                [1, 1],
                1,
            )
            .to_kind(Kind::Float)
    }

    pub(crate) fn ws(&self) -> &Tensor {
        &self.inner.ws
    }
}

fn conv(path: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, bf16: bool) -> Conv {
    let inner = nn::conv2d(
        path,
        c_in,
        c_out,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            bias: false,
            ..Default::default()
        },
    );
    Conv {
        inner,
        stride,
        padding: k / 2,
        bf16,
    }
}

fn group_norm(path: nn::Path, channels: i64, max_groups: i64) -> nn::GroupNorm {
    nn::group_norm(
        path,
        group_count(channels, max_groups),
        channels,
        Default::default(),
    )
}

/// Every `stride`-th row and column of `x [B, C, H, W]`, from the first:
/// the pixels a 1x1 convolution of that stride reads.
pub(crate) fn subsample(x: &Tensor, stride: i64) -> Tensor {
    if stride == 1 {
        return x.shallow_clone();
    }
    let size = x.size();
    x.slice(2, 0, size[2], stride).slice(3, 0, size[3], stride)
}

#[derive(Debug)]
pub(crate) struct BasicBlock {
    pub(crate) stride: i64,
    pub(crate) conv1: Conv,
    pub(crate) norm1: nn::GroupNorm,
    pub(crate) conv2: Conv,
    pub(crate) norm2: nn::GroupNorm,
    pub(crate) proj: Option<(Conv, nn::GroupNorm)>,
}

impl BasicBlock {
    fn new(
        path: &nn::Path,
        (c_in, c_out): (i64, i64),
        stride: i64,
        max_groups: i64,
        bf16: bool,
    ) -> Self {
        // The 1x1 projection runs at stride 1 on the input subsampled by
        // `stride` (the same numbers as a strided 1x1 convolution, whose
        // backward is ~2x slower in oneDNN at these sizes).
        let proj = (stride != 1 || c_in != c_out).then(|| {
            (
                conv(path / "proj", c_in, c_out, 1, 1, bf16),
                group_norm(path / "proj_norm", c_out, max_groups),
            )
        });
        Self {
            stride,
            conv1: conv(path / "conv1", c_in, c_out, 3, stride, bf16),
            norm1: group_norm(path / "norm1", c_out, max_groups),
            conv2: conv(path / "conv2", c_out, c_out, 3, 1, bf16),
            norm2: group_norm(path / "norm2", c_out, max_groups),
            proj,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.norm1.forward(&self.conv1.forward(x)).relu();
        let h = self.norm2.forward(&self.conv2.forward(&h));
        let skip = match &self.proj {
            Some((conv, norm)) => norm.forward(&conv.forward(&subsample(x, self.stride))),
            None => x.shallow_clone(),
        };
        (h + skip).relu()
    }
}

/// ResNet-style image encoder, `[B, 3, H, W]` floats in `[0, 1]` to
/// `[B, out_dim]` features in `(-1, 1)`. See the module docs.
#[derive(Debug)]
pub struct ResNetEncoder {
    pub(crate) stem: Conv,
    pub(crate) stem_norm: nn::GroupNorm,
    pub(crate) stem_pool: bool,
    pub(crate) blocks: Vec<BasicBlock>,
    pub(crate) head: nn::Linear,
    pub(crate) head_norm: nn::LayerNorm,
    pub(crate) out_dim: i64,
    pub(crate) pooling: Pooling,
}

/// Per channel: softmax over the `h*w` positions, then the expected x and y
/// (in [-1, 1]) and the plain mean: `[B, C, h, w] -> [B, 3C]`.
pub fn spatial_softmax(h: &Tensor) -> Tensor {
    let size = h.size();
    let (b, c, hh, ww) = (size[0], size[1], size[2], size[3]);
    let flat = h.view([b, c, hh * ww]);
    let attn = flat.softmax(-1, h.kind());
    let opts = (h.kind(), h.device());
    let ys = Tensor::linspace(-1.0, 1.0, hh, opts);
    let xs = Tensor::linspace(-1.0, 1.0, ww, opts);
    let grid_y = ys.view([hh, 1]).expand([hh, ww], false).reshape([hh * ww]);
    let grid_x = xs.view([1, ww]).expand([hh, ww], false).reshape([hh * ww]);
    let ex = (&attn * grid_x).sum_dim_intlist([-1i64].as_slice(), false, None);
    let ey = (&attn * grid_y).sum_dim_intlist([-1i64].as_slice(), false, None);
    let mean = flat.mean_dim([-1i64].as_slice(), false, None);
    Tensor::cat(&[ex, ey, mean], 1)
}

impl ResNetEncoder {
    pub fn new<'a, P: Borrow<nn::Path<'a>>>(path: P, config: &EncoderConfig) -> Result<Self> {
        let path = path.borrow();
        config.validate()?;
        let g = config.max_groups;
        let stem_path = path / "stem";
        let stem = conv(
            &stem_path / "conv",
            3,
            config.filters,
            config.stem_kernel,
            config.stem_stride,
            config.conv_bf16,
        );
        let stem_norm = group_norm(&stem_path / "norm", config.filters, g);
        let mut blocks = Vec::new();
        let mut c_in = config.filters;
        for (i, &depth) in config.stage_depths.iter().enumerate() {
            let c_out = config.stage_filters(i);
            for j in 0..depth {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                let block_path = path / format!("stage{i}") / format!("block{j}");
                blocks.push(BasicBlock::new(
                    &block_path,
                    (c_in, c_out),
                    stride,
                    g,
                    config.conv_bf16,
                ));
                c_in = c_out;
            }
        }
        let head_path = path / "head";
        let pooled_dim = match config.pooling {
            Pooling::Average => c_in,
            Pooling::SpatialSoftmax => 3 * c_in,
        };
        Ok(Self {
            stem,
            stem_norm,
            stem_pool: config.stem_pool,
            blocks,
            head: torch_linear(&(&head_path / "linear"), pooled_dim, config.out_dim),
            head_norm: layer_norm(&(&head_path / "norm"), config.out_dim),
            out_dim: config.out_dim,
            pooling: config.pooling,
        })
    }

    pub fn out_dim(&self) -> i64 {
        self.out_dim
    }

    /// `images: [B, 3, H, W]` float in `[0, 1]` (any `H, W >= 1`)
    /// `-> [B, out_dim]` in `(-1, 1)`.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let size = check::shape(
            "ResNetEncoder images",
            images,
            &[None, Some(3), None, None],
            "[B, 3, H, W]",
        )?;
        if size[2] < 1 || size[3] < 1 {
            return Err(NetsError::Shape {
                what: "ResNetEncoder images".into(),
                expected: "[B, 3, H, W] with H, W >= 1".into(),
                got: size,
            });
        }
        check::kind_device("ResNetEncoder images", images, self.stem.ws())?;
        let mut h = self
            .stem_norm
            .forward(&self.stem.forward(&(images - 0.5)))
            .relu();
        if self.stem_pool {
            h = h.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        }
        for block in &self.blocks {
            h = block.forward(&h);
        }
        let pooled = match self.pooling {
            Pooling::Average => h.mean_dim([2i64, 3].as_slice(), false, None),
            Pooling::SpatialSoftmax => spatial_softmax(&h),
        };
        Ok(self.head_norm.forward(&self.head.forward(&pooled)).tanh())
    }
}

/// Hyperparameters of an [`ObsEncoder`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObsEncoderConfig {
    /// The encoder of every camera (each camera has its own weights).
    pub image: EncoderConfig,
    /// Width of the proprio embedding.
    pub proprio_dim_out: i64,
}

impl Default for ObsEncoderConfig {
    fn default() -> Self {
        Self {
            image: EncoderConfig::default(),
            proprio_dim_out: 64,
        }
    }
}

impl ObsEncoderConfig {
    /// The paper's critic encoder: [`EncoderConfig::paper`] per camera, 64-d proprio.
    pub fn paper() -> Self {
        Self {
            image: EncoderConfig::paper(),
            proprio_dim_out: 64,
        }
    }
}

/// Named cameras plus proprioception to one feature vector:
/// `[B, n_cams * image.out_dim + proprio_dim_out]`.
#[derive(Debug)]
pub struct ObsEncoder {
    pub(crate) cameras: Vec<(String, ResNetEncoder)>,
    pub(crate) image_config: EncoderConfig,
    pub(crate) proprio: nn::Linear,
    pub(crate) proprio_norm: nn::LayerNorm,
    pub(crate) proprio_dim: i64,
    out_dim: i64,
}

impl ObsEncoder {
    /// `cameras`: the camera names, in the order `forward` takes their
    /// images; each is a weight-path component, so it must be non-empty,
    /// contain no `.`, be unique, and not be `proprio`. No cameras is allowed
    /// (a proprio-only encoder). `proprio_dim >= 1`.
    pub fn new<'a, P: Borrow<nn::Path<'a>>, S: AsRef<str>>(
        path: P,
        cameras: &[S],
        proprio_dim: i64,
        config: &ObsEncoderConfig,
    ) -> Result<Self> {
        const C: &str = "ObsEncoder";
        let path = path.borrow();
        check::at_least(C, "proprio_dim", proprio_dim, 1)?;
        check::at_least(C, "proprio_dim_out", config.proprio_dim_out, 1)?;
        config.image.validate()?;
        let mut encoders: Vec<(String, ResNetEncoder)> = Vec::with_capacity(cameras.len());
        for name in cameras {
            let name = name.as_ref();
            let bad = if name.is_empty() {
                Some("is empty")
            } else if name.contains('.') {
                Some("contains '.' (the weight-path separator)")
            } else if name == "proprio" {
                Some("is reserved for the proprio embedding")
            } else if encoders.iter().any(|(n, _)| n == name) {
                Some("appears twice")
            } else {
                None
            };
            if let Some(bad) = bad {
                return Err(NetsError::Config {
                    component: C,
                    field: "cameras",
                    reason: format!("camera name {name:?} {bad}"),
                });
            }
            encoders.push((
                name.to_string(),
                ResNetEncoder::new(path / name, &config.image)?,
            ));
        }
        let p = path / "proprio";
        let out_dim = encoders.len() as i64 * config.image.out_dim + config.proprio_dim_out;
        Ok(Self {
            cameras: encoders,
            image_config: config.image.clone(),
            proprio: torch_linear(&(&p / "linear"), proprio_dim, config.proprio_dim_out),
            proprio_norm: layer_norm(&(&p / "norm"), config.proprio_dim_out),
            proprio_dim,
            out_dim,
        })
    }

    /// Width of the features `forward` returns.
    pub fn out_dim(&self) -> i64 {
        self.out_dim
    }

    pub fn proprio_dim(&self) -> i64 {
        self.proprio_dim
    }

    /// The camera names, in the order `forward` takes their images.
    pub fn cameras(&self) -> impl Iterator<Item = &str> {
        self.cameras.iter().map(|(n, _)| n.as_str())
    }

    /// `images`: one `[B, 3, H, W]` float tensor in `[0, 1]` per camera, in
    /// camera order (sizes may differ between cameras); `proprio: [B, P]`
    /// `-> [B, n_cams * image.out_dim + proprio_dim_out]`, each part in `(-1, 1)`.
    pub fn forward(&self, images: &[Tensor], proprio: &Tensor) -> Result<Tensor> {
        if images.len() != self.cameras.len() {
            return Err(NetsError::Shape {
                what: format!(
                    "ObsEncoder images (one per camera: {:?})",
                    self.cameras().collect::<Vec<_>>()
                ),
                expected: format!("{} tensors", self.cameras.len()),
                got: vec![images.len() as i64],
            });
        }
        let b = check::shape(
            "ObsEncoder proprio",
            proprio,
            &[None, Some(self.proprio_dim)],
            &format!("[B, {}]", self.proprio_dim),
        )?[0];
        check::kind_device("ObsEncoder proprio", proprio, &self.proprio.ws)?;
        let mut parts = Vec::with_capacity(self.cameras.len() + 1);
        for ((name, encoder), image) in self.cameras.iter().zip(images) {
            let what = format!("ObsEncoder camera {name:?}");
            check::shape(
                &what,
                image,
                &[Some(b), Some(3), None, None],
                &format!("[{b}, 3, H, W]"),
            )?;
            parts.push(encoder.forward(image)?);
        }
        parts.push(
            self.proprio_norm
                .forward(&self.proprio.forward(proprio))
                .tanh(),
        );
        Ok(Tensor::cat(&parts, 1))
    }
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind, Tensor};

    use super::subsample;

    /// The projection's subsample-then-1x1 equals a strided 1x1 convolution,
    /// values and gradients, on even and odd sides.
    #[test]
    fn a_subsampled_1x1_convolution_is_the_strided_one() {
        tch::manual_seed(3);
        for (h, w) in [(32, 32), (33, 17), (1, 5)] {
            let opts = (Kind::Float, Device::Cpu);
            let x = Tensor::randn([2, 4, h, w], opts).set_requires_grad(true);
            let weight = Tensor::randn([6, 4, 1, 1], opts).set_requires_grad(true);
            let strided = x.conv2d(&weight, None::<Tensor>, [2, 2], [0, 0], [1, 1], 1);
            let ours = subsample(&x, 2).conv2d(&weight, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
            assert_eq!(strided.size(), ours.size(), "{h}x{w}");
            assert_eq!(f64::try_from((&strided - &ours).abs().max()).unwrap(), 0.0);
            let grads = |y: &Tensor| {
                let g =
                    Tensor::run_backward(&[(y * y).sum(Kind::Float)], &[&x, &weight], false, false);
                (g[0].copy(), g[1].copy())
            };
            let (a, b) = (grads(&strided), grads(&ours));
            assert!(f64::try_from((&a.0 - &b.0).abs().max()).unwrap() < 1e-5);
            assert!(f64::try_from((&a.1 - &b.1).abs().max()).unwrap() < 1e-4);
        }
        let x = Tensor::ones([1, 1, 3, 3], (Kind::Float, Device::Cpu));
        assert_eq!(subsample(&x, 1).size(), [1, 1, 3, 3]);
    }
}
