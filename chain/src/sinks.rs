//! The recorder's sinks. The launcher's drain loop reads the iceoryx2
//! subscriptions (never a stage loop) and hands the records it took in, as
//! one shared batch, to each sink (ten times a second, or each poll of 50 a
//! second when there are many or a live view waits) — the CSV files,
//! `run.mcap`, the live Foxglove server, the progress line — over that
//! sink's own bounded crossbeam channel. Each sink runs on its own thread,
//! so a slow disk or a stalled viewer holds up only itself: when its
//! channel is full, the batch that does not fit is dropped and its records
//! counted for that sink (`recorder_dropped` in `report.json`), and the
//! drain, and with it the stages, never wait. Batches, not single records,
//! because a wake-up per record would cost each sink thread two thousand
//! context switches a second. Shutdown goes through `crossbeam::select!` on
//! a second channel; a sink writes what is queued before it finishes.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, IsTerminal, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam::channel::{Receiver, Sender, TrySendError, bounded};
use flowbound_model::config::Boom;
use flowbound_model::units::m3s_to_lpm;
use flowbound_record::channels::{Ch, Encoder, Record, RunMeta, channels};
use flowbound_record::live::LiveServer;
use flowbound_record::mcap_out::McapRecorder;

use crate::trace::{self, CsvLine, TraceRow};

/// A sink failed.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{path}: {message}")]
pub struct SinkError {
    /// The file (or address) it writes.
    pub path: PathBuf,
    /// Why.
    pub message: String,
}

impl SinkError {
    fn io(path: &Path, e: std::io::Error) -> Self {
        SinkError {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}

/// Something that consumes records on its own thread.
pub trait Sink: Send + 'static {
    /// Takes one record.
    fn write(&mut self, record: &Record) -> Result<(), SinkError>;
    /// The drain's batch (10 to 50 a second) is written: a sink whose
    /// files a user may read while the run goes on puts them on disk here.
    fn batch_done(&mut self) -> Result<(), SinkError> {
        Ok(())
    }
    /// Flushes and closes, once everything queued has been written;
    /// returns the CPU time of any threads the sink ran itself, s (0 for
    /// most: the sink's own thread is measured by [`SinkThread`]).
    fn finish(self: Box<Self>) -> Result<f64, SinkError>;
}

/// A sink's thread and the channels that feed it.
pub struct SinkThread {
    name: String,
    /// It writes the run's bulk files (stopped when the recording must be).
    bulk: bool,
    records: Sender<Batch>,
    stop: Sender<()>,
    thread: JoinHandle<Result<f64, SinkError>>,
    dropped: u64,
}

/// The records of the drain's polls since its last hand-off, shared by
/// every sink.
pub type Batch = Arc<Vec<Record>>;

/// CPU time of the calling thread, s.
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime fills the struct we own.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Returns the CPU seconds the sink used (its thread and its own threads).
fn run_sink(
    mut sink: Box<dyn Sink>,
    records: Receiver<Batch>,
    stop: Receiver<()>,
) -> Result<f64, SinkError> {
    loop {
        crossbeam::select! {
            recv(records) -> b => match b {
                Ok(b) => {
                    for r in b.iter() {
                        sink.write(r)?;
                    }
                    sink.batch_done()?;
                }
                Err(_) => break,
            },
            recv(stop) -> _ => {
                // Whatever is still queued goes out first.
                while let Ok(b) = records.try_recv() {
                    for r in b.iter() {
                        sink.write(r)?;
                    }
                }
                break;
            }
        }
    }
    let own = sink.finish()?;
    Ok(thread_cpu_s() + own)
}

impl SinkThread {
    /// Starts `sink` on its own thread with room for `capacity` batches.
    pub fn start(name: &str, sink: Box<dyn Sink>, capacity: usize) -> Result<Self, SinkError> {
        let (records, records_rx) = bounded(capacity);
        let (stop, stop_rx) = bounded(1);
        let thread = std::thread::Builder::new()
            .name(format!("fb-sink-{name}"))
            .spawn(move || run_sink(sink, records_rx, stop_rx))
            .map_err(|e| SinkError::io(Path::new(name), e))?;
        Ok(SinkThread {
            name: name.to_string(),
            bulk: false,
            records,
            stop,
            thread,
            dropped: 0,
        })
    }

    /// Queues `batch` without ever blocking; a full queue (or a sink that
    /// has failed, whose error [`SinkThread::finish`] returns) drops it.
    pub fn send(&mut self, batch: &Batch) {
        match self.records.try_send(batch.clone()) {
            Ok(()) => {}
            Err(TrySendError::Full(b) | TrySendError::Disconnected(b)) => {
                self.dropped += b.len() as u64
            }
        }
    }

    /// Whether its thread has ended before being stopped: it failed.
    pub fn failed(&self) -> bool {
        self.thread.is_finished()
    }

    /// Stops the sink once it has written everything queued; returns the
    /// records it dropped and the CPU it used, or its error.
    pub fn finish(self) -> Result<SinkStats, SinkError> {
        let _ = self.stop.send(());
        match self.thread.join() {
            Ok(result) => result.map(|cpu_s| SinkStats {
                dropped: self.dropped,
                cpu_s,
            }),
            Err(_) => Err(SinkError {
                path: PathBuf::from(&self.name),
                message: "the sink's thread panicked".into(),
            }),
        }
    }
}

/// What a sink did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SinkStats {
    /// Records it could not keep up with, dropped.
    pub dropped: u64,
    /// CPU time it used, s.
    pub cpu_s: f64,
}

/// Every sink of a run: records collected, then one shared batch to each.
#[derive(Default)]
pub struct Sinks {
    threads: Vec<SinkThread>,
    pending: Vec<Record>,
    /// Sinks already stopped ([`Sinks::stop_bulk`]), with what they did.
    stopped: BTreeMap<String, SinkStats>,
}

impl Sinks {
    /// Adds a started sink.
    pub fn add(
        &mut self,
        name: &str,
        sink: Box<dyn Sink>,
        capacity: usize,
    ) -> Result<(), SinkError> {
        self.threads.push(SinkThread::start(name, sink, capacity)?);
        Ok(())
    }

    /// Adds a started sink that writes the run's bulk files: the one
    /// [`Sinks::stop_bulk`] stops.
    pub fn add_bulk(
        &mut self,
        name: &str,
        sink: Box<dyn Sink>,
        capacity: usize,
    ) -> Result<(), SinkError> {
        let mut t = SinkThread::start(name, sink, capacity)?;
        t.bulk = true;
        self.threads.push(t);
        Ok(())
    }

    /// The first bulk sink that has failed (its thread ended), by name.
    pub fn failed_bulk(&self) -> Option<&str> {
        self.threads
            .iter()
            .find(|t| t.bulk && t.failed())
            .map(|t| t.name.as_str())
    }

    /// Stops every bulk sink now, once it has written what is queued;
    /// the others go on. Returns the first error of one (the reason the
    /// caller reports; a stopped sink's error does not fail
    /// [`Sinks::finish`]).
    pub fn stop_bulk(&mut self) -> Option<SinkError> {
        self.flush();
        let (bulk, rest): (Vec<_>, Vec<_>) = std::mem::take(&mut self.threads)
            .into_iter()
            .partition(|t| t.bulk);
        self.threads = rest;
        let mut first = None;
        for t in bulk {
            let (name, dropped) = (t.name.clone(), t.dropped);
            let stats = t.finish().unwrap_or_else(|e| {
                first.get_or_insert(e);
                SinkStats {
                    dropped,
                    cpu_s: 0.0,
                }
            });
            self.stopped.insert(name, stats);
        }
        first
    }

    /// Records waiting for the next [`Sinks::flush`].
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Adds `record` to the next batch.
    pub fn send(&mut self, record: Record) {
        self.pending.push(record);
    }

    /// Hands the records added since the last flush to every sink (never
    /// blocks).
    pub fn flush(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        // The next batch starts at this one's size: growing a vector of
        // thousands of records by doubling costs more than filling it.
        let next = Vec::with_capacity(self.pending.len() + self.pending.len() / 4);
        let batch: Batch = Arc::new(std::mem::replace(&mut self.pending, next));
        for t in &mut self.threads {
            t.send(&batch);
        }
    }

    /// Stops every sink; returns what each did, by name, or the first error
    /// (after every sink has been stopped).
    pub fn finish(mut self) -> Result<BTreeMap<String, SinkStats>, SinkError> {
        self.flush();
        let mut dropped = BTreeMap::new();
        let mut first_error = None;
        let finished = std::mem::take(&mut self.threads)
            .into_iter()
            .map(|t| (t.name.clone(), t.finish()));
        let stopped = std::mem::take(&mut self.stopped)
            .into_iter()
            .map(|(n, s)| (n, Ok(s)));
        for (name, result) in stopped.chain(finished) {
            match result {
                Ok(stats) => {
                    dropped.insert(name, stats);
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        match first_error {
            None => Ok(dropped),
            Some(e) => Err(e),
        }
    }
}

impl Drop for Sinks {
    /// Not finished (an error ended the run): what is pending still goes
    /// to the sink threads, which write it out as their channels close.
    fn drop(&mut self) {
        self.flush();
    }
}

/// `trace.csv`, `valve_commands.csv` and `supply_limits.csv`: the path's
/// run, up to the cycle that completes it. A run that goes on past its path
/// (`--duration` longer than the path, a whole shift) keeps its later
/// cycles in `run.mcap` only, so the CSV files, which the end of the run
/// reads back whole for the summary and plots, stay the size of the path.
pub struct FileSink {
    /// The path has completed: nothing more is written.
    done: bool,
    dt_s: f64,
    /// The machine's joints: the per-joint columns written.
    joints: usize,
    trace: (PathBuf, BufWriter<File>),
    valves: (PathBuf, BufWriter<File>),
    supplies: (PathBuf, BufWriter<File>),
    /// `trace.csv`'s line, kept from row to row (it remembers each field).
    trace_line: Box<CsvLine>,
    /// The valve and supply files' line.
    line: Box<CsvLine>,
    /// Bytes the three files hold (headers included).
    written: u64,
    /// `[record] csv_mb`: at this many the files end (the line that
    /// reaches it is the last).
    max_bytes: u64,
}

/// Bytes each CSV file buffers between writes.
const CSV_BUFFER_BYTES: usize = 1 << 20;

fn create(path: PathBuf, header: &str) -> Result<(PathBuf, BufWriter<File>), SinkError> {
    // A large buffer, written out after each batch (`batch_done`): at
    // 10 kHz `trace.csv` grows 6 MB a second, and each write is a system
    // call and a page-cache walk.
    let file = File::create(&path).map_err(|e| SinkError::io(&path, e))?;
    let mut w = BufWriter::with_capacity(CSV_BUFFER_BYTES, file);
    writeln!(w, "{header}").map_err(|e| SinkError::io(&path, e))?;
    Ok((path, w))
}

impl FileSink {
    /// Creates the files in `out` for a machine of `joints` joints, to hold
    /// `max_bytes` together (errors here, before anything runs).
    pub fn create(out: &Path, dt_s: f64, joints: usize, max_bytes: u64) -> Result<Self, SinkError> {
        let spools: String = (1..=joints).map(|k| format!(",spool_{k}")).collect();
        let headers = [
            trace::header(joints),
            format!("tick,seq,published_ns,valid{spools}"),
            "tick,seq,published_ns,limit_lpm".to_string(),
        ];
        let written = headers.iter().map(|h| h.len() as u64 + 1).sum();
        Ok(FileSink {
            done: false,
            dt_s,
            joints,
            trace: create(out.join("trace.csv"), &headers[0])?,
            valves: create(out.join("valve_commands.csv"), &headers[1])?,
            supplies: create(out.join("supply_limits.csv"), &headers[2])?,
            trace_line: Box::default(),
            line: Box::default(),
            written,
            max_bytes,
        })
    }
}

impl Sink for FileSink {
    fn write(&mut self, r: &Record) -> Result<(), SinkError> {
        if self.done || self.written >= self.max_bytes {
            return Ok(());
        }
        let (path, result) = match r {
            Record::Cycle(c) => {
                self.done = c.progress.complete != 0;
                let row = TraceRow {
                    // The file's columns, whatever a message claims.
                    joints: self.joints,
                    ..TraceRow::from_cycle(self.dt_s, c)
                };
                (
                    &self.trace.0,
                    row.write_csv_with(&mut self.trace_line, &mut self.trace.1),
                )
            }
            Record::Valve(v) => {
                let line = &mut self.line;
                line.start(v.header.tick);
                line.u64(v.header.seq);
                line.u64(v.header.published_ns);
                line.u64(v.valid as u64);
                for s in &v.spool[..self.joints.min(v.spool.len())] {
                    line.f64(*s);
                }
                (&self.valves.0, line.end(&mut self.valves.1))
            }
            Record::Supply(m) => {
                let line = &mut self.line;
                line.start(m.header.tick);
                line.u64(m.header.seq);
                line.u64(m.header.published_ns);
                line.f64(m3s_to_lpm(m.limit_m3s));
                (&self.supplies.0, line.end(&mut self.supplies.1))
            }
            Record::Event(_) | Record::Latency(_) | Record::Raw(_) | Record::Keyframe(_) => {
                return Ok(());
            }
        };
        result.map_err(|e| SinkError::io(path, e))?;
        self.written += match r {
            Record::Cycle(_) => self.trace_line.len(),
            _ => self.line.len(),
        } as u64;
        Ok(())
    }

    fn batch_done(&mut self) -> Result<(), SinkError> {
        // What a batch holds is on disk when the sink has written it,
        // whatever the rate.
        for (path, w) in [&mut self.trace, &mut self.valves, &mut self.supplies] {
            w.flush().map_err(|e| SinkError::io(path, e))?;
        }
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> Result<f64, SinkError> {
        self.batch_done()?;
        Ok(0.0)
    }
}

/// `run.mcap`.
pub struct McapSink(McapRecorder);

impl McapSink {
    /// Creates `path` (errors here, before anything runs).
    pub fn create(
        path: &Path,
        boom: &Boom,
        meta: &RunMeta,
        (encoding, segment_bytes): (flowbound_record::config::Encoding, Option<u64>),
        decisions: Option<flowbound_record::mcap_out::Decisions>,
    ) -> Result<Self, SinkError> {
        let mut r = McapRecorder::create_segmented(path, boom, meta, encoding, segment_bytes)
            .map_err(|e| SinkError {
                path: e.path,
                message: e.source.to_string(),
            })?;
        if let Some(d) = decisions {
            r.keep_decisions(d).map_err(|e| SinkError {
                path: e.path,
                message: e.source.to_string(),
            })?;
        }
        Ok(McapSink(r))
    }
}

impl Sink for McapSink {
    fn write(&mut self, r: &Record) -> Result<(), SinkError> {
        self.0.write(r).map_err(|e| SinkError {
            path: e.path,
            message: e.source.to_string(),
        })
    }

    fn finish(self: Box<Self>) -> Result<f64, SinkError> {
        self.0.finish().map(|_| 0.0).map_err(|e| SinkError {
            path: e.path,
            message: e.source.to_string(),
        })
    }
}

/// The shortest interval between two messages of one channel sent to live
/// viewers, ns: a viewer redraws at 50 Hz at most, and the 1 kHz topics would
/// cost every viewer twenty times the bandwidth for nothing. The scene,
/// events and latency pass as they come (they are already slow).
pub const LIVE_TOPIC_INTERVAL_NS: u64 = 20_000_000;

/// The live Foxglove WebSocket server, fed the same channels as `run.mcap`,
/// throttled for viewers.
pub struct LiveSink {
    server: Option<LiveServer>,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
    encoder: Encoder,
    last_sent_ns: [Option<u64>; flowbound_record::channels::TOPICS.len()],
}

impl LiveSink {
    /// Binds `addr` (errors here, before anything runs).
    pub fn bind(addr: SocketAddr, boom: &Boom, name: &str) -> Result<Self, SinkError> {
        let server = LiveServer::bind(addr, name, channels()).map_err(|e| SinkError {
            path: PathBuf::from(addr.to_string()),
            message: e.to_string(),
        })?;
        Ok(LiveSink {
            server: Some(server),
            dropped: Default::default(),
            encoder: Encoder::new(boom),
            last_sent_ns: Default::default(),
        })
    }

    /// The address viewers connect to.
    pub fn local_addr(&self) -> SocketAddr {
        self.server.as_ref().expect("running").local_addr()
    }

    /// Where the messages the server dropped for slow viewers are counted
    /// (set when the sink finishes).
    pub fn dropped_counter(&self) -> std::sync::Arc<std::sync::atomic::AtomicU64> {
        self.dropped.clone()
    }
}

/// Whether a throttled channel may send at `t_ns`.
fn throttle(last: &mut Option<u64>, ch: Ch, t_ns: u64) -> bool {
    let throttled = matches!(
        ch,
        Ch::JointState
            | Ch::VelocityDemand
            | Ch::PathProgress
            | Ch::VelocityCommand
            | Ch::FlowDiagnostics
            | Ch::ValveCommand
    );
    if throttled
        && let Some(prev) = *last
        && t_ns < prev.saturating_add(LIVE_TOPIC_INTERVAL_NS)
    {
        return false;
    }
    *last = Some(t_ns);
    true
}

impl Sink for LiveSink {
    fn write(&mut self, r: &Record) -> Result<(), SinkError> {
        let server = self.server.as_ref().expect("running");
        // Nobody watching: the encoder still follows the run (the trail, the
        // events' state), but nothing is encoded.
        let watching = server.clients() > 0;
        let last = &mut self.last_sent_ns;
        self.encoder.encode(
            r,
            &mut |ch, t| watching && throttle(&mut last[ch as usize], ch, t),
            &mut |ch, t, payload| server.publish(ch as usize, t, payload),
        );
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> Result<f64, SinkError> {
        // The server's own threads (accept, one per viewer), before they go.
        let cpu_s = threads_cpu_s("live-");
        if let Some(s) = self.server.take() {
            self.dropped
                .store(s.dropped(), std::sync::atomic::Ordering::Relaxed);
            s.shutdown();
        }
        Ok(cpu_s)
    }
}

/// CPU seconds of this process's live threads whose name starts with
/// `prefix` (from `/proc/self/task`).
fn threads_cpu_s(prefix: &str) -> f64 {
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let mut total = 0.0;
    for t in tasks.flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        if !comm.starts_with(prefix) {
            continue;
        }
        let stat = std::fs::read_to_string(t.path().join("stat")).unwrap_or_default();
        // After the ")" closing the name: state is field 3, utime 14, stime 15.
        if let Some((_, rest)) = stat.rsplit_once(')') {
            let f: Vec<&str> = rest.split_whitespace().collect();
            let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
            total += (ticks(11) + ticks(12)) / hz;
        }
    }
    total
}

/// The status line on stderr: path progress, flow against the limit,
/// `s_dot`, cycles without a complete record.
pub struct ProgressSink {
    dt_s: f64,
    end_s: f64,
    tty: bool,
    every: Duration,
    last_print: Instant,
    last_tick: Option<u64>,
    missed: u64,
    printed: bool,
}

impl ProgressSink {
    /// A status line for `boom`'s path.
    pub fn new(boom: &Boom) -> Self {
        let tty = std::io::stderr().is_terminal();
        ProgressSink {
            dt_s: boom.dt_s,
            end_s: boom.path.end_s(),
            tty,
            every: Duration::from_millis(if tty { 100 } else { 2000 }),
            last_print: Instant::now(),
            last_tick: None,
            missed: 0,
            printed: false,
        }
    }
}

impl Sink for ProgressSink {
    fn write(&mut self, r: &Record) -> Result<(), SinkError> {
        let Record::Cycle(c) = r else { return Ok(()) };
        let tick = c.state.header.tick;
        if let Some(last) = self.last_tick
            && tick > last + 1
        {
            self.missed += tick - last - 1;
        }
        self.last_tick = Some(tick);
        if self.last_print.elapsed() < self.every {
            return Ok(());
        }
        self.last_print = Instant::now();
        let line = format!(
            "t {:6.2} s  path {:5.1} %  s_dot {:5.3}  flow {:5.1} / {:5.1} l/min  cycles missed {}",
            tick as f64 * self.dt_s,
            100.0 * c.progress.s / self.end_s,
            c.command.s_dot,
            m3s_to_lpm(c.diagnostics.flow_cmd_total_m3s),
            m3s_to_lpm(c.diagnostics.pump_limit_m3s),
            self.missed
        );
        if self.tty {
            eprint!("\r{line}");
        } else {
            eprintln!("{line}");
        }
        self.printed = true;
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<f64, SinkError> {
        if self.tty && self.printed {
            eprintln!();
        }
        Ok(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_messages::ValveCommand;
    use flowbound_record::channels::Cycle;

    fn cycle(tick: u64) -> Record {
        let mut c = Cycle::default();
        c.state.header.tick = tick;
        Record::Cycle(Box::new(c))
    }

    #[test]
    fn everything_queued_is_written_before_the_stop() {
        let dir = std::env::temp_dir().join(format!("fb-sink-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut sinks = Sinks::default();
        sinks
            .add(
                "files",
                Box::new(FileSink::create(&dir, 0.001, 4, u64::MAX).unwrap()),
                10_000,
            )
            .unwrap();
        for tick in 0..5000 {
            sinks.send(cycle(tick));
        }
        sinks.send(Record::Valve(ValveCommand::neutral(Default::default())));
        assert_eq!(sinks.finish().unwrap()["files"].dropped, 0);
        let rows =
            trace::parse_csv(&std::fs::read_to_string(dir.join("trace.csv")).unwrap()).unwrap();
        assert_eq!(rows.len(), 5000);
        assert_eq!(rows[4999].tick, 4999);
        let valves = std::fs::read_to_string(dir.join("valve_commands.csv")).unwrap();
        assert_eq!(valves.lines().count(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A sink that takes its time, like a disk that has fallen behind.
    struct Slow(std::sync::Arc<std::sync::atomic::AtomicU64>);
    impl Sink for Slow {
        fn write(&mut self, _: &Record) -> Result<(), SinkError> {
            std::thread::sleep(Duration::from_micros(200));
            self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            Ok(())
        }
        fn finish(self: Box<Self>) -> Result<f64, SinkError> {
            Ok(0.0)
        }
    }

    #[test]
    fn a_slow_sink_drops_and_counts_for_itself_only() {
        let dir = std::env::temp_dir().join(format!("fb-sink-slow-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let written = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let mut sinks = Sinks::default();
        sinks
            .add(
                "files",
                Box::new(FileSink::create(&dir, 0.001, 4, u64::MAX).unwrap()),
                1 << 17,
            )
            .unwrap();
        sinks
            .add("slow", Box::new(Slow(written.clone())), 4)
            .unwrap();
        // Far more than the slow queue holds, as fast as possible: never blocks.
        for tick in 0..100_000 {
            sinks.send(cycle(tick));
            // Batches of 1: the worst case for the queues.
            sinks.flush();
        }
        let dropped: BTreeMap<String, u64> = sinks
            .finish()
            .unwrap()
            .into_iter()
            .map(|(k, v)| (k, v.dropped))
            .collect();
        let rows =
            trace::parse_csv(&std::fs::read_to_string(dir.join("trace.csv")).unwrap()).unwrap();
        assert_eq!(rows.len(), 100_000, "the fast sink lost nothing");
        assert_eq!(dropped["files"], 0);
        assert!(dropped["slow"] > 0);
        assert_eq!(
            written.load(std::sync::atomic::Ordering::Relaxed) + dropped["slow"],
            100_000,
            "every record written or counted"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_live_throttle_passes_50_hz_of_a_topic_and_everything_slow() {
        let mut last = None;
        let sent = (0..1000u64)
            .filter(|k| throttle(&mut last, Ch::FlowDiagnostics, k * 1_000_000))
            .count();
        assert_eq!(sent, 50);
        let mut last = None;
        assert!((0..10u64).all(|k| throttle(&mut last, Ch::Events, k)));
    }
}
