//! `[pump_share]`: this stack is one consumer of a pump that others share
//! too (a second boom, travel motors, a hammer), under a pump arbiter
//! (`flowbound arbiter`). The stack then reports its required flow to the
//! arbiter each cycle and enforces the share it is granted: nothing before
//! its first grant, nothing once grants stop coming for `timeout_ms`.
//! Optional as a whole: without it the stack has its pump to itself.

use serde::Deserialize;

use super::check::Checker;
use crate::document::ConfigError;

/// `[pump_share]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PumpShareConfig {
    /// The pump's name (the arbiter's `[arbiter] name`).
    pub arbiter: String,
    /// This stack's name among the arbiter's `[[consumer]]`s.
    pub consumer: String,
    /// With no new grant for this long the stack's share lapses to 0, ms
    /// (default 50; the arbiter's `timeout_ms` must be longer).
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: f64,
    /// The arbiter is on another computer: Zenoh endpoints of it
    /// (`tcp/HOST:PORT`, its `[arbiter] listen`); empty (the default): on
    /// this one, over shared memory.
    #[serde(default)]
    pub connect: Vec<String>,
}

fn default_timeout_ms() -> f64 {
    50.0
}

impl PumpShareConfig {
    /// Checks `[pump_share]`: names a pump and a consumer can have (they
    /// go into shared-memory file names), a positive timeout of at least
    /// two control periods.
    pub(super) fn validate(&self, rate_hz: f64, c: &Checker) -> Result<(), ConfigError> {
        for (key, name) in [
            ("pump_share.arbiter", &self.arbiter),
            ("pump_share.consumer", &self.consumer),
        ] {
            check_pump_name(name).map_err(|p| c.err(key, p))?;
        }
        c.positive("pump_share.timeout_ms", self.timeout_ms)?;
        for ep in &self.connect {
            if !ep.starts_with("tcp/") {
                return Err(c.err(
                    "pump_share.connect",
                    format!("`{ep}` is not a TCP endpoint (`tcp/HOST:PORT`)"),
                ));
            }
        }
        let two_periods_ms = 2000.0 / rate_hz;
        if self.timeout_ms < two_periods_ms {
            return Err(c.err(
                "pump_share.timeout_ms",
                format!(
                    "must be at least two control periods ({two_periods_ms} ms), got {}",
                    self.timeout_ms
                ),
            ));
        }
        Ok(())
    }

    /// The timeout in control cycles at `rate_hz`.
    pub fn timeout_cycles(&self, rate_hz: f64) -> u64 {
        (self.timeout_ms * rate_hz / 1000.0).round() as u64
    }
}

/// The problem with `name` as a pump's or a consumer's name, if any: 1 to
/// 24 letters, digits, `-` or `_` (it goes into shared-memory file names).
pub fn check_pump_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= 24
        && name
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "`{name}`: 1 to 24 letters, digits, `-` or `_` expected"
        ))
    }
}
