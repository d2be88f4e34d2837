//! `magservo generate stereo` (the multi-coil twin's two RGB cameras, rendered frames with
//! ground truth) and `magservo track-stereo` (HSV blobs in both views, undistortion, DLT
//! triangulation refined on the reprojection error; 002 III.A).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use magservo_core::camera::{Camera, Intrinsics};
use magservo_datasets::folder::{image_files, read_png_rgb, write_png_rgb};
use magservo_sim::stereo::{batmag_cameras, render, DyedSphere, Look, DYES};
use magservo_vision::colour::{ColourClass, HsvRange};
use magservo_vision::stereo_track::{track_pair, StereoSettings};
use nalgebra::{Matrix3, Vector3};
use rand::Rng as _;
use serde::{Deserialize, Serialize};

use crate::csv_io::{CsvRows, Partial};

/// A stereo camera file: both cameras' intrinsics (OpenCV's convention) and the pose of
/// camera 2 in camera 1's frame, `X_cam2 = R X_cam1 + T` (OpenCV's `stereoCalibrate`);
/// optionally the rig (world) frame, `X_cam1 = R X_rig + t`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StereoFile {
    /// Camera 1.
    pub cam1: Intrinsics,
    /// Camera 2.
    pub cam2: Intrinsics,
    /// Camera 2 relative to camera 1.
    pub stereo: Pose,
    /// The rig frame in camera 1, if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<Pose>,
}

/// A rigid transform `X' = R X + T` (T in m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Rotation, rows.
    #[serde(rename = "R")]
    pub r: [[f64; 3]; 3],
    /// Translation, m.
    #[serde(rename = "T")]
    pub t: [f64; 3],
}

impl Pose {
    /// The pose of rotation `r` and translation `t` (m).
    pub fn of(r: &Matrix3<f64>, t: &Vector3<f64>) -> Self {
        Self {
            r: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            t: [t.x, t.y, t.z],
        }
    }
    fn rotation(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.r[i][j])
    }
    fn translation(&self) -> Vector3<f64> {
        Vector3::from(self.t)
    }
    fn validate(&self, key: &str) -> Result<()> {
        let r = self.rotation();
        let orth = (r.transpose() * r - Matrix3::identity()).norm();
        if !(orth < 1e-6 && (r.determinant() - 1.0).abs() < 1e-6) {
            bail!(
                "{key}.R is not a rotation (|RᵀR − I| = {orth:.2e}, det {})",
                r.determinant()
            );
        }
        if !self.t.iter().all(|v| v.is_finite()) {
            bail!("{key}.T = {:?} must be finite", self.t);
        }
        Ok(())
    }
}

impl StereoFile {
    /// Read and check `path`; errors name it and the key.
    pub fn load(path: &Path) -> Result<Self> {
        let f: StereoFile = crate::csv_io::read_toml(path, "camera file")?;
        let ctx = || format!("camera file {}", path.display());
        f.cam1
            .validate()
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("{}: [cam1]", ctx()))?;
        f.cam2
            .validate()
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("{}: [cam2]", ctx()))?;
        f.stereo.validate("stereo").with_context(ctx)?;
        if let Some(w) = &f.world {
            w.validate("world").with_context(ctx)?;
        }
        Ok(f)
    }

    /// The two cameras with camera 1's frame as the reference.
    pub fn cameras(&self) -> [Camera; 2] {
        [
            Camera {
                intrinsics: self.cam1,
                r: Matrix3::identity(),
                t: Vector3::zeros(),
            },
            Camera {
                intrinsics: self.cam2,
                r: self.stereo.rotation(),
                t: self.stereo.translation(),
            },
        ]
    }

    /// The two cameras posed in the rig frame (`X_cam = R X_rig + t` each), when the file
    /// holds the rig frame (`[world]`).
    pub fn rig_cameras(&self) -> Option<[Camera; 2]> {
        let w = self.world.as_ref()?;
        let (rw, tw) = (w.rotation(), w.translation());
        let (r, t) = (self.stereo.rotation(), self.stereo.translation());
        Some([
            Camera {
                intrinsics: self.cam1,
                r: rw,
                t: tw,
            },
            Camera {
                intrinsics: self.cam2,
                r: r * rw,
                t: r * tw + t,
            },
        ])
    }

    /// The file of two cameras posed in the rig frame (`X_cam = R X_rig + t` each).
    pub fn of_rig_cameras(c: &[Camera; 2]) -> Self {
        // X_cam2 = R2 X_rig + t2 = R2 R1ᵀ (X_cam1 − t1) + t2.
        let r = c[1].r * c[0].r.transpose();
        let t = c[1].t - r * c[0].t;
        Self {
            cam1: c[0].intrinsics,
            cam2: c[1].intrinsics,
            stereo: Pose::of(&r, &t),
            world: Some(Pose::of(&c[0].r, &c[0].t)),
        }
    }
}

/// Options of `magservo generate stereo`.
#[derive(Debug, Clone, Args)]
pub struct GenerateStereoArgs {
    /// Output directory: left/ and right/ (frame_00000.png ...), truth.csv, stereo.toml.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Frames.
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    /// The robots are placed uniformly at random in a cube of this half side about the
    /// centre, independently in every frame, mm.
    #[arg(long, value_name = "MM", default_value_t = 3.0)]
    pub range_mm: f64,
    /// Smallest distance between the two robots' surfaces, mm (0 lets them touch; overlaps in
    /// a view, occlusions, happen at any value).
    #[arg(long, value_name = "MM", default_value_t = 0.2)]
    pub min_gap_mm: f64,
    /// Noise per colour channel, DN rms.
    #[arg(long, value_name = "DN", default_value_t = 2.0)]
    pub noise_dn: f64,
    /// Also write each camera's frames as a video, DIR/left.avi and DIR/right.avi (MJPEG at
    /// 25 Hz, lossy; feature `opencv`), for `track-stereo --left DIR/left.avi ...`.
    #[arg(long)]
    pub video: bool,
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    #[command(flatten)]
    pub seed: crate::args::SeedOption,
}

/// The two video files of `generate stereo --video` (feature `opencv`).
#[cfg(feature = "opencv")]
struct StereoVideos([magservo_datasets::video::RgbVideoWriter; 2]);

#[cfg(feature = "opencv")]
impl StereoVideos {
    fn create(dir: &Path, width: usize, height: usize) -> Result<Self> {
        use magservo_datasets::video::RgbVideoWriter;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let make = |side: &str| {
            RgbVideoWriter::create(&dir.join(format!("{side}.avi")), width, height, 25.0)
        };
        Ok(Self([make("left")?, make("right")?]))
    }
    fn push(&mut self, view: usize, img: &magservo_core::CameraImage) -> Result<()> {
        Ok(self.0[view].push(img)?)
    }
    fn finish(self) -> Result<()> {
        let [l, r] = self.0;
        l.finish()?;
        Ok(r.finish()?)
    }
}

/// Without `opencv` there is no video writer: `--video` is refused before anything is written.
#[cfg(not(feature = "opencv"))]
struct StereoVideos;

#[cfg(not(feature = "opencv"))]
impl StereoVideos {
    fn create(_: &Path, _: usize, _: usize) -> Result<Self> {
        bail!("--video needs the `opencv` feature (cargo run --features opencv -- generate stereo ...)")
    }
    fn push(&mut self, _: usize, _: &magservo_core::CameraImage) -> Result<()> {
        Ok(())
    }
    fn finish(self) -> Result<()> {
        Ok(())
    }
}

/// Largest number of frames `generate stereo` writes (24 MB of PNG per frame pair).
pub const MAX_STEREO_FRAMES: usize = 10_000;

/// Run `magservo generate stereo`.
pub fn run_generate(a: &GenerateStereoArgs) -> Result<String> {
    use crate::args::check_range;
    if !(1..=MAX_STEREO_FRAMES).contains(&a.frames) {
        bail!("--frames {}: must be 1 to {MAX_STEREO_FRAMES}", a.frames);
    }
    check_range("--range-mm", a.range_mm, 0.0, 10.0)?;
    check_range("--min-gap-mm", a.min_gap_mm, 0.0, 5.0)?;
    check_range("--noise-dn", a.noise_dn, 0.0, 100.0)?;
    let rig = crate::rig::load_multicoil(a.rig.file.as_deref())?;
    let radii = [
        rig.robots.radius_um[0] * 1e-6,
        rig.robots.radius_um[1] * 1e-6,
    ];
    let cams = batmag_cameras();
    let mut videos = if a.video {
        let (w, h) = (cams[0].intrinsics.width, cams[0].intrinsics.height);
        Some(StereoVideos::create(&a.out, w, h)?)
    } else {
        None
    };
    for side in ["left", "right"] {
        std::fs::create_dir_all(a.out.join(side))
            .with_context(|| format!("creating {}", a.out.join(side).display()))?;
    }
    let look = Look {
        noise_dn: a.noise_dn,
        ..Look::default()
    };
    let mut rng = magservo_datasets::beads::seeded_rng(a.seed.value);
    let truth_path = a.out.join("truth.csv");
    let mut truth = CsvRows::new(&truth_path, Partial::create(&truth_path)?, &TRUTH_COLUMNS)?;
    let half = a.range_mm * 1e-3;
    for f in 0..a.frames {
        let place = |rng: &mut magservo_datasets::beads::ImageRng| {
            Vector3::from_fn(|_, _| rng.random_range(-half..=half))
        };
        let p1 = place(&mut rng);
        let mut p2 = place(&mut rng);
        let mut tries = 0;
        while (p2 - p1).norm() < radii[0] + radii[1] + a.min_gap_mm * 1e-3 {
            p2 = place(&mut rng);
            tries += 1;
            if tries > 10_000 {
                bail!(
                    "--range-mm {} is too small for two robots {} mm apart",
                    a.range_mm,
                    a.min_gap_mm
                );
            }
        }
        let spheres = [
            DyedSphere {
                centre_m: p1,
                radius_m: radii[0],
                albedo: DYES[0],
            },
            DyedSphere {
                centre_m: p2,
                radius_m: radii[1],
                albedo: DYES[1],
            },
        ];
        for (v, (side, cam)) in ["left", "right"].iter().zip(&cams).enumerate() {
            let img = render(cam, &spheres, &look, &mut rng);
            let path = a.out.join(side).join(format!("frame_{f:05}.png"));
            write_png_rgb(&path, &img).with_context(|| format!("writing {}", path.display()))?;
            if let Some(vid) = videos.as_mut() {
                vid.push(v, &img)?;
            }
        }
        push_truth(&mut truth, &cams, f, &[(p1, radii[0]), (p2, radii[1])])?;
    }
    truth.into_inner()?.finish()?;
    if let Some(v) = videos {
        v.finish()?;
    }
    let file = StereoFile::of_rig_cameras(&cams);
    let mut text = String::from(
        "# The multi-coil twin's stereo cameras (magservo generate stereo): OpenCV's\n\
         # intrinsics per camera, X_cam2 = R X_cam1 + T, and the rig frame X_cam1 = R X_rig + T.\n",
    );
    text += &toml::to_string(&file)?;
    crate::csv_io::write_text(&a.out.join("stereo.toml"), &text)?;
    Ok(format!(
        "wrote {} frame pairs of 2048x2048 RGB to {}/left and {}/right{}, truth.csv and \
         stereo.toml\n",
        a.frames,
        a.out.display(),
        a.out.display(),
        if a.video {
            ", left.avi and right.avi"
        } else {
            ""
        }
    ))
}

/// Columns of a stereo scene's `truth.csv` (`generate stereo`, `servo --record`), what
/// `track-stereo --truth` reads: each robot's centre in camera 1's frame and the rig's, m, and
/// whether the two silhouettes touch in some view.
pub const TRUTH_COLUMNS: [&str; 9] = [
    "frame", "robot", "x_m", "y_m", "z_m", "rig_x_m", "rig_y_m", "rig_z_m", "overlap",
];

/// Write frame `f`'s truth rows: robot j (1-based in the file) at `robots[j]` = (centre in the
/// rig frame m, radius m), seen by `cams`.
pub fn push_truth<W: std::io::Write>(
    rows: &mut CsvRows<W>,
    cams: &[magservo_core::camera::Camera; 2],
    f: usize,
    robots: &[(Vector3<f64>, f64)],
) -> Result<()> {
    // Overlap: two silhouettes touch in some view (one may hide part of the other).
    let overlap = cams.iter().any(|c| {
        let disc = |(p, r): &(Vector3<f64>, f64)| {
            c.project(p)
                .map(|u| (u, c.intrinsics.fx * r / c.to_camera(p).z))
        };
        let discs: Vec<_> = robots.iter().filter_map(disc).collect();
        discs.iter().enumerate().any(|(i, (u1, r1))| {
            discs[i + 1..].iter().any(|(u2, r2)| {
                ((u1[0] - u2[0]).powi(2) + (u1[1] - u2[1]).powi(2)).sqrt() < r1 + r2
            })
        })
    });
    for (j, (p, _)) in robots.iter().enumerate() {
        let c = cams[0].to_camera(p);
        rows.push(&crate::cells![
            f,
            j + 1,
            c.x,
            c.y,
            c.z,
            p.x,
            p.y,
            p.z,
            u8::from(overlap)
        ])?;
    }
    Ok(())
}

/// Parse `--hsv ROBOT=H1:H2,S1:S2,V1:V2` (H in degrees, H1 > H2 wraps through 0°; S and V
/// in 0–1).
pub fn parse_hsv(s: &str) -> Result<(usize, HsvRange), String> {
    let (robot, ranges) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected ROBOT=H1:H2,S1:S2,V1:V2"))?;
    let robot: usize = robot
        .trim()
        .parse()
        .map_err(|_| format!("{s:?}: robot {robot:?} is not 1 or 2"))?;
    if !(1..=2).contains(&robot) {
        return Err(format!("{s:?}: robot {robot} is not 1 or 2"));
    }
    let range = parse_hsv_range(ranges).map_err(|e| format!("{s:?}: {e}"))?;
    Ok((robot - 1, range))
}

/// Parse `H1:H2,S1:S2,V1:V2` (H in degrees, H1 > H2 wraps through 0°; S and V in 0–1).
pub fn parse_hsv_range(s: &str) -> Result<HsvRange, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!("{s:?}: expected three ranges H1:H2,S1:S2,V1:V2"));
    }
    let pair = |p: &str| -> Result<[f64; 2], String> {
        let (a, b) = p
            .split_once(':')
            .ok_or_else(|| format!("range {p:?} is not LO:HI"))?;
        let f = |x: &str| {
            x.trim()
                .parse::<f64>()
                .map_err(|_| format!("{x:?} is not a number"))
        };
        Ok([f(a)?, f(b)?])
    };
    HsvRange::new(pair(parts[0])?, pair(parts[1])?, pair(parts[2])?).map_err(|e| e.to_string())
}

/// The twin's dyes' HSV ranges, robot 1 (red-orange) and robot 2 (blue), as `[cameras] hsv`
/// and `--hsv` write them.
pub const DEFAULT_HSV: [&str; 2] = ["340:35,0.45:1,0.08:1", "195:245,0.45:1,0.08:1"];

/// The twin's dyes' HSV ranges ([`DEFAULT_HSV`]).
pub fn default_ranges() -> [HsvRange; 2] {
    match (
        parse_hsv_range(DEFAULT_HSV[0]),
        parse_hsv_range(DEFAULT_HSV[1]),
    ) {
        (Ok(a), Ok(b)) => [a, b],
        // Constant, valid ranges.
        _ => unreachable!("default HSV ranges"),
    }
}

/// Options of `magservo track-stereo`.
#[derive(Debug, Clone, Args)]
#[command(mut_arg("rig", |a| a.help(
    "Multicoil rig file whose `[cameras] hsv` gives the robots' colours. Default: the built-in \
     rig (= rigs/batmag.toml).")))]
pub struct TrackStereoArgs {
    /// Camera file (`generate stereo` and `calibrate stereo` write one).
    #[arg(long, value_name = "FILE.toml")]
    pub cameras: PathBuf,
    /// Camera 1's images: a folder of PNG files (name order = frame order) or, with the
    /// `opencv` feature, a colour video file.
    #[arg(long, value_name = "DIR|VIDEO")]
    pub left: PathBuf,
    /// Camera 2's images, paired with --left frame by frame (by position in name order).
    #[arg(long, value_name = "DIR|VIDEO")]
    pub right: PathBuf,
    /// Output CSV: frame,robot,x_m,y_m,z_m,reproj_px,lost,occluded.
    #[arg(long, value_name = "FILE.csv")]
    pub out: PathBuf,
    /// A robot's HSV range, ROBOT=H1:H2,S1:S2,V1:V2 (H in degrees, H1 > H2 wraps through 0°;
    /// S, V in 0–1); repeat for robot 2. Default: the rig's `[cameras] hsv` (built in: the
    /// twin's dyes, 1=340:35,0.45:1,0.08:1 and 2=195:245,0.45:1,0.08:1).
    #[arg(long, value_name = "RANGE", value_parser = parse_hsv)]
    pub hsv: Vec<(usize, HsvRange)>,
    #[command(flatten)]
    pub rig: crate::args::RigOption,
    /// Positions in the camera file's rig frame (`[world]`) instead of camera 1's.
    #[arg(long)]
    pub world: bool,
    /// Smallest blob, px.
    #[arg(long, value_name = "PX", default_value_t = 20)]
    pub min_area_px: usize,
    /// Each view's image centre is the blob's centroid (002's pipeline) rather than the circle
    /// fitted to its sub-pixel outline; the centroid lies ~0.15 px towards the light (on the
    /// twin's scenes 4–5 µm rms against 0.3–0.4 µm).
    #[arg(long)]
    pub centroid: bool,
    /// Ground truth (generate stereo's truth.csv): print the error per robot.
    #[arg(long, value_name = "FILE.csv")]
    pub truth: Option<PathBuf>,
    /// Print the summary as one JSON object: `frames`, `out` and per robot `robot`, `lost`,
    /// `occluded` and, with --truth, `unoccluded_frames`, `error_rms_um`, `occluded_frames`,
    /// `occluded_error_rms_um` (camera 1's frame, or the rig's with --world).
    #[arg(long)]
    pub json: bool,
}

/// One camera's images for `track-stereo`: a folder of PNG files (name order = frame order)
/// or, with the `opencv` feature, a colour video file.
enum ViewInput {
    Folder(Vec<PathBuf>),
    #[cfg(feature = "opencv")]
    Video(PathBuf, Box<magservo_datasets::video::VideoSource>),
}

impl ViewInput {
    /// `path` of option `opt`: a folder, else a video.
    fn open(opt: &str, path: &Path) -> Result<Self> {
        if path.is_dir() {
            return Ok(Self::Folder(image_files(path)?));
        }
        #[cfg(feature = "opencv")]
        {
            let v = magservo_datasets::video::VideoSource::open_file(path)
                .with_context(|| format!("{opt} {}", path.display()))?;
            Ok(Self::Video(path.to_path_buf(), Box::new(v)))
        }
        #[cfg(not(feature = "opencv"))]
        bail!(
            "{opt} {}: not a folder; video files need the `opencv` feature \
             (cargo run --features opencv -- track-stereo ...)",
            path.display()
        )
    }

    /// Images in all, when known before reading (a folder).
    fn len(&self) -> Option<usize> {
        match self {
            Self::Folder(f) => Some(f.len()),
            #[cfg(feature = "opencv")]
            Self::Video(..) => None,
        }
    }

    /// Frame `f` (read in order); None after the last.
    fn next(&mut self, f: usize) -> Result<Option<magservo_core::CameraImage>> {
        match self {
            Self::Folder(files) => files
                .get(f)
                .map(|p| read_png_rgb(p).with_context(|| format!("frame {f}")))
                .transpose(),
            #[cfg(feature = "opencv")]
            Self::Video(path, v) => v
                .next_rgb()
                .with_context(|| format!("{} frame {f}", path.display())),
        }
    }

    /// What frame `f` is, for messages.
    fn name(&self, f: usize) -> String {
        match self {
            Self::Folder(files) => files
                .get(f)
                .map_or(String::new(), |p| p.display().to_string()),
            #[cfg(feature = "opencv")]
            Self::Video(path, _) => format!("{} frame {f}", path.display()),
        }
    }
}

/// Run `magservo track-stereo`.
pub fn run_track(a: &TrackStereoArgs) -> Result<String> {
    crate::csv_io::refuse_overwrite(&a.out, &[a.cameras.as_path()])?;
    let file = StereoFile::load(&a.cameras)?;
    if a.world && file.world.is_none() {
        bail!(
            "--world: camera file {} has no [world] pose",
            a.cameras.display()
        );
    }
    let cams = file.cameras();
    let mut ranges = crate::rig::load_multicoil(a.rig.file.as_deref())?.colour_ranges()?;
    for (j, r) in &a.hsv {
        ranges[*j] = *r;
    }
    let classes: Vec<ColourClass> = ranges.iter().map(|r| ColourClass::new(*r)).collect();
    let mut left = ViewInput::open("--left", &a.left)?;
    let mut right = ViewInput::open("--right", &a.right)?;
    if left.len() == Some(0) {
        bail!("--left {}: no images", a.left.display());
    }
    if let (Some(l), Some(r)) = (left.len(), right.len()) {
        if l != r {
            bail!(
                "--left {} has {l} images, --right {} has {r}: the views pair by name order",
                a.left.display(),
                a.right.display(),
            );
        }
    }
    let truth = match &a.truth {
        Some(p) => Some(truth_by_frame(&crate::csv_io::read_table(
            p,
            &["frame", "robot", "x_m", "y_m", "z_m"],
        )?)),
        None => None,
    };
    let to_out = |x: Vector3<f64>| match (&file.world, a.world) {
        (Some(w), true) => Pose::rotation(w).transpose() * (x - Pose::translation(w)),
        _ => x,
    };
    let partial = Partial::create(&a.out)?;
    let mut out = CsvRows::new(
        &a.out,
        partial,
        &[
            "frame",
            "robot",
            "x_m",
            "y_m",
            "z_m",
            "reproj_px",
            "lost",
            "occluded",
        ],
    )?;
    let settings = StereoSettings {
        min_area_px: a.min_area_px,
        subpixel_edges: !a.centroid,
        ..StereoSettings::default()
    };
    let mut last: Option<Vec<Vector3<f64>>> = None;
    // Per robot, squared error and count over [unoccluded, occluded] frames.
    let mut err2 = [[0.0f64; 2]; 2];
    let mut nerr = [[0usize; 2]; 2];
    let mut lost = [0usize; 2];
    let mut occluded = [0usize; 2];
    let mut frames = 0;
    for f in 0.. {
        let (il, ir) = match (left.next(f)?, right.next(f)?) {
            (Some(l), Some(r)) => (l, r),
            (None, None) => break,
            (l, _) => bail!(
                "{} ends at frame {f} and {} goes on: the views pair frame by frame",
                if l.is_none() { "--left" } else { "--right" },
                if l.is_none() { "--right" } else { "--left" },
            ),
        };
        frames += 1;
        let fixes = track_pair(
            &cams,
            [&il, &ir],
            &classes,
            None,
            last.as_deref(),
            &settings,
        )
        .with_context(|| format!("frame {f} ({})", left.name(f)))?;
        let mut now = Vec::new();
        for (j, fix) in fixes.iter().enumerate() {
            let cells = match fix.pos_m {
                Some(x) => {
                    now.push(x);
                    let o = to_out(x);
                    if let Some(t) = &truth {
                        if let Some(want) = t.get(&(f, j + 1)) {
                            let k = usize::from(fix.occluded);
                            err2[j][k] += (x - want).norm_squared();
                            nerr[j][k] += 1;
                        }
                    }
                    occluded[j] += usize::from(fix.occluded);
                    crate::cells![
                        f,
                        j + 1,
                        o.x,
                        o.y,
                        o.z,
                        fix.reproj_px,
                        0,
                        u8::from(fix.occluded)
                    ]
                }
                None => {
                    lost[j] += 1;
                    now.push(
                        last.as_ref()
                            .and_then(|v| v.get(j).copied())
                            .unwrap_or_default(),
                    );
                    crate::cells![f, j + 1, "", "", "", "", 1, 0]
                }
            };
            out.push(&cells)?;
        }
        last = Some(now);
    }
    if frames == 0 {
        bail!("--left {}: no images", a.left.display());
    }
    out.into_inner()?.finish()?;
    if a.json {
        let rms = |j: usize, k: usize| (err2[j][k] / nerr[j][k].max(1) as f64).sqrt() * 1e6;
        let robots: Vec<serde_json::Value> = (0..2)
            .map(|j| {
                let mut r = serde_json::json!({
                    "robot": j + 1,
                    "lost": lost[j],
                    "occluded": occluded[j],
                });
                if truth.is_some() {
                    r["unoccluded_frames"] = nerr[j][0].into();
                    r["error_rms_um"] = rms(j, 0).into();
                    r["occluded_frames"] = nerr[j][1].into();
                    r["occluded_error_rms_um"] = rms(j, 1).into();
                }
                r
            })
            .collect();
        let j = serde_json::json!({
            "frames": frames,
            "out": a.out.display().to_string(),
            "robots": robots,
        });
        return Ok(format!("{j}\n"));
    }
    let mut s = format!("tracked {} frame pairs into {}\n", frames, a.out.display());
    for j in 0..2 {
        s += &format!(
            "robot {}: lost in {} frames, occluded in {}",
            j + 1,
            lost[j],
            occluded[j]
        );
        if truth.is_some() {
            let rms = |k: usize| (err2[j][k] / nerr[j][k].max(1) as f64).sqrt() * 1e6;
            s += &format!(
                "; error against truth {:.1} µm rms over {} unoccluded frames, {:.1} µm rms \
                 over {} occluded",
                rms(0),
                nerr[j][0],
                rms(1),
                nerr[j][1]
            );
        }
        s += "\n";
    }
    Ok(s)
}

/// The truth table's positions (camera 1's frame, m) by (frame, robot from 1); `read_table`
/// has required frame, robot, x_m, y_m, z_m as its first five columns.
fn truth_by_frame(
    t: &crate::csv_io::Table,
) -> std::collections::HashMap<(usize, usize), Vector3<f64>> {
    t.rows
        .iter()
        .map(|r| {
            (
                (r[0] as usize, r[1] as usize),
                Vector3::new(r[2], r[3], r[4]),
            )
        })
        .collect()
}
