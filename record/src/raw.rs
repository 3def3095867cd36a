//! The raw channels of a recording: every message of every stack topic, as
//! its `#[repr(C)]` bytes, for `flowbound resim`.
//!
//! The JSON channels are for people and viewers and hold the complete
//! cycles; replaying a run needs more and needs it exact: every sensor frame,
//! every output of every stage (complete cycle or not), every live limit, and
//! the runtime's own decisions ([`StepRecord`]: which inputs each stage call
//! saw; [`PlantTick`]: which command the clock applied and which periods it
//! skipped). Bytes read back bit for bit, NaN payloads included, and cost
//! the recorder a copy instead of a JSON encoding. A raw channel holds its
//! topic in the order the recorder drained it: per publisher in publication
//! order, but a topic with several publishers (the step records) is not
//! sorted by log time. Readers find messages by header, not by position.

use flowbound_messages::{
    FlowDiagnostics, JointState, OperatorDemand, PathProgress, PlantTick, Raw, SensorFrame,
    StepRecord, SupplyLimit, Topic, ValveCommand, VelocityCommand, VelocityDemand,
};

/// The message encoding of a raw channel (its schema names the type).
pub const RAW_ENCODING: &str = "flowbound.raw";

/// One message of a raw channel.
// A message by value, as the stages pass them (fixed size, `Copy`): read
// back from a recording one at a time, never held in bulk, so boxing the
// large variants would buy nothing but an allocation per message.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RawMessage {
    /// `/raw/sensor_frame`
    Frame(SensorFrame),
    /// `/raw/joint_state`
    State(JointState),
    /// `/raw/velocity_demand`
    Demand(VelocityDemand),
    /// `/raw/path_progress`
    Progress(PathProgress),
    /// `/raw/velocity_command`
    Command(VelocityCommand),
    /// `/raw/flow_diagnostics`
    Diagnostics(FlowDiagnostics),
    /// `/raw/supply_limit`
    Supply(SupplyLimit),
    /// `/raw/valve_command`
    Valve(ValveCommand),
    /// `/raw/step_record`
    Step(StepRecord),
    /// `/raw/plant_tick`
    Tick(PlantTick),
    /// `/raw/operator_demand`
    Operator(OperatorDemand),
}

/// The raw channels, in [`RawMessage`] order: topic, schema (type) name, and
/// message size in bytes.
pub const RAW_TOPICS: [(&str, &str, usize); 11] = [
    (
        "/raw/sensor_frame",
        "flowbound.SensorFrame.v4",
        size_of::<SensorFrame>(),
    ),
    (
        "/raw/joint_state",
        "flowbound.JointState.v5",
        size_of::<JointState>(),
    ),
    (
        "/raw/velocity_demand",
        "flowbound.VelocityDemand.v3",
        size_of::<VelocityDemand>(),
    ),
    (
        "/raw/path_progress",
        "flowbound.PathProgress.v2",
        size_of::<PathProgress>(),
    ),
    (
        "/raw/velocity_command",
        "flowbound.VelocityCommand.v3",
        size_of::<VelocityCommand>(),
    ),
    (
        "/raw/flow_diagnostics",
        "flowbound.FlowDiagnostics.v4",
        size_of::<FlowDiagnostics>(),
    ),
    (
        "/raw/supply_limit",
        "flowbound.SupplyLimit.v2",
        size_of::<SupplyLimit>(),
    ),
    (
        "/raw/valve_command",
        "flowbound.ValveCommand.v3",
        size_of::<ValveCommand>(),
    ),
    (
        "/raw/step_record",
        "flowbound.StepRecord.v3",
        size_of::<StepRecord>(),
    ),
    (
        "/raw/plant_tick",
        "flowbound.PlantTick.v3",
        size_of::<PlantTick>(),
    ),
    (
        "/raw/operator_demand",
        "flowbound.OperatorDemand.v2",
        size_of::<OperatorDemand>(),
    ),
];

/// The keyframes' channel, in either encoding: each message a
/// [`flowbound_messages::Keyframe`]'s bytes, as on the raw channels.
pub const KEYFRAME_TOPIC: &str = "/keyframe";
/// The keyframes' type (their schema's name).
pub const KEYFRAME_TYPE: &str = "flowbound.Keyframe.v1";

impl RawMessage {
    /// Index of its channel in [`RAW_TOPICS`].
    pub fn channel(&self) -> usize {
        match self {
            RawMessage::Frame(_) => 0,
            RawMessage::State(_) => 1,
            RawMessage::Demand(_) => 2,
            RawMessage::Progress(_) => 3,
            RawMessage::Command(_) => 4,
            RawMessage::Diagnostics(_) => 5,
            RawMessage::Supply(_) => 6,
            RawMessage::Valve(_) => 7,
            RawMessage::Step(_) => 8,
            RawMessage::Tick(_) => 9,
            RawMessage::Operator(_) => 10,
        }
    }

    /// Its bytes.
    pub fn bytes(&self) -> &[u8] {
        match self {
            RawMessage::Frame(m) => m.as_bytes(),
            RawMessage::State(m) => m.as_bytes(),
            RawMessage::Demand(m) => m.as_bytes(),
            RawMessage::Progress(m) => m.as_bytes(),
            RawMessage::Command(m) => m.as_bytes(),
            RawMessage::Diagnostics(m) => m.as_bytes(),
            RawMessage::Supply(m) => m.as_bytes(),
            RawMessage::Valve(m) => m.as_bytes(),
            RawMessage::Step(m) => m.as_bytes(),
            RawMessage::Tick(m) => m.as_bytes(),
            RawMessage::Operator(m) => m.as_bytes(),
        }
    }

    /// Its header.
    pub fn header(&self) -> &flowbound_messages::Header {
        match self {
            RawMessage::Frame(m) => m.header(),
            RawMessage::State(m) => m.header(),
            RawMessage::Demand(m) => m.header(),
            RawMessage::Progress(m) => m.header(),
            RawMessage::Command(m) => m.header(),
            RawMessage::Diagnostics(m) => m.header(),
            RawMessage::Supply(m) => m.header(),
            RawMessage::Valve(m) => m.header(),
            RawMessage::Step(m) => m.header(),
            RawMessage::Tick(m) => m.header(),
            RawMessage::Operator(m) => m.header(),
        }
    }

    /// Its publication time, ns (the log time of its MCAP message).
    pub fn published_ns(&self) -> u64 {
        self.header().published_ns
    }

    /// The message of raw channel `channel` from its bytes; `None` for a
    /// channel out of range or a size that is not the type's.
    pub fn decode(channel: usize, bytes: &[u8]) -> Option<RawMessage> {
        Some(match channel {
            0 => RawMessage::Frame(Raw::from_bytes(bytes)?),
            1 => RawMessage::State(Raw::from_bytes(bytes)?),
            2 => RawMessage::Demand(Raw::from_bytes(bytes)?),
            3 => RawMessage::Progress(Raw::from_bytes(bytes)?),
            4 => RawMessage::Command(Raw::from_bytes(bytes)?),
            5 => RawMessage::Diagnostics(Raw::from_bytes(bytes)?),
            6 => RawMessage::Supply(Raw::from_bytes(bytes)?),
            7 => RawMessage::Valve(Raw::from_bytes(bytes)?),
            8 => RawMessage::Step(Raw::from_bytes(bytes)?),
            9 => RawMessage::Tick(Raw::from_bytes(bytes)?),
            10 => RawMessage::Operator(Raw::from_bytes(bytes)?),
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_channel_round_trips_and_rejects_a_wrong_size() {
        let mut s = StepRecord::default();
        s.header.seq = 3;
        let all = [
            RawMessage::Frame(SensorFrame::default()),
            RawMessage::State(JointState::default()),
            RawMessage::Demand(VelocityDemand::default()),
            RawMessage::Progress(PathProgress::default()),
            RawMessage::Command(VelocityCommand::default()),
            RawMessage::Diagnostics(FlowDiagnostics::default()),
            RawMessage::Supply(SupplyLimit::default()),
            RawMessage::Valve(ValveCommand::default()),
            RawMessage::Step(s),
            RawMessage::Tick(PlantTick::default()),
            RawMessage::Operator(OperatorDemand::default()),
        ];
        for (i, m) in all.iter().enumerate() {
            assert_eq!(m.channel(), i);
            assert_eq!(m.bytes().len(), RAW_TOPICS[i].2);
            assert_eq!(RawMessage::decode(i, m.bytes()), Some(*m));
            assert_eq!(RawMessage::decode(i, &m.bytes()[1..]), None);
        }
        assert_eq!(RawMessage::decode(10, &[]), None);
    }
}
