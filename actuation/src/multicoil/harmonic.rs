//! A basis of magnetic fields that are exactly divergence- and curl-free: the gradients of the
//! real regular solid harmonics S_lm(q) (002 III.C asks for a polynomial field with zero
//! divergence and curl; this basis has both by construction instead of by penalty).
//!
//! S_lm is a homogeneous harmonic polynomial of degree l (∇²S_lm = 0), built exactly in
//! monomial form by the recurrences of Helgaker, Jørgensen & Olsen, *Molecular
//! Electronic-Structure Theory* (2000), eqs. (6.4.70)–(6.4.73):
//!
//! * S₀₀ = 1,
//! * S_{l+1,l+1} = √(2^{δ_l0}(2l+1)/(2l+2)) (x S_ll − (1−δ_l0) y S_{l,−l}),
//! * S_{l+1,−l−1} = √(2^{δ_l0}(2l+1)/(2l+2)) (y S_ll + (1−δ_l0) x S_{l,−l}),
//! * S_{l+1,m} = ((2l+1) z S_lm − √((l+m)(l−m)) r² S_{l−1,m}) / √((l+m+1)(l−m+1)).
//!
//! A field of polynomial order n (degree n in q) is Σ c_lm ∇S_lm over l = 1..=n+1: (n+2)² − 1
//! terms per coil (48 for 002's order 5, against 168 for an unconstrained vector polynomial).
//! B = ∇Φ is curl-free, and ∇·B = ∇²Φ = 0. The gradient of the field is the Hessian of S_lm,
//! symmetric and traceless.
//!
//! Coordinates are dimensionless, q = (p − centre)/scale, so that the basis is well scaled over
//! the calibration cube (scale = its half side).

use std::collections::BTreeMap;

type Exps = [u8; 3];
type Poly = BTreeMap<Exps, f64>;

fn add_scaled(acc: &mut Poly, p: &Poly, s: f64) {
    for (e, c) in p {
        *acc.entry(*e).or_insert(0.0) += s * c;
    }
}

/// p · x_i
fn mul_var(p: &Poly, i: usize) -> Poly {
    p.iter()
        .map(|(e, c)| {
            let mut e = *e;
            e[i] += 1;
            (e, *c)
        })
        .collect()
}

/// ∂p/∂x_i
fn diff(p: &Poly, i: usize) -> Poly {
    let mut out = Poly::new();
    for (e, c) in p {
        if e[i] > 0 {
            let mut d = *e;
            d[i] -= 1;
            *out.entry(d).or_insert(0.0) += c * e[i] as f64;
        }
    }
    out
}

/// The real regular solid harmonics S_lm, l = 0..=l_max, m = −l..=l, as polynomials; index
/// `l² + l + m`.
fn solid_harmonics(l_max: usize) -> Vec<Poly> {
    let idx = |l: usize, m: i64| (l * l) as i64 + l as i64 + m;
    let mut s: Vec<Poly> = vec![Poly::new(); (l_max + 1) * (l_max + 1)];
    s[0].insert([0, 0, 0], 1.0);
    for l in 0..l_max {
        let lf = l as f64;
        let d0 = if l == 0 { 1.0 } else { 0.0 };
        let f = ((1.0 + d0) * (2.0 * lf + 1.0) / (2.0 * lf + 2.0)).sqrt();
        let sll = s[idx(l, l as i64) as usize].clone();
        let sl_l = s[idx(l, -(l as i64)) as usize].clone();
        let mut top = Poly::new();
        add_scaled(&mut top, &mul_var(&sll, 0), f);
        let mut bottom = Poly::new();
        add_scaled(&mut bottom, &mul_var(&sll, 1), f);
        if l > 0 {
            add_scaled(&mut top, &mul_var(&sl_l, 1), -f);
            add_scaled(&mut bottom, &mul_var(&sl_l, 0), f);
        }
        s[idx(l + 1, l as i64 + 1) as usize] = top;
        s[idx(l + 1, -(l as i64) - 1) as usize] = bottom;
        for m in -(l as i64)..=(l as i64) {
            let mf = m as f64;
            let mut p = Poly::new();
            add_scaled(&mut p, &mul_var(&s[idx(l, m) as usize], 2), 2.0 * lf + 1.0);
            if (m.unsigned_abs() as usize) < l {
                let prev = &s[idx(l - 1, m) as usize];
                let r2: Poly = [0, 1, 2]
                    .iter()
                    .flat_map(|&i| mul_var(&mul_var(prev, i), i))
                    .fold(Poly::new(), |mut acc, (e, c)| {
                        *acc.entry(e).or_insert(0.0) += c;
                        acc
                    });
                add_scaled(&mut p, &r2, -((lf + mf) * (lf - mf)).sqrt());
            }
            let norm = ((lf + mf + 1.0) * (lf - mf + 1.0)).sqrt();
            p.values_mut().for_each(|c| *c /= norm);
            s[idx(l + 1, m) as usize] = p;
        }
    }
    s
}

/// Sparse polynomial: (monomial index, coefficient).
type Terms = Vec<(usize, f64)>;

/// The field basis of one polynomial order: for each basis function ∇S_lm its three field
/// components and the six distinct second derivatives, as sparse monomial sums.
#[derive(Debug, Clone)]
pub struct HarmonicBasis {
    order: usize,
    /// Monomial exponents, degree ≤ order.
    monomials: Vec<Exps>,
    /// Per basis function: ∂S/∂q_a, a = x, y, z.
    field: Vec<[Terms; 3]>,
    /// Per basis function: ∂²S/∂q_a∂q_b for (a,b) = xx, xy, xz, yy, yz, zz.
    hessian: Vec<[Terms; 6]>,
    /// (l, m) of each basis function.
    lm: Vec<(usize, i64)>,
    /// Per monomial after the first (1): a lower-degree monomial and the coordinate that
    /// multiplies it.
    parents: Vec<(u32, u8)>,
}

/// Entries per coil and monomial in [`HarmonicBasis::jet_table`]: three field components and
/// the six distinct second derivatives.
pub const JET_WIDTH: usize = 9;

/// Index of (a, b) in the packed symmetric 3×3 layout xx, xy, xz, yy, yz, zz.
pub const fn sym_index(a: usize, b: usize) -> usize {
    let (a, b) = if a <= b { (a, b) } else { (b, a) };
    match (a, b) {
        (0, 0) => 0,
        (0, 1) => 1,
        (0, 2) => 2,
        (1, 1) => 3,
        (1, 2) => 4,
        _ => 5,
    }
}

impl HarmonicBasis {
    /// The basis of fields of polynomial order `order` (degree of B in q): ∇S_lm for
    /// l = 1..=order+1.
    pub fn new(order: usize) -> Self {
        let s = solid_harmonics(order + 1);
        let mut monomials = Vec::new();
        for deg in 0..=order {
            for a in (0..=deg).rev() {
                for b in (0..=deg - a).rev() {
                    monomials.push([a as u8, b as u8, (deg - a - b) as u8]);
                }
            }
        }
        let index: BTreeMap<Exps, usize> =
            monomials.iter().enumerate().map(|(i, e)| (*e, i)).collect();
        let to_terms = |p: &Poly| -> Terms {
            p.iter()
                .filter(|(_, c)| **c != 0.0)
                .map(|(e, c)| (index[e], *c))
                .collect()
        };
        let parents = monomials[1..]
            .iter()
            .map(|e| {
                let var = e.iter().position(|&d| d > 0).unwrap_or(0);
                let mut lower = *e;
                lower[var] -= 1;
                (index[&lower] as u32, var as u8)
            })
            .collect();
        let mut field = Vec::new();
        let mut hessian = Vec::new();
        let mut lm = Vec::new();
        for l in 1..=order + 1 {
            for m in -(l as i64)..=(l as i64) {
                let p = &s[l * l + (l as i64 + m) as usize];
                let d: [Poly; 3] = [diff(p, 0), diff(p, 1), diff(p, 2)];
                field.push([to_terms(&d[0]), to_terms(&d[1]), to_terms(&d[2])]);
                hessian.push([
                    to_terms(&diff(&d[0], 0)),
                    to_terms(&diff(&d[0], 1)),
                    to_terms(&diff(&d[0], 2)),
                    to_terms(&diff(&d[1], 1)),
                    to_terms(&diff(&d[1], 2)),
                    to_terms(&diff(&d[2], 2)),
                ]);
                lm.push((l, m));
            }
        }
        Self {
            order,
            monomials,
            field,
            hessian,
            lm,
            parents,
        }
    }

    /// Polynomial order of the field.
    pub fn order(&self) -> usize {
        self.order
    }

    /// Number of basis functions, (order+2)² − 1.
    pub fn len(&self) -> usize {
        self.field.len()
    }

    /// Number of basis functions of `order` without building the basis.
    pub const fn len_for(order: usize) -> usize {
        (order + 2) * (order + 2) - 1
    }

    /// Never empty (order 0 has the three uniform fields).
    pub fn is_empty(&self) -> bool {
        self.field.is_empty()
    }

    /// (l, m) of basis function `j` (its field has degree l − 1).
    pub fn lm(&self, j: usize) -> (usize, i64) {
        self.lm[j]
    }

    /// Values of every monomial at `q`.
    pub fn monomials(&self, q: &[f64; 3]) -> Vec<f64> {
        let mut pw: Vec<[f64; 3]> = vec![[1.0; 3]; self.order + 1];
        for d in 1..=self.order {
            for i in 0..3 {
                pw[d][i] = pw[d - 1][i] * q[i];
            }
        }
        self.monomials
            .iter()
            .map(|e| pw[e[0] as usize][0] * pw[e[1] as usize][1] * pw[e[2] as usize][2])
            .collect()
    }

    /// Number of monomials of degree ≤ order, C(order + 3, 3).
    pub fn n_monomials(&self) -> usize {
        self.monomials.len()
    }

    /// Number of monomials of degree ≤ `degree`, C(degree + 3, 3); they come first, in the
    /// same order, in every basis of higher order.
    pub const fn n_monomials_for(degree: usize) -> usize {
        (degree + 1) * (degree + 2) * (degree + 3) / 6
    }

    /// The values of every monomial at `q` into `out` (length [`Self::n_monomials`]), each as
    /// a lower-degree one times one coordinate: one multiplication per monomial.
    pub fn monomials_into(&self, q: &[f64; 3], out: &mut [f64]) {
        out[0] = 1.0;
        for (i, (parent, var)) in self.parents.iter().enumerate() {
            out[i + 1] = out[*parent as usize] * q[*var as usize];
        }
    }

    /// The fields Σ_j c_jk ∇S_j of `coils` coefficient columns (`coeffs(j, k)`) as one dense
    /// table over the monomials, for evaluating all coils' fields and field gradients at once:
    /// `table[(i·coils + k)·9 + e]` is the coefficient of monomial i in ∂Φ_k/∂q_e (e < 3) and
    /// in `hess_scale`·∂²Φ_k/∂q_a∂q_b (e = 3 + [`sym_index`](a, b)), Φ_k = Σ_j c_jk S_j.
    /// A jet is then Σ_i monomial_i · row_i: one pass over the table, no sparse sums.
    pub fn jet_table(
        &self,
        coils: usize,
        coeffs: impl Fn(usize, usize) -> f64,
        hess_scale: f64,
    ) -> Vec<f64> {
        let mut table = vec![0.0; self.n_monomials() * coils * JET_WIDTH];
        for k in 0..coils {
            for j in 0..self.len() {
                let c = coeffs(j, k);
                if c == 0.0 {
                    continue;
                }
                let comps = self.field[j].iter().chain(&self.hessian[j]).enumerate();
                for (e, terms) in comps {
                    let s = if e < 3 { c } else { c * hess_scale };
                    for (i, t) in terms {
                        table[(i * coils + k) * JET_WIDTH + e] += s * t;
                    }
                }
            }
        }
        table
    }

    /// The basis fields at monomial values `mono`: row a of column j is ∂S_j/∂q_a; written to
    /// `out` (3 × len, column-major: out[3 j + a]).
    pub fn field_into(&self, mono: &[f64], out: &mut [f64]) {
        for (j, comps) in self.field.iter().enumerate() {
            for (a, t) in comps.iter().enumerate() {
                out[3 * j + a] = t.iter().map(|(i, c)| c * mono[*i]).sum();
            }
        }
    }

    /// The basis fields' second derivatives at `mono`: out[6 j + s] for the packed symmetric
    /// index s = [`sym_index`](a, b), ∂²S_j/∂q_a∂q_b.
    pub fn hessian_into(&self, mono: &[f64], out: &mut [f64]) {
        for (j, comps) in self.hessian.iter().enumerate() {
            for (s, t) in comps.iter().enumerate() {
                out[6 * j + s] = t.iter().map(|(i, c)| c * mono[*i]).sum();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn laplacian(p: &Poly) -> Poly {
        let mut out = Poly::new();
        for i in 0..3 {
            add_scaled(&mut out, &diff(&diff(p, i), i), 1.0);
        }
        out
    }

    #[test]
    fn solid_harmonics_are_exactly_harmonic() {
        let s = solid_harmonics(10);
        for (j, p) in s.iter().enumerate() {
            assert!(!p.is_empty(), "S_{j} is empty");
            let scale: f64 = p.values().map(|c| c.abs()).fold(0.0, f64::max);
            let lap = laplacian(p);
            let worst = lap.values().map(|c| c.abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-13 * scale, "S index {j}: ∇² = {worst}");
        }
    }

    #[test]
    fn solid_harmonics_are_independent() {
        // Distinct S_lm of one degree are orthogonal on the sphere: check linear independence
        // of the basis fields by the rank of their values at random points.
        let b = HarmonicBasis::new(5);
        let n = b.len();
        assert_eq!(n, 48);
        for o in 0..=9 {
            let b = HarmonicBasis::new(o);
            assert_eq!(b.len(), HarmonicBasis::len_for(o));
            assert_eq!(b.n_monomials(), HarmonicBasis::n_monomials_for(o));
            let q = [0.3, -0.7, 0.45];
            let (mut fast, slow) = (vec![0.0; b.n_monomials()], b.monomials(&q));
            b.monomials_into(&q, &mut fast);
            for (f, s) in fast.iter().zip(&slow) {
                assert!((f - s).abs() <= 1e-15 * s.abs(), "order {o}: {f} vs {s}");
            }
        }
        let mut rows = Vec::new();
        let mut x = 0.123f64;
        for _ in 0..40 {
            let mut q = [0.0; 3];
            for v in &mut q {
                x = (x * 9301.0 + 0.4927).fract();
                *v = 2.0 * x - 1.0;
            }
            let mono = b.monomials(&q);
            let mut f = vec![0.0; 3 * n];
            b.field_into(&mono, &mut f);
            for a in 0..3 {
                rows.push((0..n).map(|j| f[3 * j + a]).collect::<Vec<_>>());
            }
        }
        let m = nalgebra::DMatrix::from_fn(rows.len(), n, |r, c| rows[r][c]);
        let sv = m.singular_values();
        let (max, min) = (sv.max(), sv.min());
        assert!(min > 1e-6 * max, "rank-deficient: {min} / {max}");
    }

    #[test]
    fn basis_field_is_curl_and_divergence_free_where_evaluated() {
        let b = HarmonicBasis::new(7);
        let q = [0.3, -0.7, 0.45];
        let mono = b.monomials(&q);
        let mut h = vec![0.0; 6 * b.len()];
        b.hessian_into(&mono, &mut h);
        // Trace of each Hessian (∇·B); curl is zero because the packed Hessian is symmetric
        // by construction, and the finite-difference test below checks it is the derivative.
        for j in 0..b.len() {
            let tr = h[6 * j] + h[6 * j + 3] + h[6 * j + 5];
            let scale = (0..6).map(|s| h[6 * j + s].abs()).fold(1e-300, f64::max);
            assert!(tr.abs() < 1e-12 * scale, "basis {j}: div {tr}");
        }
        // The Hessian is the derivative of the field.
        let step = 1e-6;
        let mut f_plus = vec![0.0; 3 * b.len()];
        let mut f_minus = vec![0.0; 3 * b.len()];
        for i in 0..3 {
            let mut qp = q;
            let mut qm = q;
            qp[i] += step;
            qm[i] -= step;
            b.field_into(&b.monomials(&qp), &mut f_plus);
            b.field_into(&b.monomials(&qm), &mut f_minus);
            for j in 0..b.len() {
                for a in 0..3 {
                    let fd = (f_plus[3 * j + a] - f_minus[3 * j + a]) / (2.0 * step);
                    let an = h[6 * j + sym_index(a, i)];
                    assert!((fd - an).abs() < 1e-6 * (1.0 + an.abs()), "{j} {a} {i}");
                }
            }
        }
    }
}
