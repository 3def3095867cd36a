//! The flow stage: Algorithm 1 of the paper, with individual A/B valve limits
//! and the global pump limit, and the integration of the path parameter `s`.
//!
//! Each cycle it takes the joint velocities the inverse kinematics requires at
//! full path speed, computes the pump-side flow each actuator needs (eqs.
//! (2)–(5)), finds the largest `s_dot ∈ [0, 1]` for which every valve side and
//! the pump stay within their limits, publishes `s_dot · qd_req` and advances
//! `s` by `s_dot · dt`.
//!
//! # Correction to the paper (Algorithm 1, last step)
//!
//! The paper prints `s_dot ← min(s_dot, Q_p / (s_dot Q_r), 1)`. With `Q_r` the
//! total demand at `s_dot = 1`, the scaled total is `s_dot · Q_r`, so the
//! printed form lets the total exceed `Q_p` whenever a valve limit has already
//! cut `s_dot` below 1: `s_dot = 0.5`, `Q_r = 300`, `Q_p = 120` gives
//! `min(0.5, 0.8, 1) = 0.5` and a total of 150 l/min. This implementation uses
//! `s_dot ← min(s_dot, Q_p / Q_r, 1)` (0.4, total 120 l/min). Divisions are
//! guarded: an actuator with no flow imposes no limit, and `Q_r ≈ 0` (rests,
//! segment ends) leaves `s_dot = 1`.
//!
//! # The supply bound
//!
//! `Q_p` is not one configured number but the supply's bound at this
//! cycle's measured load-sensing pressure ([`Supply::bound`]): the smallest
//! of the flow bound (the configured limit or schedule, displacement ×
//! speed: the engine's as the frame reports it, none once it stalled, else
//! the configured speed), a live share (`SupplyLimit`: today a pressure guard or a site
//! supervisor, later an arbiter's per-consumer limit — it arrives the same
//! way and is reported as `share`), the power bound `P·η / p` and the
//! cut-off's destroke. The pressure is the highest load pressure of the
//! chambers the moving actuators feed plus the LS margin: it depends on the
//! load, not on `s_dot`, so at the measured pressure the power bound is a
//! flow bound and Algorithm 1 scales against it unchanged. (A faster motion
//! does not raise the static load pressure; the pressure a faster motion
//! causes shows up in the next cycle's measurement.)
#![deny(missing_docs)]

use flowbound_messages::{
    EngineState, FlowDiagnostics, JointState, MAX_JOINTS, PathProgress, SupplyLimit, Topic,
    VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Boom, ScalingMode};
use flowbound_model::hydraulics::{Actuator, pump_flows};
use flowbound_model::schedule::PumpSchedule;
use flowbound_model::supply::{Supply, SupplyBound};
use flowbound_stage::{
    BuildError, InputFault, Outcome, Stage, StageContext, StateError, StateReader, StateWriter,
};

mod epsilon;
pub mod lookahead;

pub use epsilon::FLOW_EPSILON_M3S;
use lookahead::{Lookahead, speed_bound};

/// The result of Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// The scaling factor, in [0, 1].
    pub s_dot: f64,
    /// Total required flow `Q_r` at `s_dot = 1`, m³/s.
    pub required_total_m3s: f64,
}

/// Algorithm 1 (corrected) for any number of actuators.
///
/// `flows` are the signed pump-side flows at `s_dot = 1` (+ A side, − B side);
/// `a_limits`/`b_limits` the valve-side limits and `pump_limit` the global
/// limit, all m³/s and ≥ 0. Allocation-free, O(n).
pub fn scale(flows: &[f64], a_limits: &[f64], b_limits: &[f64], pump_limit: f64) -> Scaling {
    debug_assert!(flows.len() == a_limits.len() && flows.len() == b_limits.len());
    // The bound starts at +∞ and takes minima, so min(bound, 1) is exactly
    // the printed algorithm's s_dot that starts at 1 (min is exact).
    let (bound, required) = speed_bound(flows, a_limits, b_limits, pump_limit);
    Scaling {
        s_dot: bound.min(1.0).clamp(0.0, 1.0),
        required_total_m3s: required,
    }
}

/// Whether the stage scales (the paper's algorithm) or passes the demand
/// through unchanged (the reference run without the algorithm).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Algorithm 1 sets `s_dot`.
    Scaled,
    /// `s_dot = 1` always; flows are still computed and reported.
    Unscaled,
}

/// A shared pump's grant as the flow stage holds it: in force while the
/// message that brought it is at most `lapse_ticks` old (its link refreshes
/// it every few cycles), 0 otherwise, and 0 before the first.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ShareSlot {
    lapse_ticks: u64,
    /// The grant: its limit, its sequence number, the tick of the message.
    grant: Option<(f64, u64, u64)>,
}

impl ShareSlot {
    /// The grant in force at `tick`: its limit and sequence number.
    fn at(&self, tick: u64) -> (f64, u64) {
        match self.grant {
            Some((limit, seq, t)) if tick.saturating_sub(t) <= self.lapse_ticks => (limit, seq),
            _ => (0.0, 0),
        }
    }
}

/// The flow stage's state and parameters.
#[derive(Debug, Clone)]
pub struct FlowStage {
    joints: usize,
    machine_hash: u64,
    actuators: [Actuator; MAX_JOINTS],
    a_limits: [f64; MAX_JOINTS],
    b_limits: [f64; MAX_JOINTS],
    pump_limit: PumpSchedule,
    supply: Supply,
    dt_s: f64,
    end_s: f64,
    mode: Mode,
    s: f64,
    /// The last good live supply limit (m³/s) and the sequence number of the
    /// last `SupplyLimit` message looked at.
    live_limit: Option<f64>,
    live_seen: u64,
    /// `[pump_share]`: the pump arbiter's grant, apart from any other live
    /// limit (a newer pressure-guard limit must not replace it).
    share: Option<ShareSlot>,
    /// `[scaling] mode = "lookahead"`: the planned curve and its state.
    lookahead: Option<Lookahead>,
    safety_events: u64,
}

impl FlowStage {
    /// A stage at the start of the path.
    pub fn new(boom: &Boom, mode: Mode) -> Self {
        FlowStage {
            joints: boom.joint_count,
            machine_hash: boom.machine_hash,
            actuators: boom.actuators,
            a_limits: boom.valve_a_limit_m3s,
            b_limits: boom.valve_b_limit_m3s,
            pump_limit: boom.pump_limit.clone(),
            supply: boom.supply.clone(),
            dt_s: boom.dt_s,
            end_s: boom.path.end_s(),
            mode,
            s: 0.0,
            live_limit: None,
            live_seen: 0,
            share: None,
            lookahead: None,
            safety_events: 0,
        }
    }

    /// Scales with the look-ahead (`[scaling] mode = "lookahead"`) instead of
    /// Algorithm 1 alone; Algorithm 1 stays the safety bound.
    pub fn with_lookahead(mut self, lookahead: Lookahead) -> Self {
        self.lookahead = Some(lookahead);
        self
    }

    /// Cycles on which the safety bound forced a deceleration beyond
    /// `max_path_accel` (lookahead only).
    pub fn safety_events(&self) -> u64 {
        self.safety_events
    }

    /// The current path parameter.
    pub fn s(&self) -> f64 {
        self.s
    }

    /// The live supply limit in force, m³/s, if one has been received.
    pub fn live_limit(&self) -> Option<f64> {
        self.live_limit
    }

    /// The live limit at `tick`: the latest other live limit and, on a
    /// shared pump, the arbiter's grant in force, the smaller; and the
    /// grant's sequence number (0: none).
    fn live_at(&self, tick: u64) -> (Option<f64>, u64) {
        match &self.share {
            None => (self.live_limit, 0),
            Some(slot) => {
                let (grant, seq) = slot.at(tick);
                (Some(self.live_limit.map_or(grant, |l| l.min(grant))), seq)
            }
        }
    }

    /// The supply bound for `demand`'s tick at pump pressure `p_pa`, and
    /// the flow part of it (the configured schedule's limit lowered by the
    /// live supply limit if one came, `pump_limit_m3s`), m³/s.
    fn supply_at(
        &self,
        demand: &VelocityDemand,
        state: &JointState,
        p_pa: f64,
    ) -> (SupplyBound, f64) {
        let scheduled = self.pump_limit.at(demand.header.tick as f64 * self.dt_s);
        let (live, _) = self.live_at(demand.header.tick);
        let flow = match live {
            Some(live) => scheduled.min(live),
            None => scheduled,
        };
        // The engine's measured speed where the frame reports one.
        let speed = match state.engine_state {
            s if s == EngineState::None as u32 => None,
            s if s == EngineState::Running as u32 => Some(state.engine_speed_rad_s),
            _ => Some(0.0),
        };
        (self.supply.bound(scheduled, live, speed, p_pa), flow)
    }

    /// The cycle of an invalid frame: the path holds where it is (`s_dot =
    /// 0`, zero velocities), so the safe state reaches the valve stage on
    /// time (it commands neutral for the frame's invalid state) and the path
    /// resumes from here, from rest, when the frames are valid again.
    pub fn hold(
        &mut self,
        demand: &VelocityDemand,
        command: &mut VelocityCommand,
        progress: &mut PathProgress,
        diagnostics: &mut FlowDiagnostics,
    ) {
        // The state is invalid: no pressure to bound by; nothing moves.
        let (supply, pump_limit) = self.supply_at(demand, &JointState::default(), 0.0);
        if let Some(la) = self.lookahead.as_mut() {
            la.stopped();
        }
        *command = VelocityCommand {
            header: Default::default(),
            qd_cmd: [0.0; MAX_JOINTS],
            s_dot: 0.0,
            s: demand.s,
        };
        *diagnostics = FlowDiagnostics {
            pump_limit_m3s: pump_limit,
            supply_m3s: supply.limit_m3s,
            supply_bound: supply.kind as u32,
            grant_seq: self.live_at(demand.header.tick).1,
            ..Default::default()
        };
        self.s = demand.s.min(self.end_s);
        *progress = PathProgress {
            header: Default::default(),
            s: self.s,
            s_dot: 0.0,
            complete: (self.s >= self.end_s) as u32,
            reserved: 0,
        };
    }

    /// One cycle: `state` and `demand` of the same tick in, the limited
    /// velocities, the path progress and the flows behind them out (headers
    /// left for the runtime to stamp). The pump limit is the supply bound at
    /// the state's load-sensing pressure (the module's doc): the configured
    /// schedule, the live supply limit and, with `[pump] bound = "supply"`,
    /// the power and the cut-off. Pure apart from the stage's own `s`; no
    /// allocation.
    pub fn compute(
        &mut self,
        state: &JointState,
        demand: &VelocityDemand,
        command: &mut VelocityCommand,
        progress: &mut PathProgress,
        diagnostics: &mut FlowDiagnostics,
    ) {
        let flows = pump_flows(&self.actuators, self.joints, &state.q, &demand.qd_req);
        let pressure = self.supply.ls_pressure_pa(
            &flows,
            &state.pressure_a_pa,
            &state.pressure_b_pa,
            self.joints,
            FLOW_EPSILON_M3S,
        );
        let (supply, flow_limit) = self.supply_at(demand, state, pressure);
        let pump_limit = supply.limit_m3s;
        let mut safety_event = false;
        let (s_dot, required) = match (self.mode, self.lookahead.as_mut()) {
            (Mode::Scaled, Some(la)) => {
                let (bound, required) =
                    speed_bound(&flows, &self.a_limits, &self.b_limits, pump_limit);
                let d = la.decide(demand.s, bound);
                safety_event = d.safety_event;
                (d.s_dot, required)
            }
            (mode, _) => {
                let scaling = scale(&flows, &self.a_limits, &self.b_limits, pump_limit);
                let s_dot = match mode {
                    Mode::Scaled => scaling.s_dot,
                    Mode::Unscaled => 1.0,
                };
                (s_dot, scaling.required_total_m3s)
            }
        };
        self.safety_events += safety_event as u64;
        *command = VelocityCommand {
            header: Default::default(),
            qd_cmd: demand.qd_req.map(|v| v * s_dot),
            s_dot,
            s: demand.s,
        };
        *diagnostics = FlowDiagnostics {
            header: Default::default(),
            flow_req_m3s: flows,
            flow_req_total_m3s: required,
            flow_cmd_total_m3s: required * s_dot,
            pump_limit_m3s: flow_limit,
            s_dot,
            supply_m3s: supply.limit_m3s,
            pump_pressure_pa: pressure,
            pump_power_w: self.supply.shaft_power_w(required * s_dot, pressure),
            safety_event: safety_event as u32,
            supply_bound: supply.kind as u32,
            grant_seq: self.live_at(demand.header.tick).1,
        };
        // Integrate from the s the demand was computed at, so the path advances
        // exactly by what was commanded.
        self.s = (demand.s + s_dot * self.dt_s).min(self.end_s);
        *progress = PathProgress {
            header: Default::default(),
            s: self.s,
            s_dot,
            complete: (self.s >= self.end_s) as u32,
            reserved: 0,
        };
    }

    /// Takes in the latest `SupplyLimit`; the fault if it was unusable (not
    /// finite or negative, or another machine's) and the previous live limit
    /// stays in force.
    fn take_supply_limit(&mut self, latest: &SupplyLimit) -> Option<InputFault> {
        if latest.header.seq == 0 || latest.header.seq == self.live_seen {
            return None;
        }
        self.live_seen = latest.header.seq;
        if !latest.header.is_for(self.machine_hash) {
            Some(InputFault::Mismatched)
        } else if latest.is_finite() && latest.limit_m3s >= 0.0 {
            match (latest.share, &mut self.share) {
                (0, _) => self.live_limit = Some(latest.limit_m3s),
                (_, Some(slot)) => {
                    slot.grant = Some((latest.limit_m3s, latest.grant_seq, latest.header.tick));
                }
                // A share for a stack that shares no pump: not its limit.
                (_, None) => return Some(InputFault::Mismatched),
            }
            None
        } else {
            Some(InputFault::NonFinite)
        }
    }
}

/// Policy: a demand or joint state that is not finite, or a state of another
/// tick than the demand, publishes nothing (the valve stage's deadline then
/// puts the spools to neutral). An invalid (or implausible) state holds the
/// path ([`FlowStage::hold`]): published at once, so the valve stage, which
/// sees the same invalid state, commands neutral in the same period. A live supply limit
/// that is not finite or negative is ignored and counted; the last good one
/// stays in force (it can only ever lower the configured limit).
impl Stage for FlowStage {
    const NAME: &'static str = "flow";
    type Trigger = VelocityDemand;
    type Aux = (JointState, SupplyLimit);
    type Outputs = (VelocityCommand, PathProgress, FlowDiagnostics);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        let mode = if ctx.unscaled {
            Mode::Unscaled
        } else {
            Mode::Scaled
        };
        let mut stage = FlowStage::new(&ctx.boom, mode);
        if let Some(share) = &ctx.config.pump_share {
            // A shared pump: nothing until the arbiter's first grant comes,
            // nothing once grants stop coming.
            stage.share = Some(ShareSlot {
                lapse_ticks: share.timeout_cycles(ctx.config.control.rate_hz),
                grant: None,
            });
        }
        if ctx.config.operator.is_some() {
            // Operator mode: no path to complete; `s` counts the motion's
            // path time (the integral of the scale) and never ends it.
            stage.end_s = f64::INFINITY;
            return Ok(stage);
        }
        let scaling = &ctx.config.scaling;
        if mode == Mode::Unscaled || scaling.mode != ScalingMode::Lookahead {
            return Ok(stage);
        }
        let boom = &ctx.boom;
        let q0 = flowbound_ik::start_pose(boom, &ctx.config.ik)
            .map_err(|e| BuildError(e.to_string()))?;
        // The planner's pump limit: the schedule's minimum (conservative in time).
        let curve = lookahead::limit_curve(
            boom,
            &ctx.config.ik,
            q0,
            boom.pump_limit.min_m3s(),
            boom.dt_s,
        );
        Ok(stage.with_lookahead(Lookahead::new(&curve, boom.dt_s, scaling, boom.dt_s)))
    }

    /// The path parameter, the live limit and the last one looked at, the
    /// safety events so far; on a shared pump the grant in force, with the
    /// look-ahead its previous `s_dot` (whether there is either is the
    /// configuration's: a keyframe of another configuration is the wrong
    /// length, and refused).
    fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.s);
        w.put(&self.live_limit);
        w.put(&self.live_seen);
        w.put(&self.safety_events);
        if let Some(slot) = &self.share {
            w.put(&slot.grant);
        }
        if let Some(la) = &self.lookahead {
            la.save_state(w);
        }
    }

    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.s)?;
        r.into(&mut self.live_limit)?;
        r.into(&mut self.live_seen)?;
        r.into(&mut self.safety_events)?;
        if let Some(slot) = &mut self.share {
            r.into(&mut slot.grant)?;
        }
        if let Some(la) = &mut self.lookahead {
            la.restore_state(r)?;
        }
        Ok(())
    }

    fn step(
        &mut self,
        demand: &VelocityDemand,
        aux: &Self::Aux,
        out: &mut Self::Outputs,
    ) -> Outcome {
        let (state, supply) = aux;
        let supply_fault = self.take_supply_limit(supply);
        if !demand.header.is_for(self.machine_hash) || !state.header.is_for(self.machine_hash) {
            return Outcome::Drop(InputFault::Mismatched);
        }
        if !demand.is_finite() || !state.is_finite() {
            return Outcome::Drop(InputFault::NonFinite);
        }
        if state.header.tick != demand.header.tick {
            return Outcome::Drop(InputFault::OutOfStep);
        }
        let (command, progress, diagnostics) = out;
        if state.valid == 0 {
            self.hold(demand, command, progress, diagnostics);
            return Outcome::Fallback(demand.header, InputFault::Invalid);
        }
        self.compute(state, demand, command, progress, diagnostics);
        match supply_fault {
            None => Outcome::Publish(demand.header),
            Some(fault) => Outcome::PublishDespite(demand.header, fault),
        }
    }
}

/// The tests' faults: an infinite joint-velocity command (control), a NaN
/// required flow in the diagnostics (telemetry only).
impl flowbound_stage::fault::Corruptible for FlowStage {
    fn corrupt(kind: flowbound_stage::fault::FaultKind, out: &mut Self::Outputs) {
        match kind {
            flowbound_stage::fault::FaultKind::Control => out.0.qd_cmd[1] = f64::INFINITY,
            flowbound_stage::fault::FaultKind::Telemetry => out.2.flow_req_m3s[1] = f64::NAN,
            // Input faults are the sensing stage's.
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::units::{lpm_to_m3s, m3s_to_lpm};
    use rand::{Rng, SeedableRng};

    #[test]
    fn paper_counter_example() {
        // One valve halves s_dot; the total demand is 300 l/min against 120.
        let flows = [lpm_to_m3s(200.0), lpm_to_m3s(100.0)];
        let a = [lpm_to_m3s(100.0), lpm_to_m3s(500.0)];
        let b = [lpm_to_m3s(500.0); 2];
        let qp = lpm_to_m3s(120.0);
        let qr = lpm_to_m3s(300.0);
        // The printed last step:
        let valve_s: f64 = 0.5;
        let printed = valve_s.min(qp / (valve_s * qr)).min(1.0);
        assert!(
            (m3s_to_lpm(printed * qr) - 150.0).abs() < 1e-9,
            "the paper's form exceeds Q_p"
        );
        // Ours:
        let ours = scale(&flows, &a, &b, qp);
        assert!((ours.s_dot - 0.4).abs() < 1e-12);
        assert!((m3s_to_lpm(ours.s_dot * ours.required_total_m3s) - 120.0).abs() < 1e-9);
    }

    #[test]
    fn no_flow_means_full_speed() {
        let s = scale(&[0.0, 0.0, 1e-14], &[1.0; 3], &[1.0; 3], 0.0);
        assert_eq!(s.s_dot, 1.0);
        let s = scale(&[], &[], &[], 1.0);
        assert_eq!(s.s_dot, 1.0);
    }

    #[test]
    fn b_side_limit_applies_to_retraction() {
        let s = scale(&[-2.0e-3], &[10.0], &[1.0e-3], 1.0);
        assert!((s.s_dot - 0.5).abs() < 1e-12);
        let s = scale(&[2.0e-3], &[10.0], &[1.0e-3], 1.0);
        assert_eq!(s.s_dot, 1.0);
    }

    /// The property of design.md: after scaling every valve side is within its
    /// limit, the total within Q_p, s_dot ∈ [0, 1], and s_dot is maximal.
    #[test]
    fn property_limits_hold_and_scaling_is_maximal() {
        let boom = flowbound_model::Config::embedded_default().boom();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let rel = 1e-9;
        for case in 0..100_000 {
            let q: [f64; MAX_JOINTS] = std::array::from_fn(|i| {
                if i < boom.joint_count {
                    rng.random_range(boom.q_min[i]..boom.q_max[i])
                } else {
                    0.0
                }
            });
            let qd: [f64; MAX_JOINTS] = std::array::from_fn(|_| {
                if rng.random_bool(0.1) {
                    0.0
                } else {
                    rng.random_range(-1.0..1.0)
                }
            });
            let a: [f64; MAX_JOINTS] =
                std::array::from_fn(|_| lpm_to_m3s(rng.random_range(0.0..200.0)));
            let b: [f64; MAX_JOINTS] =
                std::array::from_fn(|_| lpm_to_m3s(rng.random_range(0.0..200.0)));
            let qp = lpm_to_m3s(rng.random_range(0.0..300.0));
            let flows = pump_flows(&boom.actuators, boom.joint_count, &q, &qd);
            let s = scale(&flows, &a, &b, qp);
            assert!((0.0..=1.0).contains(&s.s_dot), "case {case}");
            let mut tight = s.s_dot == 1.0;
            let mut total = 0.0;
            for i in 0..MAX_JOINTS {
                let limit = if flows[i] > 0.0 { a[i] } else { b[i] };
                let scaled = (flows[i] * s.s_dot).abs();
                total += scaled;
                if flows[i].abs() > FLOW_EPSILON_M3S {
                    assert!(
                        scaled <= limit * (1.0 + rel) + 1e-15,
                        "case {case}: valve {i} {scaled} > {limit}"
                    );
                    tight |= (scaled - limit).abs() <= limit * rel + 1e-15;
                }
            }
            assert!(
                total <= qp * (1.0 + rel) + 1e-15,
                "case {case}: total {total} > {qp}"
            );
            if s.required_total_m3s > FLOW_EPSILON_M3S {
                tight |= (total - qp).abs() <= qp * rel + 1e-15;
            }
            assert!(tight, "case {case}: s_dot {} is not maximal", s.s_dot);
        }
    }

    #[test]
    fn step_integrates_s_and_clamps_at_the_end() {
        let boom = flowbound_model::Config::embedded_default().boom();
        let mut stage = FlowStage::new(&boom, Mode::Scaled);
        let state = JointState {
            q: boom.q_home,
            ..Default::default()
        };
        let mut demand = VelocityDemand {
            qd_req: lift(0.5),
            s: 1.0,
            ..Default::default()
        };
        let (mut cmd, mut prog) = (VelocityCommand::default(), PathProgress::default());
        let mut diag = FlowDiagnostics::default();
        stage.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        assert!(cmd.s_dot < 1.0);
        assert!(diag.flow_cmd_total_m3s <= boom.pump_limit.at(0.0) * (1.0 + 1e-12));
        assert!((prog.s - (1.0 + cmd.s_dot * boom.dt_s)).abs() < 1e-15);
        assert_eq!(cmd.qd_cmd[1], 0.5 * cmd.s_dot);
        demand.s = boom.path.end_s();
        demand.qd_req = [0.0; MAX_JOINTS];
        stage.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        assert_eq!(prog.s, boom.path.end_s());
        assert_eq!(prog.complete, 1);
        let mut unscaled = FlowStage::new(&boom, Mode::Unscaled);
        demand.qd_req = lift(0.5);
        unscaled.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        assert_eq!(cmd.s_dot, 1.0);
    }

    /// The lift joint alone at `qd`, rad/s.
    fn lift(qd: f64) -> [f64; MAX_JOINTS] {
        flowbound_model::per_joint(&[0.0, qd], 0.0)
    }

    /// A stage on the X88 with a 30 kW drive (η 0.85), a cut-off at
    /// 200 bar, and the lift loaded to `lift_bar` on its A side.
    fn supplied(lift_bar: f64) -> (FlowStage, JointState, VelocityDemand) {
        use flowbound_model::supply::Cutoff;
        use flowbound_model::units::bar_to_pa;
        let mut boom = flowbound_model::Config::embedded_default().boom();
        boom.supply.drive_power_w = Some(30e3);
        boom.supply.efficiency = 0.85;
        boom.supply.cutoff = Some(Cutoff {
            cutoff_pa: bar_to_pa(200.0),
            band_pa: bar_to_pa(10.0),
        });
        let stage = FlowStage::new(&boom, Mode::Scaled);
        let mut state = JointState {
            q: boom.q_home,
            ..Default::default()
        };
        state.pressure_a_pa[1] = bar_to_pa(lift_bar);
        state.pressure_b_pa[1] = bar_to_pa(5.0);
        let demand = VelocityDemand {
            qd_req: lift(0.5),
            s: 1.0,
            ..Default::default()
        };
        (stage, state, demand)
    }

    #[test]
    fn the_power_bound_keeps_flow_times_pressure_within_the_drives_power() {
        use flowbound_model::supply::BoundKind;
        let (mut stage, state, demand) = supplied(150.0);
        let (mut cmd, mut prog) = (VelocityCommand::default(), PathProgress::default());
        let mut diag = FlowDiagnostics::default();
        stage.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        // 150 bar + the 20 bar margin: 30 kW · 0.85 / 170 bar = 90 l/min.
        assert_eq!(diag.pump_pressure_pa, 170e5);
        assert_eq!(diag.supply_bound, BoundKind::Power as u32);
        assert!((m3s_to_lpm(diag.supply_m3s) - 90.0).abs() < 1e-9);
        assert!(cmd.s_dot > 0.0 && cmd.s_dot < 1.0);
        assert!(diag.flow_cmd_total_m3s * diag.pump_pressure_pa <= 30e3 * 0.85 * (1.0 + 1e-12));
        assert!(diag.pump_power_w <= 30e3 * (1.0 + 1e-12));
        // The configured limit is still reported as the flow part.
        assert_eq!(diag.pump_limit_m3s, lpm_to_m3s(120.0));
        // Lowering the boom feeds the B side at 5 bar: the flow bound.
        let down = VelocityDemand {
            qd_req: lift(-0.5),
            ..demand
        };
        stage.compute(&state, &down, &mut cmd, &mut prog, &mut diag);
        assert_eq!(diag.pump_pressure_pa, 25e5);
        assert_eq!(diag.supply_bound, BoundKind::Flow as u32);
        // The flow-only bound: power reported, not enforced.
        let (mut flow_only, state, demand) = supplied(150.0);
        flow_only.supply.mode = flowbound_model::supply::BoundMode::Flow;
        flow_only.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        assert_eq!(diag.supply_bound, BoundKind::Flow as u32);
        assert!(diag.pump_power_w > 30e3, "{}", diag.pump_power_w);
    }

    #[test]
    fn at_the_cut_off_nothing_moves() {
        use flowbound_model::supply::BoundKind;
        // 185 bar + 20 = 205 bar, above the 200 bar cut-off.
        let (mut stage, state, demand) = supplied(185.0);
        let (mut cmd, mut prog) = (VelocityCommand::default(), PathProgress::default());
        let mut diag = FlowDiagnostics::default();
        stage.compute(&state, &demand, &mut cmd, &mut prog, &mut diag);
        assert_eq!(diag.supply_bound, BoundKind::Pressure as u32);
        assert_eq!(
            (diag.supply_m3s, cmd.s_dot, diag.flow_cmd_total_m3s),
            (0.0, 0.0, 0.0)
        );
        assert_eq!(cmd.qd_cmd, [0.0; MAX_JOINTS]);
        assert_eq!(prog.s, demand.s);
    }

    fn policy_inputs() -> (FlowStage, VelocityDemand, JointState) {
        let boom = flowbound_model::Config::embedded_default().boom();
        let stage = FlowStage::new(&boom, Mode::Scaled);
        let header = flowbound_messages::Header {
            seq: 1,
            tick: 5,
            machine_hash: boom.machine_hash,
            ..Default::default()
        };
        let state = JointState {
            header,
            q: boom.q_home,
            valid: 1,
            ..Default::default()
        };
        let demand = VelocityDemand {
            header,
            qd_req: lift(0.5),
            s: 1.0,
            ..Default::default()
        };
        (stage, demand, state)
    }

    #[test]
    fn policy_drops_bad_and_mismatched_inputs_and_holds_on_invalid_ones() {
        let (mut stage, mut demand, mut state) = policy_inputs();
        let mut out = Default::default();
        let supply = SupplyLimit::default();
        assert_eq!(
            stage.step(&demand, &(state, supply), &mut out),
            Outcome::Publish(demand.header)
        );
        demand.qd_req[0] = f64::NAN;
        assert_eq!(
            stage.step(&demand, &(state, supply), &mut out),
            Outcome::Drop(InputFault::NonFinite)
        );
        demand.qd_req[0] = 0.0;
        state.valid = 0;
        // An invalid frame holds the path: nothing moves, s stays.
        assert_eq!(
            stage.step(&demand, &(state, supply), &mut out),
            Outcome::Fallback(demand.header, InputFault::Invalid)
        );
        assert_eq!((out.0.qd_cmd, out.0.s_dot), ([0.0; MAX_JOINTS], 0.0));
        assert_eq!((out.1.s, out.1.s_dot), (demand.s, 0.0));
        state.valid = 1;
        state.header.tick = 4;
        assert_eq!(
            stage.step(&demand, &(state, supply), &mut out),
            Outcome::Drop(InputFault::OutOfStep)
        );
        // Of another machine.
        state.header.tick = 5;
        demand.header.machine_hash ^= 1;
        assert_eq!(
            stage.step(&demand, &(state, supply), &mut out),
            Outcome::Drop(InputFault::Mismatched)
        );
    }

    /// A shared pump: nothing before the first grant; the grant kept apart
    /// from another live limit (a newer one does not replace it, the
    /// smaller is enforced); acknowledged; 0 once it is not refreshed.
    #[test]
    fn a_pump_share_is_its_own_limit_and_lapses() {
        let (mut stage, mut demand, mut state) = policy_inputs();
        stage.share = Some(ShareSlot {
            lapse_ticks: 3,
            grant: None,
        });
        let mut out: <FlowStage as Stage>::Outputs = Default::default();
        let configured = stage.pump_limit.at(0.0);
        let machine = stage.machine_hash;
        let limit = |seq, tick, limit_m3s, share, grant_seq| SupplyLimit {
            header: flowbound_messages::Header {
                seq,
                tick,
                machine_hash: machine,
                ..Default::default()
            },
            limit_m3s,
            grant_seq,
            share,
            reserved: 0,
        };
        let mut at = |tick: u64, l: SupplyLimit, out: &mut <FlowStage as Stage>::Outputs| {
            demand.header.tick = tick;
            state.header.tick = tick;
            stage.step(&demand, &(state, l), out);
        };
        at(5, SupplyLimit::default(), &mut out);
        assert_eq!((out.2.pump_limit_m3s, out.2.flow_cmd_total_m3s), (0.0, 0.0));
        at(6, limit(1, 6, configured / 2.0, 1, 11), &mut out);
        assert_eq!(
            (out.2.pump_limit_m3s, out.2.grant_seq),
            (configured / 2.0, 11)
        );
        // A pressure guard's newer, higher limit: the grant still binds.
        at(7, limit(2, 7, configured, 0, 0), &mut out);
        assert_eq!(
            (out.2.pump_limit_m3s, out.2.grant_seq),
            (configured / 2.0, 11)
        );
        // And a lower one binds in turn.
        at(8, limit(3, 8, configured / 8.0, 0, 0), &mut out);
        assert_eq!(out.2.pump_limit_m3s, configured / 8.0);
        // The grant's message 3 ticks old still holds; 4: lapsed to 0.
        at(9, limit(3, 8, configured / 8.0, 0, 0), &mut out);
        assert_eq!(out.2.grant_seq, 11);
        at(10, limit(3, 8, configured / 8.0, 0, 0), &mut out);
        assert_eq!((out.2.pump_limit_m3s, out.2.grant_seq), (0.0, 0));
        assert_eq!(out.2.flow_cmd_total_m3s, 0.0);
        // A share on a stack that shares no pump is refused.
        stage.share = None;
        demand.header.tick = 11;
        state.header.tick = 11;
        assert_eq!(
            stage.step(&demand, &(state, limit(4, 11, 0.0, 1, 12)), &mut out),
            Outcome::PublishDespite(demand.header, InputFault::Mismatched)
        );
    }

    #[test]
    fn live_supply_limit_lowers_never_raises_and_bad_ones_are_ignored() {
        let (mut stage, demand, state) = policy_inputs();
        let mut out: <FlowStage as Stage>::Outputs = Default::default();
        let configured = stage.pump_limit.at(0.0);
        let machine = stage.machine_hash;
        let header = |seq| flowbound_messages::Header {
            seq,
            machine_hash: machine,
            ..Default::default()
        };
        // Lower: enforced.
        let low = SupplyLimit {
            header: header(1),
            limit_m3s: configured / 4.0,
            grant_seq: 0,
            share: 0,
            reserved: 0,
        };
        stage.step(&demand, &(state, low), &mut out);
        assert_eq!(out.2.pump_limit_m3s, configured / 4.0);
        assert!(out.2.flow_cmd_total_m3s <= configured / 4.0 * (1.0 + 1e-12));
        // Higher than the schedule: the schedule stays.
        let high = SupplyLimit {
            header: header(2),
            limit_m3s: configured * 3.0,
            grant_seq: 0,
            share: 0,
            reserved: 0,
        };
        stage.step(&demand, &(state, high), &mut out);
        assert_eq!(out.2.pump_limit_m3s, configured);
        // NaN: ignored, counted, the last good one (the high one) stays.
        let nan = SupplyLimit {
            header: header(3),
            limit_m3s: f64::NAN,
            grant_seq: 0,
            share: 0,
            reserved: 0,
        };
        assert_eq!(
            stage.step(&demand, &(state, nan), &mut out),
            Outcome::PublishDespite(demand.header, InputFault::NonFinite)
        );
        assert_eq!(out.2.pump_limit_m3s, configured);
        assert!(out.0.is_finite());
        let neg = SupplyLimit {
            header: header(4),
            limit_m3s: -1.0,
            grant_seq: 0,
            share: 0,
            reserved: 0,
        };
        assert!(matches!(
            stage.step(&demand, &(state, neg), &mut out),
            Outcome::PublishDespite(..)
        ));
        // Another machine's: ignored, counted as mismatched.
        let foreign = SupplyLimit {
            header: flowbound_messages::Header {
                machine_hash: machine ^ 1,
                ..header(5)
            },
            limit_m3s: configured / 8.0,
            grant_seq: 0,
            share: 0,
            reserved: 0,
        };
        assert_eq!(
            stage.step(&demand, &(state, foreign), &mut out),
            Outcome::PublishDespite(demand.header, InputFault::Mismatched)
        );
        assert_eq!(out.2.pump_limit_m3s, configured);
    }
}
