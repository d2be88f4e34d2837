//! Synthetic off-focus bead images with ground truth: a physical image model of a microsphere
//! under coherent in-line (SLD) illumination, seen through a high-NA objective.
//!
//! **Physics implemented.**
//! 1. *Scattering*: the bead is a homogeneous sphere (radius `a`, complex index `n_p`) in a
//!    medium of index `n_m`, lit by a plane wave travelling along the optical axis towards the
//!    objective. Its scattered far field is the exact Lorenz–Mie solution ([`crate::mie`]):
//!    `E_s = e^{ikr}/(−ikr) (S₂(θ) cos φ θ̂ − S₁(θ) sin φ φ̂)` for x-polarised light.
//! 2. *Propagation to the focal plane*: the scattered wave is written as its angular spectrum
//!    (plane waves `e^{i(k_x x + k_y y + k_z z)}` with amplitude `A = iF/(2πk_z)` from the far
//!    field `F`), which is exact for every propagating component and gives the field in any
//!    plane, in front of the bead or behind it (a virtual plane, which is what the objective
//!    images when the focus lies inside or beyond the bead). `z` is the **defocus**: the
//!    distance from the bead centre to the focal plane along the light's direction, so z > 0
//!    is a bead above the focal plane of an inverted microscope lit from above.
//! 3. *Imaging*: an aplanatic objective (sine condition) passes the plane waves with
//!    `sin θ < NA/n_m` and maps each to a paraxial wave at the camera (M = 40–60 makes the
//!    image-side angles tiny); energy conservation gives the apodisation `√cos θ` on `A`, and
//!    the object-side `θ̂` polarisation becomes the image-side radial one. Integrating over the
//!    azimuth gives, with `u = kρ sin θ`,
//!    `E₀(ρ) = −½ ∫ (S₂+S₁) J₀(u) √cosθ sinθ e^{ikz(cosθ−1)} dθ` and
//!    `E₂(ρ) = ½ ∫ (S₂−S₁) J₂(u) √cosθ sinθ e^{ikz(cosθ−1)} dθ`, the image field being
//!    `(1 + E₀ + E₂ cos 2φ, E₂ sin 2φ)` relative to the unscattered wave.
//! 4. *Illumination*: an SLD is spatially coherent but depolarised and broadband. Averaging
//!    x- and y-polarised light gives the radially symmetric intensity
//!    `I(ρ) = |1 + E₀|² + |E₂|²`; the spectrum is a Gaussian of the given FWHM, sampled at
//!    three Gauss–Hermite wavelengths (one when the bandwidth is zero).
//! 5. *Camera*: each pixel integrates the intensity over its area (2×2 Gauss–Legendre points,
//!    exact for cubics across the pixel); photo-electrons are Poisson (exact below 1000 e⁻,
//!    the normal approximation above, where it is exact to well under 0.1%), plus Gaussian
//!    read noise, gain and 8- to 16-bit quantisation with clipping.
//!
//! **Approximations.** The objective is ideal (no aberrations, no spherical aberration from an
//! index mismatch at the coverslip) and its pupil cut is sharp. There is no coverslip or wall
//! (no reflections, no image of the bead in a surface). Several beads in a frame add their
//! intensity changes `I − 1` (no multiple scattering between beads, and the weak cross term of
//! two beads' scattered fields is left out). The fields are computed on a 0.25 px radial grid
//! and interpolated (cubic) to 0.05 px; each bead is drawn out to [`BeadOptics::render_radius_px`]
//! with a raised-cosine taper over the last 10% (the outermost, high-angle rings are weak).
//! The twin's camera, [`FastCamera`], replaces the four points per pixel by a table of the
//! pixel mean against the distance from the bead centre, which moves its expected image by
//! up to 10⁻³ of the background.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use magservo_core::Frame;
use nalgebra::Complex;
use rand::{Rng, RngCore};
use rand_distr::{Distribution, Poisson, StandardNormal};
use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::mie;
use crate::noise::{guided_index, LaneRng, GUIDED_PER_STEP, GUIDE_BITS, GUIDE_MARK};
use crate::DatasetError;

type C = Complex<f64>;

/// The generator's seeded random number generator (stable across platforms and versions).
pub type ImageRng = Xoshiro256PlusPlus;

/// A seeded image RNG.
pub fn seeded_rng(seed: u64) -> ImageRng {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

/// Optics of the bead image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeadOptics {
    /// Bead radius, m (default 2.25 µm, the probe of 000 IV.C).
    pub radius_m: f64,
    /// Real part of the bead's refractive index (default 1.59, polystyrene matrix).
    pub particle_index: f64,
    /// Imaginary part of the bead's refractive index (absorption; default 0).
    pub particle_absorption: f64,
    /// Centre vacuum wavelength of the illumination, m (default 680 nm, a red SLD).
    pub wavelength_m: f64,
    /// Spectral FWHM of the illumination, m (default 10 nm; 0 for a laser).
    pub bandwidth_m: f64,
    /// Refractive index of the medium (default 1.33, water).
    pub medium_index: f64,
    /// Objective numerical aperture (default 1.2, water immersion 60x).
    pub numerical_aperture: f64,
    /// Objective magnification (default 60, 001 II.B).
    pub magnification: f64,
    /// Camera pixel pitch, m (default 8 µm, 001 II.B).
    pub pixel_pitch_m: f64,
    /// Radius out to which a bead is drawn, px (default 100).
    pub render_radius_px: f64,
}

impl Default for BeadOptics {
    fn default() -> Self {
        Self {
            radius_m: 2.25e-6,
            particle_index: 1.59,
            particle_absorption: 0.0,
            wavelength_m: 680e-9,
            bandwidth_m: 10e-9,
            medium_index: 1.33,
            numerical_aperture: 1.2,
            magnification: 60.0,
            pixel_pitch_m: 8e-6,
            render_radius_px: 100.0,
        }
    }
}

impl BeadOptics {
    /// Size of one pixel at the sample, m.
    pub fn sample_pixel_m(&self) -> f64 {
        self.pixel_pitch_m / self.magnification
    }

    /// Check every parameter; the error names the field.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |what: &str, v: f64| {
            Err(DatasetError::Parameter(format!(
                "optics: {what} = {v} is out of range"
            )))
        };
        let positive = [
            ("radius_m", self.radius_m),
            ("wavelength_m", self.wavelength_m),
            ("medium_index", self.medium_index),
            ("numerical_aperture", self.numerical_aperture),
            ("magnification", self.magnification),
            ("pixel_pitch_m", self.pixel_pitch_m),
            ("render_radius_px", self.render_radius_px),
            ("particle_index", self.particle_index),
        ];
        for (what, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(what, v);
            }
        }
        if !(self.bandwidth_m.is_finite()
            && (0.0..self.wavelength_m / 4.0).contains(&self.bandwidth_m))
        {
            return bad("bandwidth_m", self.bandwidth_m);
        }
        if !(self.particle_absorption.is_finite() && self.particle_absorption >= 0.0) {
            return bad("particle_absorption", self.particle_absorption);
        }
        if self.numerical_aperture >= self.medium_index {
            return Err(DatasetError::Parameter(format!(
                "optics: numerical_aperture {} must be below the medium index {} (the model \
                 collects propagating waves only)",
                self.numerical_aperture, self.medium_index
            )));
        }
        if self.render_radius_px > 2000.0 {
            return bad("render_radius_px", self.render_radius_px);
        }
        Ok(())
    }
}

/// Radial step of the computed fields, px.
const FIELD_STEP_PX: f64 = 0.25;
/// Radial step of the intensity tables, px.
pub const PROFILE_STEP_PX: f64 = 0.05;
/// Gauss–Legendre nodes per panel over the collected angles.
const THETA_NODES: usize = 10;
/// The largest defocus the default model resolves, m: its angular quadrature has at least
/// 2.5 panels of 10 nodes per 2π of phase `kz(1 − cos θ) + kρ sin θ` up to this z.
pub const MAX_DEFOCUS_M: f64 = 30e-6;

#[derive(Debug)]
struct Spectral {
    weight: f64,
    /// k (cos θ_j − 1), rad/m.
    k_cos1: Vec<f64>,
    /// Quadrature-weighted angular factors of E₀ and E₂.
    g0: Vec<C>,
    g2: Vec<C>,
    /// J₀ and J₂ of k ρ_i sin θ_j, row-major [i][j].
    bj0: Vec<f64>,
    bj2: Vec<f64>,
}

/// The precomputed image model of one bead type in one microscope: the intensity profile
/// `I(ρ; z)` relative to the background (see the module docs). Optionally caches profiles
/// on a z grid and interpolates between them (for the twin, which needs a new z every tick).
pub struct BeadModel {
    optics: BeadOptics,
    spectral: Vec<Spectral>,
    n_field: usize,
    n_theta: usize,
    n_profile: usize,
    z_cache_step_m: Option<f64>,
    cache: Mutex<ProfileCache>,
}

/// The model's inputs only: its tables are functions of them, and its profile cache is state
/// (so the text is short and stable: the twin's z-stack recipe is built from it).
impl std::fmt::Debug for BeadModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BeadModel")
            .field("optics", &self.optics)
            .field("n_field", &self.n_field)
            .field("n_theta", &self.n_theta)
            .field("n_profile", &self.n_profile)
            .field("z_cache_step_m", &self.z_cache_step_m)
            .finish_non_exhaustive()
    }
}

const CACHE_LIMIT: usize = 8192;

/// Radial tables by kind and z node.
type ProfileCache = HashMap<(Table, i64), Arc<Vec<f64>>>;

impl BeadModel {
    /// Build the model (about 0.1 s: Mie amplitudes and the Bessel tables of every wavelength).
    pub fn new(optics: &BeadOptics) -> Result<Self, DatasetError> {
        Self::with_max_defocus(optics, MAX_DEFOCUS_M)
    }

    /// A model whose quadrature resolves defocus up to `max_defocus_m` (cost grows with it).
    pub fn with_max_defocus(optics: &BeadOptics, max_defocus_m: f64) -> Result<Self, DatasetError> {
        optics.validate()?;
        let o = *optics;
        let px = o.sample_pixel_m();
        let theta_max = (o.numerical_aperture / o.medium_index).asin();
        let k_max = 2.0 * std::f64::consts::PI * o.medium_index / (o.wavelength_m - o.bandwidth_m);
        let phase = k_max
            * (max_defocus_m.abs() * (1.0 - theta_max.cos())
                + o.render_radius_px * px * theta_max.sin());
        let panels = ((2.5 * phase / (2.0 * std::f64::consts::PI)).ceil() as usize).max(16);
        let nodes: Vec<(f64, f64)> = (0..panels)
            .flat_map(|p| {
                let h = theta_max / panels as f64;
                mie::gauss_legendre(THETA_NODES, p as f64 * h, (p + 1) as f64 * h)
            })
            .collect();
        let n_theta = nodes.len();
        let n_field = (o.render_radius_px / FIELD_STEP_PX).ceil() as usize + 4;
        let n_profile = (o.render_radius_px / PROFILE_STEP_PX).ceil() as usize + 2;
        let wavelengths: Vec<(f64, f64)> = if o.bandwidth_m > 0.0 {
            let sigma = o.bandwidth_m / (8.0 * 2f64.ln()).sqrt();
            let d = 3f64.sqrt() * sigma;
            vec![
                (o.wavelength_m - d, 1.0 / 6.0),
                (o.wavelength_m, 2.0 / 3.0),
                (o.wavelength_m + d, 1.0 / 6.0),
            ]
        } else {
            vec![(o.wavelength_m, 1.0)]
        };
        let m = C::new(o.particle_index, o.particle_absorption) / o.medium_index;
        let spectral = wavelengths
            .iter()
            .map(|&(lambda0, weight)| {
                let k = 2.0 * std::f64::consts::PI * o.medium_index / lambda0;
                let coeffs = mie::coefficients(k * o.radius_m, m);
                let mut k_cos1 = Vec::with_capacity(n_theta);
                let mut g0 = Vec::with_capacity(n_theta);
                let mut g2 = Vec::with_capacity(n_theta);
                for &(theta, w) in &nodes {
                    let (s1, s2) = mie::amplitudes(&coeffs, theta.cos());
                    let f = w * theta.sin() * theta.cos().sqrt();
                    k_cos1.push(k * (theta.cos() - 1.0));
                    g0.push(-(s2 + s1) * (0.5 * f));
                    g2.push((s2 - s1) * (0.5 * f));
                }
                let mut bj0 = Vec::with_capacity(n_field * n_theta);
                let mut bj2 = Vec::with_capacity(n_field * n_theta);
                for i in 0..n_field {
                    let rho = i as f64 * FIELD_STEP_PX * px;
                    for &(theta, _) in &nodes {
                        let u = k * rho * theta.sin();
                        bj0.push(mie::j0(u));
                        bj2.push(mie::j2(u));
                    }
                }
                Spectral {
                    weight,
                    k_cos1,
                    g0,
                    g2,
                    bj0,
                    bj2,
                }
            })
            .collect();
        Ok(Self {
            optics: o,
            spectral,
            n_field,
            n_theta,
            n_profile,
            z_cache_step_m: None,
            cache: Mutex::new(HashMap::new()),
        })
    }

    /// Cache profiles every `step_m` in z and interpolate (cubic) between them; 10 nm keeps
    /// the interpolation error below 10⁻⁵ of the background.
    pub fn with_z_cache(mut self, step_m: f64) -> Self {
        self.z_cache_step_m = (step_m.is_finite() && step_m > 0.0).then_some(step_m);
        self
    }

    /// A process-wide model for `optics` with a 10 nm z cache, built on first use and shared
    /// (digital twins render a new z every tick; tests build many twins of the same rig).
    pub fn shared(optics: &BeadOptics) -> Result<Arc<BeadModel>, DatasetError> {
        static MODELS: Mutex<Vec<Arc<BeadModel>>> = Mutex::new(Vec::new());
        let mut models = MODELS.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(m) = models.iter().find(|m| m.optics == *optics) {
            return Ok(m.clone());
        }
        let m = Arc::new(BeadModel::new(optics)?.with_z_cache(10e-9));
        if models.len() >= 8 {
            models.remove(0);
        }
        models.push(m.clone());
        Ok(m)
    }

    /// The optics this model was built for.
    pub fn optics(&self) -> &BeadOptics {
        &self.optics
    }

    /// The image fields (E₀, E₂) of one wavelength on the field grid.
    fn fields(&self, s: &Spectral, z_m: f64) -> (Vec<C>, Vec<C>) {
        let phase: Vec<C> = s
            .k_cos1
            .iter()
            .map(|&k| C::from_polar(1.0, k * z_m))
            .collect();
        let h0: Vec<C> = s.g0.iter().zip(&phase).map(|(g, p)| g * p).collect();
        let h2: Vec<C> = s.g2.iter().zip(&phase).map(|(g, p)| g * p).collect();
        let mut e0 = Vec::with_capacity(self.n_field);
        let mut e2 = Vec::with_capacity(self.n_field);
        for i in 0..self.n_field {
            let r0 = &s.bj0[i * self.n_theta..(i + 1) * self.n_theta];
            let r2 = &s.bj2[i * self.n_theta..(i + 1) * self.n_theta];
            let (mut a, mut b) = (C::new(0.0, 0.0), C::new(0.0, 0.0));
            for j in 0..self.n_theta {
                a += h0[j] * r0[j];
                b += h2[j] * r2[j];
            }
            e0.push(a);
            e2.push(b);
        }
        (e0, e2)
    }

    /// The relative intensity profile `I(ρ)/I_background − 1` at defocus `z_m`, sampled every
    /// [`PROFILE_STEP_PX`] from ρ = 0, computed directly (no cache).
    pub fn exact_profile(&self, z_m: f64) -> Vec<f64> {
        let mut out = vec![0.0; self.n_profile];
        let ratio = FIELD_STEP_PX / PROFILE_STEP_PX;
        for s in &self.spectral {
            let (e0, e2) = self.fields(s, z_m);
            for (i, o) in out.iter_mut().enumerate() {
                let t = i as f64 / ratio;
                let a = catmull_rom_c(&e0, t);
                let b = catmull_rom_c(&e2, t);
                *o += s.weight * ((C::new(1.0, 0.0) + a).norm_sqr() + b.norm_sqr() - 1.0);
            }
        }
        // Raised-cosine taper over the last 10% of the drawn radius.
        let r_max = self.optics.render_radius_px;
        let r_taper = 0.9 * r_max;
        for (i, o) in out.iter_mut().enumerate() {
            let r = i as f64 * PROFILE_STEP_PX;
            if r >= r_max {
                *o = 0.0;
            } else if r > r_taper {
                let u = (r - r_taper) / (r_max - r_taper);
                *o *= 0.5 * (1.0 + (std::f64::consts::PI * u).cos());
            }
        }
        out
    }

    /// The table of `kind` at defocus `z_m`, computed directly.
    fn table(&self, kind: Table, z_m: f64) -> Vec<f64> {
        let p = self.exact_profile(z_m);
        match kind {
            Table::Point => p,
            Table::Pixel => pixel_average(&p),
        }
    }

    fn cached(&self, kind: Table, k: i64, step: f64) -> Arc<Vec<f64>> {
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = cache.get(&(kind, k)) {
            return p.clone();
        }
        if cache.len() >= CACHE_LIMIT {
            cache.clear();
        }
        let p = Arc::new(self.table(kind, k as f64 * step));
        cache.insert((kind, k), p.clone());
        p
    }

    /// The table of `kind` at `z_m` (from the z cache where one is set).
    fn interpolated(&self, kind: Table, z_m: f64) -> Arc<Vec<f64>> {
        let Some(step) = self.z_cache_step_m else {
            return Arc::new(self.table(kind, z_m));
        };
        let t = z_m / step;
        let k = t.round();
        if (t - k).abs() < 1e-9 {
            // On a grid node (z-stacks at multiples of the step): that table alone.
            return self.cached(kind, k as i64, step);
        }
        let k = t.floor();
        let u = t - k;
        let k = k as i64;
        let p: Vec<Arc<Vec<f64>>> = (-1..=2).map(|d| self.cached(kind, k + d, step)).collect();
        let w = catmull_rom_weights(u);
        // By iterators rather than indices, so that the loop has no bounds checks and
        // vectorises (the tables have equal lengths).
        Arc::new(
            p[0].iter()
                .zip(p[1].iter())
                .zip(p[2].iter())
                .zip(p[3].iter())
                .map(|(((a, b), c), d)| w[0] * a + w[1] * b + w[2] * c + w[3] * d)
                .collect(),
        )
    }

    /// The relative intensity profile at `z_m` (from the z cache where one is set).
    pub fn profile(&self, z_m: f64) -> Arc<Vec<f64>> {
        self.interpolated(Table::Point, z_m)
    }

    /// The [`pixel_average`] table of the profile at `z_m` (from the z cache where one is
    /// set; the table is linear in the profile, so it commutes with the z interpolation).
    pub fn pixel_profile(&self, z_m: f64) -> Arc<Vec<f64>> {
        self.interpolated(Table::Pixel, z_m)
    }
}

/// Which radial table a cache entry holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Table {
    /// The intensity at a point, [`BeadModel::exact_profile`].
    Point,
    /// Its pixel average at each radius, [`pixel_average`].
    Pixel,
}

/// Orientations of the pixel over which [`pixel_average`] takes its harmonics (midpoints
/// over a quarter turn: a square pixel's mean is a function of the direction φ with period
/// π/2, and 8 midpoints integrate its harmonics cos 4nφ exactly for n < 8).
const PIXEL_ORIENTATIONS: usize = 8;

/// Harmonics of the direction kept per radius: the mean and cos 4φ, cos 8φ.
pub const PIXEL_HARMONICS: usize = 3;

/// The pixel mean of the relative intensity `profile` (sampled every [`PROFILE_STEP_PX`])
/// as a function of the pixel centre's polar position (ρ, φ) about the bead centre: the
/// 2×2 Gauss–Legendre mean [`render`] takes of each pixel, expanded in the harmonics of
/// the direction that a square pixel allows, M(ρ, φ) = M₀(ρ) + M₄(ρ) cos 4φ + M₈(ρ) cos 8φ
/// and smaller terms. Entry `i·PIXEL_HARMONICS + h` is M₄ₕ at ρ = i·PROFILE_STEP_PX. The
/// mean alone misses the rings below focus by up to 9·10⁻⁴ of the background and the bright
/// focus of a bead above the focal plane by 2%; the two harmonics, and the exact mean within
/// [`EXACT_CORE_PX`] of the centre, bring the image within 10⁻³ of [`render`]'s
/// (`fast_camera_is_within_a_thousandth_of_the_background_of_the_exact_image`). The table
/// runs 1.5 px beyond the profile's end, where the pixels that still reach the drawn disc
/// lie.
pub fn pixel_average(profile: &[f64]) -> Vec<f64> {
    let n = profile.len() + (1.5 / PROFILE_STEP_PX).ceil() as usize;
    let dirs: Vec<f64> = (0..PIXEL_ORIENTATIONS)
        .map(|m| (m as f64 + 0.5) * std::f64::consts::FRAC_PI_2 / PIXEL_ORIENTATIONS as f64)
        .collect();
    let mut out = Vec::with_capacity(n * PIXEL_HARMONICS);
    for i in 0..n {
        let rho = i as f64 * PROFILE_STEP_PX;
        let mut h = [0.0; PIXEL_HARMONICS];
        for &phi in &dirs {
            let m = gl_pixel_sum(profile, rho * phi.cos(), rho * phi.sin());
            for (k, hk) in h.iter_mut().enumerate() {
                // The mean, then 2⟨M cos 4kφ⟩.
                let w = if k == 0 {
                    1.0
                } else {
                    2.0 * (4.0 * k as f64 * phi).cos()
                };
                *hk += w * m;
            }
        }
        out.extend(h.iter().map(|v| v / (4 * PIXEL_ORIENTATIONS) as f64));
    }
    out
}

/// Catmull–Rom weights of the four samples around a fractional position `u` ∈ [0, 1).
#[inline]
pub fn catmull_rom_weights(u: f64) -> [f64; 4] {
    let u2 = u * u;
    let u3 = u2 * u;
    [
        0.5 * (-u3 + 2.0 * u2 - u),
        0.5 * (3.0 * u3 - 5.0 * u2 + 2.0),
        0.5 * (-3.0 * u3 + 4.0 * u2 + u),
        0.5 * (u3 - u2),
    ]
}

/// Catmull–Rom interpolation of complex samples at fractional index `t` (even extension at
/// the start: the fields are even functions of ρ).
fn catmull_rom_c(v: &[C], t: f64) -> C {
    let i = t.floor() as i64;
    let w = catmull_rom_weights(t - i as f64);
    let at = |k: i64| -> C {
        let k = k.unsigned_abs() as usize;
        v[k.min(v.len() - 1)]
    };
    at(i - 1) * w[0] + at(i) * w[1] + at(i + 1) * w[2] + at(i + 2) * w[3]
}

/// Camera sensor: background level, gain, read noise and bit depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor {
    /// Mean photo-electrons per background pixel per frame (default 10⁴).
    pub background_e: f64,
    /// Electrons per digital number (default 10: 10⁴ e⁻ ↦ 1000 DN of 4095, headroom for the
    /// bright rings, up to ~2.6× the background between 1.5 and 10 µm below focus).
    pub gain_e_per_dn: f64,
    /// Read noise, electrons rms (default 10).
    pub read_noise_e: f64,
    /// Output bits (8 to 16; default 12).
    pub bit_depth: u8,
    /// No noise at all (for look-up tables and exact tests).
    pub noiseless: bool,
}

impl Default for Sensor {
    fn default() -> Self {
        Self {
            background_e: 1e4,
            gain_e_per_dn: 10.0,
            read_noise_e: 10.0,
            bit_depth: 12,
            noiseless: false,
        }
    }
}

impl Sensor {
    /// Digital number of the mean background.
    pub fn background_dn(&self) -> f64 {
        self.background_e / self.gain_e_per_dn
    }

    /// One noisy (or exact, when noiseless) digital number for `e` expected electrons.
    fn sample(&self, e: f64, rng: &mut ImageRng) -> u16 {
        let max = ((1u32 << self.bit_depth.clamp(1, 16)) - 1) as f64;
        let e = e.max(0.0);
        let electrons = if self.noiseless {
            e
        } else {
            let shot = if e < 1000.0 {
                Poisson::new(e.max(1e-12))
                    .map(|p| p.sample(rng))
                    .unwrap_or(0.0)
            } else {
                let xi: f64 = rng.sample(StandardNormal);
                e + e.sqrt() * xi
            };
            let xi: f64 = rng.sample(StandardNormal);
            shot + self.read_noise_e * xi
        };
        (electrons / self.gain_e_per_dn).round().clamp(0.0, max) as u16
    }
}

impl Sensor {
    /// [`Self::sample`] with one normal deviate instead of two above 1000 e⁻: shot noise
    /// N(e, e) plus read noise N(0, σ_r²) is N(e, e + σ_r²), the same distribution.
    fn sample_one(&self, e: f64, rng: &mut ImageRng) -> u16 {
        if self.noiseless || e < 1000.0 {
            return self.sample(e, rng);
        }
        let max = ((1u32 << self.bit_depth.clamp(1, 16)) - 1) as f64;
        let xi: f64 = rng.sample(StandardNormal);
        let electrons = e + (e + self.read_noise_e * self.read_noise_e).sqrt() * xi;
        // Rounded by adding ½ and truncating (no libm call; ties, of probability zero, go up).
        ((electrons / self.gain_e_per_dn).clamp(0.0, max) + 0.5) as u16
    }
}

/// 1.5·2⁵²: for 0 ≤ x < 2⁵¹, the last mantissa bits of `x + ROUND` are x rounded to the
/// nearest integer (ties to even), which turns a float into an integer without a conversion
/// instruction (x86-64 has none that vectorises for 64-bit integers).
const ROUND: f64 = 6_755_399_441_055_744.0;

impl Sensor {
    /// [`Self::sample_one`] for every pixel of `out` (expected electrons `e`), batched: one
    /// normal deviate per pixel drawn first into `xi` ([`LaneRng::fill_normal`]), then a
    /// loop without branches or calls (so that it vectorises), then the pixels below
    /// 1000 e⁻ again by [`Self::sample`] (Poisson shot noise). Each pixel's distribution is
    /// `sample_one`'s.
    /// Where the CPU has AVX2 and FMA the loop runs in a copy compiled for them (the caller,
    /// a closure, is compiled for the baseline), with the same pixels bit for bit.
    #[inline(always)]
    fn sample_row(
        &self,
        e: &[f64],
        out: &mut [u16],
        xi: &mut Vec<f64>,
        lanes: &mut LaneRng,
        rng: &mut ImageRng,
    ) {
        #[cfg(target_arch = "x86_64")]
        if simd::sample_row(self, e, out, xi, lanes, rng) {
            return;
        }
        self.sample_row_body(e, out, xi, lanes, rng);
    }

    /// [`Self::sample_row`]'s body, compiled into both of its copies.
    #[inline(always)]
    fn sample_row_body(
        &self,
        e: &[f64],
        out: &mut [u16],
        xi: &mut Vec<f64>,
        lanes: &mut LaneRng,
        rng: &mut ImageRng,
    ) {
        if self.noiseless {
            for (p, &e) in out.iter_mut().zip(e) {
                *p = self.sample(e, rng);
            }
            return;
        }
        let max = ((1u32 << self.bit_depth.clamp(1, 16)) - 1) as f64;
        let inv_g = 1.0 / self.gain_e_per_dn;
        let read2 = self.read_noise_e * self.read_noise_e;
        xi.resize(e.len(), 0.0);
        lanes.fill_normal(xi);
        let mut dark = false;
        for ((p, &e), &xi) in out.iter_mut().zip(e).zip(xi.iter()) {
            let electrons = e + (e + read2).max(0.0).sqrt() * xi;
            // Rounded to the nearest integer by adding 1.5·2⁵² ([`ROUND`]; a tie goes to
            // even rather than up as in `sample_one`: ties have probability zero).
            *p = ((electrons * inv_g).clamp(0.0, max) + ROUND).to_bits() as u16;
            dark |= e < 1000.0;
        }
        if dark {
            for (p, &e) in out.iter_mut().zip(e) {
                if e < 1000.0 {
                    *p = self.sample(e, rng);
                }
            }
        }
    }
}

/// Exact sampler of a sensor's digital number at one constant expected exposure `e` ≥ 1000 e⁻
/// (the background): the distribution of `round((e + √(e + σ_r²) ξ)/g)` clipped to the bit
/// depth, which is what `Sensor::sample` draws, by inverse CDF with a guide table. The CDF
/// is held in 64-bit fixed point (`Φ` from `erfc`, tails from the complement, so
/// probabilities are exact to 2⁻⁶⁴ in both tails); a 14-bit uniform picks one of 16,384
/// guide entries (32 KB), which names the DN outright when its whole quantile interval lies
/// in one DN (all but about one entry in 140 at the default sensor) and otherwise starts a
/// search with 50 more random bits. So a background pixel costs 16 random bits and one table
/// read.
#[derive(Debug, Clone)]
pub struct LevelSampler {
    kmin: u16,
    /// `cdf[i]` = P(DN ≤ kmin + i) · 2⁶⁴ (the last is `u64::MAX`).
    cdf: Vec<u64>,
    /// Per 14-bit quantile interval: the DN − kmin it lies in, or [`Self::SPLIT`].
    guide: Vec<u16>,
    /// Per interval: the first candidate index of the search.
    start: Vec<u16>,
}

impl LevelSampler {
    const SPLIT: u16 = GUIDE_MARK;
    /// Random bits that pick a guide entry.
    pub const GUIDE_BITS: u32 = GUIDE_BITS;

    /// The sampler of `sensor` at `e` electrons, or None where it does not apply (a noiseless
    /// sensor, or `e` < 1000 e⁻, where shot noise is Poisson).
    pub fn new(sensor: &Sensor, e: f64) -> Option<Self> {
        if sensor.noiseless || !(e.is_finite() && e >= 1000.0) {
            return None;
        }
        let max = (1u32 << sensor.bit_depth.clamp(1, 16)) - 1;
        let g = sensor.gain_e_per_dn;
        let s = (e + sensor.read_noise_e * sensor.read_noise_e).sqrt();
        const TWO64: f64 = 18_446_744_073_709_551_616.0;
        // P(DN ≤ k) in fixed point: the lower tail directly, the upper as 1 − its complement.
        let cdf_at = |k: u32| -> u64 {
            if k >= max {
                return u64::MAX;
            }
            let x = ((k as f64 + 0.5) * g - e) / s;
            if x < 0.0 {
                let p = 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2);
                (p * TWO64) as u64
            } else {
                let q = 0.5 * libm::erfc(x / std::f64::consts::SQRT_2);
                u64::MAX - (q * TWO64) as u64
            }
        };
        // Beyond ±10σ the probabilities are below 2⁻⁶⁴.
        let lo = ((e - 10.0 * s) / g).floor().clamp(0.0, max as f64) as u32;
        let hi = ((e + 10.0 * s) / g).ceil().clamp(0.0, max as f64) as u32;
        let mut kmin = lo;
        while kmin < hi && cdf_at(kmin) == 0 {
            kmin += 1;
        }
        let mut cdf = Vec::new();
        for k in kmin..=max {
            let c = cdf_at(k);
            cdf.push(c);
            if c == u64::MAX {
                break;
            }
        }
        if let Some(last) = cdf.last_mut() {
            *last = u64::MAX;
        }
        if cdf.len() >= Self::SPLIT as usize {
            return None;
        }
        // The index a uniform u maps to: the first i with u < cdf[i].
        let b = Self::GUIDE_BITS;
        let mut guide = vec![0u16; 1 << Self::GUIDE_BITS];
        let mut start = vec![0u16; 1 << b];
        let mut i = 0usize;
        for j in 0..(1u64 << b) {
            let (u_lo, u_hi) = (j << (64 - b), (j << (64 - b)) | ((1 << (64 - b)) - 1));
            while i + 1 < cdf.len() && u_lo >= cdf[i] {
                i += 1;
            }
            let mut k = i;
            while k + 1 < cdf.len() && u_hi >= cdf[k] {
                k += 1;
            }
            start[j as usize] = i as u16;
            guide[j as usize] = if k == i { i as u16 } else { Self::SPLIT };
        }
        Some(Self {
            kmin: kmin as u16,
            cdf,
            guide,
            start,
        })
    }

    /// The DN for the [`Self::GUIDE_BITS`] random bits `j` (the low bits of `j`; 50 more are
    /// drawn from `rng` when `j`'s quantile interval spans two DN).
    #[inline]
    pub fn sample(&self, j: u64, rng: &mut ImageRng) -> u16 {
        let b = Self::GUIDE_BITS;
        let j = (j & ((1 << b) - 1)) as usize;
        let g = self.guide[j];
        if g != Self::SPLIT {
            return self.kmin + g;
        }
        let u = ((j as u64) << (64 - b)) | (rng.next_u64() >> b);
        let mut i = self.start[j] as usize;
        while i + 1 < self.cdf.len() && u >= self.cdf[i] {
            i += 1;
        }
        self.kmin + i as u16
    }

    /// Fill `out` with independent draws, sixteen pixels from each step of `lanes`
    /// ([`LaneRng::fill_guided`]: the low [`Self::GUIDE_BITS`] of each pixel's 16-bit field
    /// pick its guide entry, [`Self::sample`]'s draw from the same bits). A block with a
    /// split entry is redrawn after the loop, its split pixels by [`Self::sample`] with
    /// their own bits and 50 more from `rng`, in order (about one block in nine at the
    /// default sensor), so the loop itself is a table read per pixel; the last pixels of an
    /// odd length are drawn by [`Self::sample`] from `rng`.
    #[inline(always)]
    pub fn fill(&self, out: &mut [u16], lanes: &mut LaneRng, rng: &mut ImageRng) {
        let whole = out.len() - out.len() % GUIDED_PER_STEP;
        let (blocks, rest) = out.split_at_mut(whole);
        let mut marked = Vec::new();
        lanes.fill_guided(&self.guide, self.kmin, blocks, &mut marked);
        for p in rest {
            *p = self.sample(rng.next_u64(), rng);
        }
        for (n, draws, mut split) in marked {
            while split != 0 {
                let p = split.trailing_zeros() as usize;
                split &= split - 1;
                let j = guided_index(&draws, p);
                blocks[GUIDED_PER_STEP * n + p] = self.sample(j as u64, rng);
            }
        }
    }

    /// P(DN = k) of the distribution it samples.
    pub fn probability(&self, k: u16) -> f64 {
        let Some(i) = k.checked_sub(self.kmin).map(usize::from) else {
            return 0.0;
        };
        let Some(&c) = self.cdf.get(i) else {
            return 0.0;
        };
        let below = if i == 0 { 0 } else { self.cdf[i - 1] };
        (c - below) as f64 / 18_446_744_073_709_551_616.0
    }
}

/// The twin camera's renderer: [`render`]'s image model, drawn faster. A bead's pixels come
/// from its pixel-averaged table ([`BeadModel::pixel_profile`]: one look-up per pixel
/// instead of four, with the direction harmonics of the pixel mean; the 2×2 Gauss–Legendre
/// mean itself within [`EXACT_CORE_PX`] of the centre), which keeps the expected image
/// within 10⁻³ of the background of [`render`]'s (6.4·10⁻⁴ at worst over −10.5…+8.5 µm,
/// tested). Background pixels (every pixel outside the beads' chords of its row) come from a
/// [`LevelSampler`] built once for the sensor, sixteen from one step of four generators; a
/// pixel on a chord draws one normal deviate (`Sensor::sample_one`'s distribution; the
/// deviates by a ziggurat on four generators at once, [`crate::noise::LaneRng`], seeded
/// from the frame's generator). Given
/// the expected image, every pixel's distribution is [`render`]'s; the random streams
/// differ. Where the CPU has AVX2 and FMA the frame is drawn by a copy compiled for them.
#[derive(Debug, Clone)]
pub struct FastCamera {
    sensor: Sensor,
    background: Option<LevelSampler>,
}

impl FastCamera {
    /// The renderer of `sensor` (about 1 ms: the background's table).
    pub fn new(sensor: &Sensor) -> Self {
        Self {
            sensor: *sensor,
            background: LevelSampler::new(sensor, sensor.background_e),
        }
    }

    /// Render one frame of `width`×`height` px showing `scene`.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &self,
        model: &BeadModel,
        width: usize,
        height: usize,
        scene: &BeadScene,
        index: u64,
        timestamp_s: f64,
        rng: &mut ImageRng,
    ) -> Frame {
        let mut pixels = vec![0u16; width * height];
        #[cfg(target_arch = "x86_64")]
        let drawn = simd::render_pixels(self, model, width, scene, &mut pixels, rng, true);
        #[cfg(not(target_arch = "x86_64"))]
        let drawn = false;
        if !drawn {
            self.render_pixels(model, width, scene, &mut pixels, rng);
        }
        Frame {
            index,
            timestamp_s,
            width,
            height,
            bit_depth: self.sensor.bit_depth,
            pixels,
        }
    }

    /// [`Self::render`]'s pixels, written into `pixels` (`width` columns, all rows). Inlined
    /// into its callers so that the AVX2 and AVX-512 copies ([`simd::render_pixels`]) vectorise
    /// all of it.
    #[inline(always)]
    fn render_pixels(
        &self,
        model: &BeadModel,
        width: usize,
        scene: &BeadScene,
        pixels: &mut [u16],
        rng: &mut ImageRng,
    ) {
        let sensor = &self.sensor;
        let bg = sensor.background_e;
        let height = pixels.len() / width.max(1);
        let mut lanes = LaneRng::from_rng(rng);
        // Pixels no bead can reach: the background's draws.
        let background =
            |out: &mut [u16], lanes: &mut LaneRng, rng: &mut ImageRng| match &self.background {
                Some(ls) => ls.fill(out, lanes, rng),
                None => {
                    for p in out.iter_mut() {
                        *p = sensor.sample_one(bg, rng);
                    }
                }
            };
        let mut xi = Vec::new();
        // The pixels before this one are drawn.
        let mut drawn = 0;
        fast_rows(model, bg, width, height, scene, |row, lo, row_e| {
            let (start, end) = (row * width + lo, row * width + lo + row_e.len());
            background(&mut pixels[drawn..start], &mut lanes, rng);
            sensor.sample_row(row_e, &mut pixels[start..end], &mut xi, &mut lanes, rng);
            drawn = end;
        });
        background(&mut pixels[drawn..], &mut lanes, rng);
    }
}

/// [`FastCamera::render_pixels`] compiled for AVX2 + FMA, where the loops over a row's
/// columns (square roots, divisions, the noise) run four `f64` at a time. Rust never
/// contracts `a·b + c`, and the only fused multiply-adds (the noise's series) are written as
/// such in both copies, so the pixels are bit for bit those of the baseline build (tested).
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod simd {
    use super::{
        BeadModel, BeadScene, FastCamera, ImageRng, LaneRng, Sensor, PIXEL_HARMONICS,
        PROFILE_STEP_PX,
    };
    use crate::noise::has_avx2_fma;

    /// The frame's pixels by the AVX-512 copy (where the CPU has AVX-512 F/BW/VL/DQ and
    /// `avx512` is true) or the AVX2 one, or false (nothing drawn) when this CPU lacks AVX2 or
    /// FMA. Both copies are the same Rust body, so the same pixels bit for bit.
    pub(super) fn render_pixels(
        cam: &FastCamera,
        model: &BeadModel,
        width: usize,
        scene: &BeadScene,
        pixels: &mut [u16],
        rng: &mut ImageRng,
        avx512: bool,
    ) -> bool {
        use std::arch::is_x86_feature_detected as has;
        if !has_avx2_fma() {
            return false;
        }
        if avx512 && has!("avx512f") && has!("avx512bw") && has!("avx512vl") && has!("avx512dq") {
            // SAFETY: the CPU has these features (checked above), the only requirement of a
            // `target_feature` function; its body is safe code.
            unsafe { render_pixels_avx512(cam, model, width, scene, pixels, rng) };
        } else {
            // SAFETY: as above, for AVX2 and FMA.
            unsafe { render_pixels_avx2(cam, model, width, scene, pixels, rng) };
        }
        true
    }

    /// [`Sensor::sample_row`] by its copy compiled for AVX2 and FMA, or false (nothing drawn)
    /// when this CPU lacks them.
    #[inline(always)]
    pub(super) fn sample_row(
        sensor: &Sensor,
        e: &[f64],
        out: &mut [u16],
        xi: &mut Vec<f64>,
        lanes: &mut LaneRng,
        rng: &mut ImageRng,
    ) -> bool {
        if !has_avx2_fma() {
            return false;
        }
        // SAFETY: the CPU has AVX2 and FMA (checked above), the only requirement of a
        // `target_feature` function; its body is safe code.
        unsafe { sample_row_avx2(sensor, e, out, xi, lanes, rng) };
        true
    }

    #[target_feature(enable = "avx2,fma")]
    fn sample_row_avx2(
        sensor: &Sensor,
        e: &[f64],
        out: &mut [u16],
        xi: &mut Vec<f64>,
        lanes: &mut LaneRng,
        rng: &mut ImageRng,
    ) {
        sensor.sample_row_body(e, out, xi, lanes, rng)
    }

    /// [`super::bead_row_table`] four pixels at a time, or false (nothing drawn) when this
    /// CPU lacks AVX2 or FMA.
    #[inline(always)]
    pub(super) fn table_row(
        table: &[f64],
        r: f64,
        background_e: f64,
        centre: (f64, f64),
        row: usize,
        cols: (usize, usize),
        out: &mut [f64],
    ) -> bool {
        if !has_avx2_fma() {
            return false;
        }
        // SAFETY: the CPU has AVX2 and FMA (checked above); the loads and stores below go
        // through bounds-checked slices.
        unsafe { table_row_avx2(table, r, background_e, centre, row, cols, out) };
        true
    }

    #[target_feature(enable = "avx2,fma")]
    fn table_row_avx2(
        table: &[f64],
        r: f64,
        background_e: f64,
        (x, y): (f64, f64),
        row: usize,
        (c_lo, c_hi): (usize, usize),
        out: &mut [f64],
    ) {
        use std::arch::x86_64::*;
        let dy = row as f64 - y;
        let y2 = dy * dy;
        let last = table.len() / PIXEL_HARMONICS - 2;
        let reach = (r + 1.0) * (r + 1.0);
        let (y2v, xv) = (_mm256_set1_pd(y2), _mm256_set1_pd(x));
        let reachv = _mm256_set1_pd(reach);
        let inv = _mm256_set1_pd(1.0 / PROFILE_STEP_PX);
        let (zero, one, two, eight) = (
            _mm256_setzero_pd(),
            _mm256_set1_pd(1.0),
            _mm256_set1_pd(2.0),
            _mm256_set1_pd(8.0),
        );
        let bg = _mm256_set1_pd(background_e);
        let lastv = _mm_set1_epi32(last as i32);
        let n = (c_hi + 1).saturating_sub(c_lo);
        let whole = n - n % 4;
        // A row entry's six values: (M₀, M₄, M₈) at node i, then at node i + 1.
        let at = |i: i32| -> (__m256d, __m128d) {
            let a = &table[3 * i as usize..3 * i as usize + 6];
            let (a, b): (&[f64; 4], &[f64; 2]) = (
                a[..4].try_into().expect("four"),
                a[4..].try_into().expect("two"),
            );
            // SAFETY: `a` and `b` are 32 and 16 readable bytes; the loads are unaligned.
            unsafe { (_mm256_loadu_pd(a.as_ptr()), _mm_loadu_pd(b.as_ptr())) }
        };
        // In blocks of columns, in two passes: the square roots and divisions first, then
        // the look-ups, so that neither pass's iterations wait on one long chain of both.
        const BLOCK: usize = 64;
        let (mut wb, mut c4b, mut inb) = ([0.0f64; BLOCK], [0.0f64; BLOCK], [0.0f64; BLOCK]);
        let mut ib = [0i32; BLOCK];
        for b0 in (0..whole).step_by(BLOCK) {
            let len = BLOCK.min(whole - b0);
            let mut any = false;
            for k in (0..len).step_by(4) {
                let c = (c_lo + b0 + k) as f64;
                let cols = _mm256_setr_pd(c, c + 1.0, c + 2.0, c + 3.0);
                let dx = _mm256_sub_pd(cols, xv);
                let x2 = _mm256_mul_pd(dx, dx);
                let d2 = _mm256_add_pd(x2, y2v);
                let inside = _mm256_cmp_pd::<_CMP_LE_OQ>(d2, reachv);
                any |= _mm256_movemask_pd(inside) != 0;
                let t = _mm256_mul_pd(_mm256_sqrt_pd(d2), inv);
                let q = _mm256_div_pd(
                    _mm256_mul_pd(_mm256_mul_pd(eight, x2), y2v),
                    _mm256_mul_pd(d2, d2),
                );
                let c4 = _mm256_blendv_pd(
                    one,
                    _mm256_sub_pd(one, q),
                    _mm256_cmp_pd::<_CMP_GT_OQ>(d2, zero),
                );
                let i = _mm_min_epi32(_mm256_cvttpd_epi32(t), lastv);
                let w = _mm256_sub_pd(t, _mm256_cvtepi32_pd(i));
                let (wk, c4k, ink): (&mut [f64; 4], &mut [f64; 4], &mut [f64; 4]) = (
                    (&mut wb[k..k + 4]).try_into().expect("four"),
                    (&mut c4b[k..k + 4]).try_into().expect("four"),
                    (&mut inb[k..k + 4]).try_into().expect("four"),
                );
                let ik: &mut [i32; 4] = (&mut ib[k..k + 4]).try_into().expect("four");
                // SAFETY: each array is 32 (or 16) writable bytes; the stores are unaligned.
                unsafe {
                    _mm256_storeu_pd(wk.as_mut_ptr(), w);
                    _mm256_storeu_pd(c4k.as_mut_ptr(), c4);
                    _mm256_storeu_pd(ink.as_mut_ptr(), inside);
                    _mm_storeu_si128(ik.as_mut_ptr().cast(), i);
                }
            }
            if !any {
                continue;
            }
            for k in (0..len).step_by(4) {
                let (a0, b0_) = at(ib[k]);
                let (a1, b1) = at(ib[k + 1]);
                let (a2, b2) = at(ib[k + 2]);
                let (a3, b3) = at(ib[k + 3]);
                let (wk, c4k, ink): (&[f64; 4], &[f64; 4], &[f64; 4]) = (
                    wb[k..k + 4].try_into().expect("four"),
                    c4b[k..k + 4].try_into().expect("four"),
                    inb[k..k + 4].try_into().expect("four"),
                );
                // SAFETY: each array is 32 readable bytes; the loads are unaligned.
                let (w, c4, inside) = unsafe {
                    (
                        _mm256_loadu_pd(wk.as_ptr()),
                        _mm256_loadu_pd(c4k.as_ptr()),
                        _mm256_loadu_pd(ink.as_ptr()),
                    )
                };
                // The 4×4 transpose of the first four values, then the last two.
                let (t0, t1) = (_mm256_unpacklo_pd(a0, a1), _mm256_unpackhi_pd(a0, a1));
                let (t2, t3) = (_mm256_unpacklo_pd(a2, a3), _mm256_unpackhi_pd(a2, a3));
                let m0_i = _mm256_permute2f128_pd::<0x20>(t0, t2);
                let m4_i = _mm256_permute2f128_pd::<0x20>(t1, t3);
                let m8_i = _mm256_permute2f128_pd::<0x31>(t0, t2);
                let m0_j = _mm256_permute2f128_pd::<0x31>(t1, t3);
                let b02 = _mm256_set_m128d(b2, b0_);
                let b13 = _mm256_set_m128d(b3, b1);
                let m4_j = _mm256_unpacklo_pd(b02, b13);
                let m8_j = _mm256_unpackhi_pd(b02, b13);
                let c8 = _mm256_sub_pd(_mm256_mul_pd(_mm256_mul_pd(two, c4), c4), one);
                let lerp = |a: __m256d, b: __m256d| {
                    _mm256_add_pd(a, _mm256_mul_pd(w, _mm256_sub_pd(b, a)))
                };
                let (m0, m4, m8) = (lerp(m0_i, m0_j), lerp(m4_i, m4_j), lerp(m8_i, m8_j));
                let e = _mm256_mul_pd(
                    bg,
                    _mm256_add_pd(
                        _mm256_add_pd(m0, _mm256_mul_pd(m4, c4)),
                        _mm256_mul_pd(m8, c8),
                    ),
                );
                let c = c_lo + b0 + k;
                let o: &mut [f64; 4] = (&mut out[c..c + 4]).try_into().expect("four");
                // SAFETY: `o` is 32 readable and writable bytes; the load and store are
                // unaligned.
                unsafe {
                    let v = _mm256_loadu_pd(o.as_ptr());
                    // Pixels beyond the reach add nothing (as the scalar copy skips them).
                    let v = _mm256_blendv_pd(v, _mm256_add_pd(v, e), inside);
                    _mm256_storeu_pd(o.as_mut_ptr(), v);
                }
            }
        }
        if whole < n {
            super::bead_row_table_scalar(
                table,
                r,
                background_e,
                (x, y),
                row,
                (c_lo + whole, c_hi),
                out,
            );
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512dq,avx2,fma")]
    fn render_pixels_avx512(
        cam: &FastCamera,
        model: &BeadModel,
        width: usize,
        scene: &BeadScene,
        pixels: &mut [u16],
        rng: &mut ImageRng,
    ) {
        cam.render_pixels(model, width, scene, pixels, rng)
    }

    #[target_feature(enable = "avx2,fma")]
    fn render_pixels_avx2(
        cam: &FastCamera,
        model: &BeadModel,
        width: usize,
        scene: &BeadScene,
        pixels: &mut [u16],
        rng: &mut ImageRng,
    ) {
        cam.render_pixels(model, width, scene, pixels, rng)
    }
}

impl FastCamera {
    /// The expected electrons of every pixel of the frames [`Self::render`] draws: the
    /// beads from their pixel-averaged tables ([`BeadModel::pixel_profile`]).
    pub fn expected_electrons(
        &self,
        model: &BeadModel,
        width: usize,
        height: usize,
        scene: &BeadScene,
    ) -> Vec<f64> {
        let bg = self.sensor.background_e;
        let mut expected = vec![bg; width * height];
        fast_rows(model, bg, width, height, scene, |row, lo, row_e| {
            expected[row * width + lo..row * width + lo + row_e.len()].copy_from_slice(row_e);
        });
        expected
    }
}

/// The pixels of [`FastCamera`]'s expected image that beads reach, in raster order: `f(row,
/// first column, expected electrons from that column on)` for each run of columns of a row
/// that the beads' chords ([`row_reach`]) cover, overlapping chords merged into one run.
#[inline(always)]
fn fast_rows(
    model: &BeadModel,
    bg: f64,
    width: usize,
    height: usize,
    scene: &BeadScene,
    mut f: impl FnMut(usize, usize, &[f64]),
) {
    let radius = model.optics.render_radius_px;
    let beads: Vec<_> = scene
        .beads
        .iter()
        .filter_map(|&(x, y, z)| {
            let b = bead_bounds(radius, (x, y), width, height)?;
            Some(((model.profile(z), model.pixel_profile(z)), (x, y), b))
        })
        .collect();
    let mut row_e = vec![0.0; width];
    // Each bead's chord of the row, and the chords in order of their first column.
    let mut chord: Vec<Option<(usize, usize)>> = vec![None; beads.len()];
    let mut sorted: Vec<(usize, usize)> = Vec::with_capacity(beads.len());
    for row in 0..height {
        for (ch, (_, centre, (c, r))) in chord.iter_mut().zip(&beads) {
            *ch = (r.0..=r.1)
                .contains(&row)
                .then(|| row_reach(radius, *centre, row, *c))
                .flatten();
        }
        sorted.clear();
        sorted.extend(chord.iter().flatten());
        sorted.sort_unstable();
        let mut k = 0;
        while k < sorted.len() {
            // One run: this chord and those overlapping or touching it.
            let (lo, mut hi) = sorted[k];
            k += 1;
            while k < sorted.len() && sorted[k].0 <= hi + 1 {
                hi = hi.max(sorted[k].1);
                k += 1;
            }
            row_e[lo..=hi].fill(bg);
            // The run's beads in the scene's order (the order their electrons add in).
            for (&ch, ((profile, table), centre, _)) in chord.iter().zip(&beads) {
                if let Some(cols) = ch.filter(|&(a, _)| (lo..=hi).contains(&a)) {
                    bead_row_radial(profile, table, radius, bg, *centre, row, cols, &mut row_e);
                }
            }
            f(row, lo, &row_e[lo..=hi]);
        }
    }
}

/// Pixels whose centre lies within this distance of a bead's centre are drawn by the 2×2
/// Gauss–Legendre mean itself, px (a bead above focus brings light to a focus a few pixels
/// wide there, finer than the direction harmonics of [`pixel_average`] resolve).
pub const EXACT_CORE_PX: f64 = 6.0;

/// [`bead_row`] from a pixel-averaged table ([`pixel_average`]): one look-up of the table's
/// three harmonics per pixel at its centre's polar position about the bead's, and
/// [`bead_row`]'s mean from the point `profile` within [`EXACT_CORE_PX`] of the centre.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bead_row_radial(
    profile: &[f64],
    table: &[f64],
    radius_px: f64,
    background_e: f64,
    (x, y): (f64, f64),
    row: usize,
    cols: (usize, usize),
    out: &mut [f64],
) {
    let r = radius_px;
    let Some((c_lo, c_hi)) = row_reach(r, (x, y), row, cols) else {
        return;
    };
    let dy = row as f64 - y;
    let table_row = |cols: (usize, usize), out: &mut [f64]| {
        bead_row_table(table, r, background_e, (x, y), row, cols, out)
    };
    if dy.abs() < EXACT_CORE_PX {
        // The core's columns exactly, then the rest of the row from the table.
        let core = (EXACT_CORE_PX * EXACT_CORE_PX - dy * dy).sqrt();
        let k_lo = ((x - core).ceil() as i64).max(c_lo as i64);
        let k_hi = ((x + core).floor() as i64).min(c_hi as i64);
        if k_lo <= k_hi {
            let (k_lo, k_hi) = (k_lo as usize, k_hi as usize);
            bead_row(profile, r, background_e, (x, y), row, (k_lo, k_hi), out);
            if k_lo > c_lo {
                table_row((c_lo, k_lo - 1), out);
            }
            if k_hi < c_hi {
                table_row((k_hi + 1, c_hi), out);
            }
            return;
        }
    }
    table_row((c_lo, c_hi), out);
}

/// The table part of [`bead_row_radial`] over the columns `(c_lo, c_hi)` (inclusive): per
/// pixel, its centre's distance from the bead's centre in table steps, cos 4φ, and the
/// table's three harmonics interpolated linearly there. Where the CPU has AVX2 four pixels
/// at a time ([`simd::table_row`]), with the same arithmetic in the same order, so the same
/// electrons bit for bit (tested).
#[inline(always)]
fn bead_row_table(
    table: &[f64],
    r: f64,
    background_e: f64,
    centre: (f64, f64),
    row: usize,
    cols: (usize, usize),
    out: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    if simd::table_row(table, r, background_e, centre, row, cols, out) {
        return;
    }
    bead_row_table_scalar(table, r, background_e, centre, row, cols, out);
}

/// [`bead_row_table`] one pixel at a time (the reference of the AVX2 copy).
#[inline(always)]
fn bead_row_table_scalar(
    table: &[f64],
    r: f64,
    background_e: f64,
    (x, y): (f64, f64),
    row: usize,
    (c_lo, c_hi): (usize, usize),
    out: &mut [f64],
) {
    let dy = row as f64 - y;
    let inv = 1.0 / PROFILE_STEP_PX;
    let last = table.len() / PIXEL_HARMONICS - 2;
    let reach = (r + 1.0) * (r + 1.0);
    let y2 = dy * dy;
    for (c, o) in out.iter_mut().enumerate().take(c_hi + 1).skip(c_lo) {
        let dx = c as f64 - x;
        let x2 = dx * dx;
        let d2 = x2 + y2;
        if d2 > reach {
            continue;
        }
        let t = d2.sqrt() * inv;
        // cos 4φ = 1 − 8 cos²φ sin²φ (1 at the centre, where M₄ = M₈ = 0).
        let c4 = if d2 > 0.0 {
            1.0 - 8.0 * x2 * y2 / (d2 * d2)
        } else {
            1.0
        };
        let i = (t as usize).min(last);
        let w = t - i as f64;
        let a = &table[i * PIXEL_HARMONICS..(i + 2) * PIXEL_HARMONICS];
        // cos 8φ = 2 cos² 4φ − 1.
        let c8 = 2.0 * c4 * c4 - 1.0;
        let m0 = a[0] + w * (a[3] - a[0]);
        let m4 = a[1] + w * (a[4] - a[1]);
        let m8 = a[2] + w * (a[5] - a[2]);
        *o += background_e * (m0 + m4 * c4 + m8 * c8);
    }
}

/// What to draw: beads at (x px, y px, defocus m), ground truth of the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BeadScene {
    /// (column, row, defocus) of each bead.
    pub beads: Vec<(f64, f64, f64)>,
}

/// The expected electrons of every pixel of a `width`×`height` frame showing `scene`.
pub fn expected_electrons(
    model: &BeadModel,
    background_e: f64,
    width: usize,
    height: usize,
    scene: &BeadScene,
) -> Vec<f64> {
    let mut expected = vec![background_e; width * height];
    for &(x, y, z) in &scene.beads {
        let profile = model.profile(z);
        add_bead(
            &profile,
            model.optics.render_radius_px,
            background_e,
            width,
            height,
            x,
            y,
            &mut expected,
        );
    }
    expected
}

/// Render one frame of `width`×`height` px.
#[allow(clippy::too_many_arguments)]
pub fn render(
    model: &BeadModel,
    sensor: &Sensor,
    width: usize,
    height: usize,
    scene: &BeadScene,
    index: u64,
    timestamp_s: f64,
    rng: &mut ImageRng,
) -> Frame {
    let expected = expected_electrons(model, sensor.background_e, width, height, scene);
    let pixels = expected.iter().map(|&e| sensor.sample(e, rng)).collect();
    Frame {
        index,
        timestamp_s,
        width,
        height,
        bit_depth: sensor.bit_depth,
        pixels,
    }
}

/// 2-point Gauss–Legendre offsets across a pixel, px.
const GL2: [f64; 2] = [-0.288_675_134_594_812_9, 0.288_675_134_594_812_9];

/// Add one bead's expected electrons (background × (I − 1), pixel-integrated).
#[allow(clippy::too_many_arguments)]
fn add_bead(
    profile: &[f64],
    radius_px: f64,
    background_e: f64,
    width: usize,
    height: usize,
    x: f64,
    y: f64,
    expected: &mut [f64],
) {
    let r = radius_px;
    let Some(((c0, c1), (r0, r1))) = bead_bounds(r, (x, y), width, height) else {
        return;
    };
    for row in r0..=r1 {
        bead_row(
            profile,
            r,
            background_e,
            (x, y),
            row,
            (c0, c1),
            &mut expected[row * width..(row + 1) * width],
        );
    }
}

/// The columns of `cols` (inclusive) on `row` within `radius_px + 1` of the centre `(x, y)`,
/// with one more each side for rounding (the callers test each pixel's distance exactly), or
/// None when the row is out of reach.
#[inline(always)]
fn row_reach(
    radius_px: f64,
    (x, y): (f64, f64),
    row: usize,
    cols: (usize, usize),
) -> Option<(usize, usize)> {
    let reach = radius_px + 1.0;
    let dy = row as f64 - y;
    if dy.abs() > reach {
        return None;
    }
    let half = (reach * reach - dy * dy).max(0.0).sqrt();
    let c_lo = ((x - half) as i64 - 1).max(cols.0 as i64);
    let c_hi = ((x + half) as i64 + 1).min(cols.1 as i64);
    (c_hi >= c_lo).then_some((c_lo as usize, c_hi as usize))
}

/// Add one bead's expected electrons to one row `out` (indexed by column) over the columns
/// `cols` (inclusive): background × (I − 1), I averaged over the pixel at 2×2 Gauss–Legendre
/// points, for pixels within `radius_px + 1` of the centre `(x, y)`.
#[inline(always)]
fn bead_row(
    profile: &[f64],
    radius_px: f64,
    background_e: f64,
    (x, y): (f64, f64),
    row: usize,
    cols: (usize, usize),
    out: &mut [f64],
) {
    let r = radius_px;
    let Some((c_lo, c_hi)) = row_reach(r, (x, y), row, cols) else {
        return;
    };
    let dy = row as f64 - y;
    for (o, col) in out[c_lo..=c_hi].iter_mut().zip(c_lo..) {
        let dx = col as f64 - x;
        if dx * dx + dy * dy > (r + 1.0) * (r + 1.0) {
            continue;
        }
        *o += background_e * 0.25 * gl_pixel_sum(profile, dx, dy);
    }
}

/// The sum of the relative intensity `profile` (sampled every [`PROFILE_STEP_PX`], linear
/// between samples, zero from its second-to-last sample on) at the 2×2 Gauss–Legendre points
/// of the pixel whose centre is `(dx, dy)` from the bead centre: four times the pixel mean.
#[inline(always)]
fn gl_pixel_sum(profile: &[f64], dx: f64, dy: f64) -> f64 {
    let inv = 1.0 / PROFILE_STEP_PX;
    let last = profile.len() - 2;
    // Without a branch on the radius (a select instead): the four look-ups of a pixel
    // pipeline.
    let lookup = |t: f64| -> f64 {
        let i = t as usize;
        let ic = i.min(last);
        let w = t - ic as f64;
        let v = profile[ic] + w * (profile[ic + 1] - profile[ic]);
        if i >= last {
            0.0
        } else {
            v
        }
    };
    let mut m = 0.0;
    for oy in GL2 {
        for ox in GL2 {
            let (a, b) = (dx + ox, dy + oy);
            m += lookup((a * a + b * b).sqrt() * inv);
        }
    }
    m
}

/// The columns and rows (inclusive) a bead of `radius_px` at `(x, y)` can touch in a
/// `width`×`height` frame, or None when it is outside.
fn bead_bounds(
    radius_px: f64,
    (x, y): (f64, f64),
    width: usize,
    height: usize,
) -> Option<((usize, usize), (usize, usize))> {
    let r = radius_px;
    if !(x.is_finite() && y.is_finite()) || x + r < 0.0 || y + r < 0.0 {
        return None;
    }
    let c0 = (x - r).floor().max(0.0) as usize;
    let c1 = ((x + r).ceil().max(0.0) as usize).min(width.saturating_sub(1));
    let r0 = (y - r).floor().max(0.0) as usize;
    let r1 = ((y + r).ceil().max(0.0) as usize).min(height.saturating_sub(1));
    if c0 > c1 || r0 > r1 || width == 0 || height == 0 {
        return None;
    }
    Some(((c0, c1), (r0, r1)))
}

/// A z-stack of one bead at (x, y) px in a `size`×`size` frame, one frame per defocus.
pub fn zstack(
    model: &BeadModel,
    sensor: &Sensor,
    size: usize,
    x_px: f64,
    y_px: f64,
    defocus_m: &[f64],
    rng: &mut ImageRng,
) -> Vec<Frame> {
    defocus_m
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let scene = BeadScene {
                beads: vec![(x_px, y_px, z)],
            };
            render(model, sensor, size, size, &scene, i as u64, 0.0, rng)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::OnceLock;

    /// One model for the tests of this module (building it takes ~0.1 s).
    fn model() -> &'static BeadModel {
        static M: OnceLock<BeadModel> = OnceLock::new();
        M.get_or_init(|| BeadModel::new(&BeadOptics::default()).unwrap())
    }

    #[test]
    fn far_defocus_on_axis_field_is_the_mie_far_field() {
        // Stationary phase of the angular spectrum at θ = 0 for kz ≫ 1: the on-axis image
        // field tends to S(0) e^{ikz}/(−ikz), the Mie far field, relative to the incident wave.
        // Checks the spectrum normalisation A = iF/(2πk_z) and the apodisation (1 at θ = 0).
        // A 1 µm bead (forward lobe ~1/x ≈ 0.08 rad) at z = 200 µm (stationary-phase width
        // 1/√(kz) ≈ 0.02 rad): the far field is reached to a few percent.
        let o = BeadOptics {
            bandwidth_m: 0.0,
            radius_m: 1e-6,
            render_radius_px: 4.0,
            ..BeadOptics::default()
        };
        let z = 200e-6;
        let m = BeadModel::with_max_defocus(&o, z).unwrap();
        let s = &m.spectral[0];
        let k = 2.0 * std::f64::consts::PI * o.medium_index / o.wavelength_m;
        let coeffs = mie::coefficients(k * o.radius_m, C::new(1.59, 0.0) / 1.33);
        let (s0, _) = mie::amplitudes(&coeffs, 1.0);
        let (e0, _) = m.fields(s, z);
        let far = s0 / C::new(0.0, -k * z);
        // Next-order terms: (lobe curvature × width²) ≈ (0.02/0.08)² ≈ 6%.
        assert!(
            (e0[0] - far).norm() < 0.08 * far.norm(),
            "{} vs {}",
            e0[0],
            far
        );
    }

    #[test]
    fn the_avx2_frame_is_the_baseline_frame_bit_for_bit() {
        // `render` takes the AVX2 copy where the CPU has it; `render_pixels` called here is
        // compiled for the baseline x86-64 (or the target's own features elsewhere).
        let m = model();
        let cam = FastCamera::new(&Sensor::default());
        // Two beads whose discs overlap, and a third far below focus cut by the frame's edge.
        let scene = BeadScene {
            beads: vec![
                (100.3, 90.7, 6.02e-6),
                (180.6, 120.2, -3.1e-6),
                (250.5, 30.5, -9e-6),
            ],
        };
        let (w, h) = (300, 200);
        let frame = cam.render(m, w, h, &scene, 0, 0.0, &mut seeded_rng(21));
        let mut pixels = vec![0u16; w * h];
        cam.render_pixels(m, w, &scene, &mut pixels, &mut seeded_rng(21));
        let differ = |a: &[u16]| a.iter().zip(&pixels).filter(|(a, b)| a != b).count();
        assert_eq!(differ(&frame.pixels), 0, "of {} pixels", w * h);
        // The AVX2 copy too where `render` took the AVX-512 one.
        #[cfg(target_arch = "x86_64")]
        {
            let mut avx2 = vec![0u16; w * h];
            if simd::render_pixels(&cam, m, w, &scene, &mut avx2, &mut seeded_rng(21), false) {
                assert_eq!(differ(&avx2), 0, "AVX2, of {} pixels", w * h);
            }
        }
    }

    #[test]
    fn the_vector_table_rows_are_the_scalar_ones_bit_for_bit() {
        let m = model();
        let table = m.pixel_profile(-6.3e-6);
        let r = m.optics.render_radius_px;
        let mut rng = seeded_rng(4);
        for _ in 0..200 {
            // Sub-pixel centres, rows through the core and the rim, spans of every length
            // modulo four, and spans reaching past the disc.
            let (x, y) = (rng.random_range(90.0..110.0), rng.random_range(90.0..110.0));
            let row = rng.random_range(0..220usize);
            let lo = rng.random_range(0..120usize);
            let hi = rng.random_range(lo..220usize);
            let mut a: Vec<f64> = (0..220).map(|k| 1e4 + k as f64).collect();
            let mut b = a.clone();
            bead_row_table(&table, r, 1e4, (x, y), row, (lo, hi), &mut a);
            bead_row_table_scalar(&table, r, 1e4, (x, y), row, (lo, hi), &mut b);
            for (k, (a, b)) in a.iter().zip(&b).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "row {row} column {k}: {a} against {b}"
                );
            }
        }
    }

    #[test]
    fn fast_camera_is_within_a_thousandth_of_the_background_of_the_exact_image() {
        // Issue 15's bound on the twin camera's expected image against `render`'s (2×2
        // Gauss–Legendre per pixel): 10⁻³ of the background, over the defocus range of the
        // twin's tables and beyond (−10.5…−1.5 µm; the bright rings are below focus), a bead
        // near focus and one above, at sub-pixel positions, two overlapping beads and one cut
        // by the frame edge. The worst case is the bright rings a few µm below focus.
        let s = Sensor::default();
        let cam = FastCamera::new(&s);
        let mut worst = (0.0f64, 0.0);
        for (k, z) in [
            -10.5e-6, -8.0e-6, -6.0e-6, -4.0e-6, -3.0e-6, -2.0e-6, -1.5e-6, -1.0e-6, 0.0, 1.0e-6,
            3.0e-6, 5.0e-6, 8.0e-6,
        ]
        .into_iter()
        .enumerate()
        {
            let scene = BeadScene {
                beads: vec![
                    (60.3 + 0.13 * k as f64, 50.7, z),
                    (140.9, 61.27 - 0.07 * k as f64, z + 0.5e-6),
                    (-40.0, 10.0, z),
                ],
            };
            let exact = expected_electrons(model(), s.background_e, 200, 120, &scene);
            let fast = cam.expected_electrons(model(), 200, 120, &scene);
            let err = exact
                .iter()
                .zip(&fast)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
                / s.background_e;
            if err > worst.0 {
                worst = (err, z);
            }
        }
        assert!(worst.0 <= 1e-3, "{:?}", worst);
    }

    #[test]
    fn beads_side_by_side_draw_each_chord_and_background_between() {
        // Two beads in the same rows whose chords are apart in most of them, and a frame
        // cut through one: each run of a row is drawn, the pixels between are background.
        let s = Sensor::default();
        let cam = FastCamera::new(&s);
        let r = model().optics.render_radius_px;
        let (w, h) = ((4.0 * r) as usize + 20, (2.0 * r) as usize + 10);
        let scene = BeadScene {
            beads: vec![
                (r + 5.3, h as f64 / 2.0 + 0.2, -6e-6),
                (3.0 * r + 12.6, h as f64 / 2.0 - 0.4, -4e-6),
            ],
        };
        let exact = expected_electrons(model(), s.background_e, w, h, &scene);
        let fast = cam.expected_electrons(model(), w, h, &scene);
        let err = exact
            .iter()
            .zip(&fast)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err <= 1e-3 * s.background_e, "{err} e⁻");
        // The column between the discs is background in every row.
        let mid = (2.0 * r + 9.0) as usize;
        assert!((0..h).all(|row| fast[row * w + mid] == s.background_e));
    }

    /// Pearson's χ² of `counts` against `p` (cells with an expected count of 5 or more; the
    /// rest pooled), and its degrees of freedom.
    fn chi2(counts: &HashMap<u16, u64>, p: impl Fn(u16) -> f64, n: u64) -> (f64, usize) {
        let (mut x2, mut dof, mut pooled_o, mut pooled_e) = (0.0, 0usize, 0.0, 0.0);
        for k in 0..=u16::MAX {
            let e = p(k) * n as f64;
            let o = *counts.get(&k).unwrap_or(&0) as f64;
            if e >= 5.0 {
                x2 += (o - e).powi(2) / e;
                dof += 1;
            } else {
                pooled_o += o;
                pooled_e += e;
            }
        }
        if pooled_e > 0.0 {
            x2 += (pooled_o - pooled_e).powi(2) / pooled_e;
            dof += 1;
        }
        (x2, dof - 1)
    }

    #[test]
    fn level_sampler_draws_the_sensors_distribution() {
        // The default sensor's background: 10⁴ e⁻, σ = √(10⁴ + 10²) e⁻ = 10.05 DN.
        let sensor = Sensor::default();
        let e = sensor.background_e;
        let ls = LevelSampler::new(&sensor, e).unwrap();
        let (g, s) = (sensor.gain_e_per_dn, (e + 100.0f64).sqrt());
        // Its probabilities are the discretised normal's, Φ differences to ~1e-15.
        let phi = |x: f64| 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2);
        for k in [960u16, 990, 1000, 1001, 1030] {
            let want = phi(((k as f64 + 0.5) * g - e) / s) - phi(((k as f64 - 0.5) * g - e) / s);
            assert!((ls.probability(k) - want).abs() < 1e-14, "{k}");
        }
        let total: f64 = (0..=u16::MAX).map(|k| ls.probability(k)).sum();
        assert!((total - 1.0).abs() < 1e-12);
        // 2·10⁶ draws against those probabilities, and the slow path's own draws (the
        // sensor's two normal deviates) against them too.
        let n = 2_000_000u64;
        let mut rng = seeded_rng(7);
        let mut fast: HashMap<u16, u64> = HashMap::new();
        for _ in 0..n / 4 {
            let bits = rng.next_u64();
            for k in 0..4 {
                let dn = ls.sample(bits >> (16 * k), &mut rng);
                *fast.entry(dn).or_default() += 1;
            }
        }
        let mut slow: HashMap<u16, u64> = HashMap::new();
        for _ in 0..n {
            *slow.entry(sensor.sample(e, &mut rng)).or_default() += 1;
        }
        // `fill`, the twin camera's background, over an odd length (a remainder chunk).
        let mut frame = vec![0u16; n as usize - 3];
        ls.fill(&mut frame, &mut LaneRng::from_rng(&mut rng), &mut rng);
        let mut filled: HashMap<u16, u64> = HashMap::new();
        for &dn in &frame {
            *filled.entry(dn).or_default() += 1;
        }
        for (name, counts, n) in [
            ("level sampler", &fast, n),
            ("Sensor::sample", &slow, n),
            ("fill", &filled, frame.len() as u64),
        ] {
            let (x2, dof) = chi2(counts, |k| ls.probability(k), n);
            // χ² with ~80 degrees of freedom: mean dof, sd √(2 dof); 5 sd is a 1-in-10⁶ miss.
            assert!(
                x2 < dof as f64 + 5.0 * (2.0 * dof as f64).sqrt(),
                "{name}: χ² {x2} on {dof}"
            );
        }
    }

    #[test]
    fn one_normal_deviate_draws_the_same_distribution_as_two() {
        let sensor = Sensor::default();
        let e = 5_432.1;
        let ls = LevelSampler::new(&sensor, e).unwrap();
        let n = 1_000_000u64;
        let mut rng = seeded_rng(11);
        let mut one: HashMap<u16, u64> = HashMap::new();
        for _ in 0..n {
            *one.entry(sensor.sample_one(e, &mut rng)).or_default() += 1;
        }
        let (x2, dof) = chi2(&one, |k| ls.probability(k), n);
        assert!(
            x2 < dof as f64 + 5.0 * (2.0 * dof as f64).sqrt(),
            "χ² {x2} on {dof}"
        );
        // Below 1000 e⁻ it is the Poisson path itself, the same stream as `sample`.
        let (mut a, mut b) = (seeded_rng(3), seeded_rng(3));
        for e in [0.5, 20.0, 999.0] {
            assert_eq!(sensor.sample_one(e, &mut a), sensor.sample(e, &mut b));
        }
        assert!(LevelSampler::new(&sensor, 999.0).is_none());
    }

    #[test]
    fn rings_and_background() {
        let p = model().exact_profile(5e-6);
        // Far out the profile is (nearly) flat; near the axis the bead modulates strongly.
        let tail = p[1800..1850].iter().fold(0f64, |a, v| a.max(v.abs()));
        let core = p[..400].iter().fold(0f64, |a, v| a.max(v.abs()));
        assert!(core > 0.2, "core modulation {core}");
        assert!(tail < 0.2 * core, "tail {tail} core {core}");
        // Zero crossings exist (rings), spaced more closely outwards (chirp).
        let crossings: Vec<usize> = (1..p.len() - 2)
            .filter(|&i| p[i] * p[i + 1] < 0.0)
            .collect();
        assert!(crossings.len() > 10, "{}", crossings.len());
    }

    #[test]
    fn z_cache_interpolates_the_exact_profile() {
        let cached = BeadModel::new(&BeadOptics::default())
            .unwrap()
            .with_z_cache(10e-9);
        let z = 4.123_456e-6;
        let a = cached.profile(z);
        let b = model().exact_profile(z);
        let err = a
            .iter()
            .zip(&b)
            .fold(0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn noiseless_frame_has_background_far_from_bead() {
        let s = Sensor {
            noiseless: true,
            ..Sensor::default()
        };
        let scene = BeadScene {
            beads: vec![(20.0, 20.0, 4e-6)],
        };
        let f = render(model(), &s, 300, 160, &scene, 0, 0.0, &mut seeded_rng(0));
        assert_eq!(f.get(150, 290), 1000);
        assert_ne!(f.get(20, 21), 2500);
    }

    #[test]
    fn shot_noise_has_poisson_variance() {
        for bg in [50.0, 1e4] {
            let s = Sensor {
                background_e: bg,
                gain_e_per_dn: 1.0,
                read_noise_e: 0.0,
                bit_depth: 16,
                ..Sensor::default()
            };
            let f = render(
                model(),
                &s,
                256,
                256,
                &BeadScene { beads: vec![] },
                0,
                0.0,
                &mut seeded_rng(3),
            );
            let n = f.pixels.len() as f64;
            let mean = f.pixels.iter().map(|&p| p as f64).sum::<f64>() / n;
            let var = f
                .pixels
                .iter()
                .map(|&p| (p as f64 - mean).powi(2))
                .sum::<f64>()
                / n;
            // 65536 samples: the mean's standard error is √(bg/n), the variance's relative
            // standard error √(2/n) ≈ 0.6%; the bound is 5 of them.
            assert!((mean - bg).abs() < 5.0 * (bg / n).sqrt() + 0.01, "{mean}");
            assert!((var / bg - 1.0).abs() < 0.03, "{bg}: {var}");
        }
    }

    #[test]
    fn same_seed_same_frame() {
        let scene = BeadScene {
            beads: vec![(30.2, 28.7, 3e-6)],
        };
        let r = |seed| {
            render(
                model(),
                &Sensor::default(),
                64,
                64,
                &scene,
                0,
                0.0,
                &mut seeded_rng(seed),
            )
        };
        assert_eq!(r(9), r(9));
        assert_ne!(r(9), r(10));
    }

    #[test]
    fn bad_optics_name_the_field() {
        let e = BeadModel::new(&BeadOptics {
            numerical_aperture: 1.4,
            ..BeadOptics::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("numerical_aperture"), "{e}");
        let e = BeadModel::new(&BeadOptics {
            radius_m: -1.0,
            ..BeadOptics::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("radius_m"), "{e}");
    }
}
