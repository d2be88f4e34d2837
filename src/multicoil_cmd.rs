//! `magservo allocate --rig <multicoil rig>`: two-robot force-to-current allocation of 002
//! III.D, for one request (`--pos-mm`, `--force-mn`, `--pos2-mm`, `--force2-mn`) or a file of
//! them (`--requests REQ.csv --out CUR.csv`).

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use magservo_actuation::multicoil::allocation::{force_error_rel, BodyRequest, Qcqp, Solution};
use magservo_actuation::multicoil::{FieldModel, HarmonicFieldModel};
use magservo_sim::multicoil::MulticoilField;
use nalgebra::Vector3;

use crate::allocate_cmd::AllocateArgs;
use crate::csv_io::{read_table, refuse_overwrite, write_table};
use crate::multicoil_rig::MulticoilRig;

/// Columns of a requests file.
pub const REQUEST_COLUMNS: [&str; 12] = [
    "p1x_m", "p1y_m", "p1z_m", "p2x_m", "p2y_m", "p2z_m", "F1x_N", "F1y_N", "F1z_N", "F2x_N",
    "F2y_N", "F2z_N",
];

/// One allocation and its figures.
#[derive(Debug, Clone)]
pub struct Allocated {
    /// The solution.
    pub solution: Solution,
    /// SDP lower bound on ‖I‖², A² (NaN if the relaxation failed).
    pub lower_bound_a2: f64,
    /// Condition number of 002:(16) at the solution.
    pub jacobian_cond: f64,
    /// Solve time, µs (without the bound).
    pub elapsed_us: f64,
    /// Forces the currents produce through the model, N (per body).
    pub forces_n: Vec<Vector3<f64>>,
    /// Relative force error through the twin's true field, if asked.
    pub twin_force_error_rel: Option<f64>,
}

fn check_options(a: &AllocateArgs) -> Result<()> {
    let hexapole_only = [
        ("--force-pn", a.force_pn.is_some()),
        ("--method", a.method.is_some()),
        ("--sweep", a.sweep),
        ("--volume", a.volume),
        ("--write-table", a.write_table.is_some()),
        ("--points", a.points.is_some()),
    ];
    if let Some((name, _)) = hexapole_only.iter().find(|(_, set)| *set) {
        bail!("{name} is a hexapole option; a multicoil rig takes --pos-mm/--force-mn/--pos2-mm/--force2-mn or --requests");
    }
    Ok(())
}

/// Solve one problem (warm from `prev` when given, else cold).
/// Largest force per robot accepted, N (1 N: five orders of magnitude above the twin's
/// robots' weights; only absurd numbers are refused).
const MAX_FORCE_N: f64 = 1.0;

fn solve(
    model: &HarmonicFieldModel,
    bodies: &[BodyRequest],
    rig: &MulticoilRig,
    prev: Option<&[f64]>,
    starts: usize,
    twin: Option<&MulticoilField>,
) -> Result<Allocated> {
    for (j, b) in bodies.iter().enumerate() {
        if !model.contains(&b.pos_m) {
            bail!(
                "robot {} at {:?} mm is outside the field model's cube (half side {} mm)",
                j + 1,
                (b.pos_m * 1e3).as_slice(),
                model.scale_m() * 1e3
            );
        }
        let f = b.force_n.norm();
        if f.is_nan() || f > MAX_FORCE_N {
            bail!(
                "robot {}: |F| = {} mN; at most {} mN is accepted (a request beyond the coil \
                 limits is scaled by 002:(13))",
                j + 1,
                crate::args::num(f * 1e3),
                MAX_FORCE_N * 1e3
            );
        }
    }
    let p = Qcqp::new(model, bodies, rig.coils.current_limit_a)?;
    let t = Instant::now();
    let sol = match prev {
        Some(prev) => p.solve_warm(prev, starts, 1),
        None => p.solve_cold(starts, 1),
    };
    let elapsed_us = t.elapsed().as_secs_f64() * 1e6;
    let Some(sol) = sol else {
        bail!("no currents found for this request (no start reached a feasible point)");
    };
    if !sol
        .currents_a
        .iter()
        .all(|v| v.is_finite() && v.abs() <= rig.coils.current_limit_a * (1.0 + 1e-12))
    {
        bail!(
            "internal: allocation gave currents outside the limit: {:?}",
            sol.currents_a
        );
    }
    let lower_bound_a2 = p.sdp_bound().map_or(f64::NAN, |b| b.lower_bound_a2);
    let (_, jacobian_cond) = p.force_jacobian(&sol.currents_a);
    let f = p.forces_n(&sol.currents_a);
    let forces_n = f
        .chunks(3)
        .map(|c| Vector3::new(c[0], c[1], c[2]))
        .collect();
    let twin_force_error_rel = twin.map(|t| force_error_rel(t, bodies, &sol.currents_a));
    Ok(Allocated {
        solution: sol,
        lower_bound_a2,
        jacobian_cond,
        elapsed_us,
        forces_n,
        twin_force_error_rel,
    })
}

fn bodies_of(rig: &MulticoilRig, p: [[f64; 3]; 2], f: [[f64; 3]; 2]) -> [BodyRequest; 2] {
    std::array::from_fn(|j| BodyRequest {
        k_mag: rig.k_mag(j),
        pos_m: Vector3::from(p[j]),
        force_n: Vector3::from(f[j]),
    })
}

/// Run `allocate` on a multicoil rig.
pub fn run(rig: &MulticoilRig, a: &AllocateArgs) -> Result<String> {
    check_options(a)?;
    let model = rig.field_model(a.field.as_deref())?;
    let twin = if a.check_twin {
        Some(rig.twin_field()?)
    } else {
        None
    };
    let starts = a.starts.map_or(
        magservo_actuation::multicoil::allocation::COLD_STARTS,
        |s| s as usize,
    );
    if let Some(req) = &a.requests {
        let out = a
            .out
            .as_ref()
            .context("--requests needs --out CUR.csv for the currents")?;
        let mut inputs = vec![req.as_path()];
        if let Some(f) = &a.field {
            inputs.push(f.as_path());
        }
        refuse_overwrite(out, &inputs)?;
        let t = read_table(req, &REQUEST_COLUMNS)?;
        let n = model.n_coils();
        let mut headers: Vec<String> = (1..=n).map(|k| format!("I{k}_A")).collect();
        for h in [
            "force_error_rel",
            "sq_norm_a2",
            "lower_bound_a2",
            "saturated",
            "jacobian_cond",
            "elapsed_us",
        ] {
            headers.push(h.into());
        }
        if twin.is_some() {
            headers.push("twin_force_error_rel".into());
        }
        let mut rows = Vec::with_capacity(t.rows.len());
        let mut prev: Option<Vec<f64>> = None;
        let mut twin_errors = Vec::new();
        for (line, r) in t.rows.iter().enumerate() {
            let bodies = bodies_of(
                rig,
                [[r[0], r[1], r[2]], [r[3], r[4], r[5]]],
                [[r[6], r[7], r[8]], [r[9], r[10], r[11]]],
            );
            let warm = if a.cold { None } else { prev.as_deref() };
            let s = solve(&model, &bodies, rig, warm, starts, twin.as_ref())
                .with_context(|| format!("{} row {}", req.display(), line + 1))?;
            prev = Some(s.solution.currents_a.clone());
            let mut row = s.solution.currents_a.clone();
            row.extend([
                s.solution.force_error_rel,
                s.solution.sq_norm_a2,
                s.lower_bound_a2,
                f64::from(u8::from(s.solution.saturated)),
                s.jacobian_cond,
                s.elapsed_us,
            ]);
            if let Some(e) = s.twin_force_error_rel {
                row.push(e);
                twin_errors.push(e);
            }
            rows.push(row);
        }
        write_table(out, &headers, &rows)?;
        let mut text = format!(
            "{} requests allocated ({}), wrote {}\n",
            rows.len(),
            if a.cold {
                "each cold"
            } else {
                "warm from the previous row"
            },
            out.display()
        );
        if !twin_errors.is_empty() {
            twin_errors.sort_by(f64::total_cmp);
            let q = |f: f64| twin_errors[((twin_errors.len() - 1) as f64 * f).round() as usize];
            writeln!(
                text,
                "force error in the twin's true field: median {:.3}%, p95 {:.3}%, max {:.3}%",
                100.0 * q(0.5),
                100.0 * q(0.95),
                100.0 * q(1.0)
            )?;
        }
        return Ok(text);
    }
    let (Some(p1), Some(f1)) = (a.pos_mm, a.force_mn) else {
        bail!("a multicoil rig needs --pos-mm and --force-mn (robot 1), --pos2-mm and --force2-mn (robot 2), or --requests REQ.csv");
    };
    let (Some(p2), Some(f2)) = (a.pos2_mm, a.force2_mn) else {
        bail!("the multicoil allocation is for two robots: give --pos2-mm and --force2-mn too");
    };
    let mm = |v: [f64; 3]| v.map(|x| x * 1e-3);
    let bodies = bodies_of(rig, [mm(p1), mm(p2)], [mm(f1), mm(f2)]);
    let s = solve(&model, &bodies, rig, None, starts, twin.as_ref())?;
    if a.json {
        let j = serde_json::json!({
            "currents_a": s.solution.currents_a,
            "sq_norm_a2": s.solution.sq_norm_a2,
            "lower_bound_a2": s.lower_bound_a2,
            "certified": s.solution.certified,
            "saturated": s.solution.saturated,
            "force_error_rel": s.solution.force_error_rel,
            "forces_n": s.forces_n.iter().map(|f| [f.x, f.y, f.z]).collect::<Vec<_>>(),
            "jacobian_cond": s.jacobian_cond,
            "starts": s.solution.starts,
            "elapsed_us": s.elapsed_us,
            "twin_force_error_rel": s.twin_force_error_rel,
        });
        return Ok(format!("{j}\n"));
    }
    let mut t = String::new();
    writeln!(
        t,
        "two-robot allocation (002 III.D), {} coils, limit ±{} A",
        model.n_coils(),
        rig.coils.current_limit_a
    )?;
    writeln!(
        t,
        "currents (A): {}",
        s.solution
            .currents_a
            .iter()
            .map(|v| format!("{v:+.4}"))
            .collect::<Vec<_>>()
            .join(" ")
    )?;
    for (j, (b, f)) in bodies.iter().zip(&s.forces_n).enumerate() {
        writeln!(
            t,
            "robot {}: at {:?} mm, desired {:?} µN, produced {:?} µN",
            j + 1,
            (b.pos_m * 1e3).map(|v| (v * 1e3).round() / 1e3).as_slice(),
            (b.force_n * 1e6)
                .map(|v| (v * 1e4).round() / 1e4)
                .as_slice(),
            (f * 1e6).map(|v| (v * 1e4).round() / 1e4).as_slice()
        )?;
    }
    writeln!(
        t,
        "‖I‖² = {:.6} A² (SDP lower bound {:.6} A²{}), force error {:.1e}{}",
        s.solution.sq_norm_a2,
        s.lower_bound_a2,
        if s.solution.certified {
            ", certified global"
        } else {
            ""
        },
        s.solution.force_error_rel,
        if s.solution.saturated {
            " (saturated: scaled by 002:(13))"
        } else {
            ""
        }
    )?;
    writeln!(
        t,
        "Jacobian 002:(16) condition {:.3e}; {} start(s), {:.0} µs",
        s.jacobian_cond, s.solution.starts, s.elapsed_us
    )?;
    if let Some(e) = s.twin_force_error_rel {
        writeln!(t, "force error in the twin's true field: {:.3}%", 100.0 * e)?;
    }
    Ok(t)
}
