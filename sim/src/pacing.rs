//! The twins' camera clocks: how a twin's source paces its frames in threaded mode, shared by
//! the hexapole's camera ([`crate::hexapole::TwinCamera`]) and the multi-coil rig's exposures
//! ([`crate::multicoil::MulticoilHandle`]'s sources).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How the twin's camera clock runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// A frame whenever asked (lock-step: the runtime asks once per tick).
    Free,
    /// Threaded mode paced by the pipeline: before advancing to the next tick the camera waits
    /// (up to the timeout) until the coils received a command for the current tick, as if the
    /// pipeline always met its deadline. Without this a loaded machine would drop frames and
    /// lengthen the loop delay, which the simulated physics would faithfully turn into
    /// instability.
    Pipeline(Duration),
    /// The rig's own clock: frame k is delivered at the start plus k ticks of wall time (or as
    /// soon as it is rendered, when the camera is behind); a tick whose command has not
    /// reached the coils when the next frame is delivered missed its deadline (the coils keep
    /// the previous command, as a rig's amplifiers do).
    WallClock,
}

/// What the wall-clock camera measured ([`Pacing::WallClock`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct PacingReport {
    /// Frames delivered.
    pub frames: u64,
    /// Ticks whose command was not at the coils when the next frame was delivered.
    pub missed_deadlines: u64,
    /// Frames delivered later than their tick's start by a whole tick or more (the camera,
    /// rendering, could not keep the rate).
    pub late_frames: u64,
    /// The latest a frame was delivered after its tick's start, s.
    pub max_lateness_s: f64,
}

impl PacingReport {
    /// The report's sentence for a run at `rate_hz`.
    pub fn summary(&self, rate_hz: f64) -> String {
        format!(
            "realtime at {rate_hz} Hz: {} frames, {} ticks missed their deadline (command not at \
             the coils when the next frame came), {} frames a tick or more late (latest {:.2} ms \
             after its tick)",
            self.frames,
            self.missed_deadlines,
            self.late_frames,
            self.max_lateness_s * 1e3
        )
    }
}

/// Where a twin's clock stands when its camera is about to deliver a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockState {
    /// Tick of the frame about to be delivered (0 for the first).
    pub next_tick: u64,
    /// The twin's tick, s.
    pub dt_s: f64,
    /// The coils hold a command for every frame delivered so far (true before the first).
    pub caught_up: bool,
}

/// A camera's clock: its [`Pacing`] and, on the wall clock, its counts.
#[derive(Debug, Clone)]
pub struct Pacer {
    /// The clock.
    pub pacing: Pacing,
    start: Option<Instant>,
    report: Arc<Mutex<PacingReport>>,
}

impl Default for Pacer {
    fn default() -> Self {
        Self::new(Pacing::Free)
    }
}

impl Pacer {
    /// A clock of `pacing`, nothing counted yet.
    pub fn new(pacing: Pacing) -> Self {
        Self {
            pacing,
            start: None,
            report: Default::default(),
        }
    }

    /// A handle on the wall-clock counts (they keep counting while the camera runs).
    pub fn report(&self) -> Arc<Mutex<PacingReport>> {
        self.report.clone()
    }

    /// Wait until the next frame is due. `clock` reads the twin's state (it takes the twin's
    /// lock, so the wait polls it rather than holding it).
    pub fn wait(&mut self, clock: impl Fn() -> ClockState) {
        match self.pacing {
            Pacing::Free => {}
            Pacing::Pipeline(timeout) => {
                let start = Instant::now();
                while !clock().caught_up && start.elapsed() <= timeout {
                    std::thread::sleep(Duration::from_micros(20));
                }
            }
            Pacing::WallClock => {
                let ClockState {
                    next_tick, dt_s, ..
                } = clock();
                let start = *self.start.get_or_insert_with(Instant::now);
                let due = Duration::from_secs_f64(next_tick as f64 * dt_s);
                let now = start.elapsed();
                if now < due {
                    std::thread::sleep(due - now);
                }
                let late = start.elapsed().saturating_sub(due).as_secs_f64();
                // Now, as this frame is delivered: is the last tick's command at the coils?
                let met = clock().caught_up;
                let mut r = self.report.lock().unwrap_or_else(|e| e.into_inner());
                r.frames += 1;
                r.missed_deadlines += u64::from(!met);
                r.late_frames += u64::from(late >= dt_s);
                r.max_lateness_s = r.max_lateness_s.max(late);
            }
        }
    }
}
