//! The Luenberger observer of 002 III.B (its ref. \[33\]): position and velocity of a robot from
//! its noisy measured positions and the commanded force.
//!
//! Model per axis, tick T: the robot is overdamped (002:(3), (5)–(8) at Re < 0.01: v = F/c), so
//! `x[k+1] = x[k] + T (b u[k] + w[k])`, `w[k+1] = w[k]`, measured `y = x`, with `u` the
//! commanded force (N), `b = 1/c` (m/(N·s)) and `w` the velocity the model does not explain
//! (force-model error, unmodelled weight: it converges to a constant for a constant error).
//! With `b = 0` this is the constant-velocity observer. Current-estimator form: predict with
//! the model, then correct with `L = (1 − p², (1 − p)²/T)`, which puts both poles of the error
//! dynamics `(I − LC)A` at `p` (0 ≤ p < 1; p = e^{−ω_o T} for an observer bandwidth ω_o).
//! The velocity estimate is `b u[k−1] + ŵ[k]`, the velocity over the last tick.

use nalgebra::Vector3;

use crate::ServoError;

/// Luenberger observer of one robot (three independent axes).
#[derive(Debug, Clone)]
pub struct Luenberger {
    dt_s: f64,
    b_m_per_n_s: f64,
    l_pos: f64,
    l_vel_per_s: f64,
    pos_m: Vector3<f64>,
    bias_m_per_s: Vector3<f64>,
    last_force_n: Vector3<f64>,
    started: bool,
}

impl Luenberger {
    /// An observer for tick `dt_s` (s), input gain `b_m_per_n_s` (1/drag, m/(N·s); 0: none)
    /// and the double error pole `pole` in [0, 1).
    pub fn new(dt_s: f64, b_m_per_n_s: f64, pole: f64) -> Result<Self, ServoError> {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(ServoError::BadParameter {
                name: "dt_s",
                value: dt_s,
                why: "must be finite and > 0",
            });
        }
        if !(b_m_per_n_s.is_finite() && b_m_per_n_s >= 0.0) {
            return Err(ServoError::BadParameter {
                name: "b_m_per_n_s",
                value: b_m_per_n_s,
                why: "must be finite and >= 0",
            });
        }
        if !((0.0..1.0).contains(&pole)) {
            return Err(ServoError::BadParameter {
                name: "observer pole",
                value: pole,
                why: "must be in [0, 1)",
            });
        }
        Ok(Self {
            dt_s,
            b_m_per_n_s,
            l_pos: 1.0 - pole * pole,
            l_vel_per_s: (1.0 - pole).powi(2) / dt_s,
            pos_m: Vector3::zeros(),
            bias_m_per_s: Vector3::zeros(),
            last_force_n: Vector3::zeros(),
            started: false,
        })
    }

    /// The gains (L₁, L₂ in 1/s).
    pub fn gains(&self) -> (f64, f64) {
        (self.l_pos, self.l_vel_per_s)
    }

    /// Take one measurement `measured_m` (m): the first initialises the position (velocity
    /// zero); later ones predict over the tick with the last force and correct.
    pub fn update(&mut self, measured_m: &Vector3<f64>) {
        self.update_across(measured_m, None);
    }

    /// [`Self::update`] with a measurement that says nothing along the unit vector
    /// `unobserved` (a position on one camera's ray at a depth not measured): the innovation's
    /// component along it is dropped, so along it the estimate runs on the model (the force
    /// and ŵ) as in [`Self::coast`], and across it is corrected as usual. `None`: a full
    /// measurement. A first measurement initialises the position whole.
    pub fn update_across(&mut self, measured_m: &Vector3<f64>, unobserved: Option<&Vector3<f64>>) {
        if !self.started {
            self.pos_m = *measured_m;
            self.bias_m_per_s = Vector3::zeros();
            self.started = true;
            return;
        }
        let predicted =
            self.pos_m + (self.last_force_n * self.b_m_per_n_s + self.bias_m_per_s) * self.dt_s;
        let mut r = measured_m - predicted;
        if let Some(d) = unobserved {
            r -= d * d.dot(&r);
        }
        self.pos_m = predicted + r * self.l_pos;
        self.bias_m_per_s += r * self.l_vel_per_s;
    }

    /// Predict over one tick without a measurement (a lost robot): the estimate runs on the
    /// model.
    pub fn coast(&mut self) {
        if self.started {
            self.pos_m += (self.last_force_n * self.b_m_per_n_s + self.bias_m_per_s) * self.dt_s;
        }
    }

    /// The force commanded for the coming tick, N (what the next prediction uses).
    pub fn set_force(&mut self, force_n: Vector3<f64>) {
        self.last_force_n = force_n;
    }

    /// Estimated position, m.
    pub fn pos_m(&self) -> Vector3<f64> {
        self.pos_m
    }

    /// Estimated velocity over the last tick, m/s.
    pub fn vel_m_per_s(&self) -> Vector3<f64> {
        self.last_force_n * self.b_m_per_n_s + self.bias_m_per_s
    }

    /// Estimated unexplained velocity ŵ, m/s.
    pub fn bias_m_per_s(&self) -> Vector3<f64> {
        self.bias_m_per_s
    }

    /// Whether a measurement has initialised it.
    pub fn started(&self) -> bool {
        self.started
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_error_decays_with_a_double_pole_at_p() {
        // Noise-free plant with a constant unexplained velocity: the estimation error e[k]
        // follows (I − LC)A exactly; its trace is 2p and its determinant p² (a double pole),
        // so e[k] = M^k e[0] — checked against the matrix power to rounding.
        let (dt, p, b) = (0.04, 0.6, 150.0);
        let mut obs = Luenberger::new(dt, b, p).unwrap();
        let (l1, l2) = obs.gains();
        let m = nalgebra::Matrix2::new(1.0 - l1, dt * (1.0 - l1), -l2, 1.0 - l2 * dt);
        assert!((m.trace() - 2.0 * p).abs() < 1e-12);
        assert!((m.determinant() - p * p).abs() < 1e-12);
        let w_true = 2e-4; // m/s, e.g. a 10% force error at 2 mm/s
        let mut x: f64 = 1e-3;
        obs.update(&Vector3::new(x, 0.0, 0.0));
        let e0 = nalgebra::Vector2::new(0.0, w_true); // position exact, bias unknown
        for k in 1..40 {
            let u = 1e-6 * (k as f64 * 0.3).sin(); // N
            obs.set_force(Vector3::new(u, 0.0, 0.0));
            x += dt * (b * u + w_true);
            obs.update(&Vector3::new(x, 0.0, 0.0));
            let want = m.pow(k as u32) * e0;
            let got = (x - obs.pos_m().x, w_true - obs.bias_m_per_s().x);
            assert!((got.0 - want[0]).abs() < 1e-15, "k {k}: {got:?} vs {want}");
            assert!((got.1 - want[1]).abs() < 1e-13, "k {k}: {got:?} vs {want}");
        }
        // After 40 ticks the error is ~40 p^40 ≈ 1e-7 of the start: the velocity is known.
        let v_true = b * 1e-6 * (39.0f64 * 0.3).sin() + w_true;
        assert!((obs.vel_m_per_s().x - v_true).abs() < 1e-6 * w_true.abs());
    }

    #[test]
    fn deadbeat_observer_takes_the_measurement() {
        let mut obs = Luenberger::new(0.04, 0.0, 0.0).unwrap();
        obs.update(&Vector3::new(1.0, 2.0, 3.0));
        obs.update(&Vector3::new(1.1, 2.0, 3.0));
        assert!((obs.pos_m().x - 1.1).abs() < 1e-15);
        assert!((obs.vel_m_per_s().x - 0.1 / 0.04).abs() < 1e-12);
    }

    #[test]
    fn measurement_noise_is_averaged() {
        // A slower observer passes less of white position noise: its steady position error
        // std is below the noise for p = 0.7 (and equals it for the deadbeat p = 0).
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let noise = Normal::new(0.0, 10e-6).unwrap();
        let mut obs = Luenberger::new(0.04, 0.0, 0.7).unwrap();
        let mut s2 = 0.0;
        let n = 20_000;
        for k in 0..n {
            obs.update(&Vector3::new(noise.sample(&mut rng), 0.0, 0.0));
            if k >= 100 {
                s2 += obs.pos_m().x.powi(2);
            }
        }
        let std = (s2 / (n - 100) as f64).sqrt();
        assert!(std < 0.8 * 10e-6, "{std}");
    }

    #[test]
    fn a_measurement_without_depth_corrects_across_and_coasts_along_the_ray() {
        // A robot moving at 100 µm/s along x under a force the model knows (b·F), measured
        // for 2 s with its x wrong by a growing 1 mm/s·t (a stale prediction's depth along a
        // ray parallel to x) and its y, z true. Along x the observer follows the model, so its
        // x stays at the truth; across it, y and z follow the measurement as before.
        let (dt, b) = (0.04, 1e9);
        let f = Vector3::new(100e-6 / b, 0.0, 0.0);
        let along = Vector3::x();
        let mut full = Luenberger::new(dt, b, 0.6).unwrap();
        let mut part = full.clone();
        let mut x = Vector3::new(0.0, 1e-3, -2e-3);
        for k in 0..50 {
            let t = k as f64 * dt;
            let wrong = x + Vector3::new(1e-3 * t, 0.0, 0.0);
            full.update(&wrong);
            part.update_across(&wrong, Some(&along));
            full.set_force(f);
            part.set_force(f);
            x += f * b * dt;
        }
        let e_part = part.pos_m() - (x - f * b * dt);
        let e_full = full.pos_m() - (x - f * b * dt);
        assert!(e_part.norm() < 1e-9, "{e_part:?}");
        // The full update follows the wrong depth: more than a millimetre off after 2 s.
        assert!(e_full.x > 1.5e-3, "{e_full:?}");
        // None is the full update, bit for bit.
        let (mut a, mut c) = (full.clone(), full.clone());
        a.update(&Vector3::new(1e-3, 0.0, 0.0));
        c.update_across(&Vector3::new(1e-3, 0.0, 0.0), None);
        assert_eq!(a.pos_m(), c.pos_m());
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(Luenberger::new(0.0, 1.0, 0.5).is_err());
        assert!(Luenberger::new(0.04, -1.0, 0.5).is_err());
        assert!(Luenberger::new(0.04, 1.0, 1.0).is_err());
        assert!(Luenberger::new(0.04, 1.0, f64::NAN).is_err());
    }
}
