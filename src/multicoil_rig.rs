//! The multi-coil rig file (`rig = "multicoil"`, `rigs/batmag.toml`): the nine iron-core
//! coils of paper 002 (BatMag), their limits, the two robots and the liquid, the twin's
//! teslameter, and the fitted field model the rig uses.
//!
//! Every key is optional and defaults to the value beside it (002's rig, or the twin's choice
//! where 002 gives none, which the doc says). Unknown keys are errors.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use magservo_actuation::multicoil::thermal::CoilThermal;
use magservo_actuation::multicoil::{k_mag, FieldModelFile, HarmonicFieldModel};
use magservo_sim::multicoil::{
    nine_coil_arrangement, CoilGeometry, MulticoilField, MulticoilTwin, Sphere, TeslameterErrors,
    TwinCoilBank, BATMAG_TIP_DISTANCE_M,
};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::rig::RigKind;
use crate::rig_check::{check, nonneg, pos};

/// The multi-coil rig file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MulticoilRig {
    /// `"multicoil"`.
    pub rig: RigKind,
    /// The electromagnets.
    pub coils: Coils,
    /// The field model the rig allocates with.
    pub field: Field,
    /// The twin's three-axis teslameter.
    pub teslameter: Teslameter,
    /// The two spheres, robot 1 then robot 2.
    pub robots: Robots,
    /// The liquid.
    pub medium: Medium,
    /// The workspace.
    pub workspace: Workspace,
    /// The 25 Hz servo of 002 III.B.
    pub servo: Servo,
    /// The stereo colour cameras (002 III.A).
    pub cameras: Cameras,
    /// Directory of the file (for relative paths); not a key.
    #[serde(skip)]
    pub dir: PathBuf,
    /// The built-in rig (no file): its default field model is the embedded copy.
    #[serde(skip)]
    pub built_in: bool,
}

impl Default for MulticoilRig {
    fn default() -> Self {
        Self {
            rig: RigKind::Multicoil,
            coils: Coils::default(),
            field: Field::default(),
            teslameter: Teslameter::default(),
            robots: Robots::default(),
            medium: Medium::default(),
            workspace: Workspace::default(),
            servo: Servo::default(),
            cameras: Cameras::default(),
            dir: PathBuf::new(),
            built_in: true,
        }
    }
}

/// `[coils]`: nine iron-core electromagnets (002 Table II) on a sphere; see
/// `magservo_sim::multicoil` for the physical model and the arrangement.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Coils {
    /// Continuous current limit per coil, A. Default 2.5 (002 II's highest continuous rating).
    pub current_limit_a: f64,
    /// Axis of each coil from the workspace centre, [azimuth, elevation] in degrees. Default:
    /// the twin's nine (−z; −x; elevation −35° at 45°, 135°, 225°, 315°; elevation +25° at
    /// 135°, 225°, 315°), leaving +x, +y and +z open for the cameras (002 gives no
    /// coordinates).
    pub directions_deg: Vec<[f64; 2]>,
    /// Distance from the centre to each core's tip, mm. Default 35 (the twin's choice).
    pub tip_distance_mm: f64,
    /// Turns per winding. Default 1274.
    pub turns: f64,
    /// Winding inner and outer diameter, mm. Default 20, 41.
    pub winding_diameters_mm: [f64; 2],
    /// Winding length, mm. Default 50.
    pub winding_length_mm: f64,
    /// Axial gap from the core's tip to the winding, mm. Default 5 (twin's choice).
    pub winding_setback_mm: f64,
    /// Core diameter, mm. Default 20.
    pub core_diameter_mm: f64,
    /// Core length, mm. Default 100.
    pub core_length_mm: f64,
    /// Core polarisation μ₀M per ampere, T/A. Default 0.8 (twin's choice: a Ø20×100 mm iron
    /// core in its own winding).
    pub core_polarisation_t_per_a: f64,
    /// Saturation polarisation, T; 0 = a linear core. Default 0.
    pub core_saturation_t: f64,
}

impl Default for Coils {
    fn default() -> Self {
        let dirs = nine_coil_arrangement()
            .iter()
            .map(|u| {
                [
                    u.y.atan2(u.x).to_degrees(),
                    u.z.clamp(-1.0, 1.0).asin().to_degrees(),
                ]
            })
            .collect();
        Self {
            current_limit_a: 2.5,
            directions_deg: dirs,
            tip_distance_mm: BATMAG_TIP_DISTANCE_M * 1e3,
            turns: 1274.0,
            winding_diameters_mm: [20.0, 41.0],
            winding_length_mm: 50.0,
            winding_setback_mm: 5.0,
            core_diameter_mm: 20.0,
            core_length_mm: 100.0,
            core_polarisation_t_per_a: 0.8,
            core_saturation_t: 0.0,
        }
    }
}

/// `[field]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Field {
    /// The fitted field model (`magservo calibrate field --out`), relative to the rig file.
    /// Default `batmag.field.toml`: the model shipped in `rigs/`, fitted to the twin's
    /// 10³ teslameter grid (the built-in rig carries a copy).
    pub model: String,
}

impl Default for Field {
    fn default() -> Self {
        Self {
            model: SHIPPED_FIELD_MODEL.into(),
        }
    }
}

/// Name of the shipped field model.
pub const SHIPPED_FIELD_MODEL: &str = "batmag.field.toml";

/// The shipped field model's text (the built-in rig's model).
pub const SHIPPED_FIELD_MODEL_TEXT: &str = include_str!("../rigs/batmag.field.toml");

/// `[teslameter]`: the twin's probe errors (`generate teslameter`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Teslameter {
    /// Noise per axis and reading, mT. Default 0.1.
    pub noise_mt: f64,
    /// Offset per axis, mT. Default [0.02, −0.015, 0.01].
    pub offset_mt: [f64; 3],
    /// Sensor-axis misalignment, rotation vector, degrees. Default [0.11, −0.17, 0.086].
    pub misalignment_deg: [f64; 3],
}

impl Default for Teslameter {
    fn default() -> Self {
        let e = TeslameterErrors::default();
        Self {
            noise_mt: e.noise_t * 1e3,
            offset_mt: (e.offset_t * 1e3).into(),
            misalignment_deg: e.misalignment_rad.map(f64::to_degrees).into(),
        }
    }
}

/// `[robots]`: the two soft-magnetic spheres (002 IV), robot 1 then robot 2.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Robots {
    /// Radii, µm. Default [350, 250] (002 IV: the non-identical pair).
    pub radius_um: [f64; 2],
    /// Magnetic susceptibilities χ. Default [1000, 1000].
    pub susceptibility: [f64; 2],
    /// Densities, kg/m³. Default [7870, 7870] (iron).
    pub density_kg_per_m3: [f64; 2],
}

impl Default for Robots {
    fn default() -> Self {
        Self {
            radius_um: [350.0, 250.0],
            susceptibility: [1000.0; 2],
            density_kg_per_m3: [7870.0; 2],
        }
    }
}

/// `[medium]`: silicone oil (002 III.B).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Medium {
    /// Density, kg/m³. Default 970.
    pub density_kg_per_m3: f64,
    /// Dynamic viscosity, Pa·s. Default 0.97 (002's kinematic 0.001 m²/s × 970 kg/m³).
    pub viscosity_pa_s: f64,
}

impl Default for Medium {
    fn default() -> Self {
        Self {
            density_kg_per_m3: 970.0,
            viscosity_pa_s: 0.97,
        }
    }
}

/// `[workspace]`
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Workspace {
    /// Half side of the workspace cube about the centre, mm. Default 17.5 (002: 35 mm cube).
    pub half_side_mm: f64,
}

impl Default for Workspace {
    fn default() -> Self {
        Self { half_side_mm: 17.5 }
    }
}

/// `[servo]`: the two-robot servo of 002 III.B (`magservo servo --task great-circles`, ...):
/// per robot a Luenberger observer, the waypoint filter of four coincident poles and a PID
/// with velocity and acceleration feed-forward (`magservo_servo::two_robot`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Servo {
    /// Loop rate, Hz. Default 25 (002 III.A).
    pub rate_hz: f64,
    /// Closed-loop bandwidth of the PI law, Hz: K_p = c ω, K_i = c ω²/4 with c each robot's
    /// Stokes drag (poles at −ω/2). Default 0.8 (ωT = 0.2 at 25 Hz).
    pub bandwidth_hz: f64,
    /// Derivative gain as a multiple of the drag c (K_d = this × c). Default 0 (with v = F/c
    /// a derivative term only rescales the loop).
    pub kd_over_drag: f64,
    /// Integral force limit, multiples of each robot's weight less buoyancy. Default 2.
    pub integral_limit_weights: f64,
    /// Double pole of the observer's error, z-plane, [0, 1). Default 0.5.
    pub observer_pole: f64,
    /// Waypoint filter τ per mm of observed distance to the waypoint, s/mm. Default 0.4.
    pub tau_per_mm: f64,
    /// Shortest waypoint τ, s. Default 0.1.
    pub tau_min_s: f64,
    /// Longest waypoint τ, s. Default 2.
    pub tau_max_s: f64,
    /// Hold at the paths' start before they move, s. Default 4.
    pub approach_s: f64,
    /// Where the twin's robots start, relative to their paths' start, mm. Default
    /// [0, 0, -0.5] (at rest half a millimetre below).
    pub start_offset_mm: [f64; 3],
    /// From a camera exposure to the new currents, ms (002 III.A: 20 ms to process both
    /// images). Default 20.
    pub latency_ms: f64,
    /// How the robots' positions reach the servo: `"image"` (the twin's stereo frames
    /// through the colour tracker and triangulation, `[cameras]`) or `"ideal"` (the twin's
    /// true position plus `measurement_noise_um`). Default `"image"`.
    pub measurement: crate::rig::Measurement,
    /// Noise of the ideal measurement per axis, µm. Default 5.
    pub measurement_noise_um: f64,
    /// The twin's coils start at this temperature, °C (to see the thermal protection act).
    /// Default: the coolant's (15.6 °C).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coil_start_c: Option<f64>,
}

impl Default for Servo {
    fn default() -> Self {
        Self {
            rate_hz: 25.0,
            bandwidth_hz: 0.8,
            kd_over_drag: 0.0,
            integral_limit_weights: 2.0,
            observer_pole: 0.5,
            tau_per_mm: 0.4,
            tau_min_s: 0.1,
            tau_max_s: 2.0,
            approach_s: 4.0,
            start_offset_mm: [0.0, 0.0, -0.5],
            latency_ms: 20.0,
            measurement: crate::rig::Measurement::Image,
            measurement_noise_um: 5.0,
            coil_start_c: None,
        }
    }
}

/// `[cameras]`: the two orthogonal RGB cameras of 002 III.A and the servo's colour tracker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Cameras {
    /// Stereo camera file (`generate stereo`, or `calibrate stereo --world-image`) relative
    /// to the rig file; it must hold the rig frame (`[world]`), since the servo's paths are
    /// in the rig frame. Default empty: the twin's own cameras
    /// (`magservo_sim::stereo::batmag_cameras`).
    pub file: String,
    /// The twin cameras' noise per colour channel, DN rms. Default 2.
    pub noise_dn: f64,
    /// The tracker searches each robot in a window this many pixels beyond its silhouette
    /// around its predicted image position; a robot not found there is searched in the whole
    /// frame. Default 12 (≈ 0.3 mm at 002's 27 µm per pixel).
    pub roi_margin_px: f64,
    /// Robot 1's and robot 2's colours, `"H1:H2,S1:S2,V1:V2"` (H in degrees, H1 > H2 wraps
    /// through 0°; S and V in 0–1), for the servo and `track-stereo`. Default: the twin's
    /// dyes, `"340:35,0.45:1,0.08:1"` (red-orange) and `"195:245,0.45:1,0.08:1"` (blue).
    pub hsv: [String; 2],
}

impl Default for Cameras {
    fn default() -> Self {
        Self {
            file: String::new(),
            noise_dn: 2.0,
            roi_margin_px: 12.0,
            hsv: crate::stereo_cmd::DEFAULT_HSV.map(String::from),
        }
    }
}

/// Largest number of coils a rig file may list.
pub const MAX_COILS: usize = 64;

impl MulticoilRig {
    /// The stereo cameras in the rig frame: `[cameras] file` (which must hold `[world]`),
    /// else the twin's own.
    pub fn stereo_cameras(&self) -> Result<[magservo_core::camera::Camera; 2]> {
        if self.cameras.file.is_empty() {
            return Ok(magservo_sim::stereo::batmag_cameras());
        }
        let path = self.dir.join(&self.cameras.file);
        let file = crate::stereo_cmd::StereoFile::load(&path)
            .with_context(|| format!("[cameras] file = {:?}", self.cameras.file))?;
        file.rig_cameras().with_context(|| {
            format!(
                "[cameras] file {}: it has no [world] pose, and the servo needs the cameras in \
                 the rig frame (calibrate stereo --world-image writes one)",
                path.display()
            )
        })
    }

    /// The robots' HSV ranges (`[cameras] hsv`); errors name the key.
    pub fn colour_ranges(&self) -> Result<[magservo_vision::colour::HsvRange; 2]> {
        let parse = |j: usize| {
            crate::stereo_cmd::parse_hsv_range(&self.cameras.hsv[j])
                .map_err(|e| anyhow::anyhow!("cameras.hsv[{j}] = {:?}: {e}", self.cameras.hsv[j]))
        };
        Ok([parse(0)?, parse(1)?])
    }

    /// Check every value; errors name the key.
    pub fn validate(&self) -> Result<()> {
        let c = &self.coils;
        pos("coils.current_limit_a", c.current_limit_a)?;
        check(
            (1..=MAX_COILS).contains(&c.directions_deg.len()),
            "coils.directions_deg",
            c.directions_deg.len(),
            &format!("coils: 1 to {MAX_COILS} are supported"),
        )?;
        for (k, d) in c.directions_deg.iter().enumerate() {
            check(
                d.iter().all(|v| v.is_finite()) && (-90.0..=90.0).contains(&d[1]),
                &format!("coils.directions_deg[{k}]"),
                format!("{d:?}"),
                "must be finite with the elevation within [-90, 90]",
            )?;
        }
        pos("coils.tip_distance_mm", c.tip_distance_mm)?;
        nonneg("coils.turns", c.turns)?;
        pos("coils.winding_diameters_mm[0]", c.winding_diameters_mm[0])?;
        check(
            c.winding_diameters_mm[1] > c.winding_diameters_mm[0]
                && c.winding_diameters_mm[1].is_finite(),
            "coils.winding_diameters_mm",
            format!("{:?}", c.winding_diameters_mm),
            "must be [inner, outer] with outer > inner",
        )?;
        pos("coils.winding_length_mm", c.winding_length_mm)?;
        nonneg("coils.winding_setback_mm", c.winding_setback_mm)?;
        pos("coils.core_diameter_mm", c.core_diameter_mm)?;
        pos("coils.core_length_mm", c.core_length_mm)?;
        nonneg(
            "coils.core_polarisation_t_per_a",
            c.core_polarisation_t_per_a,
        )?;
        nonneg("coils.core_saturation_t", c.core_saturation_t)?;
        let t = &self.teslameter;
        nonneg("teslameter.noise_mt", t.noise_mt)?;
        for (key, v) in [
            ("teslameter.offset_mt", t.offset_mt),
            ("teslameter.misalignment_deg", t.misalignment_deg),
        ] {
            check(
                v.iter().all(|x| x.is_finite()),
                key,
                format!("{v:?}"),
                "must be finite",
            )?;
        }
        for j in 0..2 {
            pos(&format!("robots.radius_um[{j}]"), self.robots.radius_um[j])?;
            pos(
                &format!("robots.susceptibility[{j}]"),
                self.robots.susceptibility[j],
            )?;
            pos(
                &format!("robots.density_kg_per_m3[{j}]"),
                self.robots.density_kg_per_m3[j],
            )?;
        }
        pos("medium.density_kg_per_m3", self.medium.density_kg_per_m3)?;
        pos("medium.viscosity_pa_s", self.medium.viscosity_pa_s)?;
        pos("workspace.half_side_mm", self.workspace.half_side_mm)?;
        let sv = &self.servo;
        check(
            sv.rate_hz.is_finite() && (0.1..=10_000.0).contains(&sv.rate_hz),
            "servo.rate_hz",
            sv.rate_hz,
            "must be from 0.1 to 10000",
        )?;
        pos("servo.bandwidth_hz", sv.bandwidth_hz)?;
        check(
            sv.bandwidth_hz < 0.25 * sv.rate_hz,
            "servo.bandwidth_hz",
            sv.bandwidth_hz,
            "must be below a quarter of servo.rate_hz (ωT < π/2)",
        )?;
        nonneg("servo.kd_over_drag", sv.kd_over_drag)?;
        nonneg("servo.integral_limit_weights", sv.integral_limit_weights)?;
        check(
            (0.0..1.0).contains(&sv.observer_pole),
            "servo.observer_pole",
            sv.observer_pole,
            "must be in [0, 1)",
        )?;
        nonneg("servo.tau_per_mm", sv.tau_per_mm)?;
        pos("servo.tau_min_s", sv.tau_min_s)?;
        check(
            sv.tau_max_s.is_finite() && sv.tau_max_s >= sv.tau_min_s,
            "servo.tau_max_s",
            sv.tau_max_s,
            "must be finite and >= servo.tau_min_s",
        )?;
        nonneg("servo.approach_s", sv.approach_s)?;
        check(
            sv.start_offset_mm
                .iter()
                .all(|v| v.is_finite() && v.abs() <= 10.0),
            "servo.start_offset_mm",
            format!("{:?}", sv.start_offset_mm),
            "must be finite, each within ±10 mm",
        )?;
        check(
            sv.latency_ms.is_finite()
                && sv.latency_ms >= 0.0
                && sv.latency_ms * 1e-3 * sv.rate_hz <= 1.0,
            "servo.latency_ms",
            sv.latency_ms,
            "must be from 0 to one tick (1000/servo.rate_hz)",
        )?;
        nonneg("servo.measurement_noise_um", sv.measurement_noise_um)?;
        check(
            self.cameras.noise_dn.is_finite() && (0.0..=100.0).contains(&self.cameras.noise_dn),
            "cameras.noise_dn",
            self.cameras.noise_dn,
            "must be from 0 to 100",
        )?;
        check(
            self.cameras.roi_margin_px.is_finite()
                && (2.0..=500.0).contains(&self.cameras.roi_margin_px),
            "cameras.roi_margin_px",
            self.cameras.roi_margin_px,
            "must be from 2 to 500",
        )?;
        self.colour_ranges()?;
        if let Some(t) = sv.coil_start_c {
            check(
                t.is_finite() && (-50.0..=200.0).contains(&t),
                "servo.coil_start_c",
                t,
                "must be from -50 to 200 °C",
            )?;
        }
        check(
            self.workspace.half_side_mm < c.tip_distance_mm,
            "workspace.half_side_mm",
            self.workspace.half_side_mm,
            "must be below coils.tip_distance_mm (the cores are outside the workspace)",
        )?;
        Ok(())
    }

    /// Number of robots (bodies).
    pub fn n_robots(&self) -> usize {
        self.robots.radius_um.len()
    }

    /// Number of coils.
    pub fn n_coils(&self) -> usize {
        self.coils.directions_deg.len()
    }

    /// Each coil's geometry for the twin.
    pub fn coil_geometry(&self) -> Vec<CoilGeometry> {
        let c = &self.coils;
        c.directions_deg
            .iter()
            .map(|[az, el]| {
                let (az, el) = (az.to_radians(), el.to_radians());
                let axis = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                CoilGeometry {
                    axis,
                    tip_distance_m: c.tip_distance_mm * 1e-3,
                    turns: c.turns,
                    winding_radii_m: (
                        0.5e-3 * c.winding_diameters_mm[0],
                        0.5e-3 * c.winding_diameters_mm[1],
                    ),
                    winding_length_m: c.winding_length_mm * 1e-3,
                    winding_setback_m: c.winding_setback_mm * 1e-3,
                    core_radius_m: 0.5e-3 * c.core_diameter_mm,
                    core_length_m: c.core_length_mm * 1e-3,
                    core_polarisation_t_per_a: c.core_polarisation_t_per_a,
                    core_saturation_t: (c.core_saturation_t > 0.0).then_some(c.core_saturation_t),
                }
            })
            .collect()
    }

    /// The twin's physical field.
    pub fn twin_field(&self) -> Result<MulticoilField> {
        MulticoilField::new(&self.coil_geometry()).context("multi-coil twin")
    }

    /// The twin: the physical field, the coil bank (water-cooled heating of 002 II.B, no
    /// supply noise, seeded) and the two robots at `positions_m`, in the 22 mm glass cube of
    /// 002 IV. Each sphere's field jet is reused within 25 µm ([`magservo_sim::multicoil::JetCache`]).
    pub fn twin(&self, positions_m: [Vector3<f64>; 2]) -> Result<MulticoilTwin> {
        let coils = TwinCoilBank::new(
            self.n_coils(),
            self.coils.current_limit_a,
            CoilThermal::batmag_cooled(),
            0.0,
            1,
        )
        .context("multi-coil twin")?;
        let spheres = (0..2).map(|j| self.sphere(j, positions_m[j])).collect();
        Ok(MulticoilTwin {
            field: self.twin_field()?,
            coils,
            spheres,
            fluid_density_kg_per_m3: self.medium.density_kg_per_m3,
            viscosity_pa_s: self.medium.viscosity_pa_s,
            container_half_m: 11e-3,
            substeps: 4,
            jets: magservo_sim::multicoil::JetCache::within(25e-6),
        })
    }

    /// Robot `j` (0 or 1) as the twin's sphere at `pos_m` (m).
    pub fn sphere(&self, j: usize, pos_m: Vector3<f64>) -> Sphere {
        Sphere {
            radius_m: self.robots.radius_um[j] * 1e-6,
            density_kg_per_m3: self.robots.density_kg_per_m3[j],
            chi: self.robots.susceptibility[j],
            pos_m,
        }
    }

    /// The twin teslameter's errors.
    pub fn teslameter_errors(&self) -> TeslameterErrors {
        let t = &self.teslameter;
        TeslameterErrors {
            noise_t: t.noise_mt * 1e-3,
            offset_t: Vector3::from(t.offset_mt) * 1e-3,
            misalignment_rad: Vector3::from(t.misalignment_deg).map(f64::to_radians),
        }
    }

    /// k_mag of robot `j` (0 or 1), A·m²/T (002:(10)).
    pub fn k_mag(&self, j: usize) -> f64 {
        k_mag(
            self.robots.radius_um[j] * 1e-6,
            self.robots.susceptibility[j],
        )
    }

    /// The path of `[field] model`, if set.
    pub fn field_model_path(&self) -> Option<PathBuf> {
        (!self.field.model.is_empty()).then(|| self.dir.join(&self.field.model))
    }

    /// The rig as a file in `dir` (a recording's `rig.toml`): the field model and the camera
    /// file by absolute path, the built-in rig's embedded field model written beside it.
    pub fn to_toml_in(&self, dir: &Path) -> Result<String> {
        let mut rig = self.clone();
        if self.built_in && self.field.model == SHIPPED_FIELD_MODEL {
            crate::csv_io::write_text(&dir.join(SHIPPED_FIELD_MODEL), SHIPPED_FIELD_MODEL_TEXT)?;
        } else if let Some(p) = self.field_model_path() {
            rig.field.model = std::path::absolute(&p)?.display().to_string();
        }
        if !self.cameras.file.is_empty() {
            let p = std::path::absolute(self.dir.join(&self.cameras.file))?;
            rig.cameras.file = p.display().to_string();
        }
        Ok(toml::to_string_pretty(&rig)?)
    }

    /// The rig's field model: `[field] model` (relative to the rig file), the embedded copy
    /// of the shipped model for the built-in rig, or `override_path` when given.
    pub fn field_model(&self, override_path: Option<&Path>) -> Result<HarmonicFieldModel> {
        let n = Some(self.n_coils());
        if let Some(p) = override_path {
            return load_field_model(p, n);
        }
        if self.built_in && self.field.model == SHIPPED_FIELD_MODEL {
            return parse_field_model(SHIPPED_FIELD_MODEL_TEXT, "built-in batmag.field.toml", n);
        }
        match self.field_model_path() {
            Some(p) => load_field_model(&p, n),
            None => bail!(
                "the rig has no field model: set [field] model to a `magservo calibrate field` output, or pass --field"
            ),
        }
    }
}

pub(crate) fn parse_field_model(
    text: &str,
    name: &str,
    n_coils: Option<usize>,
) -> Result<HarmonicFieldModel> {
    let file: FieldModelFile =
        toml::from_str(text).with_context(|| format!("field model {name}"))?;
    let model =
        HarmonicFieldModel::from_file(&file).with_context(|| format!("field model {name}"))?;
    if let Some(n) = n_coils {
        use magservo_actuation::multicoil::FieldModel;
        if model.n_coils() != n {
            bail!(
                "field model {name} has {} coils, the rig {n}",
                model.n_coils()
            );
        }
    }
    Ok(model)
}

/// Read a field model file (TOML, `calibrate field --out`), checked against `n_coils` when
/// given; errors name the file.
pub fn load_field_model(path: &Path, n_coils: Option<usize>) -> Result<HarmonicFieldModel> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading field model {}", path.display()))?;
    parse_field_model(&text, &path.display().to_string(), n_coils)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_twin_arrangement_and_valid() {
        let r = MulticoilRig::default();
        r.validate().expect("valid");
        let g = r.coil_geometry();
        for (a, b) in g.iter().zip(nine_coil_arrangement()) {
            assert!((a.axis - b).norm() < 1e-12);
        }
        let mut want = CoilGeometry::batmag(g[0].axis, BATMAG_TIP_DISTANCE_M);
        want.axis = g[0].axis;
        assert_eq!(g[0], want);
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut r = MulticoilRig::default();
        r.coils.directions_deg[3][1] = f64::NAN;
        let e = r.validate().expect_err("nan");
        assert!(e.to_string().contains("coils.directions_deg[3]"), "{e}");
        let mut r = MulticoilRig::default();
        r.workspace.half_side_mm = 50.0;
        assert!(r.validate().is_err());
        let mut r = MulticoilRig::default();
        r.robots.radius_um[1] = -1.0;
        let e = r.validate().expect_err("neg");
        assert!(e.to_string().contains("robots.radius_um[1]"), "{e}");
        let mut r = MulticoilRig::default();
        r.cameras.hsv[1] = "195:245,0.45:1".into();
        let e = r.validate().expect_err("two ranges");
        assert!(e.to_string().contains("cameras.hsv[1]"), "{e}");
        let mut r = MulticoilRig::default();
        r.cameras.hsv[0] = "340:35,0.9:0.45,0.08:1".into();
        let e = r.validate().expect_err("low > high");
        assert!(
            e.to_string().contains("cameras.hsv[0]") && e.to_string().contains("saturation"),
            "{e}"
        );
        assert_eq!(
            MulticoilRig::default().colour_ranges().expect("valid"),
            crate::stereo_cmd::default_ranges()
        );
    }
}
