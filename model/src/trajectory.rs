//! The path: quintic segments, eqs. (8)–(9), as a function of the path
//! parameter `s` (path time, seconds at `s_dot = 1`). Two kinds:
//!
//! - [`SquarePath`] (`[trajectory] kind = "polygon"`): rest-to-rest segments
//!   through the corners of a closed polygon, one travel time for all, a rest
//!   after each;
//! - [`WaypointPath`] (`kind = "waypoints"`): an open or closed path through
//!   via points, each reached a given time after the previous one; the tool
//!   passes a point with `dwell_s = 0` at speed (continuous velocity) and
//!   stops at one with `dwell_s > 0` for that long.
//!
//! [`Path`] is either; the stages see only it. Both are built at start-up;
//! sampling never allocates.
//!
//! Replacing time by `s` is what lets the flow stage slow the path: the
//! position is `f(s)`, the velocity at full speed is `f'(s)`, and the actual
//! velocity is `f'(s) · s_dot`.

use glam::DVec3;
use nalgebra::{SMatrix, SVector};

/// A quintic polynomial `x(t) = Σ a_i t^i`, eq. (8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quintic {
    /// Coefficients `a_0 … a_5`.
    pub coeffs: [f64; 6],
}

impl Quintic {
    /// Solves eq. (9) for the coefficients that meet position, velocity and
    /// acceleration at `t0` and `tf`. `None` when `t0 == tf`.
    pub fn solve(t0: f64, tf: f64, start: [f64; 3], end: [f64; 3]) -> Option<Self> {
        let row = |t: f64| -> [[f64; 6]; 3] {
            [
                [1.0, t, t * t, t.powi(3), t.powi(4), t.powi(5)],
                [
                    0.0,
                    1.0,
                    2.0 * t,
                    3.0 * t * t,
                    4.0 * t.powi(3),
                    5.0 * t.powi(4),
                ],
                [0.0, 0.0, 2.0, 6.0 * t, 12.0 * t * t, 20.0 * t.powi(3)],
            ]
        };
        let (r0, rf) = (row(t0), row(tf));
        let m = SMatrix::<f64, 6, 6>::from_fn(|i, j| if i < 3 { r0[i][j] } else { rf[i - 3][j] });
        let b = SVector::<f64, 6>::from_column_slice(&[
            start[0], start[1], start[2], end[0], end[1], end[2],
        ]);
        let a = m.lu().solve(&b)?;
        Some(Quintic {
            coeffs: std::array::from_fn(|i| a[i]),
        })
    }

    /// Position at `t`.
    pub fn position(&self, t: f64) -> f64 {
        self.coeffs.iter().rev().fold(0.0, |acc, &a| acc * t + a)
    }

    /// Velocity at `t`.
    pub fn velocity(&self, t: f64) -> f64 {
        let a = &self.coeffs;
        a[1] + t * (2.0 * a[2] + t * (3.0 * a[3] + t * (4.0 * a[4] + t * 5.0 * a[5])))
    }
}

/// The path evaluated at one `s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathSample {
    /// `f(s)`, m.
    pub position: DVec3,
    /// `f'(s)`: velocity at `s_dot = 1`, m/s.
    pub velocity: DVec3,
    /// Segment index (0-based); during the rest after segment k, k.
    pub segment: usize,
    /// `false` during the rest after a segment (and past the end).
    pub moving: bool,
}

/// A closed polygon of rest-to-rest quintic segments.
#[derive(Debug, Clone, PartialEq)]
pub struct SquarePath {
    corners: Vec<DVec3>,
    blend: Quintic,
    segment_time_s: f64,
    rest_time_s: f64,
}

impl SquarePath {
    /// Builds the path through `corners` and back to the first.
    /// Corners are checked by the configuration; times must be positive.
    pub fn new(corners: &[[f64; 3]], segment_time_s: f64, rest_time_s: f64) -> Self {
        // One normalized 0→1 rest-to-rest blend over the segment time, shared
        // by every segment and every axis: eq. (9) with zero end rates.
        let blend = Quintic::solve(0.0, segment_time_s, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
            .expect("segment time is positive");
        SquarePath {
            corners: corners.iter().map(|c| DVec3::from_array(*c)).collect(),
            blend,
            segment_time_s,
            rest_time_s,
        }
    }

    /// Number of segments (= corners: the path closes).
    pub fn segments(&self) -> usize {
        self.corners.len()
    }

    /// The start (and end) of the path.
    pub fn start(&self) -> DVec3 {
        self.corners[0]
    }

    /// The corners.
    pub fn corners(&self) -> &[DVec3] {
        &self.corners
    }

    /// Length of the path in `s`: segments × (travel + rest).
    pub fn end_s(&self) -> f64 {
        self.segments() as f64 * (self.segment_time_s + self.rest_time_s)
    }

    /// Evaluates the path at `s`, clamped to `[0, end]`.
    pub fn sample(&self, s: f64) -> PathSample {
        let n = self.segments();
        let period = self.segment_time_s + self.rest_time_s;
        let s = s.clamp(0.0, self.end_s());
        let segment = ((s / period).floor() as usize).min(n - 1);
        let local = s - segment as f64 * period;
        let a = self.corners[segment];
        let b = self.corners[(segment + 1) % n];
        if local >= self.segment_time_s {
            return PathSample {
                position: b,
                velocity: DVec3::ZERO,
                segment,
                moving: false,
            };
        }
        let u = self.blend.position(local);
        let du = self.blend.velocity(local);
        PathSample {
            position: a + (b - a) * u,
            velocity: (b - a) * du,
            segment,
            moving: true,
        }
    }
}

/// One waypoint as configured: reached `duration_s` after the previous one
/// (after its dwell), held for `dwell_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Travel time from the previous waypoint at `s_dot = 1`, s (0 for the first).
    pub duration_s: f64,
    /// Position in the base frame, m.
    pub position: [f64; 3],
    /// Stop here this long, s; 0 passes through at speed.
    pub dwell_s: f64,
}

/// One piece of a [`WaypointPath`]'s timeline.
#[derive(Debug, Clone, PartialEq)]
enum Phase {
    /// At rest at `at`.
    Dwell { at: DVec3 },
    /// Moving: one quintic per axis over `duration_s`.
    Travel { axes: [Quintic; 3] },
}

/// A path through waypoints: per-segment travel times, pass-through or
/// dwell at each, quintic segments with continuous position, velocity and
/// (zero) acceleration at every waypoint.
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointPath {
    points: Vec<DVec3>,
    closed: bool,
    /// Start `s` of each phase, increasing; the phase, and its segment.
    phases: Vec<(f64, Phase, usize)>,
    end_s: f64,
}

impl WaypointPath {
    /// Builds the path. `closed`: the last waypoint is the first again (the
    /// tool returns to its start). At least two waypoints, the first with
    /// `duration_s = 0`, the others with `duration_s > 0`, all finite;
    /// checked by the configuration.
    pub fn new(waypoints: &[Waypoint], closed: bool) -> Self {
        let points: Vec<DVec3> = waypoints
            .iter()
            .map(|w| DVec3::from_array(w.position))
            .collect();
        let n = points.len();
        // The velocity at each waypoint: zero at the ends and where the tool
        // dwells; elsewhere the chord through its neighbours over the time
        // between them (a Catmull–Rom tangent), so it passes at speed.
        let velocity = |i: usize| -> DVec3 {
            if i == 0 || i + 1 == n || waypoints[i].dwell_s > 0.0 {
                return DVec3::ZERO;
            }
            let span = waypoints[i].duration_s + waypoints[i + 1].duration_s;
            (points[i + 1] - points[i - 1]) / span
        };
        let mut phases = Vec::with_capacity(2 * n);
        let mut s = 0.0;
        for (i, w) in waypoints.iter().enumerate() {
            if i > 0 {
                let (a, b) = (points[i - 1], points[i]);
                let (va, vb) = (velocity(i - 1), velocity(i));
                let axes = std::array::from_fn(|k| {
                    Quintic::solve(0.0, w.duration_s, [a[k], va[k], 0.0], [b[k], vb[k], 0.0])
                        .expect("segment time is positive")
                });
                phases.push((s, Phase::Travel { axes }, i - 1));
                s += w.duration_s;
            }
            if w.dwell_s > 0.0 {
                phases.push((s, Phase::Dwell { at: points[i] }, i.saturating_sub(1)));
                s += w.dwell_s;
            }
        }
        WaypointPath {
            points,
            closed,
            phases,
            end_s: s,
        }
    }

    /// Evaluates the path at `s`, clamped to `[0, end]`. No allocation.
    pub fn sample(&self, s: f64) -> PathSample {
        let s = s.clamp(0.0, self.end_s);
        let last = self.points.len() - 1;
        let k = self.phases.partition_point(|(start, _, _)| *start <= s);
        let Some((start, phase, segment)) = k.checked_sub(1).map(|k| &self.phases[k]) else {
            return PathSample {
                position: self.points[0],
                velocity: DVec3::ZERO,
                segment: 0,
                moving: false,
            };
        };
        match phase {
            Phase::Dwell { at } => PathSample {
                position: *at,
                velocity: DVec3::ZERO,
                segment: *segment,
                moving: false,
            },
            // At the very end: at rest on the last waypoint.
            Phase::Travel { .. } if s >= self.end_s => PathSample {
                position: self.points[last],
                velocity: DVec3::ZERO,
                segment: *segment,
                moving: false,
            },
            Phase::Travel { axes } => {
                let t = s - start;
                PathSample {
                    position: DVec3::new(
                        axes[0].position(t),
                        axes[1].position(t),
                        axes[2].position(t),
                    ),
                    velocity: DVec3::new(
                        axes[0].velocity(t),
                        axes[1].velocity(t),
                        axes[2].velocity(t),
                    ),
                    segment: *segment,
                    moving: true,
                }
            }
        }
    }
}

/// The path the stages follow: a polygon or waypoints.
#[derive(Debug, Clone, PartialEq)]
pub enum Path {
    /// `[trajectory] kind = "polygon"`.
    Polygon(SquarePath),
    /// `[trajectory] kind = "waypoints"`.
    Waypoints(WaypointPath),
}

impl Path {
    /// Evaluates the path at `s`, clamped to `[0, end]`. No allocation.
    pub fn sample(&self, s: f64) -> PathSample {
        match self {
            Path::Polygon(p) => p.sample(s),
            Path::Waypoints(p) => p.sample(s),
        }
    }

    /// Length of the path in `s`.
    pub fn end_s(&self) -> f64 {
        match self {
            Path::Polygon(p) => p.end_s(),
            Path::Waypoints(p) => p.end_s,
        }
    }

    /// Where the path starts.
    pub fn start(&self) -> DVec3 {
        self.points()[0]
    }

    /// The corners, or the waypoints, in order.
    pub fn points(&self) -> &[DVec3] {
        match self {
            Path::Polygon(p) => p.corners(),
            Path::Waypoints(p) => &p.points,
        }
    }

    /// Whether the path returns to its start (a polygon always does).
    pub fn closed(&self) -> bool {
        match self {
            Path::Polygon(_) => true,
            Path::Waypoints(p) => p.closed,
        }
    }

    /// Number of segments.
    pub fn segments(&self) -> usize {
        match self {
            Path::Polygon(p) => p.segments(),
            Path::Waypoints(p) => p.points.len() - 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quintic_meets_its_boundary_conditions() {
        let q = Quintic::solve(1.0, 5.0, [2.0, 0.5, -0.1], [7.0, -0.2, 0.3]).unwrap();
        let h = 1e-5;
        let acc = |t: f64| (q.velocity(t + h) - q.velocity(t - h)) / (2.0 * h);
        assert!((q.position(1.0) - 2.0).abs() < 1e-9);
        assert!((q.velocity(1.0) - 0.5).abs() < 1e-9);
        assert!((acc(1.0) + 0.1).abs() < 1e-5);
        assert!((q.position(5.0) - 7.0).abs() < 1e-9);
        assert!((q.velocity(5.0) + 0.2).abs() < 1e-9);
        assert!((acc(5.0) - 0.3).abs() < 1e-5);
    }

    #[test]
    fn rest_to_rest_is_the_classic_blend() {
        let q = Quintic::solve(0.0, 4.0, [0.0; 3], [1.0, 0.0, 0.0]).unwrap();
        for i in 0..=40 {
            let tau = i as f64 / 40.0;
            let expected = 10.0 * tau.powi(3) - 15.0 * tau.powi(4) + 6.0 * tau.powi(5);
            assert!((q.position(4.0 * tau) - expected).abs() < 1e-12);
        }
        // Peak rate 15/8 of the mean at mid-segment.
        assert!((q.velocity(2.0) - 1.875 / 4.0).abs() < 1e-12);
    }

    #[test]
    fn square_path_visits_corners_with_rests() {
        let corners = [
            [0.0, 4.0, 0.0],
            [0.0, 5.0, 0.0],
            [0.0, 5.0, 1.0],
            [0.0, 4.0, 1.0],
        ];
        let p = SquarePath::new(&corners, 4.0, 0.5);
        assert_eq!(p.end_s(), 18.0);
        assert_eq!(p.sample(0.0).position, DVec3::new(0.0, 4.0, 0.0));
        let rest = p.sample(4.25);
        assert_eq!(rest.position, DVec3::new(0.0, 5.0, 0.0));
        assert_eq!(rest.velocity, DVec3::ZERO);
        assert_eq!(rest.segment, 0);
        assert_eq!(p.sample(6.5).segment, 1);
        assert!((p.sample(6.5).velocity.z - 1.875 / 4.0).abs() < 1e-12);
        assert!((p.sample(18.0).position - DVec3::new(0.0, 4.0, 0.0)).length() < 1e-12);
        assert_eq!(p.sample(25.0).velocity, DVec3::ZERO);
        // f' is the derivative of f.
        let h = 1e-6;
        for i in 1..170 {
            let s = i as f64 * 0.1 + 0.013;
            let d = (p.sample(s + h).position - p.sample(s - h).position) / (2.0 * h);
            assert!((d - p.sample(s).velocity).length() < 1e-6, "s={s}");
        }
    }

    fn waypoints(rows: &[(f64, [f64; 3], f64)]) -> Vec<Waypoint> {
        rows.iter()
            .map(|&(duration_s, position, dwell_s)| Waypoint {
                duration_s,
                position,
                dwell_s,
            })
            .collect()
    }

    #[test]
    fn waypoints_pass_through_at_speed_and_stop_where_they_dwell() {
        let w = waypoints(&[
            (0.0, [0.0, 3.5, -2.0], 0.5),
            (2.0, [0.5, 4.0, -1.5], 0.0),
            (1.5, [0.8, 4.5, -1.0], 1.0),
            (3.0, [0.0, 4.0, -0.5], 0.0),
        ]);
        let p = WaypointPath::new(&w, false);
        assert!((p.end_s - (0.5 + 2.0 + 1.5 + 1.0 + 3.0)).abs() < 1e-12);
        let path = Path::Waypoints(p.clone());
        assert_eq!(path.segments(), 3);
        assert!(!path.closed());
        // Each waypoint is reached at its time.
        let at = |s: f64| p.sample(s);
        assert!((at(0.0).position - DVec3::new(0.0, 3.5, -2.0)).length() < 1e-12);
        assert!((at(2.5).position - DVec3::new(0.5, 4.0, -1.5)).length() < 1e-12);
        assert!((at(4.0).position - DVec3::new(0.8, 4.5, -1.0)).length() < 1e-12);
        assert!((at(8.0).position - DVec3::new(0.0, 4.0, -0.5)).length() < 1e-12);
        // Passed at speed (dwell 0): moving, velocity continuous across it.
        let (before, after) = (at(2.5 - 1e-9), at(2.5 + 1e-9));
        assert!(before.moving && after.moving);
        assert!(before.velocity.length() > 0.1);
        assert!((before.velocity - after.velocity).length() < 1e-6);
        // Stopped (dwell 1 s): at rest for the dwell, velocity 0 on arrival.
        assert!(at(4.0 - 1e-9).velocity.length() < 1e-6);
        let dwell = at(4.5);
        assert!(!dwell.moving && dwell.velocity == DVec3::ZERO);
        assert_eq!(dwell.segment, 1);
        assert_eq!(at(6.0).segment, 2);
        // The start dwell and the end: at rest.
        assert!(!at(0.2).moving);
        assert!(!at(9.0).moving && at(9.0).velocity == DVec3::ZERO);
        // f' is the derivative of f everywhere.
        let h = 1e-6;
        for i in 1..80 {
            let s = i as f64 * 0.1 + 0.013;
            let d = (at(s + h).position - at(s - h).position) / (2.0 * h);
            assert!((d - at(s).velocity).length() < 1e-5, "s={s}");
        }
    }

    #[test]
    fn a_polygon_path_is_the_square_path() {
        let corners = [[0.0, 4.0, 0.0], [0.0, 5.0, 0.0], [0.0, 5.0, 1.0]];
        let square = SquarePath::new(&corners, 2.0, 0.5);
        let path = Path::Polygon(square.clone());
        assert!(path.closed());
        assert_eq!(path.end_s(), square.end_s());
        for i in 0..80 {
            let s = i as f64 * 0.1;
            assert_eq!(path.sample(s), square.sample(s));
        }
    }
}
