//! Lorenz–Mie scattering by a homogeneous sphere, and the special functions it needs.
//!
//! The scattering coefficients `a_n`, `b_n` follow Bohren & Huffman, *Absorption and Scattering
//! of Light by Small Particles* (1983), §4.4 and their program BHMIE (appendix A): Riccati–Bessel
//! functions `ψ_n(x)`, `ξ_n(x)` by upward recurrence, the logarithmic derivative `D_n(mx)` by
//! downward recurrence (stable for complex `m`), `n_stop = x + 4x^{1/3} + 2` terms. The
//! amplitude functions are BH (4.74): `S_1 = Σ (2n+1)/(n(n+1)) (a_n π_n + b_n τ_n)`,
//! `S_2 = Σ (2n+1)/(n(n+1)) (a_n τ_n + b_n π_n)`, with `π_n`, `τ_n` by BH (4.47). For an
//! incident wave `E_i = e^{ikz} x̂` the far field is
//! `E_s = e^{ikr}/(−ikr) (S_2 cos φ θ̂ − S_1 sin φ φ̂)` (BH (4.75) with (3.12)).

use nalgebra::Complex;

type C = Complex<f64>;

/// Mie coefficients `(a_n, b_n)`, n = 1..=n_stop, of a sphere with size parameter
/// `x = k a` (k the wavenumber in the medium, a the radius) and relative index `m`.
// Index loops mirror BH's recurrences term by term.
#[allow(clippy::needless_range_loop)]
pub fn coefficients(x: f64, m: C) -> Vec<(C, C)> {
    let n_stop = (x + 4.0 * x.cbrt() + 2.0).round() as usize;
    let mx = m * x;
    let n_mx = (n_stop as f64).max(mx.norm()).round() as usize + 15;
    // D_n(mx) by downward recurrence from D_{n_mx} = 0 (BH A.4).
    let mut d = vec![C::new(0.0, 0.0); n_mx + 1];
    for n in (1..=n_mx).rev() {
        let nf = C::new(n as f64, 0.0) / mx;
        d[n - 1] = nf - C::new(1.0, 0.0) / (d[n] + nf);
    }
    let (mut psi0, mut psi1) = (x.cos(), x.sin());
    let (mut chi0, mut chi1) = (-x.sin(), x.cos());
    let mut xi1 = C::new(psi1, -chi1);
    let mut out = Vec::with_capacity(n_stop);
    for n in 1..=n_stop {
        let nf = n as f64;
        let psi = (2.0 * nf - 1.0) * psi1 / x - psi0;
        let chi = (2.0 * nf - 1.0) * chi1 / x - chi0;
        let xi = C::new(psi, -chi);
        let da = d[n] / m + nf / x;
        let db = d[n] * m + nf / x;
        let a = (da * psi - psi1) / (da * xi - xi1);
        let b = (db * psi - psi1) / (db * xi - xi1);
        out.push((a, b));
        psi0 = psi1;
        psi1 = psi;
        chi0 = chi1;
        chi1 = chi;
        xi1 = C::new(psi1, -chi1);
    }
    out
}

/// Amplitude functions `(S_1, S_2)` at scattering angle θ with `mu = cos θ` (BH (4.74)).
pub fn amplitudes(coeffs: &[(C, C)], mu: f64) -> (C, C) {
    let (mut pi0, mut pi1) = (0.0, 1.0);
    let mut s1 = C::new(0.0, 0.0);
    let mut s2 = C::new(0.0, 0.0);
    for (i, &(a, b)) in coeffs.iter().enumerate() {
        let n = (i + 1) as f64;
        let tau = n * mu * pi1 - (n + 1.0) * pi0;
        let f = (2.0 * n + 1.0) / (n * (n + 1.0));
        s1 += (a * pi1 + b * tau) * f;
        s2 += (a * tau + b * pi1) * f;
        let pi2 = ((2.0 * n + 1.0) * mu * pi1 - (n + 1.0) * pi0) / n;
        pi0 = pi1;
        pi1 = pi2;
    }
    (s1, s2)
}

/// Extinction and scattering efficiencies `(Q_ext, Q_sca)` (BH (4.61), (4.62)).
pub fn efficiencies(x: f64, coeffs: &[(C, C)]) -> (f64, f64) {
    let mut ext = 0.0;
    let mut sca = 0.0;
    for (i, &(a, b)) in coeffs.iter().enumerate() {
        let w = 2.0 * (i + 1) as f64 + 1.0;
        ext += w * (a + b).re;
        sca += w * (a.norm_sqr() + b.norm_sqr());
    }
    (2.0 * ext / (x * x), 2.0 * sca / (x * x))
}

/// Bessel function J₀(x), absolute error below 1e-8 (rational approximations of
/// Numerical Recipes, 2nd ed., §6.5 `bessj0`).
pub fn j0(x: f64) -> f64 {
    let ax = x.abs();
    if ax < 8.0 {
        let y = x * x;
        let n = 57568490574.0
            + y * (-13362590354.0
                + y * (651619640.7 + y * (-11214424.18 + y * (77392.33017 + y * (-184.9052456)))));
        let d = 57568490411.0
            + y * (1029532985.0 + y * (9494680.718 + y * (59272.64853 + y * (267.8532712 + y))));
        n / d
    } else {
        let z = 8.0 / ax;
        let y = z * z;
        let xx = ax - 0.785398164;
        let p = 1.0
            + y * (-0.1098628627e-2
                + y * (0.2734510407e-4 + y * (-0.2073370639e-5 + y * 0.2093887211e-6)));
        let q = -0.1562499995e-1
            + y * (0.1430488765e-3
                + y * (-0.6911147651e-5 + y * (0.7621095161e-6 - y * 0.934935152e-7)));
        (std::f64::consts::FRAC_2_PI / ax).sqrt() * (xx.cos() * p - z * xx.sin() * q)
    }
}

/// Bessel function J₁(x), absolute error below 1e-8 (Numerical Recipes §6.5 `bessj1`).
pub fn j1(x: f64) -> f64 {
    let ax = x.abs();
    if ax < 8.0 {
        let y = x * x;
        let n = x
            * (72362614232.0
                + y * (-7895059235.0
                    + y * (242396853.1
                        + y * (-2972611.439 + y * (15704.48260 + y * (-30.16036606))))));
        let d = 144725228442.0
            + y * (2300535178.0 + y * (18583304.74 + y * (99447.43394 + y * (376.9991397 + y))));
        n / d
    } else {
        let z = 8.0 / ax;
        let y = z * z;
        let xx = ax - 2.356194491;
        let p = 1.0
            + y * (0.183105e-2
                + y * (-0.3516396496e-4 + y * (0.2457520174e-5 + y * (-0.240337019e-6))));
        let q = 0.04687499995
            + y * (-0.2002690873e-3
                + y * (0.8449199096e-5 + y * (-0.88228987e-6 + y * 0.105787412e-6)));
        let v = (std::f64::consts::FRAC_2_PI / ax).sqrt() * (xx.cos() * p - z * xx.sin() * q);
        if x < 0.0 {
            -v
        } else {
            v
        }
    }
}

/// Bessel function J₂(x) = 2J₁(x)/x − J₀(x), with its series below x = 0.1.
pub fn j2(x: f64) -> f64 {
    if x.abs() < 0.1 {
        let y = x * x / 4.0;
        y / 2.0 * (1.0 - y / 3.0 + y * y / 24.0)
    } else {
        2.0 * j1(x) / x - j0(x)
    }
}

/// Gauss–Legendre nodes and weights on `[a, b]` with `n` points (Newton on `P_n`).
pub fn gauss_legendre(n: usize, a: f64, b: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(n);
    let (mid, half) = ((a + b) / 2.0, (b - a) / 2.0);
    for i in 0..n {
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            let pn = if n == 0 { 1.0 } else { p1 };
            dp = n as f64 * (x * pn - p0) / (x * x - 1.0);
            let dx = pn / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        out.push((mid - half * x, half * 2.0 / ((1.0 - x * x) * dp * dp)));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bessel_values() {
        // Abramowitz & Stegun table 9.1.
        for (x, a, b) in [
            (1.0, 0.765_197_686_6, 0.440_050_585_7),
            (5.0, -0.177_596_771_3, -0.327_579_137_6),
            (10.0, -0.245_935_764_5, 0.043_472_746_2),
        ] {
            assert!((j0(x) - a).abs() < 2e-8, "J0({x})");
            assert!((j1(x) - b).abs() < 2e-8, "J1({x})");
        }
        // J₂(1) = 0.1149034849 (A&S 9.1); series and recurrence agree at the switch.
        assert!((j2(1.0) - 0.114_903_484_9).abs() < 3e-8);
        assert!((j2(0.0999999) - j2(0.1000001)).abs() < 1e-7);
    }

    #[test]
    fn gauss_legendre_integrates_polynomials_exactly() {
        let q = gauss_legendre(10, 0.0, 2.0);
        let s: f64 = q.iter().map(|(x, w)| w * x.powi(19)).sum();
        assert!((s - 2f64.powi(20) / 20.0).abs() < 1e-9 * s);
    }

    #[test]
    fn rayleigh_limit() {
        // x ≪ 1: Q_sca = (8/3) x⁴ |(m²−1)/(m²+2)|² (BH (5.8)).
        let (x, m) = (0.01, C::new(1.5, 0.0));
        let c = coefficients(x, m);
        let (_, q) = efficiencies(x, &c);
        let l = (m * m - 1.0) / (m * m + 2.0);
        let rayleigh = 8.0 / 3.0 * x.powi(4) * l.norm_sqr();
        assert!((q / rayleigh - 1.0).abs() < 1e-3, "{q} vs {rayleigh}");
    }

    #[test]
    fn lossless_sphere_conserves_energy_and_obeys_the_optical_theorem() {
        // A 2.25 µm polystyrene bead in water at 680 nm: x ≈ 27.6.
        let x = 2.0 * std::f64::consts::PI * 1.33 * 2.25 / 0.68;
        let c = coefficients(x, C::new(1.59 / 1.33, 0.0));
        let (ext, sca) = efficiencies(x, &c);
        assert!((ext - sca).abs() < 1e-9 * ext, "{ext} {sca}");
        // Optical theorem: Q_ext = 4/x² Re S(0) (BH (4.76)), through the amplitude functions.
        let (s1, s2) = amplitudes(&c, 1.0);
        assert!((s1 - s2).norm() < 1e-9 * s1.norm());
        assert!((4.0 / (x * x) * s1.re - ext).abs() < 1e-9 * ext);
        // Large spheres: Q_ext oscillates about 2 (extinction paradox) with van de Hulst's
        // interference structure, at most ~3.2 (BH Fig. 4.6); x ≈ 28, m = 1.2 is on it.
        assert!((1.5..3.3).contains(&ext), "{ext}");
    }

    #[test]
    fn bhmie_reference_case() {
        // BH appendix A test case: m = 1.55, x = 5.213 (r = 0.525 µm, λ = 0.6328 µm in air):
        // Q_ext = Q_sca = 3.10543, Q_back = 2.92534 (BH p. 482).
        let x = 2.0 * std::f64::consts::PI * 0.525 / 0.6328;
        let c = coefficients(x, C::new(1.55, 0.0));
        let (ext, sca) = efficiencies(x, &c);
        assert!((ext - 3.10543).abs() < 2e-5, "{ext}");
        assert!((sca - 3.10543).abs() < 2e-5, "{sca}");
        let (s1, _) = amplitudes(&c, -1.0);
        let q_back = 4.0 * s1.norm_sqr() / (x * x);
        assert!((q_back - 2.92534).abs() < 2e-4, "{q_back}");
    }
}
