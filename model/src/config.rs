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
use std::path::Path;

pub use crate::document::ConfigError;
use crate::document::{Document, find_key_line};

use crate::JOINTS;
use crate::hydraulics::{Actuator, Cylinder, Motor};
use crate::kinematics::Geometry;
use crate::schedule::PumpSchedule;
use crate::trajectory::{
    JointPath, Path as TrajectoryPath, PoseWaypoint, SquarePath, Waypoint, WaypointPath,
};
use crate::units::{bar_to_pa, cm3_to_m3, deg_to_rad, lpm_to_m3s, mm_to_m};

/// The default configuration: the RamBooms X88-series boom, embedded so that
/// every command runs with no arguments.
pub const DEFAULT_TOML: &str = include_str!("../../config/x88.toml");
/// The name reported for the embedded default in error messages.
pub const DEFAULT_NAME: &str = "<embedded config/x88.toml>";

/// Joint names in order; also the keys under `[joints]`.
pub const JOINT_NAMES: [&str; JOINTS] = ["slew", "lift", "dipper", "tilt"];

/// The machine and the algorithms' parameters: the sections of the
/// configuration file this crate owns ([`Config::SECTIONS`]). The file's
/// other sections (`[stack]`, `[udp]`, `[can]`, `[zenoh]`) belong to the
/// crates that use them (see [`crate::document`]).
#[derive(Debug, Clone, Deserialize, PartialEq)]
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
    /// The path: a polygon, waypoints or taught joint poses.
    pub trajectory: TrajectoryConfig,
    /// How `s_dot` is chosen (optional; default: the paper's pointwise rule).
    #[serde(default)]
    pub scaling: ScalingConfig,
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
    /// Plausibility: an angle step larger than the joint's fastest speed
    /// times the period times this (≥ 1) is a jump (optional; 2).
    #[serde(default = "default_rate_margin")]
    pub rate_margin: f64,
    /// Plausibility: encoder counts unchanged this many periods while the
    /// joint's spool is open by `stuck_min_opening` are a stuck encoder
    /// (optional; 200; 0: off).
    #[serde(default = "default_stuck_periods")]
    pub stuck_periods: u32,
    /// Plausibility: the spool opening from which a joint counts as
    /// commanded to move, as a fraction of the travel past the valves' dead
    /// zone (optional; 0.2; in (0, 1]).
    #[serde(default = "default_stuck_min_opening")]
    pub stuck_min_opening: f64,
    /// Plausibility: a chamber reading below this has failed: the lowest
    /// pressure the circuit holds in any chamber (its back pressure), bar
    /// (optional; 0.5; 0: no floor).
    #[serde(default = "default_pressure_min_bar")]
    pub pressure_min_bar: f64,
}

fn default_rate_margin() -> f64 {
    2.0
}

fn default_stuck_periods() -> u32 {
    200
}

fn default_stuck_min_opening() -> f64 {
    0.2
}

fn default_pressure_min_bar() -> f64 {
    0.5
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

    /// Whether its frames carry chamber pressures (the CAN bridge reads
    /// encoders only), so that sensing range-checks them.
    pub fn measures_pressure(self) -> bool {
        match self {
            PlantKind::Sim | PlantKind::Udp => true,
            PlantKind::Socketcan => false,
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
    /// A taught sequence of joint poses: rows like waypoints with one
    /// `<joint>_deg` column per joint instead of `x_m, y_m, z_m`.
    Joints,
}

/// `[trajectory]`: the path, a polygon, waypoints or taught joint poses.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryConfig {
    /// `polygon` (default), `waypoints` or `joints`.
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
    /// Waypoints, joints: the path returns to its start (the last row
    /// repeats the first).
    #[serde(default)]
    pub closed: bool,
    /// Waypoints, joints: a CSV file (absolute, or relative to the
    /// configuration file) with the header `duration_s,x_m,y_m,z_m,dwell_s`
    /// (for joints, `duration_s,<joint>_deg…,dwell_s`).
    pub file: Option<String>,
    /// The rows, inline (`[[trajectory.waypoints]]`), or as read from `file`.
    #[serde(default)]
    pub waypoints: Vec<WaypointConfig>,
    /// Where each waypoint was read from, for errors: the CSV file and line
    /// of each row (empty when inline).
    #[serde(skip)]
    pub waypoint_lines: Vec<SourceLine>,
}

/// One row of a waypoint or joint path: reached `duration_s` after the
/// previous one (after its dwell), at its coordinates, held `dwell_s` (0:
/// passed at speed).
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
pub struct WaypointConfig {
    /// Travel time from the previous row at `s_dot = 1`, s; 0 for the first.
    pub duration_s: f64,
    /// Stop here this long, s; 0 passes through with continuous velocity.
    #[serde(default)]
    pub dwell_s: f64,
    /// The coordinates by column name: `x_m`, `y_m`, `z_m` for
    /// `kind = "waypoints"`, `<joint>_deg` for `kind = "joints"`
    /// ([`TrajectoryKind::coordinates`]); checked by the configuration.
    #[serde(flatten)]
    pub coordinates: std::collections::BTreeMap<String, f64>,
}

impl WaypointConfig {
    /// The value of column `name` (NaN when the row lacks it; the
    /// configuration's check rejects such a row first).
    pub fn get(&self, name: &str) -> f64 {
        self.coordinates.get(name).copied().unwrap_or(f64::NAN)
    }
}

/// Where a value was read: a file and a 1-based line.
pub type SourceLine = (String, usize);

/// The coordinate columns of a waypoint file.
pub const WAYPOINT_COLUMNS: [&str; 3] = ["x_m", "y_m", "z_m"];

impl TrajectoryKind {
    /// The coordinate columns of a row of this kind: `x_m, y_m, z_m`, or
    /// one `<joint>_deg` per joint in kinematic order; none for a polygon.
    pub fn coordinates(self) -> Vec<String> {
        match self {
            TrajectoryKind::Polygon => Vec::new(),
            TrajectoryKind::Waypoints => WAYPOINT_COLUMNS.iter().map(|c| c.to_string()).collect(),
            TrajectoryKind::Joints => JOINT_NAMES.iter().map(|j| format!("{j}_deg")).collect(),
        }
    }

    /// The name as written in the file.
    pub fn name(self) -> &'static str {
        match self {
            TrajectoryKind::Polygon => "polygon",
            TrajectoryKind::Waypoints => "waypoints",
            TrajectoryKind::Joints => "joints",
        }
    }
}

/// Reads a waypoint or pose CSV (`file` names it in errors): a header
/// naming `duration_s`, the `coordinates` columns and optionally
/// `dwell_s` (any order), then one row per line. A bad row is an error
/// naming the file, the line and the column.
pub fn parse_waypoints_csv(
    text: &str,
    file: &str,
    coordinates: &[String],
) -> Result<(Vec<WaypointConfig>, Vec<SourceLine>), ConfigError> {
    let at = |line: usize, key: &str, problem: String| ConfigError {
        file: file.to_string(),
        key: key.to_string(),
        line: Some(line),
        problem,
    };
    let mut required: Vec<&str> = vec!["duration_s"];
    required.extend(coordinates.iter().map(String::as_str));
    let mut known = required.clone();
    known.push("dwell_s");
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let Some((header_line, header)) = lines.next() else {
        return Err(at(
            1,
            "",
            format!("empty file: expected a header `{}`", known.join(",")),
        ));
    };
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    for n in &names {
        if !known.contains(n) {
            return Err(at(
                header_line,
                n,
                format!("unknown column (the columns are {})", known.join(",")),
            ));
        }
    }
    let column = |name: &str| names.iter().position(|n| *n == name);
    for r in &required {
        if column(r).is_none() {
            return Err(at(header_line, r, "missing column".into()));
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
        let mut coordinates_of_row = std::collections::BTreeMap::new();
        for c in coordinates {
            coordinates_of_row.insert(c.clone(), value(c)?);
        }
        rows.push(WaypointConfig {
            duration_s: value("duration_s")?,
            dwell_s: value("dwell_s")?,
            coordinates: coordinates_of_row,
        });
        where_.push((file.to_string(), line));
    }
    Ok((rows, where_))
}

impl TrajectoryConfig {
    /// The waypoints for a tool-space path.
    pub fn waypoint_list(&self) -> Vec<Waypoint> {
        self.waypoints
            .iter()
            .map(|w| Waypoint {
                duration_s: w.duration_s,
                position: [w.get("x_m"), w.get("y_m"), w.get("z_m")],
                dwell_s: w.dwell_s,
            })
            .collect()
    }

    /// The taught poses for a joint path, in SI.
    pub fn pose_list(&self) -> Vec<PoseWaypoint> {
        let columns = TrajectoryKind::Joints.coordinates();
        self.waypoints
            .iter()
            .map(|w| PoseWaypoint {
                duration_s: w.duration_s,
                q: std::array::from_fn(|j| deg_to_rad(w.get(&columns[j]))),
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

/// An error at `key` of `file`.
fn err(file: &str, key: impl Into<String>, problem: impl Into<String>) -> ConfigError {
    ConfigError::new(file, key, problem)
}

/// `text` with its section `name` changed by `edit` (comments are not
/// kept); `text` itself if it does not parse or has no such section.
fn edit_section(text: &str, name: &str, edit: impl FnOnce(&mut toml::Table)) -> String {
    let Ok(mut table) = text.parse::<toml::Table>() else {
        return text.to_string();
    };
    match table.get_mut(name) {
        Some(toml::Value::Table(t)) => edit(t),
        _ => return text.to_string(),
    }
    toml::to_string(&table).unwrap_or_else(|_| text.to_string())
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

/// The checks every section's `validate` shares; errors are at `file`.
struct Checker<'a> {
    file: &'a str,
}

impl Checker<'_> {
    fn err(&self, key: &str, problem: String) -> ConfigError {
        err(self.file, key, problem)
    }

    fn finite(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() {
            Ok(())
        } else {
            Err(self.err(key, format!("must be a finite number, got {v}")))
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        self.finite(key, v)?;
        if v > 0.0 {
            Ok(())
        } else {
            Err(self.err(key, format!("must be > 0, got {v}")))
        }
    }

    fn non_negative(&self, key: &str, v: f64) -> Result<(), ConfigError> {
        self.finite(key, v)?;
        if v >= 0.0 {
            Ok(())
        } else {
            Err(self.err(key, format!("must be ≥ 0, got {v}")))
        }
    }
}

impl ControlConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.positive("control.rate_hz", self.rate_hz)?;
        if self.rate_hz > 100_000.0 {
            return Err(c.err(
                "control.rate_hz",
                format!("{} Hz is above the supported 100 kHz", self.rate_hz),
            ));
        }
        Ok(())
    }
}

impl GeometryConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.non_negative("geometry.base_height_m", self.base_height_m)?;
        c.non_negative("geometry.base_radial_m", self.base_radial_m)?;
        c.positive("geometry.boom_m", self.boom_m)?;
        c.positive("geometry.dipper_m", self.dipper_m)?;
        c.positive("geometry.tool_m", self.tool_m)
    }
}

impl JointConfig {
    /// Checks `[joints.<name>]`: limits, home, valve limits, its actuator.
    fn validate(&self, name: &str, c: &Checker) -> Result<(), ConfigError> {
        let j = self;
        let k = |leaf: &str| format!("joints.{name}.{leaf}");
        c.finite(&k("min_deg"), j.min_deg)?;
        c.finite(&k("max_deg"), j.max_deg)?;
        c.finite(&k("home_deg"), j.home_deg)?;
        if j.min_deg >= j.max_deg {
            return Err(c.err(
                &k("max_deg"),
                format!("must be above min_deg ({} ≥ {})", j.min_deg, j.max_deg),
            ));
        }
        if j.min_deg < -180.0 || j.max_deg > 180.0 {
            return Err(c.err(&k("min_deg"), "joint limits must lie within ±180°".into()));
        }
        if j.home_deg < j.min_deg || j.home_deg > j.max_deg {
            return Err(c.err(
                &k("home_deg"),
                format!("{} is outside [{}, {}]", j.home_deg, j.min_deg, j.max_deg),
            ));
        }
        c.positive(&k("valve_a_limit_lpm"), j.valve_a_limit_lpm)?;
        c.positive(&k("valve_b_limit_lpm"), j.valve_b_limit_lpm)?;
        match (&j.motor, &j.cylinder) {
            (Some(_), Some(_)) | (None, None) => Err(c.err(
                &format!("joints.{name}"),
                "needs exactly one of `motor` and `cylinder`".into(),
            )),
            (Some(m), None) => m.validate(name, c),
            (None, Some(cyl)) => cyl.validate(name, j, c),
        }
    }
}

impl MotorConfig {
    fn validate(&self, name: &str, c: &Checker) -> Result<(), ConfigError> {
        let k = |leaf: &str| format!("joints.{name}.motor.{leaf}");
        c.positive(&k("displacement_cm3"), self.displacement_cm3)?;
        c.positive(&k("gear_ratio"), self.gear_ratio)?;
        c.positive(&k("volumetric_efficiency"), self.volumetric_efficiency)?;
        if self.volumetric_efficiency > 1.0 {
            return Err(c.err(
                &k("volumetric_efficiency"),
                format!("must be ≤ 1, got {}", self.volumetric_efficiency),
            ));
        }
        Ok(())
    }
}

impl CylinderConfig {
    /// Checks the cylinder of joint `name` (`j`): its areas, its triangle,
    /// and that the joint's limits map into its stroke.
    fn validate(&self, name: &str, j: &JointConfig, c: &Checker) -> Result<(), ConfigError> {
        let cy = self;
        let k = |leaf: &str| format!("joints.{name}.cylinder.{leaf}");
        c.positive(&k("bore_mm"), cy.bore_mm)?;
        c.positive(&k("rod_mm"), cy.rod_mm)?;
        if cy.rod_mm >= cy.bore_mm {
            return Err(c.err(
                &k("rod_mm"),
                format!(
                    "rod ({} mm) must be thinner than the bore ({} mm)",
                    cy.rod_mm, cy.bore_mm
                ),
            ));
        }
        if cy.count == 0 {
            return Err(c.err(&k("count"), "must be at least 1".into()));
        }
        c.positive(&k("l1_m"), cy.l1_m)?;
        c.positive(&k("l2_m"), cy.l2_m)?;
        c.positive(&k("x0_m"), cy.x0_m)?;
        c.positive(&k("stroke_m"), cy.stroke_m)?;
        c.finite(&k("qcc_offset_deg"), cy.qcc_offset_deg)?;
        if cy.qcc_sign != 1.0 && cy.qcc_sign != -1.0 {
            return Err(c.err(
                &k("qcc_sign"),
                format!("must be 1 or -1, got {}", cy.qcc_sign),
            ));
        }
        let lo = (cy.l1_m - cy.l2_m).abs();
        let hi = cy.l1_m + cy.l2_m;
        let (len_min, len_max) = (cy.x0_m, cy.x0_m + cy.stroke_m);
        if len_min <= lo || len_max >= hi {
            return Err(c.err(
                &k("stroke_m"),
                format!(
                    "cylinder length {len_min:.3}…{len_max:.3} m does not fit strictly between |L1−L2| = {lo:.3} and L1+L2 = {hi:.3} m"
                ),
            ));
        }
        let cyl = Cylinder::from_config(cy);
        // 1 mm of tolerance: limits are given in degrees with few decimals.
        const TOL_M: f64 = 1.0e-3;
        for (leaf, deg) in [("min_deg", j.min_deg), ("max_deg", j.max_deg)] {
            let qcc = cyl.qcc(deg_to_rad(deg));
            let len = cyl.length(deg_to_rad(deg));
            if !(qcc > 0.0 && qcc < std::f64::consts::PI) {
                return Err(c.err(
                    &format!("joints.{name}.{leaf}"),
                    format!(
                        "closed-chain angle {:.1}° at this limit is outside (0°, 180°)",
                        qcc.to_degrees()
                    ),
                ));
            }
            if len < len_min - TOL_M || len > len_max + TOL_M {
                return Err(c.err(
                    &format!("joints.{name}.{leaf}"),
                    format!(
                        "{deg}° needs a cylinder length of {len:.4} m, outside the stroke {len_min:.4}…{len_max:.4} m"
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl ValvesConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.finite("valves.dead_zone", self.dead_zone)?;
        if !(0.0..=0.9).contains(&self.dead_zone) {
            return Err(c.err(
                "valves.dead_zone",
                format!("must be in [0, 0.9], got {}", self.dead_zone),
            ));
        }
        c.positive("valves.spool_time_constant_s", self.spool_time_constant_s)
    }
}

impl PumpConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.positive("pump.supply_lpm", self.supply_lpm)?;
        c.positive("pump.limit_lpm", self.limit_lpm)?;
        c.positive("pump.ls_margin_bar", self.ls_margin_bar)?;
        c.positive("pump.max_pressure_bar", self.max_pressure_bar)?;
        let Some(points) = &self.limit_schedule else {
            return Ok(());
        };
        if points.is_empty() {
            return Err(c.err(
                "pump.limit_schedule",
                "needs at least one [t_s, lpm] point".into(),
            ));
        }
        for (i, [t, lpm]) in points.iter().enumerate() {
            c.finite(&format!("pump.limit_schedule[{i}]"), *t)?;
            if !(lpm.is_finite() && *lpm >= 0.0) {
                return Err(c.err(
                    "pump.limit_schedule",
                    format!("point {i}: flow must be finite and ≥ 0, got {lpm}"),
                ));
            }
            if i > 0 && *t <= points[i - 1][0] {
                return Err(c.err(
                    "pump.limit_schedule",
                    format!(
                        "point {i}: times must increase strictly ({t} after {})",
                        points[i - 1][0]
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl IkConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.non_negative("ik.limit_weight", self.limit_weight)?;
        c.positive("ik.limit_slope_per_rad", self.limit_slope_per_rad)?;
        c.non_negative("ik.position_gain_per_s", self.position_gain_per_s)
    }
}

impl ValveControlConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        let vc = self;
        c.non_negative("valve_control.position_gain_per_s", vc.position_gain_per_s)?;
        c.positive(
            "valve_control.max_position_error_deg",
            vc.max_position_error_deg,
        )?;
        c.positive("valve_control.dead_zone_blend", vc.dead_zone_blend)?;
        c.non_negative("valve_control.lead_time_s", vc.lead_time_s)?;
        c.positive("valve_control.lead_filter_s", vc.lead_filter_s)?;
        if vc.dead_zone_blend >= 1.0 {
            return Err(c.err(
                "valve_control.dead_zone_blend",
                format!("must be < 1, got {}", vc.dead_zone_blend),
            ));
        }
        Ok(())
    }
}

impl SensorsConfig {
    /// Checks `[sensors]`; the velocity filter must sit below half of
    /// `rate_hz`, the control rate.
    fn validate(&self, rate_hz: f64, c: &Checker) -> Result<(), ConfigError> {
        let s = self;
        if !(8..=24).contains(&s.encoder_bits) {
            return Err(c.err(
                "sensors.encoder_bits",
                format!("must be in 8..=24, got {}", s.encoder_bits),
            ));
        }
        if !(8..=16).contains(&s.pressure_bits) {
            return Err(c.err(
                "sensors.pressure_bits",
                format!("must be in 8..=16, got {}", s.pressure_bits),
            ));
        }
        c.positive("sensors.pressure_full_scale_bar", s.pressure_full_scale_bar)?;
        c.positive("sensors.velocity_filter_hz", s.velocity_filter_hz)?;
        if s.velocity_filter_hz >= rate_hz / 2.0 {
            return Err(c.err(
                "sensors.velocity_filter_hz",
                format!("must be below half the control rate ({} Hz)", rate_hz / 2.0),
            ));
        }
        if !(s.rate_margin.is_finite() && s.rate_margin >= 1.0) {
            return Err(c.err(
                "sensors.rate_margin",
                format!("must be a finite number ≥ 1, got {}", s.rate_margin),
            ));
        }
        if !(s.stuck_min_opening > 0.0 && s.stuck_min_opening <= 1.0) {
            return Err(c.err(
                "sensors.stuck_min_opening",
                format!("must be in (0, 1], got {}", s.stuck_min_opening),
            ));
        }
        c.non_negative("sensors.pressure_min_bar", s.pressure_min_bar)?;
        if s.pressure_min_bar >= s.pressure_full_scale_bar {
            return Err(c.err(
                "sensors.pressure_min_bar",
                format!(
                    "must be below the full scale ({} bar), got {}",
                    s.pressure_full_scale_bar, s.pressure_min_bar
                ),
            ));
        }
        Ok(())
    }
}

impl PlantConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.non_negative("plant.boom_mass_kg", self.boom_mass_kg)?;
        c.non_negative("plant.dipper_mass_kg", self.dipper_mass_kg)?;
        c.non_negative("plant.tool_mass_kg", self.tool_mass_kg)?;
        c.positive("plant.compensator_dp_bar", self.compensator_dp_bar)?;
        c.non_negative("plant.friction_pressure_bar", self.friction_pressure_bar)
    }
}

impl ScalingConfig {
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        let sc = self;
        if !(sc.max_speed_factor >= 1.0 && sc.max_speed_factor.is_finite()) {
            return Err(c.err(
                "scaling.max_speed_factor",
                format!("must be a finite number >= 1, got {}", sc.max_speed_factor),
            ));
        }
        // NaN fails too.
        if sc.max_path_accel.is_nan() || sc.max_path_accel <= 0.0 {
            return Err(c.err(
                "scaling.max_path_accel",
                format!("must be > 0 (inf for unbounded), got {}", sc.max_path_accel),
            ));
        }
        if !(sc.horizon_s > 0.0 && sc.horizon_s.is_finite()) {
            return Err(c.err(
                "scaling.horizon_s",
                format!("must be a finite number > 0, got {}", sc.horizon_s),
            ));
        }
        if !(0.0..0.5).contains(&sc.plan_margin) {
            return Err(c.err(
                "scaling.plan_margin",
                format!("must be in [0, 0.5), got {}", sc.plan_margin),
            ));
        }
        Ok(())
    }
}

impl Config {
    /// The embedded default configuration (the X88 boom).
    pub fn embedded_default() -> Self {
        // The embedded file is validated by a unit test; failing here is a build defect.
        Self::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).expect("embedded configuration is valid")
    }

    /// The sections this crate parses; a file's other sections belong to
    /// other crates.
    pub const SECTIONS: [&'static str; 11] = [
        "control",
        "geometry",
        "joints",
        "valves",
        "pump",
        "ik",
        "valve_control",
        "sensors",
        "plant",
        "trajectory",
        "scaling",
    ];

    /// Reads a configuration file and validates this crate's sections of it.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        Self::from_document(&Document::read(path)?)
    }

    /// Parses configuration text and validates this crate's sections of
    /// it; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str) -> Result<Self, ConfigError> {
        Self::from_document(&Document::parse(text, file)?)
    }

    /// This crate's sections of `doc`, parsed and validated (the other
    /// sections are not looked at).
    pub fn from_document(doc: &Document) -> Result<Self, ConfigError> {
        let (text, file) = (doc.text(), doc.file());
        let mut config: Config = doc.sections_as()?;
        config.read_waypoint_file(text, file)?;
        config.validate(file).map_err(|e| doc.locate(e))?;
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
        if t.kind == TrajectoryKind::Polygon {
            return Err(at_key(
                "is for kind = \"waypoints\" or \"joints\", not this kind".into(),
            ));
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
        let (rows, lines) = parse_waypoints_csv(&csv, &shown, &t.kind.coordinates())?;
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
        edit_section(text, "trajectory", |t| {
            t.remove("file");
            let rows =
                toml::Value::try_from(&self.trajectory.waypoints).expect("waypoints serialize");
            t.insert("waypoints".into(), rows);
        })
    }

    /// `text` (this configuration's) with `[plant] kind` set to `kind`: what
    /// a run started with `--plant KIND` hands its stages and records, so
    /// that they, and a replay, know which plant they run against (the
    /// sensing stage checks pressures only where the plant measures them).
    /// `text` itself when it already says so; comments are not kept
    /// otherwise.
    pub fn text_with_plant_kind(&self, text: &str, kind: PlantKind) -> String {
        if self.plant.kind == kind {
            return text.to_string();
        }
        edit_section(text, "plant", |p| {
            p.insert("kind".into(), toml::Value::String(kind.name().into()));
        })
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
                    return Err(unused("file", "waypoints\" or \"joints"));
                }
                if !t.waypoints.is_empty() {
                    return Err(unused("waypoints", "waypoints\" or \"joints"));
                }
                if t.closed {
                    return Err(unused("closed", "waypoints\" or \"joints"));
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
            TrajectoryKind::Waypoints | TrajectoryKind::Joints => self.validate_waypoints(file)?,
        }
        Ok(())
    }

    /// Checks `[trajectory]` of kind `waypoints`: no polygon keys, at least
    /// two rows, each row's values, and a closed path that closes.
    fn validate_waypoints(&self, file: &str) -> Result<(), ConfigError> {
        let t = &self.trajectory;
        let e = |key: &str, problem: String| err(file, key, problem);
        let unused = |key: &str, kind: &str| {
            e(
                &format!("trajectory.{key}"),
                format!("is for kind = \"{kind}\", not this kind"),
            )
        };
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
        let columns = t.kind.coordinates();
        let limits = self.joints.as_array().map(|j| (j.min_deg, j.max_deg));
        for (i, w) in t.waypoints.iter().enumerate() {
            let bad = |problem: String| t.waypoint_error(file, i, problem);
            for name in w.coordinates.keys() {
                if !columns.contains(name) {
                    return Err(bad(format!(
                        "`{name}`: unknown column for kind = \"{}\" (the columns are duration_s,{},dwell_s)",
                        t.kind.name(),
                        columns.join(",")
                    )));
                }
            }
            for name in &columns {
                if !w.coordinates.contains_key(name) {
                    return Err(bad(format!("`{name}`: missing")));
                }
            }
            let values = [w.duration_s, w.dwell_s]
                .into_iter()
                .chain(w.coordinates.values().copied());
            if !values.into_iter().all(f64::is_finite) {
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
            if t.kind == TrajectoryKind::Joints {
                for ((name, column), (min, max)) in JOINT_NAMES.iter().zip(&columns).zip(limits) {
                    let v = w.get(column);
                    if !(min..=max).contains(&v) {
                        return Err(bad(format!(
                            "{column}: {v}° is outside the {name} joint's range [{min}, {max}]°"
                        )));
                    }
                }
            }
        }
        let (first, last) = (&t.waypoints[0], &t.waypoints[t.waypoints.len() - 1]);
        let differences = columns.iter().map(|c| first.get(c) - last.get(c));
        // Joint rows close to a millionth of a degree, tool rows to a micrometre.
        let (gap, shown) = match t.kind {
            TrajectoryKind::Joints => {
                let most = differences.map(f64::abs).fold(0.0, f64::max);
                (most, format!("{most}° away"))
            }
            _ => {
                let gap = differences.map(|d| d * d).sum::<f64>().sqrt();
                (gap, format!("{:.1} mm away", gap * 1e3))
            }
        };
        if t.closed && gap > 1e-6 {
            return Err(t.waypoint_error(
                file,
                t.waypoints.len() - 1,
                format!("closed = true: the last waypoint must be the first again, it is {shown}"),
            ));
        }
        if t.kind == TrajectoryKind::Joints {
            self.check_joint_motion(file)?;
        }
        Ok(())
    }

    /// Checks that a joint path stays within the joint limits between its
    /// poses too (a joint passed at speed can overshoot a pose near its
    /// limit): sampled every millisecond of `s`. Start-up only.
    fn check_joint_motion(&self, file: &str) -> Result<(), ConfigError> {
        let t = &self.trajectory;
        let path = JointPath::new(&t.pose_list(), t.closed, self.geometry_si());
        let joints = self.joints.as_array();
        let end = path.end_s();
        let steps = (end / 1e-3).ceil() as usize;
        for k in 0..=steps {
            let sample = path.sample(end * k as f64 / steps as f64);
            let Some(target) = sample.joints else {
                continue;
            };
            for (j, joint) in joints.iter().enumerate() {
                let v = crate::units::rad_to_deg(target.q[j]);
                let past = (joint.min_deg - v).max(v - joint.max_deg);
                // A ten-thousandth of a degree: below any encoder's count.
                if past > 1e-4 {
                    return Err(t.waypoint_error(
                        file,
                        sample.segment + 1,
                        format!(
                            "on the way here from row {}, the {} joint reaches {v:.4}°, {past:.4}° outside its range [{}, {}]° (move a pose away from the limit, or dwell there)",
                            sample.segment + 1,
                            JOINT_NAMES[j],
                            joint.min_deg,
                            joint.max_deg
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The kinematic geometry in SI.
    fn geometry_si(&self) -> Geometry {
        Geometry {
            base_height_m: self.geometry.base_height_m,
            base_radial_m: self.geometry.base_radial_m,
            links_m: [
                self.geometry.boom_m,
                self.geometry.dipper_m,
                self.geometry.tool_m,
            ],
        }
    }

    /// Checks every value, section by section; the first problem found is
    /// returned.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let c = Checker { file };
        self.control.validate(&c)?;
        self.geometry.validate(&c)?;
        for (name, j) in JOINT_NAMES.iter().zip(self.joints.as_array()) {
            j.validate(name, &c)?;
        }
        self.valves.validate(&c)?;
        self.pump.validate(&c)?;
        self.ik.validate(&c)?;
        self.valve_control.validate(&c)?;
        self.sensors.validate(self.control.rate_hz, &c)?;
        self.plant.validate(&c)?;
        if self.plant.kind == PlantKind::Sim
            && self.plant.friction_pressure_bar < self.sensors.pressure_min_bar
        {
            return Err(c.err(
                "sensors.pressure_min_bar",
                format!(
                    "the simulator's chambers rest at plant.friction_pressure_bar ({} bar), below this floor ({} bar)",
                    self.plant.friction_pressure_bar, self.sensors.pressure_min_bar
                ),
            ));
        }
        self.validate_trajectory(file)?;
        self.scaling.validate(&c)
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
        let geometry = self.geometry_si();
        Boom {
            dt_s: 1.0 / self.control.rate_hz,
            geometry,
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
                TrajectoryKind::Joints => TrajectoryPath::Joints(JointPath::new(
                    &self.trajectory.pose_list(),
                    self.trajectory.closed,
                    geometry,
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
}
