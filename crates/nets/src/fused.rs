//! [`FusedEncoders`]: several [`ObsEncoder`]s of one image configuration
//! over the same cameras, run as one grouped network for inference.
//!
//! At a decision (batch 1) the acting path encodes one observation with the
//! base policy's encoder and with the critic's: two cameras each, four small
//! ResNets, each of whose convolutions is a call with its own set-up for a
//! few megaflops. Side by side on the channel axis
//! they are one ResNet with `G = cameras x encoders` convolution groups: the
//! stem reads each camera's image once (groups = cameras, each writing the
//! channels of every encoder), every later convolution and GroupNorm runs
//! with `G` groups, and the heads are one batched matmul. Every group sees
//! exactly the channels its encoder would, so the features equal each
//! encoder's own `forward` up to float rounding (the convolution kernels
//! oneDNN picks for a grouped shape sum in another order).
//!
//! Only for small batches: at batch 64 (a training minibatch) oneDNN's
//! grouped convolutions took ~2x the time of the four dense encoders
//! (measured on the 2-core development machine, one thread), so training
//! keeps its encoders apart.
//!
//! The weights are a snapshot taken by [`FusedEncoders::new`], never
//! trained: build it again after the encoders' weights change.

use tch::{Kind, Tensor};

use crate::check;
use crate::encoder::{BasicBlock, Conv, ObsEncoder, Pooling, ResNetEncoder};
use crate::error::{NetsError, Result};
use crate::mlp::LAYER_NORM_EPS;

/// GroupNorm's epsilon (tch's default, which the encoders use).
const GROUP_NORM_EPS: f64 = 1e-5;

/// A grouped convolution: the members' weights stacked on the output axis.
#[derive(Debug)]
struct FusedConv {
    weight: Tensor,
    stride: i64,
    padding: i64,
    groups: i64,
    bf16: bool,
}

impl FusedConv {
    fn new(parts: &[&Conv], groups: i64) -> Self {
        let first = parts[0];
        let weight = Tensor::cat(&parts.iter().map(|c| c.ws()).collect::<Vec<_>>(), 0);
        let bf16 = first.bf16;
        Self {
            weight: if bf16 {
                weight.to_kind(Kind::BFloat16)
            } else {
                weight
            },
            stride: first.stride,
            padding: first.padding,
            groups,
            bf16,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let conv = |x: &Tensor| {
            x.conv2d(
                &self.weight,
                None::<Tensor>,
                [self.stride; 2],
                [self.padding; 2],
                [1, 1],
                self.groups,
            )
        };
        if self.bf16 {
            conv(&x.to_kind(Kind::BFloat16)).to_kind(Kind::Float)
        } else {
            conv(x)
        }
    }
}

/// A GroupNorm over the stacked channels: each member's groups in turn.
#[derive(Debug)]
struct FusedNorm {
    weight: Tensor,
    bias: Tensor,
    groups: i64,
}

impl FusedNorm {
    fn new(parts: &[&tch::nn::GroupNorm]) -> Result<Self> {
        let (mut ws, mut bs) = (Vec::new(), Vec::new());
        for p in parts {
            let (Some(w), Some(b)) = (&p.ws, &p.bs) else {
                return Err(NetsError::Config {
                    component: "FusedEncoders",
                    field: "GroupNorm",
                    reason: "every GroupNorm must be affine (the encoders' are)".into(),
                });
            };
            ws.push(w.shallow_clone());
            bs.push(b.shallow_clone());
        }
        Ok(Self {
            weight: Tensor::cat(&ws, 0),
            bias: Tensor::cat(&bs, 0),
            groups: parts.iter().map(|p| p.num_groups).sum(),
        })
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        x.group_norm(
            self.groups,
            Some(&self.weight),
            Some(&self.bias),
            GROUP_NORM_EPS,
            false,
        )
    }
}

#[derive(Debug)]
struct FusedBlock {
    stride: i64,
    conv1: FusedConv,
    norm1: FusedNorm,
    conv2: FusedConv,
    norm2: FusedNorm,
    proj: Option<(FusedConv, FusedNorm)>,
}

impl FusedBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.norm1.forward(&self.conv1.forward(x)).relu();
        let h = self.norm2.forward(&self.conv2.forward(&h));
        let skip = match &self.proj {
            Some((conv, norm)) => {
                norm.forward(&conv.forward(&crate::encoder::subsample(x, self.stride)))
            }
            None => x.shallow_clone(),
        };
        (h + skip).relu()
    }
}

/// One encoder's proprio embedding, `Linear -> LayerNorm -> tanh` (a copy
/// of its weights, like the rest of the snapshot).
#[derive(Debug)]
struct Proprio {
    weight: Tensor,
    bias: Option<Tensor>,
    norm_weight: Option<Tensor>,
    norm_bias: Option<Tensor>,
    width: i64,
}

impl Proprio {
    fn new(e: &ObsEncoder) -> Self {
        let copy = |t: &Option<Tensor>| t.as_ref().map(Tensor::copy);
        Self {
            weight: e.proprio.ws.copy(),
            bias: copy(&e.proprio.bs),
            norm_weight: copy(&e.proprio_norm.ws),
            norm_bias: copy(&e.proprio_norm.bs),
            width: e.proprio.ws.size()[0],
        }
    }

    fn forward(&self, proprio: &Tensor) -> Tensor {
        proprio
            .linear(&self.weight, self.bias.as_ref())
            .layer_norm(
                [self.width],
                self.norm_weight.as_ref(),
                self.norm_bias.as_ref(),
                LAYER_NORM_EPS,
                false,
            )
            .tanh()
    }
}

/// Several encoders of one image configuration over the same cameras, as
/// one grouped network. See the module docs.
#[derive(Debug)]
pub struct FusedEncoders {
    encoders: usize,
    cameras: usize,
    stem: FusedConv,
    stem_norm: FusedNorm,
    stem_pool: bool,
    blocks: Vec<FusedBlock>,
    pooling: Pooling,
    /// `[G, pooled, out]`, group `g = camera * encoders + encoder`.
    head_weight: Tensor,
    /// `[G, 1, out]`.
    head_bias: Tensor,
    norm_weight: Tensor,
    norm_bias: Tensor,
    out_dim: i64,
    proprio: Vec<Proprio>,
    proprio_dim: i64,
}

impl FusedEncoders {
    /// Snapshots `encoders`' weights into one grouped network. They must
    /// share the image configuration, the camera count and the proprio
    /// width (else an error says which differs); at least one encoder with
    /// at least one camera.
    pub fn new(encoders: &[&ObsEncoder]) -> Result<Self> {
        const C: &str = "FusedEncoders";
        let config_error = |field: &'static str, reason: String| NetsError::Config {
            component: C,
            field,
            reason,
        };
        let Some(first) = encoders.first() else {
            return Err(config_error(
                "encoders",
                "needs at least one encoder".into(),
            ));
        };
        let k = first.cameras.len();
        if k == 0 {
            return Err(config_error("cameras", "needs at least one camera".into()));
        }
        for (i, e) in encoders.iter().enumerate() {
            if e.cameras.len() != k {
                return Err(config_error(
                    "cameras",
                    format!("encoder {i} has {} cameras, encoder 0 {k}", e.cameras.len()),
                ));
            }
            if e.proprio_dim != first.proprio_dim {
                return Err(config_error(
                    "proprio_dim",
                    format!(
                        "encoder {i} takes {}-d proprio, encoder 0 {}-d",
                        e.proprio_dim, first.proprio_dim
                    ),
                ));
            }
            if e.image_config != first.image_config {
                return Err(config_error(
                    "image",
                    format!("encoder {i}'s image encoder configuration differs from encoder 0's"),
                ));
            }
        }
        let m = encoders.len();
        // Group g = camera * m + encoder: the stem's groups are the cameras,
        // each writing its channels for every encoder in turn.
        let nets: Vec<&ResNetEncoder> = (0..k)
            .flat_map(|c| encoders.iter().map(move |e| &e.cameras[c].1))
            .collect();
        let g = nets.len() as i64;
        let _no_grad = tch::no_grad_guard();
        let stem = FusedConv::new(&nets.iter().map(|n| &n.stem).collect::<Vec<_>>(), k as i64);
        let stem_norm = FusedNorm::new(&nets.iter().map(|n| &n.stem_norm).collect::<Vec<_>>())?;
        let mut blocks = Vec::new();
        for (j, b0) in nets[0].blocks.iter().enumerate() {
            let parts: Vec<_> = nets.iter().map(|n| &n.blocks[j]).collect();
            let convs = |f: fn(&BasicBlock) -> &Conv| {
                FusedConv::new(&parts.iter().map(|b| f(b)).collect::<Vec<_>>(), g)
            };
            let norms = |f: fn(&BasicBlock) -> &tch::nn::GroupNorm| {
                FusedNorm::new(&parts.iter().map(|b| f(b)).collect::<Vec<_>>())
            };
            let proj = match b0.proj {
                Some(_) => Some((
                    convs(|b| &b.proj.as_ref().expect("same config").0),
                    norms(|b| &b.proj.as_ref().expect("same config").1)?,
                )),
                None => None,
            };
            blocks.push(FusedBlock {
                stride: b0.stride,
                conv1: convs(|b| &b.conv1),
                norm1: norms(|b| &b.norm1)?,
                conv2: convs(|b| &b.conv2),
                norm2: norms(|b| &b.norm2)?,
                proj,
            });
        }
        let stack = |f: &dyn Fn(&ResNetEncoder) -> Result<Tensor>| -> Result<Tensor> {
            let parts = nets.iter().map(|n| f(n)).collect::<Result<Vec<_>>>()?;
            Ok(Tensor::stack(&parts, 0))
        };
        let affine = |t: &Option<Tensor>| {
            t.as_ref()
                .map(|t| t.view([1, -1]))
                .ok_or_else(|| config_error("head", "the head's LayerNorm must be affine".into()))
        };
        let head_bias =
            |n: &ResNetEncoder| {
                n.head.bs.as_ref().map(|b| b.view([1, -1])).ok_or_else(|| {
                    config_error("head", "the head's Linear must have a bias".into())
                })
            };
        Ok(Self {
            encoders: m,
            cameras: k,
            stem,
            stem_norm,
            stem_pool: nets[0].stem_pool,
            blocks,
            pooling: nets[0].pooling,
            head_weight: stack(&|n| Ok(n.head.ws.tr()))?,
            head_bias: stack(&head_bias)?,
            norm_weight: stack(&|n| affine(&n.head_norm.ws))?,
            norm_bias: stack(&|n| affine(&n.head_norm.bs))?,
            out_dim: nets[0].out_dim,
            proprio: encoders.iter().map(|e| Proprio::new(e)).collect(),
            proprio_dim: first.proprio_dim,
        })
    }

    /// How many encoders this fuses (the length of `forward`'s result).
    pub fn encoders(&self) -> usize {
        self.encoders
    }

    /// Whether `images` can run fused at all (checked before building one):
    /// at least one, each `[B, 3, H, W]`, all of one shape. `forward` also
    /// wants one per camera.
    pub fn fusable(images: &[Tensor]) -> bool {
        let Some(first) = images.first() else {
            return false;
        };
        let shape = first.size();
        shape.len() == 4 && shape[1] == 3 && images.iter().all(|i| i.size() == shape)
    }

    /// `images`: one `[B, 3, H, W]` per camera, all of one shape, `proprio
    /// [B, P]` -> each encoder's features, as its own
    /// [`ObsEncoder::forward`] would give them (in the order `new` took
    /// the encoders).
    pub fn forward(&self, images: &[Tensor], proprio: &Tensor) -> Result<Vec<Tensor>> {
        if images.len() != self.cameras || !Self::fusable(images) {
            return Err(NetsError::Shape {
                what: "FusedEncoders images".into(),
                expected: format!("{} tensors [B, 3, H, W] of one shape", self.cameras),
                got: images.iter().flat_map(|i| i.size()).collect(),
            });
        }
        let (k, m) = (self.cameras as i64, self.encoders as i64);
        let g = k * m;
        let b = images[0].size()[0];
        check::shape(
            "FusedEncoders proprio",
            proprio,
            &[Some(b), Some(self.proprio_dim)],
            &format!("[{b}, {}]", self.proprio_dim),
        )?;
        let x = Tensor::cat(images, 1) - 0.5;
        let mut h = self.stem_norm.forward(&self.stem.forward(&x)).relu();
        if self.stem_pool {
            h = h.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        }
        for block in &self.blocks {
            h = block.forward(&h);
        }
        let c = h.size()[1] / g;
        // -> [G, B, pooled], group-major.
        let pooled = match self.pooling {
            Pooling::Average => h
                .mean_dim([2i64, 3].as_slice(), false, None)
                .view([b, g, c])
                .permute([1, 0, 2]),
            Pooling::SpatialSoftmax => crate::encoder::spatial_softmax(&h)
                .view([b, 3, g, c])
                .permute([2, 0, 1, 3])
                .reshape([g, b, 3 * c]),
        };
        let head = pooled.bmm(&self.head_weight) + &self.head_bias;
        let feats = (head.layer_norm([self.out_dim], None::<Tensor>, None, LAYER_NORM_EPS, false)
            * &self.norm_weight
            + &self.norm_bias)
            .tanh();
        let mut out = Vec::with_capacity(self.encoders);
        for (e, p) in self.proprio.iter().enumerate() {
            let mut parts: Vec<Tensor> = (0..k).map(|cam| feats.get(cam * m + e as i64)).collect();
            parts.push(p.forward(proprio));
            out.push(Tensor::cat(&parts, 1));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use tch::{nn, Device, Kind, Tensor};

    use super::FusedEncoders;
    use crate::encoder::{EncoderConfig, ObsEncoder, ObsEncoderConfig, Pooling};

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        f64::try_from((a - b).abs().max()).unwrap()
    }

    /// Fused features equal each encoder's own, for the default encoder and
    /// for one with a pooled stem, average pooling and stride-1 blocks; on
    /// a batch of 1 (acting) and of 3.
    #[test]
    fn fused_features_equal_each_encoders_own() {
        let other = ObsEncoderConfig {
            image: EncoderConfig {
                stage_depths: vec![2, 1],
                filters: 8,
                stem_kernel: 5,
                stem_pool: true,
                pooling: Pooling::Average,
                out_dim: 16,
                ..EncoderConfig::default()
            },
            proprio_dim_out: 12,
        };
        for (config, encoders) in [(ObsEncoderConfig::default(), 2), (other, 3)] {
            tch::manual_seed(11);
            let vs = nn::VarStore::new(Device::Cpu);
            let cams = ["side", "wrist"];
            let nets: Vec<ObsEncoder> = (0..encoders)
                .map(|i| ObsEncoder::new(vs.root() / format!("e{i}"), &cams, 5, &config).unwrap())
                .collect();
            // Non-trivial GroupNorm and LayerNorm affines (they start at 1, 0).
            tch::no_grad(|| {
                for (name, mut t) in vs.variables() {
                    if name.contains("norm") {
                        t.copy_(&(Tensor::randn_like(&t) * 0.3 + 1.0));
                    }
                }
            });
            let fused = FusedEncoders::new(&nets.iter().collect::<Vec<_>>()).unwrap();
            assert_eq!(fused.encoders(), encoders);
            for b in [1, 3] {
                let opts = (Kind::Float, Device::Cpu);
                let images = [
                    Tensor::rand([b, 3, 32, 32], opts),
                    Tensor::rand([b, 3, 32, 32], opts),
                ];
                let proprio = Tensor::randn([b, 5], opts);
                let got = tch::no_grad(|| fused.forward(&images, &proprio)).unwrap();
                assert_eq!(got.len(), encoders);
                for (net, g) in nets.iter().zip(&got) {
                    let want = tch::no_grad(|| net.forward(&images, &proprio)).unwrap();
                    assert_eq!(g.size(), want.size());
                    let d = max_diff(g, &want);
                    assert!(d < 1e-5, "batch {b}: fused features differ by {d}");
                }
                // Each encoder's part is its own: not a copy of another's.
                assert!(max_diff(&got[0], &got[1]) > 1e-2);
            }
        }
    }

    /// Encoders that differ, images of two sizes and a wrong proprio width
    /// are refused with errors that say what was expected.
    #[test]
    fn mismatched_encoders_and_inputs_are_refused() {
        let vs = nn::VarStore::new(Device::Cpu);
        let a =
            ObsEncoder::new(vs.root() / "a", &["side", "wrist"], 5, &Default::default()).unwrap();
        let wider = ObsEncoderConfig {
            image: EncoderConfig {
                filters: 8,
                ..EncoderConfig::default()
            },
            ..Default::default()
        };
        let b = ObsEncoder::new(vs.root() / "b", &["side", "wrist"], 5, &wider).unwrap();
        let one = ObsEncoder::new(vs.root() / "c", &["side"], 5, &Default::default()).unwrap();
        let err = FusedEncoders::new(&[&a, &b]).unwrap_err().to_string();
        assert!(err.contains("image encoder configuration differs"), "{err}");
        let err = FusedEncoders::new(&[&a, &one]).unwrap_err().to_string();
        assert!(err.contains("1 cameras"), "{err}");
        assert!(FusedEncoders::new(&[]).is_err());

        let fused = FusedEncoders::new(&[&a]).unwrap();
        let opts = (Kind::Float, Device::Cpu);
        let mixed = [
            Tensor::rand([1, 3, 32, 32], opts),
            Tensor::rand([1, 3, 16, 16], opts),
        ];
        assert!(!FusedEncoders::fusable(&mixed));
        let err = fused
            .forward(&mixed, &Tensor::zeros([1, 5], opts))
            .unwrap_err();
        assert!(err.to_string().contains("of one shape"), "{err}");
        let batches = [
            Tensor::rand([1, 3, 32, 32], opts),
            Tensor::rand([2, 3, 32, 32], opts),
        ];
        assert!(!FusedEncoders::fusable(&batches));
        assert!(!FusedEncoders::fusable(&[]));
        let p4 =
            ObsEncoder::new(vs.root() / "d", &["side", "wrist"], 4, &Default::default()).unwrap();
        let err = FusedEncoders::new(&[&a, &p4]).unwrap_err().to_string();
        assert!(err.contains("4-d proprio"), "{err}");
        let same = [
            Tensor::rand([1, 3, 32, 32], opts),
            Tensor::rand([1, 3, 32, 32], opts),
        ];
        assert!(FusedEncoders::fusable(&same));
        let err = fused
            .forward(&same[..1], &Tensor::zeros([1, 5], opts))
            .unwrap_err();
        assert!(err.to_string().contains("2 tensors"), "{err}");
        let err = fused
            .forward(&same, &Tensor::zeros([1, 4], opts))
            .unwrap_err();
        assert!(err.to_string().contains("[1, 5]"), "{err}");
    }
}
