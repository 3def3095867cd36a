//! Baseline for the latency benchmark: a bare iceoryx2 chain of five
//! processes that only forward a fixed-size 256-byte message, with the same
//! transport scheme as the real stack (publish-subscribe plus an event
//! notification per message, readers blocking in `ppoll` on the listener's
//! descriptor), but no stage logic and no `flowbound-ipc` wrapper.
//!
//! ```text
//! clock ─▶ forward1 ─▶ forward2 ─▶ forward3 ─▶ sink ─▶ clock
//! ```
//!
//! The clock wakes every period on an absolute deadline
//! (`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`, timer slack 1 ns),
//! stamps and publishes a message, and waits for it to come back from the
//! sink; the end-to-end latency is the time from stamping to its return. At
//! the end it prints p50/p99/max of the latency and of its own wake-up
//! lateness, in ns.
//!
//! It is `flowbound stage bare-chain …` (one binary with the stack, so both
//! start alike):
//!
//! ```text
//! flowbound stage bare-chain run [OPTIONS]             # start all five, report, clean up
//! flowbound stage bare-chain ROLE --prefix P [OPTIONS] # one process: clock, forward1..forward3, sink
//!
//! OPTIONS: --cycles N (10000)  --warmup N (500)  --period-us N (1000)
//!          --fifo PRIO (SCHED_FIFO + mlockall)  --cpu N (pin to one CPU)
//! ```
//!
//! Exit codes: 0 success, 2 bad usage, 1 runtime failure.

use std::ffi::OsString;
use std::process::{Command, ExitCode};
use std::time::{Duration, Instant};

use crate::{
    EVENT_ID_MAX, HISTORY_SIZE, IpcConfig, MAX_BUFFER, MAX_NODES, MAX_PUBLISHERS, MAX_SUBSCRIBERS,
    PUBLISHER_MAX_LOANED, SUBSCRIBER_BUFFER, SUBSCRIBER_MAX_BORROWED, fresh_prefix, iceoryx_config,
    monotonic_ns, remove_shm,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

/// The forwarded message: 256 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("flowbound.BareMessage.v1")]
struct BareMessage {
    /// Cycle number; `STOP` ends the chain.
    seq: u64,
    /// CLOCK_MONOTONIC time at which the clock published it, ns.
    stamped_ns: u64,
    /// Filler up to 256 bytes.
    payload: [u64; 30],
}

const STOP: u64 = u64::MAX;
const ROLES: [&str; 5] = ["clock", "forward1", "forward2", "forward3", "sink"];
/// A stage that hears nothing for this long gives up.
const IDLE_LIMIT: Duration = Duration::from_secs(10);

struct Options {
    prefix: Option<String>,
    cycles: u64,
    warmup: u64,
    period_ns: u64,
    fifo: Option<i32>,
    cpu: Option<usize>,
}

fn usage(msg: &str) -> ExitCode {
    eprintln!("flowbound stage bare-chain: {msg}");
    eprintln!(
        "usage: flowbound stage bare-chain run|clock|forward1|forward2|forward3|sink [--prefix P] \
         [--cycles N] [--warmup N] [--period-us N] [--fifo PRIO] [--cpu N]"
    );
    ExitCode::from(2)
}

fn parse(args: &[String]) -> Result<Options, String> {
    let mut o = Options {
        prefix: None,
        cycles: 10_000,
        warmup: 500,
        period_ns: 1_000_000,
        fifo: None,
        cpu: None,
    };
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        let mut value = || {
            it.next()
                .ok_or_else(|| format!("{flag} needs a value"))
                .cloned()
        };
        let num = |v: String| -> Result<u64, String> {
            v.parse::<u64>()
                .map_err(|_| format!("{flag}: '{v}' is not a non-negative integer"))
        };
        match flag.as_str() {
            "--prefix" => o.prefix = Some(value()?),
            "--cycles" => o.cycles = num(value()?)?.max(1),
            "--warmup" => o.warmup = num(value()?)?,
            "--period-us" => o.period_ns = num(value()?)?.max(10) * 1000,
            "--fifo" => o.fifo = Some(num(value()?)?.clamp(1, 99) as i32),
            "--cpu" => o.cpu = Some(num(value()?)? as usize),
            other => return Err(format!("unknown option '{other}'")),
        }
    }
    Ok(o)
}

/// Runs the bare chain with `args` (a role, then options). `relaunch` is how
/// this program starts itself for one role: the executable's arguments that
/// come before the role (`["stage", "bare-chain"]` for the `flowbound`
/// binary).
pub fn main_from(relaunch: &[&str], args: Vec<OsString>) -> ExitCode {
    let args: Vec<String> = args
        .into_iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    let Some(role) = args.first().cloned() else {
        return usage("no role given");
    };
    let opts = match parse(&args[1..]) {
        Ok(o) => o,
        Err(e) => return usage(&e),
    };
    let result = match role.as_str() {
        "run" => launch(relaunch, &args[1..], &opts),
        r if ROLES.contains(&r) => {
            let Some(prefix) = opts.prefix.clone() else {
                return usage("a single role needs --prefix");
            };
            run_role(r, &IpcConfig::new(prefix), &opts)
        }
        other => return usage(&format!("unknown role '{other}'")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("flowbound stage bare-chain {role}: {e}");
            ExitCode::from(1)
        }
    }
}

/// Starts the four forwarding stages, then the clock; waits; cleans up.
fn launch(relaunch: &[&str], args: &[String], opts: &Options) -> Result<(), String> {
    let prefix = opts.prefix.clone().unwrap_or_else(|| fresh_prefix("bare"));
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    let spawn = |role: &str| {
        Command::new(&exe)
            .args(relaunch)
            .arg(role)
            .args(args)
            .args(["--prefix", &prefix])
            .spawn()
            .map_err(|e| format!("spawn {role}: {e}"))
    };
    let mut children = Vec::new();
    let mut result = Ok(());
    for role in &ROLES[1..] {
        match spawn(role) {
            Ok(c) => children.push((*role, c)),
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    if result.is_ok() {
        // Let the stages create their ports before the clock starts.
        std::thread::sleep(Duration::from_millis(300));
        match spawn(ROLES[0]) {
            Ok(c) => children.insert(0, (ROLES[0], c)),
            Err(e) => result = Err(e),
        }
    }
    if result.is_err() {
        for (_, child) in &mut children {
            let _ = child.kill();
        }
    }
    for (role, mut child) in children {
        match child.wait() {
            Ok(s) if s.success() => {}
            Ok(s) => {
                if result.is_ok() {
                    result = Err(format!("{role} exited with {s}"));
                }
            }
            Err(e) => result = Err(format!("wait for {role}: {e}")),
        }
    }
    match remove_shm(&prefix) {
        Ok(n) => eprintln!("removed {n} iceoryx2 files of prefix {prefix}"),
        Err(e) => eprintln!("cannot remove the files of prefix {prefix}: {e}"),
    }
    result
}

struct Ports {
    _node: Node<ipc::Service>,
    input: Option<(
        Subscriber<ipc::Service, BareMessage, ()>,
        Listener<ipc::Service>,
    )>,
    output: Option<(
        Publisher<ipc::Service, BareMessage, ()>,
        Notifier<ipc::Service>,
    )>,
}

fn topic(hop: usize) -> String {
    format!("flowbound/bare/{hop}")
}

fn open_ports(role: &str, config: &IpcConfig) -> Result<Ports, String> {
    let iox = iceoryx_config(config).map_err(|e| e.to_string())?;
    let node = NodeBuilder::new()
        .config(&iox)
        .name(&NodeName::new(role).map_err(|e| format!("{e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("node: {e:?}"))?;
    let index = ROLES.iter().position(|r| *r == role).unwrap_or(0);
    // Stage i reads hop i-1 (the clock reads the last hop) and writes hop i.
    let input_hop = if index == 0 {
        ROLES.len() - 1
    } else {
        index - 1
    };
    let services = |hop: usize| -> Result<_, String> {
        let name = ServiceName::new(&topic(hop)).map_err(|e| format!("{e:?}"))?;
        let pubsub = node
            .service_builder(&name)
            .publish_subscribe::<BareMessage>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(MAX_BUFFER)
            .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
            .history_size(HISTORY_SIZE)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| format!("service {}: {e:?}", topic(hop)))?;
        let event = node
            .service_builder(&name)
            .event()
            .max_notifiers(MAX_PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .event_id_max_value(EVENT_ID_MAX)
            .open_or_create()
            .map_err(|e| format!("event service {}: {e:?}", topic(hop)))?;
        Ok((pubsub, event))
    };
    let (in_ps, in_ev) = services(input_hop)?;
    let subscriber = in_ps
        .subscriber_builder()
        .buffer_size(SUBSCRIBER_BUFFER)
        .create()
        .map_err(|e| format!("subscriber: {e:?}"))?;
    let listener = in_ev
        .listener_builder()
        .create()
        .map_err(|e| format!("listener: {e:?}"))?;
    let (out_ps, out_ev) = services(index)?;
    let publisher = out_ps
        .publisher_builder()
        .max_loaned_samples(PUBLISHER_MAX_LOANED)
        .create()
        .map_err(|e| format!("publisher: {e:?}"))?;
    let notifier = out_ev
        .notifier_builder()
        .create()
        .map_err(|e| format!("notifier: {e:?}"))?;
    Ok(Ports {
        _node: node,
        input: Some((subscriber, listener)),
        output: Some((publisher, notifier)),
    })
}

fn send(
    out: &(
        Publisher<ipc::Service, BareMessage, ()>,
        Notifier<ipc::Service>,
    ),
    msg: BareMessage,
) -> Result<(), String> {
    let sample = out.0.loan_uninit().map_err(|e| format!("loan: {e:?}"))?;
    sample
        .write_payload(msg)
        .send()
        .map_err(|e| format!("send: {e:?}"))?;
    out.1.notify().map_err(|e| format!("notify: {e:?}"))?;
    Ok(())
}

/// Consumes pending events, then takes every pending sample; returns the
/// newest.
fn take_latest(
    input: &(
        Subscriber<ipc::Service, BareMessage, ()>,
        Listener<ipc::Service>,
    ),
) -> Result<Option<BareMessage>, String> {
    input
        .1
        .try_wait(|_| {})
        .map_err(|e| format!("listener: {e:?}"))?;
    let mut newest = None;
    while let Some(s) = input.0.receive().map_err(|e| format!("receive: {e:?}"))? {
        newest = Some(*s.payload());
    }
    Ok(newest)
}

/// Blocks in `ppoll` on the listener's descriptor until a message arrives or
/// the absolute CLOCK_MONOTONIC `deadline_ns` passes.
fn wait_until(
    input: &(
        Subscriber<ipc::Service, BareMessage, ()>,
        Listener<ipc::Service>,
    ),
    deadline_ns: u64,
) -> Result<Option<BareMessage>, String> {
    // SAFETY: the descriptor lives as long as the listener; only polled.
    let fd = unsafe { input.1.file_descriptor().native_handle() };
    loop {
        if let Some(m) = take_latest(input)? {
            return Ok(Some(m));
        }
        let now = monotonic_ns();
        if now >= deadline_ns {
            return Ok(None);
        }
        let left = deadline_ns - now;
        let ts = libc::timespec {
            tv_sec: (left / 1_000_000_000) as libc::time_t,
            tv_nsec: (left % 1_000_000_000) as libc::c_long,
        };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, a live timespec, no signal mask change.
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if rc < 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EINTR) {
                return Err(format!("ppoll: {err}"));
            }
        }
    }
}

fn set_realtime(opts: &Options) -> Result<(), String> {
    if let Some(cpu) = opts.cpu {
        // SAFETY: a zeroed cpu_set_t with one bit set, for this process.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(format!(
                    "sched_setaffinity(cpu {cpu}): {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
    }
    if let Some(prio) = opts.fifo {
        // SAFETY: plain system calls on this process.
        unsafe {
            if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) != 0 {
                return Err(format!("mlockall: {}", std::io::Error::last_os_error()));
            }
            let param = libc::sched_param {
                sched_priority: prio,
            };
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
                return Err(format!(
                    "sched_setscheduler(SCHED_FIFO, {prio}): {}",
                    std::io::Error::last_os_error()
                ));
            }
        }
    }
    Ok(())
}

fn run_role(role: &str, config: &IpcConfig, opts: &Options) -> Result<(), String> {
    let mut ports = open_ports(role, config)?;
    set_realtime(opts)?;
    let input = ports.input.take().expect("input port");
    let output = ports.output.take().expect("output port");
    if role == "clock" {
        return run_clock(&input, &output, opts);
    }
    loop {
        let deadline = monotonic_ns() + IDLE_LIMIT.as_nanos() as u64;
        let Some(msg) = wait_until(&input, deadline)? else {
            return Err(format!("no message for {IDLE_LIMIT:?}"));
        };
        send(&output, msg)?;
        if msg.seq == STOP {
            return Ok(());
        }
    }
}

/// The one absolute sleep of the workspace (`flowbound-sys`), retrying after signals.
fn abs_sleep_until(deadline_ns: u64) {
    flowbound_sys::clock::sleep_until(deadline_ns, || false);
}

fn run_clock(
    input: &(
        Subscriber<ipc::Service, BareMessage, ()>,
        Listener<ipc::Service>,
    ),
    output: &(
        Publisher<ipc::Service, BareMessage, ()>,
        Notifier<ipc::Service>,
    ),
    opts: &Options,
) -> Result<(), String> {
    // SAFETY: prctl with an integer argument, this thread only.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    let total = opts.warmup + opts.cycles;
    let mut latency = Vec::with_capacity(opts.cycles as usize);
    let mut lateness = Vec::with_capacity(opts.cycles as usize);
    let mut lost = 0u64;
    let started = Instant::now();
    let mut deadline = monotonic_ns() + opts.period_ns;
    for seq in 0..total {
        abs_sleep_until(deadline);
        let woke = monotonic_ns();
        let msg = BareMessage {
            seq,
            stamped_ns: woke,
            payload: [seq; 30],
        };
        send(output, msg)?;
        // Wait for this message to come back, until shortly before the next
        // deadline.
        let next = deadline + opts.period_ns;
        let back = loop {
            match wait_until(input, next.saturating_sub(opts.period_ns / 20))? {
                Some(m) if m.seq == seq => break Some(monotonic_ns()),
                Some(_) => continue, // a late return of an older cycle
                None => break None,
            }
        };
        if seq >= opts.warmup {
            lateness.push(woke.saturating_sub(deadline));
            match back {
                Some(t) => latency.push(t - woke),
                None => lost += 1,
            }
        }
        deadline = next;
    }
    // Tell the chain to stop, and wait for the stop to come round.
    send(
        output,
        BareMessage {
            seq: STOP,
            stamped_ns: monotonic_ns(),
            payload: [0; 30],
        },
    )?;
    let _ = wait_until(input, monotonic_ns() + 1_000_000_000)?;
    let elapsed = started.elapsed();

    println!(
        "bare chain: 5 processes, 256-byte messages, period {} us, {} cycles after {} warm-up ({:.1} s){}{}",
        opts.period_ns / 1000,
        opts.cycles,
        opts.warmup,
        elapsed.as_secs_f64(),
        opts.fifo
            .map(|p| format!(", SCHED_FIFO {p}"))
            .unwrap_or_default(),
        opts.cpu
            .map(|c| format!(", pinned to CPU {c}"))
            .unwrap_or_default(),
    );
    report("end-to-end latency", &mut latency);
    report("clock wake-up lateness", &mut lateness);
    println!("lost (not back before the next period): {lost}");
    Ok(())
}

fn report(what: &str, values: &mut [u64]) {
    if values.is_empty() {
        println!("{what}: no samples");
        return;
    }
    values.sort_unstable();
    let pick = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
    println!(
        "{what} ns: p50 {} p99 {} max {} (n = {})",
        pick(0.50),
        pick(0.99),
        values[values.len() - 1],
        values.len()
    );
}
