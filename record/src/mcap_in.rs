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
    /// Channels by id. A protobuf channel's schema (a binary
    /// `FileDescriptorSet`) is held base64-encoded, as the Foxglove
    /// WebSocket protocol advertises it.
    pub channels: BTreeMap<u16, LiveChannel>,
    /// The type each protobuf topic channel was written from
    /// ([`crate::proto::TYPE_KEY`] of its metadata), by channel id.
    pub channel_types: BTreeMap<u16, String>,
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// Whether the file ended properly (footer and closing magic).
    pub complete: bool,
    /// Where it stops being readable, if it does.
    pub damage: Option<Damage>,
    /// Leading segments of the run that are gone (deleted to keep the
    /// latest `[record] max_mb`): 0 when the recording holds the run's
    /// start.
    pub missing_segments: u32,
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

/// The recording segments of the run folder `dir`, in order: `run.mcap`,
/// `run-2.mcap`, `run-3.mcap`, … (those present: a ring may have deleted
/// the first ones), with each one's number.
pub fn numbered_segments(dir: &Path) -> Vec<(u32, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<(u32, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let n = if name == "run.mcap" {
                1
            } else {
                name.strip_prefix("run-")?
                    .strip_suffix(".mcap")?
                    .parse::<u32>()
                    .ok()
                    .filter(|n| *n >= 2)?
            };
            Some((n, e.path()))
        })
        .collect();
    found.sort();
    found
}

/// [`numbered_segments`] without the numbers.
pub fn segments(dir: &Path) -> Vec<PathBuf> {
    numbered_segments(dir).into_iter().map(|(_, p)| p).collect()
}

/// The files of a recording, as [`run_files`] finds them.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RunFiles {
    /// The files to read, in order.
    pub files: Vec<PathBuf>,
    /// Leading segments that are gone (a ring deleted them).
    pub missing_leading: u32,
    /// The first segment missing after the first one present, if any: the
    /// files stop before it.
    pub gap: Option<u32>,
}

/// The files of the recording `target` names, in order: a run folder's
/// segments (its `run.mcap` alone if there are none, so the error names
/// it) up to the first gap, or the one file given.
pub fn run_files(target: &Path) -> RunFiles {
    if !target.is_dir() {
        return RunFiles {
            files: vec![target.to_path_buf()],
            ..RunFiles::default()
        };
    }
    let found = numbered_segments(target);
    let Some((first, _)) = found.first() else {
        return RunFiles {
            files: vec![target.join("run.mcap")],
            ..RunFiles::default()
        };
    };
    let mut files = Vec::new();
    let mut gap = None;
    for (i, (n, p)) in found.iter().enumerate() {
        if *n != first + i as u32 {
            gap = Some(first + i as u32);
            break;
        }
        files.push(p.clone());
    }
    RunFiles {
        files,
        missing_leading: first - 1,
        gap,
    }
}

/// Reads the recording `target` names (a run folder: every segment, as one
/// recording; or one `.mcap` file). Channels are matched by topic across
/// segments. Reading stops at the first damage: a damaged segment, a later
/// segment that is not readable at all, or a missing one.
pub fn read_run(target: &Path) -> Result<Recording, ReadError> {
    let found = run_files(target);
    let mut all = Recording {
        missing_segments: found.missing_leading,
        ..Recording::default()
    };
    for (i, file) in found.files.iter().enumerate() {
        let rec = match read(file) {
            Ok(rec) => rec,
            // The first file must be one; a later one that is not (a
            // launcher killed as it opened it) is where the run ends.
            Err(e) if i > 0 => {
                all.damage = Some(Damage {
                    path: file.clone(),
                    offset: 0,
                    file_len: std::fs::metadata(file).map_or(0, |m| m.len()),
                    problem: e.to_string(),
                    messages_read: all.messages.len(),
                    last_log_time_ns: all.messages.last().map_or(0, |m| m.log_time_ns),
                });
                all.complete = false;
                break;
            }
            Err(e) => return Err(e),
        };
        if i == 0 {
            all.meta = rec.meta.clone();
        }
        // This segment's channel ids onto the first's, by topic.
        let mut remap = BTreeMap::new();
        for (id, ch) in &rec.channels {
            let global = match all.channel_id(&ch.topic) {
                Some(g) => g,
                None => {
                    let g = all.channels.keys().next_back().map_or(0, |k| k + 1);
                    all.channels.insert(g, ch.clone());
                    if let Some(t) = rec.channel_types.get(id) {
                        all.channel_types.insert(g, t.clone());
                    }
                    g
                }
            };
            remap.insert(*id, global);
        }
        all.messages
            .extend(rec.messages.into_iter().filter_map(|mut m| {
                m.channel_id = *remap.get(&m.channel_id)?;
                Some(m)
            }));
        all.complete = rec.complete;
        if rec.damage.is_some() {
            all.damage = rec.damage;
            all.complete = false;
            break;
        }
    }
    if all.damage.is_none()
        && let Some(n) = found.gap
    {
        let missing = target.join(format!("run-{n}.mcap"));
        all.damage = Some(Damage {
            path: missing,
            offset: 0,
            file_len: 0,
            problem: format!("segment {n} is missing; the later segments are not read"),
            messages_read: all.messages.len(),
            last_log_time_ns: all.messages.last().map_or(0, |m| m.log_time_ns),
        });
        all.complete = false;
    }
    Ok(all)
}

/// Reads `path`. Damage is not an error: what was readable comes back with
/// [`Recording::damage`] set.
pub fn read(path: &Path) -> Result<Recording, ReadError> {
    read_only(path, &|_| true)
}

/// Reads `path` keeping only the messages of the channels `wanted` accepts
/// (every channel is still listed). A reader that needs a few channels of a
/// long run skips copying the rest.
pub fn read_only(
    path: &Path,
    wanted: &dyn Fn(&LiveChannel) -> bool,
) -> Result<Recording, ReadError> {
    let mut messages = Vec::new();
    let mut rec = visit(path, wanted, &mut |channel_id, _, log_time_ns, data| {
        messages.push(RecordedMessage {
            channel_id,
            log_time_ns,
            data: data.to_vec(),
        })
    })?;
    rec.messages = messages;
    Ok(rec)
}

/// What [`visit`] calls for each message: channel id, channel, log time
/// (ns), payload.
pub type OnMessage<'a> = dyn FnMut(u16, &LiveChannel, u64, &[u8]) + 'a;

/// Reads `path` and hands each message of a channel `wanted` accepts to
/// `on_message(channel id, channel, log time ns, payload)` as it is read,
/// without copying it (resim decodes the raw channels straight from the
/// chunks); a message of a channel not (yet) defined is skipped. The
/// returned recording has the metadata, channels and damage, and no
/// messages. A chunk is all or nothing: a damaged one hands over nothing.
pub fn visit(
    path: &Path,
    wanted: &dyn Fn(&LiveChannel) -> bool,
    on_message: &mut OnMessage<'_>,
) -> Result<Recording, ReadError> {
    let buf = read_mcap_bytes(path)?;
    let mut rec = Recording::default();
    let mut schemas: BTreeMap<u16, (String, String, String)> = BTreeMap::new();
    let mut dctx = None;
    let mut off = mcap::MAGIC.len();
    // Messages handed over so far, and the last one's log time.
    let mut seen = (0usize, 0u64);
    let mut on_message = |id: u16, channel: &LiveChannel, t: u64, data: &[u8]| {
        seen = (seen.0 + 1, t);
        if wanted(channel) {
            on_message(id, channel, t, data)
        }
    };
    let damage = |seen: (usize, u64), offset: usize, problem: String| Damage {
        path: path.to_path_buf(),
        offset: offset as u64,
        file_len: buf.len() as u64,
        problem,
        messages_read: seen.0,
        last_log_time_ns: seen.1,
    };
    loop {
        let (op, body, next) = match record_at(&buf, off) {
            Ok(r) => r,
            Err(problem) => {
                rec.damage = Some(damage(seen, off, problem));
                break;
            }
        };
        let parsed = match mcap::read::parse_record(op, body) {
            Ok(r) => r,
            Err(e) => {
                rec.damage = Some(damage(seen, off, format!("record opcode 0x{op:02x}: {e}")));
                break;
            }
        };
        match parsed {
            McapRecord::Footer(_) => {
                rec.complete = buf[next..].starts_with(mcap::MAGIC);
                if !rec.complete {
                    rec.damage = Some(damage(
                        seen,
                        next,
                        "no closing magic after the footer".into(),
                    ));
                }
                break;
            }
            McapRecord::Chunk { header, data } => {
                // A chunk is all or nothing: a damaged one adds no messages.
                let channels = &rec.channels;
                let skip = |id: u16| channels.get(&id).is_some_and(|c| !wanted(c));
                // The message indexes after a chunk name its channels: a
                // chunk of unwanted channels only is not even decompressed.
                let indexed = indexed_channels(&buf, next);
                if !indexed.is_empty() && indexed.iter().all(|id| skip(*id)) {
                    off = next;
                    continue;
                }
                let bytes = match decompress(&header, &data, &mut dctx) {
                    Ok(b) => b,
                    Err(problem) => {
                        rec.damage = Some(damage(seen, off, format!("chunk: {problem}")));
                        break;
                    }
                };
                match chunk_records(&bytes, &skip) {
                    Ok(inner) => {
                        for r in inner {
                            take(&mut rec, &mut schemas, r, &mut on_message);
                        }
                    }
                    Err(problem) => {
                        rec.damage = Some(damage(seen, off, format!("chunk: {problem}")));
                        break;
                    }
                }
            }
            McapRecord::Message { header, data } => {
                if let Some(c) = rec.channels.get(&header.channel_id) {
                    on_message(header.channel_id, c, header.log_time, &data);
                }
            }
            other => take(&mut rec, &mut schemas, owned(other), &mut on_message),
        }
        off = next;
    }
    Ok(rec)
}

/// The bytes of the MCAP file `path`: an error unless it starts with the
/// MCAP magic.
fn read_mcap_bytes(path: &Path) -> Result<Vec<u8>, ReadError> {
    let buf = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    Ok(buf)
}

/// The record at `off`: its opcode, its body and where the next one
/// starts; or what is wrong with it (the file ends, the record is cut off).
fn record_at(buf: &[u8], off: usize) -> Result<(u8, &[u8], usize), String> {
    if off == buf.len() {
        return Err("the file ends without a footer".into());
    }
    if buf.len() - off < 9 {
        return Err("a record header is cut off".into());
    }
    let op = buf[off];
    let len = u64::from_le_bytes(buf[off + 1..off + 9].try_into().expect("8 bytes"));
    let body_start = off + 9;
    if len > (buf.len() - body_start) as u64 {
        return Err(format!(
            "a record (opcode 0x{op:02x}) of {len} bytes is cut off after {} bytes",
            buf.len() - body_start
        ));
    }
    let next = body_start + len as usize;
    Ok((op, &buf[body_start..next], next))
}

/// The channels of the message index records that start at `off` (those
/// a writer puts right after each chunk); empty if there are none.
fn indexed_channels(buf: &[u8], mut off: usize) -> Vec<u16> {
    let mut ids = Vec::new();
    while buf.len().saturating_sub(off) >= 11 && buf[off] == mcap::records::op::MESSAGE_INDEX {
        let len = u64::from_le_bytes(buf[off + 1..off + 9].try_into().expect("8 bytes"));
        ids.push(u16::from_le_bytes([buf[off + 9], buf[off + 10]]));
        off = off.saturating_add(9).saturating_add(len as usize);
    }
    ids
}

/// One chunk's content, decompressed and checked against the chunk's CRC
/// (the `mcap` crate's chunk reader does not check it, and a flipped byte
/// can decompress without complaint). `dctx`: a decompressor to reuse.
fn decompress(
    header: &mcap::records::ChunkHeader,
    data: &[u8],
    dctx: &mut Option<zstd::bulk::Decompressor<'static>>,
) -> Result<Vec<u8>, String> {
    let bytes: Vec<u8> = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => {
            if dctx.is_none() {
                *dctx = Some(zstd::bulk::Decompressor::new().map_err(|e| format!("zstd: {e}"))?);
            }
            let d = dctx.as_mut().expect("just made");
            d.decompress(data, header.uncompressed_size as usize)
                .map_err(|e| format!("zstd: {e}"))?
        }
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
    Ok(bytes)
}

/// The records of one decompressed chunk; messages of channels `skip`
/// names are left out unparsed.
fn chunk_records<'a>(bytes: &'a [u8], skip: &dyn Fn(u16) -> bool) -> Result<Vec<Kept<'a>>, String> {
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
        // A message opens with its channel id: skip unwanted ones unparsed.
        if op == mcap::records::op::MESSAGE
            && body.len() >= 2
            && skip(u16::from_le_bytes([body[0], body[1]]))
        {
            off = start + len as usize;
            continue;
        }
        if op == mcap::records::op::MESSAGE {
            // Channel id (2), sequence (4), log time (8), publish time (8), data.
            if body.len() < 22 {
                return Err(format!("a message at chunk byte {off} is cut off"));
            }
            let id = u16::from_le_bytes([body[0], body[1]]);
            let t = u64::from_le_bytes(body[6..14].try_into().expect("8 bytes"));
            out.push(Kept::Message(id, t, &body[22..]));
            off = start + len as usize;
            continue;
        }
        let r = mcap::read::parse_record(op, body)
            .map_err(|e| format!("record at chunk byte {off}: {e}"))?;
        out.push(owned(r));
        off = start + len as usize;
    }
    Ok(out)
}

/// The records this reader keeps; a message borrows its payload from the
/// chunk (or file) it is in.
enum Kept<'a> {
    Schema(u16, String, String, Vec<u8>),
    Channel(mcap::records::Channel),
    Message(u16, u64, &'a [u8]),
    Metadata(mcap::records::Metadata),
    Other,
}

/// A record other than a message, owning its data (messages are handed
/// over where they are read).
fn owned(r: McapRecord<'_>) -> Kept<'static> {
    match r {
        McapRecord::Schema { header, data } => {
            Kept::Schema(header.id, header.name, header.encoding, data.into_owned())
        }
        McapRecord::Channel(c) => Kept::Channel(c),
        McapRecord::Metadata(m) => Kept::Metadata(m),
        _ => Kept::Other,
    }
}

fn take(
    rec: &mut Recording,
    schemas: &mut BTreeMap<u16, (String, String, String)>,
    r: Kept<'_>,
    on_message: &mut OnMessage<'_>,
) {
    match r {
        Kept::Schema(id, name, encoding, data) => {
            let text = if encoding == crate::proto::ENCODING {
                use base64::Engine as _;
                base64::engine::general_purpose::STANDARD.encode(&data)
            } else {
                String::from_utf8_lossy(&data).into_owned()
            };
            schemas.insert(id, (name, encoding, text));
        }
        Kept::Channel(c) => {
            if let Some(t) = c.metadata.get(crate::proto::TYPE_KEY) {
                rec.channel_types.insert(c.id, t.clone());
            }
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
        Kept::Message(id, t, data) => {
            if let Some(c) = rec.channels.get(&id) {
                on_message(id, c, t, data);
            }
        }
        Kept::Metadata(m) => {
            if m.name == RunMeta::NAME {
                rec.meta = RunMeta::from_map(&m.metadata);
            }
        }
        Kept::Other => {}
    }
}
