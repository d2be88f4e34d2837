//! Video files and live cameras through OpenCV's `VideoCapture` (feature `opencv`).
//!
//! Colour frames are converted to grey (`COLOR_BGR2GRAY`); 8-bit and 16-bit grey frames are
//! passed through. Frames are stamped `index / fps` (the container's frame rate; a camera that
//! reports none is stamped at 1 frame per second of index: use the runtime's clock for live
//! time). Frames of more than [`MAX_PAGE_PIXELS`] pixels (the TIFF reader's limit) are
//! refused: on opening, from the container's declared size, and per frame.

use magservo_core::{Frame, FrameSource, SourceError};
use opencv::core::{Mat, CV_16U, CV_8U};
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
    grey: Mat,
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
            grey: Mat::default(),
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

    fn read(&mut self) -> Result<Option<Frame>, DatasetError> {
        let ok = self
            .cap
            .read(&mut self.mat)
            .map_err(|e| verr(&self.what, e))?;
        if !ok || self.mat.empty() {
            return Ok(None);
        }
        let src = if self.mat.channels() == 1 {
            &self.mat
        } else {
            imgproc::cvt_color_def(&self.mat, &mut self.grey, imgproc::COLOR_BGR2GRAY)
                .map_err(|e| verr(&self.what, e))?;
            &self.grey
        };
        let (w, h) = (src.cols() as usize, src.rows() as usize);
        let frame = format!("frame {}", self.index);
        check_size(&self.what, &frame, w as f64, h as f64, self.max_pixels)?;
        let depth = src.depth();
        // A view's rows are not contiguous: copy it into a fresh (continuous) Mat.
        let copy;
        let continuous = if src.is_continuous() {
            src
        } else {
            copy = src.try_clone().map_err(|e| verr(&self.what, e))?;
            &copy
        };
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
