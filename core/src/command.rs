//! What goes to the coils: one value per coil with its unit, and the per-body force requests an
//! allocator turns into it.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::CoreError;

/// Identifies a controlled body of a rig: 0 is the hexapole's probe bead; the multi-coil rig
/// numbers its robots 0 and 1 (002's robot 1 and robot 2).
pub type BodyId = usize;

/// The unit of an [`ActuatorCommand`]'s values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActuatorUnit {
    /// Coil currents, A (current drive: 001:(1), 002's coils).
    Amps,
    /// Desired Hall-sensor voltages, V, for the flux controller (flux drive, 000:(5)-(6)).
    HallVolts,
}

impl ActuatorUnit {
    /// The unit's symbol (A or V).
    pub fn symbol(self) -> &'static str {
        match self {
            ActuatorUnit::Amps => "A",
            ActuatorUnit::HallVolts => "V",
        }
    }

    /// What one value is (for messages and column names): "current" or "Hall voltage".
    pub fn quantity(self) -> &'static str {
        match self {
            ActuatorUnit::Amps => "current",
            ActuatorUnit::HallVolts => "Hall voltage",
        }
    }
}

impl std::fmt::Display for ActuatorUnit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.symbol())
    }
}

/// One value per coil of a rig, in `unit`, already checked against the rig's limit.
#[derive(Debug, Clone, PartialEq)]
pub struct ActuatorCommand {
    /// Tick the command was computed for.
    pub tick: u64,
    /// One value per coil, in `unit`.
    pub values: Vec<f64>,
    /// What the values are.
    pub unit: ActuatorUnit,
}

impl ActuatorCommand {
    /// A command whose every value is finite and within `±limit` (in `unit`).
    pub fn new(
        tick: u64,
        values: Vec<f64>,
        unit: ActuatorUnit,
        limit: f64,
    ) -> Result<Self, CoreError> {
        for (coil, &value) in values.iter().enumerate() {
            if !value.is_finite() {
                return Err(CoreError::NonFinite {
                    tick,
                    coil,
                    value,
                    unit,
                });
            }
            if value.abs() > limit {
                return Err(CoreError::OverLimit {
                    tick,
                    coil,
                    value,
                    limit,
                    unit,
                });
            }
        }
        Ok(Self { tick, values, unit })
    }

    /// Every coil at zero: the safe state (amplifiers at 0 A, or 0 V desired Hall voltage).
    pub fn zero(tick: u64, n_coils: usize, unit: ActuatorUnit) -> Self {
        Self {
            tick,
            values: vec![0.0; n_coils],
            unit,
        }
    }

    /// Number of coils.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// True for a command of no coils.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// True when every value is exactly zero.
    pub fn is_zero(&self) -> bool {
        self.values.iter().all(|&c| c == 0.0)
    }
}

/// A desired force on one body at its measured position (frame M: z along the optical axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceRequest {
    /// Which body.
    pub body: BodyId,
    /// Desired force, N (frame M).
    pub force_m: Vector3<f64>,
    /// The body's position, m (frame M).
    pub pos_m: Vector3<f64>,
}
