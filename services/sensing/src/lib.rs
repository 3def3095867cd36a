//! The sensing stage: raw encoder counts and pressure readings to joint
//! angles, filtered velocity estimates, chamber pressures and the TCP position
//! (forward kinematics).
//!
//! Velocity is a first-order low-pass of the count-to-count difference: at
//! 1 kHz one 14-bit count is 0.38 rad/s of raw difference, far too noisy to use
//! unfiltered.
#![deny(missing_docs)]

use flowbound_messages::{JOINTS, JointState, SensorFrame};
use flowbound_model::config::{Boom, SensorsConfig};
use flowbound_model::kinematics::Geometry;
use flowbound_model::sensors::{Encoder, PressureSensor};
use flowbound_stage::{BuildError, InputFault, Outcome, Stage, StageContext};

/// The sensing stage.
#[derive(Debug, Clone)]
pub struct SensingStage {
    geometry: Geometry,
    encoder: Encoder,
    pressure: PressureSensor,
    dt_s: f64,
    alpha: f64,
    previous: Option<[f64; JOINTS]>,
    qd: [f64; JOINTS],
}

impl SensingStage {
    /// A stage for `boom` with the `[sensors]` parameters.
    pub fn new(boom: &Boom, sensors: &SensorsConfig) -> Self {
        let (encoder, pressure) = PressureSensor::from_config(sensors);
        SensingStage {
            geometry: boom.geometry,
            encoder,
            pressure,
            dt_s: boom.dt_s,
            alpha: 1.0
                - (-2.0 * std::f64::consts::PI * sensors.velocity_filter_hz * boom.dt_s).exp(),
            previous: None,
            qd: [0.0; JOINTS],
        }
    }

    /// Forgets the velocity history (after a gap in the frames).
    pub fn reset(&mut self) {
        self.previous = None;
        self.qd = [0.0; JOINTS];
    }

    /// One cycle. An invalid frame produces an invalid state and resets the
    /// velocity filter; no allocation.
    /// The header is left for the runtime to stamp.
    pub fn compute(&mut self, frame: &SensorFrame, out: &mut JointState) {
        let header = Default::default();
        if frame.valid == 0 || !frame.pump_flow_m3s.is_finite() {
            self.reset();
            *out = JointState {
                header,
                valid: 0,
                ..Default::default()
            };
            return;
        }
        let q: [f64; JOINTS] = std::array::from_fn(|i| self.encoder.angle(frame.encoder_counts[i]));
        if let Some(prev) = self.previous {
            for i in 0..JOINTS {
                let raw = (q[i] - prev[i]) / self.dt_s;
                self.qd[i] += self.alpha * (raw - self.qd[i]);
            }
        }
        self.previous = Some(q);
        *out = JointState {
            header,
            q,
            qd: self.qd,
            pressure_a_pa: frame.pressure_a_raw.map(|r| self.pressure.pressure(r)),
            pressure_b_pa: frame.pressure_b_raw.map(|r| self.pressure.pressure(r)),
            tcp: self.geometry.forward(&q).to_array(),
            pump_flow_m3s: if frame.pump_flow_valid != 0 {
                frame.pump_flow_m3s
            } else {
                0.0
            },
            valid: 1,
            reserved: 0,
        };
    }
}

/// Policy: an invalid or non-finite frame yields an *invalid* joint state
/// (published, so the stages downstream see the gap at once and treat it as
/// missing) and resets the velocity filter. A missing frame publishes
/// nothing: the next stages' own deadlines take over.
impl Stage for SensingStage {
    const NAME: &'static str = "sensing";
    type Trigger = SensorFrame;
    type Aux = ();
    type Outputs = (JointState,);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        Ok(SensingStage::new(&ctx.boom, &ctx.config.sensors))
    }

    fn step(&mut self, frame: &SensorFrame, _: &(), out: &mut (JointState,)) -> Outcome {
        self.compute(frame, &mut out.0);
        if !frame.pump_flow_m3s.is_finite() {
            Outcome::Fallback(frame.header, InputFault::NonFinite)
        } else if frame.valid == 0 {
            Outcome::Fallback(frame.header, InputFault::Invalid)
        } else {
            Outcome::Publish(frame.header)
        }
    }
}

/// The tests' fault: a NaN joint angle (sensing has no telemetry-only output).
impl flowbound_stage::fault::Corruptible for SensingStage {
    fn corrupt(kind: flowbound_stage::fault::FaultKind, out: &mut (JointState,)) {
        if kind == flowbound_stage::fault::FaultKind::Control {
            out.0.q[1] = f64::NAN;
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
        let mut stage = SensingStage::new(&boom, &c.sensors);
        let enc = Encoder::new(c.sensors.encoder_bits);
        let mut out = JointState::default();
        let qd = 0.1;
        for k in 0..2000u64 {
            let q: [f64; JOINTS] = std::array::from_fn(|i| {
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
                    ..Default::default()
                },
                encoder_counts: q.map(|a| enc.counts(a)),
                valid: 1,
                ..Default::default()
            };
            let mut outs = (JointState::default(),);
            assert_eq!(
                Stage::step(&mut stage, &frame, &(), &mut outs),
                Outcome::Publish(frame.header)
            );
            out = outs.0;
            for i in 0..JOINTS {
                assert!((out.q[i] - q[i]).abs() <= enc.resolution_rad() / 2.0 + 1e-12);
            }
        }
        assert!((out.qd[1] - qd).abs() < 0.02, "{}", out.qd[1]);
        assert!(out.qd[0].abs() < 1e-12);
        let tcp = boom.geometry.forward(&out.q);
        assert_eq!(out.tcp, tcp.to_array());
        let mut outs = (out,);
        let bad = SensorFrame::default();
        assert_eq!(
            Stage::step(&mut stage, &bad, &(), &mut outs),
            Outcome::Fallback(bad.header, InputFault::Invalid)
        );
        assert_eq!(outs.0.valid, 0);
    }
}
