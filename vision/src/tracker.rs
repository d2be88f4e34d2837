//! The per-frame dual-bead tracking stage.

use magservo_core::{BeadObservation, Frame, PositionEstimate};

use crate::drift::DriftCompensator;
use crate::locate::{Localization, Localizer, LocateFailure};
use crate::zlut::ZLut;
use crate::VisionError;

/// A fit's start point (px) and its outcome.
pub type Attempt = ((f64, f64), Result<Localization, LocateFailure>);

/// One frame of a bead followed through a sequence (the servo's [`DualBeadTracker`] and
/// `magservo track`): the fit `tracked` from the previous frame's position `start` is kept when
/// it settled — quality at least `min_quality`, within `settle_px` of its start, and z (with a
/// previous z `last_z`) within two table steps `z_step_m` of it. Otherwise, or without a start,
/// the fit is redone from scratch in the same frame (`fresh`: a bead search or the last
/// position, the bead's own profile, z seeded over the whole table), and the better of the two
/// by quality is returned (a failed fit loses to any other). A big step can converge to a wrong
/// minimum whose quality is still fair; redoing it is what keeps a sequence at the per-frame
/// accuracy.
pub fn keep_or_redo(
    start: Option<(f64, f64)>,
    last_z: Option<f64>,
    z_step_m: f64,
    min_quality: f64,
    settle_px: f64,
    tracked: impl FnOnce(f64, f64) -> Result<Localization, LocateFailure>,
    fresh: impl FnOnce() -> Attempt,
) -> Attempt {
    let tried = start.map(|(x0, y0)| ((x0, y0), tracked(x0, y0)));
    let settled = |((x0, y0), r): &Attempt| {
        let Ok(l) = r else { return false };
        let jump = (l.x_px - x0).hypot(l.y_px - y0);
        let z_ok = match (last_z, l.z_m) {
            (Some(h), Some(z)) => (z - h).abs() <= 2.0 * z_step_m,
            (None, _) => true,
            (Some(_), None) => false,
        };
        l.quality >= min_quality && jump <= settle_px && z_ok
    };
    match tried {
        Some(t) if settled(&t) => t,
        Some(t) => {
            let f = fresh();
            match (&t.1, &f.1) {
                (Ok(a), Ok(b)) if b.quality >= a.quality => f,
                (Ok(_), _) => t,
                (Err(_), _) => f,
            }
        }
        None => fresh(),
    }
}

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
        // A doubtful tracked fit is redone from scratch from the last position: the centre
        // refined on the bead's own profile, z seeded over the whole table, three times the
        // passes ([`keep_or_redo`]).
        let (_, l) = keep_or_redo(
            Some((x0, y0)),
            self.last_z[bead],
            self.localizer.lut().mean_step_m(),
            self.config.min_quality,
            1.0,
            |x, y| {
                self.localizer
                    .locate_tracked(frame, x, y, self.last_z[bead], self.last_fit[bead])
            },
            || {
                let bins = self.localizer.lut().bins();
                let (sx, sy) = crate::locate::locate_xy_own(frame, x0, y0, bins, 3)
                    .map_or((x0, y0), |(x, y, _)| (x, y));
                (
                    (sx, sy),
                    self.scratch.locate_tracked(frame, sx, sy, None, None),
                )
            },
        );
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

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, y: f64, z: Option<f64>, quality: f64) -> Result<Localization, LocateFailure> {
        Ok(Localization {
            x_px: x,
            y_px: y,
            z_m: z,
            quality,
            last_step_px: 0.0,
            fit: None,
        })
    }

    /// [`keep_or_redo`] from (10, 10) with the last z at 0, table step 100 nm, quality 0.9 and a
    /// settle distance of 1 px; `fresh` at (20, 20) with quality `fq`. Returns the start used
    /// and whether `fresh` ran.
    fn decide(
        tracked: Result<Localization, LocateFailure>,
        fq: f64,
        start: Option<(f64, f64)>,
    ) -> ((f64, f64), bool) {
        let ran = std::cell::Cell::new(false);
        let (s, _) = keep_or_redo(
            start,
            Some(0.0),
            100e-9,
            0.9,
            1.0,
            |_, _| tracked,
            || {
                ran.set(true);
                ((20.0, 20.0), at(20.0, 20.0, Some(0.0), fq))
            },
        );
        (s, ran.get())
    }

    #[test]
    fn a_settled_fit_is_kept_and_a_doubtful_one_redone_keeping_the_better() {
        let from = Some((10.0, 10.0));
        // Settled: no redo.
        assert_eq!(
            decide(at(10.5, 10.0, Some(50e-9), 0.95), 0.99, from),
            ((10.0, 10.0), false)
        );
        // Each doubt redoes it; the better quality wins (ties go to the redone fit).
        for doubtful in [
            at(11.5, 10.0, Some(0.0), 0.95),    // jumped more than 1 px
            at(10.0, 10.0, Some(0.0), 0.5),     // below min_quality
            at(10.0, 10.0, Some(300e-9), 0.95), // z moved three table steps
            at(10.0, 10.0, None, 0.95),         // z lost
            Err(LocateFailure::NoFit),
        ] {
            let q = doubtful.as_ref().map_or(f64::NEG_INFINITY, |l| l.quality);
            assert_eq!(decide(doubtful, 0.97, from), ((20.0, 20.0), true), "{q}");
            if q.is_finite() {
                assert_eq!(decide(doubtful, q - 0.01, from), ((10.0, 10.0), true));
                assert_eq!(decide(doubtful, q, from), ((20.0, 20.0), true));
            }
        }
        // A redo of NaN quality never replaces a fit; without a start there is only the redo.
        assert_eq!(
            decide(at(11.5, 10.0, Some(0.0), 0.95), f64::NAN, from).0,
            (10.0, 10.0)
        );
        assert_eq!(
            decide(Err(LocateFailure::NoFit), 0.2, None),
            ((20.0, 20.0), true)
        );
    }
}
