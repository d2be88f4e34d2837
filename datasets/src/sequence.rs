//! Bead trajectories of the synthetic image sequences (`magservo generate beads`): where each
//! bead is in each frame, the ground truth that [`crate::beads::render`] then draws.
//!
//! * [`SequenceKind::Zstack`]: one bead at the frame centre, z = start + i·step (the piezo
//!   z-stack of a z table calibration, 001 II.B).
//! * [`SequenceKind::Track`]: one bead diffusing in 3-D, a Gaussian step per frame.
//! * [`SequenceKind::Dual`]: a diffusing control bead beside a fixed reference bead, both moved
//!   by stage drift (linear in time) and vibration (a sinusoid of 5 nm amplitude and a
//!   7.3-frame period on every axis): the scene that reference-bead drift compensation
//!   (001 II.C) removes.
//! * [`SequenceKind::Scatter`]: one bead at an independent uniform random position in every
//!   frame, a tracker's worst case.
//!
//! Positions are (column px, row px, defocus m), as in [`BeadScene`]. Every start position has
//! a random sub-pixel part, so that no table or test sits on the pixel grid by accident.

use rand::Rng;
use rand_distr::StandardNormal;

use crate::beads::{seeded_rng, BeadScene, ImageRng};

/// Vibration amplitude of the `Dual` scene on every axis, m.
pub const VIBRATION_AMPLITUDE_M: f64 = 5e-9;
/// Vibration period of the `Dual` scene, frames.
pub const VIBRATION_PERIOD_FRAMES: f64 = 7.3;

/// What moves, and how.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SequenceKind {
    /// z = `z_start_m` + i·`z_step_m` in frame i, at the centre.
    Zstack {
        /// Defocus of frame 0, m.
        z_start_m: f64,
        /// Defocus step per frame, m.
        z_step_m: f64,
    },
    /// One bead diffusing from the centre at mean defocus `z_m`.
    Track {
        /// Start defocus, m.
        z_m: f64,
        /// Brownian step per frame, px rms per lateral axis; z gets `step_px` sample pixels.
        step_px: f64,
    },
    /// A control bead diffusing at 65% of the width, a reference bead at 20% and 1 µm lower.
    Dual {
        /// Start defocus of the control bead, m.
        z_m: f64,
        /// Brownian step per frame, px rms per lateral axis; z gets `step_px` sample pixels.
        step_px: f64,
        /// Stage drift per frame (x, y, z), m.
        drift_m_per_frame: [f64; 3],
    },
    /// Uniform within ±`jitter_px` of the centre laterally and over `z_start_m` ..
    /// `z_start_m + z_span_m` in z, independently in every frame.
    Scatter {
        /// Lateral half-range, px.
        jitter_px: f64,
        /// Lowest defocus, m.
        z_start_m: f64,
        /// Defocus range, m.
        z_span_m: f64,
    },
}

/// The bead positions of a sequence, frame after frame (an endless iterator of scenes).
#[derive(Debug, Clone)]
pub struct BeadSequence {
    kind: SequenceKind,
    rng: ImageRng,
    /// Frame centre with its random sub-pixel offset, px.
    centre: (f64, f64),
    /// The moving bead (control bead of `Dual`), px, px, m.
    control: (f64, f64, f64),
    /// The `Dual` reference bead before drift, px, px, m.
    reference: (f64, f64, f64),
    /// Sample pixel, m (converts drift and z steps).
    px_m: f64,
    frame: u64,
}

impl BeadSequence {
    /// A sequence on a `width`×`height` frame with sample pixel `px_m` (m), its positions
    /// drawn from `seed` (the image noise needs its own stream).
    pub fn new(kind: SequenceKind, width: usize, height: usize, px_m: f64, seed: u64) -> Self {
        let mut rng = seeded_rng(seed);
        let mut sub = || rng.random::<f64>() - 0.5;
        let centre = (width as f64 / 2.0 + sub(), height as f64 / 2.0 + sub());
        let z0 = match kind {
            SequenceKind::Track { z_m, .. } | SequenceKind::Dual { z_m, .. } => z_m,
            SequenceKind::Zstack { z_start_m, .. } | SequenceKind::Scatter { z_start_m, .. } => {
                z_start_m
            }
        };
        let reference = (width as f64 * 0.2 + sub(), centre.1 + sub(), z0 - 1e-6);
        let mut control = (centre.0, centre.1, z0);
        if matches!(kind, SequenceKind::Dual { .. }) {
            control.0 = width as f64 * 0.65 + sub();
        }
        Self {
            kind,
            rng,
            centre,
            control,
            reference,
            px_m,
            frame: 0,
        }
    }

    /// The kind of motion.
    pub fn kind(&self) -> SequenceKind {
        self.kind
    }
}

impl Iterator for BeadSequence {
    type Item = BeadScene;

    /// The next frame's beads: one bead, or (control, reference) for `Dual`.
    fn next(&mut self) -> Option<BeadScene> {
        let i = self.frame;
        self.frame += 1;
        let (cx, cy) = self.centre;
        let beads = match self.kind {
            SequenceKind::Zstack {
                z_start_m,
                z_step_m,
            } => vec![(cx, cy, z_start_m + i as f64 * z_step_m)],
            SequenceKind::Scatter {
                jitter_px,
                z_start_m,
                z_span_m,
            } => {
                let mut u = || self.rng.random::<f64>();
                let x = cx + jitter_px * (2.0 * u() - 1.0);
                let y = cy + jitter_px * (2.0 * u() - 1.0);
                vec![(x, y, z_start_m + z_span_m * u())]
            }
            SequenceKind::Track { step_px, .. } | SequenceKind::Dual { step_px, .. } => {
                if i > 0 {
                    let mut g = || -> f64 { self.rng.sample(StandardNormal) };
                    self.control.0 += step_px * g();
                    self.control.1 += step_px * g();
                    self.control.2 += step_px * self.px_m * g();
                }
                match self.kind {
                    SequenceKind::Dual {
                        drift_m_per_frame: d,
                        ..
                    } => {
                        let t = i as f64;
                        let phase = 2.0 * std::f64::consts::PI * t / VIBRATION_PERIOD_FRAMES;
                        let vib = VIBRATION_AMPLITUDE_M * phase.sin();
                        let drift = (
                            (d[0] * t + vib) / self.px_m,
                            (d[1] * t + vib) / self.px_m,
                            d[2] * t + vib,
                        );
                        let shift =
                            |p: (f64, f64, f64)| (p.0 + drift.0, p.1 + drift.1, p.2 + drift.2);
                        vec![shift(self.control), shift(self.reference)]
                    }
                    _ => vec![self.control],
                }
            }
        };
        Some(BeadScene { beads })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PX: f64 = 133e-9;

    #[test]
    fn a_zstack_steps_z_at_a_fixed_sub_pixel_centre() {
        let kind = SequenceKind::Zstack {
            z_start_m: -8e-6,
            z_step_m: 0.1e-6,
        };
        let s: Vec<_> = BeadSequence::new(kind, 128, 96, PX, 3).take(5).collect();
        let (x0, y0, _) = s[0].beads[0];
        assert!((x0 - 64.0).abs() <= 0.5 && (y0 - 48.0).abs() <= 0.5);
        assert!(
            x0 != 64.0 && y0 != 48.0,
            "the centre has a random sub-pixel part"
        );
        for (i, f) in s.iter().enumerate() {
            assert_eq!(f.beads.len(), 1);
            let (x, y, z) = f.beads[0];
            assert_eq!((x, y), (x0, y0));
            assert!((z - (-8e-6 + i as f64 * 0.1e-6)).abs() < 1e-15);
        }
    }

    #[test]
    fn dual_beads_move_together_by_drift_and_vibration_and_the_control_diffuses() {
        let drift = [2e-9, -1e-9, 0.5e-9];
        let kind = SequenceKind::Dual {
            z_m: -5.5e-6,
            step_px: 0.0,
            drift_m_per_frame: drift,
        };
        let s: Vec<_> = BeadSequence::new(kind, 512, 256, PX, 1).take(30).collect();
        let (c0, r0) = (s[0].beads[0], s[0].beads[1]);
        assert!((c0.0 - 0.65 * 512.0).abs() <= 0.5 && (r0.0 - 0.2 * 512.0).abs() <= 0.5);
        assert!((r0.2 - (c0.2 - 1e-6)).abs() < 1e-15, "reference 1 um below");
        for (t, f) in s.iter().enumerate() {
            let t = t as f64;
            let vib = 5e-9 * (2.0 * std::f64::consts::PI * t / 7.3).sin();
            // Without diffusion both beads move by exactly the stage's motion.
            for (b, b0) in f.beads.iter().zip([c0, r0]) {
                assert!(((b.0 - b0.0) * PX - (drift[0] * t + vib)).abs() < 1e-15);
                assert!(((b.1 - b0.1) * PX - (drift[1] * t + vib)).abs() < 1e-15);
                assert!(((b.2 - b0.2) - (drift[2] * t + vib)).abs() < 1e-15);
            }
        }
        // With diffusion the control bead's steps have the requested rms (0.2 px per axis).
        let kind = SequenceKind::Track {
            z_m: -5.5e-6,
            step_px: 0.2,
        };
        let s: Vec<_> = BeadSequence::new(kind, 128, 128, PX, 2)
            .take(4001)
            .collect();
        let dx: Vec<f64> = s
            .windows(2)
            .map(|w| w[1].beads[0].0 - w[0].beads[0].0)
            .collect();
        let rms = (dx.iter().map(|d| d * d).sum::<f64>() / dx.len() as f64).sqrt();
        // 4000 Gaussian steps: the rms is within 5% (about 4.5 sigma of its 1.1% error).
        assert!((rms - 0.2).abs() < 0.01, "rms step {rms} px");
    }

    #[test]
    fn scatter_positions_fill_their_ranges_independently() {
        let kind = SequenceKind::Scatter {
            jitter_px: 4.0,
            z_start_m: -8e-6,
            z_span_m: 6e-6,
        };
        let s: Vec<_> = BeadSequence::new(kind, 128, 128, PX, 5)
            .take(2000)
            .collect();
        let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
        for f in &s {
            let b = f.beads[0];
            for (k, v) in [b.0 - 64.0, b.1 - 64.0, b.2].into_iter().enumerate() {
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
            }
        }
        // 2000 uniform draws reach within 1% of each end of their range (P(miss) ~ 2e-9),
        // and the sub-pixel centre shifts the lateral range by at most 0.5 px.
        for k in 0..2 {
            assert!(lo[k] > -4.5 && lo[k] < -3.4 && hi[k] < 4.5 && hi[k] > 3.4);
        }
        assert!(lo[2] >= -8e-6 && lo[2] < -7.9e-6 && hi[2] <= -2e-6 && hi[2] > -2.1e-6);
    }
}
