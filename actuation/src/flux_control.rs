//! The six-input-six-output Hall-sensor flux controller of 000 III.A.
//!
//! **Plant.** 000:(7): `H(s) = ω²/(s² + c s + ω²) · B` from the six amplifier currents to the six
//! Hall-sensor voltages, with `ω² = 1.4848e7 s⁻²`, `c = 8187.7 s⁻¹` and the measured coupling
//! matrix `B` (V/A). [`ZohModel::exact`] derives its exact zero-order-hold discretisation
//! `H(z⁻¹) = (1 − z⁻¹) Z{H(s)/s}` for any sample time from the state-space form
//! `ẋ = A x + [0 ω²]ᵀ u`, `y = x₁`: `Φ = e^{AT}`, `Γ = ∫₀ᵀ e^{As} ds [0 ω²]ᵀ` (one 3×3 matrix
//! exponential), giving `H(z⁻¹) = z⁻¹ k (1 + b z⁻¹)/(1 + a₁ z⁻¹ + a₂ z⁻²)` with `a₁ = −tr Φ`,
//! `a₂ = det Φ`, `k = Γ₁`, `k b = Φ₁₂ Γ₂ − Φ₂₂ Γ₁`: the difference equation 000:(9).
//! At 100 kHz this is 000:(8) (pinned in a test).
//!
//! **Control law.** Ringing-pole-free feedback 000:(10)–(11), decoupled augmented disturbance
//! estimator 000:(15) with the gains 000:(17) placing all four eigenvalues of the error
//! dynamics 000:(16) at `λ_e`, the disturbance conversion back to the input 000:(18), and the
//! prefilter 000:(20) with `d` preview steps. The closed loop from `v_d` to `v_m` is 000:(21)
//! with its left side read as `v_m[k]` (see below).
//!
//! **Paper typos resolved here (each pinned by a test):**
//! * 000:(17) `ℓ₄` needs a leading minus; as printed, (16) has an eigenvalue outside the unit
//!   circle.
//! * 000:(14) prints `−k e_w2`; (13) and (16) have `−k b e_w2`, which is what the estimator uses.
//! * 000:(21): the left side is `v_m[k]`, not `v_m[k+1]`: (19) times (20) is
//!   `z^{d−1}(b + (1+b²)z⁻¹ + b z⁻²)/(1+b)²`, so the response is
//!   `e^{j(d−2)θ}(1 + 2b cos θ + b²)/(1+b)²` as the paper's text says.
//! * 000:(8): the exact ZOH gain is `k = 7.2246e-4`; the printed 7.2126e-4 is the value that
//!   gives unity DC gain with the poles and zero rounded to four digits. We use the exact set
//!   everywhere (unity DC gain to machine precision).

use nalgebra::{Matrix2, Matrix3, Matrix6, SVector, Vector2};

use crate::ActuationError;

/// Six-channel vector (voltages in V or currents in A).
pub type Vec6 = SVector<f64, 6>;

/// The continuous second-order flux dynamics `ω²/(s² + c s + ω²)` of 000:(7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SecondOrderPlant {
    /// `ω²`, s⁻² (000:(7): 1.4848e7).
    pub omega_sq_per_s2: f64,
    /// Damping coefficient `c = 2ζω`, s⁻¹ (000:(7): 8187.7).
    pub damping_per_s: f64,
}

impl SecondOrderPlant {
    /// The fitted plant of 000:(7).
    pub const PAPER_000: Self = Self {
        omega_sq_per_s2: 1.4848e7,
        damping_per_s: 8.1877e3,
    };

    /// Continuous frequency response at `f_hz`.
    pub fn response(&self, f_hz: f64) -> (f64, f64) {
        let w = 2.0 * std::f64::consts::PI * f_hz;
        let re = self.omega_sq_per_s2 - w * w;
        let im = self.damping_per_s * w;
        let den = re * re + im * im;
        // ω²/(re + j im)
        (
            self.omega_sq_per_s2 * re / den,
            -self.omega_sq_per_s2 * im / den,
        )
    }
}

/// The exact ZOH discrete model 000:(8)/(9) of a [`SecondOrderPlant`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZohModel {
    /// Sample time Δt, s.
    pub dt_s: f64,
    /// `a₁` of 000:(9) (denominator `1 + a₁ z⁻¹ + a₂ z⁻²`).
    pub a1: f64,
    /// `a₂` of 000:(9).
    pub a2: f64,
    /// Gain `k` of 000:(8)/(9).
    pub k: f64,
    /// Zero `−b` of 000:(8): numerator `1 + b z⁻¹`.
    pub b: f64,
    /// The state transition `Φ = e^{AT}` (x = [y, ẏ]).
    pub phi: Matrix2<f64>,
    /// The input vector `Γ`.
    pub gamma: Vector2<f64>,
}

/// `e^M` by scaling and squaring with a 20-term Taylor series (M small after scaling).
fn expm3(m: &Matrix3<f64>) -> Matrix3<f64> {
    let norm = m.abs().row_sum().max();
    let squarings = if norm > 0.5 {
        (norm / 0.5).log2().ceil() as i32
    } else {
        0
    };
    let a = m / 2f64.powi(squarings);
    let mut term = Matrix3::identity();
    let mut sum = Matrix3::identity();
    for n in 1..=20 {
        term = term * a / n as f64;
        sum += term;
    }
    for _ in 0..squarings {
        sum = sum * sum;
    }
    sum
}

impl ZohModel {
    /// The exact ZOH model of `plant` sampled every `dt_s` seconds.
    pub fn exact(plant: SecondOrderPlant, dt_s: f64) -> Result<Self, ActuationError> {
        for (name, v) in [
            ("dt_s", dt_s),
            ("omega_sq_per_s2", plant.omega_sq_per_s2),
            ("damping_per_s", plant.damping_per_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ActuationError::BadParameter {
                    name,
                    value: v,
                    why: "must be finite and > 0",
                });
            }
        }
        let w2 = plant.omega_sq_per_s2;
        #[rustfmt::skip]
        let aug = Matrix3::new(
            0.0, 1.0, 0.0,
            -w2, -plant.damping_per_s, w2,
            0.0, 0.0, 0.0,
        ) * dt_s;
        let e = expm3(&aug);
        let phi = Matrix2::new(e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]);
        let gamma = Vector2::new(e[(0, 2)], e[(1, 2)]);
        let k = gamma[0];
        let b = (phi[(0, 1)] * gamma[1] - phi[(1, 1)] * gamma[0]) / k;
        Ok(Self {
            dt_s,
            a1: -phi.trace(),
            a2: phi.determinant(),
            k,
            b,
            phi,
            gamma,
        })
    }

    /// The two discrete poles (roots of `z² + a₁ z + a₂`), largest first; complex poles are
    /// returned as their real parts.
    pub fn poles(&self) -> [f64; 2] {
        let disc = self.a1 * self.a1 - 4.0 * self.a2;
        let s = disc.max(0.0).sqrt();
        [(-self.a1 + s) / 2.0, (-self.a1 - s) / 2.0]
    }

    /// DC gain `k (1 + b)/(1 + a₁ + a₂)` (1 for a plant with unity static gain).
    pub fn dc_gain(&self) -> f64 {
        self.k * (1.0 + self.b) / (1.0 + self.a1 + self.a2)
    }
}

/// `λ = exp(−2π f Δt)`: the discrete pole of a first-order loop with bandwidth `f_hz`
/// (000 III.C: 3200 Hz → 0.8179, 16 kHz → 0.3659 at 100 kHz).
pub fn pole_from_bandwidth(f_hz: f64, dt_s: f64) -> f64 {
    (-2.0 * std::f64::consts::PI * f_hz * dt_s).exp()
}

/// The scalar design of 000:(10)–(11), (17), (20): everything but the coupling matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FluxLoopDesign {
    /// The plant's discrete model.
    pub zoh: ZohModel,
    /// Reference error pole `λ_c` of 000:(10).
    pub lambda_c: f64,
    /// Estimator pole `λ_e` of 000:(17).
    pub lambda_e: f64,
    /// Preview steps `d` of 000:(20).
    pub preview: usize,
    /// `b₁ = (1 − λ_c) b/(1 + b)` (000:(10)).
    pub b1: f64,
    /// `k_u = (1 − λ_c)/((1 + b) k)` (000:(11)).
    pub ku: f64,
    /// Estimator gains ℓ₁..ℓ₄ of 000:(17), with ℓ₄'s sign corrected.
    pub gains: [f64; 4],
}

impl FluxLoopDesign {
    /// Design the loop for `zoh` with poles `λ_c`, `λ_e` in [0, 1) and `preview` steps.
    pub fn new(
        zoh: ZohModel,
        lambda_c: f64,
        lambda_e: f64,
        preview: usize,
    ) -> Result<Self, ActuationError> {
        for (name, v) in [("lambda_c", lambda_c), ("lambda_e", lambda_e)] {
            if !(v.is_finite() && (0.0..1.0).contains(&v)) {
                return Err(ActuationError::BadParameter {
                    name,
                    value: v,
                    why: "a discrete pole must be in [0, 1)",
                });
            }
        }
        if preview > 2 {
            return Err(ActuationError::BadParameter {
                name: "preview",
                value: preview as f64,
                why: "000:(20) is written for d <= 2 (d = 2 gives zero phase error)",
            });
        }
        let (k, b, le) = (zoh.k, zoh.b, lambda_e);
        let l1 = 2.0 + lambda_c - 4.0 * le;
        let l2 = (le - 1.0).powi(3) * (4.0 * b + le + 3.0) / (k * (b + 1.0).powi(2));
        let l3 = -(le - 1.0).powi(4) / (k * (b + 1.0));
        // 000:(17) prints ℓ₄ without the leading minus; see the module docs.
        let l4 = -(le.powi(4) + 4.0 * b * le.powi(3) + 6.0 * b * b * le * le
            - 4.0 * b * (2.0 * b + 1.0) * le
            + 3.0 * b * b
            + 2.0 * b)
            / (b * k * (b + 1.0).powi(2));
        Ok(Self {
            zoh,
            lambda_c,
            lambda_e,
            preview,
            b1: (1.0 - lambda_c) * b / (1.0 + b),
            ku: (1.0 - lambda_c) / ((1.0 + b) * k),
            gains: [l1, l2, l3, l4],
        })
    }

    /// The paper's loop: 000:(7) at 100 kHz, `λ_c` at 3200 Hz, `λ_e` at 16 kHz (000 III.C).
    pub fn paper_000(preview: usize) -> Self {
        let dt = 1e-5;
        let zoh = ZohModel::exact(SecondOrderPlant::PAPER_000, dt).expect("valid plant");
        Self::new(
            zoh,
            pole_from_bandwidth(3200.0, dt),
            pole_from_bandwidth(16000.0, dt),
            preview,
        )
        .expect("valid poles")
    }

    /// The estimation-error matrix of 000:(16) for these gains.
    pub fn error_matrix(&self) -> nalgebra::Matrix4<f64> {
        let [l1, l2, l3, l4] = self.gains;
        let (k, b) = (self.zoh.k, self.zoh.b);
        #[rustfmt::skip]
        let m = nalgebra::Matrix4::new(
            self.lambda_c - l1, -k, 0.0, -k * b,
            -l2, 1.0, 1.0, 0.0,
            -l3, 0.0, 1.0, 0.0,
            -l4, 1.0, 0.0, 0.0,
        );
        m
    }

    /// Theoretical closed-loop response from `v_d` to `v_m` at `f_hz`, estimation error ignored:
    /// 000:(21) (left side `v_m[k]`), `e^{j(d−2)θ}(1 + 2b cos θ + b²)/(1+b)²`, `θ = 2π f Δt`.
    /// Returns (magnitude, phase in degrees). The same for every pole; coupling is zero.
    pub fn theoretical_response(&self, f_hz: f64) -> (f64, f64) {
        let b = self.zoh.b;
        let theta = 2.0 * std::f64::consts::PI * f_hz * self.zoh.dt_s;
        let mag = (1.0 + 2.0 * b * theta.cos() + b * b) / (1.0 + b).powi(2);
        let phase = (self.preview as f64 - 2.0) * theta;
        (mag, phase.to_degrees())
    }
}

/// The six-channel controller: prefilter 000:(20), estimator 000:(15), feedback 000:(11),
/// disturbance compensation 000:(18), `u[k] = û_fb[k] − ŵ[k]`.
///
/// One [`FluxController::step`] is one 100 kHz sample: it takes the desired voltages `d` steps
/// ahead, `v_d[k + d]`, and the measured Hall voltages `v_m[k]`, and returns the amplifier
/// command `u[k]` (A).
#[derive(Debug, Clone)]
pub struct FluxController {
    design: FluxLoopDesign,
    b_inv: Matrix6<f64>,
    /// v_d[k+d], v_d[k+d−1], v_d[k+d−2].
    vd: [Vec6; 3],
    /// v_df[k], v_df[k−1], v_df[k−2].
    vdf: [Vec6; 3],
    /// δv̂[k], δv̂[k−1], δv̂[k−2].
    dv_hat: [Vec6; 3],
    w1_hat: [Vec6; 3],
    dw_hat: Vec6,
    w2_hat: Vec6,
    /// Innovation δv − δv̂ of the previous step.
    innovation: Vec6,
    /// û_fb[k−1], û_fb[k−2].
    ufb: [Vec6; 2],
    /// ŵ[k−1], ŵ[k−2].
    w_hat: [Vec6; 2],
    started: bool,
}

impl FluxController {
    /// A controller for the coupling matrix `b` (V/A) with the scalar `design`.
    pub fn new(design: FluxLoopDesign, b: &Matrix6<f64>) -> Result<Self, ActuationError> {
        let b_inv = b.try_inverse().ok_or(ActuationError::BadParameter {
            name: "coupling matrix B",
            value: b.determinant(),
            why: "must be invertible (000:(11) uses B⁻¹)",
        })?;
        if !b_inv.iter().all(|v| v.is_finite()) {
            return Err(ActuationError::BadParameter {
                name: "coupling matrix B",
                value: f64::NAN,
                why: "contains non-finite entries",
            });
        }
        let z = Vec6::zeros();
        Ok(Self {
            design,
            b_inv,
            vd: [z; 3],
            vdf: [z; 3],
            dv_hat: [z; 3],
            w1_hat: [z; 3],
            dw_hat: z,
            w2_hat: z,
            innovation: z,
            ufb: [z; 2],
            w_hat: [z; 2],
            started: false,
        })
    }

    /// The scalar design.
    pub fn design(&self) -> &FluxLoopDesign {
        &self.design
    }

    /// The latest disturbance estimate ŵ (A, at the plant input).
    pub fn disturbance_estimate(&self) -> Vec6 {
        self.w_hat[0]
    }

    /// Prime the reference history with a constant `v_d` (no step transient at start-up).
    pub fn prime_reference(&mut self, v_d: &Vec6) {
        self.vd = [*v_d; 3];
        self.vdf = [*v_d; 3];
        self.started = true;
    }

    /// One sample: `v_d_ahead = v_d[k + d]`, `v_m = v_m[k]` (V); returns `u[k]` (A).
    pub fn step(&mut self, v_d_ahead: &Vec6, v_m: &Vec6) -> Vec6 {
        if !self.started {
            self.prime_reference(&Vec6::zeros());
        }
        let d = self.design;
        let (a1, a2, b) = (d.zoh.a1, d.zoh.a2, d.zoh.b);
        let lc = d.lambda_c;
        // Prefilter 000:(20).
        self.vd = [*v_d_ahead, self.vd[0], self.vd[1]];
        let vdf = (self.vd[0] * b + self.vd[1] * (1.0 - b * lc) - self.vd[2] * lc)
            / ((1.0 - lc) * (1.0 + b));
        self.vdf = [vdf, self.vdf[0], self.vdf[1]];
        let dvdf = self.vdf[0] - self.vdf[1] * (1.0 - d.b1) - self.vdf[2] * d.b1;
        // Estimator time update 000:(15) from k−1 to k with the innovation of k−1.
        let [l1, l2, l3, l4] = d.gains;
        let e = self.innovation;
        let dv_new = self.dv_hat[0] * lc + dvdf + e * l1;
        let w1_new = self.w1_hat[0] + self.dw_hat + e * l2;
        let dw_new = self.dw_hat + e * l3;
        let w2_new = self.w1_hat[0] + e * l4;
        self.dv_hat = [dv_new, self.dv_hat[0], self.dv_hat[1]];
        self.w1_hat = [w1_new, self.w1_hat[0], self.w1_hat[1]];
        self.dw_hat = dw_new;
        self.w2_hat = w2_new;
        // Innovation of k: δv[k] = v_df[k] − v_m[k].
        self.innovation = (self.vdf[0] - v_m) - self.dv_hat[0];
        // Feedback 000:(11) with δv̂.
        let ufb = self.ufb[0] * (1.0 - d.b1)
            + self.ufb[1] * d.b1
            + self.b_inv * (self.dv_hat[0] + self.dv_hat[1] * a1 + self.dv_hat[2] * a2) * d.ku;
        // Inverse conversion 000:(18).
        let w_hat = self.w_hat[0] * (1.0 - d.b1)
            + self.w_hat[1] * d.b1
            + self.b_inv * (self.w1_hat[0] + self.w1_hat[1] * a1 + self.w1_hat[2] * a2);
        self.ufb = [ufb, self.ufb[0]];
        self.w_hat = [w_hat, self.w_hat[0]];
        ufb - w_hat
    }

    /// The ŵ₂ estimate of 000:(15) (it never reaches `u`; kept for inspection).
    pub fn w2_estimate(&self) -> Vec6 {
        self.w2_hat
    }
}

/// The exact discrete plant 000:(9) with coupling `B` and an additive input disturbance `w`:
/// `v[k+1] = −a₁ v[k] − a₂ v[k−1] + k B (u[k] + b u[k−1] + w[k])`.
#[derive(Debug, Clone)]
pub struct DiscreteFluxPlant {
    zoh: ZohModel,
    b: Matrix6<f64>,
    v: [Vec6; 2],
    u_prev: Vec6,
}

impl DiscreteFluxPlant {
    /// At rest.
    pub fn new(zoh: ZohModel, b: Matrix6<f64>) -> Self {
        Self {
            zoh,
            b,
            v: [Vec6::zeros(); 2],
            u_prev: Vec6::zeros(),
        }
    }

    /// The current output `v[k]`.
    pub fn output(&self) -> Vec6 {
        self.v[0]
    }

    /// Apply `u[k]` with disturbance `w[k]` and advance to `k + 1`; returns `v[k+1]`.
    pub fn advance(&mut self, u: &Vec6, w: &Vec6) -> Vec6 {
        let z = &self.zoh;
        let next =
            -self.v[0] * z.a1 - self.v[1] * z.a2 + self.b * (u + self.u_prev * z.b + w) * z.k;
        self.v = [next, self.v[0]];
        self.u_prev = *u;
        next
    }
}

/// 000:(7)'s measured coupling matrix B (V/A), rows: sensor, columns: coil.
#[rustfmt::skip]
pub const B_PAPER_000: [[f64; 6]; 6] = [
    [0.2816, -0.0052, -0.0406, -0.0305, -0.0316, -0.0505],
    [-0.0111, 0.2659, -0.0423, -0.0666, -0.0756, -0.0346],
    [-0.0470, -0.0332, 0.2795, -0.0064, -0.0237, -0.0550],
    [-0.0308, -0.0646, -0.0129, 0.2348, -0.0833, -0.0193],
    [-0.0411, -0.0661, -0.0217, -0.0760, 0.2537, -0.0118],
    [-0.0477, -0.0208, -0.0402, -0.0250, -0.0056, 0.2302],
];

/// [`B_PAPER_000`] as a matrix.
pub fn b_paper_000() -> Matrix6<f64> {
    Matrix6::from_fn(|r, c| B_PAPER_000[r][c])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    #[test]
    fn zoh_at_100_khz_reproduces_000_eq8() {
        let z = ZohModel::exact(SecondOrderPlant::PAPER_000, 1e-5).unwrap();
        let [p1, p2] = z.poles();
        // Four significant digits of 000:(8): poles 0.9733, 0.9467, zero −0.9731.
        assert!((p1 - 0.9733).abs() < 5e-5, "{p1}");
        assert!((p2 - 0.9467).abs() < 5e-5, "{p2}");
        assert!((z.b - 0.9731).abs() < 5e-5, "{}", z.b);
        // The exact gain is 7.2246e-4 (the printed 7.2126e-4 is a rounding artefact, see the
        // module docs): pin ours to 4 digits and show the printed one is what unity DC gain
        // gives with the rounded poles and zero.
        assert!(rel(z.k, 7.2246e-4) < 1e-4, "{}", z.k);
        let k_rounded = (1.0 - 0.9733) * (1.0 - 0.9467) / (1.0 + 0.9731);
        assert!(rel(k_rounded, 7.2126e-4) < 1e-4, "{k_rounded}");
        assert!((z.dc_gain() - 1.0).abs() < 1e-12, "{}", z.dc_gain());
    }

    #[test]
    fn zoh_matches_the_continuous_step_response() {
        // A unit step through Φ, Γ equals the analytic overdamped step response at every sample.
        let p = SecondOrderPlant::PAPER_000;
        let dt = 1e-5;
        let z = ZohModel::exact(p, dt).unwrap();
        let disc = (p.damping_per_s.powi(2) - 4.0 * p.omega_sq_per_s2).sqrt();
        let (s1, s2) = (
            (-p.damping_per_s + disc) / 2.0,
            (-p.damping_per_s - disc) / 2.0,
        );
        let mut x = Vector2::zeros();
        let mut y_diff = Vec::new();
        for n in 1..500 {
            x = z.phi * x + z.gamma;
            let t = n as f64 * dt;
            let y = 1.0 + (s2 * (s1 * t).exp() - s1 * (s2 * t).exp()) / (s1 - s2);
            y_diff.push((x[0] - y).abs());
        }
        assert!(y_diff.iter().cloned().fold(0.0, f64::max) < 1e-12);
        // And through the difference equation 000:(9).
        let mut plant = DiscreteFluxPlant::new(z, Matrix6::identity());
        let mut xs = Vector2::zeros();
        for _ in 0..200 {
            let v = plant.advance(&Vec6::from_element(1.0), &Vec6::zeros());
            xs = z.phi * xs + z.gamma;
            assert!((v[0] - xs[0]).abs() < 1e-12);
        }
    }

    #[test]
    fn bandwidth_poles_are_the_papers() {
        assert!((pole_from_bandwidth(3200.0, 1e-5) - 0.8179).abs() < 5e-5);
        assert!((pole_from_bandwidth(16000.0, 1e-5) - 0.3659).abs() < 5e-5);
    }

    fn char_poly(m: &nalgebra::Matrix4<f64>) -> [f64; 4] {
        // Faddeev–LeVerrier: det(zI − M) = z⁴ + c3 z³ + c2 z² + c1 z + c0.
        let mut mk = nalgebra::Matrix4::<f64>::zeros();
        let mut c = [0.0; 5];
        c[4] = 1.0;
        for k in 1..=4 {
            mk = m * mk + nalgebra::Matrix4::identity() * c[5 - k];
            c[4 - k] = -(m * mk).trace() / k as f64;
        }
        [c[3], c[2], c[1], c[0]]
    }

    #[test]
    fn estimator_error_dynamics_have_all_poles_at_lambda_e() {
        // 000:(16)-(17) with ℓ₄'s sign corrected: det(zI − A_e) = (z − λ_e)⁴.
        let d = FluxLoopDesign::paper_000(0);
        let le = d.lambda_e;
        let want = [-4.0 * le, 6.0 * le * le, -4.0 * le.powi(3), le.powi(4)];
        let got = char_poly(&d.error_matrix());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-9, "{got:?} vs {want:?}");
        }
        // With the printed sign of ℓ₄ the matrix has an eigenvalue outside the unit circle.
        let mut printed = d;
        printed.gains[3] = -d.gains[3];
        let eig = printed.error_matrix().complex_eigenvalues();
        assert!(eig.iter().any(|e| e.norm() > 1.0), "{eig:?}");
    }

    fn run_loop(
        design: FluxLoopDesign,
        steps: usize,
        vd: impl Fn(usize) -> Vec6,
        w: impl Fn(usize) -> Vec6,
    ) -> (Vec<Vec6>, Vec<Vec6>) {
        let b = b_paper_000();
        let mut plant = DiscreteFluxPlant::new(design.zoh, b);
        let mut ctl = FluxController::new(design, &b).unwrap();
        let mut out = Vec::with_capacity(steps);
        let mut us = Vec::with_capacity(steps);
        for k in 0..steps {
            let vm = plant.output();
            out.push(vm);
            let u = ctl.step(&vd(k + design.preview), &vm);
            us.push(u);
            plant.advance(&u, &w(k));
        }
        (out, us)
    }

    #[test]
    fn closed_loop_is_000_eq21_with_v_m_k_on_the_left() {
        // Random-ish reference on all six channels, no disturbance, exact plant and B:
        // v_m[k] = (b v_d[k+d−1] + (1+b²) v_d[k+d−2] + b v_d[k+d−3])/(1+b)² exactly.
        for preview in [0usize, 2] {
            let d = FluxLoopDesign::paper_000(preview);
            let b = d.zoh.b;
            let vd = |k: usize| {
                Vec6::from_fn(|i, _| ((k as f64) * 0.013 * (i + 1) as f64).sin() + 0.2 * i as f64)
            };
            let (out, _) = run_loop(
                d,
                3000,
                |k| if k >= 3 { vd(k) } else { Vec6::zeros() },
                |_| Vec6::zeros(),
            );
            let v = |k: isize| {
                if k >= 3 {
                    vd(k as usize)
                } else {
                    Vec6::zeros()
                }
            };
            let pd = preview as isize;
            for k in 10..3000isize {
                let want = (v(k + pd - 1) * b + v(k + pd - 2) * (1.0 + b * b) + v(k + pd - 3) * b)
                    / (1.0 + b).powi(2);
                let got = out[k as usize];
                assert!((got - want).abs().max() < 1e-9, "d={preview} k={k}");
                // As printed (v_m[k+1] on the left) the step is missed by one sample.
            }
        }
    }

    #[test]
    fn printed_000_eq21_misses_a_step_by_half() {
        // A unit step of v_d at k0 on channel 0 with d = 2. The loop (v_m[k] on the left of (21))
        // gives b/(1+b)² ≈ 0.25 at k0 − 1, (1+b+b²)/(1+b)² ≈ 0.75 at k0 and 1 at k0 + 1: a
        // zero-phase, centred step. The printed v_m[k+1] would give 0.25 at k0, half a step
        // below what the loop does.
        let d = FluxLoopDesign::paper_000(2);
        let k0 = 50;
        let (out, _) = run_loop(
            d,
            200,
            |k| Vec6::from_fn(|i, _| if i == 0 && k >= k0 { 1.0 } else { 0.0 }),
            |_| Vec6::zeros(),
        );
        let b = d.zoh.b;
        let first = b / (1.0 + b).powi(2);
        let second = (b + 1.0 + b * b) / (1.0 + b).powi(2);
        assert!(out[k0 - 2][0].abs() < 1e-12);
        assert!((out[k0 - 1][0] - first).abs() < 1e-12);
        assert!((out[k0][0] - second).abs() < 1e-12);
        assert!((out[k0 + 1][0] - 1.0).abs() < 1e-12);
        assert!(
            (out[k0][0] - first).abs() > 0.49,
            "printed (21) is half a step off at k0"
        );
    }

    #[test]
    fn constant_remanence_leaves_no_steady_state_error() {
        // A constant input disturbance (remanence) plus a constant reference: v_m → v_d and the
        // control converges to the compensating value; the integrators may drift together (the
        // loop's marginal mode), so the test looks at u and v_m, not at the estimator states.
        let d = FluxLoopDesign::paper_000(0);
        let w = Vec6::from_fn(|i, _| 0.05 * (i as f64 - 2.5));
        let target = Vec6::from_fn(|i, _| 0.3 * (i as f64 - 1.0));
        let (out, us) = run_loop(d, 4000, |_| target, |_| w);
        let last = out[3999];
        assert!((last - target).abs().max() < 1e-9, "{last:?}");
        // In 000:(9) w enters beside u but not beside b·u[k−1], so at DC
        // v = B(u + w/(1+b)) (the plant's static gain k(1+b)/(1+a₁+a₂) is 1): u = B⁻¹v − w/(1+b).
        let u_want = b_paper_000().try_inverse().unwrap() * target - w / (1.0 + d.zoh.b);
        assert!((us[3999] - u_want).abs().max() < 1e-8);
        assert!((us[3999] - us[3998]).abs().max() < 1e-12);
    }

    #[test]
    fn theoretical_response_pins_the_issue_numbers() {
        // d = 2: 0.6546 at 20 kHz, 0.707 at 18.2 kHz (the text's "0.707 at 20 kHz" is loose).
        let d2 = FluxLoopDesign::paper_000(2);
        assert!((d2.theoretical_response(20e3).0 - 0.6546).abs() < 5e-5);
        assert!((d2.theoretical_response(18.2e3).0 - std::f64::consts::FRAC_1_SQRT_2).abs() < 2e-3);
        assert!(d2.theoretical_response(1e3).1.abs() < 1e-12);
        // d = 0 at 4 kHz: 0.9843 and −28.8°.
        let d0 = FluxLoopDesign::paper_000(0);
        let (m, p) = d0.theoretical_response(4e3);
        assert!((m - 0.9843).abs() < 5e-5, "{m}");
        assert!((p + 28.8).abs() < 0.05, "{p}");
    }
}
