//! Actuator geometry and flows: the closed chain of eqs. (2)–(3) and the
//! pump-side flows of eqs. (4)–(5).
//!
//! Sign convention everywhere: a positive flow feeds the A side (cylinder
//! extension, positive motor rotation), a negative one the B side. Magnitudes
//! are what the pump must deliver.

use crate::slots::MAX_JOINTS;

/// Most points of a [`Linkage::Table`].
pub const TABLE_POINTS: usize = 32;

/// How a cylinder's pin-to-pin length follows its joint.
// A table is held inline, fixed capacity, so that an actuator stays `Copy`
// and its evaluation in the loop follows no pointer: the size is the point.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Linkage {
    /// In a triangle with a revolute joint, by its two sides (Fig. 1 of
    /// the paper): `length² = L1² + L2² + 2 L1 L2 cos q_cc`,
    /// `q_cc = offset + sign·q`.
    Triangle {
        /// Closed-chain length L1, m.
        l1_m: f64,
        /// Closed-chain length L2, m.
        l2_m: f64,
        /// `q_cc` at joint angle 0, rad.
        qcc_offset_rad: f64,
        /// ±1.
        qcc_sign: f64,
    },
    /// In a triangle with a revolute joint, by its pins: the barrel's pin
    /// fixed to the link before the joint, the rod's to the link the joint
    /// moves, both in the joint's frame at zero joint value; `length =
    /// |R(axis, q)·rod − base|` (an axial offset between the pins is kept).
    Pins {
        /// The barrel's pin, m.
        base_m: [f64; 3],
        /// The rod's pin, m.
        rod_m: [f64; 3],
        /// The joint's axis in its frame, unit length.
        axis: [f64; 3],
    },
    /// Along a prismatic joint (a telescope): `length = x0 + ratio·(q −
    /// q_retracted)`.
    Direct {
        /// Cylinder travel per unit of joint travel (1 for a cylinder that
        /// pushes the extension itself; 0.5 where a chain doubles it).
        ratio: f64,
        /// The joint value at which the cylinder is retracted.
        q_retracted: f64,
    },
    /// Through a linkage given by points (a four-bar): the length at
    /// increasing joint values, strictly monotonic, interpolated linearly.
    Table {
        /// Points in use.
        len: usize,
        /// Joint values, increasing.
        q: [f64; TABLE_POINTS],
        /// Pin-to-pin lengths there, m.
        length_m: [f64; TABLE_POINTS],
    },
}

/// A cylinder, or a set of identical cylinders in parallel on one valve
/// section, and the linkage that ties its length to its joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    /// Piston (A-side) area of one cylinder, m².
    pub area_a_m2: f64,
    /// Annulus (B-side) area of one cylinder, m².
    pub area_b_m2: f64,
    /// Cylinders in parallel (2 for the lift).
    pub count: f64,
    /// Retracted pin-to-pin length x0, m.
    pub x0_m: f64,
    /// Stroke, m.
    pub stroke_m: f64,
    /// How the length follows the joint.
    pub linkage: Linkage,
}

impl Cylinder {
    /// The closed-chain angle for joint angle `q` (a [`Linkage::Triangle`]
    /// only; NaN otherwise).
    pub fn qcc(&self, q: f64) -> f64 {
        match self.linkage {
            Linkage::Triangle {
                qcc_offset_rad,
                qcc_sign,
                ..
            } => qcc_offset_rad + qcc_sign * q,
            _ => f64::NAN,
        }
    }

    /// Pin-to-pin length `x + x0` and its rate `d(length)/dq`, m and m per
    /// joint unit.
    fn length_and_ratio(&self, q: f64) -> (f64, f64) {
        match self.linkage {
            Linkage::Triangle {
                l1_m: l1,
                l2_m: l2,
                qcc_sign,
                ..
            } => {
                let qcc = self.qcc(q);
                let length = (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * qcc.cos()).sqrt();
                (length, -l1 * l2 * qcc.sin() / length * qcc_sign)
            }
            Linkage::Pins {
                base_m,
                rod_m,
                axis,
            } => {
                let axis = glam::DVec3::from_array(axis);
                let rod = glam::DQuat::from_axis_angle(axis, q) * glam::DVec3::from_array(rod_m);
                let d = rod - glam::DVec3::from_array(base_m);
                let length = d.length();
                (length, axis.cross(rod).dot(d) / length)
            }
            Linkage::Direct { ratio, q_retracted } => {
                (self.x0_m + ratio * (q - q_retracted), ratio)
            }
            Linkage::Table {
                len,
                q: qs,
                length_m,
            } => {
                // The segment holding q (the end segments extend the line).
                let k = qs[1..len - 1].partition_point(|&x| x <= q);
                let ratio = (length_m[k + 1] - length_m[k]) / (qs[k + 1] - qs[k]);
                (length_m[k] + ratio * (q - qs[k]), ratio)
            }
        }
    }

    /// Pin-to-pin length `x + x0`, m.
    pub fn length(&self, q: f64) -> f64 {
        self.length_and_ratio(q).0
    }

    /// Piston displacement `x`, eq. (2), m (0 fully retracted).
    pub fn position(&self, q: f64) -> f64 {
        self.length(q) - self.x0_m
    }

    /// `dx/dq`, m per joint unit: eq. (3) with the chain rule `dq_cc/dq =
    /// sign` for a triangle.
    pub fn velocity_ratio(&self, q: f64) -> f64 {
        self.length_and_ratio(q).1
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
// Inline, as `Linkage` is: `Copy`, no pointer in the loop.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Actuator {
    /// A cylinder set in a closed chain.
    Cylinder(Cylinder),
    /// A motor through a gear.
    Motor(Motor),
}

impl Actuator {
    /// The actuator of an unused joint slot: a motor of 1 m³ per rad, so
    /// that no velocity is no flow and no flow is no velocity, both finite.
    pub const UNUSED: Actuator = Actuator::Motor(Motor {
        displacement_m3: 2.0 * std::f64::consts::PI,
        gear_ratio: 1.0,
        volumetric_efficiency: 1.0,
    });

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

/// Signed pump-side flow of the first `joints` actuators, m³/s (0 in the
/// unused slots).
pub fn pump_flows(
    actuators: &[Actuator; MAX_JOINTS],
    joints: usize,
    q: &[f64; MAX_JOINTS],
    qd: &[f64; MAX_JOINTS],
) -> [f64; MAX_JOINTS] {
    let mut flows = [0.0; MAX_JOINTS];
    for i in 0..joints {
        flows[i] = actuators[i].pump_flow(q[i], qd[i]);
    }
    flows
}

/// Bisection iterations for the pump pressure: 2^-60 of the bracket.
const PRESSURE_ITERATIONS: usize = 60;

/// The pressure a load-sensing pump sets for sections asking for `demand`
/// (≥ 0) against `load` (Pa): the highest load of a section with demand,
/// plus `margin`, at most `max_pressure`.
pub fn ls_pressure(demand: &[f64], load: &[f64], margin: f64, max_pressure: f64) -> f64 {
    let max_load = (0..demand.len())
        .filter(|&i| demand[i] > 0.0)
        .map(|i| load[i])
        .fold(0.0, f64::max);
    (max_load + margin).min(max_pressure)
}

/// Flow division among pre-compensated sections of a saturating pump: the
/// simulator's valve model, and sensing's estimate of which section a
/// saturated pump starves (from the measured load pressures).
///
/// `demand` are the flows the spools ask for (≥ 0), `load` the load pressures
/// of the fed chambers (Pa), `supply` the pump's flow, `margin` the LS margin,
/// `compensator` the compensator Δp, `max_pressure` the relief. Returns the
/// pump pressure and writes the delivered flows. Allocation-free.
pub fn divide_flow(
    demand: &[f64],
    load: &[f64],
    supply: f64,
    margin: f64,
    compensator: f64,
    max_pressure: f64,
    delivered: &mut [f64],
) -> f64 {
    debug_assert!(demand.len() == load.len() && demand.len() == delivered.len());
    let flows_at = |p_s: f64, out: &mut [f64]| -> f64 {
        let mut total = 0.0;
        for i in 0..demand.len() {
            let ratio = ((p_s - load[i]).max(0.0) / compensator).sqrt().min(1.0);
            out[i] = demand[i] * ratio;
            total += out[i];
        }
        total
    };
    let unsaturated = ls_pressure(demand, load, margin, max_pressure);
    if flows_at(unsaturated, delivered) <= supply {
        return unsaturated;
    }
    let (mut lo, mut hi) = (0.0, unsaturated);
    for _ in 0..PRESSURE_ITERATIONS {
        let mid = 0.5 * (lo + hi);
        if flows_at(mid, delivered) > supply {
            hi = mid
        } else {
            lo = mid
        }
    }
    // `lo` never delivers more than the supply.
    flows_at(lo, delivered);
    lo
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
            x0_m: 1.4,
            stroke_m: 1.0,
            linkage: triangle(-1.0),
        }
    }

    fn triangle(qcc_sign: f64) -> Linkage {
        Linkage::Triangle {
            l1_m: 0.9,
            l2_m: 1.8,
            qcc_offset_rad: 95.170f64.to_radians(),
            qcc_sign,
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
                linkage: triangle(sign),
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

    #[test]
    fn pins_in_the_joint_plane_are_the_triangle_and_every_linkage_rate_is_its_derivative() {
        // The lift's triangle drawn as pins about x: the barrel's pin L1 from
        // the joint, the rod's L2, at the angle that gives q_cc at q = 0.
        let c = lift();
        let Linkage::Triangle {
            l1_m,
            l2_m,
            qcc_offset_rad,
            ..
        } = c.linkage
        else {
            unreachable!()
        };
        // length² = L1² + L2² + 2 L1 L2 cos q_cc: the pins are π − q_cc
        // apart, and q_cc falls as q grows (sign −1): turning about +x
        // (y toward z) opens the angle from the barrel's pin to the rod's.
        let gap = std::f64::consts::PI - qcc_offset_rad;
        let pins = Cylinder {
            linkage: Linkage::Pins {
                base_m: [0.0, l1_m, 0.0],
                rod_m: [0.0, l2_m * gap.cos(), l2_m * gap.sin()],
                axis: [1.0, 0.0, 0.0],
            },
            ..c
        };
        let mut q = -0.6;
        while q < 0.6 {
            assert!((pins.length(q) - c.length(q)).abs() < 1e-12, "q={q}");
            assert!((pins.velocity_ratio(q) - c.velocity_ratio(q)).abs() < 1e-12);
            q += 0.01;
        }
        let mut table = Linkage::Table {
            len: 4,
            q: [0.0; TABLE_POINTS],
            length_m: [0.0; TABLE_POINTS],
        };
        if let Linkage::Table { q, length_m, .. } = &mut table {
            q[..4].copy_from_slice(&[-1.0, -0.2, 0.4, 1.0]);
            length_m[..4].copy_from_slice(&[1.2, 1.5, 1.6, 2.0]);
        }
        let h = 1e-7;
        for linkage in [
            pins.linkage,
            Linkage::Pins {
                base_m: [0.1, 0.9, -0.2],
                rod_m: [0.3, 0.2, 1.1],
                axis: [0.6, 0.0, 0.8],
            },
            Linkage::Direct {
                ratio: 0.5,
                q_retracted: 0.2,
            },
            table,
        ] {
            let c = Cylinder { linkage, ..c };
            for q in [-0.9, -0.5, 0.05, 0.3, 0.7] {
                let numeric = (c.length(q + h) - c.length(q - h)) / (2.0 * h);
                assert!(
                    (c.velocity_ratio(q) - numeric).abs() < 1e-6,
                    "{linkage:?} q={q}"
                );
            }
        }
        // The table meets its points.
        let c = Cylinder {
            linkage: table,
            ..c
        };
        assert!((c.length(-0.2) - 1.5).abs() < 1e-12 && (c.length(1.0) - 2.0).abs() < 1e-12);
    }
}
