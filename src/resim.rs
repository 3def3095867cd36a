//! `flowbound resim`: replays a recorded run through the same stage code and
//! compares every output with the recording, bit for bit.
//!
//! A run depends on two kinds of things: its configuration, and what the host
//! decided while it ran — which sensor frames arrived, which input each stage
//! call saw (or that its trigger was missing or stale), which command the
//! clock applied, which periods it skipped after a stall. The recorder keeps
//! all of the second kind on the raw channels of `run.mcap`
//! ([`flowbound_record::raw`]): every message of every topic as its bytes,
//! one [`StepRecord`] per stage call and one [`PlantTick`] per period.
//!
//! Replay rebuilds each built-in stage from the configuration and calls it
//! exactly as the runtime did, with the very messages it saw; for a
//! simulated plant, the plant model is stepped with the recorded applied
//! commands. Every output is stamped as the runtime stamps it and compared
//! with the recorded message of the same sequence number (everything but
//! the publication time, which is the host's). So any run — any deployment,
//! with misses, stalls, extra stages, live and remote limits — replays
//! exactly, and a replay through another configuration (`--config`) shows
//! where that configuration would have decided differently on the same
//! inputs.
//!
//! Extra stages (`[[stack.stage]]`) are not replayed: their outputs (e.g. a
//! live `SupplyLimit`) are inputs here, like the sensor frames.

mod keyframes;

pub use keyframes::{Start, parse_time};

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::path::{Path, PathBuf};

use flowbound_chain::plant_io::SimIo;
use flowbound_flow::FlowStage;
use flowbound_ik::IkStage;
use flowbound_messages::{
    AppliedSource, FlowDiagnostics, InputRef, JointState, Keyframe, MAX_AUX, OperatorDemand,
    PathProgress, PlantTick, Raw, SensorFrame, StepCall, StepRecord, SupplyLimit, Topic,
    ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Config, ConfigError};
use flowbound_model::document::Document;
use flowbound_record::channels::RunMeta;
use flowbound_record::json::{self, JsonValue};
use flowbound_record::mcap_in::{self, Damage, ReadError};
use flowbound_record::proto;
use flowbound_record::raw::{KEYFRAME_TOPIC, KEYFRAME_TYPE, RAW_ENCODING, RAW_TOPICS, RawMessage};
use flowbound_runtime::config::StackConfig;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_sensing::SensingStage;
use flowbound_stage::fault::{self, Corruptible};
use flowbound_stage::state::{StateReader, read_keyframe};
use flowbound_stage::{Outcome, Stage, StageContext, StampAll, Stamper};
use flowbound_valve::ValveStage;

/// A recording that cannot be replayed (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    /// The file cannot be read at all (missing, or not MCAP).
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The file is cut or damaged: a replay of part of a run would report
    /// the rest as missing, so it is refused.
    #[error("{0}")]
    Damaged(Damage),
    /// No flowbound run metadata.
    #[error("{path}: no `{}` metadata: not a flowbound recording", RunMeta::NAME)]
    NoMeta {
        /// The file.
        path: PathBuf,
    },
    /// No raw or protobuf topic channels, or no step records on them:
    /// recorded before resim existed, or by `simulate`.
    #[error(
        "{path}: no raw channels ({RAW_ENCODING}) and no protobuf topic channels with step records: this recording does not hold the run's inputs (recorded by `simulate`, or by a flowbound without resim)"
    )]
    NoInputs {
        /// The file.
        path: PathBuf,
    },
    /// The run's first segments were deleted (`[record] keep = "latest"`)
    /// and what is left holds no keyframe to start from.
    #[error(
        "{path}: the run's first recording segment is gone (deleted to keep the latest [record] max_mb; the oldest left is {first}) and what is left holds no keyframe (recorded by a flowbound without them): resim cannot start it; record with [record] keep = \"first\" to keep the start"
    )]
    StartGone {
        /// The recording.
        path: PathBuf,
        /// The oldest segment left.
        first: PathBuf,
    },
    /// A segment in the middle of the recording is missing.
    #[error("{path}: recording segment {segment} is missing: resim needs every segment of the run")]
    SegmentMissing {
        /// The run folder.
        path: PathBuf,
        /// The missing segment's number.
        segment: u32,
    },
    /// A raw channel of another type or size.
    #[error("{path}: channel {topic}: {problem}")]
    Foreign {
        /// The file.
        path: PathBuf,
        /// The channel.
        topic: String,
        /// What is wrong.
        problem: String,
    },
    /// The configuration (recorded or `--config`) does not load.
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// A stage or the plant cannot be built from the configuration.
    #[error("{0}")]
    Build(String),
    /// No keyframe of a stage at or after the time asked for.
    #[error(
        "{path}: no keyframe of {stage} at or after {wanted_s:.3} s to start from (the recording holds {held}; [record] keyframe_s sets how often they are written)"
    )]
    NoKeyframe {
        /// The recording.
        path: PathBuf,
        /// The stage.
        stage: String,
        /// The time asked for (or the first whole one), s of the path.
        wanted_s: f64,
        /// What the recording holds of that stage's keyframes.
        held: String,
    },
    /// A keyframe that cannot be read.
    #[error("{path}: the keyframe of {stage} at tick {tick}: {problem}")]
    BadKeyframe {
        /// The recording.
        path: PathBuf,
        /// The stage.
        stage: String,
        /// Its tick.
        tick: u64,
        /// What is wrong.
        problem: String,
    },
    /// `--stage` names no stage of the recording.
    #[error("--stage {0}: no such stage in the recording (stages: {1})")]
    NoStage(String, String),
}

/// Everything a recording holds for replay, by topic.
#[derive(Debug, Default, Clone)]
pub struct Inputs {
    /// The run's metadata.
    pub meta: Option<RunMeta>,
    /// Sensor frames, in recording order.
    pub frames: Vec<SensorFrame>,
    /// Joint states.
    pub states: Vec<JointState>,
    /// Velocity demands.
    pub demands: Vec<VelocityDemand>,
    /// Path progress.
    pub progress: Vec<PathProgress>,
    /// Velocity commands.
    pub commands: Vec<VelocityCommand>,
    /// Flow diagnostics.
    pub diagnostics: Vec<FlowDiagnostics>,
    /// Live supply limits.
    pub supplies: Vec<SupplyLimit>,
    /// Valve commands, valid or not.
    pub valves: Vec<ValveCommand>,
    /// Stage calls, every stage.
    pub steps: Vec<StepRecord>,
    /// The clock's decisions, per period.
    pub ticks: Vec<PlantTick>,
    /// The operator's demands (operator mode), per tick.
    pub operators: Vec<OperatorDemand>,
    /// Every stage's keyframes, and the simulated plant's.
    pub keyframes: Vec<Keyframe>,
    /// The oldest segment left, when the ring deleted the run's first.
    pub start_gone: Option<PathBuf>,
}

/// The recording of `target`: a run folder (its `run.mcap`) or a `.mcap` file.
pub fn recording_file(target: &Path) -> PathBuf {
    if target.is_dir() {
        target.join("run.mcap")
    } else {
        target.to_path_buf()
    }
}

/// The index in [`proto::TOPICS`] of a protobuf topic channel.
fn proto_channel(ch: &flowbound_record::live::LiveChannel) -> Option<usize> {
    (ch.encoding == proto::ENCODING)
        .then(|| proto::TOPICS.iter().position(|(t, _)| *t == ch.topic))
        .flatten()
}

/// The index in [`RAW_TOPICS`] of a raw channel, or what is wrong with it.
fn raw_channel(ch: &flowbound_record::live::LiveChannel) -> Result<usize, String> {
    let k = RAW_TOPICS
        .iter()
        .position(|(t, _, _)| *t == ch.topic)
        .ok_or_else(|| "not a raw channel of this flowbound".to_string())?;
    if ch.schema_name != RAW_TOPICS[k].1 {
        return Err(format!(
            "type {} where this flowbound reads {}",
            ch.schema_name, RAW_TOPICS[k].1
        ));
    }
    Ok(k)
}

impl Inputs {
    /// Reads the run's messages from `target` (a run folder or `.mcap`):
    /// the topic channels of a protobuf recording, or the raw channels of a
    /// JSON one.
    pub fn load(target: &Path) -> Result<Inputs, ResimError> {
        let path = recording_file(target);
        let found = mcap_in::run_files(target);
        if let Some(n) = found.gap {
            return Err(ResimError::SegmentMissing { path, segment: n });
        }
        let mut inputs = Inputs::default();
        let mut input_channels = 0;
        for file in &found.files {
            input_channels += inputs.load_segment(file)?;
        }
        if found.missing_leading > 0 {
            let first = found.files.first().cloned().unwrap_or_default();
            if inputs.keyframes.is_empty() {
                return Err(ResimError::StartGone { path, first });
            }
            inputs.start_gone = Some(first);
        }
        // `simulate` writes the topics but no run's inputs.
        if input_channels == 0 || (inputs.steps.is_empty() && inputs.ticks.is_empty()) {
            return Err(ResimError::NoInputs { path });
        }
        Ok(inputs)
    }

    /// Adds the messages of one segment (a whole file); returns its input
    /// channels.
    fn load_segment(&mut self, path: &Path) -> Result<usize, ResimError> {
        let path = path.to_path_buf();
        // Only those channels, decoded straight from the chunks.
        let mut problem: Option<(String, String)> = None;
        let inputs = self;
        let rec = mcap_in::visit(
            &path,
            &|c| c.encoding == RAW_ENCODING || proto_channel(c).is_some(),
            &mut |_, c, _, data| {
                if problem.is_some() {
                    return;
                }
                if c.topic == KEYFRAME_TOPIC {
                    match Keyframe::from_bytes(data) {
                        Some(k) => inputs.keyframes.push(k),
                        None => {
                            problem = Some((
                                c.topic.clone(),
                                format!(
                                    "a message of {} bytes where {KEYFRAME_TYPE} holds {}",
                                    data.len(),
                                    size_of::<Keyframe>()
                                ),
                            ))
                        }
                    }
                    return;
                }
                if let Some(k) = proto_channel(c) {
                    let decoded = proto::decode_topic_message(k, &c.schema_name, data, &mut |m| {
                        inputs.push(m)
                    });
                    if let Err(e) = decoded {
                        problem = Some((c.topic.clone(), e.to_string()));
                    }
                    return;
                }
                match raw_channel(c) {
                    Err(p) => problem = Some((c.topic.clone(), p)),
                    Ok(k) => match RawMessage::decode(k, data) {
                        Some(m) => inputs.push(m),
                        None => {
                            problem = Some((
                                c.topic.clone(),
                                format!(
                                    "a message of {} bytes where {} holds {}",
                                    data.len(),
                                    RAW_TOPICS[k].1,
                                    RAW_TOPICS[k].2
                                ),
                            ))
                        }
                    },
                }
            },
        )?;
        if let Some(d) = rec.damage {
            return Err(ResimError::Damaged(d));
        }
        let meta = rec
            .meta
            .clone()
            .ok_or_else(|| ResimError::NoMeta { path: path.clone() })?;
        inputs.meta.get_or_insert(meta);
        let mut input_channels = 0;
        for (id, ch) in &rec.channels {
            if ch.topic == KEYFRAME_TOPIC {
                if ch.schema_name != KEYFRAME_TYPE {
                    problem.get_or_insert((
                        ch.topic.clone(),
                        format!(
                            "type {} where this flowbound reads {KEYFRAME_TYPE}",
                            ch.schema_name
                        ),
                    ));
                }
            } else if ch.encoding == RAW_ENCODING {
                input_channels += 1;
                if let Err(p) = raw_channel(ch) {
                    problem.get_or_insert((ch.topic.clone(), p));
                }
            } else if let Some(k) = proto_channel(ch) {
                // Field numbers decode any version; the type says whether
                // the fields mean what this flowbound's do.
                input_channels += 1;
                let written = rec.channel_types.get(id).map(String::as_str);
                if written != Some(RAW_TOPICS[k].1) {
                    problem.get_or_insert((
                        ch.topic.clone(),
                        format!(
                            "written from {} where this flowbound reads {}",
                            written.unwrap_or("an unnamed type"),
                            RAW_TOPICS[k].1
                        ),
                    ));
                }
            }
        }
        if let Some((topic, problem)) = problem {
            return Err(ResimError::Foreign {
                path,
                topic,
                problem,
            });
        }
        Ok(input_channels)
    }

    fn push(&mut self, m: RawMessage) {
        match m {
            RawMessage::Frame(m) => self.frames.push(m),
            RawMessage::State(m) => self.states.push(m),
            RawMessage::Demand(m) => self.demands.push(m),
            RawMessage::Progress(m) => self.progress.push(m),
            RawMessage::Command(m) => self.commands.push(m),
            RawMessage::Diagnostics(m) => self.diagnostics.push(m),
            RawMessage::Supply(m) => self.supplies.push(m),
            RawMessage::Valve(m) => self.valves.push(m),
            RawMessage::Step(m) => self.steps.push(m),
            RawMessage::Tick(m) => self.ticks.push(m),
            RawMessage::Operator(m) => self.operators.push(m),
        }
    }

    /// The step records of `stage`, in call order.
    pub fn steps_of(&self, stage: &str) -> Vec<StepRecord> {
        let name = StepRecord::name_field(stage);
        let mut v: Vec<StepRecord> = self
            .steps
            .iter()
            .filter(|s| s.stage == name)
            .copied()
            .collect();
        v.sort_by_key(|s| s.header.seq);
        v
    }

    /// The names of the stages that recorded steps, in first-seen order.
    pub fn stage_names(&self) -> Vec<String> {
        let mut fields = Vec::new();
        for s in &self.steps {
            if !fields.contains(&s.stage) {
                fields.push(s.stage);
            }
        }
        fields
            .iter()
            .map(|f| {
                StepRecord {
                    stage: *f,
                    ..Default::default()
                }
                .stage_name()
                .to_string()
            })
            .collect()
    }

    /// The clock's decisions in order.
    pub fn plant_ticks(&self) -> Vec<PlantTick> {
        let mut v = self.ticks.clone();
        v.sort_by_key(|t| t.header.seq);
        v
    }
}

/// A recorded message type, found by reference (inputs) or by sequence
/// number and tick (outputs).
pub trait Recorded: Topic + Raw + JsonValue {
    /// The messages of this type.
    fn all(inputs: &Inputs) -> &[Self];
    /// Its index.
    fn index<'a, 'b>(ix: &'b Index<'a>) -> &'b TopicIndex<'a, Self>;
    /// Adds a message (a keyframe's auxiliary slot) to the inputs.
    fn push_to(self, inputs: &mut Inputs);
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

/// One topic's messages by reference and by (seq, tick), borrowed from
/// the [`Inputs`] (a shift's recording holds millions of them).
#[derive(Debug)]
pub struct TopicIndex<'a, T> {
    by_ref: KeyMap<InputRef, &'a T>,
    by_seq: KeyMap<(u64, u64), &'a T>,
}

impl<'a, T: Recorded> TopicIndex<'a, T> {
    fn new(inputs: &'a Inputs) -> Self {
        let n = T::all(inputs).len();
        let mut by_ref = KeyMap::with_capacity_and_hasher(n, Default::default());
        let mut by_seq = KeyMap::with_capacity_and_hasher(n, Default::default());
        for m in T::all(inputs) {
            by_ref.insert(InputRef::of(m.header()), m);
            by_seq.entry((m.header().seq, m.header().tick)).or_insert(m);
        }
        TopicIndex { by_ref, by_seq }
    }
}

macro_rules! recorded {
    ($($t:ty => $field:ident),* $(,)?) => {
        /// Every topic's index.
        #[derive(Debug)]
        pub struct Index<'a> { $($field: TopicIndex<'a, $t>,)* }
        impl<'a> Index<'a> {
            /// Indexes `inputs`.
            pub fn new(inputs: &'a Inputs) -> Self {
                Index { $($field: TopicIndex::new(inputs),)* }
            }
        }
        $(impl Recorded for $t {
            fn all(inputs: &Inputs) -> &[Self] { &inputs.$field }
            fn index<'a, 'b>(ix: &'b Index<'a>) -> &'b TopicIndex<'a, Self> { &ix.$field }
            fn push_to(self, inputs: &mut Inputs) { inputs.$field.push(self) }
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

/// Where a replay first departs from the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// The stage (or `plant`).
    pub stage: String,
    /// The tick.
    pub tick: u64,
    /// The field (dotted path), or what is missing.
    pub field: String,
    /// The recorded value.
    pub recorded: String,
    /// The replayed value.
    pub replayed: String,
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} tick {}: {}: recorded {}, replayed {}",
            self.stage, self.tick, self.field, self.recorded, self.replayed
        )
    }
}

/// The replay of one stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StageResim {
    /// The stage.
    pub stage: String,
    /// Calls (or, for the plant, periods) replayed.
    pub steps: u64,
    /// Outputs compared.
    pub outputs: u64,
    /// Outputs equal, bit for bit.
    pub equal: u64,
    /// The first departure, if any.
    pub first_mismatch: Option<Mismatch>,
    /// Not replayed (an extra stage): why.
    pub skipped: Option<String>,
    /// Replayed from its keyframe of this tick (not from the run's start).
    pub from_tick: Option<u64>,
}

impl StageResim {
    fn new(stage: &str) -> Self {
        StageResim {
            stage: stage.to_string(),
            steps: 0,
            outputs: 0,
            equal: 0,
            first_mismatch: None,
            skipped: None,
            from_tick: None,
        }
    }

    fn mismatch(&mut self, m: Mismatch) {
        self.first_mismatch.get_or_insert(m);
    }

    /// Every output equal and nothing missing.
    pub fn is_equal(&self) -> bool {
        self.first_mismatch.is_none()
    }
}

/// The latest-value inputs of a stage, looked up from a step record.
pub trait AuxReplay: Sized {
    /// The tuple the call saw, or the reference that is not in the recording.
    fn lookup(refs: &[InputRef; MAX_AUX], ix: &Index) -> Result<Self, InputRef>;
    /// Adds the slots' messages (a keyframe's) to `inputs`, where later
    /// calls look them up: the message in a slot may be older than the
    /// recording left by the ring.
    fn push_to(self, inputs: &mut Inputs);
}

fn find<T: Recorded>(r: &InputRef, ix: &Index) -> Result<T, InputRef> {
    if r.is_none() {
        return Ok(T::default());
    }
    T::index(ix).by_ref.get(r).map(|m| **m).ok_or(*r)
}

impl AuxReplay for () {
    fn lookup(_: &[InputRef; MAX_AUX], _: &Index) -> Result<Self, InputRef> {
        Ok(())
    }
    fn push_to(self, _: &mut Inputs) {}
}

impl<A: Recorded> AuxReplay for (A,) {
    fn lookup(refs: &[InputRef; MAX_AUX], ix: &Index) -> Result<Self, InputRef> {
        Ok((find(&refs[0], ix)?,))
    }
    fn push_to(self, inputs: &mut Inputs) {
        push_slot(self.0, inputs);
    }
}

impl<A: Recorded, B: Recorded> AuxReplay for (A, B) {
    fn lookup(refs: &[InputRef; MAX_AUX], ix: &Index) -> Result<Self, InputRef> {
        Ok((find(&refs[0], ix)?, find(&refs[1], ix)?))
    }
    fn push_to(self, inputs: &mut Inputs) {
        push_slot(self.0, inputs);
        push_slot(self.1, inputs);
    }
}

/// A slot's message, unless the slot is empty (never written).
fn push_slot<T: Recorded>(m: T, inputs: &mut Inputs) {
    if m.header().seq != 0 {
        m.push_to(inputs);
    }
}

/// A stage's outputs, compared with the recording.
pub trait OutputsReplay: StampAll {
    /// Compares each replayed message with the recorded one of the same
    /// sequence number and tick: `(compared, equal, first mismatch)`.
    fn compare(&self, ix: &Index, stage: &str) -> (u64, u64, Option<Mismatch>);
}

/// Compares one replayed output with its recording (all but the publication time).
fn compare_one<T: Recorded>(replayed: &T, ix: &Index, stage: &str) -> Result<(), Mismatch> {
    let h = *replayed.header();
    let Some(&recorded) = T::index(ix).by_seq.get(&(h.seq, h.tick)) else {
        return Err(Mismatch {
            stage: stage.to_string(),
            tick: h.tick,
            field: format!("{} #{}", T::SERVICE, h.seq),
            recorded: "nothing".into(),
            replayed: "a message".into(),
        });
    };
    let mut r = *replayed;
    r.header_mut().published_ns = recorded.header().published_ns;
    if r.as_bytes() == recorded.as_bytes() {
        return Ok(());
    }
    let (field, a, b) = first_difference(recorded, &r);
    Err(Mismatch {
        stage: stage.to_string(),
        tick: h.tick,
        field: format!("{}.{field}", T::SERVICE.trim_start_matches("flowbound/")),
        recorded: a,
        replayed: b,
    })
}

/// The first field (dotted path) where two messages' JSON forms differ,
/// with both values. The recorded struct fields come before the derived
/// viewer fields (`*_lpm`).
fn first_difference<T: JsonValue>(a: &T, b: &T) -> (String, String, String) {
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

fn tally<T: Recorded>(m: &T, ix: &Index, stage: &str, acc: &mut (u64, u64, Option<Mismatch>)) {
    acc.0 += 1;
    match compare_one(m, ix, stage) {
        Ok(()) => acc.1 += 1,
        Err(e) => {
            acc.2.get_or_insert(e);
        }
    }
}

impl<A: Recorded> OutputsReplay for (A,) {
    fn compare(&self, ix: &Index, stage: &str) -> (u64, u64, Option<Mismatch>) {
        let mut acc = (0, 0, None);
        tally(&self.0, ix, stage, &mut acc);
        acc
    }
}

impl<A: Recorded, B: Recorded, C: Recorded> OutputsReplay for (A, B, C) {
    fn compare(&self, ix: &Index, stage: &str) -> (u64, u64, Option<Mismatch>) {
        let mut acc = (0, 0, None);
        tally(&self.0, ix, stage, &mut acc);
        tally(&self.1, ix, stage, &mut acc);
        tally(&self.2, ix, stage, &mut acc);
        acc
    }
}

/// A trigger message, looked up by reference.
fn trigger<S: Stage>(r: &StepRecord, ix: &Index) -> Result<S::Trigger, InputRef>
where
    S::Trigger: Recorded,
{
    if r.trigger.is_none() {
        return Err(r.trigger);
    }
    find(&r.trigger, ix)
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

/// Replays stage `S`, called `name` in the run, from its step records
/// (with the faults the tests injected, as they were injected).
pub fn replay_stage<S>(
    ctx: &StageContext,
    name: &str,
    (ix, inputs): (&Index, &Inputs),
    start: Option<&Keyframe>,
) -> StageResim
where
    S: Corruptible,
    S::Trigger: Recorded,
    S::Aux: AuxReplay,
    S::Outputs: OutputsReplay,
{
    let mut res = StageResim::new(name);
    res.from_tick = start.map(|k| k.header.tick);
    let mut stage = match S::build(ctx) {
        Ok(s) => s,
        Err(e) => {
            res.mismatch(Mismatch {
                stage: name.into(),
                tick: 0,
                field: "build".into(),
                recorded: "built".into(),
                replayed: e.to_string(),
            });
            return res;
        }
    };
    let mut stampers = [Stamper::default(); 3];
    let mut out = S::Outputs::default();
    let mut calls = 0;
    if let Some(kf) = start {
        match read_keyframe(kf, &mut stage) {
            Ok((_, restored)) => out = restored,
            Err(e) => {
                res.mismatch(Mismatch {
                    stage: name.into(),
                    tick: kf.header.tick,
                    field: "keyframe".into(),
                    recorded: format!("a state of {} bytes", kf.len),
                    replayed: e.to_string(),
                });
                return res;
            }
        }
        for (s, n) in stampers.iter_mut().zip(kf.out_seqs) {
            s.resume(n);
        }
        calls = kf.calls;
    }
    let mut input_faults = fault::InputReplay::default();
    let records = inputs.steps_of(name).into_iter();
    for (expected_seq, rec) in (calls + 1..).zip(records.skip_while(|r| r.header.seq <= calls)) {
        let tick = rec.header.tick;
        if rec.header.seq != expected_seq {
            // The recorder lost records: the stage's state from here on
            // cannot be known.
            res.mismatch(Mismatch {
                stage: name.into(),
                tick,
                field: format!("step record #{expected_seq}"),
                recorded: "missing".into(),
                replayed: "needed".into(),
            });
            break;
        }
        res.steps += 1;
        let aux = match S::Aux::lookup(&rec.aux, ix) {
            Ok(a) => a,
            Err(r) => {
                res.mismatch(missing_input(name, tick, &r));
                break;
            }
        };
        let call = StepCall::from_u32(rec.call);
        let outcome = match call {
            Some(StepCall::Step) | Some(StepCall::Stale) => match trigger::<S>(&rec, ix) {
                Ok(mut t) if call == Some(StepCall::Step) => {
                    input_faults.reapply::<S>(rec.fault_injected, &mut t);
                    Some(stage.step(&t, &aux, &mut out))
                }
                Ok(t) => Some(stage.on_stale(&t, &mut out)),
                Err(r) => {
                    res.mismatch(missing_input(name, tick, &r));
                    break;
                }
            },
            Some(StepCall::Missing) => Some(stage.on_missing(&aux, &mut out)),
            Some(StepCall::Stop) => stage.on_stop(&mut out).map(Outcome::Publish),
            None => {
                res.mismatch(Mismatch {
                    stage: name.into(),
                    tick,
                    field: "call".into(),
                    recorded: rec.call.to_string(),
                    replayed: "a known call".into(),
                });
                break;
            }
        };
        let code = outcome.as_ref().map_or(0, Outcome::code);
        if code != rec.outcome {
            res.mismatch(Mismatch {
                stage: name.into(),
                tick,
                field: "outcome".into(),
                recorded: outcome_name(rec.outcome).into(),
                replayed: outcome_name(code).into(),
            });
        }
        if let Some(source) = outcome.and_then(|o| o.source()) {
            fault::reapply::<S>(rec.fault_injected, &mut out);
            out.stamp_all(&mut stampers, &source, 0);
            let (n, eq, m) = out.compare(ix, name);
            res.outputs += n;
            res.equal += eq;
            if let Some(m) = m {
                res.mismatch(m);
            }
        }
    }
    res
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

/// Replays the simulated plant: the model stepped with the recorded applied
/// commands, each frame compared with the recorded one of its tick, and each
/// applied command checked against the valve command it came from.
pub fn replay_plant(
    config: &Config,
    (inputs, ix): (&Inputs, &Index),
    start: Option<&Keyframe>,
) -> StageResim {
    let mut res = StageResim::new("plant");
    res.from_tick = start.map(|k| k.header.tick);
    let boom = config.boom();
    let mut io = match SimIo::new(config, &boom) {
        Ok(io) => io,
        Err(e) => {
            res.mismatch(Mismatch {
                stage: "plant".into(),
                tick: 0,
                field: "build".into(),
                recorded: "built".into(),
                replayed: e.to_string(),
            });
            return res;
        }
    };
    let mut frames: HashMap<u64, SensorFrame> = HashMap::new();
    for f in &inputs.frames {
        frames.entry(f.header.tick).or_insert(*f);
    }
    let valves_by_tick: HashMap<(u64, u64), ValveCommand> = ix
        .valves
        .by_ref
        .values()
        .map(|v| ((v.header.tick, v.header.seq), **v))
        .collect();
    let check = |res: &mut StageResim, tick: u64, replayed: &SensorFrame| {
        let Some(recorded) = frames.get(&tick) else {
            return false;
        };
        res.outputs += 1;
        match frame_difference(recorded, replayed) {
            None => res.equal += 1,
            Some((field, a, b)) => res.mismatch(Mismatch {
                stage: "plant".into(),
                tick,
                field: format!("sensor_frame.{field}"),
                recorded: a,
                replayed: b,
            }),
        }
        true
    };
    let mut calls = 0;
    match start {
        None => {
            let first = io.first_frame(0);
            check(&mut res, 0, &first);
        }
        Some(kf) => {
            let mut r = StateReader::new(kf.state_bytes());
            if let Err(e) = io.restore_state(&mut r).and_then(|()| r.finish()) {
                res.mismatch(Mismatch {
                    stage: "plant".into(),
                    tick: kf.header.tick,
                    field: "keyframe".into(),
                    recorded: format!("a state of {} bytes", kf.len),
                    replayed: e.to_string(),
                });
                return res;
            }
            calls = kf.calls;
        }
    }
    let ticks: Vec<PlantTick> = inputs
        .plant_ticks()
        .into_iter()
        .skip_while(|t| t.header.seq <= calls)
        .collect();
    for (i, t) in ticks.iter().enumerate() {
        res.steps += 1;
        let tick = t.header.tick;
        let fresh_or_held =
            t.source == AppliedSource::Fresh as u32 || t.source == AppliedSource::Held as u32;
        if fresh_or_held {
            let h = t.applied.header;
            match valves_by_tick.get(&(h.tick, h.seq)) {
                Some(v) if v.as_bytes() == t.applied.as_bytes() => {}
                found => res.mismatch(Mismatch {
                    stage: "plant".into(),
                    tick,
                    field: format!(
                        "applied command (valve command #{} of tick {})",
                        h.seq, h.tick
                    ),
                    recorded: if found.is_some() {
                        "a different valve command".into()
                    } else {
                        "no such valve command".into()
                    },
                    replayed: "the applied one".into(),
                }),
            }
        }
        if t.skipped_periods > 0 {
            io.skip_periods(&t.applied, t.skipped_periods);
        }
        let frame = io.next_frame(&t.applied, 0, &mut []);
        let next = tick + 1 + t.skipped_periods;
        // The stop can come between a period's end and its frame's publication.
        if !check(&mut res, next, &frame) && i + 1 < ticks.len() {
            res.mismatch(Mismatch {
                stage: "plant".into(),
                tick: next,
                field: "sensor_frame".into(),
                recorded: "nothing".into(),
                replayed: "a frame".into(),
            });
        }
    }
    res
}

/// The first differing field of two sensor frames, or `None`. The header's
/// times and sequence number are the host's (a frame is stamped when it is
/// published, and frame 0 is offered until the chain answers).
fn frame_difference(a: &SensorFrame, b: &SensorFrame) -> Option<(String, String, String)> {
    let mut b = *b;
    b.header = a.header;
    (a.as_bytes() != b.as_bytes()).then(|| first_difference(a, &b))
}

/// What to replay.
#[derive(Debug, Clone, Default)]
pub struct ResimOptions {
    /// Another configuration to replay through (what-if); `None`: the
    /// recorded one.
    pub config: Option<PathBuf>,
    /// Only this stage (`plant`, `sensing`, `ik`, `flow`, `valve`).
    pub stage: Option<String>,
    /// Start from each stage's first keyframe at or after this time, s of
    /// the path (`--from`).
    pub from_s: Option<f64>,
}

/// The replay of a run.
#[derive(Debug, Clone)]
pub struct Resim {
    /// The recording.
    pub file: PathBuf,
    /// Its metadata.
    pub meta: RunMeta,
    /// Replayed through another configuration.
    pub what_if: Option<PathBuf>,
    /// One entry per stage, plant first.
    pub stages: Vec<StageResim>,
    /// Where the replay started, when not at the run's start.
    pub start: Option<Start>,
    /// The oldest segment left, when the ring deleted the run's first.
    pub gone: Option<PathBuf>,
    /// The control period, s.
    pub dt_s: f64,
}

impl Resim {
    /// Every replayed stage equal.
    pub fn is_equal(&self) -> bool {
        self.stages.iter().all(StageResim::is_equal)
    }

    /// The table `flowbound resim` prints.
    pub fn table(&self) -> String {
        let mut s = format!(
            "resim {} ({} deployment, {}, plant {}{})\n",
            self.file.display(),
            self.meta.deployment,
            self.meta.mode,
            self.meta.plant,
            match &self.what_if {
                Some(p) => format!(", through {}", p.display()),
                None => String::new(),
            }
        );
        if let Some(start) = &self.start {
            s.push_str(&format!(
                "from the keyframes at or after {:.3} s (tick {}){}: every stage from its own, the first at tick {}\n",
                start.wanted_tick as f64 * self.dt_s,
                start.wanted_tick,
                match &self.gone {
                    Some(first) => format!(
                        ", the first whole second of what the ring left (it starts at {})",
                        first.display()
                    ),
                    None => String::new(),
                },
                start.first_tick()
            ));
        }
        s.push_str(&format!(
            "{:<16} {:>9} {:>21}  first mismatch\n",
            "stage", "steps", "outputs equal"
        ));
        for st in &self.stages {
            if let Some(why) = &st.skipped {
                s.push_str(&format!(
                    "{:<16} {:>9} {:>21}  not replayed: {why}\n",
                    st.stage, st.steps, "-"
                ));
                continue;
            }
            s.push_str(&format!(
                "{:<16} {:>9} {:>21}  {}\n",
                st.stage,
                st.steps,
                format!("{}/{}", st.equal, st.outputs),
                match &st.first_mismatch {
                    None => "-".to_string(),
                    Some(m) => m.to_string(),
                }
            ));
        }
        s.push_str(if self.is_equal() {
            "every replayed output equals the recording, bit for bit\n"
        } else if self.what_if.is_some() {
            "the outputs diverge from the recording (first mismatch per stage above)\n"
        } else {
            "MISMATCH: the replay departs from the recording (first mismatch per stage above)\n"
        });
        s
    }
}

/// The built-in stages, in chain order.
pub const BUILT_IN: [&str; 4] = ["sensing", "ik", "flow", "valve"];

/// Replays the run recorded at `target`.
pub fn resim(target: &Path, opts: &ResimOptions) -> Result<Resim, ResimError> {
    let file = recording_file(target);
    let mut inputs = Inputs::load(target)?;
    let meta = inputs.meta.clone().expect("load checks the metadata");
    let doc = match &opts.config {
        Some(p) => Document::read(p)?,
        None => Document::parse(&meta.config_toml, &file.display().to_string())?,
    };
    let config = Config::from_document(&doc)?;
    // The valve stage's reset follows the run's `[stack]` watchdog.
    let command_timeout_periods = doc.take::<StackConfig>()?.command_timeout_periods;
    let names = inputs.stage_names();
    let plant_sim = meta.plant == "sim";
    if let Some(want) = &opts.stage {
        let known = want == "plant" || names.iter().any(|n| n == want);
        if !known {
            let mut all = vec!["plant".to_string()];
            all.extend(names.iter().cloned());
            return Err(ResimError::NoStage(want.clone(), all.join(", ")));
        }
    }
    let wanted = |n: &str| opts.stage.as_deref().is_none_or(|w| w == n);
    let mut ctx = StageContext::new(config.clone());
    ctx.unscaled = meta.mode == "unscaled";
    ctx.command_timeout_periods = command_timeout_periods;
    let replayed: Vec<String> = (plant_sim.then(|| "plant".to_string()).into_iter())
        .chain(BUILT_IN.iter().map(|n| n.to_string()))
        .filter(|n| wanted(n) && (n == "plant" || names.contains(n)))
        .collect();
    let dt_s = config.boom().dt_s;
    let start = keyframes::choose(&file, &inputs, opts.from_s, dt_s, &replayed)?;
    if let Some(start) = &start {
        seed_slots(&ctx, start, &mut inputs, &file)?;
    }
    let ix = Index::new(&inputs);
    let kf = |n: &str| start.as_ref().and_then(|s| s.of(n));
    let both = (&ix, &inputs);
    let mut stages = Vec::new();
    if wanted("plant") {
        if plant_sim {
            stages.push(replay_plant(&config, (&inputs, &ix), kf("plant")));
        } else {
            let mut r = StageResim::new("plant");
            r.steps = inputs.ticks.len() as u64;
            r.skipped = Some(format!(
                "real I/O ({}): its recorded frames are the inputs",
                meta.plant
            ));
            stages.push(r);
        }
    }
    for name in BUILT_IN.iter().filter(|n| wanted(n)) {
        stages.push(match *name {
            "sensing" => replay_stage::<SensingStage>(&ctx, name, both, kf(name)),
            "ik" => replay_stage::<IkStage>(&ctx, name, both, kf(name)),
            "flow" => replay_stage::<FlowStage>(&ctx, name, both, kf(name)),
            _ => replay_stage::<ValveStage>(&ctx, name, both, kf(name)),
        });
    }
    for name in names.iter().filter(|n| !BUILT_IN.contains(&n.as_str())) {
        if wanted(name) {
            let mut r = StageResim::new(name);
            r.steps = inputs.steps_of(name).len() as u64;
            r.skipped = Some("an extra stage: its outputs are inputs here".into());
            stages.push(r);
        }
    }
    let gone = inputs.start_gone.clone();
    Ok(Resim {
        file,
        meta,
        what_if: opts.config.clone(),
        stages,
        start,
        gone,
        dt_s,
    })
}

/// Adds each built-in stage's keyframe slots to `inputs` (the messages its
/// next calls may look up, older than what the ring left).
fn seed_slots(
    ctx: &StageContext,
    start: &Start,
    inputs: &mut Inputs,
    file: &Path,
) -> Result<(), ResimError> {
    fn seed<S: Stage>(
        ctx: &StageContext,
        kf: Option<&Keyframe>,
        inputs: &mut Inputs,
        file: &Path,
    ) -> Result<(), ResimError>
    where
        S::Aux: AuxReplay,
    {
        let Some(kf) = kf else {
            return Ok(());
        };
        let mut stage = S::build(ctx).map_err(|e| ResimError::Build(e.to_string()))?;
        let (aux, _) = read_keyframe(kf, &mut stage).map_err(|e| ResimError::BadKeyframe {
            path: file.to_path_buf(),
            stage: kf.stage_name().to_string(),
            tick: kf.header.tick,
            problem: e.to_string(),
        })?;
        aux.push_to(inputs);
        Ok(())
    }
    seed::<SensingStage>(ctx, start.of("sensing"), inputs, file)?;
    seed::<IkStage>(ctx, start.of("ik"), inputs, file)?;
    seed::<FlowStage>(ctx, start.of("flow"), inputs, file)?;
    seed::<ValveStage>(ctx, start.of("valve"), inputs, file)
}
