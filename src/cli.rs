//! The command line: the subcommands and the entry point. Each subcommand's module owns its
//! options (`Args`) and its `run`; shared option parsers are in [`crate::args`].

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    /// to the minimum norm of 001:(7) by KKT Newton) → current limits and safe stop → coils, on the
    /// hexapole digital twin. Prints per axis the mean position error and
    /// the standard deviation of the bead's Brownian motion beside the value theory predicts for
    /// the gain and the two-tick delay (001:(17)).
    Servo(crate::servo_cmd::ServoArgs),
    /// Allocate coil currents (or Hall voltages) for a force at a position (001 III, 000 II.B).
    ///
    /// Inverts the force model with the chosen method - constant constraints 001:(2)-(5), the
    /// exact minimum-norm allocation 001:(7) solved numerically, the Taylor model 001:(10)-(11),
    /// the least-squares model 001:(12), or ls-newton (the LS model refined to 001:(7)'s minimum
    /// norm by KKT Newton; the default) - applies the coil limit keeping the force
    /// direction, and prints the inputs, the force they produce through the forward model and
    /// the percent error. `--sweep` prints 001:Fig.6 (max error against distance from the centre
    /// for every method), `--volume` 001:Fig.7 (force production volumes).
    ///
    /// With a multicoil rig (`--rig rigs/batmag.toml`): the two-robot allocation of 002 III.D,
    /// min ‖I‖² subject to both robots' forces and the coil limits (nonconvex: Newton on the
    /// KKT conditions, multi-start from the SDP relaxation's currents, certified globally
    /// optimal when the relaxation is tight; 002:(13) scaling when no solution is within the
    /// limits), with the SDP lower bound and the condition of the Jacobian 002:(16).
    ///
    /// Example: magservo allocate --pos-um 20,0,0 --force-pn 0,0,5 --json
    ///
    /// Example: magservo allocate --rig rigs/batmag.toml --pos-mm 2,0,0 --force-mn 0,0,0.012 --pos2-mm -3,1,0 --force2-mn 0.001,0,0.0045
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
    /// Generate synthetic data with ground truth (bead image stacks, teslameter grids).
    #[command(subcommand)]
    Generate(crate::generate_cmd::GenerateWhat),
    /// Calibrate from measurements (z look-up tables from z-stacks, field models from
    /// teslameter grids).
    #[command(subcommand)]
    Calibrate(crate::calibrate_cmd::CalibrateWhat),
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
    Track(crate::track_cmd::TrackArgs),
    /// Track the multi-coil rig's two robots in 3-D from two cameras (002 III.A): per view
    /// the largest blob of each robot's HSV range, its centre the circle fitted to its
    /// sub-pixel outline (--centroid: the blob's centroid, 002's), undistorted through the
    /// camera file's lens model, triangulated (DLT refined on the reprojection error). A robot
    /// partly hidden behind the other in a view is flagged occluded and measured from the
    /// outline it keeps against the background; one wholly hidden there is placed on the
    /// other view's ray at the depth of its last position, flagged occluded; one missing
    /// otherwise is lost in that frame (empty position).
    ///
    /// Writes frame,robot,x_m,y_m,z_m,reproj_px,lost,occluded (m in camera 1's frame, or the
    /// rig's with --world; robot 1, 2 in the rig file's order).
    ///
    /// Example: magservo track-stereo --cameras scenes/stereo.toml --left scenes/left --right scenes/right --out pos.csv --truth scenes/truth.csv
    TrackStereo(crate::stereo_cmd::TrackStereoArgs),
    /// Evaluate a multi-coil field model (`calibrate field --out`) at points (002 III.C).
    ///
    /// Reads x_m,y_m,z_m per row and writes them with each coil's field per ampere
    /// Bx_c1,By_c1,Bz_c1,... (T/A) and its gradient dB{a}_d{i}_c{k} = ∂B_a/∂p_i (T/(A·m)).
    /// Points outside the cube the model was fitted over are refused (a polynomial
    /// extrapolates badly).
    ///
    /// Example: magservo field field.toml --points pts.csv --out field.csv
    Field(crate::field_cmd::FieldArgs),
    /// Replay a `servo --record` directory (or an image sequence) through the pipeline that
    /// runs live: tracker, drift compensation, controller, allocator and guard, lock-step and
    /// open loop (the frames are what happened; no plant).
    ///
    /// Writes the ticks.csv columns (--out) and, for a recording, prints the largest
    /// difference per column against it: with every frame recorded (`servo --record-frame-every
    /// 1`) and the recorded rig, the replay is the recording bit for bit. With --rig (other
    /// gains, allocation or limits) it shows what the controller would have commanded; with
    /// --lut, what another z table measures. An image sequence (TIFF stack, folder, video) is
    /// tracked at the rig's rate: frame k is tick k.
    ///
    /// Example: magservo servo --seconds 0.2 --record-frame-every 1 --record run && magservo replay run
    Replay(crate::replay_cmd::ReplayArgs),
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

/// Exit status of a run that completed.
pub const EXIT_OK: u8 = 0;
/// Exit status of bad input or usage: a malformed option, file, key or value (nothing ran, or
/// the command stopped before driving anything).
pub const EXIT_BAD_INPUT: u8 = 1;
/// Exit status of a fault during a run (lost tracking, a failed source, driver or recorder):
/// the coils were put at zero and held there.
pub const EXIT_FAULT: u8 = 2;

/// Entry point of the binary. Exit statuses: [`EXIT_OK`], [`EXIT_BAD_INPUT`] (clap's usage
/// errors included: clap's own default, 2, would be confused with a fault) and [`EXIT_FAULT`].
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // `--help` and `--version` are "errors" to clap that print to stdout and succeed.
            let code = if e.use_stderr() {
                EXIT_BAD_INPUT
            } else {
                EXIT_OK
            };
            // A failed print (closed pipe) changes nothing about the status.
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    crate::table_cache::install_from_env();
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
        Command::Generate(what) => crate::generate_cmd::run_generate(&what).map(|s| {
            print!("{s}");
            true
        }),
        Command::Calibrate(what) => crate::calibrate_cmd::run_calibrate(&what).map(|s| {
            print!("{s}");
            true
        }),
        Command::Track(args) => crate::track_cmd::run_track(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::TrackStereo(args) => crate::stereo_cmd::run_track(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::Field(args) => crate::field_cmd::run_field(&args).map(|s| {
            print!("{s}");
            true
        }),
        Command::Replay(args) => crate::replay_cmd::run(&args).map(|s| {
            if args.json {
                println!("{}", s.json);
            } else {
                print!("{}", s.report);
            }
            s.exit_ok
        }),
        Command::Report(args) => crate::report_cmd::run(&args).map(|s| {
            print!("{s}");
            true
        }),
    };
    match result {
        Ok(true) => ExitCode::from(EXIT_OK),
        Ok(false) => ExitCode::from(EXIT_FAULT),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_BAD_INPUT)
        }
    }
}
