//! `generate chessboard` and the camera calibration commands' checks (the calibration itself
//! needs the opencv feature: `calibration/tests/camera_twin.rs` and `.ci/run` test it).

#[test]
fn generate_chessboard_writes_both_views_and_the_true_cameras() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("b");
    let o = crate::common::command()
        .args([
            "generate",
            "chessboard",
            "--views",
            "1",
            "--pairs",
            "1",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let names = |side: &str| {
        let mut v: Vec<String> = std::fs::read_dir(out.join(side))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    assert_eq!(names("left"), ["cam1_00.png", "pair_00.png"]);
    assert_eq!(names("right"), ["cam2_00.png", "pair_00.png"]);
    let img = magservo_datasets::folder::read_png_rgb(&out.join("left/pair_00.png")).unwrap();
    assert_eq!((img.width, img.height), (2048, 2048));
    // The board's black and white squares are both in the image.
    let magservo_core::Pixels::Rgb8(px) = &img.pixels else {
        panic!("rgb")
    };
    assert!(px.iter().any(|&v| v < 50) && px.iter().any(|&v| v > 190));
    let poses = std::fs::read_to_string(out.join("poses.csv")).unwrap();
    assert_eq!(poses.lines().count(), 1 + 3, "{poses}");
    let cams = std::fs::read_to_string(out.join("stereo.toml")).unwrap();
    assert!(
        cams.contains("[cam1]") && cams.contains("[world]"),
        "{cams}"
    );
}

#[test]
fn calibration_commands_name_a_bad_board_and_a_missing_feature() {
    crate::common::init();
    let o = crate::common::command()
        .args([
            "calibrate",
            "camera",
            ".",
            "--board",
            "9by6",
            "--square-mm",
            "2.5",
        ])
        .args(["--out", "never.toml"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("9by6") && err.contains("COLSxROWS"),
        "{err}"
    );
    let o = crate::common::command()
        .args(["generate", "chessboard", "--square-mm=-1", "--out", "never"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("square"), "{err}");
    if cfg!(not(feature = "opencv")) {
        let o = crate::common::command()
            .args([
                "calibrate",
                "stereo",
                "--left",
                ".",
                "--right",
                ".",
                "--square-mm",
                "2.5",
            ])
            .args([
                "--cam1",
                "a.toml",
                "--cam2",
                "b.toml",
                "--out",
                "never.toml",
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("opencv feature"),
            "{err}"
        );
    }
}
