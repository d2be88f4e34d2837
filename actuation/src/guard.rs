//! The coil safety stage: per-coil limits and the safe stop, for any number of coils and
//! either command unit (A in current drive, desired Hall V in flux drive).
//!
//! Every value on its way to a coil passes [`CoilGuard::command`]. It
//! * turns any fault (lost tracking, a failed allocation, a NaN anywhere, an upstream error) into
//!   all-zero currents and **latches** the fault: the coils stay at zero until [`CoilGuard::reset`]
//!   (002 Table I: no force when off; never the last command repeated forever);
//! * enforces the per-coil limit (001 II.A: 3 A) by scaling the whole command vector by
//!   `I_max / max|I_i|` when any coil is over it. Scaling by s scales the quadratic force by
//!   about s² and keeps the pair-difference pattern; it does not keep the force direction
//!   exactly when bias constraints are large (direction-keeping saturation is 001/issue 3's).

use magservo_core::{ActuatorCommand, ActuatorUnit};

/// Why the guard holds the coils at zero.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// The tracker lost the control or reference bead (or its z left the look-up table).
    LostTracking { tick: u64, reason: String },
    /// An allocation step failed.
    Allocation { tick: u64, reason: String },
    /// The controller failed (e.g. the interaction-force controller found no contact).
    Controller { tick: u64, reason: String },
    /// A command value came out NaN or infinite.
    NonFinite { tick: u64 },
    /// A body left the workspace (the force model's valid region) or the estimator's range.
    Workspace { tick: u64, reason: String },
    /// The frame source, a channel or a driver failed.
    Upstream { tick: u64, reason: String },
}

impl std::fmt::Display for Fault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fault::LostTracking { tick, reason } => {
                write!(f, "tick {tick}: lost tracking: {reason}")
            }
            Fault::Allocation { tick, reason } => {
                write!(f, "tick {tick}: allocation failed: {reason}")
            }
            Fault::Controller { tick, reason } => {
                write!(f, "tick {tick}: controller failed: {reason}")
            }
            Fault::NonFinite { tick } => write!(f, "tick {tick}: non-finite coil command"),
            Fault::Workspace { tick, reason } => {
                write!(f, "tick {tick}: left the workspace: {reason}")
            }
            Fault::Upstream { tick, reason } => write!(f, "tick {tick}: {reason}"),
        }
    }
}

/// The guard's verdict for one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardOutput {
    /// What goes to the driver: limited values, or zeros.
    pub command: ActuatorCommand,
    /// Factor the requested values were scaled by (1 when within limits, 0 when stopped).
    pub scale: f64,
}

/// Limits coil commands and latches faults into the safe state.
#[derive(Debug, Clone)]
pub struct CoilGuard {
    limit: f64,
    n_coils: usize,
    unit: ActuatorUnit,
    fault: Option<Fault>,
    n_saturated: u64,
}

impl CoilGuard {
    /// A guard for `n_coils` coils commanded in `unit`, with the per-coil limit `limit` (in
    /// `unit`: A, or V of desired Hall voltage).
    pub fn new(limit: f64, n_coils: usize, unit: ActuatorUnit) -> Self {
        Self {
            limit,
            n_coils,
            unit,
            fault: None,
            n_saturated: 0,
        }
    }

    /// Number of coils.
    pub fn n_coils(&self) -> usize {
        self.n_coils
    }

    /// The unit of its commands.
    pub fn unit(&self) -> ActuatorUnit {
        self.unit
    }

    /// Pass one tick's requested values (one per coil, in the guard's unit), or the fault that
    /// prevented computing them. A request of the wrong length is a fault.
    pub fn command(&mut self, tick: u64, request: Result<&[f64], Fault>) -> GuardOutput {
        let stopped = |fault_scale| GuardOutput {
            command: ActuatorCommand::zero(tick, self.n_coils, self.unit),
            scale: fault_scale,
        };
        if self.fault.is_some() {
            return stopped(0.0);
        }
        let currents = match request {
            Ok(c) => c,
            Err(f) => {
                self.fault = Some(f);
                return stopped(0.0);
            }
        };
        if currents.len() != self.n_coils {
            self.fault = Some(Fault::Allocation {
                tick,
                reason: format!(
                    "{} values for a rig of {} coils",
                    currents.len(),
                    self.n_coils
                ),
            });
            return stopped(0.0);
        }
        if !currents.iter().all(|c| c.is_finite()) {
            self.fault = Some(Fault::NonFinite { tick });
            return stopped(0.0);
        }
        let peak = currents.iter().fold(0.0_f64, |m, c| m.max(c.abs()));
        let scale = if peak > self.limit {
            self.n_saturated += 1;
            self.limit / peak
        } else {
            1.0
        };
        let limited: Vec<f64> = currents
            .iter()
            .map(|c| (c * scale).clamp(-self.limit, self.limit))
            .collect();
        match ActuatorCommand::new(tick, limited, self.unit, self.limit) {
            Ok(command) => GuardOutput { command, scale },
            Err(e) => {
                self.fault = Some(Fault::Allocation {
                    tick,
                    reason: e.to_string(),
                });
                stopped(0.0)
            }
        }
    }

    /// Latch a fault from outside (e.g. the runtime saw the frame source die).
    pub fn trip(&mut self, fault: Fault) {
        if self.fault.is_none() {
            self.fault = Some(fault);
        }
    }

    /// The per-coil limit, in the command's unit.
    pub fn limit(&self) -> f64 {
        self.limit
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<&Fault> {
        self.fault.as_ref()
    }

    /// How many ticks needed scaling to stay within the limit.
    pub fn saturated_ticks(&self) -> u64 {
        self.n_saturated
    }

    /// Clear the latched fault (an operator's decision, never automatic).
    pub fn reset(&mut self) {
        self.fault = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Currents;

    fn amps(limit: f64) -> CoilGuard {
        CoilGuard::new(limit, 6, ActuatorUnit::Amps)
    }

    #[test]
    fn scales_over_limit_currents_into_the_limit() {
        let mut g = amps(3.0);
        let out = g.command(
            0,
            Ok(Currents::from_row_slice(&[6.0, -1.0, 0.5, 0.0, 0.0, -3.0]).as_slice()),
        );
        assert_eq!(out.scale, 0.5);
        assert_eq!(out.command.values[0], 3.0);
        assert_eq!(out.command.values[5], -1.5);
        assert_eq!(g.saturated_ticks(), 1);
    }

    #[test]
    fn nan_trips_and_latches() {
        let mut g = amps(3.0);
        let mut c = Currents::zeros();
        c[2] = f64::NAN;
        assert!(g.command(4, Ok(c.as_slice())).command.is_zero());
        assert_eq!(g.fault(), Some(&Fault::NonFinite { tick: 4 }));
        // A good request afterwards still gives zero: the fault is latched.
        assert!(g
            .command(5, Ok(Currents::from_element(0.1).as_slice()))
            .command
            .is_zero());
        g.reset();
        assert!(!g
            .command(6, Ok(Currents::from_element(0.1).as_slice()))
            .command
            .is_zero());
    }

    #[test]
    fn lost_tracking_gives_zero() {
        let mut g = amps(3.0);
        let out = g.command(
            9,
            Err(Fault::LostTracking {
                tick: 9,
                reason: "bead 0".into(),
            }),
        );
        assert!(out.command.is_zero());
        assert!(matches!(g.fault(), Some(Fault::LostTracking { .. })));
    }
}

#[cfg(test)]
mod randomized {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// For random coil counts, units, limits and requests (seeded): the command has the guard's
    /// length and unit, is finite and within the limit, keeps the request's direction when it
    /// scales, and any non-finite value trips the guard.
    #[test]
    fn any_request_leaves_a_finite_command_within_the_limit() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(14);
        for case in 0..2000 {
            let n = rng.random_range(1..=12);
            let unit = if rng.random_bool(0.5) {
                ActuatorUnit::Amps
            } else {
                ActuatorUnit::HallVolts
            };
            let limit = rng.random_range(0.1..10.0);
            let mut g = CoilGuard::new(limit, n, unit);
            let scale = 10f64.powf(rng.random_range(-3.0..3.0));
            let mut req: Vec<f64> = (0..n)
                .map(|_| scale * rng.random_range(-1.0..1.0))
                .collect();
            let poisoned = rng.random_bool(0.1);
            if poisoned {
                let k = rng.random_range(0..n);
                req[k] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][case % 3];
            }
            let out = g.command(case as u64, Ok(&req));
            let c = &out.command;
            assert_eq!((c.len(), c.unit), (n, unit), "case {case}");
            assert!(c.values.iter().all(|v| v.is_finite() && v.abs() <= limit));
            if poisoned {
                assert!(c.is_zero() && g.fault().is_some(), "case {case}");
                continue;
            }
            assert!(g.fault().is_none(), "case {case}");
            let peak = req.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
            assert_eq!(out.scale, if peak > limit { limit / peak } else { 1.0 });
            for (v, r) in c.values.iter().zip(&req) {
                assert!((v - r * out.scale).abs() <= 1e-12 * limit, "case {case}");
            }
            // A request of another length is a fault, not a truncated command.
            let mut h = CoilGuard::new(limit, n, unit);
            assert!(h.command(0, Ok(&req[..n - 1])).command.is_zero());
            assert!(matches!(h.fault(), Some(Fault::Allocation { .. })));
        }
    }
}
