//! One lock-step tick of the hexapole twin on the image path, the main job's loop body
//! (`servo`, hold, default rig): the twin's camera (physics substeps and the 512×512 frame
//! with the control and the reference bead), the dual-bead tracker, and the control chain
//! (controller, allocation, guard), then the coils. Issue 15's goal is 3,200 ticks/s (312 µs
//! a tick). The stages are timed too, each as its share of whole ticks (so the bead stays
//! held): `camera` (physics substeps and render), `tracker` (both beads) and `control`.
//!
//! `cargo bench --bench twin_tick`
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use magservo::pipeline::{build_stages, twin_estimator, ControlStage, HexEstimator};
use magservo::rig::load_hexapole;
use magservo::runtime::{Acquire, Controller, Estimator, TickOutcome};
use magservo_core::{CoilDriver, Frame};
use magservo_sim::hexapole::HexapoleTwin;

/// One tick, and the time of each of its three stages.
fn tick(
    camera: &mut impl Acquire<Item = Frame>,
    estimator: &mut HexEstimator,
    control: &mut ControlStage,
    coils: &mut dyn CoilDriver,
) -> [Duration; 3] {
    let t0 = Instant::now();
    let frame = camera.acquire().unwrap().unwrap();
    let t1 = Instant::now();
    let est = estimator.estimate(&frame);
    let t2 = Instant::now();
    let rec = control.control(&frame, est);
    coils.apply(rec.command()).unwrap();
    let t3 = Instant::now();
    assert!(rec.fault().is_none(), "{:?}", rec.fault());
    black_box(&rec);
    [t1 - t0, t2 - t1, t3 - t2]
}

fn bench(c: &mut Criterion) {
    let rig = load_hexapole(None).unwrap();
    let mut twin = HexapoleTwin::new(rig.twin_config(1).unwrap()).unwrap();
    let (track, mut control, _) = build_stages(&rig, &mut twin).unwrap();
    let (mut camera, mut coils, handle) = twin.into_handles();
    let mut estimator = twin_estimator(&rig, track, &handle, 1).unwrap();
    // Past the ramp to the set-point and the z cache's first nodes.
    for _ in 0..300 {
        tick(&mut camera, &mut estimator, &mut control, &mut coils);
    }
    c.bench_function("twin_tick", |b| {
        b.iter(|| tick(&mut camera, &mut estimator, &mut control, &mut coils))
    });
    // Each stage's share of whole ticks (the bead stays held).
    for (k, name) in ["camera", "tracker", "control"].into_iter().enumerate() {
        c.bench_function(name, |b| {
            b.iter_custom(|n| {
                (0..n)
                    .map(|_| tick(&mut camera, &mut estimator, &mut control, &mut coils)[k])
                    .sum()
            })
        });
    }
}

criterion_group! {
    name = group;
    config = Criterion::default().sample_size(30);
    targets = bench
}
criterion_main!(group);
