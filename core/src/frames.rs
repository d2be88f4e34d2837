//! Frames of reference: the measurement frame M and the actuation frame A (000 II.A, 001 Fig.1).
//!
//! The hexapole's three pole pairs lie on the axes of A: poles 1/2 on ±x_a, 3/4 on ±y_a and
//! 5/6 on ±z_a (001 II.A: currents I_1..I_6 in that order). A is rotated against M so that the
//! upper poles 2, 4, 5 (tips at -x_a, -y_a, +z_a) and the lower poles 1, 3, 6 lie on two planes
//! normal to the optical axis z_m: z_m is the unit vector (-1, -1, 1)/√3 of A. The papers do not
//! give the azimuth of A about z_m; we take x_m = (1, -1, 0)/√2 (perpendicular to z_m) and
//! y_m = z_m × x_m. A rig file may override the matrix.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// The rotation that maps actuation-frame coordinates to measurement-frame coordinates,
/// `p_m = m_from_a * p_a` (000 II.A: ${}^M p = {}^A R\, {}^A p$).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasurementFromActuation {
    m_from_a: Rotation3<f64>,
}

impl MeasurementFromActuation {
    /// The default hexapole orientation described in the module docs.
    pub fn hexapole_default() -> Self {
        let z_m = Vector3::new(-1.0, -1.0, 1.0).normalize();
        let x_m = Vector3::new(1.0, -1.0, 0.0).normalize();
        let y_m = z_m.cross(&x_m);
        // Rows are the M axes expressed in A: p_m_k = axis_k · p_a.
        let m = Matrix3::from_rows(&[x_m.transpose(), y_m.transpose(), z_m.transpose()]);
        Self {
            m_from_a: Rotation3::from_matrix_unchecked(m),
        }
    }

    /// From a 3x3 matrix that maps A to M; `None` unless it is a proper rotation to 1e-9.
    pub fn from_matrix(m_from_a: Matrix3<f64>) -> Option<Self> {
        let should_be_identity = m_from_a.transpose() * m_from_a;
        if (should_be_identity - Matrix3::identity()).abs().max() > 1e-9
            || (m_from_a.determinant() - 1.0).abs() > 1e-9
        {
            return None;
        }
        Some(Self {
            m_from_a: Rotation3::from_matrix_unchecked(m_from_a),
        })
    }

    /// The identity (A and M coincide), for tests and single-frame rigs.
    pub fn identity() -> Self {
        Self {
            m_from_a: Rotation3::identity(),
        }
    }

    /// Map a vector from A to M.
    pub fn m_from_a(&self, v_a: &Vector3<f64>) -> Vector3<f64> {
        self.m_from_a * v_a
    }

    /// Map a vector from M to A.
    pub fn a_from_m(&self, v_m: &Vector3<f64>) -> Vector3<f64> {
        self.m_from_a.inverse() * v_m
    }

    /// The matrix that maps A to M.
    pub fn matrix(&self) -> Matrix3<f64> {
        *self.m_from_a.matrix()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upper_and_lower_poles_lie_on_two_horizontal_planes() {
        let r = MeasurementFromActuation::hexapole_default();
        let tips = [
            Vector3::x(),
            -Vector3::x(),
            Vector3::y(),
            -Vector3::y(),
            Vector3::z(),
            -Vector3::z(),
        ];
        let z: Vec<f64> = tips.iter().map(|t| r.m_from_a(t).z).collect();
        let h = 1.0 / 3f64.sqrt();
        // Upper poles 2, 4, 5 (indices 1, 3, 4) at +1/√3, lower 1, 3, 6 at -1/√3.
        for i in [1, 3, 4] {
            assert!((z[i] - h).abs() < 1e-12, "pole {} z {}", i + 1, z[i]);
        }
        for i in [0, 2, 5] {
            assert!((z[i] + h).abs() < 1e-12, "pole {} z {}", i + 1, z[i]);
        }
        assert!(MeasurementFromActuation::from_matrix(r.matrix()).is_some());
        let v = Vector3::new(1.0, 2.0, 3.0);
        assert!((r.a_from_m(&r.m_from_a(&v)) - v).norm() < 1e-12);
    }

    #[test]
    fn rejects_non_rotations() {
        assert!(MeasurementFromActuation::from_matrix(Matrix3::identity() * 2.0).is_none());
        assert!(MeasurementFromActuation::from_matrix(-Matrix3::identity()).is_none());
    }
}
