//! # magservo-servo
//!
//! Control laws and their theory for the magnetic bead servo, free of images and coils:
//! the proportional position servo of 001:(15) ([`PositionServo`]), the stability and
//! Brownian-motion theory of the delayed loop 001:(16)–(18) ([`theory`]), reference generators
//! (scheduled targets and feed-forward forces, [`reference`](mod@reference); 001's grid and circle
//! schedules, [`schedule`]), the interaction-force controller
//! of 000 IV.A–B ([`indent`]) and its contact sequence of 000 IV.D ([`contact`]); for the
//! multi-coil rig of 002 III.B, the Luenberger observer ([`observer`]), the waypoint filter of
//! four coincident poles ([`waypoint`]), the PID with velocity and acceleration feed-forward
//! ([`pid`]), composed per robot in [`two_robot`], and the paths of 002 IV ([`trajectory`]).
//!
//! Entry points: build a [`PositionServo`] with a gain, call [`PositionServo::step`] once per
//! tick with the (delayed) measured position; it returns the desired force in the measurement
//! frame. The allocation to currents is `magservo-actuation`'s.
//!
//! ```
//! use magservo_servo::{PositionServo, theory};
//! use magservo_core::PositionEstimate;
//! use nalgebra::Vector3;
//! let gamma = theory::stokes_drag_n_s_per_m(2.25e-6, 1.0e-3);
//! let kp = 0.5 * theory::jury_max_gain_n_per_m(gamma, 1.0 / 1600.0);
//! let mut servo = PositionServo::new(Vector3::repeat(kp)).unwrap();
//! let est = PositionEstimate { body: 0, tick: 0, timestamp_s: 0.0, pos_m: Vector3::new(1e-6, 0.0, 0.0) };
//! let f = servo.step(&est, &Vector3::zeros());
//! assert!(f.force_m.x < 0.0); // pulls back towards the target
//! ```

pub mod contact;
pub mod force_verify;
pub mod indent;
pub mod observer;
pub mod pid;
pub mod reference;
pub mod schedule;
pub mod stats;
pub mod theory;
pub mod trajectory;
pub mod two_robot;
pub mod waypoint;

use magservo_core::{ForceRequest, PositionEstimate};
use nalgebra::Vector3;

/// Errors of the servo crate.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum ServoError {
    /// A gain is negative or not finite.
    #[error("gain {axis} = {value} N/m must be finite and >= 0")]
    BadGain { axis: usize, value: f64 },
    /// A parameter is out of its range.
    #[error("{name} = {value}: {why}")]
    BadParameter {
        /// Which parameter.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        why: &'static str,
    },
}

/// The position law of 001:(15): `F_d[k] = K_p e[k] + K_i T Σ_{j≤k} e[j]` with
/// `e = p_d[k] − p_m[k]`, where `p_m[k]` is the measured position (two ticks old on the hexapole
/// rig, 001:(17)). `K_i = 0` is the P law of 001 IV.A–B; the PI law is 001 IV.C's trajectory
/// controller. The integral force is clamped to ±`integral_limit_n` per axis (anti-windup while
/// the coils saturate or the bead is steered far); stability of the delayed PI loop:
/// [`theory::pi_loop_spectral_radius`].
#[derive(Debug, Clone)]
pub struct PositionServo {
    kp_n_per_m: Vector3<f64>,
    ki_n_per_m_s: Vector3<f64>,
    dt_s: f64,
    integral_limit_n: f64,
    integral_n: Vector3<f64>,
}

impl PositionServo {
    /// A servo with per-axis gains `K_p` in N/m (measurement frame).
    pub fn new(kp_n_per_m: Vector3<f64>) -> Result<Self, ServoError> {
        for (axis, &value) in kp_n_per_m.iter().enumerate() {
            if !value.is_finite() || value < 0.0 {
                return Err(ServoError::BadGain { axis, value });
            }
        }
        Ok(Self {
            kp_n_per_m,
            ki_n_per_m_s: Vector3::zeros(),
            dt_s: 1.0,
            integral_limit_n: 0.0,
            integral_n: Vector3::zeros(),
        })
    }

    /// A PI servo: `ki_n_per_m_s` in N/(m·s), tick `dt_s` (s), integral force limit (N).
    pub fn with_integral(
        kp_n_per_m: Vector3<f64>,
        ki_n_per_m_s: Vector3<f64>,
        dt_s: f64,
        integral_limit_n: f64,
    ) -> Result<Self, ServoError> {
        let mut s = Self::new(kp_n_per_m)?;
        for (axis, &value) in ki_n_per_m_s.iter().enumerate() {
            if !value.is_finite() || value < 0.0 {
                return Err(ServoError::BadGain { axis, value });
            }
        }
        if !(dt_s.is_finite()
            && dt_s > 0.0
            && integral_limit_n.is_finite()
            && integral_limit_n >= 0.0)
        {
            return Err(ServoError::BadGain {
                axis: 0,
                value: dt_s,
            });
        }
        s.ki_n_per_m_s = ki_n_per_m_s;
        s.dt_s = dt_s;
        s.integral_limit_n = integral_limit_n;
        Ok(s)
    }

    /// The integral force now, N (frame M).
    pub fn integral_force_n(&self) -> Vector3<f64> {
        self.integral_n
    }

    /// Gains, N/m.
    pub fn gains_n_per_m(&self) -> Vector3<f64> {
        self.kp_n_per_m
    }

    /// Desired force (N, frame M) on the measured body at its measured position, from the target
    /// (m, frame M).
    pub fn step(&mut self, measured: &PositionEstimate, target_m: &Vector3<f64>) -> ForceRequest {
        let e = target_m - measured.pos_m;
        let lim = self.integral_limit_n;
        self.integral_n = (self.integral_n + e.component_mul(&self.ki_n_per_m_s) * self.dt_s)
            .map(|v| v.clamp(-lim, lim));
        ForceRequest {
            body: measured.body,
            force_m: e.component_mul(&self.kp_n_per_m) + self.integral_n,
            pos_m: measured.pos_m,
        }
    }
}

/// A slew-limited set-point: moves towards the target at most `max_speed_m_per_s`, so a distant
/// target is approached as 001 IV.B steers the bead ("steered at 5 µm/s") instead of by a step
/// that would saturate the coils and outrun the tracker.
#[derive(Debug, Clone)]
pub struct SetpointRamp {
    setpoint_m: Vector3<f64>,
    max_step_m: f64,
}

impl SetpointRamp {
    /// Start at `start_m`; `max_speed_m_per_s` (m/s) at tick `dt_s` (s).
    pub fn new(start_m: Vector3<f64>, max_speed_m_per_s: f64, dt_s: f64) -> Self {
        Self {
            setpoint_m: start_m,
            max_step_m: (max_speed_m_per_s * dt_s).max(0.0),
        }
    }

    /// Advance one tick towards `target_m`; returns the new set-point, m.
    pub fn step(&mut self, target_m: &Vector3<f64>) -> Vector3<f64> {
        let d = target_m - self.setpoint_m;
        let n = d.norm();
        self.setpoint_m = if n <= self.max_step_m || !n.is_finite() {
            *target_m
        } else {
            self.setpoint_m + d * (self.max_step_m / n)
        };
        self.setpoint_m
    }

    /// True once the set-point equals `target_m`.
    pub fn reached(&self, target_m: &Vector3<f64>) -> bool {
        self.setpoint_m == *target_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_moves_at_the_speed_limit_then_holds() {
        let mut r = SetpointRamp::new(Vector3::zeros(), 5e-6, 0.01);
        let target = Vector3::new(3e-7, 4e-7, 0.0); // 0.5 µm away, 0.05 µm per tick
        let first = r.step(&target);
        assert!((first.norm() - 5e-8).abs() < 1e-20);
        assert!(!r.reached(&target));
        for _ in 0..10 {
            r.step(&target);
        }
        assert!(r.reached(&target));
        assert_eq!(r.step(&target), target);
    }

    #[test]
    fn proportional_law_per_axis() {
        let mut s = PositionServo::new(Vector3::new(1.0, 2.0, 3.0)).unwrap();
        let est = PositionEstimate {
            body: 3,
            tick: 5,
            timestamp_s: 0.0,
            pos_m: Vector3::new(1.0, 1.0, 1.0),
        };
        let f = s.step(&est, &Vector3::new(2.0, 0.0, 1.0));
        assert_eq!(f.force_m, Vector3::new(1.0, -2.0, 0.0));
        assert_eq!((f.body, f.pos_m), (3, est.pos_m));
    }

    #[test]
    fn rejects_bad_gains() {
        assert!(PositionServo::new(Vector3::new(1.0, -1.0, 0.0)).is_err());
        assert!(PositionServo::new(Vector3::new(f64::NAN, 1.0, 0.0)).is_err());
    }
}
