//! Beyond Algorithm 1: look-ahead flow-bounded scaling and its offline
//! time-optimal reference.
//!
//! The path is known in advance, so the flow each actuator will need at every
//! point of it can be computed before the run: along the reference path, with
//! the same inverse kinematics and flow model as the stages, the largest
//! `s_dot` the pump and every valve side allow is the *flow-limited velocity
//! curve* `s_dot_max(s)` ([`limit_curve`]). Under `s_dot ≤ s_dot_max(s)`,
//! `s_dot ≤ max_speed_factor` and `|s̈| ≤ max_path_accel` the minimum-time
//! profile is the classic forward–backward integration over a fine grid of
//! `s` ([`time_optimal`]): with `w = s_dot²`, `s̈ = ½ dw/ds`, so the bound on
//! `s̈` is a bound on the slope of `w`, integrated backward from the end
//! (deceleration) and forward from the start (acceleration).
//!
//! On-line ([`Lookahead`]), each cycle takes the smallest of
//! - the paper's bound from the *measured* state (Algorithm 1, corrected),
//!   always applied: the flow bound holds on every cycle;
//! - the largest `s_dot` from which the planned curve ahead, within the
//!   horizon, can still be met decelerating at `max_path_accel`;
//! - the previous `s_dot` plus `max_path_accel · dt`, and `max_speed_factor`;
//!
//! and never decelerates faster than `max_path_accel` unless the safety
//! bound forces it (a live supply-limit step, a disturbance): that cycle is a
//! counted *safety event*. The planned curve sits `plan_margin` below the
//! reference path's so the measured bound, which follows the quantized state,
//! rarely has to cut in.

use flowbound_ik::IkStage;
use flowbound_messages::{JointState, MAX_JOINTS, PathProgress, VelocityDemand};
use flowbound_model::config::{Boom, IkConfig, ScalingConfig};
use flowbound_model::hydraulics::pump_flows;
use flowbound_stage::{StateError, StateReader, StateWriter};

use crate::epsilon::FLOW_EPSILON_M3S;

/// The largest `s_dot` the valve sides and the pump allow for `flows` (the
/// signed pump-side flows at `s_dot = 1`), not capped at 1: `+∞` when no
/// actuator needs flow. Algorithm 1's `s_dot` is `min(this, 1)`. Also returns
/// the total required flow `Q_r`. Allocation-free, O(n).
pub fn speed_bound(
    flows: &[f64],
    a_limits: &[f64],
    b_limits: &[f64],
    pump_limit: f64,
) -> (f64, f64) {
    let mut bound = f64::INFINITY;
    let mut required = 0.0;
    for ((&q, &a_lim), &b_lim) in flows.iter().zip(a_limits).zip(b_limits) {
        let magnitude = q.abs();
        if magnitude > FLOW_EPSILON_M3S {
            let limit = if q > 0.0 { a_lim } else { b_lim };
            bound = bound.min(limit / magnitude);
        }
        required += magnitude;
    }
    if required > FLOW_EPSILON_M3S {
        // Corrected last step of Algorithm 1: Q_p / Q_r.
        bound = bound.min(pump_limit / required);
    }
    (bound.max(0.0), required)
}

/// The flow-limited velocity curve along the reference path: entry `k` is
/// the largest `s_dot` at `s = k · ds` (uncapped, `+∞` where nothing moves),
/// from the joint velocities the inverse kinematics requires along the
/// reference path. The pump limit is `pump_limit_m3s` (the planner takes
/// the minimum of the configured schedule: conservative in time).
pub fn limit_curve(
    boom: &Boom,
    ik_params: &IkConfig,
    q0: [f64; MAX_JOINTS],
    pump_limit_m3s: f64,
    ds: f64,
) -> Vec<f64> {
    let mut ik = IkStage::new(boom, ik_params);
    let end = boom.path.end_s();
    let n = (end / ds).ceil() as usize;
    let mut curve = Vec::with_capacity(n + 1);
    let mut q = q0;
    let mut demand = VelocityDemand::default();
    for k in 0..=n {
        let s = (k as f64 * ds).min(end);
        let state = JointState {
            q,
            tcp: boom.chain.forward(&q).to_array(),
            valid: 1,
            ..Default::default()
        };
        let progress = PathProgress {
            s,
            ..Default::default()
        };
        ik.compute(&state, &progress, &mut demand);
        let flows = pump_flows(&boom.actuators, boom.joint_count, &q, &demand.qd_req);
        let (bound, _) = speed_bound(
            &flows,
            &boom.valve_a_limit_m3s,
            &boom.valve_b_limit_m3s,
            pump_limit_m3s,
        );
        curve.push(bound);
        // Follow the reference at s_dot = 1 (path time): the pose the boom
        // has there when it tracks the path.
        for i in boom.joints() {
            q[i] += demand.qd_req[i] * ds;
        }
    }
    curve
}

/// A minimum-time profile over a grid of `s`.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    /// Grid step, s of path.
    pub ds: f64,
    /// The velocity limit at each grid point: `min(curve, max_speed_factor)`.
    pub limit: Vec<f64>,
    /// The time-optimal `s_dot` at each grid point.
    pub s_dot: Vec<f64>,
    /// The time at which each grid point is reached, s.
    pub t_s: Vec<f64>,
}

impl Profile {
    /// The minimum time to traverse the path, s.
    pub fn min_time_s(&self) -> f64 {
        self.t_s.last().copied().unwrap_or(0.0)
    }
}

/// The forward–backward integration: the fastest `s_dot(s)` under `s_dot ≤
/// min(curve, factor)`, `|s̈| ≤ accel`, starting at `s_dot(0) ≤ v0`.
pub fn time_optimal(curve: &[f64], ds: f64, factor: f64, accel: f64, v0: f64) -> Profile {
    let limit: Vec<f64> = curve.iter().map(|c| c.min(factor)).collect();
    let mut w: Vec<f64> = limit.iter().map(|v| v * v).collect();
    if accel.is_finite() {
        let step = 2.0 * accel * ds;
        for k in (0..w.len().saturating_sub(1)).rev() {
            w[k] = w[k].min(w[k + 1] + step);
        }
        if let Some(first) = w.first_mut() {
            *first = first.min(v0 * v0);
        }
        for k in 1..w.len() {
            w[k] = w[k].min(w[k - 1] + step);
        }
    } else if let Some(first) = w.first_mut() {
        *first = first.min(v0 * v0);
    }
    let s_dot: Vec<f64> = w.iter().map(|x| x.sqrt()).collect();
    let mut t_s = Vec::with_capacity(s_dot.len());
    let mut t = 0.0;
    for k in 0..s_dot.len() {
        if k > 0 {
            let mean = 0.5 * (s_dot[k - 1] + s_dot[k]);
            t += if mean > 0.0 { ds / mean } else { f64::INFINITY };
        }
        t_s.push(t);
    }
    Profile {
        ds,
        limit,
        s_dot,
        t_s,
    }
}

/// What one look-ahead cycle decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The `s_dot` to command.
    pub s_dot: f64,
    /// The safety bound forced a deceleration beyond `max_path_accel`.
    pub safety_event: bool,
}

/// The on-line look-ahead scaling of the flow stage. Its grid is built once
/// (allocation at start-up); each cycle is allocation-free.
#[derive(Debug, Clone)]
pub struct Lookahead {
    /// `planned_k²`: the planned curve squared, `min(curve·(1 − margin), factor)²`.
    planned_sq: Vec<f64>,
    /// `planned_k² + 2·accel·k·ds`: with it the horizon bound at `s` is a
    /// plain minimum over a slice, minus `2·accel·s` (finite accel only).
    reach_sq: Vec<f64>,
    ds: f64,
    horizon_points: usize,
    accel: f64,
    factor: f64,
    dt_s: f64,
    previous: f64,
}

impl Lookahead {
    /// The look-ahead over `curve` (from [`limit_curve`]) with `[scaling]`'s
    /// parameters, for a control period `dt_s`.
    pub fn new(curve: &[f64], ds: f64, scaling: &ScalingConfig, dt_s: f64) -> Self {
        let factor = scaling.max_speed_factor;
        let planned_sq: Vec<f64> = curve
            .iter()
            .map(|c| {
                let v = (c * (1.0 - scaling.plan_margin)).min(factor);
                v * v
            })
            .collect();
        let accel = scaling.max_path_accel;
        let reach_sq = if accel.is_finite() {
            planned_sq
                .iter()
                .enumerate()
                .map(|(k, w)| w + 2.0 * accel * k as f64 * ds)
                .collect()
        } else {
            Vec::new()
        };
        Lookahead {
            planned_sq,
            reach_sq,
            ds,
            horizon_points: (scaling.horizon_s / ds).ceil() as usize,
            accel: scaling.max_path_accel,
            factor,
            dt_s,
            previous: 1.0f64.min(factor),
        }
    }

    /// The largest `s_dot` at `s` from which the planned curve within the
    /// horizon can still be met decelerating at `accel` (`+∞` unbounded).
    pub fn ahead_bound(&self, s: f64) -> f64 {
        if !self.accel.is_finite() || self.planned_sq.is_empty() {
            return f64::INFINITY;
        }
        let last = self.planned_sq.len() - 1;
        let first = ((s / self.ds).floor().max(0.0) as usize).min(last);
        let end = (first + self.horizon_points).min(last);
        // The grid point at or behind s counts at distance 0; the ones ahead
        // at their distance: reach_j − 2·a·s = w_j + 2·a·(j·ds − s).
        let mut best = self.planned_sq[first];
        if end > first {
            // Four independent minima: the loop is bound by latency otherwise.
            let mut m = [f64::INFINITY; 4];
            let ahead = &self.reach_sq[first + 1..=end];
            let mut chunks = ahead.chunks_exact(4);
            for c in &mut chunks {
                for l in 0..4 {
                    m[l] = m[l].min(c[l]);
                }
            }
            for &v in chunks.remainder() {
                m[0] = m[0].min(v);
            }
            let reach = m[0].min(m[1]).min(m[2].min(m[3]));
            best = best.min(reach - 2.0 * self.accel * s);
        }
        best.max(0.0).sqrt()
    }

    /// Writes what it carries from cycle to cycle (a keyframe's part): the
    /// previous `s_dot`; the planned curve is the configuration's.
    pub fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.previous);
    }

    /// Reads back what [`Lookahead::save_state`] wrote.
    pub fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.previous)
    }

    /// The path stopped (the flow stage held it for an invalid frame): the
    /// next decision ramps up from rest, within `max_path_accel`.
    pub fn stopped(&mut self) {
        self.previous = 0.0;
    }

    /// One cycle at path parameter `s`, with `safety` the uncapped Algorithm 1
    /// bound of the measured state. No allocation.
    pub fn decide(&mut self, s: f64, safety: f64) -> Decision {
        let step = self.accel * self.dt_s;
        let (up, down) = (self.previous + step, self.previous - step);
        let wanted = self.ahead_bound(s).min(up).min(self.factor).max(down);
        let s_dot = safety.min(wanted).max(0.0);
        // Tolerance: a bound that equals `down` up to rounding is not an event.
        let safety_event = safety < down - 1e-12 * down.abs().max(1.0);
        self.previous = s_dot;
        Decision {
            s_dot,
            safety_event,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scale;

    #[test]
    fn speed_bound_is_algorithm_1_uncapped() {
        let flows = [2.0e-3, -1.0e-3, 0.0];
        let (a, b) = ([1.0e-3, 5.0e-3, 1.0], [5.0e-3, 4.0e-3, 1.0]);
        let (bound, req) = speed_bound(&flows, &a, &b, 6.0e-3);
        assert_eq!(bound, 0.5);
        assert_eq!(req, 3.0e-3);
        assert_eq!(bound.min(1.0), scale(&flows, &a, &b, 6.0e-3).s_dot);
        let (big, _) = speed_bound(&flows, &[1.0; 3], &[1.0; 3], 1.0);
        assert!(big > 100.0);
        assert_eq!(speed_bound(&[0.0], &[1.0], &[1.0], 1.0).0, f64::INFINITY);
    }

    #[test]
    fn time_optimal_respects_both_bounds_and_is_tight() {
        // A dip to 0.4 in the middle of a 1.5 plateau.
        let ds = 0.001;
        let curve: Vec<f64> = (0..=4000)
            .map(|k| if (1800..2200).contains(&k) { 0.4 } else { 9.0 })
            .collect();
        let a = 2.0;
        let p = time_optimal(&curve, ds, 1.5, a, 1.0);
        assert_eq!(p.s_dot[0], 1.0);
        for k in 0..curve.len() {
            assert!(p.s_dot[k] <= curve[k].min(1.5) + 1e-12);
            if k > 0 {
                let accel = (p.s_dot[k].powi(2) - p.s_dot[k - 1].powi(2)) / (2.0 * ds);
                assert!(accel.abs() <= a * (1.0 + 1e-9), "k {k}: {accel}");
            }
        }
        assert!((p.s_dot[2000] - 0.4).abs() < 1e-12);
        assert!(
            (p.s_dot[3999] - 1.5).abs() < 1e-12,
            "reaches the factor again"
        );
        // Unbounded acceleration: the limit itself.
        let q = time_optimal(&curve, ds, 1.5, f64::INFINITY, 1.0);
        assert_eq!(q.s_dot[1], 1.5);
        assert!(q.min_time_s() < p.min_time_s());
    }

    fn scaling(factor: f64, accel: f64) -> ScalingConfig {
        ScalingConfig {
            max_speed_factor: factor,
            max_path_accel: accel,
            plan_margin: 0.0,
            ..Default::default()
        }
    }

    #[test]
    fn online_never_exceeds_the_safety_bound_and_limits_acceleration() {
        let curve = vec![10.0; 5000];
        let mut la = Lookahead::new(&curve, 0.001, &scaling(1.5, 2.0), 0.001);
        // Accelerates from 1 at 2 /s² toward 1.5.
        let d = la.decide(0.0, 10.0);
        assert!((d.s_dot - 1.002).abs() < 1e-12);
        let mut s = 0.0;
        let mut prev = d.s_dot;
        for _ in 0..1000 {
            s += prev * 0.001;
            let d = la.decide(s, 10.0);
            assert!((d.s_dot - prev).abs() <= 2.0 * 0.001 + 1e-12);
            assert!(!d.safety_event);
            prev = d.s_dot;
        }
        assert!((prev - 1.5).abs() < 1e-12);
        // A step down of the safety bound wins at once and is an event.
        let d = la.decide(s, 0.3);
        assert_eq!(d.s_dot, 0.3);
        assert!(d.safety_event);
        // A gentle one is not.
        let d = la.decide(s, 0.2995);
        assert!(!d.safety_event);
    }

    #[test]
    fn the_horizon_decelerates_before_a_dip() {
        let ds = 0.001;
        let curve: Vec<f64> = (0..5000)
            .map(|k| if k >= 1000 { 0.5 } else { 10.0 })
            .collect();
        let mut la = Lookahead::new(&curve, ds, &scaling(1.5, 2.0), ds);
        la.previous = 1.5;
        // 0.5 s of path before the dip: must already be below sqrt(0.25 + 2·2·0.5).
        let b = la.ahead_bound(0.5);
        assert!((b - (0.25f64 + 2.0 * 2.0 * 0.5).sqrt()).abs() < 1e-9, "{b}");
        assert!(la.ahead_bound(1.2) <= 0.5 + 1e-12);
    }

    #[test]
    fn factor_one_unbounded_is_algorithm_1() {
        let mut la = Lookahead::new(&[3.0; 10], 0.001, &scaling(1.0, f64::INFINITY), 0.001);
        for safety in [0.7, 1.3, 0.2, f64::INFINITY, 0.9999] {
            assert_eq!(la.decide(0.001, safety).s_dot, safety.min(1.0));
        }
    }
}
