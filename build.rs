//! Probes, at build time, the preconditions of the tests that need the
//! machine's privileges, so that a test which cannot run is *ignored with its
//! reason* instead of passing silently:
//!
//! - `flowbound_root_netns`: root and iproute2 (network namespaces, veth);
//! - `flowbound_root_runuser`: root and `runuser` (switching to `nobody`);
//! - `flowbound_root_mount`: root and `mount` (a small tmpfs for a full disk);
//! - `flowbound_ci`: `CI=true` — every such test runs, and a missing
//!   precondition fails it.

use std::process::{Command, Stdio};

fn ok(cmd: &str, args: &[&str]) -> bool {
    Command::new(cmd)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

fn root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .map(|l| l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false)
}

fn main() {
    println!("cargo::rerun-if-env-changed=CI");
    println!("cargo::rerun-if-changed=build.rs");
    println!(
        "cargo::rustc-check-cfg=cfg(flowbound_ci, flowbound_root_netns, flowbound_root_runuser, flowbound_root_mount)"
    );
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        println!("cargo::rustc-cfg=flowbound_ci");
    }
    let root = root();
    if root && ok("ip", &["netns", "list"]) {
        println!("cargo::rustc-cfg=flowbound_root_netns");
    }
    if root && ok("mount", &["--version"]) {
        println!("cargo::rustc-cfg=flowbound_root_mount");
    }
    if root && ok("runuser", &["--version"]) {
        println!("cargo::rustc-cfg=flowbound_root_runuser");
    }
}
