//! `flowbound launch`: the launcher and supervisor. It removes what dead runs
//! left in shared memory, starts the stack in the configured deployment (five
//! stage processes, or one `flowbound stage stack` process running threads or one
//! lockstep thread) plus any `[[stack.stage]]` extras under a fresh iceoryx2
//! prefix, starts the clock once every stage is connected, records the
//! trace, shows progress, stops everything cleanly (at the end of the path,
//! after `--duration`, on Ctrl-C, or when any supervised process dies),
//! removes the shared memory it created and writes the report.
//!
//! The stages cannot be orphaned: each watches the launcher
//! ([`crate::signals::StopToken::watch_supervisor`]) and, should it die — even by
//! SIGKILL — puts its outputs to the safe state, writes its report and exits.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use flowbound_ipc::{IpcConfig, IpcNode, Receiver};
use flowbound_messages::{
    FlowDiagnostics, JointState, PathProgress, PlantTick, SensorFrame, StepRecord, SupplyLimit,
    ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Boom, Config, Deployment, ExtraStage, PlantKind};

use crate::cleanup;
use crate::runner::{StageId, StageReport, plant_stage, ready_path};
use crate::signals::StopToken;
use crate::sinks::{FileSink, LiveSink, McapSink, ProgressSink, SinkError, Sinks};
use crate::trace::TraceRow;
use flowbound_record::channels::{Cycle, Record, RunMeta};
use flowbound_record::events::{Event, Level};
use flowbound_record::latency::{LatencyEntry, LatencySummary};
use flowbound_record::raw::RawMessage;

/// How a launch is run.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// The run folder.
    pub out: PathBuf,
    /// SCHED_FIFO + mlockall for every stage.
    pub rt: bool,
    /// Stop after this long (s); default: when the path completes.
    pub duration_s: Option<f64>,
    /// Run without scaling (the reference run).
    pub unscaled: bool,
    /// Where the stage binaries are (default: beside the running executable).
    pub bin_dir: Option<PathBuf>,
    /// Hidden, for fault tests: (stage, spec) passed as `--fault spec`.
    pub fault: Option<(StageId, String)>,
    /// How the stages are deployed (`[stack] deployment`, `--deployment`).
    pub deployment: Deployment,
    /// Show a status line while running.
    pub progress: bool,
    /// Which first process talks to the boom.
    pub plant: PlantKind,
    /// UDP bridge address overrides (`--udp-bind`, `--udp-peer`).
    pub udp_bind: Option<std::net::SocketAddr>,
    /// See `udp_bind`.
    pub udp_peer: Option<std::net::SocketAddr>,
    /// Serve the run live over the Foxglove WebSocket protocol here.
    pub live: Option<std::net::SocketAddr>,
    /// The configuration file's name, for the recording's metadata.
    pub config_name: String,
    /// Write `run.mcap` (`--no-record` turns it off, for comparisons).
    pub record: bool,
    /// Start the Zenoh bridge (`[zenoh] enabled`, `--zenoh`).
    pub zenoh: Option<ZenohLaunch>,
}

/// The Zenoh bridge of a launch: `[zenoh]` from the configuration, with the
/// command line's overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct ZenohLaunch {
    /// The run's name in keys (`flowbound/<run name>/…`).
    pub run_name: String,
    /// Endpoints to connect to instead of `[zenoh] connect` (if any).
    pub connect: Vec<String>,
    /// Endpoints to listen on instead of `[zenoh] listen` (if any).
    pub listen: Vec<String>,
}

/// The bridge's binary, started beside the stage binaries.
pub const ZENOH_BRIDGE_STAGE: &str = "zenoh-bridge";

/// The one binary of the stack: every built-in process is `flowbound stage
/// NAME …` (one link for all of them); extra stages are binaries of their own.
pub const FLOWBOUND_BINARY: &str = "flowbound";

/// The bridge's name in the run (its ready marker, events, report).
pub const ZENOH_BRIDGE_NAME: &str = "zenoh";

pub use flowbound_rundir::{REMOTE_STOP_FILE, ZENOH_BRIDGE_REPORT};

/// The default run name: the run folder's name, with anything a Zenoh key
/// chunk may not hold replaced by `_`.
pub fn default_run_name(out: &Path) -> String {
    let name: String = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.') {
                c
            } else {
                '_'
            }
        })
        .take(64)
        .collect();
    if name.is_empty() || name.chars().all(|c| c == '.') {
        "flowbound".into()
    } else {
        name
    }
}

/// Errors that stop a launch before or while it runs.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// A file of the run folder could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// IPC set-up failed.
    #[error("{0}")]
    Ipc(#[from] flowbound_ipc::IpcError),
    /// A stage binary could not be started or did not get ready.
    #[error("{0}")]
    Start(String),
    /// A file of the run could not be written by the recorder.
    #[error(transparent)]
    Sink(#[from] SinkError),
}

pub use flowbound_rundir::LaunchReport;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LaunchError + '_ {
    move |source| LaunchError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Rows waiting for their last message, by tick.
#[derive(Default)]
struct Partial {
    state: Option<JointState>,
    demand: Option<VelocityDemand>,
    command: Option<VelocityCommand>,
    diagnostics: Option<FlowDiagnostics>,
    valve: Option<ValveCommand>,
    progress: Option<PathProgress>,
}

/// Records every message of the run in tick order.
struct Recorder {
    _node: IpcNode,
    frames: Receiver<SensorFrame>,
    states: Receiver<JointState>,
    demands: Receiver<VelocityDemand>,
    commands: Receiver<VelocityCommand>,
    diagnostics: Receiver<FlowDiagnostics>,
    valves: Receiver<ValveCommand>,
    progress: Receiver<PathProgress>,
    supplies: Receiver<SupplyLimit>,
    steps: Receiver<StepRecord>,
    ticks: Receiver<PlantTick>,
    /// When the first frame of the path (after the warm-up) was taken in.
    path_started: Option<Instant>,
    /// Ticks of the path's first 100 ms, and the deadlines missed in them.
    early_ticks: u64,
    early_misses: u64,
    supply_count: u64,
    pending: BTreeMap<u64, Partial>,
    frame_times: BTreeMap<u64, u64>,
    /// The sinks, each on its own thread.
    sinks: Sinks,
    live_dropped: Option<std::sync::Arc<std::sync::atomic::AtomicU64>>,
    live_addr: Option<std::net::SocketAddr>,
    dt_s: f64,
    rows: u64,
    next_tick: u64,
    complete_tick: Option<u64>,
    peak_cmd_lpm: f64,
    max_err_mm: f64,
    late_commands: u64,
}

/// Capacity of the recorder's subscriber queues: a second of messages.
const RECORDER_BUFFER: usize = 1024;

/// Batches a sink may fall behind by (the drain's polls: five seconds at
/// 50 Hz) before the drain drops rather than waits.
const SINK_CAPACITY: usize = 256;

impl Recorder {
    fn new(
        ipc: &IpcConfig,
        config_text: &str,
        boom: &Boom,
        opts: &LaunchOptions,
    ) -> Result<Self, LaunchError> {
        let out = &opts.out;
        let dt_s = boom.dt_s;
        let node = IpcNode::new(ipc, "launcher")?;
        let mut sinks = Sinks::default();
        sinks.add(
            "files",
            Box::new(FileSink::create(out, dt_s)?),
            SINK_CAPACITY,
        )?;
        let meta = RunMeta {
            source: "launch".into(),
            mode: if opts.unscaled { "unscaled" } else { "scaled" }.into(),
            deployment: opts.deployment.name().into(),
            config_toml: config_text.to_string(),
            plant: opts.plant.name().into(),
        };
        if opts.record {
            sinks.add(
                "mcap",
                Box::new(McapSink::create(&out.join("run.mcap"), boom, &meta)?),
                SINK_CAPACITY,
            )?;
        }
        let mut live_addr = None;
        let mut live_dropped = None;
        if let Some(addr) = opts.live {
            let live = LiveSink::bind(addr, boom, &format!("flowbound {}", opts.config_name))?;
            let bound = live.local_addr();
            eprintln!(
                "flowbound: live view at ws://{bound} (Foxglove: Open connection → Foxglove WebSocket; layout docs/foxglove-layout.json)"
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
            states: Receiver::polling(&node, RECORDER_BUFFER)?,
            demands: Receiver::polling(&node, RECORDER_BUFFER)?,
            commands: Receiver::polling(&node, RECORDER_BUFFER)?,
            diagnostics: Receiver::polling(&node, RECORDER_BUFFER)?,
            valves: Receiver::polling(&node, RECORDER_BUFFER)?,
            progress: Receiver::polling(&node, RECORDER_BUFFER)?,
            supplies: Receiver::polling(&node, RECORDER_BUFFER)?,
            steps: Receiver::polling(&node, RECORDER_BUFFER)?,
            ticks: Receiver::polling(&node, RECORDER_BUFFER)?,
            path_started: None,
            early_ticks: (0.1 / dt_s).round() as u64,
            early_misses: 0,
            supply_count: 0,
            _node: node,
            pending: BTreeMap::new(),
            frame_times: BTreeMap::new(),
            dt_s,
            rows: 0,
            next_tick: 0,
            complete_tick: None,
            peak_cmd_lpm: 0.0,
            max_err_mm: 0.0,
            late_commands: 0,
        })
    }

    /// Sleeps `pause`, then takes in everything queued. The recorder polls
    /// instead of waiting on events, so the stages notify no socket of its
    /// and it wakes 50 times a second, not 1000 (its queues hold a second).
    fn poll(&mut self, pause: Duration, record_past_completion: bool) -> Result<(), LaunchError> {
        std::thread::sleep(pause);
        // Every message also goes to the raw channels, as it came: resim
        // replays from those.
        while let Some(f) = self.frames.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Frame(f)));
            if f.header.is_warmup() {
                continue;
            }
            self.path_started.get_or_insert_with(Instant::now);
            self.frame_times
                .insert(f.header.tick, f.header.published_ns);
        }
        while let Some(m) = self.states.next()? {
            self.sinks.send(&Record::Raw(RawMessage::State(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.pending.entry(m.header.tick).or_default().state = Some(m);
        }
        while let Some(m) = self.demands.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Demand(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.pending.entry(m.header.tick).or_default().demand = Some(m);
        }
        while let Some(m) = self.commands.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Command(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.pending.entry(m.header.tick).or_default().command = Some(m);
        }
        while let Some(m) = self.diagnostics.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Diagnostics(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.pending.entry(m.header.tick).or_default().diagnostics = Some(m);
        }
        while let Some(m) = self.progress.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Progress(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.pending.entry(m.header.tick).or_default().progress = Some(m);
        }
        while let Some(m) = self.steps.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Step(m)));
        }
        while let Some(m) = self.ticks.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Tick(m)));
            if m.header.tick < self.early_ticks {
                self.early_misses += (m.in_time == 0 || m.skipped_periods > 0) as u64;
            }
        }
        while let Some(m) = self.supplies.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Supply(m)));
            if m.header.is_warmup() {
                continue;
            }
            self.sinks.send(&Record::Supply(m));
            self.supply_count += 1;
        }
        while let Some(v) = self.valves.next()? {
            self.sinks.send(&Record::Raw(RawMessage::Valve(v)));
            if v.header.is_warmup() {
                continue;
            }
            self.take_valve(v)?;
        }
        self.emit(record_past_completion)?;
        self.sinks.flush();
        Ok(())
    }

    fn take_valve(&mut self, v: ValveCommand) -> Result<(), LaunchError> {
        self.sinks.send(&Record::Valve(v));
        if v.valid != 0 {
            self.pending.entry(v.header.tick).or_default().valve = Some(v);
        }
        Ok(())
    }

    /// Writes complete rows in tick order; a tick that never completes (a
    /// missed message) is skipped once later ticks have completed.
    fn emit(&mut self, record_past_completion: bool) -> Result<(), LaunchError> {
        while let Some((&tick, part)) = self.pending.iter().next() {
            let complete = part.state.is_some()
                && part.demand.is_some()
                && part.command.is_some()
                && part.diagnostics.is_some()
                && part.valve.is_some()
                && part.progress.is_some();
            if !complete {
                // Give up on a tick only when two later ticks are complete.
                let later_complete = self
                    .pending
                    .range(tick + 1..)
                    .filter(|(_, q)| q.state.is_some() && q.valve.is_some() && q.progress.is_some())
                    .count();
                if later_complete < 2 {
                    break;
                }
                self.pending.remove(&tick);
                continue;
            }
            let part = self.pending.remove(&tick).expect("present");
            let (st, de, co, di, va, pr) = (
                part.state.unwrap(),
                part.demand.unwrap(),
                part.command.unwrap(),
                part.diagnostics.unwrap(),
                part.valve.unwrap(),
                part.progress.unwrap(),
            );
            if let Some(next_frame) = self.frame_times.get(&(tick + 1))
                && va.header.published_ns > *next_frame
            {
                self.late_commands += 1;
            }
            self.frame_times.retain(|t, _| *t + 2 > tick);
            if self.complete_tick.is_some() && !record_past_completion {
                continue;
            }
            let row = TraceRow::from_messages(self.dt_s, &st, &de, &co, &di, &va);
            self.sinks.send(&Record::Cycle(Cycle {
                state: st,
                demand: de,
                progress: pr,
                command: co,
                diagnostics: di,
                valve: va,
            }));
            self.rows += 1;
            self.next_tick = tick + 1;
            self.peak_cmd_lpm = self.peak_cmd_lpm.max(row.flow_cmd_total_lpm);
            self.max_err_mm = self.max_err_mm.max(row.err_mm);
            if pr.complete != 0 && self.complete_tick.is_none() {
                self.complete_tick = Some(tick);
            }
        }
        Ok(())
    }

    /// Something the launcher saw, for `/events`.
    fn event(&mut self, level: Level, name: &str, message: String) {
        self.sinks.send(&Record::Event(Event {
            time_ns: flowbound_sys::clock::monotonic_ns(),
            level,
            name: name.to_string(),
            message,
        }));
    }

    /// Stops every sink once everything queued is written; returns the
    /// records each had to drop.
    fn finish(self) -> Result<BTreeMap<String, crate::sinks::SinkStats>, LaunchError> {
        Ok(self.sinks.finish()?)
    }
}

/// A process to start and supervise: a stage binary, the one-process stack,
/// or an extra stage.
struct Unit {
    /// Its name in messages ("stage ik was killed by signal 9").
    name: String,
    /// The binary.
    binary: PathBuf,
    /// Arguments before the common stage arguments.
    args: Vec<String>,
    /// Arguments after `--` (an extra stage's own options).
    stage_args: Vec<String>,
    /// Ready markers it writes once its ports are open.
    ready: Vec<String>,
    /// The fault spec to pass (`--fault`), tests only.
    fault: Option<String>,
    /// A control stage: its death stops the run. (The Zenoh bridge is not
    /// one: its death is reported and the loop goes on.)
    control: bool,
}

/// A started process.
struct Proc {
    name: String,
    ready: Vec<String>,
    child: Child,
    status: Option<ExitStatus>,
    control: bool,
}

fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(sig)) => format!("was killed by signal {sig} ({})", signal_name(sig)),
        _ => "ended".into(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        _ => "signal",
    }
}

fn bin_dir(opts: &LaunchOptions) -> Result<PathBuf, LaunchError> {
    if let Some(d) = &opts.bin_dir {
        return Ok(d.clone());
    }
    let exe = std::env::current_exe()
        .map_err(|e| LaunchError::Start(format!("cannot find own executable: {e}")))?;
    // Test binaries live in target/<profile>/deps; the stage binaries one up.
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    if dir.join(FLOWBOUND_BINARY).exists() {
        Ok(dir)
    } else {
        Ok(dir.parent().map(Path::to_path_buf).unwrap_or(dir))
    }
}

/// The processes of `deployment`, in start order: extras and downstream
/// stages first, the clock last, once every stage is connected.
fn units(config: &Config, dir: &Path, opts: &LaunchOptions) -> Vec<Unit> {
    let fault_for = |name: &str| {
        opts.fault
            .as_ref()
            .filter(|(s, _)| s.name() == name)
            .map(|(_, spec)| spec.clone())
    };
    let mut units: Vec<Unit> = config
        .stack
        .stage
        .iter()
        .map(|x: &ExtraStage| {
            let binary = Path::new(&x.binary);
            Unit {
                name: x.name.clone(),
                binary: if binary.is_absolute() {
                    binary.to_path_buf()
                } else {
                    dir.join(binary)
                },
                args: vec!["--name".into(), x.name.clone()],
                stage_args: x.args.clone(),
                ready: vec![x.name.clone()],
                fault: None,
                control: true,
            }
        })
        .collect();
    if let Some(z) = &opts.zenoh {
        // First, so it is subscribed before the first frame.
        let mut args = vec!["--run-name".to_string(), z.run_name.clone()];
        for ep in &z.connect {
            args.extend(["--connect".to_string(), ep.clone()]);
        }
        for ep in &z.listen {
            args.extend(["--listen".to_string(), ep.clone()]);
        }
        units.insert(
            0,
            Unit {
                name: ZENOH_BRIDGE_NAME.into(),
                binary: dir.join(FLOWBOUND_BINARY),
                args: stage_args(ZENOH_BRIDGE_STAGE, args),
                stage_args: Vec::new(),
                ready: vec![ZENOH_BRIDGE_NAME.into()],
                fault: None,
                control: false,
            },
        );
    }
    match opts.deployment {
        Deployment::Processes => {
            for id in [
                StageId::Valve,
                StageId::Flow,
                StageId::Ik,
                StageId::Sensing,
                StageId::Plant,
            ] {
                let stage = match id {
                    StageId::Plant => plant_stage(opts.plant),
                    other => other.name(),
                };
                let mut args = Vec::new();
                if opts.unscaled && id == StageId::Flow {
                    args.push("--unscaled".into());
                }
                units.push(Unit {
                    name: id.name().into(),
                    binary: dir.join(FLOWBOUND_BINARY),
                    args: stage_args(stage, args),
                    stage_args: Vec::new(),
                    ready: vec![id.name().into()],
                    fault: fault_for(id.name()),
                    control: true,
                });
            }
        }
        d => {
            let plant = opts.plant.name();
            let mut args = vec![
                "--deployment".to_string(),
                d.name().to_string(),
                "--plant".into(),
                plant.into(),
            ];
            if opts.unscaled {
                args.push("--unscaled".into());
            }
            let fault = opts.fault.as_ref().map(|(s, spec)| {
                args.push("--name".into());
                args.push(s.name().into());
                spec.clone()
            });
            units.push(Unit {
                name: format!("stack ({})", d.name()),
                binary: dir.join(FLOWBOUND_BINARY),
                args: stage_args("stack", args),
                stage_args: Vec::new(),
                ready: StageId::ALL.iter().map(|s| s.name().to_string()).collect(),
                fault,
                control: true,
            });
        }
    }
    units
}

/// `stage NAME ARGS…`: the command line of a built-in process.
fn stage_args(stage: &str, args: Vec<String>) -> Vec<String> {
    let mut all = vec!["stage".to_string(), stage.to_string()];
    all.extend(args);
    all
}

fn spawn(
    unit: Unit,
    config_file: &Path,
    prefix: &str,
    opts: &LaunchOptions,
) -> Result<Proc, LaunchError> {
    let mut cmd = Command::new(&unit.binary);
    cmd.args(&unit.args)
        .arg("--config")
        .arg(config_file)
        .arg("--prefix")
        .arg(prefix)
        .arg("--out")
        .arg(&opts.out)
        .arg("--supervisor")
        .arg(std::process::id().to_string());
    if opts.rt {
        // The launcher said once what the system refuses.
        cmd.arg("--rt").arg("--rt-quiet");
    } else {
        // Whatever the run's configuration file says.
        cmd.arg("--no-rt");
    }
    if let Some(a) = opts.udp_bind {
        cmd.arg("--udp-bind").arg(a.to_string());
    }
    if let Some(a) = opts.udp_peer {
        cmd.arg("--udp-peer").arg(a.to_string());
    }
    if let Some(spec) = &unit.fault {
        cmd.arg("--fault").arg(spec);
    }
    if !unit.stage_args.is_empty() {
        cmd.arg("--").args(&unit.stage_args);
    }
    cmd.stdin(Stdio::null());
    let child = cmd
        .spawn()
        .map_err(|e| LaunchError::Start(format!("cannot start {}: {e}", unit.binary.display())))?;
    Ok(Proc {
        name: unit.name,
        ready: unit.ready,
        child,
        status: None,
        control: unit.control,
    })
}

/// Waits until `p` marked itself ready; fails if it exits first.
fn wait_ready(p: &mut Proc, out: &Path, stop: &StopToken) -> Result<(), LaunchError> {
    let start = Instant::now();
    while !p.ready.iter().all(|n| ready_path(out, n).exists()) {
        if let Ok(Some(status)) = p.child.try_wait() {
            p.status = Some(status);
            return Err(LaunchError::Start(format!(
                "stage {} {} before it was ready",
                p.name,
                describe(&status)
            )));
        }
        if start.elapsed() > Duration::from_secs(20) {
            return Err(LaunchError::Start(format!(
                "stage {} did not get ready within 20 s",
                p.name
            )));
        }
        if stop.is_requested() {
            return Err(LaunchError::Start("interrupted while starting".into()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Stops every process still running: SIGTERM, then SIGKILL after 5 s.
/// The control stages first, then the rest (the Zenoh bridge), so the
/// bridge's last status shows how the stages ended.
fn stop_all(procs: &mut [Proc]) {
    stop_where(procs, |p| p.control);
    stop_where(procs, |p| !p.control);
}

fn stop_where(procs: &mut [Proc], which: impl Fn(&Proc) -> bool) {
    for p in procs.iter_mut().filter(|p| which(p)) {
        if p.status.is_none() {
            // SAFETY: signalling our own child by pid.
            unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
        }
    }
    let start = Instant::now();
    for p in procs.iter_mut().filter(|p| which(p)) {
        while p.status.is_none() {
            match p.child.try_wait() {
                Ok(Some(s)) => p.status = Some(s),
                Ok(None) if start.elapsed() > Duration::from_secs(5) => {
                    let _ = p.child.kill();
                    p.status = p.child.wait().ok();
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(2)),
                Err(_) => break,
            }
        }
    }
}

/// Runs the stack once, until the path completes (or `--duration`), a
/// supervised process dies, or `stop` is requested (Ctrl-C, when the
/// caller passes the process's token). `config_text` is the configuration
/// as given (written into the run folder for the stages).
pub fn launch(
    config: &Config,
    config_text: &str,
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<LaunchReport, LaunchError> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(io(out))?;
    let config_file = out.join("config.toml");
    std::fs::write(&config_file, config_text).map_err(io(&config_file))?;
    // What an earlier run in this folder left must not be taken for ours.
    for stale in [ZENOH_BRIDGE_REPORT, REMOTE_STOP_FILE] {
        let _ = std::fs::remove_file(out.join(stale));
    }
    let boom = config.boom();
    // Everything dead runs left behind (a launcher killed before it could
    // clean up), whoever ran them; live runs are not touched.
    let dead_runs_removed = cleanup::clean_dead_runs();
    for r in &dead_runs_removed {
        eprintln!(
            "flowbound: removed {} shared-memory file(s) of a dead run (prefix {}, process {} is gone)",
            r.files, r.prefix, r.pid
        );
    }
    let rt_refused = if opts.rt {
        crate::rt::probe(&crate::runner::rt_request(
            config,
            StageId::Plant.name(),
            true,
        ))
    } else {
        Vec::new()
    };
    // First, what runs where: a user should not have to read the report to
    // learn that the run was not real-time.
    let real_time = match (opts.rt, rt_refused.is_empty()) {
        (false, _) => "off".to_string(),
        (true, true) => format!(
            "on (SCHED_FIFO {}, mlockall)",
            config
                .stack
                .priorities
                .iter()
                .map(|p| p.to_string())
                .collect::<Vec<_>>()
                .join("/")
        ),
        (true, false) => "asked for, not granted (below)".to_string(),
    };
    eprintln!(
        "flowbound launch: deployment {}, plant {}, real time {real_time}; results in {}",
        opts.deployment.name(),
        opts.plant.name(),
        out.display()
    );
    if !rt_refused.is_empty() {
        eprintln!(
            "flowbound: warning: real time refused: {}; running without it (needs root, or CAP_SYS_NICE with an rtprio and memlock limit; --no-rt silences this)",
            rt_refused.join(", ")
        );
    }
    let prefix = flowbound_ipc::fresh_prefix("fb");
    let ipc = IpcConfig::new(prefix.clone());
    // Clean once, before anything starts: stale resources of dead nodes from
    // earlier runs (a fresh prefix has none of its own).
    let _ = flowbound_ipc::clean_stale(&ipc);
    let result = run_stack(config, config_text, &boom, &ipc, &config_file, opts, stop);
    for stage in StageId::ALL {
        let _ = std::fs::remove_file(ready_path(out, stage.name()));
    }
    for x in &config.stack.stage {
        let _ = std::fs::remove_file(ready_path(out, &x.name));
    }
    let _ = std::fs::remove_file(ready_path(out, ZENOH_BRIDGE_NAME));
    let _ = flowbound_ipc::remove_shm(&prefix);
    let shm_left = flowbound_ipc::list_shm(&prefix)
        .map(|v| v.len())
        .unwrap_or(0);
    let mut report = result?;
    report.prefix = prefix;
    report.shm_left = shm_left;
    report.dead_runs_removed = dead_runs_removed;
    report.rt_refused = rt_refused;
    let path = out.join("report.json");
    let json = serde_json::to_string_pretty(&report).expect("report serializes");
    std::fs::write(&path, json + "\n").map_err(io(&path))?;
    Ok(report)
}

fn run_stack(
    config: &Config,
    config_text: &str,
    boom: &Boom,
    ipc: &IpcConfig,
    config_file: &Path,
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<LaunchReport, LaunchError> {
    let out = &opts.out;
    let dir = bin_dir(opts)?;
    keep_off_rt_cpus(config);
    let mut recorder = Recorder::new(ipc, config_text, boom, opts)?;
    let mut procs: Vec<Proc> = Vec::new();
    // Downstream first; the clock (plant) last, once every stage is connected.
    let start_result = (|| {
        for unit in units(config, &dir, opts) {
            procs.push(spawn(unit, config_file, &ipc.prefix, opts)?);
            let p = procs.last_mut().expect("just pushed");
            wait_ready(p, out, stop)?;
        }
        Ok::<(), LaunchError>(())
    })();
    if let Err(e) = start_result {
        stop_all(&mut procs);
        return Err(e);
    }
    let started = Instant::now();
    let drain_cpu_start = crate::sinks::thread_cpu_s();
    let mut failure: Option<String> = None;
    let mut stopped_by_signal: Option<i32> = None;
    let mut stop_reason_after: Option<Instant> = None;
    let mut zenoh_failure: Option<String> = None;
    loop {
        recorder.poll(Duration::from_millis(20), opts.duration_s.is_some())?;
        if stop.is_requested() {
            // Ctrl-C or SIGTERM: a clean, requested stop, not a failure.
            stopped_by_signal = Some(stop.signal());
            break;
        }
        // The bridge is off the control path: its death is reported, and
        // the run goes on without it.
        for p in procs
            .iter_mut()
            .filter(|p| !p.control && p.status.is_none())
        {
            if let Ok(Some(status)) = p.child.try_wait() {
                p.status = Some(status);
                let what = format!("the Zenoh bridge {}", describe(&status));
                eprintln!("flowbound: {what}: the control loop goes on without it");
                recorder.event(
                    Level::Warning,
                    &p.name,
                    format!("{what}: the control loop goes on without it"),
                );
                zenoh_failure = Some(what);
            }
        }
        // A stage that ends on its own has failed: none of them should.
        if failure.is_none() {
            for p in procs.iter_mut().filter(|p| p.control) {
                if let Ok(Some(status)) = p.child.try_wait() {
                    p.status = Some(status);
                    let what = format!("stage {} {}", p.name, describe(&status));
                    recorder.event(Level::Error, &p.name, format!("{what}: stopping the run"));
                    failure = Some(what);
                    // Let the survivors reach and record their safe state.
                    stop_reason_after = Some(Instant::now() + Duration::from_millis(100));
                    break;
                }
            }
        }
        if let Some(t) = stop_reason_after {
            if Instant::now() >= t {
                break;
            }
            continue;
        }
        // `--duration` is the path's: it counts from the first frame after
        // the warm-up.
        let done = match opts.duration_s {
            Some(d) => recorder
                .path_started
                .is_some_and(|t| t.elapsed().as_secs_f64() >= d),
            None => recorder.complete_tick.is_some(),
        };
        if done {
            break;
        }
    }
    let remote_stop = remote_stop_reason(out);
    let why = match (&failure, stopped_by_signal) {
        (Some(f), _) => format!("stopping the stack: {f}"),
        (None, Some(_)) if remote_stop.is_some() => format!(
            "stopping the stack: remote stop request over Zenoh ({})",
            remote_stop.as_deref().unwrap_or_default()
        ),
        (None, Some(sig)) => format!("stopping the stack: signal {sig}"),
        (None, None) if opts.duration_s.is_some() => "stopping the stack: duration reached".into(),
        (None, None) => "stopping the stack: path complete".into(),
    };
    recorder.event(Level::Info, "launcher", why);
    stop_all(&mut procs);
    // Take in what was still queued.
    for _ in 0..3 {
        recorder.poll(Duration::from_millis(1), opts.duration_s.is_some())?;
    }
    let completed = recorder.complete_tick.is_some();
    let early_misses = recorder.early_misses;
    let (trace_rows, peak_cmd_lpm, max_err_mm, late_commands, supply_count, complete_tick) = (
        recorder.rows,
        recorder.peak_cmd_lpm,
        recorder.max_err_mm,
        recorder.late_commands,
        recorder.supply_count,
        recorder.complete_tick,
    );

    let mut stages = BTreeMap::new();
    let mut histograms = BTreeMap::new();
    let names = StageId::ALL
        .iter()
        .map(|s| s.name().to_string())
        .chain(config.stack.stage.iter().map(|x| x.name.clone()));
    for name in names {
        let path = out.join(format!("stage-{name}.json"));
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(r) = serde_json::from_str::<StageReport>(&text)
        {
            for (name, h) in &r.histograms {
                histograms.insert(name.clone(), h.clone());
            }
            stages.insert(name.clone(), r);
        }
    }
    for p in procs.iter().filter(|p| p.control) {
        if let Some(status) = &p.status
            && !status.success()
            && failure.is_none()
        {
            failure = Some(format!("stage {} {}", p.name, describe(status)));
        }
    }
    for (name, r) in &stages {
        let counts = [
            ("rejected", r.rejected_inputs),
            ("missing", r.missed_inputs),
            ("mismatched", r.mismatched_inputs),
            ("stale", r.stale_inputs),
        ];
        if counts.iter().any(|(_, n)| *n > 0) {
            let list: Vec<String> = counts
                .iter()
                .filter(|(_, n)| *n > 0)
                .map(|(what, n)| format!("{n} {what}"))
                .collect();
            recorder.event(
                Level::Warning,
                name,
                format!("inputs not used: {}", list.join(", ")),
            );
        }
        if r.final_safe_output || r.final_command_neutral {
            recorder.event(
                Level::Info,
                name,
                "exited in the safe state (neutral)".into(),
            );
        }
    }
    recorder.sinks.send(&Record::Latency(LatencySummary {
        time_ns: flowbound_sys::clock::monotonic_ns(),
        window: "whole run (the stages' own histograms)".into(),
        histograms: histograms
            .iter()
            .map(|(name, h)| LatencyEntry {
                name: name.clone(),
                count: h.count,
                p50_us: h.p50_ns as f64 / 1e3,
                p99_us: h.p99_ns as f64 / 1e3,
                max_us: h.max_ns as f64 / 1e3,
            })
            .collect(),
    }));
    let live_addr = recorder.live_addr.map(|a| a.to_string());
    let live_counter = recorder.live_dropped.clone();
    let drain_cpu_s = crate::sinks::thread_cpu_s() - drain_cpu_start;
    let sink_stats = recorder.finish()?;
    let recorder_dropped: BTreeMap<String, u64> = sink_stats
        .iter()
        .map(|(k, v)| (k.clone(), v.dropped))
        .collect();
    let mut recorder_cpu_s: BTreeMap<String, f64> = sink_stats
        .iter()
        .map(|(k, v)| (k.clone(), v.cpu_s))
        .collect();
    recorder_cpu_s.insert("drain".into(), drain_cpu_s);
    let live_viewer_dropped = live_counter
        .map(|c| c.load(std::sync::atomic::Ordering::Relaxed))
        .unwrap_or(0);
    let plant = stages.get("plant");
    let skipped_periods = plant.map(|p| p.skipped_periods).unwrap_or(0);
    let wall_s = started.elapsed().as_secs_f64();
    let (stages_cpu_s, launcher_cpu_s) = (
        cpu_seconds(libc::RUSAGE_CHILDREN),
        cpu_seconds(libc::RUSAGE_SELF),
    );
    Ok(LaunchReport {
        cycles: plant.map(|p| p.cycles).unwrap_or(0),
        missed_deadlines: plant.map(|p| p.missed_deadlines).unwrap_or(late_commands),
        first_missed_tick: plant.and_then(|p| p.first_missed_tick),
        completed,
        completion_time_s: complete_tick
            .map(|t| (t + 1) as f64 * boom.dt_s)
            .unwrap_or(0.0),
        trace_rows,
        peak_commanded_lpm: peak_cmd_lpm,
        max_err_mm,
        histograms,
        stages,
        stages_cpu_s,
        launcher_cpu_s,
        wall_s,
        cpu_percent_of_one_core: 100.0 * (stages_cpu_s + launcher_cpu_s) / wall_s.max(1e-9),
        failure,
        stopped_by_signal,
        deployment: opts.deployment.name().into(),
        skipped_periods,
        dead_runs_removed: Vec::new(),
        rt_refused: Vec::new(),
        missed_first_100ms: early_misses,
        supply_limits: supply_count,
        recorder_dropped,
        recorder_cpu_percent_of_one_core: 100.0 * recorder_cpu_s.values().sum::<f64>()
            / wall_s.max(1e-9),
        recorder_cpu_s,
        live_viewer_dropped,
        live_addr,
        // Absent when the bridge did not run or died before writing it.
        zenoh_bridge: flowbound_rundir::read_json(&out.join(ZENOH_BRIDGE_REPORT)).ok(),
        zenoh_bridge_failure: zenoh_failure,
        remote_stop,
        prefix: String::new(),
        shm_left: 0,
    })
}

/// The reason of a remote stop request the Zenoh bridge delivered, if it
/// did ([`REMOTE_STOP_FILE`]).
fn remote_stop_reason(out: &Path) -> Option<String> {
    let text = std::fs::read_to_string(out.join(REMOTE_STOP_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    Some(
        v["reason"]
            .as_str()
            .unwrap_or("no reason given")
            .to_string(),
    )
}

/// Moves the launcher (recorder, status line, report) off the CPUs the
/// stages are pinned to, so its work never lands on a real-time CPU. Where
/// nothing is pinned, or nothing would be left, it stays where it is.
fn keep_off_rt_cpus(config: &Config) {
    let st = &config.stack;
    let pinned: Vec<usize> = st
        .cpus
        .iter()
        .copied()
        .chain(st.stage.iter().filter_map(|x| x.cpu))
        .collect();
    if pinned.is_empty() {
        return;
    }
    // SAFETY: sysconf with a valid name.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
    let free: Vec<usize> = (0..n.min(libc::CPU_SETSIZE as usize))
        .filter(|c| !pinned.contains(c))
        .collect();
    if free.is_empty() {
        return;
    }
    // SAFETY: cpu_set_t is plain data; CPU_SET writes within it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in free {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// User + system CPU time of `who` (RUSAGE_SELF or RUSAGE_CHILDREN), s.
pub fn cpu_seconds(who: libc::c_int) -> f64 {
    // SAFETY: getrusage fills the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(who, &mut u) };
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

/// The histogram table of the report.
pub fn histogram_table(report: &LaunchReport) -> String {
    let mut s = format!(
        "{:<24} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10}\n",
        "histogram (µs)", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    for (name, h) in &report.histograms {
        s += &format!(
            "{:<24} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10}\n",
            name,
            h.count,
            us(h.p50_ns),
            us(h.p90_ns),
            us(h.p99_ns),
            us(h.p999_ns),
            us(h.max_ns)
        );
    }
    s
}
