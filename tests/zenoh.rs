//! The Zenoh bridge with the real binaries, on this machine's loopback: a
//! launch with the bridge on publishes its topics (exactly the recording's
//! messages) to a separate Zenoh client and to `flowbound monitor`, which
//! exits when the run ends; a remote supply limit bounds the commanded flow
//! from the first period the step records show reading it; 10⁵ invalid
//! remote messages are all counted and dropped while the run completes as
//! the offline simulation does; a bridge killed mid-run is reported while
//! the loop completes its path; and a peer reconnecting 50 times does not
//! grow the bridge. The short path (`common::short_path_config`) but for
//! the reconnecting peer's run.

use std::collections::BTreeMap;
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::common::{
    TempDir, assert_clean, assert_equal_before, find_processes, flowbound, free_endpoint,
    launch_cmd, paired, reference_rows, report, short_path_config, trace, wait_for,
};
use flowbound_messages::{JointState, PathProgress};
use flowbound_record::json;
use flowbound_zenoh::remote::Remote;
use flowbound_zenoh::status::{RunState, Status};
use zenoh::Wait;

/// Every sample a test client received, by topic, in arrival order.
type Received = Arc<Mutex<BTreeMap<String, Vec<Vec<u8>>>>>;

/// A launch with the bridge listening on a fresh loopback port.
struct Run {
    dir: TempDir,
    endpoint: String,
    child: Child,
}

impl Run {
    fn start(tag: &str, extra: &[&str]) -> Run {
        let dir = TempDir::new(tag);
        let endpoint = free_endpoint();
        let mut args = vec!["--zenoh-listen", endpoint.as_str()];
        args.extend_from_slice(extra);
        let child = launch_cmd(&dir.join("run"), &args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Run {
            dir,
            endpoint,
            child,
        }
    }

    /// [`Run::start`] on the short path ([`short_path_config`]).
    fn start_short(tag: &str, extra: &[&str]) -> Run {
        let dir = TempDir::new(tag);
        // The tests read when the bridge's messages were published.
        let config = dir.join("short.toml");
        std::fs::write(&config, crate::common::all_outputs(&short_path_config())).unwrap();
        let endpoint = free_endpoint();
        let mut args = vec![
            "--zenoh-listen",
            endpoint.as_str(),
            "--config",
            config.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let child = launch_cmd(&dir.join("run"), &args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Run {
            dir,
            endpoint,
            child,
        }
    }

    fn out(&self) -> std::path::PathBuf {
        self.dir.join("run")
    }

    /// A client of the run's bridge, once the bridge is up.
    fn client(&self) -> Remote {
        let remote = Remote::connect(vec![self.endpoint.clone()], "run").unwrap();
        assert!(
            remote.wait_for_bridge(Duration::from_secs(20)),
            "the bridge came up"
        );
        remote
    }

    /// Waits for the launch to end; its report.
    fn finish(self) -> (flowbound_rundir::LaunchReport, TempDir) {
        let o = self.child.wait_with_output().unwrap();
        assert!(
            o.status.success(),
            "launch: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let r = report(&self.dir.join("run"));
        assert_clean(&r);
        (r, self.dir)
    }
}

/// Subscribes to every topic of run `run`, storing what arrives.
fn collect(remote: &Remote) -> (Received, zenoh::pubsub::Subscriber<()>) {
    let got: Received = Arc::default();
    let g = got.clone();
    let sub = remote
        .session()
        .declare_subscriber("flowbound/run/*")
        .callback(move |s: zenoh::sample::Sample| {
            let topic = s
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap()
                .to_string();
            g.lock()
                .unwrap()
                .entry(topic)
                .or_default()
                .push(s.payload().to_bytes().into_owned());
        })
        .wait()
        .unwrap();
    (got, sub)
}

fn statuses(got: &Received) -> Vec<Status> {
    got.lock()
        .unwrap()
        .get("status")
        .map(|v| {
            v.iter()
                .map(|b| serde_json::from_slice::<Status>(b).expect("status decodes"))
                .collect()
        })
        .unwrap_or_default()
}

/// Equal but for the l/min ↔ m³/s round trip.
fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs()
}

fn newest_tick(got: &Received) -> Option<u64> {
    let g = got.lock().unwrap();
    let last = g.get("joint_state")?.last()?;
    Some(json::decode::<JointState>(last).unwrap().header.tick)
}

#[test]
fn the_bridge_publishes_the_recorded_messages_and_monitor_follows_the_run_to_its_end() {
    // The rates below are the bridge's own timers (at 40 of its 50 Hz, a
    // status a second), which a launch beside it does not hold up: other
    // such runs may share the host.
    let _paired = paired();
    // The short path, whole: the monitor follows it to its end.
    let run = Run::start_short("zenoh-topics", &[]);
    let endpoint = run.endpoint.clone();
    let remote = run.client();
    let (got, _sub) = collect(&remote);
    let monitor = crate::common::flowbound()
        .args([
            "monitor",
            "--connect",
            &run.endpoint,
            "--refresh-hz",
            "2",
            "run",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (r, dir) = run.finish();
    let m = monitor.wait_with_output().unwrap();
    let screen = String::from_utf8_lossy(&m.stdout);
    assert!(
        m.status.success(),
        "monitor exits 0 when the run ends: {screen}\n{}",
        String::from_utf8_lossy(&m.stderr)
    );
    for what in ["s_dot", "l/min", "missed deadlines", "p99", "ended"] {
        assert!(screen.contains(what), "the monitor shows {what}: {screen}");
    }
    assert!(r.completed);
    assert!(r.zenoh_bridge_failure.is_none());
    // One more subscriber on every topic costs the stages no allocation.
    for stage in ["plant", "sensing", "ik", "flow", "valve"] {
        assert_eq!(r.stages[stage].steady_state_allocations, 0, "{stage}");
    }
    let bridge = r.zenoh_bridge.as_ref().expect("the bridge's report");
    assert_eq!(bridge.listen[0], endpoint);
    assert_eq!(bridge.remote_input.limits_accepted, 0);
    // A status a second, over the run (its path and start-up).
    let seconds = trace(&dir.join("run")).len() as f64 / 1000.0;
    assert!(
        bridge.published["status"] as f64 >= seconds.floor() - 1.0,
        "{} statuses in a {seconds} s path",
        bridge.published["status"]
    );
    remote.close();

    let out = dir.join("run");
    let rows = trace(&out);
    let by_tick: BTreeMap<u64, &flowbound::trace::TraceRow> =
        rows.iter().map(|r| (r.tick, r)).collect();
    let got = got.lock().unwrap();
    // The default topics, at about 50 Hz over the run.
    let seconds = rows.len() as f64 / 1000.0;
    for topic in [
        "joint_state",
        "path_progress",
        "flow_diagnostics",
        "valve_command",
    ] {
        let n = got.get(topic).map(Vec::len).unwrap_or(0);
        assert!(
            n as f64 >= 40.0 * seconds,
            "{topic}: {n} messages in {seconds} s"
        );
    }
    // Each message is exactly the recording's: same decoding, same bits.
    let mut checked = 0;
    for bytes in &got["joint_state"] {
        let m: JointState = json::decode(bytes).unwrap();
        if let Some(row) = by_tick.get(&m.header.tick) {
            assert_eq!(m.q, row.q, "tick {}", m.header.tick);
            checked += 1;
        }
    }
    assert!(
        checked as f64 >= 20.0 * seconds,
        "{checked} joint states matched the trace in {seconds} s"
    );
    let last: PathProgress = json::decode(got["path_progress"].last().unwrap()).unwrap();
    assert_eq!(
        last.complete, 1,
        "the last progress published shows the path complete"
    );
    drop(got);
}

#[test]
fn a_remote_supply_limit_bounds_the_commanded_flow_from_the_next_period() {
    // Checked by what the recording says (the step records): other such
    // runs may share the host.
    let _paired = paired();
    // The short path commands the full 120 l/min through most of its 6.2 s.
    let reference = reference_rows(&short_path_config());
    const LIMIT_LPM: f64 = 60.0;
    const SEND_AT: u64 = 2000;
    // Lockstep: one thread runs the chain, reading the live limit each period.
    let run = Run::start_short("zenoh-limit", &["--deployment", "lockstep"]);
    let remote = run.client();
    let (got, _sub) = collect(&remote);
    wait_for(20.0, || newest_tick(&got).filter(|t| *t >= SEND_AT)).expect("the run reached 2 s");
    let sent_ns = flowbound_sys::clock::monotonic_ns();
    remote.send_limit(LIMIT_LPM, Some("test")).unwrap();
    let (r, dir) = run.finish();
    remote.close();
    let out = dir.join("run");
    assert_eq!(r.supply_limits, 1);
    assert_eq!(r.deployment, "lockstep");
    let bridge = r.zenoh_bridge.as_ref().expect("the bridge's report");
    assert_eq!(bridge.limits_forwarded, 1);
    assert_eq!(bridge.remote_input.limits_accepted, 1);
    // Where the recording shows the limit landed: the one limit forwarded,
    // and the first flow call that saw it (received: the lockstep thread
    // reads the live limit just before each period's chain, and the flow
    // stage's step record names the limit it was handed).
    let inputs = crate::common::recorded_inputs(&out);
    assert_eq!(inputs.supplies.len(), 1, "one limit forwarded");
    let limit = inputs.supplies[0];
    assert!(same(limit.limit_m3s * 60_000.0, LIMIT_LPM));
    let limit_ref = flowbound_messages::InputRef::of(&limit.header);
    let flow = inputs.steps_of("flow");
    let first_use = flow
        .iter()
        .position(|s| s.aux[1] == limit_ref)
        .expect("the flow stage used the limit");
    let used_at = flow[first_use].header.tick;
    // A live limit is read every period: in force from the period that
    // received it, in every call after, and in none before. Measured from
    // what the recording says was received, never from the limit's stamp:
    // a preempted bridge takes that stamp before it sends, and a stamp
    // says nothing of when the message could first be read.
    assert!(
        flow[..first_use].iter().all(|s| s.aux[1].is_none()),
        "no live limit before it"
    );
    assert!(
        flow[first_use..].iter().all(|s| s.aux[1] == limit_ref),
        "and used from then on"
    );
    // Causality, in the directions that hold whatever the host's timing:
    // the bridge forwarded it once it had seen the frame of its tick (so no
    // earlier period could read it), and stamped it before the call that
    // used it was recorded.
    assert!(
        used_at >= limit.header.tick,
        "used at tick {used_at}, before the frame of tick {} the bridge had seen",
        limit.header.tick
    );
    assert!(limit.header.published_ns < flow[first_use].header.published_ns);
    eprintln!(
        "remote send → bridge forward {:.0} µs, forwarded at the frame of tick {}, first used at tick {used_at}",
        (limit.header.published_ns as f64 - sent_ns as f64) / 1e3,
        limit.header.tick
    );
    let rows = trace(&out);
    // Before the limit the run is the offline simulation (up to a miss).
    let first_miss = r.first_missed_tick.map_or(used_at, |m| m.min(used_at));
    assert_equal_before(&rows, &reference, Some(first_miss));
    // The configured limit holds in every period before it ...
    for row in rows.iter().filter(|row| row.tick < used_at) {
        assert!(same(row.pump_limit_lpm, 120.0), "tick {}", row.tick);
    }
    // ... the new limit bounds every command from then on ...
    for row in rows.iter().filter(|row| row.tick >= used_at) {
        assert!(same(row.pump_limit_lpm, LIMIT_LPM), "tick {}", row.tick);
        assert!(
            row.flow_cmd_total_lpm <= LIMIT_LPM * (1.0 + 1e-9),
            "tick {}",
            row.tick
        );
    }
    // ... where the offline run commanded more: the limit did something.
    assert!(
        reference
            .iter()
            .any(|row| row.tick >= used_at && row.flow_cmd_total_lpm > 100.0)
    );
    crate::common::assert_resim_equal(&out);
}

#[test]
fn invalid_remote_input_is_counted_and_dropped_and_the_run_is_unaffected() {
    // Checked by the bridge's counts and what the recording says (the
    // simulation up to the first miss, resim): other such runs may
    // share the host.
    let _paired = paired();
    // The short path, whole (6.2 s): the bridge has counted the flood
    // within 2 s of its start (1.3 s on this 2-core machine, also beside
    // two CPU hogs).
    let reference = reference_rows(&short_path_config());
    let run = Run::start_short("zenoh-flood", &[]);
    let remote = run.client();
    let (got, _sub) = collect(&remote);
    // Flood a running loop (the flood itself costs CPU on these two cores:
    // from its start, timing may make the run miss deadlines).
    wait_for(20.0, || newest_tick(&got).filter(|t| *t >= 500)).expect("the run reached 0.5 s");
    // 10⁵ invalid messages of every kind, and a burst of 2000 valid limits
    // at the configured 120 l/min (they lower nothing) that the rate limit
    // must mostly drop.
    let invalid: [&[u8]; 10] = [
        b"",
        b"not json",
        b"{\"limit_lpm\": \"NaN\"}",
        b"{\"limit_lpm\": \"Infinity\"}",
        b"{\"limit_lpm\": -1}",
        b"{\"limit_lpm\": 120.001}",
        b"{\"limit_lpm\": 1e308}",
        b"{\"limit\": 60}",
        b"{\"limit_lpm\": 60, \"force\": true}",
        b"[60]",
    ];
    const INVALID: usize = 100_000;
    for i in 0..INVALID {
        remote
            .send_raw("supply_limit", invalid[i % invalid.len()])
            .unwrap();
    }
    const VALID: usize = 2000;
    for _ in 0..VALID {
        remote.send_limit(120.0, Some("flood")).unwrap();
    }
    // Malformed stop requests must not stop anything either.
    for _ in 0..100 {
        remote.send_raw("stop", b"please stop").unwrap();
    }
    let total = (INVALID + VALID + 100) as u64;
    let seen = wait_for(60.0, || {
        statuses(&got)
            .last()
            .filter(|s| s.remote_input.received() >= total)
            .cloned()
    });
    let (r, dir) = run.finish();
    remote.close();
    let counts = seen
        .expect("the bridge looked at every message")
        .remote_input;
    assert_eq!(counts.received(), total);
    assert_eq!(counts.stops_accepted, 0);
    assert_eq!(counts.malformed, 10_000 * 5 + 100, "{counts:?}");
    assert_eq!(counts.non_finite, 20_000, "{counts:?}");
    assert_eq!(counts.negative, 10_000, "{counts:?}");
    assert_eq!(counts.above_pump_limit, 20_000, "{counts:?}");
    assert!(
        counts.limits_accepted >= 10 && counts.limits_accepted < 200,
        "the rate limit (10/s) let through {}",
        counts.limits_accepted
    );
    assert_eq!(
        counts.limits_accepted + counts.rate_limited,
        VALID as u64,
        "{counts:?}"
    );
    // Only the accepted limits reached the stack, each at 120 l/min.
    assert_eq!(r.supply_limits, counts.limits_accepted);
    assert_eq!(
        r.zenoh_bridge
            .as_ref()
            .expect("the bridge's report")
            .remote_input,
        counts
    );
    assert!(r.stopped_by_signal.is_none() && r.remote_stop.is_none());
    assert!(r.completed);
    let rows = trace(&dir.join("run"));
    for row in &rows {
        assert!(same(row.pump_limit_lpm, 120.0), "tick {}", row.tick);
        assert!(row.flow_cmd_total_lpm <= 120.0 * (1.0 + 1e-9));
    }
    // The run is the simulation up to its first miss, and replays whole.
    let matched = assert_equal_before(&rows, &reference, r.first_missed_tick);
    eprintln!(
        "matched {matched} of {} rows of the offline simulation (first missed tick {:?})",
        reference.len(),
        r.first_missed_tick
    );
    crate::common::assert_resim_equal(&dir.join("run"));
}

#[test]
fn a_bridge_killed_mid_run_is_reported_and_the_loop_completes_its_path() {
    // Nothing here is timed: other such runs may share the host.
    let _paired = paired();
    // The threads deployment: the bridge is a process of its own whatever
    // the stages' deployment. The short path, whole.
    let run = Run::start_short("zenoh-kill", &["--deployment", "threads"]);
    let remote = run.client();
    let (got, _sub) = collect(&remote);
    let monitor = crate::common::flowbound()
        .args(["monitor", "--connect", &run.endpoint, "run"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(20.0, || newest_tick(&got).filter(|t| *t >= 1500)).expect("the run reached 1.5 s");
    let out = run.out();
    let pids = find_processes(&["stage zenoh-bridge", out.to_str().unwrap()]);
    assert_eq!(pids.len(), 1, "{pids:?}");
    // SAFETY: killing the bridge process found above.
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
    let m = monitor.wait_with_output().unwrap();
    assert_eq!(
        m.status.code(),
        Some(1),
        "the monitor reports the lost bridge: {}",
        String::from_utf8_lossy(&m.stderr)
    );
    assert!(String::from_utf8_lossy(&m.stderr).contains("went away"));
    let (r, dir) = run.finish();
    remote.close();
    assert!(r.completed, "the loop completed its path");
    assert!(r.failure.is_none(), "{:?}", r.failure);
    assert_eq!(r.deployment, "threads");
    let why = r.zenoh_bridge_failure.as_deref().unwrap();
    assert!(why.contains("signal 9"), "{why}");
    let rows = trace(&dir.join("run"));
    // The rows reach the end of the path (each row's `s` is its demand's,
    // one step short of the end on the last): 4 sides of 1 s, 4 rests of 0.2 s.
    assert!(rows.last().unwrap().s >= 4.8 - 0.01, "{:?}", rows.last());
    let last = statuses(&got);
    assert!(
        last.iter().all(|s| s.state == RunState::Running),
        "a killed bridge sent no last status"
    );
}

#[test]
fn bad_zenoh_settings_exit_2_naming_the_flag_or_key() {
    let dir = TempDir::new("zenoh-bad");
    let o = crate::common::run(&[
        "launch",
        "--out",
        dir.join("r").to_str().unwrap(),
        "--zenoh",
        "udp/127.0.0.1:7447",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--zenoh") && err.contains("udp/127.0.0.1:7447"),
        "{err}"
    );
    let config = dir.join("client.toml");
    std::fs::write(
        &config,
        crate::common::default_config_with("mode = \"peer\"", "mode = \"client\""),
    )
    .unwrap();
    let o = crate::common::run(&["check-config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("client.toml") && err.contains("zenoh.connect"),
        "{err}"
    );
    let o = crate::common::run(&["remote", "--run", "x", "limit", "NaN"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A remote operator station: a source it cannot stream, a bad stick
    // file, a bad rate, or a stick and a limit at once.
    let stick = dir.join("stick.csv");
    std::fs::write(&stick, "t_s,x,enable\n0,1.5,1\n").unwrap();
    let file = format!("file:{}", stick.display());
    for (args, says) in [
        (vec!["--operator", "keyboard"], "expected file:PATH"),
        (
            vec!["--operator", file.as_str()],
            "line 2: x 1.5 is outside",
        ),
        (
            vec!["--operator", "file:/nonexistent.csv"],
            "/nonexistent.csv",
        ),
        (
            vec!["--operator", file.as_str(), "--rate-hz", "0"],
            "--rate-hz",
        ),
        (vec!["--operator", file.as_str(), "stop"], "not with"),
        (vec![], "say what to send"),
    ] {
        let o = flowbound()
            .args(["remote", "--run", "x"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
    let o = crate::common::run(&[
        "monitor",
        "--connect",
        "tcp/127.0.0.1:1",
        "--wait",
        "1",
        "a/b",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A Zenoh peer reconnecting 50 times during a run (an operator station on
/// a flaky network): the bridge's file descriptors and threads do not grow
/// with the visits, and the run completes unharmed.
#[test]
fn a_peer_reconnecting_50_times_does_not_grow_the_bridge() {
    let _paired = crate::common::paired();
    let run = Run::start("zenoh-reconnect", &["--deployment", "lockstep"]);
    let first = run.client();
    first.close();
    let out = run.out();
    let pids = find_processes(&["stage zenoh-bridge", out.to_str().unwrap()]);
    assert_eq!(pids.len(), 1, "{pids:?}");
    let count = |d: &str| {
        std::fs::read_dir(format!("/proc/{}/{d}", pids[0]))
            .map(|r| r.count())
            .unwrap_or(0)
    };
    // The baseline after ten visits (what Zenoh keeps for a while after a
    // peer leaves is in it); then fifty more: a leak per connection would
    // show fifty times over, a lingering transport or two would not.
    for _ in 0..10 {
        run.client().close();
    }
    let before = (count("fd"), count("task"));
    assert!(before.0 > 0, "the bridge runs");
    for _ in 0..50 {
        run.client().close();
    }
    let settled = wait_for(10.0, || {
        let now = (count("fd"), count("task"));
        (now.0 <= before.0 + 2 && now.1 <= before.1 + 2).then_some(now)
    });
    let now = (count("fd"), count("task"));
    assert!(now.0 > 0, "the bridge still runs: the check saw it");
    assert!(
        settled.is_some(),
        "fds and threads after 50 more visits {now:?}, after 10 {before:?}"
    );
    let (r, _dir) = run.finish();
    assert!(r.completed, "the loop completed its path");
    assert!(
        r.zenoh_bridge_failure.is_none(),
        "{:?}",
        r.zenoh_bridge_failure
    );
}
