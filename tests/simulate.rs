//! The offline simulation reproduces the paper's study (issue acceptance),
//! checked on the trace, never on wall-clock time.

use flowbound::simulate::{Lockstep, Run, run};
use flowbound_flow::Mode;
use flowbound_model::Config;
use std::sync::OnceLock;

fn runs() -> &'static (Run, Run) {
    static RUNS: OnceLock<(Run, Run)> = OnceLock::new();
    RUNS.get_or_init(|| {
        let c = Config::embedded_default();
        (
            run(&c, Mode::Scaled).unwrap(),
            run(&c, Mode::Unscaled).unwrap(),
        )
    })
}

#[test]
fn unscaled_completes_in_nominal_time_and_demands_too_much() {
    let (_, unscaled) = runs();
    let s = &unscaled.summary;
    assert!(s.completed);
    assert!(
        (s.completion_time_s - 18.0).abs() <= 0.001 + 1e-9,
        "{}",
        s.completion_time_s
    );
    assert!(s.peak_required_lpm >= 240.0, "{}", s.peak_required_lpm);
    // The pump runs at its limit (within 0.5 %: the lead of the valve
    // controller keeps the saturated spools from asking for the last few
    // tenths of a l/min).
    assert!(s.peak_pump_lpm >= 180.0 * 0.995, "{}", s.peak_pump_lpm);
}

#[test]
fn scaled_holds_the_limit_on_every_row_and_takes_longer() {
    let (scaled, _) = runs();
    for r in &scaled.rows {
        assert!(
            r.flow_cmd_total_lpm <= r.pump_limit_lpm * (1.0 + 1e-9),
            "t={} {}",
            r.t_s,
            r.flow_cmd_total_lpm
        );
        assert!((0.0..=1.0).contains(&r.s_dot));
    }
    let s = &scaled.summary;
    assert!(s.completed);
    assert!(s.completion_time_s > 18.0 + 0.1, "{}", s.completion_time_s);
    // The limit is used, not just respected.
    assert!(s.peak_commanded_lpm >= 120.0 * (1.0 - 1e-9));
}

#[test]
fn segment_two_is_slowed_most() {
    let (scaled, _) = runs();
    let seg = &scaled.summary.segments;
    assert_eq!(seg.len(), 4);
    for k in [0, 2, 3] {
        assert!(seg[1].mean_s_dot < seg[k].mean_s_dot, "{seg:?}");
    }
}

#[test]
fn tracking_error_comes_from_flow_division() {
    let (scaled, unscaled) = runs();
    let (es, eu) = (scaled.summary.max_err_mm, unscaled.summary.max_err_mm);
    assert!(es <= 73.0, "scaled max error {es} mm");
    assert!(eu >= 4.0 * es, "unscaled {eu} mm vs scaled {es} mm");
}

#[test]
fn required_flow_is_scaled_consistently() {
    let (scaled, _) = runs();
    for r in &scaled.rows {
        let sum: f64 = r.flow_req_lpm.iter().map(|f| f.abs()).sum();
        assert!((sum - r.flow_req_total_lpm).abs() <= 1e-9 * (1.0 + sum));
        assert!(
            (r.flow_cmd_total_lpm - r.s_dot * r.flow_req_total_lpm).abs() <= 1e-9 * (1.0 + sum)
        );
        for i in 0..4 {
            assert!((r.qd_cmd[i] - r.s_dot * r.qd_req[i]).abs() <= 1e-12);
        }
    }
}

#[test]
fn deterministic() {
    let c = Config::embedded_default();
    let a = run(&c, Mode::Scaled).unwrap();
    assert_eq!(a.rows, runs().0.rows);
}

#[test]
fn no_allocation_in_the_lockstep_cycle() {
    let c = Config::embedded_default();
    let mut sim = Lockstep::new(&c, Mode::Scaled).unwrap();
    for _ in 0..100 {
        sim.step();
    }
    // The counter sees allocations on this thread.
    let probe = flowbound_alloc_count();
    drop(std::hint::black_box(vec![0u8; 16]));
    assert_eq!(flowbound_alloc_count(), probe + 1);
    let before = flowbound_alloc_count();
    for _ in 0..5000 {
        std::hint::black_box(sim.step());
    }
    assert_eq!(
        flowbound_alloc_count() - before,
        0,
        "the stage steps allocated"
    );
}

fn flowbound_alloc_count() -> u64 {
    flowbound_sys::alloc::thread_allocations()
}

#[test]
fn time_varying_pump_limit_is_enforced() {
    let text = flowbound_model::config::DEFAULT_TOML.replacen(
        "limit_lpm = 120.0",
        "limit_lpm = 120.0\nlimit_schedule = [[0.0, 120.0], [6.0, 120.0], [8.0, 70.0], [14.0, 70.0], [15.0, 150.0]]",
        1,
    );
    let c = Config::from_toml_str(&text, "schedule.toml").unwrap();
    let r = run(&c, Mode::Scaled).unwrap();
    assert!(r.summary.completed);
    let mut tight_at_70 = false;
    for row in &r.rows {
        let expected = if row.t_s <= 6.0 {
            120.0
        } else if row.t_s <= 8.0 {
            120.0 - 25.0 * (row.t_s - 6.0)
        } else if row.t_s <= 14.0 {
            70.0
        } else if row.t_s <= 15.0 {
            70.0 + 80.0 * (row.t_s - 14.0)
        } else {
            150.0
        };
        assert!(
            (row.pump_limit_lpm - expected).abs() < 1e-6,
            "t={} limit {}",
            row.t_s,
            row.pump_limit_lpm
        );
        assert!(row.flow_cmd_total_lpm <= row.pump_limit_lpm * (1.0 + 1e-9));
        tight_at_70 |=
            (8.0..14.0).contains(&row.t_s) && (row.flow_cmd_total_lpm - 70.0).abs() < 1e-6;
    }
    assert!(tight_at_70, "the lower limit is used while it holds");
    // A lower limit for part of the run makes it slower than the constant 120.
    assert!(r.summary.completion_time_s > runs().0.summary.completion_time_s);
}
