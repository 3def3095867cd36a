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
//!   `stuck_min_opening` of its travel past the dead zone, and nothing the
//!   machine measures explains the standstill; latched until the counts
//!   change.
//! - **Pressure:** a chamber reading below `pressure_min_bar`, the lowest
//!   pressure the circuit holds in any chamber (its back pressure: a
//!   transducer reading less has failed or lost its wire), or at full scale
//!   (saturated). Only where the plant measures pressures; `0` turns the
//!   floor off.
//!
//! **A stall is not a stuck encoder.** A breaker pressing on rock, a crane
//! meeting a load it cannot lift, a joint starved while another takes the
//! pump: the joint stands still while commanded, and the machine says why.
//! A standstill frame is *explained* ([`Stall`]) when
//!
//! - its driving chamber (A for an opening toward A, B otherwise) reads
//!   within `stall_pressure_margin_bar` of the relief pressure: the load
//!   holds it ([`Stall::Relief`]); or
//! - the circuit is short of flow — the sections' commanded flows sum to
//!   more than the supply delivers — and the joint is one the saturated pump
//!   starves: the valves' own flow division ([`divide_flow`]) at the
//!   measured load pressures gives it less than a quarter of what its spool
//!   asks for ([`Stall::Flow`]).
//!
//! An explained frame restarts the stuck count, so a real stuck encoder is
//! still found `stuck_periods` frames after the joint should move again,
//! and a stuck encoder on a moving joint (whose chamber is at neither) is
//! found as before. Where no pressures are measured (CAN without
//! transducers) only the flow balance can explain a standstill, and it
//! cannot say which joint is starved: short of flow explains every
//! standstill; otherwise the check cannot tell a stall against a load from
//! a stuck encoder, and `[sensors] stuck_without_pressure` decides — `warn`
//! (the default: counted, an event, the state stays valid) or `neutral`.
//!
//! Allocation-free; the state is fixed-size.

use flowbound_messages::MAX_JOINTS;
use flowbound_model::config::{Boom, SensorsConfig, StuckWithoutPressure};
use flowbound_model::hydraulics::divide_flow;
use flowbound_model::sensors::PressureSensor;
use flowbound_model::units::bar_to_pa;
use flowbound_stage::{StateError, StateReader, StateWriter};

/// Why a frame was implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Implausible {
    /// An angle moved faster than the joint can.
    Jump = 0,
    /// The counts did not change while the joint was commanded to move,
    /// and nothing measured explains it.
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

/// Why a joint stands still while commanded: what the machine measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stall {
    /// Its driving chamber is at the relief pressure: the load holds it
    /// (a contact, a load it cannot lift, an end stop).
    Relief = 0,
    /// The circuit is short of flow and the saturated pump starves it.
    Flow = 1,
}

impl Stall {
    /// Every reason, in counter order.
    pub const ALL: [Stall; 2] = [Stall::Relief, Stall::Flow];

    /// Its name in counters and events.
    pub fn name(self) -> &'static str {
        match self {
            Stall::Relief => "relief",
            Stall::Flow => "flow",
        }
    }
}

/// What one frame's check found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Findings {
    /// The first (joint, reason) that makes the frame unusable, if any.
    pub implausible: Option<(usize, Implausible)>,
    /// A stuck-looking joint the check cannot confirm (no pressures
    /// measured) and, by `stuck_without_pressure = "warn"`, lets through:
    /// counted, the state stays valid.
    pub unconfirmed_stuck: Option<usize>,
    /// Joints stalled at relief (bit per joint).
    pub stalled_relief: u32,
    /// Joints starved by a saturated pump (bit per joint).
    pub stalled_flow: u32,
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

/// A section a saturated pump gives less than this fraction of what its
/// spool asks for is starved. The estimate's inputs are quantized pressures
/// and the commanded (not the lagging) spools, so a section near the
/// boundary is left to the stuck check: a quarter of even the smallest
/// commanded opening moves a joint many counts in `stuck_periods`.
const STARVED_FRACTION: f64 = 0.25;

/// What the stall explanation needs of the machine's hydraulics.
#[derive(Debug, Clone, Copy)]
struct Circuit {
    a_limit_m3s: [f64; MAX_JOINTS],
    b_limit_m3s: [f64; MAX_JOINTS],
    dead_zone: f64,
    supply_m3s: f64,
    ls_margin_pa: f64,
    compensator_pa: f64,
    relief_pa: f64,
    /// A chamber within this of a pressure is at it, Pa.
    stall_margin_pa: f64,
    /// The flow the pump delivers per revolution (displacement × η_vol),
    /// m³ (`None`: no displacement configured).
    flow_per_rev_m3: Option<f64>,
}

impl Circuit {
    /// The flow each section's commanded spool asks for, m³/s (≥ 0), and
    /// its driving chamber's pressure, Pa.
    fn demand(
        &self,
        i: usize,
        spool: f64,
        pressures: (&[f64; MAX_JOINTS], &[f64; MAX_JOINTS]),
    ) -> (f64, f64) {
        let u = spool.clamp(-1.0, 1.0);
        let opening = ((u.abs() - self.dead_zone).max(0.0) / (1.0 - self.dead_zone)).min(1.0);
        if u >= 0.0 {
            (opening * self.a_limit_m3s[i], pressures.0[i])
        } else {
            (opening * self.b_limit_m3s[i], pressures.1[i])
        }
    }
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
    /// Standing still this many frames while commanded, explained, is a
    /// stall (a quarter of `stuck_periods`: a slow joint's counts stand
    /// still a few frames between changes, which is neither).
    stall_periods: u32,
    /// The spool command from which a joint counts as commanded to move.
    stuck_min_spool: f64,
    /// Pressure readings below this raw value are implausible.
    pressure_min_raw: u16,
    /// … and at or above this one (full scale).
    pressure_max_raw: u16,
    check_pressure: bool,
    stuck_without_pressure: StuckWithoutPressure,
    circuit: Circuit,
    /// The last plausible frame's tick and angles.
    last_good: Option<(u64, [f64; MAX_JOINTS])>,
    last_counts: Option<[u32; MAX_JOINTS]>,
    /// Frames the counts stood still while commanded, explained or not.
    still: [u32; MAX_JOINTS],
    /// … of them since the last explained one.
    unexplained: [u32; MAX_JOINTS],
    stuck: [bool; MAX_JOINTS],
    /// The flow the pump can give now, m³/s: the supply, less where the
    /// frame reports a lugging or stalled engine.
    available_m3s: f64,
    found: [[u64; 3]; MAX_JOINTS],
    stalls: [[u64; 2]; MAX_JOINTS],
}

impl Plausibility {
    /// The checks for `boom` with the `[sensors]` parameters, the valves'
    /// `dead_zone` and the compensators' Δp (Pa); `measures_pressure` says
    /// whether the plant's frames carry pressures.
    pub fn new(
        boom: &Boom,
        sensors: &SensorsConfig,
        dead_zone: f64,
        compensator_pa: f64,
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
            stall_periods: (sensors.stuck_periods / 4).max(1),
            stuck_min_spool: dead_zone + sensors.stuck_min_opening * (1.0 - dead_zone),
            pressure_min_raw: pressure.raw(bar_to_pa(sensors.pressure_min_bar)),
            pressure_max_raw: ((1u32 << sensors.pressure_bits) - 1) as u16,
            check_pressure: measures_pressure,
            stuck_without_pressure: sensors.stuck_without_pressure,
            circuit: Circuit {
                a_limit_m3s: boom.valve_a_limit_m3s,
                b_limit_m3s: boom.valve_b_limit_m3s,
                dead_zone,
                supply_m3s: boom.supply_m3s,
                ls_margin_pa: boom.ls_margin_pa,
                compensator_pa,
                relief_pa: boom.max_pressure_pa,
                stall_margin_pa: bar_to_pa(sensors.stall_pressure_margin_bar),
                flow_per_rev_m3: boom.supply.displaced_flow_m3s(std::f64::consts::TAU),
            },
            available_m3s: boom.supply_m3s,
            last_good: None,
            last_counts: None,
            still: [0; MAX_JOINTS],
            unexplained: [0; MAX_JOINTS],
            stuck: [false; MAX_JOINTS],
            found: [[0; 3]; MAX_JOINTS],
            stalls: [[0; 2]; MAX_JOINTS],
        }
    }

    /// Why each joint in `standing` (bit per joint) stands still, from the
    /// frame's pressures (Pa) and the commanded spools: a bit per joint in
    /// the (relief, flow) masks.
    fn explain(
        &self,
        standing: u32,
        pressures: (&[f64; MAX_JOINTS], &[f64; MAX_JOINTS]),
        spool: &[f64; MAX_JOINTS],
    ) -> (u32, u32) {
        let c = &self.circuit;
        let n = self.joints;
        let mut demand = [0.0; MAX_JOINTS];
        let mut load = [0.0; MAX_JOINTS];
        for i in 0..n {
            (demand[i], load[i]) = c.demand(i, spool[i], pressures);
        }
        let short = demand[..n].iter().sum::<f64>() > self.available_m3s;
        let mut delivered = [0.0; MAX_JOINTS];
        if short && self.check_pressure {
            divide_flow(
                &demand[..n],
                &load[..n],
                self.available_m3s,
                c.ls_margin_pa,
                c.compensator_pa,
                c.relief_pa,
                &mut delivered[..n],
            );
        }
        let (mut relief, mut flow) = (0, 0);
        for i in (0..n).filter(|i| standing & (1 << i) != 0) {
            if self.check_pressure && load[i] >= c.relief_pa - c.stall_margin_pa {
                relief |= 1 << i;
            } else if short && (!self.check_pressure || delivered[i] < STARVED_FRACTION * demand[i])
            {
                flow |= 1 << i;
            }
        }
        (relief, flow)
    }

    /// Takes the engine a frame reports (`EngineState` code, speed in
    /// rad/s): a stalled engine gives no flow, a lugging one displacement ×
    /// its speed, so a joint standing still for it is starved, not stuck.
    pub fn set_engine(&mut self, state: u32, speed_rad_s: f64) {
        let c = &self.circuit;
        self.available_m3s = match state {
            2 => 0.0,
            1 => c.flow_per_rev_m3.map_or(c.supply_m3s, |d| {
                c.supply_m3s.min(d * speed_rad_s / std::f64::consts::TAU)
            }),
            _ => c.supply_m3s,
        };
    }

    /// Checks one valid frame of tick `tick`: its counts, their angles `q`,
    /// its raw pressures and their values in Pa, and `spool`, the latest
    /// valve command (what the joints were commanded to do). Counts every
    /// finding.
    pub fn check(
        &mut self,
        tick: u64,
        counts: &[u32; MAX_JOINTS],
        q: &[f64; MAX_JOINTS],
        raw: (&[u16; MAX_JOINTS], &[u16; MAX_JOINTS]),
        pressures: (&[f64; MAX_JOINTS], &[f64; MAX_JOINTS]),
        spool: &[f64; MAX_JOINTS],
    ) -> Findings {
        let mut standing = 0u32;
        for i in 0..self.joints {
            let same = self.last_counts.is_some_and(|c| c[i] == counts[i]);
            if !same {
                self.still[i] = 0;
                self.unexplained[i] = 0;
                self.stuck[i] = false;
            } else if spool[i].abs() >= self.stuck_min_spool {
                self.still[i] = self.still[i].saturating_add(1);
                if !self.stuck[i] {
                    standing |= 1 << i;
                }
            } else if !self.stuck[i] {
                self.still[i] = 0;
                self.unexplained[i] = 0;
            }
        }
        self.last_counts = Some(*counts);
        let (relief, flow) = if standing != 0 {
            self.explain(standing, pressures, spool)
        } else {
            (0, 0)
        };
        let mut out = Findings::default();
        for i in (0..self.joints).filter(|i| standing & (1 << i) != 0) {
            let why = if relief & (1 << i) != 0 {
                Some(Stall::Relief)
            } else if flow & (1 << i) != 0 {
                Some(Stall::Flow)
            } else {
                None
            };
            match why {
                Some(why) => {
                    // Explained: no step toward a stuck finding.
                    self.unexplained[i] = 0;
                    if self.still[i] >= self.stall_periods {
                        self.stalls[i][why as usize] += 1;
                        match why {
                            Stall::Relief => out.stalled_relief |= 1 << i,
                            Stall::Flow => out.stalled_flow |= 1 << i,
                        }
                    }
                }
                None => self.unexplained[i] = self.unexplained[i].saturating_add(1),
            }
            if self.stuck_periods > 0 && self.unexplained[i] >= self.stuck_periods {
                self.stuck[i] = true;
            }
        }
        let mut note = |found: &mut [[u64; 3]; MAX_JOINTS], i: usize, why: Implausible| {
            found[i][why as usize] += 1;
            out.implausible.get_or_insert((i, why));
        };
        for i in 0..self.joints {
            if let Some((good_tick, good_q)) = self.last_good {
                let periods = tick.saturating_sub(good_tick).max(1) as f64;
                if (q[i] - good_q[i]).abs() > self.max_step_rad[i] * periods + self.slack_rad[i] {
                    note(&mut self.found, i, Implausible::Jump);
                }
            }
            let bad = |raw: u16| raw < self.pressure_min_raw || raw >= self.pressure_max_raw;
            if self.check_pressure && (bad(raw.0[i]) || bad(raw.1[i])) {
                note(&mut self.found, i, Implausible::Pressure);
            }
        }
        for i in (0..self.joints).filter(|&i| self.stuck[i]) {
            self.found[i][Implausible::Stuck as usize] += 1;
            let confirmed =
                self.check_pressure || self.stuck_without_pressure == StuckWithoutPressure::Neutral;
            if confirmed {
                out.implausible.get_or_insert((i, Implausible::Stuck));
            } else {
                out.unconfirmed_stuck.get_or_insert(i);
            }
        }
        if out.implausible.is_none() {
            self.last_good = Some((tick, *q));
        }
        out
    }

    /// Writes what the checks carry from frame to frame (a keyframe's
    /// part): the last plausible frame, the last counts, the standing-still
    /// counts and stuck flags, the pump's available flow and the counters.
    pub fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.last_good);
        w.put(&self.last_counts);
        w.put(&self.still);
        w.put(&self.unexplained);
        w.put(&self.stuck);
        w.put(&self.available_m3s);
        w.put(&self.found);
        w.put(&self.stalls);
    }

    /// Reads back what [`Plausibility::save_state`] wrote.
    pub fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.last_good)?;
        r.into(&mut self.last_counts)?;
        r.into(&mut self.still)?;
        r.into(&mut self.unexplained)?;
        r.into(&mut self.stuck)?;
        r.into(&mut self.available_m3s)?;
        r.into(&mut self.found)?;
        r.into(&mut self.stalls)
    }

    /// Implausible frames found so far, by joint and reason
    /// ([`Implausible`] as the index).
    pub fn found(&self) -> &[[u64; 3]; MAX_JOINTS] {
        &self.found
    }

    /// Stalled frames so far, by joint and reason ([`Stall`] as the index).
    pub fn stalls(&self) -> &[[u64; 2]; MAX_JOINTS] {
        &self.stalls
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
        let p = Plausibility::new(&boom, &c.sensors, c.valves.dead_zone, 1e6, true);
        (
            boom,
            c.sensors.clone(),
            p,
            Encoder::new(c.sensors.encoder_bits),
        )
    }

    const OK_P: [u16; MAX_JOINTS] = [400; MAX_JOINTS];

    /// One frame through the checks, its raw pressures decoded as sensing
    /// does; the first implausible finding.
    fn check(
        p: &mut Plausibility,
        tick: u64,
        counts: &[u32; MAX_JOINTS],
        q: &[f64; MAX_JOINTS],
        raw: (&[u16; MAX_JOINTS], &[u16; MAX_JOINTS]),
        spool: &[f64; MAX_JOINTS],
    ) -> Option<(usize, Implausible)> {
        findings(p, tick, counts, q, raw, spool).implausible
    }

    fn findings(
        p: &mut Plausibility,
        tick: u64,
        counts: &[u32; MAX_JOINTS],
        q: &[f64; MAX_JOINTS],
        raw: (&[u16; MAX_JOINTS], &[u16; MAX_JOINTS]),
        spool: &[f64; MAX_JOINTS],
    ) -> Findings {
        let sensor = PressureSensor::from_config(&Config::embedded_default().sensors);
        let pa = raw.0.map(|r| sensor.pressure(r));
        let pb = raw.1.map(|r| sensor.pressure(r));
        p.check(tick, counts, q, raw, (&pa, &pb), spool)
    }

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
                check(&mut p, tick, &counts, &q_read, (&OK_P, &OK_P), &spool),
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
            if check(&mut p, tick, &counts, &q_read, (&OK_P, &OK_P), &spool).is_some() {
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
            assert_eq!(
                check(&mut p, tick, &counts, &q, (&OK_P, &OK_P), &open),
                None
            );
        }
        open[2] = p.stuck_min_spool;
        let mut first = None;
        for tick in 1000..1000 + 2 * sensors.stuck_periods as u64 {
            if let Some(f) = check(&mut p, tick, &counts, &q, (&OK_P, &OK_P), &open) {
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
            check(
                &mut p,
                tick,
                &counts,
                &q,
                (&OK_P, &OK_P),
                &[0.0; MAX_JOINTS]
            )
            .is_some()
        );
        // The counts move: plausible again.
        let mut moved = counts;
        moved[2] += 1;
        let q2 = moved.map(|c| enc.angle(c));
        assert_eq!(
            check(&mut p, tick + 1, &moved, &q2, (&OK_P, &OK_P), &open),
            None
        );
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
            check(&mut p, 0, &counts, &q, (&OK_P, &zero), &spool),
            Some((3, Implausible::Pressure))
        );
        let mut full = OK_P;
        full[0] = 4095;
        assert_eq!(
            check(&mut p, 1, &counts, &q, (&full, &OK_P), &spool),
            Some((0, Implausible::Pressure))
        );
        assert_eq!(check(&mut p, 2, &counts, &q, (&OK_P, &OK_P), &spool), None);
        let mut no_sensors = Plausibility::new(&boom, &sensors, 0.3, 1e6, false);
        assert_eq!(
            check(&mut no_sensors, 0, &counts, &q, (&zero, &zero), &spool),
            None
        );
    }

    /// A frame of every joint at home, all chambers at `raw`, but the
    /// joints in `at` (joint, A raw, B raw).
    fn pressures(base: u16, at: &[(usize, u16, u16)]) -> ([u16; MAX_JOINTS], [u16; MAX_JOINTS]) {
        let (mut a, mut b) = ([base; MAX_JOINTS], [base; MAX_JOINTS]);
        for &(i, pa, pb) in at {
            a[i] = pa;
            b[i] = pb;
        }
        (a, b)
    }

    #[test]
    fn a_joint_standing_still_at_relief_is_stalled_not_stuck_and_a_stuck_encoder_is_still_found_after()
     {
        let (boom, sensors, mut p, enc) = setup();
        let sensor = PressureSensor::from_config(&sensors);
        let counts = boom.q_home.map(|a| enc.counts(a));
        let q = counts.map(|c| enc.angle(c));
        let mut open = [0.0; MAX_JOINTS];
        open[1] = 0.6;
        // The lift's driving (A) chamber at relief, the spool toward A.
        let relief = sensor.raw(boom.max_pressure_pa);
        let (a, b) = pressures(400, &[(1, relief, 400)]);
        let periods = sensors.stuck_periods as u64;
        let mut stalled_from = None;
        for tick in 0..3 * periods {
            let f = findings(&mut p, tick, &counts, &q, (&a, &b), &open);
            assert_eq!(f.implausible, None, "tick {tick}: a stall is no fault");
            assert_eq!(f.stalled_flow, 0);
            if f.stalled_relief == 1 << 1 {
                stalled_from.get_or_insert(tick);
            }
        }
        // Standing still a quarter of the stuck periods: stalled from then on
        // (the first frame has no previous counts).
        assert_eq!(stalled_from, Some(p.stall_periods as u64));
        assert_eq!(
            p.stalls()[1][Stall::Relief as usize],
            3 * periods - p.stall_periods as u64
        );
        assert_eq!(p.found()[1], [0; 3]);
        // The same standstill with the chamber at its load pressure, the
        // pump not short: nothing explains it, a stuck encoder, found
        // `stuck_periods` frames later as without the stall before it.
        let (a, b) = pressures(400, &[]);
        let mut first = None;
        for tick in 3 * periods..5 * periods {
            if let Some(f) = check(&mut p, tick, &counts, &q, (&a, &b), &open) {
                first.get_or_insert((tick, f));
            }
        }
        assert_eq!(first, Some((4 * periods - 1, (1, Implausible::Stuck))));
    }

    #[test]
    fn a_starved_joint_of_a_saturated_pump_is_stalled_and_a_fed_one_standing_still_is_stuck() {
        let (boom, sensors, mut p, enc) = setup();
        let sensor = PressureSensor::from_config(&sensors);
        let counts = boom.q_home.map(|a| enc.counts(a));
        // Every section open fully: far more than the supply (X88: 345
        // l/min of 180), so the pump pressure falls below the heaviest load.
        let open = [1.0; MAX_JOINTS];
        let demand: f64 = boom.joints().map(|i| boom.valve_a_limit_m3s[i]).sum();
        assert!(demand > boom.supply_m3s);
        // The lift holds 150 bar, the others 30: the lift starves.
        let (a, b) = pressures(
            sensor.raw(flowbound_model::units::bar_to_pa(30.0)),
            &[(1, sensor.raw(flowbound_model::units::bar_to_pa(150.0)), 400)],
        );
        // Only the lift's counts stand still; the others move.
        let mut stalled = 0;
        for tick in 0..2 * sensors.stuck_periods as u64 {
            let mut c = counts;
            for i in [0, 2, 3] {
                c[i] += (tick % 2) as u32;
            }
            let cq = c.map(|x| enc.angle(x));
            let f = findings(&mut p, tick, &c, &cq, (&a, &b), &open);
            assert_eq!(f.implausible, None, "tick {tick}");
            stalled += (f.stalled_flow == 1 << 1) as u64;
        }
        assert!(stalled > sensors.stuck_periods as u64, "{stalled}");
        assert!(p.stalls()[1][Stall::Flow as usize] == stalled);
        // The dipper, at 30 bar, is fed by the same pump: its counts standing
        // still are a stuck encoder.
        let mut first = None;
        let start = 2 * sensors.stuck_periods as u64;
        for tick in start..start + 2 * sensors.stuck_periods as u64 {
            let mut c = counts;
            c[0] += (tick % 2) as u32;
            let cq = c.map(|x| enc.angle(x));
            let f = findings(&mut p, tick, &c, &cq, (&a, &b), &open);
            if let Some(found) = f.implausible {
                first.get_or_insert((tick, found));
            }
        }
        // Their counts last changed on the first tick of this run.
        assert_eq!(
            first,
            Some((
                start + sensors.stuck_periods as u64,
                (2, Implausible::Stuck)
            ))
        );
    }

    #[test]
    fn without_pressures_short_of_flow_explains_a_standstill_and_otherwise_the_policy_decides() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let enc = Encoder::new(c.sensors.encoder_bits);
        let counts = boom.q_home.map(|a| enc.counts(a));
        let q = counts.map(|x| enc.angle(x));
        let zero = [0u16; MAX_JOINTS];
        let periods = c.sensors.stuck_periods as u64;
        for (policy, short) in [
            (StuckWithoutPressure::Warn, false),
            (StuckWithoutPressure::Neutral, false),
            (StuckWithoutPressure::Warn, true),
        ] {
            let mut sensors = c.sensors.clone();
            sensors.stuck_without_pressure = policy;
            let mut p = Plausibility::new(&boom, &sensors, c.valves.dead_zone, 1e6, false);
            let mut open = [0.0; MAX_JOINTS];
            open[1] = 0.6;
            if short {
                open = [1.0; MAX_JOINTS];
            }
            let mut last = Findings::default();
            for tick in 0..2 * periods {
                last = findings(&mut p, tick, &counts, &q, (&zero, &zero), &open);
            }
            match (policy, short) {
                (_, true) => {
                    assert_eq!(last.implausible, None);
                    assert_eq!(last.unconfirmed_stuck, None);
                    assert_eq!(last.stalled_flow, (1 << boom.joint_count) - 1);
                }
                (StuckWithoutPressure::Warn, false) => {
                    assert_eq!(last.implausible, None);
                    assert_eq!(last.unconfirmed_stuck, Some(1));
                    assert!(p.found()[1][Implausible::Stuck as usize] > 0);
                }
                (StuckWithoutPressure::Neutral, false) => {
                    assert_eq!(last.implausible, Some((1, Implausible::Stuck)));
                }
            }
        }
    }
}
