//! The framework with the real binaries: an extra stage added by
//! configuration (the example pressure guard), the supervisor that cannot
//! orphan the stack, and the overrun policy after a real stall.

use std::collections::BTreeMap;
use std::process::Stdio;
use std::time::Duration;

use flowbound_rundir::{LaunchReport, StageReport, read_json, stage_report_path};

use flowbound_messages::StepCall;

use crate::common::{
    TempDir, assert_clean, find_processes, launch, launch_cmd, report, serial, shm_left, trace,
    wait_for,
};

/// The config `base` plus the example pressure guard, set so that it lowers
/// the limit all through the run (its pressures are ~100–120 bar).
fn guard_config(dir: &TempDir, base: &str) -> std::path::PathBuf {
    let text = format!(
        "{base}\n[[stack.stage]]\nname = \"pressure_guard\"\nbinary = \"flowbound-pressure-guard\"\n\
         args = [\"--start-bar\", \"40\", \"--relief-bar\", \"210\", \"--floor-lpm\", \"60\"]\n"
    );
    let path = dir.join("guard.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `supply_limits.csv`: tick → limit, l/min.
fn supply_limits(dir: &std::path::Path) -> BTreeMap<u64, f64> {
    let text = std::fs::read_to_string(dir.join("supply_limits.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[3].parse().unwrap())
        })
        .collect()
}

#[test]
fn pressure_guard_drives_the_pump_limit_live() {
    // Checked by what the recording says each call read: other such runs
    // may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("guard");
    // The short path, whole: the guard from the run's start to its end.
    // The causality checks below read when things were published.
    let config = guard_config(
        &dir,
        &crate::common::all_outputs(&crate::common::short_path_config()),
    );
    let out = dir.join("run");
    // --rt: the guard runs SCHED_FIFO beside the stages, as on a machine.
    let o = launch(&out, &["--config", config.to_str().unwrap(), "--rt"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_clean(&r);
    assert!(r.completed);
    assert!(r.stages["pressure_guard"].cycles > 1000);
    // The guard's limits are inputs of the replay; the guard itself is not
    // replayed (its binary is its own).
    let table = crate::common::assert_resim_equal(&out);
    assert!(
        table.contains("pressure_guard") && table.contains("an extra stage"),
        "{table}"
    );
    let limits = supply_limits(&out);
    assert!(limits.len() > 1000, "the guard published");
    assert!(
        limits.values().any(|l| *l < 115.0),
        "the guard lowered the limit"
    );
    // What the recording says each flow call was handed (its step record
    // names the live limit it read), never what a stamp suggests: a
    // preempted sender stamps a message before it sends it.
    let inputs = crate::common::recorded_inputs(&out);
    // The guard's limits (the warm-up's are never a live value), in the
    // order it published them.
    let mut published: Vec<flowbound_messages::SupplyLimit> = inputs
        .supplies
        .iter()
        .filter(|s| !s.header.is_warmup())
        .copied()
        .collect();
    published.sort_by_key(|s| s.header.seq);
    let by_ref: std::collections::HashMap<flowbound_messages::InputRef, f64> = published
        .iter()
        .map(|s| {
            (
                flowbound_messages::InputRef::of(&s.header),
                s.limit_m3s * 60_000.0,
            )
        })
        .collect();
    // The guard's calls: each record is stamped after the call's limit went
    // out (one thread: every limit stamped before a record was sent before it).
    let guard = inputs.steps_of("pressure_guard");
    assert!(guard.len() > 1000, "the guard's calls are recorded");
    let configured = 120.0;
    let rows = trace(&out);
    let by_tick: BTreeMap<u64, &flowbound::trace::TraceRow> =
        rows.iter().map(|r| (r.tick, r)).collect();
    let mut checked = 0;
    for row in &rows {
        // The bound always holds against the limit the flow stage used.
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
        assert!(row.pump_limit_lpm <= configured * (1.0 + 1e-12));
    }
    let (mut seen_seq, mut lowered) = (0u64, 0usize);
    for call in inputs.steps_of("flow") {
        if call.call != StepCall::Step as u32 || !(call.outcome == 1 || call.outcome == 2) {
            continue;
        }
        let Some(row) = by_tick.get(&call.trigger.tick) else {
            continue;
        };
        // The limit in force in the period is the one the call read (none
        // yet: the configured one), which can only lower the configured.
        let used = call.aux[1];
        let expected = if used.is_none() {
            configured
        } else {
            by_ref
                .get(&used)
                .unwrap_or_else(|| panic!("tick {}: the limit it read is recorded", row.tick))
                .min(configured)
        };
        assert!(
            (row.pump_limit_lpm - expected).abs() < 1e-9,
            "tick {}: limit {} in force, the call read {expected}",
            row.tick,
            row.pump_limit_lpm
        );
        lowered += (row.pump_limit_lpm < 115.0) as usize;
        // Live: never an older limit than one read before ...
        assert!(used.seq >= seen_seq, "tick {}: an older limit", row.tick);
        seen_seq = used.seq;
        // ... and never older than the guard's newest that had gone out
        // before the call's trigger did (the trigger is stamped before its
        // send, the call reads the limit after receiving it): whatever the
        // host's timing, the call had that limit to read.
        let trigger_ns = call.trigger.published_ns;
        let done = guard.partition_point(|g| g.header.published_ns < trigger_ns);
        if let Some(g) = done.checked_sub(1).map(|k| &guard[k]) {
            let k = published.partition_point(|s| s.header.published_ns < g.header.published_ns);
            if let Some(sent) = k.checked_sub(1).map(|k| &published[k]) {
                assert!(
                    used.seq >= sent.header.seq,
                    "tick {}: read the guard's limit {} when {} (of tick {}) had gone out",
                    row.tick,
                    used.seq,
                    sent.header.seq,
                    sent.header.tick
                );
            }
        }
        checked += 1;
    }
    assert_eq!(checked, rows.len(), "every row's flow call was recorded");
    assert!(
        lowered > 0,
        "the flow stage used the guard's lowered limits"
    );
}

#[test]
fn a_dead_extra_stage_stops_the_run_safely() {
    // Nothing here is timed: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("guard-kill");
    let config = guard_config(&dir, flowbound_model::config::DEFAULT_TOML);
    let out = dir.join("run");
    let out_s = out.to_str().unwrap().to_string();
    let child = launch_cmd(
        &out,
        &["--config", config.to_str().unwrap(), "--duration", "30"],
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let pid = wait_for(20.0, || {
        let p = find_processes(&["flowbound-pressure-guard", &out_s]);
        let running = std::fs::metadata(out.join("supply_limits.csv"))
            .map(|m| m.len() > 10_000)
            .unwrap_or(false);
        (running && p.len() == 1).then(|| p[0])
    })
    .expect("the guard runs");
    // SAFETY: SIGKILL to a process of this test.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("stage pressure_guard was killed by signal 9"),
        "{err}"
    );
    let r = report(&out);
    assert_clean(&r);
    assert!(r.stages["valve"].final_safe_output);
    assert!(r.stages["plant"].final_command_neutral);
    assert!(find_processes(&[&out_s]).is_empty(), "every stage stopped");
    // A recording of the decisions (the default) with the guard's live
    // limits: their references keep their publication times (a topic of
    // several publishers), and the run replays equal up to the kill.
    crate::common::assert_resim_equal(&out);
}

#[test]
fn sigkill_of_the_launcher_orphans_nothing() {
    let _serial = serial();
    let dir = TempDir::new("kill-launcher");
    let out = dir.join("run");
    let out_s = out.to_str().unwrap().to_string();
    let mut child = launch_cmd(&out, &["--duration", "30"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stages = ["plant", "sensing", "ik", "flow", "valve"];
    wait_for(20.0, || {
        let all = stages
            .iter()
            .all(|s| find_processes(&[&format!("stage {s} "), &out_s]).len() == 1);
        let running = std::fs::metadata(out.join("trace.csv"))
            .map(|m| m.len() > 100_000)
            .unwrap_or(false);
        (all && running).then_some(())
    })
    .expect("the stack runs");
    // The run's prefix, from a stage's command line.
    let pid = find_processes(&["stage plant ", &out_s])[0];
    let cmdline =
        String::from_utf8(std::fs::read(format!("/proc/{pid}/cmdline")).unwrap()).unwrap();
    let args: Vec<&str> = cmdline.split('\0').collect();
    let prefix = args[args.iter().position(|a| *a == "--prefix").unwrap() + 1].to_string();
    assert!(!shm_left(&prefix).is_empty(), "the run has shared memory");

    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    // Every stage notices, goes safe, reports and exits within 1 s.
    let gone = wait_for(1.0, || find_processes(&[&out_s]).is_empty().then_some(()));
    assert!(
        gone.is_some(),
        "stages still running 1 s after the launcher died: {:?}",
        find_processes(&[&out_s])
    );
    for s in stages {
        let r: StageReport = read_json(&stage_report_path(&out, s)).unwrap();
        assert!(r.supervisor_lost, "{s}");
    }
    let valve: StageReport = read_json(&stage_report_path(&out, "valve")).unwrap();
    assert!(valve.final_safe_output, "the last valve command is neutral");
    let plant: StageReport = read_json(&stage_report_path(&out, "plant")).unwrap();
    assert!(plant.final_command_neutral);

    // The next launch removes what the dead run left, and says so.
    assert!(
        !shm_left(&prefix).is_empty(),
        "the dead run left files behind"
    );
    let again = dir.join("again");
    let o = launch(&again, &["--duration", "0.5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains(&prefix));
    let r = report(&again);
    assert!(
        r.dead_runs_removed.iter().any(|d| d.prefix == prefix),
        "{:?}",
        r.dead_runs_removed
    );
    assert!(shm_left(&prefix).is_empty(), "{:?}", shm_left(&prefix));
    assert_clean(&r);
}

/// What a stalled run recorded.
struct Stalled {
    report: LaunchReport,
    /// The clock's decisions, period by period.
    ticks: Vec<flowbound_messages::PlantTick>,
    /// How long the clock was stopped, as the test measured it, ms.
    stopped_ms: u64,
    _dir: TempDir,
}

/// Launches, stalls the clock process for `stall` with SIGSTOP/SIGCONT,
/// and returns what the run recorded.
fn stalled_run(policy: &str, stall: Duration) -> Stalled {
    let dir = TempDir::new(&format!("stall-{policy}"));
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        crate::common::default_config_with(
            "overrun = \"skip\"",
            &format!("overrun = \"{policy}\""),
        ),
    )
    .unwrap();
    let out = dir.join("run");
    let out_s = out.to_str().unwrap().to_string();
    let child = launch_cmd(
        &out,
        &[
            "--config",
            config.to_str().unwrap(),
            "--duration",
            "3",
            "--rt",
        ],
    )
    .stdout(Stdio::null())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let pid = wait_for(20.0, || {
        let p = find_processes(&["stage plant ", &out_s]);
        let running = std::fs::metadata(out.join("trace.csv"))
            .map(|m| m.len() > 200_000)
            .unwrap_or(false);
        (running && p.len() == 1).then(|| p[0])
    })
    .expect("the stack runs");
    let stopped = std::time::Instant::now();
    // SAFETY: signals to a process of this test.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(stall);
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let stopped_ms = stopped.elapsed().as_millis() as u64;
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = report(&out);
    assert_clean(&report);
    crate::common::assert_resim_equal(&out);
    let ticks = crate::common::recorded_inputs(&out).plant_ticks();
    Stalled {
        report,
        ticks,
        stopped_ms,
        _dir: dir,
    }
}

/// Misses as the clock counts them, from its recorded decisions: a command
/// not in time, or a stall (one miss, however many periods it skipped).
fn recorded_misses(t: &flowbound_messages::PlantTick) -> u64 {
    (t.in_time == 0 || t.skipped_periods > 0) as u64
}

#[test]
fn overrun_skip_turns_a_stall_into_one_miss_catch_up_into_many() {
    let _serial = serial();
    let stall = Duration::from_millis(60);
    // Checked where the recording shows the stall, not by the run's total
    // misses: the host may add stalls of its own, and they are recorded too.
    let skip = stalled_run("skip", stall);
    let r = &skip.report;
    let stalled = skip
        .ticks
        .iter()
        .max_by_key(|t| t.skipped_periods)
        .expect("periods recorded");
    let skipped = stalled.skipped_periods;
    // Stopped for D ms from somewhere inside a period: D - 1 or D whole
    // periods lost, and the signal's own delivery on either side.
    let d = skip.stopped_ms;
    assert!(
        skipped + 2 >= d && skipped <= d + 2,
        "a {d} ms stall skipped {skipped} periods (tick {})",
        stalled.header.tick
    );
    assert_eq!(recorded_misses(stalled), 1, "the stall is one miss");
    // The report counts what the recording holds.
    let total_skipped: u64 = skip.ticks.iter().map(|t| t.skipped_periods).sum();
    assert_eq!(r.skipped_periods, total_skipped);
    assert_eq!(r.stages["plant"].skipped_periods, total_skipped);
    let misses: u64 = skip.ticks.iter().map(recorded_misses).sum();
    assert_eq!(r.missed_deadlines, misses);
    // Wall-clock true: the ticks jump over the skipped periods.
    let after = skip
        .ticks
        .iter()
        .find(|t| t.header.seq == stalled.header.seq + 1)
        .expect("the clock ran on after the stall");
    assert_eq!(after.header.tick, stalled.header.tick + 1 + skipped);

    let catch_up = stalled_run("catch_up", stall);
    assert!(catch_up.ticks.iter().all(|t| t.skipped_periods == 0));
    assert_eq!(catch_up.report.stages["plant"].skipped_periods, 0);
    // The stall's periods run back to back, each one late: the longest run
    // of consecutive misses covers most of the stall.
    let (mut run, mut longest) = (0u64, 0u64);
    for t in &catch_up.ticks {
        run = if t.in_time == 0 { run + 1 } else { 0 };
        longest = longest.max(run);
    }
    let d = catch_up.stopped_ms;
    assert!(
        longest * 2 >= d,
        "catch_up: a {d} ms stall gave {longest} misses in a row"
    );
    let misses: u64 = catch_up.ticks.iter().map(recorded_misses).sum();
    assert_eq!(catch_up.report.missed_deadlines, misses);
}
