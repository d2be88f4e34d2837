//! A second, fake rig built here in the test: 9 coils, 2 bodies, two RGB cameras, a trivial
//! controller and allocator. It runs through the same runtime (lock-step and threaded), control
//! chain, guard and recorder as the hexapole; nothing of those is copied for it.

// The fixtures' impls (outside #[test] functions) lock a test-only mutex.
#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use magservo::chain::{ControlChain, ForceControl, TickRecord};
use magservo::record::{coil_columns, FrameSink, Recording};
use magservo::runtime::{run_lockstep, run_threaded, Acquire, Ending, Estimator};
use magservo_actuation::{ActuationError, Fault, ForceAllocator};
use magservo_core::{
    ActuatorCommand, ActuatorUnit, BodyId, CameraImage, CoilDriver, DriverError, ForceRequest,
    FrameSet, Pixels, PositionEstimate, SourceError,
};
use nalgebra::{DMatrix, DVector, SMatrix, Vector3};

const N_COILS: usize = 9;
const N_BODIES: usize = 2;
/// Servo tick, s (002's 25 Hz loop).
const DT_S: f64 = 0.04;
/// Stokes drag of each sphere, N s/m.
const GAMMA: f64 = 5e-3;
/// Image scale, m per pixel, and image size, px.
const M_PER_PX: f64 = 10e-6;
const SIZE: usize = 64;
/// Coil limit, A.
const LIMIT_A: f64 = 2.5;

/// Force on body b per coil current: `F_b = M_b I`, N/A (a fixed 3x9 per body; both stacked
/// have full rank 6, checked in `the_fake_force_map_has_full_rank`).
fn force_map(b: BodyId) -> SMatrix<f64, 3, N_COILS> {
    SMatrix::from_fn(|r, k| {
        let j = (3 * b + r) as f64;
        4e-7 * (0.9 * (j + 1.0) * (k as f64 + 1.0) + 0.3 * j).sin()
    })
}

#[test]
fn the_fake_force_map_has_full_rank() {
    crate::common::init();
    let m = DMatrix::from_fn(6, N_COILS, |r, k| force_map(r / 3)[(r % 3, k)]);
    let sv = m.singular_values();
    let (max, min) = (sv.max(), sv.min());
    assert!(min > 0.05 * max, "singular values {sv}");
}

/// The fake rig's physics: two spheres moved by the coils through overdamped dynamics.
#[derive(Debug)]
struct Plant {
    pos_m: [Vector3<f64>; N_BODIES],
    currents_a: Vec<f64>,
    tick: u64,
    /// Ticks at which the cameras see nothing (to make the estimator lose the bodies).
    blind_from: Option<u64>,
    applied: Vec<ActuatorCommand>,
    safe_stops: usize,
}

impl Plant {
    fn step(&mut self) {
        let i = DVector::from_column_slice(&self.currents_a);
        for (b, p) in self.pos_m.iter_mut().enumerate() {
            let f = force_map(b) * &i;
            *p += f * DT_S / GAMMA;
        }
        self.tick += 1;
    }

    /// Camera 0 looks along y (columns x, rows -z), camera 1 along x (columns y, rows -z).
    /// Body 0 is red, body 1 green: a Gaussian spot of 1.5 px.
    fn render(&self) -> Vec<CameraImage> {
        let blind = self.blind_from.is_some_and(|t| self.tick >= t);
        (0..2)
            .map(|cam| {
                let mut px = vec![0u8; 3 * SIZE * SIZE];
                for (b, p) in self.pos_m.iter().enumerate() {
                    if blind {
                        continue;
                    }
                    let (u, v) = project(cam, p);
                    for row in 0..SIZE {
                        for col in 0..SIZE {
                            let d2 = (col as f64 - u).powi(2) + (row as f64 - v).powi(2);
                            let w = (255.0 * (-d2 / (2.0 * 1.5 * 1.5)).exp()).round() as u8;
                            let i = 3 * (row * SIZE + col) + b;
                            px[i] = px[i].max(w);
                        }
                    }
                }
                CameraImage {
                    width: SIZE,
                    height: SIZE,
                    pixels: Pixels::Rgb8(px),
                }
            })
            .collect()
    }
}

fn project(cam: usize, p: &Vector3<f64>) -> (f64, f64) {
    let c = SIZE as f64 / 2.0;
    let lateral = if cam == 0 { p.x } else { p.y };
    (c + lateral / M_PER_PX, c - p.z / M_PER_PX)
}

type Shared = Arc<Mutex<Plant>>;

fn plant(blind_from: Option<u64>) -> Shared {
    Arc::new(Mutex::new(Plant {
        pos_m: [
            Vector3::new(-50e-6, 20e-6, 0.0),
            Vector3::new(40e-6, -30e-6, 60e-6),
        ],
        currents_a: vec![0.0; N_COILS],
        tick: 0,
        blind_from,
        applied: Vec::new(),
        safe_stops: 0,
    }))
}

/// The stereo source: advances the physics one tick with the last command, then renders.
struct StereoCameras {
    plant: Shared,
    pace: Option<Duration>,
}

impl Acquire for StereoCameras {
    type Item = FrameSet;
    fn acquire(&mut self) -> Result<Option<FrameSet>, SourceError> {
        if let Some(d) = self.pace {
            std::thread::sleep(d);
        }
        let mut p = self.plant.lock().unwrap();
        let index = p.tick;
        let cameras = p.render();
        p.step();
        FrameSet::new(index, index as f64 * DT_S, cameras)
            .map(Some)
            .map_err(|e| SourceError::Failed(e.to_string()))
    }
}

/// The coil amplifiers.
struct Amplifiers(Shared, ActuatorUnit);

impl CoilDriver for Amplifiers {
    fn n_coils(&self) -> usize {
        N_COILS
    }
    fn unit(&self) -> ActuatorUnit {
        self.1
    }
    fn apply(&mut self, command: &ActuatorCommand) -> Result<(), DriverError> {
        let mut p = self.0.lock().unwrap();
        if command.unit != self.1 {
            p.currents_a = vec![0.0; N_COILS];
            return Err(DriverError::Unit {
                expected: self.1,
                got: command.unit,
            });
        }
        p.currents_a = command.values.clone();
        p.applied.push(command.clone());
        Ok(())
    }
    fn safe_stop(&mut self) {
        let mut p = self.0.lock().unwrap();
        p.currents_a = vec![0.0; N_COILS];
        p.safe_stops += 1;
    }
}

/// Colour tracking: the intensity-weighted centre of each body's channel in both views.
#[derive(Debug)]
struct ColourTracker;

impl Estimator<FrameSet> for ColourTracker {
    type Estimate = Vec<PositionEstimate>;
    fn estimate(&mut self, set: &FrameSet) -> Result<Vec<PositionEstimate>, Fault> {
        (0..N_BODIES)
            .map(|b| {
                let mut uv = [(0.0, 0.0); 2];
                for (cam, img) in set.cameras.iter().enumerate() {
                    let (mut s, mut su, mut sv) = (0.0, 0.0, 0.0);
                    for row in 0..img.height {
                        for col in 0..img.width {
                            let w = img.rgb(row, col).map_or(0.0, |c| c[b] as f64);
                            s += w;
                            su += w * col as f64;
                            sv += w * row as f64;
                        }
                    }
                    if s < 100.0 {
                        return Err(Fault::LostTracking {
                            tick: set.index,
                            reason: format!("body {b} not seen by camera {cam}"),
                        });
                    }
                    uv[cam] = (su / s, sv / s);
                }
                let c = SIZE as f64 / 2.0;
                let z = -((uv[0].1 + uv[1].1) / 2.0 - c) * M_PER_PX;
                Ok(PositionEstimate {
                    body: b,
                    tick: set.index,
                    timestamp_s: set.timestamp_s,
                    pos_m: Vector3::new((uv[0].0 - c) * M_PER_PX, (uv[1].0 - c) * M_PER_PX, z),
                })
            })
            .collect()
    }
}

/// A P law per body towards fixed targets.
#[derive(Debug)]
struct TwoBodyP {
    targets_m: [Vector3<f64>; N_BODIES],
    gain_n_per_m: f64,
}

impl ForceControl<Vec<PositionEstimate>> for TwoBodyP {
    type Output = [Vector3<f64>; N_BODIES];
    fn step(
        &mut self,
        _tick: u64,
        estimate: Result<&Vec<PositionEstimate>, Fault>,
    ) -> (Self::Output, Result<Vec<ForceRequest>, Fault>) {
        let requests = estimate.map(|est| {
            est.iter()
                .map(|e| ForceRequest {
                    body: e.body,
                    force_m: (self.targets_m[e.body] - e.pos_m) * self.gain_n_per_m,
                    pos_m: e.pos_m,
                })
                .collect()
        });
        (self.targets_m, requests)
    }
}

/// Minimum-norm currents for both bodies' forces at once: `I = Mᵀ (M Mᵀ)⁻¹ F`.
#[derive(Debug)]
struct MinNorm;

impl ForceAllocator for MinNorm {
    fn n_coils(&self) -> usize {
        N_COILS
    }
    fn unit(&self) -> ActuatorUnit {
        ActuatorUnit::Amps
    }
    fn allocate(&mut self, requests: &[ForceRequest]) -> Result<Vec<f64>, ActuationError> {
        let m = DMatrix::from_fn(3 * requests.len(), N_COILS, |r, k| {
            force_map(requests[r / 3].body)[(r % 3, k)]
        });
        let f = DVector::from_iterator(
            3 * requests.len(),
            requests.iter().flat_map(|r| r.force_m.iter().copied()),
        );
        let mmt = (&m * m.transpose())
            .try_inverse()
            .ok_or(ActuationError::Unsolved {
                what: "min-norm allocation",
                direction: [0.0; 3],
            })?;
        Ok((m.transpose() * mmt * f).as_slice().to_vec())
    }
}

fn chain() -> ControlChain<TwoBodyP, MinNorm> {
    ControlChain::new(
        TwoBodyP {
            targets_m: [Vector3::zeros(), Vector3::new(50e-6, 50e-6, -50e-6)],
            // a = k dt / gamma = 0.2 per tick: well inside the delayed loop's stability.
            gain_n_per_m: 0.2 * GAMMA / DT_S,
        },
        MinNorm,
        LIMIT_A,
    )
}

type Record = TickRecord<Vec<PositionEstimate>, [Vector3<f64>; N_BODIES]>;

/// The records' commands are 9 amperes each within the limit, and both bodies end within
/// `tol_m` of their targets.
fn check_run(records: &[Record], plant: &Shared, tol_m: f64) {
    assert!(!records.is_empty());
    let mut saturated = 0;
    for r in records {
        let c = r.command();
        assert_eq!((c.len(), c.unit), (N_COILS, ActuatorUnit::Amps));
        assert!(c.values.iter().all(|v| v.is_finite() && v.abs() <= LIMIT_A));
        if r.guard.scale < 1.0 {
            saturated += 1;
        }
    }
    // The first ticks ask for more than 2.5 A: the guard scales them into the limit.
    assert!(saturated > 0, "the guard never scaled a command");
    let p = plant.lock().unwrap();
    let targets = &records.last().unwrap().control;
    for (b, (pos, target)) in p.pos_m.iter().zip(targets).enumerate() {
        let err = (pos - target).norm();
        assert!(err < tol_m, "body {b} is {err:e} m from its target");
    }
    assert!(p.safe_stops >= 1, "the run did not end with a safe stop");
    assert_eq!(p.currents_a, vec![0.0; N_COILS]);
}

/// The fake rig's frames for a recording: only counted (a real rig writes image files).
struct CountedFrames(usize);

impl FrameSink for CountedFrames {
    type Input = FrameSet;
    fn push(&mut self, set: &FrameSet) -> anyhow::Result<()> {
        assert_eq!(set.cameras.len(), 2);
        self.0 += 1;
        Ok(())
    }
    fn written(&self) -> usize {
        self.0
    }
}

#[test]
fn nine_coil_two_body_stereo_rig_runs_lock_step() {
    crate::common::init();
    let plant = plant(None);
    let mut source = StereoCameras {
        plant: plant.clone(),
        pace: None,
    };
    let mut driver = Amplifiers(plant.clone(), ActuatorUnit::Amps);
    let mut records = Vec::new();
    // The recorder of every rig, sized from this one's coils and unit, every 10th frame set.
    let dir = tempfile::tempdir().unwrap();
    let columns: Vec<String> = ["tick".to_string()]
        .into_iter()
        .chain(coil_columns(N_COILS, ActuatorUnit::Amps))
        .collect();
    let mut recording = Recording::create(dir.path(), "# fake rig\n", 10, &columns, |_| {
        Ok(Some(CountedFrames(0)))
    })
    .unwrap();
    let ending = run_lockstep(
        &mut source,
        &mut driver,
        &mut ColourTracker,
        &mut chain(),
        150,
        &mut |set: &FrameSet, rec: &Record| {
            assert_eq!(set.cameras.len(), 2);
            let mut row = vec![rec.tick.to_string()];
            row.extend(rec.command().values.iter().map(f64::to_string));
            recording.push(rec.tick, set, &row)?;
            records.push(rec.clone());
            Ok(())
        },
    )
    .unwrap();
    assert_eq!(ending, Ending::Completed);
    assert_eq!(records.len(), 150);
    assert_eq!(recording.frames_written(), 15);
    drop(recording);
    let ticks = magservo::csv_io::read_text_table(&dir.path().join("ticks.csv")).unwrap();
    assert_eq!(ticks.headers.len(), 1 + N_COILS);
    assert_eq!(ticks.headers[N_COILS], "i9_a");
    assert_eq!(ticks.rows.len(), 150);
    let rig_toml = std::fs::read_to_string(dir.path().join("rig.toml")).unwrap();
    assert_eq!(rig_toml, "# record_frame_every = 10\n# fake rig\n");
    // The spot centroid is good to a few hundredths of a pixel (10 um): 2 um is ample and
    // far below the 50-100 um the bodies travel.
    check_run(&records, &plant, 2e-6);
    assert_eq!(plant.lock().unwrap().applied.len(), 150);
}

#[test]
fn nine_coil_two_body_stereo_rig_runs_threaded() {
    crate::common::init();
    let plant = plant(None);
    let source = StereoCameras {
        plant: plant.clone(),
        pace: Some(Duration::from_millis(2)),
    };
    let driver = Amplifiers(plant.clone(), ActuatorUnit::Amps);
    let mut records = Vec::new();
    let (ending, report) = run_threaded(
        source,
        driver,
        ColourTracker,
        chain(),
        300,
        Duration::from_secs(2),
        &mut |_: &FrameSet, rec: &Record| {
            records.push(rec.clone());
            Ok(())
        },
    )
    .unwrap();
    assert_eq!(ending, Ending::Completed);
    let names: Vec<_> = report.stages.iter().map(|(n, _)| *n).collect();
    assert_eq!(names, ["camera", "tracker", "control", "coils"]);
    // Threads may drop stale frames (latest-value edges), so the delay varies; the loop still
    // converges, to the same 2 um.
    check_run(&records, &plant, 2e-6);
}

#[test]
fn losing_both_views_stops_all_nine_coils() {
    crate::common::init();
    for threaded in [false, true] {
        let plant = plant(Some(40));
        let source = StereoCameras {
            plant: plant.clone(),
            pace: threaded.then(|| Duration::from_millis(1)),
        };
        let driver = Amplifiers(plant.clone(), ActuatorUnit::Amps);
        let mut last = None;
        let mut sink = |_: &FrameSet, rec: &Record| {
            last = Some(rec.clone());
            Ok(())
        };
        let ending = if threaded {
            run_threaded(
                source,
                driver,
                ColourTracker,
                chain(),
                10_000,
                Duration::from_secs(2),
                &mut sink,
            )
            .unwrap()
            .0
        } else {
            let (mut source, mut driver) = (source, driver);
            run_lockstep(
                &mut source,
                &mut driver,
                &mut ColourTracker,
                &mut chain(),
                10_000,
                &mut sink,
            )
            .unwrap()
        };
        let Ending::Fault(why) = ending else {
            panic!("threaded {threaded}: {ending:?}");
        };
        assert!(
            why.contains("lost tracking") && why.contains("not seen"),
            "{why}"
        );
        let last = last.unwrap();
        assert!(last.command().is_zero() && last.command().len() == N_COILS);
        let p = plant.lock().unwrap();
        assert_eq!(p.currents_a, vec![0.0; N_COILS]);
        // The camera stopped at the fault instead of running to the requested 10,000 ticks.
        assert!(
            p.tick < 1_000,
            "threaded {threaded}: camera ran to tick {}",
            p.tick
        );
    }
}

#[test]
fn a_command_in_the_wrong_unit_is_refused_and_stops_the_coils() {
    crate::common::init();
    let plant = plant(None);
    let mut source = StereoCameras {
        plant: plant.clone(),
        pace: None,
    };
    // Amplifiers that take Hall volts, fed amperes by the chain.
    let mut driver = Amplifiers(plant.clone(), ActuatorUnit::HallVolts);
    let ending = run_lockstep(
        &mut source,
        &mut driver,
        &mut ColourTracker,
        &mut chain(),
        50,
        &mut |_: &FrameSet, _: &Record| Ok(()),
    )
    .unwrap();
    let Ending::Fault(why) = ending else {
        panic!("{ending:?}");
    };
    assert!(
        why.contains("command in A sent to a driver that takes V"),
        "{why}"
    );
    assert!(plant.lock().unwrap().applied.is_empty());
    assert_eq!(plant.lock().unwrap().currents_a, vec![0.0; N_COILS]);
}
