//! The configuration: parsed once into typed structs, validated at start-up.
//!
//! Units in the file are the ones engineers read off data sheets (degrees,
//! l/min, bar, mm, cm³) and every key says its unit; [`Config::boom`] turns the
//! whole file into SI once, so no stage converts anything in its loop.
//!
//! Unknown keys, missing keys, wrong types, non-finite or out-of-range numbers
//! and geometry that cannot be built are all [`ConfigError`]s that name the
//! file, the key (with its line where it can be found) and the problem.

use serde::Deserialize;
use std::fmt;
use std::path::Path;

use crate::JOINTS;
use crate::hydraulics::{Actuator, Cylinder, Motor};
use crate::kinematics::Geometry;
use crate::schedule::PumpSchedule;
use crate::trajectory::{Path as TrajectoryPath, SquarePath, Waypoint, WaypointPath};
use crate::units::{bar_to_pa, cm3_to_m3, deg_to_rad, lpm_to_m3s, mm_to_m};

/// The default configuration: the RamBooms X88-series boom, embedded so that
/// every command runs with no arguments.
pub const DEFAULT_TOML: &str = include_str!("../../config/x88.toml");
/// The name reported for the embedded default in error messages.
pub const DEFAULT_NAME: &str = "<embedded config/x88.toml>";

/// Joint names in order; also the keys under `[joints]`.
pub const JOINT_NAMES: [&str; JOINTS] = ["slew", "lift", "dipper", "tilt"];

/// A configuration error: which file, which key, where, and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file the configuration came from.
    pub file: String,
    /// Dotted key path, e.g. `joints.lift.cylinder.rod_mm` (empty for syntax errors).
    pub key: String,
    /// 1-based line of the key, where it could be located.
    pub line: Option<usize>,
    /// What is wrong.
    pub problem: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid configuration {}", self.file)?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": key `{}`", self.key)?;
        }
        write!(f, ": {}", self.problem)
    }
}

impl std::error::Error for ConfigError {}

/// The whole configuration file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Loop rate.
    pub control: ControlConfig,
    /// Base and link lengths.
    pub geometry: GeometryConfig,
    /// The four joints with their actuators and valve sections.
    pub joints: JointsConfig,
    /// Valve sections, common to all.
    pub valves: ValvesConfig,
    /// Supply unit and the algorithm's flow limit.
    pub pump: PumpConfig,
    /// Inverse kinematics parameters.
    pub ik: IkConfig,
    /// Valve controller gains.
    pub valve_control: ValveControlConfig,
    /// Sensor resolution and filtering.
    pub sensors: SensorsConfig,
    /// Simulated plant parameters (ignored by real I/O).
    pub plant: PlantConfig,
    /// The square path.
    pub trajectory: TrajectoryConfig,
    /// How `s_dot` is chosen (optional; default: the paper's pointwise rule).
    #[serde(default)]
    pub scaling: ScalingConfig,
    /// The multi-process stack (optional; defaults shown in `config/x88.toml`).
    #[serde(default)]
    pub stack: StackConfig,
    /// The UDP bridge (`[plant] kind = "udp"`; optional, defaults in `config/x88.toml`).
    #[serde(default)]
    pub udp: UdpConfig,
    /// The CANopen/SocketCAN bridge (`[plant] kind = "socketcan"`; optional).
    #[serde(default)]
    pub can: CanConfig,
    /// The Zenoh bridge: remote monitoring and guarded remote input
    /// (optional; off unless enabled here or by `flowbound launch --zenoh`).
    #[serde(default)]
    pub zenoh: ZenohConfig,
}

/// How the Zenoh bridge joins the network.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// A peer: listens (loopback by default) and connects to `connect`.
    #[default]
    Peer,
    /// A client of a Zenoh router (or peer) at `connect`; listens nowhere.
    Client,
}

/// The topics the Zenoh bridge can publish, by their key's last chunk
/// (`flowbound/<run name>/<topic>`).
pub const ZENOH_TOPICS: [&str; 7] = [
    "joint_state",
    "velocity_demand",
    "path_progress",
    "velocity_command",
    "flow_diagnostics",
    "valve_command",
    "status",
];

/// The loopback endpoint a peer listens on unless told otherwise.
pub const ZENOH_DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// `[zenoh]`: the bridge of the stack to Zenoh, for what crosses machines.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// Start the bridge with the stack (also `flowbound launch --zenoh`).
    pub enabled: bool,
    /// `peer` (default) or `client`.
    pub mode: ZenohMode,
    /// Endpoints to connect to, e.g. `["tcp/192.168.1.20:7447"]`.
    pub connect: Vec<String>,
    /// Endpoints a peer listens on; default loopback only
    /// ([`ZENOH_DEFAULT_LISTEN`]). A client listens nowhere.
    pub listen: Option<Vec<String>>,
    /// Multicast scouting (finding peers on the LAN by themselves): off, so
    /// the bridge talks only to the endpoints it is given.
    pub multicast_scouting: bool,
    /// The run's name in keys (`flowbound/<run name>/…`); empty: the run
    /// folder's name.
    pub run_name: String,
    /// What to publish (from [`ZENOH_TOPICS`]).
    pub topics: Vec<String>,
    /// How often each 1 kHz topic is published, Hz (the latest message at
    /// that rate; the control rate publishes every message). `status` is
    /// published once a second.
    pub publish_hz: f64,
    /// Most remote input messages (`supply_limit` and `stop` together)
    /// accepted per second; more are counted and dropped.
    pub max_input_rate_hz: f64,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig {
            enabled: false,
            mode: ZenohMode::Peer,
            connect: Vec::new(),
            listen: None,
            multicast_scouting: false,
            run_name: String::new(),
            topics: [
                "joint_state",
                "path_progress",
                "flow_diagnostics",
                "valve_command",
                "status",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            publish_hz: 50.0,
            max_input_rate_hz: 10.0,
        }
    }
}

impl ZenohConfig {
    /// The endpoints to listen on, defaults applied.
    pub fn listen_endpoints(&self) -> Vec<String> {
        match (&self.listen, self.mode) {
            (Some(l), _) => l.clone(),
            (None, ZenohMode::Peer) => vec![ZENOH_DEFAULT_LISTEN.to_string()],
            (None, ZenohMode::Client) => Vec::new(),
        }
    }

    /// Checks the section; `key` names the offending key (`zenoh.…`).
    pub fn check(&self, rate_hz: f64) -> Result<(), (String, String)> {
        let e = |k: &str, p: String| Err((format!("zenoh.{k}"), p));
        for (key, list) in [
            ("connect", &self.connect),
            ("listen", self.listen.as_ref().unwrap_or(&Vec::new())),
        ] {
            for ep in list {
                if let Err(p) = check_endpoint(ep) {
                    return e(key, p);
                }
            }
        }
        if self.mode == ZenohMode::Client {
            if self.connect.is_empty() {
                return e(
                    "connect",
                    "a client needs at least one endpoint to connect to".into(),
                );
            }
            if self.listen.as_ref().is_some_and(|l| !l.is_empty()) {
                return e(
                    "listen",
                    "a client listens nowhere: remove it or use mode = \"peer\"".into(),
                );
            }
        }
        if let Err(p) = check_run_name(&self.run_name, true) {
            return e("run_name", p);
        }
        for (i, t) in self.topics.iter().enumerate() {
            if !ZENOH_TOPICS.contains(&t.as_str()) {
                return e(
                    "topics",
                    format!(
                        "`{t}` is not a topic; choose from {}",
                        ZENOH_TOPICS.join(", ")
                    ),
                );
            }
            if self.topics[..i].contains(t) {
                return e("topics", format!("`{t}` appears twice"));
            }
        }
        if !(self.publish_hz.is_finite() && self.publish_hz > 0.0 && self.publish_hz <= rate_hz) {
            return e(
                "publish_hz",
                format!(
                    "must be > 0 and at most the control rate ({rate_hz} Hz), got {}",
                    self.publish_hz
                ),
            );
        }
        if !(self.max_input_rate_hz.is_finite()
            && self.max_input_rate_hz > 0.0
            && self.max_input_rate_hz <= 1000.0)
        {
            return e(
                "max_input_rate_hz",
                format!("must be > 0 and ≤ 1000, got {}", self.max_input_rate_hz),
            );
        }
        Ok(())
    }
}

/// Checks a Zenoh endpoint as the bridge accepts it: `tcp/HOST:PORT` (the
/// bridge is built with the TCP transport only).
pub fn check_endpoint(ep: &str) -> Result<(), String> {
    let Some(addr) = ep.strip_prefix("tcp/") else {
        return Err(format!(
            "`{ep}` is not a TCP endpoint (`tcp/HOST:PORT`, e.g. `{ZENOH_DEFAULT_LISTEN}`)"
        ));
    };
    let ok = match addr.rsplit_once(':') {
        Some((host, port)) => {
            !host.is_empty() && port.parse::<u16>().is_ok() && !host.contains(['/', '?', '#', ' '])
        }
        None => false,
    };
    if ok {
        Ok(())
    } else {
        Err(format!("`{ep}`: expected `tcp/HOST:PORT`"))
    }
}

/// Checks a run name for use as one chunk of a key expression: letters,
/// digits, `_`, `-`, `.`; `empty_ok` allows "" (meaning "the default").
pub fn check_run_name(name: &str, empty_ok: bool) -> Result<(), String> {
    if name.is_empty() {
        return if empty_ok {
            Ok(())
        } else {
            Err("must not be empty".into())
        };
    }
    if name.len() > 64 {
        return Err(format!("`{name}` is longer than 64 characters"));
    }
    if name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
    {
        Ok(())
    } else {
        Err(format!(
            "`{name}`: only letters, digits, `_`, `-` and `.` (it is a chunk of a Zenoh key)"
        ))
    }
}

/// How the UDP bridge paces the loop.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum UdpClock {
    /// Tick on the bridge's own clock (absolute deadlines) and take the
    /// newest sensor datagram at each tick.
    #[default]
    Own,
    /// Publish a frame as each sensor datagram arrives (the remote is the clock).
    Remote,
}

/// `[udp]`: the hardware-in-the-loop bridge.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct UdpConfig {
    /// Local address the bridge receives sensor datagrams on.
    pub bind: String,
    /// Address valve-command datagrams go to.
    pub peer: String,
    /// Who paces the loop.
    pub clock: UdpClock,
    /// With no valid sensor datagram for this many periods the frame goes
    /// out marked invalid and neutral commands are sent.
    pub timeout_periods: u32,
}

impl Default for UdpConfig {
    fn default() -> Self {
        UdpConfig {
            bind: "127.0.0.1:7300".into(),
            peer: "127.0.0.1:7301".into(),
            clock: UdpClock::Own,
            timeout_periods: 3,
        }
    }
}

/// `[can]`: CANopen encoders and CAN valve electronics.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CanConfig {
    /// SocketCAN interface, e.g. `can0`.
    pub interface: String,
    /// CANopen node ID of each joint's absolute encoder (1..=127), joint order.
    pub encoder_node_ids: [u8; 4],
    /// An encoder whose position PDO is older than this is stale, ms.
    pub encoder_timeout_ms: f64,
    /// A node whose heartbeat is older than this is lost, ms.
    pub heartbeat_timeout_ms: f64,
    /// CAN ID of the spool command frame (11-bit).
    pub valve_command_id: u32,
    /// Byte offset of each section's signed 16-bit little-endian command in
    /// the frame, joint order.
    pub valve_command_offsets: [u8; 4],
    /// Command value at full spool (±1.0 ↦ ±full_scale).
    pub valve_command_full_scale: i16,
    /// CAN ID of the command-timeout heartbeat the valve electronics watch.
    pub valve_heartbeat_id: u32,
    /// Period of that heartbeat, ms.
    pub valve_heartbeat_period_ms: f64,
}

impl Default for CanConfig {
    fn default() -> Self {
        CanConfig {
            interface: "can0".into(),
            encoder_node_ids: [1, 2, 3, 4],
            encoder_timeout_ms: 20.0,
            heartbeat_timeout_ms: 500.0,
            valve_command_id: 0x210,
            valve_command_offsets: [0, 2, 4, 6],
            valve_command_full_scale: 1000,
            valve_heartbeat_id: 0x710,
            valve_heartbeat_period_ms: 50.0,
        }
    }
}

/// `[stack]`: deadlines and real-time settings of the multi-process stack.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// A downstream stage whose input has not arrived this many control
    /// periods after the previous one treats it as missing (the valve stage
    /// then commands neutral spools).
    pub input_deadline_periods: f64,
    /// The plant's own watchdog: with no valid valve command for this many
    /// periods it puts the spools to neutral.
    pub command_timeout_periods: u32,
    /// Run with SCHED_FIFO, mlockall and the `/dev/cpu_dma_latency` hold
    /// (default; `flowbound launch --no-rt` runs without). Where the system
    /// refuses, the launch says so in one line and runs on.
    pub realtime: bool,
    /// SCHED_FIFO priorities: plant (the clock, highest), sensing, ik, flow,
    /// valve. By default each stage outranks the one before it, so a stage
    /// woken by its input preempts its publisher at once instead of waiting
    /// for it to finish its cycle (the hop costs only the wake-up).
    pub priorities: [i32; 5],
    /// Optional CPU per stage in the same order; empty for no pinning.
    pub cpus: Vec<usize>,
    /// How the stages are deployed (also `flowbound launch --deployment`).
    pub deployment: Deployment,
    /// What the clock does after a stall longer than a period.
    pub overrun: Overrun,
    /// Warm-up before the path starts: at least this many periods with the
    /// boom at rest, and until every stage has answered on time for 100
    /// periods in a row (0: none).
    pub warmup_periods: u32,
    /// Extra stage processes started and supervised with the five
    /// (`[[stack.stage]]`).
    pub stage: Vec<ExtraStage>,
}

impl StackConfig {
    /// The stages `priorities` and `cpus` list, in their order.
    pub const BUILT_IN_ORDER: [&'static str; 5] = ["plant", "sensing", "ik", "flow", "valve"];

    /// The SCHED_FIFO priority and CPU of stage `name`: a built-in stage's
    /// from `priorities` and `cpus`, an extra stage's from its
    /// `[[stack.stage]]`; any other stage gets the valve stage's priority
    /// and no CPU.
    pub fn priority_and_cpu(&self, name: &str) -> (i32, Option<usize>) {
        let valve = Self::BUILT_IN_ORDER.len() - 1;
        match Self::BUILT_IN_ORDER.iter().position(|n| *n == name) {
            Some(i) => (self.priorities[i], self.cpus.get(i).copied()),
            None => self
                .stage
                .iter()
                .find(|x| x.name == name)
                .map(|x| (x.priority, x.cpu))
                .unwrap_or((self.priorities[valve], None)),
        }
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        StackConfig {
            input_deadline_periods: 1.5,
            command_timeout_periods: 2,
            realtime: true,
            priorities: [80, 76, 77, 78, 79],
            cpus: Vec::new(),
            deployment: Deployment::Processes,
            overrun: Overrun::Skip,
            warmup_periods: 200,
            stage: Vec::new(),
        }
    }
}

/// `[scaling]`: how the flow stage chooses `s_dot`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ScalingConfig {
    /// `pointwise` (the paper's Algorithm 1, every cycle on its own) or
    /// `lookahead` (bounded path acceleration, planned speed-up).
    pub mode: ScalingMode,
    /// Largest `s_dot` (≥ 1): how much faster than nominal the path may go
    /// where the flow allows (lookahead only).
    pub max_speed_factor: f64,
    /// Largest `|s̈|`, 1/s² (> 0; `inf` for unbounded; lookahead and plan).
    pub max_path_accel: f64,
    /// How far ahead the lookahead looks, s of path (> 0).
    pub horizon_s: f64,
    /// The lookahead plans this fraction below the flow-limited curve of the
    /// reference path, so that the measured-state bound (always applied)
    /// rarely has to cut in ([0, 0.5)).
    pub plan_margin: f64,
}

impl Default for ScalingConfig {
    fn default() -> Self {
        ScalingConfig {
            mode: ScalingMode::Pointwise,
            max_speed_factor: 1.0,
            max_path_accel: 2.0,
            horizon_s: 1.0,
            plan_margin: 0.02,
        }
    }
}

/// `[scaling] mode`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ScalingMode {
    /// Algorithm 1 on the measured state, each cycle on its own (the paper).
    #[default]
    Pointwise,
    /// Algorithm 1 as the safety bound, plus the planned curve ahead, a
    /// bounded path acceleration and a speed-up factor.
    Lookahead,
}

/// How the same stage code is deployed (`[stack] deployment`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Deployment {
    /// One process per stage over iceoryx2: isolation (the default).
    #[default]
    Processes,
    /// One process, one thread per stage, the same iceoryx2 ports.
    Threads,
    /// One real-time thread, clocked like the plant, calling the stages in
    /// order every period: the highest rates.
    Lockstep,
}

impl Deployment {
    /// The name used in config files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Deployment::Processes => "processes",
            Deployment::Threads => "threads",
            Deployment::Lockstep => "lockstep",
        }
    }
}

/// What the clock does after a stall of k > 1 periods (`[stack] overrun`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Overrun {
    /// Resume at the next period boundary; the boom integrates the held
    /// command over the skipped periods, which are counted.
    #[default]
    Skip,
    /// Run the missed periods back to back (every one of them late).
    CatchUp,
}

/// One `[[stack.stage]]` entry: an extra stage process under supervision.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExtraStage {
    /// Its name (histograms, report, ready marker): letters, digits, `-`, `_`.
    pub name: String,
    /// Its binary: an absolute path, or relative to the folder of the
    /// `flowbound` binaries (e.g. `examples/pressure_guard`).
    pub binary: String,
    /// SCHED_FIFO priority under `--rt` (1–99).
    #[serde(default = "default_extra_priority")]
    pub priority: i32,
    /// CPU to pin it to, if any.
    #[serde(default)]
    pub cpu: Option<usize>,
    /// Its own options, passed after `--`.
    #[serde(default)]
    pub args: Vec<String>,
}

fn default_extra_priority() -> i32 {
    75
}

/// `[control]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Control rate, Hz (1000 for the real-time stack).
    pub rate_hz: f64,
}

/// `[geometry]`: the planar chain in the boom's vertical plane.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GeometryConfig {
    /// Height of the lift pivot above the slew bearing, m.
    pub base_height_m: f64,
    /// Radial offset of the lift pivot from the slew axis, m.
    pub base_radial_m: f64,
    /// Lift pivot to dipper pivot, m.
    pub boom_m: f64,
    /// Dipper pivot to tool pivot, m.
    pub dipper_m: f64,
    /// Tool pivot to tool tip (TCP), m.
    pub tool_m: f64,
}

/// `[joints]`: one table per joint, in kinematic order.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JointsConfig {
    /// Slew (rotation about the vertical axis), driven by a motor.
    pub slew: JointConfig,
    /// Lift (boom), driven by two parallel cylinders.
    pub lift: JointConfig,
    /// Dipper (stick).
    pub dipper: JointConfig,
    /// Tool tilt (the hammer).
    pub tilt: JointConfig,
}

impl JointsConfig {
    /// The joints in kinematic order.
    pub fn as_array(&self) -> [&JointConfig; JOINTS] {
        [&self.slew, &self.lift, &self.dipper, &self.tilt]
    }
}

/// One joint: limits, home pose, its valve section and its actuator.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// Lower joint limit, degrees.
    pub min_deg: f64,
    /// Upper joint limit, degrees.
    pub max_deg: f64,
    /// Home pose, degrees: where the simulated boom rests and the seed of the
    /// start-pose solution.
    pub home_deg: f64,
    /// Valve section flow at full spool toward the A side, l/min.
    pub valve_a_limit_lpm: f64,
    /// Valve section flow at full spool toward the B side, l/min.
    pub valve_b_limit_lpm: f64,
    /// Hydraulic motor (exactly one of `motor` and `cylinder`).
    pub motor: Option<MotorConfig>,
    /// Cylinder in a closed chain (exactly one of `motor` and `cylinder`).
    pub cylinder: Option<CylinderConfig>,
}

/// A slew motor with gearing, eq. (5).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotorConfig {
    /// Displacement, cm³ per revolution.
    pub displacement_cm3: f64,
    /// Transmission ratio R_t (joint turns per motor turn), e.g. 0.01 for 1:100.
    pub gear_ratio: f64,
    /// Volumetric efficiency, (0, 1].
    pub volumetric_efficiency: f64,
}

/// A cylinder (or set of identical parallel cylinders) in a closed chain.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CylinderConfig {
    /// Bore (piston) diameter, mm.
    pub bore_mm: f64,
    /// Rod diameter, mm.
    pub rod_mm: f64,
    /// Number of identical cylinders in parallel on one valve section.
    pub count: u32,
    /// Closed-chain length L1 (joint to one cylinder mount), m.
    pub l1_m: f64,
    /// Closed-chain length L2 (joint to the other mount), m.
    pub l2_m: f64,
    /// Fully retracted pin-to-pin length x0, m.
    pub x0_m: f64,
    /// Stroke, m.
    pub stroke_m: f64,
    /// Closed-chain angle at joint angle 0, degrees: `q_cc = offset + sign·q`.
    pub qcc_offset_deg: f64,
    /// +1 or −1: `q_cc = offset + sign·q`.
    pub qcc_sign: f64,
}

/// `[valves]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValvesConfig {
    /// Spool dead-zone per direction as a fraction of the command, [0, 0.9].
    pub dead_zone: f64,
    /// First-order spool time constant, s.
    pub spool_time_constant_s: f64,
}

/// `[pump]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PumpConfig {
    /// Flow the supply unit delivers, l/min.
    pub supply_lpm: f64,
    /// Flow limit the scaling algorithm enforces, l/min.
    pub limit_lpm: f64,
    /// Optional time-varying limit: `[[t_s, lpm], ...]`, strictly increasing
    /// times, linearly interpolated, held constant outside. Replaces `limit_lpm`.
    #[serde(default)]
    pub limit_schedule: Option<Vec<[f64; 2]>>,
    /// Load-sensing margin above the highest load pressure, bar.
    pub ls_margin_bar: f64,
    /// Relief (maximum) pressure, bar.
    pub max_pressure_bar: f64,
}

/// `[ik]`: weighted pseudo-inverse and closed-loop resolved-rate control.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IkConfig {
    /// w in eq. (10): the extra weight at a joint limit (≥ 0).
    pub limit_weight: f64,
    /// λ in eq. (10): slope of the sigmoid, 1/rad (> 0).
    pub limit_slope_per_rad: f64,
    /// K_p of the resolved-rate loop: TCP velocity per metre of error, 1/s.
    pub position_gain_per_s: f64,
}

/// `[valve_control]`: P control plus velocity feed-forward.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValveControlConfig {
    /// Joint position gain: rad/s of correction per rad of error, 1/s.
    pub position_gain_per_s: f64,
    /// Anti-windup: the joint reference stays within this of the measurement, degrees.
    pub max_position_error_deg: f64,
    /// Below this normalized flow the dead-zone inversion blends linearly to
    /// zero, so the spool does not chatter across the dead-zone at rest.
    pub dead_zone_blend: f64,
    /// Spool-lag compensation: the velocity feed-forward leads by this much
    /// (its filtered rate times this), s; 0 (the default) is off.
    #[serde(default)]
    pub lead_time_s: f64,
    /// Time constant of the filter on the feed-forward's rate, s.
    #[serde(default = "default_lead_filter_s")]
    pub lead_filter_s: f64,
}

fn default_lead_filter_s() -> f64 {
    0.02
}

/// `[sensors]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SensorsConfig {
    /// Absolute encoder resolution, bits per turn (14 for WV58MR).
    pub encoder_bits: u32,
    /// Pressure ADC resolution, bits.
    pub pressure_bits: u32,
    /// Pressure transducer full scale, bar.
    pub pressure_full_scale_bar: f64,
    /// Cut-off of the velocity estimate's low-pass filter, Hz.
    pub velocity_filter_hz: f64,
}

/// Which first process of the stack talks to the boom.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum PlantKind {
    /// The built-in simulator (`flowbound-plant`).
    #[default]
    Sim,
    /// A UDP hardware-in-the-loop bridge to a remote real-time controller.
    Udp,
    /// A CANopen/SocketCAN bridge to the boom's encoders and valve electronics.
    Socketcan,
}

impl PlantKind {
    /// Every kind.
    pub const ALL: [PlantKind; 3] = [PlantKind::Sim, PlantKind::Udp, PlantKind::Socketcan];

    /// Its name in configuration files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            PlantKind::Sim => "sim",
            PlantKind::Udp => "udp",
            PlantKind::Socketcan => "socketcan",
        }
    }

    /// The kind called `name`.
    pub fn from_name(name: &str) -> Option<PlantKind> {
        PlantKind::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// `[plant]`: which plant runs, and the simulator's physical parameters.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// `sim` (default), `udp` or `socketcan`.
    #[serde(default)]
    pub kind: PlantKind,
    /// Boom mass (centre at mid-link), kg.
    pub boom_mass_kg: f64,
    /// Dipper mass (centre at mid-link), kg.
    pub dipper_mass_kg: f64,
    /// Tool (hammer) mass (centre at mid-link), kg.
    pub tool_mass_kg: f64,
    /// Pressure drop across each valve's pressure compensator, bar.
    pub compensator_dp_bar: f64,
    /// Friction and back-pressure added to every load pressure, bar.
    pub friction_pressure_bar: f64,
}

/// `[trajectory] kind`: which path the tool follows.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryKind {
    /// A closed polygon of rest-to-rest segments (`corners_m`,
    /// `segment_time_s`, `rest_time_s`).
    #[default]
    Polygon,
    /// Waypoints, inline (`[[trajectory.waypoints]]`) or from a CSV `file`.
    Waypoints,
}

/// `[trajectory]`: the path, a polygon or waypoints.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryConfig {
    /// `polygon` (default) or `waypoints`.
    #[serde(default)]
    pub kind: TrajectoryKind,
    /// Polygon: the corners `[x, y, z]`, m, in the base frame (y away from
    /// the base, z up). The path starts at the first and returns to it.
    #[serde(default)]
    pub corners_m: Vec<[f64; 3]>,
    /// Polygon: travel time of each segment at `s_dot = 1`, s.
    pub segment_time_s: Option<f64>,
    /// Polygon: rest after each segment, s.
    pub rest_time_s: Option<f64>,
    /// Waypoints: the tool returns to its start (the last waypoint repeats
    /// the first).
    #[serde(default)]
    pub closed: bool,
    /// Waypoints: a CSV file (absolute, or relative to the configuration
    /// file) with the header `duration_s,x_m,y_m,z_m,dwell_s`.
    pub file: Option<String>,
    /// Waypoints, inline (`[[trajectory.waypoints]]`), or as read from `file`.
    #[serde(default)]
    pub waypoints: Vec<WaypointConfig>,
    /// Where each waypoint was read from, for errors: the CSV file and line
    /// of each row (empty when inline).
    #[serde(skip)]
    pub waypoint_lines: Vec<SourceLine>,
}

/// One waypoint: reached `duration_s` after the previous one (after its
/// dwell), at `x_m, y_m, z_m`, held `dwell_s` (0: passed at speed).
#[derive(Debug, Clone, Copy, Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WaypointConfig {
    /// Travel time from the previous waypoint at `s_dot = 1`, s; 0 for the first.
    pub duration_s: f64,
    /// Base-frame x, m.
    pub x_m: f64,
    /// Base-frame y (away from the base), m.
    pub y_m: f64,
    /// Base-frame z (up), m.
    pub z_m: f64,
    /// Stop here this long, s; 0 passes through with continuous velocity.
    #[serde(default)]
    pub dwell_s: f64,
}

/// Where a value was read: a file and a 1-based line.
pub type SourceLine = (String, usize);

/// The CSV columns of a waypoint file, in their usual order.
pub const WAYPOINT_COLUMNS: [&str; 5] = ["duration_s", "x_m", "y_m", "z_m", "dwell_s"];

/// Reads a waypoint CSV (`file` names it in errors): a header naming the
/// columns of [`WAYPOINT_COLUMNS`] (any order; `dwell_s` may be left out),
/// then one waypoint per line. A bad row is an error naming the file, the
/// line and the column.
pub fn parse_waypoints_csv(
    text: &str,
    file: &str,
) -> Result<(Vec<WaypointConfig>, Vec<SourceLine>), ConfigError> {
    let at = |line: usize, key: &str, problem: String| ConfigError {
        file: file.to_string(),
        key: key.to_string(),
        line: Some(line),
        problem,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let Some((header_line, header)) = lines.next() else {
        return Err(at(
            1,
            "",
            "empty file: expected a header `duration_s,x_m,y_m,z_m,dwell_s`".into(),
        ));
    };
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    for n in &names {
        if !WAYPOINT_COLUMNS.contains(n) {
            return Err(at(
                header_line,
                n,
                format!(
                    "unknown column (the columns are {})",
                    WAYPOINT_COLUMNS.join(",")
                ),
            ));
        }
    }
    let column = |name: &str| names.iter().position(|n| *n == name);
    for required in &WAYPOINT_COLUMNS[..4] {
        if column(required).is_none() {
            return Err(at(header_line, required, "missing column".into()));
        }
    }
    let (mut rows, mut where_) = (Vec::new(), Vec::new());
    for (line, text) in lines {
        let cells: Vec<&str> = text.split(',').map(str::trim).collect();
        if cells.len() != names.len() {
            return Err(at(
                line,
                "",
                format!("{} values for {} columns", cells.len(), names.len()),
            ));
        }
        let value = |name: &str| -> Result<f64, ConfigError> {
            let Some(i) = column(name) else {
                return Ok(0.0);
            };
            let v: f64 = cells[i]
                .parse()
                .map_err(|_| at(line, name, format!("`{}` is not a number", cells[i])))?;
            if !v.is_finite() {
                return Err(at(line, name, format!("must be finite, got {v}")));
            }
            Ok(v)
        };
        rows.push(WaypointConfig {
            duration_s: value("duration_s")?,
            x_m: value("x_m")?,
            y_m: value("y_m")?,
            z_m: value("z_m")?,
            dwell_s: value("dwell_s")?,
        });
        where_.push((file.to_string(), line));
    }
    Ok((rows, where_))
}

impl TrajectoryConfig {
    /// The waypoints for the path.
    pub fn waypoint_list(&self) -> Vec<Waypoint> {
        self.waypoints
            .iter()
            .map(|w| Waypoint {
                duration_s: w.duration_s,
                position: [w.x_m, w.y_m, w.z_m],
                dwell_s: w.dwell_s,
            })
            .collect()
    }

    /// The error for waypoint `i` (0-based): at its CSV line, or at
    /// `trajectory.waypoints` of the configuration `file`.
    pub fn waypoint_error(&self, file: &str, i: usize, problem: String) -> ConfigError {
        match self.waypoint_lines.get(i) {
            Some((csv, line)) => ConfigError {
                file: csv.clone(),
                key: format!("row {}", i + 1),
                line: Some(*line),
                problem,
            },
            None => err(file, format!("trajectory.waypoints[{i}]"), problem),
        }
    }
}

/// The configuration turned into SI, ready for the stages.
#[derive(Debug, Clone, PartialEq)]
pub struct Boom {
    /// Control period, s.
    pub dt_s: f64,
    /// Kinematic geometry.
    pub geometry: Geometry,
    /// Actuator per joint.
    pub actuators: [Actuator; JOINTS],
    /// Lower joint limits, rad.
    pub q_min: [f64; JOINTS],
    /// Upper joint limits, rad.
    pub q_max: [f64; JOINTS],
    /// Home pose, rad.
    pub q_home: [f64; JOINTS],
    /// Valve flow at full spool, A side, m³/s.
    pub valve_a_limit_m3s: [f64; JOINTS],
    /// Valve flow at full spool, B side, m³/s.
    pub valve_b_limit_m3s: [f64; JOINTS],
    /// The pump flow limit over time.
    pub pump_limit: PumpSchedule,
    /// Supply flow, m³/s.
    pub supply_m3s: f64,
    /// LS margin, Pa.
    pub ls_margin_pa: f64,
    /// Relief pressure, Pa.
    pub max_pressure_pa: f64,
    /// The path.
    pub path: TrajectoryPath,
}

/// Where a configuration comes from, for error messages.
fn err(file: &str, key: impl Into<String>, problem: impl Into<String>) -> ConfigError {
    ConfigError {
        file: file.to_string(),
        key: key.into(),
        line: None,
        problem: problem.into(),
    }
}

/// 1-based line of a byte offset.
fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// Best-effort line of a dotted key in the TOML text: the `leaf =` line inside
/// the `[parent]` table, or the `[key]` header for tables.
fn find_key_line(text: &str, key: &str) -> Option<usize> {
    let (parent, leaf) = match key.rsplit_once('.') {
        Some((p, l)) => (p, l),
        None => ("", key),
    };
    let leaf = leaf.split('[').next().unwrap_or(leaf);
    let mut table = String::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(h) = line.strip_prefix('[') {
            table = h
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("")
                .trim()
                .to_string();
            if table == key {
                return Some(i + 1);
            }
            continue;
        }
        if table == parent
            && let Some((k, _)) = line.split_once('=')
            && k.trim() == leaf
        {
            return Some(i + 1);
        }
    }
    None
}

/// `name` as given, if absolute; else beside the configuration file `file`
/// (for the embedded default, the working directory).
fn resolve_beside(file: &str, name: &str) -> std::path::PathBuf {
    let p = Path::new(name);
    if p.is_absolute() || file == DEFAULT_NAME {
        return p.to_path_buf();
    }
    Path::new(file)
        .parent()
        .map(|d| d.join(p))
        .unwrap_or_else(|| p.to_path_buf())
}

impl Config {
    /// The embedded default configuration (the X88 boom).
    pub fn embedded_default() -> Self {
        // The embedded file is validated by a unit test; failing here is a build defect.
        Self::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).expect("embedded configuration is valid")
    }

    /// Reads and validates a configuration file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| err(&name, "", format!("cannot read the file: {e}")))?;
        Self::from_toml_str(&text, &name)
    }

    /// Parses and validates configuration text; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::parse(text).map_err(|e| ConfigError {
            file: file.to_string(),
            key: String::new(),
            line: e.span().map(|s| line_of(text, s.start)),
            problem: e.message().to_string(),
        })?;
        let config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            ConfigError {
                file: file.to_string(),
                key: if path == "." { String::new() } else { path },
                line: inner.span().map(|s| line_of(text, s.start)),
                problem: inner.message().to_string(),
            }
        })?;
        let mut config = config;
        config.read_waypoint_file(text, file)?;
        config.validate(file).map_err(|mut e| {
            // Errors at a CSV row already carry its line.
            if e.file == file {
                e.line = find_key_line(text, &e.key);
            }
            e
        })?;
        Ok(config)
    }

    /// `[trajectory] file`: reads the waypoints from it (relative to the
    /// configuration file `file`). Inline waypoints beside it are an error.
    fn read_waypoint_file(&mut self, text: &str, file: &str) -> Result<(), ConfigError> {
        let t = &mut self.trajectory;
        let Some(name) = t.file.clone() else {
            return Ok(());
        };
        let at_key = |problem: String| ConfigError {
            line: find_key_line(text, "trajectory.file"),
            ..err(file, "trajectory.file", problem)
        };
        if t.kind != TrajectoryKind::Waypoints {
            return Err(at_key("is for kind = \"waypoints\", not this kind".into()));
        }
        if !t.waypoints.is_empty() {
            return Err(at_key(
                "give the waypoints inline or in a file, not both".into(),
            ));
        }
        let path = resolve_beside(file, &name);
        let shown = path.display().to_string();
        let csv = std::fs::read_to_string(&path)
            .map_err(|e| at_key(format!("cannot read `{shown}`: {e}")))?;
        let (rows, lines) = parse_waypoints_csv(&csv, &shown)?;
        t.waypoints = rows;
        t.waypoint_lines = lines;
        Ok(())
    }

    /// The configuration text to hand on (the run folder's `config.toml`,
    /// the recording): `text` itself, unless the waypoints come from a
    /// file — then the same configuration with them inline, so the run is
    /// self-contained. Comments are not kept in that case.
    pub fn self_contained_text(&self, text: &str) -> String {
        if self.trajectory.file.is_none() {
            return text.to_string();
        }
        let Ok(mut table) = text.parse::<toml::Table>() else {
            return text.to_string();
        };
        if let Some(toml::Value::Table(t)) = table.get_mut("trajectory") {
            t.remove("file");
            let rows =
                toml::Value::try_from(&self.trajectory.waypoints).expect("waypoints serialize");
            t.insert("waypoints".into(), rows);
        }
        toml::to_string(&table).unwrap_or_else(|_| text.to_string())
    }

    /// Checks `[trajectory]`: the keys of its kind, and only those.
    fn validate_trajectory(&self, file: &str) -> Result<(), ConfigError> {
        let t = &self.trajectory;
        let e = |key: &str, problem: String| err(file, key, problem);
        let unused = |key: &str, kind: &str| {
            e(
                &format!("trajectory.{key}"),
                format!("is for kind = \"{kind}\", not this kind"),
            )
        };
        match t.kind {
            TrajectoryKind::Polygon => {
                if t.file.is_some() {
                    return Err(unused("file", "waypoints"));
                }
                if !t.waypoints.is_empty() {
                    return Err(unused("waypoints", "waypoints"));
                }
                if t.closed {
                    return Err(unused("closed", "waypoints"));
                }
                if t.corners_m.len() < 2 {
                    return Err(e(
                        "trajectory.corners_m",
                        format!("needs at least 2 corners, got {}", t.corners_m.len()),
                    ));
                }
                for (i, c) in t.corners_m.iter().enumerate() {
                    if !c.iter().all(|v| v.is_finite()) {
                        return Err(e(
                            "trajectory.corners_m",
                            format!("corner {i} has a non-finite coordinate"),
                        ));
                    }
                }
                match t.segment_time_s {
                    Some(v) if v.is_finite() && v > 0.0 => {}
                    Some(v) => {
                        return Err(e(
                            "trajectory.segment_time_s",
                            format!("must be > 0, got {v}"),
                        ));
                    }
                    None => {
                        return Err(e(
                            "trajectory.segment_time_s",
                            "missing (a polygon needs it)".into(),
                        ));
                    }
                }
                match t.rest_time_s {
                    Some(v) if v.is_finite() && v >= 0.0 => {}
                    Some(v) => {
                        return Err(e("trajectory.rest_time_s", format!("must be ≥ 0, got {v}")));
                    }
                    None => {
                        return Err(e(
                            "trajectory.rest_time_s",
                            "missing (a polygon needs it)".into(),
                        ));
                    }
                }
            }
            TrajectoryKind::Waypoints => {
                for (key, set) in [
                    ("corners_m", !t.corners_m.is_empty()),
                    ("segment_time_s", t.segment_time_s.is_some()),
                    ("rest_time_s", t.rest_time_s.is_some()),
                ] {
                    if set {
                        return Err(unused(key, "polygon"));
                    }
                }
                if t.waypoints.len() < 2 {
                    return Err(e(
                        "trajectory.waypoints",
                        format!("needs at least 2 waypoints, got {}", t.waypoints.len()),
                    ));
                }
                for (i, w) in t.waypoints.iter().enumerate() {
                    let bad = |problem: String| t.waypoint_error(file, i, problem);
                    let values = [w.duration_s, w.x_m, w.y_m, w.z_m, w.dwell_s];
                    if !values.iter().all(|v| v.is_finite()) {
                        return Err(bad("every value must be finite".into()));
                    }
                    if i == 0 && w.duration_s != 0.0 {
                        return Err(bad(format!(
                            "duration_s: the first waypoint is the start, 0, got {}",
                            w.duration_s
                        )));
                    }
                    if i > 0 && w.duration_s <= 0.0 {
                        return Err(bad(format!(
                            "duration_s: must be > 0, got {}",
                            w.duration_s
                        )));
                    }
                    if w.dwell_s < 0.0 {
                        return Err(bad(format!("dwell_s: must be ≥ 0, got {}", w.dwell_s)));
                    }
                }
                let (first, last) = (&t.waypoints[0], &t.waypoints[t.waypoints.len() - 1]);
                let gap = ((first.x_m - last.x_m).powi(2)
                    + (first.y_m - last.y_m).powi(2)
                    + (first.z_m - last.z_m).powi(2))
                .sqrt();
                if t.closed && gap > 1e-6 {
                    return Err(t.waypoint_error(
                        file,
                        t.waypoints.len() - 1,
                        format!(
                            "closed = true: the last waypoint must be the first again, it is {:.1} mm away",
                            gap * 1e3
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Checks every value; the first problem found is returned.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let e = |key: &str, problem: String| err(file, key, problem);
        let finite = |key: &str, v: f64| -> Result<(), ConfigError> {
            if v.is_finite() {
                Ok(())
            } else {
                Err(e(key, format!("must be a finite number, got {v}")))
            }
        };
        let positive = |key: &str, v: f64| -> Result<(), ConfigError> {
            finite(key, v)?;
            if v > 0.0 {
                Ok(())
            } else {
                Err(e(key, format!("must be > 0, got {v}")))
            }
        };
        let non_negative = |key: &str, v: f64| -> Result<(), ConfigError> {
            finite(key, v)?;
            if v >= 0.0 {
                Ok(())
            } else {
                Err(e(key, format!("must be ≥ 0, got {v}")))
            }
        };

        positive("control.rate_hz", self.control.rate_hz)?;
        if self.control.rate_hz > 100_000.0 {
            return Err(e(
                "control.rate_hz",
                format!("{} Hz is above the supported 100 kHz", self.control.rate_hz),
            ));
        }
        let g = &self.geometry;
        non_negative("geometry.base_height_m", g.base_height_m)?;
        non_negative("geometry.base_radial_m", g.base_radial_m)?;
        positive("geometry.boom_m", g.boom_m)?;
        positive("geometry.dipper_m", g.dipper_m)?;
        positive("geometry.tool_m", g.tool_m)?;

        for (name, j) in JOINT_NAMES.iter().zip(self.joints.as_array()) {
            let k = |leaf: &str| format!("joints.{name}.{leaf}");
            finite(&k("min_deg"), j.min_deg)?;
            finite(&k("max_deg"), j.max_deg)?;
            finite(&k("home_deg"), j.home_deg)?;
            if j.min_deg >= j.max_deg {
                return Err(e(
                    &k("max_deg"),
                    format!("must be above min_deg ({} ≥ {})", j.min_deg, j.max_deg),
                ));
            }
            if j.min_deg < -180.0 || j.max_deg > 180.0 {
                return Err(e(
                    &k("min_deg"),
                    "joint limits must lie within ±180°".into(),
                ));
            }
            if j.home_deg < j.min_deg || j.home_deg > j.max_deg {
                return Err(e(
                    &k("home_deg"),
                    format!("{} is outside [{}, {}]", j.home_deg, j.min_deg, j.max_deg),
                ));
            }
            positive(&k("valve_a_limit_lpm"), j.valve_a_limit_lpm)?;
            positive(&k("valve_b_limit_lpm"), j.valve_b_limit_lpm)?;
            match (&j.motor, &j.cylinder) {
                (Some(_), Some(_)) | (None, None) => {
                    return Err(e(
                        &format!("joints.{name}"),
                        "needs exactly one of `motor` and `cylinder`".into(),
                    ));
                }
                (Some(m), None) => {
                    let k = |leaf: &str| format!("joints.{name}.motor.{leaf}");
                    positive(&k("displacement_cm3"), m.displacement_cm3)?;
                    positive(&k("gear_ratio"), m.gear_ratio)?;
                    positive(&k("volumetric_efficiency"), m.volumetric_efficiency)?;
                    if m.volumetric_efficiency > 1.0 {
                        return Err(e(
                            &k("volumetric_efficiency"),
                            format!("must be ≤ 1, got {}", m.volumetric_efficiency),
                        ));
                    }
                }
                (None, Some(c)) => {
                    let k = |leaf: &str| format!("joints.{name}.cylinder.{leaf}");
                    positive(&k("bore_mm"), c.bore_mm)?;
                    positive(&k("rod_mm"), c.rod_mm)?;
                    if c.rod_mm >= c.bore_mm {
                        return Err(e(
                            &k("rod_mm"),
                            format!(
                                "rod ({} mm) must be thinner than the bore ({} mm)",
                                c.rod_mm, c.bore_mm
                            ),
                        ));
                    }
                    if c.count == 0 {
                        return Err(e(&k("count"), "must be at least 1".into()));
                    }
                    positive(&k("l1_m"), c.l1_m)?;
                    positive(&k("l2_m"), c.l2_m)?;
                    positive(&k("x0_m"), c.x0_m)?;
                    positive(&k("stroke_m"), c.stroke_m)?;
                    finite(&k("qcc_offset_deg"), c.qcc_offset_deg)?;
                    if c.qcc_sign != 1.0 && c.qcc_sign != -1.0 {
                        return Err(e(
                            &k("qcc_sign"),
                            format!("must be 1 or -1, got {}", c.qcc_sign),
                        ));
                    }
                    let lo = (c.l1_m - c.l2_m).abs();
                    let hi = c.l1_m + c.l2_m;
                    let (len_min, len_max) = (c.x0_m, c.x0_m + c.stroke_m);
                    if len_min <= lo || len_max >= hi {
                        return Err(e(
                            &k("stroke_m"),
                            format!(
                                "cylinder length {len_min:.3}…{len_max:.3} m does not fit strictly between |L1−L2| = {lo:.3} and L1+L2 = {hi:.3} m"
                            ),
                        ));
                    }
                    let cyl = Cylinder::from_config(c);
                    // 1 mm of tolerance: limits are given in degrees with few decimals.
                    const TOL_M: f64 = 1.0e-3;
                    for (leaf, deg) in [("min_deg", j.min_deg), ("max_deg", j.max_deg)] {
                        let qcc = cyl.qcc(deg_to_rad(deg));
                        let len = cyl.length(deg_to_rad(deg));
                        if !(qcc > 0.0 && qcc < std::f64::consts::PI) {
                            return Err(e(
                                &format!("joints.{name}.{leaf}"),
                                format!(
                                    "closed-chain angle {:.1}° at this limit is outside (0°, 180°)",
                                    qcc.to_degrees()
                                ),
                            ));
                        }
                        if len < len_min - TOL_M || len > len_max + TOL_M {
                            return Err(e(
                                &format!("joints.{name}.{leaf}"),
                                format!(
                                    "{deg}° needs a cylinder length of {len:.4} m, outside the stroke {len_min:.4}…{len_max:.4} m"
                                ),
                            ));
                        }
                    }
                }
            }
        }

        let v = &self.valves;
        finite("valves.dead_zone", v.dead_zone)?;
        if !(0.0..=0.9).contains(&v.dead_zone) {
            return Err(e(
                "valves.dead_zone",
                format!("must be in [0, 0.9], got {}", v.dead_zone),
            ));
        }
        positive("valves.spool_time_constant_s", v.spool_time_constant_s)?;

        let p = &self.pump;
        positive("pump.supply_lpm", p.supply_lpm)?;
        positive("pump.limit_lpm", p.limit_lpm)?;
        positive("pump.ls_margin_bar", p.ls_margin_bar)?;
        positive("pump.max_pressure_bar", p.max_pressure_bar)?;
        if let Some(points) = &p.limit_schedule {
            if points.is_empty() {
                return Err(e(
                    "pump.limit_schedule",
                    "needs at least one [t_s, lpm] point".into(),
                ));
            }
            for (i, [t, lpm]) in points.iter().enumerate() {
                let key = format!("pump.limit_schedule[{i}]");
                finite(&key, *t)?;
                if !(lpm.is_finite() && *lpm >= 0.0) {
                    return Err(e(
                        "pump.limit_schedule",
                        format!("point {i}: flow must be finite and ≥ 0, got {lpm}"),
                    ));
                }
                if i > 0 && *t <= points[i - 1][0] {
                    return Err(e(
                        "pump.limit_schedule",
                        format!(
                            "point {i}: times must increase strictly ({t} after {})",
                            points[i - 1][0]
                        ),
                    ));
                }
            }
        }

        non_negative("ik.limit_weight", self.ik.limit_weight)?;
        positive("ik.limit_slope_per_rad", self.ik.limit_slope_per_rad)?;
        non_negative("ik.position_gain_per_s", self.ik.position_gain_per_s)?;

        let vc = &self.valve_control;
        non_negative("valve_control.position_gain_per_s", vc.position_gain_per_s)?;
        positive(
            "valve_control.max_position_error_deg",
            vc.max_position_error_deg,
        )?;
        positive("valve_control.dead_zone_blend", vc.dead_zone_blend)?;
        non_negative("valve_control.lead_time_s", vc.lead_time_s)?;
        positive("valve_control.lead_filter_s", vc.lead_filter_s)?;
        if vc.dead_zone_blend >= 1.0 {
            return Err(e(
                "valve_control.dead_zone_blend",
                format!("must be < 1, got {}", vc.dead_zone_blend),
            ));
        }

        let s = &self.sensors;
        if !(8..=24).contains(&s.encoder_bits) {
            return Err(e(
                "sensors.encoder_bits",
                format!("must be in 8..=24, got {}", s.encoder_bits),
            ));
        }
        if !(8..=16).contains(&s.pressure_bits) {
            return Err(e(
                "sensors.pressure_bits",
                format!("must be in 8..=16, got {}", s.pressure_bits),
            ));
        }
        positive("sensors.pressure_full_scale_bar", s.pressure_full_scale_bar)?;
        positive("sensors.velocity_filter_hz", s.velocity_filter_hz)?;
        if s.velocity_filter_hz >= self.control.rate_hz / 2.0 {
            return Err(e(
                "sensors.velocity_filter_hz",
                format!(
                    "must be below half the control rate ({} Hz)",
                    self.control.rate_hz / 2.0
                ),
            ));
        }

        let pl = &self.plant;
        non_negative("plant.boom_mass_kg", pl.boom_mass_kg)?;
        non_negative("plant.dipper_mass_kg", pl.dipper_mass_kg)?;
        non_negative("plant.tool_mass_kg", pl.tool_mass_kg)?;
        positive("plant.compensator_dp_bar", pl.compensator_dp_bar)?;
        non_negative("plant.friction_pressure_bar", pl.friction_pressure_bar)?;

        self.validate_trajectory(file)?;

        self.zenoh
            .check(self.control.rate_hz)
            .map_err(|(key, problem)| e(&key, problem))?;
        let u = &self.udp;
        for (key, addr) in [("udp.bind", &u.bind), ("udp.peer", &u.peer)] {
            if addr.parse::<std::net::SocketAddr>().is_err() {
                return Err(e(key, format!("`{addr}` is not an IP:port address")));
            }
        }
        if u.timeout_periods == 0 {
            return Err(e("udp.timeout_periods", "must be at least 1".into()));
        }
        let c = &self.can;
        if c.interface.is_empty() || c.interface.len() > 15 {
            return Err(e(
                "can.interface",
                format!(
                    "`{}` is not an interface name (1–15 characters)",
                    c.interface
                ),
            ));
        }
        for (i, id) in c.encoder_node_ids.iter().enumerate() {
            if !(1..=127).contains(id) {
                return Err(e(
                    "can.encoder_node_ids",
                    format!("node {i}: CANopen node IDs are 1..=127, got {id}"),
                ));
            }
            if c.encoder_node_ids[..i].contains(id) {
                return Err(e(
                    "can.encoder_node_ids",
                    format!("node ID {id} appears twice"),
                ));
            }
        }
        positive("can.encoder_timeout_ms", c.encoder_timeout_ms)?;
        positive("can.heartbeat_timeout_ms", c.heartbeat_timeout_ms)?;
        positive("can.valve_heartbeat_period_ms", c.valve_heartbeat_period_ms)?;
        for (key, id) in [
            ("can.valve_command_id", c.valve_command_id),
            ("can.valve_heartbeat_id", c.valve_heartbeat_id),
        ] {
            if id > 0x7FF {
                return Err(e(key, format!("{id:#x} is not an 11-bit CAN ID")));
            }
        }
        if c.valve_command_id == c.valve_heartbeat_id {
            return Err(e(
                "can.valve_heartbeat_id",
                "must differ from valve_command_id".into(),
            ));
        }
        for (i, off) in c.valve_command_offsets.iter().enumerate() {
            if *off > 6 {
                return Err(e(
                    "can.valve_command_offsets",
                    format!("section {i}: a 16-bit value at byte {off} does not fit 8 bytes"),
                ));
            }
            for (j, other) in c.valve_command_offsets[..i].iter().enumerate() {
                if off.abs_diff(*other) < 2 {
                    return Err(e(
                        "can.valve_command_offsets",
                        format!("sections {j} and {i} overlap"),
                    ));
                }
            }
        }
        if c.valve_command_full_scale <= 0 {
            return Err(e(
                "can.valve_command_full_scale",
                format!("must be > 0, got {}", c.valve_command_full_scale),
            ));
        }

        let sc = &self.scaling;
        if !(sc.max_speed_factor >= 1.0 && sc.max_speed_factor.is_finite()) {
            return Err(e(
                "scaling.max_speed_factor",
                format!("must be a finite number >= 1, got {}", sc.max_speed_factor),
            ));
        }
        // NaN fails too.
        if sc.max_path_accel.is_nan() || sc.max_path_accel <= 0.0 {
            return Err(e(
                "scaling.max_path_accel",
                format!("must be > 0 (inf for unbounded), got {}", sc.max_path_accel),
            ));
        }
        if !(sc.horizon_s > 0.0 && sc.horizon_s.is_finite()) {
            return Err(e(
                "scaling.horizon_s",
                format!("must be a finite number > 0, got {}", sc.horizon_s),
            ));
        }
        if !(0.0..0.5).contains(&sc.plan_margin) {
            return Err(e(
                "scaling.plan_margin",
                format!("must be in [0, 0.5), got {}", sc.plan_margin),
            ));
        }

        let st = &self.stack;
        positive("stack.input_deadline_periods", st.input_deadline_periods)?;
        if st.input_deadline_periods < 1.0 {
            return Err(e(
                "stack.input_deadline_periods",
                format!(
                    "must be at least 1 period, got {}",
                    st.input_deadline_periods
                ),
            ));
        }
        if st.command_timeout_periods == 0 {
            return Err(e(
                "stack.command_timeout_periods",
                "must be at least 1".into(),
            ));
        }
        if let Some(p) = st.priorities.iter().find(|p| !(1..=99).contains(*p)) {
            return Err(e(
                "stack.priorities",
                format!("SCHED_FIFO priorities are 1..=99, got {p}"),
            ));
        }
        if !st.cpus.is_empty() && st.cpus.len() != 5 {
            return Err(e(
                "stack.cpus",
                format!("needs one CPU per stage (5) or none, got {}", st.cpus.len()),
            ));
        }
        const BUILT_IN: [&str; 7] = [
            "plant", "sensing", "ik", "flow", "valve", "launcher", "stack",
        ];
        for (i, x) in st.stage.iter().enumerate() {
            let key = |k: &str| format!("stack.stage[{i}].{k}");
            let ok = !x.name.is_empty()
                && x.name.len() <= 32
                && x.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !ok {
                return Err(e(
                    &key("name"),
                    format!("must be 1-32 letters, digits, '-' or '_', got '{}'", x.name),
                ));
            }
            if BUILT_IN.contains(&x.name.as_str()) || st.stage[..i].iter().any(|y| y.name == x.name)
            {
                return Err(e(&key("name"), format!("'{}' is already taken", x.name)));
            }
            if x.binary.trim().is_empty() {
                return Err(e(&key("binary"), "must not be empty".into()));
            }
            if !(1..=99).contains(&x.priority) {
                return Err(e(
                    &key("priority"),
                    format!("SCHED_FIFO priorities are 1..=99, got {}", x.priority),
                ));
            }
        }
        Ok(())
    }

    /// The configuration in SI units, ready for the stages.
    pub fn boom(&self) -> Boom {
        let joints = self.joints.as_array();
        let actuators = joints.map(|j| match (&j.motor, &j.cylinder) {
            (Some(m), _) => Actuator::Motor(Motor {
                displacement_m3: cm3_to_m3(m.displacement_cm3),
                gear_ratio: m.gear_ratio,
                volumetric_efficiency: m.volumetric_efficiency,
            }),
            (None, Some(c)) => Actuator::Cylinder(Cylinder::from_config(c)),
            (None, None) => unreachable!("validated: every joint has an actuator"),
        });
        let pump_limit = match &self.pump.limit_schedule {
            Some(points) => PumpSchedule::from_points_lpm(points),
            None => PumpSchedule::constant_lpm(self.pump.limit_lpm),
        };
        Boom {
            dt_s: 1.0 / self.control.rate_hz,
            geometry: Geometry {
                base_height_m: self.geometry.base_height_m,
                base_radial_m: self.geometry.base_radial_m,
                links_m: [
                    self.geometry.boom_m,
                    self.geometry.dipper_m,
                    self.geometry.tool_m,
                ],
            },
            actuators,
            q_min: joints.map(|j| deg_to_rad(j.min_deg)),
            q_max: joints.map(|j| deg_to_rad(j.max_deg)),
            q_home: joints.map(|j| deg_to_rad(j.home_deg)),
            valve_a_limit_m3s: joints.map(|j| lpm_to_m3s(j.valve_a_limit_lpm)),
            valve_b_limit_m3s: joints.map(|j| lpm_to_m3s(j.valve_b_limit_lpm)),
            pump_limit,
            supply_m3s: lpm_to_m3s(self.pump.supply_lpm),
            ls_margin_pa: bar_to_pa(self.pump.ls_margin_bar),
            max_pressure_pa: bar_to_pa(self.pump.max_pressure_bar),
            path: match self.trajectory.kind {
                TrajectoryKind::Polygon => TrajectoryPath::Polygon(SquarePath::new(
                    &self.trajectory.corners_m,
                    self.trajectory.segment_time_s.unwrap_or(f64::NAN),
                    self.trajectory.rest_time_s.unwrap_or(0.0),
                )),
                TrajectoryKind::Waypoints => TrajectoryPath::Waypoints(WaypointPath::new(
                    &self.trajectory.waypoint_list(),
                    self.trajectory.closed,
                )),
            },
        }
    }
}

impl Cylinder {
    /// SI cylinder parameters from the file's units.
    pub fn from_config(c: &CylinderConfig) -> Self {
        let bore = mm_to_m(c.bore_mm);
        let rod = mm_to_m(c.rod_mm);
        let area_a = std::f64::consts::FRAC_PI_4 * bore * bore;
        let area_b = std::f64::consts::FRAC_PI_4 * (bore * bore - rod * rod);
        Cylinder {
            area_a_m2: area_a,
            area_b_m2: area_b,
            count: c.count as f64,
            l1_m: c.l1_m,
            l2_m: c.l2_m,
            x0_m: c.x0_m,
            stroke_m: c.stroke_m,
            qcc_offset_rad: deg_to_rad(c.qcc_offset_deg),
            qcc_sign: c.qcc_sign,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(replace: &str, by: &str) -> Result<Config, ConfigError> {
        assert!(
            DEFAULT_TOML.contains(replace),
            "test edits a line that exists: {replace}"
        );
        Config::from_toml_str(&DEFAULT_TOML.replacen(replace, by, 1), "test.toml")
    }

    #[test]
    fn embedded_default_is_valid() {
        let c = Config::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).unwrap();
        let boom = c.boom();
        assert_eq!(boom.dt_s, 1.0e-3);
        assert!((boom.path.end_s() - 18.0).abs() < 1e-12);
    }

    #[test]
    fn zenoh_section_is_checked_key_by_key() {
        let c = Config::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).unwrap();
        assert_eq!(c.zenoh.listen_endpoints(), vec![ZENOH_DEFAULT_LISTEN]);
        assert!(!c.zenoh.multicast_scouting && !c.zenoh.enabled);
        let e = with("mode = \"peer\"", "mode = \"router\"").unwrap_err();
        assert_eq!(e.key, "zenoh.mode");
        let e = with("connect = []", "connect = [\"udp/1.2.3.4:7447\"]").unwrap_err();
        assert_eq!(e.key, "zenoh.connect");
        assert!(e.problem.contains("not a TCP endpoint"), "{e}");
        let e = with("connect = []", "connect = [\"tcp/host\"]").unwrap_err();
        assert_eq!(e.key, "zenoh.connect");
        let e = with("mode = \"peer\"", "mode = \"client\"").unwrap_err();
        assert_eq!(
            e.key, "zenoh.connect",
            "a client needs somewhere to connect"
        );
        let client = DEFAULT_TOML
            .replacen("mode = \"peer\"", "mode = \"client\"", 1)
            .replacen("connect = []", "connect = [\"tcp/10.0.0.2:7447\"]", 1);
        let e = Config::from_toml_str(&client, "test.toml").unwrap_err();
        assert_eq!(e.key, "zenoh.listen", "a client listens nowhere");
        let e = with("run_name = \"\"", "run_name = \"a/b\"").unwrap_err();
        assert_eq!(e.key, "zenoh.run_name");
        let e = with("run_name = \"\"", "run_name = \"x*\"").unwrap_err();
        assert_eq!(e.key, "zenoh.run_name");
        let e = with("\"valve_command\", \"status\"]", "\"valves\"]").unwrap_err();
        assert_eq!(e.key, "zenoh.topics");
        let e = with("publish_hz = 50.0", "publish_hz = 2000.0").unwrap_err();
        assert_eq!(e.key, "zenoh.publish_hz");
        let e = with("max_input_rate_hz = 10.0", "max_input_rate_hz = 0.0").unwrap_err();
        assert_eq!(e.key, "zenoh.max_input_rate_hz");
        let e = with("publish_hz = 50.0", "publish_hz = 50.0\nport = 1").unwrap_err();
        assert_eq!(e.key, "zenoh.port");
        assert!(e.line.is_some());
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let e = with("rate_hz = 1000.0", "rate_hz = 1000.0\nrate_khz = 1.0").unwrap_err();
        assert_eq!(e.key, "control.rate_khz");
        assert_eq!(e.file, "test.toml");
        assert!(e.line.is_some());
        assert!(e.problem.contains("unknown field"), "{}", e.problem);
    }

    #[test]
    fn missing_key_is_named() {
        let e = with("rate_hz = 1000.0", "").unwrap_err();
        assert!(e.key.starts_with("control"), "{e}");
        assert!(e.problem.contains("missing field `rate_hz`"), "{e}");
    }

    #[test]
    fn rod_not_thinner_than_bore() {
        let e = with("rod_mm = 70.0", "rod_mm = 130.0").unwrap_err();
        assert_eq!(e.key, "joints.lift.cylinder.rod_mm");
        assert!(e.line.is_some());
        assert!(e.to_string().contains("test.toml"));
    }

    #[test]
    fn negative_area_and_non_finite() {
        let e = with("bore_mm = 125.0", "bore_mm = -125.0").unwrap_err();
        assert_eq!(e.key, "joints.lift.cylinder.bore_mm");
        let e = with("rate_hz = 1000.0", "rate_hz = nan").unwrap_err();
        assert_eq!(e.key, "control.rate_hz");
        let e = with("rate_hz = 1000.0", "rate_hz = 0.0").unwrap_err();
        assert_eq!(e.key, "control.rate_hz");
    }

    #[test]
    fn stroke_must_fit_the_chain() {
        let e = with("stroke_m = 1.00", "stroke_m = 1.40").unwrap_err();
        assert_eq!(e.key, "joints.lift.cylinder.stroke_m");
    }

    #[test]
    fn joint_limit_outside_stroke() {
        let e = with("min_deg = -35.0", "min_deg = -45.0").unwrap_err();
        assert_eq!(e.key, "joints.lift.min_deg");
        assert!(e.problem.contains("outside the stroke"), "{e}");
    }

    #[test]
    fn wrong_type_and_syntax_errors_have_lines() {
        let e = with("rate_hz = 1000.0", "rate_hz = \"fast\"").unwrap_err();
        assert_eq!(e.key, "control.rate_hz");
        assert!(e.line.is_some());
        let e = with("[control]", "[control").unwrap_err();
        assert!(e.line.is_some());
    }

    #[test]
    fn schedule_must_increase() {
        let e = with(
            "limit_lpm = 120.0",
            "limit_lpm = 120.0\nlimit_schedule = [[0.0, 120.0], [0.0, 90.0]]",
        )
        .unwrap_err();
        assert_eq!(e.key, "pump.limit_schedule");
    }

    #[test]
    fn finds_lines_of_nested_keys() {
        let text = "[a]\nx = 1\n[a.b]\nx = 2\ny = 3\n";
        assert_eq!(find_key_line(text, "a.x"), Some(2));
        assert_eq!(find_key_line(text, "a.b.x"), Some(4));
        assert_eq!(find_key_line(text, "a.b"), Some(3));
        assert_eq!(find_key_line(text, "a.b.z"), None);
    }
}
