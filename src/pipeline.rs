//! The hexapole pipeline's stages, wired for one tick. No threads or files here: the generic
//! runtime (`runtime.rs`) drives these same objects in lock-step or in threads through its
//! [`Estimator`] and [`Controller`](crate::runtime::Controller) traits.
//!
//! * Estimators (frame → [`BeadEstimate`]): [`TrackStage`], the dual-bead tracker on rendered
//!   or recorded frames, and [`IdealMeasurement`], the twin's true position plus noise, swapped
//!   in its place (no branch in the tracker, no NaN pixels: its estimate has no observations).
//! * The control chain [`ControlStage`]: reference ([`BodyReference`]: ramp, path, feed-forward) →
//!   controller (P/PI 001:(15), the interaction-force controller 000 IV.A–B on z) → allocator
//!   ([`HexapoleAllocation`]) → guard ([`CoilGuard`](magservo_actuation::CoilGuard)).

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use anyhow::Result;
use magservo_actuation::{
    optimal_allocator, valid_region_radius_m, AllocationMethod, Allocator,
    ConstantConstraintAllocator, Fault, HexapoleAllocation, StaticCurrentLimit,
};
use magservo_calibration::{zlut_from_zstack, ZLutReport};
use magservo_core::{
    ActuatorUnit, BeadObservation, Capture, ForceRequest, Frame, PositionEstimate,
};
use magservo_servo::contact::{IndentRecord, IndentStage};
use magservo_servo::reference::BodyReference;
use magservo_servo::{PositionServo, SetpointRamp};
use magservo_sim::{HexapoleTwin, TwinHandle};
use magservo_vision::drift::DriftCompensator;
use magservo_vision::tracker::DualBeadTracker;
use magservo_vision::zlut::ZLut;
use nalgebra::Vector3;

use crate::chain::{ControlChain, ForceControl};
use crate::rig::{Drive, Measurement, Rig};
use crate::runtime::Estimator;

/// What the hexapole's estimators report per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BeadEstimate {
    /// Drift-compensated control-bead position, frame M (body 0).
    pub position: PositionEstimate,
    /// Control bead (id 0) and reference bead (id 1) in image coordinates, when the position
    /// came from images; `None` from the ideal measurement, which sees no image.
    pub observations: Option<[BeadObservation; 2]>,
}

/// The hexapole's estimator, whichever is swapped in.
pub type HexEstimator = Box<dyn Estimator<Frame, Estimate = BeadEstimate> + Send>;

/// The vision stage: frame → drift-compensated position.
#[derive(Debug)]
pub struct TrackStage {
    /// The dual-bead tracker.
    pub tracker: DualBeadTracker,
}

impl Estimator<Frame> for TrackStage {
    type Estimate = BeadEstimate;

    /// Track one frame; a failure is lost tracking.
    fn estimate(&mut self, frame: &Frame) -> Result<BeadEstimate, Fault> {
        let out = self
            .tracker
            .process(frame)
            .map_err(|e| Fault::LostTracking {
                tick: frame.index,
                reason: e.to_string(),
            })?;
        Ok(BeadEstimate {
            position: out.position,
            observations: Some(out.observations),
        })
    }
}

/// The "ideal measurement plus noise" estimator for long twin runs: the position the tracker
/// would report is the twin's true position at the frame's capture tick (so the measurement
/// delay stays) plus white Gaussian noise of `noise_m` per axis. It replaces the tracker: no
/// rendering, bead finding, registration, z look-up table or drift compensation (stage drift is
/// taken as perfectly removed), so it says nothing about the tracker; use it for the servo's
/// behaviour.
#[derive(Debug)]
pub struct IdealMeasurement {
    /// The twin.
    pub handle: TwinHandle,
    /// Noise std per axis, m (000 IV.C: 0.7, 0.7, 2.3 nm at 60x).
    pub noise_m: Vector3<f64>,
    /// Servo tick, s.
    pub dt_s: f64,
    /// Noise generator.
    pub rng: magservo_datasets::beads::ImageRng,
}

impl IdealMeasurement {
    /// The rig's ideal measurement (`twin.ideal_noise_nm`) of the twin behind `handle`; the
    /// noise stream is derived from the run's seed.
    pub fn for_rig(rig: &Rig, handle: &TwinHandle, seed: u64) -> Self {
        Self {
            handle: handle.clone(),
            noise_m: Vector3::from_column_slice(&rig.twin.ideal_noise_nm) * 1e-9,
            dt_s: rig.dt_s(),
            rng: magservo_datasets::beads::seeded_rng(seed ^ 0x1DEA_1000),
        }
    }
}

impl Estimator<Frame> for IdealMeasurement {
    type Estimate = BeadEstimate;

    /// The true position at the frame's capture tick plus noise; no truth there is lost
    /// tracking.
    fn estimate(&mut self, frame: &Frame) -> Result<BeadEstimate, Fault> {
        use rand::Rng;
        let Some(t) = self.handle.truth_at_capture(frame) else {
            let capture = frame.capture_tick(self.dt_s);
            return Err(Fault::LostTracking {
                tick: frame.index,
                reason: format!("no twin truth for capture tick {capture}"),
            });
        };
        let noise = Vector3::from_fn(|k, _| {
            self.noise_m[k] * self.rng.sample::<f64, _>(rand_distr::StandardNormal)
        });
        Ok(BeadEstimate {
            position: PositionEstimate {
                body: 0,
                tick: frame.index,
                timestamp_s: frame.timestamp_s,
                pos_m: t.pos_m + noise,
            },
            observations: None,
        })
    }
}

/// The estimator of a twin run by the rig's `twin.measurement`: the tracker on the rendered
/// frames (`image`; `tracker` from [`build_stages`]), or the ideal measurement of the twin
/// behind `handle` in its place (`ideal`).
pub fn twin_estimator(
    rig: &Rig,
    tracker: Option<TrackStage>,
    handle: &TwinHandle,
    seed: u64,
) -> Result<HexEstimator> {
    Ok(match (rig.twin.measurement, tracker) {
        (Measurement::Ideal, _) => Box::new(IdealMeasurement::for_rig(rig, handle, seed)),
        (Measurement::Image, Some(t)) => Box::new(t),
        (Measurement::Image, None) => {
            anyhow::bail!("image measurement without a tracker: the twin renders no frames")
        }
    })
}

/// The allocator the servo uses: currents (001:(1)) in current drive, desired Hall voltages
/// (000:(5)-(6)) in flux drive.
pub fn drive_allocator(rig: &Rig) -> Result<Box<dyn Allocator + Send>> {
    match rig.actuator.drive {
        Drive::Current => current_allocator(rig, rig.allocation.method),
        Drive::Flux => voltage_allocator(rig, rig.allocation.method),
    }
}

/// Voltage allocation 000:(6) of `method` on the rig's flux model 000:(5): desired Hall voltages.
pub fn voltage_allocator(rig: &Rig, method: AllocationMethod) -> Result<Box<dyn Allocator + Send>> {
    if method == AllocationMethod::Constant {
        anyhow::bail!(
            "voltage allocation 000:(6) needs an optimal method (exact, taylor, ls or ls-newton); \
             constant constraints 001:(2)-(5) exist only for coil currents (actuator.drive = current, --model current)"
        );
    }
    Ok(optimal_allocator(
        &rig.flux_force_model().quadratic()?,
        method,
        &rig.table_config(),
    )?)
}

/// The current allocator of `method` for the rig's current model (001:(1)).
pub fn current_allocator(rig: &Rig, method: AllocationMethod) -> Result<Box<dyn Allocator + Send>> {
    let model = rig.force_model()?;
    Ok(match method {
        AllocationMethod::Constant => {
            let c = rig.actuator.constraints;
            Box::new(ConstantConstraintAllocator::new(
                model,
                Vector3::new(c[0], c[1], c[2]),
            )?)
        }
        m => optimal_allocator(&model.quadratic(), m, &rig.table_config())?,
    })
}

/// The hexapole's control chain (see [`HexapoleController`]).
pub type ControlStage = ControlChain<HexapoleController, HexapoleAllocation>;

/// Everything that happened in one hexapole tick.
pub type TickRecord = crate::chain::TickRecord<BeadEstimate, ControlOutput>;

/// The hexapole's reference and controller: the [`BodyReference`] of the probe (body 0: its
/// set-point ramp, path and feed-forward) → the position servo 001:(15) plus the feed-forward
/// force; in task `indent` the interaction-force controller replaces the z force. The chain
/// allocates it with the rig's method (001 III, in frame A) and guards it.
#[derive(Debug)]
pub struct HexapoleController {
    /// The probe's reference.
    pub reference: BodyReference,
    /// Position servo.
    pub servo: PositionServo,
    /// Task `indent`: the interaction-force controller replaces the z force.
    pub indent: Option<IndentStage>,
}

/// What the hexapole's controller decided in one tick.
#[derive(Debug, Clone)]
pub struct ControlOutput {
    /// Desired force, N (frame M); `None` when no position was available.
    pub force_m: Option<Vector3<f64>>,
    /// The set-point of this tick, m (frame M).
    pub setpoint_m: Vector3<f64>,
    /// Task `indent`: the interaction-force controller's tick.
    pub indent: Option<IndentRecord>,
}

impl ForceControl<BeadEstimate> for HexapoleController {
    type Output = ControlOutput;

    fn step(
        &mut self,
        tick: u64,
        estimate: Result<&BeadEstimate, Fault>,
    ) -> (ControlOutput, Result<Vec<ForceRequest>, Fault>) {
        let mut force_m = None;
        if let Some(ind) = &mut self.indent {
            ind.last = None;
        }
        let reference = self.reference.step(tick);
        let setpoint_m = reference.setpoint_m;
        let request = estimate.and_then(|e| {
            let p = &e.position;
            let mut req = self.servo.step(p, &setpoint_m);
            req.force_m += reference.feedforward_n;
            if let Some(ind) = &mut self.indent {
                req.force_m.z = ind
                    .force_z(tick, p.pos_m.z)
                    .map_err(|reason| Fault::Controller { tick, reason })?;
            }
            force_m = Some(req.force_m);
            Ok(vec![req])
        });
        let out = ControlOutput {
            force_m,
            setpoint_m,
            indent: self.indent.as_ref().and_then(|i| i.last),
        };
        (out, request)
    }
}

/// The z look-up table calibrated from the z-stack that the twin renders (as a piezo z-stack of
/// a bead would be recorded on the real rig). The stack is the rig's calibration, the same for
/// every run (`HexapoleTwin::render_zstack`), so the table is built once per process for each
/// twin image model, sensor, frame size and table setting, and copied to later runs; the
/// binary also keeps it in its disk cache ([`crate::table_cache`]).
fn twin_zlut(rig: &Rig, twin: &HexapoleTwin) -> Result<(ZLut, ZLutReport)> {
    type Cache = Mutex<HashMap<String, (ZLut, ZLutReport)>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let z = rig.lut_z_m();
    let t = &rig.tracker;
    let per_step = t.lut_frames_per_step;
    let centre = (
        rig.camera.width_px as f64 / 2.0,
        rig.camera.height_px as f64 / 2.0,
    );
    let key = format!(
        "{}|{z:?}|{per_step}|{centre:?}|{}|{:?}",
        twin.zstack_id(),
        t.lut_bins,
        t.lut_bin_px
    );
    // Locked while building: runs started at once in several threads build the table once.
    let mut cache = CACHE
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    if let Some(hit) = cache.get(&key) {
        return Ok(hit.clone());
    }
    // Then the binary's disk cache (none in library use), checked before use.
    let disk = crate::table_cache::installed();
    let disk_key = crate::table_cache::zlut_key(&key);
    let stored = disk.and_then(|d| {
        let bytes = d.load(&disk_key)?;
        crate::table_cache::decode_zlut(&bytes, &key)
            .inspect_err(|why| d.say_rejected(&disk_key, why))
            .ok()
    });
    let built = match stored {
        Some(b) => b,
        None => {
            if let Some(d) = disk {
                d.say_building("twin's z look-up table from a rendered z-stack, about 10 s");
            }
            let stack = twin.render_zstack(&z, per_step);
            let b = zlut_from_zstack(&stack, &z, per_step, centre, t.lut_bins, t.lut_bin_px)?;
            if let Some(d) = disk {
                let bytes = crate::table_cache::encode_zlut(&key, &b.0, &b.1);
                d.save(&disk_key, &bytes, "z look-up table");
            }
            b
        }
    };
    cache.insert(key, built.clone());
    Ok(built)
}

/// The dual-bead tracker with the twin's z look-up table ([`twin_zlut`]).
fn calibrated_tracker(rig: &Rig, twin: &mut HexapoleTwin) -> Result<(DualBeadTracker, ZLutReport)> {
    let (lut, report) = twin_zlut(rig, twin)?;
    Ok((tracker_with(rig, lut), report))
}

/// The rig's dual-bead tracker on `lut`, first looking for the control and the reference bead
/// where the rig puts them at the start ([`Rig::bead_px`]).
pub fn tracker_with(rig: &Rig, lut: ZLut) -> DualBeadTracker {
    tracker_at(
        rig,
        lut,
        rig.bead_px(&rig.start_m()),
        rig.bead_px(&rig.reference_m()),
    )
}

/// The rig's dual-bead tracker on `lut`, first looking at `control_px` and `reference_px`
/// (column, row).
pub fn tracker_at(
    rig: &Rig,
    lut: ZLut,
    control_px: (f64, f64),
    reference_px: (f64, f64),
) -> DualBeadTracker {
    let compensator = DriftCompensator {
        sample_pixel_m: rig.optics().sample_pixel_m(),
        reference_pos_m: rig.reference_m(),
    };
    DualBeadTracker::new(
        lut,
        rig.tracker_config(),
        compensator,
        control_px,
        reference_px,
    )
}

/// The twin's z look-up table for `rig` (rendered by `twin_zlut` once per process and kept in
/// the binary's disk cache) and its calibration report.
pub fn twin_lut(rig: &Rig, seed: u64) -> Result<(ZLut, ZLutReport)> {
    let mut cfg = rig.twin_config(seed)?;
    cfg.render_frames = true;
    twin_zlut(rig, &HexapoleTwin::new(cfg)?)
}

/// The rig's allocation (method, frames, unit, flux drive's static-current saturation).
pub fn hexapole_allocation(rig: &Rig) -> Result<HexapoleAllocation> {
    Ok(HexapoleAllocation {
        allocator: drive_allocator(rig)?,
        frames: rig.frames()?,
        unit: rig.command_unit(),
        static_limit: match rig.actuator.drive {
            Drive::Current => None,
            Drive::Flux => Some(StaticCurrentLimit {
                amps_per_volt: rig.static_amps_per_volt()?,
                max_current_a: rig.actuator.max_current_a,
            }),
        },
        region_radius_m: valid_region_radius_m(rig.actuator.pole_distance_um * 1e-6),
    })
}

/// Build the stages for a rig. When the twin renders frames, the tracker's z look-up table is
/// calibrated from a twin z-stack; in ideal-measurement mode there is neither (see
/// [`twin_estimator`]).
pub fn build_stages(
    rig: &Rig,
    twin: &mut HexapoleTwin,
) -> Result<(Option<TrackStage>, ControlStage, Option<ZLutReport>)> {
    let (tracker, report) = if twin.config().render_frames {
        let (t, r) = calibrated_tracker(rig, twin)?;
        (Some(TrackStage { tracker: t }), Some(r))
    } else {
        (None, None)
    };
    Ok((tracker, control_stage(rig)?, report))
}

/// The rig's control chain: the position servo from the rig's start position towards its
/// target, the rig's allocation and a guard at the rig's limit (A, or V in flux drive).
pub fn control_stage(rig: &Rig) -> Result<ControlStage> {
    let limit = match rig.command_unit() {
        ActuatorUnit::Amps => rig.actuator.max_current_a,
        ActuatorUnit::HallVolts => rig.actuator.hall_limit_v,
    };
    let ramp = SetpointRamp::new(
        rig.start_m(),
        rig.servo.max_speed_um_per_s * 1e-6,
        rig.dt_s(),
    );
    let controller = HexapoleController {
        reference: BodyReference::hold(rig.target_m(), ramp),
        servo: rig.position_servo()?,
        indent: None,
    };
    Ok(ControlChain::new(
        controller,
        hexapole_allocation(rig)?,
        limit,
    ))
}
