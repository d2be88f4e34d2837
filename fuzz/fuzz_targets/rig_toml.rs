#![no_main]
//! `cargo +nightly fuzz run rig_toml`: see `magservo::fuzzing::rig_toml`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::rig_toml(data));
