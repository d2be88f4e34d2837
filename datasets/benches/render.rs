//! Speed of the twin camera's frame, single core: the servo's 512×512 frame with the control
//! bead and the reference bead (default optics and sensor, beads drawn out to 100 px), by the
//! exact renderer (`render`: two normal deviates per pixel) and by `FastCamera` (the same
//! expected image; background pixels from the guide-table sampler, bead pixels one deviate).
//! Baseline in the same run: `draw_u64_262k`, one 64-bit draw per pixel of the frame.
//!
//! `cargo bench -p magservo-datasets`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use magservo_datasets::beads::{
    render, seeded_rng, BeadModel, BeadOptics, BeadScene, FastCamera, Sensor,
};
use magservo_datasets::noise::LaneRng;
use rand::{Rng, RngCore};
use rand_distr::StandardNormal;

fn benches(c: &mut Criterion) {
    let mut c = c.benchmark_group("render");
    let model = BeadModel::new(&BeadOptics::default())
        .expect("model")
        .with_z_cache(10e-9);
    let sensor = Sensor::default();
    let scene = BeadScene {
        beads: vec![(320.2, 256.1, 6.02e-6), (132.5, 256.0, 6.0e-6)],
    };
    let mut rng = seeded_rng(1);
    c.bench_function("draw_u64_262k", |b| {
        b.iter(|| {
            let mut x = 0u64;
            for _ in 0..512 * 512 {
                x ^= rng.next_u64();
            }
            black_box(x)
        })
    });
    // The bead pixels' deviates: 64k of them, by rand_distr's ziggurat on one generator and
    // by the crate's ziggurat on four lanes (`LaneRng::fill_normal`, its AVX2 copy where the
    // CPU has it).
    let mut xi = vec![0.0f64; 1 << 16];
    c.bench_function("normal_64k_ziggurat", |b| {
        b.iter(|| {
            for v in xi.iter_mut() {
                *v = rng.sample(StandardNormal);
            }
            black_box(xi[17])
        })
    });
    c.bench_function("normal_64k_lanes", |b| {
        let mut lanes = LaneRng::from_rng(&mut rng);
        b.iter(|| {
            lanes.fill_normal(&mut xi);
            black_box(xi[17])
        })
    });
    c.bench_function("exact_512x512", |b| {
        b.iter(|| {
            render(
                &model,
                &sensor,
                512,
                512,
                black_box(&scene),
                0,
                0.0,
                &mut rng,
            )
        })
    });
    let cam = FastCamera::new(&sensor);
    c.bench_function("fast_512x512", |b| {
        b.iter(|| cam.render(&model, 512, 512, black_box(&scene), 0, 0.0, &mut rng))
    });
    let empty = BeadScene { beads: vec![] };
    c.bench_function("fast_512x512_background", |b| {
        b.iter(|| cam.render(&model, 512, 512, black_box(&empty), 0, 0.0, &mut rng))
    });
}

criterion_group! {
    name = group;
    config = Criterion::default().sample_size(30);
    targets = benches
}
criterion_main!(group);
