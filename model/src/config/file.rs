//! The configuration as a whole: [`Config`], the sections this crate owns,
//! read from a file (and the waypoint file it may name), each section
//! checked by its own module and the checks across sections made here.

use serde::Deserialize;
use std::path::Path;

use super::check::{Checker, err};
use super::control::ControlConfig;
use super::ik::IkConfig;
use super::joints::JointsConfig;
use super::operator::OperatorConfig;
use super::plant::{PlantConfig, PlantKind};
use super::pump::PumpConfig;
use super::pump_share::PumpShareConfig;
use super::scaling::{ScalingConfig, ScalingMode};
use super::sensors::SensorsConfig;
use super::tool::ToolConfig;
use super::trajectory::{TrajectoryConfig, TrajectoryKind};
use super::valve_control::ValveControlConfig;
use super::valves::ValvesConfig;
use super::waypoints::{WaypointCheck, parse_waypoints_csv};
use crate::chain::Chain;
use crate::document::{ConfigError, Document, find_key_line};
use crate::trajectory::PoseWaypoint;

/// The default configuration: the RamBooms X88-series boom, embedded so that
/// every command runs with no arguments.
pub const DEFAULT_TOML: &str = include_str!("../../../config/x88.toml");
/// The name reported for the embedded default in error messages.
pub const DEFAULT_NAME: &str = "<embedded config/x88.toml>";

/// The machine and the algorithms' parameters: the sections of the
/// configuration file this crate owns ([`Config::SECTIONS`]). The file's
/// other sections (`[stack]`, `[udp]`, `[can]`, `[zenoh]`) belong to the
/// crates that use them (see [`crate::document`]).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Config {
    /// Loop rate.
    pub control: ControlConfig,
    /// Base and link lengths.
    pub tool: ToolConfig,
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
    /// The path: a polygon, waypoints or taught joint poses. Required but
    /// in operator mode (`[operator]`), where a file without it starts the
    /// boom at its home pose ([`TrajectoryConfig`]'s `at_home`).
    #[serde(default)]
    pub trajectory: TrajectoryConfig,
    /// How `s_dot` is chosen (optional; default: the paper's pointwise rule).
    #[serde(default)]
    pub scaling: ScalingConfig,
    /// Boom-tip control from an operator's stick (optional; none: the
    /// stack follows `[trajectory]`).
    #[serde(default)]
    pub operator: Option<OperatorConfig>,
    /// This stack's share of a pump others draw from too, under a pump
    /// arbiter (optional; none: the pump is the stack's alone).
    #[serde(default)]
    pub pump_share: Option<PumpShareConfig>,
}

impl Config {
    /// The embedded default configuration (the X88 boom).
    pub fn embedded_default() -> Self {
        // The embedded file is validated by a unit test; failing here is a build defect.
        Self::from_toml_str(DEFAULT_TOML, DEFAULT_NAME).expect("embedded configuration is valid")
    }

    /// The sections this crate parses; a file's other sections belong to
    /// other crates.
    pub const SECTIONS: [&'static str; 13] = [
        "control",
        "tool",
        "joints",
        "valves",
        "pump",
        "ik",
        "valve_control",
        "sensors",
        "plant",
        "trajectory",
        "scaling",
        "operator",
        "pump_share",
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
        if !doc.has_section("trajectory") {
            if config.operator.is_none() {
                return Err(err(
                    file,
                    "trajectory",
                    "missing: the path the tool follows (or `[operator]` for boom-tip control, which needs none)",
                ));
            }
            config.trajectory = TrajectoryConfig::at_home(&config.joints);
        }
        config.read_waypoint_file(text, file)?;
        if let Some(op) = &mut config.operator {
            op.resolve_file(|name| resolve_absolute(file, name));
        }
        config.validate(file).map_err(|e| doc.locate(e))?;
        Ok(config)
    }

    /// `[trajectory] file`: reads the waypoints from it (relative to the
    /// configuration file `file`). Inline waypoints beside it are an error.
    fn read_waypoint_file(&mut self, text: &str, file: &str) -> Result<(), ConfigError> {
        let columns = self.row_columns();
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
        let (rows, lines) = parse_waypoints_csv(&csv, &shown, &columns)?;
        t.waypoints = rows;
        t.waypoint_lines = lines;
        Ok(())
    }

    /// The configuration text to hand on (the run folder's `config.toml`,
    /// the recording): `text` itself, unless the waypoints come from a
    /// file — then the same configuration with them inline, so the run is
    /// self-contained; and a relative `[operator] file` made absolute, so
    /// that it names the same stick file from the run folder. Comments are
    /// not kept in those cases.
    pub fn self_contained_text(&self, text: &str) -> String {
        let text = if self.trajectory.file.is_none() {
            text.to_string()
        } else {
            edit_section(text, "trajectory", |t| {
                t.remove("file");
                let rows =
                    toml::Value::try_from(&self.trajectory.waypoints).expect("waypoints serialize");
                t.insert("waypoints".into(), rows);
            })
        };
        let stick = self
            .operator
            .as_ref()
            .and_then(|o| Some((o.file.as_deref()?, o.file_path.as_deref()?)));
        match stick {
            Some((given, path)) if Path::new(given) != path => {
                edit_section(&text, "operator", |t| {
                    let path = path.to_string_lossy().into_owned();
                    t.insert("file".into(), toml::Value::String(path));
                })
            }
            _ => text,
        }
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

    /// The kinematic chain in SI.
    pub fn chain(&self) -> Chain {
        self.joints.chain(&self.tool)
    }

    /// The taught poses of a joint path, in SI.
    pub fn pose_list(&self) -> Vec<PoseWaypoint> {
        self.trajectory.pose_list(&self.joints)
    }

    /// The columns of a joint path's rows: `<joint>_deg` for a revolute
    /// joint, `<joint>_m` for a prismatic one, in kinematic order.
    pub fn pose_columns(&self) -> Vec<String> {
        self.joints.pose_columns()
    }

    /// The coordinate columns of the trajectory's rows: `x_m, y_m, z_m`,
    /// or the joints' (none for a polygon).
    pub fn row_columns(&self) -> Vec<String> {
        self.trajectory.row_columns(&self.joints)
    }

    /// Checks every value, section by section; the first problem found is
    /// returned.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let c = Checker { file };
        self.control.validate(&c)?;
        self.joints.validate(&c)?;
        self.tool.validate(&c)?;
        self.valves.validate(&c)?;
        self.pump.validate(&c)?;
        self.ik.validate(&c)?;
        self.valve_control.validate(&c)?;
        self.sensors.validate(self.control.rate_hz, &c)?;
        self.plant.validate(&c)?;
        self.validate_pressure_floor(&c)?;
        self.validate_trajectory(file)?;
        self.scaling.validate(&c)?;
        if let Some(share) = &self.pump_share {
            share.validate(self.control.rate_hz, &c)?;
        }
        self.validate_operator(&c)
    }

    /// Checks `[operator]`, and across it and `[scaling]`: the look-ahead
    /// plans along a path, which an operator's stick does not give.
    fn validate_operator(&self, c: &Checker) -> Result<(), ConfigError> {
        let Some(op) = &self.operator else {
            return Ok(());
        };
        op.validate(c)?;
        if self.scaling.mode == ScalingMode::Lookahead {
            return Err(c.err(
                "scaling.mode",
                format!(
                    "\"lookahead\" plans along a path, and `[operator]` (operator.source = \"{}\") gives none: set scaling.mode = \"pointwise\" or remove `[operator]`",
                    op.source.name()
                ),
            ));
        }
        Ok(())
    }

    /// Across `[plant]` and `[sensors]`: the simulator's chambers never
    /// read below the sensing stage's floor (they rest at the friction
    /// pressure), or every run would fail its pressure check.
    fn validate_pressure_floor(&self, c: &Checker) -> Result<(), ConfigError> {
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
        Ok(())
    }

    /// Checks `[trajectory]`: the keys of its kind, and only those; a
    /// polygon's values, or a waypoint or joint path's rows.
    fn validate_trajectory(&self, file: &str) -> Result<(), ConfigError> {
        let t = &self.trajectory;
        t.validate_keys_of_kind(file)?;
        match t.kind {
            TrajectoryKind::Polygon => t.validate_polygon(file),
            TrajectoryKind::Waypoints | TrajectoryKind::Joints => WaypointCheck {
                t,
                columns: &self.row_columns(),
                joints: &self.joints,
                tool: &self.tool,
                file,
            }
            .validate(),
        }
    }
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

/// [`resolve_beside`], made absolute (against the working directory), so
/// that the path holds wherever the configuration is handed on (a run
/// folder's copy); as resolved if that fails.
fn resolve_absolute(file: &str, name: &str) -> std::path::PathBuf {
    let p = resolve_beside(file, name);
    std::path::absolute(&p).unwrap_or(p)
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
