//! The inverse-kinematics stage: closed-loop resolved-rate control with the
//! weighted pseudo-inverse of eq. (1) and the direction-aware joint-limit
//! weights of eq. (10).
//!
//! Each cycle it evaluates the path at the latest `s` from the flow stage and
//! asks for the TCP velocity `f'(s) + K_p (f(s) − p_measured)` — the path
//! velocity at full speed plus a correction toward the path — and turns it
//! into joint velocities. The flow stage then scales the whole vector by
//! `s_dot`, as Algorithm 1 does. On a taught joint path (`[trajectory]
//! kind = "joints"`) each joint follows its own reference the same way,
//! `q'(s) + K_p (q(s) − q_measured)`, and the pseudo-inverse is not used.
//!
//! # Correction to the paper (eq. (10), upper-limit term)
//!
//! The paper prints `W_i = 1 + w/(1 + e^{λ(q − q_min)}) + w/(1 + e^{λ(q − q_max)})`.
//! The second term is ≈ w far below `q_max` and falls toward 0 beyond it: it
//! penalizes the joint everywhere except at its upper limit. For example with
//! w = 50, λ = 40/rad, the printed term is 50 in the middle of the range and
//! 25 at `q_max`. The correct term is `w/(1 + e^{−λ(q − q_max)})`: ≈ 0 in the
//! middle, w/2 at the limit, → w beyond it. The lower-limit term is right.
//!
//! As the paper describes, a weight applies only to a joint moving toward the
//! limit it is nearer to; the direction is taken from the unweighted solution
//! of the same cycle, so the stage stays a pure function of its inputs.
#![deny(missing_docs)]

use flowbound_messages::{
    JointState, MAX_JOINTS, OperatorDemand, PathProgress, Topic, VelocityDemand,
};
use flowbound_model::chain::Chain;
use flowbound_model::config::{Boom, IkConfig};
use flowbound_model::kinematics::Jacobian;
use flowbound_model::trajectory::Path;
use flowbound_stage::{
    BuildError, InputFault, Outcome, Stage, StageContext, StateError, StateReader, StateWriter,
};
use glam::DVec3;
use nalgebra::{Matrix3, SVector, Vector3};

pub mod operator;

/// Damping used only when `J W⁻¹ Jᵀ` is singular (a singular pose), m².
const SINGULAR_DAMPING: f64 = 1.0e-6;

/// Eq. (10), corrected and direction-aware: the weight of one joint.
///
/// `moving` is the sign of the joint's intended velocity. The lower term
/// applies when the joint is in the lower half of its range and moving down,
/// the upper term when in the upper half and moving up; otherwise 1.
pub fn limit_weight(q: f64, moving: f64, q_min: f64, q_max: f64, w: f64, lambda: f64) -> f64 {
    let nearer_lower = q - q_min < q_max - q;
    if nearer_lower && moving < 0.0 {
        1.0 + w / (1.0 + (lambda * (q - q_min)).exp())
    } else if !nearer_lower && moving > 0.0 {
        1.0 + w / (1.0 + (-lambda * (q - q_max)).exp())
    } else {
        1.0
    }
}

/// Eq. (1): `qd = W⁻¹ Jᵀ (J W⁻¹ Jᵀ)⁻¹ v` for a diagonal `W`.
///
/// When `J W⁻¹ Jᵀ` cannot be inverted (a singular pose) a tiny damping term
/// is added, which gives the least-squares answer instead of a blow-up.
pub fn weighted_pinv_solve(
    jac: &Jacobian,
    weights: &[f64; MAX_JOINTS],
    v: DVec3,
) -> [f64; MAX_JOINTS] {
    let w_inv = SVector::<f64, MAX_JOINTS>::from_fn(|i, _| 1.0 / weights[i]);
    let jw = Jacobian::from_fn(|r, c| jac[(r, c)] * w_inv[c]);
    let a: Matrix3<f64> = jw * jac.transpose();
    let rhs = Vector3::new(v.x, v.y, v.z);
    let y = a
        .cholesky()
        .map(|ch| ch.solve(&rhs))
        .or_else(|| {
            (a + Matrix3::identity() * SINGULAR_DAMPING)
                .cholesky()
                .map(|ch| ch.solve(&rhs))
        })
        .unwrap_or_else(Vector3::zeros);
    let qd = jw.transpose() * y;
    std::array::from_fn(|i| qd[i])
}

/// The inverse-kinematics stage.
#[derive(Debug, Clone)]
pub struct IkStage {
    chain: Chain,
    joints: usize,
    machine_hash: u64,
    path: Path,
    q_min: [f64; MAX_JOINTS],
    q_max: [f64; MAX_JOINTS],
    params: IkConfig,
    /// The last good path progress, and the sequence number of the last
    /// progress message looked at.
    progress: PathProgress,
    progress_seen: u64,
    /// Operator mode (boom-tip control) instead of the path, if configured.
    operator: Option<operator::OperatorMode>,
}

impl IkStage {
    /// A stage for `boom` with the `[ik]` parameters.
    pub fn new(boom: &Boom, params: &IkConfig) -> Self {
        IkStage {
            chain: boom.chain,
            joints: boom.joint_count,
            machine_hash: boom.machine_hash,
            path: boom.path.clone(),
            q_min: boom.q_min,
            q_max: boom.q_max,
            params: params.clone(),
            progress: PathProgress::default(),
            progress_seen: 0,
            operator: None,
        }
    }

    /// The stage in operator mode: the tool tip follows the operator's
    /// demand, not the path.
    pub fn with_operator(mut self, mode: operator::OperatorMode) -> Self {
        self.operator = Some(mode);
        self
    }

    /// The joint velocities that move the TCP at `v` from pose `q`, with the
    /// joint-limit weights.
    pub fn joint_velocities(&self, q: &[f64; MAX_JOINTS], v: DVec3) -> [f64; MAX_JOINTS] {
        let jac = self.chain.jacobian(q);
        let free = weighted_pinv_solve(&jac, &[1.0; MAX_JOINTS], v);
        let weights: [f64; MAX_JOINTS] = std::array::from_fn(|i| {
            if i >= self.joints {
                return 1.0;
            }
            limit_weight(
                q[i],
                free[i],
                self.q_min[i],
                self.q_max[i],
                self.params.limit_weight,
                self.params.limit_slope_per_rad,
            )
        });
        weighted_pinv_solve(&jac, &weights, v)
    }

    /// The cycle of an invalid frame: no motion asked for (`qd_req = 0`) at
    /// the current path parameter; nothing of the frame's joint values is
    /// used.
    pub fn hold(&self, state: &JointState, demand: &mut VelocityDemand) {
        let s = self.progress.s;
        *demand = VelocityDemand {
            header: Default::default(),
            qd_req: [0.0; MAX_JOINTS],
            tcp_ref: self.path.sample(s).position.to_array(),
            tcp: if state.is_finite() {
                state.tcp
            } else {
                [0.0; 3]
            },
            s,
            operator_velocity: [0.0; 3],
            operator_gate: self.operator.map_or(0, |_| operator::GATE_HELD),
            operator_mode: u32::from(self.operator.is_some()),
        };
    }

    /// One cycle: the joint state and the latest path progress in, the
    /// velocity demand out (its header left for the runtime to stamp). No
    /// allocation.
    pub fn compute(
        &mut self,
        state: &JointState,
        progress: &PathProgress,
        demand: &mut VelocityDemand,
    ) {
        let sample = self.path.sample(progress.s);
        let qd_req = match &sample.joints {
            // A taught joint path: each joint tracks its own reference,
            // the same closed loop in joint space, and the redundancy is
            // the teacher's (no pseudo-inverse, no limit weights: the
            // poses and the motion between them are within the limits,
            // checked at load).
            Some(target) => {
                let mut qd = [0.0; MAX_JOINTS];
                for i in 0..self.joints {
                    qd[i] =
                        target.qd[i] + (target.q[i] - state.q[i]) * self.params.position_gain_per_s;
                }
                qd
            }
            None => {
                let tcp = DVec3::from_array(state.tcp);
                let v = sample.velocity + (sample.position - tcp) * self.params.position_gain_per_s;
                self.joint_velocities(&state.q, v)
            }
        };
        *demand = VelocityDemand {
            header: Default::default(),
            qd_req,
            tcp_ref: sample.position.to_array(),
            tcp: state.tcp,
            s: progress.s,
            operator_velocity: [0.0; 3],
            operator_gate: 0,
            operator_mode: 0,
        };
    }
}

/// Solves the pose at which the TCP is at `target`, starting from `seed`, by
/// iterating the same weighted pseudo-inverse (used to place the simulated
/// boom at the start of the path). Returns the pose and the remaining error, m.
pub fn solve_pose(
    stage: &IkStage,
    seed: [f64; MAX_JOINTS],
    target: DVec3,
) -> ([f64; MAX_JOINTS], f64) {
    let mut q = seed;
    for _ in 0..200 {
        let err = target - stage.chain.forward(&q);
        if err.length() < 1e-10 {
            break;
        }
        let dq = stage.joint_velocities(&q, err);
        for i in 0..stage.joints {
            q[i] = (q[i] + dq[i]).clamp(stage.q_min[i], stage.q_max[i]);
        }
    }
    let err = (target - stage.chain.forward(&q)).length();
    (q, err)
}

/// The path is unreachable from the home pose.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "the path start {start:?} m cannot be reached from the home pose (remaining error {error_mm:.1} mm)"
)]
pub struct UnreachableStart {
    /// The first corner.
    pub start: [f64; 3],
    /// What is left after solving, mm.
    pub error_mm: f64,
}

/// The pose at which the boom starts: a joint path's first pose, or the
/// home pose moved onto the path start by the inverse kinematics' own
/// pseudo-inverse.
pub fn start_pose(boom: &Boom, params: &IkConfig) -> Result<[f64; MAX_JOINTS], UnreachableStart> {
    if let Some(q) = boom.path.start_pose() {
        return Ok(q);
    }
    let ik = IkStage::new(boom, params);
    let (q, err) = solve_pose(&ik, boom.q_home, boom.path.start());
    if err > 1e-4 {
        return Err(UnreachableStart {
            start: boom.path.start().to_array(),
            error_mm: err * 1e3,
        });
    }
    Ok(q)
}

/// A point of the path (a corner or a waypoint) the boom cannot reach.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{point:?} m cannot be reached within the joint limits (remaining error {error_mm:.1} mm)")]
pub struct UnreachablePoint {
    /// Which point, 0-based, in the path's order.
    pub index: usize,
    /// Where it is, m.
    pub point: [f64; 3],
    /// What is left after solving, mm.
    pub error_mm: f64,
}

/// Checks that every corner or waypoint of the path can be reached, each
/// solved from the pose of the one before (the first from the home pose),
/// as the boom would move between them. Start-up only. A joint path's
/// poses are the boom's own (their limits are checked with the
/// configuration).
pub fn check_path_reachable(boom: &Boom, params: &IkConfig) -> Result<(), UnreachablePoint> {
    if boom.path.start_pose().is_some() {
        return Ok(());
    }
    let ik = IkStage::new(boom, params);
    let mut q = boom.q_home;
    for (index, point) in boom.path.points().iter().enumerate() {
        let (next, err) = solve_pose(&ik, q, *point);
        if err > 1e-4 {
            return Err(UnreachablePoint {
                index,
                point: point.to_array(),
                error_mm: err * 1e3,
            });
        }
        q = next;
    }
    Ok(())
}

/// Policy: a non-finite joint state publishes nothing (nothing goes on
/// toward the valves; the valve stage's deadline takes over). An invalid (or
/// implausible) one publishes a zero demand at once ([`IkStage::hold`]), so
/// the flow stage holds the path and the valve stage commands neutral in the
/// same period, not a deadline later. A
/// non-finite path progress is ignored — the last good one is kept — and
/// counted. A progress that is not from the previous tick (after a gap) is
/// counted as mismatched and used anyway: the path parameter is the flow
/// stage's, and the newest one is the best estimate.
impl Stage for IkStage {
    const NAME: &'static str = "ik";
    type Trigger = JointState;
    type Aux = (PathProgress, OperatorDemand);
    type Outputs = (VelocityDemand,);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        let stage = IkStage::new(&ctx.boom, &ctx.config.ik);
        Ok(match operator::OperatorMode::of(ctx) {
            Some(mode) => stage.with_operator(mode),
            None => stage,
        })
    }

    /// The last good path progress and the last progress message looked
    /// at (operator mode holds nothing else: its demand is the input's).
    fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.progress);
        w.put(&self.progress_seen);
    }

    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.progress)?;
        r.into(&mut self.progress_seen)
    }

    fn step(
        &mut self,
        state: &JointState,
        aux: &(PathProgress, OperatorDemand),
        out: &mut (VelocityDemand,),
    ) -> Outcome {
        let latest = aux.0;
        let mut fault = None;
        if latest.header.seq != 0 && latest.header.seq != self.progress_seen {
            self.progress_seen = latest.header.seq;
            if !latest.header.is_for(self.machine_hash) {
                fault = Some(InputFault::Mismatched);
            } else if latest.is_finite() {
                self.progress = latest;
            } else {
                fault = Some(InputFault::NonFinite);
            }
        }
        if !state.header.is_for(self.machine_hash) {
            // Another machine's joints: nothing of it goes on.
            return Outcome::Drop(InputFault::Mismatched);
        }
        if !state.is_finite() {
            return Outcome::Drop(InputFault::NonFinite);
        }
        if state.valid == 0 {
            self.hold(state, &mut out.0);
            return Outcome::Fallback(state.header, InputFault::Invalid);
        }
        if fault.is_none()
            && state.header.tick > 0
            && self.progress.header.tick + 1 != state.header.tick
        {
            fault = Some(InputFault::OutOfStep);
        }
        let progress = self.progress;
        match self.operator {
            Some(mode) => {
                if let Some(f) = self.compute_operator(mode, state, &progress, &aux.1, &mut out.0) {
                    fault.get_or_insert(f);
                }
            }
            None => self.compute(state, &progress, &mut out.0),
        }
        match fault {
            None => Outcome::Publish(state.header),
            Some(f) => Outcome::PublishDespite(state.header, f),
        }
    }
}

/// The tests' fault: a NaN required joint velocity (ik has no telemetry-only
/// output).
impl flowbound_stage::fault::Corruptible for IkStage {
    fn corrupt(kind: flowbound_stage::fault::FaultKind, out: &mut (VelocityDemand,)) {
        if kind == flowbound_stage::fault::FaultKind::Control {
            out.0.qd_req[1] = f64::NAN;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::Config;
    use rand::{Rng, SeedableRng};

    fn stage() -> (IkStage, Boom) {
        let c = Config::embedded_default();
        let boom = c.boom();
        (IkStage::new(&boom, &c.ik), boom)
    }

    #[test]
    fn upper_limit_weight_is_corrected() {
        let (w, l) = (50.0, 40.0);
        let (lo, hi) = (-1.0, 1.0);
        // Mid-range: no penalty either way.
        assert!((limit_weight(0.0, 1.0, lo, hi, w, l) - 1.0).abs() < 1e-9);
        assert!((limit_weight(0.0, -1.0, lo, hi, w, l) - 1.0).abs() < 1e-9);
        // At the upper limit moving up: 1 + w/2; beyond it → 1 + w.
        assert!((limit_weight(hi, 1.0, lo, hi, w, l) - (1.0 + w / 2.0)).abs() < 1e-9);
        assert!(limit_weight(hi + 0.5, 1.0, lo, hi, w, l) > 1.0 + 0.99 * w);
        // The paper's printed term would be ≈ w in mid-range:
        let printed = w / (1.0 + (l * (0.0 - hi)).exp());
        assert!(printed > 0.99 * w);
        // Moving away from the nearer limit: no penalty.
        assert_eq!(limit_weight(hi, -1.0, lo, hi, w, l), 1.0);
        assert_eq!(limit_weight(lo, 1.0, lo, hi, w, l), 1.0);
        assert!((limit_weight(lo, -1.0, lo, hi, w, l) - (1.0 + w / 2.0)).abs() < 1e-9);
    }

    #[test]
    fn pseudo_inverse_achieves_the_velocity() {
        let (ik, boom) = stage();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..2000 {
            let n = boom.joint_count;
            let q: [f64; MAX_JOINTS] = std::array::from_fn(|i| {
                if i < n {
                    rng.random_range(boom.q_min[i] + 0.05..boom.q_max[i] - 0.05)
                } else {
                    0.0
                }
            });
            let v = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let weights: [f64; MAX_JOINTS] = std::array::from_fn(|_| rng.random_range(1.0..50.0));
            let jac = boom.chain.jacobian(&q);
            let qd = weighted_pinv_solve(&jac, &weights, v);
            let achieved = jac * SVector::<f64, MAX_JOINTS>::from_column_slice(&qd);
            for r in 0..3 {
                assert!((achieved[r] - v[r]).abs() < 1e-8, "q={q:?}");
            }
            // It is the weighted minimum-norm solution: W-orthogonal to the
            // null space of J (n_j = (−1)^j det of J without column j).
            // (The X88 has four joints: a one-dimensional null space.)
            let null: [f64; MAX_JOINTS] = std::array::from_fn(|j| {
                if j >= n {
                    return 0.0;
                }
                let cols: Vec<usize> = (0..n).filter(|&c| c != j).collect();
                let m = Matrix3::from_fn(|r, c| jac[(r, cols[c])]);
                if j % 2 == 0 {
                    m.determinant()
                } else {
                    -m.determinant()
                }
            });
            let jn = jac * SVector::<f64, MAX_JOINTS>::from_column_slice(&null);
            assert!(jn.norm() < 1e-9);
            let inner: f64 = (0..MAX_JOINTS).map(|i| weights[i] * qd[i] * null[i]).sum();
            let scale: f64 = (0..MAX_JOINTS)
                .map(|i| (weights[i] * qd[i] * null[i]).abs())
                .sum::<f64>()
                + 1e-12;
            assert!(
                inner.abs() / scale < 1e-8,
                "not the weighted minimum-norm solution"
            );
        }
        let _ = ik;
    }

    #[test]
    fn heavier_weight_moves_a_joint_less() {
        let (ik, boom) = stage();
        let q = boom.q_home;
        let jac = boom.chain.jacobian(&q);
        let v = DVec3::new(0.0, 0.0, 0.5);
        let light = weighted_pinv_solve(&jac, &[1.0; MAX_JOINTS], v);
        let heavy = weighted_pinv_solve(&jac, &[1.0, 1.0, 1.0, 30.0, 1.0, 1.0, 1.0, 1.0], v);
        assert!(heavy[3].abs() < light[3].abs());
        let _ = ik;
    }

    #[test]
    fn step_follows_the_path_and_corrects_errors() {
        let (mut ik, boom) = stage();
        let (q, err) = solve_pose(&ik, boom.q_home, boom.path.start());
        assert!(err < 1e-6, "start pose error {err}");
        let tcp = boom.chain.forward(&q);
        let state = JointState {
            q,
            tcp: tcp.to_array(),
            valid: 1,
            ..Default::default()
        };
        let progress = PathProgress {
            s: 2.0,
            ..Default::default()
        };
        let mut demand = VelocityDemand::default();
        ik.compute(&state, &progress, &mut demand);
        let sample = boom.path.sample(2.0);
        assert_eq!(demand.tcp_ref, sample.position.to_array());
        let jac = boom.chain.jacobian(&q);
        let v = jac * SVector::<f64, MAX_JOINTS>::from_column_slice(&demand.qd_req);
        let expected = sample.velocity + (sample.position - tcp) * 2.0;
        assert!((DVec3::new(v[0], v[1], v[2]) - expected).length() < 1e-9);
    }
}

#[cfg(test)]
mod policy_tests {
    use super::*;
    use flowbound_messages::Header;
    use flowbound_model::Config;

    fn machine() -> u64 {
        Config::embedded_default().boom().machine_hash
    }

    fn setup() -> (IkStage, JointState) {
        let c = Config::embedded_default();
        let boom = c.boom();
        let ik = IkStage::new(&boom, &c.ik);
        let q = start_pose(&boom, &c.ik).unwrap();
        let state = JointState {
            header: Header {
                seq: 1,
                tick: 1,
                machine_hash: machine(),
                ..Default::default()
            },
            q,
            tcp: boom.chain.forward(&q).to_array(),
            valid: 1,
            ..Default::default()
        };
        (ik, state)
    }

    #[test]
    fn a_non_finite_state_publishes_nothing_an_invalid_one_a_zero_demand() {
        let (mut ik, mut state) = setup();
        let mut out: (VelocityDemand,) = Default::default();
        state.q[2] = f64::NAN;
        assert_eq!(
            ik.step(&state, &Default::default(), &mut out),
            Outcome::Drop(InputFault::NonFinite)
        );
        state.q[2] = 0.0;
        state.valid = 0;
        out.0.qd_req = [1.0; MAX_JOINTS];
        assert_eq!(
            ik.step(&state, &Default::default(), &mut out),
            Outcome::Fallback(state.header, InputFault::Invalid)
        );
        assert_eq!(out.0.qd_req, [0.0; MAX_JOINTS]);
        assert!(out.0.is_finite());
    }

    #[test]
    fn non_finite_progress_is_ignored_and_the_last_good_one_kept() {
        let (mut ik, state) = setup();
        let mut out = Default::default();
        let good = PathProgress {
            header: Header {
                seq: 1,
                tick: 0,
                machine_hash: machine(),
                ..Default::default()
            },
            s: 1.5,
            ..Default::default()
        };
        assert_eq!(
            ik.step(&state, &(good, OperatorDemand::default()), &mut out),
            Outcome::Publish(state.header)
        );
        assert_eq!(out.0.s, 1.5);
        let bad = PathProgress {
            header: Header {
                seq: 2,
                tick: 1,
                machine_hash: machine(),
                ..Default::default()
            },
            s: f64::NAN,
            ..Default::default()
        };
        let mut next = state;
        next.header.tick = 2;
        assert_eq!(
            ik.step(&next, &(bad, OperatorDemand::default()), &mut out),
            Outcome::PublishDespite(next.header, InputFault::NonFinite)
        );
        assert_eq!(out.0.s, 1.5, "kept the last good progress");
        assert!(out.0.qd_req.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_progress_gap_is_counted_and_used() {
        let (mut ik, mut state) = setup();
        let mut out = Default::default();
        let old = PathProgress {
            header: Header {
                seq: 1,
                tick: 3,
                machine_hash: machine(),
                ..Default::default()
            },
            s: 2.0,
            ..Default::default()
        };
        state.header.tick = 9;
        assert_eq!(
            ik.step(&state, &(old, OperatorDemand::default()), &mut out),
            Outcome::PublishDespite(state.header, InputFault::OutOfStep)
        );
        assert_eq!(out.0.s, 2.0);
    }

    #[test]
    fn another_machines_state_or_progress_is_mismatched() {
        let (mut ik, state) = setup();
        let mut out = Default::default();
        let mut foreign = state;
        foreign.header.machine_hash ^= 1;
        assert_eq!(
            ik.step(&foreign, &Default::default(), &mut out),
            Outcome::Drop(InputFault::Mismatched)
        );
        let progress = PathProgress {
            header: Header {
                seq: 1,
                tick: 0,
                machine_hash: machine() ^ 1,
                ..Default::default()
            },
            s: 1.5,
            ..Default::default()
        };
        assert_eq!(
            ik.step(&state, &(progress, OperatorDemand::default()), &mut out),
            Outcome::PublishDespite(state.header, InputFault::Mismatched)
        );
        assert_eq!(out.0.s, 0.0, "another machine's progress is not taken");
    }
}
