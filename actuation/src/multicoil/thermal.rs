//! Coil heating and its protection (002 II.B).
//!
//! * 002:(1): R(T) = R₀ (1 + α (T − T₀)), R₀ = 8.4 Ω at T₀ = 23.7 °C, α = 0.0039 /°C (copper).
//! * 002:(2): T = (V − I R₀)/(I R₀ α) + T₀, the temperature from the supply's voltage and
//!   current.
//! * A first-order thermal model per coil, C dT/dt = I² R(T) − (T − T_c)/R_th, fitted to 002
//!   II's figures ([`CoilThermal::batmag_cooled`]): with water cooling the steady states are
//!   36, 53 and 82 °C at 1.5, 2 and 2.5 A. A straight line through (P, T_ss) with P = I²R(T_ss)
//!   gives R_th = 1.031 K/W and a coolant at T_c = 15.6 °C (the model's steady states are 36.0,
//!   54.4 and 82.0 °C, inside 002's ±3 °C); the heat capacity gives the rise at 2 A the 12 min 002 quotes
//!   for 63.2%. Uncooled, 125 °C at 1.5 A with the room at T₀ gives R_th = 3.84 K/W
//!   ([`CoilThermal::batmag_uncooled`]). Deviation: 002's cooling from 84 to 30 °C in 7.5 min
//!   after power-down is faster than this single time constant predicts (16 min); the
//!   model keeps the heating constant, the conservative one for protection.
//! * [`ThermalProtection`]: each coil's temperature integrated from its current (or measured
//!   by 002:(2)); the current limit derates linearly from `derate_c` (100 °C) to zero at
//!   `stop_c` (120 °C, the insulation limit 002 II names), and a coil at `stop_c` is a fault.

/// 002:(1) and (2) for one coil.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoilResistance {
    /// R₀, Ω.
    pub r0_ohm: f64,
    /// T₀, °C.
    pub t0_c: f64,
    /// α, 1/°C.
    pub alpha_per_c: f64,
}

impl CoilResistance {
    /// 002's coils: 8.4 Ω at 23.7 °C, copper's 0.0039 /°C.
    pub const BATMAG: Self = Self {
        r0_ohm: 8.4,
        t0_c: 23.7,
        alpha_per_c: 0.0039,
    };

    /// 002:(1): R(T), Ω, at `t_c` (°C).
    pub fn resistance_ohm(&self, t_c: f64) -> f64 {
        self.r0_ohm * (1.0 + self.alpha_per_c * (t_c - self.t0_c))
    }

    /// 002:(2): the coil temperature, °C, from the supply's voltage `v` (V) and current `i`
    /// (A); `None` when |I| is too small for the ratio to mean anything (< 10 mA).
    pub fn temperature_c(&self, v: f64, i: f64) -> Option<f64> {
        if !(i.abs() >= 0.01 && v.is_finite() && i.is_finite()) {
            return None;
        }
        Some((v - i * self.r0_ohm) / (i * self.r0_ohm * self.alpha_per_c) + self.t0_c)
    }
}

/// First-order thermal model of one coil (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoilThermal {
    /// 002:(1).
    pub resistance: CoilResistance,
    /// Thermal resistance to the coolant, K/W.
    pub r_th_k_per_w: f64,
    /// Heat capacity, J/K.
    pub c_j_per_k: f64,
    /// Coolant (or room) temperature, °C.
    pub coolant_c: f64,
}

impl CoilThermal {
    /// Water-cooled BatMag coil fitted to 002 II (module doc): R_th 1.031 K/W, coolant
    /// 15.6 °C, and C such that the rise at 2 A (002 Fig. 4's current) has the 12 min time
    /// constant: C = 720 s · (1/R_th − I² R₀ α), since R(T) makes the effective constant
    /// C/(1/R_th − I²R₀α) longer than R_th·C.
    pub fn batmag_cooled() -> Self {
        let r_th = 1.031;
        let r = CoilResistance::BATMAG;
        Self {
            resistance: r,
            r_th_k_per_w: r_th,
            c_j_per_k: 720.0 * (1.0 / r_th - 4.0 * r.r0_ohm * r.alpha_per_c),
            coolant_c: 15.6,
        }
    }

    /// Uncooled: 125 °C at 1.5 A in a 23.7 °C room (002 II), same heat capacity.
    pub fn batmag_uncooled() -> Self {
        let c = Self::batmag_cooled();
        let r = CoilResistance::BATMAG;
        let p = 1.5f64.powi(2) * r.resistance_ohm(125.0);
        Self {
            r_th_k_per_w: (125.0 - r.t0_c) / p,
            coolant_c: r.t0_c,
            ..c
        }
    }

    /// dT/dt, K/s, at temperature `t_c` and current `i_a`.
    pub fn rate_k_per_s(&self, t_c: f64, i_a: f64) -> f64 {
        let p = i_a * i_a * self.resistance.resistance_ohm(t_c);
        (p - (t_c - self.coolant_c) / self.r_th_k_per_w) / self.c_j_per_k
    }

    /// Advance `t_c` by `dt_s` at constant current (exact for the linear ODE in T:
    /// dT/dt = a − b T with a, b constant over the step).
    pub fn step(&self, t_c: f64, i_a: f64, dt_s: f64) -> f64 {
        let r = self.resistance;
        let i2 = i_a * i_a;
        // dT/dt = [i² R₀(1 − α T₀) + T_c/R_th] / C − [1/R_th − i² R₀ α] T / C
        let a = (i2 * r.r0_ohm * (1.0 - r.alpha_per_c * r.t0_c)
            + self.coolant_c / self.r_th_k_per_w)
            / self.c_j_per_k;
        let b = (1.0 / self.r_th_k_per_w - i2 * r.r0_ohm * r.alpha_per_c) / self.c_j_per_k;
        if b.abs() < 1e-15 {
            return t_c + a * dt_s;
        }
        let t_inf = a / b;
        t_inf + (t_c - t_inf) * (-b * dt_s).exp()
    }

    /// Steady temperature at constant current, °C; `None` for thermal runaway (the heating's
    /// growth with R(T) outpaces the cooling: I² R₀ α R_th ≥ 1).
    pub fn steady_c(&self, i_a: f64) -> Option<f64> {
        let r = self.resistance;
        let i2 = i_a * i_a;
        let b = 1.0 / self.r_th_k_per_w - i2 * r.r0_ohm * r.alpha_per_c;
        (b > 0.0).then(|| {
            (i2 * r.r0_ohm * (1.0 - r.alpha_per_c * r.t0_c) + self.coolant_c / self.r_th_k_per_w)
                / b
        })
    }
}

/// Thermal protection of a coil bank: estimated temperatures and the current limits they allow.
#[derive(Debug, Clone, PartialEq)]
pub struct ThermalProtection {
    /// Each coil's model.
    pub model: CoilThermal,
    /// Estimated temperature of each coil, °C.
    pub temperature_c: Vec<f64>,
    /// Full-rating current limit, A.
    pub limit_a: f64,
    /// The limit starts to fall here, °C (default 100).
    pub derate_c: f64,
    /// Zero current and a fault here, °C (default 120: the insulation limit).
    pub stop_c: f64,
}

impl ThermalProtection {
    /// `n` coils starting at the coolant temperature.
    pub fn new(model: CoilThermal, n: usize, limit_a: f64) -> Self {
        Self {
            model,
            temperature_c: vec![model.coolant_c; n],
            limit_a,
            derate_c: 100.0,
            stop_c: 120.0,
        }
    }

    /// Integrate the temperatures over `dt_s` with the currents `i_a` held.
    pub fn step(&mut self, i_a: &[f64], dt_s: f64) {
        for (t, &i) in self.temperature_c.iter_mut().zip(i_a) {
            *t = self.model.step(*t, i, dt_s);
        }
    }

    /// Replace coil `k`'s estimate by the supply's measurement (002:(2)), if its current is
    /// large enough to measure.
    pub fn measure(&mut self, k: usize, v: f64, i: f64) {
        if let (Some(t), Some(slot)) = (
            self.model.resistance.temperature_c(v, i),
            self.temperature_c.get_mut(k),
        ) {
            *slot = t;
        }
    }

    /// Coil `k`'s current limit now, A: the full limit below `derate_c`, falling linearly to
    /// zero at `stop_c`.
    pub fn limit_for(&self, k: usize) -> f64 {
        let t = self.temperature_c.get(k).copied().unwrap_or(f64::INFINITY);
        if !t.is_finite() || t >= self.stop_c {
            0.0
        } else if t <= self.derate_c {
            self.limit_a
        } else {
            self.limit_a * (self.stop_c - t) / (self.stop_c - self.derate_c)
        }
    }

    /// The first coil at or above `stop_c` (a fault: the coils must stop).
    pub fn overheated(&self) -> Option<usize> {
        self.temperature_c
            .iter()
            .position(|t| t.is_nan() || *t >= self.stop_c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resistance_and_temperature_are_002_1_and_2() {
        let r = CoilResistance::BATMAG;
        assert_eq!(r.resistance_ohm(23.7), 8.4);
        // 002:(2) inverts 002:(1): V = I R(T) gives back T.
        for t in [23.7, 40.0, 82.0, 119.0] {
            let i = 2.0;
            let v = i * r.resistance_ohm(t);
            assert!((r.temperature_c(v, i).expect("t") - t).abs() < 1e-9);
        }
        assert!(r.temperature_c(1.0, 0.0).is_none());
    }

    #[test]
    fn cooled_steady_states_match_002_ii_within_its_3_degrees() {
        let m = CoilThermal::batmag_cooled();
        for (i, want) in [(1.5, 36.0), (2.0, 53.0), (2.5, 82.0)] {
            let t = m.steady_c(i).expect("steady");
            // 002 gives ±3 °C.
            assert!((t - want).abs() <= 3.0, "{i} A: {t} °C against {want}");
        }
        // Uncooled at 1.5 A: 125 °C (the fit's own point).
        let u = CoilThermal::batmag_uncooled();
        assert!((u.steady_c(1.5).expect("steady") - 125.0).abs() < 1e-9);
    }

    #[test]
    fn rise_reaches_63_percent_in_about_12_minutes() {
        // 002: "about 12 min to reach 63.2% of its final value" (fitted at 2 A; the 1 s steps
        // and the stopping tick make up the 2% margin).
        let m = CoilThermal::batmag_cooled();
        let (i, t0) = (2.0, m.coolant_c);
        let tss = m.steady_c(i).expect("steady");
        let mut t = t0;
        let mut s = 0.0f64;
        while t < t0 + 0.632 * (tss - t0) {
            t = m.step(t, i, 1.0);
            s += 1.0;
        }
        assert!((s / 60.0 - 12.0).abs() < 0.24, "{} min", s / 60.0);
        // The exact step agrees with a fine explicit integration of the ODE.
        let (mut a, mut b) = (20.0, 20.0);
        for _ in 0..600 {
            a = m.step(a, 2.5, 1.0);
            for _ in 0..100 {
                b += m.rate_k_per_s(b, 2.5) * 0.01;
            }
        }
        assert!((a - b).abs() < 1e-3, "{a} {b}");
    }

    #[test]
    fn protection_derates_then_stops_before_120() {
        let mut p = ThermalProtection::new(CoilThermal::batmag_uncooled(), 2, 2.5);
        assert_eq!(p.limit_for(0), 2.5);
        // Uncooled at 2 A the coil runs away past 120 °C: the limit falls to zero first.
        let mut t = 0.0;
        let mut derated_at = None;
        while p.overheated().is_none() && t < 4.0 * 3600.0 {
            let i = 2.0f64.min(p.limit_for(0));
            p.step(&[i, 0.0], 1.0);
            if derated_at.is_none() && p.limit_for(0) < 2.0 {
                derated_at = Some(p.temperature_c[0]);
            }
            t += 1.0;
        }
        let d = derated_at.expect("derated");
        assert!(d > 100.0 && d < 120.0, "{d}");
        // Driven at its derated limit the coil settles below the stop temperature.
        assert!(p.overheated().is_none(), "{:?}", p.temperature_c);
        assert!(p.temperature_c[0] < 120.0 && p.temperature_c[0] > 100.0);
        assert_eq!(p.limit_for(1), 2.5);
        // A measured 125 °C (002:(2)) stops it.
        let v = 1.5 * CoilResistance::BATMAG.resistance_ohm(125.0);
        p.measure(1, v, 1.5);
        assert_eq!(p.overheated(), Some(1));
        assert_eq!(p.limit_for(1), 0.0);
    }
}
