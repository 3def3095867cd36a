//! Boom-tip control (operator mode): the joint velocities that move the
//! tool tip at the operator's demanded velocity, through the same
//! weighted pseudo-inverse as a path, slowed near the joint limits so that
//! no joint runs into one.
//!
//! The flow stage then scales the whole joint-velocity vector by one
//! factor (Algorithm 1), so the tip moves in the direction the operator
//! pushed, only slower: `J · (s_dot · qd) = s_dot · J · qd`, parallel to
//! the demand whenever `J` has full row rank. The joint-limit slow-down
//! keeps that property: it too scales the whole vector, by the largest
//! factor for which every joint moving toward its nearer limit goes no
//! faster than `limit_gain × (distance to the limit)`. Pushed into a limit
//! the motion therefore slows to zero as the joint approaches it (the
//! distance decays like `e^(−gain·t)`; with `gain · dt < 1` a period
//! never steps past it), and motion away from it is free.
//!
//! The tool axis, where the machine has a redundant joint: its rate moves
//! the tool joint (the last, nearest the tool) at that rate while the
//! other joints hold the tip still — the null space of the tip's Jacobian
//! — added to the tip's joint velocities before the slow-down and the flow
//! scaling, which scale the sum as one vector: the tip still moves the way
//! the operator pushed (the added motion moves it nowhere), and the tool
//! turns at the same fraction of its demand. A machine whose tool joint
//! cannot move without moving the tip (no redundancy, or a pose where it
//! is lost) ignores the tool axis.
//!
//! The demand's frame: `base` is the machine's base frame (x, y
//! horizontal, z up); `boom` turns x and y with the boom's heading, the
//! direction from the base axis to the tool tip seen from above — x out
//! along the boom, y to its left, z up — as an operator standing at the
//! slew ring sees it.

use flowbound_messages::{
    JointState, MAX_JOINTS, OperatorDemand, PathProgress, Topic, VelocityDemand,
};
use flowbound_stage::{InputFault, StageContext};
use glam::DVec3;

use crate::IkStage;

/// [`VelocityDemand::operator_gate`] when the ik held still on an invalid
/// state in operator mode.
pub const GATE_HELD: u32 = 5;
/// [`VelocityDemand::operator_gate`] when the operator's demand is older
/// than the timeout (the clock stopped publishing it) or none came.
pub const GATE_STALE: u32 = 4;

/// The least part of the tool joint's own motion that must survive the
/// projection onto the tip's null space for the tool axis to drive it
/// (`n[tool]` of [`IkStage::tool_motion`], 0…1): below it, turning the
/// tool with the tip held would take the other joints far faster than the
/// tool itself.
pub const MIN_TOOL_FREEDOM: f64 = 0.05;

/// How the stage runs in operator mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorMode {
    /// The demand's frame.
    pub frame: TipFrame,
    /// A demand older than this many ticks is no demand.
    pub timeout_ticks: u64,
    /// The joint-limit slow-down's gain, 1/s.
    pub gain: f64,
}

impl OperatorMode {
    /// From the configuration's `[operator]`, if there is one.
    pub fn of(ctx: &StageContext) -> Option<OperatorMode> {
        let op = ctx.config.operator.as_ref()?;
        Some(OperatorMode {
            frame: match op.frame {
                flowbound_model::config::OperatorFrame::Base => TipFrame::Base,
                flowbound_model::config::OperatorFrame::Boom => TipFrame::Boom,
            },
            timeout_ticks: (op.timeout_ms * 1e-3 / ctx.boom.dt_s).ceil() as u64,
            gain: DEFAULT_LIMIT_SLOWDOWN_PER_S,
        })
    }
}

/// The joint-limit slow-down's gain, 1/s: a joint pushed toward a limit
/// goes at most 4 × its distance from it per second (within 1 % of the
/// limit after about 1.2 s; `gain · dt` well below 1 at any control rate).
pub const DEFAULT_LIMIT_SLOWDOWN_PER_S: f64 = 4.0;

/// The frame a tip demand is given in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TipFrame {
    /// The base frame.
    Base,
    /// The boom's own: x along the boom's heading, z up.
    Boom,
}

/// The demand `v` (in `frame`) as a base-frame velocity for a tool tip at
/// `tcp`. Right above the slew axis the heading is undefined: the base
/// frame is used.
pub fn to_base(v: DVec3, frame: TipFrame, tcp: DVec3) -> DVec3 {
    match frame {
        TipFrame::Base => v,
        TipFrame::Boom => {
            let r = (tcp.x * tcp.x + tcp.y * tcp.y).sqrt();
            if r < 1e-6 {
                return v;
            }
            let (c, s) = (tcp.x / r, tcp.y / r);
            DVec3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
        }
    }
}

/// The factor in `[0, 1]` that keeps every joint moving toward its nearer
/// limit within `gain × distance` (rad/s per rad; m/s per m), for joint
/// velocities `qd` at `q`. A joint at or past a limit it moves toward
/// gives 0.
pub fn limit_factor(
    q: &[f64; MAX_JOINTS],
    qd: &[f64; MAX_JOINTS],
    q_min: &[f64; MAX_JOINTS],
    q_max: &[f64; MAX_JOINTS],
    joints: usize,
    gain: f64,
) -> f64 {
    let mut factor: f64 = 1.0;
    for i in 0..joints.min(MAX_JOINTS) {
        let room = if qd[i] > 0.0 {
            q_max[i] - q[i]
        } else if qd[i] < 0.0 {
            q[i] - q_min[i]
        } else {
            continue;
        };
        let allowed = gain * room.max(0.0);
        factor = factor.min(allowed / qd[i].abs());
    }
    factor.clamp(0.0, 1.0)
}

impl IkStage {
    /// One cycle in operator mode: the operator's latest demand, if it is
    /// this machine's, finite, within the timeout and driving, moves the
    /// tool tip; otherwise the demand is zero (its `operator_gate` says
    /// why). The path is not followed: `tcp_ref` is the measured tip.
    /// Returns the fault of an unusable demand, counted by the runtime. No
    /// allocation.
    pub fn compute_operator(
        &mut self,
        mode: OperatorMode,
        state: &JointState,
        progress: &PathProgress,
        demand: &OperatorDemand,
        out: &mut VelocityDemand,
    ) -> Option<InputFault> {
        let tick = state.header.tick;
        let (fault, usable) = if demand.header.seq == 0 {
            (None, false)
        } else if !demand.header.is_for(self.machine_hash) {
            (Some(InputFault::Mismatched), false)
        } else if !demand.is_finite() {
            (Some(InputFault::NonFinite), false)
        } else {
            (
                None,
                tick.saturating_sub(demand.header.tick) <= mode.timeout_ticks,
            )
        };
        let tcp = DVec3::from_array(state.tcp);
        let (v, gate) = match (usable, demand.gate) {
            (true, 0) => {
                let [x, y, z, tool] = demand.velocity;
                ((to_base(DVec3::new(x, y, z), mode.frame, tcp), tool), 0)
            }
            (true, g) => ((DVec3::ZERO, 0.0), g),
            (false, _) => ((DVec3::ZERO, 0.0), GATE_STALE),
        };
        let (v, tool_rate) = v;
        let qd_req = if gate == 0 {
            self.tip_and_tool_velocities(&state.q, v, tool_rate, mode.gain)
        } else {
            [0.0; MAX_JOINTS]
        };
        *out = VelocityDemand {
            header: Default::default(),
            qd_req,
            tcp_ref: state.tcp,
            tcp: state.tcp,
            s: progress.s,
            operator_velocity: v.to_array(),
            operator_gate: gate,
            operator_mode: 1,
        };
        fault
    }

    /// Operator mode: the joint velocities that move the tool tip at `v`
    /// (base frame, m/s) from pose `q`, with the joint-limit weights, and
    /// the whole vector slowed so no joint runs into a limit
    /// ([`limit_factor`] with `gain`, 1/s; [`DEFAULT_LIMIT_SLOWDOWN_PER_S`]
    /// unless configured). No allocation.
    pub fn tip_velocities(&self, q: &[f64; MAX_JOINTS], v: DVec3, gain: f64) -> [f64; MAX_JOINTS] {
        self.tip_and_tool_velocities(q, v, 0.0, gain)
    }

    /// [`IkStage::tip_velocities`] with the tool joint turning at
    /// `tool_rate` (rad/s, m/s for a prismatic one) where it can without
    /// moving the tip ([`IkStage::tool_motion`]); the sum slowed as one
    /// vector. No allocation.
    pub fn tip_and_tool_velocities(
        &self,
        q: &[f64; MAX_JOINTS],
        v: DVec3,
        tool_rate: f64,
        gain: f64,
    ) -> [f64; MAX_JOINTS] {
        let mut qd = self.joint_velocities(q, v);
        if tool_rate != 0.0 {
            let n = self.tool_motion(q);
            for (x, n) in qd.iter_mut().zip(n) {
                *x += n * tool_rate;
            }
        }
        let k = limit_factor(q, &qd, &self.q_min, &self.q_max, self.joints, gain);
        qd.map(|x| x * k)
    }

    /// The joint velocities that turn the tool joint (the last) at 1 (rad/s
    /// or m/s) with the tip held still: its unit motion projected onto the
    /// null space of the tip's Jacobian, `n = e − J⁺ J e`, scaled so its
    /// tool component is 1. Zero where that motion is mostly lost (below
    /// [`MIN_TOOL_FREEDOM`] of it survives the projection): no redundant
    /// joint, or a pose where the tool joint alone moves the tip. No
    /// allocation.
    pub fn tool_motion(&self, q: &[f64; MAX_JOINTS]) -> [f64; MAX_JOINTS] {
        let Some(tool) = self.joints.checked_sub(1) else {
            return [0.0; MAX_JOINTS];
        };
        let jac = self.chain.jacobian(q);
        let column = DVec3::new(jac[(0, tool)], jac[(1, tool)], jac[(2, tool)]);
        let through_tip = crate::weighted_pinv_solve(&jac, &[1.0; MAX_JOINTS], column);
        let mut n: [f64; MAX_JOINTS] = std::array::from_fn(|i| -through_tip[i]);
        n[tool] += 1.0;
        if n[tool] < MIN_TOOL_FREEDOM {
            return [0.0; MAX_JOINTS];
        }
        let scale = n[tool];
        n.map(|x| x / scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::Config;
    use flowbound_model::hydraulics::pump_flows;
    use rand::{Rng, SeedableRng};

    /// The slow-down's gain the tests use, 1/s.
    const GAIN: f64 = DEFAULT_LIMIT_SLOWDOWN_PER_S;

    #[test]
    fn the_boom_frame_turns_with_the_heading() {
        let v = DVec3::new(1.0, 0.0, 0.5);
        let out = to_base(v, TipFrame::Boom, DVec3::new(0.0, 3.0, 1.0));
        assert!((out - DVec3::new(0.0, 1.0, 0.5)).length() < 1e-12, "{out}");
        assert_eq!(to_base(v, TipFrame::Base, DVec3::new(0.0, 3.0, 1.0)), v);
        assert_eq!(to_base(v, TipFrame::Boom, DVec3::new(0.0, 0.0, 2.0)), v);
    }

    /// Scaled by Algorithm 1, the tip still moves where the operator
    /// pushed, and within every valve and pump limit.
    /// A random pose of `boom` in the middle 60 % of every joint's range.
    fn random_pose(boom: &flowbound_model::config::Boom, rng: &mut impl Rng) -> [f64; MAX_JOINTS] {
        std::array::from_fn(|i| {
            if i < boom.joint_count {
                let span = boom.q_max[i] - boom.q_min[i];
                rng.random_range(boom.q_min[i] + 0.2 * span..boom.q_max[i] - 0.2 * span)
            } else {
                0.0
            }
        })
    }

    #[test]
    fn scaled_tip_motion_keeps_the_direction_within_the_limits() {
        let config = Config::embedded_default();
        let boom = config.boom();
        let ik = IkStage::new(&boom, &config.ik);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        let mut checked = 0;
        for _ in 0..2_000 {
            // Away from the limits: the slow-down is tested below.
            let q = random_pose(&boom, &mut rng);
            let v = DVec3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            );
            let qd = ik.tip_velocities(&q, v, GAIN);
            let flows = pump_flows(&boom.actuators, boom.joint_count, &q, &qd);
            let pump = boom.pump_limit.min_m3s();
            // Algorithm 1 (corrected), recomputed here.
            let mut s_dot: f64 = 1.0;
            let mut required = 0.0;
            for i in 0..boom.joint_count {
                let limit = if flows[i] >= 0.0 {
                    boom.valve_a_limit_m3s[i]
                } else {
                    boom.valve_b_limit_m3s[i]
                };
                if flows[i].abs() > 1e-12 {
                    s_dot = s_dot.min(limit / flows[i].abs());
                }
                required += flows[i].abs();
            }
            if required > 1e-12 {
                s_dot = s_dot.min(pump / required);
            }
            let cmd = qd.map(|x| x * s_dot);
            let total: f64 = pump_flows(&boom.actuators, boom.joint_count, &q, &cmd)
                .iter()
                .map(|f| f.abs())
                .sum();
            assert!(total <= pump * (1.0 + 1e-9), "{total} > {pump}");
            let jac = ik.chain.jacobian(&q);
            let moved = jac * nalgebra::SVector::<f64, MAX_JOINTS>::from_fn(|i, _| cmd[i]);
            let moved = DVec3::new(moved[0], moved[1], moved[2]);
            if moved.length() < 1e-9 {
                continue;
            }
            // Parallel and the same way: the direction the stick gave.
            let cos = moved.dot(v) / (moved.length() * v.length());
            assert!(cos > 1.0 - 1e-9, "cos {cos}: {moved} for {v}");
            assert!(moved.length() <= v.length() * (1.0 + 1e-9));
            checked += 1;
        }
        assert!(checked > 1_500, "{checked}");
    }

    /// Pushed into a joint limit, the joint slows to zero at the limit and
    /// never passes it.
    #[test]
    fn pushed_into_a_limit_the_motion_slows_to_zero_without_overshoot() {
        let config = Config::embedded_default();
        let boom = config.boom();
        let ik = IkStage::new(&boom, &config.ik);
        let dt = boom.dt_s;
        let mut q = boom.q_home;
        // Straight up, at full speed, for 20 s: the lift and dipper run out
        // of range long before.
        let v = DVec3::new(0.0, 0.0, 0.5);
        let mut last_speed = f64::INFINITY;
        for step in 0..20_000 {
            let qd = ik.tip_velocities(&q, v, GAIN);
            for i in 0..boom.joint_count {
                q[i] += qd[i] * dt;
                assert!(
                    q[i] <= boom.q_max[i] + 1e-12 && q[i] >= boom.q_min[i] - 1e-12,
                    "step {step}: joint {i} at {} outside [{}, {}]",
                    q[i],
                    boom.q_min[i],
                    boom.q_max[i]
                );
            }
            let speed = qd.iter().map(|x| x * x).sum::<f64>().sqrt();
            if step > 15_000 {
                assert!(speed <= last_speed + 1e-12, "slowing, not bouncing");
            }
            last_speed = speed;
        }
        assert!(last_speed < 1e-3, "{last_speed}");
    }

    #[test]
    fn the_limit_factor() {
        let mut q = [0.0; MAX_JOINTS];
        let (lo, hi) = ([-1.0; MAX_JOINTS], [1.0; MAX_JOINTS]);
        let mut qd = [0.0; MAX_JOINTS];
        qd[0] = 1.0;
        assert_eq!(limit_factor(&q, &qd, &lo, &hi, 2, 4.0), 1.0);
        q[0] = 0.9;
        assert!((limit_factor(&q, &qd, &lo, &hi, 2, 4.0) - 0.4).abs() < 1e-12);
        qd[0] = -1.0;
        assert_eq!(limit_factor(&q, &qd, &lo, &hi, 2, 4.0), 1.0, "away is free");
        q[1] = -1.2;
        qd[1] = -0.1;
        assert_eq!(limit_factor(&q, &qd, &lo, &hi, 2, 4.0), 0.0, "past a limit");
    }

    /// The tool axis turns the tool joint at its rate with the tip held
    /// still (the X88's tilt is redundant for the tip's position); with a
    /// tip demand too, the tip still moves exactly as without it.
    #[test]
    fn the_tool_axis_turns_the_tool_joint_and_leaves_the_tip_alone() {
        let config = Config::embedded_default();
        let boom = config.boom();
        let ik = IkStage::new(&boom, &config.ik);
        let tool = boom.joint_count - 1;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut turned = 0;
        for _ in 0..500 {
            let q = random_pose(&boom, &mut rng);
            let n = ik.tool_motion(&q);
            if n == [0.0; MAX_JOINTS] {
                continue;
            }
            turned += 1;
            assert!((n[tool] - 1.0).abs() < 1e-12);
            let jac = ik.chain.jacobian(&q);
            let tip = |qd: &[f64; MAX_JOINTS]| {
                let m = jac * nalgebra::SVector::<f64, MAX_JOINTS>::from_fn(|i, _| qd[i]);
                DVec3::new(m[0], m[1], m[2])
            };
            assert!(tip(&n).length() < 1e-9, "the tip moved {}", tip(&n));
            // Away from the limits: no slow-down, so the sum is exact.
            let v = DVec3::new(0.1, -0.05, 0.2);
            let with = ik.tip_and_tool_velocities(&q, v, 0.2, 1e9);
            let without = ik.tip_velocities(&q, v, 1e9);
            assert!((tip(&with) - tip(&without)).length() < 1e-9);
            assert!((with[tool] - without[tool] - 0.2).abs() < 1e-9);
        }
        assert!(turned > 450, "{turned} of 500 poses turned the tool");
    }
}
