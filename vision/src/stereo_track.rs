//! Stereo colour tracking of the multi-coil rig's robots (002 III.A, Fig. 5): in each view the
//! largest blob of each robot's HSV range ([`crate::colour`]), its image centre undistorted
//! through the camera's lens model, and the two views triangulated (DLT refined by
//! Gauss–Newton on the reprojection error, [`crate::stereo`]). Beyond 002, the image centre
//! is the circle fitted to the blob's sub-pixel outline ([`edge_circle`]) rather than its
//! centroid: the threshold keeps more of a sphere's lit edge than of its shaded one, which
//! moves the centroid ~0.15 px towards the light (4–5 µm at 002's 27 µm per pixel).
//!
//! A robot is flagged occluded in a view when another robot's blob touches its own there and
//! that robot is nearer to the camera, or when its blob is much smaller (below
//! `occlusion_ratio`) than the other view's implies at that view's distance: its blob there
//! is the visible part, not the sphere. Its image centre there is then the circle fitted to
//! the part of its outline that borders the background (sub-pixel, else the threshold's:
//! [`outline_on_background`]), with the radius the full view's circle (else blob) implies at
//! this view's distance (free when both views are occluded), and the two views are
//! triangulated as usual. Where too little outline is left for the fit, the position is the full view's ray
//! at the depth along it of the prediction (`predicted`, when given and within 1 mm of the
//! plain estimate) or of the plain estimate.
//!
//! A robot whose blob is missing in one view is hidden there when its predicted image
//! position falls on a nearer robot's blob: its position is the other view's ray at the
//! prediction's depth, flagged occluded. Otherwise a robot missing in a view is lost in that
//! frame (no position is reported).

use magservo_core::camera::Camera;
use magservo_core::CameraImage;
use nalgebra::Vector3;

use crate::colour::{
    largest_blob, largest_blob_coarse, largest_blobs_coarse, outline_on_background,
    subpixel_outline, Blob, ColourClass, PixelRect,
};
use crate::stereo::{projection, reprojection_rms_px, triangulate_refined};
use crate::VisionError;

/// Both views' undistorted blob centres and the triangulated point.
type Triangulated = ([f64; 2], [f64; 2], Vector3<f64>);

/// One robot in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoFix {
    /// Position, m, in the cameras' reference frame (camera 1's for a stereo calibration);
    /// `None` when lost.
    pub pos_m: Option<Vector3<f64>>,
    /// RMS reprojection error of the two blob centres, px (NaN when lost or occluded).
    pub reproj_px: f64,
    /// The blob in each view, if found.
    pub blobs: [Option<Blob>; 2],
    /// One view sees only part of the robot.
    pub occluded: bool,
    /// The depth along one view's ray is the prediction's (too little of the robot was seen
    /// in the other view): that ray's unit direction, rig frame, along which the position
    /// was not measured. `None`: measured in 3-D.
    pub unmeasured_along: Option<Vector3<f64>>,
}

impl StereoFix {
    /// Whether the depth along one view's ray is the prediction's ([`Self::unmeasured_along`]).
    pub fn from_prediction(&self) -> bool {
        self.unmeasured_along.is_some()
    }
}

/// Settings of [`track_pair`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoSettings {
    /// Smallest blob, px.
    pub min_area_px: usize,
    /// A view's blob below this share of the other view's (distance-scaled) is occluded.
    pub occlusion_ratio: f64,
    /// Gauss–Newton steps of the triangulation.
    pub refine_iterations: usize,
    /// Without a search region, views are searched coarse to fine with this step
    /// ([`largest_blob_coarse`]; 1: every pixel).
    pub coarse_step: usize,
    /// A view's image centre is the circle fitted to the blob's sub-pixel outline
    /// ([`subpixel_outline`], [`edge_circle`]) rather than its centroid, which the threshold
    /// moves towards the light; the centroid where the fit fails. `false`: the centroid
    /// (002's pipeline).
    pub subpixel_edges: bool,
}

impl Default for StereoSettings {
    fn default() -> Self {
        Self {
            min_area_px: 20,
            occlusion_ratio: 0.7,
            refine_iterations: 5,
            coarse_step: 4,
            subpixel_edges: true,
        }
    }
}

/// Track each robot (one [`ColourClass`] each) in the two views `images` of `cameras`, each
/// view searched in `rois` when given (per robot and view), else the whole image.
/// `predicted` (per robot, m) resolves occlusions.
pub fn track_pair(
    cameras: &[Camera; 2],
    images: [&CameraImage; 2],
    classes: &[ColourClass],
    rois: Option<&[[Option<PixelRect>; 2]]>,
    predicted: Option<&[Vector3<f64>]>,
    settings: &StereoSettings,
) -> Result<Vec<StereoFix>, VisionError> {
    let p = cameras.map(|c| projection(&c.intrinsics.k(), &c.r, &c.t));
    // First pass: blobs and the plain triangulation of every robot.
    let mut found: Vec<([Option<Blob>; 2], Option<Triangulated>)> =
        Vec::with_capacity(classes.len());
    // Per robot and view, the sub-pixel outline and the circle fitted to it (centre, radius;
    // px): an occluded view's refit reuses the outline.
    let mut circles: Vec<[Option<Circle>; 2]> = Vec::with_capacity(classes.len());
    let mut outlines: Vec<[Vec<[f64; 2]>; 2]> = Vec::with_capacity(classes.len());
    // Without regions, each view's subsample is classified once for every robot.
    let search =
        |image| largest_blobs_coarse(image, classes, settings.coarse_step, settings.min_area_px);
    let whole: Option<[Vec<Option<Blob>>; 2]> = match rois {
        None => Some([search(images[0])?, search(images[1])?]),
        Some(_) => None,
    };
    for (j, class) in classes.iter().enumerate() {
        let mut blobs = [None; 2];
        for v in 0..2 {
            let roi = rois.and_then(|r| r.get(j)).and_then(|r| r[v]);
            blobs[v] = match (roi, &whole) {
                (Some(_), _) => largest_blob(images[v], class, roi, settings.min_area_px)?,
                (None, Some(w)) => w[v][j],
                (None, None) => largest_blob_coarse(
                    images[v],
                    class,
                    settings.coarse_step,
                    settings.min_area_px,
                )?,
            };
        }
        let mut circle = [None; 2];
        let mut outline = [Vec::new(), Vec::new()];
        if settings.subpixel_edges {
            for v in 0..2 {
                if let Some(b) = &blobs[v] {
                    outline[v] = subpixel_outline(images[v], class, b)?;
                    circle[v] = outline_circle(&outline[v], b);
                }
            }
        }
        let tri = match blobs {
            [Some(b1), Some(b2)] => {
                let ideal = |v: usize, b: &Blob| {
                    cameras[v]
                        .intrinsics
                        .undistort_pixel(image_centre(b, circle[v]))
                };
                match (ideal(0, &b1), ideal(1, &b2)) {
                    (Some(u1), Some(u2)) => {
                        triangulate_refined(&p[0], &p[1], u1, u2, settings.refine_iterations)
                            .map(|x| (u1, u2, x))
                    }
                    _ => None,
                }
            }
            _ => None,
        };
        found.push((blobs, tri));
        circles.push(circle);
        outlines.push(outline);
    }
    // A robot is occluded in a view when another robot's blob touches its own there and the
    // other is nearer to that camera (it hides part of this one), or when its blob is much
    // smaller than the other view's implies.
    let hidden_in = |j: usize, v: usize| -> bool {
        let (Some(b), Some((_, _, x))) = (found[j].0[v], found[j].1) else {
            return false;
        };
        let depth = cameras[v].to_camera(&x).z;
        let touched = found.iter().enumerate().any(|(k, (bk, tk))| {
            let (Some(o), Some((_, _, xk))) = (bk[v], tk) else {
                return false;
            };
            k != j
                && cameras[v].to_camera(xk).z < depth
                && o.bbox[0] <= b.bbox[1] + 2
                && b.bbox[0] <= o.bbox[1] + 2
                && o.bbox[2] <= b.bbox[3] + 2
                && b.bbox[2] <= o.bbox[3] + 2
        });
        // Blob area over (f/Z)²: the same for the same sphere in either view.
        let sphere_area = |w: usize, blob: &Blob| {
            blob.area_px as f64 / (cameras[w].intrinsics.fx / cameras[w].to_camera(&x).z).powi(2)
        };
        let small = found[j].0[1 - v].is_some_and(|o| {
            sphere_area(v, &b) < settings.occlusion_ratio * sphere_area(1 - v, &o)
        });
        touched || small
    };
    let mut out = Vec::with_capacity(classes.len());
    for (j, (blobs, tri)) in found.iter().enumerate() {
        let Some((u1, u2, x)) = *tri else {
            out.push(
                hidden_behind(cameras, &found, &circles[j], j, predicted).unwrap_or(StereoFix {
                    pos_m: None,
                    reproj_px: f64::NAN,
                    blobs: *blobs,
                    occluded: false,
                    unmeasured_along: None,
                }),
            );
            continue;
        };
        let hidden = [hidden_in(j, 0), hidden_in(j, 1)];
        let fix = if hidden == [false, false] {
            StereoFix {
                pos_m: Some(x),
                reproj_px: reprojection_rms_px(&p[0], &p[1], u1, u2, &x),
                blobs: *blobs,
                occluded: false,
                unmeasured_along: None,
            }
        } else if let Some((v1, v2, xf)) = refit_hidden(
            cameras,
            &p,
            images,
            &classes[j],
            blobs,
            &circles[j],
            &outlines[j],
            hidden,
            &x,
            settings,
        )? {
            StereoFix {
                pos_m: Some(xf),
                reproj_px: reprojection_rms_px(&p[0], &p[1], v1, v2, &xf),
                blobs: *blobs,
                occluded: true,
                unmeasured_along: None,
            }
        } else if hidden == [true, true] {
            StereoFix {
                pos_m: Some(x),
                reproj_px: f64::NAN,
                blobs: *blobs,
                occluded: true,
                unmeasured_along: None,
            }
        } else {
            // The full view's ray is exact; the depth along it from the prediction when it is
            // near (within 1 mm of the plain estimate), else from the plain estimate.
            let full = usize::from(hidden[0]);
            let b = blobs[full].unwrap_or_else(|| unreachable!("triangulated"));
            let near = predicted
                .and_then(|pr| pr.get(j))
                .filter(|pr| (*pr - x).norm() < 1e-3)
                .copied();
            let pos = on_ray(
                &cameras[full],
                image_centre(&b, circles[j][full]),
                &near.unwrap_or(x),
            );
            StereoFix {
                pos_m: pos.map(|p| p.0).or(Some(x)),
                reproj_px: f64::NAN,
                blobs: *blobs,
                occluded: true,
                unmeasured_along: near.and(pos).map(|p| p.1),
            }
        };
        out.push(fix);
    }
    Ok(out)
}

/// Robot `j`, whose blob is missing in one view only: hidden there when its predicted image
/// position falls on (within 3 px of) the blob of a robot nearer to that camera; then the
/// other view's ray at the prediction's depth.
fn hidden_behind(
    cameras: &[Camera; 2],
    found: &[([Option<Blob>; 2], Option<Triangulated>)],
    circles: &[Option<Circle>; 2],
    j: usize,
    predicted: Option<&[Vector3<f64>]>,
) -> Option<StereoFix> {
    let blobs = found[j].0;
    let pred = *predicted?.get(j)?;
    let (seen, missing) = match blobs {
        [Some(_), None] => (0, 1),
        [None, Some(_)] => (1, 0),
        _ => return None,
    };
    let cam = &cameras[missing];
    let at = cam.project(&pred)?;
    let depth = cam.to_camera(&pred).z;
    let behind = found.iter().enumerate().any(|(k, (bk, tk))| {
        let (Some(o), Some((_, _, xk))) = (bk[missing], tk) else {
            return false;
        };
        k != j
            && cam.to_camera(xk).z < depth
            && at[0] >= o.bbox[0] as f64 - 3.0
            && at[0] <= o.bbox[1] as f64 + 3.0
            && at[1] >= o.bbox[2] as f64 - 3.0
            && at[1] <= o.bbox[3] as f64 + 3.0
    });
    if !behind {
        return None;
    }
    let (pos, along) = on_ray(
        &cameras[seen],
        image_centre(&blobs[seen]?, circles[seen]),
        &pred,
    )?;
    Some(StereoFix {
        pos_m: Some(pos),
        reproj_px: f64::NAN,
        blobs,
        occluded: true,
        unmeasured_along: Some(along),
    })
}

/// A view's image centre of a robot: its edge circle's centre where there is one, else its
/// blob's centroid.
fn image_centre(blob: &Blob, circle: Option<Circle>) -> [f64; 2] {
    circle.map_or([blob.x_px, blob.y_px], |c| c.0)
}

/// The point of `cam`'s ray through pixel `at` at `anchor`'s depth along it, and the ray's
/// unit direction.
fn on_ray(
    cam: &Camera,
    at: [f64; 2],
    anchor: &Vector3<f64>,
) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let d = cam.ray(at)?;
    let o = cam.centre();
    Some((o + d * (anchor - o).dot(&d), d))
}

/// Smallest number of outline points a circle is fitted to.
const MIN_OUTLINE_POINTS: usize = 12;

/// A circle in an image: centre (x, y) and radius, px.
pub type Circle = ([f64; 2], f64);

/// The circle fitted ([`fit_circle`], radius free) to `blob`'s sub-pixel outline
/// ([`subpixel_outline`]), started at its centroid: the sphere's image centre without the
/// threshold's pull towards the light. `None` when the fit fails, or lands more than a pixel
/// from the centroid or with a radius more than a pixel from the blob's area-equivalent one
/// (a blob not round there: partly hidden, or against the other robot).
pub fn edge_circle(
    image: &CameraImage,
    class: &ColourClass,
    blob: &Blob,
) -> Result<Option<Circle>, VisionError> {
    Ok(outline_circle(&subpixel_outline(image, class, blob)?, blob))
}

/// [`edge_circle`] of the outline `pts` already measured.
fn outline_circle(pts: &[[f64; 2]], blob: &Blob) -> Option<Circle> {
    let start = [blob.x_px, blob.y_px];
    let r_area = (blob.area_px as f64 / std::f64::consts::PI).sqrt();
    fit_circle(pts, start, None).filter(|(c, r)| {
        let shift = ((c[0] - start[0]).powi(2) + (c[1] - start[1]).powi(2)).sqrt();
        shift < 1.0 && (r - r_area).abs() < 1.0
    })
}

/// Re-measure an occluded robot: in each hidden view the circle fitted to its outline against
/// the background ([`fit_circle`]), radius from the full view's scaled by the two views' f/Z
/// (free when both are hidden), started at the plain estimate `x`'s projection; the full view
/// keeps its centre; then the two views triangulated. The outline and the full view's radius
/// are the sub-pixel ones (`outlines`, `circles`) where the full view has its edge
/// circle and the fit succeeds, else the threshold's outline ([`outline_on_background`]) and
/// the full blob's area-equivalent radius. `None` when a fit fails (too few points, a
/// singular or poor fit, or a centre further than the radius from the start).
#[allow(clippy::too_many_arguments)]
fn refit_hidden(
    cameras: &[Camera; 2],
    p: &[nalgebra::Matrix3x4<f64>; 2],
    images: [&CameraImage; 2],
    class: &ColourClass,
    blobs: &[Option<Blob>; 2],
    circles: &[Option<Circle>; 2],
    outlines: &[Vec<[f64; 2]>; 2],
    hidden: [bool; 2],
    x: &Vector3<f64>,
    settings: &StereoSettings,
) -> Result<Option<Triangulated>, VisionError> {
    let mut centre = [[0.0; 2]; 2];
    for v in 0..2 {
        let Some(b) = blobs[v] else { return Ok(None) };
        if !hidden[v] {
            centre[v] = image_centre(&b, circles[v]);
            continue;
        }
        let scale = |w: usize| cameras[w].intrinsics.fx / cameras[w].to_camera(x).z;
        let full = (!hidden[1 - v]).then_some(blobs[1 - v]).flatten();
        let Some(start) = cameras[v].project(x) else {
            return Ok(None);
        };
        // The sub-pixel outline with the full view's edge radius, where there is one.
        let sub = match (full, circles[1 - v]) {
            (Some(_), Some((_, r))) if settings.subpixel_edges => {
                fit_circle(&outlines[v], start, Some(r * scale(v) / scale(1 - v)))
            }
            _ => None,
        };
        let fit = match sub {
            Some(fit) => Some(fit),
            None => {
                // The blob's area-equivalent radius: its threshold shrinks the silhouette as
                // it does the outline's.
                let radius = full.map(|o| {
                    let r = (o.area_px as f64 / std::f64::consts::PI).sqrt();
                    r * scale(v) / scale(1 - v)
                });
                let pts = outline_on_background(images[v], class, &b)?;
                fit_circle(&pts, start, radius)
            }
        };
        let Some((c, r)) = fit else {
            return Ok(None);
        };
        let shift = ((c[0] - start[0]).powi(2) + (c[1] - start[1]).powi(2)).sqrt();
        if shift > r {
            return Ok(None);
        }
        centre[v] = c;
    }
    let ideal = |v: usize| cameras[v].intrinsics.undistort_pixel(centre[v]);
    let (Some(u1), Some(u2)) = (ideal(0), ideal(1)) else {
        return Ok(None);
    };
    Ok(
        triangulate_refined(&p[0], &p[1], u1, u2, settings.refine_iterations)
            .map(|xf| (u1, u2, xf)),
    )
}

/// The circle through `pts` (px) in least squares of the geometric distance, Σ(|p − c| − ρ)²,
/// by Gauss–Newton from centre `start`: the centre alone when `radius` is given, else centre
/// and radius. Points further from the fitted circle than max(0.75 px, 3 × 1.4826 × the
/// median absolute residual) are dropped and the fit repeated (at most four rounds): the
/// outline of a partly hidden sphere keeps a few crack points where the two silhouettes and
/// the background meet. Returns (centre, radius); `None` with fewer than
/// `MIN_OUTLINE_POINTS` (12) points left, a singular step, or an RMS residual above 0.75 px.
pub fn fit_circle(
    pts: &[[f64; 2]],
    start: [f64; 2],
    radius: Option<f64>,
) -> Option<([f64; 2], f64)> {
    let dist = |c: [f64; 2], q: &[f64; 2]| ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)).sqrt();
    let mut keep: Vec<[f64; 2]> = pts.to_vec();
    let mut c = start;
    let mut rho = 0.0;
    for _ in 0..4 {
        if keep.len() < MIN_OUTLINE_POINTS {
            return None;
        }
        rho = radius
            .unwrap_or_else(|| keep.iter().map(|q| dist(c, q)).sum::<f64>() / keep.len() as f64);
        for _ in 0..20 {
            // Normal equations of the residuals |q − c| − ρ in (cx, cy[, ρ]).
            let mut a = nalgebra::Matrix3::<f64>::zeros();
            let mut g = Vector3::<f64>::zeros();
            for q in &keep {
                let d = dist(c, q).max(1e-9);
                let jac = Vector3::new(-(q[0] - c[0]) / d, -(q[1] - c[1]) / d, -1.0);
                a += jac * jac.transpose();
                g += jac * (d - rho);
            }
            let step = if radius.is_some() {
                let a2 = a.fixed_view::<2, 2>(0, 0).into_owned();
                let g2 = g.fixed_rows::<2>(0).into_owned();
                let s = a2.try_inverse()? * g2;
                Vector3::new(s[0], s[1], 0.0)
            } else {
                a.try_inverse()? * g
            };
            c = [c[0] - step[0], c[1] - step[1]];
            rho -= step[2];
            if step.norm() < 1e-6 || step.norm().is_nan() {
                break;
            }
        }
        let mut res: Vec<f64> = keep.iter().map(|q| (dist(c, q) - rho).abs()).collect();
        res.sort_by(f64::total_cmp);
        let limit = (3.0 * 1.4826 * res[res.len() / 2]).max(0.75);
        let before = keep.len();
        keep.retain(|q| (dist(c, q) - rho).abs() <= limit);
        if keep.len() == before {
            break;
        }
    }
    let rms = (keep.iter().map(|q| (dist(c, q) - rho).powi(2)).sum::<f64>()
        / keep.len().max(1) as f64)
        .sqrt();
    (keep.len() >= MIN_OUTLINE_POINTS && rms.is_finite() && rms < 0.75 && rho > 0.0)
        .then_some((c, rho))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(c: [f64; 2], r: f64, from_deg: f64, to_deg: f64, n: usize) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| {
                let a = (from_deg + (to_deg - from_deg) * i as f64 / (n - 1) as f64).to_radians();
                // A deterministic ±0.2 px wobble, as pixel cracks have.
                let w = 0.2 * (7.0 * a).sin();
                [c[0] + (r + w) * a.cos(), c[1] + (r + w) * a.sin()]
            })
            .collect()
    }

    /// A Lambertian sphere of radius `r` px centred at `c`, lit from `light` (image x right,
    /// y down, z towards the camera) with a quarter ambient, dye `dye` at full light, on a
    /// grey `bg`; each pixel the mean of 8×8 samples (the silhouette's coverage exact to
    /// 1/64), plus a deterministic ±`noise` DN pattern.
    fn shaded_sphere(c: [f64; 2], r: f64, light: [f64; 3], noise: f64) -> CameraImage {
        let (w, h, bg, dye) = (80usize, 80usize, 200.0, [230.0, 60.0, 35.0]);
        let ln = (light[0] * light[0] + light[1] * light[1] + light[2] * light[2]).sqrt();
        let l = light.map(|x| x / ln);
        let mut px = Vec::with_capacity(3 * w * h);
        for row in 0..h {
            for col in 0..w {
                let mut acc = [0.0; 3];
                for sy in 0..8 {
                    for sx in 0..8 {
                        let x = (col as f64 + (sx as f64 + 0.5) / 8.0 - 0.5 - c[0]) / r;
                        let y = (row as f64 + (sy as f64 + 0.5) / 8.0 - 0.5 - c[1]) / r;
                        let rho2 = x * x + y * y;
                        for ch in 0..3 {
                            acc[ch] += if rho2 < 1.0 {
                                let n_dot_l = x * l[0] + y * l[1] + (1.0 - rho2).sqrt() * l[2];
                                dye[ch] * (0.25 + 0.75 * n_dot_l.max(0.0))
                            } else {
                                bg
                            } / 64.0;
                        }
                    }
                }
                let wobble = noise * ((row * 7 + col * 13) as f64).sin();
                px.extend(acc.map(|v| (v + wobble).round().clamp(0.0, 255.0) as u8));
            }
        }
        CameraImage {
            width: w,
            height: h,
            pixels: magservo_core::Pixels::Rgb8(px),
        }
    }

    #[test]
    fn the_edge_circle_removes_the_thresholds_pull_towards_the_light() {
        let class = ColourClass::new(
            crate::colour::HsvRange::new([340.0, 35.0], [0.45, 1.0], [0.08, 1.0]).unwrap(),
        );
        // Lit from the upper right and in front; radii of the two robots' spheres in 002's
        // views (9 and 13 px), at sub-pixel offsets.
        for (c, r) in [([40.3, 37.6], 13.0), ([38.75, 41.2], 9.0)] {
            for noise in [0.0, 2.0] {
                let img = shaded_sphere(c, r, [1.0, -1.0, 1.2], noise);
                let b = largest_blob(&img, &class, None, 20).unwrap().unwrap();
                let off = |p: [f64; 2]| [p[0] - c[0], p[1] - c[1]];
                let centroid = off([b.x_px, b.y_px]);
                // The thresholded blob reaches further out on the lit side: its centroid lies
                // a tenth of a pixel or more towards the light (up and to the right).
                let towards = (centroid[0] - centroid[1]) / 2f64.sqrt();
                assert!(towards > 0.08, "{centroid:?}");
                let (e, re) = edge_circle(&img, &class, &b).unwrap().unwrap();
                let e = off(e);
                // Coverage to 1/64, the pattern and the shading's change over the last pixel
                // leave under 0.01 px (measured 0.008 at most); the threshold's pull is ten
                // times that.
                assert!(e[0].abs() < 0.015 && e[1].abs() < 0.015, "r {r}: {e:?}");
                assert!((re - r).abs() < 0.1, "radius {re} for {r}");
            }
        }
    }

    #[test]
    fn a_circle_is_fitted_to_a_partial_arc_with_outliers_dropped() {
        let c = [100.3, 57.8];
        let mut pts = arc(c, 12.9, -120.0, 150.0, 80);
        // Seven cracks where the silhouettes meet, 5–7 px inside.
        pts.extend((0..7).map(|i| [c[0] + 6.0 + 0.3 * i as f64, c[1] - 1.0 + 0.4 * i as f64]));
        let start = [c[0] + 2.5, c[1] - 2.0];
        let (free, r) = fit_circle(&pts, start, None).unwrap();
        assert!(
            (free[0] - c[0]).abs() < 0.05 && (free[1] - c[1]).abs() < 0.05,
            "{free:?}"
        );
        assert!((r - 12.9).abs() < 0.05, "{r}");
        let (fixed, r) = fit_circle(&pts, start, Some(12.9)).unwrap();
        assert!(
            (fixed[0] - c[0]).abs() < 0.05 && (fixed[1] - c[1]).abs() < 0.05,
            "{fixed:?}"
        );
        assert_eq!(r, 12.9);
        // Too few points, or points on no circle, give no fit.
        assert!(fit_circle(&pts[..MIN_OUTLINE_POINTS - 1], start, None).is_none());
        let scatter: Vec<[f64; 2]> = (0..40)
            .map(|i| [(i * 37 % 23) as f64, (i * 53 % 29) as f64])
            .collect();
        assert!(fit_circle(&scatter, [10.0, 10.0], Some(5.0)).is_none());
    }
}
