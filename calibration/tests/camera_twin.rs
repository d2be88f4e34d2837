//! Camera and stereo calibration (OpenCV) recover the stereo twin's cameras from rendered
//! chessboards (issue 17's goals: focal lengths within 0.5%, reprojection RMS ≤ 0.1 px, the
//! stereo rotation within 0.3°). Feature `opencv` (`cargo test -p magservo-calibration
//! --features opencv`).
#![cfg(feature = "opencv")]
#![allow(clippy::unwrap_used)]

use magservo_calibration::camera_cal::opencv_cal::{
    board_pose, calibrate_camera, calibrate_camera_fixing, calibrate_stereo, find_corners,
};
use magservo_calibration::camera_cal::{Board, FixedIntrinsics};
use magservo_sim::chessboard::{poses_between, poses_facing, render_board, BoardLook, Chessboard};
use magservo_sim::stereo::batmag_cameras;
use magservo_vision::stereo::{projection, triangulate_refined};
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::SeedableRng;

#[test]
fn rendered_boards_recover_the_twin_cameras_and_their_pose() {
    let cams = batmag_cameras();
    let board = Board::parse("9x6", 2.5e-3).unwrap();
    let cb = Chessboard::new(9, 6, 2.5e-3).unwrap();
    let look = BoardLook::default();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
    // Per camera: 10 poses tilted up to 40° towards it, plus the 5 pairs both see.
    let pairs = poses_between(&cb, &cams, 5, 15.0, 3e-3, &mut rng);
    let mut pair_corners = Vec::new();
    for p in &pairs {
        let c: Vec<_> = cams
            .iter()
            .map(|cam| {
                let img = render_board(cam, &cb, p, &look, &mut rng);
                find_corners(&img, &board).unwrap().expect("board found")
            })
            .collect();
        // The normalised order labels the same physical corner in both views: corner 0
        // reprojects from the pose onto both detections.
        let x0 = p.corners_rig(&cb)[0];
        for (cam, pts) in cams.iter().zip(&c) {
            let q = cam.project(&x0).unwrap();
            assert!(
                (q[0] - pts[0][0]).hypot(q[1] - pts[0][1]) < 0.5,
                "{q:?} {:?}",
                pts[0]
            );
        }
        pair_corners.push((c[0].clone(), c[1].clone()));
    }
    let mut fitted = Vec::new();
    for (k, cam) in cams.iter().enumerate() {
        let mut views: Vec<Vec<[f64; 2]>> = poses_facing(&cb, cam, 10, 40.0, 3e-3, &mut rng)
            .iter()
            .map(|p| {
                let img = render_board(cam, &cb, p, &look, &mut rng);
                find_corners(&img, &board).unwrap().expect("board found")
            })
            .collect();
        views.extend(
            pair_corners
                .iter()
                .map(|p| if k == 0 { p.0.clone() } else { p.1.clone() }),
        );
        let cal = calibrate_camera(&views, &board, 2048, 2048).unwrap();
        let (got, want) = (&cal.intrinsics, &cam.intrinsics);
        eprintln!(
            "camera {}: fx {:+.3}% fy {:+.3}% (sd {:.1} px), cx {:+.1} cy {:+.1} px (sd {:.1}, {:.1}), rms {:.3} px",
            k + 1,
            100.0 * (got.fx / want.fx - 1.0),
            100.0 * (got.fy / want.fy - 1.0),
            cal.std_dev[0],
            got.cx - want.cx,
            got.cy - want.cy,
            cal.std_dev[2],
            cal.std_dev[3],
            cal.rms_px
        );
        // Goals of the issue. The focal length's standard deviation (reported) is the scale
        // of the error; 0.5% is ~20 px here.
        assert!(
            (got.fx / want.fx - 1.0).abs() < 5e-3,
            "camera {k}: {got:?} vs {want:?}"
        );
        assert!(
            (got.fy / want.fy - 1.0).abs() < 5e-3,
            "camera {k}: {got:?} vs {want:?}"
        );
        assert!(cal.rms_px <= 0.1, "camera {k}: {}", cal.rms_px);
        assert!(
            cal.std_dev[0] > 0.0 && cal.std_dev[0] < 0.01 * got.fx,
            "{:?}",
            cal.std_dev
        );
        // The principal point: within three of its reported deviations.
        assert!(
            (got.cx - want.cx).abs() < 3.0 * cal.std_dev[2] + 1.0,
            "{got:?} {:?}",
            cal.std_dev
        );
        // --fix k3: the twin's lens has k3 = 0, so holding it there is the true model. It
        // stays exactly 0 with a deviation of 0, the focal length keeps the goal, and the
        // deviations of the rest cannot grow (with one correlated parameter fewer, each
        // variance is a Schur complement of the free fit's; 2% allows for the residual
        // variance's own change).
        let fixed = FixedIntrinsics {
            k3: true,
            ..FixedIntrinsics::default()
        };
        let held = calibrate_camera_fixing(&views, &board, 2048, 2048, fixed).unwrap();
        assert_eq!((held.intrinsics.k3, held.std_dev[8]), (0.0, 0.0));
        assert!(
            (held.intrinsics.fx / want.fx - 1.0).abs() < 5e-3,
            "{held:?}"
        );
        assert!(held.rms_px <= 0.1, "{}", held.rms_px);
        for j in 0..8 {
            assert!(
                held.std_dev[j] <= 1.02 * cal.std_dev[j],
                "parameter {j}: {:?} against {:?}",
                held.std_dev,
                cal.std_dev
            );
        }
        eprintln!(
            "camera {} with k3 fixed: fx {:+.3}% (sd {:.1} px, free {:.1}), k2 sd {:.3} (free {:.3})",
            k + 1,
            100.0 * (held.intrinsics.fx / want.fx - 1.0),
            held.std_dev[0],
            cal.std_dev[0],
            held.std_dev[5],
            cal.std_dev[5]
        );
        fitted.push(*got);
    }
    let st = calibrate_stereo(&pair_corners, &board, &fitted[0], &fitted[1]).unwrap();
    // The true X_cam2 = R X_cam1 + T.
    let r_true = cams[1].r * cams[0].r.transpose();
    let t_true = cams[1].t - r_true * cams[0].t;
    let err = Rotation3::from_matrix_unchecked(st.r.transpose() * r_true)
        .angle()
        .to_degrees();
    eprintln!(
        "stereo: rotation off by {err:.3}°, T off by {:.2} mm of {:.1}, rms {:.3} px",
        (st.t - t_true).norm() * 1e3,
        t_true.norm() * 1e3,
        st.rms_px
    );
    assert!(err < 0.3, "rotation off by {err}°");
    // T (|T| = 424 mm): the depth along the narrow views is the weak direction; 1% of it.
    let te: Vector3<f64> = st.t - t_true;
    assert!(te.norm() < 0.01 * t_true.norm(), "{} vs {}", st.t, t_true);
    assert!(st.rms_px <= 0.1, "{}", st.rms_px);

    // A world frame from pair 0's board (as `calibrate stereo --world-image`): pair 1's corners,
    // triangulated through the calibrated cameras, land on their true positions in that
    // board's frame, although the calibrated camera-1 frame itself is off by the principal
    // point's error (mrad): the board's pose is measured through the same error.
    let (rw, tw) = board_pose(&pair_corners[0].0, &board, &fitted[0]).unwrap();
    let p1 = projection(&fitted[0].k(), &Matrix3::identity(), &Vector3::zeros());
    let p2 = projection(&fitted[1].k(), &st.r, &st.t);
    let truth0 = |x: &Vector3<f64>| pairs[0].r.transpose() * (x - pairs[0].t);
    let mut e2 = 0.0;
    let xs = pairs[1].corners_rig(&cb);
    for (k, x) in xs.iter().enumerate() {
        let u1 = fitted[0].undistort_pixel(pair_corners[1].0[k]).unwrap();
        let u2 = fitted[1].undistort_pixel(pair_corners[1].1[k]).unwrap();
        let xc = triangulate_refined(&p1, &p2, u1, u2, 5).unwrap();
        let xw = rw.transpose() * (xc - tw);
        e2 += (xw - truth0(x)).norm_squared();
    }
    let rms = (e2 / xs.len() as f64).sqrt();
    eprintln!(
        "world frame from pair 0: pair 1's corners within {:.1} µm rms",
        rms * 1e6
    );
    assert!(rms < 10e-6, "{rms}");
}
