//! Line charts as PNG with `plotters`: panels in a grid (two per row),
//! each with its title and legend above the plot area (so the legend never
//! covers a curve), axes with round ticks and labels, and a light grid. The
//! font is embedded (Ubuntu Light, from `epaint_default_fonts`), so no
//! system fonts are needed.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Once;

use expo_core::Image;
use plotters::prelude::*;
use plotters::style::FontStyle;

#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    /// (x, y) points, x ascending.
    pub points: Vec<(f64, f64)>,
    /// Marks every point (for sparse series such as evaluations).
    pub markers: bool,
}

impl Series {
    /// A line through `points`, without markers.
    pub fn line(name: &str, color: [u8; 3], points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            color,
            points,
            markers: false,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Fixed y range; `None` fits the data (with a 5% margin).
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

/// One panel's size in pixels.
pub const PANEL_W: u32 = 560;
pub const PANEL_H: u32 = 360;
/// The strip above each plot area that holds the title and the legend.
const HEADER_H: u32 = 52;
const FONT: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font shipped inside the crate; if
        // registration ever failed, text would not draw and `render` says so.
        let _ = plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

/// Tick labels: `2.5k`, `10k`, `0.2`, `3`.
pub fn fmt_tick(v: f64) -> String {
    if v.abs() >= 1000.0 {
        let k = v / 1000.0;
        if (k - k.round()).abs() < 1e-9 {
            format!("{k:.0}k")
        } else {
            format!("{k:.1}k")
        }
    } else if (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else if (v * 10.0 - (v * 10.0).round()).abs() < 1e-9 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// The x and y ranges that show every point of `panel` (y: the fixed
/// range when given), never empty.
pub fn ranges(panel: &Panel) -> ((f64, f64), (f64, f64)) {
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in panel.series.iter().flat_map(|s| s.points.iter()) {
        if x.is_finite() && y.is_finite() {
            x_lo = x_lo.min(x);
            x_hi = x_hi.max(x);
            y_lo = y_lo.min(y);
            y_hi = y_hi.max(y);
        }
    }
    if x_lo > x_hi {
        (x_lo, x_hi, y_lo, y_hi) = (0.0, 1.0, 0.0, 1.0);
    }
    if x_hi - x_lo < 1e-9 {
        x_hi = x_lo + 1.0;
    }
    match panel.y_range {
        Some(r) => (y_lo, y_hi) = r,
        None => {
            if y_hi - y_lo < 1e-9 {
                (y_lo, y_hi) = (y_lo - 0.5, y_hi + 0.5);
            }
            let pad = 0.05 * (y_hi - y_lo);
            (y_lo, y_hi) = (y_lo - pad, y_hi + pad);
        }
    }
    ((x_lo, x_hi), (y_lo, y_hi))
}

/// Height of one more legend row.
const LEGEND_ROW_H: u32 = 20;

/// The header's height with `rows` legend rows.
fn header_height(rows: usize) -> u32 {
    HEADER_H + LEGEND_ROW_H * rows.saturating_sub(1) as u32
}

/// Where each legend item goes, `(x, row)`, for names `widths` pixels wide,
/// in a header `room` pixels wide: left to right, a new row for an item
/// that would run past the room (an item wider than the room gets a row of
/// its own).
fn legend_places(widths: &[u32], room: u32) -> Vec<(i32, usize)> {
    let mut places = Vec::with_capacity(widths.len());
    let (mut x, mut row) = (14i32, 0usize);
    for &w in widths {
        let item = 28 + w as i32;
        if x > 14 && x + item > room as i32 {
            (x, row) = (14, row + 1);
        }
        places.push((x, row));
        x += item + 22;
    }
    places
}

/// The largest title font size from 20 down to 11 at which `title` is at
/// most `room` pixels wide (by `width(text, size)`); 11 if none is.
fn title_font_size(title: &str, room: u32, width: impl Fn(&str, f64) -> u32) -> f64 {
    (11..=20)
        .rev()
        .map(f64::from)
        .find(|&size| width(title, size) <= room)
        .unwrap_or(11.0)
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| format!("{e:?}");
    // The legend: (swatch, name) items under the title, in as many rows as
    // the panel's width needs (the header grows by a row for each).
    let legend = (FONT, 15).into_font().color(&RGBColor(40, 40, 40));
    let mut widths = Vec::with_capacity(panel.series.len());
    for s in &panel.series {
        widths.push(area.estimate_text_size(&s.name, &legend).map_err(err)?.0);
    }
    let room = area.dim_in_pixel().0.saturating_sub(20);
    let places = legend_places(&widths, room);
    let rows = places.iter().map(|&(_, row)| row + 1).max().unwrap_or(1);
    let (header, body) = area.split_vertically(header_height(rows));
    // A long title shrinks to fit its panel (it would run into the next one).
    let size = title_font_size(&panel.title, room, |text, size| {
        header
            .estimate_text_size(text, &(FONT, size).into_font().color(&BLACK))
            .map(|(w, _)| w)
            .unwrap_or(u32::MAX)
    });
    let title = (FONT, size).into_font().color(&BLACK);
    header
        .draw(&Text::new(panel.title.clone(), (14, 6), title))
        .map_err(err)?;
    for (s, &(x, row)) in panel.series.iter().zip(&places) {
        let color = rgb(s.color);
        let y = 39 + LEGEND_ROW_H as i32 * row as i32;
        header
            .draw(&PathElement::new(
                vec![(x, y), (x + 22, y)],
                color.stroke_width(3),
            ))
            .map_err(err)?;
        if s.markers {
            header
                .draw(&Circle::new((x + 11, y), 3, color.filled()))
                .map_err(err)?;
        }
        header
            .draw(&Text::new(s.name.clone(), (x + 28, y - 8), legend.clone()))
            .map_err(err)?;
    }
    let ((x_lo, x_hi), (y_lo, y_hi)) = ranges(panel);
    let mut chart = ChartBuilder::on(&body)
        .margin_left(8)
        .margin_right(22)
        .margin_bottom(8)
        .x_label_area_size(42)
        .y_label_area_size(62)
        .build_cartesian_2d(x_lo..x_hi, y_lo..y_hi)
        .map_err(err)?;
    let axis_font = (FONT, 14).into_font();
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .x_labels(7)
        .y_labels(6)
        .x_label_formatter(&|v| fmt_tick(*v))
        .y_label_formatter(&|v| fmt_tick(*v))
        .label_style(axis_font.clone())
        .axis_desc_style(axis_font)
        .bold_line_style(RGBColor(215, 215, 215))
        .light_line_style(WHITE)
        .axis_style(RGBColor(60, 60, 60))
        .draw()
        .map_err(err)?;
    for s in &panel.series {
        let color = rgb(s.color);
        let points: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
            .map_err(err)?;
        if s.markers || points.len() == 1 {
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(err)?;
        }
    }
    Ok(())
}

/// Draws the panels in a grid, two per row.
pub fn render(panels: &[Panel]) -> std::io::Result<Image> {
    register_font();
    let n = panels.len().max(1) as u32;
    let cols = n.min(2);
    let rows = n.div_ceil(cols);
    let (w, h) = (PANEL_W * cols, PANEL_H * rows);
    let mut data = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut data, (w, h)).into_drawing_area();
        let areas = root.split_evenly((rows as usize, cols as usize));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel).map_err(|e| {
                std::io::Error::other(format!("drawing panel {:?}: {e}", panel.title))
            })?;
        }
        root.present()
            .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
    }
    Ok(Image {
        height: h,
        width: w,
        data,
    })
}

/// Renders panels and writes a PNG.
pub fn write_png(path: &Path, panels: &[Panel]) -> std::io::Result<()> {
    write_rgb_png(path, &render(panels)?)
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

    /// A short title keeps the full size; a long one shrinks until it fits
    /// (here widths are 10 px per character at size 20, in proportion).
    #[test]
    fn long_titles_shrink_to_fit_their_panel() {
        let width = |t: &str, size: f64| (t.len() as f64 * size / 2.0) as u32;
        assert_eq!(title_font_size("short", 500, width), 20.0);
        let long = "x".repeat(70); // 700 px at 20, 490 at 14
        let size = title_font_size(&long, 500, width);
        assert_eq!(size, 14.0);
        assert!(width(&long, size) <= 500 && width(&long, size + 1.0) > 500);
        assert_eq!(title_font_size(&"x".repeat(500), 500, width), 11.0);
    }

    /// Legend items that fit stay in one row; the one that would run past
    /// the panel starts the next row at the left, and the header grows.
    #[test]
    fn a_legend_too_wide_for_its_panel_wraps_into_rows() {
        // Items take 28 + w, then 22 of gap: 14 + 150 + 22 = 186 for the
        // second, 358 for the third, which at 150 more runs past 500.
        assert_eq!(
            legend_places(&[122, 122, 122, 122], 500),
            vec![(14, 0), (186, 0), (14, 1), (186, 1)]
        );
        assert_eq!(legend_places(&[50, 50], 500), vec![(14, 0), (114, 0)]);
        // An item wider than the room still gets a row of its own.
        assert_eq!(legend_places(&[900, 10], 500), vec![(14, 0), (14, 1)]);
        assert_eq!(header_height(1), HEADER_H);
        assert_eq!(header_height(2), HEADER_H + LEGEND_ROW_H);
    }

    #[test]
    fn tick_labels_keep_their_fraction() {
        assert_eq!(fmt_tick(2500.0), "2.5k");
        assert_eq!(fmt_tick(10_000.0), "10k");
        assert_eq!(fmt_tick(0.2), "0.2");
        assert_eq!(fmt_tick(0.25), "0.25");
        assert_eq!(fmt_tick(3.0), "3");
        assert_eq!(fmt_tick(-1.0), "-1");
    }

    #[test]
    fn ranges_cover_the_data_and_are_never_empty() {
        let panel = |points: Vec<(f64, f64)>, y_range| Panel {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            y_range,
            series: vec![Series::line("s", [0, 0, 0], points)],
        };
        let ((x0, x1), (y0, y1)) = ranges(&panel(vec![(10.0, 0.2), (90.0, 0.6)], None));
        assert_eq!((x0, x1), (10.0, 90.0));
        assert!(y0 < 0.2 && y0 > 0.15 && y1 > 0.6 && y1 < 0.65, "{y0} {y1}");
        assert_eq!(
            ranges(&panel(vec![(5.0, 1.0)], Some((0.0, 1.0)))),
            ((5.0, 6.0), (0.0, 1.0))
        );
        let ((x0, x1), (y0, y1)) = ranges(&panel(vec![], None));
        assert!(x1 > x0 && y1 > y0);
        // A NaN point is left out, not a range of NaN.
        let ((x0, x1), _) = ranges(&panel(vec![(1.0, f64::NAN), (2.0, 1.0), (3.0, 2.0)], None));
        assert_eq!((x0, x1), (2.0, 3.0));
    }

    /// Where a colour appears in an image's rows `y_range` and columns
    /// `x_range`: (min x, max x, min y, max y).
    fn extent(
        img: &Image,
        c: [u8; 3],
        x_range: std::ops::Range<u32>,
        y_range: std::ops::Range<u32>,
    ) -> Option<(u32, u32, u32, u32)> {
        let mut e: Option<(u32, u32, u32, u32)> = None;
        for y in y_range {
            for x in x_range.clone() {
                if img.pixel(y, x) == c {
                    e = Some(match e {
                        None => (x, x, y, y),
                        Some((a, b, p, q)) => (a.min(x), b.max(x), p.min(y), q.max(y)),
                    });
                }
            }
        }
        e
    }

    #[test]
    fn a_rising_series_is_drawn_low_left_and_high_right_with_its_legend_above() {
        let red = [255, 0, 0];
        let blue = [0, 0, 255];
        let panels = vec![
            Panel {
                title: "success".into(),
                x_label: "online steps".into(),
                y_label: "rate".into(),
                y_range: Some((0.0, 1.0)),
                series: vec![Series::line("rising", red, vec![(0.0, 0.0), (100.0, 1.0)])],
            },
            Panel {
                title: "other".into(),
                x_label: "online steps".into(),
                y_label: "q".into(),
                y_range: None,
                series: vec![Series::line(
                    "falling",
                    blue,
                    vec![(0.0, 1.0), (100.0, 0.0)],
                )],
            },
        ];
        let img = render(&panels).unwrap();
        assert_eq!((img.width, img.height), (2 * PANEL_W, PANEL_H));
        // The red line: in the left panel only; its legend swatch in the
        // header strip, the curve below it.
        let all = 0..img.height;
        let (_, x1, _, _) = extent(&img, red, 0..img.width, all.clone()).expect("red drawn");
        assert!(x1 < PANEL_W, "red beyond its panel: {x1}");
        let swatch = extent(&img, red, 0..60, all.clone()).expect("legend swatch");
        assert!(swatch.3 < HEADER_H, "legend below the header: {swatch:?}");
        let (x0, x1, _, _) =
            extent(&img, red, 0..img.width, HEADER_H..img.height).expect("red curve");
        // Rising: near the plot's left edge it is low, near its right edge high.
        let curve = |xs: std::ops::Range<u32>| {
            let mut ys =
                (HEADER_H..img.height).filter(|&y| xs.clone().any(|x| img.pixel(y, x) == red));
            ys.next()
        };
        let left = curve(x0..x0 + 4).expect("left end");
        let right = curve(x1 - 4..x1).expect("right end");
        assert!(
            left > right + 150,
            "not rising: left y {left}, right y {right}"
        );
        let (b0, _, _, _) = extent(&img, blue, 0..img.width, all).expect("blue drawn");
        assert!(b0 >= PANEL_W, "blue outside its panel: {b0}");
        // The title's text was drawn (dark pixels in the header strip).
        let dark = (0..HEADER_H / 2)
            .flat_map(|y| (0..200).map(move |x| (y, x)))
            .filter(|&(y, x)| img.pixel(y, x)[0] < 100)
            .count();
        assert!(dark > 30, "no title text: {dark} dark pixels");
    }
}
