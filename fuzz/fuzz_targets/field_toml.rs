#![no_main]
//! `cargo +nightly fuzz run field_toml`: see `magservo::fuzzing::field_toml`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::field_toml(data));
