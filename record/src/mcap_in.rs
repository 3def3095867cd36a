//! Reading a recording back, record by record from the start, so that a file
//! cut short (a launcher killed mid-run, a full disk) or damaged in the middle
//! still yields everything before the damage, and the error says where the
//! file stops being readable: the byte offset, and the last message read.
//!
//! This walks the MCAP framing itself (opcode, length, body) and hands each
//! body to the `mcap` crate's record parser and chunk reader, rather than
//! using the summary section at the end, which a cut file does not have.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::records::Record as McapRecord;

use crate::channels::RunMeta;
use crate::live::LiveChannel;

/// A recording that cannot be read at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic.
    #[error("{path}: not an MCAP file (no MCAP magic at byte 0)")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
}

/// Where and why a recording stops being readable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "{path}: unreadable from byte {offset} of {file_len}: {problem}; {messages_read} message(s) before it were read (last log time {last_log_time_ns} ns)"
)]
pub struct Damage {
    /// The file.
    pub path: PathBuf,
    /// Offset of the first record that could not be read.
    pub offset: u64,
    /// File size.
    pub file_len: u64,
    /// What is wrong there.
    pub problem: String,
    /// Messages read before it.
    pub messages_read: usize,
    /// Log time of the last message read, ns (0 if none).
    pub last_log_time_ns: u64,
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// The channel's id in the file.
    pub channel_id: u16,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// The payload.
    pub data: Vec<u8>,
}

/// Everything readable of a recording.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The run's metadata, if the file has it.
    pub meta: Option<RunMeta>,
    /// Channels by id.
    pub channels: BTreeMap<u16, LiveChannel>,
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// Whether the file ended properly (footer and closing magic).
    pub complete: bool,
    /// Where it stops being readable, if it does.
    pub damage: Option<Damage>,
}

impl Recording {
    /// The channel id of `topic`.
    pub fn channel_id(&self, topic: &str) -> Option<u16> {
        self.channels
            .iter()
            .find(|(_, c)| c.topic == topic)
            .map(|(id, _)| *id)
    }

    /// The messages of `topic`, in file order.
    pub fn topic<'a>(&'a self, topic: &str) -> impl Iterator<Item = &'a RecordedMessage> + 'a {
        let id = self.channel_id(topic);
        self.messages
            .iter()
            .filter(move |m| Some(m.channel_id) == id)
    }
}

/// Reads `path`. Damage is not an error: what was readable comes back with
/// [`Recording::damage`] set.
pub fn read(path: &Path) -> Result<Recording, ReadError> {
    let buf = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    let mut rec = Recording::default();
    let mut schemas: BTreeMap<u16, (String, String, String)> = BTreeMap::new();
    let mut off = mcap::MAGIC.len();
    let damage = |rec: &Recording, offset: usize, problem: String| Damage {
        path: path.to_path_buf(),
        offset: offset as u64,
        file_len: buf.len() as u64,
        problem,
        messages_read: rec.messages.len(),
        last_log_time_ns: rec.messages.last().map(|m| m.log_time_ns).unwrap_or(0),
    };
    loop {
        if off == buf.len() {
            rec.damage = Some(damage(&rec, off, "the file ends without a footer".into()));
            break;
        }
        if buf.len() - off < 9 {
            rec.damage = Some(damage(&rec, off, "a record header is cut off".into()));
            break;
        }
        let op = buf[off];
        let len = u64::from_le_bytes(buf[off + 1..off + 9].try_into().expect("8 bytes"));
        let body_start = off + 9;
        if len > (buf.len() - body_start) as u64 {
            rec.damage = Some(damage(
                &rec,
                off,
                format!(
                    "a record (opcode 0x{op:02x}) of {len} bytes is cut off after {} bytes",
                    buf.len() - body_start
                ),
            ));
            break;
        }
        let body = &buf[body_start..body_start + len as usize];
        let parsed = match mcap::read::parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                rec.damage = Some(damage(&rec, off, format!("record opcode 0x{op:02x}: {e}")));
                break;
            }
        };
        let next = body_start + len as usize;
        match parsed {
            McapRecord::Footer(_) => {
                rec.complete = buf[next..].starts_with(mcap::MAGIC);
                if !rec.complete {
                    rec.damage = Some(damage(
                        &rec,
                        next,
                        "no closing magic after the footer".into(),
                    ));
                }
                break;
            }
            McapRecord::Chunk { header, data } => {
                // A chunk is all or nothing: a damaged one adds no messages.
                match chunk_records(&header, &data) {
                    Ok(inner) => {
                        for r in inner {
                            take(&mut rec, &mut schemas, r);
                        }
                    }
                    Err(problem) => {
                        rec.damage = Some(damage(&rec, off, format!("chunk: {problem}")));
                        break;
                    }
                }
            }
            other => take(&mut rec, &mut schemas, owned(other)),
        }
        off = next;
    }
    Ok(rec)
}

/// The records of one chunk, decompressed and checked against the chunk's
/// CRC (the `mcap` crate's chunk reader does not check it, and a flipped
/// byte can decompress without complaint).
fn chunk_records(header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<Kept>, String> {
    let bytes: std::borrow::Cow<[u8]> = match header.compression.as_str() {
        "" => data.into(),
        "zstd" => zstd::bulk::decompress(data, header.uncompressed_size as usize)
            .map_err(|e| format!("zstd: {e}"))?
            .into(),
        other => return Err(format!("unsupported compression `{other}`")),
    };
    if bytes.len() as u64 != header.uncompressed_size {
        return Err(format!(
            "{} bytes decompressed, the header says {}",
            bytes.len(),
            header.uncompressed_size
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&bytes) != header.uncompressed_crc {
        return Err("CRC mismatch: the chunk's content is damaged".into());
    }
    let mut out = Vec::new();
    let mut off = 0;
    while off < bytes.len() {
        if bytes.len() - off < 9 {
            return Err(format!("a record header at chunk byte {off} is cut off"));
        }
        let op = bytes[off];
        let len = u64::from_le_bytes(bytes[off + 1..off + 9].try_into().expect("8 bytes"));
        let start = off + 9;
        if len > (bytes.len() - start) as u64 {
            return Err(format!("a record at chunk byte {off} runs past the chunk"));
        }
        let body = &bytes[start..start + len as usize];
        let r = mcap::read::parse_record(op, body)
            .map_err(|e| format!("record at chunk byte {off}: {e}"))?;
        out.push(owned(r));
        off = start + len as usize;
    }
    Ok(out)
}

/// The records this reader keeps, owning their data.
enum Kept {
    Schema(u16, String, String, Vec<u8>),
    Channel(mcap::records::Channel),
    Message(RecordedMessage),
    Metadata(mcap::records::Metadata),
    Other,
}

fn owned(r: McapRecord<'_>) -> Kept {
    match r {
        McapRecord::Schema { header, data } => {
            Kept::Schema(header.id, header.name, header.encoding, data.into_owned())
        }
        McapRecord::Channel(c) => Kept::Channel(c),
        McapRecord::Message { header, data } => Kept::Message(RecordedMessage {
            channel_id: header.channel_id,
            log_time_ns: header.log_time,
            data: data.into_owned(),
        }),
        McapRecord::Metadata(m) => Kept::Metadata(m),
        _ => Kept::Other,
    }
}

fn take(rec: &mut Recording, schemas: &mut BTreeMap<u16, (String, String, String)>, r: Kept) {
    match r {
        Kept::Schema(id, name, encoding, data) => {
            schemas.insert(
                id,
                (name, encoding, String::from_utf8_lossy(&data).into_owned()),
            );
        }
        Kept::Channel(c) => {
            let (schema_name, schema_encoding, schema) =
                schemas.get(&c.schema_id).cloned().unwrap_or_default();
            rec.channels.insert(
                c.id,
                LiveChannel {
                    topic: c.topic,
                    encoding: c.message_encoding,
                    schema_name,
                    schema_encoding,
                    schema,
                },
            );
        }
        Kept::Message(m) => rec.messages.push(m),
        Kept::Metadata(m) => {
            if m.name == RunMeta::NAME {
                rec.meta = RunMeta::from_map(&m.metadata);
            }
        }
        Kept::Other => {}
    }
}
