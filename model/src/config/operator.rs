//! `[operator]`: boom-tip control from an operator's stick instead of a
//! path — where the input comes from, what a deflection means per axis
//! (`[operator.axes.x]`, `.y`, `.z`, `.tool`), the demand's rate limit, the
//! input timeout and, for a gamepad or joystick, which device inputs drive
//! it. Optional as a whole: without it the stack follows `[trajectory]`.
//!
//! Plain data only: `flowbound-operator` builds its stick, deadman and
//! evdev map from these values; this crate does not depend on it. Evdev
//! codes may be written as integers or as their Linux names (`"ABS_X"`,
//! `"BTN_TR"`), held here as the integers.

use serde::Deserialize;
use serde::de::{self, Deserializer, Visitor};
use std::fmt;
use std::path::{Path, PathBuf};

use super::check::Checker;
use crate::document::ConfigError;

/// `[operator] source`: where the stick comes from.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum OperatorSource {
    /// A CSV of stick deflections over time (`file`).
    File,
    /// The terminal: keys held move the tool.
    Keyboard,
    /// A gamepad or joystick through Linux evdev (`device`).
    Evdev,
    /// A remote operator station over Zenoh.
    Zenoh,
}

impl OperatorSource {
    /// The name as written in the file.
    pub fn name(self) -> &'static str {
        match self {
            OperatorSource::File => "file",
            OperatorSource::Keyboard => "keyboard",
            OperatorSource::Evdev => "evdev",
            OperatorSource::Zenoh => "zenoh",
        }
    }
}

/// `[operator] frame`: the frame the stick's x, y, z are velocities in.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum OperatorFrame {
    /// The machine's base frame (the default).
    #[default]
    Base,
    /// The boom's own frame: turned with the first joint, so "forward"
    /// stays along the boom as it slews.
    Boom,
}

/// The Linux `ABS_*` names a stick axis's `code` may be given as, with
/// their values (`linux/input-event-codes.h`).
pub const ABS_NAMES: [(&str, u16); 19] = [
    ("ABS_X", 0x00),
    ("ABS_Y", 0x01),
    ("ABS_Z", 0x02),
    ("ABS_RX", 0x03),
    ("ABS_RY", 0x04),
    ("ABS_RZ", 0x05),
    ("ABS_THROTTLE", 0x06),
    ("ABS_RUDDER", 0x07),
    ("ABS_WHEEL", 0x08),
    ("ABS_GAS", 0x09),
    ("ABS_BRAKE", 0x0a),
    ("ABS_HAT0X", 0x10),
    ("ABS_HAT0Y", 0x11),
    ("ABS_HAT1X", 0x12),
    ("ABS_HAT1Y", 0x13),
    ("ABS_HAT2X", 0x14),
    ("ABS_HAT2Y", 0x15),
    ("ABS_HAT3X", 0x16),
    ("ABS_HAT3Y", 0x17),
];

/// The largest `ABS_*` code (`ABS_MAX`).
pub const ABS_MAX: u16 = 0x3f;

/// The Linux `BTN_*` names the `enable_button` may be given as, with
/// their values (`linux/input-event-codes.h`; `BTN_A` is `BTN_SOUTH`).
pub const BUTTON_NAMES: [(&str, u16); 32] = [
    ("BTN_TRIGGER", 0x120),
    ("BTN_THUMB", 0x121),
    ("BTN_THUMB2", 0x122),
    ("BTN_TOP", 0x123),
    ("BTN_TOP2", 0x124),
    ("BTN_PINKIE", 0x125),
    ("BTN_BASE", 0x126),
    ("BTN_BASE2", 0x127),
    ("BTN_BASE3", 0x128),
    ("BTN_BASE4", 0x129),
    ("BTN_BASE5", 0x12a),
    ("BTN_BASE6", 0x12b),
    ("BTN_DEAD", 0x12f),
    ("BTN_SOUTH", 0x130),
    ("BTN_A", 0x130),
    ("BTN_EAST", 0x131),
    ("BTN_B", 0x131),
    ("BTN_C", 0x132),
    ("BTN_NORTH", 0x133),
    ("BTN_X", 0x133),
    ("BTN_WEST", 0x134),
    ("BTN_Y", 0x134),
    ("BTN_Z", 0x135),
    ("BTN_TL", 0x136),
    ("BTN_TR", 0x137),
    ("BTN_TL2", 0x138),
    ("BTN_TR2", 0x139),
    ("BTN_SELECT", 0x13a),
    ("BTN_START", 0x13b),
    ("BTN_MODE", 0x13c),
    ("BTN_THUMBL", 0x13d),
    ("BTN_THUMBR", 0x13e),
];

/// The largest key or button code (`KEY_MAX`): a deadman may be any key
/// the device reports (a foot switch often sends a `KEY_*`).
pub const KEY_MAX: u16 = 0x2ff;

/// The enable button when none is given: `BTN_TR`, the right shoulder
/// button of a gamepad.
pub const DEFAULT_ENABLE_BUTTON: u16 = 0x137;

/// A device axis's raw range when none is given: a 16-bit stick's.
pub const DEFAULT_AXIS_RANGE: (i32, i32) = (-32768, 32767);

/// An evdev `ABS_*` code, written as an integer or a name in [`ABS_NAMES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AbsCode(pub u16);

/// An evdev key or button code (`BTN_*`), written as an integer or a name
/// in [`BUTTON_NAMES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ButtonCode(pub u16);

/// Reads an evdev code: an integer up to `max`, or one of `names`.
struct CodeVisitor {
    /// `ABS_*` or `BTN_*`, for the messages.
    what: &'static str,
    names: &'static [(&'static str, u16)],
    max: u16,
}

impl<'de> Visitor<'de> for CodeVisitor {
    type Value = u16;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "an {} code: an integer 0..={} or a name such as `{}`",
            self.what, self.max, self.names[0].0
        )
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<u16, E> {
        match u16::try_from(v) {
            Ok(c) if c <= self.max => Ok(c),
            _ => Err(E::custom(format!(
                "must be an {} code in 0..={} ({:#x}), got {v}",
                self.what, self.max, self.max
            ))),
        }
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<u16, E> {
        self.visit_i64(i64::try_from(v).unwrap_or(i64::MAX))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<u16, E> {
        let name = v.trim();
        match self
            .names
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
        {
            Some(&(_, c)) => Ok(c),
            None => Err(E::custom(format!(
                "unknown {} name `{v}`, expected an integer or one of {}",
                self.what,
                self.names
                    .iter()
                    .map(|(n, _)| format!("`{n}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }
}

impl<'de> Deserialize<'de> for AbsCode {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(CodeVisitor {
            what: "ABS_*",
            names: &ABS_NAMES,
            max: ABS_MAX,
        })
        .map(AbsCode)
    }
}

impl<'de> Deserialize<'de> for ButtonCode {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(CodeVisitor {
            what: "BTN_*",
            names: &BUTTON_NAMES,
            max: KEY_MAX,
        })
        .map(ButtonCode)
    }
}

/// `[operator]`: boom-tip control from an operator's stick.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OperatorConfig {
    /// `file`, `keyboard`, `evdev` or `zenoh`.
    pub source: OperatorSource,
    /// File: the stick CSV (`t_s`, `x`, `y`, `z`, `tool`, `enable`), as
    /// written: absolute, or relative to the configuration file
    /// ([`OperatorConfig::stick_file`] is it resolved).
    pub file: Option<String>,
    /// `file` resolved against the configuration file's folder (set when
    /// the configuration is read; `None` without `file`).
    #[serde(skip)]
    pub file_path: Option<PathBuf>,
    /// Evdev: the device, a path (`/dev/input/event3`,
    /// `/dev/input/by-id/…`) or the name it reports (`Logitech Gamepad
    /// F310`).
    pub device: Option<String>,
    /// The frame the stick's x, y, z are velocities in (default `base`).
    #[serde(default)]
    pub frame: OperatorFrame,
    /// Input older than this stops the demand, ms (default 100; (0, 10 000]).
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: f64,
    /// The demand's rate limit: its largest change per second, in units of
    /// each axis's maximum speed, 1/s (default 4: full speed in 0.25 s).
    #[serde(default = "default_max_accel")]
    pub max_accel: f64,
    /// The shaping, and for evdev the device axis, of each demand axis.
    #[serde(default)]
    pub axes: OperatorAxes,
    /// Evdev: the enable (deadman) button's code (default `BTN_TR`).
    pub enable_button: Option<ButtonCode>,
}

/// `[operator.axes]`: one optional table per demand axis.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct OperatorAxes {
    /// Tool-tip velocity along x (m/s).
    pub x: Option<AxisConfig>,
    /// Tool-tip velocity along y (m/s).
    pub y: Option<AxisConfig>,
    /// Tool-tip velocity along z (m/s).
    pub z: Option<AxisConfig>,
    /// Tool angle rate (rad/s), where the machine has a redundant joint.
    pub tool: Option<AxisConfig>,
}

/// The demand axes' names, in the order of [`OperatorAxes::tables`] (the
/// operator crate's `AXES`).
pub const OPERATOR_AXES: [&str; 4] = ["x", "y", "z", "tool"];

impl OperatorAxes {
    /// Each axis's table as given (`None`: not in the file), in
    /// [`OPERATOR_AXES`] order.
    pub fn tables(&self) -> [Option<&AxisConfig>; 4] {
        [&self.x, &self.y, &self.z, &self.tool].map(Option::as_ref)
    }

    /// Each axis's settings, the defaults where its table is not given, in
    /// [`OPERATOR_AXES`] order.
    pub fn get(&self) -> [AxisConfig; 4] {
        self.tables().map(|t| t.cloned().unwrap_or_default())
    }
}

/// `[operator.axes.<a>]`: what one demand axis's deflection means.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AxisConfig {
    /// Speed at full deflection, m/s (rad/s for `tool`) (default 0.3; > 0).
    #[serde(default = "default_max_speed")]
    pub max_speed: f64,
    /// Deflections below this are zero (default 0.05; 0…0.5).
    #[serde(default = "default_dead_band")]
    pub dead_band: f64,
    /// Expo, 0 linear … 1 cubic (default 0.3).
    #[serde(default = "default_expo")]
    pub expo: f64,
    /// The axis runs the other way (default false).
    #[serde(default)]
    pub invert: bool,
    /// Evdev: the device axis's `ABS_*` code; an axis without one is not
    /// driven by the device.
    pub code: Option<AbsCode>,
    /// Evdev: the raw value at one end (default −32768).
    pub min: Option<i32>,
    /// Evdev: the raw value at the other end (default 32767; > `min`).
    pub max: Option<i32>,
}

impl Default for AxisConfig {
    fn default() -> Self {
        AxisConfig {
            max_speed: default_max_speed(),
            dead_band: default_dead_band(),
            expo: default_expo(),
            invert: false,
            code: None,
            min: None,
            max: None,
        }
    }
}

impl AxisConfig {
    /// Evdev: the raw range `(min, max)`, [`DEFAULT_AXIS_RANGE`] where not given.
    pub fn range(&self) -> (i32, i32) {
        (
            self.min.unwrap_or(DEFAULT_AXIS_RANGE.0),
            self.max.unwrap_or(DEFAULT_AXIS_RANGE.1),
        )
    }
}

fn default_timeout_ms() -> f64 {
    100.0
}

fn default_max_accel() -> f64 {
    4.0
}

fn default_max_speed() -> f64 {
    0.3
}

fn default_dead_band() -> f64 {
    0.05
}

fn default_expo() -> f64 {
    0.3
}

impl OperatorConfig {
    /// The input timeout, s.
    pub fn timeout_s(&self) -> f64 {
        self.timeout_ms / 1000.0
    }

    /// Evdev: the enable button's code ([`DEFAULT_ENABLE_BUTTON`] where
    /// not given).
    pub fn enable_button(&self) -> u16 {
        self.enable_button
            .map_or(DEFAULT_ENABLE_BUTTON, |ButtonCode(c)| c)
    }

    /// File: the stick CSV, resolved against the configuration file's
    /// folder (as written where the configuration was not read from a
    /// file or text, e.g. deserialized on its own).
    pub fn stick_file(&self) -> Option<&Path> {
        self.file_path
            .as_deref()
            .or(self.file.as_deref().map(Path::new))
    }

    /// Sets [`Self::file_path`]: `file` with `resolve` (the configuration
    /// file's rule for the paths it names).
    pub(super) fn resolve_file(&mut self, resolve: impl FnOnce(&str) -> PathBuf) {
        self.file_path = self.file.as_deref().map(resolve);
    }

    /// Checks `[operator]`: the keys of its source, and only those; each
    /// value in its range.
    pub(super) fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        self.validate_source_keys(c)?;
        let t = self.timeout_ms;
        if !(t.is_finite() && t > 0.0 && t <= 10_000.0) {
            return Err(c.err(
                "operator.timeout_ms",
                format!("must be in (0, 10000] ms, got {t}"),
            ));
        }
        c.positive("operator.max_accel", self.max_accel)?;
        for (name, axis) in OPERATOR_AXES.iter().zip(self.axes.tables()) {
            if let Some(a) = axis {
                a.validate(name, self.source, c)?;
            }
        }
        if self.source == OperatorSource::Evdev {
            self.validate_device_axes(c)?;
        }
        Ok(())
    }

    /// `file` for source `file` and `device`, `enable_button` for `evdev`:
    /// required, or not allowed, by the source.
    fn validate_source_keys(&self, c: &Checker) -> Result<(), ConfigError> {
        let source = self.source;
        let keys: [(&str, OperatorSource, Option<&str>); 2] = [
            ("file", OperatorSource::File, self.file.as_deref()),
            ("device", OperatorSource::Evdev, self.device.as_deref()),
        ];
        for (key, needs, value) in keys {
            let at = format!("operator.{key}");
            match value {
                None if source == needs => {
                    return Err(c.err(
                        "operator.source",
                        format!(
                            "source = \"{}\" needs `operator.{key}`, which is not given",
                            needs.name()
                        ),
                    ));
                }
                Some(_) if source != needs => return Err(not_for_source(c, &at, needs)),
                Some(v) if v.trim().is_empty() => {
                    return Err(c.err(&at, "must not be empty".into()));
                }
                _ => {}
            }
        }
        if self.enable_button.is_some() && source != OperatorSource::Evdev {
            return Err(not_for_source(
                c,
                "operator.enable_button",
                OperatorSource::Evdev,
            ));
        }
        Ok(())
    }

    /// Evdev: at least one axis driven by the device, no device axis
    /// driving two.
    fn validate_device_axes(&self, c: &Checker) -> Result<(), ConfigError> {
        let mut seen: Vec<(&str, u16)> = Vec::new();
        for (name, axis) in OPERATOR_AXES.iter().zip(self.axes.tables()) {
            let Some(AbsCode(code)) = axis.and_then(|a| a.code) else {
                continue;
            };
            if let Some((other, _)) = seen.iter().find(|(_, c)| *c == code) {
                return Err(c.err(
                    &format!("operator.axes.{name}.code"),
                    format!("{code:#x} already drives `operator.axes.{other}`"),
                ));
            }
            seen.push((name, code));
        }
        if seen.is_empty() {
            return Err(c.err(
                "operator.axes",
                "source = \"evdev\" needs at least one axis the device drives: `[operator.axes.x]` … with the `code` of its ABS_* axis".into(),
            ));
        }
        Ok(())
    }
}

/// An error at `key`: it is for `source` only.
fn not_for_source(c: &Checker, key: &str, source: OperatorSource) -> ConfigError {
    c.err(key, format!("is for source = \"{}\" only", source.name()))
}

impl AxisConfig {
    /// Checks `[operator.axes.<name>]` for `source`.
    fn validate(&self, name: &str, source: OperatorSource, c: &Checker) -> Result<(), ConfigError> {
        let key = |k: &str| format!("operator.axes.{name}.{k}");
        c.positive(&key("max_speed"), self.max_speed)?;
        if !(0.0..=0.5).contains(&self.dead_band) {
            return Err(c.err(
                &key("dead_band"),
                format!("must be in [0, 0.5], got {}", self.dead_band),
            ));
        }
        if !(0.0..=1.0).contains(&self.expo) {
            return Err(c.err(
                &key("expo"),
                format!("must be in [0, 1], got {}", self.expo),
            ));
        }
        let device_keys = [
            ("code", self.code.is_some()),
            ("min", self.min.is_some()),
            ("max", self.max.is_some()),
        ];
        if source != OperatorSource::Evdev {
            if let Some((k, _)) = device_keys.iter().find(|(_, given)| *given) {
                return Err(not_for_source(c, &key(k), OperatorSource::Evdev));
            }
            return Ok(());
        }
        if self.code.is_none() {
            return Err(c.err(
                &format!("operator.axes.{name}"),
                "source = \"evdev\": give the `code` of the device axis that drives it, or leave the table out".into(),
            ));
        }
        let (min, max) = self.range();
        if min >= max {
            let at = if self.max.is_some() { "max" } else { "min" };
            return Err(c.err(
                &key(at),
                format!("the range must have min < max, got min = {min}, max = {max}"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::document::Document;

    /// `[operator]` of `text`, parsed and checked, as `o.toml`.
    fn operator(text: &str) -> Result<OperatorConfig, ConfigError> {
        let doc = Document::parse(text, "o.toml")?;
        let o = doc
            .section::<Option<OperatorConfig>>("operator")?
            .expect("[operator]");
        o.validate(&Checker { file: "o.toml" })
            .map_err(|e| doc.locate(e))?;
        Ok(o)
    }

    const EVDEV: &str = "[operator]\nsource = \"evdev\"\ndevice = \"/dev/input/event3\"\n[operator.axes.x]\ncode = \"ABS_X\"\n";

    #[test]
    fn a_minimal_section_has_the_defaults() {
        let o = operator("[operator]\nsource = \"keyboard\"\n").unwrap();
        assert_eq!(o.source, OperatorSource::Keyboard);
        assert_eq!(o.frame, OperatorFrame::Base);
        assert_eq!(
            (o.timeout_ms, o.timeout_s(), o.max_accel),
            (100.0, 0.1, 4.0)
        );
        assert_eq!(o.enable_button(), 0x137);
        assert_eq!((o.file.as_deref(), o.device.as_deref()), (None, None));
        for a in o.axes.get() {
            assert_eq!((a.max_speed, a.dead_band, a.expo), (0.3, 0.05, 0.3));
            assert!(!a.invert && a.code.is_none());
            assert_eq!(a.range(), (-32768, 32767));
        }
        let o = operator("[operator]\nsource = \"zenoh\"\nframe = \"boom\"\n").unwrap();
        assert_eq!(
            (o.source, o.frame),
            (OperatorSource::Zenoh, OperatorFrame::Boom)
        );
    }

    #[test]
    fn an_evdev_section_maps_codes_by_name_or_number() {
        let text = "[operator]\nsource = \"evdev\"\ndevice = \"/dev/input/event3\"\nenable_button = \"BTN_SOUTH\"\n\
                    [operator.axes.x]\ncode = \"ABS_X\"\ninvert = true\nmin = 0\nmax = 255\n\
                    [operator.axes.z]\ncode = 4\nmax_speed = 0.2\n\
                    [operator.axes.tool]\ncode = \"abs_hat0y\"\n";
        let o = operator(text).unwrap();
        let [x, y, z, tool] = o.axes.tables();
        let (x, z) = (x.unwrap(), z.unwrap());
        assert_eq!(
            (x.code, x.invert, x.range()),
            (Some(AbsCode(0)), true, (0, 255))
        );
        assert!(y.is_none());
        assert_eq!(
            (z.code, z.max_speed, z.dead_band),
            (Some(AbsCode(4)), 0.2, 0.05)
        );
        assert_eq!(tool.unwrap().code, Some(AbsCode(0x11)));
        assert_eq!(o.enable_button(), 0x130);
        assert_eq!(operator(EVDEV).unwrap().enable_button(), 0x137);
        for (button, code) in [("0x120", 0x120), ("\"BTN_TRIGGER\"", 0x120), ("57", 57)] {
            let text = EVDEV.replace("source", &format!("enable_button = {button}\nsource"));
            assert_eq!(operator(&text).unwrap().enable_button(), code, "{button}");
        }
    }

    #[test]
    fn each_bad_value_names_its_key() {
        let base = "[operator]\nsource = \"keyboard\"\n";
        let axis = |lines: &str| format!("{base}[operator.axes.z]\n{lines}\n");
        for (text, key, says) in [
            (
                format!("{base}timeout_ms = 0"),
                "operator.timeout_ms",
                "(0, 10000]",
            ),
            (
                format!("{base}timeout_ms = 10001"),
                "operator.timeout_ms",
                "(0, 10000]",
            ),
            (
                format!("{base}timeout_ms = nan"),
                "operator.timeout_ms",
                "(0, 10000]",
            ),
            (
                format!("{base}max_accel = 0.0"),
                "operator.max_accel",
                "must be > 0",
            ),
            (
                format!("{base}max_accel = inf"),
                "operator.max_accel",
                "finite",
            ),
            (
                axis("dead_band = 0.6"),
                "operator.axes.z.dead_band",
                "[0, 0.5]",
            ),
            (
                axis("dead_band = -0.1"),
                "operator.axes.z.dead_band",
                "[0, 0.5]",
            ),
            (axis("expo = 1.5"), "operator.axes.z.expo", "[0, 1]"),
            (
                axis("max_speed = 0.0"),
                "operator.axes.z.max_speed",
                "must be > 0",
            ),
            (
                axis("max_speed = nan"),
                "operator.axes.z.max_speed",
                "finite",
            ),
            (
                axis("code = \"ABS_X\""),
                "operator.axes.z.code",
                "is for source = \"evdev\"",
            ),
            (
                axis("min = 0"),
                "operator.axes.z.min",
                "is for source = \"evdev\"",
            ),
            (
                format!("{base}file = \"s.csv\""),
                "operator.file",
                "is for source = \"file\"",
            ),
            (
                format!("{base}device = \"pad\""),
                "operator.device",
                "is for source = \"evdev\"",
            ),
            (
                format!("{base}enable_button = \"BTN_TR\""),
                "operator.enable_button",
                "is for source = \"evdev\"",
            ),
            (
                format!("{base}frame = \"tool\""),
                "operator.frame",
                "unknown variant",
            ),
            (axis("invert = 1"), "operator.axes.z.invert", "invalid type"),
        ] {
            let e = operator(&text).unwrap_err();
            assert_eq!(
                (e.file.as_str(), e.key.as_str()),
                ("o.toml", key),
                "{text}: {e}"
            );
            assert!(e.problem.contains(says), "{text}: {e}");
            assert!(e.line.is_some(), "{text}: {e}");
        }
    }

    #[test]
    fn each_source_needs_its_keys() {
        let e = operator("[operator]\nsource = \"file\"\n").unwrap_err();
        assert_eq!(e.key, "operator.source", "{e}");
        assert!(e.problem.contains("`operator.file`"), "{e}");
        let e = operator("[operator]\nsource = \"evdev\"\n").unwrap_err();
        assert_eq!(e.key, "operator.source", "{e}");
        assert!(e.problem.contains("`operator.device`"), "{e}");
        let e = operator("[operator]\nsource = \"file\"\nfile = \" \"\n").unwrap_err();
        assert_eq!(e.key, "operator.file", "{e}");
        let e = operator("[operator]\nsource = \"joystick\"\n").unwrap_err();
        assert_eq!(e.key, "operator.source", "{e}");
        assert!(e.problem.contains("`evdev`"), "{e}");
        let e = operator("[operator]\nframe = \"base\"\n").unwrap_err();
        assert!(e.problem.contains("missing field `source`"), "{e}");
        let o = operator("[operator]\nsource = \"file\"\nfile = \"stick.csv\"\n").unwrap();
        assert_eq!(o.stick_file(), Some(Path::new("stick.csv")));
    }

    #[test]
    fn a_bad_evdev_mapping_names_its_key() {
        let check = |text: &str, key: &str, says: &str| {
            let e = operator(text).unwrap_err();
            assert_eq!(e.key, key, "{text}: {e}");
            assert!(e.problem.contains(says), "{text}: {e}");
        };
        let no_axes = "[operator]\nsource = \"evdev\"\ndevice = \"Logitech Gamepad F310\"\n";
        check(no_axes, "operator.axes", "at least one axis");
        check(
            &format!("{EVDEV}[operator.axes.y]\nmax_speed = 0.2\n"),
            "operator.axes.y",
            "`code`",
        );
        check(
            &format!("{EVDEV}[operator.axes.y]\ncode = 0\n"),
            "operator.axes.y.code",
            "already drives `operator.axes.x`",
        );
        check(
            &format!("{EVDEV}min = 10\nmax = 10\n"),
            "operator.axes.x.max",
            "min < max",
        );
        check(
            &format!("{EVDEV}min = 40000\n"),
            "operator.axes.x.min",
            "min < max",
        );
        check(
            &format!("{EVDEV}max = 2.5\n"),
            "operator.axes.x.max",
            "invalid type",
        );
        check(
            &EVDEV.replace("\"ABS_X\"", "\"ABS_Q\""),
            "operator.axes.x.code",
            "unknown ABS_* name `ABS_Q`",
        );
        check(
            &EVDEV.replace("\"ABS_X\"", "64"),
            "operator.axes.x.code",
            "0..=63",
        );
        check(
            &EVDEV.replace("\"ABS_X\"", "-1"),
            "operator.axes.x.code",
            "0..=63",
        );
        check(
            &EVDEV.replace("\"ABS_X\"", "1.5"),
            "operator.axes.x.code",
            "ABS_* code",
        );
        let button = |b: &str| EVDEV.replace("source", &format!("enable_button = {b}\nsource"));
        check(
            &button("\"BTN_NOPE\""),
            "operator.enable_button",
            "unknown BTN_* name",
        );
        check(&button("768"), "operator.enable_button", "0..=767");
        check(
            &EVDEV.replace("device = \"/dev/input/event3\"", "device = \"\""),
            "operator.device",
            "empty",
        );
    }

    #[test]
    fn unknown_keys_are_rejected_with_their_line() {
        let e = operator("[operator]\nsource = \"keyboard\"\ntimeout_s = 0.1\n").unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("operator.timeout_s", Some(3)),
            "{e}"
        );
        assert!(e.problem.contains("unknown field `timeout_s`"), "{e}");
        let e = operator("[operator]\nsource = \"keyboard\"\n[operator.axes.w]\nexpo = 0.1\n")
            .unwrap_err();
        assert_eq!(e.key, "operator.axes.w", "{e}");
        assert!(e.problem.contains("unknown field `w`"), "{e}");
        let e = operator("[operator]\nsource = \"keyboard\"\n[operator.axes.x]\ndeadband = 0.1\n")
            .unwrap_err();
        assert_eq!(
            (e.key.as_str(), e.line),
            ("operator.axes.x.deadband", Some(4)),
            "{e}"
        );
    }

    /// `[operator]` needs no `[trajectory]`: the boom starts at its home
    /// pose. A path run without one is an error naming the key.
    #[test]
    fn the_trajectory_is_optional_in_operator_mode_only() {
        use crate::config::{Config, DEFAULT_TOML};
        let start = 1 + DEFAULT_TOML.find("\n[trajectory]").expect("[trajectory]");
        let end = DEFAULT_TOML[start + 1..]
            .find("\n[")
            .map_or(DEFAULT_TOML.len(), |e| start + 1 + e + 1);
        let without = format!("{}{}", &DEFAULT_TOML[..start], &DEFAULT_TOML[end..]);
        assert!(!without.contains("\n[trajectory]"));
        let e = Config::from_toml_str(&without, "p.toml").unwrap_err();
        assert_eq!(e.key, "trajectory", "{e}");
        assert!(e.problem.contains("[operator]"), "{e}");
        let text = without + "\n[operator]\nsource = \"keyboard\"\n";
        let config = Config::from_toml_str(&text, "o.toml").unwrap();
        let boom = config.boom();
        assert_eq!(boom.path.start_pose(), Some(boom.q_home));
        assert!(boom.path.end_s() > 0.0);
    }
}
