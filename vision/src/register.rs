//! Continuous image registration of a bead ROI against the bead's own radial model (001 II.B,
//! its ref. \[30\]), and the radial profile for z, in one pass over the pixels.
//!
//! **Model.** Near its centre `c` the ROI is `I(p) ≈ b + a·T(|p − c|)`: a background `b`, a gain
//! `a` and the bead's radial template `T` (from the z look-up table at the bead's z, so the
//! template is noise-free). `T` is continuous — Catmull–Rom through the table's bins, tabulated
//! every 0.05 px with its derivative — so the fit can move by any fraction of a pixel without
//! re-sampling the image: the image pixels are used as they are, which is what removes the
//! interpolation bias of re-sampling registration.
//!
//! **Estimator.** Gauss–Newton on `(c_x, c_y, a, b)` for the least-squares error
//! `Σ_p (I(p) − b − a T(|p − c|))²` over the disc `|p − c| < R`. With Gaussian noise of constant
//! variance this is the maximum-likelihood estimate; with shot noise the variance follows the
//! intensity, and the unweighted fit loses a little efficiency against the Cramér–Rao bound
//! (measured in the tests). Because `T` is radially symmetric, the error is symmetric under
//! point reflection about the true centre, so the fit is unbiased whatever the template's shape
//! error; what is left is the pixel grid's sampling, small for band-limited images (the
//! objective's pupil cuts the intensity spectrum at `2 NA/λ`, below the 60x pixel's Nyquist
//! frequency).
//!
//! **Profile.** The same pass fits the radial profile about `c` as a cubic B-spline in r
//! (knots every `bin_px`, even through the centre) by least squares over the disc's pixels. A
//! bin mean would depend on where the pixels happen to fall in each bin, which moves with
//! the sub-pixel centre and, through the template, biased x-y by 0.002 px and z by 0.5 nm
//! (measured); the spline fit is exact for any profile in its space wherever the pixels are.

use magservo_core::Frame;

/// Step of the fine template tables, px.
pub const TEMPLATE_STEP_PX: f64 = 0.05;

/// A continuous radial template `T(r)` and its derivative, tabulated finely.
#[derive(Debug, Clone, PartialEq)]
pub struct Template {
    /// Per entry j: T, T', and the fit weight (1 inside, a raised-cosine taper to 0 over the
    /// outer [`TAPER_PX`]), each with its increment to entry j+1, interleaved so that one
    /// lookup reads one cache line.
    pub(crate) lut: Vec<[f64; 6]>,
    r_max_px: f64,
}

/// Width of the fit weight's taper at the disc's edge, px. Without it pixels would enter and
/// leave the fit with full weight as the centre moves, and the template's small shape error
/// would turn that into a bias.
pub const TAPER_PX: f64 = 8.0;

impl Template {
    /// From profile values `bins[i]` at radius `i · bin_px`: the cubic spline through them
    /// (even in r, so smooth through the centre), tabulated with its derivative.
    pub fn from_bins(bins: &[f64], bin_px: f64) -> Self {
        let n = bins.len();
        let r_max_px = (n as f64 - 1.0) * bin_px;
        let c = interpolating_coefficients(bins);
        let m = (r_max_px / TEMPLATE_STEP_PX).ceil() as usize + 2;
        let mut t = Vec::with_capacity(m);
        let mut d = Vec::with_capacity(m);
        let mut wt = Vec::with_capacity(m);
        let taper = TAPER_PX.min(0.5 * r_max_px);
        for j in 0..m {
            let r = j as f64 * TEMPLATE_STEP_PX;
            let (v, dv) = spline_eval(&c, r / bin_px);
            t.push(v);
            d.push(dv / bin_px);
            let e = ((r - (r_max_px - taper)) / taper).clamp(0.0, 1.0);
            wt.push(0.5 * (1.0 + (std::f64::consts::PI * e).cos()));
        }
        // g = T'(r)/r, smooth through the centre (T is even): g(0) is taken from the first
        // step (its error is O(step²) there and the pixel at r = 0 has no position lever).
        let mut g: Vec<f64> = (0..m)
            .map(|j| {
                let r = j as f64 * TEMPLATE_STEP_PX;
                if j == 0 {
                    0.0
                } else {
                    d[j] / r
                }
            })
            .collect();
        if m > 1 {
            g[0] = g[1];
        }
        Self {
            lut: interleave(&t, &g, &wt),
            r_max_px,
        }
    }

    /// The table with the fit weight divided by the shot-noise variance `background + gain·T`
    /// of each radius (one division per entry instead of one per pixel).
    fn weighted(&self, gain: f64, background: f64) -> Vec<[f64; 6]> {
        let t: Vec<f64> = self.lut.iter().map(|e| e[0]).collect();
        let g: Vec<f64> = self.lut.iter().map(|e| e[2]).collect();
        let w: Vec<f64> = self
            .lut
            .iter()
            .map(|e| e[4] / (background + gain * e[0]).max(1.0))
            .collect();
        interleave(&t, &g, &w)
    }

    /// Largest radius the template covers, px.
    pub fn r_max_px(&self) -> f64 {
        self.r_max_px
    }

    /// T(r).
    pub fn value(&self, r: f64) -> f64 {
        let s = r / TEMPLATE_STEP_PX;
        let i = (s as usize).min(self.lut.len() - 2);
        let w = s - i as f64;
        self.lut[i][0] + w * self.lut[i][1]
    }
}

/// Entries [t, Δt, g, Δg, w, Δw] (Δ: the increment to the next entry).
fn interleave(t: &[f64], g: &[f64], w: &[f64]) -> Vec<[f64; 6]> {
    let m = t.len();
    (0..m)
        .map(|j| {
            let k = (j + 1).min(m - 1);
            [t[j], t[k] - t[j], g[j], g[k] - g[j], w[j], w[k] - w[j]]
        })
        .collect()
}

/// Radial binning of a pass: `n_bins` bins of `bin_px`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bins {
    /// Number of bins.
    pub n: usize,
    /// Bin width, px.
    pub bin_px: f64,
}

/// Narrowest radial bin a table or pass accepts, px.
pub const MIN_BIN_PX: f64 = 0.05;
/// Widest radial bin, px.
pub const MAX_BIN_PX: f64 = 8.0;
/// Largest radius of a registered disc, px: bounds a pass's work and a template's tables
/// (one entry per [`TEMPLATE_STEP_PX`]).
pub const MAX_RADIUS_PX: f64 = 256.0;

impl Bins {
    /// Bins covering a disc of `radius_px` in steps of `bin_px`, checked: the bin width in
    /// [`MIN_BIN_PX`]..=[`MAX_BIN_PX`], the radius finite, at least four bins wide and at most
    /// [`MAX_RADIUS_PX`]. The error says which is out of range.
    pub fn for_radius(radius_px: f64, bin_px: f64) -> Result<Self, String> {
        if !(bin_px.is_finite() && (MIN_BIN_PX..=MAX_BIN_PX).contains(&bin_px)) {
            return Err(format!(
                "bin width {bin_px} px: must be {MIN_BIN_PX} to {MAX_BIN_PX} px"
            ));
        }
        let min_r = (4.0 * bin_px).max(4.0);
        if !(radius_px.is_finite() && (min_r..=MAX_RADIUS_PX).contains(&radius_px)) {
            return Err(format!(
                "disc radius {radius_px} px: must be {min_r} to {MAX_RADIUS_PX} px \
                 (at least four bins of {bin_px} px and 4 px)"
            ));
        }
        Ok(Self {
            n: (radius_px / bin_px).floor() as usize + 1,
            bin_px,
        })
    }

    /// Whether the bins are usable: at least two, widths and radius as [`Bins::for_radius`]
    /// allows. Passes on bins that are not return `None`.
    pub fn is_valid(&self) -> bool {
        self.n >= 2
            && self.bin_px.is_finite()
            && (MIN_BIN_PX..=MAX_BIN_PX).contains(&self.bin_px)
            && self.r_max_px() <= MAX_RADIUS_PX
    }

    /// Outer radius of the binned disc, px.
    pub fn r_max_px(&self) -> f64 {
        (self.n as f64 - 1.0) * self.bin_px
    }
}

/// What one pass over the disc yields.
#[derive(Debug, Clone, PartialEq)]
pub struct Pass {
    /// The radial profile: values at the knots `i · bin_px` of the least-squares cubic spline
    /// through the disc's pixels, DN.
    pub profile: Vec<f64>,
    /// Gauss–Newton step of the centre (dx, dy), px, with the fitted gain and background;
    /// `None` without a template or when the normal equations are singular.
    pub step: Option<Step>,
}

/// One Gauss–Newton step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Centre correction, px.
    pub dx: f64,
    /// Centre correction, px.
    pub dy: f64,
    /// Fitted gain `a` (of the template's units).
    pub gain: f64,
    /// Fitted background `b`, DN.
    pub background: f64,
    /// Residual rms of the fit, DN.
    pub residual_rms: f64,
}

/// One pass about centre (cx, cy): the radial profile in `bins` and, with a template, one
/// Gauss–Newton step with the gain and background `gain0`, `background0` linearised about.
/// `None` when the disc leaves the frame.
pub fn pass(
    frame: &Frame,
    cx: f64,
    cy: f64,
    bins: Bins,
    template: Option<&Template>,
) -> Option<Pass> {
    pass_weighted(frame, cx, cy, bins, template, None)
}

/// [`pass`] with shot-noise weights: with `model = (gain, background)` from an earlier pass
/// each pixel's weight in the registration is divided by its expected value
/// `background + gain·T(r)` (its Poisson variance, in DN), which makes the fit the
/// maximum-likelihood one for shot noise.
pub fn pass_weighted(
    frame: &Frame,
    cx: f64,
    cy: f64,
    bins: Bins,
    template: Option<&Template>,
    model: Option<(f64, f64)>,
) -> Option<Pass> {
    if !bins.is_valid() {
        return None;
    }
    let r_max = match template {
        Some(t) => bins.r_max_px().min(t.r_max_px()),
        None => bins.r_max_px(),
    };
    let disc = crate::kernel::Disc::new(frame, cx, cy, r_max)?;
    let n = bins.n;
    // Banded normal equations of the least-squares radial spline (upper band, width 4), in two
    // copies for even and odd columns: neighbouring pixels often hit the same knots, and one
    // copy would serialise their updates.
    let mut nm2 = vec![[0.0f64; 4]; 2 * n];
    let mut rhs2 = vec![0.0f64; 2 * n];
    let inv_bin = 1.0 / bins.bin_px;
    let inv_t = 1.0 / TEMPLATE_STEP_PX;
    // Normal equations of (a, b, cx, cy): J = [T, 1, −a T' dx/r, −a T' dy/r]; accumulated
    // without a (applied after), so one pass needs no gain guess.
    let mut s = [0.0f64; 15];
    let weighted;
    let table: &[[f64; 6]] = match (template, model) {
        (Some(tp), Some((a, b))) => {
            weighted = tp.weighted(a, b);
            &weighted
        }
        (Some(tp), None) => &tp.lut,
        (None, _) => &[],
    };
    disc.for_each(|col, dx, dy, r2, pix| {
        let r = r2.sqrt();
        let v = pix as f64;
        let base = (col & 1) * n;
        let (nm, rhs) = (&mut nm2[base..base + n], &mut rhs2[base..base + n]);
        let tb = r * inv_bin;
        let i = tb as usize;
        let bw = bspline_weights(tb - i as f64);
        if i >= 1 && i + 2 < n {
            let k0 = i - 1;
            let (nk, rk) = (&mut nm[k0..k0 + 4], &mut rhs[k0..k0 + 4]);
            for a in 0..4 {
                rk[a] += bw[a] * v;
                let row = &mut nk[a];
                for b in a..4 {
                    row[b - a] += bw[a] * bw[b];
                }
            }
        } else {
            // Near the centre (mirrored knots) and the edge (clamped): merge repeats.
            let mut idx = [0usize; 4];
            let mut wts = [0.0f64; 4];
            let mut m = 0;
            for (a, &wa) in bw.iter().enumerate() {
                let k = knot(i as i64 - 1 + a as i64, n);
                match idx[..m].iter().position(|&q| q == k) {
                    Some(p) => wts[p] += wa,
                    None => {
                        idx[m] = k;
                        wts[m] = wa;
                        m += 1;
                    }
                }
            }
            for a in 0..m {
                rhs[idx[a]] += wts[a] * v;
                for b in 0..m {
                    if idx[b] >= idx[a] {
                        nm[idx[a]][idx[b] - idx[a]] += wts[a] * wts[b];
                    }
                }
            }
        }
        if template.is_some() {
            let st = r * inv_t;
            let j = st as usize;
            let u = st - j as f64;
            let e = &table[j];
            let t = e[0] + u * e[1];
            let q = -(e[2] + u * e[3]);
            let wt = e[4] + u * e[5];
            // Position columns without the gain: −T'(r) (dx, dy)/r = −g(r) (dx, dy).
            let (gx, gy) = (q * dx, q * dy);
            let (wt_t, wgx, wgy, wv) = (wt * t, wt * gx, wt * gy, wt * v);
            s[0] += wt_t * t;
            s[1] += wt_t;
            s[2] += wt_t * gx;
            s[3] += wt_t * gy;
            s[4] += wt;
            s[5] += wgx;
            s[6] += wgy;
            s[7] += wgx * gx;
            s[8] += wgx * gy;
            s[9] += wgy * gy;
            s[10] += wv * t;
            s[11] += wv;
            s[12] += wv * gx;
            s[13] += wv * gy;
            s[14] += wv * v;
        }
    });
    let step = template.and_then(|_| solve_step(&s));
    let mut nm: Vec<[f64; 4]> = (0..n)
        .map(|k| {
            let (a, b) = (nm2[k], nm2[n + k]);
            [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]]
        })
        .collect();
    let mut rhs: Vec<f64> = (0..n).map(|k| rhs2[k] + rhs2[n + k]).collect();
    // A faint curvature penalty keeps knots with few pixels (the centre) determined.
    let scale = nm.iter().map(|r| r[0]).fold(0.0, f64::max).max(1e-12);
    let lambda = 1e-6 * scale;
    for k in 1..n.saturating_sub(1) {
        // λ (c_{k−1} − 2c_k + c_{k+1})².
        let ids = [k - 1, k, k + 1];
        let ws = [1.0, -2.0, 1.0];
        for a in 0..3 {
            for b in a..3 {
                nm[ids[a]][ids[b] - ids[a]] += lambda * ws[a] * ws[b];
            }
        }
    }
    let profile = if banded_solve(&mut nm, &mut rhs) {
        // Knot values of the fitted spline.
        (0..n)
            .map(|k| (rhs[knot(k as i64 - 1, n)] + 4.0 * rhs[k] + rhs[knot(k as i64 + 1, n)]) / 6.0)
            .collect()
    } else {
        vec![f64::NAN; n]
    };
    Some(Pass { profile, step })
}

/// A quick radial profile about (cx, cy): bin means at the knots `i · bin_px`, each pixel of
/// every `row_step`-th row split linearly between its two nearest knots. Cheaper than the
/// spline profile of [`pass`] (no normal matrix) but dependent on where the pixels fall (biased
/// z by ~0.5 nm, measured): the seed of a fit, not a measurement. Knots no pixel reaches take
/// their neighbour's value. `None` when the disc leaves the frame.
pub fn binned_profile(
    frame: &Frame,
    cx: f64,
    cy: f64,
    bins: Bins,
    row_step: usize,
) -> Option<Vec<f64>> {
    let mut disc = crate::kernel::Disc::new(frame, cx, cy, bins.r_max_px())?;
    disc.row_step = row_step.max(1);
    let n = bins.n;
    // Two copies, for even and odd columns: neighbouring pixels often fall in the same knots,
    // and one copy would make each update wait for the last.
    let mut sum = vec![0.0f64; 2 * (n + 1)];
    let mut wsum = vec![0.0f64; 2 * (n + 1)];
    let inv = 1.0 / bins.bin_px;
    disc.for_each(|col, _, _, r2, p| {
        let s = r2.sqrt() * inv;
        let k0 = (s as usize).min(n - 1);
        let u = s - k0 as f64;
        let k = k0 + (col & 1) * (n + 1);
        let v = p as f64;
        sum[k] += (1.0 - u) * v;
        wsum[k] += 1.0 - u;
        sum[k + 1] += u * v;
        wsum[k + 1] += u;
    });
    let mut out: Vec<Option<f64>> = (0..n)
        .map(|k| {
            let (s, w) = (sum[k] + sum[n + 1 + k], wsum[k] + wsum[n + 1 + k]);
            (w > 0.0).then(|| s / w)
        })
        .collect();
    let first = out.iter().position(|v| v.is_some())?;
    let mut last = out[first];
    for v in out.iter_mut() {
        match v {
            Some(x) => last = Some(*x),
            None => *v = last,
        }
    }
    Some(out.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

/// Cubic B-spline weights of the knots i−1, i, i+1, i+2 at fractional position u ∈ [0, 1).
#[inline]
fn bspline_weights(u: f64) -> [f64; 4] {
    // Multiplications by 1/6, not divisions (a division costs ~20 cycles in this hot loop).
    const SIXTH: f64 = 1.0 / 6.0;
    let v = 1.0 - u;
    let u2 = u * u;
    let u3 = u2 * u;
    [
        v * v * v * SIXTH,
        (0.5 * u3 - u2) + 4.0 * SIXTH,
        (-0.5 * u3 + 0.5 * u2 + 0.5 * u) + SIXTH,
        u3 * SIXTH,
    ]
}

/// Derivatives (per knot step) of [`bspline_weights`].
#[inline]
fn bspline_derivatives(u: f64) -> [f64; 4] {
    let v = 1.0 - u;
    [
        -0.5 * v * v,
        1.5 * u * u - 2.0 * u,
        -1.5 * u * u + u + 0.5,
        0.5 * u * u,
    ]
}

/// Coefficient index of knot k of an even spline on n knots: mirrored at r = 0, clamped at
/// the end.
#[inline]
fn knot(k: i64, n: usize) -> usize {
    (k.unsigned_abs() as usize).min(n - 1)
}

/// Value and derivative (per knot step) of the even spline with coefficients `c` at s = r/h.
fn spline_eval(c: &[f64], s: f64) -> (f64, f64) {
    let n = c.len();
    let i = s.floor() as i64;
    let u = s - i as f64;
    let w = bspline_weights(u);
    let dw = bspline_derivatives(u);
    let mut v = 0.0;
    let mut d = 0.0;
    for k in 0..4 {
        let ck = c[knot(i - 1 + k as i64, n)];
        v += w[k] * ck;
        d += dw[k] * ck;
    }
    (v, d)
}

/// Coefficients of the even cubic spline that interpolates `values` at the knots:
/// (c_{k−1} + 4c_k + c_{k+1})/6 = v_k with c_{−1} = c_1 and c_n = c_{n−1}.
fn interpolating_coefficients(values: &[f64]) -> Vec<f64> {
    let n = values.len();
    // The mirrored terms make the matrix non-symmetric in the first and last rows; solve the
    // normal equations of this square system instead (still banded, bandwidth 2).
    let mut m = vec![[0.0; 4]; n];
    let mut rhs = vec![0.0; n];
    for (k, &v) in values.iter().enumerate() {
        let mut row: Vec<(usize, f64)> = Vec::with_capacity(3);
        for (o, w) in [(-1i64, 1.0 / 6.0), (0, 4.0 / 6.0), (1, 1.0 / 6.0)] {
            let j = knot(k as i64 + o, n);
            match row.iter_mut().find(|(i, _)| *i == j) {
                Some(e) => e.1 += w,
                None => row.push((j, w)),
            }
        }
        for &(i, wi) in &row {
            rhs[i] += wi * v;
            for &(j, wj) in &row {
                if j >= i {
                    m[i][j - i] += wi * wj;
                }
            }
        }
    }
    if banded_solve(&mut m, &mut rhs) {
        rhs
    } else {
        values.to_vec()
    }
}

/// Solve the symmetric positive definite banded system `m x = b` in place (Cholesky; `m[i][d]`
/// is the entry (i, i+d), d ≤ 3). `false` when not positive definite.
fn banded_solve(m: &mut [[f64; 4]], b: &mut [f64]) -> bool {
    let n = b.len();
    // LDLᵀ-free Cholesky: m becomes the upper factor U with m = UᵀU.
    for i in 0..n {
        for k in i.saturating_sub(3)..i {
            let uki = m[k][i - k];
            for j in i..(k + 4).min(n) {
                m[i][j - i] -= uki * m[k][j - k];
            }
        }
        let d = m[i][0];
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        for v in m[i].iter_mut() {
            *v /= d;
        }
    }
    // Uᵀy = b, then Ux = y.
    for i in 0..n {
        for k in i.saturating_sub(3)..i {
            b[i] -= m[k][i - k] * b[k];
        }
        b[i] /= m[i][0];
    }
    for i in (0..n).rev() {
        for j in i + 1..(i + 4).min(n) {
            b[i] -= m[i][j - i] * b[j];
        }
        b[i] /= m[i][0];
    }
    true
}

/// Solve the Gauss–Newton normal equations accumulated by [`pass`].
fn solve_step(s: &[f64; 15]) -> Option<Step> {
    use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};
    // Linear part first: (a, b) from the template alone.
    let ab = Matrix2::new(s[0], s[1], s[1], s[4]).try_inverse()? * Vector2::new(s[10], s[11]);
    let (a, b) = (ab[0], ab[1]);
    // Full step about (a, b, c): residual e = v − b − aT; Jacobian [T, 1, a gx, a gy].
    let m = Matrix4::new(
        s[0],
        s[1],
        a * s[2],
        a * s[3],
        s[1],
        s[4],
        a * s[5],
        a * s[6],
        a * s[2],
        a * s[5],
        a * a * s[7],
        a * a * s[8],
        a * s[3],
        a * s[6],
        a * a * s[8],
        a * a * s[9],
    );
    // Jᵀe with e = v − b − aT: Σ J v − b Σ J − a Σ J T.
    let jv = Vector4::new(s[10], s[11], a * s[12], a * s[13]);
    let j1 = Vector4::new(s[1], s[4], a * s[5], a * s[6]);
    let jt = Vector4::new(s[0], s[1], a * s[2], a * s[3]);
    let rhs = jv - j1 * b - jt * a;
    let delta = m.try_inverse()? * rhs;
    // Residual of the linear fit: Σ(v − b − aT)².
    let e2 = s[14] + b * b * s[4] + a * a * s[0] - 2.0 * b * s[11] - 2.0 * a * s[10]
        + 2.0 * a * b * s[1];
    let n = s[4].max(1.0);
    // The centre moves opposite to the template's shift: T(|p − c − δ|) ≈ T − T'·(p−c)/r · δ,
    // so the column of δ is −aT'(dx, dy)/r = a(gx, gy) and δ is the correction of c.
    Some(Step {
        dx: delta[2],
        dy: delta[3],
        gain: a + delta[0],
        background: b + delta[1],
        residual_rms: (e2.max(0.0) / n).sqrt(),
    })
}

/// Fast coarse locator for the full frame: candidate bead centres, strongest first.
///
/// A bead's rings make the frame deviate from its background over a disc of tens of pixels.
/// The frame is reduced to 4×4-pixel blocks of mean absolute deviation from the frame's median,
/// smoothed over `radius_px`, and the local maxima above 3 times the median block deviation,
/// at least `2·radius_px` apart, are returned with their mirror-symmetry centre
/// ([`crate::xy::symmetric_centre`] over a ±`radius_px` window, within ~0.1 px) when the window
/// fits the frame.
pub fn find_beads(frame: &Frame, radius_px: f64, max_beads: usize) -> Vec<(f64, f64)> {
    const B: usize = 4;
    let (w, h) = (frame.width / B, frame.height / B);
    if w < 3 || h < 3 {
        return Vec::new();
    }
    // Every 29th pixel (~1000 of a 256x120 frame): the median to a fraction of a DN.
    let median = sample_median(&frame.pixels, 29);
    let mut blocks = vec![0.0; w * h];
    // Per block row: the pixels' absolute deviations summed down the B rows, then across.
    let mut dev = vec![0u32; w * B];
    for (by, out) in blocks.chunks_exact_mut(w).enumerate() {
        dev.fill(0);
        for row in by * B..(by + 1) * B {
            let line = &frame.pixels[row * frame.width..row * frame.width + w * B];
            for (d, &p) in dev.iter_mut().zip(line) {
                // |p − median| as two saturating differences (vectorises on plain SSE2).
                *d += (p.saturating_sub(median) | median.saturating_sub(p)) as u32;
            }
        }
        for (o, c) in out.iter_mut().zip(dev.chunks_exact(B)) {
            *o = c.iter().sum::<u32>() as f64;
        }
    }
    // Box smoothing over the bead's core (separable running sums).
    let rb = ((radius_px / B as f64).round() as usize).max(1);
    let smooth = box_blur(&box_blur_t(&blocks, w, h, rb), h, w, rb);
    let mut sorted = smooth.clone();
    let mid = sorted.len() / 2;
    let level = *sorted.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1;
    let threshold = 3.0 * level.max(1e-9);
    let mut peaks: Vec<(usize, f64)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = smooth[y * w + x];
            if v > threshold
                && (y.saturating_sub(1)..=(y + 1).min(h - 1)).all(|yy| {
                    (x.saturating_sub(1)..=(x + 1).min(w - 1)).all(|xx| smooth[yy * w + xx] <= v)
                })
            {
                peaks.push((y * w + x, v));
            }
        }
    }
    peaks.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut out: Vec<(f64, f64)> = Vec::new();
    let min_sep = 2.0 * radius_px;
    for (i, _) in peaks {
        let (x, y) = (
            (i % w) as f64 * B as f64 + (B as f64 - 1.0) / 2.0,
            (i / w) as f64 * B as f64 + (B as f64 - 1.0) / 2.0,
        );
        if out.iter().any(|&(a, b)| (a - x).hypot(b - y) < min_sep) {
            continue;
        }
        out.push(refine_centre(frame, x, y, radius_px));
        if out.len() == max_beads {
            break;
        }
    }
    out
}

/// The centre of the bead near the block peak (x, y): the mirror-symmetry centre of a ±r px
/// window (r = `radius_px`, within r of the peak) where the frame is nearly point-symmetric
/// about it over a disc of 2r (as large as fits the frame; asymmetry at most [`ASYMMETRIC`],
/// [`crate::xy::point_asymmetry`] over every other pixel). Otherwise the least asymmetric of
/// the ±1.5r and ±2r windows' centres, the peak, and the most symmetric point of a 1 px grid
/// over ±r about the peak, mirror-refined. The 1-D profiles are mirror-symmetric about a
/// ring's crest too, so a window can lock onto one a ring spacing away: in polarised
/// Lorenz–Mie holograms (128², r = 12) 15 of 200 frames came out 13 px off with the ±r
/// window alone.
fn refine_centre(frame: &Frame, x: f64, y: f64, radius_px: f64) -> (f64, f64) {
    use crate::xy::{point_asymmetry, symmetric_centre_within};
    let half = (radius_px as usize).max(4);
    let room = |(a, b): (f64, f64)| {
        let m = a
            .min(b)
            .min(frame.width as f64 - 1.0 - a)
            .min(frame.height as f64 - 1.0 - b);
        (m - 1.0).floor().max(0.0) as usize
    };
    let first = symmetric_centre_within(frame, x, y, half, 0.01)
        .filter(|&(a, b)| (a - x).hypot(b - y) < radius_px);
    // The disc every candidate is judged over: the largest about the peak and the first
    // centre that stays in the frame, up to 2r.
    let fits = room((x, y))
        .min(first.map_or(usize::MAX, room))
        .min(2 * half);
    if fits < 4 {
        return first.unwrap_or((x, y));
    }
    if let Some(c) = first {
        if point_asymmetry(frame, c.0, c.1, fits, 2).is_some_and(|a| a <= ASYMMETRIC) {
            return c;
        }
    }
    let mut cands: Vec<(f64, f64)> = vec![(x, y)];
    cands.extend(first);
    for h in [half * 3 / 2, 2 * half] {
        cands.extend(
            symmetric_centre_within(frame, x, y, h, 0.01)
                .filter(|&(a, b)| (a - x).hypot(b - y) < 2.0 * radius_px),
        );
    }
    let r = half as i64;
    let grid = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (x + dx as f64, y + dy as f64)))
        .filter(|&c| room(c) >= fits)
        .filter_map(|c| point_asymmetry(frame, c.0, c.1, fits, 2).map(|a| (c, a)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((g, _)) = grid {
        cands.push(g);
        cands.extend(symmetric_centre_within(frame, g.0, g.1, half, 0.01));
    }
    cands
        .into_iter()
        .filter(|&c| room(c) >= fits)
        .filter_map(|c| point_asymmetry(frame, c.0, c.1, fits, 1).map(|a| (c, a)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(first.unwrap_or((x, y)), |(c, _)| c)
}

/// Point asymmetry above which [`refine_centre`]'s candidates are searched again on a grid: a
/// bead's centre scores its noise share (≪ 0.5 for a bead that stands out of the background),
/// a point a ring spacing off about 1.
const ASYMMETRIC: f64 = 0.5;

/// Median of every `step`-th sample (the upper one of an even count), by a two-level
/// histogram: the high byte's bin, then the low byte within it.
fn sample_median(pixels: &[u16], step: usize) -> u16 {
    let n = pixels.len().div_ceil(step);
    let mid = n / 2;
    // Four interleaved histograms: most samples fall in one bin, and one histogram would make
    // every increment wait for the last.
    let mut hist4 = [[0u32; 256]; 4];
    let mut i = 0;
    while i < pixels.len() {
        hist4[(i / step) & 3][(pixels[i] >> 8) as usize] += 1;
        i += step;
    }
    let high: Vec<u32> = (0..256).map(|b| hist4.iter().map(|h| h[b]).sum()).collect();
    let mut below = 0usize;
    let mut bin = 0;
    for (b, &c) in high.iter().enumerate() {
        if below + c as usize > mid {
            bin = b;
            break;
        }
        below += c as usize;
    }
    let mut low = [0u32; 256];
    let mut i = 0;
    while i < pixels.len() {
        let p = pixels[i];
        if (p >> 8) as usize == bin {
            low[(p & 0xff) as usize] += 1;
        }
        i += step;
    }
    for (l, &c) in low.iter().enumerate() {
        if below + c as usize > mid {
            return ((bin << 8) | l) as u16;
        }
        below += c as usize;
    }
    (bin << 8) as u16
}

/// Horizontal running-box blur of a w×h image (radius r), output transposed (h×w → w rows).
fn box_blur_t(src: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        let line = &src[y * w..(y + 1) * w];
        let mut acc: f64 = line[..r.min(w)].iter().sum();
        for x in 0..w {
            if x + r < w {
                acc += line[x + r];
            }
            if x > r {
                acc -= line[x - r - 1];
            }
            out[x * h + y] = acc;
        }
    }
    out
}

/// Same on the transposed image, transposing back.
fn box_blur(src: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    box_blur_t(src, w, h, r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coarse_locator_finds_every_bead() {
        use magservo_datasets::beads::{
            render, seeded_rng, BeadModel, BeadOptics, BeadScene, Sensor,
        };
        let model = BeadModel::new(&BeadOptics::default()).unwrap();
        let beads = vec![
            (70.3, 60.8, -5e-6),
            (250.6, 90.2, -7e-6),
            (160.1, 150.4, -3e-6),
        ];
        let scene = BeadScene {
            beads: beads.clone(),
        };
        let f = render(
            &model,
            &Sensor::default(),
            320,
            200,
            &scene,
            0,
            0.0,
            &mut seeded_rng(2),
        );
        let found = find_beads(&f, 12.0, 5);
        assert_eq!(found.len(), 3, "{found:?}");
        for &(x, y, _) in &beads {
            // The mirror-symmetry refinement over a 25 px window lands within 0.12 px
            // (measured): well inside the registration's basin (it converges from 0.5 px off,
            // tests/accuracy.rs).
            let best = found
                .iter()
                .map(|&(a, b)| (a - x).hypot(b - y))
                .fold(f64::MAX, f64::min);
            assert!(
                best < 0.3,
                "bead at ({x}, {y}): nearest found {best} px away"
            );
        }
        // A flat frame has none.
        let blank = render(
            &model,
            &Sensor::default(),
            128,
            128,
            &BeadScene { beads: vec![] },
            0,
            0.0,
            &mut seeded_rng(3),
        );
        assert!(find_beads(&blank, 12.0, 5).is_empty());
    }

    #[test]
    fn binned_profile_follows_the_spline_profile() {
        use magservo_datasets::beads::{
            render, seeded_rng, BeadModel, BeadOptics, BeadScene, Sensor,
        };
        let model = BeadModel::new(&BeadOptics::default()).unwrap();
        let exact = Sensor {
            noiseless: true,
            bit_depth: 16,
            gain_e_per_dn: 1.0,
            ..Sensor::default()
        };
        let scene = BeadScene {
            beads: vec![(48.3, 47.6, -5.4e-6)],
        };
        let f = render(&model, &exact, 96, 96, &scene, 0, 0.0, &mut seeded_rng(0));
        let bins = Bins { n: 81, bin_px: 0.5 };
        let spline = pass(&f, 48.3, 47.6, bins, None).unwrap().profile;
        let scale = spline.iter().map(|v| v.abs()).fold(0.0, f64::max);
        for step in [1, 8] {
            let quick = binned_profile(&f, 48.3, 47.6, bins, step).unwrap();
            // Bin means smooth each knot over ±1 bin: within a few % of the profile's range
            // beyond the first pixels (measured ≤ 1.1%; the seed of a fit, not a measurement).
            for k in 6..bins.n - 1 {
                let d = (quick[k] - spline[k]).abs() / scale;
                assert!(
                    d < 0.05,
                    "step {step}, knot {k}: {} vs {}",
                    quick[k],
                    spline[k]
                );
            }
        }
        assert!(binned_profile(&f, 10.0, 47.6, bins, 1).is_none());
    }

    #[test]
    fn sample_median_is_the_selected_middle() {
        for (n, step) in [(1, 1), (2, 1), (1001, 7), (30720, 7), (500, 3)] {
            let v: Vec<u16> = (0..n).map(|i| ((i * 7919 + 13) % 65521) as u16).collect();
            let mut s: Vec<u16> = v.iter().step_by(step).copied().collect();
            let mid = s.len() / 2;
            assert_eq!(
                sample_median(&v, step),
                *s.select_nth_unstable(mid).1,
                "{n} {step}"
            );
        }
    }

    #[test]
    fn template_is_continuous_and_its_derivative_matches() {
        let bins: Vec<f64> = (0..40).map(|i| (i as f64 * 0.7).cos()).collect();
        let t = Template::from_bins(&bins, 0.5);
        for r in [1.0, 3.3, 7.77, 15.2] {
            let num = (t.value(r + 1e-4) - t.value(r - 1e-4)) / 2e-4;
            let s = r / TEMPLATE_STEP_PX;
            let j = s as usize;
            let u = s - j as f64;
            let d = (t.lut[j][2] + u * t.lut[j][3]) * r;
            assert!((num - d).abs() < 0.02, "{r}: {num} vs {d}");
        }
        // Reproduces the bins at their radii.
        assert!((t.value(5.0) - bins[10]).abs() < 1e-12);
    }
}
