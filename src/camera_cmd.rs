//! `magservo generate chessboard` (the stereo twin's cameras seeing a calibration board in
//! many poses, with the true cameras beside) and `magservo calibrate camera` / `calibrate
//! stereo` (OpenCV's chessboard calibration, feature `opencv`; issue 17).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use magservo_calibration::camera_cal::{Board, FixedIntrinsics};
use magservo_core::camera::Intrinsics;
use magservo_datasets::folder::write_png_rgb;
use magservo_sim::chessboard::{
    poses_between, poses_facing, render_board, BoardLook, BoardPose, Chessboard,
};
use magservo_sim::stereo::batmag_cameras;
use serde::{Deserialize, Serialize};

use crate::csv_io::{CsvRows, Partial};
use crate::stereo_cmd::StereoFile;

/// Options of `magservo generate chessboard`.
#[derive(Debug, Clone, Args)]
pub struct GenerateChessboardArgs {
    /// Output directory: left/ (camera 1) and right/ (camera 2) PNGs (cam1_NN.png and
    /// cam2_NN.png seen by one camera, pair_NN.png by both, the same name in both folders),
    /// poses.csv (each image's board pose in the rig frame) and stereo.toml (the true cameras).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Inner corners, COLSxROWS (OpenCV's pattern size).
    #[arg(long, default_value = "9x6")]
    pub board: String,
    /// Square side, mm (9x6 of 2.5 mm: a 25 x 17.5 mm board, about the workspace's size).
    #[arg(long, value_name = "MM", default_value_t = 2.5)]
    pub square_mm: f64,
    /// Poses per camera seen by that camera alone, tilted up to --tilt-deg towards it.
    #[arg(long, default_value_t = 12)]
    pub views: usize,
    /// Poses seen by both cameras (the board's normal between them, tilted up to 15°).
    #[arg(long, default_value_t = 8)]
    pub pairs: usize,
    /// Largest tilt of a single camera's board from facing it, degrees.
    #[arg(long, value_name = "DEG", default_value_t = 40.0)]
    pub tilt_deg: f64,
    /// Noise per channel, DN rms.
    #[arg(long, value_name = "DN", default_value_t = 2.0)]
    pub noise_dn: f64,
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
}

/// Largest number of board images per kind `generate chessboard` writes.
pub const MAX_BOARD_VIEWS: usize = 200;

/// The board of `--board COLSxROWS --square-mm S`.
fn board(spec: &str, square_mm: f64) -> Result<Board> {
    Ok(Board::parse(spec, square_mm * 1e-3)?)
}

/// Run `magservo generate chessboard`.
pub fn run_generate(a: &GenerateChessboardArgs) -> Result<String> {
    use crate::args::check_range;
    let b = board(&a.board, a.square_mm)?;
    for (name, n) in [("--views", a.views), ("--pairs", a.pairs)] {
        if n > MAX_BOARD_VIEWS {
            bail!("{name} {n}: at most {MAX_BOARD_VIEWS}");
        }
    }
    if a.views + a.pairs == 0 {
        bail!("--views 0 and --pairs 0: nothing to render");
    }
    check_range("--tilt-deg", a.tilt_deg, 0.0, 70.0)?;
    check_range("--noise-dn", a.noise_dn, 0.0, 100.0)?;
    let cb = Chessboard::new(b.cols, b.rows, b.square_m)?;
    let cams = batmag_cameras();
    let look = BoardLook {
        noise_dn: a.noise_dn,
        ..BoardLook::default()
    };
    let mut rng = magservo_datasets::beads::seeded_rng(a.seed.value);
    // Board centres within ±3 mm of the rig's centre (the workspace the robots use).
    let spread = 3e-3;
    let mut shots: Vec<(String, BoardPose, [bool; 2])> = Vec::new();
    for (k, cam) in cams.iter().enumerate() {
        for (i, p) in poses_facing(&cb, cam, a.views, a.tilt_deg, spread, &mut rng)
            .into_iter()
            .enumerate()
        {
            let mut seen = [false; 2];
            seen[k] = true;
            shots.push((format!("cam{}_{i:02}.png", k + 1), p, seen));
        }
    }
    for (i, p) in poses_between(&cb, &cams, a.pairs, 15.0, spread, &mut rng)
        .into_iter()
        .enumerate()
    {
        shots.push((format!("pair_{i:02}.png"), p, [true, true]));
    }
    for side in ["left", "right"] {
        std::fs::create_dir_all(a.out.join(side))
            .with_context(|| format!("creating {}", a.out.join(side).display()))?;
    }
    let poses_path = a.out.join("poses.csv");
    let mut poses = CsvRows::new(
        &poses_path,
        Partial::create(&poses_path)?,
        &[
            "image", "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33", "tx_m", "ty_m",
            "tz_m",
        ],
    )?;
    let mut written = 0;
    for (name, pose, seen) in &shots {
        for (k, side) in ["left", "right"].iter().enumerate() {
            if !seen[k] {
                continue;
            }
            let img = render_board(&cams[k], &cb, pose, &look, &mut rng);
            let path = a.out.join(side).join(name);
            write_png_rgb(&path, &img).with_context(|| format!("writing {}", path.display()))?;
            written += 1;
        }
        let r = &pose.r;
        poses.push(&crate::cells![
            name,
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            pose.t.x,
            pose.t.y,
            pose.t.z
        ])?;
    }
    poses.into_inner()?.finish()?;
    let mut text = String::from(
        "# The stereo twin's true cameras (magservo generate chessboard): OpenCV's intrinsics\n\
         # per camera, X_cam2 = R X_cam1 + T, and the rig frame X_cam1 = R X_rig + T.\n",
    );
    text += &toml::to_string(&StereoFile::of_rig_cameras(&cams))?;
    crate::csv_io::write_text(&a.out.join("stereo.toml"), &text)?;
    Ok(format!(
        "wrote {written} 2048x2048 images of a {}x{} board of {} mm squares ({} per camera alone, {} pairs) to {}, poses.csv and stereo.toml\n",
        b.cols,
        b.rows,
        a.square_mm,
        a.views,
        a.pairs,
        a.out.display()
    ))
}

/// Options of `magservo calibrate camera`.
#[derive(Debug, Clone, Args)]
pub struct CalibrateCameraArgs {
    /// Folder of chessboard images (PNG, RGB or grey; one camera).
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// Inner corners, COLSxROWS (OpenCV's pattern size).
    #[arg(long, default_value = "9x6")]
    pub board: String,
    /// Square side, mm.
    #[arg(long, value_name = "MM")]
    pub square_mm: f64,
    /// Output camera file (TOML): intrinsics, their standard deviations, the RMS.
    #[arg(long, value_name = "FILE.toml")]
    pub out: PathBuf,
    /// Intrinsics to hold fixed, a comma list of k2, k3 (at 0), tangential (p1 = p2 = 0),
    /// principal-point (at the image centre). On a narrow field (long focal length, boards
    /// seen at small angles) k3, and often k2, are barely observable: their deviations in the
    /// report say so, and fixing them steadies the rest. Fixed ones report a deviation of 0.
    #[arg(long, value_name = "LIST", value_parser = FixedIntrinsics::parse)]
    pub fix: Option<FixedIntrinsics>,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Options of `magservo calibrate stereo`.
#[derive(Debug, Clone, Args)]
pub struct CalibrateStereoArgs {
    /// Folder of camera 1's chessboard images.
    #[arg(long, value_name = "DIR")]
    pub left: PathBuf,
    /// Folder of camera 2's; images are paired with --left's by file name.
    #[arg(long, value_name = "DIR")]
    pub right: PathBuf,
    /// Inner corners, COLSxROWS; cols + rows must be odd (the corner order is then unique).
    #[arg(long, default_value = "9x6")]
    pub board: String,
    /// Square side, mm.
    #[arg(long, value_name = "MM")]
    pub square_mm: f64,
    /// Camera 1's file (`calibrate camera --out`).
    #[arg(long, value_name = "FILE.toml")]
    pub cam1: PathBuf,
    /// Camera 2's file.
    #[arg(long, value_name = "FILE.toml")]
    pub cam2: PathBuf,
    /// Output stereo file (the one `track-stereo --cameras` reads).
    #[arg(long, value_name = "FILE.toml")]
    pub out: PathBuf,
    /// A pair's image name whose board pose defines the world frame (`[world]`; origin at
    /// the board's corner (0,0), x along its rows, z into the board): `track-stereo --world`
    /// then reports positions on that board's axes. Place the board where the workspace is.
    #[arg(long, value_name = "NAME.png")]
    pub world_image: Option<String>,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Standard deviations of the intrinsics (px for the first four).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsStd {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

/// A camera file: `[camera]` (OpenCV's intrinsics), `[std_dev]`, the reprojection RMS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraFile {
    /// Reprojection RMS over the views used, px.
    pub rms_px: f64,
    /// The intrinsics.
    pub camera: Intrinsics,
    /// Their standard deviations.
    pub std_dev: IntrinsicsStd,
}

impl CameraFile {
    /// Read and check `path`; errors name it.
    pub fn load(path: &Path) -> Result<Self> {
        let f: CameraFile = crate::csv_io::read_toml(path, "camera file")?;
        f.camera
            .validate()
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("camera file {}: [camera]", path.display()))?;
        Ok(f)
    }
}

/// One image's fate in a calibration.
#[derive(Debug, Clone, Serialize)]
pub struct ImageReport {
    pub image: String,
    /// Reprojection RMS, px; absent when rejected.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rms_px: Option<f64>,
    /// Why it was not used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rejected: Option<String>,
}

#[cfg(not(feature = "opencv"))]
const NO_OPENCV: &str = "camera calibration uses OpenCV: this magservo was built without the \
                         opencv feature (cargo build --release --features opencv; apt: \
                         libopencv-dev clang libclang-dev)";

/// Run `magservo calibrate camera`.
#[cfg(not(feature = "opencv"))]
pub fn run_calibrate_camera(a: &CalibrateCameraArgs) -> Result<String> {
    board(&a.board, a.square_mm)?;
    bail!("{NO_OPENCV}")
}

/// Run `magservo calibrate stereo`.
#[cfg(not(feature = "opencv"))]
pub fn run_calibrate_stereo(a: &CalibrateStereoArgs) -> Result<String> {
    board(&a.board, a.square_mm)?;
    bail!("{NO_OPENCV}")
}

#[cfg(feature = "opencv")]
pub use with_opencv::{run_calibrate_camera, run_calibrate_stereo};

#[cfg(feature = "opencv")]
mod with_opencv {
    use super::*;
    use magservo_calibration::camera_cal::opencv_cal::{
        board_pose, calibrate_camera_fixing, calibrate_stereo, find_corners,
    };
    use magservo_datasets::folder::{image_files, read_png_rgb};
    use std::fmt::Write as _;

    /// The PNGs of `dir` in name order, each with its name.
    fn pngs(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
        let files: Vec<(String, PathBuf)> = image_files(dir)?
            .into_iter()
            .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
            .map(|p| {
                (
                    p.file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .into_owned(),
                    p,
                )
            })
            .collect();
        if files.is_empty() {
            bail!("{}: no PNG images", dir.display());
        }
        Ok(files)
    }

    /// Corners per image (`None`: board not found), and the image size (all must agree).
    #[allow(clippy::type_complexity)]
    fn detect(
        files: &[(String, PathBuf)],
        b: &Board,
    ) -> Result<(Vec<Option<Vec<[f64; 2]>>>, (usize, usize))> {
        let mut size = None;
        let mut out = Vec::new();
        for (_, path) in files {
            let img = read_png_rgb(path)?;
            match size {
                None => size = Some((img.width, img.height)),
                Some(s) if s != (img.width, img.height) => bail!(
                    "{}: {}x{} pixels, the first image {}x{}: one camera has one size",
                    path.display(),
                    img.width,
                    img.height,
                    s.0,
                    s.1
                ),
                _ => {}
            }
            out.push(find_corners(&img, b).with_context(|| path.display().to_string())?);
        }
        Ok((out, size.unwrap_or_default()))
    }

    fn intrinsics_json(k: &Intrinsics, rms: f64) -> serde_json::Value {
        serde_json::json!({
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "k1": k.k1, "k2": k.k2, "p1": k.p1, "p2": k.p2, "k3": k.k3,
            "width": k.width, "height": k.height, "rms_px": rms,
        })
    }

    /// Run `magservo calibrate camera`.
    pub fn run_calibrate_camera(a: &CalibrateCameraArgs) -> Result<String> {
        let b = board(&a.board, a.square_mm)?;
        crate::csv_io::refuse_overwrite(&a.out, &[a.dir.as_path()])?;
        let files = pngs(&a.dir)?;
        let (corners, (w, h)) = detect(&files, &b)?;
        let used: Vec<Vec<[f64; 2]>> = corners.iter().flatten().cloned().collect();
        let cal = calibrate_camera_fixing(&used, &b, w, h, a.fix.unwrap_or_default())
            .with_context(|| format!("calibrating from {}", a.dir.display()))?;
        let mut reports = Vec::new();
        let mut k = 0;
        for ((name, _), c) in files.iter().zip(&corners) {
            reports.push(match c {
                Some(_) => {
                    k += 1;
                    ImageReport {
                        image: name.clone(),
                        rms_px: cal.per_view_rms_px.get(k - 1).copied(),
                        rejected: None,
                    }
                }
                None => ImageReport {
                    image: name.clone(),
                    rms_px: None,
                    rejected: Some(format!("the {}x{} board was not found", b.cols, b.rows)),
                },
            });
        }
        let sd = cal.std_dev;
        let file = CameraFile {
            rms_px: cal.rms_px,
            camera: cal.intrinsics,
            std_dev: IntrinsicsStd {
                fx: sd[0],
                fy: sd[1],
                cx: sd[2],
                cy: sd[3],
                k1: sd[4],
                k2: sd[5],
                p1: sd[6],
                p2: sd[7],
                k3: sd[8],
            },
        };
        let fixed = a.fix.unwrap_or_default().names();
        let text = format!(
            "# magservo calibrate camera {}: {} of {} images, {}x{} board of {} mm squares{}\n{}",
            a.dir.display(),
            used.len(),
            files.len(),
            b.cols,
            b.rows,
            a.square_mm,
            if fixed.is_empty() {
                String::new()
            } else {
                format!(", fixed: {}", fixed.join(","))
            },
            toml::to_string(&file)?
        );
        crate::csv_io::write_text(&a.out, &text)?;
        let kk = &cal.intrinsics;
        if a.json {
            let mut j = intrinsics_json(kk, cal.rms_px);
            j["std_dev"] = serde_json::to_value(file.std_dev)?;
            j["images"] = serde_json::to_value(&reports)?;
            j["fixed"] = serde_json::to_value(&fixed)?;
            return Ok(format!("{j}\n"));
        }
        let mut s = format!(
            "camera calibration from {}: {} of {} images with the {}x{} board\n",
            a.dir.display(),
            used.len(),
            files.len(),
            b.cols,
            b.rows
        );
        let _ = writeln!(
            s,
            "fx {:.2} ± {:.2} px, fy {:.2} ± {:.2} px, cx {:.2} ± {:.2} px, cy {:.2} ± {:.2} px",
            kk.fx, sd[0], kk.fy, sd[1], kk.cx, sd[2], kk.cy, sd[3]
        );
        let _ = writeln!(
            s,
            "k1 {:.4} ± {:.4}, k2 {:.3} ± {:.3}, p1 {:.2e} ± {:.1e}, p2 {:.2e} ± {:.1e}, k3 {:.2} ± {:.2}",
            kk.k1, sd[4], kk.k2, sd[5], kk.p1, sd[6], kk.p2, sd[7], kk.k3, sd[8]
        );
        let _ = writeln!(s, "reprojection rms {:.3} px", cal.rms_px);
        for r in &reports {
            match (&r.rms_px, &r.rejected) {
                (Some(e), _) => {
                    let _ = writeln!(s, "  {}: {e:.3} px", r.image);
                }
                (_, Some(why)) => {
                    let _ = writeln!(s, "  {}: rejected: {why}", r.image);
                }
                _ => {}
            }
        }
        let _ = writeln!(s, "wrote {}", a.out.display());
        Ok(s)
    }

    /// Run `magservo calibrate stereo`.
    pub fn run_calibrate_stereo(a: &CalibrateStereoArgs) -> Result<String> {
        let b = board(&a.board, a.square_mm)?;
        crate::csv_io::refuse_overwrite(
            &a.out,
            &[a.left.as_path(), a.right.as_path(), &a.cam1, &a.cam2],
        )?;
        let (c1, c2) = (CameraFile::load(&a.cam1)?, CameraFile::load(&a.cam2)?);
        let left = pngs(&a.left)?;
        let right = pngs(&a.right)?;
        let pairs: Vec<((String, PathBuf), (String, PathBuf))> = left
            .iter()
            .filter_map(|l| {
                right
                    .iter()
                    .find(|r| r.0 == l.0)
                    .map(|r| (l.clone(), r.clone()))
            })
            .collect();
        if pairs.is_empty() {
            bail!(
                "no image name is in both {} and {}: pairs are matched by file name",
                a.left.display(),
                a.right.display()
            );
        }
        let (l, r): (Vec<_>, Vec<_>) = pairs.iter().cloned().unzip();
        let (cl, sl) = detect(&l, &b)?;
        let (cr, sr) = detect(&r, &b)?;
        for (s, c, f) in [(sl, &c1, &a.cam1), (sr, &c2, &a.cam2)] {
            if s != (c.camera.width, c.camera.height) {
                bail!(
                    "{}: the images are {}x{}, the camera file's {}x{}",
                    f.display(),
                    s.0,
                    s.1,
                    c.camera.width,
                    c.camera.height
                );
            }
        }
        let mut used = Vec::new();
        let mut reports = Vec::new();
        let mut world = None;
        if let Some(w) = &a.world_image {
            let i = l.iter().position(|(n, _)| n == w).with_context(|| {
                format!("--world-image {w}: no image of that name in both --left and --right")
            })?;
            let c = cl[i].as_ref().with_context(|| {
                format!("--world-image {w}: the board was not found in camera 1's image")
            })?;
            let (r, t) = board_pose(c, &b, &c1.camera)?;
            world = Some(crate::stereo_cmd::Pose::of(&r, &t));
        }
        for ((name, _), (x, y)) in l.iter().zip(cl.into_iter().zip(cr)) {
            match (x, y) {
                (Some(x), Some(y)) => {
                    used.push((x, y));
                    reports.push(ImageReport {
                        image: name.clone(),
                        rms_px: None,
                        rejected: None,
                    });
                }
                (x, _) => reports.push(ImageReport {
                    image: name.clone(),
                    rms_px: None,
                    rejected: Some(format!(
                        "the board was not found in {}",
                        if x.is_none() { "camera 1" } else { "camera 2" }
                    )),
                }),
            }
        }
        let cal = calibrate_stereo(&used, &b, &c1.camera, &c2.camera)?;
        // Each pair's rms over both views.
        for (k, rep) in reports
            .iter_mut()
            .filter(|r| r.rejected.is_none())
            .enumerate()
        {
            rep.rms_px = cal
                .per_view_rms_px
                .get(k)
                .map(|e| ((e[0] * e[0] + e[1] * e[1]) / 2.0).sqrt());
        }
        let file = StereoFile {
            cam1: c1.camera,
            cam2: c2.camera,
            stereo: crate::stereo_cmd::Pose::of(&cal.r, &cal.t),
            world,
        };
        let text = format!(
            "# magservo calibrate stereo: {} of {} pairs, rms {:.3} px; X_cam2 = R X_cam1 + T\n{}",
            used.len(),
            pairs.len(),
            cal.rms_px,
            toml::to_string(&file)?
        );
        crate::csv_io::write_text(&a.out, &text)?;
        let angle = nalgebra::Rotation3::from_matrix_unchecked(cal.r)
            .angle()
            .to_degrees();
        if a.json {
            let j = serde_json::json!({
                "cam1": intrinsics_json(&c1.camera, c1.rms_px),
                "cam2": intrinsics_json(&c2.camera, c2.rms_px),
                "R": file.stereo.r,
                "T": file.stereo.t,
                "rms_px": cal.rms_px,
                "pairs_used": used.len(),
                "images": reports,
            });
            return Ok(format!("{j}\n"));
        }
        let mut s = format!(
            "stereo calibration: {} of {} pairs with the board in both views, rms {:.3} px\n",
            used.len(),
            pairs.len(),
            cal.rms_px
        );
        let _ = writeln!(
            s,
            "camera 2 from camera 1: rotation {angle:.3}°, T = ({:.2}, {:.2}, {:.2}) mm",
            cal.t.x * 1e3,
            cal.t.y * 1e3,
            cal.t.z * 1e3
        );
        for r in &reports {
            if let Some(why) = &r.rejected {
                let _ = writeln!(s, "  {}: rejected: {why}", r.image);
            }
        }
        let _ = writeln!(s, "wrote {}", a.out.display());
        Ok(s)
    }
}
