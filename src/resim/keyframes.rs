//! Where a replay starts: the run's first tick, or each stage's keyframe.
//!
//! A recording holds every stage's keyframe every `[record] keyframe_s`
//! ([`Keyframe`]). `resim --from T` starts each stage (and the simulated
//! plant) from its first keyframe at or after `T`; a recording whose first
//! segments the ring dropped starts from the first keyframe after the
//! first tick every topic still holds, so every input the replay looks up
//! is in what is left.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use flowbound_messages::{Keyframe, STAGE_NAME_LEN, Topic};
use flowbound_stage::fault::FaultKind;

use super::{Inputs, ResimError};

/// A second of margin after the first tick every topic holds: the
/// recorder drains topics in turn, so a segment's first ticks differ by a
/// poll's worth between topics.
const MARGIN_S: f64 = 1.0;

/// The keyframe each stage starts from.
#[derive(Debug, Clone)]
pub struct Start {
    /// The tick asked for (`--from`, or the first whole tick of a ring).
    pub wanted_tick: u64,
    by_stage: BTreeMap<String, Keyframe>,
}

impl Start {
    /// The keyframe `stage` starts from.
    pub fn of(&self, stage: &str) -> Option<&Keyframe> {
        self.by_stage.get(stage)
    }

    /// The earliest tick a stage starts from.
    pub fn first_tick(&self) -> u64 {
        self.by_stage
            .values()
            .map(|k| k.header.tick)
            .min()
            .unwrap_or(self.wanted_tick)
    }
}

/// A time on the command line: seconds, or a number with `s`, `m` or `h`
/// (`50m`, `90s`, `1.5h`).
pub fn parse_time(text: &str) -> Result<f64, String> {
    let t = text.trim();
    let (number, scale) = match t.char_indices().last() {
        Some((i, 's')) => (&t[..i], 1.0),
        Some((i, 'm')) => (&t[..i], 60.0),
        Some((i, 'h')) => (&t[..i], 3600.0),
        _ => (t, 1.0),
    };
    match number.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v * scale),
        _ => Err(format!(
            "`{text}`: expected a time ≥ 0 in seconds, or with a unit: 90s, 50m, 1.5h"
        )),
    }
}

/// The first tick from which every topic of the recording is whole: the
/// latest of the topics' first (non-warm-up) ticks.
fn first_whole_tick(inputs: &Inputs) -> u64 {
    fn first<T: Topic>(v: &[T]) -> u64 {
        v.iter()
            .map(|m| *m.header())
            .filter(|h| !h.is_warmup())
            .map(|h| h.tick)
            .min()
            .unwrap_or(0)
    }
    [
        first(&inputs.frames),
        first(&inputs.states),
        first(&inputs.demands),
        first(&inputs.progress),
        first(&inputs.commands),
        first(&inputs.diagnostics),
        first(&inputs.valves),
        first(&inputs.steps),
        first(&inputs.ticks),
    ]
    .into_iter()
    .max()
    .unwrap_or(0)
}

/// Where each of `stages` starts: `None` from the run's start (a whole
/// recording, no `--from`).
pub fn choose(
    path: &Path,
    inputs: &Inputs,
    from_s: Option<f64>,
    dt_s: f64,
    stages: &[String],
) -> Result<Option<Start>, ResimError> {
    if stages.is_empty() || (from_s.is_none() && inputs.start_gone.is_none()) {
        return Ok(None);
    }
    let floor = match inputs.start_gone {
        Some(_) => first_whole_tick(inputs) + (MARGIN_S / dt_s).round() as u64,
        None => 0,
    };
    let asked = from_s.map_or(0, |s| (s / dt_s).round() as u64);
    let wanted_tick = asked.max(floor);
    let own = |stage: &str| {
        let mut v: Vec<&Keyframe> = inputs
            .keyframes
            .iter()
            .filter(|k| k.stage_name() == stage)
            .collect();
        v.sort_by_key(|k| k.header.tick);
        v
    };
    // Every stage from a keyframe of the same tick, where there is one: a
    // stage's first calls read what the others published just before
    // theirs (a keyframe holds its stage's last outputs). A stage that
    // missed the keyframe's tick took it a tick later; then the next one.
    //
    // Not one taken inside a test's input fault (`stuck@T1..T2`): the
    // runtime holds the input it repeats, which no keyframe carries.
    let faulted: HashSet<([u8; STAGE_NAME_LEN], u64)> = inputs
        .steps
        .iter()
        .filter(|r| FaultKind::from_code(r.fault_injected).is_some_and(|k| k.is_input()))
        .map(|r| (r.stage, r.header.seq))
        .collect();
    let clean = |k: &Keyframe| !faulted.contains(&(k.stage, k.calls));
    let common = own(&stages[0])
        .iter()
        .filter(|k| k.header.tick >= wanted_tick && clean(k))
        .map(|k| k.header.tick)
        .find(|t| {
            stages[1..]
                .iter()
                .all(|s| own(s).iter().any(|k| k.header.tick == *t && clean(k)))
        });
    let mut by_stage = BTreeMap::new();
    for stage in stages {
        let own = own(stage);
        let first = match common {
            Some(t) => own.iter().find(|k| k.header.tick == t),
            None => own
                .iter()
                .find(|k| k.header.tick >= wanted_tick && clean(k)),
        };
        match first {
            Some(k) => {
                by_stage.insert(stage.clone(), **k);
            }
            None => {
                return Err(ResimError::NoKeyframe {
                    path: path.to_path_buf(),
                    stage: stage.clone(),
                    wanted_s: wanted_tick as f64 * dt_s,
                    held: match (own.first(), own.last()) {
                        (Some(a), Some(b)) => format!(
                            "{} keyframe(s) of it, from {:.3} s to {:.3} s",
                            own.len(),
                            a.header.tick as f64 * dt_s,
                            b.header.tick as f64 * dt_s
                        ),
                        _ => "no keyframe of it".into(),
                    },
                });
            }
        }
    }
    Ok(Some(Start {
        wanted_tick,
        by_stage,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_take_a_unit() {
        assert_eq!(parse_time("50m"), Ok(3000.0));
        assert_eq!(parse_time("90s"), Ok(90.0));
        assert_eq!(parse_time("1.5h"), Ok(5400.0));
        assert_eq!(parse_time("12.5"), Ok(12.5));
        for bad in ["", "m", "-3s", "ten", "NaN", "5d"] {
            assert!(parse_time(bad).is_err(), "{bad}");
        }
    }
}
