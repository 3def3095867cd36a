//! The one-process deployments, chosen by `[stack] deployment`:
//!
//! - `threads`: one thread per stage, each with its own iceoryx2 node and the
//!   same ports and loops as the stage processes ([`run_stage`], [`run_clock`]).
//! - `lockstep`: one real-time thread, clocked like the plant, that calls the
//!   stages in order every period ([`Chain`]) and republishes every message
//!   over iceoryx2 for the recorder and any extra stages. The end-to-end
//!   latency is the sum of the stages' compute.
//!
//! `flowbound stage stack` runs either under the launcher's supervision;
//! the five-process deployment needs neither (each stage binary is its own
//! process).

use std::time::{Duration, Instant};

use flowbound_flow::FlowStage;
use flowbound_ik::IkStage;
use flowbound_ipc::{IpcConfig, IpcNode, Receiver, SUBSCRIBER_BUFFER};
use flowbound_messages::{
    FlowDiagnostics, JointState, PathProgress, SensorFrame, StepRecord, SupplyLimit, Topic,
    ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Deployment, PlantKind};
use flowbound_sensing::SensingStage;
use flowbound_stage::Stamper;
use flowbound_stage::fault::Fault;
use flowbound_valve::ValveStage;

use crate::chain::{Chain, Published};
use crate::clock::monotonic_ns;
use crate::plant_io::PlantIo;
use crate::ports::{SendStats, StampedSender};
use crate::runner::{
    Meter, Period, StageArgs, StageEnv, StageError, StageId, StageReport, Watchdog, hist_name,
    open_plant_io, ready_path, run_clock, run_corruptible_stage, slot, write_report,
};
use crate::signals::StopToken;

/// Runs the whole chain in this process in `deployment` (threads or
/// lockstep) until `stop` is requested (or a stage ends on its own, which
/// requests it).
pub fn run(
    deployment: Deployment,
    kind: PlantKind,
    args: &StageArgs,
    stop: StopToken,
) -> Result<(), StageError> {
    match deployment {
        Deployment::Threads => run_threads(kind, args, stop),
        Deployment::Lockstep => run_lockstep(kind, args, stop).map(|_| ()),
        Deployment::Processes => Err(StageError::Setup(
            "the processes deployment runs one process per stage, not the one-process stack".into(),
        )),
    }
}

fn env_for(id: StageId, args: &StageArgs, stop: StopToken) -> Result<StageEnv, StageError> {
    let mut a = args.clone();
    a.name = Some(id.name().to_string());
    // Fault injection (`--fault`) is for one stage: the launcher names it.
    if args.name.as_deref() != Some(id.name()) {
        a.fault = None;
    }
    StageEnv::from_args(id.name(), &a, stop)
}

/// One thread per stage; the clock starts once the other four are ready.
/// A stage thread that ends on its own (an error, a panic) stops the rest:
/// the process then exits non-zero, which the launcher reports as a death.
fn run_threads(kind: PlantKind, args: &StageArgs, stop: StopToken) -> Result<(), StageError> {
    type Handle = std::thread::JoinHandle<Result<StageReport, StageError>>;
    let mut handles: Vec<(&'static str, Handle)> = Vec::new();
    let spawn = |name: &'static str,
                 f: Box<dyn FnOnce() -> Result<StageReport, StageError> + Send>|
     -> Result<Handle, StageError> {
        std::thread::Builder::new()
            .name(format!("fb-{name}"))
            .spawn(f)
            .map_err(|e| StageError::Setup(format!("cannot start the {name} thread: {e}")))
    };
    let envs = [
        env_for(StageId::Valve, args, stop)?,
        env_for(StageId::Flow, args, stop)?,
        env_for(StageId::Ik, args, stop)?,
        env_for(StageId::Sensing, args, stop)?,
    ];
    let [valve, flow, ik, sensing] = envs;
    let out = args.out.clone();
    handles.push((
        "valve",
        spawn(
            "valve",
            Box::new(move || run_corruptible_stage::<ValveStage>(&valve)),
        )?,
    ));
    handles.push((
        "flow",
        spawn(
            "flow",
            Box::new(move || run_corruptible_stage::<FlowStage>(&flow)),
        )?,
    ));
    handles.push((
        "ik",
        spawn(
            "ik",
            Box::new(move || run_corruptible_stage::<IkStage>(&ik)),
        )?,
    ));
    handles.push((
        "sensing",
        spawn(
            "sensing",
            Box::new(move || run_corruptible_stage::<SensingStage>(&sensing)),
        )?,
    ));
    // Downstream ready before the clock, as the launcher does for processes.
    let start = Instant::now();
    for name in ["valve", "flow", "ik", "sensing"] {
        while !ready_path(&out, name).exists() {
            if stop.is_requested() || handles.iter().any(|(_, h)| h.is_finished()) {
                break;
            }
            if start.elapsed() > Duration::from_secs(20) {
                stop.request();
                return Err(StageError::Setup(format!("stage {name} did not get ready")));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    let plant_env = env_for(StageId::Plant, args, stop)?;
    let plant_args = args.clone();
    handles.push((
        "plant",
        spawn(
            "plant",
            Box::new(move || {
                let mut io = open_plant_io(kind, &plant_env, Some(&plant_args))?;
                run_clock(&plant_env, io.as_mut())
            }),
        )?,
    ));
    // Supervise the threads: the first to end on its own stops the others.
    let mut failure: Option<String> = None;
    while !stop.is_requested() {
        if let Some((name, _)) = handles.iter().find(|(_, h)| h.is_finished()) {
            failure = Some(format!("the {name} thread ended on its own"));
            stop.request();
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    for (name, h) in handles {
        match h.join() {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => {
                failure.get_or_insert(format!("stage {name}: {e}"));
            }
            Err(_) => {
                failure.get_or_insert(format!("stage {name} panicked"));
            }
        }
    }
    match failure {
        Some(f) => Err(StageError::Setup(f)),
        None => Ok(()),
    }
}

/// The senders the lockstep thread republishes on, one per topic.
struct Outlets {
    frame: StampedSender<SensorFrame>,
    state: StampedSender<JointState>,
    demand: StampedSender<VelocityDemand>,
    command: StampedSender<VelocityCommand>,
    progress: StampedSender<PathProgress>,
    diagnostics: StampedSender<FlowDiagnostics>,
    valve: StampedSender<ValveCommand>,
    steps: StampedSender<StepRecord>,
}

impl Outlets {
    fn new(node: &IpcNode) -> Result<Self, StageError> {
        Ok(Outlets {
            frame: StampedSender::new(node)?,
            state: StampedSender::new(node)?,
            demand: StampedSender::new(node)?,
            command: StampedSender::new(node)?,
            progress: StampedSender::new(node)?,
            diagnostics: StampedSender::new(node)?,
            valve: StampedSender::new(node)?,
            steps: StampedSender::new(node)?,
        })
    }

    /// Republishes what the chain published this cycle (headers already stamped).
    fn publish(
        &mut self,
        chain: &Chain,
        published: &Published,
        st: &mut SendStats,
    ) -> Result<(), StageError> {
        if published.sensing {
            self.state.send_stamped(chain.state(), st)?;
        }
        if published.ik {
            self.demand.send_stamped(chain.demand(), st)?;
        }
        if published.flow {
            self.command.send_stamped(chain.command(), st)?;
            self.progress.send_stamped(chain.progress(), st)?;
            self.diagnostics.send_stamped(chain.diagnostics(), st)?;
        }
        if published.valve {
            self.valve.send_stamped(chain.valve_command(), st)?;
        }
        for step in chain.steps() {
            self.steps.send_stamped(step, st)?;
        }
        Ok(())
    }
}

/// One real-time thread: clock, plant I/O and the four stages in order.
pub fn run_lockstep(
    kind: PlantKind,
    args: &StageArgs,
    stop: StopToken,
) -> Result<StageReport, StageError> {
    let env = env_for(StageId::Plant, args, stop)?;
    let mut io = open_plant_io(kind, &env, Some(args))?;
    lockstep_loop(&env, io.as_mut(), args)
}

fn lockstep_loop(
    env: &StageEnv,
    io: &mut dyn PlantIo,
    args: &StageArgs,
) -> Result<StageReport, StageError> {
    let mut chain = Chain::new(&env.ctx)?;
    // `--name STAGE --fault SPEC`: the launcher names the faulted stage.
    let named = args.name.as_deref().and_then(StageId::from_name);
    let fault = args.fault.as_deref().and_then(Fault::parse);
    if let (Some(stage), Some(fault)) = (named, fault) {
        chain.inject(stage, fault);
    }
    let node = IpcNode::new(&IpcConfig::new(env.prefix.clone()), "lockstep")?;
    let mut outlets = Outlets::new(&node)?;
    let mut supply_rx = Receiver::<SupplyLimit>::polling(&node, SUBSCRIBER_BUFFER)?;
    let (warnings, _rt_guard) = crate::runner::apply_rt(env);
    let mut names: Vec<&'static str> =
        vec!["loop_lateness", "end_to_end", hist_name("compute", "chain")];
    names.extend_from_slice(io.histogram_names());
    let mut meter = Meter::new(&env.name, &names, warnings);
    let config = &env.ctx.config;
    let period_ns = (env.ctx.boom.dt_s * 1e9).round() as u64;
    let ticks = StampedSender::new(&node)?;
    let mut frame_stamper = Stamper::default();
    for id in StageId::ALL {
        let path = ready_path(&env.out, id.name());
        std::fs::write(&path, b"").map_err(|source| StageError::Io { path, source })?;
    }
    // Warm-up: the boom at rest for `warmup_periods` periods, the frames
    // passed on for the recorder and any extra stage; the chain itself is
    // one thread and has no wake-up path to warm.
    let warmup = config.stack.warmup_periods as u64;
    let mut deadline = monotonic_ns();
    let mut warm_send = SendStats::default();
    for k in 0..warmup {
        if env.stop.is_requested() {
            break;
        }
        let mut frame = io.hold_frame(monotonic_ns());
        let source = flowbound_messages::Header {
            tick: flowbound_messages::WARMUP_TICK | k,
            ..Default::default()
        };
        outlets
            .frame
            .send_warmup(&mut frame, &source, true, &mut warm_send)?;
        deadline += period_ns;
        io.wait_tick(deadline, &env.stop);
    }
    meter.report.warmup_periods = warmup;
    meter.report.warmup_settled = true;
    // The path's first period starts now, after the warm-up.
    let mut period = Period::new(
        config,
        period_ns,
        Watchdog::new(config.stack.command_timeout_periods),
        ticks,
        env.stop,
    );
    let mut frame = io.first_frame(monotonic_ns());
    while !env.stop.is_requested() {
        let start = monotonic_ns();
        let tick = period.tick;
        frame_stamper.stamp_origin(&mut frame, tick, start);
        outlets.frame.send_stamped(&frame, &mut meter.send)?;
        if let Some(s) = supply_rx.latest()?.filter(|s| !s.header.is_warmup()) {
            chain.supply = s;
        }
        let published = chain.cycle(&frame, start);
        let done = monotonic_ns();
        meter.hists[slot::CHAIN_COMPUTE].record(done - start);
        let cmd = *chain.valve_command();
        if published.valve && cmd.valid != 0 && cmd.is_finite() {
            meter.hists[slot::END_TO_END].record(done - start);
            io.command(&cmd, done, &mut meter.hists[slot::LOCKSTEP_IO..]);
            period.watchdog.accept(cmd, tick);
        }
        // The command is ready at `done`: in time if before the next boundary
        // (republishing for the recorder is not on the control path).
        period.deadline += period_ns;
        let got_in_time = done <= period.deadline;
        outlets.publish(&chain, &published, &mut meter.send)?;
        meter.cycle();
        if !got_in_time {
            // The cycle's command was not out by the next period boundary.
            meter.report.missed_deadlines += 1;
            meter.report.first_missed_tick.get_or_insert(tick);
        }
        frame = period.end(io, &mut meter, got_in_time, slot::LOCKSTEP_IO)?;
    }
    meter.stop_counting();
    if let Some(neutral) = chain.stop(monotonic_ns()) {
        outlets.valve.send_stamped(&neutral, &mut meter.send)?;
    }
    outlets
        .steps
        .send_stamped(&chain.valve.step, &mut meter.send)?;
    io.safe_stop(monotonic_ns());
    meter.report.final_command_neutral = true;
    meter.report.io_counters = io.counters();
    // The four stages ran on this thread: their reports carry their own
    // policy counters and the thread's allocation count.
    let allocations = meter.report.steady_state_allocations;
    let supervisor_lost = env.stop.supervisor_lost();
    for mut r in [
        chain.sensing.report.clone(),
        chain.ik.report.clone(),
        chain.flow.report.clone(),
        chain.valve.report.clone(),
    ] {
        r.steady_state_allocations = allocations;
        r.rt_warnings = meter.report.rt_warnings.clone();
        r.supervisor_lost = supervisor_lost;
        write_report(&env.out, &r)?;
    }
    meter.finish(&env.out, &env.stop)
}

/// Command-line arguments of `flowbound stage stack`.
#[derive(Debug, Clone, clap::Parser)]
pub struct StackArgs {
    /// `threads` or `lockstep`.
    #[arg(long)]
    pub deployment: String,
    /// The plant I/O: `sim`, `udp` or `socketcan`.
    #[arg(long, default_value = "sim")]
    pub plant: String,
    /// The stage arguments, as for every stage binary.
    #[command(flatten)]
    pub stage: StageArgs,
}

/// `main` of the one-process stack (`flowbound stage stack …`) from its
/// command line (`args[0]` names it).
pub fn stack_main_from<I, T>(args: I) -> std::process::ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    use clap::Parser;
    let args = StackArgs::parse_from(args);
    let stop = crate::runner::process_start(&args.stage);
    let deployment = match args.deployment.as_str() {
        "threads" => Deployment::Threads,
        "lockstep" => Deployment::Lockstep,
        other => {
            eprintln!("flowbound-stack: --deployment must be threads or lockstep, got '{other}'");
            return std::process::ExitCode::from(2);
        }
    };
    let kind = match PlantKind::from_name(&args.plant) {
        Some(kind) => kind,
        None => {
            let other = &args.plant;
            eprintln!("flowbound-stack: --plant must be sim, udp or socketcan, got '{other}'");
            return std::process::ExitCode::from(2);
        }
    };
    match run(deployment, kind, &args.stage, stop) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(StageError::Config(e)) => {
            eprintln!("flowbound-stack: {e}");
            std::process::ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("flowbound-stack: {e}");
            std::process::ExitCode::from(1)
        }
    }
}
