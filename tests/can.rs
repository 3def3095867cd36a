//! The CANopen/SocketCAN bridge with the real binaries. This kernel has no
//! AF_CAN and no vcan, so the whole loop runs over the in-process CAN bus to
//! the simulated CANopen boom (`[can] interface = "sim"`): the same bridge
//! code, frame encoding and decoding, only the bus differs.

use crate::common::{TempDir, default_config_with, flowbound, report, serial};
use flowbound::trace::parse_csv;

/// `flowbound launch --plant socketcan` with `cfg`, into `out`.
fn can_launch(cfg: &std::path::Path, out: &std::path::Path) -> std::process::Output {
    flowbound()
        .args([
            "launch",
            "--quiet",
            "--plant",
            "socketcan",
            "--config",
            cfg.to_str().unwrap(),
        ])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap()
}

#[test]
fn whole_loop_over_the_simulated_can_bus() {
    let _serial = serial();
    let dir = TempDir::new("can-sim");
    let cfg = dir.join("can.toml");
    std::fs::write(
        &cfg,
        default_config_with("interface = \"can0\"", "interface = \"sim\""),
    )
    .unwrap();
    let out = dir.join("run");
    let o = can_launch(&cfg, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert!(r.completed);
    assert_eq!(r.shm_left, 0);
    let rows = parse_csv(&std::fs::read_to_string(out.join("trace.csv")).unwrap()).unwrap();
    assert!(rows.len() > 15_000);
    for row in &rows {
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
    }
    let io = &r.stages["plant"].io_counters;
    let get = |k: &str| io.iter().find(|(n, _)| n == k).map(|(_, v)| *v).unwrap();
    assert!(get("can_positions") > 4 * 15_000, "{io:?}");
    assert_eq!(get("can_unknown_id"), 0);
    assert_eq!(
        r.stages["plant"].steady_state_allocations, 0,
        "the bridge loop allocated"
    );
    assert!(r.histograms["can_round_trip"].count > 1000);
    // The controller half replays from the frames the bridge published.
    let table = crate::common::assert_resim_equal(&out);
    assert!(table.contains("plant socketcan"), "{table}");
    // Tracking stays close: the same physics as the built-in simulator.
    assert!(r.max_err_mm < 73.0, "{}", r.max_err_mm);
}

#[test]
fn a_missing_can_interface_fails_clearly() {
    let _serial = serial();
    let dir = TempDir::new("can-missing");
    let cfg = dir.join("can.toml");
    std::fs::write(
        &cfg,
        default_config_with("interface = \"can0\"", "interface = \"fbnocan0\""),
    )
    .unwrap();
    let out = dir.join("run");
    let before = iceoryx_files();
    let o = can_launch(&cfg, &out);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("fbnocan0"), "names the interface: {err}");
    assert!(
        err.contains("no such interface") || err.contains("AF_CAN"),
        "says why: {err}"
    );
    // Nothing is left behind: the same iceoryx2 files as before the launch.
    assert_eq!(iceoryx_files(), before);
}

/// Every file of every flowbound iceoryx2 prefix (`fb…`), by the one lister
/// the launcher and every test use (the tests in this file run one at a
/// time, as every test that starts a chain does, so the set changes only by
/// what a launch leaves).
fn iceoryx_files() -> Vec<std::path::PathBuf> {
    let mut files = flowbound_ipc::list_shm("fb").expect("list shared memory");
    files.sort();
    files
}
