//! Keyframes restore the closed loop exactly: the offline loop (the
//! simulated plant and the four stages, as `flowbound simulate` runs them)
//! is run on, its keyframes taken at a few ticks and restored into a chain
//! and a simulator freshly built from the same configuration, and the
//! restored loop is run beside the original on the same inputs: every
//! message and step record of every following cycle must be the same bit
//! for bit, through the end of the path.
//!
//! Three checks catch a field a stage forgets to save: the outputs must
//! not drift; at the end, what only the report and the stop show (sensing's
//! counters, the safety events, the final neutral command and its record)
//! must be the same, also for a copy restored at the very end; and the
//! restored stages and plant must equal the originals field by field (their
//! `Debug`, which shows every field) right after the restore and at the
//! end — the one check that sees a field written before it is read each
//! cycle (the flow stage's `s`, the plant's pump pressure), or read only
//! when an input is missing (the ik's last progress). The configurations
//! cover what has state: the default (pointwise scaling), the look-ahead,
//! operator mode (its demands driven here, as the clock would publish
//! them), the engine that lugs and, on the flow bound alone, stalls, the
//! breaker pressing on a boulder (stalls at relief), a live supply limit
//! changing mid-run (one refused), a shared pump's grants that lapse, and
//! failing sensors (invalid frames, a jump, stuck encoders).

use flowbound_chain::chain::Chain;
use flowbound_chain::plant_io::SimIo;
use flowbound_flow::Mode;
use flowbound_messages::{
    Header, KEYFRAME_BYTES, Keyframe, MAX_JOINTS, OperatorDemand, Raw, SensorFrame, SupplyLimit,
};
use flowbound_model::Config;
use flowbound_model::config::{PumpShareConfig, ScalingMode};
use flowbound_model::supply::BoundMode;
use flowbound_model::units::lpm_to_m3s;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_stage::{Stage, StageContext, Stamper, StateError, StateReader, StateWriter};

/// Bytes of the plant's state at most (its keyframe's buffer here).
const PLANT_STATE_BYTES: usize = 1024;

/// What drives a run besides the plant: the inputs the clock or an extra
/// stage would publish.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Inputs {
    /// The path alone.
    None,
    /// A pressure guard's live limit, changed mid-run (one not finite).
    LiveLimit,
    /// A shared pump's grants, every 10 periods, with a lapse, and a
    /// pressure guard's limit beside them.
    Share,
    /// Operator mode's demands, one a period, with a gap past the timeout.
    Operator,
    /// Failing sensors: invalid frames, an encoder jump, encoders stuck.
    Faults,
}

/// The ticks of the failing sensors' frames ([`Inputs::Faults`]): two
/// invalid frames (the valve stage forgets its reference after two neutral
/// periods: `command_timeout_periods`).
const INVALID: std::ops::Range<u64> = 7000..7002;
const JUMP: u64 = 9000;
const STUCK: std::ops::Range<u64> = 1000..1600;

/// The messages of one tick, as bytes.
fn messages(sim: &Sim, frame: &SensorFrame) -> [(&'static str, Vec<u8>); 11] {
    let c = &sim.chain;
    let steps = c.steps();
    [
        ("sensor frame", frame.as_bytes().to_vec()),
        ("joint state", c.state().as_bytes().to_vec()),
        ("velocity demand", c.demand().as_bytes().to_vec()),
        ("velocity command", c.command().as_bytes().to_vec()),
        ("path progress", c.progress().as_bytes().to_vec()),
        ("flow diagnostics", c.diagnostics().as_bytes().to_vec()),
        ("valve command", c.valve_command().as_bytes().to_vec()),
        ("sensing step", steps[0].as_bytes().to_vec()),
        ("ik step", steps[1].as_bytes().to_vec()),
        ("flow step", steps[2].as_bytes().to_vec()),
        ("valve step", steps[3].as_bytes().to_vec()),
    ]
}

/// The offline loop: the simulated plant and the chain, in virtual time
/// (`flowbound simulate`'s `Lockstep`, with the plant as the clock's
/// [`SimIo`]).
struct Sim {
    chain: Chain,
    io: SimIo,
    frame: SensorFrame,
    frame_stamper: Stamper,
    tick: u64,
    dt_s: f64,
    /// The encoder counts a stuck encoder repeats ([`Inputs::Faults`]).
    held_counts: Option<[u32; MAX_JOINTS]>,
}

impl Sim {
    fn new(ctx: &StageContext) -> Sim {
        let mut io = SimIo::new(&ctx.config, &ctx.boom).unwrap();
        Sim {
            chain: Chain::for_mode(ctx, Mode::Scaled).unwrap(),
            frame: io.first_frame(0),
            io,
            frame_stamper: Stamper::default(),
            tick: 0,
            dt_s: ctx.boom.dt_s,
            held_counts: None,
        }
    }

    /// One cycle on the current frame with this tick's `inputs`, then the
    /// plant advanced: the cycle's messages.
    fn step(&mut self, inputs: Inputs, machine_hash: u64) -> [(&'static str, Vec<u8>); 11] {
        let now_ns = (self.tick as f64 * self.dt_s * 1e9) as u64;
        let (supply, operator) = inputs_at(inputs, self.tick, machine_hash);
        if let Some(s) = supply {
            self.chain.supply = s;
        }
        if let Some(d) = operator {
            self.chain.operator = d;
        }
        if inputs == Inputs::Faults {
            self.corrupt_frame();
        }
        self.frame_stamper
            .stamp_origin(&mut self.frame, self.tick, now_ns);
        let frame = self.frame;
        self.chain.cycle(&frame, now_ns);
        let out = messages(self, &frame);
        self.frame = self
            .io
            .next_frame(self.chain.valve_command(), now_ns, &mut []);
        self.tick += 1;
        out
    }

    /// The frame of this tick as a failing sensor gives it.
    fn corrupt_frame(&mut self) {
        let f = &mut self.frame;
        if INVALID.contains(&self.tick) {
            f.valid = 0;
        }
        if self.tick == JUMP {
            f.encoder_counts[1] += 455;
        }
        if STUCK.contains(&self.tick) {
            f.encoder_counts = *self.held_counts.get_or_insert(f.encoder_counts);
        }
    }

    /// The loop's keyframes after the latest tick: the stages' and the
    /// plant's (its length).
    fn keyframes(&self) -> (Box<[Keyframe; 4]>, Box<[u8; PLANT_STATE_BYTES]>, usize) {
        let mut kfs = Box::new([Keyframe::default(); 4]);
        self.chain
            .keyframes(&mut kfs)
            .expect("the stages' state fits");
        let mut plant = Box::new([0u8; PLANT_STATE_BYTES]);
        let mut w = StateWriter::new(&mut plant[..]);
        self.io.save_state(&mut w);
        let len = w.finish().expect("the plant's state fits");
        (kfs, plant, len)
    }

    /// A loop built afresh from `ctx` and restored from `self`'s
    /// keyframes: it goes on from `self`'s tick.
    fn restored(&self, ctx: &StageContext) -> Sim {
        let (kfs, plant, len) = self.keyframes();
        for kf in kfs.iter() {
            assert!(kf.len > 0 && kf.len as usize <= KEYFRAME_BYTES);
        }
        let mut sim = Sim::new(ctx);
        sim.chain.restore(&kfs).unwrap();
        let mut r = StateReader::new(&plant[..len]);
        sim.io.restore_state(&mut r).unwrap();
        r.finish().unwrap();
        // The frame the plant gives next is a function of its state; the
        // frames' numbering goes on.
        sim.frame = sim.io.hold_frame(0);
        sim.frame_stamper.resume(self.frame_stamper.count());
        sim.tick = self.tick;
        sim.held_counts = self.held_counts;
        assert_eq!(
            sim.frame.as_bytes(),
            self.frame.as_bytes(),
            "the next frame"
        );
        sim
    }

    /// What the run reports at its end: sensing's counters (implausible
    /// frames and stalls by joint and reason) and the flow stage's safety
    /// events; and what the stop publishes (the valve stage's final
    /// neutral command and its step record). Stops the chain.
    fn ending(&mut self) -> (Vec<(String, u64)>, u64, Vec<u8>) {
        let c = &mut self.chain;
        let counters = c.sensing.stage.counters();
        let events = c.flow.stage.safety_events();
        let now_ns = (self.tick as f64 * self.dt_s * 1e9) as u64;
        let neutral = c.stop(now_ns).expect("the valve stage stops neutral");
        let mut stop = neutral.as_bytes().to_vec();
        stop.extend_from_slice(c.valve.step.as_bytes());
        (counters, events, stop)
    }

    /// Every field of every stage and of the plant, as `Debug` shows it.
    fn fields(&self) -> [String; 5] {
        let c = &self.chain;
        [
            format!("{:?}", c.sensing.stage),
            format!("{:?}", c.ik.stage),
            format!("{:?}", c.flow.stage),
            format!("{:?}", c.valve.stage),
            format!("{:?}", self.io.plant()),
        ]
    }
}

/// Checks that `copy`'s stages and plant hold what `original`'s do, field
/// by field; names the first that differs.
fn same_fields(copy: &Sim, original: &Sim, at: &str) {
    let names = ["sensing", "ik", "flow", "valve", "plant"];
    for ((name, c), o) in names.iter().zip(copy.fields()).zip(original.fields()) {
        if c == o {
            continue;
        }
        let first = c.bytes().zip(o.bytes()).take_while(|(a, b)| a == b).count();
        let from = first.saturating_sub(150);
        let end = |s: &str| (first + 60).min(s.len());
        panic!(
            "{at}: the {name}'s state differs after …{}\n restored: {}…\n original: {}…",
            &c[from..first],
            &c[first..end(&c)],
            &o[first..end(&o)]
        );
    }
}

/// The live inputs of `tick`: a supply limit and an operator demand, each
/// if one is published that tick.
fn inputs_at(
    inputs: Inputs,
    tick: u64,
    machine_hash: u64,
) -> (Option<SupplyLimit>, Option<OperatorDemand>) {
    let header = |seq: u64| Header {
        seq,
        tick,
        machine_hash,
        ..Header::default()
    };
    match inputs {
        Inputs::None | Inputs::Faults => (None, None),
        Inputs::LiveLimit => {
            // (tick, l/min): lower, higher, not finite (refused: the last
            // good one stays), lower again.
            let changes = [(1200, 70.0), (3400, 140.0), (4100, f64::NAN), (5200, 45.0)];
            let seq = changes.iter().position(|c| c.0 == tick);
            let limit = seq.map(|k| SupplyLimit {
                header: header(k as u64 + 1),
                limit_m3s: lpm_to_m3s(changes[k].1),
                ..SupplyLimit::default()
            });
            (limit, None)
        }
        Inputs::Share => {
            // Grants every 10 periods, none between 2600 and 2800 (lapsed
            // after 50 ms: the path stops), one pressure-guard limit.
            let refresh = tick.is_multiple_of(10) && !(2600..2800).contains(&tick);
            let grant_lpm = if tick < 4000 { 110.0 } else { 60.0 };
            let limit = if tick == 5000 {
                Some(SupplyLimit {
                    header: header(tick + 1),
                    limit_m3s: lpm_to_m3s(50.0),
                    ..SupplyLimit::default()
                })
            } else {
                refresh.then(|| SupplyLimit {
                    header: header(tick + 1),
                    limit_m3s: lpm_to_m3s(grant_lpm),
                    grant_seq: tick / 10,
                    share: 1,
                    reserved: 0,
                })
            };
            (limit, None)
        }
        Inputs::Operator => {
            // No input for 0.5 s, then out, sideways, up, back and down;
            // nothing for 0.3 s at 6 s (past the 100 ms timeout).
            if (6000..6300).contains(&tick) {
                return (None, None);
            }
            let t = tick as f64 * 1e-3;
            let (velocity, gate) = match t {
                t if t < 0.5 => ([0.0; 4], 1),
                t if t < 1.0 => ([0.0; 4], 0),
                t if t < 3.0 => ([0.3 * (t - 1.0).min(1.0), 0.0, 0.0, 0.0], 0),
                t if t < 5.0 => ([0.0, 0.25, 0.0, 0.0], 0),
                t if t < 7.0 => ([0.0, 0.0, 0.3, 0.0], 0),
                t if t < 9.0 => ([-0.18, -0.18, 0.0, 0.0], 0),
                t if t < 10.0 => ([0.0, 0.0, -0.3, 0.0], 0),
                _ => ([0.0; 4], 2),
            };
            let demand = OperatorDemand {
                header: header(tick + 1),
                velocity,
                axes: velocity,
                enable: u32::from(gate != 2),
                gate,
                ..OperatorDemand::default()
            };
            (None, Some(demand))
        }
    }
}

/// Where to restore: at fixed ticks, and at the first tick after 200 (at
/// least 100 ticks after the last such point) on which each of these
/// holds: the flow stage limits the speed; the speed changes by more than
/// 1e-4 in a period (accelerating); a joint stands still while commanded
/// (a stall); the engine runs 1 % below its speed at the start (lugging);
/// the joint state is invalid.
#[derive(Default)]
struct Points {
    seen: Vec<&'static str>,
    last: u64,
    previous_s_dot: f64,
    engine_at_start: Option<f64>,
}

impl Points {
    fn here(&mut self, sim: &Sim, at: &[u64]) -> Option<&'static str> {
        let state = sim.chain.state();
        let s_dot = sim.chain.progress().s_dot;
        let change = (s_dot - self.previous_s_dot).abs();
        self.previous_s_dot = s_dot;
        let engine = sim.io.plant().engine_speed_rad_s();
        let start = *self.engine_at_start.get_or_insert(engine);
        if at.contains(&sim.tick) {
            return Some("fixed");
        }
        if sim.tick <= 200 || sim.tick < self.last + 100 {
            return None;
        }
        let valid = state.valid != 0;
        let found = [
            ("limited", valid && s_dot > 0.0 && s_dot < 1.0 - 1e-6),
            ("accelerating", valid && change > 1e-4),
            ("stalled", valid && state.stalled != 0),
            ("lugging", engine > 0.0 && engine < 0.99 * start),
            ("invalid", !valid),
            (
                "engine stalled",
                sim.io.plant().engine_stalled_at().is_some(),
            ),
        ];
        let (why, _) = found
            .into_iter()
            .find(|(why, holds)| *holds && !self.seen.contains(why))?;
        self.seen.push(why);
        self.last = sim.tick;
        Some(why)
    }
}

/// Runs `config` until the path completes (at most `max_ticks`, and 1 s
/// after an engine stall), restoring a copy at each restore point (the
/// ticks `at` and [`Points`]; those named in `expect` must come) and
/// stepping it beside the original; checks every copy bit for bit. The
/// original, at its end.
fn restores_exactly(
    name: &str,
    config: Config,
    inputs: Inputs,
    max_ticks: u64,
    at: &[u64],
    expect: &[&str],
) -> Sim {
    let ctx = StageContext::new(config);
    let hash = ctx.boom.machine_hash;
    let mut original = Sim::new(&ctx);
    let mut copies: Vec<(u64, &str, Sim)> = Vec::new();
    let mut points = Points::default();
    while original.tick < max_ticks {
        let expected = original.step(inputs, hash);
        for (from, why, copy) in &mut copies {
            let got = copy.step(inputs, hash);
            for ((what, e), (_, g)) in expected.iter().zip(&got) {
                assert!(
                    e == g,
                    "{name}: restored at tick {from} ({why}): the {what} of tick {} differs",
                    original.tick - 1
                );
            }
        }
        if let Some(why) = points.here(&original, at) {
            let copy = original.restored(&ctx);
            let at = format!("{name}: restored at tick {} ({why})", original.tick);
            same_fields(&copy, &original, &at);
            copies.push((original.tick, why, copy));
        }
        let stalled = original.io.plant().engine_stalled_at();
        if original.chain.progress().complete != 0
            || stalled.is_some_and(|t| original.tick >= t + 1000)
        {
            break;
        }
    }
    // And at the end: what only the stop or the report shows (the header
    // the final neutral answers, the counters) is restored too.
    copies.push((original.tick, "end", original.restored(&ctx)));
    let whys: Vec<&str> = copies.iter().map(|c| c.1).collect();
    for why in expect.iter().chain(&["fixed"]) {
        assert!(
            whys.contains(why),
            "{name}: restored at {whys:?}, not {why}"
        );
    }
    for (from, why, copy) in &copies {
        let at = format!("{name}: restored at tick {from} ({why}), at the end");
        same_fields(copy, &original, &at);
    }
    report(name, &original, &copies);
    let ending = original.ending();
    for (from, why, copy) in &mut copies {
        let (counters, events, stop) = copy.ending();
        let at = format!("{name}: restored at tick {from} ({why})");
        assert_eq!(counters, ending.0, "{at}: sensing's counters");
        assert_eq!(events, ending.1, "{at}: the safety events");
        assert!(
            stop == ending.2,
            "{at}: the stop's neutral command or record"
        );
    }
    original
}

/// Says where a run was restored and how long its keyframes are.
fn report(name: &str, original: &Sim, copies: &[(u64, &str, Sim)]) {
    let (kfs, _, plant_len) = original.keyframes();
    let lens: Vec<u32> = kfs.iter().map(|k| k.len).collect();
    eprintln!(
        "{name}: {} ticks, restored at {:?}, keyframe bytes {lens:?} (plant {plant_len})",
        original.tick,
        copies.iter().map(|c| (c.0, c.1)).collect::<Vec<_>>()
    );
}

fn config(name: &str) -> Config {
    let path = format!("{}/../config/{name}", env!("CARGO_MANIFEST_DIR"));
    Config::from_file(std::path::Path::new(&path)).unwrap()
}

/// The fixed restore points: early, before the first corner.
const AT: [u64; 2] = [1500, 3000];

#[test]
fn the_default_run_restored_mid_path_goes_on_bit_for_bit() {
    let c = config("x88.toml");
    let end = restores_exactly(
        "x88",
        c,
        Inputs::None,
        40_000,
        &AT,
        &["limited", "accelerating"],
    );
    assert!(end.tick > 6000 && end.chain.progress().complete != 0);
}

#[test]
fn the_lookahead_restored_mid_path_goes_on_bit_for_bit() {
    let mut c = config("x88.toml");
    c.scaling.mode = ScalingMode::Lookahead;
    let expect = ["limited", "accelerating"];
    restores_exactly("x88 lookahead", c, Inputs::None, 40_000, &AT, &expect);
}

#[test]
fn operator_mode_restored_goes_on_bit_for_bit() {
    let c = config("x88-operator.toml");
    restores_exactly(
        "x88-operator",
        c,
        Inputs::Operator,
        11_000,
        &AT,
        &["limited"],
    );
}

#[test]
fn the_engine_restored_while_it_lugs_goes_on_bit_for_bit() {
    let c = config("x88-engine.toml");
    restores_exactly(
        "x88-engine",
        c,
        Inputs::None,
        40_000,
        &AT,
        &["lugging", "limited"],
    );
}

#[test]
fn the_engine_restored_after_it_stalled_goes_on_bit_for_bit() {
    // The flow bound alone: the path lugs the engine down until it stalls.
    let mut c = config("x88-engine.toml");
    c.pump.bound = BoundMode::Flow;
    let end = restores_exactly(
        "x88-engine flow bound",
        c,
        Inputs::None,
        40_000,
        &AT,
        &["lugging", "engine stalled"],
    );
    assert!(end.io.plant().engine_stalled_at().is_some());
}

#[test]
fn the_breaker_restored_on_the_boulder_goes_on_bit_for_bit() {
    let c = config("x88-breaker.toml");
    restores_exactly(
        "x88-breaker",
        c,
        Inputs::None,
        40_000,
        &AT,
        &["stalled", "limited"],
    );
}

#[test]
fn a_live_limit_and_a_shared_pump_restored_go_on_bit_for_bit() {
    let c = config("x88.toml");
    // Also after the refused limit: it is not taken (nor counted) again.
    let at = [AT[0], AT[1], 4500];
    restores_exactly(
        "x88 live limit",
        c,
        Inputs::LiveLimit,
        40_000,
        &at,
        &["limited"],
    );
    let mut c = config("x88.toml");
    c.pump_share = Some(PumpShareConfig {
        arbiter: "rig".into(),
        consumer: "boom-a".into(),
        timeout_ms: 50.0,
        connect: Vec::new(),
    });
    c.scaling.mode = ScalingMode::Lookahead;
    restores_exactly(
        "x88 shared pump",
        c,
        Inputs::Share,
        40_000,
        &AT,
        &["limited"],
    );
}

#[test]
fn failing_sensors_restored_mid_fault_go_on_bit_for_bit() {
    // Between the invalid frames, just before and after the jump; while an encoder
    // stands still (before it counts as stuck) and while stuck.
    let at = [
        INVALID.start + 1,
        JUMP,
        JUMP + 1,
        STUCK.start + 100,
        STUCK.start + 300,
        STUCK.end - 5,
    ];
    for mode in [ScalingMode::Pointwise, ScalingMode::Lookahead] {
        let mut c = config("x88.toml");
        c.scaling.mode = mode;
        let name = format!("x88 {mode:?} failing sensors");
        let end = restores_exactly(&name, c, Inputs::Faults, 40_000, &at, &["invalid"]);
        // The faults were found: the jump and the stuck encoders.
        let counters = end.chain.sensing.stage.counters();
        let found = |name: &str| counters.iter().find(|c| c.0 == name).unwrap().1;
        assert!(found("implausible.lift.jump") > 0, "{counters:?}");
        let stuck: u64 = counters
            .iter()
            .filter(|c| c.0.ends_with(".stuck"))
            .map(|c| c.1)
            .sum();
        assert!(stuck > 0, "{counters:?}");
    }
}

#[test]
fn a_keyframe_of_another_configuration_is_refused() {
    // The flow stage's state holds the look-ahead's previous speed only
    // where the configuration has a look-ahead: the lengths differ.
    let mut lookahead = config("x88.toml");
    lookahead.scaling.mode = ScalingMode::Lookahead;
    let sim = Sim::new(&StageContext::new(lookahead));
    let (kfs, _, _) = sim.keyframes();
    let mut pointwise = Sim::new(&StageContext::new(config("x88.toml")));
    assert_eq!(
        pointwise.chain.restore(&kfs),
        Err(StateError::Trailing { left: 8 })
    );
}
