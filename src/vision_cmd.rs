//! `magservo generate beads`, `magservo calibrate zlut` and `magservo track`: the vision half of
//! the rig on image files (001 II.B–C).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use magservo_calibration::zlut_from_zstack;
use magservo_core::Frame;
use magservo_datasets::beads::{render, seeded_rng, BeadModel, BeadOptics, Sensor};
use magservo_datasets::sequence::{BeadSequence, SequenceKind};
use magservo_datasets::tiff_stack::{TiffStackSource, TiffStackWriter};
use magservo_vision::locate::{locate_xy_own, Localization, Localizer, LocateFailure};
use magservo_vision::register::{find_beads, Bins};
use magservo_vision::tracker::keep_or_redo;
use magservo_vision::zlut::ZLut;

/// What `magservo generate` makes.
#[derive(Debug, Subcommand)]
pub enum GenerateWhat {
    /// Synthetic off-focus bead images with ground truth: multi-page TIFF + truth CSV.
    ///
    /// The images come from the physical model of `magservo_datasets::beads`: Lorenz–Mie
    /// scattering of the bead, the angular spectrum of the scattered wave in the focal plane,
    /// an aplanatic objective cutting at NA, a depolarised broadband SLD, pixel integration,
    /// Poisson and read noise, 8- to 16-bit quantisation.
    ///
    /// Kinds: `zstack` (one bead, z stepped per frame: for `calibrate zlut`), `track` (one bead
    /// diffusing in 3-D), `dual` (a control bead diffusing beside a reference bead, both moved by
    /// stage drift and vibration: for `track --reference-roi`). Writes DIR/stack.tif,
    /// DIR/truth.csv (frame,bead,x_px,y_px,z_um) and, for a z-stack, DIR/z.csv (frame,z_um).
    ///
    /// Example: magservo generate beads --kind zstack --out lutstack --z-start-um -8 --z-step-um 0.1 --frames 61
    Beads(GenerateBeadsArgs),
    /// A teslameter grid of the multi-coil rig's twin (002 III.C): each coil alone at ±I,
    /// read by a simulated three-axis teslameter (noise, offset, axis misalignment) on an n³
    /// grid over the workspace cube. Writes x_m,y_m,z_m,Bx_c1,By_c1,Bz_c1,...,Bz_cN (T/A), the
    /// input of `calibrate field`.
    ///
    /// Example: magservo generate teslameter --rig rigs/batmag.toml --grid 10 --out grid.csv
    Teslameter(crate::field_cmd::GenerateTeslameterArgs),
    /// Stereo colour frames of the multi-coil twin (002 III.A): its two 2048x2048 RGB cameras
    /// on the workspace's open sides (+x, +y; 27 µm per pixel at the centre, OpenCV lens model
    /// with distortion) see the two dyed robots at independent random positions per frame:
    /// perspective silhouettes, shading, a specular highlight, occlusion, the glass cube's
    /// edges, vignetting, noise. Writes DIR/left and DIR/right (frame_00000.png ...),
    /// DIR/truth.csv (frame,robot,x_m,y_m,z_m in camera 1's frame, rig_x_m.. in the rig's,
    /// overlap) and DIR/stereo.toml (the cameras, for `track-stereo --cameras`).
    ///
    /// Example: magservo generate stereo --frames 10 --out scenes
    Stereo(crate::stereo_cmd::GenerateStereoArgs),
    /// Chessboard images for calibrating the multi-coil twin's two cameras (issue 17): a
    /// flat board (default 9x6 inner corners of 2.5 mm) in random poses about the workspace
    /// centre, tilted towards one camera (DIR/left/cam1_NN.png, DIR/right/cam2_NN.png) or
    /// seen by both (pair_NN.png in both folders), ray-cast through each camera's lens model
    /// with vignetting and noise. DIR/stereo.toml holds the true cameras and DIR/poses.csv
    /// every board pose, to check `calibrate camera` and `calibrate stereo` against.
    ///
    /// Example: magservo generate chessboard --out boards
    Chessboard(crate::camera_cmd::GenerateChessboardArgs),
}

/// Kinds of generated stacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StackKind {
    /// One bead, z = start + i·step in frame i.
    Zstack,
    /// One bead diffusing in 3-D.
    Track,
    /// A diffusing control bead and a reference bead, with stage drift and vibration.
    Dual,
    /// One bead at an independent random position in every frame: uniform within
    /// ±`--jitter-px` of the centre laterally and over `--z-start-um` .. `--z-start-um` +
    /// `--z-span-um` in z (a tracker's worst case: every frame a jump).
    Scatter,
}

/// Options of `magservo generate beads`.
#[derive(Debug, Clone, Args)]
pub struct GenerateBeadsArgs {
    /// Output folder (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// What to generate.
    #[arg(long, value_enum, default_value_t = StackKind::Zstack)]
    pub kind: StackKind,
    /// Frames (default: 61 for a z-stack, 200 otherwise).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Frame size, px (default 128x128; dual 512x256).
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// z-stack: defocus of the first frame, µm (negative: the bead below the focal plane).
    #[arg(long, value_name = "UM", default_value_t = -8.0, allow_hyphen_values = true)]
    pub z_start_um: f64,
    /// z-stack: defocus step per frame, µm.
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 0.1,
        allow_hyphen_values = true
    )]
    pub z_step_um: f64,
    /// scatter: lateral range, px (uniform within ± this of the centre).
    #[arg(long, value_name = "PX", default_value_t = 4.0)]
    pub jitter_px: f64,
    /// scatter: z range above --z-start-um, µm.
    #[arg(long, value_name = "UM", default_value_t = 6.0)]
    pub z_span_um: f64,
    /// track/dual: mean defocus of the (control) bead, µm.
    #[arg(long, value_name = "UM", default_value_t = -5.5, allow_hyphen_values = true)]
    pub z_um: f64,
    /// track/dual: Brownian step per frame, px laterally (rms per axis); z gets the same in nm
    /// times the sample pixel.
    #[arg(long, value_name = "PX", default_value_t = 0.2)]
    pub step_px: f64,
    /// dual: stage drift per frame, nm (x, y, z).
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::args::parse_xyz, allow_hyphen_values = true, default_value = "2,-1,0.5")]
    pub drift_nm_per_frame: [f64; 3],
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
    /// Output bits per pixel (8 to 16).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u8).range(8..=16))]
    pub bit_depth: u8,
    /// Photo-electrons per background pixel.
    #[arg(long, value_name = "E", default_value_t = 1e4)]
    pub background_e: f64,
    /// Electrons per digital number (default: the background at a quarter of full scale).
    #[arg(long, value_name = "E")]
    pub gain_e_per_dn: Option<f64>,
    /// Read noise, electrons rms.
    #[arg(long, value_name = "E", default_value_t = 10.0)]
    pub read_noise_e: f64,
    /// No noise at all.
    #[arg(long)]
    pub noiseless: bool,
    /// Bead radius, µm.
    #[arg(long, value_name = "UM", default_value_t = 2.25)]
    pub radius_um: f64,
    /// Bead refractive index.
    #[arg(long, default_value_t = 1.59)]
    pub bead_index: f64,
    /// Medium refractive index.
    #[arg(long, default_value_t = 1.33)]
    pub medium_index: f64,
    /// Objective magnification.
    #[arg(long, default_value_t = 60.0)]
    pub magnification: f64,
    /// Objective numerical aperture.
    #[arg(long, default_value_t = 1.2)]
    pub na: f64,
    /// Camera pixel pitch, µm.
    #[arg(long, value_name = "UM", default_value_t = 8.0)]
    pub pixel_um: f64,
    /// Centre wavelength, nm.
    #[arg(long, value_name = "NM", default_value_t = 680.0)]
    pub wavelength_nm: f64,
    /// Spectral FWHM, nm (0: a laser).
    #[arg(long, value_name = "NM", default_value_t = 10.0)]
    pub bandwidth_nm: f64,
}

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

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|e| format!("{v:?}: {e}"));
    let (w, h) = (p(w)?, p(h)?);
    if w < 16 || h < 16 {
        return Err(format!("{w}x{h}: frames must be at least 16x16"));
    }
    Ok((w, h))
}

fn parse_roi(s: &str) -> Result<Roi, String> {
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
    fn check(&self, frame: &Frame, what: &str) -> Result<()> {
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

    fn crop(&self, f: &Frame) -> Frame {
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

    fn centre(&self) -> (f64, f64) {
        (
            self.x as f64 + (self.w as f64 - 1.0) / 2.0,
            self.y as f64 + (self.h as f64 - 1.0) / 2.0,
        )
    }
}

/// The strongest bead in `roi` of `frame` (the ROI's centre when none stands out), frame px.
fn find_in(frame: &Frame, roi: Option<Roi>) -> (f64, f64) {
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

fn optics_of(a: &GenerateBeadsArgs) -> BeadOptics {
    BeadOptics {
        radius_m: a.radius_um * 1e-6,
        particle_index: a.bead_index,
        medium_index: a.medium_index,
        magnification: a.magnification,
        numerical_aperture: a.na,
        pixel_pitch_m: a.pixel_um * 1e-6,
        wavelength_m: a.wavelength_nm * 1e-9,
        bandwidth_m: a.bandwidth_nm * 1e-9,
        ..BeadOptics::default()
    }
}

/// Largest frame side `generate beads` renders, px.
const MAX_GENERATED_SIDE: usize = 4096;
/// Most frames `generate beads` renders.
const MAX_GENERATED_FRAMES: usize = 100_000;
/// Largest defocus `generate beads` renders, µm (the angular spectrum is sampled for this).
const MAX_DEFOCUS_UM: f64 = 200.0;

/// Check every number of `generate beads` where it enters: finite, in a physical range, and
/// bounded so that memory and time stay sane. The error names the option and the range.
fn check_generate_beads(a: &GenerateBeadsArgs) -> Result<()> {
    use crate::args::check_range;
    if let Some(n) = a.frames {
        if !(1..=MAX_GENERATED_FRAMES).contains(&n) {
            bail!("--frames {n}: must be 1 to {MAX_GENERATED_FRAMES}");
        }
    }
    if let Some((w, h)) = a.size {
        if w > MAX_GENERATED_SIDE || h > MAX_GENERATED_SIDE {
            bail!("--size {w}x{h}: each side must be 16 to {MAX_GENERATED_SIDE} px");
        }
    }
    check_range(
        "--z-start-um",
        a.z_start_um,
        -MAX_DEFOCUS_UM,
        MAX_DEFOCUS_UM,
    )?;
    check_range("--z-step-um", a.z_step_um, -100.0, 100.0)?;
    check_range("--z-um", a.z_um, -MAX_DEFOCUS_UM, MAX_DEFOCUS_UM)?;
    check_range("--step-px", a.step_px, 0.0, 100.0)?;
    check_range("--jitter-px", a.jitter_px, 0.0, 1000.0)?;
    check_range("--z-span-um", a.z_span_um, 0.0, 2.0 * MAX_DEFOCUS_UM)?;
    if a.kind == StackKind::Scatter {
        check_range(
            "--z-start-um + --z-span-um",
            a.z_start_um + a.z_span_um,
            -MAX_DEFOCUS_UM,
            MAX_DEFOCUS_UM,
        )?;
    }
    for (axis, v) in ["x", "y", "z"].iter().zip(a.drift_nm_per_frame) {
        check_range(&format!("--drift-nm-per-frame ({axis})"), v, -1e4, 1e4)?;
    }
    check_range("--background-e", a.background_e, 1.0, 1e9)?;
    if let Some(g) = a.gain_e_per_dn {
        check_range("--gain-e-per-dn", g, 1e-3, 1e6)?;
    }
    check_range("--read-noise-e", a.read_noise_e, 0.0, 1e6)?;
    check_range("--radius-um", a.radius_um, 0.05, 50.0)?;
    check_range("--bead-index", a.bead_index, 1.0, 4.0)?;
    check_range("--medium-index", a.medium_index, 1.0, 2.0)?;
    check_range("--magnification", a.magnification, 1.0, 1000.0)?;
    check_range("--na", a.na, 0.05, a.medium_index)?;
    check_range("--pixel-um", a.pixel_um, 0.1, 100.0)?;
    check_range("--wavelength-nm", a.wavelength_nm, 200.0, 2000.0)?;
    check_range("--bandwidth-nm", a.bandwidth_nm, 0.0, 200.0)?;
    Ok(())
}

/// Run `generate beads`; returns the summary.
pub fn run_generate(what: &GenerateWhat) -> Result<String> {
    let a = match what {
        GenerateWhat::Beads(a) => a,
        GenerateWhat::Teslameter(t) => return crate::field_cmd::run_generate_teslameter(t),
        GenerateWhat::Stereo(t) => return crate::stereo_cmd::run_generate(t),
        GenerateWhat::Chessboard(t) => return crate::camera_cmd::run_generate(t),
    };
    check_generate_beads(a)?;
    let optics = optics_of(a);
    let model = BeadModel::new(&optics).context("bead model")?;
    let full_scale = ((1u32 << a.bit_depth) - 1) as f64;
    let sensor = Sensor {
        background_e: a.background_e,
        gain_e_per_dn: a
            .gain_e_per_dn
            .unwrap_or(4.0 * a.background_e / (full_scale + 1.0)),
        read_noise_e: a.read_noise_e,
        bit_depth: a.bit_depth,
        noiseless: a.noiseless,
    };
    if !(sensor.gain_e_per_dn.is_finite() && sensor.gain_e_per_dn > 0.0) {
        bail!(
            "--gain-e-per-dn {}: must be a finite number > 0",
            sensor.gain_e_per_dn
        );
    }
    let (w, h) = a.size.unwrap_or(match a.kind {
        StackKind::Dual => (512, 256),
        _ => (128, 128),
    });
    let n = a.frames.unwrap_or(match a.kind {
        StackKind::Zstack => 61,
        _ => 200,
    });
    if a.kind == StackKind::Zstack {
        let z_end = a.z_start_um + (n as f64 - 1.0) * a.z_step_um;
        if z_end.is_nan() || z_end.abs() > MAX_DEFOCUS_UM {
            bail!(
                "--z-start-um {} + {} steps of --z-step-um {} ends at {z_end} um: the defocus \
                 must stay within ±{MAX_DEFOCUS_UM} um",
                a.z_start_um,
                n - 1,
                a.z_step_um
            );
        }
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let stack_path = a.out.join("stack.tif");
    let mut writer = TiffStackWriter::create(&stack_path)?;
    let mut truth = crate::csv_io::CsvText::new(&["frame", "bead", "x_px", "y_px", "z_um"])?;
    let mut zcsv = crate::csv_io::CsvText::new(&["frame", "z_um"])?;
    let mut img_rng = seeded_rng(a.seed.value ^ 0x5EED_1A6E);
    let px_m = optics.sample_pixel_m();
    let kind = match a.kind {
        StackKind::Zstack => SequenceKind::Zstack {
            z_start_m: a.z_start_um * 1e-6,
            z_step_m: a.z_step_um * 1e-6,
        },
        StackKind::Track => SequenceKind::Track {
            z_m: a.z_um * 1e-6,
            step_px: a.step_px,
        },
        StackKind::Dual => SequenceKind::Dual {
            z_m: a.z_um * 1e-6,
            step_px: a.step_px,
            drift_m_per_frame: a.drift_nm_per_frame.map(|d| d * 1e-9),
        },
        StackKind::Scatter => SequenceKind::Scatter {
            jitter_px: a.jitter_px,
            z_start_m: a.z_start_um * 1e-6,
            z_span_m: a.z_span_um * 1e-6,
        },
    };
    let sequence = BeadSequence::new(kind, w, h, px_m, a.seed.value);
    let mut progress = crate::progress::Progress::new("generate beads", n as u64, "frames");
    for (i, scene) in sequence.take(n).enumerate() {
        progress.set(i as u64);
        if a.kind == StackKind::Zstack {
            // The nominal piezo position, as a z-stack's log would give it.
            zcsv.serialize((i, a.z_start_um + i as f64 * a.z_step_um))?;
        }
        for (b, &(x, y, z)) in scene.beads.iter().enumerate() {
            truth.serialize((i, b, x, y, z * 1e6))?;
        }
        let f = render(&model, &sensor, w, h, &scene, i as u64, 0.0, &mut img_rng);
        writer.push(&f)?;
    }
    drop(progress);
    truth.write(&a.out.join("truth.csv"))?;
    if a.kind == StackKind::Zstack {
        zcsv.write(&a.out.join("z.csv"))?;
    }
    let mut s = format!(
        "wrote {} ({n} frames {w}x{h}, {}-bit, {} e-/DN, background {:.0} e-{}) and {}\n",
        stack_path.display(),
        a.bit_depth,
        sensor.gain_e_per_dn,
        a.background_e,
        if a.noiseless { ", noiseless" } else { "" },
        a.out.join("truth.csv").display()
    );
    if a.kind == StackKind::Zstack {
        writeln!(
            s,
            "z from {} to {} um in {} um steps: {}",
            a.z_start_um,
            a.z_start_um + (n as f64 - 1.0) * a.z_step_um,
            a.z_step_um,
            a.out.join("z.csv").display()
        )?;
    }
    writeln!(
        s,
        "bead: radius {} um, index {} in {}; {}x NA {} with {} um pixels ({:.1} nm at the sample), {} nm SLD ({} nm FWHM)",
        a.radius_um,
        a.bead_index,
        a.medium_index,
        a.magnification,
        a.na,
        a.pixel_um,
        px_m * 1e9,
        a.wavelength_nm,
        a.bandwidth_nm
    )?;
    Ok(s)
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
