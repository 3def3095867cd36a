//! The supply as a machine has it (docs/supply.md), checked from what the
//! recording says happened: the joint states' chamber pressures and the
//! diagnostics' flows as recorded, the load-sensing pressure and the power
//! recomputed from them here with the file's numbers (read with `toml`, not
//! `flowbound_model`), against the file's drive power and efficiency; the
//! engine's stall from the states, the trace and the events.

use std::collections::HashMap;

use flowbound_messages::{FlowDiagnostics, JointState};

use crate::common::{
    TempDir, assert_recording_matches, events, launch, paired_launches, run, run_at_once, trace,
};

/// The engine machine's file.
fn engine_file() -> String {
    format!("{}/config/x88-engine.toml", env!("CARGO_MANIFEST_DIR"))
}

/// The file's numbers this checker needs, read on its own.
struct File {
    power_w: f64,
    efficiency: f64,
    margin_pa: f64,
    relief_pa: f64,
    cutoff_pa: f64,
    band_pa: f64,
    /// The engine's power at rated speed, W (the torque curve's last point
    /// is the rated speed's).
    engine_rated_w: f64,
    stall_rpm: f64,
}

const PA_PER_BAR: f64 = 1e5;
/// No flow: below it an actuator is not moving (m³/s).
const MOVING_M3S: f64 = 1e-11;

fn read_file(text: &str) -> File {
    let v: toml::Value = toml::from_str(text).unwrap();
    let num = |v: &toml::Value| {
        v.as_float()
            .unwrap_or_else(|| v.as_integer().unwrap() as f64)
    };
    let pump = &v["pump"];
    let engine = &pump["engine"];
    let curve = engine["torque_curve"].as_array().unwrap();
    let rated = num(&engine["rated_rpm"]);
    let last = curve.last().unwrap().as_array().unwrap();
    assert_eq!(num(&last[0]), rated, "the curve ends at the rated speed");
    File {
        power_w: num(&pump["drive_power_kw"]) * 1e3,
        efficiency: num(&pump["efficiency"]),
        margin_pa: num(&pump["ls_margin_bar"]) * PA_PER_BAR,
        relief_pa: num(&pump["max_pressure_bar"]) * PA_PER_BAR,
        cutoff_pa: num(&pump["cutoff_bar"]) * PA_PER_BAR,
        band_pa: num(&pump["cutoff_band_bar"]) * PA_PER_BAR,
        engine_rated_w: num(&last[1]) * rated * std::f64::consts::TAU / 60.0,
        stall_rpm: num(&engine["stall_rpm"]),
    }
}

impl File {
    /// The load-sensing pressure of a cycle: the highest pressure of the
    /// chamber each moving actuator feeds, plus the margin, at most relief.
    fn ls_pressure(&self, state: &JointState, d: &FlowDiagnostics) -> f64 {
        let n = state.header.joint_count as usize;
        let mut load: f64 = 0.0;
        for j in 0..n {
            if d.flow_req_m3s[j] > MOVING_M3S {
                load = load.max(state.pressure_a_pa[j]);
            } else if d.flow_req_m3s[j] < -MOVING_M3S {
                load = load.max(state.pressure_b_pa[j]);
            }
        }
        (load + self.margin_pa).min(self.relief_pa)
    }
}

/// What a run's recording says, cycle by cycle.
struct Checked {
    rows: usize,
    /// Largest commanded flow × pressure / (P·η).
    max_power_ratio: f64,
    /// Largest delivered pump flow × pressure / η, W.
    max_delivered_w: f64,
    /// Rows at or above the cut-off, and of them any with commanded flow.
    at_cutoff: usize,
    flow_at_cutoff: usize,
    /// Rows in the destroke band whose commanded flow exceeds its share.
    over_band: usize,
    /// The first tick whose state says the engine stalled.
    stalled_at: Option<u64>,
    /// States after it with pump flow.
    flow_after_stall: usize,
}

/// The joint states and diagnostics of the run in `dir`, from its
/// recording's topic channels.
fn recorded(dir: &std::path::Path) -> (Vec<JointState>, Vec<FlowDiagnostics>) {
    // Every message of the run (a recording of the decisions, the default,
    // has them regenerated).
    let inputs = crate::common::recorded_inputs(dir);
    (inputs.states, inputs.diagnostics)
}

/// Recomputes every cycle of the run in `dir` against `file`.
fn check(dir: &std::path::Path, file: &File, capacity_m3s: f64) -> Checked {
    let (states, diagnostics) = recorded(dir);
    let by_tick: HashMap<u64, JointState> = states.iter().map(|s| (s.header.tick, *s)).collect();
    let mut c = Checked {
        rows: 0,
        max_power_ratio: 0.0,
        max_delivered_w: 0.0,
        at_cutoff: 0,
        flow_at_cutoff: 0,
        over_band: 0,
        stalled_at: None,
        flow_after_stall: 0,
    };
    for d in &diagnostics {
        let tick = d.header.tick;
        let Some(state) = by_tick.get(&tick).filter(|s| s.valid != 0) else {
            continue;
        };
        c.rows += 1;
        let p = file.ls_pressure(state, d);
        assert!(
            (p - d.pump_pressure_pa).abs() <= 1e-9 * p,
            "tick {tick}: the recorded pressure {} is not the frame's {p}",
            d.pump_pressure_pa
        );
        c.max_power_ratio = c
            .max_power_ratio
            .max(d.flow_cmd_total_m3s * p / (file.power_w * file.efficiency));
        c.max_delivered_w = c
            .max_delivered_w
            .max(state.pump_flow_m3s * p / file.efficiency);
        if p >= file.cutoff_pa {
            c.at_cutoff += 1;
            c.flow_at_cutoff += (d.flow_cmd_total_m3s > 0.0) as usize;
        } else if p > file.cutoff_pa - file.band_pa {
            let share = capacity_m3s * (file.cutoff_pa - p) / file.band_pa;
            c.over_band += (d.flow_cmd_total_m3s > share * (1.0 + 1e-9)) as usize;
        }
    }
    for f in &states {
        if f.engine_state == 2 {
            c.stalled_at.get_or_insert(f.header.tick);
            // The frame of the stall's own step may still carry its flow.
            if f.header.tick > c.stalled_at.unwrap() && f.pump_flow_m3s > 0.0 {
                c.flow_after_stall += 1;
            }
        }
    }
    assert!(c.rows > 1000, "{} rows checked", c.rows);
    c
}

/// The pump's capacity in the file: displacement × rated speed × η_vol.
fn capacity_m3s(text: &str) -> f64 {
    let v: toml::Value = toml::from_str(text).unwrap();
    let pump = &v["pump"];
    pump["displacement_cm3"].as_float().unwrap()
        * 1e-6
        * pump["engine"]["rated_rpm"].as_float().unwrap()
        / 60.0
        * pump["volumetric_efficiency"].as_float().unwrap()
}

/// `flowbound simulate --mode scaled` of `text` in `dir`.
fn simulate(dir: &TempDir, name: &str, text: &str) -> (std::process::Output, std::path::PathBuf) {
    let config = dir.join(&format!("{name}.toml"));
    std::fs::write(&config, text).unwrap();
    let out = dir.join(name);
    let o = run(&[
        "simulate",
        "--mode",
        "scaled",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    (o, out.join("scaled"))
}

#[test]
fn the_supply_bound_keeps_the_engine_running_and_the_flow_bound_stalls_it() {
    let text = std::fs::read_to_string(engine_file()).unwrap();
    let file = read_file(&text);
    let dir = TempDir::new("supply-engine");
    // The shipped machine: the supply bound.
    let (o, supply) = simulate(&dir, "supply", &text);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c = check(&supply, &file, capacity_m3s(&text));
    assert!(
        c.max_power_ratio <= 1.0 + 1e-9,
        "commanded flow × pressure reached {} × P·η",
        c.max_power_ratio
    );
    // The bound is active (the power limits part of the path) …
    assert!(c.max_power_ratio > 0.999, "{}", c.max_power_ratio);
    // … and what the pump delivered (the valve stage's correction on top)
    // stays within what the engine has.
    assert!(
        c.max_delivered_w <= file.engine_rated_w,
        "{} W delivered, the engine has {} W",
        c.max_delivered_w,
        file.engine_rated_w
    );
    assert_eq!(c.stalled_at, None);
    let rows = trace(&supply);
    assert!(rows.iter().all(|r| r.engine_state == 1));
    let min_rpm = rows
        .iter()
        .map(|r| r.engine_rpm)
        .fold(f64::INFINITY, f64::min);
    assert!(min_rpm > file.stall_rpm, "{min_rpm} rpm");
    assert!(
        rows.iter().any(|r| r.supply_bound == 1),
        "the power bound is used"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(supply.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["completed"], true);
    assert!(summary["supply"]["engine_stalled_at_s"].is_null());

    // The same machine with the flow bound alone: the engine stalls.
    let flow_text = text.replacen("bound = \"supply\"", "bound = \"flow\"", 1);
    assert_ne!(flow_text, text);
    let (o, flow) = simulate(&dir, "flow", &flow_text);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("the engine stalled at"), "{stderr}");
    let c = check(&flow, &file, capacity_m3s(&text));
    assert!(
        c.max_power_ratio > 1.1,
        "the flow bound asks more than the drive: {}",
        c.max_power_ratio
    );
    let stall = c.stalled_at.expect("the frames say the engine stalled");
    assert_eq!(c.flow_after_stall, 0, "no flow after the stall");
    // The trace says so from the stall on, and the boom stops.
    let rows = trace(&flow);
    let first = rows.iter().position(|r| r.engine_state == 2).unwrap();
    assert!(rows[first..].iter().all(|r| r.engine_state == 2));
    assert!(rows[first + 1..].iter().all(|r| r.pump_flow_lpm == 0.0));
    assert_eq!(rows[first].tick, stall);
    let q = rows[first + 1].q;
    assert!(
        rows[first + 1..].iter().all(|r| r.q == q),
        "the boom stands"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(flow.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["completed"], false);
    assert!(summary["supply"]["engine_stalled_at_s"].as_f64().is_some());
    assert!(
        events(&flow)
            .iter()
            .any(|e| e.contains("the engine stalled")),
        "an event"
    );
}

#[test]
fn at_the_cut_off_no_flow_is_commanded() {
    // A cut-off the shipped path's lift reaches: 100 bar (its load plus the
    // margin is above it in the second segment).
    let text = std::fs::read_to_string(engine_file()).unwrap().replacen(
        "cutoff_bar = 200.0",
        "cutoff_bar = 100.0",
        1,
    );
    let file = read_file(&text);
    assert_eq!(file.cutoff_pa, 100e5);
    let dir = TempDir::new("supply-cutoff");
    let (o, out) = simulate(&dir, "cutoff", &text);
    // The path stops where the load needs more than the cut-off.
    assert!(!o.status.success());
    let c = check(&out, &file, capacity_m3s(&text));
    assert!(c.at_cutoff > 100, "{} rows at the cut-off", c.at_cutoff);
    assert_eq!(c.flow_at_cutoff, 0, "flow commanded at the cut-off");
    assert_eq!(c.over_band, 0, "flow above the destroke in the band");
    let rows = trace(&out);
    assert!(
        rows.iter().any(|r| r.supply_bound == 2),
        "the pressure bound is used"
    );
}

/// The real stack on the engine machine, two launches at once: the supply
/// bound's first 10 s (through the heavy lift of segment 2) keep every
/// row's commanded power within the drive and the engine running; the flow
/// bound stalls it, and the launch ends a second after the stall by itself.
#[test]
fn launched_the_supply_bound_holds_and_the_flow_bound_stalls_the_engine() {
    let _paired = paired_launches(2);
    let text = std::fs::read_to_string(engine_file()).unwrap();
    let file = read_file(&text);
    let dir = TempDir::new("supply-launch");
    let flow_text = text.replacen("bound = \"supply\"", "bound = \"flow\"", 1);
    let runs = run_at_once(
        2,
        [("supply", text.clone(), true), ("flow", flow_text, false)].map(|(name, text, timed)| {
            let config = dir.join(&format!("{name}.toml"));
            std::fs::write(&config, text).unwrap();
            let out = dir.join(name);
            move || {
                let mut args = vec!["--config".to_string(), config.display().to_string()];
                if timed {
                    args.extend(["--duration".into(), "10".into()]);
                }
                let args: Vec<&str> = args.iter().map(String::as_str).collect();
                let o = launch(&out, &args);
                (name, out, o)
            }
        }),
    );
    for (name, out, o) in runs {
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code().is_some(), "{name}: {stderr}");
        assert_recording_matches(&out);
        let c = check(&out, &file, capacity_m3s(&text));
        let rows = trace(&out);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        if name == "supply" {
            assert!(o.status.success(), "{stderr}");
            assert!(c.max_power_ratio <= 1.0 + 1e-9, "{}", c.max_power_ratio);
            assert!(
                rows.iter().any(|r| r.supply_bound == 1),
                "the power bound is used"
            );
            assert_eq!(c.stalled_at, None);
            assert!(rows.iter().all(|r| r.engine_state == 1));
        } else {
            assert!(c.max_power_ratio > 1.1, "{}", c.max_power_ratio);
            let stall = c.stalled_at.expect("the engine stalled");
            assert_eq!(c.flow_after_stall, 0);
            // Ended by itself: a second of the stopped boom after the stall.
            let last = rows.last().unwrap().tick;
            assert!(
                last >= stall + 1000 && last < stall + 3000,
                "{stall} → {last}"
            );
            assert!(summary["supply"]["engine_stalled_at_s"].as_f64().is_some());
            assert!(
                events(&out)
                    .iter()
                    .any(|e| e.contains("the engine stalled"))
            );
        }
    }
}

/// The supply's bounds, the engine and its stall add no allocation to the
/// cycle: the flow-only engine machine stepped through its stall.
#[test]
fn no_allocation_in_the_cycle_of_an_engine_that_lugs_and_stalls() {
    use flowbound::simulate::Lockstep;
    let text = std::fs::read_to_string(engine_file()).unwrap().replacen(
        "bound = \"supply\"",
        "bound = \"flow\"",
        1,
    );
    let c = flowbound_model::Config::from_toml_str(&text, "engine-flow.toml").unwrap();
    let mut sim = Lockstep::new(&c, flowbound_flow::Mode::Scaled).unwrap();
    for _ in 0..100 {
        sim.step();
    }
    let before = flowbound_sys::alloc::thread_allocations();
    for _ in 0..10_000 {
        std::hint::black_box(sim.step());
    }
    assert_eq!(flowbound_sys::alloc::thread_allocations() - before, 0);
    assert!(
        sim.plant().engine_stalled_at().is_some(),
        "the steps went through the stall"
    );
}
