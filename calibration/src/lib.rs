//! # magservo-calibration
//!
//! Turning measurements into model parameters. This first version builds z look-up tables from
//! z-stacks ([`zlut_from_zstack`]) and reports their quality, fits a multi-coil rig's field
//! model to a teslameter grid ([`field_fit`]), and calibrates cameras and stereo pairs from
//! chessboard images ([`camera_cal`]; the OpenCV part behind feature `opencv`).
//!
//! # Conventions
//!
//! z in a look-up table is the bead's defocus (height above the focal plane), m; frames of a
//! z-stack come in order of increasing z, `frames_per_step` consecutive frames per z.
//!
//! ```
//! use magservo_datasets::beads::{zstack, BeadModel, BeadOptics, Sensor, seeded_rng};
//! let z: Vec<f64> = (0..11).map(|i| -6e-6 + i as f64 * 100e-9).collect();
//! let model = BeadModel::new(&BeadOptics::default()).unwrap();
//! let frames = zstack(&model, &Sensor::default(), 96, 48.0, 48.0, &z, &mut seeded_rng(1));
//! let (lut, report) = magservo_calibration::zlut_from_zstack(&frames, &z, 1, (48.0, 48.0), 81, 0.5).unwrap();
//! assert!((lut.range_m().1 + 5e-6).abs() < 1e-15);
//! assert!(report.step_consistency_nm < 5.0);
//! ```

pub mod camera_cal;
pub mod field_fit;

use magservo_core::Frame;
use magservo_vision::zlut::ZLut;
use magservo_vision::VisionError;

/// Errors of calibration.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum CalibrationError {
    /// The z-stack and its z values do not fit together.
    #[error("z-stack: {0}")]
    Stack(String),
    /// Building the table failed.
    #[error(transparent)]
    Vision(#[from] VisionError),
    /// A teslameter grid or its field fit is unusable.
    #[error("field calibration: {0}")]
    Field(String),
    /// Camera or stereo calibration: bad board, too few views, OpenCV's error.
    #[error("camera calibration: {0}")]
    Camera(String),
}

/// How good a z look-up table is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZLutReport {
    /// Table range, m.
    pub range_m: (f64, f64),
    /// Number of entries.
    pub entries: usize,
    /// Leave-one-out check: each interior entry's own profile matched against the table without
    /// it, rms error of the interpolated z, nm. Small means the profile changes smoothly and
    /// distinctly with z, so sub-step interpolation is trustworthy.
    pub step_consistency_nm: f64,
}

/// Average `frames_per_step` frames per z (reduces the table's own noise), build the table with
/// `n_bins` radial bins of `bin_px` px around a bead near `centre_px`, and check it.
pub fn zlut_from_zstack(
    frames: &[Frame],
    z_m: &[f64],
    frames_per_step: usize,
    centre_px: (f64, f64),
    n_bins: usize,
    bin_px: f64,
) -> Result<(ZLut, ZLutReport), CalibrationError> {
    if frames_per_step == 0 || frames.len() != z_m.len() * frames_per_step {
        return Err(CalibrationError::Stack(format!(
            "{} frames for {} z steps of {} frames each",
            frames.len(),
            z_m.len(),
            frames_per_step
        )));
    }
    let averaged: Vec<Frame> = frames
        .chunks(frames_per_step)
        .enumerate()
        .map(|(i, chunk)| average(chunk, i as u64))
        .collect::<Result<_, _>>()?;
    let lut = ZLut::from_stack(&averaged, z_m, centre_px.0, centre_px.1, n_bins, bin_px)?;
    // Leave-one-out consistency.
    let mut s2 = 0.0;
    let mut n = 0usize;
    for k in 0..z_m.len() {
        let (zs, ts): (Vec<f64>, Vec<Vec<f64>>) = (0..z_m.len())
            .filter(|&i| i != k)
            .map(|i| (z_m[i], lut.template_bins(i).to_vec()))
            .unzip();
        let Ok(loo) = ZLut::new(zs, ts, bin_px) else {
            break;
        };
        if let Some(z) = loo.match_profile(lut.profile(k)).z_m {
            s2 += (z - z_m[k]).powi(2);
            n += 1;
        }
    }
    let report = ZLutReport {
        range_m: lut.range_m(),
        entries: z_m.len(),
        step_consistency_nm: if n > 0 {
            (s2 / n as f64).sqrt() * 1e9
        } else {
            f64::NAN
        },
    };
    Ok((lut, report))
}

fn average(chunk: &[Frame], index: u64) -> Result<Frame, CalibrationError> {
    let first = &chunk[0];
    let mut acc = vec![0u32; first.pixels.len()];
    for f in chunk {
        if f.pixels.len() != acc.len() {
            return Err(CalibrationError::Stack(format!(
                "frame {} has a different size",
                f.index
            )));
        }
        acc.iter_mut()
            .zip(&f.pixels)
            .for_each(|(a, &p)| *a += p as u32);
    }
    let n = chunk.len() as u32;
    Ok(Frame {
        index,
        timestamp_s: first.timestamp_s,
        width: first.width,
        height: first.height,
        bit_depth: first.bit_depth,
        pixels: acc.into_iter().map(|a| ((a + n / 2) / n) as u16).collect(),
    })
}
