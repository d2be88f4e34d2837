//! `magservo servo`: hold the bead at a target on the hexapole twin and compare its Brownian
//! motion with theory.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use magservo_core::{Frame, FrameSource};
use magservo_servo::theory;
use magservo_sim::testing::CutAfter;
use magservo_sim::HexapoleTwin;
use nalgebra::Vector3;

use crate::cli::ServoArgs;
use crate::pipeline::{build_stages, TickRecord};
use crate::record::Recorder;
use crate::rig::Rig;
use crate::runtime::{run_lockstep, run_threaded, Ending};

/// Running mean and variance per axis (Welford).
#[derive(Debug, Clone, Default)]
pub struct AxisStats {
    n: u64,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

impl AxisStats {
    fn push(&mut self, v: Vector3<f64>) {
        self.n += 1;
        let d = v - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(v - self.mean));
    }
    /// Samples.
    pub fn count(&self) -> u64 {
        self.n
    }
    /// Mean per axis.
    pub fn mean(&self) -> Vector3<f64> {
        self.mean
    }
    /// Standard deviation per axis.
    pub fn std(&self) -> Vector3<f64> {
        if self.n < 2 {
            return Vector3::repeat(f64::NAN);
        }
        (self.m2 / (self.n - 1) as f64).map(f64::sqrt)
    }
}

/// The outcome of a servo run.
#[derive(Debug, Clone)]
pub struct ServoSummary {
    /// The printed report.
    pub report: String,
    /// True when the run completed without a fault.
    pub exit_ok: bool,
    /// How it ended.
    pub ending: Ending,
    /// Measured (tracker) position minus target, after settling, m.
    pub error: AxisStats,
    /// True position (twin) after settling, m.
    pub truth: AxisStats,
    /// Tracker output minus the true position at capture time, m.
    pub tracker_error: AxisStats,
    /// Theoretical standard deviation per axis, m.
    pub theory_std_m: f64,
    /// Ticks run.
    pub ticks: u64,
    /// Currents left in the coils at the end, A.
    pub final_currents_a: [f64; 6],
    /// Twin tick at which the coils were put to zero.
    pub stopped_at_tick: Option<u64>,
    /// Last tick whose frame the pipeline received.
    pub last_frame_tick: Option<u64>,
}

/// Run `magservo servo`.
pub fn run(args: &ServoArgs) -> Result<ServoSummary> {
    let mut rig = match &args.rig {
        Some(p) => Rig::load(p)?,
        None => Rig::default(),
    };
    if let Some(g) = args.gain {
        rig.servo.gain_pn_per_um = Some(g);
    }
    if let Some(t) = args.target_um {
        rig.servo.target_um = t;
    }
    if let Some(t) = args.integral_time_ms {
        rig.servo.integral_time_ms = Some(t);
    }
    if let Some(m) = args.allocation {
        rig.allocation.method = m;
    }
    if let Some(d) = args.drive {
        rig.actuator.drive = d;
    }
    rig.validate()?;
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds {} must be > 0", args.seconds);
    }
    #[cfg(not(feature = "rerun"))]
    if args.rerun.is_some() {
        bail!(
            "--rerun needs magservo built with the `rerun` feature (cargo build --features rerun)"
        );
    }

    let dt = rig.dt_s();
    let ticks = (args.seconds / dt).round() as u64;
    let mut twin = HexapoleTwin::new(rig.twin_config(args.seed)?)?;
    let (track, control, lut) = build_stages(&rig, &mut twin)?;
    let gamma = twin.drag_n_s_per_m();
    let kp = rig.gain_n_per_m();
    let bound = theory::jury_max_gain_n_per_m(gamma, dt);
    let a = kp * dt / gamma;
    let brownian = theory::brownian_increment_var_m2(gamma, rig.medium.temperature_k, dt);
    let theory_var = theory::delayed_p_loop_variance_m2(a, rig.loop_.delay_ticks, brownian, 0.0);
    let target = rig.target_m();
    let (camera, coils, handle) = twin.into_handles();

    let mut head = String::new();
    writeln!(
        head,
        "magservo servo: hexapole twin, seed {}, {} ticks at {} Hz ({} s), {} mode",
        args.seed,
        ticks,
        rig.loop_.rate_hz,
        args.seconds,
        if args.live {
            "threaded live"
        } else {
            "lock-step"
        }
    )?;
    writeln!(head, "probe r = {} um, drag {:.4e} N s/m, K_p = {:.3} pN/um ({:.2} of the Jury bound {:.3} pN/um), delay {} ticks",
        rig.probe.radius_um, gamma, kp * 1e6, kp / bound, bound * 1e6, rig.loop_.delay_ticks)?;
    match rig.actuator.drive {
        crate::rig::Drive::Current => writeln!(
            head,
            "current drive: {} current allocation (001 III), coil limit {} A",
            rig.allocation.method.name(),
            rig.actuator.max_current_a
        )?,
        crate::rig::Drive::Flux => {
            let d = rig.flux_design()?;
            writeln!(
                head,
                "flux drive: {} voltage allocation 000:(6), {:.0} Hz flux loop (lambda_c {:.4}, lambda_e {:.4}, d = {}), coil limit {} A",
                rig.allocation.method.name(),
                1.0 / d.zoh.dt_s,
                d.lambda_c,
                d.lambda_e,
                d.preview,
                rig.actuator.max_current_a
            )?
        }
    }
    writeln!(
        head,
        "z look-up table {:.2}..{:.2} um, {} entries, leave-one-out {:.2} nm rms",
        lut.range_m.0 * 1e6,
        lut.range_m.1 * 1e6,
        lut.entries,
        lut.step_consistency_nm
    )?;

    let mut recorder = match &args.record {
        Some(dir) => Some(Recorder::create(
            dir,
            &format!("# seed = {}\n{}", args.seed, rig.to_toml()?),
            args.record_frame_every,
        )?),
        None => None,
    };
    #[cfg(feature = "rerun")]
    let mut rr = match &args.rerun {
        Some(p) => Some(crate::rerun_log::RerunLogger::create(
            p,
            args.record_frame_every,
        )?),
        None => None,
    };

    let settle = rig.servo.settle_ticks as u64;
    let mut error = AxisStats::default();
    let mut tracker_error = AxisStats::default();
    let mut last_frame_tick = None;
    let mut reached_tick: Option<u64> = None;
    let sink_handle = handle.clone();
    let mut sink = |frame: &Frame, rec: &TickRecord| -> Result<()> {
        last_frame_tick = Some(rec.tick);
        // The frame shows the bead at its capture time.
        let capture_tick = (frame.timestamp_s / dt).round() as usize;
        let truth = sink_handle.lock().truth().get(capture_tick).copied();
        if reached_tick.is_none() && rec.control.setpoint_m == target {
            reached_tick = Some(rec.tick);
        }
        let settled = reached_tick.is_some_and(|r| rec.tick >= r + settle);
        if let (Some(t), true) = (&rec.track, settled) {
            error.push(t.position.pos_m - target);
            if let Some(tr) = truth {
                tracker_error.push(t.position.pos_m - tr.pos_m);
            }
        }
        if let Some(r) = recorder.as_mut() {
            r.push(frame, rec, truth.as_ref())?;
        }
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            r.log(frame, rec, truth.as_ref())?;
        }
        Ok(())
    };

    let camera = if args.live {
        camera.paced(Duration::from_millis(100))
    } else {
        camera
    };
    let source: Box<dyn FrameSource + Send> = match args.cut_after {
        Some(n) => Box::new(CutAfter::new(camera, n)),
        None => Box::new(camera),
    };
    let started = Instant::now();
    let (ending, live_report) = if args.live {
        // Watchdog: the twin renders slower than real time and a shared machine can stall a
        // thread for a tenth of a second, so the twin's watchdog is 2 s (a real rig would use
        // a few ticks). A failing source still stops the coils at once: its channel closes.
        let watchdog = Duration::from_secs(2);
        let (e, r) = run_threaded(source, coils, track, control, ticks, watchdog, &mut sink)?;
        (e, Some(r))
    } else {
        let (mut track, mut control) = (track, control);
        let mut source = source;
        let mut coils = coils;
        (
            run_lockstep(
                source.as_mut(),
                &mut coils,
                &mut track,
                &mut control,
                ticks,
                &mut sink,
            )?,
            None,
        )
    };
    let wall = started.elapsed();
    #[cfg(feature = "rerun")]
    if let Some(r) = rr.take() {
        r.finish()?;
    }

    let twin = handle.lock();
    let mut truth = AxisStats::default();
    let first = reached_tick.map_or(u64::MAX, |r| r + settle) as usize;
    for t in twin.truth().iter().skip(first) {
        truth.push(t.pos_m);
    }
    let final_currents_a: [f64; 6] = twin.currents_a().into();
    let stopped_at_tick = twin.stopped_at_tick();
    let ran = twin.tick() + 1;
    drop(twin);

    let mut out = head;
    let theory_std = theory_var.map(f64::sqrt).unwrap_or(f64::INFINITY);
    writeln!(
        out,
        "\naxis  mean_error_nm  std_measured_nm  std_theory_nm  ratio  std_true_nm  tracker_rms_nm"
    )?;
    let (m, s, st, te) = (error.mean(), error.std(), truth.std(), tracker_error.std());
    let te_mean = tracker_error.mean();
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        let trk = (te[k].powi(2) + te_mean[k].powi(2)).sqrt();
        writeln!(
            out,
            "{name:<4} {:>14.3} {:>16.3} {:>14.3} {:>6.3} {:>12.3} {:>15.3}",
            m[k] * 1e9,
            s[k] * 1e9,
            theory_std * 1e9,
            s[k] / theory_std,
            st[k] * 1e9,
            trk * 1e9
        )?;
    }
    writeln!(out, "\ntheory: x[k+1] = x[k] - a x[k-{d}] + w, a = K_p T/gamma = {a:.4}, var(w) = 2DT; stationary variance from the discrete Lyapunov equation (tracker noise not included)",
        d = rig.loop_.delay_ticks)?;
    if theory_var.is_none() {
        writeln!(
            out,
            "theory: the loop is UNSTABLE at this gain (above the Jury bound 001:(18))"
        )?;
    }
    if let Some(ti) = rig.servo.integral_time_ms {
        let c = a * dt / (ti * 1e-3);
        let rho = theory::pi_loop_spectral_radius(a, c, rig.loop_.delay_ticks);
        writeln!(
            out,
            "PI law: T_i = {ti} ms, c = K_i T^2/gamma = {c:.5}, spectral radius {rho:.4}{} (std_theory above is the P loop's)",
            if rho >= 1.0 { " - UNSTABLE" } else { "" }
        )?;
    }
    writeln!(
        out,
        "samples after settling: {} of {} ticks; wall time {:.2} s ({:.0} ticks/s)",
        error.count(),
        ran,
        wall.as_secs_f64(),
        ran as f64 / wall.as_secs_f64()
    )?;
    if let Some(r) = &recorder {
        writeln!(
            out,
            "recorded {} frames and {} ticks into {}",
            r.frames_written(),
            ran,
            args.record
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        )?;
    }
    if let Some(r) = &live_report {
        writeln!(out, "\n{}", r.table())?;
    }
    let exit_ok = matches!(ending, Ending::Completed);
    match &ending {
        Ending::Completed => writeln!(out, "run completed; coils at zero")?,
        Ending::EndOfStream => writeln!(out, "frame source ended; coils at zero")?,
        Ending::Fault(f) => writeln!(
            out,
            "SAFE STOP: {f}; coils at zero since tick {}",
            stopped_at_tick.map(|t| t.to_string()).unwrap_or("-".into())
        )?,
    }
    Ok(ServoSummary {
        report: out,
        exit_ok,
        ending,
        error,
        truth,
        tracker_error,
        theory_std_m: theory_std,
        ticks: ran,
        final_currents_a,
        stopped_at_tick,
        last_frame_tick,
    })
}
