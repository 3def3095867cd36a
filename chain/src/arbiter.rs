//! `flowbound arbiter`: one pump shared by several consumers. Each period
//! it takes the reports of the stacks that share the pump (`[pump_share]`,
//! through their `pump-share` link), runs the arbiter's decision
//! ([`flowbound_arbiter::Arbiter`]) with the demand profiles it serves
//! itself, and publishes every consumer's grant on the pump's iceoryx2
//! prefix.
//!
//! The loop allocates nothing and does no I/O: each period's row goes over
//! a bounded crossbeam channel to a writer thread (`arbiter.csv`, and the
//! consumers' comings and goings on stderr); a full channel drops the row
//! and counts it rather than hold up the decision. When it stops it
//! publishes a last grant of 0 to everyone, so no stack runs on a share the
//! arbiter no longer keeps.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crossbeam::channel::{Receiver as ChannelRx, TrySendError, bounded};
use flowbound_arbiter::config::{ArbiterConfig, pump_prefix};
use flowbound_arbiter::{Arbiter, Grant, MAX_CONSUMERS, Report};
use flowbound_ipc::{IpcConfig, IpcNode, Receiver, Sender};
use flowbound_messages::{Header, PumpGrants, PumpReport};
use flowbound_model::units::m3s_to_lpm;
use flowbound_runtime::alloc::thread_allocations;
use flowbound_runtime::rt::{RtRequest, monotonic_ns};
use flowbound_runtime::signals::StopToken;
use serde::Serialize;

/// Rows queued for the writer at most (a second at 1 kHz).
const ROW_QUEUE: usize = 1024;

/// Reports the pump's service buffers between two periods.
const REPORT_BUFFER: usize = 64;

/// The arbiter's file of rows in the output folder.
pub const ARBITER_CSV: &str = "arbiter.csv";
/// Its summary in the output folder.
pub const ARBITER_JSON: &str = "arbiter.json";

/// Why the arbiter could not run.
#[derive(Debug, thiserror::Error)]
pub enum ArbiterRunError {
    /// IPC failed.
    #[error("{0}")]
    Ipc(#[from] flowbound_ipc::IpcError),
    /// The arbiter could not be built from its file.
    #[error("{0}")]
    Build(#[from] flowbound_arbiter::ArbiterError),
    /// The output folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// How a run of the arbiter goes.
#[derive(Debug, Clone)]
pub struct ArbiterOptions {
    /// Output folder (`arbiter.csv`, `arbiter.json`).
    pub out: PathBuf,
    /// Stop after this long (none: until a signal).
    pub duration_s: Option<f64>,
    /// SCHED_FIFO at this priority where the system allows.
    pub fifo_priority: Option<i32>,
}

/// One consumer's account in the summary.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ConsumerSummary {
    /// Its name.
    pub name: String,
    /// A demand profile (not a stack).
    pub profile: bool,
    /// Reports taken.
    pub reports: u64,
    /// Reports refused (not finite, or acknowledging a grant not sent).
    pub refused: u64,
    /// Periods it was live.
    pub live_periods: u64,
    /// Times it fell silent past the timeout.
    pub timeouts: u64,
    /// Its largest grant, l/min.
    pub max_grant_lpm: f64,
}

/// What the run did (`arbiter.json`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ArbiterSummary {
    /// The pump.
    pub name: String,
    /// The supply shared, l/min.
    pub supply_lpm: f64,
    /// Periods decided.
    pub periods: u64,
    /// Periods that started more than one period late.
    pub late_periods: u64,
    /// Reports from a consumer the file does not list.
    pub unknown_reports: u64,
    /// The largest sum of commitments (≤ the supply), l/min.
    pub max_committed_lpm: f64,
    /// The largest sum of grants published in one period, l/min.
    pub max_granted_lpm: f64,
    /// Rows the writer could not keep up with (dropped, not written).
    pub rows_dropped: u64,
    /// Heap allocations by the loop's own code after its first period.
    pub steady_state_allocations: u64,
    /// Allocations inside iceoryx2 after the first period: one small
    /// temporary per loaned sample, and its port bookkeeping as consumers
    /// connect and go.
    pub transport_allocations: u64,
    /// Real-time settings the system refused.
    pub rt_warnings: Vec<String>,
    /// Each consumer.
    pub consumers: Vec<ConsumerSummary>,
    /// What ran beside the loop reported (the Zenoh end's counts), or
    /// why it failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beside: Option<serde_json::Value>,
}

/// One period, for the writer.
#[derive(Debug, Clone, Copy)]
struct Row {
    t_s: f64,
    mono_ns: u64,
    seq: u64,
    committed_m3s: f64,
    required_m3s: [f64; MAX_CONSUMERS],
    grant_m3s: [f64; MAX_CONSUMERS],
    acked: [u64; MAX_CONSUMERS],
    drawn_m3s: [f64; MAX_CONSUMERS],
    live: u32,
    /// Consumers that came (bit set) or went (bit set) this period.
    came: u32,
    went: u32,
}

/// What the loop knows of each consumer beyond the arbiter's own state.
#[derive(Debug, Clone, Copy, Default)]
struct Latest {
    required_m3s: f64,
    commanded_m3s: f64,
    acked: u64,
}

/// Something run beside the loop on the pump's prefix until the loop is
/// done (the Zenoh end for consumers on other computers): started with a
/// flag that says the loop is done, joined for what it reports.
pub type Beside =
    Box<dyn FnOnce(Arc<AtomicBool>) -> std::thread::JoinHandle<Result<serde_json::Value, String>>>;

/// Runs the arbiter of `config` until `stop` (or the duration), with
/// `beside` (if any) running next to it.
pub fn run(
    config: &ArbiterConfig,
    opts: &ArbiterOptions,
    stop: &StopToken,
    beside: Option<Beside>,
) -> Result<ArbiterSummary, ArbiterRunError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ArbiterRunError::Io { path, source }
    };
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let prefix = pump_prefix(&config.arbiter.name);
    let ipc = IpcConfig::new(prefix.clone());
    let _ = flowbound_ipc::clean_stale(&ipc);
    let done = Arc::new(AtomicBool::new(false));
    let beside = beside.map(|start| start(done.clone()));
    let result = run_on(config, opts, stop, &ipc);
    let beside = beside.map(|handle| {
        // Long enough for the last grants to leave.
        std::thread::sleep(std::time::Duration::from_millis(50));
        done.store(true, Ordering::Relaxed);
        match handle.join() {
            Ok(Ok(report)) => report,
            Ok(Err(e)) => serde_json::Value::String(e),
            Err(_) => serde_json::Value::String("panicked".into()),
        }
    });
    let _ = flowbound_ipc::remove_shm(&prefix);
    let mut summary = result?;
    summary.beside = beside;
    finish(summary, opts)
}

/// Writes the summary.
fn finish(
    summary: ArbiterSummary,
    opts: &ArbiterOptions,
) -> Result<ArbiterSummary, ArbiterRunError> {
    let path = opts.out.join(ARBITER_JSON);
    let json = serde_json::to_vec_pretty(&summary).expect("a summary serializes");
    std::fs::write(&path, json).map_err(|source| ArbiterRunError::Io { path, source })?;
    Ok(summary)
}

/// The loop's state: the decision, the profiles it serves, what it last
/// heard from each consumer, the message it publishes, its account.
struct Decider {
    arbiter: Arbiter,
    profiles: Vec<Option<flowbound_arbiter::profile::Profile>>,
    keys: Vec<u64>,
    latest: [Latest; MAX_CONSUMERS],
    msg: PumpGrants,
    was_live: u32,
    /// Each consumer's newest report of the period, if one came.
    inbox: [Option<PumpReport>; MAX_CONSUMERS],
    summary: ArbiterSummary,
}

impl Decider {
    fn new(config: &ArbiterConfig, rt_warnings: Vec<String>) -> Result<Self, ArbiterRunError> {
        let priorities: Vec<u8> = config.consumers.iter().map(|c| c.priority).collect();
        let arbiter = Arbiter::new(
            config.supply_m3s(),
            config.policy(),
            config.timeout_ns(),
            &priorities,
        )?;
        let keys: Vec<u64> = config.consumers.iter().map(|c| c.key).collect();
        let instance = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(1, |d| d.as_nanos() as u64);
        let mut msg = PumpGrants {
            consumers: keys.len() as u32,
            supply_m3s: arbiter.supply_m3s(),
            instance,
            period_ns: config.period_ns(),
            timeout_ns: config.timeout_ns(),
            ..Default::default()
        };
        msg.consumer_key[..keys.len()].copy_from_slice(&keys);
        Ok(Decider {
            arbiter,
            profiles: config.consumers.iter().map(|c| c.profile.clone()).collect(),
            keys,
            latest: [Latest::default(); MAX_CONSUMERS],
            msg,
            was_live: 0,
            inbox: [None; MAX_CONSUMERS],
            summary: ArbiterSummary {
                name: config.arbiter.name.clone(),
                supply_lpm: config.arbiter.supply_lpm,
                rt_warnings,
                consumers: config
                    .consumers
                    .iter()
                    .map(|c| ConsumerSummary {
                        name: c.name.clone(),
                        profile: c.profile.is_some(),
                        ..Default::default()
                    })
                    .collect(),
                ..Default::default()
            },
        })
    }

    /// Takes every report that came since the last period, keeping each
    /// consumer's newest (the transport's part of taking them).
    fn receive(&mut self, reports: &mut Receiver<PumpReport>) -> Result<(), ArbiterRunError> {
        self.inbox = [None; MAX_CONSUMERS];
        reports.drain(
            |r, _| match self.keys.iter().position(|&k| k == r.consumer_key) {
                Some(i) => self.inbox[i] = Some(r),
                None => self.summary.unknown_reports += 1,
            },
        )?;
        Ok(())
    }

    /// Takes the inbox's reports, and the profiles' own at `t_s`.
    fn take_reports(&mut self, now: u64, t_s: f64) {
        for (i, r) in self.inbox.iter().enumerate() {
            let Some(r) = r else { continue };
            let report = Report {
                required_m3s: r.required_m3s,
                acked_seq: r.acked_seq,
                lapse_ns: r.lapse_ns,
            };
            let c = &mut self.summary.consumers[i];
            match self.arbiter.report(i, now, report) {
                Ok(()) => {
                    c.reports += 1;
                    self.latest[i] = Latest {
                        required_m3s: r.required_m3s,
                        commanded_m3s: r.commanded_m3s,
                        acked: r.acked_seq,
                    };
                }
                Err(_) => c.refused += 1,
            }
        }
        for (i, p) in self.profiles.iter().enumerate() {
            if let Some(p) = p {
                let r = p.report(t_s);
                // A profile's report is well-formed by construction.
                let _ = self.arbiter.report(i, now, r);
                self.latest[i].required_m3s = r.required_m3s;
                self.latest[i].acked = r.acked_seq;
            }
        }
    }

    /// The period's decision at `now`: the grants into the message, the
    /// profiles served, the row for the writer, the account kept.
    fn decide(&mut self, now: u64, t_s: f64) -> Row {
        let n = self.keys.len();
        let mut grants = [Grant::default(); MAX_CONSUMERS];
        grants[..n].copy_from_slice(self.arbiter.step(now));
        let mut row = Row {
            t_s,
            mono_ns: now,
            seq: grants[0].seq,
            committed_m3s: self.arbiter.committed_m3s(),
            required_m3s: [0.0; MAX_CONSUMERS],
            grant_m3s: [0.0; MAX_CONSUMERS],
            acked: [0; MAX_CONSUMERS],
            drawn_m3s: [0.0; MAX_CONSUMERS],
            live: 0,
            came: 0,
            went: 0,
        };
        let mut granted = 0.0;
        for i in 0..n {
            let g = grants[i];
            row.required_m3s[i] = self.latest[i].required_m3s;
            row.grant_m3s[i] = g.limit_m3s;
            row.acked[i] = self.latest[i].acked;
            row.drawn_m3s[i] = match &mut self.profiles[i] {
                Some(p) => p.apply(t_s, g),
                None => self.latest[i].commanded_m3s,
            };
            granted += g.limit_m3s;
            self.msg.limit_m3s[i] = g.limit_m3s;
            let c = &mut self.summary.consumers[i];
            if self.arbiter.is_live(i) {
                row.live |= 1 << i;
                c.live_periods += 1;
            }
            c.max_grant_lpm = c.max_grant_lpm.max(m3s_to_lpm(g.limit_m3s));
        }
        row.came = row.live & !self.was_live;
        row.went = self.was_live & !row.live;
        for i in 0..n {
            if row.went & (1 << i) != 0 {
                self.summary.consumers[i].timeouts += 1;
            }
        }
        self.was_live = row.live;
        let s = &mut self.summary;
        s.max_committed_lpm = s.max_committed_lpm.max(m3s_to_lpm(row.committed_m3s));
        s.max_granted_lpm = s.max_granted_lpm.max(m3s_to_lpm(granted));
        self.msg.seq = row.seq;
        self.msg.live = row.live;
        self.msg.header = Header {
            seq: row.seq,
            tick: s.periods,
            published_ns: monotonic_ns(),
            ..Default::default()
        };
        s.periods += 1;
        row
    }

    /// The last message: every share 0.
    fn last_message(&mut self) -> PumpGrants {
        let mut m = self.msg;
        m.limit_m3s = [0.0; MAX_CONSUMERS];
        m.seq += 1;
        m.live = 0;
        m.header.seq = m.seq;
        m.header.published_ns = monotonic_ns();
        m
    }
}

fn run_on(
    config: &ArbiterConfig,
    opts: &ArbiterOptions,
    stop: &StopToken,
    ipc: &IpcConfig,
) -> Result<ArbiterSummary, ArbiterRunError> {
    let node = IpcNode::new(ipc, "arbiter")?;
    let mut reports: Receiver<PumpReport> = Receiver::polling(&node, REPORT_BUFFER)?;
    let mut grants_tx: Sender<PumpGrants> = node.sender()?;
    let (rows_tx, rows_rx) = bounded::<Row>(ROW_QUEUE);
    let names: Vec<String> = config.consumers.iter().map(|c| c.name.clone()).collect();
    let writer = spawn_writer(&opts.out.join(ARBITER_CSV), names, rows_rx)?;
    let (rt_warnings, _rt) = flowbound_runtime::rt::apply(
        &RtRequest {
            fifo_priority: opts.fifo_priority,
            lock_memory: opts.fifo_priority.is_some(),
            ..Default::default()
        }
        .for_clock(),
    );
    for w in &rt_warnings {
        eprintln!("flowbound arbiter: warning: {w}");
    }
    let mut d = Decider::new(config, rt_warnings)?;
    let period_ns = config.period_ns();
    let start_ns = monotonic_ns();
    let end_ns = opts
        .duration_s
        .map(|s| start_ns + (s * 1e9) as u64)
        .unwrap_or(u64::MAX);
    let mut allocations_from: Option<u64> = None;
    let mut transport_allocations = 0;
    let mut next_ns = start_ns;
    while !stop.is_requested() && next_ns < end_ns {
        flowbound_runtime::rt::sleep_until(next_ns, stop);
        // iceoryx2 allocates as ports connect and go (consumers come and
        // go at any time) and per loaned sample: the transport's, counted
        // apart from the loop's own.
        let before = thread_allocations();
        d.receive(&mut reports)?;
        transport_allocations += thread_allocations() - before;
        // The decision's time is after the reports it is made from: a
        // profile served on an acknowledgement draws from then on, never
        // before the acknowledged lowering was in force.
        let now = monotonic_ns();
        if now > next_ns + period_ns {
            d.summary.late_periods += 1;
        }
        let t_s = (now - start_ns) as f64 * 1e-9;
        d.take_reports(now, t_s);
        let row = d.decide(now, t_s);
        let before = thread_allocations();
        grants_tx.send(&d.msg)?;
        transport_allocations += thread_allocations() - before;
        if let Err(TrySendError::Full(_)) = rows_tx.try_send(row) {
            d.summary.rows_dropped += 1;
        }
        // Counted from the end of the first period: start-up is allowed.
        let from = *allocations_from.get_or_insert_with(|| {
            transport_allocations = 0;
            thread_allocations()
        });
        d.summary.steady_state_allocations = thread_allocations() - from - transport_allocations;
        next_ns += period_ns;
    }
    grants_tx.send(&d.last_message())?;
    drop(rows_tx);
    let _ = writer.join();
    Ok(d.summary)
}

/// The writer thread: `arbiter.csv` row by row, and each consumer's coming
/// and going on stderr.
fn spawn_writer(
    path: &Path,
    names: Vec<String>,
    rows: ChannelRx<Row>,
) -> Result<std::thread::JoinHandle<()>, ArbiterRunError> {
    let file = std::fs::File::create(path).map_err(|source| ArbiterRunError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut w = std::io::BufWriter::new(file);
    let mut header = String::from("t_s,mono_ns,seq,committed_lpm");
    for n in &names {
        for col in ["required_lpm", "grant_lpm", "acked", "live", "drawn_lpm"] {
            header.push_str(&format!(",{n}_{col}"));
        }
    }
    writeln!(w, "{header}").map_err(|source| ArbiterRunError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(std::thread::spawn(move || {
        for r in rows {
            let _ = write_row(&mut w, &r, &names);
        }
        let _ = w.flush();
    }))
}

/// One row; flows as the shortest text that reads back to the same
/// number, so a reader's sums are the arbiter's.
fn write_row(w: &mut impl Write, r: &Row, names: &[String]) -> std::io::Result<()> {
    for (i, name) in names.iter().enumerate() {
        if r.came & (1 << i) != 0 {
            eprintln!("flowbound arbiter: {name} reports: it gets a share");
        }
        if r.went & (1 << i) != 0 {
            eprintln!(
                "flowbound arbiter: {name} silent past the timeout at {:.3} s: its share is 0 and goes to the others",
                r.t_s
            );
        }
    }
    write!(
        w,
        "{:.6},{},{},{}",
        r.t_s,
        r.mono_ns,
        r.seq,
        m3s_to_lpm(r.committed_m3s)
    )?;
    for i in 0..names.len() {
        write!(
            w,
            ",{},{},{},{},{}",
            m3s_to_lpm(r.required_m3s[i]),
            m3s_to_lpm(r.grant_m3s[i]),
            r.acked[i],
            (r.live >> i) & 1,
            m3s_to_lpm(r.drawn_m3s[i])
        )?;
    }
    writeln!(w)
}
