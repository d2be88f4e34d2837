//! Two-robot force-to-current allocation of the multi-coil rig (002 III.D): the nonconvex
//! quadratically constrained quadratic program
//!
//! min ‖I‖²  subject to  Iᵀ Q_c I = f_c (c = 1..3·bodies),  |I_k| ≤ I_max,k,
//!
//! where F_{j,i} = Iᵀ Q_{j,i} I is the force on body j ([`super::force_quadratic_forms`]).
//!
//! * [`Qcqp::solve_local`]: Newton on the KKT conditions (a feasibility phase of minimum-norm
//!   Gauss–Newton steps, then Newton on ∇L = 2I − Jᵀλ = 0, g = 0 with a merit line search),
//!   analytic Jacobians J = [2 Q_c I], active-set bounds (one limit per coil: 002 has one for
//!   all, a hot coil's derated one is lower), and a second-order check: a KKT point
//!   whose reduced Hessian Zᵀ(E − Σλ_c Q_c)Z is not positive definite is a saddle, left along
//!   its negative curvature. Warm-started from the previous tick it converges in a few steps.
//! * [`Qcqp::solve_cold`]: multi-start of the local solver (002 App. C: one start finds the
//!   global minimum only part of the time), stopping at the first certified optimum.
//! * **Certificate.** At a KKT point the Lagrangian's matrix S(λ) = E − Σ λ_c Q_c satisfies
//!   S I = 0 and ‖I‖² = λᵀf. If S(λ) ⪰ 0, λ is feasible for the dual of the semidefinite
//!   relaxation and its value equals ‖I‖²: the point is the global minimum (zero duality
//!   gap). [`Solution::certified`] records it.
//! * [`Qcqp::sdp_bound`]: 002's semidefinite relaxation SDA, min tr 𝐉 s.t. tr(Q_c 𝐉) = f_c,
//!   𝐉 ⪰ 0, solved through its dual max fᵀλ s.t. S(λ) ⪰ 0 by a log-det barrier (Newton on six
//!   multipliers; every iterate is dual feasible, so fᵀλ is a valid lower bound on ‖I‖² at any
//!   stage); the primal 𝐉 = μS⁻¹ of the central path gives 002's rank-1 currents. SDANM adds
//!   w‖𝐉‖*; for 𝐉 ⪰ 0 the nuclear norm is the trace, so SDANM is SDA with objective (1+w) tr 𝐉:
//!   the same minimiser (tested). Deviation: not a general conic solver (the issue suggested
//!   Clarabel behind a BLAS feature); the dual has only 3·bodies variables, so a dedicated
//!   barrier method needs no system library.
//! * [`saturate_002_13`]: when no solution is within the limits, I* = I/α with
//!   α = max_k |I_k|/I_max,k (002:(13), per coil); every force scales by 1/α², direction kept.
//! * [`Qcqp::force_jacobian`]: 002:(16), with its condition number as the singularity measure
//!   of 002 App. B.

use nalgebra::{DMatrix, DVector, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{force_quadratic_forms, FieldModel};
use crate::{ActuationError, ForceAllocator};
use magservo_core::{ActuatorUnit, ForceRequest};

/// One body's request: its k_mag (A·m²/T), position (m) and the magnetic force it needs (N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyRequest {
    /// k_mag of 002:(10), A·m²/T.
    pub k_mag: f64,
    /// Position, m (rig frame).
    pub pos_m: Vector3<f64>,
    /// Force, N.
    pub force_n: Vector3<f64>,
}

/// The allocation problem at one instant, constraints scaled by `scale` (N/A²) to order one.
#[derive(Debug, Clone)]
pub struct Qcqp {
    n: usize,
    /// Q_c / scale.
    q: Vec<DMatrix<f64>>,
    /// f_c / scale, A².
    f: DVector<f64>,
    scale: f64,
    /// Limit of each coil, A.
    i_max: Vec<f64>,
}

/// A local solution.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Currents, A.
    pub currents_a: Vec<f64>,
    /// ‖I‖², A².
    pub sq_norm_a2: f64,
    /// Multipliers of the force constraints, A²/N.
    pub lambda: Vec<f64>,
    /// Relative force error ‖F(I) − f‖/‖f‖.
    pub force_error_rel: f64,
    /// S(λ) ⪰ 0: the global minimum of the problem without bounds (see the module doc).
    pub certified: bool,
    /// The currents were scaled down by 002:(13) (no solution within the limits).
    pub saturated: bool,
    /// Newton iterations (all phases, all starts).
    pub iterations: usize,
    /// Starts tried (cold solve; 1 for a local solve).
    pub starts: usize,
}

/// The SDP relaxation's result.
#[derive(Debug, Clone, PartialEq)]
pub struct SdpBound {
    /// Lower bound on ‖I‖² of every feasible current, A² (dual value fᵀλ).
    pub lower_bound_a2: f64,
    /// Duality gap of the last iterate, A² (n·μ).
    pub gap_a2: f64,
    /// 002's SDA currents: √σ₁ v₁ of the primal 𝐉, A.
    pub rank1_currents_a: Vec<f64>,
    /// Their relative force error.
    pub rank1_force_error_rel: f64,
    /// Barrier Newton iterations.
    pub iterations: usize,
}

/// Limits of the local solver.
const FEAS_ITERS: usize = 40;
const KKT_ITERS: usize = 40;
const ESCAPES: usize = 3;
/// A start whose constraint residual is within this fraction of ‖f‖ (a warm start, or an
/// active-set change) goes straight to Newton on the KKT system, without the feasibility
/// phase; if Newton does not reach a feasible point from there, the start is run again with it.
/// (Handing over to Newton at this residual in the middle of the phase, from a cold start,
/// fails about half the time.)
const NEWTON_FROM: f64 = 1e-2;
/// A phase that accepts [`SHORT_RUN`] steps in a row shorter than [`SHORT_STEP`] (of the full
/// Newton or Gauss–Newton step) is heading for a singular point of its Jacobian rather than a
/// solution, and gives up. Such runs went on to fail after 10–20 more steps of many trials each;
/// giving up sooner leaves every cold solve of the 1000-problem test unchanged (BENCHMARKS.md).
const SHORT_STEP: f64 = 1.0 / 8.0;
const SHORT_RUN: usize = 3;
/// Default number of starts of a cold solve (with the SDA start first): on the BatMag twin's
/// model 98.5% of random two-robot problems reach the best norm of 320 starts (BENCHMARKS.md).
pub const COLD_STARTS: usize = 16;
/// Relative duality gap of the SDP solve that seeds the cold solve.
const SDA_START_GAP: f64 = 1e-3;

impl Qcqp {
    /// The problem for `bodies` in `model`, currents limited to ±`i_max_a`.
    pub fn new(
        model: &dyn FieldModel,
        bodies: &[BodyRequest],
        i_max_a: f64,
    ) -> Result<Self, ActuationError> {
        let n = model.n_coils();
        if bodies.is_empty() || 3 * bodies.len() > n {
            return Err(ActuationError::BodyCount {
                bodies: (0..bodies.len()).collect(),
                supported: n / 3,
            });
        }
        if !(i_max_a > 0.0 && i_max_a.is_finite()) {
            return Err(ActuationError::BadParameter {
                name: "i_max_a",
                value: i_max_a,
                why: "must be finite and > 0",
            });
        }
        let mut q = Vec::with_capacity(3 * bodies.len());
        let mut f = Vec::with_capacity(3 * bodies.len());
        for b in bodies {
            for (what, v) in [("position", b.pos_m), ("force", b.force_n)] {
                if !v.iter().all(|x| x.is_finite()) {
                    return Err(ActuationError::NonFinite {
                        what,
                        value: [v.x, v.y, v.z],
                    });
                }
            }
            if !(b.k_mag > 0.0 && b.k_mag.is_finite()) {
                return Err(ActuationError::BadParameter {
                    name: "k_mag",
                    value: b.k_mag,
                    why: "must be finite and > 0",
                });
            }
        }
        let points: Vec<Vector3<f64>> = bodies.iter().map(|b| b.pos_m).collect();
        for (b, jet) in bodies.iter().zip(model.jets(&points)) {
            let qs = force_quadratic_forms(b.k_mag, &jet);
            for (i, qi) in qs.into_iter().enumerate() {
                q.push(qi);
                f.push(b.force_n[i]);
            }
        }
        let scale = q.iter().map(|m| m.norm()).sum::<f64>() / q.len() as f64;
        if !(scale > 0.0 && scale.is_finite()) {
            return Err(ActuationError::FieldModel(
                "the field model gives no force at the requested positions".into(),
            ));
        }
        for m in &mut q {
            *m /= scale;
        }
        Ok(Self {
            n,
            q,
            f: DVector::from_vec(f) / scale,
            scale,
            i_max: vec![i_max_a; n],
        })
    }

    /// The same problem with coil k limited to ±`limits_a[k]` (A), e.g. each coil's derated
    /// limit.
    pub fn with_coil_limits(mut self, limits_a: &[f64]) -> Result<Self, ActuationError> {
        if limits_a.len() != self.n {
            return Err(ActuationError::BadParameter {
                name: "coil limits",
                value: limits_a.len() as f64,
                why: "must give one limit per coil",
            });
        }
        if let Some(&bad) = limits_a.iter().find(|v| !(**v > 0.0 && v.is_finite())) {
            return Err(ActuationError::BadParameter {
                name: "coil limit",
                value: bad,
                why: "must be finite and > 0",
            });
        }
        self.i_max = limits_a.to_vec();
        Ok(self)
    }

    /// Each coil's limit, A.
    pub fn coil_limits_a(&self) -> &[f64] {
        &self.i_max
    }

    /// Number of coils.
    pub fn n_coils(&self) -> usize {
        self.n
    }

    /// Forces F_c(I), N.
    pub fn forces_n(&self, i: &[f64]) -> Vec<f64> {
        let v = DVector::from_column_slice(i);
        self.q
            .iter()
            .map(|q| v.dot(&(q * &v)) * self.scale)
            .collect()
    }

    /// g_c = Iᵀ Q_c I − f_c into `g` and, with `jac`, the scaled Jacobian rows 2 Q_c I (Q_c is
    /// symmetric) into it, row-major m × n: one product Q_c I per constraint, by hand
    /// (nalgebra's general product costs more than the 81 multiply-adds at this size).
    fn eval_into(&self, i: &[f64], g: &mut [f64], mut jac: Option<&mut [f64]>) {
        let n = self.n;
        for (c, q) in self.q.iter().enumerate() {
            let q = q.as_slice();
            g[c] = match jac.as_deref_mut() {
                Some(j) => {
                    // Column-major: column k of Q_c scaled by I_k.
                    let row = &mut j[c * n..(c + 1) * n];
                    row.fill(0.0);
                    for (k, &ik) in i.iter().enumerate() {
                        for (o, &qv) in row.iter_mut().zip(&q[k * n..(k + 1) * n]) {
                            *o += qv * ik;
                        }
                    }
                    let quad = row.iter().zip(i).map(|(a, b)| a * b).sum::<f64>();
                    row.iter_mut().for_each(|v| *v *= 2.0);
                    quad
                }
                // Iᵀ Q_c I column by column (no product vector stored).
                None => q
                    .chunks_exact(n)
                    .zip(i)
                    .map(|(col, ik)| ik * col.iter().zip(i).map(|(a, b)| a * b).sum::<f64>())
                    .sum(),
            } - self.f[c];
        }
    }

    /// The residual and the scaled Jacobian as nalgebra values.
    fn residual_and_jac(&self, i: &DVector<f64>) -> (DVector<f64>, DMatrix<f64>) {
        let (m, n) = (self.q.len(), self.n);
        let mut g = DVector::zeros(m);
        let mut j = vec![0.0; m * n];
        self.eval_into(i.as_slice(), g.as_mut_slice(), Some(&mut j));
        (g, DMatrix::from_row_slice(m, n, &j))
    }

    fn residual(&self, i: &DVector<f64>) -> DVector<f64> {
        let mut g = DVector::zeros(self.q.len());
        self.eval_into(i.as_slice(), g.as_mut_slice(), None);
        g
    }

    /// The KKT merit ‖∇_free L‖² + ‖g‖² at (I, λ), from g and the Jacobian `j` at I.
    fn merit(&self, i: &[f64], lambda: &[f64], free: &[usize], g: &[f64], j: &[f64]) -> f64 {
        let n = self.n;
        let grad = free
            .iter()
            .map(|&k| {
                let jl: f64 = lambda
                    .iter()
                    .enumerate()
                    .map(|(c, l)| j[c * n + k] * l)
                    .sum();
                let v = 2.0 * i[k] - jl;
                v * v
            })
            .sum::<f64>();
        grad + g.iter().map(|v| v * v).sum::<f64>()
    }

    /// Scaled Jacobian rows 2 Q_c I.
    fn jac(&self, i: &DVector<f64>) -> DMatrix<f64> {
        self.residual_and_jac(i).1
    }

    /// 002:(16): ∂F_c/∂I_k (N/A), one row per force component, and its condition number
    /// σ_max/σ_min (∞ when rank-deficient: a singular configuration, 002 App. B).
    pub fn force_jacobian(&self, i: &[f64]) -> (DMatrix<f64>, f64) {
        let j = self.jac(&DVector::from_column_slice(i)) * self.scale;
        let sv = j.clone().singular_values();
        let (mx, mn) = (sv.max(), sv.min());
        let cond = if mn > 0.0 { mx / mn } else { f64::INFINITY };
        (j, cond)
    }

    /// S(λ) into `out` (n × n; symmetric, so row- and column-major alike).
    fn s_into(&self, lambda: &[f64], out: &mut [f64]) {
        let n = self.n;
        out.fill(0.0);
        for k in 0..n {
            out[k * n + k] = 1.0;
        }
        for (q, l) in self.q.iter().zip(lambda) {
            for (sv, qv) in out.iter_mut().zip(q.as_slice()) {
                *sv -= qv * l;
            }
        }
    }

    /// S(λ) = E − Σ λ_c Q_c (scaled λ).
    fn s_matrix(&self, lambda: &DVector<f64>) -> DMatrix<f64> {
        let mut s = DMatrix::zeros(self.n, self.n);
        self.s_into(lambda.as_slice(), s.as_mut_slice());
        s
    }

    fn f_norm(&self) -> f64 {
        self.f.norm()
    }

    fn finish(&self, i: DVector<f64>, lambda: &DVector<f64>, iterations: usize) -> Solution {
        // S ⪰ 0 to rounding: S + 1e-9 E has a Cholesky factor.
        let n = self.n;
        let certified = (self.s_matrix(lambda) + DMatrix::identity(n, n) * 1e-9)
            .cholesky()
            .is_some();
        let g = self.residual(&i);
        Solution {
            sq_norm_a2: i.norm_squared(),
            currents_a: i.iter().copied().collect(),
            lambda: lambda.iter().map(|l| l / self.scale).collect(),
            force_error_rel: g.norm() / self.f_norm().max(f64::MIN_POSITIVE),
            certified,
            saturated: false,
            iterations,
            starts: 1,
        }
    }

    /// Newton on the KKT conditions from `start` (A) with the coils in `fixed` held at their
    /// value (`Some(I_k)`); `None` when it does not reach a feasible local minimum. Its steps
    /// run on buffers sized once per call, with the small dense solves written out
    /// ([`cholesky_solve`], [`lu_solve`]); g and J at the current point are kept from the
    /// line search that accepted it.
    fn local_fixed(&self, start: &DVector<f64>, fixed: &[Option<f64>]) -> Option<Solution> {
        let (n, m) = (self.n, self.q.len());
        let free: Vec<usize> = (0..n).filter(|&k| fixed[k].is_none()).collect();
        let nf = free.len();
        if nf < m {
            return None;
        }
        let mut i: Vec<f64> = start.iter().copied().collect();
        for (k, v) in fixed.iter().enumerate() {
            if let Some(v) = v {
                i[k] = *v;
            }
        }
        let tol = 1e-14 * self.f_norm().max(1e-300);
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mut iters = 0;
        let nk = nf + m;
        // g and J at the current point, and at a trial point.
        let (mut g, mut gt) = (vec![0.0; m], vec![0.0; m]);
        let (mut j, mut jt) = (vec![0.0; m * n], vec![0.0; m * n]);
        let mut trial = vec![0.0; n];
        let (mut lambda, mut tl) = (vec![0.0; m], vec![0.0; m]);
        let mut gram = vec![0.0; m * m];
        let mut step = vec![0.0; nf];
        let (mut kkt, mut d) = (vec![0.0; nk * nk], vec![0.0; nk]);
        let mut smat = vec![0.0; n * n];
        // J_f J_fᵀ (the free columns) into `gram`.
        let gram_of = |j: &[f64], gram: &mut [f64]| {
            for c in 0..m {
                for e in 0..m {
                    gram[c * m + e] = free.iter().map(|&k| j[c * n + k] * j[e * n + k]).sum();
                }
            }
        };
        // g and J are at i from here on: each change of i below evaluates them.
        self.eval_into(&i, &mut g, Some(&mut j));
        let mut newton_first = norm(&g) <= NEWTON_FROM * self.f_norm();
        let first = i.clone();
        let mut escape = 0;
        while escape <= ESCAPES {
            // Feasibility: minimum-norm Gauss–Newton steps on g(I) = 0.
            let mut gn = norm(&g);
            let mut short = 0;
            for _ in 0..FEAS_ITERS {
                if gn <= tol || newton_first {
                    break;
                }
                iters += 1;
                gram_of(&j, &mut gram);
                lambda.copy_from_slice(&g); // y = (J_f J_fᵀ)⁻¹ g
                cholesky_solve(&mut gram, m, &mut lambda)?;
                for (a, &k) in free.iter().enumerate() {
                    step[a] = (0..m).map(|c| j[c * n + k] * lambda[c]).sum();
                }
                let mut t = 1.0;
                loop {
                    trial.copy_from_slice(&i);
                    for (a, &k) in free.iter().enumerate() {
                        trial[k] -= t * step[a];
                    }
                    self.eval_into(&trial, &mut gt, Some(&mut jt));
                    let gtn = norm(&gt);
                    if gtn < (1.0 - 1e-4 * t) * gn {
                        std::mem::swap(&mut i, &mut trial);
                        std::mem::swap(&mut g, &mut gt);
                        std::mem::swap(&mut j, &mut jt);
                        gn = gtn;
                        break;
                    }
                    t *= 0.5;
                    if t < 1e-4 {
                        return None; // no descent: a singular or far start
                    }
                }
                short = if t < SHORT_STEP { short + 1 } else { 0 };
                if short >= SHORT_RUN {
                    return None; // the same, found sooner
                }
            }
            let feasible = gn <= 1e3 * tol || newton_first;
            if !feasible {
                return None;
            }
            // Multiplier estimate λ = (J_f J_fᵀ)⁻¹ J_f 2 I_f, then Newton on the KKT system.
            gram_of(&j, &mut gram);
            for (c, l) in lambda.iter_mut().enumerate() {
                *l = free.iter().map(|&k| j[c * n + k] * i[k]).sum::<f64>() * 2.0;
            }
            cholesky_solve(&mut gram, m, &mut lambda)?;
            let mut phi = self.merit(&i, &lambda, &free, &g, &j);
            let mut stalled = false;
            let mut short = 0;
            for _ in 0..KKT_ITERS {
                let gtol = 1e-13 * (1.0 + norm(&i));
                if phi.sqrt() <= gtol.max(tol) {
                    break;
                }
                iters += 1;
                // K = [[2 S_ff, −J_fᵀ], [J_f, 0]] (row-major), S = E − Σ λ_c Q_c;
                // right side −(2 I_f − J_fᵀλ), −g.
                // S in full, column-major (Q_c symmetric: column k is row k), then its rows.
                self.s_into(&lambda, &mut smat);
                for (a, &ka) in free.iter().enumerate() {
                    let row = &mut kkt[a * nk..(a + 1) * nk];
                    let srow = &smat[ka * n..(ka + 1) * n];
                    for (b, &kb) in free.iter().enumerate() {
                        row[b] = 2.0 * srow[kb];
                    }
                    let mut jl = 0.0;
                    for c in 0..m {
                        row[nf + c] = -j[c * n + ka];
                        jl += j[c * n + ka] * lambda[c];
                    }
                    d[a] = -(2.0 * i[ka] - jl);
                }
                for c in 0..m {
                    let row = &mut kkt[(nf + c) * nk..(nf + c + 1) * nk];
                    for (b, &kb) in free.iter().enumerate() {
                        row[b] = j[c * n + kb];
                    }
                    row[nf..].fill(0.0);
                    d[nf + c] = -g[c];
                }
                lu_solve(&mut kkt, nk, &mut d)?;
                let mut t = 1.0;
                loop {
                    trial.copy_from_slice(&i);
                    for (a, &kk) in free.iter().enumerate() {
                        trial[kk] += t * d[a];
                    }
                    for (c, l) in tl.iter_mut().enumerate() {
                        *l = lambda[c] + d[nf + c] * t;
                    }
                    self.eval_into(&trial, &mut gt, Some(&mut jt));
                    let tp = self.merit(&trial, &tl, &free, &gt, &jt);
                    if tp < (1.0 - 1e-4 * t) * phi {
                        std::mem::swap(&mut i, &mut trial);
                        std::mem::swap(&mut lambda, &mut tl);
                        std::mem::swap(&mut g, &mut gt);
                        std::mem::swap(&mut j, &mut jt);
                        phi = tp;
                        break;
                    }
                    t *= 0.5;
                    if t < 1e-6 {
                        stalled = true;
                        break;
                    }
                }
                short = if t < SHORT_STEP { short + 1 } else { 0 };
                if stalled || short >= SHORT_RUN {
                    break; // at rounding level, or stuck: the checks below decide
                }
            }
            if !(norm(&g) <= 1e3 * tol && i.iter().all(|v| v.is_finite())) {
                if newton_first {
                    // Again from the start, with the feasibility phase.
                    newton_first = false;
                    i.copy_from_slice(&first);
                    self.eval_into(&i, &mut g, Some(&mut j));
                    continue;
                }
                return None;
            }
            let (iv, lam) = (
                DVector::from_column_slice(&i),
                DVector::from_column_slice(&lambda),
            );
            // Second order: the reduced Hessian on the constraints' tangent space (none when
            // as many coils are free as there are constraints).
            if nf == m {
                return Some(self.finish(iv, &lam, iters));
            }
            let jf = DMatrix::from_fn(m, nf, |c, a| j[c * n + free[a]]);
            let h = self
                .s_matrix(&lam)
                .select_rows(free.iter())
                .select_columns(free.iter());
            // The fast test (Householder); the tangent space by Gram–Schmidt and the
            // eigen-decomposition only run at a saddle.
            if reduced_is_positive_definite(&jf, h.clone(), 1e-10) {
                return Some(self.finish(iv, &lam, iters));
            }
            let z = null_space(&jf);
            let red = z.transpose() * &h * &z;
            let eig = red.symmetric_eigen();
            let (imin, _) = eig
                .eigenvalues
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))?;
            // A saddle: step along the negative curvature and start again.
            let dir = &z * eig.eigenvectors.column(imin);
            let step = 0.3 * iv.norm().max(1e-3);
            for (a, &k) in free.iter().enumerate() {
                i[k] += step * dir[a];
            }
            self.eval_into(&i, &mut g, Some(&mut j));
            escape += 1;
        }
        None
    }

    /// The local solver from `start` (A), bounds by active set (see the module doc).
    pub fn solve_local(&self, start: &[f64]) -> Option<Solution> {
        self.solve_active_set(start, vec![None; self.n])
    }

    /// The local solver with the coils of `fixed` starting on their bounds: a free coil past
    /// its limit is put on it, a bound coil whose multiplier says the optimum lies inside is
    /// released (μ_k = −s_k (2I_k − (Jᵀλ)_k) ≥ 0 for a coil at s_k·I_max,k), one change per
    /// round.
    fn solve_active_set(&self, start: &[f64], mut fixed: Vec<Option<f64>>) -> Option<Solution> {
        let start = DVector::from_column_slice(start);
        let mut sol = match self.local_fixed(&start, &fixed) {
            Some(s) => s,
            None if fixed.iter().any(Option::is_some) => {
                fixed = vec![None; self.n];
                self.local_fixed(&start, &fixed)?
            }
            None => return None,
        };
        for _ in 0..2 * self.n {
            let worst = sol
                .currents_a
                .iter()
                .enumerate()
                .filter(|(k, v)| fixed[*k].is_none() && v.abs() > self.i_max[*k] * (1.0 + 1e-12))
                .max_by(|a, b| {
                    (a.1.abs() / self.i_max[a.0]).total_cmp(&(b.1.abs() / self.i_max[b.0]))
                })
                .map(|(k, v)| (k, *v));
            let change = if let Some((k, v)) = worst {
                fixed[k] = Some(self.i_max[k] * v.signum());
                true
            } else {
                // Multipliers of the bound coils (scaled units).
                let i = DVector::from_column_slice(&sol.currents_a);
                let lam = DVector::from_iterator(
                    sol.lambda.len(),
                    sol.lambda.iter().map(|l| l * self.scale),
                );
                let grad = &i * 2.0 - self.jac(&i).transpose() * lam;
                let release = (0..self.n)
                    .filter_map(|k| fixed[k].map(|b| (k, b.signum() * grad[k])))
                    .filter(|(_, g)| *g > 1e-9)
                    .max_by(|a, b| a.1.total_cmp(&b.1));
                match release {
                    Some((k, _)) => {
                        fixed[k] = None;
                        true
                    }
                    None => false,
                }
            };
            if !change {
                break;
            }
            let iters = sol.iterations;
            let from = DVector::from_column_slice(&sol.currents_a);
            // No solution with this active set: keep the last one (the caller scales it,
            // 002:(13), if it is outside the limits).
            let Some(mut next) = self.local_fixed(&from, &fixed) else {
                return Some(sol);
            };
            next.iterations += iters;
            sol = next;
        }
        if fixed.iter().any(Option::is_some) {
            // With bounds active the certificate of the unbounded problem does not apply.
            sol.certified = false;
        }
        Some(sol)
    }

    fn within_limits(&self, s: &Solution) -> bool {
        s.currents_a
            .iter()
            .zip(&self.i_max)
            .all(|(v, m)| v.abs() <= m * (1.0 + 1e-12))
    }

    /// Multi-start cold solve: `starts` starts — the rank-1 currents of a coarse SDP relaxation,
    /// then seeded random ones, each scaled so that its force has the requested magnitude —
    /// refined by [`Self::solve_local`]; stops early at a certified optimum within the limits.
    /// Returns the lowest-norm solution within the limits, else the lowest-norm one scaled by
    /// 002:(13).
    pub fn solve_cold(&self, starts: usize, seed: u64) -> Option<Solution> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut best_in: Option<Solution> = None;
        let mut best_any: Option<Solution> = None;
        let mut iters = 0;
        let mut tried = 0;
        // The first start is the rank-1 currents of a coarse SDP relaxation (002's SDA), which
        // lies in the global minimum's basin far more often than a random start.
        let sda = self.sdp(SDA_START_GAP).map(|b| b.rank1_currents_a);
        for s in 0..starts.max(1) {
            tried += 1;
            let d: Vec<f64> = match (&sda, s) {
                (Some(v), 0) => v.clone(),
                _ => (0..self.n)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect(),
            };
            let fd = DVector::from_vec(self.forces_n(&d)) / self.scale;
            let fd_norm = fd.norm();
            if fd_norm <= 0.0 {
                continue;
            }
            let t = (self.f_norm() / fd_norm).sqrt();
            let start: Vec<f64> = d.iter().map(|v| v * t).collect();
            let Some(s) = self.solve_local(&start) else {
                continue;
            };
            iters += s.iterations;
            let inside = self.within_limits(&s);
            let done = inside && s.certified;
            if inside && best_in.as_ref().is_none_or(|b| s.sq_norm_a2 < b.sq_norm_a2) {
                best_in = Some(s.clone());
            }
            if best_any
                .as_ref()
                .is_none_or(|b| s.sq_norm_a2 < b.sq_norm_a2)
            {
                best_any = Some(s);
            }
            if done {
                break;
            }
        }
        let mut out = match best_in {
            Some(s) => s,
            None => {
                let mut s = best_any?;
                s.currents_a = saturate_002_13(&s.currents_a, &self.i_max);
                s.sq_norm_a2 = s.currents_a.iter().map(|v| v * v).sum();
                let g = self.residual(&DVector::from_column_slice(&s.currents_a));
                s.force_error_rel = g.norm() / self.f_norm();
                s.saturated = true;
                s.certified = false;
                s
            }
        };
        out.iterations = iters;
        out.starts = tried;
        Some(out)
    }

    /// Warm solve from the previous currents `prev` (A); a failed or saddle-bound local solve
    /// falls back to [`Self::solve_cold`] with `starts`.
    pub fn solve_warm(&self, prev: &[f64], starts: usize, seed: u64) -> Option<Solution> {
        if prev.len() == self.n && prev.iter().any(|v| *v != 0.0) {
            // The previous tick's active set: coils that were on their bounds start there.
            let fixed = prev
                .iter()
                .zip(&self.i_max)
                .map(|(v, m)| (v.abs() >= m * (1.0 - 1e-12)).then(|| m * v.signum()))
                .collect();
            if let Some(s) = self.solve_active_set(prev, fixed) {
                if self.within_limits(&s) {
                    return Some(s);
                }
            }
        }
        self.solve_cold(starts, seed)
    }

    /// 002's SDA by its dual (see the module doc). `None` if the barrier cannot start.
    pub fn sdp_bound(&self) -> Option<SdpBound> {
        self.sdp(1e-10)
    }

    /// The same relaxation solved by Clarabel's interior-point SDP ([`super::conic`]), for
    /// cross-checks; None unless Clarabel reports it solved.
    #[cfg(feature = "sdp-openblas")]
    pub fn sdp_bound_clarabel(&self) -> Option<super::conic::ConicBound> {
        super::conic::trace_sdp(self.n, &self.q, &self.f)
    }

    /// The barrier method until the relative gap n·μ/fᵀλ is below `gap_rel`.
    fn sdp(&self, gap_rel: f64) -> Option<SdpBound> {
        let (m, n) = (self.q.len(), self.n);
        let nn = n * n;
        let f = self.f.as_slice();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let mut lambda = vec![0.0; m];
        let mut mu = 1.0;
        let mut iters = 0;
        // Buffers: S (then its factor), S⁻¹, A_c = S⁻¹Q_c (row-major; Q_c and S are
        // symmetric, so their column-major storage is also row-major), the Newton system.
        let (mut s, mut sinv) = (vec![0.0; nn], vec![0.0; nn]);
        let mut a = vec![0.0; m * nn];
        let (mut grad, mut hess, mut step) = (vec![0.0; m], vec![0.0; m * m], vec![0.0; m]);
        let mut trial = vec![0.0; m];
        // φ(λ) = fᵀλ + μ log det S(λ); None outside the cone (S not positive definite).
        let phi = |l: &[f64], mu: f64, s: &mut [f64]| -> Option<f64> {
            self.s_into(l, s);
            cholesky_factor(s, n)?;
            let logdet: f64 = (0..n).map(|k| 2.0 * s[k * n + k].ln()).sum();
            Some(dot(f, l) + mu * logdet)
        };
        loop {
            for _ in 0..50 {
                self.s_into(&lambda, &mut s);
                cholesky_factor(&mut s, n)?;
                cholesky_inverse(&s, n, &mut sinv);
                // A_c = S⁻¹Q_c; ∂/∂λ_c of μ log det S = −μ tr A_c, and the Hessian
                // μ tr(A_c A_d).
                for (c, q) in self.q.iter().enumerate() {
                    let q = q.as_slice();
                    let ac = &mut a[c * nn..(c + 1) * nn];
                    ac.fill(0.0);
                    for r in 0..n {
                        let row = &mut ac[r * n..(r + 1) * n];
                        for k in 0..n {
                            let sv = sinv[r * n + k];
                            for (o, qv) in row.iter_mut().zip(&q[k * n..(k + 1) * n]) {
                                *o += sv * qv;
                            }
                        }
                    }
                    grad[c] = f[c] - mu * (0..n).map(|k| ac[k * n + k]).sum::<f64>();
                }
                for c in 0..m {
                    for d in 0..=c {
                        let (ac, ad) = (&a[c * nn..(c + 1) * nn], &a[d * nn..(d + 1) * nn]);
                        let mut tr = 0.0;
                        for r in 0..n {
                            for k in 0..n {
                                tr += ac[r * n + k] * ad[k * n + r];
                            }
                        }
                        hess[c * m + d] = mu * tr;
                        hess[d * m + c] = mu * tr;
                    }
                }
                step.copy_from_slice(&grad);
                if cholesky_solve(&mut hess, m, &mut step).is_none() {
                    break;
                }
                let dec = dot(&grad, &step);
                iters += 1;
                if dec < 1e-14 * (1.0 + dot(f, &lambda).abs()) {
                    break;
                }
                let p0 = phi(&lambda, mu, &mut s)?;
                let mut t = 1.0;
                loop {
                    for (tv, (l, st)) in trial.iter_mut().zip(lambda.iter().zip(&step)) {
                        *tv = l + st * t;
                    }
                    if let Some(p) = phi(&trial, mu, &mut s) {
                        if p >= p0 + 1e-4 * t * dec {
                            std::mem::swap(&mut lambda, &mut trial);
                            break;
                        }
                    }
                    t *= 0.5;
                    if t < 1e-12 {
                        break;
                    }
                }
                if t < 1e-12 {
                    break;
                }
            }
            let bound = dot(f, &lambda);
            if n as f64 * mu <= gap_rel * bound.abs().max(1e-300) || iters > 2000 {
                break;
            }
            mu *= 0.2;
        }
        let n = n as f64;
        let lambda = DVector::from_vec(lambda);
        let s = self.s_matrix(&lambda);
        let j = s.cholesky()?.inverse() * mu;
        let eig = j.symmetric_eigen();
        let (imax, &emax) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))?;
        let i1: DVector<f64> = eig.eigenvectors.column(imax) * emax.max(0.0).sqrt();
        let g = self.residual(&i1);
        Some(SdpBound {
            lower_bound_a2: self.f.dot(&lambda),
            gap_a2: n * mu,
            rank1_currents_a: i1.iter().copied().collect(),
            rank1_force_error_rel: g.norm() / self.f_norm(),
            iterations: iters,
        })
    }
}

/// The multi-coil rig's [`ForceAllocator`]: every request's body (by id) has its k_mag; each
/// tick builds the [`Qcqp`] in the field model and solves it warm from the previous tick's
/// currents (cold, multi-start, on the first tick or when the warm solve fails). The frame is
/// the rig frame (the multi-coil rig has no separate actuation frame).
#[derive(Debug, Clone)]
pub struct MulticoilAllocation<M: FieldModel> {
    /// The field model.
    pub model: M,
    /// k_mag of each body, A·m²/T (index = body id).
    pub k_mag: Vec<f64>,
    /// Current limit of every coil, A.
    pub i_max_a: f64,
    /// Each coil's own limit, A, where set (it replaces `i_max_a`).
    pub coil_limits_a: Option<Vec<f64>>,
    /// Starts of a cold solve.
    pub starts: usize,
    /// Seed of the cold solve's random starts.
    pub seed: u64,
    /// The last tick's solution.
    pub last: Option<Solution>,
}

impl<M: FieldModel> MulticoilAllocation<M> {
    /// An allocator over `model` for bodies with `k_mag` (A·m²/T), currents within ±`i_max_a`.
    pub fn new(model: M, k_mag: Vec<f64>, i_max_a: f64) -> Self {
        Self {
            model,
            k_mag,
            i_max_a,
            coil_limits_a: None,
            starts: COLD_STARTS,
            seed: 1,
            last: None,
        }
    }

    /// The problem of `requests`.
    pub fn problem(&self, requests: &[ForceRequest]) -> Result<Qcqp, ActuationError> {
        let mut bodies = Vec::with_capacity(requests.len());
        for r in requests {
            let Some(&k) = self.k_mag.get(r.body) else {
                return Err(ActuationError::BodyCount {
                    bodies: requests.iter().map(|r| r.body).collect(),
                    supported: self.k_mag.len(),
                });
            };
            if !(r.pos_m.iter().all(|v| v.is_finite())) {
                return Err(ActuationError::NonFinite {
                    what: "position",
                    value: [r.pos_m.x, r.pos_m.y, r.pos_m.z],
                });
            }
            if let Some(region) = self.model.outside_region(&r.pos_m) {
                return Err(ActuationError::OutsideRegion {
                    pos_m: [r.pos_m.x, r.pos_m.y, r.pos_m.z],
                    region,
                });
            }
            bodies.push(BodyRequest {
                k_mag: k,
                pos_m: r.pos_m,
                force_n: r.force_m,
            });
        }
        let p = Qcqp::new(&self.model, &bodies, self.i_max_a)?;
        match &self.coil_limits_a {
            Some(l) => p.with_coil_limits(l),
            None => Ok(p),
        }
    }
}

impl<M: FieldModel + std::fmt::Debug> ForceAllocator for MulticoilAllocation<M> {
    fn n_coils(&self) -> usize {
        self.model.n_coils()
    }

    fn unit(&self) -> ActuatorUnit {
        ActuatorUnit::Amps
    }

    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError> {
        let p = self.problem(requests)?;
        let sol = match &self.last {
            Some(prev) => p.solve_warm(&prev.currents_a, self.starts, self.seed),
            None => p.solve_cold(self.starts, self.seed),
        };
        let Some(sol) = sol.filter(|s| s.currents_a.iter().all(|v| v.is_finite())) else {
            self.last = None;
            let f = requests.first().map_or(Vector3::zeros(), |r| r.force_m);
            return Err(ActuationError::Unsolved {
                what: "multi-coil allocation",
                direction: [f.x, f.y, f.z],
            });
        };
        let out = sol.currents_a.clone();
        self.last = Some(sol);
        Ok(out)
    }
}

/// Where the coils' supply readings come from: each coil's (voltage V, current A), `None`
/// for a coil the supply cannot read. The multi-coil twin's coil bank is one.
pub trait SupplyReadings: std::fmt::Debug {
    /// One reading per coil, now.
    fn readings(&mut self) -> Vec<Option<(f64, f64)>>;
}

/// [`MulticoilAllocation`] under thermal protection (002 II.B): before each tick's solve the
/// coils' temperatures are advanced by the thermal model over the tick with the last currents
/// and replaced by the supply's measurement where it has one (002:(2)); a coil at the stop
/// temperature is an allocation fault (the guard stops every coil), and otherwise each coil is
/// bounded by its own derated limit in the solve (a hot coil does not hold back the cool ones).
#[derive(Debug)]
pub struct ThermallyLimited<M: FieldModel, S: SupplyReadings> {
    /// The allocator; its `coil_limits_a` are set every tick.
    pub inner: MulticoilAllocation<M>,
    /// The temperatures and the limits they allow.
    pub protection: super::thermal::ThermalProtection,
    /// The supply.
    pub supply: S,
    /// Tick, s.
    pub dt_s: f64,
    last_a: Vec<f64>,
    started: bool,
}

impl<M: FieldModel, S: SupplyReadings> ThermallyLimited<M, S> {
    /// `inner` protected by `protection`, with the supply `supply`, at tick `dt_s` (s).
    pub fn new(
        inner: MulticoilAllocation<M>,
        protection: super::thermal::ThermalProtection,
        supply: S,
        dt_s: f64,
    ) -> Self {
        let n = protection.temperature_c.len();
        Self {
            inner,
            protection,
            supply,
            dt_s,
            last_a: vec![0.0; n],
            started: false,
        }
    }

    /// The lowest coil limit now, A.
    pub fn limit_a(&self) -> f64 {
        self.coil_limits_a()
            .into_iter()
            .fold(f64::INFINITY, f64::min)
    }

    /// Each coil's limit now, A: its derated one, at most the rating.
    pub fn coil_limits_a(&self) -> Vec<f64> {
        (0..self.protection.temperature_c.len())
            .map(|k| self.protection.limit_for(k).min(self.protection.limit_a))
            .collect()
    }
}

impl<M: FieldModel + std::fmt::Debug, S: SupplyReadings> ForceAllocator for ThermallyLimited<M, S> {
    fn n_coils(&self) -> usize {
        self.inner.n_coils()
    }

    fn unit(&self) -> ActuatorUnit {
        ActuatorUnit::Amps
    }

    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError> {
        if self.started {
            self.protection.step(&self.last_a, self.dt_s);
        }
        self.started = true;
        for (k, r) in self.supply.readings().into_iter().enumerate() {
            if let Some((v, i)) = r {
                self.protection.measure(k, v, i);
            }
        }
        if let Some(k) = self.protection.overheated() {
            self.last_a.iter_mut().for_each(|i| *i = 0.0);
            return Err(ActuationError::ThermalStop {
                coil: k + 1,
                temperature_c: self.protection.temperature_c[k],
                stop_c: self.protection.stop_c,
            });
        }
        self.inner.coil_limits_a = Some(self.coil_limits_a());
        match self.inner.allocate(requests) {
            Ok(i) => {
                self.last_a.clone_from(&i);
                Ok(i)
            }
            Err(e) => {
                self.last_a.iter_mut().for_each(|i| *i = 0.0);
                Err(e)
            }
        }
    }
}

/// Relative force error ‖F(I) − f‖/‖f‖ over all `bodies` when the currents `i_a` (A) drive
/// the field `model` (e.g. a twin's true field, to see what a model's error costs).
pub fn force_error_rel(model: &dyn FieldModel, bodies: &[BodyRequest], i_a: &[f64]) -> f64 {
    let (mut e, mut f) = (0.0, 0.0);
    for b in bodies {
        let jet = model.jet(&b.pos_m);
        let got = super::dipole_force(b.k_mag, &jet.field_t(i_a), &jet.gradient_t_per_m(i_a));
        e += (got - b.force_n).norm_squared();
        f += b.force_n.norm_squared();
    }
    (e / f.max(f64::MIN_POSITIVE)).sqrt()
}

/// Whether Zᵀ H Z + `shift`·E is positive definite (a Cholesky factor exists), Z an orthonormal
/// basis of the null space of `jf` (m × n, full row rank) and H symmetric n × n. Z is the
/// last n − m columns of Q in the Householder QR Q R = `jf`ᵀ; Qᵀ H Q is formed by applying the
/// m reflections to H from both sides, and its trailing block is Zᵀ H Z.
fn reduced_is_positive_definite(jf: &DMatrix<f64>, mut h: DMatrix<f64>, shift: f64) -> bool {
    let (m, n) = jf.shape();
    let mut a = jf.transpose();
    let mut v = vec![0.0; n];
    for c in 0..m {
        let norm = (c..n).map(|r| a[(r, c)] * a[(r, c)]).sum::<f64>().sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if a[(c, c)] > 0.0 { -norm } else { norm };
        for r in c..n {
            v[r] = a[(r, c)];
        }
        v[c] -= alpha;
        let vv: f64 = v[c..].iter().map(|x| x * x).sum();
        // P = E − 2 v vᵀ/vᵀv on rows c..n: a ← P a (its later columns), h ← P h P (P h,
        // transposed, is h P: h is symmetric).
        let reflect = |col: &mut [f64]| {
            let f = 2.0 * (c..n).map(|r| v[r] * col[r]).sum::<f64>() / vv;
            for r in c..n {
                col[r] -= f * v[r];
            }
        };
        for col in c + 1..m {
            reflect(a.column_mut(col).as_mut_slice());
        }
        for _side in 0..2 {
            for col in 0..n {
                reflect(h.column_mut(col).as_mut_slice());
            }
            h.transpose_mut();
        }
    }
    let k = n - m;
    let red = DMatrix::from_fn(k, k, |r, c| {
        h[(m + r, m + c)] + if r == c { shift } else { 0.0 }
    });
    red.cholesky().is_some()
}

/// Solves A x = b for symmetric positive definite A (row-major n × n, overwritten by its
/// Cholesky factor L in the lower triangle), x into `b`; None unless A is positive definite.
fn cholesky_solve(a: &mut [f64], n: usize, b: &mut [f64]) -> Option<()> {
    cholesky_factor(a, n)?;
    for r in 0..n {
        b[r] = (b[r] - (0..r).map(|k| a[r * n + k] * b[k]).sum::<f64>()) / a[r * n + r];
    }
    for r in (0..n).rev() {
        b[r] = (b[r] - (r + 1..n).map(|k| a[k * n + r] * b[k]).sum::<f64>()) / a[r * n + r];
    }
    Some(())
}

/// (L Lᵀ)⁻¹ into `out` (row-major n × n) from the factor `l` of [`cholesky_factor`]: L⁻¹ by
/// forward substitution, then L⁻ᵀL⁻¹.
fn cholesky_inverse(l: &[f64], n: usize, out: &mut [f64]) {
    // W = L⁻¹ (lower), into the upper triangle's mirror: out holds W row-major first.
    out.fill(0.0);
    for c in 0..n {
        for r in c..n {
            let rhs = f64::from(u8::from(r == c));
            let acc: f64 = (c..r).map(|k| l[r * n + k] * out[k * n + c]).sum();
            out[r * n + c] = (rhs - acc) / l[r * n + r];
        }
    }
    // (Wᵀ W)_ij = Σ_k W_ki W_kj over k ≥ max(i, j); computed into a copy.
    let w = out.to_vec();
    for i in 0..n {
        for j in 0..=i {
            let v: f64 = (i..n).map(|k| w[k * n + i] * w[k * n + j]).sum();
            out[i * n + j] = v;
            out[j * n + i] = v;
        }
    }
}

/// The Cholesky factor L of symmetric A (row-major n × n) in place, in its lower triangle; None
/// unless A is positive definite.
fn cholesky_factor(a: &mut [f64], n: usize) -> Option<()> {
    for r in 0..n {
        for c in 0..=r {
            let s = a[r * n + c] - (0..c).map(|k| a[r * n + k] * a[c * n + k]).sum::<f64>();
            if r == c {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                a[r * n + r] = s.sqrt();
            } else {
                a[r * n + c] = s / a[c * n + c];
            }
        }
    }
    Some(())
}

/// Solves A x = b (row-major n × n, overwritten) by Gaussian elimination with partial
/// pivoting, x into `b`; None when a pivot is zero or not finite (A singular).
fn lu_solve(a: &mut [f64], n: usize, b: &mut [f64]) -> Option<()> {
    for col in 0..n {
        let p = (col..n).max_by(|&x, &y| a[x * n + col].abs().total_cmp(&a[y * n + col].abs()))?;
        let piv = a[p * n + col];
        if piv == 0.0 || !piv.is_finite() {
            return None;
        }
        if p != col {
            for k in col..n {
                a.swap(p * n + k, col * n + k);
            }
            b.swap(p, col);
        }
        let (top, rest) = a.split_at_mut((col + 1) * n);
        let pivot_row = &top[col * n..];
        let inv = 1.0 / piv;
        for (r, row) in rest.chunks_exact_mut(n).enumerate() {
            let f = row[col] * inv;
            if f != 0.0 {
                for (v, pv) in row[col + 1..].iter_mut().zip(&pivot_row[col + 1..]) {
                    *v -= f * pv;
                }
                b[col + 1 + r] -= f * b[col];
            }
        }
    }
    for r in (0..n).rev() {
        b[r] = (b[r] - (r + 1..n).map(|k| a[r * n + k] * b[k]).sum::<f64>()) / a[r * n + r];
    }
    Some(())
}

/// An orthonormal basis (columns) of the null space of the m × n matrix `j` (full row rank):
/// Gram–Schmidt on j's rows, then on the unit vectors, keeping the n − m that remain largest.
fn null_space(j: &DMatrix<f64>) -> DMatrix<f64> {
    let (m, n) = j.shape();
    let mut basis: Vec<DVector<f64>> = Vec::with_capacity(n);
    let orth = |v: DVector<f64>, basis: &mut Vec<DVector<f64>>| {
        let mut v = v;
        for _ in 0..2 {
            for b in basis.iter() {
                let d = b.dot(&v);
                v.axpy(-d, b, 1.0);
            }
        }
        v
    };
    for r in 0..m {
        let v = orth(j.row(r).transpose(), &mut basis);
        let nv = v.norm();
        basis.push(if nv > 0.0 { v / nv } else { v });
    }
    let mut out = Vec::with_capacity(n - m);
    for _ in m..n {
        let best = (0..n)
            .map(|k| {
                orth(
                    DVector::from_fn(n, |i, _| f64::from(u8::from(i == k))),
                    &mut basis,
                )
            })
            .max_by(|a, b| a.norm().total_cmp(&b.norm()));
        let Some(v) = best else { break };
        let v = &v / v.norm();
        basis.push(v.clone());
        out.push(v);
    }
    DMatrix::from_columns(&out)
}

/// 002:(13): I* = I/α with α = max_k |I_k|/I_max,k when α > 1 (else I unchanged), coil k's
/// limit `i_max_a[k]` (002 has one for all). Every force, quadratic in I, scales by 1/α², its
/// direction kept.
pub fn saturate_002_13(i_a: &[f64], i_max_a: &[f64]) -> Vec<f64> {
    let alpha = i_a
        .iter()
        .zip(i_max_a)
        .map(|(v, m)| v.abs() / m)
        .fold(0.0, f64::max);
    if alpha > 1.0 {
        i_a.iter().map(|v| v / alpha).collect()
    } else {
        i_a.to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::super::{k_mag, HarmonicFieldModel};
    use super::*;
    use crate::multicoil::harmonic::HarmonicBasis;

    /// A 9-coil harmonic model with coil-like fields: each coil a point dipole 45 mm out,
    /// fitted exactly enough by order 4 over ±17.5 mm (test fixture, not the twin).
    fn model() -> HarmonicFieldModel {
        let nb = HarmonicBasis::new(4).len();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let coeffs = DMatrix::from_fn(nb, 9, |j, _| {
            let l = HarmonicBasis::new(4).lm(j).0 as f64;
            let x: f64 = StandardNormal.sample(&mut rng);
            0.01 * x / l.powi(2)
        });
        HarmonicFieldModel::new(4, Vector3::zeros(), 0.0175, coeffs).expect("model")
    }

    fn problem(seed: u64, i_max: f64) -> Qcqp {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut v = || -> f64 { StandardNormal.sample(&mut rng) };
        let k1 = k_mag(350e-6, 1000.0);
        let k2 = k_mag(250e-6, 1000.0);
        let b1 = BodyRequest {
            k_mag: k1,
            pos_m: Vector3::new(v(), v(), v()) * 4e-3,
            force_n: Vector3::new(v(), v(), v()) * 2e-6,
        };
        let b2 = BodyRequest {
            k_mag: k2,
            pos_m: Vector3::new(v(), v(), v()) * 4e-3,
            force_n: Vector3::new(v(), v(), v()) * 1e-6,
        };
        Qcqp::new(&model(), &[b1, b2], i_max).expect("problem")
    }

    #[test]
    fn local_solution_satisfies_kkt_and_forces() {
        let p = problem(1, 100.0);
        let s = p.solve_cold(64, 1).expect("solution");
        assert!(s.force_error_rel < 1e-10, "{s:?}");
        // KKT: I = Σ λ_c Q_c I (stationarity of the Lagrangian), unscaled λ.
        let i = DVector::from_column_slice(&s.currents_a);
        let mut r = i.clone();
        for (q, l) in p.q.iter().zip(&s.lambda) {
            r -= q * &i * (l * p.scale);
        }
        assert!(r.norm() < 1e-9 * i.norm(), "stationarity {}", r.norm());
        // ‖I‖² = λᵀf.
        let lf: f64 = s
            .lambda
            .iter()
            .zip(p.f.iter())
            .map(|(l, f)| l * f * p.scale)
            .sum();
        assert!((lf - s.sq_norm_a2).abs() < 1e-9 * s.sq_norm_a2);
    }

    #[test]
    fn sdp_bound_is_below_every_feasible_norm_and_tight_when_certified() {
        // Some seeds have a certified solution (the relaxation is tight: 0 and 5), most not.
        let mut tight = 0;
        for seed in 0..10 {
            let p = problem(seed, 100.0);
            let b = p.sdp_bound().expect("bound");
            let mut certified = None;
            for start_seed in 0..20 {
                if let Some(s) = p.solve_cold(1, start_seed) {
                    if s.force_error_rel < 1e-9 {
                        assert!(
                            b.lower_bound_a2 <= s.sq_norm_a2 * (1.0 + 1e-9),
                            "seed {seed}: bound {} > {}",
                            b.lower_bound_a2,
                            s.sq_norm_a2
                        );
                        if s.certified {
                            certified = Some(s.sq_norm_a2);
                        }
                    }
                }
            }
            if let Some(v) = certified {
                tight += 1;
                assert!(
                    (b.lower_bound_a2 - v).abs() < 1e-6 * v,
                    "seed {seed}: {} vs {v}",
                    b.lower_bound_a2
                );
            }
        }
        assert!(tight >= 1, "no tight case: the tightness check never ran");
    }

    #[cfg(feature = "sdp-openblas")]
    #[test]
    fn the_sdp_bound_matches_clarabels_conic_solution() {
        // Our dual barrier (1e-10 relative gap) against Clarabel's primal–dual interior point
        // (1e-12 tolerances) on the same relaxation: agreement to 1e-7 relative leaves room
        // for both solvers' stopping rules.
        for seed in 0..10 {
            let p = problem(seed, 100.0);
            let ours = p.sdp_bound().expect("barrier").lower_bound_a2;
            let theirs = p.sdp_bound_clarabel().expect("clarabel");
            assert!(
                (ours - theirs.lower_bound_a2).abs() <= 1e-7 * ours.abs(),
                "seed {seed}: barrier {ours} vs clarabel {theirs:?}"
            );
        }
    }

    #[test]
    fn multistart_matches_exhaustive_search() {
        // 200 starts are the "exhaustive" reference; the default cold solve must reach the same
        // minimum norm.
        for seed in 0..8 {
            let p = problem(100 + seed, 100.0);
            let mut best = f64::INFINITY;
            for s in 0..200 {
                if let Some(sol) = p.solve_local(&{
                    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1000 + s);
                    (0..9)
                        .map(|_| StandardNormal.sample(&mut rng))
                        .collect::<Vec<f64>>()
                }) {
                    best = best.min(sol.sq_norm_a2);
                }
            }
            let cold = p.solve_cold(32, 7).expect("cold");
            assert!(
                cold.sq_norm_a2 <= best * (1.0 + 1e-9),
                "seed {seed}: {} vs {best}",
                cold.sq_norm_a2
            );
        }
    }

    #[test]
    fn sdanm_is_sda_with_a_rescaled_objective() {
        // min (1+w) tr J: dual max fᵀλ s.t. (1+w)E − ΣλQ ⪰ 0, i.e. λ_w = (1+w) λ and the same J.
        let p = problem(3, 100.0);
        let a = p.sdp_bound().expect("sda");
        let w = 0.7;
        let mut scaled = p.clone();
        for q in &mut scaled.q {
            *q /= 1.0 + w;
        }
        let b = scaled.sdp_bound().expect("sdanm");
        assert!((b.lower_bound_a2 - (1.0 + w) * a.lower_bound_a2).abs() < 1e-6 * b.lower_bound_a2);
        let ia = DVector::from_column_slice(&a.rank1_currents_a);
        let ib = DVector::from_column_slice(&b.rank1_currents_a) / (1.0 + w).sqrt();
        assert!((ia.norm() - ib.norm()).abs() < 1e-4 * ia.norm());
    }

    #[test]
    fn householder_test_agrees_with_the_reduced_hessians_eigenvalues() {
        // Random 6 × 8 constraints and symmetric H with eigenvalues of both signs: the fast
        // test says positive definite exactly when the smallest eigenvalue of Zᵀ H Z
        // (Gram–Schmidt Z) is above −shift; both outcomes occur.
        let mut x = 0.41f64;
        let mut next = || {
            x = (x * 9301.0 + 0.4927).fract();
            2.0 * x - 1.0
        };
        let (mut pd, mut not) = (0, 0);
        for trial in 0..200 {
            let jf = DMatrix::from_fn(6, 8, |_, _| next());
            let a = DMatrix::from_fn(8, 8, |_, _| next());
            let h = (&a + a.transpose()) * 0.5 + DMatrix::identity(8, 8) * (0.02 * trial as f64);
            let z = null_space(&jf);
            let red = z.transpose() * &h * &z;
            let min = red.symmetric_eigen().eigenvalues.min();
            let fast = reduced_is_positive_definite(&jf, h.clone(), 1e-10);
            if min.abs() > 1e-9 {
                assert_eq!(fast, min > 0.0, "trial {trial}: smallest eigenvalue {min}");
            }
            if fast {
                pd += 1;
            } else {
                not += 1;
            }
        }
        assert!(pd > 20 && not > 20, "{pd} definite, {not} not");
    }

    #[test]
    fn the_dense_solvers_solve() {
        let mut x = 0.17f64;
        let mut next = || {
            x = (x * 9301.0 + 0.4927).fract();
            2.0 * x - 1.0
        };
        for n in [1, 6, 14] {
            let a = DMatrix::from_fn(n, n, |_, _| next());
            let b = DVector::from_fn(n, |_, _| next());
            // Row-major copies; the LU one with a zero diagonal block as in the KKT matrix.
            let mut k = a.clone();
            if n > 6 {
                k.view_mut((n - 6, n - 6), (6, 6)).fill(0.0);
            }
            let want = k.clone().lu().solve(&b).expect("regular");
            let mut rows: Vec<f64> = k.transpose().as_slice().to_vec();
            let mut got = b.as_slice().to_vec();
            lu_solve(&mut rows, n, &mut got).expect("regular");
            let err = (DVector::from_vec(got) - &want).amax();
            assert!(err < 1e-10 * want.amax(), "lu n = {n}: {err}");
            let spd = &a * a.transpose() + DMatrix::identity(n, n) * 0.1;
            let want = spd.clone().cholesky().expect("spd").solve(&b);
            let mut rows: Vec<f64> = spd.transpose().as_slice().to_vec();
            let mut got = b.as_slice().to_vec();
            cholesky_solve(&mut rows, n, &mut got).expect("spd");
            let err = (DVector::from_vec(got) - &want).amax();
            assert!(err < 1e-10 * want.amax(), "cholesky n = {n}: {err}");
            let mut fac: Vec<f64> = spd.as_slice().to_vec();
            cholesky_factor(&mut fac, n).expect("spd");
            let mut inv = vec![0.0; n * n];
            cholesky_inverse(&fac, n, &mut inv);
            let want = spd.clone().try_inverse().expect("regular");
            let err = (DMatrix::from_row_slice(n, n, &inv) - &want).amax();
            assert!(err < 1e-10 * want.amax(), "inverse n = {n}: {err}");
            // Not positive definite, singular: None.
            let mut neg: Vec<f64> = (-spd).transpose().as_slice().to_vec();
            assert!(cholesky_solve(&mut neg, n, &mut b.as_slice().to_vec()).is_none());
            let mut zero = vec![0.0; n * n];
            assert!(lu_solve(&mut zero, n, &mut b.as_slice().to_vec()).is_none());
        }
    }

    #[test]
    fn null_space_is_orthonormal_and_annihilated() {
        let p = problem(6, 100.0);
        let s = p.solve_cold(8, 1).expect("solution");
        let j = p.jac(&DVector::from_column_slice(&s.currents_a));
        let z = null_space(&j);
        assert_eq!(z.shape(), (9, 3));
        assert!((&j * &z).amax() < 1e-12 * j.amax());
        assert!((z.transpose() * &z - DMatrix::identity(3, 3)).amax() < 1e-12);
    }

    #[test]
    fn saturation_keeps_every_force_direction() {
        let p = problem(4, 100.0);
        let s = p.solve_cold(16, 1).expect("solution");
        let lim = 0.5 * s.currents_a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let sat = saturate_002_13(&s.currents_a, &[lim; 9]);
        assert!(sat.iter().all(|v| v.abs() <= lim * (1.0 + 1e-15)));
        let (f0, f1) = (p.forces_n(&s.currents_a), p.forces_n(&sat));
        for (a, b) in f0.iter().zip(&f1) {
            assert!((b - a / 4.0).abs() < 1e-12 * a.abs().max(1e-12), "{a} {b}");
        }
        // The cold solve with that limit is within it: on the bounds (active set) or scaled.
        let tight = p.clone().with_coil_limits(&[lim; 9]).expect("limits");
        let t = tight.solve_cold(16, 1).expect("bounded");
        assert!(
            t.currents_a.iter().all(|v| v.abs() <= lim * (1.0 + 1e-12)),
            "{t:?}"
        );
        assert!(t.saturated || t.force_error_rel < 1e-9);
    }

    /// Robot 1 at (1, 0, 0) mm asking (1, 0, 2) µN, robot 2 at (−3, 2, 1) mm asking (0, −1, 1) µN.
    fn two_requests() -> [ForceRequest; 2] {
        [
            ForceRequest {
                body: 0,
                force_m: Vector3::new(1e-6, 0.0, 2e-6),
                pos_m: Vector3::new(1e-3, 0.0, 0.0),
            },
            ForceRequest {
                body: 1,
                force_m: Vector3::new(0.0, -1e-6, 1e-6),
                pos_m: Vector3::new(-3e-3, 2e-3, 1e-3),
            },
        ]
    }

    #[test]
    fn force_allocator_warm_starts_and_refuses_unknown_bodies() {
        let m = model();
        let mut a =
            MulticoilAllocation::new(m, vec![k_mag(350e-6, 1000.0), k_mag(250e-6, 1000.0)], 100.0);
        let mut req = two_requests();
        let i0 = a.allocate(&req).expect("cold");
        assert_eq!(i0.len(), 9);
        assert!(a.last.as_ref().expect("kept").starts >= 1);
        req[0].pos_m.x += 10e-6;
        let i1 = a.allocate(&req).expect("warm");
        let last = a.last.as_ref().expect("kept");
        assert_eq!(last.starts, 1, "a small step is solved warm");
        assert!(last.force_error_rel < 1e-12);
        let d: f64 = i0
            .iter()
            .zip(&i1)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            d < 0.05 * last.sq_norm_a2.sqrt(),
            "warm solution moved by {d} A"
        );
        req[1].body = 2;
        assert!(matches!(
            a.allocate(&req),
            Err(ActuationError::BodyCount { .. })
        ));
        assert_eq!(a.unit(), ActuatorUnit::Amps);
    }

    /// A supply that reports every coil at one temperature through 002:(1).
    #[derive(Debug)]
    struct HotSupply(f64);

    impl SupplyReadings for HotSupply {
        fn readings(&mut self) -> Vec<Option<(f64, f64)>> {
            let r = crate::multicoil::thermal::CoilThermal::batmag_cooled().resistance;
            (0..9)
                .map(|_| Some((r.resistance_ohm(self.0), 1.0)))
                .collect()
        }
    }

    #[test]
    fn thermal_protection_derates_the_limit_and_stops_at_120_c() {
        use crate::multicoil::thermal::{CoilThermal, ThermalProtection};
        let req = two_requests();
        let alloc = || {
            MulticoilAllocation::new(
                model(),
                vec![k_mag(350e-6, 1000.0), k_mag(250e-6, 1000.0)],
                2.5,
            )
        };
        let prot = || ThermalProtection::new(CoilThermal::batmag_cooled(), 9, 2.5);
        // 110 °C measured (V = 1 A · R(110 °C)): half the rating, and the solve keeps to it.
        let mut a = ThermallyLimited::new(alloc(), prot(), HotSupply(110.0), 0.04);
        let i = a.allocate(&req).expect("within the derated limit");
        assert!((a.limit_a() - 1.25).abs() < 1e-9, "{}", a.limit_a());
        assert!(i.iter().all(|v| v.abs() <= 1.25 + 1e-9), "{i:?}");
        // 121 °C: a thermal stop naming the coil.
        let mut a = ThermallyLimited::new(alloc(), prot(), HotSupply(121.0), 0.04);
        match a.allocate(&req) {
            Err(ActuationError::ThermalStop {
                coil,
                temperature_c,
                ..
            }) => {
                assert_eq!(coil, 1);
                assert!((temperature_c - 121.0).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    /// Coil 1 (index 0) read at `hot_c`, the others at 20 °C.
    #[derive(Debug)]
    struct OneHotCoil(f64);

    impl SupplyReadings for OneHotCoil {
        fn readings(&mut self) -> Vec<Option<(f64, f64)>> {
            let r = crate::multicoil::thermal::CoilThermal::batmag_cooled().resistance;
            (0..9)
                .map(|k| {
                    let t = if k == 0 { self.0 } else { 20.0 };
                    Some((r.resistance_ohm(t), 1.0))
                })
                .collect()
        }
    }

    #[test]
    fn a_hot_coil_is_bounded_by_its_own_limit_and_the_cool_ones_by_theirs() {
        use crate::multicoil::thermal::{CoilThermal, ThermalProtection};
        let req = two_requests();
        let alloc = MulticoilAllocation::new(
            model(),
            vec![k_mag(350e-6, 1000.0), k_mag(250e-6, 1000.0)],
            2.5,
        );
        // The unconstrained optimum, and the coil that carries the most.
        let free = alloc.clone().allocate(&req).expect("solution");
        let peak = free.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        // Scale the request so that its optimum needs 2 A on its busiest coil, and heat coil 1
        // (110 °C: derated to 1.25 A) — coil 1 carries some current in that optimum.
        assert!(free[0].abs() > 0.05 * peak, "{free:?}");
        let s = (2.0 / peak).powi(2);
        let req: Vec<ForceRequest> = req
            .iter()
            .map(|r| ForceRequest {
                force_m: r.force_m * s,
                ..*r
            })
            .collect();
        let prot = ThermalProtection::new(CoilThermal::batmag_cooled(), 9, 2.5);
        let mut a = ThermallyLimited::new(alloc.clone(), prot, OneHotCoil(110.0), 0.04);
        let i = a.allocate(&req).expect("within the limits");
        let limits = a.coil_limits_a();
        assert!((limits[0] - 1.25).abs() < 1e-9 && limits[1..].iter().all(|l| *l == 2.5));
        for (k, (v, l)) in i.iter().zip(&limits).enumerate() {
            assert!(
                v.abs() <= l * (1.0 + 1e-9),
                "coil {}: {v} A over {l} A",
                k + 1
            );
        }
        // The force is met exactly, and some cool coil carries more than the hot one may: the
        // old single bound (the hottest coil's, for all) would have forbidden it.
        let p = alloc.problem(&req).expect("problem");
        let got = p.forces_n(&i);
        let want: Vec<f64> = req.iter().flat_map(|r| r.force_m.iter().copied()).collect();
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() < 1e-6 * w.abs().max(1e-9),
                "{got:?} vs {want:?}"
            );
        }
        assert!(i[1..].iter().any(|v| v.abs() > 1.25), "{i:?}");
        // Bad limits are errors naming the key.
        assert!(p.clone().with_coil_limits(&[1.0; 8]).is_err());
        assert!(p.with_coil_limits(&[f64::NAN; 9]).is_err());
    }

    #[test]
    fn jacobian_is_002_16_and_bad_requests_are_errors() {
        let p = problem(2, 100.0);
        let s = p.solve_cold(16, 1).expect("solution");
        let (j, cond) = p.force_jacobian(&s.currents_a);
        let h = 1e-7;
        for k in 0..9 {
            let mut a = s.currents_a.clone();
            let mut b = s.currents_a.clone();
            a[k] += h;
            b[k] -= h;
            let (fa, fb) = (p.forces_n(&a), p.forces_n(&b));
            for c in 0..6 {
                let fd = (fa[c] - fb[c]) / (2.0 * h);
                assert!((fd - j[(c, k)]).abs() < 1e-6 * j.amax());
            }
        }
        assert!(cond.is_finite() && cond >= 1.0);
        // At I = 0 every force and the Jacobian vanish: singular (002 App. B).
        assert!(p.force_jacobian(&[0.0; 9]).1.is_infinite());
        let m = model();
        let bad = BodyRequest {
            k_mag: 1e-4,
            pos_m: Vector3::new(f64::NAN, 0.0, 0.0),
            force_n: Vector3::zeros(),
        };
        assert!(Qcqp::new(&m, &[bad], 2.5).is_err());
        let four = [bad; 4];
        assert!(Qcqp::new(&m, &four, 2.5).is_err());
    }
}
