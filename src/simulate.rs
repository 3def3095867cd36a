//! The offline simulation: the five stage `step`s called in order in one process,
//! no IPC, deterministic.
//!
//! The timing is the multi-process stack's: the valve command computed from
//! sensor frame k reaches the plant at tick k+1, and the inverse kinematics
//! of tick k uses the path parameter the flow stage published at tick k−1. So
//! a multi-process run with no missed deadline reproduces this one value for
//! value.

use flowbound_chain::chain::Chain;
use flowbound_flow::Mode;
use flowbound_messages::{MAX_JOINTS, SensorFrame};
use flowbound_model::config::{Boom, Config};
use flowbound_plant::PlantSim;
use flowbound_stage::{StageContext, Stamper};
use serde::Serialize;

use flowbound_chain::trace::TraceRow;
use flowbound_record::channels::Cycle;

/// A run stops without completing after this many times the nominal path time.
pub const TIMEOUT_FACTOR: f64 = 4.0;

/// A run whose engine stalled stops this long after the stall, s: enough
/// for the trace to show the boom standing; a stalled engine does not
/// restart.
pub const AFTER_STALL_S: f64 = 1.0;

/// Errors setting up a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The path's first corner cannot be reached from the home pose.
    #[error(transparent)]
    UnreachableStart(#[from] flowbound_ik::UnreachableStart),
    /// A stage could not be built.
    #[error("{0}")]
    Build(#[from] flowbound_stage::BuildError),
}

/// The pose at which the boom starts: the home pose moved onto the path start
/// by the inverse kinematics' own pseudo-inverse.
pub fn start_pose(config: &Config, boom: &Boom) -> Result<[f64; MAX_JOINTS], SimError> {
    Ok(flowbound_ik::start_pose(boom, &config.ik)?)
}

/// The plant and the four stages called in order ([`Chain`]), in virtual
/// time: the same stage code, policies and header stamping as every
/// deployment of the stack.
pub struct Lockstep {
    boom: Boom,
    plant: PlantSim,
    chain: Chain,
    frame: SensorFrame,
    frame_stamper: Stamper,
    tick: u64,
}

impl Lockstep {
    /// All stages built from `config`, the boom at rest at the path start.
    pub fn new(config: &Config, mode: Mode) -> Result<Self, SimError> {
        let ctx = StageContext::new(config.clone());
        let boom = ctx.boom.clone();
        let q0 = start_pose(config, &boom)?;
        let plant = PlantSim::new(config, &boom, q0);
        let frame = plant.frame();
        Ok(Lockstep {
            chain: Chain::for_mode(&ctx, mode)?,
            plant,
            frame,
            boom,
            frame_stamper: Stamper::default(),
            tick: 0,
        })
    }

    /// The boom in SI.
    pub fn boom(&self) -> &Boom {
        &self.boom
    }

    /// The simulated plant (for inspection).
    pub fn plant(&self) -> &PlantSim {
        &self.plant
    }

    /// The stages (for inspection).
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// The messages of the last cycle [`Lockstep::step`] ran.
    pub fn last_cycle(&self) -> Cycle {
        let c = &self.chain;
        Cycle {
            state: *c.state(),
            demand: *c.demand(),
            progress: *c.progress(),
            command: *c.command(),
            diagnostics: *c.diagnostics(),
            valve: *c.valve_command(),
        }
    }

    /// One control cycle: the stages on the current frame, then the plant
    /// advanced with the resulting valve command. Returns the cycle's row and
    /// whether the path is complete. No allocation.
    pub fn step(&mut self) -> (TraceRow, bool) {
        let now_ns = (self.tick as f64 * self.boom.dt_s * 1e9) as u64;
        self.frame_stamper
            .stamp_origin(&mut self.frame, self.tick, now_ns);
        self.chain.cycle(&self.frame, now_ns);
        let c = &self.chain;
        let row = TraceRow::from_messages(
            self.boom.dt_s,
            c.state(),
            c.demand(),
            c.command(),
            c.diagnostics(),
            c.valve_command(),
        );
        self.frame = self.plant.step(c.valve_command());
        self.tick += 1;
        (row, c.progress().complete != 0)
    }
}

/// Per-segment statistics.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SegmentSummary {
    /// Segment number, 1-based (as in the paper).
    pub segment: usize,
    /// Mean `s_dot` while the segment moves (rests excluded).
    pub mean_s_dot: f64,
    /// Wall time spent moving along the segment, s.
    pub duration_s: f64,
    /// Largest tracking error during the segment and its rest, mm.
    pub max_err_mm: f64,
}

/// The rows of an invalid joint state (the launch report's form).
pub use flowbound_rundir::InvalidRows;

/// Counts the invalid ones of `rows`.
pub fn invalid_rows(rows: &[TraceRow]) -> InvalidRows {
    let mut out = InvalidRows::default();
    for r in rows.iter().filter(|r| !r.state_valid) {
        out.add(r.tick, &r.state_reason_name());
    }
    out
}

/// What a run achieved (`summary.json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// `scaled` or `unscaled`.
    pub mode: String,
    /// Whether the path parameter reached the end of the path.
    pub completed: bool,
    /// Time at which it did, s.
    pub completion_time_s: f64,
    /// Control cycles run.
    pub cycles: usize,
    /// Largest required total flow (at `s_dot = 1`), l/min.
    pub peak_required_lpm: f64,
    /// Largest commanded total flow (after scaling), l/min.
    pub peak_commanded_lpm: f64,
    /// Largest flow the pump delivered, l/min.
    pub peak_pump_lpm: f64,
    /// Largest (commanded total − limit) over the run, l/min (≤ 0 when the bound held).
    pub max_limit_excess_lpm: f64,
    /// Largest tracking error, mm, over the rows of a valid joint state.
    pub max_err_mm: f64,
    /// Largest |s̈| between consecutive cycles, 1/s², over valid rows (a
    /// pair with an invalid row is left out: the hold's step to 0 is the
    /// safe state, not the path's motion).
    pub max_path_accel: f64,
    /// Largest |d³s/dt³| between consecutive cycles, 1/s³, likewise.
    pub max_path_jerk: f64,
    /// Rows whose joint state was invalid (their values are the last
    /// valid ones): left out of every maximum above, counted here.
    pub invalid_rows: InvalidRows,
    /// Rows on which a joint stood still while commanded for a measured
    /// reason (a stall: at relief, or starved by the pump).
    pub stalled_rows: u64,
    /// Cycles on which the measured-state bound forced a deceleration beyond
    /// `max_path_accel` (look-ahead scaling; 0 pointwise).
    pub safety_events: usize,
    /// Per segment.
    pub segments: Vec<SegmentSummary>,
    /// The supply: the power drawn and the engine (docs/supply.md).
    pub supply: SupplySummary,
}

/// The supply side of a run, from its rows.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SupplySummary {
    /// The machine models more than a flow limit (`[pump]`'s power,
    /// displacement, cut-off or engine keys): the reports show this part.
    pub modelled: bool,
    /// Largest shaft power the commanded flow takes at the measured pump
    /// pressure, kW, over valid rows.
    pub peak_power_kw: f64,
    /// Largest power of the delivered pump flow at that pressure
    /// (`pump_flow · p / η`), kW, over valid rows.
    pub peak_delivered_power_kw: f64,
    /// Largest load-sensing pump pressure, bar, over valid rows.
    pub peak_pressure_bar: f64,
    /// Rows whose enforced bound was each of `flow`, `power`, `pressure`,
    /// `share`.
    pub bound_rows: std::collections::BTreeMap<String, u64>,
    /// When the engine stalled (the first row that says so), s; none if it
    /// did not (or there is none).
    pub engine_stalled_at_s: Option<f64>,
    /// Lowest engine speed while it ran, rpm (none without an engine).
    pub min_engine_rpm: Option<f64>,
}

/// The supply side of `rows` on `boom`.
pub fn summarize_supply(boom: &Boom, rows: &[TraceRow]) -> SupplySummary {
    use flowbound_model::supply::BoundKind;
    let s = &boom.supply;
    let valid = || rows.iter().filter(|r| r.state_valid);
    let max = |f: &dyn Fn(&TraceRow) -> f64| valid().map(f).fold(0.0, f64::max);
    let mut bound_rows = std::collections::BTreeMap::new();
    for r in rows {
        let name = BoundKind::from_code(r.supply_bound).map_or("unknown", BoundKind::name);
        *bound_rows.entry(name.to_string()).or_insert(0) += 1;
    }
    let running = || rows.iter().filter(|r| r.engine_state == 1);
    SupplySummary {
        modelled: s.drive_power_w.is_some()
            || s.displacement_m3.is_some()
            || s.cutoff.is_some()
            || s.engine.is_some(),
        peak_power_kw: max(&|r| r.pump_power_kw),
        peak_delivered_power_kw: max(&|r| {
            flowbound_model::units::lpm_to_m3s(r.pump_flow_lpm)
                * flowbound_model::units::bar_to_pa(r.pump_pressure_bar)
                / s.efficiency
                * 1e-3
        }),
        peak_pressure_bar: max(&|r| r.pump_pressure_bar),
        bound_rows,
        engine_stalled_at_s: rows.iter().find(|r| r.engine_state == 2).map(|r| r.t_s),
        min_engine_rpm: running()
            .map(|r| r.engine_rpm)
            .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.min(x)))),
    }
}

/// A finished run: every row and the summary.
#[derive(Debug, Clone)]
pub struct Run {
    /// One row per control cycle.
    pub rows: Vec<TraceRow>,
    /// The summary.
    pub summary: Summary,
}

/// The name of a mode in files and reports.
pub fn mode_name(mode: Mode) -> &'static str {
    match mode {
        Mode::Scaled => "scaled",
        Mode::Unscaled => "unscaled",
    }
}

/// Summarizes rows of a run on `boom`'s path.
pub fn summarize(boom: &Boom, mode: Mode, rows: &[TraceRow], completed: bool) -> Summary {
    let max = |f: fn(&TraceRow) -> f64| {
        rows.iter()
            .filter(|r| r.state_valid)
            .map(f)
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let n = boom.path.segments();
    let mut sum = vec![0.0; n];
    let mut count = vec![0usize; n];
    let mut err = vec![0.0f64; n];
    for r in rows {
        let sample = boom.path.sample(r.s);
        if r.state_valid {
            err[sample.segment] = err[sample.segment].max(r.err_mm);
        }
        if sample.moving {
            sum[sample.segment] += r.s_dot;
            count[sample.segment] += 1;
        }
    }
    Summary {
        mode: mode_name(mode).into(),
        completed,
        completion_time_s: rows.last().map(|r| r.t_s + boom.dt_s).unwrap_or(0.0),
        cycles: rows.len(),
        peak_required_lpm: max(|r| r.flow_req_total_lpm),
        peak_commanded_lpm: max(|r| r.flow_cmd_total_lpm),
        peak_pump_lpm: max(|r| r.pump_flow_lpm),
        max_limit_excess_lpm: max(|r| r.flow_cmd_total_lpm - r.pump_limit_lpm),
        max_err_mm: max(|r| r.err_mm),
        max_path_accel: path_accels(boom.dt_s, rows)
            .map(f64::abs)
            .filter(|a| !a.is_nan())
            .fold(0.0, f64::max),
        max_path_jerk: {
            let acc: Vec<f64> = path_accels(boom.dt_s, rows).collect();
            acc.windows(2)
                .map(|w| ((w[1] - w[0]) / boom.dt_s).abs())
                .filter(|j| !j.is_nan())
                .fold(0.0, f64::max)
        },
        invalid_rows: invalid_rows(rows),
        stalled_rows: rows.iter().filter(|r| r.stalled != 0).count() as u64,
        safety_events: rows.iter().filter(|r| r.safety_event).count(),
        segments: (0..n)
            .map(|k| SegmentSummary {
                segment: k + 1,
                mean_s_dot: if count[k] > 0 {
                    sum[k] / count[k] as f64
                } else {
                    f64::NAN
                },
                duration_s: count[k] as f64 * boom.dt_s,
                max_err_mm: err[k],
            })
            .collect(),
        supply: summarize_supply(boom, rows),
    }
}

/// s̈ between consecutive rows, 1/s²; NaN for a pair with an invalid row
/// (the hold's step, not the path's motion), so a jerk taken from it is
/// NaN too.
pub fn path_accels(dt_s: f64, rows: &[TraceRow]) -> impl Iterator<Item = f64> + '_ {
    rows.windows(2).map(move |w| {
        if w[0].state_valid && w[1].state_valid {
            (w[1].s_dot - w[0].s_dot) / dt_s
        } else {
            f64::NAN
        }
    })
}

/// Runs the path once in `mode` until it completes (or times out).
pub fn run(config: &Config, mode: Mode) -> Result<Run, SimError> {
    run_with(config, mode, &mut |_| {})
}

/// [`run`], handing every cycle's messages to `on_cycle` as it goes (the
/// recording).
pub fn run_with(
    config: &Config,
    mode: Mode,
    on_cycle: &mut dyn FnMut(&Cycle),
) -> Result<Run, SimError> {
    let mut sim = Lockstep::new(config, mode)?;
    let boom = sim.boom().clone();
    let max_cycles = (boom.path.end_s() * TIMEOUT_FACTOR / boom.dt_s).ceil() as usize;
    let mut rows = Vec::with_capacity(max_cycles.min(1 << 22));
    let mut completed = false;
    let after_stall = (AFTER_STALL_S / boom.dt_s).round() as u64;
    while rows.len() < max_cycles {
        let (row, done) = sim.step();
        on_cycle(&sim.last_cycle());
        rows.push(row);
        if done {
            completed = true;
            break;
        }
        if sim
            .plant()
            .engine_stalled_at()
            .is_some_and(|t| row.tick >= t + after_stall)
        {
            break;
        }
    }
    let summary = summarize(&boom, mode, &rows, completed);
    Ok(Run { rows, summary })
}
