//! `[trajectory]`: the path the tool follows — a polygon, waypoints or
//! taught joint poses — its keys per kind, the polygon's checks, and the
//! path it builds.
//!
//! The rows of a waypoint or joint path are read and checked in
//! [`super::waypoints`], which uses the types here (not the other way).

use serde::Deserialize;

use super::check::err;
use super::joints::JointsConfig;
use crate::chain::Chain;
use crate::document::ConfigError;
use crate::trajectory::{
    JointPath, Path as TrajectoryPath, PoseWaypoint, SquarePath, Waypoint, WaypointPath,
};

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
    /// `<joint>_deg` (`<joint>_m` for a prismatic joint) column per joint
    /// instead of `x_m, y_m, z_m`.
    Joints,
}

impl TrajectoryKind {
    /// The name as written in the file.
    pub fn name(self) -> &'static str {
        match self {
            TrajectoryKind::Polygon => "polygon",
            TrajectoryKind::Waypoints => "waypoints",
            TrajectoryKind::Joints => "joints",
        }
    }
}

/// `[trajectory]`: the path, a polygon, waypoints or taught joint poses.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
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
    /// (`Config::row_columns`); checked by the configuration.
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

impl TrajectoryConfig {
    /// The path of an operator-mode run whose file gives none (`[operator]`
    /// without `[trajectory]`): the boom at rest at its home pose (each
    /// joint's `home_deg` / `home_m`), a joint path of that one pose held
    /// for `HOLD_S`. The boom starts there, as it would at a path's start;
    /// the operator's stick moves it from there (the path is never
    /// followed).
    pub(super) fn at_home(joints: &JointsConfig) -> Self {
        /// How long the rest path lasts, s (any positive time: operator
        /// mode runs for `--duration`, or until stopped).
        const HOLD_S: f64 = 1.0;
        let home: std::collections::BTreeMap<String, f64> = joints
            .pose_columns()
            .into_iter()
            .zip(joints.list())
            .map(|(column, j)| (column, j.limits().2))
            .collect();
        let row = |duration_s: f64| WaypointConfig {
            duration_s,
            dwell_s: 0.0,
            coordinates: home.clone(),
        };
        TrajectoryConfig {
            kind: TrajectoryKind::Joints,
            waypoints: vec![row(0.0), row(HOLD_S)],
            ..TrajectoryConfig::default()
        }
    }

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

    /// The coordinate columns of its rows: `x_m, y_m, z_m`, or the
    /// joints' (none for a polygon).
    pub(super) fn row_columns(&self, joints: &JointsConfig) -> Vec<String> {
        match self.kind {
            TrajectoryKind::Polygon => Vec::new(),
            TrajectoryKind::Waypoints => WAYPOINT_COLUMNS.iter().map(|c| c.to_string()).collect(),
            TrajectoryKind::Joints => joints.pose_columns(),
        }
    }

    /// The taught poses of a joint path, in SI.
    pub(super) fn pose_list(&self, joints: &JointsConfig) -> Vec<PoseWaypoint> {
        let columns = joints.pose_columns();
        let joints = joints.list();
        self.waypoints
            .iter()
            .map(|w| PoseWaypoint {
                duration_s: w.duration_s,
                q: std::array::from_fn(|j| match joints.get(j) {
                    Some(joint) => joint.to_si(w.get(&columns[j])),
                    None => 0.0,
                }),
                dwell_s: w.dwell_s,
            })
            .collect()
    }

    /// The path it describes, on `joints` and their `chain`.
    pub(super) fn path(&self, joints: &JointsConfig, chain: Chain) -> TrajectoryPath {
        match self.kind {
            TrajectoryKind::Polygon => TrajectoryPath::Polygon(SquarePath::new(
                &self.corners_m,
                self.segment_time_s.unwrap_or(f64::NAN),
                self.rest_time_s.unwrap_or(0.0),
            )),
            TrajectoryKind::Waypoints => {
                TrajectoryPath::Waypoints(WaypointPath::new(&self.waypoint_list(), self.closed))
            }
            TrajectoryKind::Joints => {
                TrajectoryPath::Joints(JointPath::new(&self.pose_list(joints), self.closed, chain))
            }
        }
    }

    /// Checks that no key of another kind is given (a polygon's beside
    /// waypoints, waypoints' beside a polygon).
    pub(super) fn validate_keys_of_kind(&self, file: &str) -> Result<(), ConfigError> {
        let unused = |key: &str, kind: &str| {
            err(
                file,
                format!("trajectory.{key}"),
                format!("is for kind = \"{kind}\", not this kind"),
            )
        };
        let (others, of) = match self.kind {
            TrajectoryKind::Polygon => (
                [
                    ("file", self.file.is_some()),
                    ("waypoints", !self.waypoints.is_empty()),
                    ("closed", self.closed),
                ],
                "waypoints\" or \"joints",
            ),
            TrajectoryKind::Waypoints | TrajectoryKind::Joints => (
                [
                    ("corners_m", !self.corners_m.is_empty()),
                    ("segment_time_s", self.segment_time_s.is_some()),
                    ("rest_time_s", self.rest_time_s.is_some()),
                ],
                "polygon",
            ),
        };
        match others.into_iter().find(|(_, set)| *set) {
            Some((key, _)) => Err(unused(key, of)),
            None => Ok(()),
        }
    }

    /// Checks a polygon: at least two finite corners, a segment time > 0
    /// and a rest ≥ 0.
    pub(super) fn validate_polygon(&self, file: &str) -> Result<(), ConfigError> {
        let e = |key: &str, problem: String| err(file, key, problem);
        if self.corners_m.len() < 2 {
            return Err(e(
                "trajectory.corners_m",
                format!("needs at least 2 corners, got {}", self.corners_m.len()),
            ));
        }
        for (i, c) in self.corners_m.iter().enumerate() {
            if !c.iter().all(|v| v.is_finite()) {
                return Err(e(
                    "trajectory.corners_m",
                    format!("corner {i} has a non-finite coordinate"),
                ));
            }
        }
        match self.segment_time_s {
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
        match self.rest_time_s {
            Some(v) if v.is_finite() && v >= 0.0 => Ok(()),
            Some(v) => Err(e("trajectory.rest_time_s", format!("must be ≥ 0, got {v}"))),
            None => Err(e(
                "trajectory.rest_time_s",
                "missing (a polygon needs it)".into(),
            )),
        }
    }
}
