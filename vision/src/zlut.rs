//! Axial position by matching the bead's radial profile against a z look-up table.
//!
//! **Why radial profiles.** The off-focus image of a sphere is radially symmetric, so its whole
//! z-information sits in the radial profile; averaging each ring over its ~2πr pixels raises the
//! signal-to-noise ratio by that factor and makes the match independent of the sub-pixel x-y
//! (the profile is taken about the registered centre). The full 2-D model would cost ~50× more
//! per frame for no extra information on a symmetric bead.
//!
//! **Profile.** Pixels within `n_bins · bin_px` of the centre are split linearly between the two
//! nearest radial bins (no binning staircase). A bin at radius r averages ~2πr·Δr pixels, so its
//! noise variance falls as 1/r: the bin means are weighted by √r (the least-squares match is
//! then the maximum-likelihood one), and bins inside 2 px, which hold too few pixels to be
//! reliable and depend on the sub-pixel position, are left out (weight 0). Each profile is
//! normalised to zero mean and unit norm, which removes illumination level and gain.
//!
//! **Match.** The squared distance to every table entry, its minimum, and the parabola through
//! the minimum and its neighbours (sub-step z, as in 001's optimal matching [31]). A minimum at
//! the first or last entry means the bead is outside the table: `None`, never an extrapolation.

use magservo_core::Frame;

use crate::VisionError;

/// Radial profile of the frame about (x, y) px: `n_bins` bins of `bin_px` px, normalised
/// (zero mean, unit norm). `None` when the disc leaves the frame or the profile is flat.
pub fn radial_profile(
    frame: &Frame,
    x: f64,
    y: f64,
    n_bins: usize,
    bin_px: f64,
) -> Option<Vec<f64>> {
    let r_max = n_bins as f64 * bin_px;
    let c0 = (x - r_max).floor();
    let r0 = (y - r_max).floor();
    let c1 = (x + r_max).ceil();
    let r1 = (y + r_max).ceil();
    if c0 < 0.0 || r0 < 0.0 || c1 >= frame.width as f64 || r1 >= frame.height as f64 {
        return None;
    }
    let mut sum = vec![0.0; n_bins + 1];
    let mut wsum = vec![0.0; n_bins + 1];
    for row in r0 as usize..=r1 as usize {
        let dy = row as f64 - y;
        for col in c0 as usize..=c1 as usize {
            let dx = col as f64 - x;
            let t = (dx * dx + dy * dy).sqrt() / bin_px;
            if t >= n_bins as f64 {
                continue;
            }
            let i = t as usize;
            let w = t - i as f64;
            let v = frame.pixels[row * frame.width + col] as f64;
            sum[i] += v * (1.0 - w);
            wsum[i] += 1.0 - w;
            sum[i + 1] += v * w;
            wsum[i + 1] += w;
        }
    }
    let mut p: Vec<f64> = (0..n_bins)
        .map(|i| {
            let r = i as f64 * bin_px;
            if r < MIN_RADIUS_PX || wsum[i] <= 0.0 {
                0.0
            } else {
                sum[i] / wsum[i] * r.sqrt()
            }
        })
        .collect();
    // Zero mean over the used bins only, then unit norm.
    let used: Vec<usize> = (0..n_bins)
        .filter(|&i| i as f64 * bin_px >= MIN_RADIUS_PX)
        .collect();
    if used.is_empty() {
        return None;
    }
    let m = used.iter().map(|&i| p[i]).sum::<f64>() / used.len() as f64;
    used.iter().for_each(|&i| p[i] -= m);
    normalise(&mut p).then_some(p)
}

/// Bins closer to the centre than this are left out of the profile, px.
pub const MIN_RADIUS_PX: f64 = 2.0;

fn normalise(p: &mut [f64]) -> bool {
    let n = p.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n <= 0.0 || !n.is_finite() {
        return false;
    }
    p.iter_mut().for_each(|v| *v /= n);
    true
}

/// Result of matching a profile against the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZMatch {
    /// Defocus, m; `None` outside the table's range.
    pub z_m: Option<f64>,
    /// Correlation of the profile with the best entry, in [−1, 1].
    pub quality: f64,
}

/// A z look-up table: normalised radial profiles at strictly increasing z.
#[derive(Debug, Clone, PartialEq)]
pub struct ZLut {
    z_m: Vec<f64>,
    profiles: Vec<Vec<f64>>,
    bin_px: f64,
}

impl ZLut {
    /// A validated table: at least 3 entries, strictly increasing z, equal-length finite profiles.
    pub fn new(
        z_m: Vec<f64>,
        mut profiles: Vec<Vec<f64>>,
        bin_px: f64,
    ) -> Result<Self, VisionError> {
        let bad = |s: String| Err(VisionError::BadLut(s));
        if z_m.len() < 3 || z_m.len() != profiles.len() {
            return bad(format!(
                "{} z values for {} profiles (need >= 3)",
                z_m.len(),
                profiles.len()
            ));
        }
        if let Some(i) = z_m.windows(2).position(|w| w[1].is_nan() || w[1] <= w[0]) {
            return bad(format!("z is not strictly increasing at entry {}", i + 1));
        }
        let n = profiles[0].len();
        for (i, p) in profiles.iter_mut().enumerate() {
            if p.len() != n || p.iter().any(|v| !v.is_finite()) || !normalise(p) {
                return bad(format!(
                    "profile {i} has the wrong length, a NaN, or is flat"
                ));
            }
        }
        if bin_px.is_nan() || bin_px <= 0.0 {
            return bad(format!("bin size {bin_px} px"));
        }
        Ok(Self {
            z_m,
            profiles,
            bin_px,
        })
    }

    /// Build a table from a z-stack: frame i shows the bead at defocus `z_m[i]`, at (about)
    /// (x, y) px; each frame's centre is registered first.
    pub fn from_stack(
        frames: &[Frame],
        z_m: &[f64],
        x: f64,
        y: f64,
        n_bins: usize,
        bin_px: f64,
    ) -> Result<Self, VisionError> {
        if frames.len() != z_m.len() {
            return Err(VisionError::BadLut(format!(
                "{} frames for {} z values",
                frames.len(),
                z_m.len()
            )));
        }
        let half = (n_bins as f64 * bin_px).ceil() as usize;
        let profiles = frames
            .iter()
            .map(|f| {
                let (cx, cy) = crate::xy::symmetric_centre(f, x, y, half).ok_or_else(|| {
                    VisionError::BadLut(format!(
                        "z-stack frame {}: bead window leaves the frame",
                        f.index
                    ))
                })?;
                radial_profile(f, cx, cy, n_bins, bin_px).ok_or_else(|| {
                    VisionError::BadLut(format!("z-stack frame {}: no profile", f.index))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Self::new(z_m.to_vec(), profiles, bin_px)
    }

    /// Normalised profile of entry `i`.
    pub fn profile(&self, i: usize) -> &[f64] {
        &self.profiles[i]
    }
    /// The z of every entry, m.
    pub fn z_values_m(&self) -> &[f64] {
        &self.z_m
    }
    /// Number of radial bins.
    pub fn n_bins(&self) -> usize {
        self.profiles[0].len()
    }
    /// Radial bin width, px.
    pub fn bin_px(&self) -> f64 {
        self.bin_px
    }
    /// (first, last) z of the table, m.
    pub fn range_m(&self) -> (f64, f64) {
        (self.z_m[0], self.z_m[self.z_m.len() - 1])
    }

    /// Match a normalised profile (from [`radial_profile`] with this table's bins).
    pub fn match_profile(&self, profile: &[f64]) -> ZMatch {
        let d2: Vec<f64> = self
            .profiles
            .iter()
            .map(|q| q.iter().zip(profile).map(|(a, b)| (a - b) * (a - b)).sum())
            .collect();
        let (k, &best) = d2
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &f64::INFINITY));
        // Both unit vectors: |a − b|² = 2 − 2 a·b.
        let quality = 1.0 - best / 2.0;
        if k == 0 || k == d2.len() - 1 {
            return ZMatch { z_m: None, quality };
        }
        let (l, c, r) = (d2[k - 1], d2[k], d2[k + 1]);
        let denom = l - 2.0 * c + r;
        let frac = if denom > 0.0 {
            (0.5 * (l - r) / denom).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        // Non-uniform steps: interpolate z along the fractional index.
        let z = if frac >= 0.0 {
            self.z_m[k] + frac * (self.z_m[k + 1] - self.z_m[k])
        } else {
            self.z_m[k] + frac * (self.z_m[k] - self.z_m[k - 1])
        };
        ZMatch {
            z_m: Some(z),
            quality,
        }
    }

    /// Profile the frame about (x, y) and match it. `None` when the disc leaves the frame.
    pub fn locate_z(&self, frame: &Frame, x: f64, y: f64) -> Option<ZMatch> {
        radial_profile(frame, x, y, self.n_bins(), self.bin_px).map(|p| self.match_profile(&p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use magservo_datasets::beads::{render, seeded_rng, zstack, BeadOptics, BeadScene, Sensor};

    fn lut() -> ZLut {
        let z: Vec<f64> = (0..41).map(|i| 3e-6 + i as f64 * 100e-9).collect();
        let s = Sensor {
            noiseless: true,
            bit_depth: 16,
            gain_e_per_dn: 0.25,
            ..Sensor::default()
        };
        let stack = zstack(
            &BeadOptics::default(),
            &s,
            64,
            32.0,
            32.0,
            &z,
            &mut seeded_rng(0),
        );
        ZLut::from_stack(&stack, &z, 32.0, 32.0, 40, 0.5).unwrap()
    }

    #[test]
    fn between_steps_and_off_grid_xy() {
        let lut = lut();
        let s = Sensor {
            noiseless: true,
            bit_depth: 16,
            gain_e_per_dn: 0.25,
            ..Sensor::default()
        };
        for z in [4.03e-6, 5.55e-6, 6.21e-6] {
            let scene = BeadScene {
                beads: vec![(40.37, 36.81, z)],
            };
            let f = render(
                &BeadOptics::default(),
                &s,
                80,
                72,
                &scene,
                0,
                0.0,
                &mut seeded_rng(0),
            );
            let (x, y) = crate::xy::symmetric_centre(&f, 40.0, 37.0, 20).unwrap();
            let m = lut.locate_z(&f, x, y).unwrap();
            let got = m.z_m.unwrap();
            // Parabolic interpolation between 100 nm entries of a smooth profile: a few nm.
            assert!((got - z).abs() < 5e-9, "z {z} got {got}");
            assert!(m.quality > 0.999);
        }
    }

    #[test]
    fn outside_the_table_is_none() {
        let lut = lut();
        let s = Sensor {
            noiseless: true,
            ..Sensor::default()
        };
        let scene = BeadScene {
            beads: vec![(32.0, 32.0, 8e-6)],
        };
        let f = render(
            &BeadOptics::default(),
            &s,
            64,
            64,
            &scene,
            0,
            0.0,
            &mut seeded_rng(0),
        );
        assert_eq!(lut.locate_z(&f, 32.0, 32.0).unwrap().z_m, None);
    }

    #[test]
    fn rejects_non_monotonic_z() {
        let p = vec![vec![1.0, 0.0, -1.0]; 3];
        assert!(ZLut::new(vec![0.0, 2.0, 1.0], p.clone(), 1.0).is_err());
        assert!(ZLut::new(vec![0.0, 1.0, 2.0], p, 1.0).is_ok());
    }
}
