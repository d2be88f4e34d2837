//! The schedules of 001's trajectory experiments: the 75-position grid of 001 IV.B
//! (Fig.9–12) and the circles of 001 IV.C (Fig.13–15), as a [`TargetPath`] for the set-point
//! and the windows over which each position or circle is analysed ([`WindowAnalysis`]), and
//! the comparison of two allocations over the same schedule ([`MethodComparison`], 001
//! Fig.10–12 and 14–15: optimal allocation against constant constraints).

use std::fmt;

use nalgebra::Vector3;

use crate::reference::{PathSegment, TargetPath};
use crate::stats::AxisStats;

/// One analysed stretch of a schedule: a grid position's settled hold or one circle.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// What it is (`P01`.. or the circle's plane and offset).
    pub label: String,
    /// Nominal target (grid) or circle centre, µm (frame M).
    pub target_um: [f64; 3],
    /// First tick of the analysis.
    pub from: u64,
    /// One past its last tick.
    pub to: u64,
}

/// A schedule: the target path, the analysis windows in order, and its length in ticks.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// The set-point's path.
    pub path: TargetPath,
    /// The windows.
    pub windows: Vec<Window>,
    /// Ticks of the whole schedule.
    pub ticks: u64,
}

/// Why a schedule cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScheduleError {
    /// A duration or speed is not a finite number > 0.
    #[error("{what} = {value} must be a finite number > 0")]
    NotPositive {
        /// Which value.
        what: &'static str,
        /// The value.
        value: f64,
    },
}

fn positive(what: &'static str, value: f64) -> Result<f64, ScheduleError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(ScheduleError::NotPositive { what, value })
    }
}

/// The grid of 001 IV.B: 5×5 points 10 µm apart in three planes, zig-zag within each plane, µm.
pub fn grid_points() -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for z in [-10.0, 0.0, 10.0] {
        for (row, y) in [-20.0, -10.0, 0.0, 10.0, 20.0].iter().enumerate() {
            let xs = [-20.0, -10.0, 0.0, 10.0, 20.0];
            let order: Vec<f64> = if row % 2 == 0 {
                xs.to_vec()
            } else {
                xs.iter().rev().copied().collect()
            };
            for x in order {
                pts.push([x, *y, z]);
            }
        }
    }
    pts
}

/// A circle of the schedule: label, centre (µm), radius (µm), plane axes.
type Circle = (String, [f64; 3], f64, (usize, usize));

fn um(v: [f64; 3]) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2]) * 1e-6
}

/// 001 IV.B: from `start_m`, steer to each of the 75 [`grid_points`] at `speed_m_per_s` and
/// hold `hold_s` there; each window is the hold's last 70% (001 analyses the last 7 s of 10).
/// `dt_s` is the servo tick.
pub fn grid(
    start_m: Vector3<f64>,
    speed_m_per_s: f64,
    dt_s: f64,
    hold_s: f64,
) -> Result<Schedule, ScheduleError> {
    let speed = positive("speed_m_per_s", speed_m_per_s)?;
    let dt = positive("dt_s", dt_s)?;
    let hold = positive("hold_s", hold_s)?;
    let ticks = |s: f64| (s / dt).round() as u64;
    let (mut segments, mut windows, mut t, mut here) = (Vec::new(), Vec::new(), 0u64, start_m);
    for (i, p) in grid_points().into_iter().enumerate() {
        let target = um(p);
        let travel = ticks((target - here).norm() / speed) + 2;
        segments.push(PathSegment::Hold {
            start_tick: t,
            target_m: target,
        });
        let settled = t + travel + ticks(0.3 * hold);
        let end = t + travel + ticks(hold);
        windows.push(Window {
            label: format!("P{:02}", i + 1),
            target_um: p,
            from: settled,
            to: end,
        });
        t = end;
        here = target;
    }
    Ok(Schedule {
        path: TargetPath { segments },
        windows,
        ticks: t,
    })
}

/// 001 IV.C: circles of 40 µm diameter in the xy planes z = −5, 0, 5 µm, then ten of 10 µm
/// alternating between the xz and yz planes, each entered from its start point after a 1 s
/// hold and run once at `speed_m_per_s`; a window per circle from 0.5 s after its start. With
/// `cap_s` the schedule ends there and keeps only the circles complete by then.
pub fn circles(
    start_m: Vector3<f64>,
    speed_m_per_s: f64,
    dt_s: f64,
    cap_s: Option<f64>,
) -> Result<Schedule, ScheduleError> {
    let speed = positive("speed_m_per_s", speed_m_per_s)?;
    let dt = positive("dt_s", dt_s)?;
    let ticks = |s: f64| (s / dt).round() as u64;
    let (mut segments, mut windows, mut t, mut here) = (Vec::new(), Vec::new(), 0u64, start_m);
    let mut circles: Vec<Circle> = Vec::new();
    for z in [-5.0, 0.0, 5.0] {
        circles.push((format!("xy z={z:+.0}"), [0.0, 0.0, z], 20.0, (0, 1)));
    }
    for (k, c) in [-20.0, -10.0, 0.0, 10.0, 20.0].iter().enumerate() {
        circles.push((format!("xz{k} y={c:+.0}"), [0.0, *c, 0.0], 5.0, (0, 2)));
        circles.push((format!("yz{k} x={c:+.0}"), [*c, 0.0, 0.0], 5.0, (1, 2)));
    }
    for (label, centre, r_um, axes) in circles {
        let centre_m = um(centre);
        let mut start = centre_m;
        start[axes.0] += r_um * 1e-6;
        let travel = ticks((start - here).norm() / speed) + 2;
        segments.push(PathSegment::Hold {
            start_tick: t,
            target_m: start,
        });
        let begin = t + travel + ticks(1.0);
        let dur = ticks(2.0 * std::f64::consts::PI * r_um * 1e-6 / speed);
        segments.push(PathSegment::Circle {
            start_tick: begin,
            centre_m,
            radius_m: r_um * 1e-6,
            axes,
            speed_m_per_s: speed,
            dt_s: dt,
        });
        windows.push(Window {
            label,
            target_um: centre,
            from: begin + ticks(0.5),
            to: begin + dur,
        });
        t = begin + dur;
        here = start;
    }
    if let Some(cap) = cap_s {
        let cap_t = ticks(positive("cap_s", cap)?);
        windows.retain(|w| w.to <= cap_t);
        t = t.min(cap_t);
    }
    Ok(Schedule {
        path: TargetPath { segments },
        windows,
        ticks: t,
    })
}

/// Statistics of one analysed window (a grid position or a circle).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct WindowStats {
    /// What the window is (grid point or circle).
    pub label: String,
    /// Nominal target (grid) or circle centre, µm.
    pub target_um: [f64; 3],
    /// Samples.
    pub samples: u64,
    /// Mean of measured minus target (grid: steady-state error; circles: tracking error), nm.
    pub mean_error_nm: [f64; 3],
    /// Standard deviation of the measured position about the target (Brownian motion), nm.
    pub std_nm: [f64; 3],
    /// Mean absolute current per coil, A.
    pub mean_abs_current_a: Vec<f64>,
    /// Mean of the current vector's norm, A.
    pub mean_current_norm_a: f64,
}

#[derive(Debug, Clone, Default)]
struct WindowSums {
    err: AxisStats,
    abs_current: Vec<f64>,
    norm: f64,
    n: u64,
}

/// One run's ticks sorted into its schedule's windows: per window the measured position's
/// error against the target at the frame's capture tick, its spread and the mean currents.
#[derive(Debug, Clone)]
pub struct WindowAnalysis {
    windows: Vec<Window>,
    sums: Vec<WindowSums>,
    current: usize,
}

impl WindowAnalysis {
    /// An analysis of `windows` (in tick order).
    pub fn new(windows: &[Window]) -> Self {
        Self {
            windows: windows.to_vec(),
            sums: vec![WindowSums::default(); windows.len()],
            current: 0,
        }
    }

    /// One tick whose frame was captured at `capture_tick`: the measured position minus the
    /// target at that tick (m; `None` without a measurement) and the tick's coil currents (A).
    /// Captures must come in order.
    pub fn push(&mut self, capture_tick: u64, error_m: Option<Vector3<f64>>, currents_a: &[f64]) {
        let w = &self.windows;
        while self.current < w.len() && capture_tick >= w[self.current].to {
            self.current += 1;
        }
        let (Some(win), Some(e)) = (w.get(self.current), error_m) else {
            return;
        };
        if capture_tick < win.from {
            return;
        }
        let acc = &mut self.sums[self.current];
        acc.err.push(e);
        acc.abs_current
            .resize(currents_a.len().max(acc.abs_current.len()), 0.0);
        for (a, c) in acc.abs_current.iter_mut().zip(currents_a) {
            *a += c.abs();
        }
        acc.norm += currents_a.iter().map(|c| c * c).sum::<f64>().sqrt();
        acc.n += 1;
    }

    /// Each window's statistics (zeros for a window without samples).
    pub fn finish(&self) -> Vec<WindowStats> {
        self.windows
            .iter()
            .zip(&self.sums)
            .map(|(w, a)| {
                let n = a.n.max(1) as f64;
                let (m, s) = (a.err.mean(), a.err.std());
                WindowStats {
                    label: w.label.clone(),
                    target_um: w.target_um,
                    samples: a.n,
                    mean_error_nm: [m[0] * 1e9, m[1] * 1e9, m[2] * 1e9],
                    std_nm: [s[0] * 1e9, s[1] * 1e9, s[2] * 1e9],
                    mean_abs_current_a: a.abs_current.iter().map(|v| v / n).collect(),
                    mean_current_norm_a: a.norm / n,
                }
            })
            .collect()
    }
}

/// One allocation's windows of a schedule.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodWindows {
    /// The allocation method's name.
    pub method: String,
    /// Its windows' statistics.
    pub windows: Vec<WindowStats>,
}

/// Two allocations over the same schedule: the optimal one (first) against constant
/// constraints (second), window by window. `Display` prints the side-by-side table, the means
/// over all windows and the counts.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MethodComparison {
    /// Both runs, the optimal allocation first.
    pub methods: Vec<MethodWindows>,
    /// Windows where the optimal allocation's mean current norm is the smaller.
    pub optimal_smaller_currents: usize,
    /// Windows where its summed per-axis std is the smaller.
    pub optimal_smaller_std: usize,
    /// What a window is, for the table's first column (`position`, `circle`).
    #[serde(skip)]
    pub window_kind: &'static str,
}

fn mean3(rows: &[WindowStats], f: impl Fn(&WindowStats) -> [f64; 3]) -> [f64; 3] {
    let n = rows.len().max(1) as f64;
    let mut m = [0.0; 3];
    for r in rows {
        let v = f(r);
        for k in 0..3 {
            m[k] += v[k] / n;
        }
    }
    m
}

fn mean_norm(rows: &[WindowStats]) -> f64 {
    rows.iter().map(|r| r.mean_current_norm_a).sum::<f64>() / rows.len().max(1) as f64
}

impl MethodComparison {
    /// Compare `optimal` with `constant` (the same windows in the same order).
    pub fn new(optimal: MethodWindows, constant: MethodWindows, window_kind: &'static str) -> Self {
        let pairs = || optimal.windows.iter().zip(&constant.windows);
        let optimal_smaller_currents = pairs()
            .filter(|(a, b)| a.mean_current_norm_a < b.mean_current_norm_a)
            .count();
        let optimal_smaller_std = pairs()
            .filter(|(a, b)| a.std_nm.iter().sum::<f64>() < b.std_nm.iter().sum::<f64>())
            .count();
        Self {
            methods: vec![optimal, constant],
            optimal_smaller_currents,
            optimal_smaller_std,
            window_kind,
        }
    }
}

impl fmt::Display for MethodComparison {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (opt, con) = (&self.methods[0], &self.methods[1]);
        writeln!(
            f,
            "\n{:<14} | {:^38} | {:^38}",
            "",
            format!("{} allocation", opt.method),
            "constant constraints"
        )?;
        writeln!(
            f,
            "{:<14} | {:>24} {:>13} | {:>24} {:>13}",
            self.window_kind,
            "error x,y,z [nm]",
            "std [nm] |I|",
            "error x,y,z [nm]",
            "std [nm] |I|"
        )?;
        let row = |r: &WindowStats| {
            format!(
                "{:>7.1} {:>7.1} {:>7.1} {:>5.1}/{:>5.1}/{:>5.1} {:>5.3}",
                r.mean_error_nm[0],
                r.mean_error_nm[1],
                r.mean_error_nm[2],
                r.std_nm[0],
                r.std_nm[1],
                r.std_nm[2],
                r.mean_current_norm_a
            )
        };
        for (a, b) in opt.windows.iter().zip(&con.windows) {
            writeln!(f, "{:<14} | {} | {}", a.label, row(a), row(b))?;
        }
        let abs_err = |r: &WindowStats| r.mean_error_nm.map(f64::abs);
        let n = opt.windows.len();
        writeln!(
            f,
            "\nmean over {n} windows:        |error| x,y,z [nm]      std x,y,z [nm]        |I| [A]"
        )?;
        for (name, rows) in [
            (opt.method.as_str(), &opt.windows),
            ("constant", &con.windows),
        ] {
            let (e, s) = (mean3(rows, abs_err), mean3(rows, |r| r.std_nm));
            writeln!(
                f,
                "  {:<24} {:>6.1} {:>6.1} {:>6.1}   {:>6.1} {:>6.1} {:>6.1}   {:>8.3}",
                name,
                e[0],
                e[1],
                e[2],
                s[0],
                s[1],
                s[2],
                mean_norm(rows)
            )?;
        }
        writeln!(
            f,
            "optimal allocation: smaller currents at {}/{n}, smaller Brownian std at {}/{n}",
            self.optimal_smaller_currents, self.optimal_smaller_std
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_fall_into_their_windows_by_capture_tick_and_are_compared() {
        let win = |label: &str, from, to| Window {
            label: label.into(),
            target_um: [0.0; 3],
            from,
            to,
        };
        let windows = [win("A", 10, 20), win("B", 30, 40)];
        let mut a = WindowAnalysis::new(&windows);
        for k in 0..50u64 {
            // +1 nm in x in A, alternating ±2 nm in y in B; 1 A then 2 A on two coils.
            let e = match k {
                10..20 => Vector3::new(1e-9, 0.0, 0.0),
                30..40 => Vector3::new(0.0, if k % 2 == 0 { 2e-9 } else { -2e-9 }, 0.0),
                _ => Vector3::new(1.0, 1.0, 1.0),
            };
            let i = if k < 25 { [1.0, -1.0] } else { [2.0, 0.0] };
            a.push(k, (k != 15).then_some(e), &i);
        }
        let w = a.finish();
        assert_eq!(
            (w[0].samples, w[1].samples),
            (9, 10),
            "tick 15 had no measurement"
        );
        assert!((w[0].mean_error_nm[0] - 1.0).abs() < 1e-9 && w[0].std_nm[0] < 1e-9);
        // The sample std (n - 1) of ten values of ±2 nm: 2·sqrt(10/9).
        let sd = 2.0 * (10.0f64 / 9.0).sqrt();
        assert!(w[1].mean_error_nm[1].abs() < 1e-9 && (w[1].std_nm[1] - sd).abs() < 1e-9);
        assert_eq!(w[0].mean_abs_current_a, vec![1.0, 1.0]);
        assert!((w[0].mean_current_norm_a - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(w[1].mean_abs_current_a, vec![2.0, 0.0]);
        let mut worse = w.clone();
        worse[0].mean_current_norm_a += 1.0;
        worse[1].std_nm[1] += 1.0;
        let mw = |m: &str, windows| MethodWindows {
            method: m.into(),
            windows,
        };
        let c = MethodComparison::new(mw("ls-newton", w), mw("constant", worse), "position");
        assert_eq!((c.optimal_smaller_currents, c.optimal_smaller_std), (1, 1));
        let table = c.to_string();
        assert!(table.contains("ls-newton allocation") && table.contains("\nA "));
        assert!(table.ends_with("smaller currents at 1/2, smaller Brownian std at 1/2\n"));
    }

    #[test]
    fn grid_visits_75_points_and_analyses_each_holds_last_70_percent() {
        let dt = 1.0 / 1606.0;
        let s = grid(Vector3::zeros(), 5e-6, dt, 10.0).unwrap();
        assert_eq!(s.windows.len(), 75);
        for (w, seg) in s.windows.iter().zip(&s.path.segments) {
            // 7 s of analysis at the end of each 10 s hold.
            assert_eq!(
                w.to - w.from,
                (10.0 / dt).round() as u64 - (3.0 / dt).round() as u64
            );
            let PathSegment::Hold { target_m, .. } = seg else {
                panic!("grid segments are holds");
            };
            assert_eq!(*target_m, um(w.target_um));
        }
        assert_eq!(s.ticks, s.windows[74].to);
        assert!(grid(Vector3::zeros(), 5e-6, dt, 0.0).is_err());
    }

    #[test]
    fn circles_cap_keeps_the_complete_ones() {
        let dt = 1.0 / 1606.0;
        let all = circles(Vector3::zeros(), 5e-6, dt, None).unwrap();
        assert_eq!(all.windows.len(), 13);
        // A 40 um circle at 5 um/s takes 25 s: 40 s of schedule hold the first one only.
        let capped = circles(Vector3::zeros(), 5e-6, dt, Some(40.0)).unwrap();
        assert_eq!(capped.windows.len(), 1);
        assert_eq!(capped.ticks, (40.0 / dt).round() as u64);
    }
}
