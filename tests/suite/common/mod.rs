//! Helpers shared by the tests that run the `magservo` binary.

use std::path::Path;
use std::process::Command;

/// Run magservo with `args`: (success, stdout, stderr).
pub fn magservo(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_magservo"))
        .args(args)
        .output()
        .expect("run magservo");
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
    let out = Command::new(env!("CARGO_BIN_EXE_magservo"))
        .args(args)
        .output()
        .expect("run magservo");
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
