//! Helpers shared by the tests that run the `magservo` binary.
#![allow(dead_code)] // each test crate uses a subset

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
