//! Reference generators for the position servo: scheduled targets ([`TargetPath`] of
//! [`PathSegment`]s: holds and constant-speed circles, 001 IV.B–C) and sinusoidal feed-forward
//! forces ([`FeedForward`], 000 IV.C's `f_Id`), composed per body by [`BodyReference`], the
//! first stage of a control chain (reference → controller → allocator → guard).

use nalgebra::Vector3;

use crate::SetpointRamp;

/// One body's reference: a target (fixed, or a [`TargetPath`] that overrides it every tick),
/// the slew-limited set-point that ramps towards it, and feed-forward forces added to the
/// controller's.
#[derive(Debug, Clone)]
pub struct BodyReference {
    /// Target, m (frame M); a path's target of the tick once `path` is set.
    pub target_m: Vector3<f64>,
    /// A scheduled target (tasks `grid`, `circles`).
    pub path: Option<TargetPath>,
    /// Set-point ramp towards the target.
    pub ramp: SetpointRamp,
    /// Feed-forward forces (task `force-verify`), summed.
    pub feedforward: Vec<FeedForward>,
}

/// A reference's output for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceSample {
    /// Set-point, m (frame M).
    pub setpoint_m: Vector3<f64>,
    /// Feed-forward force, N (frame M).
    pub feedforward_n: Vector3<f64>,
}

impl BodyReference {
    /// Hold `target_m`, ramping there with `ramp`; no path and no feed-forward.
    pub fn hold(target_m: Vector3<f64>, ramp: SetpointRamp) -> Self {
        Self {
            target_m,
            path: None,
            ramp,
            feedforward: Vec::new(),
        }
    }

    /// Advance to `tick`: the path's target (if any), one ramp step, the feed-forward sum.
    pub fn step(&mut self, tick: u64) -> ReferenceSample {
        if let Some(p) = &self.path {
            self.target_m = p.target_at(tick);
        }
        ReferenceSample {
            setpoint_m: self.ramp.step(&self.target_m),
            feedforward_n: self.feedforward.iter().map(|s| s.at(tick)).sum(),
        }
    }
}

/// A sinusoidal feed-forward force `amplitude_n · sin(2π f (k − start) T)` over ticks
/// `[start_tick, end_tick)`, frame M (000 IV.C's desired force `f_Id`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedForward {
    /// First tick.
    pub start_tick: u64,
    /// One past the last tick.
    pub end_tick: u64,
    /// Amplitude per axis, N.
    pub amplitude_n: Vector3<f64>,
    /// Frequency, Hz.
    pub freq_hz: f64,
    /// Servo tick, s.
    pub dt_s: f64,
}

impl FeedForward {
    /// The force at tick `k` (zero outside the segment).
    pub fn at(&self, k: u64) -> Vector3<f64> {
        if k < self.start_tick || k >= self.end_tick {
            return Vector3::zeros();
        }
        let t = (k - self.start_tick) as f64 * self.dt_s;
        self.amplitude_n * (2.0 * std::f64::consts::PI * self.freq_hz * t).sin()
    }
}

/// One piece of a scheduled target, from `start_tick` until the next segment starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PathSegment {
    /// Hold a point (the set-point ramp steers there at the rig's speed).
    Hold {
        /// First tick.
        start_tick: u64,
        /// Target, m (frame M).
        target_m: Vector3<f64>,
    },
    /// Go round a circle at constant speed, starting at angle 0 (`centre + r·e_a`).
    Circle {
        /// First tick.
        start_tick: u64,
        /// Centre, m (frame M).
        centre_m: Vector3<f64>,
        /// Radius, m.
        radius_m: f64,
        /// The circle's plane: axes (a, b) of frame M, angle measured from a towards b.
        axes: (usize, usize),
        /// Speed along the circle, m/s.
        speed_m_per_s: f64,
        /// Servo tick, s.
        dt_s: f64,
    },
}

impl PathSegment {
    /// First tick.
    pub fn start_tick(&self) -> u64 {
        match self {
            PathSegment::Hold { start_tick, .. } | PathSegment::Circle { start_tick, .. } => {
                *start_tick
            }
        }
    }

    /// The target at tick `k` (≥ the start).
    pub fn target_at(&self, k: u64) -> Vector3<f64> {
        match *self {
            PathSegment::Hold { target_m, .. } => target_m,
            PathSegment::Circle {
                start_tick,
                centre_m,
                radius_m,
                axes,
                speed_m_per_s,
                dt_s,
            } => {
                let phi = (k.saturating_sub(start_tick)) as f64 * dt_s * speed_m_per_s / radius_m;
                let mut p = centre_m;
                p[axes.0] += radius_m * phi.cos();
                p[axes.1] += radius_m * phi.sin();
                p
            }
        }
    }
}

/// A scheduled target: segments in order of their start ticks.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TargetPath {
    /// The segments.
    pub segments: Vec<PathSegment>,
}

impl TargetPath {
    /// The segment index active at tick `k`, if any.
    pub fn segment_at(&self, k: u64) -> Option<usize> {
        self.segments.iter().rposition(|s| s.start_tick() <= k)
    }

    /// The target at tick `k` (the first segment's before it starts).
    pub fn target_at(&self, k: u64) -> Vector3<f64> {
        match self.segment_at(k) {
            Some(i) => self.segments[i].target_at(k),
            None => self
                .segments
                .first()
                .map_or(Vector3::zeros(), |s| s.target_at(s.start_tick())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reference_ramps_to_its_path_and_sums_its_feedforward() {
        let dt = 1e-3;
        // 1 mm/s at 1 ms: 1 um per tick.
        let ramp = SetpointRamp::new(Vector3::zeros(), 1e-3, dt);
        let mut r = BodyReference::hold(Vector3::new(3e-6, 0.0, 0.0), ramp);
        let s: Vec<_> = (0..4).map(|k| r.step(k).setpoint_m.x).collect();
        assert!((s[0] - 1e-6).abs() < 1e-18 && (s[1] - 2e-6).abs() < 1e-18);
        assert_eq!((s[2], s[3]), (3e-6, 3e-6));
        let target_m = Vector3::new(0.0, 1.5e-6, 0.0);
        r.path = Some(TargetPath {
            segments: vec![PathSegment::Hold {
                start_tick: 0,
                target_m,
            }],
        });
        let ff = FeedForward {
            start_tick: 0,
            end_tick: 100,
            amplitude_n: Vector3::new(1e-12, 0.0, 0.0),
            freq_hz: 250.0,
            dt_s: dt,
        };
        r.feedforward = vec![ff, ff];
        let a = r.step(1);
        assert_eq!(r.target_m, target_m, "the path overrides the target");
        // One step of at most 1 um from (3, 0, 0) towards (0, 1.5, 0) um.
        assert!(((a.setpoint_m - Vector3::new(3e-6, 0.0, 0.0)).norm() - 1e-6).abs() < 1e-15);
        // Tick 1 at 250 Hz and 1 ms is a quarter period: sin = 1, twice.
        assert!((a.feedforward_n.x - 2e-12).abs() < 1e-24);
    }

    #[test]
    fn path_holds_then_circles_at_its_speed() {
        let dt = 1.0 / 1606.0;
        let centre = Vector3::new(1e-6, 2e-6, 3e-6);
        let path = TargetPath {
            segments: vec![
                PathSegment::Hold {
                    start_tick: 10,
                    target_m: centre,
                },
                PathSegment::Circle {
                    start_tick: 100,
                    centre_m: centre,
                    radius_m: 20e-6,
                    axes: (0, 1),
                    speed_m_per_s: 5e-6,
                    dt_s: dt,
                },
            ],
        };
        // Before the first segment: its target; then the hold; the circle starts at angle 0.
        assert_eq!(path.target_at(0), centre);
        assert_eq!(path.segment_at(50), Some(0));
        let start = path.target_at(100);
        assert!((start - (centre + Vector3::new(20e-6, 0.0, 0.0))).norm() < 1e-18);
        // 1606 ticks = 1 s at 5 um/s: 5 um of arc, 0.25 rad on a 20 um radius.
        let p = path.target_at(100 + 1606);
        let phi = f64::atan2(p.y - centre.y, p.x - centre.x);
        assert!((phi - 0.25).abs() < 1e-12, "{phi}");
        assert!(((p - centre).norm() - 20e-6).abs() < 1e-15);
        assert_eq!(p.z, centre.z);
    }

    #[test]
    fn feed_forward_is_a_sine_within_its_ticks_only() {
        let ff = FeedForward {
            start_tick: 100,
            end_tick: 200,
            amplitude_n: Vector3::new(1e-12, 0.0, -2e-12),
            freq_hz: 10.0,
            dt_s: 1e-3,
        };
        assert_eq!(ff.at(99), Vector3::zeros());
        assert_eq!(ff.at(200), Vector3::zeros());
        // A quarter period (25 ticks of 1 ms at 10 Hz) in: the crest.
        let crest = ff.at(125);
        assert!((crest - ff.amplitude_n).norm() < 1e-24);
    }
}
