//! The contact sequence of an indentation experiment (000 IV.D) around the interaction-force
//! controller ([`crate::indent::IndentController`]): approach, contact, indentation cycles,
//! release, as a state machine that gives the z force of each tick.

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
