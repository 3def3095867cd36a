//! A chain that is not flowbound's, built on the runtime alone: two toy
//! stages and a toy machine, run in all three deployments — a process per
//! stage (this test binary re-run as each stage), a thread per stage, and
//! one lockstep thread. Nothing here touches `flowbound-runtime`'s sources
//! or the built-in chain: it is what an engineer writing a second chain
//! writes.
//!
//! The toy machine checks every command against the frame it came from, so
//! what each deployment computed is checked whatever the host's timing did.

use std::process::Command;
use std::time::{Duration, Instant};

use clap::Parser;
use flowbound_messages::{Header, JointState, SensorFrame, ValveCommand};
use flowbound_rundir::{StageReport, read_json, stage_report_path};
use flowbound_runtime::deploy::{ThreadStage, run_threads};
use flowbound_runtime::hist::LatencyHistogram;
use flowbound_runtime::lockstep::{InlineStage, LockstepChain, run_lockstep};
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::ports::SendStats;
use flowbound_runtime::runner::{StageArgs, StageEnv, StageError, run_clock, run_stage};
use flowbound_runtime::signals::StopToken;
use flowbound_runtime::supervise::{Supervised, stop_all, supervisor_args};
use flowbound_stage::{BuildError, InputFault, Outcome, Stage, StageContext};

use crate::common::{TempDir, paired};

/// Periods the toy machine runs before it asks the run to stop.
const TICKS: u64 = 300;
/// Spool per encoder count.
const SPOOL_PER_COUNT: f64 = 1e-4;

/// The encoder counts of tick `tick`, joint `j`: a pattern the machine can
/// recompute from a command's tick.
fn counts(tick: u64, j: usize) -> u32 {
    ((tick * (j as u64 + 1)) % 1000) as u32
}

/// Counts to "angles": q = counts.
struct Reader;

impl Stage for Reader {
    const NAME: &'static str = "toy_reader";
    type Trigger = SensorFrame;
    type Aux = ();
    type Outputs = (JointState,);

    fn build(_: &StageContext) -> Result<Self, BuildError> {
        Ok(Reader)
    }

    fn step(&mut self, frame: &SensorFrame, _: &(), out: &mut (JointState,)) -> Outcome {
        if frame.valid == 0 {
            return Outcome::Drop(InputFault::Invalid);
        }
        for (q, c) in out.0.q.iter_mut().zip(frame.encoder_counts) {
            *q = c as f64;
        }
        out.0.valid = 1;
        Outcome::Publish(frame.header)
    }
}

/// "Angles" to spools; neutral when its input is missing and at the stop.
struct Driver;

impl Stage for Driver {
    const NAME: &'static str = "toy_driver";
    type Trigger = JointState;
    type Aux = ();
    type Outputs = (ValveCommand,);

    fn build(_: &StageContext) -> Result<Self, BuildError> {
        Ok(Driver)
    }

    fn step(&mut self, state: &JointState, _: &(), out: &mut (ValveCommand,)) -> Outcome {
        for (s, q) in out.0.spool.iter_mut().zip(state.q) {
            *s = q * SPOOL_PER_COUNT;
        }
        out.0.valid = 1;
        Outcome::Publish(state.header)
    }

    fn on_missing(&mut self, _: &(), out: &mut (ValveCommand,)) -> Outcome {
        out.0 = ValveCommand::neutral(Header::default());
        Outcome::Drop(InputFault::Missing)
    }

    fn on_stop(&mut self, out: &mut (ValveCommand,)) -> Option<Header> {
        out.0 = ValveCommand::neutral(out.0.header);
        Some(out.0.header)
    }
}

/// The machine: frames of the counting pattern; checks each command it is
/// handed against the frame of its tick; asks for the stop after [`TICKS`].
struct ToyMachine {
    tick: u64,
    commands: u64,
    mismatched: u64,
}

impl ToyMachine {
    fn new() -> Self {
        ToyMachine {
            tick: 0,
            commands: 0,
            mismatched: 0,
        }
    }

    fn frame(&self) -> SensorFrame {
        let mut f = SensorFrame {
            valid: 1,
            ..Default::default()
        };
        for (j, c) in f.encoder_counts.iter_mut().enumerate() {
            *c = counts(self.tick, j);
        }
        f
    }
}

impl PlantIo for ToyMachine {
    fn first_frame(&mut self, _now_ns: u64) -> SensorFrame {
        self.frame()
    }
    fn hold_frame(&mut self, _now_ns: u64) -> SensorFrame {
        self.frame()
    }
    fn command(&mut self, command: &ValveCommand, _now_ns: u64, _: &mut [LatencyHistogram]) {
        self.commands += 1;
        let tick = command.header.tick;
        let expected = |j: usize| counts(tick, j) as f64 * SPOOL_PER_COUNT;
        if (0..command.spool.len()).any(|j| command.spool[j] != expected(j)) {
            self.mismatched += 1;
        }
    }
    fn next_frame(
        &mut self,
        _: &ValveCommand,
        _now_ns: u64,
        _: &mut [LatencyHistogram],
    ) -> SensorFrame {
        self.tick += 1;
        self.frame()
    }
    fn skip_periods(&mut self, _: &ValveCommand, periods: u64) {
        self.tick += periods;
    }
    fn wait_tick(&mut self, deadline_ns: u64, stop: &StopToken) {
        flowbound_runtime::clock::sleep_until(deadline_ns, stop);
        if self.tick >= TICKS {
            stop.request();
        }
    }
    fn counters(&self) -> Vec<(String, u64)> {
        vec![
            ("toy_ticks".into(), self.tick),
            ("toy_commands".into(), self.commands),
            ("toy_mismatched".into(), self.mismatched),
        ]
    }
}

/// The two stages on one lockstep thread.
struct ToyLockstep {
    reader: InlineStage<Reader>,
    driver: InlineStage<Driver>,
}

impl LockstepChain for ToyLockstep {
    fn stage_names(&self) -> Vec<String> {
        vec![Reader::NAME.into(), Driver::NAME.into()]
    }
    fn cycle(&mut self, frame: &SensorFrame, now_ns: u64) -> Option<ValveCommand> {
        let read = self.reader.run(Some(frame), &(), now_ns);
        let state = self.reader.out.0;
        let driven = self.driver.run(read.then_some(&state), &(), now_ns);
        driven.then_some(self.driver.out.0)
    }
    fn publish(&mut self, _: &mut SendStats) -> Result<(), StageError> {
        // Nobody listens to this chain's inner topics.
        Ok(())
    }
    fn stop(&mut self, now_ns: u64, _: &mut SendStats) -> Result<(), StageError> {
        self.driver.stop(&(), now_ns);
        Ok(())
    }
    fn reports(&self) -> Vec<StageReport> {
        vec![self.reader.report.clone(), self.driver.report.clone()]
    }
}

/// The stage command line every deployment parses, for this run.
fn stage_args(dir: &TempDir, prefix: &str) -> Vec<String> {
    let out = dir.join("run");
    std::fs::create_dir_all(&out).unwrap();
    [
        "toy",
        "--prefix",
        prefix,
        "--out",
        out.to_str().unwrap(),
        "--no-rt",
    ]
    .map(String::from)
    .to_vec()
}

fn env(name: &str, args: &[String], stop: StopToken) -> StageEnv {
    StageEnv::from_args(name, &StageArgs::parse_from(args), stop).unwrap()
}

const CLOCK: &str = "toy_clock";

/// What every deployment must have done: every stage reported, the
/// machine got commands, each the one its frame called for, the last
/// output safe, nothing allocated in the loops.
fn assert_ran(args: &[String], deployment: &str) {
    let out = std::path::PathBuf::from(&args[4]);
    let read = |name: &str| -> StageReport {
        read_json(&stage_report_path(&out, name)).unwrap_or_else(|e| panic!("{deployment}: {e}"))
    };
    let clock = read(CLOCK);
    let io = |k: &str| {
        clock
            .io_counters
            .iter()
            .find(|(n, _)| n == k)
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("{deployment}: no counter {k}: {:?}", clock.io_counters))
    };
    assert!(io("toy_ticks") >= TICKS, "{deployment}: {clock:?}");
    // Tick 0's command is waited for before the clock starts: at least one.
    assert!(io("toy_commands") >= 1, "{deployment}: {clock:?}");
    assert_eq!(
        io("toy_mismatched"),
        0,
        "{deployment}: a command did not match its frame"
    );
    assert!(clock.final_command_neutral, "{deployment}");
    for name in [Reader::NAME, Driver::NAME] {
        let r = read(name);
        assert!(r.cycles >= 1, "{deployment}/{name}: {r:?}");
        assert_eq!(r.rejected_inputs, 0, "{deployment}/{name}");
        assert_eq!(
            r.steady_state_allocations, 0,
            "{deployment}/{name} allocated"
        );
    }
    assert!(
        read(Driver::NAME).final_safe_output,
        "{deployment}: the driver's last output"
    );
    assert_eq!(
        clock.steady_state_allocations, 0,
        "{deployment}: the clock allocated"
    );
}

/// The run's iceoryx2 prefix; its shared memory is removed when the guard
/// drops, whether the test passed or panicked.
struct Prefix(String);

impl Drop for Prefix {
    fn drop(&mut self) {
        let _ = flowbound_ipc::remove_shm(&self.0);
    }
}

fn prefix(tag: &str) -> Prefix {
    Prefix(format!("fbtoy{tag}{}", std::process::id()))
}

#[test]
fn a_toy_chain_runs_on_threads() {
    let _paired = paired();
    let dir = TempDir::new("toy-threads");
    let prefix = prefix("t");
    let args = stage_args(&dir, &prefix.0);
    let stop = StopToken::new();
    let (reader, driver) = (
        env(Reader::NAME, &args, stop),
        env(Driver::NAME, &args, stop),
    );
    let clock_env = env(CLOCK, &args, stop);
    let stages = vec![
        ThreadStage::new(Driver::NAME, move || run_stage::<Driver>(&driver)),
        ThreadStage::new(Reader::NAME, move || run_stage::<Reader>(&reader)),
    ];
    let clock = ThreadStage::new(CLOCK, move || run_clock(&clock_env, &mut ToyMachine::new()));
    run_threads(&run_folder(&args), stages, clock, stop).unwrap();
    assert_ran(&args, "threads");
}

fn run_folder(args: &[String]) -> std::path::PathBuf {
    std::path::PathBuf::from(&args[4])
}

#[test]
fn a_toy_chain_runs_in_lockstep() {
    let _paired = paired();
    let dir = TempDir::new("toy-lockstep");
    let prefix = prefix("l");
    let args = stage_args(&dir, &prefix.0);
    let clock_env = env(CLOCK, &args, StopToken::new());
    let ctx = clock_env.ctx.clone();
    run_lockstep(&clock_env, &mut ToyMachine::new(), |_node| {
        Ok(ToyLockstep {
            reader: InlineStage::new(&ctx)?,
            driver: InlineStage::new(&ctx)?,
        })
    })
    .unwrap();
    assert_ran(&args, "lockstep");
}

const ROLE_VAR: &str = "FLOWBOUND_TOY_ROLE";
const ARGS_VAR: &str = "FLOWBOUND_TOY_ARGS";

/// A stage process's side: this test binary re-run with a role. As a
/// normal test (no role set) it does nothing.
#[test]
fn toy_stage_process_entry() {
    let Ok(role) = std::env::var(ROLE_VAR) else {
        return;
    };
    let args: Vec<String> = std::env::var(ARGS_VAR)
        .unwrap()
        .split('\n')
        .map(String::from)
        .collect();
    let parsed = StageArgs::parse_from(&args);
    let stop = flowbound_runtime::runner::process_start(&parsed);
    let env = StageEnv::from_args(&role, &parsed, stop).unwrap();
    let result = match role.as_str() {
        Reader::NAME => run_stage::<Reader>(&env),
        Driver::NAME => run_stage::<Driver>(&env),
        CLOCK => run_clock(&env, &mut ToyMachine::new()),
        other => panic!("no toy stage {other}"),
    };
    // The exit code is the stage's, not the test harness's.
    std::process::exit(match result {
        Ok(_) => 0,
        Err(e) => {
            eprintln!("{role}: {e}");
            1
        }
    });
}

#[test]
fn a_toy_chain_runs_as_processes() {
    let _paired = paired();
    let dir = TempDir::new("toy-procs");
    let prefix = prefix("p");
    let mut args = stage_args(&dir, &prefix.0);
    args.extend(supervisor_args());
    let out = run_folder(&args);
    let start = |role: &str| {
        let mut cmd = Command::new(std::env::current_exe().unwrap());
        cmd.args([
            "--exact",
            "toy_chain::toy_stage_process_entry",
            "--nocapture",
        ])
        .env(ROLE_VAR, role)
        .env(ARGS_VAR, args.join("\n"));
        Supervised::start(role, cmd, vec![role.to_string()], true).unwrap()
    };
    let stop = StopToken::new();
    let mut procs = Vec::new();
    // Downstream first, each ready before its publisher; the clock last.
    for role in [Driver::NAME, Reader::NAME, CLOCK] {
        procs.push(start(role));
        procs.last_mut().unwrap().wait_ready(&out, &stop).unwrap();
    }
    // The clock ends the run (the machine asks for the stop); then the rest stop.
    let deadline = Instant::now() + Duration::from_secs(60);
    while procs[2].poll().is_none() {
        assert!(Instant::now() < deadline, "the toy clock did not end");
        std::thread::sleep(Duration::from_millis(5));
    }
    stop_all(&mut procs);
    for p in &procs {
        assert!(p.status.unwrap().success(), "{} {:?}", p.name, p.status);
    }
    assert_ran(&args, "processes");
}
