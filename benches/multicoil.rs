//! The multi-coil rig's hot paths (002 III.C–D) on the shipped BatMag field model: one field
//! evaluation (B̃ and its gradients at a point), one two-robot problem set-up, a warm solve
//! after a 10 µm step, a cold multi-start solve, and the SDP relaxation; and the servo's image
//! path per tick: the twin's two cameras rendering their windows, and the tracker's windowed
//! search and triangulation.
#![allow(clippy::unwrap_used)]

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use magservo::multicoil_rig::MulticoilRig;
use magservo_actuation::multicoil::allocation::{BodyRequest, Qcqp, COLD_STARTS};
use magservo_actuation::multicoil::FieldModel;
use nalgebra::Vector3;

fn requests(rig: &MulticoilRig, dx: f64) -> [BodyRequest; 2] {
    [
        BodyRequest {
            k_mag: rig.k_mag(0),
            pos_m: Vector3::new(2e-3 + dx, 0.0, 0.0),
            force_n: Vector3::new(0.0, 0.0, 18e-6),
        },
        BodyRequest {
            k_mag: rig.k_mag(1),
            pos_m: Vector3::new(-3e-3, 1e-3, 0.0),
            force_n: Vector3::new(1e-6, 0.0, 4.5e-6),
        },
    ]
}

fn bench(c: &mut Criterion) {
    let rig = MulticoilRig::default();
    let model = rig.field_model(None).unwrap();
    let lim = rig.coils.current_limit_a;
    let p = Vector3::new(3e-3, -4e-3, 5e-3);
    c.bench_function("field_jet", |b| b.iter(|| model.jet(black_box(&p))));
    let req = requests(&rig, 0.0);
    c.bench_function("problem_setup", |b| {
        b.iter(|| Qcqp::new(&model, black_box(&req), lim).unwrap())
    });
    let q0 = Qcqp::new(&model, &req, lim).unwrap();
    let prev = q0.solve_cold(COLD_STARTS, 1).unwrap();
    let q1 = Qcqp::new(&model, &requests(&rig, 10e-6), lim).unwrap();
    c.bench_function("warm_solve", |b| {
        b.iter(|| {
            q1.solve_warm(black_box(&prev.currents_a), COLD_STARTS, 1)
                .unwrap()
        })
    });
    c.bench_function("cold_solve_16_starts", |b| {
        b.iter(|| q0.solve_cold(black_box(COLD_STARTS), 1).unwrap())
    });
    c.bench_function("sdp_bound", |b| b.iter(|| q0.sdp_bound().unwrap()));
    #[cfg(feature = "sdp-openblas")]
    c.bench_function("sdp_bound_clarabel", |b| {
        b.iter(|| q0.sdp_bound_clarabel().unwrap())
    });
}

fn stereo(c: &mut Criterion) {
    use magservo::multicoil_servo::{Exposure, StereoPositions};
    use magservo::runtime::Estimator;
    use magservo_sim::stereo::{batmag_cameras, DyedSphere, Look, StereoTwin, DYES};
    use magservo_vision::colour::ColourClass;
    let rig = MulticoilRig::default();
    let cams = batmag_cameras();
    // The servo's twin: windows 16 px beyond each silhouette; robots 3 mm apart.
    let mut twin = StereoTwin::new(cams, Look::default(), rig.cameras.roi_margin_px + 4.0);
    let spheres = [
        (Vector3::new(1e-3, 2e-3, 0.5e-3), 350e-6, DYES[0]),
        (Vector3::new(-1e-3, -1e-3, -0.5e-3), 250e-6, DYES[1]),
    ]
    .map(|(centre_m, radius_m, albedo)| DyedSphere {
        centre_m,
        radius_m,
        albedo,
    });
    let mut rng = magservo_datasets::beads::seeded_rng(1);
    c.bench_function("stereo_expose_windows", |b| {
        b.iter(|| twin.expose(black_box(&spheres), &mut rng))
    });
    let frames = twin.expose(&spheres, &mut rng);
    let classes = magservo::stereo_cmd::default_ranges()
        .iter()
        .map(|r| ColourClass::new(*r))
        .collect();
    let mut tracker = StereoPositions::new(
        cams,
        classes,
        vec![350e-6, 250e-6],
        rig.cameras.roi_margin_px,
    );
    let exposure = |i: u64| Exposure {
        index: i,
        timestamp_s: i as f64 * 0.04,
        frames: Some(frames.clone()),
        truth: None,
    };
    // The first exposure is searched whole; from the second on, in the windows.
    tracker.estimate(&exposure(0)).unwrap();
    let mut i = 1;
    c.bench_function("stereo_track_windows", |b| {
        b.iter(|| {
            i += 1;
            tracker.estimate(black_box(&exposure(i))).unwrap()
        })
    });
    // Baseline in the same process: 002's blob centroid instead of the sub-pixel outline.
    tracker.settings.subpixel_edges = false;
    c.bench_function("stereo_track_windows_centroid", |b| {
        b.iter(|| {
            i += 1;
            tracker.estimate(black_box(&exposure(i))).unwrap()
        })
    });
}

criterion_group!(benches, bench, stereo);
criterion_main!(benches);
