//! Multi-page grey-level TIFF stacks: an incremental writer (a crash leaves every page written
//! so far readable: each page's directory is complete when `push` returns) and a reader that
//! doubles as a replay [`FrameSource`].

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use magservo_core::{Frame, FrameSource, SourceError};
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::encoder::{colortype, TiffEncoder};

use crate::DatasetError;

fn io_err(path: &Path, source: std::io::Error) -> DatasetError {
    DatasetError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn tiff_err(path: &Path, page: usize, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Tiff {
        path: path.display().to_string(),
        page,
        reason: e.to_string(),
    }
}

/// Writes frames as pages of one grey TIFF file: 8-bit pages for frames of 8 bits or fewer,
/// 16-bit pages otherwise.
pub struct TiffStackWriter {
    path: PathBuf,
    // Unbuffered on purpose: every page is on disk (in the OS) when `push` returns.
    encoder: TiffEncoder<File>,
    size: Option<(usize, usize)>,
    pages: usize,
}

impl std::fmt::Debug for TiffStackWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStackWriter")
            .field("path", &self.path)
            .field("pages", &self.pages)
            .finish()
    }
}

impl TiffStackWriter {
    /// Create (truncate) `path`.
    pub fn create(path: &Path) -> Result<Self, DatasetError> {
        let file = File::create(path).map_err(|e| io_err(path, e))?;
        let encoder = TiffEncoder::new(file).map_err(|e| tiff_err(path, 0, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            encoder,
            size: None,
            pages: 0,
        })
    }

    /// Append one frame as a page. All pages must have the same size.
    pub fn push(&mut self, frame: &Frame) -> Result<(), DatasetError> {
        let size = (frame.width, frame.height);
        if *self.size.get_or_insert(size) != size {
            return Err(DatasetError::Frame {
                index: frame.index,
                reason: format!(
                    "{}x{} does not match the stack's {:?} in {}",
                    frame.width,
                    frame.height,
                    self.size,
                    self.path.display()
                ),
            });
        }
        let (w, h) = (frame.width as u32, frame.height as u32);
        let written = if frame.bit_depth <= 8 {
            // 8-bit frames as 8-bit pages (values above 255 are clipped).
            let bytes: Vec<u8> = frame.pixels.iter().map(|&p| p.min(255) as u8).collect();
            self.encoder.write_image::<colortype::Gray8>(w, h, &bytes)
        } else {
            self.encoder
                .write_image::<colortype::Gray16>(w, h, &frame.pixels)
        };
        written.map_err(|e| tiff_err(&self.path, self.pages, e))?;
        self.pages += 1;
        Ok(())
    }

    /// Pages written so far.
    pub fn pages(&self) -> usize {
        self.pages
    }
}

/// One page of a stack: its index and its frame, or why it could not be decoded.
pub type Page = (usize, Result<Frame, DatasetError>);

/// Reads a multi-page TIFF page by page: grey (8 or 16 bit as they are), RGB/RGBA (to
/// luminance), 32-bit integer and float pages (scaled per page onto 16 bit).
pub struct TiffStackSource {
    path: PathBuf,
    decoder: Option<Decoder<BufReader<File>>>,
    page: usize,
    frame_period_s: f64,
}

impl std::fmt::Debug for TiffStackSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStackSource")
            .field("path", &self.path)
            .field("page", &self.page)
            .finish()
    }
}

impl TiffStackSource {
    /// Open `path`; frames are stamped `page * frame_period_s`.
    pub fn open(path: &Path, frame_period_s: f64) -> Result<Self, DatasetError> {
        let file = File::open(path).map_err(|e| io_err(path, e))?;
        let decoder = Decoder::new(BufReader::new(file))
            .map_err(|e| tiff_err(path, 0, e))?
            .with_limits(Limits::unlimited());
        Ok(Self {
            path: path.to_path_buf(),
            decoder: Some(decoder),
            page: 0,
            frame_period_s,
        })
    }

    fn read_page(&mut self) -> Result<Option<Frame>, DatasetError> {
        let Some(dec) = self.decoder.as_mut() else {
            return Ok(None);
        };
        let page = self.page;
        let (w, h) = dec
            .dimensions()
            .map_err(|e| tiff_err(&self.path, page, e))?;
        let channels = match dec.colortype().map_err(|e| tiff_err(&self.path, page, e))? {
            tiff::ColorType::Gray(_) => 1,
            tiff::ColorType::GrayA(_) => 2,
            tiff::ColorType::RGB(_) => 3,
            tiff::ColorType::RGBA(_) => 4,
            other => {
                return Err(tiff_err(
                    &self.path,
                    page,
                    format!("colour type {other:?} is not supported (grey, grey+alpha, RGB, RGBA)"),
                ))
            }
        };
        let (values, depth, integer): (Vec<f64>, u8, bool) = match dec
            .read_image()
            .map_err(|e| tiff_err(&self.path, page, e))?
        {
            DecodingResult::U8(v) => (v.into_iter().map(f64::from).collect(), 8, true),
            DecodingResult::U16(v) => (v.into_iter().map(f64::from).collect(), 16, true),
            DecodingResult::U32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::I16(v) => (v.into_iter().map(f64::from).collect(), 16, false),
            DecodingResult::I32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::F32(v) => (v.into_iter().map(f64::from).collect(), 32, false),
            DecodingResult::F64(v) => (v, 64, false),
            _ => {
                return Err(tiff_err(
                    &self.path,
                    page,
                    "sample format not supported (8/16/32-bit integers, 32/64-bit floats)",
                ))
            }
        };
        let n = (w as usize) * (h as usize);
        if values.len() < n * channels {
            return Err(tiff_err(&self.path, page, "truncated page"));
        }
        // Colour to luminance (Rec. 601), alpha dropped.
        let grey: Vec<f64> = (0..n)
            .map(|p| match channels {
                1 | 2 => values[p * channels],
                _ => {
                    let c = &values[p * channels..p * channels + 3];
                    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
                }
            })
            .collect();
        // 8- and 16-bit pages keep their values; wider, signed or float pages are scaled
        // linearly from their own minimum..maximum onto 0..65535 (gain and offset drop out of
        // the tracker's fits).
        let (pixels, depth): (Vec<u16>, u8) = if integer {
            (grey.iter().map(|&v| v.round() as u16).collect(), depth)
        } else {
            let lo = grey
                .iter()
                .cloned()
                .filter(|v| v.is_finite())
                .fold(f64::MAX, f64::min);
            let hi = grey
                .iter()
                .cloned()
                .filter(|v| v.is_finite())
                .fold(f64::MIN, f64::max);
            let span = if hi > lo { hi - lo } else { 1.0 };
            (
                grey.iter()
                    .map(|&v| {
                        if v.is_finite() {
                            ((v - lo) / span * 65535.0).round() as u16
                        } else {
                            0
                        }
                    })
                    .collect(),
                16,
            )
        };
        let frame = Frame::new(
            page as u64,
            page as f64 * self.frame_period_s,
            w as usize,
            h as usize,
            depth,
            pixels,
        )
        .map_err(|e| tiff_err(&self.path, page, e))?;
        self.page += 1;
        if dec.more_images() {
            dec.next_image()
                .map_err(|e| tiff_err(&self.path, page + 1, e))?;
        } else {
            self.decoder = None;
        }
        Ok(Some(frame))
    }

    /// The next page, tolerating a corrupt one: `Ok(Some((page, Err(e))))` reports a page that
    /// could not be decoded and moves past it when the file's page chain allows;
    /// `Ok(None)` at the end; `Err` when the chain itself is broken (nothing further readable).
    pub fn next_page(&mut self) -> Result<Option<Page>, DatasetError> {
        if self.decoder.is_none() {
            return Ok(None);
        }
        let page = self.page;
        match self.read_page() {
            Ok(Some(f)) => Ok(Some((page, Ok(f)))),
            Ok(None) => Ok(None),
            Err(e) => {
                // Skip the broken page if another follows.
                let Some(dec) = self.decoder.as_mut() else {
                    return Ok(Some((page, Err(e))));
                };
                self.page += 1;
                if dec.more_images() {
                    if let Err(e2) = dec.next_image() {
                        self.decoder = None;
                        return Err(tiff_err(&self.path, page + 1, e2));
                    }
                } else {
                    self.decoder = None;
                }
                Ok(Some((page, Err(e))))
            }
        }
    }

    /// Read every page of `path`.
    pub fn read_all(path: &Path) -> Result<Vec<Frame>, DatasetError> {
        let mut src = Self::open(path, 0.0)?;
        let mut frames = Vec::new();
        while let Some(f) = src.read_page()? {
            frames.push(f);
        }
        Ok(frames)
    }
}

impl FrameSource for TiffStackSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        self.read_page().map_err(|e| {
            // The decoder cannot skip a broken page reliably: the stream ends here.
            self.decoder = None;
            SourceError::Failed(e.to_string())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(i: u64, w: usize, h: usize) -> Frame {
        Frame::new(
            i,
            0.0,
            w,
            h,
            16,
            (0..w * h)
                .map(|p| (p as u16).wrapping_mul(7 + i as u16))
                .collect(),
        )
        .unwrap()
    }

    #[test]
    fn round_trip_non_square_pages() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.tif");
        let mut w = TiffStackWriter::create(&path).unwrap();
        for i in 0..3 {
            w.push(&frame(i, 5, 3)).unwrap();
        }
        assert!(w.push(&frame(3, 3, 5)).is_err());
        drop(w);
        let back = TiffStackSource::read_all(&path).unwrap();
        assert_eq!(back.len(), 3);
        for (i, f) in back.iter().enumerate() {
            assert_eq!(f.pixels, frame(i as u64, 5, 3).pixels);
            assert_eq!((f.width, f.height), (5, 3));
        }
    }

    #[test]
    fn pages_written_before_a_crash_stay_readable() {
        // Write two pages and "crash" (leak the writer without finishing): both pages read back.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crash.tif");
        let mut w = TiffStackWriter::create(&path).unwrap();
        w.push(&frame(0, 4, 4)).unwrap();
        w.push(&frame(1, 4, 4)).unwrap();
        std::mem::forget(w);
        let back = TiffStackSource::read_all(&path).unwrap();
        assert_eq!(back.len(), 2);
    }

    #[test]
    fn rgb_and_float_pages_read_as_grey() {
        // Files as other software writes them: RGB 8-bit and 32-bit float grey.
        let dir = tempfile::tempdir().unwrap();
        let rgb = dir.path().join("rgb.tif");
        let mut e = TiffEncoder::new(File::create(&rgb).unwrap()).unwrap();
        let px: Vec<u8> = (0..6).flat_map(|i| [10 * i, 10 * i, 10 * i]).collect();
        e.write_image::<colortype::RGB8>(3, 2, &px).unwrap();
        drop(e);
        let f = &TiffStackSource::read_all(&rgb).unwrap()[0];
        assert_eq!((f.width, f.height, f.bit_depth), (3, 2, 8));
        assert_eq!(f.pixels, vec![0, 10, 20, 30, 40, 50]);
        let fl = dir.path().join("float.tif");
        let mut e = TiffEncoder::new(File::create(&fl).unwrap()).unwrap();
        let px: Vec<f32> = vec![0.5, 1.0, 1.5, 2.5];
        e.write_image::<colortype::Gray32Float>(2, 2, &px).unwrap();
        drop(e);
        let f = &TiffStackSource::read_all(&fl).unwrap()[0];
        assert_eq!(f.bit_depth, 16);
        assert_eq!(f.pixels, vec![0, 16384, 32768, 65535]);
    }

    #[test]
    fn missing_file_names_the_path() {
        let err = TiffStackSource::open(Path::new("/nonexistent/x.tif"), 0.0).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/x.tif"));
    }
}
