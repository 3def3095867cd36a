//! `flowbound remote`: the operator's side of the guarded inputs — send a
//! supply limit or a stop request to a run over Zenoh, or be a remote
//! operator station streaming stick samples (`[operator] source =
//! "zenoh"`). Also what the tests use to talk to a bridge like any remote
//! station would.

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

    /// Sends one stick sample: sequence number `seq` (above every one the
    /// run accepted before, or it is dropped), the station's clock `t_s`,
    /// the deflections (x, y, z, tool; −1…1), the enable. Express and never
    /// blocking: a stream wants its newest sample through, and a sample a
    /// congested network drops is replaced by the next one (the run's
    /// timeout covers a longer gap).
    pub fn send_stick(
        &self,
        seq: u64,
        t_s: f64,
        axes: &[f64; 4],
        enable: bool,
    ) -> Result<(), ZenohError> {
        self.session
            .put(
                keys::key(&self.run, keys::OPERATOR_STICK),
                keys::stick_payload(seq, t_s, axes, enable).into_bytes(),
            )
            .congestion_control(CongestionControl::Drop)
            .express(true)
            .wait()
            .map_err(|e| ZenohError::zenoh(&format!("sending to {}", keys::OPERATOR_STICK), e))
    }

    /// Streams `file` as a stick would: the row held at each moment since
    /// the start, `rate_hz` samples a second, from the first row to the
    /// last (then the stream ends, and the run's operator timeout stops
    /// the motion, as for a file on the machine), or until `stop()` says
    /// so. The sequence starts at the wall clock's µs since the Unix epoch,
    /// so a restarted station continues above the one before. Returns how
    /// many samples were sent.
    pub fn stream_stick_file(
        &self,
        file: &flowbound_operator::file::StickFile,
        rate_hz: f64,
        stop: &dyn Fn() -> bool,
    ) -> Result<u64, ZenohError> {
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let first_seq = first_sequence_number();
        let start = Instant::now();
        let mut next = start;
        let mut sent = 0u64;
        loop {
            let t_s = start.elapsed().as_secs_f64();
            if t_s > file.end_s() || stop() {
                return Ok(sent);
            }
            let s = file.held_at(t_s);
            self.send_stick(first_seq + sent, t_s, &s.axes, s.enable)?;
            sent += 1;
            // Paced: a late wake-up sends at once and goes on from there,
            // never a burst of stale samples to catch up.
            next += period;
            let now = Instant::now();
            next = next.max(now);
            std::thread::sleep(next - now);
        }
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

/// A station's first sequence number: µs since the Unix epoch, so each
/// station started later begins above every number an earlier one sent
/// (one per sample, far fewer than a million a second).
fn first_sequence_number() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_micros() as u64)
}
