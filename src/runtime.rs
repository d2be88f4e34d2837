//! The pipeline runtime: lock-step (twin and replay: deterministic, as fast as the CPU allows)
//! and threaded live mode (one named thread per stage, bounded channels). Both run the same
//! stage objects from `pipeline.rs`.
//!
//! **Overflow policy per edge (threaded mode).**
//! * `frames` (camera → tracker), `positions` (tracker → control) and `commands`
//!   (control → coils): **latest value**, capacity 1. A stale frame or command is worse than
//!   none: when the consumer is busy, the older message is dropped and counted.
//! * `records` (control → recorder/statistics): **block**, capacity 256. Recording never drops;
//!   if the recorder falls behind, the control thread waits (and its latency shows it).
//!
//! **Safe stop.** The source failing, any channel closing, a stage fault, or the coil thread's
//! watchdog (no command for `watchdog`) puts the coils at zero at once.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use magservo_actuation::Fault;
use magservo_core::{CoilDriver, Frame, FrameSource};

use crate::pipeline::{tick, ControlStage, TickRecord, TrackStage};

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
    drain: Receiver<T>,
    policy: Overflow,
    drops: Arc<AtomicU64>,
}

/// The edge is closed: the consumer is gone.
#[derive(Debug)]
pub struct Closed;

impl<T> Edge<T> {
    /// A new edge and its receiving end.
    pub fn new(name: &'static str, capacity: usize, policy: Overflow) -> (Self, Receiver<T>) {
        let (tx, rx) = bounded(capacity);
        (
            Self {
                name,
                tx,
                drain: rx.clone(),
                policy,
                drops: Arc::new(AtomicU64::new(0)),
            },
            rx,
        )
    }

    /// Send by this edge's policy.
    pub fn send(&self, mut v: T) -> Result<(), Closed> {
        match self.policy {
            Overflow::Block => self.tx.send(v).map_err(|_| Closed),
            Overflow::LatestValue => loop {
                match self.tx.try_send(v) {
                    Ok(()) => return Ok(()),
                    Err(TrySendError::Disconnected(_)) => return Err(Closed),
                    Err(TrySendError::Full(back)) => {
                        v = back;
                        if self.drain.try_recv().is_ok() {
                            self.drops.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
            },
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

/// Run lock-step for at most `ticks` ticks. `sink` sees every frame and tick record
/// (recording, statistics); an error from it stops the run safely.
pub fn run_lockstep(
    source: &mut dyn FrameSource,
    driver: &mut dyn CoilDriver,
    track: &mut TrackStage,
    control: &mut ControlStage,
    ticks: u64,
    sink: &mut dyn FnMut(&Frame, &TickRecord) -> Result<()>,
) -> Result<Ending> {
    let mut ending = Ending::Completed;
    // The tick a failing source was asked for: one past the last frame it delivered.
    let mut next_tick = 0;
    for _ in 0..ticks {
        let frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => {
                ending = Ending::EndOfStream;
                break;
            }
            Err(e) => {
                driver.safe_stop();
                control.guard.trip(Fault::Upstream {
                    tick: next_tick,
                    reason: e.to_string(),
                });
                ending = Ending::Fault(e.to_string());
                break;
            }
        };
        next_tick = frame.index + 1;
        let rec = tick(track, control, &frame);
        if let Err(e) = driver.apply(rec.command()) {
            driver.safe_stop();
            control.guard.trip(Fault::Upstream {
                tick: rec.tick,
                reason: e.to_string(),
            });
        }
        let fault = control.guard.fault().map(|f| f.to_string());
        if let Err(e) = sink(&frame, &rec) {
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
#[allow(clippy::too_many_arguments)]
pub fn run_threaded<S, D>(
    mut source: S,
    mut driver: D,
    mut track: TrackStage,
    mut control: ControlStage,
    ticks: u64,
    watchdog: Duration,
    sink: &mut dyn FnMut(&Frame, &TickRecord) -> Result<()>,
) -> Result<(Ending, LiveReport)>
where
    S: FrameSource + Send + 'static,
    D: CoilDriver + Send + 'static,
{
    let (frames_tx, frames_rx) = Edge::<Frame>::new("frames", 1, Overflow::LatestValue);
    let (pos_tx, pos_rx) = Edge::new("positions", 1, Overflow::LatestValue);
    let (cmd_tx, cmd_rx) = Edge::new("commands", 1, Overflow::LatestValue);
    let (rec_tx, rec_rx) = Edge::<(Frame, TickRecord)>::new("records", 256, Overflow::Block);
    let drop_counters = [
        frames_tx.drop_counter(),
        pos_tx.drop_counter(),
        cmd_tx.drop_counter(),
        rec_tx.drop_counter(),
    ];
    let spawn = |name: &str| std::thread::Builder::new().name(name.to_string());

    let camera = spawn("camera").spawn(move || -> (LatencyStats, Ending) {
        let mut lat = LatencyStats::default();
        for _ in 0..ticks {
            let t0 = Instant::now();
            match source.next_frame() {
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

    let tracker = spawn("tracker").spawn(move || -> LatencyStats {
        let mut lat = LatencyStats::default();
        while let Ok(frame) = frames_rx.recv() {
            let t0 = Instant::now();
            let out = track.process(&frame);
            lat.push(t0.elapsed());
            if pos_tx.send((frame, out)).is_err() {
                break;
            }
        }
        lat
    })?;

    let n_coils = driver.n_coils();
    let controller = spawn("control").spawn(move || -> LatencyStats {
        let mut lat = LatencyStats::default();
        while let Ok((frame, out)) = pos_rx.recv() {
            let t0 = Instant::now();
            let rec = control.record(&frame, out);
            lat.push(t0.elapsed());
            let faulted = rec.fault.is_some();
            if cmd_tx.send(rec.command().clone()).is_err()
                || rec_tx.send((frame, rec)).is_err()
                || faulted
            {
                break;
            }
        }
        lat
    })?;

    let coils = spawn("coils").spawn(move || -> (LatencyStats, Option<String>) {
        let mut lat = LatencyStats::default();
        let mut why = None;
        loop {
            match cmd_rx.recv_timeout(watchdog) {
                Ok(cmd) => {
                    let t0 = Instant::now();
                    if cmd.currents_a.len() != n_coils {
                        why = Some(format!("command for {} coils", cmd.currents_a.len()));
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
        (lat, why)
    })?;

    let mut sink_err = None;
    let mut last_fault = None;
    for (frame, rec) in rec_rx.iter() {
        if rec.fault.is_some() {
            last_fault = rec.fault.clone();
        }
        if sink_err.is_none() {
            if let Err(e) = sink(&frame, &rec) {
                sink_err = Some(e);
                break;
            }
        }
    }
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
