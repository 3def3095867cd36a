//! The run folder's contract: the names of the files a run leaves and the
//! types of the reports in them. The launcher writes `report.json`, each
//! stage its `stage-<name>.json`, the Zenoh bridge `zenoh-bridge.json`;
//! `flowbound report`, the Zenoh bridge, the launcher and the tests read
//! them back through these same types, so a field renamed on one side is a
//! compile error on the other, not a silent `null`.
//!
//! Every report is `Serialize + Deserialize`; [`read_json`] reads one,
//! naming the file in its error.
#![deny(missing_docs)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The launcher's report.
pub const LAUNCH_REPORT: &str = "report.json";
/// The configuration as the run used it (the stages read it from here).
pub const CONFIG_FILE: &str = "config.toml";
/// The recording.
pub const RECORDING: &str = "run.mcap";
/// The per-cycle trace.
pub const TRACE: &str = "trace.csv";
/// The Zenoh bridge's report.
pub const ZENOH_BRIDGE_REPORT: &str = "zenoh-bridge.json";
/// The Zenoh bridge's name in the run (its ready marker, events, report).
pub const ZENOH_BRIDGE_NAME: &str = "zenoh";
/// The run's end of the Zenoh link to a pump arbiter on another computer
/// (`flowbound stage pump-bridge`): its ready marker and `pump-bridge.json`.
pub const PUMP_BRIDGE_NAME: &str = "pump-bridge";
/// Where the Zenoh bridge leaves a remote stop request's reason for the
/// launcher's report (the request itself reaches the launcher as SIGINT).
pub const REMOTE_STOP_FILE: &str = "remote-stop.json";

/// A stage's report, `stage-<name>.json`.
pub fn stage_report_path(out: &Path, name: &str) -> PathBuf {
    out.join(format!("stage-{name}.json"))
}

/// The ready marker a stage creates once its ports are open.
pub fn ready_path(out: &Path, name: &str) -> PathBuf {
    out.join(format!(".ready-{name}"))
}

/// A histogram's interval log, `<name>.hlog`.
pub fn hlog_path(out: &Path, name: &str) -> PathBuf {
    out.join(format!("{name}.hlog"))
}

/// A report of the run folder could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not the report it should be.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong, with line and column.
        source: serde_json::Error,
    },
}

/// Reads the JSON report `path` as a `T`.
pub fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| ReadError::Json {
        path: path.to_path_buf(),
        source,
    })
}

impl LaunchReport {
    /// Reads `report.json` of the run folder `out`.
    pub fn read(out: &Path) -> Result<LaunchReport, ReadError> {
        read_json(&out.join(LAUNCH_REPORT))
    }
}

/// The trace rows of an invalid joint state: how many, the first, and why.
/// Their values are the last valid ones; every maximum of a report or a
/// summary leaves them out and counts them here.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct InvalidRows {
    /// How many.
    pub count: u64,
    /// The first one's tick.
    pub first_tick: Option<u64>,
    /// How many of each reason, by name (`stuck`, `jump`, …).
    pub reasons: BTreeMap<String, u64>,
}

impl InvalidRows {
    /// Counts one invalid row of tick `tick` for `reason`.
    pub fn add(&mut self, tick: u64, reason: &str) {
        self.count += 1;
        self.first_tick.get_or_insert(tick);
        match self.reasons.get_mut(reason) {
            Some(n) => *n += 1,
            None => {
                self.reasons.insert(reason.to_string(), 1);
            }
        }
    }
}

/// `report.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LaunchReport {
    /// Plant cycles (ticks).
    pub cycles: u64,
    /// Valve commands not there when the next tick started.
    pub missed_deadlines: u64,
    /// The first tick whose command missed its deadline, if any: the trace
    /// equals `flowbound simulate`'s before it.
    pub first_missed_tick: Option<u64>,
    /// Whether the path completed.
    pub completed: bool,
    /// When it did (path-completion tick + 1 period), s; 0 if not.
    pub completion_time_s: f64,
    /// Trace rows recorded.
    pub trace_rows: u64,
    /// Largest commanded total flow, l/min.
    pub peak_commanded_lpm: f64,
    /// Largest tracking error, mm, over the rows of a valid joint state.
    pub max_err_mm: f64,
    /// Rows of an invalid joint state, left out of the maxima.
    #[serde(default)]
    pub invalid_rows: InvalidRows,
    /// Rows on which a joint stood still while commanded for a measured
    /// reason (a stall: at relief, or starved by the pump).
    #[serde(default)]
    pub stalled_rows: u64,
    /// Every histogram by name.
    pub histograms: BTreeMap<String, HistogramSummary>,
    /// Per-stage counters.
    pub stages: BTreeMap<String, StageReport>,
    /// CPU time used by the five stage processes, s (user + system).
    pub stages_cpu_s: f64,
    /// CPU time used by the launcher itself (recording, report), s.
    pub launcher_cpu_s: f64,
    /// Wall time from the clock's start to the stop, s.
    pub wall_s: f64,
    /// `(stages_cpu_s + launcher_cpu_s) / wall_s`, in % of one core.
    pub cpu_percent_of_one_core: f64,
    /// Why the run failed, if it did (e.g. a stage died).
    pub failure: Option<String>,
    /// The signal (SIGINT 2, SIGTERM 15) that stopped the run early, if one did.
    pub stopped_by_signal: Option<i32>,
    /// The deployment that ran.
    pub deployment: String,
    /// Whole periods the clock skipped after stalls (`[stack] overrun = "skip"`).
    pub skipped_periods: u64,
    /// What this launch removed of dead runs before it started.
    pub dead_runs_removed: Vec<Removed>,
    /// Deadlines missed in the path's first 100 ms (from the clock's
    /// recorded decisions): what the warm-up is for.
    pub missed_first_100ms: u64,
    /// What of real time the system refused (SCHED_FIFO, mlockall, the
    /// cpu_dma_latency hold); empty when all was granted or not asked for.
    pub rt_refused: Vec<String>,
    /// Live supply limits received (`SupplyLimit` messages).
    pub supply_limits: u64,
    /// Records each recorder sink (`files`, `mcap`, `live`, `progress`)
    /// could not keep up with and dropped (0 expected but for a stalled
    /// viewer's `live`).
    pub recorder_dropped: BTreeMap<String, u64>,
    /// CPU time of the recorder, s: the drain loop (`drain`) and each sink's
    /// thread (the live server's with its own threads).
    pub recorder_cpu_s: BTreeMap<String, f64>,
    /// All of `recorder_cpu_s` over `wall_s`, in % of one core.
    pub recorder_cpu_percent_of_one_core: f64,
    /// Messages the live server dropped for viewers too slow to take them.
    pub live_viewer_dropped: u64,
    /// Where the live view was served, if it was.
    pub live_addr: Option<String>,
    /// The Zenoh bridge's own report ([`ZENOH_BRIDGE_REPORT`]), if it ran.
    pub zenoh_bridge: Option<BridgeReport>,
    /// How the Zenoh bridge died, if it did (the run went on without it).
    pub zenoh_bridge_failure: Option<String>,
    /// The reason of a remote stop request that ended the run, if one did.
    pub remote_stop: Option<String>,
    /// The recording stopped before the run did (`[record] max_mb`
    /// reached, the disk nearly full, a file that could not be written):
    /// when and why. What it wrote up to then is kept and valid.
    #[serde(default)]
    pub recording_stopped: Option<RecordingStopped>,
    /// The iceoryx2 prefix used (removed at the end).
    pub prefix: String,
    /// Shared-memory files left behind for the prefix after clean-up (0 expected).
    pub shm_left: usize,
}

/// Why and when a run's recording stopped early.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RecordingStopped {
    /// Seconds after the launch started.
    pub after_s: f64,
    /// Why, in words (`run.mcap: No space left on device`, `only 3.9 MB
    /// free…`).
    pub reason: String,
    /// Bytes the bulk files held when it stopped.
    pub bytes: u64,
    /// What the run did then (`[record] on_full`): `stop_recording` or
    /// `stop_run`.
    pub on_full: String,
}

/// What a stage reports when it stops (`stage-<name>.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct StageReport {
    /// Stage name.
    pub stage: String,
    /// Loop iterations that produced output.
    pub cycles: u64,
    /// Inputs that did not arrive within the deadline.
    pub missed_inputs: u64,
    /// Inputs rejected because a value was not finite or the data invalid.
    pub rejected_inputs: u64,
    /// Inputs of another machine (their `machine_hash` is not this
    /// machine's): a second stack's messages on the same services.
    pub mismatched_inputs: u64,
    /// Inputs out of step: a companion message of another tick than the
    /// trigger (a late or skipped period of this machine's own stack).
    #[serde(default)]
    pub out_of_step_inputs: u64,
    /// Inputs for a tick already handled (repeated or out of order), ignored.
    pub stale_inputs: u64,
    /// Plant only: valve commands not there when the next tick started.
    pub missed_deadlines: u64,
    /// Plant only: the tick whose command was the first to miss its deadline.
    pub first_missed_tick: Option<u64>,
    /// Plant only: whole periods skipped after stalls (`[stack] overrun = "skip"`).
    #[serde(default)]
    pub skipped_periods: u64,
    /// Plant only: warm-up periods before the path started (boom at rest).
    #[serde(default)]
    pub warmup_periods: u64,
    /// Plant only: the warm-up ended because every stage had answered on
    /// time for 100 periods in a row (not by its cap).
    #[serde(default)]
    pub warmup_settled: bool,
    /// Plant only: ticks on which the watchdog held the spools neutral.
    pub watchdog_neutral_ticks: u64,
    /// Plant only: the longest time, in ticks, from the last valid command to
    /// the watchdog's neutral (at most `command_timeout_periods`).
    pub watchdog_max_delay_ticks: u64,
    /// Safe-state (fallback) outputs published because an input was missing
    /// or bad: for the valve stage, neutral commands.
    pub neutral_commands: u64,
    /// A last safe output (e.g. neutral spools) was published at the stop.
    #[serde(default)]
    pub final_safe_output: bool,
    /// Plant only: the boom side was put to neutral at the stop.
    #[serde(default)]
    pub final_command_neutral: bool,
    /// The stage stopped because its supervisor (the launcher) died.
    #[serde(default)]
    pub supervisor_lost: bool,
    /// Keyframes written (`[record] keyframe_s`).
    #[serde(default)]
    pub keyframes: u64,
    /// Keyframes not written because the state did not fit one (must be 0).
    #[serde(default)]
    pub keyframe_errors: u64,
    /// Heap allocations by our code between the 100th cycle and the stop
    /// (must be 0): every allocation of the stage's thread, minus those made
    /// inside the transport's send.
    pub steady_state_allocations: u64,
    /// Allocations made inside iceoryx2's send over the same span: iceoryx2
    /// 0.10 allocates (and frees) one small block per loaned sample.
    pub transport_allocations: u64,
    /// Messages sent over the same span.
    pub steady_state_sends: u64,
    /// Real-time requests the system refused.
    pub rt_warnings: Vec<String>,
    /// Plant only: the I/O's own counters (a bridge's drops and timeouts).
    pub io_counters: Vec<(String, u64)>,
    /// The stage's own counters (`Stage::counters`), e.g. sensing's
    /// `implausible.<joint>.<reason>` frames.
    #[serde(default)]
    pub stage_counters: Vec<(String, u64)>,
    /// Histograms by name.
    pub histograms: Vec<(String, HistogramSummary)>,
    /// Wall time of the loop, s.
    pub duration_s: f64,
}

/// Percentiles of one histogram, as in `report.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HistogramSummary {
    /// Samples.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 90th percentile, ns.
    pub p90_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest, ns.
    pub max_ns: u64,
}

/// The files of one dead run that were removed.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Removed {
    /// The run's prefix.
    pub prefix: String,
    /// The process that owned it.
    pub pid: u32,
    /// Files removed.
    pub files: usize,
}

/// The bridge's report ([`ZENOH_BRIDGE_REPORT`] in the run folder), written
/// when it stops; the launcher folds it into `report.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct BridgeReport {
    /// The run name in keys.
    pub run_name: String,
    /// Endpoints listened on.
    pub listen: Vec<String>,
    /// Endpoints connected to.
    pub connect: Vec<String>,
    /// Messages published per topic.
    pub published: BTreeMap<String, u64>,
    /// What the remote-input guard saw.
    pub remote_input: InputCounts,
    /// Supply limits forwarded into the stack.
    pub limits_forwarded: u64,
    /// The last one, l/min.
    pub last_remote_limit_lpm: Option<f64>,
    /// Operator stick samples forwarded into the stack.
    #[serde(default)]
    pub sticks_forwarded: u64,
    /// Whether a remote stop request was delivered to the launcher.
    pub stop_requested: bool,
    /// Missed deadlines seen from the headers.
    pub missed_deadlines: u64,
    /// Sensor frames seen.
    pub frames: u64,
    /// CPU time of the bridge process (all its threads, Zenoh's too), s.
    pub cpu_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// `cpu_s / wall_s`, % of one core.
    pub cpu_percent_of_one_core: f64,
    /// Why it stopped.
    pub ended: String,
}

/// What the guard saw, message by message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputCounts {
    /// Supply limits accepted and forwarded to the stack.
    pub limits_accepted: u64,
    /// Stop requests accepted.
    pub stops_accepted: u64,
    /// Dropped: not the documented JSON.
    pub malformed: u64,
    /// Dropped: a NaN or infinite limit.
    pub non_finite: u64,
    /// Dropped: a negative limit.
    pub negative: u64,
    /// Dropped: above the configured pump limit.
    pub above_pump_limit: u64,
    /// Dropped: over the rate limit.
    pub rate_limited: u64,
    /// Operator stick samples accepted and forwarded to the stack.
    #[serde(default)]
    pub sticks_accepted: u64,
    /// Dropped: a stick deflection outside −1…1.
    #[serde(default)]
    pub out_of_range: u64,
    /// Dropped: a stick sample whose sequence number is not above every
    /// one accepted before (stale, duplicated or reordered).
    #[serde(default)]
    pub out_of_sequence: u64,
}

impl InputCounts {
    /// Messages dropped, for any reason.
    pub fn rejected(&self) -> u64 {
        self.malformed
            + self.non_finite
            + self.negative
            + self.above_pump_limit
            + self.rate_limited
            + self.out_of_range
            + self.out_of_sequence
    }

    /// Messages looked at.
    pub fn received(&self) -> u64 {
        self.limits_accepted + self.stops_accepted + self.sticks_accepted + self.rejected()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_reads_back_as_written_and_a_bad_file_is_named() {
        let dir = std::env::temp_dir().join(format!("flowbound-rundir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut report = LaunchReport {
            cycles: 20_905,
            missed_deadlines: 3,
            first_missed_tick: Some(17),
            completed: true,
            completion_time_s: 20.95,
            trace_rows: 20_905,
            peak_commanded_lpm: 120.0,
            max_err_mm: 5.3,
            invalid_rows: InvalidRows::default(),
            stalled_rows: 0,
            histograms: BTreeMap::new(),
            stages: BTreeMap::new(),
            stages_cpu_s: 3.7,
            launcher_cpu_s: 1.1,
            wall_s: 21.1,
            cpu_percent_of_one_core: 22.7,
            failure: None,
            stopped_by_signal: None,
            deployment: "processes".into(),
            skipped_periods: 0,
            dead_runs_removed: Vec::new(),
            missed_first_100ms: 0,
            rt_refused: Vec::new(),
            supply_limits: 0,
            recorder_dropped: BTreeMap::new(),
            recorder_cpu_s: BTreeMap::new(),
            recorder_cpu_percent_of_one_core: 4.2,
            live_viewer_dropped: 0,
            live_addr: None,
            zenoh_bridge: Some(BridgeReport {
                run_name: "r".into(),
                ..Default::default()
            }),
            zenoh_bridge_failure: None,
            remote_stop: None,
            recording_stopped: None,
            prefix: "fbx_1_2_3_".into(),
            shm_left: 0,
        };
        report.stages.insert(
            "valve".into(),
            StageReport {
                stage: "valve".into(),
                final_safe_output: true,
                ..Default::default()
            },
        );
        let json = serde_json::to_string_pretty(&report).unwrap();
        std::fs::write(dir.join(LAUNCH_REPORT), &json).unwrap();
        assert_eq!(LaunchReport::read(&dir).unwrap(), report);
        // Not a launch report: the error names the file and the problem.
        std::fs::write(dir.join(LAUNCH_REPORT), "{\"cycles\": \"many\"}").unwrap();
        let err = LaunchReport::read(&dir).unwrap_err().to_string();
        assert!(
            err.contains("report.json") && err.contains("line 1"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
        let err = LaunchReport::read(&dir).unwrap_err();
        assert!(matches!(err, ReadError::Io { .. }), "{err}");
    }
}
