//! Helpers shared by the tests that run the `magservo` binary.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The suite's table cache, `target/tmp/table-cache`, installed in this process and given to
/// every `magservo` it starts, with the binary's build id: a table (allocation, the twin's z
/// look-up table) is built once per build, whether a test needs it in-process or through the
/// binary, and the tests never touch the user's cache.
pub fn cache_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("table-cache");
        let exe = Path::new(env!("CARGO_BIN_EXE_magservo"));
        let store = magservo::table_cache::DiskTableStore::for_build_of(dir.clone(), exe);
        magservo::table_cache::install(store);
        dir
    })
}

/// Install the suite's table cache ([`cache_dir`]) before a test runs the pipeline in-process.
pub fn init() {
    cache_dir();
}

/// `magservo` as a command, with the suite's table cache.
pub fn command() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_magservo"));
    c.env("MAGSERVO_CACHE_DIR", cache_dir());
    c
}

/// Run magservo with `args`: (success, stdout, stderr).
pub fn magservo(args: &[&str]) -> (bool, String, String) {
    let out = command().args(args).output().expect("run magservo");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Run magservo, require success, and return its standard output.
pub fn magservo_ok(args: &[&str]) -> String {
    let (ok, out, err) = magservo(args);
    assert!(ok, "magservo {args:?} failed:\n{out}{err}");
    out
}

/// A temporary path as a UTF-8 argument.
pub fn p(path: &Path) -> &str {
    path.to_str().expect("UTF-8 temp path")
}

/// Run magservo with `args`: (exit status, stdout, stderr). The statuses are 0 (done),
/// 1 (bad input or usage) and 2 (a fault stopped the coils).
pub fn magservo_status(args: &[&str]) -> (i32, String, String) {
    let out = command().args(args).output().expect("run magservo");
    (
        out.status.code().expect("exited, not killed by a signal"),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Run magservo and require exit status 1 (bad input); return stderr.
pub fn magservo_bad_input(args: &[&str]) -> String {
    let (code, out, err) = magservo_status(args);
    assert_eq!(
        code, 1,
        "magservo {args:?}: want bad input (1), got {code}:\n{out}{err}"
    );
    assert!(
        !err.contains("panicked"),
        "magservo {args:?} panicked:\n{err}"
    );
    err
}
