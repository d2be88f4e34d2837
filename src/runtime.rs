//! The pipeline runtime, written once for every rig: lock-step (twin and replay: deterministic,
//! as fast as the CPU allows) and threaded live mode (one named thread per stage, bounded
//! channels) run `source → estimator → control chain → driver`, where the control chain is
//! reference → controller → allocator → guard (see [`Controller`]). The runtime knows no rig:
//! it sees a tick's input through [`Capture`], the estimator and the chain through the traits
//! below and the coils through [`CoilDriver`]. The hexapole's stages are in `pipeline.rs`; a
//! test builds a 9-coil, two-body stereo rig and runs it through these same functions
//! (`tests/suite/runtime_generic.rs`).
//!
//! **Overflow policy per edge (threaded mode).**
//! * `frames` (camera → tracker), `positions` (tracker → control) and `commands`
//!   (control → coils): **latest value**, capacity 1. A stale frame or command is worse than
//!   none: when the consumer is busy, the older message is dropped and counted.
//! * `records` (control → recorder/statistics): **block**, capacity 256. Recording never drops;
//!   if the recorder falls behind, the control thread waits (and its latency shows it).
//!
//! **Safe stop.** The source failing, any channel closing, a stage fault, or the coil thread's
//! watchdog (no command for `watchdog`) puts the coils at zero at once. A fault, a failed
//! driver or a failed recorder also raises the run's stop flag, so that the camera and tracker
//! threads end at their next tick instead of running to the requested end.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use magservo_actuation::Fault;
use magservo_core::{ActuatorCommand, Capture, CoilDriver, Frame, FrameSource, SourceError};

/// Where a tick's input comes from: a camera, a set of cameras, a recording or a twin.
pub trait Acquire {
    /// One tick's input (a [`Frame`], a `FrameSet`, ...).
    type Item: Capture;
    /// The next input, `Ok(None)` at the end of a finite sequence.
    fn acquire(&mut self) -> Result<Option<Self::Item>, SourceError>;
}

impl<F: FrameSource + ?Sized> Acquire for F {
    type Item = Frame;
    fn acquire(&mut self) -> Result<Option<Frame>, SourceError> {
        self.next_frame()
    }
}

/// The estimator stage: a tick's input → what the control chain needs (the bodies' positions).
/// The hexapole's dual-bead tracker is one; the twin's ideal measurement is another, swapped in
/// its place.
pub trait Estimator<In> {
    /// What it estimates.
    type Estimate;
    /// Estimate from one input; a failure is lost tracking (the guard stops the coils).
    fn estimate(&mut self, input: &In) -> Result<Self::Estimate, Fault>;
}

impl<In, T: Estimator<In> + ?Sized> Estimator<In> for Box<T> {
    type Estimate = T::Estimate;
    fn estimate(&mut self, input: &In) -> Result<T::Estimate, Fault> {
        (**self).estimate(input)
    }
}

/// The control chain: estimate → reference → controller → allocator → guard, one record per
/// tick. Its command has passed the guard (limits, latched faults).
pub trait Controller<In, Est> {
    /// Everything the tick produced, for recording and statistics.
    type Record: TickOutcome;
    /// One control step on the estimator's result for `input`.
    fn control(&mut self, input: &In, estimate: Result<Est, Fault>) -> Self::Record;
    /// Latch a fault from outside the chain (the source or the driver failed): every later
    /// command is zero.
    fn trip(&mut self, fault: Fault);
    /// The latched fault, if any.
    fn fault(&self) -> Option<&Fault>;
}

/// What the runtime reads of a tick's record.
pub trait TickOutcome {
    /// The guarded command for the coils.
    fn command(&self) -> &ActuatorCommand;
    /// The fault that stopped the coils this tick or earlier, if any.
    fn fault(&self) -> Option<&str>;
}

/// What sees every tick's input and record (recording, statistics); an error stops the run.
pub type Sink<'a, In, Rec> = dyn FnMut(&In, &Rec) -> Result<()> + 'a;

/// What one edge does when its consumer is busy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overflow {
    /// Wait for room (never drop).
    Block,
    /// Drop the oldest queued message and keep the newest.
    LatestValue,
}

/// A named bounded channel with an overflow policy and a drop counter.
#[derive(Debug)]
pub struct Edge<T> {
    name: &'static str,
    tx: Sender<T>,
    /// LatestValue only: the end that drops the oldest message. (A blocking edge holds none,
    /// so that its send sees the consumer go.)
    drain: Option<Receiver<T>>,
    drops: Arc<AtomicU64>,
}

/// The edge is closed: the consumer is gone.
#[derive(Debug)]
pub struct Closed;

impl<T> Edge<T> {
    /// A new edge and its receiving end.
    pub fn new(name: &'static str, capacity: usize, policy: Overflow) -> (Self, Receiver<T>) {
        let (tx, rx) = bounded(capacity);
        let drain = (policy == Overflow::LatestValue).then(|| rx.clone());
        (
            Self {
                name,
                tx,
                drain,
                drops: Arc::new(AtomicU64::new(0)),
            },
            rx,
        )
    }

    /// Send by this edge's policy.
    pub fn send(&self, mut v: T) -> Result<(), Closed> {
        let Some(drain) = &self.drain else {
            return self.tx.send(v).map_err(|_| Closed);
        };
        loop {
            match self.tx.try_send(v) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Disconnected(_)) => return Err(Closed),
                Err(TrySendError::Full(back)) => {
                    v = back;
                    if drain.try_recv().is_ok() {
                        self.drops.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        }
    }

    /// A handle on the drop counter.
    pub fn drop_counter(&self) -> (&'static str, Arc<AtomicU64>) {
        (self.name, self.drops.clone())
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Ending {
    /// The requested number of ticks ran.
    Completed,
    /// The source ran out of frames.
    EndOfStream,
    /// A fault stopped the coils (lost tracking, failed source, ...).
    Fault(String),
}

/// Latency statistics of one stage, µs.
#[derive(Debug, Clone, Default)]
pub struct LatencyStats {
    samples_us: Vec<f64>,
}

impl LatencyStats {
    fn push(&mut self, d: Duration) {
        self.samples_us.push(d.as_secs_f64() * 1e6);
    }
    /// (count, mean, p50, p99, max) in µs.
    pub fn summary(&self) -> (usize, f64, f64, f64, f64) {
        let mut s = self.samples_us.clone();
        if s.is_empty() {
            return (0, 0.0, 0.0, 0.0, 0.0);
        }
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let q = |p: f64| s[((n as f64 - 1.0) * p).round() as usize];
        (
            n,
            s.iter().sum::<f64>() / n as f64,
            q(0.5),
            q(0.99),
            s[n - 1],
        )
    }
}

/// Per-stage latency and per-edge drops of a threaded run.
#[derive(Debug, Default)]
pub struct LiveReport {
    /// (stage name, latency).
    pub stages: Vec<(&'static str, LatencyStats)>,
    /// (edge name, messages dropped).
    pub drops: Vec<(&'static str, u64)>,
}

impl LiveReport {
    /// A printable table.
    pub fn table(&self) -> String {
        let mut s = String::from("stage      count    mean_us     p50_us     p99_us     max_us\n");
        for (name, st) in &self.stages {
            let (n, mean, p50, p99, max) = st.summary();
            s += &format!("{name:<8} {n:>7} {mean:>10.1} {p50:>10.1} {p99:>10.1} {max:>10.1}\n");
        }
        for (name, d) in &self.drops {
            s += &format!("edge {name:<10} dropped {d}\n");
        }
        s
    }
}

/// Run lock-step for at most `ticks` ticks. `sink` sees every input and tick record
/// (recording, statistics); an error from it stops the run safely.
pub fn run_lockstep<S, E, C>(
    source: &mut S,
    driver: &mut dyn CoilDriver,
    estimator: &mut E,
    control: &mut C,
    ticks: u64,
    sink: &mut Sink<'_, S::Item, C::Record>,
) -> Result<Ending>
where
    S: Acquire + ?Sized,
    E: Estimator<S::Item> + ?Sized,
    C: Controller<S::Item, E::Estimate> + ?Sized,
{
    let mut ending = Ending::Completed;
    // The tick a failing source was asked for: one past the last frame it delivered.
    let mut next_tick = 0;
    for _ in 0..ticks {
        let input = match source.acquire() {
            Ok(Some(f)) => f,
            Ok(None) => {
                ending = Ending::EndOfStream;
                break;
            }
            Err(e) => {
                driver.safe_stop();
                control.trip(Fault::Upstream {
                    tick: next_tick,
                    reason: e.to_string(),
                });
                ending = Ending::Fault(e.to_string());
                break;
            }
        };
        let tick = input.index();
        next_tick = tick + 1;
        let rec = control.control(&input, estimator.estimate(&input));
        if let Err(e) = driver.apply(rec.command()) {
            driver.safe_stop();
            control.trip(Fault::Upstream {
                tick,
                reason: e.to_string(),
            });
        }
        let fault = control.fault().map(|f| f.to_string());
        if let Err(e) = sink(&input, &rec) {
            driver.safe_stop();
            return Err(e);
        }
        if let Some(f) = fault {
            driver.safe_stop();
            ending = Ending::Fault(f);
            break;
        }
    }
    driver.safe_stop();
    Ok(ending)
}

/// Run threaded: threads `camera`, `tracker`, `control` and `coils`; the calling thread is the
/// recorder and runs `sink`. Stops after `ticks` ticks, at the end of the stream, or on a fault.
pub fn run_threaded<S, D, E, C>(
    mut source: S,
    mut driver: D,
    mut estimator: E,
    mut control: C,
    ticks: u64,
    watchdog: Duration,
    sink: &mut Sink<'_, S::Item, C::Record>,
) -> Result<(Ending, LiveReport)>
where
    S: Acquire + Send + 'static,
    S::Item: Send + 'static,
    D: CoilDriver + Send + 'static,
    E: Estimator<S::Item> + Send + 'static,
    E::Estimate: Send + 'static,
    C: Controller<S::Item, E::Estimate> + Send + 'static,
    C::Record: Send + 'static,
{
    let (frames_tx, frames_rx) = Edge::<S::Item>::new("frames", 1, Overflow::LatestValue);
    let (pos_tx, pos_rx) = Edge::new("positions", 1, Overflow::LatestValue);
    let (cmd_tx, cmd_rx) = Edge::<ActuatorCommand>::new("commands", 1, Overflow::LatestValue);
    let (rec_tx, rec_rx) = Edge::<(S::Item, C::Record)>::new("records", 256, Overflow::Block);
    let drop_counters = [
        frames_tx.drop_counter(),
        pos_tx.drop_counter(),
        cmd_tx.drop_counter(),
        rec_tx.drop_counter(),
    ];
    // Raised on a fault, a failed driver or recorder: the producers end at their next tick.
    let stop = Arc::new(AtomicBool::new(false));
    let spawn = |name: &str| std::thread::Builder::new().name(name.to_string());

    let cam_stop = stop.clone();
    let camera = spawn("camera").spawn(move || -> (LatencyStats, Ending) {
        let mut lat = LatencyStats::default();
        for _ in 0..ticks {
            if cam_stop.load(Ordering::Relaxed) {
                return (lat, Ending::Completed);
            }
            let t0 = Instant::now();
            match source.acquire() {
                Ok(Some(f)) => {
                    lat.push(t0.elapsed());
                    if frames_tx.send(f).is_err() {
                        return (lat, Ending::Completed);
                    }
                }
                Ok(None) => return (lat, Ending::EndOfStream),
                // Dropping `frames_tx` on return closes the chain: every stage sees it at once.
                Err(e) => return (lat, Ending::Fault(e.to_string())),
            }
        }
        (lat, Ending::Completed)
    })?;

    let trk_stop = stop.clone();
    let tracker = spawn("tracker").spawn(move || -> LatencyStats {
        let mut lat = LatencyStats::default();
        while let Ok(input) = frames_rx.recv() {
            if trk_stop.load(Ordering::Relaxed) {
                break;
            }
            let t0 = Instant::now();
            let out = estimator.estimate(&input);
            lat.push(t0.elapsed());
            if pos_tx.send((input, out)).is_err() {
                break;
            }
        }
        lat
    })?;

    let n_coils = driver.n_coils();
    let ctl_stop = stop.clone();
    let controller = spawn("control").spawn(move || -> LatencyStats {
        let mut lat = LatencyStats::default();
        while let Ok((input, out)) = pos_rx.recv() {
            let t0 = Instant::now();
            let rec = control.control(&input, out);
            lat.push(t0.elapsed());
            let faulted = rec.fault().is_some();
            if cmd_tx.send(rec.command().clone()).is_err()
                || rec_tx.send((input, rec)).is_err()
                || faulted
            {
                break;
            }
        }
        // However the chain ended (fault, recorder gone, end of stream), the producers stop.
        ctl_stop.store(true, Ordering::Relaxed);
        lat
    })?;

    let coil_stop = stop.clone();
    let coils = spawn("coils").spawn(move || -> (LatencyStats, Option<String>) {
        let mut lat = LatencyStats::default();
        let mut why = None;
        loop {
            match cmd_rx.recv_timeout(watchdog) {
                Ok(cmd) => {
                    let t0 = Instant::now();
                    if cmd.len() != n_coils {
                        why = Some(format!("command for {} coils", cmd.len()));
                        break;
                    }
                    if let Err(e) = driver.apply(&cmd) {
                        why = Some(e.to_string());
                        break;
                    }
                    lat.push(t0.elapsed());
                }
                Err(RecvTimeoutError::Timeout) => {
                    why = Some(format!("watchdog: no coil command for {watchdog:?}"));
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        driver.safe_stop();
        coil_stop.store(true, Ordering::Relaxed);
        (lat, why)
    })?;

    let mut sink_err = None;
    let mut last_fault = None;
    for (input, rec) in rec_rx.iter() {
        if let Some(f) = rec.fault() {
            last_fault = Some(f.to_string());
        }
        if let Err(e) = sink(&input, &rec) {
            sink_err = Some(e);
            stop.store(true, Ordering::Relaxed);
            break;
        }
    }
    // Dropping the receiver closes the blocking records edge: a control thread waiting on it
    // sees `Closed` and ends.
    drop(rec_rx);
    let join_err = |name: &str| anyhow::anyhow!("thread {name} panicked");
    let (cam_lat, cam_end) = camera.join().map_err(|_| join_err("camera"))?;
    let trk_lat = tracker.join().map_err(|_| join_err("tracker"))?;
    let ctl_lat = controller.join().map_err(|_| join_err("control"))?;
    let (coil_lat, coil_why) = coils.join().map_err(|_| join_err("coils"))?;
    if let Some(e) = sink_err {
        return Err(e);
    }
    let report = LiveReport {
        stages: vec![
            ("camera", cam_lat),
            ("tracker", trk_lat),
            ("control", ctl_lat),
            ("coils", coil_lat),
        ],
        drops: drop_counters
            .iter()
            .map(|(n, d)| (*n, d.load(Ordering::Relaxed)))
            .collect(),
    };
    let ending = match (cam_end, coil_why, last_fault) {
        (Ending::Fault(f), _, _) => Ending::Fault(f),
        (_, _, Some(f)) => Ending::Fault(f),
        (_, Some(w), None) => Ending::Fault(w),
        (e, None, None) => e,
    };
    Ok((ending, report))
}
