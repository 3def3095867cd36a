//! Sensor plausibility: a frame whose values a healthy sensor on this
//! machine could not have produced is not used.
//!
//! Three checks, per joint, on every valid frame:
//!
//! - **Jump:** the angle moved further from the last plausible one than the
//!   joint can move in the time between them: its fastest speed (its
//!   valve's full flow through its actuator, at the pose where that is
//!   fastest) times the elapsed periods times `[sensors] rate_margin`,
//!   plus two counts of quantization. Measured from the last *plausible*
//!   frame, so a value that stays off stays implausible until the joint
//!   could really have got there.
//! - **Stuck:** the raw counts unchanged for `stuck_periods` frames in a
//!   row while the joint's spool was commanded open by at least
//!   `stuck_min_opening` of its travel past the dead zone; latched until the
//!   counts change.
//! - **Pressure:** a chamber reading below `pressure_min_bar`, the lowest
//!   pressure the circuit holds in any chamber (its back pressure: a
//!   transducer reading less has failed or lost its wire), or at full scale
//!   (saturated). Only where the plant measures pressures; `0` turns the
//!   floor off.
//!
//! Allocation-free; the state is fixed-size.

use flowbound_messages::MAX_JOINTS;
use flowbound_model::config::{Boom, SensorsConfig};
use flowbound_model::sensors::PressureSensor;
use flowbound_model::units::bar_to_pa;

/// Why a frame was implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Implausible {
    /// An angle moved faster than the joint can.
    Jump = 0,
    /// The counts did not change while the joint was commanded to move.
    Stuck = 1,
    /// A pressure reading is outside the transducer's live range.
    Pressure = 2,
}

impl Implausible {
    /// Every reason, in counter order.
    pub const ALL: [Implausible; 3] =
        [Implausible::Jump, Implausible::Stuck, Implausible::Pressure];

    /// Its name in counters and events.
    pub fn name(self) -> &'static str {
        match self {
            Implausible::Jump => "jump",
            Implausible::Stuck => "stuck",
            Implausible::Pressure => "pressure",
        }
    }
}

/// The fastest each joint can move, rad/s: its valve's larger side limit
/// through its actuator, at the pose (of 256 across its range) where that
/// flow moves it fastest.
pub fn max_joint_rates(boom: &Boom) -> [f64; MAX_JOINTS] {
    std::array::from_fn(|i| {
        if i >= boom.joint_count {
            return 0.0;
        }
        let flow = boom.valve_a_limit_m3s[i].max(boom.valve_b_limit_m3s[i]);
        (0..=255)
            .map(|k| {
                let q = boom.q_min[i] + (boom.q_max[i] - boom.q_min[i]) * k as f64 / 255.0;
                boom.actuators[i].joint_velocity(q, flow).abs()
            })
            .fold(0.0, f64::max)
    })
}

/// The plausibility checks of one sensing stage, with their state.
#[derive(Debug, Clone)]
pub struct Plausibility {
    /// The machine's joints: the slots checked.
    joints: usize,
    /// Largest plausible angle change per period, rad.
    max_step_rad: [f64; MAX_JOINTS],
    /// Quantization slack, rad (two counts).
    slack_rad: [f64; MAX_JOINTS],
    stuck_periods: u32,
    /// The spool command from which a joint counts as commanded to move.
    stuck_min_spool: f64,
    /// Pressure readings below this raw value are implausible.
    pressure_min_raw: u16,
    /// … and at or above this one (full scale).
    pressure_max_raw: u16,
    check_pressure: bool,
    /// The last plausible frame's tick and angles.
    last_good: Option<(u64, [f64; MAX_JOINTS])>,
    last_counts: Option<[u32; MAX_JOINTS]>,
    unchanged: [u32; MAX_JOINTS],
    stuck: [bool; MAX_JOINTS],
    found: [[u64; 3]; MAX_JOINTS],
}

impl Plausibility {
    /// The checks for `boom` with the `[sensors]` parameters and the
    /// valves' `dead_zone`; `measures_pressure` says whether the plant's
    /// frames carry pressures.
    pub fn new(
        boom: &Boom,
        sensors: &SensorsConfig,
        dead_zone: f64,
        measures_pressure: bool,
    ) -> Self {
        let encoders = boom.encoders;
        let pressure = PressureSensor::from_config(sensors);
        let rates = max_joint_rates(boom);
        Plausibility {
            joints: boom.joint_count,
            max_step_rad: rates.map(|r| r * boom.dt_s * sensors.rate_margin),
            slack_rad: encoders.map(|e| 2.0 * e.resolution_rad()),
            stuck_periods: sensors.stuck_periods,
            stuck_min_spool: dead_zone + sensors.stuck_min_opening * (1.0 - dead_zone),
            pressure_min_raw: pressure.raw(bar_to_pa(sensors.pressure_min_bar)),
            pressure_max_raw: ((1u32 << sensors.pressure_bits) - 1) as u16,
            check_pressure: measures_pressure,
            last_good: None,
            last_counts: None,
            unchanged: [0; MAX_JOINTS],
            stuck: [false; MAX_JOINTS],
            found: [[0; 3]; MAX_JOINTS],
        }
    }

    /// Checks one valid frame of tick `tick`: its counts, their angles `q`,
    /// its pressures, and `spool`, the latest valve command (what the
    /// joints were commanded to do). Counts every finding; returns the
    /// first (joint, reason), or `None` for a plausible frame.
    pub fn check(
        &mut self,
        tick: u64,
        counts: &[u32; MAX_JOINTS],
        q: &[f64; MAX_JOINTS],
        pressures: (&[u16; MAX_JOINTS], &[u16; MAX_JOINTS]),
        spool: &[f64; MAX_JOINTS],
    ) -> Option<(usize, Implausible)> {
        let mut first = None;
        let mut note = |found: &mut [[u64; 3]; MAX_JOINTS], i: usize, why: Implausible| {
            found[i][why as usize] += 1;
            first.get_or_insert((i, why));
        };
        for i in 0..self.joints {
            let same = self.last_counts.is_some_and(|c| c[i] == counts[i]);
            if !same {
                self.unchanged[i] = 0;
                self.stuck[i] = false;
            } else if spool[i].abs() >= self.stuck_min_spool {
                self.unchanged[i] = self.unchanged[i].saturating_add(1);
            } else if !self.stuck[i] {
                self.unchanged[i] = 0;
            }
            if self.stuck_periods > 0 && self.unchanged[i] >= self.stuck_periods {
                self.stuck[i] = true;
            }
        }
        self.last_counts = Some(*counts);
        for i in 0..self.joints {
            if let Some((good_tick, good_q)) = self.last_good {
                let periods = tick.saturating_sub(good_tick).max(1) as f64;
                if (q[i] - good_q[i]).abs() > self.max_step_rad[i] * periods + self.slack_rad[i] {
                    note(&mut self.found, i, Implausible::Jump);
                }
            }
            if self.stuck[i] {
                note(&mut self.found, i, Implausible::Stuck);
            }
            let bad = |raw: u16| raw < self.pressure_min_raw || raw >= self.pressure_max_raw;
            if self.check_pressure && (bad(pressures.0[i]) || bad(pressures.1[i])) {
                note(&mut self.found, i, Implausible::Pressure);
            }
        }
        if first.is_none() {
            self.last_good = Some((tick, *q));
        }
        first
    }

    /// Implausible frames found so far, by joint and reason
    /// ([`Implausible`] as the index).
    pub fn found(&self) -> &[[u64; 3]; MAX_JOINTS] {
        &self.found
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::Config;
    use flowbound_model::sensors::Encoder;

    fn setup() -> (Boom, SensorsConfig, Plausibility, Encoder) {
        let c = Config::embedded_default();
        let boom = c.boom();
        let p = Plausibility::new(&boom, &c.sensors, c.valves.dead_zone, true);
        (
            boom,
            c.sensors.clone(),
            p,
            Encoder::new(c.sensors.encoder_bits),
        )
    }

    const OK_P: [u16; MAX_JOINTS] = [400; MAX_JOINTS];

    #[test]
    fn the_fastest_joint_rates_follow_the_valves() {
        let (boom, ..) = setup();
        let rates = max_joint_rates(&boom);
        for (i, r) in rates.iter().enumerate().take(boom.joint_count) {
            assert!(
                r.is_finite() && *r > 0.05 && *r < 5.0,
                "joint {i}: {r} rad/s"
            );
            // Full flow at the pose of `r` can move it no faster.
            let flow = boom.valve_a_limit_m3s[i].max(boom.valve_b_limit_m3s[i]);
            let q = (boom.q_min[i] + boom.q_max[i]) / 2.0;
            assert!(boom.actuators[i].joint_velocity(q, flow).abs() <= r + 1e-12);
        }
    }

    #[test]
    fn a_jump_is_implausible_until_the_joint_could_have_got_there() {
        let (boom, sensors, mut p, enc) = setup();
        let mut q = boom.q_home;
        let spool = [0.0; MAX_JOINTS];
        for tick in 0..10 {
            let counts = q.map(|a| enc.counts(a));
            let q_read = counts.map(|c| enc.angle(c));
            assert_eq!(
                p.check(tick, &counts, &q_read, (&OK_P, &OK_P), &spool),
                None
            );
        }
        // The lift encoder reads 10° off, and stays off.
        q[1] += 10f64.to_radians();
        let counts = q.map(|a| enc.counts(a));
        let q_read = counts.map(|c| enc.angle(c));
        let step = max_joint_rates(&boom)[1] * boom.dt_s * sensors.rate_margin;
        let periods_needed = (10f64.to_radians() / step).ceil() as u64;
        let mut implausible = 0;
        for tick in 10..10 + periods_needed + 5 {
            if p.check(tick, &counts, &q_read, (&OK_P, &OK_P), &spool)
                .is_some()
            {
                implausible += 1;
            } else {
                break;
            }
        }
        // Two counts of slack let it through a few periods early.
        let slack_periods = (p.slack_rad[1] / step).ceil() as u64;
        assert!(
            implausible + slack_periods + 1 >= periods_needed && implausible <= periods_needed,
            "{implausible} of {periods_needed}"
        );
        assert!(implausible > 100, "a 10° jump is no lift motion of 1 ms");
        assert_eq!(p.found()[1][Implausible::Jump as usize], implausible);
        assert_eq!(p.found()[0], [0; 3]);
    }

    #[test]
    fn a_stuck_encoder_is_found_while_commanded_and_released_when_it_moves() {
        let (boom, sensors, mut p, enc) = setup();
        let counts = boom.q_home.map(|a| enc.counts(a));
        let q = counts.map(|c| enc.angle(c));
        let mut open = [0.0; MAX_JOINTS];
        // At rest, spools closed: never stuck.
        for tick in 0..1000 {
            assert_eq!(p.check(tick, &counts, &q, (&OK_P, &OK_P), &open), None);
        }
        open[2] = p.stuck_min_spool;
        let mut first = None;
        for tick in 1000..1000 + 2 * sensors.stuck_periods as u64 {
            if let Some(f) = p.check(tick, &counts, &q, (&OK_P, &OK_P), &open) {
                first.get_or_insert((tick, f));
            }
        }
        assert_eq!(
            first,
            Some((
                1000 + sensors.stuck_periods as u64 - 1,
                (2, Implausible::Stuck)
            ))
        );
        // Latched, also once the spool is closed again (neutral).
        let tick = 1000 + 2 * sensors.stuck_periods as u64;
        assert!(
            p.check(tick, &counts, &q, (&OK_P, &OK_P), &[0.0; MAX_JOINTS])
                .is_some()
        );
        // The counts move: plausible again.
        let mut moved = counts;
        moved[2] += 1;
        let q2 = moved.map(|c| enc.angle(c));
        assert_eq!(p.check(tick + 1, &moved, &q2, (&OK_P, &OK_P), &open), None);
    }

    #[test]
    fn a_pressure_below_the_floor_or_saturated_is_implausible_where_measured() {
        let (boom, sensors, mut p, enc) = setup();
        let counts = boom.q_home.map(|a| enc.counts(a));
        let q = counts.map(|c| enc.angle(c));
        let spool = [0.0; MAX_JOINTS];
        let mut zero = OK_P;
        zero[3] = 0;
        assert_eq!(
            p.check(0, &counts, &q, (&OK_P, &zero), &spool),
            Some((3, Implausible::Pressure))
        );
        let mut full = OK_P;
        full[0] = 4095;
        assert_eq!(
            p.check(1, &counts, &q, (&full, &OK_P), &spool),
            Some((0, Implausible::Pressure))
        );
        assert_eq!(p.check(2, &counts, &q, (&OK_P, &OK_P), &spool), None);
        let mut no_sensors = Plausibility::new(&boom, &sensors, 0.3, false);
        assert_eq!(
            no_sensors.check(0, &counts, &q, (&zero, &zero), &spool),
            None
        );
    }
}
