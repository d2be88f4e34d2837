//! Entry points of the `cargo fuzz` targets (`fuzz/fuzz_targets/`), one per input format a
//! user hands to magservo: TIFF stacks, PNG frames, z look-up tables, rig files, field models
//! and numeric CSV tables. Each takes arbitrary bytes and runs the real reader; a panic, an
//! abort or a hang is the finding, an `Err` is the right answer to a bad file. The same
//! functions replay the kept corpus and every crash on stable in `tests/suite/fuzz_regressions.rs`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use magservo_core::FrameSource;

/// Bytes written to a fresh temporary file named `*.{ext}`, removed when dropped (the
/// readers under test take paths, as the commands do).
struct TempInput(PathBuf);

impl TempInput {
    fn new(data: &[u8], ext: &str) -> Option<Self> {
        static N: AtomicU64 = AtomicU64::new(0);
        let path = std::env::temp_dir().join(format!(
            "magservo-fuzz-{}-{}.{ext}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&path, data).ok()?;
        Some(Self(path))
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempInput {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// A multi-page TIFF through every reading path: page by page with skipping, as a frame
/// source, and all at once. Bounded: a page chain ends within the reader's page limit.
pub fn tiff(data: &[u8]) {
    use magservo_datasets::tiff_stack::TiffStackSource;
    let Some(f) = TempInput::new(data, "tif") else {
        return;
    };
    if let Ok(mut src) = TiffStackSource::open(f.path(), 0.001) {
        while let Ok(Some((_, page))) = src.next_page() {
            if let Ok(frame) = page {
                assert_eq!(frame.pixels.len(), frame.width * frame.height);
            }
        }
    }
    if let Ok(mut src) = TiffStackSource::open(f.path(), 0.001) {
        while let Ok(Some(frame)) = src.next_frame() {
            assert_eq!(frame.pixels.len(), frame.width * frame.height);
        }
    }
    let _ = TiffStackSource::read_all(f.path());
}

/// One PNG frame.
pub fn png(data: &[u8]) {
    let Some(f) = TempInput::new(data, "png") else {
        return;
    };
    if let Ok(frame) = magservo_datasets::folder::read_image(f.path(), 0) {
        assert_eq!(frame.pixels.len(), frame.width * frame.height);
    }
}

/// A z look-up table (`calibrate zlut --out`), parsed and, when valid, used once: its
/// template lookups must not panic on any accepted table.
pub fn lut_csv(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(lut) = magservo_vision::zlut::ZLut::from_csv(text) {
        let (lo, hi) = lut.range_m();
        assert!(lo.is_finite() && hi.is_finite() && lo < hi);
        let _ = lut.to_csv();
    }
}

/// A rig file of either kind, parsed and validated.
pub fn rig_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = crate::rig::RigFile::parse(text, Path::new("fuzz/rig.toml"));
}

/// A multi-coil field model file (`calibrate field --out`), parsed and, when valid, evaluated
/// at its cube's centre.
pub fn field_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(m) = crate::multicoil_rig::parse_field_model(text, "fuzz.field.toml", None) {
        use magservo_actuation::multicoil::FieldModel;
        let _ = m.jet(&nalgebra::Vector3::zeros());
    }
}

/// A numeric CSV table as every CSV input reads it: `csv_io::read_table` (teslameter grids,
/// field points, allocation requests, z values) and `report`'s reader.
pub fn csv_table(data: &[u8]) {
    let Some(f) = TempInput::new(data, "csv") else {
        return;
    };
    if let Ok(t) = crate::csv_io::read_table(f.path(), &[]) {
        assert!(t.rows.iter().all(|r| r.len() == t.headers.len()));
        assert!(t.rows.iter().flatten().all(|v| v.is_finite()));
    }
    let _ = crate::report_cmd::read_for_fuzzing(f.path());
}
