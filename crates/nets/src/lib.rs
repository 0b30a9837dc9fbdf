//! Networks and tensor plumbing on tch (libtorch): the bridge from core
//! types to tensors, a report of the linked libtorch, and the networks of the
//! EXPO-FT learner, one file each:
//!
//! - [`mlp`]: [`Mlp`], Linear / LayerNorm / activation stacks.
//! - [`ensemble`]: [`EnsembleMlp`], `E` MLPs as one batched computation (the REDQ critic).
//! - [`encoder`]: [`ResNetEncoder`] (GroupNorm ResNet) and [`ObsEncoder`] (cameras + proprio).
//! - [`tanh_gaussian`]: [`TanhGaussian`], the squashed Gaussian policy head.
//! - [`temperature`]: [`Temperature`], the learned entropy coefficient.
//! - [`flow`]: [`FlowPolicy`], a flow-matching policy over action chunks.
//! - [`fused`]: [`FusedEncoders`], several encoders as one grouped network (acting).
//! - [`polyak`]: [`polyak_update`] and [`hard_copy`] for target networks.
//!
//! Every network takes an `nn::Path` and names its weights below it, so
//! checkpoint keys follow the code (`critic.hidden0.weight`,
//! `encoder.side.stage1.block0.conv1.weight`, ...). Every component with
//! hyperparameters has a `*Config` (serde, `deny_unknown_fields`, `Default`).
//! Forward passes check the shapes they are given and return
//! [`NetsError`] rather than panicking. Randomness (initialisation, sampling)
//! comes only from libtorch's generator: seed it with `tch::manual_seed`.

mod check;
pub mod encoder;
pub mod ensemble;
pub mod error;
pub mod flow;
pub mod fused;
pub mod mlp;
pub mod polyak;
pub mod tanh_gaussian;
pub mod temperature;

pub use encoder::{
    spatial_softmax, EncoderConfig, ObsEncoder, ObsEncoderConfig, Pooling, ResNetEncoder,
};
pub use ensemble::{EnsembleConfig, EnsembleMlp};
pub use error::NetsError;
pub use flow::{FlowConfig, FlowPolicy};
pub use fused::FusedEncoders;
pub use mlp::{Activation, Mlp, MlpConfig};
pub use polyak::{hard_copy, hard_copy_except, polyak_update, share_variables};
pub use tanh_gaussian::{tanh_gaussian_log_prob, TanhGaussian, TanhGaussianConfig, TanhSample};
pub use temperature::{Temperature, TemperatureConfig};

use std::sync::OnceLock;

use expo_core::{Image, SpecError};
use tch::{Device, Kind, Tensor};

/// Stacks same-sized images into a `[B, 3, H, W]` float tensor in `[0, 1]`.
pub fn images_to_tensor(images: &[&Image], device: Device) -> Result<Tensor, SpecError> {
    let Some(first) = images.first() else {
        return Ok(Tensor::zeros([0, 3, 0, 0], (Kind::Float, device)));
    };
    let (h, w) = (first.height, first.width);
    let mut bytes = Vec::with_capacity(images.len() * first.data.len());
    for image in images {
        if image.height != h || image.width != w {
            return Err(SpecError::ImageSize {
                camera: "batch".into(),
                expected_h: h,
                expected_w: w,
                got_h: image.height,
                got_w: image.width,
            });
        }
        let expected = h as usize * w as usize * 3;
        if image.data.len() != expected {
            return Err(SpecError::ImageBuffer {
                height: h,
                width: w,
                expected,
                got: image.data.len(),
            });
        }
        bytes.extend_from_slice(&image.data);
    }
    let hwc = Tensor::from_slice(&bytes).view([images.len() as i64, h as i64, w as i64, 3]);
    // Contiguous NCHW, not the permuted (channels-last) strides: libtorch
    // follows an input's memory format through every convolution and
    // GroupNorm after it, and its channels-last GroupNorm is up to 60x
    // slower at batch 1 (docs/results.md).
    Ok(hwc
        .permute([0, 3, 1, 2])
        .contiguous()
        .to_kind(Kind::Float)
        .to_device(device)
        / 255.0)
}

/// A `[B, D]` float tensor from rows of equal length.
pub fn rows_to_tensor(rows: &[&[f32]], device: Device) -> Tensor {
    let d = rows.first().map_or(0, |r| r.len());
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_slice(&flat)
        .view([rows.len() as i64, d as i64])
        .to_device(device)
}

/// Loads libtorch's CUDA half when the libtorch on the library path has one.
///
/// Our binaries call only symbols of `libtorch_cpu.so`, so the linker keeps
/// no dependency on `libtorch.so` and nothing would load `libtorch_cuda.so`:
/// on a CUDA machine (for example with `LD_LIBRARY_PATH` pointing at its
/// PyTorch's `torch/lib`), CUDA would look absent. Call this before the first
/// device query; the lean CPU set-up has no CUDA library and it returns false.
pub fn load_cuda_backend() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        // SAFETY: dlopen with a valid NUL-terminated name; the handle is kept
        // for the life of the process (never dlclosed).
        let handle = unsafe {
            libc::dlopen(
                c"libtorch_cuda.so".as_ptr(),
                libc::RTLD_NOW | libc::RTLD_GLOBAL,
            )
        };
        !handle.is_null()
    })
}

/// What the linked libtorch offers, for `expo-ft doctor`.
#[derive(Debug, Clone)]
pub struct TorchInfo {
    pub cuda_backend_loaded: bool,
    pub cuda_available: bool,
    pub cuda_devices: usize,
    pub cudnn_available: bool,
    pub threads: i32,
}

pub fn torch_info() -> TorchInfo {
    TorchInfo {
        cuda_backend_loaded: load_cuda_backend(),
        cuda_available: tch::Cuda::is_available(),
        cuda_devices: tch::Cuda::device_count().max(0) as usize,
        cudnn_available: tch::Cuda::cudnn_is_available(),
        threads: tch::get_num_threads(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_become_chw_floats_in_unit_range() {
        // 2x2 image: pixel (row 0, col 1) is (255, 0, 51); the rest black.
        let mut data = vec![0u8; 2 * 2 * 3];
        data[3..6].copy_from_slice(&[255, 0, 51]);
        let img = Image::new(2, 2, data).unwrap();
        let t = images_to_tensor(&[&img, &img], Device::Cpu).unwrap();
        assert_eq!(t.size(), vec![2, 3, 2, 2]);
        assert_eq!(t.kind(), Kind::Float);
        assert_eq!(t.double_value(&[1, 0, 0, 1]), 1.0);
        assert!((t.double_value(&[0, 2, 0, 1]) - 0.2).abs() < 1e-6);
        assert_eq!(t.double_value(&[0, 0, 1, 1]), 0.0);
        // Laid out as NCHW (the permuted HWC strides would send every
        // convolution and GroupNorm after it down the channels-last path).
        assert!(t.is_contiguous(), "strides {:?}", t.stride());
        assert_eq!(t.stride(), vec![12, 4, 2, 1]);
    }

    #[test]
    fn mixed_image_sizes_are_an_error() {
        let a = Image::black(2, 2);
        let b = Image::black(2, 3);
        let err = images_to_tensor(&[&a, &b], Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("2x3, expected 2x2"), "{err}");
    }

    #[test]
    fn libtorch_computes() {
        // A matmul through the linked libtorch: proves the set-up links and loads.
        let a = rows_to_tensor(&[&[1.0, 2.0], &[3.0, 4.0]], Device::Cpu);
        let b = a.matmul(&a);
        assert_eq!(b.double_value(&[0, 0]), 7.0);
        assert_eq!(b.double_value(&[1, 1]), 22.0);
        assert!(torch_info().threads >= 1);
    }
}
