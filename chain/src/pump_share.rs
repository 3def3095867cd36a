//! `flowbound stage pump-share`: a stack's link to the pump arbiter it
//! shares a pump under (`[pump_share]`), started and supervised by the
//! launcher with the five stages.
//!
//! It joins two iceoryx2 prefixes: the run's, where it takes each cycle's
//! [`FlowDiagnostics`] and publishes the stack's live [`SupplyLimit`], and
//! the pump's ([`pump_prefix`]), where it sends the consumer's
//! [`PumpReport`] and takes the arbiter's [`PumpGrants`] — or, with the
//! arbiter on another computer (`[pump_share] connect`), the run's own
//! prefix again, where the run's pump bridge carries them over Zenoh. What the messages
//! mean is [`flowbound_arbiter::share`]; this is the moving of them.
//!
//! Its death stops the run like a stage's (the launcher supervises it as
//! one): a stack that no longer hears its grants must not run on with the
//! last one while the arbiter gives its share to someone else.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use flowbound_arbiter::config::{consumer_key, pump_prefix};
use flowbound_arbiter::share::{Share, ShareState};
use flowbound_ipc::{IpcConfig, IpcNode, Receiver, Sender};
use flowbound_messages::{FlowDiagnostics, PumpGrants, PumpReport, SupplyLimit};
use flowbound_model::config::PumpShareConfig;
use flowbound_runtime::ports::{SendStats, StampedSender};
use flowbound_runtime::runner::{StageArgs, StageEnv, StageError, ready_path};
use serde::Serialize;

/// The process's name (`flowbound stage pump-share`, its ready marker and
/// report).
pub const PUMP_SHARE_STAGE: &str = "pump-share";

pub use flowbound_rundir::PUMP_BRIDGE_NAME as PUMP_BRIDGE_STAGE;

/// How long it waits at start-up for the arbiter's first grants.
const ARBITER_WAIT: Duration = Duration::from_secs(5);

/// What the link did, written to the run folder as `pump-share.json`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ShareReport {
    /// The pump.
    pub arbiter: String,
    /// This consumer.
    pub consumer: String,
    /// Cycles (flow diagnostics) handled.
    pub cycles: u64,
    /// Live limits published.
    pub limits_published: u64,
    /// Cycles whose limit was 0 because the grants lapsed.
    pub lapsed_cycles: u64,
    /// Cycles whose limit was 0 because the arbiter does not list this
    /// consumer.
    pub not_listed_cycles: u64,
    /// The lowest and highest limit published, l/min.
    pub limit_min_lpm: f64,
    /// The highest limit published, l/min.
    pub limit_max_lpm: f64,
}

/// The file the report goes to in the run folder.
pub fn share_report_path(out: &std::path::Path) -> PathBuf {
    out.join(format!("{PUMP_SHARE_STAGE}.json"))
}

/// `main` of `flowbound stage pump-share`.
pub fn share_main_from(argv: Vec<std::ffi::OsString>) -> std::process::ExitCode {
    use clap::Parser;
    let args = StageArgs::parse_from(argv);
    let stop = flowbound_runtime::runner::process_start(&args);
    let result = StageEnv::from_args(PUMP_SHARE_STAGE, &args, stop).and_then(|env| run(&env));
    // Its own report is pump-share.json; the exit code is a stage's.
    flowbound_runtime::runner::exit_code(
        &format!("flowbound-{PUMP_SHARE_STAGE}"),
        result.map(|_| flowbound_runtime::runner::StageReport::default()),
    )
}

/// The link's ports.
struct Ports {
    diagnostics: Receiver<FlowDiagnostics>,
    limit: StampedSender<SupplyLimit>,
    report: Sender<PumpReport>,
    grants: Receiver<PumpGrants>,
    // The nodes outlive the ports.
    _run: IpcNode,
    _pump: IpcNode,
}

/// Runs the link until the stop request; the report is also written to
/// the run folder.
pub fn run(env: &StageEnv) -> Result<ShareReport, StageError> {
    let Some(cfg) = env.ctx.config.pump_share.clone() else {
        return Err(StageError::Setup(
            "pump-share needs a [pump_share] section in the configuration".into(),
        ));
    };
    let run_node = IpcNode::new(&IpcConfig::new(env.prefix.clone()), PUMP_SHARE_STAGE)?;
    // An arbiter on another computer is reached through the run's own
    // pump bridge (`flowbound stage pump-bridge`), on the run's prefix.
    let pump_ipc = if cfg.connect.is_empty() {
        IpcConfig::new(pump_prefix(&cfg.arbiter))
    } else {
        IpcConfig::new(env.prefix.clone())
    };
    let pump_node = IpcNode::new(&pump_ipc, &format!("share-{}", cfg.consumer))?;
    let mut ports = Ports {
        diagnostics: run_node.receiver::<FlowDiagnostics>()?,
        limit: StampedSender::new(&run_node)?,
        report: pump_node.sender::<PumpReport>()?,
        grants: Receiver::polling(&pump_node, 2)?,
        _run: run_node,
        _pump: pump_node,
    };
    let key = consumer_key(&cfg.consumer);
    let mut grants = match wait_for_arbiter(&mut ports.grants, &cfg.arbiter, env) {
        Ok(g) => g,
        Err(e) => {
            // No arbiter: nobody else owns the pump's prefix, and what this
            // link made there would be left behind.
            drop(ports);
            if cfg.connect.is_empty() {
                let _ = flowbound_ipc::remove_shm(&pump_prefix(&cfg.arbiter));
            }
            return Err(e);
        }
    };
    check_fit(&grants, &cfg, key)?;
    let lapse_ns = (cfg.timeout_ms * 1e6) as u64;
    let rate_hz = env.ctx.config.control.rate_hz;
    let mut share = Share::new(key, cfg.timeout_cycles(rate_hz), lapse_ns);
    let (warnings, _rt) = flowbound_runtime::rt::apply(&env.rt);
    if !env.rt_quiet {
        for w in &warnings {
            eprintln!("flowbound-{PUMP_SHARE_STAGE}: warning: {w}");
        }
    }
    let ready = ready_path(&env.out, PUMP_SHARE_STAGE);
    std::fs::write(&ready, b"").map_err(|source| StageError::Io {
        path: ready,
        source,
    })?;
    let mut report = ShareReport {
        arbiter: cfg.arbiter.clone(),
        consumer: cfg.consumer.clone(),
        limit_min_lpm: f64::INFINITY,
        limit_max_lpm: f64::NEG_INFINITY,
        ..Default::default()
    };
    let mut stats = SendStats::default();
    while !env.stop.is_requested() {
        let fd = match ports.diagnostics.wait(Duration::from_millis(50)) {
            Ok(Some(fd)) => fd,
            Ok(None) => continue,
            Err(e) if e.is_interrupted() => continue,
            Err(e) => return Err(e.into()),
        };
        if fd.header.is_warmup() {
            continue;
        }
        report.cycles += 1;
        ports.report.send(&share.report(&fd))?;
        if let Some(g) = ports.grants.latest()? {
            grants = g;
        }
        let published = share.cycle(&grants);
        match share.state() {
            ShareState::Lapsed => report.lapsed_cycles += 1,
            ShareState::NotListed => report.not_listed_cycles += 1,
            ShareState::Waiting | ShareState::Granted => {}
        }
        if let Some(mut limit) = published {
            ports
                .limit
                .send_derived(&mut limit, &fd.header, &mut stats)?;
            report.limits_published += 1;
            let lpm = flowbound_model::units::m3s_to_lpm(limit.limit_m3s);
            report.limit_min_lpm = report.limit_min_lpm.min(lpm);
            report.limit_max_lpm = report.limit_max_lpm.max(lpm);
        }
    }
    let path = share_report_path(&env.out);
    let json = serde_json::to_vec_pretty(&report).expect("a report serializes");
    std::fs::write(&path, json).map_err(|source| StageError::Io { path, source })?;
    Ok(report)
}

/// The arbiter lists this consumer, and the share's lapse fits its period
/// and timeout; otherwise an error naming the key.
fn check_fit(grants: &PumpGrants, cfg: &PumpShareConfig, key: u64) -> Result<(), StageError> {
    let listed = (grants.consumers as usize).min(grants.consumer_key.len());
    if !grants.consumer_key[..listed].contains(&key) {
        return Err(StageError::Setup(format!(
            "pump arbiter `{}` has no consumer `{}` (pump_share.consumer): add it to the arbiter's [[consumer]] list",
            cfg.arbiter, cfg.consumer
        )));
    }
    let lapse_ns = (cfg.timeout_ms * 1e6) as u64;
    if lapse_ns < 3 * grants.period_ns || lapse_ns > grants.timeout_ns {
        return Err(StageError::Setup(format!(
            "pump_share.timeout_ms = {} does not fit pump arbiter `{}`: it must be at least three of its periods ({} ms) and at most its timeout ({} ms), or the share lapses between grants or outlasts a restart",
            cfg.timeout_ms,
            cfg.arbiter,
            3.0 * grants.period_ns as f64 * 1e-6,
            grants.timeout_ns as f64 * 1e-6
        )));
    }
    Ok(())
}

/// The arbiter's first grants, or an error naming the pump after
/// [`ARBITER_WAIT`].
fn wait_for_arbiter(
    rx: &mut Receiver<PumpGrants>,
    arbiter: &str,
    env: &StageEnv,
) -> Result<PumpGrants, StageError> {
    let start = Instant::now();
    while start.elapsed() < ARBITER_WAIT && !env.stop.is_requested() {
        if let Some(g) = rx.latest()? {
            return Ok(g);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Err(StageError::Setup(format!(
        "no pump arbiter `{arbiter}` (pump_share.arbiter) answered within {} s: start `flowbound arbiter --config FILE` with [arbiter] name = \"{arbiter}\" first",
        ARBITER_WAIT.as_secs()
    )))
}
