//! The hexapole actuator twin at the flux controller's rate (100 kHz): six amplifier-driven
//! coils, the coupled second-order flux dynamics of 000:(7), remanence, rate-independent
//! hysteresis, the coil current limit and Hall-sensor noise (000 II.C–D).
//!
//! **Signal chain (one coil i, all six in parallel).**
//! 1. Amplifier: coil voltage ∝ the command `u_i` (V); the coil current follows its L/R pole,
//!    `İ_i = p_e (k_A u_i − I_i)`, and is clamped to ±`current_limit_a` (the 3 A coil limit of
//!    001 II.A; the amplifier itself is not voltage-limited in the model).
//! 2. Flux at the sensors: `φ̇ = p_m (B' I − φ)` with the eddy-current pole `p_m` and the
//!    coupling matrix `B' = B/k_A` (sensor V per coil A); `p_e p_m = ω²`, `p_e + p_m = c` of
//!    000:(7), so the linear part from `u` to `φ` is exactly `H(s) B`. The electrical pole is the
//!    slower one (432 Hz) and the eddy-current pole the faster (872 Hz); the split is not
//!    identifiable from 000:(7) and only matters for where the current limit bites.
//! 3. Magnetisation of the steel: each pole's flux gains the rate-independent
//!    Prandtl–Ishlinskii hysteresis `h_i(φ_i)` (a weighted sum of play operators on that pole's
//!    own flux; [`PlayHysteresis`]) and a remanent offset `r_i`: `v_i = φ_i + h_i(φ_i) + r_i`.
//!    The hysteresis acts on the flux, not on the coil current: the core's magnetisation state
//!    follows its flux, and at high frequency most of the current only fights the eddy currents
//!    (a current-driven hysteresis, tried first, made the loop width grow 40-fold at 4 kHz, which
//!    contradicts 000 III.C).
//! 4. Hall sensors: `v_m = v + n`, white noise of `hall_noise_v` rms per sample. The sensors sit
//!    on the pole surfaces; a suppositional sensor at the tip would read `v / sensor_to_tip`
//!    (000 II.C: the ratio is about 0.47 and flat to 4 kHz). `D_H` is calibrated against the
//!    surface sensors, so the force model uses `v`.
//!
//! **Discretisation.** Steps 1 and 3 are integrated exactly for a command held over the
//! sample (ZOH): `I⁺ = α_e I + (1 − α_e) k_A u`,
//! `φ⁺ = α_m φ + B'[β I + ((1 − α_m) − β) k_A u]` with `α = e^{−pT}` and
//! `β = p_m(α_e − α_m)/(p_m − p_e)`; the static hysteresis is evaluated on the sampled flux.
//! With hysteresis, remanence, noise and the limit off ([`ActuatorTwinConfig::ideal`]) the twin
//! is exactly the discrete model 000:(8)/(9).
//!
//! **Amplifier gain.** 000 does not give `k_A` (its B is per unit of control variable). The
//! default 0.04 A/V makes the twin able to do what 000 III.C reports within the 3 A limit:
//! 2 V of Hall signal at 4 kHz on P5 takes 2.4 A peak in the coils (measured; the flux loop
//! boosts the command about 40-fold there to undo the 200 Hz plant).

use magservo_actuation::flux_control::{SecondOrderPlant, Vec6};
use nalgebra::Matrix6;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::SimError;

/// Rate-independent Prandtl–Ishlinskii hysteresis: `h(x) = Σ_j w_j P_{r_j}[x]` with the play
/// operator `P_r[x](t) = max(x − r, min(x + r, P_r(t⁻)))`. Each play holds its last output
/// when the input reverses within ±r, which gives the loop width and, back at zero input,
/// the remanence.
#[derive(Debug, Clone, PartialEq)]
pub struct PlayHysteresis {
    /// Thresholds r_j (V of flux signal).
    pub thresholds_v: Vec<f64>,
    /// Weights w_j (dimensionless).
    pub weights: Vec<f64>,
    state: Vec<f64>,
}

impl PlayHysteresis {
    /// A model with thresholds and weights; plays start at zero.
    pub fn new(thresholds_v: Vec<f64>, weights: Vec<f64>) -> Result<Self, SimError> {
        if thresholds_v.len() != weights.len() {
            return Err(SimError::BadParameter {
                name: "hysteresis weights",
                value: weights.len() as f64,
                why: "need one weight per threshold",
            });
        }
        for &r in &thresholds_v {
            if !(r.is_finite() && r >= 0.0) {
                return Err(SimError::BadParameter {
                    name: "hysteresis threshold",
                    value: r,
                    why: "must be finite and >= 0",
                });
            }
        }
        for &w in &weights {
            if !w.is_finite() {
                return Err(SimError::BadParameter {
                    name: "hysteresis weight",
                    value: w,
                    why: "must be finite",
                });
            }
        }
        let n = thresholds_v.len();
        Ok(Self {
            thresholds_v,
            weights,
            state: vec![0.0; n],
        })
    }

    /// Update with input `x` and return `h(x)`.
    pub fn update(&mut self, x: f64) -> f64 {
        let mut h = 0.0;
        for ((s, &r), &w) in self
            .state
            .iter_mut()
            .zip(&self.thresholds_v)
            .zip(&self.weights)
        {
            *s = (x - r).max((x + r).min(*s));
            h += w * *s;
        }
        h
    }

    /// The current output without updating.
    pub fn output(&self) -> f64 {
        self.state
            .iter()
            .zip(&self.weights)
            .map(|(s, w)| s * w)
            .sum()
    }
}

/// Parameters of [`ActuatorTwin`] (SI; see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorTwinConfig {
    /// Sample time, s (000: 10 µs).
    pub dt_s: f64,
    /// The second-order dynamics of 000:(7).
    pub plant: SecondOrderPlant,
    /// The true coupling matrix B, Hall V per command V (000:(7)'s B, perhaps perturbed).
    pub coupling: Matrix6<f64>,
    /// Amplifier gain k_A, A of coil current per V of command at DC.
    pub amplifier_gain_a_per_v: f64,
    /// Coil current limit, A (001 II.A: 3 A); `f64::INFINITY` for none.
    pub current_limit_a: f64,
    /// Remanent offset of each pole's sensor signal, V.
    pub remanence_v: Vec6,
    /// Hysteresis thresholds, V of flux signal (empty: none).
    pub hysteresis_thresholds_v: Vec<f64>,
    /// Hysteresis weights.
    pub hysteresis_weights: Vec<f64>,
    /// Hall-sensor noise, V rms per sample.
    pub hall_noise_v: f64,
    /// Surface-to-tip sensor ratio (000 II.C: 0.47).
    pub sensor_to_tip: f64,
    /// Noise seed.
    pub seed: u64,
}

impl ActuatorTwinConfig {
    /// The twin as the exact discrete model: coupling `b`, no hysteresis, remanence, noise or
    /// current limit.
    pub fn ideal(b: Matrix6<f64>) -> Self {
        Self {
            dt_s: 1e-5,
            plant: SecondOrderPlant::PAPER_000,
            coupling: b,
            amplifier_gain_a_per_v: 0.04,
            current_limit_a: f64::INFINITY,
            remanence_v: Vec6::zeros(),
            hysteresis_thresholds_v: Vec::new(),
            hysteresis_weights: Vec::new(),
            hall_noise_v: 0.0,
            sensor_to_tip: 0.47,
            seed: 0,
        }
    }

    /// The papers' actuator with its imperfections: `b` as the true coupling, 3 A limit,
    /// remanence of a few tens of mV, a three-play hysteresis and 1 mV Hall noise. The
    /// magnitudes are assumed (000 Fig.2 shows bias and hysteresis without numbers): hysteresis
    /// weights summing to 2% of the flux, remanence 2–3% of a 1 V signal. Measured on this twin:
    /// hysteresis is rejected like any disturbance, fully at low frequency and partly at 4 kHz,
    /// where weights summing to 8% cost 2.8% of gain and 2% cost about 0.7%.
    pub fn realistic(b: Matrix6<f64>, seed: u64) -> Self {
        Self {
            current_limit_a: 3.0,
            remanence_v: Vec6::from_column_slice(&[0.030, -0.020, 0.025, 0.015, -0.028, 0.022]),
            hysteresis_thresholds_v: vec![0.05, 0.15, 0.3],
            hysteresis_weights: vec![0.008, 0.007, 0.005],
            hall_noise_v: 1e-3,
            seed,
            ..Self::ideal(b)
        }
    }
}

/// The six-coil actuator twin (see the module docs).
#[derive(Debug, Clone)]
pub struct ActuatorTwin {
    cfg: ActuatorTwinConfig,
    b_coil: Matrix6<f64>,
    alpha_e: f64,
    alpha_m: f64,
    beta: f64,
    current: Vec6,
    phi: Vec6,
    v: Vec6,
    hysteresis: Vec<PlayHysteresis>,
    noise: Option<Normal<f64>>,
    rng: rand_xoshiro::Xoshiro256PlusPlus,
    clamped_samples: u64,
    non_finite_commands: u64,
}

impl ActuatorTwin {
    /// A twin at rest (zero current, zero flux besides the remanence's).
    pub fn new(cfg: ActuatorTwinConfig) -> Result<Self, SimError> {
        let bad = |name, value, why| Err(SimError::BadParameter { name, value, why });
        if !(cfg.dt_s.is_finite() && cfg.dt_s > 0.0) {
            return bad("dt_s", cfg.dt_s, "must be > 0");
        }
        if !(cfg.amplifier_gain_a_per_v.is_finite() && cfg.amplifier_gain_a_per_v > 0.0) {
            return bad(
                "amplifier_gain_a_per_v",
                cfg.amplifier_gain_a_per_v,
                "must be > 0",
            );
        }
        if cfg.current_limit_a.is_nan() || cfg.current_limit_a <= 0.0 {
            return bad("current_limit_a", cfg.current_limit_a, "must be > 0");
        }
        if !(cfg.hall_noise_v.is_finite() && cfg.hall_noise_v >= 0.0) {
            return bad("hall_noise_v", cfg.hall_noise_v, "must be >= 0");
        }
        if !(cfg.sensor_to_tip.is_finite() && cfg.sensor_to_tip > 0.0) {
            return bad("sensor_to_tip", cfg.sensor_to_tip, "must be > 0");
        }
        let p = cfg.plant;
        let disc = p.damping_per_s * p.damping_per_s - 4.0 * p.omega_sq_per_s2;
        if disc.is_nan() || disc <= 0.0 {
            return bad(
                "plant damping",
                p.damping_per_s,
                "the twin needs two real poles (an overdamped 000:(7))",
            );
        }
        let s = disc.sqrt();
        let p_e = (p.damping_per_s - s) / 2.0; // slower: coil L/R
        let p_m = (p.damping_per_s + s) / 2.0; // faster: eddy currents
        let alpha_e = (-p_e * cfg.dt_s).exp();
        let alpha_m = (-p_m * cfg.dt_s).exp();
        let beta = p_m * (alpha_e - alpha_m) / (p_m - p_e);
        let hysteresis = (0..6)
            .map(|_| {
                PlayHysteresis::new(
                    cfg.hysteresis_thresholds_v.clone(),
                    cfg.hysteresis_weights.clone(),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let noise = (cfg.hall_noise_v > 0.0)
            .then(|| Normal::new(0.0, cfg.hall_noise_v).expect("finite positive std"));
        let b_coil = cfg.coupling / cfg.amplifier_gain_a_per_v;
        let v = cfg.remanence_v;
        Ok(Self {
            rng: rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(cfg.seed),
            b_coil,
            alpha_e,
            alpha_m,
            beta,
            current: Vec6::zeros(),
            phi: Vec6::zeros(),
            v,
            hysteresis,
            noise,
            clamped_samples: 0,
            non_finite_commands: 0,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ActuatorTwinConfig {
        &self.cfg
    }

    /// The Hall-sensor reading now (true voltage plus noise), V.
    pub fn measure(&mut self) -> Vec6 {
        match self.noise {
            Some(n) => {
                let rng = &mut self.rng;
                self.v + Vec6::from_fn(|_, _| n.sample(rng))
            }
            None => self.v,
        }
    }

    /// The noise-free surface-sensor voltages (what the force depends on), V.
    pub fn true_voltages(&self) -> Vec6 {
        self.v
    }

    /// The suppositional tip-sensor voltages `v / sensor_to_tip` (000 II.C), V.
    pub fn tip_voltages(&self) -> Vec6 {
        self.v / self.cfg.sensor_to_tip
    }

    /// Coil currents now, A.
    pub fn currents(&self) -> Vec6 {
        self.current
    }

    /// Samples in which some coil current hit the limit.
    pub fn clamped_samples(&self) -> u64 {
        self.clamped_samples
    }

    /// Commands that were NaN or infinite (treated as 0 V).
    pub fn non_finite_commands(&self) -> u64 {
        self.non_finite_commands
    }

    /// Hold the command `u` (V) for one sample and advance.
    pub fn advance(&mut self, u: &Vec6) {
        let u = if u.iter().all(|x| x.is_finite()) {
            *u
        } else {
            self.non_finite_commands += 1;
            Vec6::zeros()
        };
        let ka = self.cfg.amplifier_gain_a_per_v;
        let i0 = self.current;
        let drive = i0 * self.beta + u * (ka * ((1.0 - self.alpha_m) - self.beta));
        self.phi = self.phi * self.alpha_m + self.b_coil * drive;
        let h = Vec6::from_fn(|k, _| self.hysteresis[k].update(self.phi[k]));
        self.v = self.phi + h + self.cfg.remanence_v;
        let mut i1 = i0 * self.alpha_e + u * (ka * (1.0 - self.alpha_e));
        let lim = self.cfg.current_limit_a;
        if i1.amax() > lim {
            self.clamped_samples += 1;
            i1 = i1.map(|x| x.clamp(-lim, lim));
        }
        self.current = i1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magservo_actuation::flux_control::{b_paper_000, DiscreteFluxPlant, ZohModel};

    #[test]
    fn ideal_twin_is_the_exact_discrete_model() {
        let b = b_paper_000();
        let mut twin = ActuatorTwin::new(ActuatorTwinConfig::ideal(b)).unwrap();
        let zoh = ZohModel::exact(SecondOrderPlant::PAPER_000, 1e-5).unwrap();
        let mut plant = DiscreteFluxPlant::new(zoh, b);
        for k in 0..2000 {
            let u = Vec6::from_fn(|i, _| ((k * (i + 3)) as f64 * 0.01).sin() * 2.0);
            assert!((twin.measure() - plant.output()).amax() < 1e-12, "k {k}");
            twin.advance(&u);
            plant.advance(&u, &Vec6::zeros());
        }
    }

    #[test]
    fn play_hysteresis_has_remanence_and_a_loop() {
        let mut h = PlayHysteresis::new(vec![0.1], vec![1.0]).unwrap();
        // Up to 1 A and back to 0: the play sits at 0.1 (remanence), not 0.
        for k in 0..=100 {
            h.update(k as f64 / 100.0);
        }
        for k in (0..=100).rev() {
            h.update(k as f64 / 100.0);
        }
        assert!((h.output() - 0.1).abs() < 1e-12);
        // Rate independence: the same path at another sampling gives the same output.
        let mut g = PlayHysteresis::new(vec![0.1], vec![1.0]).unwrap();
        for k in 0..=10 {
            g.update(k as f64 / 10.0);
        }
        for k in (0..=10).rev() {
            g.update(k as f64 / 10.0);
        }
        assert!((g.output() - h.output()).abs() < 1e-12);
    }

    #[test]
    fn current_limit_and_nan_commands_are_enforced() {
        let mut twin = ActuatorTwin::new(ActuatorTwinConfig::realistic(b_paper_000(), 1)).unwrap();
        for _ in 0..5000 {
            twin.advance(&Vec6::from_element(1000.0));
        }
        assert!(twin.currents().amax() <= 3.0 + 1e-12);
        assert!(twin.clamped_samples() > 0);
        twin.advance(&Vec6::from_element(f64::NAN));
        assert_eq!(twin.non_finite_commands(), 1);
        assert!(twin.currents().iter().all(|c| c.is_finite()));
    }
}
