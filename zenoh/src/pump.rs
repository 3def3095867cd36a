//! One pump across computers: the pump arbiter's messages over Zenoh.
//!
//! On one computer the arbiter and every stack's `pump-share` link meet on
//! the pump's iceoryx2 prefix. A stack on another computer joins through
//! two bridge ends, each moving the pump's two messages between a local
//! iceoryx2 prefix and Zenoh (`flowbound/pump/<pump>/report` and
//! `…/grants`):
//!
//! - the **arbiter's end** (`[arbiter] listen`, inside `flowbound
//!   arbiter`): remote consumers' [`PumpReport`]s in, the arbiter's
//!   [`PumpGrants`] out;
//! - a **consumer's end** (`[pump_share] connect`, `flowbound stage
//!   pump-bridge`, which the launcher starts beside the link): the stack's
//!   reports out, the grants in, on the run's own prefix.
//!
//! The sequence-numbered grants and the acknowledgements the flow stage
//! reports keep the sum in force within the supply whatever the network's
//! delay (docs/supply.md); a lost link lapses the stack's share to 0 after
//! its `pump_share.timeout_ms`. What arrives from the network is checked
//! before it is published: exactly a message's size, finite, flows ≥ 0, at
//! most [`MAX_PUMP_CONSUMERS`] consumers, grants newer than the last;
//! everything else is counted and dropped. The messages travel as their
//! `#[repr(C)]` bytes: both computers must share the byte order (every
//! x86-64 and aarch64 Linux does).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crossbeam::channel::{Receiver as ChannelRx, bounded};
use flowbound_ipc::{IpcConfig, IpcNode, Receiver, Sender};
use flowbound_messages::{MAX_PUMP_CONSUMERS, PumpGrants, PumpReport, Raw, Topic};
use flowbound_runtime::ports::Port;
use serde::Serialize;
use zenoh::Wait;

use crate::ZenohError;
use crate::session::Network;

/// Which end of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// Beside the arbiter: reports in, grants out.
    Arbiter,
    /// Beside a stack: grants in, reports out.
    Consumer,
}

/// What an end did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PumpBridgeCounts {
    /// Messages sent to the network.
    pub sent: u64,
    /// Messages from the network published locally.
    pub received: u64,
    /// Messages from the network dropped: not a message of that size, not
    /// finite, negative, too many consumers.
    pub malformed: u64,
    /// Grants from the network no newer than the last (reordered or
    /// repeated).
    pub stale: u64,
}

/// The key of `what` (`report`, `grants`) of pump `pump`.
pub fn key(pump: &str, what: &str) -> String {
    format!("flowbound/pump/{pump}/{what}")
}

/// A report from the network, if it is one.
pub fn check_report(bytes: &[u8]) -> Option<PumpReport> {
    let r = PumpReport::from_bytes(bytes)?;
    (r.is_finite() && r.required_m3s >= 0.0 && r.commanded_m3s >= 0.0 && r.consumer_key != 0)
        .then_some(r)
}

/// Grants from the network, if they are.
pub fn check_grants(bytes: &[u8]) -> Option<PumpGrants> {
    let g = PumpGrants::from_bytes(bytes)?;
    let n = g.consumers as usize;
    (g.is_finite()
        && g.seq > 0
        && (1..=MAX_PUMP_CONSUMERS).contains(&n)
        && g.supply_m3s > 0.0
        && g.limit_m3s.iter().all(|l| *l >= 0.0 && *l <= g.supply_m3s))
    .then_some(g)
}

/// Counters shared with the subscriber's callback.
#[derive(Default)]
struct Shared {
    malformed: AtomicU64,
}

/// Runs one end on iceoryx2 prefix `prefix` until `stop()` says so.
pub fn run(
    end: End,
    pump: &str,
    prefix: &str,
    network: &Network,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<PumpBridgeCounts, ZenohError> {
    let session = network.open()?;
    let node = IpcNode::new(&IpcConfig::new(prefix.to_string()), "pump-bridge")?;
    let shared = Arc::new(Shared::default());
    let result = match end {
        End::Consumer => {
            let local_rx = Receiver::<PumpReport>::polling(&node, 64)?;
            let local_tx = node.sender::<PumpGrants>()?;
            pump_loop(
                &session,
                (&key(pump, "report"), &key(pump, "grants")),
                local_rx,
                local_tx,
                check_grants,
                &shared,
                stop,
            )
        }
        End::Arbiter => {
            let local_rx = Receiver::<PumpGrants>::polling(&node, 4)?;
            let local_tx = node.sender::<PumpReport>()?;
            pump_loop(
                &session,
                (&key(pump, "grants"), &key(pump, "report")),
                local_rx,
                local_tx,
                check_report,
                &shared,
                stop,
            )
        }
    };
    let _ = session.close().wait();
    result
}

/// What the loop needs of an incoming message beyond its check: grants
/// are taken newest only.
trait Incoming: Copy + Send + 'static {
    /// The sender's run and a sequence number that must increase within
    /// it, if the type has them.
    fn seq(&self) -> Option<(u64, u64)>;
}

impl Incoming for PumpGrants {
    fn seq(&self) -> Option<(u64, u64)> {
        Some((self.instance, self.seq))
    }
}

impl Incoming for PumpReport {
    fn seq(&self) -> Option<(u64, u64)> {
        None
    }
}

/// Moves `Out` from local to the network key `keys.0` and checked `In`
/// from the network key `keys.1` to local, every 250 µs.
fn pump_loop<Out, In>(
    session: &zenoh::Session,
    keys: (&str, &str),
    mut local_rx: Receiver<Out>,
    mut local_tx: Sender<In>,
    check: fn(&[u8]) -> Option<In>,
    shared: &Arc<Shared>,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<PumpBridgeCounts, ZenohError>
where
    Out: Port + Raw,
    In: Port + Raw + Incoming,
{
    let publisher = session
        .declare_publisher(keys.0.to_string())
        .wait()
        .map_err(|e| ZenohError::zenoh(&format!("declaring {}", keys.0), e))?;
    let (tx, rx): (_, ChannelRx<In>) = bounded(256);
    let counts = shared.clone();
    let _subscriber = session
        .declare_subscriber(keys.1.to_string())
        .callback(
            move |sample: zenoh::sample::Sample| match check(&sample.payload().to_bytes()) {
                Some(m) => {
                    let _ = tx.try_send(m);
                }
                None => {
                    counts.malformed.fetch_add(1, Ordering::Relaxed);
                }
            },
        )
        .wait()
        .map_err(|e| ZenohError::zenoh(&format!("subscribing to {}", keys.1), e))?;
    let mut c = PumpBridgeCounts::default();
    // A restarted arbiter (a new instance) counts from 1 again.
    let mut newest = (0u64, 0u64);
    while !stop() {
        while let Ok(m) = rx.try_recv() {
            if let Some((instance, seq)) = m.seq() {
                if instance == newest.0 && seq <= newest.1 {
                    c.stale += 1;
                    continue;
                }
                newest = (instance, seq);
            }
            local_tx.send(&m)?;
            c.received += 1;
        }
        while let Some(m) = local_rx.next()? {
            publisher
                .put(m.as_bytes().to_vec())
                .wait()
                .map_err(|e| ZenohError::zenoh(&format!("sending {}", keys.0), e))?;
            c.sent += 1;
        }
        std::thread::sleep(Duration::from_micros(250));
    }
    c.malformed = shared.malformed.load(Ordering::Relaxed);
    Ok(c)
}

pub use flowbound_rundir::PUMP_BRIDGE_NAME as PUMP_BRIDGE_STAGE;

/// The file a consumer's end writes its counts to in the run folder.
pub fn counts_path(out: &Path) -> std::path::PathBuf {
    out.join(format!("{PUMP_BRIDGE_STAGE}.json"))
}

/// `main` of `flowbound stage pump-bridge`: a stack's end of the link to
/// an arbiter on another computer (`[pump_share] connect`), on the run's
/// prefix, until the launcher stops it. Exit 2 for a bad configuration.
pub fn consumer_main_from(argv: Vec<std::ffi::OsString>) -> std::process::ExitCode {
    use clap::Parser;
    use flowbound_model::config::Config;
    use flowbound_model::document::Document;
    use flowbound_runtime::runner::StageArgs;
    let name = format!("flowbound-{PUMP_BRIDGE_STAGE}");
    let args = StageArgs::parse_from(argv);
    let stop = flowbound_runtime::runner::process_start(&args);
    let loaded = match &args.config {
        Some(p) => Document::read(p).and_then(|d| Config::from_document(&d)),
        None => Ok(Config::embedded_default()),
    };
    let share = match loaded.map(|c| c.pump_share) {
        Ok(Some(s)) if !s.connect.is_empty() => s,
        Ok(_) => {
            eprintln!("{name}: needs [pump_share] with connect endpoints");
            return std::process::ExitCode::from(2);
        }
        Err(e) => {
            eprintln!("{name}: {e}");
            return std::process::ExitCode::from(2);
        }
    };
    if let Some(problem) = share
        .connect
        .iter()
        .find_map(|ep| crate::config::check_endpoint(ep).err())
    {
        eprintln!("{name}: pump_share.connect: {problem}");
        return std::process::ExitCode::from(2);
    }
    let ready = flowbound_rundir::ready_path(&args.out, PUMP_BRIDGE_STAGE);
    let network = Network::connecting(share.connect.clone());
    let is_stopped = || stop.is_requested();
    let marked = std::fs::write(&ready, b"");
    let result = marked
        .map_err(|source| ZenohError::Io {
            path: ready.clone(),
            source,
        })
        .and_then(|()| {
            run(
                End::Consumer,
                &share.arbiter,
                &args.prefix,
                &network,
                &is_stopped,
            )
        });
    match result {
        Ok(counts) => {
            let json = serde_json::to_vec_pretty(&counts).expect("counts serialize");
            let _ = std::fs::write(counts_path(&args.out), json);
            std::process::ExitCode::SUCCESS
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
    fn only_well_formed_messages_pass() {
        let mut g = PumpGrants {
            seq: 3,
            consumers: 2,
            supply_m3s: 0.002,
            ..Default::default()
        };
        g.limit_m3s[0] = 0.001;
        assert_eq!(check_grants(g.as_bytes()), Some(g));
        assert_eq!(check_grants(&g.as_bytes()[1..]), None);
        let bad = |f: fn(&mut PumpGrants)| {
            let mut b = g;
            f(&mut b);
            check_grants(b.as_bytes())
        };
        assert_eq!(bad(|b| b.limit_m3s[1] = f64::NAN), None);
        assert_eq!(bad(|b| b.limit_m3s[1] = -1.0), None);
        assert_eq!(bad(|b| b.limit_m3s[1] = 1.0), None);
        assert_eq!(bad(|b| b.consumers = 9), None);
        assert_eq!(bad(|b| b.consumers = 0), None);
        assert_eq!(bad(|b| b.seq = 0), None);
        let r = PumpReport {
            consumer_key: 5,
            required_m3s: 0.001,
            ..Default::default()
        };
        assert_eq!(check_report(r.as_bytes()), Some(r));
        assert_eq!(
            check_report(
                PumpReport {
                    required_m3s: -1.0,
                    ..r
                }
                .as_bytes()
            ),
            None
        );
        assert_eq!(check_report(b"hello"), None);
        assert_eq!(key("rig", "grants"), "flowbound/pump/rig/grants");
    }
}
