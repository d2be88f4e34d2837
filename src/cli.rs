//! The command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use magservo_actuation::AllocationMethod;

/// magservo: track magnetic micro-beads in microscope images and servo them with electromagnets.
///
/// Every command runs on the rig's digital twin unless told otherwise, so the whole pipeline
/// works on a machine with no hardware.
#[derive(Debug, Parser)]
#[command(name = "magservo", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Hold a bead at a target with the hexapole position servo (papers 001 IV.A, 000 II).
    ///
    /// Runs camera → 3-D dual-bead tracker → drift compensation → proportional servo
    /// 001:(15) → current allocation (default: the least-squares inverse model 001:(12) refined
    /// by Newton on the exact force equations) → current limits and safe stop → coils, on the
    /// hexapole digital twin. Prints per axis the mean position error and
    /// the standard deviation of the bead's Brownian motion beside the value theory predicts for
    /// the gain and the two-tick delay (001:(17)).
    Servo(ServoArgs),
    /// Allocate coil currents (or Hall voltages) for a force at a position (001 III, 000 II.B).
    ///
    /// Inverts the force model with the chosen method - constant constraints 001:(2)-(5), the
    /// exact minimum-norm allocation 001:(7) solved numerically, the Taylor model 001:(10)-(11),
    /// the least-squares model 001:(12), or ls-newton (the LS model refined by Newton on the
    /// exact force equations; the default) - applies the coil limit keeping the force
    /// direction, and prints the inputs, the force they produce through the forward model and
    /// the percent error. `--sweep` prints 001:Fig.6 (max error against distance from the centre
    /// for every method), `--volume` 001:Fig.7 (force production volumes).
    ///
    /// Example: magservo allocate --pos-um 20,0,0 --force-pn 0,0,5 --json
    Allocate(crate::allocate_cmd::AllocateArgs),
    /// Frequency response of the 100 kHz six-channel flux control (000 III.C, Fig.6).
    ///
    /// Drives one pole's desired Hall voltage with a sine at log-spaced frequencies through the
    /// prefilter 000:(20), the ringing-pole-free feedback 000:(10)-(11) and the disturbance
    /// estimator 000:(15)-(18) on the actuator twin (coupling B, remanence, hysteresis, 3 A
    /// limit, Hall noise), and prints magnitude and phase of the driven pole beside the design's
    /// response e^{j(d-2)θ}(1+2b cos θ+b²)/(1+b)², and the largest coupling into the other five.
    ///
    /// Example: magservo flux-response --pole 5 --amplitude-v 2 --f-min-hz 100 --f-max-hz 4000 --points 12 --out fig6.csv
    FluxResponse(crate::flux_cmd::FluxResponseArgs),
    /// Frequency response of 3-axis force generation: voltage allocation 000:(6) + flux
    /// control (000 III.D, Fig.7).
    ///
    /// Example: magservo force-response --axis x --amplitude-pn 5 --out fig7.csv
    ForceResponse(crate::flux_cmd::ForceResponseArgs),
    /// Bias and hysteresis of current-based flux generation versus closed-loop flux control
    /// under a sinusoidal force request (000 III.B, Fig.5 and Fig.8).
    ///
    /// Example: magservo flux-hysteresis --amplitude-pn 5 --freq-hz 50 --out fig5.csv
    FluxHysteresis(crate::flux_cmd::FluxHysteresisArgs),
    /// Generate synthetic data with ground truth (bead image stacks).
    #[command(subcommand)]
    Generate(crate::vision_cmd::GenerateWhat),
    /// Calibrate from measurements (z look-up tables from z-stacks).
    #[command(subcommand)]
    Calibrate(crate::vision_cmd::CalibrateWhat),
    /// Track beads in 3-D in an image file: x-y by continuous registration against the bead's
    /// own radial template, z by fitting the look-up table's model (001 II.B); with a reference
    /// bead, drift-free positions relative to it (001 II.C).
    ///
    /// Writes frame,bead,x_px,y_px,z_um,quality (x the column, y the row, the centre of pixel
    /// (row 0, col 0) at (0, 0); z_um empty without --lut or outside its range) and, with
    /// --reference-roi, x_rel_px,y_rel_px,z_rel_um (bead minus reference). A lost bead leaves an
    /// empty row and is searched again; an unreadable frame is reported with its index and
    /// skipped.
    ///
    /// Example: magservo track beads/stack.tif --lut bead.lut.csv --out positions.csv
    Track(crate::vision_cmd::TrackArgs),
    /// Draw a run's CSV as the papers' figures (PNG).
    ///
    /// Reads `servo --task indent --out` (000 Fig.12: magnetic against desired force over the
    /// cycle phase with the error; Fig.13: the indentation-gain estimate), a recording's
    /// `ticks.csv` (`servo --record`: position error per axis and the coil currents over time)
    /// or `servo --task grid|circles --out` (Brownian std and current norm per window for both
    /// allocations).
    ///
    /// Example: magservo servo --task indent --out indent.csv && magservo report indent.csv
    Report(crate::report_cmd::ReportArgs),
}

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
}

/// Options of `magservo servo`.
#[derive(Debug, Clone, Args)]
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
    /// Rig file (TOML). Default: the built-in hexapole rig, identical to rigs/hexapole.toml.
    #[arg(long, value_name = "FILE")]
    pub rig: Option<PathBuf>,
    /// Seconds of servo time: the run (hold; default 3), each phase (force-verify; default 3),
    /// each hold (grid; default 10, as 001 IV.B), a cap on the whole schedule (circles;
    /// default: all thirteen circles), or the indentation cycles per frequency (indent;
    /// default 1, rounded to whole cycles).
    #[arg(long, value_name = "S")]
    pub seconds: Option<f64>,
    /// Seed of the thermal force and the camera noise (printed with every run).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Proportional gain K_p, pN/µm. Default: half the Jury bound 001:(18) for the rig.
    #[arg(long, value_name = "PN_PER_UM")]
    pub gain: Option<f64>,
    /// How the position reaches the servo: image (rendered frames, tracker, drift
    /// compensation) or ideal (the twin's true position at capture time plus the rig's
    /// `twin.ideal_noise_nm`; fast, skips the image path). Default: the rig's (image).
    #[arg(long, value_enum, value_name = "MODE")]
    pub measurement: Option<crate::rig::Measurement>,
    /// Integral time T_i of a PI law (K_i = K_p/T_i, 001 IV.C), ms. Default: the rig's (P law).
    #[arg(long, value_name = "MS")]
    pub integral_time_ms: Option<f64>,
    /// Target position, µm, in the measurement frame (z along the optical axis).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_xyz, allow_hyphen_values = true)]
    pub target_um: Option<[f64; 3]>,
    /// Record into DIR: frames.tif (TIFF stack), ticks.csv (every stage per tick), rig.toml.
    /// Grid and circles record each allocation into DIR/ls-newton (or the rig's method) and
    /// DIR/constant, indent each frequency into DIR/1hz, DIR/10hz, DIR/100hz.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Keep every N-th frame in frames.tif (a 512x512 frame is 0.5 MB; 1606 of them a second).
    #[arg(long, value_name = "N", default_value_t = 16)]
    pub record_frame_every: u64,
    /// Log positions, target, currents and frames to a rerun recording FILE.rrd (feature `rerun`).
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun: Option<PathBuf>,
    /// Threaded live mode (one thread per stage) instead of deterministic lock-step.
    #[arg(long)]
    pub live: bool,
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

/// Parse `x,y,z` (three finite numbers).
pub fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("expected three finite numbers x,y,z, got {s:?}")),
    }
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Servo(args) => crate::servo_cmd::run(&args).map(|s| {
            if args.json {
                println!("{}", s.json);
            } else {
                print!("{}", s.report);
            }
            s.exit_ok
        }),
        Command::Allocate(args) => crate::allocate_cmd::run(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::FluxResponse(args) => crate::flux_cmd::run_flux_response(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::ForceResponse(args) => crate::flux_cmd::run_force_response(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::FluxHysteresis(args) => crate::flux_cmd::run_flux_hysteresis(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::Generate(what) => crate::vision_cmd::run_generate(&what).map(|s| {
            print!("{s}");
            true
        }),
        Command::Calibrate(what) => crate::vision_cmd::run_calibrate(&what).map(|s| {
            print!("{s}");
            true
        }),
        Command::Track(args) => crate::vision_cmd::run_track(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::Report(args) => crate::report_cmd::run(&args).map(|s| {
            print!("{s}");
            true
        }),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
