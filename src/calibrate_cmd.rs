//! `magservo calibrate` and its `calibrate zlut`: a z look-up table from a z-stack of one bead
//! at known z (001 II.B; the other kinds dispatch to their own modules).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use magservo_calibration::zlut_from_zstack;
use magservo_core::Frame;
use magservo_datasets::tiff_stack::TiffStackSource;
use magservo_vision::register::Bins;

use crate::track_cmd::{find_in, parse_roi, Roi};

/// What `magservo calibrate` calibrates.
#[derive(Debug, Subcommand)]
pub enum CalibrateWhat {
    /// Build a z look-up table from a z-stack of one bead at known z (001 II.B).
    ///
    /// The bead is found in the ROI (or the whole frame), each frame is registered against the
    /// bead's own radial profile, and the table keeps the radial profile of every frame
    /// (frames of one z step averaged). Prints the table's range, the range `track` reports z
    /// in (two entries in from each end, for the six-point interpolation), and a quality figure:
    /// the leave-one-out error (each entry matched against the table without it), nm rms.
    ///
    /// Example: magservo calibrate zlut lutstack/stack.tif --z-csv lutstack/z.csv --out bead.lut.csv
    Zlut(CalibrateZlutArgs),
    /// Fit a multi-coil rig's field model to a teslameter grid (002 III.C).
    ///
    /// The field of each coil per ampere is a sum of gradients of solid harmonics (every term
    /// divergence- and curl-free), fitted by ridge-regularised least squares; the order and the
    /// ridge weight are chosen by 5-fold cross-validation over the grid's points unless given.
    /// Prints the residuals, the cross-validated error per order and, with --check-twin, the
    /// field and gradient errors against the twin's true field. 002's order 5 is limited by
    /// the model on the 35 mm cube (its cross-validated error is well above the teslameter's
    /// noise): the default picks the order where the error reaches the noise.
    ///
    /// Example: magservo calibrate field grid.csv --out field.toml --check-twin
    Field(crate::field_cmd::CalibrateFieldArgs),
    /// Calibrate one camera from chessboard images (OpenCV, feature opencv).
    ///
    /// findChessboardCorners and cornerSubPix in every PNG of DIR (RGB or grey), then
    /// calibrateCameraExtended: fx, fy, cx, cy (px; OpenCV's convention, the centre of pixel
    /// (0,0) at (0,0)), k1, k2, p1, p2, k3, each with its standard deviation (with a narrow
    /// field of view the principal point is poorly determined: the deviation shows it), and
    /// the reprojection error over all and per image; images without the board are listed as
    /// rejected. Tilt the board by 30-45° in varied directions: fronto-parallel views alone
    /// cannot separate the focal length from the distance.
    ///
    /// Example: magservo calibrate camera boards/left --square-mm 2.5 --out cam1.toml
    Camera(crate::camera_cmd::CalibrateCameraArgs),
    /// Calibrate a stereo pair's relative pose from chessboard images seen by both cameras
    /// (OpenCV's stereoCalibrate with both cameras' intrinsics fixed, feature opencv).
    ///
    /// Images of --left and --right with the same file name are a pair. Writes the stereo
    /// file `track-stereo --cameras` reads: both cameras and X_cam2 = R X_cam1 + T (m). Every
    /// detection is put into the board's own corner order (the corner whose outer square is
    /// black first, seen from the printed side), so both cameras label the same corners; a
    /// board with cols + rows even looks the same after a half turn and is refused.
    ///
    /// Example: magservo calibrate stereo --left boards/left --right boards/right --square-mm 2.5 --cam1 cam1.toml --cam2 cam2.toml --out stereo.toml
    Stereo(crate::camera_cmd::CalibrateStereoArgs),
}

/// Options of `magservo calibrate zlut`.
#[derive(Debug, Clone, Args)]
pub struct CalibrateZlutArgs {
    /// The z-stack: a multi-page TIFF (8 or 16 bit).
    #[arg(value_name = "ZSTACK.tif")]
    pub zstack: PathBuf,
    /// z of the first frame, µm (with --z-step-um).
    #[arg(
        long,
        value_name = "UM",
        allow_hyphen_values = true,
        requires = "z_step_um",
        conflicts_with = "z_csv"
    )]
    pub z_start_um: Option<f64>,
    /// z step between frames, µm.
    #[arg(
        long,
        value_name = "UM",
        allow_hyphen_values = true,
        requires = "z_start_um"
    )]
    pub z_step_um: Option<f64>,
    /// CSV with a column `z_um`, one row per frame (or per z step with --frames-per-step).
    #[arg(long, value_name = "FILE")]
    pub z_csv: Option<PathBuf>,
    /// Region of the bead, px: column, row, width, height.
    #[arg(long, value_name = "X,Y,W,H", value_parser = parse_roi)]
    pub roi: Option<Roi>,
    /// Consecutive frames per z step (averaged).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub frames_per_step: usize,
    /// Radial knot spacing, px.
    #[arg(long, value_name = "PX", default_value_t = 0.5)]
    pub bin_px: f64,
    /// Radius of the profiled disc, px. Default: the largest that stays inside the ROI with
    /// 4 px to spare for the bead's motion when tracking, up to 100. `track` needs the whole
    /// disc inside the frame around the bead.
    #[arg(long, value_name = "PX")]
    pub radius_px: Option<f64>,
    /// Output table (CSV).
    #[arg(long, value_name = "LUT")]
    pub out: PathBuf,
}

/// z values from a CSV with a `z_um` column (any other numeric columns beside it), m; read
/// through [`crate::csv_io::read_table`], so errors name the file, line and column.
fn read_z_csv(path: &Path) -> Result<Vec<f64>> {
    let t = crate::csv_io::read_table(path, &[])?;
    let col = t.column("z_um").ok_or_else(|| {
        anyhow::anyhow!(
            "{}: line 1: no column `z_um` in {:?}",
            path.display(),
            t.headers.join(",")
        )
    })?;
    if t.rows.is_empty() {
        bail!("{}: no rows", path.display());
    }
    Ok(t.rows.iter().map(|r| r[col] * 1e-6).collect())
}

/// Run `calibrate zlut`; returns the report.
pub fn run_calibrate(what: &CalibrateWhat) -> Result<String> {
    let a = match what {
        CalibrateWhat::Zlut(a) => a,
        CalibrateWhat::Field(f) => return crate::field_cmd::run_calibrate_field(f),
        CalibrateWhat::Camera(c) => return crate::camera_cmd::run_calibrate_camera(c),
        CalibrateWhat::Stereo(c) => return crate::camera_cmd::run_calibrate_stereo(c),
    };
    crate::csv_io::refuse_overwrite(
        &a.out,
        &[a.zstack.as_path()]
            .into_iter()
            .chain(a.z_csv.as_deref())
            .collect::<Vec<_>>(),
    )?;
    if !(1..=1000).contains(&a.frames_per_step) {
        bail!("--frames-per-step {}: must be 1 to 1000", a.frames_per_step);
    }
    crate::args::check_range(
        "--bin-px",
        a.bin_px,
        magservo_vision::register::MIN_BIN_PX,
        magservo_vision::register::MAX_BIN_PX,
    )?;
    if let Some(r) = a.radius_px {
        crate::args::check_range(
            "--radius-px",
            r,
            (4.0 * a.bin_px).max(4.0),
            magservo_vision::register::MAX_RADIUS_PX,
        )?;
    }
    let frames = TiffStackSource::read_all(&a.zstack)?;
    if frames.is_empty() {
        bail!("{}: no frames", a.zstack.display());
    }
    if let Some(f) = frames
        .iter()
        .find(|f| (f.width, f.height) != (frames[0].width, frames[0].height))
    {
        bail!(
            "{}: page {} is {}x{}, page 0 {}x{}: a z-stack has one frame size",
            a.zstack.display(),
            f.index,
            f.width,
            f.height,
            frames[0].width,
            frames[0].height
        );
    }
    let steps = frames.len() / a.frames_per_step;
    let z = match (&a.z_csv, a.z_start_um, a.z_step_um) {
        (Some(p), _, _) => read_z_csv(p)?,
        (None, Some(z0), Some(dz)) => (0..steps).map(|i| (z0 + i as f64 * dz) * 1e-6).collect(),
        _ => bail!("give the frames' z: --z-start-um and --z-step-um, or --z-csv FILE"),
    };
    if z.len() * a.frames_per_step != frames.len() {
        bail!(
            "{}: {} frames, but {} z values x {} frames per step",
            a.zstack.display(),
            frames.len(),
            z.len(),
            a.frames_per_step
        );
    }
    if let Some(w) = z.windows(2).position(|w| w[1] == w[0]) {
        bail!(
            "z values {} and {} are equal (z must change every step)",
            w,
            w + 1
        );
    }
    // Decreasing z (a stack recorded downwards): reverse to increasing.
    let (frames, z) = if z.len() > 1 && z[1] < z[0] {
        let mut f = frames;
        let chunks: Vec<Vec<Frame>> = f
            .chunks_mut(a.frames_per_step)
            .rev()
            .map(|c| c.to_vec())
            .collect();
        (chunks.concat(), z.into_iter().rev().collect::<Vec<_>>())
    } else {
        (frames, z)
    };
    let first = &frames[0];
    if let Some(r) = a.roi {
        r.check(first, "--roi")?;
    }
    let (bx, by) = find_in(first, a.roi);
    let (x0, y0, x1, y1) = match a.roi {
        Some(r) => (
            r.x as f64,
            r.y as f64,
            (r.x + r.w) as f64 - 1.0,
            (r.y + r.h) as f64 - 1.0,
        ),
        None => (
            0.0,
            0.0,
            first.width as f64 - 1.0,
            first.height as f64 - 1.0,
        ),
    };
    let fit = (bx - x0).min(x1 - bx).min(by - y0).min(y1 - by) - 2.0;
    let radius = a.radius_px.unwrap_or((fit - 4.0).min(100.0));
    let Ok(bins) = Bins::for_radius(radius, a.bin_px) else {
        bail!(
            "the bead at ({bx:.1}, {by:.1}) px leaves only a {radius:.1} px disc inside the \
             {}; give a larger --roi or move it onto the bead",
            if a.roi.is_some() { "ROI" } else { "frame" }
        );
    };
    let n_bins = bins.n;
    let (lut, report) =
        zlut_from_zstack(&frames, &z, a.frames_per_step, (bx, by), n_bins, a.bin_px)
            .with_context(|| format!("{}", a.zstack.display()))?;
    // A table whose leave-one-out error exceeds half the z step matches nothing: no bead (or
    // no usable bead) in the region. Real tables are far below (0.16 nm at 100 nm steps).
    let mut steps_nm: Vec<f64> = z.windows(2).map(|w| (w[1] - w[0]).abs() * 1e9).collect();
    steps_nm.sort_by(f64::total_cmp);
    let median_step_nm = steps_nm[steps_nm.len() / 2];
    if report.step_consistency_nm.is_nan() || report.step_consistency_nm > 0.5 * median_step_nm {
        bail!(
            "{}: the table's leave-one-out error is {:.1} nm at {:.1} nm z steps: no bead \
             found at ({bx:.1}, {by:.1}) px{}; no table written",
            a.zstack.display(),
            report.step_consistency_nm,
            median_step_nm,
            if a.roi.is_some() {
                " in the ROI (move --roi onto the bead)"
            } else {
                ""
            }
        );
    }
    crate::csv_io::write_atomically(&a.out, |w| {
        w.write_all(lut.to_csv().as_bytes())
            .with_context(|| format!("writing {}", a.out.display()))
    })?;
    let (lo, hi) = lut.range_m();
    let (ulo, uhi) = lut.usable_range_m();
    Ok(format!(
        "z look-up table {}: {} entries from {:.3} to {:.3} um; z is reported from {:.3} to {:.3} um\n\
         bead at ({bx:.2}, {by:.2}) px, {:.1} px disc in {} knots of {} px\n\
         quality: leave-one-out {:.2} nm rms (each entry matched against the table without it)\n",
        a.out.display(),
        report.entries,
        lo * 1e6,
        hi * 1e6,
        ulo * 1e6,
        uhi * 1e6,
        (n_bins - 1) as f64 * a.bin_px,
        n_bins,
        a.bin_px,
        report.step_consistency_nm
    ))
}
