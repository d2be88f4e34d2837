//! `generate teslameter`, `calibrate field` and `field` end to end through the binary on the
//! multi-coil twin (002 III.C).

use magservo::csv_io::read_table;

use crate::common;
use common::{magservo, magservo_ok, p};

#[test]
fn grid_fit_and_evaluation_round_trip() {
    crate::common::init();
    let dir = tempfile::tempdir().expect("dir");
    let rig = concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/batmag.toml");
    let grid = dir.path().join("grid.csv");
    let field = dir.path().join("field.toml");
    magservo_ok(&[
        "generate",
        "teslameter",
        "--rig",
        rig,
        "--grid",
        "6",
        "--out",
        p(&grid),
    ]);
    let g = read_table(&grid, &["x_m", "y_m", "z_m", "Bx_c1"]).expect("grid");
    assert_eq!(g.rows.len(), 216);
    assert_eq!(g.headers.len(), 3 + 27);
    assert_eq!(g.headers[29], "Bz_c9");

    let out = magservo_ok(&[
        "calibrate",
        "field",
        p(&grid),
        "--out",
        p(&field),
        "--order",
        "6",
        "--check-twin",
        "--rig",
        rig,
        "--json",
    ]);
    let j: serde_json::Value = serde_json::from_str(&out).expect("json");
    assert_eq!(j["order"], 6);
    assert_eq!(j["coils"], 9);
    assert_eq!(j["terms_per_coil"], 63);
    // Order 6 on a 6³ grid: about 2% of the field (model-limited), not garbage.
    let pct = j["twin_full_cube"]["field_rms_pct"].as_f64().expect("pct");
    assert!(pct > 0.0 && pct < 20.0, "{pct}");

    // `field` reproduces the model at the grid's own points (the residual is small) and writes
    // the gradient columns.
    let pts = dir.path().join("pts.csv");
    std::fs::write(&pts, "x_m,y_m,z_m\n0,0,0\n0.0105,-0.0035,0.0175\n").expect("pts");
    let out_csv = dir.path().join("out.csv");
    magservo_ok(&[
        "field",
        p(&field),
        "--points",
        p(&pts),
        "--out",
        p(&out_csv),
    ]);
    let t = read_table(&out_csv, &["x_m", "y_m", "z_m", "Bx_c1"]).expect("out");
    assert_eq!(t.rows.len(), 2);
    assert_eq!(t.headers.len(), 3 + 27 + 81);
    let c = t.column("dBz_dz_c3").expect("gradient column");
    let (xx, yy) = (
        t.column("dBx_dx_c3").expect("col"),
        t.column("dBy_dy_c3").expect("col"),
    );
    let r = &t.rows[1];
    // Divergence-free: the trace of the gradient vanishes to rounding.
    assert!((r[xx] + r[yy] + r[c]).abs() < 1e-9 * r[c].abs().max(1e-3));
    // At the second point (a grid point on the top face: 0.0105 = −17.5 + 4·7 mm) the model
    // is within 20% of the rms field of the data: a plumbing check (order 6 on 6³ points is
    // model-limited at the faces, 5-20% there; the accuracy goals are tested in
    // magservo-calibration's field_twin test).
    let gi = g
        .rows
        .iter()
        .position(|gr| {
            (gr[0] - 0.0105).abs() < 1e-12
                && (gr[1] + 0.0035).abs() < 1e-12
                && (gr[2] - 0.0175).abs() < 1e-12
        })
        .expect("grid point");
    let rms = j["rms_field_t_per_a"].as_f64().expect("rms");
    for col in 3..30 {
        assert!(
            (t.rows[1][col] - g.rows[gi][col]).abs() < 0.2 * rms,
            "column {col}"
        );
    }
}

#[test]
fn bad_inputs_are_refused_with_their_name() {
    crate::common::init();
    let dir = tempfile::tempdir().expect("dir");
    let grid = dir.path().join("grid.csv");
    std::fs::write(&grid, "x_m,y_m,z_m,Bx_c1,By_c1,Bz_c1\n0,0,0,1,2,abc\n").expect("grid");
    let (ok, _, err) = magservo(&[
        "calibrate",
        "field",
        p(&grid),
        "--out",
        p(&dir.path().join("f.toml")),
    ]);
    assert!(
        !ok && err.contains("grid.csv line 2, column 6 (Bz_c1)"),
        "{err}"
    );
    // The output may not replace the input.
    let (ok, _, err) = magservo(&["calibrate", "field", p(&grid), "--out", p(&grid)]);
    assert!(!ok && err.contains("also an input"), "{err}");
    assert!(std::fs::read_to_string(&grid)
        .expect("kept")
        .contains("abc"));
    // Wrong column names.
    std::fs::write(&grid, "x_m,y_m,z_m,Bx_c1,By_c2,Bz_c1\n0,0,0,1,2,3\n").expect("grid");
    let (ok, _, err) = magservo(&[
        "calibrate",
        "field",
        p(&grid),
        "--out",
        p(&dir.path().join("f.toml")),
    ]);
    assert!(!ok && err.contains("By_c1"), "{err}");
    // A current above the rig's limit.
    let (ok, _, err) = magservo(&[
        "generate",
        "teslameter",
        "--current-a",
        "3",
        "--out",
        p(&dir.path().join("g.csv")),
    ]);
    assert!(!ok && err.contains("2.5"), "{err}");
}
