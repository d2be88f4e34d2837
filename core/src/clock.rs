//! Injected time: stages never read a clock, the runtime hands them time stamps.

use std::cell::Cell;

/// A source of time stamps in seconds.
pub trait Clock {
    /// Seconds since the clock's epoch.
    fn now_s(&self) -> f64;
}

/// A clock that only moves when told to: drives the twin, replay and tests so that a seeded run
/// repeats bit for bit.
#[derive(Debug, Default, Clone)]
pub struct ManualClock {
    now_s: Cell<f64>,
}

impl ManualClock {
    /// A clock at `start_s` seconds.
    pub fn new(start_s: f64) -> Self {
        Self {
            now_s: Cell::new(start_s),
        }
    }
    /// Move the clock forward by `dt_s` seconds.
    pub fn advance(&self, dt_s: f64) {
        self.now_s.set(self.now_s.get() + dt_s);
    }
    /// Set the clock to `t_s` seconds.
    pub fn set(&self, t_s: f64) {
        self.now_s.set(t_s);
    }
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        self.now_s.get()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(1.0);
        assert_eq!(c.now_s(), 1.0);
        c.advance(0.5);
        assert_eq!(c.now_s(), 1.5);
        c.set(0.0);
        assert_eq!(c.now_s(), 0.0);
    }
}
