//! `video` features: the MP4 files LeRobot writes under `videos/`, decoded
//! with FFmpeg's own libraries (Debian's libavcodec: AV1 through dav1d,
//! H.264 and HEVC natively) through the `ffmpeg-next` binding.
//!
//! LeRobot v3.0 concatenates many episodes into one file per camera
//! (`videos/<feature>/chunk-XXX/file-YYY.mp4`); `meta/episodes/` says where
//! each episode starts (`videos/<feature>/from_timestamp`), and a frame's
//! own `timestamp` column counts from there. [`decode`] turns a whole file
//! into RGB frames with their presentation times; [`Frames::at`] finds the
//! frame of a timestamp.

use std::path::Path;

use expo_core::Image;

#[cfg(feature = "video")]
use crate::format_err;
#[cfg(not(feature = "video"))]
use crate::LeRobotError;
use crate::Result;

/// A video file's frames in presentation order, each with its time in
/// seconds from the start of the file.
#[derive(Clone, Debug, Default)]
pub struct Frames {
    pub times: Vec<f64>,
    pub images: Vec<Image>,
}

impl Frames {
    /// The frame shown at `t` seconds: the nearest presentation time, which
    /// must lie within `tolerance` seconds (LeRobot's frames sit exactly on
    /// `k / fps`; half a frame period tells neighbours apart).
    pub fn at(&self, t: f64, tolerance: f64) -> std::result::Result<&Image, String> {
        if self.times.is_empty() {
            return Err("the video has no frames".into());
        }
        let i = self.times.partition_point(|&x| x < t);
        let best = [i.checked_sub(1), (i < self.times.len()).then_some(i)]
            .into_iter()
            .flatten()
            .min_by(|&a, &b| {
                (self.times[a] - t)
                    .abs()
                    .total_cmp(&(self.times[b] - t).abs())
            })
            .unwrap_or(0);
        let gap = (self.times[best] - t).abs();
        if gap > tolerance {
            return Err(format!(
                "no frame within {tolerance:.4} s of {t:.4} s (nearest at {:.4} s; the file's \
                 frames span {:.4}..{:.4} s)",
                self.times[best],
                self.times[0],
                self.times[self.times.len() - 1]
            ));
        }
        Ok(&self.images[best])
    }
}

/// Decodes every frame of the first video stream of `path` to RGB, each
/// passed through `map` (e.g. a resize) as it comes out of the decoder.
#[cfg(feature = "video")]
pub fn decode(path: &Path, map: &mut dyn FnMut(Image) -> Image) -> Result<Frames> {
    use ffmpeg_next as ff;
    let fail = |what: &str, e: ff::Error| format_err(path, format!("{what}: {e}"));
    init();
    let mut input = ff::format::input(path).map_err(|e| fail("open the video", e))?;
    let stream = input
        .streams()
        .best(ff::media::Type::Video)
        .ok_or_else(|| format_err(path, "no video stream"))?;
    let index = stream.index();
    let time_base = f64::from(stream.time_base());
    let start = match stream.start_time() {
        // AV_NOPTS_VALUE: the stream does not say; count from zero.
        i64::MIN => 0,
        s => s,
    };
    let context = ff::codec::context::Context::from_parameters(stream.parameters())
        .map_err(|e| fail("the video's codec parameters", e))?;
    let mut decoder = context.decoder().video().map_err(|e| {
        fail(
            "no decoder for this video's codec in the FFmpeg libraries found at build time",
            e,
        )
    })?;
    let mut scaler: Option<(ff::software::scaling::Context, ff::format::Pixel, u32, u32)> = None;
    let mut frames = Frames::default();
    let mut decoded = ff::frame::Video::empty();
    let mut rgb = ff::frame::Video::empty();
    let mut drain = |decoder: &mut ff::decoder::Video, frames: &mut Frames| -> Result<()> {
        while decoder.receive_frame(&mut decoded).is_ok() {
            let (fmt, w, h) = (decoded.format(), decoded.width(), decoded.height());
            if !matches!(&scaler, Some((_, f, sw, sh)) if *f == fmt && *sw == w && *sh == h) {
                // As PyAV's `to_ndarray(format="rgb24")`, which LeRobot's
                // loader calls: the same pixels to the bit (tests/videos.rs).
                let flags = ff::software::scaling::Flags::BILINEAR;
                let ctx = ff::software::scaling::Context::get(
                    fmt,
                    w,
                    h,
                    ff::format::Pixel::RGB24,
                    w,
                    h,
                    flags,
                )
                .map_err(|e| fail("a converter from the video's pixel format to RGB", e))?;
                scaler = Some((ctx, fmt, w, h));
            }
            let Some((ctx, ..)) = scaler.as_mut() else {
                continue;
            };
            ctx.run(&decoded, &mut rgb)
                .map_err(|e| fail("converting a frame to RGB", e))?;
            let (stride, data) = (rgb.stride(0), rgb.data(0));
            let row = w as usize * 3;
            let mut pixels = Vec::with_capacity(row * h as usize);
            for y in 0..h as usize {
                pixels.extend_from_slice(&data[y * stride..y * stride + row]);
            }
            let pts = decoded
                .timestamp()
                .or(decoded.pts())
                .ok_or_else(|| format_err(path, "a decoded frame without a timestamp"))?;
            frames.times.push((pts - start) as f64 * time_base);
            frames.images.push(map(Image {
                height: h,
                width: w,
                data: pixels,
            }));
        }
        Ok(())
    };
    for (s, packet) in input.packets() {
        if s.index() != index {
            continue;
        }
        decoder
            .send_packet(&packet)
            .map_err(|e| fail("decoding the video", e))?;
        drain(&mut decoder, &mut frames)?;
    }
    decoder
        .send_eof()
        .map_err(|e| fail("decoding the video's last frames", e))?;
    drain(&mut decoder, &mut frames)?;
    // Presentation order (the decoder emits it already; B-frames or not,
    // sorting keeps `at` correct whatever a muxer did).
    let mut pairs: Vec<(f64, Image)> = frames.times.into_iter().zip(frames.images).collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (times, images) = pairs.into_iter().unzip();
    Ok(Frames { times, images })
}

/// Without the `video` feature, video files are refused by name.
#[cfg(not(feature = "video"))]
pub fn decode(path: &Path, _map: &mut dyn FnMut(Image) -> Image) -> Result<Frames> {
    Err(LeRobotError::Unsupported(format!(
        "{}: this build of expo-lerobot was made without the `video` feature (FFmpeg's \
         libraries); rebuild with it, or write the dataset with \
         LeRobotDataset.create(..., use_videos=False)",
        path.display()
    )))
}

/// FFmpeg's one-time set-up, quiet but for errors.
#[cfg(feature = "video")]
fn init() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Registers nothing on FFmpeg >= 4 and cannot fail there.
        let _ = ffmpeg_next::init();
        ffmpeg_next::util::log::set_level(ffmpeg_next::util::log::Level::Error);
    });
}

/// The codecs this build decodes, for `expo-ft doctor`: (name, found).
pub fn decoders() -> Vec<(&'static str, bool)> {
    #[cfg(feature = "video")]
    {
        init();
        use ffmpeg_next::codec::{decoder, Id};
        [("av1", Id::AV1), ("h264", Id::H264), ("hevc", Id::HEVC)]
            .into_iter()
            .map(|(name, id)| (name, decoder::find(id).is_some()))
            .collect()
    }
    #[cfg(not(feature = "video"))]
    {
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(times: &[f64]) -> Frames {
        Frames {
            times: times.to_vec(),
            images: times
                .iter()
                .map(|&t| Image {
                    height: 1,
                    width: 1,
                    data: vec![(t * 10.0) as u8; 3],
                })
                .collect(),
        }
    }

    #[test]
    fn a_timestamp_finds_its_nearest_frame_within_tolerance_only() {
        let f = frames(&[0.0, 0.1, 0.2, 0.3]);
        assert_eq!(f.at(0.0, 0.05).unwrap().data[0], 0);
        assert_eq!(f.at(0.19, 0.05).unwrap().data[0], 2);
        assert_eq!(f.at(0.21, 0.05).unwrap().data[0], 2);
        assert_eq!(f.at(0.3, 0.05).unwrap().data[0], 3);
        let err = f.at(0.5, 0.05).unwrap_err();
        assert!(err.contains("nearest at 0.3000"), "{err}");
        assert!(f.at(-0.2, 0.05).is_err());
        assert!(Frames::default().at(0.0, 1.0).is_err());
    }
}
