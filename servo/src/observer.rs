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
//!
//! Beyond 002, for a robot measured on one camera's ray only (wholly hidden in the other
//! view, its depth along the ray unknown; [`Luenberger::update_across`]): along the ray the
//! estimate coasts on the model with the slow mean of ŵ (time constant [`SLOW_BIAS_S`]) rather
//! than ŵ itself, which the last few (often occluded, biased) measurements swing by tens of
//! µm/s; and the first full measurement after n coasting ticks is taken whole along the ray,
//! with ŵ corrected there by min(L₂, 1/(nT)) of the innovation: the position error a
//! velocity error δ accumulates over the coast is δnT, so that gain recovers δ (as a Kalman
//! filter whose variance grew over the coast would) instead of reading the whole coast's
//! error as one tick's; the slow mean takes that correction too, weighted by nT/[`SLOW_BIAS_S`]
//! (at most 1), since the next coast runs on it.

use nalgebra::Vector3;

use crate::ServoError;

/// Time constant of the slow mean of ŵ that a coast along an unmeasured ray runs on, s: long
/// against the observer's own (a few ticks) so that one occlusion's measurements move it
/// little, short against the changes of the force model's error along a path.
pub const SLOW_BIAS_S: f64 = 2.0;

/// Luenberger observer of one robot (three independent axes).
#[derive(Debug, Clone)]
pub struct Luenberger {
    dt_s: f64,
    b_m_per_n_s: f64,
    l_pos: f64,
    l_vel_per_s: f64,
    pos_m: Vector3<f64>,
    bias_m_per_s: Vector3<f64>,
    /// Slow mean of ŵ over full measurements ([`SLOW_BIAS_S`]), and how many went into it.
    slow_bias_m_per_s: Vector3<f64>,
    slow_count: u32,
    /// The ray a coast runs along and its ticks so far.
    coast: Option<(Vector3<f64>, u32)>,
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
            slow_bias_m_per_s: Vector3::zeros(),
            slow_count: 0,
            coast: None,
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
    /// and, from the coast's first tick, the slow mean of ŵ) as in [`Self::coast`], and across
    /// it is corrected as usual. `None`: a full measurement; the first after a coast of n
    /// ticks is taken whole along the coast's ray, ŵ corrected there by min(L₂, 1/(nT)) of the
    /// innovation (module doc). A first measurement initialises the position whole.
    pub fn update_across(&mut self, measured_m: &Vector3<f64>, unobserved: Option<&Vector3<f64>>) {
        if !self.started {
            self.pos_m = *measured_m;
            self.bias_m_per_s = Vector3::zeros();
            self.started = true;
            return;
        }
        if let Some(d) = unobserved {
            let ticks = match self.coast {
                Some((_, n)) => n,
                None => {
                    // Along the ray, the slow mean replaces the last measurements' ŵ.
                    let w = self.slow_bias_m_per_s - self.bias_m_per_s;
                    self.bias_m_per_s += d * d.dot(&w);
                    0
                }
            };
            self.coast = Some((*d, ticks + 1));
        }
        let predicted =
            self.pos_m + (self.last_force_n * self.b_m_per_n_s + self.bias_m_per_s) * self.dt_s;
        let mut r = measured_m - predicted;
        match (unobserved, self.coast) {
            (Some(d), _) => {
                r -= d * d.dot(&r);
                self.pos_m = predicted + r * self.l_pos;
                self.bias_m_per_s += r * self.l_vel_per_s;
            }
            (None, Some((d, n))) => {
                self.coast = None;
                let along = d * d.dot(&r);
                let across = r - along;
                let gain = self.l_vel_per_s.min(1.0 / (f64::from(n) * self.dt_s));
                self.pos_m = predicted + across * self.l_pos + along;
                self.bias_m_per_s += across * self.l_vel_per_s + along * gain;
                // The coast's baseline nT against the slow mean's: a long coast's velocity
                // error is as well known as the slow mean, and the next coast runs on it.
                let weight = (f64::from(n) * self.dt_s / SLOW_BIAS_S).min(1.0);
                self.slow_bias_m_per_s += along * (gain * weight);
            }
            (None, None) => {
                self.pos_m = predicted + r * self.l_pos;
                self.bias_m_per_s += r * self.l_vel_per_s;
                // The slow mean: a running mean over its first SLOW_BIAS_S, then exponential.
                self.slow_count = self.slow_count.saturating_add(1);
                let a = (self.dt_s / SLOW_BIAS_S).max(1.0 / f64::from(self.slow_count));
                self.slow_bias_m_per_s += (self.bias_m_per_s - self.slow_bias_m_per_s) * a;
            }
        }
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

    /// A robot moving along x at 100 µm/s under a force the model knows, its unexplained
    /// velocity `w_true(k)` at tick k, measured with white noise of 0.3 µm per axis (the
    /// stereo tracker's) and `offset(k)` added to x; wholly hidden in one view (x unmeasured)
    /// on the ticks `hidden(k)`. Returns the largest |x̂ − x| over `judged(k)`, m.
    fn run_hidden(
        w_true: impl Fn(u32) -> f64,
        offset: impl Fn(u32) -> f64,
        hidden: impl Fn(u32) -> bool,
        judged: impl Fn(u32) -> bool,
    ) -> f64 {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let noise = Normal::new(0.0, 0.3e-6).unwrap();
        let (dt, b) = (0.04, 200.0);
        let f = Vector3::new(100e-6 / b, 0.0, 0.0);
        let mut obs = Luenberger::new(dt, b, 0.5).unwrap();
        let mut x = Vector3::new(0.0, 1e-3, -2e-3);
        let mut worst: f64 = 0.0;
        for k in 0..400 {
            let n = Vector3::from_fn(|_, _| noise.sample(&mut rng));
            let y = x + n + Vector3::new(offset(k), 0.0, 0.0);
            obs.update_across(&y, hidden(k).then_some(&Vector3::x()));
            obs.set_force(f);
            if judged(k) {
                worst = worst.max((obs.pos_m().x - x.x).abs());
            }
            x += (f * b + Vector3::new(w_true(k), 0.0, 0.0)) * dt;
        }
        worst
    }

    #[test]
    fn a_coast_along_the_ray_runs_on_the_slow_mean_of_the_unexplained_velocity() {
        // 8 s seen whole with an unexplained 3 µm/s along x; then, as the robot goes behind
        // the other, 4 ticks whose x is 5 µm off (a partly hidden view's biased fit: ŵ swings
        // by 6.25/s × 5 µm ≈ 30 µm/s); then 4 s wholly hidden. The coast starts about the
        // biased ticks' 5 µm off and drifts by what they moved the slow mean (≈ 1–2 µm/s):
        // measured 13.4 µm at worst; bound 25 µm, the goal for a hidden robot. On ŵ
        // itself, frozen at its swing, the same coast ended 85 µm off.
        let worst = run_hidden(
            |_| 3e-6,
            |k| if (200..204).contains(&k) { 5e-6 } else { 0.0 },
            |k| (204..304).contains(&k),
            |k| (204..304).contains(&k),
        );
        assert!(worst < 25e-6, "{worst}");
    }

    #[test]
    fn the_first_full_measurement_after_a_coast_recovers_the_velocity_error() {
        // The unexplained velocity steps from 0 to 15 µm/s as the robot is wholly hidden for
        // 4 s (100 ticks): the coast ends 60 µm off, as the model cannot know the step. One
        // full measurement, then 2 s hidden again (the vortex's robot 2 as it leaves the
        // other's shadow). The full measurement is taken whole along the ray and ŵ corrected
        // by 1/(nT) of it, the 15 µm/s that made the error, so the second coast runs on the
        // right velocity: measured 0.1 µm off at worst, bound 3 µm. With gain L₂ (as if
        // the 60 µm were one tick's error) ŵ was kicked by ~375 µm/s and the second coast
        // ended 0.7 mm off.
        let step = |k| if k >= 200 { 15e-6 } else { 0.0 };
        let coast = run_hidden(step, |_| 0.0, |k| (200..300).contains(&k), |k| k == 299);
        assert!((coast - 60e-6).abs() < 5e-6, "{coast}");
        let hidden = |k| (200..300).contains(&k) || (301..351).contains(&k);
        let worst = run_hidden(step, |_| 0.0, hidden, |k| (301..351).contains(&k));
        assert!(worst < 3e-6, "{worst}");
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(Luenberger::new(0.0, 1.0, 0.5).is_err());
        assert!(Luenberger::new(0.04, -1.0, 0.5).is_err());
        assert!(Luenberger::new(0.04, 1.0, 1.0).is_err());
        assert!(Luenberger::new(0.04, 1.0, f64::NAN).is_err());
    }
}
