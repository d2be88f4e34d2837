//! The rig-generic allocation step: force requests on any number of bodies → one command value
//! per coil, in the rig's unit. The runtime's control chain calls it between the controller and
//! the [`crate::CoilGuard`]; every hexapole method implements it through
//! [`HexapoleAllocation`], the multi-coil rig's two-robot allocator (002 III.D) will too.

use magservo_core::frames::MeasurementFromActuation;
use magservo_core::{ActuatorUnit, ForceRequest};
use nalgebra::Matrix6;

use crate::force_model::Vec6;
use crate::{saturate_keeping_direction, ActuationError, Allocator, N_POLES};

/// Force requests (frame M) → coil commands. The result is not yet limited: pass it through
/// [`crate::CoilGuard`].
pub trait ForceAllocator: std::fmt::Debug {
    /// Number of coils it commands.
    fn n_coils(&self) -> usize;
    /// The unit of its values.
    fn unit(&self) -> ActuatorUnit;
    /// One value per coil that produces every requested force at its body's position (frame
    /// M). `&mut self`: an allocator may keep state between ticks (a warm start).
    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError>;
}

impl<T: ForceAllocator + ?Sized> ForceAllocator for Box<T> {
    fn n_coils(&self) -> usize {
        (**self).n_coils()
    }
    fn unit(&self) -> ActuatorUnit {
        (**self).unit()
    }
    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError> {
        (**self).allocate(requests)
    }
}

/// Saturation of desired Hall voltages by the coil currents they need in steady state (flux
/// drive): the static currents are `k_A B⁻¹ v` (000:(7) at rest, amplifier gain k_A in A/V,
/// coupling B); when one exceeds the coil limit the request is scaled, direction kept
/// ([`saturate_keeping_direction`]).
#[derive(Debug, Clone, PartialEq)]
pub struct StaticCurrentLimit {
    /// `k_A B⁻¹`, A per V of desired Hall voltage.
    pub amps_per_volt: Matrix6<f64>,
    /// Coil current limit, A.
    pub max_current_a: f64,
}

/// The hexapole's one-body allocation: the request's force and position are rotated from M to
/// the actuation frame A, passed to any [`Allocator`] (constant 001:(2)–(5), exact 001:(7),
/// tables 001:(10)–(12), ls-newton; voltage allocation 000:(6) in flux drive) and, in flux
/// drive, scaled so that the static coil currents stay within their limit.
#[derive(Debug)]
pub struct HexapoleAllocation {
    /// The method.
    pub allocator: Box<dyn Allocator + Send>,
    /// The rotation between A and M.
    pub frames: MeasurementFromActuation,
    /// Amps (current drive) or Hall volts (flux drive).
    pub unit: ActuatorUnit,
    /// Flux drive: the static-current saturation.
    pub static_limit: Option<StaticCurrentLimit>,
    /// Radius of the models' valid region around the workspace centre, m
    /// ([`valid_region_radius_m`]): a request farther out is refused.
    pub region_radius_m: f64,
}

/// Radius of the hexapole force models' valid region, as a fraction of the centre-to-tip
/// distance ℓ. The point-pole model 001:(1) and its inverses are derived for a probe near the
/// centre (001 evaluates ±45 µm of ℓ = 500 µm, 001:Fig.6); at the tips the field is singular.
/// ℓ/5 (100 µm) keeps every request well inside and refuses the absurd ones.
pub const REGION_FRACTION_OF_POLE_DISTANCE: f64 = 0.2;

/// The valid region's radius for centre-to-tip distance `pole_distance_m`, m.
pub fn valid_region_radius_m(pole_distance_m: f64) -> f64 {
    REGION_FRACTION_OF_POLE_DISTANCE * pole_distance_m
}

/// Refuse a non-finite request or a position farther than `radius_m` from the centre.
pub fn check_request(
    force: &nalgebra::Vector3<f64>,
    pos: &nalgebra::Vector3<f64>,
    radius_m: f64,
) -> Result<(), ActuationError> {
    for (what, v) in [("force", force), ("position", pos)] {
        if !v.iter().all(|c| c.is_finite()) {
            return Err(ActuationError::NonFinite {
                what,
                value: [v.x, v.y, v.z],
            });
        }
    }
    if pos.norm() > radius_m {
        return Err(ActuationError::OutsideRegion {
            pos_m: [pos.x, pos.y, pos.z],
            region: format!(
                "{:.1} µm from the centre, the region is the ball of {:.1} µm (pole distance / 5)",
                pos.norm() * 1e6,
                radius_m * 1e6
            ),
        });
    }
    Ok(())
}

/// Refuse allocated values that are not all finite (an overflowing request, a singular
/// solve): no NaN or infinity reaches the guard as if it were a command.
pub fn check_output(u: &Vec6) -> Result<(), ActuationError> {
    if u.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ActuationError::NonFiniteOutput(u.as_slice().to_vec()))
    }
}

impl HexapoleAllocation {
    /// The six values for one force on the probe (frame M), not yet limited. A non-finite
    /// request, a position outside the valid region or a non-finite result is an error.
    pub fn allocate_one(&self, request: &ForceRequest) -> Result<Vec6, ActuationError> {
        check_request(&request.force_m, &request.pos_m, self.region_radius_m)?;
        let force_a = self.frames.a_from_m(&request.force_m);
        let pos_a = self.frames.a_from_m(&request.pos_m);
        let u = self.allocator.allocate(&force_a, &pos_a)?;
        check_output(&u)?;
        Ok(match &self.static_limit {
            Some(l) => u * saturate_keeping_direction(&(l.amps_per_volt * u), l.max_current_a).1,
            None => u,
        })
    }
}

impl ForceAllocator for HexapoleAllocation {
    fn n_coils(&self) -> usize {
        N_POLES
    }
    fn unit(&self) -> ActuatorUnit {
        self.unit
    }
    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError> {
        match requests {
            [r] if r.body == 0 => Ok(self.allocate_one(r)?.as_slice().to_vec()),
            _ => Err(ActuationError::BodyCount {
                bodies: requests.iter().map(|r| r.body).collect(),
                supported: 1,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ConstantConstraintAllocator, CurrentForceModel};
    use nalgebra::Vector3;

    fn allocation() -> HexapoleAllocation {
        let model = CurrentForceModel::hexapole_default();
        HexapoleAllocation {
            allocator: Box::new(
                ConstantConstraintAllocator::new(model, Vector3::new(0.1, 0.1, -0.1)).unwrap(),
            ),
            frames: MeasurementFromActuation::hexapole_default(),
            unit: ActuatorUnit::Amps,
            static_limit: None,
            region_radius_m: valid_region_radius_m(500e-6),
        }
    }

    #[test]
    fn hexapole_allocation_rotates_into_a_and_takes_one_body() {
        let mut a = allocation();
        let model = CurrentForceModel::hexapole_default();
        let f_m = Vector3::new(0.3e-12, -0.2e-12, 0.5e-12);
        let req = ForceRequest {
            body: 0,
            force_m: f_m,
            pos_m: Vector3::zeros(),
        };
        let u = a.allocate(&[req]).unwrap();
        assert_eq!(u.len(), 6);
        let f_a = model.force_a(&Vector3::zeros(), &Vec6::from_column_slice(&u));
        // The constant-constraint inverse is exact at the centre (001:(4)); 1e-6 relative
        // leaves room for the rotation's rounding.
        assert!((a.frames.m_from_a(&f_a) - f_m).norm() < 1e-6 * f_m.norm());
        let two = [req, ForceRequest { body: 1, ..req }];
        assert!(matches!(
            a.allocate(&two),
            Err(ActuationError::BodyCount { supported: 1, .. })
        ));
        assert!(a.allocate(&[ForceRequest { body: 1, ..req }]).is_err());
    }

    #[test]
    fn requests_outside_the_region_or_non_finite_are_refused() {
        let mut a = allocation();
        let ok = ForceRequest {
            body: 0,
            force_m: Vector3::new(0.0, 0.0, 1e-12),
            pos_m: Vector3::new(99e-6, 0.0, 0.0),
        };
        assert!(a.allocate(&[ok]).is_ok());
        let far = ForceRequest {
            pos_m: Vector3::new(101e-6, 0.0, 0.0),
            ..ok
        };
        assert!(matches!(
            a.allocate(&[far]),
            Err(ActuationError::OutsideRegion { .. })
        ));
        for bad in [f64::NAN, f64::INFINITY] {
            let r = ForceRequest {
                force_m: Vector3::new(bad, 0.0, 0.0),
                ..ok
            };
            assert!(matches!(
                a.allocate(&[r]),
                Err(ActuationError::NonFinite { what: "force", .. })
            ));
        }
        // A force so large that the constant-constraint inverse overflows to infinity.
        let huge = ForceRequest {
            force_m: Vector3::new(1e300, 1e300, 0.0),
            ..ok
        };
        match a.allocate(&[huge]) {
            Ok(u) => assert!(u.iter().all(|v| v.is_finite())),
            Err(e) => assert!(matches!(e, ActuationError::NonFiniteOutput(_)), "{e}"),
        }
    }
}
