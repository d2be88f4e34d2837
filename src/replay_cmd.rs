//! `magservo replay`: recorded frames through the very pipeline that runs live (DESIGN's second
//! use), lock-step and open loop: frames → dual-bead tracker → drift compensation → controller
//! → allocator → guard → a driver that only keeps the command (no plant: the frames are what
//! happened). The rows are `ticks.csv`'s ([`crate::record::tick_cells`]).
//!
//! * A `servo --record` directory: its frames.tif with its ticks.csv's tick numbers and time
//!   stamps, its rig.toml (or `--rig`). The replayed rows are compared with the recorded ones
//!   column by column (largest absolute difference, cells empty in one only); with every frame
//!   recorded and the recorded rig they are the same, bit for bit. The recorded truth columns
//!   (twin recordings) are carried into the replayed rows.
//! * An image sequence (TIFF stack, folder of images, video with `opencv`): frame k is tick k,
//!   at k/rate; the rig says where to look for the beads, and the first frame's bead search
//!   refines that.
//!
//! Deliberate limit: the controller runs once per replayed frame. A recording that kept every
//! N-th frame (N > 1) is replayed at those ticks only, so the set-point ramp advances once per
//! frame and commands differ from the recorded ones; positions are the tracker's on those
//! frames.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use magservo_core::{
    ActuatorCommand, ActuatorUnit, CoilDriver, DriverError, Frame, FrameSource, SourceError,
};
use magservo_datasets::tiff_stack::TiffStackSource;
use magservo_vision::zlut::ZLut;

use crate::csv_io::TextTable;
use crate::pipeline::{control_stage, tracker_at, tracker_with, TickRecord, TrackStage};
use crate::record::{csv_columns, tick_cells, FRAME_EVERY_KEY};
use crate::rig::Rig;
use crate::runtime::{run_lockstep, Ending};

/// Options of `magservo replay`.
#[derive(Debug, Clone, PartialEq, Args)]
#[command(mut_arg("rig", |a| a.help(
    "Rig file (TOML): another rig for the recording (changed gains, allocation or limits: what \
     would the controller have commanded). Default: the recording's rig.toml; for an image \
     sequence, the built-in hexapole rig.")))]
pub struct ReplayArgs {
    /// A `servo --record` directory (frames.tif, ticks.csv, rig.toml), or an image sequence:
    /// a multi-page TIFF, a folder of .png/.tif images, or a video (feature `opencv`).
    pub input: PathBuf,
    /// `--rig`: another rig for the recording.
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// z look-up table (`calibrate zlut --out`) for the tracker. Default: the rig twin's own
    /// table, calibrated from its rendered z-stack as `servo` does (right for twin
    /// recordings; give the rig's own table for real images).
    #[arg(long, value_name = "LUT.csv")]
    pub lut: Option<PathBuf>,
    /// Write the replayed rows (the columns of a recording's ticks.csv).
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Log the replay to a rerun recording FILE.rrd (feature `rerun`).
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun: Option<PathBuf>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// frames.tif holds every N-th tick's frame (for a recording whose rig.toml does not say;
    /// `servo --record` writes `# record_frame_every = N` there).
    #[arg(long, value_name = "N")]
    pub frame_every: Option<u64>,
}

/// Largest difference of one column between the replayed and the recorded rows.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ColumnDiff {
    /// Largest |replayed − recorded| over the ticks both have, in the column's unit.
    pub max_abs_diff: f64,
    /// The tick of that difference.
    pub at_tick: Option<u64>,
    /// Ticks where one cell is empty (or text differs) and the other is not.
    pub mismatched_cells: u64,
    /// Ticks compared.
    pub compared: u64,
}

impl ColumnDiff {
    /// True when every compared cell was the same text (the same `f64`, bit for bit).
    pub fn identical(&self) -> bool {
        self.max_abs_diff == 0.0 && self.mismatched_cells == 0
    }
}

/// The outcome of a replay.
#[derive(Debug, Clone)]
pub struct ReplaySummary {
    /// The printed report.
    pub report: String,
    /// True when the replay ran to the end of its frames without a fault.
    pub exit_ok: bool,
    /// How it ended.
    pub ending: Ending,
    /// Ticks replayed.
    pub ticks: u64,
    /// Per column of ticks.csv (recording replays): the difference to the recording.
    pub diffs: BTreeMap<String, ColumnDiff>,
    /// Cells that differ in text between replayed and recorded rows (0: bit for bit).
    pub cells_differing: u64,
    /// The summary as one JSON object (`--json`).
    pub json: serde_json::Value,
}

/// The `# key = value` comment lines at the top of a recording's rig.toml.
pub fn recording_comments(text: &str) -> HashMap<String, String> {
    text.lines()
        .map_while(|l| l.trim().strip_prefix('#'))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
        .collect()
}

/// The open-loop "driver" of a replay: checks and keeps each command (there is no plant).
#[derive(Debug)]
pub struct NoPlant {
    /// The last command applied (zeros after a safe stop).
    pub last: ActuatorCommand,
    /// Per-coil limit, in the command's unit.
    pub limit: f64,
}

impl NoPlant {
    /// A driver of `n` coils in `unit` with the per-coil `limit`, at zero.
    pub fn new(n: usize, unit: ActuatorUnit, limit: f64) -> Self {
        Self {
            last: ActuatorCommand::zero(0, n, unit),
            limit,
        }
    }
}

impl CoilDriver for NoPlant {
    fn n_coils(&self) -> usize {
        self.last.values.len()
    }
    fn unit(&self) -> ActuatorUnit {
        self.last.unit
    }
    fn apply(&mut self, command: &ActuatorCommand) -> Result<(), DriverError> {
        let checked = if command.len() != self.last.len() {
            Err(DriverError::CoilCount {
                expected: self.last.len(),
                got: command.len(),
            })
        } else if command.unit != self.last.unit {
            Err(DriverError::Unit {
                expected: self.last.unit,
                got: command.unit,
            })
        } else {
            ActuatorCommand::new(
                command.tick,
                command.values.clone(),
                command.unit,
                self.limit,
            )
            .map_err(DriverError::from)
        };
        match checked {
            Ok(c) => {
                self.last = c;
                Ok(())
            }
            Err(e) => {
                self.safe_stop();
                Err(e)
            }
        }
    }
    fn safe_stop(&mut self) {
        self.last.values.fill(0.0);
    }
}

/// The frames of a recording, stamped with their ticks.csv tick and time.
struct RecordingFrames {
    stack: TiffStackSource,
    path: PathBuf,
    /// (tick, t_s) of each page, in order.
    stamps: Vec<(u64, f64)>,
    next: usize,
}

impl FrameSource for RecordingFrames {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let Some(&(tick, t_s)) = self.stamps.get(self.next) else {
            return Ok(None);
        };
        let page = self.next;
        self.next += 1;
        match self.stack.next_page() {
            Ok(Some((_, Ok(mut f)))) => {
                (f.index, f.timestamp_s) = (tick, t_s);
                Ok(Some(f))
            }
            Ok(Some((_, Err(e)))) => Err(SourceError::CorruptFrame {
                index: tick,
                reason: format!("{} page {page}: {e}", self.path.display()),
            }),
            Ok(None) => Ok(None),
            Err(e) => Err(SourceError::Failed(format!(
                "{} page {page}: {e}",
                self.path.display()
            ))),
        }
    }
}

/// The frames of a plain image sequence: frame k is tick k at k·dt; unreadable frames and
/// frames of another size than the first are skipped (named on stderr).
struct SequenceFrames {
    input: crate::track_cmd::Input,
    dt_s: f64,
    first: Option<Frame>,
    size: Option<(usize, usize)>,
}

impl SequenceFrames {
    fn read(&mut self) -> Result<Option<Frame>, SourceError> {
        loop {
            let (i, item) = match self.input.next() {
                Ok(Some(v)) => v,
                Ok(None) => return Ok(None),
                Err(e) => return Err(SourceError::Failed(format!("{e:#}"))),
            };
            match item {
                Ok(mut f) => {
                    let size = (f.width, f.height);
                    if *self.size.get_or_insert(size) != size {
                        eprintln!(
                            "frame {i}: skipped: {}x{} differs from the first frame's {:?}",
                            size.0, size.1, self.size
                        );
                        continue;
                    }
                    (f.index, f.timestamp_s) = (i as u64, i as f64 * self.dt_s);
                    return Ok(Some(f));
                }
                Err(e) => eprintln!("frame {i}: skipped: {e}"),
            }
        }
    }
}

impl FrameSource for SequenceFrames {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        match self.first.take() {
            Some(f) => Ok(Some(f)),
            None => self.read(),
        }
    }
}

/// What a replay runs on.
struct Plan {
    rig: Rig,
    rig_path: Option<PathBuf>,
    source: Box<dyn FrameSource + Send>,
    /// Recording replays: the recorded rows and the page count.
    recorded: Option<(TextTable, usize)>,
    /// Where the tracker first looks (control, reference), px; None: where the rig says.
    start_px: Option<((f64, f64), (f64, f64))>,
    frame_every: u64,
    /// Recording: task and seconds (force-verify's feed-forward).
    task: String,
    seconds: Option<f64>,
    notes: Vec<String>,
}

fn is_recording(p: &Path) -> bool {
    p.is_dir() && p.join("ticks.csv").is_file()
}

fn plan_recording(a: &ReplayArgs) -> Result<Plan> {
    let dir = &a.input;
    let rig_file = dir.join("rig.toml");
    let text = std::fs::read_to_string(&rig_file)
        .with_context(|| format!("reading {}", rig_file.display()))?;
    let info = recording_comments(&text);
    let rig_path = a.rig.file.clone().unwrap_or(rig_file.clone());
    let rig = crate::rig::load_hexapole(Some(&rig_path))?;
    let task = info.get("task").cloned().unwrap_or_else(|| "hold".into());
    if !matches!(task.as_str(), "hold" | "force-verify") {
        bail!(
            "{}: a recording of task {task}; replay runs hold and force-verify recordings \
             (the other tasks' schedules and contact states are not replayed)",
            rig_file.display()
        );
    }
    let seconds = match info.get("seconds") {
        Some(s) => Some(
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0)
                .with_context(|| {
                    format!(
                        "{}: `# seconds = {s}` is not a positive number",
                        rig_file.display()
                    )
                })?,
        ),
        None => None,
    };
    let ticks_path = dir.join("ticks.csv");
    let table = crate::csv_io::read_text_table(&ticks_path)?;
    let (Some(c_tick), Some(c_t)) = (table.column("tick"), table.column("t_s")) else {
        bail!(
            "{}: no tick and t_s columns (header: {})",
            ticks_path.display(),
            table.headers.join(",")
        );
    };
    let mut all = Vec::with_capacity(table.rows.len());
    for (line, row) in &table.rows {
        let tick: u64 = row[c_tick].parse().with_context(|| {
            format!(
                "{} line {line}, column tick: {:?}",
                ticks_path.display(),
                row[c_tick]
            )
        })?;
        let t: f64 = row[c_t]
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .with_context(|| {
                format!(
                    "{} line {line}, column t_s: {:?}",
                    ticks_path.display(),
                    row[c_t]
                )
            })?;
        all.push((tick, t));
    }
    let frames_path = dir.join("frames.tif");
    // A TIFF header and no page: a run with the ideal measurement.
    let no_pages = std::fs::metadata(&frames_path).is_ok_and(|m| m.len() <= 8);
    let pages = if no_pages {
        0
    } else {
        TiffStackSource::count_pages(&frames_path)
            .with_context(|| format!("opening {}", frames_path.display()))?
    };
    if pages == 0 {
        bail!(
            "{}: no frames (a run with the ideal measurement records none): nothing to replay",
            frames_path.display()
        );
    }
    let stack = TiffStackSource::open(&frames_path, 0.0)
        .with_context(|| format!("opening {}", frames_path.display()))?;
    let frame_every = match (a.frame_every, info.get(FRAME_EVERY_KEY)) {
        (Some(n), _) => n,
        (None, Some(v)) => v
            .parse()
            .with_context(|| format!("{}: `# {FRAME_EVERY_KEY} = {v}`", rig_file.display()))?,
        (None, None) if pages == all.len() => 1,
        (None, None) => bail!(
            "{} does not say which ticks' frames frames.tif holds ({pages} pages, {} ticks): \
             give --frame-every N",
            rig_file.display(),
            all.len()
        ),
    };
    if frame_every == 0 {
        bail!("--frame-every 0: must be 1 or more");
    }
    let mut stamps: Vec<(u64, f64)> = all
        .into_iter()
        .filter(|(t, _)| t.is_multiple_of(frame_every))
        .collect();
    let mut notes = Vec::new();
    if stamps.len() != pages {
        notes.push(format!(
            "frames.tif has {pages} pages and ticks.csv {} ticks that keep a frame: the first {} are paired",
            stamps.len(),
            stamps.len().min(pages)
        ));
    }
    stamps.truncate(pages);
    if frame_every > 1 {
        notes.push(format!(
            "frames.tif keeps every {frame_every}-th frame: the controller runs once per replayed \
             frame, so its ramp and commands are not the recorded ones"
        ));
    }
    Ok(Plan {
        rig,
        rig_path: Some(rig_path),
        source: Box::new(RecordingFrames {
            stack,
            path: frames_path,
            stamps,
            next: 0,
        }),
        recorded: Some((table, pages)),
        start_px: None,
        frame_every,
        task,
        seconds,
        notes,
    })
}

fn plan_sequence(a: &ReplayArgs) -> Result<Plan> {
    if a.frame_every.is_some() {
        bail!("--frame-every is for a recording directory; an image sequence is replayed frame by frame");
    }
    let rig = crate::rig::load_hexapole(a.rig.file.as_deref())?;
    let input = crate::track_cmd::Input::open(&a.input)?;
    let mut src = SequenceFrames {
        input,
        dt_s: rig.dt_s(),
        first: None,
        size: None,
    };
    let Some(first) = src
        .read()
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.input.display()))?
    else {
        bail!("{}: no readable frames", a.input.display());
    };
    // The rig says where the beads are; the first frame's bead search finds them there.
    let radius_px = rig.probe.radius_um * 1e-6 / rig.optics().sample_pixel_m();
    let found = magservo_vision::register::find_beads(&first, radius_px.max(4.0), 16);
    let near = |p: (f64, f64)| {
        found
            .iter()
            .copied()
            .min_by(|a, b| {
                let d = |q: &(f64, f64)| (q.0 - p.0).hypot(q.1 - p.1);
                d(a).total_cmp(&d(b))
            })
            .filter(|q| (q.0 - p.0).hypot(q.1 - p.1) <= 4.0 * radius_px.max(4.0))
            .unwrap_or(p)
    };
    let control = near(rig.bead_px(&rig.start_m()));
    let reference = near(rig.bead_px(&rig.reference_m()));
    let notes = vec![format!(
        "image sequence: frame k is tick k at k/{} s; control bead first at ({:.1}, {:.1}) px, \
         reference at ({:.1}, {:.1}) px",
        rig.loop_.rate_hz, control.0, control.1, reference.0, reference.1
    )];
    src.first = Some(first);
    Ok(Plan {
        rig,
        rig_path: a.rig.file.clone(),
        source: Box::new(src),
        recorded: None,
        start_px: Some((control, reference)),
        frame_every: 1,
        task: "hold".into(),
        seconds: None,
        notes,
    })
}

/// The truth columns of ticks.csv, in order, just before the last (`fault`).
const TRUTH_COLUMNS: [&str; 6] = [
    "true_x_um",
    "true_y_um",
    "true_z_um",
    "drift_x_um",
    "drift_y_um",
    "drift_z_um",
];

/// `row` (a [`tick_cells`] row without truth) with its truth cells set to `cells`.
fn splice_truth(mut row: Vec<String>, cells: &[String]) -> Vec<String> {
    let n = row.len();
    if n > TRUTH_COLUMNS.len() {
        let at = n - 1 - TRUTH_COLUMNS.len();
        row[at..at + cells.len()].clone_from_slice(cells);
    }
    row
}

/// A row's recorded truth cells ([`TRUTH_COLUMNS`], µm) as the twin's [`GroundTruth`].
#[cfg(feature = "rerun")]
fn truth_of(cells: &[String], tick: u64) -> Option<magservo_core::GroundTruth> {
    use nalgebra::Vector3;
    let v: Vec<f64> = cells
        .iter()
        .map(|c| c.parse::<f64>().ok())
        .collect::<Option<_>>()?;
    Some(magservo_core::GroundTruth {
        tick,
        pos_m: vec![Vector3::new(v[0], v[1], v[2]) * 1e-6],
        drift_m: Vector3::new(v[3], v[4], v[5]) * 1e-6,
    })
}

/// Compare replayed rows (`header`, rows by tick) with the recorded table, column by column.
pub fn compare(
    header: &[String],
    replayed: &[(u64, Vec<String>)],
    recorded: &TextTable,
) -> (BTreeMap<String, ColumnDiff>, u64) {
    let c_tick = recorded.column("tick");
    let by_tick: HashMap<u64, &Vec<String>> = recorded
        .rows
        .iter()
        .filter_map(|(_, r)| Some((r[c_tick?].parse().ok()?, r)))
        .collect();
    let mut diffs: BTreeMap<String, ColumnDiff> = BTreeMap::new();
    let mut differing = 0;
    for (tick, row) in replayed {
        let Some(rec) = by_tick.get(tick) else {
            continue;
        };
        for (k, name) in header.iter().enumerate() {
            let Some(j) = recorded.column(name) else {
                continue;
            };
            let (a, b) = (row.get(k).map_or("", String::as_str), rec[j].as_str());
            let d = diffs.entry(name.clone()).or_default();
            d.compared += 1;
            if a == b {
                continue;
            }
            differing += 1;
            match (a.parse::<f64>(), b.parse::<f64>()) {
                (Ok(x), Ok(y)) => {
                    let e = (x - y).abs();
                    if e > d.max_abs_diff || d.at_tick.is_none() {
                        d.max_abs_diff = d.max_abs_diff.max(e);
                        d.at_tick = Some(*tick);
                    }
                }
                _ => d.mismatched_cells += 1,
            }
        }
    }
    (diffs, differing)
}

/// Run `magservo replay`.
pub fn run(a: &ReplayArgs) -> Result<ReplaySummary> {
    #[cfg(not(feature = "rerun"))]
    if a.rerun.is_some() {
        bail!(
            "--rerun needs magservo built with the `rerun` feature (cargo build --features rerun)"
        );
    }
    let recording = is_recording(&a.input);
    if let Some(out) = &a.out {
        let mut inputs: Vec<PathBuf> = vec![a.input.clone()];
        if recording {
            inputs.push(a.input.join("ticks.csv"));
        }
        inputs.extend(a.rig.file.clone());
        inputs.extend(a.lut.clone());
        let refs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
        crate::csv_io::refuse_overwrite(out, &refs)?;
    }
    let plan = if recording {
        plan_recording(a)?
    } else {
        plan_sequence(a)?
    };
    let Plan {
        rig,
        rig_path,
        mut source,
        recorded,
        start_px,
        frame_every,
        task,
        seconds,
        notes,
    } = plan;
    rig.validate()?;
    let (lut, lut_what) = match &a.lut {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            let lut = ZLut::from_csv(&text).with_context(|| format!("{}", p.display()))?;
            (lut, p.display().to_string())
        }
        None => {
            let (lut, _) = crate::pipeline::twin_lut(&rig, 1)?;
            (lut, "the rig twin's (from its rendered z-stack)".to_owned())
        }
    };
    let tracker = match start_px {
        Some((c, r)) => tracker_at(&rig, lut, c, r),
        None => tracker_with(&rig, lut),
    };
    let mut estimator = TrackStage { tracker };
    let mut control = control_stage(&rig)?;
    let dt = rig.dt_s();
    if task == "force-verify" {
        let Some(s) = seconds else {
            bail!("a force-verify recording whose rig.toml has no `# seconds = T`: its phases are unknown");
        };
        let phase_ticks = (s / dt).round() as u64;
        control.controller.reference.feedforward = crate::servo_cmd::phase_feedforward(
            &crate::servo_cmd::FORCE_VERIFY_PHASES,
            phase_ticks,
            dt,
        );
    }
    let (n, unit) = (control.guard.n_coils(), control.guard.unit());
    let header = csv_columns(n, unit);
    let mut out_csv = match &a.out {
        Some(p) => {
            let w = crate::csv_io::Partial::create(p)?;
            Some(crate::csv_io::CsvRows::new(p, w, &header)?)
        }
        None => None,
    };
    #[cfg(feature = "rerun")]
    let mut rr = match &a.rerun {
        Some(p) => Some(crate::rerun_log::RerunLogger::create(p, 1)?),
        None => None,
    };
    let truth_cells: HashMap<u64, Vec<String>> = match &recorded {
        Some((t, _)) => {
            let c = t.column("tick");
            let cols: Option<Vec<usize>> = TRUTH_COLUMNS.iter().map(|n| t.column(n)).collect();
            t.rows
                .iter()
                .filter_map(|(_, r)| {
                    let tick: u64 = r[c?].parse().ok()?;
                    Some((tick, cols.as_ref()?.iter().map(|&k| r[k].clone()).collect()))
                })
                .collect()
        }
        None => HashMap::new(),
    };
    let total = recorded.as_ref().map_or(0, |(_, pages)| *pages as u64);
    let mut progress = crate::progress::Progress::new("replay", total, "frames");
    let mut rows: Vec<(u64, Vec<String>)> = Vec::new();
    let mut done = 0;
    let mut sink = |frame: &Frame, rec: &TickRecord| -> Result<()> {
        done += 1;
        progress.set(done);
        // The recorded truth cells as they were written (a µm → m → µm round trip would
        // change their last digit).
        let row = match truth_cells.get(&rec.tick) {
            Some(cells) => splice_truth(tick_cells(rec, None), cells),
            None => tick_cells(rec, None),
        };
        if let Some(o) = out_csv.as_mut() {
            // Flushed per row: a crash leaves every replayed row in FILE.partial.
            o.push(&row)?;
        }
        #[cfg(feature = "rerun")]
        if let Some(r) = rr.as_mut() {
            let truth = truth_cells
                .get(&rec.tick)
                .and_then(|c| truth_of(c, rec.tick));
            r.log(frame, rec, truth.as_ref())?;
        }
        #[cfg(not(feature = "rerun"))]
        let _ = frame;
        rows.push((rec.tick, row));
        Ok(())
    };
    let limit = match unit {
        ActuatorUnit::Amps => rig.actuator.max_current_a,
        ActuatorUnit::HallVolts => rig.actuator.hall_limit_v,
    };
    let mut driver = NoPlant::new(n, unit, limit);
    let started = std::time::Instant::now();
    let ending = run_lockstep(
        source.as_mut(),
        &mut driver,
        &mut estimator,
        &mut control,
        u64::MAX,
        &mut sink,
    )?;
    let wall = started.elapsed();
    drop(progress);
    if let Some(o) = out_csv.take() {
        o.into_inner()?.finish()?;
    }
    #[cfg(feature = "rerun")]
    if let Some(r) = rr.take() {
        r.finish()?;
    }
    let ticks = rows.len() as u64;
    let mut out = String::new();
    writeln!(
        out,
        "magservo replay: {} ({}), rig {}, lock-step open loop (no plant)",
        a.input.display(),
        if recording {
            "servo recording"
        } else {
            "image sequence"
        },
        rig_path
            .as_ref()
            .map_or("built-in hexapole".to_owned(), |p| p.display().to_string())
    )?;
    writeln!(out, "z look-up table: {lut_what}")?;
    for n in &notes {
        writeln!(out, "note: {n}")?;
    }
    writeln!(
        out,
        "{ticks} frames replayed in {:.2} s ({:.0} frames/s)",
        wall.as_secs_f64(),
        ticks as f64 / wall.as_secs_f64().max(1e-9)
    )?;
    let (diffs, differing) = match &recorded {
        Some((table, _)) => compare(&header, &rows, table),
        None => (BTreeMap::new(), 0),
    };
    if let Some((table, _)) = &recorded {
        let compared = diffs.get("tick").map_or(0, |d| d.compared);
        writeln!(
            out,
            "\nagainst the recording ({} rows, {compared} compared, frames every {frame_every} ticks):",
            table.rows.len()
        )?;
        let missing: Vec<&str> = table
            .headers
            .iter()
            .filter(|h| !diffs.contains_key(h.as_str()))
            .map(String::as_str)
            .collect();
        if differing == 0 && compared > 0 {
            writeln!(
                out,
                "every cell of the {} shared columns is identical (bit for bit)",
                diffs.len()
            )?;
        } else {
            writeln!(
                out,
                "{:<14} {:>14} {:>8} {:>10}",
                "column", "max_abs_diff", "at_tick", "mismatched"
            )?;
            let mut same = 0;
            for (name, d) in &diffs {
                if d.identical() {
                    same += 1;
                    continue;
                }
                writeln!(
                    out,
                    "{name:<14} {:>14.6e} {:>8} {:>10}",
                    d.max_abs_diff,
                    d.at_tick.map_or("-".into(), |t| t.to_string()),
                    d.mismatched_cells
                )?;
            }
            writeln!(
                out,
                "{differing} cells differ; the other {same} columns are identical"
            )?;
        }
        if !missing.is_empty() {
            writeln!(
                out,
                "columns of the recording the replay does not have: {}",
                missing.join(",")
            )?;
        }
    }
    match &ending {
        Ending::Completed | Ending::EndOfStream => writeln!(out, "replay completed")?,
        Ending::Fault(f) => writeln!(out, "SAFE STOP: {f}")?,
    }
    if let Some(p) = &a.out {
        writeln!(out, "wrote {ticks} rows to {}", p.display())?;
    }
    let exit_ok = !matches!(ending, Ending::Fault(_));
    let json = serde_json::json!({
        "input": a.input.display().to_string(),
        "recording": recording,
        "rig": rig_path.as_ref().map(|p| p.display().to_string()),
        "lut": lut_what,
        "ticks": ticks,
        "frame_every": frame_every,
        "ending": format!("{ending:?}"),
        "completed": exit_ok,
        "cells_differing": differing,
        "columns": diffs,
        "notes": notes,
    });
    Ok(ReplaySummary {
        report: out,
        exit_ok,
        ending,
        ticks,
        diffs,
        cells_differing: differing,
        json,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cells;

    #[test]
    fn recording_comments_are_read_until_the_first_key() {
        let c = recording_comments(
            "# record_frame_every = 4\n# seed = 7\n#task=hold\nx = 1\n# late = 2\n",
        );
        assert_eq!(c.get("record_frame_every").map(String::as_str), Some("4"));
        assert_eq!(c.get("seed").map(String::as_str), Some("7"));
        assert_eq!(c.get("task").map(String::as_str), Some("hold"));
        assert!(!c.contains_key("late"));
    }

    #[test]
    fn comparison_finds_the_largest_difference_and_empty_cells() {
        let recorded = TextTable {
            headers: vec!["tick".into(), "a".into(), "b".into()],
            rows: vec![
                (2, vec!["0".into(), "1.5".into(), "".into()]),
                (3, vec!["1".into(), "2".into(), "x".into()]),
            ],
        };
        let replayed = vec![
            (0, Vec::from(cells!["0", "1.5", ""])),
            (1, Vec::from(cells!["1", "2.25", "y"])),
        ];
        let (d, n) = compare(&cells!["tick", "a", "b"], &replayed, &recorded);
        assert_eq!(n, 2);
        assert!(d["tick"].identical());
        assert_eq!((d["a"].max_abs_diff, d["a"].at_tick), (0.25, Some(1)));
        assert_eq!(d["b"].mismatched_cells, 1);
        assert_eq!(d["a"].compared, 2);
    }

    #[test]
    fn the_open_loop_driver_refuses_what_no_coil_could_take() {
        let mut d = NoPlant::new(6, ActuatorUnit::Amps, 1.0);
        let ok = ActuatorCommand::zero(3, 6, ActuatorUnit::Amps);
        let ok = ActuatorCommand {
            values: vec![0.5; 6],
            ..ok
        };
        d.apply(&ok).unwrap();
        assert_eq!(d.last.values, vec![0.5; 6]);
        let mut bad = ok.clone();
        bad.values[2] = f64::NAN;
        assert!(d.apply(&bad).is_err());
        assert_eq!(d.last.values, vec![0.0; 6]);
        let volts = ActuatorCommand::zero(4, 6, ActuatorUnit::HallVolts);
        assert!(d.apply(&volts).is_err());
        let over = ActuatorCommand {
            values: vec![1.5; 6],
            ..ok
        };
        assert!(d.apply(&over).is_err());
        assert!(d
            .apply(&ActuatorCommand::zero(5, 5, ActuatorUnit::Amps))
            .is_err());
    }
}
