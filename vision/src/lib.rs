//! # magservo-vision
//!
//! Bead localisation from camera frames (001 II.B–C):
//! * [`register`]: continuous image registration — sub-pixel x-y of a bead ROI by a
//!   Gauss–Newton fit of the bead's own radial template (no re-sampling of the image), and the
//!   least-squares spline radial profile, in one pass; plus [`register::find_beads`], the fast
//!   coarse locator that finds and re-acquires beads in the full frame;
//! * [`zlut::ZLut`]: a z look-up table of radial profiles built from a z-stack at known z, and
//!   sub-step z by optimal matching on the table's six-point interpolation; out-of-range z is
//!   `None`, never extrapolated;
//! * [`fit3d`]: the tracking path — x, y and z in one Gauss–Newton fit of the table's
//!   continuous 2-D model to the ROI's pixels, its per-pixel sums in [`kernel`] (AVX2 + FMA where
//!   the CPU has them, scalar `f64` otherwise);
//! * [`locate::Localizer`]: the 3-D localisation of one bead that combines them;
//! * [`xy::symmetric_centre`]: mirror-symmetry centre (~0.01 px), the coarse refinement step;
//! * [`drift::DriftCompensator`]: dual-bead drift compensation (001 II.C), control minus
//!   reference;
//! * [`tracker::DualBeadTracker`]: the per-frame stage of the servo pipeline;
//! * [`colour`]: HSV thresholds and the largest 8-connected blob of RGB images, the image
//!   position of a dyed sphere (002 III.A);
//! * [`stereo`]: linear (DLT) triangulation of two views and its reprojection error (002
//!   III.A).
//!
//! # Conventions
//!
//! * Pixel (row 0, col 0) has its centre at (x, y) = (0, 0); x is the column, y the row.
//! * z from a look-up table is the bead's **defocus**: the distance from the bead centre to the
//!   focal plane along the light's direction (see `magservo_datasets::beads`). The difference of
//!   two beads' defocus is their height difference.
//! * Positions out of the tracker are in the measurement frame M, m: x_m along columns, y_m along
//!   rows, z_m along the optical axis.
//!
//! ```
//! use magservo_datasets::beads::{render, seeded_rng, zstack, BeadModel, BeadOptics, BeadScene, Sensor};
//! use magservo_vision::{locate::Localizer, zlut::ZLut};
//! let model = BeadModel::new(&BeadOptics::default()).unwrap();
//! let exact = Sensor { noiseless: true, bit_depth: 16, gain_e_per_dn: 1.0, ..Sensor::default() };
//! let z: Vec<f64> = (0..12).map(|i| -6e-6 + i as f64 * 100e-9).collect();
//! let stack = zstack(&model, &exact, 96, 48.0, 48.0, &z, &mut seeded_rng(0));
//! let lut = ZLut::from_stack(&stack, &z, 48.0, 48.0, 81, 0.5).unwrap();
//! let scene = BeadScene { beads: vec![(48.3, 47.6, -5.43e-6)] };
//! let f = render(&model, &exact, 96, 96, &scene, 0, 0.0, &mut seeded_rng(0));
//! let l = Localizer::new(lut).locate(&f, 48.0, 48.0, None).unwrap();
//! assert!((l.x_px - 48.3).abs() < 1e-3 && (l.y_px - 47.6).abs() < 1e-3);
//! assert!((l.z_m.unwrap() + 5.43e-6).abs() < 1e-9);
//! ```

pub mod colour;
pub mod drift;
pub mod fit3d;
pub mod kernel;
#[cfg(target_arch = "x86_64")]
mod kernel_avx2;
pub mod locate;
pub mod register;
pub mod stereo;
pub mod stereo_track;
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
    /// A colour range, image or search region that colour tracking cannot use.
    #[error("colour tracking: {0}")]
    BadColour(String),
}
