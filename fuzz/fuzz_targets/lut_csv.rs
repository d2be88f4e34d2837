#![no_main]
//! `cargo +nightly fuzz run lut_csv`: see `magservo::fuzzing::lut_csv`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::lut_csv(data));
