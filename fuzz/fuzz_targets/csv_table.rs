#![no_main]
//! `cargo +nightly fuzz run csv_table`: see `magservo::fuzzing::csv_table`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| magservo::fuzzing::csv_table(data));
