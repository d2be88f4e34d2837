//! `magservo servo`: hold the bead at a target on the hexapole twin and compare its Brownian
//! motion with theory.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, Parser};
use magservo_actuation::AllocationMethod;
use magservo_core::{Capture, Frame, FrameSource, TruthSource};
use magservo_servo::force_verify::{self, PhaseStats};
use magservo_servo::stats::AxisStats;
use magservo_servo::theory;
use magservo_sim::testing::CutAfter;
use magservo_sim::HexapoleTwin;
use nalgebra::Vector3;

use crate::pipeline::{build_stages, TickRecord};
use crate::record::Recorder;
use crate::rig::Rig;
use crate::runtime::{run_lockstep, run_threaded, Ending};
use magservo_servo::reference::FeedForward;

/// What `magservo servo` does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Hold the bead at the target; Brownian statistics against theory (001 IV.A).
    Hold,
    /// 000 IV.C: flux drive, k_p = 0.1 pN/µm, 0.5 pN at 1 Hz on each axis then 5 pN at 10 Hz;
    /// drag force from the measured velocity minus the magnetic force from the Hall sensors,
    /// against the thermal force. `--seconds` is per phase.
    ForceVerify,
    /// 001:Fig.9–12: 75 positions in three planes, zig-zag at 5 µm/s in 10 µm steps, a hold at
    /// each (`--seconds`, default 10; statistics over its last 70%); steady-state error,
    /// Brownian std and currents per position for the optimal and the constant-constraint
    /// allocation. Default measurement: ideal (fast); `--measurement image` for the full path.
    Grid,
    /// 001:Fig.13–15: circles of 40 µm diameter in three xy planes and of 10 µm in xz and yz
    /// planes at 5 µm/s with the PI law; tracking error mean and std per axis, both allocations.
    Circles,
    /// 000 IV.D: interaction-force control on the twin's cell surface (`[cell]`): approach at
    /// 0.5 pN, contact, f_Id = 0.5 + 10 (1 - cos wt) pN at 1, 10 and 100 Hz (`--seconds` of
    /// cycles each, default 1), release; force error, indentation-gain estimate. Default
    /// measurement: ideal.
    Indent,
    /// Multicoil rig (002 IV; without --rig the built-in one, identical to rigs/batmag.toml):
    /// two robots on perpendicular great circles of a 3 mm sphere at 209 µm/s; error RMS ±
    /// SD per robot against 002's 97 ± 47 µm.
    GreatCircles,
    /// Multicoil rig (002 IV): robot 1 held at the centre, robot 2 on a vortex about it at
    /// 122 µm/s (002: 82 ± 40 and 77 ± 32 µm).
    Vortex,
    /// Multicoil rig (002 IV): robot 1 traces U and robot 2 T, sinusoidal speed on each
    /// stroke, mean 171 µm/s (002: 71 ± 41 µm for the 250 µm robot).
    Letters,
}

/// Options of `magservo servo`. [`Default`] is the command line without options (as a test
/// or a library caller starts from).
#[derive(Debug, Clone, PartialEq, Args)]
pub struct ServoArgs {
    /// The task.
    #[arg(long, value_enum, default_value_t = Task::Hold)]
    pub task: Task,
    /// Print the summary as one JSON object (field names carry their units).
    #[arg(long)]
    pub json: bool,
    /// Write a CSV: hold and force-verify, every tick (the columns of a recording's ticks.csv);
    /// indent, every tick of the three runs; grid/circles, the per-position (per-circle) table
    /// (their per-tick rows: --record).
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// Seconds of servo time: the run (hold; default 3), each phase (force-verify; default 3),
    /// each hold (grid; default 10, as 001 IV.B), a cap on the whole schedule (circles;
    /// default: all thirteen circles), or the indentation cycles per frequency (indent;
    /// default 1, rounded to whole cycles). At most 3600.
    #[arg(long, value_name = "S")]
    pub seconds: Option<f64>,
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
    /// Proportional gain K_p, pN/µm. Default: half the Jury bound 001:(18) for the rig.
    #[arg(long, value_name = "PN_PER_UM")]
    pub gain: Option<f64>,
    /// How the position reaches the servo: image (rendered frames, tracker, drift
    /// compensation; on a multicoil rig both stereo cameras and the colour tracker) or ideal
    /// (the twin's true position at capture time plus the rig's `twin.ideal_noise_nm`, or
    /// `servo.measurement_noise_um`; skips the image path). Default: the rig's (image).
    #[arg(long, value_enum, value_name = "MODE")]
    pub measurement: Option<crate::rig::Measurement>,
    /// Integral time T_i of a PI law (K_i = K_p/T_i, 001 IV.C), ms. Default: the rig's (P law).
    #[arg(long, value_name = "MS")]
    pub integral_time_ms: Option<f64>,
    /// Target position, µm, in the measurement frame (z along the optical axis).
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true)]
    pub target_um: Option<[f64; 3]>,
    /// Record into DIR: frames.tif (TIFF stack), ticks.csv (every stage per tick), rig.toml.
    /// Grid and circles record each allocation into DIR/ls-newton (or the rig's method) and
    /// DIR/constant, indent each frequency into DIR/1hz, DIR/10hz, DIR/100hz. On the
    /// multicoil rig: ticks.csv (the --out columns), rig.toml, and on the image path left/ and
    /// right/ (PNG), truth.csv and stereo.toml, which track-stereo reads.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Keep every N-th frame in frames.tif. Disk per second of servo time at 512x512 and
    /// 1606 Hz: 842 MB at N = 1, 53 MB at 16, 8.4 MB at 100, plus 0.9 MB of ticks.csv. On the
    /// multicoil rig (two 2048x2048 PNG at 25 Hz): 19 MB at N = 1, 1.2 MB at 16.
    #[arg(long, value_name = "N", default_value_t = 16)]
    pub record_frame_every: u64,
    /// Log positions, targets, currents and frames (every --record-frame-every N-th) to a rerun
    /// recording FILE.rrd (feature `rerun`), on either rig.
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun: Option<PathBuf>,
    /// Threaded live mode (one thread per stage) instead of deterministic lock-step.
    #[arg(long)]
    pub live: bool,
    /// With --live: the twin's camera runs on the wall clock at the rig's rate (frame k at k
    /// ticks after the start) instead of waiting for the pipeline; the report counts the ticks
    /// whose command missed its deadline (not at the coils when the next frame came) and the
    /// frames the camera delivered a tick or more late.
    #[arg(long, requires = "live")]
    pub realtime: bool,
    /// Allocation method: constant (001:(2)-(5)), exact (001:(7)), taylor (001:(10)-(11)),
    /// ls (001:(12)) or ls-newton. Default: the rig's `[allocation] method` (ls-newton).
    #[arg(long, value_name = "METHOD")]
    pub allocation: Option<AllocationMethod>,
    /// Coil drive: current (coil currents, 001) or flux (desired Hall voltages through voltage
    /// allocation 000:(6) and the 100 kHz flux loop, 000). Default: the rig's (current).
    #[arg(long, value_enum, value_name = "DRIVE")]
    pub drive: Option<crate::rig::Drive>,
    /// indent: the force exponent m of the estimator's gain profile a_z = a_ref (f_E/f_ref)^-m
    /// (0 to 1): 1/3 for a sphere on an elastic surface (Hertz: k_s grows as f_E^1/3), 1/2
    /// for a cone, 0 for a linear spring (the gain is then one random walk, as in 000:(30)).
    #[arg(long, value_name = "M", default_value_t = 1.0 / 3.0, value_parser = parse_gain_exponent)]
    pub gain_exponent: f64,
    /// Cut the frame source after N frames (fault injection: shows the safe stop).
    #[arg(long, value_name = "N", hide = true)]
    pub cut_after: Option<u64>,
}

impl Task {
    /// The task's name on the command line (`hold`, `force-verify`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Task::Hold => "hold",
            Task::ForceVerify => "force-verify",
            Task::Grid => "grid",
            Task::Circles => "circles",
            Task::Indent => "indent",
            Task::GreatCircles => "great-circles",
            Task::Vortex => "vortex",
            Task::Letters => "letters",
        }
    }

    /// The multicoil experiment of this task, if it is one.
    pub fn multicoil(self) -> Option<magservo_servo::trajectory::Experiment> {
        use magservo_servo::trajectory::Experiment;
        match self {
            Task::GreatCircles => Some(Experiment::GreatCircles),
            Task::Vortex => Some(Experiment::Vortex),
            Task::Letters => Some(Experiment::Letters),
            _ => None,
        }
    }
}

/// Parse the indentation gain's force exponent (a number in 0..=1).
pub fn parse_gain_exponent(s: &str) -> Result<f64, String> {
    let m: f64 = s.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
    let max = magservo_servo::indent::MAX_GAIN_EXPONENT;
    if (0.0..=max).contains(&m) {
        Ok(m)
    } else {
        Err(format!("expected a force exponent in 0..={max}, got {s:?}"))
    }
}

impl Default for ServoArgs {
    fn default() -> Self {
        #[derive(Parser)]
        struct Wrap {
            #[command(flatten)]
            args: ServoArgs,
        }
        match Wrap::try_parse_from(["servo"]) {
            Ok(w) => w.args,
            // Every option has a default: an empty command line always parses.
            Err(e) => unreachable!("servo's defaults do not parse: {e}"),
        }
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
    /// `force-verify`: one entry per phase.
    pub force_verify: Vec<PhaseStats>,
    /// The summary as one JSON object (`--json`).
    pub json: serde_json::Value,
}

impl ServoSummary {
    /// The summary of a multi-run task (grid, circles, indent): its report and JSON, the hold
    /// statistics empty; `failed` names what stopped early when not `ok`.
    pub fn of_task(report: String, ok: bool, failed: &str, json: serde_json::Value) -> Self {
        Self {
            report,
            exit_ok: ok,
            ending: if ok {
                Ending::Completed
            } else {
                Ending::Fault(failed.into())
            },
            error: AxisStats::default(),
            truth: AxisStats::default(),
            tracker_error: AxisStats::default(),
            theory_std_m: f64::NAN,
            ticks: 0,
            final_currents_a: [0.0; 6],
            stopped_at_tick: None,
            last_frame_tick: None,
            force_verify: Vec::new(),
            json,
        }
    }
}

/// `servo --json` of the hold and force-verify tasks (field names carry their units).
#[derive(Debug, Clone, serde::Serialize)]
pub struct HoldReport {
    /// The task.
    pub task: Task,
    /// Seed.
    pub seed: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Servo rate, Hz.
    pub rate_hz: f64,
    /// Current or flux drive.
    pub drive: crate::rig::Drive,
    /// The allocation method's name.
    pub allocation: &'static str,
    /// Proportional gain, pN/µm.
    pub gain_pn_per_um: f64,
    /// The Jury stability bound 001:(18), pN/µm.
    pub jury_bound_pn_per_um: f64,
    /// Ran without a fault.
    pub completed: bool,
    /// How the run ended.
    pub ending: String,
    /// Mean of measured minus target after settling, nm per axis.
    pub mean_error_nm: [f64; 3],
    /// Its standard deviation, nm per axis.
    pub std_measured_nm: [f64; 3],
    /// The theoretical standard deviation 001:(17), nm.
    pub std_theory_nm: f64,
    /// Standard deviation of the true position, nm per axis.
    pub std_true_nm: [f64; 3],
    /// Standard deviation of the tracker's error against the truth, nm per axis.
    pub tracker_error_std_nm: [f64; 3],
    /// Coil values at the end (A, or V in flux drive).
    pub final_currents_a: [f64; 6],
    /// Tick at which the coils were put to zero.
    pub stopped_at_tick: Option<u64>,
    /// Flux drive: the tick since which every current is below the off threshold.
    pub currents_off_tick: Option<u64>,
    /// What is true of the coils at the end, in words.
    pub coils: String,
    /// `force-verify`: one entry per phase.
    pub force_verify: Vec<PhaseStats>,
    /// `--realtime`: the wall-clock camera's figures.
    pub realtime: Option<magservo_sim::pacing::PacingReport>,
}

/// 000 IV.C's phases: (name, amplitude per axis in pN, frequency in Hz).
pub const FORCE_VERIFY_PHASES: [(&str, f64, f64); 2] =
    [("0.5 pN at 1 Hz", 0.5, 1.0), ("5 pN at 10 Hz", 5.0, 10.0)];

/// 000 IV.C's third experiment: the probe stabilised at (30, 30, 15) µm, 5 pN at 1 Hz.
const FORCE_VERIFY_FAR_UM: [f64; 3] = [30.0, 30.0, 15.0];
const FORCE_VERIFY_FAR_PHASE: [(&str, f64, f64); 1] = [("5 pN at 1 Hz at (30,30,15) um", 5.0, 1.0)];

/// Longest `--seconds`, s. The twin keeps each tick's truth for the statistics (about
/// 160 bytes a tick, 0.26 MB per second at 1606 Hz), so an hour stays under 1 GB.
pub const MAX_SECONDS: f64 = 3600.0;

/// `servo` on a multicoil rig.
fn run_multicoil(
    args: &ServoArgs,
    rig: &crate::multicoil_rig::MulticoilRig,
    exp: magservo_servo::trajectory::Experiment,
) -> Result<ServoSummary> {
    crate::multicoil_servo::check_options(args)?;
    let mut rig = rig.clone();
    if let Some(m) = args.measurement {
        rig.servo.measurement = m;
    }
    use crate::multicoil_servo::Execution;
    use magservo_sim::pacing::Pacing;
    let execution = match (args.live, args.realtime) {
        (true, true) => Execution::Threaded(Pacing::WallClock),
        // A tick takes a few ms of the 40; the timeout only matters on a stalled machine.
        (true, false) => Execution::Threaded(Pacing::Pipeline(Duration::from_secs(1))),
        _ => Execution::LockStep,
    };
    let outputs = crate::multicoil_servo::Outputs {
        out: args.out.clone(),
        record: args.record.clone(),
        record_frame_every: args.record_frame_every,
        rerun: args.rerun.clone(),
    };
    let s = crate::multicoil_servo::run_with(
        &rig,
        exp,
        args.seconds,
        args.seed.value,
        None,
        &outputs,
        execution,
    )?;
    let name = args
        .rig
        .file
        .as_ref()
        .map_or("built-in rig".to_string(), |p| p.display().to_string());
    let failed = s.fault.clone().unwrap_or_default();
    let json = serde_json::to_value(&s)?;
    Ok(ServoSummary::of_task(
        s.report(&name),
        s.fault.is_none(),
        &failed,
        json,
    ))
}

/// Run `magservo servo`.
pub fn run(args: &ServoArgs) -> Result<ServoSummary> {
    use crate::args::check_range;
    if let Some(s) = args.seconds {
        check_range("--seconds", s, 1e-3, MAX_SECONDS)?;
    }
    if let Some(g) = args.gain {
        check_range("--gain", g, 1e-9, 1e6)?;
    }
    if let Some(t) = args.integral_time_ms {
        check_range("--integral-time-ms", t, 1e-3, 1e7)?;
    }
    if args.record_frame_every == 0 {
        bail!("--record-frame-every 0: must be 1 or more");
    }
    if let (Some(out), Some(rig)) = (&args.out, &args.rig.file) {
        crate::csv_io::refuse_overwrite(out, &[rig.as_path()])?;
    }
    #[cfg(not(feature = "rerun"))]
    if args.rerun.is_some() {
        bail!(
            "--rerun needs magservo built with the `rerun` feature (cargo build --features rerun)"
        );
    }
    let file = match &args.rig.file {
        Some(p) => Some(crate::rig::RigFile::load(p)?),
        None => None,
    };
    if let Some(exp) = args.task.multicoil() {
        let rig = match file {
            None => crate::multicoil_rig::MulticoilRig::default(),
            Some(crate::rig::RigFile::Multicoil(r)) => *r,
            Some(other) => bail!(
                "--task {} runs on a multicoil rig; rig file {} is a {} rig",
                args.task.name(),
                args.rig.file.as_deref().unwrap_or(Path::new("")).display(),
                other.kind().name()
            ),
        };
        return run_multicoil(args, &rig, exp);
    }
    let mut rig = match file {
        None => Rig::default(),
        Some(crate::rig::RigFile::Hexapole(r)) => *r,
        Some(other) => bail!(
            "--task {} runs on a hexapole rig; rig file {} is a {} rig (its tasks: \
             great-circles, vortex, letters)",
            args.task.name(),
            args.rig.file.as_deref().unwrap_or(Path::new("")).display(),
            other.kind().name()
        ),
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
    if let Some(m) = args.measurement {
        rig.twin.measurement = m;
    }
    if args.live && matches!(args.task, Task::Grid | Task::Circles | Task::Indent) {
        bail!(
            "--live runs the hold and force-verify tasks; {:?} runs lock-step",
            args.task
        );
    }
    let force_verify = args.task == Task::ForceVerify;
    if force_verify {
        // 000 IV.C: flux control (the magnetic force is computed from the Hall sensors) and a
        // weak trap, k_p = 0.1 pN/µm, so that the desired force moves the probe.
        rig.actuator.drive = crate::rig::Drive::Flux;
        if args.gain.is_none() {
            rig.servo.gain_pn_per_um = Some(0.1);
        }
    }
    if args.task == Task::Indent {
        if args.measurement.is_none() {
            rig.twin.measurement = crate::rig::Measurement::Ideal;
        }
        rig.validate()?;
        return crate::indent_cmd::run(args, rig);
    }
    if matches!(args.task, Task::Grid | Task::Circles) {
        if args.measurement.is_none() {
            rig.twin.measurement = crate::rig::Measurement::Ideal;
        }
        rig.validate()?;
        return crate::tasks::run(args, rig);
    }
    rig.validate()?;
    if !force_verify {
        return run_rig(args, &rig, &[]);
    }
    // 000 IV.C's first two experiments at the rig's target, then the third at (30, 30, 15) µm.
    let mut s = run_rig(args, &rig, &FORCE_VERIFY_PHASES)?;
    let mut far = rig.clone();
    far.twin.start_um = FORCE_VERIFY_FAR_UM;
    far.servo.target_um = FORCE_VERIFY_FAR_UM;
    // The 5 pN, 1 Hz force swings the weakly trapped probe ±21 µm per axis: out to 51 µm, past
    // the camera's 68 µm field (−43..+26 µm in x about the origin pixel) and the z table, and
    // past the ±45 µm cube of the allocation's least-squares fit.
    far.twin.measurement = crate::rig::Measurement::Ideal;
    far.allocation.ls_half_range_um = far.allocation.ls_half_range_um.max(60.0);
    far.validate()?;
    let mut far_args = args.clone();
    (far_args.record, far_args.rerun, far_args.out) = (None, None, None);
    // Its own thermal and noise streams (the same seed would replay phase 1's).
    far_args.seed.value = args.seed.value ^ 0x0003_F0F3;
    let s3 = run_rig(&far_args, &far, &FORCE_VERIFY_FAR_PHASE)?;
    s.force_verify.extend(s3.force_verify);
    s.exit_ok &= s3.exit_ok;
    s.json["force_verify"] = serde_json::to_value(&s.force_verify)?;
    s.json["completed"] = serde_json::Value::Bool(s.exit_ok);
    let dt = rig.dt_s();
    s.report += &force_verify::table(&s.force_verify, dt, rig.gain_n_per_m());
    s.report += &format!(
        "phase 3 ran in a second twin (seed {}) started at (30, 30, 15) um with the ideal \
         measurement ({} ticks; the probe swings to 51 um, out of the camera field and the z \
         table) and the allocation's LS fit over +-{} um\n",
        far_args.seed.value, s3.ticks, far.allocation.ls_half_range_um
    );
    if !s3.exit_ok {
        s.report += &format!("phase 3 did not complete:\n{}", s3.report);
    }
    Ok(s)
}

/// The feed-forward forces of force-verify's `phases` (name, amplitude per axis in pN,
/// frequency in Hz), one after the other, `phase_ticks` ticks of `dt_s` each.
pub fn phase_feedforward(
    phases: &[(&str, f64, f64)],
    phase_ticks: u64,
    dt_s: f64,
) -> Vec<FeedForward> {
    phases
        .iter()
        .enumerate()
        .map(|(i, &(_, amp_pn, f_hz))| FeedForward {
            start_tick: i as u64 * phase_ticks,
            end_tick: (i as u64 + 1) * phase_ticks,
            amplitude_n: Vector3::repeat(amp_pn * 1e-12),
            freq_hz: f_hz,
            dt_s,
        })
        .collect()
}

/// One servo run of `rig`; `phases` non-empty: force-verify's feed-forward phases.
fn run_rig(args: &ServoArgs, rig: &Rig, phases_of: &[(&str, f64, f64)]) -> Result<ServoSummary> {
    let rig = rig.clone();
    let force_verify = !phases_of.is_empty();
    let seconds = args.seconds.unwrap_or(3.0);
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("--seconds {seconds} must be > 0");
    }

    let dt = rig.dt_s();
    let phase_ticks = (seconds / dt).round() as u64;
    let ticks = if force_verify {
        phase_ticks * phases_of.len() as u64
    } else {
        phase_ticks
    };
    let mut twin = HexapoleTwin::new(rig.twin_config(args.seed.value)?)?;
    let (track, mut control, lut) = build_stages(&rig, &mut twin)?;
    if force_verify {
        control.controller.reference.feedforward = phase_feedforward(phases_of, phase_ticks, dt);
    }
    let gamma = twin.drag_n_s_per_m();
    let kp = rig.gain_n_per_m();
    let bound = theory::jury_max_gain_n_per_m(gamma, dt);
    let a = kp * dt / gamma;
    let brownian = theory::brownian_increment_var_m2(gamma, rig.medium.temperature_k, dt);
    let theory_var = match rig.servo.integral_time_ms {
        None => theory::delayed_p_loop_variance_m2(a, rig.loop_.delay_ticks, brownian, 0.0),
        Some(ti) => theory::delayed_pi_loop_variance_m2(
            a,
            a * dt / (ti * 1e-3),
            rig.loop_.delay_ticks,
            brownian,
        ),
    };
    let target = rig.target_m();
    let (camera, coils, handle) = twin.into_handles();
    let estimator = crate::pipeline::twin_estimator(&rig, track, &handle, args.seed.value)?;

    let mut head = String::new();
    writeln!(
        head,
        "magservo servo: hexapole twin, task {:?}, seed {}, {} ticks at {} Hz ({} s{}), {} mode",
        args.task,
        args.seed.value,
        ticks,
        rig.loop_.rate_hz,
        seconds,
        if force_verify { " per phase" } else { "" },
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
    match &lut {
        Some(lut) => writeln!(
            head,
            "z look-up table {:.2}..{:.2} um, {} entries, leave-one-out {:.2} nm rms",
            lut.range_m.0 * 1e6,
            lut.range_m.1 * 1e6,
            lut.entries,
            lut.step_consistency_nm
        )?,
        None => writeln!(head, "no z look-up table (ideal measurement: no frames)")?,
    }

    let mut recorder = match &args.record {
        Some(dir) => Some(Recorder::hexapole(
            dir,
            &format!(
                "# seed = {}\n# task = {}\n# seconds = {seconds}\n{}",
                args.seed.value,
                args.task.name(),
                rig.to_toml()?
            ),
            args.record_frame_every,
            control.guard.n_coils(),
            control.guard.unit(),
        )?),
        None => None,
    };
    // hold / force-verify: `--out` is the per-tick CSV (a recording's ticks.csv columns).
    let mut out_csv = match &args.out {
        Some(p) => Some(Recorder::hexapole_csv(
            p,
            control.guard.n_coils(),
            control.guard.unit(),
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
    // Measured position and desired force by capture tick (force-verify).
    let mut measured: Vec<Option<Vector3<f64>>> = Vec::new();
    let mut desired: Vec<Option<Vector3<f64>>> = Vec::new();
    let mut progress = crate::progress::Progress::new("servo", ticks, "ticks");
    let mut sink = |frame: &Frame, rec: &TickRecord| -> Result<()> {
        progress.set(rec.tick + 1);
        last_frame_tick = Some(rec.tick);
        // The frame shows the bead at its capture time.
        let capture_tick = frame.capture_tick(dt) as usize;
        if force_verify {
            if measured.len() <= capture_tick {
                measured.resize(capture_tick + 1, None);
            }
            measured[capture_tick] = rec.track.as_ref().map(|t| t.position.pos_m);
            let k = rec.tick as usize;
            if desired.len() <= k {
                desired.resize(k + 1, None);
            }
            desired[k] = rec.control.force_m;
        }
        let truth = sink_handle.ground_truth(frame);
        if reached_tick.is_none() && rec.control.setpoint_m == target {
            reached_tick = Some(rec.tick);
        }
        let settled = reached_tick.is_some_and(|r| rec.tick >= r + settle);
        if let (Some(t), true) = (&rec.track, settled) {
            error.push(t.position.pos_m - target);
            if let Some(tr) = &truth {
                tracker_error.push(t.position.pos_m - tr.pos_m[0]);
            }
        }
        if let Some(r) = recorder.as_mut() {
            r.push_tick(frame, rec, truth.as_ref())?;
        }
        if let Some(r) = out_csv.as_mut() {
            r.push_tick(frame, rec, truth.as_ref())?;
        }
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            r.log(frame, rec, truth.as_ref())?;
        }
        Ok(())
    };

    let camera = match (args.live, args.realtime) {
        (true, true) => camera.wall_clock(),
        (true, false) => camera.paced(Duration::from_millis(100)),
        _ => camera,
    };
    let pacing = camera.report();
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
        let (e, r) = run_threaded(
            source, coils, estimator, control, ticks, watchdog, &mut sink,
        )?;
        (e, Some(r))
    } else {
        let (mut estimator, mut control) = (estimator, control);
        let mut source = source;
        let mut coils = coils;
        (
            run_lockstep(
                source.as_mut(),
                &mut coils,
                &mut estimator,
                &mut control,
                ticks,
                &mut sink,
            )?,
            None,
        )
    };
    let wall = started.elapsed();
    drop(progress);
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
    let currents_off_tick = twin.currents_off_tick();
    let ran = twin.tick() + 1;
    let phases = if force_verify {
        let true_pos: Vec<Vector3<f64>> = twin.truth().iter().map(|t| t.pos_m).collect();
        let forces: Vec<force_verify::TickForce> = twin
            .tick_forces()
            .iter()
            .map(|f| force_verify::TickForce {
                hall_m: f.hall_m,
                applied_m: f.applied_m,
            })
            .collect();
        phases_of
            .iter()
            .enumerate()
            .map(|(i, &(name, _, _))| {
                let from = i as u64 * phase_ticks + rig.servo.settle_ticks as u64;
                let to = (i as u64 + 1) * phase_ticks;
                force_verify::phase_stats(
                    name,
                    from..to,
                    &force_verify::PhaseInput {
                        measured: &measured,
                        desired: &desired,
                        true_pos: &true_pos,
                        forces: &forces,
                        gamma_n_s_per_m: gamma,
                        dt_s: dt,
                        temperature_k: rig.medium.temperature_k,
                    },
                )
            })
            .collect()
    } else {
        Vec::new()
    };
    drop(twin);

    let mut out = head;
    let theory_std = theory_var.map(f64::sqrt).unwrap_or(f64::INFINITY);
    let hold_rows = if force_verify { 0 } else { 3 };
    if !force_verify {
        writeln!(
            out,
            "\naxis  mean_error_nm  std_measured_nm  std_theory_nm  ratio  std_true_nm  tracker_rms_nm"
        )?;
    }
    let (m, s, st, te) = (error.mean(), error.std(), truth.std(), tracker_error.std());
    let te_mean = tracker_error.mean();
    for (k, name) in ["x", "y", "z"].iter().enumerate().take(hold_rows) {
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
    if !force_verify {
        writeln!(out, "\ntheory: x[k+1] = x[k] - a x[k-{d}] + w, a = K_p T/gamma = {a:.4}, var(w) = 2DT; stationary variance from the discrete Lyapunov equation (tracker noise not included)",
            d = rig.loop_.delay_ticks)?;
    }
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
            "PI law: T_i = {ti} ms, c = K_i T^2/gamma = {c:.5}, spectral radius {rho:.4}{}; std_theory is the PI loop's (x[k+1] = x[k] - a x[k-d] - c sum x[j<=k-d] + w)",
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
    let paced = *pacing.lock().unwrap_or_else(|e| e.into_inner());
    if args.realtime {
        writeln!(out, "{}", paced.summary(rig.loop_.rate_hz))?;
    }
    let exit_ok = matches!(ending, Ending::Completed);
    let peak_a = final_currents_a.iter().fold(0.0_f64, |m, i| m.max(i.abs()));
    let tick_or_dash = |t: Option<u64>| t.map(|t| t.to_string()).unwrap_or("-".into());
    // What is true of the coils: in current drive the currents are zero from the stop; in
    // flux drive the amplifiers are at 0 V and the currents decay with L/R.
    let coils = match rig.actuator.drive {
        crate::rig::Drive::Current => {
            format!("coils at zero since tick {}", tick_or_dash(stopped_at_tick))
        }
        crate::rig::Drive::Flux => format!(
            "coil voltages at zero since tick {}; the currents decay with the coils' L/R: {}",
            tick_or_dash(stopped_at_tick),
            match currents_off_tick {
                Some(t) => format!(
                    "all below {} mA since tick {t}",
                    magservo_sim::hexapole::COIL_OFF_THRESHOLD_A * 1e3
                ),
                None => format!("up to {peak_a:.4} A at the end of the run"),
            }
        ),
    };
    match &ending {
        Ending::Completed => writeln!(out, "run completed; {coils}")?,
        Ending::EndOfStream => writeln!(out, "frame source ended; {coils}")?,
        Ending::Fault(f) => writeln!(out, "SAFE STOP: {f}; {coils}")?,
    }
    let nm = |v: Vector3<f64>| [v[0] * 1e9, v[1] * 1e9, v[2] * 1e9];
    let report = HoldReport {
        task: args.task,
        seed: args.seed.value,
        ticks: ran,
        rate_hz: rig.loop_.rate_hz,
        drive: rig.actuator.drive,
        allocation: rig.allocation.method.name(),
        gain_pn_per_um: kp * 1e6,
        jury_bound_pn_per_um: bound * 1e6,
        completed: exit_ok,
        ending: format!("{ending:?}"),
        mean_error_nm: nm(error.mean()),
        std_measured_nm: nm(error.std()),
        std_theory_nm: theory_std * 1e9,
        std_true_nm: nm(truth.std()),
        tracker_error_std_nm: nm(tracker_error.std()),
        final_currents_a,
        stopped_at_tick,
        currents_off_tick,
        coils,
        force_verify: phases.clone(),
        // The same keys as the multicoil servo's `threaded.realtime`.
        realtime: args.realtime.then_some(paced),
    };
    let json = serde_json::to_value(&report)?;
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
        force_verify: phases,
        json,
    })
}
