//! `--rerun FILE.rrd` (feature `rerun`): positions, target, currents and frames logged to a
//! saved rerun recording, on the timelines `tick` (sequence) and `time` (seconds).
//!
//! Entities, positions in µm: the hexapole's `workspace/{target,bead,true_bead}_um`,
//! `position_um/{x,y,z}`, `target_um/{x,y,z}`, `indent/*` and `camera/frame` (mono); the
//! multi-coil rig's, per robot j, `workspace/robotj/{path,measured,true}_um` and
//! `robotj/{path,measured,true}_um/{x,y,z}`, `robotj/force_un/{x,y,z}` (µN), `coils/hottest_c`
//! and `camera/left`, `camera/right` (RGB); both rigs' coil commands as `currents_a/I1..`
//! (or `hall_v/V1..` in flux drive), one scalar per coil of the command.

use std::path::Path;

use anyhow::{Context, Result};
use magservo_core::{ActuatorCommand, ActuatorUnit, CameraImage, Frame, Pixels};
use magservo_core::{GroundTruth, TruthSource};
use magservo_sim::TwinHandle;
use nalgebra::Vector3;
use rerun::{ColorModel, RecordingStream, RecordingStreamBuilder};

use crate::pipeline::TickRecord;

/// One robot's tick for [`RerunLogger::log_robots`]; `None` where it has none.
#[derive(Debug, Clone, Copy, Default)]
pub struct RobotLog {
    /// Radius, m (drawn at this size).
    pub radius_m: f64,
    /// The preset path's point, m.
    pub path_m: Option<Vector3<f64>>,
    /// The tracker's (or ideal) measurement, m.
    pub measured_m: Option<Vector3<f64>>,
    /// The twin's true position at the exposure, m.
    pub true_m: Option<Vector3<f64>>,
    /// The force requested, N.
    pub force_n: Option<Vector3<f64>>,
}

/// Logs a run to a `.rrd` file.
#[derive(Debug)]
pub struct RerunLogger {
    rec: RecordingStream,
    frame_every: u64,
}

fn pt(v: &Vector3<f64>) -> [f32; 3] {
    [(v.x * 1e6) as f32, (v.y * 1e6) as f32, (v.z * 1e6) as f32]
}

impl RerunLogger {
    /// Create the recording file.
    pub fn create(path: &Path, frame_every: u64) -> Result<Self> {
        let rec = RecordingStreamBuilder::new("magservo_servo")
            .save(path)
            .with_context(|| format!("creating rerun recording {}", path.display()))?;
        Ok(Self {
            rec,
            frame_every: frame_every.max(1),
        })
    }

    /// Put the next entries at tick `tick`, time `t_s` (s).
    fn at(&self, tick: u64, t_s: f64) {
        self.rec.set_time_sequence("tick", tick as i64);
        self.rec.set_duration_secs("time", t_s);
    }

    /// `entity/x`, `entity/y`, `entity/z`: `v` in µm.
    fn axes_um(&self, entity: &str, v: &Vector3<f64>) -> Result<()> {
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            self.rec.log(
                format!("{entity}/{axis}"),
                &rerun::Scalars::new([v[k] * 1e6]),
            )?;
        }
        Ok(())
    }

    /// The coil command, one scalar per coil in its unit.
    fn command(&self, cmd: &ActuatorCommand) -> Result<()> {
        let (entity, symbol) = match cmd.unit {
            ActuatorUnit::Amps => ("currents_a", "I"),
            ActuatorUnit::HallVolts => ("hall_v", "V"),
        };
        for (i, c) in cmd.values.iter().enumerate() {
            self.rec.log(
                format!("{entity}/{symbol}{}", i + 1),
                &rerun::Scalars::new([*c]),
            )?;
        }
        Ok(())
    }

    /// A mono 16-bit image of `width`×`height` at `entity`.
    fn mono(&self, entity: &str, width: usize, height: usize, pixels: &[u16]) -> Result<()> {
        let size = [width as u32, height as u32];
        self.rec.log(
            entity,
            &rerun::Image::from_elements(pixels, size, ColorModel::L),
        )?;
        Ok(())
    }

    /// A camera image (mono 16-bit or RGB 8-bit) at `entity`.
    fn image(&self, entity: &str, img: &CameraImage) -> Result<()> {
        match &img.pixels {
            Pixels::Mono16(p) => self.mono(entity, img.width, img.height, p),
            Pixels::Rgb8(p) => {
                let size = [img.width as u32, img.height as u32];
                self.rec.log(
                    entity,
                    &rerun::Image::from_elements(p, size, ColorModel::RGB),
                )?;
                Ok(())
            }
        }
    }

    /// Log one multi-coil tick: each robot's path point, measurement, truth (m) and force
    /// (N), the coil command, the hottest coil (°C) and, every N-th tick, both cameras'
    /// frames.
    pub fn log_robots(
        &mut self,
        tick: u64,
        t_s: f64,
        robots: &[RobotLog],
        cmd: &ActuatorCommand,
        hottest_c: Option<f64>,
        frames: Option<&[CameraImage; 2]>,
    ) -> Result<()> {
        self.at(tick, t_s);
        for (j, r) in robots.iter().enumerate() {
            let name = format!("robot{}", j + 1);
            let radius_um = (r.radius_m * 1e6) as f32;
            for (what, v, radius) in [
                ("path", r.path_m, 0.2 * radius_um),
                ("measured", r.measured_m, radius_um),
                ("true", r.true_m, radius_um),
            ] {
                if let Some(v) = v {
                    self.rec.log(
                        format!("workspace/{name}/{what}_um"),
                        &rerun::Points3D::new([pt(&v)]).with_radii([radius]),
                    )?;
                    self.axes_um(&format!("{name}/{what}_um"), &v)?;
                }
            }
            if let Some(f) = r.force_n {
                // µN: the axes helper scales by 1e6.
                self.axes_um(&format!("{name}/force_un"), &f)?;
            }
        }
        self.command(cmd)?;
        if let Some(c) = hottest_c {
            self.rec.log("coils/hottest_c", &rerun::Scalars::new([c]))?;
        }
        if let Some([left, right]) = frames {
            if tick.is_multiple_of(self.frame_every) {
                self.image("camera/left", left)?;
                self.image("camera/right", right)?;
            }
        }
        Ok(())
    }

    /// Log one hexapole tick (positions in µm, currents in A).
    pub fn log(
        &mut self,
        frame: &Frame,
        rec: &TickRecord,
        truth: Option<&GroundTruth>,
    ) -> Result<()> {
        self.at(rec.tick, rec.timestamp_s);
        let r = &self.rec;
        let target_m = &rec.control.setpoint_m;
        r.log(
            "workspace/target_um",
            &rerun::Points3D::new([pt(target_m)]).with_radii([0.02]),
        )?;
        if let Some(t) = &rec.track {
            let p = t.position.pos_m;
            r.log(
                "workspace/bead_um",
                &rerun::Points3D::new([pt(&p)]).with_radii([0.01]),
            )?;
            self.axes_um("position_um", &p)?;
            self.axes_um("target_um", target_m)?;
        }
        if let Some(t) = truth {
            r.log(
                "workspace/true_bead_um",
                &rerun::Points3D::new(t.pos_m.iter().map(pt)).with_radii([0.01]),
            )?;
        }
        self.command(rec.command())?;
        if let Some(ind) = &rec.control.indent {
            let st = &ind.step;
            for (name, v) in [
                ("indent/f_id_pn", st.f_id_n * 1e12),
                ("indent/f_d_pn", st.f_d_n * 1e12),
                ("indent/f_e_hat_pn", st.f_e_hat_n * 1e12),
                ("indent/a_hat_m_per_n", st.a_hat_m_per_n),
                ("indent/dq_m_nm", st.dq_m * 1e9),
            ] {
                r.log(name, &rerun::Scalars::new([v]))?;
            }
        }
        // Ideal-measurement frames carry no pixels.
        if frame.index.is_multiple_of(self.frame_every) && !frame.pixels.is_empty() {
            self.mono("camera/frame", frame.width, frame.height, &frame.pixels)?;
        }
        Ok(())
    }

    /// The recording of one run of a multi-run task: `run.rrd` + `1hz` → `run-1hz.rrd`.
    pub fn path_for(base: &Path, label: &str) -> std::path::PathBuf {
        let stem = base
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        base.with_file_name(format!("{stem}-{label}.rrd"))
    }

    /// Flush everything to the file.
    pub fn finish(self) -> Result<()> {
        self.rec
            .flush_blocking()
            .context("flushing the rerun recording")?;
        Ok(())
    }
}

/// The recording of one run of a multi-run task (`run.rrd` + label → `run-label.rrd`), each
/// frame logged with the twin's truth at its capture tick.
#[derive(Debug)]
pub struct TwinRunLog {
    log: RerunLogger,
    handle: TwinHandle,
}

impl TwinRunLog {
    /// Create `base`'s recording for run `label` of the twin behind `handle`.
    pub fn create(base: &Path, label: &str, frame_every: u64, handle: &TwinHandle) -> Result<Self> {
        Ok(Self {
            log: RerunLogger::create(&RerunLogger::path_for(base, label), frame_every)?,
            handle: handle.clone(),
        })
    }

    /// Log one tick.
    pub fn log(&mut self, frame: &Frame, rec: &TickRecord) -> Result<()> {
        let truth = self.handle.ground_truth(frame);
        self.log.log(frame, rec, truth.as_ref())
    }

    /// Flush everything to the file.
    pub fn finish(self) -> Result<()> {
        self.log.finish()
    }
}
