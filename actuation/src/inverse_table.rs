//! Direction-dependent quadratic inverse models 001:(10)–(12) (000:(3)): the real-time
//! approximations of the exact allocation.
//!
//! For the unit force direction r(φ, θ) each normalised input is a quadratic form in the
//! augmented position `𝒫 = [x̂, ŷ, ẑ, 1]ᵀ`: `x_i ≈ 𝒫ᵀ D_i(φ, θ) 𝒫` with a symmetric 4×4 `D_i`
//! (ten coefficients: `x̂², ŷ², ẑ², x̂ŷ, x̂ẑ, ŷẑ, x̂, ŷ, ẑ, 1`).
//!
//! * **Taylor** 001:(10)–(11): `D_i = [½H_i ½G_i; ½G_iᵀ x_i(0)]` from the exact optimum at the
//!   centre, its gradient `G_i` and Hessian `H_i` in p̂, taken by central differences of the exact
//!   solution (step `step_m`; the truncation error, O(step²), is far below the model's own error).
//! * **Least squares** 001:(12): the ten coefficients fitted to the optimal allocation at an
//!   `n × n × n` grid of positions filling a cube of half-width `half_range_m` (the paper fits
//!   the 45 µm cube of the first octant; we fit the whole ±45 µm cube so that one table serves
//!   every octant; fitting only the octant was measured to be no better).
//!
//! **What is fitted: the optimal branch, followed.** The global minimum-norm allocation is
//! only piecewise smooth in position and direction: several KKT branches compete and exchange
//! the minimum (mostly near the diagonal planes between two pole axes), and a branch can end
//! in a fold inside the cube. A quadratic cannot fit a jump, so each node fits the branch that
//! is globally optimal at the centre, followed outwards by continuation (Newton on the KKT
//! equations in small steps), over the positions that branch reaches; seam cells keep every
//! branch present at their corners (see [`InverseTable::unit_input`]).
//!
//! **Which branch a node fits.** The centre-optimal branch when it reaches every fit position;
//! otherwise the least-norm centre KKT point whose branch does (a branch that folds inside the
//! cube cannot be fitted), and the cell keeps the folding one and the branches that take over
//! the optimum beyond its fold as further candidates (seam sets). Among a seam cell's
//! candidates, the smallest input whose force is within 1% of the best wins (10% for
//! `ls-newton`, whose refinement fixes the rest).
//!
//! **Measured accuracy** (`magservo allocate --sweep`; 3000 random requests in the ±45 µm cube):
//! force error median 0.74%, 95th percentile 1.8%, 99th 2.6%, worst 5.4% (one sample); the sweep's
//! per-distance maxima stay under 5% up to R = 60 µm, 5.1% at 60–65 µm and 7.5% in the cube's
//! corners (R up to 78 µm); 4.4% at the centre, where only the direction interpolation near
//! seams is left. In the paper's own cube, the first octant [0, 45 µm]³ (001:Fig.5), the worst
//! over 20,000 random requests is 4.95%: 001:Fig.6's "under 5%" holds there, narrowly; over the
//! whole ±45 µm cube it does not in the corners of the other octants (BENCHMARKS.md keeps what
//! the branch handling and a finer direction grid changed).

use nalgebra::{Matrix4, SMatrix, SVector, Vector3};

use crate::branch_seeds::BranchSeeds;
use crate::exact::{
    abs_cos, dual_barrier, dual_seeds, kkt_from, kkt_newton, multipliers_for, solve_unit,
};
use crate::force_model::{QuadraticForceModel, Vec6};
use crate::{ActuationError, N_POLES};

/// Number of coefficients of one quadratic form in 𝒫.
pub const N_COEFF: usize = 10;

/// Monomials `[x̂², ŷ², ẑ², x̂ŷ, x̂ẑ, ŷẑ, x̂, ŷ, ẑ, 1]`.
#[inline]
pub fn monomials(p: &Vector3<f64>) -> [f64; N_COEFF] {
    [
        p.x * p.x,
        p.y * p.y,
        p.z * p.z,
        p.x * p.y,
        p.x * p.z,
        p.y * p.z,
        p.x,
        p.y,
        p.z,
        1.0,
    ]
}

/// The regular (θ, φ) grid of unit directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DirectionGrid {
    /// Nodes in θ ∈ [0, π], both ends included.
    pub n_theta: usize,
    /// Nodes in φ ∈ [0, 2π), periodic.
    pub n_phi: usize,
}

impl DirectionGrid {
    /// A grid with the given angular step in degrees (θ and φ).
    pub fn with_step_deg(step_deg: f64) -> Result<Self, ActuationError> {
        if !(step_deg.is_finite() && step_deg > 0.5 && step_deg <= 45.0) {
            return Err(ActuationError::BadParameter {
                name: "direction_step_deg",
                value: step_deg,
                why: "must be in (0.5, 45] degrees",
            });
        }
        Ok(Self {
            n_theta: (180.0 / step_deg).round() as usize + 1,
            n_phi: (360.0 / step_deg).round() as usize,
        })
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.n_theta * self.n_phi
    }

    /// Always false (a grid has nodes).
    pub fn is_empty(&self) -> bool {
        false
    }

    fn d_theta(&self) -> f64 {
        std::f64::consts::PI / (self.n_theta - 1) as f64
    }

    fn d_phi(&self) -> f64 {
        2.0 * std::f64::consts::PI / self.n_phi as f64
    }

    /// (θ, φ) of node `(t, p)`, rad.
    pub fn angles(&self, t: usize, p: usize) -> (f64, f64) {
        (t as f64 * self.d_theta(), p as f64 * self.d_phi())
    }

    /// Unit direction of node `(t, p)`.
    pub fn direction(&self, t: usize, p: usize) -> Vector3<f64> {
        let (th, ph) = self.angles(t, p);
        Vector3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos())
    }

    /// Cell corner `(t0, q0)` and fractional position `(ft, fq)` of unit direction `r`.
    #[inline]
    pub fn locate_frac(&self, r: &Vector3<f64>) -> (usize, usize, f64, f64) {
        let th = r.z.clamp(-1.0, 1.0).acos();
        let mut ph = r.y.atan2(r.x);
        if ph < 0.0 {
            ph += 2.0 * std::f64::consts::PI;
        }
        let t = th / self.d_theta();
        let q = ph / self.d_phi();
        let t0 = (t.floor() as usize).min(self.n_theta - 2);
        let q0 = q.floor() as usize;
        (t0, q0 % self.n_phi, t - t0 as f64, q - q0 as f64)
    }

    /// The cell (index `t0·n_phi + q0` of its first corner) around unit direction `r`, as
    /// [`DirectionGrid::locate`] numbers it.
    #[inline]
    pub fn locate_frac_cell(&self, r: &Vector3<f64>) -> usize {
        let (t0, q0, _, _) = self.locate_frac(r);
        self.node(t0, q0)
    }

    /// The index of node `(t, q)`, which also numbers the cell whose first corner it is.
    #[inline]
    pub fn node(&self, t: usize, q: usize) -> usize {
        t * self.n_phi + q
    }

    /// The 4×4 stencil of node indices around cell `(t0, q0)` (θ clamped at the poles, φ
    /// periodic), row-major in (θ, φ) from `(t0 − 1, q0 − 1)`.
    pub fn stencil(&self, t0: usize, q0: usize) -> [usize; 16] {
        std::array::from_fn(|k| {
            let t =
                (t0 as isize + (k / 4) as isize - 1).clamp(0, self.n_theta as isize - 1) as usize;
            let q = (q0 as isize + (k % 4) as isize - 1).rem_euclid(self.n_phi as isize) as usize;
            self.node(t, q)
        })
    }

    /// The cell (index of its first corner) around unit direction `r`, and its four corner
    /// nodes `(t0,q0), (t0,q1), (t0+1,q0), (t0+1,q1)` with their bilinear weights.
    #[inline]
    pub fn locate(&self, r: &Vector3<f64>) -> (usize, [(usize, f64); 4]) {
        self.corners(self.locate_frac(r))
    }

    /// [`DirectionGrid::locate`] from [`DirectionGrid::locate_frac`]'s `(t0, q0, ft, fq)`.
    #[inline]
    pub fn corners(
        &self,
        (t0, q0, ft, fq): (usize, usize, f64, f64),
    ) -> (usize, [(usize, f64); 4]) {
        let q1 = (q0 + 1) % self.n_phi;
        (
            self.node(t0, q0),
            [
                (self.node(t0, q0), (1.0 - ft) * (1.0 - fq)),
                (self.node(t0, q1), (1.0 - ft) * fq),
                (self.node(t0 + 1, q0), ft * (1.0 - fq)),
                (self.node(t0 + 1, q1), ft * fq),
            ],
        )
    }
}

/// Which inverse model a table holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableKind {
    /// 001:(10)–(11).
    Taylor,
    /// 001:(12).
    LeastSquares,
}

/// A direction-tabulated quadratic inverse model (see the module docs).
#[derive(Debug, Clone)]
pub struct InverseTable {
    /// Taylor or least squares.
    pub kind: TableKind,
    /// The direction grid.
    pub grid: DirectionGrid,
    /// LS: half-width of the fitted cube; Taylor: the finite-difference step, m.
    pub range_m: f64,
    /// LS: grid points per axis of the fit (1 for Taylor).
    pub points_per_axis: usize,
    /// Per node: ten coefficients for each of the six inputs.
    coeffs: Vec<NodeCoeffs>,
    /// Seam cells (index `t·n_phi + q` of the cell's first corner): one complete set of corner
    /// coefficients per branch present in the cell, as indices into `seam_pool`.
    seams: std::collections::HashMap<usize, Vec<[u32; 4]>>,
    /// The distinct corner coefficient sets of the seam branches (most repeat across the
    /// cells sharing a node: 23 MB as copies, 8 MB pooled, at the default grid).
    seam_pool: Vec<NodeCoeffs>,
    /// Per cell: the signs aligning its 4×4 stencil to the cell's first corner when the whole
    /// stencil is on one branch (bicubic interpolation), None otherwise (bilinear).
    stencil_signs: Vec<Option<[f64; 16]>>,
    /// The model the table inverts (seam cells check each branch's force with it).
    model: QuadraticForceModel,
    /// Seeds of the other KKT branches per direction × position cell (least squares only).
    branch_seeds: BranchSeeds,
}

/// Borrowed parts of an [`InverseTable`] (the codec's view).
pub(crate) struct TableParts<'a> {
    pub coeffs: &'a [NodeCoeffs],
    pub seams: &'a std::collections::HashMap<usize, Vec<[u32; 4]>>,
    pub seam_pool: &'a [NodeCoeffs],
    pub stencil_signs: &'a [Option<[f64; 16]>],
    pub model: &'a QuadraticForceModel,
    pub branch_seeds: &'a BranchSeeds,
}

/// The seam branches' corner sets as indices into a pool of the distinct ones (bitwise).
fn pool_seams(
    seams: std::collections::HashMap<usize, Vec<[NodeCoeffs; 4]>>,
) -> (
    std::collections::HashMap<usize, Vec<[u32; 4]>>,
    Vec<NodeCoeffs>,
) {
    let mut pool: Vec<NodeCoeffs> = Vec::new();
    let mut index: std::collections::HashMap<Vec<u64>, u32> = std::collections::HashMap::new();
    let mut id = |c: &NodeCoeffs| -> u32 {
        let bits: Vec<u64> = c.iter().flatten().flatten().map(|v| v.to_bits()).collect();
        *index.entry(bits).or_insert_with(|| {
            pool.push(*c);
            (pool.len() - 1) as u32
        })
    };
    let mut cells: Vec<_> = seams.into_iter().collect();
    cells.sort_by_key(|(cell, _)| *cell);
    let pooled = cells
        .into_iter()
        .map(|(cell, sets)| {
            (
                cell,
                sets.iter().map(|set| set.each_ref().map(&mut id)).collect(),
            )
        })
        .collect();
    (pooled, pool)
}

/// Catmull–Rom weights for the four samples around fraction `f` ∈ [0, 1].
#[inline]
fn catmull_rom(f: f64) -> [f64; 4] {
    let (f2, f3) = (f * f, f * f * f);
    [
        0.5 * (-f3 + 2.0 * f2 - f),
        0.5 * (3.0 * f3 - 5.0 * f2 + 2.0),
        0.5 * (-3.0 * f3 + 4.0 * f2 + f),
        0.5 * (f3 - f2),
    ]
}

fn scale_coeffs(c: &NodeCoeffs, s: f64) -> NodeCoeffs {
    c.map(|oct| oct.map(|row| row.map(|v| v * s)))
}

/// Exact unit solutions at the centre for every node, signs aligned continuously.
fn centre_solutions(
    model: &QuadraticForceModel,
    grid: DirectionGrid,
) -> Result<Vec<Vec6>, ActuationError> {
    let n0 = model.n_matrices(&Vector3::zeros());
    let mut out: Vec<Vec6> = Vec::with_capacity(grid.len());
    for t in 0..grid.n_theta {
        for p in 0..grid.n_phi {
            let pole = t == 0 || t == grid.n_theta - 1;
            if pole && p > 0 {
                let first = out[t * grid.n_phi];
                out.push(first);
                continue;
            }
            let r = grid.direction(t, p);
            let prev = if p > 0 {
                Some(out[grid.node(t, p) - 1])
            } else if t > 0 {
                Some(out[(t - 1) * grid.n_phi])
            } else {
                None
            };
            let s = solve_unit(&n0, &r, prev.as_ref()).ok_or(ActuationError::Unsolved {
                what: "exact allocation at the centre",
                direction: r.into(),
            })?;
            let mut x = s.x;
            if let Some(prev) = prev {
                if prev.dot(&x) < 0.0 {
                    x = -x;
                }
            }
            out.push(x);
        }
    }
    Ok(out)
}

/// The KKT branch through the centre solution `x0`, followed to `p̂` by continuation: Newton on
/// the KKT equations along `p̂·t`, t from 0 to 1 in `steps` steps, halving a step that fails
/// (down to 1/64 of the path; a continuation step that needs more than ten Newton iterations
/// has left the branch). None where the branch cannot be followed: it folds (meets
/// another KKT branch and ends) before `p̂`.
fn track(
    model: &QuadraticForceModel,
    p_hat: &Vector3<f64>,
    r: &Vector3<f64>,
    x0: &Vec6,
    steps: usize,
) -> Option<Vec6> {
    track_between(model, &Vector3::zeros(), p_hat, r, x0, steps)
}

/// [`track`] from `from` (where `x0` is a KKT point) to `to`.
fn track_between(
    model: &QuadraticForceModel,
    from: &Vector3<f64>,
    to: &Vector3<f64>,
    r: &Vector3<f64>,
    x0: &Vec6,
    steps: usize,
) -> Option<Vec6> {
    let mut x = *x0;
    let mut l = multipliers_for(&model.n_matrices(from), &x);
    let mut t = 0.0;
    let mut dt = 1.0 / steps as f64;
    while t < 1.0 - 1e-12 {
        let tn = (t + dt).min(1.0);
        let n = model.n_matrices(&(from + (to - from) * tn));
        match kkt_newton(&n, r, x, l, 10) {
            Some((xn, ln, _)) if (xn - x).norm() < 0.2 * x.norm() => {
                x = xn;
                l = ln;
                t = tn;
            }
            _ if dt > 1.0 / 64.0 => dt *= 0.5,
            _ => return None,
        }
    }
    Some(x)
}

/// [`track`], or where the branch ends, the exact optimum seeded there, sign-aligned.
fn track_or_exact(
    model: &QuadraticForceModel,
    p_hat: &Vector3<f64>,
    r: &Vector3<f64>,
    x0: &Vec6,
) -> Result<Vec6, ActuationError> {
    if let Some(x) = track(model, p_hat, r, x0, 1) {
        return Ok(x);
    }
    let s = solve_unit(&model.n_matrices(p_hat), r, Some(x0)).ok_or(ActuationError::Unsolved {
        what: "optimal allocation",
        direction: (*r).into(),
    })?;
    Ok(if s.x.dot(x0) < 0.0 { -s.x } else { s.x })
}

/// Number of octants with their own coefficients.
pub const N_OCT: usize = 8;

/// The ten coefficients of each input at one node, per octant of p̂ (index: bit 0 set for
/// x̂ < 0, bit 1 for ŷ < 0, bit 2 for ẑ < 0). The Taylor model has the same coefficients in all
/// eight.
pub type NodeCoeffs = [[[f64; N_COEFF]; N_POLES]; N_OCT];

/// The octant index of p̂ (see [`NodeCoeffs`]).
#[inline]
pub fn octant(p: &Vector3<f64>) -> usize {
    usize::from(p.x < 0.0) | (usize::from(p.y < 0.0) << 1) | (usize::from(p.z < 0.0) << 2)
}

/// The input `Σ_n w_n Σ_j c_n,ij m_j` of weighted nodes in octant `o` at monomials `m`. The
/// nodes' coefficients are blended first (contiguous FMAs over the octant's 60 values) and the
/// blend evaluated once, each input's sum in two halves so that its adds are not one chain.
#[inline]
fn blend_octant<'a>(
    nodes: impl Iterator<Item = (&'a NodeCoeffs, f64)>,
    o: usize,
    m: &[f64; N_COEFF],
) -> Vec6 {
    let mut acc = [0.0_f64; N_POLES * N_COEFF];
    for (c, w) in nodes {
        for (a, v) in acc.iter_mut().zip(c[o].as_flattened()) {
            *a += w * v;
        }
    }
    let (ma, mb) = m.split_at(N_COEFF / 2);
    let half = |c: &[f64], m: &[f64]| c.iter().zip(m).map(|(c, m)| c * m).sum::<f64>();
    Vec6::from_fn(|i, _| {
        let (a, b) = acc[N_COEFF * i..N_COEFF * (i + 1)].split_at(N_COEFF / 2);
        half(a, ma) + half(b, mb)
    })
}

/// For a node's direction and centre optimum: the branch to fit (its centre point) and further
/// branches its cells should hold.
type Analyse<'a> = dyn Fn(&Vector3<f64>, &Vec6) -> (Vec6, Vec<Vec6>) + 'a;

/// How one node's coefficients are obtained from its direction and centre solution.
type NodeFit<'a> = dyn Fn(&Vector3<f64>, &Vec6) -> Result<NodeCoeffs, ActuationError> + 'a;

/// Follow the centre KKT branch through `x_from` (direction `r_from`) to direction `r_to`
/// in small steps of the direction.
fn track_direction(
    n0: &[nalgebra::Matrix6<f64>; 3],
    r_from: &Vector3<f64>,
    r_to: &Vector3<f64>,
    x_from: &Vec6,
) -> Option<Vec6> {
    let steps = 8;
    let mut x = *x_from;
    let mut l = multipliers_for(n0, &x);
    for k in 1..=steps {
        let t = k as f64 / steps as f64;
        let r = (r_from * (1.0 - t) + r_to * t).normalize();
        let (xn, ln, _) = kkt_newton(n0, &r, x, l, 30)?;
        x = xn;
        l = ln;
    }
    Some(x)
}

impl InverseTable {
    fn build(
        model: &QuadraticForceModel,
        grid: DirectionGrid,
        kind: TableKind,
        range_m: f64,
        points_per_axis: usize,
        fit: &NodeFit<'_>,
        analyse: &Analyse<'_>,
    ) -> Result<Self, ActuationError> {
        let optimal = centre_solutions(model, grid)?;
        let mut centre = optimal.clone();
        let mut extra: Vec<Vec<Vec6>> = vec![Vec::new(); grid.len()];
        for t in 0..grid.n_theta {
            for p in 0..grid.n_phi {
                let node = grid.node(t, p);
                let pole = t == 0 || t == grid.n_theta - 1;
                if pole && p > 0 {
                    let first = t * grid.n_phi;
                    centre[node] = centre[first];
                    extra[node] = extra[first].clone();
                    continue;
                }
                let (chosen, more) = analyse(&grid.direction(t, p), &optimal[node]);
                centre[node] = chosen;
                extra[node] = more;
            }
        }
        let mut coeffs: Vec<NodeCoeffs> = Vec::with_capacity(grid.len());
        for t in 0..grid.n_theta {
            for p in 0..grid.n_phi {
                let node = grid.node(t, p);
                let pole = t == 0 || t == grid.n_theta - 1;
                if pole && p > 0 {
                    let first = coeffs[t * grid.n_phi];
                    coeffs.push(first);
                    continue;
                }
                coeffs.push(fit(&grid.direction(t, p), &centre[node])?);
            }
        }
        // Cells whose corners lie on different branches (or whose signs disagree: the sign choice
        // cannot be continuous across a seam) get one complete, sign-aligned corner set per branch.
        let n0 = model.n_matrices(&Vector3::zeros());
        let mut seams = std::collections::HashMap::new();
        let mut fit_cache: Vec<Vec<(Vec6, NodeCoeffs)>> = vec![Vec::new(); grid.len()];
        for t in 0..grid.n_theta - 1 {
            for q in 0..grid.n_phi {
                let q1 = (q + 1) % grid.n_phi;
                let corners = [(t, q), (t, q1), (t + 1, q), (t + 1, q1)];
                let ids = corners.map(|(a, b)| grid.node(a, b));
                // Branches present in the cell: each corner's fitted branch and, where the
                // chooser replaced it, also its centre-optimal one. Membership by continuation in
                // the direction at the centre: corner c's point x is on representative k's branch
                // when following k's solution to c's direction lands on ±x.
                // `tracked[k][c]` is that continued solution (sign as it arrives).
                let dirs = corners.map(|(a, b)| grid.direction(a, b));
                let same = |x: &Vec6, y: &Vec6| abs_cos(x, y) > 0.999;
                let mut tracked: Vec<[Option<Vec6>; 4]> = Vec::new();
                let mut rep_corner: Vec<usize> = Vec::new();
                for c in 0..4 {
                    let mut points = vec![centre[ids[c]]];
                    if !same(&optimal[ids[c]], &centre[ids[c]]) {
                        points.push(optimal[ids[c]]);
                    }
                    points.extend(extra[ids[c]].iter().copied());
                    for rep in points {
                        if tracked
                            .iter()
                            .any(|row| row[c].is_some_and(|x| same(&x, &rep)))
                        {
                            continue;
                        }
                        tracked.push(std::array::from_fn(|d| {
                            if d == c {
                                Some(rep)
                            } else {
                                track_direction(&n0, &dirs[c], &dirs[d], &rep)
                            }
                        }));
                        rep_corner.push(c);
                    }
                }
                let sign_of = |k: usize, c: usize| -> f64 {
                    let x = tracked[k][c].unwrap_or(centre[ids[c]]);
                    x.dot(&centre[ids[c]]).signum()
                };
                let flipped = (0..4).any(|c| sign_of(0, c) < 0.0);
                if tracked.len() < 2 && !flipped {
                    continue;
                }
                let mut sets: Vec<[NodeCoeffs; 4]> = Vec::new();
                for (k, row) in tracked.iter().enumerate() {
                    let mut set = [coeffs[ids[rep_corner[k]]]; 4];
                    let mut complete = true;
                    for c in 0..4 {
                        match row[c] {
                            Some(x) if same(&x, &centre[ids[c]]) => {
                                set[c] = scale_coeffs(&coeffs[ids[c]], sign_of(k, c));
                            }
                            Some(x) => {
                                // Neighbouring cells share corners: fit each (node, branch) once.
                                let cache = &mut fit_cache[ids[c]];
                                let hit = cache
                                    .iter()
                                    .find(|(y, _)| same(y, &x))
                                    .map(|(y, co)| scale_coeffs(co, y.dot(&x).signum()));
                                let co = match hit {
                                    Some(co) => Some(co),
                                    None => {
                                        // A branch that ends near this corner cannot be
                                        // fitted there; the set is then incomplete.
                                        let co = fit(&dirs[c], &x).ok();
                                        if let Some(co) = co {
                                            cache.push((x, co));
                                        }
                                        co
                                    }
                                };
                                match co {
                                    Some(co) => set[c] = co,
                                    None => complete = false,
                                }
                            }
                            None => complete = false,
                        }
                    }
                    if complete {
                        sets.push(set);
                    }
                }
                if !sets.is_empty() {
                    seams.insert(grid.node(t, q), sets);
                }
            }
        }
        // Bicubic stencils: every node on the first corner's branch (|cos| > 0.95 between the
        // centre solutions) and not a seam cell.
        let mut stencil_signs = Vec::with_capacity((grid.n_theta - 1) * grid.n_phi);
        for t in 0..grid.n_theta - 1 {
            for q in 0..grid.n_phi {
                let cell = grid.node(t, q);
                if seams.contains_key(&cell) {
                    stencil_signs.push(None);
                    continue;
                }
                let xr = centre[cell];
                let nodes = grid.stencil(t, q);
                let signs: Option<Vec<f64>> = nodes
                    .iter()
                    .map(|&n| {
                        let x = centre[n];
                        let cos = x.dot(&xr) / (x.norm() * xr.norm());
                        (cos.abs() > 0.95).then_some(cos.signum())
                    })
                    .collect();
                stencil_signs.push(signs.map(|v| std::array::from_fn(|k| v[k])));
            }
        }
        let (seams, seam_pool) = pool_seams(seams);
        Ok(Self::from_parts(
            kind,
            grid,
            range_m,
            points_per_axis,
            coeffs,
            seams,
            seam_pool,
            stencil_signs,
            model.clone(),
            BranchSeeds::none(),
        ))
    }

    /// The least-squares model 001:(12), fitted over `[−half_range_m, half_range_m]³` with
    /// `points_per_axis`³ positions per direction node.
    pub fn least_squares(
        model: &QuadraticForceModel,
        grid: DirectionGrid,
        half_range_m: f64,
        points_per_axis: usize,
    ) -> Result<Self, ActuationError> {
        if !(half_range_m.is_finite()
            && half_range_m > 0.0
            && half_range_m < 0.5 * model.pole_distance_m)
        {
            return Err(ActuationError::BadParameter {
                name: "ls_half_range_um",
                value: half_range_m * 1e6,
                why: "must be > 0 and well inside the pole tips (< ℓ/2)",
            });
        }
        if points_per_axis < 5 || points_per_axis.is_multiple_of(2) {
            return Err(ActuationError::BadParameter {
                name: "ls_points_per_axis",
                value: points_per_axis as f64,
                why: "must be odd and >= 5 (each octant's quadratic needs 3 points per axis, the centre plane shared)",
            });
        }
        let h = half_range_m / model.pole_distance_m;
        let axis: Vec<f64> = (0..points_per_axis)
            .map(|k| -h + 2.0 * h * k as f64 / (points_per_axis - 1) as f64)
            .collect();
        let mut positions = Vec::new();
        for &x in &axis {
            for &y in &axis {
                for &z in &axis {
                    positions.push(Vector3::new(x, y, z));
                }
            }
        }
        // Every position is reached from a grid neighbour one step nearer the centre (the
        // index k along each axis moves one step towards the middle), in two continuation steps:
        // half the work of following each position's ray from the centre.
        let n = points_per_axis;
        let mid = n / 2;
        let index = |i: usize, j: usize, k: usize| (i * n + j) * n + k;
        let toward = |a: usize| {
            if a > mid {
                a - 1
            } else if a < mid {
                a + 1
            } else {
                a
            }
        };
        let mut order: Vec<(usize, usize, usize)> = Vec::with_capacity(n * n * n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    order.push((i, j, k));
                }
            }
        }
        let dist = |&(i, j, k): &(usize, usize, usize)| {
            i.abs_diff(mid) + j.abs_diff(mid) + k.abs_diff(mid)
        };
        order.sort_by_key(dist);
        let track_grid = |r: &Vector3<f64>, x0: &Vec6| -> Vec<Option<Vec6>> {
            let mut xs: Vec<Option<Vec6>> = vec![None; positions.len()];
            for &(i, j, k) in &order {
                let here = index(i, j, k);
                if (i, j, k) == (mid, mid, mid) {
                    xs[here] = Some(*x0);
                    continue;
                }
                // Step along the axis farthest from the middle first (a straight-ish path).
                let (fi, fj, fk) =
                    if i.abs_diff(mid) >= j.abs_diff(mid) && i.abs_diff(mid) >= k.abs_diff(mid) {
                        (toward(i), j, k)
                    } else if j.abs_diff(mid) >= k.abs_diff(mid) {
                        (i, toward(j), k)
                    } else {
                        (i, j, toward(k))
                    };
                let from = index(fi, fj, fk);
                xs[here] = xs[from].and_then(|x| {
                    track_between(model, &positions[from], &positions[here], r, &x, 2)
                });
            }
            xs
        };
        let rows: Vec<SVector<f64, N_COEFF>> = positions
            .iter()
            .map(|p| SVector::from(monomials(p)))
            .collect();
        // The fit uses the positions the node's branch reaches (see `track`); beyond a fold the
        // quadratic extrapolates the branch, and a seam cell's other branch takes over.
        // Which octants each position belongs to (a zero coordinate belongs to both sides).
        let member = |p: &Vector3<f64>, o: usize| {
            (0..3).all(|a| {
                let neg = o >> a & 1 == 1;
                if neg {
                    p[a] <= 0.0
                } else {
                    p[a] >= 0.0
                }
            })
        };
        let solve = |xs: &[Option<Vec6>], keep: &dyn Fn(&Vector3<f64>) -> bool| {
            let mut ata = SMatrix::<f64, N_COEFF, N_COEFF>::zeros();
            let mut atb = [SVector::<f64, N_COEFF>::zeros(); N_POLES];
            let (mut used, mut wanted) = (0usize, 0usize);
            for ((pos, row), x) in positions.iter().zip(&rows).zip(xs) {
                if !keep(pos) {
                    continue;
                }
                wanted += 1;
                let Some(x) = x else { continue };
                used += 1;
                ata += row * row.transpose();
                for i in 0..N_POLES {
                    atb[i] += row * x[i];
                }
            }
            let inv = ata.try_inverse()?;
            let mut c = [[0.0; N_COEFF]; N_POLES];
            for i in 0..N_POLES {
                c[i] = (inv * atb[i]).into();
            }
            Some((c, used == wanted))
        };
        let fit = |r: &Vector3<f64>, x0: &Vec6| -> Result<NodeCoeffs, ActuationError> {
            let xs = track_grid(r, x0);
            let (whole, _) = solve(&xs, &|_| true).ok_or(ActuationError::Unsolved {
                what: "least-squares fit (the optimal branch ends too close to the centre)",
                direction: (*r).into(),
            })?;
            // Each octant gets its own fit where its branch covers the whole octant; where the
            // branch folds inside the octant, the whole-cube fit (fewer points per coefficient
            // would make the octant's fit ill-conditioned).
            Ok(std::array::from_fn(|o| {
                match solve(&xs, &|p| member(p, o)) {
                    Some((c, true)) => c,
                    _ => whole,
                }
            }))
        };
        // The branch each node fits: the centre optimum when its branch reaches every fit
        // position; otherwise the least-norm centre KKT point whose branch does (a branch that
        // folds inside the cube cannot be fitted, and beyond its fold the optimum is elsewhere),
        // with the folding branch and the ones that take over the optimum beyond its fold (the
        // exact optimum at the first two positions it misses, followed back to the centre) kept
        // as further candidates.
        let reaches_all =
            |r: &Vector3<f64>, x0: &Vec6| track_grid(r, x0).iter().all(Option::is_some);
        let n0 = model.n_matrices(&Vector3::zeros());
        let analyse = |r: &Vector3<f64>, x_opt: &Vec6| -> (Vec6, Vec<Vec6>) {
            let reached = track_grid(r, x_opt);
            let missed: Vec<&Vector3<f64>> = positions
                .iter()
                .zip(&reached)
                .filter(|(_, x)| x.is_none())
                .map(|(p, _)| p)
                .collect();
            if missed.is_empty() {
                return (*x_opt, Vec::new());
            }
            let same = |a: &Vec6, b: &Vec6| abs_cos(a, b) > 0.999;
            let mut found: Vec<Vec6> = Vec::new();
            for p in missed.iter().take(1) {
                let Some(g) = solve_unit(&model.n_matrices(p), r, None) else {
                    continue;
                };
                let Some(x) = track_between(model, p, &Vector3::zeros(), r, &g.x, 4) else {
                    continue;
                };
                if !same(x_opt, &x) && !found.iter().any(|y| same(y, &x)) {
                    found.push(x);
                }
            }
            let mut cands: Vec<Vec6> = Vec::new();
            if let Some(l) = dual_barrier(&n0, r) {
                for seed in dual_seeds(&n0, &l) {
                    if let Some((x, _, _)) = kkt_from(&n0, r, &seed, 30) {
                        if !same(x_opt, &x) && !cands.iter().any(|c| same(c, &x)) {
                            cands.push(x);
                        }
                    }
                }
            }
            cands.sort_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()));
            let chosen = cands.into_iter().find(|x| reaches_all(r, x)).map(|x| {
                if x.dot(x_opt) < 0.0 {
                    -x
                } else {
                    x
                }
            });
            match chosen {
                Some(x) => {
                    found.retain(|y| !same(y, &x));
                    (x, found)
                }
                None => (*x_opt, found),
            }
        };
        let mut table = Self::build(
            model,
            grid,
            TableKind::LeastSquares,
            half_range_m,
            points_per_axis,
            &fit,
            &analyse,
        )?;
        table.branch_seeds = BranchSeeds::build(&table, &axis);
        Ok(table)
    }

    /// The Taylor model 001:(10)–(11) with gradient and Hessian by central differences of
    /// step `step_m`.
    pub fn taylor(
        model: &QuadraticForceModel,
        grid: DirectionGrid,
        step_m: f64,
    ) -> Result<Self, ActuationError> {
        if !(step_m.is_finite() && step_m > 0.0 && step_m < 0.1 * model.pole_distance_m) {
            return Err(ActuationError::BadParameter {
                name: "taylor_step_m",
                value: step_m,
                why: "must be > 0 and < ℓ/10",
            });
        }
        let h = step_m / model.pole_distance_m;
        let e = [Vector3::x(), Vector3::y(), Vector3::z()];
        let fit = |r: &Vector3<f64>, x0: &Vec6| -> Result<NodeCoeffs, ActuationError> {
            let at = |d: Vector3<f64>| track_or_exact(model, &d, r, x0);
            let mut plus = [Vec6::zeros(); 3];
            let mut minus = [Vec6::zeros(); 3];
            for a in 0..3 {
                plus[a] = at(e[a] * h)?;
                minus[a] = at(-e[a] * h)?;
            }
            let mut cross = [Vec6::zeros(); 3]; // xy, xz, yz
            for (slot, (a, b)) in [(0usize, 1usize), (0, 2), (1, 2)].into_iter().enumerate() {
                let pp = at((e[a] + e[b]) * h)?;
                let pm = at((e[a] - e[b]) * h)?;
                let mp = at((-e[a] + e[b]) * h)?;
                let mm = at((-e[a] - e[b]) * h)?;
                cross[slot] = (pp - pm - mp + mm) / (4.0 * h * h);
            }
            let mut c = [[0.0; N_COEFF]; N_POLES];
            for i in 0..N_POLES {
                for a in 0..3 {
                    // ½ H_aa p_a² and G_a p_a.
                    c[i][a] = 0.5 * (plus[a][i] - 2.0 * x0[i] + minus[a][i]) / (h * h);
                    c[i][6 + a] = (plus[a][i] - minus[a][i]) / (2.0 * h);
                }
                for slot in 0..3 {
                    c[i][3 + slot] = cross[slot][i];
                }
                c[i][9] = x0[i];
            }
            Ok([c; N_OCT])
        };
        Self::build(model, grid, TableKind::Taylor, step_m, 1, &fit, &|_, x| {
            (*x, Vec::new())
        })
    }

    /// The table's parts, for [`crate::table_codec::encode`].
    pub(crate) fn parts(&self) -> TableParts<'_> {
        TableParts {
            coeffs: &self.coeffs,
            seams: &self.seams,
            seam_pool: &self.seam_pool,
            stencil_signs: &self.stencil_signs,
            model: &self.model,
            branch_seeds: &self.branch_seeds,
        }
    }

    /// A table from its parts (built, or decoded and checked by [`crate::table_codec::decode`]).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        kind: TableKind,
        grid: DirectionGrid,
        range_m: f64,
        points_per_axis: usize,
        coeffs: Vec<NodeCoeffs>,
        seams: std::collections::HashMap<usize, Vec<[u32; 4]>>,
        seam_pool: Vec<NodeCoeffs>,
        stencil_signs: Vec<Option<[f64; 16]>>,
        model: QuadraticForceModel,
        branch_seeds: BranchSeeds,
    ) -> Self {
        Self {
            kind,
            grid,
            range_m,
            points_per_axis,
            coeffs,
            seams,
            seam_pool,
            stencil_signs,
            model,
            branch_seeds,
        }
    }

    /// Number of seam cells (cells whose corners are on different branches).
    pub fn seam_cells(&self) -> usize {
        self.seams.len()
    }

    /// The model the table inverts.
    pub fn model(&self) -> &QuadraticForceModel {
        &self.model
    }

    /// The seeds of the other KKT branches ([`crate::branch_seeds`]).
    pub fn branch_seeds(&self) -> &BranchSeeds {
        &self.branch_seeds
    }

    /// The seeds of the other KKT branches for unit direction `r` at p̂ (empty for most
    /// requests, and always for a Taylor table).
    #[inline]
    pub fn branch_seeds_at(&self, r: &Vector3<f64>, p_hat: &Vector3<f64>) -> &[Vec6] {
        self.branch_seeds.get(self.grid.locate_frac_cell(r), p_hat)
    }

    /// The model's normalised input for unit direction `r` at `p̂`: the four surrounding
    /// nodes' quadratic forms, blended bilinearly.
    ///
    /// **Branches.** The minimum-norm allocation is not continuous over the sphere of
    /// directions: where two KKT branches exchange the global minimum (for example on the
    /// diagonal planes between two pole axes) the optimum jumps, and blending across the jump
    /// gives an input that produces neither force. Cells whose corners are on different branches
    /// (seams) hold every branch at all four corners (each branch followed by continuation in
    /// the direction); there each branch is blended on its own and the smaller input wins, which
    /// is where the global optimum switches.
    #[inline]
    pub fn unit_input(&self, r: &Vector3<f64>, p_hat: &Vector3<f64>) -> Vec6 {
        self.unit_input_with_slack(r, p_hat, 0.01)
    }

    /// [`InverseTable::unit_input`] where, in seam cells, any branch whose relative force
    /// residual is within `slack` of the best one's may win on norm (a caller that refines the
    /// result, like `ls-newton`, takes a larger slack and so the lower-current branch).
    #[inline]
    pub fn unit_input_with_slack(
        &self,
        r: &Vector3<f64>,
        p_hat: &Vector3<f64>,
        slack: f64,
    ) -> Vec6 {
        self.unit_input_at(self.grid.locate_frac(r), r, p_hat, slack)
    }

    /// [`InverseTable::unit_input_with_slack`] and [`InverseTable::branch_seeds_at`], with
    /// the direction located on the grid once.
    #[inline]
    pub fn unit_input_and_seeds(
        &self,
        r: &Vector3<f64>,
        p_hat: &Vector3<f64>,
        slack: f64,
    ) -> (Vec6, &[Vec6]) {
        let frac = self.grid.locate_frac(r);
        (
            self.unit_input_at(frac, r, p_hat, slack),
            self.branch_seeds.get(self.grid.node(frac.0, frac.1), p_hat),
        )
    }

    /// [`InverseTable::unit_input_with_slack`] at `r`'s grid location `frac`
    /// ([`DirectionGrid::locate_frac`]).
    #[inline]
    fn unit_input_at(
        &self,
        frac: (usize, usize, f64, f64),
        r: &Vector3<f64>,
        p_hat: &Vector3<f64>,
        slack: f64,
    ) -> Vec6 {
        let m = monomials(p_hat);
        let o = octant(p_hat);
        let (cell, nodes) = self.grid.corners(frac);
        if let Some(signs) = &self.stencil_signs[cell] {
            let (t0, q0, ft, fq) = frac;
            let (wt, wq) = (catmull_rom(ft), catmull_rom(fq));
            let nodes16 = self.grid.stencil(t0, q0);
            return blend_octant(
                (0..16).map(|k| (&self.coeffs[nodes16[k]], wt[k / 4] * wq[k % 4] * signs[k])),
                o,
                &m,
            );
        }
        match self.seams.get(&cell) {
            None => blend_octant(
                nodes.iter().map(|&(node, w)| (&self.coeffs[node], w)),
                o,
                &m,
            ),
            Some(sets) => {
                // Each branch blended on its own; the smallest input among those whose force is
                // about as right as the best one's (a branch past its fold extrapolates to a
                // small but wrong input).
                let terms = crate::pole_model::TipTerms::at(p_hat);
                let cands: Vec<(Vec6, f64)> = sets
                    .iter()
                    .map(|set| {
                        let x = blend_octant(
                            (0..4).map(|k| (&self.seam_pool[set[k] as usize], nodes[k].1)),
                            o,
                            &m,
                        );
                        (x, (self.model.force_hat_at(&terms, &x) - r).norm())
                    })
                    .collect();
                let best = cands.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
                cands
                    .into_iter()
                    .filter(|c| c.1 <= best + slack)
                    .min_by(|a, b| a.0.norm_squared().total_cmp(&b.0.norm_squared()))
                    .map_or_else(Vec6::zeros, |c| c.0)
            }
        }
    }

    /// `D_i` of 001:(10)/(12) at node `(t, p)` in `octant` for input `i`, as the symmetric
    /// 4×4 matrix.
    pub fn d_matrix(&self, t: usize, p: usize, octant: usize, i: usize) -> Matrix4<f64> {
        let c = &self.coeffs[self.grid.node(t, p)][octant][i];
        #[rustfmt::skip]
        let d = Matrix4::new(
            c[0], c[3] / 2.0, c[4] / 2.0, c[6] / 2.0,
            c[3] / 2.0, c[1], c[5] / 2.0, c[7] / 2.0,
            c[4] / 2.0, c[5] / 2.0, c[2], c[8] / 2.0,
            c[6] / 2.0, c[7] / 2.0, c[8] / 2.0, c[9],
        );
        d
    }

    /// The table as CSV: `theta_deg,phi_deg,octant,input,c_xx,c_yy,c_zz,c_xy,c_xz,c_yz,c_x,c_y,c_z,c_1`.
    pub fn to_csv(&self) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        let header = [
            "theta_deg",
            "phi_deg",
            "octant",
            "input",
            "c_xx",
            "c_yy",
            "c_zz",
            "c_xy",
            "c_xz",
            "c_yz",
            "c_x",
            "c_y",
            "c_z",
            "c_1",
        ];
        // Writing to memory cannot fail; every record is as long as the header.
        w.write_record(header).expect("CSV into memory");
        for t in 0..self.grid.n_theta {
            for p in 0..self.grid.n_phi {
                let (th, ph) = self.grid.angles(t, p);
                for o in 0..N_OCT {
                    for i in 0..N_POLES {
                        let c = &self.coeffs[self.grid.node(t, p)][o][i];
                        let row = [
                            format!("{:.3}", th.to_degrees()),
                            format!("{:.3}", ph.to_degrees()),
                            o.to_string(),
                            (i + 1).to_string(),
                        ]
                        .into_iter()
                        .chain(c.iter().map(|c| format!("{c:.17e}")));
                        w.write_record(row).expect("CSV into memory");
                    }
                }
            }
        }
        String::from_utf8(w.into_inner().expect("CSV into memory")).expect("UTF-8")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn blending_coefficients_first_is_blending_the_inputs() {
        // Σ_n w_n (C_n m) = (Σ_n w_n C_n) m up to rounding: 1e-13 of Σ |w c m| is a few hundred
        // ulps of the 16-node sums of 10 products.
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        for case in 0..200 {
            let nodes: Vec<NodeCoeffs> = (0..16)
                .map(|_| {
                    std::array::from_fn(|_| {
                        std::array::from_fn(|_| {
                            std::array::from_fn(|_| rng.random_range(-2.0..2.0))
                        })
                    })
                })
                .collect();
            let w: Vec<f64> = (0..16).map(|_| rng.random_range(-0.2..1.0)).collect();
            let p = Vector3::from_fn(|_, _| rng.random_range(-0.1..0.1));
            let (m, o) = (monomials(&p), octant(&p));
            let got = blend_octant(nodes.iter().zip(w.iter().copied()), o, &m);
            for i in 0..N_POLES {
                let (mut want, mut scale) = (0.0, 0.0);
                for (c, w) in nodes.iter().zip(&w) {
                    let prods = c[o][i].iter().zip(&m).map(|(a, b)| a * b);
                    want += w * prods.clone().sum::<f64>();
                    scale += w.abs() * prods.map(f64::abs).sum::<f64>();
                }
                assert!(
                    (got[i] - want).abs() <= 1e-13 * scale,
                    "case {case}, input {i}"
                );
            }
        }
    }
}
