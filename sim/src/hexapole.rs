//! The hexapole digital twin.
//!
//! **Dynamics (001:(13)).** `γ ṗ = F_MT(p, I) + F_T` with `γ = 6πηr` (Stokes, no wall
//! correction). Each servo tick of length T is integrated in `substeps` Euler–Maruyama steps of
//! `h = T/substeps`: `p ← p + F_MT(p, I)/γ · h + √(2 D h) ξ`, `D = k_B T_K/γ`, ξ standard normal
//! from a seeded generator. The position-dependent magnetic force is re-evaluated every substep
//! with the currents held (zero-order hold) over the tick. The thermal increment over a whole
//! tick has variance 2DT, i.e. a tick-averaged thermal force of std `√(2 k_B T_K γ / T)`.
//!
//! **Delay (001:(17)).** The frame the pipeline receives at tick k was captured at tick
//! k − `delay_ticks` (exposure, read-out and transfer), so the currents applied over
//! [t_k, t_{k+1}) depend on `p[k − 2]` on the papers' rig.
//!
//! **Camera.** Measurement frame M: a point `p_m` appears at column `cx + (p_x + s_x)/a`, row
//! `cy + (p_y + s_y)/a` with the sample pixel size `a` and defocus `p_z + s_z − z_focus`, where
//! `s(t)` is the stage drift (a slow linear drift plus a small sinusoidal vibration), common
//! to the control bead and the reference bead stuck to the coverslip.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use magservo_actuation::flux_control::FluxLoopDesign;
use magservo_actuation::{CurrentForceModel, Currents, QuadraticForceModel, N_POLES};

use crate::actuator::ActuatorTwinConfig;
use crate::cell::CellSurface;
use crate::flux_rig::FluxRig;
use magservo_core::constants::BOLTZMANN_J_PER_K;
use magservo_core::frames::MeasurementFromActuation;
use magservo_core::{
    ActuatorCommand, ActuatorUnit, Capture as CaptureStamp, CoilDriver, DriverError, Frame,
    FrameSource, GroundTruth, SourceError, TruthSource,
};
use magservo_datasets::beads::{
    render, seeded_rng, BeadModel, BeadOptics, BeadScene, FastCamera, ImageRng, Sensor,
};
use nalgebra::Vector3;
use rand::Rng;
use rand_distr::StandardNormal;

use crate::SimError;

/// Seed of the camera noise of the twin's z-stack (the rig's calibration, the same for every
/// run; see [`HexapoleTwin::render_zstack`]).
pub const ZSTACK_SEED: u64 = 0x25AC_CA11_B0A7_E001;

/// Everything the twin needs, in SI units.
#[derive(Debug, Clone)]
pub struct HexapoleTwinConfig {
    /// Probe radius, m.
    pub probe_radius_m: f64,
    /// Medium viscosity, Pa·s.
    pub viscosity_pa_s: f64,
    /// Temperature, K.
    pub temperature_k: f64,
    /// Servo tick, s.
    pub dt_s: f64,
    /// Physics substeps per tick.
    pub substeps: usize,
    /// Measurement delay, ticks.
    pub delay_ticks: usize,
    /// The actuator's force model.
    pub model: CurrentForceModel,
    /// Orientation of the actuation frame.
    pub frames: MeasurementFromActuation,
    /// Initial control-bead position, m (frame M).
    pub start_pos_m: Vector3<f64>,
    /// Reference bead position, m (frame M).
    pub reference_pos_m: Vector3<f64>,
    /// z of the focal plane, m (frame M).
    pub focus_z_m: f64,
    /// Image of the workspace origin (column, row), px.
    pub origin_px: (f64, f64),
    /// Frame size (columns, rows), px.
    pub frame_size: (usize, usize),
    /// Bead image optics.
    pub optics: BeadOptics,
    /// Camera sensor.
    pub sensor: Sensor,
    /// Linear stage drift, m/s.
    pub drift_velocity_m_per_s: Vector3<f64>,
    /// Stage vibration amplitude, m (per axis).
    pub vibration_amplitude_m: Vector3<f64>,
    /// Stage vibration frequency, Hz.
    pub vibration_hz: f64,
    /// Seed of the thermal force and the image noise.
    pub seed: u64,
    /// Render camera frames (false: frames carry only index and time stamp, for the "ideal
    /// measurement" mode that reads the true position instead of tracking images).
    pub render_frames: bool,
    /// Drive the coils through the 100 kHz Hall-sensor flux loop (000 III) instead of setting
    /// their currents: coil commands are then desired Hall voltages v_d (V).
    pub flux_drive: Option<FluxDrive>,
    /// A cell surface below the probe (task `indent`, 000 IV.D); None: free medium.
    pub cell: Option<CellSurface>,
}

/// The flux-controlled actuator inside the servo tick: controller, actuator twin, and the flux
/// force model 000:(5) that turns the true Hall voltages into the force on the probe.
#[derive(Debug, Clone)]
pub struct FluxDrive {
    /// The loop's design (000:(8), (10)–(11), (17), (20)).
    pub design: FluxLoopDesign,
    /// The controller's coupling model B.
    pub b_model: nalgebra::Matrix6<f64>,
    /// The actuator twin.
    pub twin: ActuatorTwinConfig,
    /// The flux force model 000:(5) (inputs: Hall voltages).
    pub model: QuadraticForceModel,
    /// Largest accepted |v_d|, V (the Hall sensors' range).
    pub v_limit: f64,
}

/// Ground truth of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwinTruth {
    /// Tick.
    pub tick: u64,
    /// True control-bead position, m (frame M, workspace coordinates).
    pub pos_m: Vector3<f64>,
    /// Stage drift, m.
    pub drift_m: Vector3<f64>,
}

/// The magnetic force over one tick `[t_k, t_{k+1})`, frame M.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickForce {
    /// Tick k.
    pub tick: u64,
    /// Mean of the force actually applied to the probe over the tick's substeps, N.
    pub applied_m: Vector3<f64>,
    /// Flux drive: mean over the tick's flux samples of 000:(5) evaluated on the *measured*
    /// Hall voltages at the probe's position (what the rig's FPGA computes), N.
    pub hall_m: Option<Vector3<f64>>,
    /// With a cell: the surface's state over the tick.
    pub cell: Option<CellTick>,
}

/// The cell surface over one tick (ground truth for the `indent` task).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellTick {
    /// Deformation at the tick's start, m.
    pub deformation_m: f64,
    /// Elastic force on the probe (+z) at the tick's start, N: 000:(22)'s `f_E[k]`.
    pub elastic_force_n: f64,
    /// Mean over the substeps of the surface's whole force on the probe (elastic plus
    /// damping), N: the interaction force.
    pub interaction_force_n: f64,
    /// The indentation gain 000:(25) at the tick's start, m/N.
    pub indentation_gain_m_per_n: f64,
}

#[derive(Debug, Clone, Copy)]
struct Capture {
    tick: u64,
    pos_m: Vector3<f64>,
    drift_m: Vector3<f64>,
}

/// The simulated rig.
#[derive(Debug)]
pub struct HexapoleTwin {
    cfg: HexapoleTwinConfig,
    gamma: f64,
    diffusion_m2_per_s: f64,
    pos_m: Vector3<f64>,
    tick: u64,
    started: bool,
    currents_a: Currents,
    delay_line: VecDeque<Capture>,
    physics_rng: ImageRng,
    image_rng: ImageRng,
    /// The per-tick camera (the z-stack, a calibration, keeps the exact renderer).
    camera: FastCamera,
    truth: Vec<TwinTruth>,
    stopped_at_tick: Option<u64>,
    /// First tick after the stop at which every coil current was below
    /// [`COIL_OFF_THRESHOLD_A`].
    currents_off_tick: Option<u64>,
    commands_applied: u64,
    last_command_tick: Option<u64>,
    flux: Option<FluxState>,
    tick_forces: Vec<TickForce>,
    /// The bead image model (None when frames are not rendered).
    model: Option<Arc<BeadModel>>,
}

/// The running flux drive.
#[derive(Debug)]
struct FluxState {
    rig: FluxRig,
    model: QuadraticForceModel,
    v_limit: f64,
    /// Desired Hall voltages held over the tick, V.
    v_d: Currents,
    /// Amplifiers off (safe stop): the command is 0 V and the controller is bypassed.
    off: bool,
    /// Flux samples per servo tick.
    per_tick: usize,
}

impl HexapoleTwin {
    /// A twin in its initial state.
    pub fn new(cfg: HexapoleTwinConfig) -> Result<Self, SimError> {
        for (name, v) in [
            ("probe_radius_m", cfg.probe_radius_m),
            ("viscosity_pa_s", cfg.viscosity_pa_s),
            ("temperature_k", cfg.temperature_k),
            ("dt_s", cfg.dt_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::BadParameter {
                    name,
                    value: v,
                    why: "must be finite and > 0",
                });
            }
        }
        if let Some(c) = &cfg.cell {
            c.validate()?;
        }
        if cfg.substeps == 0 {
            return Err(SimError::BadParameter {
                name: "substeps",
                value: 0.0,
                why: "must be >= 1",
            });
        }
        let gamma = 6.0 * std::f64::consts::PI * cfg.viscosity_pa_s * cfg.probe_radius_m;
        let diffusion = BOLTZMANN_J_PER_K * cfg.temperature_k / gamma;
        // Separate streams so that image noise does not change the physics when the camera
        // configuration changes.
        let physics_rng = seeded_rng(cfg.seed);
        let image_rng = seeded_rng(cfg.seed ^ 0x9E37_79B9_7F4A_7C15);
        let camera = FastCamera::new(&cfg.sensor);
        let model = if cfg.render_frames {
            Some(
                BeadModel::shared(&cfg.optics).map_err(|e| SimError::Failed {
                    what: "bead image model",
                    reason: e.to_string(),
                })?,
            )
        } else {
            None
        };
        let flux = match &cfg.flux_drive {
            None => None,
            Some(fd) => {
                let per_tick = (cfg.dt_s / fd.design.zoh.dt_s).round() as usize;
                if per_tick < cfg.substeps {
                    return Err(SimError::BadParameter {
                        name: "flux rate",
                        value: 1.0 / fd.design.zoh.dt_s,
                        why: "the flux loop must run at least `substeps` samples per servo tick",
                    });
                }
                Some(FluxState {
                    rig: FluxRig::new(fd.design, &fd.b_model, fd.twin.clone())?,
                    model: fd.model.clone(),
                    v_limit: fd.v_limit,
                    v_d: Currents::zeros(),
                    off: false,
                    per_tick,
                })
            }
        };
        Ok(Self {
            pos_m: cfg.start_pos_m,
            gamma,
            diffusion_m2_per_s: diffusion,
            cfg,
            tick: 0,
            started: false,
            currents_a: Currents::zeros(),
            delay_line: VecDeque::new(),
            physics_rng,
            image_rng,
            camera,
            truth: Vec::new(),
            stopped_at_tick: None,
            currents_off_tick: None,
            commands_applied: 0,
            last_command_tick: None,
            flux,
            tick_forces: Vec::new(),
            model,
        })
    }

    /// Share the twin between a camera handle and a coil handle.
    pub fn into_handles(self) -> (TwinCamera, TwinCoils, TwinHandle) {
        let h = TwinHandle(Arc::new(Mutex::new(self)));
        (TwinCamera::new(h.clone()), TwinCoils(h.clone()), h)
    }

    /// The configuration.
    pub fn config(&self) -> &HexapoleTwinConfig {
        &self.cfg
    }
    /// Stokes drag, N·s/m.
    pub fn drag_n_s_per_m(&self) -> f64 {
        self.gamma
    }
    /// True state per tick so far.
    pub fn truth(&self) -> &[TwinTruth] {
        &self.truth
    }
    /// True state at the tick `frame` was captured (its timestamp over the tick), if simulated.
    pub fn truth_at_capture(&self, frame: &Frame) -> Option<TwinTruth> {
        self.truth_of(frame)
    }

    /// The truth at the capture tick of `input`.
    fn truth_of(&self, input: &dyn CaptureStamp) -> Option<TwinTruth> {
        let capture = input.capture_tick(self.cfg.dt_s);
        self.truth.get(usize::try_from(capture).ok()?).copied()
    }
    /// Currents now in the coils, A (in flux drive, the actuator twin's coil currents).
    pub fn currents_a(&self) -> Currents {
        match &self.flux {
            Some(f) => f.rig.twin.currents(),
            None => self.currents_a,
        }
    }

    /// True Hall voltages in flux drive, V.
    pub fn hall_voltages(&self) -> Option<Currents> {
        self.flux.as_ref().map(|f| f.rig.twin.true_voltages())
    }
    /// Tick at which the coils were last put to the safe state (zero current, or in flux
    /// drive zero volts), if they were.
    pub fn stopped_at_tick(&self) -> Option<u64> {
        self.stopped_at_tick
    }
    /// Tick from which, after the stop, every coil current was below
    /// [`COIL_OFF_THRESHOLD_A`]: the stop tick in current drive; in flux drive later, as the
    /// currents decay with the coils' L/R once the amplifiers are at 0 V. `None` while they
    /// are still above it.
    pub fn currents_off_tick(&self) -> Option<u64> {
        self.currents_off_tick
    }

    fn note_currents_off(&mut self) {
        if self.stopped_at_tick.is_some()
            && self.currents_off_tick.is_none()
            && self.currents_a().amax() < COIL_OFF_THRESHOLD_A
        {
            self.currents_off_tick = Some(self.tick);
        }
    }
    /// Number of non-zero coil commands applied so far.
    pub fn commands_applied(&self) -> u64 {
        self.commands_applied
    }
    /// The current tick (number of frames delivered minus one).
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Stage drift at time t, m.
    pub fn drift_at(&self, t_s: f64) -> Vector3<f64> {
        let w = 2.0 * std::f64::consts::PI * self.cfg.vibration_hz * t_s;
        self.cfg.drift_velocity_m_per_s * t_s + self.cfg.vibration_amplitude_m * w.sin()
    }

    /// Magnetic force on the probe at `pos_m` with the present currents (or, in flux drive,
    /// the present true Hall voltages through 000:(5)), N (frame M).
    pub fn magnetic_force_m(&self, pos_m: &Vector3<f64>) -> Vector3<f64> {
        let pos_a = self.cfg.frames.a_from_m(pos_m);
        let f_a = match &self.flux {
            Some(f) => f.model.force_a(&pos_a, &f.rig.twin.true_voltages()),
            None => self.cfg.model.force_a(&pos_a, &self.currents_a),
        };
        self.cfg.frames.m_from_a(&f_a)
    }

    /// The magnetic force of every completed tick (index = tick).
    pub fn tick_forces(&self) -> &[TickForce] {
        &self.tick_forces
    }

    /// Run the flux loop for `n` samples (no-op without flux drive); returns the sum of 000:(5)
    /// on the measured Hall voltages at the probe's position (frame A) and the sample count.
    fn advance_flux(&mut self, n: usize) -> (Vector3<f64>, usize) {
        let pos_a = self.cfg.frames.a_from_m(&self.pos_m);
        let mut sum = Vector3::zeros();
        if let Some(f) = &mut self.flux {
            for _ in 0..n {
                let vm = if f.off {
                    let vm = f.rig.twin.measure();
                    f.rig.twin.advance(&Currents::zeros());
                    vm
                } else {
                    f.rig.step(&f.v_d).0
                };
                sum += f.model.force_a(&pos_a, &vm);
            }
        }
        (sum, n)
    }

    fn advance_physics(&mut self) {
        let h = self.cfg.dt_s / self.cfg.substeps as f64;
        let sigma = (2.0 * self.diffusion_m2_per_s * h).sqrt();
        let kt = BOLTZMANN_J_PER_K * self.cfg.temperature_k;
        let per_tick = self.flux.as_ref().map_or(0, |f| f.per_tick);
        let (mut applied, mut hall, mut hall_n) = (Vector3::zeros(), Vector3::zeros(), 0usize);
        let cell_start = self.cfg.cell.map(|c| {
            let at = c.at(self.pos_m.z);
            // k_mz = −∂f_mz/∂z of the present currents, by a central difference over 10 nm.
            let dz = Vector3::new(0.0, 0.0, 5e-9);
            let kmz = -(self.magnetic_force_m(&(self.pos_m + dz)).z
                - self.magnetic_force_m(&(self.pos_m - dz)).z)
                / 1e-8;
            (
                at,
                c.indentation_gain_m_per_n(self.pos_m.z, self.gamma, kmz, self.cfg.dt_s),
            )
        });
        let mut interaction = 0.0;
        for s in 0..self.cfg.substeps {
            // Flux samples of this substep (the tick's samples spread evenly over the substeps).
            let n = (s + 1) * per_tick / self.cfg.substeps - s * per_tick / self.cfg.substeps;
            let (hall_sum, k) = self.advance_flux(n);
            hall += hall_sum;
            hall_n += k;
            let f = self.magnetic_force_m(&self.pos_m);
            applied += f;
            let xi = Vector3::new(
                self.physics_rng.sample::<f64, _>(StandardNormal),
                self.physics_rng.sample::<f64, _>(StandardNormal),
                self.physics_rng.sample::<f64, _>(StandardNormal),
            );
            let step = f * (h / self.gamma) + xi * sigma;
            match &self.cfg.cell {
                None => self.pos_m += step,
                Some(c) => {
                    // z: γ_z ż = f_mz + f_E(δ) + f_T with γ_z = γ + γ_s(δ) (module `cell`).
                    let at = c.at(self.pos_m.z);
                    let gz = self.gamma + at.damping_n_s_per_m;
                    let dz =
                        (f.z + at.elastic_force_n) * h / gz + xi.z * (2.0 * kt * h / gz).sqrt();
                    interaction += at.elastic_force_n - at.damping_n_s_per_m * dz / h;
                    self.pos_m.x += step.x;
                    self.pos_m.y += step.y;
                    self.pos_m.z += dz;
                }
            }
        }
        self.tick_forces.push(TickForce {
            tick: self.tick,
            applied_m: applied / self.cfg.substeps as f64,
            hall_m: (hall_n > 0).then(|| self.cfg.frames.m_from_a(&(hall / hall_n as f64))),
            cell: cell_start.map(|(at, a)| CellTick {
                deformation_m: at.deformation_m,
                elastic_force_n: at.elastic_force_n,
                interaction_force_n: interaction / self.cfg.substeps as f64,
                indentation_gain_m_per_n: a,
            }),
        });
        self.tick += 1;
        self.note_currents_off();
    }

    /// Column, row and defocus of a point of frame M seen through drift `drift_m`.
    pub fn project(&self, p_m: &Vector3<f64>, drift_m: &Vector3<f64>) -> (f64, f64, f64) {
        let a = self.cfg.optics.sample_pixel_m();
        let q = p_m + drift_m;
        (
            self.cfg.origin_px.0 + q.x / a,
            self.cfg.origin_px.1 + q.y / a,
            q.z - self.cfg.focus_z_m,
        )
    }

    fn render_capture(&mut self, c: Capture) -> Frame {
        let Some(model) = self.model.clone() else {
            return Frame {
                index: c.tick,
                timestamp_s: c.tick as f64 * self.cfg.dt_s,
                width: 0,
                height: 0,
                bit_depth: self.cfg.sensor.bit_depth,
                pixels: Vec::new(),
            };
        };
        let control = self.project(&c.pos_m, &c.drift_m);
        let reference = self.project(&self.cfg.reference_pos_m, &c.drift_m);
        let scene = BeadScene {
            beads: vec![control, reference],
        };
        let (w, h) = self.cfg.frame_size;
        let t = c.tick as f64 * self.cfg.dt_s;
        self.camera
            .render(&model, w, h, &scene, c.tick, t, &mut self.image_rng)
    }

    /// Advance one tick (after the first call) and deliver the frame captured `delay_ticks` ago.
    pub fn next_frame(&mut self) -> Frame {
        if self.started {
            self.advance_physics();
        }
        self.started = true;
        let t = self.tick as f64 * self.cfg.dt_s;
        let cap = Capture {
            tick: self.tick,
            pos_m: self.pos_m,
            drift_m: self.drift_at(t),
        };
        self.truth.push(TwinTruth {
            tick: self.tick,
            pos_m: self.pos_m,
            drift_m: cap.drift_m,
        });
        if self.delay_line.is_empty() {
            // Before the first frames exist the camera shows the initial state.
            for _ in 0..self.cfg.delay_ticks {
                self.delay_line.push_back(cap);
            }
        }
        self.delay_line.push_back(cap);
        let delayed = self.delay_line.pop_front().unwrap_or(cap);
        let mut frame = self.render_capture(delayed);
        // The frame is delivered now: index it by the delivery tick so downstream stages line
        // up with the tick clock; its time stamp stays the capture time.
        frame.index = self.tick;
        frame
    }

    /// A z-stack of the reference-free control bead at the image centre: one frame per defocus,
    /// `frames_per_step` frames each (as a piezo z-stack with averaging would record).
    ///
    /// The z-stack is the rig's calibration, recorded once per rig rather than per run: its
    /// camera noise comes from its own fixed stream ([`ZSTACK_SEED`]), not from the run's seed,
    /// so runs of every seed share one table (the caller may cache it by [`Self::zstack_id`])
    /// and rendering it leaves the run's image noise untouched.
    pub fn render_zstack(&self, defocus_m: &[f64], frames_per_step: usize) -> Vec<Frame> {
        let mut rng = seeded_rng(ZSTACK_SEED);
        let (w, h) = self.cfg.frame_size;
        let (x, y) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut out = Vec::new();
        let Some(model) = self.model.clone() else {
            return out;
        };
        for (i, &z) in defocus_m.iter().enumerate() {
            for _ in 0..frames_per_step {
                let scene = BeadScene {
                    beads: vec![(x, y, z)],
                };
                out.push(render(
                    &model,
                    &self.cfg.sensor,
                    w,
                    h,
                    &scene,
                    i as u64,
                    0.0,
                    &mut rng,
                ));
            }
        }
        out
    }

    /// The unit its amplifiers take: desired Hall voltages with a flux loop, currents without.
    pub fn command_unit(&self) -> ActuatorUnit {
        match &self.flux {
            Some(_) => ActuatorUnit::HallVolts,
            None => ActuatorUnit::Amps,
        }
    }

    /// What determines [`Self::render_zstack`]'s frames besides its arguments: the bead image
    /// model, the sensor and the frame size (exact `Debug` text, a cache key).
    pub fn zstack_id(&self) -> String {
        format!("{:?}", (&self.model, &self.cfg.sensor, self.cfg.frame_size))
    }

    fn apply(&mut self, cmd: &ActuatorCommand) -> Result<(), DriverError> {
        if cmd.len() != N_POLES {
            self.safe_stop();
            return Err(DriverError::CoilCount {
                expected: N_POLES,
                got: cmd.len(),
            });
        }
        let unit = self.command_unit();
        if cmd.unit != unit {
            self.safe_stop();
            return Err(DriverError::Unit {
                expected: unit,
                got: cmd.unit,
            });
        }
        let max = match &self.flux {
            Some(f) => f.v_limit,
            None => self.cfg.model.max_current_a,
        };
        // Defence in depth: re-validate; an invalid command leaves the coils at zero.
        if let Err(e) = ActuatorCommand::new(cmd.tick, cmd.values.clone(), unit, max) {
            self.safe_stop();
            return Err(e.into());
        }
        match &mut self.flux {
            Some(f) => {
                f.v_d = Currents::from_column_slice(&cmd.values);
                f.off = cmd.is_zero();
            }
            None => self.currents_a = Currents::from_column_slice(&cmd.values),
        }
        self.last_command_tick = Some(self.tick);
        if cmd.is_zero() {
            self.stopped_at_tick.get_or_insert(self.tick);
            self.note_currents_off();
        } else {
            self.commands_applied += 1;
        }
        Ok(())
    }

    fn safe_stop(&mut self) {
        self.last_command_tick = Some(self.tick);
        self.currents_a = Currents::zeros();
        if let Some(f) = &mut self.flux {
            // Amplifiers off: 0 V to the coils, not "zero flux" (which would need current
            // against the remanence); the coil currents decay with their L/R time.
            f.v_d = Currents::zeros();
            f.off = true;
        }
        self.stopped_at_tick.get_or_insert(self.tick);
        self.note_currents_off();
    }
}

/// A coil current below this counts as off, A (1 mA: 0.03% of the 3 A limit, a force four
/// orders of magnitude below a pN-level request's).
pub const COIL_OFF_THRESHOLD_A: f64 = 1e-3;

/// Shared access to a twin.
#[derive(Debug, Clone)]
pub struct TwinHandle(Arc<Mutex<HexapoleTwin>>);

impl TwinHandle {
    /// Lock the twin (a poisoned lock is still usable: the twin has no invariants a panic breaks).
    pub fn lock(&self) -> MutexGuard<'_, HexapoleTwin> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// [`HexapoleTwin::truth_at_capture`] under the lock.
    pub fn truth_at_capture(&self, frame: &Frame) -> Option<TwinTruth> {
        self.lock().truth_at_capture(frame)
    }
}

impl TruthSource for HexapoleTwin {
    /// The probe (body 0) and the drift at the input's capture time.
    fn ground_truth(&self, input: &dyn CaptureStamp) -> Option<GroundTruth> {
        self.truth_of(input).map(|t| GroundTruth {
            tick: t.tick,
            pos_m: vec![t.pos_m],
            drift_m: t.drift_m,
        })
    }
}

impl TruthSource for TwinHandle {
    fn ground_truth(&self, input: &dyn CaptureStamp) -> Option<GroundTruth> {
        self.lock().ground_truth(input)
    }
}

pub use crate::pacing::{Pacing, PacingReport};

/// The twin's camera: renders the frame captured `delay_ticks` ago each tick, paced by its
/// [`Pacing`].
#[derive(Debug, Clone)]
pub struct TwinCamera {
    /// The twin.
    pub handle: TwinHandle,
    /// Its clock.
    pub clock: crate::pacing::Pacer,
}

impl TwinCamera {
    /// The camera of the twin behind `handle`, unpaced.
    pub fn new(handle: TwinHandle) -> Self {
        Self {
            handle,
            clock: crate::pacing::Pacer::default(),
        }
    }

    /// Pace the twin by the pipeline (threaded mode), waiting at most `timeout` per tick.
    pub fn paced(self, timeout: std::time::Duration) -> Self {
        Self {
            clock: crate::pacing::Pacer::new(Pacing::Pipeline(timeout)),
            ..self
        }
    }

    /// Run the camera on the wall clock at the twin's tick ([`Pacing::WallClock`]).
    pub fn wall_clock(self) -> Self {
        Self {
            clock: crate::pacing::Pacer::new(Pacing::WallClock),
            ..self
        }
    }

    /// A handle on the wall-clock camera's counts (they keep counting while it runs).
    pub fn report(&self) -> std::sync::Arc<Mutex<PacingReport>> {
        self.clock.report()
    }
}

impl FrameSource for TwinCamera {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let handle = &self.handle;
        self.clock.wait(|| {
            let t = handle.lock();
            crate::pacing::ClockState {
                next_tick: t.tick + u64::from(t.started),
                dt_s: t.cfg.dt_s,
                caught_up: !t.started || t.last_command_tick.is_some_and(|c| c >= t.tick),
            }
        });
        Ok(Some(self.handle.lock().next_frame()))
    }
}

/// The twin's coil amplifiers.
#[derive(Debug, Clone)]
pub struct TwinCoils(pub TwinHandle);

impl CoilDriver for TwinCoils {
    fn n_coils(&self) -> usize {
        N_POLES
    }
    fn unit(&self) -> ActuatorUnit {
        self.0.lock().command_unit()
    }
    fn apply(&mut self, command: &ActuatorCommand) -> Result<(), DriverError> {
        self.0.lock().apply(command)
    }
    fn safe_stop(&mut self) {
        self.0.lock().safe_stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn config() -> HexapoleTwinConfig {
        HexapoleTwinConfig {
            probe_radius_m: 2.25e-6,
            viscosity_pa_s: 1.0e-3,
            temperature_k: 298.0,
            dt_s: 1.0 / 1600.0,
            substeps: 4,
            delay_ticks: 2,
            model: CurrentForceModel::hexapole_default(),
            frames: MeasurementFromActuation::hexapole_default(),
            start_pos_m: Vector3::zeros(),
            reference_pos_m: Vector3::new(-20e-6, 0.0, -3e-6),
            focus_z_m: 6e-6,
            origin_px: (48.0, 40.0),
            frame_size: (96, 80),
            optics: BeadOptics::default(),
            sensor: Sensor::default(),
            drift_velocity_m_per_s: Vector3::zeros(),
            vibration_amplitude_m: Vector3::zeros(),
            vibration_hz: 1.0,
            seed: 7,
            render_frames: true,
            flux_drive: None,
            cell: None,
        }
    }

    #[test]
    fn free_diffusion_has_the_einstein_variance() {
        // No current: per-tick increments have variance 2DT per axis (001:(13) with F_MT = 0).
        let mut twin = HexapoleTwin::new(config()).unwrap();
        let d = BOLTZMANN_J_PER_K * 298.0 / twin.drag_n_s_per_m();
        let mut prev = twin.pos_m;
        let (mut s2, n) = (0.0, 20_000);
        for _ in 0..n {
            twin.advance_physics();
            s2 += (twin.pos_m - prev).norm_squared();
            prev = twin.pos_m;
        }
        let var = s2 / (3.0 * n as f64);
        let expect = 2.0 * d * twin.cfg.dt_s;
        // 60k independent squared normals: relative standard error √(2/60000) = 0.6%.
        assert!((var / expect - 1.0).abs() < 0.03, "{var} vs {expect}");
    }

    #[test]
    fn the_wall_clock_camera_keeps_the_rate_and_counts_missed_deadlines() {
        // No rendering: frames cost nothing, so the camera waits for each tick's start.
        let mut c = config();
        c.render_frames = false;
        let (camera, mut coils, _h) = HexapoleTwin::new(c).unwrap().into_handles();
        let mut camera = camera.wall_clock();
        let report = camera.report();
        let dt = 1.0 / 1600.0;
        let t0 = std::time::Instant::now();
        // 40 frames with no command at all: every tick after the first misses.
        for _ in 0..40 {
            camera.next_frame().unwrap();
        }
        // 39 tick periods at least between the first frame and the last.
        assert!(t0.elapsed().as_secs_f64() >= 39.0 * dt);
        assert_eq!(report.lock().unwrap().missed_deadlines, 39);
        // Then a command for each frame as soon as it arrives: none more missed.
        for _ in 0..40 {
            let f = camera.next_frame().unwrap().unwrap();
            let cmd = ActuatorCommand::zero(f.index, N_POLES, ActuatorUnit::Amps);
            coils.apply(&cmd).unwrap();
        }
        // The first of these frames still found the last command-less tick.
        let r = *report.lock().unwrap();
        assert_eq!((r.frames, r.missed_deadlines), (80, 40));
        assert!(t0.elapsed().as_secs_f64() >= 79.0 * dt);
    }

    #[test]
    fn frames_arrive_two_ticks_late() {
        let mut c = config();
        c.sensor.noiseless = true;
        let mut twin = HexapoleTwin::new(c).unwrap();
        let frames: Vec<Frame> = (0..5).map(|_| twin.next_frame()).collect();
        // Frame delivered at tick 4 shows the state of tick 2: re-render tick 2's truth.
        let t2 = twin.truth()[2];
        let expected = twin.render_capture(Capture {
            tick: 2,
            pos_m: t2.pos_m,
            drift_m: t2.drift_m,
        });
        assert_eq!(frames[4].pixels, expected.pixels);
        assert_eq!(frames[4].index, 4);
        assert_ne!(frames[4].pixels, frames[3].pixels);
    }

    #[test]
    fn flux_drive_applies_and_reports_the_hall_force() {
        // Flux drive: a constant desired Hall pattern; after the loop settles, the force the
        // probe feels (mean over the tick) and the force 000:(5) computes from the measured Hall
        // voltages agree to the Hall noise, and both follow the pattern's force.
        use magservo_actuation::flux_control::{b_paper_000, FluxLoopDesign};
        use magservo_actuation::FluxForceModel;
        let model = FluxForceModel::paper_000().quadratic().unwrap();
        let mut cfg = config();
        cfg.dt_s = 1.0 / 1606.0;
        cfg.flux_drive = Some(FluxDrive {
            design: FluxLoopDesign::paper_000(0),
            b_model: b_paper_000(),
            twin: ActuatorTwinConfig::realistic(b_paper_000(), 2),
            model: model.clone(),
            v_limit: 10.0,
        });
        let frames = cfg.frames;
        let twin = HexapoleTwin::new(cfg).unwrap();
        let (mut cam, mut coils, h) = twin.into_handles();
        let v = [0.9, -0.1, -0.2, -0.2, -0.25, -0.2];
        for k in 0..40 {
            cam.next_frame().unwrap();
            coils
                .apply(&ActuatorCommand {
                    tick: k,
                    values: v.to_vec(),
                    unit: ActuatorUnit::HallVolts,
                })
                .unwrap();
        }
        let twin = h.lock();
        let want =
            frames.m_from_a(&model.force_a(&Vector3::zeros(), &Currents::from_column_slice(&v)));
        for f in &twin.tick_forces()[20..] {
            let hall = f.hall_m.unwrap();
            assert!((hall - f.applied_m).norm() < 0.01 * want.norm(), "{f:?}");
            // The probe moves little in 40 ticks: the force is the centre's to a few percent.
            assert!(
                (f.applied_m - want).norm() < 0.05 * want.norm(),
                "{f:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn invalid_commands_leave_the_coils_at_zero() {
        let (_cam, mut coils, h) = HexapoleTwin::new(config()).unwrap().into_handles();
        coils
            .apply(&ActuatorCommand {
                tick: 0,
                values: vec![1.0; 6],
                unit: ActuatorUnit::Amps,
            })
            .unwrap();
        assert_eq!(h.lock().currents_a()[0], 1.0);
        assert!(coils
            .apply(&ActuatorCommand {
                tick: 1,
                values: vec![f64::NAN; 6],
                unit: ActuatorUnit::Amps,
            })
            .is_err());
        assert_eq!(h.lock().currents_a(), Currents::zeros());
        assert!(coils
            .apply(&ActuatorCommand {
                tick: 1,
                values: vec![4.0; 6],
                unit: ActuatorUnit::Amps,
            })
            .is_err());
        assert_eq!(h.lock().currents_a(), Currents::zeros());
        assert!(coils
            .apply(&ActuatorCommand {
                tick: 1,
                values: vec![0.0; 5],
                unit: ActuatorUnit::Amps,
            })
            .is_err());
        // Hall volts sent to current amplifiers: refused, coils at zero.
        coils
            .apply(&ActuatorCommand {
                tick: 2,
                values: vec![1.0; 6],
                unit: ActuatorUnit::Amps,
            })
            .unwrap();
        assert!(matches!(
            coils.apply(&ActuatorCommand {
                tick: 3,
                values: vec![1.0; 6],
                unit: ActuatorUnit::HallVolts,
            }),
            Err(DriverError::Unit { .. })
        ));
        assert_eq!(h.lock().currents_a(), Currents::zeros());
    }
}
