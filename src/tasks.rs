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
use magservo_servo::schedule::{MethodComparison, MethodWindows, WindowAnalysis, WindowStats};

/// `servo --task grid | circles --json`: the run's settings and its [`MethodComparison`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct PathTaskReport {
    /// The task.
    pub task: Task,
    /// Seed.
    pub seed: u64,
    /// Ideal or image measurement.
    pub measurement: Measurement,
    /// Proportional gain, pN/µm.
    pub gain_pn_per_um: f64,
    /// Both runs ran to the end.
    pub completed: bool,
    /// Both allocations, window by window.
    #[serde(flatten)]
    pub comparison: MethodComparison,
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
    let mut analysis = WindowAnalysis::new(&windows);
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
        // Compared with the target at the capture time (the set-point the bead was asked to
        // be at when the frame was taken).
        let error = rec
            .track
            .as_ref()
            .map(|t| t.position.pos_m - path.target_at(capture));
        analysis.push(capture, error, &rec.command().values);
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
    Ok((analysis.finish(), ending, ticks, wall))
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
    let mut runs = Vec::new();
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
        runs.push(MethodWindows {
            method: method.name().to_string(),
            windows: rows,
        });
    }
    let [optimal_run, constant_run]: [MethodWindows; 2] = runs
        .try_into()
        .map_err(|_| anyhow::anyhow!("a path task runs two allocations"))?;
    let window_kind = if args.task == Task::Grid {
        "position"
    } else {
        "circle"
    };
    let comparison = MethodComparison::new(optimal_run, constant_run, window_kind);
    write!(s, "{comparison}")?;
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
        for run in &comparison.methods {
            for r in &run.windows {
                let mut row = Vec::from(crate::cells![
                    run.method,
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
    let report = PathTaskReport {
        task: args.task,
        seed: args.seed.value,
        measurement: rig.twin.measurement,
        gain_pn_per_um: rig.gain_n_per_m() * 1e6,
        completed: all_completed,
        comparison,
    };
    Ok(ServoSummary::of_task(
        s,
        all_completed,
        "a task run stopped early",
        serde_json::to_value(&report)?,
    ))
}
