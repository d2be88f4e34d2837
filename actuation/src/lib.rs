//! # magservo-actuation
//!
//! Magnetic models of the hexapole actuator and their inverses: the monopole pole-tip field
//! model behind 000:(2) ([`pole_model`]), the current-based quadratic force model 001:(1)
//! ([`CurrentForceModel`]), current allocation behind the [`Allocator`] trait (the
//! constant-constraint inverse 001:(2)–(5) in [`ConstantConstraintAllocator`]), the
//! rig-generic [`ForceAllocator`] (any number of bodies and coils; the hexapole's methods
//! through [`HexapoleAllocation`]), and the coil safety stage [`CoilGuard`] that enforces
//! per-coil limits and the safe stop.
//!
//! # Conventions
//!
//! * All models work in the **actuation frame A** (`_a`): poles 1/2 on ±x_a, 3/4 on ±y_a,
//!   5/6 on ±z_a, tips at distance ℓ from the workspace centre (001 II.A, 000 II.A).
//!   Callers rotate from the measurement frame with
//!   [`magservo_core::frames::MeasurementFromActuation`].
//! * Normalised quantities carry a `hat` in their name: `p_hat = p / ℓ`,
//!   `i_hat = I / I_max`, `f_hat = F / (g_I I_max²)` as in 001:(1).
//! * Currents in A, forces in N, positions in m, fluxes in Wb.
//!
//! ```
//! use magservo_actuation::{CurrentForceModel, ConstantConstraintAllocator, Allocator};
//! use nalgebra::Vector3;
//! let model = CurrentForceModel::hexapole_default();
//! let alloc = ConstantConstraintAllocator::new(model.clone(), Vector3::new(0.1, 0.1, -0.1)).unwrap();
//! let f = Vector3::new(1e-12, 0.0, 0.0); // 1 pN along x_a
//! let i = alloc.allocate(&f, &Vector3::zeros()).unwrap();
//! let got = model.force_a(&Vector3::zeros(), &i);
//! assert!((got - f).norm() < 1e-18);
//! ```

pub mod allocation;
pub mod branch_seeds;
pub mod current_model;
pub mod evaluation;
pub mod exact;
pub mod flux_control;
pub mod force_allocator;
pub mod force_model;
pub mod guard;
pub mod inverse_table;
pub mod multicoil;
pub mod pole_model;
pub mod table_codec;

pub use allocation::{
    optimal_allocator, set_table_store, table_for, AllocationMethod, Allocator,
    ConstantConstraintAllocator, ExactAllocator, TableAllocator, TableConfig, TableStore,
};
pub use current_model::CurrentForceModel;
pub use force_allocator::{
    check_output, check_request, valid_region_radius_m, ForceAllocator, HexapoleAllocation,
    StaticCurrentLimit,
};
pub use force_model::{saturate_keeping_direction, FluxForceModel, QuadraticForceModel};
pub use guard::{CoilGuard, Fault};

/// Number of poles (and coils) of the hexapole actuator.
pub const N_POLES: usize = 6;

/// Currents of the six hexapole coils, A.
pub type Currents = nalgebra::SVector<f64, N_POLES>;

/// Errors of the actuation models.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum ActuationError {
    /// The constant constraints make 001:(3)'s matrix J singular (e.g. c_x = c_y = c_z).
    #[error("constraints c = {c:?} make J = 3 diag(c) - (Σc) I singular (001:(3))")]
    SingularConstraints { c: [f64; 3] },
    /// A force or position is NaN or infinite.
    #[error("non-finite {what}: {value:?}")]
    NonFinite { what: &'static str, value: [f64; 3] },
    /// A numerical solver did not converge.
    #[error("{what} did not converge for direction {direction:?}")]
    Unsolved {
        what: &'static str,
        direction: [f64; 3],
    },
    /// The allocator serves fewer bodies than were requested (or other body ids).
    #[error("force requests for bodies {bodies:?}: this allocator serves {supported} body (id 0)")]
    BodyCount {
        bodies: Vec<usize>,
        supported: usize,
    },
    /// A parameter is out of its physical range.
    #[error("parameter {name} = {value} is invalid: {why}")]
    BadParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    /// A coil reached its stop temperature (002 II.B): every coil must stop.
    #[error(
        "thermal stop: coil {coil} at {temperature_c:.1} °C, at or above {stop_c} °C (002 II.B)"
    )]
    ThermalStop {
        /// The coil, from 1.
        coil: usize,
        /// Its temperature, °C.
        temperature_c: f64,
        /// The stop temperature, °C.
        stop_c: f64,
    },
    /// A position is outside the force model's valid region.
    #[error("position {pos_m:?} m is outside the force model's valid region: {region}")]
    OutsideRegion { pos_m: [f64; 3], region: String },
    /// An allocation produced NaN or infinite values (e.g. an overflowing request).
    #[error("the allocation came out non-finite: {0:?}")]
    NonFiniteOutput(Vec<f64>),
    /// A field model or its file is inconsistent (sizes, kind, non-finite values).
    #[error("field model: {0}")]
    FieldModel(String),
}
