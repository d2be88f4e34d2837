//! The multi-coil rig's stereo colour cameras (002 III.A): two 2048×2048 RGB cameras with
//! zoom optics on the two open sides of the workspace, camera 1 on +x looking along −x and
//! camera 2 on +y looking along −y, both with image rows pointing down (−z), ~27 µm of the
//! workspace per pixel (002's field of view), OpenCV's lens model with mild distortion.
//!
//! Rendering (per pixel, by ray casting through the lens model): the dyed spheres with
//! perspective silhouettes, Lambertian shading under a light from above and in front, a
//! Blinn–Phong specular highlight, occlusion of one by the other (the nearest hit wins), the
//! glass cube's 12 edges as thin dark lines, a bright back-lit background with vignetting
//! (1 − 0.3 ρ², ρ the distance from the image centre over the half-diagonal), and Gaussian
//! noise per channel. Silhouette and edge pixels are supersampled 4×4.

use magservo_core::camera::{Camera, Intrinsics};
use magservo_core::{CameraImage, Pixels};
use nalgebra::{Matrix3, Vector3};

use crate::SimError;

/// One sphere in the images: centre (m, rig frame), radius (m) and dye colour (linear RGB,
/// 0–1 albedo).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DyedSphere {
    /// Centre, m.
    pub centre_m: Vector3<f64>,
    /// Radius, m.
    pub radius_m: f64,
    /// Albedo per channel, 0–1.
    pub albedo: [f64; 3],
}

/// Dye of robot 1 (red-orange, hue ≈ 10°) and robot 2 (blue, hue ≈ 215°).
pub const DYES: [[f64; 3]; 2] = [[0.85, 0.22, 0.12], [0.12, 0.38, 0.85]];

/// How the scene is lit and the sensor behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Look {
    /// Direction towards the light, rig frame (normalised on use).
    pub light_dir: Vector3<f64>,
    /// Ambient share of the light, 0–1.
    pub ambient: f64,
    /// Specular strength (0–1) and Blinn–Phong exponent.
    pub specular: (f64, f64),
    /// Background level at the image centre, DN.
    pub background_dn: f64,
    /// Sphere brightness at full albedo and full light, DN.
    pub object_dn: f64,
    /// Vignetting: the background falls by this share at the image corners.
    pub vignetting: f64,
    /// Noise per channel, DN rms.
    pub noise_dn: f64,
    /// Half side of the glass cube, m (0: no cube).
    pub cube_half_m: f64,
    /// Width of the cube's edge lines, m.
    pub edge_width_m: f64,
}

impl Default for Look {
    fn default() -> Self {
        Self {
            light_dir: Vector3::new(1.0, 1.0, 1.5),
            ambient: 0.25,
            specular: (0.5, 40.0),
            background_dn: 215.0,
            object_dn: 255.0,
            vignetting: 0.3,
            noise_dn: 2.0,
            cube_half_m: 11e-3,
            edge_width_m: 60e-6,
        }
    }
}

/// The twin's two cameras: distance from the centre `distance_m`, `m_per_px` of the
/// workspace per pixel at the centre.
pub fn stereo_pair(distance_m: f64, m_per_px: f64) -> Result<[Camera; 2], SimError> {
    if !(distance_m.is_finite() && distance_m > 0.05 && m_per_px.is_finite() && m_per_px > 0.0) {
        return Err(SimError::BadParameter {
            name: "camera distance / scale",
            value: distance_m,
            why: "the distance must exceed 50 mm and the scale be > 0",
        });
    }
    let f = distance_m / m_per_px;
    let lens = |dcx: f64, dcy: f64, k1: f64| Intrinsics {
        fx: f,
        fy: f * 1.0005,
        cx: 1023.5 + dcx,
        cy: 1023.5 + dcy,
        k1,
        k2: 0.4,
        p1: 2e-4,
        p2: -1.5e-4,
        k3: 0.0,
        width: 2048,
        height: 2048,
    };
    let t = Vector3::new(0.0, 0.0, distance_m);
    Ok([
        Camera {
            intrinsics: lens(6.2, -4.8, -0.35),
            r: Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0),
            t,
        },
        Camera {
            intrinsics: lens(-3.9, 5.1, -0.28),
            r: Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0),
            t,
        },
    ])
}

/// The default pair: 300 mm away, 27 µm per pixel (002 III.A's field of view).
pub fn batmag_cameras() -> [Camera; 2] {
    match stereo_pair(0.3, 27e-6) {
        Ok(c) => c,
        // The constants above pass the check.
        Err(e) => unreachable!("{e}"),
    }
}

/// What one ray sees.
enum Sample {
    /// A sphere, DN per channel.
    Object([f64; 3]),
    /// The background, as a share of its level (the cube's edges darken it).
    Background(f64),
}

/// Distance along the ray `o + s d` (|d| = 1) to the first hit of the sphere, if any.
fn hit(o: &Vector3<f64>, d: &Vector3<f64>, s: &DyedSphere) -> Option<f64> {
    let oc = o - s.centre_m;
    let b = oc.dot(d);
    let c = oc.norm_squared() - s.radius_m * s.radius_m;
    let disc = b * b - c;
    (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|&t| t > 0.0)
}

/// Distance between the ray `o + s d` (s > 0) and the segment a–b.
fn ray_segment_distance(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
) -> f64 {
    let u = b - a;
    let w = o - a;
    let (aa, bb, cc, dd, ee) = (d.dot(d), d.dot(&u), u.dot(&u), d.dot(&w), u.dot(&w));
    let den = aa * cc - bb * bb;
    let (mut s, mut t) = if den.abs() < 1e-300 {
        (0.0, ee / cc)
    } else {
        ((bb * ee - cc * dd) / den, (aa * ee - bb * dd) / den)
    };
    t = t.clamp(0.0, 1.0);
    s = s.max(0.0);
    ((o + d * s) - (a + u * t)).norm()
}

fn cube_edges(h: f64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let mut e = Vec::new();
    for axis in 0..3 {
        for (sa, sb) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
            let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut a = Vector3::zeros();
            a[i] = sa * h;
            a[j] = sb * h;
            let mut b = a;
            a[axis] = -h;
            b[axis] = h;
            e.push((a, b));
        }
    }
    e
}

/// Render one camera's RGB-8 image of `spheres` under `look`, noise from `rng`.
pub fn render(
    cam: &Camera,
    spheres: &[DyedSphere],
    look: &Look,
    rng: &mut impl rand::Rng,
) -> CameraImage {
    let k = &cam.intrinsics;
    let (w, h) = (k.width, k.height);
    let o = cam.centre();
    let l = look.light_dir.normalize();
    let edges = if look.cube_half_m > 0.0 {
        cube_edges(look.cube_half_m)
    } else {
        Vec::new()
    };
    // Each sphere's pixel box (its silhouette ± 3 px); edges are traced only near their
    // projected lines.
    let boxes: Vec<[f64; 4]> = spheres
        .iter()
        .map(|s| {
            let c = cam.to_camera(&s.centre_m);
            let r_px = k.fx.max(k.fy) * s.radius_m / (c.z - s.radius_m).max(1e-9) + 3.0;
            let p = cam.project(&s.centre_m).unwrap_or([f64::NAN; 2]);
            [p[0] - r_px, p[0] + r_px, p[1] - r_px, p[1] + r_px]
        })
        .collect();
    let edge_lines: Vec<([f64; 2], [f64; 2])> = edges
        .iter()
        .filter_map(|(a, b)| Some((cam.project(a)?, cam.project(b)?)))
        .collect();
    // The edge lines' width in pixels at the camera's distance, plus a margin for the lens's
    // bending of the straight projected lines.
    let edge_px = k.fx * look.edge_width_m / o.norm() + 4.0;
    let half_diag2 = (w as f64 / 2.0).powi(2) + (h as f64 / 2.0).powi(2);
    let shade = |dir: &Vector3<f64>| -> Sample {
        // Nearest sphere hit along the ray, else the background (edges darken it).
        let mut best: Option<(f64, &DyedSphere)> = None;
        for s in spheres {
            if let Some(t) = hit(&o, dir, s) {
                if best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, s));
                }
            }
        }
        if let Some((t, s)) = best {
            let p = o + dir * t;
            let n = (p - s.centre_m) / s.radius_m;
            let diffuse = look.ambient + (1.0 - look.ambient) * n.dot(&l).max(0.0);
            let half = (l - dir).normalize();
            let spec = look.specular.0 * n.dot(&half).max(0.0).powf(look.specular.1);
            return Sample::Object(s.albedo.map(|a| look.object_dn * (a * diffuse + spec)));
        }
        let on_edge = edges
            .iter()
            .any(|(a, b)| ray_segment_distance(&o, dir, a, b) < look.edge_width_m / 2.0);
        Sample::Background(if on_edge { 0.35 } else { 1.0 })
    };
    let mut px = vec![0u8; 3 * w * h];
    for row in 0..h {
        for col in 0..w {
            let (u, vv) = (col as f64, row as f64);
            let near_sphere = boxes
                .iter()
                .any(|b| u >= b[0] && u <= b[1] && vv >= b[2] && vv <= b[3]);
            let near_edge = edge_lines.iter().any(|(a, b)| {
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let len2 = dx * dx + dy * dy;
                let s = (((u - a[0]) * dx + (vv - a[1]) * dy) / len2.max(1e-12)).clamp(0.0, 1.0);
                let (ex, ey) = (a[0] + s * dx - u, a[1] + s * dy - vv);
                ex * ex + ey * ey < edge_px * edge_px
            });
            let rho2 = ((u - w as f64 / 2.0).powi(2) + (vv - h as f64 / 2.0).powi(2)) / half_diag2;
            let bg = look.background_dn * (1.0 - look.vignetting * rho2);
            let mut acc = [0.0; 3];
            if near_sphere || near_edge {
                let n = 4;
                let m = (n * n) as f64;
                for sy in 0..n {
                    for sx in 0..n {
                        let sub = [
                            u + (sx as f64 + 0.5) / n as f64 - 0.5,
                            vv + (sy as f64 + 0.5) / n as f64 - 0.5,
                        ];
                        let c = match cam.ray(sub).map(|d| shade(&d)) {
                            Some(Sample::Object(c)) => c,
                            Some(Sample::Background(level)) => [level * bg; 3],
                            None => [bg; 3],
                        };
                        for ch in 0..3 {
                            acc[ch] += c[ch] / m;
                        }
                    }
                }
            } else {
                acc = [bg; 3];
            }
            let i = 3 * (row * w + col);
            for ch in 0..3 {
                let noisy =
                    acc[ch] + look.noise_dn * rng.sample::<f64, _>(rand_distr::StandardNormal);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_cameras_look_at_the_centre_along_minus_x_and_minus_y() {
        let [c1, c2] = batmag_cameras();
        assert!((c1.centre() - Vector3::new(0.3, 0.0, 0.0)).norm() < 1e-15);
        assert!((c2.centre() - Vector3::new(0.0, 0.3, 0.0)).norm() < 1e-15);
        for c in [&c1, &c2] {
            let p = c.project(&Vector3::zeros()).unwrap();
            assert!((p[0] - c.intrinsics.cx).abs() < 1e-9 && (p[1] - c.intrinsics.cy).abs() < 1e-9);
            // Up in the rig is up in the image; 27 µm per pixel at the centre.
            let up = c.project(&Vector3::new(0.0, 0.0, 27e-5)).unwrap();
            assert!((p[1] - up[1] - 10.0).abs() < 0.01, "{up:?}");
        }
        // Camera 1 sees +y to the right; camera 2 sees +x to the left.
        assert!(c1.project(&Vector3::new(0.0, 1e-3, 0.0)).unwrap()[0] > c1.intrinsics.cx);
        assert!(c2.project(&Vector3::new(1e-3, 0.0, 0.0)).unwrap()[0] < c2.intrinsics.cx);
    }

    #[test]
    fn a_rendered_sphere_is_its_dye_on_the_background_at_its_projection() {
        let [c1, _] = batmag_cameras();
        let s = DyedSphere {
            centre_m: Vector3::new(0.0, 2e-3, -1e-3),
            radius_m: 350e-6,
            albedo: DYES[0],
        };
        let mut small = c1;
        // A 256×256 crop around the sphere keeps the test fast: shift the principal point.
        let p = c1.project(&s.centre_m).unwrap();
        small.intrinsics.cx -= p[0].floor() - 128.0;
        small.intrinsics.cy -= p[1].floor() - 128.0;
        small.intrinsics.width = 256;
        small.intrinsics.height = 256;
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        let img = render(&small, &[s], &Look::default(), &mut rng);
        let q = small.project(&s.centre_m).unwrap();
        let at = |x: f64, y: f64| img.rgb(y.round() as usize, x.round() as usize).unwrap();
        // Lit side (the light comes from +x+y+z: towards the camera, to the right, up).
        let lit = at(q[0] + 4.0, q[1] - 4.0);
        assert!(lit[0] > 120 && lit[0] > 2 * lit[2], "{lit:?}");
        // Background far away, grey.
        let bg = at(q[0] + 60.0, q[1]);
        assert!(
            (bg[0] as i32 - bg[2] as i32).abs() < 12 && bg[0] > 180,
            "{bg:?}"
        );
        // The silhouette's radius: 350 µm at 27 µm/px ≈ 13 px.
        let inside = at(q[0], q[1] + 11.0);
        let outside = at(q[0], q[1] + 15.0);
        assert!(
            inside[0] > 2 * inside[2] / 2 && outside[0] > 180,
            "{inside:?} {outside:?}"
        );
    }
}
