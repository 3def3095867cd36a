//! The plant: the simulated boom (the default first process of the stack).
//!
//! Per valve section and step: dead-zone on the command, first-order spool
//! lag, demanded flow `Q_dem = Q_max(direction)·|spool|`, and delivered flow
//! `Q = Q_dem · min(1, sqrt(max(p_s − p_L, 0) / Δp_c))` with `p_L` the load
//! pressure of the fed chamber, from the gravity load in the current pose.
//! That is a pre-compensated load-sensing valve like the PVG: when the total
//! demand fits the pump, `p_s = max p_L + margin` and every section gets its
//! demand; when it does not, the pump saturates and `p_s` is solved from
//! `Σ Q_i(p_s) = Q_pump` (monotone: bisection), so the least-loaded actuator
//! takes the most flow and the most-loaded starves — the effect that ruins
//! tracking without flow-bounded scaling.
//!
//! Cylinder velocity follows from delivered flow and area; joints are
//! integrated and stop at their limits. A joint driven into its limit (a
//! cylinder at the end of its stroke) reads its driving chamber at the
//! relief pressure, as a real one does; so does a joint pressing the tool
//! on an obstacle ([`contact`]) once the contact force has raised it there.
//! Chamber readings never exceed the relief pressure. Sensors are quantized like the real
//! ones (14-bit encoders, 12-bit pressures). Everything is deterministic.
//!
//! The supply ([`flowbound_model::supply`]): with a pressure cut-off the
//! pump destrokes over its band below it (its flow scaled down at the
//! load-sensing pressure, none at the cut-off) and never exceeds it. With
//! `[pump.engine]` a diesel drives the pump: its speed is a state, the pump
//! delivers at most displacement × speed × η_vol, and takes the torque
//! `p·V / (2π η_mech)` (`V` the displacement it strokes to) against the
//! governed torque at the engine's speed. A load above the curve lugs the
//! speed down, and the pump's flow with it; below the stall speed the
//! engine stops for good: an event ([`PlantSim::engine_stalled_at`]), the
//! pump gives nothing, the boom stops, and every frame says so
//! (`engine_state`).
#![deny(missing_docs)]

pub mod contact;

use flowbound_messages::{EngineState, Header, MAX_JOINTS, SensorFrame, ValveCommand};
use flowbound_model::chain::{Chain, JointKind};
use flowbound_model::config::{Boom, Config, Obstacle};
use flowbound_model::hydraulics::{Actuator, divide_flow, ls_pressure};
use flowbound_model::sensors::{Encoder, PressureSensor};
use flowbound_model::supply::Supply;
use flowbound_model::units::bar_to_pa;
use flowbound_stage::{StateError, StateReader, StateWriter};
use glam::DVec3;

/// Standard gravity, m/s².
const GRAVITY: f64 = 9.80665;

/// The simulated boom.
#[derive(Debug, Clone)]
pub struct PlantSim {
    chain: Chain,
    joints: usize,
    machine_hash: u64,
    link_mass_kg: [f64; MAX_JOINTS],
    link_com_m: [DVec3; MAX_JOINTS],
    actuators: [Actuator; MAX_JOINTS],
    q_min: [f64; MAX_JOINTS],
    q_max: [f64; MAX_JOINTS],
    a_limits: [f64; MAX_JOINTS],
    b_limits: [f64; MAX_JOINTS],
    dead_zone: f64,
    spool_alpha: f64,
    supply: f64,
    margin: f64,
    compensator: f64,
    friction: f64,
    max_pressure: f64,
    /// The obstacle and its contact stiffness, N/m.
    obstacle: Option<(Obstacle, f64)>,
    dt_s: f64,
    encoders: [Encoder; MAX_JOINTS],
    pressure_sensor: PressureSensor,
    q: [f64; MAX_JOINTS],
    spool: [f64; MAX_JOINTS],
    delivered: [f64; MAX_JOINTS],
    pump_pressure_pa: f64,
    /// The supply's model (cut-off, displacement, engine).
    supply_model: Supply,
    /// The engine's speed, rad/s (0 without an engine, or stalled).
    engine_speed_rad_s: f64,
    /// The tick at which the engine stalled, if it has.
    engine_stall_tick: Option<u64>,
    /// The pump's shaft power in the last step, W (with an engine).
    shaft_power_w: f64,
    tick: u64,
    seq: u64,
}

impl PlantSim {
    /// A boom at rest at pose `q0`.
    pub fn new(config: &Config, boom: &Boom, q0: [f64; MAX_JOINTS]) -> Self {
        let pressure_sensor = PressureSensor::from_config(&config.sensors);
        PlantSim {
            chain: boom.chain,
            joints: boom.joint_count,
            machine_hash: boom.machine_hash,
            link_mass_kg: boom.link_mass_kg,
            link_com_m: boom.link_com_m,
            actuators: boom.actuators,
            q_min: boom.q_min,
            q_max: boom.q_max,
            a_limits: boom.valve_a_limit_m3s,
            b_limits: boom.valve_b_limit_m3s,
            dead_zone: config.valves.dead_zone,
            spool_alpha: 1.0 - (-boom.dt_s / config.valves.spool_time_constant_s).exp(),
            supply: boom.supply_m3s,
            margin: boom.ls_margin_pa,
            compensator: bar_to_pa(config.plant.compensator_dp_bar),
            friction: bar_to_pa(config.plant.friction_pressure_bar),
            max_pressure: boom.max_pressure_pa,
            obstacle: boom.obstacle,
            dt_s: boom.dt_s,
            encoders: boom.encoders,
            pressure_sensor,
            q: q0,
            spool: [0.0; MAX_JOINTS],
            delivered: [0.0; MAX_JOINTS],
            pump_pressure_pa: 0.0,
            // An engine starts governed at no load: high idle.
            engine_speed_rad_s: boom
                .supply
                .engine
                .as_ref()
                .map_or(0.0, |e| e.high_idle_rad_s),
            supply_model: boom.supply.clone(),
            engine_stall_tick: None,
            shaft_power_w: 0.0,
            tick: 0,
            seq: 0,
        }
    }

    /// Writes the simulated boom's state for a keyframe: the pose, the
    /// spools, the last step's flows and pump pressure, the engine (speed,
    /// stall, shaft power) and the tick and frame count. The obstacle's
    /// contact is a function of the pose; the rest is the configuration's.
    /// No allocation.
    pub fn save_state(&self, w: &mut StateWriter<'_>) {
        w.put(&self.q);
        w.put(&self.spool);
        w.put(&self.delivered);
        w.put(&self.pump_pressure_pa);
        w.put(&self.engine_speed_rad_s);
        w.put(&self.engine_stall_tick);
        w.put(&self.shaft_power_w);
        w.put(&self.tick);
        w.put(&self.seq);
    }

    /// Reads back what [`PlantSim::save_state`] wrote, into a simulator
    /// built from the same configuration: it goes on as the one that wrote
    /// it would.
    pub fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        r.into(&mut self.q)?;
        r.into(&mut self.spool)?;
        r.into(&mut self.delivered)?;
        r.into(&mut self.pump_pressure_pa)?;
        r.into(&mut self.engine_speed_rad_s)?;
        r.into(&mut self.engine_stall_tick)?;
        r.into(&mut self.shaft_power_w)?;
        r.into(&mut self.tick)?;
        r.into(&mut self.seq)
    }

    /// The true joint angles (not quantized).
    pub fn q(&self) -> [f64; MAX_JOINTS] {
        self.q
    }

    /// The spool openings after dead-zone and lag, in [−1, 1].
    pub fn spool_openings(&self) -> [f64; MAX_JOINTS] {
        self.spool
    }

    /// Signed flows delivered in the last step, m³/s.
    pub fn delivered_flows(&self) -> [f64; MAX_JOINTS] {
        self.delivered
    }

    /// Each section's delivered flow as a signed fraction of its valve's
    /// flow at full spool on that side (+ A side): what a valve that
    /// estimates its own flow reports (ISOBUS estimated flow, in %).
    pub fn delivered_fractions(&self) -> [f64; MAX_JOINTS] {
        std::array::from_fn(|i| {
            let q = self.delivered[i];
            let limit = if q >= 0.0 {
                self.a_limits[i]
            } else {
                self.b_limits[i]
            };
            if limit > 0.0 { q / limit } else { 0.0 }
        })
    }

    /// Pump pressure in the last step, Pa.
    pub fn pump_pressure_pa(&self) -> f64 {
        self.pump_pressure_pa
    }

    /// The engine's speed, rad/s (0 without one, or stalled).
    pub fn engine_speed_rad_s(&self) -> f64 {
        self.engine_speed_rad_s
    }

    /// The tick at whose step the engine stalled, if it has.
    pub fn engine_stalled_at(&self) -> Option<u64> {
        self.engine_stall_tick
    }

    /// The pump's shaft power in the last step, W (0 without an engine).
    pub fn shaft_power_w(&self) -> f64 {
        self.shaft_power_w
    }

    /// The engine's state for the frame.
    fn engine_state(&self) -> EngineState {
        match (&self.supply_model.engine, self.engine_stall_tick) {
            (None, _) => EngineState::None,
            (Some(_), None) => EngineState::Running,
            (Some(_), Some(_)) => EngineState::Stalled,
        }
    }

    /// The flow the pump can give this step and the highest pressure it
    /// reaches: `supply_lpm`, at most displacement × the engine's speed
    /// (nothing stalled), destroked by the cut-off at the load-sensing
    /// pressure `demand` and `load` ask for; the relief or the cut-off.
    fn available_supply(&self, demand: &[f64], load: &[f64]) -> (f64, f64) {
        let model = &self.supply_model;
        let mut supply = self.supply;
        if model.engine.is_some() {
            supply = match self.engine_stall_tick {
                Some(_) => 0.0,
                None => model
                    .displaced_flow_m3s(self.engine_speed_rad_s)
                    .map_or(supply, |q| supply.min(q)),
            };
        }
        let Some(cutoff) = model.cutoff else {
            return (supply, self.max_pressure);
        };
        let ls = ls_pressure(demand, load, self.margin, self.max_pressure);
        (
            supply * model.destroke(ls),
            self.max_pressure.min(cutoff.cutoff_pa),
        )
    }

    /// Advances the engine one step against the pump delivering `flow` at
    /// `pressure`: the governed torque less the pump's accelerates it; below
    /// the stall speed it stops.
    fn advance_engine(&mut self, flow: f64, pressure: f64) {
        let Some(engine) = &self.supply_model.engine else {
            return;
        };
        if self.engine_stall_tick.is_some() {
            self.shaft_power_w = 0.0;
            return;
        }
        let speed = self.engine_speed_rad_s;
        let load = self.supply_model.pump_torque_nm(flow, pressure, speed);
        self.shaft_power_w = load * speed;
        let accel = (engine.governed_torque(speed) - load) / engine.inertia_kgm2;
        self.engine_speed_rad_s = speed + accel * self.dt_s;
        if self.engine_speed_rad_s < engine.stall_rad_s {
            self.engine_speed_rad_s = 0.0;
            self.engine_stall_tick = Some(self.tick);
        }
    }

    /// Gravity force each actuator must push to hold the pose, N
    /// (positive pushes toward extension; 0 for a motor, whose pressure is
    /// not modelled). The holding torque (or force) of joint `i` is
    /// `Σ_k m_k g ∂z_k/∂q_i` over the links' centres of mass `z_k`; the
    /// cylinder pushes it through its ratio `dx/dq`.
    pub fn holding_forces(&self) -> [f64; MAX_JOINTS] {
        let (frames, tip) = self.chain.frames(&self.q);
        let mut torque = [0.0; MAX_JOINTS];
        if let Some(force) = self.contact_force(tip) {
            // The spring's energy gradient: −Fᵀ ∂p/∂q_i.
            let jac = self.chain.point_jacobian(&frames, tip, self.joints);
            for i in 0..self.joints {
                let column = DVec3::new(jac[(0, i)], jac[(1, i)], jac[(2, i)]);
                torque[i] -= force.dot(column);
            }
        }
        for k in 0..self.joints {
            if self.link_mass_kg[k] == 0.0 {
                continue;
            }
            let com = frames[k].origin + frames[k].rotation * self.link_com_m[k];
            let weight = GRAVITY * self.link_mass_kg[k];
            // ∂z/∂q_i of the centre of mass: the z row of its Jacobian
            // column, for every joint that moves it.
            for i in 0..=k {
                let f = &frames[i];
                let dz_dq = match self.chain.joints[i].kind {
                    JointKind::Revolute => f.axis.cross(com - f.origin).z,
                    JointKind::Prismatic => f.axis.z,
                };
                torque[i] += weight * dz_dq;
            }
        }
        let mut forces = [0.0; MAX_JOINTS];
        for j in 0..self.joints {
            if let Actuator::Cylinder(c) = &self.actuators[j] {
                let ratio = c.velocity_ratio(self.q[j]);
                forces[j] = if ratio.abs() > 1e-9 {
                    torque[j] / ratio
                } else {
                    0.0
                };
            }
        }
        forces
    }

    /// The force the obstacle exerts on the tool tip at `tip`, N, if it
    /// is inside.
    fn contact_force(&self, tip: DVec3) -> Option<DVec3> {
        let (obstacle, stiffness) = self.obstacle.as_ref()?;
        let (depth, normal) = contact::penetration(obstacle, tip)?;
        Some(normal * (stiffness * depth))
    }

    /// The tool tip's depth inside the obstacle, m (0 outside or without
    /// one).
    pub fn contact_depth_m(&self) -> f64 {
        let tip = self.chain.forward(&self.q);
        self.obstacle
            .as_ref()
            .and_then(|(o, _)| contact::penetration(o, tip))
            .map_or(0.0, |(d, _)| d)
    }

    /// `true` when joint `i`'s open spool drives it into the limit it is
    /// at (a cylinder at the end of its stroke).
    fn driven_into_limit(&self, i: usize) -> bool {
        let s = self.spool[i];
        if s == 0.0 {
            return false;
        }
        let direction = s.signum() * self.actuators[i].direction_sign(self.q[i]);
        (direction > 0.0 && self.q[i] >= self.q_max[i])
            || (direction < 0.0 && self.q[i] <= self.q_min[i])
    }

    /// Chamber pressures from the holding forces (A, B), Pa.
    fn chamber_pressures(
        &self,
        forces: &[f64; MAX_JOINTS],
    ) -> ([f64; MAX_JOINTS], [f64; MAX_JOINTS]) {
        let mut pa = [0.0; MAX_JOINTS];
        let mut pb = [0.0; MAX_JOINTS];
        pa[..self.joints].fill(self.friction);
        pb[..self.joints].fill(self.friction);
        for i in 0..self.joints {
            if let Actuator::Cylinder(c) = &self.actuators[i] {
                let f = forces[i];
                // The holding chamber carries the load; the other sees back-pressure.
                pa[i] += f.max(0.0) / (c.area_a_m2 * c.count);
                pb[i] += (-f).max(0.0) / (c.area_b_m2 * c.count);
            }
            // At an end stop the pump pushes its driving chamber to relief;
            // no chamber holds more (the relief valve opens).
            if self.driven_into_limit(i) {
                if self.spool[i] > 0.0 {
                    pa[i] = self.max_pressure;
                } else {
                    pb[i] = self.max_pressure;
                }
            }
            pa[i] = pa[i].min(self.max_pressure);
            pb[i] = pb[i].min(self.max_pressure);
        }
        (pa, pb)
    }

    /// The sensor frame for the current state (the unused joint slots
    /// zero), for this machine.
    pub fn frame(&self) -> SensorFrame {
        let forces = self.holding_forces();
        let (pa, pb) = self.chamber_pressures(&forces);
        let n = self.joints;
        let raw = |p: &[f64; MAX_JOINTS], j: usize| {
            if j < n {
                self.pressure_sensor.raw(p[j])
            } else {
                0
            }
        };
        SensorFrame {
            header: Header {
                seq: self.seq,
                tick: self.tick,
                machine_hash: self.machine_hash,
                joint_count: n as u32,
                ..Header::default()
            },
            encoder_counts: std::array::from_fn(|j| {
                if j < n {
                    self.encoders[j].counts(self.q[j])
                } else {
                    0
                }
            }),
            pressure_a_raw: std::array::from_fn(|j| raw(&pa, j)),
            pressure_b_raw: std::array::from_fn(|j| raw(&pb, j)),
            valid: 1,
            pump_flow_valid: 1,
            pump_flow_m3s: self.delivered.iter().map(|f| f.abs()).sum(),
            engine_state: self.engine_state() as u32,
            engine_speed_rad_s: self.engine_speed_rad_s,
            // The simulated valves report no flow of their own, as plain
            // proportional valves do not.
            ..SensorFrame::default()
        }
    }

    /// Advances one period with `command` on the valves (a non-finite or
    /// invalid command means neutral spools) and returns the next frame.
    pub fn step(&mut self, command: &ValveCommand) -> SensorFrame {
        let usable = command.valid != 0 && command.spool.iter().all(|s| s.is_finite());
        let forces = self.holding_forces();
        let (pa, pb) = self.chamber_pressures(&forces);
        let mut demand = [0.0; MAX_JOINTS];
        let mut load = [0.0; MAX_JOINTS];
        // Only the machine's sections: a value in an unused slot opens nothing.
        for i in 0..self.joints {
            let u = if usable {
                command.spool[i].clamp(-1.0, 1.0)
            } else {
                0.0
            };
            let opening = (u.abs() - self.dead_zone).max(0.0) / (1.0 - self.dead_zone) * u.signum();
            self.spool[i] += (opening - self.spool[i]) * self.spool_alpha;
            let s = self.spool[i];
            demand[i] = s.abs()
                * if s >= 0.0 {
                    self.a_limits[i]
                } else {
                    self.b_limits[i]
                };
            load[i] = if s >= 0.0 { pa[i] } else { pb[i] };
        }
        let mut magnitude = [0.0; MAX_JOINTS];
        let n = self.joints;
        let (supply, max_pressure) = self.available_supply(&demand[..n], &load[..n]);
        self.pump_pressure_pa = divide_flow(
            &demand[..n],
            &load[..n],
            supply,
            self.margin,
            self.compensator,
            max_pressure,
            &mut magnitude[..n],
        );
        self.advance_engine(magnitude[..n].iter().sum(), self.pump_pressure_pa);
        for i in 0..self.joints {
            let flow = magnitude[i] * self.spool[i].signum();
            self.delivered[i] = flow;
            let qd = self.actuators[i].joint_velocity(self.q[i], flow);
            self.q[i] = (self.q[i] + qd * self.dt_s).clamp(self.q_min[i], self.q_max[i]);
        }
        self.tick += 1;
        self.seq += 1;
        self.frame()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::per_joint as slots;
    use flowbound_model::units::lpm_to_m3s;

    #[test]
    fn holding_forces_are_the_potential_energys_gradient_through_each_cylinder() {
        for name in ["x88", "excavator", "patu"] {
            let path = format!("{}/../../config/{name}.toml", env!("CARGO_MANIFEST_DIR"));
            let config = Config::from_file(std::path::Path::new(&path)).unwrap();
            let boom = config.boom();
            // Gravity's potential energy of the links at q, J.
            let energy = |q: &[f64; MAX_JOINTS]| -> f64 {
                let (frames, _) = boom.chain.frames(q);
                boom.joints()
                    .map(|k| {
                        let com = frames[k].origin + frames[k].rotation * boom.link_com_m[k];
                        boom.link_mass_kg[k] * GRAVITY * com.z
                    })
                    .sum()
            };
            let q: [f64; MAX_JOINTS] =
                std::array::from_fn(|j| 0.3 * boom.q_min[j] + 0.7 * boom.q_max[j]);
            assert_eq!(
                boom.q_min[boom.joint_count..],
                boom.q_max[boom.joint_count..]
            );
            let plant = PlantSim::new(&config, &boom, q);
            let forces = plant.holding_forces();
            let h = 1e-6;
            for j in boom.joints() {
                let (mut up, mut down) = (q, q);
                up[j] += h;
                down[j] -= h;
                let torque = (energy(&up) - energy(&down)) / (2.0 * h);
                let expected = match &boom.actuators[j] {
                    Actuator::Cylinder(c) => torque / c.velocity_ratio(q[j]),
                    Actuator::Motor(_) => 0.0,
                };
                assert!(
                    (forces[j] - expected).abs() <= 1e-5 * expected.abs().max(1.0),
                    "{name} joint {j}: {} N, expected {expected} N",
                    forces[j]
                );
            }
        }
    }

    #[test]
    fn flow_division_starves_the_most_loaded() {
        let demand = slots(&[60.0, 130.0, 100.0, 40.0].map(lpm_to_m3s), 0.0);
        let load = slots(&[30.0, 150.0, 90.0, 50.0].map(bar_to_pa), 0.0);
        let supply = lpm_to_m3s(180.0);
        let mut q = [0.0; MAX_JOINTS];
        let p_s = divide_flow(
            &demand,
            &load,
            supply,
            bar_to_pa(20.0),
            bar_to_pa(20.0),
            bar_to_pa(210.0),
            &mut q,
        );
        let total: f64 = q.iter().sum();
        assert!(total <= supply * (1.0 + 1e-12));
        assert!(
            total >= supply * (1.0 - 1e-9),
            "a saturated pump delivers all it has"
        );
        let fraction: [f64; 4] = std::array::from_fn(|i| q[i] / demand[i]);
        // The most loaded section (1) gets the smallest fraction of its demand;
        // fractions fall with load.
        assert!(
            fraction[1] < fraction[2] && fraction[2] < fraction[3] && fraction[3] <= fraction[0]
        );
        assert!(p_s < bar_to_pa(170.0));
    }

    #[test]
    fn demand_within_supply_is_met() {
        let demand = slots(&[20.0, 50.0, 0.0, 10.0].map(lpm_to_m3s), 0.0);
        let load = slots(&[30.0, 150.0, 300.0, 50.0].map(bar_to_pa), 0.0);
        let mut q = [0.0; MAX_JOINTS];
        let p_s = divide_flow(
            &demand,
            &load,
            lpm_to_m3s(180.0),
            bar_to_pa(20.0),
            bar_to_pa(20.0),
            bar_to_pa(210.0),
            &mut q,
        );
        assert_eq!(q, demand);
        assert!((p_s - bar_to_pa(170.0)).abs() < 1e-6);
    }

    #[test]
    fn neutral_holds_and_spool_lags() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let mut plant = PlantSim::new(&c, &boom, boom.q_home);
        for _ in 0..100 {
            plant.step(&ValveCommand::neutral(Header::default()));
        }
        assert_eq!(plant.q(), boom.q_home);
        let open = ValveCommand {
            spool: slots(&[0.0, 1.0], 0.0),
            valid: 1,
            ..Default::default()
        };
        plant.step(&open);
        let first = plant.spool_openings()[1];
        assert!(first > 0.0 && first < 0.05, "first-order lag: {first}");
        for _ in 0..80 {
            plant.step(&open);
        }
        // After one time constant: 1 − 1/e of the way.
        let after = plant.spool_openings()[1];
        assert!((after - (1.0 - (-1.0f64).exp())).abs() < 0.02, "{after}");
        assert!(plant.q()[1] > boom.q_home[1]);
        // A NaN command is neutral.
        let nan = ValveCommand {
            spool: [f64::NAN; MAX_JOINTS],
            valid: 1,
            ..Default::default()
        };
        for _ in 0..2000 {
            plant.step(&nan);
        }
        assert!(plant.spool_openings()[1].abs() < 1e-9);
    }

    /// `config/x88-engine.toml`, `replace` replaced by `by`, at home.
    fn engine_plant(replace: &str, by: &str) -> PlantSim {
        let path = format!(
            "{}/../../config/x88-engine.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(replace));
        let config = Config::from_toml_str(&text.replacen(replace, by, 1), &path).unwrap();
        let boom = config.boom();
        PlantSim::new(&config, &boom, boom.q_home)
    }

    fn lift_open(u: f64) -> ValveCommand {
        ValveCommand {
            spool: slots(&[0.0, u], 0.0),
            valid: 1,
            ..Default::default()
        }
    }

    #[test]
    fn a_heavy_lift_lugs_the_engine_to_a_stall_and_the_boom_stops() {
        let mut plant = engine_plant("x", "x");
        let idle = plant.engine_speed_rad_s();
        let frame = plant.frame();
        assert_eq!(frame.engine_state, EngineState::Running as u32);
        // Full lift: 130 l/min at the lift's load takes more than the
        // engine's 21.9 kW.
        let mut stalled_at = None;
        for k in 0..5000 {
            let frame = plant.step(&lift_open(1.0));
            if frame.engine_state == EngineState::Stalled as u32 {
                stalled_at = Some(k);
                break;
            }
            assert!(plant.engine_speed_rad_s() <= idle);
        }
        let k = stalled_at.expect("the engine stalls");
        assert_eq!(plant.engine_stalled_at(), Some(k as u64));
        assert_eq!(plant.engine_speed_rad_s(), 0.0);
        // Stopped for good: no flow, the boom stands.
        let q = plant.q();
        for _ in 0..100 {
            let frame = plant.step(&lift_open(1.0));
            assert_eq!(frame.pump_flow_m3s, 0.0);
            assert_eq!(frame.engine_state, EngineState::Stalled as u32);
        }
        assert_eq!(plant.q(), q);
        // A light lift (a third of the section's flow) does not stall it:
        // the governor holds it near rated speed.
        let mut plant = engine_plant("x", "x");
        for _ in 0..5000 {
            plant.step(&lift_open(0.5));
        }
        assert_eq!(plant.engine_stalled_at(), None);
        let rpm = plant.engine_speed_rad_s() * 60.0 / std::f64::consts::TAU;
        assert!(rpm > 2200.0 && rpm < 2376.0, "{rpm} rpm");
        assert!(plant.shaft_power_w() > 1e3 && plant.shaft_power_w() < 21.9e3);
    }

    #[test]
    fn at_the_cut_off_the_pump_gives_nothing() {
        // The lift's load at home + the margin is above a 50 bar cut-off.
        let mut plant = engine_plant("cutoff_bar = 200.0", "cutoff_bar = 50.0");
        let (pa, _) = plant.chamber_pressures(&plant.holding_forces());
        assert!(pa[1] + bar_to_pa(20.0) > bar_to_pa(50.0), "{}", pa[1]);
        let q = plant.q();
        for _ in 0..500 {
            let frame = plant.step(&lift_open(1.0));
            assert_eq!(frame.pump_flow_m3s, 0.0);
        }
        assert_eq!(plant.q(), q);
        assert!(plant.pump_pressure_pa() <= bar_to_pa(50.0));
        // Lowering feeds the light B side: it flows.
        plant.step(&lift_open(-1.0));
        for _ in 0..200 {
            plant.step(&lift_open(-1.0));
        }
        assert!(plant.frame().pump_flow_m3s > 0.0);
    }

    #[test]
    fn lift_is_the_most_loaded() {
        let c = Config::embedded_default();
        let boom = c.boom();
        let plant = PlantSim::new(&c, &boom, boom.q_home);
        let f = plant.holding_forces();
        let (pa, _) = plant.chamber_pressures(&f);
        assert!(pa[1] > pa[2] && pa[1] > pa[3], "{pa:?}");
    }
}
