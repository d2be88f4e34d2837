//! The disk cache of allocation tables ([`magservo_actuation::TableStore`]): a least-squares
//! table takes seconds of Newton solves to build, so the binary builds it once per recipe and
//! keeps the bytes ([`magservo_actuation::table_codec`]) in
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

use magservo_actuation::table_codec::fnv1a64;

/// The most table files kept in the cache directory (11 MB for the default 10° least-squares table).
pub const MAX_ENTRIES: usize = 6;

/// The table cache in a directory (see the module docs).
#[derive(Debug, Clone)]
pub struct DiskTableStore {
    dir: PathBuf,
    build: String,
}

impl DiskTableStore {
    /// A store in `dir` for this build of the program.
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            build: build_id(),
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

/// This build of the program: its version and its executable's size and modification time.
fn build_id() -> String {
    let mut id = env!("CARGO_PKG_VERSION").as_bytes().to_vec();
    if let Some(m) = std::env::current_exe()
        .ok()
        .and_then(|e| std::fs::metadata(e).ok())
    {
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

impl magservo_actuation::TableStore for DiskTableStore {
    fn load(&self, key: &str) -> Option<Vec<u8>> {
        std::fs::read(self.path(key)).ok()
    }

    fn store(&self, key: &str, bytes: &[u8]) {
        if let Err(e) = self.write(key, bytes) {
            eprintln!(
                "magservo: could not cache the allocation table in {}: {e} (it is rebuilt next run)",
                self.dir.display()
            );
        }
    }

    fn rejected(&self, key: &str, why: &str) {
        eprintln!(
            "magservo: cached table {} is unusable ({why}): rebuilding it",
            self.path(key).display()
        );
    }

    fn building(&self, key: &str) {
        eprintln!(
            "magservo: building the allocation table {key} (a few seconds, once: cached in {})",
            self.dir.display()
        );
    }
}

/// Install the environment's disk cache as the process's table store (the binary does this
/// at start-up; the library alone builds tables in memory).
pub fn install_from_env() {
    if let Some(s) = DiskTableStore::from_env() {
        magservo_actuation::set_table_store(Box::new(s));
    }
}
