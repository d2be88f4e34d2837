//! Running statistics.

use nalgebra::Vector3;

/// Running mean and variance per axis (Welford).
#[derive(Debug, Clone, Default)]
pub struct AxisStats {
    n: u64,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

impl AxisStats {
    /// Add a sample.
    pub fn push(&mut self, v: Vector3<f64>) {
        self.n += 1;
        let d = v - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(v - self.mean));
    }
    /// Samples.
    pub fn count(&self) -> u64 {
        self.n
    }
    /// Mean per axis.
    pub fn mean(&self) -> Vector3<f64> {
        self.mean
    }
    /// Standard deviation per axis.
    pub fn std(&self) -> Vector3<f64> {
        if self.n < 2 {
            return Vector3::repeat(f64::NAN);
        }
        (self.m2 / (self.n - 1) as f64).map(f64::sqrt)
    }
}
