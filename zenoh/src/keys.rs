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
//! | `operator_stick` | in, a stream | `{"seq": 17, "t_s": 12.34, "axes": [x, y, z, tool], "enable": true}` (deflections −1…1; `seq` strictly increasing; `t_s` the station's clock) |
//! | `alive` | liveliness token | – (gone when the bridge is) |

/// The first chunk of every key.
pub const ROOT: &str = "flowbound";
/// Remote supply limit, in.
pub const SUPPLY_LIMIT: &str = "supply_limit";
/// Remote stop request, in.
pub const STOP: &str = "stop";
/// A remote operator station's stick samples, in.
pub const OPERATOR_STICK: &str = "operator_stick";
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

/// The payload of a remote operator station's stick sample: sequence
/// number `seq`, the station's clock `t_s`, deflections `axes` (x, y, z,
/// tool), the enable.
pub fn stick_payload(seq: u64, t_s: f64, axes: &[f64; 4], enable: bool) -> String {
    let mut out = format!("{{\"seq\":{seq},\"t_s\":");
    flowbound_record::json::write_f64(t_s, &mut out);
    out.push_str(",\"axes\":[");
    for (i, a) in axes.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        flowbound_record::json::write_f64(*a, &mut out);
    }
    out.push_str("],\"enable\":");
    out.push_str(if enable { "true" } else { "false" });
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
        let p = stick_payload(3, 0.25, &[0.5, -1.0, 0.0, 0.125], true);
        let s = crate::guard::parse_stick(p.as_bytes()).unwrap();
        assert_eq!(
            (s.seq, s.t_s, s.axes, s.enable),
            (3, 0.25, [0.5, -1.0, 0.0, 0.125], true)
        );
        for t in crate::config::ZENOH_TOPICS {
            assert!(!schema_title(t).is_empty(), "{t}");
        }
    }
}
