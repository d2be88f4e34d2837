//! `magservo replay`: a twin recording through the pipeline again, lock-step and open loop.

use crate::common;

use std::path::{Path, PathBuf};

use magservo::csv_io::read_text_table;
use magservo::replay_cmd::{run, ReplayArgs};
use magservo::servo_cmd::ServoArgs;

/// A hold recording of `seconds` (image measurement) into `dir/rec`, every `every`-th frame.
fn record(dir: &Path, seconds: f64, every: u64) -> PathBuf {
    let rec = dir.join("rec");
    let a = ServoArgs {
        seconds: Some(seconds),
        record: Some(rec.clone()),
        record_frame_every: every,
        ..ServoArgs::default()
    };
    let s = magservo::servo_cmd::run(&a).expect("servo run");
    assert!(s.exit_ok, "{}", s.report);
    rec
}

fn replay(input: &Path) -> ReplayArgs {
    ReplayArgs {
        input: input.to_path_buf(),
        rig: Default::default(),
        lut: None,
        out: None,
        rerun: None,
        json: false,
        frame_every: None,
    }
}

fn column(path: &Path, name: &str) -> Vec<f64> {
    let t = read_text_table(path).expect("a ticks.csv");
    let k = t.column(name).expect("the column");
    t.rows
        .iter()
        .map(|(_, r)| r[k].parse().expect("a number"))
        .collect()
}

#[test]
fn replay_of_a_full_recording_is_the_recording_bit_for_bit() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path(), 0.05, 1);
    let out = dir.path().join("replayed.csv");
    let s = run(&ReplayArgs {
        out: Some(out.clone()),
        ..replay(&rec)
    })
    .unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert_eq!(s.ticks, 80);
    assert_eq!(s.cells_differing, 0, "{}", s.report);
    assert!(s.diffs.values().all(|d| d.identical() && d.compared == 80));
    assert!(s.report.contains("bit for bit"), "{}", s.report);
    // The same bytes: every column, the truth carried over as it was written.
    let recorded = std::fs::read(rec.join("ticks.csv")).unwrap();
    assert_eq!(std::fs::read(&out).unwrap(), recorded);
}

/// A full recording of `a` (every frame) replayed with its own rig: the recording bit for bit.
fn assert_replays_bit_for_bit(dir: &Path, a: ServoArgs, ticks: u64) {
    let rec = dir.join("rec");
    let s = magservo::servo_cmd::run(&ServoArgs {
        record: Some(rec.clone()),
        record_frame_every: 1,
        measurement: Some(magservo::rig::Measurement::Image),
        ..a
    })
    .expect("servo run");
    assert!(s.exit_ok, "{}", s.report);
    let out = dir.join("replayed.csv");
    let r = run(&ReplayArgs {
        out: Some(out.clone()),
        ..replay(&rec)
    })
    .expect("replay");
    assert!(r.exit_ok, "{}", r.report);
    assert_eq!(r.ticks, ticks, "{}", r.report);
    assert_eq!(r.cells_differing, 0, "{}", r.report);
    assert_eq!(
        std::fs::read(&out).expect("replayed.csv"),
        std::fs::read(rec.join("ticks.csv")).expect("ticks.csv")
    );
}

#[test]
fn a_flux_drive_recording_replays_its_hall_volts_bit_for_bit() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let a = ServoArgs {
        seconds: Some(0.02),
        drive: Some(magservo::rig::Drive::Flux),
        ..ServoArgs::default()
    };
    assert_replays_bit_for_bit(dir.path(), a, 32);
    let header = std::fs::read_to_string(dir.path().join("replayed.csv")).unwrap();
    assert!(
        header.contains("v1_v"),
        "{}",
        &header[..200.min(header.len())]
    );
}

#[test]
fn a_force_verify_recording_replays_with_its_feedforward_phases() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    // Two phases of 0.01 s (16 ticks each): the replay has to rebuild the same sinusoidal
    // feed-forward from `# task` and `# seconds` to match the recorded commands.
    let a = ServoArgs {
        task: magservo::servo_cmd::Task::ForceVerify,
        seconds: Some(0.01),
        ..ServoArgs::default()
    };
    let phases = magservo::servo_cmd::FORCE_VERIFY_PHASES.len() as u64;
    assert_replays_bit_for_bit(dir.path(), a, 16 * phases);
}

#[test]
fn another_rig_shows_what_the_controller_would_have_commanded() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path(), 0.03, 1);
    // Half the gain: the P law's force on the same positions is exactly half.
    let toml = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
    assert!(toml.contains("gain_fraction_of_bound = 0.5"));
    let rig = dir.path().join("half.toml");
    std::fs::write(
        &rig,
        toml.replace(
            "gain_fraction_of_bound = 0.5",
            "gain_fraction_of_bound = 0.25",
        ),
    )
    .unwrap();
    let out = dir.path().join("half.csv");
    let s = run(&ReplayArgs {
        rig: magservo::args::RigOption { file: Some(rig) },
        out: Some(out.clone()),
        ..replay(&rec)
    })
    .unwrap();
    assert!(s.exit_ok, "{}", s.report);
    for c in ["pos_x_um", "pos_y_um", "pos_z_um", "ctrl_x_px", "ref_z_um"] {
        assert!(s.diffs[c].identical(), "{c}: {}", s.report);
    }
    assert!(!s.diffs["force_x_pn"].identical() && !s.diffs["i1_a"].identical());
    let ticks = rec.join("ticks.csv");
    for axis in ["x", "y", "z"] {
        let name = format!("force_{axis}_pn");
        let (was, now) = (column(&ticks, &name), column(&out, &name));
        for (w, n) in was.iter().zip(&now) {
            // Two roundings of K_p (the bound times 0.5 or 0.25) and one of the product.
            assert!(
                (n - 0.5 * w).abs() <= 1e-12 * w.abs().max(1e-9),
                "{name}: {n} vs {w}"
            );
        }
    }
}

#[test]
fn a_thinned_recording_replays_its_frames_at_their_ticks() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path(), 0.05, 4);
    let toml = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
    assert!(toml.starts_with("# record_frame_every = 4\n"), "{toml}");
    let out = dir.path().join("thin.csv");
    let s = run(&ReplayArgs {
        out: Some(out.clone()),
        ..replay(&rec)
    })
    .unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert_eq!(s.ticks, 20);
    let ticks = column(&out, "tick");
    assert_eq!(ticks, (0..80).step_by(4).map(f64::from).collect::<Vec<_>>());
    assert!(s.report.contains("every 4-th frame"), "{}", s.report);
    // The tracker starts each frame from one four ticks back: the same bead, to well under
    // a nanometre (its noise is ~1 nm per frame).
    assert!(s.diffs["pos_x_um"].max_abs_diff < 1e-3, "{}", s.report);
    assert!(s.diffs["pos_z_um"].max_abs_diff < 1e-3, "{}", s.report);
}

#[test]
fn a_plain_image_sequence_is_tracked_frame_by_frame() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path(), 0.03, 1);
    let out = dir.path().join("seq.csv");
    let s = run(&ReplayArgs {
        out: Some(out.clone()),
        ..replay(&rec.join("frames.tif"))
    })
    .unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert_eq!(s.ticks, 48);
    assert!(s.diffs.is_empty());
    // The first look comes from the frame's bead search instead of the rig's start: after
    // the first frame's fit the same positions, to far below the tracker's noise.
    let ticks = rec.join("ticks.csv");
    for c in ["pos_x_um", "pos_y_um", "pos_z_um"] {
        let (was, now) = (column(&ticks, c), column(&out, c));
        assert_eq!(was.len(), now.len());
        let worst = was
            .iter()
            .zip(&now)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "{c}: {worst} um");
    }
}

#[test]
fn what_cannot_be_replayed_is_said() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    // An ideal-measurement recording has no frames.
    let rec = dir.path().join("ideal");
    let a = ServoArgs {
        seconds: Some(0.01),
        record: Some(rec.clone()),
        measurement: Some(magservo::rig::Measurement::Ideal),
        ..ServoArgs::default()
    };
    assert!(magservo::servo_cmd::run(&a).unwrap().exit_ok);
    let e = run(&replay(&rec)).unwrap_err().to_string();
    assert!(e.contains("no frames"), "{e}");
    // A task whose schedule is not replayed.
    let toml = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
    std::fs::write(
        rec.join("rig.toml"),
        toml.replace("# task = hold", "# task = circles"),
    )
    .unwrap();
    let e = format!("{:#}", run(&replay(&rec)).unwrap_err());
    assert!(e.contains("task circles"), "{e}");
    // The output may not replace the recording's ticks.csv.
    let e = format!(
        "{:#}",
        run(&ReplayArgs {
            out: Some(rec.join("ticks.csv")),
            ..replay(&rec)
        })
        .unwrap_err()
    );
    assert!(e.contains("ticks.csv"), "{e}");
    // Through the binary: bad input is status 1 and names the path.
    let (code, _, err) = common::magservo_status(&["replay", common::p(&dir.path().join("nope"))]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("nope"), "{err}");
}

#[test]
fn a_recording_cut_short_mid_row_still_replays() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = record(dir.path(), 0.02, 1);
    let path = rec.join("ticks.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    // A crash in the middle of the last row: half of it on disk.
    let cut = text.len() - text.lines().last().unwrap().len() / 2 - 1;
    std::fs::write(&path, &text[..cut]).unwrap();
    let s = run(&replay(&rec)).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert_eq!(s.ticks, 31, "{}", s.report);
    assert_eq!(s.cells_differing, 0, "{}", s.report);
    assert!(s.report.contains("32 pages"), "{}", s.report);
}
