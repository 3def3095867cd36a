//! Writing `run.mcap`: every record of a run, encoded by the shared
//! [`Encoder`], into an MCAP file with one channel per topic and a JSON
//! schema each, logged at the messages' publication times, zstd-compressed
//! in chunks. The run's configuration and mode go in as metadata, so the file
//! alone is enough for `flowbound report`.
//!
//! Chunks are small (256 KiB) so that a launcher killed mid-run leaves a file
//! readable up to its last fraction of a second.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use flowbound_model::config::Boom;
use mcap::records::{MessageHeader, Metadata};

use crate::channels::{Ch, Encoder, Record, RunMeta, TOPICS, channels};
use crate::raw::{RAW_ENCODING, RAW_TOPICS, RawMessage};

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
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    ids: [u16; TOPICS.len()],
    counts: [u64; TOPICS.len()],
    raw_ids: [u16; RAW_TOPICS.len()],
    raw_counts: [u64; RAW_TOPICS.len()],
    /// Raw messages waiting for a chunk of their own.
    raw_pending: Vec<RawMessage>,
    raw_pending_bytes: usize,
    encoder: Encoder,
}

/// Bytes of raw messages per raw chunk. The raw channels go in chunks of
/// their own, so a reader of only the viewers' channels (or only the raw
/// ones, as resim) skips the others' chunks undecompressed; small enough
/// that a launcher killed mid-run loses a fraction of a second of them.
const RAW_CHUNK_BYTES: usize = 128 * 1024;

/// Bytes per chunk.
const CHUNK_BYTES: u64 = 256 * 1024;

impl McapRecorder {
    /// Creates `path` with every channel and the run's metadata.
    pub fn create(path: &Path, boom: &Boom, meta: &RunMeta) -> Result<Self, McapOutError> {
        let err = |source| McapOutError {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(|e| err(mcap::McapError::Io(e)))?;
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("flowbound-record/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            // The fastest level, on this thread only: zstd's default worker
            // threads would compete with the stages for the CPUs.
            .compression_level(1)
            .compression_threads(0)
            .create(BufWriter::new(file))
            .map_err(err)?;
        writer
            .write_metadata(&Metadata {
                name: RunMeta::NAME.into(),
                metadata: meta.to_map(),
            })
            .map_err(err)?;
        let mut ids = [0u16; TOPICS.len()];
        for (slot, ch) in ids.iter_mut().zip(channels()) {
            let schema = writer
                .add_schema(&ch.schema_name, &ch.schema_encoding, ch.schema.as_bytes())
                .map_err(err)?;
            *slot = writer
                .add_channel(schema, &ch.topic, &ch.encoding, &BTreeMap::new())
                .map_err(err)?;
        }
        let mut raw_ids = [0u16; RAW_TOPICS.len()];
        for (slot, (topic, type_name, size)) in raw_ids.iter_mut().zip(RAW_TOPICS) {
            let layout = format!("#[repr(C)] {type_name}, {size} bytes, little-endian");
            let schema = writer
                .add_schema(type_name, RAW_ENCODING, layout.as_bytes())
                .map_err(err)?;
            *slot = writer
                .add_channel(schema, topic, RAW_ENCODING, &BTreeMap::new())
                .map_err(err)?;
        }
        Ok(McapRecorder {
            path: path.to_path_buf(),
            writer,
            ids,
            counts: [0; TOPICS.len()],
            raw_ids,
            raw_counts: [0; RAW_TOPICS.len()],
            raw_pending: Vec::with_capacity(2 * RAW_CHUNK_BYTES / 64),
            raw_pending_bytes: 0,
            encoder: Encoder::new(boom),
        })
    }

    /// Writes the messages of `record`.
    pub fn write(&mut self, record: &Record) -> Result<(), McapOutError> {
        if let Record::Raw(m) = record {
            self.raw_pending.push(*m);
            self.raw_pending_bytes += m.bytes().len();
            if self.raw_pending_bytes >= RAW_CHUNK_BYTES {
                self.write_raw_chunk()?;
            }
            return Ok(());
        }
        let mut failed = None;
        let (writer, ids, counts) = (&mut self.writer, &self.ids, &mut self.counts);
        self.encoder
            .encode(record, &mut |_, _| true, &mut |ch: Ch, t, payload| {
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
            });
        match failed {
            None => Ok(()),
            Some(source) => Err(McapOutError {
                path: self.path.clone(),
                source,
            }),
        }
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

    /// Messages written so far per channel, in [`TOPICS`] order.
    pub fn counts(&self) -> [u64; TOPICS.len()] {
        self.counts
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<[u64; TOPICS.len()], McapOutError> {
        self.write_raw_chunk()?;
        self.writer.finish().map_err(|source| McapOutError {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.counts)
    }
}
