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
mod replay;

pub use keyframes::{Start, parse_time};
use replay::{AuxReplay, OutputsReplay, Participant, PlantReplay, StageReplay};
pub use replay::{Pool, Recorded};

use std::path::{Path, PathBuf};

use flowbound_flow::FlowStage;
use flowbound_ik::IkStage;
use flowbound_messages::{
    FlowDiagnostics, JointState, Keyframe, OperatorDemand, PathProgress, PlantTick, Raw,
    SensorFrame, StepRecord, SupplyLimit, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Config, ConfigError};
use flowbound_model::document::Document;
use flowbound_record::channels::RunMeta;
use flowbound_record::mcap_in::{self, Damage, ReadError};
use flowbound_record::proto;
use flowbound_record::raw::{KEYFRAME_TOPIC, KEYFRAME_TYPE, RAW_ENCODING, RAW_TOPICS, RawMessage};
use flowbound_runtime::config::StackConfig;
use flowbound_sensing::SensingStage;
use flowbound_stage::state::read_keyframe;
use flowbound_stage::{Stage, StageContext};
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
    /// The keyframes start where the recording ends: nothing to replay.
    #[error(
        "{path}: nothing to replay after the keyframes at {from_s:.3} s: the recording ends there"
    )]
    NothingAfter {
        /// The recording.
        path: PathBuf,
        /// Where the keyframes are, s of the path.
        from_s: f64,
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

/// Whether a protobuf channel written from type `written` reads as this
/// flowbound's `current`: the same version, or one whose fields are those
/// of `current` but for fields added after it, which read as 0
/// (StepRecord.v2 and PlantTick.v2 lack only the digests and
/// `shared_slots`: a recording of every output from before them replays,
/// checked field by field).
fn reads_as(written: &str, current: &str) -> bool {
    written == current
        || matches!(
            (written, current),
            ("flowbound.StepRecord.v2", "flowbound.StepRecord.v3")
                | ("flowbound.PlantTick.v2", "flowbound.PlantTick.v3")
        )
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
    /// Every message of the run recorded at `target` (a run folder or
    /// `.mcap`): as recorded, or — a recording of the decisions only
    /// (`[record] outputs = "decisions"`) — with the outputs, the
    /// simulated plant's frames and the applied commands regenerated by a
    /// replay (from the first keyframe, if the ring dropped the start).
    /// Regenerated messages carry no publication time (0): the recording
    /// does not keep the host's times of what it leaves out.
    pub fn load(target: &Path) -> Result<Inputs, ResimError> {
        let inputs = Inputs::read(target)?;
        let meta = inputs.meta.clone().expect("read checks the metadata");
        if meta.outputs != "decisions" {
            return Ok(inputs);
        }
        let file = recording_file(target);
        let doc = Document::parse(&meta.config_toml, &file.display().to_string())?;
        Ok(Replayed::run(&file, &doc, inputs, None, &|_| true)?
            .pool
            .inputs)
    }

    /// The outputs of the built-in stages, taken out (a decisions
    /// recording's, kept for the viewers: the replay checks against them).
    fn take_outputs(&mut self) -> Inputs {
        Inputs {
            states: std::mem::take(&mut self.states),
            demands: std::mem::take(&mut self.demands),
            progress: std::mem::take(&mut self.progress),
            commands: std::mem::take(&mut self.commands),
            diagnostics: std::mem::take(&mut self.diagnostics),
            valves: std::mem::take(&mut self.valves),
            ..Inputs::default()
        }
    }

    /// Reads the run's messages from `target` (a run folder or `.mcap`),
    /// as recorded: the topic channels of a protobuf recording, or the raw
    /// channels of a JSON one.
    pub fn read(target: &Path) -> Result<Inputs, ResimError> {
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
                    problem = inputs.push_keyframe(data).map(|p| (c.topic.clone(), p));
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
                if !written.is_some_and(|w| reads_as(w, RAW_TOPICS[k].1)) {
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

    /// Adds a keyframe from its bytes, or says what is wrong with them.
    fn push_keyframe(&mut self, data: &[u8]) -> Option<String> {
        match Keyframe::from_bytes(data) {
            Some(k) => {
                self.keyframes.push(k);
                None
            }
            None => Some(format!(
                "a message of {} bytes where {KEYFRAME_TYPE} holds {}",
                data.len(),
                size_of::<Keyframe>()
            )),
        }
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
    /// A what-if on a recording of the decisions: where the recording
    /// departs from its own configuration, if it does.
    pub base_departs: Option<Mismatch>,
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
                "from the keyframes at or after {:.3} s (tick {}{}): every stage from its own, the first at tick {}\n",
                start.wanted_tick as f64 * self.dt_s,
                start.wanted_tick,
                match &self.gone {
                    Some(first) => format!(
                        ": a second into what the ring left, whose oldest segment is {}",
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
        if let Some(m) = &self.base_departs {
            s.push_str(&format!(
                "note: the recording does not replay equal through its own configuration ({m}): the departures above may be the recording's, not the what-if's\n"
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
    let inputs = Inputs::read(target)?;
    let meta = inputs.meta.clone().expect("read checks the metadata");
    let doc = match &opts.config {
        Some(p) => Document::read(p)?,
        None => Document::parse(&meta.config_toml, &file.display().to_string())?,
    };
    let names = inputs.stage_names();
    if let Some(want) = &opts.stage {
        let known = want == "plant" || names.iter().any(|n| n == want);
        if !known {
            let mut all = vec!["plant".to_string()];
            all.extend(names.iter().cloned());
            return Err(ResimError::NoStage(want.clone(), all.join(", ")));
        }
    }
    let wanted = |n: &str| opts.stage.as_deref().is_none_or(|w| w == n);
    let gone = inputs.start_gone.clone();
    let (inputs, from_s, base_departs) = match (&opts.config, meta.outputs == "decisions") {
        (Some(_), true) => what_if_base(&file, &meta, inputs, opts.from_s)?,
        _ => (inputs, opts.from_s, None),
    };
    let run = Replayed::run(&file, &doc, inputs, from_s, &wanted)?;
    let mut stages = run.stages;
    for name in names.iter().filter(|n| !BUILT_IN.contains(&n.as_str())) {
        if wanted(name) {
            let mut r = StageResim::new(name);
            r.steps = run.pool.inputs.steps_of(name).len() as u64;
            r.skipped = Some("an extra stage: its outputs are inputs here".into());
            stages.push(r);
        }
    }
    Ok(Resim {
        file,
        meta,
        what_if: opts.config.clone(),
        stages,
        start: run.start,
        gone,
        dt_s: run.dt_s,
        base_departs,
    })
}

/// What a what-if replays a recording of the decisions on: the run's own
/// messages, regenerated through the recorded configuration, as if every
/// output had been recorded — so each stage sees what it saw in the run,
/// as with `outputs = "all"`, and the first departure is the stage's own.
/// The what-if starts where the base did (the time returned); the base's
/// first departure, if it does not replay equal, is returned too.
fn what_if_base(
    file: &Path,
    meta: &RunMeta,
    inputs: Inputs,
    from_s: Option<f64>,
) -> Result<(Inputs, Option<f64>, Option<Mismatch>), ResimError> {
    let recorded = Document::parse(&meta.config_toml, &file.display().to_string())?;
    let run = Replayed::run(file, &recorded, inputs, from_s, &|_| true)?;
    let departs = run.stages.iter().find_map(|s| s.first_mismatch.clone());
    let from_s = run.start.as_ref().map(|s| s.first_tick() as f64 * run.dt_s);
    let mut base = run.pool.inputs;
    if let Some(m) = base.meta.as_mut() {
        m.outputs = "all".into();
    }
    // Regenerated from there on: whole.
    base.start_gone = None;
    Ok((base, from_s, departs))
}

/// A replay's results and every message it saw or regenerated.
pub struct Replayed {
    /// One entry per replayed stage, plant first.
    pub stages: Vec<StageResim>,
    /// The recorded messages and the regenerated ones.
    pub pool: Pool,
    /// Where it started, when not at the run's start.
    pub start: Option<Start>,
    /// The control period, s.
    pub dt_s: f64,
}

impl Replayed {
    /// Replays `inputs` (read from `file`) through the configuration `doc`
    /// from `from_s` (or the start, or a ring's first whole second); only
    /// the stages `wanted` accepts are reported, and — when the recording
    /// holds every output — replayed.
    pub fn run(
        file: &Path,
        doc: &Document,
        mut inputs: Inputs,
        from_s: Option<f64>,
        wanted: &dyn Fn(&str) -> bool,
    ) -> Result<Replayed, ResimError> {
        let meta = inputs.meta.clone().expect("read checks the metadata");
        let config = Config::from_document(doc)?;
        let mut ctx = StageContext::new(config.clone());
        ctx.unscaled = meta.mode == "unscaled";
        // The valve stage's reset follows the run's `[stack]` watchdog.
        ctx.command_timeout_periods = doc.take::<StackConfig>()?.command_timeout_periods;
        let plant_sim = meta.plant == "sim";
        let decisions = meta.outputs == "decisions";
        // Without the outputs every stage needs the others: all run.
        let runs = |n: &str| decisions || wanted(n);
        let names = inputs.stage_names();
        let replayed: Vec<String> = (plant_sim.then(|| "plant".to_string()).into_iter())
            .chain(BUILT_IN.iter().map(|n| n.to_string()))
            .filter(|n| runs(n) && (n == "plant" || names.contains(n)))
            .collect();
        let dt_s = config.boom().dt_s;
        let start = keyframes::choose(file, &inputs, from_s, dt_s, &replayed)?;
        let kf = |n: &str| start.as_ref().and_then(|s| s.of(n));
        // A simulated plant's frames are regenerated: the recording's are
        // their headers only.
        let plant = (plant_sim && runs("plant"))
            .then(|| PlantReplay::new(&config, &inputs, kf("plant"), decisions));
        if decisions && plant_sim {
            inputs.frames.clear();
        }
        let reference = decisions.then(|| Pool::new(inputs.take_outputs()));
        let mut pool = Pool::new(inputs);
        if let Some(start) = &start {
            seed_slots(&ctx, start, &mut pool, file)?;
        }
        let mut parts: Vec<(String, Box<dyn Participant>)> = Vec::new();
        if let Some(p) = plant {
            parts.push(("plant".into(), Box::new(p)));
        }
        for name in BUILT_IN.iter().filter(|n| replayed.iter().any(|r| r == *n)) {
            let records = pool.inputs.steps_of(name);
            let k = kf(name);
            let part: Box<dyn Participant> = match *name {
                "sensing" => Box::new(StageReplay::<SensingStage>::new(
                    &ctx, name, records, k, decisions,
                )),
                "ik" => Box::new(StageReplay::<IkStage>::new(
                    &ctx, name, records, k, decisions,
                )),
                "flow" => Box::new(StageReplay::<FlowStage>::new(
                    &ctx, name, records, k, decisions,
                )),
                _ => Box::new(StageReplay::<ValveStage>::new(
                    &ctx, name, records, k, decisions,
                )),
            };
            parts.push((name.to_string(), part));
        }
        let (order, mut boxed): (Vec<String>, Vec<Box<dyn Participant>>) =
            parts.into_iter().unzip();
        replay::run(&mut boxed, &mut pool, reference.as_ref());
        if let Some(s) = start
            .as_ref()
            .filter(|_| boxed.iter().all(|p| p.result().steps == 0))
        {
            return Err(ResimError::NothingAfter {
                path: file.to_path_buf(),
                from_s: s.first_tick() as f64 * dt_s,
            });
        }
        if decisions {
            pool.fill_applied();
        }
        let mut stages = Vec::new();
        if wanted("plant") && !plant_sim {
            let mut r = StageResim::new("plant");
            r.steps = pool.inputs.ticks.len() as u64;
            r.skipped = Some(format!(
                "real I/O ({}): its recorded frames are the inputs",
                meta.plant
            ));
            stages.push(r);
        }
        for (n, p) in order.iter().zip(&boxed) {
            if wanted(n) {
                stages.push(p.result().clone());
            }
        }
        Ok(Replayed {
            stages,
            pool,
            start,
            dt_s,
        })
    }
}

/// Adds each built-in stage's keyframe slots to the pool (the messages its
/// next calls may look up, older than what the ring left).
fn seed_slots(
    ctx: &StageContext,
    start: &Start,
    pool: &mut Pool,
    file: &Path,
) -> Result<(), ResimError> {
    fn seed<S: Stage>(
        ctx: &StageContext,
        kf: Option<&Keyframe>,
        pool: &mut Pool,
        file: &Path,
    ) -> Result<(), ResimError>
    where
        S::Aux: AuxReplay,
        S::Outputs: OutputsReplay,
    {
        let Some(kf) = kf else {
            return Ok(());
        };
        let mut stage = S::build(ctx).map_err(|e| ResimError::Build(e.to_string()))?;
        let (aux, out) = read_keyframe(kf, &mut stage).map_err(|e| ResimError::BadKeyframe {
            path: file.to_path_buf(),
            stage: kf.stage_name().to_string(),
            tick: kf.header.tick,
            problem: e.to_string(),
        })?;
        aux.add_to(pool);
        // The outputs of the call it followed, which the next stages read
        // (their own keyframes are of the same tick).
        if kf.out_seqs.iter().any(|n| *n > 0) {
            out.add_to(pool, false);
        }
        Ok(())
    }
    seed::<SensingStage>(ctx, start.of("sensing"), pool, file)?;
    seed::<IkStage>(ctx, start.of("ik"), pool, file)?;
    seed::<FlowStage>(ctx, start.of("flow"), pool, file)?;
    seed::<ValveStage>(ctx, start.of("valve"), pool, file)
}
