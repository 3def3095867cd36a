//! The offline simulation: the five stage `step`s in lockstep in one process,
//! no IPC, deterministic.
//!
//! The timing is the multi-process stack's: the valve command computed from
//! sensor frame k reaches the plant at tick k+1, and the inverse kinematics
//! of tick k uses the path parameter the flow stage published at tick k−1. So
//! a multi-process run with no missed deadline reproduces this one value for
//! value.

use flowbound_flow::{FlowStage, Mode};
use flowbound_ik::{IkStage, solve_pose};
use flowbound_messages::{
    JOINTS, JointState, PathProgress, SensorFrame, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Boom, Config};
use flowbound_plant::PlantSim;
use flowbound_sensing::SensingStage;
use flowbound_valve::ValveStage;
use serde::Serialize;

use crate::trace::TraceRow;

/// A run stops without completing after this many times the nominal path time.
pub const TIMEOUT_FACTOR: f64 = 4.0;

/// Errors setting up a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The path's first corner cannot be reached from the home pose.
    #[error(
        "the path start {start:?} m cannot be reached from the home pose (remaining error {error_mm:.1} mm)"
    )]
    UnreachableStart {
        /// The first corner.
        start: [f64; 3],
        /// What is left after solving, mm.
        error_mm: f64,
    },
}

/// The pose at which the boom starts: the home pose moved onto the path start
/// by the inverse kinematics' own pseudo-inverse.
pub fn start_pose(config: &Config, boom: &Boom) -> Result<[f64; JOINTS], SimError> {
    let ik = IkStage::new(boom, &config.ik);
    let (q, err) = solve_pose(&ik, boom.q_home, boom.path.start());
    if err > 1e-4 {
        return Err(SimError::UnreachableStart {
            start: boom.path.start().to_array(),
            error_mm: err * 1e3,
        });
    }
    Ok(q)
}

/// The five stages wired in lockstep, with the messages between them.
pub struct Lockstep {
    boom: Boom,
    plant: PlantSim,
    sensing: SensingStage,
    ik: IkStage,
    flow: FlowStage,
    valve: ValveStage,
    frame: SensorFrame,
    state: JointState,
    demand: VelocityDemand,
    command: VelocityCommand,
    progress: PathProgress,
    valve_cmd: ValveCommand,
}

impl Lockstep {
    /// All stages built from `config`, the boom at rest at the path start.
    pub fn new(config: &Config, mode: Mode) -> Result<Self, SimError> {
        let boom = config.boom();
        let q0 = start_pose(config, &boom)?;
        let plant = PlantSim::new(config, &boom, q0);
        let frame = plant.frame();
        Ok(Lockstep {
            sensing: SensingStage::new(&boom, &config.sensors),
            ik: IkStage::new(&boom, &config.ik),
            flow: FlowStage::new(&boom, mode),
            valve: ValveStage::new(&boom, &config.valve_control, config.valves.dead_zone),
            plant,
            frame,
            boom,
            state: JointState::default(),
            demand: VelocityDemand::default(),
            command: VelocityCommand::default(),
            progress: PathProgress::default(),
            valve_cmd: ValveCommand::default(),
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

    /// One control cycle: the stages on the current frame, then the plant
    /// advanced with the resulting valve command. Returns the cycle's row and
    /// whether the path is complete. No allocation.
    pub fn step(&mut self) -> (TraceRow, bool) {
        self.sensing.step(&self.frame, &mut self.state);
        self.ik.step(&self.state, &self.progress, &mut self.demand);
        self.flow.step(
            &self.state,
            &self.demand,
            &mut self.command,
            &mut self.progress,
        );
        self.valve
            .step(&self.state, &self.command, &mut self.valve_cmd);
        let row = TraceRow::from_messages(
            self.boom.dt_s,
            &self.state,
            &self.demand,
            &self.command,
            &self.valve_cmd,
        );
        self.frame = self.plant.step(&self.valve_cmd);
        (row, self.progress.complete != 0)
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
    /// Largest tracking error, mm.
    pub max_err_mm: f64,
    /// Per segment.
    pub segments: Vec<SegmentSummary>,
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
    let max = |f: fn(&TraceRow) -> f64| rows.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
    let n = boom.path.segments();
    let mut sum = vec![0.0; n];
    let mut count = vec![0usize; n];
    let mut err = vec![0.0f64; n];
    for r in rows {
        let sample = boom.path.sample(r.s);
        err[sample.segment] = err[sample.segment].max(r.err_mm);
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
    }
}

/// Runs the path once in `mode` until it completes (or times out).
pub fn run(config: &Config, mode: Mode) -> Result<Run, SimError> {
    let mut sim = Lockstep::new(config, mode)?;
    let boom = sim.boom().clone();
    let max_cycles = (boom.path.end_s() * TIMEOUT_FACTOR / boom.dt_s).ceil() as usize;
    let mut rows = Vec::with_capacity(max_cycles.min(1 << 22));
    let mut completed = false;
    while rows.len() < max_cycles {
        let (row, done) = sim.step();
        rows.push(row);
        if done {
            completed = true;
            break;
        }
    }
    let summary = summarize(&boom, mode, &rows, completed);
    Ok(Run { rows, summary })
}
