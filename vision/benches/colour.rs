//! Speed of the colour tracker and the triangulation (002 III.A), single core:
//! * `blob_2048_full`: both robots' largest blobs in one 2048×2048 RGB-8 image, searched over
//!   the whole frame (issue goal: both images of a stereo pair in ≤ 4 ms, so ≤ 2 ms here);
//! * `blob_2048_coarse4`: the same, coarse to fine (every 4th row and column, then the
//!   candidates' boxes at full resolution), one search per robot;
//! * `blobs_2048_coarse4_one_pass`: the same, both robots' classes tested in one pass over
//!   the subsample (what `track_pair` does without regions);
//! * `blob_2048_roi64`: the same in 64×64 regions around the predicted positions (goal: the
//!   pair in ≤ 0.2 ms);
//! * `sum_2048` (baseline): one pass summing the image's bytes, the memory-bound floor the
//!   figures are quoted against;
//! * `triangulate_dlt` and `triangulate_refined` (10 Gauss–Newton steps at most): one point.
//!
//! `cargo bench -p magservo-vision --bench colour`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use magservo_core::{CameraImage, Pixels};
use magservo_vision::colour::{
    largest_blob, largest_blob_coarse, largest_blobs_coarse, ColourClass, HsvRange, PixelRect,
};
use magservo_vision::stereo::{project, projection, triangulate_dlt, triangulate_refined};
use nalgebra::{Matrix3, Rotation3, Vector3};

/// A 2048² image: a grey-blue background, a red sphere of radius 13 px at (700.4, 1200.7) and
/// a green one of radius 9 px at (1300.2, 800.9), each shaded towards its rim.
fn scene() -> CameraImage {
    let (w, h) = (2048, 2048);
    let mut px = Vec::with_capacity(3 * w * h);
    for row in 0..h {
        for col in 0..w {
            let shade = |cx: f64, cy: f64, r: f64| {
                let d2 = (col as f64 - cx).powi(2) + (row as f64 - cy).powi(2);
                (d2 <= r * r).then(|| (1.0 - d2 / (r * r)).sqrt())
            };
            let c = if let Some(s) = shade(700.4, 1200.7, 13.0) {
                [(120.0 + 130.0 * s) as u8, 20, 30]
            } else if let Some(s) = shade(1300.2, 800.9, 9.0) {
                [25, (110.0 + 140.0 * s) as u8, 35]
            } else {
                [70, 80, 95]
            };
            px.extend(c);
        }
    }
    CameraImage {
        width: w,
        height: h,
        pixels: Pixels::Rgb8(px),
    }
}

fn benches(c: &mut Criterion) {
    let mut g = c.benchmark_group("colour");
    g.throughput(Throughput::Elements(1));
    let img = scene();
    let red =
        ColourClass::new(HsvRange::new([340.0, 20.0], [0.5, 1.0], [0.3, 1.0]).expect("range"));
    let green =
        ColourClass::new(HsvRange::new([90.0, 150.0], [0.5, 1.0], [0.3, 1.0]).expect("range"));
    g.bench_function("sum_2048", |b| {
        b.iter(|| match &black_box(&img).pixels {
            Pixels::Rgb8(p) => p.iter().map(|&v| u64::from(v)).sum::<u64>(),
            Pixels::Mono16(_) => 0,
        })
    });
    g.bench_function("blob_2048_full", |b| {
        b.iter(|| {
            let r = largest_blob(black_box(&img), &red, None, 10).expect("image");
            let g = largest_blob(black_box(&img), &green, None, 10).expect("image");
            (r, g)
        })
    });
    g.bench_function("blob_2048_coarse4", |b| {
        b.iter(|| {
            let r = largest_blob_coarse(black_box(&img), &red, 4, 10).expect("image");
            let g = largest_blob_coarse(black_box(&img), &green, 4, 10).expect("image");
            (r, g)
        })
    });
    let both = [red.clone(), green.clone()];
    g.bench_function("blobs_2048_coarse4_one_pass", |b| {
        b.iter(|| largest_blobs_coarse(black_box(&img), &both, 4, 10).expect("image"))
    });
    let roi_r = PixelRect::around(702.0, 1199.0, 64, 64, 2048, 2048);
    let roi_g = PixelRect::around(1298.0, 802.0, 64, 64, 2048, 2048);
    g.bench_function("blob_2048_roi64", |b| {
        b.iter(|| {
            let r = largest_blob(black_box(&img), &red, roi_r, 10).expect("image");
            let g = largest_blob(black_box(&img), &green, roi_g, 10).expect("image");
            (r, g)
        })
    });
    let k = Matrix3::new(7400.0, 0.0, 1023.5, 0.0, 7400.0, 1023.5, 0.0, 0.0, 1.0);
    let p1 = projection(&k, &Matrix3::identity(), &Vector3::new(0.0, 0.0, 0.2));
    let r2 = *Rotation3::from_axis_angle(&Vector3::y_axis(), -std::f64::consts::FRAC_PI_2).matrix();
    let p2 = projection(&k, &r2, &(-r2 * Vector3::new(-0.2, 0.0, 0.0)));
    let x = Vector3::new(0.004, -0.006, 0.003);
    let (u1, u2) = (
        project(&p1, &x).expect("seen"),
        project(&p2, &x).expect("seen"),
    );
    let u1 = [u1[0] + 0.2, u1[1] - 0.1];
    g.bench_function("triangulate_dlt", |b| {
        b.iter(|| triangulate_dlt(&p1, &p2, black_box(u1), black_box(u2)))
    });
    g.bench_function("triangulate_refined", |b| {
        b.iter(|| triangulate_refined(&p1, &p2, black_box(u1), black_box(u2), 10))
    });
    g.finish();
}

criterion_group! {
    name = colour;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(colour);
