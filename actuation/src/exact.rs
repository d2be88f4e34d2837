//! The exact minimum-norm allocation 001:(6)–(7) (000:(3)'s `Φ̂_opt`), solved numerically,
//! with a certificate of global optimality.
//!
//! **Problem.** For a unit direction r at p̂: `min ‖x‖²` subject to `xᵀ N_k(p̂) x = r_k`, k = x, y, z
//! (001:(7); `N_k` from [`crate::QuadraticForceModel::n_matrices`]). Any magnitude follows by 001:(6)'s
//! scaling `x(f r) = √f x(r)`. The problem is a nonconvex quadratically constrained quadratic
//! programme: it has several KKT points (at least ±x), and Newton from a poor start can stop at a
//! local one.
//!
//! **Certificate.** With multipliers λ, the Lagrangian is `xᵀ M(λ) x − λᵀ r` with
//! `M(λ) = I + Σ λ_k N_k`. Its dual function is `−λᵀ r` where `M(λ) ⪰ 0` (and −∞ elsewhere), so
//! every λ with `M(λ) ⪰ 0` bounds the optimum from below (weak duality). At a KKT point
//! `M(λ) x = 0`, `xᵀN_k x = r_k`, the primal value is `‖x‖² = xᵀ M x − λᵀ r = −λᵀ r`: if also
//! `M(λ) ⪰ 0`, primal equals a dual lower bound and x is a **global** minimum. [`solve_unit`]
//! returns that flag ([`ExactSolution::certified`]).
//!
//! **The relaxation is often not tight.** Measured on 200 random directions and positions in the
//! ±45 µm cube, the certificate holds for only about a fifth of them (also at the centre): the
//! SDP dual's optimum has a two-dimensional null space (rank-2 relaxation; with three
//! constraints rank ≤ 2 is all the theory guarantees), and the dual bound lies a few percent
//! below the true optimum. The dual still locates the answer: the global x lies close to that
//! null plane.
//!
//! **Method.** (1) From a seed (the caller's, e.g. the least-squares model), Newton on the nine
//! KKT equations; if the point is certified, done. (2) Otherwise solve the dual: maximise
//! `−λᵀ r + μ log det M(λ)` by damped Newton in the three λ while μ → 0 (a log-barrier path of
//! the semidefinite dual; self-concordance makes the damped step safe without a line search),
//! then (3) KKT Newton from six seeds `cos α v₁ + sin α v₂` spanning the dual's null plane, and
//! keep the KKT point of least norm. Tests compare the result with
//! the best of hundreds of random multi-starts per case (none is ever better) and with the dual
//! lower bound ([`ExactSolution::dual_bound`]).

use nalgebra::{Cholesky, Matrix3, Matrix6, SMatrix, SVector, Vector3};

use crate::force_model::Vec6;

/// A solution of the unit problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExactSolution {
    /// Normalised input x.
    pub x: Vec6,
    /// Lagrange multipliers λ of 001:(7).
    pub lambda: Vector3<f64>,
    /// Largest KKT residual (max of `|M x|` and `|xᵀN x − r|`).
    pub residual: f64,
    /// `M(λ) ⪰ 0` at the KKT point: x is the global minimum (see the module docs).
    pub certified: bool,
    /// The dual lower bound on `‖x‖²` when the dual was solved (NaN when the seed was certified).
    pub dual_bound: f64,
}

impl ExactSolution {
    /// `‖x‖²`.
    pub fn norm_sq(&self) -> f64 {
        self.x.norm_squared()
    }
}

/// `M(λ) = I + Σ λ_k N_k`.
fn m_of<const D: usize>(n: &[SMatrix<f64, D, D>; 3], l: &Vector3<f64>) -> SMatrix<f64, D, D> {
    SMatrix::<f64, D, D>::identity() + n[0] * l[0] + n[1] * l[1] + n[2] * l[2]
}

/// Least-squares multipliers for a given x: `min_λ ‖x + Σ λ_k N_k x‖`.
pub fn multipliers_for(n: &[Matrix6<f64>; 3], x: &Vec6) -> Vector3<f64> {
    multipliers_from_cols(&[n[0] * x, n[1] * x, n[2] * x], x)
}

/// [`multipliers_for`] from the columns `N_k x`.
fn multipliers_from_cols<const D: usize>(
    cols: &[SVector<f64, D>; 3],
    x: &SVector<f64, D>,
) -> Vector3<f64> {
    let a = SMatrix::<f64, D, 3>::from_columns(cols);
    let ata = a.transpose() * a;
    ata.try_inverse()
        .map(|inv| -(inv * (a.transpose() * x)))
        .unwrap_or_else(Vector3::zeros)
}

/// The KKT residuals of 001:(7) at (x, λ): `M(λ) x` and `xᵀN_k x − r_k`, with the columns
/// `N_k x` the Newton matrix reuses.
struct KktResidual<const D: usize> {
    /// `N_k x`.
    cols: [SVector<f64, D>; 3],
    /// `M(λ) x`.
    r1: SVector<f64, D>,
    /// `xᵀN_k x − r_k`.
    r2: Vector3<f64>,
    /// Largest of `|M x|` and `|xᵀN x − r| / |r|`.
    res: f64,
}

impl<const D: usize> KktResidual<D> {
    /// The residuals at (x, λ) from the columns `N_k x`.
    #[inline]
    fn from_cols(
        cols: [SVector<f64, D>; 3],
        r: &Vector3<f64>,
        x: &SVector<f64, D>,
        l: &Vector3<f64>,
    ) -> Self {
        // M x = x + Σ λ_k N_k x.
        let r1 = x + cols[0] * l[0] + cols[1] * l[1] + cols[2] * l[2];
        let r2 = Vector3::new(x.dot(&cols[0]), x.dot(&cols[1]), x.dot(&cols[2])) - r;
        let res = r1.amax().max(r2.amax() / r.norm().max(1e-300));
        Self { cols, r1, r2, res }
    }

    /// The Newton step solving `[M A; 2Aᵀ 0] [dx; dλ] = −[M x; xᵀN x − r]` with
    /// `A = [N_1 x, N_2 x, N_3 x]` (`M x = 0` is ½∇ₓ of the Lagrangian, `2Aᵀ` the constraints'
    /// Jacobian); None when the matrix is singular.
    ///
    /// By the null-space method: Householder reflections `Qᵀ A = [R; 0]` split
    /// `y = Qᵀ dx = [y₁; y₂]`. The constraint rows give `Rᵀ y₁ = −(xᵀN x − r)/2`. With
    /// `M' = Qᵀ M Q`, the last three stationarity rows give `M'₂₂ y₂ = −(Qᵀ M x)₂ − M'₂₁ y₁`
    /// (`M'₂₂ = ZᵀMZ`, the reduced Hessian). The first three give `R dλ = −(Qᵀ M x)₁ − (M' y)₁`.
    /// The KKT matrix is singular exactly when A loses rank or `ZᵀMZ` is singular, and both show
    /// up here. It has three sequential stages where Gaussian elimination with pivoting on the
    /// 9×9 matrix (M is indefinite away from a certified optimum) has nine. For D inputs the
    /// reduced Hessian is (D − 3)×(D − 3); D is 6, or 5 in the complement of a common null
    /// vector of the N_k ([`crate::allocation::TableAllocator`]). Returns (dx, dλ).
    #[inline]
    fn step(
        &self,
        n: &[SMatrix<f64, D, D>; 3],
        l: &Vector3<f64>,
    ) -> Option<(SVector<f64, D>, Vector3<f64>)> {
        let m = m_of(n, l);
        let mut m: [[f64; D]; D] = std::array::from_fn(|i| m.fixed_columns::<1>(i).into());
        let mut a: [[f64; D]; 3] = self.cols.map(Into::into);
        let mut g: [f64; D] = self.r1.map(|v| -v).into();
        let mut vs = [[0.0_f64; D]; 3];
        let mut taus = [0.0_f64; 3];
        let mut rr = [[0.0_f64; 3]; 3];
        for j in 0..3 {
            // The reflection taking column j (rows j..) onto α e_j, α of the opposite sign of
            // its leading entry so that v's leading entry does not cancel.
            let norm = a[j][j..].iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm == 0.0 || !norm.is_finite() {
                return None;
            }
            let alpha = if a[j][j] > 0.0 { -norm } else { norm };
            let mut v = [0.0_f64; D];
            v[j..].copy_from_slice(&a[j][j..]);
            v[j] -= alpha;
            let tau = 2.0 / v.iter().map(|v| v * v).sum::<f64>();
            rr[j][j] = alpha;
            for k in j + 1..3 {
                let s = tau * dot(&v, &a[k]);
                axpy(&mut a[k], -s, &v);
                rr[j][k] = a[k][j];
            }
            // M ← H M H = M − v pᵀ − p vᵀ with p = τ M v − (τ² vᵀM v / 2) v.
            let w: [f64; D] = std::array::from_fn(|c| dot(&m[c], &v));
            let h = 0.5 * tau * tau * dot(&v, &w);
            let p: [f64; D] = std::array::from_fn(|i| tau * w[i] - h * v[i]);
            for (c, col) in m.iter_mut().enumerate() {
                for (i, e) in col.iter_mut().enumerate() {
                    *e -= v[i] * p[c] + p[i] * v[c];
                }
            }
            let s = tau * dot(&v, &g);
            axpy(&mut g, -s, &v);
            vs[j] = v;
            taus[j] = tau;
        }
        // Rᵀ y₁ = −r₂/2 (forward), then M'₂₂ y₂ = g₂ − M'₂₁ y₁ (Cramer, M'₂₂ symmetric).
        let mut y = [0.0_f64; D];
        for i in 0..3 {
            let acc = (0..i).fold(-0.5 * self.r2[i], |acc, k| acc - rr[k][i] * y[k]);
            y[i] = acc / rr[i][i];
        }
        let b = |i: usize| (0..3).fold(g[3 + i], |acc, k| acc - m[k][3 + i] * y[k]);
        let s = |i: usize, j: usize| m[3 + j][3 + i];
        match D - 3 {
            3 => {
                let b = [b(0), b(1), b(2)];
                let c00 = s(1, 1) * s(2, 2) - s(1, 2) * s(1, 2);
                let c01 = s(0, 2) * s(1, 2) - s(0, 1) * s(2, 2);
                let c02 = s(0, 1) * s(1, 2) - s(0, 2) * s(1, 1);
                let c11 = s(0, 0) * s(2, 2) - s(0, 2) * s(0, 2);
                let c12 = s(0, 1) * s(0, 2) - s(0, 0) * s(1, 2);
                let c22 = s(0, 0) * s(1, 1) - s(0, 1) * s(0, 1);
                let det = s(0, 0) * c00 + s(0, 1) * c01 + s(0, 2) * c02;
                if det == 0.0 || !det.is_finite() {
                    return None;
                }
                let inv = 1.0 / det;
                y[3] = (c00 * b[0] + c01 * b[1] + c02 * b[2]) * inv;
                y[4] = (c01 * b[0] + c11 * b[1] + c12 * b[2]) * inv;
                y[5] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) * inv;
            }
            2 => {
                let b = [b(0), b(1)];
                let det = s(0, 0) * s(1, 1) - s(0, 1) * s(0, 1);
                if det == 0.0 || !det.is_finite() {
                    return None;
                }
                let inv = 1.0 / det;
                y[3] = (s(1, 1) * b[0] - s(0, 1) * b[1]) * inv;
                y[4] = (s(0, 0) * b[1] - s(0, 1) * b[0]) * inv;
            }
            _ => unreachable!("KKT steps are for 5 or 6 inputs"),
        }
        // R dλ = g₁ − (M' y)₁ (backward).
        let mut dl = Vector3::zeros();
        for i in (0..3).rev() {
            let mut acc = (0..D).fold(g[i], |acc, k| acc - m[k][i] * y[k]);
            for k in i + 1..3 {
                acc -= rr[i][k] * dl[k];
            }
            dl[i] = acc / rr[i][i];
        }
        // dx = Q y = H₁ H₂ H₃ y.
        for j in (0..3).rev() {
            let s = taus[j] * dot(&vs[j], &y);
            axpy(&mut y, -s, &vs[j]);
        }
        let dx = SVector::<f64, D>::from(y);
        (dx.iter().all(|v| v.is_finite()) && dl.iter().all(|v| v.is_finite())).then_some((dx, dl))
    }
}

#[inline]
fn dot<const D: usize>(a: &[f64; D], b: &[f64; D]) -> f64 {
    a.iter().zip(b).map(|(a, b)| a * b).sum()
}

/// `y += s x`.
#[inline]
fn axpy<const D: usize>(y: &mut [f64; D], s: f64, x: &[f64; D]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += s * x;
    }
}

/// `|cos|` of the angle between two inputs: ±x are the same point of 001:(7) (its constraints
/// are quadratic), so callers compare branch points by it.
#[inline]
pub fn abs_cos<const D: usize>(a: &SVector<f64, D>, b: &SVector<f64, D>) -> f64 {
    (a.dot(b) / (a.norm() * b.norm())).abs()
}

/// [`kkt_newton`] from a seed of any scale and sign ([`KktStart`]).
pub fn kkt_from(
    n: &[Matrix6<f64>; 3],
    r: &Vector3<f64>,
    seed: &Vec6,
    max_iter: usize,
) -> Option<(Vec6, Vector3<f64>, f64)> {
    kkt_newton_from(
        n,
        r,
        KktStart::new(n, r, seed)?,
        max_iter,
        1e-14,
        GiveUp::NEVER,
    )
    .filter(|k| k.2 < 1e-10)
}

/// The start of a KKT run from a seed of any scale and sign: the seed scaled so that its force
/// has unit projection on r (`s² rᵀF(x) = 1`; ±x give the same force, so the sign is the
/// seed's), its least-squares multipliers ([`multipliers_for`]), and the columns `N_k x` that
/// both need and the first Newton step reuses, computed once.
#[derive(Debug, Clone)]
pub struct KktStart<const D: usize = 6> {
    /// The scaled seed.
    pub x: SVector<f64, D>,
    /// Its multipliers.
    pub l: Vector3<f64>,
    cols: [SVector<f64, D>; 3],
}

impl<const D: usize> KktStart<D> {
    /// None when `rᵀ F(seed) ≤ 0` (the seed cannot be scaled onto r).
    #[inline]
    pub fn new(
        n: &[SMatrix<f64, D, D>; 3],
        r: &Vector3<f64>,
        seed: &SVector<f64, D>,
    ) -> Option<Self> {
        let c = [n[0] * seed, n[1] * seed, n[2] * seed];
        let f = Vector3::new(seed.dot(&c[0]), seed.dot(&c[1]), seed.dot(&c[2]));
        let proj = r.dot(&f);
        // NaN fails too.
        if proj.is_nan() || proj <= 0.0 {
            return None;
        }
        let s = 1.0 / proj.sqrt();
        let x = seed * s;
        let cols = [c[0] * s, c[1] * s, c[2] * s];
        Some(Self {
            l: multipliers_from_cols(&cols, &x),
            x,
            cols,
        })
    }
}

/// Newton on the KKT system `M(λ) x = 0`, `xᵀ N_k x = r_k` from (x, λ).
/// Returns the converged point and its residual, or None when it does not converge in
/// `max_iter` steps.
pub fn kkt_newton(
    n: &[Matrix6<f64>; 3],
    r: &Vector3<f64>,
    x: Vec6,
    l: Vector3<f64>,
    max_iter: usize,
) -> Option<(Vec6, Vector3<f64>, f64)> {
    kkt_newton_to(n, r, x, l, max_iter, 1e-14, GiveUp::NEVER).filter(|k| k.2 < 1e-10)
}

/// When a Newton run only serves to find a point better than those a caller has, the points
/// it need not reach again.
#[derive(Debug, Clone, Copy)]
pub struct GiveUp<'a, const D: usize = 6> {
    /// The least `‖x‖²` found so far: once the residual `res` is below 0.1 and `‖x‖²` exceeds
    /// it by more than 1% + 3·res (the norm is known to about the residual), the run stops
    /// (`f64::INFINITY`: never).
    pub above: f64,
    /// KKT points already found: once the residual is below [`KNOWN_RES`] and the iterate is
    /// within `|cos| >` [`KNOWN_COS`] of one of them, the run stops: it is converging to it.
    pub known: &'a [SVector<f64, D>],
}

impl<const D: usize> GiveUp<'_, D> {
    /// Never give up.
    pub const NEVER: GiveUp<'static, D> = GiveUp {
        above: f64::INFINITY,
        known: &[],
    };

    #[inline]
    fn now(&self, x: &SVector<f64, D>, res: f64) -> bool {
        (res < 0.1 && x.norm_squared() > (1.01 + 3.0 * res) * self.above)
            || (res < KNOWN_RES && self.known.iter().any(|y| abs_cos(y, x) > KNOWN_COS))
    }
}

/// Residual below which an iterate is compared with the known points ([`GiveUp::known`]):
/// Newton is then in its quadratic basin, and the iterate is within about this relative
/// distance of its limit (`|cos|` within `res²/2` of it).
pub const KNOWN_RES: f64 = 1e-2;

/// `|cos|` above which an iterate at residual below [`KNOWN_RES`] is taken to converge to a
/// known point: 1 − 1e-6, i.e. within 0.0014 rad, where the seeds a caller skips as known
/// before any run are within 0.1 rad (`|cos| > 0.995`).
pub const KNOWN_COS: f64 = 1.0 - 1e-6;

/// [`kkt_newton`] stopping once the largest residual is below `tol`; returns the last point
/// and its residual (which may be above `tol` after `max_iter` steps), None on divergence or
/// when the run gives up ([`GiveUp`]).
pub fn kkt_newton_to(
    n: &[Matrix6<f64>; 3],
    r: &Vector3<f64>,
    x: Vec6,
    l: Vector3<f64>,
    max_iter: usize,
    tol: f64,
    give_up: GiveUp<'_>,
) -> Option<(Vec6, Vector3<f64>, f64)> {
    newton_loop(n, r, x, l, None, max_iter, tol, give_up)
}

/// [`kkt_newton_to`] from a [`KktStart`] (its columns `N_k x` reused), for D = 6 or 5 inputs.
pub fn kkt_newton_from<const D: usize>(
    n: &[SMatrix<f64, D, D>; 3],
    r: &Vector3<f64>,
    start: KktStart<D>,
    max_iter: usize,
    tol: f64,
    give_up: GiveUp<'_, D>,
) -> Option<(SVector<f64, D>, Vector3<f64>, f64)> {
    let KktStart { x, l, cols } = start;
    newton_loop(n, r, x, l, Some(cols), max_iter, tol, give_up)
}

#[allow(clippy::too_many_arguments)]
#[inline]
fn newton_loop<const D: usize>(
    n: &[SMatrix<f64, D, D>; 3],
    r: &Vector3<f64>,
    mut x: SVector<f64, D>,
    mut l: Vector3<f64>,
    mut first_cols: Option<[SVector<f64, D>; 3]>,
    max_iter: usize,
    tol: f64,
    give_up: GiveUp<'_, D>,
) -> Option<(SVector<f64, D>, Vector3<f64>, f64)> {
    for it in 0..=max_iter {
        let cols = first_cols
            .take()
            .unwrap_or_else(|| [n[0] * x, n[1] * x, n[2] * x]);
        let k = KktResidual::from_cols(cols, r, &x, &l);
        if !k.res.is_finite() || give_up.now(&x, k.res) {
            return None;
        }
        if k.res < tol || it == max_iter {
            return Some((x, l, k.res));
        }
        let (dx, dl) = k.step(n, &l)?;
        x += dx;
        l += dl;
    }
    None
}

/// `M(λ) ⪰ 0` within `tol` (Cholesky of `M + tol I`).
pub fn is_psd<const D: usize>(n: &[SMatrix<f64, D, D>; 3], l: &Vector3<f64>, tol: f64) -> bool {
    Cholesky::new(m_of(n, l) + SMatrix::<f64, D, D>::identity() * tol).is_some()
}

fn certify(n: &[Matrix6<f64>; 3], x: Vec6, l: Vector3<f64>, res: f64) -> ExactSolution {
    ExactSolution {
        x,
        lambda: l,
        residual: res,
        certified: is_psd(n, &l, 1e-9),
        dual_bound: f64::NAN,
    }
}

/// `M⁻¹ = L⁻ᵀL⁻¹` of a positive definite `M = LLᵀ` (Cholesky), with L⁻¹ by forward
/// substitution on arrays and the product formed symmetric; None when M is not positive
/// definite.
fn psd_inverse(m: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let l = Cholesky::new(*m)?.unpack();
    // li[j][i] = (L⁻¹)_ij, column j (lower triangular: i ≥ j).
    let mut li = [[0.0_f64; 6]; 6];
    for j in 0..6 {
        li[j][j] = 1.0 / l[(j, j)];
        for i in j + 1..6 {
            let acc = (j..i).fold(0.0, |acc, k| acc + l[(i, k)] * li[j][k]);
            li[j][i] = -acc / l[(i, i)];
        }
    }
    // (L⁻ᵀL⁻¹)_ab = Σ_{i ≥ max(a, b)} (L⁻¹)_ia (L⁻¹)_ib.
    let mut inv = Matrix6::zeros();
    for a in 0..6 {
        for b in 0..=a {
            let v = (a..6).fold(0.0, |acc, i| acc + li[a][i] * li[b][i]);
            inv[(a, b)] = v;
            inv[(b, a)] = v;
        }
    }
    Some(inv)
}

/// The semidefinite dual by a log-barrier path: returns λ near the dual optimum (a lower
/// bound `−λᵀr` on the optimum, since `M(λ) ≻ 0` along the path).
pub fn dual_barrier(n: &[Matrix6<f64>; 3], r: &Vector3<f64>) -> Option<Vector3<f64>> {
    // Maximise −rᵀλ/μ + log det M(λ), a self-concordant function of λ: the damped Newton step
    // t = 1/(1 + δ) (δ the Newton decrement) stays inside M ≻ 0 and increases it, so no line
    // search is needed; full steps once δ < 1/4 (quadratic convergence).
    let mut l = Vector3::zeros();
    let mut mu = 0.1;
    while mu > 1e-9 {
        for _ in 0..50 {
            let minv = psd_inverse(&m_of(n, &l))?;
            let p = [minv * n[0], minv * n[1], minv * n[2]];
            let g = Vector3::from_fn(|k, _| -r[k] / mu + p[k].trace());
            let h = Matrix3::from_fn(|a, b| p[a].component_mul(&p[b].transpose()).sum());
            let step = h.try_inverse()? * g;
            let delta2 = g.dot(&step);
            if delta2 < 1e-8 {
                break;
            }
            let delta = delta2.sqrt();
            let t = if delta > 0.25 {
                1.0 / (1.0 + delta)
            } else {
                1.0
            };
            l += step * t;
        }
        mu *= 0.02;
    }
    Some(l)
}

/// Number of seeds spread over the dual's null plane (half a turn: ±x are the same seed).
const DUAL_SEEDS: usize = 6;

/// Seeds from the dual: at the dual optimum the SDP relaxation's solution lives in the (near)
/// null space of `M(λ)`, of dimension one (tight: the global x itself) or two (a duality gap:
/// the global x lies close to that plane). Returns combinations `cos α v₁ + sin α v₂` of the
/// two eigenvectors of smallest eigenvalue, α in steps of 15°.
pub fn dual_seeds(n: &[Matrix6<f64>; 3], l: &Vector3<f64>) -> Vec<Vec6> {
    let eig = m_of(n, l).symmetric_eigen();
    let mut idx: Vec<usize> = (0..6).collect();
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let v1: Vec6 = eig.eigenvectors.column(idx[0]).into();
    let v2: Vec6 = eig.eigenvectors.column(idx[1]).into();
    (0..DUAL_SEEDS)
        .map(|k| {
            let a = k as f64 * std::f64::consts::PI / DUAL_SEEDS as f64;
            v1 * a.cos() + v2 * a.sin()
        })
        .collect()
}

/// Solve the unit problem for direction `r` (need not be exactly unit; the constraint is
/// `F̂(x) = r`). `seed` is an optional starting point (any scale, any sign).
pub fn solve_unit(
    n: &[Matrix6<f64>; 3],
    r: &Vector3<f64>,
    seed: Option<&Vec6>,
) -> Option<ExactSolution> {
    let try_from = |x0: &Vec6| -> Option<ExactSolution> {
        let (x, l, res) = kkt_from(n, r, x0, 30)?;
        Some(certify(n, x, l, res))
    };
    if let Some(s) = seed.and_then(try_from) {
        if s.certified {
            return Some(s);
        }
    }
    let dual = dual_barrier(n, r);
    let seeds: Vec<Vec6> = dual.map(|l| dual_seeds(n, &l)).unwrap_or_default();
    let bound = dual.map(|l| -r.dot(&l)).unwrap_or(f64::NAN);
    seed.into_iter()
        .copied()
        .chain(seeds)
        .filter_map(|x0| try_from(&x0))
        .min_by(|a, b| a.norm_sq().total_cmp(&b.norm_sq()))
        .map(|s| ExactSolution {
            dual_bound: bound,
            ..s
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CurrentForceModel, FluxForceModel, QuadraticForceModel};
    use rand::{Rng, SeedableRng};

    fn unit(rng: &mut impl Rng) -> Vector3<f64> {
        loop {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            if v.norm() > 0.1 && v.norm() < 1.0 {
                return v.normalize();
            }
        }
    }

    fn check_model(m: &QuadraticForceModel, seed: u64) {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut certified = 0;
        for case in 0..40 {
            let p = Vector3::new(
                rng.random_range(-0.09..0.09),
                rng.random_range(-0.09..0.09),
                rng.random_range(-0.09..0.09),
            );
            let r = unit(&mut rng);
            let n = m.n_matrices(&p);
            let s = solve_unit(&n, &r, None).expect("solved");
            if s.certified {
                certified += 1;
            } else {
                // Weak duality: the dual bound is below the optimum (and near it).
                assert!(s.dual_bound <= s.norm_sq() * (1.0 + 1e-9), "case {case}");
                assert!(s.dual_bound > 0.5 * s.norm_sq(), "case {case}");
            }
            // Constraint satisfied to 1e-9 relative (the bar for the exact method).
            let f = m.force_hat(&p, &s.x);
            assert!((f - r).norm() < 1e-12, "case {case}: {f:?} vs {r:?}");
            // No random multi-start finds a feasible point of smaller norm.
            for _ in 0..200 {
                let x0 = Vec6::from_fn(|_, _| rng.random_range(-1.0..1.0));
                if let Some((xl, _, _)) = kkt_from(&n, &r, &x0, 40) {
                    assert!(
                        xl.norm_squared() >= s.norm_sq() * (1.0 - 1e-9),
                        "case {case}: local {} < global {}",
                        xl.norm_squared(),
                        s.norm_sq()
                    );
                }
            }
        }
        // Some cases are proven global by the dual certificate (about a fifth; see the docs).
        assert!(certified > 0);
    }

    #[test]
    fn exact_allocation_is_the_global_minimum_for_currents() {
        check_model(&CurrentForceModel::hexapole_default().quadratic(), 1);
    }

    #[test]
    fn exact_allocation_is_the_global_minimum_for_fluxes() {
        check_model(&FluxForceModel::paper_000().quadratic().unwrap(), 2);
    }

    #[test]
    fn centre_optimum_matches_001_eq9() {
        // At the centre 001:(8)-(9) reduce the problem to three pair sums c: minimise
        // ⅛‖J(c)⁻¹ r‖² + ½‖c‖² (with the δÎ of 001:(3)). Minimise that by brute force on a grid
        // refined around its best point, and compare with the exact solver's ‖Î‖².
        let m = CurrentForceModel::hexapole_default().quadratic();
        let n = m.n_matrices(&Vector3::zeros());
        for r in [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.5, 0.81).normalize(),
        ] {
            let s = solve_unit(&n, &r, None).unwrap();
            let obj = |c: &Vector3<f64>| {
                let j = Matrix3::from_diagonal(&(c * 3.0)) - Matrix3::identity() * c.sum();
                j.try_inverse()
                    .map(|ji| (ji * r).norm_squared() / 8.0 + c.norm_squared() / 2.0)
                    .unwrap_or(f64::INFINITY)
            };
            let mut best = (f64::INFINITY, Vector3::zeros());
            let mut centre = Vector3::zeros();
            let mut span = 2.0;
            for _ in 0..30 {
                for a in -10..=10 {
                    for b in -10..=10 {
                        for c in -10..=10 {
                            let v =
                                centre + Vector3::new(a as f64, b as f64, c as f64) * (span / 10.0);
                            let o = obj(&v);
                            if o < best.0 {
                                best = (o, v);
                            }
                        }
                    }
                }
                centre = best.1;
                span *= 0.3;
            }
            assert!(
                (best.0 - s.norm_sq()).abs() < 1e-9 * s.norm_sq(),
                "{} vs {}",
                best.0,
                s.norm_sq()
            );
        }
    }

    #[test]
    fn null_space_step_solves_the_assembled_kkt_system() {
        // Random points and multipliers, so M(λ) is indefinite in most cases: the step must
        // solve the same 9×9 system as a general LU with pivoting. Measured worst difference
        // 2e-13 of the step; 1e-9 leaves room for worse-conditioned systems than these.
        let m = CurrentForceModel::hexapole_default().quadratic();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        let mut worst = 0.0_f64;
        for case in 0..500 {
            let p = Vector3::new(
                rng.random_range(-0.09..0.09),
                rng.random_range(-0.09..0.09),
                rng.random_range(-0.09..0.09),
            );
            let n = m.n_matrices(&p);
            let r = unit(&mut rng);
            let x = Vec6::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let l = Vector3::from_fn(|_, _| rng.random_range(-2.0..2.0));
            let k = KktResidual::from_cols([n[0] * x, n[1] * x, n[2] * x], &r, &x, &l);
            let mut kkt = SMatrix::<f64, 9, 9>::zeros();
            kkt.fixed_view_mut::<6, 6>(0, 0).copy_from(&m_of(&n, &l));
            for c in 0..3 {
                kkt.fixed_view_mut::<6, 1>(0, 6 + c).copy_from(&k.cols[c]);
                kkt.fixed_view_mut::<1, 6>(6 + c, 0)
                    .copy_from(&(k.cols[c].transpose() * 2.0));
            }
            let mut rhs = SVector::<f64, 9>::zeros();
            rhs.fixed_rows_mut::<6>(0).copy_from(&-k.r1);
            rhs.fixed_rows_mut::<3>(6).copy_from(&-k.r2);
            let want = kkt.lu().solve(&rhs).expect("nonsingular");
            let (dx, dl) = k.step(&n, &l).expect("nonsingular");
            let got = SVector::<f64, 9>::from_fn(|i, _| if i < 6 { dx[i] } else { dl[i - 6] });
            let err = (got - want).norm() / want.norm();
            worst = worst.max(err);
            assert!(err < 1e-9, "case {case}: {got} vs {want}");
        }
        eprintln!("null-space step against LU: worst relative difference {worst:.1e}");
    }

    #[test]
    fn psd_inverse_inverts_positive_definite_matrices_only() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
        for case in 0..100 {
            let a = Matrix6::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let m = a * a.transpose() + Matrix6::identity() * 0.1;
            let inv = psd_inverse(&m).expect("positive definite");
            // M M⁻¹ = I to the rounding of a condition number up to ~10³.
            assert!(
                (m * inv - Matrix6::identity()).amax() < 1e-10,
                "case {case}"
            );
            let negative = m - Matrix6::identity() * (m.symmetric_eigenvalues().max() * 1.01);
            assert!(psd_inverse(&negative).is_none(), "case {case}");
        }
    }

    #[test]
    fn a_rank_deficient_constraint_jacobian_is_singular() {
        // x = 0 makes every column N_k x zero: no step, not a NaN one.
        let m = CurrentForceModel::hexapole_default().quadratic();
        let n = m.n_matrices(&Vector3::new(0.02, -0.01, 0.03));
        let r = Vector3::new(0.0, 0.0, 1.0);
        let (x, l) = (Vec6::zeros(), Vector3::new(0.1, 0.2, 0.3));
        let k = KktResidual::from_cols([n[0] * x, n[1] * x, n[2] * x], &r, &x, &l);
        assert!(k.step(&n, &l).is_none());
    }
}
