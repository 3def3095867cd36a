//! One pump, several consumers: `flowbound arbiter` and two real stacks
//! sharing its supply with a demand profile (travel motors), checked from
//! what the stacks recorded and what the arbiter wrote — by a
//! recomputation here, not through flowbound's model.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Stdio};

use crate::common::{
    TempDir, assert_clean, assert_resim_equal, flowbound, free_endpoint, launch_cmd,
    paired_launches, recorded_inputs, report, run, wait_for,
};

const SUPPLY_LPM: f64 = 150.0;
const TIMEOUT_MS: f64 = 100.0;
const M3S_PER_LPM: f64 = 1e-3 / 60.0;

/// A pump name no other test's arbiter has.
fn pump_name() -> String {
    format!("t{}", std::process::id() % 100_000)
}

/// Starts the arbiter of pump `name` (consumers `a`, `b` and a travel
/// profile of 80 l/min; listening on `listen` for consumers elsewhere, if
/// given) and waits until it runs.
fn start_arbiter(dir: &TempDir, name: &str, listen: Option<&str>) -> Child {
    std::fs::write(dir.join("travel.csv"), "t_s,lpm\n0,80\n").unwrap();
    let file = dir.join("pump.toml");
    let listen = listen.map_or(String::new(), |ep| format!("listen = [\"{ep}\"]\n"));
    std::fs::write(
        &file,
        format!(
            "[arbiter]\nname = \"{name}\"\nsupply_lpm = {SUPPLY_LPM}\npolicy = \"proportional\"\n\
             timeout_ms = {TIMEOUT_MS}\n{listen}\n[[consumer]]\nname = \"a\"\n\n[[consumer]]\nname = \"b\"\n\n\
             [[consumer]]\nname = \"travel\"\nprofile = \"travel.csv\"\n"
        ),
    )
    .unwrap();
    let child = flowbound()
        .args(["arbiter", "--config", file.to_str().unwrap()])
        .args(["--out", dir.join("pump").to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .expect("flowbound arbiter starts");
    let csv = dir.join("pump").join("arbiter.csv");
    assert!(
        wait_for(10.0, || csv.exists().then_some(())).is_some(),
        "the arbiter started"
    );
    child
}

/// Stops the arbiter; its stderr.
fn stop_arbiter(arbiter: Child) -> String {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(arbiter.id() as i32, libc::SIGINT) };
    let out = arbiter.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "arbiter: {err}");
    err
}

/// Asserts that the flows in force of stacks `a` and `b` (their recorded
/// commands) and the travel profile (the arbiter's rows) sum to at most
/// the supply at every instant any of them changed, and that the grants
/// do in every row; returns the busiest sum, l/min.
fn assert_within_supply(ra: &Path, rb: &Path, rows: &[BTreeMap<String, f64>]) -> f64 {
    let (ca, cb) = (commanded(ra), commanded(rb));
    let travel: Vec<(u64, u64, f64)> = rows
        .windows(2)
        .map(|w| {
            (
                w[0]["mono_ns"] as u64,
                w[1]["mono_ns"] as u64,
                w[0]["travel_drawn_lpm"] * M3S_PER_LPM,
            )
        })
        .collect();
    let mut instants: Vec<u64> = ca.iter().chain(&cb).chain(&travel).map(|s| s.0).collect();
    instants.sort_unstable();
    let mut busiest = 0.0f64;
    for &t in &instants {
        let total = at(&ca, t) + at(&cb, t) + at(&travel, t);
        busiest = busiest.max(total);
        assert!(
            total <= SUPPLY_LPM * M3S_PER_LPM * (1.0 + 1e-9),
            "at {t} ns: a {:.9} + b {:.9} + travel {:.9} l/min > {SUPPLY_LPM}",
            at(&ca, t) / M3S_PER_LPM,
            at(&cb, t) / M3S_PER_LPM,
            at(&travel, t) / M3S_PER_LPM
        );
    }
    for r in rows {
        let granted = r["a_grant_lpm"] + r["b_grant_lpm"] + r["travel_grant_lpm"];
        assert!(granted <= SUPPLY_LPM + 1e-6, "{r:?}");
    }
    // The limits the stacks' flow stages enforced, and the profile's grant
    // (in force at once), likewise.
    let (la, lb) = (
        recorded_steps(ra, |d| d.pump_limit_m3s),
        recorded_steps(rb, |d| d.pump_limit_m3s),
    );
    let travel_limit: Vec<(u64, u64, f64)> = rows
        .windows(2)
        .map(|w| {
            (
                w[0]["mono_ns"] as u64,
                w[1]["mono_ns"] as u64,
                w[0]["travel_grant_lpm"] * M3S_PER_LPM,
            )
        })
        .collect();
    for &t in &instants {
        let total = at(&la, t) + at(&lb, t) + at(&travel_limit, t);
        assert!(
            total <= SUPPLY_LPM * M3S_PER_LPM * (1.0 + 1e-9),
            "limits in force at {t} ns: a {:.9} + b {:.9} + travel {:.9} l/min > {SUPPLY_LPM}",
            at(&la, t) / M3S_PER_LPM,
            at(&lb, t) / M3S_PER_LPM,
            at(&travel_limit, t) / M3S_PER_LPM
        );
    }
    busiest / M3S_PER_LPM
}

/// The summary a run folder's JSON file holds.
fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// arbiter.csv as columns by name.
fn arbiter_rows(dir: &std::path::Path) -> Vec<BTreeMap<String, f64>> {
    let text = std::fs::read_to_string(dir.join("arbiter.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .map(|(h, v)| (h.to_string(), v.parse::<f64>().unwrap()))
                .collect()
        })
        .collect()
}

/// A stack's commanded total flow as a step function of CLOCK_MONOTONIC:
/// each flow diagnostic's commanded flow from its publication on, until
/// the next one, or for two periods at most (the plant's watchdog puts the
/// valves to neutral after two periods without a command).
fn commanded(dir: &std::path::Path) -> Vec<(u64, u64, f64)> {
    recorded_steps(dir, |d| d.flow_cmd_total_m3s)
}

/// A recorded flow-diagnostics value of a stack as a step function of
/// CLOCK_MONOTONIC, as [`commanded`].
fn recorded_steps(
    dir: &std::path::Path,
    value: fn(&flowbound_messages::FlowDiagnostics) -> f64,
) -> Vec<(u64, u64, f64)> {
    let fds = recorded_inputs(dir).diagnostics;
    let mut steps: Vec<(u64, u64, f64)> = Vec::new();
    for (i, d) in fds.iter().enumerate() {
        if d.header.is_warmup() {
            continue;
        }
        let from = d.header.published_ns;
        let next = fds.get(i + 1).map_or(u64::MAX, |n| n.header.published_ns);
        steps.push((from, next.min(from + 2_000_000), value(d)));
    }
    steps
}

fn at(steps: &[(u64, u64, f64)], t: u64) -> f64 {
    match steps.partition_point(|s| s.0 <= t) {
        0 => 0.0,
        k if t < steps[k - 1].1 => steps[k - 1].2,
        _ => 0.0,
    }
}

/// Two X88 stacks (processes and lockstep) and a travel profile on one
/// pump of 150 l/min; stack a stops after 3 s, b runs 6 s. At every instant either stack or the
/// arbiter changed anything, the flows in force sum to at most the supply;
/// a's share goes to 0 within the timeout after its last report and the
/// others share the whole supply; each stack's recording replays equal;
/// the arbiter's loop allocated nothing.
#[test]
fn two_stacks_and_a_profile_never_exceed_the_supply() {
    let _g = paired_launches(2);
    let dir = TempDir::new("pump-share");
    let name = pump_name();
    let arbiter = start_arbiter(&dir, &name, None);
    let (ra, rb) = (dir.join("a"), dir.join("b"));
    // The sums are taken at the times things were published: recorded.
    let all = crate::common::all_outputs_file(&dir);
    let all = all.to_str().unwrap();
    let mut a = launch_cmd(
        &ra,
        &[
            "--pump-share",
            &format!("{name}:a"),
            "--duration",
            "3",
            "--config",
            all,
        ],
    )
    .spawn()
    .unwrap();
    let share_b = format!("{name}:b");
    let b_args = ["--pump-share", &share_b, "--duration", "6", "--config", all];
    let mut b = launch_cmd(&rb, &[&b_args[..], &["--deployment", "lockstep"]].concat())
        .spawn()
        .unwrap();
    let (sa, sb) = (a.wait().unwrap(), b.wait().unwrap());
    let arbiter_err = stop_arbiter(arbiter);
    assert!(sa.success() && sb.success(), "launches: {sa} {sb}");

    let summary = json(&dir.join("pump/arbiter.json"));
    assert_eq!(summary["steady_state_allocations"], 0, "{summary}");
    assert_eq!(summary["unknown_reports"], 0, "{summary}");
    assert!(summary["max_committed_lpm"].as_f64().unwrap() <= SUPPLY_LPM + 1e-9);
    let rows = arbiter_rows(&dir.join("pump"));
    let busiest = assert_within_supply(&ra, &rb, &rows);
    // Not vacuous: the pump was short (each X88 asks up to 120 l/min).
    assert!(busiest > 0.9 * SUPPLY_LPM, "busiest {busiest}");

    // a lost: nothing for it from its timeout on; all of it to the others
    // once a's own share must have lapsed (its lapse, 50 ms, twice).
    let a_last = commanded(&ra).last().unwrap().0;
    let ms = |t: f64| (t * 1e6) as u64;
    let silent = a_last + ms(TIMEOUT_MS + 5.0);
    let released = a_last + ms(TIMEOUT_MS + 2.0 * 50.0 + 5.0);
    let b_running = |r: &&BTreeMap<String, f64>| r["b_live"] == 1.0;
    let after = |t: u64| rows.iter().filter(move |r| r["mono_ns"] as u64 > t);
    for r in after(silent).filter(b_running) {
        assert_eq!((r["a_live"], r["a_grant_lpm"]), (0.0, 0.0), "{r:?}");
    }
    assert!(after(released).count() > 100, "rows after a left");
    for r in after(released).filter(b_running) {
        // All of it to the others, but for the period a raise waits for
        // the lowering it needs to be acknowledged.
        let shared = r["b_grant_lpm"] + r["travel_grant_lpm"];
        assert!(
            (0.99 * SUPPLY_LPM..=SUPPLY_LPM + 1e-6).contains(&shared),
            "{r:?}"
        );
    }
    assert!(
        arbiter_err.contains("a silent past the timeout"),
        "{arbiter_err}"
    );

    for r in [&ra, &rb] {
        let rep = report(r);
        assert_clean(&rep);
        for (stage, s) in &rep.stages {
            assert_eq!(s.steady_state_allocations, 0, "{}: {stage}", r.display());
        }
        assert_resim_equal(r);
        let share = json(&r.join("pump-share.json"));
        assert_eq!(share["lapsed_cycles"], 0, "{share}");
        assert_eq!(share["not_listed_cycles"], 0, "{share}");
    }
}

/// A stack sharing a pump no arbiter runs for fails at start-up, naming
/// the pump; a consumer the arbiter does not list, naming the consumer.
#[test]
fn a_missing_arbiter_or_consumer_is_named() {
    let _g = paired_launches(1);
    let dir = TempDir::new("pump-missing");
    let o = launch_cmd(&dir.join("r"), &["--pump-share", "nosuchpump:a"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("no pump arbiter `nosuchpump`"), "{err}");
    // Nothing left behind on the pump's prefix.
    assert_eq!(
        flowbound_ipc::list_shm("fbpump_nosuchpump_").unwrap(),
        Vec::<std::path::PathBuf>::new()
    );

    let name = format!("{}m", pump_name());
    let arbiter = start_arbiter(&dir, &name, None);
    let o = launch_cmd(&dir.join("r2"), &["--pump-share", &format!("{name}:zz")])
        .output()
        .unwrap();
    // A lapse longer than the arbiter's timeout would outlast a restart.
    let slow = dir.join("slow.toml");
    std::fs::write(
        &slow,
        format!(
            "{}\n[pump_share]\narbiter = \"{name}\"\nconsumer = \"a\"\ntimeout_ms = 500\n",
            flowbound_model::config::DEFAULT_TOML
        ),
    )
    .unwrap();
    let o2 = launch_cmd(&dir.join("r3"), &["--config", slow.to_str().unwrap()])
        .output()
        .unwrap();
    stop_arbiter(arbiter);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("has no consumer `zz`"), "{err}");
    let err = String::from_utf8_lossy(&o2.stderr);
    assert!(!o2.status.success(), "{err}");
    assert!(
        err.contains("pump_share.timeout_ms = 500 does not fit"),
        "{err}"
    );

    // The shipped file runs (nobody joins: the profile alone is served).
    let root = env!("CARGO_MANIFEST_DIR");
    let shipped = dir.join("shipped");
    let o = run(&[
        "arbiter",
        "--config",
        &format!("{root}/config/shared-pump.toml"),
        "--out",
        shipped.to_str().unwrap(),
        "--duration",
        "0.3",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary = json(&shipped.join("arbiter.json"));
    assert!(summary["periods"].as_u64().unwrap() > 100, "{summary}");
    assert_eq!(summary["consumers"][2]["name"], "travel");

    // Bad options and files: exit 2, naming what is wrong.
    let o = run(&["launch", "--pump-share", "no-colon"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--pump-share"));
    std::fs::write(dir.join("bad.toml"), "[arbiter]\nname = \"x\"\n").unwrap();
    let o = run(&[
        "arbiter",
        "--config",
        dir.join("bad.toml").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.toml"));
}

/// Stack b on "another computer": it reaches the arbiter over Zenoh (its
/// own pump bridge, the arbiter's Zenoh end), a on shared memory. The sum
/// holds at every instant as on one computer, the network's messages all
/// well-formed, b's recording replays equal.
#[test]
fn a_stack_across_zenoh_shares_the_pump() {
    let _g = paired_launches(2);
    let dir = TempDir::new("pump-zenoh");
    let name = format!("{}z", pump_name());
    let endpoint = free_endpoint();
    let arbiter = start_arbiter(&dir, &name, Some(&endpoint));
    let b_config = dir.join("b.toml");
    std::fs::write(
        &b_config,
        format!(
            "{}\n[pump_share]\narbiter = \"{name}\"\nconsumer = \"b\"\nconnect = [\"{endpoint}\"]\n",
            crate::common::all_outputs(flowbound_model::config::DEFAULT_TOML)
        ),
    )
    .unwrap();
    let (ra, rb) = (dir.join("a"), dir.join("b"));
    let all = crate::common::all_outputs_file(&dir);
    let mut a = launch_cmd(
        &ra,
        &[
            "--pump-share",
            &format!("{name}:a"),
            "--duration",
            "4",
            "--config",
            all.to_str().unwrap(),
        ],
    )
    .spawn()
    .unwrap();
    let b = launch_cmd(
        &rb,
        &["--config", b_config.to_str().unwrap(), "--duration", "4"],
    )
    .output()
    .unwrap();
    let sa = a.wait().unwrap();
    let arbiter_err = stop_arbiter(arbiter);
    assert!(
        sa.success() && b.status.success(),
        "launches: {sa}, {}; arbiter: {arbiter_err}",
        String::from_utf8_lossy(&b.stderr)
    );
    let rows = arbiter_rows(&dir.join("pump"));
    let busiest = assert_within_supply(&ra, &rb, &rows);
    assert!(busiest > 0.9 * SUPPLY_LPM, "busiest {busiest}");
    // b was served over the network, every message of it well-formed.
    let bridge = json(&rb.join("pump-bridge.json"));
    assert!(bridge["sent"].as_u64().unwrap() > 1000, "{bridge}");
    assert!(bridge["received"].as_u64().unwrap() > 1000, "{bridge}");
    assert_eq!(
        (&bridge["malformed"], &bridge["stale"]),
        (&0.into(), &0.into())
    );
    let end = &json(&dir.join("pump/arbiter.json"))["beside"];
    assert!(end["received"].as_u64().unwrap() > 1000, "{end}");
    assert_eq!(end["malformed"], 0, "{end}");
    let share = json(&rb.join("pump-share.json"));
    assert_eq!(share["lapsed_cycles"], 0, "{share}");
    assert!(share["limit_max_lpm"].as_f64().unwrap() > 20.0, "{share}");
    assert_resim_equal(&rb);
}
