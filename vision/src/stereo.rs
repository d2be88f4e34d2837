//! Two-view triangulation (002 III.A; Hartley & Zisserman, *Multiple View Geometry*, 12.2):
//! the linear (DLT) solution from the two cameras' projection matrices and undistorted pixel
//! positions, an optional Gauss–Newton refinement of the reprojection error, and the
//! reprojection error itself.
//!
//! A camera is its 3×4 projection matrix P = K [R | t], mapping a point X (m, in the frame
//! the matrices share, e.g. camera 1's) to the pixel (u, v) = (P₁X̃/P₃X̃, P₂X̃/P₃X̃), with
//! OpenCV's pixel convention (the centre of pixel (0, 0) at (0, 0)).

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

/// The projection matrix K [R | t] of a camera with intrinsics `k` (px) that maps a point X
/// to R X + t in its own frame (m).
pub fn projection(k: &Matrix3<f64>, r: &Matrix3<f64>, t: &Vector3<f64>) -> Matrix3x4<f64> {
    let mut rt = Matrix3x4::zeros();
    rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    rt.set_column(3, t);
    k * rt
}

/// The pixel `p` projects `x` to; `None` when `x` is on the camera's principal plane (or
/// behind it: a point seen by a camera is in front of it).
pub fn project(p: &Matrix3x4<f64>, x: &Vector3<f64>) -> Option<[f64; 2]> {
    let h = p * x.push(1.0);
    (h.z > 0.0 && h.z.is_finite()).then(|| [h.x / h.z, h.y / h.z])
}

/// The linear (DLT) triangulation of pixel `x1` in camera `p1` and `x2` in `p2`: the null
/// vector of the four equations u P₃ − P₁, v P₃ − P₂ of each view (each row scaled to unit
/// norm, which conditions pixel-sized against metre-sized columns), by SVD. `None` when the
/// two rays do not determine a point (parallel or identical rays, non-finite input) or the
/// point is behind either camera.
pub fn triangulate_dlt(
    p1: &Matrix3x4<f64>,
    p2: &Matrix3x4<f64>,
    x1: [f64; 2],
    x2: [f64; 2],
) -> Option<Vector3<f64>> {
    let mut a = Matrix4::zeros();
    for (k, (p, x)) in [(p1, x1), (p2, x2)].into_iter().enumerate() {
        for (j, &c) in x.iter().enumerate() {
            let row = p.row(2) * c - p.row(j);
            let n = row.norm();
            if !(n > 0.0 && n.is_finite()) {
                return None;
            }
            a.set_row(2 * k + j, &(row / n));
        }
    }
    let svd = a.svd(false, true);
    let vt = svd.v_t?;
    let s = &svd.singular_values;
    // Ascending order is not guaranteed: take the smallest, and require the next smallest to
    // be clear of zero (a unique null vector).
    let mut idx = [0, 1, 2, 3];
    idx.sort_by(|&i, &j| s[i].total_cmp(&s[j]));
    if s[idx[1]].is_nan() || s[idx[1]] <= 1e-12 * s[idx[3]] {
        return None;
    }
    let h: Vector4<f64> = vt.row(idx[0]).transpose();
    if h.w.abs() <= 1e-15 * h.xyz().norm() {
        return None; // a point at infinity: parallel rays
    }
    let x = h.xyz() / h.w;
    (project(p1, &x).is_some() && project(p2, &x).is_some()).then_some(x)
}

/// The root-mean-square over the two views of the distance between the projection of `x` and
/// the observed pixel, px; infinite when `x` is behind a camera.
pub fn reprojection_rms_px(
    p1: &Matrix3x4<f64>,
    p2: &Matrix3x4<f64>,
    x1: [f64; 2],
    x2: [f64; 2],
    x: &Vector3<f64>,
) -> f64 {
    let mut sq = 0.0;
    for (p, obs) in [(p1, x1), (p2, x2)] {
        let Some(u) = project(p, x) else {
            return f64::INFINITY;
        };
        sq += (u[0] - obs[0]).powi(2) + (u[1] - obs[1]).powi(2);
    }
    (sq / 2.0).sqrt()
}

/// [`triangulate_dlt`] refined by Gauss–Newton on the four reprojection residuals (the
/// maximum-likelihood point under equal, independent pixel noise), `iterations` steps at most;
/// a step that does not lower the error ends the refinement.
pub fn triangulate_refined(
    p1: &Matrix3x4<f64>,
    p2: &Matrix3x4<f64>,
    x1: [f64; 2],
    x2: [f64; 2],
    iterations: usize,
) -> Option<Vector3<f64>> {
    let mut x = triangulate_dlt(p1, p2, x1, x2)?;
    let mut err = reprojection_rms_px(p1, p2, x1, x2, &x);
    for _ in 0..iterations {
        // Residual r = projection − observation; ∂u/∂X = (P₁ w − P₃ n₁)/w² on the first three
        // columns, with n₁ = P₁X̃ and w = P₃X̃.
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for (p, obs) in [(p1, x1), (p2, x2)] {
            let h = p * x.push(1.0);
            let w = h.z;
            let p3 = p.fixed_view::<1, 3>(2, 0).transpose();
            for j in 0..2 {
                let pj = p.fixed_view::<1, 3>(j, 0).transpose();
                let g = (pj * w - p3 * h[j]) / (w * w);
                let r = h[j] / w - obs[j];
                jtj += g * g.transpose();
                jtr += g * r;
            }
        }
        let Some(step) = jtj.lu().solve(&jtr) else {
            break;
        };
        let next = x - step;
        let e = reprojection_rms_px(p1, p2, x1, x2, &next);
        if e.is_nan() || e >= err {
            break;
        }
        x = next;
        err = e;
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// Two cameras on orthogonal sides of a workspace at the origin (002 III.A): camera 1 at
    /// 0.2 m on −z looking along +z, camera 2 at 0.2 m on −x looking along +x; 2048² px,
    /// f = 7400 px (27 µm per pixel at the centre).
    fn cameras() -> (Matrix3x4<f64>, Matrix3x4<f64>) {
        let k = Matrix3::new(7400.0, 0.0, 1023.5, 0.0, 7410.0, 1024.2, 0.0, 0.0, 1.0);
        let p1 = projection(&k, &Matrix3::identity(), &Vector3::new(0.0, 0.0, 0.2));
        // Camera 2's axes in camera 1's frame: its z is +x.
        let r2 = Rotation3::from_axis_angle(&Vector3::y_axis(), -std::f64::consts::FRAC_PI_2);
        let r2 = *r2.matrix();
        let centre = Vector3::new(-0.2, 0.0, 0.0);
        let p2 = projection(&k, &r2, &(-r2 * centre));
        (p1, p2)
    }

    #[test]
    fn dlt_recovers_points_from_their_exact_projections() {
        let (p1, p2) = cameras();
        for i in 0..50 {
            let t = i as f64;
            let x = Vector3::new(
                0.015 * (0.7 * t).sin(),
                0.015 * (1.3 * t).cos(),
                0.015 * (0.37 * t).sin(),
            );
            let (u1, u2) = (project(&p1, &x).unwrap(), project(&p2, &x).unwrap());
            let y = triangulate_dlt(&p1, &p2, u1, u2).unwrap();
            // Exact input: the error is rounding, 1e-12 m of a 0.2 m baseline.
            assert!((y - x).norm() < 1e-12, "{i}: {}", (y - x).norm());
            assert!(reprojection_rms_px(&p1, &p2, u1, u2, &y) < 1e-8);
        }
    }

    #[test]
    fn refinement_never_increases_the_reprojection_error_of_noisy_pixels() {
        let (p1, p2) = cameras();
        let mut worse = 0;
        let mut sum_dlt = 0.0;
        let mut sum_ref = 0.0;
        for i in 0..200 {
            let t = i as f64;
            let x = Vector3::new(
                0.01 * (t * 0.9).sin(),
                0.01 * (t * 0.4).cos(),
                0.01 * (t * 1.7).sin(),
            );
            let mut u1 = project(&p1, &x).unwrap();
            let mut u2 = project(&p2, &x).unwrap();
            // Deterministic "noise" of 0.1–0.3 px.
            u1[0] += 0.3 * (t * 12.9898).sin();
            u1[1] -= 0.2 * (t * 78.233).cos();
            u2[0] += 0.1 * (t * 37.719).sin();
            u2[1] += 0.25 * (t * 4.581).cos();
            let d = triangulate_dlt(&p1, &p2, u1, u2).unwrap();
            let r = triangulate_refined(&p1, &p2, u1, u2, 10).unwrap();
            let (ed, er) = (
                reprojection_rms_px(&p1, &p2, u1, u2, &d),
                reprojection_rms_px(&p1, &p2, u1, u2, &r),
            );
            if er > ed * (1.0 + 1e-12) {
                worse += 1;
            }
            sum_dlt += ed;
            sum_ref += er;
            // 0.3 px at 27 µm/px: the point moves by micrometres, not more.
            assert!((r - x).norm() < 20e-6, "{i}: {} m", (r - x).norm());
        }
        assert_eq!(worse, 0);
        assert!(sum_ref <= sum_dlt);
    }

    #[test]
    fn rays_that_fix_no_point_are_refused() {
        let (p1, p2) = cameras();
        let x = Vector3::new(0.001, 0.002, 0.003);
        let u = project(&p1, &x).unwrap();
        // The same camera twice: one ray, no unique point.
        assert_eq!(triangulate_dlt(&p1, &p1, u, u), None);
        assert_eq!(triangulate_dlt(&p1, &p2, [f64::NAN, 0.0], u), None);
        // A point behind camera 1 does not project.
        assert_eq!(project(&p1, &Vector3::new(0.0, 0.0, -0.3)), None);
    }
}
