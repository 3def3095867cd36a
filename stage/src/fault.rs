//! Fault injection for the tests, kept out of [`Stage`]: the end-to-end
//! tests prove that a non-finite value never reaches a valve by making one
//! stage emit it (`flowbound launch --fault STAGE:nan@TICK`). A stage that
//! can be faulted says how in [`Corruptible`]; the runtime arms an
//! [`Injector`] for it only when a fault is asked for. A stage of your own
//! implements nothing of this.

use crate::Stage;

/// What a fault corrupts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// A control value, which the next stage must reject (`nan@TICK`).
    Control,
    /// A telemetry-only value, which must not force the valves neutral
    /// (`telemetry-nan@TICK`).
    Telemetry,
}

impl FaultKind {
    /// Its code in a [`flowbound_messages::StepRecord`]'s `fault_injected`
    /// (0 is "none").
    pub fn code(self) -> u32 {
        match self {
            FaultKind::Control => 1,
            FaultKind::Telemetry => 2,
        }
    }

    /// The kind a recorded code stands for; `None` for 0 (nothing injected)
    /// or an unknown code.
    pub fn from_code(code: u32) -> Option<FaultKind> {
        match code {
            1 => Some(FaultKind::Control),
            2 => Some(FaultKind::Telemetry),
            _ => None,
        }
    }
}

/// One fault: which tick's outputs, and what in them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    /// The tick whose outputs are corrupted.
    pub tick: u64,
    /// What is corrupted.
    pub kind: FaultKind,
}

impl Fault {
    /// Parses `nan@TICK` or `telemetry-nan@TICK`.
    pub fn parse(spec: &str) -> Option<Fault> {
        let (kind, tick) = if let Some(t) = spec.strip_prefix("telemetry-nan@") {
            (FaultKind::Telemetry, t)
        } else {
            (FaultKind::Control, spec.strip_prefix("nan@")?)
        };
        Some(Fault {
            tick: tick.parse().ok()?,
            kind,
        })
    }
}

/// How a fault corrupts a stage's outputs.
pub type Corrupt<O> = fn(FaultKind, &mut O);

/// A stage the tests can fault: how each kind of fault corrupts its outputs.
pub trait Corruptible: Stage {
    /// Writes a non-finite value of `kind` into `out`. A kind the stage has
    /// no such value for leaves `out` as it is.
    fn corrupt(kind: FaultKind, out: &mut Self::Outputs);
}

/// A fault armed on one stage: applied to its outputs of the fault's tick.
#[derive(Debug, Clone, Copy)]
pub struct Injector<O> {
    fault: Fault,
    corrupt: Corrupt<O>,
}

impl<O> Injector<O> {
    /// Arms `fault`, corrupting with `corrupt`.
    pub fn new(fault: Fault, corrupt: Corrupt<O>) -> Self {
        Injector { fault, corrupt }
    }

    /// Arms `fault` on stage `S`.
    pub fn for_stage<S: Corruptible<Outputs = O>>(fault: Fault) -> Self {
        Injector::new(fault, S::corrupt)
    }

    /// Corrupts `out` if `tick` is the fault's. Returns what it injected as
    /// a [`flowbound_messages::StepRecord`] records it: 0 nothing, else
    /// [`FaultKind::code`]. No allocation.
    pub fn apply(&self, tick: u64, out: &mut O) -> u32 {
        if tick != self.fault.tick {
            return 0;
        }
        (self.corrupt)(self.fault.kind, out);
        self.fault.kind.code()
    }
}

/// What an optional injector injected at `tick` (0 without one).
pub fn apply<O>(injector: Option<&Injector<O>>, tick: u64, out: &mut O) -> u32 {
    injector.map_or(0, |i| i.apply(tick, out))
}

/// Injects again what a step record says was injected (`code` from
/// [`Injector::apply`]): the replay of a faulted run.
pub fn reapply<S: Corruptible>(code: u32, out: &mut S::Outputs) {
    if let Some(kind) = FaultKind::from_code(code) {
        S::corrupt(kind, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_to_typed_faults() {
        assert_eq!(
            Fault::parse("nan@2000"),
            Some(Fault {
                tick: 2000,
                kind: FaultKind::Control
            })
        );
        assert_eq!(
            Fault::parse("telemetry-nan@7"),
            Some(Fault {
                tick: 7,
                kind: FaultKind::Telemetry
            })
        );
        for bad in ["nan", "nan@", "nan@x", "inf@3", ""] {
            assert_eq!(Fault::parse(bad), None, "{bad}");
        }
        for kind in [FaultKind::Control, FaultKind::Telemetry] {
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
            }
        }
        let fault = Fault::parse("telemetry-nan@5").unwrap();
        let injector = Injector::new(fault, corrupt);
        let mut out = [1.0, 2.0];
        assert_eq!(injector.apply(4, &mut out), 0);
        assert_eq!(out, [1.0, 2.0]);
        assert_eq!(apply(Some(&injector), 5, &mut out), 2);
        assert!(out[0] == 1.0 && out[1].is_nan());
        assert_eq!(apply::<[f64; 2]>(None, 5, &mut [0.0; 2]), 0);
    }
}
