//! The protobuf encoding of every topic, with its schema as a protobuf
//! `FileDescriptorSet` (what Foxglove and the official `mcap` readers decode
//! a `protobuf` channel with).
//!
//! A recording at 1 kHz, let alone 10 kHz, cannot afford JSON text: one
//! float costs ryu's formatting and ~18 bytes before compression. Here a
//! float is its 8 bytes (`double`, so every bit reads back, NaN payloads
//! included), an integer a varint, and a zero field is left out as proto3
//! does. A per-joint array (length [`MAX_JOINTS`]) is written for the
//! machine's joints (`header.joint_count`) plus any further slot that is not
//! `+0.0`, so the unused slots of a four-joint machine cost nothing and still
//! read back exactly.
//!
//! Field lists are declared once per type ([`proto_message!`]); the encoder,
//! the decoder and the descriptor come from the same list, numbered in
//! order from 1, so they cannot disagree. Times in ns and the machine hash
//! are `fixed64` (marked `: fixed` in the list): their eight bytes recur in
//! the MCAP record and in the messages that refer to them, where the
//! compressor finds them again. Derived fields for viewers (flows in l/min)
//! are `float`s, take numbers from 100 on and are not read back. Step
//! records and cycle references travel in batches ([`batch`]).
//!
//! Written by hand rather than with a protobuf code generator: the messages
//! are the stack's own `#[repr(C)]` structs, and a generator's types would
//! need converting field by field anyway.

use flowbound_messages::{
    FlowDiagnostics, Header, InputRef, JointState, MAX_AUX, MAX_JOINTS, OperatorDemand,
    PathProgress, PlantTick, STAGE_NAME_LEN, SensorFrame, StepRecord, SupplyLimit, ValveCommand,
    VelocityCommand, VelocityDemand,
};
use flowbound_model::units::{m3s_to_lpm, pa_to_bar};

use crate::json::PER_JOINT_CMD_LPM;
use crate::raw::RawMessage;

mod batch;
mod wire;
pub use crate::cycle::CycleRef;
use batch::unzigzag;
pub use batch::{
    BATCH, CYCLE_BATCH, CycleBatch, FRAME_BATCH, FRAME_WORDS, STEP_BATCH, StepBatch, TICK_BATCH,
    TICK_WORDS, WordBatch, decode_cycles, decode_steps, decode_words,
};
use wire::{
    FIXED32, FIXED64, LABEL_OPTIONAL, LABEL_REPEATED, LEN, TYPE_BYTES, TYPE_DOUBLE, TYPE_FIXED64,
    TYPE_FLOAT, TYPE_MESSAGE, TYPE_SINT64, TYPE_UINT32, TYPE_UINT64, VARINT, put_bytes, put_key,
    put_len, put_varint,
};
pub use wire::{FieldDescriptor, ProtoError, Reader, Wire};

/// The MCAP message and schema encoding of a protobuf channel.
pub const ENCODING: &str = "protobuf";

/// The protobuf package of every message type.
pub const PACKAGE: &str = "flowbound";

/// A scalar field type.
pub trait ProtoScalar: Copy + Default {
    /// Its descriptor type.
    const TYPE: u64;
    /// Its wire type.
    const WIRE: u8;
    /// `true` for the value proto3 leaves out (all bits zero).
    fn is_zero(&self) -> bool;
    /// Appends the value (no key).
    fn put(&self, out: &mut Vec<u8>);
    /// The value of a wire field.
    fn from_wire(w: Wire) -> Result<Self, &'static str>;
    /// The next value of a packed run.
    fn read_packed(r: &mut Reader) -> Result<Self, &'static str>;
}

/// A float as its bits, little-endian: `double` (every bit of a value reads
/// back) and `float` (the derived, viewer-only values: four bytes are
/// plenty for a plot, and half a double's).
macro_rules! proto_float {
    ($t:ty, $bits:ty, $ty:expr, $wire:expr, $variant:ident, $what:expr) => {
        impl ProtoScalar for $t {
            const TYPE: u64 = $ty;
            const WIRE: u8 = $wire;
            fn is_zero(&self) -> bool {
                self.to_bits() == 0
            }
            fn put(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_bits().to_le_bytes());
            }
            fn from_wire(w: Wire) -> Result<Self, &'static str> {
                match w {
                    Wire::$variant(b) => Ok(<$t>::from_bits(b)),
                    _ => Err($what),
                }
            }
            fn read_packed(r: &mut Reader) -> Result<Self, &'static str> {
                let b = r.take(size_of::<$bits>())?;
                Ok(<$t>::from_bits(<$bits>::from_le_bytes(
                    b.try_into().expect("the float's bytes"),
                )))
            }
        }
    };
}
proto_float!(f64, u64, TYPE_DOUBLE, FIXED64, Fixed64, "expected a double");
proto_float!(f32, u32, TYPE_FLOAT, FIXED32, Fixed32, "expected a float");

macro_rules! proto_uint {
    ($t:ty, $ty:expr) => {
        impl ProtoScalar for $t {
            const TYPE: u64 = $ty;
            const WIRE: u8 = VARINT;
            fn is_zero(&self) -> bool {
                *self == 0
            }
            fn put(&self, out: &mut Vec<u8>) {
                put_varint(out, u64::from(*self));
            }
            fn from_wire(w: Wire) -> Result<Self, &'static str> {
                match w {
                    Wire::Varint(v) => <$t>::try_from(v).map_err(|_| "integer out of range"),
                    _ => Err("expected a varint"),
                }
            }
            fn read_packed(r: &mut Reader) -> Result<Self, &'static str> {
                <$t>::try_from(r.varint()?).map_err(|_| "integer out of range")
            }
        }
    };
}
proto_uint!(u64, TYPE_UINT64);
proto_uint!(u32, TYPE_UINT32);
// u16 travels as uint32 (protobuf has no narrower integer); range-checked
// on the way back.
proto_uint!(u16, TYPE_UINT32);

/// A field of a message: how it is written, read and described.
pub trait ProtoField: Sized {
    /// Appends the field as number `field`; `joints` is the message's joint
    /// count (how much of a per-joint array to write).
    fn put_field(&self, field: u32, joints: usize, out: &mut Vec<u8>);
    /// Takes one wire occurrence of the field, `nth` elements of it read
    /// before (a repeated field); returns the elements read now in all.
    fn take_field(&mut self, w: Wire, nth: usize) -> Result<usize, &'static str>;
    /// Its descriptor: (type, label, type name of a message field).
    fn describe() -> (u64, u64, Option<&'static str>);
}

macro_rules! scalar_field {
    ($($t:ty),*) => {$(
        impl ProtoField for $t {
            fn put_field(&self, field: u32, _: usize, out: &mut Vec<u8>) {
                if !self.is_zero() {
                    put_key(out, field, <$t as ProtoScalar>::WIRE);
                    self.put(out);
                }
            }
            fn take_field(&mut self, w: Wire, _: usize) -> Result<usize, &'static str> {
                *self = <$t>::from_wire(w)?;
                Ok(1)
            }
            fn describe() -> (u64, u64, Option<&'static str>) {
                (<$t as ProtoScalar>::TYPE, LABEL_OPTIONAL, None)
            }
        }
    )*};
}
scalar_field!(f64, f32, u64, u32, u16);

/// A time in ns or a hash as `fixed64`: its eight bytes are the ones the
/// MCAP record around it (log time) or another message (the referenced
/// message's header) has, so the compressor finds them again, where a
/// varint's would not be; 4 % of a recording.
fn put_fixed64(v: u64, field: u32, out: &mut Vec<u8>) {
    if v != 0 {
        put_key(out, field, FIXED64);
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Reads a `fixed64` field, or the varint recordings before 2026-12-17
/// wrote for it.
fn take_fixed64(slot: &mut u64, w: Wire) -> Result<usize, &'static str> {
    *slot = match w {
        Wire::Fixed64(v) | Wire::Varint(v) => v,
        _ => return Err("expected a fixed64"),
    };
    Ok(1)
}

/// The field's encoding: its type's, or `fixed64` for a field marked
/// `: fixed` in a [`proto_message!`] list.
macro_rules! put_as {
    ($v:expr, $n:expr, $j:expr, $out:expr) => {
        $v.put_field($n, $j, $out)
    };
    ($v:expr, $n:expr, $j:expr, $out:expr, fixed) => {
        put_fixed64($v, $n, $out)
    };
    // A per-joint array that is mostly zeros (a value only where a machine
    // reports one): written up to its last non-zero slot, not per joint.
    ($v:expr, $n:expr, $j:expr, $out:expr, sparse) => {
        $v.put_field($n, 0, $out)
    };
}
macro_rules! take_as {
    ($slot:expr, $w:expr, $seen:expr) => {
        $slot.take_field($w, $seen)
    };
    ($slot:expr, $w:expr, $seen:expr, fixed) => {
        take_fixed64(&mut $slot, $w)
    };
    ($slot:expr, $w:expr, $seen:expr, sparse) => {
        $slot.take_field($w, $seen)
    };
}
macro_rules! describe_as {
    ($v:expr) => {
        describe_of(&$v)
    };
    ($v:expr, fixed) => {
        (TYPE_FIXED64, LABEL_OPTIONAL, None)
    };
    ($v:expr, sparse) => {
        describe_of(&$v)
    };
}

/// A packed array: the machine's joints of a per-joint array, every element
/// of another, and further slots only where they are not zero.
impl<T: ProtoScalar, const N: usize> ProtoField for [T; N] {
    fn put_field(&self, field: u32, joints: usize, out: &mut Vec<u8>) {
        let at_least = if N == MAX_JOINTS { joints.min(N) } else { N };
        let last = self.iter().rposition(|x| !x.is_zero()).map_or(0, |i| i + 1);
        let n = at_least.max(last);
        if n == 0 {
            return;
        }
        put_len(out, field, |out| {
            for x in &self[..n] {
                x.put(out);
            }
        });
    }
    fn take_field(&mut self, w: Wire, nth: usize) -> Result<usize, &'static str> {
        // Packed, as written; unpacked elements (one per occurrence) are
        // read too, as protobuf readers must, each run appended.
        match w {
            Wire::Len(b) if T::WIRE != LEN => {
                let mut r = Reader::new(b);
                let mut i = nth;
                while !r.done() {
                    let slot = self
                        .get_mut(i)
                        .ok_or("more elements than the array holds")?;
                    *slot = T::read_packed(&mut r)?;
                    i += 1;
                }
                Ok(i)
            }
            other => {
                let slot = self
                    .get_mut(nth)
                    .ok_or("more elements than the array holds")?;
                *slot = T::from_wire(other)?;
                Ok(nth + 1)
            }
        }
    }
    fn describe() -> (u64, u64, Option<&'static str>) {
        (T::TYPE, LABEL_REPEATED, None)
    }
}

/// The stage name: its bytes up to the NUL padding.
impl ProtoField for [u8; STAGE_NAME_LEN] {
    fn put_field(&self, field: u32, _: usize, out: &mut Vec<u8>) {
        let n = self.iter().rposition(|b| *b != 0).map_or(0, |i| i + 1);
        if n > 0 {
            put_bytes(out, field, &self[..n]);
        }
    }
    fn take_field(&mut self, w: Wire, _: usize) -> Result<usize, &'static str> {
        match w {
            Wire::Len(b) if b.len() <= STAGE_NAME_LEN => {
                *self = [0; STAGE_NAME_LEN];
                self[..b.len()].copy_from_slice(b);
                Ok(1)
            }
            Wire::Len(_) => Err("longer than a stage name"),
            _ => Err("expected bytes"),
        }
    }
    fn describe() -> (u64, u64, Option<&'static str>) {
        (TYPE_BYTES, LABEL_OPTIONAL, None)
    }
}

/// The auxiliary input slots of a step record: every slot (an unused one
/// is an empty message), so their positions are kept.
impl ProtoField for [InputRef; MAX_AUX] {
    fn put_field(&self, field: u32, _: usize, out: &mut Vec<u8>) {
        for x in self {
            put_len(out, field, |out| x.encode_body(out));
        }
    }
    fn take_field(&mut self, w: Wire, nth: usize) -> Result<usize, &'static str> {
        let Wire::Len(b) = w else {
            return Err("expected a message");
        };
        let slot = self
            .get_mut(nth)
            .ok_or("more slots than a step record holds")?;
        *slot = InputRef::decode(b).map_err(|e| e.problem)?;
        Ok(nth + 1)
    }
    fn describe() -> (u64, u64, Option<&'static str>) {
        (TYPE_MESSAGE, LABEL_REPEATED, Some(".flowbound.InputRef"))
    }
}

/// A message type.
pub trait ProtoMessage: Sized + Default {
    /// Its name in [`PACKAGE`].
    const NAME: &'static str;
    /// Appends its fields.
    fn encode_body(&self, out: &mut Vec<u8>);
    /// Reads it back.
    fn decode(bytes: &[u8]) -> Result<Self, ProtoError>;
    /// Its fields as (name, number, type, label, type name).
    fn fields() -> Vec<FieldDescriptor>;
}

/// A message field nested in another.
macro_rules! message_field {
    ($($t:ty),*) => {$(
        impl ProtoField for $t {
            fn put_field(&self, field: u32, _: usize, out: &mut Vec<u8>) {
                put_len(out, field, |out| self.encode_body(out));
            }
            fn take_field(&mut self, w: Wire, _: usize) -> Result<usize, &'static str> {
                let Wire::Len(b) = w else {
                    return Err("expected a message");
                };
                *self = <$t>::decode(b).map_err(|e| e.problem)?;
                Ok(1)
            }
            fn describe() -> (u64, u64, Option<&'static str>) {
                (TYPE_MESSAGE, LABEL_OPTIONAL, Some(concat!(".flowbound.", stringify!($t))))
            }
        }
    )*};
}
message_field!(Header, InputRef, ValveCommand);

/// Where derived (viewer-only) fields are numbered from: a derived field
/// `k` (its place among the type's derived fields for a machine of
/// [`MAX_JOINTS`] joints) is number `DERIVED_FROM + k` for every machine.
pub const DERIVED_FROM: u32 = 100;

/// Declares the protobuf form of a struct from its field list; `joints`
/// gives the joint count its per-joint arrays are written for, `extra` its
/// derived fields (written as `float`s, numbered from [`DERIVED_FROM`]).
macro_rules! proto_message {
    ($ty:ty, joints = $joints:expr, [$($field:ident $(: $kind:ident)?),* $(,)?] $(, extra = $extra:expr $(, sample = $sample:expr)?)?) => {
        impl ProtoMessage for $ty {
            const NAME: &'static str = stringify!($ty);
            fn encode_body(&self, out: &mut Vec<u8>) {
                // Every field of the struct is in the list: a field added
                // to the struct and not here fails to compile.
                let Self { $($field: _),* } = self;
                let joints_of: fn(&$ty) -> usize = $joints;
                let joints = joints_of(self).min(MAX_JOINTS);
                let mut number = 0u32;
                $(
                    number += 1;
                    put_as!(self.$field, number, joints, out $(, $kind)?);
                )*
                let _ = (number, joints);
                $({
                    let extra: fn(&$ty, &mut dyn FnMut(u32, &str, f64)) = $extra;
                    extra(self, &mut |k, _, x| (x as f32).put_field(DERIVED_FROM + k, 0, out));
                })?
            }
            fn decode(bytes: &[u8]) -> Result<Self, ProtoError> {
                let err = |field, problem| ProtoError { message: stringify!($ty), field, problem };
                let mut m = <$ty>::default();
                let mut r = Reader::new(bytes);
                // Elements read so far of each field (number 1..=count):
                // a repeated field may come in several runs, each appended.
                let mut seen = [0usize; { [$(stringify!($field)),*].len() + 1 }];
                while !r.done() {
                    let (field, wire) = r.field().map_err(|(f, p)| err(f, p))?;
                    let mut number = 0u32;
                    // Derived fields, and fields of a later version, are
                    // skipped as protobuf readers do.
                    $(
                        number += 1;
                        if field == number {
                            let k = field as usize;
                            seen[k] = take_as!(m.$field, wire, seen[k] $(, $kind)?).map_err(|p| err(field, p))?;
                        }
                    )*
                    let _ = number;
                }
                Ok(m)
            }
            fn fields() -> Vec<FieldDescriptor> {
                let mut v = Vec::new();
                $(
                    let (ty, label, type_name) = describe_as!(<$ty>::default().$field $(, $kind)?);
                    v.push(FieldDescriptor {
                        name: stringify!($field).to_string(),
                        number: v.len() as u32 + 1,
                        ty,
                        label,
                        type_name,
                    });
                )*
                $({
                    // Every derived field a machine of the most joints has.
                    let mut widest = <$ty>::default();
                    widest.header.joint_count = MAX_JOINTS as u32;
                    // A type whose derived fields are written only when
                    // present says how to make all of them present.
                    $(let sample: fn(&mut $ty) = $sample; sample(&mut widest);)?
                    let extra: fn(&$ty, &mut dyn FnMut(u32, &str, f64)) = $extra;
                    extra(&widest, &mut |k, name, _| {
                        v.push(FieldDescriptor {
                            name: name.to_string(),
                            number: DERIVED_FROM + k,
                            ty: TYPE_FLOAT,
                            label: LABEL_OPTIONAL,
                            type_name: None,
                        });
                    });
                })?
                v
            }
        }
    };
}

/// A field's descriptor from a value of it, so the macro needs no types.
fn describe_of<T: ProtoField>(_: &T) -> (u64, u64, Option<&'static str>) {
    T::describe()
}

fn joints_of_header(h: &Header) -> usize {
    h.joint_count as usize
}

proto_message!(
    Header,
    joints = |_| 0,
    [
        seq,
        tick,
        published_ns: fixed,
        source_frame_ns: fixed,
        machine_hash: fixed,
        joint_count,
        reserved
    ]
);
proto_message!(InputRef, joints = |_| 0, [seq, tick, published_ns: fixed]);
proto_message!(
    SensorFrame,
    joints = |m| joints_of_header(&m.header),
    [
        header,
        encoder_counts,
        pressure_a_raw,
        pressure_b_raw,
        valid,
        pump_flow_valid,
        pump_flow_m3s,
        valve_flow_m3s: sparse,
        valve_flow_valid,
        // Number 10, `reserved` (always 0) until SensorFrame.v4: an
        // older recording reads as "no engine reported".
        engine_state,
        engine_speed_rad_s
    ]
);
proto_message!(
    JointState,
    joints = |m| joints_of_header(&m.header),
    [
        header,
        q,
        qd,
        pressure_a_pa,
        pressure_b_pa,
        tcp,
        pump_flow_m3s,
        valid,
        // Number 9, `reserved` (always 0) until JointState.v4: an older
        // recording reads as "no valve reported a flow".
        valve_flow_valid,
        stalled,
        invalid_reason,
        valve_flow_m3s: sparse,
        engine_speed_rad_s,
        engine_state,
        reserved
    ],
    extra = |m, put| {
        put(0, "pump_flow_lpm", m3s_to_lpm(m.pump_flow_m3s));
        // Only the valves that reported one, so a machine whose valves
        // report nothing pays nothing for them.
        for (i, name) in crate::json::PER_JOINT_VALVE_FLOW_LPM.iter().enumerate() {
            if m.valve_flow_valid & (1 << i) != 0 && i < m.header.joint_count as usize {
                put(1 + i as u32, name, m3s_to_lpm(m.valve_flow_m3s[i]));
            }
        }
    },
    sample = |m| m.valve_flow_valid = u32::MAX
);
proto_message!(
    VelocityDemand,
    joints = |m| joints_of_header(&m.header),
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
proto_message!(
    OperatorDemand,
    joints = |_| 0,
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
proto_message!(
    PathProgress,
    joints = |m| joints_of_header(&m.header),
    [header, s, s_dot, complete, reserved]
);
proto_message!(
    VelocityCommand,
    joints = |m| joints_of_header(&m.header),
    [header, qd_cmd, s_dot, s]
);
proto_message!(
    FlowDiagnostics,
    joints = |m| joints_of_header(&m.header),
    [
        header,
        flow_req_m3s,
        flow_req_total_m3s,
        flow_cmd_total_m3s,
        pump_limit_m3s,
        s_dot,
        safety_event,
        // Number 8, `reserved` (always 0) until FlowDiagnostics.v4: an
        // older recording reads as bound by flow, as it was.
        supply_bound,
        supply_m3s,
        pump_pressure_pa,
        pump_power_w,
        grant_seq
    ],
    extra = |m, put| {
        // Numbered as for the widest machine, so a field's number does not
        // depend on the joint count; written for the machine's joints.
        // Numbers 100.. (each joint's required flow in l/min) are no longer
        // written: the layout does not plot them, and they cost 4 % of a
        // recording (`flow_req_m3s` has them exactly).
        let joints = (m.header.joint_count as usize).min(MAX_JOINTS);
        let k = MAX_JOINTS as u32;
        for (i, f) in m.flow_req_m3s.iter().enumerate().take(joints) {
            put(k + i as u32, PER_JOINT_CMD_LPM[i], m3s_to_lpm(*f * m.s_dot));
        }
        put(
            2 * k,
            "flow_req_total_lpm",
            m3s_to_lpm(m.flow_req_total_m3s),
        );
        put(
            2 * k + 1,
            "flow_cmd_total_lpm",
            m3s_to_lpm(m.flow_cmd_total_m3s),
        );
        put(2 * k + 2, "pump_limit_lpm", m3s_to_lpm(m.pump_limit_m3s));
        put(2 * k + 3, "supply_lpm", m3s_to_lpm(m.supply_m3s));
        put(
            2 * k + 4,
            "pump_pressure_bar",
            pa_to_bar(m.pump_pressure_pa),
        );
        put(2 * k + 5, "pump_power_kw", m.pump_power_w * 1e-3);
    }
);
proto_message!(
    SupplyLimit,
    joints = |m| joints_of_header(&m.header),
    [header, limit_m3s, grant_seq, share, reserved],
    extra = |m, put| put(0, "limit_lpm", m3s_to_lpm(m.limit_m3s))
);
proto_message!(
    ValveCommand,
    joints = |m| joints_of_header(&m.header),
    [header, spool, valid, cause]
);
proto_message!(
    StepRecord,
    joints = |_| 0,
    [
        header,
        stage,
        call,
        outcome,
        trigger,
        aux,
        fault_injected,
        input_fault,
        outputs_digest,
        shared_slots
    ]
);
proto_message!(
    PlantTick,
    joints = |_| 0,
    [
        header,
        applied,
        source,
        in_time,
        command_tick,
        skipped_periods,
        frame_digest,
        reserved
    ]
);
proto_message!(
    CycleRef,
    joints = |_| 0,
    [
        tick,
        state_seq,
        demand_seq,
        progress_seq,
        command_seq,
        diagnostics_seq,
        valve_seq
    ]
);

/// A whole message as protobuf bytes, into `out` (cleared first).
pub fn encode<T: ProtoMessage>(m: &T, out: &mut Vec<u8>) {
    out.clear();
    m.encode_body(out);
}

/// The type name of `T` in a schema (`flowbound.JointState`).
pub fn type_name<T: ProtoMessage>() -> String {
    format!("{PACKAGE}.{}", T::NAME)
}

fn descriptor_of<T: ProtoMessage>(out: &mut Vec<u8>) {
    descriptor_from(T::NAME, T::fields(), out)
}

fn descriptor_from(name: &str, fields: Vec<FieldDescriptor>, out: &mut Vec<u8>) {
    // DescriptorProto { name = 1; repeated FieldDescriptorProto field = 2; }
    put_len(out, 4, |out| {
        put_bytes(out, 1, name.as_bytes());
        for f in fields {
            put_len(out, 2, |out| {
                put_bytes(out, 1, f.name.as_bytes());
                put_key(out, 3, VARINT);
                put_varint(out, u64::from(f.number));
                put_key(out, 4, VARINT);
                put_varint(out, f.label);
                put_key(out, 5, VARINT);
                put_varint(out, f.ty);
                if let Some(t) = f.type_name {
                    put_bytes(out, 6, t.as_bytes());
                }
            });
        }
    });
}

/// The schema of every protobuf channel: a `FileDescriptorSet` of one file,
/// `flowbound.proto` (proto3, package [`PACKAGE`]), with every message type;
/// a channel's schema name picks its type.
pub fn file_descriptor_set() -> Vec<u8> {
    let mut out = Vec::new();
    // FileDescriptorSet { repeated FileDescriptorProto file = 1; }
    put_len(&mut out, 1, |out| {
        // FileDescriptorProto { name = 1; package = 2; message_type = 4;
        // syntax = 12; }
        put_bytes(out, 1, b"flowbound.proto");
        put_bytes(out, 2, PACKAGE.as_bytes());
        descriptor_of::<Header>(out);
        descriptor_of::<InputRef>(out);
        descriptor_of::<SensorFrame>(out);
        descriptor_of::<JointState>(out);
        descriptor_of::<VelocityDemand>(out);
        descriptor_of::<PathProgress>(out);
        descriptor_of::<VelocityCommand>(out);
        descriptor_of::<FlowDiagnostics>(out);
        descriptor_of::<SupplyLimit>(out);
        descriptor_of::<ValveCommand>(out);
        descriptor_of::<StepRecord>(out);
        descriptor_of::<PlantTick>(out);
        descriptor_of::<OperatorDemand>(out);
        descriptor_of::<CycleRef>(out);
        descriptor_from(STEP_BATCH, batch::step_batch_fields(), out);
        descriptor_from(CYCLE_BATCH, batch::cycle_batch_fields(), out);
        descriptor_from(TICK_BATCH, batch::word_batch_fields(TICK_WORDS), out);
        descriptor_from(FRAME_BATCH, batch::word_batch_fields(FRAME_WORDS), out);
        put_bytes(out, 12, b"proto3");
    });
    out
}

/// A descriptor read back from [`file_descriptor_set`]'s bytes: each
/// message type's name and its fields (name, number, type, label, type
/// name). For tests and tools that check a recording's schema decodes what
/// its messages hold, without trusting the encoder's own tables.
pub fn read_descriptor_set(
    bytes: &[u8],
) -> Result<Vec<(String, Vec<FieldDescriptorRead>)>, ProtoError> {
    let err = |field, problem| ProtoError {
        message: "FileDescriptorSet",
        field,
        problem,
    };
    let mut messages = Vec::new();
    let mut set = Reader::new(bytes);
    while !set.done() {
        let (n, w) = set.field().map_err(|(f, p)| err(f, p))?;
        let (1, Wire::Len(file)) = (n, w) else {
            continue;
        };
        let mut file = Reader::new(file);
        while !file.done() {
            let (n, w) = file.field().map_err(|(f, p)| err(f, p))?;
            let (4, Wire::Len(msg)) = (n, w) else {
                continue;
            };
            let mut name = String::new();
            let mut fields = Vec::new();
            let mut msg = Reader::new(msg);
            while !msg.done() {
                match msg.field().map_err(|(f, p)| err(f, p))? {
                    (1, Wire::Len(b)) => name = String::from_utf8_lossy(b).into_owned(),
                    (2, Wire::Len(b)) => {
                        let mut f = FieldDescriptorRead::default();
                        let mut r = Reader::new(b);
                        while !r.done() {
                            match r.field().map_err(|(f, p)| err(f, p))? {
                                (1, Wire::Len(b)) => f.name = String::from_utf8_lossy(b).into(),
                                (3, Wire::Varint(v)) => f.number = v as u32,
                                (4, Wire::Varint(v)) => f.label = v,
                                (5, Wire::Varint(v)) => f.ty = v,
                                (6, Wire::Len(b)) => {
                                    f.type_name = String::from_utf8_lossy(b).into()
                                }
                                _ => {}
                            }
                        }
                        fields.push(f);
                    }
                    _ => {}
                }
            }
            messages.push((name, fields));
        }
    }
    Ok(messages)
}

/// A field as [`read_descriptor_set`] found it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FieldDescriptorRead {
    /// Its name.
    pub name: String,
    /// Its number.
    pub number: u32,
    /// Its type.
    pub ty: u64,
    /// Its label.
    pub label: u64,
    /// Its message type, if any (empty otherwise).
    pub type_name: String,
}

/// A decoded field value, driven by a descriptor only (see
/// [`decode_with_descriptor`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A double.
    Double(f64),
    /// An unsigned integer.
    Uint(u64),
    /// A signed integer (`sint64`).
    Int(i64),
    /// Bytes.
    Bytes(Vec<u8>),
    /// A nested message: its fields by name.
    Message(Vec<(String, Vec<Value>)>),
}

/// Decodes `bytes` as message `name` of `descriptors` (from
/// [`read_descriptor_set`]), knowing nothing of the flowbound types: each
/// field by name with its values (a repeated field has several). What a
/// generic protobuf reader such as Foxglove's would see.
pub fn decode_with_descriptor(
    descriptors: &[(String, Vec<FieldDescriptorRead>)],
    name: &str,
    bytes: &[u8],
) -> Result<Vec<(String, Vec<Value>)>, ProtoError> {
    decode_nested(descriptors, name, bytes, 0)
}

/// Nesting deeper than any flowbound type (a hostile input would otherwise
/// recurse until the stack ends).
const MAX_DEPTH: usize = 8;

fn decode_nested(
    descriptors: &[(String, Vec<FieldDescriptorRead>)],
    name: &str,
    bytes: &[u8],
    depth: usize,
) -> Result<Vec<(String, Vec<Value>)>, ProtoError> {
    let err = |field, problem| ProtoError {
        message: "(by descriptor)",
        field,
        problem,
    };
    let (_, fields) = descriptors
        .iter()
        .find(|(n, _)| n == name)
        .ok_or(err(0, "no such message type"))?;
    let mut out: Vec<(String, Vec<Value>)> = fields
        .iter()
        .map(|f| (f.name.clone(), Vec::new()))
        .collect();
    let mut r = Reader::new(bytes);
    while !r.done() {
        let (n, w) = r.field().map_err(|(f, p)| err(f, p))?;
        let Some(k) = fields.iter().position(|f| f.number == n) else {
            continue;
        };
        let f = &fields[k];
        let values = &mut out[k].1;
        match (f.ty, w) {
            (TYPE_DOUBLE, Wire::Fixed64(b)) => values.push(Value::Double(f64::from_bits(b))),
            (TYPE_DOUBLE, Wire::Len(b)) => {
                let mut p = Reader::new(b);
                while !p.done() {
                    values.push(Value::Double(
                        f64::read_packed(&mut p).map_err(|e| err(n, e))?,
                    ));
                }
            }
            (TYPE_FLOAT, Wire::Fixed32(b)) => values.push(Value::Double(f32::from_bits(b).into())),
            (TYPE_FIXED64, Wire::Fixed64(v)) => values.push(Value::Uint(v)),
            (TYPE_SINT64, Wire::Len(b)) => {
                let mut p = Reader::new(b);
                while !p.done() {
                    values.push(Value::Int(unzigzag(p.varint().map_err(|e| err(n, e))?)));
                }
            }
            (TYPE_UINT64 | TYPE_UINT32, Wire::Varint(v)) => values.push(Value::Uint(v)),
            (TYPE_UINT64 | TYPE_UINT32, Wire::Len(b)) => {
                let mut p = Reader::new(b);
                while !p.done() {
                    values.push(Value::Uint(p.varint().map_err(|e| err(n, e))?));
                }
            }
            (TYPE_BYTES, Wire::Len(b)) => values.push(Value::Bytes(b.to_vec())),
            (TYPE_MESSAGE, Wire::Len(b)) => {
                let inner = f.type_name.rsplit('.').next().unwrap_or_default();
                if depth >= MAX_DEPTH {
                    return Err(err(n, "messages nested too deep"));
                }
                values.push(Value::Message(decode_nested(
                    descriptors,
                    inner,
                    b,
                    depth + 1,
                )?));
            }
            _ => return Err(err(n, "wire type does not match the descriptor")),
        }
    }
    Ok(out)
}

/// The topic channels of a protobuf recording, in [`RawMessage`] order (the
/// raw channels' order): topic and message type. Each holds every message of
/// its topic, as the raw channels of a JSON recording do.
pub const TOPICS: [(&str, &str); 11] = [
    ("/sensor_frame", "SensorFrame"),
    ("/joint_state", "JointState"),
    ("/velocity_demand", "VelocityDemand"),
    ("/path_progress", "PathProgress"),
    ("/velocity_command", "VelocityCommand"),
    ("/flow_diagnostics", "FlowDiagnostics"),
    ("/supply_limit", "SupplyLimit"),
    ("/valve_command", "ValveCommand"),
    ("/step_record", "StepRecord"),
    ("/plant_tick", "PlantTick"),
    ("/operator_demand", "OperatorDemand"),
];

/// The complete cycles' channel.
pub const CYCLE_TOPIC: &str = "/cycle";

/// The channel metadata key that names the Rust type (and version) a topic
/// channel was written from (`flowbound.JointState.v2`), so a reader can
/// tell a recording of another message version.
pub const TYPE_KEY: &str = "flowbound.type";

/// `m` as protobuf bytes, into `out` (cleared first).
pub fn encode_raw(m: &RawMessage, out: &mut Vec<u8>) {
    match m {
        RawMessage::Frame(m) => encode(m, out),
        RawMessage::State(m) => encode(m, out),
        RawMessage::Demand(m) => encode(m, out),
        RawMessage::Progress(m) => encode(m, out),
        RawMessage::Command(m) => encode(m, out),
        RawMessage::Diagnostics(m) => encode(m, out),
        RawMessage::Supply(m) => encode(m, out),
        RawMessage::Valve(m) => encode(m, out),
        RawMessage::Step(m) => encode(m, out),
        RawMessage::Tick(m) => encode(m, out),
        RawMessage::Operator(m) => encode(m, out),
    }
}

/// The message of topic channel `channel` (an index into [`TOPICS`]) from
/// its protobuf bytes.
pub fn decode_raw(channel: usize, bytes: &[u8]) -> Result<RawMessage, ProtoError> {
    Ok(match channel {
        0 => RawMessage::Frame(SensorFrame::decode(bytes)?),
        1 => RawMessage::State(JointState::decode(bytes)?),
        2 => RawMessage::Demand(VelocityDemand::decode(bytes)?),
        3 => RawMessage::Progress(PathProgress::decode(bytes)?),
        4 => RawMessage::Command(VelocityCommand::decode(bytes)?),
        5 => RawMessage::Diagnostics(FlowDiagnostics::decode(bytes)?),
        6 => RawMessage::Supply(SupplyLimit::decode(bytes)?),
        7 => RawMessage::Valve(ValveCommand::decode(bytes)?),
        8 => RawMessage::Step(StepRecord::decode(bytes)?),
        9 => RawMessage::Tick(PlantTick::decode(bytes)?),
        10 => RawMessage::Operator(OperatorDemand::decode(bytes)?),
        _ => {
            return Err(ProtoError {
                message: "(topic)",
                field: 0,
                problem: "no such topic channel",
            });
        }
    })
}

/// `true` when a channel's schema name (`flowbound.StepRecordBatch`) is
/// the message type `name`.
fn schema_is(schema_name: &str, name: &str) -> bool {
    schema_name
        .strip_prefix(PACKAGE)
        .and_then(|s| s.strip_prefix('.'))
        == Some(name)
}

/// The messages in one message of topic channel `channel` (an index into
/// [`TOPICS`]) whose schema is `schema_name`, each to `out`: one, or the
/// records of a batch ([`STEP_BATCH`]).
pub fn decode_topic_message(
    channel: usize,
    schema_name: &str,
    bytes: &[u8],
    out: &mut dyn FnMut(RawMessage),
) -> Result<(), ProtoError> {
    let (_, name) = TOPICS.get(channel).ok_or(ProtoError {
        message: "(topic)",
        field: 0,
        problem: "no such topic channel",
    })?;
    if *name == "StepRecord" && schema_is(schema_name, STEP_BATCH) {
        let mut steps = Vec::with_capacity(BATCH);
        decode_steps(bytes, &mut steps)?;
        steps.into_iter().for_each(|r| out(RawMessage::Step(r)));
        return Ok(());
    }
    if *name == "PlantTick" && schema_is(schema_name, TICK_BATCH) {
        let mut ticks = Vec::with_capacity(BATCH);
        decode_words::<PlantTick, TICK_WORDS>(TICK_BATCH, bytes, &mut ticks)?;
        ticks.into_iter().for_each(|t| out(RawMessage::Tick(t)));
        return Ok(());
    }
    if *name == "SensorFrame" && schema_is(schema_name, FRAME_BATCH) {
        let mut frames = Vec::with_capacity(BATCH);
        decode_words::<SensorFrame, FRAME_WORDS>(FRAME_BATCH, bytes, &mut frames)?;
        frames.into_iter().for_each(|f| out(RawMessage::Frame(f)));
        return Ok(());
    }
    if !schema_is(schema_name, name) {
        return Err(ProtoError {
            message: "(topic)",
            field: 0,
            problem: "the channel's schema is not its topic's type",
        });
    }
    out(decode_raw(channel, bytes)?);
    Ok(())
}

/// The cycle references in one `/cycle` message whose schema is
/// `schema_name`, appended to `out`: a batch ([`CYCLE_BATCH`]), or the one
/// reference a recording made before the batches holds.
pub fn decode_cycle_message(
    schema_name: &str,
    bytes: &[u8],
    out: &mut Vec<CycleRef>,
) -> Result<(), ProtoError> {
    if schema_is(schema_name, CYCLE_BATCH) {
        return decode_cycles(bytes, out);
    }
    if !schema_is(schema_name, CycleRef::NAME) {
        return Err(ProtoError {
            message: "(cycle)",
            field: 0,
            problem: "the channel's schema is neither CycleRefBatch nor CycleRef",
        });
    }
    out.push(CycleRef::decode(bytes)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<T: ProtoMessage + PartialEq + std::fmt::Debug + Copy>(m: T) -> Vec<u8> {
        let mut b = Vec::new();
        encode(&m, &mut b);
        let back = T::decode(&b).unwrap();
        assert_eq!(back, m);
        b
    }

    #[test]
    fn valve_flows_are_written_where_reported_and_read_back() {
        let mut m = JointState::default();
        m.header.joint_count = 4;
        m.valve_flow_m3s[0] = 1e-3;
        m.valve_flow_m3s[2] = -5e-4;
        m.valve_flow_valid = 0b101;
        let mut b = Vec::new();
        m.encode_body(&mut b);
        assert_eq!(JointState::decode(&b).unwrap(), m);
        // A state without any is no longer than before valve flows existed.
        let mut plain = m;
        plain.valve_flow_m3s = [0.0; MAX_JOINTS];
        plain.valve_flow_valid = 0;
        let mut c = Vec::new();
        plain.encode_body(&mut c);
        assert!(
            c.len() + 2 * 9 + 4 * 5 <= b.len(),
            "{} vs {}",
            c.len(),
            b.len()
        );
        // The schema names every joint's derived field.
        let names: Vec<String> = JointState::fields().into_iter().map(|f| f.name).collect();
        for k in 1..=MAX_JOINTS {
            assert!(names.contains(&format!("valve_flow_{k}_lpm")), "{names:?}");
        }
    }

    #[test]
    fn every_type_round_trips_bit_for_bit() {
        let mut s = JointState::default();
        s.header.seq = 7;
        s.header.tick = 1 << 40;
        s.header.published_ns = u64::MAX;
        s.header.machine_hash = 0x69bd_07b0_8237_a8a8;
        s.header.joint_count = 4;
        s.q[..4].copy_from_slice(&[0.1 + 0.2, -0.0, 1e-300, -1.0 / 3.0]);
        // A slot beyond the machine's joints that is not zero still reads back.
        s.q[6] = 2.5;
        s.qd[0] = f64::INFINITY;
        s.tcp = [1.0, 2.0, 3.0];
        s.valid = 1;
        let b = round_trip(s);
        // NaN payloads survive: compare bits.
        let mut n = s;
        n.pump_flow_m3s = f64::from_bits(0x7ff8_dead_beef_0001);
        let mut bytes = Vec::new();
        encode(&n, &mut bytes);
        let back = JointState::decode(&bytes).unwrap();
        assert_eq!(back.pump_flow_m3s.to_bits(), 0x7ff8_dead_beef_0001);
        // Zero slots past the joints cost nothing: without slot 6, q is
        // written for the four joints only (three doubles fewer).
        let mut four = s;
        four.q[6] = 0.0;
        assert_eq!(round_trip(four).len() + 3 * 8, b.len());
        assert!(b.len() < size_of::<JointState>(), "{} bytes", b.len());

        let mut st = StepRecord {
            stage: StepRecord::name_field("sensing"),
            call: 2,
            outcome: 3,
            ..Default::default()
        };
        st.trigger.seq = 9;
        st.aux[1].tick = 5; // slot 0 unused, slot 1 used: positions kept
        st.aux[2].published_ns = 11;
        round_trip(st);
        let mut t = PlantTick::default();
        t.applied.spool[2] = -0.5;
        t.applied.header.joint_count = 3;
        t.skipped_periods = 2;
        round_trip(t);
        let mut f = SensorFrame::default();
        f.encoder_counts[7] = u32::MAX;
        f.pressure_a_raw[0] = u16::MAX;
        round_trip(f);
        round_trip(VelocityDemand::default());
        round_trip(PathProgress {
            s: 1.5,
            complete: 1,
            ..Default::default()
        });
        round_trip(VelocityCommand::default());
        round_trip(FlowDiagnostics::default());
        round_trip(SupplyLimit::default());
        round_trip(ValveCommand::default());
        // Every raw message through the topic channels' functions.
        for (k, m) in [
            RawMessage::Step(st),
            RawMessage::Tick(t),
            RawMessage::Frame(f),
        ]
        .into_iter()
        .enumerate()
        {
            let mut b = Vec::new();
            encode_raw(&m, &mut b);
            assert_eq!(decode_raw(m.channel(), &b).unwrap(), m, "{k}");
        }
        // The topic channels are the raw ones', in the same order.
        for (k, (topic, name)) in TOPICS.iter().enumerate() {
            let (raw_topic, raw_type, _) = crate::raw::RAW_TOPICS[k];
            assert_eq!(raw_topic, format!("/raw{topic}"));
            assert!(
                raw_type.starts_with(&format!("flowbound.{name}.v")),
                "{raw_type}"
            );
        }
        round_trip(CycleRef {
            tick: 3,
            valve_seq: 9,
            ..Default::default()
        });
    }

    #[test]
    fn the_descriptor_alone_decodes_what_the_encoder_wrote() {
        let set = read_descriptor_set(&file_descriptor_set()).unwrap();
        let names: Vec<&str> = set.iter().map(|(n, _)| n.as_str()).collect();
        assert!(names.contains(&"JointState") && names.contains(&"CycleRef"));
        let mut d = FlowDiagnostics::default();
        d.header.joint_count = 2;
        d.header.tick = 42;
        d.flow_req_m3s[..2].copy_from_slice(&[0.001, -0.002]);
        d.s_dot = 0.5;
        let mut b = Vec::new();
        encode(&d, &mut b);
        let fields = decode_with_descriptor(&set, "FlowDiagnostics", &b).unwrap();
        let get = |name: &str| &fields.iter().find(|(n, _)| n == name).unwrap().1;
        assert_eq!(
            get("flow_req_m3s"),
            &vec![Value::Double(0.001), Value::Double(-0.002)]
        );
        assert_eq!(get("s_dot"), &vec![Value::Double(0.5)]);
        // The derived l/min fields (floats), one per joint of the machine.
        assert_eq!(
            get("flow_cmd_2_lpm"),
            &vec![Value::Double(f64::from(
                (-0.002f64 * 0.5 * 60_000.0) as f32
            ))]
        );
        assert!(get("flow_cmd_3_lpm").is_empty());
        assert!(
            fields.iter().all(|(n, _)| n == "flow_req_total_lpm"
                || !(n.starts_with("flow_req_") && n.ends_with("_lpm"))),
            "each joint's required l/min is not written"
        );
        let Value::Message(h) = &get("header")[0] else {
            panic!("header is a message")
        };
        let tick = &h.iter().find(|(n, _)| n == "tick").unwrap().1;
        assert_eq!(tick, &vec![Value::Uint(42)]);
        // A batch too, with its columns named.
        let mut batch = CycleBatch::default();
        for t in 7..10 {
            batch.push(
                &CycleRef {
                    tick: t,
                    state_seq: t + 1,
                    ..Default::default()
                },
                t,
            );
        }
        batch.encode(&mut b);
        let fields = decode_with_descriptor(&set, CYCLE_BATCH, &b).unwrap();
        let get = |name: &str| &fields.iter().find(|(n, _)| n == name).unwrap().1;
        assert_eq!(get("count"), &vec![Value::Uint(3)]);
        assert_eq!(
            get("tick_delta"),
            &vec![Value::Int(7), Value::Int(1), Value::Int(1)]
        );
        assert_eq!(get("state_seq_minus_tick"), &vec![Value::Int(1); 3]);
    }

    #[test]
    fn readers_take_batches_and_the_single_records_of_older_recordings() {
        let step = StepRecord {
            header: Header {
                seq: 4,
                tick: 3,
                published_ns: 1_000,
                ..Default::default()
            },
            stage: StepRecord::name_field("ik"),
            call: 1,
            ..Default::default()
        };
        let k = TOPICS.iter().position(|(_, n)| *n == "StepRecord").unwrap();
        let mut got = Vec::new();
        // One record a message, as recordings before the batches hold.
        let mut b = Vec::new();
        encode(&step, &mut b);
        decode_topic_message(k, "flowbound.StepRecord", &b, &mut |m| got.push(m)).unwrap();
        // A batch of two.
        let mut batch = StepBatch::default();
        batch.push(&step);
        batch.push(&step);
        batch.encode(&mut b);
        decode_topic_message(k, "flowbound.StepRecordBatch", &b, &mut |m| got.push(m)).unwrap();
        assert_eq!(got, vec![RawMessage::Step(step); 3]);
        // A schema that is not the channel's type is refused.
        assert!(decode_topic_message(0, "flowbound.StepRecordBatch", &b, &mut |_| ()).is_err());
        assert!(decode_topic_message(k, "flowbound.JointState", &b, &mut |_| ()).is_err());
        // The same for /cycle.
        let c = CycleRef {
            tick: 9,
            valve_seq: 10,
            ..Default::default()
        };
        let mut refs = Vec::new();
        encode(&c, &mut b);
        decode_cycle_message("flowbound.CycleRef", &b, &mut refs).unwrap();
        let mut batch = CycleBatch::default();
        batch.push(&c, 1);
        batch.encode(&mut b);
        decode_cycle_message("flowbound.CycleRefBatch", &b, &mut refs).unwrap();
        assert_eq!(refs, vec![c; 2]);
        assert!(decode_cycle_message("flowbound.Header", &b, &mut refs).is_err());
    }

    #[test]
    fn times_read_back_from_the_varints_of_older_recordings() {
        // Header { seq = 1, published_ns = 300 } with field 3 a varint, as
        // written before it was fixed64.
        let h = Header::decode(&[0x08, 1, 0x18, 0xac, 0x02]).unwrap();
        assert_eq!((h.seq, h.published_ns), (1, 300));
        let mut b = Vec::new();
        encode(&h, &mut b);
        assert_eq!(b, [0x08, 1, 0x19, 0x2c, 1, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn bad_bytes_are_errors_naming_the_field() {
        let mut b = Vec::new();
        encode(
            &ValveCommand {
                valid: 1,
                ..Default::default()
            },
            &mut b,
        );
        // Field 3 (valid) as a double: wrong wire type.
        let e = ValveCommand::decode(&[0x19, 0, 0, 0, 0, 0, 0, 0, 0]).unwrap_err();
        assert_eq!((e.message, e.field), ("ValveCommand", 3));
        assert!(ValveCommand::decode(&b[..b.len() - 1]).is_err() || b.len() == 2);
        // Nine spool values where eight fit.
        let mut nine = Vec::new();
        put_len(&mut nine, 2, |out| {
            for _ in 0..9 {
                1.0f64.put(out);
            }
        });
        assert_eq!(ValveCommand::decode(&nine).unwrap_err().field, 2);
        // Two packed runs of one field append, as protobuf says.
        let mut two = Vec::new();
        for x in [1.0f64, 2.0] {
            put_len(&mut two, 2, |out| x.put(out));
        }
        assert_eq!(
            ValveCommand::decode(&two).unwrap().spool[..3],
            [1.0, 2.0, 0.0]
        );
        // A u16 out of range.
        let mut big = Vec::new();
        put_len(&mut big, 3, |out| put_varint(out, 70_000));
        assert!(SensorFrame::decode(&big).is_err());
    }
}
