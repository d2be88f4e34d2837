//! Evaluation of allocators against the forward model: the percent error of 001:Fig.6 and the
//! force production volume of 001:Fig.7.

use nalgebra::Vector3;

use crate::force_model::QuadraticForceModel;
use crate::{ActuationError, Allocator};

/// `n` nearly uniform unit directions (Fibonacci sphere), deterministic.
pub fn fibonacci_directions(n: usize) -> Vec<Vector3<f64>> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|k| {
            let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
            let s = (1.0 - z * z).sqrt();
            let a = golden * k as f64;
            Vector3::new(s * a.cos(), s * a.sin(), z)
        })
        .collect()
}

/// 001 III.C's percent error `|F_real − F_d| / |F_d| × 100` of `alloc` for force `force_a` (N)
/// at `pos_a` (m), `F_real` from the forward model.
pub fn percent_error(
    model: &QuadraticForceModel,
    alloc: &dyn Allocator,
    force_a: &Vector3<f64>,
    pos_a: &Vector3<f64>,
) -> Result<f64, ActuationError> {
    let u = alloc.allocate(force_a, pos_a)?;
    Ok((model.force_a(pos_a, &u) - force_a).norm() / force_a.norm() * 100.0)
}

/// One distance bin of the error sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    /// Bin edges of the distance from the centre R = |p|, µm.
    pub r_um: (f64, f64),
    /// Positions × directions in the bin.
    pub samples: usize,
    /// Max percent error of each method, in the order given.
    pub max_error_percent: Vec<f64>,
}

/// 001:Fig.6(b): for every position of a `points_per_axis`³ grid filling
/// `[−half_range_m, half_range_m]³` and `n_directions` force directions of magnitude
/// `force_n`, the percent error of each allocator; max per bin of R of width `bin_m`.
pub fn error_sweep(
    model: &QuadraticForceModel,
    methods: &[&dyn Allocator],
    half_range_m: f64,
    points_per_axis: usize,
    n_directions: usize,
    force_n: f64,
    bin_m: f64,
) -> Result<Vec<SweepRow>, ActuationError> {
    let dirs = fibonacci_directions(n_directions);
    let n_bins = ((3f64.sqrt() * half_range_m) / bin_m).floor() as usize + 1;
    let mut rows: Vec<SweepRow> = (0..n_bins)
        .map(|b| SweepRow {
            r_um: (b as f64 * bin_m * 1e6, (b + 1) as f64 * bin_m * 1e6),
            samples: 0,
            max_error_percent: vec![0.0; methods.len()],
        })
        .collect();
    let step = if points_per_axis > 1 {
        2.0 * half_range_m / (points_per_axis - 1) as f64
    } else {
        0.0
    };
    for i in 0..points_per_axis {
        for j in 0..points_per_axis {
            for k in 0..points_per_axis {
                let p = Vector3::new(i as f64, j as f64, k as f64) * step
                    - Vector3::from_element(half_range_m);
                let p = if points_per_axis > 1 {
                    p
                } else {
                    Vector3::zeros()
                };
                let bin = ((p.norm() / bin_m).floor() as usize).min(n_bins - 1);
                for d in &dirs {
                    let f = d * force_n;
                    rows[bin].samples += 1;
                    for (m, a) in methods.iter().enumerate() {
                        let e = percent_error(model, *a, &f, &p)?;
                        let slot = &mut rows[bin].max_error_percent[m];
                        *slot = slot.max(e);
                    }
                }
            }
        }
    }
    rows.retain(|r| r.samples > 0);
    Ok(rows)
}

/// The force production volume at one position (001:Fig.7).
#[derive(Debug, Clone, PartialEq)]
pub struct ForceVolume {
    /// Volume of the set of producible forces, pN³.
    pub volume_pn3: f64,
    /// Smallest, mean and largest producible magnitude over the directions, pN.
    pub min_pn: f64,
    /// Mean producible magnitude, pN.
    pub mean_pn: f64,
    /// Largest producible magnitude, pN.
    pub max_pn: f64,
}

/// The largest force magnitude along each of `n_directions` directions that `alloc` produces
/// at `pos_a` with every input within `limit` (A or V), by bisection on the magnitude (which
/// also covers allocators that are not homogeneous, such as the constant-constraint one); the
/// volume is `Σ (4π/n) f_max³/3`.
pub fn force_volume(
    alloc: &dyn Allocator,
    pos_a: &Vector3<f64>,
    limit: f64,
    n_directions: usize,
    f_search_n: f64,
) -> Result<ForceVolume, ActuationError> {
    let dirs = fibonacci_directions(n_directions);
    let mut fmax = Vec::with_capacity(dirs.len());
    for d in &dirs {
        let ok = |f: f64| -> Result<bool, ActuationError> {
            Ok(alloc.allocate(&(d * f), pos_a)?.amax() <= limit)
        };
        let (mut lo, mut hi) = (0.0, f_search_n);
        if ok(hi)? {
            fmax.push(hi);
            continue;
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if ok(mid)? {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        fmax.push(lo);
    }
    let pn: Vec<f64> = fmax.iter().map(|f| f * 1e12).collect();
    let n = pn.len() as f64;
    Ok(ForceVolume {
        volume_pn3: pn.iter().map(|f| f.powi(3) / 3.0).sum::<f64>() * 4.0 * std::f64::consts::PI
            / n,
        min_pn: pn.iter().cloned().fold(f64::INFINITY, f64::min),
        mean_pn: pn.iter().sum::<f64>() / n,
        max_pn: pn.iter().cloned().fold(0.0, f64::max),
    })
}
