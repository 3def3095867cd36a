//! `flowbound launch`: the launcher and supervisor. It removes what dead runs
//! left in shared memory, starts the stack in the configured deployment (five
//! stage processes, or one `flowbound stage stack` process running threads or one
//! lockstep thread) plus any `[[stack.stage]]` extras under a fresh iceoryx2
//! prefix, starts the clock once every stage is connected, records the
//! trace, shows progress, stops everything cleanly (at the end of the path,
//! after `--duration`, on Ctrl-C, or when any supervised process dies),
//! removes the shared memory it created and writes the report.
//!
//! The stages cannot be orphaned: each watches the launcher
//! ([`flowbound_runtime::signals::StopToken::watch_supervisor`]) and, should it die — even by
//! SIGKILL — puts its outputs to the safe state, writes its report and exits.

//!
//! By job: [`options`] (what a launch is asked to do), `processes` (what
//! it starts, with which command line), `recorder` (every message taken in
//! and written), `report` (the stages' reports gathered, the histogram
//! table); this module runs them in order.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use flowbound_ipc::IpcConfig;
use flowbound_model::config::Config;
use flowbound_record::events::Level;
use flowbound_runtime::cleanup;
use flowbound_runtime::config::StackConfig;
use flowbound_runtime::runner::{StageReport, ready_path};
use flowbound_runtime::signals::StopToken;
use flowbound_runtime::supervise::{Supervised, describe, stop_all};

use crate::stages::StageId;

mod keys;
pub mod options;
mod processes;
mod recorder;
mod report;

pub use flowbound_rundir::LaunchReport;
pub use flowbound_sys::clock::cpu_seconds;
pub use options::{
    FLOWBOUND_BINARY, LaunchError, LaunchOptions, REMOTE_STOP_FILE, ZENOH_BRIDGE_NAME,
    ZENOH_BRIDGE_REPORT, ZENOH_BRIDGE_STAGE, ZenohLaunch, default_run_name,
};
pub use report::histogram_table;

use options::write_error;
use recorder::Recorder;

/// Runs the stack once, until the path completes (or `--duration`), a
/// supervised process dies, or `stop` is requested (Ctrl-C, when the
/// caller passes the process's token). `config_text` is the configuration
/// as given (written into the run folder for the stages).
pub fn launch(
    config: &Config,
    stack: &StackConfig,
    config_text: &str,
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<LaunchReport, LaunchError> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(write_error(out))?;
    let config_file = out.join(flowbound_rundir::CONFIG_FILE);
    std::fs::write(&config_file, config_text).map_err(write_error(&config_file))?;
    // What an earlier run in this folder left must not be taken for ours.
    for stale in [ZENOH_BRIDGE_REPORT, REMOTE_STOP_FILE] {
        let _ = std::fs::remove_file(out.join(stale));
    }
    // An earlier run's recording segments would be read (and ringed) as
    // this run's.
    for stale in flowbound_record::mcap_in::segments(out) {
        let _ = std::fs::remove_file(stale);
    }
    let boom = config.boom();
    let layout_file = out.join(flowbound_record::layout::FILE);
    std::fs::write(
        &layout_file,
        flowbound_record::layout::for_machine(&boom.joint_names),
    )
    .map_err(write_error(&layout_file))?;
    // Everything dead runs left behind (a launcher killed before it could
    // clean up), whoever ran them; live runs are not touched.
    let dead_runs_removed = cleanup::clean_dead_runs();
    for r in &dead_runs_removed {
        eprintln!(
            "flowbound: removed {} shared-memory file(s) of a dead run (prefix {}, process {} is gone)",
            r.files, r.prefix, r.pid
        );
    }
    let rt_refused = announce(stack, opts);
    let prefix = flowbound_ipc::fresh_prefix("fb");
    let ipc = IpcConfig::new(prefix.clone());
    // Clean once, before anything starts: stale resources of dead nodes from
    // earlier runs (a fresh prefix has none of its own).
    let _ = flowbound_ipc::clean_stale(&ipc);
    // The terminal for a keyboard operator, until the run ends.
    let keys = keys::KeyForwarder::for_run(config, out)?;
    let result = run_stack(stack, config_text, config, &ipc, &config_file, opts, stop);
    drop(keys);
    for name in processes::ready_markers(stack) {
        let _ = std::fs::remove_file(ready_path(out, &name));
    }
    let _ = flowbound_ipc::remove_shm(&prefix);
    let shm_left = flowbound_ipc::list_shm(&prefix)
        .map(|v| v.len())
        .unwrap_or(0);
    let mut report = result?;
    report.prefix = prefix;
    report.shm_left = shm_left;
    report.dead_runs_removed = dead_runs_removed;
    report.rt_refused = rt_refused;
    let path = out.join(flowbound_rundir::LAUNCH_REPORT);
    let json = serde_json::to_string_pretty(&report).expect("report serializes");
    std::fs::write(&path, json + "\n").map_err(write_error(&path))?;
    Ok(report)
}

/// Probes real time (when asked for) and says first what runs where: a
/// user should not have to read the report to learn that the run was not
/// real-time. Returns what the system refused.
fn announce(stack: &StackConfig, opts: &LaunchOptions) -> Vec<String> {
    let rt_refused = if opts.rt {
        flowbound_runtime::rt::probe(
            &flowbound_runtime::runner::rt_request(stack, StageId::Plant.name(), true).for_clock(),
        )
    } else {
        Vec::new()
    };
    let real_time = match (opts.rt, rt_refused.is_empty()) {
        (false, _) => "off".to_string(),
        (true, true) => format!(
            "on (SCHED_FIFO {}, mlockall)",
            stack
                .priorities
                .iter()
                .map(|p| p.to_string())
                .collect::<Vec<_>>()
                .join("/")
        ),
        (true, false) => "asked for, not granted (below)".to_string(),
    };
    eprintln!(
        "flowbound launch: deployment {}, plant {}, real time {real_time}; results in {}",
        opts.deployment.name(),
        opts.plant.name(),
        opts.out.display()
    );
    if !rt_refused.is_empty() {
        eprintln!(
            "flowbound: warning: real time refused: {}; running without it (needs root, or CAP_SYS_NICE with an rtprio and memlock limit; --no-rt silences this)",
            rt_refused.join(", ")
        );
    }
    rt_refused
}

/// How the supervision of a run ended.
#[derive(Debug, Default)]
struct RunEnd {
    /// A control stage ended on its own (or exited non-zero at the stop).
    failure: Option<String>,
    /// The signal of a requested stop (Ctrl-C, SIGTERM, a remote stop).
    stopped_by_signal: Option<i32>,
    /// The Zenoh bridge died; the run went on without it.
    zenoh_failure: Option<String>,
}

impl RunEnd {
    /// Why the launcher stops the stack, for the events.
    fn reason(&self, opts: &LaunchOptions, remote_stop: Option<&str>) -> String {
        match (&self.failure, self.stopped_by_signal) {
            (Some(f), _) => format!("stopping the stack: {f}"),
            (None, Some(_)) if remote_stop.is_some() => format!(
                "stopping the stack: remote stop request over Zenoh ({})",
                remote_stop.unwrap_or_default()
            ),
            (None, Some(sig)) => format!("stopping the stack: signal {sig}"),
            (None, None) if opts.duration_s.is_some() => {
                "stopping the stack: duration reached".into()
            }
            (None, None) => "stopping the stack: path complete".into(),
        }
    }

    /// A control stage that exited non-zero at the stop failed the run too.
    fn note_exit_failures(&mut self, procs: &[Supervised]) {
        for p in procs.iter().filter(|p| p.control) {
            if let Some(status) = &p.status
                && !status.success()
                && self.failure.is_none()
            {
                self.failure = Some(format!("stage {} {}", p.name, describe(status)));
            }
        }
    }
}

/// Starts every process of the run in order, each ready before the next;
/// on a failure stops those already started.
fn start_processes(
    stack: &StackConfig,
    pump_share: Option<&flowbound_model::config::PumpShareConfig>,
    config_file: &Path,
    prefix: &str,
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<Vec<Supervised>, LaunchError> {
    let dir = processes::bin_dir(opts)?;
    let mut procs: Vec<Supervised> = Vec::new();
    // Downstream first; the clock (plant) last, once every stage is connected.
    for unit in processes::units(stack, pump_share, &dir, opts) {
        let started = processes::spawn(unit, config_file, prefix, opts).and_then(|mut p| {
            let ready = p.wait_ready(&opts.out, stop).map_err(|e| {
                if p.status.and_then(|s| s.code()) == Some(2) {
                    LaunchError::StageConfig(e)
                } else {
                    LaunchError::Start(e)
                }
            });
            procs.push(p);
            ready
        });
        if let Err(e) = started {
            stop_all(&mut procs);
            return Err(e);
        }
    }
    Ok(procs)
}

/// Records and watches the run until the path completes (or `--duration`),
/// a control stage dies, or `stop` is requested. The Zenoh bridge's death
/// is reported and the run goes on.
fn supervise(
    recorder: &mut Recorder,
    procs: &mut [Supervised],
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<RunEnd, LaunchError> {
    let mut end = RunEnd::default();
    let mut stop_after: Option<Instant> = None;
    loop {
        recorder.poll(Duration::from_millis(20), opts.duration_s.is_some())?;
        if stop.is_requested() {
            // Ctrl-C or SIGTERM: a clean, requested stop, not a failure.
            end.stopped_by_signal = Some(stop.signal());
            return Ok(end);
        }
        for p in procs
            .iter_mut()
            .filter(|p| !p.control && p.status.is_none())
        {
            if let Some(status) = p.poll() {
                let what = format!("the Zenoh bridge {}", describe(&status));
                eprintln!("flowbound: {what}: the control loop goes on without it");
                recorder.event(
                    Level::Warning,
                    &p.name,
                    format!("{what}: the control loop goes on without it"),
                );
                end.zenoh_failure = Some(what);
            }
        }
        // A stage that ends on its own has failed: none of them should.
        if end.failure.is_none()
            && let Some((name, status)) = procs
                .iter_mut()
                .filter(|p| p.control)
                .find_map(|p| p.poll().map(|s| (p.name.clone(), s)))
        {
            let what = format!("stage {name} {}", describe(&status));
            recorder.event(Level::Error, &name, format!("{what}: stopping the run"));
            end.failure = Some(what);
            // Let the survivors reach and record their safe state.
            stop_after = Some(Instant::now() + Duration::from_millis(100));
        }
        if end.failure.is_none()
            && let Some(why) = recorder.stop_run_requested()
        {
            recorder.event(Level::Error, "launcher", format!("{why}: stopping the run"));
            end.failure = Some(why);
            stop_after = Some(Instant::now());
        }
        if let Some(t) = stop_after {
            if Instant::now() >= t {
                return Ok(end);
            }
            continue;
        }
        // `--duration` is the path's: it counts from the first frame after
        // the warm-up.
        let done = match opts.duration_s {
            Some(d) => recorder
                .path_started
                .is_some_and(|t| t.elapsed().as_secs_f64() >= d),
            // A stalled engine does not restart: a second of the stopped
            // boom recorded, then the run ends (as `simulate`'s does).
            None => recorder.complete_tick.is_some() || recorder.engine_stalled_for(1.0),
        };
        if done {
            return Ok(end);
        }
    }
}

fn run_stack(
    stack: &StackConfig,
    config_text: &str,
    config: &Config,
    ipc: &IpcConfig,
    config_file: &Path,
    opts: &LaunchOptions,
    stop: &StopToken,
) -> Result<LaunchReport, LaunchError> {
    let out = &opts.out;
    let boom = &config.boom();
    processes::keep_off_rt_cpus(stack);
    let mut recorder = Recorder::new(ipc, config_text, boom, opts)?;
    let share = config.pump_share.as_ref();
    let mut procs = start_processes(stack, share, config_file, &ipc.prefix, opts, stop)?;
    let started = Instant::now();
    let drain_cpu_start = crate::sinks::thread_cpu_s();
    let mut end = supervise(&mut recorder, &mut procs, opts, stop)?;
    let remote_stop = report::remote_stop_reason(out);
    recorder.event(
        Level::Info,
        "launcher",
        end.reason(opts, remote_stop.as_deref()),
    );
    stop_all(&mut procs);
    // Take in what was still queued.
    for _ in 0..3 {
        recorder.poll(Duration::from_millis(1), opts.duration_s.is_some())?;
    }
    let stages = report::read_stage_reports(out, stack);
    end.note_exit_failures(&procs);
    // A plant that stopped on a lost ISOBUS address: say so, not only that
    // the stage ended.
    if let Some(why) = report::claim_lost(&stages) {
        recorder.event(Level::Error, StageId::Plant.name(), why.clone());
        end.failure = Some(why);
    }
    report_stage_events(&mut recorder, &stages);
    let histograms = report::all_histograms(&stages);
    recorder.sinks.send(report::latency_record(&histograms));
    let taken = recorder.summary();
    let recording_stopped = recorder.stopped.clone();
    let live_counter = recorder.live_dropped.clone();
    let drain_cpu_s = crate::sinks::thread_cpu_s() - drain_cpu_start;
    let (recorder_dropped, recorder_cpu_s) = sink_totals(&recorder.finish()?, drain_cpu_s);
    let plant = stages.get(StageId::Plant.name());
    let wall_s = started.elapsed().as_secs_f64();
    let (stages_cpu_s, launcher_cpu_s) = (
        cpu_seconds(libc::RUSAGE_CHILDREN),
        cpu_seconds(libc::RUSAGE_SELF),
    );
    Ok(LaunchReport {
        cycles: plant.map(|p| p.cycles).unwrap_or(0),
        missed_deadlines: plant
            .map(|p| p.missed_deadlines)
            .unwrap_or(taken.late_commands),
        first_missed_tick: plant.and_then(|p| p.first_missed_tick),
        skipped_periods: plant.map(|p| p.skipped_periods).unwrap_or(0),
        completed: taken.complete_tick.is_some(),
        completion_time_s: taken
            .complete_tick
            .map(|t| (t + 1) as f64 * boom.dt_s)
            .unwrap_or(0.0),
        trace_rows: taken.rows,
        peak_commanded_lpm: taken.peak_cmd_lpm,
        max_err_mm: taken.max_err_mm,
        invalid_rows: taken.invalid_rows,
        stalled_rows: taken.stalled_rows,
        histograms,
        stages,
        stages_cpu_s,
        launcher_cpu_s,
        wall_s,
        cpu_percent_of_one_core: 100.0 * (stages_cpu_s + launcher_cpu_s) / wall_s.max(1e-9),
        failure: end.failure,
        stopped_by_signal: end.stopped_by_signal,
        deployment: opts.deployment.name().into(),
        dead_runs_removed: Vec::new(),
        rt_refused: Vec::new(),
        missed_first_100ms: taken.early_misses,
        supply_limits: taken.supply_count,
        recorder_dropped,
        recorder_cpu_percent_of_one_core: 100.0 * recorder_cpu_s.values().sum::<f64>()
            / wall_s.max(1e-9),
        recorder_cpu_s,
        live_viewer_dropped: live_counter
            .map(|c| c.load(std::sync::atomic::Ordering::Relaxed))
            .unwrap_or(0),
        live_addr: taken.live_addr.map(|a| a.to_string()),
        // Absent when the bridge did not run or died before writing it.
        zenoh_bridge: flowbound_rundir::read_json(&out.join(ZENOH_BRIDGE_REPORT)).ok(),
        zenoh_bridge_failure: end.zenoh_failure,
        remote_stop,
        recording_stopped,
        prefix: String::new(),
        shm_left: 0,
    })
}

/// Per sink, the records it dropped and the CPU seconds it took (the
/// drain's beside them).
fn sink_totals(
    sink_stats: &BTreeMap<String, crate::sinks::SinkStats>,
    drain_cpu_s: f64,
) -> (BTreeMap<String, u64>, BTreeMap<String, f64>) {
    let dropped = sink_stats
        .iter()
        .map(|(k, v)| (k.clone(), v.dropped))
        .collect();
    let cpu_s = sink_stats
        .iter()
        .map(|(k, v)| (k.clone(), v.cpu_s))
        .chain([("drain".to_string(), drain_cpu_s)])
        .collect();
    (dropped, cpu_s)
}

/// What the stages' reports say, as events: inputs they could not use,
/// and that they ended in the safe state.
fn report_stage_events(recorder: &mut Recorder, stages: &BTreeMap<String, StageReport>) {
    for (name, r) in stages {
        let counts = [
            ("rejected", r.rejected_inputs),
            ("missing", r.missed_inputs),
            ("of another machine", r.mismatched_inputs),
            ("out of step", r.out_of_step_inputs),
            ("stale", r.stale_inputs),
        ];
        let list: Vec<String> = counts
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(what, n)| format!("{n} {what}"))
            .collect();
        if !list.is_empty() {
            recorder.event(
                Level::Warning,
                name,
                format!("inputs not used: {}", list.join(", ")),
            );
        }
        let own: Vec<String> = r
            .stage_counters
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(what, n)| format!("{what} {n}"))
            .collect();
        if !own.is_empty() {
            recorder.event(Level::Warning, name, own.join(", "));
        }
        if r.final_safe_output || r.final_command_neutral {
            recorder.event(
                Level::Info,
                name,
                "exited in the safe state (neutral)".into(),
            );
        }
    }
}
