//! The field calibration of 002 III.C on the multi-coil twin: a noisy 10³ teslameter grid
//! over the 35 mm cube (σ 0.1 mT per reading at 1 A), fitted by `fit_harmonic`, checked against
//! the twin's physical field (Biot–Savart of windings and cores, not a polynomial).
#![allow(clippy::unwrap_used)]

use magservo_calibration::field_fit::{
    cube_grid, field_errors, fit_harmonic, FieldFitOptions, FieldGrid,
};
use magservo_sim::multicoil::{
    nine_coil_arrangement, CoilGeometry, MulticoilField, Teslameter, TeslameterErrors,
    BATMAG_TIP_DISTANCE_M,
};
use nalgebra::Vector3;

fn twin() -> MulticoilField {
    let coils: Vec<CoilGeometry> = nine_coil_arrangement()
        .iter()
        .map(|&u| CoilGeometry::batmag(u, BATMAG_TIP_DISTANCE_M))
        .collect();
    MulticoilField::new(&coils).unwrap()
}

/// Each coil alone at ±1 A; the grid keeps (B₊ − B₋)/2 (as `generate teslameter`).
fn measure_grid(field: &MulticoilField, n: usize, seed: u64) -> FieldGrid {
    let pts = cube_grid(Vector3::zeros(), 17.5e-3, n);
    let mut meter = Teslameter::new(field.clone(), TeslameterErrors::default(), seed).unwrap();
    let rows = meter.measure_grid(&pts, 1.0).unwrap();
    FieldGrid {
        points_m: pts,
        field_t_per_a: rows,
    }
}

#[test]
fn default_fit_reaches_the_issue_goals_and_002_order_5_is_model_limited() {
    let field = twin();
    let grid = measure_grid(&field, 10, 7);
    let full_pts = cube_grid(Vector3::zeros(), 17.5e-3, 7);
    let inner_pts = cube_grid(Vector3::zeros(), 11e-3, 7);

    let (model, rep) = fit_harmonic(&grid, &FieldFitOptions::default()).unwrap();
    let full = field_errors(&model, &field, &full_pts);
    let inner = field_errors(&model, &field, &inner_pts);
    // The goals of the issue: field at the teslameter's noise floor over the full cube (~1% of
    // the rms field; the floor here is 0.1 mT/√2 ≈ 0.07 mT/A against ~14.3 mT/A rms = 0.50%),
    // gradient ≤ 3% over the full cube and ≤ 1% over the inner 22 mm cube. Measured (order 14
    // chosen; `calibrate field --check-twin` on the seed-1 grid): 0.36%, 1.8%, 0.31%.
    assert!(full.field_rms_pct <= 1.0, "{full:?}");
    assert!(full.gradient_rms_pct <= 3.0, "{full:?}");
    assert!(inner.gradient_rms_pct <= 1.0, "{inner:?}");
    // Against the truth the fit is below one reading's noise: it averages the grid's noise.
    let noise = 1e-4 / 2f64.sqrt();
    let noise_pct = 100.0 * noise / rep.rms_field_t_per_a;
    assert!(full.field_rms_pct < noise_pct, "{full:?} vs {noise_pct}%");
    // The cross-validated error holds out points on the cube's faces and corners, so it also
    // measures extrapolation 4.7 mm from the coil tips: within 1.5× the noise (measured 1.35×;
    // order 11, the previous limit, 1.7×).
    assert!(rep.cv_rms_t_per_a < 1.5 * noise, "{rep:?}");

    // 002's order 5 is limited by the model, not by the noise: its held-out error is many
    // times the noise (measured 8.8×) and its gradient error over the full cube is large
    // (measured 26%).
    let five = FieldFitOptions {
        order: Some(5),
        ..Default::default()
    };
    let (m5, r5) = fit_harmonic(&grid, &five).unwrap();
    assert!(r5.cv_rms_t_per_a > 5.0 * noise, "{r5:?}");
    let e5 = field_errors(&m5, &field, &full_pts);
    assert!(e5.gradient_rms_pct > 10.0, "{e5:?}");
    assert!(e5.gradient_rms_pct > 5.0 * full.gradient_rms_pct);
}
