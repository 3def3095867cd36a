//! Fault injection for the tests, kept out of [`Stage`]: the end-to-end
//! tests prove that a non-finite value never reaches a valve by making one
//! stage emit it (`flowbound launch --fault STAGE:nan@TICK`), and that a
//! failing sensor is caught by feeding the sensing stage what one would
//! send (`sensing:jump@TICK`, `sensing:stuck@T1..T2`,
//! `sensing:pressure_zero@TICK`). A stage that can be faulted says how in
//! [`Corruptible`]; the runtime arms an [`Injector`] for it only when a
//! fault is asked for. A stage of your own implements nothing of this.

use crate::Stage;

/// What a fault corrupts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// A control value, which the next stage must reject (`nan@TICK`).
    Control,
    /// A telemetry-only value, which must not force the valves neutral
    /// (`telemetry-nan@TICK`).
    Telemetry,
    /// An input fault: one encoder reads 10° off (`jump@TICK`).
    EncoderJump,
    /// An input fault: the encoders repeat the reading of the first tick
    /// (`stuck@T1..T2`).
    EncoderStuck,
    /// An input fault: a pressure transducer reads zero (`pressure_zero@TICK`).
    PressureZero,
}

impl FaultKind {
    /// Its code in a [`flowbound_messages::StepRecord`]'s `fault_injected`
    /// (0 is "none").
    pub fn code(self) -> u32 {
        match self {
            FaultKind::Control => 1,
            FaultKind::Telemetry => 2,
            FaultKind::EncoderJump => 3,
            FaultKind::EncoderStuck => 4,
            FaultKind::PressureZero => 5,
        }
    }

    /// Whether it corrupts the stage's input (the trigger) rather than its
    /// outputs.
    pub fn is_input(self) -> bool {
        matches!(
            self,
            FaultKind::EncoderJump | FaultKind::EncoderStuck | FaultKind::PressureZero
        )
    }

    /// The kind a recorded code stands for; `None` for 0 (nothing injected)
    /// or an unknown code.
    pub fn from_code(code: u32) -> Option<FaultKind> {
        match code {
            1 => Some(FaultKind::Control),
            2 => Some(FaultKind::Telemetry),
            3 => Some(FaultKind::EncoderJump),
            4 => Some(FaultKind::EncoderStuck),
            5 => Some(FaultKind::PressureZero),
            _ => None,
        }
    }
}

/// One fault: which ticks, and what is corrupted in them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    /// The first tick corrupted.
    pub tick: u64,
    /// The last tick corrupted (`tick` for a one-tick fault).
    pub until: u64,
    /// What is corrupted.
    pub kind: FaultKind,
}

/// What `--fault` accepts after `STAGE:`, for error messages.
pub const FAULT_SPECS: &str =
    "nan@TICK, telemetry-nan@TICK, jump@TICK, stuck@TICK..TICK or pressure_zero@TICK";

impl Fault {
    /// Parses `nan@TICK`, `telemetry-nan@TICK` (one tick), or an input
    /// fault `jump@TICK`, `pressure_zero@TICK` (one tick, or `@T1..T2`) and
    /// `stuck@T1..T2` (the ticks inclusive).
    pub fn parse(spec: &str) -> Option<Fault> {
        let (name, ticks) = spec.split_once('@')?;
        let kind = match name {
            "nan" => FaultKind::Control,
            "telemetry-nan" => FaultKind::Telemetry,
            "jump" => FaultKind::EncoderJump,
            "stuck" => FaultKind::EncoderStuck,
            "pressure_zero" => FaultKind::PressureZero,
            _ => return None,
        };
        let (tick, until) = match ticks.split_once("..") {
            Some((a, b)) if kind.is_input() => (a.parse().ok()?, b.parse().ok()?),
            Some(_) => return None,
            None if kind == FaultKind::EncoderStuck => return None,
            None => {
                let t = ticks.parse().ok()?;
                (t, t)
            }
        };
        (until >= tick).then_some(Fault { tick, until, kind })
    }

    /// Whether it corrupts tick `tick`.
    pub fn covers(&self, tick: u64) -> bool {
        (self.tick..=self.until).contains(&tick)
    }
}

/// How a fault corrupts a stage's outputs.
pub type Corrupt<O> = fn(FaultKind, &mut O);

/// How an input fault corrupts a stage's trigger: `(kind, held, input)`,
/// `held` being the trigger as it came on the fault's first tick.
pub type CorruptInput<I> = fn(FaultKind, &I, &mut I);

/// A stage the tests can fault: how each kind of fault corrupts its outputs
/// (or, for an input fault, its trigger).
pub trait Corruptible: Stage {
    /// Writes a non-finite value of `kind` into `out`. A kind the stage has
    /// no such value for leaves `out` as it is.
    fn corrupt(kind: FaultKind, out: &mut Self::Outputs);

    /// Makes `input` what a failing sensor of `kind` would send; `held` is
    /// the trigger as it came on the fault's first tick (what a stuck
    /// sensor repeats). By default a stage has no sensor input to fault.
    fn corrupt_input(kind: FaultKind, held: &Self::Trigger, input: &mut Self::Trigger) {
        let _ = (kind, held, input);
    }
}

/// A fault armed on one stage: applied to its outputs (or its trigger) of
/// the fault's ticks.
#[derive(Debug, Clone, Copy)]
pub struct Injector<I, O> {
    fault: Fault,
    corrupt: Corrupt<O>,
    corrupt_input: CorruptInput<I>,
    held: Option<I>,
}

impl<I: Copy, O> Injector<I, O> {
    /// Arms `fault`, corrupting outputs with `corrupt` and triggers with
    /// `corrupt_input`.
    pub fn new(fault: Fault, corrupt: Corrupt<O>, corrupt_input: CorruptInput<I>) -> Self {
        Injector {
            fault,
            corrupt,
            corrupt_input,
            held: None,
        }
    }

    /// Arms `fault` on stage `S`.
    pub fn for_stage<S: Corruptible<Trigger = I, Outputs = O>>(fault: Fault) -> Self {
        Injector::new(fault, S::corrupt, S::corrupt_input)
    }

    /// Whether it corrupts the trigger of tick `tick`.
    pub fn corrupts_input(&self, tick: u64) -> bool {
        self.fault.kind.is_input() && self.fault.covers(tick)
    }

    /// Corrupts the trigger `input` of tick `tick` if the fault is an input
    /// fault covering it. Returns what it injected as a
    /// [`flowbound_messages::StepRecord`] records it: 0 nothing, else
    /// [`FaultKind::code`]. No allocation.
    pub fn apply_input(&mut self, tick: u64, input: &mut I) -> u32 {
        if !self.corrupts_input(tick) {
            return 0;
        }
        let held = *self.held.get_or_insert(*input);
        (self.corrupt_input)(self.fault.kind, &held, input);
        self.fault.kind.code()
    }

    /// Corrupts `out` if the fault is an output fault of tick `tick`.
    /// Returns what it injected, as [`Self::apply_input`]. No allocation.
    pub fn apply(&self, tick: u64, out: &mut O) -> u32 {
        if self.fault.kind.is_input() || !self.fault.covers(tick) {
            return 0;
        }
        (self.corrupt)(self.fault.kind, out);
        self.fault.kind.code()
    }
}

/// What an optional injector injected into the outputs at `tick` (0
/// without one).
pub fn apply<I: Copy, O>(injector: Option<&Injector<I, O>>, tick: u64, out: &mut O) -> u32 {
    injector.map_or(0, |i| i.apply(tick, out))
}

/// Injects again what a step record says was injected into the outputs
/// (`code` from [`Injector::apply`]): the replay of a faulted run.
pub fn reapply<S: Corruptible>(code: u32, out: &mut S::Outputs) {
    if let Some(kind) = FaultKind::from_code(code).filter(|k| !k.is_input()) {
        S::corrupt(kind, out);
    }
}

/// The replay of input faults: given each step record's code in order, the
/// recorded trigger is corrupted again as the injector did, holding the
/// trigger of the first tick of each run of the same code.
#[derive(Debug, Clone, Copy)]
pub struct InputReplay<I> {
    held: Option<(u32, I)>,
}

impl<I> Default for InputReplay<I> {
    fn default() -> Self {
        InputReplay { held: None }
    }
}

impl<I: Copy> InputReplay<I> {
    /// Corrupts `input` as the record's `code` says was injected (nothing
    /// for 0 or an output fault).
    pub fn reapply<S: Corruptible<Trigger = I>>(&mut self, code: u32, input: &mut I) {
        let Some(kind) = FaultKind::from_code(code).filter(|k| k.is_input()) else {
            self.held = None;
            return;
        };
        let held = match self.held {
            Some((c, h)) if c == code => h,
            _ => *input,
        };
        self.held = Some((code, held));
        S::corrupt_input(kind, &held, input);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_to_typed_faults() {
        let f = |tick, until, kind| Some(Fault { tick, until, kind });
        assert_eq!(Fault::parse("nan@2000"), f(2000, 2000, FaultKind::Control));
        assert_eq!(
            Fault::parse("telemetry-nan@7"),
            f(7, 7, FaultKind::Telemetry)
        );
        assert_eq!(Fault::parse("jump@9"), f(9, 9, FaultKind::EncoderJump));
        assert_eq!(
            Fault::parse("stuck@10..20"),
            f(10, 20, FaultKind::EncoderStuck)
        );
        assert_eq!(
            Fault::parse("pressure_zero@5..6"),
            f(5, 6, FaultKind::PressureZero)
        );
        for bad in [
            "nan",
            "nan@",
            "nan@x",
            "inf@3",
            "",
            "nan@1..2",
            "stuck@4",
            "stuck@5..4",
            "jump@a..3",
        ] {
            assert_eq!(Fault::parse(bad), None, "{bad}");
        }
        for kind in [
            FaultKind::Control,
            FaultKind::Telemetry,
            FaultKind::EncoderJump,
            FaultKind::EncoderStuck,
            FaultKind::PressureZero,
        ] {
            assert_eq!(FaultKind::from_code(kind.code()), Some(kind));
        }
        assert_eq!(FaultKind::from_code(0), None);
    }

    #[test]
    fn an_injector_corrupts_its_tick_only() {
        fn corrupt(kind: FaultKind, out: &mut [f64; 2]) {
            match kind {
                FaultKind::Control => out[0] = f64::NAN,
                FaultKind::Telemetry => out[1] = f64::NAN,
                _ => {}
            }
        }
        fn stuck(_: FaultKind, held: &u32, input: &mut u32) {
            *input = *held;
        }
        let fault = Fault::parse("telemetry-nan@5").unwrap();
        let mut injector = Injector::new(fault, corrupt, stuck);
        let mut out = [1.0, 2.0];
        assert_eq!(injector.apply(4, &mut out), 0);
        assert_eq!(out, [1.0, 2.0]);
        assert_eq!(apply(Some(&injector), 5, &mut out), 2);
        assert!(out[0] == 1.0 && out[1].is_nan());
        assert_eq!(apply::<u32, [f64; 2]>(None, 5, &mut [0.0; 2]), 0);
        let mut input = 7;
        assert_eq!(injector.apply_input(5, &mut input), 0, "an output fault");
        // An input fault holds what came first, over its ticks only.
        let fault = Fault::parse("stuck@3..4").unwrap();
        let mut injector = Injector::new(fault, corrupt, stuck);
        for (tick, came, used, code) in [
            (2, 10, 10, 0),
            (3, 11, 11, 4),
            (4, 12, 11, 4),
            (5, 13, 13, 0),
        ] {
            let mut input = came;
            assert_eq!(injector.apply_input(tick, &mut input), code);
            assert_eq!(input, used, "tick {tick}");
        }
        let mut out = [1.0, 2.0];
        assert_eq!(injector.apply(3, &mut out), 0, "input faults leave outputs");
    }
}
