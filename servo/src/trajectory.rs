//! Time-parametrised 3-D paths and the three experiments of 002 IV (Fig. 6): two robots on
//! perpendicular great circles, one robot circling in a vortex around a second held at the
//! centre, and two robots tracing the letters U and T with sinusoidal speed on each stroke.
//!
//! Frame: the rig frame (+z up); camera 1 looks along x and camera 2 along y (the open sides of
//! `rigs/batmag.toml`), so "perpendicular to the optical axes" is the yz and the xz plane.
//! 002 gives the shapes and mean speeds but no dimensions beyond the great circles' 3 mm
//! radius; the vortex's and the letters' sizes are this module's choice (documented on each).

use nalgebra::Vector3;

use crate::ServoError;

/// How a segment is timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Timing {
    /// Constant speed.
    Uniform,
    /// Sinusoidal speed, zero at both ends: progress (1 − cos πu)/2 for u = t/T.
    Sinusoidal,
}

impl Timing {
    fn progress(self, u: f64) -> f64 {
        match self {
            Timing::Uniform => u,
            Timing::Sinusoidal => 0.5 * (1.0 - (std::f64::consts::PI * u).cos()),
        }
    }
}

/// One piece of a path.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Stay at a point.
    Hold(Vector3<f64>),
    /// A straight line.
    Line(Vector3<f64>, Vector3<f64>),
    /// A helix about `axis_point` + span of `(u, v)` (orthonormal): angle θ₀ + (θ₁ − θ₀)s,
    /// radius r₀ + (r₁ − r₀)s, and an offset along u × v of h₀ + (h₁ − h₀)s, for progress s
    /// in [0, 1]. A circle arc when r and h are constant.
    Helix {
        /// Centre, m.
        centre: Vector3<f64>,
        /// First in-plane unit vector (angle 0).
        u: Vector3<f64>,
        /// Second in-plane unit vector (angle π/2).
        v: Vector3<f64>,
        /// Angles from and to, rad.
        angle_rad: [f64; 2],
        /// Radius from and to, m.
        radius_m: [f64; 2],
        /// Height along u × v from and to, m.
        height_m: [f64; 2],
    },
}

impl Shape {
    fn at(&self, s: f64) -> Vector3<f64> {
        match self {
            Shape::Hold(p) => *p,
            Shape::Line(a, b) => a + (b - a) * s,
            Shape::Helix {
                centre,
                u,
                v,
                angle_rad,
                radius_m,
                height_m,
            } => {
                let lerp = |p: &[f64; 2]| p[0] + (p[1] - p[0]) * s;
                let (th, r, h) = (lerp(angle_rad), lerp(radius_m), lerp(height_m));
                centre + (u * th.cos() + v * th.sin()) * r + u.cross(v) * h
            }
        }
    }

    /// Length, m (a helix by 4096 chords: exact to ~1e-7 relative).
    fn length_m(&self) -> f64 {
        match self {
            Shape::Hold(_) => 0.0,
            Shape::Line(a, b) => (b - a).norm(),
            Shape::Helix { .. } => {
                let n = 4096;
                (0..n)
                    .map(|i| {
                        (self.at((i + 1) as f64 / n as f64) - self.at(i as f64 / n as f64)).norm()
                    })
                    .sum()
            }
        }
    }
}

/// A timed segment.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Its shape.
    pub shape: Shape,
    /// Duration, s.
    pub duration_s: f64,
    /// Timing along it.
    pub timing: Timing,
}

/// A path: segments one after another; before 0 it is at its start, after its end at its end.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Path3 {
    segments: Vec<Segment>,
}

impl Path3 {
    /// An empty path, extended with [`Self::then`].
    pub fn new() -> Self {
        Self::default()
    }

    /// Append `shape` travelled at mean speed `speed_m_per_s` (m/s) with `timing`; a hold
    /// takes `speed_m_per_s` as its duration in seconds.
    pub fn then(
        mut self,
        shape: Shape,
        speed_m_per_s: f64,
        timing: Timing,
    ) -> Result<Self, ServoError> {
        if !(speed_m_per_s.is_finite() && speed_m_per_s > 0.0) {
            return Err(ServoError::BadParameter {
                name: "path speed",
                value: speed_m_per_s,
                why: "must be finite and > 0",
            });
        }
        let duration_s = match shape {
            Shape::Hold(_) => speed_m_per_s,
            _ => shape.length_m() / speed_m_per_s,
        };
        self.segments.push(Segment {
            shape,
            duration_s,
            timing,
        });
        Ok(self)
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.segments.iter().map(|s| s.duration_s).sum()
    }

    /// Length, m.
    pub fn length_m(&self) -> f64 {
        self.segments.iter().map(|s| s.shape.length_m()).sum()
    }

    /// The position at `t_s` (s from the path's start).
    pub fn at(&self, t_s: f64) -> Vector3<f64> {
        let mut t = t_s.max(0.0);
        for seg in &self.segments {
            if t <= seg.duration_s {
                let u = if seg.duration_s > 0.0 {
                    t / seg.duration_s
                } else {
                    1.0
                };
                return seg.shape.at(seg.timing.progress(u));
            }
            t -= seg.duration_s;
        }
        self.segments
            .last()
            .map_or_else(Vector3::zeros, |s| s.shape.at(1.0))
    }
}

/// The experiments of 002 IV.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Experiment {
    /// 002 IV, first: two robots on perpendicular great circles of a 3 mm sphere about the
    /// centre, at 209 µm/s (002's mean speed). Robot 1 in the yz plane from (0, 3, 0) mm,
    /// robot 2 in the xz plane from (0, 0, 3) mm, a quarter turn apart so that they never come
    /// closer than 3 mm (the circles cross at the poles).
    GreatCircles,
    /// 002 IV, second: robot 1 held at the centre; robot 2 on a vortex about it — one and a
    /// half turns of a conical helix about z, radius 3 → 1.5 mm while rising from z = −1.5 to
    /// +1.5 mm — at 122 µm/s (002's mean speed).
    Vortex,
    /// 002 IV, third: robot 1 traces a U and robot 2 a T, 3 mm tall in the xz plane (U: x from
    /// −3 to −1 mm, a 1 mm-radius bottom; T: a 2 mm bar at z = 1.5 mm over x = 1..3 mm, back to
    /// its middle and down the stem), every stroke with sinusoidal speed (zero at its ends),
    /// mean 171 µm/s (002's).
    Letters,
}

/// 002 IV's mean speeds, m/s.
pub const GREAT_CIRCLE_SPEED_M_PER_S: f64 = 209e-6;
/// See [`GREAT_CIRCLE_SPEED_M_PER_S`].
pub const VORTEX_SPEED_M_PER_S: f64 = 122e-6;
/// See [`GREAT_CIRCLE_SPEED_M_PER_S`].
pub const LETTERS_SPEED_M_PER_S: f64 = 171e-6;

impl Experiment {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Experiment::GreatCircles => "great-circles",
            Experiment::Vortex => "vortex",
            Experiment::Letters => "letters",
        }
    }

    /// The two robots' paths (robot 1, robot 2), m, rig frame.
    pub fn paths(self) -> Result<[Path3; 2], ServoError> {
        let mm = 1e-3;
        let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
        let tau = std::f64::consts::TAU;
        let circle = |u: Vector3<f64>, v: Vector3<f64>, r: f64| Shape::Helix {
            centre: Vector3::zeros(),
            u,
            v,
            angle_rad: [0.0, tau],
            radius_m: [r; 2],
            height_m: [0.0; 2],
        };
        match self {
            Experiment::GreatCircles => {
                let v = GREAT_CIRCLE_SPEED_M_PER_S;
                Ok([
                    Path3::new().then(circle(y, z, 3.0 * mm), v, Timing::Uniform)?,
                    Path3::new().then(circle(z, -x, 3.0 * mm), v, Timing::Uniform)?,
                ])
            }
            Experiment::Vortex => {
                let v = VORTEX_SPEED_M_PER_S;
                let helix = Shape::Helix {
                    centre: Vector3::zeros(),
                    u: x,
                    v: y,
                    angle_rad: [0.0, 1.5 * tau],
                    radius_m: [3.0 * mm, 1.5 * mm],
                    height_m: [-1.5 * mm, 1.5 * mm],
                };
                let p = Path3::new().then(helix, v, Timing::Uniform)?;
                let hold = Path3::new().then(
                    Shape::Hold(Vector3::zeros()),
                    p.duration_s(),
                    Timing::Uniform,
                )?;
                Ok([hold, p])
            }
            Experiment::Letters => {
                let v = LETTERS_SPEED_M_PER_S;
                let s = Timing::Sinusoidal;
                let p = |px: f64, pz: f64| Vector3::new(px * mm, 0.0, pz * mm);
                let bottom = Shape::Helix {
                    centre: p(-2.0, -0.5),
                    u: -x,
                    v: -z,
                    angle_rad: [0.0, std::f64::consts::PI],
                    radius_m: [1.0 * mm; 2],
                    height_m: [0.0; 2],
                };
                let u = Path3::new()
                    .then(Shape::Line(p(-3.0, 1.5), p(-3.0, -0.5)), v, s)?
                    .then(bottom, v, s)?
                    .then(Shape::Line(p(-1.0, -0.5), p(-1.0, 1.5)), v, s)?;
                let t = Path3::new()
                    .then(Shape::Line(p(1.0, 1.5), p(3.0, 1.5)), v, s)?
                    .then(Shape::Line(p(3.0, 1.5), p(2.0, 1.5)), v, s)?
                    .then(Shape::Line(p(2.0, 1.5), p(2.0, -1.5)), v, s)?;
                Ok([u, t])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn great_circles_are_perpendicular_3_mm_and_never_meet() {
        let [a, b] = Experiment::GreatCircles.paths().unwrap();
        let n = 2000;
        let d = a.duration_s();
        // 2π·3 mm at 209 µm/s.
        assert!(
            (d - std::f64::consts::TAU * 3e-3 / 209e-6).abs() < 1e-3,
            "{d}"
        );
        let mut closest = f64::INFINITY;
        for i in 0..=n {
            let t = d * i as f64 / n as f64;
            let (p, q) = (a.at(t), b.at(t));
            assert!((p.norm() - 3e-3).abs() < 1e-12 && (q.norm() - 3e-3).abs() < 1e-12);
            assert!(p.x.abs() < 1e-15 && q.y.abs() < 1e-15); // yz and xz planes
            closest = closest.min((p - q).norm());
        }
        assert!((closest - 3e-3).abs() < 1e-6, "{closest}");
    }

    #[test]
    fn letters_have_sinusoidal_speed_and_the_mean_speed_of_002() {
        let [u, t] = Experiment::Letters.paths().unwrap();
        for path in [&u, &t] {
            let d = path.duration_s();
            assert!((path.length_m() / d - 171e-6).abs() < 1e-9);
            // The speed is zero at each stroke's ends: the first stroke's start and end.
            let seg = path.segments[0].duration_s;
            let speed = |t: f64| (path.at(t + 1e-4) - path.at(t)).norm() / 1e-4;
            assert!(speed(0.0) < 1e-3 * 171e-6);
            assert!(speed(seg - 1e-4) < 2e-3 * 171e-6);
            // Peak at mid-stroke: π/2 times the mean.
            let peak = speed(seg / 2.0);
            assert!(
                (peak / 171e-6 - std::f64::consts::FRAC_PI_2).abs() < 1e-3,
                "{peak}"
            );
        }
        // U ends at the top of its right stroke, T at the bottom of its stem.
        assert!((u.at(1e9) - Vector3::new(-1e-3, 0.0, 1.5e-3)).norm() < 1e-15);
        assert!((t.at(1e9) - Vector3::new(2e-3, 0.0, -1.5e-3)).norm() < 1e-15);
        // The U's bottom passes through (−2, 0, −1.5) mm.
        let lowest = (0..1000)
            .map(|i| u.at(u.duration_s() * i as f64 / 1000.0).z)
            .fold(f64::INFINITY, f64::min);
        assert!((lowest + 1.5e-3).abs() < 1e-8, "{lowest}");
    }

    #[test]
    fn the_vortex_circles_the_held_robot() {
        let [hold, v] = Experiment::Vortex.paths().unwrap();
        assert_eq!(hold.at(10.0), Vector3::zeros());
        assert!((hold.duration_s() - v.duration_s()).abs() < 1e-12);
        let start = v.at(0.0);
        let end = v.at(v.duration_s());
        assert!((start - Vector3::new(3e-3, 0.0, -1.5e-3)).norm() < 1e-15);
        assert!(
            (end - Vector3::new(-1.5e-3, 0.0, 1.5e-3)).norm() < 1e-12,
            "{end}"
        );
        assert!((v.length_m() / v.duration_s() - 122e-6).abs() < 1e-12);
    }

    #[test]
    fn a_bad_speed_is_refused() {
        assert!(Path3::new()
            .then(
                Shape::Line(Vector3::zeros(), Vector3::x()),
                0.0,
                Timing::Uniform
            )
            .is_err());
    }
}
