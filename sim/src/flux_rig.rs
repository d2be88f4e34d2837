//! The flux-controlled actuator (controller + twin at 100 kHz) and the experiments of
//! 000 III.B–D run on it: frequency responses of flux (000:Fig.6) and force (000:Fig.7)
//! generation, and bias/hysteresis of current-based versus closed-loop flux generation
//! (000:Fig.5, Fig.8).
//!
//! **Measuring a response.** Each frequency runs on a fresh rig: `settle` samples to let the
//! transients die (the slowest closed-loop mode is the plant pole 0.9733 cancelled by the
//! controller, 1e-12 after about 1000 samples), then a window holding an integer number of
//! periods (the frequency is snapped to it; the snapped value is reported). The response is
//! the single-bin DFT of the output over the window divided by that of the desired signal,
//! which removes any bias (remanence) and averages the Hall noise.

use magservo_actuation::flux_control::{FluxController, FluxLoopDesign, Vec6};
use magservo_actuation::{Allocator, QuadraticForceModel};
use nalgebra::{Matrix6, Vector3};

use crate::actuator::{ActuatorTwin, ActuatorTwinConfig};
use crate::SimError;

/// Controller and twin in one loop.
#[derive(Debug, Clone)]
pub struct FluxRig {
    /// The six-channel controller.
    pub controller: FluxController,
    /// The actuator twin.
    pub twin: ActuatorTwin,
}

impl FluxRig {
    /// A rig from a loop design, the controller's coupling model `b_model` and the twin.
    pub fn new(
        design: FluxLoopDesign,
        b_model: &Matrix6<f64>,
        twin: ActuatorTwinConfig,
    ) -> Result<Self, SimError> {
        let controller = FluxController::new(design, b_model).map_err(|e| SimError::Failed {
            what: "flux controller",
            reason: e.to_string(),
        })?;
        Ok(Self {
            controller,
            twin: ActuatorTwin::new(twin)?,
        })
    }

    /// One 100 kHz sample: read the Hall sensors, compute the command for `v_d[k + d]`, apply
    /// it. Returns the reading `v_m[k]` and the command `u[k]`.
    pub fn step(&mut self, v_d_ahead: &Vec6) -> (Vec6, Vec6) {
        let vm = self.twin.measure();
        let u = self.controller.step(v_d_ahead, &vm);
        self.twin.advance(&u);
        (vm, u)
    }

    /// Open-loop current-based generation (000 III.B's first experiment): the static inverse
    /// `u = B⁻¹ v_d` of the controller's coupling model, no feedback. Returns `v_m[k]`.
    pub fn step_open_loop(&mut self, b_inv: &Matrix6<f64>, v_d: &Vec6) -> Vec6 {
        let vm = self.twin.measure();
        self.twin.advance(&(b_inv * v_d));
        vm
    }
}

/// Voltage allocation 000:(6) of the force `f` (N) along the setup's direction.
fn allocate_along(setup: &ForceSetup<'_>, f: f64) -> Result<Vec6, SimError> {
    setup
        .allocator
        .allocate(&(setup.direction_a * f), &setup.pos_a)
        .map_err(|e| SimError::Failed {
            what: "allocation",
            reason: e.to_string(),
        })
}

/// One frequency of a response (one input, one output).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResponsePoint {
    /// Frequency (snapped to the window), Hz.
    pub freq_hz: f64,
    /// Driven input (pole 1..6 or axis 0..2).
    pub input: usize,
    /// Observed output.
    pub output: usize,
    /// |output| / |desired|.
    pub magnitude: f64,
    /// Phase of the output relative to the desired signal, degrees.
    pub phase_deg: f64,
    /// The design's prediction of the magnitude.
    pub theory_magnitude: f64,
    /// The design's prediction of the phase, degrees (NaN where the output should be zero).
    pub theory_phase_deg: f64,
}

/// Samples left for transients before each measurement window.
pub const SETTLE_SAMPLES: usize = 3000;

/// Window length (samples) and snapped frequency for `f_hz` at sample time `dt`: at least
/// `min_samples` and an integer number of periods.
pub fn window(f_hz: f64, dt: f64, min_samples: usize) -> (usize, f64) {
    let per_period = 1.0 / (f_hz * dt);
    let periods = (min_samples as f64 / per_period).ceil().max(1.0);
    let n = (periods * per_period).round() as usize;
    (n, periods / (n as f64 * dt))
}

/// Single-bin DFT phasor `(2/N) Σ x[k] e^{−jωkΔt}` as (re, im).
fn phasor(xs: &[f64], f_hz: f64, dt: f64) -> (f64, f64) {
    let w = 2.0 * std::f64::consts::PI * f_hz * dt;
    let (mut re, mut im) = (0.0, 0.0);
    for (k, x) in xs.iter().enumerate() {
        let a = w * k as f64;
        re += x * a.cos();
        im -= x * a.sin();
    }
    let s = 2.0 / xs.len() as f64;
    (re * s, im * s)
}

fn wrap_deg(d: f64) -> f64 {
    let mut d = d % 360.0;
    if d > 180.0 {
        d -= 360.0;
    }
    if d <= -180.0 {
        d += 360.0;
    }
    d
}

/// Ratio of two phasors as (magnitude, phase in degrees).
fn ratio(out: (f64, f64), reference: (f64, f64)) -> (f64, f64) {
    let mag = (out.0.hypot(out.1)) / reference.0.hypot(reference.1);
    let ph = out.1.atan2(out.0) - reference.1.atan2(reference.0);
    (mag, wrap_deg(ph.to_degrees()))
}

/// 000:Fig.6 — the desired voltage of pole `pole` (0-based) is `amplitude_v · sin(ωt)`, the
/// others zero; for each frequency, the response of all six Hall voltages. `make_rig` builds a
/// fresh rig for each frequency.
pub fn flux_response(
    make_rig: &dyn Fn() -> Result<FluxRig, SimError>,
    pole: usize,
    amplitude_v: f64,
    freqs_hz: &[f64],
) -> Result<Vec<ResponsePoint>, SimError> {
    let mut out = Vec::new();
    for &f0 in freqs_hz {
        let mut rig = make_rig()?;
        let design = *rig.controller.design();
        let dt = design.zoh.dt_s;
        let (n, f) = window(f0, dt, 4000);
        let d = design.preview;
        let w = 2.0 * std::f64::consts::PI * f;
        let desired = |k: usize| {
            let t = (k as f64 - SETTLE_SAMPLES as f64) * dt;
            let mut v = Vec6::zeros();
            v[pole] = amplitude_v * (w * t).sin();
            v
        };
        let mut vm: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
        let mut reference = Vec::with_capacity(n);
        for k in 0..SETTLE_SAMPLES + n {
            let (m, _) = rig.step(&desired(k + d));
            if k >= SETTLE_SAMPLES {
                for (i, series) in vm.iter_mut().enumerate() {
                    series.push(m[i]);
                }
                reference.push(desired(k)[pole]);
            }
        }
        let pr = phasor(&reference, f, dt);
        let (tm, tp) = design.theoretical_response(f);
        for (i, series) in vm.iter().enumerate() {
            let (mag, ph) = ratio(phasor(series, f, dt), pr);
            out.push(ResponsePoint {
                freq_hz: f,
                input: pole,
                output: i,
                magnitude: mag,
                phase_deg: ph,
                theory_magnitude: if i == pole { tm } else { 0.0 },
                theory_phase_deg: if i == pole { wrap_deg(tp) } else { f64::NAN },
            });
        }
    }
    Ok(out)
}

/// Everything a force experiment needs besides the rig.
pub struct ForceSetup<'a> {
    /// The flux force model 000:(5) (inputs: Hall voltages).
    pub model: &'a QuadraticForceModel,
    /// Voltage allocation 000:(6).
    pub allocator: &'a dyn Allocator,
    /// Probe position, m (frame A).
    pub pos_a: Vector3<f64>,
    /// Unit direction of the desired force, frame A.
    pub direction_a: Vector3<f64>,
    /// Samples between allocations (1: allocate every 100 kHz sample; 62 ≈ the 1.6 kHz tick).
    pub allocation_every: usize,
    /// Rotation from frame A to the frame the force components are reported in.
    pub to_report: nalgebra::Matrix3<f64>,
}

impl std::fmt::Debug for ForceSetup<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForceSetup")
            .field("pos_a", &self.pos_a)
            .field("direction_a", &self.direction_a)
            .field("allocation_every", &self.allocation_every)
            .finish()
    }
}

/// Run a sinusoidal force `amplitude_n sin(ωt)` along the setup's direction through voltage
/// allocation and the flux loop; returns the three force components (N, frame A) computed from
/// the Hall readings over the measurement window, and the desired force.
fn run_force(
    rig: &mut FluxRig,
    setup: &ForceSetup<'_>,
    amplitude_n: f64,
    f: f64,
    n: usize,
) -> Result<([Vec<f64>; 3], Vec<f64>), SimError> {
    let dt = rig.controller.design().zoh.dt_s;
    let d = rig.controller.design().preview;
    let w = 2.0 * std::f64::consts::PI * f;
    let every = setup.allocation_every.max(1);
    let desired = |k: usize| amplitude_n * (w * (k as f64 - SETTLE_SAMPLES as f64) * dt).sin();
    let mut held = Vec6::zeros();
    let mut forces = [
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    ];
    let mut reference = Vec::with_capacity(n);
    for k in 0..SETTLE_SAMPLES + n {
        if k % every == 0 {
            held = allocate_along(setup, desired(k + d))?;
        }
        let (vm, _) = rig.step(&held);
        if k >= SETTLE_SAMPLES {
            let fm = setup.to_report * setup.model.force_a(&setup.pos_a, &vm);
            for a in 0..3 {
                forces[a].push(fm[a]);
            }
            reference.push(desired(k));
        }
    }
    Ok((forces, reference))
}

/// 000:Fig.7 — desired force `amplitude_n sin(ωt)` along the setup's direction; the response
/// of the three force components, with the same experiment on `make_ideal` (the exact discrete
/// model) as the design's prediction.
pub fn force_response(
    make_rig: &dyn Fn() -> Result<FluxRig, SimError>,
    make_ideal: &dyn Fn() -> Result<FluxRig, SimError>,
    setup: &ForceSetup<'_>,
    axis: usize,
    amplitude_n: f64,
    freqs_hz: &[f64],
) -> Result<Vec<ResponsePoint>, SimError> {
    let mut out = Vec::new();
    for &f0 in freqs_hz {
        let mut rig = make_rig()?;
        let dt = rig.controller.design().zoh.dt_s;
        let (n, f) = window(f0, dt, 4000);
        let (forces, reference) = run_force(&mut rig, setup, amplitude_n, f, n)?;
        let (ideal, _) = run_force(&mut make_ideal()?, setup, amplitude_n, f, n)?;
        let pr = phasor(&reference, f, dt);
        for a in 0..3 {
            let (mag, ph) = ratio(phasor(&forces[a], f, dt), pr);
            let (tm, tp) = ratio(phasor(&ideal[a], f, dt), pr);
            out.push(ResponsePoint {
                freq_hz: f,
                input: axis,
                output: a,
                magnitude: mag,
                phase_deg: ph,
                theory_magnitude: tm,
                theory_phase_deg: if a == axis { tp } else { f64::NAN },
            });
        }
    }
    Ok(out)
}

/// Bias and loop width of one Hall channel over a sinusoidal cycle (000:Fig.5, Fig.8).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChannelHysteresis {
    /// Mean of `v_m − v_d`, V.
    pub bias_v: f64,
    /// Largest gap between the rising and falling branches of `v_m` at equal `v_d`, V.
    pub loop_width_v: f64,
    /// Peak |v_d| over the cycle, V.
    pub amplitude_v: f64,
}

/// Loop metrics of a channel from samples of `v_d` and `v_m` over whole cycles: `v_d` in 16
/// bins, the mean `v_m` of the rising and the falling half in each, the largest gap.
pub fn channel_hysteresis(v_d: &[f64], v_m: &[f64]) -> ChannelHysteresis {
    let n = v_d.len();
    let bias = v_m.iter().zip(v_d).map(|(m, d)| m - d).sum::<f64>() / n as f64;
    let amp = v_d.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    const BINS: usize = 16;
    let mut sums = [[0.0f64; 2]; BINS];
    let mut counts = [[0usize; 2]; BINS];
    for k in 1..n {
        if amp == 0.0 {
            break;
        }
        let rising = usize::from(v_d[k] < v_d[k - 1]);
        let b = (((v_d[k] / amp + 1.0) / 2.0 * BINS as f64) as usize).min(BINS - 1);
        sums[b][rising] += v_m[k] - v_d[k];
        counts[b][rising] += 1;
    }
    let mut width = 0.0f64;
    for b in 0..BINS {
        if counts[b][0] > 0 && counts[b][1] > 0 {
            let gap = sums[b][0] / counts[b][0] as f64 - sums[b][1] / counts[b][1] as f64;
            width = width.max(gap.abs());
        }
    }
    ChannelHysteresis {
        bias_v: bias,
        loop_width_v: width,
        amplitude_v: amp,
    }
}

/// Time series of one hysteresis run (sampled every `decimate` samples).
#[derive(Debug, Clone, Default)]
pub struct HysteresisRun {
    /// Time, s.
    pub t_s: Vec<f64>,
    /// Desired voltages, V.
    pub v_d: Vec<Vec6>,
    /// Hall readings, V.
    pub v_m: Vec<Vec6>,
    /// Coil currents, A.
    pub currents: Vec<Vec6>,
    /// Desired force along the direction, N.
    pub f_d: Vec<f64>,
    /// Force from the Hall readings, N (frame A).
    pub f_m: Vec<Vector3<f64>>,
    /// Per-channel bias and loop width over the last `cycles` cycles, from the last sample of
    /// each allocation hold.
    pub channels: [ChannelHysteresis; 6],
    /// Mean of the force error along the desired direction, N.
    pub force_bias_n: f64,
    /// RMS of the force error vector, N.
    pub force_rms_error_n: f64,
}

/// A sinusoidal force request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SineForce {
    /// Amplitude, N.
    pub amplitude_n: f64,
    /// Frequency, Hz.
    pub f_hz: f64,
    /// Cycles measured (after one settling cycle).
    pub cycles: usize,
}

/// 000 III.B: a sinusoidal force request through voltage allocation, generated either
/// current-based (open loop, `u = B⁻¹ v_d`) or by closed-loop flux control; time series kept
/// every `decimate` samples.
pub fn hysteresis_run(
    rig: &mut FluxRig,
    b_model: &Matrix6<f64>,
    setup: &ForceSetup<'_>,
    request: SineForce,
    closed_loop: bool,
    decimate: usize,
) -> Result<HysteresisRun, SimError> {
    let SineForce {
        amplitude_n,
        f_hz,
        cycles,
    } = request;
    let b_inv = b_model.try_inverse().ok_or(SimError::BadParameter {
        name: "coupling matrix B",
        value: b_model.determinant(),
        why: "must be invertible",
    })?;
    let dt = rig.controller.design().zoh.dt_s;
    let per = (1.0 / (f_hz * dt)).round() as usize;
    let total = per * (cycles + 1);
    let w = 2.0 * std::f64::consts::PI / (per as f64 * dt);
    let d = rig.controller.design().preview;
    let every = setup.allocation_every.max(1);
    let mut run = HysteresisRun::default();
    let mut held = Vec6::zeros();
    let mut held_ahead = Vec6::zeros();
    let mut vd_win = vec![Vec::new(); 6];
    let mut vm_win = vec![Vec::new(); 6];
    let (mut bias_sum, mut err_sq, mut n_err) = (0.0, 0.0, 0usize);
    for k in 0..total {
        let fd = |k: usize| amplitude_n * (w * k as f64 * dt).sin();
        if k % every == 0 {
            held = allocate_along(setup, fd(k))?;
            // Without preview the request d steps ahead is the same one.
            held_ahead = if d == 0 {
                held
            } else {
                allocate_along(setup, fd(k + d))?
            };
        }
        let vm = if closed_loop {
            rig.step(&held_ahead).0
        } else {
            rig.step_open_loop(&b_inv, &held)
        };
        let fm = setup.model.force_a(&setup.pos_a, &vm);
        if k >= per {
            // Loop metrics from the last sample of each allocation hold (the flux loop has
            // settled onto the held v_d there; open loop, what is left is the plant's lag).
            if (k + 1) % every == 0 {
                for i in 0..6 {
                    vd_win[i].push(held[i]);
                    vm_win[i].push(vm[i]);
                }
            }
            let e = fm - setup.direction_a * fd(k);
            bias_sum += e.dot(&setup.direction_a);
            err_sq += e.norm_squared();
            n_err += 1;
        }
        if k % decimate.max(1) == 0 {
            run.t_s.push(k as f64 * dt);
            run.v_d.push(held);
            run.v_m.push(vm);
            run.currents.push(rig.twin.currents());
            run.f_d.push(fd(k));
            run.f_m.push(fm);
        }
    }
    for i in 0..6 {
        run.channels[i] = channel_hysteresis(&vd_win[i], &vm_win[i]);
    }
    run.force_bias_n = bias_sum / n_err as f64;
    run.force_rms_error_n = (err_sq / n_err as f64).sqrt();
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magservo_actuation::flux_control::b_paper_000;
    use nalgebra::Vector3;

    fn ideal() -> Result<FluxRig, SimError> {
        FluxRig::new(
            FluxLoopDesign::paper_000(0),
            &b_paper_000(),
            ActuatorTwinConfig::ideal(b_paper_000()),
        )
    }

    #[test]
    fn ideal_flux_response_equals_the_design_to_1e_9() {
        let pts = flux_response(&ideal, 4, 2.0, &[100.0, 1000.0, 4000.0]).unwrap();
        for p in &pts {
            if p.output == p.input {
                assert!((p.magnitude - p.theory_magnitude).abs() < 1e-9, "{p:?}");
                assert!((p.phase_deg - p.theory_phase_deg).abs() < 1e-7, "{p:?}");
            } else {
                assert!(p.magnitude < 1e-9, "{p:?}");
            }
        }
    }

    #[test]
    fn force_generation_follows_the_request_and_the_design() {
        // 000:Fig.7: 5 pN along one axis through voltage allocation (exact, at 100 kHz) and
        // the realistic twin: within 1% of the ideal loop in magnitude, 1° in phase, cross-axis
        // forces below 1% of the request, at 10 Hz and 1 kHz.
        use magservo_actuation::{ExactAllocator, FluxForceModel};
        let model = FluxForceModel::paper_000().quadratic().unwrap();
        let alloc = ExactAllocator::new(model.clone(), None);
        let setup = ForceSetup {
            model: &model,
            allocator: &alloc,
            pos_a: Vector3::zeros(),
            direction_a: Vector3::new(1.0, -1.0, 0.0).normalize(),
            allocation_every: 1,
            to_report: nalgebra::Matrix3::identity(),
        };
        let make = || {
            FluxRig::new(
                FluxLoopDesign::paper_000(0),
                &b_paper_000(),
                ActuatorTwinConfig::realistic(b_paper_000(), 3),
            )
        };
        let pts = force_response(&make, &ideal, &setup, 0, 5e-12, &[10.0, 1000.0]).unwrap();
        let d = setup.direction_a;
        for f in pts.chunks(3) {
            // Project onto the request direction: components along d should carry the response.
            let along: f64 = f.iter().map(|p| p.magnitude * d[p.output].abs()).sum();
            let theory: f64 = f
                .iter()
                .map(|p| p.theory_magnitude * d[p.output].abs())
                .sum();
            assert!((along / theory - 1.0).abs() < 0.01, "{f:?}");
            assert!(f[2].magnitude < 0.01, "cross-axis {f:?}");
            assert!(
                (f[0].phase_deg - f[0].theory_phase_deg).abs() < 1.0,
                "{f:?}"
            );
        }
    }

    #[test]
    fn realistic_twin_matches_the_design_within_1_percent_and_1_degree() {
        // 000 III.C: λ_c = 0.8179, λ_e = 0.3659, d = 0, 2 V on P5, 0.1–4 kHz; coupling to the
        // other poles below 1% of the driven pole at 4 kHz. The twin has a ±0.5% error in the
        // entries of B, remanence, hysteresis, the 3 A limit and Hall noise. (A 2% error in B
        // alone already gives 1.3% coupling at 4 kHz: the loop boosts the command ~40-fold there,
        // and the estimator at 16 kHz only partly rejects the resulting disturbance.)
        let b_true = b_paper_000().map_with_location(|r, c, v| {
            v * (1.0 + 0.005 * (((r * 7 + c * 3) % 5) as f64 - 2.0) / 2.0)
        });
        let make = || {
            FluxRig::new(
                FluxLoopDesign::paper_000(0),
                &b_paper_000(),
                ActuatorTwinConfig::realistic(b_true, 7),
            )
        };
        let pts = flux_response(&make, 4, 2.0, &[100.0, 500.0, 1000.0, 2000.0, 4000.0]).unwrap();
        for p in &pts {
            if p.output == p.input {
                assert!(
                    (p.magnitude / p.theory_magnitude - 1.0).abs() < 0.01,
                    "{p:?}"
                );
                assert!((p.phase_deg - p.theory_phase_deg).abs() < 1.0, "{p:?}");
            } else if p.freq_hz > 3000.0 {
                assert!(p.magnitude < 0.01, "coupling {p:?}");
            }
        }
    }
}
