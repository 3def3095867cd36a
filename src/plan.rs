//! `flowbound plan`: the offline time-optimal reference along the configured
//! path — the flow-limited velocity curve and the minimum-time profile under
//! the speed factor and the path-acceleration bound — and the comparison of
//! the paper's pointwise scaling with the look-ahead against it.

use std::io::Write;
use std::path::Path;

use flowbound_flow::Mode;
use flowbound_flow::lookahead::{Profile, limit_curve, time_optimal};
use flowbound_model::config::{Config, ScalingMode};

use crate::simulate::{self, Run, SimError};

/// The grid step of the plan, s of path: one control period.
pub fn grid_step(config: &Config) -> f64 {
    config.boom().dt_s
}

/// The plan of `config`: the minimum-time profile under `[scaling]
/// max_speed_factor` and `max_path_accel`. A time-varying pump limit is
/// taken at its lowest (conservative: the plan never assumes more flow
/// than the schedule ever gives).
pub fn plan(config: &Config) -> Result<Profile, SimError> {
    let boom = config.boom();
    let q0 = simulate::start_pose(config, &boom)?;
    let ds = grid_step(config);
    let curve = limit_curve(&boom, &config.ik, q0, boom.pump_limit.min_m3s(), ds);
    let sc = &config.scaling;
    Ok(time_optimal(
        &curve,
        ds,
        sc.max_speed_factor,
        sc.max_path_accel,
        1.0f64.min(sc.max_speed_factor),
    ))
}

/// Writes `plan.csv`: `s, s_dot_max, s_dot, t_s`.
pub fn write_csv(path: &Path, profile: &Profile) -> std::io::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "s,s_dot_max,s_dot,t_s")?;
    for k in 0..profile.s_dot.len() {
        writeln!(
            w,
            "{:?},{:?},{:?},{:?}",
            k as f64 * profile.ds,
            profile.limit[k],
            profile.s_dot[k],
            profile.t_s[k]
        )?;
    }
    w.flush()
}

/// `config` with the look-ahead on at `factor`.
pub fn lookahead_config(config: &Config, factor: f64) -> Config {
    let mut c = config.clone();
    c.scaling.mode = ScalingMode::Lookahead;
    c.scaling.max_speed_factor = factor;
    c
}

/// One line of the comparison table.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Row {
    /// What ran.
    pub name: String,
    /// Completion time, s.
    pub completion_s: f64,
    /// Peak commanded total flow, l/min (NaN for the plan).
    pub peak_commanded_lpm: f64,
    /// Largest |s̈|, 1/s².
    pub max_path_accel: f64,
    /// Largest |d³s/dt³|, 1/s³.
    pub max_path_jerk: f64,
    /// Largest tracking error, mm (NaN for the plan).
    pub max_err_mm: f64,
    /// Safety events counted.
    pub safety_events: usize,
}

/// The comparison row of a simulated run.
pub fn row(name: &str, run: &Run) -> Row {
    let s = &run.summary;
    Row {
        name: name.into(),
        completion_s: s.completion_time_s,
        peak_commanded_lpm: s.peak_commanded_lpm,
        max_path_accel: s.max_path_accel,
        max_path_jerk: s.max_path_jerk,
        max_err_mm: s.max_err_mm,
        safety_events: s.safety_events,
    }
}

/// The plan's own row (its |s̈| from the grid).
pub fn plan_row(name: &str, p: &Profile) -> Row {
    let acc: Vec<f64> = (1..p.s_dot.len())
        .map(|k| (p.s_dot[k].powi(2) - p.s_dot[k - 1].powi(2)) / (2.0 * p.ds))
        .collect();
    let dts: Vec<f64> = (1..p.t_s.len()).map(|k| p.t_s[k] - p.t_s[k - 1]).collect();
    let jerk = (1..acc.len())
        .map(|k| ((acc[k] - acc[k - 1]) / dts[k].max(1e-12)).abs())
        .fold(0.0, f64::max);
    Row {
        name: name.into(),
        completion_s: p.min_time_s(),
        peak_commanded_lpm: f64::NAN,
        max_path_accel: acc.iter().map(|a| a.abs()).fold(0.0, f64::max),
        max_path_jerk: jerk,
        max_err_mm: f64::NAN,
        safety_events: 0,
    }
}

/// The comparison table as Markdown.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| run | completion (s) | peak commanded flow (l/min) | max \\|s̈\\| (1/s²) | max jerk of s (1/s³) | max tracking error (mm) | safety events |\n| --- | --- | --- | --- | --- | --- | --- |\n",
    );
    let f = |v: f64, d: usize| {
        if v.is_nan() {
            "–".to_string()
        } else {
            format!("{v:.d$}")
        }
    };
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            r.name,
            f(r.completion_s, 3),
            f(r.peak_commanded_lpm, 1),
            f(r.max_path_accel, 2),
            f(r.max_path_jerk, 0),
            f(r.max_err_mm, 1),
            r.safety_events
        );
    }
    s
}

/// What [`compare`] returns: the table rows, the named runs, the named plans.
pub type Comparison = (Vec<Row>, Vec<(String, Run)>, Vec<(String, Profile)>);

/// Runs the paper's scaling and the look-ahead at factor 1 and 1.5 on
/// `config` (its `max_path_accel`), with the plans, for the README table.
pub fn compare(config: &Config) -> Result<Comparison, SimError> {
    let mut pointwise = config.clone();
    pointwise.scaling.mode = ScalingMode::Pointwise;
    let mut runs = vec![(
        "pointwise (paper)".to_string(),
        simulate::run(&pointwise, Mode::Scaled)?,
    )];
    let mut plans = Vec::new();
    for factor in [1.0, 1.5] {
        let c = lookahead_config(config, factor);
        runs.push((
            format!("lookahead, factor {factor}"),
            simulate::run(&c, Mode::Scaled)?,
        ));
        plans.push((format!("plan optimum, factor {factor}"), plan(&c)?));
    }
    let mut rows: Vec<Row> = runs.iter().map(|(n, r)| row(n, r)).collect();
    rows.extend(plans.iter().map(|(n, p)| plan_row(n, p)));
    Ok((rows, runs, plans))
}
