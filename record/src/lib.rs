//! Recording and viewing flowbound runs.
//!
//! A run is recorded as one MCAP file (`run.mcap`), the format rosbag2 writes
//! by default and Foxglove opens: one channel per stack topic, each message
//! JSON-encoded with a JSON schema, logged at its publication time, plus a 3D
//! scene of the boom, the run's events and its latency percentiles. The same
//! channels can be served live over the Foxglove WebSocket protocol while the
//! stack runs, or replayed from a recording.
//!
//! Module map:
//! - [`config`]: `[record]`, the size bound of a run's recording and what
//!   happens when it is reached or the disk fills.
//! - [`json`]: the JSON encoding of every topic and its JSON schema (exact:
//!   every float reads back to the same bits).
//! - [`proto`]: the protobuf encoding of every topic, with its schema as a
//!   `FileDescriptorSet` (the recording's default: exact and compact; step
//!   records and cycle references in batches of columns).
//! - [`scene`]: the boom as Foxglove `SceneUpdate` / `FrameTransforms`.
//! - [`events`]: `Log` entries derived from the messages (missed deadlines,
//!   safe-state entries, limit changes) and from the launcher.
//! - [`latency`]: per-topic latency histograms, summarized once a second.
//! - [`layout`]: the run's Foxglove layout, labelled with the machine's
//!   joints.
//! - [`channels`]: the recording's channel list, shared by the MCAP writer,
//!   the live server and replay.
//! - [`raw`]: the raw channels (every message as its bytes, for resim).
//! - [`mcap_out`]: writing `run.mcap`.
//! - [`mcap_in`]: reading a recording back, robust to truncation.
//! - [`live`]: the Foxglove WebSocket server.
#![deny(missing_docs)]

pub mod channels;
/// `[record]`: what a run records and keeps (the section lives with the
/// rest of the configuration, in `flowbound_model::config`, because the
/// stages read its keyframe period too).
pub mod config {
    pub use flowbound_model::config::{Encoding, Keep, OnFull, Outputs, RecordConfig};
}
mod cycle;
pub mod events;
pub mod json;
pub mod latency;
pub mod layout;
pub mod live;
pub mod mcap_in;
pub mod mcap_out;
pub mod proto;
pub mod raw;
pub mod scene;
