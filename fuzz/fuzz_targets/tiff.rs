#![no_main]
//! `cargo +nightly fuzz run tiff`: see `magservo::fuzzing::tiff`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::tiff(data));
