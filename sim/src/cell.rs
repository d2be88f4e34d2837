//! A nonlinear viscoelastic cell surface for the probe to indent (000 IV.A–D).
//!
//! **Model.** The top of a cell lies below the probe; the probe (a sphere of radius `R`) first
//! touches it when its centre is at `contact_z_m` (frame M) and indents it by
//! `δ = max(0, contact_z − z) ≥ 0` as it moves down (−z). The surface acts on the probe along +z
//! with the viscoelastic Hertz force of a Kelvin–Voigt solid (Ting's solution for a monotonic
//! or slowly varying contact radius):
//!
//! * elastic part `f_E(δ) = k_H δ^{3/2}`, `k_H = (4/3) E/(1 − ν²) √R` (Hertz; E Young's
//!   modulus, ν Poisson's ratio, the probe rigid);
//! * damping part `γ_s(δ) δ̇` with `γ_s(δ) = τ k_s(δ)`, where `k_s = df_E/dδ = (3/2) k_H δ^{1/2}`
//!   is the contact stiffness and τ the material's retardation time (η_c/E).
//!
//! Both the elastic force coefficient `k_s` and the damping `γ_s` grow with the deformation, as
//! 000 IV.A describes ("both are deformation-dependent"). Over one servo tick the linearised
//! motion 000:(23) has `k_z ≈ k_s`, `γ_z = γ + γ_s` (γ the Stokes drag of the medium), and the
//! indentation gain of 000:(25) is `a_z = (1 − exp(−k_z Δt/γ_z))/k_z`
//! ([`CellSurface::indentation_gain_m_per_n`]), `Δt/γ` out of contact.
//!
//! **Defaults** ([`CellSurface::soft_cell`]): E = 500 Pa, ν = 0.5 (incompressible), τ = 1 ms —
//! a soft adherent cell probed with piconewton forces (AFM and magnetic-tweezer cell moduli
//! span 0.1–10 kPa). Under the 2.25 µm probe `k_H = 1.33 N/m^{3/2}`: 0.5 pN indents 5.2 nm
//! (k_s = 0.14 pN/nm) and 20 pN indents 61 nm (k_s = 0.49 pN/nm), so `a_z` falls from
//! `Δt/γ = 1.47·10⁴ m/N` in water to 2.6·10³ and 9·10² m/N.
//!
//! **Approximations.** Frictionless contact (no lateral force); no adhesion; the cell's
//! hydrodynamic wall effect on the Stokes drag is not modelled; the Kelvin–Voigt damping uses
//! the instantaneous stiffness (Ting's hereditary integral reduces to this for a Kelvin–Voigt
//! solid); the thermal force of the combined damping follows fluctuation–dissipation per
//! substep (the Itô drift of a position-dependent damping is neglected: γ_s changes by a small
//! fraction over one thermal excursion).

use crate::SimError;

/// The cell surface below the probe. All fields SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellSurface {
    /// Probe-centre z at first contact, m (frame M); the probe indents towards −z.
    pub contact_z_m: f64,
    /// Young's modulus of the cell, Pa.
    pub youngs_modulus_pa: f64,
    /// Poisson's ratio of the cell (0.5: incompressible).
    pub poisson_ratio: f64,
    /// Kelvin–Voigt retardation time τ = η_c/E, s.
    pub retardation_time_s: f64,
    /// Probe radius, m.
    pub probe_radius_m: f64,
}

/// What the surface does at one deformation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Deformation δ, m (0 out of contact).
    pub deformation_m: f64,
    /// Elastic force on the probe along +z, N (≥ 0).
    pub elastic_force_n: f64,
    /// Contact stiffness k_s = df_E/dδ, N/m.
    pub stiffness_n_per_m: f64,
    /// Contact damping γ_s, N·s/m.
    pub damping_n_s_per_m: f64,
}

impl CellSurface {
    /// The default soft cell (E = 500 Pa, ν = 0.5, τ = 1 ms) under a probe of `probe_radius_m`,
    /// first touched with the probe's centre at `contact_z_m`.
    pub fn soft_cell(contact_z_m: f64, probe_radius_m: f64) -> Self {
        Self {
            contact_z_m,
            youngs_modulus_pa: 500.0,
            poisson_ratio: 0.5,
            retardation_time_s: 1.0e-3,
            probe_radius_m,
        }
    }

    /// Check the parameters.
    pub fn validate(&self) -> Result<(), SimError> {
        for (name, v) in [
            ("cell.youngs_modulus_pa", self.youngs_modulus_pa),
            ("cell.probe_radius_m", self.probe_radius_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::BadParameter {
                    name,
                    value: v,
                    why: "must be finite and > 0",
                });
            }
        }
        if !(self.retardation_time_s.is_finite() && self.retardation_time_s >= 0.0) {
            return Err(SimError::BadParameter {
                name: "cell.retardation_time_s",
                value: self.retardation_time_s,
                why: "must be finite and >= 0",
            });
        }
        if !(self.poisson_ratio.is_finite() && (0.0..=0.5).contains(&self.poisson_ratio)) {
            return Err(SimError::BadParameter {
                name: "cell.poisson_ratio",
                value: self.poisson_ratio,
                why: "must be within [0, 0.5]",
            });
        }
        if !self.contact_z_m.is_finite() {
            return Err(SimError::BadParameter {
                name: "cell.contact_z_m",
                value: self.contact_z_m,
                why: "must be finite",
            });
        }
        Ok(())
    }

    /// Hertz coefficient k_H = (4/3) E/(1 − ν²) √R, N/m^{3/2}.
    pub fn hertz_coefficient(&self) -> f64 {
        4.0 / 3.0 * self.youngs_modulus_pa / (1.0 - self.poisson_ratio.powi(2))
            * self.probe_radius_m.sqrt()
    }

    /// The contact with the probe's centre at `z_m`.
    pub fn at(&self, z_m: f64) -> Contact {
        let d = (self.contact_z_m - z_m).max(0.0);
        let kh = self.hertz_coefficient();
        let ks = 1.5 * kh * d.sqrt();
        Contact {
            deformation_m: d,
            elastic_force_n: kh * d * d.sqrt(),
            stiffness_n_per_m: ks,
            damping_n_s_per_m: self.retardation_time_s * ks,
        }
    }

    /// The deformation at which the elastic force is `force_n`, m (inverse Hertz law).
    pub fn deformation_for_force_m(&self, force_n: f64) -> f64 {
        (force_n.max(0.0) / self.hertz_coefficient()).powf(2.0 / 3.0)
    }

    /// The indentation gain 000:(25) at the probe position `z_m`: `(1 − e^{−k Δt/γ_z})/k` with
    /// `k = k_s − k_mz` (`magnetic_stiffness_n_per_m` = k_mz, the magnetic force's negative
    /// spring; ~0 on the hexapole) and `γ_z = γ + γ_s`; `Δt/γ_z` as k → 0. m/N.
    pub fn indentation_gain_m_per_n(
        &self,
        z_m: f64,
        drag_n_s_per_m: f64,
        magnetic_stiffness_n_per_m: f64,
        dt_s: f64,
    ) -> f64 {
        let c = self.at(z_m);
        let k = c.stiffness_n_per_m - magnetic_stiffness_n_per_m;
        let g = drag_n_s_per_m + c.damping_n_s_per_m;
        let x = k * dt_s / g;
        if x.abs() < 1e-9 {
            dt_s / g
        } else {
            -(-x).exp_m1() / k
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hertz_numbers_of_the_module_doc() {
        let c = CellSurface::soft_cell(0.0, 2.25e-6);
        // (4/3)·500/(0.75)·√(2.25e-6) = 1.3333 N/m^1.5.
        assert!((c.hertz_coefficient() - 4.0 / 3.0).abs() < 1e-12);
        let d20 = c.deformation_for_force_m(20e-12);
        assert!((d20 - 60.8e-9).abs() < 0.2e-9, "{d20}");
        let at = c.at(-d20);
        assert!((at.elastic_force_n - 20e-12).abs() < 1e-18);
        // k_s = 1.5 F/δ for Hertz.
        assert!((at.stiffness_n_per_m - 1.5 * 20e-12 / d20).abs() < 1e-12);
        assert_eq!(c.at(1e-9).elastic_force_n, 0.0);
        assert_eq!(c.at(1e-9).deformation_m, 0.0);
    }

    #[test]
    fn indentation_gain_falls_with_deformation_and_is_dt_over_gamma_free() {
        let c = CellSurface::soft_cell(0.0, 2.25e-6);
        let gamma = 6.0 * std::f64::consts::PI * 1e-3 * 2.25e-6;
        let dt = 1.0 / 1600.0;
        let free = c.indentation_gain_m_per_n(1e-6, gamma, 0.0, dt);
        assert!((free - dt / gamma).abs() < 1e-9 * free);
        let mut last = free;
        for f_pn in [0.5, 2.0, 5.0, 10.0, 20.0] {
            let z = -c.deformation_for_force_m(f_pn * 1e-12);
            let a = c.indentation_gain_m_per_n(z, gamma, 0.0, dt);
            assert!(
                a < last,
                "a_z must fall as the cell stiffens: {f_pn} pN {a}"
            );
            last = a;
        }
        // 20 pN: k_s = 0.493 pN/nm, γ_z = γ + τ k_s → a ≈ 9·10² m/N (module doc).
        assert!((last - 9.0e2).abs() < 0.5e2, "{last}");
    }

    #[test]
    fn bad_parameters_are_named() {
        let mut c = CellSurface::soft_cell(0.0, 2.25e-6);
        c.poisson_ratio = 0.7;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("cell.poisson_ratio"), "{e}");
    }
}
