//! The launcher's recorder: every message of the run taken in over
//! iceoryx2, assembled into trace rows in tick order, and handed to the
//! sinks (files, MCAP, live view, progress line).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use flowbound_ipc::{IpcConfig, IpcNode, Receiver};
use flowbound_messages::{
    BUNDLE_STEPS, CycleBundle, FlowDiagnostics, JointState, Keyframe, OperatorDemand, PathProgress,
    PlantTick, SensorFrame, StepRecord, SupplyLimit, ValveCommand, VelocityCommand, VelocityDemand,
    bundled,
};
use flowbound_model::config::{Boom, PlantKind};
use flowbound_record::channels::{Cycle, Record, RunMeta};
use flowbound_record::config::{Keep, OnFull, Outputs, RecordConfig};
use flowbound_record::events::{Event, Level};
use flowbound_record::mcap_out::Decisions;
use flowbound_record::raw::RawMessage;
use flowbound_rundir::RecordingStopped;
use flowbound_runtime::config::Deployment;
use flowbound_stage::{InputFault, Outcome};

use super::options::{LaunchError, LaunchOptions};
use crate::sinks::{FileSink, LiveSink, McapSink, ProgressSink, Sinks};
use crate::trace::TraceRow;

/// A row waiting for its last message: its cycle filled in place (and
/// handed to the sinks as it is, no copy) and which parts have come.
#[derive(Default)]
struct PendingRow {
    has: u8,
    cycle: Box<Cycle>,
}

/// The parts of a [`PendingRow`], a bit each.
mod part {
    pub(super) const STATE: u8 = 1;
    pub(super) const DEMAND: u8 = 2;
    pub(super) const COMMAND: u8 = 4;
    pub(super) const DIAGNOSTICS: u8 = 8;
    pub(super) const VALVE: u8 = 16;
    pub(super) const PROGRESS: u8 = 32;
    /// Every part: the row is complete.
    pub(super) const ALL: u8 = 63;
    /// What a row a later one may overtake has: a cycle that ran.
    pub(super) const RAN: u8 = STATE | VALVE | PROGRESS;
}

impl PendingRow {
    fn has(&self, parts: u8) -> bool {
        self.has & parts == parts
    }
}

/// When the latest frames were published, by tick: the last
/// [`FrameTimes::TICKS`] of them, in a fixed ring, so a chain that stops
/// answering grows nothing over a shift.
struct FrameTimes {
    slots: Box<[(u64, u64)]>,
}

impl FrameTimes {
    /// Ticks kept: over a second at 10 kHz, many polls.
    const TICKS: usize = 1 << 14;

    fn new() -> Self {
        FrameTimes {
            slots: vec![(u64::MAX, 0); Self::TICKS].into_boxed_slice(),
        }
    }

    fn insert(&mut self, tick: u64, published_ns: u64) {
        self.slots[tick as usize % Self::TICKS] = (tick, published_ns);
    }

    /// The publication time of the frame of `tick`, if it is still kept.
    fn get(&self, tick: u64) -> Option<u64> {
        let (t, ns) = self.slots[tick as usize % Self::TICKS];
        (t == tick).then_some(ns)
    }
}

/// Records every message of the run in tick order.
pub(super) struct Recorder {
    _node: IpcNode,
    frames: Receiver<SensorFrame>,
    /// The chain's outputs, each on its topic; `None` in the lockstep
    /// deployment, whose thread bundles them (`bundles`).
    states: Option<Receiver<JointState>>,
    demands: Option<Receiver<VelocityDemand>>,
    commands: Option<Receiver<VelocityCommand>>,
    diagnostics: Option<Receiver<FlowDiagnostics>>,
    valves: Option<Receiver<ValveCommand>>,
    progress: Option<Receiver<PathProgress>>,
    /// The lockstep thread's cycles: its chain's outputs and step records,
    /// one message a period.
    bundles: Option<Receiver<CycleBundle>>,
    supplies: Receiver<SupplyLimit>,
    operators: Receiver<OperatorDemand>,
    /// The operator's last gate (operator mode), for its events.
    operator_gate: Option<u32>,
    steps: Receiver<StepRecord>,
    ticks: Receiver<PlantTick>,
    keyframes: Receiver<Keyframe>,
    /// Which messages go to the recording's raw channels.
    raw: RawWanted,
    /// When the first frame of the path (after the warm-up) was taken in.
    pub(super) path_started: Option<Instant>,
    /// Ticks of the path's first 100 ms, and the deadlines missed in them.
    early_ticks: u64,
    early_misses: u64,
    supply_count: u64,
    pending: BTreeMap<u64, PendingRow>,
    frame_times: FrameTimes,
    /// The sinks, each on its own thread.
    pub(super) sinks: Sinks,
    pub(super) live_dropped: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
    live_addr: Option<std::net::SocketAddr>,
    dt_s: f64,
    rows: u64,
    next_tick: u64,
    pub(super) complete_tick: Option<u64>,
    /// The first tick whose joint state says the engine stalled.
    pub(super) engine_stall_tick: Option<u64>,
    peak_cmd_lpm: f64,
    max_err_mm: f64,
    invalid_rows: flowbound_rundir::InvalidRows,
    stalled_rows: u64,
    late_commands: u64,
    /// Receive failures of a channel whose publisher died ([`survive`]).
    receive_errors: u64,
    /// Stages whose inputs are implausible, since which tick.
    implausible_since: BTreeMap<String, u64>,
    /// The bound of the recording, and the run folder it is checked in.
    limits: RecordConfig,
    out: std::path::PathBuf,
    started: Instant,
    /// The recording stopped early: when and why.
    pub(super) stopped: Option<RecordingStopped>,
    /// Segments deleted to keep the latest `max_mb`.
    pub(super) dropped_segments: u64,
    /// How often the sinks get what the drain took in ([`FLUSH_EVERY`],
    /// or every poll for a live view), at most ([`FLUSH_RECORDS`]).
    flush_every: Duration,
    /// When they last did.
    flushed: Option<Instant>,
    /// When the recording's bound was last checked.
    bound_checked: Option<Instant>,
    /// The CSV files reached `[record] csv_mb` and ended.
    csv_ended: bool,
}

/// What the recorder took in over the run.
pub(super) struct Taken {
    /// Trace rows written.
    pub(super) rows: u64,
    /// The highest commanded total flow, l/min.
    pub(super) peak_cmd_lpm: f64,
    /// The largest tracking error, mm, over rows of a valid state.
    pub(super) max_err_mm: f64,
    /// Rows of an invalid state.
    pub(super) invalid_rows: flowbound_rundir::InvalidRows,
    /// Rows with a joint stalled.
    pub(super) stalled_rows: u64,
    /// Valve commands that came after their period.
    pub(super) late_commands: u64,
    /// Live supply limits seen.
    pub(super) supply_count: u64,
    /// The tick that completed the path, if it did.
    pub(super) complete_tick: Option<u64>,
    /// Deadlines missed in the path's first 100 ms.
    pub(super) early_misses: u64,
    /// Where the live view served, if it did.
    pub(super) live_addr: Option<std::net::SocketAddr>,
}

/// The run's `run.mcap`, its metadata, and what it keeps (`[record]
/// outputs`).
fn mcap_sink(
    config_text: &str,
    boom: &Boom,
    opts: &LaunchOptions,
) -> Result<McapSink, LaunchError> {
    let meta = RunMeta {
        source: "launch".into(),
        mode: if opts.unscaled { "unscaled" } else { "scaled" }.into(),
        deployment: opts.deployment.name().into(),
        config_toml: config_text.to_string(),
        plant: opts.plant.name().into(),
        outputs: opts.record_limits.outputs.name().into(),
    };
    let limits = &opts.record_limits;
    let decisions = decisions(boom, opts);
    let segments = (limits.encoding, Some(limits.segment_bytes()));
    Ok(McapSink::create(
        &opts.out.join("run.mcap"),
        boom,
        &meta,
        segments,
        decisions,
    )?)
}

/// What the recording keeps with `[record] outputs = "decisions"`.
fn decisions(boom: &Boom, opts: &LaunchOptions) -> Option<Decisions> {
    let limits = &opts.record_limits;
    (limits.outputs == Outputs::Decisions).then(|| Decisions {
        viewer_every: limits.viewer_every(1.0 / boom.dt_s),
        plant_sim: opts.plant == PlantKind::Sim,
    })
}

/// Which raw messages the drain queues for the recording.
#[derive(Debug, Clone, Copy)]
enum RawWanted {
    /// No recording (`--no-record`).
    None,
    /// Every one (`[record] outputs = "all"`).
    All,
    /// What the decisions keep.
    Decisions(Decisions),
}

impl RawWanted {
    fn new(boom: &Boom, opts: &LaunchOptions) -> Self {
        match (opts.record, decisions(boom, opts)) {
            (false, _) => RawWanted::None,
            (true, None) => RawWanted::All,
            (true, Some(d)) => RawWanted::Decisions(d),
        }
    }

    /// Queues `m` in `sinks` if the recording keeps it.
    fn send(self, sinks: &mut Sinks, m: &RawMessage) {
        let wanted = match self {
            RawWanted::None => false,
            RawWanted::All => true,
            RawWanted::Decisions(d) => d.keeps(m),
        };
        if wanted {
            sinks.send(Record::Raw(*m));
        }
    }
}

/// A stage output taken in: to the recording, and (on the path) into its
/// row. A valve command goes to `valve_commands.csv` too.
fn take_output(
    sinks: &mut Sinks,
    raw: RawWanted,
    pending: &mut BTreeMap<u64, PendingRow>,
    m: &RawMessage,
    on_path: bool,
) {
    raw.send(sinks, m);
    if !on_path {
        return;
    }
    if let RawMessage::Valve(v) = m {
        sinks.send(Record::Valve(*v));
        // A valid command completes a row, and so does a neutral one
        // decided on this tick's frame, where the state was invalid (the
        // row says so; see `emit`). A late neutral is the chain's miss.
        if v.valid == 0 && v.cause != flowbound_messages::NEUTRAL_DECIDED {
            return;
        }
    }
    let row = pending.entry(m.header().tick).or_default();
    let c = &mut row.cycle;
    row.has |= match m {
        RawMessage::State(x) => (c.state = *x, part::STATE).1,
        RawMessage::Demand(x) => (c.demand = *x, part::DEMAND).1,
        RawMessage::Command(x) => (c.command = *x, part::COMMAND).1,
        RawMessage::Diagnostics(x) => (c.diagnostics = *x, part::DIAGNOSTICS).1,
        RawMessage::Progress(x) => (c.progress = *x, part::PROGRESS).1,
        RawMessage::Valve(x) => (c.valve = *x, part::VALVE).1,
        // Not an output of the chain: no part of a row.
        RawMessage::Frame(_)
        | RawMessage::Supply(_)
        | RawMessage::Step(_)
        | RawMessage::Tick(_)
        | RawMessage::Operator(_) => 0,
    };
}

/// A polling receiver of output topic `T`, or `None` when the lockstep
/// thread bundles the outputs (`bundled`).
fn output_rx<T>(node: &IpcNode, bundled: bool) -> Result<Option<Receiver<T>>, LaunchError>
where
    T: flowbound_messages::Topic + flowbound_ipc::ZeroCopySend + std::fmt::Debug + 'static,
{
    Ok(match bundled {
        true => None,
        false => Some(Receiver::polling(node, RECORDER_BUFFER)?),
    })
}

/// The outputs in a lockstep bundle, in the order of the chain, each made
/// only when the iterator reaches it (not an array of all six first).
fn bundle_outputs(b: &CycleBundle) -> impl Iterator<Item = RawMessage> + '_ {
    let has = |bit| b.published & bit != 0;
    (0..6).filter_map(move |k| match k {
        0 => has(bundled::STATE).then_some(RawMessage::State(b.state)),
        1 => has(bundled::DEMAND).then_some(RawMessage::Demand(b.demand)),
        2 => has(bundled::FLOW).then_some(RawMessage::Command(b.command)),
        3 => has(bundled::FLOW).then_some(RawMessage::Progress(b.progress)),
        4 => has(bundled::FLOW).then_some(RawMessage::Diagnostics(b.diagnostics)),
        _ => has(bundled::VALVE).then_some(RawMessage::Valve(b.valve)),
    })
}

/// How often the drain hands what it took in to the sinks when no live
/// view waits, at most: each hand-off wakes every sink thread, and the
/// files sink writes each file out. The drain still polls at 50 Hz (its
/// queues hold a tenth of a second at 10 kHz); a live view gets every
/// poll's.
const FLUSH_EVERY: Duration = Duration::from_millis(100);

/// Records that make the drain hand its batch over at the end of a poll
/// whatever the time (about 450 kB): a larger batch has left the caches
/// by the time a sink reads it. At 10 kHz that is every poll; at 1 kHz
/// about every 80 ms.
const FLUSH_RECORDS: usize = 1024;

/// How often the recording's bound is checked ([`Recorder::bound_recording`]).
const BOUND_EVERY: Duration = Duration::from_millis(100);

/// Capacity of the recorder's subscriber queues: a second of messages at
/// 1 kHz, many polls at 10 kHz.
const RECORDER_BUFFER: usize = 1024;

/// Capacity of the keyframes' subscriber queue: every stage's and the
/// plant's keyframes for several polls.
const KEYFRAME_BUFFER: usize = 64;

/// Batches a sink may fall behind by (five seconds of the drain's polls at
/// 50 Hz, the most often it hands them over) before the drain drops rather
/// than waits.
const SINK_CAPACITY: usize = 256;

impl Recorder {
    pub(super) fn new(
        ipc: &IpcConfig,
        config_text: &str,
        boom: &Boom,
        opts: &LaunchOptions,
    ) -> Result<Self, LaunchError> {
        let out = &opts.out;
        let dt_s = boom.dt_s;
        let node = IpcNode::new(ipc, "launcher")?;
        let bundled = opts.deployment == Deployment::Lockstep;
        let flush_every = match opts.live {
            Some(_) => Duration::ZERO,
            None => FLUSH_EVERY,
        };
        let mut sinks = Sinks::default();
        sinks.add_bulk(
            "files",
            Box::new(FileSink::create(
                out,
                dt_s,
                boom.joint_count,
                opts.record_limits.csv_bytes(),
            )?),
            SINK_CAPACITY,
        )?;
        if opts.record {
            sinks.add_bulk(
                "mcap",
                Box::new(mcap_sink(config_text, boom, opts)?),
                SINK_CAPACITY,
            )?;
        }
        let mut live_addr = None;
        let mut live_dropped = None;
        if let Some(addr) = opts.live {
            let live = LiveSink::bind(addr, boom, &format!("flowbound {}", opts.config_name))?;
            let bound = live.local_addr();
            eprintln!(
                "flowbound: live view at ws://{bound} (Foxglove: Open connection → Foxglove WebSocket; layout: foxglove-layout.json in the run folder)"
            );
            live_addr = Some(bound);
            live_dropped = Some(live.dropped_counter());
            sinks.add("live", Box::new(live), SINK_CAPACITY)?;
        }
        if opts.progress {
            sinks.add("progress", Box::new(ProgressSink::new(boom)), SINK_CAPACITY)?;
        }
        Ok(Recorder {
            sinks,
            live_dropped,
            live_addr,
            frames: Receiver::polling(&node, RECORDER_BUFFER)?,
            states: output_rx(&node, bundled)?,
            demands: output_rx(&node, bundled)?,
            commands: output_rx(&node, bundled)?,
            diagnostics: output_rx(&node, bundled)?,
            valves: output_rx(&node, bundled)?,
            progress: output_rx(&node, bundled)?,
            bundles: match bundled {
                true => Some(Receiver::polling(&node, RECORDER_BUFFER)?),
                false => None,
            },
            supplies: Receiver::polling(&node, RECORDER_BUFFER)?,
            operators: Receiver::polling(&node, RECORDER_BUFFER)?,
            operator_gate: None,
            steps: Receiver::polling(&node, RECORDER_BUFFER)?,
            ticks: Receiver::polling(&node, RECORDER_BUFFER)?,
            // A few per stage every `keyframe_s`; each is 4 kB.
            keyframes: Receiver::polling(&node, KEYFRAME_BUFFER)?,
            raw: RawWanted::new(boom, opts),
            path_started: None,
            early_ticks: (0.1 / dt_s).round() as u64,
            early_misses: 0,
            supply_count: 0,
            _node: node,
            pending: BTreeMap::new(),
            frame_times: FrameTimes::new(),
            dt_s,
            rows: 0,
            next_tick: 0,
            complete_tick: None,
            engine_stall_tick: None,
            peak_cmd_lpm: 0.0,
            max_err_mm: 0.0,
            invalid_rows: Default::default(),
            stalled_rows: 0,
            late_commands: 0,
            receive_errors: 0,
            implausible_since: BTreeMap::new(),
            limits: opts.record_limits.clone(),
            out: out.to_path_buf(),
            started: Instant::now(),
            stopped: None,
            dropped_segments: 0,
            flush_every,
            flushed: None,
            bound_checked: None,
            csv_ended: false,
        })
    }

    /// Sleeps `pause`, then takes in everything queued. The recorder polls
    /// instead of waiting on events, so the stages notify no socket of its
    /// and it wakes 50 times a second, not once a period (its queues hold
    /// [`RECORDER_BUFFER`] messages: a second at 1 kHz, a tenth at 10 kHz).
    pub(super) fn poll(
        &mut self,
        pause: Duration,
        record_past_completion: bool,
    ) -> Result<(), LaunchError> {
        std::thread::sleep(pause);
        // Every message also goes to the raw channels, as it came: resim
        // replays from those. The warm-up's go there only.
        self.drain_decisions()?;
        let (sinks, pending, raw) = (&mut self.sinks, &mut self.pending, self.raw);
        let (path_started, frame_times) = (&mut self.path_started, &mut self.frame_times);
        let r = self.frames.drain(|f, on_path| {
            raw.send(sinks, &RawMessage::Frame(f));
            if on_path {
                path_started.get_or_insert_with(Instant::now);
                frame_times.insert(f.header.tick, f.header.published_ns);
            }
        });
        survive(r, &mut self.receive_errors, sinks)?;
        macro_rules! into_rows {
            ($rx:ident, $raw:ident) => {
                if let Some(rx) = self.$rx.as_mut() {
                    let r = rx.drain(|m, on_path| {
                        take_output(sinks, raw, pending, &RawMessage::$raw(m), on_path)
                    });
                    survive(r, &mut self.receive_errors, sinks)?
                }
            };
        }
        into_rows!(states, State);
        into_rows!(demands, Demand);
        into_rows!(commands, Command);
        into_rows!(diagnostics, Diagnostics);
        into_rows!(progress, Progress);
        let supply_count = &mut self.supply_count;
        let gate = &mut self.operator_gate;
        let r = self.operators.drain(|m, _| {
            raw.send(sinks, &RawMessage::Operator(m));
            if *gate != Some(m.gate) {
                *gate = Some(m.gate);
                sinks.send(event(
                    if m.gate == 0 {
                        Level::Info
                    } else {
                        Level::Warning
                    },
                    "operator",
                    operator_gate_event(m.gate, m.header.tick),
                ));
            }
        });
        survive(r, &mut self.receive_errors, sinks)?;
        let r = self.supplies.drain(|m, on_path| {
            raw.send(sinks, &RawMessage::Supply(m));
            if on_path {
                sinks.send(Record::Supply(m));
                *supply_count += 1;
            }
        });
        survive(r, &mut self.receive_errors, sinks)?;
        into_rows!(valves, Valve);
        self.emit(record_past_completion)?;
        if self.sinks.pending() >= FLUSH_RECORDS
            || self.flushed.is_none_or(|t| t.elapsed() >= self.flush_every)
        {
            self.flushed = Some(Instant::now());
            self.sinks.flush();
        }
        // At most 10 Hz: it lists the run folder.
        if self
            .bound_checked
            .is_none_or(|t| t.elapsed() >= BOUND_EVERY)
        {
            self.bound_checked = Some(Instant::now());
            self.bound_recording();
        }
        Ok(())
    }

    /// Takes in the step records, the clock's decisions and the
    /// keyframes: every one, warm-up included.
    fn drain_decisions(&mut self) -> Result<(), LaunchError> {
        let (sinks, raw, pending) = (&mut self.sinks, self.raw, &mut self.pending);
        let (since, mut changes) = (&mut self.implausible_since, Vec::new());
        let mut take_step = |sinks: &mut Sinks, m: &StepRecord| {
            raw.send(sinks, &RawMessage::Step(*m));
            if let Some(change) = implausible_change(since, m) {
                changes.push((m.stage_name().to_string(), change));
            }
        };
        let r = self.steps.drain(|m, _| take_step(sinks, &m));
        survive(r, &mut self.receive_errors, sinks)?;
        if let Some(rx) = self.bundles.as_mut() {
            // Each part as it would have come on its own topic.
            // Read where the lockstep thread wrote it: a bundle is 2 kB.
            let r = rx.drain_ref(|b, _| {
                for m in &b.steps[..(b.step_count as usize).min(BUNDLE_STEPS)] {
                    take_step(sinks, m);
                }
                for m in bundle_outputs(b) {
                    let on_path = !m.header().is_warmup();
                    take_output(sinks, raw, pending, &m, on_path);
                }
            });
            survive(r, &mut self.receive_errors, sinks)?;
        }
        for (stage, (level, message)) in changes {
            sinks.send(event(level, &stage, message));
        }
        let (early_ticks, early_misses) = (self.early_ticks, &mut self.early_misses);
        let r = self.ticks.drain(|m, _| {
            raw.send(sinks, &RawMessage::Tick(m));
            if m.header.tick < early_ticks {
                *early_misses += (m.in_time == 0 || m.skipped_periods > 0) as u64;
            }
        });
        survive(r, &mut self.receive_errors, sinks)?;
        let r = self
            .keyframes
            .drain(|m, _| sinks.send(Record::Keyframe(Box::new(m))));
        survive(r, &mut self.receive_errors, sinks)
    }

    /// The CSV files' bytes so far.
    fn csv_bytes(&self) -> u64 {
        BULK_FILES
            .iter()
            .filter_map(|f| std::fs::metadata(self.out.join(f)).ok())
            .map(|m| m.len())
            .sum()
    }

    /// Says so once the CSV files reach `[record] csv_mb`, where the files
    /// sink ends them (the recording goes on): a run with no path end
    /// (operator mode, a whole shift) would otherwise fill `max_mb` with
    /// text, and the recording's ring could drop nothing but its own
    /// segments.
    fn bound_csv(&mut self) {
        if self.csv_ended {
            return;
        }
        let bytes = self.csv_bytes();
        if bytes < self.limits.csv_bytes() {
            return;
        }
        self.csv_ended = true;
        let message = format!(
            "the CSV files reached [record] csv_mb = {} ({bytes} bytes): trace.csv, valve_commands.csv and supply_limits.csv end here; the recording goes on (flowbound report RUN rebuilds the rows from it)",
            self.limits.csv_bytes() as f64 / 1e6
        );
        eprintln!("flowbound: warning: {message}");
        self.event(Level::Warning, "recorder", message);
    }

    /// The bulk files' bytes so far, every recording segment's included.
    fn recorded_bytes(&self) -> u64 {
        let segments = recording_segments(&self.out);
        BULK_FILES
            .iter()
            .map(|f| self.out.join(f))
            .chain(segments)
            .filter_map(|f| std::fs::metadata(f).ok())
            .map(|m| m.len())
            .sum()
    }

    /// With `[record] keep = "latest"`: deletes the oldest closed
    /// recording segments while the bulk files are at `max_mb`; `true` if
    /// that brought them under it. The segment being written (the newest)
    /// is never deleted.
    fn drop_oldest_segments(&mut self) -> bool {
        if self.limits.keep != Keep::Latest {
            return false;
        }
        let mut segments = recording_segments(&self.out);
        let mut bytes = self.recorded_bytes();
        // Only the closed segments can go: if the rest alone (the CSV
        // files and the segment being written) reach the bound, dropping
        // them would lose them for nothing.
        let closed: u64 = segments[..segments.len().saturating_sub(1)]
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum();
        if bytes.saturating_sub(closed) >= self.limits.max_bytes() {
            return false;
        }
        while bytes >= self.limits.max_bytes() && segments.len() > 1 {
            let oldest = segments.remove(0);
            let len = std::fs::metadata(&oldest).map(|m| m.len()).unwrap_or(0);
            if std::fs::remove_file(&oldest).is_err() {
                return false;
            }
            bytes = bytes.saturating_sub(len);
            self.dropped_segments += 1;
            if self.dropped_segments == 1 {
                self.event(
                    Level::Warning,
                    "recorder",
                    format!(
                        "recording at [record] max_mb = {}: dropping the oldest segments from here on ({} first); the run's start is gone: resim replays what is left from its first keyframe",
                        self.limits.max_mb,
                        oldest.display()
                    ),
                );
            }
        }
        bytes < self.limits.max_bytes()
    }

    /// Stops the recording (closing its files, so what they hold stays
    /// valid) if a bulk sink has failed, the files reached `max_mb`, or the
    /// disk has less than `reserve_mb` free; says so in an event, first,
    /// where it can still be written. Called at most every [`BOUND_EVERY`]
    /// (10 Hz): a listing of the run folder, a `stat` per file and a
    /// `statvfs`.
    fn bound_recording(&mut self) {
        if self.stopped.is_some() {
            return;
        }
        self.bound_csv();
        let mut bytes = self.recorded_bytes();
        if bytes >= self.limits.max_bytes() && self.drop_oldest_segments() {
            bytes = self.recorded_bytes();
        }
        let free = free_bytes(&self.out);
        let reason = if let Some(name) = self.sinks.failed_bulk() {
            format!("the {name} sink failed")
        } else if bytes >= self.limits.max_bytes() {
            format!(
                "the recording reached [record] max_mb = {} ({bytes} bytes)",
                self.limits.max_mb
            )
        } else if free.is_some_and(|f| f < self.limits.reserve_bytes()) {
            format!(
                "only {:.1} MB free on the run's disk, below the [record] reserve_mb = {} kept for the reports",
                free.unwrap_or(0) as f64 / 1e6,
                self.limits.reserve_mb
            )
        } else {
            return;
        };
        let on_full = self.limits.on_full;
        let then = match on_full {
            OnFull::StopRecording => "the run goes on",
            OnFull::StopRun => "stopping the run ([record] on_full = \"stop_run\")",
        };
        self.event(
            Level::Warning,
            "recorder",
            format!("recording stopped: {reason}; {then}"),
        );
        let reason = match self.sinks.stop_bulk() {
            Some(e) => format!("{reason}: {e}"),
            None => reason,
        };
        eprintln!("flowbound: warning: recording stopped: {reason}; {then}");
        self.stopped = Some(RecordingStopped {
            after_s: self.started.elapsed().as_secs_f64(),
            reason,
            bytes,
            on_full: on_full.name().into(),
        });
    }

    /// The recording stopped and `[record] on_full` asks to stop the run.
    pub(super) fn stop_run_requested(&self) -> Option<String> {
        let s = self.stopped.as_ref()?;
        (self.limits.on_full == OnFull::StopRun).then(|| {
            format!(
                "recording stopped ({}); [record] on_full = \"stop_run\"",
                s.reason
            )
        })
    }

    /// Writes complete rows in tick order; a tick that never completes (a
    /// missed message) is skipped once later ticks have completed.
    fn emit(&mut self, record_past_completion: bool) -> Result<(), LaunchError> {
        while let Some((&tick, row)) = self.pending.iter().next() {
            if !row.has(part::ALL) {
                // Give up on a tick only when two later ticks are complete.
                let later_complete = self
                    .pending
                    .range(tick + 1..)
                    .filter(|(_, q)| q.has(part::RAN))
                    .count();
                if later_complete < 2 {
                    break;
                }
                self.pending.remove(&tick);
                continue;
            }
            let cycle = self.pending.remove(&tick).expect("present").cycle;
            if cycle.valve.valid == 0 && cycle.state.valid != 0 {
                // Neutral on a valid state: a bad command was rejected
                // (its values are not the boom's); no row, as for a miss.
                continue;
            }
            if let Some(next_frame) = self.frame_times.get(tick + 1)
                && cycle.valve.header.published_ns > next_frame
            {
                self.late_commands += 1;
            }
            if self.complete_tick.is_some() && !record_past_completion {
                continue;
            }
            let row = TraceRow::from_cycle(self.dt_s, &cycle);
            let (path_complete, engine_state) =
                (cycle.progress.complete != 0, cycle.state.engine_state);
            self.sinks.send(Record::Cycle(cycle));
            self.rows += 1;
            self.next_tick = tick + 1;
            self.peak_cmd_lpm = self.peak_cmd_lpm.max(row.flow_cmd_total_lpm);
            if row.state_valid {
                self.max_err_mm = self.max_err_mm.max(row.err_mm);
            } else {
                self.invalid_rows.add(tick, &row.state_reason_name());
            }
            self.stalled_rows += (row.stalled != 0) as u64;
            if path_complete && self.complete_tick.is_none() {
                self.complete_tick = Some(tick);
            }
            if engine_state == flowbound_messages::EngineState::Stalled as u32 {
                self.engine_stall_tick.get_or_insert(tick);
            }
        }
        Ok(())
    }

    /// The engine stalled at least `secs` of recorded cycles ago.
    pub(super) fn engine_stalled_for(&self, secs: f64) -> bool {
        self.engine_stall_tick
            .is_some_and(|t| self.next_tick as f64 >= t as f64 + secs / self.dt_s)
    }

    /// Something the launcher saw, for `/events`.
    pub(super) fn event(&mut self, level: Level, name: &str, message: String) {
        self.sinks.send(event(level, name, message));
    }

    /// Stops every sink once everything queued is written; returns the
    /// records each had to drop.
    /// What the recorder took in, for the report.
    pub(super) fn summary(&self) -> Taken {
        Taken {
            rows: self.rows,
            peak_cmd_lpm: self.peak_cmd_lpm,
            max_err_mm: self.max_err_mm,
            invalid_rows: self.invalid_rows.clone(),
            stalled_rows: self.stalled_rows,
            late_commands: self.late_commands,
            supply_count: self.supply_count,
            complete_tick: self.complete_tick,
            early_misses: self.early_misses,
            live_addr: self.live_addr,
        }
    }

    pub(super) fn finish(self) -> Result<BTreeMap<String, crate::sinks::SinkStats>, LaunchError> {
        Ok(self.sinks.finish()?)
    }
}

/// The event of a step record that starts or ends a run of implausible
/// inputs of its stage (a failing sensor: the stage's fallback, valves
/// neutral, from that tick; plausible again from a later one), tracked in
/// `since`.
fn implausible_change(
    since: &mut BTreeMap<String, u64>,
    m: &StepRecord,
) -> Option<(Level, String)> {
    let implausible = m.input_fault == InputFault::Implausible.code();
    let tick = m.header.tick;
    match since.get(m.stage_name()).copied() {
        None if implausible => {
            since.insert(m.stage_name().to_string(), tick);
            let what = if m.outcome == 2 {
                // `[sensors] stuck_without_pressure = "warn"`.
                "an encoder stands still while commanded and no pressure is measured to \
                 tell a stall from a stuck encoder: counted, the state goes on"
            } else {
                "frames rejected, valves neutral"
            };
            Some((
                Level::Warning,
                format!("implausible sensor values from tick {tick}: {what}"),
            ))
        }
        Some(from) if !implausible && m.outcome == Outcome::Publish(Default::default()).code() => {
            since.remove(m.stage_name());
            Some((
                Level::Info,
                format!(
                    "sensor values plausible again at tick {tick}, after {} periods",
                    tick - from
                ),
            ))
        }
        _ => None,
    }
}

/// An event of `name` now.
/// What a change of the operator's gate means, for the events.
fn operator_gate_event(gate: u32, tick: u64) -> String {
    let why = match gate {
        0 => return format!("operator drives from tick {tick}"),
        1 => "no input yet",
        2 => "enable released",
        3 => "stick not centred since the enable was pressed",
        4 => "input older than the timeout",
        _ => "unknown",
    };
    format!("operator stopped at tick {tick}: {why}")
}

/// A channel that failed to receive — its publisher died mid-run, and
/// iceoryx2 can no longer reach its samples — is a stage's death, which
/// the supervisor reports by name ("stage valve was killed by signal 9");
/// the recorder keeps recording the other channels and says so once (an
/// event), counting every such failure. Other errors end the run.
fn survive(
    r: Result<(), flowbound_ipc::IpcError>,
    receive_errors: &mut u64,
    sinks: &mut Sinks,
) -> Result<(), LaunchError> {
    match r {
        Err(flowbound_ipc::IpcError::Receive { service, detail }) => {
            *receive_errors += 1;
            if *receive_errors == 1 {
                sinks.send(event(
                    Level::Warning,
                    "launcher",
                    format!(
                        "the recorder cannot receive on {service} ({detail}): its publisher \
                         is gone; recording the other channels"
                    ),
                ));
            }
            Ok(())
        }
        other => Ok(other?),
    }
}

fn event(level: Level, name: &str, message: String) -> Record {
    Record::Event(Event {
        time_ns: flowbound_sys::clock::monotonic_ns(),
        level,
        name: name.to_string(),
        message,
    })
}

/// The run's bulk files besides the recording's segments, whose sizes
/// `[record] max_mb` bounds with theirs.
const BULK_FILES: [&str; 3] = ["trace.csv", "valve_commands.csv", "supply_limits.csv"];

/// The recording's segments in `dir`, oldest first.
fn recording_segments(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    flowbound_record::mcap_in::segments(dir)
}

/// Bytes free to an unprivileged writer on the filesystem of `dir`, if it
/// can be asked.
fn free_bytes(dir: &std::path::Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs fills the struct we own from a NUL-terminated path.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(path.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}
