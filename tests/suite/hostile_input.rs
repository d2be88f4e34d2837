//! Hostile but honest input through the binary (issue "Hostile input and faults"): every case
//! ends with exit status 1 and a message naming the option, file, page or frame, never a
//! panic, an unbounded allocation or an exit 0 with wrong output.

use std::path::Path;

use crate::common;
use common::{magservo_bad_input, magservo_ok, magservo_status, p};

/// A TIFF whose one page declares `w`×`h` pixels but holds 16 bytes.
fn lying_tiff(path: &Path, w: u32, h: u32) {
    std::fs::write(path, magservo_datasets::tiff_stack::lying_tiff(w, h, 8))
        .expect("write the test TIFF");
}

/// A 21-frame z-stack with its z.csv and table, in `dir`.
fn zstack(dir: &Path) {
    magservo_ok(&[
        "generate",
        "beads",
        "--out",
        p(&dir.join("zs")),
        "--frames",
        "21",
        "--z-start-um",
        "-6",
        "--z-step-um",
        "0.2",
    ]);
    magservo_ok(&[
        "calibrate",
        "zlut",
        p(&dir.join("zs/stack.tif")),
        "--z-csv",
        p(&dir.join("zs/z.csv")),
        "--out",
        p(&dir.join("lut.csv")),
    ]);
}

#[test]
fn usage_errors_are_bad_input_and_help_succeeds() {
    crate::common::init();
    let err = magservo_bad_input(&["no-such-command"]);
    assert!(err.contains("no-such-command"), "{err}");
    magservo_bad_input(&["servo", "--seconds"]);
    let (code, out, _) = magservo_status(&["--help"]);
    assert_eq!(code, 0);
    assert!(out.contains("Usage"));
}

#[test]
fn huge_tiff_headers_are_refused_by_track_and_calibrate() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let huge = d.path().join("huge.tif");
    let out = d.path().join("x.csv");
    for (w, h) in [(u32::MAX, u32::MAX), (100_000, 100_000)] {
        lying_tiff(&huge, w, h);
        let err = magservo_bad_input(&["track", p(&huge), "--out", p(&out)]);
        assert!(err.contains("page 0") && err.contains("pixels"), "{err}");
        let err = magservo_bad_input(&[
            "calibrate",
            "zlut",
            p(&huge),
            "--z-start-um",
            "0",
            "--z-step-um",
            "0.1",
            "--out",
            p(&out),
        ]);
        assert!(err.contains("page 0") && err.contains("pixels"), "{err}");
    }
    assert!(!out.exists(), "no output for an unreadable input");
}

#[test]
fn rois_that_overflow_or_leave_a_later_smaller_frame_are_errors_not_panics() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("t.csv");
    // A folder of a 128x128 frame then a 64x64 one: the ROI fits the first only.
    let mixed = d.path().join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    for (name, size) in [("a1", "128x128"), ("a2", "64x64")] {
        let g = d.path().join(name);
        magservo_ok(&[
            "generate",
            "beads",
            "--kind",
            "track",
            "--frames",
            "1",
            "--size",
            size,
            "--out",
            p(&g),
        ]);
        std::fs::rename(g.join("stack.tif"), mixed.join(format!("{name}.tif"))).unwrap();
    }
    let (code, stdout, err) = magservo_status(&[
        "track",
        p(&mixed),
        "--roi",
        "20,20,100,100",
        "--out",
        p(&out),
    ]);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(err.contains("frame 1: skipped: 64x64 differs"), "{err}");
    assert!(
        stdout.contains("skipped 1 unreadable frame(s): [1]"),
        "{stdout}"
    );
    for roi in ["18446744073709551615,0,8,8", "10,10,18446744073709551615,8"] {
        let err = magservo_bad_input(&["track", p(&mixed), "--roi", roi, "--out", p(&out)]);
        assert!(err.contains("overflows"), "{err}");
    }
}

#[test]
fn bin_width_and_radius_out_of_range_name_the_option() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    zstack(d.path());
    let (stack, z) = (d.path().join("zs/stack.tif"), d.path().join("zs/z.csv"));
    let out = d.path().join("l.csv");
    for (opt, v) in [
        ("--bin-px", "0"),
        ("--bin-px", "1e-12"),
        ("--radius-px", "inf"),
        ("--radius-px", "1e30"),
    ] {
        let err = magservo_bad_input(&[
            "calibrate",
            "zlut",
            p(&stack),
            "--z-csv",
            p(&z),
            "--out",
            p(&out),
            opt,
            v,
        ]);
        assert!(err.contains(opt), "{opt} {v}: {err}");
    }
    let err = magservo_bad_input(&["track", p(&stack), "--out", p(&out), "--radius-px", "1e30"]);
    assert!(err.contains("--radius-px"), "{err}");
    let err = magservo_bad_input(&["track", p(&stack), "--out", p(&out), "--passes", "0"]);
    assert!(err.contains("--passes"), "{err}");
    // A table claiming 1e12 px bins is refused where it is read.
    let lut = std::fs::read_to_string(d.path().join("lut.csv")).unwrap();
    let bad = d.path().join("bad.lut.csv");
    let bin_line = lut.lines().find(|l| l.starts_with("# bin_px")).unwrap();
    std::fs::write(&bad, lut.replace(bin_line, "# bin_px = 1e12")).unwrap();
    let err = magservo_bad_input(&["track", p(&stack), "--lut", p(&bad), "--out", p(&out)]);
    assert!(
        err.contains("bad.lut.csv") && err.contains("bin size"),
        "{err}"
    );
}

#[test]
fn outputs_never_overwrite_their_inputs() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    zstack(d.path());
    let stack = d.path().join("zs/stack.tif");
    let before = std::fs::read(&stack).unwrap();
    let err = magservo_bad_input(&["track", p(&stack), "--out", p(&stack)]);
    assert!(err.contains("also an input"), "{err}");
    let lut = d.path().join("lut.csv");
    let err = magservo_bad_input(&["track", p(&stack), "--lut", p(&lut), "--out", p(&lut)]);
    assert!(err.contains("also an input"), "{err}");
    let err = magservo_bad_input(&[
        "calibrate",
        "zlut",
        p(&stack),
        "--z-csv",
        p(&d.path().join("zs/z.csv")),
        "--out",
        p(&stack),
    ]);
    assert!(err.contains("also an input"), "{err}");
    assert_eq!(
        std::fs::read(&stack).unwrap(),
        before,
        "the z-stack is untouched"
    );
}

#[test]
fn a_truncated_stack_tracks_every_intact_page_then_says_where_it_stopped() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    zstack(d.path());
    let bytes = std::fs::read(d.path().join("zs/stack.tif")).unwrap();
    let cut = d.path().join("cut.tif");
    // 21 pages of equal size: cutting at 60% leaves pages 0..=11 intact and page 12 torn.
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let out = d.path().join("t.csv");
    let lut = d.path().join("lut.csv");
    let err = magservo_bad_input(&["track", p(&cut), "--lut", p(&lut), "--out", p(&out)]);
    assert!(err.contains("page 12"), "{err}");
    assert!(err.contains("reading stopped after 12 frame(s)"), "{err}");
    let text = std::fs::read_to_string(&out).expect("the rows before the break are kept");
    let frames: Vec<&str> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(frames, (0..12).map(|i| i.to_string()).collect::<Vec<_>>());
}

#[test]
fn a_table_from_a_region_without_a_bead_is_refused() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    zstack(d.path());
    let out = d.path().join("empty.lut.csv");
    let err = magservo_bad_input(&[
        "calibrate",
        "zlut",
        p(&d.path().join("zs/stack.tif")),
        "--z-csv",
        p(&d.path().join("zs/z.csv")),
        "--roi",
        "0,0,60,60",
        "--radius-px",
        "20",
        "--out",
        p(&out),
    ]);
    assert!(err.contains("no bead found"), "{err}");
    assert!(!out.exists());
}

#[test]
fn generate_beads_refuses_absurd_numbers() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("g");
    for (opt, v) in [
        ("--frames", "0"),
        ("--size", "100000x100000"),
        ("--radius-um", "1e7"),
        ("--read-noise-e", "nan"),
        ("--step-px", "nan"),
        ("--z-step-um", "nan"),
        ("--background-e", "0"),
    ] {
        let err = magservo_bad_input(&["generate", "beads", "--out", p(&out), opt, v]);
        assert!(err.contains(opt), "{opt} {v}: {err}");
    }
    assert!(
        !out.join("stack.tif").exists(),
        "nothing written for bad options"
    );
}

#[test]
fn allocate_refuses_non_finite_huge_and_out_of_region_requests() {
    crate::common::init();
    let err = magservo_bad_input(&["allocate", "--force-pn", "1e300,0,0", "--json"]);
    assert!(err.contains("--force-pn") && err.contains("1e300"), "{err}");
    for pos in ["500,0,0", "1e9,0,0"] {
        let err = magservo_bad_input(&["allocate", "--pos-um", pos, "--force-pn", "0,0,1"]);
        assert!(
            err.contains("outside the force model's valid region"),
            "{pos}: {err}"
        );
    }
    let err = magservo_bad_input(&["allocate", "--volume", "--points", "0"]);
    assert!(err.contains("--points"), "{err}");
    // At the edge of the region a saturated request is still finite and within the limit.
    let out = magservo_ok(&[
        "allocate",
        "--pos-um",
        "99,0,0",
        "--force-pn",
        "1e6,0,0",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(v["saturated"], true);
    for c in v["currents_a"].as_array().expect("currents") {
        let c = c.as_f64().expect("a finite number, not null");
        assert!(c.abs() <= 3.0 + 1e-12, "{c}");
    }
}

#[test]
fn servo_refuses_absurd_options_and_rig_values_naming_file_and_key() {
    crate::common::init();
    let err = magservo_bad_input(&["servo", "--measurement", "ideal", "--gain", "1e300"]);
    assert!(err.contains("--gain 1e300"), "{err}");
    let err = magservo_bad_input(&["servo", "--seconds", "1e12"]);
    assert!(err.contains("--seconds"), "{err}");
    let d = tempfile::tempdir().unwrap();
    let rig = d.path().join("bad.toml");
    for (section, key, value) in [
        ("medium", "temperature_k", "1e300"),
        ("servo", "target_um", "[nan, 0, 0]"),
        ("twin", "start_um", "[0, 0, 1e9]"),
        ("twin", "reference_um", "[nan, 0, 0]"),
        ("twin", "origin_px", "[nan, 0]"),
        ("twin", "drift_nm_per_s", "[nan, 0, 0]"),
        ("twin", "vibration_hz", "nan"),
        ("twin", "focus_z_um", "nan"),
        ("twin", "ideal_noise_nm", "[nan, 0, 0]"),
        ("twin", "substeps", "1000000000"),
        ("camera", "background_e", "-1"),
        ("camera", "width_px", "100000"),
        ("tracker", "max_jump_px", "-1"),
        ("tracker", "min_quality", "nan"),
        ("tracker", "lut_bin_px", "0"),
        ("tracker", "lut_z_start_um", "nan"),
        ("tracker", "lut_z_step_um", "1e-9"),
        ("tracker", "lut_frames_per_step", "1000000"),
        ("loop", "rate_hz", "1e12"),
        ("loop", "delay_ticks", "100000000"),
        ("actuator", "k_i", "[[nan, 0, 0, 0, 0, 0]]"),
        (
            "actuator",
            "m_from_a",
            "[[nan, 0, 0], [0, 1, 0], [0, 0, 1]]",
        ),
        ("actuator", "constraints", "[0.1, 0.1, 0.1]"),
        ("allocation", "direction_step_deg", "0"),
        ("flux", "rate_hz", "10"),
        ("flux", "rate_hz", "2000"),
    ] {
        std::fs::write(&rig, format!("[{section}]\n{key} = {value}\n")).unwrap();
        let err = magservo_bad_input(&["servo", "--rig", p(&rig), "--seconds", "0.01"]);
        assert!(
            err.contains("bad.toml") && err.contains(&format!("{section}.{key}")),
            "[{section}] {key} = {value}: {err}"
        );
    }
}

#[test]
fn flux_drive_stop_says_the_voltages_are_zero_and_the_currents_decay() {
    crate::common::init();
    let out = magservo_status(&[
        "servo",
        "--drive",
        "flux",
        "--measurement",
        "ideal",
        "--cut-after",
        "100",
        "--json",
    ]);
    assert_eq!(out.0, 2, "a fault: {}{}", out.1, out.2);
    let v: serde_json::Value = serde_json::from_str(&out.1).expect("JSON");
    let coils = v["coils"].as_str().expect("coils text");
    assert!(
        coils.contains("coil voltages at zero since tick 99"),
        "{coils}"
    );
    assert!(coils.contains("decay"), "{coils}");
    let peak = v["final_currents_a"]
        .as_array()
        .expect("currents")
        .iter()
        .map(|c| c.as_f64().expect("finite").abs())
        .fold(0.0, f64::max);
    // Either the currents are below the threshold from a stated tick, or the text gives them.
    match v["currents_off_tick"].as_u64() {
        Some(_) => assert!(peak < 1e-3, "{peak}"),
        None => assert!(coils.contains(&format!("{peak:.4} A")), "{coils} vs {peak}"),
    }
    // Current drive: the currents are zero at the stop.
    let out = magservo_status(&[
        "servo",
        "--measurement",
        "ideal",
        "--cut-after",
        "100",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out.1).expect("JSON");
    assert_eq!(v["currents_off_tick"], 99);
    assert!(v["coils"]
        .as_str()
        .unwrap()
        .contains("coils at zero since tick 99"));
}

#[test]
fn flux_experiments_refuse_wrapping_aliased_and_degenerate_options() {
    crate::common::init();
    for (args, opt) in [
        (
            &["flux-hysteresis", "--cycles", "18446744073709551615"][..],
            "--cycles",
        ),
        (&["flux-hysteresis", "--freq-hz", "40000"][..], "Nyquist"),
        (&["flux-hysteresis", "--freq-hz", "1e-6"][..], "twin time"),
        (
            &["flux-response", "--amplitude-v", "0"][..],
            "--amplitude-v",
        ),
        (
            &["flux-response", "--amplitude-v", "nan"][..],
            "--amplitude-v",
        ),
        (&["flux-response", "--f-min-hz", "1e-9"][..], "--f-min-hz"),
        (&["flux-response", "--points", "100000000"][..], "--points"),
        (
            &["force-response", "--amplitude-pn", "0"][..],
            "--amplitude-pn",
        ),
    ] {
        let err = magservo_bad_input(args);
        assert!(err.contains(opt), "{args:?}: {err}");
    }
}

#[test]
fn report_names_file_line_and_column_of_a_bad_cell() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let ticks = d.path().join("ticks.csv");
    magservo_ok(&[
        "servo",
        "--measurement",
        "ideal",
        "--seconds",
        "0.02",
        "--out",
        p(&ticks),
    ]);
    let text = std::fs::read_to_string(&ticks).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "pos_x_um").unwrap();
    for bad in ["abc", "inf"] {
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let mut cells: Vec<String> = lines[3].split(',').map(String::from).collect();
        cells[col] = bad.into();
        lines[3] = cells.join(",");
        let f = d.path().join(format!("{bad}.csv"));
        std::fs::write(&f, lines.join("\n")).unwrap();
        let err = magservo_bad_input(&["report", p(&f)]);
        assert!(
            err.contains(&format!("{bad}.csv line 4, column {} (pos_x_um)", col + 1)),
            "{err}"
        );
    }
}

#[test]
fn a_missing_input_is_named_once_with_the_os_error_once() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("missing.tif");
    let out = d.path().join("x.csv");
    let err = magservo_bad_input(&["track", p(&missing), "--out", p(&out)]);
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    assert!(err.contains("missing.tif"), "{err}");
}

#[test]
fn a_full_disk_names_the_recording_file_and_stops() {
    crate::common::init();
    if !Path::new("/dev/full").exists() {
        return; // Linux only
    }
    let d = tempfile::tempdir().unwrap();
    let rec = d.path().join("rec");
    std::fs::create_dir(&rec).unwrap();
    std::os::unix::fs::symlink("/dev/full", rec.join("ticks.csv")).unwrap();
    for mode in [&[][..], &["--live"][..]] {
        let mut args = vec![
            "servo",
            "--measurement",
            "ideal",
            "--seconds",
            "0.2",
            "--record",
            p(&rec),
        ];
        args.extend_from_slice(mode);
        let err = magservo_bad_input(&args);
        assert!(
            err.contains("ticks.csv") && err.contains("No space left"),
            "{mode:?}: {err}"
        );
    }
}

/// `magservo args` under bash with a file-size limit of `kib` KiB (RLIMIT_FSIZE, SIGXFSZ
/// ignored: a write past it fails with EFBIG, as on a full disk); killed after `wait_s`.
/// Returns (exit status, stderr), None when it had to be killed.
fn magservo_with_file_limit(kib: u64, wait_s: u64, args: &[&str]) -> Option<(i32, String)> {
    use std::io::Read;
    let mut child = std::process::Command::new("bash")
        .env("MAGSERVO_CACHE_DIR", common::cache_dir())
        .arg("-c")
        .arg(format!("trap '' XFSZ; ulimit -f {kib}; exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_magservo"))
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("bash");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(wait_s);
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            let mut err = String::new();
            child
                .stderr
                .take()
                .expect("stderr")
                .read_to_string(&mut err)
                .expect("stderr text");
            return Some((status.code().unwrap_or(-1), err));
        }
        if std::time::Instant::now() > deadline {
            child.kill().expect("kill");
            child.wait().expect("reap");
            return None;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

#[test]
fn a_disk_that_fills_mid_run_stops_the_run_and_keeps_what_was_written() {
    crate::common::init();
    if !Path::new("/bin/bash").exists() {
        return;
    }
    // 2 MiB: frames.tif takes four 512x512 16-bit frames (512 KiB each) and fails on the
    // fifth, mid-run, in both runtimes; the live one must not hang on its records edge.
    for mode in [&[][..], &["--live"][..]] {
        let d = tempfile::tempdir().unwrap();
        let rec = d.path().join("rec");
        let mut args = vec!["servo", "--seconds", "0.5", "--record", p(&rec)];
        args.extend_from_slice(mode);
        let Some((code, err)) = magservo_with_file_limit(2048, 120, &args) else {
            panic!("{mode:?}: still running after 120 s on a full disk");
        };
        assert_eq!(code, 1, "{mode:?}: {err}");
        assert!(!err.contains("panicked"), "{mode:?}: {err}");
        assert!(
            err.contains("frames.tif") && err.contains("too large"),
            "{mode:?}: {err}"
        );
        // What was written is readable: whole rows, and the pages before the failed one.
        let table = magservo::csv_io::read_text_table(&rec.join("ticks.csv")).unwrap();
        assert!(!table.rows.is_empty(), "{mode:?}: no rows kept");
        let pages =
            magservo_datasets::tiff_stack::TiffStackSource::read_all(&rec.join("frames.tif"));
        assert!(
            pages.as_ref().is_ok_and(|p| (1..=4).contains(&p.len())),
            "{mode:?}: {:?}",
            pages.map(|p| p.len())
        );
    }
}
