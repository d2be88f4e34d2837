//! # magservo
//!
//! The command-line program and the pipeline runtime of magservo: rig files ([`rig`]), the
//! stages wired per tick ([`pipeline`]), lock-step and threaded runtimes ([`runtime`]),
//! recordings ([`record`]), rerun logging (feature `rerun`), the `servo` verb
//! ([`servo_cmd`]) and the image-file verbs `generate beads`, `calibrate zlut`, `track`
//! ([`vision_cmd`]). Algorithms live in the library crates; this crate holds only glue,
//! threads, files and clocks.

pub mod allocate_cmd;
pub mod chain;
pub mod cli;
pub mod flux_cmd;
pub mod indent_cmd;
pub mod pipeline;
pub mod record;
pub mod report_cmd;
#[cfg(feature = "rerun")]
pub mod rerun_log;
pub mod rig;
pub mod runtime;
pub mod servo_cmd;
pub mod tasks;
pub mod vision_cmd;
