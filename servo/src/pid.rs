//! The position PID with velocity and acceleration feed-forward of 002 Fig. 5, one per robot
//! (the two together are 002's six-DOF MIMO law; the axes and robots decouple because the
//! allocator delivers each robot's force):
//!
//! `F = K_p e + K_i Σ e T + K_d (ṙ − v̂) + K_v ṙ + K_a r̈ + F_0`, `e = r − x̂`,
//!
//! with r, ṙ, r̈ the waypoint filter's reference, x̂, v̂ the observer's estimates and `F_0` a
//! known constant force to cancel (the robot's weight less buoyancy, 002:(6)–(7); beyond 002,
//! which leaves gravity to the integral). Anti-windup: the integral force is clamped to
//! ±`integral_limit_n` per axis and frozen while the caller says the command saturated.
//!
//! [`PidGains::for_overdamped`] designs the gains for 002's plant, a sphere in oil with drag c
//! (v = F/c): `K_v = c` (feed-forward of the drag at the reference speed), `K_a` = the sphere's
//! mass, and `K_p = c ω`, `K_i = c ω²/4`, which puts the PI loop's two poles at s = −ω/2.
//! K_d defaults to 0: with v = F/c a derivative term only rescales the loop (it is kept for a
//! plant with inertia).

use nalgebra::Vector3;

use crate::waypoint::FilteredReference;
use crate::ServoError;

/// Gains of one robot's PID with feed-forward (the same on every axis).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PidGains {
    /// K_p, N/m.
    pub kp_n_per_m: f64,
    /// K_i, N/(m·s).
    pub ki_n_per_m_s: f64,
    /// K_d, N·s/m.
    pub kd_n_s_per_m: f64,
    /// K_v, velocity feed-forward, N·s/m.
    pub kv_n_s_per_m: f64,
    /// K_a, acceleration feed-forward, kg.
    pub ka_kg: f64,
    /// Largest integral force per axis, N.
    pub integral_limit_n: f64,
}

impl PidGains {
    /// Gains for an overdamped robot of drag `drag_n_s_per_m` (N·s/m) and mass `mass_kg`:
    /// closed-loop bandwidth `omega_rad_per_s` (the PI poles at −ω/2), K_d = 0, the integral
    /// clamped at `integral_limit_n`.
    pub fn for_overdamped(
        drag_n_s_per_m: f64,
        mass_kg: f64,
        omega_rad_per_s: f64,
        integral_limit_n: f64,
    ) -> Self {
        Self {
            kp_n_per_m: drag_n_s_per_m * omega_rad_per_s,
            ki_n_per_m_s: drag_n_s_per_m * omega_rad_per_s.powi(2) / 4.0,
            kd_n_s_per_m: 0.0,
            kv_n_s_per_m: drag_n_s_per_m,
            ka_kg: mass_kg,
            integral_limit_n,
        }
    }

    /// Check: every gain finite and ≥ 0.
    pub fn validate(&self) -> Result<(), ServoError> {
        for (name, value) in [
            ("kp_n_per_m", self.kp_n_per_m),
            ("ki_n_per_m_s", self.ki_n_per_m_s),
            ("kd_n_s_per_m", self.kd_n_s_per_m),
            ("kv_n_s_per_m", self.kv_n_s_per_m),
            ("ka_kg", self.ka_kg),
            ("integral_limit_n", self.integral_limit_n),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ServoError::BadParameter {
                    name,
                    value,
                    why: "must be finite and >= 0",
                });
            }
        }
        Ok(())
    }
}

/// One robot's PID with feed-forward.
#[derive(Debug, Clone)]
pub struct Pid {
    gains: PidGains,
    dt_s: f64,
    bias_n: Vector3<f64>,
    integral_n: Vector3<f64>,
}

impl Pid {
    /// A PID at tick `dt_s` (s) cancelling the constant force `bias_n` (N).
    pub fn new(gains: PidGains, dt_s: f64, bias_n: Vector3<f64>) -> Result<Self, ServoError> {
        gains.validate()?;
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(ServoError::BadParameter {
                name: "dt_s",
                value: dt_s,
                why: "must be finite and > 0",
            });
        }
        if !bias_n.iter().all(|v| v.is_finite()) {
            return Err(ServoError::BadParameter {
                name: "bias force",
                value: bias_n.norm(),
                why: "must be finite",
            });
        }
        Ok(Self {
            gains,
            dt_s,
            bias_n,
            integral_n: Vector3::zeros(),
        })
    }

    /// The gains.
    pub fn gains(&self) -> &PidGains {
        &self.gains
    }

    /// The integral's force now, N.
    pub fn integral_n(&self) -> Vector3<f64> {
        self.integral_n
    }

    /// The force for this tick, N, from the reference and the observed position and velocity.
    /// `integrate`: false while the last command saturated (the integral holds).
    pub fn step(
        &mut self,
        reference: &FilteredReference,
        pos_m: &Vector3<f64>,
        vel_m_per_s: &Vector3<f64>,
        integrate: bool,
    ) -> Vector3<f64> {
        let g = &self.gains;
        let e = reference.pos_m - pos_m;
        if integrate {
            let lim = g.integral_limit_n;
            self.integral_n =
                (self.integral_n + e * (g.ki_n_per_m_s * self.dt_s)).map(|v| v.clamp(-lim, lim));
        }
        e * g.kp_n_per_m
            + self.integral_n
            + (reference.vel_m_per_s - vel_m_per_s) * g.kd_n_s_per_m
            + reference.vel_m_per_s * g.kv_n_s_per_m
            + reference.acc_m_per_s2 * g.ka_kg
            + self.bias_n
    }

    /// Forget the integral (a fault stopped the coils).
    pub fn reset(&mut self) {
        self.integral_n = Vector3::zeros();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_term_has_its_gain() {
        let g = PidGains {
            kp_n_per_m: 2.0,
            ki_n_per_m_s: 10.0,
            kd_n_s_per_m: 0.5,
            kv_n_s_per_m: 3.0,
            ka_kg: 7.0,
            integral_limit_n: 1.0,
        };
        let bias = Vector3::new(0.0, 0.0, 0.25);
        let mut pid = Pid::new(g, 0.1, bias).unwrap();
        let r = FilteredReference {
            pos_m: Vector3::new(1.0, 0.0, 0.0),
            vel_m_per_s: Vector3::new(0.0, 2.0, 0.0),
            acc_m_per_s2: Vector3::new(0.0, 0.0, 4.0),
            tau_s: 0.1,
        };
        let v = Vector3::new(0.0, 1.0, 0.0);
        let f = pid.step(&r, &Vector3::zeros(), &v, true);
        // x: K_p·1 + K_i·1·T; y: K_d(2 − 1) + K_v·2; z: K_a·4 + bias.
        assert!((f.x - (2.0 + 1.0)).abs() < 1e-15, "{f}");
        assert!((f.y - (0.5 + 6.0)).abs() < 1e-15, "{f}");
        assert!((f.z - (28.0 + 0.25)).abs() < 1e-15, "{f}");
        // The integral is clamped, and held when told.
        for _ in 0..10 {
            pid.step(&r, &Vector3::zeros(), &v, true);
        }
        assert_eq!(pid.integral_n().x, 1.0);
        let before = pid.integral_n();
        pid.step(&r, &Vector3::new(-5.0, 0.0, 0.0), &v, false);
        assert_eq!(pid.integral_n(), before);
    }

    #[test]
    fn the_overdamped_design_tracks_a_ramp_without_lag_and_rejects_a_constant_force() {
        // Plant v = (F + d)/c with an unknown constant force d, reference a ramp: the velocity
        // feed-forward removes the ramp's lag, the integral the constant force; the PI poles
        // at −ω/2 (discrete, ωT = 0.2) make the error settle within ~30/ω.
        let (c, dt, omega) = (6.4e-3, 0.04, 5.0);
        let g = PidGains::for_overdamped(c, 0.0, omega, 1e-3);
        let mut pid = Pid::new(g, dt, Vector3::zeros()).unwrap();
        let d = Vector3::new(0.0, 0.0, -3e-6);
        let speed = 200e-6;
        let mut x = Vector3::zeros();
        let mut err = 0.0f64;
        for k in 0..200 {
            let t = k as f64 * dt;
            let r = FilteredReference {
                pos_m: Vector3::new(speed * t, 0.0, 0.0),
                vel_m_per_s: Vector3::new(speed, 0.0, 0.0),
                acc_m_per_s2: Vector3::zeros(),
                tau_s: 0.1,
            };
            let f = pid.step(&r, &x, &Vector3::zeros(), true);
            x += (f + d) / c * dt;
            let e = (x - Vector3::new(speed * (t + dt), 0.0, 0.0)).norm();
            if k >= 150 {
                err = err.max(e);
            }
        }
        // Poles z = 0.905, 0.885 (z² − 1.79z + 0.8): the initial 19 µm error is below
        // 150·0.905¹⁵⁰·19 µm ≈ 1 nm after 150 ticks.
        assert!(err < 1e-8, "{err}");
        assert!((pid.integral_n() + d).norm() < 1e-9, "{}", pid.integral_n());
    }

    #[test]
    fn bad_gains_are_refused() {
        let mut g = PidGains::for_overdamped(1e-3, 0.0, 5.0, 1e-3);
        g.kp_n_per_m = -1.0;
        assert!(Pid::new(g, 0.04, Vector3::zeros()).is_err());
        let g = PidGains::for_overdamped(1e-3, 0.0, f64::NAN, 1e-3);
        assert!(Pid::new(g, 0.04, Vector3::zeros()).is_err());
    }
}
