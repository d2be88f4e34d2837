//! Issue 15 item 5: the default `ls-newton` allocation at the minimum norm of 001:(7).
//! Requests sample the whole ±45 µm cube (the LS table's fit region) and all directions,
//! 1–10 pN; each is compared with the exact solver's certified minimum.

use magservo_actuation::{
    optimal_allocator, AllocationMethod, Allocator, CurrentForceModel, TableConfig,
};
use nalgebra::Vector3;

/// Measured today (seed below): 256 of 2000 requests more than 0.1% above exact's norm, 117
/// more than 1%, worst +58%. Newton on the KKT conditions from the table's seed (kept when it
/// converges to a local minimum) brings that to 127, and from every seam branch to 118: the
/// LS seed lies in another local minimum's basin in ~6% of the cube, so the fix needs better
/// seeds or a cheap global check (see the issue note).
#[test]
#[ignore = "issue 15 item 5: the goal is not met yet (see the doc comment)"]
fn ls_newton_reaches_the_exact_minimum_norm_over_the_whole_cube() {
    let m = CurrentForceModel::hexapole_default().quadratic();
    let cfg = TableConfig::default();
    let ls = optimal_allocator(&m, AllocationMethod::LsNewton, &cfg).expect("table builds");
    let exact = optimal_allocator(&m, AllocationMethod::Exact, &cfg).expect("exact");
    // xorshift64*: deterministic uniform numbers in [0, 1).
    let mut state = 0x2545_F491_4F6C_DD1D_u64;
    let mut u = || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let n = 2000;
    let (mut above_01, mut above_1, mut worst) = (0, 0, 0.0_f64);
    for _ in 0..n {
        let p = Vector3::new(2.0 * u() - 1.0, 2.0 * u() - 1.0, 2.0 * u() - 1.0) * 45e-6;
        let dir = loop {
            let d = Vector3::new(2.0 * u() - 1.0, 2.0 * u() - 1.0, 2.0 * u() - 1.0);
            if d.norm() > 0.1 && d.norm() <= 1.0 {
                break d.normalize();
            }
        };
        let f = dir * (1.0 + 9.0 * u()) * 1e-12;
        let a = ls.allocate(&f, &p).expect("ls-newton");
        let e = exact.allocate(&f, &p).expect("exact");
        let excess = a.norm() / e.norm() - 1.0;
        worst = worst.max(excess);
        above_01 += usize::from(excess > 1e-3);
        above_1 += usize::from(excess > 1e-2);
        // Both produce the request (001:(7)'s constraint) to 0.1%.
        let got = m.force_a(&p, &a);
        assert!((got - f).norm() < 1e-3 * f.norm(), "{got} vs {f} at {p}");
    }
    eprintln!("ls-newton above exact: >0.1% {above_01}/{n}, >1% {above_1}/{n}, worst {worst:.4}");
    // Goal: within 0.1% of exact's norm for at least 99.9% of requests.
    assert!(
        above_01 * 1000 <= n,
        ">0.1% in {above_01} of {n}; worst {worst}"
    );
}
