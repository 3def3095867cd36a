//! Smoke test of the `flowbound-bare-chain` baseline: a short run of the
//! five-process chain completes, reports, and leaves no files behind.

use std::process::Command;

use crate::common::TestPrefix;

#[test]
fn short_bare_chain_run_reports_latency() {
    let prefix = TestPrefix::new("chain");
    let out = Command::new(env!("CARGO_BIN_EXE_flowbound-bare-chain"))
        .args(["run", "--cycles", "100", "--warmup", "20"])
        .args(["--prefix", &prefix.config.prefix])
        .output()
        .expect("run flowbound-bare-chain");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "status {}\n{stdout}\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains("end-to-end latency ns: p50"),
        "{stdout}\n{stderr}"
    );
    assert!(stdout.contains("max"), "{stdout}");
    prefix.finish();
}

#[test]
fn bad_usage_exits_with_2() {
    let out = Command::new(env!("CARGO_BIN_EXE_flowbound-bare-chain"))
        .args(["run", "--cycles", "many"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = Command::new(env!("CARGO_BIN_EXE_flowbound-bare-chain"))
        .arg("forward1")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "a role without --prefix");
}
