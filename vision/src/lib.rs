//! # magservo-vision
//!
//! Bead localisation from camera frames (first versions; issue 4 deepens each):
//! * [`xy::symmetric_centre`]: sub-pixel x-y of a bead ROI by mirror registration — the ROI's
//!   row and column profiles are registered against their own mirror images, iterated with
//!   bilinear re-sampling until the window is centred on the bead, so no centroid bias remains;
//! * [`zlut::ZLut`]: a z look-up table of normalised radial profiles built from a z-stack at known
//!   z, and sub-step z by least-squares matching with parabolic interpolation; out-of-range z is
//!   reported as `None`, never extrapolated;
//! * [`drift::DriftCompensator`]: dual-bead drift compensation (001 II.C), control minus reference;
//! * [`tracker::DualBeadTracker`]: the per-frame stage that combines them.
//!
//! # Conventions
//!
//! * Pixel (row 0, col 0) has its centre at (x, y) = (0, 0); x is the column, y the row.
//! * z from a look-up table is the bead's **defocus**: its height above the focal plane along the
//!   optical axis z_m, m. The difference of two beads' defocus is their height difference.
//! * Positions out of the tracker are in the measurement frame M, m: x_m along columns, y_m along
//!   rows, z_m along the optical axis.
//!
//! ```
//! use magservo_datasets::beads::{BeadOptics, Sensor, BeadScene, render, seeded_rng};
//! use magservo_vision::xy::symmetric_centre;
//! let scene = BeadScene { beads: vec![(40.3, 37.6, 5e-6)] };
//! let noiseless = Sensor { noiseless: true, ..Sensor::default() };
//! let f = render(&BeadOptics::default(), &noiseless, 80, 76, &scene, 0, 0.0, &mut seeded_rng(0));
//! let (x, y) = symmetric_centre(&f, 40.0, 38.0, 20).unwrap();
//! assert!((x - 40.3).abs() < 0.01 && (y - 37.6).abs() < 0.01);
//! ```

pub mod drift;
pub mod tracker;
pub mod xy;
pub mod zlut;

/// Errors of the vision stages.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum VisionError {
    /// The ROI around a bead leaves the frame.
    #[error(
        "frame {frame}: bead {bead}: ROI at ({x:.1}, {y:.1}) px leaves the {width}x{height} frame"
    )]
    RoiOutside {
        frame: u64,
        bead: usize,
        x: f64,
        y: f64,
        width: usize,
        height: usize,
    },
    /// The bead could not be found or matched (lost tracking).
    #[error("frame {frame}: bead {bead} lost: {reason}")]
    Lost {
        frame: u64,
        bead: usize,
        reason: String,
    },
    /// A look-up table is malformed.
    #[error("z look-up table: {0}")]
    BadLut(String),
}
