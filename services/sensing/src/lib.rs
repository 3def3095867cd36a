//! The sensing stage: raw encoder counts and pressure readings to joint
//! angles, filtered velocity estimates, chamber pressures and the TCP position
//! (forward kinematics).
//!
//! Velocity is a first-order low-pass of the count-to-count difference: at
//! 1 kHz one 14-bit count is 0.38 rad/s of raw difference, far too noisy to use
//! unfiltered.
//!
//! Before a frame is used its values are checked against what a healthy
//! sensor on this machine could produce ([`plausibility`]): an implausible
//! frame is treated as an invalid one. A joint standing still while
//! commanded for a reason the pressures or the flow balance show is a
//! stall, not a fault: the state stays valid and says so
//! ([`JointState::stalled`]).
//!
//! An invalid state keeps the last plausible values, marked invalid with
//! its reason ([`InvalidReason`]): a trace or a viewer shows where the boom
//! was last known to be, never a row of zeros; no stage uses them.
#![deny(missing_docs)]

pub mod plausibility;

use flowbound_messages::{InvalidReason, JointState, MAX_JOINTS, SensorFrame, Topic, ValveCommand};
use flowbound_model::chain::Chain;
use flowbound_model::config::{Boom, SensorsConfig};
use flowbound_model::sensors::{Encoder, PressureSensor};
use flowbound_stage::fault::FaultKind;
use flowbound_stage::{
    BuildError, InputFault, Outcome, Stage, StageContext, StateError, StateReader, StateWriter,
};
use plausibility::{Findings, Implausible, Plausibility, Stall};

/// The sensing stage.
#[derive(Debug, Clone)]
pub struct SensingStage {
    chain: Chain,
    joints: usize,
    machine_hash: u64,
    encoders: [Encoder; MAX_JOINTS],
    pressure: PressureSensor,
    dt_s: f64,
    alpha: f64,
    previous: Option<[f64; MAX_JOINTS]>,
    qd: [f64; MAX_JOINTS],
    plausibility: Plausibility,
    /// The last valid state published: what an invalid one keeps.
    last_valid: JointState,
    /// For the counters' names.
    joint_names: Vec<String>,
}

impl SensingStage {
    /// A stage for `boom` with the `[sensors]` parameters, the valves'
    /// `dead_zone` and the compensators' Δp (Pa); `measures_pressure`: the
    /// plant's frames carry pressures.
    pub fn new(
        boom: &Boom,
        sensors: &SensorsConfig,
        dead_zone: f64,
        compensator_pa: f64,
        measures_pressure: bool,
    ) -> Self {
        let pressure = PressureSensor::from_config(sensors);
        SensingStage {
            chain: boom.chain,
            joints: boom.joint_count,
            machine_hash: boom.machine_hash,
            encoders: boom.encoders,
            pressure,
            dt_s: boom.dt_s,
            alpha: 1.0
                - (-2.0 * std::f64::consts::PI * sensors.velocity_filter_hz * boom.dt_s).exp(),
            previous: None,
            qd: [0.0; MAX_JOINTS],
            plausibility: Plausibility::new(
                boom,
                sensors,
                dead_zone,
                compensator_pa,
                measures_pressure,
            ),
            last_valid: JointState::default(),
            joint_names: boom.joint_names.clone(),
        }
    }

    /// Forgets the velocity history (after a gap in the frames).
    pub fn reset(&mut self) {
        self.previous = None;
        self.qd = [0.0; MAX_JOINTS];
    }

    /// The invalid state for `reason`: the last valid values, marked.
    fn invalid(&self, reason: InvalidReason) -> JointState {
        JointState {
            valid: 0,
            stalled: 0,
            invalid_reason: reason as u32,
            ..self.last_valid
        }
    }

    /// One cycle on `frame`, with `spool` the latest valve command (for
    /// the stuck-encoder check). An invalid frame, or one that fails a
    /// plausibility check, produces an invalid state (the last valid
    /// values, marked with the reason) and resets the velocity filter.
    /// Returns what the checks found. No allocation. The header is left for
    /// the runtime to stamp.
    pub fn compute(
        &mut self,
        frame: &SensorFrame,
        spool: &[f64; MAX_JOINTS],
        out: &mut JointState,
    ) -> Findings {
        if frame.valid == 0 || !frame.is_finite() {
            self.reset();
            *out = self.invalid(if frame.valid == 0 {
                InvalidReason::Frame
            } else {
                InvalidReason::NonFinite
            });
            return Findings::default();
        }
        let n = self.joints;
        // The unused slots stay zero whatever the frame holds there.
        let q: [f64; MAX_JOINTS] = std::array::from_fn(|i| {
            if i < n {
                self.encoders[i].angle(frame.encoder_counts[i])
            } else {
                0.0
            }
        });
        let pressure = |raw: &[u16; MAX_JOINTS]| -> [f64; MAX_JOINTS] {
            std::array::from_fn(|i| {
                if i < n {
                    self.pressure.pressure(raw[i])
                } else {
                    0.0
                }
            })
        };
        let pressure_a_pa = pressure(&frame.pressure_a_raw);
        let pressure_b_pa = pressure(&frame.pressure_b_raw);
        self.plausibility
            .set_engine(frame.engine_state, frame.engine_speed_rad_s);
        let findings = self.plausibility.check(
            frame.header.tick,
            &frame.encoder_counts,
            &q,
            (&frame.pressure_a_raw, &frame.pressure_b_raw),
            (&pressure_a_pa, &pressure_b_pa),
            spool,
        );
        if let Some((_, why)) = findings.implausible {
            self.reset();
            *out = self.invalid(match why {
                Implausible::Jump => InvalidReason::Jump,
                Implausible::Stuck => InvalidReason::Stuck,
                Implausible::Pressure => InvalidReason::Pressure,
            });
            return findings;
        }
        if let Some(prev) = self.previous {
            for i in 0..n {
                let raw = (q[i] - prev[i]) / self.dt_s;
                self.qd[i] += self.alpha * (raw - self.qd[i]);
            }
        }
        self.previous = Some(q);
        *out = JointState {
            header: Default::default(),
            q,
            qd: self.qd,
            pressure_a_pa,
            pressure_b_pa,
            tcp: self.chain.forward(&q).to_array(),
            pump_flow_m3s: if frame.pump_flow_valid != 0 {
                frame.pump_flow_m3s
            } else {
                0.0
            },
            valve_flow_m3s: valve_flows(frame, n),
            valid: 1,
            stalled: findings.stalled_relief | findings.stalled_flow << 8,
            invalid_reason: 0,
            valve_flow_valid: frame.valve_flow_valid & joint_bits(n),
            engine_speed_rad_s: frame.engine_speed_rad_s,
            engine_state: frame.engine_state,
            reserved: 0,
        };
        self.last_valid = *out;
        findings
    }

    /// Implausible frames so far, by joint and reason.
    pub fn implausible(&self) -> &[[u64; 3]; MAX_JOINTS] {
        self.plausibility.found()
    }

    /// Stalled frames so far, by joint and reason.
    pub fn stalls(&self) -> &[[u64; 2]; MAX_JOINTS] {
        self.plausibility.stalls()
    }
}

/// Bits `0..n`: the machine's joint slots.
fn joint_bits(n: usize) -> u32 {
    if n >= 32 { u32::MAX } else { (1u32 << n) - 1 }
}

/// The frame's valve flow estimates where it marks them fresh, 0 elsewhere
/// (so a slot never carries a value its bit does not vouch for).
fn valve_flows(frame: &SensorFrame, n: usize) -> [f64; MAX_JOINTS] {
    std::array::from_fn(|i| {
        if i < n && frame.valve_flow_valid & (1 << i) != 0 {
            frame.valve_flow_m3s[i]
        } else {
            0.0
        }
    })
}

/// Policy: an invalid, non-finite or implausible frame yields an *invalid*
/// joint state (published, so the stages downstream see the gap at once and
/// treat it as missing: the valves go neutral) and resets the velocity
/// filter. A missing frame publishes nothing: the next stages' own
/// deadlines take over. The auxiliary valve command is the latest one
/// (the previous period's): what the joints were commanded to do.
impl Stage for SensingStage {
    const NAME: &'static str = "sensing";
    type Trigger = SensorFrame;
    type Aux = (ValveCommand,);
    type Outputs = (JointState,);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        let measures_pressure = ctx.config.plant.kind.measures_pressure();
        let c = &ctx.config;
        Ok(SensingStage::new(
            &ctx.boom,
            &c.sensors,
            c.valves.dead_zone,
            flowbound_model::units::bar_to_pa(c.plant.compensator_dp_bar),
            measures_pressure,
        ))
    }

    fn step(
        &mut self,
        frame: &SensorFrame,
        aux: &(ValveCommand,),
        out: &mut (JointState,),
    ) -> Outcome {
        let command = &aux.0;
        let spool = if command.valid != 0 && command.header.is_for(self.machine_hash) {
            command.spool
        } else {
            [0.0; MAX_JOINTS]
        };
        if !frame.header.is_for(self.machine_hash) {
            // Another machine's frame: its slots mean other joints.
            self.reset();
            out.0 = self.invalid(InvalidReason::Foreign);
            return Outcome::Fallback(frame.header, InputFault::Mismatched);
        }
        let found = self.compute(frame, &spool, &mut out.0);
        if !frame.is_finite() {
            Outcome::Fallback(frame.header, InputFault::NonFinite)
        } else if frame.valid == 0 {
            Outcome::Fallback(frame.header, InputFault::Invalid)
        } else if found.implausible.is_some() {
            Outcome::Fallback(frame.header, InputFault::Implausible)
        } else if found.unconfirmed_stuck.is_some() {
            // `stuck_without_pressure = "warn"`: counted and recorded as
            // implausible, the state goes on.
            Outcome::PublishDespite(frame.header, InputFault::Implausible)
        } else {
            Outcome::Publish(frame.header)
        }
    }

    /// The velocity filter (the previous angles and the estimate), the
    /// last valid state an invalid one keeps, and the plausibility checks'
    /// state and counters.
    fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.previous);
        w.put(&self.qd);
        w.put(&self.last_valid);
        self.plausibility.save_state(w);
    }

    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.previous)?;
        r.into(&mut self.qd)?;
        r.into(&mut self.last_valid)?;
        self.plausibility.restore_state(r)
    }

    fn counters(&self) -> Vec<(String, u64)> {
        let mut all = Vec::new();
        for (joint, found) in self.joint_names.iter().zip(self.implausible()) {
            for why in Implausible::ALL {
                all.push((
                    format!("implausible.{joint}.{}", why.name()),
                    found[why as usize],
                ));
            }
        }
        for (joint, stalls) in self.joint_names.iter().zip(self.stalls()) {
            for why in Stall::ALL {
                all.push((
                    format!("stalled.{joint}.{}", why.name()),
                    stalls[why as usize],
                ));
            }
        }
        all
    }
}

/// The `jump` fault's step, counts: 10° of a 14-bit encoder (the X88's);
/// an encoder of more bits sees a smaller step, still hundreds of times what
/// one period of motion can give.
const JUMP_COUNTS: u32 = 455;

/// The tests' faults: a NaN joint angle in the output (sensing has no
/// telemetry-only output), and the input faults of a failing sensor — the
/// lift encoder 10° off (`jump`), every encoder repeating the frame of the
/// fault's first tick (`stuck`), the lift cylinder's A-side pressure
/// transducer reading zero (`pressure_zero`).
impl flowbound_stage::fault::Corruptible for SensingStage {
    fn corrupt(kind: FaultKind, out: &mut (JointState,)) {
        if kind == FaultKind::Control {
            out.0.q[1] = f64::NAN;
        }
    }

    fn corrupt_input(kind: FaultKind, held: &SensorFrame, frame: &mut SensorFrame) {
        match kind {
            FaultKind::EncoderJump => frame.encoder_counts[1] += JUMP_COUNTS,
            FaultKind::EncoderStuck => frame.encoder_counts = held.encoder_counts,
            FaultKind::PressureZero => frame.pressure_a_raw[1] = 0,
            FaultKind::Control | FaultKind::Telemetry => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_messages::Header;
    use flowbound_model::Config;

    #[test]
    fn decodes_and_estimates_velocity() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let mut stage = SensingStage::new(&boom, &c.sensors, c.valves.dead_zone, 2e6, true);
        let enc = Encoder::new(c.sensors.encoder_bits);
        let mut out = JointState::default();
        let qd = 0.1;
        for k in 0..2000u64 {
            let q: [f64; MAX_JOINTS] = std::array::from_fn(|i| {
                boom.q_home[i]
                    + if i == 1 {
                        qd * k as f64 * boom.dt_s
                    } else {
                        0.0
                    }
            });
            let frame = SensorFrame {
                header: Header {
                    tick: k,
                    machine_hash: boom.machine_hash,
                    ..Default::default()
                },
                encoder_counts: q.map(|a| enc.counts(a)),
                pressure_a_raw: [400; MAX_JOINTS],
                pressure_b_raw: [400; MAX_JOINTS],
                valid: 1,
                ..Default::default()
            };
            let mut outs = (JointState::default(),);
            assert_eq!(
                Stage::step(&mut stage, &frame, &(ValveCommand::default(),), &mut outs),
                Outcome::Publish(frame.header)
            );
            out = outs.0;
            for i in boom.joints() {
                assert!((out.q[i] - q[i]).abs() <= enc.resolution_rad() / 2.0 + 1e-12);
            }
            assert_eq!(out.q[boom.joint_count..], [0.0; MAX_JOINTS - 4]);
        }
        assert!((out.qd[1] - qd).abs() < 0.02, "{}", out.qd[1]);
        assert!(out.qd[0].abs() < 1e-12);
        let tcp = boom.chain.forward(&out.q);
        assert_eq!(out.tcp, tcp.to_array());
        let mut outs = (out,);
        let mut bad = SensorFrame::default();
        bad.header.machine_hash = boom.machine_hash;
        assert_eq!(
            Stage::step(&mut stage, &bad, &(ValveCommand::default(),), &mut outs),
            Outcome::Fallback(bad.header, InputFault::Invalid)
        );
        assert_eq!(outs.0.valid, 0);
        // Another machine's frame (or one that names none): its slots are
        // other joints; an invalid state, counted as mismatched.
        let mut outs = (out,);
        let foreign = SensorFrame {
            valid: 1,
            ..SensorFrame::default()
        };
        assert_eq!(
            Stage::step(&mut stage, &foreign, &(ValveCommand::default(),), &mut outs),
            Outcome::Fallback(foreign.header, InputFault::Mismatched)
        );
        assert_eq!(outs.0.valid, 0);
    }

    #[test]
    fn an_implausible_frame_is_a_fallback_counted_by_joint_and_reason_and_the_stage_recovers() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let mut stage = SensingStage::build(&StageContext::new(c.clone())).unwrap();
        let enc = Encoder::new(c.sensors.encoder_bits);
        let frame = |tick: u64, q: [f64; MAX_JOINTS], p: u16| SensorFrame {
            header: Header {
                tick,
                machine_hash: boom.machine_hash,
                ..Default::default()
            },
            encoder_counts: q.map(|a| enc.counts(a)),
            pressure_a_raw: [p; MAX_JOINTS],
            pressure_b_raw: [400; MAX_JOINTS],
            valid: 1,
            ..Default::default()
        };
        let mut outs = (JointState::default(),);
        let home = boom.q_home;
        for tick in 0..5 {
            let f = frame(tick, home, 400);
            assert_eq!(
                stage.step(&f, &(ValveCommand::default(),), &mut outs),
                Outcome::Publish(f.header)
            );
        }
        let mut jumped = home;
        jumped[1] += 10f64.to_radians();
        let f = frame(5, jumped, 400);
        assert_eq!(
            stage.step(&f, &(ValveCommand::default(),), &mut outs),
            Outcome::Fallback(f.header, InputFault::Implausible)
        );
        assert_eq!(
            outs.0.valid, 0,
            "an implausible frame gives an invalid state"
        );
        let f = frame(6, home, 0);
        assert_eq!(
            stage.step(&f, &(ValveCommand::default(),), &mut outs),
            Outcome::Fallback(f.header, InputFault::Implausible)
        );
        // Plausible again: published, from the next frame on.
        let f = frame(7, home, 400);
        assert_eq!(
            stage.step(&f, &(ValveCommand::default(),), &mut outs),
            Outcome::Publish(f.header)
        );
        assert_eq!(outs.0.valid, 1);
        let counters = stage.counters();
        let get = |name: &str| counters.iter().find(|(n, _)| n == name).unwrap().1;
        assert_eq!(get("implausible.lift.jump"), 1);
        assert_eq!(get("implausible.slew.pressure"), 1);
        assert_eq!(get("implausible.tilt.pressure"), 1);
        assert_eq!(get("implausible.dipper.stuck"), 0);
        assert_eq!(counters.len(), boom.joint_count * 5);
        assert_eq!(get("stalled.lift.relief"), 0);
    }
}
