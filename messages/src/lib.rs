//! The message types of the flowbound stack: one type per topic.
//!
//! Every stage consumes and produces these and nothing else, so the offline
//! simulation (all stages called in order in one process) and the multi-process
//! stack (one process per stage, over shared memory) run the same stage code on
//! the same bytes. Each type is `#[repr(C)]`, `Copy`, has a fixed size (arrays
//! sized by [`MAX_JOINTS`], no pointers), and names its service beside it
//! ([`Topic::SERVICE`]).
//!
//! Units are SI throughout: m, rad, s, m³/s, Pa. Conversions to l/min, degrees
//! or bar happen only at the edges (config, reports, CSV).
//!
//! Every message opens with a [`Header`] that carries the control tick it
//! belongs to and the timestamp of the sensor frame it derives from, so latency
//! can be measured at any stage.
#![deny(missing_docs)]

use iceoryx2::prelude::ZeroCopySend;

/// Most joints (and actuators) a machine may have: the fixed capacity of
/// every per-joint array in the messages. A machine of fewer joints uses
/// the first [`Header::joint_count`] slots; the rest stay zero.
pub const MAX_JOINTS: usize = 8;

/// A topic of the stack: the message type and the service it travels on.
pub trait Topic: Copy + Default {
    /// The iceoryx2 service name (relative; each run adds its own prefix).
    const SERVICE: &'static str;

    /// Most publishers the topic's service admits. One stage writes each
    /// topic (the spare lets a replacement start before the old one is
    /// gone); a topic every stage writes ([`StepRecord`]) says more.
    const PUBLISHERS: usize = 2;

    /// The message header.
    fn header(&self) -> &Header;

    /// Mutable access to the header.
    fn header_mut(&mut self) -> &mut Header;

    /// `true` when every floating-point field is finite. A receiver treats a
    /// message that fails this as missing: a NaN never travels toward a valve.
    fn is_finite(&self) -> bool;
}

/// Bookkeeping carried by every message.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("flowbound.Header.v2")]
pub struct Header {
    /// Per-publisher sequence number, starting at 1 (0 means "never written").
    pub seq: u64,
    /// The control tick this message belongs to (the sensor frame's tick).
    pub tick: u64,
    /// CLOCK_MONOTONIC time of publication, ns (0 in the offline simulation).
    pub published_ns: u64,
    /// CLOCK_MONOTONIC time at which the originating sensor frame was
    /// published, ns: end-to-end latency is `now - source_frame_ns`.
    pub source_frame_ns: u64,
    /// The machine the message is for: the fingerprint of its description
    /// (`Boom::machine_hash`), set by the plant on every sensor frame and
    /// carried by everything derived from it. A stage counts a message of
    /// another machine as mismatched (0: no machine, e.g. never written).
    pub machine_hash: u64,
    /// How many of the [`MAX_JOINTS`] slots of the per-joint arrays the
    /// machine uses.
    pub joint_count: u32,
    /// Padding; always 0.
    pub reserved: u32,
}

/// The bit that marks a warm-up tick: before the path starts, the clock
/// runs the whole chain on frames of ticks `WARMUP_TICK | k` (the boom held
/// at rest) until every stage answers on time. The runtime passes them
/// through without calling any stage, so the path then starts at tick 0
/// with every stage as built.
pub const WARMUP_TICK: u64 = 1 << 63;

impl Header {
    /// `true` for a message of a warm-up tick ([`WARMUP_TICK`]).
    pub fn is_warmup(&self) -> bool {
        self.tick & WARMUP_TICK != 0
    }

    /// A header for a message derived from `source`: same tick, source
    /// frame time and machine, with the given sequence number.
    pub fn derived(source: &Header, seq: u64) -> Self {
        Header {
            seq,
            published_ns: 0,
            ..*source
        }
    }

    /// `true` when the message is for the machine `machine_hash` (a stage
    /// compares its inputs with its own machine).
    pub fn is_for(&self, machine_hash: u64) -> bool {
        self.machine_hash == machine_hash
    }
}

fn all_finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// Raw sensor data from the plant (simulator or real I/O): what the boom's
/// sensors report, quantized as they report it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.SensorFrame.v4")]
pub struct SensorFrame {
    /// Header; `tick` counts plant periods from 0.
    pub header: Header,
    /// Absolute encoder counts per joint (14-bit: 0..16383).
    pub encoder_counts: [u32; MAX_JOINTS],
    /// Raw A-side (cap end) pressure per actuator, in sensor counts.
    pub pressure_a_raw: [u16; MAX_JOINTS],
    /// Raw B-side (rod end) pressure per actuator, in sensor counts.
    pub pressure_b_raw: [u16; MAX_JOINTS],
    /// 1 when the frame holds fresh data from the machine; 0 when the plant
    /// could not read its sensors this period (the frame must not be used).
    pub valid: u32,
    /// 1 when `pump_flow_m3s` is a measurement (simulator, or a flow meter).
    pub pump_flow_valid: u32,
    /// Flow delivered by the supply unit during the last period, m³/s.
    pub pump_flow_m3s: f64,
    /// Each section's flow as its valve electronics estimate it (ISOBUS
    /// Auxiliary Valve Estimated Flow), m³/s, signed: + out of the A
    /// (extend) port. Only the slots whose bit is set in `valve_flow_valid`
    /// hold a value; the rest are 0.
    pub valve_flow_m3s: [f64; MAX_JOINTS],
    /// Bit `k`: slot `k` of `valve_flow_m3s` is a fresh estimate from the
    /// valve (0 where the machine's valves report no flow, as the
    /// simulator's and the UDP link's do not).
    pub valve_flow_valid: u32,
    /// The engine driving the pump ([`EngineState`] code: 0 none
    /// reported, 1 running, 2 stalled).
    pub engine_state: u32,
    /// The engine's speed, rad/s (0 where `engine_state` is 0).
    pub engine_speed_rad_s: f64,
}

impl Topic for SensorFrame {
    const SERVICE: &'static str = "flowbound/sensor_frame";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.pump_flow_m3s.is_finite()
            && all_finite(&self.valve_flow_m3s)
            && self.engine_speed_rad_s.is_finite()
    }
}

/// The engine driving the pump, as a [`SensorFrame`] reports it (J1939
/// EEC1 on a real machine, the simulator's engine otherwise).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum EngineState {
    /// No engine reported (no `[pump.engine]`, or a bus without one).
    None = 0,
    /// Running.
    Running = 1,
    /// Stalled: it stopped under load, the pump gives nothing.
    Stalled = 2,
}

/// Joint-space state estimated from a sensor frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.JointState.v5")]
pub struct JointState {
    /// Header, derived from the sensor frame.
    pub header: Header,
    /// Joint angles, rad.
    pub q: [f64; MAX_JOINTS],
    /// Estimated joint velocities (filtered difference), rad/s.
    pub qd: [f64; MAX_JOINTS],
    /// A-side pressure per actuator, Pa.
    pub pressure_a_pa: [f64; MAX_JOINTS],
    /// B-side pressure per actuator, Pa.
    pub pressure_b_pa: [f64; MAX_JOINTS],
    /// Tool tip position (forward kinematics of `q`), m.
    pub tcp: [f64; 3],
    /// Flow delivered by the supply unit, m³/s (copied from the frame).
    pub pump_flow_m3s: f64,
    /// Each section's flow as its valve estimates it, m³/s, signed (+ A
    /// side), copied from the frame: what the valve says it delivered, to
    /// be seen beside what was commanded. Slots without a bit in
    /// `valve_flow_valid` are 0.
    pub valve_flow_m3s: [f64; MAX_JOINTS],
    /// 1 when derived from a valid frame that passed the plausibility
    /// checks. An invalid state keeps the last plausible values (or zeros
    /// before the first): what the boom was last known to do, never used
    /// for control.
    pub valid: u32,
    /// Joints standing still while commanded to move, for a reason the
    /// pressures or the flow balance show (a stall, not a fault), one bit
    /// per joint slot (bit `k`: joint `k`).
    pub stalled: u32,
    /// Why the state is invalid ([`InvalidReason`] code; 0 when valid).
    pub invalid_reason: u32,
    /// Bit `k`: `valve_flow_m3s[k]` is the valve's estimate (the frame's
    /// `valve_flow_valid`).
    pub valve_flow_valid: u32,
    /// The engine's speed, rad/s, copied from the frame.
    pub engine_speed_rad_s: f64,
    /// The engine's [`EngineState`] code, copied from the frame.
    pub engine_state: u32,
    /// Padding; always 0.
    pub reserved: u32,
}

/// Why a [`JointState`] is invalid: its `invalid_reason`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum InvalidReason {
    /// The plant could not read its sensors (the frame says invalid).
    Frame = 1,
    /// The frame held a value that is not finite.
    NonFinite = 2,
    /// The frame is another machine's.
    Foreign = 3,
    /// An angle moved faster than the joint can (an encoder jump).
    Jump = 4,
    /// Counts stood still while the joint was commanded and nothing the
    /// machine measures explains it (a stuck encoder).
    Stuck = 5,
    /// A pressure reading outside the transducer's live range.
    Pressure = 6,
}

impl InvalidReason {
    /// Every reason, in code order.
    pub const ALL: [InvalidReason; 6] = [
        InvalidReason::Frame,
        InvalidReason::NonFinite,
        InvalidReason::Foreign,
        InvalidReason::Jump,
        InvalidReason::Stuck,
        InvalidReason::Pressure,
    ];

    /// The reason of code `code` (`None` for 0 or an unknown code).
    pub fn from_code(code: u32) -> Option<InvalidReason> {
        Self::ALL.get((code as usize).wrapping_sub(1)).copied()
    }

    /// Its name in traces and reports.
    pub fn name(self) -> &'static str {
        match self {
            InvalidReason::Frame => "frame_invalid",
            InvalidReason::NonFinite => "non_finite",
            InvalidReason::Foreign => "foreign_machine",
            InvalidReason::Jump => "jump",
            InvalidReason::Stuck => "stuck",
            InvalidReason::Pressure => "pressure",
        }
    }
}

impl Topic for JointState {
    const SERVICE: &'static str = "flowbound/joint_state";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.q)
            && all_finite(&self.qd)
            && all_finite(&self.pressure_a_pa)
            && all_finite(&self.pressure_b_pa)
            && all_finite(&self.tcp)
            && self.pump_flow_m3s.is_finite()
            && all_finite(&self.valve_flow_m3s)
            && self.engine_speed_rad_s.is_finite()
    }
}

/// Joint velocities the inverse kinematics requires to follow the path at
/// full speed (`s_dot = 1`), or, in operator mode, to move the tool tip as
/// the operator demands.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.VelocityDemand.v3")]
pub struct VelocityDemand {
    /// Header, derived from the joint state.
    pub header: Header,
    /// Required joint velocities at `s_dot = 1`, rad/s.
    pub qd_req: [f64; MAX_JOINTS],
    /// Path position `f(s)` the demand was computed for, m.
    pub tcp_ref: [f64; 3],
    /// Measured tool tip position used, m.
    pub tcp: [f64; 3],
    /// Path parameter the demand was computed at, s (path time).
    pub s: f64,
    /// Operator mode: the tool-tip velocity the operator demanded, base
    /// frame, m/s (after dead band, expo, rate limit and the joint-limit
    /// slow-down's input; before the flow scaling). 0 in path mode.
    pub operator_velocity: [f64; 3],
    /// Operator mode: [`OperatorDemand::gate`] of the demand used (0 the
    /// operator drives); 0 in path mode.
    pub operator_gate: u32,
    /// 1 in operator mode (the demand is the operator's), 0 following the
    /// path: the default is the path, so a demand nobody marked is one.
    pub operator_mode: u32,
}

impl Topic for VelocityDemand {
    const SERVICE: &'static str = "flowbound/velocity_demand";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.qd_req)
            && all_finite(&self.tcp_ref)
            && all_finite(&self.tcp)
            && self.s.is_finite()
            && all_finite(&self.operator_velocity)
    }
}

/// The operator's demand for one tick (operator mode): published by the
/// clock, which reads the operator's input as it reads the sensors (it is
/// the host's input, recorded and replayed like them), before the tick's
/// sensor frame; the inverse kinematics takes the latest.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.OperatorDemand.v2")]
pub struct OperatorDemand {
    /// Header; `tick` the tick it is for.
    pub header: Header,
    /// The demanded velocity per axis, x, y, z (m/s) and the tool (rad/s),
    /// in `frame`, after dead band, expo and the rate limit; 0 unless
    /// `gate` is 0.
    pub velocity: [f64; 4],
    /// The stick's deflections as they came, −1…1.
    pub axes: [f64; 4],
    /// 1 while the enable (deadman) input is held.
    pub enable: u32,
    /// 0: the operator drives; otherwise why the demand is zero (1 no
    /// input yet, 2 enable released, 3 stick not centred since the enable,
    /// 4 input older than the timeout).
    pub gate: u32,
    /// The demand's frame: 0 base, 1 the boom's own.
    pub frame: u32,
    /// Padding; always 0.
    pub reserved: u32,
    /// How long ago the operator's latest input arrived, s, on the ticks'
    /// clock (0: in this very period; 0 with `gate` 1 before any came).
    /// The link's health at a glance: a stick or station streaming at
    /// rate r shows a sawtooth up to 1/r; the demand stops past the
    /// timeout (v2: new).
    pub input_age_s: f64,
}

impl Topic for OperatorDemand {
    const SERVICE: &'static str = "flowbound/operator_demand";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.velocity) && all_finite(&self.axes) && self.input_age_s.is_finite()
    }
}

/// The path parameter and its rate, published by the flow stage.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.PathProgress.v2")]
pub struct PathProgress {
    /// Header, derived from the demand it answers.
    pub header: Header,
    /// Path parameter after this cycle's integration, s (path time).
    pub s: f64,
    /// Scaling factor applied this cycle, in [0, `max_speed_factor`].
    pub s_dot: f64,
    /// 1 once `s` has reached the end of the path.
    pub complete: u32,
    /// Padding; always 0.
    pub reserved: u32,
}

impl Topic for PathProgress {
    const SERVICE: &'static str = "flowbound/path_progress";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.s.is_finite() && self.s_dot.is_finite()
    }
}

/// Flow-limited joint velocities: the control output of the flow stage, and
/// all the valve stage needs. The flows behind them are telemetry and travel
/// separately ([`FlowDiagnostics`]), so a bad telemetry value can never
/// force the valves neutral.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.VelocityCommand.v3")]
pub struct VelocityCommand {
    /// Header, derived from the demand.
    pub header: Header,
    /// Limited joint velocities `s_dot · qd_req`, rad/s.
    pub qd_cmd: [f64; MAX_JOINTS],
    /// Scaling factor applied, in [0, `max_speed_factor`].
    pub s_dot: f64,
    /// Path parameter the demand was computed at, s.
    pub s: f64,
}

impl Topic for VelocityCommand {
    const SERVICE: &'static str = "flowbound/velocity_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.qd_cmd) && self.s_dot.is_finite() && self.s.is_finite()
    }
}

/// The flow stage's telemetry of one cycle: the flows behind its scaling
/// decision. Read by the recorder and the trace, never by a control stage.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.FlowDiagnostics.v4")]
pub struct FlowDiagnostics {
    /// Header, derived from the demand.
    pub header: Header,
    /// Pump-side flow each actuator needs at `s_dot = 1`, m³/s; signed:
    /// + feeds the A side (extension, positive rotation), − the B side.
    pub flow_req_m3s: [f64; MAX_JOINTS],
    /// Sum of `|flow_req_m3s|`, m³/s.
    pub flow_req_total_m3s: f64,
    /// Total flow after scaling, `s_dot · flow_req_total`, m³/s.
    pub flow_cmd_total_m3s: f64,
    /// The flow limit of the cycle, m³/s: the smaller of the configured
    /// schedule and the latest [`SupplyLimit`]. The scaling enforced
    /// `supply_m3s`, at most this.
    pub pump_limit_m3s: f64,
    /// Scaling factor, in [0, `max_speed_factor`].
    pub s_dot: f64,
    /// The supply bound the scaling enforced, m³/s: the smallest of
    /// `pump_limit_m3s` and, with `[pump] bound = "supply"`, the power and
    /// pressure bounds at `pump_pressure_pa`.
    pub supply_m3s: f64,
    /// The load-sensing pump pressure of the cycle, Pa: the highest
    /// pressure of the chambers the moving actuators feed, plus the LS
    /// margin (measured, not commanded: it follows the load, not `s_dot`).
    pub pump_pressure_pa: f64,
    /// The shaft power the commanded flow takes at that pressure, W:
    /// `flow_cmd_total · pump_pressure / η`.
    pub pump_power_w: f64,
    /// 1 when the measured-state bound forced a deceleration beyond
    /// `max_path_accel` this cycle (look-ahead scaling only).
    pub safety_event: u32,
    /// Which bound `supply_m3s` is: 0 flow, 1 power, 2 pressure, 3 share
    /// (a live limit; `flowbound_model::supply::BoundKind`).
    pub supply_bound: u32,
    /// The pump arbiter's grant in force ([`SupplyLimit::grant_seq`] of the
    /// live limit enforced; 0 for none): the consumer's acknowledgement.
    pub grant_seq: u64,
}

impl Topic for FlowDiagnostics {
    const SERVICE: &'static str = "flowbound/flow_diagnostics";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.flow_req_m3s)
            && self.flow_req_total_m3s.is_finite()
            && self.flow_cmd_total_m3s.is_finite()
            && self.pump_limit_m3s.is_finite()
            && self.s_dot.is_finite()
            && self.supply_m3s.is_finite()
            && self.pump_pressure_pa.is_finite()
            && self.pump_power_w.is_finite()
    }
}

/// A remote operator station's stick sample (`[operator] source =
/// "zenoh"`), forwarded into the stack by the Zenoh bridge once its guard
/// has accepted it (strict form, deflections finite and in −1…1, the
/// station's sequence number above every one accepted before, within the
/// rate limit). The clock takes the newest each period without waiting,
/// as it reads any stick; the demand it makes of it is what is recorded
/// (`/raw/operator_demand`), so this message itself never has to be.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.OperatorStick.v1")]
pub struct OperatorStick {
    /// Header: `tick` the newest sensor frame's when the bridge forwarded
    /// it, `published_ns`/`source_frame_ns` when the bridge received it.
    pub header: Header,
    /// Deflection per axis, x, y, z and the tool, −1…1.
    pub axes: [f64; 4],
    /// The station's sequence number (strictly increasing).
    pub station_seq: u64,
    /// The station's own clock when it sent the sample, s (informative:
    /// the station's clock is not the run's; the timeout is the clock's).
    pub station_time_s: f64,
    /// 1 while the station's enable (deadman) is held.
    pub enable: u32,
    /// Padding to a multiple of 8 bytes; always 0.
    pub reserved: u32,
}

impl Topic for OperatorStick {
    const SERVICE: &'static str = "flowbound/operator_stick";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.axes) && self.station_time_s.is_finite()
    }
}

/// A live limit on the supply flow, from any stage that knows better than the
/// configured schedule (a pressure guard, a site supervisor). The flow stage
/// enforces the smaller of the two.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.SupplyLimit.v3")]
pub struct SupplyLimit {
    /// Header, derived from the message the limit was computed from.
    pub header: Header,
    /// Flow the scaling may command in total, m³/s (≥ 0).
    pub limit_m3s: f64,
    /// The pump arbiter's grant this limit forwards ([`PumpGrants::seq`]),
    /// which the flow stage reports back as enforced; 0 for a limit from
    /// anywhere else.
    pub grant_seq: u64,
    /// 1: a shared pump's grant (from the stack's `pump-share` link), which
    /// the flow stage keeps apart from every other live limit and lapses
    /// when it is not refreshed; 0: any other live limit.
    pub share: u32,
    /// Padding; always 0.
    pub reserved: u32,
}

impl Topic for SupplyLimit {
    const SERVICE: &'static str = "flowbound/supply_limit";
    // A pump share, a Zenoh bridge, an extra stage (a pressure guard), a spare.
    const PUBLISHERS: usize = 4;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.limit_m3s.is_finite()
    }
}

/// Consumers one pump arbiter serves at most (`flowbound arbiter`).
pub const MAX_PUMP_CONSUMERS: usize = 8;

/// One consumer's report to the pump arbiter, each period: what its flow
/// stage requires, and which grant it enforces. Travels on the pump's own
/// iceoryx2 prefix (not a run's), which every consumer of the pump joins.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.PumpReport.v1")]
pub struct PumpReport {
    /// Header, derived from the consumer's flow diagnostics (its tick and
    /// machine).
    pub header: Header,
    /// The consumer's key: the FNV-1a hash of its name in the arbiter's
    /// `[[consumer]]` list.
    pub consumer_key: u64,
    /// The flow it requires at full speed, m³/s (the flow stage's `Q_r`).
    pub required_m3s: f64,
    /// The flow it commanded, m³/s.
    pub commanded_m3s: f64,
    /// The [`PumpGrants::seq`] of the grant its flow stage enforced; 0
    /// before the first.
    pub acked_seq: u64,
    /// How long after its last grant the stack's share lapses to 0, ns
    /// (`pump_share.timeout_ms`): how long the arbiter must still count a
    /// consumer that fell silent as drawing.
    pub lapse_ns: u64,
}

impl Topic for PumpReport {
    const SERVICE: &'static str = "flowbound/pump/report";
    // Every consumer of the pump, and a spare.
    const PUBLISHERS: usize = MAX_PUMP_CONSUMERS + 1;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.required_m3s.is_finite() && self.commanded_m3s.is_finite()
    }
}

/// The pump arbiter's decision for one period: every consumer's share of
/// the supply (their sum in force never exceeds it).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.PumpGrants.v1")]
pub struct PumpGrants {
    /// Header; `tick` the arbiter's period.
    pub header: Header,
    /// The period's grant sequence number (from 1), which consumers
    /// acknowledge in [`PumpReport::acked_seq`].
    pub seq: u64,
    /// The supply shared, m³/s.
    pub supply_m3s: f64,
    /// Each consumer's limit, m³/s, in `[[consumer]]` order.
    pub limit_m3s: [f64; MAX_PUMP_CONSUMERS],
    /// Each consumer's key (see [`PumpReport::consumer_key`]), in the same
    /// order: how a consumer finds its limit.
    pub consumer_key: [u64; MAX_PUMP_CONSUMERS],
    /// Bit `i` set while consumer `i` reports within the timeout.
    pub live: u32,
    /// How many consumers the arbiter has.
    pub consumers: u32,
    /// This arbiter's run (its start time, ns): a restarted arbiter counts
    /// `seq` from 1 again, and a consumer that sees a new instance starts
    /// over.
    pub instance: u64,
    /// The arbiter's decision period, ns.
    pub period_ns: u64,
    /// How long the arbiter waits for a silent consumer, and grants
    /// nothing after it starts, ns (a consumer's share must lapse sooner).
    pub timeout_ns: u64,
}

impl Topic for PumpGrants {
    const SERVICE: &'static str = "flowbound/pump/grants";
    // One arbiter per pump (or per computer's end of its Zenoh link): a
    // second one of the same name cannot publish.
    const PUBLISHERS: usize = 1;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.supply_m3s.is_finite() && all_finite(&self.limit_m3s)
    }
}

/// Spool commands for the valve sections, the last stage's output.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.ValveCommand.v3")]
pub struct ValveCommand {
    /// Header, derived from the velocity command.
    pub header: Header,
    /// Spool command per section in [-1, 1]; + opens toward the A side.
    pub spool: [f64; MAX_JOINTS],
    /// 1 when the stage had valid inputs; 0 means the spools are neutral
    /// because an input was missing, late or invalid.
    pub valid: u32,
    /// Why the spools are neutral when `valid` is 0: [`NEUTRAL_DECIDED`]
    /// or [`NEUTRAL_LATE`] (0 otherwise).
    pub cause: u32,
}

/// [`ValveCommand::cause`]: an input of this tick was invalid, implausible
/// or not finite, and the valve stage decided neutral on time — the clock
/// applies it at once.
pub const NEUTRAL_DECIDED: u32 = 1;
/// [`ValveCommand::cause`]: an input was missing, late or of another tick —
/// the chain did not answer in time; the clock counts the deadline missed
/// and its watchdog decides.
pub const NEUTRAL_LATE: u32 = 2;

impl ValveCommand {
    /// All spools neutral, marked as a safe-state command (no cause).
    pub fn neutral(header: Header) -> Self {
        ValveCommand {
            header,
            spool: [0.0; MAX_JOINTS],
            valid: 0,
            cause: 0,
        }
    }

    /// All spools neutral for `cause` ([`NEUTRAL_DECIDED`], [`NEUTRAL_LATE`]).
    pub fn neutral_for(header: Header, cause: u32) -> Self {
        ValveCommand {
            cause,
            ..ValveCommand::neutral(header)
        }
    }

    /// The valve stage's on-time neutral for an invalid frame.
    pub fn is_decided_neutral(&self) -> bool {
        self.valid == 0 && self.cause == NEUTRAL_DECIDED && self.spool.iter().all(|&s| s == 0.0)
    }
}

impl Topic for ValveCommand {
    const SERVICE: &'static str = "flowbound/valve_command";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        all_finite(&self.spool)
    }
}

/// Which input message a stage used: enough of its header to find it in a
/// recording (sequence numbers are per publisher, so the tick and the
/// publication time tell two publishers of one topic apart). All zero: the
/// slot was never written, or there was no input.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, ZeroCopySend)]
#[type_name("flowbound.InputRef.v1")]
pub struct InputRef {
    /// The message's sequence number (0: none).
    pub seq: u64,
    /// Its tick.
    pub tick: u64,
    /// Its publication time, ns.
    pub published_ns: u64,
}

impl InputRef {
    /// The reference to the message with `header`.
    pub fn of(header: &Header) -> Self {
        InputRef {
            seq: header.seq,
            tick: header.tick,
            published_ns: header.published_ns,
        }
    }

    /// `true` when it refers to no message.
    pub fn is_none(&self) -> bool {
        self.seq == 0
    }

    /// Whether it names the message with `header`: the same sequence
    /// number, tick and — where the reference keeps it (a recording of the
    /// decisions leaves it out: 0) — publication time.
    pub fn names(&self, header: &Header) -> bool {
        self.seq == header.seq
            && self.tick == header.tick
            && (self.published_ns == 0 || self.published_ns == header.published_ns)
    }
}

/// Most latest-value (auxiliary) inputs one stage may read.
pub const MAX_AUX: usize = 3;
/// Bytes of a stage name in a [`StepRecord`].
pub const STAGE_NAME_LEN: usize = 16;

/// What the runtime called on a stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum StepCall {
    /// `step`: a trigger for a new tick.
    Step = 1,
    /// `on_stale`: a trigger for a tick already handled.
    Stale = 2,
    /// `on_missing`: no trigger within the deadline.
    Missing = 3,
    /// `on_stop`: the last safe output at the stop.
    Stop = 4,
}

impl StepCall {
    /// From its wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => StepCall::Step,
            2 => StepCall::Stale,
            3 => StepCall::Missing,
            4 => StepCall::Stop,
            _ => return None,
        })
    }
}

/// One call of one stage, as the runtime made it: which inputs the stage
/// saw (the trigger and each latest-value input, by reference) and what it
/// decided. Every stage publishes one per call, so a recording holds every
/// decision the host's timing made and `flowbound resim` can replay it.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.StepRecord.v3")]
pub struct StepRecord {
    /// Header: `seq` counts the stage's calls; `tick` is the trigger's (or
    /// the published output's) tick.
    pub header: Header,
    /// The stage's name in the run, NUL-padded.
    pub stage: [u8; STAGE_NAME_LEN],
    /// The call ([`StepCall`] as `u32`).
    pub call: u32,
    /// What the stage decided: 0 nothing (a stop without output), 1 publish,
    /// 2 publish despite a fault, 3 fallback, 4 drop.
    pub outcome: u32,
    /// The trigger message (none for `Missing` and `Stop`).
    pub trigger: InputRef,
    /// The latest value in each auxiliary slot, in the stage's `Aux` order.
    pub aux: [InputRef; MAX_AUX],
    /// A test fault injected into this call: 0 none; into its outputs 1 a
    /// non-finite control value, 2 a non-finite telemetry value; into its
    /// trigger (a failing sensor) 3 an encoder jump, 4 stuck encoders, 5 a
    /// pressure reading zero.
    pub fault_injected: u32,
    /// Why the input was not used as it came: 0 it was; 1 missing, 2 stale,
    /// 3 mismatched, 4 non-finite, 5 invalid, 6 implausible (the stage's
    /// `InputFault`).
    pub input_fault: u32,
    /// The fingerprint of what the call published (`flowbound_stage::DigestAll`): 0
    /// when it published nothing (or was recorded before StepRecord.v3).
    /// A recording that leaves the outputs out (`[record] outputs =
    /// "decisions"`) is checked against it.
    pub outputs_digest: u32,
    /// Bit k: auxiliary slot k's topic admits several publishers (live
    /// supply limits), so a reference to it keeps its publication time in
    /// a recording of the decisions too: sequence number and tick alone
    /// could name two publishers' messages.
    pub shared_slots: u32,
}

impl StepRecord {
    /// The stage name in a fixed field (longer names are cut).
    pub fn name_field(name: &str) -> [u8; STAGE_NAME_LEN] {
        let mut f = [0u8; STAGE_NAME_LEN];
        let n = name.len().min(STAGE_NAME_LEN);
        f[..n].copy_from_slice(&name.as_bytes()[..n]);
        f
    }

    /// The stage name.
    pub fn stage_name(&self) -> &str {
        name_of_field(&self.stage)
    }
}

/// The name in a fixed field ([`StepRecord::name_field`]): up to its first
/// NUL, "" if that is not UTF-8.
fn name_of_field(field: &[u8; STAGE_NAME_LEN]) -> &str {
    let n = field.iter().position(|b| *b == 0).unwrap_or(STAGE_NAME_LEN);
    std::str::from_utf8(&field[..n]).unwrap_or("")
}

impl Topic for StepRecord {
    const SERVICE: &'static str = "flowbound/step_record";
    // The built-in stages, extra stages and a spare.
    const PUBLISHERS: usize = 12;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        true
    }
}

/// Where the command the plant applied at the end of a tick came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum AppliedSource {
    /// The valve command of this very tick, in time.
    Fresh = 1,
    /// An older valid command, still within the watchdog's timeout.
    Held = 2,
    /// Neutral: the watchdog's timeout passed without a valid command.
    WatchdogNeutral = 3,
}

/// What the clock decided at the end of one period: whether the tick's
/// command came in time, the command it applied (and where it came from),
/// and the periods it skipped after a stall. With the recorded sensor frames
/// this is everything the host's timing decided on the plant side.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.PlantTick.v3")]
pub struct PlantTick {
    /// Header: `tick` is the tick whose period ended.
    pub header: Header,
    /// The command applied to the valves for the next period.
    pub applied: ValveCommand,
    /// Its source ([`AppliedSource`] as `u32`).
    pub source: u32,
    /// 1 when this tick's own command arrived before its deadline.
    pub in_time: u32,
    /// The tick of the valve command applied (0 when neutral).
    pub command_tick: u64,
    /// Whole periods skipped after this tick (a stall, `overrun = "skip"`).
    pub skipped_periods: u64,
    /// The fingerprint of the frame the period produced (its values, not
    /// its header: [`digest_frame`]); 0 when recorded before PlantTick.v3.
    pub frame_digest: u32,
    /// Always 0.
    pub reserved: u32,
}

impl Topic for PlantTick {
    const SERVICE: &'static str = "flowbound/plant_tick";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        self.applied.is_finite()
    }
}

/// Most stage calls one [`CycleBundle`] carries: the built-in chain's four.
pub const BUNDLE_STEPS: usize = 4;

/// Which of a [`CycleBundle`]'s outputs were published this cycle, a bit
/// each (`CycleBundle::published`).
pub mod bundled {
    /// The joint state (sensing).
    pub const STATE: u32 = 1;
    /// The velocity demand (ik).
    pub const DEMAND: u32 = 2;
    /// The velocity command, path progress and diagnostics (flow).
    pub const FLOW: u32 = 4;
    /// The valve command (valve).
    pub const VALVE: u32 = 8;
}

/// Everything the lockstep thread's chain published in one cycle, in one
/// message for the launcher's recorder: at 10 kHz it then takes one message
/// a period off the shared memory instead of eight (the outputs go out on
/// their own topics too, for any other reader). Each part is exactly the
/// message on its own topic, header included.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("flowbound.CycleBundle.v1")]
pub struct CycleBundle {
    /// Header: the cycle's tick.
    pub header: Header,
    /// Which outputs are in it ([`bundled`] bits).
    pub published: u32,
    /// Stage calls in `steps` (each call's record, in chain order).
    pub step_count: u32,
    /// The joint state, if [`bundled::STATE`].
    pub state: JointState,
    /// The velocity demand, if [`bundled::DEMAND`].
    pub demand: VelocityDemand,
    /// The velocity command, if [`bundled::FLOW`].
    pub command: VelocityCommand,
    /// The path progress, if [`bundled::FLOW`].
    pub progress: PathProgress,
    /// The flow diagnostics, if [`bundled::FLOW`].
    pub diagnostics: FlowDiagnostics,
    /// The valve command, if [`bundled::VALVE`].
    pub valve: ValveCommand,
    /// The stage calls' records, `step_count` of them.
    pub steps: [StepRecord; BUNDLE_STEPS],
}

impl Topic for CycleBundle {
    const SERVICE: &'static str = "flowbound/cycle_bundle";
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    /// Every part it carries (the others may be stale) is finite.
    fn is_finite(&self) -> bool {
        let carries = |bit| self.published & bit != 0;
        (!carries(bundled::STATE) || self.state.is_finite())
            && (!carries(bundled::DEMAND) || self.demand.is_finite())
            && (!carries(bundled::FLOW)
                || (self.command.is_finite()
                    && self.progress.is_finite()
                    && self.diagnostics.is_finite()))
            && (!carries(bundled::VALVE) || self.valve.is_finite())
    }
}

/// A 16-bit fingerprint of 8-byte words, 1–65535 (0 means "none"): what
/// a recording keeps of the messages it leaves out, to check a replay
/// against. Sixteen bits because it is written for every stage call (a
/// replay that departs does so for call after call: the chance that it
/// goes unseen for n calls is 2⁻¹⁶ⁿ). Not cryptographic: it finds a
/// replay that departs, not a forgery.
pub fn digest_words(seed: u32, words: impl IntoIterator<Item = u64>) -> u32 {
    let mut h = 0x243f_6a88_85a3_08d3u64 ^ u64::from(seed);
    for w in words {
        h = (h ^ w).wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(31);
    }
    h ^= h >> 29;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    let d = ((h >> 48) ^ (h >> 16)) as u32 & 0xffff;
    d.max(1)
}

fn words(bytes: &[u8]) -> impl Iterator<Item = u64> + '_ {
    bytes
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
}

/// The fingerprint of one published message, all but its publication time
/// (the host's; every other header field follows from the inputs), chained
/// onto `seed` (0 for the first of a call's outputs).
pub fn digest_message<T: Raw>(seed: u32, m: &T) -> u32 {
    let b = m.as_bytes();
    // Header: seq, tick, published_ns (skipped), source_frame_ns, … .
    digest_words(seed, words(&b[..16]).chain(words(&b[24..])))
}

/// The fingerprint of a sensor frame's values (its header is the host's:
/// when it was published).
pub fn digest_frame(f: &SensorFrame) -> u32 {
    digest_words(0, words(&f.as_bytes()[size_of::<Header>()..]))
}

/// Bytes of a stage's state one [`Keyframe`] holds.
pub const KEYFRAME_BYTES: usize = 4096;

/// A stage's whole state after one of its calls, every `[record]
/// keyframe_s`: what its `step` carries from call to call, the latest
/// value in each auxiliary slot and its last outputs — so `flowbound
/// resim` can replay a recording from here on, without the run's start.
/// The clock writes one for the simulated plant too (stage `plant`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("flowbound.Keyframe.v1")]
pub struct Keyframe {
    /// Header: `seq` counts the publisher's keyframes; `tick` is the tick
    /// of the call after which it was taken (the plant: of the period that
    /// ended).
    pub header: Header,
    /// The stage's name in the run, NUL-padded (`plant` for the plant).
    pub stage: [u8; STAGE_NAME_LEN],
    /// The stage's calls so far (its step records' `seq`; the plant: its
    /// plant ticks').
    pub calls: u64,
    /// Messages published so far on each of its outputs (their stampers'
    /// counts), in the stage's output order.
    pub out_seqs: [u64; 3],
    /// Bytes of `state` in use.
    pub len: u32,
    /// The state's layout: [`KEYFRAME_FORMAT`].
    pub format: u32,
    /// The state: the stage's own (its `save_state`), then its auxiliary
    /// slots and its outputs as their bytes.
    pub state: [u8; KEYFRAME_BYTES],
}

/// The layout of [`Keyframe::state`] this flowbound writes.
pub const KEYFRAME_FORMAT: u32 = 1;

impl Default for Keyframe {
    fn default() -> Self {
        Keyframe {
            header: Header::default(),
            stage: [0; STAGE_NAME_LEN],
            calls: 0,
            out_seqs: [0; 3],
            len: 0,
            format: KEYFRAME_FORMAT,
            state: [0; KEYFRAME_BYTES],
        }
    }
}

impl Keyframe {
    /// The stage name.
    pub fn stage_name(&self) -> &str {
        name_of_field(&self.stage)
    }

    /// The state bytes in use.
    pub fn state_bytes(&self) -> &[u8] {
        &self.state[..(self.len as usize).min(KEYFRAME_BYTES)]
    }
}

impl Topic for Keyframe {
    const SERVICE: &'static str = "flowbound/keyframe";
    // Every stage and the clock write one.
    const PUBLISHERS: usize = 12;
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
    fn is_finite(&self) -> bool {
        true
    }
}

/// A message as raw bytes, for recordings that must read back bit for bit.
///
/// # Safety
/// Implemented only for `#[repr(C)]` types of integers and floats with no
/// padding (every field a multiple of 8 bytes or paired with a `reserved`
/// field; checked by the size assertions below), for which every byte
/// pattern is a valid value.
pub unsafe trait Raw: Copy + Default {
    /// The message's bytes.
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: `Self` has no padding (trait contract), so every byte is initialised.
        unsafe { std::slice::from_raw_parts((self as *const Self).cast::<u8>(), size_of::<Self>()) }
    }

    /// The message from exactly `size_of::<Self>()` bytes; `None` otherwise.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != size_of::<Self>() {
            return None;
        }
        let mut v = Self::default();
        // SAFETY: lengths match and every byte pattern is a valid `Self`.
        unsafe {
            std::ptr::copy_nonoverlapping(
                bytes.as_ptr(),
                (&mut v as *mut Self).cast::<u8>(),
                bytes.len(),
            );
        }
        Some(v)
    }
}

macro_rules! raw {
    ($($t:ty = $size:expr),* $(,)?) => {$(
        // SAFETY: see the trait; the size pins the padding-free layout.
        unsafe impl Raw for $t {}
        const _: () = assert!(size_of::<$t>() == $size);
    )*};
}

const HEADER: usize = 48;
const J: usize = MAX_JOINTS;
raw!(
    Header = HEADER,
    SensorFrame = HEADER + J * 4 + J * 2 + J * 2 + 4 + 4 + 8 + J * 8 + 4 + 4 + 8,
    JointState = HEADER + 4 * J * 8 + 24 + 8 + J * 8 + 4 * 4 + 8 + 4 + 4,
    VelocityDemand = HEADER + J * 8 + 24 + 24 + 8 + 24 + 4 + 4,
    OperatorDemand = HEADER + 32 + 32 + 4 * 4 + 8,
    OperatorStick = HEADER + 32 + 8 + 8 + 4 + 4,
    PathProgress = HEADER + 8 + 8 + 4 + 4,
    VelocityCommand = HEADER + J * 8 + 8 + 8,
    FlowDiagnostics = HEADER + J * 8 + 7 * 8 + 4 + 4 + 8,
    SupplyLimit = HEADER + 8 + 8 + 4 + 4,
    PumpReport = HEADER + 8 + 8 + 8 + 8 + 8,
    PumpGrants = HEADER + 8 + 8 + MAX_PUMP_CONSUMERS * 8 * 2 + 4 + 4 + 8 + 8 + 8,
    ValveCommand = HEADER + J * 8 + 4 + 4,
    StepRecord = HEADER + STAGE_NAME_LEN + 4 + 4 + 24 + MAX_AUX * 24 + 4 + 4 + 4 + 4,
    PlantTick = HEADER + (HEADER + J * 8 + 4 + 4) + 4 + 4 + 8 + 8 + 4 + 4,
    Keyframe = HEADER + STAGE_NAME_LEN + 8 + 24 + 4 + 4 + KEYFRAME_BYTES,
    CycleBundle = HEADER
        + 4
        + 4
        + size_of::<JointState>()
        + size_of::<VelocityDemand>()
        + size_of::<VelocityCommand>()
        + size_of::<PathProgress>()
        + size_of::<FlowDiagnostics>()
        + size_of::<ValveCommand>()
        + BUNDLE_STEPS * size_of::<StepRecord>(),
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_multiples_of_eight() {
        for size in [
            size_of::<SensorFrame>(),
            size_of::<JointState>(),
            size_of::<VelocityDemand>(),
            size_of::<OperatorDemand>(),
            size_of::<OperatorStick>(),
            size_of::<PathProgress>(),
            size_of::<VelocityCommand>(),
            size_of::<FlowDiagnostics>(),
            size_of::<SupplyLimit>(),
            size_of::<PumpReport>(),
            size_of::<PumpGrants>(),
            size_of::<ValveCommand>(),
            size_of::<StepRecord>(),
            size_of::<PlantTick>(),
            size_of::<Keyframe>(),
        ] {
            assert_eq!(size % 8, 0, "size {size}");
        }
    }

    #[test]
    fn raw_bytes_read_back_bit_for_bit() {
        let mut m = FlowDiagnostics::default();
        m.flow_req_m3s[1] = f64::NAN;
        m.pump_limit_m3s = -0.0;
        m.header.seq = 7;
        let back = FlowDiagnostics::from_bytes(m.as_bytes()).unwrap();
        assert_eq!(back.as_bytes(), m.as_bytes());
        assert!(FlowDiagnostics::from_bytes(&m.as_bytes()[1..]).is_none());
        let r = StepRecord {
            stage: StepRecord::name_field("valve"),
            ..Default::default()
        };
        assert_eq!(r.stage_name(), "valve");
        assert_eq!(StepRecord::default().stage_name(), "");
    }

    #[test]
    fn nan_is_detected() {
        let mut cmd = ValveCommand::default();
        assert!(cmd.is_finite());
        cmd.spool[2] = f64::NAN;
        assert!(!cmd.is_finite());
        let mut js = JointState::default();
        js.tcp[1] = f64::INFINITY;
        assert!(!js.is_finite());
    }

    #[test]
    fn service_names_are_distinct() {
        let names = [
            SensorFrame::SERVICE,
            JointState::SERVICE,
            VelocityDemand::SERVICE,
            OperatorDemand::SERVICE,
            OperatorStick::SERVICE,
            PathProgress::SERVICE,
            VelocityCommand::SERVICE,
            FlowDiagnostics::SERVICE,
            SupplyLimit::SERVICE,
            ValveCommand::SERVICE,
            StepRecord::SERVICE,
            PlantTick::SERVICE,
            Keyframe::SERVICE,
        ];
        for (i, a) in names.iter().enumerate() {
            for b in &names[i + 1..] {
                assert_ne!(a, b);
            }
        }
    }
}
