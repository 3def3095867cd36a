//! The flowbound chain's one-process deployments, chosen by `[stack]
//! deployment`, on the runtime's generic ones:
//!
//! - `threads`: the four stages and the clock each on a thread of its own
//!   ([`flowbound_runtime::deploy::run_threads`]).
//! - `lockstep`: one real-time thread, clocked like the plant, that calls the
//!   stages in order every period ([`Chain`] as a
//!   [`flowbound_runtime::lockstep::LockstepChain`]) and republishes every
//!   message over iceoryx2 for the recorder and any extra stages. The
//!   end-to-end latency is the sum of the stages' compute.
//!
//! `flowbound stage stack` runs either under the launcher's supervision;
//! the five-process deployment needs neither (each stage is its own
//! process).

use flowbound_flow::FlowStage;
use flowbound_ik::IkStage;
use flowbound_ipc::handoff::Alarm;
use flowbound_ipc::{IpcNode, Receiver, SUBSCRIBER_BUFFER};
use flowbound_messages::{
    BUNDLE_STEPS, CycleBundle, FlowDiagnostics, Header, JointState, OperatorDemand, PathProgress,
    SensorFrame, StepRecord, SupplyLimit, ValveCommand, VelocityCommand, VelocityDemand, bundled,
};
use flowbound_model::config::PlantKind;
use flowbound_runtime::clock::monotonic_ns;
use flowbound_runtime::config::Deployment;
use flowbound_runtime::deploy::{ThreadStage, run_threads};
use flowbound_runtime::keyframe::Keyframes;
use flowbound_runtime::lockstep::{LockstepChain, run_lockstep};
use flowbound_runtime::ports::{SendStats, StampedSender};
use flowbound_runtime::rt::RtRequest;
use flowbound_runtime::runner::{
    StageEnv, StageError, StageReport, exit_code, process_start, run_clock, run_corruptible_stage,
};
use flowbound_runtime::signals::StopToken;
use flowbound_sensing::SensingStage;
use flowbound_stage::fault::Fault;
use flowbound_valve::ValveStage;

use crate::builtin::{BuiltinArgs, StageId, open_plant_io};
use crate::chain::{Chain, Published};

/// Runs the whole chain in this process in `deployment` (threads or
/// lockstep) until `stop` is requested (or a stage ends on its own, which
/// requests it).
pub fn run(
    deployment: Deployment,
    kind: PlantKind,
    args: &BuiltinArgs,
    stop: StopToken,
) -> Result<(), StageError> {
    match deployment {
        Deployment::Threads => run_chain_threads(kind, args, stop),
        Deployment::Lockstep => run_chain_lockstep(kind, args, stop).map(|_| ()),
        Deployment::Processes => Err(StageError::Setup(
            "the processes deployment runs one process per stage, not the one-process stack".into(),
        )),
    }
}

/// The environment of stage `id` in the one-process stack.
fn env_for(id: StageId, args: &BuiltinArgs, stop: StopToken) -> Result<StageEnv, StageError> {
    let mut a = args.clone();
    a.stage.name = Some(id.name().to_string());
    // Fault injection (`--fault`) is for one stage: the launcher names it.
    if args.stage.name.as_deref() != Some(id.name()) {
        a.stage.fault = None;
    }
    a.env(id.name(), stop)
}

/// One thread per stage; the clock starts once the other four are ready.
fn run_chain_threads(
    kind: PlantKind,
    args: &BuiltinArgs,
    stop: StopToken,
) -> Result<(), StageError> {
    // Every hop of the chain is between two of these threads. They run one
    // after another, so with SCHED_FIFO granted, unless `[stack] cpus`
    // places them, they share one CPU (the last this process may use): a
    // hand-off then wakes a thread on its own CPU, without a cross-CPU
    // interrupt (docs/benchmarks.md: 19 µs end to end against 57 µs spread
    // out). Without SCHED_FIFO they stay free to move, away from a busy CPU.
    let plant_env = env_for(StageId::Plant, args, stop)?;
    let fifo = fifo_granted(&plant_env);
    let shared_cpu = flowbound_runtime::rt::last_allowed_cpu().filter(|_| fifo);
    let env_for = |id, args, stop| -> Result<StageEnv, StageError> {
        let mut env = env_for(id, args, stop)?;
        env.in_process = true;
        if env.stack.cpus.is_empty() && shared_cpu.is_some() {
            env.rt.cpu = shared_cpu;
        }
        Ok(env)
    };
    let stage = |id: StageId| -> Result<ThreadStage, StageError> {
        let env = env_for(id, args, stop)?;
        Ok(ThreadStage::new(id.name(), move || match id {
            StageId::Sensing => run_corruptible_stage::<SensingStage>(&env),
            StageId::Ik => run_corruptible_stage::<IkStage>(&env),
            StageId::Flow => run_corruptible_stage::<FlowStage>(&env),
            StageId::Valve => run_corruptible_stage::<ValveStage>(&env),
            StageId::Plant => unreachable!("the clock is not a downstream stage"),
        }))
    };
    // Started from the valve back to sensing, each ready before its publisher.
    let stages = StageId::DOWNSTREAM
        .into_iter()
        .rev()
        .map(stage)
        .collect::<Result<Vec<_>, _>>()?;
    let plant_env = env_for(StageId::Plant, args, stop)?;
    if fifo {
        start_alarm(&plant_env)?;
    }
    let plant_args = args.clone();
    let clock = ThreadStage::new(StageId::Plant.name(), move || {
        let mut io = open_plant_io(kind, &plant_env, &plant_args)?;
        run_clock(&plant_env, io.as_mut())
    });
    run_threads(&args.stage.out, stages, clock, stop)
}

/// Whether the clock's SCHED_FIFO request (if real time is on) would be
/// granted here: asked once on a short-lived thread ([`rt::probe`]).
///
/// [`rt::probe`]: flowbound_runtime::rt::probe
fn fifo_granted(clock: &StageEnv) -> bool {
    let Some(priority) = clock.rt.fifo_priority else {
        return false;
    };
    let request = RtRequest {
        fifo_priority: Some(priority),
        ..RtRequest::default()
    };
    flowbound_runtime::rt::probe(&request).is_empty()
}

/// Starts the process's alarm thread ([`flowbound_ipc::handoff::Alarm`]),
/// which keeps the stages' input deadlines so that no hop arms a kernel
/// timer: at the clock's priority and on its CPU, since a deadline it rings
/// late is a late `on_missing`. Only with SCHED_FIFO granted: an ordinary
/// thread would put a second wake-up, and its scheduling delay, before each
/// deadline; without it the stages' waits keep their futex timeouts.
fn start_alarm(clock: &StageEnv) -> Result<(), StageError> {
    let rt = RtRequest {
        lock_memory: false,
        no_idle_latency: false,
        ..clock.rt.for_clock()
    };
    Alarm::start(move || {
        // Held for the thread's life, which is the process's.
        std::mem::forget(flowbound_runtime::rt::apply(&rt).1);
    })
    .map(|_| ())
    .map_err(StageError::from)
}

/// The senders the lockstep thread republishes on, one per output topic,
/// and the bundle of each cycle for the recorder (which takes the chain's
/// outputs and step records from it, one message a period).
struct Republishers {
    state: StampedSender<JointState>,
    demand: StampedSender<VelocityDemand>,
    command: StampedSender<VelocityCommand>,
    progress: StampedSender<PathProgress>,
    diagnostics: StampedSender<FlowDiagnostics>,
    valve: StampedSender<ValveCommand>,
    bundles: StampedSender<CycleBundle>,
    /// The bundle being filled (2 kB: not on the stack each cycle).
    bundle: Box<CycleBundle>,
    /// Bundles sent.
    bundle_seq: u64,
}

impl Republishers {
    fn new(node: &IpcNode) -> Result<Self, StageError> {
        Ok(Republishers {
            state: StampedSender::new(node)?,
            demand: StampedSender::new(node)?,
            command: StampedSender::new(node)?,
            progress: StampedSender::new(node)?,
            diagnostics: StampedSender::new(node)?,
            valve: StampedSender::new(node)?,
            bundles: StampedSender::new(node)?,
            bundle: Box::default(),
            bundle_seq: 0,
        })
    }

    /// Sends the bundle of the cycle of `tick`: the outputs in `published`
    /// (already in it) and `steps`. No allocation.
    fn send_bundle(
        &mut self,
        tick: u64,
        published: u32,
        steps: &[&StepRecord],
        st: &mut SendStats,
    ) -> Result<(), StageError> {
        self.bundle_seq += 1;
        let b = &mut *self.bundle;
        b.header = Header {
            seq: self.bundle_seq,
            tick,
            published_ns: monotonic_ns(),
            ..b.header
        };
        b.published = published;
        b.step_count = steps.len().min(BUNDLE_STEPS) as u32;
        for (slot, step) in b.steps.iter_mut().zip(steps) {
            *slot = **step;
        }
        self.bundles.send_stamped(b, st)?;
        Ok(())
    }

    /// Republishes what the chain published in the cycle of `tick`
    /// (headers already stamped), and its bundle.
    fn publish(
        &mut self,
        tick: u64,
        chain: &Chain,
        published: &Published,
        st: &mut SendStats,
    ) -> Result<(), StageError> {
        let mut parts = 0;
        if published.sensing {
            self.state.send_stamped(chain.state(), st)?;
            self.bundle.state = *chain.state();
            parts |= bundled::STATE;
        }
        if published.ik {
            self.demand.send_stamped(chain.demand(), st)?;
            self.bundle.demand = *chain.demand();
            parts |= bundled::DEMAND;
        }
        if published.flow {
            self.command.send_stamped(chain.command(), st)?;
            self.progress.send_stamped(chain.progress(), st)?;
            self.diagnostics.send_stamped(chain.diagnostics(), st)?;
            self.bundle.command = *chain.command();
            self.bundle.progress = *chain.progress();
            self.bundle.diagnostics = *chain.diagnostics();
            parts |= bundled::FLOW;
        }
        if published.valve {
            self.valve.send_stamped(chain.valve_command(), st)?;
            self.bundle.valve = *chain.valve_command();
            parts |= bundled::VALVE;
        }
        self.send_bundle(tick, parts, &chain.steps(), st)
    }
}

/// The built-in chain as the lockstep thread runs it: the four stages, the
/// senders it republishes their outputs on, the live supply limit.
struct LockstepStack {
    chain: Chain,
    published: Published,
    /// The tick of the latest cycle.
    tick: u64,
    outlets: Republishers,
    supply_rx: Receiver<SupplyLimit>,
}

impl LockstepChain for LockstepStack {
    fn stage_names(&self) -> Vec<String> {
        StageId::DOWNSTREAM
            .iter()
            .map(|id| id.name().to_string())
            .collect()
    }

    fn poll_inputs(&mut self) -> Result<(), StageError> {
        if let Some(s) = self.supply_rx.latest()?.filter(|s| !s.header.is_warmup()) {
            self.chain.supply = s;
        }
        Ok(())
    }

    fn set_operator(&mut self, demand: &OperatorDemand) {
        self.chain.operator = *demand;
    }

    fn cycle(&mut self, frame: &SensorFrame, now_ns: u64) -> Option<ValveCommand> {
        self.published = self.chain.cycle(frame, now_ns);
        self.tick = frame.header.tick;
        self.published.valve.then_some(*self.chain.valve_command())
    }

    fn publish(&mut self, send: &mut SendStats) -> Result<(), StageError> {
        self.outlets
            .publish(self.tick, &self.chain, &self.published, send)
    }

    fn keyframes(
        &mut self,
        keyframes: &mut Keyframes,
        tick: u64,
        report: &mut StageReport,
        send: &mut SendStats,
    ) -> Result<(), StageError> {
        let c = &self.chain;
        keyframes.send(tick, |kf| c.sensing.keyframe(kf), report, send)?;
        keyframes.send(tick, |kf| c.ik.keyframe(kf), report, send)?;
        keyframes.send(tick, |kf| c.flow.keyframe(kf), report, send)?;
        keyframes.send(tick, |kf| c.valve.keyframe(kf), report, send)?;
        Ok(())
    }

    fn stop(&mut self, now_ns: u64, send: &mut SendStats) -> Result<(), StageError> {
        let mut parts = 0;
        let tick = self.tick;
        if let Some(neutral) = self.chain.stop(now_ns) {
            self.outlets.valve.send_stamped(&neutral, send)?;
            self.outlets.bundle.valve = neutral;
            parts = bundled::VALVE;
        }
        let step = &self.chain.valve.step;
        self.outlets.send_bundle(tick, parts, &[step], send)
    }

    fn reports(&self) -> Vec<StageReport> {
        vec![
            self.chain.sensing.final_report(),
            self.chain.ik.final_report(),
            self.chain.flow.final_report(),
            self.chain.valve.final_report(),
        ]
    }
}

/// One real-time thread: clock, plant I/O and the four stages in order.
pub fn run_chain_lockstep(
    kind: PlantKind,
    args: &BuiltinArgs,
    stop: StopToken,
) -> Result<StageReport, StageError> {
    let env = env_for(StageId::Plant, args, stop)?;
    let mut io = open_plant_io(kind, &env, args)?;
    let mut chain = Chain::new(&env.ctx)?;
    // `--name STAGE --fault SPEC`: the launcher names the faulted stage.
    let named = args.stage.name.as_deref().and_then(StageId::from_name);
    let fault = args.stage.fault.as_deref().and_then(Fault::parse);
    if let (Some(stage), Some(fault)) = (named, fault) {
        chain.inject(stage, fault);
    }
    run_lockstep(&env, io.as_mut(), |node: &IpcNode| {
        Ok(LockstepStack {
            chain,
            published: Published::default(),
            tick: 0,
            outlets: Republishers::new(node)?,
            supply_rx: Receiver::<SupplyLimit>::polling(node, SUBSCRIBER_BUFFER)?,
        })
    })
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
    /// The stage arguments, as for every built-in stage.
    #[command(flatten)]
    pub stage: BuiltinArgs,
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
    let stop = process_start(&args.stage.stage);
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
    let result = run(deployment, kind, &args.stage, stop).map(|()| StageReport::default());
    exit_code("flowbound-stack", result)
}
