//! `magservo servo --task grid | circles`: the positioning and trajectory experiments of
//! 001 IV.B–C on the twin, each run twice — with the rig's optimal allocation and with the
//! constant-constraint allocation 001:(2)–(5) — and compared side by side.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, Result};
use magservo_actuation::AllocationMethod;
use magservo_core::{Capture, Frame, TruthSource};
use magservo_servo::schedule;
use magservo_sim::HexapoleTwin;
use nalgebra::Vector3;

use crate::pipeline::{build_stages, current_allocator, twin_estimator, TickRecord};
use crate::rig::{Measurement, Rig};
use crate::runtime::{run_lockstep, Ending};
use crate::servo_cmd::{ServoArgs, ServoSummary, Task};
use magservo_servo::stats::AxisStats;

/// Statistics of one analysed window (a grid position or a circle).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WindowStats {
    /// What the window is (grid point or circle).
    pub label: String,
    /// Nominal target (grid) or circle centre, µm.
    pub target_um: [f64; 3],
    /// Samples.
    pub samples: u64,
    /// Mean of measured minus target (grid: steady-state error; circles: tracking error), nm.
    pub mean_error_nm: [f64; 3],
    /// Standard deviation of the measured position about the target (Brownian motion), nm.
    pub std_nm: [f64; 3],
    /// Mean absolute current per coil, A.
    pub mean_abs_current_a: [f64; 6],
    /// Mean of the current vector's norm, A.
    pub mean_current_norm_a: f64,
}

#[derive(Default)]
struct Acc {
    err: AxisStats,
    abs_current: [f64; 6],
    norm: f64,
    n: u64,
}

fn run_once(
    args: &ServoArgs,
    rig: &Rig,
    method: AllocationMethod,
) -> Result<(Vec<WindowStats>, Ending, u64, f64)> {
    let dt = rig.dt_s();
    let start = Vector3::new(
        rig.twin.start_um[0],
        rig.twin.start_um[1],
        rig.twin.start_um[2],
    ) * 1e-6;
    let speed = rig.servo.max_speed_um_per_s * 1e-6;
    let built = match args.task {
        Task::Grid => schedule::grid(start, speed, dt, args.seconds.unwrap_or(10.0)),
        Task::Circles => schedule::circles(start, speed, dt, args.seconds),
        _ => anyhow::bail!("not a path task"),
    };
    let schedule::Schedule {
        path,
        windows,
        ticks,
    } = built.map_err(|e| anyhow::anyhow!("--seconds: {e}"))?;
    let mut twin = HexapoleTwin::new(rig.twin_config(args.seed.value)?)?;
    let (track, mut control, _) = build_stages(rig, &mut twin)?;
    control.allocator.allocator = current_allocator(rig, method)?;
    control.controller.reference.path = Some(path.clone());
    let (camera, coils, handle) = twin.into_handles();
    let mut estimator = twin_estimator(rig, track, &handle, args.seed.value)?;
    let mut acc: Vec<Acc> = windows.iter().map(|_| Acc::default()).collect();
    let mut wi = 0usize;
    #[cfg(feature = "rerun")]
    let mut rr = args
        .rerun
        .as_ref()
        .map(|p| {
            crate::rerun_log::TwinRunLog::create(p, method.name(), args.record_frame_every, &handle)
        })
        .transpose()?;
    let mut recorder = crate::record::Recorder::for_run(
        args.record.as_deref(),
        method.name(),
        &format!("{:?} task, {} allocation", args.task, method.name()),
        rig,
        args.seed.value,
        args.record_frame_every,
    )?;
    let mut sink = |frame: &Frame, rec: &TickRecord| -> Result<()> {
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            r.log(frame, rec)?;
        }
        let capture = frame.capture_tick(dt);
        if let Some(r) = recorder.as_mut() {
            r.push_tick(frame, rec, handle.ground_truth(frame).as_ref())?;
        }
        while wi < windows.len() && capture >= windows[wi].to {
            wi += 1;
        }
        if wi < windows.len() && capture >= windows[wi].from {
            if let Some(t) = &rec.track {
                // Compare with the target at the capture time (the set-point the bead was
                // asked to be at when the frame was taken).
                acc[wi].err.push(t.position.pos_m - path.target_at(capture));
                let i = &rec.command().values;
                for (a, c) in acc[wi].abs_current.iter_mut().zip(i) {
                    *a += c.abs();
                }
                acc[wi].norm += i.iter().map(|c| c * c).sum::<f64>().sqrt();
                acc[wi].n += 1;
            }
        }
        Ok(())
    };
    let (mut source, mut coils) = (camera, coils);
    let started = Instant::now();
    let ending = run_lockstep(
        &mut source,
        &mut coils,
        &mut estimator,
        &mut control,
        ticks,
        &mut sink,
    )?;
    let wall = started.elapsed().as_secs_f64();
    #[cfg(feature = "rerun")]
    if let Some(r) = rr.take() {
        r.finish()?;
    }
    let stats = windows
        .iter()
        .zip(&acc)
        .map(|(w, a)| {
            let n = a.n.max(1) as f64;
            let (m, s) = (a.err.mean(), a.err.std());
            WindowStats {
                label: w.label.clone(),
                target_um: w.target_um,
                samples: a.n,
                mean_error_nm: [m[0] * 1e9, m[1] * 1e9, m[2] * 1e9],
                std_nm: [s[0] * 1e9, s[1] * 1e9, s[2] * 1e9],
                mean_abs_current_a: a.abs_current.map(|v| v / n),
                mean_current_norm_a: a.norm / n,
            }
        })
        .collect();
    Ok((stats, ending, ticks, wall))
}

fn mean3(rows: &[WindowStats], f: impl Fn(&WindowStats) -> [f64; 3]) -> [f64; 3] {
    let n = rows.len().max(1) as f64;
    let mut m = [0.0; 3];
    for r in rows {
        let v = f(r);
        for k in 0..3 {
            m[k] += v[k] / n;
        }
    }
    m
}

/// Run a path task with the rig's optimal method and with constant constraints.
pub fn run(args: &ServoArgs, mut rig: Rig) -> Result<ServoSummary> {
    if args.task == Task::Circles && rig.servo.integral_time_ms.is_none() {
        // 001 IV.C tracks the circles with a PI law.
        rig.servo.integral_time_ms = Some(12.0);
    }
    let optimal = if rig.allocation.method == AllocationMethod::Constant {
        AllocationMethod::LsNewton
    } else {
        rig.allocation.method
    };
    let mut s = String::new();
    writeln!(
        s,
        "magservo servo --task {}: hexapole twin, seed {}, {} measurement, K_p = {:.3} pN/um{}, set-point speed {} um/s",
        if args.task == Task::Grid { "grid (001 IV.B, Fig.9-12)" } else { "circles (001 IV.C, Fig.13-15)" },
        args.seed.value,
        if rig.twin.measurement == Measurement::Ideal {
            "ideal (true position + noise; images, tracker and drift skipped)"
        } else {
            "image"
        },
        rig.gain_n_per_m() * 1e6,
        rig.servo.integral_time_ms.map(|t| format!(", PI with T_i = {t} ms")).unwrap_or_default(),
        rig.servo.max_speed_um_per_s
    )?;
    let mut results = Vec::new();
    let mut all_completed = true;
    for method in [optimal, AllocationMethod::Constant] {
        let (rows, ending, ticks, wall) = run_once(args, &rig, method)
            .with_context(|| format!("{} allocation", method.name()))?;
        writeln!(
            s,
            "{}: {} ticks in {:.1} s wall, {:?}",
            method.name(),
            ticks,
            wall,
            ending
        )?;
        all_completed &= matches!(ending, Ending::Completed);
        results.push((method, rows));
    }
    let (opt, con) = (&results[0].1, &results[1].1);
    writeln!(
        s,
        "\n{:<14} | {:^38} | {:^38}",
        "",
        format!("{} allocation", results[0].0.name()),
        "constant constraints"
    )?;
    writeln!(
        s,
        "{:<14} | {:>24} {:>13} | {:>24} {:>13}",
        if args.task == Task::Grid {
            "position"
        } else {
            "circle"
        },
        "error x,y,z [nm]",
        "std [nm] |I|",
        "error x,y,z [nm]",
        "std [nm] |I|"
    )?;
    for (a, b) in opt.iter().zip(con) {
        let fmt = |r: &WindowStats| {
            format!(
                "{:>7.1} {:>7.1} {:>7.1} {:>5.1}/{:>5.1}/{:>5.1} {:>5.3}",
                r.mean_error_nm[0],
                r.mean_error_nm[1],
                r.mean_error_nm[2],
                r.std_nm[0],
                r.std_nm[1],
                r.std_nm[2],
                r.mean_current_norm_a
            )
        };
        writeln!(s, "{:<14} | {} | {}", a.label, fmt(a), fmt(b))?;
    }
    let smaller_i = opt
        .iter()
        .zip(con)
        .filter(|(a, b)| a.mean_current_norm_a < b.mean_current_norm_a)
        .count();
    let smaller_std = opt
        .iter()
        .zip(con)
        .filter(|(a, b)| a.std_nm.iter().sum::<f64>() < b.std_nm.iter().sum::<f64>())
        .count();
    let (so, sc) = (mean3(opt, |r| r.std_nm), mean3(con, |r| r.std_nm));
    let abs_err = |r: &WindowStats| r.mean_error_nm.map(f64::abs);
    let (eo, ec) = (mean3(opt, abs_err), mean3(con, abs_err));
    let io = opt.iter().map(|r| r.mean_current_norm_a).sum::<f64>() / opt.len().max(1) as f64;
    let ic = con.iter().map(|r| r.mean_current_norm_a).sum::<f64>() / con.len().max(1) as f64;
    writeln!(
        s,
        "\nmean over {} windows:        |error| x,y,z [nm]      std x,y,z [nm]        |I| [A]",
        opt.len()
    )?;
    writeln!(
        s,
        "  {:<24} {:>6.1} {:>6.1} {:>6.1}   {:>6.1} {:>6.1} {:>6.1}   {:>8.3}",
        results[0].0.name(),
        eo[0],
        eo[1],
        eo[2],
        so[0],
        so[1],
        so[2],
        io
    )?;
    writeln!(
        s,
        "  {:<24} {:>6.1} {:>6.1} {:>6.1}   {:>6.1} {:>6.1} {:>6.1}   {:>8.3}",
        "constant", ec[0], ec[1], ec[2], sc[0], sc[1], sc[2], ic
    )?;
    writeln!(s, "optimal allocation: smaller currents at {smaller_i}/{n}, smaller Brownian std at {smaller_std}/{n}", n = opt.len())?;
    if let Some(p) = &args.out {
        let mut csv = crate::csv_io::CsvText::new(&[
            "method",
            "window",
            "target_x_um",
            "target_y_um",
            "target_z_um",
            "samples",
            "error_x_nm",
            "error_y_nm",
            "error_z_nm",
            "std_x_nm",
            "std_y_nm",
            "std_z_nm",
            "i1_a",
            "i2_a",
            "i3_a",
            "i4_a",
            "i5_a",
            "i6_a",
            "current_norm_a",
        ])?;
        for (m, rows) in &results {
            for r in rows {
                let mut row = Vec::from(crate::cells![
                    m.name(),
                    r.label,
                    r.target_um[0],
                    r.target_um[1],
                    r.target_um[2],
                    r.samples
                ]);
                let values = r
                    .mean_error_nm
                    .iter()
                    .chain(&r.std_nm)
                    .chain(&r.mean_abs_current_a);
                row.extend(values.map(f64::to_string));
                row.push(r.mean_current_norm_a.to_string());
                csv.push(&row)?;
            }
        }
        csv.write(p)?;
        writeln!(s, "wrote {}", p.display())?;
    }
    let json = serde_json::json!({
        "task": args.task,
        "seed": args.seed.value,
        "measurement": rig.twin.measurement,
        "gain_pn_per_um": rig.gain_n_per_m() * 1e6,
        "completed": all_completed,
        "methods": results.iter().map(|(m, rows)| serde_json::json!({"method": m.name(), "windows": rows})).collect::<Vec<_>>(),
        "optimal_smaller_currents": smaller_i,
        "optimal_smaller_std": smaller_std,
    });
    Ok(ServoSummary::of_task(
        s,
        all_completed,
        "a task run stopped early",
        json,
    ))
}
