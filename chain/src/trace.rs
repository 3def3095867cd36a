//! The per-cycle trace: one row per control cycle, built from the messages of
//! that cycle, written as CSV (design.md §5).
//!
//! The offline simulation and the multi-process stack both build rows with
//! [`TraceRow::from_messages`] and write them with [`write_header`] and
//! [`TraceRow::write_csv`], so their files can be compared value for value.
//! The per-joint columns (`q_1` …) follow the machine: one per joint it has
//! (the messages' `joint_count`), not one per slot of the messages.
//!
//! A row never lies: where the joint state was invalid, the row keeps the
//! last valid values sensing published (not zeros) and says so
//! (`state_valid` 0 and `state_reason`); summaries and reports take their
//! maxima over the valid rows and count the others apart. A joint standing
//! still while commanded for a measured reason (a stall) is in `stalled`.
//! The supply's columns come last: the bound the scaling enforced and which
//! one it was, the load-sensing pressure, the power the commanded flow
//! takes, and the engine (docs/supply.md).

use std::io::{self, Write};

use flowbound_messages::{
    FlowDiagnostics, InvalidReason, JointState, MAX_JOINTS, ValveCommand, VelocityCommand,
    VelocityDemand,
};
use flowbound_model::supply::BoundKind;
use flowbound_model::units::{m3s_to_lpm, pa_to_bar};

/// rpm per rad/s.
const RPM_PER_RAD_S: f64 = 60.0 / std::f64::consts::TAU;

/// One control cycle. Angles rad, joint velocities rad/s, positions m, flows l/min.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TraceRow {
    /// The machine's joints: how many of each per-joint array are its (and
    /// written; the rest are 0).
    pub joints: usize,
    /// Control tick.
    pub tick: u64,
    /// Time of the sensor frame, s.
    pub t_s: f64,
    /// Path parameter the cycle's demand was computed at, s.
    pub s: f64,
    /// Scaling factor applied.
    pub s_dot: f64,
    /// Measured joint angles.
    pub q: [f64; MAX_JOINTS],
    /// Required joint velocities at `s_dot = 1`.
    pub qd_req: [f64; MAX_JOINTS],
    /// Commanded (limited) joint velocities.
    pub qd_cmd: [f64; MAX_JOINTS],
    /// Signed pump-side flow per actuator at `s_dot = 1`, l/min (+ A side).
    pub flow_req_lpm: [f64; MAX_JOINTS],
    /// Total required flow, l/min.
    pub flow_req_total_lpm: f64,
    /// Total flow after scaling, l/min.
    pub flow_cmd_total_lpm: f64,
    /// Pump limit enforced, l/min.
    pub pump_limit_lpm: f64,
    /// Flow the plant delivered in the period that produced this frame, l/min.
    pub pump_flow_lpm: f64,
    /// Measured tool tip.
    pub tcp: [f64; 3],
    /// Path position.
    pub reference: [f64; 3],
    /// Tracking error |tcp − ref|, mm.
    pub err_mm: f64,
    /// Spool commands sent for the next tick.
    pub spool: [f64; MAX_JOINTS],
    /// The measured-state bound forced a deceleration beyond
    /// `max_path_accel` (look-ahead scaling; always false pointwise).
    pub safety_event: bool,
    /// The joint state was valid: the row's measured values are this
    /// cycle's. When not, they are the last valid ones.
    pub state_valid: bool,
    /// Why the state was invalid ([`InvalidReason`] code; 0 when valid).
    pub state_reason: u32,
    /// Joints stalled ([`JointState::stalled`]: bit k at relief, bit 8+k
    /// starved by the pump).
    pub stalled: u32,
    /// Each section's flow as its valve estimates it (ISOBUS estimated
    /// flow), l/min, signed (+ A side): beside the commanded
    /// `flow_req × s_dot`. `None` where the valve reports none (the
    /// simulator, UDP, CANopen valves): written as an empty field.
    pub valve_flow_lpm: [Option<f64>; MAX_JOINTS],
    /// Operator mode: the tool-tip velocity the operator demanded, base
    /// frame, m/s, after dead band, expo and the rate limit (`s_dot` keeps
    /// its meaning: the achieved over this). `None` in path mode: written
    /// as empty fields.
    pub op_velocity: Option<[f64; 3]>,
    /// Operator mode: the operator drives (the enable held, the input
    /// fresh); `false` in path mode.
    pub op_enable: bool,
    /// The supply bound the scaling enforced, l/min.
    pub supply_lpm: f64,
    /// Which bound that was ([`BoundKind`] code).
    pub supply_bound: u32,
    /// The load-sensing pump pressure the bound was taken at, bar.
    pub pump_pressure_bar: f64,
    /// The shaft power the commanded flow takes at that pressure, kW.
    pub pump_power_kw: f64,
    /// The engine's state (`EngineState` code: 0 none, 1 running, 2
    /// stalled): none writes empty fields.
    pub engine_state: u32,
    /// The engine's speed, rpm.
    pub engine_rpm: f64,
}

impl TraceRow {
    /// The row of a recorded cycle: [`TraceRow::from_messages`] of its
    /// messages.
    pub fn from_cycle(dt_s: f64, c: &flowbound_record::channels::Cycle) -> Self {
        Self::from_messages(
            dt_s,
            &c.state,
            &c.demand,
            &c.command,
            &c.diagnostics,
            &c.valve,
        )
    }

    /// The row of one cycle, from the messages that cycle produced.
    pub fn from_messages(
        dt_s: f64,
        state: &JointState,
        demand: &VelocityDemand,
        command: &VelocityCommand,
        diagnostics: &FlowDiagnostics,
        valve: &ValveCommand,
    ) -> Self {
        let tick = state.header.tick;
        let err: f64 = (0..3)
            .map(|i| (state.tcp[i] - demand.tcp_ref[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        TraceRow {
            joints: (state.header.joint_count as usize).min(MAX_JOINTS),
            tick,
            t_s: tick as f64 * dt_s,
            s: demand.s,
            s_dot: command.s_dot,
            q: state.q,
            qd_req: demand.qd_req,
            qd_cmd: command.qd_cmd,
            flow_req_lpm: diagnostics.flow_req_m3s.map(m3s_to_lpm),
            flow_req_total_lpm: m3s_to_lpm(diagnostics.flow_req_total_m3s),
            flow_cmd_total_lpm: m3s_to_lpm(diagnostics.flow_cmd_total_m3s),
            pump_limit_lpm: m3s_to_lpm(diagnostics.pump_limit_m3s),
            pump_flow_lpm: m3s_to_lpm(state.pump_flow_m3s),
            tcp: state.tcp,
            reference: demand.tcp_ref,
            err_mm: err * 1000.0,
            spool: valve.spool,
            safety_event: diagnostics.safety_event != 0,
            state_valid: state.valid != 0,
            state_reason: state.invalid_reason,
            stalled: state.stalled,
            valve_flow_lpm: std::array::from_fn(|i| {
                (state.valve_flow_valid & (1 << i) != 0)
                    .then(|| m3s_to_lpm(state.valve_flow_m3s[i]))
            }),
            op_velocity: (demand.operator_mode != 0).then_some(demand.operator_velocity),
            op_enable: demand.operator_mode != 0 && demand.operator_gate == 0,
            supply_lpm: m3s_to_lpm(diagnostics.supply_m3s),
            supply_bound: diagnostics.supply_bound,
            pump_pressure_bar: pa_to_bar(diagnostics.pump_pressure_pa),
            pump_power_kw: diagnostics.pump_power_w * 1e-3,
            engine_state: state.engine_state,
            engine_rpm: state.engine_speed_rad_s * RPM_PER_RAD_S,
        }
    }

    /// The reason the state was invalid, by name (`""` when valid; the
    /// code where it is not one this flowbound knows).
    pub fn state_reason_name(&self) -> String {
        if self.state_valid {
            return String::new();
        }
        match InvalidReason::from_code(self.state_reason) {
            Some(r) => r.name().to_string(),
            None => format!("code_{}", self.state_reason),
        }
    }

    /// Writes the row as one CSV line. Floats are the fewest digits that
    /// parse back to the same bits (zmij, faster than `{:?}`), so a trace
    /// read back is exact. See [`CsvLine`]: at 10 kHz the recorder
    /// writes ten thousand rows a second.
    pub fn write_csv<W: Write>(&self, w: &mut W) -> io::Result<()> {
        self.write_csv_with(&mut CsvLine::new(), w)
    }

    /// [`TraceRow::write_csv`] through `line`, kept from row to row: a
    /// value equal to the last row's is not formatted again.
    pub fn write_csv_with<W: Write>(&self, line: &mut CsvLine, w: &mut W) -> io::Result<()> {
        line.start(self.tick);
        for x in [self.t_s, self.s, self.s_dot] {
            line.f64(x);
        }
        let n = self.joints.min(MAX_JOINTS);
        for group in [&self.q, &self.qd_req, &self.qd_cmd, &self.flow_req_lpm] {
            for v in &group[..n] {
                line.f64(*v);
            }
        }
        for x in [
            self.flow_req_total_lpm,
            self.flow_cmd_total_lpm,
            self.pump_limit_lpm,
            self.pump_flow_lpm,
        ] {
            line.f64(x);
        }
        for v in self.tcp.iter().chain(&self.reference) {
            line.f64(*v);
        }
        line.f64(self.err_mm);
        for v in &self.spool[..n] {
            line.f64(*v);
        }
        line.u64(self.safety_event as u64);
        line.u64(self.state_valid as u64);
        line.comma();
        if !self.state_valid {
            match InvalidReason::from_code(self.state_reason) {
                Some(r) => line.text(r.name()),
                None => line.code(self.state_reason),
            }
        }
        line.u64(self.stalled as u64);
        for v in &self.valve_flow_lpm[..n] {
            match v {
                Some(x) => line.f64(*x),
                None => line.empty_f64(),
            }
        }
        match self.op_velocity {
            Some(v) => {
                for x in v {
                    line.f64(x);
                }
                line.u64(self.op_enable as u64);
            }
            None => {
                for _ in 0..3 {
                    line.empty_f64();
                }
                line.comma();
            }
        }
        line.f64(self.supply_lpm);
        line.comma();
        match BoundKind::from_code(self.supply_bound) {
            Some(k) => line.text(k.name()),
            None => line.code(self.supply_bound),
        }
        line.f64(self.pump_pressure_bar);
        line.f64(self.pump_power_kw);
        match engine_state_name(self.engine_state) {
            Some("") => {
                line.empty_f64();
                line.comma();
            }
            Some(name) => {
                line.f64(self.engine_rpm);
                line.comma();
                line.text(name);
            }
            None => {
                line.f64(self.engine_rpm);
                line.comma();
                line.code(self.engine_state);
            }
        }
        line.end(w)
    }
}

/// Bytes a [`CsvLine`] holds: a row of the widest machine (`MAX_JOINTS`
/// joints: 77 fields of at most 25 bytes each) with room to spare.
const CSV_LINE_BYTES: usize = 4096;

/// Float fields a [`CsvLine`] remembers the text of: more than a trace
/// row of the widest machine has (69).
const CSV_CACHED_FLOATS: usize = 96;

/// Room for the longest text zmij writes for an `f64` (24 bytes, sign
/// included: `-1.2345678901234567e-308`), a fixed-size copy.
const F64_SLOT_BYTES: usize = 32;

/// One CSV line at a time, built in a buffer and written at once: floats
/// through zmij (the shortest text that reads back to the same bits),
/// integers through itoa, no `core::fmt` and no allocation. The trace and
/// the valve and supply files use it.
///
/// Kept from line to line, it remembers the text of each float field, by
/// position, and writes a value equal to the last line's (bit for bit)
/// without formatting it again: in a 10 kHz trace more than half the
/// fields repeat (the encoders' steps, the supply, the unused columns).
pub struct CsvLine {
    bytes: [u8; CSV_LINE_BYTES],
    len: usize,
    /// Something did not fit: the line is not written (see [`CsvLine::end`]).
    overflow: bool,
    /// The float field the line is at.
    field: usize,
    floats: zmij::Buffer,
    ints: itoa::Buffer,
    last_bits: [u64; CSV_CACHED_FLOATS],
    last_text: [[u8; F64_SLOT_BYTES]; CSV_CACHED_FLOATS],
    /// The length of each field's last text; 0: none yet.
    last_len: [u8; CSV_CACHED_FLOATS],
}

impl Default for CsvLine {
    fn default() -> Self {
        Self::new()
    }
}

impl CsvLine {
    /// A line with nothing remembered.
    pub fn new() -> Self {
        CsvLine {
            bytes: [0; CSV_LINE_BYTES],
            len: 0,
            overflow: false,
            field: 0,
            floats: zmij::Buffer::new(),
            ints: itoa::Buffer::new(),
            last_bits: [0; CSV_CACHED_FLOATS],
            last_text: [[0; F64_SLOT_BYTES]; CSV_CACHED_FLOATS],
            last_len: [0; CSV_CACHED_FLOATS],
        }
    }

    /// Appends `b`. None of this crate's lines comes near the buffer's
    /// end (see [`CSV_LINE_BYTES`]); one that would is not written.
    fn push(&mut self, b: &[u8]) {
        let n = b.len().min(CSV_LINE_BYTES - self.len);
        self.bytes[self.len..self.len + n].copy_from_slice(&b[..n]);
        self.len += n;
        self.overflow |= n < b.len();
    }

    /// Starts a line whose first field is the integer `x`.
    pub(crate) fn start(&mut self, x: u64) {
        self.len = 0;
        self.overflow = false;
        self.field = 0;
        self.int(x);
    }

    fn int(&mut self, x: u64) {
        let mut ints = std::mem::take(&mut self.ints);
        self.push(ints.format(x).as_bytes());
        self.ints = ints;
    }

    /// Bytes in the line (after [`CsvLine::end`]: as written, the newline
    /// included).
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// A comma: the next field starts (or an empty one ends).
    pub(crate) fn comma(&mut self) {
        self.push(b",");
    }

    /// Text appended as it is (a name, or the commas of empty fields).
    pub(crate) fn text(&mut self, s: &str) {
        self.push(s.as_bytes());
    }

    /// A field holding `x`: the shortest text that reads back to the same
    /// bits (`NaN`, `inf`, `-inf` as Rust prints them).
    pub(crate) fn f64(&mut self, x: f64) {
        self.comma();
        let (k, bits) = (self.field, x.to_bits());
        self.field += 1;
        if k >= CSV_CACHED_FLOATS {
            let mut floats = std::mem::take(&mut self.floats);
            self.push(floats.format(x).as_bytes());
            self.floats = floats;
            return;
        }
        if self.last_len[k] == 0 || self.last_bits[k] != bits {
            let text = self.floats.format(x).as_bytes();
            let n = text.len().min(F64_SLOT_BYTES);
            self.last_text[k][..n].copy_from_slice(&text[..n]);
            self.last_len[k] = n as u8;
            self.last_bits[k] = bits;
        }
        let n = self.last_len[k] as usize;
        match self.bytes.get_mut(self.len..self.len + F64_SLOT_BYTES) {
            // The whole slot, a fixed-size copy (no call): only its first
            // `n` bytes count, the next field writes over the rest.
            Some(dst) => {
                dst.copy_from_slice(&self.last_text[k]);
                self.len += n;
            }
            None => {
                let text = self.last_text[k];
                self.push(&text[..n]);
            }
        }
    }

    /// A field holding the integer `x`.
    pub(crate) fn u64(&mut self, x: u64) {
        self.comma();
        self.int(x);
    }

    /// `code_N`: a code this flowbound has no name for.
    fn code(&mut self, x: u32) {
        self.text("code_");
        self.int(x as u64);
    }

    /// A float field left empty (a value the row does not have): it keeps
    /// its position, so the fields after it keep their remembered texts.
    pub(crate) fn empty_f64(&mut self) {
        self.comma();
        self.field += 1;
    }

    /// Ends the line and writes it to `w` in one call; a line cut short
    /// (longer than [`CSV_LINE_BYTES`]) is an error, never half a row.
    pub(crate) fn end<W: Write>(&mut self, w: &mut W) -> io::Result<()> {
        self.push(b"\n");
        if self.overflow {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("a CSV line longer than {CSV_LINE_BYTES} bytes"),
            ));
        }
        w.write_all(&self.bytes[..self.len])
    }
}

/// The trace's name of an engine state code (`""` for none reported).
fn engine_state_name(code: u32) -> Option<&'static str> {
    ["", "running", "stalled"].get(code as usize).copied()
}

/// The CSV header line matching [`TraceRow::write_csv`] for a machine of
/// `joints` joints.
pub fn header(joints: usize) -> String {
    let mut cols: Vec<String> = vec!["tick".into(), "t_s".into(), "s".into(), "s_dot".into()];
    for prefix in ["q", "qd_req", "qd_cmd", "flow_req"] {
        cols.extend((1..=joints).map(|i| format!("{prefix}_{i}")));
    }
    cols.extend(
        [
            "flow_req_total_lpm",
            "flow_cmd_total_lpm",
            "pump_limit_lpm",
            "pump_flow_lpm",
            "tcp_x",
            "tcp_y",
            "tcp_z",
            "ref_x",
            "ref_y",
            "ref_z",
            "err_mm",
        ]
        .map(String::from),
    );
    cols.extend((1..=joints).map(|i| format!("spool_{i}")));
    cols.extend(["safety_event", "state_valid", "state_reason", "stalled"].map(String::from));
    cols.extend((1..=joints).map(|i| format!("valve_flow_{i}")));
    cols.extend(["op_vx", "op_vy", "op_vz", "op_enable"].map(String::from));
    cols.extend(
        [
            "supply_lpm",
            "supply_bound",
            "pump_pressure_bar",
            "pump_power_kw",
            "engine_rpm",
            "engine_state",
        ]
        .map(String::from),
    );
    cols.join(",")
}

/// Writes the header line for a machine of `joints` joints.
pub fn write_header<W: Write>(w: &mut W, joints: usize) -> io::Result<()> {
    writeln!(w, "{}", header(joints))
}

/// Reads a trace written by [`TraceRow::write_csv`] back (for tests and tools).
pub fn parse_csv(text: &str) -> Result<Vec<TraceRow>, String> {
    let mut lines = text.lines();
    let head = lines.next().ok_or("empty trace")?;
    let j = head.split(',').filter(|c| c.starts_with("q_")).count();
    if j == 0 || j > MAX_JOINTS || head != header(j) {
        return Err("unexpected trace header".into());
    }
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| -> Result<f64, String> {
            f.get(i)
                .ok_or(format!("row {n}: missing column {i}"))?
                .parse::<f64>()
                .map_err(|e| format!("row {n}: column {i}: {e}"))
        };
        let arr = |start: usize| -> Result<[f64; MAX_JOINTS], String> {
            let mut a = [0.0; MAX_JOINTS];
            for (k, v) in a.iter_mut().enumerate().take(j) {
                *v = num(start + k)?;
            }
            Ok(a)
        };
        let b = 4 + 4 * j;
        rows.push(TraceRow {
            joints: j,
            tick: f[0].parse().map_err(|e| format!("row {n}: tick: {e}"))?,
            t_s: num(1)?,
            s: num(2)?,
            s_dot: num(3)?,
            q: arr(4)?,
            qd_req: arr(4 + j)?,
            qd_cmd: arr(4 + 2 * j)?,
            flow_req_lpm: arr(4 + 3 * j)?,
            flow_req_total_lpm: num(b)?,
            flow_cmd_total_lpm: num(b + 1)?,
            pump_limit_lpm: num(b + 2)?,
            pump_flow_lpm: num(b + 3)?,
            tcp: [num(b + 4)?, num(b + 5)?, num(b + 6)?],
            reference: [num(b + 7)?, num(b + 8)?, num(b + 9)?],
            err_mm: num(b + 10)?,
            spool: arr(b + 11)?,
            safety_event: num(b + 11 + j)? != 0.0,
            state_valid: num(b + 12 + j)? != 0.0,
            state_reason: match f.get(b + 13 + j).copied().unwrap_or("") {
                "" => 0,
                name => InvalidReason::ALL
                    .iter()
                    .find(|r| r.name() == name)
                    .map(|r| *r as u32)
                    .or_else(|| name.strip_prefix("code_").and_then(|c| c.parse().ok()))
                    .ok_or(format!("row {n}: state_reason {name:?}"))?,
            },
            stalled: f
                .get(b + 14 + j)
                .ok_or(format!("row {n}: missing stalled"))?
                .parse()
                .map_err(|e| format!("row {n}: stalled: {e}"))?,
            valve_flow_lpm: {
                let mut a = [None; MAX_JOINTS];
                for (k, v) in a.iter_mut().enumerate().take(j) {
                    *v = match f.get(b + 15 + j + k).copied() {
                        Some("") => None,
                        Some(_) => Some(num(b + 15 + j + k)?),
                        None => return Err(format!("row {n}: missing valve_flow_{}", k + 1)),
                    };
                }
                a
            },
            op_velocity: {
                let at = b + 15 + 2 * j;
                match f.get(at).copied() {
                    Some("") | None => None,
                    Some(_) => Some([num(at)?, num(at + 1)?, num(at + 2)?]),
                }
            },
            op_enable: f.get(b + 18 + 2 * j).is_some_and(|v| *v == "1"),
            supply_lpm: num(b + 19 + 2 * j)?,
            supply_bound: code_of(f.get(b + 20 + 2 * j).copied(), &|c| {
                BoundKind::from_code(c).map(BoundKind::name)
            })
            .ok_or(format!("row {n}: supply_bound"))?,
            pump_pressure_bar: num(b + 21 + 2 * j)?,
            pump_power_kw: num(b + 22 + 2 * j)?,
            engine_rpm: match f.get(b + 23 + 2 * j).copied() {
                Some("") | None => 0.0,
                Some(_) => num(b + 23 + 2 * j)?,
            },
            engine_state: code_of(f.get(b + 24 + 2 * j).copied(), &engine_state_name)
                .ok_or(format!("row {n}: engine_state"))?,
        });
    }
    Ok(rows)
}

/// The code whose name (by `name_of`) is `field`, or `code_<n>`'s `n`.
fn code_of(field: Option<&str>, name_of: &dyn Fn(u32) -> Option<&'static str>) -> Option<u32> {
    let field = field?;
    (0..8)
        .find(|&c| name_of(c) == Some(field))
        .or_else(|| field.strip_prefix("code_").and_then(|c| c.parse().ok()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_round_trip_is_exact() {
        let row = TraceRow {
            joints: 4,
            tick: 7,
            t_s: 0.007,
            s: 0.1 + 0.2,
            s_dot: 1.0 / 3.0,
            q: [0.1, -0.2, 1e-17, std::f64::consts::PI, 0.0, 0.0, 0.0, 0.0],
            flow_req_lpm: [-12.5, 130.0, 0.0, -0.0, 0.0, 0.0, 0.0, 0.0],
            err_mm: 72.999999,
            flow_req_total_lpm: f64::NAN,
            pump_limit_lpm: f64::INFINITY,
            pump_flow_lpm: f64::NEG_INFINITY,
            reference: [1e-7, 1e16, 123456789012345680.0],
            state_valid: true,
            stalled: 0x0102,
            valve_flow_lpm: [Some(-3.25), None, Some(0.0), None, None, None, None, None],
            ..Default::default()
        };
        let mut buf = Vec::new();
        write_header(&mut buf, 4).unwrap();
        row.write_csv(&mut buf).unwrap();
        let back = parse_csv(std::str::from_utf8(&buf).unwrap()).unwrap();
        assert!(back[0].flow_req_total_lpm.is_nan());
        let (mut back, mut row) = (back[0], row);
        back.flow_req_total_lpm = 0.0;
        row.flow_req_total_lpm = 0.0;
        assert_eq!(back, row);
        assert!(
            header(4)
                .contains("flow_req_total_lpm,flow_cmd_total_lpm,pump_limit_lpm,pump_flow_lpm")
        );
        assert!(header(4).contains(",q_4,qd_req_1,") && !header(4).contains("q_5"));
        // Eight joints: eight of each, read back as eight.
        let wide = TraceRow {
            joints: 8,
            q: std::array::from_fn(|k| k as f64 * 0.25),
            spool: std::array::from_fn(|k| -(k as f64) / 8.0),
            ..row
        };
        let mut buf = Vec::new();
        write_header(&mut buf, 8).unwrap();
        wide.write_csv(&mut buf).unwrap();
        let back = parse_csv(std::str::from_utf8(&buf).unwrap()).unwrap();
        assert_eq!(
            (back[0].joints, back[0].q, back[0].spool),
            (8, wide.q, wide.spool)
        );
        // An invalid state's row names its reason and reads back.
        let invalid = TraceRow {
            state_valid: false,
            state_reason: InvalidReason::Stuck as u32,
            ..row
        };
        let mut buf = Vec::new();
        write_header(&mut buf, 4).unwrap();
        invalid.write_csv(&mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(
            text.ends_with(",0,0,stuck,258,-3.25,,0.0,,,,,,0.0,flow,0.0,0.0,,\n"),
            "{text}"
        );
        // Operator mode's columns read back.
        let op = TraceRow {
            op_velocity: Some([0.25, -0.5, 0.0]),
            op_enable: true,
            ..row
        };
        let mut buf = Vec::new();
        write_header(&mut buf, 4).unwrap();
        op.write_csv(&mut buf).unwrap();
        let op_text = String::from_utf8(buf).unwrap();
        assert!(op_text.contains(",0.25,-0.5,0.0,1,"), "{op_text}");
        // The supply's columns and the engine read back.
        let supplied = TraceRow {
            supply_lpm: 90.5,
            supply_bound: BoundKind::Power as u32,
            pump_pressure_bar: 170.25,
            pump_power_kw: 30.0,
            engine_state: 2,
            engine_rpm: 0.0,
            ..row
        };
        let mut buf = Vec::new();
        write_header(&mut buf, 4).unwrap();
        supplied.write_csv(&mut buf).unwrap();
        let supplied_text = String::from_utf8(buf).unwrap();
        assert!(
            supplied_text.ends_with(",90.5,power,170.25,30.0,0.0,stalled\n"),
            "{supplied_text}"
        );
        let back = parse_csv(&supplied_text).unwrap()[0];
        assert_eq!(
            (back.supply_lpm, back.supply_bound, back.engine_state),
            (90.5, 1, 2)
        );
        assert_eq!((back.pump_pressure_bar, back.pump_power_kw), (170.25, 30.0));
        let op_back = parse_csv(&op_text).unwrap();
        assert_eq!(
            (op_back[0].op_velocity, op_back[0].op_enable),
            (op.op_velocity, true)
        );
        let back = parse_csv(&text).unwrap();
        assert_eq!(back[0].state_reason_name(), "stuck");
        assert_eq!((back[0].state_valid, back[0].stalled), (false, 258));
        // A header that is not a trace's.
        assert!(parse_csv("tick,t_s\n").is_err());
    }

    /// A line kept from row to row writes every row exactly as a fresh one
    /// does: a repeated value is reused only when its bits are equal (0.0
    /// and -0.0 differ, NaN is written as NaN), a changed one is formatted
    /// again, and the field positions of rows of other shapes (an invalid
    /// state, operator mode, an engine) do not mix up their texts.
    #[test]
    fn a_kept_line_writes_what_a_fresh_one_does() {
        let base = TraceRow {
            joints: 4,
            tick: 1,
            q: [0.5, -0.0, 1e16, f64::NAN, 0.0, 0.0, 0.0, 0.0],
            spool: [0.25, 0.0, -0.25, 1e-7, 0.0, 0.0, 0.0, 0.0],
            state_valid: true,
            ..Default::default()
        };
        let rows = [
            base,
            base,
            TraceRow {
                tick: 2,
                q: [0.5, 0.0, 1e16, f64::INFINITY, 0.0, 0.0, 0.0, 0.0],
                ..base
            },
            TraceRow {
                tick: 3,
                state_valid: false,
                state_reason: 99,
                valve_flow_lpm: [Some(-0.0), None, Some(1.5), None, None, None, None, None],
                ..base
            },
            TraceRow {
                tick: 4,
                op_velocity: Some([0.5, -0.0, 1e16]),
                op_enable: true,
                engine_state: 1,
                engine_rpm: 1800.0,
                ..base
            },
            TraceRow { tick: 5, ..base },
        ];
        let (mut kept, mut line) = (Vec::new(), CsvLine::new());
        let mut fresh = Vec::new();
        for r in &rows {
            r.write_csv_with(&mut line, &mut kept).unwrap();
            r.write_csv(&mut fresh).unwrap();
        }
        assert_eq!(
            String::from_utf8(kept).unwrap(),
            String::from_utf8(fresh.clone()).unwrap()
        );
        let text = String::from_utf8(fresh).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert!(
            lines[1].starts_with("1,0.0,0.0,0.0,0.5,-0.0,1e+16,NaN,"),
            "{}",
            lines[1]
        );
        assert!(
            lines[2].starts_with("2,0.0,0.0,0.0,0.5,0.0,1e+16,inf,"),
            "{}",
            lines[2]
        );
        assert!(
            lines[3].contains(",0,0,code_99,0,-0.0,,1.5,,"),
            "{}",
            lines[3]
        );
        let mut csv = header(4);
        csv.push('\n');
        csv.push_str(&text);
        let back = parse_csv(&csv).unwrap();
        assert_eq!(back.len(), rows.len());
        for (b, r) in back.iter().zip(&rows) {
            assert_eq!(
                b.q.map(f64::to_bits)[..3],
                r.q.map(f64::to_bits)[..3],
                "row {}",
                r.tick
            );
            assert_eq!(b.spool, r.spool);
            assert_eq!((b.op_velocity, b.engine_rpm), (r.op_velocity, r.engine_rpm));
        }
    }

    /// A line longer than the buffer is an error, not half a row.
    #[test]
    fn a_line_that_does_not_fit_is_refused_whole() {
        let mut line = CsvLine::new();
        line.start(1);
        for k in 0..200 {
            line.f64(-1.2345678901234567e-300 * (k + 1) as f64);
        }
        let mut out = Vec::new();
        assert!(line.end(&mut out).is_err());
        assert!(out.is_empty());
        // The next line starts afresh.
        line.start(2);
        line.f64(0.5);
        line.end(&mut out).unwrap();
        assert_eq!(out, b"2,0.5\n");
    }
}
