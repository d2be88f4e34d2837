//! `magservo report`: the figures of an indentation run and of a recording are written as PNG;
//! a CSV it does not know is an error naming the file and its header.

use std::path::Path;

use magservo::report_cmd::{run as report, ReportArgs};
use magservo::servo_cmd::run as servo;
use magservo::servo_cmd::{ServoArgs, Task};

fn args(task: Task, seconds: f64) -> ServoArgs {
    ServoArgs {
        task,
        seconds: Some(seconds),
        seed: magservo::args::SeedOption { value: 2 },
        record_frame_every: 64,
        ..ServoArgs::default()
    }
}

/// Width and height from a PNG's IHDR chunk (and its signature).
fn png_size(p: &Path) -> (u32, u32) {
    let b = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        p.display()
    );
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    (be(16), be(20))
}

#[test]
fn indentation_csv_gives_force_and_gain_figures() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("indent.csv");
    let mut a = args(Task::Indent, 0.05);
    a.out = Some(csv.clone());
    let s = servo(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let out = report(&ReportArgs {
        csv: csv.clone(),
        out_dir: Some(dir.path().join("fig")),
    })
    .unwrap();
    assert!(out.contains("indentation"), "{out}");
    // Three frequencies: a 3 x 2 grid of panels.
    assert_eq!(
        png_size(&dir.path().join("fig/indent_force.png")),
        (1400, 1260)
    );
    assert_eq!(
        png_size(&dir.path().join("fig/indent_gain.png")),
        (1000, 600)
    );
}

#[test]
fn recording_ticks_give_position_and_current_figures() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    // Ideal measurement: the frames carry no pixels and the recording keeps none (it used to
    // fail on the first empty frame).
    let mut a = args(Task::Hold, 0.05);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.record = Some(dir.path().join("rec"));
    let s = servo(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    report(&ReportArgs {
        csv: dir.path().join("rec/ticks.csv"),
        out_dir: None,
    })
    .unwrap();
    assert_eq!(
        png_size(&dir.path().join("rec/positions.png")),
        (1200, 1000)
    );
    assert_eq!(png_size(&dir.path().join("rec/currents.png")), (1200, 500));
}

#[test]
fn unknown_csv_is_an_error_naming_file_and_header() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("other.csv");
    std::fs::write(&p, "a,b\n1,2\n").unwrap();
    let e = report(&ReportArgs {
        csv: p,
        out_dir: None,
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("other.csv") && e.contains("a,b"), "{e}");
    let q = dir.path().join("ragged.csv");
    std::fs::write(&q, "freq_hz,tick\n1,2,3\n").unwrap();
    let e = report(&ReportArgs {
        csv: q,
        out_dir: None,
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("ragged.csv line 2"), "{e}");
}

#[test]
fn hold_out_is_the_per_tick_csv() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("hold.csv");
    let mut a = args(Task::Hold, 0.05);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.out = Some(csv.clone());
    let s = servo(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let body = std::fs::read_to_string(&csv).unwrap();
    let mut lines = body.lines();
    assert_eq!(lines.next().unwrap(), magservo::record::CSV_HEADER);
    // 0.05 s at 1606 Hz: 80 ticks (the first has no frame yet only in live mode).
    let rows = lines.count();
    assert!((79..=81).contains(&rows), "{rows} rows");
    report(&ReportArgs { csv, out_dir: None }).unwrap();
    assert_eq!(png_size(&dir.path().join("positions.png")), (1200, 1000));
}

#[test]
fn flux_drive_records_hall_volts_under_their_own_columns() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("flux.csv");
    let mut a = args(Task::Hold, 0.02);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.drive = Some(magservo::rig::Drive::Flux);
    // The exact allocator builds no table (the columns are under test, not the method).
    a.allocation = Some(magservo_actuation::AllocationMethod::Exact);
    a.out = Some(csv.clone());
    let s = servo(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let body = std::fs::read_to_string(&csv).unwrap();
    let header = body.lines().next().unwrap();
    assert_eq!(
        header,
        magservo::record::csv_header(6, magservo_core::ActuatorUnit::HallVolts)
    );
    assert!(header.contains(",v1_v,") && header.contains(",command_scale,"));
    assert!(!header.contains("i1_a"), "{header}");
    let r = report(&ReportArgs { csv, out_dir: None }).unwrap();
    assert!(r.contains("hall_voltages.png"), "{r}");
}
