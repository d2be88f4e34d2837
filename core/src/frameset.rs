//! Frames of one or more cameras captured for the same tick (the multi-coil rig's two
//! orthogonal colour cameras, 002 III.A), the [`Capture`] stamp that every tick's input
//! carries, whether one [`Frame`] or a [`FrameSet`], and a twin's [`GroundTruth`] about it.

use crate::{CoreError, Frame};

/// What one tick's input says about itself: which tick it is and when it was exposed.
pub trait Capture {
    /// Frame counter of the source, starting at 0; the runtime's tick.
    fn index(&self) -> u64;
    /// Exposure mid-point on the source's clock, s.
    fn timestamp_s(&self) -> f64;
    /// The servo tick the input was exposed at, `round(timestamp_s / dt_s)` for the tick
    /// `dt_s` (s). Not [`Self::index`] where frames arrive late (the hexapole twin delivers a
    /// frame two ticks after its exposure).
    fn capture_tick(&self, dt_s: f64) -> u64 {
        (self.timestamp_s() / dt_s).round() as u64
    }
}

impl Capture for Frame {
    fn index(&self) -> u64 {
        self.index
    }
    fn timestamp_s(&self) -> f64 {
        self.timestamp_s
    }
}

/// How an image's samples are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// One grey sample per pixel, up to 16 significant bits.
    Mono16,
    /// Red, green, blue, 8 bits each, interleaved.
    Rgb8,
}

/// The samples of one image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    /// `width * height` grey samples.
    Mono16(Vec<u16>),
    /// `3 * width * height` samples, R G B per pixel.
    Rgb8(Vec<u8>),
}

impl Pixels {
    /// The format of these samples.
    pub fn format(&self) -> PixelFormat {
        match self {
            Pixels::Mono16(_) => PixelFormat::Mono16,
            Pixels::Rgb8(_) => PixelFormat::Rgb8,
        }
    }

    fn samples(&self) -> usize {
        match self {
            Pixels::Mono16(p) => p.len(),
            Pixels::Rgb8(p) => p.len(),
        }
    }
}

/// One camera's image within a [`FrameSet`].
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// The samples.
    pub pixels: Pixels,
}

impl CameraImage {
    /// The RGB triple at (row, col) of an RGB-8 image, `None` for a mono image or out of bounds.
    pub fn rgb(&self, row: usize, col: usize) -> Option<[u8; 3]> {
        if row >= self.height || col >= self.width {
            return None;
        }
        match &self.pixels {
            Pixels::Rgb8(p) => {
                let i = 3 * (row * self.width + col);
                Some([p[i], p[i + 1], p[i + 2]])
            }
            Pixels::Mono16(_) => None,
        }
    }
}

/// The images of every camera of a rig for one tick, in the rig's camera order.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    /// Frame counter of the source, starting at 0.
    pub index: u64,
    /// Exposure mid-point on the source's clock, s (the cameras are triggered together).
    pub timestamp_s: f64,
    /// One image per camera.
    pub cameras: Vec<CameraImage>,
}

impl FrameSet {
    /// A validated set: every image's buffer matches its size and format.
    pub fn new(index: u64, timestamp_s: f64, cameras: Vec<CameraImage>) -> Result<Self, CoreError> {
        for c in &cameras {
            let per_pixel = match c.pixels.format() {
                PixelFormat::Mono16 => 1,
                PixelFormat::Rgb8 => 3,
            };
            let expected = c
                .width
                .checked_mul(c.height)
                .and_then(|n| n.checked_mul(per_pixel))
                .unwrap_or(usize::MAX);
            if c.pixels.samples() != expected {
                return Err(CoreError::FrameSize {
                    index,
                    width: c.width,
                    height: c.height,
                    expected,
                    got: c.pixels.samples(),
                });
            }
        }
        Ok(Self {
            index,
            timestamp_s,
            cameras,
        })
    }
}

impl Capture for FrameSet {
    fn index(&self) -> u64 {
        self.index
    }
    fn timestamp_s(&self) -> f64 {
        self.timestamp_s
    }
}

/// What a digital twin knows of the tick an input was captured at and the pipeline only
/// estimates: every body's true position and the stage drift. Recordings and error statistics
/// read it through [`TruthSource`]; a real rig has none.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// The capture tick.
    pub tick: u64,
    /// True position of each body (by [`crate::BodyId`]), m (frame M).
    pub pos_m: Vec<nalgebra::Vector3<f64>>,
    /// Stage drift, m (frame M).
    pub drift_m: nalgebra::Vector3<f64>,
}

/// A source of [`GroundTruth`]: the digital twins.
pub trait TruthSource {
    /// The truth at the tick `input` was captured at, `None` when it is not (yet) known.
    fn ground_truth(&self, input: &dyn Capture) -> Option<GroundTruth>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_set_checks_every_camera_and_reads_rgb() {
        let rgb = CameraImage {
            width: 2,
            height: 1,
            pixels: Pixels::Rgb8(vec![1, 2, 3, 4, 5, 6]),
        };
        let mono = CameraImage {
            width: 2,
            height: 2,
            pixels: Pixels::Mono16(vec![0; 4]),
        };
        let set = FrameSet::new(5, 0.2, vec![rgb.clone(), mono.clone()]).unwrap();
        assert_eq!(set.cameras[0].rgb(0, 1), Some([4, 5, 6]));
        assert_eq!(set.cameras[1].rgb(0, 0), None);
        assert_eq!(Capture::index(&set), 5);
        let short = CameraImage {
            pixels: Pixels::Rgb8(vec![0; 5]),
            ..rgb
        };
        assert!(matches!(
            FrameSet::new(5, 0.2, vec![mono, short]),
            Err(CoreError::FrameSize {
                expected: 6,
                got: 5,
                ..
            })
        ));
    }
}
