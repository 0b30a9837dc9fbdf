//! Camera frames as LeRobot stores `image` features (PNG bytes), and
//! resizing to a task's camera size.

use expo_core::Image;

/// Encodes an RGB image as PNG (lossless, default compression).
pub fn encode_png(image: &Image) -> std::io::Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, image.width, image.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        w.write_image_data(&image.data)
            .map_err(std::io::Error::other)?;
    }
    Ok(out)
}

/// Decodes PNG bytes to RGB (grey, grey + alpha and RGBA are converted;
/// 16-bit samples are cut to their high byte).
pub fn decode_png(bytes: &[u8]) -> Result<Image, String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("not a PNG: {e}"))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG data: {e}"))?;
    let (w, h) = (frame.width, frame.height);
    let px = (w as usize) * (h as usize);
    let data = match frame.color_type {
        png::ColorType::Rgb => buf[..px * 3].to_vec(),
        png::ColorType::Rgba => buf[..px * 4]
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf[..px * 2]
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        png::ColorType::Indexed => return Err("indexed PNG left unexpanded".into()),
    };
    Ok(Image {
        height: h,
        width: w,
        data,
    })
}

/// Resizes by averaging each output pixel's footprint in the source (box
/// filter: no aliasing when shrinking); the identity when the size matches.
pub fn resize(image: &Image, height: u32, width: u32) -> Image {
    if image.height == height && image.width == width {
        return image.clone();
    }
    let (sh, sw) = (image.height as f64, image.width as f64);
    let (dh, dw) = (f64::from(height), f64::from(width));
    let mut data = Vec::with_capacity((height * width * 3) as usize);
    for y in 0..height {
        let (y0, y1) = (f64::from(y) * sh / dh, f64::from(y + 1) * sh / dh);
        for x in 0..width {
            let (x0, x1) = (f64::from(x) * sw / dw, f64::from(x + 1) * sw / dw);
            let mut acc = [0f64; 3];
            let mut total = 0f64;
            let mut sy = y0.floor() as u32;
            while f64::from(sy) < y1 && sy < image.height {
                let wy = (y1.min(f64::from(sy + 1)) - y0.max(f64::from(sy))).max(0.0);
                let mut sx = x0.floor() as u32;
                while f64::from(sx) < x1 && sx < image.width {
                    let wx = (x1.min(f64::from(sx + 1)) - x0.max(f64::from(sx))).max(0.0);
                    let p = image.pixel(sy, sx);
                    for c in 0..3 {
                        acc[c] += wy * wx * f64::from(p[c]);
                    }
                    total += wy * wx;
                    sx += 1;
                }
                sy += 1;
            }
            for a in acc {
                data.push((a / total.max(1e-12)).round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    Image {
        height,
        width,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(h: u32, w: u32) -> Image {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[(x * 255 / (w - 1)) as u8, (y * 7) as u8, 128]);
            }
        }
        Image {
            height: h,
            width: w,
            data,
        }
    }

    #[test]
    fn png_round_trip_is_exact() {
        let img = gradient(6, 10);
        assert_eq!(decode_png(&encode_png(&img).unwrap()).unwrap(), img);
        assert!(decode_png(b"not a png").unwrap_err().contains("not a PNG"));
    }

    #[test]
    fn resize_averages_blocks_and_keeps_a_same_size_image() {
        let img = gradient(4, 4);
        assert_eq!(resize(&img, 4, 4), img);
        let half = resize(&img, 2, 2);
        // The top-left output pixel is the mean of the 2x2 block.
        let mean = |c: usize| {
            let v: u32 = [(0, 0), (0, 1), (1, 0), (1, 1)]
                .iter()
                .map(|&(y, x)| u32::from(img.pixel(y, x)[c]))
                .sum();
            (f64::from(v) / 4.0).round() as u8
        };
        assert_eq!(half.pixel(0, 0), [mean(0), mean(1), mean(2)]);
        let up = resize(&img, 8, 8);
        assert_eq!(up.pixel(0, 0), img.pixel(0, 0));
        assert_eq!(up.pixel(7, 7), img.pixel(3, 3));
    }
}
