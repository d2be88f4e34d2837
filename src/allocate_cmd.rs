//! `magservo allocate`: one allocation through the forward model, the 001:Fig.6 error sweep,
//! and the 001:Fig.7 force production volumes.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use magservo_actuation::evaluation::{error_sweep, force_volume};
use magservo_actuation::{
    check_output, check_request, saturate_keeping_direction, valid_region_radius_m,
    AllocationMethod, Allocator, QuadraticForceModel,
};
use nalgebra::Vector3;

use crate::pipeline::{current_allocator, voltage_allocator};
use crate::rig::Rig;

/// Which force model the allocation inverts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModelKind {
    /// Current-based model 001:(1): coil currents, A.
    Current,
    /// Flux-based model 000:(5): Hall-sensor voltages, V (voltage allocation 000:(6)).
    Flux,
}

/// Coordinates of `--pos-um` and `--force-pn`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CoordFrame {
    /// The actuation frame A (pole axes; the papers' allocation frame).
    Actuation,
    /// The measurement frame M (z along the optical axis).
    Measurement,
}

/// Options of `magservo allocate`.
#[derive(Debug, Clone, Args)]
pub struct AllocateArgs {
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// Probe position, µm.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, default_value = "0,0,0")]
    pub pos_um: [f64; 3],
    /// Desired force, pN.
    #[arg(long, value_name = "FX,FY,FZ", value_parser = crate::args::parse_xyz, allow_hyphen_values = true)]
    pub force_pn: Option<[f64; 3]>,
    /// constant, exact, taylor, ls or ls-newton. Default: the rig's (ls-newton).
    #[arg(long, value_name = "METHOD")]
    pub method: Option<AllocationMethod>,
    /// Force model: current (001:(1), currents in A) or flux (000:(5), voltages in V).
    #[arg(long, value_enum, default_value_t = ModelKind::Current)]
    pub model: ModelKind,
    /// Frame of --pos-um and --force-pn.
    #[arg(long, value_enum, default_value_t = CoordFrame::Actuation)]
    pub frame: CoordFrame,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Print 001:Fig.6: max percent error against distance from the centre, every method.
    #[arg(long, conflicts_with_all = ["volume", "force_pn"])]
    pub sweep: bool,
    /// Print 001:Fig.7: force production volume at (0,0,0), (20,0,0), (40,0,0) µm, optimal
    /// (the chosen method) against constant constraints, under the coil limit.
    #[arg(long, conflicts_with_all = ["sweep", "force_pn"])]
    pub volume: bool,
    /// Sweep/volume: grid points per axis of the ±45 µm cube (sweep) / force directions (volume).
    #[arg(long, value_name = "N")]
    pub points: Option<usize>,
    /// Sweep: magnitude of the desired force, pN (matters for the constant-constraint model).
    #[arg(long, default_value_t = 10.0, value_name = "PN")]
    pub sweep_force_pn: f64,
    /// Write the method's direction table D(φ, θ) (taylor, ls, ls-newton) as CSV and exit:
    /// one row per node, octant and input with the ten coefficients of 𝒫ᵀD𝒫.
    #[arg(long, value_name = "FILE.csv", conflicts_with_all = ["sweep", "volume", "force_pn"])]
    pub write_table: Option<PathBuf>,
    /// Sweep/volume: also write the table as CSV. Multicoil `--requests`: the currents, one
    /// row per request: I1_A..IN_A,force_error_rel,sq_norm_a2,lower_bound_a2,saturated,
    /// jacobian_cond,elapsed_us (and twin_force_error_rel with --check-twin).
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Multicoil: the field model (default: the rig's `[field] model`).
    #[arg(long, value_name = "FIELD.toml", help_heading = "Multicoil rig (002)")]
    pub field: Option<PathBuf>,
    /// Multicoil: robot 1's position, mm.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, help_heading = "Multicoil rig (002)")]
    pub pos_mm: Option<[f64; 3]>,
    /// Multicoil: the magnetic force robot 1 needs, mN.
    #[arg(long, value_name = "FX,FY,FZ", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, help_heading = "Multicoil rig (002)")]
    pub force_mn: Option<[f64; 3]>,
    /// Multicoil: robot 2's position, mm.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, help_heading = "Multicoil rig (002)")]
    pub pos2_mm: Option<[f64; 3]>,
    /// Multicoil: the magnetic force robot 2 needs, mN.
    #[arg(long, value_name = "FX,FY,FZ", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, help_heading = "Multicoil rig (002)")]
    pub force2_mn: Option<[f64; 3]>,
    /// Multicoil: a CSV of requests, p1x_m,p1y_m,p1z_m,p2x_m,p2y_m,p2z_m,F1x_N,F1y_N,F1z_N,
    /// F2x_N,F2y_N,F2z_N per row (with --out CUR.csv); each row is solved warm from the
    /// previous one (a trajectory) unless --cold.
    #[arg(long, value_name = "REQ.csv", help_heading = "Multicoil rig (002)")]
    pub requests: Option<PathBuf>,
    /// Multicoil: solve every request cold (multi-start), not warm from the previous row.
    #[arg(long, help_heading = "Multicoil rig (002)")]
    pub cold: bool,
    /// Multicoil: starts of a cold solve (the SDP relaxation's currents first).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=10000), help_heading = "Multicoil rig (002)")]
    pub starts: Option<u32>,
    /// Multicoil: also evaluate the currents in the twin's true field (the force error a
    /// model error causes).
    #[arg(long, help_heading = "Multicoil rig (002)")]
    pub check_twin: bool,
}

fn load_rig(path: &Option<PathBuf>) -> Result<Rig> {
    crate::rig::load_hexapole(path.as_deref())
}

type Vec6 = nalgebra::SVector<f64, 6>;

/// The model, its allocator, and the map from its inputs to the static coil currents (A) that
/// the coil limit applies to: identity for currents; `k_A B⁻¹ v` for Hall voltages (the DC
/// gain of 000:(7) is B).
type Inverse = (
    QuadraticForceModel,
    Box<dyn Allocator + Send>,
    Box<dyn Fn(&Vec6) -> Vec6>,
);

fn allocator_for(rig: &Rig, kind: ModelKind, method: AllocationMethod) -> Result<Inverse> {
    match kind {
        ModelKind::Current => Ok((
            rig.force_model()?.quadratic(),
            current_allocator(rig, method)?,
            Box::new(|u: &Vec6| *u),
        )),
        ModelKind::Flux => {
            let a = voltage_allocator(rig, method)?;
            let m = rig.flux_force_model().quadratic()?;
            let amps_per_volt = rig.static_amps_per_volt()?;
            Ok((m, a, Box::new(move |v: &Vec6| amps_per_volt * v)))
        }
    }
}

/// Largest force `allocate` accepts, pN (1 µN: orders of magnitude beyond any rig's reach; a
/// request beyond the coil limit is scaled, so this only refuses absurd numbers).
pub const MAX_FORCE_PN: f64 = 1e6;

/// Run `magservo allocate`; returns the text to print.
pub fn run(args: &AllocateArgs) -> Result<String> {
    if let Some(path) = &args.rig.file {
        if let crate::rig::RigFile::Multicoil(rig) = crate::rig::RigFile::load(path)? {
            return crate::multicoil_cmd::run(&rig, args);
        }
    }
    let multicoil_only = [
        ("--field", args.field.is_some()),
        ("--pos-mm", args.pos_mm.is_some()),
        ("--force-mn", args.force_mn.is_some()),
        ("--pos2-mm", args.pos2_mm.is_some()),
        ("--force2-mn", args.force2_mn.is_some()),
        ("--requests", args.requests.is_some()),
        ("--cold", args.cold),
        ("--starts", args.starts.is_some()),
        ("--check-twin", args.check_twin),
    ];
    if let Some((name, _)) = multicoil_only.iter().find(|(_, set)| *set) {
        bail!("{name} is a multicoil option: pass --rig rigs/batmag.toml");
    }
    let rig = load_rig(&args.rig.file)?;
    let method = args.method.unwrap_or(rig.allocation.method);
    if let Some(n) = args.points {
        let (lo, hi) = if args.volume { (6, 100_000) } else { (2, 41) };
        crate::args::check_count("--points", n as u64, lo, hi)?;
    }
    crate::args::check_range("--sweep-force-pn", args.sweep_force_pn, 1e-6, MAX_FORCE_PN)?;
    if args.sweep {
        return sweep(&rig, args);
    }
    if args.volume {
        return volume(&rig, args, method);
    }
    if let Some(p) = &args.write_table {
        use magservo_actuation::inverse_table::TableKind;
        let kind = match method {
            AllocationMethod::Taylor => TableKind::Taylor,
            AllocationMethod::Ls | AllocationMethod::LsNewton => TableKind::LeastSquares,
            m => bail!(
                "--write-table: method {} has no table (use taylor, ls or ls-newton)",
                m.name()
            ),
        };
        let model = match args.model {
            ModelKind::Current => rig.force_model()?.quadratic(),
            ModelKind::Flux => rig.flux_force_model().quadratic()?,
        };
        let table = magservo_actuation::table_for(&model, &rig.table_config(), kind)?;
        crate::csv_io::write_text(p, &table.to_csv())?;
        return Ok(format!(
            "wrote {} ({} directions x 8 octants x 6 inputs, {} seam cells)\n",
            p.display(),
            table.grid.len(),
            table.seam_cells()
        ));
    }
    let Some(force_pn) = args.force_pn else {
        bail!("give --force-pn fx,fy,fz (or --sweep / --volume)");
    };
    let force_norm_pn = force_pn.iter().fold(0.0_f64, |a, f| a.hypot(*f));
    if force_norm_pn > MAX_FORCE_PN {
        bail!(
            "--force-pn {force_pn:?}: |F| = {force_norm_pn:.3e} pN; at most {MAX_FORCE_PN:e} pN \
             is accepted (requests beyond the coil limit are scaled, direction kept)"
        );
    }
    let frames = rig.frames()?;
    let to_a = |v: [f64; 3]| {
        let v = Vector3::new(v[0], v[1], v[2]);
        match args.frame {
            CoordFrame::Actuation => v,
            CoordFrame::Measurement => frames.a_from_m(&v),
        }
    };
    let pos_a = to_a(args.pos_um) * 1e-6;
    let force_a = to_a(force_pn) * 1e-12;
    let (model, alloc, to_currents) = allocator_for(&rig, args.model, method)?;
    let region = valid_region_radius_m(rig.actuator.pole_distance_um * 1e-6);
    check_request(&force_a, &pos_a, region).context("--pos-um")?;
    let t0 = Instant::now();
    let raw = alloc.allocate(&force_a, &pos_a).context("allocation")?;
    check_output(&raw).context("allocation")?;
    let took = t0.elapsed();
    // Direction-keeping saturation at the coil limit: inputs and currents scale together.
    let (_, scale) = saturate_keeping_direction(&to_currents(&raw), rig.actuator.max_current_a);
    let inputs = raw * scale;
    let currents = to_currents(&inputs);
    let achieved_a = model.force_a(&pos_a, &inputs);
    let error_percent = if force_a.norm() > 0.0 {
        (achieved_a - force_a).norm() / force_a.norm() * 100.0
    } else {
        achieved_a.norm() * 1e12 * 100.0
    };
    let from_a = |v: Vector3<f64>| match args.frame {
        CoordFrame::Actuation => v,
        CoordFrame::Measurement => frames.m_from_a(&v),
    };
    let achieved = from_a(achieved_a) * 1e12;
    let (key, unit) = match args.model {
        ModelKind::Current => ("currents_a", "A"),
        ModelKind::Flux => ("voltages_v", "V"),
    };
    if args.json {
        let mut obj = serde_json::json!({
            "method": method.name(),
            "model": format!("{:?}", args.model).to_lowercase(),
            "frame": format!("{:?}", args.frame).to_lowercase(),
            "pos_um": args.pos_um,
            "requested_force_pn": force_pn,
            key: inputs.as_slice(),
            "force_pn": achieved.as_slice(),
            "error_percent": error_percent,
            "saturated": scale < 1.0,
            "scale": scale,
            "input_norm": inputs.norm(),
            "elapsed_us": took.as_secs_f64() * 1e6,
        });
        if scale < 1.0 {
            obj["unlimited_inputs"] = serde_json::json!(raw.as_slice());
        }
        if args.model == ModelKind::Flux {
            obj["coil_currents_a"] = serde_json::json!(currents.as_slice());
        }
        return Ok(format!("{obj}\n"));
    }
    let mut s = String::new();
    writeln!(
        s,
        "magservo allocate: {} allocation, {} model, {} frame",
        method.name(),
        format!("{:?}", args.model).to_lowercase(),
        format!("{:?}", args.frame).to_lowercase()
    )?;
    writeln!(
        s,
        "position  {:>9.3} {:>9.3} {:>9.3} um",
        args.pos_um[0], args.pos_um[1], args.pos_um[2]
    )?;
    writeln!(
        s,
        "requested {:>9.4} {:>9.4} {:>9.4} pN",
        force_pn[0], force_pn[1], force_pn[2]
    )?;
    writeln!(
        s,
        "achieved  {:>9.4} {:>9.4} {:>9.4} pN  (forward model)",
        achieved[0], achieved[1], achieved[2]
    )?;
    writeln!(s, "error     {error_percent:.6} %")?;
    write!(s, "{key:<9}")?;
    for v in inputs.iter() {
        write!(s, " {v:>9.5}")?;
    }
    writeln!(s, " {unit}   (norm {:.5} {unit})", inputs.norm())?;
    if args.model == ModelKind::Flux {
        write!(s, "{:<9}", "currents")?;
        for v in currents.iter() {
            write!(s, " {v:>9.5}")?;
        }
        writeln!(s, " A   (static, k_A B^-1 v)")?;
    }
    if scale < 1.0 {
        writeln!(s, "saturated: the request needs {:.3} A in one coil; all inputs scaled by {scale:.4}, force by {:.4} (direction kept)", to_currents(&raw).amax(), scale * scale)?;
    }
    writeln!(s, "allocation took {:.2} us", took.as_secs_f64() * 1e6)?;
    Ok(s)
}

fn sweep(rig: &Rig, args: &AllocateArgs) -> Result<String> {
    let model = rig.force_model()?.quadratic();
    let methods = AllocationMethod::ALL;
    let allocs: Vec<Box<dyn Allocator + Send>> = methods
        .iter()
        .map(|&m| current_allocator(rig, m))
        .collect::<Result<_>>()?;
    let refs: Vec<&dyn Allocator> = allocs
        .iter()
        .map(|a| a.as_ref() as &dyn Allocator)
        .collect();
    let n = args.points.unwrap_or(7);
    let half = rig.allocation.ls_half_range_um * 1e-6;
    let rows = error_sweep(
        &model,
        &refs,
        half,
        n,
        100,
        args.sweep_force_pn * 1e-12,
        5e-6,
    )?;
    let mut s = String::new();
    writeln!(
        s,
        "001:Fig.6 - max percent error |F_real - F_d|/|F_d| x 100 against R = |p|"
    )?;
    writeln!(
        s,
        "{n}^3 positions in the +-{:.0} um cube (frame A) x 100 directions, |F_d| = {} pN",
        half * 1e6,
        args.sweep_force_pn
    )?;
    write!(s, "{:>12} {:>8}", "R [um]", "samples")?;
    for m in methods {
        write!(s, " {:>12}", m.name())?;
    }
    writeln!(s)?;
    let mut header = Vec::from(crate::cells!["r_min_um", "r_max_um", "samples"]);
    header.extend(
        methods
            .iter()
            .map(|m| format!("{}_max_error_percent", m.name())),
    );
    let mut csv = crate::csv_io::CsvText::new(&header)?;
    for r in &rows {
        write!(s, "{:>5.0} - {:<4.0} {:>8}", r.r_um.0, r.r_um.1, r.samples)?;
        let mut row = Vec::from(crate::cells![r.r_um.0, r.r_um.1, r.samples]);
        for e in &r.max_error_percent {
            write!(s, " {e:>12.4}")?;
            row.push(e.to_string());
        }
        writeln!(s)?;
        csv.push(&row)?;
    }
    if let Some(p) = &args.out {
        csv.write(p)?;
        writeln!(s, "wrote {}", p.display())?;
    }
    Ok(s)
}

fn volume(rig: &Rig, args: &AllocateArgs, method: AllocationMethod) -> Result<String> {
    if method == AllocationMethod::Constant {
        bail!("--volume compares an optimal method with constant constraints; choose --method exact, taylor, ls or ls-newton");
    }
    let opt = current_allocator(rig, method)?;
    let constant = current_allocator(rig, AllocationMethod::Constant)?;
    let limit = rig.actuator.max_current_a;
    let n = args.points.unwrap_or(200);
    let mut s = String::new();
    writeln!(
        s,
        "001:Fig.7 - force production volume under the {limit} A coil limit ({n} directions)"
    )?;
    writeln!(
        s,
        "{:>16} {:>10} {:>14} {:>9} {:>9} {:>9} {:>8}",
        "position [um]", "method", "volume [pN^3]", "min [pN]", "mean [pN]", "max [pN]", "ratio"
    )?;
    let mut csv = crate::csv_io::CsvText::new(&[
        "x_um",
        "y_um",
        "z_um",
        "method",
        "volume_pn3",
        "min_pn",
        "mean_pn",
        "max_pn",
    ])?;
    for x in [0.0, 20.0, 40.0] {
        let p = Vector3::new(x * 1e-6, 0.0, 0.0);
        let vo = force_volume(opt.as_ref(), &p, limit, n, 1e-9)?;
        let vc = force_volume(constant.as_ref(), &p, limit, n, 1e-9)?;
        for (name, v, ratio) in [
            (method.name(), &vo, vo.volume_pn3 / vc.volume_pn3),
            ("constant", &vc, 1.0),
        ] {
            writeln!(
                s,
                "{:>16} {:>10} {:>14.1} {:>9.2} {:>9.2} {:>9.2} {:>8.2}",
                format!("({x:.0},0,0)"),
                name,
                v.volume_pn3,
                v.min_pn,
                v.mean_pn,
                v.max_pn,
                ratio
            )?;
            csv.push(&crate::cells![
                x,
                0,
                0,
                name,
                v.volume_pn3,
                v.min_pn,
                v.mean_pn,
                v.max_pn
            ])?;
        }
    }
    if let Some(p) = &args.out {
        csv.write(p)?;
        writeln!(s, "wrote {}", p.display())?;
    }
    Ok(s)
}
