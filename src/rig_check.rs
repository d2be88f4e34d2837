//! Range checks of rig-file values, shared by every rig kind: each error names the key, its
//! value and the range it must be in.

use anyhow::{bail, Result};

/// `ok`, or an error naming `key`, its `value` and `why` it is wrong.
pub fn check(ok: bool, key: &str, value: impl std::fmt::Display, why: &str) -> Result<()> {
    if !ok {
        bail!("{key} = {value}: {why}");
    }
    Ok(())
}

/// `key`'s value must be a finite number in `lo..=hi`.
pub fn range(key: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    use crate::args::num;
    check(
        v.is_finite() && (lo..=hi).contains(&v),
        key,
        num(v),
        &format!("must be a finite number from {} to {}", num(lo), num(hi)),
    )
}

/// Every component of `key` must be a finite number in `lo..=hi`.
pub fn ranges(key: &str, v: &[f64], lo: f64, hi: f64) -> Result<()> {
    for (i, &c) in v.iter().enumerate() {
        range(&format!("{key}[{i}]"), c, lo, hi)?;
    }
    Ok(())
}

/// An integer `key` must be in `lo..=hi`.
pub fn count(key: &str, v: usize, lo: usize, hi: usize) -> Result<()> {
    check(
        (lo..=hi).contains(&v),
        key,
        v,
        &format!("must be {lo} to {hi}"),
    )
}

/// `key`'s value must be a finite number > 0.
pub fn pos(key: &str, v: f64) -> Result<()> {
    check(
        v.is_finite() && v > 0.0,
        key,
        v,
        "must be a finite number > 0",
    )
}

/// `key`'s value must be a finite number >= 0.
pub fn nonneg(key: &str, v: f64) -> Result<()> {
    check(
        v.is_finite() && v >= 0.0,
        key,
        v,
        "must be a finite number >= 0",
    )
}
