//! The field model of a multi-coil rig from a teslameter grid (002 III.C): B̃(p), linear in the
//! currents, fitted per coil in the harmonic basis of
//! [`magservo_actuation::multicoil::harmonic`] (every term divergence- and curl-free).
//!
//! 002 fits a 5th-order polynomial with "an empirical weight"; here the fit is ridge-regularised
//! least squares, min ‖A c − b‖² + λ ‖c‖², solved through one SVD of the design matrix for all
//! coils and all λ, and both the order and λ are chosen by k-fold cross-validation over grid
//! points (the held-out points' field RMS error) unless fixed by the caller. Coordinates are
//! scaled to the grid's bounding cube (centre, half the largest side), so λ is relative to the
//! largest squared singular value.

use magservo_actuation::multicoil::harmonic::HarmonicBasis;
use magservo_actuation::multicoil::{FieldJet, FieldModel, HarmonicFieldModel, MAX_ORDER};
use nalgebra::{DMatrix, Vector3};

use crate::CalibrationError;

/// A teslameter grid: at each point the field of each coil per ampere (T/A).
#[derive(Debug, Clone, PartialEq)]
pub struct FieldGrid {
    /// Probe positions, m (rig frame).
    pub points_m: Vec<Vector3<f64>>,
    /// `field_t_per_a[point][coil]`, T/A.
    pub field_t_per_a: Vec<Vec<Vector3<f64>>>,
}

impl FieldGrid {
    /// Number of coils (0 for an empty grid).
    pub fn n_coils(&self) -> usize {
        self.field_t_per_a.first().map_or(0, Vec::len)
    }

    fn check(&self) -> Result<(), CalibrationError> {
        let bad = |s: String| Err(CalibrationError::Field(s));
        if self.points_m.len() != self.field_t_per_a.len() {
            return bad("grid: as many field rows as points are needed".into());
        }
        let n = self.n_coils();
        if n == 0 {
            return bad("grid: no coils".into());
        }
        for (i, (p, row)) in self.points_m.iter().zip(&self.field_t_per_a).enumerate() {
            if row.len() != n {
                return bad(format!(
                    "grid point {i}: {} coils, the first has {n}",
                    row.len()
                ));
            }
            if !p
                .iter()
                .chain(row.iter().flat_map(|b| b.iter()))
                .all(|v| v.is_finite())
            {
                return bad(format!("grid point {i}: a value is not finite"));
            }
        }
        Ok(())
    }
}

/// How to fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldFitOptions {
    /// Polynomial order of the field; `None`: chosen by cross-validation over
    /// 1..=[`MAX_ORDER`] (as the points allow).
    pub order: Option<usize>,
    /// Ridge weight relative to the largest squared singular value; `None`: chosen by
    /// cross-validation over 0 and 1e-14..1e-4.
    pub lambda_rel: Option<f64>,
    /// Cross-validation folds (points are assigned by a fixed permutation).
    pub folds: usize,
}

impl Default for FieldFitOptions {
    fn default() -> Self {
        Self {
            order: None,
            lambda_rel: None,
            folds: 5,
        }
    }
}

/// One candidate's cross-validated error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitCandidate {
    /// Order.
    pub order: usize,
    /// Relative ridge weight.
    pub lambda_rel: f64,
    /// RMS error of the held-out field per component, T/A.
    pub cv_rms_t_per_a: f64,
}

/// How good the fit is on the grid itself.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldFitReport {
    /// Chosen order.
    pub order: usize,
    /// Chosen relative ridge weight.
    pub lambda_rel: f64,
    /// Terms per coil.
    pub terms: usize,
    /// Grid points.
    pub points: usize,
    /// RMS of the measured field per component, T/A (the scale of the errors below).
    pub rms_field_t_per_a: f64,
    /// RMS residual on the grid, T/A.
    pub rms_residual_t_per_a: f64,
    /// Largest residual component, T/A.
    pub max_residual_t_per_a: f64,
    /// Cross-validated RMS error of the chosen candidate, T/A.
    pub cv_rms_t_per_a: f64,
    /// Best cross-validated error of each order tried.
    pub candidates: Vec<FitCandidate>,
}

const LAMBDAS: [f64; 8] = [0.0, 1e-14, 1e-12, 1e-10, 1e-9, 1e-8, 1e-6, 1e-4];

/// Design matrix rows (3 per point: Bx, By, Bz) for `points` in `basis` about `centre`/`scale`.
fn design(
    basis: &HarmonicBasis,
    points: &[Vector3<f64>],
    centre: Vector3<f64>,
    scale: f64,
) -> DMatrix<f64> {
    let nb = basis.len();
    let mut a = DMatrix::zeros(3 * points.len(), nb);
    let mut f = vec![0.0; 3 * nb];
    for (r, p) in points.iter().enumerate() {
        let q = (p - centre) / scale;
        basis.field_into(&basis.monomials(&[q.x, q.y, q.z]), &mut f);
        for j in 0..nb {
            for c in 0..3 {
                a[(3 * r + c, j)] = f[3 * j + c];
            }
        }
    }
    a
}

fn targets(grid: &FieldGrid, idx: &[usize]) -> DMatrix<f64> {
    let n = grid.n_coils();
    let mut b = DMatrix::zeros(3 * idx.len(), n);
    for (r, &i) in idx.iter().enumerate() {
        for k in 0..n {
            for c in 0..3 {
                b[(3 * r + c, k)] = grid.field_t_per_a[i][k][c];
            }
        }
    }
    b
}

/// Ridge solutions for every λ of `lambdas` from one SVD: c(λ) = V diag(s/(s²+λ s₀²)) Uᵀ b.
/// A tall design matrix is first reduced by a Householder QR, A = Q R, and the SVD taken of
/// the square R = U_R S Vᵀ (then Uᵀ b = U_Rᵀ Qᵀ b): the same factors, without accumulating
/// Givens rotations into a U of A's height.
fn ridge(a: &DMatrix<f64>, b: &DMatrix<f64>, lambdas: &[f64]) -> Vec<DMatrix<f64>> {
    let n = a.ncols();
    let (svd, qtb) = if a.nrows() > n {
        let qr = a.clone().qr();
        let mut qtb = b.clone();
        qr.q_tr_mul(&mut qtb);
        (qr.r().svd(true, true), qtb.rows(0, n).into_owned())
    } else {
        (a.clone().svd(true, true), b.clone())
    };
    let (Some(u), Some(vt)) = (svd.u.as_ref(), svd.v_t.as_ref()) else {
        return Vec::new();
    };
    let s = &svd.singular_values;
    let s0 = s.max();
    let utb = u.transpose() * qtb;
    lambdas
        .iter()
        .map(|&l| {
            let mut scaled = utb.clone();
            for (i, mut row) in scaled.row_iter_mut().enumerate() {
                let si = s[i];
                let w = if si <= 1e-13 * s0 {
                    0.0
                } else {
                    si / (si * si + l * s0 * s0)
                };
                row *= w;
            }
            vt.transpose() * scaled
        })
        .collect()
}

/// Fit the harmonic model to `grid` (see the module doc).
pub fn fit_harmonic(
    grid: &FieldGrid,
    opts: &FieldFitOptions,
) -> Result<(HarmonicFieldModel, FieldFitReport), CalibrationError> {
    grid.check()?;
    let np = grid.points_m.len();
    let (lo, hi) = grid.points_m.iter().fold(
        (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    );
    let centre = (lo + hi) * 0.5;
    let scale = 0.5 * (hi - lo).max();
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(CalibrationError::Field(
            "grid: the points span no volume".into(),
        ));
    }
    let folds = opts.folds.max(2);
    // Orders the points can carry: at least twice as many held-in equations as terms.
    let train_eq = 3 * np * (folds - 1) / folds;
    let max_order = (0..=MAX_ORDER)
        .take_while(|&o| 2 * HarmonicBasis::len_for(o) <= train_eq)
        .last()
        .ok_or_else(|| CalibrationError::Field(format!("grid: {np} points are too few to fit")))?;
    let orders: Vec<usize> = match opts.order {
        Some(o) if o > max_order => {
            return Err(CalibrationError::Field(format!(
                "order {o} needs more points than the grid's {np} (at most order {max_order})"
            )))
        }
        Some(o) => vec![o],
        None => (1..=max_order).collect(),
    };
    let lambdas: Vec<f64> = match opts.lambda_rel {
        Some(l) if !(l >= 0.0 && l.is_finite()) => {
            return Err(CalibrationError::Field(format!(
                "ridge weight {l} must be finite and >= 0"
            )))
        }
        Some(l) => vec![l],
        None => LAMBDAS.to_vec(),
    };
    // Fixed permutation of the points into folds (multiplicative hash), so stripes of a
    // regular grid spread over all folds.
    let fold_of =
        |i: usize| ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 33) as usize % folds;
    let mut candidates = Vec::new();
    let mut best: Option<FitCandidate> = None;
    for &order in &orders {
        let basis = HarmonicBasis::new(order);
        let mut sq = vec![0.0; lambdas.len()];
        let mut count = 0usize;
        for f in 0..folds {
            let train: Vec<usize> = (0..np).filter(|&i| fold_of(i) != f).collect();
            let test: Vec<usize> = (0..np).filter(|&i| fold_of(i) == f).collect();
            if test.is_empty() {
                continue;
            }
            let pts = |idx: &[usize]| idx.iter().map(|&i| grid.points_m[i]).collect::<Vec<_>>();
            let a = design(&basis, &pts(&train), centre, scale);
            let at = design(&basis, &pts(&test), centre, scale);
            let bt = targets(grid, &test);
            let sols = ridge(&a, &targets(grid, &train), &lambdas);
            for (li, c) in sols.iter().enumerate() {
                sq[li] += (&at * c - &bt).norm_squared();
            }
            count += bt.len();
        }
        let (li, &s) = sq
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .ok_or_else(|| CalibrationError::Field("no candidate".into()))?;
        let cand = FitCandidate {
            order,
            lambda_rel: lambdas[li],
            cv_rms_t_per_a: (s / count.max(1) as f64).sqrt(),
        };
        candidates.push(cand);
        if best.is_none_or(|b| cand.cv_rms_t_per_a < b.cv_rms_t_per_a) {
            best = Some(cand);
        }
    }
    let best = best.ok_or_else(|| CalibrationError::Field("no candidate".into()))?;
    let basis = HarmonicBasis::new(best.order);
    let all: Vec<usize> = (0..np).collect();
    let a = design(&basis, &grid.points_m, centre, scale);
    let b = targets(grid, &all);
    let c = ridge(&a, &b, &[best.lambda_rel])
        .pop()
        .ok_or_else(|| CalibrationError::Field("SVD failed".into()))?;
    let resid = &a * &c - &b;
    let model = HarmonicFieldModel::new(best.order, centre, scale, c)
        .map_err(|e| CalibrationError::Field(e.to_string()))?;
    let report = FieldFitReport {
        order: best.order,
        lambda_rel: best.lambda_rel,
        terms: basis.len(),
        points: np,
        rms_field_t_per_a: (b.norm_squared() / b.len() as f64).sqrt(),
        rms_residual_t_per_a: (resid.norm_squared() / resid.len() as f64).sqrt(),
        max_residual_t_per_a: resid.amax(),
        cv_rms_t_per_a: best.cv_rms_t_per_a,
        candidates,
    };
    Ok((model, report))
}

/// Errors of a field model against the true field over a set of points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldErrors {
    /// Points compared.
    pub points: usize,
    /// RMS field error per component over all coils, T/A.
    pub field_rms_t_per_a: f64,
    /// Largest field error component, T/A.
    pub field_max_t_per_a: f64,
    /// RMS field error as % of the RMS true field.
    pub field_rms_pct: f64,
    /// RMS gradient error per component, T/(A·m).
    pub gradient_rms_t_per_am: f64,
    /// Largest gradient error component, T/(A·m).
    pub gradient_max_t_per_am: f64,
    /// RMS gradient error as % of the RMS true gradient.
    pub gradient_rms_pct: f64,
}

/// Compare `model` with `truth` (any [`FieldModel`], e.g. the twin's physical field) at
/// `points` (m).
pub fn field_errors(
    model: &dyn FieldModel,
    truth: &dyn FieldModel,
    points: &[Vector3<f64>],
) -> FieldErrors {
    let (mut fe, mut ft, mut fm, mut ge, mut gt, mut gm) = (0.0, 0.0, 0.0f64, 0.0, 0.0, 0.0f64);
    let (mut nf, mut ng) = (0usize, 0usize);
    for p in points {
        let (a, b): (FieldJet, FieldJet) = (model.jet(p), truth.jet(p));
        let d = &a.field - &b.field;
        fe += d.norm_squared();
        ft += b.field.norm_squared();
        fm = fm.max(d.amax());
        nf += d.len();
        for i in 0..3 {
            let d = &a.gradient[i] - &b.gradient[i];
            ge += d.norm_squared();
            gt += b.gradient[i].norm_squared();
            gm = gm.max(d.amax());
            ng += d.len();
        }
    }
    let (nf, ng) = (nf.max(1) as f64, ng.max(1) as f64);
    FieldErrors {
        points: points.len(),
        field_rms_t_per_a: (fe / nf).sqrt(),
        field_max_t_per_a: fm,
        field_rms_pct: 100.0 * (fe / ft.max(f64::MIN_POSITIVE)).sqrt(),
        gradient_rms_t_per_am: (ge / ng).sqrt(),
        gradient_max_t_per_am: gm,
        gradient_rms_pct: 100.0 * (ge / gt.max(f64::MIN_POSITIVE)).sqrt(),
    }
}

/// `n`³ points evenly spaced over the cube of half side `half_m` about `centre_m`, corners
/// included (n ≥ 2; n = 1 is the centre).
pub fn cube_grid(centre_m: Vector3<f64>, half_m: f64, n: usize) -> Vec<Vector3<f64>> {
    let c = |i: usize| {
        if n <= 1 {
            0.0
        } else {
            -half_m + 2.0 * half_m * i as f64 / (n - 1) as f64
        }
    };
    let mut out = Vec::with_capacity(n * n * n);
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                out.push(centre_m + Vector3::new(c(i), c(j), c(k)));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_of(model: &dyn FieldModel, points: Vec<Vector3<f64>>) -> FieldGrid {
        let field = points
            .iter()
            .map(|p| {
                let j = model.jet(p);
                (0..model.n_coils())
                    .map(|k| j.field.column(k).into_owned())
                    .collect()
            })
            .collect();
        FieldGrid {
            points_m: points,
            field_t_per_a: field,
        }
    }

    #[test]
    fn fit_recovers_a_harmonic_field_exactly() {
        let nb = HarmonicBasis::new(4).len();
        let coeffs = DMatrix::from_fn(nb, 3, |j, k| 1e-3 * ((j * 5 + k * 11) % 7) as f64 - 3e-3);
        let truth = HarmonicFieldModel::new(4, Vector3::zeros(), 0.0175, coeffs).expect("model");
        let grid = grid_of(&truth, cube_grid(Vector3::zeros(), 0.0175, 6));
        let opts = FieldFitOptions {
            order: Some(4),
            lambda_rel: Some(0.0),
            ..Default::default()
        };
        let (fit, rep) = fit_harmonic(&grid, &opts).expect("fit");
        assert!(rep.rms_residual_t_per_a < 1e-12 * rep.rms_field_t_per_a);
        let e = field_errors(&fit, &truth, &cube_grid(Vector3::zeros(), 0.02, 5));
        assert!(e.field_rms_pct < 1e-9 && e.gradient_rms_pct < 1e-9, "{e:?}");
    }

    #[test]
    fn cross_validation_picks_the_true_order_of_a_noiseless_field() {
        // An order-3 field: CV over all orders must not pick a lower one (underfit shows in
        // the held-out error), and its error is at rounding level.
        let nb = HarmonicBasis::new(3).len();
        let coeffs = DMatrix::from_fn(nb, 2, |j, k| 1e-3 / (1.0 + (j + k) as f64));
        let truth = HarmonicFieldModel::new(3, Vector3::zeros(), 0.02, coeffs).expect("model");
        let grid = grid_of(&truth, cube_grid(Vector3::zeros(), 0.0175, 5));
        let (_, rep) = fit_harmonic(&grid, &FieldFitOptions::default()).expect("fit");
        assert!(rep.order >= 3, "{rep:?}");
        assert!(rep.cv_rms_t_per_a < 1e-9 * rep.rms_field_t_per_a, "{rep:?}");
    }

    #[test]
    fn bad_grids_are_refused() {
        let mut g = FieldGrid {
            points_m: vec![Vector3::zeros(); 3],
            field_t_per_a: vec![vec![Vector3::zeros()]; 3],
        };
        assert!(fit_harmonic(&g, &FieldFitOptions::default()).is_err()); // no volume
        g.points_m = cube_grid(Vector3::zeros(), 0.01, 3);
        g.field_t_per_a = vec![vec![Vector3::zeros()]; 27];
        g.field_t_per_a[4][0].x = f64::NAN;
        let e = fit_harmonic(&g, &FieldFitOptions::default()).expect_err("nan");
        assert!(e.to_string().contains("point 4"), "{e}");
        g.field_t_per_a[4][0].x = 0.0;
        let opts = FieldFitOptions {
            order: Some(9),
            ..Default::default()
        };
        assert!(fit_harmonic(&g, &opts).is_err()); // too few points for order 9
    }
}
