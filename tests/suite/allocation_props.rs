//! Properties of the allocators behind the guard over random requests and positions
//! (proptest): no allocation ever reaches a coil as a non-finite or out-of-limit command, and a
//! request the model cannot serve (outside its valid region, non-finite) is an error, never a
//! silent command.

use magservo::chain::ControlChain;
use magservo_actuation::multicoil::allocation::MulticoilAllocation;
use magservo_actuation::{ActuationError, CoilGuard, ForceAllocator};
use magservo_core::ForceRequest;
use nalgebra::Vector3;
use proptest::prelude::*;

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: proptest::test_runner::RngSeed::Fixed(18),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// A force component, N: mostly pN-scale, sometimes huge or not a number.
fn force_n(scale: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => (-1.0..1.0f64).prop_map(move |v| v * scale),
        1 => (-1.0..1.0f64).prop_map(|v| v * 1e10),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
    ]
}

/// Every value the guard lets through is finite and within `limit`.
fn assert_guarded(guard: &mut CoilGuard, tick: u64, values: Result<Vec<f64>, ActuationError>) {
    let fault = values
        .as_ref()
        .err()
        .map(|e| magservo_actuation::Fault::Allocation {
            tick,
            reason: e.to_string(),
        });
    let out = match (&values, fault) {
        (Ok(v), _) => guard.command(tick, Ok(v)),
        (Err(_), Some(f)) => guard.command(tick, Err(f)),
        (Err(_), None) => unreachable!(),
    };
    for v in &out.command.values {
        assert!(v.is_finite() && v.abs() <= guard.limit() + 1e-12, "{v}");
    }
    guard.reset();
}

proptest! {
    #![proptest_config(config(400))]

    #[test]
    fn hexapole_allocations_are_finite_or_refused(
        method in 0usize..3,
        fx in force_n(1e-11), fy in force_n(1e-11), fz in force_n(1e-11),
        px in -150e-6..150e-6f64, py in -150e-6..150e-6f64, pz in -150e-6..150e-6f64,
    ) {
        let mut rig = magservo::rig::Rig::default();
        rig.allocation.method = [
            magservo_actuation::AllocationMethod::Constant,
            magservo_actuation::AllocationMethod::Exact,
            magservo_actuation::AllocationMethod::LsNewton,
        ][method];
        let mut alloc = magservo::pipeline::hexapole_allocation(&rig).expect("allocation");
        let mut guard = CoilGuard::new(rig.actuator.max_current_a, 6, alloc.unit());
        let req = ForceRequest {
            body: 0,
            force_m: Vector3::new(fx, fy, fz),
            pos_m: Vector3::new(px, py, pz),
        };
        let got = alloc.allocate(&[req]);
        let finite = [fx, fy, fz].iter().all(|f| f.is_finite());
        let inside = req.pos_m.norm() <= alloc.region_radius_m;
        if !(finite && inside) {
            prop_assert!(got.is_err(), "{:?} accepted", req);
        }
        if let Ok(v) = &got {
            prop_assert!(v.iter().all(|c| c.is_finite()), "{:?}", v);
        }
        assert_guarded(&mut guard, 1, got);
    }
}

proptest! {
    #![proptest_config(config(64))]

    #[test]
    fn multicoil_allocations_are_finite_or_refused(
        f in proptest::collection::vec(force_n(2e-5), 6),
        p in proptest::collection::vec(-0.02..0.02f64, 6),
        warm_ticks in 1usize..4,
    ) {
        let rig = magservo::multicoil_rig::MulticoilRig::default();
        let model = rig.field_model(None).expect("shipped model");
        let limit = rig.coils.current_limit_a;
        let mut alloc = MulticoilAllocation::new(model.clone(), vec![rig.k_mag(0), rig.k_mag(1)], limit);
        let mut guard = CoilGuard::new(limit, alloc.n_coils(), alloc.unit());
        let reqs: Vec<ForceRequest> = (0..2)
            .map(|b| ForceRequest {
                body: b,
                force_m: Vector3::new(f[3 * b], f[3 * b + 1], f[3 * b + 2]),
                pos_m: Vector3::new(p[3 * b], p[3 * b + 1], p[3 * b + 2]),
            })
            .collect();
        // Several ticks: the first is a cold solve, the rest warm starts from it.
        for tick in 0..warm_ticks as u64 {
            let got = alloc.allocate(&reqs);
            if reqs.iter().any(|r| !model.contains(&r.pos_m)) {
                prop_assert!(got.is_err(), "outside the cube, accepted");
            }
            if let Ok(v) = &got {
                prop_assert!(v.iter().all(|c| c.is_finite() && c.abs() <= limit + 1e-9), "{:?}", v);
            }
            assert_guarded(&mut guard, tick, got);
        }
    }
}

/// The chain turns a body outside the valid region into a workspace fault, not an
/// allocation failure, and stops the coils.
#[test]
fn a_request_outside_the_region_is_a_workspace_fault_of_the_chain() {
    crate::common::init();
    let rig = magservo::rig::Rig::default();
    let alloc = magservo::pipeline::hexapole_allocation(&rig).expect("allocation");
    #[derive(Debug)]
    struct Far;
    impl magservo::chain::ForceControl<()> for Far {
        type Output = ();
        fn step(
            &mut self,
            _tick: u64,
            _e: Result<&(), magservo_actuation::Fault>,
        ) -> ((), Result<Vec<ForceRequest>, magservo_actuation::Fault>) {
            let r = ForceRequest {
                body: 0,
                force_m: Vector3::new(0.0, 0.0, 1e-12),
                pos_m: Vector3::new(0.0, 0.0, 200e-6),
            };
            ((), Ok(vec![r]))
        }
    }
    let mut chain = ControlChain::new(Far, alloc, rig.actuator.max_current_a);
    let input = magservo_core::Frame::new(0, 0.0, 1, 1, 8, vec![0]).expect("frame");
    let rec = magservo::runtime::Controller::control(&mut chain, &input, Ok(()));
    assert!(rec.command().is_zero());
    assert!(matches!(
        chain.guard.fault(),
        Some(magservo_actuation::Fault::Workspace { .. })
    ));
    assert!(rec
        .fault
        .as_deref()
        .unwrap_or("")
        .contains("left the workspace"));
}
