//! The recorder's file sink. The launcher's drain loop reads the iceoryx2
//! subscriptions (never a stage loop) and hands finished records to a writer
//! thread over a bounded crossbeam channel, so file I/O never holds up the
//! drain: if the disk falls behind by more than the channel's capacity, the
//! records that do not fit are dropped and counted (`recorder_dropped` in
//! `report.json`) instead of stalling it. Shutdown goes through
//! `crossbeam::select!` on a second channel; the writer drains what is queued
//! before it flushes and exits.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;

use crossbeam::channel::{Receiver, Sender, TrySendError, bounded};
use flowbound_messages::{SupplyLimit, ValveCommand};
use flowbound_model::units::m3s_to_lpm;

use crate::trace::{self, TraceRow};

/// A file could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct SinkError {
    /// The file.
    pub path: PathBuf,
    /// Why.
    pub source: std::io::Error,
}

/// One record for the run's files.
#[derive(Debug, Clone, Copy)]
pub enum Record {
    /// A complete trace row (`trace.csv`).
    Trace(TraceRow),
    /// A valve command as sent (`valve_commands.csv`).
    Valve(ValveCommand),
    /// A live supply limit (`supply_limits.csv`).
    Supply(SupplyLimit),
}

/// The writer thread and the channels that feed it.
pub struct FileSink {
    records: Sender<Record>,
    stop: Sender<()>,
    writer: JoinHandle<Result<(), SinkError>>,
    dropped: u64,
}

struct Files {
    trace: (PathBuf, BufWriter<File>),
    valves: (PathBuf, BufWriter<File>),
    supplies: (PathBuf, BufWriter<File>),
}

fn create(path: PathBuf, header: &str) -> Result<(PathBuf, BufWriter<File>), SinkError> {
    let err = |source| SinkError {
        path: path.clone(),
        source,
    };
    let mut w = BufWriter::new(File::create(&path).map_err(err)?);
    writeln!(w, "{header}").map_err(err)?;
    Ok((path, w))
}

impl Files {
    fn write(&mut self, r: &Record) -> Result<(), SinkError> {
        let (path, result) = match r {
            Record::Trace(row) => (&self.trace.0, row.write_csv(&mut self.trace.1)),
            Record::Valve(v) => {
                let w = &mut self.valves.1;
                let result = (|| {
                    write!(
                        w,
                        "{},{},{},{}",
                        v.header.tick, v.header.seq, v.header.published_ns, v.valid
                    )?;
                    for s in v.spool {
                        write!(w, ",{s:?}")?;
                    }
                    writeln!(w)
                })();
                (&self.valves.0, result)
            }
            Record::Supply(m) => (
                &self.supplies.0,
                writeln!(
                    self.supplies.1,
                    "{},{},{},{:?}",
                    m.header.tick,
                    m.header.seq,
                    m.header.published_ns,
                    m3s_to_lpm(m.limit_m3s)
                ),
            ),
        };
        result.map_err(|source| SinkError {
            path: path.clone(),
            source,
        })
    }

    fn flush(&mut self) -> Result<(), SinkError> {
        for (path, w) in [&mut self.trace, &mut self.valves, &mut self.supplies] {
            w.flush().map_err(|source| SinkError {
                path: path.clone(),
                source,
            })?;
        }
        Ok(())
    }
}

fn run_writer(
    mut files: Files,
    records: Receiver<Record>,
    stop: Receiver<()>,
) -> Result<(), SinkError> {
    loop {
        crossbeam::select! {
            recv(records) -> r => match r {
                Ok(r) => files.write(&r)?,
                Err(_) => break,
            },
            recv(stop) -> _ => {
                // Whatever is still queued goes to the files first.
                while let Ok(r) = records.try_recv() {
                    files.write(&r)?;
                }
                break;
            }
        }
    }
    files.flush()
}

impl FileSink {
    /// Creates the run's files in `out` (errors here, before anything runs)
    /// and starts the writer with room for `capacity` records.
    pub fn start(out: &Path, capacity: usize) -> Result<Self, SinkError> {
        let files = Files {
            trace: create(out.join("trace.csv"), &trace::header())?,
            valves: create(
                out.join("valve_commands.csv"),
                "tick,seq,published_ns,valid,spool_1,spool_2,spool_3,spool_4",
            )?,
            supplies: create(
                out.join("supply_limits.csv"),
                "tick,seq,published_ns,limit_lpm",
            )?,
        };
        let (records, records_rx) = bounded(capacity);
        let (stop, stop_rx) = bounded(1);
        let writer = std::thread::Builder::new()
            .name("fb-recorder-files".into())
            .spawn(move || run_writer(files, records_rx, stop_rx))
            .map_err(|source| SinkError {
                path: out.to_path_buf(),
                source,
            })?;
        Ok(FileSink {
            records,
            stop,
            writer,
            dropped: 0,
        })
    }

    /// Queues `record` without ever blocking; a full queue (or a writer that
    /// has failed, whose error [`FileSink::finish`] returns) drops it.
    pub fn send(&mut self, record: Record) {
        match self.records.try_send(record) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.dropped += 1,
        }
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Stops the writer once it has written everything queued; returns the
    /// records dropped, or the first write error.
    pub fn finish(self) -> Result<u64, SinkError> {
        let _ = self.stop.send(());
        match self.writer.join() {
            Ok(result) => result.map(|()| self.dropped),
            Err(_) => Err(SinkError {
                path: PathBuf::from("recorder"),
                source: std::io::Error::other("the file writer panicked"),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn everything_queued_is_written_before_the_stop() {
        let dir = std::env::temp_dir().join(format!("fb-sink-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut sink = FileSink::start(&dir, 10_000).unwrap();
        for tick in 0..5000 {
            sink.send(Record::Trace(TraceRow {
                tick,
                ..Default::default()
            }));
        }
        sink.send(Record::Valve(ValveCommand::neutral(Default::default())));
        assert_eq!(sink.finish().unwrap(), 0);
        let rows =
            trace::parse_csv(&std::fs::read_to_string(dir.join("trace.csv")).unwrap()).unwrap();
        assert_eq!(rows.len(), 5000);
        assert_eq!(rows[4999].tick, 4999);
        let valves = std::fs::read_to_string(dir.join("valve_commands.csv")).unwrap();
        assert_eq!(valves.lines().count(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let dir = std::env::temp_dir().join(format!("fb-sink-full-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut sink = FileSink::start(&dir, 4).unwrap();
        // Far more than the queue holds, as fast as possible: never blocks.
        for tick in 0..100_000 {
            sink.send(Record::Trace(TraceRow {
                tick,
                ..Default::default()
            }));
        }
        let dropped = sink.finish().unwrap();
        let rows =
            trace::parse_csv(&std::fs::read_to_string(dir.join("trace.csv")).unwrap()).unwrap();
        assert_eq!(
            rows.len() as u64 + dropped,
            100_000,
            "every record written or counted"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
