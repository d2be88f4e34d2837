//! The per-frame dual-bead tracking stage.

use magservo_core::{BeadObservation, Frame, PositionEstimate};

use crate::drift::DriftCompensator;
use crate::locate::{Localizer, LocateFailure};
use crate::zlut::ZLut;
use crate::VisionError;

/// Configuration of [`DualBeadTracker`].
#[derive(Debug, Clone)]
pub struct TrackerConfig {
    /// Most registration passes per frame (see [`Localizer::passes`]; a weighted step under
    /// 0.05 px ends the frame).
    pub passes: usize,
    /// A fit whose quality ([`crate::locate::Localization::quality`], the R² of the model) is
    /// below this counts as lost tracking.
    pub min_quality: f64,
    /// Largest plausible jump of a bead between frames, px; a larger one counts as lost.
    pub max_jump_px: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            passes: 3,
            min_quality: 0.9,
            max_jump_px: 4.0,
        }
    }
}

/// What the tracker emits per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackOutput {
    /// Control bead (id 0) and reference bead (id 1) in image coordinates.
    pub observations: [BeadObservation; 2],
    /// Drift-compensated control-bead position, frame M.
    pub position: PositionEstimate,
}

/// Tracks the control bead and the reference bead in each frame, measures both in 3-D and
/// returns the drift-compensated control position (001 II.B–C).
#[derive(Debug, Clone)]
pub struct DualBeadTracker {
    localizer: Localizer,
    /// The same table with three times the passes, for a fit redone from scratch.
    scratch: Localizer,
    config: TrackerConfig,
    compensator: DriftCompensator,
    last_px: [(f64, f64); 2],
    last_z: [Option<f64>; 2],
    last_fit: [Option<(f64, f64)>; 2],
}

impl DualBeadTracker {
    /// A tracker that starts looking at `control_px` and `reference_px` (column, row).
    pub fn new(
        lut: ZLut,
        config: TrackerConfig,
        compensator: DriftCompensator,
        control_px: (f64, f64),
        reference_px: (f64, f64),
    ) -> Self {
        let mut localizer = Localizer::new(lut);
        localizer.passes = config.passes;
        let mut scratch = localizer.clone();
        scratch.passes = 3 * config.passes.max(1);
        Self {
            localizer,
            scratch,
            config,
            compensator,
            last_px: [control_px, reference_px],
            last_z: [None, None],
            last_fit: [None, None],
        }
    }

    fn observe(
        &self,
        frame: &Frame,
        bead: usize,
    ) -> Result<(BeadObservation, Option<(f64, f64)>), VisionError> {
        let (x0, y0) = self.last_px[bead];
        let tracked =
            self.localizer
                .locate_tracked(frame, x0, y0, self.last_z[bead], self.last_fit[bead]);
        // A doubtful tracked fit (failed, below min_quality, more than a pixel from its start
        // or z more than two table steps from the last frame's) is redone from scratch in the
        // same frame: the centre refined on the bead's own profile, z seeded over the whole
        // table, three times the passes. The better fit by quality is kept, then judged.
        let z_step = {
            let z = self.localizer.lut().z_values_m();
            (z[z.len() - 1] - z[0]) / (z.len() - 1) as f64
        };
        let settled = |l: &crate::locate::Localization| {
            let jump = (l.x_px - x0).hypot(l.y_px - y0);
            let z_ok = match (self.last_z[bead], l.z_m) {
                (Some(h), Some(z)) => (z - h).abs() <= 2.0 * z_step,
                (None, _) => true,
                (Some(_), None) => false,
            };
            l.quality >= self.config.min_quality && jump <= 1.0 && z_ok
        };
        let l = match tracked {
            Ok(l) if settled(&l) => Ok(l),
            tracked => {
                let bins = self.localizer.lut().bins();
                let (sx, sy) = crate::locate::locate_xy_own(frame, x0, y0, bins, 3)
                    .map_or((x0, y0), |(x, y, _)| (x, y));
                let fresh = self.scratch.locate_tracked(frame, sx, sy, None, None);
                match (tracked, fresh) {
                    (Ok(t), Ok(f)) => Ok(if f.quality >= t.quality { f } else { t }),
                    (Ok(t), Err(_)) => Ok(t),
                    (Err(_), f) => f,
                }
            }
        };
        let l = l.map_err(|e| match e {
            LocateFailure::Outside => VisionError::RoiOutside {
                frame: frame.index,
                bead,
                x: x0,
                y: y0,
                width: frame.width,
                height: frame.height,
            },
            LocateFailure::NoFit => VisionError::Lost {
                frame: frame.index,
                bead,
                reason: "no registration fit (flat or saturated ROI)".into(),
            },
        })?;
        let jump = ((l.x_px - x0).powi(2) + (l.y_px - y0).powi(2)).sqrt();
        if jump.is_nan() || jump > self.config.max_jump_px {
            return Err(VisionError::Lost {
                frame: frame.index,
                bead,
                reason: format!("jumped {jump:.1} px (limit {} px)", self.config.max_jump_px),
            });
        }
        if l.quality.is_nan() || l.quality < self.config.min_quality {
            return Err(VisionError::Lost {
                frame: frame.index,
                bead,
                reason: format!(
                    "match quality {:.3} below {}",
                    l.quality, self.config.min_quality
                ),
            });
        }
        let Some(z) = l.z_m else {
            let (lo, hi) = self.localizer.lut().usable_range_m();
            return Err(VisionError::Lost {
                frame: frame.index,
                bead,
                reason: format!(
                    "z outside the look-up table's usable range [{:.2}, {:.2}] µm",
                    lo * 1e6,
                    hi * 1e6
                ),
            });
        };
        Ok((
            BeadObservation {
                bead,
                x_px: l.x_px,
                y_px: l.y_px,
                z_m: Some(z),
                quality: l.quality,
            },
            l.fit,
        ))
    }

    /// Track both beads in `frame`. Any failure is an error: the caller must treat it as lost
    /// tracking and stop the coils.
    pub fn process(&mut self, frame: &Frame) -> Result<TrackOutput, VisionError> {
        let (control, fit_c) = self.observe(frame, 0)?;
        let (reference, fit_r) = self.observe(frame, 1)?;
        self.last_fit = [fit_c, fit_r];
        self.last_px = [
            (control.x_px, control.y_px),
            (reference.x_px, reference.y_px),
        ];
        self.last_z = [control.z_m, reference.z_m];
        let pos_m = self
            .compensator
            .compensate(&control, &reference)
            .ok_or(VisionError::Lost {
                frame: frame.index,
                bead: 0,
                reason: "no z".into(),
            })?;
        Ok(TrackOutput {
            observations: [control, reference],
            position: PositionEstimate {
                body: 0,
                tick: frame.index,
                timestamp_s: frame.timestamp_s,
                pos_m,
            },
        })
    }
}
