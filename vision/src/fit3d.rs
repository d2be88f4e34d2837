//! Registration in x, y **and z** in one pass: the Gauss–Newton fit of the look-up table's
//! continuous 2-D model to the ROI's pixels (001 II.B, its refs. [30] and [31]), the tracking
//! path of [`crate::locate::Localizer`].
//!
//! **Model.** `I(p) ≈ b + a·T(|p − c|; z)` over the tapered disc `|p − c| < R`, with `T(r; z)`
//! the table's templates (each a continuous spline in r, [`crate::register::Template`])
//! interpolated across z by the same six-point Lagrange stencil as the profile match
//! ([`crate::zlut`]). The unknowns are the gain `a`, the background `b`, the centre `c` and
//! `z`; the Jacobian's columns are `[T, 1, a·∂T/∂c_x, a·∂T/∂c_y, a·∂T/∂z]`, with `∂T/∂z` from
//! the derivatives of the Lagrange weights. Weighted by the shot noise of the last fit
//! (`1/(b + a·T)`), this is the maximum-likelihood fit of the whole image to the model, so z
//! uses every pixel with its own variance instead of a binned profile, and x-y keep the
//! properties of [`crate::register`] (T is radially symmetric at every z: no x-y bias from the
//! template's shape).
//!
//! **Why it is fast.** The profile path fits a least-squares radial spline per frame, which
//! scatters every pixel into four knots of a banded normal matrix; here every pixel only reads
//! one entry of a per-frame table (T, T'/r, the weight and ∂T/∂z every 0.05 px, linearly
//! interpolated) and adds to 23 fixed sums, which vectorises: [`crate::kernel`] runs the sums
//! eight pixels at a time (AVX2 + FMA, `f32` within a row, `f64` across rows) where the CPU
//! has them, and in scalar `f64` elsewhere. The residual is formed about the previous fit
//! (`e = v − b₀ − a₀T`), so single precision never takes a difference of large sums.
//!
//! **Linearisation.** The sums are linear in the data, so the linear part `(a, b)` is solved
//! first and the step of `(c, z)` is taken about it (as in [`crate::register`]): one pass needs
//! no gain guess, and a pass linearised about `(0, 0)` (the first frame) still gives a sound
//! step.

use magservo_core::Frame;

use crate::kernel::{accumulate, Disc, NSUMS};

/// Per-frame table of the model at one z: per entry j (radius `j · step`)
/// `[T, ΔT, −T'/r, Δ(−T'/r), w, Δw, ∂T/∂s, Δ∂T/∂s]`, Δ the increment to entry j + 1, `s` z in
/// table steps.
#[derive(Debug, Clone)]
pub struct FrameTable {
    pub(crate) entries: Vec<[f32; 8]>,
    /// Radius covered, px.
    pub(crate) r_max_px: f64,
    /// Entries per px.
    pub(crate) inv_step: f64,
    /// The (gain, background) the residual is linearised about.
    pub(crate) model: (f64, f64),
    /// The length of one z unit `s` (the table's step), m.
    pub(crate) dz_m: f64,
}

/// One Gauss–Newton step in (a, b, c_x, c_y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step3 {
    /// Centre correction, px.
    pub dx: f64,
    /// Centre correction, px.
    pub dy: f64,
    /// z correction, m.
    pub dz_m: f64,
    /// Fitted gain `a`.
    pub gain: f64,
    /// Fitted background `b`, DN.
    pub background: f64,
    /// Fraction of the disc's (weighted) variance that the fitted model explains.
    pub r_squared: f64,
}

/// One pass: the sums of the disc about (cx, cy) against `table`, solved for a step. `None` when
/// the disc leaves the frame or the equations are singular.
pub fn pass_3d(frame: &Frame, cx: f64, cy: f64, table: &FrameTable) -> Option<Step3> {
    let disc = Disc::new(frame, cx, cy, table.r_max_px)?;
    let s = accumulate(&disc, table);
    solve(&s, table)
}

/// Solve the sums of [`accumulate`] (column order `u = [T, 1, gx, gy, tz]`).
// Index loops over the 5×5 system read like the formulas.
#[allow(clippy::needless_range_loop)]
pub(crate) fn solve(s: &[f64; NSUMS], table: &FrameTable) -> Option<Step3> {
    use nalgebra::{Matrix2, Matrix5, Vector2, Vector5};
    let (a0, b0) = table.model;
    // G = Σ w u uᵀ, h = Σ w u e₀ (e₀ = v − b₀ − a₀T).
    let idx = [
        [0, 1, 2, 3, 4],
        [1, 5, 6, 7, 8],
        [2, 6, 9, 10, 11],
        [3, 7, 10, 12, 13],
        [4, 8, 11, 13, 14],
    ];
    let g = Matrix5::from_fn(|i, j| s[idx[i][j]]);
    let h = Vector5::new(s[15], s[16], s[17], s[18], s[19]);
    if !(g[(0, 0)] > 0.0 && g[(1, 1)] > 0.0) {
        return None;
    }
    // Linear part: (a, b) = (a₀, b₀) + (δa, δb).
    let lin = Matrix2::new(g[(0, 0)], g[(0, 1)], g[(1, 0)], g[(1, 1)]).try_inverse()?
        * Vector2::new(h[0], h[1]);
    let (da, db) = (lin[0], lin[1]);
    let (a, b) = (a0 + da, b0 + db);
    // Residuals about (a, b): e = e₀ − δa T − δb.
    let mut r = h;
    for i in 0..5 {
        r[i] -= da * g[(i, 0)] + db * g[(i, 1)];
    }
    let e2 = s[20] - 2.0 * da * s[15] - 2.0 * db * s[16]
        + da * da * s[0]
        + 2.0 * da * db * s[1]
        + db * db * s[5];
    // Full step about (a, b): J = u·diag(1, 1, a, a, a).
    let d = [1.0, 1.0, a, a, a];
    let m = Matrix5::from_fn(|i, j| d[i] * g[(i, j)] * d[j]);
    let rhs = Vector5::from_fn(|i, _| d[i] * r[i]);
    let delta = m.try_inverse()? * rhs;
    let explained = rhs.dot(&delta);
    let var = s[22] - s[21] * s[21] / s[5];
    let r_squared = if var > 0.0 {
        (1.0 - (e2 - explained).max(0.0) / var).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    Some(Step3 {
        dx: delta[2],
        dy: delta[3],
        dz_m: delta[4] * table.dz_m,
        gain: a + delta[0],
        background: b + delta[1],
        r_squared,
    })
}
