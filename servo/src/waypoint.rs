//! The waypoint filter of 002 III.B: each waypoint passes through four coincident first-order
//! poles, `r(s)/w(s) = 1/(τs + 1)⁴`, so the controller gets a reference with continuous
//! position, velocity and acceleration; the time constant τ is proportional to the observed
//! distance between the robot and the waypoint (a far waypoint is approached slowly, a near
//! one followed closely), `τ = clamp(κ d, τ_min, τ_max)`.
//!
//! Discretisation: the four stages are advanced exactly over each tick with τ and the waypoint
//! held (the Jordan block's exponential, `e^{−x} Σ_k x^k/k!`, x = T/τ), so the response to a
//! step is the Erlang-4 distribution function at every tick, whatever T/τ. The derivatives are
//! those of the frozen-τ filter: ṙ = (s₃ − s₄)/τ, r̈ = (s₂ − 2s₃ + s₄)/τ².

use nalgebra::Vector3;

use crate::ServoError;

/// The filter's time-constant law, `τ = clamp(κ d, τ_min, τ_max)` with d the observed
/// distance to the waypoint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WaypointLaw {
    /// κ, s per metre of distance.
    pub tau_per_m: f64,
    /// Shortest τ, s (> 0).
    pub tau_min_s: f64,
    /// Longest τ, s (≥ `tau_min_s`).
    pub tau_max_s: f64,
}

impl WaypointLaw {
    /// Check the law: every value finite, κ ≥ 0, 0 < τ_min ≤ τ_max.
    pub fn validate(&self) -> Result<(), ServoError> {
        let bad = |name: &'static str, value: f64| ServoError::BadParameter {
            name,
            value,
            why: "must be finite, tau_per_m >= 0 and 0 < tau_min_s <= tau_max_s",
        };
        if !(self.tau_per_m.is_finite() && self.tau_per_m >= 0.0) {
            return Err(bad("tau_per_m", self.tau_per_m));
        }
        if !(self.tau_min_s.is_finite() && self.tau_min_s > 0.0) {
            return Err(bad("tau_min_s", self.tau_min_s));
        }
        if !(self.tau_max_s.is_finite() && self.tau_max_s >= self.tau_min_s) {
            return Err(bad("tau_max_s", self.tau_max_s));
        }
        Ok(())
    }

    /// τ for an observed distance `distance_m` (m) to the waypoint, s.
    pub fn tau_s(&self, distance_m: f64) -> f64 {
        let t = self.tau_per_m * distance_m;
        if t.is_nan() {
            self.tau_max_s
        } else {
            t.clamp(self.tau_min_s, self.tau_max_s)
        }
    }
}

/// The filtered reference the controller follows.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FilteredReference {
    /// Position, m.
    pub pos_m: Vector3<f64>,
    /// Velocity, m/s.
    pub vel_m_per_s: Vector3<f64>,
    /// Acceleration, m/s².
    pub acc_m_per_s2: Vector3<f64>,
    /// The time constant it was made with, s.
    pub tau_s: f64,
}

/// Four coincident poles on each axis, the time constant set per tick by [`WaypointLaw`].
#[derive(Debug, Clone)]
pub struct WaypointFilter {
    law: WaypointLaw,
    /// Stage outputs s₁..s₄ (s₄ is the reference).
    stages: [Vector3<f64>; 4],
    tau_s: f64,
}

impl WaypointFilter {
    /// A filter at rest at `start_m` (every stage there).
    pub fn new(start_m: Vector3<f64>, law: WaypointLaw) -> Result<Self, ServoError> {
        law.validate()?;
        Ok(Self {
            law,
            stages: [start_m; 4],
            tau_s: law.tau_min_s,
        })
    }

    /// The law.
    pub fn law(&self) -> &WaypointLaw {
        &self.law
    }

    /// The time constant of the last advance, s (τ_min before the first).
    pub fn tau_s(&self) -> f64 {
        self.tau_s
    }

    /// The reference now: position, velocity and acceleration of the frozen-τ filter.
    pub fn reference(&self) -> FilteredReference {
        let [_, s2, s3, s4] = self.stages;
        let t = self.tau_s;
        FilteredReference {
            pos_m: s4,
            vel_m_per_s: (s3 - s4) / t,
            acc_m_per_s2: (s2 - 2.0 * s3 + s4) / (t * t),
            tau_s: t,
        }
    }

    /// Advance `dt_s` towards `waypoint_m`, with τ from the distance between `observed_m` (the
    /// robot's observed position) and the waypoint; returns the reference at the end.
    pub fn advance(
        &mut self,
        waypoint_m: &Vector3<f64>,
        observed_m: &Vector3<f64>,
        dt_s: f64,
    ) -> FilteredReference {
        let tau = self.law.tau_s((observed_m - waypoint_m).norm());
        self.tau_s = tau;
        let x = dt_s / tau;
        let decay = (-x).exp();
        // c[k] = e^{−x} x^k / k!: the exponential of the 4×4 Jordan block.
        let mut c = [decay; 4];
        for k in 1..4 {
            c[k] = c[k - 1] * x / k as f64;
        }
        let dev: [Vector3<f64>; 4] = std::array::from_fn(|i| self.stages[i] - waypoint_m);
        for i in 0..4 {
            let mut e = Vector3::zeros();
            for k in 0..=i {
                e += dev[i - k] * c[k];
            }
            self.stages[i] = waypoint_m + e;
        }
        self.reference()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixed(tau: f64) -> WaypointLaw {
        WaypointLaw {
            tau_per_m: 0.0,
            tau_min_s: tau,
            tau_max_s: tau,
        }
    }

    #[test]
    fn a_step_gives_the_erlang_4_response_with_its_derivatives() {
        // 1/(τs+1)⁴ to a unit step: r(t) = 1 − e^{−x}(1 + x + x²/2 + x³/6), x = t/τ;
        // ṙ = x³e^{−x}/(6τ), r̈ = (3x² − x³)e^{−x}/(6τ²). The discretisation is exact, so
        // the only error is rounding (1e-12).
        let tau = 0.15;
        let dt = 0.04;
        let mut f = WaypointFilter::new(Vector3::zeros(), fixed(tau)).unwrap();
        let w = Vector3::new(1.0, -2.0, 0.5);
        for n in 1..=60 {
            let r = f.advance(&w, &Vector3::zeros(), dt);
            let x = n as f64 * dt / tau;
            let e = (-x).exp();
            let pos = 1.0 - e * (1.0 + x + x * x / 2.0 + x.powi(3) / 6.0);
            let vel = x.powi(3) * e / (6.0 * tau);
            let acc = (3.0 * x * x - x.powi(3)) * e / (6.0 * tau * tau);
            for a in 0..3 {
                assert!((r.pos_m[a] - w[a] * pos).abs() < 1e-12, "n {n}");
                assert!((r.vel_m_per_s[a] - w[a] * vel).abs() < 1e-11, "n {n}");
                assert!((r.acc_m_per_s2[a] - w[a] * acc).abs() < 1e-10, "n {n}");
            }
        }
    }

    #[test]
    fn four_coincident_poles_are_the_same_at_any_tick_length() {
        // The exact discretisation: one step of 2T equals two steps of T.
        let law = fixed(0.1);
        let w = Vector3::new(3e-3, 0.0, -1e-3);
        let mut a = WaypointFilter::new(Vector3::zeros(), law).unwrap();
        let mut b = a.clone();
        for _ in 0..10 {
            a.advance(&w, &Vector3::zeros(), 0.08);
            b.advance(&w, &Vector3::zeros(), 0.04);
            b.advance(&w, &Vector3::zeros(), 0.04);
        }
        assert!((a.reference().pos_m - b.reference().pos_m).norm() < 1e-15);
        assert!((a.reference().vel_m_per_s - b.reference().vel_m_per_s).norm() < 1e-13);
    }

    #[test]
    fn the_time_constant_grows_with_the_observed_distance() {
        let law = WaypointLaw {
            tau_per_m: 200.0,
            tau_min_s: 0.1,
            tau_max_s: 2.0,
        };
        assert_eq!(law.tau_s(0.0), 0.1);
        assert!((law.tau_s(2e-3) - 0.4).abs() < 1e-15);
        assert!((law.tau_s(4e-3) - 0.8).abs() < 1e-15);
        assert_eq!(law.tau_s(1.0), 2.0);
        assert_eq!(law.tau_s(f64::NAN), 2.0);
        // A far robot: the reference leaves more slowly than for a near one (same waypoint).
        let w = Vector3::new(1e-3, 0.0, 0.0);
        let mut near = WaypointFilter::new(Vector3::zeros(), law).unwrap();
        let mut far = near.clone();
        let r_near = near.advance(&w, &Vector3::new(1e-3, 0.0, 0.0), 0.04);
        let r_far = far.advance(&w, &Vector3::new(-5e-3, 0.0, 0.0), 0.04);
        assert_eq!(r_near.tau_s, 0.1);
        assert!((r_far.tau_s - 1.2).abs() < 1e-12);
        assert!(
            r_far.pos_m.x < 1e-3 * r_near.pos_m.x,
            "{r_far:?} {r_near:?}"
        );
    }

    #[test]
    fn a_bad_law_is_refused() {
        for law in [
            fixed(0.0),
            fixed(f64::NAN),
            WaypointLaw {
                tau_per_m: -1.0,
                ..fixed(0.1)
            },
            WaypointLaw {
                tau_max_s: 0.05,
                ..fixed(0.1)
            },
        ] {
            assert!(
                WaypointFilter::new(Vector3::zeros(), law).is_err(),
                "{law:?}"
            );
        }
    }
}
