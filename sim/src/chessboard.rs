//! Rendered chessboards for camera calibration (issue 17): a flat printed board posed in the
//! rig frame and seen through a camera's lens model ([`magservo_core::camera`]), ray-cast per
//! pixel (4×4 supersampled where a square's edge crosses the pixel), under the stereo twin's
//! vignetting and noise.
//!
//! The board has `cols × rows` inner corners (OpenCV's pattern size), so `(cols + 1) × (rows +
//! 1)` squares of side `square_m`, and a white margin of `margin_squares` around them. In the
//! board frame inner corner (i, j) lies at (i s, j s, 0), i along the rows of corners (OpenCV's
//! order: i fastest). The square beyond corner (0, 0), centred at (−s/2, −s/2), is black, and
//! square (a, b) (a, b ≥ −1) is black when a + b is even. The pattern is printed on the side
//! seen against the board's +z axis (a camera looking along +z sees it); the back is plain grey.

use magservo_core::camera::Camera;
use magservo_core::{CameraImage, Pixels};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::Rng;

use crate::SimError;

/// A chessboard: inner corners and square size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chessboard {
    /// Inner corners per row.
    pub cols: usize,
    /// Rows of inner corners.
    pub rows: usize,
    /// Side of a square, m.
    pub square_m: f64,
    /// White margin around the squares, in squares.
    pub margin_squares: f64,
}

impl Chessboard {
    /// A board of `cols × rows` inner corners of `square_m`, with a one-square margin.
    pub fn new(cols: usize, rows: usize, square_m: f64) -> Result<Self, SimError> {
        if !(cols >= 2 && rows >= 2 && cols * rows <= 10_000) {
            return Err(SimError::BadParameter {
                name: "board corners",
                value: (cols * rows) as f64,
                why: "a board needs 2 to 10000 inner corners, at least 2 per side",
            });
        }
        if !(square_m.is_finite() && square_m > 0.0) {
            return Err(SimError::BadParameter {
                name: "square_m",
                value: square_m,
                why: "the square side must be > 0",
            });
        }
        Ok(Self {
            cols,
            rows,
            square_m,
            margin_squares: 1.0,
        })
    }

    /// The inner corners in the board frame, OpenCV's order (i along a row, fastest), m.
    pub fn corners(&self) -> Vec<Vector3<f64>> {
        (0..self.rows)
            .flat_map(|j| {
                (0..self.cols).map(move |i| {
                    Vector3::new(i as f64 * self.square_m, j as f64 * self.square_m, 0.0)
                })
            })
            .collect()
    }

    /// The board's centre in its frame, m.
    pub fn centre(&self) -> Vector3<f64> {
        Vector3::new(
            (self.cols - 1) as f64 * self.square_m / 2.0,
            (self.rows - 1) as f64 * self.square_m / 2.0,
            0.0,
        )
    }

    /// Reflectance at board point (x, y) (board frame, m): 1 white, 0 black, `None` off the
    /// board.
    fn reflectance(&self, x: f64, y: f64) -> Option<f64> {
        let s = self.square_m;
        let (a, b) = ((x / s).floor(), (y / s).floor());
        let m = self.margin_squares;
        let (ncols, nrows) = (self.cols as f64, self.rows as f64);
        if x < -(1.0 + m) * s || y < -(1.0 + m) * s || x > (ncols + m) * s || y > (nrows + m) * s {
            return None;
        }
        let on_squares = a >= -1.0 && b >= -1.0 && a <= ncols - 1.0 && b <= nrows - 1.0;
        Some(if on_squares && (a + b).rem_euclid(2.0) == 0.0 {
            0.0
        } else {
            1.0
        })
    }

    /// Distance from (x, y) to the nearest square edge or board outline, m.
    fn edge_distance(&self, x: f64, y: f64) -> f64 {
        let s = self.square_m;
        let to_grid = |v: f64| (v / s - (v / s).round()).abs() * s;
        let m = self.margin_squares;
        let outline = [
            (x + (1.0 + m) * s).abs(),
            (y + (1.0 + m) * s).abs(),
            (x - (self.cols as f64 + m) * s).abs(),
            (y - (self.rows as f64 + m) * s).abs(),
        ];
        outline
            .into_iter()
            .fold(to_grid(x).min(to_grid(y)), f64::min)
    }
}

/// A board's pose in the rig frame: X_rig = R X_board + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardPose {
    /// Rotation, board to rig.
    pub r: Matrix3<f64>,
    /// The board origin (inner corner (0, 0)) in the rig frame, m.
    pub t: Vector3<f64>,
}

impl BoardPose {
    /// The pose whose board centre is at `centre_m` with the board's +z along `normal` (the
    /// printed side faces −normal) and its x axis rotated by `roll_rad` about it from the
    /// horizontal.
    pub fn facing(
        board: &Chessboard,
        centre_m: Vector3<f64>,
        normal: Vector3<f64>,
        roll_rad: f64,
    ) -> Self {
        let z = normal.normalize();
        // A horizontal x (perpendicular to z and to the rig's z), unless z is vertical.
        let x0 = Vector3::z().cross(&z);
        let x0 = if x0.norm() < 1e-9 {
            Vector3::x()
        } else {
            x0.normalize()
        };
        let y0 = z.cross(&x0);
        let r0 = Matrix3::from_columns(&[x0, y0, z]);
        let r = Rotation3::from_axis_angle(&Unit::new_normalize(z), roll_rad).into_inner() * r0;
        Self {
            r,
            t: centre_m - r * board.centre(),
        }
    }

    /// Inner corner positions in the rig frame, OpenCV's order, m.
    pub fn corners_rig(&self, board: &Chessboard) -> Vec<Vector3<f64>> {
        board
            .corners()
            .iter()
            .map(|c| self.r * c + self.t)
            .collect()
    }
}

/// How a board image looks: levels, vignetting and noise (DN of 8 bits).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardLook {
    /// White squares and margin, DN at the image centre.
    pub white_dn: f64,
    /// Black squares, DN.
    pub black_dn: f64,
    /// Background beyond the board and the board's back, DN.
    pub background_dn: f64,
    /// Vignetting: level × (1 − v ρ²), ρ the distance from the centre over the half-diagonal.
    pub vignetting: f64,
    /// Gaussian noise per channel, DN.
    pub noise_dn: f64,
}

impl Default for BoardLook {
    fn default() -> Self {
        Self {
            white_dn: 220.0,
            black_dn: 30.0,
            background_dn: 90.0,
            vignetting: 0.3,
            noise_dn: 2.0,
        }
    }
}

/// Render `cam`'s RGB-8 (grey) image of `board` at `pose`.
pub fn render_board(
    cam: &Camera,
    board: &Chessboard,
    pose: &BoardPose,
    look: &BoardLook,
    rng: &mut impl Rng,
) -> CameraImage {
    let k = &cam.intrinsics;
    let (w, h) = (k.width, k.height);
    let o = cam.centre();
    // The ray o + s d in the board frame: origin ob, direction R^T d.
    let rt = pose.r.transpose();
    let ob = rt * (o - pose.t);
    // Level seen along board-frame direction db: None for the background.
    let sample = |db: &Vector3<f64>| -> Option<f64> {
        if db.z.abs() < 1e-12 {
            return None;
        }
        let s = -ob.z / db.z;
        if s <= 0.0 {
            return None;
        }
        let (x, y) = (ob.x + s * db.x, ob.y + s * db.y);
        let r = board.reflectance(x, y)?;
        // Seen from the back (the ray runs against +z): plain.
        Some(if db.z > 0.0 { r } else { -1.0 })
    };
    let half_diag2 = (w as f64 / 2.0).powi(2) + (h as f64 / 2.0).powi(2);
    let level = |r: Option<f64>| match r {
        Some(r) if r >= 0.0 => look.black_dn + r * (look.white_dn - look.black_dn),
        _ => look.background_dn,
    };
    let mut px = vec![0u8; 3 * w * h];
    for row in 0..h {
        for col in 0..w {
            let (u, v) = (col as f64, row as f64);
            let rho2 = ((u - w as f64 / 2.0).powi(2) + (v - h as f64 / 2.0).powi(2)) / half_diag2;
            let gain = 1.0 - look.vignetting * rho2;
            let centre = cam.ray([u, v]).map(|d| rt * d);
            // Supersample where an edge is within ~1.5 px of the pixel centre: the pixel's
            // footprint on the board is (distance / f) / |cos incidence|.
            let edge = centre.is_some_and(|db| {
                if db.z.abs() < 1e-12 {
                    return false;
                }
                let s = -ob.z / db.z;
                if s <= 0.0 {
                    return false;
                }
                let foot = s / k.fx.min(k.fy) / db.z.abs().max(0.05);
                board.edge_distance(ob.x + s * db.x, ob.y + s * db.y) < 1.5 * foot
            });
            let value = if edge {
                let n = 4;
                let mut acc = 0.0;
                for sy in 0..n {
                    for sx in 0..n {
                        let sub = [
                            u + (sx as f64 + 0.5) / n as f64 - 0.5,
                            v + (sy as f64 + 0.5) / n as f64 - 0.5,
                        ];
                        acc += level(cam.ray(sub).and_then(|d| sample(&(rt * d))));
                    }
                }
                acc / (n * n) as f64
            } else {
                level(centre.and_then(|db| sample(&db)))
            };
            let i = 3 * (row * w + col);
            let g = gain * value;
            for ch in 0..3 {
                let noisy = g + look.noise_dn * rng.sample::<f64, _>(rand_distr::StandardNormal);
                px[i + ch] = noisy.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    CameraImage {
        width: w,
        height: h,
        pixels: Pixels::Rgb8(px),
    }
}

/// `n` poses of a board at random about the rig's centre for calibrating `cam` alone: the
/// board faces the camera within `tilt_deg` (uniform in the tilt's direction), rolled within
/// ±30°, its centre within ±`spread_m` of the centre on each axis.
pub fn poses_facing(
    board: &Chessboard,
    cam: &Camera,
    n: usize,
    tilt_deg: f64,
    spread_m: f64,
    rng: &mut impl Rng,
) -> Vec<BoardPose> {
    // The camera's viewing direction in the rig frame (its optical axis, +Z_cam).
    let view = cam.r.transpose() * Vector3::z();
    poses_along(board, view, n, tilt_deg, spread_m, rng)
}

/// `n` poses seen by both cameras: the board's normal halfway between their viewing
/// directions, then tilted as for [`poses_facing`].
pub fn poses_between(
    board: &Chessboard,
    cams: &[Camera; 2],
    n: usize,
    tilt_deg: f64,
    spread_m: f64,
    rng: &mut impl Rng,
) -> Vec<BoardPose> {
    let view = cams[0].r.transpose() * Vector3::z() + cams[1].r.transpose() * Vector3::z();
    poses_along(board, view, n, tilt_deg, spread_m, rng)
}

fn poses_along(
    board: &Chessboard,
    view: Vector3<f64>,
    n: usize,
    tilt_deg: f64,
    spread_m: f64,
    rng: &mut impl Rng,
) -> Vec<BoardPose> {
    let view = view.normalize();
    // Two directions perpendicular to the view to tilt about.
    let a = view.cross(&Vector3::z());
    let a = if a.norm() < 1e-9 {
        Vector3::x()
    } else {
        a.normalize()
    };
    let b = view.cross(&a);
    (0..n)
        .map(|_| {
            let phi = rng.random_range(0.0..std::f64::consts::TAU);
            let tilt = tilt_deg.to_radians() * rng.random_range(0.3f64..1.0).sqrt();
            let axis = Unit::new_normalize(a * phi.cos() + b * phi.sin());
            let normal = Rotation3::from_axis_angle(&axis, tilt) * view;
            let centre = Vector3::from_fn(|_, _| rng.random_range(-spread_m..=spread_m));
            let roll = rng.random_range(-30f64..30.0).to_radians();
            BoardPose::facing(board, centre, normal, roll)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stereo::batmag_cameras;
    use rand::SeedableRng;

    #[test]
    fn corners_follow_opencv_order_and_the_first_outer_square_is_black() {
        let b = Chessboard::new(9, 6, 2.5e-3).unwrap();
        let c = b.corners();
        assert_eq!(c.len(), 54);
        assert_eq!(c[1] - c[0], Vector3::new(2.5e-3, 0.0, 0.0));
        assert_eq!(c[9] - c[0], Vector3::new(0.0, 2.5e-3, 0.0));
        let s = 2.5e-3;
        assert_eq!(b.reflectance(-0.5 * s, -0.5 * s), Some(0.0));
        assert_eq!(b.reflectance(0.5 * s, -0.5 * s), Some(1.0));
        assert_eq!(b.reflectance(0.5 * s, 0.5 * s), Some(0.0));
        // The far corner's outer square of a 9×6 board is white: the board is not symmetric
        // under a half turn, so its corner order is unique.
        assert_eq!(b.reflectance(8.5 * s, 5.5 * s), Some(1.0));
        // Margin white, beyond it nothing.
        assert_eq!(b.reflectance(-1.5 * s, 0.0), Some(1.0));
        assert_eq!(b.reflectance(-2.5 * s, 0.0), None);
    }

    #[test]
    fn a_rendered_corner_sits_at_its_projection() {
        let [c1, _] = batmag_cameras();
        let b = Chessboard::new(4, 3, 2.5e-3).unwrap();
        let pose = BoardPose::facing(&b, Vector3::zeros(), -Vector3::x(), 0.2);
        // A 256² crop about the projection of corner (1, 1) (shift the principal point).
        let corner = pose.corners_rig(&b)[5];
        let p = c1.project(&corner).unwrap();
        let mut small = c1;
        small.intrinsics.cx -= p[0].floor() - 128.0;
        small.intrinsics.cy -= p[1].floor() - 128.0;
        small.intrinsics.width = 256;
        small.intrinsics.height = 256;
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        let img = render_board(&small, &b, &pose, &BoardLook::default(), &mut rng);
        let q = small.project(&corner).unwrap();
        // Along the board's diagonals from the corner: the squares (0,0) and (1,1) are black,
        // (1,0) and (0,1) white; in the image the board's x axis is rolled by 0.2 rad.
        let at = |bx: f64, by: f64| {
            let x = pose.r * (b.corners()[5] + Vector3::new(bx, by, 0.0)) + pose.t;
            let p = small.project(&x).unwrap();
            img.rgb(p[1].round() as usize, p[0].round() as usize)
                .unwrap()[0] as f64
        };
        let d = 1.2e-3;
        assert!(
            at(-d, -d) < 60.0 && at(d, d) < 60.0,
            "{} {}",
            at(-d, -d),
            at(d, d)
        );
        assert!(at(d, -d) > 150.0 && at(-d, d) > 150.0);
        // The corner's pixel is the mean of the four squares.
        let mid = img
            .rgb(q[1].round() as usize, q[0].round() as usize)
            .unwrap()[0] as f64;
        assert!((mid - 125.0).abs() < 40.0, "{mid}");
    }

    #[test]
    fn poses_face_their_cameras() {
        let cams = batmag_cameras();
        let b = Chessboard::new(9, 6, 2.5e-3).unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(2);
        for p in poses_facing(&b, &cams[0], 20, 40.0, 3e-3, &mut rng) {
            let n = p.r * Vector3::z();
            // Camera 1 looks along −x: the board's +z within 40° of it.
            assert!(
                n.dot(&-Vector3::x()) > 40f64.to_radians().cos() - 1e-12,
                "{n}"
            );
            let c = p.r * b.centre() + p.t;
            assert!(c.amax() <= 3e-3 + 1e-15);
        }
        for p in poses_between(&b, &cams, 20, 15.0, 3e-3, &mut rng) {
            let n = p.r * Vector3::z();
            for c in &cams {
                assert!(n.dot(&(c.r.transpose() * Vector3::z())) > 0.3, "{n}");
            }
        }
    }
}
