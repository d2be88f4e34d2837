//! # magservo-core
//!
//! The vocabulary every magservo crate shares, for any number of bodies, coils and cameras: the
//! messages that cross crate boundaries ([`Frame`] and [`FrameSet`] with mono-16 or RGB-8
//! [`Pixels`], [`BeadObservation`], per-body [`PositionEstimate`] and [`ForceRequest`],
//! [`ActuatorCommand`] with its [`ActuatorUnit`], [`FieldSample`]), the [`Capture`] stamp of a
//! tick's input, the injected [`Clock`], and the hardware traits [`FrameSource`],
//! [`CoilDriver`] and [`FieldProbe`] behind which cameras, recordings, coil amplifiers and the
//! digital twins (`magservo-sim`) live.
//!
//! # Conventions
//!
//! * **Units.** SI everywhere (m, s, N, A, T). Field names carry the unit when it is not obvious
//!   from the type (`timestamp_s`, `force_n`); an [`ActuatorCommand`] carries its unit (A, or
//!   Hall-sensor V in flux drive) as a value.
//! * **Frames of reference.** `_m` is the measurement frame M (z along the optical axis, x along
//!   image columns, y along image rows); `_a` is the actuation frame A (pole axes). See
//!   [`frames::MeasurementFromActuation`].
//! * **Pixels.** The centre of pixel (row 0, col 0) is at (x, y) = (0, 0); x is the column
//!   coordinate, y the row coordinate.
//!
//! ```
//! use magservo_core::{ActuatorCommand, ActuatorUnit, Frame};
//! let f = Frame::new(0, 0.0, 4, 2, 12, vec![0; 8]).unwrap();
//! assert_eq!(f.get(1, 3), 0);
//! let c = ActuatorCommand::new(0, vec![0.5, -0.5, 0.0, 0.0, 0.0, 0.0], ActuatorUnit::Amps, 3.0)
//!     .unwrap();
//! assert_eq!(c.len(), 6);
//! ```

pub mod camera;
pub mod clock;
pub mod command;
pub mod frames;
pub mod frameset;

pub use clock::{Clock, ManualClock};
pub use command::{ActuatorCommand, ActuatorUnit, BodyId, ForceRequest};
pub use frameset::{CameraImage, Capture, FrameSet, GroundTruth, PixelFormat, Pixels, TruthSource};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Errors of the shared vocabulary: malformed messages.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum CoreError {
    /// A frame's pixel buffer does not match its declared size.
    #[error("frame {index}: {width}x{height} needs {expected} pixels, got {got}")]
    FrameSize {
        index: u64,
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    /// Bit depth outside 1..=16.
    #[error("frame {index}: bit depth {bit_depth} is outside 1..=16")]
    BitDepth { index: u64, bit_depth: u8 },
    /// A coil's command value is NaN or infinite.
    #[error("tick {tick}: coil {coil} {} is not finite ({value})", unit.quantity())]
    NonFinite {
        tick: u64,
        coil: usize,
        value: f64,
        unit: ActuatorUnit,
    },
    /// A coil's command value exceeds the rig's limit.
    #[error("tick {tick}: coil {coil} {} {value} {unit} exceeds the limit {limit} {unit}", unit.quantity())]
    OverLimit {
        tick: u64,
        coil: usize,
        value: f64,
        limit: f64,
        unit: ActuatorUnit,
    },
}

/// One grey-level camera frame (8- to 16-bit samples stored as `u16`), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Frame counter of the source, starting at 0.
    pub index: u64,
    /// Exposure mid-point on the source's clock, s.
    pub timestamp_s: f64,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Significant bits per sample (8 for an 8-bit camera, 12 or 16 for scientific CMOS).
    pub bit_depth: u8,
    /// `height * width` samples, row-major.
    pub pixels: Vec<u16>,
}

impl Frame {
    /// A validated frame.
    pub fn new(
        index: u64,
        timestamp_s: f64,
        width: usize,
        height: usize,
        bit_depth: u8,
        pixels: Vec<u16>,
    ) -> Result<Self, CoreError> {
        let expected = width * height;
        if pixels.len() != expected {
            return Err(CoreError::FrameSize {
                index,
                width,
                height,
                expected,
                got: pixels.len(),
            });
        }
        if bit_depth == 0 || bit_depth > 16 {
            return Err(CoreError::BitDepth { index, bit_depth });
        }
        Ok(Self {
            index,
            timestamp_s,
            width,
            height,
            bit_depth,
            pixels,
        })
    }

    /// Sample at (row, col). Panics when out of bounds, like slice indexing.
    #[inline]
    pub fn get(&self, row: usize, col: usize) -> u16 {
        self.pixels[row * self.width + col]
    }

    /// Largest representable sample value for this bit depth.
    pub fn max_value(&self) -> u16 {
        ((1u32 << self.bit_depth) - 1) as u16
    }
}

/// Identifies a tracked bead within a frame: 0 is the control bead, 1 the reference bead by
/// convention of the hexapole pipeline; other pipelines may number beads as they like.
pub type BeadId = usize;

/// What the tracker says about one bead in one frame (image coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BeadObservation {
    /// Which bead.
    pub bead: BeadId,
    /// Column coordinate of the bead centre, px (pixel-centre convention in the crate docs).
    pub x_px: f64,
    /// Row coordinate of the bead centre, px.
    pub y_px: f64,
    /// Axial position of the bead relative to the focal plane from the z look-up table, m;
    /// `None` when no table is loaded or the bead is outside the table's range.
    pub z_m: Option<f64>,
    /// Match quality in [0, 1] (1: the image equals the model); below the tracker's threshold
    /// the bead counts as lost.
    pub quality: f64,
}

/// A 3-D position estimate of one body in the measurement frame M, after drift compensation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionEstimate {
    /// Which body.
    pub body: BodyId,
    /// Tick (frame index) the position was measured at.
    pub tick: u64,
    /// Time stamp of the frame it came from, s.
    pub timestamp_s: f64,
    /// Position in the measurement frame, m.
    pub pos_m: Vector3<f64>,
}

/// One teslameter reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldSample {
    /// Probe position in the rig frame, m.
    pub pos_m: Vector3<f64>,
    /// Measured flux density, T.
    pub field_t: Vector3<f64>,
}

/// Why a frame source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// One frame is unreadable; later frames may be fine.
    #[error("frame {index}: {reason}")]
    CorruptFrame { index: u64, reason: String },
    /// The source is gone (camera unplugged, file truncated, simulated failure).
    #[error("frame source failed: {0}")]
    Failed(String),
}

/// Anything that delivers camera frames: a live camera, a recording, or a digital twin.
pub trait FrameSource {
    /// The next frame, `Ok(None)` at the end of a finite sequence.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
}

impl<T: FrameSource + ?Sized> FrameSource for Box<T> {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        (**self).next_frame()
    }
}

/// Why a coil driver refused a command.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// The command has the wrong number of values for this rig.
    #[error("command for {got} coils sent to a driver of {expected} coils")]
    CoilCount { expected: usize, got: usize },
    /// The command's unit is not the one this driver takes.
    #[error("command in {got} sent to a driver that takes {expected}")]
    Unit {
        expected: ActuatorUnit,
        got: ActuatorUnit,
    },
    /// The command is invalid (NaN, over limit).
    #[error(transparent)]
    Invalid(#[from] CoreError),
    /// The hardware (or the twin) failed.
    #[error("coil driver failed: {0}")]
    Failed(String),
}

/// Anything that drives coils: an amplifier bank, a flux controller or a digital twin.
pub trait CoilDriver {
    /// Number of coils.
    fn n_coils(&self) -> usize;
    /// The unit of the commands it takes (A for current amplifiers, V of desired Hall voltage
    /// for a flux controller).
    fn unit(&self) -> ActuatorUnit;
    /// Apply a command from now until the next one. An invalid command (wrong length, wrong
    /// unit, NaN, over limit) must leave the coils at zero, never at the invalid value.
    fn apply(&mut self, command: &ActuatorCommand) -> Result<(), DriverError>;
    /// Put every coil at zero current. Must not fail.
    fn safe_stop(&mut self);
}

/// A field probe (teslameter) that measures the flux density at a position.
pub trait FieldProbe {
    /// Measure the field at `pos_m` (m, rig frame).
    fn measure(&mut self, pos_m: Vector3<f64>) -> Result<FieldSample, DriverError>;
}

/// Physical constants used across crates.
pub mod constants {
    /// Boltzmann constant, J/K (exact, SI 2019).
    pub const BOLTZMANN_J_PER_K: f64 = 1.380_649e-23;
    /// Vacuum permeability, H/m (CODATA 2018).
    pub const MU0_H_PER_M: f64 = 1.256_637_062_12e-6;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_validates_size_and_depth() {
        assert!(matches!(
            Frame::new(3, 0.0, 4, 3, 8, vec![0; 11]),
            Err(CoreError::FrameSize { index: 3, .. })
        ));
        assert!(matches!(
            Frame::new(3, 0.0, 4, 3, 17, vec![0; 12]),
            Err(CoreError::BitDepth { .. })
        ));
        let f = Frame::new(0, 0.0, 3, 2, 8, (0..6).collect()).unwrap();
        // Non-square image: row-major indexing.
        assert_eq!(f.get(1, 0), 3);
        assert_eq!(f.get(0, 2), 2);
        assert_eq!(f.max_value(), 255);
    }

    #[test]
    fn actuator_command_rejects_nan_and_over_limit_and_names_its_unit() {
        let amps = ActuatorUnit::Amps;
        assert!(matches!(
            ActuatorCommand::new(7, vec![0.0, f64::NAN], amps, 3.0),
            Err(CoreError::NonFinite {
                tick: 7,
                coil: 1,
                ..
            })
        ));
        let over = ActuatorCommand::new(7, vec![3.5], ActuatorUnit::HallVolts, 3.0).unwrap_err();
        assert!(matches!(over, CoreError::OverLimit { coil: 0, .. }));
        assert_eq!(
            over.to_string(),
            "tick 7: coil 0 Hall voltage 3.5 V exceeds the limit 3 V"
        );
        assert!(ActuatorCommand::new(7, vec![3.0, -3.0], amps, 3.0).is_ok());
        let zero = ActuatorCommand::zero(1, 9, amps);
        assert!(zero.is_zero() && zero.len() == 9);
    }
}
