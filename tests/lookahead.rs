//! Look-ahead scaling (`[scaling] mode = "lookahead"`) against the paper's
//! pointwise rule and the offline time-optimal plan, on the default path and
//! on a path where a valve limit binds and the slew moves.

use flowbound::plan;
use flowbound::simulate::{Lockstep, Run, path_accels, run};
use flowbound_flow::Mode;
use flowbound_model::Config;
use flowbound_model::config::{DEFAULT_TOML, ScalingMode};

fn config(text: &str) -> Config {
    Config::from_toml_str(text, "test.toml").unwrap()
}

/// A square whose corners swing the slew (x changes), with the slew valve
/// cut to 8 l/min per side so that its limit binds.
fn slew_config() -> Config {
    let text = DEFAULT_TOML
        .replacen(
            "corners_m = [[0.0, 3.4, -2.2], [0.0, 4.9, -2.2], [0.0, 4.9, -0.7], [0.0, 3.4, -0.7]]",
            "corners_m = [[0.0, 3.4, -2.2], [1.2, 4.4, -2.2], [1.2, 4.4, -0.9], [0.0, 3.4, -0.9]]",
            1,
        )
        .replacen("valve_a_limit_lpm = 60.0", "valve_a_limit_lpm = 8.0", 1)
        .replacen("valve_b_limit_lpm = 60.0", "valve_b_limit_lpm = 8.0", 1);
    assert_ne!(text, DEFAULT_TOML);
    config(&text)
}

fn with_mode(c: &Config, mode: ScalingMode, factor: f64, accel: f64) -> Config {
    let mut c = c.clone();
    c.scaling.mode = mode;
    c.scaling.max_speed_factor = factor;
    c.scaling.max_path_accel = accel;
    c
}

/// The flow bound on every row: the total within the pump limit, each valve
/// side within its limit.
fn assert_flow_bound(c: &Config, r: &Run) {
    let j = c.joints.list();
    let a: Vec<f64> = j.iter().map(|j| j.valve_a_limit_lpm).collect();
    let b: Vec<f64> = j.iter().map(|j| j.valve_b_limit_lpm).collect();
    for row in &r.rows {
        assert!(
            row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9),
            "tick {}: total {} > {}",
            row.tick,
            row.flow_cmd_total_lpm,
            row.pump_limit_lpm
        );
        for i in 0..4 {
            let q = row.flow_req_lpm[i] * row.s_dot;
            let limit = if row.flow_req_lpm[i] > 0.0 {
                a[i]
            } else {
                b[i]
            };
            assert!(
                q.abs() <= limit * (1.0 + 1e-9) + 1e-9,
                "tick {}: valve {i} {q} > {limit}",
                row.tick
            );
        }
    }
}

/// |s̈| ≤ max_path_accel on every row but the counted safety events.
fn assert_accel_bound(c: &Config, r: &Run) {
    let a = c.scaling.max_path_accel;
    let dt = c.boom().dt_s;
    for (k, acc) in path_accels(dt, &r.rows).enumerate() {
        let row = &r.rows[k + 1];
        if !row.safety_event {
            assert!(
                acc.abs() <= a * (1.0 + 1e-6),
                "tick {}: s̈ = {acc}",
                row.tick
            );
        }
    }
    assert_eq!(
        r.summary.safety_events,
        r.rows.iter().filter(|r| r.safety_event).count()
    );
}

fn acceptance(base: &Config, name: &str) {
    let pointwise = run(
        &with_mode(base, ScalingMode::Pointwise, 1.0, 2.0),
        Mode::Scaled,
    )
    .unwrap();
    assert!(pointwise.summary.completed);
    for factor in [1.0, 1.5] {
        let c = with_mode(base, ScalingMode::Lookahead, factor, 2.0);
        let r = run(&c, Mode::Scaled).unwrap();
        assert!(r.summary.completed, "{name} factor {factor}");
        assert_flow_bound(&c, &r);
        assert_accel_bound(&c, &r);
        let optimum = plan::plan(&c).unwrap().min_time_s();
        let t = r.summary.completion_time_s;
        assert!(
            t <= optimum * 1.03 && t >= optimum * 0.97,
            "{name} factor {factor}: {t} s vs plan {optimum} s"
        );
        // With the valves' lag compensated (`[valve_control] lead_time_s`),
        // going faster costs no accuracy.
        assert!(
            r.summary.max_err_mm <= pointwise.summary.max_err_mm,
            "{name} factor {factor}: tracking error {} > pointwise {}",
            r.summary.max_err_mm,
            pointwise.summary.max_err_mm
        );
        if factor == 1.0 {
            assert!(r.summary.max_path_jerk < pointwise.summary.max_path_jerk);
        } else {
            assert!(
                t < pointwise.summary.completion_time_s,
                "{name}: the speed-up is faster"
            );
            assert!(
                r.rows.iter().any(|row| row.s_dot > 1.2),
                "{name}: it used the spare flow"
            );
        }
    }
}

#[test]
fn lookahead_on_the_default_path() {
    acceptance(&Config::embedded_default(), "default");
}

#[test]
fn lookahead_where_a_valve_limit_binds_and_the_slew_moves() {
    let base = slew_config();
    // The slew's valve limit does bind on this path.
    let pw = run(&base, Mode::Scaled).unwrap();
    assert!(
        pw.rows
            .iter()
            .any(|r| r.flow_req_lpm[0].abs() * r.s_dot >= 8.0 * (1.0 - 1e-6))
    );
    acceptance(&base, "slew");
}

#[test]
fn factor_one_unbounded_acceleration_equals_pointwise_row_for_row() {
    for base in [Config::embedded_default(), slew_config()] {
        let pointwise = run(&base, Mode::Scaled).unwrap();
        let c = with_mode(&base, ScalingMode::Lookahead, 1.0, f64::INFINITY);
        let lookahead = run(&c, Mode::Scaled).unwrap();
        assert_eq!(pointwise.rows.len(), lookahead.rows.len());
        for (a, b) in pointwise.rows.iter().zip(&lookahead.rows) {
            assert_eq!(a, b, "tick {}", a.tick);
        }
    }
}

#[test]
fn unbounded_acceleration_is_accepted_as_inf_in_toml() {
    let c = config(&DEFAULT_TOML.replacen("max_path_accel = 2.0", "max_path_accel = inf", 1));
    assert!(c.scaling.max_path_accel.is_infinite());
}

#[test]
fn invalid_scaling_values_exit_2_naming_the_key() {
    let dir = crate::common::TempDir::new("scaling-config");
    for (from, to, key) in [
        (
            "max_path_accel = 2.0",
            "max_path_accel = 0.0",
            "scaling.max_path_accel",
        ),
        (
            "max_path_accel = 2.0",
            "max_path_accel = -1.0",
            "scaling.max_path_accel",
        ),
        (
            "max_speed_factor = 1.0",
            "max_speed_factor = 0.9",
            "scaling.max_speed_factor",
        ),
        ("mode = \"pointwise\"", "mode = \"fastest\"", "scaling.mode"),
    ] {
        let path = dir.join("bad.toml");
        std::fs::write(&path, crate::common::default_config_with(from, to)).unwrap();
        let o = crate::common::run(&["check-config", path.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{to}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(key) && err.contains("bad.toml"), "{to}: {err}");
    }
}

#[test]
fn no_allocation_per_cycle_in_lookahead() {
    let c = with_mode(
        &Config::embedded_default(),
        ScalingMode::Lookahead,
        1.5,
        2.0,
    );
    let mut sim = Lockstep::new(&c, Mode::Scaled).unwrap();
    for _ in 0..100 {
        sim.step();
    }
    let before = flowbound_sys::alloc::thread_allocations();
    for _ in 0..5000 {
        sim.step();
    }
    assert_eq!(flowbound_sys::alloc::thread_allocations() - before, 0);
}

#[test]
fn plan_writes_its_curve_and_prints_the_minimum_time() {
    let dir = crate::common::TempDir::new("plan");
    let out = dir.join("plan");
    let o = crate::common::run(&["plan", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("minimum time"), "{text}");
    let csv = std::fs::read_to_string(out.join("plan.csv")).unwrap();
    assert!(csv.starts_with("s,s_dot_max,s_dot,t_s\n"));
    assert!(csv.lines().count() > 18_000);
    assert!(out.join("plan.png").exists());
}
