//! A folder of single-frame images (PNG or TIFF, 8 or 16 bit grey) read in name order, with
//! numbers in names compared as numbers (`f2.png` before `f10.png`).

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use magservo_core::Frame;

use crate::DatasetError;

fn io_err(path: &Path, source: std::io::Error) -> DatasetError {
    DatasetError::Io {
        path: path.display().to_string(),
        error: source,
    }
}

fn bad(path: &Path, reason: impl std::fmt::Display) -> DatasetError {
    DatasetError::Tiff {
        path: path.display().to_string(),
        page: 0,
        reason: reason.to_string(),
    }
}

/// Natural-order key: runs of digits compare as numbers.
fn natural_key(name: &str) -> Vec<(u8, u128, String)> {
    let mut out = Vec::new();
    let mut chars = name.chars().peekable();
    while let Some(&c) = chars.peek() {
        let mut run = String::new();
        let digit = c.is_ascii_digit();
        while let Some(&d) = chars.peek() {
            if d.is_ascii_digit() != digit {
                break;
            }
            run.push(d);
            chars.next();
        }
        if digit {
            out.push((0, run.parse().unwrap_or(u128::MAX), run));
        } else {
            out.push((1, 0, run));
        }
    }
    out
}

/// The image files of `dir` (`.png`, `.tif`, `.tiff`, any case) in natural name order.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| io_err(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "tif" | "tiff"))
                .unwrap_or(false)
        })
        .collect();
    files.sort_by_key(|p| natural_key(&p.file_name().unwrap_or_default().to_string_lossy()));
    Ok(files)
}

/// Read one grey image file (PNG or the first page of a TIFF) as frame `index`.
pub fn read_image(path: &Path, index: u64) -> Result<Frame, DatasetError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    if ext == "png" {
        read_png(path, index)
    } else {
        let mut src = crate::tiff_stack::TiffStackSource::open(path, 0.0)?;
        match src.next_page()? {
            Some((_, Ok(mut f))) => {
                f.index = index;
                Ok(f)
            }
            Some((_, Err(e))) => Err(e),
            None => Err(bad(path, "no image in the file")),
        }
    }
}

/// A decoded PNG: width, height, channels (1–4 after expansion), 16-bit samples, the bytes.
struct Decoded {
    w: usize,
    h: usize,
    channels: usize,
    sixteen: bool,
    buf: Vec<u8>,
}

/// Decode `path` (palette and low bit depths expanded), refusing images over the page limit.
fn decode_png(path: &Path) -> Result<Decoded, DatasetError> {
    let file = File::open(path).map_err(|e| io_err(path, e))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| bad(path, e))?;
    let (w, h) = (reader.info().width, reader.info().height);
    let max = crate::tiff_stack::MAX_PAGE_PIXELS;
    if u64::from(w) * u64::from(h) > max {
        return Err(bad(
            path,
            format!("{w}x{h} pixels: images of at most {max} pixels are read"),
        ));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad(path, "image too large"))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| bad(path, e))?;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(bad(path, "indexed colour after expansion"));
        }
    };
    Ok(Decoded {
        w: info.width as usize,
        h: info.height as usize,
        channels,
        sixteen: info.bit_depth == png::BitDepth::Sixteen,
        buf,
    })
}

fn read_png(path: &Path, index: u64) -> Result<Frame, DatasetError> {
    let Decoded {
        w,
        h,
        channels,
        sixteen,
        buf,
    } = decode_png(path)?;
    let bytes_per = if sixteen { 2 } else { 1 };
    let data = &buf[..w * h * channels * bytes_per];
    let sample = |i: usize| -> f64 {
        if sixteen {
            u16::from_be_bytes([data[2 * i], data[2 * i + 1]]) as f64
        } else {
            data[i] as f64
        }
    };
    // Colour is reduced to luminance (Rec. 601 weights); alpha is ignored.
    let pixels: Vec<u16> = (0..w * h)
        .map(|p| match channels {
            1 | 2 => sample(p * channels) as u16,
            _ => {
                let (r, g, b) = (
                    sample(p * channels),
                    sample(p * channels + 1),
                    sample(p * channels + 2),
                );
                (0.299 * r + 0.587 * g + 0.114 * b).round() as u16
            }
        })
        .collect();
    Frame::new(index, 0.0, w, h, if sixteen { 16 } else { 8 }, pixels).map_err(|e| bad(path, e))
}

/// Write a frame as a grey PNG (8-bit for frames of 8 bits or fewer, 16-bit otherwise).
pub fn write_png(path: &Path, frame: &Frame) -> Result<(), DatasetError> {
    let file = File::create(path).map_err(|e| io_err(path, e))?;
    let mut enc = png::Encoder::new(
        std::io::BufWriter::new(file),
        frame.width as u32,
        frame.height as u32,
    );
    enc.set_color(png::ColorType::Grayscale);
    let data: Vec<u8> = if frame.bit_depth <= 8 {
        enc.set_depth(png::BitDepth::Eight);
        frame.pixels.iter().map(|&p| p.min(255) as u8).collect()
    } else {
        enc.set_depth(png::BitDepth::Sixteen);
        frame.pixels.iter().flat_map(|p| p.to_be_bytes()).collect()
    };
    let mut w = enc.write_header().map_err(|e| bad(path, e))?;
    w.write_image_data(&data).map_err(|e| bad(path, e))
}

/// Write an RGB-8 image as an 8-bit colour PNG (fast compression).
pub fn write_png_rgb(path: &Path, image: &magservo_core::CameraImage) -> Result<(), DatasetError> {
    let magservo_core::Pixels::Rgb8(px) = &image.pixels else {
        return Err(bad(path, "not an RGB image"));
    };
    let file = File::create(path).map_err(|e| io_err(path, e))?;
    let mut enc = png::Encoder::new(
        std::io::BufWriter::new(file),
        image.width as u32,
        image.height as u32,
    );
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    // Noisy camera images hardly compress: the fast coder is ~5x quicker for a few % more.
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| bad(path, e))?;
    w.write_image_data(px).map_err(|e| bad(path, e))?;
    w.finish().map_err(|e| bad(path, e))
}

/// Read a PNG as RGB-8: colour as it is (alpha dropped), grey replicated to three channels,
/// 16-bit samples scaled to 8 bits (the high byte).
pub fn read_png_rgb(path: &Path) -> Result<magservo_core::CameraImage, DatasetError> {
    let Decoded {
        w,
        h,
        channels,
        sixteen,
        buf,
    } = decode_png(path)?;
    let bytes = if sixteen { 2 } else { 1 };
    let sample = |i: usize| buf[i * bytes];
    let mut px = Vec::with_capacity(3 * w * h);
    for p in 0..w * h {
        let base = p * channels;
        if channels < 3 {
            let g = sample(base);
            px.extend([g, g, g]);
        } else {
            px.extend([sample(base), sample(base + 1), sample(base + 2)]);
        }
    }
    Ok(magservo_core::CameraImage {
        width: w,
        height: h,
        pixels: magservo_core::Pixels::Rgb8(px),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_png_round_trips_and_grey_reads_as_three_equal_channels() {
        let dir = tempfile::tempdir().unwrap();
        let px: Vec<u8> = (0..3 * 5 * 4).map(|i| (i * 7 % 256) as u8).collect();
        let img = magservo_core::CameraImage {
            width: 5,
            height: 4,
            pixels: magservo_core::Pixels::Rgb8(px),
        };
        let p = dir.path().join("c.png");
        write_png_rgb(&p, &img).unwrap();
        assert_eq!(read_png_rgb(&p).unwrap(), img);
        let f = Frame::new(0, 0.0, 2, 1, 8, vec![10, 200]).unwrap();
        let g = dir.path().join("g.png");
        write_png(&g, &f).unwrap();
        let back = read_png_rgb(&g).unwrap();
        assert_eq!(
            back.pixels,
            magservo_core::Pixels::Rgb8(vec![10, 10, 10, 200, 200, 200])
        );
    }

    #[test]
    fn natural_order_and_png_round_trip_8_and_16_bit() {
        let dir = tempfile::tempdir().unwrap();
        for (name, depth) in [("f10.png", 16u8), ("f2.png", 8), ("f1.tif", 16)] {
            let px: Vec<u16> = (0..12)
                .map(|i| i * if depth == 8 { 20 } else { 5000 })
                .collect();
            let f = Frame::new(0, 0.0, 4, 3, depth, px).unwrap();
            let p = dir.path().join(name);
            if name.ends_with(".png") {
                write_png(&p, &f).unwrap();
            } else {
                let mut w = crate::tiff_stack::TiffStackWriter::create(&p).unwrap();
                w.push(&f).unwrap();
            }
        }
        std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
        let files = image_files(dir.path()).unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["f1.tif", "f2.png", "f10.png"]);
        let f2 = read_image(&files[1], 1).unwrap();
        assert_eq!((f2.bit_depth, f2.get(2, 3)), (8, 220));
        let f10 = read_image(&files[2], 2).unwrap();
        assert_eq!((f10.bit_depth, f10.get(2, 3)), (16, 55000));
        let e = read_image(&dir.path().join("missing.png"), 0).unwrap_err();
        assert!(e.to_string().contains("missing.png"), "{e}");
    }
}
