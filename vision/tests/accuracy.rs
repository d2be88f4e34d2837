//! Localisation accuracy on images of the physical bead model (issue 4's acceptance figures):
//! lateral bias < 0.0005 px, lateral precision within 1.2x of the Cramér–Rao bound, z bias
//! < 0.5 nm and z precision < 1 nm rms from a table of 100 nm steps, out-of-range z reported,
//! drift compensation against stage drift and vibration.

use std::sync::OnceLock;

use magservo_core::Frame;
use magservo_datasets::beads::{
    expected_electrons, render, seeded_rng, zstack, BeadModel, BeadOptics, BeadScene, Sensor,
};
use magservo_vision::drift::DriftCompensator;
use magservo_vision::locate::Localizer;
use magservo_vision::tracker::{DualBeadTracker, TrackerConfig};
use magservo_vision::zlut::ZLut;
use nalgebra::Vector3;

const SIZE: usize = 128;
const C: f64 = 64.0;

fn model() -> &'static BeadModel {
    static M: OnceLock<BeadModel> = OnceLock::new();
    M.get_or_init(|| BeadModel::new(&BeadOptics::default()).expect("default optics"))
}

/// 16-bit, 1 e⁻/DN: quantisation is 10⁻⁴ of the background.
fn exact() -> Sensor {
    Sensor {
        noiseless: true,
        bit_depth: 16,
        gain_e_per_dn: 1.0,
        ..Sensor::default()
    }
}

/// A table from -7 to -4 µm in 100 nm steps, 125 knots of 0.5 px (62 px disc).
fn lut() -> &'static ZLut {
    static L: OnceLock<ZLut> = OnceLock::new();
    L.get_or_init(|| {
        let z: Vec<f64> = (0..31).map(|i| -7e-6 + i as f64 * 100e-9).collect();
        let stack = zstack(model(), &exact(), SIZE, C, C, &z, &mut seeded_rng(0));
        ZLut::from_stack(&stack, &z, C, C, 125, 0.5).expect("table from the z-stack")
    })
}

fn frame(sensor: &Sensor, x: f64, y: f64, z: f64, seed: u64) -> Frame {
    let scene = BeadScene {
        beads: vec![(x, y, z)],
    };
    render(
        model(),
        sensor,
        SIZE,
        SIZE,
        &scene,
        0,
        0.0,
        &mut seeded_rng(seed),
    )
}

#[test]
fn lateral_and_axial_bias_on_noiseless_images() {
    let mut loc = Localizer::new(lut().clone());
    loc.passes = 6;
    loc.converged_px = 0.0;
    let mut worst_xy: f64 = 0.0;
    let mut worst_z: f64 = 0.0;
    for (i, &(fx, fy)) in [
        (0.0, 0.0),
        (0.125, -0.25),
        (0.25, 0.375),
        (-0.4, 0.1),
        (0.5, -0.5),
        (0.31, 0.07),
    ]
    .iter()
    .enumerate()
    {
        // z between table entries at several fractions of a step.
        let z = -6.5e-6 + i as f64 * 0.437e-6;
        let (x, y) = (C + fx, C + fy);
        let l = loc
            .locate(&frame(&exact(), x, y, z, 1), C, C, None)
            .unwrap();
        worst_xy = worst_xy.max((l.x_px - x).abs()).max((l.y_px - y).abs());
        worst_z = worst_z.max((l.z_m.unwrap() - z).abs());
    }
    // Issue 4: bias below 0.0005 px and 0.5 nm. Measured: ~1e-5 px and < 0.1 nm; what is left
    // is the six-point z interpolation and the 0.5 px knots of the radial spline.
    assert!(worst_xy < 5e-4, "lateral bias {worst_xy} px");
    assert!(worst_z < 0.5e-9, "z bias {} nm", worst_z * 1e9);
}

/// Fisher information of x from the image model: Σ (∂μ/∂x)² / (μ + σ_read²), electrons.
fn cramer_rao_x_px(x: f64, y: f64, z: f64) -> f64 {
    let s = Sensor::default();
    let e = |x: f64| {
        let scene = BeadScene {
            beads: vec![(x, y, z)],
        };
        expected_electrons(model(), s.background_e, SIZE, SIZE, &scene)
    };
    let h = 0.01;
    let (p, m, c) = (e(x + h), e(x - h), e(x));
    let fi: f64 = (0..c.len())
        .map(|i| ((p[i] - m[i]) / (2.0 * h)).powi(2) / (c[i] + s.read_noise_e.powi(2)))
        .sum();
    1.0 / fi.sqrt()
}

#[test]
fn precision_near_the_cramer_rao_bound() {
    let (x, y, z) = (C + 0.3, C - 0.2, -5.37e-6);
    // 10⁴ e⁻ per background pixel, 10 e⁻ read noise, 16-bit at 1 e⁻/DN.
    let noisy = Sensor {
        bit_depth: 16,
        gain_e_per_dn: 1.0,
        ..Sensor::default()
    };
    let loc = Localizer::new(lut().clone());
    let n = 400;
    let mut dx = Vec::with_capacity(n);
    let mut dy = Vec::with_capacity(n);
    let mut dz = Vec::with_capacity(n);
    for k in 0..n {
        let f = frame(&noisy, x, y, z, 100 + k as u64);
        let l = loc.locate(&f, x, y, Some(z)).unwrap();
        dx.push(l.x_px - x);
        dy.push(l.y_px - y);
        dz.push(l.z_m.unwrap() - z);
    }
    let stats = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let s = (v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
        (m, s)
    };
    let crb = cramer_rao_x_px(x, y, z);
    // The bound of this model at 60x, 10⁴ e⁻: 0.00054 px here (issue 4 quotes ~0.0007 px for
    // its reference model; the figure depends on the bead's index, z and the ROI).
    assert!((0.0003..0.0010).contains(&crb), "CRB {crb}");
    let (mx, sx) = stats(&dx);
    let (my, sy) = stats(&dy);
    let (mz, sz) = stats(&dz);
    // 400 samples: the std's relative standard error is 1/√(2·399) = 3.5%, so 1.2 leaves ~2σ
    // above the measured 1.11 (the fit uses the 62 px disc, the bound the whole 128² ROI).
    assert!(
        sx / crb < 1.2 && sy / crb < 1.2,
        "std {sx} {sy} vs CRB {crb}"
    );
    // Means: within 4 standard errors of zero.
    let se = crb / (n as f64).sqrt();
    assert!(mx.abs() < 4.0 * se && my.abs() < 4.0 * se, "mean {mx} {my}");
    // z: under 1 nm rms (measured 0.22 nm), mean within 4 standard errors and 0.5 nm.
    assert!(sz < 1e-9, "z std {} nm", sz * 1e9);
    assert!(
        mz.abs() < (4.0 * sz / (n as f64).sqrt()).clamp(0.1e-9, 0.5e-9),
        "z mean {mz}"
    );
}

#[test]
fn outside_the_table_is_reported() {
    let loc = Localizer::new(lut().clone());
    // -7.0 … -4.0 µm table, usable -6.8 … -4.2 µm.
    for z in [-8e-6, -3e-6, -6.9e-6] {
        let l = loc
            .locate(&frame(&exact(), C, C, z, 2), C, C, None)
            .unwrap();
        assert_eq!(l.z_m, None, "z = {z}");
    }
}

#[test]
fn drift_and_vibration_cancel_in_the_dual_bead_position() {
    // Control bead held still in the workspace, reference bead stuck on the coverslip; the
    // stage drifts 40 nm/s in x, -25 nm/s in y, 10 nm/s in z and vibrates ±15 nm at 7 Hz.
    let (w, h) = (400, 160);
    let px = BeadOptics::default().sample_pixel_m();
    let zs: Vec<f64> = (0..31).map(|i| -7e-6 + i as f64 * 100e-9).collect();
    let stack = zstack(model(), &exact(), SIZE, C, C, &zs, &mut seeded_rng(0));
    let lut = ZLut::from_stack(&stack, &zs, C, C, 61, 0.5).unwrap();
    let control = Vector3::new(270.0, 80.0, -5.2e-6);
    let reference = Vector3::new(110.0, 80.0, -6.1e-6);
    let compensator = DriftCompensator {
        sample_pixel_m: px,
        reference_pos_m: Vector3::zeros(),
    };
    let mut tracker = DualBeadTracker::new(
        lut,
        TrackerConfig::default(),
        compensator,
        (control.x, control.y),
        (reference.x, reference.y),
    );
    let sensor = Sensor::default();
    let mut rng = seeded_rng(4);
    let (mut raw, mut comp) = (Vec::new(), Vec::new());
    for k in 0..120u64 {
        let t = k as f64 * 0.05;
        let vib = 15e-9 * (2.0 * std::f64::consts::PI * 7.0 * t).sin();
        let d = Vector3::new(40e-9 * t + vib, -25e-9 * t + vib, 10e-9 * t + vib);
        let shift = |p: &Vector3<f64>| (p.x + d.x / px, p.y + d.y / px, p.z + d.z);
        let scene = BeadScene {
            beads: vec![shift(&control), shift(&reference)],
        };
        let f = render(model(), &sensor, w, h, &scene, k, t, &mut rng);
        let out = tracker.process(&f).unwrap();
        let c = out.observations[0];
        raw.push(Vector3::new(c.x_px * px, c.y_px * px, c.z_m.unwrap()));
        comp.push(out.position.pos_m);
    }
    let spread = |v: &[Vector3<f64>], axis: usize| {
        let a: Vec<f64> = v.iter().map(|p| p[axis]).collect();
        a.iter().cloned().fold(f64::MIN, f64::max) - a.iter().cloned().fold(f64::MAX, f64::min)
    };
    for axis in 0..3 {
        let (r, c) = (spread(&raw, axis), spread(&comp, axis));
        // The raw control track moves with the stage (60-240 nm over 6 s); the compensated one
        // stays within the two beads' tracking noise (a few nm peak to peak).
        assert!(r > 50e-9, "axis {axis}: raw spread {r}");
        assert!(
            c < 0.1 * r && c < 8e-9,
            "axis {axis}: compensated {c} vs raw {r}"
        );
    }
    // And it is the true separation.
    let last = comp.last().unwrap();
    let truth = Vector3::new(
        (control.x - reference.x) * px,
        (control.y - reference.y) * px,
        control.z - reference.z,
    );
    assert!((last - truth).norm() < 5e-9, "{last} vs {truth}");
}

/// One weighted Gauss–Newton pass of the joint x-y-z fit from a z 10 nm off (the
/// localiser's `converged_z_m`) and a centre 0.03 px off: what is left is well under the
/// precision figures above (measured: 0.015-0.022 nm and < 6e-5 px; from 20 nm 0.04-0.06 nm).
#[test]
fn one_pass_from_ten_nanometres_off_converges() {
    use magservo_vision::fit3d::pass_3d;
    for &z in &[-5.37e-6, -6.03e-6, -4.71e-6] {
        let f = frame(&exact(), C + 0.3, C - 0.2, z, 1);
        let (x0, y0) = (C + 0.33, C - 0.22);
        let first = pass_3d(&f, x0, y0, &lut().frame_table(z + 10e-9, None).unwrap()).unwrap();
        let fit = Some((first.gain, first.background));
        let s = pass_3d(&f, x0, y0, &lut().frame_table(z + 10e-9, fit).unwrap()).unwrap();
        let dz = z + 10e-9 + s.dz_m - z;
        assert!(dz.abs() < 0.05e-9, "z {z}: {} nm left", dz * 1e9);
        assert!((x0 + s.dx - C - 0.3).abs() < 1e-4 && (y0 + s.dy - C + 0.2).abs() < 1e-4);
        assert!(s.r_squared > 0.9999, "R² {}", s.r_squared);
    }
}

/// A z hint far from the bead (a jump between frames, a wrong hint): the local fit's step
/// exceeds a table step, z restarts from the profile match over the table, and the result is
/// as exact as with a good hint.
#[test]
fn a_far_z_hint_is_recovered() {
    let loc = Localizer::new(lut().clone());
    let (x, y, z) = (C + 0.2, C - 0.1, -5.37e-6);
    let f = frame(&exact(), x, y, z, 1);
    for hint in [z + 1.0e-6, z - 0.8e-6, z + 0.25e-6] {
        let l = loc.locate(&f, C, C, Some(hint)).unwrap();
        let dz = l.z_m.unwrap() - z;
        assert!(dz.abs() < 0.1e-9, "hint {hint}: z off by {} nm", dz * 1e9);
        assert!((l.x_px - x).abs() < 1e-4 && (l.y_px - y).abs() < 1e-4);
    }
}

#[test]
fn the_dual_bead_tracker_reacquires_a_bead_after_a_jump_in_the_same_frame() {
    // Issue 15: the control bead steps by up to 3.6 px and 1.8 µm in z between frames (within
    // the 4 px jump limit). The tracked start converges to a wrong minimum; the tracker must redo
    // the fit from scratch in that frame and report the true position, not a wrong one.
    let (w, h) = (400, 160);
    let zs: Vec<f64> = (0..31).map(|i| -7e-6 + i as f64 * 100e-9).collect();
    let stack = zstack(model(), &exact(), SIZE, C, C, &zs, &mut seeded_rng(0));
    // A 55 px disc, as `calibrate zlut` picks for a 128x128 z-stack (a wider disc makes a wrong
    // minimum after a jump likelier: with it the tracked start alone is 11 nm off in frame 5).
    let lut = ZLut::from_stack(&stack, &zs, C, C, 111, 0.5).unwrap();
    let px = BeadOptics::default().sample_pixel_m();
    let reference = (110.0, 80.0, -6.1e-6);
    let before = (270.0, 80.0, -6.4e-6);
    // A seeded random walk of jumps: 2.5-3.9 px in a random direction and z anywhere in the
    // table's usable range, every frame.
    let mut state = 0x9E37_79B9_7F4A_7C15_u64;
    let mut u = || {
        // xorshift64*: a uniform number in [0, 1), deterministic.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut path = vec![before];
    for _ in 0..40 {
        let (x, y, _) = *path.last().unwrap();
        let (r, phi) = (2.5 + 1.4 * u(), std::f64::consts::TAU * u());
        let (nx, ny) = (x + r * phi.cos(), y + r * phi.sin());
        // Stay near the start so the reference's and the frame's edges are not in the way.
        let (nx, ny) = if (nx - 270.0).hypot(ny - 80.0) > 12.0 {
            (x - r * phi.cos(), y - r * phi.sin())
        } else {
            (nx, ny)
        };
        path.push((nx, ny, -6.7e-6 + 2.4e-6 * u()));
    }
    let mut tracker = DualBeadTracker::new(
        lut,
        TrackerConfig::default(),
        DriftCompensator {
            sample_pixel_m: px,
            reference_pos_m: Vector3::zeros(),
        },
        (before.0, before.1),
        (reference.0, reference.1),
    );
    let sensor = Sensor::default();
    let mut rng = seeded_rng(11);
    for (k, bead) in path.into_iter().enumerate() {
        let scene = BeadScene {
            beads: vec![bead, reference],
        };
        let f = render(model(), &sensor, w, h, &scene, k as u64, 0.0, &mut rng);
        let out = tracker.process(&f).expect("tracked");
        let c = out.observations[0];
        // Shot noise at 10⁴ e⁻: ~0.001 px and ~0.3 nm rms; a wrong minimum is off by tenths
        // of a pixel and tens of nm.
        assert!(
            (c.x_px - bead.0).abs() < 0.01,
            "frame {k}: x {} vs {}",
            c.x_px,
            bead.0
        );
        assert!(
            (c.y_px - bead.1).abs() < 0.01,
            "frame {k}: y {} vs {}",
            c.y_px,
            bead.1
        );
        let z = c.z_m.expect("z in the table");
        assert!((z - bead.2).abs() < 5e-9, "frame {k}: z {z} vs {}", bead.2);
    }
}
