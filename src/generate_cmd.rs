//! `magservo generate` and its `generate beads`: synthetic off-focus bead image sequences with
//! ground truth (the other kinds dispatch to their own modules).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use magservo_datasets::beads::{render, seeded_rng, BeadModel, BeadOptics, Sensor};
use magservo_datasets::sequence::{BeadSequence, SequenceKind};
use magservo_datasets::tiff_stack::TiffStackWriter;

use crate::args::parse_size;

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
