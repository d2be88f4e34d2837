//! The monopole pole-tip model behind 000:(2) and 001:(1).
//!
//! Each sharp pole tip i, at normalised position `s_i` (±1 on an axis of A), is treated as a
//! magnetic point source of flux Φ_i. Its flux density at the normalised probe position p̂ is
//! `B_i = Φ_i/(4π ℓ²) · w_i` with `w_i = (p̂ − s_i)/|p̂ − s_i|³ = u_i / r̂_i²`, so the total field is
//! `B = 1/(4π ℓ²) · Σ_i Φ_i w_i`, and `|B|² = 1/((4π)² ℓ⁴) · Σ_ij Φ_i Φ_j (u_i·u_j)/(r̂_i² r̂_j²)`:
//! exactly the quadratic form of 000:(2).
//!
//! **Gradient, analytically.** With the Jacobian `W_i = ∂w_i/∂p̂ = I/r̂_i³ − 3 d_i d_iᵀ/r̂_i⁵`
//! (`d_i = p̂ − s_i`, symmetric), `∇̂(w_i·w_j) = W_i w_j + W_j w_i`. Summed,
//! `Σ_ij Φ_i Φ_j ∇̂(w_i·w_j) = 2 (Σ_i Φ_i W_i)(Σ_j Φ_j w_j)`, which [`force_hat`] evaluates in O(6)
//! instead of O(36). The three 6×6 matrices `L_k` of 001:(1) are `L_k,ij = (W_i w_j + W_j w_i)_k`
//! ([`l_matrices`]).

use nalgebra::{Matrix3, Matrix6, SMatrix, Vector3};

use crate::N_POLES;

/// Normalised tip positions s_i in the actuation frame: poles 1..6 on +x, −x, +y, −y, +z, −z.
pub const TIPS_HAT: [[f64; 3]; N_POLES] = [
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
];

/// Normalised position `s_i` of tip i.
#[inline]
pub fn tip_vector(i: usize) -> Vector3<f64> {
    tip(i)
}

#[inline]
fn tip(i: usize) -> Vector3<f64> {
    Vector3::new(TIPS_HAT[i][0], TIPS_HAT[i][1], TIPS_HAT[i][2])
}

/// `w_i(p̂)` and its Jacobian `W_i(p̂)` for tip i.
#[inline]
pub fn tip_term(i: usize, p_hat: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let d = p_hat - tip(i);
    let r2 = d.norm_squared();
    let r = r2.sqrt();
    let r3 = r2 * r;
    let r5 = r3 * r2;
    let w = d / r3;
    let jac = Matrix3::identity() / r3 - (d * d.transpose()) * (3.0 / r5);
    (w, jac)
}

/// Dimensionless field `Σ_i Φ_i w_i` (multiply by `1/(4π ℓ²)` and the flux unit for tesla).
pub fn field_hat(p_hat: &Vector3<f64>, flux: &[f64; N_POLES]) -> Vector3<f64> {
    (0..N_POLES).fold(Vector3::zeros(), |acc, i| {
        acc + tip_term(i, p_hat).0 * flux[i]
    })
}

/// Dimensionless force `Σ_ij Φ_i Φ_j ∇̂(u_i·u_j / r̂_i² r̂_j²)` of 000:(2), evaluated as
/// `2 (Σ Φ_i W_i)(Σ Φ_j w_j)`.
pub fn force_hat(p_hat: &Vector3<f64>, flux: &[f64; N_POLES]) -> Vector3<f64> {
    TipTerms::at(p_hat).force_hat(flux)
}

/// The six tips' `(w_i, W_i)` at one p̂ ([`tip_term`]), for callers that evaluate the force of
/// several inputs at the same position.
#[derive(Debug, Clone, Copy)]
pub struct TipTerms([(Vector3<f64>, Matrix3<f64>); N_POLES]);

impl TipTerms {
    /// The terms at p̂.
    #[inline]
    pub fn at(p_hat: &Vector3<f64>) -> Self {
        let mut terms = [(Vector3::zeros(), Matrix3::zeros()); N_POLES];
        for (i, t) in terms.iter_mut().enumerate() {
            *t = tip_term(i, p_hat);
        }
        Self(terms)
    }

    /// [`force_hat`] at these terms' p̂.
    #[inline]
    pub fn force_hat(&self, flux: &[f64; N_POLES]) -> Vector3<f64> {
        let mut b = Vector3::zeros();
        let mut g = Matrix3::zeros();
        for ((w, jac), &phi) in self.0.iter().zip(flux) {
            b += w * phi;
            g += jac * phi;
        }
        2.0 * g * b
    }
}

/// The three symmetric 6×6 matrices `L_x, L_y, L_z(p̂)` with `F̂_k = Φᵀ L_k Φ`.
pub fn l_matrices(p_hat: &Vector3<f64>) -> [Matrix6<f64>; 3] {
    let (w, p) = l_factors(p_hat);
    let l = |pk: &SMatrix<f64, 6, 3>| {
        let a = pk * w.transpose();
        a + a.transpose()
    };
    [l(&p[0]), l(&p[1]), l(&p[2])]
}

/// The factors of [`l_matrices`]: `L_k = P_k Wᵀ + W P_kᵀ`, where row i of W (6×3) is `w_iᵀ`
/// and row i of `P_k` is row k of the (symmetric) Jacobian `W_i`, since entry (i, j) of
/// `L_k` is component k of `W_i w_j + W_j w_i`. Callers that transform L (`FᵀL_k F`) apply
/// the transform to the 6×3 factors, a third of the work of transforming the 6×6 matrices.
pub fn l_factors(p_hat: &Vector3<f64>) -> (SMatrix<f64, 6, 3>, [SMatrix<f64, 6, 3>; 3]) {
    let mut w = SMatrix::<f64, 6, 3>::zeros();
    let mut p = [SMatrix::<f64, 6, 3>::zeros(); 3];
    for i in 0..N_POLES {
        let (wi, jac) = tip_term(i, p_hat);
        w.set_row(i, &wi.transpose());
        for (k, pk) in p.iter_mut().enumerate() {
            pk.set_row(i, &jac.row(k));
        }
    }
    (w, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sq_field(p: &Vector3<f64>, flux: &[f64; 6]) -> f64 {
        field_hat(p, flux).norm_squared()
    }

    #[test]
    fn force_is_gradient_of_squared_field() {
        // Central differences of |B̂|² against the analytic gradient at an off-centre point.
        let flux = [0.3, -0.2, 0.5, 0.1, -0.4, 0.25];
        let p = Vector3::new(0.07, -0.03, 0.05);
        let f = force_hat(&p, &flux);
        let h = 1e-6;
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = h;
            let num = (sq_field(&(p + e), &flux) - sq_field(&(p - e), &flux)) / (2.0 * h);
            assert!((num - f[k]).abs() < 1e-7 * f.norm().max(1.0), "axis {k}");
        }
    }

    #[test]
    fn l_matrices_reproduce_the_quadratic_form() {
        let flux = [0.3, -0.2, 0.5, 0.1, -0.4, 0.25];
        let p = Vector3::new(-0.02, 0.04, 0.09);
        let l = l_matrices(&p);
        let phi = nalgebra::SVector::<f64, 6>::from_row_slice(&flux);
        let f = force_hat(&p, &flux);
        for k in 0..3 {
            assert!((phi.dot(&(l[k] * phi)) - f[k]).abs() < 1e-12);
            assert!((l[k] - l[k].transpose()).abs().max() < 1e-12);
        }
    }

    #[test]
    fn centre_force_matches_001_eq2() {
        // 001:(2): F̂_x(0, Î) = 2(Î1−Î2)[2(Î1+Î2) − (Î3+Î4) − (Î5+Î6)], and cyclically.
        let i = [0.3, -0.2, 0.5, 0.1, -0.4, 0.25];
        let f = force_hat(&Vector3::zeros(), &i);
        let fx = 2.0 * (i[0] - i[1]) * (2.0 * (i[0] + i[1]) - (i[2] + i[3]) - (i[4] + i[5]));
        let fy = 2.0 * (i[2] - i[3]) * (2.0 * (i[2] + i[3]) - (i[0] + i[1]) - (i[4] + i[5]));
        let fz = 2.0 * (i[4] - i[5]) * (2.0 * (i[4] + i[5]) - (i[0] + i[1]) - (i[2] + i[3]));
        assert!((f - Vector3::new(fx, fy, fz)).norm() < 1e-12, "{f:?}");
    }
}
