//! The pump flow limit the scaling enforces: constant, or a list of
//! `(time, flow)` points linearly interpolated and held outside their span.

use crate::units::lpm_to_m3s;

/// The pump flow limit over time, m³/s.
#[derive(Debug, Clone, PartialEq)]
pub struct PumpSchedule {
    /// `(t_s, m³/s)`, strictly increasing in time; never empty.
    points: Vec<(f64, f64)>,
}

impl PumpSchedule {
    /// A constant limit.
    pub fn constant_lpm(lpm: f64) -> Self {
        PumpSchedule {
            points: vec![(0.0, lpm_to_m3s(lpm))],
        }
    }

    /// A piecewise-linear limit from `[t_s, lpm]` points (validated by the config).
    pub fn from_points_lpm(points: &[[f64; 2]]) -> Self {
        PumpSchedule {
            points: points.iter().map(|[t, l]| (*t, lpm_to_m3s(*l))).collect(),
        }
    }

    /// The lowest limit the schedule ever sets, m³/s (it is piecewise linear
    /// and held outside its points, so the minimum is at a point).
    pub fn min_m3s(&self) -> f64 {
        self.points
            .iter()
            .map(|p| p.1)
            .fold(f64::INFINITY, f64::min)
    }

    /// The limit at time `t_s`, m³/s. Allocation-free.
    pub fn at(&self, t_s: f64) -> f64 {
        let pts = &self.points;
        let (t0, v0) = pts[0];
        if t_s <= t0 {
            return v0;
        }
        for w in pts.windows(2) {
            let ((ta, va), (tb, vb)) = (w[0], w[1]);
            if t_s <= tb {
                return va + (vb - va) * (t_s - ta) / (tb - ta);
            }
        }
        pts[pts.len() - 1].1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::m3s_to_lpm;

    #[test]
    fn interpolates_and_holds() {
        let s = PumpSchedule::from_points_lpm(&[[1.0, 120.0], [3.0, 80.0]]);
        assert!((m3s_to_lpm(s.at(0.0)) - 120.0).abs() < 1e-9);
        assert!((m3s_to_lpm(s.at(2.0)) - 100.0).abs() < 1e-9);
        assert!((m3s_to_lpm(s.at(9.0)) - 80.0).abs() < 1e-9);
        assert!((m3s_to_lpm(PumpSchedule::constant_lpm(120.0).at(5.0)) - 120.0).abs() < 1e-9);
    }
}
