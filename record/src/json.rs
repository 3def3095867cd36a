//! The JSON encoding of every topic, with its JSON schema.
//!
//! A recording is only worth keeping if it says exactly what the stack said:
//! `flowbound report` rebuilds `summary.json` from `run.mcap` and must get
//! the same bits as the run itself. So floats are written with Rust's
//! shortest round-trip formatting and read back with serde_json's exact
//! parser, and the non-finite values JSON cannot hold (a NaN the telemetry
//! carried, an infinite limit) are the strings `"NaN"`, `"Infinity"` and
//! `"-Infinity"` instead of the `null` serde_json would write.
//!
//! The field names are the message structs' own; the encoding is generated
//! from one field list per topic ([`JsonTopic`]), so the schema, the writer
//! and the reader cannot disagree. A few topics carry extra, derived fields
//! for viewers (flows in l/min); readers ignore them.

use std::fmt::Write as _;

use flowbound_messages::{
    FlowDiagnostics, Header, JointState, MAX_JOINTS, OperatorDemand, PathProgress, SensorFrame,
    SupplyLimit, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::units::{m3s_to_lpm, pa_to_bar};
use serde_json::Value;

/// A message that does not decode as its topic's JSON.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {problem}")]
pub struct JsonError {
    /// Dotted path of the field.
    pub field: String,
    /// What is wrong with it.
    pub problem: String,
}

fn bad(field: &str, problem: impl Into<String>) -> JsonError {
    JsonError {
        field: field.to_string(),
        problem: problem.into(),
    }
}

/// A value with an exact JSON form and a JSON schema.
pub trait JsonValue: Sized {
    /// Appends the value's JSON text.
    fn write(&self, out: &mut String);
    /// Reads the value back; `field` names it in errors.
    fn read(v: &Value, field: &str) -> Result<Self, JsonError>;
    /// The value's JSON schema.
    fn schema() -> String;
}

/// Appends `x` as exact JSON: a number, or a string for non-finite values.
pub fn write_f64(x: f64, out: &mut String) {
    if x.is_finite() {
        // The shortest text that parses back to the same bits (as `{:?}`
        // prints, several times faster).
        out.push_str(ryu::Buffer::new().format_finite(x));
    } else if x.is_nan() {
        out.push_str("\"NaN\"");
    } else if x > 0.0 {
        out.push_str("\"Infinity\"");
    } else {
        out.push_str("\"-Infinity\"");
    }
}

impl JsonValue for f64 {
    fn write(&self, out: &mut String) {
        write_f64(*self, out);
    }
    fn read(v: &Value, field: &str) -> Result<Self, JsonError> {
        match v {
            Value::Number(n) => n.as_f64().ok_or_else(|| bad(field, "not a number")),
            Value::String(s) => match s.as_str() {
                "NaN" => Ok(f64::NAN),
                "Infinity" => Ok(f64::INFINITY),
                "-Infinity" => Ok(f64::NEG_INFINITY),
                _ => Err(bad(field, format!("`{s}` is not a number"))),
            },
            _ => Err(bad(field, "expected a number")),
        }
    }
    fn schema() -> String {
        r#"{"type":"number","description":"non-finite values are the strings NaN, Infinity, -Infinity"}"#
            .into()
    }
}

macro_rules! json_uint {
    ($($t:ty),*) => {$(
        impl JsonValue for $t {
            fn write(&self, out: &mut String) {
                let _ = write!(out, "{self}");
            }
            fn read(v: &Value, field: &str) -> Result<Self, JsonError> {
                v.as_u64()
                    .and_then(|n| <$t>::try_from(n).ok())
                    .ok_or_else(|| bad(field, concat!("expected an integer that fits ", stringify!($t))))
            }
            fn schema() -> String {
                r#"{"type":"integer","minimum":0}"#.into()
            }
        }
    )*};
}
json_uint!(u64, u32, u16);

impl<T: JsonValue + Copy + Default, const N: usize> JsonValue for [T; N] {
    fn write(&self, out: &mut String) {
        out.push('[');
        for (i, x) in self.iter().enumerate() {
            if i > 0 {
                out.push(',');
            }
            x.write(out);
        }
        out.push(']');
    }
    fn read(v: &Value, field: &str) -> Result<Self, JsonError> {
        let items = v
            .as_array()
            .ok_or_else(|| bad(field, "expected an array"))?;
        if items.len() != N {
            return Err(bad(
                field,
                format!("expected {N} elements, found {}", items.len()),
            ));
        }
        let mut a = [T::default(); N];
        for (i, (slot, item)) in a.iter_mut().zip(items).enumerate() {
            *slot = T::read(item, &format!("{field}[{i}]"))?;
        }
        Ok(a)
    }
    fn schema() -> String {
        format!(
            r#"{{"type":"array","items":{},"minItems":{N},"maxItems":{N}}}"#,
            T::schema()
        )
    }
}

/// Writes `"name":value` pairs of an object (the caller adds the braces).
fn write_field<T: JsonValue>(first: &mut bool, name: &str, v: &T, out: &mut String) {
    if !*first {
        out.push(',');
    }
    *first = false;
    out.push('"');
    out.push_str(name);
    out.push_str("\":");
    v.write(out);
}

fn read_field<T: JsonValue>(obj: &Value, name: &str, parent: &str) -> Result<T, JsonError> {
    let path = if parent.is_empty() {
        name.to_string()
    } else {
        format!("{parent}.{name}")
    };
    let v = obj.get(name).ok_or_else(|| bad(&path, "missing"))?;
    T::read(v, &path)
}

/// Declares the JSON form of a struct from its field list.
macro_rules! json_struct {
    ($ty:ty, $title:literal, [$($field:ident),* $(,)?] $(, extra = $extra:expr $(, sample = $sample:expr)?)?) => {
        impl JsonValue for $ty {
            fn write(&self, out: &mut String) {
                out.push('{');
                let mut first = true;
                $(write_field(&mut first, stringify!($field), &self.$field, out);)*
                $({
                    let extra: fn(&$ty, &mut dyn FnMut(&str, f64)) = $extra;
                    extra(self, &mut |name, x| write_field(&mut first, name, &x, out));
                })?
                let _ = first;
                out.push('}');
            }
            fn read(v: &Value, field: &str) -> Result<Self, JsonError> {
                if !v.is_object() {
                    return Err(bad(if field.is_empty() { $title } else { field }, "expected an object"));
                }
                Ok(Self {
                    $($field: read_field(v, stringify!($field), field)?,)*
                })
            }
            fn schema() -> String {
                let mut props = String::new();
                let mut required = String::new();
                $(
                    if !props.is_empty() {
                        props.push(',');
                        required.push(',');
                    }
                    let _ = write!(props, "\"{}\":{}", stringify!($field), schema_of(&<$ty>::default().$field));
                    let _ = write!(required, "\"{}\"", stringify!($field));
                )*
                $({
                    // Every derived field a machine of the most joints has.
                    let mut widest = <$ty>::default();
                    widest.header.joint_count = MAX_JOINTS as u32;
                    // A type whose derived fields are written only when
                    // present says how to make all of them present.
                    $(let sample: fn(&mut $ty) = $sample; sample(&mut widest);)?
                    let extra: fn(&$ty, &mut dyn FnMut(&str, f64)) = $extra;
                    extra(&widest, &mut |name, _| {
                        let _ = write!(props, ",\"{name}\":{}", f64::schema());
                    });
                })?
                format!(
                    r#"{{"title":"{}","type":"object","properties":{{{props}}},"required":[{required}]}}"#,
                    $title
                )
            }
        }
    };
}

/// The derived per-joint fields of [`FlowDiagnostics`], l/min: the flow
/// joint `k` (from 1) requires at full speed, and the flow commanded.
pub(crate) const PER_JOINT_REQ_LPM: [&str; MAX_JOINTS] = [
    "flow_req_1_lpm",
    "flow_req_2_lpm",
    "flow_req_3_lpm",
    "flow_req_4_lpm",
    "flow_req_5_lpm",
    "flow_req_6_lpm",
    "flow_req_7_lpm",
    "flow_req_8_lpm",
];
pub(crate) const PER_JOINT_CMD_LPM: [&str; MAX_JOINTS] = [
    "flow_cmd_1_lpm",
    "flow_cmd_2_lpm",
    "flow_cmd_3_lpm",
    "flow_cmd_4_lpm",
    "flow_cmd_5_lpm",
    "flow_cmd_6_lpm",
    "flow_cmd_7_lpm",
    "flow_cmd_8_lpm",
];

/// The derived per-joint fields of [`JointState`], l/min: the flow valve
/// `k` (from 1) estimates it delivers, where it reports one.
pub(crate) const PER_JOINT_VALVE_FLOW_LPM: [&str; MAX_JOINTS] = [
    "valve_flow_1_lpm",
    "valve_flow_2_lpm",
    "valve_flow_3_lpm",
    "valve_flow_4_lpm",
    "valve_flow_5_lpm",
    "valve_flow_6_lpm",
    "valve_flow_7_lpm",
    "valve_flow_8_lpm",
];

/// A field's schema from a value of it, so the macro needs no field types.
fn schema_of<T: JsonValue>(_: &T) -> String {
    T::schema()
}

json_struct!(
    Header,
    "flowbound.Header",
    [
        seq,
        tick,
        published_ns,
        source_frame_ns,
        machine_hash,
        joint_count,
        reserved
    ]
);
json_struct!(
    JointState,
    "flowbound.JointState",
    [
        header,
        q,
        qd,
        pressure_a_pa,
        pressure_b_pa,
        tcp,
        pump_flow_m3s,
        valve_flow_m3s,
        valid,
        stalled,
        invalid_reason,
        valve_flow_valid,
        engine_speed_rad_s,
        engine_state,
        reserved
    ],
    extra = |m, put| {
        put("pump_flow_lpm", m3s_to_lpm(m.pump_flow_m3s));
        for (i, name) in PER_JOINT_VALVE_FLOW_LPM.iter().enumerate() {
            if m.valve_flow_valid & (1 << i) != 0 && i < m.header.joint_count as usize {
                put(name, m3s_to_lpm(m.valve_flow_m3s[i]));
            }
        }
    },
    sample = |m| m.valve_flow_valid = u32::MAX
);
json_struct!(
    VelocityDemand,
    "flowbound.VelocityDemand",
    [
        header,
        qd_req,
        tcp_ref,
        tcp,
        s,
        operator_velocity,
        operator_gate,
        operator_mode
    ]
);
json_struct!(
    OperatorDemand,
    "flowbound.OperatorDemand",
    [
        header,
        velocity,
        axes,
        enable,
        gate,
        frame,
        reserved,
        input_age_s
    ]
);
json_struct!(
    PathProgress,
    "flowbound.PathProgress",
    [header, s, s_dot, complete, reserved]
);
json_struct!(
    VelocityCommand,
    "flowbound.VelocityCommand",
    [header, qd_cmd, s_dot, s]
);
json_struct!(
    FlowDiagnostics,
    "flowbound.FlowDiagnostics",
    [
        header,
        flow_req_m3s,
        flow_req_total_m3s,
        flow_cmd_total_m3s,
        pump_limit_m3s,
        s_dot,
        safety_event,
        supply_bound,
        supply_m3s,
        pump_pressure_pa,
        pump_power_w,
        grant_seq
    ],
    extra = |m, put| {
        // One per joint of the machine (`header.joint_count`), numbered
        // from 1; the run's Foxglove layout labels them with the names.
        let joints = (m.header.joint_count as usize).min(MAX_JOINTS);
        for (i, f) in m.flow_req_m3s.iter().enumerate().take(joints) {
            put(PER_JOINT_REQ_LPM[i], m3s_to_lpm(*f));
        }
        for (i, f) in m.flow_req_m3s.iter().enumerate().take(joints) {
            put(PER_JOINT_CMD_LPM[i], m3s_to_lpm(*f * m.s_dot));
        }
        put("flow_req_total_lpm", m3s_to_lpm(m.flow_req_total_m3s));
        put("flow_cmd_total_lpm", m3s_to_lpm(m.flow_cmd_total_m3s));
        put("pump_limit_lpm", m3s_to_lpm(m.pump_limit_m3s));
        put("supply_lpm", m3s_to_lpm(m.supply_m3s));
        put("pump_pressure_bar", pa_to_bar(m.pump_pressure_pa));
        put("pump_power_kw", m.pump_power_w * 1e-3);
    }
);
json_struct!(
    SupplyLimit,
    "flowbound.SupplyLimit",
    [header, limit_m3s, grant_seq, share, reserved],
    extra = |m, put| put("limit_lpm", m3s_to_lpm(m.limit_m3s))
);
json_struct!(
    SensorFrame,
    "flowbound.SensorFrame",
    [
        header,
        encoder_counts,
        pressure_a_raw,
        pressure_b_raw,
        valid,
        pump_flow_valid,
        pump_flow_m3s,
        valve_flow_m3s,
        valve_flow_valid,
        engine_state,
        engine_speed_rad_s
    ]
);
json_struct!(
    ValveCommand,
    "flowbound.ValveCommand",
    [header, spool, valid, cause]
);

/// A whole message as JSON bytes.
pub fn encode<T: JsonValue>(m: &T, out: &mut String) {
    out.clear();
    m.write(out);
}

/// Decodes a message written by [`encode`].
pub fn decode<T: JsonValue>(bytes: &[u8]) -> Result<T, JsonError> {
    let v: Value =
        serde_json::from_slice(bytes).map_err(|e| bad("(message)", format!("not JSON: {e}")))?;
    T::read(&v, "")
}

/// Appends a time in ns as Foxglove's `{"sec":…,"nsec":…}`.
pub fn write_time(t_ns: u64, out: &mut String) {
    let _ = write!(
        out,
        "{{\"sec\":{},\"nsec\":{}}}",
        t_ns / 1_000_000_000,
        t_ns % 1_000_000_000
    );
}

/// Escapes `s` as a JSON string literal (for the scene and log messages).
pub fn write_str(s: &str, out: &mut String) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_float_round_trips_exactly_including_non_finite() {
        let mut d = FlowDiagnostics::default();
        d.header.tick = 1234;
        d.header.published_ns = 987_654_321_012_345;
        d.header.joint_count = 3;
        d.flow_req_m3s[..4].copy_from_slice(&[0.1 + 0.2, -1.0 / 3.0, 1e-300, f64::MIN_POSITIVE]);
        d.flow_req_total_m3s = f64::NAN;
        d.flow_cmd_total_m3s = f64::INFINITY;
        d.pump_limit_m3s = f64::NEG_INFINITY;
        d.s_dot = 0.999_999_999_999_999_9;
        d.safety_event = 1;
        let mut s = String::new();
        encode(&d, &mut s);
        let back: FlowDiagnostics = decode(s.as_bytes()).unwrap();
        assert_eq!(
            back.flow_req_m3s.map(f64::to_bits),
            d.flow_req_m3s.map(f64::to_bits)
        );
        assert!(back.flow_req_total_m3s.is_nan());
        assert_eq!(back.flow_cmd_total_m3s, f64::INFINITY);
        assert_eq!(back.pump_limit_m3s, f64::NEG_INFINITY);
        assert_eq!(back.s_dot.to_bits(), d.s_dot.to_bits());
        assert_eq!(back.header, d.header);
        assert!(s.contains("\"pump_limit_lpm\":\"-Infinity\""), "{s}");
        // The derived per-joint fields follow the machine's joint count.
        assert!(s.contains("\"flow_req_3_lpm\"") && !s.contains("\"flow_req_4_lpm\""));
        let _: Value = serde_json::from_str(&s).expect("valid JSON");
    }

    #[test]
    fn schemas_are_json_and_list_every_field() {
        for (schema, fields) in [
            (
                JointState::schema(),
                &["header", "q", "tcp", "pump_flow_lpm"][..],
            ),
            (
                FlowDiagnostics::schema(),
                &["flow_cmd_total_lpm", "safety_event", "flow_req_8_lpm"][..],
            ),
            (ValveCommand::schema(), &["spool", "valid"][..]),
        ] {
            let v: Value = serde_json::from_str(&schema).expect("schema is JSON");
            for f in fields {
                assert!(v["properties"].get(f).is_some(), "{f} in {schema}");
            }
        }
    }

    #[test]
    fn errors_name_the_field() {
        let mut s = String::new();
        encode(&ValveCommand::default(), &mut s);
        let broken = s.replace("\"spool\":[0.0,0.0,", "\"spool\":[0.0,true,");
        let e = decode::<ValveCommand>(broken.as_bytes()).unwrap_err();
        assert_eq!(e.field, "spool[1]");
        let e = decode::<ValveCommand>(br#"{"header":{}}"#).unwrap_err();
        assert_eq!(e.field, "header.seq");
        assert!(decode::<ValveCommand>(b"{not json").is_err());
    }
}
