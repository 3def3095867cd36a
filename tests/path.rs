//! Paths by configuration: the waypoint path of docs/path.md (inline, and
//! from a CSV beside the configuration), what the tool does at each
//! waypoint, a launch that replays without the CSV, and the errors a bad
//! row or an unreachable point gives.

use crate::common::{TempDir, assert_resim_equal, launch, paired, report, run, trace};
use flowbound::trace::TraceRow;
use flowbound_rundir::LaunchReport;

/// The default configuration with its `[trajectory]` section replaced by `section`.
fn with_trajectory(section: &str) -> String {
    let text = flowbound_model::config::DEFAULT_TOML;
    let start = text
        .find("[trajectory]")
        .expect("the default has [trajectory]");
    let end = text.find("[scaling]").expect("[scaling] follows it");
    format!("{}{section}\n{}", &text[..start], &text[end..])
}

/// The fenced block of `lang` number `n` (0-based) in docs/path.md.
fn doc_block(lang: &str, n: usize) -> String {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/path.md")).unwrap();
    let fence = format!("```{lang}\n");
    let start = doc.match_indices(&fence).nth(n).expect("the block").0 + fence.len();
    let len = doc[start..].find("```").unwrap();
    doc[start..start + len].to_string()
}

/// (s at arrival, the coordinates, dwell) of each row of the documented
/// CSV number `n` (its columns: `duration_s`, the coordinates, `dwell_s`).
fn documented_rows(n: usize) -> Vec<(f64, Vec<f64>, f64)> {
    let mut s = 0.0;
    doc_block("text", n)
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            let dwell = v[v.len() - 1];
            s += v[0];
            let arrival = s;
            s += dwell;
            (arrival, v[1..v.len() - 1].to_vec(), dwell)
        })
        .collect()
}

/// (s at arrival, position, dwell) of each waypoint of the documented CSV.
fn documented_waypoints() -> Vec<(f64, [f64; 3], f64)> {
    documented_rows(0)
        .into_iter()
        .map(|(arrival, at, dwell)| (arrival, [at[0], at[1], at[2]], dwell))
        .collect()
}

/// Launches (lockstep) the default configuration with the `[trajectory]`
/// of docs/path.md's TOML block `toml`, reading the CSV block `csv` from
/// `csv_name` beside it; checks that it completed, that the run folder's
/// configuration has the rows inline, and that it replays equal once the
/// CSV is gone. The run's report and trace.
fn launch_from_csv(csv_name: &str, csv: usize, toml: usize) -> (LaunchReport, Vec<TraceRow>) {
    let dir = TempDir::new("csv-path");
    std::fs::write(dir.join(csv_name), doc_block("text", csv)).unwrap();
    let config = dir.join("path.toml");
    std::fs::write(&config, with_trajectory(&doc_block("toml", toml))).unwrap();
    let out = dir.join("run");
    let o = launch(
        &out,
        &[
            "--deployment",
            "lockstep",
            "--config",
            config.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert!(r.completed);
    // The run folder's configuration is self-contained: the rows inline.
    let copied = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(copied.contains("[[trajectory.waypoints]]") && !copied.contains(csv_name));
    std::fs::remove_file(dir.join(csv_name)).unwrap();
    assert_resim_equal(&out);
    let rows = trace(&out);
    for row in &rows {
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
    }
    (r, rows)
}

/// `check-config` on docs/path.md's TOML block `toml` with `csv` as its
/// file `csv_name`: exit 2, and stderr.
fn check_with_csv(csv_name: &str, csv: &str, toml: usize) -> String {
    let dir = TempDir::new("bad-csv");
    std::fs::write(dir.join(csv_name), csv).unwrap();
    let config = dir.join("path.toml");
    std::fs::write(&config, with_trajectory(&doc_block("toml", toml))).unwrap();
    let o = run(&["check-config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{csv}");
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn the_documented_waypoints_are_passed_at_speed_or_dwelt_at() {
    let dir = TempDir::new("waypoints");
    let config = dir.join("waypoints.toml");
    std::fs::write(&config, with_trajectory(&doc_block("toml", 0))).unwrap();
    let out = dir.join("sim");
    let o = run(&[
        "simulate",
        "--mode",
        "scaled",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = trace(&out.join("scaled"));
    let total: f64 = documented_waypoints().last().map(|w| w.0 + w.2).unwrap();
    // The run ends once s is within a period of the end.
    assert!(rows.last().unwrap().s >= total - 2e-3, "the path completes");
    for row in &rows {
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
    }
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    for (i, (arrival, at, dwell)) in documented_waypoints().into_iter().enumerate() {
        // The reference reaches each waypoint at its time (to a period's travel).
        let row = rows
            .iter()
            .min_by(|a, b| (a.s - arrival).abs().total_cmp(&(b.s - arrival).abs()))
            .unwrap();
        assert!(
            dist(row.reference, at) < 3e-3,
            "waypoint {i}: {:?}",
            row.reference
        );
        // Where it dwells the reference stands still; elsewhere it moves on.
        let inside: Vec<_> = rows
            .iter()
            .filter(|r| r.s > arrival + 0.01 && r.s < arrival + dwell - 0.01)
            .collect();
        if dwell > 0.0 {
            assert!(!inside.is_empty());
            assert!(
                inside.iter().all(|r| dist(r.reference, at) < 1e-9),
                "waypoint {i}"
            );
        } else if i > 0 && i + 1 < documented_waypoints().len() {
            // Passed at speed: the reference a little later has moved on.
            let later = rows.iter().find(|r| r.s > arrival + 0.05).unwrap();
            assert!(dist(later.reference, at) > 5e-3, "waypoint {i} passed");
        }
    }
}

#[test]
fn waypoints_from_a_csv_beside_the_config_launch_and_replay_without_it() {
    let _paired = paired();
    launch_from_csv("dig.csv", 0, 1);
}

/// `check-config` on the documented CSV path with `csv` as the file: exit 2,
/// and stderr.
fn check_csv(csv: &str) -> String {
    check_with_csv("dig.csv", csv, 1)
}

#[test]
fn a_bad_waypoint_row_exits_2_naming_the_file_line_and_column() {
    let good = doc_block("text", 0);
    let bad = good.replacen("0.6,4.8,-1.6", "0.6,4.8,abc", 1);
    let err = check_csv(&bad);
    assert!(err.contains("dig.csv:4") && err.contains("`z_m`"), "{err}");
    assert!(err.contains("`abc` is not a number"), "{err}");
    let err = check_csv(&good.replacen("0.6,4.8,-1.6,0.5", "0.6,4.8", 1));
    assert!(
        err.contains("dig.csv:4") && err.contains("3 values for 5 columns"),
        "{err}"
    );
    let err = check_csv(&good.replacen("duration_s,", "duration,", 1));
    assert!(
        err.contains("dig.csv:1") && err.contains("unknown column"),
        "{err}"
    );
    let err = check_csv(&good.replacen("0.0,0.0,3.4", "1.0,0.0,3.4", 1));
    assert!(
        err.contains("dig.csv:2") && err.contains("the first waypoint is the start"),
        "{err}"
    );
    // Out of reach: 9 m from the base.
    let err = check_csv(&good.replacen("3.0,0.0,4.2,-0.8", "3.0,0.0,9.0,-0.8", 1));
    assert!(
        err.contains("dig.csv:5") && err.contains("unreachable"),
        "{err}"
    );
    assert!(err.contains("[0.0, 9.0, -0.8]"), "{err}");
    // A missing file names the key.
    let dir = TempDir::new("no-csv");
    let config = dir.join("dig.toml");
    std::fs::write(&config, with_trajectory(&doc_block("toml", 1))).unwrap();
    let o = run(&["check-config", config.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("trajectory.file") && err.contains("cannot read"),
        "{err}"
    );
}

#[test]
fn each_kind_takes_its_own_keys_only() {
    let dir = TempDir::new("kinds");
    let check = |section: &str| {
        let config = dir.join("k.toml");
        std::fs::write(&config, with_trajectory(section)).unwrap();
        let o = run(&["check-config", config.to_str().unwrap()]);
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    let polygon = "[trajectory]\ncorners_m = [[0.0, 3.4, -2.2], [0.0, 4.9, -2.2]]\nsegment_time_s = 4.0\nrest_time_s = 0.5\n";
    assert_eq!(check(polygon).0, Some(0));
    let (code, err) = check(&format!("{polygon}closed = true\n"));
    assert_eq!(code, Some(2));
    assert!(err.contains("trajectory.closed"), "{err}");
    let (code, err) = check(&polygon.replace("segment_time_s = 4.0\n", ""));
    assert_eq!(code, Some(2));
    assert!(
        err.contains("trajectory.segment_time_s") && err.contains("missing"),
        "{err}"
    );
    let waypoints = doc_block("toml", 0);
    let (code, err) = check(&format!("{waypoints}\n").replacen(
        "kind = \"waypoints\"\n",
        "kind = \"waypoints\"\nsegment_time_s = 4.0\n",
        1,
    ));
    assert_eq!(code, Some(2));
    assert!(err.contains("trajectory.segment_time_s"), "{err}");
    // Closed: the last waypoint must be the first.
    let (code, err) = check(&waypoints.replacen(
        "kind = \"waypoints\"\n",
        "kind = \"waypoints\"\nclosed = true\n",
        1,
    ));
    assert_eq!(code, Some(2));
    assert!(err.contains("the last waypoint must be the first"), "{err}");
}

#[test]
fn a_taught_joint_path_launches_each_joint_through_its_poses_and_replays_without_its_csv() {
    let _paired = paired();
    let (r, rows) = launch_from_csv("taught.csv", 1, 2);
    for (stage, s) in &r.stages {
        assert_eq!(s.steady_state_allocations, 0, "{stage}");
    }
    // The reference is slowed, not cut: the run reaches the end.
    let poses = documented_rows(1);
    let end = poses[poses.len() - 1].0;
    assert!(rows.last().unwrap().s >= end - 2e-3);
    // Every joint reaches every pose (to a tenth of a degree: the encoders'
    // counts and the loop's lag), and holds it through a dwell.
    let near = |s: f64| {
        rows.iter()
            .min_by(|a, b| (a.s - s).abs().total_cmp(&(b.s - s).abs()))
            .unwrap()
    };
    for (i, (arrival, pose, dwell)) in poses.into_iter().enumerate() {
        for s in [arrival, arrival + dwell] {
            let q = near(s).q;
            for j in 0..4 {
                assert!(
                    (q[j] - pose[j].to_radians()).abs() < 0.1f64.to_radians(),
                    "pose {i}, joint {j} at s = {s}: {:?}",
                    q
                );
            }
        }
    }
}

/// `check-config` on the documented taught loop with `csv` as its file:
/// exit 2, and stderr.
fn check_taught(csv: &str) -> String {
    check_with_csv("taught.csv", csv, 2)
}

#[test]
fn a_bad_pose_exits_2_naming_the_file_row_and_joint() {
    let good = doc_block("text", 1);
    // The documented error: lift 40° is past its 37° limit.
    let err = check_taught(&good.replacen("2.5,45.0,0.0,", "2.5,45.0,40.0,", 1));
    assert!(
        err.contains(
            "taught.csv:4: key `row 3`: lift_deg: 40° is outside the lift joint's range [-35, 37]°"
        ),
        "{err}"
    );
    // A tool-space column in a joint path.
    let err = check_taught(&good.replacen("slew_deg", "x_m", 1));
    assert!(
        err.contains("taught.csv:1") && err.contains("`x_m`: unknown column"),
        "{err}"
    );
    // A joint's column missing.
    let without_tilt: Vec<String> = good
        .lines()
        .map(|l| {
            let mut cells: Vec<&str> = l.split(',').collect();
            cells.remove(4);
            cells.join(",")
        })
        .collect();
    let err = check_taught(&without_tilt.join("\n"));
    assert!(
        err.contains("taught.csv:1") && err.contains("`tilt_deg`") && err.contains("missing"),
        "{err}"
    );
    // Each pose within range, but the lift passes its limit at speed on the
    // way through 37° (its neighbours are lower): found between the poses.
    let err = check_taught(&good.replacen(
        "3.0,10.0,20.0,-60.0,-40.0,0",
        "0.5,10.0,37.0,-60.0,-40.0,0",
        1,
    ));
    assert!(
        err.contains("taught.csv:6") && err.contains("the lift joint reaches 37.0"),
        "{err}"
    );
    // Closed: the last pose must be the first.
    let mut open: Vec<&str> = good.lines().collect();
    open.pop();
    let err = check_taught(&open.join("\n"));
    assert!(err.contains("the last waypoint must be the first"), "{err}");
}
