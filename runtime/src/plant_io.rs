//! The machine side of the clock: one trait for a simulator and any real-I/O
//! bridge, so nothing downstream of the first stage can tell which one runs.
//! The clock's protocol is the runtime's one contract with a chain: it
//! publishes a [`SensorFrame`] each period and applies the [`ValveCommand`]
//! that comes back.

use flowbound_messages::{Header, OperatorDemand, SensorFrame, ValveCommand};

use flowbound_stage::state::{StateError, StateReader, StateWriter};

use crate::hist::LatencyHistogram;

/// The first stage's side toward the boom: the simulator or a real-I/O
/// bridge. The clock loop is the same for all of them.
pub trait PlantIo {
    /// Names of the histograms this I/O records (after the clock's own two).
    fn histogram_names(&self) -> &'static [&'static str] {
        &[]
    }
    /// The frame of tick 0, before any command. The clock asks once a
    /// period until it is valid (a machine that is not up yet): a bridge
    /// keeps the valves neutral meanwhile. No allocation.
    fn first_frame(&mut self, now_ns: u64) -> SensorFrame;
    /// A frame of the warm-up before the path: the boom held at rest. By
    /// default the machine is sent neutral and read, as every period. No
    /// allocation.
    fn hold_frame(&mut self, now_ns: u64) -> SensorFrame {
        self.next_frame(&ValveCommand::neutral(Header::default()), now_ns, &mut [])
    }
    /// A valid command for the current frame has arrived; a bridge forwards
    /// it to the machine at once. No allocation.
    fn command(&mut self, _command: &ValveCommand, _now_ns: u64, _hists: &mut [LatencyHistogram]) {}
    /// The start of the next tick, with the command to apply (the latest
    /// valid one, or neutral from the watchdog): returns the next frame
    /// (marked invalid when the machine's data did not arrive). No allocation.
    fn next_frame(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame;
    /// The clock stalled and skips `periods` whole periods (`[stack] overrun
    /// = "skip"`): the boom went on moving under the held `command`. A real
    /// boom does so by itself; the simulator integrates them. No allocation.
    fn skip_periods(&mut self, _command: &ValveCommand, _periods: u64) {}
    /// Waits for the start of the next tick; by default sleeps to the
    /// absolute deadline. A bridge that follows the remote's clock waits for
    /// its datagram instead. Returns early once `stop` is requested.
    fn wait_tick(&mut self, deadline_ns: u64, stop: &crate::signals::StopToken) {
        crate::clock::sleep_until(deadline_ns, stop);
    }
    /// `true` when [`PlantIo::wait_tick`] follows the machine's clock: the
    /// loop then re-bases its deadlines on each wake-up.
    fn follows_remote(&self) -> bool {
        false
    }
    /// The run is ending (or the supervisor is gone): put the valves to
    /// neutral. By default the neutral command is forwarded like any other.
    fn safe_stop(&mut self, now_ns: u64) {
        self.command(&ValveCommand::neutral(Header::default()), now_ns, &mut []);
    }
    /// `true` for a simulator: its state is the plant's, written into a
    /// keyframe every `[record] keyframe_s` ([`PlantIo::save_state`]).
    /// Real I/O has none: its recorded frames are the replay's inputs.
    fn has_state(&self) -> bool {
        false
    }
    /// Writes the simulator's state (after the frame just produced). No
    /// allocation.
    fn save_state(&self, _w: &mut StateWriter<'_>) {}
    /// Reads back what [`PlantIo::save_state`] wrote, into a plant just
    /// built from the same configuration.
    fn restore_state(&mut self, _r: &mut StateReader<'_>) -> Result<(), StateError> {
        Ok(())
    }
    /// Counters for the report (drops, timeouts, …).
    fn counters(&self) -> Vec<(String, u64)> {
        Vec::new()
    }
    /// Operator mode: the operator's demand for path tick `tick` into
    /// `out` (header left for the clock to stamp), read from the operator's
    /// input as the sensors are read — the host's input, published before
    /// the tick's frame, recorded and replayed like it. `false` when the
    /// run has no operator. No allocation.
    fn operator_demand(&mut self, _tick: u64, _out: &mut OperatorDemand) -> bool {
        false
    }
    /// Operator mode: this I/O reads an operator's input
    /// ([`PlantIo::operator_demand`]), so the clock opens its topic.
    fn has_operator(&self) -> bool {
        false
    }
}
