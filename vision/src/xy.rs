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
//! the estimate carries no interpolation bias (the idea of 001's continuous registration [30],
//! with the bead's own mirror image as the template).

use magservo_core::Frame;

const MAX_ITER: usize = 6;
const TOL_PX: f64 = 1e-4;
const SEARCH: i64 = 6;

/// Bilinear sample of the frame at (x, y); `None` outside.
#[inline]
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

/// Column and row profiles of the (2h+1)² window centred at (x, y), mean removed.
fn profiles(frame: &Frame, x: f64, y: f64, half: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = 2 * half + 1;
    let h = half as f64;
    let mut col = vec![0.0; n];
    let mut row = vec![0.0; n];
    for (i, r) in row.iter_mut().enumerate() {
        let yy = y - h + i as f64;
        for (j, c) in col.iter_mut().enumerate() {
            let v = bilinear(frame, x - h + j as f64, yy)?;
            *c += v;
            *r += v;
        }
    }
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
    let (mut x, mut y) = (x0, y0);
    for _ in 0..MAX_ITER {
        let (col, row) = profiles(frame, x, y, half)?;
        let dx = mirror_offset(&col)?;
        let dy = mirror_offset(&row)?;
        x += dx;
        y += dy;
        if dx.abs() < TOL_PX && dy.abs() < TOL_PX {
            break;
        }
    }
    Some((x, y))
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
    fn window_outside_is_none() {
        let f = Frame::new(0, 0.0, 30, 30, 12, vec![100; 900]).unwrap();
        assert!(symmetric_centre(&f, 5.0, 5.0, 10).is_none());
    }
}
