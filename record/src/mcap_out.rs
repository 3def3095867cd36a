//! Writing `run.mcap`: every record of a run into an MCAP file, logged at
//! the messages' publication times, zstd-compressed in chunks. The run's
//! configuration and mode go in as metadata, so the file alone is enough for
//! `flowbound report`.
//!
//! Two encodings ([`Encoding`]):
//! - **protobuf** (the default): one channel per topic holding every
//!   message once ([`proto`]), exact, which viewers and `flowbound resim`
//!   read alike; `/cycle` names the complete cycles (the trace rows); step
//!   records and cycle references go in batches of columns
//!   ([`proto::StepBatch`], [`proto::CycleBatch`]), written when full, at a
//!   segment's end and at the recording's; the scene, transforms, events
//!   and latency (a few per second) stay JSON.
//!   No message indexes: they cost 16 uncompressed bytes per message, a
//!   quarter of the file, and readers find the messages from the chunk
//!   index.
//! - **json**: the complete cycles as JSON on the viewers' channels, and
//!   every message again as its bytes on the raw channels for resim.
//!
//! Chunks are small (256 KiB of JSON, 1 MiB of protobuf) so that a launcher
//! killed mid-run leaves a file readable up to its last fraction of a
//! second.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use flowbound_messages::Raw;
use flowbound_model::config::Boom;
use mcap::records::{MessageHeader, Metadata};

use crate::channels::{Ch, Encoder, Record, RunMeta, TOPICS, channels};
use crate::config::Encoding;
use crate::proto::{self, CycleRef};
use crate::raw::{KEYFRAME_TOPIC, KEYFRAME_TYPE, RAW_ENCODING, RAW_TOPICS, RawMessage};

/// The recording could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct McapOutError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub source: mcap::McapError,
}

/// An MCAP file being written.
pub struct McapRecorder {
    /// The segment being written.
    path: PathBuf,
    writer: mcap::Writer<Counted>,
    /// Bytes written to the segment so far (the writer's own count).
    written: Arc<AtomicU64>,
    /// The first segment's path (`run.mcap`), whose name the next ones
    /// take (`run-2.mcap`, `run-3.mcap`, …).
    first: PathBuf,
    /// Segments opened so far (1 while `run.mcap` is written).
    segments: u32,
    /// A segment is closed, and the next opened, from this size on.
    segment_bytes: Option<u64>,
    meta: RunMeta,
    ids: [u16; TOPICS.len()],
    counts: [u64; TOPICS.len()],
    raw_ids: [u16; RAW_TOPICS.len()],
    raw_counts: [u64; RAW_TOPICS.len()],
    /// Raw messages waiting for a chunk of their own.
    raw_pending: Vec<RawMessage>,
    raw_pending_bytes: usize,
    encoder: Encoder,
    encoding: Encoding,
    /// protobuf: the `/cycle` channel, and the encoding buffer.
    cycle_id: u16,
    /// The keyframes' channel.
    keyframe_id: u16,
    buf: Vec<u8>,
    /// protobuf: the step records and cycle references not yet written,
    /// each written as one batch message ([`proto::StepBatch`]).
    steps: proto::StepBatch,
    cycles: proto::CycleBatch,
}

/// The viewers' channels a protobuf recording keeps as JSON: derived, a
/// few messages a second.
const DERIVED: [Ch; 4] = [Ch::Boom, Ch::Tf, Ch::Events, Ch::Latency];

fn derived(ch: Ch) -> bool {
    DERIVED.contains(&ch)
}

/// Bytes of raw messages per raw chunk. The raw channels go in chunks of
/// their own, so a reader of only the viewers' channels (or only the raw
/// ones, as resim) skips the others' chunks undecompressed; small enough
/// that a launcher killed mid-run loses a fraction of a second of them.
const RAW_CHUNK_BYTES: usize = 128 * 1024;

/// Bytes per chunk (uncompressed): a JSON recording's, and a protobuf
/// one's, whose chunks mix every topic and compress 4 % better at this size
/// (about half a second at 1 kHz, what a launcher killed mid-run loses).
const CHUNK_BYTES: u64 = 256 * 1024;
const PROTOBUF_CHUNK_BYTES: u64 = 1024 * 1024;

/// A segment just opened: its writer and channel ids.
struct Opened {
    writer: mcap::Writer<Counted>,
    ids: [u16; TOPICS.len()],
    raw_ids: [u16; RAW_TOPICS.len()],
    cycle_id: u16,
    keyframe_id: u16,
}

/// Creates `path` with the run's metadata and every channel.
fn open_segment(
    path: &Path,
    meta: &RunMeta,
    encoding: Encoding,
    written: &Arc<AtomicU64>,
) -> Result<Opened, McapOutError> {
    let err = |source| McapOutError {
        path: path.to_path_buf(),
        source,
    };
    let file = File::create(path).map_err(|e| err(mcap::McapError::Io(e)))?;
    let mut writer = mcap::WriteOptions::new()
        .profile("")
        .library(concat!("flowbound-record/", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(match encoding {
            Encoding::Json => CHUNK_BYTES,
            Encoding::Protobuf => PROTOBUF_CHUNK_BYTES,
        }))
        // The fastest level, on this thread only: zstd's default worker
        // threads would compete with the stages for the CPUs.
        .compression_level(1)
        .compression_threads(0)
        .emit_message_indexes(encoding == Encoding::Json)
        .create(Counted {
            inner: BufWriter::new(file),
            written: written.clone(),
        })
        .map_err(err)?;
    writer
        .write_metadata(&Metadata {
            name: RunMeta::NAME.into(),
            metadata: meta.to_map(),
        })
        .map_err(err)?;
    let mut ids = [0u16; TOPICS.len()];
    for (k, (slot, ch)) in ids.iter_mut().zip(channels()).enumerate() {
        // The channel list is in `TOPICS` (and so `Ch`) order.
        if encoding == Encoding::Protobuf && !DERIVED.iter().any(|c| *c as usize == k) {
            continue;
        }
        let schema = writer
            .add_schema(&ch.schema_name, &ch.schema_encoding, ch.schema.as_bytes())
            .map_err(err)?;
        *slot = writer
            .add_channel(schema, &ch.topic, &ch.encoding, &BTreeMap::new())
            .map_err(err)?;
    }
    let mut raw_ids = [0u16; RAW_TOPICS.len()];
    let mut cycle_id = 0;
    match encoding {
        Encoding::Json => {
            for (slot, (topic, type_name, size)) in raw_ids.iter_mut().zip(RAW_TOPICS) {
                let layout = format!("#[repr(C)] {type_name}, {size} bytes, little-endian");
                let schema = writer
                    .add_schema(type_name, RAW_ENCODING, layout.as_bytes())
                    .map_err(err)?;
                *slot = writer
                    .add_channel(schema, topic, RAW_ENCODING, &BTreeMap::new())
                    .map_err(err)?;
            }
        }
        Encoding::Protobuf => {
            // One descriptor set holds every type; each channel's
            // schema names its own.
            let set = proto::file_descriptor_set();
            let mut add = |topic: &str, name: &str, rust_type: Option<&str>| {
                let schema = writer.add_schema(
                    &format!("{}.{name}", proto::PACKAGE),
                    proto::ENCODING,
                    &set,
                )?;
                let meta = rust_type
                    .map(|t| BTreeMap::from([(proto::TYPE_KEY.to_string(), t.to_string())]))
                    .unwrap_or_default();
                writer.add_channel(schema, topic, proto::ENCODING, &meta)
            };
            for (k, slot) in raw_ids.iter_mut().enumerate() {
                let (topic, name) = proto::TOPICS[k];
                // Step records travel in batches (the type's version in
                // the metadata is still the record's).
                let name = if name == "StepRecord" {
                    proto::STEP_BATCH
                } else {
                    name
                };
                *slot = add(topic, name, Some(RAW_TOPICS[k].1)).map_err(err)?;
            }
            cycle_id = add(proto::CYCLE_TOPIC, proto::CYCLE_BATCH, None).map_err(err)?;
        }
    }
    let layout = format!(
        "#[repr(C)] {KEYFRAME_TYPE}, {} bytes, little-endian",
        size_of::<flowbound_messages::Keyframe>()
    );
    let schema = writer
        .add_schema(KEYFRAME_TYPE, RAW_ENCODING, layout.as_bytes())
        .map_err(err)?;
    let keyframe_id = writer
        .add_channel(schema, KEYFRAME_TOPIC, RAW_ENCODING, &BTreeMap::new())
        .map_err(err)?;
    Ok(Opened {
        writer,
        ids,
        raw_ids,
        cycle_id,
        keyframe_id,
    })
}

/// The path of segment `n` (from 1) of the recording whose first segment is
/// `first`: `run.mcap`, `run-2.mcap`, `run-3.mcap`, …
pub fn segment_path(first: &Path, n: u32) -> PathBuf {
    if n <= 1 {
        return first.to_path_buf();
    }
    let stem = first.file_stem().and_then(|s| s.to_str()).unwrap_or("run");
    first.with_file_name(format!("{stem}-{n}.mcap"))
}

fn finish_writer(mut w: mcap::Writer<Counted>, path: &Path) -> Result<(), McapOutError> {
    w.finish().map_err(|source| McapOutError {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(())
}

/// The file under the MCAP writer, counting the bytes that reach it.
struct Counted {
    inner: BufWriter<File>,
    written: Arc<AtomicU64>,
}

impl std::io::Write for Counted {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl std::io::Seek for Counted {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

impl McapRecorder {
    /// Creates `path` with every channel and the run's metadata; one file,
    /// however long the run.
    pub fn create(
        path: &Path,
        boom: &Boom,
        meta: &RunMeta,
        encoding: Encoding,
    ) -> Result<Self, McapOutError> {
        Self::create_segmented(path, boom, meta, encoding, None)
    }

    /// As [`create`](Self::create), closing the file once it holds about
    /// `segment_bytes` and going on in the next segment (`run-2.mcap`
    /// beside `run.mcap`, then `run-3.mcap`, …): each a whole MCAP file with
    /// the metadata, schemas and channels, readable alone.
    pub fn create_segmented(
        path: &Path,
        boom: &Boom,
        meta: &RunMeta,
        encoding: Encoding,
        segment_bytes: Option<u64>,
    ) -> Result<Self, McapOutError> {
        let written = Arc::new(AtomicU64::new(0));
        let opened = open_segment(path, meta, encoding, &written)?;
        Ok(McapRecorder {
            path: path.to_path_buf(),
            writer: opened.writer,
            written,
            first: path.to_path_buf(),
            segments: 1,
            segment_bytes,
            meta: meta.clone(),
            ids: opened.ids,
            counts: [0; TOPICS.len()],
            raw_ids: opened.raw_ids,
            raw_counts: [0; RAW_TOPICS.len()],
            raw_pending: Vec::with_capacity(2 * RAW_CHUNK_BYTES / 64),
            raw_pending_bytes: 0,
            encoder: Encoder::new(boom),
            encoding,
            cycle_id: opened.cycle_id,
            keyframe_id: opened.keyframe_id,
            buf: Vec::with_capacity(16 * 1024),
            steps: proto::StepBatch::default(),
            cycles: proto::CycleBatch::default(),
        })
    }

    /// The segments written so far, in order (`run.mcap` first).
    pub fn segment_paths(&self) -> Vec<PathBuf> {
        (1..=self.segments)
            .map(|n| segment_path(&self.first, n))
            .collect()
    }

    /// Closes the segment once it is full and opens the next. Called
    /// between records, so a cycle's messages may straddle two segments
    /// (a reader of the run reads them together).
    fn rotate_if_full(&mut self) -> Result<(), McapOutError> {
        let Some(limit) = self.segment_bytes else {
            return Ok(());
        };
        if self.written.load(Ordering::Relaxed) < limit {
            return Ok(());
        }
        self.write_raw_chunk()?;
        // A segment's batches are its own: each file reads whole alone.
        self.write_batches()?;
        let next = segment_path(&self.first, self.segments + 1);
        let written = Arc::new(AtomicU64::new(0));
        let opened = open_segment(&next, &self.meta, self.encoding, &written)?;
        let old = std::mem::replace(&mut self.writer, opened.writer);
        let old_path = std::mem::replace(&mut self.path, next);
        self.written = written;
        self.segments += 1;
        self.ids = opened.ids;
        self.raw_ids = opened.raw_ids;
        self.cycle_id = opened.cycle_id;
        self.keyframe_id = opened.keyframe_id;
        // The new segment is whole before the old one is closed: a failure
        // here leaves the recorder writing a valid file.
        finish_writer(old, &old_path)
    }

    /// Writes the messages of `record`.
    pub fn write(&mut self, record: &Record) -> Result<(), McapOutError> {
        self.rotate_if_full()?;
        if let Record::Keyframe(k) = record {
            self.buf.clear();
            self.buf.extend_from_slice(k.as_bytes());
            return self.write_buf(self.keyframe_id, k.header.published_ns);
        }
        if self.encoding == Encoding::Protobuf {
            return self.write_protobuf(record);
        }
        if let Record::Raw(m) = record {
            self.raw_pending.push(*m);
            self.raw_pending_bytes += m.bytes().len();
            if self.raw_pending_bytes >= RAW_CHUNK_BYTES {
                self.write_raw_chunk()?;
            }
            return Ok(());
        }
        self.write_viewers(record, &mut |_| true)
    }

    /// Writes what the shared [`Encoder`] makes of `record` on the viewers'
    /// channels `wanted` accepts.
    fn write_viewers(
        &mut self,
        record: &Record,
        wanted: &mut dyn FnMut(Ch) -> bool,
    ) -> Result<(), McapOutError> {
        let mut failed = None;
        let (writer, ids, counts) = (&mut self.writer, &self.ids, &mut self.counts);
        self.encoder.encode(
            record,
            &mut |ch, _| wanted(ch),
            &mut |ch: Ch, t, payload| {
                if failed.is_some() {
                    return;
                }
                let k = ch as usize;
                let header = MessageHeader {
                    channel_id: ids[k],
                    sequence: counts[k] as u32,
                    log_time: t,
                    publish_time: t,
                };
                match writer.write_to_known_channel(&header, payload) {
                    Ok(()) => counts[k] += 1,
                    Err(e) => failed = Some(e),
                }
            },
        );
        match failed {
            None => Ok(()),
            Some(source) => Err(McapOutError {
                path: self.path.clone(),
                source,
            }),
        }
    }

    /// A record of a protobuf recording: a message on its topic's channel,
    /// a cycle as its reference on `/cycle`, and the derived channels.
    fn write_protobuf(&mut self, record: &Record) -> Result<(), McapOutError> {
        match record {
            Record::Raw(m @ RawMessage::Step(r)) => {
                self.raw_counts[m.channel()] += 1;
                self.steps.push(r);
                if self.steps.is_full() {
                    self.write_steps()?;
                }
                Ok(())
            }
            Record::Raw(m) => {
                let k = m.channel();
                proto::encode_raw(m, &mut self.buf);
                self.raw_counts[k] += 1;
                self.write_buf(self.raw_ids[k], m.published_ns())
            }
            Record::Cycle(c) => {
                self.cycles
                    .push(&CycleRef::of(c), c.state.header.published_ns);
                if self.cycles.is_full() {
                    self.write_cycles()?;
                }
                // A cycle also feeds the scene, events and latency.
                self.write_viewers(record, &mut derived)
            }
            _ => self.write_viewers(record, &mut derived),
        }
    }

    /// Writes the encoding buffer as a message of `channel_id` at `t`.
    fn write_buf(&mut self, channel_id: u16, t: u64) -> Result<(), McapOutError> {
        // MCAP's sequence is optional; the message's own `header.seq`
        // carries it, and a counter here costs 7 % of the file (it defeats
        // the compressor's matches).
        let header = MessageHeader {
            channel_id,
            sequence: 0,
            log_time: t,
            publish_time: t,
        };
        self.writer
            .write_to_known_channel(&header, &self.buf)
            .map_err(|source| McapOutError {
                path: self.path.clone(),
                source,
            })
    }

    /// Writes the pending step records as one batch, logged at the latest
    /// publication time among them.
    fn write_steps(&mut self) -> Result<(), McapOutError> {
        if self.steps.is_empty() {
            return Ok(());
        }
        let t = self.steps.latest_published_ns();
        self.steps.encode(&mut self.buf);
        let k = proto::TOPICS
            .iter()
            .position(|(_, name)| *name == "StepRecord")
            .expect("a step record channel");
        self.write_buf(self.raw_ids[k], t)
    }

    /// Writes the pending cycle references as one batch, logged at the
    /// latest one's time.
    fn write_cycles(&mut self) -> Result<(), McapOutError> {
        if self.cycles.is_empty() {
            return Ok(());
        }
        let t = self.cycles.latest_published_ns();
        self.cycles.encode(&mut self.buf);
        self.write_buf(self.cycle_id, t)
    }

    /// Writes whatever batches are pending (at a segment's end and the
    /// recording's).
    fn write_batches(&mut self) -> Result<(), McapOutError> {
        if self.encoding != Encoding::Protobuf {
            return Ok(());
        }
        self.write_steps()?;
        self.write_cycles()
    }

    /// Ends the current chunk, writes the pending raw messages as a chunk of
    /// their own, and ends that too.
    fn write_raw_chunk(&mut self) -> Result<(), McapOutError> {
        if self.raw_pending.is_empty() {
            return Ok(());
        }
        let path = &self.path;
        let err = |source| McapOutError {
            path: path.clone(),
            source,
        };
        self.writer.flush().map_err(err)?;
        for m in &self.raw_pending {
            let k = m.channel();
            let t = m.published_ns();
            let header = MessageHeader {
                channel_id: self.raw_ids[k],
                sequence: self.raw_counts[k] as u32,
                log_time: t,
                publish_time: t,
            };
            self.writer
                .write_to_known_channel(&header, m.bytes())
                .map_err(err)?;
            self.raw_counts[k] += 1;
        }
        self.writer.flush().map_err(err)?;
        self.raw_pending.clear();
        self.raw_pending_bytes = 0;
        Ok(())
    }

    /// Messages written so far per viewers' channel, in [`TOPICS`] order
    /// (a protobuf recording's topic channels counted in: each holds every
    /// message of its topic).
    pub fn counts(&self) -> [u64; TOPICS.len()] {
        let mut counts = self.counts;
        if self.encoding == Encoding::Protobuf {
            // A viewers' channel's count is its topic channel's.
            for (k, topic) in TOPICS.iter().enumerate() {
                if let Some(r) = proto::TOPICS.iter().position(|(t, _)| t == topic) {
                    counts[k] = self.raw_counts[r];
                }
            }
        }
        counts
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<[u64; TOPICS.len()], McapOutError> {
        self.write_raw_chunk()?;
        self.write_batches()?;
        let counts = self.counts();
        finish_writer(self.writer, &self.path)?;
        Ok(counts)
    }
}
