//! Option parsers shared by several subcommands.

/// Parse `x,y,z` (three finite numbers).
pub fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("expected three finite numbers x,y,z, got {s:?}")),
    }
}

/// A number for a message: plain when moderate, in exponent form when very large or small
/// (1e300 is not printed as 301 digits).
pub fn num(v: f64) -> String {
    if v != 0.0 && v.is_finite() && !(1e-4..1e7).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Check that option `what` is a finite number in `lo..=hi`; the error names the option and
/// the range.
pub fn check_range(what: &str, v: f64, lo: f64, hi: f64) -> anyhow::Result<()> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        anyhow::bail!(
            "{what} {}: must be a finite number from {} to {}",
            num(v),
            num(lo),
            num(hi)
        )
    }
}

/// Check that integer option `what` is in `lo..=hi`.
pub fn check_count(what: &str, v: u64, lo: u64, hi: u64) -> anyhow::Result<()> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        anyhow::bail!("{what} {v}: must be {lo} to {hi}")
    }
}

/// Parse `WxH` (two positive integers), px.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|e| format!("{v:?}: {e}"));
    let (w, h) = (p(w)?, p(h)?);
    if w < 16 || h < 16 {
        return Err(format!("{w}x{h}: frames must be at least 16x16"));
    }
    Ok((w, h))
}

/// `--rig FILE`, shared by every command that runs or reads a rig (flattened into its `Args`).
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct RigOption {
    /// Rig file (TOML): `rig = "hexapole"` (the default kind) or `rig = "multicoil"`. Default:
    /// the command's built-in rig, identical to rigs/hexapole.toml (or rigs/batmag.toml for
    /// the multi-coil commands).
    #[arg(long = "rig", id = "rig", value_name = "FILE")]
    pub file: Option<std::path::PathBuf>,
}

/// `--seed N`, shared by every command with random streams (flattened into its `Args`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct SeedOption {
    /// Seed of the command's random streams (sensor noise, positions, poses): a lock-step run
    /// with the same seed repeats itself bit for bit.
    #[arg(long = "seed", id = "seed", value_name = "N", default_value_t = 1)]
    pub value: u64,
}

impl Default for SeedOption {
    fn default() -> Self {
        Self { value: 1 }
    }
}
