#![no_main]
//! `cargo +nightly fuzz run png`: see `magservo::fuzzing::png`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::png(data));
