//! The four downstream stages called in order on one thread: the offline
//! simulation (`flowbound simulate`, virtual time) and the lockstep
//! deployment (one real-time thread, real clock) both run this.
//!
//! Each stage runs in a runtime [`InlineStage`] — the same `step` and input
//! policy as in the multi-process stack, every output stamped as the
//! runtime's senders do. A stage that
//! publishes nothing leaves its successor's trigger missing, and the
//! successor's `on_missing` policy runs, exactly as its deadline would fire
//! in the stack (so the valve stage's neutral fallback runs here too).
//!
//! The timing is the multi-process stack's: the valve command computed from
//! sensor frame k reaches the plant at tick k+1, and the inverse kinematics
//! of tick k uses the path progress the flow stage published at tick k−1.

use flowbound_flow::{FlowStage, Mode};
use flowbound_ik::IkStage;
use flowbound_messages::{
    FlowDiagnostics, JointState, Keyframe, OperatorDemand, PathProgress, SensorFrame, StepRecord,
    SupplyLimit, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_runtime::lockstep::InlineStage;
use flowbound_sensing::SensingStage;
use flowbound_stage::fault::{Fault, Injector};
use flowbound_stage::{BuildError, StageContext, StateError};
use flowbound_valve::ValveStage;

use crate::builtin::StageId;

/// What one cycle of the chain published.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Published {
    /// The sensing stage published its joint state.
    pub sensing: bool,
    /// The ik stage published its velocity demand.
    pub ik: bool,
    /// The flow stage published its command, progress and diagnostics.
    pub flow: bool,
    /// The valve stage published its valve command.
    pub valve: bool,
}

/// Sensing, ik, flow and valve, called in order each cycle.
pub struct Chain {
    /// The sensing stage.
    pub sensing: InlineStage<SensingStage>,
    /// The inverse kinematics.
    pub ik: InlineStage<IkStage>,
    /// Algorithm 1.
    pub flow: InlineStage<FlowStage>,
    /// Valve control.
    pub valve: InlineStage<ValveStage>,
    /// The latest live supply limit (from an extra stage), if any.
    pub supply: SupplyLimit,
    /// The latest operator demand (operator mode), if any.
    pub operator: OperatorDemand,
}

impl Chain {
    /// All four stages built from `ctx`.
    pub fn new(ctx: &StageContext) -> Result<Self, BuildError> {
        Ok(Chain {
            sensing: InlineStage::new(ctx)?,
            ik: InlineStage::new(ctx)?,
            flow: InlineStage::new(ctx)?,
            valve: InlineStage::new(ctx)?,
            supply: SupplyLimit::default(),
            operator: OperatorDemand::default(),
        })
    }

    /// A chain for the offline simulation in `mode`.
    pub fn for_mode(ctx: &StageContext, mode: Mode) -> Result<Self, BuildError> {
        let mut ctx = ctx.clone();
        ctx.unscaled = mode == Mode::Unscaled;
        Chain::new(&ctx)
    }

    /// One control cycle on `frame` (stamped), every output stamped at
    /// `now_ns`. No allocation.
    pub fn cycle(&mut self, frame: &SensorFrame, now_ns: u64) -> Published {
        // The valve command of the previous cycle, as in the stack: what the
        // joints were commanded to do (the stuck-encoder check).
        let commanded = self.valve.out.0;
        let sensed = self.sensing.run(Some(frame), &(commanded,), now_ns);
        let state = self.sensing.out.0;
        // The progress of the previous cycle, as in the stack.
        let progress = self.flow.out.1;
        let demanded = self
            .ik
            .run(sensed.then_some(&state), &(progress, self.operator), now_ns);
        let demand = self.ik.out.0;
        let limited = self
            .flow
            .run(demanded.then_some(&demand), &(state, self.supply), now_ns);
        let command = self.flow.out.0;
        let valved = self
            .valve
            .run(limited.then_some(&command), &(state,), now_ns);
        Published {
            sensing: sensed,
            ik: demanded,
            flow: limited,
            valve: valved,
        }
    }

    /// Arms `fault` on the outputs of `stage` (tests). The clock (the
    /// plant) has no outputs of a stage to corrupt.
    pub fn inject(&mut self, stage: StageId, fault: Fault) {
        match stage {
            StageId::Sensing => {
                self.sensing.fault = Some(Injector::for_stage::<SensingStage>(fault))
            }
            StageId::Ik => self.ik.fault = Some(Injector::for_stage::<IkStage>(fault)),
            StageId::Flow => self.flow.fault = Some(Injector::for_stage::<FlowStage>(fault)),
            StageId::Valve => self.valve.fault = Some(Injector::for_stage::<ValveStage>(fault)),
            StageId::Plant => {}
        }
    }

    /// The safe output at the stop: the valve stage's final neutral command,
    /// published at `now_ns`.
    /// The valve stage's step record of the stop is then in `valve.step`.
    pub fn stop(&mut self, now_ns: u64) -> Option<ValveCommand> {
        let aux = (self.sensing.out.0,);
        self.valve.stop(&aux, now_ns).then_some(self.valve.out.0)
    }

    /// Each stage's keyframe after the latest cycle, sensing to valve (all
    /// but the headers). No allocation.
    pub fn keyframes(&self, out: &mut [Keyframe; 4]) -> Result<(), StateError> {
        self.sensing.keyframe(&mut out[0])?;
        self.ik.keyframe(&mut out[1])?;
        self.flow.keyframe(&mut out[2])?;
        self.valve.keyframe(&mut out[3])
    }

    /// Restores every stage from its keyframe (sensing to valve), and the
    /// chain's live inputs from the slots the stages saw.
    pub fn restore(&mut self, kfs: &[Keyframe; 4]) -> Result<(), StateError> {
        self.sensing.restore(&kfs[0])?;
        self.ik.restore(&kfs[1])?;
        self.flow.restore(&kfs[2])?;
        self.valve.restore(&kfs[3])?;
        self.supply = self.flow.aux().1;
        self.operator = self.ik.aux().1;
        Ok(())
    }

    /// The step records of the latest cycle, sensing to valve.
    pub fn steps(&self) -> [&StepRecord; 4] {
        [
            &self.sensing.step,
            &self.ik.step,
            &self.flow.step,
            &self.valve.step,
        ]
    }

    /// The latest joint state.
    pub fn state(&self) -> &JointState {
        &self.sensing.out.0
    }
    /// The latest velocity demand.
    pub fn demand(&self) -> &VelocityDemand {
        &self.ik.out.0
    }
    /// The latest velocity command.
    pub fn command(&self) -> &VelocityCommand {
        &self.flow.out.0
    }
    /// The latest path progress.
    pub fn progress(&self) -> &PathProgress {
        &self.flow.out.1
    }
    /// The latest flow diagnostics.
    pub fn diagnostics(&self) -> &FlowDiagnostics {
        &self.flow.out.2
    }
    /// The latest valve command.
    pub fn valve_command(&self) -> &ValveCommand {
        &self.valve.out.0
    }
}
