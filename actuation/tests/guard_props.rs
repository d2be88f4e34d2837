//! Properties of the coil guard over random requests (proptest): whatever the allocator hands
//! it, the driver gets finite values within the limit, and every fault latches the coils at
//! zero until an explicit reset.

use magservo_actuation::{CoilGuard, Fault};
use magservo_core::ActuatorUnit;
use proptest::prelude::*;

/// Any f64 a broken allocator could produce: ordinary, huge, tiny, NaN, ±inf.
fn any_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -10.0..10.0f64,
        1 => proptest::num::f64::ANY,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
    ]
}

fn fault_of(kind: u8, tick: u64) -> Fault {
    let reason = "injected".to_string();
    match kind % 6 {
        0 => Fault::LostTracking { tick, reason },
        1 => Fault::Allocation { tick, reason },
        2 => Fault::Controller { tick, reason },
        3 => Fault::NonFinite { tick },
        4 => Fault::Upstream { tick, reason },
        _ => Fault::Workspace { tick, reason },
    }
}

proptest! {
    // Seeded: the suite is deterministic; a failure prints its minimal case.
    #![proptest_config(ProptestConfig {
        cases: 2000,
        rng_seed: proptest::test_runner::RngSeed::Fixed(18),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn the_driver_only_ever_sees_finite_values_within_the_limit(
        n in 1usize..13,
        limit in 1e-3..10.0f64,
        volts in any::<bool>(),
        values in proptest::collection::vec(any_value(), 12),
    ) {
        let unit = if volts { ActuatorUnit::HallVolts } else { ActuatorUnit::Amps };
        let mut g = CoilGuard::new(limit, n, unit);
        let request = &values[..n];
        let out = g.command(7, Ok(request));
        prop_assert_eq!(out.command.values.len(), n);
        prop_assert_eq!(out.command.unit, unit);
        for v in &out.command.values {
            prop_assert!(v.is_finite() && v.abs() <= limit, "{} for limit {}", v, limit);
        }
        if request.iter().any(|v| !v.is_finite()) {
            prop_assert!(out.command.is_zero());
            prop_assert!(g.fault().is_some());
        }
    }

    #[test]
    fn every_fault_kind_latches_zero_until_reset(
        kind in 0u8..6,
        tick in 0u64..1_000_000,
        good in proptest::collection::vec(-1.0..1.0f64, 6),
    ) {
        let mut g = CoilGuard::new(3.0, 6, ActuatorUnit::Amps);
        let fault = fault_of(kind, tick);
        prop_assert!(g.command(tick, Err(fault.clone())).command.is_zero());
        prop_assert_eq!(g.fault(), Some(&fault));
        // Good requests afterwards stay at zero: the fault is latched.
        for k in 1..4 {
            prop_assert!(g.command(tick + k, Ok(&good)).command.is_zero());
        }
        // A later fault does not replace the first.
        g.trip(fault_of(kind + 1, tick + 9));
        prop_assert_eq!(g.fault(), Some(&fault));
        g.reset();
        let out = g.command(tick + 10, Ok(&good));
        prop_assert_eq!(out.command.values, good);
    }
}
