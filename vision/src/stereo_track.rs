//! Stereo colour tracking of the multi-coil rig's robots (002 III.A, Fig. 5): in each view the
//! largest blob of each robot's HSV range ([`crate::colour`]), its centroid undistorted
//! through the camera's lens model, and the two views triangulated (DLT refined by
//! Gauss–Newton on the reprojection error, [`crate::stereo`]).
//!
//! A robot whose blob is missing in a view is lost in that frame (no position is reported).
//! It is flagged occluded in a view when another robot's blob touches its own there and that
//! robot is nearer to the camera, or when its blob is much smaller (below `occlusion_ratio`)
//! than the other view's implies at that view's distance: its centroid there is the visible
//! part's, not the sphere's. Its position is then the full view's ray, at the depth along it
//! of the prediction (`predicted`, when given and within 1 mm of the plain estimate) or of
//! the plain estimate: the two coordinates that view sees are exact, the depth is the
//! prediction's or the clipped blob's.

use magservo_core::camera::Camera;
use magservo_core::CameraImage;
use nalgebra::Vector3;

use crate::colour::{largest_blob, largest_blob_coarse, Blob, ColourClass, PixelRect};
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
}

impl Default for StereoSettings {
    fn default() -> Self {
        Self {
            min_area_px: 20,
            occlusion_ratio: 0.7,
            refine_iterations: 5,
            coarse_step: 4,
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
    for (j, class) in classes.iter().enumerate() {
        let mut blobs = [None; 2];
        for v in 0..2 {
            let roi = rois.and_then(|r| r.get(j)).and_then(|r| r[v]);
            blobs[v] = match roi {
                Some(_) => largest_blob(images[v], class, roi, settings.min_area_px)?,
                None => largest_blob_coarse(
                    images[v],
                    class,
                    settings.coarse_step,
                    settings.min_area_px,
                )?,
            };
        }
        let tri = match blobs {
            [Some(b1), Some(b2)] => {
                let ideal =
                    |v: usize, b: &Blob| cameras[v].intrinsics.undistort_pixel([b.x_px, b.y_px]);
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
            out.push(StereoFix {
                pos_m: None,
                reproj_px: f64::NAN,
                blobs: *blobs,
                occluded: false,
            });
            continue;
        };
        let hidden = [hidden_in(j, 0), hidden_in(j, 1)];
        let fix = match hidden {
            [false, false] => StereoFix {
                pos_m: Some(x),
                reproj_px: reprojection_rms_px(&p[0], &p[1], u1, u2, &x),
                blobs: *blobs,
                occluded: false,
            },
            [true, true] => StereoFix {
                pos_m: Some(x),
                reproj_px: f64::NAN,
                blobs: *blobs,
                occluded: true,
            },
            [h0, _] => {
                // The full view's ray is exact; the depth along it from the prediction when
                // it is near (within 1 mm of the plain estimate), else from the plain estimate.
                let full = usize::from(h0);
                let b = blobs[full].unwrap_or_else(|| unreachable!("triangulated"));
                let pos = cameras[full].ray([b.x_px, b.y_px]).map(|d| {
                    let o = cameras[full].centre();
                    let anchor = predicted
                        .and_then(|pr| pr.get(j))
                        .filter(|pr| (*pr - x).norm() < 1e-3)
                        .copied()
                        .unwrap_or(x);
                    o + d * (anchor - o).dot(&d)
                });
                StereoFix {
                    pos_m: pos.or(Some(x)),
                    reproj_px: f64::NAN,
                    blobs: *blobs,
                    occluded: true,
                }
            }
        };
        out.push(fix);
    }
    Ok(out)
}
