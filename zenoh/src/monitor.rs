//! `flowbound monitor`: a terminal view of a run over Zenoh — path
//! progress, total flow against the limit, `s_dot`, missed deadlines and
//! latency percentiles — redrawn a few times a second. It needs nothing of
//! the run's machine but the network: it joins as a peer that listens
//! nowhere, subscribes, and ends when the run's last status says `ended`
//! (exit 0) or when the bridge disappears without one (exit 1).

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flowbound_messages::{FlowDiagnostics, PathProgress};
use flowbound_model::units::m3s_to_lpm;
use flowbound_record::json;
use zenoh::Wait;
use zenoh::sample::{Sample, SampleKind};

use crate::ZenohError;
use crate::keys;
use crate::session::Network;
use crate::status::{RunState, Status};

/// What to watch and how.
#[derive(Debug, Clone)]
pub struct MonitorOptions {
    /// Endpoints to connect to (the bridge's listening endpoint, a router).
    pub connect: Vec<String>,
    /// The run; `None`: the first run heard of.
    pub run: Option<String>,
    /// Redraws per second.
    pub refresh_hz: f64,
    /// How long to wait for a run to appear, s.
    pub wait_s: f64,
    /// A run silent this long (no status, no topic) is lost, s.
    pub silence_s: f64,
}

impl Default for MonitorOptions {
    fn default() -> Self {
        MonitorOptions {
            connect: vec![crate::config::ZENOH_DEFAULT_LISTEN.to_string()],
            run: None,
            refresh_hz: 5.0,
            wait_s: 30.0,
            silence_s: 5.0,
        }
    }
}

/// How a monitor session ended.
#[derive(Debug, Clone, PartialEq)]
pub enum MonitorEnd {
    /// The run ended; its last status.
    Ended(Box<Status>),
    /// The run went silent or its bridge went away without a last status.
    Lost(String),
    /// No run appeared within the wait.
    NotFound,
    /// Stopped by the user (Ctrl-C).
    Interrupted,
}

#[derive(Default)]
struct View {
    run: Option<String>,
    status: Option<Status>,
    progress: Option<PathProgress>,
    diag: Option<FlowDiagnostics>,
    heard: Option<Instant>,
    messages: u64,
    undecodable: u64,
    bridge_gone: bool,
}

impl View {
    /// Whether a sample on `key` belongs to the run watched (locking onto
    /// the first run heard of when none was named).
    fn accept(&mut self, key: &str) -> bool {
        let Some(run) = keys::run_of(key) else {
            return false;
        };
        match &self.run {
            Some(r) if r != run => false,
            Some(_) => true,
            None => {
                self.run = Some(run.to_string());
                true
            }
        }
    }
}

impl View {
    /// Takes in one sample of the run's keys (if it is of the run watched).
    fn take_sample(&mut self, key: &str, bytes: &[u8]) {
        if !self.accept(key) {
            return;
        }
        let ok = match topic_of(key) {
            keys::STATUS => serde_json::from_slice::<Status>(bytes)
                .map(|st| self.status = Some(st))
                .is_ok(),
            "path_progress" => json::decode::<PathProgress>(bytes)
                .map(|p| self.progress = Some(p))
                .is_ok(),
            "flow_diagnostics" => json::decode::<FlowDiagnostics>(bytes)
                .map(|d| self.diag = Some(d))
                .is_ok(),
            _ => true,
        };
        self.messages += 1;
        self.heard = Some(Instant::now());
        if !ok {
            self.undecodable += 1;
        }
    }

    /// How the watch of `run` ends now, if it does: the last status came,
    /// the bridge went away, or the run has been silent for `silence_s`.
    fn end(&self, run: &str, silence_s: f64) -> Option<MonitorEnd> {
        if let Some(s) = self.status.as_ref().filter(|s| s.state == RunState::Ended) {
            return Some(MonitorEnd::Ended(Box::new(s.clone())));
        }
        if self.bridge_gone {
            return Some(MonitorEnd::Lost(format!(
                "the bridge of run `{run}` went away without a last status"
            )));
        }
        if self
            .heard
            .is_some_and(|h| h.elapsed().as_secs_f64() > silence_s)
        {
            return Some(MonitorEnd::Lost(format!(
                "run `{run}` has been silent for {silence_s} s"
            )));
        }
        None
    }
}

fn topic_of(key: &str) -> &str {
    key.rsplit('/').next().unwrap_or("")
}

/// Watches a run until it ends; draws on `out` (redrawing in place when
/// `tty`, else one block per refresh).
pub fn monitor(
    opts: &MonitorOptions,
    out: &mut dyn Write,
    tty: bool,
    stop: &dyn Fn() -> bool,
) -> Result<MonitorEnd, ZenohError> {
    if let Some(r) = &opts.run {
        crate::config::check_run_name(r, false)
            .map_err(|p| ZenohError::Usage(format!("run name: {p}")))?;
    }
    let session = Network::connecting(opts.connect.clone()).open()?;
    let run_chunk = opts.run.clone().unwrap_or_else(|| "*".into());
    let view = Arc::new(Mutex::new(View {
        run: opts.run.clone(),
        ..Default::default()
    }));
    let v = view.clone();
    let _topics = session
        .declare_subscriber(format!("{}/{run_chunk}/*", keys::ROOT))
        .callback(move |s: Sample| {
            let key = s.key_expr().as_str().to_string();
            v.lock()
                .expect("view")
                .take_sample(&key, &s.payload().to_bytes());
        })
        .wait()
        .map_err(|e| ZenohError::zenoh("subscribing", e))?;
    let v = view.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(format!("{}/{run_chunk}/{}", keys::ROOT, keys::ALIVE))
        .history(true)
        .callback(move |s: Sample| {
            let key = s.key_expr().as_str().to_string();
            let mut v = v.lock().expect("view");
            if v.accept(&key) && s.kind() == SampleKind::Delete {
                v.bridge_gone = true;
            }
        })
        .wait()
        .map_err(|e| ZenohError::zenoh("watching the bridge's liveliness", e))?;

    let started = Instant::now();
    let period = Duration::from_secs_f64(1.0 / opts.refresh_hz.clamp(0.2, 50.0));
    let mut drawn_lines = 0usize;
    let end = loop {
        std::thread::sleep(period);
        if stop() {
            break MonitorEnd::Interrupted;
        }
        let v = view.lock().expect("view");
        let Some(run) = v.run.clone() else {
            if started.elapsed().as_secs_f64() > opts.wait_s {
                break MonitorEnd::NotFound;
            }
            continue;
        };
        if v.heard.is_none() && !v.bridge_gone {
            if started.elapsed().as_secs_f64() > opts.wait_s {
                break MonitorEnd::NotFound;
            }
            continue;
        }
        let text = render(&run, &v);
        if tty && drawn_lines > 0 {
            let _ = write!(out, "\x1b[{drawn_lines}A\x1b[J");
        }
        let _ = out.write_all(text.as_bytes());
        let _ = out.flush();
        drawn_lines = text.lines().count();
        if let Some(end) = v.end(&run, opts.silence_s) {
            break end;
        }
    };
    let _ = session.close().wait();
    Ok(end)
}

fn opt(x: Option<f64>, digits: usize) -> String {
    match x {
        Some(v) => format!("{v:.digits$}"),
        None => "–".into(),
    }
}

/// The view as text: a few lines, the same every redraw.
fn render(run: &str, v: &View) -> String {
    let st = v.status.as_ref();
    let (s, s_dot, complete) = match (&v.progress, st) {
        (Some(p), _) => (Some(p.s), Some(p.s_dot), p.complete != 0),
        (None, Some(st)) => (st.s, st.s_dot, st.complete),
        (None, None) => (None, None, false),
    };
    let s_end = st.map(|s| s.s_end);
    let pct = match (s, s_end) {
        (Some(s), Some(e)) if e > 0.0 => Some(100.0 * s / e),
        _ => None,
    };
    let (flow, limit) = match (&v.diag, st) {
        (Some(d), _) => (
            Some(m3s_to_lpm(d.flow_cmd_total_m3s)),
            Some(m3s_to_lpm(d.pump_limit_m3s)),
        ),
        (None, Some(st)) => (st.flow_cmd_total_lpm, st.pump_limit_lpm),
        (None, None) => (None, None),
    };
    let bar = match (flow, limit) {
        (Some(f), Some(l)) if l > 0.0 => {
            let n = ((f / l).clamp(0.0, 1.0) * 30.0).round() as usize;
            format!("[{}{}]", "#".repeat(n), ".".repeat(30 - n))
        }
        _ => format!("[{}]", " ".repeat(30)),
    };
    let state = match st.map(|s| s.state) {
        Some(RunState::Ended) => "ended",
        Some(RunState::Running) => "running",
        None => "waiting for status",
    };
    let mut t = format!(
        "flowbound run `{run}` ({state}{})\n",
        if complete { ", path complete" } else { "" }
    );
    t += &format!(
        "  path      s = {} of {}  ({}%)   s_dot = {}\n",
        opt(s, 3),
        opt(s_end, 1),
        opt(pct, 1),
        opt(s_dot, 3)
    );
    t += &format!(
        "  flow      {} {} / {} l/min{}\n",
        bar,
        opt(flow, 1),
        opt(limit, 1),
        match st.and_then(|s| s.remote_limit_lpm) {
            Some(r) => format!("  (remote limit {r:.1})"),
            None => String::new(),
        }
    );
    match st {
        Some(st) => {
            t += &format!(
                "  cycles    {} frames, {} missed deadlines, valve {}\n",
                st.frames,
                st.missed_deadlines,
                match st.valve_valid {
                    Some(true) => "active",
                    Some(false) => "SAFE STATE",
                    None => "–",
                }
            );
            for row in st.latency_1s.iter().filter(|r| r.count > 0) {
                t += &format!(
                    "  latency   {:<17} p50 {:>7.1} µs  p99 {:>7.1} µs  max {:>8.1} µs (last s)\n",
                    row.topic, row.p50_us, row.p99_us, row.max_us
                );
            }
            let r = &st.remote_input;
            t += &format!(
                "  remote    {} limits, {} stops accepted; {} dropped; bridge {:.1}% of a core\n",
                r.limits_accepted,
                r.stops_accepted,
                r.rejected(),
                st.bridge_cpu_percent
            );
        }
        None => t += "  (status comes once a second)\n",
    }
    if v.undecodable > 0 {
        t += &format!("  {} messages could not be decoded\n", v.undecodable);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locks_onto_the_first_run() {
        let mut v = View::default();
        assert!(v.accept("flowbound/a/status"));
        assert!(!v.accept("flowbound/b/status"));
        assert!(v.accept("flowbound/a/path_progress"));
        assert!(!v.accept("elsewhere"));
        let text = render("a", &v);
        assert!(text.contains("waiting for status"), "{text}");
    }
}
