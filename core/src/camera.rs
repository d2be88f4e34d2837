//! A calibrated camera in OpenCV's model: pinhole intrinsics `fx, fy, cx, cy` (px; the centre
//! of pixel (0, 0) at (0, 0)), radial and tangential distortion `k1, k2, p1, p2, k3`, and the
//! pose `X_cam = R X + t` of the frame its points are given in (m).
//!
//! Distortion (OpenCV's `projectPoints`): for the normalised point (x, y) = (X_c/Z_c, Y_c/Z_c)
//! and r² = x² + y²,
//! x_d = x(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²),
//! y_d = y(1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y, and (u, v) = (fx x_d + cx,
//! fy y_d + cy). [`Intrinsics::undistort`] inverts it by Newton's method on the 2×2 Jacobian.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics and distortion of one camera (OpenCV's names and convention).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along columns, px.
    pub fx: f64,
    /// Focal length along rows, px.
    pub fy: f64,
    /// Principal point column, px.
    pub cx: f64,
    /// Principal point row, px.
    pub cy: f64,
    /// Radial distortion r².
    #[serde(default)]
    pub k1: f64,
    /// Radial distortion r⁴.
    #[serde(default)]
    pub k2: f64,
    /// Tangential distortion.
    #[serde(default)]
    pub p1: f64,
    /// Tangential distortion.
    #[serde(default)]
    pub p2: f64,
    /// Radial distortion r⁶.
    #[serde(default)]
    pub k3: f64,
    /// Image width, px.
    pub width: usize,
    /// Image height, px.
    pub height: usize,
}

impl Intrinsics {
    /// K, the 3×3 camera matrix.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Check: focal lengths finite and > 0, everything finite, a non-empty image.
    pub fn validate(&self) -> Result<(), String> {
        let all = [
            self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2, self.k3,
        ];
        if !all.iter().all(|v| v.is_finite()) {
            return Err(format!("intrinsics must be finite: {all:?}"));
        }
        if !(self.fx > 0.0 && self.fy > 0.0) {
            return Err(format!("fx = {}, fy = {}: must be > 0", self.fx, self.fy));
        }
        if self.width == 0 || self.height == 0 {
            return Err("the image size must be at least 1x1".into());
        }
        Ok(())
    }

    /// The distorted normalised point of the ideal normalised point `p` and the 2×2 Jacobian
    /// ∂(x_d, y_d)/∂(x, y).
    fn distort_with_jacobian(&self, p: Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let d_radial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3); // ∂radial/∂r²
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        let j = Matrix2::new(
            radial + 2.0 * x * x * d_radial + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
            2.0 * x * y * d_radial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            2.0 * x * y * d_radial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            radial + 2.0 * y * y * d_radial + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
        );
        (Vector2::new(xd, yd), j)
    }

    /// The pixel of the ideal normalised point (x, y) = (X_c/Z_c, Y_c/Z_c).
    pub fn distort(&self, normalised: [f64; 2]) -> [f64; 2] {
        let (d, _) = self.distort_with_jacobian(Vector2::from(normalised));
        [self.fx * d.x + self.cx, self.fy * d.y + self.cy]
    }

    /// The ideal normalised point (x, y) whose distorted pixel is `pixel`: Newton from the
    /// distorted normalised point, at most 20 steps, to 1e-14; `None` when it does not
    /// converge (far outside the image, where the model folds over).
    pub fn undistort(&self, pixel: [f64; 2]) -> Option<[f64; 2]> {
        let target = Vector2::new(
            (pixel[0] - self.cx) / self.fx,
            (pixel[1] - self.cy) / self.fy,
        );
        if !target.iter().all(|v| v.is_finite()) {
            return None;
        }
        let mut p = target;
        for _ in 0..20 {
            let (d, j) = self.distort_with_jacobian(p);
            let r = d - target;
            if r.norm() < 1e-14 {
                return Some([p.x, p.y]);
            }
            p -= j.try_inverse()? * r;
        }
        let (d, _) = self.distort_with_jacobian(p);
        ((d - target).norm() < 1e-10).then_some([p.x, p.y])
    }

    /// The ideal (undistorted) pixel of a distorted one: K times [`Self::undistort`].
    pub fn undistort_pixel(&self, pixel: [f64; 2]) -> Option<[f64; 2]> {
        let [x, y] = self.undistort(pixel)?;
        Some([self.fx * x + self.cx, self.fy * y + self.cy])
    }
}

/// A camera: intrinsics and the pose of the reference frame in it, `X_cam = R X + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Intrinsics and distortion.
    pub intrinsics: Intrinsics,
    /// Rotation, reference frame → camera.
    pub r: Matrix3<f64>,
    /// Translation, m.
    pub t: Vector3<f64>,
}

impl Camera {
    /// The point in the camera's frame, m.
    pub fn to_camera(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// The camera's centre in the reference frame, m.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.r.transpose() * self.t)
    }

    /// The distorted pixel of `x` (reference frame, m); `None` behind the camera.
    pub fn project(&self, x: &Vector3<f64>) -> Option<[f64; 2]> {
        let c = self.to_camera(x);
        (c.z > 0.0).then(|| self.intrinsics.distort([c.x / c.z, c.y / c.z]))
    }

    /// The unit direction, in the reference frame, of the ray through the distorted pixel.
    pub fn ray(&self, pixel: [f64; 2]) -> Option<Vector3<f64>> {
        let [x, y] = self.intrinsics.undistort(pixel)?;
        Some((self.r.transpose() * Vector3::new(x, y, 1.0)).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Intrinsics {
        Intrinsics {
            fx: 11_000.0,
            fy: 11_050.0,
            cx: 1030.2,
            cy: 1018.7,
            k1: -0.35,
            k2: 0.9,
            p1: 3e-4,
            p2: -2e-4,
            k3: 0.5,
            width: 2048,
            height: 2048,
        }
    }

    #[test]
    fn undistort_inverts_distort_over_the_whole_image() {
        let k = lens();
        for row in (0..2048).step_by(97) {
            for col in (0..2048).step_by(89) {
                let px = [col as f64, row as f64];
                let n = k.undistort(px).unwrap();
                let back = k.distort(n);
                assert!(
                    (back[0] - px[0]).abs() < 1e-9 && (back[1] - px[1]).abs() < 1e-9,
                    "{px:?} {back:?}"
                );
            }
        }
        // No distortion: the identity through K.
        let ideal = Intrinsics {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.0,
            ..lens()
        };
        let p = ideal.undistort_pixel([100.0, 1900.0]).unwrap();
        assert!((p[0] - 100.0).abs() < 1e-9 && (p[1] - 1900.0).abs() < 1e-9);
    }

    #[test]
    fn the_jacobian_is_the_derivative_of_the_distortion() {
        let k = lens();
        let p = Vector2::new(0.07, -0.05);
        let (_, j) = k.distort_with_jacobian(p);
        let h = 1e-7;
        for c in 0..2 {
            let mut dp = Vector2::zeros();
            dp[c] = h;
            let num =
                (k.distort_with_jacobian(p + dp).0 - k.distort_with_jacobian(p - dp).0) / (2.0 * h);
            assert!((num - j.column(c)).norm() < 1e-7, "{num} {}", j.column(c));
        }
    }

    #[test]
    fn projection_and_ray_agree() {
        let cam = Camera {
            intrinsics: lens(),
            r: Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0),
            t: Vector3::new(0.0, 0.0, 0.3),
        };
        assert!((cam.centre() - Vector3::new(0.3, 0.0, 0.0)).norm() < 1e-15);
        let x = Vector3::new(2e-3, -4e-3, 5e-3);
        let px = cam.project(&x).unwrap();
        let d = cam.ray(px).unwrap();
        let along = (x - cam.centre()).normalize();
        assert!((d - along).norm() < 1e-12, "{d} {along}");
        // K (R x + t) is the undistorted pixel.
        let ph = cam.intrinsics.k() * cam.to_camera(&x);
        let ideal = cam.intrinsics.undistort_pixel(px).unwrap();
        assert!((ph.x / ph.z - ideal[0]).abs() < 1e-8 && (ph.y / ph.z - ideal[1]).abs() < 1e-8);
        assert!(cam.project(&Vector3::new(1.0, 0.0, 0.0)).is_none());
    }
}
