//! `magservo servo --rig rigs/batmag.toml --task great-circles | vortex | letters`: the
//! experiments of 002 IV on the multi-coil twin, through the same runtime, control chain and
//! guard as the hexapole: exposure → measurement → [`MultiRobotServo`] (observer, waypoint
//! filter, PID with feed-forward; 002 III.B) → [`MulticoilAllocation`] (002 III.C–D, warm
//! KKT-Newton on the fitted field model) → guard → the twin's coil amplifiers, at 25 Hz.
//!
//! The measurement (`[servo] measurement`, `--measurement`) is either the image path (the
//! twin's two RGB cameras render each exposure, [`StereoTwin`]; [`StereoPositions`] finds
//! each robot's HSV blob in a window around its predicted image position, triangulates and
//! flags occlusions, 002 III.A) or the ideal one, the twin's true position plus white noise
//! ([`IdealPositions`]), which says how well the servo, the allocator and the fitted field
//! model do without the cameras. A robot that the tracker loses stops the coils. The twin
//! moves the robots in the physical field (not the fitted model the
//! allocator uses) with Stokes drag, weight and buoyancy; the coils heat, and the allocator
//! runs under thermal protection ([`ThermallyLimited`]: temperatures from the supply's V and
//! I by 002:(2), the limit derated from 100 °C, a stop at 120 °C).

use std::path::Path;

use anyhow::{bail, Context, Result};
use magservo_actuation::multicoil::allocation::{MulticoilAllocation, ThermallyLimited};
use magservo_actuation::multicoil::thermal::{CoilThermal, ThermalProtection};
use magservo_actuation::multicoil::HarmonicFieldModel;
use magservo_actuation::Fault;
use magservo_core::camera::Camera;
use magservo_core::{
    ActuatorUnit, CameraImage, Capture, ForceRequest, PositionEstimate, SourceError,
};
use magservo_servo::pid::PidGains;
use magservo_servo::theory::stokes_drag_n_s_per_m;
use magservo_servo::trajectory::Experiment;
use magservo_servo::two_robot::{MultiRobotServo, RobotDesign, RobotTick};
use magservo_servo::waypoint::WaypointLaw;
use magservo_sim::multicoil::{MulticoilHandle, G_M_PER_S2};
use magservo_sim::pacing::{Pacer, Pacing, PacingReport};
use magservo_sim::stereo::{DyedSphere, Look, StereoTwin, DYES};
use magservo_vision::colour::{ColourClass, PixelRect};
use magservo_vision::stereo_track::{track_pair, StereoFix, StereoSettings};
use nalgebra::Vector3;
use rand::Rng as _;

use crate::chain::{ControlChain, ForceControl, TickRecord};
use crate::csv_io::{CsvRows, Partial};
use crate::multicoil_rig::MulticoilRig;
use crate::record::{FrameSink, Recording};
use crate::rig::Measurement;
use crate::runtime::{run_lockstep, run_threaded, Acquire, Ending, Estimator};

/// One exposure of the twin: its tick and time, both cameras' frames on the image path (the
/// ideal measurement needs none), and what the twin knew at it.
#[derive(Debug, Clone)]
pub struct Exposure {
    /// Exposure counter, the tick.
    pub index: u64,
    /// Exposure time, s.
    pub timestamp_s: f64,
    /// Camera 1's and camera 2's frames, if rendered.
    pub frames: Option<std::sync::Arc<[CameraImage; 2]>>,
    /// The twin's state at the exposure (a rig's cameras have none).
    pub truth: Option<ExposedTruth>,
}

/// The twin's state at an exposure, carried with it so that a threaded run's later stages
/// and its recorder see this exposure's, not the twin's state when they run.
#[derive(Debug, Clone, PartialEq)]
pub struct ExposedTruth {
    /// Every robot's true position, rig frame, m.
    pub pos_m: Vec<Vector3<f64>>,
    /// The hottest coil, °C.
    pub hottest_coil_c: f64,
}

impl Capture for Exposure {
    fn index(&self) -> u64 {
        self.index
    }
    fn timestamp_s(&self) -> f64 {
        self.timestamp_s
    }
}

/// Take the twin's next exposure when `clock` says it is due (no frames).
fn expose(handle: &MulticoilHandle, clock: &mut Pacer) -> Exposure {
    clock.wait(|| handle.lock().clock());
    let (index, timestamp_s) = handle.expose();
    let t = handle.lock();
    Exposure {
        index,
        timestamp_s,
        frames: None,
        truth: Some(ExposedTruth {
            pos_m: t.exposed_m.clone(),
            hottest_coil_c: t.hottest_coil_c(),
        }),
    }
}

/// The twin's exposures without images, one per tick (the ideal measurement's source).
#[derive(Debug)]
pub struct TwinExposures {
    /// The twin.
    pub handle: MulticoilHandle,
    /// When exposures are due.
    pub clock: Pacer,
}

impl TwinExposures {
    /// Exposures of the twin behind `handle`, whenever asked.
    pub fn new(handle: MulticoilHandle) -> Self {
        Self {
            handle,
            clock: Pacer::default(),
        }
    }
}

impl Acquire for TwinExposures {
    type Item = Exposure;
    fn acquire(&mut self) -> Result<Option<Exposure>, SourceError> {
        Ok(Some(expose(&self.handle, &mut self.clock)))
    }
}

/// One robot's measured position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotMeasurement {
    /// Position, rig frame, m.
    pub estimate: PositionEstimate,
    /// One view saw only part of the robot (the position leans on the other view and the
    /// prediction).
    pub occluded: bool,
    /// Found by a whole-frame search (the first exposure, or lost from its windows).
    pub searched_whole: bool,
    /// The unit direction (rig frame) along which the position was not measured: the one
    /// view's ray, where the depth along it is the prediction's (the robot wholly hidden in
    /// the other view). The observer runs on its model along it.
    pub unmeasured_along: Option<Vector3<f64>>,
}

/// The ideal measurement: every robot's true position at the exposure plus white Gaussian
/// noise of `noise_m` per axis.
#[derive(Debug)]
pub struct IdealPositions {
    /// Noise std per axis, m.
    pub noise_m: f64,
    /// Noise generator.
    pub rng: magservo_datasets::beads::ImageRng,
}

impl Estimator<Exposure> for IdealPositions {
    type Estimate = Vec<RobotMeasurement>;
    fn estimate(&mut self, e: &Exposure) -> Result<Vec<RobotMeasurement>, Fault> {
        let Some(truth) = &e.truth else {
            return Err(Fault::Upstream {
                tick: e.index,
                reason: "the ideal measurement needs the twin's exposures".into(),
            });
        };
        Ok(truth
            .pos_m
            .iter()
            .enumerate()
            .map(|(body, p)| RobotMeasurement {
                estimate: PositionEstimate {
                    body,
                    tick: e.index,
                    timestamp_s: e.timestamp_s,
                    pos_m: p + Vector3::from_fn(|_, _| {
                        self.noise_m * self.rng.sample::<f64, _>(rand_distr::StandardNormal)
                    }),
                },
                occluded: false,
                searched_whole: false,
                unmeasured_along: None,
            })
            .collect())
    }
}

/// The twin's stereo cameras as the frame source: each tick's exposure of the dyed robots
/// (robot j in `DYES[j]`, radius `radii_m[j]`) where the twin has them.
#[derive(Debug)]
pub struct TwinStereoFrames {
    /// The twin.
    pub handle: MulticoilHandle,
    /// Its cameras.
    pub cameras: StereoTwin,
    /// Robot radii, m.
    pub radii_m: Vec<f64>,
    /// Sensor noise generator.
    pub rng: magservo_datasets::beads::ImageRng,
    /// When exposures are due.
    pub clock: Pacer,
}

impl Acquire for TwinStereoFrames {
    type Item = Exposure;
    fn acquire(&mut self) -> Result<Option<Exposure>, SourceError> {
        let mut e = expose(&self.handle, &mut self.clock);
        let exposed = e.truth.as_ref().map_or(&[][..], |t| &t.pos_m[..]);
        let spheres: Vec<DyedSphere> = exposed
            .iter()
            .zip(&self.radii_m)
            .zip(DYES.iter().cycle())
            .map(|((p, r), dye)| DyedSphere {
                centre_m: *p,
                radius_m: *r,
                albedo: *dye,
            })
            .collect();
        e.frames = Some(self.cameras.expose(&spheres, &mut self.rng));
        Ok(Some(e))
    }
}

/// The image path's estimator: in both views each robot's largest blob of its colour class,
/// searched in a window around the robot's predicted image position (the least-squares line
/// through its last [`HISTORY`] two-view positions, extrapolated; the silhouette's radius plus
/// `roi_margin_px` on each side), triangulated and
/// checked for occlusion ([`track_pair`], 002 III.A). A robot not found in its windows is
/// searched in the whole frame (coarse to fine); one not found there either is lost tracking.
#[derive(Debug)]
pub struct StereoPositions {
    /// The cameras, rig frame.
    pub cameras: [Camera; 2],
    /// Robot j's colours.
    pub classes: Vec<ColourClass>,
    /// Tracker settings.
    pub settings: StereoSettings,
    /// Robot radii, m (the windows' size).
    pub radii_m: Vec<f64>,
    /// Window margin beyond the silhouette, px.
    pub roi_margin_px: f64,
    /// Each robot's last positions measured in both views (time s, position m), newest last.
    history: Vec<std::collections::VecDeque<(f64, Vector3<f64>)>>,
}

/// Positions [`StereoPositions`] predicts from: 0.4 s at 25 Hz, which averages the
/// measurement noise down in the velocity (σ_v ≈ σ √12 / (N^1.5 T)) while a path's curvature
/// over it stays below a micrometre.
pub const HISTORY: usize = 10;

impl StereoPositions {
    /// An estimator with no history (its first exposure is searched whole).
    pub fn new(
        cameras: [Camera; 2],
        classes: Vec<ColourClass>,
        radii_m: Vec<f64>,
        roi_margin_px: f64,
    ) -> Self {
        Self {
            cameras,
            classes,
            settings: StereoSettings::default(),
            radii_m,
            roi_margin_px,
            history: Vec::new(),
        }
    }

    /// Each robot's predicted position at `t_s`, m: the least-squares line through its last
    /// [`HISTORY`] positions measured in both views, extrapolated (constant velocity; one
    /// position: constant).
    fn predicted(&self, t_s: f64) -> Option<Vec<Vector3<f64>>> {
        if self.history.len() != self.classes.len() {
            return None;
        }
        self.history
            .iter()
            .map(|h| {
                let n = h.len() as f64;
                let (first, _) = *h.front()?;
                let tm = h.iter().map(|(t, _)| t - first).sum::<f64>() / n;
                let pm = h.iter().map(|(_, p)| p).sum::<Vector3<f64>>() / n;
                let stt: f64 = h.iter().map(|(t, _)| (t - first - tm).powi(2)).sum();
                let v = if stt > 0.0 {
                    h.iter()
                        .map(|(t, p)| (p - pm) * (t - first - tm))
                        .sum::<Vector3<f64>>()
                        / stt
                } else {
                    Vector3::zeros()
                };
                Some(pm + v * (t_s - first - tm))
            })
            .collect()
    }

    /// The search windows around `predicted`, per robot and view.
    fn windows(&self, predicted: &[Vector3<f64>]) -> Vec<[Option<PixelRect>; 2]> {
        predicted
            .iter()
            .zip(&self.radii_m)
            .map(|(p, r)| {
                std::array::from_fn(|v| {
                    let cam = &self.cameras[v];
                    let k = &cam.intrinsics;
                    let uv = cam.project(p)?;
                    let z = cam.to_camera(p).z;
                    let side = 2.0 * (k.fx.max(k.fy) * r / z.max(1e-9) + self.roi_margin_px);
                    let n = side.ceil() as usize;
                    PixelRect::around(uv[0], uv[1], n, n, k.width, k.height)
                })
            })
            .collect()
    }

    fn track(
        &self,
        frames: &[CameraImage; 2],
        windows: Option<&[[Option<PixelRect>; 2]]>,
        predicted: Option<&[Vector3<f64>]>,
        tick: u64,
    ) -> Result<Vec<StereoFix>, Fault> {
        track_pair(
            &self.cameras,
            [&frames[0], &frames[1]],
            &self.classes,
            windows,
            predicted,
            &self.settings,
        )
        .map_err(|e| Fault::LostTracking {
            tick,
            reason: e.to_string(),
        })
    }
}

impl Estimator<Exposure> for StereoPositions {
    type Estimate = Vec<RobotMeasurement>;
    fn estimate(&mut self, e: &Exposure) -> Result<Vec<RobotMeasurement>, Fault> {
        let Some(frames) = &e.frames else {
            return Err(Fault::Upstream {
                tick: e.index,
                reason: "the exposure has no camera frames".into(),
            });
        };
        let predicted = self.predicted(e.timestamp_s);
        let windows = predicted.as_deref().map(|p| self.windows(p));
        let mut fixes = self.track(frames, windows.as_deref(), predicted.as_deref(), e.index)?;
        let whole = windows.is_none() || fixes.iter().any(|f| f.pos_m.is_none());
        if whole && windows.is_some() {
            fixes = self.track(frames, None, predicted.as_deref(), e.index)?;
        }
        let mut out = Vec::with_capacity(fixes.len());
        for (body, f) in fixes.iter().enumerate() {
            let Some(pos_m) = f.pos_m else {
                self.history.clear();
                let views: Vec<&str> = ["camera 1", "camera 2"]
                    .into_iter()
                    .zip(&f.blobs)
                    .filter(|(_, b)| b.is_none())
                    .map(|(n, _)| n)
                    .collect();
                return Err(Fault::LostTracking {
                    tick: e.index,
                    reason: format!(
                        "robot {} not found in {} (no blob of its colours of {} px or more)",
                        body + 1,
                        if views.is_empty() {
                            "both views' rays (they do not meet)".to_string()
                        } else {
                            views.join(" and ")
                        },
                        self.settings.min_area_px
                    ),
                });
            };
            out.push(RobotMeasurement {
                estimate: PositionEstimate {
                    body,
                    tick: e.index,
                    timestamp_s: e.timestamp_s,
                    pos_m,
                },
                occluded: f.occluded,
                searched_whole: whole,
                unmeasured_along: f.unmeasured_along,
            });
        }
        self.history.resize(out.len(), Default::default());
        for ((h, m), f) in self.history.iter_mut().zip(&out).zip(&fixes) {
            // A position whose depth is the prediction's would only echo it.
            if !f.from_prediction() {
                h.push_back((e.timestamp_s, m.estimate.pos_m));
                if h.len() > HISTORY {
                    h.pop_front();
                }
            }
        }
        Ok(out)
    }
}

/// A measurement stage of this servo: an exposure → every robot's position.
pub type MeasureRobots = dyn Estimator<Exposure, Estimate = Vec<RobotMeasurement>> + Send;

/// The twin's source of a run: exposures alone (ideal measurement) or with both cameras'
/// frames (image path).
#[derive(Debug)]
pub enum TwinSource {
    /// [`TwinExposures`].
    Ideal(TwinExposures),
    /// [`TwinStereoFrames`].
    Image(Box<TwinStereoFrames>),
}

impl Acquire for TwinSource {
    type Item = Exposure;
    fn acquire(&mut self) -> Result<Option<Exposure>, SourceError> {
        match self {
            Self::Ideal(s) => s.acquire(),
            Self::Image(s) => s.acquire(),
        }
    }
}

/// How [`run_with`] executes the pipeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Execution {
    /// One thread, one stage after the other, tick by tick (deterministic).
    LockStep,
    /// The runtime's threads `camera`, `tracker`, `control` and `coils` with the recorder on
    /// the caller's, the twin's exposures paced as given (`servo --live`; `--realtime` is
    /// [`Pacing::WallClock`]).
    Threaded(Pacing),
}

/// One stage's latency over a threaded run, µs.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageLatency {
    /// Stage (thread) name.
    pub name: &'static str,
    /// Ticks timed.
    pub count: usize,
    /// Mean, µs.
    pub mean_us: f64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Largest, µs.
    pub max_us: f64,
}

/// What a threaded run measured.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ThreadedFigures {
    /// Per stage.
    pub stages: Vec<StageLatency>,
    /// Messages each edge dropped (latest-value edges drop when a stage falls behind).
    pub drops: Vec<(&'static str, u64)>,
    /// On the wall clock: frames, missed deadlines, late frames.
    pub realtime: Option<PacingReport>,
    /// The stage table as printed.
    #[serde(skip)]
    pub table: String,
}

/// [`MultiRobotServo`] as the chain's controller: one force request per robot at its
/// observed position; a failed measurement is passed on (the guard stops the coils) and
/// resets the integrals.
#[derive(Debug)]
pub struct TwoRobotControl {
    /// The servo.
    pub servo: MultiRobotServo,
}

impl ForceControl<Vec<RobotMeasurement>> for TwoRobotControl {
    type Output = Vec<RobotTick>;
    fn step(
        &mut self,
        tick: u64,
        estimate: Result<&Vec<RobotMeasurement>, Fault>,
    ) -> (Vec<RobotTick>, Result<Vec<ForceRequest>, Fault>) {
        let est = match estimate {
            Ok(e) => e,
            Err(f) => {
                self.servo.reset();
                return (Vec::new(), Err(f));
            }
        };
        let t = est.first().map_or(0.0, |e| e.estimate.timestamp_s);
        let pos: Vec<Vector3<f64>> = est.iter().map(|e| e.estimate.pos_m).collect();
        let along: Vec<Option<Vector3<f64>>> = est.iter().map(|e| e.unmeasured_along).collect();
        match self.servo.step_across(t, &pos, &along) {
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
    /// RMS of measured minus true position (3-D) over the unoccluded ticks on the path, µm.
    pub measurement_rms_um: f64,
    /// Ticks (all, the approach included) with the robot occluded in one view.
    pub occluded_ticks: u64,
    /// RMS of measured minus true position over those ticks, µm (0 when none).
    pub occluded_measurement_rms_um: f64,
    /// Ticks whose exposure was searched whole for this robot (the first, and after a miss
    /// in its windows).
    pub whole_frame_searches: u64,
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
    /// How positions reached the servo.
    pub measurement: Measurement,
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
    /// Stage latencies and edge drops of a threaded run (`--live`).
    pub threaded: Option<ThreadedFigures>,
    /// Frame pairs written by `--record` (0 on the ideal measurement).
    pub recorded_frames: Option<usize>,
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
            "servo {} on the multicoil twin ({rig_name}): {} ticks at {} Hz ({:.1} s), {}, seed \
             {}",
            self.task.name(),
            self.ticks,
            self.rate_hz,
            self.seconds,
            match self.measurement {
                Measurement::Image => "stereo cameras and colour tracker",
                Measurement::Ideal => "ideal measurement",
            },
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
            if self.measurement == Measurement::Image {
                let _ = writeln!(
                    s,
                    "  occluded in one view in {} ticks (measurement {:.1} µm rms there); {} \
                     whole-frame searches",
                    r.occluded_ticks, r.occluded_measurement_rms_um, r.whole_frame_searches
                );
            }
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
        if let Some(n) = self.recorded_frames {
            let _ = writeln!(s, "recorded {} ticks and {n} frame pairs", self.ticks);
        }
        if let Some(t) = &self.threaded {
            let _ = writeln!(s, "\n{}", t.table);
            if let Some(r) = &t.realtime {
                let _ = writeln!(s, "{}", r.summary(self.rate_hz));
            }
        }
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

/// `servo --record DIR` on the multicoil rig: a [`Recording`] whose `ticks.csv` has the
/// `--out` columns and whose `rig.toml` opens with `# record_frame_every`, `# seed`, `# task`
/// and `# seconds` (its field model beside it for the built-in rig). On the image path every
/// N-th exposure's frames go to [`StereoPngFrames`].
pub type StereoRecording = Recording<StereoPngFrames>;

/// A recording's stereo frames: `left/frame_TTTTTT.png` and `right/frame_TTTTTT.png` (T the
/// tick; each written whole, then renamed), their truth as `truth.csv` and the cameras the
/// tracker used as `stereo.toml`: `track-stereo --cameras DIR/stereo.toml --left DIR/left
/// --right DIR/right --truth DIR/truth.csv` tracks them again.
#[derive(Debug)]
pub struct StereoPngFrames {
    dir: std::path::PathBuf,
    truth: CsvRows<std::fs::File>,
    cameras: [Camera; 2],
    radii_m: Vec<f64>,
    written: usize,
}

impl StereoPngFrames {
    /// Create `dir/left`, `dir/right`, `dir/stereo.toml` (the tracker's `cameras`, rig frame)
    /// and `dir/truth.csv`.
    pub fn create(dir: &Path, cameras: [Camera; 2], radii_m: Vec<f64>) -> Result<Self> {
        for side in ["left", "right"] {
            let d = dir.join(side);
            std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        }
        let file = crate::stereo_cmd::StereoFile::of_rig_cameras(&cameras);
        let text = format!(
            "# The cameras the servo's tracker used (magservo servo --record).\n{}",
            toml::to_string(&file)?
        );
        crate::csv_io::write_text(&dir.join("stereo.toml"), &text)?;
        let path = dir.join("truth.csv");
        let f =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            truth: CsvRows::new(&path, f, &crate::stereo_cmd::TRUTH_COLUMNS)?,
            cameras,
            radii_m,
            written: 0,
        })
    }
}

impl FrameSink for StereoPngFrames {
    type Input = Exposure;
    /// The exposure's two frames and their truth (nothing for an exposure without either).
    fn push(&mut self, e: &Exposure) -> Result<()> {
        let (Some(frames), Some(t)) = (&e.frames, &e.truth) else {
            return Ok(());
        };
        for (side, img) in ["left", "right"].iter().zip(frames.iter()) {
            let path = self
                .dir
                .join(side)
                .join(format!("frame_{:06}.png", e.index));
            let tmp = path.with_extension("png.partial");
            magservo_datasets::folder::write_png_rgb(&tmp, img)
                .with_context(|| format!("recording tick {}", e.index))?;
            std::fs::rename(&tmp, &path)
                .with_context(|| format!("renaming to {}", path.display()))?;
        }
        let robots: Vec<(Vector3<f64>, f64)> = t
            .pos_m
            .iter()
            .copied()
            .zip(self.radii_m.iter().copied())
            .collect();
        crate::stereo_cmd::push_truth(&mut self.truth, &self.cameras, self.written, &robots)?;
        self.written += 1;
        Ok(())
    }
    fn written(&self) -> usize {
        self.written
    }
}

/// `--record DIR`: refuses a DIR whose `left/` or `right/` holds files (an earlier
/// recording's frames would pair with this one's), then creates the [`StereoRecording`].
fn create_recording(
    dir: &Path,
    rig: &MulticoilRig,
    header: &str,
    every: u64,
    cameras: Option<([Camera; 2], Vec<f64>)>,
) -> Result<StereoRecording> {
    for side in ["left", "right"] {
        if std::fs::read_dir(dir.join(side)).is_ok_and(|mut it| it.next().is_some()) {
            bail!(
                "--record {}: {side}/ is not empty (an earlier recording?); record into a new \
                 directory",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let toml = format!("{header}{}", rig.to_toml_in(dir)?);
    Recording::create(
        dir,
        &toml,
        every,
        &columns(rig.n_robots(), rig.n_coils()),
        |dir| {
            cameras
                .map(|(c, r)| StereoPngFrames::create(dir, c, r))
                .transpose()
        },
    )
}

/// Columns of `--out` for `n_bodies` robots and `n_coils` coils (currents, A).
fn columns(n_bodies: usize, n_coils: usize) -> Vec<String> {
    let mut c = vec!["tick".to_string(), "t_s".to_string()];
    for j in 1..=n_bodies {
        for what in ["path", "meas", "true", "force"] {
            let unit = if what == "force" { "n" } else { "m" };
            for a in ["x", "y", "z"] {
                c.push(format!("r{j}_{what}_{a}_{unit}"));
            }
        }
    }
    c.extend(crate::record::coil_columns(n_coils, ActuatorUnit::Amps));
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
    nm: f64,
    occluded: u64,
    o2: f64,
    whole: u64,
    path_len: f64,
    last: Option<Vector3<f64>>,
    t0: Option<f64>,
    t1: f64,
}

/// Run `task` on the rig's twin for at most `seconds` (default: the whole experiment), seeded,
/// writing every tick to `out` when given; lock-step.
pub fn run(
    rig: &MulticoilRig,
    task: Experiment,
    seconds: Option<f64>,
    seed: u64,
    field: Option<&Path>,
    out: Option<&Path>,
) -> Result<MulticoilServoSummary> {
    let outputs = Outputs {
        out: out.map(Path::to_path_buf),
        ..Outputs::default()
    };
    run_with(
        rig,
        task,
        seconds,
        seed,
        field,
        &outputs,
        Execution::LockStep,
    )
}

/// What a run writes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outputs {
    /// `--out`: every tick as CSV.
    pub out: Option<std::path::PathBuf>,
    /// `--record`: a [`StereoRecording`] directory.
    pub record: Option<std::path::PathBuf>,
    /// `--record-frame-every` (0 is taken as 1): of the recording's and of the rerun log's
    /// frames.
    pub record_frame_every: u64,
    /// `--rerun`: the run as a rerun recording (feature `rerun`).
    pub rerun: Option<std::path::PathBuf>,
}

/// [`run`] writing `outputs`, executed as `execution` says.
pub fn run_with(
    rig: &MulticoilRig,
    task: Experiment,
    seconds: Option<f64>,
    seed: u64,
    field: Option<&Path>,
    outputs: &Outputs,
    execution: Execution,
) -> Result<MulticoilServoSummary> {
    let out = outputs.out.as_deref();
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
    let radii_m: Vec<f64> = rig.robots.radius_um.iter().map(|r| r * 1e-6).collect();
    let clock = Pacer::new(match execution {
        Execution::LockStep => Pacing::Free,
        Execution::Threaded(p) => p,
    });
    let pacing = clock.report();
    let mut recorded_cameras = None;
    let (source, estimator): (TwinSource, Box<MeasureRobots>) = match sv.measurement {
        Measurement::Ideal => (
            TwinSource::Ideal(TwinExposures {
                handle: handle.clone(),
                clock,
            }),
            Box::new(IdealPositions {
                noise_m: sv.measurement_noise_um * 1e-6,
                rng: magservo_datasets::beads::seeded_rng(seed ^ 0x2B07_5E50),
            }),
        ),
        Measurement::Image => {
            let cameras = rig.stereo_cameras()?;
            recorded_cameras = Some((cameras, radii_m.clone()));
            let look = Look {
                noise_dn: rig.cameras.noise_dn,
                ..Look::default()
            };
            // The twin renders a window 4 px wider than the tracker searches.
            let twin_cameras = StereoTwin::new(
                magservo_sim::stereo::batmag_cameras(),
                look,
                rig.cameras.roi_margin_px + 4.0,
            );
            let classes = rig
                .colour_ranges()?
                .iter()
                .map(|r| ColourClass::new(*r))
                .collect();
            (
                TwinSource::Image(Box::new(TwinStereoFrames {
                    handle: handle.clone(),
                    cameras: twin_cameras,
                    radii_m: radii_m.clone(),
                    rng: magservo_datasets::beads::seeded_rng(seed ^ 0x5737_E2E0),
                    clock,
                })),
                Box::new(StereoPositions::new(
                    cameras,
                    classes,
                    radii_m,
                    rig.cameras.roi_margin_px,
                )),
            )
        }
    };
    let driver = handle.clone();
    let mut rows = match out {
        Some(p) => Some((
            CsvRows::new(
                p,
                Partial::create(p)?,
                &columns(rig.n_robots(), rig.n_coils()),
            )?,
            p,
        )),
        None => None,
    };
    let mut recording = match &outputs.record {
        Some(dir) => Some(create_recording(
            dir,
            rig,
            &format!(
                "# seed = {seed}\n# task = {}\n# seconds = {duration}\n",
                task.name()
            ),
            outputs.record_frame_every.max(1),
            recorded_cameras,
        )?),
        None => None,
    };
    #[cfg(not(feature = "rerun"))]
    anyhow::ensure!(outputs.rerun.is_none(), "--rerun needs the `rerun` feature");
    #[cfg(feature = "rerun")]
    let mut rr = outputs
        .rerun
        .as_deref()
        .map(|p| crate::rerun_log::RerunLogger::create(p, outputs.record_frame_every))
        .transpose()?;
    let mut acc: [Accum; 2] = Default::default();
    let (mut peak_i, mut peak_t): (f64, f64) = (0.0, coolant_c);
    let approach = servo.approach_s();
    let mut recorded = 0u64;
    let mut sink = |e: &Exposure, rec: &TickRecord<Vec<RobotMeasurement>, Vec<RobotTick>>| {
        recorded += 1;
        let (exposed, t_max) = e
            .truth
            .as_ref()
            .map_or((&[][..], f64::NAN), |t| (&t.pos_m[..], t.hottest_coil_c));
        let cmd = rec.command();
        peak_i = cmd.values.iter().fold(peak_i, |m, v| m.max(v.abs()));
        peak_t = peak_t.max(t_max);
        let t = e.timestamp_s;
        let paths = [servo.path_at(0, t), servo.path_at(1, t)];
        for (j, a) in acc.iter_mut().enumerate() {
            let Some(p) = exposed.get(j) else { continue };
            let m = rec.track.as_ref().and_then(|m| m.get(j));
            if let Some(m) = m {
                a.whole += u64::from(m.searched_whole);
                if m.occluded {
                    a.occluded += 1;
                    a.o2 += (m.estimate.pos_m - p).norm_squared();
                }
            }
            if t >= approach - 1e-9 {
                let err = (p - paths[j]).norm();
                a.e2 += err * err;
                a.e1 += err;
                a.emax = a.emax.max(err);
                a.n += 1.0;
                if let Some(m) = m.filter(|m| !m.occluded) {
                    a.m2 += (m.estimate.pos_m - p).norm_squared();
                    a.nm += 1.0;
                }
                if let Some(l) = a.last {
                    a.path_len += (p - l).norm();
                }
                a.last = Some(*p);
                a.t0.get_or_insert(t);
                a.t1 = t;
            }
        }
        // Per robot: the path point, the measurement, the truth at the exposure and the
        // requested force, for the rerun log and the CSV rows.
        let per_robot: Vec<[Option<Vector3<f64>>; 4]> = paths
            .iter()
            .enumerate()
            .map(|(j, path_j)| {
                let meas = rec.track.as_ref().and_then(|m| m.get(j));
                [
                    Some(*path_j),
                    meas.map(|m| m.estimate.pos_m),
                    exposed.get(j).copied(),
                    rec.control.get(j).map(|r| r.force_n),
                ]
            })
            .collect();
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            let robots: Vec<crate::rerun_log::RobotLog> = per_robot
                .iter()
                .enumerate()
                .map(
                    |(j, &[path_m, measured_m, true_m, force_n])| crate::rerun_log::RobotLog {
                        radius_m: rig.robots.radius_um[j] * 1e-6,
                        path_m,
                        measured_m,
                        true_m,
                        force_n,
                    },
                )
                .collect();
            let hottest = e.truth.as_ref().map(|t| t.hottest_coil_c);
            r.log_robots(e.index, t, &robots, cmd, hottest, e.frames.as_deref())?;
        }
        if rows.is_some() || recording.is_some() {
            let mut cells: Vec<String> = vec![e.index.to_string(), t.to_string()];
            for v in per_robot.iter().flatten() {
                for a in 0..3 {
                    cells.push(v.map_or(String::new(), |v| v[a].to_string()));
                }
            }
            cells.extend(cmd.values.iter().map(|v| v.to_string()));
            cells.push(t_max.to_string());
            cells.push(rec.fault.clone().unwrap_or_default());
            if let Some((w, path)) = rows.as_mut() {
                w.push(&cells)
                    .with_context(|| format!("--out {}", path.display()))?;
            }
            if let Some(r) = recording.as_mut() {
                r.push(e.index, e, &cells)?;
            }
        }
        Ok(())
    };
    let wall = std::time::Instant::now();
    let (ending, live) = match execution {
        Execution::LockStep => {
            let (mut source, mut driver, mut estimator) = (source, driver, estimator);
            let ending = run_lockstep(
                &mut source,
                &mut driver,
                &mut *estimator,
                &mut chain,
                ticks,
                &mut sink,
            )?;
            (ending, None)
        }
        Execution::Threaded(_) => {
            // The coils' watchdog: a loaded machine can stall a thread for a tenth of a
            // second; a rig would use a few ticks.
            let watchdog = std::time::Duration::from_secs(2);
            let (ending, report) =
                run_threaded(source, driver, estimator, chain, ticks, watchdog, &mut sink)?;
            (ending, Some(report))
        }
    };
    let wall_s = wall.elapsed().as_secs_f64();
    if let Some((w, _)) = rows {
        w.into_inner()?.finish()?;
    }
    let ran = recorded;
    let recorded_frames = recording.as_ref().map(StereoRecording::frames_written);
    #[cfg(feature = "rerun")]
    if let Some(r) = rr {
        r.finish()?;
    }
    let threaded = live.map(|r| ThreadedFigures {
        stages: r
            .stages
            .iter()
            .map(|(name, st)| {
                let (count, mean_us, p50_us, p99_us, max_us) = st.summary();
                StageLatency {
                    name,
                    count,
                    mean_us,
                    p50_us,
                    p99_us,
                    max_us,
                }
            })
            .collect(),
        drops: r.drops.clone(),
        realtime: matches!(execution, Execution::Threaded(Pacing::WallClock))
            .then(|| *pacing.lock().unwrap_or_else(|e| e.into_inner())),
        table: r.table(),
    });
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
                measurement_rms_um: (a.m2 / a.nm.max(1.0)).sqrt() * 1e6,
                occluded_ticks: a.occluded,
                occluded_measurement_rms_um: (a.o2 / a.occluded.max(1) as f64).sqrt() * 1e6,
                whole_frame_searches: a.whole,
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
        measurement: sv.measurement,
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
        threaded,
        recorded_frames,
    })
}

/// Refuse the hexapole-only options of `servo` on a multicoil rig.
pub fn check_options(a: &crate::servo_cmd::ServoArgs) -> Result<()> {
    let hexapole_only = [
        ("--gain", a.gain.is_some()),
        ("--integral-time-ms", a.integral_time_ms.is_some()),
        ("--target-um", a.target_um.is_some()),
        ("--allocation", a.allocation.is_some()),
        ("--drive", a.drive.is_some()),
        ("--cut-after", a.cut_after.is_some()),
    ];
    if let Some((name, _)) = hexapole_only.iter().find(|(_, set)| *set) {
        bail!(
            "{name} is not available on a multicoil rig yet: its servo runs with \
             --measurement, --seconds, --seed, --out, --record, --record-frame-every, --rerun, \
             --live, --realtime and --json"
        );
    }
    Ok(())
}
