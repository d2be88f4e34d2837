//! A byte format for [`InverseTable`], so that a table built once (seconds of Newton solves)
//! can be kept between runs: the binary's disk cache stores these bytes (see
//! [`crate::allocation::TableStore`]); this module does no I/O.
//!
//! Layout (little-endian): the magic `MSINVT02`; the *recipe* — kind, direction grid, range,
//! points per axis and the whole force model (ℓ, M, g, output and input maps, unit) — then
//! the node coefficients, the seam branches' pool of distinct corner coefficients, the seam
//! cells (sorted) as pool indices, the bicubic stencil signs, the branch seeds
//! ([`crate::branch_seeds`]: position cells per axis, cube half-width, row offsets, seeds), and
//! a [`checksum`] of everything before it. Decoding checks the magic, the checksum, that
//! the recipe is exactly the one asked for (bit for bit), every count against the grid and
//! the bytes left, and that every value is finite: a truncated, corrupt or stale entry is an
//! error, never a table.

use crate::branch_seeds::BranchSeeds;
use crate::force_model::QuadraticForceModel;
use crate::inverse_table::{DirectionGrid, InverseTable, NodeCoeffs, TableKind, N_COEFF, N_OCT};
use crate::N_POLES;

const MAGIC: &[u8; 8] = b"MSINVT03";
const NODE_VALUES: usize = N_OCT * N_POLES * N_COEFF;

/// FNV-1a, 64 bit: a stable hash (the same on every machine and toolchain) for cache keys and
/// the checksum.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The checksum of an encoded table: FNV-1a's step over 64-bit little-endian words (then the
/// remaining bytes), eight times fewer steps than [`fnv1a64`] on tens of megabytes. Each step
/// is a bijection of the state, so any change of one word changes the sum.
pub fn checksum(bytes: &[u8]) -> u64 {
    let words = bytes.chunks_exact(8);
    let tail = words.remainder();
    let h = words.fold(0xcbf2_9ce4_8422_2325_u64, |h, w| {
        let w = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        (h ^ w).wrapping_mul(0x0000_0100_0000_01b3)
    });
    tail.iter().fold(h, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The recipe of a table: what it is built from. Its bytes open every encoded table and its
/// hash names the cache entry ([`recipe_key`]).
pub fn recipe_bytes(
    model: &QuadraticForceModel,
    kind: TableKind,
    grid: DirectionGrid,
    range_m: f64,
    points_per_axis: usize,
) -> Vec<u8> {
    let mut w = Vec::with_capacity(1024);
    w.extend_from_slice(MAGIC);
    w.push(match kind {
        TableKind::Taylor => 0,
        TableKind::LeastSquares => 1,
    });
    put_u64(&mut w, grid.n_theta as u64);
    put_u64(&mut w, grid.n_phi as u64);
    put_f64(&mut w, range_m);
    put_u64(&mut w, points_per_axis as u64);
    put_f64(&mut w, model.pole_distance_m);
    model.flux_map.iter().for_each(|v| put_f64(&mut w, *v));
    put_f64(&mut w, model.force_scale_n);
    model.output_map.iter().for_each(|v| put_f64(&mut w, *v));
    model.input_map.iter().for_each(|v| put_f64(&mut w, *v));
    put_u64(&mut w, model.unit.len() as u64);
    w.extend_from_slice(model.unit.as_bytes());
    w
}

/// The cache key of a recipe: `taylor-<hash>` or `ls-<hash>` (16 hex digits).
pub fn recipe_key(recipe: &[u8], kind: TableKind) -> String {
    let name = match kind {
        TableKind::Taylor => "taylor",
        TableKind::LeastSquares => "ls",
    };
    format!("{name}-{:016x}", fnv1a64(recipe))
}

fn put_u64(w: &mut Vec<u8>, v: u64) {
    w.extend_from_slice(&v.to_le_bytes());
}

fn put_f64(w: &mut Vec<u8>, v: f64) {
    w.extend_from_slice(&v.to_le_bytes());
}

fn put_node(w: &mut Vec<u8>, c: &NodeCoeffs) {
    for oct in c {
        for input in oct {
            input.iter().for_each(|v| put_f64(w, *v));
        }
    }
}

/// Encode `table` (recipe, coefficients, seam pool and seams as pool indices, stencils,
/// checksum).
pub fn encode(table: &InverseTable) -> Vec<u8> {
    let p = table.parts();
    let mut w = recipe_bytes(
        p.model,
        table.kind,
        table.grid,
        table.range_m,
        table.points_per_axis,
    );
    put_u64(&mut w, p.coeffs.len() as u64);
    p.coeffs.iter().for_each(|c| put_node(&mut w, c));
    put_u64(&mut w, p.seam_pool.len() as u64);
    p.seam_pool.iter().for_each(|c| put_node(&mut w, c));
    let mut cells: Vec<_> = p.seams.iter().collect();
    cells.sort_by_key(|(cell, _)| **cell);
    put_u64(&mut w, cells.len() as u64);
    for (cell, sets) in cells {
        put_u64(&mut w, *cell as u64);
        put_u64(&mut w, sets.len() as u64);
        for i in sets.iter().flatten() {
            w.extend_from_slice(&i.to_le_bytes());
        }
    }
    put_u64(&mut w, p.stencil_signs.len() as u64);
    for s in p.stencil_signs {
        match s {
            None => w.push(0),
            Some(signs) => {
                w.push(1);
                signs.iter().for_each(|v| put_f64(&mut w, *v));
            }
        }
    }
    let b = p.branch_seeds;
    put_u64(&mut w, b.cells_per_axis as u64);
    put_f64(&mut w, b.half_width);
    put_u64(&mut w, b.offsets.len() as u64);
    for o in &b.offsets {
        w.extend_from_slice(&o.to_le_bytes());
    }
    put_u64(&mut w, b.pool.len() as u64);
    b.pool.iter().flatten().for_each(|v| put_f64(&mut w, *v));
    let sum = checksum(&w);
    put_u64(&mut w, sum);
    w
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.b.len() - self.at < n {
            return Err(format!("truncated at byte {}", self.at));
        }
        self.at += n;
        Ok(&self.b[self.at - n..self.at])
    }

    fn u64(&mut self) -> Result<u64, String> {
        let s = self.take(8)?;
        Ok(u64::from_le_bytes(s.try_into().expect("8 bytes")))
    }

    fn f64(&mut self) -> Result<f64, String> {
        let v = f64::from_bits(self.u64()?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("non-finite value before byte {}", self.at))
        }
    }

    /// A count of items of `item_bytes` each, at most `max` and within the bytes left.
    fn count(&mut self, what: &str, max: usize, item_bytes: usize) -> Result<usize, String> {
        let n = self.u64()?;
        let left = (self.b.len() - self.at) / item_bytes.max(1);
        if n > max as u64 || n > left as u64 {
            return Err(format!("{what}: count {n} (at most {max}, {left} fit)"));
        }
        Ok(n as usize)
    }

    fn node(&mut self) -> Result<NodeCoeffs, String> {
        let at = self.at;
        let raw = self.take(NODE_VALUES * 8)?;
        let mut c: NodeCoeffs = [[[0.0; N_COEFF]; N_POLES]; N_OCT];
        let mut values = raw
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")));
        let mut finite = true;
        for v in c.iter_mut().flatten().flatten() {
            let x = values.next().expect("NODE_VALUES values");
            finite &= x.is_finite();
            *v = x;
        }
        if finite {
            Ok(c)
        } else {
            Err(format!("non-finite coefficient in bytes {at}.."))
        }
    }
}

/// Decode a table encoded by [`encode`] for exactly this recipe (`recipe_bytes(model, kind,
/// grid, range_m, points_per_axis)`); any mismatch, damage or truncation is an `Err` naming it.
pub fn decode(
    bytes: &[u8],
    model: &QuadraticForceModel,
    kind: TableKind,
    grid: DirectionGrid,
    range_m: f64,
    points_per_axis: usize,
) -> Result<InverseTable, String> {
    let recipe = recipe_bytes(model, kind, grid, range_m, points_per_axis);
    if bytes.len() < recipe.len() + 8 {
        return Err(format!("{} bytes: too short", bytes.len()));
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    if checksum(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
        return Err("checksum mismatch (damaged)".into());
    }
    if body[..8] != MAGIC[..] {
        return Err("not a magservo allocation table (or another format version)".into());
    }
    if body[..recipe.len()] != recipe[..] {
        return Err("built for another model, grid or fit (stale)".into());
    }
    let mut r = Reader {
        b: body,
        at: recipe.len(),
    };
    let node_bytes = NODE_VALUES * 8;
    let n_nodes = r.count("nodes", grid.len(), node_bytes)?;
    if n_nodes != grid.len() {
        return Err(format!("{n_nodes} nodes for a grid of {}", grid.len()));
    }
    let coeffs = (0..n_nodes)
        .map(|_| r.node())
        .collect::<Result<Vec<_>, _>>()?;
    let n_cells = (grid.n_theta - 1) * grid.n_phi;
    // At most 64 branches of four corners in every cell.
    let n_pool = r.count("seam pool", n_cells * 4 * 64, node_bytes)?;
    let seam_pool = (0..n_pool)
        .map(|_| r.node())
        .collect::<Result<Vec<_>, _>>()?;
    let n_seams = r.count("seam cells", n_cells, 16)?;
    let mut seams = std::collections::HashMap::with_capacity(n_seams);
    for _ in 0..n_seams {
        let cell = r.u64()?;
        if cell >= n_cells as u64 {
            return Err(format!("seam cell {cell} of {n_cells}"));
        }
        let n_sets = r.count("seam branches", 64, 16)?;
        if n_sets == 0 {
            return Err(format!("seam cell {cell} without a branch"));
        }
        let mut sets = Vec::with_capacity(n_sets);
        for _ in 0..n_sets {
            let mut set = [0u32; 4];
            for i in set.iter_mut() {
                *i = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes"));
                if *i as usize >= n_pool {
                    return Err(format!("seam corner {i} of a pool of {n_pool}"));
                }
            }
            sets.push(set);
        }
        if seams.insert(cell as usize, sets).is_some() {
            return Err(format!("seam cell {cell} twice"));
        }
    }
    let n_stencils = r.count("stencils", n_cells, 1)?;
    if n_stencils != n_cells {
        return Err(format!("{n_stencils} stencils for {n_cells} cells"));
    }
    let mut stencil_signs = Vec::with_capacity(n_cells);
    for _ in 0..n_cells {
        stencil_signs.push(match r.take(1)?[0] {
            0 => None,
            1 => {
                let mut s = [0.0; 16];
                for v in s.iter_mut() {
                    *v = r.f64()?;
                }
                Some(s)
            }
            f => return Err(format!("stencil flag {f}")),
        });
    }
    let branch_seeds = branch_seeds(&mut r, n_cells, kind)?;
    if r.at != body.len() {
        return Err(format!("{} bytes after the table", body.len() - r.at));
    }
    Ok(InverseTable::from_parts(
        kind,
        grid,
        range_m,
        points_per_axis,
        coeffs,
        seams,
        seam_pool,
        stencil_signs,
        model.clone(),
        branch_seeds,
    ))
}

/// The branch-seed section: offsets rising from 0 to the pool's length, one row per direction
/// cell × position cell (none for a Taylor table), every seed finite.
fn branch_seeds(
    r: &mut Reader<'_>,
    n_cells: usize,
    kind: TableKind,
) -> Result<BranchSeeds, String> {
    let cells_per_axis = r.u64()?;
    if cells_per_axis > 64 || (kind == TableKind::Taylor && cells_per_axis != 0) {
        return Err(format!(
            "branch seeds: {cells_per_axis} position cells per axis"
        ));
    }
    let cells_per_axis = cells_per_axis as usize;
    let half_width = r.f64()?;
    let rows = if cells_per_axis == 0 {
        0
    } else {
        n_cells * cells_per_axis.pow(3) + 1
    };
    let n_off = r.count("branch seed offsets", rows, 4)?;
    if n_off != rows {
        return Err(format!("{n_off} branch seed offsets for {rows}"));
    }
    let mut offsets = Vec::with_capacity(n_off);
    for _ in 0..n_off {
        let o = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes"));
        if offsets.last().is_some_and(|&prev| o < prev) || (offsets.is_empty() && o != 0) {
            return Err(format!("branch seed offset {o} out of order"));
        }
        offsets.push(o);
    }
    let n_pool = r.count("branch seeds", usize::MAX, 6 * 8)?;
    if offsets.last().map_or(0, |&o| o as usize) != n_pool {
        return Err(format!(
            "branch seed offsets end before/after the {n_pool} seeds"
        ));
    }
    let mut pool = Vec::with_capacity(n_pool);
    for _ in 0..n_pool {
        let mut x = crate::force_model::Vec6::zeros();
        for v in x.iter_mut() {
            *v = r.f64()?;
        }
        pool.push(x);
    }
    Ok(BranchSeeds {
        cells_per_axis,
        half_width,
        offsets,
        pool,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CurrentForceModel;
    use nalgebra::Vector3;

    fn table() -> (QuadraticForceModel, DirectionGrid, InverseTable) {
        let m = CurrentForceModel::hexapole_default().quadratic();
        let grid = DirectionGrid::with_step_deg(30.0).expect("grid");
        let t = InverseTable::least_squares(&m, grid, 45e-6, 5).expect("table");
        (m, grid, t)
    }

    #[test]
    fn a_decoded_table_is_the_built_one_and_damage_is_refused() {
        let (m, grid, t) = table();
        let bytes = encode(&t);
        let kind = TableKind::LeastSquares;
        let back = decode(&bytes, &m, kind, grid, 45e-6, 5).expect("decode");
        // Bit for bit: the same bytes again, and the same inputs everywhere.
        assert_eq!(encode(&back), bytes);
        assert_eq!(back.seam_cells(), t.seam_cells());
        assert!(!t.branch_seeds().is_empty());
        assert_eq!(back.branch_seeds(), t.branch_seeds());
        for k in 0..200 {
            let a = k as f64 * 0.37;
            let r = Vector3::new(
                a.cos() * (a * 0.3).sin(),
                a.sin() * (a * 0.3).sin(),
                (a * 0.3).cos(),
            );
            let p = Vector3::new(0.3 * a.sin(), -0.2 * a.cos(), 0.1);
            assert_eq!(t.unit_input(&r, &p), back.unit_input(&r, &p));
        }
        // Truncated, one bit flipped, another recipe, trailing bytes: all refused.
        let err = |b: &[u8]| decode(b, &m, kind, grid, 45e-6, 5).unwrap_err();
        assert!(err(&bytes[..bytes.len() / 2]).contains("checksum"));
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 3] ^= 4;
        assert!(err(&flipped).contains("checksum"));
        assert!(decode(&bytes, &m, kind, grid, 40e-6, 5)
            .unwrap_err()
            .contains("stale"));
        let mut m2 = m.clone();
        m2.force_scale_n *= 1.0 + 1e-15;
        assert!(decode(&bytes, &m2, kind, grid, 45e-6, 5)
            .unwrap_err()
            .contains("stale"));
        assert!(err(b"").contains("too short"));
        // A well-formed checksum over inconsistent content is still refused.
        let mut long = bytes[..bytes.len() - 8].to_vec();
        long.push(0);
        let sum = checksum(&long);
        long.extend_from_slice(&sum.to_le_bytes());
        assert!(err(&long).contains("after the table"));
    }

    #[test]
    fn keys_differ_by_recipe_and_are_stable() {
        let (m, grid, _) = table();
        let a = recipe_bytes(&m, TableKind::LeastSquares, grid, 45e-6, 5);
        let b = recipe_bytes(&m, TableKind::LeastSquares, grid, 45e-6, 7);
        assert_ne!(
            recipe_key(&a, TableKind::LeastSquares),
            recipe_key(&b, TableKind::LeastSquares)
        );
        // FNV-1a 64 of "a" (the published test vector).
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
