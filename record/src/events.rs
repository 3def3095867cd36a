//! The run's events as Foxglove `Log` entries (`/events`): what an engineer
//! scrubbing through a run wants to jump to. Most are derived from the
//! messages themselves ([`EventDetector`]), so a simulation and a launch
//! report them the same way; the launcher adds what only it sees (a stage's
//! exit or death, the inputs each stage rejected).

use std::fmt::Write as _;

use flowbound_messages::{SupplyLimit, ValveCommand};
use flowbound_model::units::m3s_to_lpm;

use crate::cycle::Cycle;
use crate::json::{write_str, write_time};

/// Foxglove's log levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Level {
    /// Routine (a limit published, the path complete).
    Info = 2,
    /// Something a controls engineer should look at (a missed cycle, the
    /// safe state).
    Warning = 3,
    /// A failure (a stage died).
    Error = 4,
}

/// One event.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// When, ns (the clock of the messages' publication times).
    pub time_ns: u64,
    /// How serious.
    pub level: Level,
    /// Who: a stage, `recorder` or `launcher`.
    pub name: String,
    /// What happened.
    pub message: String,
}

impl Event {
    /// The event as `foxglove.Log` JSON into `out`.
    pub fn write_log(&self, out: &mut String) {
        out.clear();
        out.push_str("{\"timestamp\":");
        write_time(self.time_ns, out);
        let _ = write!(out, ",\"level\":{},\"message\":", self.level as u8);
        write_str(&self.message, out);
        out.push_str(",\"name\":");
        write_str(&self.name, out);
        out.push_str(",\"file\":\"\",\"line\":0}");
    }
}

/// The JSON schema of `foxglove.Log`.
pub fn log_schema() -> String {
    r#"{"title":"foxglove.Log","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0}}},"level":{"type":"integer","description":"1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer","minimum":0}}}"#.into()
}

/// Derives events from the stream of records, in order.
pub struct EventDetector {
    dt_s: f64,
    last_tick: Option<u64>,
    pump_limit_m3s: Option<f64>,
    safe_state: bool,
    safety_event: bool,
    invalid_state: bool,
    /// The state's `stalled` mask of the previous cycle, and since which
    /// tick each joint has stood still.
    stalled: u32,
    stalled_since: [u64; flowbound_messages::MAX_JOINTS],
    complete: bool,
    /// The engine has been reported stalled.
    engine_stalled: bool,
}

impl EventDetector {
    /// A detector for a loop of period `dt_s`.
    pub fn new(dt_s: f64) -> Self {
        EventDetector {
            dt_s,
            last_tick: None,
            pump_limit_m3s: None,
            safe_state: false,
            safety_event: false,
            invalid_state: false,
            stalled: 0,
            stalled_since: [0; flowbound_messages::MAX_JOINTS],
            complete: false,
            engine_stalled: false,
        }
    }

    /// Events of one complete cycle.
    pub fn on_cycle(&mut self, c: &Cycle, out: &mut Vec<Event>) {
        let t = c.state.header.published_ns;
        let tick = c.state.header.tick;
        let mut push = |level, name: &str, message: String| {
            out.push(Event {
                time_ns: t,
                level,
                name: name.to_string(),
                message,
            })
        };
        if let Some(last) = self.last_tick
            && tick > last + 1
        {
            let n = tick - last - 1;
            push(
                Level::Warning,
                "recorder",
                format!(
                    "missed {n} control cycle(s): ticks {}..={} have no complete record ({:.0} ms)",
                    last + 1,
                    tick - 1,
                    n as f64 * self.dt_s * 1e3
                ),
            );
        }
        self.last_tick = Some(tick);
        let limit = c.diagnostics.pump_limit_m3s;
        match self.pump_limit_m3s {
            None => push(
                Level::Info,
                "flow",
                format!("pump limit {:.1} l/min", m3s_to_lpm(limit)),
            ),
            Some(old) if old.to_bits() != limit.to_bits() => push(
                Level::Info,
                "flow",
                format!(
                    "pump limit changed: {:.1} → {:.1} l/min",
                    m3s_to_lpm(old),
                    m3s_to_lpm(limit)
                ),
            ),
            Some(_) => {}
        }
        self.pump_limit_m3s = Some(limit);
        let safety = c.diagnostics.safety_event != 0;
        if safety && !self.safety_event {
            push(
                Level::Warning,
                "flow",
                "the measured-state flow bound decelerated faster than max_path_accel (safety event)"
                    .into(),
            );
        }
        self.safety_event = safety;
        self.engine_event(c.state.engine_state, tick, &mut push);
        let invalid = c.state.valid == 0;
        if invalid != self.invalid_state {
            push(
                if invalid { Level::Warning } else { Level::Info },
                "sensing",
                if invalid {
                    let why = flowbound_messages::InvalidReason::from_code(c.state.invalid_reason)
                        .map(|r| r.name())
                        .unwrap_or("unknown");
                    format!(
                        "invalid sensor frame at tick {tick} ({why}): the state is marked invalid"
                    )
                } else {
                    "valid sensor frames again".into()
                },
            );
        }
        self.invalid_state = invalid;
        if !invalid {
            self.stall_events(c.state.stalled, tick, &mut push);
        }
        if c.progress.complete != 0 && !self.complete {
            push(
                Level::Info,
                "ik",
                format!("path complete at t = {:.3} s", tick as f64 * self.dt_s),
            );
            self.complete = true;
        }
    }

    /// The event of the engine's stall (`EngineState` code `state`), once.
    fn engine_event(&mut self, state: u32, tick: u64, push: &mut impl FnMut(Level, &str, String)) {
        let stalled = state == flowbound_messages::EngineState::Stalled as u32;
        if stalled && !self.engine_stalled {
            push(
                Level::Error,
                "engine",
                format!(
                    "the engine stalled at tick {tick}: the pump gives no flow, the boom stops"
                ),
            );
        }
        self.engine_stalled = stalled;
    }

    /// Events of joints that began or ceased to stand still while
    /// commanded for a measured reason (`stalled`: bit k at relief, bit
    /// 8 + k starved by the pump).
    fn stall_events(
        &mut self,
        stalled: u32,
        tick: u64,
        push: &mut impl FnMut(Level, &str, String),
    ) {
        for k in 0..flowbound_messages::MAX_JOINTS {
            let bits = |m: u32| (m >> k) & 1 | ((m >> (8 + k)) & 1) << 1;
            let (was, now) = (bits(self.stalled), bits(stalled));
            if was == now {
                continue;
            }
            let joint = k + 1;
            if now == 0 {
                let n = tick - self.stalled_since[k];
                push(
                    Level::Info,
                    "sensing",
                    format!("joint {joint} moving again at tick {tick}, after {n} periods"),
                );
                continue;
            }
            if was == 0 {
                self.stalled_since[k] = tick;
            }
            let why = if now & 1 != 0 {
                "its driving chamber at relief: the load holds it"
            } else {
                "the pump is short of flow and starves it"
            };
            push(
                Level::Info,
                "sensing",
                format!(
                    "joint {joint} stalled at tick {tick}: {why} (a stall, not a sensor fault)"
                ),
            );
        }
        self.stalled = stalled;
    }

    /// Events of a valve command: entering and leaving the safe state.
    pub fn on_valve(&mut self, v: &ValveCommand, out: &mut Vec<Event>) {
        let safe = v.valid == 0;
        if safe != self.safe_state {
            out.push(Event {
                time_ns: v.header.published_ns,
                level: if safe { Level::Warning } else { Level::Info },
                name: "valve".into(),
                message: if safe {
                    format!("safe state: neutral spools (tick {})", v.header.tick)
                } else {
                    format!("left the safe state (tick {})", v.header.tick)
                },
            });
        }
        self.safe_state = safe;
    }

    /// Events of a live supply limit.
    pub fn on_supply(&mut self, m: &SupplyLimit, out: &mut Vec<Event>) {
        out.push(Event {
            time_ns: m.header.published_ns,
            level: Level::Info,
            name: "supply".into(),
            message: format!(
                "supply limit published: {:.1} l/min",
                m3s_to_lpm(m.limit_m3s)
            ),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_limit_changes_safe_state_and_completion_are_reported_once() {
        let mut d = EventDetector::new(0.001);
        let mut out = Vec::new();
        let mut c = Cycle::default();
        c.diagnostics.pump_limit_m3s = 0.002;
        c.state.valid = 1;
        for tick in [0, 1, 2, 7, 8] {
            c.state.header.tick = tick;
            d.on_cycle(&c, &mut out);
        }
        c.diagnostics.pump_limit_m3s = 0.001;
        c.progress.complete = 1;
        c.state.header.tick = 9;
        d.on_cycle(&c, &mut out);
        c.state.header.tick = 10;
        d.on_cycle(&c, &mut out);
        let msgs: Vec<&str> = out.iter().map(|e| e.message.as_str()).collect();
        assert_eq!(msgs.len(), 4, "{msgs:?}");
        assert!(msgs[1].starts_with("missed 4 control cycle(s): ticks 3..=6"));
        assert!(msgs[2].contains("120.0 → 60.0 l/min"));
        assert!(msgs[3].starts_with("path complete"));
        out.clear();
        let mut v = ValveCommand {
            valid: 1,
            ..Default::default()
        };
        d.on_valve(&v, &mut out);
        v.valid = 0;
        d.on_valve(&v, &mut out);
        d.on_valve(&v, &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].level, Level::Warning);
        let mut s = String::new();
        out[0].write_log(&mut s);
        let j: serde_json::Value = serde_json::from_str(&s).unwrap();
        assert_eq!(j["level"], 3);
        assert_eq!(j["name"], "valve");
    }
}
