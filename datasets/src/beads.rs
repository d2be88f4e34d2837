//! Synthetic off-focus bead images with ground truth (first version; issue 4 deepens it).
//!
//! **Physics implemented.** Coherent in-line illumination (a super-luminescent diode, 001 II.B)
//! of a weakly scattering sphere a distance `z` (defocus, m) from the focal plane. In the Fresnel
//! approximation the scattered wave in the focal plane is a spherical wave
//! `E_s/E_0 = (s/(iλz)) exp(ikρ²/(2z))`, `λ = λ₀/n_m`, `k = 2π/λ`, and the recorded intensity is
//! the in-line hologram `I(ρ) = 1 + 2|s|/(λ|z|) · sin(kρ²/(2z)) + O(|s|²)`: rings at
//! `ρ_n = √(nλ|z|)` whose spacing encodes z (the basis of 001's off-focus z matching).
//!
//! **Approximations.** The bead enters as one scattering amplitude `s = contrast · π a²` (the
//! geometric cross-section scaled by a contrast factor) rather than a Mie solution. A large bead
//! also acts as a lens, which spreads its rings far wider than a weak scatterer of its size
//! would; the model stands for that with a smaller scattering core of radius `a_s`
//! (`core_radius_m`) whose Airy factor `2J₁(u)/u`, `u = 2π f a_s`, with the local fringe
//! frequency `f = ρ/(λ|z|)`, is approximated by `exp(−u²/8)` (same curvature at 0); the objective passes fringe frequencies up to `NA/λ₀`
//! (smooth 8th-order cut-off); pixel integration is the `sinc(f p)` of the pixel pitch `p` at
//! the sample. Photon shot noise is Poisson, drawn in the normal approximation (exact to well
//! under 1% for the ≥10³ electrons per pixel used here), plus Gaussian read noise.

use magservo_core::Frame;
use rand::Rng;
use rand_distr::StandardNormal;
use rand_xoshiro::rand_core::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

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
    /// Vacuum wavelength of the illumination, m (default 680 nm, a red SLD).
    pub wavelength_m: f64,
    /// Refractive index of the medium (default 1.33, water).
    pub medium_index: f64,
    /// Objective numerical aperture (default 1.2, water immersion 60x).
    pub numerical_aperture: f64,
    /// Objective magnification (default 60, 001 II.B).
    pub magnification: f64,
    /// Camera pixel pitch, m (default 8 µm, 001 II.B).
    pub pixel_pitch_m: f64,
    /// Scattering contrast: |s| = contrast · π a² (default 0.03).
    pub contrast: f64,
    /// Radius of the effective scattering core a_s that sets the ring envelope, m
    /// (default 0.5 µm; see the module docs).
    pub core_radius_m: f64,
}

impl Default for BeadOptics {
    fn default() -> Self {
        Self {
            radius_m: 2.25e-6,
            wavelength_m: 680e-9,
            medium_index: 1.33,
            numerical_aperture: 1.2,
            magnification: 60.0,
            pixel_pitch_m: 8e-6,
            contrast: 0.03,
            core_radius_m: 0.5e-6,
        }
    }
}

impl BeadOptics {
    /// Size of one pixel at the sample, m.
    pub fn sample_pixel_m(&self) -> f64 {
        self.pixel_pitch_m / self.magnification
    }

    /// Relative intensity modulation `I/I_bg − 1` at distance `rho_m` from the bead axis for a
    /// bead `defocus_m` from the focal plane (see module docs).
    pub fn modulation(&self, rho_m: f64, defocus_m: f64) -> f64 {
        let lambda = self.wavelength_m / self.medium_index;
        let z = if defocus_m.abs() < 0.2e-6 {
            0.2e-6f64.copysign(defocus_m)
        } else {
            defocus_m
        };
        let k = 2.0 * std::f64::consts::PI / lambda;
        let s = self.contrast * std::f64::consts::PI * self.radius_m * self.radius_m;
        let amp = 2.0 * s / (lambda * z.abs());
        let f = rho_m / (lambda * z.abs()); // local fringe frequency, 1/m
        let u = 2.0 * std::f64::consts::PI * f * self.core_radius_m;
        let bead = (-u * u / 8.0).exp();
        let f_cut = self.numerical_aperture / self.wavelength_m;
        let aperture = 1.0 / (1.0 + (f / f_cut).powi(8));
        let x = std::f64::consts::PI * f * self.sample_pixel_m();
        let pixel = if x.abs() < 1e-9 { 1.0 } else { x.sin() / x };
        amp * (k * rho_m * rho_m / (2.0 * z)).sin() * bead * aperture * pixel
    }

    /// The radial modulation profile sampled every `step_px` pixels out to `max_px`.
    pub fn radial_table(&self, defocus_m: f64, step_px: f64, max_px: f64) -> Vec<f64> {
        let n = (max_px / step_px).ceil() as usize + 2;
        let px = self.sample_pixel_m();
        (0..n)
            .map(|i| self.modulation(i as f64 * step_px * px, defocus_m))
            .collect()
    }
}

/// Camera sensor: background level, gain, read noise and bit depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor {
    /// Mean photo-electrons per background pixel per frame (default 10⁴).
    pub background_e: f64,
    /// Electrons per digital number (default 4: 10⁴ e⁻ ↦ 2500 DN of 4095).
    pub gain_e_per_dn: f64,
    /// Read noise, electrons rms (default 10).
    pub read_noise_e: f64,
    /// Output bits (8, 12 or 16; default 12).
    pub bit_depth: u8,
    /// No noise at all (for look-up tables and exact tests).
    pub noiseless: bool,
}

impl Default for Sensor {
    fn default() -> Self {
        Self {
            background_e: 1e4,
            gain_e_per_dn: 4.0,
            read_noise_e: 10.0,
            bit_depth: 12,
            noiseless: false,
        }
    }
}

/// What to draw: beads at (x px, y px, defocus m), ground truth of the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BeadScene {
    /// (column, row, defocus) of each bead.
    pub beads: Vec<(f64, f64, f64)>,
}

/// Radius (px) out to which a bead's rings are drawn.
pub const RENDER_RADIUS_PX: f64 = 48.0;
const TABLE_STEP_PX: f64 = 0.05;

/// Render one frame of `width`×`height` px.
#[allow(clippy::too_many_arguments)]
pub fn render(
    optics: &BeadOptics,
    sensor: &Sensor,
    width: usize,
    height: usize,
    scene: &BeadScene,
    index: u64,
    timestamp_s: f64,
    rng: &mut ImageRng,
) -> Frame {
    let mut expected = vec![sensor.background_e; width * height];
    for &(x, y, z) in &scene.beads {
        add_bead(
            optics,
            sensor.background_e,
            width,
            height,
            x,
            y,
            z,
            &mut expected,
        );
    }
    let max = ((1u32 << sensor.bit_depth) - 1) as f64;
    let read_var = sensor.read_noise_e * sensor.read_noise_e;
    let pixels = expected
        .iter()
        .map(|&e| {
            let electrons = if sensor.noiseless {
                e
            } else {
                // Shot and read noise are independent normals: one draw of their summed variance.
                let xi: f64 = rng.sample(StandardNormal);
                e + (e.max(0.0) + read_var).sqrt() * xi
            };
            (electrons / sensor.gain_e_per_dn).round().clamp(0.0, max) as u16
        })
        .collect();
    Frame {
        index,
        timestamp_s,
        width,
        height,
        bit_depth: sensor.bit_depth,
        pixels,
    }
}

/// Add one bead's expected electrons (background × modulation) into `expected`.
#[allow(clippy::too_many_arguments)]
fn add_bead(
    optics: &BeadOptics,
    background_e: f64,
    width: usize,
    height: usize,
    x: f64,
    y: f64,
    defocus_m: f64,
    expected: &mut [f64],
) {
    let table = optics.radial_table(defocus_m, TABLE_STEP_PX, RENDER_RADIUS_PX);
    let r = RENDER_RADIUS_PX;
    let c0 = (x - r).floor().max(0.0) as usize;
    let c1 = ((x + r).ceil() as usize).min(width.saturating_sub(1));
    let r0 = (y - r).floor().max(0.0) as usize;
    let r1 = ((y + r).ceil() as usize).min(height.saturating_sub(1));
    if x + r < 0.0 || y + r < 0.0 || c0 > c1 || r0 > r1 {
        return;
    }
    for row in r0..=r1 {
        let dy = row as f64 - y;
        for col in c0..=c1 {
            let dx = col as f64 - x;
            let rho = (dx * dx + dy * dy).sqrt();
            if rho >= r {
                continue;
            }
            let t = rho / TABLE_STEP_PX;
            let i = t as usize;
            let w = t - i as f64;
            let m = table[i] * (1.0 - w) + table[i + 1] * w;
            expected[row * width + col] += background_e * m;
        }
    }
}

/// A z-stack of one bead at (x, y) px, one frame per defocus, noiseless or not.
pub fn zstack(
    optics: &BeadOptics,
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
            render(optics, sensor, size, size, &scene, i as u64, 0.0, rng)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rings_follow_sqrt_n_lambda_z() {
        // Zero crossings of sin(kρ²/2z) at ρ_n = √(nλz): the first one at n = 1.
        let o = BeadOptics::default();
        let z = 5e-6;
        let lambda = o.wavelength_m / o.medium_index;
        let rho1 = (lambda * z).sqrt();
        assert!(o.modulation(rho1 * 0.99, z) > 0.0);
        assert!(o.modulation(rho1 * 1.01, z) < 0.0);
    }

    #[test]
    fn noiseless_frame_has_background_far_from_bead() {
        let o = BeadOptics::default();
        let s = Sensor {
            noiseless: true,
            ..Sensor::default()
        };
        let scene = BeadScene {
            beads: vec![(20.0, 20.0, 4e-6)],
        };
        let f = render(&o, &s, 200, 120, &scene, 0, 0.0, &mut seeded_rng(0));
        assert_eq!(f.get(110, 190), 2500);
        assert_ne!(f.get(20, 21), 2500);
    }

    #[test]
    fn shot_noise_has_poisson_variance() {
        let o = BeadOptics::default();
        let s = Sensor {
            gain_e_per_dn: 1.0,
            read_noise_e: 0.0,
            bit_depth: 16,
            ..Sensor::default()
        };
        let f = render(
            &o,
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
        // 65536 samples: the variance's relative standard error is √(2/n) ≈ 0.6%.
        assert!((mean - 1e4).abs() < 2.0, "{mean}");
        assert!((var / 1e4 - 1.0).abs() < 0.03, "{var}");
    }

    #[test]
    fn same_seed_same_frame() {
        let o = BeadOptics::default();
        let scene = BeadScene {
            beads: vec![(30.2, 28.7, 3e-6)],
        };
        let a = render(
            &o,
            &Sensor::default(),
            64,
            64,
            &scene,
            0,
            0.0,
            &mut seeded_rng(9),
        );
        let b = render(
            &o,
            &Sensor::default(),
            64,
            64,
            &scene,
            0,
            0.0,
            &mut seeded_rng(9),
        );
        assert_eq!(a, b);
    }
}
