//! `--record DIR`: `frames.tif` (multi-page 16-bit TIFF, every `frame_every`-th frame),
//! `ticks.csv` (every stage's output, every tick, flushed each tick so that a crash leaves a
//! readable file) and `rig.toml` (the resolved configuration, seed included).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use magservo_core::{ActuatorUnit, Frame, GroundTruth};
use magservo_datasets::tiff_stack::TiffStackWriter;

use crate::pipeline::TickRecord;

/// Column names of `ticks.csv` for the hexapole in current drive, in order (see
/// [`csv_header`]).
pub const CSV_HEADER: &str = "tick,t_s,\
ctrl_x_px,ctrl_y_px,ctrl_z_um,ctrl_quality,ref_x_px,ref_y_px,ref_z_um,ref_quality,\
pos_x_um,pos_y_um,pos_z_um,setpoint_x_um,setpoint_y_um,setpoint_z_um,\
force_x_pn,force_y_pn,force_z_pn,i1_a,i2_a,i3_a,i4_a,i5_a,i6_a,current_scale,\
true_x_um,true_y_um,true_z_um,drift_x_um,drift_y_um,drift_z_um,fault";

/// Column names of `ticks.csv` for a command of `n_coils` values in `unit`: the coil columns
/// are `i1_a..` (currents, A) or `v1_v..` (desired Hall voltages, V, flux drive), the scale
/// column `current_scale` or `command_scale`. For 6 coils in A this is [`CSV_HEADER`].
pub fn csv_header(n_coils: usize, unit: ActuatorUnit) -> String {
    let (head, tail) = CSV_HEADER
        .split_once(",i1_a,i2_a,i3_a,i4_a,i5_a,i6_a,current_scale,")
        .expect("CSV_HEADER has the coil columns");
    let (prefix, suffix, scale) = match unit {
        ActuatorUnit::Amps => ("i", "a", "current_scale"),
        ActuatorUnit::HallVolts => ("v", "v", "command_scale"),
    };
    let coils: String = (1..=n_coils)
        .map(|k| format!(",{prefix}{k}_{suffix}"))
        .collect();
    format!("{head}{coils},{scale},{tail}")
}

/// One tick's row of `ticks.csv` ([`csv_header`]'s columns, no newline). Numbers are written
/// in Rust's shortest round-trip form, so a reader gets back the very `f64` (of the value in
/// the column's unit); empty cells: no estimate, no image (ideal measurement), no force or no
/// truth.
pub fn tick_row(rec: &TickRecord, truth: Option<&GroundTruth>) -> String {
    let mut row = format!("{},{}", rec.tick, rec.timestamp_s);
    match &rec.track {
        Some(t) => {
            match &t.observations {
                Some(obs) => {
                    for o in obs {
                        row += &format!(",{},{},{},{}", o.x_px, o.y_px, opt(o.z_m, 1e6), o.quality);
                    }
                }
                // The ideal measurement sees no image: no pixel columns.
                None => row += &",".repeat(8),
            }
            let p = t.position.pos_m * 1e6;
            row += &format!(",{},{},{}", p.x, p.y, p.z);
        }
        None => row += &",".repeat(11),
    }
    let tg = rec.control.setpoint_m * 1e6;
    row += &format!(",{},{},{}", tg.x, tg.y, tg.z);
    match rec.control.force_m {
        Some(f) => row += &format!(",{},{},{}", f.x * 1e12, f.y * 1e12, f.z * 1e12),
        None => row += ",,,",
    }
    for c in &rec.command().values {
        row += &format!(",{c}");
    }
    row += &format!(",{}", rec.guard.scale);
    match truth {
        Some(t) if !t.pos_m.is_empty() => {
            let (p, d) = (t.pos_m[0] * 1e6, t.drift_m * 1e6);
            row += &format!(",{},{},{},{},{},{}", p.x, p.y, p.z, d.x, d.y, d.z);
        }
        _ => row += ",,,,,,",
    }
    let fault = rec
        .fault
        .as_deref()
        .unwrap_or("")
        .replace([',', '"', '\n'], ";");
    row + "," + &fault
}

/// The comment line of a recording's `rig.toml` that says which frames frames.tif holds:
/// `# record_frame_every = N` (every N-th tick's frame, ticks 0, N, 2N, ...). The recording's
/// other comment lines: `# seed = S`, `# task = hold`, `# seconds = T` (see `replay`).
pub const FRAME_EVERY_KEY: &str = "record_frame_every";

/// Writes a recording directory.
#[derive(Debug)]
pub struct Recorder {
    /// Where ticks.csv goes (for error messages).
    csv_path: PathBuf,
    csv: BufWriter<File>,
    /// None: the per-tick CSV alone (`servo --out`).
    frames: Option<TiffStackWriter>,
    frame_every: u64,
}

fn opt(v: Option<f64>, scale: f64) -> String {
    v.map(|x| format!("{}", x * scale)).unwrap_or_default()
}

impl Recorder {
    /// Create `dir` and its files; `rig_toml` is written as `rig.toml` after the
    /// [`FRAME_EVERY_KEY`] comment; the coil columns are
    /// for `n_coils` values in `unit` ([`csv_header`]).
    pub fn create(
        dir: &Path,
        rig_toml: &str,
        frame_every: u64,
        n_coils: usize,
        unit: ActuatorUnit,
    ) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let frame_every = frame_every.max(1);
        let rig_toml = format!("# {FRAME_EVERY_KEY} = {frame_every}\n{rig_toml}");
        std::fs::write(dir.join("rig.toml"), rig_toml)
            .with_context(|| format!("writing {}/rig.toml", dir.display()))?;
        let csv_path = dir.join("ticks.csv");
        let mut csv = BufWriter::new(
            File::create(&csv_path).with_context(|| format!("creating {}", csv_path.display()))?,
        );
        writeln!(csv, "{}", csv_header(n_coils, unit))
            .and_then(|_| csv.flush())
            .with_context(|| format!("writing {}", csv_path.display()))?;
        let frames = TiffStackWriter::create(&dir.join("frames.tif"))?;
        Ok(Self {
            csv_path,
            csv,
            frames: Some(frames),
            frame_every,
        })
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
        Self::create(
            &root.join(name),
            &toml,
            frame_every,
            magservo_actuation::N_POLES,
            rig.command_unit(),
        )
        .map(Some)
    }

    /// The per-tick CSV alone, at `path` (`servo --out` for hold and force-verify); the same
    /// columns as a recording's ticks.csv.
    pub fn csv_only(path: &Path, n_coils: usize, unit: ActuatorUnit) -> Result<Self> {
        let mut csv = BufWriter::new(
            File::create(path).with_context(|| format!("creating {}", path.display()))?,
        );
        writeln!(csv, "{}", csv_header(n_coils, unit))
            .and_then(|_| csv.flush())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self {
            csv_path: path.to_path_buf(),
            csv,
            frames: None,
            frame_every: 1,
        })
    }

    /// Record one tick: the frame into frames.tif (every `frame_every`-th), its row
    /// ([`tick_row`]) into the CSV, flushed.
    pub fn push(
        &mut self,
        frame: &Frame,
        rec: &TickRecord,
        truth: Option<&GroundTruth>,
    ) -> Result<()> {
        // Ideal-measurement frames carry no pixels: nothing to store.
        if let Some(frames) = &mut self.frames {
            if frame.index.is_multiple_of(self.frame_every) && !frame.pixels.is_empty() {
                frames.push(frame)?;
            }
        }
        self.push_row(&tick_row(rec, truth))
    }

    /// Append one CSV row (without its newline), flushed.
    pub fn push_row(&mut self, row: &str) -> Result<()> {
        writeln!(self.csv, "{row}")
            .with_context(|| format!("writing {}", self.csv_path.display()))?;
        self.csv
            .flush()
            .with_context(|| format!("writing {}", self.csv_path.display()))?;
        Ok(())
    }

    /// Frames written to the TIFF stack.
    pub fn frames_written(&self) -> usize {
        self.frames.as_ref().map_or(0, |f| f.pages())
    }
}
