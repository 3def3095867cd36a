//! Operator mode (boom-tip control) in the real stack, in every
//! deployment, driven by a stick file: checked from what each run
//! recorded, so it holds on a loaded host. The tool moves the way the
//! stick pushed, only slower where the flow bound binds; no valve and not
//! the pump exceed their limits; nothing moves without the enable, nor
//! after a release or once the input is older than the timeout; a joint
//! pushed into its limit stops at it; and resim replays each run bit for
//! bit from the recorded operator demands. A remote operator station over
//! Zenoh (`flowbound remote --operator`) drives the tip and turns the tool,
//! and its loss stops the boom within the timeout.

use flowbound::trace::TraceRow;
use flowbound_model::Config;
use flowbound_model::units::m3s_to_lpm;
use glam::DVec3;

use crate::common::{
    TempDir, assert_clean, assert_resim_equal, default_config_with, events, flowbound,
    paired_launches, report, run_at_once, trace,
};

/// The stick: enabled at 0.3 s; out along x, then diagonally, then up
/// along z at full speed long enough to reach the lift's limit (the pump
/// bound slows the lift to some 0.3 m/s); released at 10 s; pushed without
/// the enable; the enable pressed with the stick still pushed (no motion:
/// not centred); centred; the file ends at 11.5 s (the timeout then stops
/// it).
const STICK: &str = "t_s,x,y,z,tool,enable
0.0,0,0,0,0,0
0.3,0,0,0,0,1
0.5,1,0,0,0,1
1.5,0.7,0.7,0,0,1
2.3,0,0,1,0,1
10.0,0,0,0,0,0
10.5,1,0,0,0,0
11.0,1,0,0,0,1
11.3,0,0,0,0,1
11.5,0,0,0,0,1
";

/// The `[operator]` section of the tests: the stick above, z at up to
/// 0.5 m/s.
const OPERATOR: &str =
    "\n[operator]\nsource = \"file\"\nfile = \"stick.csv\"\n[operator.axes.z]\nmax_speed = 0.5\n";

/// The X88 under `[operator]`.
fn operator_config(dir: &TempDir) -> std::path::PathBuf {
    std::fs::write(dir.join("stick.csv"), STICK).unwrap();
    let text = default_config_with("mode = \"pointwise\"", "mode = \"pointwise\"") + OPERATOR;
    let cfg = dir.join("operator.toml");
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// The tool velocity the commanded joint velocities give (the chain's
/// Jacobian at the row's measured pose).
fn commanded_tip_velocity(config: &Config, row: &TraceRow) -> DVec3 {
    let jac = config.boom().chain.jacobian(&row.q);
    let v = |r: usize| (0..8).map(|c| jac[(r, c)] * row.qd_cmd[c]).sum::<f64>();
    DVec3::new(v(0), v(1), v(2))
}

#[test]
fn a_stick_file_drives_the_boom_within_the_flow_bound_in_every_deployment() {
    // Checked from the recordings only.
    let _paired = paired_launches(3);
    let dir = TempDir::new("operator");
    let cfg = operator_config(&dir);
    let runs = run_at_once(
        3,
        ["processes", "threads", "lockstep"].map(|deployment| {
            let (cfg, out) = (&cfg, dir.join(deployment));
            move || {
                let o = flowbound()
                    .args(["launch", "--quiet", "--deployment", deployment])
                    .args(["--duration", "12.5", "--config"])
                    .args([cfg.as_os_str(), "--out".as_ref(), out.as_os_str()])
                    .output()
                    .unwrap();
                (deployment, out, o)
            }
        }),
    );
    let config = Config::embedded_default();
    for (deployment, out, o) in runs {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{deployment}: {err}");
        let r = report(&out);
        assert_clean(&r);
        assert_eq!(r.deployment, deployment);
        // The stick read and shaped each period without allocating.
        for (stage, s) in &r.stages {
            assert_eq!(s.steady_state_allocations, 0, "{deployment}/{stage}");
        }
        let rows = trace(&out);
        assert_operator_run(&config, deployment, &rows);
        assert_pushed_into_a_limit_stops_there(&config, deployment, &rows);
        let ev = events(&out).join("\n");
        for why in [
            "enable released",
            "stick not centred",
            "input older than the timeout",
        ] {
            assert!(ev.contains(why), "{deployment}: no event says {why:?}");
        }
        assert!(ev.contains("operator drives"), "{deployment}");
        let table = assert_resim_equal(&out);
        assert!(table.contains("ik"), "{table}");
    }
}

/// The pump and every valve side within its limit, no joint past its
/// range (the slow-down stops it short), on `row`.
fn assert_limits_kept(config: &Config, at: &str, row: &TraceRow) {
    let boom = config.boom();
    assert!(
        row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9),
        "{at}"
    );
    for k in 0..boom.joint_count {
        let flow = row.flow_req_lpm[k] * row.s_dot;
        let limit = if flow >= 0.0 {
            boom.valve_a_limit_m3s[k]
        } else {
            boom.valve_b_limit_m3s[k]
        };
        assert!(
            flow.abs() <= m3s_to_lpm(limit) * (1.0 + 1e-9),
            "{at}: joint {k}"
        );
        assert!(
            row.q[k] >= boom.q_min[k] - 1e-3 && row.q[k] <= boom.q_max[k] + 1e-3,
            "{at}: q{k}"
        );
    }
}

/// What one run's trace says: the limits, the direction, the deadman, the
/// timeout and the joint limit.
fn assert_operator_run(config: &Config, deployment: &str, rows: &[TraceRow]) {
    assert!(rows.len() > 12_000, "{deployment}: {} rows", rows.len());
    let mut driven = 0;
    for row in rows {
        let at = format!("{deployment} tick {}", row.tick);
        assert_limits_kept(config, &at, row);
        let op = DVec3::from_array(row.op_velocity.expect("operator columns"));
        if !row.op_enable {
            // Nothing moves without the enable and a fresh input.
            assert_eq!(op, DVec3::ZERO, "{at}");
            assert!(
                row.qd_cmd.iter().all(|&v| v == 0.0),
                "{at}: {:?}",
                row.qd_cmd
            );
            continue;
        }
        let cmd = commanded_tip_velocity(config, row);
        if op.length() > 0.02 && cmd.length() > 1e-4 && row.state_valid {
            // The way the stick pushed, only slower.
            let cos = cmd.dot(op) / (cmd.length() * op.length());
            assert!(cos > 1.0 - 1e-6, "{at}: cos {cos}, {cmd} for {op}");
            assert!(cmd.length() <= op.length() * (1.0 + 1e-6), "{at}");
            driven += 1;
        }
    }
    assert!(driven > 3_000, "{deployment}: {driven} rows driven");
    let t = |s: f64| rows.iter().find(|r| r.t_s >= s).unwrap();
    // Before the enable, after the release (pushed, then not centred),
    // after the timeout: no motion asked.
    for s in [0.1, 10.2, 10.7, 11.1, 12.0] {
        assert!(!t(s).op_enable, "{deployment} at {s} s");
    }
    // Driving: out along x at 0.3 m/s after the ramp; up along z.
    assert!((t(1.2).op_velocity.unwrap()[0] - 0.3).abs() < 1e-9);
    // What the tip did (measured, over windows of steady demand, past the
    // spools' lag): the way the stick pushed, and no faster.
    for (a, b) in [(1.0, 1.4), (1.8, 2.2), (3.5, 4.5), (5.0, 6.0)] {
        let moved = DVec3::from_array(t(b).tcp) - DVec3::from_array(t(a).tcp);
        let op = DVec3::from_array(t(b).op_velocity.unwrap());
        let cos = moved.dot(op) / (moved.length() * op.length());
        assert!(
            cos > 0.99,
            "{deployment} {a}–{b} s: moved {moved} for {op}, cos {cos}"
        );
        let speed = moved.length() / (b - a);
        assert!(
            speed <= op.length() * 1.05,
            "{deployment} {a}–{b} s: {speed} m/s for {op}"
        );
    }
    assert!(
        t(11.4).op_enable,
        "{deployment}: centred again, driving until the timeout"
    );
}

/// Pushed up for 7.7 s (the X88: the lift is out of range long before):
/// some joint is at its limit at 9.9 s, and the motion has come to a stop
/// there.
fn assert_pushed_into_a_limit_stops_there(config: &Config, deployment: &str, rows: &[TraceRow]) {
    let boom = config.boom();
    let n = boom.joint_count;
    let t = |s: f64| rows.iter().find(|r| r.t_s >= s).unwrap();
    let end = t(9.9);
    let room = (0..n)
        .map(|k| (boom.q_max[k] - end.q[k]).min(end.q[k] - boom.q_min[k]))
        .fold(f64::INFINITY, f64::min);
    assert!(
        room < 0.02,
        "{deployment}: {room} rad from the nearest limit at 9.9 s"
    );
    let speed = commanded_tip_velocity(config, end).length();
    assert!(
        speed < 0.05,
        "{deployment}: still commanded {speed} m/s at the limit"
    );
}

/// `--operator keyboard`: the launcher forwards its stdin (a pipe here, a
/// raw-mode terminal for a person) to the clock; a held `w` drives the tip
/// out along +x, and when the key stops coming the motion stops (the hold,
/// then the timeout); space stops it at once. Checked from the recording:
/// the keys' timing is the host's, what came of them is in the trace.
#[test]
fn held_keys_drive_the_tip_and_stop_when_they_stop() {
    use std::io::Write;
    let _paired = paired_launches(1);
    let dir = TempDir::new("operator-keys");
    let out = dir.join("run");
    let mut child = flowbound()
        .args([
            "launch",
            "--quiet",
            "--operator",
            "keyboard",
            "--duration",
            "4",
        ])
        .args(["--out", out.to_str().unwrap()])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    crate::common::wait_until_recorded(&out, 100);
    let mut keys = child.stdin.take().unwrap();
    for _ in 0..30 {
        keys.write_all(b"w").unwrap();
        std::thread::sleep(std::time::Duration::from_millis(25));
    }
    std::thread::sleep(std::time::Duration::from_millis(1200));
    keys.write_all(b"d").unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    keys.write_all(b" ").unwrap();
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!out.join("operator-keys").exists(), "the FIFO is removed");
    let r = report(&out);
    assert_eq!(r.stages["plant"].steady_state_allocations, 0);
    let config = Config::embedded_default();
    let rows = trace(&out);
    let driven: Vec<&TraceRow> = rows.iter().filter(|r| r.op_enable).collect();
    assert!(driven.len() > 500, "{} rows driven", driven.len());
    for row in &rows {
        let op = DVec3::from_array(row.op_velocity.expect("operator columns"));
        if !row.op_enable {
            assert!(row.qd_cmd.iter().all(|&v| v == 0.0), "tick {}", row.tick);
            continue;
        }
        // `w` is +x only, `d` is −y only: never both, never anything else.
        assert!(
            op.z == 0.0 && (op.x >= 0.0 && op.y <= 0.0) && op.x * op.y == 0.0,
            "{op}"
        );
        let cmd = commanded_tip_velocity(&config, row);
        if op.length() > 0.02 && cmd.length() > 1e-4 && row.state_valid {
            assert!(cmd.dot(op) / (cmd.length() * op.length()) > 1.0 - 1e-6);
        }
    }
    assert!(driven.iter().any(|r| r.op_velocity.unwrap()[0] > 0.1));
    assert!(!rows.last().unwrap().op_enable, "stopped at the end");
    let ev = events(&out).join("\n");
    assert!(ev.contains("operator drives"), "{ev}");
    assert!(
        ev.contains("input older than the timeout"),
        "the hold ran out"
    );
    assert!(ev.contains("enable released"), "space");
    assert_resim_equal(&out);
}

/// The other shipped machines under the same stick, from their own files:
/// the limits, the direction, the deadman and the timeout, as for the X88
/// (their joints are not pushed to a limit by it).
#[test]
fn a_stick_file_drives_every_shipped_machine_within_its_limits() {
    let _paired = paired_launches(2);
    let dir = TempDir::new("operator-machines");
    std::fs::write(dir.join("stick.csv"), STICK).unwrap();
    let root = env!("CARGO_MANIFEST_DIR");
    let runs = run_at_once(
        2,
        ["excavator", "patu"].map(|machine| {
            let path = dir.join(&format!("{machine}.toml"));
            let text = std::fs::read_to_string(format!("{root}/config/{machine}.toml")).unwrap();
            std::fs::write(&path, text + OPERATOR).unwrap();
            let out = dir.join(machine);
            move || {
                let o = flowbound()
                    .args(["launch", "--quiet", "--duration", "12.5", "--config"])
                    .args([path.as_os_str(), "--out".as_ref(), out.as_os_str()])
                    .output()
                    .unwrap();
                (machine, out, o)
            }
        }),
    );
    for (machine, out, o) in runs {
        assert!(
            o.status.success(),
            "{machine}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let config =
            Config::from_file(&std::path::Path::new(root).join(format!("config/{machine}.toml")))
                .unwrap();
        assert_operator_run(&config, machine, &trace(&out));
        assert_clean(&report(&out));
        assert_resim_equal(&out);
    }
}

/// `text` without its section `[name]` (up to the next section).
fn without_section(text: &str, name: &str) -> String {
    let head = format!("\n[{name}]\n");
    let start = 1 + text.find(&head).expect("the section");
    let end = text[start + 1..]
        .find("\n[")
        .map_or(text.len(), |e| start + 2 + e);
    format!("{}{}", &text[..start], &text[end..])
}

/// The remote station's stick: the enable held from its start, the stick
/// centred, then out along x at full deflection and the tool at half (the
/// X88's tilt turns, the tip held to x), centred for 60 ms every
/// 2 s (so a stall of the host long enough to time the input out re-arms
/// at the next centring instead of ending the test's motion), to 30 s: the
/// station is killed long before.
fn station_stick() -> String {
    let mut text = String::from("t_s,x,y,z,tool,enable\n0.0,0,0,0,0,1\n0.3,1,0,0,0.5,1\n");
    for k in 1..15 {
        let t = 2.0 * f64::from(k);
        text += &format!("{t},0,0,0,0,1\n{:.2},1,0,0,0.5,1\n", t + 0.06);
    }
    text + "30.0,1,0,0,0.5,1\n"
}

/// `[operator] source = "zenoh"`: a remote operator station (`flowbound
/// remote --operator file:…`, the real binary, a process of its own)
/// streams a stick to the run's bridge at 50 Hz and drives the tip out
/// along x; the station is killed mid-motion, and from the recording: the
/// demand is zero at most `timeout_ms` + one period after the last sample
/// that arrived, the boom stops, the events say why; the pump and valve
/// limits hold on every row; resim replays the run bit for bit. The
/// station's samples came only through the bridge's guard, which counted
/// each (its report).
#[test]
fn a_remote_station_drives_the_tip_and_its_loss_stops_the_boom() {
    use std::io::BufRead;
    let _paired = paired_launches(1);
    let dir = TempDir::new("operator-zenoh");
    let stick = dir.join("station.csv");
    std::fs::write(&stick, station_stick()).unwrap();
    const TIMEOUT_MS: u64 = 200;
    // No `[trajectory]`: operator mode needs none, the boom starts at home.
    let text = without_section(flowbound_model::config::DEFAULT_TOML, "trajectory")
        + &format!("\n[operator]\nsource = \"zenoh\"\ntimeout_ms = {TIMEOUT_MS}\n");
    let cfg = dir.join("station.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = dir.join("run");
    let endpoint = crate::common::free_endpoint();
    let launch = crate::common::launch_cmd(
        &out,
        &["--config", cfg.to_str().unwrap(), "--duration", "9"],
    )
    .args(["--zenoh-listen", &endpoint])
    .stdout(std::process::Stdio::null())
    .stderr(std::process::Stdio::piped())
    .spawn()
    .unwrap();
    let mut station = flowbound()
        .args(["remote", "--run", "run", "--connect", &endpoint])
        .args(["--operator", &format!("file:{}", stick.display())])
        .args(["--rate-hz", "50"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The station says when it has found the bridge and streams.
    let mut line = String::new();
    std::io::BufReader::new(station.stderr.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.contains("streaming"), "the station: {line}");
    // Two seconds of driving from when the path runs: under load the
    // stack's warm-up may end after the station has begun to stream.
    crate::common::wait_until_recorded(&out, 500);
    std::thread::sleep(std::time::Duration::from_millis(2000));
    // The station lost: no goodbye, no release.
    station.kill().unwrap();
    let killed_ns = flowbound_sys::clock::monotonic_ns();
    station.wait().unwrap();
    let o = launch.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_clean(&r);
    assert_eq!(r.stages["plant"].steady_state_allocations, 0);
    let bridge = r.zenoh_bridge.as_ref().expect("the bridge's report");
    assert!(bridge.sticks_forwarded > 50, "{bridge:?}");
    assert_eq!(bridge.remote_input.sticks_accepted, bridge.sticks_forwarded);
    assert_eq!(bridge.remote_input.rejected(), 0, "{bridge:?}");

    let config = Config::embedded_default();
    let dt_s = config.boom().dt_s;
    let rows = trace(&out);
    let ops: Vec<_> = crate::common::recorded_inputs(&out)
        .operators
        .into_iter()
        .filter(|m| !m.header.is_warmup())
        .collect();
    // In tick order (a host stall may skip periods: their ticks are gone).
    assert!(ops.windows(2).all(|w| w[1].header.tick > w[0].header.tick));
    eprintln!(
        "operator demands: {} over ticks {}..={}",
        ops.len(),
        ops[0].header.tick,
        ops.last().unwrap().header.tick
    );
    // Driven: out along x, only slower, within every limit.
    let mut driven = 0;
    for row in &rows {
        let at = format!("tick {}", row.tick);
        assert_limits_kept(&config, &at, row);
        let op = DVec3::from_array(row.op_velocity.expect("operator columns"));
        if !row.op_enable {
            assert_eq!(op, DVec3::ZERO, "{at}");
            assert!(row.qd_cmd.iter().all(|&v| v == 0.0), "{at}");
            continue;
        }
        assert!(op.x >= 0.0 && op.y == 0.0 && op.z == 0.0, "{at}: {op}");
        let cmd = commanded_tip_velocity(&config, row);
        if op.length() > 0.02 && cmd.length() > 1e-4 && row.state_valid {
            let cos = cmd.dot(op) / (cmd.length() * op.length());
            assert!(cos > 1.0 - 1e-6, "{at}: cos {cos}, {cmd} for {op}");
            assert!(cmd.length() <= op.length() * (1.0 + 1e-6), "{at}");
            driven += 1;
        }
    }
    eprintln!("{driven} rows driven");
    assert!(driven > 1000, "{driven} rows driven");
    // The loss: the last stop is the timeout's, mid-motion.
    let stop = ops
        .iter()
        .rposition(|m| m.gate == 4)
        .and_then(|i| ops[..=i].iter().rposition(|m| m.gate != 4).map(|j| j + 1))
        .expect("the input timed out");
    let before = &ops[stop - 1];
    assert_eq!(before.gate, 0, "moving until the loss: {before:?}");
    assert!(before.velocity[0] > 0.05, "mid-motion: {before:?}");
    // The last sample that arrived, and how soon after it the demand was
    // zero: more than the timeout (a timeout, not a release), at most the
    // timeout and one period.
    let last = ops[..stop]
        .iter()
        .rposition(|m| m.input_age_s == 0.0)
        .expect("samples arrived");
    let periods = ops[stop].header.tick - ops[last].header.tick;
    let timeout_periods = (TIMEOUT_MS as f64 * 1e-3 / dt_s).round() as u64;
    assert!(
        periods > timeout_periods && periods <= timeout_periods + 1,
        "stopped {periods} periods after the last sample (timeout {timeout_periods})"
    );
    // That last sample was the killed station's: none came after, and the
    // clock took it in no later than a second after the kill.
    assert!(
        ops[stop..]
            .iter()
            .all(|m| m.input_age_s > 0.0 && m.gate == 4)
    );
    assert!(ops[stop..].iter().all(|m| m.velocity == [0.0; 4]));
    let taken_ns = ops[last].header.published_ns;
    eprintln!(
        "station: {} samples forwarded; last taken at tick {} ({:.0} ms after the kill), stopped at tick {} ({periods} periods later)",
        bridge.sticks_forwarded,
        ops[last].header.tick,
        (taken_ns as f64 - killed_ns as f64) * 1e-6,
        ops[stop].header.tick
    );
    assert!(
        taken_ns < killed_ns + 1_000_000_000,
        "the last sample taken {} ms after the kill",
        (taken_ns as f64 - killed_ns as f64) * 1e-6
    );
    // The boom stops: nothing commanded from the stop on, and the tip at
    // rest once the spools have closed.
    let stop_tick = ops[stop].header.tick;
    let at_stop = rows.iter().position(|r| r.tick == stop_tick).unwrap();
    assert!(
        rows[at_stop..]
            .iter()
            .all(|r| r.qd_cmd.iter().all(|&v| v == 0.0))
    );
    let settled = &rows[at_stop + 300..];
    let drift = DVec3::from_array(settled.last().unwrap().tcp) - DVec3::from_array(settled[0].tcp);
    assert!(
        drift.length() < 0.005,
        "the tip moved {drift} after the stop"
    );
    // From its home pose (no path: the start is home).
    let q0 = &rows[0].q[..config.boom().joint_count];
    let home = &config.boom().q_home[..q0.len()];
    assert!(
        q0.iter().zip(home).all(|(q, h)| (q - h).abs() < 0.01),
        "started at {q0:?}, home {home:?}"
    );
    let moved = DVec3::from_array(rows[at_stop].tcp) - DVec3::from_array(rows[0].tcp);
    // The tool axis turned the tool joint (the tilt), up, while the tip
    // went where the stick pushed it (above: parallel on every row).
    let tool = config.boom().joint_count - 1;
    let turned = rows[at_stop].q[tool] - rows[0].q[tool];
    assert!(turned > 0.1, "the tool joint turned {turned} rad");
    eprintln!("the tip moved {moved} m, the tool joint turned {turned:.3} rad");
    assert!(
        moved.x > 0.1 && moved.x / moved.length() > 0.99,
        "the tip went out along x: {moved}"
    );
    let ev = events(&out).join("\n");
    assert!(ev.contains("operator drives"), "{ev}");
    assert!(
        ev.contains(&format!(
            "operator stopped at tick {stop_tick}: input older than the timeout"
        )),
        "{ev}"
    );
    assert_resim_equal(&out);
}

/// A shift in operator mode has no path end, so its CSV files would grow
/// for the whole run and fill `[record] max_mb` with text, and the
/// recording would stop with the shift's latest minutes lost. They end at
/// `csv_mb` instead (a warning says so), and the recording's ring goes on
/// turning: the run's last seconds are kept and replay bit for bit from
/// the first keyframe left.
#[test]
fn an_operator_shift_ends_its_csv_files_and_keeps_its_recording_ring_turning() {
    let _paired = crate::common::paired();
    let dir = TempDir::new("op-ring");
    let cfg = operator_config(&dir);
    let text = std::fs::read_to_string(&cfg).unwrap();
    // The CSV files grow 0.65 MB a second; the recording 56 kB a second
    // with the viewers' outputs at 100 Hz. So at 1 MB the CSV files end
    // (about 1.5 s in), and from about 6 s on the oldest of the
    // recording's 0.1 MB segments go, the latest 0.3 MB kept.
    let ring = text
        .replacen("max_mb = 1024.0", "max_mb = 1.3\ncsv_mb = 1.0", 1)
        .replacen("segment_mb = 128.0", "segment_mb = 0.1", 1)
        .replacen("viewer_hz = 10.0", "viewer_hz = 100.0", 1)
        .replacen("keyframe_s = 10.0", "keyframe_s = 1.0", 1);
    assert_ne!(ring, text);
    std::fs::write(&cfg, &ring).unwrap();
    let out = dir.join("run");
    let o = crate::common::launch(
        &out,
        &[
            "--deployment",
            "lockstep",
            "--duration",
            "12",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("the CSV files reached [record] csv_mb = 1")
            && stderr.contains("the recording goes on"),
        "{stderr}"
    );
    let r = report(&out);
    assert!(r.recording_stopped.is_none(), "{:?}", r.recording_stopped);
    let size = |name: &str| std::fs::metadata(out.join(name)).map_or(0, |m| m.len());
    let csv = size("trace.csv") + size("valve_commands.csv") + size("supply_limits.csv");
    // The bound and the line that reached it.
    assert!((1_000_000..1_001_000).contains(&csv), "{csv} bytes of CSV");
    // Whole rows, from the start of the run.
    let rows = trace(&out);
    assert!(
        rows.len() > 1_000 && rows[0].tick == 0,
        "{} rows",
        rows.len()
    );
    // The ring turned: run.mcap and more are gone, the rest whole.
    let segments = flowbound_record::mcap_in::numbered_segments(&out);
    assert!(segments.len() >= 2 && segments[0].0 > 2, "{segments:?}");
    for (_, p) in &segments {
        assert!(
            flowbound_record::mcap_in::read(p).unwrap().complete,
            "{}",
            p.display()
        );
    }
    // `report` rebuilds from what is left, and the ring holds the run's
    // last seconds, replayed from its first keyframe.
    let o = flowbound()
        .args(["report", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = assert_resim_equal(&out);
    assert!(
        table.contains("a second into what the ring left"),
        "{table}"
    );
}
