//! Seeds for the other KKT branches of 001:(7), per cell of direction × position: what lets
//! the default `ls-newton` allocation reach the global minimum norm where the least-squares
//! table's branch is not the optimal one.
//!
//! **Why.** The table fits, per direction node, the branch that is optimal at the centre,
//! followed over the cube ([`crate::inverse_table`]). Away from the centre another local
//! minimum can take over the optimum, and between direction nodes the optimum can jump
//! between branches (seams). Newton on the KKT conditions from the table's input then lands on
//! a feasible local minimum that is not the global one: measured over 2000 random requests in
//! the ±45 µm cube, 6% of them (up to +33% in norm).
//!
//! **What is stored.** The direction cells of the table's grid times the cells of its fit
//! positions (4³ for the default five points per axis). For each node and fit position the
//! build compares the table's own local minimum with the exact global one
//! ([`crate::exact::solve_unit`]). A cell gets seeds when at one of its 32 corner samples (four
//! direction nodes × eight positions) the global minimum is below the table's by more than
//! [`SWITCH_REL`], or when the corner samples' global minima lie on more than one branch. The
//! seeds are those branches at the cell's centre: each corner's global minimum continued there
//! by KKT Newton, distinct ones kept (the table's own branch among them: at the request the
//! table's input can land on another branch than at the centre). Then each cell also takes its
//! six face neighbours' seeds (in position) as they are: a branch can hold the optimum inside a
//! cell without showing at any of its corner samples. The default table: 27,772 of 41,472
//! cells hold seeds, 78,482 in all (3.8 MB); building them takes 4.6 s of the table's 7.7 s
//! (release, this project's 2-core machine; 3.1 s without them), once: the disk cache keeps them.
//!
//! **Use.** [`crate::allocation::TableAllocator`] runs KKT Newton from the table's input and
//! from each seed of the request's cell and keeps the least norm (stopping early when the
//! table's point is certified global, [`crate::exact::is_psd`]).

use nalgebra::Vector3;

use crate::exact::{abs_cos, kkt_from, solve_unit};
use crate::force_model::Vec6;
use crate::inverse_table::{DirectionGrid, InverseTable};

/// Relative norm excess of the table's local minimum over the global one above which a corner
/// sample marks its cells as switching (below it, a different branch is no better in practice
/// than the goal of 0.1% needs).
pub const SWITCH_REL: f64 = 2e-4;

/// Two unit inputs are the same branch point when `|cos|` between them exceeds this.
const SAME_COS: f64 = 0.999;

/// A neighbour's seed is left out when a kept one is this close (`|cos|`): seeds of one branch
/// at the centres of neighbouring cells differ by a few tenths of a percent. Measured over
/// 20,000 requests: 0.99 keeps 78,482 seeds and misses the minimum by more than 0.1% in 4;
/// 0.98 keeps 73,471 and misses 15; 0.999 keeps 197,397 (twice the time per request) and
/// misses 2.
const NEIGHBOUR_COS: f64 = 0.99;

/// Seeds per (direction cell, position cell), in compressed rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BranchSeeds {
    /// Position cells per axis (0: no seeds, e.g. a Taylor table).
    pub(crate) cells_per_axis: usize,
    /// Half-width of the position cube in p̂ (normalised position).
    pub(crate) half_width: f64,
    /// `offsets[c]..offsets[c + 1]` index `pool` for cell `c`; `c = dir_cell · n³ + pos_cell`.
    pub(crate) offsets: Vec<u32>,
    /// The seeds (normalised unit-direction inputs).
    pub(crate) pool: Vec<Vec6>,
}

impl BranchSeeds {
    /// No seeds.
    pub fn none() -> Self {
        Self::default()
    }

    /// Number of cells that hold at least one seed.
    pub fn seeded_cells(&self) -> usize {
        self.offsets.windows(2).filter(|w| w[1] > w[0]).count()
    }

    /// Number of seeds.
    pub fn len(&self) -> usize {
        self.pool.len()
    }

    /// True when there are no seeds.
    pub fn is_empty(&self) -> bool {
        self.pool.is_empty()
    }

    fn pos_cell(&self, p_hat: &Vector3<f64>) -> usize {
        let n = self.cells_per_axis;
        let w = 2.0 * self.half_width / n as f64;
        let idx = |v: f64| (((v + self.half_width) / w).floor().max(0.0) as usize).min(n - 1);
        (idx(p_hat.x) * n + idx(p_hat.y)) * n + idx(p_hat.z)
    }

    /// The seeds of direction cell `dir_cell` (as [`DirectionGrid::locate`] numbers it) at p̂.
    #[inline]
    pub fn get(&self, dir_cell: usize, p_hat: &Vector3<f64>) -> &[Vec6] {
        if self.cells_per_axis == 0 || p_hat.iter().any(|v| !v.is_finite()) {
            return &[];
        }
        let n3 = self.cells_per_axis.pow(3);
        let c = dir_cell * n3 + self.pos_cell(p_hat);
        match (self.offsets.get(c), self.offsets.get(c + 1)) {
            (Some(&a), Some(&b)) => &self.pool[a as usize..b as usize],
            _ => &[],
        }
    }

    /// Build the seeds of `table` (a least-squares table over the fit positions `axis` per
    /// coordinate, in p̂). Several seconds: one exact solve per node and fit position.
    pub(crate) fn build(table: &InverseTable, axis: &[f64]) -> Self {
        let model = table.model();
        let grid: DirectionGrid = table.grid;
        let np = axis.len();
        let n_cells_axis = np - 1;
        let pos = |i: usize, j: usize, k: usize| Vector3::new(axis[i], axis[j], axis[k]);
        let n_mats: Vec<_> = (0..np * np * np)
            .map(|g| model.n_matrices(&pos(g / (np * np), g / np % np, g % np)))
            .collect();
        // The table's local minimum from its own input (as ls-newton runs it).
        let table_min = |r: &Vector3<f64>, g: usize, p: &Vector3<f64>| -> Option<Vec6> {
            let s = table.unit_input_with_slack(r, p, 0.1);
            kkt_from(&n_mats[g], r, &s, 30).map(|k| k.0)
        };
        // Per node and fit position: (the table's minimum norm, the global minimum). Nodes at a
        // pole share one direction.
        let mut samples: Vec<Vec<(f64, Option<Vec6>)>> = Vec::with_capacity(grid.len());
        for node in 0..grid.len() {
            let (t, q) = (node / grid.n_phi, node % grid.n_phi);
            if (t == 0 || t == grid.n_theta - 1) && q > 0 {
                let first = samples[t * grid.n_phi].clone();
                samples.push(first);
                continue;
            }
            let r = grid.direction(t, q);
            samples.push(
                (0..np * np * np)
                    .map(|g| {
                        let p = pos(g / (np * np), g / np % np, g % np);
                        let mine = table_min(&r, g, &p);
                        let global = solve_unit(&n_mats[g], &r, mine.as_ref()).map(|s| s.x);
                        (mine.map_or(f64::INFINITY, |x| x.norm()), global)
                    })
                    .collect(),
            );
        }
        let same = |a: &Vec6, b: &Vec6| abs_cos(a, b) > SAME_COS;
        let n_dir_cells = (grid.n_theta - 1) * grid.n_phi;
        let n3 = n_cells_axis.pow(3);
        let cell_index = |cell: usize| {
            [
                cell / (n_cells_axis * n_cells_axis),
                cell / n_cells_axis % n_cells_axis,
                cell % n_cells_axis,
            ]
        };
        // N_k at each position cell's centre (the same for every direction cell).
        let n_cen: Vec<_> = (0..n3)
            .map(|cell| {
                let [ci, cj, ck] = cell_index(cell);
                model.n_matrices(&((pos(ci, cj, ck) + pos(ci + 1, cj + 1, ck + 1)) * 0.5))
            })
            .collect();
        let mut offsets = Vec::with_capacity(n_dir_cells * n3 + 1);
        let mut pool: Vec<Vec6> = Vec::new();
        offsets.push(0u32);
        for t in 0..grid.n_theta - 1 {
            for q in 0..grid.n_phi {
                let q1 = (q + 1) % grid.n_phi;
                let corners = [(t, q), (t, q1), (t + 1, q), (t + 1, q1)];
                let r_cen = cell_direction(&grid, t, q);
                for (cell, n_c) in n_cen.iter().enumerate() {
                    let [ci, cj, ck] = cell_index(cell);
                    let mut switching = false;
                    let mut globals: Vec<Vec6> = Vec::with_capacity(32);
                    for &(a, b) in &corners {
                        let node = grid.node(a, b);
                        for d in 0..8 {
                            let g =
                                ((ci + (d & 1)) * np + cj + (d >> 1 & 1)) * np + ck + (d >> 2 & 1);
                            let (mine, global) = samples[node][g];
                            if let Some(x) = global {
                                switching |= mine > x.norm() * (1.0 + SWITCH_REL);
                                globals.push(x);
                            }
                        }
                    }
                    // The branches at the cell's centre.
                    let mut branches: Vec<Vec6> = Vec::new();
                    for x in &globals {
                        if let Some((xc, _, _)) = kkt_from(n_c, &r_cen, x, 30) {
                            if !branches.iter().any(|y| same(y, &xc)) {
                                branches.push(xc);
                            }
                        }
                    }
                    if branches.len() >= 2 || switching {
                        pool.extend(branches);
                    }
                    offsets.push(pool.len() as u32);
                }
            }
        }
        // Dilation in position: a cell also gets its six face neighbours' seeds as they are (a
        // branch can hold the optimum inside a cell without showing at any of its corner
        // samples, and may not reach the cell's centre; over 20,000 requests every such miss
        // had the branch among a neighbour's seeds).
        let mut dilated_offsets = Vec::with_capacity(offsets.len());
        let mut dilated: Vec<Vec6> = Vec::with_capacity(pool.len() * 3);
        dilated_offsets.push(0u32);
        let na = n_cells_axis as isize;
        for t in 0..grid.n_theta - 1 {
            for q in 0..grid.n_phi {
                let dir_cell = grid.node(t, q);
                for cell in 0..n3 {
                    let c = cell_index(cell).map(|v| v as isize);
                    let row = |d: [isize; 3]| -> &[Vec6] {
                        if d.iter().any(|&v| v < 0 || v >= na) {
                            return &[];
                        }
                        let k = dir_cell * n3 + ((d[0] * na + d[1]) * na + d[2]) as usize;
                        &pool[offsets[k] as usize..offsets[k + 1] as usize]
                    };
                    let mut kept: Vec<Vec6> = row(c).to_vec();
                    for a in 0..3 {
                        for s in [-1, 1] {
                            let mut d = c;
                            d[a] += s;
                            for x in row(d) {
                                if !kept.iter().any(|y| abs_cos(y, x) > NEIGHBOUR_COS) {
                                    kept.push(*x);
                                }
                            }
                        }
                    }
                    dilated.extend(kept);
                    dilated_offsets.push(dilated.len() as u32);
                }
            }
        }
        let (offsets, pool) = (dilated_offsets, dilated);
        Self {
            cells_per_axis: n_cells_axis,
            half_width: axis[np - 1],
            offsets,
            pool,
        }
    }
}

/// The centre direction of cell `(t, q)`: its four corner directions' mean, normalised.
fn cell_direction(grid: &DirectionGrid, t: usize, q: usize) -> Vector3<f64> {
    let q1 = (q + 1) % grid.n_phi;
    [(t, q), (t, q1), (t + 1, q), (t + 1, q1)]
        .iter()
        .fold(Vector3::zeros(), |acc, &(a, b)| acc + grid.direction(a, b))
        .normalize()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exact::{is_psd, kkt_newton_from, GiveUp, KktStart};
    use crate::CurrentForceModel;

    #[test]
    fn seeds_lead_to_branches_the_table_misses() {
        // A coarse table (30° directions) so that the build stays short.
        let m = CurrentForceModel::hexapole_default().quadratic();
        let grid = DirectionGrid::with_step_deg(30.0).expect("grid");
        let t = InverseTable::least_squares(&m, grid, 45e-6, 5).expect("table");
        let seeds = t.branch_seeds();
        assert!(seeds.seeded_cells() > 0 && seeds.len() >= seeds.seeded_cells());
        // Outside the cube a request takes the nearest cell's seeds; a NaN position none.
        let r = Vector3::new(0.3, -0.5, 0.81).normalize();
        let edge = Vector3::new(1.0, -1.0, 1.0) * (0.999 * seeds.half_width);
        let beyond = Vector3::new(1.0, -1.0, 1.0) * (3.0 * seeds.half_width);
        assert_eq!(t.branch_seeds_at(&r, &edge), t.branch_seeds_at(&r, &beyond));
        assert!(t
            .branch_seeds_at(&r, &Vector3::new(f64::NAN, 0.0, 0.0))
            .is_empty());
        // Where the table's own KKT point is not the global minimum, a seed of the request's
        // cell mostly reaches it (this coarse grid samples the switches less densely than the
        // default 10° one, whose rate `tests/ls_newton_norm.rs` measures; here 70 of 72).
        let (mut checked, mut fixed) = (0, 0);
        for k in 0..400 {
            let a = k as f64 * 0.618;
            let r = Vector3::new(
                a.cos() * (a * 0.7).sin(),
                a.sin() * (a * 0.7).sin(),
                (a * 0.7).cos(),
            );
            let p =
                Vector3::new((a * 1.3).sin(), (a * 1.7).cos(), (a * 2.9).sin()) * seeds.half_width;
            let n = m.n_matrices(&p);
            let global = solve_unit(&n, &r, None).expect("exact").norm_sq();
            let s = t.unit_input_with_slack(&r, &p, 0.1);
            let start = KktStart::new(&n, &r, &s).expect("seed");
            // `kkt_newton`'s tolerances.
            let own =
                kkt_newton_from(&n, &r, start, 30, 1e-14, GiveUp::NEVER).filter(|k| k.2 < 1e-10);
            if own.is_some_and(|(x, l, _)| {
                x.norm_squared() < global * (1.0 + 1e-3) || is_psd(&n, &l, 1e-9)
            }) {
                continue;
            }
            checked += 1;
            let best = t
                .branch_seeds_at(&r, &p)
                .iter()
                .filter_map(|x| {
                    kkt_newton_from(&n, &r, KktStart::new(&n, &r, x)?, 30, 1e-12, GiveUp::NEVER)
                })
                .map(|(x, _, _)| x.norm_squared())
                .fold(f64::INFINITY, f64::min);
            fixed += usize::from(best < global * (1.0 + 1e-3));
        }
        assert!(
            checked > 0,
            "no request where the table's branch is not the optimum"
        );
        assert!(
            fixed * 10 >= checked * 9,
            "seeds reach the optimum in {fixed} of {checked}"
        );
    }
}
