//! `magservo track`: beads followed through an image sequence (001 II.B–C), and the image
//! sequence reader that `track` and `replay` share.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use magservo_core::Frame;
use magservo_datasets::tiff_stack::TiffStackSource;
use magservo_vision::locate::{locate_xy_own, Localization, Localizer, LocateFailure};
use magservo_vision::register::{find_beads, Bins};
use magservo_vision::tracker::keep_or_redo;
use magservo_vision::zlut::ZLut;

/// Options of `magservo track`.
#[derive(Debug, Clone, Args)]
pub struct TrackArgs {
    /// Input: a multi-page TIFF (8 or 16 bit), a folder of PNG/TIFF frames, or (feature
    /// `opencv`) a video file.
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// z look-up table from `calibrate zlut` (without it z_um stays empty).
    #[arg(long, value_name = "LUT")]
    pub lut: Option<PathBuf>,
    /// Region of one bead, px: column, row, width, height (repeat for several beads). Without
    /// any, the strongest bead of the first frame is found automatically.
    #[arg(long, value_name = "X,Y,W,H", value_parser = parse_roi)]
    pub roi: Vec<Roi>,
    /// Region of the reference bead (stuck to the coverslip): its position is subtracted from
    /// every bead's (drift compensation, 001 II.C) in the x_rel_px, y_rel_px, z_rel_um columns.
    #[arg(long, value_name = "X,Y,W,H", value_parser = parse_roi)]
    pub reference_roi: Option<Roi>,
    /// Without a table: radius of the registered disc, px.
    #[arg(long, value_name = "PX", default_value_t = 30.0)]
    pub radius_px: f64,
    /// Lowest fit quality (R², 0 to 1) written as a position: a fit below it is redone from
    /// scratch in the same frame (bead search, z over the whole table), and if still below,
    /// its row has an empty position with the quality kept. Default: the rig's 0.9.
    #[arg(long, value_name = "Q", default_value_t = 0.9)]
    pub min_quality: f64,
    /// A tracked fit that ends farther than this from where it started (the previous frame's
    /// position), px, is redone from scratch in the same frame.
    #[arg(long, value_name = "PX", default_value_t = 4.0)]
    pub max_jump_px: f64,
    /// Most registration passes per frame, 1 to 50 (a shot-noise-weighted step under 0.05 px
    /// ends it).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=50))]
    pub passes: u64,
    /// Output CSV: frame,bead,x_px,y_px,z_um,quality,x_rel_px,y_rel_px,z_rel_um.
    #[arg(long, value_name = "positions.csv")]
    pub out: PathBuf,
}

/// A rectangle of the frame, px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Roi {
    /// First column.
    pub x: usize,
    /// First row.
    pub y: usize,
    /// Width.
    pub w: usize,
    /// Height.
    pub h: usize,
}

pub(crate) fn parse_roi(s: &str) -> Result<Roi, String> {
    let v: Vec<usize> = s
        .split(',')
        .map(|p| p.trim().parse::<usize>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, w, h]
            if *w >= 8 && *h >= 8 && x.checked_add(*w).is_some() && y.checked_add(*h).is_some() =>
        {
            Ok(Roi {
                x: *x,
                y: *y,
                w: *w,
                h: *h,
            })
        }
        [_, _, w, h] if *w >= 8 && *h >= 8 => Err(format!("{s:?}: x + w or y + h overflows")),
        _ => Err(format!("expected x,y,w,h with w, h >= 8, got {s:?}")),
    }
}

impl Roi {
    pub(crate) fn check(&self, frame: &Frame, what: &str) -> Result<()> {
        let inside =
            |a: usize, len: usize, size: usize| a.checked_add(len).is_some_and(|e| e <= size);
        if !inside(self.x, self.w, frame.width) || !inside(self.y, self.h, frame.height) {
            bail!(
                "{what} {},{},{},{} leaves the {}x{} frame",
                self.x,
                self.y,
                self.w,
                self.h,
                frame.width,
                frame.height
            );
        }
        Ok(())
    }

    pub(crate) fn crop(&self, f: &Frame) -> Frame {
        let mut pixels = Vec::with_capacity(self.w * self.h);
        for r in self.y..self.y + self.h {
            pixels
                .extend_from_slice(&f.pixels[r * f.width + self.x..r * f.width + self.x + self.w]);
        }
        Frame {
            index: f.index,
            timestamp_s: f.timestamp_s,
            width: self.w,
            height: self.h,
            bit_depth: f.bit_depth,
            pixels,
        }
    }

    pub(crate) fn centre(&self) -> (f64, f64) {
        (
            self.x as f64 + (self.w as f64 - 1.0) / 2.0,
            self.y as f64 + (self.h as f64 - 1.0) / 2.0,
        )
    }
}

/// The strongest bead in `roi` of `frame` (the ROI's centre when none stands out), frame px.
pub(crate) fn find_in(frame: &Frame, roi: Option<Roi>) -> (f64, f64) {
    match roi {
        Some(r) => {
            let crop = r.crop(frame);
            let radius = (r.w.min(r.h) as f64 / 8.0).clamp(4.0, 16.0);
            find_beads(&crop, radius, 1)
                .first()
                .map(|&(x, y)| (x + r.x as f64, y + r.y as f64))
                .unwrap_or_else(|| r.centre())
        }
        None => find_beads(frame, 12.0, 1).first().copied().unwrap_or((
            (frame.width as f64 - 1.0) / 2.0,
            (frame.height as f64 - 1.0) / 2.0,
        )),
    }
}

/// Frames of a `track` or `replay` input, one at a time; a corrupt frame is an `Err` item
/// with its index.
pub(crate) enum Input {
    Tiff(Box<TiffStackSource>),
    Folder(Vec<PathBuf>, usize),
    #[cfg(feature = "opencv")]
    Video(magservo_datasets::video::VideoSource),
}

impl Input {
    pub(crate) fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            let files = magservo_datasets::folder::image_files(path)?;
            if files.is_empty() {
                bail!("{}: no .png/.tif/.tiff files", path.display());
            }
            return Ok(Input::Folder(files, 0));
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .unwrap_or_default();
        if matches!(ext.as_str(), "tif" | "tiff") {
            return Ok(Input::Tiff(Box::new(TiffStackSource::open(path, 0.0)?)));
        }
        #[cfg(feature = "opencv")]
        {
            Ok(Input::Video(
                magservo_datasets::video::VideoSource::open_file(path)?,
            ))
        }
        #[cfg(not(feature = "opencv"))]
        bail!(
            "{}: not a TIFF stack or a folder; videos need the `opencv` feature \
             (cargo run --features opencv -- track ...)",
            path.display()
        )
    }

    /// Next item: (frame index, frame or the reason it is unreadable); None at the end.
    pub(crate) fn next(&mut self) -> Result<Option<(usize, Result<Frame, String>)>> {
        match self {
            Input::Tiff(t) => Ok(t
                .next_page()?
                .map(|(i, r)| (i, r.map_err(|e| e.to_string())))),
            Input::Folder(files, k) => {
                let Some(p) = files.get(*k).cloned() else {
                    return Ok(None);
                };
                let i = *k;
                *k += 1;
                Ok(Some((
                    i,
                    magservo_datasets::folder::read_image(&p, i as u64).map_err(|e| e.to_string()),
                )))
            }
            #[cfg(feature = "opencv")]
            Input::Video(v) => {
                use magservo_core::FrameSource;
                match v.next_frame() {
                    Ok(Some(f)) => Ok(Some((f.index as usize, Ok(f)))),
                    Ok(None) => Ok(None),
                    Err(e) => Err(anyhow::anyhow!("{e}")),
                }
            }
        }
    }

    fn len(&self) -> Option<usize> {
        match self {
            Input::Folder(f, _) => Some(f.len()),
            _ => None,
        }
    }
}

/// (x px, y px, z m, quality) of one bead in one frame.
type Located = (f64, f64, Option<f64>, f64);

/// One bead's row of a frame: a position, or none (lost, or a fit below `--min-quality`,
/// whose quality is kept).
enum Row {
    At(Located),
    Empty(f64),
}

/// The columns of `track --out`, a [`TrackRow`] per bead and frame.
const TRACK_COLUMNS: [&str; 9] = [
    "frame", "bead", "x_px", "y_px", "z_um", "quality", "x_rel_px", "y_rel_px", "z_rel_um",
];

/// One row of `track --out` ([`TRACK_COLUMNS`]; `None`: an empty cell). The bead is its index
/// or `ref` (the reference bead); the `_rel` columns are the bead minus the reference.
#[derive(serde::Serialize)]
struct TrackRow {
    frame: usize,
    bead: String,
    x_px: Option<f64>,
    y_px: Option<f64>,
    z_um: Option<f64>,
    quality: f64,
    x_rel_px: Option<f64>,
    y_rel_px: Option<f64>,
    z_rel_um: Option<f64>,
}

/// One bead being tracked.
struct Track {
    roi: Option<Roi>,
    pos: Option<(f64, f64)>,
    z: Option<f64>,
    fit: Option<(f64, f64)>,
}

/// Run `track`; returns the summary.
pub fn run_track(a: &TrackArgs) -> Result<String> {
    crate::csv_io::refuse_overwrite(
        &a.out,
        &[a.input.as_path()]
            .into_iter()
            .chain(a.lut.as_deref())
            .collect::<Vec<_>>(),
    )?;
    let own_bins =
        Bins::for_radius(a.radius_px, 0.5).map_err(|e| anyhow::anyhow!("--radius-px: {e}"))?;
    let lut = match &a.lut {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
            Some(ZLut::from_csv(&text).with_context(|| format!("{}", p.display()))?)
        }
        None => None,
    };
    // The table's z step, m (a tracked z that moves more than two of them is rechecked).
    let lut_step_m = lut.as_ref().map_or(f64::INFINITY, ZLut::mean_step_m);
    let localizer = lut.map(|l| {
        let mut loc = Localizer::new(l);
        loc.passes = a.passes as usize;
        loc
    });
    let scratch = localizer.clone().map(|mut l| {
        l.passes = 3 * a.passes as usize;
        l
    });
    let mut input = Input::open(&a.input)?;
    let mut tracks: Vec<Track> = if a.roi.is_empty() {
        vec![Track {
            roi: None,
            pos: None,
            z: None,
            fit: None,
        }]
    } else {
        a.roi
            .iter()
            .map(|&r| Track {
                roi: Some(r),
                pos: None,
                z: None,
                fit: None,
            })
            .collect()
    };
    let n_beads = tracks.len();
    if let Some(r) = a.reference_roi {
        tracks.push(Track {
            roi: Some(r),
            pos: None,
            z: None,
            fit: None,
        });
    }
    let partial = crate::csv_io::Partial::create(&a.out)?;
    let mut out = crate::csv_io::CsvRows::new(&a.out, partial, &TRACK_COLUMNS)?;
    let total = input.len();
    let mut progress = crate::progress::Progress::new("track", total.unwrap_or(0) as u64, "frames");
    let start = std::time::Instant::now();
    let (mut frames, mut corrupt, mut lost) = (0usize, Vec::new(), 0usize);
    let mut first_size: Option<(usize, usize)> = None;
    let mut broken = None;
    loop {
        let (i, item) = match input.next() {
            Ok(Some(v)) => v,
            Ok(None) => break,
            Err(e) => {
                // The page chain is broken: nothing further is readable, the rows so far are.
                broken = Some(e);
                break;
            }
        };
        let frame = match item {
            Ok(f) => f,
            Err(e) => {
                eprintln!("frame {i}: skipped: {e}");
                corrupt.push(i);
                continue;
            }
        };
        let size = (frame.width, frame.height);
        if let Some(s0) = first_size {
            if s0 != size {
                eprintln!(
                    "frame {i}: skipped: {}x{} differs from the first frame's {}x{}",
                    size.0, size.1, s0.0, s0.1
                );
                corrupt.push(i);
                continue;
            }
        } else {
            for (k, t) in tracks.iter().enumerate() {
                if let Some(r) = t.roi {
                    r.check(
                        &frame,
                        if k < n_beads {
                            "--roi"
                        } else {
                            "--reference-roi"
                        },
                    )?;
                }
            }
            first_size = Some(size);
        }
        frames += 1;
        let mut results: Vec<Row> = Vec::with_capacity(tracks.len());
        for (k, t) in tracks.iter_mut().enumerate() {
            // A tracked start (the previous frame's x-y-z and fit) is tried first; one that
            // fails, fits below --min-quality, ends far from where it started (more than
            // --max-jump-px, or more than a pixel) or moved z by more than two table steps is
            // redone from scratch in the same frame (a bead search, then the bead's own
            // profile and, with a table, z seeded over the whole of it with three times the
            // passes), and the better fit of the two is kept (`keep_or_redo`).
            let search = || {
                let (sx, sy) = find_in(&frame, t.roi);
                match &localizer {
                    Some(loc) => locate_xy_own(&frame, sx, sy, loc.lut().bins(), 3)
                        .map_or((sx, sy), |(x, y, _)| (x, y)),
                    None => (sx, sy),
                }
            };
            let own = |x0: f64, y0: f64| {
                locate_xy_own(&frame, x0, y0, own_bins, a.passes as usize).map(|(x, y, q)| {
                    Localization {
                        x_px: x,
                        y_px: y,
                        z_m: None,
                        quality: q,
                        last_step_px: f64::NAN,
                        fit: None,
                    }
                })
            };
            let ((x0, y0), r) = keep_or_redo(
                t.pos,
                t.z,
                lut_step_m,
                a.min_quality,
                a.max_jump_px.min(1.0),
                |x0, y0| match &localizer {
                    Some(loc) => loc.locate_tracked(&frame, x0, y0, t.z, t.fit),
                    None => own(x0, y0),
                },
                || {
                    let (sx, sy) = search();
                    let r = match &scratch {
                        Some(loc) => loc.locate_tracked(&frame, sx, sy, None, None),
                        None => own(sx, sy),
                    };
                    ((sx, sy), r)
                },
            );
            let r = r.map(|l| ((l.x_px, l.y_px, l.z_m, l.quality), l.fit));
            match r {
                Ok((v, fit)) if v.3 >= a.min_quality => {
                    t.pos = Some((v.0, v.1));
                    t.z = v.2;
                    t.fit = fit;
                    results.push(Row::At(v));
                }
                other => {
                    let why = match &other {
                        Err(LocateFailure::Outside) => format!(
                            "its {:.0} px disc around ({x0:.1}, {y0:.1}) leaves the {}x{} frame; \
                             a table built with a smaller `calibrate zlut --radius-px` (or \
                             `--radius-px` without a table) tracks closer to the edge",
                            match &localizer {
                                Some(l) => l.lut().bins().r_max_px(),
                                None => own_bins.r_max_px(),
                            },
                            frame.width,
                            frame.height
                        ),
                        Err(LocateFailure::NoFit) => "no registration fit".to_string(),
                        Ok((v, _)) => format!(
                            "fit quality {:.3} below --min-quality {}",
                            v.3, a.min_quality
                        ),
                    };
                    eprintln!("frame {i}: bead {k} lost ({why}); searching again next frame");
                    t.pos = None;
                    t.z = None;
                    t.fit = None;
                    lost += 1;
                    results.push(Row::Empty(match other {
                        Ok((v, _)) => v.3,
                        Err(_) => 0.0,
                    }));
                }
            }
        }
        let reference = match (a.reference_roi.is_some(), results.last()) {
            (true, Some(Row::At(v))) => Some(*v),
            _ => None,
        };
        for (k, r) in results.iter().enumerate() {
            let id = if k < n_beads {
                k.to_string()
            } else {
                "ref".into()
            };
            let row = match *r {
                Row::At((x, y, z, q)) => {
                    let rel = match (reference, k < n_beads) {
                        (Some((rx, ry, rz, _)), true) => (
                            Some(x - rx),
                            Some(y - ry),
                            z.zip(rz).map(|(z, rz)| (z - rz) * 1e6),
                        ),
                        _ => (None, None, None),
                    };
                    TrackRow {
                        frame: i,
                        bead: id,
                        x_px: Some(x),
                        y_px: Some(y),
                        z_um: z.map(|z| z * 1e6),
                        quality: q,
                        x_rel_px: rel.0,
                        y_rel_px: rel.1,
                        z_rel_um: rel.2,
                    }
                }
                Row::Empty(q) => TrackRow {
                    frame: i,
                    bead: id,
                    x_px: None,
                    y_px: None,
                    z_um: None,
                    quality: q,
                    x_rel_px: None,
                    y_rel_px: None,
                    z_rel_um: None,
                },
            };
            out.serialize(row)?;
        }
        // Flushed per frame: a crash mid-run leaves every finished frame on disk.
        out.flush()?;
        progress.set(i as u64 + 1);
    }
    drop(progress);
    let secs = start.elapsed().as_secs_f64();
    let mut s = format!(
        "tracked {} bead(s){} in {frames} frames of {} -> {} ({:.0} frames/s)\n",
        n_beads,
        if a.reference_roi.is_some() {
            " and the reference bead"
        } else {
            ""
        },
        a.input.display(),
        a.out.display(),
        frames as f64 / secs.max(1e-9)
    );
    if !corrupt.is_empty() {
        writeln!(
            s,
            "skipped {} unreadable frame(s): {:?}",
            corrupt.len(),
            corrupt
        )?;
    }
    if lost > 0 {
        writeln!(
            s,
            "{lost} bead-frame(s) lost (empty rows; see the messages above)"
        )?;
    }
    if localizer.is_none() {
        writeln!(
            s,
            "no --lut: z_um is empty; quality is the R² of the symmetric fit"
        )?;
    }
    let out = out.into_inner()?;
    if frames == 0 {
        let _ = std::fs::remove_file(out.partial_path());
        match broken {
            Some(e) => bail!("{}: no readable frame: {e:#}", a.input.display()),
            None => bail!("{}: no readable frame", a.input.display()),
        }
    }
    out.finish()?;
    if let Some(e) = broken {
        // The rows of every frame before the break are in the output; the run is still bad
        // input (exit 1), said after the summary.
        eprint!("{s}");
        bail!(
            "{}: reading stopped after {frames} frame(s) ({e:#}); their rows are in {}",
            a.input.display(),
            a.out.display()
        );
    }
    Ok(s)
}
