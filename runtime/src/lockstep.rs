//! Stages called in order on one thread, for any chain: a [`InlineStage`] runs one
//! [`Stage`] as the process runner would (same `step`, same input policy,
//! same stamping and counting), and [`run_lockstep`] is the real-time loop
//! of the lockstep deployment over any [`LockstepChain`] — clock, plant I/O
//! and the chain's stages on one thread.
//!
//! A stage that publishes nothing leaves its successor's trigger missing,
//! and the successor's `on_missing` policy runs, exactly as its deadline
//! would fire in the multi-process stack. The offline simulation drives a
//! chain of inline stages in virtual time; this loop drives one on the real clock.

use flowbound_ipc::{IpcConfig, IpcNode};
use flowbound_messages::Keyframe;
use flowbound_messages::{
    Header, OperatorDemand, SensorFrame, StepCall, StepRecord, Topic, ValveCommand, WARMUP_TICK,
};
use flowbound_stage::fault::{self, Injector};
use flowbound_stage::state::{StateError, read_keyframe, write_keyframe};
use flowbound_stage::{
    BuildError, DigestAll, Outcome, Stage, StageContext, StampAll, Stamper, StepLog, stamper_counts,
};

use crate::clock::monotonic_ns;
use crate::keyframe::Keyframes;
use crate::plant_io::PlantIo;
use crate::ports::{SendStats, StampedSender};
use crate::runner::{
    LoopStats, Period, StageEnv, StageError, StageReport, Watchdog, apply_rt, count_outcome,
    hist_index, hist_name, ready_path, take_command, usable_command, write_report,
};
use crate::signals::StopToken;

/// One stage with its outputs, stampers and counters.
pub struct InlineStage<S: Stage> {
    /// The stage.
    pub stage: S,
    /// Its latest outputs.
    pub out: S::Outputs,
    stampers: [Stamper; 3],
    /// Its counters, in the stage-report format.
    pub report: StageReport,
    /// A fault armed by the tests, if any.
    pub fault: Option<Injector<S::Trigger, S::Outputs>>,
    log: StepLog,
    /// The record of the latest call (what the lockstep deployment
    /// republishes for the recording).
    pub step: StepRecord,
    /// The auxiliary inputs of the latest call (a keyframe's).
    aux: S::Aux,
}

impl<S: Stage> InlineStage<S>
where
    S::Outputs: StampAll,
{
    /// The stage built from `ctx`.
    pub fn new(ctx: &StageContext) -> Result<Self, BuildError> {
        Ok(InlineStage {
            stage: S::build(ctx)?,
            out: S::Outputs::default(),
            stampers: [Stamper::default(); 3],
            report: StageReport {
                stage: S::NAME.into(),
                ..Default::default()
            },
            fault: None,
            log: StepLog::new(S::NAME),
            step: StepRecord::default(),
            aux: S::Aux::default(),
        })
    }

    /// The auxiliary inputs of its latest call.
    pub fn aux(&self) -> &S::Aux {
        &self.aux
    }

    /// Writes the stage's keyframe after its latest call into `kf` (all
    /// but the header). No allocation.
    pub fn keyframe(&self, kf: &mut Keyframe) -> Result<(), StateError> {
        write_keyframe(
            kf,
            StepRecord::name_field(S::NAME),
            &self.stage,
            &self.aux,
            &self.out,
            self.log.calls(),
            stamper_counts(&self.stampers),
        )
    }

    /// Restores the stage from `kf`: it goes on as the stage that wrote it
    /// would, numbering its records and outputs from there.
    pub fn restore(&mut self, kf: &Keyframe) -> Result<(), StateError> {
        let (aux, out) = read_keyframe(kf, &mut self.stage)?;
        self.aux = aux;
        self.out = out;
        self.log.resume(kf.calls);
        for (s, n) in self.stampers.iter_mut().zip(kf.out_seqs) {
            s.resume(n);
        }
        Ok(())
    }

    /// Runs the stage on `input` (or on its absence), stamps what it
    /// publishes at `now_ns`, counts faults. `true` if it published. No
    /// allocation.
    pub fn run(&mut self, input: Option<&S::Trigger>, aux: &S::Aux, now_ns: u64) -> bool {
        self.aux = *aux;
        let mut injected = 0;
        let (outcome, call) = match input {
            Some(m) => match self.fault.as_mut() {
                Some(i) if i.corrupts_input(m.header().tick) => {
                    let mut corrupted = *m;
                    injected = i.apply_input(m.header().tick, &mut corrupted);
                    (
                        self.stage.step(&corrupted, aux, &mut self.out),
                        StepCall::Step,
                    )
                }
                _ => (self.stage.step(m, aux, &mut self.out), StepCall::Step),
            },
            None => (self.stage.on_missing(aux, &mut self.out), StepCall::Missing),
        };
        count_outcome(&mut self.report, &outcome);
        let mut digest = 0;
        if let Some(source) = outcome.source() {
            injected |= fault::apply(self.fault.as_ref(), source.tick, &mut self.out);
            self.out.stamp_all(&mut self.stampers, &source, now_ns);
            digest = self.out.digest();
            self.report.cycles += 1;
        }
        self.step = self.log.record(
            call,
            input.map(|m| m.header()),
            aux,
            Some(&outcome),
            injected,
            now_ns,
        );
        self.step.outputs_digest = digest;
        outcome.source().is_some()
    }

    /// Its report: the counters so far, with the stage's own
    /// (`Stage::counters`). Allocates: for the end of the run.
    pub fn final_report(&self) -> StageReport {
        StageReport {
            stage_counters: self.stage.counters(),
            ..self.report.clone()
        }
    }

    /// The run is stopping: the stage's last safe output (`on_stop`),
    /// stamped at `now_ns`; `true` if it gave one. Its step record of the
    /// stop is then in `step`.
    pub fn stop(&mut self, aux: &S::Aux, now_ns: u64) -> bool {
        self.aux = *aux;
        let last = self.stage.on_stop(&mut self.out);
        let outcome = last.map(Outcome::Publish);
        self.step = self
            .log
            .record(StepCall::Stop, None, aux, outcome.as_ref(), 0, now_ns);
        match last {
            Some(source) => {
                self.out.stamp_all(&mut self.stampers, &source, now_ns);
                self.step.outputs_digest = self.out.digest();
                self.report.final_safe_output = true;
                true
            }
            None => false,
        }
    }
}

/// A chain the lockstep thread can run: its stages in order on each frame,
/// the last of them answering with the valve command.
pub trait LockstepChain {
    /// The names of the stages it runs (their ready markers, their reports).
    fn stage_names(&self) -> Vec<String>;
    /// Before a cycle: takes the latest of any live inputs from outside
    /// the chain (an extra stage's limit, say). No allocation.
    fn poll_inputs(&mut self) -> Result<(), StageError> {
        Ok(())
    }
    /// Operator mode: the operator's demand for this cycle (stamped), to
    /// be used as the latest by the chain's stage that takes it.
    fn set_operator(&mut self, _demand: &OperatorDemand) {}
    /// One control cycle on `frame` (stamped), every output stamped at
    /// `now_ns`: the valve command, if the last stage published one. No
    /// allocation.
    fn cycle(&mut self, frame: &SensorFrame, now_ns: u64) -> Option<ValveCommand>;
    /// Republishes what the latest cycle published, for the recorder and
    /// any extra stage (headers already stamped). No allocation.
    fn publish(&mut self, send: &mut SendStats) -> Result<(), StageError>;
    /// Every stage's keyframe after the latest cycle (of `tick`), sent
    /// with `keyframes.send`. By default none. No allocation.
    fn keyframes(
        &mut self,
        keyframes: &mut Keyframes,
        tick: u64,
        report: &mut StageReport,
        send: &mut SendStats,
    ) -> Result<(), StageError> {
        let _ = (keyframes, tick, report, send);
        Ok(())
    }
    /// The run is stopping: publishes the stages' last safe outputs.
    fn stop(&mut self, now_ns: u64, send: &mut SendStats) -> Result<(), StageError>;
    /// The stages' counters, in the stage-report format.
    fn reports(&self) -> Vec<StageReport>;
}

/// One real-time thread: clock, plant I/O and the chain `build` makes on the
/// thread's iceoryx2 node (where it opens the senders it republishes on).
/// Writes the ready markers of the clock (`env.name`) and of every stage of
/// the chain, then each stage's report, and returns the clock's.
pub fn run_lockstep<C: LockstepChain>(
    env: &StageEnv,
    io: &mut dyn PlantIo,
    build: impl FnOnce(&IpcNode) -> Result<C, StageError>,
) -> Result<StageReport, StageError> {
    let node = IpcNode::new(&IpcConfig::new(env.prefix.clone()), "lockstep")?;
    let mut chain = build(&node)?;
    let boom = &env.ctx.boom;
    let mut frames = StampedSender::<SensorFrame>::new(&node)?
        .with_machine(boom.machine_hash, boom.joint_count as u32);
    let ticks = StampedSender::new(&node)?;
    let plant_keyframes = Keyframes::open(&node, env.keyframe_ticks)?;
    let mut keyframes = Keyframes::open(&node, env.keyframe_ticks)?;
    let (warnings, _rt_guard) = apply_rt(env, &env.rt.for_clock());
    let mut names: Vec<&'static str> =
        vec!["loop_lateness", "end_to_end", hist_name("compute", "chain")];
    names.extend_from_slice(io.histogram_names());
    let mut meter = LoopStats::new(&env.name, &names, warnings);
    let stack = &env.stack;
    let period_ns = (env.ctx.boom.dt_s * 1e9).round() as u64;
    let mut frame_stamper = Stamper::for_machine(boom.machine_hash, boom.joint_count as u32);
    let mut operator_stamper = Stamper::for_machine(boom.machine_hash, boom.joint_count as u32);
    let mut operator_tx = match io.has_operator() {
        true => Some(StampedSender::<OperatorDemand>::new(&node)?),
        false => None,
    };
    let mut operator = OperatorDemand::default();
    for name in std::iter::once(env.name.clone()).chain(chain.stage_names()) {
        let path = ready_path(&env.out, &name);
        std::fs::write(&path, b"").map_err(|source| StageError::Io { path, source })?;
    }
    let warmup = stack.warmup_periods as u64;
    // At rest on the machine's data, as in the processes' warm-up.
    crate::runner::await_machine(io, &env.name, period_ns, &env.stop);
    hold_at_rest(warmup, period_ns, io, &mut frames, &env.stop)?;
    meter.report.warmup_periods = warmup;
    meter.report.warmup_settled = true;
    // The path's frame 0 is the machine's first valid data, as in the
    // processes' handshake; its first period starts then.
    let mut frame =
        crate::runner::await_machine(io, &env.name, period_ns, &env.stop).unwrap_or_default();
    let mut period = Period::new(
        stack.overrun,
        period_ns,
        Watchdog::new(stack.command_timeout_periods, boom.machine_hash),
        (ticks, plant_keyframes),
        env.stop,
    );
    while !env.stop.is_requested() {
        let start = monotonic_ns();
        let tick = period.tick;
        if let Some(tx) = operator_tx.as_mut()
            && io.operator_demand(tick, &mut operator)
        {
            operator_stamper.stamp_origin(&mut operator, tick, start);
            tx.send_stamped(&operator, &mut meter.send)?;
            chain.set_operator(&operator);
        }
        frame_stamper.stamp_origin(&mut frame, tick, start);
        frames.send_stamped(&frame, &mut meter.send)?;
        chain.poll_inputs()?;
        let command = chain.cycle(&frame, start);
        let done = monotonic_ns();
        meter.hists[hist_index::CHAIN_COMPUTE].record(done - start);
        if let Some(cmd) = command.filter(|c| usable_command(c, tick, boom.machine_hash)) {
            let io_hists = hist_index::LOCKSTEP_IO;
            take_command(
                &cmd,
                tick,
                done,
                io,
                &mut meter,
                io_hists,
                &mut period.watchdog,
            );
        }
        // The command is ready at `done`: in time if before the next boundary
        // (republishing for the recorder is not on the control path).
        period.deadline += period_ns;
        let got_in_time = done <= period.deadline;
        chain.publish(&mut meter.send)?;
        if keyframes.due(tick) {
            chain.keyframes(&mut keyframes, tick, &mut meter.report, &mut meter.send)?;
        }
        meter.cycle();
        if !got_in_time {
            meter.report.missed_deadlines += 1;
            meter.report.first_missed_tick.get_or_insert(tick);
        }
        frame = period.end(io, &mut meter, got_in_time, hist_index::LOCKSTEP_IO)?;
    }
    meter.stop_counting();
    chain.stop(monotonic_ns(), &mut meter.send)?;
    io.safe_stop(monotonic_ns());
    meter.report.final_command_neutral = true;
    meter.report.io_counters = io.counters();
    write_stage_reports(env, &meter.report, chain.reports())?;
    meter.finish(&env.out, &env.stop)
}

/// The warm-up: the boom at rest for `periods` periods, the frames passed
/// on for the recorder and any extra stage; the chain itself is one thread
/// and has no wake-up path to warm.
fn hold_at_rest(
    periods: u64,
    period_ns: u64,
    io: &mut dyn PlantIo,
    frames: &mut StampedSender<SensorFrame>,
    stop: &StopToken,
) -> Result<(), StageError> {
    let mut deadline = monotonic_ns();
    let mut warm_send = SendStats::default();
    for k in 0..periods {
        if stop.is_requested() {
            break;
        }
        let mut frame = io.hold_frame(monotonic_ns());
        let source = Header {
            tick: WARMUP_TICK | k,
            ..Default::default()
        };
        frames.send_warmup(&mut frame, &source, true, &mut warm_send)?;
        deadline += period_ns;
        io.wait_tick(deadline, stop);
    }
    Ok(())
}

/// Writes the report of each of the chain's stages. They ran on this
/// thread: their reports carry their own policy counters and the thread's
/// allocation count, warnings and supervisor state (from `clock`, the
/// thread's report). Allocates: for the end of the run.
fn write_stage_reports(
    env: &StageEnv,
    clock: &StageReport,
    reports: Vec<StageReport>,
) -> Result<(), StageError> {
    let supervisor_lost = env.stop.supervisor_lost();
    for mut r in reports {
        r.steady_state_allocations = clock.steady_state_allocations;
        r.rt_warnings = clock.rt_warnings.clone();
        r.supervisor_lost = supervisor_lost;
        write_report(&env.out, &r)?;
    }
    Ok(())
}
