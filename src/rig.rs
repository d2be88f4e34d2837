//! Rig files: typed, validated TOML (`rigs/hexapole.toml` ships the papers' values).
//!
//! Every key is optional; a missing key takes the default documented beside it, which comes
//! from the papers (000, 001) unless it says otherwise. Unknown keys are errors. Lengths that
//! users think of in micrometres say so in the key (`radius_um`); everything is SI inside.

use std::path::Path;

use crate::rig_check::{check, count, pos, range, ranges};
use anyhow::{bail, Context, Result};
use magservo_actuation::current_model::ProbeMagnetics;
use magservo_actuation::flux_control::{
    b_paper_000, pole_from_bandwidth, FluxLoopDesign, SecondOrderPlant, ZohModel,
};
use magservo_actuation::{AllocationMethod, CurrentForceModel, FluxForceModel, TableConfig};
use magservo_core::frames::MeasurementFromActuation;
use magservo_datasets::beads::{BeadOptics, Sensor};
use magservo_sim::actuator::ActuatorTwinConfig;
use magservo_sim::hexapole::FluxDrive;
use magservo_sim::HexapoleTwinConfig;
use magservo_vision::tracker::TrackerConfig;
use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};

/// Which rig a rig file describes: its top-level key `rig` (optional; a file without it is a
/// hexapole file, as every file before the key was). Each kind has its own typed sections.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RigKind {
    /// The hexapole of papers 000 and 001 ([`Rig`]).
    #[default]
    Hexapole,
    /// The 9-coil rig of paper 002 ([`crate::multicoil_rig::MulticoilRig`]).
    Multicoil,
}

impl RigKind {
    /// Every kind, for messages that list them.
    pub const ALL: [RigKind; 2] = [RigKind::Hexapole, RigKind::Multicoil];

    /// The key's value.
    pub fn name(self) -> &'static str {
        match self {
            RigKind::Hexapole => "hexapole",
            RigKind::Multicoil => "multicoil",
        }
    }
}

/// A loaded rig file of any kind.
#[derive(Debug, Clone)]
pub enum RigFile {
    /// `rig = "hexapole"` (or no `rig` key).
    Hexapole(Box<Rig>),
    /// `rig = "multicoil"`.
    Multicoil(Box<crate::multicoil_rig::MulticoilRig>),
}

impl RigFile {
    /// Read `path`, dispatch on its `rig` key and parse and validate the kind's sections;
    /// errors name the file and the key (an unknown kind names the kinds there are).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading rig file {}", path.display()))?;
        Self::parse(&text, path)
    }

    /// Parse and validate the text of rig file `path` (named in errors; a multicoil rig's
    /// relative paths resolve against its folder).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        #[derive(Deserialize)]
        struct Tag {
            #[serde(default)]
            rig: Option<toml::Value>,
        }
        let ctx = || format!("rig file {}", path.display());
        let tag: Tag = toml::from_str(text).with_context(ctx)?;
        let kind = match tag.rig {
            None => RigKind::Hexapole,
            Some(v) => RigKind::deserialize(v.clone()).map_err(|_| {
                let known: Vec<String> = RigKind::ALL
                    .iter()
                    .map(|k| format!("{:?}", k.name()))
                    .collect();
                anyhow::anyhow!(
                    "{}: rig = {v} is not a rig kind (known: {})",
                    ctx(),
                    known.join(", ")
                )
            })?,
        };
        match kind {
            RigKind::Hexapole => {
                let rig: Rig = toml::from_str(text).with_context(ctx)?;
                rig.validate().with_context(ctx)?;
                Ok(RigFile::Hexapole(Box::new(rig)))
            }
            RigKind::Multicoil => {
                let mut rig: crate::multicoil_rig::MulticoilRig =
                    toml::from_str(text).with_context(ctx)?;
                rig.validate().with_context(ctx)?;
                rig.dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
                rig.built_in = false;
                Ok(RigFile::Multicoil(Box::new(rig)))
            }
        }
    }

    /// The kind.
    pub fn kind(&self) -> RigKind {
        match self {
            RigFile::Hexapole(_) => RigKind::Hexapole,
            RigFile::Multicoil(_) => RigKind::Multicoil,
        }
    }
}

/// The rig a command runs on: the file at `path` (any kind's loader, [`RigFile::load`]) or
/// the built-in hexapole rig (identical to `rigs/hexapole.toml`). Every hexapole command loads
/// its rig here; a file of another kind is an error naming it.
pub fn load_hexapole(path: Option<&Path>) -> Result<Rig> {
    let Some(path) = path else {
        return Ok(Rig::default());
    };
    match RigFile::load(path)? {
        RigFile::Hexapole(rig) => Ok(*rig),
        other => bail!(
            "rig file {} is a {} rig; this command runs on a hexapole rig",
            path.display(),
            other.kind().name()
        ),
    }
}

/// The multi-coil rig at `path`, or the built-in one (identical to `rigs/batmag.toml`); a file
/// of another kind is an error naming it.
pub fn load_multicoil(path: Option<&Path>) -> Result<crate::multicoil_rig::MulticoilRig> {
    let Some(path) = path else {
        return Ok(crate::multicoil_rig::MulticoilRig::default());
    };
    match RigFile::load(path)? {
        RigFile::Multicoil(rig) => Ok(*rig),
        other => bail!(
            "rig file {} is a {} rig; this command runs on a multicoil rig",
            path.display(),
            other.kind().name()
        ),
    }
}

/// The hexapole rig file (`rig = "hexapole"`): its sections.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Rig {
    /// The rig kind, `"hexapole"`.
    pub rig: RigKind,
    /// The magnetic probe (control bead).
    pub probe: Probe,
    /// The liquid.
    pub medium: Medium,
    /// The hexapole actuator.
    pub actuator: Actuator,
    /// The servo clock and its delay.
    #[serde(rename = "loop")]
    pub loop_: Loop,
    /// The position servo.
    pub servo: Servo,
    /// Camera and optics.
    pub camera: Camera,
    /// Tracker and z look-up table.
    pub tracker: Tracker,
    /// Digital-twin-only settings.
    pub twin: Twin,
    /// Current/voltage allocation.
    pub allocation: Allocation,
    /// The 100 kHz Hall-sensor flux loop (000 III).
    pub flux: Flux,
    /// The actuator twin behind the flux loop.
    pub flux_twin: FluxTwin,
    /// The cell surface of the twin (task `indent`).
    pub cell: Cell,
}

/// `[cell]`: the twin's cell surface under the probe for `servo --task indent` (000 IV.D);
/// the model is `magservo_sim::cell` (Hertz elastic force, Kelvin–Voigt damping).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Cell {
    /// Young's modulus, Pa. Default 500 (a soft adherent cell).
    pub youngs_modulus_pa: f64,
    /// Poisson's ratio. Default 0.5 (incompressible).
    pub poisson_ratio: f64,
    /// Kelvin–Voigt retardation time η_c/E, ms. Default 1.
    pub retardation_time_ms: f64,
    /// Gap from the probe's start position down (−z) to first contact, µm. Default 0.2.
    pub gap_um: f64,
}

impl Default for Cell {
    fn default() -> Self {
        Self {
            youngs_modulus_pa: 500.0,
            poisson_ratio: 0.5,
            retardation_time_ms: 1.0,
            gap_um: 0.2,
        }
    }
}

/// `[allocation]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Allocation {
    /// `constant`, `exact`, `taylor`, `ls` or `ls-newton`. Default `ls-newton`: the
    /// least-squares model 001:(12) refined to 001:(7)'s minimum norm by KKT Newton.
    pub method: AllocationMethod,
    /// Direction grid step of the Taylor/LS tables, degrees. Default 10.
    pub direction_step_deg: f64,
    /// Half-width of the cube the LS model is fitted over, µm. Default 45 (001 III.C).
    pub ls_half_range_um: f64,
    /// Fit positions per axis of that cube. Default 5.
    pub ls_points_per_axis: usize,
    /// Finite-difference step of the Taylor model, µm. Default 5.
    pub taylor_step_um: f64,
}
impl Default for Allocation {
    fn default() -> Self {
        let t = TableConfig::default();
        Self {
            method: AllocationMethod::LsNewton,
            direction_step_deg: t.direction_step_deg,
            ls_half_range_um: t.ls_half_range_m * 1e6,
            ls_points_per_axis: t.ls_points_per_axis,
            taylor_step_um: t.taylor_step_m * 1e6,
        }
    }
}

/// `[flux]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Flux {
    /// Flux-loop rate, Hz. Default 100000 (000 III.A).
    pub rate_hz: f64,
    /// Bandwidth of the reference error pole λ_c, Hz. Default 3200 (000 III.C: λ_c = 0.8179).
    pub lambda_c_hz: f64,
    /// Bandwidth of the estimator poles λ_e, Hz. Default 16000 (000 III.C: λ_e = 0.3659).
    pub lambda_e_hz: f64,
    /// Preview steps d of the prefilter 000:(20). Default 0 (000 III.C).
    pub preview: usize,
    /// ω² of 000:(7), s⁻². Default 1.4848e7.
    pub omega_sq_per_s2: f64,
    /// Damping c of 000:(7), s⁻¹. Default 8187.7.
    pub damping_per_s: f64,
    /// Coupling matrix B of 000:(7), 6 rows of 6; empty: 000:(7)'s.
    pub coupling: Vec<Vec<f64>>,
    /// Diagonal of the normalised Hall gains D̄_H. Default 000 IV.C's.
    pub d_bar_h: [f64; 6],
    /// Force gain g_H, pN/V². Default 4.741 (000 IV.C, 2.25 µm probe).
    pub g_h_pn_per_v2: f64,
}
impl Default for Flux {
    fn default() -> Self {
        let p = SecondOrderPlant::PAPER_000;
        let f = FluxForceModel::paper_000();
        Self {
            rate_hz: 100_000.0,
            lambda_c_hz: 3200.0,
            lambda_e_hz: 16000.0,
            preview: 0,
            omega_sq_per_s2: p.omega_sq_per_s2,
            damping_per_s: p.damping_per_s,
            coupling: Vec::new(),
            d_bar_h: f.d_bar_h,
            g_h_pn_per_v2: f.g_h_n_per_v2 * 1e12,
        }
    }
}

/// `[flux_twin]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FluxTwin {
    /// Amplifier gain k_A, A per V of command. Default 0.04 (assumed; see `magservo_sim::actuator`).
    pub amplifier_gain_a_per_v: f64,
    /// Error of the twin's true B against the controller's, ± percent per entry (deterministic
    /// pattern). Default 0.5.
    pub coupling_error_percent: f64,
    /// Remanent offsets of the six sensor signals, mV. Default a 15–30 mV pattern (assumed).
    pub remanence_mv: [f64; 6],
    /// Prandtl–Ishlinskii play thresholds on each pole's flux signal, mV.
    pub hysteresis_thresholds_mv: Vec<f64>,
    /// Play weights (their sum is the loop's share of the flux). Default 0.008, 0.007, 0.005.
    pub hysteresis_weights: Vec<f64>,
    /// Hall-sensor noise, mV rms per sample. Default 1.
    pub hall_noise_mv: f64,
    /// Surface-to-tip Hall-sensor ratio. Default 0.47 (000 II.C).
    pub sensor_to_tip: f64,
}
impl Default for FluxTwin {
    fn default() -> Self {
        let r = ActuatorTwinConfig::realistic(Matrix6::identity(), 0);
        Self {
            amplifier_gain_a_per_v: r.amplifier_gain_a_per_v,
            coupling_error_percent: 0.5,
            remanence_mv: std::array::from_fn(|i| r.remanence_v[i] * 1e3),
            hysteresis_thresholds_mv: r.hysteresis_thresholds_v.iter().map(|v| v * 1e3).collect(),
            hysteresis_weights: r.hysteresis_weights.clone(),
            hall_noise_mv: r.hall_noise_v * 1e3,
            sensor_to_tip: r.sensor_to_tip,
        }
    }
}

/// `[probe]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Probe {
    /// Radius, µm. Default 2.25 (000 IV.C).
    pub radius_um: f64,
    /// Effective volume susceptibility (SI). Default 1.0 (assumed; superparamagnetic beads of
    /// this size have χ ≈ 1–1.6; only the force scale depends on it).
    pub susceptibility: f64,
}
impl Default for Probe {
    fn default() -> Self {
        Self {
            radius_um: 2.25,
            susceptibility: 1.0,
        }
    }
}

/// `[medium]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Medium {
    /// Dynamic viscosity, Pa·s. Default 0.89e-3 (water at 298 K).
    pub viscosity_pa_s: f64,
    /// Temperature, K. Default 298.
    pub temperature_k: f64,
}
impl Default for Medium {
    fn default() -> Self {
        Self {
            viscosity_pa_s: 0.89e-3,
            temperature_k: 298.0,
        }
    }
}

/// `[actuator]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Actuator {
    /// Centre-to-tip distance ℓ, µm. Default 500 (001 II.A).
    pub pole_distance_um: f64,
    /// Per-coil current limit, A. Default 3 (001 II.A).
    pub max_current_a: f64,
    /// Centre field for 1 A in one coil, T. Default 0.01 (001 II.A: "about 100 Gauss").
    pub centre_field_per_amp_t: f64,
    /// Flux distribution matrix K_I, 6 rows of 6; empty: the common-yoke `I − 11ᵀ/6`.
    pub k_i: Vec<Vec<f64>>,
    /// Constant constraints c = pair sums of the normalised currents (001:(2)–(5)).
    /// Default [0.1, 0.1, -0.1] (assumed; 001 gives no values; unequal so J is invertible,
    /// c_z < 0 as in 001 IV.B, small to keep the bias current low for pN forces).
    pub constraints: [f64; 3],
    /// Rotation mapping actuation-frame to measurement-frame coordinates, 3 rows of 3;
    /// empty: the default of `magservo_core::frames`.
    pub m_from_a: Vec<Vec<f64>>,
    /// `current`: the servo sets coil currents through the current model 001:(1) (001's rig);
    /// `flux`: it sets desired Hall voltages through voltage allocation 000:(6) and the 100 kHz
    /// flux loop drives the coils (000's rig). Default `current`.
    pub drive: Drive,
    /// Largest desired Hall voltage accepted in flux drive, V. Default 10 (sensor range, assumed).
    pub hall_limit_v: f64,
}

/// How the servo drives the coils.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Drive {
    /// Coil currents (001).
    Current,
    /// Desired Hall voltages through the flux loop (000).
    Flux,
}
impl Default for Actuator {
    fn default() -> Self {
        Self {
            pole_distance_um: 500.0,
            max_current_a: 3.0,
            centre_field_per_amp_t: 0.01,
            k_i: Vec::new(),
            constraints: [0.1, 0.1, -0.1],
            m_from_a: Vec::new(),
            drive: Drive::Current,
            hall_limit_v: 10.0,
        }
    }
}

/// `[loop]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Loop {
    /// Servo rate, Hz. Default 1606 (001 II.C, dual-bead 512x512).
    pub rate_hz: f64,
    /// Measurement delay, ticks. Default 2 (001:(17)).
    pub delay_ticks: usize,
}
impl Default for Loop {
    fn default() -> Self {
        Self {
            rate_hz: 1606.0,
            delay_ticks: 2,
        }
    }
}

/// `[servo]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Servo {
    /// Proportional gain as a fraction of the Jury bound 001:(18). Default 0.5
    /// (001 IV.B: "half of the stability limit"). Ignored when `gain_pn_per_um` is set.
    pub gain_fraction_of_bound: f64,
    /// Proportional gain, pN/µm; overrides the fraction.
    pub gain_pn_per_um: Option<f64>,
    /// Integral time T_i of the PI law (K_i = K_p/T_i), ms; unset: the P law of 001:(15).
    pub integral_time_ms: Option<f64>,
    /// Anti-windup limit of the integral force per axis, pN. Default 20.
    pub integral_limit_pn: f64,
    /// Target, µm (frame M). Default the workspace centre.
    pub target_um: [f64; 3],
    /// Ticks discarded from the statistics, after the set-point reached the target, while the
    /// loop settles. Default 320 (0.2 s).
    pub settle_ticks: usize,
    /// Set-point speed towards a distant target, µm/s. Default 5 (001 IV.B: "steered at
    /// 5 µm/s").
    pub max_speed_um_per_s: f64,
}
impl Default for Servo {
    fn default() -> Self {
        Self {
            gain_fraction_of_bound: 0.5,
            gain_pn_per_um: None,
            integral_time_ms: None,
            integral_limit_pn: 20.0,
            target_um: [0.0; 3],
            settle_ticks: 320,
            max_speed_um_per_s: 5.0,
        }
    }
}

/// `[camera]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Camera {
    /// Frame width, px. Default 512 (001 II.C).
    pub width_px: usize,
    /// Frame height, px. Default 512.
    pub height_px: usize,
    /// Camera pixel pitch, µm. Default 8 (001 II.B).
    pub pixel_pitch_um: f64,
    /// Objective magnification. Default 60 (001 II.B).
    pub magnification: f64,
    /// Objective numerical aperture. Default 1.2 (water immersion; assumed).
    pub numerical_aperture: f64,
    /// Illumination wavelength, nm. Default 680 (a red SLD; assumed).
    pub wavelength_nm: f64,
    /// Refractive index of the medium. Default 1.33.
    pub medium_index: f64,
    /// Spectral FWHM of the illumination, nm. Default 10 (an SLD).
    pub bandwidth_nm: f64,
    /// Refractive index of the bead (real part). Default 1.59 (polystyrene matrix).
    pub particle_index: f64,
    /// Absorption of the bead (imaginary index). Default 0.
    pub particle_absorption: f64,
    /// Radius out to which the twin draws a bead's rings, px. Default 100.
    pub render_radius_px: f64,
    /// Photo-electrons per background pixel. Default 1e4.
    pub background_e: f64,
    /// Electrons per digital number. Default 10.
    pub gain_e_per_dn: f64,
    /// Read noise, e⁻ rms. Default 10.
    pub read_noise_e: f64,
    /// Bits per pixel. Default 12.
    pub bit_depth: u8,
}
impl Default for Camera {
    fn default() -> Self {
        let o = BeadOptics::default();
        let s = Sensor::default();
        Self {
            width_px: 512,
            height_px: 512,
            pixel_pitch_um: o.pixel_pitch_m * 1e6,
            magnification: o.magnification,
            numerical_aperture: o.numerical_aperture,
            wavelength_nm: o.wavelength_m * 1e9,
            medium_index: o.medium_index,
            bandwidth_nm: o.bandwidth_m * 1e9,
            particle_index: o.particle_index,
            particle_absorption: o.particle_absorption,
            render_radius_px: o.render_radius_px,
            background_e: s.background_e,
            gain_e_per_dn: s.gain_e_per_dn,
            read_noise_e: s.read_noise_e,
            bit_depth: s.bit_depth,
        }
    }
}

/// `[tracker]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tracker {
    /// Most registration passes per frame (each fits x-y and refits z; a shot-noise-weighted
    /// step under 0.05 px ends the frame). Default 3.
    pub passes: usize,
    /// Minimum quality of the fit (its R²: the fraction of the ROI's variance the table's model
    /// explains) before the bead counts as lost. Default 0.9.
    pub min_quality: f64,
    /// Largest plausible bead jump between frames, px. Default 4.
    pub max_jump_px: f64,
    /// First defocus of the z look-up table, µm. Default -10.5 (the table's first and last
    /// two entries only support the interpolation: z is reported from -10.3 to -1.7 µm).
    pub lut_z_start_um: f64,
    /// Last defocus of the table, µm. Default -1.5.
    pub lut_z_stop_um: f64,
    /// Table step, µm. Default 0.1.
    pub lut_z_step_um: f64,
    /// Frames averaged per z step of the calibration stack. Default 4.
    pub lut_frames_per_step: usize,
    /// Radial knots of the profile; (lut_bins - 1) x lut_bin_px is the fitted disc's radius.
    /// Default 121 (60 px).
    pub lut_bins: usize,
    /// Radial bin width, px. Default 0.5.
    pub lut_bin_px: f64,
    /// The tracker's z noise per frame, nm, for estimators that weigh the measurement (task
    /// `indent`'s Kalman filter). Default 0.5 (the twin's tracker: 0.47 nm rms against the
    /// true z in `servo --task hold`).
    pub z_noise_nm: f64,
}
impl Default for Tracker {
    fn default() -> Self {
        Self {
            passes: 3,
            min_quality: 0.9,
            max_jump_px: 4.0,
            lut_z_start_um: -10.5,
            lut_z_stop_um: -1.5,
            lut_z_step_um: 0.1,
            lut_frames_per_step: 4,
            lut_bins: 121,
            lut_bin_px: 0.5,
            z_noise_nm: 0.5,
        }
    }
}

/// `[twin]`: only the digital twin reads these.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Twin {
    /// Physics substeps per servo tick. Default 8.
    pub substeps: usize,
    /// Initial control-bead position, µm (frame M). Default the centre.
    pub start_um: [f64; 3],
    /// Reference bead position, µm (frame M). Default [-25, 0, -3]: stuck on the coverslip
    /// 3 µm below and 25 µm beside the workspace centre.
    pub reference_um: [f64; 3],
    /// Focal plane z, µm (frame M). Default 6: the control bead at the centre is 6 µm and the
    /// reference bead 9 µm below focus (defocus -6 and -9 µm), both well inside the default z
    /// look-up table. Below focus the rings stay within ~2.6x the background; 2-7 µm above
    /// it the bead focuses the light into a caustic up to 60x the background.
    pub focus_z_um: f64,
    /// Image of the workspace origin (column, row), px. Default [320, 256].
    pub origin_px: [f64; 2],
    /// Linear stage drift, nm/s. Default [20, -10, 5].
    pub drift_nm_per_s: [f64; 3],
    /// Stage vibration amplitude, nm. Default [3, 3, 1].
    pub vibration_nm: [f64; 3],
    /// Stage vibration frequency, Hz. Default 7.
    pub vibration_hz: f64,
    /// `image`: the servo measures through rendered frames and the tracker; `ideal`: the true
    /// position at capture time plus noise (fast; skips the images, see `pipeline::IdealMeasurement`).
    pub measurement: Measurement,
    /// Noise of the ideal measurement per axis, nm. Default 0.7, 0.7, 2.3 (000 IV.C at 60x).
    pub ideal_noise_nm: [f64; 3],
}

/// How the twin's position reaches the servo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Measurement {
    /// Rendered frames through the tracker.
    Image,
    /// True position plus noise.
    Ideal,
}
impl Default for Twin {
    fn default() -> Self {
        Self {
            substeps: 8,
            start_um: [0.0; 3],
            reference_um: [-25.0, 0.0, -3.0],
            focus_z_um: 6.0,
            origin_px: [320.0, 256.0],
            drift_nm_per_s: [20.0, -10.0, 5.0],
            vibration_nm: [3.0, 3.0, 1.0],
            vibration_hz: 7.0,
            measurement: Measurement::Image,
            ideal_noise_nm: [0.7, 0.7, 2.3],
        }
    }
}

fn um(v: [f64; 3]) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2]) * 1e-6
}

impl Rig {
    /// Load and validate a hexapole rig file ([`load_hexapole`]); errors name the file and the
    /// key.
    pub fn load(path: &Path) -> Result<Self> {
        load_hexapole(Some(path))
    }

    /// Check every value's range: finite, physical, and bounded so that memory and time stay
    /// sane (the bounds are in `Rig::validate_bounds`). Errors name the key and the range.
    pub fn validate(&self) -> Result<()> {
        self.validate_bounds()?;
        pos("probe.radius_um", self.probe.radius_um)?;
        pos("probe.susceptibility", self.probe.susceptibility)?;
        pos("medium.viscosity_pa_s", self.medium.viscosity_pa_s)?;
        pos("medium.temperature_k", self.medium.temperature_k)?;
        pos("actuator.pole_distance_um", self.actuator.pole_distance_um)?;
        pos("actuator.max_current_a", self.actuator.max_current_a)?;
        pos("actuator.hall_limit_v", self.actuator.hall_limit_v)?;
        pos(
            "actuator.centre_field_per_amp_t",
            self.actuator.centre_field_per_amp_t,
        )?;
        pos("loop.rate_hz", self.loop_.rate_hz)?;
        pos(
            "servo.gain_fraction_of_bound",
            self.servo.gain_fraction_of_bound,
        )?;
        pos("servo.max_speed_um_per_s", self.servo.max_speed_um_per_s)?;
        if let Some(g) = self.servo.gain_pn_per_um {
            pos("servo.gain_pn_per_um", g)?;
        }
        if let Some(t) = self.servo.integral_time_ms {
            pos("servo.integral_time_ms", t)?;
        }
        pos("servo.integral_limit_pn", self.servo.integral_limit_pn)?;
        pos("tracker.z_noise_nm", self.tracker.z_noise_nm)?;
        pos("cell.youngs_modulus_pa", self.cell.youngs_modulus_pa)?;
        check(
            (0.0..=0.5).contains(&self.cell.poisson_ratio),
            "cell.poisson_ratio",
            self.cell.poisson_ratio,
            "must be within [0, 0.5]",
        )?;
        check(
            self.cell.retardation_time_ms >= 0.0 && self.cell.retardation_time_ms.is_finite(),
            "cell.retardation_time_ms",
            self.cell.retardation_time_ms,
            "must be finite and >= 0",
        )?;
        pos("cell.gap_um", self.cell.gap_um)?;
        check(
            self.camera.width_px >= 64 && self.camera.height_px >= 64,
            "camera.width_px/height_px",
            format!("{}x{}", self.camera.width_px, self.camera.height_px),
            "frames must be at least 64x64",
        )?;
        check(
            (1..=16).contains(&self.camera.bit_depth),
            "camera.bit_depth",
            self.camera.bit_depth,
            "must be 1..=16",
        )?;
        pos("camera.pixel_pitch_um", self.camera.pixel_pitch_um)?;
        pos("camera.magnification", self.camera.magnification)?;
        pos("camera.wavelength_nm", self.camera.wavelength_nm)?;
        pos("camera.gain_e_per_dn", self.camera.gain_e_per_dn)?;
        pos("tracker.lut_z_step_um", self.tracker.lut_z_step_um)?;
        check(
            self.tracker.lut_z_stop_um
                >= self.tracker.lut_z_start_um + 5.0 * self.tracker.lut_z_step_um,
            "tracker.lut_z_stop_um",
            self.tracker.lut_z_stop_um,
            "must exceed lut_z_start_um by at least five steps (six entries)",
        )?;
        check(
            self.tracker.lut_bins >= 8,
            "tracker.lut_bins",
            self.tracker.lut_bins,
            "must be >= 8",
        )?;
        check(
            self.tracker.passes >= 1,
            "tracker.passes",
            self.tracker.passes,
            "must be >= 1",
        )?;
        self.optics()
            .validate()
            .map_err(|e| anyhow::anyhow!("[camera]/[probe]: {e}"))?;
        check(
            self.tracker.lut_frames_per_step >= 1,
            "tracker.lut_frames_per_step",
            self.tracker.lut_frames_per_step,
            "must be >= 1",
        )?;
        check(
            self.twin.substeps >= 1,
            "twin.substeps",
            self.twin.substeps,
            "must be >= 1",
        )?;
        self.k_i()?;
        self.frames()?;
        let a = &self.allocation;
        pos("allocation.direction_step_deg", a.direction_step_deg)?;
        pos("allocation.ls_half_range_um", a.ls_half_range_um)?;
        pos("allocation.taylor_step_um", a.taylor_step_um)?;
        check(
            a.ls_points_per_axis >= 3,
            "allocation.ls_points_per_axis",
            a.ls_points_per_axis,
            "must be >= 3 (a quadratic fit)",
        )?;
        let f = &self.flux;
        pos("flux.rate_hz", f.rate_hz)?;
        pos("flux.lambda_c_hz", f.lambda_c_hz)?;
        pos("flux.lambda_e_hz", f.lambda_e_hz)?;
        pos("flux.g_h_pn_per_v2", f.g_h_pn_per_v2)?;
        for d in f.d_bar_h {
            pos("flux.d_bar_h", d)?;
        }
        self.flux_design()?;
        self.coupling()?;
        let t = &self.flux_twin;
        pos("flux_twin.amplifier_gain_a_per_v", t.amplifier_gain_a_per_v)?;
        pos("flux_twin.sensor_to_tip", t.sensor_to_tip)?;
        check(
            t.hall_noise_mv.is_finite() && t.hall_noise_mv >= 0.0,
            "flux_twin.hall_noise_mv",
            t.hall_noise_mv,
            "must be >= 0",
        )?;
        check(
            t.hysteresis_thresholds_mv.len() == t.hysteresis_weights.len(),
            "flux_twin.hysteresis_weights",
            t.hysteresis_weights.len(),
            "need one weight per threshold",
        )?;
        Ok(())
    }

    /// The upper and lower bounds of every number (the structural checks are in
    /// [`Rig::validate`]). Positions must lie in the force model's valid region, a ball of
    /// ℓ/5 about the centre ([`magservo_actuation::valid_region_radius_m`]).
    fn validate_bounds(&self) -> Result<()> {
        range("probe.radius_um", self.probe.radius_um, 0.01, 100.0)?;
        range("probe.susceptibility", self.probe.susceptibility, 1e-6, 1e4)?;
        range(
            "medium.viscosity_pa_s",
            self.medium.viscosity_pa_s,
            1e-5,
            1e3,
        )?;
        range(
            "medium.temperature_k",
            self.medium.temperature_k,
            1.0,
            1000.0,
        )?;
        let a = &self.actuator;
        range("actuator.pole_distance_um", a.pole_distance_um, 1.0, 1e5)?;
        range("actuator.max_current_a", a.max_current_a, 1e-6, 100.0)?;
        range("actuator.hall_limit_v", a.hall_limit_v, 1e-6, 100.0)?;
        range(
            "actuator.centre_field_per_amp_t",
            a.centre_field_per_amp_t,
            1e-9,
            10.0,
        )?;
        for (i, r) in a.k_i.iter().enumerate() {
            ranges(&format!("actuator.k_i[{i}]"), r, -1e3, 1e3)?;
        }
        for (i, r) in a.m_from_a.iter().enumerate() {
            ranges(
                &format!("actuator.m_from_a[{i}]"),
                r,
                -1.0 - 1e-9,
                1.0 + 1e-9,
            )?;
        }
        ranges("actuator.constraints", &a.constraints, -10.0, 10.0)?;
        {
            // 001:(3): J = 3 diag(c) − (Σc) I must be invertible (the constant method).
            let c = a.constraints;
            let sum: f64 = c.iter().sum();
            let det: f64 = c.iter().map(|ck| 3.0 * ck - sum).product();
            check(
                det.abs() > 1e-12,
                "actuator.constraints",
                format!("{c:?}"),
                "make J = 3 diag(c) - (sum c) I singular (001:(3)); use unequal values",
            )?;
        }
        let region_um = magservo_actuation::valid_region_radius_m(a.pole_distance_um * 1e-6) * 1e6;
        let in_region = |key: &str, p: [f64; 3]| -> Result<()> {
            ranges(key, &p, -region_um, region_um)?;
            let r = p.iter().map(|c| c * c).sum::<f64>().sqrt();
            check(
                r <= region_um,
                key,
                format!("{p:?}"),
                &format!(
                    "must lie within {region_um} um of the centre (the force model's valid \
                     region, pole_distance_um / 5)"
                ),
            )
        };
        range("loop.rate_hz", self.loop_.rate_hz, 1.0, 1e5)?;
        count("loop.delay_ticks", self.loop_.delay_ticks, 0, 1000)?;
        let sv = &self.servo;
        range(
            "servo.gain_fraction_of_bound",
            sv.gain_fraction_of_bound,
            1e-6,
            100.0,
        )?;
        if let Some(g) = sv.gain_pn_per_um {
            range("servo.gain_pn_per_um", g, 1e-9, 1e6)?;
        }
        if let Some(t) = sv.integral_time_ms {
            range("servo.integral_time_ms", t, 1e-3, 1e7)?;
        }
        range("servo.integral_limit_pn", sv.integral_limit_pn, 1e-6, 1e6)?;
        in_region("servo.target_um", sv.target_um)?;
        count("servo.settle_ticks", sv.settle_ticks, 0, 10_000_000)?;
        range("servo.max_speed_um_per_s", sv.max_speed_um_per_s, 1e-6, 1e6)?;
        let c = &self.camera;
        count("camera.width_px", c.width_px, 64, 4096)?;
        count("camera.height_px", c.height_px, 64, 4096)?;
        range("camera.pixel_pitch_um", c.pixel_pitch_um, 0.1, 100.0)?;
        range("camera.magnification", c.magnification, 1.0, 1000.0)?;
        range("camera.wavelength_nm", c.wavelength_nm, 200.0, 2000.0)?;
        range("camera.medium_index", c.medium_index, 1.0, 2.0)?;
        range("camera.bandwidth_nm", c.bandwidth_nm, 0.0, 200.0)?;
        range("camera.particle_index", c.particle_index, 1.0, 4.0)?;
        range(
            "camera.particle_absorption",
            c.particle_absorption,
            0.0,
            10.0,
        )?;
        range("camera.render_radius_px", c.render_radius_px, 1.0, 1024.0)?;
        range("camera.background_e", c.background_e, 1.0, 1e9)?;
        range("camera.gain_e_per_dn", c.gain_e_per_dn, 1e-3, 1e6)?;
        range("camera.read_noise_e", c.read_noise_e, 0.0, 1e6)?;
        let t = &self.tracker;
        count("tracker.passes", t.passes, 1, 50)?;
        range("tracker.min_quality", t.min_quality, 0.0, 1.0)?;
        range("tracker.max_jump_px", t.max_jump_px, 0.01, 1000.0)?;
        range("tracker.lut_z_start_um", t.lut_z_start_um, -200.0, 200.0)?;
        range("tracker.lut_z_stop_um", t.lut_z_stop_um, -200.0, 200.0)?;
        range("tracker.lut_z_step_um", t.lut_z_step_um, 1e-3, 10.0)?;
        let entries = (t.lut_z_stop_um - t.lut_z_start_um) / t.lut_z_step_um;
        let max_entries = magservo_vision::zlut::MAX_ENTRIES as f64;
        check(
            entries < max_entries,
            "tracker.lut_z_step_um",
            t.lut_z_step_um,
            &format!(
                "gives {entries:.0} table entries from lut_z_start_um to lut_z_stop_um; at \
                 most {max_entries}"
            ),
        )?;
        count(
            "tracker.lut_frames_per_step",
            t.lut_frames_per_step,
            1,
            1000,
        )?;
        range(
            "tracker.lut_bin_px",
            t.lut_bin_px,
            magservo_vision::register::MIN_BIN_PX,
            magservo_vision::register::MAX_BIN_PX,
        )?;
        count("tracker.lut_bins", t.lut_bins, 8, 100_000)?;
        let r_max = (t.lut_bins as f64 - 1.0) * t.lut_bin_px;
        check(
            r_max <= magservo_vision::register::MAX_RADIUS_PX,
            "tracker.lut_bins",
            t.lut_bins,
            &format!(
                "(lut_bins - 1) x lut_bin_px = {r_max} px: the disc may be at most {} px",
                magservo_vision::register::MAX_RADIUS_PX
            ),
        )?;
        range("tracker.z_noise_nm", t.z_noise_nm, 1e-6, 1e6)?;
        let w = &self.twin;
        count("twin.substeps", w.substeps, 1, 1000)?;
        in_region("twin.start_um", w.start_um)?;
        ranges("twin.reference_um", &w.reference_um, -1e4, 1e4)?;
        range("twin.focus_z_um", w.focus_z_um, -200.0, 200.0)?;
        ranges("twin.origin_px", &w.origin_px, -1e5, 1e5)?;
        ranges("twin.drift_nm_per_s", &w.drift_nm_per_s, -1e6, 1e6)?;
        ranges("twin.vibration_nm", &w.vibration_nm, 0.0, 1e6)?;
        range(
            "twin.vibration_hz",
            w.vibration_hz,
            0.0,
            0.5 * self.loop_.rate_hz,
        )?;
        ranges("twin.ideal_noise_nm", &w.ideal_noise_nm, 0.0, 1e6)?;
        let al = &self.allocation;
        range(
            "allocation.direction_step_deg",
            al.direction_step_deg,
            0.5,
            45.0,
        )?;
        range(
            "allocation.ls_half_range_um",
            al.ls_half_range_um,
            1e-3,
            region_um,
        )?;
        count(
            "allocation.ls_points_per_axis",
            al.ls_points_per_axis,
            3,
            41,
        )?;
        range("allocation.taylor_step_um", al.taylor_step_um, 1e-3, 100.0)?;
        let f = &self.flux;
        range("flux.rate_hz", f.rate_hz, 1e3, 1e7)?;
        let min_flux_hz = self.twin.substeps as f64 * self.loop_.rate_hz;
        check(
            f.rate_hz >= min_flux_hz,
            "flux.rate_hz",
            crate::args::num(f.rate_hz),
            &format!(
                "must be at least twin.substeps x loop.rate_hz = {} Hz (one flux sample per \
                 physics substep)",
                crate::args::num(min_flux_hz)
            ),
        )?;
        range("flux.lambda_c_hz", f.lambda_c_hz, 1e-3, 0.5 * f.rate_hz)?;
        range("flux.lambda_e_hz", f.lambda_e_hz, 1e-3, 0.5 * f.rate_hz)?;
        count("flux.preview", f.preview, 0, 100)?;
        range("flux.damping_per_s", f.damping_per_s, 0.0, 1e9)?;
        range("flux.omega_sq_per_s2", f.omega_sq_per_s2, 1e-3, 1e15)?;
        range("flux.g_h_pn_per_v2", f.g_h_pn_per_v2, 1e-9, 1e9)?;
        for (i, r) in f.coupling.iter().enumerate() {
            ranges(&format!("flux.coupling[{i}]"), r, -1e3, 1e3)?;
        }
        ranges("flux.d_bar_h", &f.d_bar_h, 1e-12, 1e6)?;
        let ft = &self.flux_twin;
        range(
            "flux_twin.amplifier_gain_a_per_v",
            ft.amplifier_gain_a_per_v,
            1e-6,
            100.0,
        )?;
        range(
            "flux_twin.coupling_error_percent",
            ft.coupling_error_percent,
            0.0,
            100.0,
        )?;
        ranges("flux_twin.remanence_mv", &ft.remanence_mv, -1e4, 1e4)?;
        ranges(
            "flux_twin.hysteresis_thresholds_mv",
            &ft.hysteresis_thresholds_mv,
            0.0,
            1e4,
        )?;
        ranges(
            "flux_twin.hysteresis_weights",
            &ft.hysteresis_weights,
            0.0,
            1e3,
        )?;
        check(
            ft.hysteresis_thresholds_mv.len() <= 1000,
            "flux_twin.hysteresis_thresholds_mv",
            ft.hysteresis_thresholds_mv.len(),
            "at most 1000 thresholds",
        )?;
        range("flux_twin.hall_noise_mv", ft.hall_noise_mv, 0.0, 1e4)?;
        range("flux_twin.sensor_to_tip", ft.sensor_to_tip, 1e-3, 1.0)?;
        let ce = &self.cell;
        range("cell.youngs_modulus_pa", ce.youngs_modulus_pa, 1e-3, 1e12)?;
        range("cell.retardation_time_ms", ce.retardation_time_ms, 0.0, 1e7)?;
        range("cell.gap_um", ce.gap_um, 1e-3, 1e4)?;
        Ok(())
    }

    /// The allocation tables' parameters.
    pub fn table_config(&self) -> TableConfig {
        let a = &self.allocation;
        TableConfig {
            direction_step_deg: a.direction_step_deg,
            ls_half_range_m: a.ls_half_range_um * 1e-6,
            ls_points_per_axis: a.ls_points_per_axis,
            taylor_step_m: a.taylor_step_um * 1e-6,
        }
    }

    /// The flux loop's design (000:(8), (10)-(11), (17), (20)) at `flux.rate_hz`.
    pub fn flux_design(&self) -> Result<FluxLoopDesign> {
        let f = &self.flux;
        let dt = 1.0 / f.rate_hz;
        let zoh = ZohModel::exact(
            SecondOrderPlant {
                omega_sq_per_s2: f.omega_sq_per_s2,
                damping_per_s: f.damping_per_s,
            },
            dt,
        )
        .context("flux.omega_sq_per_s2 / flux.damping_per_s")?;
        FluxLoopDesign::new(
            zoh,
            pole_from_bandwidth(f.lambda_c_hz, dt),
            pole_from_bandwidth(f.lambda_e_hz, dt),
            f.preview,
        )
        .context("flux.lambda_c_hz / lambda_e_hz / preview")
    }

    /// The controller's coupling matrix B (V per V of command).
    pub fn coupling(&self) -> Result<Matrix6<f64>> {
        let b = &self.flux.coupling;
        if b.is_empty() {
            return Ok(b_paper_000());
        }
        check(
            b.len() == 6 && b.iter().all(|r| r.len() == 6),
            "flux.coupling",
            format!("{} rows", b.len()),
            "must be 6 rows of 6 numbers",
        )?;
        let m = Matrix6::from_fn(|r, c| b[r][c]);
        check(
            m.try_inverse().is_some(),
            "flux.coupling",
            "matrix",
            "must be invertible",
        )?;
        Ok(m)
    }

    /// The unit of the coil commands: A in current drive, desired Hall V in flux drive.
    pub fn command_unit(&self) -> magservo_core::ActuatorUnit {
        match self.actuator.drive {
            Drive::Current => magservo_core::ActuatorUnit::Amps,
            Drive::Flux => magservo_core::ActuatorUnit::HallVolts,
        }
    }

    /// The static coil currents per desired Hall voltage, `k_A B⁻¹` (A/V): in steady state the
    /// flux loop holds the Hall voltages v with the currents `k_A B⁻¹ v` (000:(7) at rest).
    pub fn static_amps_per_volt(&self) -> Result<Matrix6<f64>> {
        let b_inv = self
            .coupling()?
            .try_inverse()
            .ok_or_else(|| anyhow::anyhow!("flux.coupling must be invertible"))?;
        Ok(b_inv * self.flux_twin.amplifier_gain_a_per_v)
    }

    /// The flux force model 000:(5).
    pub fn flux_force_model(&self) -> FluxForceModel {
        FluxForceModel {
            pole_distance_m: self.actuator.pole_distance_um * 1e-6,
            d_bar_h: self.flux.d_bar_h,
            g_h_n_per_v2: self.flux.g_h_pn_per_v2 * 1e-12,
        }
    }

    /// The actuator twin: `ideal` gives the exact discrete model with the controller's B.
    pub fn flux_twin_config(&self, seed: u64, ideal: bool) -> Result<ActuatorTwinConfig> {
        let b = self.coupling()?;
        let design = self.flux_design()?;
        let plant = SecondOrderPlant {
            omega_sq_per_s2: self.flux.omega_sq_per_s2,
            damping_per_s: self.flux.damping_per_s,
        };
        let t = &self.flux_twin;
        let base = ActuatorTwinConfig {
            dt_s: design.zoh.dt_s,
            plant,
            amplifier_gain_a_per_v: t.amplifier_gain_a_per_v,
            sensor_to_tip: t.sensor_to_tip,
            ..ActuatorTwinConfig::ideal(b)
        };
        if ideal {
            return Ok(base);
        }
        let e = t.coupling_error_percent / 100.0;
        // A fixed ±e pattern over the entries (deterministic, not tuned).
        let b_true = b.map_with_location(|r, c, v| {
            v * (1.0 + e * ((((r * 7 + c * 3) % 5) as f64) - 2.0) / 2.0)
        });
        Ok(ActuatorTwinConfig {
            coupling: b_true,
            current_limit_a: self.actuator.max_current_a,
            remanence_v: nalgebra::SVector::<f64, 6>::from_fn(|i, _| t.remanence_mv[i] * 1e-3),
            hysteresis_thresholds_v: t
                .hysteresis_thresholds_mv
                .iter()
                .map(|v| v * 1e-3)
                .collect(),
            hysteresis_weights: t.hysteresis_weights.clone(),
            hall_noise_v: t.hall_noise_mv * 1e-3,
            seed,
            ..base
        })
    }

    /// K_I from the file or the common-yoke default.
    pub fn k_i(&self) -> Result<Matrix6<f64>> {
        let k = &self.actuator.k_i;
        if k.is_empty() {
            return Ok(CurrentForceModel::common_yoke_k_i());
        }
        check(
            k.len() == 6 && k.iter().all(|r| r.len() == 6),
            "actuator.k_i",
            format!("{} rows", k.len()),
            "must be 6 rows of 6 numbers",
        )?;
        Ok(Matrix6::from_fn(|r, c| k[r][c]))
    }

    /// The A-to-M rotation.
    pub fn frames(&self) -> Result<MeasurementFromActuation> {
        let m = &self.actuator.m_from_a;
        if m.is_empty() {
            return Ok(MeasurementFromActuation::hexapole_default());
        }
        check(
            m.len() == 3 && m.iter().all(|r| r.len() == 3),
            "actuator.m_from_a",
            format!("{} rows", m.len()),
            "must be 3 rows of 3 numbers",
        )?;
        MeasurementFromActuation::from_matrix(Matrix3::from_fn(|r, c| m[r][c])).with_context(|| {
            "actuator.m_from_a is not a proper rotation (orthonormal, det +1)".to_string()
        })
    }

    /// Servo tick, s.
    pub fn dt_s(&self) -> f64 {
        1.0 / self.loop_.rate_hz
    }

    /// Stokes drag of the probe, N·s/m.
    pub fn drag_n_s_per_m(&self) -> f64 {
        magservo_servo::theory::stokes_drag_n_s_per_m(
            self.probe.radius_um * 1e-6,
            self.medium.viscosity_pa_s,
        )
    }

    /// The servo gain, N/m.
    pub fn gain_n_per_m(&self) -> f64 {
        match self.servo.gain_pn_per_um {
            Some(g) => g * 1e-6,
            None => {
                self.servo.gain_fraction_of_bound
                    * magservo_servo::theory::jury_max_gain_n_per_m(
                        self.drag_n_s_per_m(),
                        self.dt_s(),
                    )
            }
        }
    }

    /// The current-based force model.
    /// The servo law: P, or PI when `servo.integral_time_ms` is set.
    pub fn position_servo(&self) -> Result<magservo_servo::PositionServo> {
        let kp = Vector3::repeat(self.gain_n_per_m());
        Ok(match self.servo.integral_time_ms {
            None => magservo_servo::PositionServo::new(kp)?,
            Some(ti) => magservo_servo::PositionServo::with_integral(
                kp,
                kp / (ti * 1e-3),
                self.dt_s(),
                self.servo.integral_limit_pn * 1e-12,
            )?,
        })
    }

    pub fn force_model(&self) -> Result<CurrentForceModel> {
        Ok(CurrentForceModel::from_physics(
            self.actuator.pole_distance_um * 1e-6,
            self.k_i()?,
            ProbeMagnetics {
                radius_m: self.probe.radius_um * 1e-6,
                susceptibility: self.probe.susceptibility,
                centre_field_per_amp_t: self.actuator.centre_field_per_amp_t,
            },
            self.actuator.max_current_a,
        )?)
    }

    /// Bead image optics.
    pub fn optics(&self) -> BeadOptics {
        let c = &self.camera;
        BeadOptics {
            radius_m: self.probe.radius_um * 1e-6,
            wavelength_m: c.wavelength_nm * 1e-9,
            medium_index: c.medium_index,
            numerical_aperture: c.numerical_aperture,
            magnification: c.magnification,
            pixel_pitch_m: c.pixel_pitch_um * 1e-6,
            bandwidth_m: c.bandwidth_nm * 1e-9,
            particle_index: c.particle_index,
            particle_absorption: c.particle_absorption,
            render_radius_px: c.render_radius_px,
        }
    }

    /// Camera sensor.
    pub fn sensor(&self) -> Sensor {
        let c = &self.camera;
        Sensor {
            background_e: c.background_e,
            gain_e_per_dn: c.gain_e_per_dn,
            read_noise_e: c.read_noise_e,
            bit_depth: c.bit_depth,
            noiseless: false,
        }
    }

    /// Tracker settings.
    pub fn tracker_config(&self) -> TrackerConfig {
        TrackerConfig {
            passes: self.tracker.passes,
            min_quality: self.tracker.min_quality,
            max_jump_px: self.tracker.max_jump_px,
        }
    }

    /// Target, m.
    pub fn target_m(&self) -> Vector3<f64> {
        um(self.servo.target_um)
    }

    /// The reference bead's workspace position, m.
    pub fn reference_m(&self) -> Vector3<f64> {
        um(self.twin.reference_um)
    }

    /// The control bead's position at the start of a run, m (frame M).
    pub fn start_m(&self) -> Vector3<f64> {
        um(self.twin.start_um)
    }

    /// Where a bead at `pos_m` (frame M, no stage drift) appears in the image: (column, row),
    /// px, from the camera's sample pixel and `twin.origin_px`, the pixel of the origin. The
    /// tracker's first look for the beads.
    pub fn bead_px(&self, pos_m: &Vector3<f64>) -> (f64, f64) {
        let a = self.optics().sample_pixel_m();
        let o = self.twin.origin_px;
        (o[0] + pos_m.x / a, o[1] + pos_m.y / a)
    }

    /// z values of the look-up table, m.
    pub fn lut_z_m(&self) -> Vec<f64> {
        let t = &self.tracker;
        let n = ((t.lut_z_stop_um - t.lut_z_start_um) / t.lut_z_step_um).round() as usize + 1;
        (0..n)
            .map(|i| (t.lut_z_start_um + i as f64 * t.lut_z_step_um) * 1e-6)
            .collect()
    }

    /// The twin's cell surface (first contact `cell.gap_um` below the start position).
    pub fn cell_surface(&self) -> magservo_sim::cell::CellSurface {
        magservo_sim::cell::CellSurface {
            contact_z_m: (self.twin.start_um[2] - self.cell.gap_um) * 1e-6,
            youngs_modulus_pa: self.cell.youngs_modulus_pa,
            poisson_ratio: self.cell.poisson_ratio,
            retardation_time_s: self.cell.retardation_time_ms * 1e-3,
            probe_radius_m: self.probe.radius_um * 1e-6,
        }
    }

    /// The twin's configuration with `seed`.
    pub fn twin_config(&self, seed: u64) -> Result<HexapoleTwinConfig> {
        let t = &self.twin;
        Ok(HexapoleTwinConfig {
            probe_radius_m: self.probe.radius_um * 1e-6,
            viscosity_pa_s: self.medium.viscosity_pa_s,
            temperature_k: self.medium.temperature_k,
            dt_s: self.dt_s(),
            substeps: t.substeps,
            delay_ticks: self.loop_.delay_ticks,
            model: self.force_model()?,
            frames: self.frames()?,
            start_pos_m: self.start_m(),
            reference_pos_m: self.reference_m(),
            focus_z_m: t.focus_z_um * 1e-6,
            origin_px: (t.origin_px[0], t.origin_px[1]),
            frame_size: (self.camera.width_px, self.camera.height_px),
            optics: self.optics(),
            sensor: self.sensor(),
            drift_velocity_m_per_s: um(t.drift_nm_per_s) * 1e-3,
            vibration_amplitude_m: um(t.vibration_nm) * 1e-3,
            vibration_hz: t.vibration_hz,
            seed,
            render_frames: self.twin.measurement == Measurement::Image,
            flux_drive: match self.actuator.drive {
                Drive::Current => None,
                Drive::Flux => Some(FluxDrive {
                    design: self.flux_design()?,
                    b_model: self.coupling()?,
                    twin: self.flux_twin_config(seed ^ 0x5EED_F1A5, false)?,
                    model: self.flux_force_model().quadratic()?,
                    v_limit: self.actuator.hall_limit_v,
                }),
            },
            cell: None,
        })
    }

    /// The resolved rig as TOML (written into every recording).
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_rig_file_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/hexapole.toml");
        let rig = Rig::load(&path).unwrap();
        assert_eq!(rig.to_toml().unwrap(), Rig::default().to_toml().unwrap());
    }

    #[test]
    fn errors_name_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, "[probe]\nradius_um = -1.0\n").unwrap();
        let e = format!("{:#}", Rig::load(&p).unwrap_err());
        assert!(
            e.contains("bad.toml") && e.contains("probe.radius_um"),
            "{e}"
        );
        std::fs::write(&p, "[probe]\nradius_nm = 1.0\n").unwrap();
        let e = format!("{:#}", Rig::load(&p).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("radius_nm"), "{e}");
        std::fs::write(&p, "rig = \"octupole\"\n[probe]\nradius_um = 1.0\n").unwrap();
        let e = format!("{:#}", Rig::load(&p).unwrap_err());
        assert!(
            e.contains("bad.toml") && e.contains("octupole") && e.contains("hexapole"),
            "{e}"
        );
    }

    #[test]
    fn the_rig_key_names_the_kind_and_may_be_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        std::fs::write(&p, "rig = \"hexapole\"\n[probe]\nradius_um = 1.5\n").unwrap();
        let f = RigFile::load(&p).unwrap();
        assert_eq!(f.kind(), RigKind::Hexapole);
        let RigFile::Hexapole(r) = f else {
            panic!("not a hexapole file")
        };
        assert_eq!(r.probe.radius_um, 1.5);
        // Without the key: a hexapole file, as before the key existed.
        std::fs::write(&p, "[probe]\nradius_um = 1.5\n").unwrap();
        assert_eq!(Rig::load(&p).unwrap().probe.radius_um, 1.5);
        // Round trip: the resolved file names its kind and loads back equal.
        let toml = Rig::default().to_toml().unwrap();
        assert!(toml.starts_with("rig = \"hexapole\""), "{toml}");
        std::fs::write(&p, &toml).unwrap();
        assert_eq!(Rig::load(&p).unwrap().to_toml().unwrap(), toml);
    }

    #[test]
    fn batmag_file_is_the_built_in_multicoil_rig_and_kinds_do_not_mix() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/batmag.toml");
        let f = RigFile::load(&path).unwrap();
        assert_eq!(f.kind(), RigKind::Multicoil);
        let m = load_multicoil(Some(&path)).unwrap();
        let d = crate::multicoil_rig::MulticoilRig::default();
        let (a, b) = (m.coil_geometry(), d.coil_geometry());
        for (x, y) in a.iter().zip(&b) {
            assert!((x.axis - y.axis).norm() < 1e-12);
            assert_eq!(x.tip_distance_m, y.tip_distance_m);
            assert_eq!(x.core_polarisation_t_per_a, y.core_polarisation_t_per_a);
        }
        assert_eq!(a.len(), 9);
        assert!((m.k_mag(1) - d.k_mag(1)).abs() < 1e-30);
        assert_eq!(m.servo, d.servo);
        // A hexapole command refuses it, naming the kind, and the other way round.
        let e = format!("{:#}", load_hexapole(Some(&path)).unwrap_err());
        assert!(e.contains("batmag.toml") && e.contains("multicoil"), "{e}");
        let hex = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/hexapole.toml");
        let e = format!("{:#}", load_multicoil(Some(&hex)).unwrap_err());
        assert!(e.contains("hexapole"), "{e}");
        // Unknown keys of the multicoil sections are errors naming the file.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.toml");
        std::fs::write(&p, "rig = \"multicoil\"\n[coils]\nturn = 3\n").unwrap();
        let e = format!("{:#}", RigFile::load(&p).unwrap_err());
        assert!(e.contains("m.toml") && e.contains("turn"), "{e}");
    }

    #[test]
    fn default_gain_is_half_the_jury_bound() {
        let r = Rig::default();
        let bound = magservo_servo::theory::jury_max_gain_n_per_m(r.drag_n_s_per_m(), r.dt_s());
        assert!((r.gain_n_per_m() / bound - 0.5).abs() < 1e-12);
    }
}
