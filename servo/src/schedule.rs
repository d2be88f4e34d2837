//! The schedules of 001's trajectory experiments: the 75-position grid of 001 IV.B
//! (Fig.9–12) and the circles of 001 IV.C (Fig.13–15), as a [`TargetPath`] for the set-point
//! and the windows over which each position or circle is analysed.

use nalgebra::Vector3;

use crate::reference::{PathSegment, TargetPath};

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

#[cfg(test)]
mod tests {
    use super::*;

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
