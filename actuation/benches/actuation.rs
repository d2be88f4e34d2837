//! Speed of the real-time paths: one six-channel flux-control step (000 III.A; the FPGA's
//! budget is 10 µs per 100 kHz sample), one allocation per method (001 III; the servo tick is
//! 625 µs), one exact allocation, and decoding a cached allocation table (start-up).
//! `cargo bench -p magservo-actuation`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use magservo_actuation::flux_control::{b_paper_000, FluxController, FluxLoopDesign, Vec6};
use magservo_actuation::{
    optimal_allocator, AllocationMethod, Allocator, ConstantConstraintAllocator, CurrentForceModel,
    TableConfig,
};
use nalgebra::Vector3;

fn flux_step(c: &mut Criterion) {
    let mut ctl =
        FluxController::new(FluxLoopDesign::paper_000(0), &b_paper_000()).expect("B invertible");
    let vd = Vec6::from_column_slice(&[0.1, -0.2, 0.3, 0.0, 1.0, -0.4]);
    let vm = Vec6::from_column_slice(&[0.09, -0.21, 0.31, 0.01, 0.98, -0.39]);
    c.bench_function("flux_control_step_6ch", |b| {
        b.iter(|| black_box(ctl.step(black_box(&vd), black_box(&vm))))
    });
}

/// Requests spread over the ±45 µm cube and all directions, cycled so that the table lookup
/// and the Newton refinement see varied inputs (and the occasional exact fallback).
fn requests() -> Vec<(Vector3<f64>, Vector3<f64>)> {
    (0..256)
        .map(|k| {
            let t = k as f64;
            let p = Vector3::new((t * 0.37).sin(), (t * 0.71).cos(), (t * 1.13).sin()) * 45e-6;
            let f = Vector3::new((t * 2.1).cos(), (t * 1.7).sin(), (t * 0.9).cos()).normalize()
                * 10e-12;
            (p, f)
        })
        .collect()
}

fn allocation(c: &mut Criterion) {
    let cm = CurrentForceModel::hexapole_default();
    let m = cm.quadratic();
    let cfg = TableConfig::default();
    let reqs = requests();
    let mut g = c.benchmark_group("allocation");
    let constant = ConstantConstraintAllocator::new(cm.clone(), Vector3::new(0.1, 0.1, -0.1))
        .expect("valid c");
    let mut allocs: Vec<(&str, Box<dyn Allocator>)> = vec![("constant", Box::new(constant))];
    for method in [
        AllocationMethod::Taylor,
        AllocationMethod::Ls,
        AllocationMethod::LsNewton,
        AllocationMethod::Exact,
    ] {
        allocs.push((
            method.name(),
            optimal_allocator(&m, method, &cfg).expect("table builds"),
        ));
    }
    for (name, a) in &allocs {
        let mut k = 0usize;
        g.bench_function(*name, |b| {
            b.iter(|| {
                let (p, f) = &reqs[k % reqs.len()];
                k += 1;
                black_box(a.allocate(black_box(f), black_box(p)).expect("allocates"))
            })
        });
    }
    g.finish();
}

/// The disk cache's read path: decoding the default least-squares table (11 MB) from its
/// bytes, against one allocation's ~1 µs and the table's seconds-long build.
fn table_decode(c: &mut Criterion) {
    use magservo_actuation::inverse_table::TableKind;
    use magservo_actuation::table_codec::{decode, encode};
    let m = CurrentForceModel::hexapole_default().quadratic();
    let cfg = TableConfig::default();
    let table = magservo_actuation::table_for(&m, &cfg, TableKind::LeastSquares).expect("builds");
    let bytes = encode(&table);
    let mut g = c.benchmark_group("table_cache");
    g.sample_size(20);
    g.bench_function("decode_ls_default", |b| {
        b.iter(|| {
            black_box(
                decode(
                    black_box(&bytes),
                    &m,
                    TableKind::LeastSquares,
                    table.grid,
                    cfg.ls_half_range_m,
                    cfg.ls_points_per_axis,
                )
                .expect("decodes"),
            )
        })
    });
    g.finish();
}

criterion_group!(benches, flux_step, allocation, table_decode);
criterion_main!(benches);
