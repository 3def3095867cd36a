//! The bridge process: the stack's topics out to Zenoh, guarded remote input
//! in. The launcher starts it with the stack when `[zenoh]` is enabled (or
//! `launch --zenoh`) and supervises it, but it is not a control stage:
//!
//! - the stages never wait for it. It reads the topics with its own polling
//!   subscribers (their queues hold a second), so a slow or stalled bridge
//!   loses only its own view, never a cycle; it never runs real-time;
//! - if it dies, the launcher reports it and the control loop goes on;
//! - what it forwards into the stack is a [`SupplyLimit`] the flow stage
//!   already treats as "lower only, finite, non-negative", after the
//!   [`crate::guard`] has checked it; a remote operator station's stick
//!   samples, as [`OperatorStick`]s the clock takes the newest of each
//!   period (`[operator] source = "zenoh"`), after the guard has checked
//!   their form, range and sequence; and a stop request, delivered to the
//!   launcher as the SIGINT Ctrl-C would send.
//!
//! Each 1 kHz topic is published at `[zenoh] publish_hz` (its latest
//! message at that rate; every message at the control rate); a valve
//! command that enters or leaves the safe state is always published.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::config::ZenohConfig;
use crossbeam::channel::{self, RecvTimeoutError};
use flowbound_ipc::{IpcConfig, IpcNode, Receiver};
use flowbound_messages::{
    FlowDiagnostics, Header, JointState, OperatorStick, PathProgress, SensorFrame, SupplyLimit,
    Topic, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::Config;
use flowbound_model::units::{lpm_to_m3s, m3s_to_lpm};
use flowbound_record::json::{self, JsonValue};
use flowbound_runtime::ports::{SendStats, StampedSender};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;

use crate::ZenohError;
use crate::guard::{InputCounts, InputGuard, RemoteStick};
use crate::keys;
use crate::session::Network;
use crate::status::{DeadlineTracker, RunState, Status, TopicLatency, finite};

use flowbound_rundir::ZENOH_BRIDGE_NAME as NAME;
use flowbound_rundir::{REMOTE_STOP_FILE, ZENOH_BRIDGE_REPORT};

/// A subscriber's handler: the payload and its arrival time (monotonic ns).
type OnSample = dyn Fn(&[u8], u64) + Send + Sync;

/// Receive buffer per topic: a second of messages.
const BUFFER: usize = flowbound_ipc::MAX_BUFFER;

/// How often the stack's topics are drained, at the least.
const POLL: Duration = Duration::from_millis(20);

/// What the bridge runs with.
#[derive(Debug, Clone)]
pub struct BridgeOptions {
    /// The run's name in keys.
    pub run_name: String,
    /// `[zenoh]` with the command line's overrides applied.
    pub zenoh: ZenohConfig,
    /// The iceoryx2 prefix of the run.
    pub prefix: String,
    /// The run folder (ready marker, report, remote stop request).
    pub out: PathBuf,
    /// The launcher: a valid remote stop is a SIGINT to it.
    pub supervisor: Option<u32>,
}

pub use flowbound_rundir::BridgeReport;

/// The remote stop request's file in the run folder, for the launcher's
/// report (the request itself is the SIGINT).
pub fn stop_request_path(out: &Path) -> PathBuf {
    out.join(REMOTE_STOP_FILE)
}

/// The configured pump limit a remote limit may not exceed, l/min: the
/// largest of the schedule, or the constant limit.
pub fn configured_limit_lpm(config: &Config) -> f64 {
    match &config.pump.limit_schedule {
        Some(points) => points.iter().map(|p| p[1]).fold(0.0, f64::max),
        None => config.pump.limit_lpm,
    }
}

/// A remote input that passed the guard.
enum Remote {
    Limit {
        lpm: f64,
        received_ns: u64,
    },
    Stick {
        stick: RemoteStick,
        received_ns: u64,
    },
    Stop {
        reason: Option<String>,
    },
}

/// One published topic: its publisher and its decimation state.
struct KeyPublisher {
    name: &'static str,
    publisher: Publisher<'static>,
    sent: u64,
}

impl KeyPublisher {
    fn put(&mut self, text: &str) {
        // Congestion control `Drop`: a slow network loses samples, never
        // holds up the bridge.
        if self.publisher.put(text.as_bytes().to_vec()).wait().is_ok() {
            self.sent += 1;
        }
    }

    /// Publishes a run status as its JSON.
    fn put_status(&mut self, status: &Status) {
        self.put(&serde_json::to_string(status).expect("status serializes"));
    }
}

/// The newest message of a topic since the last publication.
struct Latest<T> {
    outlet: Option<KeyPublisher>,
    newest: Option<T>,
    fresh: bool,
}

impl<T: JsonValue + Copy> Latest<T> {
    fn take(&mut self, m: T, every: bool, text: &mut String) {
        self.newest = Some(m);
        self.fresh = true;
        if every {
            self.publish(text);
        }
    }

    fn publish(&mut self, text: &mut String) {
        if let (Some(o), Some(m), true) = (self.outlet.as_mut(), self.newest.as_ref(), self.fresh) {
            json::encode(m, text);
            o.put(text);
        }
        self.fresh = false;
    }
}

/// The stack's topics as the bridge reads them: a polling subscriber each,
/// the newest message and its outlet, and the trackers fed from headers.
struct StackTopics {
    frames: Receiver<SensorFrame>,
    valves: Receiver<ValveCommand>,
    progress_rx: Receiver<PathProgress>,
    diag_rx: Receiver<FlowDiagnostics>,
    states_rx: Option<Receiver<JointState>>,
    demands_rx: Option<Receiver<VelocityDemand>>,
    commands_rx: Option<Receiver<VelocityCommand>>,
    state: Latest<JointState>,
    demand: Latest<VelocityDemand>,
    progress: Latest<PathProgress>,
    command: Latest<VelocityCommand>,
    diag: Latest<FlowDiagnostics>,
    valve: Latest<ValveCommand>,
    last_valid: Option<u32>,
    deadlines: DeadlineTracker,
    latency: Latencies,
}

/// The publication latency of the topics the status reports, by topic.
struct Latencies {
    state: TopicLatency,
    diagnostics: TopicLatency,
    valve: TopicLatency,
}

impl Latencies {
    fn all(&mut self) -> [&mut TopicLatency; 3] {
        [&mut self.state, &mut self.diagnostics, &mut self.valve]
    }
}

impl StackTopics {
    fn open(
        node: &IpcNode,
        session: &zenoh::Session,
        run: &str,
        topics: &[String],
    ) -> Result<Self, ZenohError> {
        let wants = |t: &str| topics.iter().any(|x| x == t);
        fn latest<T>(outlet: Option<KeyPublisher>) -> Latest<T> {
            Latest {
                outlet,
                newest: None,
                fresh: false,
            }
        }
        let outlet = |t: &'static str| -> Result<Option<KeyPublisher>, ZenohError> {
            if wants(t) {
                declare(session, run, t).map(Some)
            } else {
                Ok(None)
            }
        };
        Ok(StackTopics {
            frames: Receiver::polling(node, BUFFER)?,
            valves: Receiver::polling(node, BUFFER)?,
            progress_rx: Receiver::polling(node, BUFFER)?,
            diag_rx: Receiver::polling(node, BUFFER)?,
            states_rx: if wants("joint_state") {
                Some(Receiver::polling(node, BUFFER)?)
            } else {
                None
            },
            demands_rx: if wants("velocity_demand") {
                Some(Receiver::polling(node, BUFFER)?)
            } else {
                None
            },
            commands_rx: if wants("velocity_command") {
                Some(Receiver::polling(node, BUFFER)?)
            } else {
                None
            },
            state: latest(outlet("joint_state")?),
            demand: latest(outlet("velocity_demand")?),
            progress: latest(outlet("path_progress")?),
            command: latest(outlet("velocity_command")?),
            diag: latest(outlet("flow_diagnostics")?),
            valve: latest(outlet("valve_command")?),
            last_valid: None,
            deadlines: DeadlineTracker::default(),
            latency: Latencies {
                state: TopicLatency::new("joint_state"),
                diagnostics: TopicLatency::new("flow_diagnostics"),
                valve: TopicLatency::new("valve_command"),
            },
        })
    }

    fn drain_frames(&mut self) -> Result<(), ZenohError> {
        // The warm-up before the path is not part of the run.
        let deadlines = &mut self.deadlines;
        self.frames
            .drain_path(|f| deadlines.on_frame(f.header.tick, f.header.published_ns))?;
        Ok(())
    }

    /// Takes in everything queued, valve commands first (see
    /// [`DeadlineTracker`]); `every`: publish each message as it comes.
    fn drain(&mut self, settle: bool, every: bool, text: &mut String) -> Result<(), ZenohError> {
        let (deadlines, latency) = (&mut self.deadlines, &mut self.latency.valve);
        let (last_valid, valve) = (&mut self.last_valid, &mut self.valve);
        // The warm-up before the path is not part of the run.
        self.valves.drain_path(|v| {
            deadlines.on_valve(v.header.tick, v.header.published_ns);
            latency.record(v.header.published_ns, v.header.source_frame_ns);
            // Entering or leaving the safe state is always worth a message.
            let change = last_valid.is_some_and(|l| l != v.valid);
            *last_valid = Some(v.valid);
            valve.take(v, every || change, text);
        })?;
        if settle {
            self.deadlines.settle();
        }
        self.drain_frames()?;
        if let Some(rx) = self.states_rx.as_mut() {
            let (latency, state) = (&mut self.latency.state, &mut self.state);
            rx.drain_path(|m| {
                latency.record(m.header.published_ns, m.header.source_frame_ns);
                state.take(m, every, text);
            })?;
        }
        if let Some(rx) = self.demands_rx.as_mut() {
            rx.drain_path(|m| self.demand.take(m, every, text))?;
        }
        if let Some(rx) = self.commands_rx.as_mut() {
            rx.drain_path(|m| self.command.take(m, every, text))?;
        }
        self.progress_rx
            .drain_path(|m| self.progress.take(m, every, text))?;
        let (latency, diag) = (&mut self.latency.diagnostics, &mut self.diag);
        self.diag_rx.drain_path(|m| {
            latency.record(m.header.published_ns, m.header.source_frame_ns);
            diag.take(m, every, text);
        })?;
        Ok(())
    }

    /// Publishes each topic's newest message, if new since the last time.
    fn publish_all(&mut self, text: &mut String) {
        self.state.publish(text);
        self.demand.publish(text);
        self.command.publish(text);
        self.progress.publish(text);
        self.diag.publish(text);
        self.valve.publish(text);
    }

    fn outlets(&self) -> impl Iterator<Item = &KeyPublisher> {
        [
            self.state.outlet.as_ref(),
            self.demand.outlet.as_ref(),
            self.command.outlet.as_ref(),
            self.progress.outlet.as_ref(),
            self.diag.outlet.as_ref(),
            self.valve.outlet.as_ref(),
        ]
        .into_iter()
        .flatten()
    }

    fn published(&self) -> u64 {
        self.outlets().map(|o| o.sent).sum()
    }
}

fn current_monotonic_ns() -> u64 {
    flowbound_sys::clock::monotonic_ns()
}

/// Process CPU time (all threads, Zenoh's too), s.
fn process_cpu_s() -> f64 {
    flowbound_sys::clock::cpu_seconds(libc::RUSAGE_SELF)
}

fn declare(
    session: &zenoh::Session,
    run: &str,
    topic: &'static str,
) -> Result<KeyPublisher, ZenohError> {
    let key = keys::key(run, topic);
    let publisher = session
        .declare_publisher(key.clone())
        .encoding(Encoding::APPLICATION_JSON.with_schema(keys::schema_title(topic)))
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(|e| ZenohError::zenoh(&format!("declaring {key}"), e))?;
    Ok(KeyPublisher {
        name: topic,
        publisher,
        sent: 0,
    })
}

/// Runs the bridge until `stop` is requested (SIGTERM from the launcher, or the
/// launcher gone); returns its report (also written to the run folder).
pub fn run(
    config: &Config,
    opts: &BridgeOptions,
    stop: &flowbound_runtime::signals::StopToken,
) -> Result<BridgeReport, ZenohError> {
    let started = Instant::now();
    let cpu_start = process_cpu_s();
    let boom = config.boom();
    let z = &opts.zenoh;
    let run_name = opts.run_name.as_str();
    let net = Network::from_config(z);
    let session = net.open()?;
    let node = IpcNode::new(&IpcConfig::new(opts.prefix.clone()), "zenoh-bridge")?;
    let mut supply_tx = StampedSender::<SupplyLimit>::new(&node)?;
    let mut stick_tx = StampedSender::<OperatorStick>::new(&node)?;
    let mut taps = StackTopics::open(&node, &session, run_name, &z.topics)?;
    let mut status_out = (z.topics.iter().any(|t| t == keys::STATUS))
        .then(|| declare(&session, run_name, keys::STATUS))
        .transpose()?;

    // Remote input: checked and counted on Zenoh's thread, forwarded here.
    let configured_lpm = configured_limit_lpm(config);
    let guard =
        InputGuard::new(configured_lpm, z.max_input_rate_hz).with_stick_rate(z.max_stick_rate_hz);
    let remote = RemoteInput::open(&session, run_name, guard)?;
    // Declared last: a client that sees the token knows the inputs are live.
    let alive = declare_alive(&session, run_name)?;

    mark_ready(&opts.out)?;
    eprintln!(
        "flowbound-zenoh-bridge: run `{run_name}` on flowbound/{run_name}/* (listen {:?}, connect {:?})",
        net.listen, net.connect
    );

    let every = z.publish_hz >= 1.0 / boom.dt_s - 1e-9;
    let publish_period = Duration::from_secs_f64(1.0 / z.publish_hz);
    let poll = POLL.min(publish_period);
    let mut next_publish = Instant::now() + publish_period;
    let mut next_status = Instant::now() + Duration::from_secs(1);
    let mut report = BridgeReport {
        run_name: run_name.to_string(),
        listen: net.listen.clone(),
        connect: net.connect.clone(),
        ..Default::default()
    };
    let run_info = RunInfo {
        run: run_name,
        started,
        cpu_start,
        end_s: boom.path.end_s(),
        configured_lpm,
    };
    let machine = (boom.machine_hash, boom.joint_count as u32);
    let mut text = String::with_capacity(1024);
    let ended = loop {
        if stop.is_requested() {
            break stop_reason(stop);
        }
        let wait = next_publish
            .min(next_status)
            .saturating_duration_since(Instant::now())
            .min(poll);
        let inlets = (&mut supply_tx, &mut stick_tx);
        if remote.handle_next(wait, opts, machine, &mut taps, inlets, &mut report)? {
            continue;
        }
        taps.drain(true, every, &mut text)?;
        let now = Instant::now();
        if due(&mut next_publish, publish_period, now) && !every {
            taps.publish_all(&mut text);
        }
        if due(&mut next_status, Duration::from_secs(1), now)
            && let Some(o) = status_out.as_mut()
        {
            let counts = remote.counts();
            o.put_status(&status(&run_info, None, &report, counts, &mut taps));
        }
    };
    let counts = remote.counts();
    let last = (&run_info, counts, ended.as_str());
    publish_last(&mut taps, status_out.as_mut(), last, every, &mut report)?;
    drop(alive);
    let _ = session.close().wait();
    report.remote_input = counts;
    report.missed_deadlines = taps.deadlines.missed;
    report.frames = taps.deadlines.frames;
    finish_report(report, ended, started, cpu_start, &opts.out)
}

/// The bridge's senders into the stack: supply limits, stick samples.
type Inlets<'a> = (
    &'a mut StampedSender<SupplyLimit>,
    &'a mut StampedSender<OperatorStick>,
);

/// The remote inputs (a supply limit, a stick, a stop request): checked and counted
/// by the guard on Zenoh's thread, and what passes brought to the bridge
/// loop. The subscriptions live as long as this.
struct RemoteInput {
    // Fields drop in order: Zenoh's callbacks go before the channel and the
    // guard they feed.
    _subscriptions: [zenoh::pubsub::Subscriber<()>; 3],
    rx: channel::Receiver<Remote>,
    guard: Arc<Mutex<InputGuard>>,
}

impl RemoteInput {
    /// Subscribes to the run's remote inputs, checked by `guard`.
    fn open(
        session: &zenoh::Session,
        run_name: &str,
        guard: InputGuard,
    ) -> Result<Self, ZenohError> {
        let guard = Arc::new(Mutex::new(guard));
        // Room for a whole burst the rate limit lets through (one second's worth).
        let (tx, rx) = channel::bounded::<Remote>(1024);
        let subscriptions = subscribe_remote_input(session, run_name, &guard, tx)?;
        Ok(RemoteInput {
            _subscriptions: subscriptions,
            rx,
            guard,
        })
    }

    /// What the guard counted so far.
    fn counts(&self) -> InputCounts {
        self.guard.lock().expect("guard").counts()
    }

    /// Waits up to `wait` for a remote input that passed the guard and acts on
    /// it: a supply limit or a stick sample into the stack for `machine`, a
    /// stop request to the launcher. Whether one came (the loop then goes
    /// round again at once).
    fn handle_next(
        &self,
        wait: Duration,
        opts: &BridgeOptions,
        machine: (u64, u32),
        taps: &mut StackTopics,
        (supply_tx, stick_tx): Inlets,
        report: &mut BridgeReport,
    ) -> Result<bool, ZenohError> {
        match self.rx.recv_timeout(wait) {
            Ok(Remote::Limit { lpm, received_ns }) => {
                forward_limit(lpm, received_ns, machine, taps, supply_tx, report)?;
                Ok(true)
            }
            Ok(Remote::Stick { stick, received_ns }) => {
                let source = source_header(received_ns, machine, taps)?;
                let mut msg = OperatorStick {
                    header: Header::default(),
                    axes: stick.axes,
                    station_seq: stick.seq,
                    station_time_s: stick.t_s,
                    enable: u32::from(stick.enable),
                    reserved: 0,
                };
                stick_tx.send_derived(&mut msg, &source, &mut SendStats::default())?;
                report.sticks_forwarded += 1;
                Ok(true)
            }
            Ok(Remote::Stop { reason }) => {
                deliver_stop(opts, reason.as_deref(), report);
                Ok(true)
            }
            Err(RecvTimeoutError::Timeout) => Ok(false),
            // Only if Zenoh dropped both subscriptions: keep bridging out.
            Err(RecvTimeoutError::Disconnected) => {
                std::thread::sleep(wait);
                Ok(false)
            }
        }
    }
}

/// At the end: what the stages published while stopping (the valve's final
/// neutral), the last status (`ended` and why), and each key's count into
/// the report.
fn publish_last(
    taps: &mut StackTopics,
    mut status_out: Option<&mut KeyPublisher>,
    (run_info, counts, ended): (&RunInfo, InputCounts, &str),
    every: bool,
    report: &mut BridgeReport,
) -> Result<(), ZenohError> {
    let mut text = String::new();
    taps.drain(false, every, &mut text)?;
    taps.publish_all(&mut text);
    if let Some(o) = status_out.as_deref_mut() {
        o.put_status(&status(run_info, Some(ended), report, counts, taps));
    }
    for o in taps.outlets().chain(status_out.as_deref()) {
        report.published.insert(o.name.to_string(), o.sent);
    }
    Ok(())
}

/// Why the bridge stops, for its last status and report.
fn stop_reason(stop: &flowbound_runtime::signals::StopToken) -> String {
    if stop.supervisor_lost() {
        "the launcher is gone".to_string()
    } else {
        "the run ended".to_string()
    }
}

/// The bridge's liveliness token: while it is declared, clients know the
/// run's remote inputs are live.
fn declare_alive(
    session: &zenoh::Session,
    run_name: &str,
) -> Result<zenoh::liveliness::LivelinessToken, ZenohError> {
    let alive_key = keys::key(run_name, keys::ALIVE);
    session
        .liveliness()
        .declare_token(alive_key.clone())
        .wait()
        .map_err(|e| ZenohError::zenoh(&format!("declaring {alive_key}"), e))
}

/// Whether the periodic job at `next` is due at `now`; if so, moves `next`
/// on by `period` (from now, after a stall longer than a period).
fn due(next: &mut Instant, period: Duration, now: Instant) -> bool {
    if now < *next {
        return false;
    }
    *next += period;
    if *next < now {
        *next = now + period;
    }
    true
}

/// Marks the bridge ready in the run folder: its subscriptions and
/// publishers are declared.
fn mark_ready(out: &Path) -> Result<(), ZenohError> {
    let path = flowbound_rundir::ready_path(out, NAME);
    std::fs::write(&path, b"").map_err(|source| ZenohError::Io { path, source })
}

/// Completes the bridge's report with its cost and end, and writes it to
/// the run folder.
fn finish_report(
    mut report: BridgeReport,
    ended: String,
    started: Instant,
    cpu_start: f64,
    out: &Path,
) -> Result<BridgeReport, ZenohError> {
    report.wall_s = started.elapsed().as_secs_f64();
    report.cpu_s = process_cpu_s() - cpu_start;
    report.cpu_percent_of_one_core = 100.0 * report.cpu_s / report.wall_s.max(1e-9);
    report.ended = ended;
    let path = out.join(ZENOH_BRIDGE_REPORT);
    let text = serde_json::to_string_pretty(&report).expect("report serializes");
    std::fs::write(&path, text + "\n").map_err(|source| ZenohError::Io { path, source })?;
    Ok(report)
}

/// The remote inputs' subscriptions (a supply limit, a stick, a stop request):
/// each sample is checked and counted by `guard` on Zenoh's thread, and
/// what passes goes to `input_tx` for the bridge loop.
fn subscribe_remote_input(
    session: &zenoh::Session,
    run_name: &str,
    guard: &Arc<Mutex<InputGuard>>,
    input_tx: channel::Sender<Remote>,
) -> Result<[zenoh::pubsub::Subscriber<()>; 3], ZenohError> {
    let subscribe = |topic: &str, on: Box<OnSample>| {
        let key = keys::key(run_name, topic);
        session
            .declare_subscriber(key.clone())
            .callback(move |sample: zenoh::sample::Sample| {
                on(&sample.payload().to_bytes(), current_monotonic_ns())
            })
            .wait()
            .map_err(|e| ZenohError::zenoh(&format!("subscribing to {key}"), e))
    };
    let (g, tx) = (guard.clone(), input_tx.clone());
    let limit = subscribe(
        keys::SUPPLY_LIMIT,
        Box::new(move |payload, now| {
            let r = g.lock().expect("guard").supply_limit(payload, now);
            if let Ok(lpm) = r {
                let _ = tx.try_send(Remote::Limit {
                    lpm,
                    received_ns: now,
                });
            }
        }),
    )?;
    let (g, tx) = (guard.clone(), input_tx.clone());
    let stick = subscribe(
        keys::OPERATOR_STICK,
        Box::new(move |payload, now| {
            let r = g.lock().expect("guard").stick(payload, now);
            if let Ok(stick) = r {
                let _ = tx.try_send(Remote::Stick {
                    stick,
                    received_ns: now,
                });
            }
        }),
    )?;
    let (g, tx) = (guard.clone(), input_tx);
    let stop = subscribe(
        keys::STOP,
        Box::new(move |payload, now| {
            let r = g.lock().expect("guard").stop(payload, now);
            if let Ok(reason) = r {
                let _ = tx.try_send(Remote::Stop { reason });
            }
        }),
    )?;
    Ok([limit, stick, stop])
}

/// The header a remote input forwarded into the stack derives from: the
/// tick of the newest frame now, the time it was received, for `machine`
/// (its hash and joint count: the stack's, or the stages ignore it).
fn source_header(
    received_ns: u64,
    (machine_hash, joint_count): (u64, u32),
    taps: &mut StackTopics,
) -> Result<Header, ZenohError> {
    taps.drain_frames()?;
    Ok(Header {
        seq: 0,
        tick: taps.deadlines.newest_tick().unwrap_or(0),
        published_ns: received_ns,
        source_frame_ns: received_ns,
        machine_hash,
        joint_count,
        reserved: 0,
    })
}

/// Forwards a remote supply limit into the stack, in force from the tick
/// of the newest frame now, for `machine` (its hash and joint count: the
/// stack's, or the flow stage ignores the limit).
fn forward_limit(
    lpm: f64,
    received_ns: u64,
    machine: (u64, u32),
    taps: &mut StackTopics,
    supply_tx: &mut StampedSender<SupplyLimit>,
    report: &mut BridgeReport,
) -> Result<(), ZenohError> {
    let source = source_header(received_ns, machine, taps)?;
    let mut msg = SupplyLimit {
        header: Header::default(),
        limit_m3s: lpm_to_m3s(lpm),
        grant_seq: 0,
        share: 0,
        reserved: 0,
    };
    // The bridge's own sends are not counted against a loop.
    supply_tx.send_derived(&mut msg, &source, &mut SendStats::default())?;
    report.limits_forwarded += 1;
    report.last_remote_limit_lpm = Some(lpm);
    Ok(())
}

/// Records the request in the run folder and signals the launcher, as
/// Ctrl-C does. Without a launcher there is nothing to stop.
fn deliver_stop(opts: &BridgeOptions, reason: Option<&str>, report: &mut BridgeReport) {
    let why = reason.unwrap_or("(no reason given)");
    let Some(pid) = opts.supervisor else {
        eprintln!(
            "flowbound-zenoh-bridge: remote stop request ({why}) ignored: no launcher to stop"
        );
        return;
    };
    eprintln!("flowbound-zenoh-bridge: remote stop request ({why}): stopping the run");
    let record = serde_json::json!({ "reason": reason, "received_ns": current_monotonic_ns() });
    let _ = std::fs::write(stop_request_path(&opts.out), record.to_string());
    report.stop_requested = true;
    // SAFETY: kill with our supervisor's pid and a valid signal.
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGINT) };
}

/// What a status says that does not change during the run.
struct RunInfo<'a> {
    run: &'a str,
    started: Instant,
    cpu_start: f64,
    end_s: f64,
    configured_lpm: f64,
}

/// The run's status now (`ended`: the run is over, and why).
fn status(
    i: &RunInfo,
    ended: Option<&str>,
    report: &BridgeReport,
    counts: InputCounts,
    taps: &mut StackTopics,
) -> Status {
    let (state, reason) = match ended {
        Some(why) => (RunState::Ended, Some(why.to_string())),
        None => (RunState::Running, None),
    };
    let uptime_s = i.started.elapsed().as_secs_f64();
    let (mut latency_1s, mut latency_run) = (Vec::new(), Vec::new());
    for l in taps.latency.all() {
        let (w, r) = l.take_rows();
        latency_1s.push(w);
        latency_run.push(r);
    }
    Status {
        run: i.run.to_string(),
        state,
        reason,
        uptime_s,
        tick: taps.deadlines.newest_tick().unwrap_or(0),
        frames: taps.deadlines.frames,
        missed_deadlines: taps.deadlines.missed,
        s: taps.progress.newest.and_then(|p| finite(p.s)),
        s_end: i.end_s,
        complete: taps.progress.newest.is_some_and(|p| p.complete != 0),
        s_dot: taps.progress.newest.and_then(|p| finite(p.s_dot)),
        flow_cmd_total_lpm: taps
            .diag
            .newest
            .and_then(|d| finite(m3s_to_lpm(d.flow_cmd_total_m3s))),
        flow_req_total_lpm: taps
            .diag
            .newest
            .and_then(|d| finite(m3s_to_lpm(d.flow_req_total_m3s))),
        pump_limit_lpm: taps
            .diag
            .newest
            .and_then(|d| finite(m3s_to_lpm(d.pump_limit_m3s))),
        configured_limit_lpm: i.configured_lpm,
        remote_limit_lpm: report.last_remote_limit_lpm,
        valve_valid: taps.valve.newest.map(|v| v.valid != 0 && v.is_finite()),
        latency_1s,
        latency_run,
        remote_input: counts,
        published: taps.published(),
        bridge_cpu_percent: 100.0 * (process_cpu_s() - i.cpu_start) / uptime_s.max(1e-9),
    }
}
