//! `[pump]`: the supply unit and the flow limit the scaling enforces,
//! constant or a schedule over time, and that limit in SI; optionally the
//! supply as a mobile machine has it (the drive's power, the pump's
//! displacement and efficiencies, the pressure cut-off, `[pump.engine]`),
//! turned into a [`Supply`]. Without those keys the supply is the flow
//! limit alone, as before them.

use serde::Deserialize;

use super::check::Checker;
use crate::document::ConfigError;
use crate::schedule::PumpSchedule;
use crate::supply::{BoundMode, Cutoff, Engine, Supply};
use crate::units::{bar_to_pa, cm3_to_m3, lpm_to_m3s};

/// rad/s per rpm.
const RAD_S_PER_RPM: f64 = std::f64::consts::TAU / 60.0;
/// The destroke band below the cut-off where `cutoff_band_bar` is not given, bar.
const DEFAULT_CUTOFF_BAND_BAR: f64 = 10.0;
/// The governor's droop where `engine.droop` is not given.
const DEFAULT_DROOP: f64 = 0.08;

/// `[pump]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PumpConfig {
    /// Flow the supply unit delivers, l/min.
    pub supply_lpm: f64,
    /// Flow limit the scaling algorithm enforces, l/min.
    pub limit_lpm: f64,
    /// Optional time-varying limit: `[[t_s, lpm], ...]`, strictly increasing
    /// times, linearly interpolated, held constant outside. Replaces `limit_lpm`.
    #[serde(default)]
    pub limit_schedule: Option<Vec<[f64; 2]>>,
    /// Load-sensing margin above the highest load pressure, bar.
    pub ls_margin_bar: f64,
    /// Relief (maximum) pressure, bar.
    pub max_pressure_bar: f64,
    /// Which bounds the flow stage enforces: `supply` (flow, power,
    /// pressure, share: the default) or `flow` (flow and share only).
    #[serde(default)]
    pub bound: BoundMode,
    /// The power the pump may take from its drive, kW (a power limiter's
    /// setting: about 90 % of the engine's rated power); none: no power bound.
    #[serde(default)]
    pub drive_power_kw: Option<f64>,
    /// Overall pump efficiency η, (0, 1]; needed with `drive_power_kw` or
    /// `[pump.engine]`.
    #[serde(default)]
    pub efficiency: Option<f64>,
    /// Volumetric efficiency, (0, 1] and ≥ `efficiency` (η = η_vol ·
    /// η_mech); default 1.
    #[serde(default)]
    pub volumetric_efficiency: Option<f64>,
    /// Pump displacement, cm³/rev; with a speed, the flow bound.
    #[serde(default)]
    pub displacement_cm3: Option<f64>,
    /// The pump's shaft speed, rpm (an electric drive; with an engine,
    /// default its rated speed).
    #[serde(default)]
    pub speed_rpm: Option<f64>,
    /// Pressure cut-off, bar (≤ `max_pressure_bar`).
    #[serde(default)]
    pub cutoff_bar: Option<f64>,
    /// The band below the cut-off over which the pump destrokes, bar
    /// (default 10).
    #[serde(default)]
    pub cutoff_band_bar: Option<f64>,
    /// The engine that drives the pump (the simulator lugs and stalls it).
    #[serde(default)]
    pub engine: Option<EngineConfig>,
}

/// `[pump.engine]`: the diesel driving the pump.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EngineConfig {
    /// Rated speed (full-load governed), rpm.
    pub rated_rpm: f64,
    /// Below this speed the engine stops, rpm.
    pub stall_rpm: f64,
    /// Full-load torque curve `[[rpm, N·m], ...]`, speeds strictly
    /// increasing, torques > 0; linear between points, held outside.
    pub torque_curve: Vec<[f64; 2]>,
    /// Rotating inertia of engine and pump, kg·m².
    pub inertia_kgm2: f64,
    /// Governor droop: high idle is `rated · (1 + droop)` (default 0.08).
    #[serde(default)]
    pub droop: Option<f64>,
}

impl PumpConfig {
    /// Checks `[pump]`: positive flows and pressures, and a schedule (if
    /// any) of finite points, flows ≥ 0, times strictly increasing.
    pub(super) fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.positive("pump.supply_lpm", self.supply_lpm)?;
        c.positive("pump.limit_lpm", self.limit_lpm)?;
        c.positive("pump.ls_margin_bar", self.ls_margin_bar)?;
        c.positive("pump.max_pressure_bar", self.max_pressure_bar)?;
        self.validate_supply(c)?;
        let Some(points) = &self.limit_schedule else {
            return Ok(());
        };
        if points.is_empty() {
            return Err(c.err(
                "pump.limit_schedule",
                "needs at least one [t_s, lpm] point".into(),
            ));
        }
        for (i, [t, lpm]) in points.iter().enumerate() {
            c.finite(&format!("pump.limit_schedule[{i}]"), *t)?;
            if !(lpm.is_finite() && *lpm >= 0.0) {
                return Err(c.err(
                    "pump.limit_schedule",
                    format!("point {i}: flow must be finite and ≥ 0, got {lpm}"),
                ));
            }
            if i > 0 && *t <= points[i - 1][0] {
                return Err(c.err(
                    "pump.limit_schedule",
                    format!(
                        "point {i}: times must increase strictly ({t} after {})",
                        points[i - 1][0]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Checks the supply keys: each in its range, and those that need
    /// another (a power or an engine its efficiency, an engine a
    /// displacement, a displacement a speed) with it.
    fn validate_supply(&self, c: &Checker) -> Result<(), ConfigError> {
        let optional = |key: &str, v: Option<f64>| match v {
            Some(v) => c.positive(key, v),
            None => Ok(()),
        };
        let fraction = |key: &str, v: Option<f64>| match v {
            Some(v) if !(v > 0.0 && v <= 1.0) => {
                Err(c.err(key, format!("must be in (0, 1], got {v}")))
            }
            _ => Ok(()),
        };
        optional("pump.drive_power_kw", self.drive_power_kw)?;
        fraction("pump.efficiency", self.efficiency)?;
        fraction("pump.volumetric_efficiency", self.volumetric_efficiency)?;
        if let (Some(eta), Some(vol)) = (self.efficiency, self.volumetric_efficiency)
            && vol < eta
        {
            return Err(c.err(
                "pump.volumetric_efficiency",
                format!("must be ≥ pump.efficiency ({eta}): η = η_vol · η_mech, got {vol}"),
            ));
        }
        optional("pump.displacement_cm3", self.displacement_cm3)?;
        optional("pump.speed_rpm", self.speed_rpm)?;
        optional("pump.cutoff_band_bar", self.cutoff_band_bar)?;
        if let Some(cut) = self.cutoff_bar {
            c.positive("pump.cutoff_bar", cut)?;
            if cut > self.max_pressure_bar {
                return Err(c.err(
                    "pump.cutoff_bar",
                    format!(
                        "must be ≤ pump.max_pressure_bar ({}), got {cut}",
                        self.max_pressure_bar
                    ),
                ));
            }
            let band = self.cutoff_band_bar.unwrap_or(DEFAULT_CUTOFF_BAND_BAR);
            if band >= cut {
                return Err(c.err(
                    "pump.cutoff_band_bar",
                    format!("must be below pump.cutoff_bar ({cut}), got {band}"),
                ));
            }
        } else if self.cutoff_band_bar.is_some() {
            return Err(c.err("pump.cutoff_band_bar", "needs pump.cutoff_bar".into()));
        }
        if (self.drive_power_kw.is_some() || self.engine.is_some()) && self.efficiency.is_none() {
            return Err(c.err(
                "pump.efficiency",
                "missing: pump.drive_power_kw and [pump.engine] need the pump's overall efficiency"
                    .into(),
            ));
        }
        if self.displacement_cm3.is_some() && self.speed_rpm.is_none() && self.engine.is_none() {
            return Err(c.err(
                "pump.speed_rpm",
                "missing: pump.displacement_cm3 needs a speed (pump.speed_rpm or [pump.engine])"
                    .into(),
            ));
        }
        match &self.engine {
            Some(e) => {
                if self.displacement_cm3.is_none() {
                    return Err(c.err(
                        "pump.displacement_cm3",
                        "missing: [pump.engine] drives a pump of a displacement".into(),
                    ));
                }
                e.validate(c)
            }
            None => Ok(()),
        }
    }

    /// The supply model in SI.
    pub(super) fn supply(&self) -> Supply {
        let engine = self.engine.as_ref().map(EngineConfig::engine);
        Supply {
            mode: self.bound,
            drive_power_w: self.drive_power_kw.map(|kw| kw * 1e3),
            efficiency: self.efficiency.unwrap_or(1.0),
            volumetric_efficiency: self.volumetric_efficiency.unwrap_or(1.0),
            displacement_m3: self.displacement_cm3.map(cm3_to_m3),
            speed_rad_s: self
                .speed_rpm
                .map(|r| r * RAD_S_PER_RPM)
                .or(engine.as_ref().map(|e| e.rated_rad_s)),
            cutoff: self.cutoff_bar.map(|cut| Cutoff {
                cutoff_pa: bar_to_pa(cut),
                band_pa: bar_to_pa(self.cutoff_band_bar.unwrap_or(DEFAULT_CUTOFF_BAND_BAR)),
            }),
            engine,
            ..Supply::flow_only(
                lpm_to_m3s(self.supply_lpm),
                bar_to_pa(self.ls_margin_bar),
                bar_to_pa(self.max_pressure_bar),
            )
        }
    }

    /// The flow limit over time: the schedule, else the constant `limit_lpm`.
    pub(super) fn schedule(&self) -> PumpSchedule {
        match &self.limit_schedule {
            Some(points) => PumpSchedule::from_points_lpm(points),
            None => PumpSchedule::constant_lpm(self.limit_lpm),
        }
    }
}

impl EngineConfig {
    /// Checks `[pump.engine]`: speeds positive, stall below rated, a curve
    /// of ≥ 2 points, speeds strictly increasing, torques > 0.
    fn validate(&self, c: &Checker) -> Result<(), ConfigError> {
        c.positive("pump.engine.rated_rpm", self.rated_rpm)?;
        c.positive("pump.engine.stall_rpm", self.stall_rpm)?;
        c.positive("pump.engine.inertia_kgm2", self.inertia_kgm2)?;
        if self.stall_rpm >= self.rated_rpm {
            return Err(c.err(
                "pump.engine.stall_rpm",
                format!(
                    "must be below rated_rpm ({}), got {}",
                    self.rated_rpm, self.stall_rpm
                ),
            ));
        }
        if let Some(d) = self.droop {
            c.positive("pump.engine.droop", d)?;
        }
        let curve = &self.torque_curve;
        if curve.len() < 2 {
            return Err(c.err(
                "pump.engine.torque_curve",
                "needs at least two [rpm, N·m] points".into(),
            ));
        }
        for (i, [rpm, nm]) in curve.iter().enumerate() {
            if !(rpm.is_finite() && nm.is_finite() && *rpm >= 0.0 && *nm > 0.0) {
                return Err(c.err(
                    "pump.engine.torque_curve",
                    format!("point {i}: speed must be finite ≥ 0 and torque finite > 0, got [{rpm}, {nm}]"),
                ));
            }
            if i > 0 && *rpm <= curve[i - 1][0] {
                return Err(c.err(
                    "pump.engine.torque_curve",
                    format!(
                        "point {i}: speeds must increase strictly ({rpm} after {})",
                        curve[i - 1][0]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The engine in SI.
    fn engine(&self) -> Engine {
        let rated = self.rated_rpm * RAD_S_PER_RPM;
        Engine {
            rated_rad_s: rated,
            high_idle_rad_s: rated * (1.0 + self.droop.unwrap_or(DEFAULT_DROOP)),
            stall_rad_s: self.stall_rpm * RAD_S_PER_RPM,
            inertia_kgm2: self.inertia_kgm2,
            torque_curve: self
                .torque_curve
                .iter()
                .map(|[rpm, nm]| (rpm * RAD_S_PER_RPM, *nm))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{machine_with, with};
    use crate::supply::BoundMode;

    /// `config/x88-engine.toml` with one line replaced: the error's key.
    fn key_of(replace: &str, by: &str) -> String {
        let e = machine_with("x88-engine", replace, by)
            .err()
            .unwrap_or_else(|| panic!("{replace} → {by} is accepted"));
        assert!(e.file.ends_with("x88-engine.toml"), "{e}");
        e.key
    }

    #[test]
    fn the_engine_machine_parses_into_its_supply() {
        let c = machine_with("x88-engine", "bound = \"supply\"", "bound = \"supply\"").unwrap();
        let s = c.boom().supply;
        assert_eq!(s.mode, BoundMode::Supply);
        assert_eq!(s.drive_power_w, Some(19.7e3));
        assert_eq!((s.efficiency, s.volumetric_efficiency), (0.85, 0.95));
        let e = s.engine.as_ref().unwrap();
        // 95 N·m at 2200 rpm: 21.9 kW; the drive is 90 % of it.
        assert!((e.rated_power_w() * 0.9 - 19.7e3).abs() < 0.01 * 19.7e3);
        assert_eq!(s.speed_rad_s, Some(e.rated_rad_s));
        assert!((s.cutoff.unwrap().cutoff_pa - 200e5).abs() < 1e-6);
        let flow = machine_with("x88-engine", "bound = \"supply\"", "bound = \"flow\"").unwrap();
        assert_eq!(flow.boom().supply.mode, BoundMode::Flow);
        // A plain [pump]: no supply model, the flow limit alone.
        let plain = with("max_pressure_bar = 210.0", "max_pressure_bar = 210.0").unwrap();
        let s = plain.boom().supply;
        assert_eq!(
            (s.drive_power_w, s.displacement_m3, s.cutoff),
            (None, None, None)
        );
        assert!(s.engine.is_none());
    }

    #[test]
    fn each_supply_key_is_checked_and_named() {
        let cases: &[(&str, &str, &str)] = &[
            (
                "drive_power_kw = 19.7",
                "drive_power_kw = -1.0",
                "pump.drive_power_kw",
            ),
            ("efficiency = 0.85", "efficiency = 1.2", "pump.efficiency"),
            ("efficiency = 0.85", "", "pump.efficiency"),
            (
                "volumetric_efficiency = 0.95\ndisplacement",
                "volumetric_efficiency = 0.8\ndisplacement",
                "pump.volumetric_efficiency",
            ),
            (
                "displacement_cm3 = 85.0",
                "displacement_cm3 = 0.0",
                "pump.displacement_cm3",
            ),
            ("displacement_cm3 = 85.0", "", "pump.displacement_cm3"),
            (
                "cutoff_bar = 200.0",
                "cutoff_bar = 250.0",
                "pump.cutoff_bar",
            ),
            (
                "cutoff_band_bar = 10.0",
                "cutoff_band_bar = 300.0",
                "pump.cutoff_band_bar",
            ),
            ("cutoff_bar = 200.0", "", "pump.cutoff_band_bar"),
            ("bound = \"supply\"", "bound = \"power\"", "pump.bound"),
            (
                "rated_rpm = 2200.0",
                "rated_rpm = 600.0",
                "pump.engine.stall_rpm",
            ),
            (
                "stall_rpm = 700.0",
                "stall_rpm = nan",
                "pump.engine.stall_rpm",
            ),
            (
                "inertia_kgm2 = 0.8",
                "inertia_kgm2 = 0.0",
                "pump.engine.inertia_kgm2",
            ),
            ("droop = 0.08", "droop = -0.1", "pump.engine.droop"),
            (
                "rated_rpm = 2200.0",
                "rated_rpm = 2200.0\nidle_rpm = 800.0",
                "pump.engine.idle_rpm",
            ),
        ];
        for (replace, by, key) in cases {
            assert_eq!(key_of(replace, by), *key, "{replace} → {by}");
        }
        let curve = "torque_curve = [[800.0, 85.0], [1500.0, 102.0], [2200.0, 95.0]]";
        for bad in [
            "torque_curve = [[800.0, 85.0]]",
            "torque_curve = [[800.0, 85.0], [700.0, 102.0]]",
            "torque_curve = [[800.0, 85.0], [1500.0, 0.0]]",
        ] {
            assert_eq!(key_of(curve, bad), "pump.engine.torque_curve", "{bad}");
        }
        // A displacement without a speed or an engine.
        let e = with(
            "max_pressure_bar = 210.0",
            "max_pressure_bar = 210.0\ndisplacement_cm3 = 85.0",
        )
        .unwrap_err();
        assert_eq!(e.key, "pump.speed_rpm");
        assert!(e.problem.contains("needs a speed"), "{e}");
    }
}
