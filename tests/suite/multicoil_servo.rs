//! The multi-coil rig's 25 Hz two-robot servo of 002 III.B on its twin (`servo --task
//! great-circles | vortex | letters`, whole runs) and its stereo colour cameras
//! (`generate stereo`, `track-stereo`).

use magservo::chain::ControlChain;
use magservo::multicoil_rig::MulticoilRig;
use magservo::multicoil_servo::{
    self, Exposure, IdealPositions, RobotMeasurement, TwinExposures, TwoRobotControl,
};
use magservo::runtime::{run_lockstep, Ending, Estimator};
use magservo_actuation::multicoil::allocation::MulticoilAllocation;
use magservo_actuation::Fault;
use magservo_servo::trajectory::Experiment;
use magservo_servo::two_robot::MultiRobotServo;
use magservo_sim::multicoil::MulticoilHandle;
use magservo_sim::stereo::{batmag_cameras, DyedSphere, Look, StereoTwin, DYES};
use magservo_vision::colour::ColourClass;
use magservo_vision::stereo_track::{track_pair, StereoSettings};
use nalgebra::Vector3;

/// Run `cmd`; its output, after asserting that it succeeded (stderr in the message).
fn succeeds(cmd: &mut std::process::Command) -> std::process::Output {
    let out = cmd.output().expect("the binary starts");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// 002 IV's three experiments run whole on `rig` (seed 1), each asserted to end without a
/// fault.
fn whole_experiments(
    rig: &MulticoilRig,
) -> Vec<(Experiment, multicoil_servo::MulticoilServoSummary)> {
    [
        Experiment::GreatCircles,
        Experiment::Vortex,
        Experiment::Letters,
    ]
    .into_iter()
    .map(|task| {
        let s = multicoil_servo::run(rig, task, None, 1, None, None).expect("the run starts");
        assert_eq!(s.fault, None, "{task:?}");
        (task, s)
    })
    .collect()
}

#[test]
fn each_experiment_completes_within_microns_at_002s_speeds_inside_the_limits() {
    crate::common::init();
    // 002 IV's three experiments, whole (great circles 94 s, vortex 180 s, letters 46 s of
    // servo time; a few seconds to run). The ideal measurement's noise is 5 µm per axis
    // (8.7 µm in 3-D); the loop (ωT = 0.2, observer pole 0.5) passes about a third of it, and
    // each path's start from rest at full speed adds up to vτ = 21 µm for a few ticks:
    // 3.4–3.8 µm RMS measured, bound 10 µm (the goal: ≤ 30 µm; 002: 71–97 µm).
    let mut rig = MulticoilRig::default();
    rig.servo.measurement = magservo::rig::Measurement::Ideal;
    for (task, s) in whole_experiments(&rig) {
        for (j, r) in s.robots.iter().enumerate() {
            assert!(r.error_rms_um < 10.0, "{task:?} robot {}: {r:?}", j + 1);
            assert!(r.error_max_um < 30.0, "{task:?} robot {}: {r:?}", j + 1);
            assert!((r.measurement_rms_um - 8.7).abs() < 1.5, "{r:?}");
        }
        // At 002's speeds: 209 µm/s on the great circles, 122 µm/s on the vortex (measured
        // 210, 210 and 125 µm/s along the true positions after the approach).
        let speeds: Vec<f64> = s.robots.iter().map(|r| r.mean_speed_um_per_s).collect();
        match task {
            Experiment::GreatCircles => {
                assert!(
                    speeds.iter().all(|v| (v / 209.0 - 1.0).abs() < 0.05),
                    "{speeds:?}"
                )
            }
            Experiment::Vortex => assert!((speeds[1] / 122.0 - 1.0).abs() < 0.05, "{speeds:?}"),
            Experiment::Letters => assert!(speeds.iter().all(|&v| v > 100.0), "{speeds:?}"),
        }
        assert!(s.peak_current_a <= rig.coils.current_limit_a, "{s:?}");
        assert!(s.peak_temperature_c >= s.coolant_c && s.peak_temperature_c < 60.0);
    }
}

/// The ideal measurement until `lost_from`, then lost tracking.
struct LosesTrack {
    inner: IdealPositions,
    lost_from: u64,
}

impl Estimator<Exposure> for LosesTrack {
    type Estimate = Vec<RobotMeasurement>;
    fn estimate(&mut self, e: &Exposure) -> Result<Vec<RobotMeasurement>, Fault> {
        if e.index >= self.lost_from {
            return Err(Fault::LostTracking {
                tick: e.index,
                reason: "robot 2 not seen by camera 1".into(),
            });
        }
        self.inner.estimate(e)
    }
}

#[test]
fn a_lost_robot_puts_every_coil_to_zero_and_stops_the_run() {
    crate::common::init();
    let rig = MulticoilRig::default();
    let designs = multicoil_servo::designs(&rig, Experiment::GreatCircles).unwrap();
    let servo = MultiRobotServo::new(designs, 0.04, 4.0).unwrap();
    let start = [servo.path_at(0, 0.0), servo.path_at(1, 0.0)];
    let handle = MulticoilHandle::new(rig.twin(start).unwrap(), 0.04, 0.02).unwrap();
    let model = rig.field_model(None).unwrap();
    let alloc = MulticoilAllocation::new(model, vec![rig.k_mag(0), rig.k_mag(1)], 2.5);
    let mut chain = ControlChain::new(TwoRobotControl { servo }, alloc, 2.5);
    let mut est = LosesTrack {
        inner: IdealPositions {
            noise_m: 5e-6,
            rng: magservo_datasets::beads::seeded_rng(2),
        },
        lost_from: 20,
    };
    let mut commands = Vec::new();
    let mut sink = |_: &Exposure, rec: &magservo::chain::TickRecord<_, _>| {
        commands.push(rec.command().values.clone());
        Ok(())
    };
    let ending = run_lockstep(
        &mut TwinExposures::new(handle.clone()),
        &mut handle.clone(),
        &mut est,
        &mut chain,
        100,
        &mut sink,
    )
    .unwrap();
    let Ending::Fault(f) = ending else {
        panic!("{ending:?}")
    };
    assert!(f.contains("tick 20") && f.contains("robot 2"), "{f}");
    assert_eq!(commands.len(), 21);
    // Holding both robots needs current before the loss, none at it.
    assert!(
        commands[19].iter().any(|i| i.abs() > 0.1),
        "{:?}",
        commands[19]
    );
    assert!(commands[20].iter().all(|&i| i == 0.0), "{:?}", commands[20]);
    assert!(handle
        .lock()
        .twin
        .coils
        .currents_a()
        .iter()
        .all(|&i| i == 0.0));
    // The robots, unpowered, sink (weight less buoyancy, Stokes drag) from where they were.
    let z = handle.lock().twin.spheres[0].pos_m.z;
    assert!(z <= start[0].z + 1e-4, "{z} {:?}", Vector3::from(start[0]));
}

/// `track-stereo` on `dir`'s `stereo.toml`, `left/` and `right/` into `out`, with `extra`.
fn track_stereo(
    dir: &std::path::Path,
    out: &std::path::Path,
    extra: &[&std::ffi::OsStr],
) -> std::process::Output {
    succeeds(
        crate::common::command()
            .arg("track-stereo")
            .arg("--cameras")
            .arg(dir.join("stereo.toml"))
            .arg("--left")
            .arg(dir.join("left"))
            .arg("--right")
            .arg(dir.join("right"))
            .arg("--out")
            .arg(out)
            .args(extra),
    )
}

#[test]
fn servo_runs_the_multicoil_tasks_from_the_command_line_and_refuses_mixed_rigs() {
    crate::common::init();
    let out = succeeds(crate::common::command().args([
        "servo",
        "--task",
        "vortex",
        "--seconds",
        "2",
        "--json",
    ]));
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["task"], "vortex");
    assert_eq!(j["ticks"], 50);
    assert!(
        j["robots"][1]["error_rms_um"].as_f64().unwrap() < 30.0,
        "{j}"
    );
    // --out and its figures (002 Fig. 6).
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("v.csv");
    succeeds(
        crate::common::command()
            .args(["servo", "--task", "vortex", "--seconds", "5", "--out"])
            .arg(&csv),
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 1 + 125);
    assert!(text.starts_with("tick,t_s,r1_path_x_m,"), "{}", &text[..80]);
    succeeds(crate::common::command().arg("report").arg(&csv));
    for f in ["paths.png", "errors.png", "currents.png"] {
        assert!(
            std::fs::metadata(dir.path().join(f)).unwrap().len() > 1000,
            "{f}"
        );
    }
    let hex = concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/hexapole.toml");
    let out = crate::common::command()
        .args(["servo", "--task", "letters", "--rig", hex])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("multicoil") && err.contains("hexapole.toml"),
        "{err}"
    );
    let bat = concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/batmag.toml");
    let out = crate::common::command()
        .args(["servo", "--rig", bat])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("great-circles"),
        "{err}"
    );
    // A hexapole-only option is refused, naming it.
    let out = crate::common::command()
        .args(["servo", "--task", "vortex", "--gain", "5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--gain is not available on a multicoil rig"),
        "{err}"
    );
    // --rerun runs on this rig in a binary with the `rerun` feature (checked by .ci/run with
    // `rerun rrd verify`); without it the error says how to build one.
    if !cfg!(feature = "rerun") {
        let out = crate::common::command()
            .args(["servo", "--task", "vortex", "--rerun", "run.rrd"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("`rerun` feature"),
            "{err}"
        );
    }
}

#[test]
fn the_threaded_servo_equals_lock_step_and_keeps_25_hz_on_the_wall_clock() {
    crate::common::init();
    // Threaded and paced by the pipeline, the image path gives lock-step's ticks exactly: each
    // exposure waits for the last one's command, and carries its own truth to the recorder.
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, live: &[&str]| {
        let csv = dir.path().join(name);
        let out = succeeds(
            crate::common::command()
                .args(["servo", "--task", "letters", "--seconds", "2", "--json"])
                .args(live)
                .arg("--out")
                .arg(&csv),
        );
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (std::fs::read_to_string(&csv).unwrap(), j)
    };
    let (lock_step, j0) = run("lock.csv", &[]);
    let (threaded, j1) = run("live.csv", &["--live"]);
    assert_eq!(lock_step.lines().count(), 1 + 50);
    assert!(
        lock_step == threaded,
        "threaded ticks differ from lock-step"
    );
    assert!(j0["threaded"].is_null(), "{j0}");
    let stages: Vec<&str> = j1["threaded"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(stages, ["camera", "tracker", "control", "coils"]);
    assert!(j1["threaded"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["count"] == 50));
    // On the wall clock: 25 frames in (at least) 1 s, counted; the figures stay in microns.
    let started = std::time::Instant::now();
    let out = succeeds(crate::common::command().args([
        "servo",
        "--task",
        "great-circles",
        "--seconds",
        "1",
        "--measurement",
        "ideal",
        "--live",
        "--realtime",
        "--json",
    ]));
    assert!(started.elapsed().as_secs_f64() > 0.96);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rt = &j["threaded"]["realtime"];
    assert_eq!(rt["frames"], 25, "{j}");
    assert!(rt["missed_deadlines"].as_u64().is_some(), "{rt}");
    assert_eq!(j["ticks"], 25);
    assert!(j["fault"].is_null(), "{j}");
}

#[test]
fn generated_stereo_scenes_track_within_10_um_and_write_the_columns() {
    crate::common::init();
    // Two frame pairs of the twin's 2048² cameras (27 µm/px), robots anywhere in ±3 mm. The
    // pipeline (HSV blob, the circle of its sub-pixel outline, undistortion, refined DLT)
    // measures 0.3–0.4 µm rms on such scenes (20 frames, seed 3), at most 1.6 µm in a frame
    // over 40 frames (these two: 0.16–0.24 µm); the blob centroid measured 4–5 µm rms. The
    // bound, 2 µm, is a fifth of the 10 µm goal and fails with the centroid.
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("s");
    let out = crate::common::command()
        .args([
            "generate", "stereo", "--frames", "2", "--seed", "5", "--out",
        ])
        .arg(&scenes)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // track-stereo on the scenes into `out`, with `extra` options; the CSV's text.
    let track = |out: &str, extra: &[&std::ffi::OsStr]| {
        let out = dir.path().join(out);
        let _ = track_stereo(&scenes, &out, extra);
        std::fs::read_to_string(&out).unwrap()
    };
    let text = track("pos.csv", &["--world".as_ref()]);
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("frame,robot,x_m,y_m,z_m,reproj_px,lost,occluded")
    );
    let truth = std::fs::read_to_string(scenes.join("truth.csv")).unwrap();
    let truth: Vec<Vec<String>> = truth
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let mut n = 0;
    for (row, t) in lines.zip(&truth) {
        let c: Vec<&str> = row.split(',').collect();
        assert_eq!((c[0], c[1]), (t[0].as_str(), t[1].as_str()));
        if t[8] == "1" {
            continue; // the silhouettes overlap in a view
        }
        assert_eq!((c[6], c[7]), ("0", "0"), "{row}");
        // --world: the rig frame, truth's rig_x_m.. columns.
        let e: f64 = (0..3)
            .map(|a| (c[2 + a].parse::<f64>().unwrap() - t[5 + a].parse::<f64>().unwrap()).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(e < 2e-6, "{row} vs {t:?}: {e}");
        assert!(c[5].parse::<f64>().unwrap() < 0.5, "{row}");
        n += 1;
    }
    assert!(n >= 3, "{n}");
    // --json with --truth: the same errors, per robot, in camera 1's frame.
    let truth_csv = scenes.join("truth.csv");
    let out = track_stereo(
        &scenes,
        &dir.path().join("j.csv"),
        &["--truth".as_ref(), truth_csv.as_os_str(), "--json".as_ref()],
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["frames"], 2, "{j}");
    for r in j["robots"].as_array().unwrap() {
        assert_eq!(r["lost"], 0, "{j}");
        let frames =
            r["unoccluded_frames"].as_u64().unwrap() + r["occluded_frames"].as_u64().unwrap();
        assert_eq!(frames, 2, "{j}");
        for key in ["error_rms_um", "occluded_error_rms_um"] {
            assert!(r[key].as_f64().unwrap() < 10.0, "{key}: {j}");
        }
    }
    // --centroid: 002's blob centroids, pulled towards the light, measure several times the
    // outline circles' error (4–5 against 0.3–0.4 µm rms over 20 frames).
    let out = track_stereo(
        &scenes,
        &dir.path().join("c.csv"),
        &[
            "--truth".as_ref(),
            truth_csv.as_os_str(),
            "--json".as_ref(),
            "--centroid".as_ref(),
        ],
    );
    let c: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (r, rc) in j["robots"]
        .as_array()
        .unwrap()
        .iter()
        .zip(c["robots"].as_array().unwrap())
    {
        let (e, ec) = (
            r["error_rms_um"].as_f64().unwrap(),
            rc["error_rms_um"].as_f64().unwrap(),
        );
        assert!(ec > 2.0 && ec > 3.0 * e, "centroid {ec} µm, outline {e} µm");
    }
    // The rig file's colours: robot 2 given a green range is not seen in any frame.
    let rig = dir.path().join("green.toml");
    std::fs::write(
        &rig,
        "rig = \"multicoil\"\n[cameras]\nhsv = [\"340:35,0.45:1,0.08:1\", \"100:140,0.45:1,0.08:1\"]\n",
    )
    .unwrap();
    let text = track("green.csv", &["--rig".as_ref(), rig.as_os_str()]);
    let robot2: Vec<&str> = text
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("2"))
        .collect();
    assert_eq!(robot2.len(), 2);
    assert!(
        robot2.iter().all(|l| l.split(',').nth(6) == Some("1")),
        "{text}"
    );
    // Videos need the `opencv` feature (.ci/run tracks generated videos with it); without
    // it both ends refuse them, naming the option, before anything is written.
    if !cfg!(feature = "opencv") {
        let v = dir.path().join("v");
        let out = crate::common::command()
            .args(["generate", "stereo", "--frames", "1", "--video", "--out"])
            .arg(&v)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("--video needs the `opencv` feature"),
            "{err}"
        );
        assert!(!v.exists());
        let out = crate::common::command()
            .arg("track-stereo")
            .arg("--cameras")
            .arg(scenes.join("stereo.toml"))
            .arg("--left")
            .arg(scenes.join("left.avi"))
            .arg("--right")
            .arg(scenes.join("right"))
            .arg("--out")
            .arg(dir.path().join("v.csv"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("--left") && err.contains("`opencv` feature"),
            "{err}"
        );
    }
}

#[test]
fn hot_coils_derate_the_current_and_overheated_ones_stop_the_run() {
    crate::common::init();
    // 002 II.B: the limit falls linearly from 100 °C to zero at 120 °C. Coils starting at
    // 110 °C allow 1.25 A (rising as the water cooling brings them down: the figure allows
    // 10% for the first seconds' cooling); at 125 °C the first tick is a thermal stop.
    let mut rig = MulticoilRig::default();
    rig.servo.coil_start_c = Some(110.0);
    let s = multicoil_servo::run(&rig, Experiment::Vortex, Some(3.0), 1, None, None).unwrap();
    assert_eq!(s.fault, None);
    assert!(
        s.peak_current_a > 0.5 && s.peak_current_a <= 1.25 * 1.1,
        "{s:?}"
    );
    rig.servo.coil_start_c = Some(125.0);
    let s = multicoil_servo::run(&rig, Experiment::Vortex, Some(3.0), 1, None, None).unwrap();
    let f = s.fault.unwrap_or_default();
    assert!(f.contains("thermal stop") && f.contains("tick 0"), "{f}");
    assert_eq!(s.peak_current_a, 0.0);
    assert_eq!(s.ticks, 1);
}

#[test]
fn the_image_path_servo_tracks_robot_1_behind_robot_2_within_microns() {
    crate::common::init();
    // `letters`, first 10 s (approach 4 s): both robots at z = 1.5 mm, robot 2 (x = +1 mm)
    // in front of robot 1 (x = −3 mm) in camera 1, which then sees robot 1 only around it.
    // Measured (seed 1): robot 1 occluded in 208 ticks, measured there 4.8 µm rms (outline
    // circle in camera 1); unoccluded 4.4–5.0 µm rms; path errors 3.8 and 5.5 µm RMS. Bounds:
    // the goals (tracking ≤ 10 µm, occluded ≤ 25 µm; the servo's error well under
    // 30 µm: 10 µm), and one whole-frame search only (the first exposure): every later
    // exposure found both robots in their windows.
    let rig = MulticoilRig::default();
    assert_eq!(rig.servo.measurement, magservo::rig::Measurement::Image);
    let s = multicoil_servo::run(&rig, Experiment::Letters, Some(10.0), 1, None, None).unwrap();
    assert_eq!(s.fault, None);
    let r1 = &s.robots[0];
    assert!(r1.occluded_ticks > 100, "{r1:?}");
    assert!(r1.occluded_measurement_rms_um < 25.0, "{r1:?}");
    for r in &s.robots {
        assert!(
            r.measurement_rms_um < 10.0 && r.error_rms_um < 10.0,
            "{r:?}"
        );
        assert_eq!(r.whole_frame_searches, 1, "{r:?}");
    }
    assert_eq!(s.robots[1].occluded_ticks, 0);
    assert!(s.peak_current_a <= rig.coils.current_limit_a);
}

#[test]
fn the_image_path_servo_coasts_a_robot_wholly_hidden_in_one_view_within_microns() {
    crate::common::init();
    // `vortex`, first 100 s: from t ≈ 90.8 s robot 2 passes wholly behind robot 1 in camera
    // 2 for about 4 s (twice, one visible tick between), moving at 122 µm/s along camera 1's
    // ray, so its depth is unmeasured and the observer coasts on its model. Measured (seed
    // 1): path errors 0.3 and 0.8 µm RMS, robot 2's max 10.6 µm; its measurement over its
    // 504 occluded ticks (depth from the prediction where wholly hidden) 7.1 µm rms. With the
    // observer's fixed gains its error reached 507 µm and robot 1's 424 µm (saturated
    // coils). Bounds: the 25 µm for a hidden robot on the path error's max and the
    // occluded measurement, 10 µm on the RMS.
    let rig = MulticoilRig::default();
    let s = multicoil_servo::run(&rig, Experiment::Vortex, Some(100.0), 1, None, None).unwrap();
    assert_eq!(s.fault, None);
    let r2 = &s.robots[1];
    assert!(r2.occluded_ticks > 200, "{r2:?}");
    assert!(r2.occluded_measurement_rms_um < 25.0, "{r2:?}");
    for r in &s.robots {
        assert!(r.error_rms_um < 10.0 && r.error_max_um < 25.0, "{r:?}");
    }
    assert!(s.peak_current_a <= rig.coils.current_limit_a);
}

#[test]
#[ignore = "the three whole experiments on the image path: about 70 s in release"]
fn each_experiment_completes_on_the_image_path_within_microns() {
    crate::common::init();
    // Measured (seed 1, `servo --task ...`): path errors 0.3–1.2 µm RMS (max 13.7),
    // measurement 0.3–0.9 µm rms, occluded 0.3–7.1 µm rms (letters: robot 1 in 310 ticks;
    // vortex: 294 and 504 ticks, robot 2 wholly hidden in camera 2 for about 4 s twice).
    // Bounds: the goals as in the short test above.
    let rig = MulticoilRig::default();
    for (task, s) in whole_experiments(&rig) {
        for r in &s.robots {
            assert!(
                r.error_rms_um < 10.0 && r.measurement_rms_um < 10.0,
                "{task:?} {r:?}"
            );
            assert!(r.occluded_measurement_rms_um < 25.0, "{task:?} {r:?}");
        }
        assert!(s.peak_current_a <= rig.coils.current_limit_a, "{task:?}");
    }
}

/// Robot 1 (350 µm) at `p1` and robot 2 (250 µm) at `p2` (m) in the twin's two cameras'
/// frames, tracked with the default settings from `predicted`.
fn track_scene(
    p1: Vector3<f64>,
    p2: Vector3<f64>,
    predicted: Option<&[Vector3<f64>]>,
) -> Vec<magservo_vision::stereo_track::StereoFix> {
    let cams = batmag_cameras();
    let mut twin = StereoTwin::new(cams, Look::default(), 10.0);
    let spheres = [(p1, 350e-6), (p2, 250e-6)].map(|(c, r)| DyedSphere {
        centre_m: c,
        radius_m: r,
        albedo: if r > 300e-6 { DYES[0] } else { DYES[1] },
    });
    let mut rng = magservo_datasets::beads::seeded_rng(11);
    let frames = twin.expose(&spheres, &mut rng);
    let classes: Vec<ColourClass> = magservo::stereo_cmd::default_ranges()
        .iter()
        .map(|r| ColourClass::new(*r))
        .collect();
    let settings = StereoSettings::default();
    track_pair(
        &cams,
        [&frames[0], &frames[1]],
        &classes,
        None,
        predicted,
        &settings,
    )
    .expect("RGB frames of the twin")
}

#[test]
fn a_robot_partly_or_wholly_behind_the_other_is_flagged_and_measured_or_lost() {
    crate::common::init();
    let um = |v: Vector3<f64>| v * 1e6;
    // Partly: robot 1 behind robot 2 in camera 1 (which looks along −x), 0.35 mm lower.
    // Its sub-pixel outline circle there (radius from camera 2's) measures it within a few µm
    // (0.4 µm; 4.7 µm with the threshold's outline and camera 2's blob centroid); the plain
    // centroid of the visible part is 1.9 px (52 µm) off. Robot 2 measures 1.5 µm.
    let (p1, p2) = (
        Vector3::new(-3e-3, 0.03e-3, 1.15e-3),
        Vector3::new(1.4e-3, 0.0, 1.497e-3),
    );
    let fixes = track_scene(p1, p2, None);
    assert!(
        fixes[0].occluded && !fixes[0].from_prediction(),
        "{:?}",
        fixes[0]
    );
    assert!(!fixes[1].occluded);
    for (f, p) in fixes.iter().zip([p1, p2]) {
        let e = um(f.pos_m.unwrap() - p);
        assert!(e.norm() < 3.0, "{e:?}");
    }
    // Wholly: robot 2 right behind robot 1 in camera 1. Camera 2 sees x and z; its depth,
    // y, is the prediction's (here 30 µm off in y, 50 µm in x and z, which camera 2 fixes).
    let (p1, p2) = (
        Vector3::new(1e-3, 0.0, 0.2e-3),
        Vector3::new(-1e-3, 0.01e-3, 0.21e-3),
    );
    let predicted = [p1, p2 + Vector3::new(50e-6, 30e-6, -50e-6)];
    let fixes = track_scene(p1, p2, Some(&predicted));
    assert!(fixes[1].blobs[0].is_none() && fixes[1].occluded && fixes[1].from_prediction());
    let e = um(fixes[1].pos_m.unwrap() - p2);
    assert!(
        e.x.abs() < 8.0 && e.z.abs() < 8.0 && (e.y - 30.0).abs() < 8.0,
        "{e:?}"
    );
    assert!(um(fixes[0].pos_m.unwrap() - p1).norm() < 10.0);
    // Without a prediction there is nothing to place it by: lost, not guessed.
    let fixes = track_scene(p1, p2, None);
    assert_eq!(fixes[1].pos_m, None);
}

#[test]
fn the_servo_tracks_with_a_stereo_camera_file_holding_the_rig_frame() {
    crate::common::init();
    // `[cameras] file`: the twin's cameras written as `generate stereo` writes them (camera 1's
    // frame, camera 2 relative to it, the rig frame in [world]) are the twin's cameras again.
    let dir = tempfile::tempdir().unwrap();
    let cams = batmag_cameras();
    let file = magservo::stereo_cmd::StereoFile::of_rig_cameras(&cams);
    std::fs::write(
        dir.path().join("stereo.toml"),
        toml::to_string(&file).unwrap(),
    )
    .unwrap();
    let mut rig = MulticoilRig {
        dir: dir.path().to_path_buf(),
        ..MulticoilRig::default()
    };
    rig.cameras.file = "stereo.toml".into();
    let back = rig.stereo_cameras().unwrap();
    for (a, b) in back.iter().zip(&cams) {
        assert!((a.r - b.r).norm() < 1e-12 && (a.t - b.t).norm() < 1e-12);
        assert_eq!(a.intrinsics, b.intrinsics);
    }
    let s = multicoil_servo::run(&rig, Experiment::GreatCircles, Some(5.0), 1, None, None).unwrap();
    assert_eq!(s.fault, None);
    assert!(
        s.robots.iter().all(|r| r.measurement_rms_um < 10.0),
        "{s:?}"
    );
    // Without the rig frame the servo cannot use it, and says which file and key.
    let mut bare = file.clone();
    bare.world = None;
    std::fs::write(
        dir.path().join("bare.toml"),
        toml::to_string(&bare).unwrap(),
    )
    .unwrap();
    rig.cameras.file = "bare.toml".into();
    let e = format!("{:#}", rig.stereo_cameras().unwrap_err());
    assert!(e.contains("bare.toml") && e.contains("[world]"), "{e}");
}

#[test]
fn a_recording_reruns_from_its_rig_file_and_its_frames_track_again() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    succeeds(
        crate::common::command()
            .args(["servo", "--task", "letters", "--seconds", "2"])
            .args(["--record-frame-every", "10", "--record"])
            .arg(&rec),
    );
    let ticks = std::fs::read_to_string(rec.join("ticks.csv")).unwrap();
    assert_eq!(ticks.lines().count(), 1 + 50);
    let rig = std::fs::read_to_string(rec.join("rig.toml")).unwrap();
    assert!(
        rig.starts_with("# record_frame_every = 10\n# seed = 1\n# task = letters\n"),
        "{rig}"
    );
    let names = |side: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(rec.join(side))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let want: Vec<String> = (0..5).map(|k| format!("frame_{:06}.png", 10 * k)).collect();
    assert_eq!(names("left"), want);
    assert_eq!(names("right"), want);
    // A second recording into the same directory would mix its frames with these: refused,
    // before anything is overwritten.
    let out = crate::common::command()
        .args(["servo", "--task", "letters", "--seconds", "1", "--record"])
        .arg(&rec)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("left/ is not empty"),
        "{err}"
    );
    assert!(std::fs::read_to_string(rec.join("ticks.csv")).unwrap() == ticks);
    // The rig file (with the built-in field model written beside it) runs the same ticks.
    let again = dir.path().join("again.csv");
    succeeds(
        crate::common::command()
            .args(["servo", "--task", "letters", "--seconds", "2", "--rig"])
            .arg(rec.join("rig.toml"))
            .arg("--out")
            .arg(&again),
    );
    assert!(std::fs::read_to_string(&again).unwrap() == ticks);
    // The recorded frames track again, against the recorded truth, within the 10 µm.
    let pos = dir.path().join("pos.csv");
    let _ = track_stereo(&rec, &pos, &[]);
    let rows = |p: &std::path::Path| -> Vec<Vec<String>> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(String::from).collect())
            .collect()
    };
    let (tracked, truth) = (rows(&pos), rows(&rec.join("truth.csv")));
    assert_eq!(tracked.len(), 10);
    assert_eq!(truth.len(), 10);
    for (t, w) in tracked.iter().zip(&truth) {
        assert_eq!(t[..2], w[..2], "frame and robot");
        let xyz =
            |r: &[String]| -> Vec<f64> { r[2..5].iter().map(|v| v.parse().unwrap()).collect() };
        let d: f64 = xyz(t)
            .iter()
            .zip(xyz(w))
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d < 10e-6, "frame {} robot {}: {d} m off", t[0], t[1]);
    }
}
