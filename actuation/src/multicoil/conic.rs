//! 002's SDP relaxation solved by a general conic solver, Clarabel (feature `sdp-openblas`):
//! a cross-check of the dual log-det barrier in [`super::allocation`], which is what the
//! allocator runs.
//!
//! **Problem** (002 App. C, SDA): `min tr 𝐉` subject to `tr(Q_c 𝐉) = f_c` (the six force
//! constraints) and `𝐉 ⪰ 0` (n × n, n the coil count). In Clarabel's form
//! `min qᵀx s.t. Ax + s = b, s ∈ K`: x holds 𝐉's upper triangle column by column (𝐉_ij
//! unscaled), `q` is 1 on the diagonal entries, the zero cone carries the force rows (`Q_ii` on
//! the diagonal, `2 Q_ij` off it, so that `rowᵀx = tr(Q 𝐉)`), and the PSD triangle cone
//! `s = svec(𝐉)` (off-diagonal entries × √2, Clarabel's convention) with `A = −diag(1 or √2)`,
//! `b = 0`.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector};

/// Clarabel's solution of the relaxation.
#[derive(Debug, Clone, PartialEq)]
pub struct ConicBound {
    /// The optimum `tr 𝐉`, A² (a lower bound on every feasible ‖I‖²).
    pub lower_bound_a2: f64,
    /// Clarabel's primal–dual gap at the end, A².
    pub gap_a2: f64,
    /// Interior-point iterations.
    pub iterations: u32,
}

/// Solve `min tr 𝐉, tr(q_c 𝐉) = f_c, 𝐉 ⪰ 0` with Clarabel; None unless it reports solved.
pub(crate) fn trace_sdp(n: usize, q: &[DMatrix<f64>], f: &DVector<f64>) -> Option<ConicBound> {
    let nvec = n * (n + 1) / 2;
    let sqrt2 = std::f64::consts::SQRT_2;
    // Column-by-column upper triangle: index of (i, j), i ≤ j.
    let entries: Vec<(usize, usize)> = (0..n).flat_map(|j| (0..=j).map(move |i| (i, j))).collect();
    let cost: Vec<f64> = entries
        .iter()
        .map(|&(i, j)| if i == j { 1.0 } else { 0.0 })
        .collect();
    let m = q.len();
    let mut a = vec![vec![0.0; nvec]; m + nvec];
    for (c, qc) in q.iter().enumerate() {
        for (k, &(i, j)) in entries.iter().enumerate() {
            a[c][k] = if i == j {
                qc[(i, i)]
            } else {
                qc[(i, j)] + qc[(j, i)]
            };
        }
    }
    for (k, &(i, j)) in entries.iter().enumerate() {
        a[m + k][k] = if i == j { -1.0 } else { -sqrt2 };
    }
    let a = CscMatrix::from(&a);
    let p = CscMatrix::zeros((nvec, nvec));
    let mut b: Vec<f64> = f.iter().copied().collect();
    b.extend(std::iter::repeat_n(0.0, nvec));
    let cones = [
        SupportedConeT::ZeroConeT(m),
        SupportedConeT::PSDTriangleConeT(n),
    ];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-12)
        .tol_gap_rel(1e-12)
        .tol_feas(1e-12)
        .build()
        .ok()?;
    let mut solver = DefaultSolver::new(&p, &cost, &a, &b, &cones, settings).ok()?;
    solver.solve();
    let sol = &solver.solution;
    matches!(
        sol.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    )
    .then(|| ConicBound {
        lower_bound_a2: sol.obj_val,
        gap_a2: (sol.obj_val - sol.obj_val_dual).abs(),
        iterations: sol.iterations,
    })
}
