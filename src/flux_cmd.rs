//! `magservo flux-response`, `force-response` and `flux-hysteresis`: the experiments of
//! 000 III.B–D on the actuator twin behind the 100 kHz flux loop.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};
use magservo_actuation::flux_control::FluxLoopDesign;
use magservo_actuation::AllocationMethod;
use magservo_sim::flux_rig::{
    flux_response, force_response, hysteresis_run, FluxRig, ForceSetup, HysteresisRun,
    ResponsePoint, SineForce,
};
use nalgebra::{Matrix3, Vector3};

use crate::rig::Rig;

/// Options shared by the flux experiments.
#[derive(Debug, Clone, Args)]
pub struct FluxCommon {
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
    /// Prefilter preview steps d of 000:(20) (0..=2). Default: the rig's (0).
    #[arg(long, value_name = "D")]
    pub preview: Option<usize>,
    /// Run the twin as the exact discrete model 000:(8)/(9): the controller's own B, no
    /// hysteresis, remanence, noise or current limit (simulation equals theory to 1e-9).
    #[arg(long)]
    pub ideal: bool,
    /// Write the per-frequency (or per-sample) table as CSV.
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
}

/// Options of `magservo flux-response`.
#[derive(Debug, Clone, Args)]
pub struct FluxResponseArgs {
    #[command(flatten)]
    pub common: FluxCommon,
    /// Driven pole, 1..6 (000:Fig.6 drives P5).
    #[arg(long, default_value_t = 5)]
    pub pole: usize,
    /// Amplitude of the desired Hall voltage, V (000 III.C: 2 V).
    #[arg(long, default_value_t = 2.0)]
    pub amplitude_v: f64,
    /// Lowest frequency, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub f_min_hz: f64,
    /// Highest frequency, Hz.
    #[arg(long, default_value_t = 4000.0)]
    pub f_max_hz: f64,
    /// Frequencies, log-spaced.
    #[arg(long, default_value_t = 12)]
    pub points: usize,
}

/// A measurement-frame axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Axis {
    /// x_m.
    X,
    /// y_m.
    Y,
    /// z_m (optical axis).
    Z,
}

impl Axis {
    fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }
}

/// Options of `magservo force-response`.
#[derive(Debug, Clone, Args)]
pub struct ForceResponseArgs {
    #[command(flatten)]
    pub common: FluxCommon,
    /// Axis of the desired force, measurement frame (000:Fig.7: x).
    #[arg(long, value_enum, default_value_t = Axis::X)]
    pub axis: Axis,
    /// Amplitude of the desired force, pN (000:Fig.7: 5 pN).
    #[arg(long, default_value_t = 5.0)]
    pub amplitude_pn: f64,
    /// Probe position, µm, measurement frame.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, default_value = "0,0,0")]
    pub pos_um: [f64; 3],
    /// Lowest frequency, Hz.
    #[arg(long, default_value_t = 1.0)]
    pub f_min_hz: f64,
    /// Highest frequency, Hz.
    #[arg(long, default_value_t = 4000.0)]
    pub f_max_hz: f64,
    /// Frequencies, log-spaced.
    #[arg(long, default_value_t = 10)]
    pub points: usize,
    /// Voltage allocation 000:(6) every N flux samples (1: at 100 kHz; 62: the 1.6 kHz servo
    /// tick, which cannot carry forces above its 800 Hz Nyquist frequency).
    #[arg(long, default_value_t = 1)]
    pub allocate_every: usize,
    /// Allocation method for 000:(6). Default: the rig's (ls-newton).
    #[arg(long, value_name = "METHOD")]
    pub method: Option<AllocationMethod>,
}

/// Options of `magservo flux-hysteresis`.
#[derive(Debug, Clone, Args)]
pub struct FluxHysteresisArgs {
    #[command(flatten)]
    pub common: FluxCommon,
    /// Axis of the desired force, measurement frame (000:Fig.5: z).
    #[arg(long, value_enum, default_value_t = Axis::Z)]
    pub axis: Axis,
    /// Amplitude of the desired force, pN (000 III.B: 5 pN).
    #[arg(long, default_value_t = 5.0)]
    pub amplitude_pn: f64,
    /// Frequency, Hz (000 III.B: 5 sin(100πt) pN, 50 Hz).
    #[arg(long, default_value_t = 50.0)]
    pub freq_hz: f64,
    /// Cycles measured after one settling cycle (000:Fig.8: ten).
    #[arg(long, default_value_t = 10)]
    pub cycles: usize,
    /// Voltage allocation every N flux samples (62 ≈ the 1.6 kHz servo tick).
    #[arg(long, default_value_t = 62)]
    pub allocate_every: usize,
}

fn load(common: &FluxCommon) -> Result<Rig> {
    let mut rig = crate::rig::load_hexapole(common.rig.file.as_deref())?;
    if let Some(d) = common.preview {
        rig.flux.preview = d;
    }
    rig.validate()?;
    Ok(rig)
}

/// Lowest frequency of a response sweep, Hz: each point runs several periods of its
/// frequency on the 100 kHz twin, so this bounds a sweep's time (10 s of twin time a period).
const MIN_SWEEP_HZ: f64 = 0.1;
/// Most frequencies of a sweep.
const MAX_SWEEP_POINTS: usize = 200;
/// Longest twin time of a hysteresis run, s (10⁶ flux samples at 100 kHz per second).
const MAX_HYSTERESIS_S: f64 = 60.0;

fn log_space(lo: f64, hi: f64, n: usize) -> Result<Vec<f64>> {
    crate::args::check_range("--f-min-hz", lo, MIN_SWEEP_HZ, 1e7)?;
    crate::args::check_range("--f-max-hz", hi, lo, 1e7)?;
    crate::args::check_count("--points", n as u64, 1, MAX_SWEEP_POINTS as u64)?;
    Ok(if n == 1 {
        vec![lo]
    } else {
        (0..n)
            .map(|k| lo * (hi / lo).powf(k as f64 / (n - 1) as f64))
            .collect()
    })
}

fn make_rig(rig: &Rig, seed: u64, ideal: bool) -> Result<FluxRig> {
    Ok(FluxRig::new(
        rig.flux_design()?,
        &rig.coupling()?,
        rig.flux_twin_config(seed, ideal)?,
    )?)
}

fn to_sim(e: anyhow::Error) -> magservo_sim::SimError {
    magservo_sim::SimError::Failed {
        what: "rig",
        reason: format!("{e:#}"),
    }
}

fn nyquist_check(design: &FluxLoopDesign, f_max: f64) -> Result<()> {
    let nyq = 0.5 / design.zoh.dt_s;
    if f_max >= nyq {
        bail!("f-max-hz {f_max} must be below the flux loop's Nyquist frequency {nyq} Hz");
    }
    Ok(())
}

fn write_csv(
    path: &Option<PathBuf>,
    header: &[&str],
    pts: &[ResponsePoint],
    label: &dyn Fn(usize) -> String,
) -> Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let mut csv = crate::csv_io::CsvText::new(header)?;
    for q in pts {
        let tp = if q.theory_phase_deg.is_finite() {
            format!("{:.6}", q.theory_phase_deg)
        } else {
            String::new()
        };
        csv.push(&[
            q.freq_hz.to_string(),
            label(q.input),
            label(q.output),
            format!("{:.9}", q.magnitude),
            format!("{:.6}", q.phase_deg),
            format!("{:.9}", q.theory_magnitude),
            tp,
        ])?;
    }
    csv.write(p)?;
    Ok(Some(format!("wrote {}\n", p.display())))
}

/// `magservo flux-response` (000:Fig.6).
pub fn run_flux_response(args: &FluxResponseArgs) -> Result<String> {
    let rig = load(&args.common)?;
    if !(1..=6).contains(&args.pole) {
        bail!("--pole {} must be 1..6", args.pole);
    }
    crate::args::check_range(
        "--amplitude-v",
        args.amplitude_v,
        1e-6,
        rig.actuator.hall_limit_v,
    )?;
    let design = rig.flux_design()?;
    nyquist_check(&design, args.f_max_hz)?;
    let freqs = log_space(args.f_min_hz, args.f_max_hz, args.points)?;
    let (seed, ideal) = (args.common.seed.value, args.common.ideal);
    let make = || make_rig(&rig, seed, ideal).map_err(to_sim);
    let pts = flux_response(&make, args.pole - 1, args.amplitude_v, &freqs)?;
    let mut s = String::new();
    writeln!(s, "000:Fig.6 - flux control response, {} V on P{}; lambda_c {:.4}, lambda_e {:.4}, d = {}, {:.0} Hz loop, {} twin",
        args.amplitude_v, args.pole, design.lambda_c, design.lambda_e, design.preview, 1.0 / design.zoh.dt_s,
        if ideal { "ideal (exact discrete model)" } else { "realistic (B error, hysteresis, remanence, 3 A limit, Hall noise)" })?;
    writeln!(
        s,
        "{:>10} {:>10} {:>10} {:>9} {:>10} {:>10} {:>10}",
        "f [Hz]", "|P_in|", "theory", "err [%]", "phase [°]", "theory [°]", "max coupl."
    )?;
    for f in pts.chunks(6) {
        let d = &f[args.pole - 1];
        let coupling = f
            .iter()
            .filter(|p| p.output != p.input)
            .map(|p| p.magnitude)
            .fold(0.0, f64::max);
        writeln!(
            s,
            "{:>10.1} {:>10.5} {:>10.5} {:>9.3} {:>10.2} {:>10.2} {:>9.3}%",
            d.freq_hz,
            d.magnitude,
            d.theory_magnitude,
            (d.magnitude / d.theory_magnitude - 1.0) * 100.0,
            d.phase_deg,
            d.theory_phase_deg,
            coupling * 100.0
        )?;
    }
    let label = |i: usize| (i + 1).to_string();
    if let Some(w) = write_csv(
        &args.common.out,
        &[
            "freq_hz",
            "input_pole",
            "output_pole",
            "magnitude",
            "phase_deg",
            "theory_magnitude",
            "theory_phase_deg",
        ],
        &pts,
        &label,
    )? {
        s.push_str(&w);
    }
    Ok(s)
}

struct FluxForce {
    model: magservo_actuation::QuadraticForceModel,
    allocator: Box<dyn magservo_actuation::Allocator + Send>,
    pos_a: Vector3<f64>,
    a_from_m: Matrix3<f64>,
}

impl FluxForce {
    /// A sinusoidal-force setup along measurement axis `axis`, reported in frame M.
    fn setup(&self, axis: usize, allocation_every: usize) -> ForceSetup<'_> {
        let dir_m = Vector3::from_fn(|i, _| if i == axis { 1.0 } else { 0.0 });
        ForceSetup {
            model: &self.model,
            allocator: self.allocator.as_ref(),
            pos_a: self.pos_a,
            direction_a: self.a_from_m * dir_m,
            allocation_every,
            to_report: self.a_from_m.transpose(),
        }
    }
}

fn flux_force(rig: &Rig, pos_um: [f64; 3], method: AllocationMethod) -> Result<FluxForce> {
    let model = rig.flux_force_model().quadratic()?;
    let allocator = crate::pipeline::voltage_allocator(rig, method)?;
    let frames = rig.frames()?;
    let pos_a = frames.a_from_m(&(Vector3::new(pos_um[0], pos_um[1], pos_um[2]) * 1e-6));
    Ok(FluxForce {
        model,
        allocator,
        pos_a,
        a_from_m: frames.matrix().transpose(),
    })
}

/// `magservo force-response` (000:Fig.7).
pub fn run_force_response(args: &ForceResponseArgs) -> Result<String> {
    let rig = load(&args.common)?;
    crate::args::check_range("--amplitude-pn", args.amplitude_pn, 1e-6, 1e6)?;
    crate::args::check_count("--allocate-every", args.allocate_every as u64, 1, 100_000)?;
    let design = rig.flux_design()?;
    nyquist_check(&design, args.f_max_hz)?;
    let freqs = log_space(args.f_min_hz, args.f_max_hz, args.points)?;
    let ff = flux_force(
        &rig,
        args.pos_um,
        args.method.unwrap_or(rig.allocation.method),
    )?;
    let axis = args.axis.index();
    let setup = ff.setup(axis, args.allocate_every);
    let seed = args.common.seed.value;
    let make = || make_rig(&rig, seed, args.common.ideal).map_err(to_sim);
    let ideal = || make_rig(&rig, seed, true).map_err(to_sim);
    let pts = force_response(
        &make,
        &ideal,
        &setup,
        axis,
        args.amplitude_pn * 1e-12,
        &freqs,
    )?;
    let names = ["x", "y", "z"];
    let mut s = String::new();
    writeln!(s, "000:Fig.7 - force generation response, {} pN along {}_m at ({},{},{}) um; voltage allocation every {} sample(s), flux loop {:.0} Hz, {} twin",
        args.amplitude_pn, names[axis], args.pos_um[0], args.pos_um[1], args.pos_um[2], args.allocate_every, 1.0 / design.zoh.dt_s,
        if args.common.ideal { "ideal" } else { "realistic" })?;
    writeln!(
        s,
        "theory: the same experiment on the exact discrete model (ideal twin)"
    )?;
    writeln!(
        s,
        "{:>10} {:>9} {:>9} {:>10} {:>10} {:>9} {:>9}",
        "f [Hz]", "|F_axis|", "theory", "phase [°]", "theory [°]", "|F_other|", "theory"
    )?;
    for f in pts.chunks(3) {
        let d = &f[axis];
        let other = f
            .iter()
            .filter(|p| p.output != axis)
            .map(|p| p.magnitude)
            .fold(0.0, f64::max);
        let other_t = f
            .iter()
            .filter(|p| p.output != axis)
            .map(|p| p.theory_magnitude)
            .fold(0.0, f64::max);
        writeln!(
            s,
            "{:>10.2} {:>9.5} {:>9.5} {:>10.2} {:>10.2} {:>9.5} {:>9.5}",
            d.freq_hz,
            d.magnitude,
            d.theory_magnitude,
            d.phase_deg,
            d.theory_phase_deg,
            other,
            other_t
        )?;
    }
    let label = |i: usize| names[i].to_string();
    if let Some(w) = write_csv(
        &args.common.out,
        &[
            "freq_hz",
            "input_axis",
            "output_axis",
            "magnitude",
            "phase_deg",
            "theory_magnitude",
            "theory_phase_deg",
        ],
        &pts,
        &label,
    )? {
        s.push_str(&w);
    }
    Ok(s)
}

/// `magservo flux-hysteresis` (000:Fig.5, Fig.8).
pub fn run_flux_hysteresis(args: &FluxHysteresisArgs) -> Result<String> {
    let rig = load(&args.common)?;
    use crate::args::{check_count, check_range, num};
    check_range("--amplitude-pn", args.amplitude_pn, 1e-6, 1e6)?;
    check_count("--allocate-every", args.allocate_every as u64, 1, 100_000)?;
    // The force request changes every `allocate_every` flux samples: a sine above half that
    // rate is aliased, not measured.
    let request_nyquist_hz = 0.5 * rig.flux.rate_hz / args.allocate_every as f64;
    if !(args.freq_hz.is_finite() && args.freq_hz > 0.0 && args.freq_hz < request_nyquist_hz) {
        bail!(
            "--freq-hz {}: must be above 0 and below {} Hz, the Nyquist frequency of a force \
             request every {} flux samples at {} Hz",
            num(args.freq_hz),
            num(request_nyquist_hz),
            args.allocate_every,
            num(rig.flux.rate_hz)
        );
    }
    check_count("--cycles", args.cycles as u64, 1, 100_000)?;
    let twin_s = (args.cycles as f64 + 1.0) / args.freq_hz;
    if twin_s > MAX_HYSTERESIS_S {
        bail!(
            "--cycles {} at --freq-hz {}: {} s of twin time; at most {MAX_HYSTERESIS_S} s",
            args.cycles,
            num(args.freq_hz),
            num(twin_s)
        );
    }
    let ff = flux_force(&rig, [0.0; 3], rig.allocation.method)?;
    let axis = args.axis.index();
    let setup = ff.setup(axis, args.allocate_every);
    let b = rig.coupling()?;
    let request = SineForce {
        amplitude_n: args.amplitude_pn * 1e-12,
        f_hz: args.freq_hz,
        cycles: args.cycles,
    };
    let decimate = 10;
    let mut runs: Vec<(&str, HysteresisRun)> = Vec::new();
    for (name, closed) in [("current-based", false), ("flux control", true)] {
        let mut fr = make_rig(&rig, args.common.seed.value, args.common.ideal)?;
        runs.push((
            name,
            hysteresis_run(&mut fr, &b, &setup, request, closed, decimate)?,
        ));
    }
    let names = ["x", "y", "z"];
    let mut s = String::new();
    writeln!(s, "000 III.B (Fig.5, Fig.8) - {} pN sin(2 pi {} Hz t) along {}_m at the centre, {} cycles; {} twin",
        args.amplitude_pn, args.freq_hz, names[axis], args.cycles, if args.common.ideal { "ideal" } else { "realistic" })?;
    writeln!(s, "current-based: u = B^-1 v_d open loop (000 III.B's I = K_I^-1 D_H v_d); flux control: the 100 kHz loop")?;
    writeln!(
        s,
        "{:>5} {:>10} | {:>12} {:>12} | {:>12} {:>12}",
        "pole", "|v_d| [V]", "bias [mV]", "loop [mV]", "bias [mV]", "loop [mV]"
    )?;
    writeln!(
        s,
        "{:>5} {:>10} | {:^25} | {:^25}",
        "", "", runs[0].0, runs[1].0
    )?;
    for i in 0..6 {
        let (a, c) = (&runs[0].1.channels[i], &runs[1].1.channels[i]);
        writeln!(
            s,
            "{:>5} {:>10.4} | {:>12.3} {:>12.3} | {:>12.3} {:>12.3}",
            format!("P{}", i + 1),
            a.amplitude_v,
            a.bias_v * 1e3,
            a.loop_width_v * 1e3,
            c.bias_v * 1e3,
            c.loop_width_v * 1e3
        )?;
    }
    for (name, r) in &runs {
        writeln!(
            s,
            "{name:>14}: force bias {:+.4} pN, rms force error {:.4} pN",
            r.force_bias_n * 1e12,
            r.force_rms_error_n * 1e12
        )?;
    }
    if let Some(p) = &args.common.out {
        let mut header = Vec::from(crate::cells![
            "mode", "t_s", "f_d_pn", "f_x_pn", "f_y_pn", "f_z_pn"
        ]);
        for k in 1..=6 {
            header.extend(crate::cells![
                format!("v_d{k}_v"),
                format!("v_m{k}_v"),
                format!("i{k}_a")
            ]);
        }
        let mut csv = crate::csv_io::CsvText::new(&header)?;
        for (name, r) in &runs {
            for k in 0..r.t_s.len() {
                let f = ff.a_from_m.transpose() * r.f_m[k] * 1e12;
                let six = |v: f64| format!("{v:.6}");
                let mut row = vec![name.to_string(), six(r.t_s[k]), six(r.f_d[k] * 1e12)];
                row.extend([f[0], f[1], f[2]].map(six));
                for i in 0..6 {
                    row.extend([r.v_d[k][i], r.v_m[k][i], r.currents[k][i]].map(six));
                }
                csv.push(&row)?;
            }
        }
        csv.write(p)?;
        writeln!(
            s,
            "wrote {} (every {decimate}th sample, forces in frame M)",
            p.display()
        )?;
    }
    Ok(s)
}
