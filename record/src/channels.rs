//! What a recording holds: the records the recorder's sinks consume, the
//! channel list (one per stack topic, plus the scene, the transforms, the
//! events and the latency summary), and the [`Encoder`] that turns records
//! into channel messages. The MCAP writer, the live server and replay all use
//! this one list, so a recording and a live view show the same thing.

use std::collections::BTreeMap;

use flowbound_messages::{
    FlowDiagnostics, JointState, PathProgress, SupplyLimit, Topic, ValveCommand, VelocityCommand,
    VelocityDemand,
};
use flowbound_model::config::Boom;

pub use crate::cycle::Cycle;
use crate::events::{Event, EventDetector};
use crate::json::{self, JsonValue};
use crate::latency::{LatencySummary, LatencyTracker};
use crate::live::LiveChannel;
use crate::scene::{self, SceneBuilder};

/// One thing the recorder's drain hands to its sinks.
// A cycle is boxed: records travel in batches, and every record takes the
// largest variant's room; six messages by value made each of the ten
// messages a cycle's raw records carry cost a kilobyte of copying. The raw
// messages, the bulk of the records, stay by value (no allocation each).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// A complete cycle.
    Cycle(Box<Cycle>),
    /// A valve command as sent, valid or not (`valve_commands.csv`).
    Valve(ValveCommand),
    /// A live supply limit (`supply_limits.csv`).
    Supply(SupplyLimit),
    /// Something the launcher saw (a stage's exit or death).
    Event(Event),
    /// Latency percentiles (from the stages' own histograms at the end).
    Latency(LatencySummary),
    /// A message for the raw channels (resim); viewers and files ignore it.
    Raw(crate::raw::RawMessage),
    /// A stage's keyframe (resim from the middle of a run); only the
    /// recording keeps it.
    Keyframe(Box<flowbound_messages::Keyframe>),
}

/// Which run a recording is of; stored as the MCAP metadata record
/// [`RunMeta::NAME`], so a recording can be reported on alone.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMeta {
    /// `launch` or `simulate`.
    pub source: String,
    /// `scaled` or `unscaled`.
    pub mode: String,
    /// The deployment (`processes`, `threads`, `lockstep`) or `offline`.
    pub deployment: String,
    /// The configuration as given, TOML.
    pub config_toml: String,
    /// The plant I/O (`sim`, `udp`, `socketcan`; recordings from before it
    /// was kept read as `sim`).
    pub plant: String,
    /// What the recording keeps of the stages' outputs (`[record]
    /// outputs`): `decisions` (their digests, and the viewers' rate) or
    /// `all` (recordings from before it was kept read as `all`).
    pub outputs: String,
}

impl RunMeta {
    /// The metadata record's name.
    pub const NAME: &'static str = "flowbound.run";

    /// As MCAP metadata.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("source".to_string(), self.source.clone()),
            ("mode".to_string(), self.mode.clone()),
            ("deployment".to_string(), self.deployment.clone()),
            ("config".to_string(), self.config_toml.clone()),
            ("plant".to_string(), self.plant.clone()),
            ("outputs".to_string(), self.outputs.clone()),
        ])
    }

    /// From MCAP metadata; `None` when a key is missing.
    pub fn from_map(m: &BTreeMap<String, String>) -> Option<Self> {
        Some(RunMeta {
            source: m.get("source")?.clone(),
            mode: m.get("mode")?.clone(),
            deployment: m.get("deployment")?.clone(),
            config_toml: m.get("config")?.clone(),
            plant: m.get("plant").cloned().unwrap_or_else(|| "sim".into()),
            outputs: m.get("outputs").cloned().unwrap_or_else(|| "all".into()),
        })
    }
}

/// The channels of a recording, in this order (indices are [`Ch`]).
pub const TOPICS: [&str; 11] = [
    "/joint_state",
    "/velocity_demand",
    "/path_progress",
    "/velocity_command",
    "/flow_diagnostics",
    "/valve_command",
    "/supply_limit",
    "/boom",
    "/tf",
    "/events",
    "/latency",
];

/// A channel by index into [`TOPICS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Ch {
    /// `/joint_state`
    JointState,
    /// `/velocity_demand`
    VelocityDemand,
    /// `/path_progress`
    PathProgress,
    /// `/velocity_command`
    VelocityCommand,
    /// `/flow_diagnostics`
    FlowDiagnostics,
    /// `/valve_command`
    ValveCommand,
    /// `/supply_limit`
    SupplyLimit,
    /// `/boom`: the 3D scene.
    Boom,
    /// `/tf`: a transform per joint.
    Tf,
    /// `/events`: Foxglove `Log` entries.
    Events,
    /// `/latency`: percentiles once a second.
    Latency,
}

/// Every channel with its schema.
pub fn channels() -> Vec<LiveChannel> {
    let topic = |ch: Ch, name: &str, schema: String| LiveChannel {
        topic: TOPICS[ch as usize].to_string(),
        encoding: "json".into(),
        schema_name: name.to_string(),
        schema_encoding: "jsonschema".into(),
        schema,
    };
    vec![
        topic(Ch::JointState, "flowbound.JointState", JointState::schema()),
        topic(
            Ch::VelocityDemand,
            "flowbound.VelocityDemand",
            VelocityDemand::schema(),
        ),
        topic(
            Ch::PathProgress,
            "flowbound.PathProgress",
            PathProgress::schema(),
        ),
        topic(
            Ch::VelocityCommand,
            "flowbound.VelocityCommand",
            VelocityCommand::schema(),
        ),
        topic(
            Ch::FlowDiagnostics,
            "flowbound.FlowDiagnostics",
            FlowDiagnostics::schema(),
        ),
        topic(
            Ch::ValveCommand,
            "flowbound.ValveCommand",
            ValveCommand::schema(),
        ),
        topic(
            Ch::SupplyLimit,
            "flowbound.SupplyLimit",
            SupplyLimit::schema(),
        ),
        topic(
            Ch::Boom,
            "foxglove.SceneUpdate",
            scene::scene_update_schema(),
        ),
        topic(
            Ch::Tf,
            "foxglove.FrameTransforms",
            scene::frame_transforms_schema(),
        ),
        topic(Ch::Events, "foxglove.Log", crate::events::log_schema()),
        topic(Ch::Latency, "flowbound.Latency", crate::latency::schema()),
    ]
}

/// Encodes a topic message on `ch`, logged at its publication time, if the
/// sink wants it.
fn put<T: JsonValue + Topic>(
    ch: Ch,
    m: &T,
    wants: &mut dyn FnMut(Ch, u64) -> bool,
    emit: &mut dyn FnMut(Ch, u64, &[u8]),
    buf: &mut String,
) {
    let t = m.header().published_ns;
    if wants(ch, t) {
        json::encode(m, buf);
        emit(ch, t, buf.as_bytes());
    }
}

/// Turns records into channel messages: the topics as they are, and the
/// scene, events and latency derived from them. Each sink owns one.
pub struct Encoder {
    scene: SceneBuilder,
    events: EventDetector,
    latency: LatencyTracker,
    buf: String,
    pending_events: Vec<Event>,
    last_event_ns: u64,
}

impl Encoder {
    /// An encoder for runs of `boom`.
    pub fn new(boom: &Boom) -> Self {
        Encoder {
            scene: SceneBuilder::new(boom),
            events: EventDetector::new(boom.dt_s),
            latency: LatencyTracker::new(),
            buf: String::with_capacity(4096),
            pending_events: Vec::new(),
            last_event_ns: 0,
        }
    }

    /// Builds the scene (`/boom`, `/tf`) every `ticks` ticks, at least
    /// every [`crate::scene::SCENE_PERIOD_TICKS`].
    pub fn scene_every(&mut self, ticks: u64) {
        self.scene
            .set_period(ticks.max(crate::scene::SCENE_PERIOD_TICKS));
    }

    /// Encodes `record`. `wants(channel, log_time_ns)` is asked before any
    /// encoding work (a throttled sink says no to most cycles); every message
    /// it wants goes to `emit(channel, log_time_ns, payload)`.
    pub fn encode(
        &mut self,
        record: &Record,
        wants: &mut dyn FnMut(Ch, u64) -> bool,
        emit: &mut dyn FnMut(Ch, u64, &[u8]),
    ) {
        match record {
            Record::Cycle(c) => {
                let b = &mut self.buf;
                put(Ch::JointState, &c.state, wants, emit, b);
                put(Ch::VelocityDemand, &c.demand, wants, emit, b);
                put(Ch::PathProgress, &c.progress, wants, emit, b);
                put(Ch::VelocityCommand, &c.command, wants, emit, b);
                put(Ch::FlowDiagnostics, &c.diagnostics, wants, emit, b);
                let t = c.state.header.published_ns;
                if self.scene.due(c) {
                    if wants(Ch::Boom, t) {
                        self.scene.scene_update(c, &mut self.buf);
                        emit(Ch::Boom, t, self.buf.as_bytes());
                    }
                    if wants(Ch::Tf, t) {
                        self.scene.frame_transforms(c, &mut self.buf);
                        emit(Ch::Tf, t, self.buf.as_bytes());
                    }
                }
                self.pending_events.clear();
                self.events.on_cycle(c, &mut self.pending_events);
                if let Some(summary) = self.latency.on_cycle(c) {
                    self.emit_latency(&summary, wants, emit);
                }
            }
            Record::Valve(v) => {
                put(Ch::ValveCommand, v, wants, emit, &mut self.buf);
                self.pending_events.clear();
                self.events.on_valve(v, &mut self.pending_events);
            }
            Record::Supply(m) => {
                put(Ch::SupplyLimit, m, wants, emit, &mut self.buf);
                self.pending_events.clear();
                self.events.on_supply(m, &mut self.pending_events);
            }
            Record::Event(e) => {
                self.pending_events.clear();
                self.pending_events.push(e.clone());
            }
            Record::Latency(s) => {
                self.pending_events.clear();
                self.emit_latency(s, wants, emit);
            }
            Record::Raw(_) | Record::Keyframe(_) => return,
        }
        for e in &self.pending_events {
            // The launcher's events are stamped when it sees them, which can
            // be before the cycles it is still draining; the channel stays
            // in log-time order (the entry keeps its own timestamp).
            let t = e.time_ns.max(self.last_event_ns);
            self.last_event_ns = t;
            if wants(Ch::Events, t) {
                e.write_log(&mut self.buf);
                emit(Ch::Events, t, self.buf.as_bytes());
            }
        }
    }

    fn emit_latency(
        &mut self,
        s: &LatencySummary,
        wants: &mut dyn FnMut(Ch, u64) -> bool,
        emit: &mut dyn FnMut(Ch, u64, &[u8]),
    ) {
        if wants(Ch::Latency, s.time_ns) {
            s.write(&mut self.buf);
            emit(Ch::Latency, s.time_ns, self.buf.as_bytes());
        }
    }
}
