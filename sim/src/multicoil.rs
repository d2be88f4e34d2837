//! The magnetic twin of the 9-coil multi-coil rig of paper 002 (BatMag, II): iron-core
//! electromagnets whose field is computed from their physical sources, not from the polynomial
//! the calibration fits ([`MulticoilField`]), a simulated three-axis teslameter behind
//! [`FieldProbe`] ([`Teslameter`]), and the coil bank behind [`CoilDriver`], whose coils heat
//! by 002:(1) ([`TwinCoilBank`]).
//!
//! # The coil model
//! Each coil is a winding and an iron core on one axis `u` (unit vector from the workspace
//! centre towards the coil):
//! * the **winding** (002 Table II: 1274 turns, inner/outer diameter 20/41 mm, 50 mm long) is a
//!   thick solenoid: coaxial circular current loops at Gauss–Legendre nodes over its radius and
//!   length, each carrying its share of the `turns · I` ampere-turns;
//! * the **core** (Ø 20 mm, 100 mm long) is a uniformly magnetised cylinder, whose field is that
//!   of its surface current `K = M` (A/m) on the mantle: loops along the core's length. The
//!   magnetisation is `μ₀M = κ I` (κ in T/A, [`CoilGeometry::core_polarisation_t_per_a`]),
//!   optionally saturating as `μ₀M = J_s tanh(κ I / J_s)`.
//!
//! The field of one loop is the closed form in complete elliptic integrals (Simpson, Lane,
//! Immer & Youngquist, NASA/TM-2001-210130), the integrals by the arithmetic–geometric mean. The
//! sources lie outside the workspace, so the twin's field there is exactly divergence- and
//! curl-free, as the harmonic calibration model assumes, but it is not a polynomial.
//!
//! Positive current magnetises the core along `+u`: at the workspace centre the coil's field
//! points away from the coil.
//!
//! # Arrangement ([`nine_coil_arrangement`])
//! 002 Fig. 2 shows nine coils on a sphere around a 35 mm workspace but gives no coordinates.
//! The twin's choice leaves the +x and +y sides (the two cameras, 002 III.A) and the top (+z)
//! open: every coil axis is at least 50° from +x, +y and +z. One coil below (−z), one on −x, a
//! lower ring of four at elevation −35° (azimuths 45°, 135°, 225°, 315°) and an upper ring of
//! three at elevation +25° (azimuths 135°, 225°, 315°). The core tips are
//! [`BATMAG_TIP_DISTANCE_M`] (35 mm) from the centre, outside the cube's 30.3 mm half-diagonal.

use magservo_actuation::multicoil::thermal::CoilThermal;
use magservo_actuation::multicoil::{FieldJet, FieldModel};
use magservo_core::constants::MU0_H_PER_M;
use magservo_core::{
    ActuatorCommand, ActuatorUnit, CoilDriver, DriverError, FieldProbe, FieldSample,
};
use magservo_datasets::mie::gauss_legendre;
use nalgebra::{Matrix3, Matrix3xX, Rotation3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::SimError;

/// Complete elliptic integrals of the first and second kind, K(m) and E(m), parameter m = k²
/// in [0, 1), by the arithmetic–geometric mean (quadratic convergence; machine precision in at
/// most ~6 iterations for m ≤ 1 − 1e-12).
pub fn elliptic_ke(m: f64) -> (f64, f64) {
    let mut a = 1.0;
    let mut b = (1.0 - m).sqrt();
    let mut c2 = m; // c_0² = m
    let mut sum = 0.5 * c2; // Σ 2^{n−1} c_n²
    let mut pow = 0.5;
    for _ in 0..40 {
        if (a - b).abs() <= 1e-16 * a {
            break;
        }
        let an = 0.5 * (a + b);
        let bn = (a * b).sqrt();
        let cn = 0.5 * (a - b);
        a = an;
        b = bn;
        pow *= 2.0;
        c2 = cn * cn;
        sum += pow * c2;
    }
    let k = std::f64::consts::PI / (2.0 * a);
    (k, k * (1.0 - sum))
}

/// Flux density (T) of a circular loop of radius `a_m` (m) carrying `current_a` (A), centred at
/// the origin in the plane z = 0 with its moment along +z, at the point (ρ, z) of its own
/// cylinder coordinates. Returns (B_ρ, B_z). Simpson et al. (2001), eqs. for B_ρ and B_z.
pub fn loop_field(a_m: f64, current_a: f64, rho_m: f64, z_m: f64) -> (f64, f64) {
    let r2 = rho_m * rho_m + z_m * z_m;
    let alpha2 = a_m * a_m + r2 - 2.0 * a_m * rho_m;
    let beta2 = a_m * a_m + r2 + 2.0 * a_m * rho_m;
    let beta = beta2.sqrt();
    let m = 1.0 - alpha2 / beta2;
    let (k, e) = elliptic_ke(m);
    let c = MU0_H_PER_M * current_a / std::f64::consts::PI;
    let bz = c / (2.0 * alpha2 * beta) * ((a_m * a_m - r2) * e + alpha2 * k);
    // B_ρ → 0 on the axis; the bracket cancels like ρ² there.
    let brho = if rho_m < 1e-9 * a_m {
        0.0
    } else {
        c * z_m / (2.0 * alpha2 * beta * rho_m) * ((a_m * a_m + r2) * e - alpha2 * k)
    };
    (brho, bz)
}

/// One iron-core electromagnet (002 Table II) on its axis.
#[derive(Debug, Clone, PartialEq)]
pub struct CoilGeometry {
    /// Unit vector from the workspace centre to the coil.
    pub axis: Vector3<f64>,
    /// Distance from the workspace centre to the core's tip, m.
    pub tip_distance_m: f64,
    /// Turns of the winding (1274).
    pub turns: f64,
    /// Inner and outer radius of the winding, m (10, 20.5 mm).
    pub winding_radii_m: (f64, f64),
    /// Length of the winding, m (50 mm).
    pub winding_length_m: f64,
    /// Axial distance from the core's tip to the winding's near end, m.
    pub winding_setback_m: f64,
    /// Core radius, m (10 mm).
    pub core_radius_m: f64,
    /// Core length, m (100 mm).
    pub core_length_m: f64,
    /// Core polarisation per ampere κ = μ₀M/I, T/A.
    pub core_polarisation_t_per_a: f64,
    /// Saturation polarisation J_s = μ₀M_s, T; `None`: linear core.
    pub core_saturation_t: Option<f64>,
}

/// The twin's distance from the workspace centre to each core's tip, m. 002 gives none; at
/// 35 mm the nine coils deliver both robots' forces on 002's paths within 2.5 A (at 40 mm they
/// saturate off-centre, BENCHMARKS.md), and the tips stay outside the 35 mm cube's corners.
pub const BATMAG_TIP_DISTANCE_M: f64 = 35e-3;

impl CoilGeometry {
    /// A BatMag coil (002 Table II) on `axis` with its tip `tip_distance_m` from the centre:
    /// winding set back 5 mm from the tip; κ = 0.8 T/A, the order a Ø20×100 mm iron core reaches
    /// in its own winding (demagnetising factor ≈ 0.04 for aspect ratio 5: μ₀M ≈ μ₀nI/N); linear.
    pub fn batmag(axis: Vector3<f64>, tip_distance_m: f64) -> Self {
        Self {
            axis: axis.normalize(),
            tip_distance_m,
            turns: 1274.0,
            winding_radii_m: (10e-3, 20.5e-3),
            winding_length_m: 50e-3,
            winding_setback_m: 5e-3,
            core_radius_m: 10e-3,
            core_length_m: 100e-3,
            core_polarisation_t_per_a: 0.8,
            core_saturation_t: None,
        }
    }

    fn validate(&self, k: usize) -> Result<(), SimError> {
        let checks: [(&'static str, f64, bool); 7] = [
            (
                "tip_distance_m",
                self.tip_distance_m,
                self.tip_distance_m > 0.0,
            ),
            ("turns", self.turns, self.turns >= 0.0),
            (
                "winding_radii_m",
                self.winding_radii_m.0,
                self.winding_radii_m.0 > 0.0 && self.winding_radii_m.1 > self.winding_radii_m.0,
            ),
            (
                "winding_length_m",
                self.winding_length_m,
                self.winding_length_m > 0.0,
            ),
            (
                "core_radius_m",
                self.core_radius_m,
                self.core_radius_m > 0.0,
            ),
            (
                "core_length_m",
                self.core_length_m,
                self.core_length_m > 0.0,
            ),
            (
                "core_polarisation_t_per_a",
                self.core_polarisation_t_per_a,
                self.core_polarisation_t_per_a >= 0.0,
            ),
        ];
        for (name, value, ok) in checks {
            if !(ok && value.is_finite()) {
                return Err(SimError::Failed {
                    what: "multi-coil twin",
                    reason: format!("coil {}: {name} = {value} is out of range", k + 1),
                });
            }
        }
        let unit = (self.axis.norm() - 1.0).abs() < 1e-9;
        if !unit {
            return Err(SimError::Failed {
                what: "multi-coil twin",
                reason: format!("coil {}: axis is not a unit vector", k + 1),
            });
        }
        Ok(())
    }
}

/// The twin's nine coil axes (see the module doc): unit vectors from the centre to each coil,
/// in the order coil 1..9.
pub fn nine_coil_arrangement() -> [Vector3<f64>; 9] {
    let dir = |az_deg: f64, el_deg: f64| {
        let (az, el) = (az_deg.to_radians(), el_deg.to_radians());
        Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
    };
    [
        dir(0.0, -90.0),
        dir(180.0, 0.0),
        dir(45.0, -35.0),
        dir(135.0, -35.0),
        dir(225.0, -35.0),
        dir(315.0, -35.0),
        dir(135.0, 25.0),
        dir(225.0, 25.0),
        dir(315.0, 25.0),
    ]
}

/// Quadrature of one source: a loop of radius `radius_m` at axial position `s_m` carrying
/// `weight` ampere-turns per ampere of coil current (winding) or amperes per tesla of core
/// polarisation (core).
#[derive(Debug, Clone, Copy)]
struct Loop {
    radius_m: f64,
    s_m: f64,
    weight: f64,
}

/// One coil's sources as quadrature loops.
#[derive(Debug, Clone)]
struct CoilSources {
    axis: Vector3<f64>,
    winding: Vec<Loop>,
    core: Vec<Loop>,
    kappa_t_per_a: f64,
    saturation_t: Option<f64>,
}

/// Composite Gauss–Legendre nodes on [lo, hi]: `panels` equal panels of `n` nodes.
fn composite(lo: f64, hi: f64, panels: usize, gl: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let h = (hi - lo) / panels as f64;
    let mut out = Vec::with_capacity(panels * gl.len());
    for p in 0..panels {
        let a = lo + p as f64 * h;
        for &(x, w) in gl {
            out.push((a + 0.5 * h * (x + 1.0), 0.5 * h * w));
        }
    }
    out
}

/// How finely each coil is discretised: Gauss–Legendre points across the winding's thickness,
/// panels along winding and core (8 nodes each). The default reaches 1e-7 relative accuracy at
/// the workspace cube's corner (tested against a 4× finer rule).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Quadrature {
    /// Nodes across the winding's thickness.
    pub radial: usize,
    /// Panels along the winding.
    pub winding_panels: usize,
    /// Panels along the core.
    pub core_panels: usize,
}

impl Default for Quadrature {
    fn default() -> Self {
        Self {
            radial: 4,
            winding_panels: 3,
            core_panels: 6,
        }
    }
}

impl CoilSources {
    fn new(g: &CoilGeometry, q: Quadrature) -> Self {
        let gl8 = gauss_legendre(8, -1.0, 1.0);
        let glr = gauss_legendre(q.radial.max(1), -1.0, 1.0);
        let (r0, r1) = g.winding_radii_m;
        let s0 = g.tip_distance_m + g.winding_setback_m;
        let area = (r1 - r0) * g.winding_length_m;
        let mut winding = Vec::new();
        for (r, wr) in composite(r0, r1, 1, &glr) {
            for (s, ws) in composite(s0, s0 + g.winding_length_m, q.winding_panels.max(1), &gl8) {
                winding.push(Loop {
                    radius_m: r,
                    s_m: s,
                    weight: g.turns * wr * ws / area,
                });
            }
        }
        // Surface current K = M = J/μ₀ per metre of length.
        let core = composite(
            g.tip_distance_m,
            g.tip_distance_m + g.core_length_m,
            q.core_panels.max(1),
            &gl8,
        )
        .into_iter()
        .map(|(s, ws)| Loop {
            radius_m: g.core_radius_m,
            s_m: s,
            weight: ws / MU0_H_PER_M,
        })
        .collect();
        Self {
            axis: g.axis,
            winding,
            core,
            kappa_t_per_a: g.core_polarisation_t_per_a,
            saturation_t: g.core_saturation_t,
        }
    }

    /// Field of a set of loops (each at unit "current" times its weight), T, at `p_m`.
    fn loops_field(&self, loops: &[Loop], p_m: &Vector3<f64>) -> Vector3<f64> {
        let mut out = Vector3::zeros();
        for l in loops {
            let q = p_m - self.axis * l.s_m;
            let z = q.dot(&self.axis);
            let perp = q - self.axis * z;
            let rho = perp.norm();
            let (brho, bz) = loop_field(l.radius_m, l.weight, rho, z);
            out += self.axis * bz;
            if rho > 0.0 && brho != 0.0 {
                out += perp * (brho / rho);
            }
        }
        out
    }

    /// Core polarisation, T, at coil current `i_a`.
    fn polarisation_t(&self, i_a: f64) -> f64 {
        let j = self.kappa_t_per_a * i_a;
        match self.saturation_t {
            Some(js) if js > 0.0 => js * (j / js).tanh(),
            _ => j,
        }
    }

    /// Field, T, at `p_m` with current `i_a`.
    fn field(&self, p_m: &Vector3<f64>, i_a: f64) -> Vector3<f64> {
        if i_a == 0.0 {
            return Vector3::zeros();
        }
        self.loops_field(&self.winding, p_m) * i_a
            + self.loops_field(&self.core, p_m) * self.polarisation_t(i_a)
    }
}

/// The nine coils' physical field (see the module doc).
#[derive(Debug, Clone)]
pub struct MulticoilField {
    coils: Vec<CoilSources>,
}

impl MulticoilField {
    /// The field of `coils` with the default [`Quadrature`].
    pub fn new(coils: &[CoilGeometry]) -> Result<Self, SimError> {
        Self::with_quadrature(coils, Quadrature::default())
    }

    /// The field of `coils` discretised by `q`.
    pub fn with_quadrature(coils: &[CoilGeometry], q: Quadrature) -> Result<Self, SimError> {
        if coils.is_empty() {
            return Err(SimError::Failed {
                what: "multi-coil twin",
                reason: "no coils".into(),
            });
        }
        for (k, c) in coils.iter().enumerate() {
            c.validate(k)?;
        }
        Ok(Self {
            coils: coils.iter().map(|g| CoilSources::new(g, q)).collect(),
        })
    }

    /// Number of coils.
    pub fn n_coils(&self) -> usize {
        self.coils.len()
    }

    /// True when every core is linear (no saturation): the field is linear in the currents.
    pub fn is_linear(&self) -> bool {
        self.coils
            .iter()
            .all(|c| c.saturation_t.is_none_or(|js| js <= 0.0))
    }

    /// Flux density, T, at `p_m` (m, rig frame) for coil currents `currents_a` (A).
    pub fn field(&self, p_m: &Vector3<f64>, currents_a: &[f64]) -> Vector3<f64> {
        self.coils
            .iter()
            .zip(currents_a)
            .map(|(c, &i)| c.field(p_m, i))
            .sum()
    }

    /// Field of coil `k` alone at 1 A, T (= T/A for a linear core).
    pub fn unit_field(&self, k: usize, p_m: &Vector3<f64>) -> Vector3<f64> {
        self.coils[k].field(p_m, 1.0)
    }

    /// The field gradient G\[a\]\[i\] = ∂B_a/∂p_i, T/m, at `p_m`, by central differences with step
    /// 10 µm (truncation error ~(h/ℓ)² ≈ 1e-7 relative for the source distance ℓ ≳ 10 mm).
    /// Symmetric and traceless to that accuracy, since the field is curl- and divergence-free.
    pub fn gradient(&self, p_m: &Vector3<f64>, currents_a: &[f64]) -> Matrix3<f64> {
        let h = 1e-5;
        let mut g = Matrix3::zeros();
        for i in 0..3 {
            let mut d = Vector3::zeros();
            d[i] = h;
            let col = (self.field(&(p_m + d), currents_a) - self.field(&(p_m - d), currents_a))
                / (2.0 * h);
            g.set_column(i, &col);
        }
        g
    }
}

impl FieldModel for MulticoilField {
    fn n_coils(&self) -> usize {
        self.coils.len()
    }

    /// Each coil's field at 1 A and its gradient (central differences, as [`Self::gradient`]).
    /// With a saturating core this is the secant at 1 A, not the field per ampere at any
    /// current.
    fn jet(&self, p_m: &Vector3<f64>) -> FieldJet {
        let n = self.coils.len();
        let mut field = Matrix3xX::zeros(n);
        let mut gradient = [
            Matrix3xX::zeros(n),
            Matrix3xX::zeros(n),
            Matrix3xX::zeros(n),
        ];
        let h = 1e-5;
        for (k, c) in self.coils.iter().enumerate() {
            field.set_column(k, &c.field(p_m, 1.0));
            for (i, g) in gradient.iter_mut().enumerate() {
                let mut d = Vector3::zeros();
                d[i] = h;
                let col = (c.field(&(p_m + d), 1.0) - c.field(&(p_m - d), 1.0)) / (2.0 * h);
                g.set_column(k, &col);
            }
        }
        FieldJet { field, gradient }
    }
}

/// A simulated three-axis Hall teslameter (002 III.C: Senis AG): reads the true field at the
/// probe position through a small rotation (axis misalignment), adds an offset and Gaussian
/// noise per axis. Seeded.
#[derive(Debug, Clone)]
pub struct Teslameter {
    field: MulticoilField,
    currents_a: Vec<f64>,
    misalignment: Rotation3<f64>,
    offset_t: Vector3<f64>,
    noise: Normal<f64>,
    rng: Xoshiro256PlusPlus,
}

/// The teslameter's errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeslameterErrors {
    /// Noise standard deviation per axis, T.
    pub noise_t: f64,
    /// Offset per axis, T.
    pub offset_t: Vector3<f64>,
    /// Misalignment of the sensor axes: rotation vector, rad.
    pub misalignment_rad: Vector3<f64>,
}

impl Default for TeslameterErrors {
    /// 0.1 mT noise (the σ at 1 A), 20 µT offsets, 0.2° misalignment.
    fn default() -> Self {
        Self {
            noise_t: 1e-4,
            offset_t: Vector3::new(20e-6, -15e-6, 10e-6),
            misalignment_rad: Vector3::new(0.002, -0.003, 0.0015),
        }
    }
}

impl Teslameter {
    /// A teslameter in `field` with errors `e`, noise stream `seed`.
    pub fn new(field: MulticoilField, e: TeslameterErrors, seed: u64) -> Result<Self, SimError> {
        let noise = Normal::new(0.0, e.noise_t).map_err(|_| SimError::BadParameter {
            name: "noise_t",
            value: e.noise_t,
            why: "must be finite and >= 0",
        })?;
        let n = field.n_coils();
        Ok(Self {
            field,
            currents_a: vec![0.0; n],
            misalignment: Rotation3::new(e.misalignment_rad),
            offset_t: e.offset_t,
            noise,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
        })
    }

    /// Set the coil currents, A.
    pub fn set_currents(&mut self, currents_a: &[f64]) {
        self.currents_a.clear();
        self.currents_a.extend_from_slice(currents_a);
        self.currents_a.resize(self.field.n_coils(), 0.0);
    }

    /// A grid measurement: each coil alone at +`current_a` and −`current_a` (A), read at every
    /// point; returns `[point][coil]` = (B₊ − B₋)/(2I), T/A (the offset cancels, the two
    /// readings' noise averages).
    pub fn measure_grid(
        &mut self,
        points_m: &[Vector3<f64>],
        current_a: f64,
    ) -> Result<Vec<Vec<Vector3<f64>>>, DriverError> {
        let n = self.field.n_coils();
        let mut rows = vec![vec![Vector3::zeros(); n]; points_m.len()];
        for k in 0..n {
            for sign in [1.0, -1.0] {
                let mut i = vec![0.0; n];
                i[k] = sign * current_a;
                self.set_currents(&i);
                for (row, p) in rows.iter_mut().zip(points_m) {
                    row[k] += self.measure(*p)?.field_t * (sign / (2.0 * current_a));
                }
            }
        }
        self.set_currents(&[]);
        Ok(rows)
    }
}

impl FieldProbe for Teslameter {
    fn measure(&mut self, pos_m: Vector3<f64>) -> Result<FieldSample, DriverError> {
        if !pos_m.iter().all(|v| v.is_finite()) {
            return Err(DriverError::Failed(
                "teslameter position is not finite".into(),
            ));
        }
        let b = self.field.field(&pos_m, &self.currents_a);
        let n = Vector3::from_fn(|_, _| self.noise.sample(&mut self.rng));
        Ok(FieldSample {
            pos_m,
            field_t: self.misalignment * b + self.offset_t + n,
        })
    }
}

/// The multi-coil twin's coil bank behind [`CoilDriver`]: current amplifiers (commands in A,
/// re-validated: a command of the wrong length, unit, a NaN or one over the limit leaves every
/// coil at zero) whose coils heat by 002:(1)'s resistance and the first-order model of
/// [`magservo_actuation::multicoil::thermal`]; the supply reports each coil's voltage
/// V = I·R(T) (plus noise), from which 002:(2) recovers the temperature.
#[derive(Debug, Clone)]
pub struct TwinCoilBank {
    currents_a: Vec<f64>,
    temperature_c: Vec<f64>,
    thermal: CoilThermal,
    limit_a: f64,
    voltage_noise_v: Normal<f64>,
    rng: Xoshiro256PlusPlus,
}

impl TwinCoilBank {
    /// `n` coils at the coolant temperature, limit `limit_a` (A), supply voltage noise
    /// `voltage_noise_v` (V, standard deviation), seeded.
    pub fn new(
        n: usize,
        limit_a: f64,
        thermal: CoilThermal,
        voltage_noise_v: f64,
        seed: u64,
    ) -> Result<Self, SimError> {
        let noise = Normal::new(0.0, voltage_noise_v).map_err(|_| SimError::BadParameter {
            name: "voltage_noise_v",
            value: voltage_noise_v,
            why: "must be finite and >= 0",
        })?;
        if !(limit_a > 0.0 && limit_a.is_finite()) {
            return Err(SimError::BadParameter {
                name: "limit_a",
                value: limit_a,
                why: "must be finite and > 0",
            });
        }
        Ok(Self {
            currents_a: vec![0.0; n],
            temperature_c: vec![thermal.coolant_c; n],
            thermal,
            limit_a,
            voltage_noise_v: noise,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
        })
    }

    /// The coil currents now, A.
    pub fn currents_a(&self) -> &[f64] {
        &self.currents_a
    }

    /// The coils' true temperatures, °C.
    pub fn temperature_c(&self) -> &[f64] {
        &self.temperature_c
    }

    /// Set coil `k`'s temperature, °C (a twin knob: start a run with hot coils).
    pub fn set_temperature_c(&mut self, k: usize, t_c: f64) {
        if let Some(t) = self.temperature_c.get_mut(k) {
            *t = t_c;
        }
    }

    /// Let `dt_s` pass with the currents held: the coils heat.
    pub fn advance(&mut self, dt_s: f64) {
        for (t, &i) in self.temperature_c.iter_mut().zip(&self.currents_a) {
            *t = self.thermal.step(*t, i, dt_s);
        }
    }

    /// The supply's reading of coil `k`: (voltage V, current A).
    pub fn supply_reading(&mut self, k: usize) -> Option<(f64, f64)> {
        let i = *self.currents_a.get(k)?;
        let r = self
            .thermal
            .resistance
            .resistance_ohm(self.temperature_c[k]);
        Some((i * r + self.voltage_noise_v.sample(&mut self.rng), i))
    }
}

impl CoilDriver for TwinCoilBank {
    fn n_coils(&self) -> usize {
        self.currents_a.len()
    }

    fn unit(&self) -> ActuatorUnit {
        ActuatorUnit::Amps
    }

    fn apply(&mut self, cmd: &ActuatorCommand) -> Result<(), DriverError> {
        let n = self.currents_a.len();
        if cmd.len() != n {
            self.safe_stop();
            return Err(DriverError::CoilCount {
                expected: n,
                got: cmd.len(),
            });
        }
        if cmd.unit != ActuatorUnit::Amps {
            self.safe_stop();
            return Err(DriverError::Unit {
                expected: ActuatorUnit::Amps,
                got: cmd.unit,
            });
        }
        if let Err(e) = ActuatorCommand::new(cmd.tick, cmd.values.clone(), cmd.unit, self.limit_a) {
            self.safe_stop();
            return Err(e.into());
        }
        self.currents_a.copy_from_slice(&cmd.values);
        Ok(())
    }

    fn safe_stop(&mut self) {
        self.currents_a.iter_mut().for_each(|i| *i = 0.0);
    }
}

/// Standard gravity, m/s².
pub const G_M_PER_S2: f64 = 9.806_65;

/// One soft-magnetic sphere of the twin (002 IV).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    /// Radius, m.
    pub radius_m: f64,
    /// Density, kg/m³.
    pub density_kg_per_m3: f64,
    /// Magnetic susceptibility χ.
    pub chi: f64,
    /// Position, m (rig frame, +z up).
    pub pos_m: Vector3<f64>,
}

impl Sphere {
    /// Volume, m³.
    pub fn volume_m3(&self) -> f64 {
        4.0 / 3.0 * std::f64::consts::PI * self.radius_m.powi(3)
    }
}

/// Two (or more) spheres in the multi-coil rig's liquid, driven by the coil bank.
///
/// Dynamics 002:(3)–(10) at low Reynolds number: 002:(8) as printed, −½ρC_D A v, is the
/// quadratic-drag law written with a linear v; at the Reynolds numbers of 002 III.B (< 0.01)
/// the drag is Stokes', −6πηr v. The spheres' inertial time M/(6πηr) is ~0.2 ms against a
/// 40 ms tick, so the motion is overdamped: v = (F_em + F_g + F_b)/(6πηr) with
/// F_g + F_b = −(ρ_s − ρ_m) V g ẑ (002:(6)–(7)) and F_em = k_mag (∇B)ᵀB (002:(17)) in the
/// physical field. The spheres stay inside the glass cube (half side `container_half_m`):
/// a wall removes the velocity into it. Neglected, and said so: the spheres' fields on each
/// other, Brownian motion (~nm at these sizes), hydrodynamic interaction and wall drag.
#[derive(Debug, Clone)]
pub struct MulticoilTwin {
    /// The physical field.
    pub field: MulticoilField,
    /// The coil bank (amplifiers and heating).
    pub coils: TwinCoilBank,
    /// The spheres.
    pub spheres: Vec<Sphere>,
    /// Liquid density, kg/m³.
    pub fluid_density_kg_per_m3: f64,
    /// Liquid viscosity, Pa·s.
    pub viscosity_pa_s: f64,
    /// Half side of the glass cube about the centre, m.
    pub container_half_m: f64,
    /// Integration substeps per [`Self::step`].
    pub substeps: usize,
    /// Reuse of each sphere's field jet between substeps (see [`JetCache`]).
    pub jets: JetCache,
}

/// Each sphere's per-ampere field and gradient ([`FieldJet`]) kept between substeps while the
/// sphere stays within `radius_m` of where it was computed; the field is then linearised
/// about that point, B(p) ≈ B̃(p₀)I + ∂B̃(p₀)I·(p − p₀), the gradient held: a relative error of
/// ~radius/ℓ ≈ 5e-4 for 5 µm and the ~10 mm distance ℓ to the sources, below the fitted
/// model's. A `radius_m` of 0, or a saturating core (not linear in the current), evaluates
/// the exact field at every substep (7 field evaluations of every coil per sphere).
#[derive(Debug, Clone, Default)]
pub struct JetCache {
    /// Largest distance from the jet's point at which it is reused, m (0: never).
    pub radius_m: f64,
    entries: Vec<Option<(Vector3<f64>, FieldJet)>>,
}

impl JetCache {
    /// A cache reusing jets within `radius_m` (m).
    pub fn within(radius_m: f64) -> Self {
        Self {
            radius_m,
            entries: Vec::new(),
        }
    }
}

impl MulticoilTwin {
    /// The magnetic force on sphere `j`, N, at the present currents.
    pub fn magnetic_force_n(&self, j: usize) -> Vector3<f64> {
        let s = &self.spheres[j];
        let i = self.coils.currents_a();
        let k = magservo_actuation::multicoil::k_mag(s.radius_m, s.chi);
        magservo_actuation::multicoil::dipole_force(
            k,
            &self.field.field(&s.pos_m, i),
            &self.field.gradient(&s.pos_m, i),
        )
    }

    /// Weight less buoyancy of sphere `j`, N (a negative z).
    pub fn apparent_weight_n(&self, j: usize) -> Vector3<f64> {
        let s = &self.spheres[j];
        Vector3::new(
            0.0,
            0.0,
            -(s.density_kg_per_m3 - self.fluid_density_kg_per_m3) * s.volume_m3() * G_M_PER_S2,
        )
    }

    /// Stokes drag coefficient of sphere `j`, N·s/m.
    pub fn drag_n_s_per_m(&self, j: usize) -> f64 {
        6.0 * std::f64::consts::PI * self.viscosity_pa_s * self.spheres[j].radius_m
    }

    /// Velocity of sphere `j` now, m/s (overdamped, before the walls).
    pub fn velocity_m_per_s(&self, j: usize) -> Vector3<f64> {
        (self.magnetic_force_n(j) + self.apparent_weight_n(j)) / self.drag_n_s_per_m(j)
    }

    /// The magnetic force on sphere `j`, N, through [`Self::jets`] (exact when the cache is
    /// off or the core saturates).
    fn cached_force_n(&mut self, j: usize) -> Vector3<f64> {
        let r = self.jets.radius_m;
        if r <= 0.0 || !self.field.is_linear() {
            return self.magnetic_force_n(j);
        }
        let s = self.spheres[j];
        if self.jets.entries.len() < self.spheres.len() {
            self.jets.entries.resize(self.spheres.len(), None);
        }
        let fresh = matches!(&self.jets.entries[j], Some((p0, _)) if (s.pos_m - p0).norm() <= r);
        if !fresh {
            self.jets.entries[j] = Some((s.pos_m, self.field.jet(&s.pos_m)));
        }
        let Some((p0, jet)) = &self.jets.entries[j] else {
            return self.magnetic_force_n(j);
        };
        let i = self.coils.currents_a();
        let g = jet.gradient_t_per_m(i);
        let b = jet.field_t(i) + g * (s.pos_m - p0);
        let k = magservo_actuation::multicoil::k_mag(s.radius_m, s.chi);
        magservo_actuation::multicoil::dipole_force(k, &b, &g)
    }

    /// Advance `dt_s`: the spheres move, the coils heat.
    pub fn step(&mut self, dt_s: f64) {
        let n = self.substeps.max(1);
        let h = dt_s / n as f64;
        for _ in 0..n {
            let v: Vec<Vector3<f64>> = (0..self.spheres.len())
                .map(|j| {
                    (self.cached_force_n(j) + self.apparent_weight_n(j)) / self.drag_n_s_per_m(j)
                })
                .collect();
            for (s, v) in self.spheres.iter_mut().zip(v) {
                let lim = self.container_half_m - s.radius_m;
                let mut p = s.pos_m + v * h;
                for c in 0..3 {
                    p[c] = p[c].clamp(-lim, lim);
                }
                s.pos_m = p;
            }
        }
        self.coils.advance(dt_s);
    }
}

/// The multi-coil twin on its servo clock, shared by the source (the cameras' exposures) and
/// the driver (the coil amplifiers) of a run.
///
/// Time advances one tick per exposure's command ([`CoilDriver::apply`]): the previous
/// currents stay on for `latency_s` (exposure to new currents: image processing and
/// allocation), then the new ones until the next exposure, one tick `dt_s` after the last. So
/// a run that applies one command per exposure (the runtime's lock-step, or threaded mode
/// paced by the pipeline) sees exposure k at k·dt_s. In threaded mode on the wall clock a
/// command can miss its tick: an exposure taken before the last one's command arrived first
/// runs that tick on the old currents (the amplifiers keep them), and the late command (its
/// [`ActuatorCommand::tick`] already run) then only switches the currents.
#[derive(Debug)]
pub struct ClockedTwin {
    /// The twin.
    pub twin: MulticoilTwin,
    /// Tick, s.
    pub dt_s: f64,
    /// Exposure to new currents, s (≤ dt_s).
    pub latency_s: f64,
    /// Time now, s.
    pub time_s: f64,
    /// Exposures taken.
    pub exposures: u64,
    /// Ticks simulated (each exposure's, once its command arrived or the next exposure came).
    pub ticks_run: u64,
    /// The robots' true positions at the last exposure, m.
    pub exposed_m: Vec<Vector3<f64>>,
}

impl ClockedTwin {
    /// The clock as the camera sees it before its next exposure.
    pub fn clock(&self) -> crate::pacing::ClockState {
        crate::pacing::ClockState {
            next_tick: self.exposures,
            dt_s: self.dt_s,
            caught_up: self.ticks_run >= self.exposures,
        }
    }

    /// The hottest coil now, °C.
    pub fn hottest_coil_c(&self) -> f64 {
        self.twin
            .coils
            .temperature_c()
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// Shared handle of a [`ClockedTwin`].
#[derive(Debug, Clone)]
pub struct MulticoilHandle(std::sync::Arc<std::sync::Mutex<ClockedTwin>>);

impl MulticoilHandle {
    /// `twin` at time 0 on a clock of tick `dt_s` (s) with `latency_s` (s, 0..=dt_s).
    pub fn new(twin: MulticoilTwin, dt_s: f64, latency_s: f64) -> Result<Self, SimError> {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(SimError::BadParameter {
                name: "dt_s",
                value: dt_s,
                why: "must be finite and > 0",
            });
        }
        if !(latency_s.is_finite() && (0.0..=dt_s).contains(&latency_s)) {
            return Err(SimError::BadParameter {
                name: "latency_s",
                value: latency_s,
                why: "must be from 0 to one tick",
            });
        }
        Ok(Self(std::sync::Arc::new(std::sync::Mutex::new(
            ClockedTwin {
                twin,
                dt_s,
                latency_s,
                time_s: 0.0,
                exposures: 0,
                ticks_run: 0,
                exposed_m: Vec::new(),
            },
        ))))
    }

    /// Lock it (a poisoned lock is still usable: the twin has no invariant a panic breaks).
    pub fn lock(&self) -> std::sync::MutexGuard<'_, ClockedTwin> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Take an exposure now: (index, time s); the robots' true positions are kept in
    /// [`ClockedTwin::exposed_m`].
    pub fn expose(&self) -> (u64, f64) {
        let mut t = self.lock();
        if t.ticks_run < t.exposures {
            // The last exposure's command missed its tick: the old currents ran it.
            let dt = t.dt_s;
            t.twin.step(dt);
            t.time_s += dt;
            t.ticks_run = t.exposures;
        }
        let index = t.exposures;
        t.exposures += 1;
        t.exposed_m = t.twin.spheres.iter().map(|s| s.pos_m).collect();
        (index, t.time_s)
    }
}

impl magservo_actuation::multicoil::allocation::SupplyReadings for MulticoilHandle {
    /// The coil bank's supply: each coil's V = I·R(T) and I.
    fn readings(&mut self) -> Vec<Option<(f64, f64)>> {
        let mut t = self.lock();
        let n = t.twin.coils.n_coils();
        (0..n).map(|k| t.twin.coils.supply_reading(k)).collect()
    }
}

impl CoilDriver for MulticoilHandle {
    fn n_coils(&self) -> usize {
        self.lock().twin.coils.n_coils()
    }

    fn unit(&self) -> ActuatorUnit {
        ActuatorUnit::Amps
    }

    /// The old currents for the latency, then `cmd` (validated by the amplifiers: a bad one
    /// leaves every coil at zero and is an error) until the next exposure. A command whose tick
    /// has already run (it missed its deadline) only switches the currents.
    fn apply(&mut self, cmd: &ActuatorCommand) -> Result<(), DriverError> {
        let mut t = self.lock();
        if t.ticks_run >= t.exposures || cmd.tick < t.ticks_run {
            return t.twin.coils.apply(cmd);
        }
        let (lat, dt) = (t.latency_s, t.dt_s);
        t.twin.step(lat);
        let r = t.twin.coils.apply(cmd);
        t.twin.step(dt - lat);
        t.time_s += dt;
        t.ticks_run += 1;
        r
    }

    fn safe_stop(&mut self) {
        self.lock().twin.coils.safe_stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elliptic_integrals_match_known_values() {
        // K(0) = E(0) = π/2; K(0.5) = 1.854074677301372, E(0.5) = 1.350643881047675
        // (Abramowitz & Stegun Table 17.1, m = 0.5).
        let (k0, e0) = elliptic_ke(0.0);
        assert!((k0 - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert!((e0 - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        let (k, e) = elliptic_ke(0.5);
        assert!((k - 1.854_074_677_301_372).abs() < 1e-14, "{k}");
        assert!((e - 1.350_643_881_047_675).abs() < 1e-14, "{e}");
    }

    #[test]
    fn loop_on_axis_is_the_textbook_formula() {
        // B_z(z) = μ₀ I a² / (2 (a² + z²)^{3/2}) on the axis.
        let (a, i) = (0.01, 2.0);
        for z in [-0.03, 0.0, 0.004, 0.05] {
            let (br, bz) = loop_field(a, i, 0.0, z);
            let want = MU0_H_PER_M * i * a * a / (2.0 * (a * a + z * z).powf(1.5));
            assert_eq!(br, 0.0);
            assert!((bz - want).abs() < 1e-13 * want, "{z}: {bz} vs {want}");
        }
    }

    #[test]
    fn loop_far_field_is_a_dipole() {
        // At r = 100 a the loop is a dipole m = I π a² to ~(a/r)² = 1e-4.
        let (a, i) = (0.01, 1.0);
        let m = i * std::f64::consts::PI * a * a;
        let (rho, z) = (0.6, 0.8);
        let r = 1.0f64;
        let (br, bz) = loop_field(a, i, rho, z);
        let c = MU0_H_PER_M * m / (4.0 * std::f64::consts::PI * r.powi(3));
        let (want_r, want_z) = (c * 3.0 * z * rho, c * (3.0 * z * z - 1.0));
        assert!((br - want_r).abs() < 1e-3 * want_r.abs(), "{br} {want_r}");
        assert!((bz - want_z).abs() < 1e-3 * want_z.abs(), "{bz} {want_z}");
    }

    fn batmag() -> Vec<CoilGeometry> {
        nine_coil_arrangement()
            .iter()
            .map(|&u| CoilGeometry::batmag(u, BATMAG_TIP_DISTANCE_M))
            .collect()
    }

    #[test]
    fn solenoid_on_axis_matches_its_closed_form() {
        // A thin core alone (no winding) is a solenoid sheet of surface current J/μ₀: on its
        // axis B = (J/2)(cos θ₁ − cos θ₂), the classic finite-solenoid formula.
        let mut g = CoilGeometry::batmag(Vector3::z(), BATMAG_TIP_DISTANCE_M);
        g.turns = 0.0;
        let f = MulticoilField::new(&[g.clone()]).expect("field");
        let (r, s0, s1) = (g.core_radius_m, g.tip_distance_m, g.tip_distance_m + 0.1);
        // The last point 10 mm from the tip (the cube-corner test checks nearer).
        for z in [0.0, 0.01, -0.015, s0 - 0.01] {
            let d0 = s0 - z;
            let d1 = s1 - z;
            let want = 0.5
                * g.core_polarisation_t_per_a
                * (d1 / (d1 * d1 + r * r).sqrt() - d0 / (d0 * d0 + r * r).sqrt());
            let got = f.unit_field(0, &Vector3::new(0.0, 0.0, z));
            assert!(
                (got.z - want).abs() < 1e-9 * want.abs(),
                "{z}: {} {want}",
                got.z
            );
            assert!(got.x.abs() + got.y.abs() < 1e-15);
        }
    }

    #[test]
    fn default_quadrature_is_converged_at_the_cube_corner() {
        let coils = batmag();
        let fine = Quadrature {
            radial: 16,
            winding_panels: 12,
            core_panels: 24,
        };
        let f = MulticoilField::new(&coils).expect("field");
        let g = MulticoilField::with_quadrature(&coils, fine).expect("field");
        let h = 17.5e-3;
        for (k, coil) in coils.iter().enumerate() {
            // The corner nearest coil k.
            let u = coil.axis;
            let p = Vector3::new(h * u.x.signum(), h * u.y.signum(), h * u.z.signum());
            let (a, b) = (f.unit_field(k, &p), g.unit_field(k, &p));
            assert!((a - b).norm() < 1e-7 * b.norm(), "coil {k}: {a} {b}");
        }
    }

    #[test]
    fn field_is_divergence_and_curl_free_and_tens_of_mt() {
        let f = MulticoilField::new(&batmag()).expect("field");
        let currents = [1.0, -0.5, 2.0, 0.3, -1.2, 0.8, 1.5, -2.0, 0.1];
        for p in [
            Vector3::zeros(),
            Vector3::new(0.01, -0.012, 0.015),
            Vector3::new(-0.017, 0.017, -0.017),
        ] {
            let g = f.gradient(&p, &currents);
            let scale = g.norm();
            assert!(g.trace().abs() < 1e-6 * scale, "div {}", g.trace());
            assert!((g - g.transpose()).norm() < 1e-6 * scale, "curl");
        }
        // One coil at 2.5 A: tens of mT at the centre (002 II: 160 mT with all coils close).
        let b = f.unit_field(0, &Vector3::zeros()).norm() * 2.5;
        assert!(b > 10e-3 && b < 100e-3, "{b} T");
    }

    #[test]
    fn saturation_bends_the_core_but_not_the_winding() {
        let mut g = CoilGeometry::batmag(Vector3::z(), BATMAG_TIP_DISTANCE_M);
        let lin = MulticoilField::new(&[g.clone()]).expect("field");
        g.core_saturation_t = Some(1.0);
        let sat = MulticoilField::new(&[g]).expect("field");
        let p = Vector3::zeros();
        let small = sat.field(&p, &[0.01]).z / lin.field(&p, &[0.01]).z;
        let big = sat.field(&p, &[2.5]).z / lin.field(&p, &[2.5]).z;
        assert!((small - 1.0).abs() < 1e-4, "{small}");
        assert!(big < 0.6, "{big}");
    }

    #[test]
    fn coil_bank_heats_like_the_model_and_refuses_bad_commands() {
        let th = CoilThermal::batmag_cooled();
        let mut bank = TwinCoilBank::new(9, 2.5, th, 0.0, 1).expect("bank");
        let mut i = vec![0.0; 9];
        i[2] = 2.5;
        bank.apply(&ActuatorCommand::new(0, i.clone(), ActuatorUnit::Amps, 2.5).expect("cmd"))
            .expect("applied");
        for _ in 0..(4 * 3600) {
            bank.advance(1.0);
        }
        // Four hours at 2.5 A: at the steady state of 002 II (82 °C), the others cold.
        let t = bank.temperature_c()[2];
        assert!((t - th.steady_c(2.5).expect("steady")).abs() < 0.01, "{t}");
        assert_eq!(bank.temperature_c()[0], th.coolant_c);
        // 002:(2) recovers it from the supply's reading.
        let (v, cur) = bank.supply_reading(2).expect("reading");
        let est = th.resistance.temperature_c(v, cur).expect("t");
        assert!((est - t).abs() < 1e-9);
        // Bad commands zero every coil.
        let bad = ActuatorCommand {
            tick: 1,
            values: vec![f64::NAN; 9],
            unit: ActuatorUnit::Amps,
        };
        assert!(bank.apply(&bad).is_err());
        assert!(bank.currents_a().iter().all(|&c| c == 0.0));
        bank.apply(&ActuatorCommand::new(2, i.clone(), ActuatorUnit::Amps, 2.5).expect("cmd"))
            .expect("applied");
        let over = ActuatorCommand {
            tick: 3,
            values: vec![3.0; 9],
            unit: ActuatorUnit::Amps,
        };
        assert!(bank.apply(&over).is_err());
        assert!(bank.currents_a().iter().all(|&c| c == 0.0));
        let volts = ActuatorCommand {
            tick: 4,
            values: vec![0.0; 9],
            unit: ActuatorUnit::HallVolts,
        };
        assert!(bank.apply(&volts).is_err());
        assert!(bank
            .apply(&ActuatorCommand::zero(5, 6, ActuatorUnit::Amps))
            .is_err());
    }

    fn twin_with(spheres: Vec<Sphere>) -> MulticoilTwin {
        MulticoilTwin {
            field: MulticoilField::new(&batmag()).expect("field"),
            coils: TwinCoilBank::new(9, 2.5, CoilThermal::batmag_cooled(), 0.0, 1).expect("bank"),
            spheres,
            fluid_density_kg_per_m3: 970.0,
            viscosity_pa_s: 0.97,
            container_half_m: 11e-3,
            substeps: 4,
            jets: JetCache::default(),
        }
    }

    #[test]
    fn unpowered_sphere_sinks_at_stokes_velocity_and_rests_on_the_floor() {
        let s = Sphere {
            radius_m: 350e-6,
            density_kg_per_m3: 7870.0,
            chi: 1000.0,
            pos_m: Vector3::new(1e-3, 0.0, 5e-3),
        };
        let mut t = twin_with(vec![s]);
        // v = 2 (ρ_s − ρ_m) g r² / (9 η), about 1.9 mm/s; Re = ρ v 2r / η ≈ 1.3e-3 < 0.01.
        let want = 2.0 * (7870.0 - 970.0) * G_M_PER_S2 * 350e-6f64.powi(2) / (9.0 * 0.97);
        let v = t.velocity_m_per_s(0);
        assert!((v.z + want).abs() < 1e-12 * want && v.x == 0.0, "{v}");
        let re = 970.0 * want * 700e-6 / 0.97;
        assert!(re < 0.01, "Re {re}");
        for _ in 0..250 {
            t.step(0.04);
        }
        // 10 s: it fell 16 mm, so it rests on the floor of the 22 mm cube.
        assert!((t.spheres[0].pos_m.z - (-11e-3 + 350e-6)).abs() < 1e-12);
        assert_eq!(t.spheres[0].pos_m.x, 1e-3);
    }

    #[test]
    fn magnetic_force_is_the_dipole_force_in_the_physical_field() {
        let s = Sphere {
            radius_m: 250e-6,
            density_kg_per_m3: 7870.0,
            chi: 1000.0,
            pos_m: Vector3::new(-2e-3, 3e-3, 1e-3),
        };
        let mut t = twin_with(vec![s]);
        let mut i = vec![0.0; 9];
        i[0] = 2.0;
        i[4] = -1.0;
        t.coils
            .apply(&ActuatorCommand::new(0, i.clone(), ActuatorUnit::Amps, 2.5).expect("cmd"))
            .expect("applied");
        // (k/2)∇|B|² by finite differences of the physical field.
        let k = magservo_actuation::multicoil::k_mag(250e-6, 1000.0);
        let f = t.magnetic_force_n(0);
        let h = 1e-6;
        for a in 0..3 {
            let mut d = Vector3::zeros();
            d[a] = h;
            let b2 = |p: Vector3<f64>| t.field.field(&p, &i).norm_squared();
            let fd = 0.5 * k * (b2(s.pos_m + d) - b2(s.pos_m - d)) / (2.0 * h);
            assert!((f[a] - fd).abs() < 1e-5 * f.norm(), "{a}: {} {fd}", f[a]);
        }
    }

    #[test]
    fn one_tick_runs_per_exposure_and_a_late_command_only_switches_the_currents() {
        let s = Sphere {
            radius_m: 350e-6,
            density_kg_per_m3: 7870.0,
            chi: 1000.0,
            pos_m: Vector3::new(0.0, 0.0, 1e-3),
        };
        let mut h = MulticoilHandle::new(twin_with(vec![s]), 0.04, 0.02).expect("clock");
        let amps = |tick: u64, i: f64| {
            ActuatorCommand::new(tick, vec![i; 9], ActuatorUnit::Amps, 2.5).expect("command")
        };
        assert!(h.lock().clock().caught_up);
        // Lock-step: exposure, its command, one tick.
        assert_eq!(h.expose(), (0, 0.0));
        assert!(!h.lock().clock().caught_up);
        h.apply(&amps(0, 0.5)).expect("applied");
        assert!(h.lock().clock().caught_up);
        assert_eq!(h.lock().time_s, 0.04);
        // Exposure 1's command misses its tick: exposure 2 first runs tick 1 on 0.5 A.
        assert_eq!(h.expose(), (1, 0.04));
        let z1 = h.lock().twin.spheres[0].pos_m.z;
        assert_eq!(h.expose(), (2, 0.08));
        assert!(
            h.lock().twin.spheres[0].pos_m.z < z1,
            "the robot sank in tick 1"
        );
        assert_eq!(h.lock().twin.coils.currents_a()[0], 0.5);
        // Exposure 1's late command only switches the currents; exposure 2's runs tick 2.
        h.apply(&amps(1, 1.0))
            .expect("a late command is still applied");
        assert_eq!(h.lock().time_s, 0.08, "tick 1 has run");
        assert_eq!(h.lock().twin.coils.currents_a()[0], 1.0);
        h.apply(&amps(2, 1.5)).expect("applied");
        assert_eq!(h.lock().time_s, 0.12);
        assert_eq!(h.lock().twin.coils.currents_a()[0], 1.5);
        assert_eq!(h.lock().ticks_run, 3);
        assert!(h.lock().clock().caught_up);
    }

    #[test]
    fn teslameter_reads_truth_plus_errors() {
        let field = MulticoilField::new(&batmag()).expect("field");
        let truth = field.unit_field(2, &Vector3::zeros());
        let e = TeslameterErrors {
            noise_t: 0.0,
            ..Default::default()
        };
        let mut t = Teslameter::new(field, e, 1).expect("meter");
        t.set_currents(&[0.0, 0.0, 1.0]);
        let s = t.measure(Vector3::zeros()).expect("reading");
        let want = Rotation3::new(e.misalignment_rad) * truth + e.offset_t;
        assert!((s.field_t - want).norm() < 1e-15);
        assert!(t.measure(Vector3::new(f64::NAN, 0.0, 0.0)).is_err());
    }
}
