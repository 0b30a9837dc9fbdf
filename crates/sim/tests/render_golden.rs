//! Golden images of both cameras for one hand-placed scene.
//!
//! The PNGs in `tests/golden/` were written by this test itself with
//! `EXPO_UPDATE_GOLDEN=1 cargo test -p expo-sim --test render_golden`
//! (x86_64, the repo's pinned toolchain). Tolerance: float rounding may differ
//! across CPUs and compilers at silhouette edges, so the test allows a mean
//! absolute difference of 1.0 (per channel, 0..255) and at most 1% of pixels
//! off by more than 24; a real change of camera, lighting or geometry moves
//! far more than that.

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;

use expo_core::Image;
use expo_sim::cube_pick::{render_cameras, CubePickState};
use expo_sim::SideCamera;
use rapier3d::glamx::{Quat, Vec3};

fn state() -> CubePickState {
    CubePickState {
        tcp: Vec3::new(0.03, -0.02, 0.05),
        yaw: 0.3,
        opening: 0.07,
        cube_pos: Vec3::new(0.04, -0.01, 0.02),
        cube_rot: Quat::from_rotation_z(0.5),
        cube_half: 0.02,
        stalled: false,
        grasped: false,
    }
}

fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(format!("{name}.png"))
}

fn read_png(path: &PathBuf) -> Image {
    let decoder = png::Decoder::new(std::io::BufReader::new(File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    Image::new(info.height, info.width, buf).unwrap()
}

fn write_png(path: &PathBuf, img: &Image) {
    let w = BufWriter::new(File::create(path).unwrap());
    let mut enc = png::Encoder::new(w, img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&img.data)
        .unwrap();
}

fn check(name: &str, img: &Image) {
    let path = golden_path(name);
    if std::env::var_os("EXPO_UPDATE_GOLDEN").is_some() {
        write_png(&path, img);
        return;
    }
    let golden = read_png(&path);
    assert_eq!((golden.height, golden.width), (img.height, img.width));
    let diffs: Vec<u32> = golden
        .data
        .iter()
        .zip(&img.data)
        .map(|(a, b)| (*a as i32 - *b as i32).unsigned_abs())
        .collect();
    let mean = diffs.iter().sum::<u32>() as f64 / diffs.len() as f64;
    let pixels = (img.height * img.width) as usize;
    let bad = diffs
        .chunks(3)
        .filter(|p| p.iter().any(|&d| d > 24))
        .count();
    assert!(mean <= 1.0, "{name}: mean abs diff {mean:.3} > 1.0");
    assert!(
        bad * 100 <= pixels,
        "{name}: {bad}/{pixels} pixels differ by more than 24"
    );
}

#[test]
fn side_and_wrist_cameras_match_golden_images() {
    let (side, wrist) = render_cameras(&state(), 64, &SideCamera::default());
    check("side", &side);
    check("wrist", &wrist);
    // The two views are different pictures of one scene.
    assert_ne!(side.data, wrist.data);
}

#[test]
fn the_cube_is_red_in_the_wrist_view_centre_when_below_it() {
    // Gripper straight above the cube: the wrist camera looks down at it.
    let mut s = state();
    s.tcp = Vec3::new(s.cube_pos.x, s.cube_pos.y, 0.06);
    let (_, wrist) = render_cameras(&s, 64, &SideCamera::default());
    let reddish = (24..40)
        .flat_map(|y| (24..40).map(move |x| (y, x)))
        .filter(|&(y, x)| {
            let [r, g, b] = wrist.pixel(y, x);
            r > 100 && r > 2 * g && r > 2 * b
        })
        .count();
    assert!(
        reddish > 64,
        "only {reddish} red pixels near the wrist image centre"
    );
}
