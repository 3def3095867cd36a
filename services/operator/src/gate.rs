//! The deadman and the input timeout: whether the operator's demand may
//! move the boom this period, and when not, why.
//!
//! As an operator of a boom-tip-controlled machine expects: nothing moves
//! until the enable is held *and* the stick has been seen centred since
//! (so a stick already deflected when the enable is pressed does not make
//! the boom jump); releasing the enable, or input older than the timeout,
//! stops the demand at once; after a stop the same re-arming applies.
//! Each change of state is reported once, as a [`Transition`], for the
//! run's events.

use crate::{AXIS_COUNT, StickSample};

/// Below this, s, two times count as equal (tick × period rounds).
const AGE_EPSILON_S: f64 = 1e-9;

/// Why the demand is stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Stopped {
    /// No input has come yet.
    NoInput = 1,
    /// The enable (deadman) is not held.
    Released = 2,
    /// The enable is held, but the stick has not been centred since it
    /// was pressed (or since the last stop).
    NotCentred = 3,
    /// The last input is older than the timeout.
    TimedOut = 4,
}

impl Stopped {
    /// Its name in events and the trace.
    pub fn name(self) -> &'static str {
        match self {
            Stopped::NoInput => "no_input",
            Stopped::Released => "enable_released",
            Stopped::NotCentred => "stick_not_centred",
            Stopped::TimedOut => "input_timeout",
        }
    }
}

/// Whether the demand may move the boom.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gate {
    /// The operator drives.
    Moving,
    /// The demand is zero, for this reason.
    Stopped(Stopped),
}

/// A change of [`Gate`], reported once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    /// The state before.
    pub from: Gate,
    /// The state now.
    pub to: Gate,
}

/// The deadman and timeout watch. No allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deadman {
    timeout_s: f64,
    /// Below this deflection (each axis) the stick counts as centred;
    /// `None` for a source whose enable is its motion (the keyboard: a key
    /// held is both), which needs no re-arming.
    centre: Option<f64>,
    last_input_s: Option<f64>,
    armed: bool,
    state: Gate,
}

impl Deadman {
    /// A watch stopping the demand when input is older than `timeout_s`;
    /// a stick within `centre` of zero on every axis counts as centred
    /// (use the axes' smallest dead band; `None`: no re-arming).
    pub fn new(timeout_s: f64, centre: Option<f64>) -> Self {
        Deadman {
            timeout_s,
            centre,
            last_input_s: None,
            armed: false,
            state: Gate::Stopped(Stopped::NoInput),
        }
    }

    /// One period at time `now_s`, with `input` the sample that arrived in
    /// it (`None`: none did; the last one holds until the timeout).
    /// Returns the gate and, when it changed, the transition.
    pub fn step(
        &mut self,
        now_s: f64,
        input: Option<&StickSample>,
        held: &StickSample,
    ) -> (Gate, Option<Transition>) {
        if input.is_some() {
            self.last_input_s = Some(now_s);
        }
        let centred = |s: &StickSample| match self.centre {
            Some(c) => s.axes[..AXIS_COUNT].iter().all(|a| a.abs() <= c),
            None => true,
        };
        let next = match self.last_input_s {
            None => Gate::Stopped(Stopped::NoInput),
            // Older than the timeout by more than the rounding of tick
            // times (so a timeout of k periods stops at k + 1 on any tick).
            Some(t) if now_s - t > self.timeout_s + AGE_EPSILON_S => {
                Gate::Stopped(Stopped::TimedOut)
            }
            Some(_) if !held.enable => Gate::Stopped(Stopped::Released),
            Some(_) if self.armed || centred(held) => Gate::Moving,
            Some(_) => Gate::Stopped(Stopped::NotCentred),
        };
        // Armed while moving; a stop disarms, so moving again needs the
        // stick centred with the enable held.
        self.armed = next == Gate::Moving;
        let changed = (next != self.state).then_some(Transition {
            from: self.state,
            to: next,
        });
        self.state = next;
        (next, changed)
    }

    /// How long before `now_s` the latest input arrived, s (`None`: none
    /// has yet).
    pub fn input_age_s(&self, now_s: f64) -> Option<f64> {
        self.last_input_s.map(|t| now_s - t)
    }

    /// The gate now.
    pub fn state(&self) -> Gate {
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(x: f64, enable: bool) -> StickSample {
        StickSample {
            axes: [x, 0.0, 0.0, 0.0],
            enable,
        }
    }

    #[test]
    fn nothing_moves_without_the_enable_and_a_centred_stick() {
        let mut d = Deadman::new(0.1, Some(0.05));
        let s = sample(0.8, false);
        assert_eq!(d.step(0.0, None, &s).0, Gate::Stopped(Stopped::NoInput));
        assert_eq!(
            d.step(0.001, Some(&s), &s).0,
            Gate::Stopped(Stopped::Released)
        );
        // The enable pressed with the stick already pushed: still stopped.
        let s = sample(0.8, true);
        let (g, t) = d.step(0.002, Some(&s), &s);
        assert_eq!(g, Gate::Stopped(Stopped::NotCentred));
        assert_eq!(t.unwrap().from, Gate::Stopped(Stopped::Released));
        // Centred, then pushed: moves.
        let c = sample(0.0, true);
        assert_eq!(d.step(0.003, Some(&c), &c).0, Gate::Moving);
        assert_eq!(d.step(0.004, Some(&s), &s), (Gate::Moving, None));
        // Released: stops at once, and says so.
        let r = sample(0.8, false);
        let (g, t) = d.step(0.005, Some(&r), &r);
        assert_eq!(g, Gate::Stopped(Stopped::Released));
        assert_eq!(t.unwrap().from, Gate::Moving);
        // Pressed again with the stick pushed: not until centred.
        assert_eq!(
            d.step(0.006, Some(&s), &s).0,
            Gate::Stopped(Stopped::NotCentred)
        );
    }

    #[test]
    fn silent_input_times_out_and_needs_re_arming() {
        let mut d = Deadman::new(0.1, Some(0.05));
        let c = sample(0.0, true);
        let s = sample(0.5, true);
        d.step(0.0, Some(&c), &c);
        assert_eq!(d.step(0.05, Some(&s), &s).0, Gate::Moving);
        // No input after 0.05: the held sample drives until 0.15, no longer.
        assert_eq!(d.step(0.15, None, &s).0, Gate::Moving);
        let (g, t) = d.step(0.1501, None, &s);
        assert_eq!(g, Gate::Stopped(Stopped::TimedOut));
        assert_eq!(t.unwrap().to, Gate::Stopped(Stopped::TimedOut));
        // Input back, the stick still pushed: re-arm first.
        assert_eq!(
            d.step(0.2, Some(&s), &s).0,
            Gate::Stopped(Stopped::NotCentred)
        );
        assert_eq!(d.step(0.201, Some(&c), &c).0, Gate::Moving);
    }
}
