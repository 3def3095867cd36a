//! Smoke test of the benchmarks' baseline, `flowbound stage bare-chain`: a
//! short run of the five-process chain completes, reports, and leaves no
//! shared memory behind.

use crate::common::{run, serial, shm_left};

#[test]
fn short_bare_chain_run_reports_latency() {
    // One chain at a time, as every test that starts one.
    let _serial = serial();
    let prefix = flowbound_ipc::fresh_prefix("chain");
    let out = run(&[
        "stage",
        "bare-chain",
        "run",
        "--cycles",
        "100",
        "--warmup",
        "20",
        "--prefix",
        &prefix,
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let left = shm_left(&prefix);
    let _ = flowbound_ipc::remove_shm(&prefix);
    assert!(
        out.status.success(),
        "status {}\n{stdout}\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains("end-to-end latency ns: p50") && stdout.contains("max"),
        "{stdout}\n{stderr}"
    );
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn bad_usage_exits_with_2() {
    let out = run(&["stage", "bare-chain", "run", "--cycles", "many"]);
    assert_eq!(out.status.code(), Some(2));
    let out = run(&["stage", "bare-chain", "forward1"]);
    assert_eq!(out.status.code(), Some(2), "a role without --prefix");
}
