//! `--rerun FILE.rrd` (feature `rerun`): positions, target, currents and frames logged to a
//! saved rerun recording, on the timelines `tick` (sequence) and `time` (seconds).

use std::path::Path;

use anyhow::{Context, Result};
use magservo_core::Frame;
use magservo_core::{GroundTruth, TruthSource};
use magservo_sim::TwinHandle;
use nalgebra::Vector3;
use rerun::{ColorModel, RecordingStream, RecordingStreamBuilder};

use crate::pipeline::TickRecord;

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

    /// Log one tick (positions in µm, currents in A).
    pub fn log(
        &mut self,
        frame: &Frame,
        rec: &TickRecord,
        truth: Option<&GroundTruth>,
    ) -> Result<()> {
        let r = &self.rec;
        let target_m = &rec.control.setpoint_m;
        r.set_time_sequence("tick", rec.tick as i64);
        r.set_duration_secs("time", rec.timestamp_s);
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
            for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                r.log(
                    format!("position_um/{axis}"),
                    &rerun::Scalars::new([p[k] * 1e6]),
                )?;
                r.log(
                    format!("target_um/{axis}"),
                    &rerun::Scalars::new([target_m[k] * 1e6]),
                )?;
            }
        }
        if let Some(t) = truth {
            r.log(
                "workspace/true_bead_um",
                &rerun::Points3D::new(t.pos_m.iter().map(pt)).with_radii([0.01]),
            )?;
        }
        let cmd = rec.command();
        let (entity, symbol) = match cmd.unit {
            magservo_core::ActuatorUnit::Amps => ("currents_a", "I"),
            magservo_core::ActuatorUnit::HallVolts => ("hall_v", "V"),
        };
        for (i, c) in cmd.values.iter().enumerate() {
            r.log(
                format!("{entity}/{symbol}{}", i + 1),
                &rerun::Scalars::new([*c]),
            )?;
        }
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
            r.log(
                "camera/frame",
                &rerun::Image::from_elements(
                    &frame.pixels,
                    [frame.width as u32, frame.height as u32],
                    ColorModel::L,
                ),
            )?;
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
