//! The run's `status`, published once a second (and a last time, with
//! `state: "ended"`, when the bridge stops), and the trackers it is built
//! from. Everything comes from the message headers the bridge already
//! receives: missed deadlines from sensor-frame and valve-command
//! publication times, latencies from `published_ns − source_frame_ns`.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::guard::InputCounts;

/// The `status` payload's schema title (its Zenoh encoding schema).
pub const STATUS_TITLE: &str = "flowbound.Status";

/// Whether the run is still going.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    /// The bridge runs and the stack with it.
    Running,
    /// The last status: the bridge is stopping (the run ended, or the
    /// launcher went away).
    Ended,
}

/// Percentiles of one topic's latency since its sensor frame, µs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyRow {
    /// The topic (`valve_command` is the end-to-end latency).
    pub topic: String,
    /// Samples.
    pub count: u64,
    /// Median, µs.
    pub p50_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Largest, µs.
    pub max_us: f64,
}

/// `flowbound/<run>/status`. Telemetry values are `null` until seen (and
/// when not finite).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// The run name.
    pub run: String,
    /// `running` or `ended`.
    pub state: RunState,
    /// Why it ended (`ended` only).
    pub reason: Option<String>,
    /// Seconds since the bridge started.
    pub uptime_s: f64,
    /// Tick of the newest sensor frame.
    pub tick: u64,
    /// Sensor frames seen.
    pub frames: u64,
    /// Valve commands that were not published before the next sensor frame
    /// (a stall counts once), as the bridge sees them from the headers.
    pub missed_deadlines: u64,
    /// Path parameter.
    pub s: Option<f64>,
    /// Its end value.
    pub s_end: f64,
    /// Whether the path is complete.
    pub complete: bool,
    /// Path speed (scaling factor).
    pub s_dot: Option<f64>,
    /// Total commanded flow, l/min.
    pub flow_cmd_total_lpm: Option<f64>,
    /// Total required flow at `s_dot = 1`, l/min.
    pub flow_req_total_lpm: Option<f64>,
    /// The pump limit the flow stage enforced, l/min (configured schedule
    /// and live limits together).
    pub pump_limit_lpm: Option<f64>,
    /// The configured pump limit (its schedule's largest value), l/min.
    pub configured_limit_lpm: f64,
    /// The last remote limit forwarded, l/min.
    pub remote_limit_lpm: Option<f64>,
    /// Whether the newest valve command is valid (not the safe state).
    pub valve_valid: Option<bool>,
    /// Latency since the sensor frame over the last second.
    pub latency_1s: Vec<LatencyRow>,
    /// The same since the bridge started.
    pub latency_run: Vec<LatencyRow>,
    /// What the remote-input guard saw.
    pub remote_input: InputCounts,
    /// Messages the bridge published to Zenoh.
    pub published: u64,
    /// The bridge's CPU use since it started, % of one core.
    pub bridge_cpu_percent: f64,
}

/// `x` if finite.
pub fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// Ticks of valve commands remembered (one second at 1 kHz: the bridge's
/// receive buffers).
const RING: usize = 1024;

/// Counts missed deadlines from headers: tick `t` missed when no valve
/// command of tick `t` was published before the sensor frame of `t + 1`.
///
/// Call order matters and makes it exact: each poll first drains the valve
/// commands ([`DeadlineTracker::on_valve`]), then settles the frames held
/// from the previous poll ([`DeadlineTracker::settle`]), then drains new
/// frames ([`DeadlineTracker::on_frame`]). A valve command published before
/// a held frame was then certainly in the queue when the valves were drained.
#[derive(Debug)]
pub struct DeadlineTracker {
    valve: Vec<(u64, u64)>,
    held: Vec<(u64, u64)>,
    last_frame_tick: Option<u64>,
    /// Frames settled.
    pub frames: u64,
    /// Deadlines missed.
    pub missed: u64,
}

impl Default for DeadlineTracker {
    fn default() -> Self {
        DeadlineTracker {
            valve: vec![(u64::MAX, 0); RING],
            held: Vec::with_capacity(RING),
            last_frame_tick: None,
            frames: 0,
            missed: 0,
        }
    }
}

impl DeadlineTracker {
    /// A valve command of `tick` published at `published_ns`.
    pub fn on_valve(&mut self, tick: u64, published_ns: u64) {
        self.valve[tick as usize % RING] = (tick, published_ns);
    }

    /// A sensor frame, held until the next [`Self::settle`].
    pub fn on_frame(&mut self, tick: u64, published_ns: u64) {
        if self.held.len() == RING {
            // More than a second behind: the oldest cannot be checked any more.
            self.held.remove(0);
        }
        self.held.push((tick, published_ns));
    }

    /// Checks every held frame against the valve commands seen.
    pub fn settle(&mut self) {
        for &(tick, frame_ns) in &self.held {
            self.frames += 1;
            match self.last_frame_tick {
                // A skipped period (a stall): one miss, as the clock counts it.
                Some(last) if tick > last + 1 => self.missed += 1,
                Some(last) if tick == last + 1 => {
                    let (vt, vns) = self.valve[last as usize % RING];
                    if vt != last || vns > frame_ns {
                        self.missed += 1;
                    }
                }
                _ => {}
            }
            self.last_frame_tick = Some(tick);
        }
        self.held.clear();
    }

    /// Tick of the newest frame seen (held or settled).
    pub fn newest_tick(&self) -> Option<u64> {
        self.held.last().map(|f| f.0).or(self.last_frame_tick)
    }
}

/// Latency of one topic since its sensor frame: the whole run and a window
/// that restarts at every status.
#[derive(Debug)]
pub struct TopicLatency {
    /// The topic.
    pub topic: &'static str,
    run: Histogram<u64>,
    window: Histogram<u64>,
}

impl TopicLatency {
    /// Empty histograms, 1 ns to 10 s.
    pub fn new(topic: &'static str) -> Self {
        let h = || Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds");
        TopicLatency {
            topic,
            run: h(),
            window: h(),
        }
    }

    /// A message published `published_ns` from a frame at `source_frame_ns`.
    pub fn record(&mut self, published_ns: u64, source_frame_ns: u64) {
        let ns = published_ns.saturating_sub(source_frame_ns).max(1);
        self.run.saturating_record(ns);
        self.window.saturating_record(ns);
    }

    /// The rows for a status (window, run); restarts the window.
    pub fn take_rows(&mut self) -> (LatencyRow, LatencyRow) {
        let row = |h: &Histogram<u64>, topic: &str| LatencyRow {
            topic: topic.to_string(),
            count: h.len(),
            p50_us: h.value_at_quantile(0.5) as f64 / 1e3,
            p99_us: h.value_at_quantile(0.99) as f64 / 1e3,
            max_us: h.max() as f64 / 1e3,
        };
        let out = (row(&self.window, self.topic), row(&self.run, self.topic));
        self.window.reset();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_from_headers() {
        let mut d = DeadlineTracker::default();
        // Ticks 0..3 on time (valve 100 µs after its frame), tick 3's valve
        // late, tick 4's missing, then a stall from 6 to 8.
        let frame = |t: u64| t * 1_000_000;
        for t in 0..3 {
            d.on_valve(t, frame(t) + 100_000);
        }
        d.on_valve(3, frame(4) + 1);
        d.on_valve(5, frame(5) + 100_000);
        d.on_valve(6, frame(6) + 100_000);
        for t in [0, 1, 2, 3, 4, 5, 6, 8] {
            d.on_frame(t, frame(t));
        }
        assert_eq!(d.newest_tick(), Some(8));
        d.settle();
        assert_eq!(d.frames, 8);
        assert_eq!(d.missed, 3, "late 3, missing 4, one stall");
    }

    #[test]
    fn a_frame_is_checked_only_after_the_next_valve_drain() {
        let mut d = DeadlineTracker::default();
        d.on_frame(0, 0);
        d.settle();
        d.on_frame(1, 1_000_000);
        // The valve of tick 0 arrives in the next poll's valve drain: in time.
        d.on_valve(0, 500_000);
        d.settle();
        assert_eq!(d.missed, 0);
    }

    #[test]
    fn status_round_trips_as_json() {
        let s = Status {
            run: "r".into(),
            state: RunState::Ended,
            reason: Some("path complete".into()),
            uptime_s: 1.5,
            tick: 10,
            frames: 11,
            missed_deadlines: 0,
            s: Some(1.0),
            s_end: 18.0,
            complete: false,
            s_dot: finite(f64::NAN),
            flow_cmd_total_lpm: Some(100.0),
            flow_req_total_lpm: None,
            pump_limit_lpm: Some(120.0),
            configured_limit_lpm: 120.0,
            remote_limit_lpm: None,
            valve_valid: Some(true),
            latency_1s: vec![],
            latency_run: vec![],
            remote_input: InputCounts::default(),
            published: 3,
            bridge_cpu_percent: 1.0,
        };
        let text = serde_json::to_string(&s).unwrap();
        assert!(text.contains("\"state\":\"ended\""), "{text}");
        assert!(text.contains("\"s_dot\":null"), "{text}");
        assert_eq!(serde_json::from_str::<Status>(&text).unwrap(), s);
    }
}
