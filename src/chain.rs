//! The control chain of any rig, composed once: reference and controller ([`ForceControl`]:
//! estimate → per-body force requests; the hexapole's holds a `servo::reference::BodyReference`
//! per body, the multi-coil rig's a waypoint filter per robot) → allocator ([`ForceAllocator`]: requests → one value
//! per coil in the rig's unit) → guard ([`CoilGuard`]: per-coil limits, latched safe stop). The
//! runtime drives it through [`Controller`]; the hexapole's chain is
//! `ControlChain<HexapoleController, HexapoleAllocation>` (`pipeline.rs`), and a 9-coil,
//! two-body rig slots in with its own controller and allocator (`tests/suite/runtime_generic.rs`).

use magservo_actuation::guard::GuardOutput;
use magservo_actuation::{ActuationError, CoilGuard, Fault, ForceAllocator};
use magservo_core::{ActuatorCommand, Capture, ForceRequest};

use crate::runtime::{Controller, TickOutcome};

/// Reference plus control law: what force each body needs this tick.
pub trait ForceControl<Est> {
    /// What the controller reports per tick besides the requests (set-points, the desired
    /// forces, an estimator's state); recorded with the tick.
    type Output;
    /// One step for `tick` on the estimator's result. The output exists even when the estimate
    /// failed (the reference still advances); the requests are the fault then, or the
    /// controller's own failure ([`Fault::Controller`]).
    fn step(
        &mut self,
        tick: u64,
        estimate: Result<&Est, Fault>,
    ) -> (Self::Output, Result<Vec<ForceRequest>, Fault>);
}

/// controller → allocator → guard.
#[derive(Debug)]
pub struct ControlChain<C, A> {
    /// Reference and control law.
    pub controller: C,
    /// Force requests → coil values.
    pub allocator: A,
    /// Limits and safe stop, sized by the allocator's coils and unit.
    pub guard: CoilGuard,
}

impl<C, A: ForceAllocator> ControlChain<C, A> {
    /// A chain whose guard has the allocator's coil count and unit and the per-coil `limit`
    /// (in that unit).
    pub fn new(controller: C, allocator: A, limit: f64) -> Self {
        let guard = CoilGuard::new(limit, allocator.n_coils(), allocator.unit());
        Self {
            controller,
            allocator,
            guard,
        }
    }
}

/// Everything that happened in one tick, for recording and statistics.
#[derive(Debug, Clone)]
pub struct TickRecord<E, O> {
    /// Tick.
    pub tick: u64,
    /// Time stamp of the tick's input, s.
    pub timestamp_s: f64,
    /// The estimator's output, if it succeeded.
    pub track: Option<E>,
    /// The controller's output.
    pub control: O,
    /// The guarded command and its scale.
    pub guard: GuardOutput,
    /// The fault that stopped the coils, if any.
    pub fault: Option<String>,
}

impl<E, O> TickRecord<E, O> {
    /// The coil command of this tick.
    pub fn command(&self) -> &ActuatorCommand {
        &self.guard.command
    }
}

impl<E, O> TickOutcome for TickRecord<E, O> {
    fn command(&self) -> &ActuatorCommand {
        &self.guard.command
    }
    fn fault(&self) -> Option<&str> {
        self.fault.as_deref()
    }
}

impl<In, Est, C, A> Controller<In, Est> for ControlChain<C, A>
where
    In: Capture,
    C: ForceControl<Est>,
    A: ForceAllocator,
{
    type Record = TickRecord<Est, C::Output>;

    fn control(&mut self, input: &In, estimate: Result<Est, Fault>) -> Self::Record {
        let tick = input.index();
        let (control, requests) = self
            .controller
            .step(tick, estimate.as_ref().map_err(Clone::clone));
        let values = requests.and_then(|r| {
            self.allocator.allocate(&r).map_err(|e| match e {
                ActuationError::OutsideRegion { .. } => Fault::Workspace {
                    tick,
                    reason: e.to_string(),
                },
                _ => Fault::Allocation {
                    tick,
                    reason: e.to_string(),
                },
            })
        });
        let guard = self
            .guard
            .command(tick, values.as_deref().map_err(Clone::clone));
        TickRecord {
            tick,
            timestamp_s: input.timestamp_s(),
            track: estimate.ok(),
            control,
            guard,
            fault: self.guard.fault().map(|f| f.to_string()),
        }
    }

    fn trip(&mut self, fault: Fault) {
        self.guard.trip(fault);
    }

    fn fault(&self) -> Option<&Fault> {
        self.guard.fault()
    }
}
