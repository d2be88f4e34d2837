//! The contact sequence of an indentation experiment (000 IV.D) around the interaction-force
//! controller ([`crate::indent::IndentController`]): approach, contact, indentation cycles,
//! release, as a state machine that gives the z force of each tick; and the statistics of a
//! run over its indentation cycles ([`IndentStats`]).

use crate::indent::follow_at_cycle;

/// The contact sequence of 000 IV.D along −z (frame M): approach at the contact force until
/// the controller detects contact, hold it, then `f_Id = f_c + A (1 − cos ωt)` (000's
/// `10 pN (1 + cos ωt)` shifted by half a period so that it starts at the contact force and the
/// probe stays on the surface), then release (f_Id = 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndentSchedule {
    /// Contact force f_c, N.
    pub contact_force_n: f64,
    /// Amplitude A, N (000 IV.D: 10 pN).
    pub amplitude_n: f64,
    /// Frequency ω/2π, Hz.
    pub freq_hz: f64,
    /// Ticks at the contact force after contact is detected.
    pub contact_ticks: u64,
    /// Ticks of indentation (whole cycles).
    pub indent_ticks: u64,
    /// Ticks of release.
    pub release_ticks: u64,
    /// Ticks allowed for the approach before the run gives up.
    pub approach_limit_ticks: u64,
    /// Servo tick, s.
    pub dt_s: f64,
}

/// Where the contact sequence is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum IndentPhase {
    /// Moving down at the contact force.
    Approach,
    /// Resting on the surface at the contact force.
    Contact,
    /// The indentation cycles.
    Indent,
    /// f_Id = 0.
    Release,
    /// The schedule is over (f_Id = 0).
    Done,
}

/// One tick of the interaction-force controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndentRecord {
    /// Phase of the sequence.
    pub phase: IndentPhase,
    /// Phase angle θ = ωt of the indentation cycle, rad (0 outside it).
    pub theta_rad: f64,
    /// The controller's tick.
    pub step: crate::indent::IndentTick,
}

/// The interaction-force controller on the z axis with its schedule.
#[derive(Debug, Clone)]
pub struct IndentStage {
    /// The controller (000 IV.A–B), in the indentation coordinate q = −z.
    pub controller: crate::indent::IndentController,
    /// The contact sequence.
    pub schedule: IndentSchedule,
    phase: IndentPhase,
    phase_start: u64,
    /// The last tick's record.
    pub last: Option<IndentRecord>,
}

impl IndentStage {
    /// A stage at the start of its approach.
    pub fn new(controller: crate::indent::IndentController, schedule: IndentSchedule) -> Self {
        Self {
            controller,
            schedule,
            phase: IndentPhase::Approach,
            phase_start: 0,
            last: None,
        }
    }

    /// The phase now.
    pub fn phase(&self) -> IndentPhase {
        self.phase
    }

    /// The z force (frame M) for tick `tick` from the measured z, N.
    pub fn force_z(&mut self, tick: u64, z_measured_m: f64) -> Result<f64, String> {
        let s = self.schedule;
        let elapsed = tick.saturating_sub(self.phase_start);
        let next = match self.phase {
            IndentPhase::Approach if self.controller.in_contact() => Some(IndentPhase::Contact),
            IndentPhase::Approach if elapsed >= s.approach_limit_ticks => {
                return Err(format!(
                    "no contact after {:.2} s of approach at {} pN",
                    elapsed as f64 * s.dt_s,
                    s.contact_force_n * 1e12
                ))
            }
            IndentPhase::Contact if elapsed >= s.contact_ticks => Some(IndentPhase::Indent),
            IndentPhase::Indent if elapsed >= s.indent_ticks => Some(IndentPhase::Release),
            IndentPhase::Release if elapsed >= s.release_ticks => Some(IndentPhase::Done),
            _ => None,
        };
        if let Some(p) = next {
            self.phase = p;
            self.phase_start = tick;
        }
        let t = tick.saturating_sub(self.phase_start) as f64 * s.dt_s;
        let theta = 2.0 * std::f64::consts::PI * s.freq_hz * t;
        let (f_id, theta) = match self.phase {
            IndentPhase::Approach | IndentPhase::Contact => (s.contact_force_n, 0.0),
            IndentPhase::Indent => (
                s.contact_force_n + s.amplitude_n * (1.0 - theta.cos()),
                theta,
            ),
            IndentPhase::Release | IndentPhase::Done => (0.0, 0.0),
        };
        let step = self
            .controller
            .step(-z_measured_m, f_id)
            .map_err(|e| e.to_string())?;
        self.last = Some(IndentRecord {
            phase: self.phase,
            theta_rad: theta,
            step,
        });
        Ok(-step.f_d_n)
    }
}

/// The surface's truth at one tick (a twin's cell, or a reference sensor), for the statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceTruth {
    /// Deformation, m.
    pub deformation_m: f64,
    /// Elastic force on the probe (+z), N: 000:(22)'s `f_E`.
    pub elastic_force_n: f64,
    /// The surface's whole force on the probe (elastic plus damping), N.
    pub interaction_force_n: f64,
    /// The indentation gain 000:(25), m/N.
    pub indentation_gain_m_per_n: f64,
}

/// One tick of an indentation run.
#[derive(Debug, Clone, Copy)]
pub struct IndentSample {
    /// Tick.
    pub tick: u64,
    /// The controller's record.
    pub rec: IndentRecord,
    /// Magnetic force applied along q = −z over the tick, N.
    pub applied_force_n: f64,
    /// The surface's truth, if known.
    pub surface: Option<SurfaceTruth>,
}

/// The statistics of one frequency's run, over its indentation cycles.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct IndentStats {
    /// Indentation frequency, Hz.
    pub freq_hz: f64,
    /// Whole cycles run.
    pub cycles: u64,
    /// Ticks in the statistics.
    pub samples: u64,
    /// Whether the run went through its whole schedule without a fault.
    pub completed: bool,
    /// Mean of the magnetic force applied minus the desired force, pN.
    pub force_error_mean_pn: f64,
    /// Standard deviation of the same, pN.
    pub force_error_std_pn: f64,
    /// Mean of the surface's force on the probe minus the desired force, pN.
    pub interaction_error_mean_pn: f64,
    /// Standard deviation of the same, pN.
    pub interaction_error_std_pn: f64,
    /// Largest deformation of the cell, nm.
    pub max_deformation_nm: f64,
    /// Mean estimated indentation gain where the deformation is under a third of its maximum,
    /// m/N.
    pub gain_shallow_m_per_n: f64,
    /// The same where it is over two thirds of its maximum, m/N.
    pub gain_deep_m_per_n: f64,
    /// The twin's true gain 000:(25) over the same ticks, shallow, m/N.
    pub true_gain_shallow_m_per_n: f64,
    /// The twin's true gain over the same ticks, deep, m/N.
    pub true_gain_deep_m_per_n: f64,
    /// Lag of the estimated gain behind the true one at the cycle's frequency (from their
    /// Fourier components over the cycles), ticks; negative: ahead.
    pub gain_lag_ticks: f64,
    /// Amplitude of the estimated gain's swing over the cycle relative to the true one's (from
    /// the same Fourier components).
    pub gain_swing_ratio: f64,
    /// The estimator's force exponent m of the gain at the end of the cycles (module doc of
    /// [`crate::indent`], item 5).
    pub gain_exponent: f64,
    /// Ticks from the true first contact to its detection.
    pub contact_detection_ticks: Option<u64>,
    /// Largest |f̂_E − f_E| over the cycles, pN (f_E: the true elastic force).
    pub max_elastic_estimate_error_pn: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

impl IndentStats {
    /// The statistics of a run at `freq_hz` of `cycles` cycles (`cycles_per_tick` = f·T) over
    /// its samples in the indentation phase; `ran_to_end`: no fault; complete once it also
    /// reached the release. Gains are compared in the shallow third and the deep third of the
    /// largest deformation; the lag and swing come from [`follow_at_cycle`].
    pub fn of_run(
        freq_hz: f64,
        cycles: u64,
        cycles_per_tick: f64,
        samples: &[IndentSample],
        ran_to_end: bool,
        contact_detection_ticks: Option<u64>,
    ) -> Self {
        let cyc: Vec<&IndentSample> = samples
            .iter()
            .filter(|r| r.rec.phase == IndentPhase::Indent)
            .collect();
        let err: Vec<f64> = cyc
            .iter()
            .map(|r| r.applied_force_n - r.rec.step.f_id_n)
            .collect();
        let inter: Vec<f64> = cyc
            .iter()
            .filter_map(|r| r.surface.map(|c| c.interaction_force_n - r.rec.step.f_id_n))
            .collect();
        let (em, es) = mean_std(&err);
        let (im, is) = mean_std(&inter);
        let deform: Vec<f64> = cyc
            .iter()
            .map(|r| r.surface.map_or(0.0, |c| c.deformation_m))
            .collect();
        let max_d = deform.iter().cloned().fold(0.0, f64::max);
        let a_hat: Vec<f64> = cyc.iter().map(|r| r.rec.step.a_hat_m_per_n).collect();
        let a_true: Vec<f64> = cyc
            .iter()
            .map(|r| r.surface.map_or(f64::NAN, |c| c.indentation_gain_m_per_n))
            .collect();
        let theta: Vec<f64> = cyc.iter().map(|r| r.rec.theta_rad).collect();
        let (lag, swing) = follow_at_cycle(&a_hat, &a_true, &theta, cycles_per_tick);
        let band = |v: &[f64], lo: f64, hi: f64| {
            let x: Vec<f64> = v
                .iter()
                .zip(&deform)
                .filter(|(_, d)| (lo..hi).contains(*d))
                .map(|(a, _)| *a)
                .collect();
            mean_std(&x).0
        };
        let max_fe = cyc
            .iter()
            .filter_map(|r| {
                r.surface
                    .map(|c| (r.rec.step.f_e_hat_n - c.elastic_force_n).abs())
            })
            .fold(0.0, f64::max);
        IndentStats {
            freq_hz,
            cycles,
            samples: err.len() as u64,
            completed: ran_to_end && samples.iter().any(|r| r.rec.phase == IndentPhase::Release),
            force_error_mean_pn: em * 1e12,
            force_error_std_pn: es * 1e12,
            interaction_error_mean_pn: im * 1e12,
            interaction_error_std_pn: is * 1e12,
            max_deformation_nm: max_d * 1e9,
            gain_shallow_m_per_n: band(&a_hat, 0.0, max_d / 3.0),
            gain_deep_m_per_n: band(&a_hat, 2.0 * max_d / 3.0, f64::INFINITY),
            true_gain_shallow_m_per_n: band(&a_true, 0.0, max_d / 3.0),
            true_gain_deep_m_per_n: band(&a_true, 2.0 * max_d / 3.0, f64::INFINITY),
            gain_lag_ticks: lag,
            gain_swing_ratio: swing,
            gain_exponent: cyc.last().map_or(f64::NAN, |r| r.rec.step.gain_exponent),
            contact_detection_ticks,
            max_elastic_estimate_error_pn: max_fe * 1e12,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::indent::IndentTick;

    fn sample(tick: u64, phase: IndentPhase, deformation_m: f64) -> IndentSample {
        let f_id_n = 5e-12;
        IndentSample {
            tick,
            rec: IndentRecord {
                phase,
                theta_rad: 0.1 * tick as f64,
                step: IndentTick {
                    f_id_n,
                    // The estimated gain: 10 m/N shallow, 20 deep.
                    a_hat_m_per_n: if deformation_m < 30e-9 { 10.0 } else { 20.0 },
                    f_e_hat_n: 1e-12,
                    ..IndentTick::default()
                },
            },
            // 1 pN more than asked, every tick.
            applied_force_n: f_id_n + 1e-12,
            surface: Some(SurfaceTruth {
                deformation_m,
                elastic_force_n: 1.5e-12,
                interaction_force_n: f_id_n - 2e-12,
                indentation_gain_m_per_n: 12.0,
            }),
        }
    }

    #[test]
    fn indent_statistics_are_taken_over_the_indentation_phase() {
        let mut samples = vec![sample(0, IndentPhase::Approach, 0.0)];
        samples.extend((1..=60).map(|k| sample(k, IndentPhase::Indent, k as f64 * 1e-9)));
        let s = IndentStats::of_run(10.0, 1, 0.01, &samples, true, Some(3));
        assert_eq!((s.samples, s.cycles), (60, 1));
        assert!(!s.completed, "no release reached");
        assert!((s.force_error_mean_pn - 1.0).abs() < 1e-9 && s.force_error_std_pn < 1e-9);
        assert!((s.interaction_error_mean_pn + 2.0).abs() < 1e-9);
        assert!((s.max_deformation_nm - 60.0).abs() < 1e-9);
        // Shallow: deformation below 20 nm; deep: above 40 nm.
        assert_eq!((s.gain_shallow_m_per_n, s.gain_deep_m_per_n), (10.0, 20.0));
        assert_eq!(s.true_gain_deep_m_per_n, 12.0);
        assert!((s.max_elastic_estimate_error_pn - 0.5).abs() < 1e-9);
        assert_eq!(s.contact_detection_ticks, Some(3));
        samples.push(sample(61, IndentPhase::Release, 0.0));
        assert!(IndentStats::of_run(10.0, 1, 0.01, &samples, true, None).completed);
        assert!(!IndentStats::of_run(10.0, 1, 0.01, &samples, false, None).completed);
    }
}
