//! Images out: PNG files and animated GIFs of stored episodes.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use expo_core::{Episode, Image, Observation, Source};
use expo_learner::train::EvalEvent;
use expo_replay::store::{read_episode_file, EpisodeFile};

#[derive(Args)]
pub struct RenderArgs {
    /// An episode file (`<store>/episodes/NNNNNNNN.ep`).
    pub episode: PathBuf,
    /// Output GIF path.
    #[arg(long, default_value = "episode.gif")]
    pub out: PathBuf,
    /// Also write every frame as a PNG into this directory.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Nearest-neighbour upscaling of each camera image.
    #[arg(long, default_value_t = 3)]
    pub scale: u32,
}

/// Height of the status strip under each frame.
const STRIP: u32 = 6;

pub fn render_episode(args: &RenderArgs) -> Result<()> {
    if !(1..=8).contains(&args.scale) {
        bail!("--scale must be in 1..=8, got {}", args.scale);
    }
    let (meta, steps, final_obs) = match read_episode_file(&args.episode)? {
        EpisodeFile::Complete(Episode {
            meta,
            steps,
            final_observation,
        }) => (meta, steps, Some(final_observation)),
        EpisodeFile::Incomplete { meta, steps, .. } => {
            eprintln!(
                "note: episode {} is incomplete; rendering its {} steps",
                meta.id,
                steps.len()
            );
            (meta, steps, None)
        }
    };
    let success = steps.last().is_some_and(|s| s.success);
    let mut frames = Vec::new();
    for s in &steps {
        frames.push(compose(&s.observation, args.scale, source_color(s.source))?);
    }
    if let Some(obs) = &final_obs {
        let color = if success { SUCCESS } else { FAILURE };
        frames.push(compose(obs, args.scale, color)?);
    }
    if frames.is_empty() {
        bail!("episode {} has no frames to render", meta.id);
    }
    write_gif(&args.out, &frames, 10)?;
    if let Some(dir) = &args.frames {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
        for (i, f) in frames.iter().enumerate() {
            write_png(&dir.join(format!("{i:04}.png")), f)?;
        }
    }
    println!(
        "rendered episode {} ({} steps, {}) to {}",
        meta.id,
        steps.len(),
        if success { "success" } else { "no success" },
        args.out.display()
    );
    Ok(())
}

/// Strip colours of a trial's last frame.
const SUCCESS: [u8; 3] = [40, 200, 80];
const FAILURE: [u8; 3] = [200, 40, 40];

/// Frames of each failed trial in the contact sheet, first to last.
const SHEET_FRAMES: usize = 7;

/// `expo-ft eval --failure-gifs DIR`: keeps the frames of the trial in
/// progress and writes each failed trial to `DIR/trial-NNN.gif` (the
/// evaluation seed's index; both cameras side by side, upscaled 3x, the last
/// frame's strip red), and at the end `DIR/failures.png`, a contact sheet
/// with one row of evenly spaced frames per failed trial.
pub struct FailureGifs {
    dir: PathBuf,
    frames: Vec<Image>,
    /// The same frames at the cameras' own size, for the sheet.
    small: Vec<Image>,
    rows: Vec<Vec<Image>>,
    written: Vec<PathBuf>,
    error: Option<anyhow::Error>,
}

impl FailureGifs {
    pub fn new(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            frames: Vec::new(),
            small: Vec::new(),
            rows: Vec::new(),
            written: Vec::new(),
            error: None,
        })
    }

    /// Takes one evaluation event; the first error stops all drawing and is
    /// returned by [`FailureGifs::finish`].
    pub fn observe(&mut self, event: EvalEvent<'_>) {
        if self.error.is_none() {
            if let Err(e) = self.take(event) {
                self.error = Some(e);
            }
        }
    }

    fn take(&mut self, event: EvalEvent<'_>) -> Result<()> {
        match event {
            EvalEvent::Observation { observation, .. } => {
                let policy = source_color(Source::Policy);
                self.frames.push(compose(observation, 3, policy)?);
                self.small.push(compose(observation, 1, policy)?);
            }
            EvalEvent::End { trial, success, .. } => {
                let mut frames = std::mem::take(&mut self.frames);
                let mut small = std::mem::take(&mut self.small);
                if !success {
                    for last in [frames.last_mut(), small.last_mut()].into_iter().flatten() {
                        paint_strip(last, FAILURE);
                    }
                    let path = self.dir.join(format!("trial-{trial:03}.gif"));
                    write_gif(&path, &frames, 10)?;
                    self.written.push(path);
                    self.rows.push(spread(small, SHEET_FRAMES));
                }
            }
        }
        Ok(())
    }

    /// Each failed trial's GIF and the sheet (where any trial failed), or
    /// the first error met.
    pub fn finish(self) -> Result<(Vec<PathBuf>, Option<PathBuf>)> {
        if let Some(e) = self.error {
            return Err(e);
        }
        if self.rows.is_empty() {
            return Ok((self.written, None));
        }
        let sheet = self.dir.join("failures.png");
        write_png(&sheet, &tile(&self.rows)?)?;
        Ok((self.written, Some(sheet)))
    }
}

/// `k` frames spread evenly over `frames`, the first and the last included
/// (all of them where there are fewer).
fn spread(mut frames: Vec<Image>, k: usize) -> Vec<Image> {
    let n = frames.len();
    if n <= k || k < 2 {
        return frames;
    }
    let picks: Vec<usize> = (0..k).map(|i| i * (n - 1) / (k - 1)).collect();
    let mut out = Vec::with_capacity(k);
    for (i, f) in frames.drain(..).enumerate() {
        if picks.contains(&i) {
            out.push(f);
        }
    }
    out
}

/// Rows of equal-sized frames on a white sheet, 2 pixels apart.
fn tile(rows: &[Vec<Image>]) -> Result<Image> {
    const GAP: u32 = 2;
    let Some(first) = rows.iter().flatten().next() else {
        bail!("no frames to tile");
    };
    let (fw, fh) = (first.width, first.height);
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let (w, h) = (cols * (fw + GAP), rows.len() as u32 * (fh + GAP));
    let mut data = vec![255u8; (w * h * 3) as usize];
    for (r, row) in rows.iter().enumerate() {
        for (c, f) in row.iter().enumerate() {
            if (f.width, f.height) != (fw, fh) {
                bail!("sheet frames must share one size");
            }
            let (x0, y0) = (c as u32 * (fw + GAP), r as u32 * (fh + GAP));
            for y in 0..fh {
                let src = (y * fw * 3) as usize;
                let dst = (((y0 + y) * w + x0) * 3) as usize;
                data[dst..dst + (fw * 3) as usize]
                    .copy_from_slice(&f.data[src..src + (fw * 3) as usize]);
            }
        }
    }
    Ok(Image::new(h, w, data)?)
}

/// Repaints the status strip under a [`compose`]d frame.
fn paint_strip(frame: &mut Image, strip: [u8; 3]) {
    let start = (frame.height.saturating_sub(STRIP) * frame.width * 3) as usize;
    for px in frame.data[start..].chunks_exact_mut(3) {
        px.copy_from_slice(&strip);
    }
}

/// Strip colour: who chose the action shown in the frame.
fn source_color(source: Source) -> [u8; 3] {
    match source {
        Source::Demonstration => [230, 190, 40],
        Source::Policy => [60, 120, 230],
        Source::Human => [240, 120, 30],
    }
}

/// All cameras of an observation side by side (name order), upscaled, with a
/// coloured strip underneath.
pub fn compose(obs: &Observation, scale: u32, strip: [u8; 3]) -> Result<Image> {
    let images: Vec<&Image> = obs.cameras.values().collect();
    let Some(first) = images.first() else {
        bail!("the observation has no camera images to render");
    };
    let (h, w) = (first.height, first.width);
    if images.iter().any(|i| i.height != h || i.width != w) {
        bail!("cameras of different sizes cannot be composed side by side");
    }
    let (cell_w, cell_h) = (w * scale, h * scale);
    let out_w = cell_w * images.len() as u32;
    let out_h = cell_h + STRIP;
    let mut data = vec![0u8; (out_w * out_h * 3) as usize];
    for (k, img) in images.iter().enumerate() {
        for y in 0..cell_h {
            for x in 0..cell_w {
                let p = img.pixel(y / scale, x / scale);
                let i = ((y * out_w + k as u32 * cell_w + x) * 3) as usize;
                data[i..i + 3].copy_from_slice(&p);
            }
        }
    }
    for y in cell_h..out_h {
        for x in 0..out_w {
            let i = ((y * out_w + x) * 3) as usize;
            data[i..i + 3].copy_from_slice(&strip);
        }
    }
    Ok(Image::new(out_h, out_w, data)?)
}

pub fn write_png(path: &Path, image: &Image) -> Result<()> {
    expo_learner::plot::write_rgb_png(path, image)
        .with_context(|| format!("write {}", path.display()))
}

/// Writes frames of equal size as a looping GIF at `fps`.
pub fn write_gif(path: &Path, frames: &[Image], fps: u16) -> Result<()> {
    let Some(first) = frames.first() else {
        bail!("no frames to write to {}", path.display());
    };
    let (w, h) = (
        u16::try_from(first.width).context("frame too wide for GIF")?,
        u16::try_from(first.height).context("frame too tall for GIF")?,
    );
    let file = File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut enc = gif::Encoder::new(BufWriter::new(file), w, h, &[])
        .with_context(|| format!("write {}", path.display()))?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    for f in frames {
        if f.width != first.width || f.height != first.height {
            bail!("GIF frames must share one size");
        }
        let mut frame = gif::Frame::from_rgb_speed(w, h, &f.data, 10);
        frame.delay = 100 / fps.max(1);
        enc.write_frame(&frame)
            .with_context(|| format!("write {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(v: u8) -> Image {
        Image::new(1, 2, vec![v; 6]).unwrap()
    }

    #[test]
    fn spread_keeps_the_first_and_the_last_frame_and_spaces_the_rest() {
        let values = |fs: Vec<Image>| fs.iter().map(|f| f.data[0]).collect::<Vec<u8>>();
        let ten: Vec<Image> = (0..10).map(frame).collect();
        assert_eq!(values(spread(ten, 7)), [0, 1, 3, 4, 6, 7, 9]);
        let three: Vec<Image> = (0..3).map(frame).collect();
        assert_eq!(values(spread(three, 7)), [0, 1, 2]);
    }

    #[test]
    fn tile_places_each_frame_in_its_cell_on_white() {
        let rows = vec![vec![frame(10), frame(20)], vec![frame(30)]];
        let sheet = tile(&rows).unwrap();
        // Cells of 2x1 pixels plus a 2-pixel gap: 8 wide, 6 tall.
        assert_eq!((sheet.width, sheet.height), (8, 6));
        assert_eq!(sheet.pixel(0, 0), [10, 10, 10]);
        assert_eq!(sheet.pixel(0, 1), [10, 10, 10]);
        assert_eq!(sheet.pixel(0, 2), [255, 255, 255]);
        assert_eq!(sheet.pixel(0, 4), [20, 20, 20]);
        assert_eq!(sheet.pixel(3, 0), [30, 30, 30]);
        assert_eq!(sheet.pixel(3, 4), [255, 255, 255]);
        assert!(tile(&[vec![frame(1)], vec![Image::new(2, 2, vec![0; 12]).unwrap()]]).is_err());
    }

    #[test]
    fn a_failed_trial_gets_a_gif_and_a_row_with_a_red_last_strip() {
        let dir = tempfile::tempdir().unwrap();
        let side = Image::new(4, 4, vec![7; 48]).unwrap();
        let obs = Observation {
            cameras: [("side".to_string(), side)].into(),
            proprio: vec![],
        };
        let mut gifs = FailureGifs::new(dir.path()).unwrap();
        for trial in 0..2 {
            for _ in 0..3 {
                gifs.observe(EvalEvent::Observation {
                    trial,
                    observation: &obs,
                });
            }
            gifs.observe(EvalEvent::End {
                trial,
                success: trial == 0,
                best_progress: 0.5,
            });
        }
        // One row, for trial 1: its three frames, the strip red on the last only.
        assert_eq!(gifs.rows.len(), 1);
        let row = &gifs.rows[0];
        assert_eq!(row.len(), 3);
        let strip = |f: &Image| f.pixel(f.height - 1, 0);
        assert_eq!(strip(&row[0]), source_color(Source::Policy));
        assert_eq!(strip(&row[2]), FAILURE);
        let (written, sheet) = gifs.finish().unwrap();
        let names: Vec<_> = written.iter().map(|p| p.file_name().unwrap()).collect();
        assert_eq!(names, ["trial-001.gif"]);
        assert_eq!(sheet, Some(dir.path().join("failures.png")));
        let gif = std::fs::read(dir.path().join("trial-001.gif")).unwrap();
        assert_eq!(&gif[..6], b"GIF89a");
    }
}
