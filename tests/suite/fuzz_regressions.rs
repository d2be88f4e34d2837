//! Replays the fuzz corpus (`fuzz/corpus/<target>/`) and every input a fuzzer ever crashed on
//! (`fuzz/regressions/<target>/`) through the same harnesses as `cargo +nightly fuzz run`,
//! on stable: no input may panic. Run the fuzzers with `fuzz/README.md`.

use std::path::Path;

type Harness = fn(&[u8]);

const TARGETS: [(&str, Harness); 6] = [
    ("tiff", magservo::fuzzing::tiff),
    ("png", magservo::fuzzing::png),
    ("lut_csv", magservo::fuzzing::lut_csv),
    ("rig_toml", magservo::fuzzing::rig_toml),
    ("field_toml", magservo::fuzzing::field_toml),
    ("csv_table", magservo::fuzzing::csv_table),
];

fn replay(dir: &Path, harness: Harness) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in entries.flatten() {
        let path = e.path();
        if !path.is_file() {
            continue;
        }
        let data = std::fs::read(&path).expect("read a corpus file");
        let r = std::panic::catch_unwind(|| harness(&data));
        assert!(r.is_ok(), "{} panics", path.display());
        n += 1;
    }
    n
}

#[test]
fn every_corpus_input_and_every_past_crash_reads_without_panicking() {
    crate::common::init();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    for (name, harness) in TARGETS {
        let seeds = replay(&root.join("corpus").join(name), harness);
        assert!(seeds > 0, "fuzz/corpus/{name} has no inputs");
        replay(&root.join("regressions").join(name), harness);
    }
}
