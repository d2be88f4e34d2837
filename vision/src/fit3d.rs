//! Registration in x, y **and z** in one pass: the Gauss–Newton fit of the look-up table's
//! continuous 2-D model to the ROI's pixels (001 II.B, its refs. \[30\] and \[31\]), the tracking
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
//! interpolated) and adds to 16 fixed sums, which vectorises: [`crate::kernel`] runs the sums
//! eight pixels at a time (AVX2 + FMA, `f32` within a row, `f64` across rows) where the CPU
//! has them, and in scalar `f64` elsewhere. The residual is formed about the previous fit
//! (`e = v − b₀ − a₀T`), so single precision never takes a difference of large sums.
//!
//! **Block solve.** The normal matrix's couplings between the even columns (T, 1, ∂T/∂z) and the
//! position columns, and between x and y, are sums of odd functions over a disc: they vanish by
//! symmetry up to the pixel grid's sampling (measured ≤ 7·10⁻⁵ of the diagonal at sub-pixel
//! centres, a test in [`crate::kernel`]). The step is solved as a 3×3 and a diagonal 2×2 block;
//! the right-hand side is complete, so the fixed point is the least-squares one and a step
//! differs from the full Newton step by that 10⁻⁴ of itself.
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

impl FrameTable {
    /// (T, −T'/r, w, ∂T/∂s) at radius `r_px` (≤ the table's radius), linearly interpolated.
    #[inline]
    pub(crate) fn at(&self, r_px: f64) -> (f64, f64, f64, f64) {
        let st = r_px * self.inv_step;
        let j = st as usize;
        let u = st - j as f64;
        let e = &self.entries[j];
        let at = |k: usize| e[k] as f64 + u * e[k + 1] as f64;
        (at(0), at(2), at(4), at(6))
    }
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
    pass_3d_rows(frame, cx, cy, table, 1)
}

/// [`pass_3d`] over every `row_step`-th row of the disc only (a coarse first pass, whose fit
/// only seeds the shot-noise weights of the full one).
pub fn pass_3d_rows(
    frame: &Frame,
    cx: f64,
    cy: f64,
    table: &FrameTable,
    row_step: usize,
) -> Option<Step3> {
    let mut disc = Disc::new(frame, cx, cy, table.r_max_px)?;
    disc.row_step = row_step.max(1);
    let s = accumulate(&disc, table);
    solve(&s, table)
}

/// Solve the sums of [`accumulate`]: the normal matrix of `u = [T, 1, gx, gy, tz]` as its two
/// blocks, the even columns (T, 1, ∂T/∂z) and the position diagonal (see the module doc).
pub(crate) fn solve(s: &[f64; NSUMS], table: &FrameTable) -> Option<Step3> {
    use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
    let (a0, b0) = table.model;
    if !(s[0] > 0.0 && s[3] > 0.0 && s[6] > 0.0 && s[7] > 0.0) {
        return None;
    }
    // Linear part: (a, b) = (a₀, b₀) + (δa, δb).
    let lin = Matrix2::new(s[0], s[1], s[1], s[3]).try_inverse()? * Vector2::new(s[8], s[9]);
    let (da, db) = (lin[0], lin[1]);
    let (a, b) = (a0 + da, b0 + db);
    // Right-hand sides about (a, b): e = e₀ − δa T − δb (the position columns are orthogonal
    // to T and 1).
    let r_even = Vector3::new(
        s[8] - da * s[0] - db * s[1],
        s[9] - da * s[1] - db * s[3],
        s[12] - da * s[2] - db * s[4],
    );
    let e2 = s[13] - 2.0 * da * s[8] - 2.0 * db * s[9]
        + da * da * s[0]
        + 2.0 * da * db * s[1]
        + db * db * s[3];
    // Full step about (a, b): J = u·diag(1, 1, a, a, a).
    let m_even = Matrix3::new(
        s[0],
        s[1],
        a * s[2],
        s[1],
        s[3],
        a * s[4],
        a * s[2],
        a * s[4],
        a * a * s[5],
    );
    let rhs_even = Vector3::new(r_even[0], r_even[1], a * r_even[2]);
    if a == 0.0 {
        return None;
    }
    let d_even = m_even.try_inverse()? * rhs_even;
    let (dx, dy) = (s[10] / (a * s[6]), s[11] / (a * s[7]));
    let explained = rhs_even.dot(&d_even) + a * (s[10] * dx + s[11] * dy);
    let var = s[15] - s[14] * s[14] / s[3];
    let r_squared = if var > 0.0 {
        (1.0 - (e2 - explained).max(0.0) / var).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    Some(Step3 {
        dx,
        dy,
        dz_m: d_even[2] * table.dz_m,
        gain: a + d_even[0],
        background: b + d_even[1],
        r_squared,
    })
}
