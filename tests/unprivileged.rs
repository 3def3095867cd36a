//! The product runs unprivileged: `--rt` degrades with one clear warning per
//! refused item, and the run still works. Needs root to switch to `nobody`;
//! skipped (with a message) where that is not possible.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::process::Command;

use common::TempDir;

#[test]
fn rt_without_privileges_warns_and_runs() {
    let bin = env!("CARGO_BIN_EXE_flowbound");
    // SAFETY: getuid cannot fail.
    let root = unsafe { libc::getuid() } == 0;
    let can_switch = root
        && Command::new("runuser")
            .args(["-u", "nobody", "--", "test", "-x", bin])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
    if !can_switch {
        eprintln!("SKIPPED: needs root, runuser and a build that user `nobody` can execute");
        return;
    }
    let dir = TempDir::new("nobody");
    std::fs::set_permissions(&dir.0, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = dir.join("run");
    let o = Command::new("runuser")
        .args([
            "-u",
            "nobody",
            "--",
            bin,
            "launch",
            "--rt",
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
    assert!(
        err.contains("flowbound-plant: warning: SCHED_FIFO priority 80 refused"),
        "{err}"
    );
    assert!(err.contains("mlockall refused"), "{err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(report["cycles"].as_u64().unwrap() > 500);
    assert_eq!(report["shm_left"], 0);
    let warnings = report["stages"]["plant"]["rt_warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.as_str().unwrap().contains("SCHED_FIFO"))
    );
}
