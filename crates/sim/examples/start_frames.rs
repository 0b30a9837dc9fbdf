//! Renders the first frame of cube-pick episodes as one PNG, a row per reset
//! seed: the side camera and the wrist camera side by side, at the task's
//! image size. Shows what the policy sees at the start of given trials, e.g.
//! when choosing a camera framing.
//!
//! `cargo run -p expo-sim --example start_frames -- OUT.png [--insert] [--task TASK.toml] SEED...`
//! (`--insert`: the insert task, `--task` then names an insert config).

use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;

use expo_core::Env;
use expo_sim::{CubePick, CubePickConfig, Insert, InsertConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .ok_or("usage: OUT.png [--task TASK.toml] SEED...")?,
    );
    let mut task: Option<String> = None;
    let mut insert = false;
    let mut seeds = Vec::new();
    while let Some(a) = args.next() {
        if a == "--task" {
            task = Some(args.next().ok_or("--task needs a file")?);
        } else if a == "--insert" {
            insert = true;
        } else {
            seeds.push(a.parse::<u64>().map_err(|e| format!("seed {a:?}: {e}"))?);
        }
    }
    if seeds.is_empty() {
        return Err("give at least one reset seed".into());
    }
    let (size, mut env): (u32, Box<dyn Env>) = if insert {
        let cfg = match &task {
            Some(p) => InsertConfig::from_file(p.as_ref())?,
            None => InsertConfig::default(),
        };
        (cfg.image_size, Box::new(Insert::new(cfg)?))
    } else {
        let cfg = match &task {
            Some(p) => CubePickConfig::from_file(p.as_ref())?,
            None => CubePickConfig::default(),
        };
        (cfg.image_size, Box::new(CubePick::new(cfg)?))
    };
    let size = size as usize;
    let (w, h) = (2 * size, size * seeds.len());
    let mut pixels = vec![0u8; w * h * 3];
    for (row, &seed) in seeds.iter().enumerate() {
        let obs = env.reset(seed)?;
        for (col, name) in ["side", "wrist"].into_iter().enumerate() {
            let img = obs.cameras.get(name).ok_or("the task renders no cameras")?;
            for y in 0..size {
                let src = &img.data[y * size * 3..(y + 1) * size * 3];
                let at = ((row * size + y) * w + col * size) * 3;
                pixels[at..at + size * 3].copy_from_slice(src);
            }
        }
    }
    let mut enc = png::Encoder::new(BufWriter::new(File::create(&out)?), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&pixels)?;
    println!("wrote {} ({} starts)", out.display(), seeds.len());
    Ok(())
}
