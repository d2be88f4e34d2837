//! `magservo servo --task indent`: interaction-force control of the probe on the twin's cell
//! surface, 000 IV.D — approach at 0.5 pN, contact, `f_Id = 0.5 pN + 10 pN (1 − cos ωt)` at
//! 1, 10 and 100 Hz (one run each), release. The controller is
//! `magservo_servo::indent` (predictor 000:(26), motion stabiliser, Kalman estimator
//! 000:(30)–(34)); the sample is `magservo_sim::cell` (`[cell]` of the rig).
//!
//! Reported per frequency over the indentation cycles: the force error `f_m − f_Id` (f_m the
//! magnetic force the twin actually applied over the tick: the allocation's error is in it),
//! the interaction force's error (the surface's elastic plus damping force on the probe,
//! which also carries the thermal force and the probe's drag), the indentation-gain estimate
//! against the twin's true 000:(25) (shallow versus deep, and its lag by cross-correlation).

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, Result};
use magservo_core::{Frame, TruthSource};
use magservo_servo::contact::{
    IndentPhase, IndentRecord, IndentSample, IndentSchedule, IndentStage, IndentStats, SurfaceTruth,
};
use magservo_servo::indent::{IndentConfig, IndentController};
use magservo_sim::HexapoleTwin;

use crate::pipeline::{build_stages, twin_estimator, TickRecord};
use crate::rig::{Measurement, Rig};
use crate::runtime::{run_lockstep, Ending};
use crate::servo_cmd::{ServoArgs, ServoSummary};

/// 000 IV.D: the three indentation frequencies, Hz.
pub const INDENT_FREQUENCIES_HZ: [f64; 3] = [1.0, 10.0, 100.0];
/// 000 IV.D: contact force, N.
const CONTACT_FORCE_N: f64 = 0.5e-12;
/// 000 IV.D: amplitude of `10 pN (1 + cos ωt)`, N.
const AMPLITUDE_N: f64 = 10e-12;

fn run_once(
    args: &ServoArgs,
    rig: &Rig,
    freq_hz: f64,
    seconds: f64,
) -> Result<(IndentStats, Vec<IndentSample>, Ending, f64)> {
    let dt = rig.dt_s();
    let ticks_of = |s: f64| (s / dt).round() as u64;
    let cycles = ((seconds * freq_hz).round() as u64).max(1);
    let schedule = IndentSchedule {
        contact_force_n: CONTACT_FORCE_N,
        amplitude_n: AMPLITUDE_N,
        freq_hz,
        contact_ticks: ticks_of(0.3),
        indent_ticks: ticks_of(cycles as f64 / freq_hz),
        release_ticks: ticks_of(0.2),
        approach_limit_ticks: ticks_of(0.25),
        dt_s: dt,
    };
    let mut cfg = rig.twin_config(args.seed.value)?;
    cfg.cell = Some(rig.cell_surface());
    let start_z = cfg.start_pos_m.z;
    let mut twin = HexapoleTwin::new(cfg)?;
    let gamma = twin.drag_n_s_per_m();
    let (track, mut control, _) = build_stages(rig, &mut twin)?;
    let mut ctl_cfg = IndentConfig::new(
        rig.gain_n_per_m(),
        dt,
        gamma,
        rig.medium.temperature_k,
        z_noise_nm(rig) * 1e-9,
    );
    ctl_cfg.gain_exponent = args.gain_exponent;
    control.controller.indent = Some(IndentStage::new(
        IndentController::new(ctl_cfg, -start_z).context("starting the indentation controller")?,
        schedule,
    ));
    let (camera, coils, handle) = twin.into_handles();
    let mut estimator = twin_estimator(rig, track, &handle, args.seed.value)?;
    // The approach over the default 0.2 µm gap at 0.5 pN takes ~30 ticks; the runtime runs
    // the longest schedule and the ticks after `Done` are left out.
    let total = schedule.approach_limit_ticks
        + schedule.contact_ticks
        + schedule.indent_ticks
        + schedule.release_ticks;
    let mut records: Vec<(u64, IndentRecord)> = Vec::new();
    let mut done_at = None;
    #[cfg(feature = "rerun")]
    let mut rr = args
        .rerun
        .as_ref()
        .map(|p| {
            crate::rerun_log::TwinRunLog::create(
                p,
                &format!("{freq_hz}hz"),
                args.record_frame_every,
                &handle,
            )
        })
        .transpose()?;
    let mut recorder = crate::record::Recorder::for_run(
        args.record.as_deref(),
        &format!("{freq_hz}hz"),
        &format!("indent task at {freq_hz} Hz"),
        rig,
        args.seed.value,
        args.record_frame_every,
    )?;
    let mut sink = |frame: &Frame, rec: &TickRecord| -> Result<()> {
        if let Some(r) = recorder.as_mut() {
            r.push_tick(frame, rec, handle.ground_truth(frame).as_ref())?;
        }
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            r.log(frame, rec)?;
        }
        if let Some(r) = rec.control.indent {
            if r.phase == IndentPhase::Done && done_at.is_none() {
                done_at = Some(rec.tick);
            }
            records.push((rec.tick, r));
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
        total,
        &mut sink,
    )?;
    let wall = started.elapsed().as_secs_f64();
    #[cfg(feature = "rerun")]
    if let Some(r) = rr.take() {
        r.finish()?;
    }
    let twin = handle.lock();
    let forces = twin.tick_forces();
    let rows: Vec<IndentSample> = records
        .iter()
        .filter(|(t, _)| done_at.is_none_or(|d| *t <= d))
        .filter_map(|&(tick, rec)| {
            forces.get(tick as usize).map(|f| IndentSample {
                tick,
                rec,
                applied_force_n: -f.applied_m.z,
                surface: f.cell.map(|c| SurfaceTruth {
                    deformation_m: c.deformation_m,
                    elastic_force_n: c.elastic_force_n,
                    interaction_force_n: c.interaction_force_n,
                    indentation_gain_m_per_n: c.indentation_gain_m_per_n,
                }),
            })
        })
        .collect();
    let first_contact = forces
        .iter()
        .position(|f| f.cell.is_some_and(|c| c.deformation_m > 0.0))
        .map(|i| i as u64);
    let detected = control
        .controller
        .indent
        .as_ref()
        .and_then(|i| i.controller.contact_tick());
    drop(twin);
    let stats = IndentStats::of_run(
        freq_hz,
        cycles,
        freq_hz * rig.dt_s(),
        &rows,
        matches!(ending, Ending::Completed),
        match (first_contact, detected) {
            (Some(c), Some(d)) => Some(d.saturating_sub(c)),
            _ => None,
        },
    );
    Ok((stats, rows, ending, wall))
}

/// The z measurement noise the estimator assumes: the ideal measurement's, or the tracker's.
fn z_noise_nm(rig: &Rig) -> f64 {
    match rig.twin.measurement {
        Measurement::Ideal => rig.twin.ideal_noise_nm[2],
        Measurement::Image => rig.tracker.z_noise_nm,
    }
}

/// Run the three indentation experiments.
pub fn run(args: &ServoArgs, rig: Rig) -> Result<ServoSummary> {
    let seconds = args.seconds.unwrap_or(1.0);
    anyhow::ensure!(
        seconds > 0.0 && seconds.is_finite(),
        "--seconds {seconds} must be > 0"
    );
    let mut s = String::new();
    let cell = rig.cell_surface();
    writeln!(
        s,
        "magservo servo --task indent (000 IV.D): hexapole twin, seed {}, {} measurement (z noise {} nm), K_p = {:.3} pN/um",
        args.seed.value,
        if rig.twin.measurement == Measurement::Ideal { "ideal" } else { "image" },
        z_noise_nm(&rig),
        rig.gain_n_per_m() * 1e6,
    )?;
    writeln!(
        s,
        "cell: Hertz + Kelvin-Voigt, E = {} Pa, nu = {}, tau = {} ms (k_H = {:.3} N/m^1.5), first contact {} um below the start",
        rig.cell.youngs_modulus_pa,
        rig.cell.poisson_ratio,
        rig.cell.retardation_time_ms,
        cell.hertz_coefficient(),
        rig.cell.gap_um
    )?;
    writeln!(
        s,
        "sequence: approach at 0.5 pN, contact detected, 0.3 s at 0.5 pN, f_Id = 0.5 + 10 (1 - cos wt) pN for {seconds} s, release 0.2 s"
    )?;
    let mut all = Vec::new();
    let mut csv = crate::csv_io::CsvText::new(&[
        "freq_hz",
        "tick",
        "phase",
        "theta_rad",
        "f_id_pn",
        "f_m_pn",
        "f_d_pn",
        "f_e_hat_pn",
        "f_e_true_pn",
        "interaction_pn",
        "a_hat_m_per_n",
        "a_true_m_per_n",
        "deformation_nm",
        "q_i_nm",
        "dq_m_nm",
    ])?;
    let mut ok = true;
    for f in INDENT_FREQUENCIES_HZ {
        let (st, rows, ending, wall) =
            run_once(args, &rig, f, seconds).with_context(|| format!("indentation at {f} Hz"))?;
        writeln!(
            s,
            "{f} Hz: {} ticks in {wall:.1} s wall, {ending:?}",
            rows.len()
        )?;
        ok &= st.completed;
        if args.out.is_some() {
            for r in &rows {
                let c = r.surface;
                csv.push(&[
                    f.to_string(),
                    r.tick.to_string(),
                    serde_json::to_value(r.rec.phase)?
                        .as_str()
                        .unwrap_or("")
                        .to_owned(),
                    format!("{:.5}", r.rec.theta_rad),
                    format!("{:.5}", r.rec.step.f_id_n * 1e12),
                    format!("{:.5}", r.applied_force_n * 1e12),
                    format!("{:.5}", r.rec.step.f_d_n * 1e12),
                    format!("{:.5}", r.rec.step.f_e_hat_n * 1e12),
                    c.map_or(String::new(), |c| {
                        format!("{:.5}", c.elastic_force_n * 1e12)
                    }),
                    c.map_or(String::new(), |c| {
                        format!("{:.5}", c.interaction_force_n * 1e12)
                    }),
                    format!("{:.2}", r.rec.step.a_hat_m_per_n),
                    c.map_or(String::new(), |c| {
                        format!("{:.2}", c.indentation_gain_m_per_n)
                    }),
                    c.map_or(String::new(), |c| format!("{:.4}", c.deformation_m * 1e9)),
                    format!("{:.4}", r.rec.step.q_i_m * 1e9),
                    format!("{:.4}", r.rec.step.dq_m * 1e9),
                ])?;
            }
        }
        all.push(st);
    }
    writeln!(s, "\nforce error f_m - f_Id over the cycles (000 Fig.12; paper: std about 0.1 pN at all three)")?;
    writeln!(
        s,
        "{:>7} {:>6} {:>8} {:>9} {:>9} | {:>10} {:>9} | {:>7} | {:>17} {:>17} {:>6} {:>5} {:>5} | {:>8}",
        "freq",
        "cycles",
        "samples",
        "mean pN",
        "std pN",
        "inter mean",
        "inter std",
        "max nm",
        "a_hat shal/deep",
        "true shal/deep",
        "lag tk",
        "swing",
        "m",
        "contact"
    )?;
    for st in &all {
        writeln!(
            s,
            "{:>5} Hz {:>6} {:>8} {:>9.4} {:>9.4} | {:>10.4} {:>9.4} | {:>7.1} | {:>8.0}/{:>8.0} {:>8.0}/{:>8.0} {:>6.1} {:>5.2} {:>5.2} | {:>8}",
            st.freq_hz,
            st.cycles,
            st.samples,
            st.force_error_mean_pn,
            st.force_error_std_pn,
            st.interaction_error_mean_pn,
            st.interaction_error_std_pn,
            st.max_deformation_nm,
            st.gain_shallow_m_per_n,
            st.gain_deep_m_per_n,
            st.true_gain_shallow_m_per_n,
            st.true_gain_deep_m_per_n,
            st.gain_lag_ticks,
            st.gain_swing_ratio,
            st.gain_exponent,
            st.contact_detection_ticks.map_or("-".into(), |t| format!("{t} tk")),
        )?;
    }
    writeln!(
        s,
        "(inter: the surface's force on the probe minus f_Id; it carries the thermal force and the drag. a_hat in m/N; free medium {:.0} m/N; lag tk and swing: the gain estimate's lag behind the true gain and its swing relative to the true one, at the cycle's frequency; m: the gain's force exponent, a = a_ref (f_E/f_ref)^-m)",
        rig.dt_s() / magservo_servo::theory::stokes_drag_n_s_per_m(rig.probe.radius_um * 1e-6, rig.medium.viscosity_pa_s)
    )?;
    if let Some(p) = &args.out {
        csv.write(p)?;
        writeln!(s, "wrote {}", p.display())?;
    }
    let json = serde_json::json!({
        "task": args.task,
        "seed": args.seed.value,
        "measurement": rig.twin.measurement,
        "gain_pn_per_um": rig.gain_n_per_m() * 1e6,
        "completed": ok,
        "runs": all,
    });
    Ok(ServoSummary::of_task(
        s,
        ok,
        "an indentation run stopped early",
        json,
    ))
}
