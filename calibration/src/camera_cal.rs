//! Camera and stereo calibration from chessboard images (issue 17; 002 III.A calibrates its
//! two cameras this way). With feature `opencv`, `opencv_cal` runs OpenCV's
//! `findChessboardCorners` + `cornerSubPix`, `calibrateCameraExtended` (the full `k1, k2, p1,
//! p2, k3` model, per-view errors) and `stereoCalibrate` with the intrinsics fixed (`X_cam2 = R
//! X_cam1 + T`). This module's own parts are the board, the corner order and the intrinsics'
//! standard deviations ([`intrinsics_std_dev`]).
//!
//! # Corner order
//! `findChessboardCorners` may start its list at either end of the board, so two cameras can
//! label one physical corner differently. [`normalise_order`] puts every detection into the
//! board's own order: corner (0, 0) is the one whose outer square (diagonally beyond it) is
//! black, and the board's x (along a row) and y axes appear in the image as seen from the
//! printed side (x × y into the board). That labels a board uniquely when `cols + rows` is odd
//! (e.g. 9×6): otherwise the board is symmetric under a half turn and [`Board::half_turn_symmetric`]
//! says so (mono calibration does not care; stereo refuses such a board).

use crate::CalibrationError;
use nalgebra::{DMatrix, Matrix3, Vector3};

/// One view's detected inner corners, pixels, in the board's order.
pub type Corners = Vec<[f64; 2]>;

/// A chessboard: `cols × rows` inner corners (OpenCV's pattern size) of side `square_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    /// Inner corners per row.
    pub cols: usize,
    /// Rows of inner corners.
    pub rows: usize,
    /// Square side, m.
    pub square_m: f64,
}

impl Board {
    /// Parse `COLSxROWS` (e.g. `9x6`) with the square side in m.
    pub fn parse(spec: &str, square_m: f64) -> Result<Self, CalibrationError> {
        let bad = || {
            CalibrationError::Camera(format!(
                "board {spec:?}: give the inner corners as COLSxROWS, e.g. 9x6 (2 to 100 each)"
            ))
        };
        let (c, r) = spec.split_once(['x', 'X']).ok_or_else(bad)?;
        let cols: usize = c.trim().parse().map_err(|_| bad())?;
        let rows: usize = r.trim().parse().map_err(|_| bad())?;
        if !(2..=100).contains(&cols) || !(2..=100).contains(&rows) {
            return Err(bad());
        }
        if !(square_m.is_finite() && square_m > 0.0 && square_m < 1.0) {
            return Err(CalibrationError::Camera(format!(
                "square side {} mm: must be above 0 and below 1000 mm",
                square_m * 1e3
            )));
        }
        Ok(Self {
            cols,
            rows,
            square_m,
        })
    }

    /// Inner corners in the board frame, (i s, j s, 0) with i fastest, m.
    pub fn object_points(&self) -> Vec<[f64; 3]> {
        (0..self.rows)
            .flat_map(|j| {
                (0..self.cols)
                    .map(move |i| [i as f64 * self.square_m, j as f64 * self.square_m, 0.0])
            })
            .collect()
    }

    /// Whether a half turn maps the board onto itself (then its corner order is ambiguous).
    pub fn half_turn_symmetric(&self) -> bool {
        (self.cols + self.rows).is_multiple_of(2)
    }
}

/// The plane homography (board grid units (i, j) → pixels) fitted to `corners` by normalised
/// DLT; `None` when degenerate.
fn homography(corners: &[[f64; 2]], board: &Board) -> Option<Matrix3<f64>> {
    let n = corners.len();
    let (mut mu, mut mv) = (0.0, 0.0);
    for c in corners {
        mu += c[0] / n as f64;
        mv += c[1] / n as f64;
    }
    let spread = corners
        .iter()
        .map(|c| ((c[0] - mu).powi(2) + (c[1] - mv).powi(2)).sqrt())
        .sum::<f64>()
        / n as f64;
    if spread.is_nan() || spread <= 0.0 {
        return None;
    }
    let s = 1.0 / spread;
    let mut a = DMatrix::<f64>::zeros(2 * n, 9);
    for (k, c) in corners.iter().enumerate() {
        let (x, y) = ((k % board.cols) as f64, (k / board.cols) as f64);
        let (u, v) = ((c[0] - mu) * s, (c[1] - mv) * s);
        let r0 = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u];
        let r1 = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v];
        for j in 0..9 {
            a[(2 * k, j)] = r0[j];
            a[(2 * k + 1, j)] = r1[j];
        }
    }
    let svd = (a.transpose() * &a).symmetric_eigen();
    let imin = svd.eigenvalues.imin();
    let h = svd.eigenvectors.column(imin);
    let hn = Matrix3::from_fn(|i, j| h[3 * i + j]);
    // Undo the normalisation: pixels = T⁻¹ · hn.
    let tinv = Matrix3::new(spread, 0.0, mu, 0.0, spread, mv, 0.0, 0.0, 1.0);
    Some(tinv * hn)
}

/// Put `corners` (one detection, row-major in `board`'s pattern size, any of OpenCV's starts)
/// into the board's own order (module doc). `level` gives the image's grey level at a pixel.
/// Returns whether the order could be fixed by the colours (false for a board symmetric under
/// a half turn, where only the handedness is fixed).
pub fn normalise_order(
    corners: &mut [[f64; 2]],
    board: &Board,
    level: impl Fn([f64; 2]) -> Option<f64>,
) -> Result<bool, CalibrationError> {
    let (nc, nr) = (board.cols, board.rows);
    if corners.len() != nc * nr {
        return Err(CalibrationError::Camera(format!(
            "{} corners for a {nc}x{nr} board",
            corners.len()
        )));
    }
    let at = |c: &[[f64; 2]], i: usize, j: usize| c[j * nc + i];
    // Handedness: x × y as seen from the printed side is +1 with image rows pointing down.
    let (o, x, y) = (at(corners, 0, 0), at(corners, 1, 0), at(corners, 0, 1));
    let cross = (x[0] - o[0]) * (y[1] - o[1]) - (x[1] - o[1]) * (y[0] - o[0]);
    if cross < 0.0 {
        let old = corners.to_vec();
        for j in 0..nr {
            for i in 0..nc {
                corners[j * nc + i] = old[(nr - 1 - j) * nc + i];
            }
        }
    }
    if board.half_turn_symmetric() {
        return Ok(false);
    }
    let h = homography(corners, board)
        .ok_or_else(|| CalibrationError::Camera("degenerate corner grid".into()))?;
    let px = |gx: f64, gy: f64| {
        let p = h * Vector3::new(gx, gy, 1.0);
        [p.x / p.z, p.y / p.z]
    };
    let mean = |gx: f64, gy: f64| -> Option<f64> {
        // 3×3 pixels about the square's centre.
        let c = px(gx, gy);
        let mut s = 0.0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                s += level([c[0] + dx as f64, c[1] + dy as f64])?;
            }
        }
        Some(s / 9.0)
    };
    let (outer, inner) = (mean(-0.5, -0.5), mean(0.5, -0.5));
    let (Some(outer), Some(inner)) = (outer, inner) else {
        return Err(CalibrationError::Camera(
            "the board's outer squares are outside the image".into(),
        ));
    };
    if outer > inner {
        corners.reverse();
    }
    Ok(true)
}

/// Intrinsics held fixed in a calibration (`calibrate camera --fix`), OpenCV's flags: a fixed
/// distortion term stays 0 and a fixed principal point stays at the image centre ((w − 1)/2,
/// (h − 1)/2, OpenCV's convention). On a narrow field (long focal length, small board angles)
/// k2 and k3 are barely observable and fixing them at 0 is the usual remedy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FixedIntrinsics {
    /// k2 = 0.
    pub k2: bool,
    /// k3 = 0.
    pub k3: bool,
    /// p1 = p2 = 0.
    pub tangential: bool,
    /// (cx, cy) at the image centre.
    pub principal_point: bool,
}

impl FixedIntrinsics {
    /// Which of fx, fy, cx, cy, k1, k2, p1, p2, k3 are estimated.
    pub fn free(&self) -> [bool; 9] {
        let (pp, tg) = (!self.principal_point, !self.tangential);
        [true, true, pp, pp, true, !self.k2, tg, tg, !self.k3]
    }

    /// The fixed ones' names, in `parse`'s spelling.
    pub fn names(&self) -> Vec<&'static str> {
        [
            (self.k2, "k2"),
            (self.k3, "k3"),
            (self.tangential, "tangential"),
            (self.principal_point, "principal-point"),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .map(|(_, n)| *n)
        .collect()
    }

    /// Parse a comma list of `k2`, `k3`, `tangential`, `principal-point`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut f = Self::default();
        for name in s.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            match name {
                "k2" => f.k2 = true,
                "k3" => f.k3 = true,
                "tangential" => f.tangential = true,
                "principal-point" => f.principal_point = true,
                other => {
                    return Err(format!(
                        "{other:?}: the intrinsics that can be fixed are k2, k3, tangential and \
                         principal-point"
                    ))
                }
            }
        }
        Ok(f)
    }
}

/// Standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3 of a calibration: the
/// least-squares covariance σ² (JᵀJ)⁻¹ over the intrinsics and every view's pose (rotation
/// vector and translation), J the reprojection residuals' Jacobian (central differences),
/// σ² = Σe² / (N − P). JᵀJ is inverted after scaling it to a unit diagonal, so a direction the
/// views leave poorly determined (with a narrow field: the principal point, the focal length
/// against the distance) shows as a large deviation rather than being truncated away; an
/// undetermined one gives infinity.
///
/// This replaces OpenCV's `stdDeviationsIntrinsics`: on the stereo twin's narrow views
/// (OpenCV 4.6) it reported 1e-5 px for an fx that was 27 px off, and 1e-7 px for cx.
pub fn intrinsics_std_dev(
    views: &[Vec<[f64; 2]>],
    board: &Board,
    k: &magservo_core::camera::Intrinsics,
    poses: &[(Matrix3<f64>, Vector3<f64>)],
) -> [f64; 9] {
    intrinsics_std_dev_free(views, board, k, poses, [true; 9])
}

/// [`intrinsics_std_dev`] with only the intrinsics marked in `free` estimated (the others
/// were held fixed: their deviation is 0).
pub fn intrinsics_std_dev_free(
    views: &[Vec<[f64; 2]>],
    board: &Board,
    k: &magservo_core::camera::Intrinsics,
    poses: &[(Matrix3<f64>, Vector3<f64>)],
    free: [bool; 9],
) -> [f64; 9] {
    use magservo_core::camera::Camera;
    let obj: Vec<Vector3<f64>> = board
        .object_points()
        .iter()
        .map(|p| Vector3::from(*p))
        .collect();
    let nv = views.len().min(poses.len());
    let np = 9 + 6 * nv;
    let mut p0 = vec![0.0; np];
    p0[..9].copy_from_slice(&[k.fx, k.fy, k.cx, k.cy, k.k1, k.k2, k.p1, k.p2, k.k3]);
    // Residuals at parameters p: each view's pose perturbed as R = exp(ω) R₀, t = t₀ + δt.
    let residuals = |p: &[f64]| -> Option<Vec<f64>> {
        let mut kk = *k;
        [
            kk.fx, kk.fy, kk.cx, kk.cy, kk.k1, kk.k2, kk.p1, kk.p2, kk.k3,
        ] = [p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]];
        let mut out = Vec::with_capacity(2 * obj.len() * nv);
        for v in 0..nv {
            let q = &p[9 + 6 * v..15 + 6 * v];
            let w = nalgebra::Rotation3::new(Vector3::new(q[0], q[1], q[2]));
            let cam = Camera {
                intrinsics: kk,
                r: w.into_inner() * poses[v].0,
                t: poses[v].1 + Vector3::new(q[3], q[4], q[5]),
            };
            for (x, seen) in obj.iter().zip(&views[v]) {
                let u = cam.project(x)?;
                out.push(u[0] - seen[0]);
                out.push(u[1] - seen[1]);
            }
        }
        Some(out)
    };
    let Some(e0) = residuals(&p0) else {
        return [f64::INFINITY; 9];
    };
    let n = e0.len();
    if n <= np {
        return [f64::INFINITY; 9];
    }
    // The estimated parameters: the free intrinsics and every pose.
    let cols: Vec<usize> = (0..np).filter(|&j| j >= 9 || free[j]).collect();
    let nc = cols.len();
    if n <= nc {
        return [f64::INFINITY; 9];
    }
    let sigma2 = e0.iter().map(|e| e * e).sum::<f64>() / (n - nc) as f64;
    let mut jac = DMatrix::<f64>::zeros(n, nc);
    for (c, &j) in cols.iter().enumerate() {
        // Steps: 1e-6 of a focal length or centre, 1e-7 of the distortion terms, 1e-7 rad,
        // 1e-8 m: each far above rounding and well inside the linear range.
        let h = match j {
            0..=3 => 1e-6 * p0[j].abs().max(1.0),
            4..=8 => 1e-7,
            _ if (j - 9) % 6 < 3 => 1e-7,
            _ => 1e-8,
        };
        let mut pp = p0.clone();
        pp[j] += h;
        let mut pm = p0.clone();
        pm[j] -= h;
        let (Some(ep), Some(em)) = (residuals(&pp), residuals(&pm)) else {
            return [f64::INFINITY; 9];
        };
        for i in 0..n {
            jac[(i, c)] = (ep[i] - em[i]) / (2.0 * h);
        }
    }
    let jtj = jac.transpose() * &jac;
    let d: Vec<f64> = (0..nc).map(|j| 1.0 / jtj[(j, j)].sqrt()).collect();
    if d.iter().any(|v| !v.is_finite()) {
        return [f64::INFINITY; 9];
    }
    let scaled = DMatrix::from_fn(nc, nc, |i, j| jtj[(i, j)] * d[i] * d[j]);
    let Some(chol) = scaled.cholesky() else {
        return [f64::INFINITY; 9];
    };
    let inv = chol.inverse();
    std::array::from_fn(|j| match cols.iter().position(|&c| c == j) {
        Some(c) => (sigma2 * inv[(c, c)]).sqrt() * d[c],
        None => 0.0,
    })
}

/// One camera's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    /// The intrinsics (OpenCV's convention).
    pub intrinsics: magservo_core::camera::Intrinsics,
    /// Standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3 (px for the first four).
    pub std_dev: [f64; 9],
    /// Reprojection RMS over all views, px.
    pub rms_px: f64,
    /// Reprojection RMS per view, px.
    pub per_view_rms_px: Vec<f64>,
    /// Each view's board pose in the camera: X_cam = R X_board + t.
    pub poses: Vec<(Matrix3<f64>, Vector3<f64>)>,
}

/// A stereo pair's calibration: X_cam2 = R X_cam1 + T.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// Rotation camera 1 → camera 2.
    pub r: Matrix3<f64>,
    /// Translation, m.
    pub t: Vector3<f64>,
    /// Reprojection RMS over both views of every pair, px.
    pub rms_px: f64,
    /// Reprojection RMS per pair, camera 1 and camera 2, px.
    pub per_view_rms_px: Vec<[f64; 2]>,
}

/// OpenCV's chessboard detection and calibration (feature `opencv`).
#[cfg(feature = "opencv")]
pub mod opencv_cal {
    use super::{
        normalise_order, Board, CameraCalibration, Corners, FixedIntrinsics, StereoCalibration,
    };
    use crate::CalibrationError;
    use magservo_core::camera::Intrinsics;
    use magservo_core::{CameraImage, Pixels};
    use nalgebra::{Matrix3, Vector3};
    use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, TermCriteria_Type, Vector};
    use opencv::prelude::*;
    use opencv::{calib3d, imgproc};

    fn cverr(what: &str, e: opencv::Error) -> CalibrationError {
        CalibrationError::Camera(format!("{what}: OpenCV: {e}"))
    }

    /// The image as 8-bit grey (RGB: the mean of the channels; 16-bit: the top 8 bits).
    fn grey(img: &CameraImage) -> Vec<u8> {
        match &img.pixels {
            Pixels::Rgb8(p) => p
                .chunks_exact(3)
                .map(|c| ((c[0] as u16 + c[1] as u16 + c[2] as u16) / 3) as u8)
                .collect(),
            Pixels::Mono16(p) => p.iter().map(|&v| (v >> 8) as u8).collect(),
        }
    }

    fn criteria(count: i32, eps: f64) -> Result<TermCriteria, CalibrationError> {
        TermCriteria::new(
            TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
            count,
            eps,
        )
        .map_err(|e| cverr("criteria", e))
    }

    /// The board's inner corners in `img`, refined to sub-pixel and in the board's own order;
    /// `Ok(None)` when the board is not found.
    pub fn find_corners(
        img: &CameraImage,
        board: &Board,
    ) -> Result<Option<Vec<[f64; 2]>>, CalibrationError> {
        let g = grey(img);
        let mat = Mat::new_rows_cols_with_data(img.height as i32, img.width as i32, &g)
            .map_err(|e| cverr("image", e))?;
        let size = Size::new(board.cols as i32, board.rows as i32);
        let mut corners = Vector::<Point2f>::new();
        let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
        let found = calib3d::find_chessboard_corners(&mat, size, &mut corners, flags)
            .map_err(|e| cverr("findChessboardCorners", e))?;
        if !found {
            return Ok(None);
        }
        imgproc::corner_sub_pix(
            &mat,
            &mut corners,
            Size::new(11, 11),
            Size::new(-1, -1),
            criteria(100, 1e-4)?,
        )
        .map_err(|e| cverr("cornerSubPix", e))?;
        let mut pts: Vec<[f64; 2]> = corners.iter().map(|p| [p.x as f64, p.y as f64]).collect();
        let level = |p: [f64; 2]| {
            let (c, r) = (p[0].round(), p[1].round());
            (c >= 0.0 && r >= 0.0 && (c as usize) < img.width && (r as usize) < img.height)
                .then(|| g[r as usize * img.width + c as usize] as f64)
        };
        normalise_order(&mut pts, board, level)?;
        Ok(Some(pts))
    }

    fn object_points(board: &Board, views: usize) -> Vector<Vector<Point3f>> {
        let one: Vector<Point3f> = board
            .object_points()
            .iter()
            .map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
            .collect();
        (0..views).map(|_| one.clone()).collect()
    }

    fn image_points(views: &[&Vec<[f64; 2]>]) -> Vector<Vector<Point2f>> {
        views
            .iter()
            .map(|v| {
                v.iter()
                    .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
                    .collect()
            })
            .collect()
    }

    fn camera_matrix(k: &Intrinsics) -> Result<(Mat, Mat), CalibrationError> {
        let m = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
            .map_err(|e| cverr("camera matrix", e))?;
        let d = Mat::from_slice(&[k.k1, k.k2, k.p1, k.p2, k.k3])
            .map_err(|e| cverr("distortion", e))?
            .try_clone()
            .map_err(|e| cverr("distortion", e))?;
        Ok((m, d))
    }

    fn at(m: &impl MatTraitConst, i: i32, j: i32) -> Result<f64, CalibrationError> {
        m.at_2d::<f64>(i, j)
            .copied()
            .map_err(|e| cverr("result", e))
    }

    fn flat(m: &Mat) -> Result<Vec<f64>, CalibrationError> {
        let m = m.reshape(1, 1).map_err(|e| cverr("result", e))?;
        (0..m.cols()).map(|j| at(&m, 0, j)).collect()
    }

    fn rotation(rvec: &Mat) -> Result<Matrix3<f64>, CalibrationError> {
        let mut r = Mat::default();
        calib3d::rodrigues_def(rvec, &mut r).map_err(|e| cverr("Rodrigues", e))?;
        let mut out = Matrix3::zeros();
        for i in 0..3 {
            for j in 0..3 {
                out[(i, j)] = at(&r, i as i32, j as i32)?;
            }
        }
        Ok(out)
    }

    /// Calibrate one camera of `width × height` pixels from corner `views` of `board`
    /// (`calibrateCameraExtended`, the five-coefficient model).
    pub fn calibrate_camera(
        views: &[Vec<[f64; 2]>],
        board: &Board,
        width: usize,
        height: usize,
    ) -> Result<CameraCalibration, CalibrationError> {
        calibrate_camera_fixing(views, board, width, height, FixedIntrinsics::default())
    }

    /// [`calibrate_camera`] with the intrinsics of `fixed` held (OpenCV's `CALIB_FIX_K2`,
    /// `CALIB_FIX_K3`, `CALIB_ZERO_TANGENT_DIST`, `CALIB_FIX_PRINCIPAL_POINT`); their standard
    /// deviations are 0.
    pub fn calibrate_camera_fixing(
        views: &[Vec<[f64; 2]>],
        board: &Board,
        width: usize,
        height: usize,
        fixed: FixedIntrinsics,
    ) -> Result<CameraCalibration, CalibrationError> {
        if views.len() < 3 {
            return Err(CalibrationError::Camera(format!(
                "{} views with the board found: calibration needs at least 3 (10–20 in varied tilts is usual)",
                views.len()
            )));
        }
        let obj = object_points(board, views.len());
        let img = image_points(&views.iter().collect::<Vec<_>>());
        let mut k = Mat::default();
        let mut d = Mat::default();
        let mut rvecs = Vector::<Mat>::new();
        let mut tvecs = Vector::<Mat>::new();
        let (mut sdi, mut sde, mut pve) = (Mat::default(), Mat::default(), Mat::default());
        let flags = [
            (fixed.k2, calib3d::CALIB_FIX_K2),
            (fixed.k3, calib3d::CALIB_FIX_K3),
            (fixed.tangential, calib3d::CALIB_ZERO_TANGENT_DIST),
            (fixed.principal_point, calib3d::CALIB_FIX_PRINCIPAL_POINT),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .fold(0, |f, (_, flag)| f | flag);
        let rms = calib3d::calibrate_camera_extended(
            &obj,
            &img,
            Size::new(width as i32, height as i32),
            &mut k,
            &mut d,
            &mut rvecs,
            &mut tvecs,
            &mut sdi,
            &mut sde,
            &mut pve,
            flags,
            criteria(30, f64::EPSILON)?,
        )
        .map_err(|e| cverr("calibrateCameraExtended", e))?;
        let dist = flat(&d)?;
        let intrinsics = Intrinsics {
            fx: at(&k, 0, 0)?,
            fy: at(&k, 1, 1)?,
            cx: at(&k, 0, 2)?,
            cy: at(&k, 1, 2)?,
            k1: dist[0],
            k2: dist[1],
            p1: dist[2],
            p2: dist[3],
            k3: dist.get(4).copied().unwrap_or(0.0),
            width,
            height,
        };
        let mut poses = Vec::new();
        for (rv, tv) in rvecs.iter().zip(tvecs.iter()) {
            let t = flat(&tv)?;
            poses.push((rotation(&rv)?, Vector3::new(t[0], t[1], t[2])));
        }
        Ok(CameraCalibration {
            intrinsics,
            std_dev: super::intrinsics_std_dev_free(
                views,
                board,
                &intrinsics,
                &poses,
                fixed.free(),
            ),
            rms_px: rms,
            per_view_rms_px: flat(&pve)?,
            poses,
        })
    }

    /// The board's pose in a calibrated camera from one view's corners (`solvePnP`,
    /// iterative): X_cam = R X_board + t.
    pub fn board_pose(
        corners: &[[f64; 2]],
        board: &Board,
        k: &Intrinsics,
    ) -> Result<(Matrix3<f64>, Vector3<f64>), CalibrationError> {
        let obj = object_points(board, 1)
            .get(0)
            .map_err(|e| cverr("points", e))?;
        let img = image_points(&[&corners.to_vec()])
            .get(0)
            .map_err(|e| cverr("points", e))?;
        let (km, d) = camera_matrix(k)?;
        let (mut rv, mut tv) = (Mat::default(), Mat::default());
        let ok = calib3d::solve_pnp(
            &obj,
            &img,
            &km,
            &d,
            &mut rv,
            &mut tv,
            false,
            calib3d::SOLVEPNP_ITERATIVE,
        )
        .map_err(|e| cverr("solvePnP", e))?;
        if !ok {
            return Err(CalibrationError::Camera(
                "solvePnP found no board pose".into(),
            ));
        }
        let t = flat(&tv)?;
        Ok((rotation(&rv)?, Vector3::new(t[0], t[1], t[2])))
    }

    /// The pose of camera 2 in camera 1 from `pairs` of corner views (camera 1, camera 2) of
    /// `board` with both cameras' intrinsics fixed (`stereoCalibrate`).
    pub fn calibrate_stereo(
        pairs: &[(Corners, Corners)],
        board: &Board,
        cam1: &Intrinsics,
        cam2: &Intrinsics,
    ) -> Result<StereoCalibration, CalibrationError> {
        if board.half_turn_symmetric() {
            return Err(CalibrationError::Camera(format!(
                "a {}x{} board looks the same after a half turn, so the two cameras may label its corners differently: use one with cols + rows odd (e.g. 9x6)",
                board.cols, board.rows
            )));
        }
        if pairs.is_empty() {
            return Err(CalibrationError::Camera(
                "no image pair with the board found in both views".into(),
            ));
        }
        let obj = object_points(board, pairs.len());
        let i1 = image_points(&pairs.iter().map(|p| &p.0).collect::<Vec<_>>());
        let i2 = image_points(&pairs.iter().map(|p| &p.1).collect::<Vec<_>>());
        let (mut k1, mut d1) = camera_matrix(cam1)?;
        let (mut k2, mut d2) = camera_matrix(cam2)?;
        let (mut r, mut t, mut e, mut f, mut pve) = (
            Mat::default(),
            Mat::default(),
            Mat::default(),
            Mat::default(),
            Mat::default(),
        );
        let rms = calib3d::stereo_calibrate_extended(
            &obj,
            &i1,
            &i2,
            &mut k1,
            &mut d1,
            &mut k2,
            &mut d2,
            Size::new(cam1.width as i32, cam1.height as i32),
            &mut r,
            &mut t,
            &mut e,
            &mut f,
            &mut pve,
            calib3d::CALIB_FIX_INTRINSIC,
            criteria(200, 1e-12)?,
        )
        .map_err(|e| cverr("stereoCalibrate", e))?;
        let mut rm = Matrix3::zeros();
        for i in 0..3 {
            for j in 0..3 {
                rm[(i, j)] = at(&r, i as i32, j as i32)?;
            }
        }
        let tv = flat(&t)?;
        let per = flat(&pve)?;
        Ok(StereoCalibration {
            r: rm,
            t: Vector3::new(tv[0], tv[1], tv[2]),
            rms_px: rms,
            per_view_rms_px: per.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_intrinsics_parse_from_a_list_and_name_what_is_free() {
        let f = FixedIntrinsics::parse("k3, tangential").unwrap();
        assert_eq!(
            f,
            FixedIntrinsics {
                k3: true,
                tangential: true,
                ..FixedIntrinsics::default()
            }
        );
        assert_eq!(
            f.free(),
            [true, true, true, true, true, true, false, false, false]
        );
        let pp = FixedIntrinsics::parse("principal-point,k2").unwrap();
        assert_eq!(
            pp.free(),
            [true, true, false, false, true, false, true, true, true]
        );
        let err = FixedIntrinsics::parse("k3,fx").unwrap_err();
        assert!(
            err.contains("\"fx\"") && err.contains("principal-point"),
            "{err}"
        );
        assert_eq!(pp.names(), vec!["k2", "principal-point"]);
    }

    #[test]
    fn boards_parse_and_name_their_fault() {
        let b = Board::parse("9x6", 2.5e-3).unwrap();
        assert_eq!((b.cols, b.rows), (9, 6));
        assert!(!b.half_turn_symmetric());
        assert!(Board::parse("8x6", 1e-3).unwrap().half_turn_symmetric());
        for bad in ["9", "9x", "x6", "1x6", "9x6x2", "ninexsix"] {
            let e = Board::parse(bad, 1e-3).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("COLSxROWS"), "{e}");
        }
        assert!(Board::parse("9x6", 0.0).is_err());
    }

    /// A synthetic view: corners of `board` under the affine map (x, y) → o + x a + y b (grid
    /// units), and the level of the pattern (black outer square at (−½, −½)) at a pixel.
    fn view(
        board: &Board,
        o: [f64; 2],
        a: [f64; 2],
        b: [f64; 2],
    ) -> (Vec<[f64; 2]>, impl Fn([f64; 2]) -> Option<f64>) {
        let corners = (0..board.rows)
            .flat_map(|j| {
                (0..board.cols).map(move |i| {
                    let (x, y) = (i as f64, j as f64);
                    [o[0] + x * a[0] + y * b[0], o[1] + x * a[1] + y * b[1]]
                })
            })
            .collect();
        let det = a[0] * b[1] - a[1] * b[0];
        let level = move |p: [f64; 2]| {
            let (u, v) = (p[0] - o[0], p[1] - o[1]);
            let x = (u * b[1] - v * b[0]) / det;
            let y = (a[0] * v - a[1] * u) / det;
            let (sa, sb) = (x.floor(), y.floor());
            Some(if (sa + sb).rem_euclid(2.0) == 0.0 {
                20.0
            } else {
                220.0
            })
        };
        (corners, level)
    }

    #[test]
    fn every_start_opencv_may_give_is_put_into_the_board_order() {
        let board = Board::parse("9x6", 1e-3).unwrap();
        // Seen from the printed side, rolled by 30°: x to the right and down a little.
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let (want, level) = view(
            &board,
            [300.0, 200.0],
            [40.0 * c, 40.0 * s],
            [-40.0 * s, 40.0 * c],
        );
        let (nc, nr) = (board.cols, board.rows);
        let reorder = |f: &dyn Fn(usize, usize) -> (usize, usize)| -> Vec<[f64; 2]> {
            (0..nr)
                .flat_map(|j| (0..nc).map(move |i| (i, j)))
                .map(|(i, j)| {
                    let (oi, oj) = f(i, j);
                    want[oj * nc + oi]
                })
                .collect()
        };
        let starts: [&dyn Fn(usize, usize) -> (usize, usize); 4] = [
            &|i, j| (i, j),
            &|i, j| (nc - 1 - i, nr - 1 - j),
            &|i, j| (i, nr - 1 - j),
            &|i, j| (nc - 1 - i, j),
        ];
        for f in starts {
            let mut got = reorder(f);
            assert!(normalise_order(&mut got, &board, &level).unwrap());
            assert_eq!(got, want);
        }
        // A symmetric board: only the handedness is fixed, and it says so.
        let sym = Board::parse("8x6", 1e-3).unwrap();
        let (w2, l2) = view(&sym, [0.0, 0.0], [10.0, 0.0], [0.0, 10.0]);
        let mut flipped: Vec<[f64; 2]> = (0..6)
            .rev()
            .flat_map(|j| w2[j * 8..j * 8 + 8].to_vec())
            .collect();
        assert!(!normalise_order(&mut flipped, &sym, l2).unwrap());
        assert_eq!(flipped, w2);
    }
}
