//! The disk cache of what is slow to build and the same every run: allocation tables
//! ([`magservo_actuation::TableStore`]; a least-squares table is seconds of Newton solves) and
//! the twin's z look-up table (a rendered z-stack, [`encode_zlut`]). The binary builds each
//! once per recipe and keeps the bytes in
//! `$MAGSERVO_CACHE_DIR`, else `$XDG_CACHE_HOME/magservo`, else `~/.cache/magservo`
//! (`MAGSERVO_CACHE_DIR=off` turns it off).
//!
//! An entry is named by the recipe's hash (force model, grid, fit) and by this build of the
//! program (version, and the executable's size and modification time: a rebuilt binary may
//! build tables differently, so it never reads another build's entries). Every entry is
//! decoded and checked against the recipe before use: a damaged, truncated or stale file is
//! rebuilt and replaced, never trusted. Writes go to a temporary file renamed into place, so
//! concurrent runs and a crash mid-write leave either the old entry or the whole new one. At
//! most [`MAX_ENTRIES`] entries are kept, the oldest removed first.

use std::path::{Path, PathBuf};

use magservo_actuation::table_codec::{checksum, fnv1a64};
use magservo_calibration::ZLutReport;
use magservo_vision::zlut::ZLut;

/// The most files kept in the cache directory (11 MB for the default 10° least-squares
/// table, 0.1 MB for a z look-up table).
pub const MAX_ENTRIES: usize = 8;

/// The table cache in a directory (see the module docs).
#[derive(Debug, Clone)]
pub struct DiskTableStore {
    dir: PathBuf,
    build: String,
}

impl DiskTableStore {
    /// A store in `dir` for this build of the program.
    pub fn new(dir: PathBuf) -> Self {
        let exe = std::env::current_exe().ok();
        Self {
            dir,
            build: build_id(exe.as_deref()),
        }
    }

    /// A store in `dir` for the build of the executable `exe` (a test process that shares its
    /// entries with the `magservo` binary of the same build).
    pub fn for_build_of(dir: PathBuf, exe: &Path) -> Self {
        Self {
            dir,
            build: build_id(Some(exe)),
        }
    }

    /// The store the environment asks for: `MAGSERVO_CACHE_DIR` (`off` or empty: none), else
    /// the user's cache directory; None when there is none.
    pub fn from_env() -> Option<Self> {
        let dir = match std::env::var_os("MAGSERVO_CACHE_DIR") {
            Some(d) if d.is_empty() || d == "off" => return None,
            Some(d) => PathBuf::from(d),
            None => match std::env::var_os("XDG_CACHE_HOME").filter(|d| !d.is_empty()) {
                Some(d) => PathBuf::from(d).join("magservo"),
                None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/magservo"),
            },
        };
        Some(Self::new(dir))
    }

    /// The file of `key`.
    pub fn path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}-{}.table", self.build))
    }

    fn write(&self, key: &str, bytes: &[u8]) -> std::io::Result<()> {
        std::fs::create_dir_all(&self.dir)?;
        let path = self.path(key);
        let tmp = self
            .dir
            .join(format!(".{key}-{}.{}.tmp", self.build, std::process::id()));
        std::fs::write(&tmp, bytes)?;
        std::fs::rename(&tmp, &path).inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })?;
        prune(&self.dir, &path);
        Ok(())
    }
}

/// Remove the oldest `.table` files beyond [`MAX_ENTRIES`] (never `keep`).
fn prune(dir: &Path, keep: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut files: Vec<(std::time::SystemTime, PathBuf)> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "table") && p != keep)
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
        .collect();
    files.sort();
    let excess = (files.len() + 1).saturating_sub(MAX_ENTRIES);
    for (_, p) in files.into_iter().take(excess) {
        let _ = std::fs::remove_file(p);
    }
}

/// A build of the program: its version and the executable `exe`'s size and modification
/// time.
fn build_id(exe: Option<&Path>) -> String {
    let mut id = env!("CARGO_PKG_VERSION").as_bytes().to_vec();
    if let Some(m) = exe.and_then(|e| std::fs::metadata(e).ok()) {
        id.extend_from_slice(&m.len().to_le_bytes());
        if let Some(t) = m
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        {
            id.extend_from_slice(&t.as_nanos().to_le_bytes());
        }
    }
    format!("{:08x}", fnv1a64(&id) as u32)
}

impl DiskTableStore {
    /// The bytes kept under `key`, if any.
    pub fn load(&self, key: &str) -> Option<Vec<u8>> {
        std::fs::read(self.path(key)).ok()
    }

    /// Keep `bytes` under `key` (best effort: a failure is said on stderr, and the `what` is
    /// built again next run).
    pub fn save(&self, key: &str, bytes: &[u8], what: &str) {
        if let Err(e) = self.write(key, bytes) {
            eprintln!(
                "magservo: could not cache the {what} in {}: {e} (it is rebuilt next run)",
                self.dir.display()
            );
        }
    }

    /// Say that the entry of `key` is unusable and rebuilt.
    pub fn say_rejected(&self, key: &str, why: &str) {
        eprintln!(
            "magservo: cached {} is unusable ({why}): rebuilding it",
            self.path(key).display()
        );
    }

    /// Say what is being built, once, and where it will be kept.
    pub fn say_building(&self, what: &str) {
        eprintln!(
            "magservo: building the {what} (once: cached in {})",
            self.dir.display()
        );
    }
}

impl magservo_actuation::TableStore for DiskTableStore {
    fn load(&self, key: &str) -> Option<Vec<u8>> {
        DiskTableStore::load(self, key)
    }

    fn store(&self, key: &str, bytes: &[u8]) {
        self.save(key, bytes, "allocation table");
    }

    fn rejected(&self, key: &str, why: &str) {
        self.say_rejected(key, why);
    }

    fn building(&self, key: &str) {
        self.say_building(&format!("allocation table {key}, a few seconds"));
    }
}

static INSTALLED: std::sync::OnceLock<DiskTableStore> = std::sync::OnceLock::new();

/// Install the environment's disk cache as the process's table store (the binary does this
/// at start-up; the library alone builds tables in memory).
pub fn install_from_env() {
    if let Some(s) = DiskTableStore::from_env() {
        install(s);
    }
}

/// Install `store` as the process's table store; false if one was installed before.
pub fn install(store: DiskTableStore) -> bool {
    INSTALLED.set(store.clone()).is_ok() && magservo_actuation::set_table_store(Box::new(store))
}

/// The installed disk cache, if the binary installed one.
pub fn installed() -> Option<&'static DiskTableStore> {
    INSTALLED.get()
}

const ZLUT_MAGIC: &[u8; 8] = b"MSZLUT01";

/// The cache key of a z look-up table built from `recipe` (the twin's image model, sensor,
/// frame size, z steps and table settings).
pub fn zlut_key(recipe: &str) -> String {
    format!("zlut-{:016x}", fnv1a64(recipe.as_bytes()))
}

/// A z look-up table and its calibration report as cache bytes: the recipe, every entry's z
/// and raw mean profile (from which [`ZLut::new`] rebuilds the table bit for bit), the
/// report, and a checksum.
pub fn encode_zlut(recipe: &str, lut: &ZLut, report: &ZLutReport) -> Vec<u8> {
    let mut w = ZLUT_MAGIC.to_vec();
    let put = |w: &mut Vec<u8>, v: u64| w.extend_from_slice(&v.to_le_bytes());
    put(&mut w, recipe.len() as u64);
    w.extend_from_slice(recipe.as_bytes());
    let z = lut.z_values_m();
    put(&mut w, z.len() as u64);
    put(&mut w, lut.n_bins() as u64);
    put(&mut w, lut.bin_px().to_bits());
    for (i, zi) in z.iter().enumerate() {
        put(&mut w, zi.to_bits());
        lut.raw_profile(i)
            .iter()
            .for_each(|v| put(&mut w, v.to_bits()));
    }
    put(&mut w, report.range_m.0.to_bits());
    put(&mut w, report.range_m.1.to_bits());
    put(&mut w, report.entries as u64);
    put(&mut w, report.step_consistency_nm.to_bits());
    let sum = checksum(&w);
    put(&mut w, sum);
    w
}

/// Decode [`encode_zlut`]'s bytes for exactly `recipe`. The table is rebuilt by [`ZLut::new`]
/// (which validates it) and must encode back to the very same bytes.
pub fn decode_zlut(bytes: &[u8], recipe: &str) -> Result<(ZLut, ZLutReport), String> {
    if bytes.len() < 24 + recipe.len() {
        return Err(format!("{} bytes: too short", bytes.len()));
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    if checksum(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
        return Err("checksum mismatch (damaged)".into());
    }
    if body[..8] != ZLUT_MAGIC[..] {
        return Err("not a magservo z look-up table entry (or another format version)".into());
    }
    let n_recipe = u64::from_le_bytes(body[8..16].try_into().expect("8 bytes"));
    if n_recipe != recipe.len() as u64 || body.get(16..16 + recipe.len()) != Some(recipe.as_bytes())
    {
        return Err("built for another twin or table setting (stale)".into());
    }
    let rest = &body[16 + recipe.len()..];
    let mut words = rest.chunks(8).map(|c| {
        c.try_into()
            .map(u64::from_le_bytes)
            .map_err(|_| "truncated".to_string())
    });
    let mut next = || words.next().unwrap_or(Err("truncated".into()));
    let n = next()? as usize;
    let nb = next()? as usize;
    let fit = rest.len() / 8;
    if n > magservo_vision::zlut::MAX_ENTRIES || nb > fit || n.saturating_mul(nb + 1) > fit {
        return Err(format!(
            "{n} entries of {nb} bins do not fit {} bytes",
            rest.len()
        ));
    }
    let bin_px = f64::from_bits(next()?);
    let mut z = Vec::with_capacity(n);
    let mut raw = Vec::with_capacity(n);
    for _ in 0..n {
        z.push(f64::from_bits(next()?));
        raw.push(
            (0..nb)
                .map(|_| next().map(f64::from_bits))
                .collect::<Result<Vec<_>, _>>()?,
        );
    }
    let report = ZLutReport {
        range_m: (f64::from_bits(next()?), f64::from_bits(next()?)),
        entries: next()? as usize,
        step_consistency_nm: f64::from_bits(next()?),
    };
    let lut = ZLut::new(z, raw, bin_px).map_err(|e| e.to_string())?;
    if encode_zlut(recipe, &lut, &report) != bytes {
        return Err("does not encode back to itself".into());
    }
    Ok((lut, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lut() -> (ZLut, ZLutReport) {
        let t = |k: f64| {
            (0..20)
                .map(|i| 3.0 + (i as f64 * k).cos())
                .collect::<Vec<f64>>()
        };
        let z: Vec<f64> = (0..9).map(|i| -3e-6 + i as f64 * 0.7e-7).collect();
        let lut =
            ZLut::new(z, (0..9).map(|i| t(0.1 + i as f64 * 0.05)).collect(), 0.5).expect("table");
        let report = ZLutReport {
            range_m: lut.range_m(),
            entries: 9,
            step_consistency_nm: f64::NAN,
        };
        (lut, report)
    }

    #[test]
    fn a_z_table_comes_back_exactly_and_damage_or_another_recipe_is_refused() {
        let (lut, report) = lut();
        let bytes = encode_zlut("recipe A", &lut, &report);
        let (back, rep) = decode_zlut(&bytes, "recipe A").expect("decodes");
        assert_eq!(back, lut, "every field, bit for bit");
        assert_eq!(rep.range_m, report.range_m);
        assert!(rep.step_consistency_nm.is_nan());
        assert!(decode_zlut(&bytes, "recipe B")
            .unwrap_err()
            .contains("stale"));
        for cut in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            assert!(
                decode_zlut(&bytes[..cut], "recipe A").is_err(),
                "cut at {cut}"
            );
        }
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 2] ^= 0x40;
        assert!(decode_zlut(&flipped, "recipe A")
            .unwrap_err()
            .contains("checksum"));
        // A consistent checksum over a table ZLut::new refuses (z no longer increasing).
        let mut body = bytes[..bytes.len() - 8].to_vec();
        let z0 = 16 + "recipe A".len() + 24;
        body[z0..z0 + 8].copy_from_slice(&1.0f64.to_bits().to_le_bytes());
        let sum = checksum(&body);
        body.extend_from_slice(&sum.to_le_bytes());
        assert!(decode_zlut(&body, "recipe A").is_err());
    }
}
