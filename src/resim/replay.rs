//! The replay itself: every built-in stage and the simulated plant called
//! as the run called them, in dataflow order.
//!
//! Each stage replays its own step records, in order ([`StageReplay`]);
//! the plant replays the clock's decisions ([`PlantReplay`]). A call looks
//! its inputs up in the [`Pool`] — the recorded messages, and those the
//! replay has regenerated so far — and waits while one is not there yet.
//! The scheduler ([`run`]) lets each participant go on until it waits, in
//! turn, until all are done or none can go on (an input the recording
//! lacks).
//!
//! A recording with every output (`[record] outputs = "all"`) holds every
//! input, so each stage replays against what was recorded and each output
//! is compared field by field. One that keeps the decisions only
//! (`"decisions"`, the default) holds the sensor frames' headers (a
//! simulated plant's values are regenerated), the step records, the
//! clock's decisions, live limits, operator inputs and keyframes: the
//! outputs are regenerated, handed on to the stages that read them, and
//! checked against the digests the step records and plant ticks carry
//! (and, where the recording holds one for the viewers, field by field).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::marker::PhantomData;

use flowbound_chain::plant_io::SimIo;
use flowbound_messages::{
    AppliedSource, FlowDiagnostics, InputRef, JointState, Keyframe, MAX_AUX, OperatorDemand,
    PathProgress, PlantTick, Raw, SensorFrame, StepCall, StepRecord, SupplyLimit, Topic,
    ValveCommand, VelocityCommand, VelocityDemand, digest_frame,
};
use flowbound_model::config::Config;
use flowbound_record::json::{self, JsonValue};
use flowbound_runtime::plant_io::PlantIo;
use flowbound_stage::fault::{self, Corruptible};
use flowbound_stage::state::{StateReader, read_keyframe};
use flowbound_stage::{DigestAll, Outcome, Stage, StageContext, StampAll, Stamper};

use super::{Inputs, Mismatch, StageResim};

/// A recorded (or regenerated) message type, found by reference (inputs)
/// or by sequence number and tick (outputs).
pub trait Recorded: Topic + Raw + JsonValue {
    /// The messages of this type.
    fn all(inputs: &Inputs) -> &[Self];
    /// … to add to.
    fn all_mut(inputs: &mut Inputs) -> &mut Vec<Self>;
    /// Its index.
    fn index(ix: &Index) -> &TopicIndex<Self>;
    /// … to add to.
    fn index_mut(ix: &mut Index) -> &mut TopicIndex<Self>;
}

/// A fast hasher for header keys (a few integers, not attacker-chosen).
#[derive(Default)]
struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn write(&mut self, bytes: &[u8]) {
        for c in bytes.chunks(8) {
            let mut a = [0u8; 8];
            a[..c.len()].copy_from_slice(c);
            self.write_u64(u64::from_le_bytes(a));
        }
    }
    fn write_u64(&mut self, n: u64) {
        self.0 = (self.0.rotate_left(5) ^ n).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type KeyMap<K, V> = HashMap<K, V, BuildHasherDefault<KeyHasher>>;

/// Messages of one (seq, tick): one, or several publishers' that differ.
#[derive(Debug, Clone, Copy)]
enum Slot {
    One(u32),
    Ambiguous,
}

/// One topic's messages by reference and by (seq, tick), as positions in
/// the [`Inputs`] vector of the type.
#[derive(Debug)]
pub struct TopicIndex<T> {
    by_ref: KeyMap<InputRef, u32>,
    by_seq: KeyMap<(u64, u64), Slot>,
    _t: PhantomData<T>,
}

impl<T: Recorded> TopicIndex<T> {
    fn new(all: &[T]) -> Self {
        let mut ix = TopicIndex {
            by_ref: KeyMap::with_capacity_and_hasher(all.len(), Default::default()),
            by_seq: KeyMap::with_capacity_and_hasher(all.len(), Default::default()),
            _t: PhantomData,
        };
        for at in 0..all.len() {
            ix.add(all, at as u32, false);
        }
        ix
    }

    /// Indexes `all[at]`; with `replace`, it is the one its (seq, tick)
    /// names from now on (a regenerated output over a recorded one).
    fn add(&mut self, all: &[T], at: u32, replace: bool) {
        let h = *all[at as usize].header();
        // A message regenerated without its publication time must not
        // stand in for a recorded one of the same key (a what-if's).
        match replace {
            true => {
                self.by_ref.insert(InputRef::of(&h), at);
            }
            false => {
                self.by_ref.entry(InputRef::of(&h)).or_insert(at);
            }
        }
        let key = (h.seq, h.tick);
        let slot = match (self.by_seq.get(&key), replace) {
            (None, _) | (_, true) => Slot::One(at),
            (Some(Slot::One(k)), false) if same(&all[*k as usize], &all[at as usize]) => {
                Slot::One(*k)
            }
            (Some(_), false) => Slot::Ambiguous,
        };
        self.by_seq.insert(key, slot);
    }
}

/// Equal but for the publication time.
fn same<T: Recorded>(a: &T, b: &T) -> bool {
    let mut b = *b;
    b.header_mut().published_ns = a.header().published_ns;
    a.as_bytes() == b.as_bytes()
}

macro_rules! recorded {
    ($($t:ty => $field:ident),* $(,)?) => {
        /// Every topic's index.
        #[derive(Debug)]
        pub struct Index { $($field: TopicIndex<$t>,)* }
        impl Index {
            fn new(inputs: &Inputs) -> Self {
                Index { $($field: TopicIndex::new(&inputs.$field),)* }
            }
        }
        $(impl Recorded for $t {
            fn all(inputs: &Inputs) -> &[Self] { &inputs.$field }
            fn all_mut(inputs: &mut Inputs) -> &mut Vec<Self> { &mut inputs.$field }
            fn index(ix: &Index) -> &TopicIndex<Self> { &ix.$field }
            fn index_mut(ix: &mut Index) -> &mut TopicIndex<Self> { &mut ix.$field }
        })*
    };
}

recorded!(
    SensorFrame => frames,
    JointState => states,
    VelocityDemand => demands,
    PathProgress => progress,
    VelocityCommand => commands,
    FlowDiagnostics => diagnostics,
    SupplyLimit => supplies,
    ValveCommand => valves,
    OperatorDemand => operators,
);

/// What a look-up found.
#[derive(Debug, Clone, Copy)]
pub enum Lookup<T> {
    /// The message.
    Found(T),
    /// Not (yet) there.
    Absent(InputRef),
    /// Several publishers' messages of that (seq, tick) that differ, and
    /// the reference has no publication time to choose by.
    Ambiguous(InputRef),
}

/// The recorded messages and those regenerated so far, indexed.
#[derive(Debug)]
pub struct Pool {
    /// Every message by type.
    pub inputs: Inputs,
    ix: Index,
}

impl Pool {
    /// Indexes `inputs`.
    pub fn new(inputs: Inputs) -> Self {
        let ix = Index::new(&inputs);
        Pool { inputs, ix }
    }

    /// The message `r` names: by its whole reference, or — a reference
    /// recorded without its publication time (`outputs = "decisions"`) —
    /// by sequence number and tick.
    pub fn find<T: Recorded>(&self, r: &InputRef) -> Lookup<T> {
        if r.is_none() {
            return Lookup::Found(T::default());
        }
        let ix = T::index(&self.ix);
        let all = T::all(&self.inputs);
        if let Some(&at) = ix.by_ref.get(r) {
            return Lookup::Found(all[at as usize]);
        }
        if r.published_ns != 0 {
            return Lookup::Absent(*r);
        }
        match ix.by_seq.get(&(r.seq, r.tick)) {
            Some(Slot::One(at)) => Lookup::Found(all[*at as usize]),
            Some(Slot::Ambiguous) => Lookup::Ambiguous(*r),
            None => Lookup::Absent(*r),
        }
    }

    /// The message of `T` with this sequence number and tick, if any.
    pub fn by_seq<T: Recorded>(&self, seq: u64, tick: u64) -> Option<&T> {
        match T::index(&self.ix).by_seq.get(&(seq, tick)) {
            Some(Slot::One(at)) => T::all(&self.inputs).get(*at as usize),
            _ => None,
        }
    }

    /// Puts the valve commands back into the plant ticks that name them (a
    /// decisions recording keeps a fresh applied command by reference).
    pub fn fill_applied(&mut self) {
        let mut ticks = std::mem::take(&mut self.inputs.ticks);
        for t in &mut ticks {
            let by_ref = t.source == AppliedSource::Fresh as u32;
            let h = t.applied.header;
            if let Some(v) = by_ref
                .then(|| self.by_seq::<ValveCommand>(h.seq, h.tick))
                .flatten()
            {
                t.applied = *v;
            }
        }
        self.inputs.ticks = ticks;
    }

    /// Adds `m`; with `replace`, it is the one its (seq, tick) names.
    pub fn add<T: Recorded>(&mut self, m: T, replace: bool) {
        let all = T::all_mut(&mut self.inputs);
        all.push(m);
        let at = (all.len() - 1) as u32;
        let all = T::all(&self.inputs);
        T::index_mut(&mut self.ix).add(all, at, replace);
    }
}

/// The latest-value inputs of a stage, looked up from a step record.
pub trait AuxReplay: Sized {
    /// The tuple the call saw, or the reference that is not there.
    fn lookup(refs: &[InputRef; MAX_AUX], pool: &Pool) -> Result<Self, Lookup<()>>;
    /// Adds the slots' messages (a keyframe's) to the pool, where later
    /// calls look them up: the message in a slot may be older than what
    /// the ring left.
    fn add_to(self, pool: &mut Pool);
}

fn get<T: Recorded>(r: &InputRef, pool: &Pool) -> Result<T, Lookup<()>> {
    match pool.find::<T>(r) {
        Lookup::Found(m) => Ok(m),
        Lookup::Absent(r) => Err(Lookup::Absent(r)),
        Lookup::Ambiguous(r) => Err(Lookup::Ambiguous(r)),
    }
}

fn add_slot<T: Recorded>(m: T, pool: &mut Pool) {
    if m.header().seq != 0 {
        pool.add(m, false);
    }
}

impl AuxReplay for () {
    fn lookup(_: &[InputRef; MAX_AUX], _: &Pool) -> Result<Self, Lookup<()>> {
        Ok(())
    }
    fn add_to(self, _: &mut Pool) {}
}

impl<A: Recorded> AuxReplay for (A,) {
    fn lookup(refs: &[InputRef; MAX_AUX], pool: &Pool) -> Result<Self, Lookup<()>> {
        Ok((get(&refs[0], pool)?,))
    }
    fn add_to(self, pool: &mut Pool) {
        add_slot(self.0, pool);
    }
}

impl<A: Recorded, B: Recorded> AuxReplay for (A, B) {
    fn lookup(refs: &[InputRef; MAX_AUX], pool: &Pool) -> Result<Self, Lookup<()>> {
        Ok((get(&refs[0], pool)?, get(&refs[1], pool)?))
    }
    fn add_to(self, pool: &mut Pool) {
        add_slot(self.0, pool);
        add_slot(self.1, pool);
    }
}

/// A stage's outputs: compared with the recording, and handed on.
pub trait OutputsReplay: StampAll + DigestAll {
    /// Compares each replayed message with the recorded one of the same
    /// sequence number and tick, where the recording holds it:
    /// `(compared, equal, first mismatch)`.
    fn compare(&self, pool: &Pool, stage: &str) -> (u64, u64, Option<Mismatch>);
    /// Adds them to the pool (`replace`: over any recorded one).
    fn add_to(&self, pool: &mut Pool, replace: bool);
    /// How many messages the tuple holds.
    const COUNT: u64;
}

/// Compares one replayed output with its recording (all but the publication
/// time); `None`: the recording does not hold it.
fn compare_one<T: Recorded>(
    replayed: &T,
    pool: &Pool,
    stage: &str,
) -> Option<Result<(), Mismatch>> {
    let h = *replayed.header();
    let recorded = *pool.by_seq::<T>(h.seq, h.tick)?;
    if same(&recorded, replayed) {
        return Some(Ok(()));
    }
    let mut r = *replayed;
    r.header_mut().published_ns = recorded.header().published_ns;
    let (field, a, b) = first_difference(&recorded, &r);
    Some(Err(Mismatch {
        stage: stage.to_string(),
        tick: h.tick,
        field: format!("{}.{field}", T::SERVICE.trim_start_matches("flowbound/")),
        recorded: a,
        replayed: b,
    }))
}

/// The first field (dotted path) where two messages' JSON forms differ,
/// with both values. The recorded struct fields come before the derived
/// viewer fields (`*_lpm`).
pub fn first_difference<T: JsonValue>(a: &T, b: &T) -> (String, String, String) {
    let value = |m: &T| {
        let mut s = String::new();
        json::encode(m, &mut s);
        serde_json::from_str::<serde_json::Value>(&s).unwrap_or(serde_json::Value::Null)
    };
    let mut diffs = Vec::new();
    diff_values("", &value(a), &value(b), &mut diffs);
    diffs.sort_by_key(|(path, _, _)| path.ends_with("_lpm"));
    diffs
        .into_iter()
        .next()
        .unwrap_or_else(|| ("(bytes)".into(), "-".into(), "-".into()))
}

fn diff_values(
    path: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
    out: &mut Vec<(String, String, String)>,
) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                diff_values(&p, va, y.get(k).unwrap_or(&Value::Null), out);
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (va, vb)) in x.iter().zip(y).enumerate() {
                diff_values(&format!("{path}[{i}]"), va, vb, out);
            }
        }
        _ if a != b => out.push((path.to_string(), a.to_string(), b.to_string())),
        _ => {}
    }
}

fn tally<T: Recorded>(m: &T, pool: &Pool, stage: &str, acc: &mut (u64, u64, Option<Mismatch>)) {
    match compare_one(m, pool, stage) {
        None => {}
        Some(Ok(())) => {
            acc.0 += 1;
            acc.1 += 1;
        }
        Some(Err(e)) => {
            acc.0 += 1;
            acc.2.get_or_insert(e);
        }
    }
}

impl<A: Recorded> OutputsReplay for (A,) {
    const COUNT: u64 = 1;
    fn compare(&self, pool: &Pool, stage: &str) -> (u64, u64, Option<Mismatch>) {
        let mut acc = (0, 0, None);
        tally(&self.0, pool, stage, &mut acc);
        acc
    }
    fn add_to(&self, pool: &mut Pool, replace: bool) {
        pool.add(self.0, replace);
    }
}

impl<A: Recorded, B: Recorded, C: Recorded> OutputsReplay for (A, B, C) {
    const COUNT: u64 = 3;
    fn compare(&self, pool: &Pool, stage: &str) -> (u64, u64, Option<Mismatch>) {
        let mut acc = (0, 0, None);
        tally(&self.0, pool, stage, &mut acc);
        tally(&self.1, pool, stage, &mut acc);
        tally(&self.2, pool, stage, &mut acc);
        acc
    }
    fn add_to(&self, pool: &mut Pool, replace: bool) {
        pool.add(self.0, replace);
        pool.add(self.1, replace);
        pool.add(self.2, replace);
    }
}

/// One participant's next call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advance {
    /// It made a call.
    Stepped,
    /// It waits for an input not in the pool yet.
    Waiting(InputRef),
    /// It has no calls left (or stopped at a mismatch it cannot go past).
    Done,
}

/// A stage or the plant, replayed call by call.
pub trait Participant {
    /// Its next call, if its inputs are there in `pool`; its outputs
    /// compared with `reference`'s (a decisions recording's outputs for
    /// the viewers) or, without one, with `pool`'s.
    fn advance(&mut self, pool: &mut Pool, reference: Option<&Pool>) -> Advance;
    /// Its result.
    fn result(&self) -> &StageResim;
    /// … to record a mismatch in.
    fn result_mut(&mut self) -> &mut StageResim;
}

/// Runs every participant, each until it waits, in turn, until all are
/// done or none can go on: then each one still waiting is missing an
/// input the recording lacks.
pub fn run(parts: &mut [Box<dyn Participant + '_>], pool: &mut Pool, reference: Option<&Pool>) {
    loop {
        let mut progress = false;
        let mut waiting = false;
        for p in parts.iter_mut() {
            loop {
                match p.advance(pool, reference) {
                    Advance::Stepped => progress = true,
                    Advance::Waiting(_) => {
                        waiting = true;
                        break;
                    }
                    Advance::Done => break,
                }
            }
        }
        if !waiting {
            return;
        }
        if !progress {
            for p in parts.iter_mut() {
                if let Advance::Waiting(r) = p.advance(pool, reference) {
                    let stage = p.result().stage.clone();
                    p.result_mut().mismatch(missing_input(&stage, r.tick, &r));
                }
            }
            return;
        }
    }
}

fn missing_input(stage: &str, tick: u64, what: &InputRef) -> Mismatch {
    Mismatch {
        stage: stage.to_string(),
        tick,
        field: format!(
            "input seq {} of tick {} (published {} ns)",
            what.seq, what.tick, what.published_ns
        ),
        recorded: "not in the recording".into(),
        replayed: "needed".into(),
    }
}

fn ambiguous_input(stage: &str, tick: u64, what: &InputRef) -> Mismatch {
    Mismatch {
        stage: stage.to_string(),
        tick,
        field: format!("input seq {} of tick {}", what.seq, what.tick),
        recorded: "messages of two publishers that differ, and no publication time to choose by ([record] outputs = \"decisions\"; record with \"all\")".into(),
        replayed: "one".into(),
    }
}

fn outcome_name(code: u32) -> &'static str {
    match code {
        0 => "nothing",
        1 => "publish",
        2 => "publish-despite",
        3 => "fallback",
        4 => "drop",
        _ => "unknown",
    }
}

/// Stage `S` replayed from its step records (with the faults the tests
/// injected, as they were injected).
pub struct StageReplay<S: Stage> {
    stage: Option<S>,
    res: StageResim,
    records: Vec<StepRecord>,
    next: usize,
    calls: u64,
    stampers: [Stamper; 3],
    out: S::Outputs,
    input_faults: fault::InputReplay<S::Trigger>,
    /// Regenerated outputs replace recorded ones as the next stages' inputs.
    propagate: bool,
}

impl<S> StageReplay<S>
where
    S: Corruptible,
    S::Trigger: Recorded,
    S::Aux: AuxReplay,
    S::Outputs: OutputsReplay,
{
    /// Stage `S`, called `name` in the run, built from `ctx` and, with
    /// `start`, restored from its keyframe; `records` its step records.
    pub fn new(
        ctx: &StageContext,
        name: &str,
        records: Vec<StepRecord>,
        start: Option<&Keyframe>,
        propagate: bool,
    ) -> Self {
        let mut r = StageReplay {
            stage: None,
            res: StageResim::new(name),
            records,
            next: 0,
            calls: 0,
            stampers: [Stamper::default(); 3],
            out: S::Outputs::default(),
            input_faults: fault::InputReplay::default(),
            propagate,
        };
        r.res.from_tick = start.map(|k| k.header.tick);
        let mut stage = match S::build(ctx) {
            Ok(s) => s,
            Err(e) => {
                r.res
                    .mismatch(r.mismatch(0, "build", "built".into(), e.to_string()));
                return r;
            }
        };
        if let Some(kf) = start {
            match read_keyframe(kf, &mut stage) {
                Ok((_, out)) => r.out = out,
                Err(e) => {
                    let recorded = format!("a state of {} bytes", kf.len);
                    let m = r.mismatch(kf.header.tick, "keyframe", recorded, e.to_string());
                    r.res.mismatch(m);
                    return r;
                }
            }
            for (s, n) in r.stampers.iter_mut().zip(kf.out_seqs) {
                s.resume(n);
            }
            r.calls = kf.calls;
        }
        let calls = r.calls;
        r.records.retain(|s| s.header.seq > calls);
        r.stage = Some(stage);
        r
    }

    fn mismatch(&self, tick: u64, field: &str, recorded: String, replayed: String) -> Mismatch {
        Mismatch {
            stage: self.res.stage.clone(),
            tick,
            field: field.into(),
            recorded,
            replayed,
        }
    }

    /// Stops the replay at a mismatch it cannot go past.
    fn stop(&mut self, m: Mismatch) -> Advance {
        self.res.mismatch(m);
        self.stage = None;
        Advance::Done
    }

    /// The outcome of the call `rec` records, or what it waits for.
    fn call(&mut self, rec: &StepRecord, pool: &Pool) -> Result<Option<Outcome>, Lookup<()>> {
        let aux = S::Aux::lookup(&rec.aux, pool)?;
        let stage = self.stage.as_mut().expect("checked by advance");
        let out = &mut self.out;
        Ok(match StepCall::from_u32(rec.call) {
            Some(call @ (StepCall::Step | StepCall::Stale)) => {
                if rec.trigger.is_none() {
                    return Err(Lookup::Absent(rec.trigger));
                }
                let mut t: S::Trigger = get(&rec.trigger, pool)?;
                if call == StepCall::Step {
                    self.input_faults.reapply::<S>(rec.fault_injected, &mut t);
                    Some(stage.step(&t, &aux, out))
                } else {
                    Some(stage.on_stale(&t, out))
                }
            }
            Some(StepCall::Missing) => Some(stage.on_missing(&aux, out)),
            Some(StepCall::Stop) => stage.on_stop(out).map(Outcome::Publish),
            None => None,
        })
    }
}

impl<S> Participant for StageReplay<S>
where
    S: Corruptible,
    S::Trigger: Recorded,
    S::Aux: AuxReplay,
    S::Outputs: OutputsReplay,
{
    fn advance(&mut self, pool: &mut Pool, reference: Option<&Pool>) -> Advance {
        if self.stage.is_none() {
            return Advance::Done;
        }
        let Some(rec) = self.records.get(self.next).copied() else {
            return Advance::Done;
        };
        let tick = rec.header.tick;
        let expected = self.calls + 1;
        if rec.header.seq != expected {
            // The recorder lost records: the stage's state from here on
            // cannot be known.
            let field = format!("step record #{expected}");
            return self.stop(self.mismatch(tick, &field, "missing".into(), "needed".into()));
        }
        if StepCall::from_u32(rec.call).is_none() {
            let m = self.mismatch(tick, "call", rec.call.to_string(), "a known call".into());
            return self.stop(m);
        }
        let outcome = match self.call(&rec, pool) {
            Ok(o) => o,
            Err(Lookup::Absent(r)) => return Advance::Waiting(r),
            Err(Lookup::Ambiguous(r)) => {
                return self.stop(ambiguous_input(&self.res.stage, tick, &r));
            }
            Err(Lookup::Found(())) => unreachable!("a look-up error"),
        };
        self.next += 1;
        self.calls += 1;
        self.res.steps += 1;
        let code = outcome.as_ref().map_or(0, Outcome::code);
        if code != rec.outcome {
            let m = self.mismatch(
                tick,
                "outcome",
                outcome_name(rec.outcome).into(),
                outcome_name(code).into(),
            );
            self.res.mismatch(m);
        }
        if let Some(source) = outcome.and_then(|o| o.source()) {
            fault::reapply::<S>(rec.fault_injected, &mut self.out);
            self.out.stamp_all(&mut self.stampers, &source, 0);
            let (n, eq, m) = self.out.compare(reference.unwrap_or(pool), &self.res.stage);
            if let Some(m) = m {
                self.res.mismatch(m);
            }
            // What the recording does not hold is checked by its digest.
            let unrecorded = S::Outputs::COUNT - n;
            let digest_ok = rec.outputs_digest == 0 || self.out.digest() == rec.outputs_digest;
            if !digest_ok {
                let m = self.mismatch(
                    tick,
                    "outputs digest (the outputs themselves are not recorded: [record] outputs = \"decisions\"; record with \"all\" to see the field)",
                    format!("{:08x}", rec.outputs_digest),
                    format!("{:08x}", self.out.digest()),
                );
                self.res.mismatch(m);
            }
            self.res.outputs += S::Outputs::COUNT;
            self.res.equal += eq
                + if digest_ok && rec.outputs_digest != 0 {
                    unrecorded
                } else {
                    0
                };
            self.out.add_to(pool, self.propagate);
        }
        Advance::Stepped
    }

    fn result(&self) -> &StageResim {
        &self.res
    }

    fn result_mut(&mut self) -> &mut StageResim {
        &mut self.res
    }
}

/// The simulated plant: the model stepped with the recorded applied
/// commands, each frame checked (against the recorded frame, or the digest
/// its period recorded) and handed on to sensing, each applied command
/// checked against the valve command it came from.
pub struct PlantReplay {
    io: Option<SimIo>,
    res: StageResim,
    ticks: Vec<PlantTick>,
    next: usize,
    /// The recorded frames by tick (their headers always; their values
    /// when the plant's outputs are recorded).
    frames: HashMap<u64, SensorFrame>,
    /// The frames' values are recorded (not only their headers).
    frame_values: bool,
    /// Applied commands recorded by reference (their values are the valve
    /// stage's regenerated ones).
    applied_by_ref: bool,
    /// The frame of tick 0 is still to be produced.
    first: bool,
    /// A keyframe's frame, to hand on first: (its tick, the frame).
    restored: Option<(u64, SensorFrame)>,
    /// Every recorded header of tick 0: the clock offers frame 0 until the
    /// chain answers it, each offer a message of its own.
    offers: Vec<flowbound_messages::Header>,
}

impl PlantReplay {
    /// The plant built from `config` (restored from `start`, if any),
    /// replaying the clock's decisions of `inputs`. `decisions`: the
    /// recording keeps only the frames' headers and applied commands by
    /// reference.
    pub fn new(
        config: &Config,
        inputs: &Inputs,
        start: Option<&Keyframe>,
        decisions: bool,
    ) -> Self {
        let mut frames = HashMap::new();
        let mut offers = Vec::new();
        for f in inputs.frames.iter().filter(|f| !f.header.is_warmup()) {
            frames.entry(f.header.tick).or_insert(*f);
            if f.header.tick == 0 {
                offers.push(f.header);
            }
        }
        let mut r = PlantReplay {
            io: None,
            res: StageResim::new("plant"),
            ticks: inputs.plant_ticks(),
            next: 0,
            frames,
            frame_values: !decisions,
            applied_by_ref: decisions,
            first: start.is_none(),
            restored: None,
            offers,
        };
        r.res.from_tick = start.map(|k| k.header.tick);
        let mut io = match SimIo::new(config, &config.boom()) {
            Ok(io) => io,
            Err(e) => {
                r.res
                    .mismatch(r.mismatch(0, "build", "built".into(), e.to_string()));
                return r;
            }
        };
        if let Some(kf) = start {
            let mut rd = StateReader::new(kf.state_bytes());
            let restored = io
                .restore_state(&mut rd)
                .and_then(|()| rd.message::<SensorFrame>())
                .and_then(|f| rd.finish().map(|()| f));
            // The frame the keyframe's period produced: of the tick after it.
            let period = r.ticks.iter().find(|t| t.header.seq == kf.calls).copied();
            match (restored, period) {
                (Ok(f), Some(t)) => {
                    r.restored = Some((t.header.tick + 1 + t.skipped_periods, f));
                }
                (Ok(_), None) => {
                    let m = r.mismatch(
                        kf.header.tick,
                        "keyframe",
                        format!("plant tick #{}", kf.calls),
                        "not in the recording".into(),
                    );
                    r.res.mismatch(m);
                    return r;
                }
                (Err(e), _) => {
                    let m = r.mismatch(
                        kf.header.tick,
                        "keyframe",
                        format!("a state of {} bytes", kf.len),
                        e.to_string(),
                    );
                    r.res.mismatch(m);
                    return r;
                }
            }
            r.ticks.retain(|t| t.header.seq > kf.calls);
        }
        r.io = Some(io);
        r
    }

    fn mismatch(&self, tick: u64, field: &str, recorded: String, replayed: String) -> Mismatch {
        Mismatch {
            stage: "plant".into(),
            tick,
            field: field.into(),
            recorded,
            replayed,
        }
    }

    /// Checks the frame of `tick` (with the digest its period recorded,
    /// if any) and hands it on; `false` if the recording has no frame of
    /// that tick.
    fn frame(&mut self, tick: u64, mut frame: SensorFrame, digest: u32, pool: &mut Pool) -> bool {
        let Some(recorded) = self.frames.get(&tick).copied() else {
            return false;
        };
        self.res.outputs += 1;
        frame.header = recorded.header;
        let differs = if self.frame_values {
            frame_difference(&recorded, &frame)
        } else {
            None
        };
        let digest_ok = digest == 0 || digest_frame(&frame) == digest;
        match (differs, digest_ok) {
            (None, true) => self.res.equal += 1,
            (Some((field, a, b)), _) => {
                let m = self.mismatch(tick, &format!("sensor_frame.{field}"), a, b);
                self.res.mismatch(m);
            }
            (None, false) => {
                let m = self.mismatch(
                    tick,
                    "sensor frame digest (the frames' values are not recorded: [record] outputs = \"decisions\")",
                    format!("{digest:08x}"),
                    format!("{:08x}", digest_frame(&frame)),
                );
                self.res.mismatch(m);
            }
        }
        if !self.frame_values {
            pool.add(frame, true);
        }
        true
    }

    /// The command the clock applied in period `t`, or what it waits for.
    fn applied(&mut self, t: &PlantTick, pool: &Pool) -> Result<ValveCommand, InputRef> {
        let tick = t.header.tick;
        let by_ref =
            t.source == AppliedSource::Fresh as u32 || t.source == AppliedSource::Held as u32;
        if !by_ref {
            return Ok(t.applied);
        }
        let h = t.applied.header;
        let found = pool.by_seq::<ValveCommand>(h.seq, h.tick).copied();
        if self.applied_by_ref && t.source == AppliedSource::Fresh as u32 {
            // Recorded by reference: the valve stage's command it names.
            return found.ok_or(InputRef {
                seq: h.seq,
                tick: h.tick,
                published_ns: 0,
            });
        }
        match found {
            Some(v) if same(&t.applied, &v) => {}
            // A held command recorded whole, from before the keyframe a
            // decisions replay started at: nothing regenerated it.
            None if self.applied_by_ref => {}
            found => {
                let m = self.mismatch(
                    tick,
                    &format!(
                        "applied command (valve command #{} of tick {})",
                        h.seq, h.tick
                    ),
                    if found.is_some() {
                        "a different valve command".into()
                    } else {
                        "no such valve command".into()
                    },
                    "the applied one".into(),
                );
                self.res.mismatch(m);
            }
        }
        Ok(t.applied)
    }
}

impl Participant for PlantReplay {
    fn advance(&mut self, pool: &mut Pool, _: Option<&Pool>) -> Advance {
        if self.io.is_none() {
            return Advance::Done;
        }
        if self.first {
            self.first = false;
            let f = self.io.as_mut().expect("checked").first_frame(0);
            self.frame(0, f, 0, pool);
            if !self.frame_values {
                // The same frame, offered again (its values, each offer's header).
                for h in self.offers.iter().skip(1) {
                    pool.add(SensorFrame { header: *h, ..f }, true);
                }
            }
            return Advance::Stepped;
        }
        if let Some((tick, f)) = self.restored.take() {
            let digest = digest_frame(&f);
            self.frame(tick, f, digest, pool);
            return Advance::Stepped;
        }
        let Some(t) = self.ticks.get(self.next).copied() else {
            return Advance::Done;
        };
        let applied = match self.applied(&t, pool) {
            Ok(a) => a,
            Err(r) => return Advance::Waiting(r),
        };
        self.next += 1;
        self.res.steps += 1;
        let io = self.io.as_mut().expect("checked");
        if t.skipped_periods > 0 {
            io.skip_periods(&applied, t.skipped_periods);
        }
        let frame = io.next_frame(&applied, 0, &mut []);
        let next = t.header.tick + 1 + t.skipped_periods;
        // The stop can come between a period's end and its frame's publication.
        if !self.frame(next, frame, t.frame_digest, pool) && self.next < self.ticks.len() {
            let m = self.mismatch(next, "sensor_frame", "nothing".into(), "a frame".into());
            self.res.mismatch(m);
        }
        Advance::Stepped
    }

    fn result(&self) -> &StageResim {
        &self.res
    }

    fn result_mut(&mut self) -> &mut StageResim {
        &mut self.res
    }
}

/// The first differing field of two sensor frames, or `None`. The header's
/// times and sequence number are the host's (a frame is stamped when it is
/// published, and frame 0 is offered until the chain answers).
fn frame_difference(a: &SensorFrame, b: &SensorFrame) -> Option<(String, String, String)> {
    let mut b = *b;
    b.header = a.header;
    (a.as_bytes() != b.as_bytes()).then(|| first_difference(a, &b))
}
