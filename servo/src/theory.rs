//! Theory of the delayed proportional loop: drag, the Jury bound, thermal force and the
//! stationary Brownian variance of the trapped bead.
//!
//! The discrete loop of 001:(17) with a `d`-tick measurement delay is, per axis,
//! `x[k+1] = x[k] − a (x[k−d] + n[k−d]) + w[k]` with `a = K_p T / γ`, the Brownian increment
//! `w ~ N(0, 2 D T)` (`D = k_B T_K / γ`, exact for a force held constant over the tick), and the
//! tracker noise `n ~ N(0, σ_n²)`. `−a n[k−d]` is white and independent of the state, so the
//! loop is a linear system driven by white noise of variance `q = 2 D T + a² σ_n²`, whose
//! stationary covariance solves the discrete Lyapunov equation `P = A P Aᵀ + q e₁e₁ᵀ`.

use magservo_core::constants::BOLTZMANN_J_PER_K;
use nalgebra::DMatrix;

/// Stokes drag of a sphere, `γ = 6π η r`, N·s/m (radius in m, viscosity in Pa·s).
/// No wall (Faxén) correction: the probe is taken far from surfaces.
pub fn stokes_drag_n_s_per_m(radius_m: f64, viscosity_pa_s: f64) -> f64 {
    6.0 * std::f64::consts::PI * viscosity_pa_s * radius_m
}

/// Jury bound 001:(18): the loop 001:(17) with a two-tick delay is stable for
/// `0 < K_p < (√5 − 1)/2 · γ/T`, N/m.
pub fn jury_max_gain_n_per_m(gamma_n_s_per_m: f64, dt_s: f64) -> f64 {
    (5f64.sqrt() - 1.0) / 2.0 * gamma_n_s_per_m / dt_s
}

/// Continuous-time bound of 001:(16) by the Nyquist criterion, `K_p < π γ / (2 τ_D)`, N/m
/// (the printed `π/√(2τ_D)` is garbled text; the phase condition `ω τ_D = π/2` at the
/// crossover `ω = K_p/γ` gives this).
pub fn nyquist_max_gain_n_per_m(gamma_n_s_per_m: f64, delay_s: f64) -> f64 {
    std::f64::consts::PI * gamma_n_s_per_m / (2.0 * delay_s)
}

/// Standard deviation of the thermal force averaged over one tick, `sqrt(2 k_B T γ / Δt)`, N.
pub fn thermal_force_std_n(gamma_n_s_per_m: f64, temperature_k: f64, dt_s: f64) -> f64 {
    (2.0 * BOLTZMANN_J_PER_K * temperature_k * gamma_n_s_per_m / dt_s).sqrt()
}

/// Variance of the Brownian displacement over one tick, `2 D Δt` with `D = k_B T / γ`, m².
pub fn brownian_increment_var_m2(gamma_n_s_per_m: f64, temperature_k: f64, dt_s: f64) -> f64 {
    2.0 * BOLTZMANN_J_PER_K * temperature_k / gamma_n_s_per_m * dt_s
}

/// Stationary variance (m²) of the bead position sampled at the ticks, for loop gain
/// `a = K_p T/γ`, a `delay_ticks`-tick measurement delay, Brownian increment variance
/// `brownian_var_m2 = 2 D T` per tick and tracker noise variance `tracker_var_m2`.
/// `None` when the loop is unstable.
pub fn delayed_p_loop_variance_m2(
    a: f64,
    delay_ticks: usize,
    brownian_var_m2: f64,
    tracker_var_m2: f64,
) -> Option<f64> {
    let n = delay_ticks + 1;
    let mut m = DMatrix::<f64>::zeros(n, n);
    m[(0, 0)] = 1.0;
    m[(0, n - 1)] -= a;
    for i in 1..n {
        m[(i, i - 1)] = 1.0;
    }
    stationary_first_variance(m, brownian_var_m2 + a * a * tracker_var_m2)
}

/// `P[0,0]` of the stationary solution of `P = M P Mᵀ + q e₀e₀ᵀ` (a loop driven by white
/// noise of variance `q` in its first state), by doubling: `P ← P + M P Mᵀ`, `M ← M²`, which
/// converges iff the spectral radius of M is below 1; `None` otherwise.
fn stationary_first_variance(mut m: DMatrix<f64>, q: f64) -> Option<f64> {
    let n = m.nrows();
    let mut p = DMatrix::<f64>::zeros(n, n);
    p[(0, 0)] = q;
    for _ in 0..80 {
        p = &p + &m * &p * m.transpose();
        m = &m * &m;
        let norm = m.norm();
        if !norm.is_finite() || norm > 1e150 {
            return None;
        }
        if norm < 1e-30 {
            return Some(p[(0, 0)]);
        }
    }
    None
}

/// Stationary variance (m²) of the PI loop `x[k+1] = x[k] − a x[k−d] − c Σ_{j≤k−d} x[j] + w`
/// (see [`pi_loop_spectral_radius`]) driven by white `w` of variance `brownian_var_m2`; `None`
/// when unstable. State `(x[k], …, x[k−d], S[k−d−1])` with `S` the running sum, so that
/// `x[k+1] = x[k] − (a + c) x[k−d] − c S[k−d−1] + w` and `S[k−d] = S[k−d−1] + x[k−d]`; the
/// discrete Lyapunov equation is solved by doubling as in [`delayed_p_loop_variance_m2`].
pub fn delayed_pi_loop_variance_m2(
    a: f64,
    c: f64,
    delay_ticks: usize,
    brownian_var_m2: f64,
) -> Option<f64> {
    let d = delay_ticks;
    let n = d + 2;
    let mut m = DMatrix::<f64>::zeros(n, n);
    m[(0, 0)] = 1.0;
    m[(0, d)] -= a + c;
    m[(0, n - 1)] -= c;
    for i in 1..=d {
        m[(i, i - 1)] = 1.0;
    }
    m[(n - 1, d)] = 1.0;
    m[(n - 1, n - 1)] = 1.0;
    stationary_first_variance(m, brownian_var_m2)
}

/// Spectral radius of the PI loop with a `delay_ticks`-tick measurement delay (001:(15)–(17)
/// with an integral term): with `x = p − p_d`, `a = K_p T/γ` and `c = K_i T²/γ`,
/// `x[k+1] = x[k] − a x[k−d] − c Σ_{j ≤ k−d} x[j]`, whose characteristic polynomial is
/// `(z − 1)² z^d + a (z − 1) + c z`. The loop is stable when the radius is below 1; `c = 0`
/// is the P loop (its root at 1 from the added integrator state cancels), so only `c > 0` is
/// meaningful here.
pub fn pi_loop_spectral_radius(a: f64, c: f64, delay_ticks: usize) -> f64 {
    // Coefficients of z^(d+2) + q_{d+1} z^(d+1) + ... + q_0, highest first after the leading 1.
    let d = delay_ticks;
    let n = d + 2;
    let mut q = vec![0.0; n + 1]; // q[i] multiplies z^i
    q[n] = 1.0;
    q[n - 1] += -2.0;
    q[n - 2] += 1.0;
    q[1] += a + c;
    q[0] += -a;
    let mut comp = DMatrix::<f64>::zeros(n, n);
    for i in 0..n {
        comp[(0, i)] = -q[n - 1 - i];
    }
    for i in 1..n {
        comp[(i, i - 1)] = 1.0;
    }
    comp.complex_eigenvalues()
        .iter()
        .map(|e| e.norm())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pi_loop_theory_matches_a_direct_simulation() {
        // Half the Jury gain, an integral time of 20 ticks: the radius from the polynomial
        // equals the decay rate of the simulated loop, and a constant disturbance is removed.
        let a = 0.5 * (5f64.sqrt() - 1.0) / 2.0;
        let c = a / 20.0;
        let rho = pi_loop_spectral_radius(a, c, 2);
        assert!(rho < 1.0, "{rho}");
        let (mut x, mut sum) = (vec![1.0, 1.0, 1.0], 0.0);
        let disturbance = 0.01; // per tick, in position units
        for k in 2..4000 {
            sum += x[k - 2];
            let next = x[k] - a * x[k - 2] - c * sum + disturbance;
            x.push(next);
        }
        assert!(x[3999].abs() < 1e-9, "PI leaves {}", x[3999]);
        // The envelope decays at rho per tick (measured over 200 ticks well after the start).
        let env = |k: usize| x[k..k + 40].iter().map(|v| v.abs()).fold(0.0, f64::max);
        let ratio = (env(600) / env(400)).powf(1.0 / 200.0);
        assert!((ratio - rho).abs() < 0.02, "{ratio} vs {rho}");
        // Far too much integral gain destabilises it.
        assert!(pi_loop_spectral_radius(a, 0.5, 2) > 1.0);
        assert!(delayed_pi_loop_variance_m2(a, 0.5, 2, 1.0).is_none());
    }

    #[test]
    fn pi_variance_matches_a_long_simulation() {
        // As for the P loop: Monte-Carlo with a seeded LCG + Box–Muller, T_i = 20 ticks.
        let (a, d) = (0.309, 2usize);
        let c = a / 20.0;
        let mut state: u64 = 987654321;
        let mut uni = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let mut x = vec![0.0f64; d + 1];
        let mut sum = 0.0; // Σ x[j], j ≤ k − d
        let (mut s2, mut n) = (0.0, 0usize);
        for k in 0..400_000 {
            let w = (-2.0 * uni().ln()).sqrt() * (2.0 * std::f64::consts::PI * uni()).cos();
            sum += x[d];
            let next = x[0] - a * x[d] - c * sum + w;
            x.rotate_right(1);
            x[0] = next;
            if k > 2000 {
                s2 += next * next;
                n += 1;
            }
        }
        let sim = s2 / n as f64;
        let th = delayed_pi_loop_variance_m2(a, c, d, 1.0).unwrap();
        assert!((sim / th - 1.0).abs() < 0.04, "sim {sim} theory {th}");
        // The integral term costs variance: above the P loop's.
        assert!(th > delayed_p_loop_variance_m2(a, d, 1.0, 0.0).unwrap());
    }

    #[test]
    fn jury_bound_for_the_papers_probe() {
        // Issue note: 2.25 µm probe, η = 1 mPa·s, 1.6 kHz → 41.94 pN/µm.
        let g = stokes_drag_n_s_per_m(2.25e-6, 1.0e-3);
        let k = jury_max_gain_n_per_m(g, 1.0 / 1600.0);
        assert!((k * 1e12 / 1e6 - 41.94).abs() < 0.01, "{}", k * 1e6);
    }

    #[test]
    fn thermal_force_for_the_papers_probe() {
        // sqrt(2 k_B T γ/Δt) for r = 2.25 µm, η = 1 mPa·s, 298 K, 1.6 kHz = 0.747 pN.
        let g = stokes_drag_n_s_per_m(2.25e-6, 1.0e-3);
        let f = thermal_force_std_n(g, 298.0, 1.0 / 1600.0);
        assert!((f * 1e12 - 0.747).abs() < 0.001, "{}", f * 1e12);
    }

    #[test]
    fn no_delay_matches_closed_form() {
        // d = 0: x[k+1] = (1−a) x[k] + w → var = q / (1 − (1−a)²).
        let (a, q) = (0.3, 2.0);
        let v = delayed_p_loop_variance_m2(a, 0, q, 0.0).unwrap();
        assert!((v - q / (1.0 - (1.0 - a) * (1.0 - a))).abs() < 1e-12);
    }

    #[test]
    fn stability_edge_is_the_jury_bound() {
        let edge = (5f64.sqrt() - 1.0) / 2.0;
        assert!(delayed_p_loop_variance_m2(edge * 0.99, 2, 1.0, 0.0).is_some());
        assert!(delayed_p_loop_variance_m2(edge * 1.01, 2, 1.0, 0.0).is_none());
    }

    #[test]
    fn variance_matches_a_long_simulation() {
        // Monte-Carlo check of the Lyapunov solution with a tiny LCG + Box–Muller (seeded).
        let (a, d) = (0.309, 2usize);
        let mut state: u64 = 12345;
        let mut uni = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let mut x = vec![0.0f64; d + 1];
        let (mut s2, mut n) = (0.0, 0usize);
        for k in 0..400_000 {
            let w = (-2.0 * uni().ln()).sqrt() * (2.0 * std::f64::consts::PI * uni()).cos();
            let next = x[0] - a * x[d] + w;
            x.rotate_right(1);
            x[0] = next;
            if k > 1000 {
                s2 += next * next;
                n += 1;
            }
        }
        let sim = s2 / n as f64;
        let th = delayed_p_loop_variance_m2(a, d, 1.0, 0.0).unwrap();
        // 400k strongly correlated samples (correlation time ~10 ticks): ~1% standard error.
        assert!((sim / th - 1.0).abs() < 0.04, "sim {sim} theory {th}");
    }
}
