//! The multi-process stack with the real binaries: equivalence with the
//! offline simulation, histograms, no allocation in the loops, and faults.
//! Every launch has its own iceoryx2 prefix and must leave no shared memory.

use std::process::Stdio;

use crate::common::{
    TempDir, assert_clean, find_processes, flowbound, launch, launch_cmd, report, serial, trace,
    valve_commands, wait_for,
};
use flowbound_messages::StepCall;

#[test]
fn reproduces_the_offline_simulation_in_processes() {
    // Checked by resim and per-row bounds only: other such runs may share the host.
    let _paired = crate::common::paired();
    // The main job itself: the default path, whole.
    assert_reproduces("processes", flowbound_model::config::DEFAULT_TOML);
}

#[test]
fn reproduces_the_offline_simulation_in_threads() {
    let _paired = crate::common::paired();
    // The same chain code on the short path (the flow bound binding on
    // every side): the default path runs whole in processes and lockstep.
    assert_reproduces("threads", &crate::common::short_path_config());
}

#[test]
fn reproduces_the_offline_simulation_in_lockstep() {
    let _paired = crate::common::paired();
    // The default path, whole: the one launch the machines' test also
    // checks as the X88's (`config/x88.toml` is the embedded default).
    let run = crate::common::default_lockstep_run();
    let reference = crate::common::reference_rows(flowbound_model::config::DEFAULT_TOML);
    assert_reproduced("lockstep", &run.out, &run.output, &reference);
}

#[test]
fn reproduces_the_offline_simulation_with_lookahead_scaling() {
    let _paired = crate::common::paired();
    let text = crate::common::short_path_config()
        .replacen(
            "mode = \"pointwise\"",
            "mode = \"lookahead\"\nmax_speed_factor = 1.5",
            1,
        )
        .replacen("max_speed_factor = 1.0", "", 1);
    assert!(text.contains("mode = \"lookahead\""));
    assert_reproduces("processes", &text);
}

/// A launch in `deployment` of the configuration `text` writes the trace
/// of `simulate --mode scaled` (up to its first missed deadline, if it had
/// one).
fn assert_reproduces(deployment: &str, text: &str) {
    let dir = TempDir::new(&format!("equiv-{deployment}"));
    let config = dir.join("config.toml");
    std::fs::write(&config, text).unwrap();
    let reference = crate::common::reference_rows(text);
    let out = dir.join("launch");
    let o = launch(
        &out,
        &[
            "--deployment",
            deployment,
            "--config",
            config.to_str().unwrap(),
        ],
    );
    assert_reproduced(deployment, &out, &o, &reference);
}

/// The launch into `out` (its output `o`) in `deployment` completed, clean
/// and allocation-free, and wrote `reference` (up to its first missed
/// deadline), with its recording matching its files and replaying whole.
fn assert_reproduced(
    deployment: &str,
    out: &std::path::Path,
    o: &std::process::Output,
    reference: &[flowbound::trace::TraceRow],
) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(out);
    assert_clean(&r);
    assert!(r.completed);
    assert_eq!(r.deployment, deployment);
    // Every stage reported, with its policy counters and no allocation.
    for stage in ["plant", "sensing", "ik", "flow", "valve"] {
        let s = &r.stages[stage];
        assert_eq!(s.steady_state_allocations, 0, "{deployment}/{stage}: {s:?}");
        assert_eq!(s.rejected_inputs, 0, "{deployment}/{stage}");
    }
    assert!(r.stages["valve"].final_safe_output);
    for (sink, dropped) in &r.recorder_dropped {
        assert_eq!(*dropped, 0, "recorder sink {sink}");
    }
    crate::common::assert_recording_matches(out);
    let rows = trace(out);
    // The flow bound holds on every row, whatever the timing.
    for row in &rows {
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
        assert!(row.spool.iter().all(|s| s.is_finite() && s.abs() <= 1.0));
    }
    // The whole run replays bit for bit, whatever the host did.
    let table = crate::common::assert_resim_equal(out);
    // Before the first missed deadline it is the offline simulation itself;
    // after it, the host's timing decided (and the replay above covers it).
    let matched = crate::common::assert_matches_simulation(&rows, reference, &r);
    eprintln!(
        "{table}matched the simulation for {matched} of {} rows (first missed tick {:?})",
        reference.len(),
        r.first_missed_tick
    );
}

#[test]
fn report_histograms_and_no_allocation_in_the_loops() {
    // Nothing here is timed (the histograms are checked for their order,
    // not their values): other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("report");
    let out = dir.join("run");
    // Keyframes every 0.1 s: each loop writes twenty of them in its
    // steady state, and allocates nothing for them either.
    let config = dir.join("keyframes.toml");
    std::fs::write(
        &config,
        crate::common::default_config_with("keyframe_s = 10.0", "keyframe_s = 0.1"),
    )
    .unwrap();
    let o = launch(
        &out,
        &["--duration", "2", "--config", config.to_str().unwrap()],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("loop_lateness") && stdout.contains("p99.9"),
        "{stdout}"
    );
    let r = report(&out);
    assert_clean(&r);
    // report.json read as the typed LaunchReport: every field is there.
    assert!(r.cycles >= 1000);
    let hists = &r.histograms;
    for name in [
        "loop_lateness",
        "end_to_end",
        "input_latency_sensing",
        "compute_sensing",
        "input_latency_ik",
        "compute_ik",
        "input_latency_flow",
        "compute_flow",
        "input_latency_valve",
        "compute_valve",
    ] {
        let h = &hists[name];
        assert!(h.count > 0, "{name}");
        assert!(
            h.p50_ns <= h.p90_ns && h.p90_ns <= h.p99_ns,
            "{name}: {h:?}"
        );
        assert!(
            h.p99_ns <= h.p999_ns && h.p999_ns <= h.max_ns,
            "{name}: {h:?}"
        );
        let hlog = std::fs::read_to_string(out.join(format!("{name}.hlog"))).unwrap();
        assert!(
            hlog.contains("#[StartTime:") && hlog.contains(&format!("Tag={name}")),
            "{name}.hlog"
        );
        // The .hlog holds the very histogram report.json summarizes.
        let back = flowbound_runtime::hist::read_hlog(&out.join(format!("{name}.hlog"))).unwrap();
        assert_eq!(back.len(), h.count, "{name}.hlog count");
        assert_eq!(back.max(), h.max_ns, "{name}.hlog max");
    }
    // The jitter figure, and `report` rebuilds it from the .hlog files.
    let latency = out.join("latency.png");
    assert_eq!(png_size(&latency), (1000, 680));
    std::fs::remove_file(&latency).unwrap();
    let o = crate::common::run(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(png_size(&latency), (1000, 680));
    for (stage, s) in &r.stages {
        assert_eq!(
            s.steady_state_allocations, 0,
            "stage {stage} allocated in its loop"
        );
        assert!(s.steady_state_sends > 500, "stage {stage} ran");
        assert!(
            s.keyframes >= 10,
            "stage {stage}: {} keyframes",
            s.keyframes
        );
        assert_eq!(s.keyframe_errors, 0, "stage {stage}");
    }
    assert_eq!(r.stages.len(), 5);
    // From a keyframe a second in, the rest replays bit for bit.
    let o = crate::common::run(&["resim", out.to_str().unwrap(), "--from", "1"]);
    let t = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && t.contains("from the keyframes"),
        "{t}"
    );
}

#[test]
fn two_launches_at_once_do_not_interfere() {
    // Checked by what each run reported and traced: other such runs may share the host.
    let _paired = crate::common::paired_launches(2);
    let dir = TempDir::new("twice");
    let (a, b) = (dir.join("a"), dir.join("b"));
    let spawn = |out: &std::path::Path| {
        launch_cmd(out, &["--duration", "1.5"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (pa, pb) = (spawn(&a), spawn(&b));
    let (oa, ob) = (
        pa.wait_with_output().unwrap(),
        pb.wait_with_output().unwrap(),
    );
    assert!(
        oa.status.success(),
        "{}",
        String::from_utf8_lossy(&oa.stderr)
    );
    assert!(
        ob.status.success(),
        "{}",
        String::from_utf8_lossy(&ob.stderr)
    );
    let (ra, rb) = (report(&a), report(&b));
    assert_ne!(ra.prefix, rb.prefix);
    assert_clean(&ra);
    assert_clean(&rb);
    // Each recorded its own, consecutive ticks from 0.
    for d in [&a, &b] {
        let rows = trace(d);
        assert!(rows.len() > 500);
        assert_eq!(rows[0].tick, 0);
    }
}

/// Starts a launch, waits until it runs, kills `stage` with SIGKILL.
fn kill_mid_run(stage: &str, dir: &TempDir) -> (std::process::Output, std::path::PathBuf) {
    let out = dir.join("run");
    let child = launch_cmd(&out, &["--duration", "30"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out_s = out.to_str().unwrap().to_string();
    // Running: rows are being recorded.
    crate::common::wait_until_recorded(&out, 250);
    let pids = find_processes(&[&format!("stage {stage} "), &out_s]);
    assert_eq!(pids.len(), 1, "one {stage} process");
    // SAFETY: sending SIGKILL to a process of this test.
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
    let output = child.wait_with_output().unwrap();
    (output, out)
}

#[test]
fn killed_ik_valve_goes_neutral_launcher_reports_and_cleans_up() {
    let _serial = serial();
    let dir = TempDir::new("kill-ik");
    let (o, out) = kill_mid_run("ik", &dir);
    assert_eq!(o.status.code(), Some(1), "a dead stage fails the launch");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stage ik") && err.contains("SIGKILL"), "{err}");
    let r = report(&out);
    assert!(
        r.failure
            .as_deref()
            .unwrap()
            .contains("stage ik was killed by signal 9")
    );
    assert_clean(&r);
    assert!(
        find_processes(&[out.to_str().unwrap()]).is_empty(),
        "every stage stopped"
    );
    // The valve stage went neutral within its input deadline plus one cycle
    // (in plant ticks: the last valid command at tick T, the first neutral
    // one computed from a frame no later than T + 1.5 + 1).
    let cmds = valve_commands(&out);
    let last_valid = cmds
        .iter()
        .rposition(|c| c.2 == 1)
        .expect("valid commands before the kill");
    let neutral = &cmds[last_valid + 1..];
    assert!(!neutral.is_empty(), "neutral commands after the kill");
    assert!(neutral.iter().all(|c| c.2 == 0 && c.3 == [0.0; 4]));
    let t = cmds[last_valid].0;
    // Counted in frames, not tick numbers: a host stall there skips ticks
    // (`overrun = "skip"`), and no frame exists for them.
    let frames_between = crate::common::recorded_inputs(&out)
        .frames
        .iter()
        .filter(|f| f.header.tick > t && f.header.tick <= neutral[0].0)
        .count();
    assert!(
        frames_between <= 3,
        "first neutral at tick {} after the last valid at {t}: {frames_between} frames",
        neutral[0].0
    );
    assert!(r.stages["valve"].neutral_commands >= 1);

    // A launch right afterwards works.
    let again = dir.join("again");
    let o = launch(&again, &["--duration", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_clean(&report(&again));
}

#[test]
fn killed_valve_plant_watchdog_goes_neutral() {
    // Checked in the clock's own periods, as recorded: other such runs
    // may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("kill-valve");
    let (o, out) = kill_mid_run("valve", &dir);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("stage valve was killed by signal 9"), "{err}");
    let r = report(&out);
    assert_clean(&r);
    let plant = &r.stages["plant"];
    assert!(plant.watchdog_neutral_ticks >= 1, "{plant:?}");
    // From the recorded plant ticks: the clock periods between the last
    // fresh command and the first neutral one. Periods, not tick numbers: a
    // host stall there skips ticks (`overrun = "skip"`) in which the clock
    // could not act.
    let ticks = crate::common::recorded_inputs(&out).ticks;
    let (fresh, neutral) = crate::common::kill_neutral(&ticks);
    let timeout = 2;
    // Periods by the clock's own count (one plant tick per period, numbered
    // by its sequence), so a record the recorder lost while the stack came
    // down (its buffer overflowing as the launcher handled the kill) cannot
    // hide a period.
    let periods = ticks[neutral].header.seq - ticks[fresh].header.seq;
    assert!(
        periods <= timeout + 1,
        "watchdog neutral after {periods} periods"
    );
    // The report's delay is the same gap in ticks: the periods and what was
    // skipped (exactly, when the recording holds every period between).
    let skipped: u64 = ticks[fresh + 1..=neutral]
        .iter()
        .map(|t| t.skipped_periods)
        .sum();
    let in_ticks = ticks[neutral].header.tick - ticks[fresh].header.tick;
    if (neutral - fresh) as u64 == periods {
        assert_eq!(in_ticks, periods + skipped);
    } else {
        assert!(in_ticks >= periods + skipped, "{in_ticks} ticks");
    }
    assert!(plant.watchdog_max_delay_ticks >= in_ticks.min(timeout));
}

/// `true` when `steps` (one stage's calls) passed over tick `tick`: no
/// call on a trigger of that tick, calls on triggers before and after it
/// (a latest-value input taken a period late skips the older message).
fn passed_over(steps: &[flowbound_messages::StepRecord], tick: u64) -> bool {
    let on = |s: &&flowbound_messages::StepRecord| s.call == StepCall::Step as u32;
    !steps.iter().filter(on).any(|s| s.trigger.tick == tick)
        && steps.iter().filter(on).any(|s| s.trigger.tick < tick)
        && steps.iter().filter(on).any(|s| s.trigger.tick > tick)
}

/// A launch in `deployment` with a NaN injected into `stage`'s control
/// output of tick 1500, checked where the recording shows it landed.
fn nan_fault(stage: &str, rejecting: &str, deployment: &str) {
    const TICK: u64 = 1500;
    let dir = TempDir::new(&format!("nan-{stage}-{deployment}"));
    let out = dir.join("run");
    let o = launch(
        &out,
        &[
            "--duration",
            "3",
            "--deployment",
            deployment,
            "--fault",
            &format!("{stage}:nan@{TICK}"),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_clean(&r);
    // Nothing non-finite reached a valve.
    let cmds = valve_commands(&out);
    assert!(cmds.iter().all(|c| c.3.iter().all(|s| s.is_finite())));
    // Where the recording shows the fault landed: the faulted call, the
    // rejecting stage's call on that message, and what the valves did next.
    let inputs = crate::common::recorded_inputs(&out);
    let steps = inputs.steps_of(stage);
    let faulted: Vec<_> = steps.iter().filter(|s| s.fault_injected == 1).collect();
    let rejecting_steps = inputs.steps_of(rejecting);
    let rows = trace(&out);
    // The trace holds finite values everywhere, and the run went on.
    assert!(
        rows.iter()
            .all(|row| row.qd_cmd.iter().chain(&row.spool).all(|v| v.is_finite()))
    );
    assert!(
        rows.iter().any(|row| row.tick > TICK + 100),
        "the run went on after the fault"
    );
    crate::common::assert_resim_equal(&out);
    // A host that held a stage a period at the fault's tick made it take
    // the next message instead (latest-value inputs): then the recording
    // shows the tick passed over, and there was nothing to reject.
    if faulted.is_empty() && passed_over(&steps, TICK) {
        eprintln!("{deployment}: {stage} passed over tick {TICK}: no fault was injected");
        return;
    }
    assert_eq!(faulted.len(), 1, "one faulted call of {stage}");
    let tick = faulted[0].header.tick;
    assert_eq!(tick, TICK);
    assert!(
        !cmds.iter().any(|c| c.2 == 1 && c.0 == tick),
        "no valid command from the bad message of tick {tick}"
    );
    assert!(
        rows.iter().all(|row| row.tick != tick),
        "the trace skips it"
    );
    if passed_over(&rejecting_steps, tick) {
        eprintln!("{deployment}: {rejecting} passed over the bad message of tick {tick}");
        return;
    }
    let rejected = rejecting_steps
        .iter()
        .find(|s| s.call == StepCall::Step as u32 && s.trigger.tick == tick)
        .expect("the rejecting stage saw the bad message");
    // Dropped (flow publishes nothing) or a fallback (valve goes neutral).
    assert!(
        rejected.outcome == 3 || rejected.outcome == 4,
        "{rejecting} rejected tick {tick}: outcome {}",
        rejected.outcome
    );
    assert!(
        r.stages[rejecting].rejected_inputs >= 1,
        "{} counted the rejection",
        rejecting
    );
    // The valve's next call after the bad tick: with no input it went
    // neutral (its fallback); if the host held it past the next input, it
    // commanded that one.
    let valve_steps = inputs.steps_of("valve");
    let next = valve_steps
        .iter()
        .find(|s| {
            s.header.tick >= tick && !(s.call == StepCall::Step as u32 && s.trigger.tick < tick)
        })
        .expect("the valve ran after the fault");
    if next.call == StepCall::Missing as u32 || rejecting == "valve" {
        assert_eq!(next.outcome, 3, "neutral fallback: {next:?}");
        assert!(
            cmds.iter()
                .any(|c| c.2 == 0 && c.0 >= tick && c.0 <= next.header.tick),
            "a neutral command for the bad tick"
        );
    }
}

#[test]
fn nan_from_ik_is_rejected_by_flow() {
    // Checked where the recording shows the fault landed: other such runs
    // may share the host.
    let _paired = crate::common::paired();
    nan_fault("ik", "flow", "processes");
}

#[test]
fn nan_from_ik_is_rejected_by_flow_in_the_threads_and_lockstep_deployments() {
    let _paired = crate::common::paired_launches(2);
    // The two launches at once.
    std::thread::scope(|s| {
        s.spawn(|| nan_fault("ik", "flow", "threads"));
        s.spawn(|| nan_fault("ik", "flow", "lockstep"));
    });
}

#[test]
fn non_finite_telemetry_never_forces_the_valves_neutral() {
    // Checked where the recording shows the fault landed: other such runs
    // may share the host.
    let _paired = crate::common::paired();
    const TICK: u64 = 1500;
    let dir = TempDir::new("nan-telemetry");
    let out = dir.join("run");
    let o = launch(
        &out,
        &[
            "--duration",
            "3",
            "--fault",
            &format!("flow:telemetry-nan@{TICK}"),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_clean(&r);
    let valve = &r.stages["valve"];
    assert_eq!(valve.rejected_inputs, 0, "{valve:?}");
    let inputs = crate::common::recorded_inputs(&out);
    let flow = inputs.steps_of("flow");
    if !flow.iter().any(|s| s.fault_injected == 2) && passed_over(&flow, TICK) {
        eprintln!("flow passed over tick {TICK}: no fault was injected");
        return;
    }
    // The telemetry itself is recorded as it was.
    let diagnostics = inputs
        .diagnostics
        .iter()
        .find(|d| d.header.tick == TICK)
        .expect("the flow stage's diagnostics of the tick recorded");
    assert!(diagnostics.flow_req_m3s[1].is_nan());
    if passed_over(&inputs.steps_of("valve"), TICK) {
        eprintln!("the valve passed over the command of tick {TICK}");
        return;
    }
    // The command of the tick with the bad telemetry went out, valid.
    let cmds = valve_commands(&out);
    assert!(
        cmds.iter().any(|c| c.0 == TICK && c.2 == 1),
        "tick {TICK} commanded"
    );
    // And the trace row of the tick holds the telemetry as it was.
    let rows = trace(&out);
    let bad = rows
        .iter()
        .find(|row| row.tick == TICK)
        .expect("the tick traced");
    assert!(bad.flow_req_lpm[1].is_nan());
    assert!(bad.qd_cmd.iter().chain(&bad.spool).all(|v| v.is_finite()));
}

#[test]
fn infinity_from_flow_is_rejected_by_valve() {
    let _paired = crate::common::paired();
    nan_fault("flow", "valve", "processes");
}

#[test]
fn invalid_configuration_stops_before_any_process_starts() {
    let dir = TempDir::new("badcfg");
    let file = dir.join("bad.toml");
    std::fs::write(
        &file,
        crate::common::default_config_with("supply_lpm = 180.0", "supply_lpm = -180.0"),
    )
    .unwrap();
    let out = dir.join("run");
    let o = flowbound()
        .args([
            "launch",
            "--quiet",
            "--config",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("pump.supply_lpm"));
    assert!(!out.exists(), "no run folder: nothing started");
}

#[test]
fn ctrl_c_stops_everything_cleanly_and_exits_0() {
    // Nothing here is timed: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("sigint");
    let out = dir.join("run");
    let child = launch_cmd(&out, &[])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out_s = out.to_str().unwrap().to_string();
    wait_for(20.0, || {
        std::fs::metadata(out.join("valve_commands.csv"))
            .map(|m| m.len() > 50_000)
            .unwrap_or(false)
            .then_some(())
    })
    .expect("the stack runs");
    // SAFETY: signalling our own child (what Ctrl-C sends the launcher).
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("loop_lateness"),
        "the report is printed"
    );
    let r = report(&out);
    assert_eq!(r.stopped_by_signal, Some(2));
    assert!(!r.completed);
    assert!(r.failure.is_none());
    assert_clean(&r);
    assert!(find_processes(&[&out_s]).is_empty(), "every stage stopped");
    assert!(!trace(&out).is_empty(), "the trace was flushed");
    for name in ["loop_lateness", "end_to_end", "compute_valve"] {
        assert!(
            out.join(format!("{name}.hlog")).exists(),
            "{name}.hlog written"
        );
    }
}

/// Width and height of a PNG file, from its IHDR chunk.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is a PNG",
        path.display()
    );
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}
