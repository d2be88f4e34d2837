//! The multi-robot servo of 002 III.B and Fig. 5, per robot: measured position → Luenberger
//! observer ([`Luenberger`]) → waypoint filter ([`WaypointFilter`]) fed with the preset path →
//! PID with velocity and acceleration feed-forward ([`Pid`]) → the desired force, which the
//! allocator of 002 III.C–D turns into currents for all robots at once.
//!
//! The path is known ahead, so each tick's waypoint is the path `4τ + T/2` ahead of now: the
//! filter's group delay at low frequency (four poles of τ) plus the half tick of holding the
//! waypoint over the tick, which the filter then removes; a ramp is followed without lag (a
//! deliberate use of 002's waypoints: 002 does not say how far ahead its waypoints are). The
//! path holds its start for `approach_s` before it moves (the waypoint starts moving one lead
//! earlier), so a robot away from it first approaches at the pace the distance-dependent τ
//! sets.

use nalgebra::Vector3;

use crate::observer::Luenberger;
use crate::pid::{Pid, PidGains};
use crate::trajectory::Path3;
use crate::waypoint::{FilteredReference, WaypointFilter, WaypointLaw};
use crate::ServoError;

/// One robot's design.
#[derive(Debug, Clone)]
pub struct RobotDesign {
    /// The path it follows (time from the path's start).
    pub path: Path3,
    /// PID gains.
    pub gains: PidGains,
    /// Constant force to cancel, N (weight less buoyancy, negated).
    pub bias_n: Vector3<f64>,
    /// 1/drag, m/(N·s) (the observer's input gain).
    pub mobility_m_per_n_s: f64,
    /// Double pole of the observer's error, in [0, 1).
    pub observer_pole: f64,
    /// The waypoint filter's τ law.
    pub waypoint: WaypointLaw,
}

/// What one robot's loop did in one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotTick {
    /// The preset path at this tick, m (what the error is measured against).
    pub path_m: Vector3<f64>,
    /// The waypoint given to the filter, m.
    pub waypoint_m: Vector3<f64>,
    /// The filtered reference.
    pub reference: FilteredReference,
    /// Observed position, m.
    pub estimate_m: Vector3<f64>,
    /// Observed velocity, m/s.
    pub velocity_m_per_s: Vector3<f64>,
    /// Desired force, N.
    pub force_n: Vector3<f64>,
}

#[derive(Debug, Clone)]
struct RobotLoop {
    path: Path3,
    observer: Luenberger,
    filter: Option<WaypointFilter>,
    law: WaypointLaw,
    pid: Pid,
}

/// The servo of several robots, one loop each, stepped together at tick `dt_s`.
#[derive(Debug, Clone)]
pub struct MultiRobotServo {
    robots: Vec<RobotLoop>,
    dt_s: f64,
    approach_s: f64,
}

impl MultiRobotServo {
    /// Loops for `robots` at tick `dt_s` (s); the paths start `approach_s` (s) after tick 0.
    pub fn new(robots: Vec<RobotDesign>, dt_s: f64, approach_s: f64) -> Result<Self, ServoError> {
        if !(approach_s.is_finite() && approach_s >= 0.0) {
            return Err(ServoError::BadParameter {
                name: "approach_s",
                value: approach_s,
                why: "must be finite and >= 0",
            });
        }
        let robots = robots
            .into_iter()
            .map(|d| {
                d.waypoint.validate()?;
                Ok(RobotLoop {
                    observer: Luenberger::new(dt_s, d.mobility_m_per_n_s, d.observer_pole)?,
                    pid: Pid::new(d.gains, dt_s, d.bias_n)?,
                    filter: None,
                    law: d.waypoint,
                    path: d.path,
                })
            })
            .collect::<Result<Vec<_>, ServoError>>()?;
        Ok(Self {
            robots,
            dt_s,
            approach_s,
        })
    }

    /// Number of robots.
    pub fn len(&self) -> usize {
        self.robots.len()
    }

    /// True without robots.
    pub fn is_empty(&self) -> bool {
        self.robots.is_empty()
    }

    /// Seconds from tick 0 to the end of the longest path.
    pub fn duration_s(&self) -> f64 {
        self.approach_s
            + self
                .robots
                .iter()
                .map(|r| r.path.duration_s())
                .fold(0.0, f64::max)
    }

    /// When the paths start, s after tick 0.
    pub fn approach_s(&self) -> f64 {
        self.approach_s
    }

    /// The preset path of robot `j` at `t_s` (s after tick 0).
    pub fn path_at(&self, j: usize, t_s: f64) -> Vector3<f64> {
        self.robots[j].path.at(t_s - self.approach_s)
    }

    /// One tick at `t_s` (s after tick 0) with every robot's measured position (m, robot
    /// order): observe, advance the reference, compute the forces.
    pub fn step(
        &mut self,
        t_s: f64,
        measured_m: &[Vector3<f64>],
    ) -> Result<Vec<RobotTick>, ServoError> {
        self.step_across(t_s, measured_m, &vec![None; measured_m.len()])
    }

    /// [`Self::step`] where robot j's measurement says nothing along the unit vector
    /// `unobserved[j]` when given (its depth along one camera's ray was not measured: the
    /// observer runs on its model along it, [`Luenberger::update_across`]).
    pub fn step_across(
        &mut self,
        t_s: f64,
        measured_m: &[Vector3<f64>],
        unobserved: &[Option<Vector3<f64>>],
    ) -> Result<Vec<RobotTick>, ServoError> {
        if measured_m.len() != self.robots.len() || unobserved.len() != self.robots.len() {
            return Err(ServoError::BadParameter {
                name: "measured positions",
                value: measured_m.len() as f64,
                why: "one per robot",
            });
        }
        let dt = self.dt_s;
        let t_path = t_s - self.approach_s;
        let mut out = Vec::with_capacity(self.robots.len());
        for ((r, y), u) in self.robots.iter_mut().zip(measured_m).zip(unobserved) {
            r.observer.update_across(y, u.as_ref());
            let x = r.observer.pos_m();
            let v = r.observer.vel_m_per_s();
            let filter = match &mut r.filter {
                Some(f) => f,
                None => r.filter.insert(WaypointFilter::new(x, r.law)?),
            };
            let lead = 4.0 * filter.tau_s() + 0.5 * dt;
            let waypoint = r.path.at(t_path + lead);
            let reference = filter.reference();
            let force = r.pid.step(&reference, &x, &v, true);
            filter.advance(&waypoint, &x, dt);
            r.observer.set_force(force);
            out.push(RobotTick {
                path_m: r.path.at(t_path),
                waypoint_m: waypoint,
                reference,
                estimate_m: x,
                velocity_m_per_s: v,
                force_n: force,
            });
        }
        Ok(out)
    }

    /// A fault stopped the coils: forget the integrals (the observers keep running on the next
    /// measurements; a restarted run starts a fresh servo).
    pub fn reset(&mut self) {
        for r in &mut self.robots {
            r.pid.reset();
            r.observer.set_force(Vector3::zeros());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::Experiment;

    fn design(path: Path3, drag: f64, weight: f64) -> RobotDesign {
        RobotDesign {
            path,
            gains: PidGains::for_overdamped(drag, 0.0, 5.0, 2.0 * weight),
            bias_n: Vector3::new(0.0, 0.0, weight),
            mobility_m_per_n_s: 1.0 / drag,
            observer_pole: 0.5,
            waypoint: WaypointLaw {
                tau_per_m: 400.0,
                tau_min_s: 0.1,
                tau_max_s: 2.0,
            },
        }
    }

    #[test]
    fn two_overdamped_robots_follow_the_great_circles_within_microns() {
        // Plant v = (F − W + d)/c with 5% force error and an unknown 1 µN push: after the
        // approach and two seconds of path, the 3-D error to the path stays under 1 µm
        // (noise-free measurement; the filter's magnitude error on a 3 mm circle is
        // 2(τΩ)² R = 0.3 µm). The path starts at full speed from a hold, which the filter
        // rounds off over ~τ: up to v τ = 21 µm at the start and the end.
        let [a, b] = Experiment::GreatCircles.paths().unwrap();
        let (c, w) = (6.4e-3, 12e-6);
        let mut servo =
            MultiRobotServo::new(vec![design(a, c, w), design(b, c, w)], 0.04, 4.0).unwrap();
        let mut x = [servo.path_at(0, 0.0), servo.path_at(1, 0.0)];
        x[0].z -= 0.5e-3;
        let (mut worst, mut start): (f64, f64) = (0.0, 0.0);
        let end = servo.duration_s();
        let ticks = (end / 0.04) as usize;
        for k in 0..ticks {
            let t = k as f64 * 0.04;
            let out = servo.step(t, &x).unwrap();
            for j in 0..2 {
                let e = (x[j] - out[j].path_m).norm();
                if t >= 6.0 && t < end - 1.0 {
                    worst = worst.max(e);
                } else if t >= 4.0 {
                    start = start.max(e);
                }
            }
            for j in 0..2 {
                let f = out[j].force_n * 1.05 - Vector3::new(0.0, 0.0, w)
                    + Vector3::new(1e-6, 0.0, 0.0);
                x[j] += f / c * 0.04;
            }
        }
        assert!(worst < 1e-6, "{worst}");
        assert!(start < 21e-6, "{start}");
    }
}
