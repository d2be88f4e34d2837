//! The current-based quadratic force model 001:(1):
//! `F(p, I) = g_I I_max² Îᵀ K_Iᵀ L(p̂) K_I Î`.
//!
//! **Which `K_I`.** We take the lumped magnetic circuit of 000 II.B (Hopkinson's law,
//! `Φ = (N_c/R_a) K_I I`) with all six poles joined by the common yoke (001 II.A) and equal pole
//! reluctances. Flux conservation at the yoke makes the six tip fluxes sum to zero, so
//! `K_I = I₆ − (1/6) 1 1ᵀ`: the coil currents minus their mean. It is symmetric, as 001 II.A
//! says `K_I` is. The data-driven alternative, 000:(7)'s measured coupling matrix B, is not
//! symmetric and not zero-sum; a rig file may set any `K_I` (issue 3 brings B in through the flux
//! dynamics). At the centre, common-mode flux exerts no force (Σ w_i = 0 and Σ W_i = 0 there),
//! so 001:(2)–(4) hold with this `K_I` exactly as printed (pinned in a test).
//!
//! **Which `g_I`.** From 000:(2), `g_Φ = Vχ/(2μ₀) / ((4π)² ℓ⁵)` with tip flux `Φ = k_Φ K_I I`.
//! The flux per ampere `k_Φ` follows from the measured centre field per ampere of one coil,
//! 001 II.A ("about 100 Gauss ... when applying 1-A current to one of the six poles"): with
//! this `K_I` one coil at 1 A gives `|B(0)| = k_Φ/(4π ℓ²)`, so `k_Φ = 4π ℓ² B₁`. Then
//! `g_I = g_Φ k_Φ² = Vχ B₁² / (2 μ₀ ℓ)` in N/A².

use nalgebra::{Matrix6, Vector3};

use crate::{pole_model, ActuationError, Currents, N_POLES};
use magservo_core::constants::MU0_H_PER_M;

/// 001:(1) with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct CurrentForceModel {
    /// Distance from the workspace centre to each pole tip ℓ, m (001 II.A: 500 µm).
    pub pole_distance_m: f64,
    /// Flux distribution matrix `K_I` (dimensionless).
    pub k_i: Matrix6<f64>,
    /// Force gain `g_I`, N/A².
    pub g_i_n_per_a2: f64,
    /// `I_max` of 001:(1), A (001 II.A: 3 A coil limit).
    pub max_current_a: f64,
}

/// Parameters from which [`CurrentForceModel::from_physics`] derives `g_I`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeMagnetics {
    /// Probe radius, m.
    pub radius_m: f64,
    /// Effective volume susceptibility χ of the probe (dimensionless, SI).
    pub susceptibility: f64,
    /// Field magnitude at the centre per ampere in one coil, T/A (001 II.A: 0.01 T/A).
    pub centre_field_per_amp_t: f64,
}

impl CurrentForceModel {
    /// The common-yoke `K_I = I − 11ᵀ/6` described in the module docs.
    pub fn common_yoke_k_i() -> Matrix6<f64> {
        Matrix6::identity() - Matrix6::from_element(1.0 / N_POLES as f64)
    }

    /// Build the model, deriving `g_I = Vχ B₁²/(2 μ₀ ℓ)` from the probe and the measured
    /// centre field per ampere.
    pub fn from_physics(
        pole_distance_m: f64,
        k_i: Matrix6<f64>,
        probe: ProbeMagnetics,
        max_current_a: f64,
    ) -> Result<Self, ActuationError> {
        positive("pole_distance_m", pole_distance_m)?;
        positive("radius_m", probe.radius_m)?;
        positive("susceptibility", probe.susceptibility)?;
        positive("centre_field_per_amp_t", probe.centre_field_per_amp_t)?;
        positive("max_current_a", max_current_a)?;
        let volume = 4.0 / 3.0 * std::f64::consts::PI * probe.radius_m.powi(3);
        let g = volume * probe.susceptibility * probe.centre_field_per_amp_t.powi(2)
            / (2.0 * MU0_H_PER_M * pole_distance_m);
        Ok(Self {
            pole_distance_m,
            k_i,
            g_i_n_per_a2: g,
            max_current_a,
        })
    }

    /// The papers' rig: ℓ = 500 µm, common-yoke `K_I`, a 2.25 µm probe of χ = 1,
    /// 0.01 T/A, 3 A.
    pub fn hexapole_default() -> Self {
        Self::from_physics(
            500e-6,
            Self::common_yoke_k_i(),
            ProbeMagnetics {
                radius_m: 2.25e-6,
                susceptibility: 1.0,
                centre_field_per_amp_t: 0.01,
            },
            3.0,
        )
        .expect("default parameters are valid")
    }

    /// `g_I I_max²`, N: the force scale of 001:(1).
    pub fn force_scale_n(&self) -> f64 {
        self.g_i_n_per_a2 * self.max_current_a.powi(2)
    }

    /// Normalised tip fluxes `K_I Î`.
    pub fn flux_hat(&self, currents_a: &Currents) -> [f64; N_POLES] {
        let phi = self.k_i * (currents_a / self.max_current_a);
        phi.into()
    }

    /// Force on the probe at `pos_a` (m, frame A) for coil currents `currents_a` (A), N. 001:(1).
    pub fn force_a(&self, pos_a: &Vector3<f64>, currents_a: &Currents) -> Vector3<f64> {
        let p_hat = pos_a / self.pole_distance_m;
        pole_model::force_hat(&p_hat, &self.flux_hat(currents_a)) * self.force_scale_n()
    }
}

fn positive(name: &'static str, value: f64) -> Result<(), ActuationError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ActuationError::BadParameter {
            name,
            value,
            why: "must be finite and > 0",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_amp_in_one_coil_gives_the_configured_centre_field() {
        // |B(0)| = k_Φ/(4πℓ²)·|Σ Φ̂_i w_i| must equal B₁ = 0.01 T for 1 A in coil 1.
        let m = CurrentForceModel::hexapole_default();
        let mut i = Currents::zeros();
        i[0] = 1.0;
        let flux_hat = m.flux_hat(&i);
        let b_hat = pole_model::field_hat(&Vector3::zeros(), &flux_hat).norm() * m.max_current_a;
        // k_Φ/(4πℓ²) = B₁ by construction, so |B| = B₁ · b_hat.
        assert!((b_hat - 1.0).abs() < 1e-12, "{b_hat}");
    }

    #[test]
    fn force_scale_is_tens_of_piconewtons() {
        // Vχ B₁² I_max²/(2μ₀ℓ) = 4.77e-17·1·1e-4·9/(2·1.2566e-6·5e-4) = 34.2 pN.
        let m = CurrentForceModel::hexapole_default();
        assert!(
            (m.force_scale_n() - 34.17e-12).abs() < 0.05e-12,
            "{}",
            m.force_scale_n()
        );
    }

    #[test]
    fn common_mode_current_exerts_no_force() {
        let m = CurrentForceModel::hexapole_default();
        let i = Currents::from_element(1.5);
        assert!(m.force_a(&Vector3::new(3e-6, -5e-6, 8e-6), &i).norm() < 1e-25);
    }
}
