//! The `flowbound` command's configuration file: every section it knows,
//! each parsed and validated by the crate that owns it.
//!
//! | section | owner |
//! | --- | --- |
//! | `[control]` … `[scaling]`, `[operator]` (the machine, the path, the algorithms, the operator's stick) | `flowbound_model::Config` |
//! | `[stack]` | `flowbound_runtime::config::StackConfig` |
//! | `[udp]`, `[can]` | `flowbound_bridges::config` |
//! | `[zenoh]` | `flowbound_zenoh::config::ZenohConfig` |
//! | `[record]` | `flowbound_record::config::RecordConfig` |
//!
//! `check-config`, `simulate`, `launch`, `plan` and `machine-sim` load the
//! whole file here, so a misspelt section is an error; the processes of a
//! launched stack then read only the sections they use from the run
//! folder's copy, which this check has passed.

use flowbound_bridges::{CanConfig, UdpConfig};
use flowbound_model::config::{Config, DEFAULT_NAME, DEFAULT_TOML};
use flowbound_model::document::{ConfigError, Document, Section};
use flowbound_record::config::RecordConfig;
use flowbound_runtime::config::StackConfig;
use flowbound_zenoh::config::ZenohConfig;
use std::path::Path;

/// Every section of the file, each from its own crate.
#[derive(Debug, Clone, PartialEq)]
pub struct FileConfig {
    /// The machine, the path and the algorithms' parameters.
    pub machine: Config,
    /// `[stack]`: deadlines, real time, deployment, extra stages.
    pub stack: StackConfig,
    /// `[udp]`: the hardware-in-the-loop bridge.
    pub udp: UdpConfig,
    /// `[can]`: CANopen encoders and CAN valves.
    pub can: CanConfig,
    /// `[zenoh]`: the bridge to Zenoh.
    pub zenoh: ZenohConfig,
    /// `[record]`: the recording's bound, and what happens at it.
    pub record: RecordConfig,
}

/// The top-level sections `flowbound` knows.
pub fn sections() -> Vec<&'static str> {
    let mut all = Config::SECTIONS.to_vec();
    all.extend([
        StackConfig::NAME,
        UdpConfig::NAME,
        CanConfig::NAME,
        ZenohConfig::SECTION,
        RecordConfig::NAME,
    ]);
    all
}

impl FileConfig {
    /// Every section of `doc`, parsed and validated; a section nobody owns
    /// is an error.
    pub fn from_document(doc: &Document) -> Result<FileConfig, ConfigError> {
        doc.deny_unknown_sections(&sections())?;
        let machine = Config::from_document(doc)?;
        let can: CanConfig = doc.take()?;
        can.check_joints(doc.file(), machine.joints.0.len())
            .map_err(|e| doc.locate(e))?;
        Ok(FileConfig {
            stack: doc.take()?,
            udp: doc.take()?,
            can,
            record: doc.take()?,
            zenoh: ZenohConfig::from_document(doc, machine.control.rate_hz)?,
            machine,
        })
    }

    /// The file at `path`, or the embedded default for `None`, with the
    /// document it was parsed from.
    pub fn load(path: Option<&Path>) -> Result<(FileConfig, Document), ConfigError> {
        let doc = match path {
            Some(p) => Document::read(p)?,
            None => Document::parse(DEFAULT_TOML, DEFAULT_NAME)?,
        };
        Ok((FileConfig::from_document(&doc)?, doc))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_default_loads_and_its_sections_are_the_defaults() {
        let (c, _) = FileConfig::load(None).unwrap();
        assert_eq!(c.stack, StackConfig::default());
        assert_eq!(c.udp, UdpConfig::default());
        assert_eq!(c.can, CanConfig::default());
        assert_eq!(c.record, RecordConfig::default());
        let doc = Document::parse(DEFAULT_TOML, DEFAULT_NAME).unwrap();
        let mut listed: Vec<&str> = doc.sections().iter().map(String::as_str).collect();
        let mut known = sections();
        // `[operator]` switches the machine from its path to a stick, and
        // `[pump_share]` makes it one consumer of a shared pump: the
        // default shows them as comments only.
        known.retain(|s| *s != "operator" && *s != "pump_share");
        listed.sort_unstable();
        known.sort_unstable();
        assert_eq!(listed, known, "x88.toml has every section");
    }

    #[test]
    fn a_misspelt_section_is_named_with_its_line() {
        let text = DEFAULT_TOML.replacen("[udp]", "[upd]", 1);
        let doc = Document::parse(&text, "t.toml").unwrap();
        let e = FileConfig::from_document(&doc).unwrap_err();
        assert_eq!(e.key, "upd");
        assert!(
            e.line.is_some() && e.problem.contains("unknown section"),
            "{e}"
        );
    }

    #[test]
    fn each_section_is_checked_by_its_owner() {
        for (from, to, key) in [
            (
                "command_timeout_periods = 2",
                "command_timeout_periods = 0",
                "stack.command_timeout_periods",
            ),
            (
                "timeout_periods = 3",
                "timeout_periods = 0",
                "udp.timeout_periods",
            ),
            (
                "valve_heartbeat_id = 0x710",
                "valve_heartbeat_id = 0x210",
                "can.valve_heartbeat_id",
            ),
            (
                "publish_hz = 50.0",
                "publish_hz = 5000.0",
                "zenoh.publish_hz",
            ),
            ("bind = \"127.0.0.1:7300\"", "bind = \"here\"", "udp.bind"),
            ("overrun = \"skip\"", "overrun = \"never\"", "stack.overrun"),
            (
                "interface = \"can0\"",
                "interface = \"can0\"\nbaud = 1",
                "can.baud",
            ),
        ] {
            assert!(DEFAULT_TOML.contains(from), "{from}");
            let text = DEFAULT_TOML.replacen(from, to, 1);
            let e =
                FileConfig::from_document(&Document::parse(&text, "t.toml").unwrap()).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert_eq!(e.file, "t.toml");
            assert!(e.line.is_some(), "{e}");
        }
    }
}
