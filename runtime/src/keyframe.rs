//! Keyframes in the loops: every `[record] keyframe_s` a stage (or the
//! clock, for the simulated plant) writes its whole state after a call, and
//! publishes it for the recorder ([`flowbound_messages::Keyframe`]), so a
//! recording can be replayed from there on without the run's start.
//!
//! Once every few seconds, after the call's outputs and step record have
//! gone out: the stage's next input is not delayed. No allocation (the
//! message is allocated once, at start-up).

use flowbound_ipc::{IpcError, IpcNode};
use flowbound_messages::Keyframe;
use flowbound_rundir::StageReport;
use flowbound_stage::StateError;

use crate::ports::{SendStats, StampedSender};

/// When keyframes are due.
#[derive(Debug, Clone, Copy)]
pub struct KeyframeClock {
    every: u64,
    next: u64,
}

impl KeyframeClock {
    /// One keyframe every `every` ticks (the first at tick `every`).
    pub fn new(every: u64) -> Self {
        let every = every.max(1);
        KeyframeClock { every, next: every }
    }

    /// Whether the call for `tick` should be followed by a keyframe: the
    /// first call at or past each multiple of the period (a missed tick
    /// does not skip one).
    pub fn due(&mut self, tick: u64) -> bool {
        if tick < self.next {
            return false;
        }
        self.next = (tick / self.every + 1) * self.every;
        true
    }
}

/// When keyframes are due, and their sender.
pub struct Keyframes {
    clock: KeyframeClock,
    tx: StampedSender<Keyframe>,
    buf: Box<Keyframe>,
}

impl Keyframes {
    /// One keyframe every `every` ticks (the first at tick `every`).
    pub fn open(node: &IpcNode, every: u64) -> Result<Self, IpcError> {
        Ok(Keyframes {
            clock: KeyframeClock::new(every),
            tx: StampedSender::new(node)?,
            buf: Box::default(),
        })
    }

    /// Whether the call for `tick` should be followed by a keyframe
    /// ([`KeyframeClock::due`]).
    pub fn due(&mut self, tick: u64) -> bool {
        self.clock.due(tick)
    }

    /// Writes a keyframe for `tick` with `fill` and sends it; a state that
    /// does not fit is counted in `report` (`keyframe_errors`) instead.
    pub fn send(
        &mut self,
        tick: u64,
        fill: impl FnOnce(&mut Keyframe) -> Result<(), StateError>,
        report: &mut StageReport,
        stats: &mut SendStats,
    ) -> Result<(), IpcError> {
        match fill(&mut self.buf) {
            Ok(()) => {
                self.tx.send_origin(&mut self.buf, tick, stats)?;
                report.keyframes += 1;
            }
            Err(_) => report.keyframe_errors += 1,
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_keyframe_every_period_even_across_missed_ticks() {
        let due = |every: u64, ticks: &[u64]| {
            let mut k = KeyframeClock::new(every);
            ticks
                .iter()
                .filter(|t| k.due(**t))
                .copied()
                .collect::<Vec<_>>()
        };
        let all: Vec<u64> = (0..35).collect();
        assert_eq!(due(10, &all), vec![10, 20, 30]);
        // Ticks 19–21 missed: the next call takes the keyframe of 20.
        let gap: Vec<u64> = (0..35).filter(|t| !(19..=21).contains(t)).collect();
        assert_eq!(due(10, &gap), vec![10, 22, 30]);
    }
}
