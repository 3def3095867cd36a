//! The simulated boom as the clock's [`PlantIo`]: the built-in plant.

use flowbound_messages::{SensorFrame, ValveCommand};
use flowbound_model::config::{Boom, Config};
use flowbound_plant::PlantSim;
use flowbound_runtime::hist::LatencyHistogram;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::runner::StageError;
use flowbound_stage::{StateError, StateReader, StateWriter};

/// The simulated boom.
pub struct SimIo {
    plant: PlantSim,
}

impl SimIo {
    /// The simulator at the path's start pose.
    pub fn new(config: &Config, boom: &Boom) -> Result<Self, StageError> {
        let q0 = flowbound_ik::start_pose(boom, &config.ik)
            .map_err(|e| StageError::Setup(e.to_string()))?;
        Ok(SimIo {
            plant: PlantSim::new(config, boom, q0),
        })
    }

    /// The simulator (for inspection).
    pub fn plant(&self) -> &PlantSim {
        &self.plant
    }
}

impl PlantIo for SimIo {
    fn first_frame(&mut self, _now_ns: u64) -> SensorFrame {
        self.plant.frame()
    }
    fn hold_frame(&mut self, _now_ns: u64) -> SensorFrame {
        // At rest: not stepped, so the path starts from the same state as
        // the offline simulation.
        self.plant.frame()
    }
    fn next_frame(
        &mut self,
        command: &ValveCommand,
        _now_ns: u64,
        _hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        self.plant.step(command)
    }
    fn skip_periods(&mut self, command: &ValveCommand, periods: u64) {
        for _ in 0..periods {
            self.plant.step(command);
        }
    }
    fn safe_stop(&mut self, _now_ns: u64) {
        // The simulated spools get neutral at the next step; there is none.
    }
    fn has_state(&self) -> bool {
        true
    }
    /// The simulator's state for a keyframe ([`PlantSim::save_state`]).
    fn save_state(&self, w: &mut StateWriter<'_>) {
        self.plant.save_state(w);
    }
    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        self.plant.restore_state(r)
    }
}
