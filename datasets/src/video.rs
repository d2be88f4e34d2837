//! Video files and live cameras through OpenCV's `VideoCapture` (feature `opencv`).
//!
//! As a [`FrameSource`], colour frames are converted to grey (`COLOR_BGR2GRAY`); 8-bit and
//! 16-bit grey frames are passed through. [`VideoSource::next_rgb`] gives 8-bit colour frames
//! as RGB-8 images instead (the multi-coil rig's colour tracking), and [`RgbVideoWriter`]
//! writes them (MJPEG, OpenCV's built-in encoder). Frames are stamped `index / fps` (the
//! container's frame rate; a camera that reports none is stamped at 1 frame per second of
//! index: use the runtime's clock for live time). Frames of more than [`MAX_PAGE_PIXELS`] pixels (the TIFF reader's limit) are
//! refused: on opening, from the container's declared size, and per frame.

use magservo_core::{CameraImage, Frame, FrameSource, Pixels, SourceError};
use opencv::core::{Mat, Size, CV_16U, CV_8U, CV_8UC3};
use opencv::prelude::*;
use opencv::{imgproc, videoio};

use crate::tiff_stack::MAX_PAGE_PIXELS;
use crate::DatasetError;

/// Frames from a video file or a camera.
pub struct VideoSource {
    what: String,
    cap: videoio::VideoCapture,
    index: u64,
    fps: f64,
    mat: Mat,
    /// The colour conversion's output (grey, or RGB for [`Self::next_rgb`]).
    converted: Mat,
    /// Largest frame read, pixels.
    max_pixels: u64,
}

impl std::fmt::Debug for VideoSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoSource")
            .field("what", &self.what)
            .field("index", &self.index)
            .finish()
    }
}

fn verr(what: &str, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Video {
        what: what.to_string(),
        reason: e.to_string(),
    }
}

/// `Err` naming the size when a `w`×`h` frame is empty or has more than `max` pixels.
fn check_size(what: &str, frame: &str, w: f64, h: f64, max: u64) -> Result<(), DatasetError> {
    let px = w * h;
    if px.is_finite() && px >= 1.0 && px <= max as f64 {
        return Ok(());
    }
    Err(verr(
        what,
        format!("{frame}: {w}x{h} pixels: frames of 1 to {max} pixels are read"),
    ))
}

/// A continuous copy of `m` when its rows are not contiguous (a view), else `m`.
fn continuous<'a>(m: &'a Mat, copy: &'a mut Mat, what: &str) -> Result<&'a Mat, DatasetError> {
    if m.is_continuous() {
        return Ok(m);
    }
    *copy = m.try_clone().map_err(|e| verr(what, e))?;
    Ok(copy)
}

impl VideoSource {
    fn from_capture(
        what: String,
        cap: videoio::VideoCapture,
        max_pixels: u64,
    ) -> Result<Self, DatasetError> {
        if !cap.is_opened().map_err(|e| verr(&what, e))? {
            return Err(verr(
                &what,
                "OpenCV could not open it (missing file, codec or device)",
            ));
        }
        // The declared size, before a frame is decoded (0 when the backend does not say).
        let w = cap.get(videoio::CAP_PROP_FRAME_WIDTH).unwrap_or(0.0);
        let h = cap.get(videoio::CAP_PROP_FRAME_HEIGHT).unwrap_or(0.0);
        if w > 0.0 && h > 0.0 {
            check_size(&what, "declared frame size", w, h, max_pixels)?;
        }
        let fps = cap.get(videoio::CAP_PROP_FPS).unwrap_or(0.0);
        Ok(Self {
            what,
            cap,
            index: 0,
            fps: if fps.is_finite() && fps > 0.0 {
                fps
            } else {
                1.0
            },
            mat: Mat::default(),
            converted: Mat::default(),
            max_pixels,
        })
    }

    /// Open a video file.
    pub fn open_file(path: &std::path::Path) -> Result<Self, DatasetError> {
        let what = path.display().to_string();
        let cap =
            videoio::VideoCapture::from_file_def(path.as_os_str()).map_err(|e| verr(&what, e))?;
        Self::from_capture(what, cap, MAX_PAGE_PIXELS)
    }

    /// Open camera number `index`.
    pub fn open_camera(index: i32) -> Result<Self, DatasetError> {
        let what = format!("camera {index}");
        let cap = videoio::VideoCapture::new_def(index).map_err(|e| verr(&what, e))?;
        Self::from_capture(what, cap, MAX_PAGE_PIXELS)
    }

    /// Decode the next frame into `self.mat`; false at the end.
    fn grab(&mut self) -> Result<bool, DatasetError> {
        let ok = self
            .cap
            .read(&mut self.mat)
            .map_err(|e| verr(&self.what, e))?;
        Ok(ok && !self.mat.empty())
    }

    /// The next frame as an RGB-8 image (BGR and BGRA frames converted); `None` at the end. A
    /// grey or deeper than 8-bit frame is an error naming the frame: colour tracking needs
    /// colour.
    pub fn next_rgb(&mut self) -> Result<Option<CameraImage>, DatasetError> {
        if !self.grab()? {
            return Ok(None);
        }
        let frame = format!("frame {}", self.index);
        let (ch, depth) = (self.mat.channels(), self.mat.depth());
        let code = match ch {
            3 => imgproc::COLOR_BGR2RGB,
            4 => imgproc::COLOR_BGRA2RGB,
            _ => {
                return Err(verr(
                    &self.what,
                    format!("{frame}: {ch} channel(s); colour tracking needs a colour video"),
                ))
            }
        };
        if depth != CV_8U {
            return Err(verr(
                &self.what,
                format!("{frame}: depth {depth}; colour frames of 8 bits per channel are read"),
            ));
        }
        imgproc::cvt_color_def(&self.mat, &mut self.converted, code)
            .map_err(|e| verr(&self.what, e))?;
        let (w, h) = (
            self.converted.cols() as usize,
            self.converted.rows() as usize,
        );
        check_size(&self.what, &frame, w as f64, h as f64, self.max_pixels)?;
        let mut copy = Mat::default();
        let src = continuous(&self.converted, &mut copy, &self.what)?;
        let bytes = src.data_bytes().map_err(|e| verr(&self.what, e))?.to_vec();
        self.index += 1;
        Ok(Some(CameraImage {
            width: w,
            height: h,
            pixels: Pixels::Rgb8(bytes),
        }))
    }

    fn read(&mut self) -> Result<Option<Frame>, DatasetError> {
        if !self.grab()? {
            return Ok(None);
        }
        let src = if self.mat.channels() == 1 {
            &self.mat
        } else {
            imgproc::cvt_color_def(&self.mat, &mut self.converted, imgproc::COLOR_BGR2GRAY)
                .map_err(|e| verr(&self.what, e))?;
            &self.converted
        };
        let (w, h) = (src.cols() as usize, src.rows() as usize);
        let frame = format!("frame {}", self.index);
        check_size(&self.what, &frame, w as f64, h as f64, self.max_pixels)?;
        let depth = src.depth();
        // A view's rows are not contiguous: copy it into a fresh (continuous) Mat.
        let mut copy = Mat::default();
        let continuous = continuous(src, &mut copy, &self.what)?;
        let bytes = continuous.data_bytes().map_err(|e| verr(&self.what, e))?;
        let (pixels, bits) = match depth {
            d if d == CV_8U => (bytes.iter().map(|&b| b as u16).collect(), 8),
            d if d == CV_16U => (
                bytes
                    .chunks_exact(2)
                    .map(|c| u16::from_ne_bytes([c[0], c[1]]))
                    .collect(),
                16,
            ),
            d => {
                return Err(verr(
                    &self.what,
                    format!("frame {}: unsupported depth {d}", self.index),
                ))
            }
        };
        let frame = Frame::new(self.index, self.index as f64 / self.fps, w, h, bits, pixels)
            .map_err(|e| verr(&self.what, e))?;
        self.index += 1;
        Ok(Some(frame))
    }
}

/// An MJPEG video written frame by frame from RGB-8 images of one size (OpenCV's built-in
/// encoder, so every OpenCV build has it; lossy: flat colour survives to a few levels).
pub struct RgbVideoWriter {
    what: String,
    writer: videoio::VideoWriter,
    size: (usize, usize),
    bgr: Mat,
    frames: u64,
}

impl std::fmt::Debug for RgbVideoWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RgbVideoWriter")
            .field("what", &self.what)
            .field("frames", &self.frames)
            .finish()
    }
}

impl RgbVideoWriter {
    /// Create `path` for `width`×`height` frames at `fps`.
    pub fn create(
        path: &std::path::Path,
        width: usize,
        height: usize,
        fps: f64,
    ) -> Result<Self, DatasetError> {
        let what = path.display().to_string();
        let fourcc =
            videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').map_err(|e| verr(&what, e))?;
        let size = Size::new(width as i32, height as i32);
        let writer = videoio::VideoWriter::new_def(path.as_os_str(), fourcc, fps, size)
            .map_err(|e| verr(&what, e))?;
        if !writer.is_opened().map_err(|e| verr(&what, e))? {
            return Err(verr(&what, "OpenCV could not open it for writing"));
        }
        Ok(Self {
            what,
            writer,
            size: (width, height),
            bgr: Mat::default(),
            frames: 0,
        })
    }

    /// Append one RGB-8 frame of the video's size.
    pub fn push(&mut self, f: &CameraImage) -> Result<(), DatasetError> {
        let (w, h) = self.size;
        let k = self.frames;
        let Pixels::Rgb8(px) = &f.pixels else {
            return Err(verr(&self.what, format!("frame {k}: not an RGB-8 image")));
        };
        if (f.width, f.height) != (w, h) {
            return Err(verr(
                &self.what,
                format!("frame {k}: {}x{}, not {w}x{h}", f.width, f.height),
            ));
        }
        let rgb = Mat::new_rows_cols_with_data(h as i32, 3 * w as i32, px)
            .and_then(|m| m.reshape(3, h as i32).and_then(|m| m.try_clone()))
            .map_err(|e| verr(&self.what, e))?;
        debug_assert_eq!(rgb.typ(), CV_8UC3);
        imgproc::cvt_color_def(&rgb, &mut self.bgr, imgproc::COLOR_RGB2BGR)
            .map_err(|e| verr(&self.what, e))?;
        self.writer
            .write(&self.bgr)
            .map_err(|e| verr(&self.what, e))?;
        self.frames += 1;
        Ok(())
    }

    /// Close the file.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        self.writer.release().map_err(|e| verr(&self.what, e))
    }
}

/// Write `frames` (RGB-8, all of one size) to `path` as an MJPEG video at `fps`.
pub fn write_rgb_video(
    path: &std::path::Path,
    frames: &[CameraImage],
    fps: f64,
) -> Result<(), DatasetError> {
    let Some(first) = frames.first() else {
        return Err(verr(&path.display().to_string(), "no frames to write"));
    };
    let mut w = RgbVideoWriter::create(path, first.width, first.height, fps)?;
    for f in frames {
        w.push(f)?;
    }
    w.finish()
}

impl FrameSource for VideoSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let index = self.index;
        self.read().map_err(|e| SourceError::CorruptFrame {
            index,
            reason: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, Size, CV_8UC3};

    /// A 64x48 MJPEG video at `path` of flat colour frames, one per grey level.
    fn write_mjpeg(path: &std::path::Path, levels: &[f64]) {
        let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').expect("fourcc");
        let mut w =
            videoio::VideoWriter::new_def(path.as_os_str(), fourcc, 25.0, Size::new(64, 48))
                .expect("writer");
        assert!(w.is_opened().expect("is_opened"));
        for &level in levels {
            let m = Mat::new_rows_cols_with_default(48, 64, CV_8UC3, Scalar::all(level))
                .expect("frame");
            w.write(&m).expect("write");
        }
    }

    #[test]
    fn reads_back_a_written_mjpeg_video() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("beads.avi");
        write_mjpeg(&path, &[0.0, 40.0, 80.0, 120.0, 160.0]);
        let mut src = VideoSource::open_file(&path).unwrap();
        let mut n = 0;
        while let Some(f) = src.next_frame().unwrap() {
            assert_eq!((f.width, f.height, f.bit_depth), (64, 48, 8));
            // MJPEG is lossy, but a flat grey frame survives to within a few levels.
            let mean = f.pixels.iter().map(|&p| p as f64).sum::<f64>() / f.pixels.len() as f64;
            assert!((mean - 40.0 * n as f64).abs() < 4.0, "frame {n}: {mean}");
            n += 1;
        }
        assert_eq!(n, 5);
    }

    #[test]
    fn an_rgb_video_round_trips_frame_by_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rgb.avi");
        // Flat frames of three colours (MJPEG keeps flat colour to a few levels).
        let colours = [[200u8, 40, 40], [40, 200, 40], [40, 40, 200]];
        let frames: Vec<CameraImage> = colours
            .iter()
            .map(|c| CameraImage {
                width: 64,
                height: 48,
                pixels: Pixels::Rgb8(c.iter().copied().cycle().take(3 * 64 * 48).collect()),
            })
            .collect();
        write_rgb_video(&path, &frames, 25.0).unwrap();
        let mut src = VideoSource::open_file(&path).unwrap();
        for (k, c) in colours.iter().enumerate() {
            let img = src.next_rgb().unwrap().expect("a frame");
            assert_eq!((img.width, img.height), (64, 48));
            let got = img.rgb(24, 32).unwrap();
            for ch in 0..3 {
                let d = (got[ch] as i32 - c[ch] as i32).abs();
                assert!(d <= 6, "frame {k} channel {ch}: {got:?} against {c:?}");
            }
        }
        assert!(src.next_rgb().unwrap().is_none());
        let err = write_rgb_video(&dir.path().join("none.avi"), &[], 25.0).unwrap_err();
        assert!(err.to_string().contains("no frames"), "{err}");
    }

    #[test]
    fn frames_larger_than_the_limit_are_refused_before_decoding() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.avi");
        write_mjpeg(&path, &[100.0]);
        // The same check as MAX_PAGE_PIXELS, with a limit below this video's 3072 pixels.
        let cap = videoio::VideoCapture::from_file_def(path.as_os_str()).unwrap();
        let err = VideoSource::from_capture("big.avi".into(), cap, 3000)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("big.avi") && err.contains("64x48") && err.contains("3000"),
            "{err}"
        );
        assert!(VideoSource::open_file(&path).is_ok());
    }

    #[test]
    fn missing_file_is_a_clear_error() {
        let err = VideoSource::open_file(std::path::Path::new("/nonexistent/v.avi")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/v.avi"));
    }
}
