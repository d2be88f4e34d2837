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

/// One camera's view of a scene, prepared for rendering pixel by pixel.
struct View<'a> {
    cam: &'a Camera,
    spheres: &'a [DyedSphere],
    look: &'a Look,
    /// Camera centre, rig frame, m.
    o: Vector3<f64>,
    /// Towards the light, normalised.
    l: Vector3<f64>,
    /// The cube's edges (at most 16).
    edges: Vec<(Vector3<f64>, Vector3<f64>)>,
    /// Each sphere's pixel box (its silhouette ± 3 px), [u0, u1, v0, v1]; pixels are traced in
    /// the disc inscribed in it.
    boxes: Vec<[f64; 4]>,
    /// The cube's edges projected; they are traced only near these lines.
    edge_lines: Vec<([f64; 2], [f64; 2])>,
    /// Half width around the projected edge lines that is traced, px.
    edge_px: f64,
    half_diag2: f64,
}

impl<'a> View<'a> {
    fn new(cam: &'a Camera, spheres: &'a [DyedSphere], look: &'a Look) -> Self {
        let k = &cam.intrinsics;
        let o = cam.centre();
        // The cube's edges that the camera sees whole, and their projections.
        let (edges, edge_lines) = if look.cube_half_m > 0.0 {
            cube_edges(look.cube_half_m)
        } else {
            Vec::new()
        }
        .into_iter()
        .filter_map(|(a, b)| Some(((a, b), (cam.project(&a)?, cam.project(&b)?))))
        .unzip();
        let boxes = spheres.iter().map(|s| sphere_box(cam, s, 3.0)).collect();
        Self {
            cam,
            spheres,
            look,
            o,
            l: look.light_dir.normalize(),
            edges,
            boxes,
            edge_lines,
            // The edge lines' width in pixels at the camera's distance, plus a margin for the
            // lens's bending of the straight projected lines.
            edge_px: k.fx * look.edge_width_m / o.norm() + 4.0,
            half_diag2: (k.width as f64 / 2.0).powi(2) + (k.height as f64 / 2.0).powi(2),
        }
    }

    /// What the ray `dir` sees: the nearest sphere hit, else the background, darkened where
    /// the ray passes one of the cube's edges in `near_edges` (a bit set of `edges`).
    fn shade(&self, dir: &Vector3<f64>, near_edges: u16) -> Sample {
        let (o, l, look) = (&self.o, &self.l, self.look);
        let mut best: Option<(f64, &DyedSphere)> = None;
        for s in self.spheres {
            if let Some(t) = hit(o, dir, s) {
                if best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, s));
                }
            }
        }
        if let Some((t, s)) = best {
            let p = o + dir * t;
            let n = (p - s.centre_m) / s.radius_m;
            let diffuse = look.ambient + (1.0 - look.ambient) * n.dot(l).max(0.0);
            let half = (l - dir).normalize();
            let spec = look.specular.0 * specular_power(n.dot(&half).max(0.0), look.specular.1);
            return Sample::Object(s.albedo.map(|a| look.object_dn * (a * diffuse + spec)));
        }
        let on_edge = self.edges.iter().enumerate().any(|(i, (a, b))| {
            near_edges & (1 << i) != 0
                && ray_segment_distance(o, dir, a, b) < look.edge_width_m / 2.0
        });
        Sample::Background(if on_edge { 0.35 } else { 1.0 })
    }

    /// The whole frame, RGB-8, each channel's noise-free value through `quantise`.
    fn frame(&self, quantise: impl FnMut(f64) -> u8) -> Vec<u8> {
        let (w, h) = (self.cam.intrinsics.width, self.cam.intrinsics.height);
        let mut px = vec![0u8; 3 * w * h];
        self.fill(&mut px, [0, w, 0, h], quantise);
        px
    }

    /// Render the pixels of `window` into the frame buffer `px` (RGB-8, the camera's size),
    /// each channel's noise-free value through `quantise`.
    fn fill(&self, px: &mut [u8], window: Window, mut quantise: impl FnMut(f64) -> u8) {
        let w = self.cam.intrinsics.width;
        let [x0, x1, y0, y1] = window;
        for row in y0..y1 {
            for col in x0..x1 {
                let acc = self.pixel(col, row);
                let i = 3 * (row * w + col);
                for ch in 0..3 {
                    px[i + ch] = quantise(acc[ch]);
                }
            }
        }
    }

    /// The noise-free value of pixel (`col`, `row`) per channel, DN.
    fn pixel(&self, col: usize, row: usize) -> [f64; 3] {
        let k = &self.cam.intrinsics;
        let (u, vv) = (col as f64, row as f64);
        // Within the disc inscribed in the box: the silhouette's bound plus 3 px (the box's
        // corners beyond it see only background, as the samples there would).
        let near_sphere = self.boxes.iter().any(|b| {
            let (cu, cv, half) = (
                (b[0] + b[1]) / 2.0,
                (b[2] + b[3]) / 2.0,
                (b[1] - b[0]) / 2.0,
            );
            (u - cu).powi(2) + (vv - cv).powi(2) <= half * half
        });
        // The cube's edges whose projected line passes within edge_px: only their rays are
        // traced (12 edges: a u16 holds them).
        let near_edges = self
            .edge_lines
            .iter()
            .enumerate()
            .fold(0u16, |set, (i, (a, b))| {
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let len2 = dx * dx + dy * dy;
                let s = (((u - a[0]) * dx + (vv - a[1]) * dy) / len2.max(1e-12)).clamp(0.0, 1.0);
                let (ex, ey) = (a[0] + s * dx - u, a[1] + s * dy - vv);
                if ex * ex + ey * ey < self.edge_px * self.edge_px {
                    set | (1 << i)
                } else {
                    set
                }
            });
        let near_edge = near_edges != 0;
        let rho2 = ((u - k.width as f64 / 2.0).powi(2) + (vv - k.height as f64 / 2.0).powi(2))
            / self.half_diag2;
        let bg = self.look.background_dn * (1.0 - self.look.vignetting * rho2);
        if !(near_sphere || near_edge) {
            return [bg; 3];
        }
        // The lens model is undistorted at the pixel's centre and half a pixel along each
        // axis only; the sub-samples' normalised image points are interpolated linearly
        // between (the lens's curvature over a pixel moves them by ~1e-7 px).
        let und = |du: f64, dv: f64| k.undistort([u + du, vv + dv]);
        let (Some(c0), Some(cu), Some(cv)) = (und(0.0, 0.0), und(0.5, 0.0), und(0.0, 0.5)) else {
            return [bg; 3];
        };
        let rt = self.cam.r.transpose();
        let ray = |du: f64, dv: f64| {
            let x = c0[0] + 2.0 * (du * (cu[0] - c0[0]) + dv * (cv[0] - c0[0]));
            let y = c0[1] + 2.0 * (du * (cu[1] - c0[1]) + dv * (cv[1] - c0[1]));
            (rt * Vector3::new(x, y, 1.0)).normalize()
        };
        let n = 4;
        let m = (n * n) as f64;
        let mut acc = [0.0; 3];
        for sy in 0..n {
            for sx in 0..n {
                let d = ray(
                    (sx as f64 + 0.5) / n as f64 - 0.5,
                    (sy as f64 + 0.5) / n as f64 - 0.5,
                );
                let c = match self.shade(&d, near_edges) {
                    Sample::Object(c) => c,
                    Sample::Background(level) => [level * bg; 3],
                };
                for ch in 0..3 {
                    acc[ch] += c[ch] / m;
                }
            }
        }
        acc
    }
}

/// `x^e` for the Blinn–Phong lobe: by repeated squaring when `e` is a whole number (the
/// default 40; a fifth of `powf`'s cost, equal to it within a few ulps), else `powf`.
fn specular_power(x: f64, e: f64) -> f64 {
    if e.fract() == 0.0 && (0.0..=1024.0).contains(&e) {
        x.powi(e as i32)
    } else {
        x.powf(e)
    }
}

/// The pixel box `[u0, u1, v0, v1]` of `s`'s silhouette in `cam`, widened by `margin_px`
/// (NaN when its centre does not project).
fn sphere_box(cam: &Camera, s: &DyedSphere, margin_px: f64) -> [f64; 4] {
    let k = &cam.intrinsics;
    let c = cam.to_camera(&s.centre_m);
    let r_px = k.fx.max(k.fy) * s.radius_m / (c.z - s.radius_m).max(1e-9) + margin_px;
    let p = cam.project(&s.centre_m).unwrap_or([f64::NAN; 2]);
    [p[0] - r_px, p[0] + r_px, p[1] - r_px, p[1] + r_px]
}

/// A value plus Gaussian noise of `noise_dn`, rounded and clamped to 8 bits.
fn quantise(value: f64, noise_dn: f64, rng: &mut impl rand::Rng) -> u8 {
    let noisy = value + noise_dn * rng.sample::<f64, _>(rand_distr::StandardNormal);
    noisy.round().clamp(0.0, 255.0) as u8
}

/// Render one camera's RGB-8 image of `spheres` under `look`, noise from `rng`.
pub fn render(
    cam: &Camera,
    spheres: &[DyedSphere],
    look: &Look,
    rng: &mut impl rand::Rng,
) -> CameraImage {
    let k = &cam.intrinsics;
    CameraImage {
        width: k.width,
        height: k.height,
        pixels: Pixels::Rgb8(
            View::new(cam, spheres, look).frame(|v| quantise(v, look.noise_dn, rng)),
        ),
    }
}

/// A pixel rectangle `[x0, x1, y0, y1]`: columns `x0..x1`, rows `y0..y1`.
type Window = [usize; 4];

/// The stereo cameras as a servo's frame source: full-size frames in which only windows around
/// the spheres are rendered anew each exposure, so that a 25 Hz servo need not ray-trace two
/// 4-Mpixel frames per tick.
///
/// Each window is the sphere's silhouette box widened by `margin_px`, rendered exactly as
/// [`render`] renders it (shading, occlusion, the cube's edges, vignetting, noise). Outside
/// every window a frame holds the noise-free background (vignetting and the cube's edges,
/// rendered once): the one deviation from [`render`], invisible to a colour tracker, since
/// the 2 DN noise of a grey background never passes a robot's saturation threshold. Frames
/// are shared ([`std::sync::Arc`]); when the previous ones are no longer held, their buffers
/// are reused and only the old windows are restored.
#[derive(Debug, Clone)]
pub struct StereoTwin {
    /// The two cameras, rig frame.
    pub cameras: [Camera; 2],
    /// Lighting and sensor.
    pub look: Look,
    /// Window margin around each silhouette, px.
    pub margin_px: f64,
    background: [Vec<u8>; 2],
    frames: std::sync::Arc<[CameraImage; 2]>,
    windows: [Vec<Window>; 2],
}

impl StereoTwin {
    /// The twin of `cameras` under `look`; renders both backgrounds (a second or so at
    /// 2048²).
    pub fn new(cameras: [Camera; 2], look: Look, margin_px: f64) -> Self {
        let background =
            cameras.map(|c| View::new(&c, &[], &look).frame(|v| v.round().clamp(0.0, 255.0) as u8));
        let frames = std::array::from_fn(|v| CameraImage {
            width: cameras[v].intrinsics.width,
            height: cameras[v].intrinsics.height,
            pixels: Pixels::Rgb8(background[v].clone()),
        });
        Self {
            cameras,
            look,
            margin_px,
            background,
            frames: std::sync::Arc::new(frames),
            windows: [Vec::new(), Vec::new()],
        }
    }

    /// Both cameras' frames of `spheres`, noise from `rng`.
    pub fn expose(
        &mut self,
        spheres: &[DyedSphere],
        rng: &mut impl rand::Rng,
    ) -> std::sync::Arc<[CameraImage; 2]> {
        let frames = std::sync::Arc::make_mut(&mut self.frames);
        for (v, frame) in frames.iter_mut().enumerate() {
            let cam = &self.cameras[v];
            let (w, h) = (cam.intrinsics.width, cam.intrinsics.height);
            let Pixels::Rgb8(px) = &mut frame.pixels else {
                unreachable!("the twin's frames are RGB-8")
            };
            for &[x0, x1, y0, y1] in &self.windows[v] {
                for row in y0..y1 {
                    let (a, b) = (3 * (row * w + x0), 3 * (row * w + x1));
                    px[a..b].copy_from_slice(&self.background[v][a..b]);
                }
            }
            let view = View::new(cam, spheres, &self.look);
            let windows: Vec<Window> = spheres
                .iter()
                .filter_map(|s| {
                    let b = sphere_box(cam, s, 3.0 + self.margin_px);
                    if !b.iter().all(|v| v.is_finite()) {
                        return None;
                    }
                    let clip = |lo: f64, hi: f64, n: usize| {
                        let lo = lo.floor().max(0.0);
                        let hi = (hi.ceil() + 1.0).min(n as f64);
                        (hi > lo).then_some((lo as usize, hi as usize))
                    };
                    let (x0, x1) = clip(b[0], b[1], w)?;
                    let (y0, y1) = clip(b[2], b[3], h)?;
                    Some([x0, x1, y0, y1])
                })
                .collect();
            for window in &windows {
                view.fill(px, *window, |v| quantise(v, self.look.noise_dn, rng));
            }
            self.windows[v] = windows;
        }
        self.frames.clone()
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

    #[test]
    fn the_servo_twin_renders_what_render_renders_and_restores_old_windows() {
        let [c1, c2] = batmag_cameras();
        // 256×256 crops around the centre keep the test fast.
        let crop = |c: Camera| {
            let mut s = c;
            s.intrinsics.cx -= 1024.0 - 128.0;
            s.intrinsics.cy -= 1024.0 - 128.0;
            s.intrinsics.width = 256;
            s.intrinsics.height = 256;
            s
        };
        let cams = [crop(c1), crop(c2)];
        // Noise-free, so that every pixel can be compared; the cube is made small enough
        // for its edges to cross the crops.
        let look = Look {
            noise_dn: 0.0,
            cube_half_m: 1.5e-3,
            ..Look::default()
        };
        let mut twin = StereoTwin::new(cams, look, 6.0);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let scene = |a: f64| {
            [
                DyedSphere {
                    centre_m: Vector3::new(0.3e-3 * a, 0.5e-3, -0.2e-3 * a),
                    radius_m: 350e-6,
                    albedo: DYES[0],
                },
                DyedSphere {
                    centre_m: Vector3::new(-0.6e-3, -0.4e-3 * a, 0.3e-3),
                    radius_m: 250e-6,
                    albedo: DYES[1],
                },
            ]
        };
        for a in [1.0, -1.5, 0.5] {
            let spheres = scene(a);
            let frames = twin.expose(&spheres, &mut rng);
            for v in 0..2 {
                let want = render(&cams[v], &spheres, &look, &mut rng);
                assert_eq!(frames[v], want, "view {v} at {a}");
            }
        }
        // With noise, the pixels outside every window stay the noise-free background.
        twin.look.noise_dn = 2.0;
        let spheres = scene(1.0);
        let frames = twin.expose(&spheres, &mut rng);
        let clean = render(&cams[0], &[], &look, &mut rng);
        let (Pixels::Rgb8(a), Pixels::Rgb8(b)) = (&frames[0].pixels, &clean.pixels) else {
            unreachable!()
        };
        let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
        let windows: usize = twin.windows[0]
            .iter()
            .map(|w| 3 * (w[1] - w[0]) * (w[3] - w[2]))
            .sum();
        assert!(differ > 0 && differ <= windows, "{differ} of {windows}");
    }
}
