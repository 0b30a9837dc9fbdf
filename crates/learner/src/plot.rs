//! Line charts as PNG, drawn by hand (an 8x8 bitmap font for the labels), so
//! training curves need no plotting stack: success and intervention rate
//! against online steps, like the paper's training plots.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use expo_core::Image;
use font8x8::UnicodeFonts;

#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    /// (x, y) points, x ascending.
    pub points: Vec<(f64, f64)>,
}

#[derive(Clone, Debug)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    /// Fixed y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

const PANEL_W: u32 = 420;
const PANEL_H: u32 = 300;
const MARGIN_L: u32 = 52;
const MARGIN_R: u32 = 14;
const MARGIN_T: u32 = 26;
const MARGIN_B: u32 = 40;
const BG: [u8; 3] = [255, 255, 255];
const AXIS: [u8; 3] = [40, 40, 40];
const GRID: [u8; 3] = [225, 225, 225];

struct Canvas {
    w: u32,
    h: u32,
    data: Vec<u8>,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        Self {
            w,
            h,
            data: BG.repeat((w * h) as usize),
        }
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.w && (y as u32) < self.h {
            let i = ((y as u32 * self.w + x as u32) * 3) as usize;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3], thick: i64) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            for dx in 0..thick {
                for dy in 0..thick {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .unwrap_or(font8x8::BASIC_FONTS.get('?').unwrap_or([0; 8]));
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.put(x + k as i64 * 8 + col, y + row as i64, c);
                    }
                }
            }
        }
    }
}

fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= n as f64)
        .unwrap_or(10.0 * mag);
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    // Multiples of a round step, rounded to the step's precision.
    let digits = (-step.log10().floor()).max(0.0) as i32 + 1;
    let scale = 10f64.powi(digits);
    (first..=last)
        .map(|k| (k as f64 * step * scale).round() / scale)
        .collect()
}

fn fmt_tick(v: f64) -> String {
    if v.abs() >= 1000.0 {
        let k = v / 1000.0;
        if k.fract().abs() < 1e-9 {
            format!("{k:.0}k")
        } else {
            format!("{k:.1}k")
        }
    } else if v.fract().abs() < 1e-9 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

fn draw_panel(canvas: &mut Canvas, ox: u32, panel: &Panel) {
    let pts = panel.series.iter().flat_map(|s| s.points.iter());
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        x_lo = x_lo.min(x);
        x_hi = x_hi.max(x);
        y_lo = y_lo.min(y);
        y_hi = y_hi.max(y);
    }
    if x_lo > x_hi {
        (x_lo, x_hi, y_lo, y_hi) = (0.0, 1.0, 0.0, 1.0);
    }
    if let Some((lo, hi)) = panel.y_range {
        (y_lo, y_hi) = (lo, hi);
    }
    if x_hi - x_lo < 1e-9 {
        x_hi = x_lo + 1.0;
    }
    if y_hi - y_lo < 1e-9 {
        y_hi = y_lo + 1.0;
    }
    let (px0, py0) = ((ox + MARGIN_L) as f64, MARGIN_T as f64);
    let (pw, ph) = (
        (PANEL_W - MARGIN_L - MARGIN_R) as f64,
        (PANEL_H - MARGIN_T - MARGIN_B) as f64,
    );
    let sx = |x: f64| px0 + (x - x_lo) / (x_hi - x_lo) * pw;
    let sy = |y: f64| py0 + ph - (y - y_lo) / (y_hi - y_lo) * ph;
    for t in nice_ticks(y_lo, y_hi, 5) {
        canvas.line((px0, sy(t)), (px0 + pw, sy(t)), GRID, 1);
        let label = fmt_tick(t);
        canvas.text(
            px0 as i64 - 6 - 8 * label.len() as i64,
            sy(t) as i64 - 4,
            &label,
            AXIS,
        );
    }
    for t in nice_ticks(x_lo, x_hi, 5) {
        canvas.line((sx(t), py0), (sx(t), py0 + ph), GRID, 1);
        let label = fmt_tick(t);
        canvas.text(
            sx(t) as i64 - 4 * label.len() as i64,
            (py0 + ph) as i64 + 6,
            &label,
            AXIS,
        );
    }
    canvas.line((px0, py0), (px0, py0 + ph), AXIS, 1);
    canvas.line((px0, py0 + ph), (px0 + pw, py0 + ph), AXIS, 1);
    canvas.text(px0 as i64, 8, &panel.title, AXIS);
    let xl = &panel.x_label;
    canvas.text(
        (px0 + pw / 2.0) as i64 - 4 * xl.len() as i64,
        (PANEL_H - 14) as i64,
        xl,
        AXIS,
    );
    for (k, s) in panel.series.iter().enumerate() {
        for w in s.points.windows(2) {
            canvas.line(
                (sx(w[0].0), sy(w[0].1)),
                (sx(w[1].0), sy(w[1].1)),
                s.color,
                2,
            );
        }
        if let [only] = s.points.as_slice() {
            canvas.line(
                (sx(only.0), sy(only.1)),
                (sx(only.0), sy(only.1)),
                s.color,
                3,
            );
        }
        // Legend, top right.
        let lx = (px0 + pw) as i64 - 8 * s.name.len() as i64 - 24;
        let ly = py0 as i64 + 6 + 12 * k as i64;
        canvas.line(
            (lx as f64, ly as f64 + 3.0),
            (lx as f64 + 14.0, ly as f64 + 3.0),
            s.color,
            2,
        );
        canvas.text(lx + 18, ly, &s.name, AXIS);
    }
}

/// Draws panels side by side into one image.
pub fn render(panels: &[Panel]) -> Image {
    let n = panels.len().max(1) as u32;
    let mut canvas = Canvas::new(PANEL_W * n, PANEL_H);
    for (k, p) in panels.iter().enumerate() {
        draw_panel(&mut canvas, k as u32 * PANEL_W, p);
    }
    Image {
        height: canvas.h,
        width: canvas.w,
        data: canvas.data,
    }
}

/// Renders panels and writes a PNG.
pub fn write_png(path: &Path, panels: &[Panel]) -> std::io::Result<()> {
    write_rgb_png(path, &render(panels))
}

/// Writes an RGB image as an 8-bit PNG.
pub fn write_rgb_png(path: &Path, image: &Image) -> std::io::Result<()> {
    let file = BufWriter::new(File::create(path)?);
    let mut enc = png::Encoder::new(file, image.width, image.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(std::io::Error::other)?;
    w.write_image_data(&image.data)
        .map_err(std::io::Error::other)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_keep_their_fraction() {
        assert_eq!(fmt_tick(2500.0), "2.5k");
        assert_eq!(fmt_tick(10_000.0), "10k");
        assert_eq!(fmt_tick(0.2), "0.2");
        assert_eq!(fmt_tick(3.0), "3");
    }

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        let t = nice_ticks(0.0, 10_000.0, 5);
        assert_eq!(t.first(), Some(&0.0));
        assert_eq!(t.last(), Some(&10_000.0));
    }

    #[test]
    fn a_rising_series_is_drawn_low_left_and_high_right() {
        let panel = Panel {
            title: "success".into(),
            x_label: "online steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![Series {
                name: "s".into(),
                color: [255, 0, 0],
                points: vec![(0.0, 0.0), (100.0, 1.0)],
            }],
        };
        let img = render(&[panel]);
        assert_eq!((img.width, img.height), (PANEL_W, PANEL_H));
        let red = |x: u32, y: u32| img.pixel(y, x) == [255, 0, 0];
        let x_left = MARGIN_L + 2;
        let x_right = PANEL_W - MARGIN_R - 2;
        let bottom = PANEL_H - MARGIN_B;
        // Near the left end the line is near the bottom; near the right end, near the top.
        assert!((bottom - 6..=bottom + 2).any(|y| red(x_left, y)));
        assert!((MARGIN_T - 2..=MARGIN_T + 6).any(|y| red(x_right, y)));
        assert!(!(MARGIN_T - 2..=MARGIN_T + 6).any(|y| red(x_left, y)));
    }
}
