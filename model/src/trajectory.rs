//! The path: quintic rest-to-rest segments, eqs. (8)–(9), chained through the
//! corners of a closed polygon with a rest after each, as a function of the
//! path parameter `s` (path time, seconds at `s_dot = 1`).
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
}
