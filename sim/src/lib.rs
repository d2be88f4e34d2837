//! # magservo-sim
//!
//! Digital twins. [`hexapole::HexapoleTwin`] is the hexapole rig of papers 000/001: the probe's
//! overdamped Langevin dynamics 001:(13) with Stokes drag and a seeded thermal force, the
//! current-based force model 001:(1), the two-tick measurement delay of 001:(17), and a camera
//! that renders the control and reference beads with `magservo-datasets`' off-focus bead
//! generator, with shot noise and slow stage drift. [`hexapole::TwinCamera`] and
//! [`hexapole::TwinCoils`] expose it behind the `FrameSource` and `CoilDriver` traits, so the
//! pipeline cannot tell it from hardware. [`multicoil`] is the 9-coil rig of paper 002,
//! [`stereo`] its two colour cameras and [`chessboard`] their calibration boards.

pub mod actuator;
pub mod cell;
pub mod chessboard;
pub mod flux_rig;
pub mod hexapole;
pub mod multicoil;
pub mod pacing;
pub mod stereo;
pub mod testing;

pub use hexapole::{
    HexapoleTwin, HexapoleTwinConfig, Pacing, PacingReport, TwinCamera, TwinCoils, TwinHandle,
};

/// Errors of the twins.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SimError {
    /// A parameter is out of its physical range.
    #[error("twin parameter {name} = {value}: {why}")]
    BadParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    /// A step inside a twin experiment failed (allocation, controller set-up, rig building).
    #[error("{what}: {reason}")]
    Failed { what: &'static str, reason: String },
}
