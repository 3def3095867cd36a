//! The UDP hardware-in-the-loop bridge with the real binaries: the whole loop
//! through `flowbound machine-sim` over loopback and across two network
//! namespaces, and what happens when the link drops or loses, delays,
//! reorders and duplicates datagrams.

use flowbound_rundir::LaunchReport;
use std::process::{Child, Stdio};

use crate::common::{TempDir, flowbound, report, shm_left, short_path_file};
use flowbound::trace::parse_csv;

fn machine_sim(bind: &str, peer: &str, duration: &str) -> Child {
    machine_sim_with(bind, peer, duration, &[])
}

/// [`machine_sim`] with more arguments (`--config FILE`).
fn machine_sim_with(bind: &str, peer: &str, duration: &str, extra: &[&str]) -> Child {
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
        .args(extra)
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

/// The whole loop ran the short path (`common::short_path_config`, 6.2 s) to
/// its end: most of its periods traced, every row within the flow bound,
/// the bridge's counters and histograms filled, no allocation in its loop,
/// and the controller half replays equal.
fn check_completed_run(out: &std::path::Path) -> LaunchReport {
    let r = report(out);
    assert!(r.completed, "{r:?}");
    assert_eq!(r.shm_left, 0);
    assert!(shm_left(&r.prefix).is_empty());
    let rows = parse_csv(&std::fs::read_to_string(out.join("trace.csv")).unwrap()).unwrap();
    assert!(rows.len() > 4_000, "{} rows", rows.len());
    for row in &rows {
        assert!(
            row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9),
            "flow bound at tick {}",
            row.tick
        );
    }
    let io = io_counters(&r);
    assert!(get(&io, "udp_accepted") > 4_000, "{io:?}");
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
    // Checked by resim, the flow bound and counts: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("udp-lo");
    let out = dir.join("run");
    let config = short_path_file(&dir);
    let config = config.to_str().unwrap();
    let sim = machine_sim_with(
        "127.0.0.1:7301",
        "127.0.0.1:7300",
        "120",
        &["--config", config],
    );
    let o = udp_launch("127.0.0.1:7300", "127.0.0.1:7301")
        .args(["--config", config, "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    stop(sim);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_completed_run(&out);
}

/// Starts `cmd` (a launch) and returns once it said on stderr that it waits
/// for the machine (or fails the test after two minutes): the child, and
/// its whole stderr once it ends.
fn launch_until_it_waits(
    mut cmd: std::process::Command,
    what: &str,
) -> (Child, std::thread::JoinHandle<String>) {
    use std::io::BufRead;
    let mut launch = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = launch.stderr.take().unwrap();
    let lines = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if line.contains("waiting for the machine") {
                let _ = tx.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    if rx
        .recv_timeout(std::time::Duration::from_secs(120))
        .is_err()
    {
        stop(launch);
        panic!("{what}: no notice of the wait: {}", lines.join().unwrap());
    }
    (launch, lines)
}

/// No machine at all, and the launch stopped (SIGINT) while it waits: it
/// says the path never started and exits 1, every stage stopped and its
/// shared memory gone; `report` on the folder says the same, not a table
/// of -inf peaks.
#[test]
fn a_launch_stopped_while_it_waits_for_the_machine_says_the_path_never_started() {
    let _paired = crate::common::paired();
    let dir = TempDir::new("udp-no-machine");
    let out = dir.join("run");
    let mut cmd = udp_launch("127.0.0.1:7344", "127.0.0.1:7345");
    cmd.args(["--duration", "5", "--out", out.to_str().unwrap()]);
    let (mut launch, lines) = launch_until_it_waits(cmd, "no machine");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(launch.id() as i32, libc::SIGINT) };
    let status = launch.wait().unwrap();
    let stderr = lines.join().unwrap();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("the path never started"), "{stderr}");
    assert!(!stderr.contains("cannot"), "{stderr}");
    let r = report(&out);
    assert_eq!((r.cycles, r.trace_rows, r.shm_left), (0, 0, 0), "{r:?}");
    assert!(shm_left(&r.prefix).is_empty());
    let o = crate::common::run(&["report", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("the path never started"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A machine that powers up after the stack: the clock says it waits, keeps
/// the valves neutral meanwhile, and starts the path at the machine's first
/// valid data, in the processes and the lockstep deployment alike. The run
/// then completes as one whose machine was there first (before, frame 0
/// went out invalid and the stack waited for good).
#[test]
fn a_machine_that_comes_up_after_the_stack_starts_the_path() {
    // Checked by the run's own report and resim: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("udp-late-machine");
    let config = short_path_file(&dir);
    let config = config.to_str().unwrap();
    for (deployment, bind, peer) in [
        ("processes", "127.0.0.1:7340", "127.0.0.1:7341"),
        ("lockstep", "127.0.0.1:7342", "127.0.0.1:7343"),
    ] {
        let out = dir.join(deployment);
        let mut cmd = udp_launch(bind, peer);
        cmd.args(["--deployment", deployment, "--config", config])
            .args(["--out", out.to_str().unwrap()]);
        // The machine comes once the stack has said it waits for it.
        let (mut launch, lines) = launch_until_it_waits(cmd, deployment);
        let sim = machine_sim_with(peer, bind, "120", &["--config", config]);
        let ended = crate::common::wait_for(180.0, || launch.try_wait().unwrap());
        let status = match ended {
            Some(s) => s,
            None => {
                stop(launch);
                stop(sim);
                panic!(
                    "{deployment}: the path did not start: {}",
                    lines.join().unwrap()
                );
            }
        };
        stop(sim);
        let stderr = lines.join().unwrap();
        assert!(status.success(), "{deployment}: {stderr}");
        assert!(
            stderr.contains("the machine answered after"),
            "{deployment}: {stderr}"
        );
        let r = check_completed_run(&out);
        assert_eq!(r.deployment, deployment);
        // Frame 0 is the machine's data, not the wait's.
        let rows = crate::common::trace(&out);
        assert_eq!(rows[0].tick, 0);
        assert!(rows[0].state_valid, "{deployment}: {:?}", rows[0]);
    }
}

#[test]
fn link_drop_goes_neutral_and_recovers() {
    // Checked in recorded commands and the bridge's counts, with a second's
    // outage: other such runs may share the host.
    let _paired = crate::common::paired();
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
    // Checked by resim, the flow bound and counts: other such runs may share the host.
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
    let config = short_path_file(&dir);
    let config = config.to_str().unwrap();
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
            "--config",
            config,
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let o = udp_launch("10.213.0.1:7300", "10.213.0.2:7301")
        .args(["--config", config, "--out", out.to_str().unwrap()])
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
    // Checked by the bridge's counts: other such runs may share the host.
    let _paired = crate::common::paired();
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
    let mut buf = [0u8; flowbound_bridges::udp_wire::SENSOR_MAX_LEN];
    let machine = flowbound_bridges::udp_wire::WireMachine::of(
        &flowbound_model::Config::embedded_default().boom(),
    );
    let n = flowbound_bridges::SensorDatagram {
        machine,
        ..Default::default()
    }
    .encode(&mut buf);
    let template = &buf[..n];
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

/// What a [`Relay`] does to the datagrams it forwards. `tc netem` would do
/// this on a veth pair; this kernel has no `sch_netem`, so a userspace relay
/// on loopback stands in for it.
#[derive(Clone, Copy)]
struct Impairment {
    /// Dropped at random.
    loss: f64,
    /// Sent twice.
    duplicate: f64,
    /// Held back and sent after the next one.
    reorder: f64,
    /// Delayed by `delay`.
    delayed: f64,
    delay: std::time::Duration,
    /// Every datagram dropped from number `.0` (counted from the first, 0)
    /// for `.1` datagrams: an outage of so many sensor periods. Counted, not
    /// timed: a relay thread the host holds up reads late, and a window in
    /// its own time would drop what happened to be read in it.
    outage: (u64, u64),
}

/// What a relay did, by kind.
#[derive(Debug, Default, Clone, Copy)]
struct RelayStats {
    forwarded: u64,
    lost: u64,
    duplicated: u64,
    reordered: u64,
    delayed: u64,
    outage_dropped: u64,
    /// How long the peer went without a datagram across the outage: from
    /// the relay's last send before the outage's first drop to its first
    /// send after the outage's last (what the peer lived through, however
    /// late the relay ran).
    outage_gap: Option<std::time::Duration>,
}

/// A UDP relay from `listen` to `to`, impairing as told (seeded, so a run
/// is repeatable), until `stop`.
fn relay(
    listen: &str,
    to: &str,
    imp: Impairment,
    seed: u64,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<RelayStats> {
    use rand::{Rng, SeedableRng};
    use std::time::Instant;
    let socket = std::net::UdpSocket::bind(listen).unwrap();
    socket
        .set_read_timeout(Some(std::time::Duration::from_micros(200)))
        .unwrap();
    let to: std::net::SocketAddr = to.parse().unwrap();
    std::thread::spawn(move || {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut s = RelayStats::default();
        let mut held: Option<Vec<u8>> = None;
        let mut later: Vec<(Instant, Vec<u8>)> = Vec::new();
        let mut buf = [0u8; 2048];
        let mut received = 0u64;
        // Every send to the peer, timed for the outage's gap: (the last
        // send, the last before the outage, whether the outage is over).
        let mut timing = (None::<Instant>, None::<Instant>, false);
        let send = |d: &[u8],
                    s: &mut RelayStats,
                    timing: &mut (Option<Instant>, Option<Instant>, bool)| {
            let _ = socket.send_to(d, to);
            let now = Instant::now();
            timing.0 = Some(now);
            if let (Some(from), true, None) = (timing.1, timing.2, s.outage_gap) {
                s.outage_gap = Some(now - from);
            }
        };
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let now = Instant::now();
            while let Some(k) = later.iter().position(|(at, _)| *at <= now) {
                let (_, d) = later.swap_remove(k);
                send(&d, &mut s, &mut timing);
            }
            let Ok(n) = socket.recv(&mut buf) else {
                continue;
            };
            let d = buf[..n].to_vec();
            let k = received;
            received += 1;
            if k >= imp.outage.0 && k < imp.outage.0 + imp.outage.1 {
                s.outage_dropped += 1;
                if k == imp.outage.0 {
                    timing.1 = timing.0;
                }
                timing.2 = k + 1 == imp.outage.0 + imp.outage.1;
                continue;
            }
            let roll: f64 = rng.random();
            if roll < imp.loss {
                s.lost += 1;
                continue;
            }
            s.forwarded += 1;
            if roll < imp.loss + imp.duplicate {
                s.duplicated += 1;
                send(&d, &mut s, &mut timing);
                send(&d, &mut s, &mut timing);
            } else if roll < imp.loss + imp.duplicate + imp.reorder && held.is_none() {
                s.reordered += 1;
                held = Some(d);
                continue;
            } else if roll < imp.loss + imp.duplicate + imp.reorder + imp.delayed {
                s.delayed += 1;
                later.push((now + imp.delay, d));
            } else {
                send(&d, &mut s, &mut timing);
            }
            if let Some(h) = held.take() {
                send(&h, &mut s, &mut timing);
            }
        }
        s
    })
}

/// The link as real ones are: 1 % loss, 2 % duplicated, 2 % reordered, 20 %
/// delayed 5 ms, both ways, and an outage of 200 datagrams (200 ms). The bridge counts each
/// kind, applies nothing out of order (a late datagram is dropped, never
/// used), goes neutral within `[udp] timeout_periods` of the outage and
/// resumes after it.
#[test]
fn link_faults_are_counted_never_applied_out_of_order_and_an_outage_goes_neutral() {
    // Checked by the bridge's counts against the relays', the outage by
    // what the bridge went without: other such runs may share the host.
    let _paired = crate::common::paired();
    let dir = TempDir::new("udp-link-faults");
    let out = dir.join("run");
    let imp = Impairment {
        loss: 0.01,
        duplicate: 0.02,
        reorder: 0.02,
        delayed: 0.2,
        delay: std::time::Duration::from_millis(5),
        // 200 sensor periods from the 3000th datagram (3 s into the run).
        outage: (3000, 200),
    };
    let halt = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // machine-sim → 7331 → bridge at 7330; bridge → 7333 → machine-sim at 7332.
    let sensors = relay("127.0.0.1:7331", "127.0.0.1:7330", imp, 1, halt.clone());
    let commands = relay("127.0.0.1:7333", "127.0.0.1:7332", imp, 2, halt.clone());
    let sim = machine_sim("127.0.0.1:7332", "127.0.0.1:7331", "120");
    let o = udp_launch("127.0.0.1:7330", "127.0.0.1:7333")
        .args(["--duration", "6", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    stop(sim);
    halt.store(true, std::sync::atomic::Ordering::Relaxed);
    let (sensors, commands) = (sensors.join().unwrap(), commands.join().unwrap());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_eq!(r.shm_left, 0);
    let io = io_counters(&r);
    let msg = format!("bridge {io:?}\nsensor path {sensors:?}\ncommand path {commands:?}");
    // Every duplicate the relay sent on the sensor path is counted (a
    // duplicate of the datagram just accepted), none is applied twice.
    assert!(get(&io, "udp_duplicate") >= 1, "{msg}");
    assert!(get(&io, "udp_duplicate") <= sensors.duplicated, "{msg}");
    // Reordered and delayed ones that arrive after a newer one are dropped.
    assert!(get(&io, "udp_out_of_order") >= 1, "{msg}");
    assert!(
        get(&io, "udp_out_of_order") <= sensors.reordered + sensors.delayed,
        "{msg}"
    );
    // Losses are seen as gaps in the numbering, the outage's too (a timeout
    // does not forget where the numbering was).
    let lost = get(&io, "udp_lost");
    assert!(
        lost >= sensors.lost / 2 + sensors.outage_dropped / 2,
        "{msg}"
    );
    assert!(
        lost <= sensors.lost + sensors.outage_dropped + sensors.delayed + sensors.reordered,
        "{msg}"
    );
    assert_eq!(sensors.outage_dropped, 200, "{msg}");
    // How long the bridge went without a datagram across the outage, in
    // periods: 200 when the machine and the relay kept time, whatever the
    // host let them do otherwise.
    let gap = sensors
        .outage_gap
        .expect("the link resumed after the outage");
    let gap = (gap.as_secs_f64() * 1000.0).round() as usize;
    let inputs = crate::common::recorded_inputs(&out);
    let valid: Vec<(u64, bool)> = inputs
        .frames
        .iter()
        .filter(|f| f.header.tick < flowbound_messages::WARMUP_TICK)
        .map(|f| (f.header.tick, f.valid != 0))
        .collect();
    let (mut best, mut best_end, mut run) = (0usize, 0usize, 0usize);
    for (i, (_, v)) in valid.iter().enumerate() {
        run = if *v { 0 } else { run + 1 };
        if run > best {
            (best, best_end) = (run, i);
        }
    }
    let timeout = 3; // `[udp] timeout_periods` of the default file
    assert!(
        best + timeout + 20 >= gap && best <= gap + 20,
        "invalid for the outage ({gap} periods) less the timeout: {best} frames\n{msg}"
    );
    assert!(get(&io, "invalid_frames") >= best as u64, "{msg}");
    let (first_bad, last_bad) = (valid[best_end + 1 - best].0, valid[best_end].0);
    let cmds = crate::common::valve_commands(&out);
    assert!(
        !cmds
            .iter()
            .any(|c| c.2 == 1 && (first_bad..=last_bad).contains(&c.0)),
        "no valid command from the outage's frames"
    );
    assert!(
        cmds.iter().any(|c| c.2 == 1 && c.0 > last_bad + 100),
        "the loop resumed after the outage"
    );
    eprintln!(
        "{msg}\noutage: {gap} periods without a datagram, {best} invalid frames, ticks {first_bad}..={last_bad}"
    );
}
