//! Actuator geometry and flows: the closed chain of eqs. (2)–(3) and the
//! pump-side flows of eqs. (4)–(5).
//!
//! Sign convention everywhere: a positive flow feeds the A side (cylinder
//! extension, positive motor rotation), a negative one the B side. Magnitudes
//! are what the pump must deliver.

use crate::JOINTS;

/// A cylinder, or a set of identical cylinders in parallel on one valve
/// section, in a triangle with the joint (Fig. 1 of the paper).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    /// Piston (A-side) area of one cylinder, m².
    pub area_a_m2: f64,
    /// Annulus (B-side) area of one cylinder, m².
    pub area_b_m2: f64,
    /// Cylinders in parallel (2 for the lift).
    pub count: f64,
    /// Closed-chain length L1, m.
    pub l1_m: f64,
    /// Closed-chain length L2, m.
    pub l2_m: f64,
    /// Retracted pin-to-pin length x0, m.
    pub x0_m: f64,
    /// Stroke, m.
    pub stroke_m: f64,
    /// `q_cc` at joint angle 0, rad.
    pub qcc_offset_rad: f64,
    /// ±1: `q_cc = offset + sign·q`.
    pub qcc_sign: f64,
}

impl Cylinder {
    /// The closed-chain angle for joint angle `q`.
    pub fn qcc(&self, q: f64) -> f64 {
        self.qcc_offset_rad + self.qcc_sign * q
    }

    /// Pin-to-pin length `x + x0`, m.
    pub fn length(&self, q: f64) -> f64 {
        let (l1, l2) = (self.l1_m, self.l2_m);
        (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * self.qcc(q).cos()).sqrt()
    }

    /// Piston displacement `x`, eq. (2), m (0 fully retracted).
    pub fn position(&self, q: f64) -> f64 {
        self.length(q) - self.x0_m
    }

    /// `dx/dq`, m/rad: eq. (3) with the chain rule `dq_cc/dq = sign`.
    pub fn velocity_ratio(&self, q: f64) -> f64 {
        -self.l1_m * self.l2_m * self.qcc(q).sin() / self.length(q) * self.qcc_sign
    }

    /// Piston velocity `x_dot` for joint velocity `qd`, eq. (3), m/s.
    pub fn velocity(&self, q: f64, qd: f64) -> f64 {
        self.velocity_ratio(q) * qd
    }

    /// Signed pump-side flow for piston velocity `x_dot`, eq. (4), all
    /// parallel cylinders together, m³/s.
    pub fn flow_for_velocity(&self, x_dot: f64) -> f64 {
        let area = if x_dot >= 0.0 {
            self.area_a_m2
        } else {
            self.area_b_m2
        };
        area * x_dot * self.count
    }

    /// Piston velocity produced by a signed pump-side flow, m/s.
    pub fn velocity_for_flow(&self, flow: f64) -> f64 {
        let area = if flow >= 0.0 {
            self.area_a_m2
        } else {
            self.area_b_m2
        };
        flow / (area * self.count)
    }
}

/// A hydraulic motor with a gear to its joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motor {
    /// Displacement per revolution, m³.
    pub displacement_m3: f64,
    /// Transmission ratio R_t (joint turns per motor turn).
    pub gear_ratio: f64,
    /// Volumetric efficiency, (0, 1].
    pub volumetric_efficiency: f64,
}

impl Motor {
    /// Pump-side flow per rad/s of joint velocity, eq. (5), m³/rad.
    pub fn flow_per_rad(&self) -> f64 {
        self.displacement_m3
            / (2.0 * std::f64::consts::PI * self.gear_ratio * self.volumetric_efficiency)
    }
}

/// The actuator of one joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actuator {
    /// A cylinder set in a closed chain.
    Cylinder(Cylinder),
    /// A motor through a gear.
    Motor(Motor),
}

impl Actuator {
    /// Signed pump-side flow the actuator needs to move its joint at `qd`
    /// from angle `q`, m³/s; eqs. (2)–(5).
    pub fn pump_flow(&self, q: f64, qd: f64) -> f64 {
        match self {
            Actuator::Cylinder(c) => c.flow_for_velocity(c.velocity(q, qd)),
            Actuator::Motor(m) => m.flow_per_rad() * qd,
        }
    }

    /// Joint velocity that a signed flow actually delivered to the actuator
    /// produces at angle `q`, rad/s. For the motor the leakage loss of
    /// `η_vol` is taken out, so this is the exact inverse of [`Self::pump_flow`].
    pub fn joint_velocity(&self, q: f64, flow: f64) -> f64 {
        match self {
            Actuator::Cylinder(c) => {
                let ratio = c.velocity_ratio(q);
                if ratio.abs() < 1e-9 {
                    0.0
                } else {
                    c.velocity_for_flow(flow) / ratio
                }
            }
            Actuator::Motor(m) => flow / m.flow_per_rad(),
        }
    }

    /// `+1` when joint velocity `qd > 0` feeds the A side, `−1` when it feeds B.
    pub fn direction_sign(&self, q: f64) -> f64 {
        match self {
            Actuator::Cylinder(c) => c.velocity_ratio(q).signum(),
            Actuator::Motor(_) => 1.0,
        }
    }
}

/// Signed pump-side flow of every actuator, m³/s.
pub fn pump_flows(
    actuators: &[Actuator; JOINTS],
    q: &[f64; JOINTS],
    qd: &[f64; JOINTS],
) -> [f64; JOINTS] {
    std::array::from_fn(|i| actuators[i].pump_flow(q[i], qd[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lift() -> Cylinder {
        let bore: f64 = 0.125;
        let rod: f64 = 0.070;
        Cylinder {
            area_a_m2: std::f64::consts::FRAC_PI_4 * bore * bore,
            area_b_m2: std::f64::consts::FRAC_PI_4 * (bore * bore - rod * rod),
            count: 2.0,
            l1_m: 0.9,
            l2_m: 1.8,
            x0_m: 1.4,
            stroke_m: 1.0,
            qcc_offset_rad: 95.170f64.to_radians(),
            qcc_sign: -1.0,
        }
    }

    #[test]
    fn stroke_spans_the_joint_range() {
        let c = lift();
        assert!(c.position((-35.0f64).to_radians()).abs() < 1e-3);
        assert!((c.position(37.0f64.to_radians()) - 1.0).abs() < 1e-3);
    }

    #[test]
    fn velocity_matches_numerical_derivative() {
        for sign in [-1.0, 1.0] {
            let c = Cylinder {
                qcc_sign: sign,
                ..lift()
            };
            let h = 1e-6;
            let mut q = -0.6;
            while q < 0.6 {
                let numeric = (c.position(q + h) - c.position(q - h)) / (2.0 * h);
                assert!(
                    (c.velocity(q, 1.0) - numeric).abs() < 1e-7,
                    "q={q} sign={sign}"
                );
                q += 0.01;
            }
        }
    }

    #[test]
    fn flows_use_the_fed_side_and_both_cylinders() {
        let c = lift();
        let act = Actuator::Cylinder(c);
        let q = 0.1;
        let x_dot = c.velocity(q, 0.1);
        assert!(x_dot > 0.0, "lifting extends the lift cylinders");
        let up = act.pump_flow(q, 0.1);
        let down = act.pump_flow(q, -0.1);
        assert!((up - 2.0 * c.area_a_m2 * x_dot).abs() < 1e-15);
        assert!((down + 2.0 * c.area_b_m2 * x_dot).abs() < 1e-15);
        assert!(up > -down, "the A side takes more flow than the B side");
        for qd in [-0.3, -0.01, 0.02, 0.25] {
            assert!((act.joint_velocity(q, act.pump_flow(q, qd)) - qd).abs() < 1e-12);
        }
    }

    #[test]
    fn motor_flow_is_eq5() {
        let m = Motor {
            displacement_m3: 200e-6,
            gear_ratio: 0.01,
            volumetric_efficiency: 0.95,
        };
        let act = Actuator::Motor(m);
        let flow = act.pump_flow(0.0, 0.1);
        let expected = 0.1 * 200e-6 / (2.0 * std::f64::consts::PI * 0.01 * 0.95);
        assert!((flow - expected).abs() < 1e-15);
        assert!((act.joint_velocity(0.0, flow) - 0.1).abs() < 1e-12);
    }
}
