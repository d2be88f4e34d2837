//! The multi-coil rig of paper 002 (BatMag): a field model linear in the coil currents,
//! B(p) = B̃(p) I (002 III.C), and the force on an induced dipole (002:(10)–(11), (17)).
//!
//! * [`harmonic`]: the divergence- and curl-free polynomial basis (gradients of solid
//!   harmonics).
//! * [`HarmonicFieldModel`]: B̃(p) and its position derivatives B̂_i(p) = ∂B̃/∂p_i (002:(12))
//!   from fitted coefficients; [`FieldModelFile`] is its file form.
//! * [`k_mag`], [`dipole_force`], [`force_quadratic_forms`]: F = (m·∇)B with m = k_mag B.
//!
//! # The factor ½ in 002:(11)
//! For a linear induced moment m = k_mag B the energy is U = −½ m·B, so
//! F = (k_mag/2) ∇|B|² = k_mag (∇B)ᵀ B = k_mag (B·∇)B (curl-free B). 002:(11) writes
//! ∇(Bᵀ k_mag B) = 2 k_mag (∇B)ᵀ B, twice that; its own (17) has the right form. This module
//! uses (17): F_i = k_mag Iᵀ B̂_iᵀ B̃ I, pinned by a test against (k/2)∇|B|².

pub mod allocation;
#[cfg(feature = "sdp-openblas")]
pub mod conic;
pub mod harmonic;
pub mod thermal;

use nalgebra::{DMatrix, Matrix3, Matrix3xX, Vector3};
use serde::{Deserialize, Serialize};

use crate::ActuationError;
use harmonic::{sym_index, HarmonicBasis, JET_WIDTH};
use magservo_core::constants::MU0_H_PER_M;

/// The field per ampere at a point and its position derivatives: B̃ (3 × n, T/A) and
/// B̂_i = ∂B̃/∂p_i (3 × n each, T/(A·m)), 002:(12).
#[derive(Debug, Clone, PartialEq)]
pub struct FieldJet {
    /// B̃(p): column k is coil k's field per ampere, T/A.
    pub field: Matrix3xX<f64>,
    /// ∂B̃/∂p_i for i = x, y, z, T/(A·m).
    pub gradient: [Matrix3xX<f64>; 3],
}

impl FieldJet {
    /// Flux density B = B̃ I, T, for currents `i_a` (A).
    pub fn field_t(&self, i_a: &[f64]) -> Vector3<f64> {
        mat_vec(&self.field, i_a)
    }

    /// Field gradient G\[a\]\[i\] = ∂B_a/∂p_i, T/m, for currents `i_a`.
    pub fn gradient_t_per_m(&self, i_a: &[f64]) -> Matrix3<f64> {
        Matrix3::from_columns(&[
            mat_vec(&self.gradient[0], i_a),
            mat_vec(&self.gradient[1], i_a),
            mat_vec(&self.gradient[2], i_a),
        ])
    }
}

fn mat_vec(m: &Matrix3xX<f64>, v: &[f64]) -> Vector3<f64> {
    let mut out = Vector3::zeros();
    for (k, &x) in v.iter().enumerate().take(m.ncols()) {
        out += m.column(k) * x;
    }
    out
}

/// A field model linear in the coil currents.
pub trait FieldModel {
    /// Number of coils.
    fn n_coils(&self) -> usize;
    /// B̃ and B̂_i at `p_m` (m, rig frame).
    fn jet(&self, p_m: &Vector3<f64>) -> FieldJet;
    /// [`Self::jet`] at each of `points_m` (a model may share work between them).
    fn jets(&self, points_m: &[Vector3<f64>]) -> Vec<FieldJet> {
        points_m.iter().map(|p| self.jet(p)).collect()
    }
    /// `None` when `p_m` is inside the region the model is valid in, else that region in
    /// words (for the error). Default: valid everywhere (a physical model).
    fn outside_region(&self, p_m: &Vector3<f64>) -> Option<String> {
        let _ = p_m;
        None
    }
}

/// B̃(p) = Σ_j ∇S_j(q) c_jᵀ, q = (p − centre)/scale: the harmonic polynomial of
/// [`harmonic`], one coefficient row per basis function and a column per coil (T/A).
#[derive(Debug, Clone)]
pub struct HarmonicFieldModel {
    basis: HarmonicBasis,
    centre_m: Vector3<f64>,
    scale_m: f64,
    /// nb × n_coils, T/A.
    coeffs: DMatrix<f64>,
    /// `coeffs` as a dense table of monomial coefficients (see [`JetTable`]).
    table: JetTable,
}

/// [`HarmonicBasis::jet_table`] repacked for evaluation: the outputs (field components of
/// every coil, then their second derivatives) in blocks of [`LANES`], each block a run of
/// rows (one per monomial that the block's outputs use) of `LANES` values. A block's
/// accumulators stay in registers over all its rows; the field's top-degree monomials are
/// not in the derivative blocks (their second derivatives are zero).
#[derive(Clone)]
struct JetTable {
    data: Vec<f64>,
    /// Monomials of the field, and of its derivatives (one degree fewer).
    rows: [usize; 2],
    /// Blocks of each kind.
    blocks: [usize; 2],
}

/// Outputs per block of [`JetTable`]: four SSE2 registers, twice (even and odd rows).
const LANES: usize = 8;

impl JetTable {
    fn new(basis: &HarmonicBasis, coeffs: &DMatrix<f64>, scale_m: f64) -> Self {
        let coils = coeffs.ncols();
        let dense = basis.jet_table(coils, |j, k| coeffs[(j, k)], 1.0 / scale_m);
        let nm = basis.n_monomials();
        let rows = [
            nm,
            HarmonicBasis::n_monomials_for(basis.order().saturating_sub(1)),
        ];
        let outputs = [3 * coils, 6 * coils];
        let blocks = outputs.map(|o| o.div_ceil(LANES));
        let mut data =
            Vec::with_capacity(blocks[0] * rows[0] * LANES + blocks[1] * rows[1] * LANES);
        for kind in 0..2 {
            for b in 0..blocks[kind] {
                for i in 0..rows[kind] {
                    for l in 0..LANES {
                        let o = b * LANES + l;
                        let v = if o < outputs[kind] {
                            // Field output o = 3k + a; derivative output o = 6k + s.
                            let (k, e) = if kind == 0 {
                                (o / 3, o % 3)
                            } else {
                                (o / 6, 3 + o % 6)
                            };
                            dense[(i * coils + k) * JET_WIDTH + e]
                        } else {
                            0.0
                        };
                        data.push(v);
                    }
                }
            }
        }
        Self { data, rows, blocks }
    }

    /// The blocks in output order, each with its number of rows.
    fn blocks(&self) -> impl Iterator<Item = (usize, &[f64])> {
        let mut data = self.data.as_slice();
        (0..2)
            .flat_map(|kind| std::iter::repeat_n(self.rows[kind], self.blocks[kind]))
            .map(move |rows| {
                let (block, rest) = data.split_at(rows * LANES);
                data = rest;
                (rows, block)
            })
    }

    /// Number of outputs of [`Self::eval`], padding included.
    fn outputs(&self) -> usize {
        (self.blocks[0] + self.blocks[1]) * LANES
    }

    /// Every output at monomial values `mono`: `out[3k + a]` is B_a of coil k (T/A),
    /// `out[self.derivatives() + 6k + s]` its packed derivative s (T/(A·m)).
    fn eval(&self, mono: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.outputs()];
        for ((rows, block), o) in self.blocks().zip(out.chunks_exact_mut(LANES)) {
            // Two sets of accumulators (even and odd rows) halve the add chains.
            let (mut even, mut odd) = ([0.0; LANES], [0.0; LANES]);
            let mut pairs = block.chunks_exact(2 * LANES);
            let mut m2 = mono[..rows].chunks_exact(2);
            for (t, m) in (&mut pairs).zip(&mut m2) {
                for l in 0..LANES {
                    even[l] += m[0] * t[l];
                    odd[l] += m[1] * t[LANES + l];
                }
            }
            if let Some(m) = m2.remainder().first() {
                let t = pairs.remainder();
                for l in 0..LANES {
                    even[l] += m * t[l];
                }
            }
            for l in 0..LANES {
                o[l] = even[l] + odd[l];
            }
        }
        out
    }

    /// [`Self::eval`] at two points in one pass over the table (each row loaded once for both).
    fn eval2(&self, mono: [&[f64]; 2]) -> [Vec<f64>; 2] {
        let mut out = [vec![0.0; self.outputs()], vec![0.0; self.outputs()]];
        for (b, (rows, block)) in self.blocks().enumerate() {
            let (mut a0, mut a1) = ([0.0; LANES], [0.0; LANES]);
            let rows = block
                .chunks_exact(LANES)
                .zip(&mono[0][..rows])
                .zip(&mono[1][..rows]);
            for ((t, x0), x1) in rows {
                for l in 0..LANES {
                    a0[l] += x0 * t[l];
                    a1[l] += x1 * t[l];
                }
            }
            out[0][b * LANES..(b + 1) * LANES].copy_from_slice(&a0);
            out[1][b * LANES..(b + 1) * LANES].copy_from_slice(&a1);
        }
        out
    }

    /// Offset of the derivative outputs in [`Self::eval`]'s result.
    fn derivatives(&self) -> usize {
        self.blocks[0] * LANES
    }
}

impl std::fmt::Debug for JetTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "JetTable({} entries)", self.data.len())
    }
}

impl HarmonicFieldModel {
    /// A model of field order `order` about `centre_m` with length scale `scale_m` (m) and
    /// coefficients `coeffs` ((order+2)²−1 rows, one column per coil, T/A).
    pub fn new(
        order: usize,
        centre_m: Vector3<f64>,
        scale_m: f64,
        coeffs: DMatrix<f64>,
    ) -> Result<Self, ActuationError> {
        let basis = HarmonicBasis::new(order);
        let bad = |what: String| ActuationError::FieldModel(what);
        if coeffs.nrows() != basis.len() || coeffs.ncols() == 0 {
            return Err(bad(format!(
                "order {order} needs {} coefficients per coil, got {} for {} coils",
                basis.len(),
                coeffs.nrows(),
                coeffs.ncols()
            )));
        }
        if !(scale_m > 0.0 && scale_m.is_finite() && centre_m.iter().all(|v| v.is_finite())) {
            return Err(bad(format!(
                "scale_m = {scale_m} and centre_m must be finite, scale > 0"
            )));
        }
        if !coeffs.iter().all(|v| v.is_finite()) {
            return Err(bad("a coefficient is not finite".into()));
        }
        let table = JetTable::new(&basis, &coeffs, scale_m);
        Ok(Self {
            basis,
            centre_m,
            scale_m,
            coeffs,
            table,
        })
    }

    /// The basis.
    pub fn basis(&self) -> &HarmonicBasis {
        &self.basis
    }

    /// Centre, m.
    pub fn centre_m(&self) -> Vector3<f64> {
        self.centre_m
    }

    /// Length scale, m.
    pub fn scale_m(&self) -> f64 {
        self.scale_m
    }

    /// Coefficients, nb × n_coils, T/A.
    pub fn coeffs(&self) -> &DMatrix<f64> {
        &self.coeffs
    }

    /// Whether `p_m` lies in the cube the model was fitted over (|q|∞ ≤ 1, with a 1e-9
    /// margin for rounding): outside it the polynomial extrapolates.
    pub fn contains(&self, p_m: &Vector3<f64>) -> bool {
        self.q(p_m).iter().all(|v| v.abs() <= 1.0 + 1e-9)
    }

    /// The basis's monomials at `p_m`.
    fn monomials(&self, p_m: &Vector3<f64>) -> Vec<f64> {
        let mut mono = vec![0.0; self.basis.n_monomials()];
        self.basis.monomials_into(&self.q(p_m), &mut mono);
        mono
    }

    /// The jet from [`JetTable::eval`]'s outputs.
    fn jet_from(&self, out: &[f64]) -> FieldJet {
        let n = self.coeffs.ncols();
        let d = &out[self.table.derivatives()..];
        let mut field = Matrix3xX::zeros(n);
        let mut gradient = [
            Matrix3xX::zeros(n),
            Matrix3xX::zeros(n),
            Matrix3xX::zeros(n),
        ];
        for k in 0..n {
            for a in 0..3 {
                field[(a, k)] = out[3 * k + a];
                for (i, g) in gradient.iter_mut().enumerate() {
                    g[(a, k)] = d[6 * k + sym_index(a, i)];
                }
            }
        }
        FieldJet { field, gradient }
    }

    /// The dimensionless position.
    pub fn q(&self, p_m: &Vector3<f64>) -> [f64; 3] {
        let q = (p_m - self.centre_m) / self.scale_m;
        [q.x, q.y, q.z]
    }

    /// The file form.
    pub fn to_file(&self) -> FieldModelFile {
        FieldModelFile {
            model: "harmonic".into(),
            order: self.basis.order(),
            centre_m: [self.centre_m.x, self.centre_m.y, self.centre_m.z],
            scale_m: self.scale_m,
            coefficients_t_per_a: (0..self.coeffs.ncols())
                .map(|k| self.coeffs.column(k).iter().copied().collect())
                .collect(),
        }
    }

    /// From the file form (validated).
    pub fn from_file(f: &FieldModelFile) -> Result<Self, ActuationError> {
        if f.model != "harmonic" {
            return Err(ActuationError::FieldModel(format!(
                "model = {:?} is not a field model kind (known: \"harmonic\")",
                f.model
            )));
        }
        if f.order > MAX_ORDER {
            return Err(ActuationError::FieldModel(format!(
                "order = {} is above the largest supported order {MAX_ORDER}",
                f.order
            )));
        }
        let n = f.coefficients_t_per_a.len();
        let nb = f.coefficients_t_per_a.first().map_or(0, Vec::len);
        if f.coefficients_t_per_a.iter().any(|c| c.len() != nb) {
            return Err(ActuationError::FieldModel(
                "coefficients_t_per_a: every coil needs the same number of coefficients".into(),
            ));
        }
        let coeffs = DMatrix::from_fn(nb, n, |j, k| f.coefficients_t_per_a[k][j]);
        Self::new(f.order, Vector3::from(f.centre_m), f.scale_m, coeffs)
    }
}

/// Largest field order a model file may ask for (keeps the basis, 255 terms per coil at 14,
/// and its evaluation small).
pub const MAX_ORDER: usize = 14;

impl FieldModel for HarmonicFieldModel {
    fn outside_region(&self, p_m: &Vector3<f64>) -> Option<String> {
        (!self.contains(p_m)).then(|| {
            format!(
                "the cube of half side {} mm about {:?} mm the model was fitted over",
                self.scale_m * 1e3,
                (self.centre_m * 1e3).as_slice()
            )
        })
    }

    fn n_coils(&self) -> usize {
        self.coeffs.ncols()
    }

    /// Every coil's field and gradient as Σ_i monomial_i(q) · row_i, one pass over the
    /// coefficients folded into a dense table by [`HarmonicBasis::jet_table`].
    fn jet(&self, p_m: &Vector3<f64>) -> FieldJet {
        let out = self.table.eval(&self.monomials(p_m));
        self.jet_from(&out)
    }

    /// Two points per pass over the table (a two-robot problem's set-up is one pass).
    fn jets(&self, points_m: &[Vector3<f64>]) -> Vec<FieldJet> {
        let mut jets = Vec::with_capacity(points_m.len());
        let mut pairs = points_m.chunks_exact(2);
        for pair in &mut pairs {
            let (m0, m1) = (self.monomials(&pair[0]), self.monomials(&pair[1]));
            for out in self.table.eval2([&m0, &m1]) {
                jets.push(self.jet_from(&out));
            }
        }
        jets.extend(pairs.remainder().iter().map(|p| self.jet(p)));
        jets
    }
}

/// The file form of a field model (TOML): the basis is [`harmonic`]'s ∇S_lm in the order
/// l = 1..=order+1, m = −l..=l, evaluated at q = (p − centre_m)/scale_m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldModelFile {
    /// `"harmonic"`.
    pub model: String,
    /// Polynomial order of the field.
    pub order: usize,
    /// Expansion centre, m.
    pub centre_m: [f64; 3],
    /// Length scale, m.
    pub scale_m: f64,
    /// One array per coil, (order+2)²−1 coefficients each, T/A.
    pub coefficients_t_per_a: Vec<Vec<f64>>,
}

/// k_mag = 8π r³ χ / (3 μ₀ (3 + χ)), A·m²/T, of a soft-magnetic sphere of radius `radius_m`
/// and susceptibility `chi` (002:(10); m = k_mag B).
pub fn k_mag(radius_m: f64, chi: f64) -> f64 {
    8.0 * std::f64::consts::PI * radius_m.powi(3) * chi / (3.0 * MU0_H_PER_M * (3.0 + chi))
}

/// Force on an induced dipole m = k_mag B, N: F = k_mag (∇B)ᵀ B (002:(17)), with
/// G\[a\]\[i\] = ∂B_a/∂p_i (T/m), B in T, k_mag in A·m²/T.
pub fn dipole_force(k_mag: f64, field_t: &Vector3<f64>, gradient: &Matrix3<f64>) -> Vector3<f64> {
    gradient.transpose() * field_t * k_mag
}

/// The force as quadratic forms in the currents: F_i = Iᵀ Q_i I with the symmetric
/// Q_i = (k_mag/2)(B̂_iᵀ B̃ + B̃ᵀ B̂_i), N/A²; ∂F_i/∂I = 2 Q_i I (the rows of 002:(16)).
pub fn force_quadratic_forms(k_mag: f64, jet: &FieldJet) -> [DMatrix<f64>; 3] {
    let b = DMatrix::from_fn(3, jet.field.ncols(), |r, c| jet.field[(r, c)]);
    std::array::from_fn(|i| {
        let g = DMatrix::from_fn(3, jet.gradient[i].ncols(), |r, c| jet.gradient[i][(r, c)]);
        let m = g.transpose() * &b;
        (&m + m.transpose()) * (0.5 * k_mag)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> HarmonicFieldModel {
        let nb = HarmonicBasis::new(3).len();
        let coeffs = DMatrix::from_fn(nb, 4, |j, k| {
            1e-3 * (((j * 7 + k * 3) % 11) as f64 - 5.0) / (1.0 + j as f64)
        });
        HarmonicFieldModel::new(3, Vector3::new(1e-3, 0.0, -2e-3), 0.0175, coeffs).expect("model")
    }

    #[test]
    fn k_mag_is_002_10() {
        // χ → ∞: k = 8πr³/(3μ₀), the saturating limit of a high-χ sphere.
        let r: f64 = 350e-6;
        let lim = 8.0 * std::f64::consts::PI * r.powi(3) / (3.0 * MU0_H_PER_M);
        assert!((k_mag(r, 1e12) - lim).abs() < 1e-9 * lim);
        assert!((k_mag(r, 1000.0) - lim * 1000.0 / 1003.0).abs() < 1e-12 * lim);
    }

    #[test]
    fn force_is_half_the_gradient_of_k_b_squared_not_002_11_as_printed() {
        // F = (k/2)∇|B|²: finite differences of the model's |B|². 002:(11) as printed,
        // ∇(k|B|²), is twice this; the test fails for it.
        let m = model();
        let i = [0.7, -1.1, 0.4, 2.0];
        let k = k_mag(250e-6, 1000.0);
        let p = Vector3::new(4e-3, -6e-3, 9e-3);
        let jet = m.jet(&p);
        let f = dipole_force(k, &jet.field_t(&i), &jet.gradient_t_per_m(&i));
        let h = 1e-7;
        let b2 = |p: Vector3<f64>| m.jet(&p).field_t(&i).norm_squared();
        for a in 0..3 {
            let mut d = Vector3::zeros();
            d[a] = h;
            let fd = 0.5 * k * (b2(p + d) - b2(p - d)) / (2.0 * h);
            assert!(
                (f[a] - fd).abs() < 1e-6 * f.norm(),
                "axis {a}: {} vs {fd}",
                f[a]
            );
        }
        // And the quadratic forms give the same force.
        let q = force_quadratic_forms(k, &jet);
        let iv = nalgebra::DVector::from_column_slice(&i);
        for a in 0..3 {
            let fq = iv.dot(&(&q[a] * &iv));
            assert!((fq - f[a]).abs() < 1e-12 * f.norm());
        }
    }

    #[test]
    fn model_gradient_is_the_derivative_of_its_field_and_traceless() {
        let m = model();
        let p = Vector3::new(-5e-3, 3e-3, 12e-3);
        let jet = m.jet(&p);
        let h = 1e-7;
        for i in 0..3 {
            let mut d = Vector3::zeros();
            d[i] = h;
            let fd = (m.jet(&(p + d)).field - m.jet(&(p - d)).field) / (2.0 * h);
            let err = (&fd - &jet.gradient[i]).norm();
            assert!(err < 1e-6 * jet.gradient[i].norm(), "{i}: {err}");
        }
        let cur = [1.0, 0.2, -0.3, 0.9];
        let g = jet.gradient_t_per_m(&cur);
        assert!(g.trace().abs() < 1e-12 * g.norm());
        assert!((g - g.transpose()).norm() < 1e-12 * g.norm());
    }

    #[test]
    fn the_jet_table_is_the_basis_sum() {
        // The dense table re-associates Σ_j c_jk Σ_t c_t m_t as Σ_t m_t (Σ_j c_jk c_t): the
        // same jet to rounding, here at the shipped model's order 14 with random coefficients
        // (1e-12 of the largest entry: sums of ~10³ terms of order one at 1e-16 each).
        for order in [3, 14] {
            let basis = HarmonicBasis::new(order);
            let nb = basis.len();
            let mut x = 0.37f64;
            let coeffs = DMatrix::from_fn(nb, 9, |_, _| {
                x = (x * 9301.0 + 0.4927).fract();
                1e-3 * (2.0 * x - 1.0)
            });
            let (centre, scale) = (Vector3::new(1e-3, -2e-3, 0.5e-3), 0.0175);
            let m = HarmonicFieldModel::new(order, centre, scale, coeffs.clone()).expect("model");
            for p in [
                Vector3::new(3e-3, -4e-3, 5e-3),
                Vector3::new(-16e-3, 15e-3, 17e-3),
            ] {
                let jet = m.jet(&p);
                let mono = basis.monomials(&m.q(&p));
                let mut f = vec![0.0; 3 * nb];
                let mut h = vec![0.0; 6 * nb];
                basis.field_into(&mono, &mut f);
                basis.hessian_into(&mono, &mut h);
                let (mut worst, mut size) = (0.0f64, 0.0f64);
                for k in 0..9 {
                    for a in 0..3 {
                        let b: f64 = (0..nb).map(|j| f[3 * j + a] * coeffs[(j, k)]).sum();
                        worst = worst.max((jet.field[(a, k)] - b).abs());
                        size = size.max(b.abs());
                        for i in 0..3 {
                            let g: f64 = (0..nb)
                                .map(|j| h[6 * j + sym_index(a, i)] * coeffs[(j, k)])
                                .sum::<f64>()
                                / scale;
                            worst = worst.max((jet.gradient[i][(a, k)] - g).abs() * scale);
                            size = size.max(g.abs() * scale);
                        }
                    }
                }
                assert!(
                    worst <= 1e-12 * size,
                    "order {order} at {p:?}: {worst} of {size}"
                );
            }
            // Two points in one pass: the same jets to rounding (another summation order).
            let pts = [
                Vector3::new(3e-3, -4e-3, 5e-3),
                Vector3::new(-16e-3, 15e-3, 17e-3),
                Vector3::new(1e-3, 1e-3, -2e-3),
            ];
            for (two, p) in m.jets(&pts).iter().zip(&pts) {
                let one = m.jet(p);
                let size = one.field.amax().max(one.gradient[0].amax() * scale);
                assert!((&two.field - &one.field).amax() <= 1e-13 * size);
                for i in 0..3 {
                    let d = (&two.gradient[i] - &one.gradient[i]).amax() * scale;
                    assert!(d <= 1e-13 * size, "order {order} at {p:?}: {d} of {size}");
                }
            }
        }
    }

    #[test]
    fn file_form_round_trips_and_is_checked() {
        let m = model();
        let f = m.to_file();
        let back = HarmonicFieldModel::from_file(&f).expect("back");
        let p = Vector3::new(1e-3, 2e-3, 3e-3);
        assert_eq!(m.jet(&p), back.jet(&p));
        let mut bad = f.clone();
        bad.coefficients_t_per_a[1].pop();
        assert!(HarmonicFieldModel::from_file(&bad).is_err());
        let mut bad = f.clone();
        bad.coefficients_t_per_a[0][0] = f64::NAN;
        assert!(HarmonicFieldModel::from_file(&bad).is_err());
        let mut bad = f;
        bad.order = 4;
        assert!(HarmonicFieldModel::from_file(&bad).is_err());
    }
}
