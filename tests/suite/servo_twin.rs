//! End-to-end scenarios on the hexapole twin (001 IV.A): the servo holds the bead with the
//! Brownian statistics theory predicts, runs repeat bit for bit, faults end in zero current.

use crate::common;

use magservo::rig::Rig;
use magservo::runtime::Ending;
use magservo::servo_cmd::run;
use magservo::servo_cmd::ServoArgs;

fn args(seconds: f64, seed: u64) -> ServoArgs {
    ServoArgs {
        seconds: Some(seconds),
        seed: magservo::args::SeedOption { value: seed },
        ..ServoArgs::default()
    }
}

fn table(report: &str) -> String {
    report
        .lines()
        .filter(|l| !l.contains("wall time"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn servo_holds_the_bead_with_the_predicted_brownian_motion() {
    crate::common::init();
    let s = run(&args(1.0, 3)).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    let (m, sd) = (s.error.mean(), s.error.std());
    for k in 0..3 {
        // ~1300 samples with a correlation time of a few ticks: the std is known to ~5%, the
        // mean to ~1.5 nm. "Well under" the Brownian std: a quarter of it.
        assert!(
            m[k].abs() < 0.25 * sd[k],
            "axis {k}: mean {} std {}\n{}",
            m[k],
            sd[k],
            s.report
        );
        assert!(
            (sd[k] / s.theory_std_m - 1.0).abs() < 0.2,
            "axis {k}: std {} theory {}\n{}",
            sd[k],
            s.theory_std_m,
            s.report
        );
        // The tracker itself is far more precise than the motion it measures.
        assert!(s.tracker_error.std()[k] < 0.3 * sd[k], "{}", s.report);
    }
    assert!(s.final_currents_a.iter().all(|&c| c == 0.0));
}

/// Per axis: the mean error well under the Brownian std (a quarter of it) and the std within
/// `tolerance` of the theory the run reports.
fn assert_holds_at_theory(s: &magservo::servo_cmd::ServoSummary, tolerance: f64) {
    let (m, sd) = (s.error.mean(), s.error.std());
    for k in 0..3 {
        assert!(m[k].abs() < 0.25 * sd[k], "axis {k}\n{}", s.report);
        assert!(
            (sd[k] / s.theory_std_m - 1.0).abs() < tolerance,
            "axis {k}\n{}",
            s.report
        );
    }
}

#[test]
fn flux_drive_holds_the_bead_through_the_100_khz_loop() {
    crate::common::init();
    // 000's rig: voltage allocation 000:(6) and the flux loop (with B error, remanence,
    // hysteresis and Hall noise in the actuator twin) inside every servo tick. The loop is
    // fast and accurate enough that the Brownian statistics are those of the current drive.
    let mut a = args(1.0, 5);
    // The servo's feature, not the tracker's: the ideal measurement (the image path is
    // `servo_holds_the_bead_with_the_predicted_brownian_motion`).
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.drive = Some(magservo::rig::Drive::Flux);
    let s = run(&a).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    assert!(s.report.contains("flux drive"), "{}", s.report);
    // ~1300 samples: the std is known to ~5%; 20% as for the current drive.
    assert_holds_at_theory(&s, 0.2);
}

#[test]
fn pi_law_holds_the_bead_with_zero_mean_error() {
    crate::common::init();
    // 001 IV.C's PI law, T_i = 12 ms (about 19 ticks): stable (spectral radius < 1), the mean
    // error well under the Brownian std, the std within 20% of the delayed PI loop's theory
    // (as for the P law; ~1300 samples).
    let mut a = args(1.0, 6);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.integral_time_ms = Some(12.0);
    let s = run(&a).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    assert!(
        s.report.contains("PI law") && !s.report.contains("UNSTABLE"),
        "{}",
        s.report
    );
    assert_holds_at_theory(&s, 0.2);
}

#[test]
fn force_verify_drag_minus_magnetic_force_is_the_thermal_force() {
    crate::common::init();
    // 000 IV.C on the twin: mean of (drag from the measured velocity − Hall-sensor force)
    // within 0.05 pN of zero, std within 5% of the thermal force of the tick with the
    // tracker's velocity noise added (about 1300 samples per phase: the std is known to 2%);
    // with the twin's true velocity and applied force, the thermal force itself.
    // Ideal measurement (the rig's 0.7, 0.7, 2.3 nm noise) in all three phases: the statistic,
    // not the tracker, is under test.
    let mut a = args(1.0, 8);
    a.task = magservo::servo_cmd::Task::ForceVerify;
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    let s = run(&a).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    assert_eq!(s.force_verify.len(), 3, "{}", s.report);
    for p in &s.force_verify {
        assert!(p.samples > 1000, "{p:?}");
        for k in 0..3 {
            assert!(p.mean_pn[k].abs() < 0.05, "{p:?}\n{}", s.report);
            assert!(
                (p.std_pn[k] / p.thermal_with_noise_pn[k] - 1.0).abs() < 0.05,
                "{p:?}\n{}",
                s.report
            );
            assert!(
                (p.true_std_pn[k] / p.thermal_pn - 1.0).abs() < 0.05,
                "{p:?}"
            );
            // The Hall force follows the desired force to a small fraction of the request.
            assert!(p.force_following_rms_pn[k] < 0.05, "{p:?}");
        }
    }
    assert_eq!(s.json["force_verify"].as_array().map(Vec::len), Some(3));
}

#[test]
fn same_seed_same_output() {
    crate::common::init();
    // The whole tick stream through the image path (every tracker, control and coil column of
    // `--out`), bit for bit; another seed differs.
    let dir = tempfile::tempdir().unwrap();
    let ticks = |seed: u64, name: &str| {
        let mut a = args(0.15, seed);
        a.out = Some(dir.path().join(name));
        let s = run(&a).unwrap();
        assert_eq!(s.ending, Ending::Completed, "{}", s.report);
        (
            std::fs::read(dir.path().join(name)).unwrap(),
            table(&s.report),
        )
    };
    let (a, b, c) = (ticks(11, "a.csv"), ticks(11, "b.csv"), ticks(12, "c.csv"));
    assert!(a.0.len() > 10_000, "{} bytes", a.0.len());
    assert!(a.0 == b.0, "same seed, different ticks.csv");
    assert_eq!(a.1, b.1);
    assert!(a.0 != c.0);
}

#[test]
fn cutting_the_frame_source_zeroes_the_coils_in_the_same_tick() {
    crate::common::init();
    let mut a = args(1.0, 5);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.cut_after = Some(200);
    let s = run(&a).unwrap();
    assert!(matches!(s.ending, Ending::Fault(_)), "{:?}", s.ending);
    assert!(!s.exit_ok);
    assert!(s.final_currents_a.iter().all(|&c| c == 0.0));
    assert_eq!(s.last_frame_tick, Some(199));
    // The twin did not advance past the last frame before the coils went to zero.
    assert_eq!(s.stopped_at_tick, Some(199));
}

#[test]
fn cutting_the_frame_source_in_live_mode_zeroes_the_coils_within_one_tick() {
    crate::common::init();
    let mut a = args(1.0, 5);
    a.cut_after = Some(200);
    a.live = true;
    let s = run(&a).unwrap();
    assert!(
        matches!(s.ending, Ending::Fault(_)),
        "{:?}\n{}",
        s.ending,
        s.report
    );
    assert!(s.final_currents_a.iter().all(|&c| c == 0.0));
    let last = s.last_frame_tick.unwrap();
    let stop = s.stopped_at_tick.unwrap();
    assert!(stop <= last + 1, "stopped at {stop}, last frame {last}");
    // The live table: the tracker thread's row counts the frames it tracked (the twin camera
    // is paced by the coils, so nearly all 200 reach it), and every edge reports its drops.
    let tracked: usize = s
        .report
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .find(|w| w.len() == 6 && w[0] == "tracker")
        .and_then(|w| w[1].parse().ok())
        .unwrap_or_else(|| panic!("no tracker row\n{}", s.report));
    assert!((100..=200).contains(&tracked), "{tracked}\n{}", s.report);
    let edges = s
        .report
        .lines()
        .filter(|l| l.starts_with("edge ") && l.contains(" dropped "));
    assert_eq!(edges.count(), 4, "{}", s.report);
}

#[test]
fn live_mode_holds_the_bead() {
    crate::common::init();
    let mut a = args(0.5, 2);
    a.live = true;
    let s = run(&a).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    let (m, sd) = (s.error.mean(), s.error.std());
    for k in 0..3 {
        assert!(
            m[k].abs() < sd[k] && sd[k] < 3.0 * s.theory_std_m,
            "{}",
            s.report
        );
    }
}

#[test]
fn above_the_jury_bound_the_loop_diverges_and_stops_safely() {
    crate::common::init();
    let rig = Rig::default();
    let bound = magservo_servo::theory::jury_max_gain_n_per_m(rig.drag_n_s_per_m(), rig.dt_s());
    let mut a = args(2.0, 4);
    a.gain = Some(1.3 * bound * 1e6);
    let s = run(&a).unwrap();
    // The oscillation grows until the tracker loses the bead; the guard zeroes the coils.
    assert!(matches!(s.ending, Ending::Fault(_)), "{}", s.report);
    assert!(s.final_currents_a.iter().all(|&c| c == 0.0));
    assert!(s.report.contains("UNSTABLE"));
}

#[test]
fn recording_writes_frames_ticks_and_config() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(0.1, 1);
    a.record = Some(dir.path().join("rec"));
    a.record_frame_every = 10;
    let s = run(&a).unwrap();
    let rec = dir.path().join("rec");
    let frames =
        magservo_datasets::tiff_stack::TiffStackSource::read_all(&rec.join("frames.tif")).unwrap();
    assert_eq!(frames.len() as u64, s.ticks.div_ceil(10));
    assert_eq!((frames[0].width, frames[0].height), (512, 512));
    let csv = std::fs::read_to_string(rec.join("ticks.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], magservo::record::CSV_HEADER);
    assert_eq!(lines.len() as u64, s.ticks + 1);
    let cols = lines[0].split(',').count();
    assert!(lines[1..].iter().all(|l| l.split(',').count() == cols));
    let toml = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
    assert!(toml.contains("seed = 1"));
    let _: Rig = ::toml::from_str(&toml).unwrap();
}

#[test]
fn multi_run_tasks_record_one_directory_per_run() {
    crate::common::init();
    // Circles: one recording per allocation; indent: one per frequency. Every tick a row with
    // the twin's true position filled in, the run named in rig.toml.
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(0.3, 1);
    a.task = magservo::servo_cmd::Task::Circles;
    a.record = Some(dir.path().join("c"));
    let s = run(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let mut b = args(0.02, 1);
    b.task = magservo::servo_cmd::Task::Indent;
    b.record = Some(dir.path().join("i"));
    assert!(run(&b).unwrap().exit_ok);
    for run_dir in ["c/ls-newton", "c/constant", "i/1hz", "i/10hz", "i/100hz"] {
        let rec = dir.path().join(run_dir);
        let csv = std::fs::read_to_string(rec.join("ticks.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], magservo::record::CSV_HEADER, "{run_dir}");
        assert!(lines.len() > 100, "{run_dir}: {} rows", lines.len());
        let cols: Vec<&str> = lines[0].split(',').collect();
        let true_z = cols.iter().position(|c| *c == "true_z_um").unwrap();
        let last: Vec<&str> = lines[lines.len() - 1].split(',').collect();
        assert_eq!(last.len(), cols.len(), "{run_dir}");
        assert!(last[true_z].parse::<f64>().unwrap() != 0.0, "{run_dir}");
        let toml = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
        assert!(
            toml.contains("seed = 1") && toml.contains("# run: "),
            "{run_dir}"
        );
        let _: Rig = ::toml::from_str(&toml).unwrap();
    }
}

#[test]
fn moves_to_a_distant_target_at_the_set_point_speed_then_holds() {
    crate::common::init();
    // 2 µm at 5 µm/s (001 IV.B) takes 0.4 s; a step would saturate the coils and outrun the
    // tracker's 4 px jump limit.
    let mut a = args(1.0, 6);
    a.measurement = Some(magservo::rig::Measurement::Ideal);
    a.target_um = Some([2.0, 0.0, -1.0]);
    let s = run(&a).unwrap();
    assert_eq!(s.ending, Ending::Completed, "{}", s.report);
    let (m, sd) = (s.error.mean(), s.error.std());
    let target = nalgebra::Vector3::new(2e-6, 0.0, -1e-6);
    for k in 0..3 {
        // ~600 correlated samples: the mean is known to a few nm.
        assert!(m[k].abs() < 0.5 * sd[k], "axis {k}\n{}", s.report);
        assert!(
            (s.truth.mean()[k] - target[k]).abs() < 10e-9,
            "axis {k}\n{}",
            s.report
        );
    }
}

#[test]
fn grid_task_visits_75_positions_with_smaller_currents_for_the_optimal_allocation() {
    crate::common::init();
    // 001 IV.B, shortened holds (0.5 s) in the ideal-measurement mode.
    let mut a = args(0.5, 9);
    a.task = magservo::servo_cmd::Task::Grid;
    let s = run(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let methods = s.json["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 2);
    let rows = |m: usize| methods[m]["windows"].as_array().unwrap().clone();
    let (opt, con) = (rows(0), rows(1));
    assert_eq!(opt.len(), 75);
    for (a, b) in opt.iter().zip(&con) {
        let norm = |r: &serde_json::Value| r["mean_current_norm_a"].as_f64().unwrap();
        assert!(norm(a) < norm(b), "{a} vs {b}");
        for k in 0..3 {
            // Steady state: within a few nm of the target (the Brownian std is ~23 nm and each
            // window has ~560 correlated samples).
            assert!(a["mean_error_nm"][k].as_f64().unwrap().abs() < 6.0, "{a}");
        }
    }
    assert_eq!(s.json["optimal_smaller_currents"], 75);
}

#[test]
fn circles_task_tracks_with_the_pi_law() {
    crate::common::init();
    // 001 IV.C: the first 40 µm circle (the schedule capped at 40 s), PI law.
    let mut a = args(40.0, 10);
    a.task = magservo::servo_cmd::Task::Circles;
    let s = run(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert!(s.report.contains("PI with T_i"), "{}", s.report);
    let opt = s.json["methods"][0]["windows"].as_array().unwrap().clone();
    assert_eq!(opt.len(), 1, "{}", s.report);
    let w = &opt[0];
    let axis = |key: &str| -> Vec<f64> {
        w[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    assert!(
        axis("mean_error_nm").iter().all(|e| e.abs() < 3.0),
        "{}",
        s.report
    );
    assert!(axis("std_nm").iter().all(|&e| e < 40.0), "{}", s.report);
}

#[test]
fn indent_task_controls_the_interaction_force_at_1_10_and_100_hz() {
    crate::common::init();
    // 000 IV.D on the twin's cell (ideal measurement, 2.3 nm z noise): one second of cycles at
    // each frequency, 1606 samples each.
    let mut a = args(1.0, 1);
    a.task = magservo::servo_cmd::Task::Indent;
    let s = run(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    let runs = s.json["runs"].as_array().unwrap().clone();
    assert_eq!(runs.len(), 3, "{}", s.report);
    let get = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    for r in &runs {
        assert_eq!(r["completed"], true, "{}", s.report);
        assert!(
            r["contact_detection_ticks"].as_u64().is_some(),
            "{}",
            s.report
        );
        // The cell is indented by 20.5 pN: Hertz gives 62 nm (module `cell`), plus the
        // Kelvin-Voigt lag and the thermal excursions.
        let d = get(r, "max_deformation_nm");
        assert!((55.0..80.0).contains(&d), "deformation {d}\n{}", s.report);
    }
    let (one, ten, hundred) = (&runs[0], &runs[1], &runs[2]);
    // 000 IV.D: "about 0.1 pN" at all three frequencies (measured over seeds 1-8: 0.086-0.093,
    // 0.087-0.096 and 0.091-0.098 pN at 1, 10 and 100 Hz; seed 1 0.088, 0.091, 0.097; without
    // the gain profile 10 and 100 Hz were 0.095-0.097 and 0.097-0.124 over seeds 1-4), and the
    // issue's goal that the deterministic component follows f_Id: mean below 0.02 pN at every
    // frequency (measured -0.000..0.001, -0.000..0.001 and 0.002-0.004 pN over seeds 1-4;
    // without the estimator's force offset state 0.015-0.021 and 0.021-0.032 at 10 and 100 Hz).
    for r in [one, ten, hundred] {
        assert!(get(r, "force_error_std_pn") <= 0.1, "{}", s.report);
        assert!(get(r, "force_error_mean_pn").abs() < 0.02, "{}", s.report);
    }
    // 000 Fig.13: the gain estimate follows the cycle, "with a delay of two steps" at 100 Hz.
    // Measured over seeds 1-8: lag -0.0..0.1 ticks at 100 Hz and -0.5..2.5 at 10 Hz (seed 1
    // 2.2), swing 0.92-1.12 and 0.75-1.05 of the true gain's. Bounds: the paper's two ticks
    // at 100 Hz (-1 for the phase estimate's noise), three at 10 Hz, where the phase of 160
    // ticks per cycle reads the level's noise too; the swing within 30-40 % (the level is a
    // noisy average of the a_z samples). Without the profile the swing was 0.05-0.06 at 100 Hz.
    for (r, lags) in [(ten, -1.0..=3.0), (hundred, -1.0..=2.0)] {
        let (lag, swing) = (get(r, "gain_lag_ticks"), get(r, "gain_swing_ratio"));
        assert!(
            lags.contains(&lag) && (0.7..1.4).contains(&swing),
            "lag {lag}, swing {swing}\n{}",
            s.report
        );
    }
    // The gain estimate falls as the deformation grows (1 Hz: quasi-static).
    assert!(
        get(one, "gain_deep_m_per_n") < 0.8 * get(one, "gain_shallow_m_per_n"),
        "{}",
        s.report
    );
    assert!(
        get(one, "true_gain_deep_m_per_n") < 0.5 * get(one, "true_gain_shallow_m_per_n"),
        "{}",
        s.report
    );
}

#[test]
fn servo_args_default_is_the_empty_command_line() {
    crate::common::init();
    let d = ServoArgs::default();
    assert_eq!(d.task, magservo::servo_cmd::Task::Hold);
    assert_eq!((d.seed.value, d.record_frame_every), (1, 16));
    assert_eq!(d.gain_exponent, 1.0 / 3.0);
    assert!(d.seconds.is_none() && d.rig.file.is_none() && !d.live);
}

#[test]
fn gain_exponent_option_takes_0_to_1_and_names_the_bad_value() {
    crate::common::init();
    use magservo::servo_cmd::parse_gain_exponent;
    assert_eq!(parse_gain_exponent("0.5"), Ok(0.5));
    assert_eq!(parse_gain_exponent("0"), Ok(0.0));
    for bad in ["1.5", "-0.1", "NaN", "x"] {
        let e = parse_gain_exponent(bad).unwrap_err();
        assert!(e.contains(bad), "{bad}: {e}");
    }
}

#[test]
fn realtime_live_run_reports_its_deadlines() {
    crate::common::init();
    let mut a = args(0.01, 1);
    (a.live, a.realtime, a.json) = (true, true, true);
    let s = run(&a).unwrap();
    assert!(s.exit_ok, "{}", s.report);
    assert!(s.report.contains("realtime at 1606 Hz"), "{}", s.report);
    let r = &s.json["realtime"];
    let frames = r["frames"].as_u64().unwrap();
    // The camera delivers every tick's frame (one more may be in flight at the end).
    assert!(
        frames >= s.ticks && frames <= s.ticks + 2,
        "{r} vs {} ticks",
        s.ticks
    );
    assert!(r["missed_deadlines"].as_u64().unwrap() < frames);
    assert!(r["max_lateness_s"].as_f64().unwrap() >= 0.0);
    // Without --live the flag is a usage error (clap: `requires`).
    let (code, _, err) = common::magservo_status(&["servo", "--realtime"]);
    assert_eq!(code, 1, "{err}");
}
