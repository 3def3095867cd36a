//! Step records and cycle references in batches, column by column.
//!
//! Both are bookkeeping rather than signals: resim's record of every stage
//! call, and `report`'s list of the complete cycles. As one message each
//! they were 29 % of a recording at 1 kHz, because every one repeats
//! numbers that differ from the record before by one and times that the
//! messages it names already hold, in varints the compressor cannot line
//! up. A batch holds up to [`BATCH`] of them as packed `sint64` columns:
//! each value the difference from the record before in the batch (sequence
//! numbers, ticks, times; the first from zero) or from the record's own
//! header (the messages it names), so most are 0 or 1, a byte each before
//! compression. Exact: decoding gives back every bit.
//!
//! A batch is written when full, when its segment closes and when the
//! recording ends ([`McapRecorder::finish`](crate::mcap_out::McapRecorder::finish));
//! a launcher killed mid-run loses the batches it was filling (about 60 ms
//! of step records and a quarter of a second of cycles at 1 kHz), as it
//! loses the chunk being written. A batch is logged at the latest
//! publication time among its records.

use flowbound_messages::{Header, InputRef, MAX_AUX, Raw, STAGE_NAME_LEN, StepRecord};

use super::wire::{
    FieldDescriptor, LABEL_OPTIONAL, LABEL_REPEATED, ProtoError, Reader, TYPE_BYTES, TYPE_SINT64,
    TYPE_UINT32, VARINT, Wire, put_bytes, put_key, put_len, put_varint,
};
use crate::cycle::CycleRef;

/// Records per batch.
pub const BATCH: usize = 256;

/// Distinct stage names a step batch's table holds (a batch is written
/// once it is full).
const MAX_NAMES: usize = 32;

/// Field 1 of both batch types: how many records the columns hold.
const COUNT: u32 = 1;
/// Field 2 of a step batch: its stage names (`stage_index` points here).
const STAGES: u32 = 2;
/// The first column's field number in a step batch, and in a cycle batch.
const STEP_FIRST: u32 = 3;
const CYCLE_FIRST: u32 = 2;

const _: () = assert!(MAX_AUX == 3, "STEP_COLUMNS names three aux slots");

/// A step batch's columns, in field order from [`STEP_FIRST`]. `_delta`:
/// from the record before; `_minus_x`: from the record's own `x`; a
/// reference's columns are 0 where `refs_present` (bit 0 the trigger, bit
/// 1 + k aux slot k) says it refers to no message.
const STEP_COLUMNS: [&str; 27] = [
    "seq_delta",
    "tick_delta",
    "published_ns_delta",
    "source_frame_ns_minus_published_ns",
    "machine_hash_delta",
    "joint_count",
    "reserved",
    "stage_index",
    "call",
    "outcome",
    "fault_injected",
    "input_fault",
    "refs_present",
    "trigger_seq_minus_seq",
    "trigger_tick_minus_tick",
    "trigger_published_ns_minus_published_ns",
    "aux1_seq_minus_seq",
    "aux1_tick_minus_tick",
    "aux1_published_ns_minus_published_ns",
    "aux2_seq_minus_seq",
    "aux2_tick_minus_tick",
    "aux2_published_ns_minus_published_ns",
    "aux3_seq_minus_seq",
    "aux3_tick_minus_tick",
    "aux3_published_ns_minus_published_ns",
    // StepRecord.v3; an older batch reads as 0 (no digest).
    "outputs_digest",
    "shared_slots",
];

/// A cycle batch's columns, in field order from [`CYCLE_FIRST`].
const CYCLE_COLUMNS: [&str; 7] = [
    "tick_delta",
    "state_seq_minus_tick",
    "demand_seq_minus_tick",
    "progress_seq_minus_tick",
    "command_seq_minus_tick",
    "diagnostics_seq_minus_tick",
    "valve_seq_minus_tick",
];

type StepRow = [i64; STEP_COLUMNS.len()];
type CycleRow = [i64; CYCLE_COLUMNS.len()];

/// The message type names of the two batches.
pub const STEP_BATCH: &str = "StepRecordBatch";
/// See [`STEP_BATCH`].
pub const CYCLE_BATCH: &str = "CycleRefBatch";

fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

pub(super) fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

fn diff(a: u64, b: u64) -> i64 {
    a.wrapping_sub(b) as i64
}

fn undiff(d: i64, b: u64) -> u64 {
    b.wrapping_add(d as u64)
}

fn small(v: i64) -> Result<u32, &'static str> {
    u32::try_from(v).map_err(|_| "value out of range")
}

fn is_ref(r: &InputRef) -> bool {
    r.seq != 0 || r.tick != 0 || r.published_ns != 0
}

fn step_row(r: &StepRecord, prev: &StepRecord, stage_index: usize) -> StepRow {
    let (h, p) = (&r.header, &prev.header);
    let mut row = [0i64; STEP_COLUMNS.len()];
    row[..13].copy_from_slice(&[
        diff(h.seq, p.seq),
        diff(h.tick, p.tick),
        diff(h.published_ns, p.published_ns),
        diff(h.source_frame_ns, h.published_ns),
        diff(h.machine_hash, p.machine_hash),
        h.joint_count.into(),
        h.reserved.into(),
        stage_index as i64,
        r.call.into(),
        r.outcome.into(),
        r.fault_injected.into(),
        r.input_fault.into(),
        0,
    ]);
    for (k, x) in std::iter::once(&r.trigger).chain(&r.aux).enumerate() {
        if is_ref(x) {
            row[12] |= 1 << k;
            let at = 13 + 3 * k;
            row[at] = diff(x.seq, h.seq);
            row[at + 1] = diff(x.tick, h.tick);
            row[at + 2] = diff(x.published_ns, h.published_ns);
        }
    }
    row[25] = r.outputs_digest.into();
    row[26] = r.shared_slots.into();
    row
}

fn step_from_row(
    row: &StepRow,
    prev: &StepRecord,
    names: &[[u8; STAGE_NAME_LEN]],
) -> Result<StepRecord, (u32, &'static str)> {
    let at = |c: usize, problem| (STEP_FIRST + c as u32, problem);
    let p = &prev.header;
    let published_ns = undiff(row[2], p.published_ns);
    let header = Header {
        seq: undiff(row[0], p.seq),
        tick: undiff(row[1], p.tick),
        published_ns,
        source_frame_ns: undiff(row[3], published_ns),
        machine_hash: undiff(row[4], p.machine_hash),
        joint_count: small(row[5]).map_err(|e| at(5, e))?,
        reserved: small(row[6]).map_err(|e| at(6, e))?,
    };
    let stage = usize::try_from(row[7])
        .ok()
        .and_then(|k| names.get(k))
        .ok_or(at(7, "no such stage in the batch's table"))?;
    let present = row[12];
    if present >> (1 + MAX_AUX) != 0 {
        return Err(at(12, "more references than a step record holds"));
    }
    let reference = |k: usize| {
        let c = 13 + 3 * k;
        if present & (1 << k) == 0 {
            // The writer leaves an absent reference's columns 0.
            return if row[c..c + 3].iter().all(|v| *v == 0) {
                Ok(InputRef::default())
            } else {
                Err(at(c, "a value for a reference refs_present says is absent"))
            };
        }
        Ok(InputRef {
            seq: undiff(row[c], header.seq),
            tick: undiff(row[c + 1], header.tick),
            published_ns: undiff(row[c + 2], header.published_ns),
        })
    };
    Ok(StepRecord {
        header,
        stage: *stage,
        call: small(row[8]).map_err(|e| at(8, e))?,
        outcome: small(row[9]).map_err(|e| at(9, e))?,
        trigger: reference(0)?,
        aux: [reference(1)?, reference(2)?, reference(3)?],
        fault_injected: small(row[10]).map_err(|e| at(10, e))?,
        input_fault: small(row[11]).map_err(|e| at(11, e))?,
        outputs_digest: small(row[25]).map_err(|e| at(25, e))?,
        shared_slots: small(row[26]).map_err(|e| at(26, e))?,
    })
}

fn cycle_row(c: &CycleRef, prev: &CycleRef) -> CycleRow {
    [
        diff(c.tick, prev.tick),
        diff(c.state_seq, c.tick),
        diff(c.demand_seq, c.tick),
        diff(c.progress_seq, c.tick),
        diff(c.command_seq, c.tick),
        diff(c.diagnostics_seq, c.tick),
        diff(c.valve_seq, c.tick),
    ]
}

fn cycle_from_row(row: &CycleRow, prev: &CycleRef) -> CycleRef {
    let tick = undiff(row[0], prev.tick);
    CycleRef {
        tick,
        state_seq: undiff(row[1], tick),
        demand_seq: undiff(row[2], tick),
        progress_seq: undiff(row[3], tick),
        command_seq: undiff(row[4], tick),
        diagnostics_seq: undiff(row[5], tick),
        valve_seq: undiff(row[6], tick),
    }
}

/// Writes `rows` column by column from field `first`, leaving out a column
/// that is 0 throughout.
fn put_columns<const N: usize>(out: &mut Vec<u8>, first: u32, rows: &[[i64; N]]) {
    put_key(out, COUNT, VARINT);
    put_varint(out, rows.len() as u64);
    for c in 0..N {
        if rows.iter().all(|r| r[c] == 0) {
            continue;
        }
        put_len(out, first + c as u32, |out| {
            for r in rows {
                put_varint(out, zigzag(r[c]));
            }
        });
    }
}

/// Reads a batch's count, columns (from field `first`) and, through
/// `other`, any other field; returns the rows.
fn read_columns<const N: usize>(
    message: &'static str,
    bytes: &[u8],
    first: u32,
    mut other: impl FnMut(u32, Wire<'_>) -> Result<(), &'static str>,
) -> Result<Vec<[i64; N]>, ProtoError> {
    let err = |field, problem| ProtoError {
        message,
        field,
        problem,
    };
    let mut count = None;
    let mut columns: [Option<&[u8]>; N] = [None; N];
    let mut r = Reader::new(bytes);
    while !r.done() {
        let (field, wire) = r.field().map_err(|(f, p)| err(f, p))?;
        match (field, wire) {
            // One count and one packed run per column, as the recorder
            // writes them: a second would be another writer's batch.
            (COUNT, _) if count.is_some() => return Err(err(field, "a second count")),
            (COUNT, Wire::Varint(n)) => count = Some(n),
            (COUNT, _) => return Err(err(field, "expected a varint")),
            (f, w) if f >= first && ((f - first) as usize) < N => {
                let slot = &mut columns[(f - first) as usize];
                match w {
                    _ if slot.is_some() => return Err(err(f, "a column in two runs")),
                    Wire::Len(b) => *slot = Some(b),
                    _ => return Err(err(f, "expected a packed column")),
                }
            }
            (f, w) => other(f, w).map_err(|p| err(f, p))?,
        }
    }
    let n = count.ok_or(err(COUNT, "no count"))?;
    if n > BATCH as u64 {
        return Err(err(COUNT, "more records than a batch holds"));
    }
    let mut rows = vec![[0i64; N]; n as usize];
    for (c, column) in columns.iter().enumerate() {
        let Some(b) = column else { continue };
        let field = first + c as u32;
        let mut p = Reader::new(b);
        for row in rows.iter_mut() {
            row[c] = unzigzag(p.varint().map_err(|e| err(field, e))?);
        }
        if !p.done() {
            return Err(err(field, "more values than the count"));
        }
    }
    Ok(rows)
}

/// Step records being gathered into a batch (the recorder's; capacities
/// fixed at creation).
#[derive(Debug)]
pub struct StepBatch {
    last: StepRecord,
    latest_published_ns: u64,
    names: Vec<[u8; STAGE_NAME_LEN]>,
    rows: Vec<StepRow>,
}

impl Default for StepBatch {
    fn default() -> Self {
        StepBatch {
            last: StepRecord::default(),
            latest_published_ns: 0,
            names: Vec::with_capacity(MAX_NAMES),
            rows: Vec::with_capacity(BATCH),
        }
    }
}

impl StepBatch {
    /// Adds `r`; write the batch ([`encode`](Self::encode)) once it
    /// [`is_full`](Self::is_full).
    pub fn push(&mut self, r: &StepRecord) {
        let index = match self.names.iter().position(|n| *n == r.stage) {
            Some(k) => k,
            None => {
                self.names.push(r.stage);
                self.names.len() - 1
            }
        };
        self.rows.push(step_row(r, &self.last, index));
        self.last = *r;
        self.latest_published_ns = self.latest_published_ns.max(r.header.published_ns);
    }

    /// `true` when no other record fits.
    pub fn is_full(&self) -> bool {
        self.rows.len() >= BATCH || self.names.len() >= MAX_NAMES
    }

    /// `true` when it holds none.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The latest publication time among its records (the batch's log
    /// time: the stages' records come per stage, not in time order).
    pub fn latest_published_ns(&self) -> u64 {
        self.latest_published_ns
    }

    /// The batch as a message, into `out` (cleared first); then empties it.
    pub fn encode(&mut self, out: &mut Vec<u8>) {
        out.clear();
        put_columns(out, STEP_FIRST, &self.rows);
        for n in &self.names {
            let len = n.iter().rposition(|b| *b != 0).map_or(0, |i| i + 1);
            put_bytes(out, STAGES, &n[..len]);
        }
        self.rows.clear();
        self.names.clear();
        self.last = StepRecord::default();
        self.latest_published_ns = 0;
    }
}

/// The step records of a batch message, appended to `out`.
pub fn decode_steps(bytes: &[u8], out: &mut Vec<StepRecord>) -> Result<(), ProtoError> {
    let mut names: Vec<[u8; STAGE_NAME_LEN]> = Vec::new();
    let rows: Vec<StepRow> = read_columns(STEP_BATCH, bytes, STEP_FIRST, |f, w| match (f, w) {
        (STAGES, Wire::Len(b)) if b.len() <= STAGE_NAME_LEN => {
            let mut n = [0u8; STAGE_NAME_LEN];
            n[..b.len()].copy_from_slice(b);
            names.push(n);
            Ok(())
        }
        (STAGES, _) => Err("expected a stage name"),
        _ => Ok(()), // a later version's field
    })?;
    let mut prev = StepRecord::default();
    for row in &rows {
        prev = step_from_row(row, &prev, &names).map_err(|(field, problem)| ProtoError {
            message: STEP_BATCH,
            field,
            problem,
        })?;
        out.push(prev);
    }
    Ok(())
}

/// Cycle references being gathered into a batch.
#[derive(Debug)]
pub struct CycleBatch {
    last: CycleRef,
    latest_published_ns: u64,
    rows: Vec<CycleRow>,
}

impl Default for CycleBatch {
    fn default() -> Self {
        CycleBatch {
            last: CycleRef::default(),
            latest_published_ns: 0,
            rows: Vec::with_capacity(BATCH),
        }
    }
}

impl CycleBatch {
    /// Adds `c`, a cycle whose joint state was published at
    /// `published_ns`; write the batch once it [`is_full`](Self::is_full).
    pub fn push(&mut self, c: &CycleRef, published_ns: u64) {
        self.rows.push(cycle_row(c, &self.last));
        self.last = *c;
        self.latest_published_ns = self.latest_published_ns.max(published_ns);
    }

    /// The latest publication time among its cycles (the batch's log
    /// time).
    pub fn latest_published_ns(&self) -> u64 {
        self.latest_published_ns
    }

    /// `true` when no other reference fits.
    pub fn is_full(&self) -> bool {
        self.rows.len() >= BATCH
    }

    /// `true` when it holds none.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The batch as a message, into `out` (cleared first); then empties it.
    pub fn encode(&mut self, out: &mut Vec<u8>) {
        out.clear();
        put_columns(out, CYCLE_FIRST, &self.rows);
        self.rows.clear();
        self.last = CycleRef::default();
        self.latest_published_ns = 0;
    }
}

/// The cycle references of a batch message, appended to `out`.
pub fn decode_cycles(bytes: &[u8], out: &mut Vec<CycleRef>) -> Result<(), ProtoError> {
    let rows: Vec<CycleRow> = read_columns(CYCLE_BATCH, bytes, CYCLE_FIRST, |_, _| Ok(()))?;
    let mut prev = CycleRef::default();
    for row in &rows {
        prev = cycle_from_row(row, &prev);
        out.push(prev);
    }
    Ok(())
}

/// A batch of whole messages of a `#[repr(C)]` type, column by column:
/// column k is the message's 8-byte word k, as the difference from the
/// record before (the first: from 0). A recording of the decisions
/// (`[record] outputs = "decisions"`) writes its plant ticks and a
/// simulated plant's frame headers so: what they leave in the message
/// (sequence numbers, ticks, a digest, the frame's time) then costs a byte
/// or two each, not a message record each. Exact: decoding gives back
/// every byte.
#[derive(Debug)]
pub struct WordBatch<T: Raw, const W: usize> {
    last: [u64; W],
    latest_published_ns: u64,
    rows: Vec<[i64; W]>,
    _t: std::marker::PhantomData<T>,
}

/// The first column's field number in a [`WordBatch`].
const WORD_FIRST: u32 = 2;

impl<T: Raw, const W: usize> Default for WordBatch<T, W> {
    fn default() -> Self {
        assert_eq!(size_of::<T>(), 8 * W, "W is the message's words");
        WordBatch {
            last: [0; W],
            latest_published_ns: 0,
            rows: Vec::with_capacity(BATCH),
            _t: std::marker::PhantomData,
        }
    }
}

fn words_of<T: Raw, const W: usize>(m: &T) -> [u64; W] {
    let mut w = [0u64; W];
    for (w, c) in w.iter_mut().zip(m.as_bytes().chunks_exact(8)) {
        *w = u64::from_le_bytes(c.try_into().expect("8 bytes"));
    }
    w
}

impl<T: Raw, const W: usize> WordBatch<T, W> {
    /// Adds `m`, published at `published_ns`.
    pub fn push(&mut self, m: &T, published_ns: u64) {
        let w = words_of::<T, W>(m);
        let mut row = [0i64; W];
        for k in 0..W {
            row[k] = diff(w[k], self.last[k]);
        }
        self.rows.push(row);
        self.last = w;
        self.latest_published_ns = self.latest_published_ns.max(published_ns);
    }

    /// `true` when no other record fits.
    pub fn is_full(&self) -> bool {
        self.rows.len() >= BATCH
    }

    /// `true` when it holds none.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The latest publication time among its records.
    pub fn latest_published_ns(&self) -> u64 {
        self.latest_published_ns
    }

    /// The batch as a message, into `out` (cleared first); then empties it.
    pub fn encode(&mut self, out: &mut Vec<u8>) {
        out.clear();
        put_columns(out, WORD_FIRST, &self.rows);
        self.rows.clear();
        self.last = [0; W];
        self.latest_published_ns = 0;
    }
}

/// The messages of a [`WordBatch`] message named `name`, appended to `out`.
pub fn decode_words<T: Raw, const W: usize>(
    name: &'static str,
    bytes: &[u8],
    out: &mut Vec<T>,
) -> Result<(), ProtoError> {
    let rows: Vec<[i64; W]> = read_columns(name, bytes, WORD_FIRST, |_, _| Ok(()))?;
    let mut last = [0u64; W];
    let mut buf = vec![0u8; 8 * W];
    for row in &rows {
        for k in 0..W {
            last[k] = undiff(row[k], last[k]);
            buf[8 * k..8 * k + 8].copy_from_slice(&last[k].to_le_bytes());
        }
        out.push(T::from_bytes(&buf).expect("W words are the type's size"));
    }
    Ok(())
}

/// A word batch's fields, for the descriptor.
pub(super) fn word_batch_fields(words: usize) -> Vec<FieldDescriptor> {
    let names: Vec<String> = (0..words).map(|k| format!("word{k}_delta")).collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    column_fields(WORD_FIRST, &names)
}

/// The plant ticks' batch type, and the frame headers'.
pub const TICK_BATCH: &str = "PlantTickBatch";
/// See [`TICK_BATCH`].
pub const FRAME_BATCH: &str = "SensorFrameBatch";
/// Words of a plant tick, and of a sensor frame.
pub const TICK_WORDS: usize = size_of::<flowbound_messages::PlantTick>() / 8;
/// See [`TICK_WORDS`].
pub const FRAME_WORDS: usize = size_of::<flowbound_messages::SensorFrame>() / 8;

fn column_fields(first: u32, names: &[&str]) -> Vec<FieldDescriptor> {
    let mut v = vec![FieldDescriptor {
        name: "count".into(),
        number: COUNT,
        ty: TYPE_UINT32,
        label: LABEL_OPTIONAL,
        type_name: None,
    }];
    v.extend(names.iter().enumerate().map(|(c, n)| FieldDescriptor {
        name: (*n).into(),
        number: first + c as u32,
        ty: TYPE_SINT64,
        label: LABEL_REPEATED,
        type_name: None,
    }));
    v
}

/// The step batch's fields, for the descriptor.
pub(super) fn step_batch_fields() -> Vec<FieldDescriptor> {
    let mut v = column_fields(STEP_FIRST, &STEP_COLUMNS);
    v.insert(
        1,
        FieldDescriptor {
            name: "stages".into(),
            number: STAGES,
            ty: TYPE_BYTES,
            label: LABEL_REPEATED,
            type_name: None,
        },
    );
    v
}

/// The cycle batch's fields, for the descriptor.
pub(super) fn cycle_batch_fields() -> Vec<FieldDescriptor> {
    column_fields(CYCLE_FIRST, &CYCLE_COLUMNS)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(k: u64, stage: &str, aux: bool) -> StepRecord {
        let t = 1_000_000_000 + 1_000_037 * k;
        let mut r = StepRecord {
            header: Header {
                seq: k + 1,
                tick: k,
                published_ns: t,
                source_frame_ns: t,
                ..Default::default()
            },
            stage: StepRecord::name_field(stage),
            call: 1,
            outcome: 1,
            trigger: InputRef {
                seq: k + 1,
                tick: k,
                published_ns: t - 20_011,
            },
            ..Default::default()
        };
        if aux {
            r.aux[1] = InputRef {
                seq: k,
                tick: k - 1,
                published_ns: t - 990_000,
            };
        }
        r
    }

    #[test]
    fn step_batches_read_back_bit_for_bit() {
        let mut records = Vec::new();
        for k in 1..600u64 {
            let stage = ["sensing", "ik", "flow", "valve"][k as usize % 4];
            let mut r = step(k, stage, k % 3 == 0);
            if k == 77 {
                // Extremes: a hash, a wrapped difference, a fault.
                r.header.machine_hash = u64::MAX - 3;
                r.trigger.published_ns = 0;
                r.trigger.seq = u64::MAX;
                r.input_fault = 6;
                r.aux[2] = InputRef {
                    seq: 0,
                    tick: 0,
                    published_ns: 5,
                };
            }
            records.push(r);
        }
        let (mut batch, mut buf, mut back) = (StepBatch::default(), Vec::new(), Vec::new());
        let mut messages = 0;
        for r in &records {
            batch.push(r);
            if batch.is_full() {
                batch.encode(&mut buf);
                decode_steps(&buf, &mut back).unwrap();
                messages += 1;
            }
        }
        batch.encode(&mut buf);
        decode_steps(&buf, &mut back).unwrap();
        assert_eq!(messages, records.len() / BATCH);
        assert_eq!(back, records);
        // Most columns are a byte a record.
        assert!(
            buf.len() < 20 * (records.len() % BATCH),
            "{} bytes",
            buf.len()
        );
    }

    #[test]
    fn a_full_name_table_ends_the_batch() {
        let mut batch = StepBatch::default();
        for k in 0..MAX_NAMES as u64 {
            assert!(!batch.is_full());
            batch.push(&step(k + 1, &format!("stage{k}"), false));
        }
        assert!(batch.is_full());
    }

    #[test]
    fn cycle_batches_read_back() {
        let refs: Vec<CycleRef> = (0..300u64)
            .map(|t| CycleRef {
                tick: t * 2,
                state_seq: t + 1,
                demand_seq: t + 1,
                progress_seq: t + 1,
                command_seq: t,
                diagnostics_seq: t + 1,
                valve_seq: if t == 5 { 0 } else { t + 1 },
            })
            .collect();
        let (mut batch, mut buf, mut back) = (CycleBatch::default(), Vec::new(), Vec::new());
        for c in &refs {
            batch.push(c, 0);
            if batch.is_full() {
                batch.encode(&mut buf);
                decode_cycles(&buf, &mut back).unwrap();
            }
        }
        batch.encode(&mut buf);
        decode_cycles(&buf, &mut back).unwrap();
        assert_eq!(back, refs);
    }

    #[test]
    fn bad_batches_are_errors_naming_the_field() {
        let mut batch = StepBatch::default();
        batch.push(&step(1, "ik", false));
        batch.push(&step(2, "flow", false));
        let mut buf = Vec::new();
        batch.encode(&mut buf);
        let mut out = Vec::new();
        // Cut in a column.
        let e = decode_steps(&buf[..buf.len() / 2], &mut out).unwrap_err();
        assert_eq!(e.message, STEP_BATCH);
        // A count the columns do not hold.
        let mut more = buf.clone();
        more[1] = 3;
        let e = decode_steps(&more, &mut out).unwrap_err();
        assert!(
            e.problem.contains("truncated") || e.problem.contains("more"),
            "{e}"
        );
        // No stage table: the index points nowhere.
        let mut no_names = Vec::new();
        let mut r = Reader::new(&buf);
        while !r.done() {
            let start = r.pos;
            let (f, _) = r.field().unwrap();
            if f != STAGES {
                no_names.extend_from_slice(&buf[start..r.pos]);
            }
        }
        let e = decode_steps(&no_names, &mut out).unwrap_err();
        assert_eq!(e.field, STEP_FIRST + 7, "{e}");
        // More records than a batch holds, and a second count.
        let mut big = Vec::new();
        put_key(&mut big, COUNT, VARINT);
        put_varint(&mut big, BATCH as u64 + 1);
        assert!(decode_cycles(&big, &mut Vec::new()).is_err());
        let mut two = buf.clone();
        two.extend_from_slice(&buf[..2]);
        let e = decode_steps(&two, &mut out).unwrap_err();
        assert_eq!((e.field, e.problem), (COUNT, "a second count"));
        // A value for a reference refs_present says is absent.
        let mut absent = StepBatch::default();
        let mut r = step(1, "ik", false);
        r.trigger = InputRef::default();
        absent.push(&r);
        absent.encode(&mut buf);
        let mut column = Vec::new();
        put_len(&mut column, STEP_FIRST + 13, |out| {
            put_varint(out, zigzag(5))
        });
        buf.extend_from_slice(&column);
        let e = decode_steps(&buf, &mut out).unwrap_err();
        assert_eq!(e.field, STEP_FIRST + 13, "{e}");
        assert!(decode_cycles(b"", &mut Vec::new()).is_err(), "no count");
    }
}
