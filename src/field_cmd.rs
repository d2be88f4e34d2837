//! The multi-coil rig's field commands (002 III.C): `generate teslameter` (a grid measured by
//! the twin's teslameter), `calibrate field` (the harmonic model fitted to a grid) and `field`
//! (the model evaluated at points).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use magservo_actuation::multicoil::{FieldModel, HarmonicFieldModel, MAX_ORDER};
use magservo_calibration::field_fit::{
    cube_grid, field_errors, fit_harmonic, FieldErrors, FieldFitOptions, FieldGrid,
};
use magservo_sim::multicoil::{Teslameter, TeslameterErrors};
use nalgebra::Vector3;

use crate::csv_io::{read_table, refuse_overwrite, write_atomically, write_table};
use crate::multicoil_rig::load_field_model;
use crate::rig::load_multicoil;

/// Options of `magservo generate teslameter`.
#[derive(Debug, Clone, Args)]
pub struct GenerateTeslameterArgs {
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// Points per axis of the cubic grid (002: 10).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(2..=40))]
    pub grid: u32,
    /// Half side of the grid cube about the centre, mm (default: the rig's workspace).
    #[arg(long, value_name = "MM")]
    pub half_mm: Option<f64>,
    /// Current of each coil during its readings, A (at most the rig's limit).
    #[arg(long, default_value_t = 1.0, value_name = "A")]
    pub current_a: f64,
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
    /// A perfect teslameter (no noise, offset or misalignment).
    #[arg(long)]
    pub noiseless: bool,
    /// Output CSV: x_m,y_m,z_m,Bx_c1,By_c1,Bz_c1,...,Bz_cN (field per ampere, T/A).
    #[arg(long, value_name = "GRID.csv")]
    pub out: PathBuf,
}

/// Options of `magservo calibrate field`.
#[derive(Debug, Clone, Args)]
#[command(mut_arg("rig", |a| a.help(
    "The multi-coil rig for --check-twin. Default: the built-in BatMag twin (= rigs/batmag.toml).")))]
pub struct CalibrateFieldArgs {
    /// Teslameter grid: x_m,y_m,z_m then Bx_c1,By_c1,Bz_c1,...,Bz_cN per row.
    #[arg(value_name = "GRID.csv")]
    pub grid: PathBuf,
    /// Output field model (TOML; point a rig's `[field] model` at it).
    #[arg(long, value_name = "FIELD.toml")]
    pub out: PathBuf,
    /// Polynomial order of the field (default: chosen by cross-validation, 1 to 14).
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=MAX_ORDER as i64))]
    pub order: Option<u32>,
    /// Ridge weight relative to the largest squared singular value (default: by
    /// cross-validation over 0 and 1e-14..1e-4).
    #[arg(long, value_name = "REL")]
    pub lambda: Option<f64>,
    /// The grid's fields were measured at this current, A: they are divided by it (a grid in
    /// T/A has 1).
    #[arg(long, default_value_t = 1.0, value_name = "A")]
    pub current_a: f64,
    /// Cross-validation folds.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(2..=50))]
    pub folds: u32,
    /// Also compare the model with the twin's true field (the rig of --rig) over the
    /// workspace cube and the inner 22 mm cube.
    #[arg(long)]
    pub check_twin: bool,
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Options of `magservo field`.
#[derive(Debug, Clone, Args)]
pub struct FieldArgs {
    /// The field model (`calibrate field --out`).
    #[arg(value_name = "FIELD.toml")]
    pub model: PathBuf,
    /// Points: a CSV with columns x_m,y_m,z_m.
    #[arg(long, value_name = "PTS.csv")]
    pub points: PathBuf,
    /// Output CSV: x_m,y_m,z_m, Bx_c1,By_c1,Bz_c1,... (T/A), then dB{a}_d{i}_c{k}
    /// (∂B_a/∂p_i of coil k, T/(A·m)).
    #[arg(long, value_name = "OUT.csv")]
    pub out: PathBuf,
}

fn field_headers(n: usize) -> Vec<String> {
    let mut h: Vec<String> = ["x_m", "y_m", "z_m"].map(String::from).to_vec();
    for k in 1..=n {
        for a in ["x", "y", "z"] {
            h.push(format!("B{a}_c{k}"));
        }
    }
    h
}

/// `magservo generate teslameter`: the twin's teslameter on an n³ grid over the cube, each
/// coil alone at +I and −I, the grid storing (B₊ − B₋)/(2I) (the offset cancels, as in a
/// careful measurement; the noise of the two readings averages).
pub fn run_generate_teslameter(a: &GenerateTeslameterArgs) -> Result<String> {
    let rig = load_multicoil(a.rig.file.as_deref())?;
    let limit = rig.coils.current_limit_a;
    if !(a.current_a > 0.0 && a.current_a <= limit) {
        bail!(
            "--current-a {} must be > 0 and at most the rig's limit {limit} A",
            a.current_a
        );
    }
    let half_mm = a.half_mm.unwrap_or(rig.workspace.half_side_mm);
    if !(half_mm > 0.0 && half_mm < rig.coils.tip_distance_mm) {
        bail!(
            "--half-mm {half_mm} must be > 0 and below the coils' tip distance {} mm",
            rig.coils.tip_distance_mm
        );
    }
    let errors = if a.noiseless {
        TeslameterErrors {
            noise_t: 0.0,
            offset_t: Vector3::zeros(),
            misalignment_rad: Vector3::zeros(),
        }
    } else {
        rig.teslameter_errors()
    };
    let field = rig.twin_field()?;
    let n = rig.n_coils();
    let mut meter = Teslameter::new(field, errors, a.seed.value).context("teslameter")?;
    let pts = cube_grid(Vector3::zeros(), half_mm * 1e-3, a.grid as usize);
    let grid = meter
        .measure_grid(&pts, a.current_a)
        .context("teslameter")?;
    let rows: Vec<Vec<f64>> = pts
        .iter()
        .zip(&grid)
        .map(|(p, b)| {
            let mut r = vec![p.x, p.y, p.z];
            r.extend(b.iter().flat_map(|v| v.iter().copied()));
            r
        })
        .collect();
    write_table(&a.out, &field_headers(n), &rows)?;
    Ok(format!(
        "teslameter grid: {} points ({}³ over ±{half_mm} mm), {n} coils at ±{} A, noise {} mT{}\nwrote {}\n",
        pts.len(),
        a.grid,
        a.current_a,
        errors.noise_t * 1e3,
        if a.noiseless { " (noiseless)" } else { "" },
        a.out.display()
    ))
}

/// Read a teslameter grid CSV (see [`CalibrateFieldArgs::grid`]), fields divided by
/// `current_a`.
pub fn read_grid(path: &Path, current_a: f64) -> Result<FieldGrid> {
    let t = read_table(path, &["x_m", "y_m", "z_m"])?;
    let nb = t.headers.len().saturating_sub(3);
    if nb == 0 || nb % 3 != 0 {
        bail!(
            "{}: after x_m,y_m,z_m the columns must be Bx_c1,By_c1,Bz_c1,... (3 per coil), found {nb}",
            path.display()
        );
    }
    let n = nb / 3;
    let want = field_headers(n);
    if let Some(c) = (3..t.headers.len()).find(|&c| t.headers[c] != want[c]) {
        bail!(
            "{}: column {} is {:?}, expected {:?}",
            path.display(),
            c + 1,
            t.headers[c],
            want[c]
        );
    }
    if t.rows.is_empty() {
        bail!("{}: no rows", path.display());
    }
    Ok(FieldGrid {
        points_m: t
            .rows
            .iter()
            .map(|r| Vector3::new(r[0], r[1], r[2]))
            .collect(),
        field_t_per_a: t
            .rows
            .iter()
            .map(|r| {
                (0..n)
                    .map(|k| Vector3::new(r[3 + 3 * k], r[4 + 3 * k], r[5 + 3 * k]) / current_a)
                    .collect()
            })
            .collect(),
    })
}

/// Errors of `model` against the rig twin's field over the workspace cube and the inner
/// 22 mm cube (9³ points each).
pub fn check_against_twin(
    model: &HarmonicFieldModel,
    rig: Option<&Path>,
) -> Result<(FieldErrors, FieldErrors)> {
    let rig = load_multicoil(rig)?;
    if rig.n_coils() != model.n_coils() {
        bail!(
            "the model has {} coils, the rig {}",
            model.n_coils(),
            rig.n_coils()
        );
    }
    let field = rig.twin_field()?;
    let h = rig.workspace.half_side_mm * 1e-3;
    Ok((
        field_errors(model, &field, &cube_grid(Vector3::zeros(), h, 9)),
        field_errors(model, &field, &cube_grid(Vector3::zeros(), 11e-3, 9)),
    ))
}

fn errors_json(e: &FieldErrors) -> serde_json::Value {
    serde_json::json!({
        "points": e.points,
        "field_rms_t_per_a": e.field_rms_t_per_a,
        "field_max_t_per_a": e.field_max_t_per_a,
        "field_rms_pct": e.field_rms_pct,
        "gradient_rms_t_per_am": e.gradient_rms_t_per_am,
        "gradient_max_t_per_am": e.gradient_max_t_per_am,
        "gradient_rms_pct": e.gradient_rms_pct,
    })
}

/// `magservo calibrate field`.
pub fn run_calibrate_field(a: &CalibrateFieldArgs) -> Result<String> {
    if !(a.current_a > 0.0 && a.current_a.is_finite()) {
        bail!("--current-a {} must be finite and > 0", a.current_a);
    }
    refuse_overwrite(&a.out, &[&a.grid])?;
    let grid = read_grid(&a.grid, a.current_a)?;
    let opts = FieldFitOptions {
        order: a.order.map(|o| o as usize),
        lambda_rel: a.lambda,
        folds: a.folds as usize,
    };
    let (model, rep) = fit_harmonic(&grid, &opts).with_context(|| a.grid.display().to_string())?;
    let check = if a.check_twin {
        Some(check_against_twin(&model, a.rig.file.as_deref())?)
    } else {
        None
    };
    let body = toml::to_string(&model.to_file()).context("field model")?;
    let head = format!(
        "# magservo calibrate field {}: harmonic model of order {}, λ = {:e}, {} points\n# rms residual {:.4e} T/A, cross-validated {:.4e} T/A, rms field {:.4e} T/A\n",
        a.grid.display(),
        rep.order,
        rep.lambda_rel,
        rep.points,
        rep.rms_residual_t_per_a,
        rep.cv_rms_t_per_a,
        rep.rms_field_t_per_a
    );
    write_atomically(&a.out, |w| {
        w.write_all(head.as_bytes())?;
        w.write_all(body.as_bytes())?;
        Ok(())
    })?;
    if a.json {
        let mut j = serde_json::json!({
            "grid": a.grid.display().to_string(),
            "out": a.out.display().to_string(),
            "coils": grid.n_coils(),
            "points": rep.points,
            "order": rep.order,
            "lambda_rel": rep.lambda_rel,
            "terms_per_coil": rep.terms,
            "rms_field_t_per_a": rep.rms_field_t_per_a,
            "rms_residual_t_per_a": rep.rms_residual_t_per_a,
            "max_residual_t_per_a": rep.max_residual_t_per_a,
            "cv_rms_t_per_a": rep.cv_rms_t_per_a,
            "candidates": rep.candidates.iter().map(|c| serde_json::json!({
                "order": c.order, "lambda_rel": c.lambda_rel, "cv_rms_t_per_a": c.cv_rms_t_per_a
            })).collect::<Vec<_>>(),
        });
        if let Some((full, inner)) = &check {
            j["twin_full_cube"] = errors_json(full);
            j["twin_inner_cube"] = errors_json(inner);
        }
        return Ok(format!("{j}\n"));
    }
    let mut s = String::new();
    writeln!(
        s,
        "field model: {} coils, {} points, harmonic order {} ({} terms per coil), λ = {:e}",
        grid.n_coils(),
        rep.points,
        rep.order,
        rep.terms,
        rep.lambda_rel
    )?;
    writeln!(s, "order  λ (best)   cross-validated rms (mT/A)")?;
    for c in &rep.candidates {
        writeln!(
            s,
            "{:>5}  {:<9.0e}  {:.4}{}",
            c.order,
            c.lambda_rel,
            c.cv_rms_t_per_a * 1e3,
            if c.order == rep.order { "  <" } else { "" }
        )?;
    }
    let pct = |v: f64| 100.0 * v / rep.rms_field_t_per_a;
    writeln!(
        s,
        "residual on the grid: rms {:.4} mT/A ({:.2}% of the rms field {:.3} mT/A), max {:.4} mT/A",
        rep.rms_residual_t_per_a * 1e3,
        pct(rep.rms_residual_t_per_a),
        rep.rms_field_t_per_a * 1e3,
        rep.max_residual_t_per_a * 1e3
    )?;
    writeln!(
        s,
        "cross-validated: rms {:.4} mT/A ({:.2}%)",
        rep.cv_rms_t_per_a * 1e3,
        pct(rep.cv_rms_t_per_a)
    )?;
    if let Some((full, inner)) = &check {
        writeln!(s, "against the twin's true field (9³ points):")?;
        writeln!(
            s,
            "  cube        field rms % (max mT/A)   gradient rms % (max T/(A·m))"
        )?;
        for (name, e) in [("workspace", full), ("inner 22 mm", inner)] {
            writeln!(
                s,
                "  {name:<11} {:>6.3} ({:.4})         {:>6.3} ({:.4})",
                e.field_rms_pct,
                e.field_max_t_per_a * 1e3,
                e.gradient_rms_pct,
                e.gradient_max_t_per_am
            )?;
        }
    }
    writeln!(s, "wrote {}", a.out.display())?;
    Ok(s)
}

/// `magservo field`.
pub fn run_field(a: &FieldArgs) -> Result<String> {
    refuse_overwrite(&a.out, &[&a.model, &a.points])?;
    let model = load_field_model(&a.model, None)?;
    let t = read_table(&a.points, &["x_m", "y_m", "z_m"])?;
    let n = model.n_coils();
    let mut headers = field_headers(n);
    let axes = ["x", "y", "z"];
    for k in 1..=n {
        for a in axes {
            for i in axes {
                headers.push(format!("dB{a}_d{i}_c{k}"));
            }
        }
    }
    if let Some(i) = t
        .rows
        .iter()
        .position(|r| !model.contains(&Vector3::new(r[0], r[1], r[2])))
    {
        let c = model.centre_m();
        bail!(
            "{} row {}: point {:?} m is outside the cube the model was fitted over (centre {:?} m, half side {} m)",
            a.points.display(),
            i + 1,
            &t.rows[i][..3],
            [c.x, c.y, c.z],
            model.scale_m()
        );
    }
    let rows: Vec<Vec<f64>> = t
        .rows
        .iter()
        .map(|r| {
            let p = Vector3::new(r[0], r[1], r[2]);
            let jet = model.jet(&p);
            let mut row = vec![p.x, p.y, p.z];
            for k in 0..n {
                row.extend(jet.field.column(k).iter());
            }
            for k in 0..n {
                for ai in 0..3 {
                    for g in &jet.gradient {
                        row.push(g[(ai, k)]);
                    }
                }
            }
            row
        })
        .collect();
    write_table(&a.out, &headers, &rows)?;
    Ok(format!(
        "field of {n} coils at {} points (order-{} harmonic model)\nwrote {}\n",
        rows.len(),
        model.basis().order(),
        a.out.display()
    ))
}
