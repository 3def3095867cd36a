//! `flowbound remote`: the operator's side of the guarded inputs — send a
//! supply limit or a stop request to a run over Zenoh. Also what the tests
//! use to talk to a bridge like any remote station would.

use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::ZenohError;
use crate::keys;
use crate::session::Network;

/// A connection to one run's bridge.
pub struct Remote {
    session: zenoh::Session,
    run: String,
}

impl Remote {
    /// Joins the network at `connect` (listening nowhere) for run `run`.
    pub fn connect(connect: Vec<String>, run: &str) -> Result<Self, ZenohError> {
        crate::config::check_run_name(run, false)
            .map_err(|p| ZenohError::Usage(format!("run name: {p}")))?;
        let session = Network::connecting(connect).open()?;
        Ok(Remote {
            session,
            run: run.to_string(),
        })
    }

    /// Waits until the run's bridge is reachable (its liveliness token is
    /// seen): its inputs are subscribed by then. `false` after `timeout`.
    pub fn wait_for_bridge(&self, timeout: Duration) -> bool {
        let key = keys::key(&self.run, keys::ALIVE);
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(replies) = self
                .session
                .liveliness()
                .get(key.clone())
                .timeout(Duration::from_millis(500))
                .wait()
            {
                if replies.recv().is_ok() {
                    return true;
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }

    /// Sends a raw payload to `topic` of the run, reliably and blocking when
    /// the network is congested (a remote station sends rarely; a test flood
    /// must not lose messages on the way).
    pub fn send_raw(&self, topic: &str, payload: &[u8]) -> Result<(), ZenohError> {
        self.session
            .put(keys::key(&self.run, topic), payload.to_vec())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| ZenohError::zenoh(&format!("sending to {topic}"), e))
    }

    /// Asks the run to lower its supply limit to `limit_lpm`.
    pub fn send_limit(&self, limit_lpm: f64, source: Option<&str>) -> Result<(), ZenohError> {
        self.send_raw(
            keys::SUPPLY_LIMIT,
            keys::supply_limit_payload(limit_lpm, source).as_bytes(),
        )
    }

    /// Asks the run to stop.
    pub fn send_stop(&self, reason: Option<&str>) -> Result<(), ZenohError> {
        self.send_raw(keys::STOP, keys::stop_payload(reason).as_bytes())
    }

    /// The session, for subscribing alongside.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Closes the session, once everything sent is out.
    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}
