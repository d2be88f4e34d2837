//! The binary's disk cache of allocation tables (`src/table_cache.rs`): built once and
//! said so, read back bit for bit, a damaged entry rebuilt, never trusted.

use std::path::Path;
use std::process::Command;

/// `magservo allocate` with the cache in `cache`: (stdout, stderr).
fn allocate(cache: &str, rig: &Path) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_magservo"))
        .env("MAGSERVO_CACHE_DIR", cache)
        .args(["allocate", "--rig"])
        .arg(rig)
        .args(["--pos-um", "15,-10,5", "--force-pn", "1,2,3", "--json"])
        .output()
        .expect("run magservo");
    assert!(out.status.success(), "{out:?}");
    let mut json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    // The solve time is the only field that may differ between runs.
    json.as_object_mut().expect("object").remove("elapsed_us");
    (
        json.to_string(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn tables(dir: &Path) -> Vec<std::path::PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "table"))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_table_is_built_once_read_back_exactly_and_rebuilt_when_damaged() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A 30° direction grid builds in well under a second; the cache does not care.
    let rig_text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/hexapole.toml"))
            .expect("shipped rig")
            .replace("direction_step_deg = 10.0", "direction_step_deg = 30.0");
    assert!(rig_text.contains("direction_step_deg = 30.0"));
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, rig_text).expect("write rig");
    let cache = dir.path().join("cache");
    let c = cache.to_str().expect("UTF-8");

    let (built, err) = allocate(c, &rig);
    assert!(err.contains("building the allocation table"), "{err}");
    let files = tables(&cache);
    assert_eq!(files.len(), 1, "{files:?}");

    let (cached, err) = allocate(c, &rig);
    assert_eq!(err, "", "a cached table is used silently");
    assert_eq!(
        cached, built,
        "the cached table gives the very same currents"
    );

    // Damage: truncated, then one byte flipped. Each is refused with the file named, rebuilt,
    // and the answer stays the same.
    let bytes = std::fs::read(&files[0]).expect("read entry");
    std::fs::write(&files[0], &bytes[..bytes.len() / 2]).expect("truncate");
    let (again, err) = allocate(c, &rig);
    assert!(
        err.contains("unusable") && err.contains(files[0].to_str().expect("UTF-8")),
        "{err}"
    );
    assert_eq!(again, built);
    assert_eq!(std::fs::read(&files[0]).expect("rewritten"), bytes);
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 2] ^= 0x10;
    std::fs::write(&files[0], &flipped).expect("flip");
    let (again, err) = allocate(c, &rig);
    assert!(err.contains("checksum"), "{err}");
    assert_eq!(again, built);

    // Another recipe is another entry.
    let rig45 = dir.path().join("rig45.toml");
    let text = std::fs::read_to_string(&rig).expect("rig");
    std::fs::write(
        &rig45,
        text.replace("direction_step_deg = 30.0", "direction_step_deg = 45.0"),
    )
    .expect("write rig");
    let (_, err) = allocate(c, &rig45);
    assert!(err.contains("building"), "{err}");
    assert_eq!(tables(&cache).len(), 2);

    // Off: nothing said, nothing written (not even a folder named "off" where it runs).
    let (plain, err) = allocate("off", &rig);
    assert_eq!(plain, built);
    assert_eq!(err, "");
    assert!(!Path::new("off").exists());
}

/// `magservo servo` with the cache in `cache`: (JSON summary, stderr).
fn servo(cache: &Path, rig: &Path) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_magservo"))
        .env("MAGSERVO_CACHE_DIR", cache)
        .args(["servo", "--seconds", "0.02", "--json", "--rig"])
        .arg(rig)
        .output()
        .expect("run magservo");
    assert!(out.status.success(), "{out:?}");
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_twins_z_table_is_rendered_once_and_tracks_the_same_from_the_cache() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A coarse table (19 entries, one frame each) and the exact allocator: quick to build.
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/hexapole.toml"))
        .expect("shipped rig");
    let mut cheap = text.clone();
    for (from, to) in [
        ("lut_z_step_um = 0.1", "lut_z_step_um = 0.5"),
        ("lut_frames_per_step = 4", "lut_frames_per_step = 1"),
        ("method = \"ls-newton\"", "method = \"exact\""),
    ] {
        assert!(cheap.contains(from), "the shipped rig has {from}");
        cheap = cheap.replacen(from, to, 1);
    }
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, cheap).expect("write rig");
    let cache = dir.path().join("cache");

    let (built, err) = servo(&cache, &rig);
    assert!(err.contains("z look-up table"), "{err}");
    let (cached, err) = servo(&cache, &rig);
    assert_eq!(err, "");
    assert_eq!(
        cached, built,
        "tracking from the cached table is bit for bit the same"
    );

    let files = tables(&cache);
    assert_eq!(files.len(), 1, "{files:?}");
    let mut bytes = std::fs::read(&files[0]).expect("entry");
    let last = bytes.len() - 9;
    bytes[last] ^= 1;
    std::fs::write(&files[0], &bytes).expect("damage");
    let (again, err) = servo(&cache, &rig);
    assert!(
        err.contains("unusable") && err.contains("rebuilding"),
        "{err}"
    );
    assert_eq!(again, built);
}
