//! Allocation: from a desired force at a position to six coil currents (or Hall voltages).
//!
//! | method | paper | struct |
//! |---|---|---|
//! | `constant` | 001:(2)–(5) constant constraints | [`ConstantConstraintAllocator`] |
//! | `exact` | 001:(6)–(7) exact minimum norm (the reference) | [`ExactAllocator`] |
//! | `taylor` | 001:(10)–(11) | [`TableAllocator`] over a Taylor [`InverseTable`] |
//! | `ls` | 001:(12), 000:(3)–(4), (6) | [`TableAllocator`] over a least-squares table |
//! | `ls-newton` (default) | 001:(12) refined by Newton on the KKT conditions of 001:(7) | [`TableAllocator`] with `newton_steps = 10` |
//!
//! The optimal allocators work on any [`QuadraticForceModel`]: with the current model they
//! return currents (A, 001), with the flux model 000:(5) Hall voltages `v_d` (V, 000:(6)). All
//! use 001:(6)'s scaling `x(F) = √|F̂| x(F/|F|)`, so the allocation is exactly homogeneous and
//! [`crate::saturate_keeping_direction`] keeps the force direction under the coil limit.
//!
//! **`ls-newton`.** Newton on the KKT conditions of 001:(7) (the minimum-norm optimum, not just
//! a feasible point) from the LS table's input `x₀` (at seams, the lowest-current branch whose
//! force is within 10%), and from the stored seeds of the other KKT branches for the request's
//! cell of direction × position ([`crate::branch_seeds`]) unless the first point is certified
//! global (`M(λ) ⪰ 0`, [`crate::exact`]); the KKT point of least norm wins, each converged to a
//! KKT residual below 1e-8 (force error ≤ 1e-8 relative). When none converges, the exact solver
//! seeded with `x₀`. Measured over 20,000 random requests in the ±45 µm cube
//! (`tests/ls_newton_norm.rs`): the norm is within 0.1% of `exact`'s for all but 6 (worst
//! +0.90%); Newton on the force equations alone from the same seed (the previous default) was
//! more than 0.1% above it for 13% of requests (worst +58%), mostly where another branch than
//! the table's is the optimum. The price is time: about five times the table lookup alone
//! (BENCHMARKS.md).

use std::sync::Arc;

use nalgebra::{Matrix3, Matrix6, SMatrix, SVector, Vector3};

use crate::exact::{abs_cos, is_psd, kkt_newton_from, solve_unit, GiveUp, KktStart};
use crate::force_model::{n_matrices_of, QuadraticForceModel, Vec6};
use crate::inverse_table::InverseTable;
use crate::{ActuationError, CurrentForceModel, Currents};

/// Maps a desired force at a probe position (both in the actuation frame) to coil currents.
pub trait Allocator: std::fmt::Debug {
    /// Currents (A) that produce `force_a` (N) on a probe at `pos_a` (m). The result is not yet
    /// limited; pass it through [`crate::CoilGuard`].
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError>;
}

/// The constant-constraint inverse 001:(2)–(5) (from 001's ref. \[23\]).
///
/// The redundancy is removed by fixing the pair sums `c = [Î1+Î2, Î3+Î4, Î5+Î6]`; the pair
/// differences `δÎ` then follow from the first-order model 001:(4),
/// `δÎ ≈ ½ J⁻¹ F̂_d − J p̂` with `J = 3 diag(c) − (Σc) I` (001:(3)), and
/// `Î_{2k−1} = (c_k + δÎ_k)/2`, `Î_{2k} = (c_k − δÎ_k)/2` (001:(5)). Exact at the centre,
/// increasingly wrong away from it (001:Fig.4).
#[derive(Debug, Clone)]
pub struct ConstantConstraintAllocator {
    model: CurrentForceModel,
    c: Vector3<f64>,
    j: Matrix3<f64>,
    j_inv: Matrix3<f64>,
}

impl ConstantConstraintAllocator {
    /// An allocator with the normalised pair sums `c`. Fails when J is singular
    /// (e.g. `c_x = c_y = c_z`, or any `3 c_k = Σc`).
    pub fn new(model: CurrentForceModel, c: Vector3<f64>) -> Result<Self, ActuationError> {
        let j = Matrix3::from_diagonal(&(c * 3.0)) - Matrix3::identity() * c.sum();
        let singular = || ActuationError::SingularConstraints { c: c.into() };
        if !c.iter().all(|v| v.is_finite()) {
            return Err(singular());
        }
        // J is diagonal: singular when a diagonal entry is (relatively) zero.
        let scale = c.abs().max().max(f64::MIN_POSITIVE);
        if j.diagonal().iter().any(|d| d.abs() < 1e-9 * scale) {
            return Err(singular());
        }
        let j_inv = j.try_inverse().ok_or_else(singular)?;
        Ok(Self { model, c, j, j_inv })
    }

    /// The model the allocator inverts.
    pub fn model(&self) -> &CurrentForceModel {
        &self.model
    }

    /// The pair sums c.
    pub fn constraints(&self) -> Vector3<f64> {
        self.c
    }
}

fn finite(what: &'static str, v: &Vector3<f64>) -> Result<(), ActuationError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(ActuationError::NonFinite {
            what,
            value: (*v).into(),
        })
    }
}

impl Allocator for ConstantConstraintAllocator {
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError> {
        finite("force", force_a)?;
        finite("position", pos_a)?;
        let f_hat = force_a / self.model.force_scale_n();
        let p_hat = pos_a / self.model.pole_distance_m;
        // 001:(4)
        let di = 0.5 * self.j_inv * f_hat - self.j * p_hat;
        let mut i_hat = Currents::zeros();
        for k in 0..3 {
            i_hat[2 * k] = 0.5 * (self.c[k] + di[k]);
            i_hat[2 * k + 1] = 0.5 * (self.c[k] - di[k]);
        }
        Ok(i_hat * self.model.max_current_a)
    }
}

/// Parameters of the tabulated inverse models (rig file `[allocation]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableConfig {
    /// Angular step of the direction grid, degrees (θ and φ).
    pub direction_step_deg: f64,
    /// Half-width of the least-squares fit cube, m (001 III.C: 45 µm).
    pub ls_half_range_m: f64,
    /// Fit positions per axis of the cube.
    pub ls_points_per_axis: usize,
    /// Finite-difference step of the Taylor model, m.
    pub taylor_step_m: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            direction_step_deg: 10.0,
            ls_half_range_m: 45e-6,
            ls_points_per_axis: 5,
            taylor_step_m: 5e-6,
        }
    }
}

type CacheEntry = (
    QuadraticForceModel,
    TableConfig,
    crate::inverse_table::TableKind,
    Arc<InverseTable>,
);

/// Where built tables are kept between runs. The library keeps them in a process-wide memo
/// only; the binary installs a disk cache ([`set_table_store`]). Whatever a store returns is
/// decoded and checked against the recipe ([`crate::table_codec::decode`]) before use, so a
/// damaged or stale entry is rebuilt, never trusted.
pub trait TableStore: Send + Sync {
    /// The bytes kept under `key` (`ls-<hash>` / `taylor-<hash>` of the recipe), if any.
    fn load(&self, key: &str) -> Option<Vec<u8>>;
    /// Keep `bytes` under `key` (best effort: a store that cannot write says so and goes on).
    fn store(&self, key: &str, bytes: &[u8]);
    /// The entry under `key` was unusable (`why`); it is being rebuilt.
    fn rejected(&self, key: &str, why: &str);
    /// The table `key` is being built (seconds): a chance to tell the user.
    fn building(&self, key: &str);
}

static TABLE_STORE: std::sync::OnceLock<Box<dyn TableStore>> = std::sync::OnceLock::new();

/// Install the process's table store (once; a second call is refused and returns false).
pub fn set_table_store(store: Box<dyn TableStore>) -> bool {
    TABLE_STORE.set(store).is_ok()
}

/// Build (or fetch from a process-wide memo, then from the [`TableStore`]) the table of `kind` for `model` and `cfg`. The
/// least-squares table takes a few seconds to build (hundreds of thousands of Newton
/// solves); the memo makes a second pipeline in the same process free. The memo stays locked
/// while a table is built, so that pipelines started at once in several threads (tests) build
/// it once rather than each.
pub fn table_for(
    model: &QuadraticForceModel,
    cfg: &TableConfig,
    kind: crate::inverse_table::TableKind,
) -> Result<Arc<InverseTable>, ActuationError> {
    use crate::inverse_table::{DirectionGrid, TableKind};
    static CACHE: std::sync::Mutex<Vec<CacheEntry>> = std::sync::Mutex::new(Vec::new());
    let mut c = CACHE.lock().unwrap_or_else(|e| e.into_inner());
    let hit = c
        .iter()
        .find(|(m, k, t, _)| m == model && k == cfg && *t == kind)
        .map(|e| e.3.clone());
    if let Some(t) = hit {
        return Ok(t);
    }
    let grid = DirectionGrid::with_step_deg(cfg.direction_step_deg)?;
    let (range_m, points) = match kind {
        TableKind::LeastSquares => (cfg.ls_half_range_m, cfg.ls_points_per_axis),
        TableKind::Taylor => (cfg.taylor_step_m, 1),
    };
    let store = TABLE_STORE.get();
    let recipe = crate::table_codec::recipe_bytes(model, kind, grid, range_m, points);
    let key = crate::table_codec::recipe_key(&recipe, kind);
    let stored = store.and_then(|s| {
        let bytes = s.load(&key)?;
        match crate::table_codec::decode(&bytes, model, kind, grid, range_m, points) {
            Ok(t) => Some(t),
            Err(why) => {
                s.rejected(&key, &why);
                None
            }
        }
    });
    let table = Arc::new(match stored {
        Some(t) => t,
        None => {
            if let Some(s) = store {
                s.building(&key);
            }
            let t = match kind {
                TableKind::LeastSquares => {
                    InverseTable::least_squares(model, grid, range_m, points)?
                }
                TableKind::Taylor => InverseTable::taylor(model, grid, range_m)?,
            };
            if let Some(s) = store {
                s.store(&key, &crate::table_codec::encode(&t));
            }
            t
        }
    });
    if c.len() > 8 {
        c.remove(0);
    }
    c.push((model.clone(), *cfg, kind, table.clone()));
    Ok(table)
}

/// An allocator of `method` for `model` (any [`QuadraticForceModel`]). `constant` needs the
/// current model and its constraints `c` and is built by [`ConstantConstraintAllocator::new`].
pub fn optimal_allocator(
    model: &QuadraticForceModel,
    method: AllocationMethod,
    cfg: &TableConfig,
) -> Result<Box<dyn Allocator + Send>, ActuationError> {
    use crate::inverse_table::TableKind;
    Ok(match method {
        AllocationMethod::Constant => {
            return Err(ActuationError::BadParameter {
                name: "method",
                value: f64::NAN,
                why: "the constant-constraint allocator is built from the current model and c",
            })
        }
        AllocationMethod::Exact => Box::new(ExactAllocator::new(model.clone(), None)),
        AllocationMethod::Taylor => Box::new(TableAllocator::new(
            model.clone(),
            table_for(model, cfg, TableKind::Taylor)?,
            0,
        )),
        AllocationMethod::Ls => Box::new(TableAllocator::new(
            model.clone(),
            table_for(model, cfg, TableKind::LeastSquares)?,
            0,
        )),
        AllocationMethod::LsNewton => Box::new(TableAllocator::new(
            model.clone(),
            table_for(model, cfg, TableKind::LeastSquares)?,
            10,
        )),
    })
}

/// The allocation methods by name (rig file `[allocation] method`, `--method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AllocationMethod {
    /// 001:(2)–(5).
    Constant,
    /// 001:(7), numerically.
    Exact,
    /// 001:(10)–(11).
    Taylor,
    /// 001:(12).
    Ls,
    /// 001:(12) refined by KKT Newton to the minimum norm of 001:(7) (default).
    LsNewton,
}

impl AllocationMethod {
    /// All methods, in the order of the sweep table.
    pub const ALL: [AllocationMethod; 5] = [
        Self::Constant,
        Self::Taylor,
        Self::Ls,
        Self::LsNewton,
        Self::Exact,
    ];

    /// The name used on the command line and in rig files.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Exact => "exact",
            Self::Taylor => "taylor",
            Self::Ls => "ls",
            Self::LsNewton => "ls-newton",
        }
    }
}

impl std::str::FromStr for AllocationMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown allocation method {s:?}; expected one of constant, exact, taylor, ls, ls-newton"))
    }
}

/// A checked request in the model's normalised units: unit direction r, magnitude |F̂| and
/// p̂; None for a zero force (whose allocation is zero).
#[allow(clippy::type_complexity)]
fn request(
    model: &QuadraticForceModel,
    force_a: &Vector3<f64>,
    pos_a: &Vector3<f64>,
) -> Result<Option<(Vector3<f64>, f64, Vector3<f64>)>, ActuationError> {
    finite("force", force_a)?;
    finite("position", pos_a)?;
    let f_hat = force_a / model.force_scale_n;
    let m = f_hat.norm();
    Ok((m > 0.0).then(|| (f_hat / m, m, model.p_hat(pos_a))))
}

/// The exact minimum-norm allocation 001:(7) ([`crate::exact`]), optionally seeded by a table.
#[derive(Debug, Clone)]
pub struct ExactAllocator {
    model: QuadraticForceModel,
    seed: Option<Arc<InverseTable>>,
}

impl ExactAllocator {
    /// Exact allocation for `model`; `seed` speeds it up (a certified seed skips the dual).
    pub fn new(model: QuadraticForceModel, seed: Option<Arc<InverseTable>>) -> Self {
        Self { model, seed }
    }

    /// The model.
    pub fn model(&self) -> &QuadraticForceModel {
        &self.model
    }
}

impl Allocator for ExactAllocator {
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError> {
        let Some((r, mag, p)) = request(&self.model, force_a, pos_a)? else {
            return Ok(Currents::zeros());
        };
        let seed = self.seed.as_ref().map(|t| t.unit_input(&r, &p));
        let s = solve_unit(&self.model.n_matrices(&p), &r, seed.as_ref()).ok_or(
            ActuationError::Unsolved {
                what: "exact allocation",
                direction: r.into(),
            },
        )?;
        Ok(self.model.denormalise(&(s.x * mag.sqrt())))
    }
}

/// A tabulated inverse model (Taylor or LS), with `newton_steps` refinements on the exact
/// force constraints (0: the paper's model as it is; 1: the default `ls-newton`).
#[derive(Debug, Clone)]
pub struct TableAllocator {
    model: QuadraticForceModel,
    table: Arc<InverseTable>,
    newton_steps: usize,
    reduced: Option<Reduced>,
}

/// The inputs orthogonal to a null vector u of the flux map (the hexapole's common-mode
/// currents: `K_I · 1 = 0`). Every `N_k` vanishes on u, so `M(λ) u = u`, and a KKT point of
/// 001:(7) has `uᵀx = uᵀM x = 0`: the KKT points, their norms and their certificates are those
/// of the problem in the five inputs `x' = Uᵀx` with `N'_k = UᵀN_kU`, where Newton works on
/// 5×5 matrices and a 2×2 reduced Hessian instead of 6×6 and 3×3.
#[derive(Debug, Clone)]
struct Reduced {
    /// U: an orthonormal basis of the inputs orthogonal to u (6×5).
    basis: SMatrix<f64, 6, 5>,
    /// Uᵀ.
    basis_t: SMatrix<f64, 5, 6>,
    /// The flux map times U, from which [`n_matrices_of`] gives the `N'_k`.
    flux_basis: SMatrix<f64, 6, 5>,
}

impl Reduced {
    /// None when the flux map has no null vector (singular value below 1e-12 of the largest).
    fn of(flux_map: &Matrix6<f64>) -> Option<Self> {
        let svd = flux_map.svd(false, true);
        let v_t = svd.v_t?;
        let sv = svd.singular_values;
        let null = sv.imin();
        if !sv[null].is_finite() || sv[null] > 1e-12 * sv.max() {
            return None;
        }
        let cols: Vec<Vec6> = (0..6)
            .filter(|&i| i != null)
            .map(|i| v_t.row(i).transpose())
            .collect();
        let basis = SMatrix::<f64, 6, 5>::from_columns(&cols);
        Some(Self {
            basis,
            basis_t: basis.transpose(),
            flux_basis: flux_map * basis,
        })
    }
}

impl TableAllocator {
    /// An allocator over `table` for `model`.
    pub fn new(model: QuadraticForceModel, table: Arc<InverseTable>, newton_steps: usize) -> Self {
        Self {
            reduced: Reduced::of(&model.flux_map),
            model,
            table,
            newton_steps,
        }
    }

    /// The model.
    pub fn model(&self) -> &QuadraticForceModel {
        &self.model
    }

    /// The table.
    pub fn table(&self) -> &Arc<InverseTable> {
        &self.table
    }

    /// Normalised unit-direction input at p̂ (refined when `newton_steps > 0`).
    #[inline]
    pub fn unit_input(&self, r: &Vector3<f64>, p_hat: &Vector3<f64>) -> Vec6 {
        self.unit_input_traced(r, p_hat).0
    }

    /// [`TableAllocator::unit_input`], and whether the refinement had to fall back to the
    /// exact solver (the rare slow path; the accuracy tests count it).
    ///
    /// **Refinement** (`newton_steps > 0`, the default `ls-newton`): Newton on the KKT
    /// conditions of 001:(7) ([`crate::exact::kkt_newton_to`], at most `newton_steps` steps
    /// from the table's seed, ten more from a branch seed) from the table's input (at seams,
    /// the lowest-current branch whose force is within 10%), then from each seed of the other
    /// branches stored for the request's cell ([`crate::branch_seeds`]) unless the first point
    /// is certified global (`M(λ) ⪰ 0`); the KKT point of least norm wins. A seed within
    /// `|cos| > 0.995` of a point already found is skipped, one whose scaled norm is well
    /// above the best so far (`SEED_SCREEN`) is not run, and a run stops once it is heading to
    /// a larger norm or to a point already found ([`GiveUp`]). When no start converges, the exact
    /// solver ([`solve_unit`]) seeded with the table's input. Where the flux map has a null
    /// vector (the hexapole's common-mode currents), all of it runs on the five inputs
    /// orthogonal to it (`Reduced`).
    #[inline]
    pub fn unit_input_traced(&self, r: &Vector3<f64>, p_hat: &Vector3<f64>) -> (Vec6, bool) {
        if self.newton_steps == 0 {
            return (self.table.unit_input(r, p_hat), false);
        }
        let (x, seeds) = self.table.unit_input_and_seeds(r, p_hat, 0.1);
        let best = match &self.reduced {
            Some(red) => {
                let n = n_matrices_of(&red.flux_basis, p_hat);
                refine(self.newton_steps, &n, r, &x, seeds, |s| red.basis_t * s)
                    .map(|x| red.basis * x)
            }
            None => refine(
                self.newton_steps,
                &self.model.n_matrices(p_hat),
                r,
                &x,
                seeds,
                |s| *s,
            ),
        };
        match best {
            Some(x) => (x, false),
            None => {
                let n = self.model.n_matrices(p_hat);
                (solve_unit(&n, r, Some(&x)).map_or(x, |s| s.x), true)
            }
        }
    }
}

/// The least-norm KKT point from the table's input `x` and the branch `seeds` (see
/// [`TableAllocator::unit_input_traced`]) in the D inputs `to` maps them to, with at most
/// `newton_steps` Newton steps from `x` (ten more from a seed); None when no start converges.
#[inline]
fn refine<const D: usize>(
    newton_steps: usize,
    n: &[SMatrix<f64, D, D>; 3],
    r: &Vector3<f64>,
    x: &Vec6,
    seeds: &[Vec6],
    to: impl Fn(&Vec6) -> SVector<f64, D>,
) -> Option<SVector<f64, D>> {
    let mut found = [SVector::<f64, D>::zeros(); 4];
    let mut n_found = 0;
    let mut best: Option<SVector<f64, D>> = None;
    for (k, seed) in std::iter::once(x).chain(seeds).enumerate() {
        let seed = &to(seed);
        let known = found[..n_found].iter().any(|y| abs_cos(y, seed) > 0.995);
        if known {
            continue;
        }
        let steps = if k == 0 {
            newton_steps
        } else {
            newton_steps + 10
        };
        let give_up = GiveUp {
            above: best.map_or(f64::INFINITY, |b| b.norm_squared()),
            known: &found[..n_found],
        };
        let Some((xk, lk)) = kkt_point(n, r, seed, steps, give_up) else {
            continue;
        };
        if n_found < found.len() {
            found[n_found] = xk;
            n_found += 1;
        }
        if best.is_none_or(|b| xk.norm_squared() < b.norm_squared()) {
            best = Some(xk);
        }
        if k == 0 && (seeds.is_empty() || is_psd(n, &lk, 1e-9)) {
            break;
        }
    }
    best
}

/// Largest KKT residual (relative force error and stationarity) at which a refined input is
/// accepted: far below the default method's target of 0.001% in force, and small enough that
/// norms of different branches compare to ~1e-10.
const REFINE_TOL: f64 = 1e-8;

/// A branch seed scaled onto the request whose `‖x‖²` exceeds the best point found so far by
/// this factor is not run: its branch is far from the optimum. Measured over 20,000 requests
/// (`tests/ls_newton_norm.rs`): 1.2 misses no more minima than running every seed (4 above
/// 0.1%) in 0.76× the time; 1.1 misses 6 (worst +0.90%, within the goal of 20) in 0.88× the
/// time of 1.2; 1.03 misses 93.
const SEED_SCREEN: f64 = 1.1;

/// The KKT point of 001:(7) reached by Newton from `seed` (scaled onto r, either sign) in at
/// most `max_steps` steps, with its multipliers; None when it does not converge to
/// `REFINE_TOL`, when the scaled seed's `‖x‖²` is `SEED_SCREEN` above `give_up.above`, or when
/// the run gives up on it ([`GiveUp`]: a larger norm, or converging to a known point).
#[inline]
fn kkt_point<const D: usize>(
    n: &[SMatrix<f64, D, D>; 3],
    r: &Vector3<f64>,
    seed: &SVector<f64, D>,
    max_steps: usize,
    give_up: GiveUp<'_, D>,
) -> Option<(SVector<f64, D>, Vector3<f64>)> {
    let start = KktStart::new(n, r, seed)?;
    if start.x.norm_squared() > SEED_SCREEN * give_up.above {
        return None;
    }
    let (x, l, res) = kkt_newton_from(n, r, start, max_steps, REFINE_TOL, give_up)?;
    (res < REFINE_TOL).then_some((x, l))
}

impl Allocator for TableAllocator {
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError> {
        let Some((r, mag, p)) = request(&self.model, force_a, pos_a)? else {
            return Ok(Currents::zeros());
        };
        let x = self.unit_input(&r, &p) * mag.sqrt();
        Ok(self.model.denormalise(&x))
    }
}

impl Allocator for Box<dyn Allocator + Send> {
    fn allocate(
        &self,
        force_a: &Vector3<f64>,
        pos_a: &Vector3<f64>,
    ) -> Result<Currents, ActuationError> {
        (**self).allocate(force_a, pos_a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn alloc() -> ConstantConstraintAllocator {
        ConstantConstraintAllocator::new(
            CurrentForceModel::hexapole_default(),
            Vector3::new(0.1, 0.1, -0.1),
        )
        .unwrap()
    }

    #[test]
    fn exact_at_the_centre() {
        // 001:(3) is exact at p = 0: the model's force of the allocated currents equals the request.
        let a = alloc();
        for f in [
            Vector3::new(1e-12, 0.0, 0.0),
            Vector3::new(-0.3e-12, 2e-12, 0.7e-12),
            Vector3::new(0.0, 0.0, -5e-12),
        ] {
            let i = a.allocate(&f, &Vector3::zeros()).unwrap();
            let got = a.model().force_a(&Vector3::zeros(), &i);
            assert!((got - f).norm() < 1e-9 * f.norm(), "{got:?} vs {f:?}");
        }
    }

    #[test]
    fn first_order_near_the_centre() {
        // Off centre the error is second order in p̂ and in δÎ·p̂: at 1 µm (p̂ = 0.002) it stays
        // under 2% for a 1 pN request; at 40 µm it is clearly larger (001:Fig.4's trend).
        let a = alloc();
        let f = Vector3::new(0.0, 1e-12, 0.0);
        let err = |p: Vector3<f64>| {
            let i = a.allocate(&f, &p).unwrap();
            (a.model().force_a(&p, &i) - f).norm() / f.norm()
        };
        let near = err(Vector3::new(1e-6, 0.0, 0.0));
        let far = err(Vector3::new(40e-6, 0.0, 0.0));
        assert!(near < 0.02, "{near}");
        assert!(far > 4.0 * near, "far {far} near {near}");
    }

    #[test]
    fn pair_sums_are_the_constraints() {
        let a = alloc();
        let i = a
            .allocate(
                &Vector3::new(1e-12, 2e-12, 3e-12),
                &Vector3::new(1e-6, 0.0, 0.0),
            )
            .unwrap()
            / 3.0;
        let c = a.constraints();
        for k in 0..3 {
            assert!((i[2 * k] + i[2 * k + 1] - c[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn singular_constraints_are_rejected() {
        let m = CurrentForceModel::hexapole_default();
        assert!(matches!(
            ConstantConstraintAllocator::new(m.clone(), Vector3::new(0.2, 0.2, 0.2)),
            Err(ActuationError::SingularConstraints { .. })
        ));
        assert!(ConstantConstraintAllocator::new(m, Vector3::new(0.1, 0.1, -0.1)).is_ok());
    }

    #[test]
    fn the_common_mode_is_split_off_the_current_model_only() {
        // K_I · 1 = 0 (001: the yoke's flux conservation): U spans 1's complement.
        let m = CurrentForceModel::hexapole_default().quadratic();
        let red = Reduced::of(&m.flux_map).expect("K_I has a null vector");
        let ones = Vec6::repeat(1.0 / 6f64.sqrt());
        assert!((red.basis_t * ones).amax() < 1e-12);
        assert!((red.basis_t * red.basis - nalgebra::Matrix5::identity()).amax() < 1e-12);
        // 000's flux model (x = normalised flux, F = I) has none.
        let flux = crate::FluxForceModel::paper_000()
            .quadratic()
            .expect("valid");
        assert!(Reduced::of(&flux.flux_map).is_none());
    }

    #[test]
    fn newton_on_five_inputs_reaches_the_points_of_six() {
        // From the same perturbed starts, without branch seeds: the KKT point in the
        // complement of the common mode is the six-input one (to its 1e-8 residual), and
        // N'_k = UᵀN_kU.
        use rand::{Rng, SeedableRng};
        let m = CurrentForceModel::hexapole_default().quadratic();
        let red = Reduced::of(&m.flux_map).expect("null vector");
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        for case in 0..50 {
            let p = Vector3::from_fn(|_, _| rng.random_range(-0.09..0.09));
            let r = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
            let n6 = m.n_matrices(&p);
            let n5 = n_matrices_of(&red.flux_basis, &p);
            for k in 0..3 {
                let want = red.basis_t * n6[k] * red.basis;
                assert!((n5[k] - want).amax() < 1e-12 * n6[k].amax(), "case {case}");
            }
            let exact = solve_unit(&n6, &r, None).expect("solved").x;
            let x0 = exact + Vec6::from_fn(|_, _| rng.random_range(-0.01..0.01));
            let six = refine(6, &n6, &r, &x0, &[], |s| *s).expect("converges");
            let five = refine(6, &n5, &r, &x0, &[], |s| red.basis_t * s).expect("converges");
            let five = red.basis * five;
            assert!(abs_cos(&six, &five) > 1.0 - 1e-12, "case {case}");
            assert!(
                (six.norm_squared() / five.norm_squared() - 1.0).abs() < 1e-7,
                "case {case}"
            );
        }
    }

    #[test]
    fn nan_force_is_an_error_not_a_current() {
        assert!(alloc()
            .allocate(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::zeros())
            .is_err());
    }
}
