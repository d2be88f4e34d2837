//! `magservo servo --rig rigs/batmag.toml --task great-circles | vortex | letters`: the
//! experiments of 002 IV on the multi-coil twin, through the same runtime, control chain and
//! guard as the hexapole: exposure → measurement → [`MultiRobotServo`] (observer, waypoint
//! filter, PID with feed-forward; 002 III.B) → [`MulticoilAllocation`] (002 III.C–D, warm
//! KKT-Newton on the fitted field model) → guard → the twin's coil amplifiers, at 25 Hz.
//!
//! The measurement is the twin's true position at the exposure plus white noise
//! (`[servo] measurement_noise_um`), swapped in where the stereo colour tracker will go: the
//! figures say how well the servo, the allocator and the fitted field model do, not the
//! cameras. The twin moves the robots in the physical field (not the fitted model the
//! allocator uses) with Stokes drag, weight and buoyancy; the coils heat, and the allocator
//! runs under thermal protection ([`ThermallyLimited`]: temperatures from the supply's V and
//! I by 002:(2), the limit derated from 100 °C, a stop at 120 °C).

use std::path::Path;

use anyhow::{bail, Context, Result};
use magservo_actuation::multicoil::allocation::{MulticoilAllocation, ThermallyLimited};
use magservo_actuation::multicoil::thermal::{CoilThermal, ThermalProtection};
use magservo_actuation::multicoil::HarmonicFieldModel;
use magservo_actuation::Fault;
use magservo_core::{Capture, ForceRequest, PositionEstimate, SourceError};
use magservo_servo::pid::PidGains;
use magservo_servo::theory::stokes_drag_n_s_per_m;
use magservo_servo::trajectory::Experiment;
use magservo_servo::two_robot::{MultiRobotServo, RobotDesign, RobotTick};
use magservo_servo::waypoint::WaypointLaw;
use magservo_sim::multicoil::{MulticoilHandle, G_M_PER_S2};
use nalgebra::Vector3;
use rand::Rng as _;

use crate::chain::{ControlChain, ForceControl, TickRecord};
use crate::csv_io::{CsvRows, Partial};
use crate::multicoil_rig::MulticoilRig;
use crate::runtime::{run_lockstep, Acquire, Ending, Estimator};

/// One exposure of the twin (the ideal measurement needs no image).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Exposure counter, the tick.
    pub index: u64,
    /// Exposure time, s.
    pub timestamp_s: f64,
}

impl Capture for Exposure {
    fn index(&self) -> u64 {
        self.index
    }
    fn timestamp_s(&self) -> f64 {
        self.timestamp_s
    }
}

/// The twin's exposures, one per tick.
#[derive(Debug)]
pub struct TwinExposures(pub MulticoilHandle);

impl Acquire for TwinExposures {
    type Item = Exposure;
    fn acquire(&mut self) -> Result<Option<Exposure>, SourceError> {
        let (index, timestamp_s) = self.0.expose();
        Ok(Some(Exposure { index, timestamp_s }))
    }
}

/// The ideal measurement: every robot's true position at the exposure plus white Gaussian
/// noise of `noise_m` per axis.
#[derive(Debug)]
pub struct IdealPositions {
    /// The twin.
    pub handle: MulticoilHandle,
    /// Noise std per axis, m.
    pub noise_m: f64,
    /// Noise generator.
    pub rng: magservo_datasets::beads::ImageRng,
}

impl Estimator<Exposure> for IdealPositions {
    type Estimate = Vec<PositionEstimate>;
    fn estimate(&mut self, e: &Exposure) -> Result<Vec<PositionEstimate>, Fault> {
        let exposed = self.handle.lock().exposed_m.clone();
        Ok(exposed
            .iter()
            .enumerate()
            .map(|(body, p)| PositionEstimate {
                body,
                tick: e.index,
                timestamp_s: e.timestamp_s,
                pos_m: p + Vector3::from_fn(|_, _| {
                    self.noise_m * self.rng.sample::<f64, _>(rand_distr::StandardNormal)
                }),
            })
            .collect())
    }
}

/// [`MultiRobotServo`] as the chain's controller: one force request per robot at its
/// observed position; a failed measurement is passed on (the guard stops the coils) and
/// resets the integrals.
#[derive(Debug)]
pub struct TwoRobotControl {
    /// The servo.
    pub servo: MultiRobotServo,
}

impl ForceControl<Vec<PositionEstimate>> for TwoRobotControl {
    type Output = Vec<RobotTick>;
    fn step(
        &mut self,
        tick: u64,
        estimate: Result<&Vec<PositionEstimate>, Fault>,
    ) -> (Vec<RobotTick>, Result<Vec<ForceRequest>, Fault>) {
        let est = match estimate {
            Ok(e) => e,
            Err(f) => {
                self.servo.reset();
                return (Vec::new(), Err(f));
            }
        };
        let t = est.first().map_or(0.0, |e| e.timestamp_s);
        let pos: Vec<Vector3<f64>> = est.iter().map(|e| e.pos_m).collect();
        match self.servo.step(t, &pos) {
            Ok(out) => {
                let req = out
                    .iter()
                    .enumerate()
                    .map(|(body, r)| ForceRequest {
                        body,
                        force_m: r.force_n,
                        pos_m: r.estimate_m,
                    })
                    .collect();
                (out, Ok(req))
            }
            Err(e) => (
                Vec::new(),
                Err(Fault::Controller {
                    tick,
                    reason: e.to_string(),
                }),
            ),
        }
    }
}

/// Per-robot figures of a run over the paths' time (after the approach).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RobotFigures {
    /// Radius, µm.
    pub radius_um: f64,
    /// RMS of the 3-D distance between the true position and the preset path, µm.
    pub error_rms_um: f64,
    /// Standard deviation of that distance, µm.
    pub error_sd_um: f64,
    /// Largest distance, µm.
    pub error_max_um: f64,
    /// Mean speed of the true position, µm/s.
    pub mean_speed_um_per_s: f64,
    /// RMS of measured minus true position (3-D), µm.
    pub measurement_rms_um: f64,
    /// Ticks on the path (after the approach) the figures are over.
    pub path_ticks: u64,
}

/// A run's outcome.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MulticoilServoSummary {
    /// The experiment.
    pub task: Experiment,
    /// Ticks run.
    pub ticks: u64,
    /// Servo rate, Hz.
    pub rate_hz: f64,
    /// Seconds of servo time.
    pub seconds: f64,
    /// Seed of the measurement noise.
    pub seed: u64,
    /// Robot 1, robot 2.
    pub robots: Vec<RobotFigures>,
    /// Largest |I| over every coil and tick, A.
    pub peak_current_a: f64,
    /// The coils' limit, A.
    pub current_limit_a: f64,
    /// Hottest coil temperature reached, °C.
    pub peak_temperature_c: f64,
    /// Coolant temperature, °C.
    pub coolant_c: f64,
    /// Why the run stopped early, if it did.
    pub fault: Option<String>,
    /// Wall time per tick, µs (the twin's physics included).
    pub wall_us_per_tick: f64,
}

/// 002 IV's reported errors (RMS ± SD, µm) and mean speeds (µm/s) per robot, where given.
fn paper_figures(task: Experiment) -> [Option<(f64, f64, f64)>; 2] {
    match task {
        Experiment::GreatCircles => [Some((97.0, 47.0, 209.0)), Some((97.0, 47.0, 209.0))],
        Experiment::Vortex => [Some((82.0, 40.0, 0.0)), Some((77.0, 32.0, 122.0))],
        Experiment::Letters => [None, Some((71.0, 41.0, 171.0))],
    }
}

impl MulticoilServoSummary {
    /// The printed report.
    pub fn report(&self, rig_name: &str) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "servo {} on the multicoil twin ({rig_name}): {} ticks at {} Hz ({:.1} s), ideal \
             measurement, seed {}",
            self.task.name(),
            self.ticks,
            self.rate_hz,
            self.seconds,
            self.seed
        );
        let paper = paper_figures(self.task);
        if self.robots.iter().all(|r| r.path_ticks == 0) {
            let _ = writeln!(
                s,
                "no tick on the paths yet: they start after the approach ([servo] approach_s)"
            );
        }
        for (j, r) in self
            .robots
            .iter()
            .enumerate()
            .filter(|(_, r)| r.path_ticks > 0)
        {
            let p = match paper[j] {
                Some((e, sd, v)) if v > 0.0 => format!(" (002: {e} ± {sd} µm at {v} µm/s)"),
                Some((e, sd, _)) => format!(" (002: {e} ± {sd} µm, held)"),
                None => String::new(),
            };
            let _ = writeln!(
                s,
                "robot {} (r {} µm): error {:.1} ± {:.1} µm RMS ± SD, max {:.1} µm, mean speed \
                 {:.0} µm/s{p}; measurement {:.1} µm rms",
                j + 1,
                r.radius_um,
                r.error_rms_um,
                r.error_sd_um,
                r.error_max_um,
                r.mean_speed_um_per_s,
                r.measurement_rms_um
            );
        }
        let _ = writeln!(
            s,
            "coils: peak |I| {:.2} A (limit {} A), hottest {:.1} °C (coolant {} °C); {:.0} µs per \
             tick",
            self.peak_current_a,
            self.current_limit_a,
            self.peak_temperature_c,
            self.coolant_c,
            self.wall_us_per_tick
        );
        match &self.fault {
            None => s.push_str("completed\n"),
            Some(f) => {
                let _ = writeln!(s, "stopped: {f}; coils at zero");
            }
        }
        s
    }
}

/// The servo designs of the rig's two robots for `task`.
pub fn designs(rig: &MulticoilRig, task: Experiment) -> Result<Vec<RobotDesign>> {
    let sv = &rig.servo;
    let paths = task.paths()?;
    let omega = std::f64::consts::TAU * sv.bandwidth_hz;
    Ok(paths
        .into_iter()
        .enumerate()
        .map(|(j, path)| {
            let s = rig.sphere(j, Vector3::zeros());
            let v = s.volume_m3();
            let drag = stokes_drag_n_s_per_m(s.radius_m, rig.medium.viscosity_pa_s);
            let rho = s.density_kg_per_m3;
            let weight = (rho - rig.medium.density_kg_per_m3) * v * G_M_PER_S2;
            let mut gains = PidGains::for_overdamped(
                drag,
                rho * v,
                omega,
                sv.integral_limit_weights * weight.abs(),
            );
            gains.kd_n_s_per_m = sv.kd_over_drag * drag;
            RobotDesign {
                path,
                gains,
                bias_n: Vector3::new(0.0, 0.0, weight),
                mobility_m_per_n_s: 1.0 / drag,
                observer_pole: sv.observer_pole,
                waypoint: WaypointLaw {
                    tau_per_m: sv.tau_per_mm * 1e3,
                    tau_min_s: sv.tau_min_s,
                    tau_max_s: sv.tau_max_s,
                },
            }
        })
        .collect())
}

/// Columns of `--out`.
fn columns(n_coils: usize) -> Vec<String> {
    let mut c = vec!["tick".to_string(), "t_s".to_string()];
    for j in 1..=2 {
        for what in ["path", "meas", "true", "force"] {
            let unit = if what == "force" { "n" } else { "m" };
            for a in ["x", "y", "z"] {
                c.push(format!("r{j}_{what}_{a}_{unit}"));
            }
        }
    }
    c.extend((1..=n_coils).map(|k| format!("i{k}_a")));
    c.push("t_max_c".into());
    c.push("fault".into());
    c
}

#[derive(Default)]
struct Accum {
    e2: f64,
    e1: f64,
    emax: f64,
    n: f64,
    m2: f64,
    path_len: f64,
    last: Option<Vector3<f64>>,
    t0: Option<f64>,
    t1: f64,
}

/// Run `task` on the rig's twin for at most `seconds` (default: the whole experiment), seeded,
/// writing every tick to `out` when given.
pub fn run(
    rig: &MulticoilRig,
    task: Experiment,
    seconds: Option<f64>,
    seed: u64,
    field: Option<&Path>,
    out: Option<&Path>,
) -> Result<MulticoilServoSummary> {
    let sv = &rig.servo;
    let dt = 1.0 / sv.rate_hz;
    let designs = designs(rig, task)?;
    let servo = MultiRobotServo::new(designs, dt, sv.approach_s)?;
    let duration = seconds.map_or(servo.duration_s(), |s| s.min(servo.duration_s()));
    let ticks = (duration / dt).round().max(1.0) as u64;
    let offset = Vector3::from(sv.start_offset_mm) * 1e-3;
    let start = [
        servo.path_at(0, 0.0) + offset,
        servo.path_at(1, 0.0) + offset,
    ];
    let mut twin = rig.twin(start)?;
    let coolant_c = twin
        .coils
        .temperature_c()
        .first()
        .copied()
        .unwrap_or(f64::NAN);
    if let Some(t) = sv.coil_start_c {
        for k in 0..rig.n_coils() {
            twin.coils.set_temperature_c(k, t);
        }
    }
    // Until a coil carries enough current for 002:(2), its estimate is where the twin starts.
    let start_c = twin.coils.temperature_c().to_vec();
    let handle = MulticoilHandle::new(twin, dt, sv.latency_ms * 1e-3)?;
    let model: HarmonicFieldModel = rig.field_model(field)?;
    let k_mag = vec![rig.k_mag(0), rig.k_mag(1)];
    let mut protection = ThermalProtection::new(
        CoilThermal::batmag_cooled(),
        rig.n_coils(),
        rig.coils.current_limit_a,
    );
    protection.temperature_c = start_c;
    let allocator = ThermallyLimited::new(
        MulticoilAllocation::new(model, k_mag, rig.coils.current_limit_a),
        protection,
        handle.clone(),
        dt,
    );
    let mut chain = ControlChain::new(
        TwoRobotControl {
            servo: servo.clone(),
        },
        allocator,
        rig.coils.current_limit_a,
    );
    let mut source = TwinExposures(handle.clone());
    let mut estimator = IdealPositions {
        handle: handle.clone(),
        noise_m: sv.measurement_noise_um * 1e-6,
        rng: magservo_datasets::beads::seeded_rng(seed ^ 0x2B07_5E50),
    };
    let mut driver = handle.clone();
    let mut rows = match out {
        Some(p) => Some((
            CsvRows::new(p, Partial::create(p)?, &columns(rig.n_coils()))?,
            p,
        )),
        None => None,
    };
    let mut acc: [Accum; 2] = Default::default();
    let (mut peak_i, mut peak_t): (f64, f64) = (0.0, coolant_c);
    let approach = servo.approach_s();
    let mut sink = |e: &Exposure, rec: &TickRecord<Vec<PositionEstimate>, Vec<RobotTick>>| {
        let (exposed, t_max) = {
            let t = handle.lock();
            let tmax = t
                .twin
                .coils
                .temperature_c()
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            (t.exposed_m.clone(), tmax)
        };
        let cmd = rec.command();
        peak_i = cmd.values.iter().fold(peak_i, |m, v| m.max(v.abs()));
        peak_t = peak_t.max(t_max);
        let t = e.timestamp_s;
        let paths = [servo.path_at(0, t), servo.path_at(1, t)];
        for (j, a) in acc.iter_mut().enumerate() {
            let Some(p) = exposed.get(j) else { continue };
            if t >= approach - 1e-9 {
                let err = (p - paths[j]).norm();
                a.e2 += err * err;
                a.e1 += err;
                a.emax = a.emax.max(err);
                a.n += 1.0;
                if let Some(m) = rec.track.as_ref().and_then(|m| m.get(j)) {
                    a.m2 += (m.pos_m - p).norm_squared();
                }
                if let Some(l) = a.last {
                    a.path_len += (p - l).norm();
                }
                a.last = Some(*p);
                a.t0.get_or_insert(t);
                a.t1 = t;
            }
        }
        if let Some((w, path)) = rows.as_mut() {
            let mut cells: Vec<String> = vec![e.index.to_string(), t.to_string()];
            for (j, path_j) in paths.iter().enumerate() {
                let r = rec.control.get(j);
                let meas = rec.track.as_ref().and_then(|m| m.get(j)).map(|m| m.pos_m);
                let truth = exposed.get(j).copied();
                for v in [Some(*path_j), meas, truth, r.map(|r| r.force_n)] {
                    for a in 0..3 {
                        cells.push(v.map_or(String::new(), |v| v[a].to_string()));
                    }
                }
            }
            cells.extend(cmd.values.iter().map(|v| v.to_string()));
            cells.push(t_max.to_string());
            cells.push(rec.fault.clone().unwrap_or_default());
            w.push(&cells)
                .with_context(|| format!("--out {}", path.display()))?;
        }
        Ok(())
    };
    let wall = std::time::Instant::now();
    let ending = run_lockstep(
        &mut source,
        &mut driver,
        &mut estimator,
        &mut chain,
        ticks,
        &mut sink,
    )?;
    let wall_s = wall.elapsed().as_secs_f64();
    if let Some((w, _)) = rows {
        w.into_inner()?.finish()?;
    }
    let ran = handle.lock().exposures;
    let robots = acc
        .iter()
        .enumerate()
        .map(|(j, a)| {
            let n = a.n.max(1.0);
            let rms = (a.e2 / n).sqrt();
            let mean = a.e1 / n;
            let span = a.t0.map_or(0.0, |t0| a.t1 - t0);
            RobotFigures {
                radius_um: rig.robots.radius_um[j],
                error_rms_um: rms * 1e6,
                error_sd_um: (rms * rms - mean * mean).max(0.0).sqrt() * 1e6,
                error_max_um: a.emax * 1e6,
                mean_speed_um_per_s: if span > 0.0 {
                    a.path_len / span * 1e6
                } else {
                    0.0
                },
                measurement_rms_um: (a.m2 / n).sqrt() * 1e6,
                path_ticks: a.n as u64,
            }
        })
        .collect();
    Ok(MulticoilServoSummary {
        task,
        ticks: ran,
        rate_hz: sv.rate_hz,
        seconds: ran as f64 * dt,
        seed,
        robots,
        peak_current_a: peak_i,
        current_limit_a: rig.coils.current_limit_a,
        peak_temperature_c: peak_t,
        coolant_c,
        fault: match ending {
            Ending::Completed | Ending::EndOfStream => None,
            Ending::Fault(f) => Some(f),
        },
        wall_us_per_tick: wall_s / ran.max(1) as f64 * 1e6,
    })
}

/// Refuse the hexapole-only options of `servo` on a multicoil rig.
pub fn check_options(a: &crate::servo_cmd::ServoArgs) -> Result<()> {
    let hexapole_only = [
        ("--gain", a.gain.is_some()),
        ("--measurement", a.measurement.is_some()),
        ("--integral-time-ms", a.integral_time_ms.is_some()),
        ("--target-um", a.target_um.is_some()),
        ("--record", a.record.is_some()),
        ("--rerun", a.rerun.is_some()),
        ("--live", a.live),
        ("--allocation", a.allocation.is_some()),
        ("--drive", a.drive.is_some()),
        ("--cut-after", a.cut_after.is_some()),
    ];
    if let Some((name, _)) = hexapole_only.iter().find(|(_, set)| *set) {
        bail!(
            "{name} is not available on a multicoil rig yet: its servo runs lock-step on the \
             ideal measurement, with --seconds, --seed, --out and --json"
        );
    }
    Ok(())
}
