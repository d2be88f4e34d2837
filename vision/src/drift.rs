//! Dual-bead drift compensation (001 II.C).
//!
//! The reference bead is stuck to the coverslip and moves only with the stage (drift and
//! low-frequency vibration); the control bead is held in the actuator's workspace, which sits on
//! the same stage. Both shift together in the image, so the control bead's position relative to
//! the reference bead is free of drift:
//! `p_m = p_ref_m + s · [x_c − x_r, y_c − y_r] ⊕ (z_c − z_r)` with the sample pixel size `s`
//! and the reference bead's known workspace position `p_ref_m`.

use magservo_core::BeadObservation;
use nalgebra::Vector3;

/// Converts a control/reference observation pair to a drift-free position in frame M.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftCompensator {
    /// Pixel size at the sample (camera pitch / magnification), m.
    pub sample_pixel_m: f64,
    /// Position of the reference bead in the workspace frame M, m.
    pub reference_pos_m: Vector3<f64>,
}

impl DriftCompensator {
    /// Drift-free control-bead position, m (frame M). `None` when either z is unknown.
    pub fn compensate(
        &self,
        control: &BeadObservation,
        reference: &BeadObservation,
    ) -> Option<Vector3<f64>> {
        let dz = control.z_m? - reference.z_m?;
        Some(
            self.reference_pos_m
                + Vector3::new(
                    (control.x_px - reference.x_px) * self.sample_pixel_m,
                    (control.y_px - reference.y_px) * self.sample_pixel_m,
                    dz,
                ),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn common_shift_cancels() {
        let d = DriftCompensator {
            sample_pixel_m: 0.1e-6,
            reference_pos_m: Vector3::new(-20e-6, 0.0, -3e-6),
        };
        let obs = |bead, x, y, z| BeadObservation {
            bead,
            x_px: x,
            y_px: y,
            z_m: Some(z),
            quality: 1.0,
        };
        let a = d
            .compensate(&obs(0, 300.0, 200.0, 6e-6), &obs(1, 100.0, 200.0, 3e-6))
            .unwrap();
        // The whole stage drifts by (+3.7 px, −1.2 px, +40 nm): the result does not move.
        let b = d
            .compensate(
                &obs(0, 303.7, 198.8, 6.04e-6),
                &obs(1, 103.7, 198.8, 3.04e-6),
            )
            .unwrap();
        assert!((a - b).norm() < 1e-15);
        assert!((a - Vector3::new(0.0, 0.0, 0.0)).norm() < 1e-15);
        assert!(d
            .compensate(
                &BeadObservation {
                    z_m: None,
                    ..obs(0, 0.0, 0.0, 0.0)
                },
                &obs(1, 0.0, 0.0, 0.0)
            )
            .is_none());
    }
}
