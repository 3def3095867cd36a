//! The framework with the real binaries: an extra stage added by
//! configuration (the example pressure guard), the supervisor that cannot
//! orphan the stack, and the overrun policy after a real stall.

use std::collections::BTreeMap;
use std::process::Stdio;
use std::time::Duration;

use flowbound_rundir::{LaunchReport, StageReport, read_json, stage_report_path};

use crate::common::{
    TempDir, assert_clean, find_processes, launch, launch_cmd, report, serial, shm_left, trace,
    valve_commands, wait_for,
};

/// The default config plus the example pressure guard, set so that it lowers
/// the limit all through the default run (its pressures are ~100–120 bar).
fn guard_config(dir: &TempDir) -> std::path::PathBuf {
    let text = format!(
        "{}\n[[stack.stage]]\nname = \"pressure_guard\"\nbinary = \"flowbound-pressure-guard\"\n\
         args = [\"--start-bar\", \"40\", \"--relief-bar\", \"210\", \"--floor-lpm\", \"60\"]\n",
        flowbound_model::config::DEFAULT_TOML
    );
    let path = dir.join("guard.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// `supply_limits.csv`: tick → (published_ns, limit l/min).
fn supply_limits(dir: &std::path::Path) -> BTreeMap<u64, (u64, f64)> {
    let text = std::fs::read_to_string(dir.join("supply_limits.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].parse().unwrap(),
                (f[2].parse().unwrap(), f[3].parse().unwrap()),
            )
        })
        .collect()
}

#[test]
fn pressure_guard_drives_the_pump_limit_live_within_3_periods() {
    let _serial = serial();
    let dir = TempDir::new("guard");
    let config = guard_config(&dir);
    let out = dir.join("run");
    // --rt: the stages and the guard run SCHED_FIFO, so background load on
    // a shared machine cannot starve the guard for periods at a time.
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
        limits.values().any(|(_, l)| *l < 115.0),
        "the guard lowered the limit"
    );
    // When each tick's valve command went out: the flow stage had decided by then.
    let decided: BTreeMap<u64, u64> = valve_commands(&out)
        .into_iter()
        .filter(|c| c.2 == 1)
        .map(|c| (c.0, c.1))
        .collect();
    // The limits in the order the guard published them: (tick, ns, l/min).
    let published: Vec<(u64, u64, f64)> = limits.iter().map(|(t, (ns, l))| (*t, *ns, *l)).collect();
    let configured = 120.0;
    let rows = trace(&out);
    let mut checked = 0;
    for row in &rows {
        // The bound always holds against the limit the flow stage used.
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
        assert!(row.pump_limit_lpm <= configured * (1.0 + 1e-12));
        let Some(&decided_ns) = decided.get(&row.tick) else {
            continue;
        };
        // The newest limit the guard had published by then …
        let Some(newest) = published.iter().rposition(|(_, ns, _)| *ns <= decided_ns) else {
            continue;
        };
        // … is followed within 3 periods: the limit in force is one of the
        // guard's last 4 before it. Periods, not tick numbers: after a stall
        // the clock skips ticks (`overrun = "skip"`), and no frame, no limit,
        // exists for them.
        let window = &published[newest.saturating_sub(3)..=newest];
        let recent = window
            .iter()
            .any(|(_, _, l)| (l.min(configured) - row.pump_limit_lpm).abs() < 1e-9)
            // In the path's first periods the flow stage may decide before
            // the guard's first limit has come: the configured one holds.
            || (newest < 3 && (row.pump_limit_lpm - configured).abs() < 1e-9);
        assert!(
            recent,
            "tick {}: limit {} is none of those published at ticks {:?}",
            row.tick,
            row.pump_limit_lpm,
            window.iter().map(|(t, _, _)| *t).collect::<Vec<_>>()
        );
        checked += 1;
    }
    assert!(
        checked as f64 > 0.9 * rows.len() as f64,
        "{checked} of {}",
        rows.len()
    );
}

#[test]
fn a_dead_extra_stage_stops_the_run_safely() {
    let _serial = serial();
    let dir = TempDir::new("guard-kill");
    let config = guard_config(&dir);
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
