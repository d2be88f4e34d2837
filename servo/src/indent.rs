//! Interaction-force control of a probe indenting a sample, 000 IV.A–B, along one axis.
//!
//! Coordinates: `q` is the probe position along the indentation direction (the negative
//! surface normal; on the hexapole `q = −z`), forces are positive along `q`, and the sample's
//! elastic force `f_E ≥ 0` pushes back. Per tick k (000 IV.A):
//!
//! * **motion** 000:(24): `q[k+1] = q[k] + a_z[k] (f_m[k] − f_E[k] + f_T[k])` with the
//!   indentation gain `a_z` of 000:(25) (`Δt/γ` in free medium, much smaller in contact);
//! * **deformation predictor** 000:(26): `q_I[k+1] = q_I[k] + â_z[k] (f_Id[k] − f̂_E[k])`;
//! * **motion stabiliser**: `f_d[k] = f_Id[k] + k_p δq_m[k]`, `δq_m[k] = q_I[k−2] − q_m[k]`
//!   (the measurement `q_m[k] = q[k−2] + n[k]` is two ticks old, 001:(17)); the force error
//!   `f_d − f_Id = k_p δq_m` is what 000 Fig.12 shows;
//! * **estimator** 000:(30)–(34): an extended Kalman filter of the seven states
//!   `x = [δq₁, δq₂, δq₃, f_E, s, a_z, δa_z]` (`δq₁ = δq[k−2]`, `δq₂ = δq[k−1]`, `δq₃ = δq[k]`
//!   with `δq = q_I − q`), measurements `y = [δq_m, a_z[k−2] measured]` and
//!   `H = [e₁ᵀ; e₆ᵀ]` (000:(31)); the mean follows (32), the covariance the Jacobian (34).
//!   With the relaxation model below an eighth state, the force offset `u`, is appended, and
//!   a ninth, the gain's force exponent `m`: the sixth state is then the gain's level
//!   (item 5).
//!
//! **The sign of 000:(28).** From (26) and (27),
//! `δq[k+1] = δq[k] − â k_p δq[k−2] − f̂_D e_a + â e_fE − a r` with `e_fE = f_E − f̂_E`: the elastic-force error enters with `+â`, not the
//! printed `−â` (a larger true force than estimated holds the probe back, so the predicted
//! deformation runs ahead and δq grows). Row 3 of 000:(34) is therefore
//! `[−â k_p, 0, 1, +â, 0, −f̂_D, 0]` ([`transition_matrix`]); with the printed sign the filter
//! diverges even without noise (test `printed_sign_of_28_diverges_even_without_noise`).
//!
//! **The estimator's model, where it departs from 000** ([`ElasticModel`]; why each part is
//! there, the figures and what was tried instead: `docs/indentation.md`).
//!
//! 1. *f_E driven by the commanded force.* Instead of 000:(30)'s double integrator
//!    ([`ElasticModel::Paper`]), [`ElasticModel::Relaxation`] propagates the elastic force
//!    through the sample's own mechanics (000:(22)–(24)):
//!    `f_E[k+1] − f_E[k] = β (f_m[k] − f_E[k] + f_T[k])`, with the relaxation fraction
//!    `β = k_s a_z = 1 − exp(−k_z Δt/γ_z)` per tick as the state `s`, a slow random walk.
//! 2. *Prediction with the deterministic elastic force.* The predictor (26) uses the force at
//!    the *expected* deformation, `f̂_E + k̂_s δq̂₃` with `k̂_s = β̂/â_z`, not f̂_E, which
//!    carries the probe's thermal excursions.
//! 3. *A force offset u.* An eighth state, a random walk ([`IndentConfig::offset_walk_n`])
//!    added to each tick's relaxation, `f_E' = f_E + β (f_d − f_E) + u`, carries what the
//!    linear relaxation misses on a curved (Hertz) contact and the lag of β̂.
//! 4. *No rate for the gain.* 000:(30)'s δa_z has no walk and no prior
//!    ([`IndentConfig::gain_rate_walk`] 0): â is a random walk corrected by the a_z samples
//!    and the deterministic motion.
//! 5. *The gain's shape over the cycle.* In contact `a_z = β/k_s` (000:(25)); for a sphere
//!    pressed into an elastic surface (Hertz, `f = k_H δ^{3/2}`) the stiffness is a power of
//!    the force, `k_s = 3/2 k_H^{2/3} f^{1/3}`, so the estimator's gain is
//!    `â_z = a_ref (f̂_E/f_ref)^(−m)`: the level a_ref (the sixth state, the random walk of
//!    item 4, at the contact force f_ref) times a profile in the elastic force the filter
//!    already tracks, with m = 1/3 ([`IndentConfig::gain_exponent`]; 1/2 for a cone, 0 a
//!    linear spring). The a_z sample of tick k measures `a_ref g` with the profile g of the
//!    motion step it saw (three ticks back), the motion row of (34) gets `∂/∂a_ref = g ∂/∂â`,
//!    and the predictor (26) and the stabiliser's model use â at the present f̂_E, which the
//!    relaxation has propagated from the commanded force: the estimate has no structural
//!    delay (000 reports two ticks, from learning â from a_z[k−2] alone). A ninth state holds
//!    m, fixed by default ([`IndentConfig::gain_exponent_sd`] 0).
//!
//! **Free medium and contact.** Out of contact f_E = 0, β = 0 and a_z = Δt/γ are known; the
//! filter keeps them pinned (a loose f_E model in water reads the thermal force as elastic
//! force) and tracks only δq. Contact is detected from the motion: over the last 48 ticks the
//! measured probe moved less than 30 % of what the commanded forces move a free probe (a false
//! alarm needs a 3.3σ thermal excursion). At detection the expected deformation restarts at
//! the probe, f̂_E starts at the commanded force (the surface holds the probe), and f_E, β and
//! a_z get broad priors; the a_z samples below wait 48 ticks for the contact transient.
//!
//! **Measuring a_z from the random component** (000 IV.B says only that "the variance of the
//! random component is used to calculate a_z[k−2]"). For a probe held by a spring k and a
//! damper γ_z (a sampled Ornstein–Uhlenbeck process) the increment over one tick has variance
//! exactly `2 k_B T a_z` (a_z of 000:(25)): `2 (k_BT/k)(1 − e^{−kΔt/γ_z})`; the free-medium limit
//! is the Einstein `2DΔt`. The first difference of the measured motion error,
//! `d[k] = δq_m[k] − δq_m[k−1]`, is the negated increment `q[k−2] − q[k−3]` less the
//! predictor's own (deterministic) increment, plus the differenced measurement noise of
//! variance `2σ_n²`. Each tick therefore gives the sample `(d² − 2σ_n²)/(2 k_B T)` of
//! `a_z[k−2]` (the paper's index; in (24)'s it is the gain of the step from k−3 to k−2), of variance `2 (2k_BT â + 2σ_n²)² / (2k_BT)²` (d Gaussian); the Kalman filter
//! does the averaging, weighted by that variance, with the second-order model of a_z.
//! Samples beyond 4σ of *free-medium* motion are motion the model did not predict and are
//! dropped (gating on â's own spread, or a running variance over a window, fails:
//! `docs/indentation.md`). The filter also learns a_z from the deterministic motion
//! (the `−f̂_D` entry of (34)) exactly when the net force is large, which is when â matters.
//!
//! **Noise covariances.** `R = diag(σ_n², var of the a_z sample)`. The process noise is the
//! thermal force's kick on (δq₃, f_E): in the model the random motion per tick is
//! `q_r' = (1 − β) q_r + a f_T` and its stationary variance must be `k_BT/k_s`, which needs
//! `var(a f_T) = k_BT a (2 − β)` (2 k_BT Δt/γ free); the same kick moves the elastic force by
//! `β f_T` (relaxation model), so `Q = g gᵀ · k_BT(2 − β)/a + …` with `g = [0, 0, −a, β, 0, 0, 0]`,
//! plus `a² k_p² σ_n²` on δq₃ (000 IV.B) and small random walks for the model's slowly varying
//! parameters ([`IndentConfig`]).

use nalgebra::{SMatrix, SVector};

use magservo_core::constants::BOLTZMANN_J_PER_K;

/// The elastic force's process model in the estimator (module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElasticModel {
    /// 000:(30) as printed: `f_E` integrates a random-walk rate `δf_E`.
    Paper,
    /// `f_E` relaxes towards the applied force by the fraction β per tick (β estimated).
    Relaxation,
}

/// Settings of the interaction-force controller. SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndentConfig {
    /// Feedback gain k_p of the motion stabiliser, N/m.
    pub kp_n_per_m: f64,
    /// Servo tick Δt, s.
    pub dt_s: f64,
    /// Drag of the probe in the free medium γ, N·s/m (the free indentation gain is Δt/γ).
    pub drag_n_s_per_m: f64,
    /// Temperature, K.
    pub temperature_k: f64,
    /// Measurement noise σ_n of q, m.
    pub noise_m: f64,
    /// The elastic force's process model.
    pub model: ElasticModel,
    /// Random walk of f_E per tick (model error of the elastic force), N.
    pub elastic_walk_n: f64,
    /// Paper model: random walk of the elastic force's rate δf_E per tick, N.
    pub elastic_rate_walk_n: f64,
    /// Relaxation model: random walk of the relaxation fraction β per tick.
    pub relaxation_walk: f64,
    /// Random walk per tick of the gain's level a_ref (module doc, item 5; a_z itself when the
    /// exponent is 0), as a fraction of the free gain Δt/γ.
    pub gain_walk: f64,
    /// Random walk of δa_z per tick, as a fraction of the free gain Δt/γ (0 by default, and
    /// then δa_z stays 0: module doc, item 4).
    pub gain_rate_walk: f64,
    /// Relaxation model: random walk per tick of the force offset u, the elastic-force increment
    /// per tick that the linear relaxation misses (module doc), N.
    pub offset_walk_n: f64,
    /// Prior of the gain's force exponent m in `â_z = a_ref (f̂_E / f_ref)^(−m)` (module doc,
    /// item 5): 1/3 for a sphere on an elastic half-space (Hertz), 0 for a linear spring (and
    /// then, with [`IndentConfig::gain_exponent_sd`] 0, â is one random walk as in 000:(30)).
    pub gain_exponent: f64,
    /// Standard deviation of the exponent's prior at contact.
    pub gain_exponent_sd: f64,
    /// Random walk of the exponent per tick.
    pub gain_exponent_walk: f64,
    /// Sign of the elastic-force error in row 3 of 000:(34): +1 as derived (module doc); −1
    /// reproduces the printed 000:(28), kept so that a test can show its divergence.
    pub elastic_error_sign: f64,
}

impl IndentConfig {
    /// Defaults for a probe of drag `drag_n_s_per_m` at tick `dt_s`, gain `kp_n_per_m`, noise
    /// `noise_m`, with the relaxation model.
    pub fn new(
        kp_n_per_m: f64,
        dt_s: f64,
        drag_n_s_per_m: f64,
        temperature_k: f64,
        noise_m: f64,
    ) -> Self {
        Self {
            kp_n_per_m,
            dt_s,
            drag_n_s_per_m,
            temperature_k,
            noise_m,
            model: ElasticModel::Relaxation,
            elastic_walk_n: 0.02e-12,
            elastic_rate_walk_n: 0.05e-12,
            relaxation_walk: 2e-3,
            gain_walk: 2e-3,
            gain_rate_walk: 0.0,
            offset_walk_n: 0.02e-12,
            gain_exponent: 1.0 / 3.0,
            gain_exponent_sd: 0.0,
            gain_exponent_walk: 0.0,
            elastic_error_sign: 1.0,
        }
    }

    /// The free-medium indentation gain Δt/γ, m/N.
    pub fn free_gain_m_per_n(&self) -> f64 {
        self.dt_s / self.drag_n_s_per_m
    }

    fn validate(&self) -> Result<(), IndentError> {
        for (name, v) in [
            ("kp_n_per_m", self.kp_n_per_m),
            ("dt_s", self.dt_s),
            ("drag_n_s_per_m", self.drag_n_s_per_m),
            ("temperature_k", self.temperature_k),
            ("noise_m", self.noise_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(IndentError::BadParameter { name, value: v });
            }
        }
        for (name, v) in [
            ("elastic_walk_n", self.elastic_walk_n),
            ("elastic_rate_walk_n", self.elastic_rate_walk_n),
            ("relaxation_walk", self.relaxation_walk),
            ("gain_walk", self.gain_walk),
            ("gain_rate_walk", self.gain_rate_walk),
            ("offset_walk_n", self.offset_walk_n),
            ("gain_exponent_sd", self.gain_exponent_sd),
            ("gain_exponent_walk", self.gain_exponent_walk),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(IndentError::BadParameter { name, value: v });
            }
        }
        if !(0.0..=MAX_GAIN_EXPONENT).contains(&self.gain_exponent) {
            return Err(IndentError::BadParameter {
                name: "gain_exponent",
                value: self.gain_exponent,
            });
        }
        // In free medium the loop is 001:(17); keep the motion stabiliser inside the Jury bound.
        let loop_gain = self.kp_n_per_m * self.free_gain_m_per_n();
        if loop_gain >= (5f64.sqrt() - 1.0) / 2.0 {
            return Err(IndentError::Unstable { loop_gain });
        }
        Ok(())
    }
}

/// Errors of the interaction-force controller.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum IndentError {
    /// A setting is out of range.
    #[error("indentation controller: {name} = {value} is out of range")]
    BadParameter {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The stabiliser's free-medium loop gain k_p Δt/γ is above the Jury bound 001:(18).
    #[error("indentation controller: k_p dt/gamma = {loop_gain:.3} is above the Jury bound 0.618 of 001:(18)")]
    Unstable {
        /// k_p Δt/γ.
        loop_gain: f64,
    },
    /// A non-finite input or state.
    #[error("indentation controller at tick {tick}: {what} is not finite")]
    NotFinite {
        /// Tick.
        tick: u64,
        /// What.
        what: &'static str,
    },
}

/// The estimator's states: the seven of 000:(30), the relaxation's force offset u and the
/// gain's force exponent m (module doc, items 3 and 5), indexed by the names in [`st`].
const N: usize = 9;

/// Indices of the estimator's state vector, in 000:(30)'s order.
mod st {
    /// δq[k−2] = q_I − q two ticks back, m.
    pub const DQ1: usize = 0;
    /// δq[k−1], m.
    pub const DQ2: usize = 1;
    /// δq[k], m.
    pub const DQ3: usize = 2;
    /// The elastic force f_E, N.
    pub const F_E: usize = 3;
    /// s: δf_E (paper model, N per tick) or the relaxation β (relaxation model).
    pub const S: usize = 4;
    /// The gain a_z, m/N; with the gain profile its level a_ref at the contact force f_ref.
    pub const A_REF: usize = 5;
    /// The gain's rate δa_z, m/N per tick.
    pub const DA: usize = 6;
    /// The relaxation's force offset u, N per tick.
    pub const U: usize = 7;
    /// The gain's force exponent m.
    pub const M: usize = 8;
}
/// Largest force exponent of the gain (module doc, item 5).
pub const MAX_GAIN_EXPONENT: f64 = 1.0;
/// The gain profile's force is floored at this fraction of the contact force f_ref.
const PROFILE_FORCE_FLOOR: f64 = 0.5;
type M7 = SMatrix<f64, 7, 7>;
type M = SMatrix<f64, N, N>;
type V = SVector<f64, N>;

/// 000:(34) with the sign of the elastic-force error corrected (module doc), for the paper's
/// double-integrator f_E: the error dynamics' transition matrix at gain estimate `a_hat`,
/// feedback gain `kp` and estimated net force `f_d_hat` (f̂_D).
pub fn transition_matrix(a_hat: f64, kp: f64, f_d_hat: f64) -> SMatrix<f64, 7, 7> {
    transition_matrix_signed(a_hat, kp, f_d_hat, 1.0)
}

fn transition_matrix_signed(a_hat: f64, kp: f64, f_d_hat: f64, sign: f64) -> M7 {
    transition_full(a_hat, kp, f_d_hat, sign)
        .fixed_view::<7, 7>(0, 0)
        .into_owned()
}

/// [`transition_matrix_signed`] with the offset state u appended (identity row; the
/// relaxation model couples it into f_E in `step`).
fn transition_full(a_hat: f64, kp: f64, f_d_hat: f64, sign: f64) -> M {
    let mut f = M::zeros();
    f[(st::DQ1, st::DQ2)] = 1.0;
    f[(st::DQ2, st::DQ3)] = 1.0;
    f[(st::DQ3, st::DQ1)] = -a_hat * kp;
    f[(st::DQ3, st::DQ3)] = 1.0;
    f[(st::DQ3, st::F_E)] = sign * a_hat;
    f[(st::DQ3, st::A_REF)] = -f_d_hat;
    f[(st::F_E, st::F_E)] = 1.0;
    f[(st::F_E, st::S)] = 1.0;
    f[(st::S, st::S)] = 1.0;
    f[(st::A_REF, st::A_REF)] = 1.0;
    f[(st::A_REF, st::DA)] = 1.0;
    f[(st::DA, st::DA)] = 1.0;
    f[(st::U, st::U)] = 1.0;
    f[(st::M, st::M)] = 1.0;
    f
}

/// How `est` follows `truth` over indentation cycles: from the Fourier component of both at
/// the cycle's phases `theta` (rad; `ω t` of each sample), the lag of `est` behind `truth` in
/// ticks (`cycles_per_tick` = f Δt; negative: ahead) and the ratio of their amplitudes. A
/// fractional lag, defined at every frequency; the true gain's thermal jitter is not at the
/// cycle's frequency and averages out.
pub fn follow_at_cycle(
    est: &[f64],
    truth: &[f64],
    theta: &[f64],
    cycles_per_tick: f64,
) -> (f64, f64) {
    let component = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
        v.iter().zip(theta).fold((0.0, 0.0), |(re, im), (x, t)| {
            (re + (x - m) * t.cos(), im - (x - m) * t.sin())
        })
    };
    let (ce, ct) = (component(est), component(truth));
    let tau = 2.0 * std::f64::consts::PI;
    // Phase of truth minus phase of est, wrapped to (−π, π].
    let d = (ct.1.atan2(ct.0) - ce.1.atan2(ce.0)).rem_euclid(tau);
    let d = if d > std::f64::consts::PI { d - tau } else { d };
    (
        d / (tau * cycles_per_tick),
        ce.0.hypot(ce.1) / ct.0.hypot(ct.1),
    )
}

/// What the controller did in one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct IndentTick {
    /// Desired interaction force `f_Id[k]`, N.
    pub f_id_n: f64,
    /// Commanded force `f_d[k] = f_Id + k_p δq_m`, N.
    pub f_d_n: f64,
    /// Measured motion error `δq_m[k] = q_I[k−2] − q_m[k]`, m.
    pub dq_m: f64,
    /// Expected deformation `q_I[k]`, m.
    pub q_i_m: f64,
    /// Estimated elastic force `f̂_E[k]`, N.
    pub f_e_hat_n: f64,
    /// Estimated indentation gain `â_z[k]`, m/N.
    pub a_hat_m_per_n: f64,
    /// The a_z sample of this tick from the random component, m/N.
    pub a_sample_m_per_n: f64,
    /// Second state: δf̂_E (paper model, N) or β̂ (relaxation model).
    pub s_hat: f64,
    /// The gain's estimated force exponent m (module doc, item 5; 0 in free medium).
    pub gain_exponent: f64,
}

/// The interaction-force controller: predictor 000:(26), motion stabiliser and the Kalman
/// estimator 000:(30)–(34) (module doc).
#[derive(Debug, Clone)]
pub struct IndentController {
    cfg: IndentConfig,
    x: V,
    p: M,
    /// q_I[k−2], q_I[k−1], q_I[k].
    q_i: [f64; 3],
    /// δq_m[k−1].
    last_dq_m: Option<f64>,
    tick: u64,
    started: bool,
    /// Free medium (the sample states pinned at f_E = 0, k_s = 0, a_z = Δt/γ) or in contact.
    contact: bool,
    /// Contact detection: (measured position, commanded force) of the last ticks.
    history: std::collections::VecDeque<(f64, f64)>,
    /// Tick at which contact was detected.
    contact_tick: Option<u64>,
    /// The contact force f_ref at which the gain's level a_ref = `x[st::A_REF]` is defined, N.
    f_ref: f64,
    /// The gain profile `(g, ln(f̂_E/f_ref))` of the motion steps of ticks k−3, k−2, k−1
    /// (`â = a_ref g`): the a_z sample of tick k measures the first of them.
    profile: [(f64, f64); 3],
}

impl IndentController {
    /// A controller whose expected deformation starts at `q0_m` (the probe's measured position
    /// when control starts), in free medium (f̂_E = 0, â = Δt/γ).
    pub fn new(cfg: IndentConfig, q0_m: f64) -> Result<Self, IndentError> {
        cfg.validate()?;
        let a0 = cfg.free_gain_m_per_n();
        let mut x = V::zeros();
        x[st::A_REF] = a0;
        let s2 = cfg.noise_m.powi(2);
        let p = M::from_diagonal(&V::from_column_slice(&[
            s2,
            s2,
            s2,
            (0.1e-12f64).powi(2),
            match cfg.model {
                ElasticModel::Paper => (0.01e-12f64).powi(2),
                ElasticModel::Relaxation => (1e-4f64).powi(2),
            },
            (0.1 * a0).powi(2),
            (0.01 * a0).powi(2),
            0.0,
            0.0,
        ]));
        Ok(Self {
            cfg,
            x,
            p,
            q_i: [q0_m; 3],
            last_dq_m: None,
            tick: 0,
            started: false,
            contact: false,
            history: std::collections::VecDeque::new(),
            contact_tick: None,
            f_ref: 1e-12,
            profile: [(1.0, 0.0); 3],
        })
    }

    /// The settings.
    pub fn config(&self) -> &IndentConfig {
        &self.cfg
    }

    /// Estimated elastic force f̂_E, N.
    pub fn elastic_force_n(&self) -> f64 {
        self.x[st::F_E]
    }

    /// Estimated indentation gain â_z = a_ref (f̂_E/f_ref)^(−m), m/N (module doc, item 5).
    pub fn gain_m_per_n(&self) -> f64 {
        self.x[st::A_REF] * self.profile_at(self.x[st::F_E]).0
    }

    /// The estimated force exponent m of the gain (module doc, item 5; 0 in free medium).
    pub fn gain_exponent(&self) -> f64 {
        self.x[st::M]
    }

    /// Relaxation model: the estimated contact stiffness k̂_s = β̂/â_z, N/m (None for the paper
    /// model).
    pub fn stiffness_n_per_m(&self) -> Option<f64> {
        (self.cfg.model == ElasticModel::Relaxation).then(|| self.x[st::S] / self.gain_m_per_n())
    }

    /// The gain's force factor `g = (f/f_ref)^(−m)` at elastic force `f_e` and `ln(f/f_ref)`
    /// (the force floored at half the contact force); 1 and 0 in free medium.
    fn profile_at(&self, f_e: f64) -> (f64, f64) {
        if !self.contact {
            return (1.0, 0.0);
        }
        let l = (f_e.max(PROFILE_FORCE_FLOOR * self.f_ref) / self.f_ref).ln();
        ((-self.x[st::M] * l).exp(), l)
    }

    /// One tick: `q_m` is the measured position `q_m[k]` (two ticks old), `f_id_n` the desired
    /// interaction force `f_Id[k]`. Returns the force to command, `f_d[k]`.
    pub fn step(&mut self, q_m: f64, f_id_n: f64) -> Result<IndentTick, IndentError> {
        let tick = self.tick;
        if !q_m.is_finite() {
            return Err(IndentError::NotFinite {
                tick,
                what: "the measured position",
            });
        }
        if !f_id_n.is_finite() {
            return Err(IndentError::NotFinite {
                tick,
                what: "the desired force",
            });
        }
        if !self.started {
            // The expected deformation starts where the probe is seen.
            self.q_i = [q_m; 3];
            self.started = true;
        }
        let c = self.cfg;
        let kt = BOLTZMANN_J_PER_K * c.temperature_k;
        let a_free = c.free_gain_m_per_n();
        let s2 = c.noise_m.powi(2);
        let dq_m = self.q_i[0] - q_m;

        // ---- update with y = [δq_m, a_z sample] (000:(31)) ----
        // The sample measures the gain of the motion step three ticks back (the increment
        // q[k−2] − q[k−3] of (24)), a_ref g there.
        let (g_s, l_s) = self.profile[0];
        let a_prior = (self.x[st::A_REF] * g_s).max(1e-3 * a_free);
        let mut a_sample = f64::NAN;
        if let Some(prev) = self.last_dq_m {
            // The random component: the tick's increment of the measured motion error. (Its
            // deterministic part, the predictor's error, is small while the filter tracks;
            // subtracting the filter's own estimate of it would correlate the sample with
            // the measurement noise that estimate has absorbed.)
            let d = dq_m - prev;
            let var_d = 2.0 * kt * a_prior + 2.0 * s2;
            // A sample beyond 4σ of free-medium motion is motion the model did not predict
            // (contact, release), not thermal motion, and is not used. (The gate must not use
            // â itself: gating on â's own spread rejects the large samples of an
            // underestimated gain and drives it further down.)
            let var_free = 2.0 * kt * a_free + 2.0 * s2;
            let settled = self.contact_tick.is_none_or(|t| tick > t + 48);
            if d * d < 16.0 * var_free && settled {
                a_sample = (d * d - 2.0 * s2) / (2.0 * kt);
                let r_a = 2.0 * var_d * var_d / (2.0 * kt).powi(2);
                // h = ∂(a_ref g)/∂x: g on a_ref, −a_ref g ln(f/f_ref) on m.
                let mut h = V::zeros();
                h[st::A_REF] = g_s;
                h[st::M] = -self.x[st::A_REF] * g_s * l_s;
                let innov = a_sample - self.x[st::A_REF] * g_s;
                self.update(&h, innov, |j| matches!(j, 5 | 6 | 8), r_a);
            }
        }
        let mut h = V::zeros();
        h[st::DQ1] = 1.0;
        self.update(&h, dq_m - self.x[st::DQ1], |_| true, s2);
        self.last_dq_m = Some(dq_m);
        // Physical ranges: the gain is positive and at most the free one; 0 ≤ β < 1; the
        // exponent in [0, MAX_GAIN_EXPONENT].
        self.x[st::M] = self.x[st::M].clamp(0.0, MAX_GAIN_EXPONENT);
        let g = self.profile_at(self.x[st::F_E]).0;
        self.x[st::A_REF] = self.x[st::A_REF].clamp(1e-3 * a_free / g, 1.5 * a_free / g);
        if c.model == ElasticModel::Relaxation {
            // 0 ≤ β = k_s a_z = 1 − exp(−k_z Δt/γ_z) < 1 (000:(25)).
            self.x[st::S] = self.x[st::S].clamp(0.0, 0.999);
        }
        if !self.contact {
            self.pin_free();
        }
        if !self.x.iter().all(|v| v.is_finite()) {
            return Err(IndentError::NotFinite {
                tick,
                what: "the estimator state",
            });
        }

        // ---- control ----
        let a_hat = self.gain_m_per_n();
        let f_e_hat = self.x[st::F_E];
        let f_d = f_id_n + c.kp_n_per_m * dq_m;
        let out = IndentTick {
            f_id_n,
            f_d_n: f_d,
            dq_m,
            q_i_m: self.q_i[2],
            f_e_hat_n: f_e_hat,
            a_hat_m_per_n: a_hat,
            a_sample_m_per_n: a_sample,
            s_hat: self.x[st::S],
            gain_exponent: self.x[st::M],
        };
        self.detect_contact(q_m, f_d);
        let (g, l) = self.profile_at(self.x[st::F_E]);
        let (a_hat, f_e_hat) = (self.x[st::A_REF] * g, self.x[st::F_E]);
        self.profile = [self.profile[1], self.profile[2], (g, l)];
        // The predictor's elastic force is the deterministic one, at the expected deformation:
        // relaxation model, f̂_E is the force at the probe, which the contact stiffness
        // k̂_s = β̂/â carries over the estimated motion error δq̂₃ = q_I − q (module doc).
        let f_e_pred = match c.model {
            ElasticModel::Paper => f_e_hat,
            ElasticModel::Relaxation => f_e_hat + self.x[st::S] / a_hat * self.x[st::DQ3],
        };
        // Predictor 000:(26).
        let q_next = self.q_i[2] + a_hat * (f_id_n - f_e_pred);
        self.q_i = [self.q_i[1], self.q_i[2], q_next];

        // ---- predict (000:(32)–(34)) ----
        let f_d_hat = c.kp_n_per_m * self.x[st::DQ1] + f_id_n - f_e_hat;
        let mut f = transition_full(a_hat, c.kp_n_per_m, f_d_hat, c.elastic_error_sign);
        // The motion's sensitivity to the level a_ref is g times that to â (the profile g
        // is taken as known here: the exponent learns from the a_z samples only).
        f[(st::DQ3, st::A_REF)] *= g;
        let mut x = f * self.x;
        // The linear rows of (34) evaluated at the estimate: the known-input terms cancel
        // (δq₃' = δq₃ − â k_p δq₁), so `f * x` is the mean except rows 3–5 below.
        x[st::DQ3] =
            self.x[st::DQ3] - a_hat * c.kp_n_per_m * self.x[st::DQ1] + a_hat * (f_e_hat - f_e_pred);
        let mut beta = 0.0;
        if c.model == ElasticModel::Relaxation {
            // f_E relaxes towards the applied force by β per tick (module doc).
            beta = self.x[st::S];
            f[(st::F_E, st::F_E)] = 1.0 - beta;
            f[(st::F_E, st::S)] = f_d - f_e_hat;
            // ... plus the offset u the linear relaxation misses (module doc).
            f[(st::F_E, st::U)] = 1.0;
            x[st::F_E] = f_e_hat + beta * (f_d - f_e_hat) + self.x[st::U];
            // Row 5 (β' = β) is the identity row of (34) already, for mean and Jacobian.
        }
        let mut q = M::zeros();
        // The tick's thermal kick a f_T on δq₃ and β f_T on f_E, with the variance that gives
        // the contact's stationary k_BT/k_s (module doc); 2 k_BT a free.
        let kick = V::from_column_slice(&[0.0, 0.0, -a_hat, beta, 0.0, 0.0, 0.0, 0.0, 0.0]);
        q += kick * kick.transpose() * (kt * (2.0 - beta) / a_hat);
        q[(st::DQ3, st::DQ3)] += (a_hat * c.kp_n_per_m).powi(2) * s2;
        q[(st::F_E, st::F_E)] += c.elastic_walk_n.powi(2);
        q[(st::S, st::S)] += match c.model {
            ElasticModel::Paper => c.elastic_rate_walk_n.powi(2),
            ElasticModel::Relaxation => c.relaxation_walk.powi(2),
        };
        q[(st::A_REF, st::A_REF)] += (c.gain_walk * a_free).powi(2);
        q[(st::DA, st::DA)] += (c.gain_rate_walk * a_free).powi(2);
        if c.model == ElasticModel::Relaxation {
            q[(st::U, st::U)] += c.offset_walk_n.powi(2);
        }
        if self.contact {
            q[(st::M, st::M)] += c.gain_exponent_walk.powi(2);
        }
        self.p = f * self.p * f.transpose() + q;
        self.p = (self.p + self.p.transpose()) * 0.5;
        self.x = x;
        self.tick += 1;
        if !f_d.is_finite() {
            return Err(IndentError::NotFinite {
                tick,
                what: "the commanded force",
            });
        }
        Ok(out)
    }

    /// Free medium: no elastic force, no stiffness, the free gain, all known exactly.
    fn pin_free(&mut self) {
        self.x[st::F_E] = 0.0;
        self.x[st::S] = 0.0;
        self.x[st::A_REF] = self.cfg.free_gain_m_per_n();
        self.x[st::DA] = 0.0;
        self.x[st::U] = 0.0;
        self.x[st::M] = 0.0;
        for i in 3..N {
            for j in 0..N {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
        }
    }

    /// Whether the probe is in contact (detected from its motion).
    pub fn in_contact(&self) -> bool {
        self.contact
    }

    /// The tick at which contact was detected.
    pub fn contact_tick(&self) -> Option<u64> {
        self.contact_tick
    }

    /// Contact detection in free medium: over the last `CONTACT_WINDOW` ticks the measured
    /// probe moved less than 30 % of what the commanded forces move a free probe
    /// (`Δt/γ Σ f_d`); thermal motion alone gives a false alarm at 3.3σ (free-medium
    /// diffusion over 48 ticks at 0.5 pN). At contact the expected deformation is restarted at
    /// the probe, f̂_E at the commanded force (the probe has stopped: the surface holds it),
    /// and the sample states get broad priors.
    fn detect_contact(&mut self, q_m: f64, f_d: f64) {
        const CONTACT_WINDOW: usize = 48;
        if self.contact {
            return;
        }
        self.history.push_back((q_m, f_d));
        // Positions are two ticks old: the window's motion answers the forces commanded two
        // ticks before each position's own.
        if self.history.len() < CONTACT_WINDOW + 3 {
            return;
        }
        self.history.pop_front();
        let n = self.history.len();
        let moved = self.history[n - 1].0 - self.history[2].0;
        let pushed: f64 = self.history.iter().take(n - 3).map(|h| h.1).sum::<f64>();
        let expected = self.cfg.free_gain_m_per_n() * pushed;
        if expected > 0.0 && moved < 0.3 * expected {
            self.contact = true;
            self.contact_tick = Some(self.tick);
            let a_free = self.cfg.free_gain_m_per_n();
            let recent: f64 = self.history.iter().rev().take(8).map(|h| h.1).sum::<f64>() / 8.0;
            // Restart the expected deformation where the probe is estimated to be.
            for (j, qi) in self.q_i.iter_mut().enumerate() {
                *qi -= self.x[j];
            }
            for j in 0..3 {
                self.x[j] = 0.0;
            }
            self.x[st::F_E] = recent;
            self.x[st::S] = match self.cfg.model {
                ElasticModel::Paper => 0.0,
                ElasticModel::Relaxation => 0.3,
            };
            self.x[st::A_REF] = 0.2 * a_free;
            self.x[st::DA] = 0.0;
            self.x[st::M] = self.cfg.gain_exponent;
            self.f_ref = recent.max(0.1e-12);
            self.profile = [(1.0, 0.0); 3];
            let s2 = self.cfg.noise_m.powi(2);
            self.p = M::from_diagonal(&V::from_column_slice(&[
                s2,
                s2,
                s2,
                (0.3 * recent.abs().max(0.1e-12)).powi(2),
                match self.cfg.model {
                    ElasticModel::Paper => (0.01e-12f64).powi(2),
                    ElasticModel::Relaxation => 0.3f64.powi(2),
                },
                (0.2 * a_free).powi(2),
                // No rate walk: no rate (a constant rate would ramp â without bound).
                if self.cfg.gain_rate_walk > 0.0 {
                    (0.01 * a_free).powi(2)
                } else {
                    0.0
                },
                match self.cfg.model {
                    ElasticModel::Paper => 0.0,
                    ElasticModel::Relaxation => (0.05e-12f64).powi(2),
                },
                self.cfg.gain_exponent_sd.powi(2),
            ]));
        }
    }

    /// Kalman update with one scalar measurement of sensitivity `h` (`y ≈ hᵀx`), innovation
    /// `innov` and variance `r`, correcting only the states that `corrects` names (a Schmidt
    /// "consider" update: the other states' uncertainty is kept in P but they are not
    /// corrected by this measurement); Joseph form, as the gain is then not the optimal one.
    fn update(&mut self, h: &V, innov: f64, corrects: impl Fn(usize) -> bool, r: f64) {
        let ph: V = self.p * h;
        let s = h.dot(&ph) + r;
        if !(s.is_finite() && s > 0.0) {
            return;
        }
        let mut k: V = ph / s;
        for (j, kj) in k.iter_mut().enumerate() {
            if !corrects(j) {
                *kj = 0.0;
            }
        }
        self.x += k * innov;
        let a = M::identity() - k * h.transpose();
        self.p = a * self.p * a.transpose() + k * k.transpose() * r;
        self.p = (self.p + self.p.transpose()) * 0.5;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    const DT: f64 = 1.0 / 1600.0;
    const KT: f64 = BOLTZMANN_J_PER_K * 298.0;
    /// First contact at q = 0.2 µm (the probe starts at 0).
    const QC: f64 = 0.2e-6;
    /// Hertz coefficient of E = 500 Pa, ν = 0.5 under R = 2.25 µm, N/m^1.5.
    const KH: f64 = 4.0 / 3.0;
    /// Kelvin–Voigt retardation time, s.
    const TAU: f64 = 1e-3;

    fn gamma() -> f64 {
        6.0 * std::f64::consts::PI * 1e-3 * 2.25e-6
    }

    /// A 1-D probe on a Kelvin–Voigt Hertz surface (the physics of `magservo-sim`'s
    /// `CellSurface`, restated so that the servo crate's tests stay free of the twin) in water
    /// of 1 mPa·s, 32 Euler–Maruyama substeps per tick.
    struct Plant {
        q: f64,
        thermal: bool,
        rng: rand_xoshiro::Xoshiro256PlusPlus,
    }

    impl Plant {
        /// The indentation gain 000:(25) at the present position.
        fn gain(&self) -> f64 {
            let ks = 1.5 * KH * (self.q - QC).max(0.0).sqrt();
            let gz = gamma() + TAU * ks;
            if ks > 0.0 {
                -(-ks * DT / gz).exp_m1() / ks
            } else {
                DT / gz
            }
        }
        fn tick(&mut self, f_m: f64) {
            let sub = 32;
            let h = DT / sub as f64;
            for _ in 0..sub {
                let d = (self.q - QC).max(0.0);
                let gz = gamma() + TAU * 1.5 * KH * d.sqrt();
                let xi: f64 = if self.thermal {
                    self.rng.sample(StandardNormal)
                } else {
                    0.0
                };
                self.q += (f_m - KH * d * d.sqrt()) * h / gz + xi * (2.0 * KT * h / gz).sqrt();
            }
        }
    }

    /// Over the indentation cycles: the force error f_d − f_Id (N), â and the true gain.
    struct Run {
        force_error: Vec<f64>,
        a_hat: Vec<f64>,
        a_true: Vec<f64>,
        deformation: Vec<f64>,
        /// ω t of each sample, rad.
        theta: Vec<f64>,
    }

    /// Approach and contact at 0.5 pN for 0.3 s, then `cycles` of
    /// f_Id = 0.5 + 10 (1 − cos ωt) pN; measurement two ticks late with 2.3 nm noise.
    fn run(
        cfg: IndentConfig,
        freq_hz: f64,
        cycles: usize,
        seed: u64,
        noisy: bool,
    ) -> Result<Run, IndentError> {
        let mut plant = Plant {
            q: 0.0,
            thermal: noisy,
            rng: rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed),
        };
        let mut noise = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed ^ 77);
        let mut ctl = IndentController::new(cfg, 0.0)?;
        let approach = (0.3 / DT) as usize;
        let cycle = (1.0 / (freq_hz * DT)).round() as usize;
        let mut seen = std::collections::VecDeque::from(vec![0.0; 2]);
        let mut out = Run {
            force_error: Vec::new(),
            a_hat: Vec::new(),
            a_true: Vec::new(),
            deformation: Vec::new(),
            theta: Vec::new(),
        };
        for k in 0..approach + cycles * cycle {
            let f_id = if k < approach {
                0.5e-12
            } else {
                let t = (k - approach) as f64 * DT;
                0.5e-12 + 10e-12 * (1.0 - (2.0 * std::f64::consts::PI * freq_hz * t).cos())
            };
            seen.push_back(plant.q);
            let n: f64 = if noisy {
                noise.sample::<f64, _>(StandardNormal) * 2.3e-9
            } else {
                0.0
            };
            let q_m = seen.pop_front().unwrap() + n;
            let step = ctl.step(q_m, f_id)?;
            if k >= approach {
                out.force_error.push(step.f_d_n - f_id);
                out.a_hat.push(step.a_hat_m_per_n);
                out.a_true.push(plant.gain());
                out.deformation.push((plant.q - QC).max(0.0));
                let t = (k - approach) as f64 * DT;
                out.theta.push(2.0 * std::f64::consts::PI * freq_hz * t);
            }
            plant.tick(step.f_d_n);
        }
        assert!(ctl.in_contact(), "contact was not detected");
        Ok(out)
    }

    fn cfg(model: ElasticModel) -> IndentConfig {
        let mut c = IndentConfig::new(20e-6, DT, gamma(), 298.0, 2.3e-9);
        c.model = model;
        c
    }

    fn mean_std(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        (
            m,
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
        )
    }

    #[test]
    fn row_three_of_34_has_the_corrected_sign() {
        let f = transition_matrix(2e3, 2e-5, 1e-12);
        assert_eq!(f[(2, 0)], -2e3 * 2e-5);
        assert_eq!(f[(2, 2)], 1.0);
        // +â e_fE (the paper prints −â).
        assert_eq!(f[(2, 3)], 2e3);
        assert_eq!(f[(2, 5)], -1e-12);
        assert_eq!(f[(3, 4)], 1.0);
        assert_eq!(f[(5, 6)], 1.0);
    }

    #[test]
    fn printed_sign_of_28_diverges_even_without_noise() {
        // Noise-free plant and measurement, one 1 Hz cycle.
        let good = run(cfg(ElasticModel::Relaxation), 1.0, 1, 1, false).unwrap();
        let (_, s_good) = mean_std(&good.force_error);
        assert!(
            s_good < 0.05e-12,
            "derived sign: force error std {s_good:e}"
        );
        // The printed sign diverges without noise, with the force offset u (measured: the
        // force error overflows to infinity) and without it (the paper's seven states, 3e151 pN).
        // An error is a divergence to non-finite values.
        let mut printed = cfg(ElasticModel::Relaxation);
        printed.elastic_error_sign = -1.0;
        for u in [true, false] {
            let mut c = printed;
            if !u {
                c.offset_walk_n = 0.0;
            }
            if let Ok(r) = run(c, 1.0, 1, 1, false) {
                let (_, s) = mean_std(&r.force_error);
                assert!(
                    s.is_nan() || (s > 20.0 * s_good && s > 1e-12),
                    "printed sign (u: {u}): std {s:e}"
                );
            }
        }
        // With noise too (measured 46 pN std), while the derived sign holds 0.09 pN.
        let good = run(cfg(ElasticModel::Relaxation), 1.0, 1, 1, true).unwrap();
        let (_, s_good) = mean_std(&good.force_error);
        assert!(s_good < 0.1e-12, "derived sign, noisy: std {s_good:e}");
        if let Ok(r) = run(printed, 1.0, 1, 1, true) {
            let (_, s) = mean_std(&r.force_error);
            assert!(s.is_nan() || s > 1e-12, "printed sign, noisy: std {s:e}");
        }
    }

    #[test]
    fn relaxation_model_keeps_the_100_hz_cycle_the_papers_model_loses() {
        // 20 cycles at 100 Hz (16 ticks each). The relaxation model stays bounded (0.10, 0.13,
        // 0.11 and 0.11 pN over seeds 1–4 on this plant, the first cycles' adaptation to the
        // fast drive included; 0.13, 0.26, 0.14 and 0.15 without the gain profile of item 5,
        // where 0.2 pN was set to bound seed 3); the paper's
        // double-integrator f_E extrapolates three-tick-old information over a cycle of 16.
        let r = run(cfg(ElasticModel::Relaxation), 100.0, 20, 3, true).unwrap();
        let (m, s) = mean_std(&r.force_error);
        assert!(
            s < 0.2e-12 && m.abs() < 0.05e-12,
            "relaxation: mean {m:e} std {s:e}"
        );
        if let Ok(r) = run(cfg(ElasticModel::Paper), 100.0, 20, 3, true) {
            let (_, s) = mean_std(&r.force_error);
            assert!(s > 1e-12, "paper model: std {s:e}");
        }
    }

    #[test]
    fn gain_estimate_falls_as_the_cell_stiffens() {
        let r = run(cfg(ElasticModel::Relaxation), 1.0, 1, 2, true).unwrap();
        // Mean of `v` over the ticks whose deformation is within [lo, hi).
        let band = |v: &[f64], lo: f64, hi: f64| {
            let x: Vec<f64> = r
                .deformation
                .iter()
                .zip(v)
                .filter(|(d, _)| (lo..hi).contains(*d))
                .map(|(_, a)| *a)
                .collect();
            mean_std(&x).0
        };
        let (shallow, deep) = (band(&r.a_hat, 0.0, 20e-9), band(&r.a_hat, 45e-9, 1.0));
        let (true_shallow, true_deep) = (band(&r.a_true, 0.0, 20e-9), band(&r.a_true, 45e-9, 1.0));
        assert!(
            deep < 0.8 * shallow,
            "â: {shallow} m/N shallow, {deep} m/N deep (true {true_shallow}, {true_deep})"
        );
    }

    #[test]
    fn gain_profile_follows_the_cycle_at_10_and_100_hz() {
        // 000 Fig.13: the gain estimate follows the cycle, "with a delay of two steps" at
        // 100 Hz. With the profile (module doc, item 5), seeds 1–4 on this plant: lag 0.5–1.1
        // ticks at 10 Hz and −0.03–0.19 at 100 Hz, swing 0.86–1.27 of the true gain's. The
        // bounds: within the paper's two ticks (−1 allows the phase estimate's noise, which
        // is ±0.6 ticks over the seeds) and the swing within 30–40 % (the level a_ref is a
        // noisy average of the a_z samples). Without it (m = 0, â one random walk as in
        // 000:(30)) the estimate cannot follow: swing 0.39–0.51 at 10 Hz (lag 34–40 ticks) and
        // 0.06–0.08 at 100 Hz.
        let with = cfg(ElasticModel::Relaxation);
        let mut without = with;
        without.gain_exponent = 0.0;
        for (freq, cycles, flat) in [(10.0, 4, 0.6), (100.0, 40, 0.15)] {
            for seed in 1..=4 {
                let r = run(with, freq, cycles, seed, true).unwrap();
                let (lag, swing) = follow_at_cycle(&r.a_hat, &r.a_true, &r.theta, freq * DT);
                assert!(
                    (-1.0..=2.0).contains(&lag) && (0.7..1.4).contains(&swing),
                    "{freq} Hz seed {seed}: lag {lag} ticks, swing {swing}"
                );
                let r = run(without, freq, cycles, seed, true).unwrap();
                let (_, swing) = follow_at_cycle(&r.a_hat, &r.a_true, &r.theta, freq * DT);
                assert!(swing < flat, "m = 0, {freq} Hz seed {seed}: swing {swing}");
            }
        }
    }

    #[test]
    fn follow_at_cycle_reads_a_known_lag_and_swing() {
        // A cosine and a copy delayed by 3 ticks at half the amplitude, 16 ticks per cycle.
        let theta: Vec<f64> = (0..160)
            .map(|k| k as f64 * std::f64::consts::TAU / 16.0)
            .collect();
        let truth: Vec<f64> = theta.iter().map(|t| 5.0 + t.cos()).collect();
        let est: Vec<f64> = theta
            .iter()
            .map(|t| 1.0 + 0.5 * (t - 3.0 * std::f64::consts::TAU / 16.0).cos())
            .collect();
        let (lag, swing) = follow_at_cycle(&est, &truth, &theta, 1.0 / 16.0);
        assert!(
            (lag - 3.0).abs() < 1e-9 && (swing - 0.5).abs() < 1e-9,
            "{lag} {swing}"
        );
        // Ahead reads negative.
        let (lag, _) = follow_at_cycle(&truth, &est, &theta, 1.0 / 16.0);
        assert!((lag + 3.0).abs() < 1e-9, "{lag}");
    }

    /// Largest |mean| and largest std of the force error over seeds 1–4 at `freq_hz`.
    fn sweep(c: IndentConfig, freq_hz: f64, cycles: usize) -> (f64, f64) {
        (1..=4).fold((0.0, 0.0), |(m, s), seed| {
            let r = run(c, freq_hz, cycles, seed, true).unwrap();
            let (mi, si) = mean_std(&r.force_error);
            (f64::max(m, mi.abs()), f64::max(s, si))
        })
    }

    #[test]
    fn the_force_offset_state_removes_the_mean_force_error_at_10_and_100_hz() {
        // The goal: the deterministic component follows f_Id, mean error below 0.02 pN,
        // at every frequency (measured over seeds 1-4 on this plant: 0.000-0.001, 0.000-0.002
        // and 0.002-0.006 pN at 1, 10 and 100 Hz). Without the offset state u the linear
        // relaxation's misses stay in the innovations (module doc, item 3): with the gain
        // profile 0.10-0.12 pN at 100 Hz (the Hertz curvature; 10 Hz 0.003-0.008, where the
        // profile takes β̂'s lag away); with neither, 0.026-0.036 pN at 10 Hz.
        let with = cfg(ElasticModel::Relaxation);
        let mut without = with;
        without.offset_walk_n = 0.0;
        for (freq, cycles) in [(1.0, 1), (10.0, 4), (100.0, 40)] {
            let (m, s) = sweep(with, freq, cycles);
            assert!(m < 0.02e-12, "{freq} Hz: |mean| up to {m:e} N");
            // Measured 0.091-0.103, 0.091-0.103 and 0.096-0.117 pN (0.113-0.199 at 100 Hz
            // without the gain profile): bounded; the paper's model loses 100 Hz by pN.
            assert!(s < 0.15e-12, "{freq} Hz: std up to {s:e} N");
        }
        let (m100, _) = sweep(without, 100.0, 40);
        assert!(m100 > 0.05e-12, "without u: 100 Hz |mean| up to {m100:e} N");
        let mut neither = without;
        neither.gain_exponent = 0.0;
        let (m10, _) = sweep(neither, 10.0, 4);
        assert!(
            m10 > 0.02e-12,
            "without u and profile: 10 Hz |mean| up to {m10:e} N"
        );
    }
}
