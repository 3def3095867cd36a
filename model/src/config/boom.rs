//! [`Boom`]: the configuration turned into SI once, ready for the stages,
//! and the machine's fingerprint ([`Boom::machine_hash_of`]).
//!
//! Each section makes its own SI parts (the joints their actuators and
//! encoders, the pump its schedule, the trajectory its path, the plant its
//! obstacle); [`Config::boom`] only gathers them.

use super::file::Config;
use super::joints::JointConfig;
use super::plant::Obstacle;
use crate::chain::{Chain, JointKind};
use crate::hydraulics::{Actuator, Cylinder, Linkage};
use crate::schedule::PumpSchedule;
use crate::sensors::Encoder;
use crate::slots::{MAX_JOINTS, per_joint};
use crate::supply::Supply;
use crate::trajectory::Path as TrajectoryPath;
use crate::units::{bar_to_pa, lpm_to_m3s};
use glam::DVec3;

/// The configuration turned into SI, ready for the stages.
#[derive(Debug, Clone, PartialEq)]
pub struct Boom {
    /// Control period, s.
    pub dt_s: f64,
    /// The kinematic chain, base to tool.
    pub chain: Chain,
    /// How many joints the machine has (1..=[`MAX_JOINTS`]): the slots of
    /// every per-joint array it uses. The arrays below have the messages'
    /// fixed capacity; the unused slots hold an inert value (zero limits,
    /// [`Actuator::UNUSED`], unit valve limits).
    pub joint_count: usize,
    /// The fingerprint of the machine (joint names, kinds, chain,
    /// actuators, limits, valves; see [`Boom::machine_hash_of`]): every
    /// message carries it, and a stage counts a message of another machine
    /// as mismatched.
    pub machine_hash: u64,
    /// The joints' names, in order (`joint_count` of them).
    pub joint_names: Vec<String>,
    /// Revolute or prismatic, per joint.
    pub joint_kinds: [JointKind; MAX_JOINTS],
    /// The mass of the link each joint moves, kg.
    pub link_mass_kg: [f64; MAX_JOINTS],
    /// Its centre of mass in the joint's frame, m.
    pub link_com_m: [DVec3; MAX_JOINTS],
    /// Actuator per joint.
    pub actuators: [Actuator; MAX_JOINTS],
    /// Lower joint limits, rad (m for a prismatic joint).
    pub q_min: [f64; MAX_JOINTS],
    /// Upper joint limits, rad (m).
    pub q_max: [f64; MAX_JOINTS],
    /// Home pose, rad (m).
    pub q_home: [f64; MAX_JOINTS],
    /// Valve flow at full spool, A side, m³/s.
    pub valve_a_limit_m3s: [f64; MAX_JOINTS],
    /// Valve flow at full spool, B side, m³/s.
    pub valve_b_limit_m3s: [f64; MAX_JOINTS],
    /// Each joint's position sensor (`[joints.<j>.sensor]`, else
    /// `[sensors]`' encoder).
    pub encoders: [Encoder; MAX_JOINTS],
    /// The pump flow limit over time.
    pub pump_limit: PumpSchedule,
    /// Supply flow, m³/s.
    pub supply_m3s: f64,
    /// LS margin, Pa.
    pub ls_margin_pa: f64,
    /// Relief pressure, Pa.
    pub max_pressure_pa: f64,
    /// The supply's bounds (flow, power, pressure) and the engine.
    pub supply: Supply,
    /// The path.
    pub path: TrajectoryPath,
    /// What the simulated tool tip cannot enter, in the base frame, and
    /// the contact's stiffness, N/m (`[plant.obstacle]`; `None`: no
    /// contact). The plant's, not the machine's: not in `machine_hash`.
    pub obstacle: Option<(Obstacle, f64)>,
}

impl Config {
    /// The configuration in SI units, ready for the stages.
    pub fn boom(&self) -> Boom {
        let joints = self.joints.list();
        let each = |f: &dyn Fn(&JointConfig) -> f64, unused: f64| {
            per_joint(&joints.iter().map(|j| f(j)).collect::<Vec<_>>(), unused)
        };
        let si = |pick: fn(&JointConfig) -> f64| each(&|j| j.to_si(pick(j)), 0.0);
        let actuators: Vec<Actuator> = joints.iter().map(|j| j.actuator()).collect();
        let kinds: Vec<JointKind> = joints.iter().map(|j| j.kind).collect();
        let encoders: Vec<Encoder> = joints
            .iter()
            .map(|j| j.encoder(self.sensors.encoder_bits))
            .collect();
        let coms: Vec<DVec3> = joints
            .iter()
            .map(|j| DVec3::from_array(j.link_com_m))
            .collect();
        let chain = self.chain();
        let mut boom = Boom {
            dt_s: 1.0 / self.control.rate_hz,
            chain,
            joint_count: joints.len(),
            machine_hash: 0,
            joint_names: self
                .joints
                .names()
                .into_iter()
                .map(str::to_string)
                .collect(),
            joint_kinds: per_joint(&kinds, JointKind::Revolute),
            link_mass_kg: each(&|j| j.link_mass_kg, 0.0),
            link_com_m: per_joint(&coms, DVec3::ZERO),
            actuators: per_joint(&actuators, Actuator::UNUSED),
            q_min: si(|j| j.limits().0),
            q_max: si(|j| j.limits().1),
            q_home: si(|j| j.limits().2),
            valve_a_limit_m3s: each(&|j| lpm_to_m3s(j.valve_a_limit_lpm), 1.0),
            valve_b_limit_m3s: each(&|j| lpm_to_m3s(j.valve_b_limit_lpm), 1.0),
            encoders: per_joint(&encoders, Encoder::new(self.sensors.encoder_bits)),
            pump_limit: self.pump.schedule(),
            supply_m3s: lpm_to_m3s(self.pump.supply_lpm),
            ls_margin_pa: bar_to_pa(self.pump.ls_margin_bar),
            max_pressure_pa: bar_to_pa(self.pump.max_pressure_bar),
            supply: self.pump.supply(),
            path: self.trajectory.path(&self.joints, chain),
            obstacle: self.plant.obstacle_si(),
        };
        boom.machine_hash = boom.machine_hash_of();
        boom
    }
}

impl Boom {
    /// The fingerprint of the machine: FNV-1a (64 bit) over a canonical
    /// description of it — the joint count; per joint its name, kind,
    /// origin, frame rotation, axis, limits, link mass and centre of mass,
    /// valve limits and actuator (every parameter, linkage included); the
    /// tool — each number as its IEEE-754 bits, little-endian, in that order
    /// (see the code for the exact bytes). The path, the pump, the plant
    /// (its obstacle too) and the control rate are not part of it: two runs
    /// of one machine on different tasks share it. Never 0.
    pub fn machine_hash_of(&self) -> u64 {
        let mut h = Fnv::default();
        h.count(self.joint_count);
        for j in self.joints() {
            self.hash_joint(j, &mut h);
        }
        h.vec(self.chain.tool);
        h.0.max(1)
    }

    /// Joint `j`'s part of the fingerprint: name, kind, frame, limits,
    /// link, valves, encoder, actuator.
    fn hash_joint(&self, j: usize, h: &mut Fnv) {
        let joint = &self.chain.joints[j];
        h.bytes(self.joint_names[j].as_bytes());
        h.count(match self.joint_kinds[j] {
            JointKind::Revolute => 0,
            JointKind::Prismatic => 1,
        });
        h.vec(joint.origin);
        for column in joint.rotation.to_cols_array() {
            h.f64(column);
        }
        h.vec(joint.axis);
        h.f64s(&[
            self.q_min[j],
            self.q_max[j],
            self.link_mass_kg[j],
            self.valve_a_limit_m3s[j],
            self.valve_b_limit_m3s[j],
        ]);
        h.vec(self.link_com_m[j]);
        let (counts, low, span, wraps) = self.encoders[j].describe();
        h.count(counts as usize);
        h.f64s(&[low, span]);
        h.count(wraps as usize);
        match &self.actuators[j] {
            Actuator::Motor(m) => {
                h.count(0);
                h.f64s(&[m.displacement_m3, m.gear_ratio, m.volumetric_efficiency]);
            }
            Actuator::Cylinder(c) => {
                h.count(1);
                hash_cylinder(c, h);
            }
        }
    }

    /// The machine's joint slots: `0..joint_count`.
    pub fn joints(&self) -> std::ops::Range<usize> {
        0..self.joint_count
    }
}

/// A cylinder's part of the fingerprint: its areas, count, lengths and
/// linkage, each form tagged.
fn hash_cylinder(c: &Cylinder, h: &mut Fnv) {
    h.f64s(&[c.area_a_m2, c.area_b_m2, c.count, c.x0_m, c.stroke_m]);
    match &c.linkage {
        Linkage::Triangle {
            l1_m,
            l2_m,
            qcc_offset_rad,
            qcc_sign,
        } => {
            h.count(0);
            h.f64s(&[*l1_m, *l2_m, *qcc_offset_rad, *qcc_sign]);
        }
        Linkage::Pins {
            base_m,
            rod_m,
            axis,
        } => {
            h.count(1);
            h.f64s(base_m);
            h.f64s(rod_m);
            h.f64s(axis);
        }
        Linkage::Direct { ratio, q_retracted } => {
            h.count(2);
            h.f64s(&[*ratio, *q_retracted]);
        }
        Linkage::Table { len, q, length_m } => {
            h.count(3);
            h.count(*len);
            h.f64s(&q[..*len]);
            h.f64s(&length_m[..*len]);
        }
    }
}

/// FNV-1a, 64 bit: the machine's fingerprint ([`Boom::machine_hash_of`]).
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
        // A length ends each field, so "ab","c" and "a","bc" differ.
        self.0 ^= bytes.len() as u64;
        self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
    }
    fn count(&mut self, n: usize) {
        self.bytes(&(n as u64).to_le_bytes());
    }
    fn f64(&mut self, x: f64) {
        self.bytes(&x.to_bits().to_le_bytes());
    }
    fn f64s(&mut self, xs: &[f64]) {
        for &x in xs {
            self.f64(x);
        }
    }
    fn vec(&mut self, v: DVec3) {
        self.f64s(&v.to_array());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::file::{DEFAULT_NAME, DEFAULT_TOML};
    use crate::config::testing::{machine_with, with};

    #[test]
    fn embedded_default_is_valid() {
        let c = Config::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).unwrap();
        let boom = c.boom();
        assert_eq!(boom.dt_s, 1.0e-3);
        assert!((boom.path.end_s() - 18.0).abs() < 1e-12);
    }

    #[test]
    fn a_joint_may_have_its_own_position_sensor() {
        let path = format!(
            "{}/../tests/data/eight-joints.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        let boom = Config::from_file(std::path::Path::new(&path))
            .unwrap()
            .boom();
        assert_eq!(boom.joint_count, 8);
        // telescope2: 16 bits over 1.04 m; telescope: [sensors]' 14 bits
        // over its range and a twentieth beyond each end.
        let fine = boom.encoders[4];
        assert_eq!(fine.count_range(), 1 << 16);
        assert!((fine.resolution_rad() - 1.04 / 65536.0).abs() < 1e-15);
        assert_eq!(fine.counts(-0.02), 0);
        let coarse = boom.encoders[3];
        assert_eq!(coarse.count_range(), 1 << 14);
        assert!((coarse.resolution_rad() - 1.2 * 1.1 / 16384.0).abs() < 1e-15);
        // A revolute joint's encoder covers a turn.
        assert_eq!(boom.encoders[0].count_range(), 1 << 14);
        let check = |by: &str, key: &str, says: &str| {
            let text = std::fs::read_to_string(&path).unwrap();
            let text = text.replacen("range_m = [-0.02, 1.02]", by, 1);
            let e = Config::from_toml_str(&text, &path).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(e.problem.contains(says), "{e}");
        };
        check(
            "range_m = [0.1, 1.02]",
            "joints.telescope2.sensor.range_m",
            "does not contain",
        );
        let e = machine_with(
            "x88",
            "[joints.lift.cylinder]",
            "[joints.lift.sensor]\nrange_m = [0.0, 1.0]\n[joints.lift.cylinder]",
        )
        .unwrap_err();
        assert_eq!(e.key, "joints.lift.sensor.range_m", "{e}");
        let e = machine_with(
            "x88",
            "[joints.lift.cylinder]",
            "[joints.lift.sensor]\nencoder_bits = 30\n[joints.lift.cylinder]",
        )
        .unwrap_err();
        assert_eq!(e.key, "joints.lift.sensor.encoder_bits", "{e}");
        // The sensor is part of the machine.
        let plain = machine_with("x88", "[control]", "[control]")
            .unwrap()
            .boom();
        let finer = machine_with(
            "x88",
            "[joints.lift.cylinder]",
            "[joints.lift.sensor]\nencoder_bits = 16\n[joints.lift.cylinder]",
        )
        .unwrap()
        .boom();
        assert_eq!(finer.encoders[1].count_range(), 1 << 16);
        assert_ne!(finer.machine_hash, plain.machine_hash);
    }

    #[test]
    fn the_machine_hash_is_the_machines_not_the_tasks() {
        let x88 = Config::embedded_default().boom();
        assert_eq!(x88.machine_hash, x88.machine_hash_of());
        // Pinned: a remote controller is configured with this value
        // (`check-config` prints it); a change of the fingerprint's bytes
        // must be deliberate, and said in the docs.
        assert_eq!(x88.machine_hash, 0x69bd_07b0_8237_a8a8);
        // Another pump or another path: the same machine.
        let pump = machine_with("x88", "limit_lpm = 120.0", "limit_lpm = 100.0").unwrap();
        assert_eq!(pump.boom().machine_hash, x88.machine_hash);
        // Another link length or valve: another machine.
        for (from, to) in [
            ("valve_a_limit_lpm = 130.0", "valve_a_limit_lpm = 131.0"),
            ("origin_m = [0.0, 2.30, 0.0]", "origin_m = [0.0, 2.35, 0.0]"),
        ] {
            let other = machine_with("x88", from, to).unwrap().boom();
            assert_ne!(other.machine_hash, x88.machine_hash, "{from}");
        }
        let names: Vec<u64> = ["x88", "excavator", "patu"]
            .iter()
            .map(|n| {
                machine_with(n, "[control]", "[control]")
                    .unwrap()
                    .boom()
                    .machine_hash
            })
            .collect();
        assert!(names[0] != names[1] && names[1] != names[2] && names[0] != names[2]);
    }

    #[test]
    fn the_obstacle_is_on_the_boom_in_si_and_not_in_the_machine_hash() {
        let x88 = Config::embedded_default().boom();
        assert_eq!(x88.obstacle, None);
        let boxed = with(
            "[trajectory]",
            "[plant.obstacle]\nshape = \"box\"\nmin_m = [-0.5, 4.0, -2.0]\nmax_m = [0.5, 5.0, 0.0]\nstiffness_kn_per_mm = 20.0\n\n[trajectory]",
        )
        .unwrap()
        .boom();
        let shape = Obstacle::Box {
            min_m: [-0.5, 4.0, -2.0],
            max_m: [0.5, 5.0, 0.0],
        };
        assert_eq!(boxed.obstacle, Some((shape, 2.0e7)));
        assert_eq!(boxed.machine_hash, x88.machine_hash);
        assert_eq!(
            Boom {
                obstacle: None,
                ..boxed
            },
            x88
        );
    }
}
