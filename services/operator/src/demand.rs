//! The operator's demand, period by period: the input that arrived (if
//! any) through the deadman and timeout watch and the stick's shaping and
//! rate limit. This is the whole of what a source's samples become before
//! the inverse kinematics; a pure step, so the stack and the offline
//! simulation compute the same demand from the same samples.

use crate::gate::{Deadman, Gate, Transition};
use crate::stick::Stick;
use crate::{AXIS_COUNT, StickSample};

/// One period's demand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Demand {
    /// The demanded velocity per axis (m/s for x, y, z; rad/s for the
    /// tool), after dead band, expo and the rate limit; zero when stopped.
    pub velocity: [f64; AXIS_COUNT],
    /// Whether the operator drives, or why not.
    pub gate: Gate,
    /// The gate's change this period, for the run's events.
    pub transition: Option<Transition>,
    /// How long ago the latest input arrived, s (`None`: none has yet).
    pub input_age_s: Option<f64>,
}

/// The operator's input state. No allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Operator {
    stick: Stick,
    deadman: Deadman,
    held: StickSample,
    dt_s: f64,
}

impl Operator {
    /// An operator input with `stick`'s shaping, `deadman`'s watch, at
    /// control period `dt_s`.
    pub fn new(stick: Stick, deadman: Deadman, dt_s: f64) -> Self {
        Operator {
            stick,
            deadman,
            held: StickSample::default(),
            dt_s,
        }
    }

    /// The period at `now_s` (the tick's time), with the sample that
    /// arrived in it, if one did (the last one is held until the timeout).
    pub fn step(&mut self, now_s: f64, arrived: Option<&StickSample>) -> Demand {
        if let Some(s) = arrived {
            self.held = *s;
        }
        let (gate, transition) = self.deadman.step(now_s, arrived, &self.held);
        let velocity = match gate {
            Gate::Moving => self.stick.step(&self.held.axes, self.dt_s),
            Gate::Stopped(_) => {
                self.stick.stop();
                [0.0; AXIS_COUNT]
            }
        };
        Demand {
            velocity,
            gate,
            transition,
            input_age_s: self.deadman.input_age_s(now_s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::file::StickFile;
    use crate::gate::Stopped;
    use crate::stick::AxisShape;

    fn operator() -> Operator {
        let shape = AxisShape {
            dead_band: 0.05,
            expo: 0.0,
            max_speed: 0.3,
            invert: false,
        };
        Operator::new(
            Stick::new([shape; AXIS_COUNT], 4.0).unwrap(),
            Deadman::new(0.1, Some(0.05)),
            0.001,
        )
    }

    /// A stick file through the whole of it: nothing before the enable,
    /// ramped motion after, a stop at once on release, and the file's end
    /// times out.
    #[test]
    fn a_stick_file_drives_ramps_stops_and_times_out() {
        let file = StickFile::parse(
            "t_s,x,z,enable\n0,0,0,0\n0.5,0,0,1\n1.0,1,0,1\n2.0,1,0,0\n2.5,0,0,1\n3.0,0,1,1\n",
        )
        .unwrap();
        let mut op = operator();
        let mut rows = Vec::new();
        for tick in 0..4000u32 {
            let t = f64::from(tick) * 0.001;
            let d = op.step(t, file.sample_every_period(t).as_ref());
            rows.push((t, d));
        }
        let at = |t: f64| rows[(t * 1000.0).round() as usize].1;
        assert_eq!(at(0.2).gate, Gate::Stopped(Stopped::Released));
        assert_eq!(at(0.7).gate, Gate::Moving);
        assert_eq!(at(0.7).velocity, [0.0; AXIS_COUNT]);
        // Ramped: 4 full speeds a second, so 0.3 m/s after 0.25 s; at 1.1
        // the 101st period since the push (1.0 counts).
        assert!(
            (at(1.1).velocity[0] - 101.0 * 0.004 * 0.3).abs() < 1e-9,
            "{:?}",
            at(1.1)
        );
        assert!((at(1.5).velocity[0] - 0.3).abs() < 1e-12);
        // Released at 2.0: zero in that very period.
        let release = at(2.0);
        assert_eq!(release.velocity, [0.0; AXIS_COUNT]);
        assert_eq!(release.gate, Gate::Stopped(Stopped::Released));
        assert_eq!(release.transition.unwrap().from, Gate::Moving);
        // The file's last row is at 3.0; at 3.1 + one period it has timed out.
        assert_eq!(at(3.05).gate, Gate::Moving);
        assert!(at(3.05).velocity[2] > 0.0);
        assert_eq!(at(3.2).gate, Gate::Stopped(Stopped::TimedOut));
        assert_eq!(at(3.2).velocity, [0.0; AXIS_COUNT]);
        assert_eq!(at(3.0).input_age_s, Some(0.0));
        assert!((at(3.2).input_age_s.unwrap() - 0.2).abs() < 1e-9);
        assert_eq!(rows[0].1.input_age_s, Some(0.0), "the file's first row");
        let transitions = rows.iter().filter(|(_, d)| d.transition.is_some()).count();
        assert_eq!(
            transitions, 5,
            "released, moving, released, moving, timed out"
        );
    }
}
