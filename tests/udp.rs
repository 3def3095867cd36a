//! The UDP hardware-in-the-loop bridge with the real binaries: the whole loop
//! through `flowbound machine-sim` over loopback and across two network
//! namespaces, and what happens when the link drops.

use flowbound_rundir::LaunchReport;
use std::process::{Child, Stdio};

use crate::common::{TempDir, flowbound, report, serial, shm_left};
use flowbound::trace::parse_csv;

fn machine_sim(bind: &str, peer: &str, duration: &str) -> Child {
    flowbound()
        .args([
            "machine-sim",
            "--bind",
            bind,
            "--peer",
            peer,
            "--duration",
            duration,
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("machine-sim starts")
}

/// `flowbound launch --plant udp` with the bridge on `bind`, sending to `peer`.
fn udp_launch(bind: &str, peer: &str) -> std::process::Command {
    let mut cmd = flowbound();
    cmd.args([
        "launch",
        "--quiet",
        "--plant",
        "udp",
        "--udp-bind",
        bind,
        "--udp-peer",
        peer,
    ]);
    cmd
}

fn stop(mut child: Child) {
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
}

/// The plant's I/O counters from `report.json`.
fn io_counters(r: &LaunchReport) -> Vec<(String, u64)> {
    r.stages["plant"].io_counters.clone()
}

fn get(io: &[(String, u64)], key: &str) -> u64 {
    io.iter()
        .find(|(n, _)| n == key)
        .map(|(_, v)| *v)
        .unwrap_or_else(|| panic!("no counter {key}"))
}

fn check_completed_run(out: &std::path::Path) -> LaunchReport {
    let r = report(out);
    assert!(r.completed, "{r:?}");
    assert_eq!(r.shm_left, 0);
    assert!(shm_left(&r.prefix).is_empty());
    let rows = parse_csv(&std::fs::read_to_string(out.join("trace.csv")).unwrap()).unwrap();
    assert!(rows.len() > 15_000, "{} rows", rows.len());
    for row in &rows {
        assert!(
            row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9),
            "flow bound at tick {}",
            row.tick
        );
    }
    let io = io_counters(&r);
    assert!(get(&io, "udp_accepted") > 15_000, "{io:?}");
    assert_eq!(
        r.stages["plant"].steady_state_allocations, 0,
        "the bridge loop allocated"
    );
    assert!(r.histograms["udp_round_trip"].count > 1000);
    assert!(r.histograms["udp_interarrival_jitter"].count > 1000);
    // The controller half replays from the frames the bridge published.
    let table = crate::common::assert_resim_equal(out);
    assert!(
        table.contains("plant udp") && table.contains("not replayed"),
        "{table}"
    );
    r
}

#[test]
fn whole_loop_through_machine_sim_over_loopback() {
    // Checked by resim, the flow bound and counts: one other such run may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("udp-lo");
    let out = dir.join("run");
    let sim = machine_sim("127.0.0.1:7301", "127.0.0.1:7300", "120");
    let o = udp_launch("127.0.0.1:7300", "127.0.0.1:7301")
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    stop(sim);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_completed_run(&out);
}

#[test]
fn link_drop_goes_neutral_and_recovers() {
    let _serial = serial();
    let dir = TempDir::new("udp-drop");
    let out = dir.join("run");
    let sim = machine_sim("127.0.0.1:7311", "127.0.0.1:7310", "120");
    let launch = udp_launch("127.0.0.1:7310", "127.0.0.1:7311")
        .args(["--duration", "6", "--out", out.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Long enough before the drop for its valid commands to show.
    crate::common::wait_until_recorded(&out, 1500);
    stop(sim);
    // The outage itself: a second without the machine.
    std::thread::sleep(std::time::Duration::from_secs(1));
    let sim = machine_sim("127.0.0.1:7311", "127.0.0.1:7310", "120");
    let o = launch.wait_with_output().unwrap();
    stop(sim);
    // The link dropping is not a stage dying: the run goes on and ends normally.
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_eq!(r.shm_left, 0);
    let io = io_counters(&r);
    assert!(
        get(&io, "invalid_frames") >= 100,
        "frames went out invalid while the link was down: {io:?}"
    );
    assert!(
        get(&io, "neutral_commands_sent") >= 100,
        "the bridge kept sending neutral: {io:?}"
    );
    // Valve commands: valid, then neutral during the drop, then valid again.
    let text = std::fs::read_to_string(out.join("valve_commands.csv")).unwrap();
    let valid: Vec<bool> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(3) == Some("1"))
        .collect();
    // The longest run of neutral commands is the drop (about a second).
    let (mut best, mut best_end, mut run) = (0usize, 0usize, 0usize);
    for (i, v) in valid.iter().enumerate() {
        run = if *v { 0 } else { run + 1 };
        if run > best {
            (best, best_end) = (run, i);
        }
    }
    assert!(
        best >= 300,
        "neutral for the drop: longest neutral run {best}"
    );
    assert!(
        valid[..best_end + 1 - best].iter().filter(|v| **v).count() > 500,
        "valid before the drop"
    );
    assert!(
        valid[best_end..].iter().any(|v| *v),
        "valid commands once the machine is back"
    );
}

/// Runs `cmd` as root in the shell, returning whether it succeeded.
fn sh(cmd: &str) -> bool {
    std::process::Command::new("sh")
        .arg("-c")
        .arg(cmd)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
#[cfg_attr(
    not(any(flowbound_ci, flowbound_root_netns)),
    ignore = "needs root and iproute2 (ip netns, veth); runs always under CI=true"
)]
fn whole_loop_across_two_network_namespaces() {
    // Checked by resim, the flow bound and counts: one other such run may share the host.
    let _paired = crate::common::paired();
    let ns = format!("fbtest{}", std::process::id());
    let (veth_a, veth_b) = (
        format!("fba{}", std::process::id() % 100000),
        format!("fbb{}", std::process::id() % 100000),
    );
    let setup = [
        format!("ip netns add {ns}"),
        format!("ip link add {veth_a} type veth peer name {veth_b}"),
        format!("ip link set {veth_b} netns {ns}"),
        format!("ip addr add 10.213.0.1/24 dev {veth_a}"),
        format!("ip link set {veth_a} up"),
        format!("ip netns exec {ns} ip addr add 10.213.0.2/24 dev {veth_b}"),
        format!("ip netns exec {ns} ip link set {veth_b} up"),
        format!("ip netns exec {ns} ip link set lo up"),
    ];
    let cleanup = || {
        sh(&format!("ip link del {veth_a}"));
        sh(&format!("ip netns del {ns}"));
    };
    if !setup.iter().all(|c| sh(c)) {
        cleanup();
        panic!(
            "network namespaces are not available here (`ip netns add` / veth failed; needs root and iproute2)"
        );
    }
    let dir = TempDir::new("udp-netns");
    let out = dir.join("run");
    let sim = std::process::Command::new("ip")
        .args([
            "netns",
            "exec",
            &ns,
            env!("CARGO_BIN_EXE_flowbound"),
            "machine-sim",
        ])
        .args([
            "--bind",
            "10.213.0.2:7301",
            "--peer",
            "10.213.0.1:7300",
            "--duration",
            "120",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let o = udp_launch("10.213.0.1:7300", "10.213.0.2:7301")
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    stop(sim);
    cleanup();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_completed_run(&out);
}

#[test]
fn junk_datagrams_are_counted_and_dropped_during_a_run() {
    use rand::{Rng, SeedableRng};
    let _serial = serial();
    let dir = TempDir::new("udp-junk");
    let out = dir.join("run");
    let sim = machine_sim("127.0.0.1:7321", "127.0.0.1:7320", "120");
    let launch = udp_launch("127.0.0.1:7320", "127.0.0.1:7321")
        .args(["--duration", "5", "--out", out.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    crate::common::wait_until_recorded(&out, 1000);
    // Random bytes, and valid-looking datagrams cut, grown or with bits flipped.
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut template = [0u8; flowbound_bridges::udp_wire::SENSOR_LEN];
    flowbound_bridges::SensorDatagram::default().encode(&mut template);
    let sent = 20_000;
    for i in 0..sent {
        let mut bytes: Vec<u8> = match i % 3 {
            0 => (0..rng.random_range(0..200))
                .map(|_| rng.random())
                .collect(),
            1 => template[..rng.random_range(0..template.len())].to_vec(),
            _ => {
                let mut b = template.to_vec();
                let k = rng.random_range(0..b.len());
                b[k] ^= 1 << rng.random_range(0..8);
                b
            }
        };
        if i % 7 == 0 {
            bytes.extend_from_slice(&[0u8; 9]);
        }
        let _ = socket.send_to(&bytes, "127.0.0.1:7320");
        if i % 50 == 0 {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
    let o = launch.wait_with_output().unwrap();
    stop(sim);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    let io = io_counters(&r);
    let dropped = get(&io, "udp_dropped");
    let by_reason: u64 = [
        "udp_too_short",
        "udp_too_long",
        "udp_bad_magic",
        "udp_bad_version",
        "udp_bad_checksum",
        "udp_non_finite",
        "udp_out_of_range",
        "udp_stale",
    ]
    .iter()
    .map(|k| get(&io, k))
    .sum();
    assert_eq!(dropped, by_reason, "the drop counters add up: {io:?}");
    assert!(
        dropped >= sent as u64 * 9 / 10,
        "junk was dropped, not accepted: {dropped} of {sent}"
    );
    // Nothing invalid went on: the valves saw only finite commands in range.
    let text = std::fs::read_to_string(out.join("valve_commands.csv")).unwrap();
    for line in text.lines().skip(1) {
        for v in line.split(',').skip(4) {
            let x: f64 = v.parse().unwrap();
            assert!(x.is_finite() && x.abs() <= 1.0);
        }
    }
    let rows = parse_csv(&std::fs::read_to_string(out.join("trace.csv")).unwrap()).unwrap();
    assert!(rows.len() > 3000);
    assert!(
        rows.iter()
            .all(|r| r.q.iter().chain(&r.tcp).all(|v| v.is_finite()))
    );
}
