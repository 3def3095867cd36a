//! The five stage processes: each wraps its stage library's pure `step` in an
//! iceoryx2 loop with deadlines, histograms and a clean stop.
//!
//! Lifecycle per process: parse arguments and config, build the stage and its
//! ports (allocation allowed), mark itself ready, run the loop (no allocation,
//! no locking, no I/O), and on SIGINT/SIGTERM leave the loop and write its
//! histograms and counters to the run folder.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use flowbound_flow::{FlowStage, Mode};
use flowbound_ik::IkStage;
use flowbound_ipc::{IpcConfig, IpcError, IpcNode, Receiver, Sender};
use flowbound_messages::{
    Header, JointState, PathProgress, SensorFrame, Topic, ValveCommand, VelocityCommand,
    VelocityDemand,
};
use flowbound_model::config::{Boom, Config, PlantKind};
use flowbound_plant::PlantSim;
use flowbound_sensing::SensingStage;
use flowbound_valve::ValveStage;
use serde::{Deserialize, Serialize};

use super::hist::{HistogramSummary, LatencyHistogram};
use super::rt::{self, RtRequest, monotonic_ns};
use super::signals;

/// The stages, in the order of `[stack] priorities` and `cpus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// The clock and the boom (simulated).
    Plant,
    /// Counts to angles, FK.
    Sensing,
    /// Inverse kinematics.
    Ik,
    /// Algorithm 1.
    Flow,
    /// Valve control.
    Valve,
}

impl Stage {
    /// All stages, plant first.
    pub const ALL: [Stage; 5] = [
        Stage::Plant,
        Stage::Sensing,
        Stage::Ik,
        Stage::Flow,
        Stage::Valve,
    ];

    /// The stage's name (binary `flowbound-<name>`).
    pub fn name(self) -> &'static str {
        match self {
            Stage::Plant => "plant",
            Stage::Sensing => "sensing",
            Stage::Ik => "ik",
            Stage::Flow => "flow",
            Stage::Valve => "valve",
        }
    }

    fn index(self) -> usize {
        Stage::ALL.iter().position(|s| *s == self).unwrap_or(0)
    }
}

/// Command-line arguments shared by every stage binary (the launcher passes them).
#[derive(Debug, Clone, clap::Parser)]
pub struct StageArgs {
    /// Configuration file (the launcher writes the run's config into the run folder).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// iceoryx2 prefix of the run.
    #[arg(long)]
    pub prefix: String,
    /// Run folder for histograms and counters.
    #[arg(long)]
    pub out: PathBuf,
    /// SCHED_FIFO + mlockall.
    #[arg(long)]
    pub rt: bool,
    /// Run the flow stage without scaling (the reference run).
    #[arg(long)]
    pub unscaled: bool,
    /// Fault injection for tests: `nan@TICK` makes this stage publish a
    /// non-finite value at that tick.
    #[arg(long, hide = true)]
    pub fault: Option<String>,
    /// UDP bridge: local address for sensor datagrams (overrides `[udp] bind`).
    #[arg(long)]
    pub udp_bind: Option<std::net::SocketAddr>,
    /// UDP bridge: where valve-command datagrams go (overrides `[udp] peer`).
    #[arg(long)]
    pub udp_peer: Option<std::net::SocketAddr>,
}

/// What a stage reports when it stops (`stage-<name>.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct StageReport {
    /// Stage name.
    pub stage: String,
    /// Loop iterations that produced output.
    pub cycles: u64,
    /// Inputs that did not arrive within the deadline.
    pub missed_inputs: u64,
    /// Inputs rejected because a value was not finite or the data invalid.
    pub rejected_inputs: u64,
    /// Inputs whose companion message (same tick) was not there.
    pub mismatched_inputs: u64,
    /// Inputs for a tick already handled (repeated or out of order), ignored.
    pub stale_inputs: u64,
    /// Plant only: valve commands not there when the next tick started.
    pub missed_deadlines: u64,
    /// Plant only: the tick whose command was the first to miss its deadline.
    pub first_missed_tick: Option<u64>,
    /// Plant only: ticks on which the watchdog held the spools neutral.
    pub watchdog_neutral_ticks: u64,
    /// Plant only: the longest time, in ticks, from the last valid command to
    /// the watchdog's neutral (at most `command_timeout_periods`).
    pub watchdog_max_delay_ticks: u64,
    /// Valve only: neutral commands sent because an input was missing or bad.
    pub neutral_commands: u64,
    /// Heap allocations by our code between the 100th cycle and the stop
    /// (must be 0): every allocation counted, minus those made inside the
    /// transport's send.
    pub steady_state_allocations: u64,
    /// Allocations made inside iceoryx2's send over the same span: iceoryx2
    /// 0.10 allocates (and frees) one small block per loaned sample.
    pub transport_allocations: u64,
    /// Messages sent over the same span.
    pub steady_state_sends: u64,
    /// Real-time requests the system refused.
    pub rt_warnings: Vec<String>,
    /// Plant only: the I/O's own counters (a bridge's drops and timeouts).
    pub io_counters: Vec<(String, u64)>,
    /// Histograms by name.
    pub histograms: Vec<(String, HistogramSummary)>,
    /// Wall time of the loop, s.
    pub duration_s: f64,
}

/// Errors of a stage process.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The configuration is invalid (exit code 2).
    #[error(transparent)]
    Config(#[from] flowbound_model::ConfigError),
    /// IPC failed.
    #[error("{0}")]
    Ipc(#[from] IpcError),
    /// The run folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Setting up the boom failed.
    #[error("{0}")]
    Setup(String),
}

/// The ready marker a stage creates once its ports are open.
pub fn ready_path(out: &Path, stage: Stage) -> PathBuf {
    out.join(format!(".ready-{}", stage.name()))
}

/// Steady-state bookkeeping shared by the loops.
struct Meter {
    report: StageReport,
    hists: Vec<LatencyHistogram>,
    alloc_mark: Option<u64>,
    transport_allocs: u64,
    sends: u64,
    started: Instant,
}

impl Meter {
    fn new(stage: Stage, names: &[&'static str], rt_warnings: Vec<String>) -> Self {
        Meter {
            report: StageReport {
                stage: stage.name().into(),
                rt_warnings,
                ..Default::default()
            },
            hists: names.iter().map(|n| LatencyHistogram::new(n)).collect(),
            alloc_mark: None,
            transport_allocs: 0,
            sends: 0,
            started: Instant::now(),
        }
    }

    /// Counts a cycle; after 100 cycles starts the allocation count.
    fn cycle(&mut self) {
        self.report.cycles += 1;
        if self.report.cycles == 100 {
            self.alloc_mark = Some(super::alloc::allocations());
            self.transport_allocs = 0;
            self.sends = 0;
        }
    }

    /// Sends `msg` stamped with its publication time, counting what the
    /// transport allocates apart from our own code.
    fn publish<T: Topic + iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + 'static>(
        &mut self,
        tx: &mut Sender<T>,
        msg: &mut T,
    ) -> Result<(), IpcError> {
        msg.header_mut().published_ns = monotonic_ns();
        let before = super::alloc::allocations();
        let result = tx.send(msg);
        self.transport_allocs += super::alloc::allocations() - before;
        self.sends += 1;
        result
    }

    /// Ends the allocation count: what runs after the loop (reports) is not counted.
    fn stop_counting(&mut self) {
        if let Some(mark) = self.alloc_mark.take() {
            let total = super::alloc::allocations() - mark;
            self.report.steady_state_allocations = total.saturating_sub(self.transport_allocs);
            self.report.transport_allocations = self.transport_allocs;
            self.report.steady_state_sends = self.sends;
        }
    }

    fn finish(mut self, out: &Path) -> Result<StageReport, StageError> {
        self.stop_counting();
        self.report.duration_s = self.started.elapsed().as_secs_f64();
        for h in &self.hists {
            h.write_hlog(out, self.report.duration_s)
                .map_err(|source| StageError::Io {
                    path: out.join(format!("{}.hlog", h.name)),
                    source,
                })?;
            self.report
                .histograms
                .push((h.name.to_string(), h.summary()));
        }
        let path = out.join(format!("stage-{}.json", self.report.stage));
        let json = serde_json::to_string_pretty(&self.report).expect("report serializes");
        std::fs::write(&path, json).map_err(|source| StageError::Io { path, source })?;
        Ok(self.report)
    }
}

/// Accepts a message's tick only if it is newer than the last one handled.
fn newer(last_tick: &mut Option<u64>, tick: u64, meter: &mut Meter) -> bool {
    if last_tick.is_some_and(|t| tick <= t) {
        meter.report.stale_inputs += 1;
        return false;
    }
    *last_tick = Some(tick);
    true
}

/// What waiting for a stage's input gave.
enum Arrival<T> {
    /// A message for a new tick, and when the stage woke for it (ns).
    New(T, u64),
    /// Nothing within the deadline after the previous input.
    Missed,
    /// A message for a tick already handled (ignored), or a stop request.
    Nothing,
}

/// A stage's input: its receiver, its deadline and the last accepted tick.
struct Input<T: Topic + iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + 'static> {
    rx: Receiver<T>,
    deadline: Duration,
    last: Option<Instant>,
    last_tick: Option<u64>,
}

impl<T: Topic + iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + 'static> Input<T> {
    fn new(node: &IpcNode, deadline: Duration) -> Result<Self, IpcError> {
        Ok(Input {
            rx: node.receiver::<T>()?,
            deadline,
            last: None,
            last_tick: None,
        })
    }

    /// Waits for the next input (forever before the first one), counting
    /// missed deadlines, stale ticks and the input latency. No allocation.
    fn next(&mut self, meter: &mut Meter) -> Result<Arrival<T>, IpcError> {
        let Some(msg) = wait_input(&mut self.rx, self.last.map(|t| t + self.deadline))? else {
            if self.last.is_some() && !signals::stop_requested() {
                meter.report.missed_inputs += 1;
                self.last = Some(Instant::now());
                return Ok(Arrival::Missed);
            }
            return Ok(Arrival::Nothing);
        };
        let woke = monotonic_ns();
        self.last = Some(Instant::now());
        if !newer(&mut self.last_tick, msg.header().tick, meter) {
            return Ok(Arrival::Nothing);
        }
        meter.hists[0].record(woke.saturating_sub(msg.header().published_ns));
        Ok(Arrival::New(msg, woke))
    }

    /// The next deadline is `period` from now (a stage that keeps acting
    /// without input, like the valve's neutral commands, once a period).
    fn rearm(&mut self, period: Duration) {
        self.last = Some(Instant::now() + period - self.deadline);
    }
}

/// `nan@TICK` → the tick.
fn fault_tick(fault: &Option<String>) -> Option<u64> {
    fault.as_deref()?.strip_prefix("nan@")?.parse().ok()
}

/// Waits for the next `T` until `deadline`, or until a stop is requested.
/// `Ok(None)` on timeout or stop.
fn wait_input<T: Topic + iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + 'static>(
    rx: &mut Receiver<T>,
    deadline: Option<Instant>,
) -> Result<Option<T>, IpcError> {
    loop {
        if signals::stop_requested() {
            return Ok(None);
        }
        // Without a deadline (before the first input) wake every 50 ms to
        // check for a stop.
        let until = deadline.unwrap_or_else(|| Instant::now() + Duration::from_millis(50));
        match rx.wait_until(until) {
            Ok(Some(m)) => return Ok(Some(m)),
            Ok(None) if deadline.is_some() => return Ok(None),
            Ok(None) => continue,
            Err(e) if e.is_interrupted() => continue,
            Err(e) => return Err(e),
        }
    }
}

/// The common part of every stage process: config, real-time set-up, node.
pub(crate) struct Setup {
    config: Config,
    boom: Boom,
    node: IpcNode,
    rt_warnings: Vec<String>,
    _rt_guard: rt::RtGuard,
}

fn setup(stage: Stage, args: &StageArgs) -> Result<Setup, StageError> {
    let config = match &args.config {
        Some(p) => Config::from_file(p)?,
        None => Config::embedded_default(),
    };
    let boom = config.boom();
    let node = IpcNode::new(&IpcConfig::new(args.prefix.clone()), stage.name())?;
    let st = &config.stack;
    let rt_on = args.rt || st.realtime;
    let request = RtRequest {
        fifo_priority: rt_on.then(|| st.priorities[stage.index()]),
        lock_memory: rt_on,
        cpu: st.cpus.get(stage.index()).copied(),
        tight_timer_slack: stage == Stage::Plant,
        no_idle_latency: rt_on && stage == Stage::Plant,
    };
    let (rt_warnings, rt_guard) = rt::apply(&request);
    for w in &rt_warnings {
        eprintln!("flowbound-{}: warning: {w}", stage.name());
    }
    Ok(Setup {
        config,
        boom,
        node,
        rt_warnings,
        _rt_guard: rt_guard,
    })
}

fn mark_ready(out: &Path, stage: Stage) -> Result<(), StageError> {
    let path = ready_path(out, stage);
    std::fs::write(&path, b"").map_err(|source| StageError::Io { path, source })
}

/// A downstream stage's input deadline.
fn deadline_after(boom: &Boom, config: &Config) -> Duration {
    Duration::from_secs_f64(boom.dt_s * config.stack.input_deadline_periods)
}

/// Runs one stage until stopped. The binary's `main` calls this.
pub fn run(stage: Stage, args: &StageArgs) -> Result<StageReport, StageError> {
    signals::install();
    let s = setup(stage, args)?;
    match stage {
        Stage::Plant => run_plant(s, args),
        Stage::Sensing => run_sensing(s, args),
        Stage::Ik => run_ik(s, args),
        Stage::Flow => run_flow(s, args),
        Stage::Valve => run_valve(s, args),
    }
}

/// The first process's side toward the boom: the simulator or a real-I/O
/// bridge. The clock loop ([`run_clock`]) is the same for all of them, so the
/// rest of the stack cannot tell which one runs.
pub trait PlantIo {
    /// Names of the histograms this I/O records (after the clock's own two).
    fn histogram_names(&self) -> &'static [&'static str] {
        &[]
    }
    /// The frame of tick 0, before any command.
    fn first_frame(&mut self, now_ns: u64) -> SensorFrame;
    /// A valid command for the current frame has arrived; a bridge forwards
    /// it to the machine at once. No allocation.
    fn command(&mut self, _command: &ValveCommand, _now_ns: u64, _hists: &mut [LatencyHistogram]) {}
    /// The start of the next tick, with the command to apply (the latest
    /// valid one, or neutral from the watchdog): returns the next frame
    /// (marked invalid when the machine's data did not arrive). No allocation.
    fn next_frame(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame;
    /// Waits for the start of the next tick; by default sleeps to the
    /// absolute deadline. A bridge that follows the remote's clock waits for
    /// its datagram instead.
    fn wait_tick(&mut self, deadline_ns: u64) {
        rt::sleep_until(deadline_ns);
    }
    /// `true` when [`PlantIo::wait_tick`] follows the machine's clock: the
    /// loop then re-bases its deadlines on each wake-up.
    fn follows_remote(&self) -> bool {
        false
    }
    /// Counters for the report (drops, timeouts, …).
    fn counters(&self) -> Vec<(String, u64)> {
        Vec::new()
    }
}

/// The simulated boom.
pub struct SimIo {
    plant: PlantSim,
}

impl SimIo {
    /// The simulator at the path's start pose.
    pub fn new(config: &Config, boom: &Boom) -> Result<Self, StageError> {
        let q0 = crate::simulate::start_pose(config, boom)
            .map_err(|e| StageError::Setup(e.to_string()))?;
        Ok(SimIo {
            plant: PlantSim::new(config, boom, q0),
        })
    }
}

impl PlantIo for SimIo {
    fn first_frame(&mut self, _now_ns: u64) -> SensorFrame {
        self.plant.frame()
    }
    fn next_frame(
        &mut self,
        command: &ValveCommand,
        _now_ns: u64,
        _hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        self.plant.step(command)
    }
}

fn run_plant(s: Setup, args: &StageArgs) -> Result<StageReport, StageError> {
    let mut io = SimIo::new(&s.config, &s.boom)?;
    run_clock(s, args, &mut io)
}

/// The clock loop of the first process, over any [`PlantIo`].
pub(crate) fn run_clock(
    s: Setup,
    args: &StageArgs,
    io: &mut dyn PlantIo,
) -> Result<StageReport, StageError> {
    let mut tx = s.node.sender::<SensorFrame>()?;
    let mut rx = s.node.receiver::<ValveCommand>()?;
    let mut names: Vec<&'static str> = vec!["loop_lateness", "end_to_end"];
    names.extend_from_slice(io.histogram_names());
    let mut meter = Meter::new(Stage::Plant, &names, s.rt_warnings);
    mark_ready(&args.out, Stage::Plant)?;
    let period_ns = (s.boom.dt_s * 1e9).round() as u64;
    let timeout = s.config.stack.command_timeout_periods as u64;
    // Wake slightly before the deadline to stop listening, then sleep to it exactly.
    let guard_ns = 30_000.min(period_ns / 4);
    let mut frame = SensorFrame::default();
    let mut tick: u64 = 0;
    let mut last_command = ValveCommand::neutral(Header::default());
    let mut last_valid_tick: Option<u64> = None;
    let mut was_fresh = false;
    // Start-up handshake: offer frame 0 until its valve command comes back, so
    // the clock starts only once the whole chain is connected. Stages ignore a
    // repeated tick, so offering it twice changes nothing.
    let mut got = false;
    while !got && !signals::stop_requested() {
        let now = monotonic_ns();
        // A bridge's first frame stays invalid until the machine answers.
        frame = io.first_frame(now);
        frame.header = Header {
            seq: 1,
            tick: 0,
            published_ns: now,
            source_frame_ns: now,
        };
        tx.send(&frame)?;
        let until = Instant::now() + Duration::from_millis(100);
        loop {
            match rx.wait_until(until) {
                Ok(Some(cmd)) if cmd.header.tick == 0 && cmd.valid != 0 && cmd.is_finite() => {
                    let now = monotonic_ns();
                    meter.hists[1].record(now.saturating_sub(cmd.header.source_frame_ns));
                    io.command(&cmd, now, &mut meter.hists[2..]);
                    last_command = cmd;
                    last_valid_tick = Some(0);
                    got = true;
                    break;
                }
                Ok(Some(_)) => continue,
                Ok(None) => break,
                Err(e) if e.is_interrupted() => break,
                Err(e) => return Err(e.into()),
            }
        }
    }
    let mut deadline = monotonic_ns();
    let mut first = true;
    while !signals::stop_requested() {
        if !first {
            // Publish frame `tick`.
            let now = monotonic_ns();
            frame.header = Header {
                seq: tick + 1,
                tick,
                published_ns: now,
                source_frame_ns: now,
            };
            meter.publish(&mut tx, &mut frame)?;
            got = false;
        }
        first = false;
        meter.cycle();
        deadline += period_ns;
        // Listen for the command computed from this frame until just before the next tick.
        while !got {
            let now = monotonic_ns();
            if now + guard_ns >= deadline || signals::stop_requested() {
                break;
            }
            let until = Instant::now() + Duration::from_nanos(deadline - guard_ns - now);
            match rx.wait_until(until) {
                Ok(Some(cmd)) => {
                    if cmd.header.tick == tick && cmd.is_finite() && cmd.valid != 0 {
                        let now = monotonic_ns();
                        meter.hists[1].record(now.saturating_sub(cmd.header.source_frame_ns));
                        io.command(&cmd, now, &mut meter.hists[2..]);
                        last_command = cmd;
                        got = true;
                        last_valid_tick = Some(tick);
                    } else if !cmd.is_finite() {
                        meter.report.rejected_inputs += 1;
                    }
                }
                Ok(None) => break,
                Err(e) if e.is_interrupted() => continue,
                Err(e) => return Err(e.into()),
            }
        }
        io.wait_tick(deadline);
        meter.hists[0].record(monotonic_ns().saturating_sub(deadline));
        if io.follows_remote() {
            deadline = monotonic_ns();
        }
        if !got {
            meter.report.missed_deadlines += 1;
            meter.report.first_missed_tick.get_or_insert(tick);
        }
        // The watchdog: a command older than the timeout is not applied.
        let fresh = last_valid_tick.is_some_and(|t| tick - t < timeout);
        let command = if fresh {
            last_command
        } else {
            ValveCommand::neutral(Header::default())
        };
        if !fresh {
            meter.report.watchdog_neutral_ticks += 1;
            if was_fresh {
                if let Some(t) = last_valid_tick {
                    meter.report.watchdog_max_delay_ticks =
                        meter.report.watchdog_max_delay_ticks.max(tick - t);
                }
            }
        }
        was_fresh = fresh;
        frame = io.next_frame(&command, monotonic_ns(), &mut meter.hists[2..]);
        tick += 1;
    }
    meter.stop_counting();
    meter.report.io_counters = io.counters();
    meter.finish(&args.out)
}

fn run_sensing(s: Setup, args: &StageArgs) -> Result<StageReport, StageError> {
    let mut stage = SensingStage::new(&s.boom, &s.config.sensors);
    let mut input = Input::<SensorFrame>::new(&s.node, deadline_after(&s.boom, &s.config))?;
    let mut tx = s.node.sender::<JointState>()?;
    let mut meter = Meter::new(
        Stage::Sensing,
        &["input_latency_sensing", "compute_sensing"],
        s.rt_warnings,
    );
    let fault = fault_tick(&args.fault);
    mark_ready(&args.out, Stage::Sensing)?;
    let mut out = JointState::default();
    while !signals::stop_requested() {
        let Arrival::New(frame, woke) = input.next(&mut meter)? else {
            continue;
        };
        if !frame.is_finite() || frame.valid == 0 {
            // The step marks the state invalid; downstream treats it as missing.
            meter.report.rejected_inputs += 1;
        }
        stage.step(&frame, &mut out);
        if fault == Some(frame.header.tick) {
            out.q[1] = f64::NAN;
        }
        meter.hists[1].record(monotonic_ns() - woke);
        meter.publish(&mut tx, &mut out)?;
        meter.cycle();
    }
    meter.finish(&args.out)
}

fn run_ik(s: Setup, args: &StageArgs) -> Result<StageReport, StageError> {
    let mut stage = IkStage::new(&s.boom, &s.config.ik);
    let mut input = Input::<JointState>::new(&s.node, deadline_after(&s.boom, &s.config))?;
    let mut rx_progress =
        Receiver::<PathProgress>::polling(&s.node, flowbound_ipc::SUBSCRIBER_BUFFER)?;
    let mut tx = s.node.sender::<VelocityDemand>()?;
    let mut meter = Meter::new(
        Stage::Ik,
        &["input_latency_ik", "compute_ik"],
        s.rt_warnings,
    );
    let fault = fault_tick(&args.fault);
    mark_ready(&args.out, Stage::Ik)?;
    let mut progress = PathProgress::default();
    let mut out = VelocityDemand::default();
    while !signals::stop_requested() {
        let Arrival::New(state, woke) = input.next(&mut meter)? else {
            continue;
        };
        if let Some(p) = rx_progress.latest()? {
            if p.is_finite() {
                progress = p;
            } else {
                meter.report.rejected_inputs += 1;
            }
        }
        if !state.is_finite() || state.valid == 0 {
            // Treated as missing: nothing goes on toward the valves.
            meter.report.rejected_inputs += 1;
            continue;
        }
        if state.header.tick > 0 && progress.header.tick + 1 != state.header.tick {
            meter.report.mismatched_inputs += 1;
        }
        stage.step(&state, &progress, &mut out);
        if fault == Some(state.header.tick) {
            out.qd_req[1] = f64::NAN;
        }
        meter.hists[1].record(monotonic_ns() - woke);
        meter.publish(&mut tx, &mut out)?;
        meter.cycle();
    }
    meter.finish(&args.out)
}

fn run_flow(s: Setup, args: &StageArgs) -> Result<StageReport, StageError> {
    let mode = if args.unscaled {
        Mode::Unscaled
    } else {
        Mode::Scaled
    };
    let mut stage = FlowStage::new(&s.boom, mode);
    let mut input = Input::<VelocityDemand>::new(&s.node, deadline_after(&s.boom, &s.config))?;
    let mut rx_state = Receiver::<JointState>::polling(&s.node, flowbound_ipc::SUBSCRIBER_BUFFER)?;
    let mut tx = s.node.sender::<VelocityCommand>()?;
    let mut tx_progress = s.node.sender::<PathProgress>()?;
    let mut meter = Meter::new(
        Stage::Flow,
        &["input_latency_flow", "compute_flow"],
        s.rt_warnings,
    );
    let fault = fault_tick(&args.fault);
    mark_ready(&args.out, Stage::Flow)?;
    let mut state = JointState::default();
    let (mut out, mut progress) = (VelocityCommand::default(), PathProgress::default());
    while !signals::stop_requested() {
        let Arrival::New(demand, woke) = input.next(&mut meter)? else {
            continue;
        };
        if let Some(st) = rx_state.latest()? {
            state = st;
        }
        if !demand.is_finite() || !state.is_finite() || state.valid == 0 {
            meter.report.rejected_inputs += 1;
            continue;
        }
        if state.header.tick != demand.header.tick {
            meter.report.mismatched_inputs += 1;
            continue;
        }
        stage.step(&state, &demand, &mut out, &mut progress);
        if fault == Some(demand.header.tick) {
            out.qd_cmd[1] = f64::INFINITY;
        }
        meter.hists[1].record(monotonic_ns() - woke);
        meter.publish(&mut tx, &mut out)?;
        meter.publish(&mut tx_progress, &mut progress)?;
        meter.cycle();
    }
    meter.finish(&args.out)
}

fn run_valve(s: Setup, args: &StageArgs) -> Result<StageReport, StageError> {
    let mut stage = ValveStage::new(&s.boom, &s.config.valve_control, s.config.valves.dead_zone);
    let mut input = Input::<VelocityCommand>::new(&s.node, deadline_after(&s.boom, &s.config))?;
    let mut rx_state = Receiver::<JointState>::polling(&s.node, flowbound_ipc::SUBSCRIBER_BUFFER)?;
    let mut tx = s.node.sender::<ValveCommand>()?;
    let mut meter = Meter::new(
        Stage::Valve,
        &["input_latency_valve", "compute_valve"],
        s.rt_warnings,
    );
    let period = Duration::from_secs_f64(s.boom.dt_s);
    mark_ready(&args.out, Stage::Valve)?;
    let mut state = JointState::default();
    let mut out = ValveCommand::default();
    let mut consecutive_neutral = 0u64;
    while !signals::stop_requested() {
        let arrival = input.next(&mut meter)?;
        let woke = monotonic_ns();
        if let Some(st) = rx_state.latest()? {
            state = st;
        }
        let (good, source) = match arrival {
            Arrival::Nothing => continue,
            Arrival::Missed => (None, state.header),
            Arrival::New(cmd, _) => {
                if !cmd.is_finite() || !state.is_finite() || state.valid == 0 {
                    meter.report.rejected_inputs += 1;
                    (None, cmd.header)
                } else if state.header.tick != cmd.header.tick {
                    meter.report.mismatched_inputs += 1;
                    (None, cmd.header)
                } else {
                    (Some(cmd), cmd.header)
                }
            }
        };
        match good {
            Some(cmd) => {
                consecutive_neutral = 0;
                stage.step(&state, &cmd, &mut out);
                if !out.is_finite() {
                    // Never reached with finite inputs; a last guard before the valves.
                    out = ValveCommand::neutral(out.header);
                    stage.reset();
                }
            }
            None => {
                // Missing, late or bad input: neutral spools, and again every
                // period until good inputs return. A short gap keeps the joint
                // reference (its anti-windup band bounds it anyway), so a late
                // message the plant still received in time changes nothing; an
                // outage as long as the plant's watchdog restarts from the pose.
                consecutive_neutral += 1;
                if consecutive_neutral >= s.config.stack.command_timeout_periods as u64 {
                    stage.reset();
                }
                out = ValveCommand::neutral(source);
                meter.report.neutral_commands += 1;
                input.rearm(period);
            }
        }
        meter.hists[1].record(monotonic_ns() - woke);
        // One sequence for valid and neutral commands alike.
        out.header.seq = meter.report.cycles + 1;
        meter.publish(&mut tx, &mut out)?;
        meter.cycle();
    }
    meter.finish(&args.out)
}

/// The binary that plays the plant's role for `kind`.
pub fn plant_binary(kind: PlantKind) -> &'static str {
    match kind {
        PlantKind::Sim => "flowbound-plant",
        PlantKind::Udp => "flowbound-udp-bridge",
        PlantKind::Socketcan => "flowbound-can-bridge",
    }
}

/// Runs a real-I/O bridge in the plant's place until stopped.
pub fn run_bridge(kind: PlantKind, args: &StageArgs) -> Result<StageReport, StageError> {
    signals::install();
    let s = setup(Stage::Plant, args)?;
    match kind {
        PlantKind::Sim => run_plant(s, args),
        PlantKind::Udp => {
            let parse = |key: &str, v: &str| {
                v.parse::<std::net::SocketAddr>()
                    .map_err(|e| StageError::Setup(format!("udp.{key} `{v}`: {e}")))
            };
            let bind = match args.udp_bind {
                Some(a) => a,
                None => parse("bind", &s.config.udp.bind)?,
            };
            let peer = match args.udp_peer {
                Some(a) => a,
                None => parse("peer", &s.config.udp.peer)?,
            };
            let mut io = super::bridge_io::UdpIo::new(&s.config, bind, peer)?;
            run_clock(s, args, &mut io)
        }
        PlantKind::Socketcan => {
            let mut io = super::bridge_io::CanIo::open(&s.config)?;
            run_clock(s, args, &mut io)
        }
    }
}

/// `main` of a bridge binary: parse, run, exit code (2 for a bad config).
pub fn main_bridge(kind: PlantKind) -> std::process::ExitCode {
    use clap::Parser;
    let args = StageArgs::parse();
    exit_code(plant_binary(kind), run_bridge(kind, &args))
}

fn exit_code(name: &str, result: Result<StageReport, StageError>) -> std::process::ExitCode {
    match result {
        Ok(_) => std::process::ExitCode::SUCCESS,
        Err(StageError::Config(e)) => {
            eprintln!("{name}: {e}");
            std::process::ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("{name}: {e}");
            std::process::ExitCode::from(1)
        }
    }
}

/// `main` of a stage binary: parse, run, exit code (2 for a bad config).
pub fn main(stage: Stage) -> std::process::ExitCode {
    use clap::Parser;
    let args = StageArgs::parse();
    exit_code(&format!("flowbound-{}", stage.name()), run(stage, &args))
}
