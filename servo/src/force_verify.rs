//! 000 IV.C's verification of the magnetic force: over each phase of a run with a known
//! desired force, the drag `γ (p[j+1] − p[j])/Δt` from the measured positions minus the tick's
//! magnetic force from the Hall sensors must be the thermal force of the tick,
//! `sqrt(2 k_B T γ/Δt)` (plus the velocity noise of the position measurement).

use std::fmt::Write as _;

use nalgebra::Vector3;

use crate::stats::AxisStats;
use crate::theory;

/// One tick's magnetic force, N (frame M): what the Hall sensors report and, on a twin, what
/// was actually applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickForce {
    /// From the Hall sensors (000:(5)); `None` without a flux loop.
    pub hall_m: Option<Vector3<f64>>,
    /// Applied to the probe (the twin's truth).
    pub applied_m: Vector3<f64>,
}

/// What [`phase_stats`] reads, indexed by capture tick.
#[derive(Debug, Clone, Copy)]
pub struct PhaseInput<'a> {
    /// Measured positions, m.
    pub measured: &'a [Option<Vector3<f64>>],
    /// Desired forces by command tick, N.
    pub desired: &'a [Option<Vector3<f64>>],
    /// True positions, m (the twin's).
    pub true_pos: &'a [Vector3<f64>],
    /// Magnetic forces.
    pub forces: &'a [TickForce],
    /// Stokes drag γ, N·s/m.
    pub gamma_n_s_per_m: f64,
    /// Servo tick Δt, s.
    pub dt_s: f64,
    /// Temperature, K.
    pub temperature_k: f64,
}

/// `force-verify` statistics of one phase (000 IV.C), per axis x, y, z (frame M).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PhaseStats {
    /// Phase name.
    pub phase: String,
    /// Ticks analysed.
    pub samples: u64,
    /// Mean of drag (measured velocity) minus magnetic force (Hall sensors), pN.
    pub mean_pn: [f64; 3],
    /// Standard deviation of the same, pN.
    pub std_pn: [f64; 3],
    /// Thermal force for the tick, `sqrt(2 k_B T γ / Δt)`, pN.
    pub thermal_pn: f64,
    /// Thermal force with the position measurement noise added, `sqrt(σ_T² + 2 γ² σ_m²/Δt²)`, pN.
    pub thermal_with_noise_pn: [f64; 3],
    /// Tracker noise σ_m against the twin's truth, nm.
    pub tracker_noise_nm: [f64; 3],
    /// The same difference with the twin's true velocity and applied force (checks the twin), pN.
    pub true_std_pn: [f64; 3],
    /// RMS of the magnetic force (Hall) minus the desired force, pN.
    pub force_following_rms_pn: [f64; 3],
}

/// The force-verify table of `phases` (`dt` the servo tick, s; `kp` the gain, N/m).
pub fn table(phases: &[PhaseStats], dt: f64, kp: f64) -> String {
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = write_table(&mut out, phases, dt, kp);
    out
}

fn write_table(out: &mut String, phases: &[PhaseStats], dt: f64, kp: f64) -> std::fmt::Result {
    writeln!(
        out, "\nforce-verify (000 IV.C): drag from the measured velocity minus the magnetic force from the Hall sensors")?;
    writeln!(
        out,
        "{:<30} {:<4} {:>9} {:>9} {:>10} {:>12} {:>7} {:>10} {:>10} {:>11}",
        "phase",
        "axis",
        "mean pN",
        "std pN",
        "thermal",
        "thermal+meas",
        "ratio",
        "trk nm",
        "true std",
        "follow rms"
    )?;
    for p in phases {
        for (k, name) in ["x", "y", "z"].iter().enumerate() {
            writeln!(
                out,
                "{:<30} {:<4} {:>9.4} {:>9.4} {:>10.4} {:>12.4} {:>7.3} {:>10.2} {:>10.4} {:>11.4}",
                p.phase,
                name,
                p.mean_pn[k],
                p.std_pn[k],
                p.thermal_pn,
                p.thermal_with_noise_pn[k],
                p.std_pn[k] / p.thermal_with_noise_pn[k],
                p.tracker_noise_nm[k],
                p.true_std_pn[k],
                p.force_following_rms_pn[k]
            )?;
        }
    }
    writeln!(
        out, "thermal = sqrt(2 k_B T gamma / dt) for the {:.0} Hz tick; thermal+meas adds the velocity noise of the tracker, sqrt(2) gamma sigma_m / dt; \"true std\" uses the twin's true velocity and applied force (= thermal up to sampling); k_p = {:.3} pN/um", 1.0 / dt, kp * 1e6)?;
    Ok(())
}

/// 000 IV.C's statistics over capture ticks `range`: drag `γ (p[j+1] − p[j])/Δt` from the
/// measured positions minus the tick's magnetic force from the Hall sensors.
pub fn phase_stats(name: &str, range: std::ops::Range<u64>, input: &PhaseInput<'_>) -> PhaseStats {
    let PhaseInput {
        measured,
        desired,
        true_pos,
        forces,
        gamma_n_s_per_m: gamma,
        dt_s: dt,
        temperature_k,
    } = *input;
    let (mut d, mut dt_true, mut trk, mut follow) = (
        AxisStats::default(),
        AxisStats::default(),
        AxisStats::default(),
        AxisStats::default(),
    );
    for j in range.start as usize..range.end as usize {
        let (Some(Some(p0)), Some(Some(p1)), Some(f)) =
            (measured.get(j), measured.get(j + 1), forces.get(j))
        else {
            continue;
        };
        let Some(hall) = f.hall_m else { continue };
        d.push((p1 - p0) * (gamma / dt) - hall);
        if let (Some(t0), Some(t1)) = (true_pos.get(j), true_pos.get(j + 1)) {
            dt_true.push((t1 - t0) * (gamma / dt) - f.applied_m);
            trk.push(p0 - t0);
        }
        // The command of tick k acts over tick k: compare it with that tick's Hall force.
        if let Some(Some(want)) = desired.get(j) {
            follow.push(hall - want);
        }
    }
    let pn = |v: Vector3<f64>| [v[0] * 1e12, v[1] * 1e12, v[2] * 1e12];
    let thermal = theory::thermal_force_std_n(gamma, temperature_k, dt);
    let s_m = trk.std();
    let with_noise = s_m.map(|s| (thermal * thermal + 2.0 * (gamma * s / dt).powi(2)).sqrt());
    let rms = |a: &AxisStats| {
        let (m, s) = (a.mean(), a.std());
        Vector3::from_fn(|k, _| (m[k] * m[k] + s[k] * s[k]).sqrt())
    };
    PhaseStats {
        phase: name.to_string(),
        samples: d.count(),
        mean_pn: pn(d.mean()),
        std_pn: pn(d.std()),
        thermal_pn: thermal * 1e12,
        thermal_with_noise_pn: pn(with_noise),
        tracker_noise_nm: [s_m[0] * 1e9, s_m[1] * 1e9, s_m[2] * 1e9],
        true_std_pn: pn(dt_true.std()),
        force_following_rms_pn: pn(rms(&follow)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drag_minus_hall_recovers_the_residual_force() {
        // Positions built so that γ Δp/Δt = Hall force + w_j with w_j = ±1 pN alternating:
        // the statistic's mean is 0 and its std 1 pN (n/(n-1) corrected), whatever the Hall
        // force does.
        let (gamma, dt, n) = (1e-8, 1e-3, 1000usize);
        let mut p = vec![Vector3::zeros()];
        let mut forces = Vec::new();
        for j in 0..n {
            let hall = Vector3::new((j as f64).sin(), 0.5, -(j as f64 * 0.1).cos()) * 1e-12;
            let w = if j % 2 == 0 { 1e-12 } else { -1e-12 };
            let last = p[j];
            p.push(last + (hall + Vector3::repeat(w)) * (dt / gamma));
            forces.push(TickForce {
                hall_m: Some(hall),
                applied_m: hall,
            });
        }
        let measured: Vec<_> = p.iter().copied().map(Some).collect();
        let desired: Vec<_> = forces.iter().map(|f| f.hall_m).collect();
        let s = phase_stats(
            "test",
            0..n as u64,
            &PhaseInput {
                measured: &measured,
                desired: &desired,
                true_pos: &p,
                forces: &forces,
                gamma_n_s_per_m: gamma,
                dt_s: dt,
                temperature_k: 298.0,
            },
        );
        assert_eq!(s.samples, n as u64);
        let want_std = (n as f64 / (n - 1) as f64).sqrt();
        for k in 0..3 {
            // Rounding of positions ~1e-10 m apart at this scale: 1e-6 pN.
            assert!(s.mean_pn[k].abs() < 1e-6, "{s:?}");
            assert!((s.std_pn[k] - want_std).abs() < 1e-6, "{s:?}");
            // True = measured: no tracker noise, so thermal+meas is the thermal force.
            assert_eq!(s.tracker_noise_nm[k], 0.0);
            assert!((s.thermal_with_noise_pn[k] - s.thermal_pn).abs() < 1e-12);
            assert!(s.force_following_rms_pn[k] < 1e-12);
        }
        let thermal = theory::thermal_force_std_n(gamma, 298.0, dt) * 1e12;
        assert_eq!(s.thermal_pn, thermal);
        assert!(table(&[s], dt, 1e-7).contains("test"));
    }
}
