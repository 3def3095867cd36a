//! The valve stage: P control plus velocity feed-forward with dead-zone
//! inversion, from limited joint velocities to spool commands in [−1, 1].
//!
//! Per joint, the reference position is the integral of the commanded joint
//! velocity (held within a band around the measurement, so it cannot wind up
//! while the boom is starved of flow). The velocity asked of the actuator is
//! the command plus `K_p` times the position error; its pump-side flow over
//! the valve section's maximum flow for that direction is the normalized
//! feed-forward, which the dead-zone inversion maps past the spool's
//! dead-zone. The result is saturated to [−1, 1].
//!
//! The spools lag their commands (a first-order lag of about 80 ms on the
//! X88), so the feed-forward leads: it adds `lead_time_s` times the rate of
//! the velocity command, that rate low-passed over `lead_filter_s` so the
//! quantized state's noise is not amplified unfiltered. Set to the spools'
//! time constant, it halves the tracking error, and makes going faster
//! (look-ahead scaling above 1) cost no accuracy.
//!
//! Its input policy (the [`Stage`] implementation, run by every deployment
//! and by the offline simulation): if an input is missing, late, of another
//! tick or not finite, it publishes [`ValveCommand::neutral`], and again every
//! period until good inputs return; after `command_timeout_periods` neutral
//! periods in a row it also forgets its joint reference. It never produces a
//! command from a bad input, and sends neutral once more when the run stops.
#![deny(missing_docs)]

use flowbound_messages::{Header, JointState, MAX_JOINTS, Topic, ValveCommand, VelocityCommand};
use flowbound_model::config::{Boom, ValveControlConfig};
use flowbound_model::hydraulics::Actuator;
use flowbound_model::units::deg_to_rad;
use flowbound_stage::{
    BuildError, InputFault, Outcome, Stage, StageContext, StateError, StateReader, StateWriter,
};

/// Dead-zone inversion: maps a normalized flow demand `u ∈ [−1, 1]` to the
/// spool command that produces it through a valve with dead-zone `dz`.
///
/// Above `blend` the map is `sign(u)·(dz + (1 − dz)|u|)`; below it the command
/// falls linearly to 0 so that a joint at rest does not chatter across the
/// dead-zone. Output saturated to [−1, 1].
pub fn invert_dead_zone(u: f64, dead_zone: f64, blend: f64) -> f64 {
    let m = u.abs();
    let out = if m >= blend {
        dead_zone + (1.0 - dead_zone) * m
    } else {
        m / blend * (dead_zone + (1.0 - dead_zone) * blend)
    };
    (out * u.signum()).clamp(-1.0, 1.0)
}

/// The valve stage.
#[derive(Debug, Clone)]
pub struct ValveStage {
    joints: usize,
    machine_hash: u64,
    actuators: [Actuator; MAX_JOINTS],
    a_limits: [f64; MAX_JOINTS],
    b_limits: [f64; MAX_JOINTS],
    dead_zone: f64,
    dt_s: f64,
    gain: f64,
    max_error: f64,
    blend: f64,
    lead_s: f64,
    lead_alpha: f64,
    /// The last command and the filtered rate of the command, for the lead.
    qd_prev: Option<[f64; MAX_JOINTS]>,
    qd_rate: [f64; MAX_JOINTS],
    q_ref: Option<[f64; MAX_JOINTS]>,
    /// Neutral periods in a row, and after how many the reference is reset.
    consecutive_neutral: u64,
    reset_after: u64,
    /// The header of the last output, for the final neutral command.
    last_source: Header,
}

impl ValveStage {
    /// A stage for `boom` with the `[valve_control]` gains and the valves' dead-zone.
    pub fn new(boom: &Boom, control: &ValveControlConfig, dead_zone: f64) -> Self {
        ValveStage {
            joints: boom.joint_count,
            machine_hash: boom.machine_hash,
            actuators: boom.actuators,
            a_limits: boom.valve_a_limit_m3s,
            b_limits: boom.valve_b_limit_m3s,
            dead_zone,
            dt_s: boom.dt_s,
            gain: control.position_gain_per_s,
            max_error: deg_to_rad(control.max_position_error_deg),
            blend: control.dead_zone_blend,
            lead_s: control.lead_time_s,
            lead_alpha: 1.0 - (-boom.dt_s / control.lead_filter_s).exp(),
            qd_prev: None,
            qd_rate: [0.0; MAX_JOINTS],
            q_ref: None,
            consecutive_neutral: 0,
            reset_after: 2,
            last_source: Header::default(),
        }
    }

    /// Forget the joint reference after this many neutral periods in a row
    /// (`[stack] command_timeout_periods`: as long as the plant's watchdog).
    pub fn with_reset_after(mut self, periods: u64) -> Self {
        self.reset_after = periods.max(1);
        self
    }

    /// Forgets the joint reference; the next valid cycle starts from the
    /// measured pose. Called whenever the stage went neutral.
    pub fn reset(&mut self) {
        self.q_ref = None;
        self.qd_prev = None;
        self.qd_rate = [0.0; MAX_JOINTS];
    }

    /// One cycle: the joint state and velocity command of the same tick in,
    /// spool commands out (the header left for the runtime to stamp). No
    /// allocation.
    pub fn compute(
        &mut self,
        state: &JointState,
        command: &VelocityCommand,
        out: &mut ValveCommand,
    ) {
        let q_ref = self.q_ref.get_or_insert(state.q);
        let qd_prev = self.qd_prev.get_or_insert(command.qd_cmd);
        let mut spool = [0.0; MAX_JOINTS];
        for i in 0..self.joints {
            let q = state.q[i];
            let rate = (command.qd_cmd[i] - qd_prev[i]) / self.dt_s;
            self.qd_rate[i] += self.lead_alpha * (rate - self.qd_rate[i]);
            qd_prev[i] = command.qd_cmd[i];
            let qd = command.qd_cmd[i] + self.lead_s * self.qd_rate[i] + self.gain * (q_ref[i] - q);
            let flow = self.actuators[i].pump_flow(q, qd);
            let max_flow = if flow >= 0.0 {
                self.a_limits[i]
            } else {
                self.b_limits[i]
            };
            spool[i] = invert_dead_zone(flow / max_flow, self.dead_zone, self.blend);
            // Advance the reference over the coming period; keep it near the
            // measurement so a starved joint does not wind it up.
            q_ref[i] = (q_ref[i] + command.qd_cmd[i] * self.dt_s)
                .clamp(q - self.max_error, q + self.max_error);
        }
        *out = ValveCommand {
            header: Header::default(),
            spool,
            valid: 1,
            cause: 0,
        };
    }
}

impl ValveStage {
    /// The safe state: neutral spools for `source`'s tick. A short gap keeps
    /// the joint reference (its band bounds it anyway), so a late message the
    /// plant still received in time changes nothing; an outage as long as the
    /// plant's watchdog restarts from the measured pose.
    fn neutral(&mut self, source: Header, fault: InputFault, out: &mut ValveCommand) -> Outcome {
        self.consecutive_neutral += 1;
        if self.consecutive_neutral >= self.reset_after {
            self.reset();
        }
        // A decision on this tick's frame reaches the valves at once; a
        // missing or late input is the chain's miss, the clock's to count.
        let cause = match fault {
            InputFault::NonFinite | InputFault::Invalid | InputFault::Implausible => {
                flowbound_messages::NEUTRAL_DECIDED
            }
            InputFault::Missing
            | InputFault::Stale
            | InputFault::Mismatched
            | InputFault::OutOfStep => flowbound_messages::NEUTRAL_LATE,
        };
        *out = ValveCommand::neutral_for(Header::default(), cause);
        self.last_source = source;
        Outcome::Fallback(source, fault)
    }
}

impl Stage for ValveStage {
    const NAME: &'static str = "valve";
    type Trigger = VelocityCommand;
    type Aux = (JointState,);
    type Outputs = (ValveCommand,);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        let c = &ctx.config;
        Ok(
            ValveStage::new(&ctx.boom, &c.valve_control, c.valves.dead_zone)
                .with_reset_after(ctx.command_timeout_periods as u64),
        )
    }

    /// The lead's last command and filtered rate, the joint reference, the
    /// neutral periods in a row and the header the final neutral answers.
    fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.qd_prev);
        w.put(&self.qd_rate);
        w.put(&self.q_ref);
        w.put(&self.consecutive_neutral);
        w.put(&self.last_source);
    }

    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.qd_prev)?;
        r.into(&mut self.qd_rate)?;
        r.into(&mut self.q_ref)?;
        r.into(&mut self.consecutive_neutral)?;
        r.into(&mut self.last_source)
    }

    fn step(
        &mut self,
        cmd: &VelocityCommand,
        aux: &(JointState,),
        out: &mut (ValveCommand,),
    ) -> Outcome {
        let state = &aux.0;
        if !cmd.header.is_for(self.machine_hash) || !state.header.is_for(self.machine_hash) {
            return self.neutral(cmd.header, InputFault::Mismatched, &mut out.0);
        }
        if !cmd.is_finite() || !state.is_finite() {
            return self.neutral(cmd.header, InputFault::NonFinite, &mut out.0);
        }
        if state.valid == 0 {
            return self.neutral(cmd.header, InputFault::Invalid, &mut out.0);
        }
        if state.header.tick != cmd.header.tick {
            return self.neutral(cmd.header, InputFault::OutOfStep, &mut out.0);
        }
        self.compute(state, cmd, &mut out.0);
        if !out.0.is_finite() {
            // Never reached with finite inputs; a last guard before the valves.
            return self.neutral(cmd.header, InputFault::NonFinite, &mut out.0);
        }
        self.consecutive_neutral = 0;
        self.last_source = cmd.header;
        Outcome::Publish(cmd.header)
    }

    fn on_missing(&mut self, aux: &(JointState,), out: &mut (ValveCommand,)) -> Outcome {
        self.neutral(aux.0.header, InputFault::Missing, &mut out.0)
    }

    fn on_stop(&mut self, out: &mut (ValveCommand,)) -> Option<Header> {
        out.0 = ValveCommand::neutral(Header::default());
        Some(self.last_source)
    }
}

/// The tests' fault: a NaN spool position (control), which the clock must
/// refuse to apply; the valve has no telemetry-only output.
impl flowbound_stage::fault::Corruptible for ValveStage {
    fn corrupt(kind: flowbound_stage::fault::FaultKind, out: &mut (ValveCommand,)) {
        if kind == flowbound_stage::fault::FaultKind::Control {
            out.0.spool[1] = f64::NAN;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::Config;

    #[test]
    fn dead_zone_inversion_is_continuous_and_saturated() {
        let (dz, b) = (0.3, 0.02);
        assert_eq!(invert_dead_zone(0.0, dz, b), 0.0);
        assert!((invert_dead_zone(0.5, dz, b) - 0.65).abs() < 1e-12);
        assert!((invert_dead_zone(-0.5, dz, b) + 0.65).abs() < 1e-12);
        assert_eq!(invert_dead_zone(3.0, dz, b), 1.0);
        assert_eq!(invert_dead_zone(-3.0, dz, b), -1.0);
        let below = invert_dead_zone(b - 1e-12, dz, b);
        let above = invert_dead_zone(b, dz, b);
        assert!((below - above).abs() < 1e-9);
        // Through the plant's dead-zone the inversion gives back the demand.
        for u in [0.05, 0.3, 0.77, 1.0] {
            let cmd = invert_dead_zone(u, dz, b);
            let opening = (cmd - dz) / (1.0 - dz);
            assert!((opening - u).abs() < 1e-12);
        }
    }

    #[test]
    fn feed_forward_matches_the_valve_and_stays_bounded() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let mut stage = ValveStage::new(&boom, &c.valve_control, c.valves.dead_zone);
        let state = JointState {
            q: boom.q_home,
            valid: 1,
            ..Default::default()
        };
        // Lift up at a speed needing half its A-side valve flow.
        let per_rad = boom.actuators[1].pump_flow(boom.q_home[1], 1.0);
        let qd = 0.5 * boom.valve_a_limit_m3s[1] / per_rad;
        let cmd = VelocityCommand {
            qd_cmd: flowbound_model::per_joint(&[0.0, qd], 0.0),
            ..Default::default()
        };
        let mut out = ValveCommand::default();
        stage.compute(&state, &cmd, &mut out);
        assert!(
            (out.spool[1] - (0.3 + 0.7 * 0.5)).abs() < 1e-9,
            "{:?}",
            out.spool
        );
        assert_eq!(out.spool[0], 0.0);
        assert_eq!(out.valid, 1);
        // Huge demands saturate.
        let cmd = VelocityCommand {
            qd_cmd: flowbound_model::per_joint(&[5.0, -5.0, 5.0, -5.0], 0.0),
            ..Default::default()
        };
        stage.compute(&state, &cmd, &mut out);
        assert!(out.spool.iter().all(|s| s.abs() <= 1.0));
        assert_eq!(out.spool[0], 1.0);
        assert_eq!(out.spool[1], -1.0);
        // A slot the machine does not have stays closed, whatever it is sent.
        let mut cmd = VelocityCommand::default();
        cmd.qd_cmd[boom.joint_count] = 5.0;
        stage.compute(&state, &cmd, &mut out);
        assert_eq!(out.spool[boom.joint_count], 0.0);
    }

    #[test]
    fn the_lead_adds_the_filtered_rate_of_the_command() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let control = |lead_time_s| ValveControlConfig {
            lead_time_s,
            position_gain_per_s: 0.0,
            ..c.valve_control.clone()
        };
        let (lead, accel) = (0.08, 0.05);
        let mut with_lead = ValveStage::new(&boom, &control(lead), c.valves.dead_zone);
        let mut plain = ValveStage::new(&boom, &control(0.0), c.valves.dead_zone);
        let state = JointState {
            q: boom.q_home,
            valid: 1,
            ..Default::default()
        };
        let (mut a, mut b) = (ValveCommand::default(), ValveCommand::default());
        // A lift command ramping at `accel` rad/s²: once the rate filter has
        // settled (10 time constants), the lead adds `lead · accel`.
        for k in 0..1000 {
            let qd = accel * k as f64 * boom.dt_s;
            let mut cmd = VelocityCommand::default();
            cmd.qd_cmd[1] = qd;
            with_lead.compute(&state, &cmd, &mut a);
            cmd.qd_cmd[1] = qd + lead * accel;
            plain.compute(&state, &cmd, &mut b);
        }
        assert!((a.spool[1] - b.spool[1]).abs() < 1e-6, "{a:?} vs {b:?}");
        // A constant command has no rate: no lead.
        let mut cmd = VelocityCommand::default();
        cmd.qd_cmd[1] = 0.05;
        let mut steady = ValveStage::new(&boom, &control(lead), c.valves.dead_zone);
        let mut reference = ValveStage::new(&boom, &control(0.0), c.valves.dead_zone);
        for _ in 0..10 {
            steady.compute(&state, &cmd, &mut a);
            reference.compute(&state, &cmd, &mut b);
            assert_eq!(a.spool, b.spool);
        }
    }

    #[test]
    fn position_error_is_corrected_and_bounded() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let mut stage = ValveStage::new(&boom, &c.valve_control, c.valves.dead_zone);
        let mut state = JointState {
            q: boom.q_home,
            valid: 1,
            ..Default::default()
        };
        let cmd = VelocityCommand::default();
        let mut out = ValveCommand::default();
        stage.compute(&state, &cmd, &mut out);
        // The boom sagged by 0.01 rad on the lift: the stage pushes it back up.
        state.q[1] -= 0.01;
        stage.compute(&state, &cmd, &mut out);
        assert!(out.spool[1] > 0.0);
        // After a reset the reference is the new pose: no correction.
        stage.reset();
        stage.compute(&state, &cmd, &mut out);
        assert_eq!(out.spool[1], 0.0);
    }
}

#[cfg(test)]
mod policy_tests {
    use super::*;
    use flowbound_model::Config;

    fn setup() -> (ValveStage, VelocityCommand, JointState) {
        let c = Config::embedded_default();
        let boom = c.boom();
        let stage = ValveStage::build(&StageContext::new(c)).unwrap();
        let header = Header {
            seq: 1,
            tick: 7,
            machine_hash: boom.machine_hash,
            ..Default::default()
        };
        let state = JointState {
            header,
            q: boom.q_home,
            valid: 1,
            ..Default::default()
        };
        let cmd = VelocityCommand {
            header,
            qd_cmd: flowbound_model::per_joint(&[0.0, 0.2, -0.1, 0.0], 0.0),
            s_dot: 1.0,
            s: 1.0,
        };
        (stage, cmd, state)
    }

    fn is_neutral(v: &ValveCommand) -> bool {
        v.valid == 0 && v.spool == [0.0; MAX_JOINTS]
    }

    #[test]
    fn good_inputs_command_the_spools() {
        let (mut stage, cmd, state) = setup();
        let mut out = Default::default();
        assert_eq!(
            stage.step(&cmd, &(state,), &mut out),
            Outcome::Publish(cmd.header)
        );
        assert_eq!(out.0.valid, 1);
        assert!(out.0.spool[1] != 0.0);
    }

    #[test]
    fn every_bad_input_gives_neutral() {
        let (mut stage, cmd, state) = setup();
        let mut out = Default::default();
        let mut nan = cmd;
        nan.qd_cmd[2] = f64::NAN;
        assert_eq!(
            stage.step(&nan, &(state,), &mut out),
            Outcome::Fallback(nan.header, InputFault::NonFinite)
        );
        assert!(is_neutral(&out.0));
        let mut inf_state = state;
        inf_state.q[0] = f64::INFINITY;
        assert!(matches!(
            stage.step(&cmd, &(inf_state,), &mut out),
            Outcome::Fallback(_, InputFault::NonFinite)
        ));
        assert!(is_neutral(&out.0));
        let mut other_tick = state;
        other_tick.header.tick = 6;
        assert!(matches!(
            stage.step(&cmd, &(other_tick,), &mut out),
            Outcome::Fallback(_, InputFault::OutOfStep)
        ));
        assert!(is_neutral(&out.0));
        let mut other_machine = cmd;
        other_machine.header.machine_hash ^= 1;
        assert!(matches!(
            stage.step(&other_machine, &(state,), &mut out),
            Outcome::Fallback(_, InputFault::Mismatched)
        ));
        assert!(is_neutral(&out.0));
        assert!(matches!(
            stage.on_missing(&(state,), &mut out),
            Outcome::Fallback(_, InputFault::Missing)
        ));
        assert!(is_neutral(&out.0));
        assert!(stage.on_stop(&mut out).is_some());
        assert!(is_neutral(&out.0));
    }

    #[test]
    fn a_long_outage_resets_the_reference() {
        let (mut stage, cmd, state) = setup();
        let mut out = Default::default();
        stage.step(&cmd, &(state,), &mut out);
        assert!(stage.q_ref.is_some());
        stage.on_missing(&(state,), &mut out);
        assert!(
            stage.q_ref.is_some(),
            "one missed period keeps the reference"
        );
        stage.on_missing(&(state,), &mut out);
        assert!(
            stage.q_ref.is_none(),
            "command_timeout_periods (2) in a row reset it"
        );
        stage.step(&cmd, &(state,), &mut out);
        assert_eq!(stage.consecutive_neutral, 0);
    }
}
