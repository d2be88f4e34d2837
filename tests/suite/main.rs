//! The root crate's integration tests, one test binary: one link instead of twelve, and one
//! process, so the twin's z look-up table and the allocation tables the servo tests need are
//! built once for all of them. `cargo test --test suite <module>` runs one file's tests.

mod common;

mod actuation_cli;
mod allocation_props;
mod camera_cli;
mod field_cli;
mod fuzz_regressions;
mod hostile_input;
mod multicoil_alloc;
mod multicoil_servo;
mod replay;
mod report_cli;
mod runtime_generic;
mod servo_twin;
mod table_cache;
mod vision_cli;
