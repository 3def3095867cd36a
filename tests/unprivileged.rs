//! The product runs unprivileged: real time (the default) degrades with one
//! line that says what the system refused, and the run still works. Needs root and `runuser` to switch
//! to `nobody`: ignored (with the reason) where the build found neither, and
//! a failure under `CI=true` when they are missing.

use std::os::unix::fs::PermissionsExt;
use std::process::Command;

use crate::common::TempDir;

#[test]
#[cfg_attr(
    not(any(flowbound_ci, flowbound_root_runuser)),
    ignore = "needs root and runuser to switch to `nobody`; runs always under CI=true"
)]
fn rt_without_privileges_warns_and_runs() {
    // SAFETY: getuid cannot fail.
    let root = unsafe { libc::getuid() } == 0;
    assert!(root, "needs root to switch to `nobody`");
    let dir = TempDir::new("nobody");
    std::fs::set_permissions(&dir.0, std::fs::Permissions::from_mode(0o777)).unwrap();
    // The build folder may sit where `nobody` cannot reach (e.g. under
    // /root): run copies of the binaries from a folder it can.
    let built = std::path::Path::new(env!("CARGO_BIN_EXE_flowbound"))
        .parent()
        .unwrap();
    let bin_dir = dir.join("bin");
    std::fs::create_dir(&bin_dir).unwrap();
    // One binary: every process of the stack is `flowbound stage NAME`.
    std::fs::copy(built.join("flowbound"), bin_dir.join("flowbound")).unwrap();
    std::fs::set_permissions(&bin_dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let bin_path = bin_dir.join("flowbound");
    let bin = bin_path.to_str().unwrap();
    let can_switch = Command::new("runuser")
        .args(["-u", "nobody", "--", "test", "-x", bin])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(
        can_switch,
        "needs runuser, and user `nobody` able to run {bin}"
    );
    let out = dir.join("run");
    let o = Command::new("runuser")
        .args([
            "-u",
            "nobody",
            "--",
            bin,
            "launch",
            "--quiet",
            "--duration",
            "1",
            "--out",
        ])
        .arg(&out)
        .current_dir(&dir.0)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    // One line for the whole run, naming what was refused.
    let refused: Vec<&str> = err.lines().filter(|l| l.contains("refused")).collect();
    assert_eq!(refused.len(), 1, "{err}");
    assert!(
        refused[0].contains("real time refused")
            && refused[0].contains("SCHED_FIFO")
            && refused[0].contains("mlockall"),
        "{err}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    // A second of path, wall-clock true (a stall counts its skipped periods).
    let ticks = report["cycles"].as_u64().unwrap() + report["skipped_periods"].as_u64().unwrap();
    assert!(ticks > 500, "{ticks} ticks in the 1 s run");
    assert_eq!(report["shm_left"], 0);
    assert!(!report["rt_refused"].as_array().unwrap().is_empty());
    let warnings = report["stages"]["plant"]["rt_warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.as_str().unwrap().contains("SCHED_FIFO"))
    );
}
