//! Speed of the 3-D bead localisation (001 II.B–C), single core:
//! * `locate_3d_roi128`: one bead, 128×128 ROI, tracked from the previous frame's x-y-z and fit
//!   with the bead 0.03 px away (the servo's per-tick Brownian step is ~0.035 px rms): one pass
//!   of the joint x-y-z fit — issue 4 target 20,000/s;
//! * `frame_256x120_with_search`: a 256×120 frame, coarse bead search over the whole frame
//!   then 3-D localisation from scratch (no z, no previous fit) — the paper's FPGA rate is
//!   10,000 frames/s;
//! * `dual_512x512`: the servo's dual-bead frame (control + reference bead), both in 3-D and
//!   drift-compensated, alternating between two frames with the control bead 0.03 px apart —
//!   target 5,000 frames/s;
//! * `sum_roi128` (baseline): one pass summing the 128×128 ROI's pixels, the memory-bound floor
//!   that the figures above are quoted against (ratios survive a noisy shared machine).
//!
//! `cargo bench -p magservo-vision` (criterion prints each rate as `thrpt`, elements/s).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use magservo_core::Frame;
use magservo_datasets::beads::{
    render, seeded_rng, zstack, BeadModel, BeadOptics, BeadScene, Sensor,
};
use magservo_vision::drift::DriftCompensator;
use magservo_vision::locate::Localizer;
use magservo_vision::register::find_beads;
use magservo_vision::tracker::{DualBeadTracker, TrackerConfig};
use magservo_vision::zlut::ZLut;
use nalgebra::Vector3;

fn lut(model: &BeadModel, knots: usize) -> ZLut {
    let exact = Sensor {
        noiseless: true,
        bit_depth: 16,
        gain_e_per_dn: 1.0,
        ..Sensor::default()
    };
    let z: Vec<f64> = (0..41).map(|i| -7.5e-6 + i as f64 * 100e-9).collect();
    let stack = zstack(model, &exact, 128, 64.0, 64.0, &z, &mut seeded_rng(0));
    ZLut::from_stack(&stack, &z, 64.0, 64.0, knots, 0.5).expect("table")
}

fn frame(model: &BeadModel, w: usize, h: usize, beads: Vec<(f64, f64, f64)>) -> Frame {
    render(
        model,
        &Sensor::default(),
        w,
        h,
        &BeadScene { beads },
        0,
        0.0,
        &mut seeded_rng(1),
    )
}

fn benches(c: &mut Criterion) {
    // One element per iteration: criterion's `thrpt` line is the rate (ROIs or frames per s).
    let mut c = c.benchmark_group("tracking");
    c.throughput(Throughput::Elements(1));
    let model = BeadModel::new(&BeadOptics::default()).expect("model");
    let z = -5.43e-6;

    let f128 = frame(&model, 128, 128, vec![(64.3, 63.8, z)]);
    c.bench_function("sum_roi128", |b| {
        b.iter(|| {
            black_box(&f128)
                .pixels
                .iter()
                .map(|&p| p as u64)
                .sum::<u64>()
        })
    });
    let loc = Localizer::new(lut(&model, 121));
    let prev = loc.locate(&f128, 64.3, 63.8, Some(z)).expect("located");
    c.bench_function("locate_3d_roi128", |b| {
        b.iter(|| loc.locate_tracked(black_box(&f128), 64.32, 63.78, Some(z + 3e-9), prev.fit))
    });

    // 256×120: the disc must fit the 120 rows (56 px radius).
    let loc_small = Localizer::new(lut(&model, 113));
    let f256 = frame(&model, 256, 120, vec![(131.4, 59.6, z)]);
    c.bench_function("frame_256x120_with_search", |b| {
        b.iter(|| {
            let found = find_beads(black_box(&f256), 12.0, 1);
            let (x, y) = found[0];
            loc_small.locate(&f256, x, y, None)
        })
    });

    let dual = |dx: f64| {
        frame(
            &model,
            512,
            512,
            vec![(320.2 + dx, 256.7 - dx, z), (132.6, 255.1, z - 1.0e-6)],
        )
    };
    let (f512a, f512b) = (dual(0.0), dual(0.03));
    let mut tracker = DualBeadTracker::new(
        lut(&model, 121),
        TrackerConfig::default(),
        DriftCompensator {
            sample_pixel_m: BeadOptics::default().sample_pixel_m(),
            reference_pos_m: Vector3::zeros(),
        },
        (320.0, 256.5),
        (132.5, 255.0),
    );
    let mut flip = false;
    c.bench_function("dual_512x512", |b| {
        b.iter(|| {
            flip = !flip;
            let f = if flip { &f512a } else { &f512b };
            tracker.process(black_box(f)).expect("tracked")
        })
    });
    c.finish();
}

criterion_group! {
    name = tracking;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = benches
}
criterion_main!(tracking);
