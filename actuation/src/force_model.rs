//! Force models quadratic in six inputs, and their Jacobians.
//!
//! Both force models of the papers have the same shape: a normalised six-vector `x` maps to
//! normalised tip fluxes `Φ̂ = M x`, and the force is `F = g · F̂(p̂, Φ̂)` with the dimensionless
//! `F̂_k = Φ̂ᵀ L_k(p̂) Φ̂` of [`crate::pole_model`], i.e. `F̂_k = xᵀ N_k x` with `N_k = Mᵀ L_k M`.
//!
//! | model | `x` | `M` | `g` | physical input |
//! |---|---|---|---|---|
//! | current-based 001:(1) ([`CurrentForceModel`]) | `Î = I/I_max` | `K_I` | `g_I I_max²` | `I = I_max x` (A) |
//! | flux-based 000:(5) ([`FluxForceModel`]) | `Φ̄ = D̄_H v_H` | `I₆` | `g_H` | `v_H = D̄_H⁻¹ x` (V) |
//!
//! [`QuadraticForceModel`] holds `(ℓ, M, g, output map)` and gives the force, the Jacobian in
//! the inputs `∂F/∂u` and the Jacobian in the position `∂F/∂p` (both analytic), and the
//! matrices `N_k(p̂)` the allocators invert.
//!
//! **Jacobian in p, analytically.** `F̂ = 2 G b` with `b = Σ Φ̂_i w_i`, `G = Σ Φ̂_i W_i`
//! ([`crate::pole_model`]). Differentiating, `∂F̂_j/∂p̂_m = 2 Σ_i Φ̂_i (T_i b)_jm + 2 (G G)_jm`,
//! where `T_i = ∂W_i/∂p̂` is the fully symmetric third derivative of the tip potential,
//! `(T b)_jm = −3 (b_j d_m + d_j b_m + (d·b) δ_jm)/r⁵ + 15 (d·b) d_j d_m / r⁷` (`d = p̂ − s_i`).

use nalgebra::{Matrix3, Matrix3x6, Matrix6, SMatrix, SVector, Vector3};

use crate::{pole_model, ActuationError, CurrentForceModel, N_POLES};

/// Six inputs (normalised, A or V by context).
pub type Vec6 = SVector<f64, N_POLES>;

/// A force model `F = g · F̂(p̂, M x)` (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct QuadraticForceModel {
    /// Pole-tip distance ℓ, m.
    pub pole_distance_m: f64,
    /// `M`: normalised input → normalised tip flux.
    pub flux_map: Matrix6<f64>,
    /// `g`, N: the force of unit normalised input.
    pub force_scale_n: f64,
    /// Physical input (A or V) per normalised input.
    pub output_map: Matrix6<f64>,
    /// Inverse of `output_map`.
    pub input_map: Matrix6<f64>,
    /// Unit of the physical input ("A" or "V").
    pub unit: &'static str,
}

impl QuadraticForceModel {
    /// Assemble a model; `output_map` must be invertible.
    pub fn new(
        pole_distance_m: f64,
        flux_map: Matrix6<f64>,
        force_scale_n: f64,
        output_map: Matrix6<f64>,
        unit: &'static str,
    ) -> Result<Self, ActuationError> {
        let input_map = output_map
            .try_inverse()
            .ok_or(ActuationError::BadParameter {
                name: "output map",
                value: output_map.determinant(),
                why: "must be invertible",
            })?;
        Ok(Self {
            pole_distance_m,
            flux_map,
            force_scale_n,
            output_map,
            input_map,
            unit,
        })
    }

    /// `p̂ = p/ℓ`.
    pub fn p_hat(&self, pos_a: &Vector3<f64>) -> Vector3<f64> {
        pos_a / self.pole_distance_m
    }

    /// Normalised input of a physical input vector (A or V).
    pub fn normalise(&self, u: &Vec6) -> Vec6 {
        self.input_map * u
    }

    /// Physical input (A or V) of a normalised input.
    pub fn denormalise(&self, x: &Vec6) -> Vec6 {
        self.output_map * x
    }

    /// Dimensionless force `F̂(p̂, M x)`.
    pub fn force_hat(&self, p_hat: &Vector3<f64>, x: &Vec6) -> Vector3<f64> {
        self.force_hat_at(&pole_model::TipTerms::at(p_hat), x)
    }

    /// [`QuadraticForceModel::force_hat`] with the tip terms of p̂ computed once.
    pub fn force_hat_at(&self, terms: &pole_model::TipTerms, x: &Vec6) -> Vector3<f64> {
        let phi: [f64; N_POLES] = (self.flux_map * x).into();
        terms.force_hat(&phi)
    }

    /// `F̂` and `∂F̂/∂x` (3×6) at `p̂`.
    pub fn force_hat_and_jacobian(
        &self,
        p_hat: &Vector3<f64>,
        x: &Vec6,
    ) -> (Vector3<f64>, Matrix3x6<f64>) {
        let phi = self.flux_map * x;
        let mut terms = [(Vector3::zeros(), Matrix3::zeros()); N_POLES];
        let mut b = Vector3::zeros();
        let mut g = Matrix3::zeros();
        for (i, t) in terms.iter_mut().enumerate() {
            *t = pole_model::tip_term(i, p_hat);
            b += t.0 * phi[i];
            g += t.1 * phi[i];
        }
        let mut j_phi = Matrix3x6::zeros();
        for (i, (w, wj)) in terms.iter().enumerate() {
            j_phi.set_column(i, &(2.0 * (wj * b + g * w)));
        }
        (2.0 * g * b, j_phi * self.flux_map)
    }

    /// `∂F̂/∂p̂` (3×3) at `p̂` for input `x`.
    pub fn jacobian_p_hat(&self, p_hat: &Vector3<f64>, x: &Vec6) -> Matrix3<f64> {
        let phi = self.flux_map * x;
        let mut b = Vector3::zeros();
        let mut g = Matrix3::zeros();
        for i in 0..N_POLES {
            let (w, wj) = pole_model::tip_term(i, p_hat);
            b += w * phi[i];
            g += wj * phi[i];
        }
        let mut tb = Matrix3::zeros();
        for i in 0..N_POLES {
            let d = p_hat - pole_model::tip_vector(i);
            let r2 = d.norm_squared();
            let r5 = r2 * r2 * r2.sqrt();
            let r7 = r5 * r2;
            let db = d.dot(&b);
            let t = -(b * d.transpose() + d * b.transpose() + Matrix3::identity() * db)
                * (3.0 / r5)
                + d * d.transpose() * (15.0 * db / r7);
            tb += t * phi[i];
        }
        2.0 * tb + 2.0 * g * g
    }

    /// The three `N_k(p̂) = Mᵀ L_k M` with `F̂_k = xᵀ N_k x`.
    pub fn n_matrices(&self, p_hat: &Vector3<f64>) -> [Matrix6<f64>; 3] {
        n_matrices_of(&self.flux_map, p_hat)
    }

    /// Force (N) at `pos_a` (m, frame A) for physical inputs `u` (A or V).
    pub fn force_a(&self, pos_a: &Vector3<f64>, u: &Vec6) -> Vector3<f64> {
        self.force_hat(&self.p_hat(pos_a), &self.normalise(u)) * self.force_scale_n
    }

    /// `∂F/∂u` (N per A or V) at `pos_a`.
    pub fn jacobian_inputs(&self, pos_a: &Vector3<f64>, u: &Vec6) -> Matrix3x6<f64> {
        let (_, j) = self.force_hat_and_jacobian(&self.p_hat(pos_a), &self.normalise(u));
        j * self.input_map * self.force_scale_n
    }

    /// `∂F/∂p` (N/m) at `pos_a`: the magnetic stiffness of the trap.
    pub fn jacobian_position(&self, pos_a: &Vector3<f64>, u: &Vec6) -> Matrix3<f64> {
        self.jacobian_p_hat(&self.p_hat(pos_a), &self.normalise(u))
            * (self.force_scale_n / self.pole_distance_m)
    }
}

/// The `N_k(p̂)` of the inputs `x'` of a flux map F (6×D, `φ = F x'`): `FᵀL_kF`. With
/// `F = M U` for a 6×D basis U of the inputs (`x = U x'`) these are `UᵀN_kU`.
pub fn n_matrices_of<const D: usize>(
    flux_map: &SMatrix<f64, 6, D>,
    p_hat: &Vector3<f64>,
) -> [SMatrix<f64, D, D>; 3] {
    // Fᵀ L_k F = (FᵀP_k)(FᵀW)ᵀ + (FᵀW)(FᵀP_k)ᵀ ([`pole_model::l_factors`]).
    let (w, p) = pole_model::l_factors(p_hat);
    let mt = flux_map.transpose();
    let q = mt * w;
    let n = |pk: &SMatrix<f64, 6, 3>| {
        let a = (mt * pk) * q.transpose();
        a + a.transpose()
    };
    [n(&p[0]), n(&p[1]), n(&p[2])]
}

impl CurrentForceModel {
    /// 001:(1) as a [`QuadraticForceModel`]: `x = Î`, `M = K_I`, `g = g_I I_max²`.
    pub fn quadratic(&self) -> QuadraticForceModel {
        QuadraticForceModel::new(
            self.pole_distance_m,
            self.k_i,
            self.force_scale_n(),
            Matrix6::identity() * self.max_current_a,
            "A",
        )
        .expect("I_max > 0 makes the output map invertible")
    }
}

/// The flux-based model 000:(5): `F = g_H Σ_ij Φ̄_i Φ̄_j ∇(u_i·u_j / r̂_i² r̂_j²)`,
/// `Φ̄ = D̄_H v_H`, with the normalised Hall gains `D̄_H = D_H/‖D_H‖` and `g_H = ‖D_H‖²`
/// (the norm is the Frobenius norm: 000 IV.C's D̄_H has unit Frobenius norm to rounding).
#[derive(Debug, Clone, PartialEq)]
pub struct FluxForceModel {
    /// ℓ, m.
    pub pole_distance_m: f64,
    /// Diagonal of `D̄_H` (dimensionless).
    pub d_bar_h: [f64; N_POLES],
    /// `g_H`, N/V².
    pub g_h_n_per_v2: f64,
}

impl FluxForceModel {
    /// 000 IV.C: `D̄_H = diag(0.444, 0.364, 0.445, 0.436, 0.353, 0.436)`, `g_H = 4.741 pN/V²`
    /// for the 2.25 µm probe, ℓ = 500 µm.
    pub fn paper_000() -> Self {
        Self {
            pole_distance_m: 500e-6,
            d_bar_h: [0.444, 0.364, 0.445, 0.436, 0.353, 0.436],
            g_h_n_per_v2: 4.741e-12,
        }
    }

    /// Check the parameters: all positive and finite.
    pub fn validate(&self) -> Result<(), ActuationError> {
        for (name, v) in std::iter::once(("pole_distance_m", self.pole_distance_m))
            .chain(std::iter::once(("g_h_n_per_v2", self.g_h_n_per_v2)))
            .chain(self.d_bar_h.iter().map(|&d| ("d_bar_h", d)))
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(ActuationError::BadParameter {
                    name,
                    value: v,
                    why: "must be finite and > 0",
                });
            }
        }
        Ok(())
    }

    /// As a [`QuadraticForceModel`]: `x = Φ̄`, `M = I`, `g = g_H`, `v_H = D̄_H⁻¹ x`.
    pub fn quadratic(&self) -> Result<QuadraticForceModel, ActuationError> {
        self.validate()?;
        let d_inv = Matrix6::from_diagonal(&Vec6::from_fn(|i, _| 1.0 / self.d_bar_h[i]));
        QuadraticForceModel::new(
            self.pole_distance_m,
            Matrix6::identity(),
            self.g_h_n_per_v2,
            d_inv,
            "V",
        )
    }
}

/// Scale an input vector (A or V) uniformly so that no entry exceeds `limit`; returns the
/// scaled vector and the scale `s ≤ 1`. Because the force is a pure quadratic form in the
/// inputs, `F(s u) = s² F(u)` **exactly**: the force keeps its direction and loses magnitude
/// by `s²` (the direction-keeping saturation of issue 3; 001 II.A's 3 A limit).
pub fn saturate_keeping_direction(u: &Vec6, limit: f64) -> (Vec6, f64) {
    let peak = u.amax();
    if peak <= limit || peak == 0.0 {
        (*u, 1.0)
    } else {
        let s = limit / peak;
        (u * s, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn models() -> Vec<QuadraticForceModel> {
        vec![
            CurrentForceModel::hexapole_default().quadratic(),
            FluxForceModel::paper_000().quadratic().unwrap(),
        ]
    }

    #[test]
    fn jacobians_match_central_differences() {
        let u = Vec6::from_column_slice(&[0.8, -0.3, 1.2, 0.1, -0.9, 0.4]);
        let pos = Vector3::new(12e-6, -30e-6, 21e-6);
        for m in models() {
            let f0 = m.force_a(&pos, &u);
            let ju = m.jacobian_inputs(&pos, &u);
            let jp = m.jacobian_position(&pos, &u);
            for k in 0..6 {
                let mut e = Vec6::zeros();
                e[k] = 1e-6;
                let num = (m.force_a(&pos, &(u + e)) - m.force_a(&pos, &(u - e))) / 2e-6;
                assert!(
                    (num - ju.column(k)).norm() < 1e-7 * ju.norm(),
                    "{} input {k}",
                    m.unit
                );
            }
            for k in 0..3 {
                let mut e = Vector3::zeros();
                e[k] = 1e-9;
                let num = (m.force_a(&(pos + e), &u) - m.force_a(&(pos - e), &u)) / 2e-9;
                assert!(
                    (num - jp.column(k)).norm() < 1e-6 * jp.norm(),
                    "{} axis {k}: {num} vs {}",
                    m.unit,
                    jp.column(k)
                );
            }
            // Quadratic: F = ½ (∂F/∂u) u.
            assert!((ju * u * 0.5 - f0).norm() < 1e-12 * f0.norm());
        }
    }

    #[test]
    fn n_matrices_reproduce_the_force() {
        let x = Vec6::from_column_slice(&[0.3, -0.1, 0.2, 0.05, -0.25, 0.1]);
        let p = Vector3::new(0.05, 0.02, -0.07);
        for m in models() {
            let n = m.n_matrices(&p);
            let f = m.force_hat(&p, &x);
            for k in 0..3 {
                assert!((x.dot(&(n[k] * x)) - f[k]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn flux_model_unit_norm_and_gain() {
        // 000 IV.C's D̄_H has Frobenius norm 1 to the printed rounding (1.016).
        let d = FluxForceModel::paper_000().d_bar_h;
        let n = d.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 0.02, "{n}");
        // Equal voltage pattern of a +x pull at the centre: 1 V on P1, −1 V on P2 through
        // D̄_H gives F_x = g_H · 2(Φ̄1 − Φ̄2)·2(Φ̄1 + Φ̄2) by 001:(2)'s algebra (fluxes instead of
        // currents), which is a pure-x force.
        let m = FluxForceModel::paper_000().quadratic().unwrap();
        let v = Vec6::from_column_slice(&[1.0, -1.0, 0.0, 0.0, 0.0, 0.0]);
        let f = m.force_a(&Vector3::zeros(), &v);
        let (p1, p2) = (d[0], -d[1]);
        let want = 4.741e-12 * 2.0 * (p1 - p2) * 2.0 * (p1 + p2);
        assert!(
            (f[0] - want).abs() < 1e-24 && f[1].abs() < 1e-24 && f[2].abs() < 1e-24,
            "{f}"
        );
    }

    #[test]
    fn saturation_keeps_the_force_direction() {
        let m = CurrentForceModel::hexapole_default().quadratic();
        let u = Vec6::from_column_slice(&[4.5, -1.0, 2.0, 0.5, -3.5, 0.2]);
        let pos = Vector3::new(20e-6, 5e-6, -10e-6);
        let (us, s) = saturate_keeping_direction(&u, 3.0);
        assert!((us.amax() - 3.0).abs() < 1e-12);
        let (f, fs) = (m.force_a(&pos, &u), m.force_a(&pos, &us));
        assert!((fs - f * s * s).norm() < 1e-12 * f.norm());
        assert!((fs.normalize() - f.normalize()).norm() < 1e-12);
    }
}
