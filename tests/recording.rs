//! Recordings and the live view, with the real binaries: `run.mcap` of
//! `simulate` and of `launch` holds what their CSV files hold and rebuilds
//! their `summary.json` exactly; a cut or foreign file is reported as far as
//! it is readable and exits 2; a viewer of `launch --live` receives the boom
//! and the flows while a stalled viewer changes nothing in the loops; and
//! `replay` streams a recording to a viewer.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, TcpStream};
use std::process::Stdio;
use std::sync::mpsc;
use std::time::Duration;

use crate::common::{TempDir, assert_recording_matches, flowbound, launch_cmd, report, run, trace};
use serde_json::{Value, json};
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::{Message, WebSocket};

type Client = WebSocket<TcpStream>;

fn simulate(dir: &std::path::Path, mode: &str) {
    let o = run(&["simulate", "--mode", mode, "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn simulate_records_each_mode_and_report_rebuilds_its_summary() {
    // Offline: no stack runs, so no lock.
    let dir = TempDir::new("rec-sim");
    simulate(&dir.0, "both");
    for mode in ["scaled", "unscaled"] {
        assert_recording_matches(&dir.join(mode));
    }
}

#[test]
fn a_cut_or_foreign_recording_is_reported_as_far_as_readable_and_exits_2() {
    let dir = TempDir::new("rec-cut");
    simulate(&dir.0, "scaled");
    let full: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("scaled").join("summary.json")).unwrap(),
    )
    .unwrap();
    let bytes = std::fs::read(dir.join("scaled").join("run.mcap")).unwrap();
    let cut_dir = dir.join("cut");
    std::fs::create_dir_all(&cut_dir).unwrap();
    let cut = cut_dir.join("run.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let o = run(&["report", cut.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(cut.to_str().unwrap()), "names the file: {err}");
    assert!(err.contains("unreadable from byte"), "says where: {err}");
    let partial: Value =
        serde_json::from_str(&std::fs::read_to_string(cut_dir.join("summary.json")).unwrap())
            .expect("what was readable is still reported");
    let (n, total) = (
        partial["cycles"].as_u64().unwrap(),
        full["cycles"].as_u64().unwrap(),
    );
    assert!(n > total / 4 && n < total, "{n} of {total} cycles");
    assert!(cut_dir.join("flow.png").exists());

    let foreign = dir.join("trace.mcap");
    std::fs::copy(dir.join("scaled").join("trace.csv"), &foreign).unwrap();
    let o = run(&["report", foreign.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("not an MCAP file") && err.contains("trace.mcap"),
        "{err}"
    );
}

/// Reads the child's stderr on a thread; returns the `ws://` address it
/// announces and a receiver of the remaining lines.
fn announced_address(child: &mut std::process::Child) -> (SocketAddr, mpsc::Receiver<String>) {
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("the address is announced");
        if let Some(rest) = line.split("ws://").nth(1) {
            let addr = rest.split_whitespace().next().unwrap();
            return (addr.parse().expect("an address"), rx);
        }
    }
}

/// A Foxglove WebSocket viewer: connected, greeted, channels by topic.
fn viewer(addr: SocketAddr) -> (Client, BTreeMap<String, u64>) {
    let mut request = format!("ws://{addr}/").into_client_request().unwrap();
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static("foxglove.websocket.v1"),
    );
    let stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    let (mut client, response) = tungstenite::client(request, stream).unwrap();
    assert_eq!(
        response.headers()["Sec-WebSocket-Protocol"],
        "foxglove.websocket.v1"
    );
    let mut channels = BTreeMap::new();
    while channels.is_empty() {
        if let Message::Text(t) = client.read().unwrap() {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["op"] == "advertise" {
                for c in v["channels"].as_array().unwrap() {
                    assert!(!c["schema"].as_str().unwrap().is_empty(), "{c}");
                    channels.insert(
                        c["topic"].as_str().unwrap().to_string(),
                        c["id"].as_u64().unwrap(),
                    );
                }
            }
        }
    }
    (client, channels)
}

fn subscribe(client: &mut Client, channels: &BTreeMap<String, u64>, topics: &[&str]) {
    let subs: Vec<Value> = topics
        .iter()
        .enumerate()
        .map(|(i, t)| json!({"id": i, "channelId": channels[*t]}))
        .collect();
    client
        .send(Message::text(
            json!({"op": "subscribe", "subscriptions": subs}).to_string(),
        ))
        .unwrap();
}

/// Reads binary message frames until `enough` says so: (subscription,
/// payload bytes).
fn receive(client: &mut Client, mut enough: impl FnMut(u32, &[u8]) -> bool) {
    loop {
        match client.read() {
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 0x01, "message data opcode");
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                if enough(sub, &b[13..]) {
                    return;
                }
            }
            Ok(_) => {}
            Err(e) => panic!("the viewer's connection failed: {e}"),
        }
    }
}

#[test]
fn a_live_viewer_sees_the_boom_and_the_flows_and_a_stalled_one_changes_nothing() {
    // Checked by what the recording says (the simulation up to the first
    // miss, resim): other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("rec-live");
    // The short path, whole: the viewers see a run from its start to its end.
    let config = crate::common::short_path_file(&dir);
    let reference = crate::common::reference_rows(&crate::common::short_path_config());
    let matched = live_launch(&dir.join("launch"), &config, &reference);
    eprintln!("{matched} rows before the first miss");
}

/// One `launch --live` with a stalled viewer and a reading one; returns the
/// rows that equal the simulation's before the first missed deadline.
fn live_launch(
    out: &std::path::Path,
    config: &std::path::Path,
    reference: &[flowbound::trace::TraceRow],
) -> usize {
    let mut child = launch_cmd(
        out,
        &[
            "--live",
            "127.0.0.1:0",
            "--config",
            config.to_str().unwrap(),
        ],
    )
    .stderr(Stdio::piped())
    .stdout(Stdio::null())
    .spawn()
    .unwrap();
    let (addr, _lines) = announced_address(&mut child);
    assert!(addr.ip().is_loopback());
    // A viewer that subscribes to everything and never reads again.
    let (mut stalled, channels) = viewer(addr);
    let all: Vec<&str> = channels.keys().map(String::as_str).collect();
    subscribe(&mut stalled, &channels, &all);
    let (mut client, channels) = viewer(addr);
    subscribe(&mut client, &channels, &["/boom", "/flow_diagnostics"]);
    let (mut scenes, mut flows) = (0, 0);
    receive(&mut client, |sub, b| {
        let v: Value = serde_json::from_slice(b).expect("the live view is JSON");
        if sub == 0 {
            assert!(v["entities"].as_array().unwrap().len() >= 3, "{v}");
            scenes += 1;
        } else {
            assert!(
                v["flow_cmd_total_lpm"].as_f64().unwrap()
                    <= v["pump_limit_lpm"].as_f64().unwrap() + 1e-9
            );
            flows += 1;
        }
        scenes >= 20 && flows >= 20
    });
    drop(client);
    let status = child.wait().unwrap();
    assert!(status.success());
    drop(stalled);
    let r = report(out);
    assert!(r.completed);
    assert_eq!(r.recorder_dropped["files"], 0);
    assert_eq!(r.recorder_dropped["mcap"], 0);
    assert_recording_matches(out);
    // The loops ran as without viewers: the simulation's trace, up to the
    // first missed deadline.
    let rows = trace(out);
    let matched = crate::common::assert_matches_simulation(&rows, reference, &r);
    // And the whole run, misses or not, replays bit for bit.
    crate::common::assert_resim_equal(out);
    matched
}

#[test]
fn replay_streams_a_recording_to_a_viewer() {
    // Offline: a recording to a viewer, no stack.
    let dir = TempDir::new("rec-replay");
    simulate(&dir.0, "scaled");
    let file = dir.join("scaled").join("run.mcap");
    let mut child = flowbound()
        .args([
            "replay",
            file.to_str().unwrap(),
            "--live",
            "127.0.0.1:0",
            "--speed",
            "20",
        ])
        .stderr(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let (addr, _lines) = announced_address(&mut child);
    let (mut client, channels) = viewer(addr);
    subscribe(&mut client, &channels, &["/boom", "/joint_state"]);
    let (mut scenes, mut states, mut last_tick) = (0, 0, None::<u64>);
    // The recording's topics replay as they were recorded: protobuf, with
    // the schema advertised (the scene stays JSON).
    receive(&mut client, |sub, b| {
        if sub == 0 {
            let _: Value = serde_json::from_slice(b).expect("the scene is JSON");
            scenes += 1;
        } else {
            use flowbound_record::proto::ProtoMessage as _;
            let tick = flowbound_messages::JointState::decode(b)
                .expect("a protobuf joint state")
                .header
                .tick;
            assert!(last_tick.is_none_or(|t| tick > t), "in order");
            last_tick = Some(tick);
            states += 1;
        }
        scenes >= 50 && states >= 200
    });
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("replayed"));
}

/// A 5 MB tmpfs, unmounted when dropped (also when a test panics).
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(at: std::path::PathBuf) -> SmallDisk {
        std::fs::create_dir_all(&at).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=5m", "tmpfs"])
            .arg(&at)
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "mounting a 5 MB tmpfs failed (needs root, as CI runs)");
        SmallDisk(at)
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

/// `--out` on a 5 MB disk: the recording stops at `[record] reserve_mb`
/// (4 MB) free, closed and valid, with an event; the run's report and
/// histograms are all written; the run goes on to its end (exit 0), or,
/// with `on_full = "stop_run"`, stops safely and exits 1.
#[test]
#[cfg_attr(
    not(any(flowbound_ci, flowbound_root_mount)),
    ignore = "needs root (mount -t tmpfs); runs always under CI=true"
)]
fn a_full_disk_stops_the_recording_not_the_loop_and_the_report_is_written() {
    // Checked by what the run reported and recorded: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("disk-full");
    let disk = SmallDisk::mount(dir.join("disk"));
    let out = disk.0.join("run");
    let o = launch_cmd(&out, &["--deployment", "lockstep", "--duration", "5"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("recording stopped"), "{stderr}");
    let r = report(&out);
    let stopped = r
        .recording_stopped
        .as_ref()
        .expect("the report says it stopped");
    assert!(
        stopped.reason.contains("free on the run's disk"),
        "{stopped:?}"
    );
    assert_eq!(stopped.on_full, "stop_recording");
    assert!(stopped.bytes > 0 && stopped.after_s < 5.0, "{stopped:?}");
    assert!(r.failure.is_none(), "{:?}", r.failure);
    // The loop went on, a second and more past the recording's stop (which
    // is counted from the launch's start, before the warm-up and the path).
    assert!(
        r.cycles as f64 * 1e-3 > stopped.after_s + 1.0,
        "{} cycles, stopped after {} s",
        r.cycles,
        stopped.after_s
    );
    // Every stage's report and histograms, and the run's, were written.
    for stage in ["plant", "sensing", "ik", "flow", "valve"] {
        assert!(r.stages.contains_key(stage), "stage-{stage}.json");
    }
    assert!(!r.histograms.is_empty());
    let hlogs = std::fs::read_dir(&out)
        .unwrap()
        .filter(|e| {
            let p = e.as_ref().unwrap().path();
            p.extension().is_some_and(|x| x == "hlog") && p.metadata().unwrap().len() > 0
        })
        .count();
    // Lockstep: the loop's lateness, end to end, and the chain's compute.
    assert!(hlogs >= 3, "{hlogs} histogram logs");
    // What was recorded is a valid MCAP, with the event in it.
    let rec = flowbound_record::mcap_in::read(&out.join("run.mcap")).unwrap();
    assert!(rec.complete && rec.damage.is_none(), "{:?}", rec.damage);
    assert!(
        rec.topic("/events")
            .any(|m| String::from_utf8_lossy(&m.data).contains("recording stopped")),
        "the event is in the recording"
    );
    assert!(run(&["report", out.to_str().unwrap()]).status.success());

    // `on_full = "stop_run"`: the run stops, safely, exit 1.
    let config = dir.join("stop_run.toml");
    std::fs::write(
        &config,
        crate::common::default_config_with(
            "on_full = \"stop_recording\"",
            "on_full = \"stop_run\"",
        ),
    )
    .unwrap();
    let out = disk.0.join("run2");
    std::fs::remove_dir_all(disk.0.join("run")).unwrap();
    let o = launch_cmd(
        &out,
        &[
            "--deployment",
            "lockstep",
            "--duration",
            "5",
            "--config",
            config.to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let r = report(&out);
    assert_eq!(r.recording_stopped.as_ref().unwrap().on_full, "stop_run");
    assert!(
        r.failure.as_deref().unwrap_or("").contains("stop_run"),
        "{:?}",
        r.failure
    );
    assert!(r.cycles < 5000, "stopped early: {} cycles", r.cycles);
    assert!(
        r.stages["valve"].final_safe_output,
        "valves neutral at the stop"
    );
}

/// The launcher's open file descriptors and threads.
fn fds_and_threads(pid: u32) -> (usize, usize) {
    let count = |d: &str| {
        std::fs::read_dir(format!("/proc/{pid}/{d}"))
            .unwrap()
            .count()
    };
    (count("fd"), count("task"))
}

/// 50 Foxglove viewers connecting, subscribing, reading and leaving one
/// after another during a run: the launcher ends with the file
/// descriptors and threads it had before them, and the run is unharmed
/// (its recording says what the host did: `resim` equal).
#[test]
fn viewers_that_come_and_go_leave_nothing_behind() {
    let _paired = crate::common::paired();
    let dir = TempDir::new("rec-viewers");
    let out = dir.join("run");
    let mut child = launch_cmd(
        &out,
        &[
            "--live",
            "127.0.0.1:0",
            "--deployment",
            "lockstep",
            "--duration",
            "8",
        ],
    )
    .stderr(Stdio::piped())
    .stdout(Stdio::null())
    .spawn()
    .unwrap();
    let (addr, _lines) = announced_address(&mut child);
    crate::common::wait_until_recorded(&out, 200);
    // A first viewer, come and gone, so the server's own lazy set-up is
    // in the baseline.
    let (mut first, channels) = viewer(addr);
    subscribe(&mut first, &channels, &["/boom"]);
    receive(&mut first, |_, _| true);
    drop(first);
    std::thread::sleep(Duration::from_millis(200));
    let before = fds_and_threads(child.id());
    for _ in 0..50 {
        let (mut v, channels) = viewer(addr);
        subscribe(&mut v, &channels, &["/boom", "/flow_diagnostics"]);
        let mut got = 0;
        receive(&mut v, |_, _| {
            got += 1;
            got >= 3
        });
        let _ = v.close(None);
        let _ = v.flush();
    }
    // The server notices each close within its next write or read.
    // A runtime may also retire idle threads: no more than before.
    let back = crate::common::wait_for(5.0, || {
        let now = fds_and_threads(child.id());
        (now.0 <= before.0 && now.1 <= before.1).then_some(now)
    });
    let now = fds_and_threads(child.id());
    assert!(
        back.is_some(),
        "fds and threads back to {before:?}, now {now:?}"
    );
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success());
    let r = report(&out);
    assert_eq!(r.shm_left, 0);
    crate::common::assert_resim_equal(&out);
}

/// A run longer than its recording's bound with `[record] keep =
/// "latest"`: the recording goes on in segments, the oldest are deleted so
/// the bulk files stay at `max_mb`; the run is not stopped, `report`
/// rebuilds from what is left, and resim replays what is left from its
/// first keyframe, every digest equal — and from a later one (`--from`),
/// and through another configuration (naming the first decision that
/// differs); a time past the last keyframe is refused (exit 2).
#[test]
fn a_ring_of_segments_keeps_the_latest_max_mb_and_replays_from_a_keyframe() {
    let _paired = crate::common::paired();
    let dir = TempDir::new("ring");
    let config = dir.join("ring.toml");
    let text = crate::common::short_path_config();
    for key in [
        "max_mb = 1024.0",
        "segment_mb = 128.0",
        "viewer_hz = 10.0",
        "keyframe_s = 10.0",
    ] {
        assert!(text.contains(key), "{key}");
    }
    // The short path unscaled ends after 4.8 s, and the CSV files with it
    // (3.1 MB: `csv_mb` lets them); the recording goes on past it, 56 kB a
    // second with the viewers' outputs at 100 Hz: from about 9 s on, the
    // oldest of its 0.1 MB segments go, and the last 0.5 MB (9 s) are kept.
    let ring = text
        .replacen("max_mb = 1024.0", "max_mb = 3.6\ncsv_mb = 3.6", 1)
        .replacen("segment_mb = 128.0", "segment_mb = 0.1", 1)
        .replacen("viewer_hz = 10.0", "viewer_hz = 100.0", 1)
        .replacen("keyframe_s = 10.0", "keyframe_s = 1.0", 1);
    std::fs::write(&config, &ring).unwrap();
    let out = dir.join("run");
    let o = launch_cmd(
        &out,
        &[
            "--unscaled",
            "--deployment",
            "lockstep",
            "--duration",
            "14",
            "--config",
            config.to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert!(r.recording_stopped.is_none(), "{:?}", r.recording_stopped);
    let segments = flowbound_record::mcap_in::numbered_segments(&out);
    assert!(segments.len() >= 2, "{segments:?}");
    assert!(segments[0].0 > 1, "run.mcap was dropped: {segments:?}");
    let bulk: u64 = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap())
        .filter(|e| {
            let n = e.file_name().into_string().unwrap();
            n.ends_with(".mcap") || n.ends_with(".csv")
        })
        .map(|e| e.metadata().unwrap().len())
        .sum();
    // At most the bound and the segment being written when it was checked.
    assert!(bulk <= 3_750_000, "{bulk} bytes");
    // Each segment left is a whole file.
    for (_, p) in &segments {
        let rec = flowbound_record::mcap_in::read(p).unwrap();
        assert!(rec.complete, "{}", p.display());
    }
    let all = flowbound_record::mcap_in::read_run(&out).unwrap();
    assert_eq!(all.missing_segments, segments[0].0 - 1);
    // The trace is the path's (the CSV files end with it).
    let rows = trace(&out).len();
    assert!(rows > 4_500, "{rows} rows");
    let o = run(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // What is left replays from its first keyframe after the first whole
    // second, every stage and the plant equal.
    let table = crate::common::assert_resim_equal(&out);
    assert!(
        table.contains("a second into what the ring left"),
        "{table}"
    );
    let first_kept = all
        .topic(flowbound_record::raw::KEYFRAME_TOPIC)
        .map(|m| {
            <flowbound_messages::Keyframe as flowbound_messages::Raw>::from_bytes(&m.data)
                .unwrap()
                .header
                .tick
        })
        .min()
        .unwrap();
    let replayed_from = |t: &str| -> u64 {
        let at = t.find("the first at tick ").expect("a start tick") + 18;
        t[at..]
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let from = replayed_from(&table);
    assert!(
        from >= first_kept && from <= first_kept + 2_000,
        "{from} {first_kept}: {table}"
    );
    for stage in ["plant", "sensing", "ik", "flow", "valve"] {
        let line = table.lines().find(|l| l.starts_with(stage)).unwrap();
        let steps: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!(steps > 2_000, "{stage} replayed {steps} calls: {table}");
    }
    // From a later keyframe.
    let later = format!("{}", (from + 3_000) as f64 / 1000.0);
    let o = run(&["resim", out.to_str().unwrap(), "--from", &later]);
    let t = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{t}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(replayed_from(&t) >= from + 3_000, "{t}");
    // Past the last keyframe: refused, naming what there is.
    let o = run(&["resim", out.to_str().unwrap(), "--from", "1h"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no keyframe of") && err.contains("keyframe(s) of it"),
        "{err}"
    );
    let o = run(&["resim", out.to_str().unwrap(), "--from", "soon"]);
    assert_eq!(o.status.code(), Some(2));
    // Another configuration: the same decisions, the first departure named
    // (the flow stage's, whose pump limit changed: the boom holds still
    // past the path's end, but the limit is in every diagnostics), the
    // stages before it equal.
    let what_if = dir.join("what-if.toml");
    assert!(ring.contains("limit_lpm = 120.0"));
    std::fs::write(
        &what_if,
        ring.replacen("limit_lpm = 120.0", "limit_lpm = 100.0", 1),
    )
    .unwrap();
    let o = run(&[
        "resim",
        out.to_str().unwrap(),
        "--config",
        what_if.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let t = String::from_utf8_lossy(&o.stdout);
    let flow = t.lines().find(|l| l.starts_with("flow")).unwrap();
    assert!(flow.contains("flow_diagnostics.pump_limit_m3s"), "{t}");
    for stage in ["sensing", "ik"] {
        let line = t.lines().find(|l| l.starts_with(stage)).unwrap();
        assert!(line.ends_with(" -"), "{t}");
    }
}

/// `[record] encoding = "json"`: the complete cycles as JSON and the raw
/// channels; the recording matches the CSV files, `report` rebuilds the
/// summary exactly, and resim replays it bit for bit.
#[test]
fn a_json_recording_matches_its_csv_files_and_replays() {
    let _paired = crate::common::paired();
    let dir = TempDir::new("json-rec");
    let config = dir.join("json.toml");
    std::fs::write(
        &config,
        crate::common::default_config_with("encoding = \"protobuf\"", "encoding = \"json\""),
    )
    .unwrap();
    let out = dir.join("run");
    let o = launch_cmd(
        &out,
        &[
            "--deployment",
            "lockstep",
            "--duration",
            "3",
            "--config",
            config.to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec = flowbound_record::mcap_in::read(&out.join("run.mcap")).unwrap();
    assert!(rec.channel_id("/raw/step_record").is_some());
    assert!(
        rec.channel_id(flowbound_record::proto::CYCLE_TOPIC)
            .is_none()
    );
    assert_recording_matches(&out);
    crate::common::assert_resim_equal(&out);
}

/// A ring that dropped the run's start with the path's end in it (a shift
/// of holding the end): `report` rebuilds the latest cycles it kept, rather
/// than the one cycle after the completion (found by the 60-minute soak,
/// whose `report` drew no TCP speed from one row and exited 2).
#[test]
fn report_reads_a_ring_that_dropped_the_path_end() {
    use flowbound_record::channels::{Record, RunMeta};
    use flowbound_record::config::Encoding;
    use flowbound_record::mcap_out::McapRecorder;
    let out = TempDir::new("ring-end");
    let config = flowbound_model::config::Config::embedded_default();
    let meta = RunMeta {
        source: "launch".into(),
        mode: "scaled".into(),
        deployment: "processes".into(),
        config_toml: flowbound_model::config::DEFAULT_TOML.into(),
        plant: "sim".into(),
        outputs: "all".into(),
    };
    let mut rec = McapRecorder::create_segmented(
        &out.join("run.mcap"),
        &config.boom(),
        &meta,
        Encoding::Protobuf,
        Some(400_000),
    )
    .unwrap();
    let write = |rec: &mut McapRecorder, c: &flowbound_record::channels::Cycle| {
        for m in c.messages() {
            rec.write(&Record::Raw(m)).unwrap();
        }
        rec.write(&Record::Cycle(Box::new(*c))).unwrap();
    };
    let mut last = None;
    flowbound::simulate::run_with(&config, flowbound_flow::Mode::Scaled, &mut |c| {
        write(&mut rec, c);
        last = Some(*c);
    })
    .unwrap();
    // The end held for 12 000 cycles more, each one tick on.
    let end = last.unwrap();
    let path_end_segments = rec.segment_paths().len();
    for k in 1..=12_000u64 {
        let mut c = end;
        for h in c.headers_mut() {
            h.tick += k;
            h.seq += k;
            h.published_ns += k * 1_000_000;
            h.source_frame_ns += k * 1_000_000;
        }
        write(&mut rec, &c);
    }
    let segments = rec.segment_paths();
    rec.finish().unwrap();
    // The ring went past the path's end.
    assert!(segments.len() > path_end_segments + 1, "{segments:?}");
    for p in &segments[..path_end_segments] {
        std::fs::remove_file(p).unwrap();
    }
    let rebuilt = flowbound::recording::rebuild(&out.0).unwrap();
    assert!(rebuilt.completed);
    assert!(rebuilt.rows.len() > 1000, "{} rows", rebuilt.rows.len());
    let o = run(&["report", out.0.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
