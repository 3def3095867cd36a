//! `[zenoh]`: the section of the configuration file the Zenoh bridge owns —
//! how it joins the network, what it publishes, how much remote input it
//! takes. Parsed from the run's [`Document`] and validated here.

use flowbound_model::document::{ConfigError, Document};
use serde::Deserialize;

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
    /// Most operator stick samples (`operator_stick`, a remote operator
    /// station's stream) accepted per second; more are counted and
    /// dropped. A rate of its own: a station streams tens a second.
    pub max_stick_rate_hz: f64,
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
            max_stick_rate_hz: 200.0,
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
        if !(self.max_stick_rate_hz.is_finite()
            && self.max_stick_rate_hz > 0.0
            && self.max_stick_rate_hz <= 1000.0)
        {
            return e(
                "max_stick_rate_hz",
                format!("must be > 0 and ≤ 1000, got {}", self.max_stick_rate_hz),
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

impl ZenohConfig {
    /// The section's name in the file.
    pub const SECTION: &'static str = "zenoh";

    /// `[zenoh]` of `doc` (the defaults if it has none), validated against
    /// the control rate `rate_hz` (`[control] rate_hz`).
    pub fn from_document(doc: &Document, rate_hz: f64) -> Result<ZenohConfig, ConfigError> {
        let zenoh: ZenohConfig = doc.section(Self::SECTION)?;
        zenoh
            .check(rate_hz)
            .map_err(|(key, problem)| doc.error(key, problem))?;
        Ok(zenoh)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::config::{Config, DEFAULT_NAME, DEFAULT_TOML};

    fn from_text(text: &str) -> Result<ZenohConfig, ConfigError> {
        let doc = Document::parse(text, "test.toml")?;
        ZenohConfig::from_document(&doc, Config::from_document(&doc)?.control.rate_hz)
    }

    fn with(replace: &str, by: &str) -> Result<ZenohConfig, ConfigError> {
        assert!(
            DEFAULT_TOML.contains(replace),
            "test edits a line that exists: {replace}"
        );
        from_text(&DEFAULT_TOML.replacen(replace, by, 1))
    }

    #[test]
    fn the_shipped_section_is_the_default() {
        let doc = Document::parse(DEFAULT_TOML, DEFAULT_NAME).unwrap();
        let z = ZenohConfig::from_document(&doc, 1000.0).unwrap();
        assert_eq!(
            z.listen_endpoints(),
            ZenohConfig::default().listen_endpoints()
        );
        assert_eq!(ZenohConfig { listen: None, ..z }, ZenohConfig::default());
    }

    #[test]
    fn zenoh_section_is_checked_key_by_key() {
        let c = from_text(DEFAULT_TOML).unwrap();
        assert_eq!(c.listen_endpoints(), vec![ZENOH_DEFAULT_LISTEN]);
        assert!(!c.multicast_scouting && !c.enabled);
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
        let e = from_text(&client).unwrap_err();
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
        let e = with("max_stick_rate_hz = 200.0", "max_stick_rate_hz = 1e4").unwrap_err();
        assert_eq!(e.key, "zenoh.max_stick_rate_hz");
        let e = with("publish_hz = 50.0", "publish_hz = 50.0\nport = 1").unwrap_err();
        assert_eq!(e.key, "zenoh.port");
        assert!(e.line.is_some());
    }
}
