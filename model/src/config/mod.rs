//! The configuration: parsed once into typed structs, validated at start-up.
//!
//! Units in the file are the ones engineers read off data sheets (degrees,
//! l/min, bar, mm, cm³) and every key says its unit; [`Config::boom`] turns the
//! whole file into SI once, so no stage converts anything in its loop.
//!
//! Unknown keys, missing keys, wrong types, non-finite or out-of-range numbers
//! and geometry that cannot be built are all [`ConfigError`]s that name the
//! file, the key (with its line where it can be found) and the problem.
//!
//! One module per section, each holding what its section parses, checks
//! and builds; every public name is re-exported here, so the modules are
//! private and `config::X` is the one path:
//! - `file`: [`Config`] as a whole — reading, the checks across sections,
//!   the text handed on to a run;
//! - `control`, `tool`, `valves`, `pump`, `ik`, `valve_control`,
//!   `sensors`, `plant`, `scaling`, `operator`, `pump_share`, `record`: the sections of those names;
//! - `joints`: `[joints]` and each joint (with its `sensor`), and
//!   `motor`, `cylinder`: a joint's actuator;
//! - `trajectory`: `[trajectory]` and its polygon, `waypoints`: the rows of
//!   a waypoint or joint path and their CSV file;
//! - `boom`: [`Boom`], the whole in SI, and the machine's fingerprint;
//! - `check`: the checks every section shares.
//!
//! The imports run one way, from `boom` through `file` to the sections and
//! on to `check`: no module uses this one or one that uses it. Where a
//! check needs what uses it (a cylinder its joint), it gets a plain value
//! of a type from below (`cylinder`'s `DrivenJoint`).

mod boom;
mod check;
mod control;
mod cylinder;
mod file;
mod ik;
mod joints;
mod motor;
mod operator;
mod plant;
mod pump;
mod pump_share;
mod record;
mod scaling;
mod sensors;
mod tool;
mod trajectory;
mod valve_control;
mod valves;
mod waypoints;

#[cfg(test)]
mod testing;
#[cfg(test)]
mod tests;

pub use crate::document::ConfigError;
pub use boom::Boom;
pub use control::ControlConfig;
pub use cylinder::CylinderConfig;
pub use file::{Config, DEFAULT_NAME, DEFAULT_TOML};
pub use ik::IkConfig;
pub use joints::{JointConfig, JointSensorConfig, JointsConfig};
pub use motor::MotorConfig;
pub use operator::{
    ABS_MAX, ABS_NAMES, AbsCode, AxisConfig, BUTTON_NAMES, ButtonCode, DEFAULT_AXIS_RANGE,
    DEFAULT_ENABLE_BUTTON, KEY_MAX, OPERATOR_AXES, OperatorAxes, OperatorConfig, OperatorFrame,
    OperatorSource,
};
pub use plant::{Obstacle, ObstacleConfig, ObstacleKind, PlantConfig, PlantKind};
pub use pump::{EngineConfig, PumpConfig};
pub use pump_share::{PumpShareConfig, check_pump_name};
pub use record::{Encoding, Keep, OnFull, Outputs, RecordConfig};
pub use scaling::{ScalingConfig, ScalingMode};
pub use sensors::{SensorsConfig, StuckWithoutPressure};
pub use tool::ToolConfig;
pub use trajectory::{
    SourceLine, TrajectoryConfig, TrajectoryKind, WAYPOINT_COLUMNS, WaypointConfig,
};
pub use valve_control::ValveControlConfig;
pub use valves::ValvesConfig;
pub use waypoints::parse_waypoints_csv;
