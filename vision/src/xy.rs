//! Coarse sub-pixel lateral position by mirror registration of the ROI's profiles (~0.01 px;
//! the coarse step before [`crate::register`]'s continuous registration).
//!
//! A bead image is radially symmetric about its centre, so the column profile
//! `p(j) = Σ_i I(y₀+i, x₀+j)` over a square window centred at `x₀` is symmetric about the bead's
//! offset δ: `p(j) = f(j − δ)`. Registering `p` against its mirror `p(−j)` — the cross-correlation
//! `C(s) = Σ_j p(j) p(s − j)` peaks at `s = 2δ` — gives δ; the parabola through the peak and its
//! neighbours gives it to sub-pixel. Because the parabola is biased unless the peak is centred,
//! the window is moved to the new estimate and re-sampled bilinearly, and the registration
//! repeated until δ is below 10⁻⁴ px: at convergence the window is symmetric about the bead and
//! the estimate carries no interpolation bias (the idea of 001's continuous registration \[30\],
//! with the bead's own mirror image as the template).

use magservo_core::Frame;

const MAX_ITER: usize = 6;
const TOL_PX: f64 = 1e-4;
const SEARCH: i64 = 6;

/// Bilinear sample of the frame at (x, y); `None` outside (the definition [`profiles`]
/// implements with sums).
#[cfg(test)]
fn bilinear(frame: &Frame, x: f64, y: f64) -> Option<f64> {
    if x < 0.0 || y < 0.0 {
        return None;
    }
    let (c, r) = (x.floor() as usize, y.floor() as usize);
    if c + 1 >= frame.width || r + 1 >= frame.height {
        return None;
    }
    let (fx, fy) = (x - c as f64, y - r as f64);
    let w = frame.width;
    let p = &frame.pixels;
    let i = r * w + c;
    let top = p[i] as f64 * (1.0 - fx) + p[i + 1] as f64 * fx;
    let bot = p[i + w] as f64 * (1.0 - fx) + p[i + w + 1] as f64 * fx;
    Some(top * (1.0 - fy) + bot * fy)
}

/// Column and row profiles of the (2h+1)² window centred at (x, y), bilinearly re-sampled,
/// mean removed.
///
/// The bilinear samples are separable in the profile sums: with the window's first sample at
/// pixel (r, c) + (fy, fx), the column profile is
/// `(1−fy)[(1−fx)·top(j) + fx·top(j+1)] + fy[(1−fx)·bot(j) + fx·bot(j+1)]` with `top`/`bot` the
/// column sums over rows r..r+n−1 / r+1..r+n (and likewise for rows), so one pass of integer
/// sums over the (n+1)² pixels gives the same profiles as n² bilinear samples.
fn profiles(frame: &Frame, x: f64, y: f64, half: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = 2 * half + 1;
    let (x0, y0) = (x - half as f64, y - half as f64);
    if !(x0 >= 0.0 && y0 >= 0.0) {
        return None;
    }
    let (c, r) = (x0.floor() as usize, y0.floor() as usize);
    if c + n >= frame.width || r + n >= frame.height {
        return None;
    }
    let (fx, fy) = (x0 - c as f64, y0 - r as f64);
    // top/bot: column sums over rows r..r+n−1 and r+1..r+n; left/right: row sums over columns
    // c..c+n−1 and c+1..c+n (j, i = 0..=n).
    let mut colsum = vec![0u64; n + 1];
    let mut first_row = vec![0u64; n + 1];
    let mut left = vec![0u64; n + 1];
    let mut right = vec![0u64; n + 1];
    for i in 0..=n {
        let line = &frame.pixels[(r + i) * frame.width + c..(r + i) * frame.width + c + n + 1];
        let mut sum = 0u64;
        for (acc, &p) in colsum.iter_mut().zip(line) {
            *acc += p as u64;
            sum += p as u64;
        }
        left[i] = sum - line[n] as u64;
        right[i] = sum - line[0] as u64;
        if i == 0 {
            first_row
                .iter_mut()
                .zip(line)
                .for_each(|(a, &p)| *a = p as u64);
        }
    }
    let last = &frame.pixels[(r + n) * frame.width + c..(r + n) * frame.width + c + n + 1];
    let top: Vec<f64> = colsum
        .iter()
        .zip(last)
        .map(|(&s, &p)| (s - p as u64) as f64)
        .collect();
    let bot: Vec<f64> = colsum
        .iter()
        .zip(&first_row)
        .map(|(&s, &p)| (s - p) as f64)
        .collect();
    let mix = |a: &[f64], b: &[f64], f: f64, g: f64, k: usize| {
        (1.0 - g) * ((1.0 - f) * a[k] + f * a[k + 1]) + g * ((1.0 - f) * b[k] + f * b[k + 1])
    };
    let (left, right): (Vec<f64>, Vec<f64>) = (
        left.iter().map(|&v| v as f64).collect(),
        right.iter().map(|&v| v as f64).collect(),
    );
    let mut col: Vec<f64> = (0..n).map(|j| mix(&top, &bot, fx, fy, j)).collect();
    // Row i: (1−fx)[(1−fy) L(i) + fy L(i+1)] + fx[(1−fy) R(i) + fy R(i+1)].
    let mut row: Vec<f64> = (0..n).map(|i| mix(&left, &right, fy, fx, i)).collect();
    for p in [&mut col, &mut row] {
        let m = p.iter().sum::<f64>() / n as f64;
        p.iter_mut().for_each(|v| *v -= m);
    }
    Some((col, row))
}

/// Offset of the symmetry centre of `p` from its middle, px, by mirror correlation.
fn mirror_offset(p: &[f64]) -> Option<f64> {
    let n = p.len() as i64;
    let mid = (n - 1) / 2;
    // C(s) = Σ_j p(mid + j) p(mid + s − j) over j where both indices are valid.
    let corr = |s: i64| -> f64 {
        let mut acc = 0.0;
        for a in 0..n {
            let b = 2 * mid + s - a;
            if (0..n).contains(&b) {
                acc += p[a as usize] * p[b as usize];
            }
        }
        acc
    };
    let cs: Vec<f64> = (-SEARCH..=SEARCH).map(corr).collect();
    let (k, _) = cs.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if k == 0 || k == cs.len() - 1 {
        return Some((k as i64 - SEARCH) as f64 / 2.0);
    }
    let (l, c, r) = (cs[k - 1], cs[k], cs[k + 1]);
    let denom = l - 2.0 * c + r;
    let frac = if denom.abs() > 0.0 {
        0.5 * (l - r) / denom
    } else {
        0.0
    };
    Some(((k as i64 - SEARCH) as f64 + frac) / 2.0)
}

/// Sub-pixel bead centre (x, y) in px near the guess (x0, y0), window half-size `half` px.
/// `None` when the window leaves the frame.
pub fn symmetric_centre(frame: &Frame, x0: f64, y0: f64, half: usize) -> Option<(f64, f64)> {
    symmetric_centre_within(frame, x0, y0, half, TOL_PX)
}

/// [`symmetric_centre`], iterating until a correction is below `tol_px` (the coarse locator
/// needs ~0.01 px, not the 10⁻⁴ px of the default).
pub fn symmetric_centre_within(
    frame: &Frame,
    x0: f64,
    y0: f64,
    half: usize,
    tol_px: f64,
) -> Option<(f64, f64)> {
    let (mut x, mut y) = (x0, y0);
    for _ in 0..MAX_ITER {
        let (col, row) = profiles(frame, x, y, half)?;
        let dx = mirror_offset(&col)?;
        let dy = mirror_offset(&row)?;
        x += dx;
        y += dy;
        if dx.abs() < tol_px && dy.abs() < tol_px {
            break;
        }
    }
    Some((x, y))
}

/// Point asymmetry of the frame about (x, y) over the disc of `radius` px:
/// `Σ (I(p) − I(p′))² / Σ ((I(p) − m)² + (I(p′) − m)²)` over the pixel pairs p, p′ mirrored
/// through the centre (rounded to the nearest half pixel, so that the pairs are whole pixels),
/// m their mean, over every `stride`-th row and column of the disc: 0 for a centrosymmetric
/// pattern, about 1 for an unrelated one. A bead's image is centrosymmetric about its centre
/// whatever the illumination's polarisation (|E|² is even under r → −r for a sphere), so this
/// tells its centre from a ring's crest, about which a 1-D profile is mirror-symmetric too.
/// `None` when the disc leaves the frame or is flat.
pub fn point_asymmetry(frame: &Frame, x: f64, y: f64, radius: usize, stride: usize) -> Option<f64> {
    let (sx, sy) = ((2.0 * x).round() as i64, (2.0 * y).round() as i64);
    let r = radius as i64;
    // The pairs (px, py) and (sx − px, sy − py): both inside the frame for |p − c| ≤ r.
    let (lo_x, hi_x) = ((sx - 2 * r).div_euclid(2), (sx + 2 * r + 1).div_euclid(2));
    let (lo_y, hi_y) = ((sy - 2 * r).div_euclid(2), (sy + 2 * r + 1).div_euclid(2));
    if lo_x < 0 || lo_y < 0 || hi_x >= frame.width as i64 || hi_y >= frame.height as i64 {
        return None;
    }
    let at = |c: i64, row: i64| frame.pixels[row as usize * frame.width + c as usize] as f64;
    let r2 = (2 * r) * (2 * r);
    let (mut diff, mut sum, mut sum2, mut n) = (0.0, 0.0, 0.0, 0usize);
    // Each pair once, from its upper half (dy ≤ 0, so rows up to the centre's).
    for py in (lo_y..=sy.div_euclid(2)).step_by(stride.max(1)) {
        let dy = 2 * py - sy;
        for px in (lo_x..=hi_x).step_by(stride.max(1)) {
            let dx = 2 * px - sx;
            // The half plane dy < 0, or dy = 0 and dx < 0.
            if dx * dx + dy * dy > r2 || dy > 0 || (dy == 0 && dx >= 0) {
                continue;
            }
            let (a, b) = (at(px, py), at(sx - px, sy - py));
            diff += (a - b) * (a - b);
            sum += a + b;
            sum2 += a * a + b * b;
            n += 2;
        }
    }
    if n == 0 {
        return None;
    }
    let var = sum2 - sum * sum / n as f64;
    (var > 0.0).then(|| diff / var)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magservo_datasets::beads::{render, seeded_rng, BeadModel, BeadOptics, BeadScene, Sensor};

    #[test]
    fn noiseless_sub_pixel_offsets_are_recovered() {
        let noiseless = Sensor {
            noiseless: true,
            bit_depth: 16,
            gain_e_per_dn: 1.0,
            ..Sensor::default()
        };
        let model = BeadModel::new(&BeadOptics::default()).unwrap();
        for (x, y) in [(50.0, 44.0), (50.25, 44.5), (49.9, 44.13), (50.45, 43.61)] {
            let scene = BeadScene {
                beads: vec![(x, y, -5e-6)],
            };
            let f = render(
                &model,
                &noiseless,
                100,
                90,
                &scene,
                0,
                0.0,
                &mut seeded_rng(0),
            );
            let (ex, ey) = symmetric_centre(&f, 51.0, 43.0, 24).unwrap();
            // Bilinear re-sampling is a slightly asymmetric kernel away from half and whole
            // pixels, and the 49 px window cuts the physical model's wide rings: measured up
            // to 0.012 px. This is the coarse step only; it must land well inside the
            // Gauss–Newton registration's basin (crate::register, which does the precise
            // work), for which 0.05 px is ample.
            assert!(
                (ex - x).abs() < 0.05 && (ey - y).abs() < 0.05,
                "{ex},{ey} vs {x},{y}"
            );
        }
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn profiles_equal_the_sums_of_bilinear_samples() {
        let (w, h) = (40, 36);
        let pixels: Vec<u16> = (0..w * h).map(|i| ((i * 7919) % 4093) as u16).collect();
        let f = Frame::new(0, 0.0, w, h, 12, pixels).unwrap();
        for (x, y) in [(20.0, 18.0), (19.37, 17.81), (14.02, 20.99)] {
            let half = 9;
            let (col, row) = profiles(&f, x, y, half).unwrap();
            let n = 2 * half + 1;
            let hh = half as f64;
            let mut c2 = vec![0.0; n];
            let mut r2 = vec![0.0; n];
            for i in 0..n {
                for j in 0..n {
                    let v = bilinear(&f, x - hh + j as f64, y - hh + i as f64).unwrap();
                    c2[j] += v;
                    r2[i] += v;
                }
            }
            for p in [&mut c2, &mut r2] {
                let m = p.iter().sum::<f64>() / n as f64;
                p.iter_mut().for_each(|v| *v -= m);
            }
            for k in 0..n {
                assert!((col[k] - c2[k]).abs() < 1e-6 && (row[k] - r2[k]).abs() < 1e-6);
            }
        }
        // The window's edge: both definitions refuse the same centres.
        assert!(profiles(&f, 9.0, 18.0, 9).is_some() && bilinear(&f, 0.0, 9.0).is_some());
        assert!(profiles(&f, 29.9, 18.0, 9).is_some() && bilinear(&f, 38.9, 9.0).is_some());
        assert!(profiles(&f, 30.0, 18.0, 9).is_none() && bilinear(&f, 39.0, 9.0).is_none());
    }

    #[test]
    fn window_outside_is_none() {
        let f = Frame::new(0, 0.0, 30, 30, 12, vec![100; 900]).unwrap();
        assert!(symmetric_centre(&f, 5.0, 5.0, 10).is_none());
    }
}
