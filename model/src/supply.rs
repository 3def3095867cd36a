//! The supply as a mobile machine has it, in SI: the flow the pump can give
//! at a load-sensing pressure is bounded three ways at once — by flow
//! (displacement × speed × volumetric efficiency, or the configured limit),
//! by the drive's power (`P·η / p`) and by the pressure cut-off (the pump
//! destrokes over a band below it, to zero at it) — and, from outside, by a
//! share of a pump that feeds other consumers too (the live `SupplyLimit`).
//!
//! [`Supply::bound`] takes the minimum, each cycle, at the pressure measured
//! that cycle. The pressure follows from the load (the highest load
//! pressure of the actuators that move, plus the LS margin), not from the
//! speed along the path, so at a measured pressure the power bound is a
//! plain flow bound and Algorithm 1 applies unchanged. [`Engine`] is the
//! simulator's diesel: a torque curve, a droop governor and a stall speed.

use crate::slots::MAX_JOINTS;

/// `[pump] bound`: which bounds the flow stage enforces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoundMode {
    /// The minimum of the flow, power, pressure and share bounds.
    #[default]
    Supply,
    /// The flow bound (and a share) only, as the paper does: power and
    /// pressure are computed and reported but not enforced.
    Flow,
}

/// Which bound set the flow limit of a cycle (FlowDiagnostics
/// `supply_bound`, the trace's `supply_bound` column).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum BoundKind {
    /// Displacement × speed, or the configured limit or schedule.
    Flow = 0,
    /// The drive's power at the measured pressure.
    Power = 1,
    /// The pressure cut-off's destroke.
    Pressure = 2,
    /// A live limit: this consumer's share of the supply (today's
    /// `SupplyLimit`, an arbiter's per-consumer limit).
    Share = 3,
}

impl BoundKind {
    /// Every kind, in code order.
    pub const ALL: [BoundKind; 4] = [
        BoundKind::Flow,
        BoundKind::Power,
        BoundKind::Pressure,
        BoundKind::Share,
    ];

    /// The kind of a code, if it is one.
    pub fn from_code(code: u32) -> Option<BoundKind> {
        Self::ALL.get(code as usize).copied()
    }

    /// Its name in traces and reports.
    pub fn name(self) -> &'static str {
        match self {
            BoundKind::Flow => "flow",
            BoundKind::Power => "power",
            BoundKind::Pressure => "pressure",
            BoundKind::Share => "share",
        }
    }
}

/// A flow bound and the bound that set it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupplyBound {
    /// The flow the supply can give this cycle, m³/s.
    pub limit_m3s: f64,
    /// Which bound it is.
    pub kind: BoundKind,
}

/// The pressure cut-off: the pump destrokes linearly over `band_pa` below
/// `cutoff_pa` and gives nothing at it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cutoff {
    /// Cut-off pressure, Pa.
    pub cutoff_pa: f64,
    /// Destroke band below it, Pa (> 0).
    pub band_pa: f64,
}

/// The simulator's engine: full-load torque against speed, a droop
/// governor, the inertia on the crankshaft and the speed below which it
/// stalls.
#[derive(Debug, Clone, PartialEq)]
pub struct Engine {
    /// Rated (full-load governed) speed, rad/s.
    pub rated_rad_s: f64,
    /// High idle: the governor's no-load speed, `rated · (1 + droop)`, rad/s.
    pub high_idle_rad_s: f64,
    /// Below this speed the engine stops, rad/s.
    pub stall_rad_s: f64,
    /// Rotating inertia (engine and pump), kg·m².
    pub inertia_kgm2: f64,
    /// Full-load torque curve `(rad/s, N·m)`, speeds strictly increasing;
    /// linear between points, held outside.
    pub torque_curve: Vec<(f64, f64)>,
}

impl Engine {
    /// Full-load torque at `speed`, N·m. Allocation-free.
    pub fn full_load_torque(&self, speed: f64) -> f64 {
        let pts = &self.torque_curve;
        if speed <= pts[0].0 {
            return pts[0].1;
        }
        for w in pts.windows(2) {
            let ((wa, ta), (wb, tb)) = (w[0], w[1]);
            if speed <= wb {
                return ta + (tb - ta) * (speed - wa) / (wb - wa);
            }
        }
        pts[pts.len() - 1].1
    }

    /// The torque the governor gives at `speed`, N·m: full load at and
    /// below rated speed (the engine lugs along its curve), falling
    /// linearly to none at high idle (the droop).
    pub fn governed_torque(&self, speed: f64) -> f64 {
        let fuel = ((self.high_idle_rad_s - speed) / (self.high_idle_rad_s - self.rated_rad_s))
            .clamp(0.0, 1.0);
        fuel * self.full_load_torque(speed)
    }

    /// Power at rated speed and full load, W.
    pub fn rated_power_w(&self) -> f64 {
        self.full_load_torque(self.rated_rad_s) * self.rated_rad_s
    }
}

/// The supply model of `[pump]`, in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Supply {
    /// Which bounds are enforced.
    pub mode: BoundMode,
    /// The power the pump may take from its drive, W (`None`: no power
    /// bound).
    pub drive_power_w: Option<f64>,
    /// Overall pump efficiency η (hydraulic power out / shaft power in);
    /// 1 where not configured.
    pub efficiency: f64,
    /// Volumetric efficiency (delivered / displaced flow); 1 where not
    /// configured.
    pub volumetric_efficiency: f64,
    /// Pump displacement, m³/rev (`None`: the flow bound is the configured
    /// limit alone).
    pub displacement_m3: Option<f64>,
    /// The pump shaft speed the flow bound assumes where none is measured,
    /// rad/s: `speed_rpm`, or the engine's rated speed.
    pub speed_rad_s: Option<f64>,
    /// The pressure cut-off, if any.
    pub cutoff: Option<Cutoff>,
    /// The supply unit's flow (`supply_lpm`), m³/s: the pump's maximum
    /// where no displacement is given.
    pub supply_m3s: f64,
    /// LS margin, Pa.
    pub ls_margin_pa: f64,
    /// Relief pressure, Pa.
    pub max_pressure_pa: f64,
    /// The engine (simulator), if any.
    pub engine: Option<Engine>,
}

impl Supply {
    /// The supply of a plain `[pump]` (no supply keys): the flow bound only.
    pub fn flow_only(supply_m3s: f64, ls_margin_pa: f64, max_pressure_pa: f64) -> Self {
        Supply {
            mode: BoundMode::Supply,
            drive_power_w: None,
            efficiency: 1.0,
            volumetric_efficiency: 1.0,
            displacement_m3: None,
            speed_rad_s: None,
            cutoff: None,
            supply_m3s,
            ls_margin_pa,
            max_pressure_pa,
            engine: None,
        }
    }

    /// The flow the pump displaces at shaft `speed`, m³/s, after its
    /// volumetric efficiency (`None` without a displacement).
    pub fn displaced_flow_m3s(&self, speed_rad_s: f64) -> Option<f64> {
        self.displacement_m3
            .map(|d| d * speed_rad_s / std::f64::consts::TAU * self.volumetric_efficiency)
    }

    /// The most the pump can deliver at its configured speed, m³/s: the
    /// displaced flow (at most `supply_lpm`), else `supply_lpm`.
    pub fn capacity_m3s(&self) -> f64 {
        match self.speed_rad_s.and_then(|w| self.displaced_flow_m3s(w)) {
            Some(q) => q.min(self.supply_m3s),
            None => self.supply_m3s,
        }
    }

    /// The fraction of its stroke the cut-off leaves the pump at pressure
    /// `p_pa`: 1 below the band, 0 at and above the cut-off.
    pub fn destroke(&self, p_pa: f64) -> f64 {
        match self.cutoff {
            Some(c) => ((c.cutoff_pa - p_pa) / c.band_pa).clamp(0.0, 1.0),
            None => 1.0,
        }
    }

    /// The load-sensing pressure of a cycle, Pa: the highest pressure of
    /// the chamber each moving actuator feeds (A when its flow is +, B when
    /// −; a motor's reading where the plant gives one), plus the LS margin,
    /// at most the relief pressure. With nothing moving, the margin (the
    /// pump's stand-by pressure). Allocation-free.
    pub fn ls_pressure_pa(
        &self,
        flows: &[f64; MAX_JOINTS],
        pressure_a_pa: &[f64; MAX_JOINTS],
        pressure_b_pa: &[f64; MAX_JOINTS],
        joints: usize,
        moving_m3s: f64,
    ) -> f64 {
        let mut load: f64 = 0.0;
        for i in 0..joints.min(MAX_JOINTS) {
            if flows[i] > moving_m3s {
                load = load.max(pressure_a_pa[i]);
            } else if flows[i] < -moving_m3s {
                load = load.max(pressure_b_pa[i]);
            }
        }
        (load + self.ls_margin_pa).min(self.max_pressure_pa)
    }

    /// The flow available at pressure `p_pa` given the configured limit
    /// (`configured_m3s`: `limit_lpm` or the schedule's), a live share
    /// (`share_m3s`) and the measured shaft speed (`speed_rad_s`: an
    /// engine's, 0 when stalled; `None`: the configured speed), and which
    /// bound set it. In [`BoundMode::Flow`] only
    /// the flow and share bounds apply. Ties keep the earlier of flow,
    /// share, power, pressure. Without supply keys and share the result is
    /// `configured_m3s` exactly. Allocation-free.
    pub fn bound(
        &self,
        configured_m3s: f64,
        share_m3s: Option<f64>,
        speed_rad_s: Option<f64>,
        p_pa: f64,
    ) -> SupplyBound {
        let mut b = SupplyBound {
            limit_m3s: configured_m3s,
            kind: BoundKind::Flow,
        };
        let lower = |b: &mut SupplyBound, q: f64, kind| {
            if q < b.limit_m3s {
                *b = SupplyBound { limit_m3s: q, kind };
            }
        };
        let speed = speed_rad_s.or(self.speed_rad_s);
        if let Some(q) = speed.and_then(|w| self.displaced_flow_m3s(w)) {
            lower(&mut b, q, BoundKind::Flow);
        }
        if let Some(share) = share_m3s {
            lower(&mut b, share, BoundKind::Share);
        }
        if self.mode == BoundMode::Flow {
            return b;
        }
        if let Some(p_w) = self.drive_power_w {
            lower(&mut b, self.power_flow_m3s(p_w, p_pa), BoundKind::Power);
        }
        if self.cutoff.is_some() {
            lower(
                &mut b,
                self.capacity_m3s() * self.destroke(p_pa),
                BoundKind::Pressure,
            );
        }
        b
    }

    /// The flow `power_w` of shaft power gives at `p_pa`: `P·η / p`, m³/s
    /// (unbounded at no pressure).
    pub fn power_flow_m3s(&self, power_w: f64, p_pa: f64) -> f64 {
        if p_pa > 0.0 {
            power_w * self.efficiency / p_pa
        } else {
            f64::INFINITY
        }
    }

    /// The shaft power a flow `q_m3s` at `p_pa` takes, W: `q·p / η`.
    pub fn shaft_power_w(&self, q_m3s: f64, p_pa: f64) -> f64 {
        q_m3s * p_pa / self.efficiency
    }

    /// The torque the pump takes from its shaft at `speed` delivering
    /// `q_m3s` at `p_pa`, N·m: `p·V / (2π η_mech)` with `V` the displacement
    /// it strokes to (`q / (n η_vol)`, at most the full displacement) and
    /// `η_mech = η / η_vol`; the same as `q·p / (ω η)` while it is not at
    /// full stroke.
    pub fn pump_torque_nm(&self, q_m3s: f64, p_pa: f64, speed_rad_s: f64) -> f64 {
        let Some(d) = self.displacement_m3 else {
            return 0.0;
        };
        let revs_per_s = speed_rad_s / std::f64::consts::TAU;
        let stroke = if revs_per_s > 0.0 {
            (q_m3s / (revs_per_s * self.volumetric_efficiency)).min(d)
        } else {
            d
        };
        let mechanical = self.efficiency / self.volumetric_efficiency;
        p_pa * stroke / (std::f64::consts::TAU * mechanical)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::{bar_to_pa, lpm_to_m3s};

    fn supply() -> Supply {
        Supply {
            drive_power_w: Some(30e3),
            efficiency: 0.85,
            volumetric_efficiency: 0.95,
            displacement_m3: Some(85e-6),
            speed_rad_s: Some(2200.0 / 60.0 * std::f64::consts::TAU),
            cutoff: Some(Cutoff {
                cutoff_pa: bar_to_pa(200.0),
                band_pa: bar_to_pa(10.0),
            }),
            ..Supply::flow_only(lpm_to_m3s(180.0), bar_to_pa(20.0), bar_to_pa(210.0))
        }
    }

    #[test]
    fn without_supply_keys_the_configured_limit_is_returned_exactly() {
        let s = Supply::flow_only(lpm_to_m3s(180.0), 2e6, 21e6);
        let q = lpm_to_m3s(120.0);
        for p in [0.0, 1e6, 2e7, 1e9] {
            assert_eq!(
                s.bound(q, None, None, p),
                SupplyBound {
                    limit_m3s: q,
                    kind: BoundKind::Flow
                }
            );
        }
        // A live limit below it is the share, bit for bit the old min().
        let live = q / 3.0;
        assert_eq!(s.bound(q, Some(live), None, 1e7).limit_m3s, q.min(live));
        assert_eq!(s.bound(q, Some(live), None, 1e7).kind, BoundKind::Share);
        assert_eq!(s.bound(q, Some(q * 2.0), None, 1e7).kind, BoundKind::Flow);
    }

    #[test]
    fn each_bound_takes_over_in_its_range() {
        let s = supply();
        let limit = lpm_to_m3s(500.0);
        // Displacement × speed × η_vol: 85 cm³ · 2200 rpm · 0.95 = 177.65 l/min.
        let low = s.bound(limit, None, None, bar_to_pa(20.0));
        assert_eq!(low.kind, BoundKind::Flow);
        assert!((low.limit_m3s - lpm_to_m3s(177.65)).abs() < 1e-12);
        // At 150 bar: 30 kW · 0.85 / 150 bar = 102 l/min.
        let mid = s.bound(limit, None, None, bar_to_pa(150.0));
        assert_eq!(mid.kind, BoundKind::Power);
        assert!((mid.limit_m3s - lpm_to_m3s(102.0)).abs() < 1e-12);
        // Power × pressure is P·η.
        assert!((mid.limit_m3s * bar_to_pa(150.0) - 30e3 * 0.85).abs() < 1e-9);
        assert!((s.shaft_power_w(mid.limit_m3s, bar_to_pa(150.0)) - 30e3).abs() < 1e-9);
        // In the band: 195 bar leaves half the stroke (88.8 l/min) against
        // 78.5 l/min of power; at 199 bar a tenth.
        assert_eq!(
            s.bound(limit, None, None, bar_to_pa(195.0)).kind,
            BoundKind::Power
        );
        let band = s.bound(limit, None, None, bar_to_pa(199.0));
        assert_eq!(band.kind, BoundKind::Pressure);
        assert!((band.limit_m3s - lpm_to_m3s(17.765)).abs() < 1e-9);
        // At and above the cut-off: nothing.
        for p in [200.0, 205.0, 210.0] {
            let b = s.bound(limit, None, None, bar_to_pa(p));
            assert_eq!((b.limit_m3s, b.kind), (0.0, BoundKind::Pressure));
        }
        // A measured speed replaces the configured one; a stalled engine
        // gives nothing.
        let half = s.bound(
            limit,
            None,
            Some(1100.0 / 60.0 * std::f64::consts::TAU),
            0.0,
        );
        assert!((half.limit_m3s - lpm_to_m3s(88.825)).abs() < 1e-12);
        assert_eq!(s.bound(limit, None, Some(0.0), 0.0).limit_m3s, 0.0);
        // The flow-only mode ignores power and pressure.
        let flow = Supply {
            mode: BoundMode::Flow,
            ..supply()
        };
        assert_eq!(
            flow.bound(limit, None, None, bar_to_pa(205.0)).kind,
            BoundKind::Flow
        );
    }

    #[test]
    fn ls_pressure_is_the_fed_chambers_highest_plus_the_margin() {
        let s = supply();
        let mut flows = [0.0; MAX_JOINTS];
        let pa = crate::per_joint(&[0.0, 150e5, 40e5, 90e5], 0.0);
        let pb = crate::per_joint(&[0.0, 10e5, 120e5, 5e5], 0.0);
        assert_eq!(s.ls_pressure_pa(&flows, &pa, &pb, 4, 1e-9), 20e5);
        flows[2] = -1e-3; // the dipper retracts: its B side
        flows[3] = 1e-3; // the tilt extends: its A side
        assert_eq!(s.ls_pressure_pa(&flows, &pa, &pb, 4, 1e-9), 140e5);
        flows[1] = 1e-3;
        assert_eq!(s.ls_pressure_pa(&flows, &pa, &pb, 4, 1e-9), 170e5);
        let relief = crate::per_joint(&[0.0, 210e5], 0.0);
        assert_eq!(s.ls_pressure_pa(&flows, &relief, &pb, 4, 1e-9), 210e5);
    }

    #[test]
    fn pump_torque_is_p_v_over_2pi_eta_mech_and_full_stroke_at_most() {
        let s = supply();
        let w = s.speed_rad_s.unwrap();
        let p = bar_to_pa(150.0);
        let q = lpm_to_m3s(100.0);
        // Below full stroke: power / speed.
        let t = s.pump_torque_nm(q, p, w);
        assert!((t * w - s.shaft_power_w(q, p)).abs() < 1e-6);
        // More than the pump can displace: the full-stroke torque.
        let full = p * 85e-6 / (std::f64::consts::TAU * (0.85 / 0.95));
        assert!((s.pump_torque_nm(1.0, p, w) - full).abs() < 1e-9);
        assert!((s.pump_torque_nm(q, p, 0.0) - full).abs() < 1e-9);
    }

    #[test]
    fn the_governor_droops_and_the_curve_interpolates() {
        let rpm = |r: f64| r / 60.0 * std::f64::consts::TAU;
        let e = Engine {
            rated_rad_s: rpm(2200.0),
            high_idle_rad_s: rpm(2376.0),
            stall_rad_s: rpm(600.0),
            inertia_kgm2: 1.0,
            torque_curve: vec![
                (rpm(1000.0), 140.0),
                (rpm(1600.0), 160.0),
                (rpm(2200.0), 130.0),
            ],
        };
        assert_eq!(e.full_load_torque(rpm(500.0)), 140.0);
        assert!((e.full_load_torque(rpm(1300.0)) - 150.0).abs() < 1e-9);
        assert_eq!(e.full_load_torque(rpm(3000.0)), 130.0);
        assert_eq!(e.governed_torque(rpm(2376.0)), 0.0);
        assert_eq!(
            e.governed_torque(rpm(2000.0)),
            e.full_load_torque(rpm(2000.0))
        );
        assert!((e.governed_torque(rpm(2288.0)) - 65.0).abs() < 1e-9);
        assert!((e.rated_power_w() - 130.0 * rpm(2200.0)).abs() < 1e-9);
    }
}
