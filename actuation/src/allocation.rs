//! Current allocation: from a desired force at a position to six coil currents.

use nalgebra::{Matrix3, Vector3};

use crate::{ActuationError, CurrentForceModel, Currents};

/// Maps a desired force at a probe position (both in the actuation frame) to coil currents.
pub trait Allocator {
    /// Currents (A) that produce `force_a` (N) on a probe at `pos_a` (m). The result is not yet
    /// limited; pass it through [`crate::CoilGuard`].
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError>;
}

/// The constant-constraint inverse 001:(2)–(5) (from 001's ref. [23]).
///
/// The redundancy is removed by fixing the pair sums `c = [Î1+Î2, Î3+Î4, Î5+Î6]`; the pair
/// differences `δÎ` then follow from the first-order model 001:(4),
/// `δÎ ≈ ½ J⁻¹ F̂_d − J p̂` with `J = 3 diag(c) − (Σc) I` (001:(3)), and
/// `Î_{2k−1} = (c_k + δÎ_k)/2`, `Î_{2k} = (c_k − δÎ_k)/2` (001:(5)). Exact at the centre,
/// increasingly wrong away from it (001:Fig.4).
#[derive(Debug, Clone)]
pub struct ConstantConstraintAllocator {
    model: CurrentForceModel,
    c: Vector3<f64>,
    j: Matrix3<f64>,
    j_inv: Matrix3<f64>,
}

impl ConstantConstraintAllocator {
    /// An allocator with the normalised pair sums `c`. Fails when J is singular
    /// (e.g. `c_x = c_y = c_z`, or any `3 c_k = Σc`).
    pub fn new(model: CurrentForceModel, c: Vector3<f64>) -> Result<Self, ActuationError> {
        let j = Matrix3::from_diagonal(&(c * 3.0)) - Matrix3::identity() * c.sum();
        let singular = || ActuationError::SingularConstraints { c: c.into() };
        if !c.iter().all(|v| v.is_finite()) {
            return Err(singular());
        }
        // J is diagonal: singular when a diagonal entry is (relatively) zero.
        let scale = c.abs().max().max(f64::MIN_POSITIVE);
        if j.diagonal().iter().any(|d| d.abs() < 1e-9 * scale) {
            return Err(singular());
        }
        let j_inv = j.try_inverse().ok_or_else(singular)?;
        Ok(Self { model, c, j, j_inv })
    }

    /// The model the allocator inverts.
    pub fn model(&self) -> &CurrentForceModel {
        &self.model
    }

    /// The pair sums c.
    pub fn constraints(&self) -> Vector3<f64> {
        self.c
    }
}

fn finite(what: &'static str, v: &Vector3<f64>) -> Result<(), ActuationError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(ActuationError::NonFinite {
            what,
            value: (*v).into(),
        })
    }
}

impl Allocator for ConstantConstraintAllocator {
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError> {
        finite("force", force_a)?;
        finite("position", pos_a)?;
        let f_hat = force_a / self.model.force_scale_n();
        let p_hat = pos_a / self.model.pole_distance_m;
        // 001:(4)
        let di = 0.5 * self.j_inv * f_hat - self.j * p_hat;
        let mut i_hat = Currents::zeros();
        for k in 0..3 {
            i_hat[2 * k] = 0.5 * (self.c[k] + di[k]);
            i_hat[2 * k + 1] = 0.5 * (self.c[k] - di[k]);
        }
        Ok(i_hat * self.model.max_current_a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alloc() -> ConstantConstraintAllocator {
        ConstantConstraintAllocator::new(
            CurrentForceModel::hexapole_default(),
            Vector3::new(0.1, 0.1, -0.1),
        )
        .unwrap()
    }

    #[test]
    fn exact_at_the_centre() {
        // 001:(3) is exact at p = 0: the model's force of the allocated currents equals the request.
        let a = alloc();
        for f in [
            Vector3::new(1e-12, 0.0, 0.0),
            Vector3::new(-0.3e-12, 2e-12, 0.7e-12),
            Vector3::new(0.0, 0.0, -5e-12),
        ] {
            let i = a.allocate(&f, &Vector3::zeros()).unwrap();
            let got = a.model().force_a(&Vector3::zeros(), &i);
            assert!((got - f).norm() < 1e-9 * f.norm(), "{got:?} vs {f:?}");
        }
    }

    #[test]
    fn first_order_near_the_centre() {
        // Off centre the error is second order in p̂ and in δÎ·p̂: at 1 µm (p̂ = 0.002) it stays
        // under 2% for a 1 pN request; at 40 µm it is clearly larger (001:Fig.4's trend).
        let a = alloc();
        let f = Vector3::new(0.0, 1e-12, 0.0);
        let err = |p: Vector3<f64>| {
            let i = a.allocate(&f, &p).unwrap();
            (a.model().force_a(&p, &i) - f).norm() / f.norm()
        };
        let near = err(Vector3::new(1e-6, 0.0, 0.0));
        let far = err(Vector3::new(40e-6, 0.0, 0.0));
        assert!(near < 0.02, "{near}");
        assert!(far > 4.0 * near, "far {far} near {near}");
    }

    #[test]
    fn pair_sums_are_the_constraints() {
        let a = alloc();
        let i = a
            .allocate(
                &Vector3::new(1e-12, 2e-12, 3e-12),
                &Vector3::new(1e-6, 0.0, 0.0),
            )
            .unwrap()
            / 3.0;
        let c = a.constraints();
        for k in 0..3 {
            assert!((i[2 * k] + i[2 * k + 1] - c[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn singular_constraints_are_rejected() {
        let m = CurrentForceModel::hexapole_default();
        assert!(matches!(
            ConstantConstraintAllocator::new(m.clone(), Vector3::new(0.2, 0.2, 0.2)),
            Err(ActuationError::SingularConstraints { .. })
        ));
        assert!(ConstantConstraintAllocator::new(m, Vector3::new(0.1, 0.1, -0.1)).is_ok());
    }

    #[test]
    fn nan_force_is_an_error_not_a_current() {
        assert!(alloc()
            .allocate(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::zeros())
            .is_err());
    }
}
