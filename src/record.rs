//! `--record DIR`: `frames.tif` (multi-page 16-bit TIFF, every `frame_every`-th frame),
//! `ticks.csv` (every stage's output, every tick, flushed each tick so that a crash leaves a
//! readable file) and `rig.toml` (the resolved configuration, seed included).

use std::fs::File;
use std::path::Path;

use anyhow::{Context, Result};
use magservo_core::{ActuatorUnit, Frame, GroundTruth};
use magservo_datasets::tiff_stack::TiffStackWriter;

use crate::cells;
use crate::csv_io::CsvRows;
use crate::pipeline::TickRecord;

/// Column names of `ticks.csv` for the hexapole in current drive, in order (see
/// [`csv_header`]).
pub const CSV_HEADER: &str = "tick,t_s,\
ctrl_x_px,ctrl_y_px,ctrl_z_um,ctrl_quality,ref_x_px,ref_y_px,ref_z_um,ref_quality,\
pos_x_um,pos_y_um,pos_z_um,setpoint_x_um,setpoint_y_um,setpoint_z_um,\
force_x_pn,force_y_pn,force_z_pn,i1_a,i2_a,i3_a,i4_a,i5_a,i6_a,current_scale,\
true_x_um,true_y_um,true_z_um,drift_x_um,drift_y_um,drift_z_um,fault";

/// The coil columns of a tick log for a command of `n_coils` values in `unit`: `i1_a..` (currents,
/// A) or `v1_v..` (desired Hall voltages, V, flux drive).
pub fn coil_columns(n_coils: usize, unit: ActuatorUnit) -> impl Iterator<Item = String> {
    let (prefix, suffix) = match unit {
        ActuatorUnit::Amps => ("i", "a"),
        ActuatorUnit::HallVolts => ("v", "v"),
    };
    (1..=n_coils).map(move |k| format!("{prefix}{k}_{suffix}"))
}

/// Column names of the hexapole's `ticks.csv` for a command of `n_coils` values in `unit`: the
/// coil columns of [`coil_columns`], the scale column `current_scale` (A) or `command_scale`
/// (V). For 6 coils in A this is [`CSV_HEADER`]'s.
pub fn csv_columns(n_coils: usize, unit: ActuatorUnit) -> Vec<String> {
    let scale = match unit {
        ActuatorUnit::Amps => "current_scale",
        ActuatorUnit::HallVolts => "command_scale",
    };
    let mut cols = Vec::new();
    for c in CSV_HEADER.split(',') {
        match c {
            "i1_a" => cols.extend(coil_columns(n_coils, unit)),
            "i2_a" | "i3_a" | "i4_a" | "i5_a" | "i6_a" => {}
            "current_scale" => cols.push(scale.to_owned()),
            c => cols.push(c.to_owned()),
        }
    }
    cols
}

/// [`csv_columns`] as one header line (no newline).
pub fn csv_header(n_coils: usize, unit: ActuatorUnit) -> String {
    csv_columns(n_coils, unit).join(",")
}

/// One tick's cells of `ticks.csv` ([`csv_columns`]). Numbers are written in Rust's shortest
/// round-trip form, so a reader gets back the very `f64` (of the value in the column's unit);
/// empty cells: no estimate, no image (ideal measurement), no force or no truth. The fault is
/// its message, quoted by the CSV writer where it holds a comma, a quote or a line break.
pub fn tick_cells(rec: &TickRecord, truth: Option<&GroundTruth>) -> Vec<String> {
    let mut row = Vec::from(cells![rec.tick, rec.timestamp_s]);
    let empty = |row: &mut Vec<String>, n: usize| row.extend(std::iter::repeat_n(String::new(), n));
    match &rec.track {
        Some(t) => {
            match &t.observations {
                Some(obs) => {
                    for o in obs {
                        row.extend(cells![o.x_px, o.y_px, opt(o.z_m, 1e6), o.quality]);
                    }
                }
                // The ideal measurement sees no image: no pixel columns.
                None => empty(&mut row, 8),
            }
            let p = t.position.pos_m * 1e6;
            row.extend(cells![p.x, p.y, p.z]);
        }
        None => empty(&mut row, 11),
    }
    let tg = rec.control.setpoint_m * 1e6;
    row.extend(cells![tg.x, tg.y, tg.z]);
    match rec.control.force_m {
        Some(f) => row.extend(cells![f.x * 1e12, f.y * 1e12, f.z * 1e12]),
        None => empty(&mut row, 3),
    }
    row.extend(rec.command().values.iter().map(f64::to_string));
    row.push(rec.guard.scale.to_string());
    match truth {
        Some(t) if !t.pos_m.is_empty() => {
            let (p, d) = (t.pos_m[0] * 1e6, t.drift_m * 1e6);
            row.extend(cells![p.x, p.y, p.z, d.x, d.y, d.z]);
        }
        _ => empty(&mut row, 6),
    }
    row.push(rec.fault.clone().unwrap_or_default());
    row
}

/// The comment line of a recording's `rig.toml` that says which frames frames.tif holds:
/// `# record_frame_every = N` (every N-th tick's frame, ticks 0, N, 2N, ...). The recording's
/// other comment lines: `# seed = S`, `# task = hold`, `# seconds = T` (see `replay`).
pub const FRAME_EVERY_KEY: &str = "record_frame_every";

fn opt(v: Option<f64>, scale: f64) -> String {
    v.map(|x| format!("{}", x * scale)).unwrap_or_default()
}

/// Where a recording's frames go: the input of every N-th tick, as the rig's cameras gave it
/// (the hexapole's mono frame into a TIFF stack, [`TiffFrames`]; the multi-coil rig's stereo
/// pair as PNG files, `multicoil_servo::StereoPngFrames`).
pub trait FrameSink {
    /// One tick's camera input.
    type Input: ?Sized;
    /// Store `input`.
    fn push(&mut self, input: &Self::Input) -> Result<()>;
    /// Inputs stored so far.
    fn written(&self) -> usize;
}

/// A recording directory of any rig: `rig.toml` (opening with `# record_frame_every = N`, then
/// the caller's text), `ticks.csv` (the rig's columns, one row per tick, each flushed as it is
/// written, so a crash leaves a readable file) and every N-th tick's frames (ticks 0, N, 2N,
/// ...) through a [`FrameSink`]. Without frames it is the per-tick CSV alone (`servo --out`).
#[derive(Debug)]
pub struct Recording<S> {
    ticks: CsvRows<File>,
    frames: Option<S>,
    frame_every: u64,
}

impl<S: FrameSink> Recording<S> {
    /// Create `dir`, its `rig.toml` (`rig_toml` after the [`FRAME_EVERY_KEY`] comment) and
    /// `ticks.csv` with `columns`; `frames` then opens the frame sink in `dir` (None: no frames,
    /// as on the ideal measurement).
    pub fn create(
        dir: &Path,
        rig_toml: &str,
        frame_every: u64,
        columns: &[String],
        frames: impl FnOnce(&Path) -> Result<Option<S>>,
    ) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let frame_every = frame_every.max(1);
        let rig_toml = format!("# {FRAME_EVERY_KEY} = {frame_every}\n{rig_toml}");
        crate::csv_io::write_text(&dir.join("rig.toml"), &rig_toml)?;
        let ticks = Self::ticks_csv(&dir.join("ticks.csv"), columns)?;
        Ok(Self {
            ticks,
            frames: frames(dir)?,
            frame_every,
        })
    }

    /// The per-tick CSV alone, at `path`, with `columns`.
    pub fn csv_only(path: &Path, columns: &[String]) -> Result<Self> {
        Ok(Self {
            ticks: Self::ticks_csv(path, columns)?,
            frames: None,
            frame_every: 1,
        })
    }

    fn ticks_csv(path: &Path, columns: &[String]) -> Result<CsvRows<File>> {
        let f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        CsvRows::new(path, f, columns)
    }

    /// Record tick `tick`: its input through the frame sink (every N-th tick), then its `row`,
    /// flushed.
    pub fn push(&mut self, tick: u64, input: &S::Input, row: &[String]) -> Result<()> {
        if let Some(frames) = &mut self.frames {
            if tick.is_multiple_of(self.frame_every) {
                frames.push(input)?;
            }
        }
        self.ticks.push(row)
    }

    /// Frames (or frame sets) stored so far.
    pub fn frames_written(&self) -> usize {
        self.frames.as_ref().map_or(0, FrameSink::written)
    }
}

/// The hexapole's frames: a multi-page 16-bit TIFF, `frames.tif`.
#[derive(Debug)]
pub struct TiffFrames(TiffStackWriter);

impl FrameSink for TiffFrames {
    type Input = Frame;
    fn push(&mut self, frame: &Frame) -> Result<()> {
        // Ideal-measurement frames carry no pixels: nothing to store.
        if !frame.pixels.is_empty() {
            self.0.push(frame)?;
        }
        Ok(())
    }
    fn written(&self) -> usize {
        self.0.pages()
    }
}

/// The hexapole's recording: `frames.tif` and [`csv_columns`]' `ticks.csv`.
pub type Recorder = Recording<TiffFrames>;

impl Recording<TiffFrames> {
    /// Create the hexapole recording `dir` for a command of `n_coils` values in `unit`.
    pub fn hexapole(
        dir: &Path,
        rig_toml: &str,
        frame_every: u64,
        n_coils: usize,
        unit: ActuatorUnit,
    ) -> Result<Self> {
        Self::create(
            dir,
            rig_toml,
            frame_every,
            &csv_columns(n_coils, unit),
            |dir| {
                Ok(Some(TiffFrames(TiffStackWriter::create(
                    &dir.join("frames.tif"),
                )?)))
            },
        )
    }

    /// One run's recording of a multi-run task (grid and circles: one per allocation; indent:
    /// one per frequency) in `root/name`, or None without `--record`. `rig.toml` carries the
    /// seed and `what` (the run) as comments.
    pub fn for_run(
        root: Option<&Path>,
        name: &str,
        what: &str,
        rig: &crate::rig::Rig,
        seed: u64,
        frame_every: u64,
    ) -> Result<Option<Self>> {
        let Some(root) = root else {
            return Ok(None);
        };
        let toml = format!("# seed = {seed}\n# run: {what}\n{}", rig.to_toml()?);
        Self::hexapole(
            &root.join(name),
            &toml,
            frame_every,
            magservo_actuation::N_POLES,
            rig.command_unit(),
        )
        .map(Some)
    }

    /// The hexapole's per-tick CSV alone, at `path` (`servo --out` for hold and force-verify).
    pub fn hexapole_csv(path: &Path, n_coils: usize, unit: ActuatorUnit) -> Result<Self> {
        Self::csv_only(path, &csv_columns(n_coils, unit))
    }

    /// Record one hexapole tick: the frame (every N-th) and its row ([`tick_cells`]).
    pub fn push_tick(
        &mut self,
        frame: &Frame,
        rec: &TickRecord,
        truth: Option<&GroundTruth>,
    ) -> Result<()> {
        self.push(frame.index, frame, &tick_cells(rec, truth))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::ControlOutput;
    use magservo_actuation::guard::GuardOutput;
    use magservo_core::ActuatorCommand;
    use nalgebra::Vector3;

    #[test]
    fn a_fault_message_with_commas_quotes_and_lines_round_trips_through_ticks_csv() {
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("ticks.csv");
        let mut rec = Recorder::hexapole_csv(&path, 6, ActuatorUnit::Amps).expect("create");
        let fault = "tick 3: left the workspace: at (1, 2, 3) um, \"outside\"\nsecond line";
        let mut tick = TickRecord {
            tick: 3,
            timestamp_s: 0.5,
            track: None,
            control: ControlOutput {
                force_m: Some(Vector3::new(1e-12, -2e-12, 0.0)),
                setpoint_m: Vector3::new(0.0, 1e-6, 0.0),
                indent: None,
            },
            guard: GuardOutput {
                command: ActuatorCommand::zero(3, 6, ActuatorUnit::Amps),
                scale: 0.0,
            },
            fault: Some(fault.to_owned()),
        };
        let frame = Frame::new(3, 0.5, 1, 1, 16, vec![0]).expect("frame");
        rec.push_tick(&frame, &tick, None).expect("row");
        tick.tick = 4;
        tick.fault = None;
        rec.push_tick(&frame, &tick, None).expect("row");
        drop(rec);
        let t = crate::csv_io::read_text_table(&path).expect("read");
        assert_eq!(t.headers.join(","), CSV_HEADER);
        assert_eq!(t.rows.len(), 2);
        let c = t.column("fault").expect("fault column");
        assert_eq!(t.rows[0].1[c], fault);
        assert_eq!(t.rows[1].1[c], "");
        let f = t.column("force_y_pn").expect("force column");
        assert_eq!(t.rows[0].1[f].parse::<f64>().expect("number"), -2.0);
    }
}
