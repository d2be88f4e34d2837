//! Two-robot allocation (002 III.D) through the shipped field model of the BatMag twin, and
//! the same currents evaluated in the twin's true (physical) field.
#![allow(clippy::unwrap_used)]

use magservo::multicoil_rig::MulticoilRig;
use magservo_actuation::multicoil::allocation::{force_error_rel, BodyRequest, Qcqp, COLD_STARTS};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::common;
use common::magservo;

/// Two robots at independent positions in the 22 mm glass cube (002 IV), at least 3 mm apart,
/// each asking for its weight less buoyancy upward plus up to ±50% of it per axis.
fn random_requests(rig: &MulticoilRig, rng: &mut Xoshiro256PlusPlus) -> [BodyRequest; 2] {
    let mut p = || Vector3::from_fn(|_, _| rng.random_range(-11e-3..11e-3));
    let p1 = p();
    let mut p2 = p();
    while (p2 - p1).norm() < 3e-3 {
        p2 = p();
    }
    let pos = [p1, p2];
    std::array::from_fn(|j| {
        let r = rig.robots.radius_um[j] * 1e-6;
        let w = (rig.robots.density_kg_per_m3[j] - rig.medium.density_kg_per_m3) * 9.81 * 4.0 / 3.0
            * std::f64::consts::PI
            * r.powi(3);
        let u = Vector3::from_fn(|_, _| rng.random_range(-0.5..0.5));
        BodyRequest {
            k_mag: rig.k_mag(j),
            pos_m: pos[j],
            force_n: (Vector3::z() + u) * w,
        }
    })
}

/// The best ‖I‖² of `rounds` × 32 further starts (the reference "best known").
fn best_known(p: &Qcqp, rounds: u64) -> f64 {
    (0..rounds)
        .filter_map(|k| p.solve_cold(32, 100 + k))
        .filter(|s| !s.saturated)
        .map(|s| s.sq_norm_a2)
        .fold(f64::INFINITY, f64::min)
}

/// Statistics over `n` problems: (reached best known, unsaturated, median and p95 twin error).
fn cold_statistics(n: usize, rounds: u64) -> (usize, usize, f64, f64) {
    let rig = MulticoilRig::default();
    let model = rig.field_model(None).unwrap();
    let twin = rig.twin_field().unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    let (mut reached, mut unsat) = (0, 0);
    let mut errs = Vec::new();
    for _ in 0..n {
        let req = random_requests(&rig, &mut rng);
        let p = Qcqp::new(&model, &req, rig.coils.current_limit_a).unwrap();
        let s = p.solve_cold(COLD_STARTS, 1).unwrap();
        // Never outside the limits, never non-finite.
        assert!(s
            .currents_a
            .iter()
            .all(|v| v.is_finite() && v.abs() <= rig.coils.current_limit_a * (1.0 + 1e-12)));
        if s.saturated {
            continue;
        }
        unsat += 1;
        assert!(s.force_error_rel < 1e-12, "{s:?}");
        if s.sq_norm_a2 <= best_known(&p, rounds) * (1.0 + 1e-6) {
            reached += 1;
        }
        errs.push(force_error_rel(&twin, &req, &s.currents_a));
    }
    errs.sort_by(f64::total_cmp);
    let q = |f: f64| errs[((errs.len() - 1) as f64 * f).round() as usize];
    (reached, unsat, q(0.5), q(0.95))
}

#[test]
fn cold_solves_reach_the_best_known_norm_and_the_twin_gets_its_forces() {
    crate::common::init();
    // 30 problems (the 1000-problem version is ignored below; BENCHMARKS.md has its figures).
    let (reached, unsat, median, p95) = cold_statistics(30, 3);
    assert!(unsat >= 20, "only {unsat} of 30 within the limits");
    // 99.2% over 1000 problems (979 of 987 within the limits; the ignored test below); this
    // sample reaches it in all, one miss is allowed.
    assert!(
        reached + 1 >= unsat,
        "{reached} of {unsat} reached the best known norm"
    );
    // The goal: force error in the true field ≤ 1% median, ≤ 5% p95 (model error of
    // the order-14 fit: measured 0.26% median, 0.65% p95 over 1000 problems).
    assert!(median <= 0.01 && p95 <= 0.05, "median {median}, p95 {p95}");
}

#[test]
#[ignore = "long: 1000 problems, minutes"]
fn cold_statistics_over_1000_problems() {
    crate::common::init();
    let (reached, unsat, median, p95) = cold_statistics(1000, 10);
    eprintln!(
        "reached best known {reached}/{unsat} unsaturated; twin force error median {:.3}% p95 {:.3}%",
        100.0 * median,
        100.0 * p95
    );
    assert!(reached as f64 >= 0.98 * unsat as f64);
}

#[test]
fn warm_solves_follow_a_trajectory_to_rounding() {
    crate::common::init();
    let rig = MulticoilRig::default();
    let model = rig.field_model(None).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
    let mut req = random_requests(&rig, &mut rng);
    let p = Qcqp::new(&model, &req, rig.coils.current_limit_a).unwrap();
    let mut prev = p.solve_cold(COLD_STARTS, 1).unwrap();
    assert!(!prev.saturated);
    for _ in 0..25 {
        // 1 s at 25 Hz moving 10 µm per tick.
        for r in &mut req {
            r.pos_m.x += 10e-6;
        }
        let p = Qcqp::new(&model, &req, rig.coils.current_limit_a).unwrap();
        let s = p.solve_warm(&prev.currents_a, COLD_STARTS, 1).unwrap();
        assert_eq!(s.starts, 1, "a warm solve fell back to a cold one");
        assert!(s.force_error_rel < 1e-12, "{s:?}");
        prev = s;
    }
}

#[test]
fn allocated_currents_levitate_both_robots_in_the_twin() {
    crate::common::init();
    // Each robot asks for its apparent weight upward: in the twin's physical field (the model
    // error only) they hover, moving at a small fraction of their free-fall Stokes speed.
    use magservo_core::{ActuatorCommand, ActuatorUnit, CoilDriver};
    let rig = MulticoilRig::default();
    let model = rig.field_model(None).unwrap();
    let pos = [
        Vector3::new(3e-3, -2e-3, 1e-3),
        Vector3::new(-4e-3, 2e-3, -2e-3),
    ];
    let mut twin = rig.twin(pos).unwrap();
    let bodies: Vec<BodyRequest> = (0..2)
        .map(|j| BodyRequest {
            k_mag: rig.k_mag(j),
            pos_m: pos[j],
            force_n: -twin.apparent_weight_n(j),
        })
        .collect();
    let p = Qcqp::new(&model, &bodies, rig.coils.current_limit_a).unwrap();
    let s = p.solve_cold(COLD_STARTS, 1).unwrap();
    assert!(!s.saturated);
    twin.coils
        .apply(&ActuatorCommand::new(0, s.currents_a.clone(), ActuatorUnit::Amps, 2.5).unwrap())
        .unwrap();
    for j in 0..2 {
        let sink = twin.apparent_weight_n(j).norm() / twin.drag_n_s_per_m(j);
        let v = twin.velocity_m_per_s(j).norm();
        // The force error in the true field is ~0.3% (median, above): well under 2%.
        assert!(
            v < 0.02 * sink,
            "robot {}: {v} m/s against {sink} m/s free fall",
            j + 1
        );
    }
    twin.step(0.04);
    assert!((twin.spheres[0].pos_m - pos[0]).norm() < 1e-6);
}

#[test]
fn allocate_cli_single_and_file() {
    crate::common::init();
    let rig = concat!(env!("CARGO_MANIFEST_DIR"), "/rigs/batmag.toml");
    let (ok, out, err) = magservo(&[
        "allocate",
        "--rig",
        rig,
        "--pos-mm",
        "2,0,0",
        "--force-mn",
        "0,0,0.012",
        "--pos2-mm",
        "-3,1,0",
        "--force2-mn",
        "0.001,0,0.0045",
        "--json",
        "--check-twin",
    ]);
    assert!(ok, "{out}{err}");
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    let cur: Vec<f64> = serde_json::from_value(j["currents_a"].clone()).unwrap();
    assert_eq!(cur.len(), 9);
    assert!(cur.iter().all(|v| v.abs() <= 2.5));
    assert!(j["force_error_rel"].as_f64().unwrap() < 1e-12);
    assert!(j["lower_bound_a2"].as_f64().unwrap() <= j["sq_norm_a2"].as_f64().unwrap());
    assert!(j["twin_force_error_rel"].as_f64().unwrap() < 0.05);

    let dir = tempfile::tempdir().unwrap();
    let req = dir.path().join("req.csv");
    let out_csv = dir.path().join("cur.csv");
    let mut text =
        String::from("p1x_m,p1y_m,p1z_m,p2x_m,p2y_m,p2z_m,F1x_N,F1y_N,F1z_N,F2x_N,F2y_N,F2z_N\n");
    for k in 0..5 {
        let x = 0.002 + 1e-5 * k as f64;
        text += &format!("{x},0,0,-0.003,0.001,0,0,0,1.2e-5,1e-6,0,4.5e-6\n");
    }
    std::fs::write(&req, text).unwrap();
    let (ok, out, err) = magservo(&[
        "allocate",
        "--rig",
        rig,
        "--requests",
        req.to_str().unwrap(),
        "--out",
        out_csv.to_str().unwrap(),
    ]);
    assert!(ok, "{out}{err}");
    let t = magservo::csv_io::read_table(&out_csv, &["I1_A"]).unwrap();
    assert_eq!(t.rows.len(), 5);
    assert_eq!(t.headers[9], "force_error_rel");
    assert_eq!(t.headers.len(), 15);
    let c = t.column("force_error_rel").unwrap();
    assert!(t.rows.iter().all(|r| r[c] < 1e-12));
    // A position outside the model's cube is refused, naming the row.
    std::fs::write(
        &req,
        "p1x_m,p1y_m,p1z_m,p2x_m,p2y_m,p2z_m,F1x_N,F1y_N,F1z_N,F2x_N,F2y_N,F2z_N\n0.03,0,0,0,0,0,0,0,1e-5,0,0,1e-6\n",
    )
    .unwrap();
    let (ok, _, err) = magservo(&[
        "allocate",
        "--rig",
        rig,
        "--requests",
        req.to_str().unwrap(),
        "--out",
        out_csv.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("row 1") && err.contains("outside"),
        "{err}"
    );
}

#[test]
#[ignore = "figures for BENCHMARKS.md"]
fn sda_rank1_force_errors_and_gaps() {
    crate::common::init();
    let rig = MulticoilRig::default();
    let model = rig.field_model(None).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    let (mut errs, mut gaps, mut tight) = (Vec::new(), Vec::new(), 0);
    for _ in 0..200 {
        let req = random_requests(&rig, &mut rng);
        let p = Qcqp::new(&model, &req, 100.0).unwrap();
        let b = p.sdp_bound().unwrap();
        let s = p.solve_cold(COLD_STARTS, 1).unwrap();
        errs.push(b.rank1_force_error_rel);
        gaps.push((s.sq_norm_a2 - b.lower_bound_a2) / s.sq_norm_a2);
        tight += usize::from(s.certified);
    }
    errs.sort_by(f64::total_cmp);
    gaps.sort_by(f64::total_cmp);
    eprintln!(
        "SDA rank-1 force error median {:.3} max {:.3}; gap median {:.3} p90 {:.3}; certified {tight}/200",
        errs[100], errs[199], gaps[100], gaps[180]
    );
}
