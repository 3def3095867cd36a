//! The generic stage loop and the clock loop.
//!
//! [`run_stage`] runs any [`Stage`] over iceoryx2: it waits for the trigger
//! with a deadline, polls the auxiliary inputs, hands the stage the input (or
//! the news that it is missing or stale), and publishes and counts what the
//! stage's policy decided. [`run_clock`] is the first stage: it owns the
//! period, talks to the boom through a [`PlantIo`], keeps the watchdog and
//! applies the overrun policy.
//!
//! Lifecycle per stage: build the stage and its ports (allocation allowed),
//! mark itself ready, run the loop (no allocation, no locking, no I/O), and
//! on a stop request leave the loop, publish the stage's last safe output and
//! write its histograms and counters to the run folder. Both loops run the
//! same in a process of their own or on a thread of a one-process deployment.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::config::{Overrun, StackConfig};
use flowbound_ipc::{IpcConfig, IpcError, IpcNode, Receiver};
use flowbound_messages::{
    AppliedSource, Header, Keyframe, OperatorDemand, PlantTick, SensorFrame, StepCall, StepRecord,
    Topic, ValveCommand, WARMUP_TICK, digest_frame,
};
use flowbound_model::config::{Config, DEFAULT_NAME, DEFAULT_TOML, RecordConfig};
use flowbound_model::document::Document;
use flowbound_stage::fault::{self, Corruptible, Fault, Injector};
use flowbound_stage::state::{StateError, StateWriter, write_keyframe};
use flowbound_stage::{DigestAll, InputFault, Outcome, Stage, StageContext, StepLog};

use crate::alloc::thread_allocations;
use crate::clock::monotonic_ns;
use crate::hist::LatencyHistogram;
use crate::keyframe::Keyframes;
use crate::plant_io::PlantIo;
use crate::ports::{AuxPorts, OutPorts, Port, SendStats, StampedSender};
use crate::rt::{self, RtRequest};
use crate::signals::{self, StopToken};

/// Command-line arguments of every stage binary (the launcher passes them).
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
    /// No real time, whatever the configuration says (`launch --no-rt`).
    #[arg(long, conflicts_with = "rt")]
    pub no_rt: bool,
    /// The launcher has already said in one line what the system refuses:
    /// keep refusals for the report, print nothing.
    #[arg(long, hide = true)]
    pub rt_quiet: bool,
    /// The stage's name in this run (an extra stage's `[[stack.stage]] name`).
    #[arg(long)]
    pub name: Option<String>,
    /// The supervisor's process id: when it dies the stage stops safely.
    #[arg(long)]
    pub supervisor: Option<u32>,
    /// Fault injection for tests: `nan@TICK` makes this stage publish a
    /// non-finite control value at that tick, `telemetry-nan@TICK` a
    /// non-finite telemetry value.
    #[arg(long, hide = true)]
    pub fault: Option<String>,
    /// The stage's own options (`[[stack.stage]] args`).
    #[arg(last = true)]
    pub stage_args: Vec<String>,
}

pub use flowbound_rundir::StageReport;

pub use crate::error::StageError;

pub use flowbound_rundir::ready_path;

/// Everything a stage needs to run, resolved once at start-up: the same for
/// a stage process and a stage thread.
#[derive(Debug, Clone)]
pub struct StageEnv {
    /// The stage's name in this run.
    pub name: String,
    /// What the stage is built from.
    pub ctx: StageContext,
    /// `[stack]`: the deadlines and real-time settings it runs under.
    pub stack: StackConfig,
    /// The configuration file, for the sections other crates own (a
    /// bridge's `[udp]` or `[can]`, an extra stage's own).
    pub doc: Document,
    /// iceoryx2 prefix of the run.
    pub prefix: String,
    /// Run folder.
    pub out: PathBuf,
    /// Real-time settings for the stage's thread.
    pub rt: RtRequest,
    /// Refusals go to the report only (the launcher printed them once).
    pub rt_quiet: bool,
    /// Fault injection (`--fault nan@TICK`), tests only.
    pub fault: Option<Fault>,
    /// The stop request the stage's loop polls.
    pub stop: StopToken,
    /// A keyframe every this many ticks (`[record] keyframe_s`).
    pub keyframe_ticks: u64,
    /// Its upstream and downstream are threads of this process (the
    /// threads deployment): its ports hand off through futex doorbells
    /// ([`flowbound_ipc::handoff`]), not iceoryx2 events.
    pub in_process: bool,
}

impl StageEnv {
    /// Resolves a stage's environment from its command line; its loop stops
    /// on `stop`.
    pub fn from_args(
        default_name: &str,
        args: &StageArgs,
        stop: StopToken,
    ) -> Result<StageEnv, StageError> {
        let doc = match &args.config {
            Some(p) => Document::read(p)?,
            None => Document::parse(DEFAULT_TOML, DEFAULT_NAME)?,
        };
        let config = Config::from_document(&doc)?;
        let stack: StackConfig = doc.take()?;
        let record: RecordConfig = doc.take()?;
        let name = args
            .name
            .clone()
            .unwrap_or_else(|| default_name.to_string());
        let keyframe_ticks = record.keyframe_ticks(1.0 / config.control.rate_hz);
        let mut ctx = StageContext::new(config);
        ctx.args = args.stage_args.clone();
        ctx.command_timeout_periods = stack.command_timeout_periods;
        let rt_on = args.rt || (stack.realtime && !args.no_rt);
        let rt = rt_request(&stack, &name, rt_on);
        Ok(StageEnv {
            name,
            ctx,
            stack,
            doc,
            prefix: args.prefix.clone(),
            out: args.out.clone(),
            rt,
            rt_quiet: args.rt_quiet,
            fault: match args.fault.as_deref() {
                None => None,
                Some(spec) => Some(Fault::parse(spec).ok_or_else(|| {
                    StageError::Setup(format!("--fault `{spec}`: expected {}", fault::FAULT_SPECS))
                })?),
            },
            stop,
            keyframe_ticks,
            in_process: false,
        })
    }

    /// The stage's iceoryx2 node, named `name`: in-process if
    /// [`StageEnv::in_process`].
    pub fn node(&self, name: &str) -> Result<IpcNode, IpcError> {
        let config = IpcConfig::new(self.prefix.clone());
        match self.in_process {
            true => IpcNode::in_process(&config, name),
            false => IpcNode::new(&config, name),
        }
    }

    /// The input deadline of a downstream stage.
    pub fn input_deadline(&self) -> Duration {
        Duration::from_secs_f64(self.ctx.boom.dt_s * self.stack.input_deadline_periods)
    }
}

/// The real-time request of stage `name` under `stack`: its priority and
/// CPU (`[stack] priorities` and `cpus` for a built-in stage, its
/// `[[stack.stage]]` for an extra one); `rt_on` says whether real time is
/// asked for at all (`--rt`, or `[stack] realtime` without `--no-rt`). A
/// clock loop adds its own settings ([`RtRequest::for_clock`]).
pub fn rt_request(stack: &StackConfig, name: &str, rt_on: bool) -> RtRequest {
    let (priority, cpu) = stack.priority_and_cpu(name);
    RtRequest {
        fifo_priority: rt_on.then_some(priority),
        lock_memory: rt_on,
        cpu,
        tight_timer_slack: false,
        no_idle_latency: false,
    }
}

/// Where each histogram sits in a [`LoopStats`]'s `hists`: the order its names
/// are given in. A stage loop has two; the clock has two and then its I/O's
/// own; the lockstep thread has the clock's two, the chain's compute time,
/// then the I/O's.
pub(crate) mod hist_index {
    /// A stage loop: its trigger's input latency.
    pub(crate) const INPUT_LATENCY: usize = 0;
    /// A stage loop: its compute time.
    pub(crate) const COMPUTE: usize = 1;
    /// The clock: its wake-up lateness.
    pub(crate) const LOOP_LATENESS: usize = 0;
    /// The clock: frame to valve command, end to end.
    pub(crate) const END_TO_END: usize = 1;
    /// The clock process: where the plant I/O's histograms start.
    pub(crate) const CLOCK_IO: usize = 2;
    /// The lockstep thread: the four stages' compute time.
    pub(crate) const CHAIN_COMPUTE: usize = 2;
    /// The lockstep thread: where the plant I/O's histograms start.
    pub(crate) const LOCKSTEP_IO: usize = 3;
}

/// Steady-state bookkeeping of a loop.
pub(crate) struct LoopStats {
    pub(crate) report: StageReport,
    pub(crate) hists: Vec<LatencyHistogram>,
    alloc_mark: Option<u64>,
    pub(crate) send: SendStats,
    started: Instant,
}

impl LoopStats {
    pub(crate) fn new(name: &str, hist_names: &[&'static str], rt_warnings: Vec<String>) -> Self {
        LoopStats {
            report: StageReport {
                stage: name.into(),
                rt_warnings,
                ..Default::default()
            },
            hists: hist_names
                .iter()
                .map(|n| LatencyHistogram::new(n))
                .collect(),
            alloc_mark: None,
            send: SendStats::default(),
            started: Instant::now(),
        }
    }

    /// Counts a cycle; after 100 cycles starts the allocation count.
    // Called every cycle from loops instantiated in other crates.
    #[inline]
    pub(crate) fn cycle(&mut self) {
        self.report.cycles += 1;
        if self.report.cycles == 100 {
            self.alloc_mark = Some(thread_allocations());
            self.send = SendStats::default();
        }
    }

    /// Counts what the stage's policy reported.
    // Called every cycle from loops instantiated in other crates.
    #[inline]
    pub(crate) fn count(&mut self, outcome: &Outcome) {
        count_outcome(&mut self.report, outcome);
    }

    /// Ends the allocation count: what runs after the loop (reports) is not counted.
    pub(crate) fn stop_counting(&mut self) {
        if let Some(mark) = self.alloc_mark.take() {
            let total = thread_allocations() - mark;
            self.report.steady_state_allocations =
                total.saturating_sub(self.send.transport_allocations);
            self.report.transport_allocations = self.send.transport_allocations;
            self.report.steady_state_sends = self.send.sends;
        }
    }

    /// Writes the histograms and the report; `stop` tells whether the
    /// supervisor was lost.
    pub(crate) fn finish(
        mut self,
        out: &Path,
        stop: &StopToken,
    ) -> Result<StageReport, StageError> {
        self.stop_counting();
        self.report.duration_s = self.started.elapsed().as_secs_f64();
        self.report.supervisor_lost = stop.supervisor_lost();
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
        write_report(out, &self.report)?;
        Ok(self.report)
    }
}

/// Counts what a stage's policy reported into its report: the one place a
/// stage loop and an inline stage count input faults and fallbacks.
// Called every cycle from loops instantiated in other crates.
#[inline]
pub(crate) fn count_outcome(r: &mut StageReport, outcome: &Outcome) {
    match outcome.fault() {
        None => {}
        Some(InputFault::Missing) => r.missed_inputs += 1,
        Some(InputFault::Stale) => r.stale_inputs += 1,
        Some(InputFault::Mismatched) => r.mismatched_inputs += 1,
        Some(InputFault::OutOfStep) => r.out_of_step_inputs += 1,
        Some(InputFault::NonFinite | InputFault::Invalid | InputFault::Implausible) => {
            r.rejected_inputs += 1
        }
    }
    if matches!(outcome, Outcome::Fallback(..)) {
        r.neutral_commands += 1;
    }
}

/// Writes `stage-<name>.json`.
pub(crate) fn write_report(out: &Path, report: &StageReport) -> Result<(), StageError> {
    let path = out.join(format!("stage-{}.json", report.stage));
    let json = serde_json::to_string_pretty(report).expect("report serializes");
    std::fs::write(&path, json).map_err(|source| StageError::Io { path, source })
}

/// A histogram name made once at start-up (`input_latency_<stage>`).
pub(crate) fn hist_name(kind: &str, stage: &str) -> &'static str {
    // Leaked once per stage at start-up: names live as long as the process.
    Box::leak(format!("{kind}_{stage}").into_boxed_str())
}

/// What waiting for a stage's trigger gave.
enum Arrival<T> {
    /// A message for a new tick.
    New(T),
    /// A message for a tick already handled.
    Stale(T),
    /// A message of a warm-up tick: passed on, no stage call.
    Warmup(T),
    /// Nothing within the deadline after the previous input.
    Missed,
    /// A stop request, or nothing yet before the first input.
    Nothing,
}

/// A stage's trigger: its receiver, its deadline and the last accepted tick.
struct Input<T: Port> {
    rx: Receiver<T>,
    deadline: Duration,
    last: Option<Instant>,
    last_tick: Option<u64>,
}

impl<T: Port> Input<T> {
    fn new(node: &IpcNode, deadline: Duration) -> Result<Self, IpcError> {
        Ok(Input {
            rx: node.receiver::<T>()?,
            deadline,
            last: None,
            last_tick: None,
        })
    }

    /// Waits for the next input (forever before the first one, or until
    /// `stop`), recording the input latency. No allocation.
    fn next(
        &mut self,
        latency: &mut LatencyHistogram,
        stop: &StopToken,
    ) -> Result<Arrival<T>, IpcError> {
        let deadline = self.last.map(|t| t + self.deadline);
        let Some(msg) = wait_input(&mut self.rx, deadline, stop)? else {
            if self.last.is_some() && !stop.is_requested() {
                self.last = Some(Instant::now());
                return Ok(Arrival::Missed);
            }
            return Ok(Arrival::Nothing);
        };
        if msg.header().is_warmup() {
            // Not an input yet: the deadline starts with the path.
            return Ok(Arrival::Warmup(msg));
        }
        let woke = monotonic_ns();
        self.last = Some(Instant::now());
        let tick = msg.header().tick;
        if self.last_tick.is_some_and(|t| tick <= t) {
            return Ok(Arrival::Stale(msg));
        }
        self.last_tick = Some(tick);
        latency.record(woke.saturating_sub(msg.header().published_ns));
        Ok(Arrival::New(msg))
    }

    /// The next deadline is `period` from now (a stage that keeps acting
    /// without input, like the valve's neutral commands, once a period).
    fn rearm(&mut self, period: Duration) {
        self.last = Some(Instant::now() + period - self.deadline);
    }
}

/// Waits for the next `T` until `deadline`, or until `stop` is requested.
/// `Ok(None)` on timeout or stop.
fn wait_input<T: Port>(
    rx: &mut Receiver<T>,
    deadline: Option<Instant>,
    stop: &StopToken,
) -> Result<Option<T>, IpcError> {
    loop {
        if stop.is_requested() {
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

fn mark_ready(out: &Path, name: &str) -> Result<(), StageError> {
    let path = ready_path(out, name);
    std::fs::write(&path, b"").map_err(|source| StageError::Io { path, source })
}

/// Applies `request` (the stage's, or its clock form) to the calling
/// thread, warning once per refused item (unless the launcher already has).
pub(crate) fn apply_rt(env: &StageEnv, request: &RtRequest) -> (Vec<String>, rt::RtGuard) {
    let (warnings, guard) = rt::apply(request);
    if !env.rt_quiet {
        for w in &warnings {
            eprintln!("flowbound-{}: warning: {w}", env.name);
        }
    }
    (warnings, guard)
}

/// Runs stage `S` over iceoryx2 until `env.stop` is requested. A stage of
/// your own cannot be faulted: `env.fault` is an error here.
pub fn run_stage<S>(env: &StageEnv) -> Result<StageReport, StageError>
where
    S: Stage,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
{
    if env.fault.is_some() {
        return Err(StageError::Setup(format!(
            "--fault: stage {} cannot be faulted (only the built-in stages can)",
            env.name
        )));
    }
    run_stage_armed::<S>(env, None)
}

/// [`run_stage`] for a stage the tests can fault: `env.fault`, if any, is
/// armed on its outputs.
pub fn run_corruptible_stage<S>(env: &StageEnv) -> Result<StageReport, StageError>
where
    S: Corruptible,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
{
    run_stage_armed::<S>(env, env.fault.map(Injector::for_stage::<S>))
}

fn run_stage_armed<S>(
    env: &StageEnv,
    mut injector: Option<Injector<S::Trigger, S::Outputs>>,
) -> Result<StageReport, StageError>
where
    S: Stage,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
{
    let mut stage = S::build(&env.ctx)?;
    let node = env.node(&env.name)?;
    let mut input = Input::<S::Trigger>::new(&node, env.input_deadline())?;
    let mut aux_rx = S::Aux::open(&node)?;
    let mut tx = S::Outputs::open(&node)?;
    let mut steps = StampedSender::<StepRecord>::new(&node)?;
    let mut keyframes = Keyframes::open(&node, env.keyframe_ticks)?;
    let mut log = StepLog::new(&env.name);
    let (warnings, _rt_guard) = apply_rt(env, &env.rt);
    let names = [
        hist_name("input_latency", &env.name),
        hist_name("compute", &env.name),
    ];
    let mut meter = LoopStats::new(&env.name, &names, warnings);
    let period = Duration::from_secs_f64(env.ctx.boom.dt_s);
    let mut aux = S::Aux::default();
    let mut out = S::Outputs::default();
    mark_ready(&env.out, &env.name)?;
    while !env.stop.is_requested() {
        let arrival = input.next(&mut meter.hists[hist_index::INPUT_LATENCY], &env.stop)?;
        let woke = monotonic_ns();
        S::Aux::poll(&mut aux_rx, &mut aux)?;
        let mut injected = 0;
        let (outcome, call, trigger) = match arrival {
            Arrival::Nothing => continue,
            Arrival::Warmup(msg) => {
                S::Outputs::publish_warmup(&mut tx, msg.header(), &mut meter.send)?;
                continue;
            }
            Arrival::New(mut msg) => {
                if let Some(i) = injector.as_mut() {
                    injected = i.apply_input(msg.header().tick, &mut msg);
                }
                (
                    stage.step(&msg, &aux, &mut out),
                    StepCall::Step,
                    Some(*msg.header()),
                )
            }
            Arrival::Stale(msg) => (
                stage.on_stale(&msg, &mut out),
                StepCall::Stale,
                Some(*msg.header()),
            ),
            Arrival::Missed => (stage.on_missing(&aux, &mut out), StepCall::Missing, None),
        };
        meter.count(&outcome);
        let mut digest = 0;
        if let Some(source) = outcome.source() {
            if call == StepCall::Missing {
                // The stage keeps acting without input: once a period.
                input.rearm(period);
            }
            injected |= fault::apply(injector.as_ref(), source.tick, &mut out);
            meter.hists[hist_index::COMPUTE].record(monotonic_ns().saturating_sub(woke));
            S::Outputs::publish(&mut tx, &mut out, &source, &mut meter.send)?;
            digest = out.digest();
            meter.cycle();
        }
        // After the outputs, so the record costs the next stage no latency.
        let mut record = log.record(
            call,
            trigger.as_ref(),
            &aux,
            Some(&outcome),
            injected,
            monotonic_ns(),
        );
        record.outputs_digest = digest;
        steps.send_stamped(&record, &mut meter.send)?;
        if let Some(t) = trigger.filter(|t| call == StepCall::Step && keyframes.due(t.tick)) {
            let name = StepRecord::name_field(&env.name);
            let counts = S::Outputs::counts(&tx);
            let fill = |kf: &mut Keyframe| {
                write_keyframe(kf, name, &stage, &aux, &out, log.calls(), counts)
            };
            keyframes.send(t.tick, fill, &mut meter.report, &mut meter.send)?;
        }
    }
    meter.stop_counting();
    meter.report.stage_counters = stage.counters();
    stop_stage(
        &mut stage,
        (&mut tx, &mut out),
        &aux,
        (&mut log, &mut steps),
        &mut meter,
    )?;
    meter.finish(&env.out, &env.stop)
}

/// The stage's last safe output at the stop (`on_stop`), if any, published
/// and recorded.
fn stop_stage<S>(
    stage: &mut S,
    (tx, out): (&mut <S::Outputs as OutPorts>::Tx, &mut S::Outputs),
    aux: &S::Aux,
    (log, steps): (&mut StepLog, &mut StampedSender<StepRecord>),
    meter: &mut LoopStats,
) -> Result<(), StageError>
where
    S: Stage,
    S::Outputs: OutPorts,
{
    let last = stage.on_stop(out);
    if let Some(source) = last {
        S::Outputs::publish(tx, out, &source, &mut meter.send)?;
        meter.report.final_safe_output = true;
    }
    let outcome = last.map(Outcome::Publish);
    let mut record = log.record(
        StepCall::Stop,
        None,
        aux,
        outcome.as_ref(),
        0,
        monotonic_ns(),
    );
    record.outputs_digest = last.map_or(0, |_| out.digest());
    steps.send_stamped(&record, &mut meter.send)?;
    Ok(())
}

/// The clock's watchdog and deadline bookkeeping, shared by the clock
/// process and the lockstep thread.
pub(crate) struct Watchdog {
    /// The machine whose commands it takes (`Boom::machine_hash`).
    pub(crate) machine_hash: u64,
    timeout: u64,
    last_command: ValveCommand,
    last_valid_tick: Option<u64>,
    was_fresh: bool,
}

impl Watchdog {
    pub(crate) fn new(timeout_periods: u32, machine_hash: u64) -> Self {
        Watchdog {
            machine_hash,
            timeout: timeout_periods as u64,
            last_command: ValveCommand::neutral(Header::default()),
            last_valid_tick: None,
            was_fresh: false,
        }
    }

    /// A valid command for `tick` arrived.
    pub(crate) fn accept(&mut self, cmd: ValveCommand, tick: u64) {
        self.last_command = cmd;
        self.last_valid_tick = Some(tick);
    }

    /// The command to apply at the end of `tick`: the latest valid one, or
    /// neutral once it is older than the timeout; with where it came from
    /// and its tick.
    pub(crate) fn command(
        &mut self,
        tick: u64,
        report: &mut StageReport,
    ) -> (ValveCommand, AppliedSource, u64) {
        let fresh = self
            .last_valid_tick
            .is_some_and(|t| tick.saturating_sub(t) < self.timeout);
        if !fresh {
            report.watchdog_neutral_ticks += 1;
            if self.was_fresh
                && let Some(t) = self.last_valid_tick
            {
                report.watchdog_max_delay_ticks = report.watchdog_max_delay_ticks.max(tick - t);
            }
        }
        self.was_fresh = fresh;
        match self.last_valid_tick {
            Some(t) if fresh && t == tick => (self.last_command, AppliedSource::Fresh, t),
            Some(t) if fresh => (self.last_command, AppliedSource::Held, t),
            _ => (
                ValveCommand::neutral(Header::default()),
                AppliedSource::WatchdogNeutral,
                0,
            ),
        }
    }
}

/// The clock's period bookkeeping — deadline, tick, watchdog, overrun policy —
/// shared by the clock process and the lockstep thread.
pub(crate) struct Period {
    /// The tick of the current frame.
    pub(crate) tick: u64,
    /// The absolute deadline that ends the current period, ns.
    pub(crate) deadline: u64,
    period_ns: u64,
    overrun: Overrun,
    pub(crate) watchdog: Watchdog,
    /// Where each period's decisions go (for the recording and resim).
    ticks: StampedSender<PlantTick>,
    /// The plant's keyframes (a simulator's state; real I/O has none).
    keyframes: Keyframes,
    /// Ends the wait for a deadline early.
    stop: StopToken,
}

impl Period {
    /// The first period starts now. `ticks` is opened by the caller at
    /// start-up: opening a service takes milliseconds, which must not fall
    /// inside the first period.
    pub(crate) fn new(
        overrun: Overrun,
        period_ns: u64,
        watchdog: Watchdog,
        (ticks, keyframes): (StampedSender<PlantTick>, Keyframes),
        stop: StopToken,
    ) -> Self {
        Period {
            tick: 0,
            deadline: monotonic_ns(),
            period_ns,
            overrun,
            watchdog,
            ticks,
            keyframes,
            stop,
        }
    }

    /// Ends the period: waits for its deadline, records the lateness
    /// (`hist_index::LOOP_LATENESS`), applies the watchdog's command and the overrun
    /// policy, publishes what it decided ([`PlantTick`]), and returns the
    /// next frame. `got_in_time`: the command of this tick arrived before the
    /// deadline. `io_hists`: where the I/O's own histograms start in
    /// `meter.hists`. No allocation.
    pub(crate) fn end(
        &mut self,
        io: &mut dyn PlantIo,
        meter: &mut LoopStats,
        got_in_time: bool,
        io_hists: usize,
    ) -> Result<SensorFrame, IpcError> {
        io.wait_tick(self.deadline, &self.stop);
        let woke = monotonic_ns();
        meter.hists[hist_index::LOOP_LATENESS].record(woke.saturating_sub(self.deadline));
        if io.follows_remote() {
            self.deadline = woke;
        }
        let (command, source, command_tick) = self.watchdog.command(self.tick, &mut meter.report);
        // A stall of k whole periods: resume at the next boundary instead of
        // running k late cycles back to back; the boom moved on meanwhile.
        let skipped = if io.follows_remote() {
            0
        } else {
            periods_to_skip(self.overrun, self.deadline, woke, self.period_ns)
        };
        if skipped > 0 {
            io.skip_periods(&command, skipped);
            self.deadline += skipped * self.period_ns;
            meter.report.skipped_periods += skipped;
            // A stall is one missed deadline (not k), and the trace departs
            // from the offline simulation here.
            if got_in_time {
                meter.report.missed_deadlines += 1;
            }
            meter.report.first_missed_tick.get_or_insert(self.tick);
        }
        let frame = io.next_frame(&command, monotonic_ns(), &mut meter.hists[io_hists..]);
        let mut decided = PlantTick {
            applied: command,
            source: source as u32,
            in_time: got_in_time as u32,
            command_tick,
            skipped_periods: skipped,
            frame_digest: digest_frame(&frame),
            ..Default::default()
        };
        self.ticks
            .send_origin(&mut decided, self.tick, &mut meter.send)?;
        if io.has_state() && self.keyframes.due(self.tick) {
            let calls = self.ticks.count();
            let fill = |kf: &mut Keyframe| plant_keyframe(kf, &*io, calls, &frame);
            self.keyframes
                .send(self.tick, fill, &mut meter.report, &mut meter.send)?;
        }
        self.tick += 1 + skipped;
        Ok(frame)
    }
}

/// The simulated plant's keyframe after `calls` periods (all but the
/// header): its state, then the frame the period just produced (it goes
/// out at the next period's start).
fn plant_keyframe(
    kf: &mut Keyframe,
    io: &dyn PlantIo,
    calls: u64,
    frame: &SensorFrame,
) -> Result<(), StateError> {
    kf.stage = StepRecord::name_field(PLANT_KEYFRAME);
    kf.calls = calls;
    kf.out_seqs = [0; 3];
    let mut w = StateWriter::new(&mut kf.state);
    io.save_state(&mut w);
    w.message(frame);
    let len = w.finish()?;
    kf.len = len as u32;
    Ok(())
}

/// The stage name of the simulated plant's keyframes.
pub const PLANT_KEYFRAME: &str = "plant";

/// After waking for `deadline_ns` at `now_ns`: the whole periods lost to a
/// stall, which `[stack] overrun = "skip"` skips (0 under `catch_up`).
pub(crate) fn periods_to_skip(
    policy: Overrun,
    deadline_ns: u64,
    now_ns: u64,
    period_ns: u64,
) -> u64 {
    match policy {
        Overrun::CatchUp => 0,
        Overrun::Skip => now_ns.saturating_sub(deadline_ns) / period_ns,
    }
}

/// The clock loop of the first stage, over any [`PlantIo`].
pub fn run_clock(env: &StageEnv, io: &mut dyn PlantIo) -> Result<StageReport, StageError> {
    let node = env.node(&env.name)?;
    let boom = &env.ctx.boom;
    let mut tx = StampedSender::<SensorFrame>::new(&node)?
        .with_machine(boom.machine_hash, boom.joint_count as u32);
    let mut rx = node.receiver::<ValveCommand>()?;
    let ticks = StampedSender::<PlantTick>::new(&node)?;
    let keyframes = Keyframes::open(&node, env.keyframe_ticks)?;
    let mut operator_tx = match io.has_operator() {
        true => Some(
            StampedSender::<OperatorDemand>::new(&node)?
                .with_machine(boom.machine_hash, boom.joint_count as u32),
        ),
        false => None,
    };
    let mut operator = OperatorDemand::default();
    let (warnings, _rt_guard) = apply_rt(env, &env.rt.for_clock());
    let mut names: Vec<&'static str> = vec!["loop_lateness", "end_to_end"];
    names.extend_from_slice(io.histogram_names());
    let mut meter = LoopStats::new(&env.name, &names, warnings);
    let stack = &env.stack;
    let period_ns = (env.ctx.boom.dt_s * 1e9).round() as u64;
    // Wake slightly before the deadline to stop listening, then sleep to it exactly.
    let guard_ns = 30_000.min(period_ns / 4);
    let mut watchdog = Watchdog::new(stack.command_timeout_periods, boom.machine_hash);
    mark_ready(&env.out, &env.name)?;
    // The warm-up on the machine's data, so the chain is warm at frame 0
    // however long the machine took to come up.
    await_machine(io, &env.name, period_ns, &env.stop);
    if stack.warmup_periods > 0 {
        let w = warm_up(
            stack.warmup_periods as u64,
            period_ns,
            guard_ns,
            io,
            (&mut tx, &mut rx),
            &env.stop,
        )?;
        meter.report.warmup_periods = w.periods;
        meter.report.warmup_settled = w.settled;
        if !w.settled && !env.stop.is_requested() {
            eprintln!(
                "flowbound-{}: warning: the chain did not answer on time for {WARMUP_ON_TIME} periods in a row within {} warm-up periods; the path starts anyway",
                env.name, w.periods
            );
        }
    }
    handshake(
        io,
        (&mut tx, &mut rx),
        &mut meter,
        &mut watchdog,
        (&env.name, period_ns),
        &env.stop,
    )?;
    let mut period = Period::new(
        stack.overrun,
        period_ns,
        watchdog,
        (ticks, keyframes),
        env.stop,
    );
    let mut frame = SensorFrame::default();
    let mut first = true;
    while !env.stop.is_requested() {
        // Frame 0 went out in the handshake, and its command came back.
        // The operator's demand for this tick goes out before its frame,
        // so the stage that takes it as the latest sees this one.
        if let Some(tx) = operator_tx.as_mut()
            && io.operator_demand(period.tick, &mut operator)
        {
            tx.send_origin(&mut operator, period.tick, &mut meter.send)?;
        }
        let got = if first {
            first = false;
            true
        } else {
            tx.send_origin(&mut frame, period.tick, &mut meter.send)?;
            false
        };
        meter.cycle();
        period.deadline += period_ns;
        // Listen for the command computed from this frame until just before the next tick.
        let got = got || listen(&mut rx, &mut period, guard_ns, io, &mut meter, &env.stop)?;
        if !got {
            meter.report.missed_deadlines += 1;
            meter.report.first_missed_tick.get_or_insert(period.tick);
        }
        frame = period.end(io, &mut meter, got, hist_index::CLOCK_IO)?;
    }
    meter.stop_counting();
    io.safe_stop(monotonic_ns());
    meter.report.final_command_neutral = true;
    meter.report.io_counters = io.counters();
    meter.finish(&env.out, &env.stop)
}

/// A valve command the clock may apply for `tick`: computed from that
/// tick's frame, every value finite, and valid — or the valve stage's
/// neutral decided for an invalid or implausible frame
/// ([`ValveCommand::is_decided_neutral`]), applied at once rather than
/// holding the last moving command until the watchdog's timeout. A neutral
/// for a missing or late input is not: the chain missed the deadline. The
/// one test of the clock loop and the lockstep thread.
// Called every cycle from loops instantiated in other crates.
#[inline]
pub(crate) fn usable_command(cmd: &ValveCommand, tick: u64, machine_hash: u64) -> bool {
    cmd.header.tick == tick
        && cmd.header.is_for(machine_hash)
        && cmd.is_finite()
        && (cmd.valid != 0 || cmd.is_decided_neutral())
}

/// Takes in a usable command for `tick` at `now_ns`: its end-to-end
/// latency, the I/O's forward to the machine, the watchdog's record.
// Called every cycle from loops instantiated in other crates.
#[inline]
pub(crate) fn take_command(
    cmd: &ValveCommand,
    tick: u64,
    now_ns: u64,
    io: &mut dyn PlantIo,
    meter: &mut LoopStats,
    io_hists: usize,
    watchdog: &mut Watchdog,
) {
    meter.hists[hist_index::END_TO_END].record(now_ns.saturating_sub(cmd.header.source_frame_ns));
    io.command(cmd, now_ns, &mut meter.hists[io_hists..]);
    watchdog.accept(*cmd, tick);
}

/// How long the clock waits for the machine's first valid data before it
/// says so on stderr (once; it goes on waiting).
const MACHINE_WAIT_NOTICE: Duration = Duration::from_secs(1);

/// Before the path's first frame: reads the plant's first frame once a
/// period until it is valid, and returns it (`None` if `stop` came first).
/// A real machine that powers up after the stack, or whose first
/// datagrams were lost, is picked up when its data arrives: the stages take
/// each tick once, so an invalid frame 0 sent ahead of it would have been
/// the path's first frame for good. Meanwhile a bridge keeps the valves
/// neutral (its `first_frame` sends neutral while the data is missing).
/// `name` is the clock's, for the notice.
pub(crate) fn await_machine(
    io: &mut dyn PlantIo,
    name: &str,
    period_ns: u64,
    stop: &StopToken,
) -> Option<SensorFrame> {
    let asked = Instant::now();
    let mut told = false;
    loop {
        let frame = io.first_frame(monotonic_ns());
        if frame.valid != 0 {
            if told {
                eprintln!(
                    "flowbound-{name}: the machine answered after {:.1} s: the path starts",
                    asked.elapsed().as_secs_f64()
                );
            }
            return Some(frame);
        }
        if stop.is_requested() {
            return None;
        }
        if !told && asked.elapsed() >= MACHINE_WAIT_NOTICE {
            told = true;
            eprintln!(
                "flowbound-{name}: waiting for the machine: no valid data from it yet (valves held neutral); the path starts when it comes"
            );
        }
        io.wait_tick(monotonic_ns() + period_ns, stop);
    }
}

/// Start-up handshake: once the machine's data is valid
/// ([`await_machine`], again, in case it went quiet in the warm-up),
/// offers frame 0 until its valve command comes back, so the clock starts
/// only once the whole chain is connected. Stages ignore a repeated tick,
/// so offering it twice changes nothing. The
/// command may be the valve stage's decided neutral (an implausible first
/// frame): the clock then runs on, as the lockstep thread does, and the
/// valve stage keeps the valves neutral until the frames are plausible.
fn handshake(
    io: &mut dyn PlantIo,
    (tx, rx): (&mut StampedSender<SensorFrame>, &mut Receiver<ValveCommand>),
    meter: &mut LoopStats,
    watchdog: &mut Watchdog,
    (name, period_ns): (&str, u64),
    stop: &StopToken,
) -> Result<(), StageError> {
    let mut send = SendStats::default();
    while !stop.is_requested() {
        let Some(mut frame) = await_machine(io, name, period_ns, stop) else {
            break;
        };
        tx.send_origin(&mut frame, 0, &mut send)?;
        let until = Instant::now() + Duration::from_millis(100);
        loop {
            match rx.wait_until(until) {
                Ok(Some(cmd)) if usable_command(&cmd, 0, watchdog.machine_hash) => {
                    take_command(
                        &cmd,
                        0,
                        monotonic_ns(),
                        io,
                        meter,
                        hist_index::CLOCK_IO,
                        watchdog,
                    );
                    return Ok(());
                }
                Ok(Some(_)) => continue,
                Ok(None) => break,
                Err(e) if e.is_interrupted() => break,
                Err(e) => return Err(e.into()),
            }
        }
    }
    Ok(())
}

/// Listens for the command of the current period's frame until `guard_ns`
/// before its deadline; `true` if it came (and was taken in). Non-finite
/// commands are counted as rejected. No allocation.
fn listen(
    rx: &mut Receiver<ValveCommand>,
    period: &mut Period,
    guard_ns: u64,
    io: &mut dyn PlantIo,
    meter: &mut LoopStats,
    stop: &StopToken,
) -> Result<bool, StageError> {
    let (tick, deadline) = (period.tick, period.deadline);
    loop {
        let now = monotonic_ns();
        if now + guard_ns >= deadline || stop.is_requested() {
            return Ok(false);
        }
        let until = Instant::now() + Duration::from_nanos(deadline - guard_ns - now);
        match rx.wait_until(until) {
            Ok(Some(cmd)) if usable_command(&cmd, tick, period.watchdog.machine_hash) => {
                let now = monotonic_ns();
                take_command(
                    &cmd,
                    tick,
                    now,
                    io,
                    meter,
                    hist_index::CLOCK_IO,
                    &mut period.watchdog,
                );
                return Ok(true);
            }
            Ok(Some(cmd)) => {
                if !cmd.is_finite() {
                    meter.report.rejected_inputs += 1;
                }
            }
            Ok(None) => return Ok(false),
            Err(e) if e.is_interrupted() => continue,
            Err(e) => return Err(e.into()),
        }
    }
}

/// Warm-up periods in a row every stage must answer on time before the path starts.
pub const WARMUP_ON_TIME: u64 = 100;

/// What the warm-up did.
pub(crate) struct Warmup {
    /// Periods it ran.
    pub(crate) periods: u64,
    /// It ended on [`WARMUP_ON_TIME`] answers in a row (not on its cap).
    pub(crate) settled: bool,
}

/// Before the path: the boom held at rest (the simulator not stepped, a real
/// machine sent neutral), the whole chain run on warm-up ticks once a
/// period — page faults taken, caches and wake-up paths warm — for at least
/// `periods` periods and until the valve command came back in time
/// [`WARMUP_ON_TIME`] periods in a row (at most ten times `periods`). The
/// stages pass warm-up ticks on without a call, so the path then starts
/// at tick 0 exactly as the offline chain does.
pub(crate) fn warm_up(
    periods: u64,
    period_ns: u64,
    guard_ns: u64,
    io: &mut dyn PlantIo,
    (tx, rx): (&mut StampedSender<SensorFrame>, &mut Receiver<ValveCommand>),
    stop: &StopToken,
) -> Result<Warmup, StageError> {
    // Warm-up sends are not the run's: counted apart, never reported.
    let mut send = SendStats::default();
    let warm = |k: u64| Header {
        tick: WARMUP_TICK | k,
        ..Header::default()
    };
    // Offer warm-up tick 0 until the chain answers: every stage is connected.
    loop {
        if stop.is_requested() {
            return Ok(Warmup {
                periods: 0,
                settled: false,
            });
        }
        let mut frame = io.hold_frame(monotonic_ns());
        tx.send_warmup(&mut frame, &warm(0), true, &mut send)?;
        if wait_answer(rx, WARMUP_TICK, monotonic_ns() + 100_000_000, 0, stop)? {
            break;
        }
    }
    let cap = (periods * 10).max(periods + WARMUP_ON_TIME);
    let mut deadline = monotonic_ns();
    let (mut k, mut in_a_row) = (1u64, 0u64);
    while !stop.is_requested() && k <= cap && (k <= periods || in_a_row < WARMUP_ON_TIME) {
        deadline += period_ns;
        let mut frame = io.hold_frame(monotonic_ns());
        tx.send_warmup(&mut frame, &warm(k), true, &mut send)?;
        let got = wait_answer(rx, WARMUP_TICK | k, deadline, guard_ns, stop)?;
        in_a_row = if got { in_a_row + 1 } else { 0 };
        io.wait_tick(deadline, stop);
        if io.follows_remote() {
            deadline = monotonic_ns();
        }
        k += 1;
    }
    Ok(Warmup {
        periods: k - 1,
        settled: in_a_row >= WARMUP_ON_TIME,
    })
}

/// Waits until `guard_ns` before `deadline_ns` for the valve command of
/// `tick`; `true` if it came. Other ticks' commands are skipped; `stop` ends
/// the wait.
fn wait_answer(
    rx: &mut Receiver<ValveCommand>,
    tick: u64,
    deadline_ns: u64,
    guard_ns: u64,
    stop: &StopToken,
) -> Result<bool, StageError> {
    loop {
        let now = monotonic_ns();
        if now + guard_ns >= deadline_ns || stop.is_requested() {
            return Ok(false);
        }
        let until = Instant::now() + Duration::from_nanos(deadline_ns - guard_ns - now);
        match rx.wait_until(until) {
            Ok(Some(cmd)) if cmd.header.tick == tick => return Ok(true),
            Ok(Some(_)) => continue,
            Ok(None) => return Ok(false),
            Err(e) if e.is_interrupted() => continue,
            Err(e) => return Err(e.into()),
        }
    }
}

/// Prepares a stage process: the signal handler and the supervisor watch
/// set the returned token, which the process hands to its loops.
pub fn process_start(args: &StageArgs) -> StopToken {
    let stop = signals::install();
    if let Some(pid) = args.supervisor {
        stop.watch_supervisor(pid);
    }
    stop
}

/// `main` of any stage binary of your own:
/// `flowbound_runtime::runner::stage_main::<MyStage>()`.
pub fn stage_main<S>() -> std::process::ExitCode
where
    S: Stage,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
{
    stage_main_from::<S, _, _>(std::env::args_os())
}

/// `main` of a stage process from its command line (`args[0]` names it).
pub fn stage_main_from<S, I, T>(args: I) -> std::process::ExitCode
where
    S: Stage,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    stage_process::<S>(args.into_iter().map(Into::into), run_stage::<S>)
}

/// Parses a stage process's command line, runs `run` on its environment
/// and maps the result to the exit code.
fn stage_process<S: Stage>(
    args: impl Iterator<Item = std::ffi::OsString>,
    run: fn(&StageEnv) -> Result<StageReport, StageError>,
) -> std::process::ExitCode {
    use clap::Parser;
    let args = StageArgs::parse_from(args);
    let stop = process_start(&args);
    let name = args.name.clone().unwrap_or_else(|| S::NAME.to_string());
    let result = StageEnv::from_args(S::NAME, &args, stop).and_then(|env| run(&env));
    exit_code(&format!("flowbound-{name}"), result)
}

/// The exit code for a stage's result: 0, 2 for a bad config, 1 otherwise.
pub fn exit_code(name: &str, result: Result<StageReport, StageError>) -> std::process::ExitCode {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_decided_neutral_is_applied_at_once_a_late_one_is_a_miss() {
        let m = 0xAB;
        let header = Header {
            tick: 7,
            machine_hash: m,
            ..Default::default()
        };
        let decided = ValveCommand::neutral_for(header, flowbound_messages::NEUTRAL_DECIDED);
        let late = ValveCommand::neutral_for(header, flowbound_messages::NEUTRAL_LATE);
        assert!(usable_command(&decided, 7, m));
        assert!(!usable_command(&decided, 8, m), "another tick's");
        assert!(!usable_command(&late, 7, m));
        assert!(!usable_command(&ValveCommand::neutral(header), 7, m));
        // Not a neutral: a spool open without `valid`.
        let mut open = decided;
        open.spool[1] = 0.3;
        assert!(!usable_command(&open, 7, m));
        let valid = ValveCommand { valid: 1, ..open };
        assert!(usable_command(&valid, 7, m));
        // Another machine's command is never applied.
        assert!(!usable_command(&valid, 7, m + 1));
    }

    #[test]
    fn skip_counts_whole_lost_periods_only() {
        let p = 1_000_000;
        assert_eq!(
            periods_to_skip(Overrun::Skip, 10 * p, 10 * p + 30_000, p),
            0
        );
        assert_eq!(periods_to_skip(Overrun::Skip, 10 * p, 11 * p + 1, p), 1);
        assert_eq!(
            periods_to_skip(Overrun::Skip, 10 * p, 15 * p + 500_000, p),
            5
        );
        assert_eq!(periods_to_skip(Overrun::CatchUp, 10 * p, 15 * p, p), 0);
        assert_eq!(periods_to_skip(Overrun::Skip, 10 * p, 9 * p, p), 0);
    }

    #[test]
    fn watchdog_goes_neutral_after_the_timeout() {
        let mut w = Watchdog::new(2, 0);
        let mut r = StageReport::default();
        let cmd = ValveCommand {
            spool: [0.5; flowbound_messages::MAX_JOINTS],
            valid: 1,
            ..Default::default()
        };
        w.accept(cmd, 0);
        let (c, src, t) = w.command(0, &mut r);
        assert_eq!((c.valid, src, t), (1, AppliedSource::Fresh, 0));
        let (c, src, _) = w.command(1, &mut r);
        assert_eq!((c.valid, src), (1, AppliedSource::Held));
        let (c, src, _) = w.command(2, &mut r);
        assert_eq!((c.valid, src), (0, AppliedSource::WatchdogNeutral));
        assert_eq!(r.watchdog_neutral_ticks, 1);
        assert_eq!(r.watchdog_max_delay_ticks, 2);
    }

    #[test]
    fn rt_request_resolves_built_in_and_extra_stages() {
        let mut c = StackConfig::default();
        c.stage.push(crate::config::ExtraStage {
            name: "guard".into(),
            binary: "x".into(),
            priority: 42,
            cpu: Some(1),
            args: vec![],
        });
        let r = rt_request(&c, "guard", true);
        assert_eq!((r.fifo_priority, r.cpu), (Some(42), Some(1)));
        let r = rt_request(&c, "plant", true);
        assert_eq!(r.fifo_priority, Some(80));
        assert!(!r.tight_timer_slack && !r.no_idle_latency);
        let clock = r.for_clock();
        assert!(clock.tight_timer_slack && clock.no_idle_latency);
        assert!(!rt_request(&c, "plant", false).for_clock().no_idle_latency);
        assert_eq!(rt_request(&c, "ik", true).fifo_priority, Some(77));
        assert_eq!(rt_request(&c, "ik", false).fifo_priority, None);
    }
}
