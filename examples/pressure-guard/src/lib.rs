//! An example of an extra stage, added to a run by configuration alone:
//!
//! ```toml
//! [[stack.stage]]
//! name = "pressure_guard"
//! binary = "flowbound-pressure-guard"
//! args = ["--start-bar", "180", "--floor-lpm", "60"]
//! ```
//!
//! It reads the measured chamber pressures (the [`JointState`] the sensing
//! stage publishes) and, as the highest of them approaches the relief
//! pressure, publishes a reduced [`SupplyLimit`]: the configured limit up to
//! `start_bar`, falling linearly to `floor_lpm` at the relief pressure, and
//! held at the floor above it. The flow stage enforces the smaller of its
//! configured schedule and this live limit — the paper's time-varying pump
//! limit, driven by the machine's own state. Less flow means slower
//! actuators, lower flow-induced pressure losses and no relief valve blowing
//! off the excess as heat.
//!
//! The whole stage is [`PressureGuard`] (a [`Stage`] implementation) and a
//! one-line `main` over the runtime's generic runner; the launcher starts
//! and supervises it like the built-in stages (ready barrier, histograms,
//! death detection: if it dies, the run is stopped safely).
#![deny(missing_docs)]

use flowbound_messages::{JointState, SupplyLimit, Topic};
use flowbound_model::units::lpm_to_m3s;
use flowbound_stage::{BuildError, InputFault, Outcome, Stage, StageContext};

/// The guard's parameters (`[[stack.stage]] args`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardParams {
    /// Pressure from which the limit is lowered, Pa.
    pub start_pa: f64,
    /// Relief pressure, where the limit reaches the floor, Pa.
    pub relief_pa: f64,
    /// The limit with no pressure concern (the configured one), m³/s.
    pub nominal_m3s: f64,
    /// The lowest limit it asks for, m³/s.
    pub floor_m3s: f64,
}

impl GuardParams {
    /// Parses `--start-bar X --relief-bar X --floor-lpm X` over the config's
    /// defaults (relief: `[pump] max_pressure_bar`; start: relief − 30 bar;
    /// floor: half the configured limit).
    pub fn from_args(ctx: &StageContext) -> Result<Self, BuildError> {
        let pump = &ctx.config.pump;
        let (mut start_bar, mut relief_bar) = (pump.max_pressure_bar - 30.0, pump.max_pressure_bar);
        let mut floor_lpm = pump.limit_lpm / 2.0;
        let mut it = ctx.args.iter();
        while let Some(key) = it.next() {
            let value = it
                .next()
                .ok_or_else(|| BuildError(format!("pressure guard: {key} needs a value")))?;
            let v: f64 = value
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| {
                    BuildError(format!("pressure guard: {key} `{value}` is not a number"))
                })?;
            match key.as_str() {
                "--start-bar" => start_bar = v,
                "--relief-bar" => relief_bar = v,
                "--floor-lpm" => floor_lpm = v,
                other => {
                    return Err(BuildError(format!(
                        "pressure guard: unknown option {other}"
                    )));
                }
            }
        }
        // `start_bar >= relief_bar` would let a NaN through.
        let ordered = start_bar.partial_cmp(&relief_bar) == Some(std::cmp::Ordering::Less);
        if !ordered || floor_lpm < 0.0 || floor_lpm > pump.limit_lpm {
            return Err(BuildError(format!(
                "pressure guard: needs start-bar < relief-bar and 0 <= floor-lpm <= {} (pump.limit_lpm), got {start_bar}, {relief_bar}, {floor_lpm}",
                pump.limit_lpm
            )));
        }
        Ok(GuardParams {
            start_pa: start_bar * 1e5,
            relief_pa: relief_bar * 1e5,
            nominal_m3s: lpm_to_m3s(pump.limit_lpm),
            floor_m3s: lpm_to_m3s(floor_lpm),
        })
    }

    /// The limit for a highest chamber pressure `p_pa`.
    pub fn limit(&self, p_pa: f64) -> f64 {
        let x = ((p_pa - self.start_pa) / (self.relief_pa - self.start_pa)).clamp(0.0, 1.0);
        self.nominal_m3s + (self.floor_m3s - self.nominal_m3s) * x
    }
}

/// The pressure-guard stage.
#[derive(Debug, Clone)]
pub struct PressureGuard {
    params: GuardParams,
}

impl PressureGuard {
    /// The guard with `params`.
    pub fn new(params: GuardParams) -> Self {
        PressureGuard { params }
    }
}

/// Policy: a joint state that is invalid or not finite gives no new limit
/// (the flow stage keeps the last one it received, which only ever lowers
/// the configured limit). Nothing is published when the state is missing.
impl Stage for PressureGuard {
    const NAME: &'static str = "pressure_guard";
    type Trigger = JointState;
    type Aux = ();
    type Outputs = (SupplyLimit,);

    fn build(ctx: &StageContext) -> Result<Self, BuildError> {
        Ok(PressureGuard::new(GuardParams::from_args(ctx)?))
    }

    fn step(&mut self, state: &JointState, _: &(), out: &mut (SupplyLimit,)) -> Outcome {
        if !state.is_finite() {
            return Outcome::Drop(InputFault::NonFinite);
        }
        if state.valid == 0 {
            return Outcome::Drop(InputFault::Invalid);
        }
        let highest = state
            .pressure_a_pa
            .iter()
            .chain(&state.pressure_b_pa)
            .fold(0.0f64, |m, p| m.max(*p));
        out.0.limit_m3s = self.params.limit(highest);
        Outcome::Publish(state.header)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::Config;

    fn ctx(args: &[&str]) -> StageContext {
        let mut c = StageContext::new(Config::embedded_default());
        c.args = args.iter().map(|s| s.to_string()).collect();
        c
    }

    #[test]
    fn the_limit_falls_from_start_to_relief() {
        let p = GuardParams::from_args(&ctx(&["--start-bar", "150", "--floor-lpm", "60"])).unwrap();
        assert_eq!(p.limit(100e5), lpm_to_m3s(120.0));
        assert_eq!(p.limit(150e5), lpm_to_m3s(120.0));
        assert!((p.limit(180e5) - lpm_to_m3s(90.0)).abs() < 1e-12);
        assert_eq!(p.limit(210e5), lpm_to_m3s(60.0));
        assert_eq!(p.limit(400e5), lpm_to_m3s(60.0));
    }

    #[test]
    fn bad_options_are_errors() {
        assert!(GuardParams::from_args(&ctx(&["--start-bar"])).is_err());
        assert!(GuardParams::from_args(&ctx(&["--start-bar", "x"])).is_err());
        assert!(GuardParams::from_args(&ctx(&["--start-bar", "250"])).is_err());
        assert!(GuardParams::from_args(&ctx(&["--floor-lpm", "500"])).is_err());
        assert!(GuardParams::from_args(&ctx(&["--colour", "1"])).is_err());
    }

    #[test]
    fn bad_states_publish_nothing() {
        let mut g = PressureGuard::build(&ctx(&[])).unwrap();
        let mut out = Default::default();
        let mut s = JointState {
            valid: 1,
            ..Default::default()
        };
        s.pressure_a_pa[1] = 200e5;
        assert!(matches!(g.step(&s, &(), &mut out), Outcome::Publish(_)));
        assert!(out.0.limit_m3s < lpm_to_m3s(120.0));
        s.pressure_b_pa[0] = f64::NAN;
        assert_eq!(
            g.step(&s, &(), &mut out),
            Outcome::Drop(InputFault::NonFinite)
        );
        s.pressure_b_pa[0] = 0.0;
        s.valid = 0;
        assert_eq!(
            g.step(&s, &(), &mut out),
            Outcome::Drop(InputFault::Invalid)
        );
    }
}
