//! Key expressions and payload encodings of the bridge, shared by the bridge
//! and its clients so neither end can spell them differently.
//!
//! Every key is `flowbound/<run name>/<topic>`:
//!
//! | topic | direction | payload (JSON) |
//! | --- | --- | --- |
//! | `joint_state`, `velocity_demand`, `path_progress`, `velocity_command`, `flow_diagnostics`, `valve_command` | out | the message exactly as in `run.mcap` (`flowbound_record::json`; SI units plus derived `_lpm` fields; NaN/±∞ as strings) |
//! | `status` | out, 1 Hz | [`crate::status::Status`] |
//! | `supply_limit` | in | `{"limit_lpm": 90.0}` (optional `"source": "…"`) |
//! | `stop` | in | `{}` or `{"reason": "…"}` |
//! | `alive` | liveliness token | – (gone when the bridge is) |

/// The first chunk of every key.
pub const ROOT: &str = "flowbound";
/// Remote supply limit, in.
pub const SUPPLY_LIMIT: &str = "supply_limit";
/// Remote stop request, in.
pub const STOP: &str = "stop";
/// The run's status, out, once a second.
pub const STATUS: &str = "status";
/// The bridge's liveliness token.
pub const ALIVE: &str = "alive";

/// `flowbound/<run>/<topic>`.
pub fn key(run: &str, topic: &str) -> String {
    format!("{ROOT}/{run}/{topic}")
}

/// The run name of a key `flowbound/<run>/<topic>`.
pub fn run_of(key: &str) -> Option<&str> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let (run, _topic) = rest.split_once('/')?;
    Some(run)
}

/// The JSON-schema title each published topic's payload carries as its
/// Zenoh encoding schema (`application/json;<title>`): the recording's.
pub fn schema_title(topic: &str) -> &'static str {
    match topic {
        "joint_state" => "flowbound.JointState",
        "velocity_demand" => "flowbound.VelocityDemand",
        "path_progress" => "flowbound.PathProgress",
        "velocity_command" => "flowbound.VelocityCommand",
        "flow_diagnostics" => "flowbound.FlowDiagnostics",
        "valve_command" => "flowbound.ValveCommand",
        "status" => crate::status::STATUS_TITLE,
        _ => "",
    }
}

/// The payload of a remote supply limit.
pub fn supply_limit_payload(limit_lpm: f64, source: Option<&str>) -> String {
    let mut out = String::from("{\"limit_lpm\":");
    flowbound_record::json::write_f64(limit_lpm, &mut out);
    if let Some(s) = source {
        out.push_str(",\"source\":");
        flowbound_record::json::write_str(s, &mut out);
    }
    out.push('}');
    out
}

/// The payload of a remote stop request.
pub fn stop_payload(reason: Option<&str>) -> String {
    match reason {
        Some(r) => {
            let mut out = String::from("{\"reason\":");
            flowbound_record::json::write_str(r, &mut out);
            out.push('}');
            out
        }
        None => "{}".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip() {
        let k = key("x88-site", STATUS);
        assert_eq!(k, "flowbound/x88-site/status");
        assert_eq!(run_of(&k), Some("x88-site"));
        assert_eq!(run_of("other/x/status"), None);
        for t in crate::config::ZENOH_TOPICS {
            assert!(!schema_title(t).is_empty(), "{t}");
        }
    }
}
