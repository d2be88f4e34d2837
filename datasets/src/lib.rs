//! # magservo-datasets
//!
//! Frame sources and sinks: multi-page TIFF stacks ([`tiff_stack`]: writer, reader and the
//! replay [`tiff_stack::TiffStackSource`]), video files and live cameras through OpenCV
//! (feature `opencv`, `video`), and the synthetic off-focus bead image generator with ground
//! truth ([`beads`], on the Lorenz–Mie scattering of [`mie`]).
//!
//! # Conventions
//!
//! Pixel (row 0, col 0) has its centre at (x, y) = (0, 0); x is the column, y the row coordinate.
//! Image generator lengths are in metres at the sample; the optical magnification and the camera
//! pixel pitch convert them to pixels.
//!
//! ```
//! use magservo_datasets::beads::{BeadModel, BeadOptics, Sensor, BeadScene, render};
//! let model = BeadModel::new(&BeadOptics::default()).unwrap();
//! let scene = BeadScene { beads: vec![(32.3, 31.8, 5e-6)] };
//! let mut rng = magservo_datasets::beads::seeded_rng(1);
//! let frame = render(&model, &Sensor::default(), 64, 48, &scene, 0, 0.0, &mut rng);
//! assert_eq!((frame.width, frame.height), (64, 48));
//! ```

pub mod beads;
pub mod folder;
pub mod mie;
pub mod noise;
pub mod sequence;
pub mod tiff_stack;
#[cfg(feature = "opencv")]
pub mod video;

/// Errors of frame I/O and generation.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be opened, read or written. (Not a `#[source]`: the message already
    /// holds the OS error, and a chained source would print it twice.)
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
    /// A TIFF file is malformed or unsupported.
    #[error("{path}: page {page}: {reason}")]
    Tiff {
        path: String,
        page: usize,
        reason: String,
    },
    /// A video file or camera could not be opened or read.
    #[error("{what}: {reason}")]
    Video { what: String, reason: String },
    /// A generator or model parameter is out of range.
    #[error("{0}")]
    Parameter(String),
    /// A frame does not fit the sink (size changed mid-stack).
    #[error("frame {index}: {reason}")]
    Frame { index: u64, reason: String },
}
