//! # magservo
//!
//! The command-line program and the pipeline runtime of magservo: rig files of any kind
//! ([`rig`]), the generic lock-step and threaded runtime ([`runtime`]) and control chain
//! ([`chain`]) that know no rig, the hexapole's stages ([`pipeline`]), recordings
//! ([`record`]), rerun logging (feature `rerun`), and one module per subcommand owning its
//! options and `run` (`servo` in [`servo_cmd`] with its tasks in [`tasks`] and
//! [`indent_cmd`], [`allocate_cmd`], [`flux_cmd`], the image-file verbs [`generate_cmd`], [`calibrate_cmd`],
//! [`track_cmd`], [`report_cmd`], ...); [`cli`] only dispatches. Algorithms live in the library crates; this crate
//! holds only glue, threads, files and clocks.

pub mod allocate_cmd;
pub mod args;
pub mod calibrate_cmd;
pub mod camera_cmd;
pub mod chain;
pub mod cli;
pub mod csv_io;
pub mod field_cmd;
pub mod flux_cmd;
#[doc(hidden)]
pub mod fuzzing;
pub mod generate_cmd;
pub mod indent_cmd;
pub mod multicoil_cmd;
pub mod multicoil_rig;
pub mod multicoil_servo;
pub mod pipeline;
pub mod progress;
pub mod record;
pub mod replay_cmd;
pub mod report_cmd;
#[cfg(feature = "rerun")]
pub mod rerun_log;
pub mod rig;
pub mod rig_check;
pub mod runtime;
pub mod servo_cmd;
pub mod stereo_cmd;
pub mod table_cache;
pub mod tasks;
pub mod track_cmd;
