//! Accuracy of every allocation method against the forward model, over the ±45 µm cube of
//! 001 III.C (001:Fig.6, Fig.7).

use magservo_actuation::evaluation::{error_sweep, force_volume, percent_error};
use magservo_actuation::inverse_table::TableKind;
use magservo_actuation::{
    optimal_allocator, AllocationMethod, Allocator, ConstantConstraintAllocator, CurrentForceModel,
    ExactAllocator, TableAllocator, TableConfig,
};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};

fn samples(n: usize, seed: u64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let p = Vector3::from_fn(|_, _| rng.random_range(-45e-6..45e-6));
            let d = loop {
                let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
                if v.norm() > 0.1 && v.norm() <= 1.0 {
                    break v.normalize();
                }
            };
            (p, d * 10e-12)
        })
        .collect()
}

fn model() -> magservo_actuation::QuadraticForceModel {
    CurrentForceModel::hexapole_default().quadratic()
}

#[test]
fn default_ls_newton_is_below_0_1_percent_everywhere_and_near_minimum_norm() {
    let m = model();
    let ls_newton =
        optimal_allocator(&m, AllocationMethod::LsNewton, &TableConfig::default()).unwrap();
    let exact = ExactAllocator::new(m.clone(), None);
    let mut worst = 0.0f64;
    let mut ratios = Vec::new();
    for (p, f) in samples(600, 11) {
        worst = worst.max(percent_error(&m, ls_newton.as_ref(), &f, &p).unwrap());
        let ratio =
            ls_newton.allocate(&f, &p).unwrap().norm() / exact.allocate(&f, &p).unwrap().norm();
        ratios.push(ratio);
        // Never below the exact minimum: ls-newton stops at a KKT residual of 1e-8 (force
        // relative), and ‖x‖ ∝ √|F|, so it may undercut the minimum by at most about half that.
        assert!(
            ratio > 1.0 - 1e-8,
            "ls-newton beat the exact minimum: {ratio}"
        );
    }
    assert!(worst < 0.1, "ls-newton worst {worst}%");
    // The exact-solver fallback is rare (measured 0.1% of 3000 requests): at most 1%.
    let table = magservo_actuation::table_for(&m, &TableConfig::default(), TableKind::LeastSquares)
        .unwrap();
    let refined = TableAllocator::new(m.clone(), table, 10);
    let fallbacks = samples(600, 11)
        .iter()
        .filter(|(p, f)| {
            let f_hat = f / m.force_scale_n;
            refined.unit_input_traced(&f_hat.normalize(), &m.p_hat(p)).1
        })
        .count();
    assert!(
        fallbacks <= 6,
        "{fallbacks} of 600 fell back to the exact solver"
    );
    // Current norm against the minimum: the KKT refinement from the table and the branch
    // seeds reaches it (4 of 20,000 requests more than 0.1% above, `ls_newton_norm.rs`).
    ratios.sort_by(f64::total_cmp);
    let q = |f: f64| ratios[((ratios.len() - 1) as f64 * f) as usize];
    assert!(q(0.5) < 1.0 + 1e-9, "median {}", q(0.5));
    assert!(q(0.99) < 1.001, "99th percentile {}", q(0.99));
}

#[test]
fn exact_allocation_meets_the_force_to_1e_9() {
    let m = model();
    let exact = ExactAllocator::new(m.clone(), None);
    for (p, f) in samples(100, 12) {
        let e = percent_error(&m, &exact, &f, &p).unwrap() / 100.0;
        assert!(e < 1e-9, "{e}");
    }
}

#[test]
fn ls_model_is_within_5_percent_nearly_everywhere() {
    // 001:Fig.6 claims < 5% everywhere in its cube. Ours (3000 random samples over the ±45 µm
    // cube): median 0.74%, 99th percentile 2.6%, one sample of 3000 at 5.4% (see
    // `inverse_table`'s docs). Pinned here on 600 samples: median below 1%, 99th percentile
    // below 3%, none above 6%.
    let m = model();
    let ls = optimal_allocator(&m, AllocationMethod::Ls, &TableConfig::default()).unwrap();
    let mut errs: Vec<f64> = samples(600, 13)
        .iter()
        .map(|(p, f)| percent_error(&m, ls.as_ref(), f, p).unwrap())
        .collect();
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    let p99 = errs[errs.len() * 99 / 100];
    assert!(median < 1.0, "median {median}%");
    assert!(p99 < 3.0, "99th percentile {p99}%");
    assert!(
        errs[errs.len() - 1] < 6.0,
        "worst {}%",
        errs[errs.len() - 1]
    );
}

#[test]
fn taylor_error_grows_with_distance() {
    let m = model();
    let cfg = TableConfig::default();
    let taylor = optimal_allocator(&m, AllocationMethod::Taylor, &cfg).unwrap();
    let ls_newton = optimal_allocator(&m, AllocationMethod::LsNewton, &cfg).unwrap();
    let rows = error_sweep(
        &m,
        &[taylor.as_ref(), ls_newton.as_ref()],
        45e-6,
        5,
        60,
        10e-12,
        15e-6,
    )
    .unwrap();
    // At the centre only the direction interpolation of the 10° table remains (measured 3%).
    assert!(
        rows[0].r_um.0 == 0.0 && rows[0].max_error_percent[0] < 5.0,
        "{rows:?}"
    );
    let taylor_max: Vec<f64> = rows.iter().map(|r| r.max_error_percent[0]).collect();
    for w in taylor_max.windows(2) {
        assert!(w[1] > w[0], "Taylor error must grow with R: {taylor_max:?}");
    }
    assert!(rows.iter().all(|r| r.max_error_percent[1] < 0.1));
}

#[test]
fn optimal_allocation_produces_larger_force_volumes_than_constant_constraints() {
    // 001:Fig.7 at (0,0,0), (20,0,0), (40,0,0) µm with the 3 A limit.
    let cm = CurrentForceModel::hexapole_default();
    let m = cm.quadratic();
    let opt = optimal_allocator(&m, AllocationMethod::LsNewton, &TableConfig::default()).unwrap();
    let constant =
        ConstantConstraintAllocator::new(cm.clone(), Vector3::new(0.1, 0.1, -0.1)).unwrap();
    for x_um in [0.0, 20.0, 40.0] {
        let p = Vector3::new(x_um * 1e-6, 0.0, 0.0);
        let vo = force_volume(opt.as_ref(), &p, 3.0, 100, 1e-9).unwrap();
        let vc = force_volume(&constant, &p, 3.0, 100, 1e-9).unwrap();
        assert!(
            vo.volume_pn3 > 1.5 * vc.volume_pn3,
            "at {x_um} µm: optimal {vo:?} constant {vc:?}"
        );
    }
}

#[test]
fn ls_model_is_within_5_percent_in_the_papers_cube() {
    // 001 III.C's cube is the first octant, [0, 45 µm]³ (its Fig.5). Measured over 20,000
    // random requests there: worst 4.95%, none above 5%; this test draws 4000 of them. (Over
    // the whole ±45 µm cube the worst is 7.5%, in the corners of other octants; see the
    // previous test and `inverse_table`'s docs.)
    let m = model();
    let ls = optimal_allocator(&m, AllocationMethod::Ls, &TableConfig::default()).unwrap();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(21);
    let mut worst: f64 = 0.0;
    for _ in 0..4000 {
        let p = Vector3::from_fn(|_, _| rng.random_range(0.0..45e-6));
        let d = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0f64)).normalize() * 10e-12;
        worst = worst.max(percent_error(&m, ls.as_ref(), &d, &p).unwrap());
    }
    assert!(worst < 5.0, "worst {worst}% in the first-octant cube");
}
