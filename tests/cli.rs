//! The command line: outputs, exit codes and configuration errors.

use crate::common::{TempDir, default_config_with, run};

#[test]
fn simulate_writes_traces_summaries_and_plots() {
    let dir = TempDir::new("sim");
    let out = dir.join("out");
    let o = run(&["simulate", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for label in [
        "completion time",
        "peak required flow",
        "peak commanded flow",
        "peak delivered pump flow",
        "max tracking error",
        "mean s_dot, segment 2",
    ] {
        assert!(stdout.contains(label), "{stdout}");
    }
    for mode in ["scaled", "unscaled"] {
        for f in [
            "trace.csv",
            "summary.json",
            "flow.png",
            "tcp_speed.png",
            "scaling.png",
            "path_yz.png",
            "error.png",
        ] {
            let p = out.join(mode).join(f);
            assert!(
                p.metadata().map(|m| m.len() > 0).unwrap_or(false),
                "{}",
                p.display()
            );
        }
        let text = std::fs::read_to_string(out.join(mode).join("trace.csv")).unwrap();
        let rows = flowbound::trace::parse_csv(&text).unwrap();
        assert!(rows.len() >= 18_000);
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(mode).join("summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["mode"], mode);
        assert_eq!(summary["completed"], true);
    }
    assert!(out.join("comparison_path_yz.png").exists());
}

#[test]
fn simulate_single_mode() {
    let dir = TempDir::new("single");
    let out = dir.join("out");
    let o = run(&[
        "simulate",
        "--mode",
        "unscaled",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert!(out.join("unscaled/trace.csv").exists());
    assert!(!out.join("scaled").exists());
}

fn expect_config_error(text: &str, key: &str) {
    let dir = TempDir::new("cfg");
    let file = dir.join("bad.toml");
    std::fs::write(&file, text).unwrap();
    let out = dir.join("out");
    let o = run(&[
        "simulate",
        "--config",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.toml"), "names the file: {err}");
    assert!(err.contains(key), "names the key {key}: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        !out.exists(),
        "nothing is written for an invalid configuration"
    );
}

#[test]
fn invalid_configurations_exit_2_naming_file_and_key() {
    expect_config_error(
        &default_config_with("rod_mm = 70.0", "rod_mm = 125.0"),
        "joints.lift.cylinder.rod_mm",
    );
    expect_config_error(
        &default_config_with("rate_hz = 1000.0", "rate_hz = -1.0"),
        "control.rate_hz",
    );
    expect_config_error(
        &default_config_with("dead_zone = 0.30", "dead_zone = 0.30\nbogus = 1"),
        "valves.bogus",
    );
    expect_config_error(&default_config_with("supply_lpm = 180.0", ""), "supply_lpm");
    expect_config_error(
        &default_config_with("max_deg = 37.0", "max_deg = 60.0"),
        "joints.lift.max_deg",
    );
    expect_config_error("this is = = not toml", "");
}

#[test]
fn missing_config_file_exits_2() {
    let o = run(&["simulate", "--config", "/nonexistent/flowbound.toml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/flowbound.toml"));
}

#[test]
fn bad_usage_exits_2() {
    assert_eq!(
        run(&["simulate", "--mode", "sideways"]).status.code(),
        Some(2)
    );
    assert_eq!(run(&["no-such-command"]).status.code(), Some(2));
}

#[test]
fn check_config_accepts_the_default() {
    let dir = TempDir::new("check");
    let file = dir.join("x88.toml");
    let o = run(&["print-config"]);
    std::fs::write(&file, &o.stdout).unwrap();
    let o = run(&["check-config", file.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
