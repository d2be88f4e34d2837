//! `generate beads`, `calibrate zlut` and `track` end to end through the binary.

use std::path::Path;

use crate::common;
use common::{magservo, magservo_ok, p};

/// Rows of a CSV as maps of column → value.
fn rows(path: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(path).expect("CSV written");
    let mut lines = text.lines();
    let head: Vec<String> = lines
        .next()
        .expect("CSV header")
        .split(',')
        .map(String::from)
        .collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

fn num(r: &std::collections::HashMap<String, String>, k: &str) -> f64 {
    r[k].parse().unwrap_or_else(|_| panic!("{k} = {:?}", r[k]))
}

type Row = std::collections::HashMap<String, String>;

/// A tracked row `g` against its truth `w`: within 0.01 px laterally and 5 nm in z (shot noise
/// at 10⁴ e⁻ is ~0.0006 px and ~0.3 nm rms; a wrong minimum is off by tenths of a pixel and
/// tens of nm).
fn assert_near_truth(g: &Row, w: &Row) {
    for (k, tol) in [("x_px", 0.01), ("y_px", 0.01), ("z_um", 0.005)] {
        assert!((num(g, k) - num(w, k)).abs() < tol, "{k}: {g:?} {w:?}");
    }
}

#[test]
fn zstack_table_and_3d_track_against_the_truth() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let (z, t) = (d.path().join("z"), d.path().join("t"));
    let lut = d.path().join("bead.lut.csv");
    let pos = d.path().join("pos.csv");
    magservo_ok(&[
        "generate",
        "beads",
        "--kind",
        "zstack",
        "--out",
        p(&z),
        "--z-start-um",
        "-7",
        "--frames",
        "31",
        "--seed",
        "3",
    ]);
    let out = magservo_ok(&[
        "calibrate",
        "zlut",
        p(&z.join("stack.tif")),
        "--z-csv",
        p(&z.join("z.csv")),
        "--out",
        p(&lut),
    ]);
    assert!(out.contains("31 entries from -7.000 to -4.000 um"), "{out}");
    assert!(out.contains("reported from -6.800 to -4.200 um"), "{out}");
    // The same table from --z-start-um/--z-step-um.
    magservo_ok(&[
        "calibrate",
        "zlut",
        p(&z.join("stack.tif")),
        "--z-start-um",
        "-7",
        "--z-step-um",
        "0.1",
        "--out",
        p(&d.path().join("lut2.csv")),
    ]);
    magservo_ok(&[
        "generate",
        "beads",
        "--kind",
        "track",
        "--out",
        p(&t),
        "--frames",
        "40",
        "--z-um",
        "-5.5",
        "--seed",
        "4",
    ]);
    magservo_ok(&[
        "track",
        p(&t.join("stack.tif")),
        "--lut",
        p(&lut),
        "--out",
        p(&pos),
    ]);
    let got = rows(&pos);
    let truth = rows(&t.join("truth.csv"));
    assert_eq!(got.len(), 40);
    for (g, w) in got.iter().zip(&truth) {
        assert_eq!(g["frame"], w["frame"]);
        // Shot noise at 10⁴ e⁻: ~0.0006 px and ~0.2 nm rms; the bounds are > 10σ.
        assert_near_truth(g, w);
        assert!(num(g, "quality") > 0.99);
    }
    // Without a table: x-y only, z empty.
    let out = magservo_ok(&["track", p(&t.join("stack.tif")), "--out", p(&pos)]);
    assert!(out.contains("z_um is empty"), "{out}");
    for (g, w) in rows(&pos).iter().zip(&truth) {
        assert_eq!(g["z_um"], "");
        assert!(
            (num(g, "x_px") - num(w, "x_px")).abs() < 0.02,
            "{g:?} {w:?}"
        );
    }
}

#[test]
fn reference_bead_gives_drift_free_positions_and_8_bit_works() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let (z, s) = (d.path().join("z"), d.path().join("s"));
    let lut = d.path().join("lut.csv");
    let pos = d.path().join("pos.csv");
    for (args, dir) in [
        (
            vec![
                "--kind",
                "zstack",
                "--z-start-um",
                "-8",
                "--frames",
                "41",
                "--bit-depth",
                "8",
            ],
            &z,
        ),
        (
            vec![
                "--kind",
                "dual",
                "--frames",
                "60",
                "--bit-depth",
                "8",
                "--drift-nm-per-frame",
                "5,-3,2",
            ],
            &s,
        ),
    ] {
        let mut a = vec!["generate", "beads", "--out", p(dir)];
        a.extend(args);
        magservo_ok(&a);
    }
    magservo_ok(&[
        "calibrate",
        "zlut",
        p(&z.join("stack.tif")),
        "--z-csv",
        p(&z.join("z.csv")),
        "--roi",
        "24,24,80,80",
        "--out",
        p(&lut),
    ]);
    let truth = rows(&s.join("truth.csv"));
    let (cx, rx) = (num(&truth[0], "x_px"), num(&truth[1], "x_px"));
    let roi = |x: f64| format!("{},88,80,80", x as i64 - 40);
    magservo_ok(&[
        "track",
        p(&s.join("stack.tif")),
        "--lut",
        p(&lut),
        "--roi",
        &roi(cx),
        "--reference-roi",
        &roi(rx),
        "--out",
        p(&pos),
    ]);
    let got = rows(&pos);
    assert_eq!(got.len(), 120);
    let control: Vec<_> = got.iter().filter(|r| r["bead"] == "0").collect();
    let ctruth: Vec<_> = truth.iter().filter(|r| r["bead"] == "0").collect();
    let rtruth: Vec<_> = truth.iter().filter(|r| r["bead"] == "1").collect();
    for ((g, c), r) in control.iter().zip(&ctruth).zip(&rtruth) {
        // The relative position is the true separation: the common drift (up to 0.3 µm here)
        // cancels. 8-bit quantisation adds noise: bounds are > 5σ.
        let dx = num(c, "x_px") - num(r, "x_px");
        let dz = num(c, "z_um") - num(r, "z_um");
        assert!((num(g, "x_rel_px") - dx).abs() < 0.02, "{g:?}");
        assert!((num(g, "z_rel_um") - dz).abs() < 0.01, "{g:?}");
    }
}

#[test]
fn unreadable_frame_is_reported_and_skipped_and_bad_input_is_named() {
    crate::common::init();
    let d = tempfile::tempdir().unwrap();
    let t = d.path().join("t");
    magservo_ok(&[
        "generate",
        "beads",
        "--kind",
        "track",
        "--out",
        p(&t),
        "--frames",
        "4",
    ]);
    // Explode the stack into a folder of PNGs with one broken file.
    let frames = d.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let stack =
        magservo_datasets::tiff_stack::TiffStackSource::read_all(&t.join("stack.tif")).unwrap();
    for (i, f) in stack.iter().enumerate() {
        magservo_datasets::folder::write_png(&frames.join(format!("f{i}.png")), f).unwrap();
    }
    std::fs::write(frames.join("f2.png"), b"not a png").unwrap();
    let pos = d.path().join("pos.csv");
    let (ok, out, err) = magservo(&["track", p(&frames), "--out", p(&pos)]);
    assert!(ok, "{out}{err}");
    assert!(err.contains("frame 2: skipped"), "{err}");
    assert!(out.contains("skipped 1 unreadable frame(s): [2]"), "{out}");
    let got = rows(&pos);
    assert_eq!(
        got.iter().map(|r| r["frame"].as_str()).collect::<Vec<_>>(),
        ["0", "1", "3"]
    );
    // A table that is not one, and a missing z column: errors name the file and line.
    let bad = d.path().join("bad.csv");
    std::fs::write(
        &bad,
        "# magservo z-lut v1\n# bin_px = 0.5\nz_um,r_0\n1.0,abc\n",
    )
    .unwrap();
    let (ok, _, err) = magservo(&[
        "track",
        p(&t.join("stack.tif")),
        "--lut",
        p(&bad),
        "--out",
        p(&pos),
    ]);
    assert!(
        !ok && err.contains("bad.csv") && err.contains("line 4"),
        "{err}"
    );
    std::fs::write(&bad, "frame,depth\n0,1\n").unwrap();
    let (ok, _, err) = magservo(&[
        "calibrate",
        "zlut",
        p(&t.join("stack.tif")),
        "--z-csv",
        p(&bad),
        "--out",
        p(&pos),
    ]);
    assert!(!ok && err.contains("no column `z_um`"), "{err}");
}

/// rms of `g - w` in column `k` over paired rows.
fn rms_of(
    got: &[std::collections::HashMap<String, String>],
    truth: &[std::collections::HashMap<String, String>],
    k: &str,
) -> f64 {
    let s: f64 = got
        .iter()
        .zip(truth)
        .map(|(g, w)| (num(g, k) - num(w, k)).powi(2))
        .sum();
    (s / got.len() as f64).sqrt()
}

#[test]
fn a_bead_jumping_every_frame_is_re_acquired_as_well_as_frame_by_frame() {
    crate::common::init();
    // Issue 15: a tracked start after a big jump used to converge to a wrong minimum and be
    // written as valid. Every frame here is a jump: up to ±4 px and anywhere in 4 µm of z.
    let d = tempfile::tempdir().unwrap();
    let (z, s) = (d.path().join("z"), d.path().join("s"));
    let lut = d.path().join("lut.csv");
    magservo_ok(&[
        "generate",
        "beads",
        "--out",
        p(&z),
        "--z-start-um",
        "-8",
        "--frames",
        "61",
        "--seed",
        "8",
    ]);
    magservo_ok(&[
        "calibrate",
        "zlut",
        p(&z.join("stack.tif")),
        "--z-csv",
        p(&z.join("z.csv")),
        "--out",
        p(&lut),
    ]);
    magservo_ok(&[
        "generate",
        "beads",
        "--kind",
        "scatter",
        "--out",
        p(&s),
        "--frames",
        "60",
        "--z-start-um",
        "-7.2",
        "--z-span-um",
        "4.4",
        "--seed",
        "9",
    ]);
    let truth = rows(&s.join("truth.csv"));
    let track = |max_jump: &str, out: &str| {
        let pos = d.path().join(out);
        magservo_ok(&[
            "track",
            p(&s.join("stack.tif")),
            "--lut",
            p(&lut),
            "--max-jump-px",
            max_jump,
            "--out",
            p(&pos),
        ]);
        rows(&pos)
    };
    let seq = track("4", "seq.csv");
    // --max-jump-px 0.01 redoes every frame from scratch: frame-by-frame tracking.
    let single = track("0.01", "single.csv");
    assert_eq!(seq.len(), 60);
    for rows in [&seq, &single] {
        for (g, w) in rows.iter().zip(&truth) {
            // No wrong row: shot noise at 10⁴ e⁻ is ~0.0006 px and ~0.3 nm rms; a wrong
            // minimum is off by tenths of a pixel and tens of nm. The bounds are > 15σ.
            assert!(!g["z_um"].is_empty(), "frame {} has no z", g["frame"]);
            assert_near_truth(g, w);
        }
    }
    // The sequence is as accurate as frame-by-frame tracking (issue 15: within 10%).
    for k in ["x_px", "y_px", "z_um"] {
        let (a, b) = (rms_of(&seq, &truth, k), rms_of(&single, &truth, k));
        assert!(a <= 1.1 * b, "{k}: sequence {a} against frame by frame {b}");
    }
    // A fit below --min-quality is never written as a position; its quality is kept.
    let pos = d.path().join("strict.csv");
    magservo_ok(&[
        "track",
        p(&s.join("stack.tif")),
        "--lut",
        p(&lut),
        "--min-quality",
        "0.99999",
        "--out",
        p(&pos),
    ]);
    for g in rows(&pos) {
        let q = num(&g, "quality");
        assert!(q > 0.99 && q < 0.99999, "{g:?}");
        assert!(g["x_px"].is_empty() && g["z_um"].is_empty(), "{g:?}");
    }
}
