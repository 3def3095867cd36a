//! The `Stage` trait: what one control stage of flowbound is, independent of
//! how it is deployed.
//!
//! A stage is a message-driven state machine. It is woken by one *trigger*
//! topic, may read the latest value of a few *auxiliary* topics, and writes a
//! fixed tuple of output messages. Its whole behaviour — the computation and
//! the *input policy* (what to do with a missing, stale, mismatched or
//! non-finite input) — lives in the implementation, in the stage's own crate,
//! so it is unit-tested there and runs unchanged in every deployment: the
//! offline simulation, one process per stage over iceoryx2, one
//! thread per stage, or one real-time lockstep thread. The runtime
//! (`flowbound-runtime`) owns the loop, the ports, the clock and the header
//! stamping; the stage never sees IPC.
//!
//! Lifecycle, after copper-rs: [`Stage::build`] (allocation allowed), then
//! [`Stage::step`] / [`Stage::on_missing`] once per cycle (no allocation, no
//! locking, no I/O), then [`Stage::on_stop`] once.
#![deny(missing_docs)]

pub mod fault;
pub mod state;

use flowbound_messages::{
    Header, InputRef, MAX_AUX, Raw, StepCall, StepRecord, Topic, digest_message,
};
use flowbound_model::config::{Boom, Config};
pub use state::{Persist, StateError, StateReader, StateWriter};

/// Why an input was not used as it came.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputFault {
    /// The trigger did not arrive within its deadline.
    Missing,
    /// The trigger's tick is not newer than the last one handled.
    Stale,
    /// The message is another machine's (its `machine_hash` is not this
    /// machine's): its slots mean other joints.
    Mismatched,
    /// A value was NaN or infinite.
    NonFinite,
    /// The data is marked invalid (e.g. the plant could not read its sensors).
    Invalid,
    /// The values are not what a healthy sensor could have produced (a
    /// jump faster than the joint can move, a stuck encoder, a pressure
    /// outside the transducer's range).
    Implausible,
    /// Out of step: a companion (auxiliary) input is of another tick than
    /// the trigger (a late or skipped period), on this machine.
    OutOfStep,
}

impl InputFault {
    /// Every fault, in code order.
    pub const ALL: [InputFault; 7] = [
        InputFault::Missing,
        InputFault::Stale,
        InputFault::Mismatched,
        InputFault::NonFinite,
        InputFault::Invalid,
        InputFault::Implausible,
        InputFault::OutOfStep,
    ];

    /// Its code in a [`StepRecord`]'s `input_fault` (1–7; 0 is "none").
    /// `OutOfStep` (7) came last, so an older recording keeps its codes.
    pub fn code(self) -> u32 {
        self as u32 + 1
    }

    /// The fault a recorded code stands for (`None` for 0 or an unknown code).
    pub fn from_code(code: u32) -> Option<InputFault> {
        Self::ALL.get((code as usize).wrapping_sub(1)).copied()
    }
}

/// What one call of a stage did; the runtime publishes and counts accordingly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The outputs are written: publish them, derived from this header
    /// (its tick and source-frame time).
    Publish(Header),
    /// Publish as normal, but count the fault (a tolerated irregularity).
    PublishDespite(Header, InputFault),
    /// The input was unusable; the outputs hold the stage's safe fallback
    /// (e.g. neutral spools): publish them and count the fault.
    Fallback(Header, InputFault),
    /// The input was unusable and nothing is published this cycle.
    Drop(InputFault),
}

impl Outcome {
    /// The header to derive the outputs from, if anything is published.
    pub fn source(&self) -> Option<Header> {
        match *self {
            Outcome::Publish(h) | Outcome::PublishDespite(h, _) | Outcome::Fallback(h, _) => {
                Some(h)
            }
            Outcome::Drop(_) => None,
        }
    }

    /// The outcome as recorded in a [`StepRecord`]: 1 publish, 2 publish
    /// despite a fault, 3 fallback, 4 drop.
    pub fn code(&self) -> u32 {
        match self {
            Outcome::Publish(_) => 1,
            Outcome::PublishDespite(..) => 2,
            Outcome::Fallback(..) => 3,
            Outcome::Drop(_) => 4,
        }
    }

    /// The fault to count, if any.
    pub fn fault(&self) -> Option<InputFault> {
        match *self {
            Outcome::Publish(_) => None,
            Outcome::PublishDespite(_, f) | Outcome::Fallback(_, f) | Outcome::Drop(f) => Some(f),
        }
    }
}

/// What a stage is built from: the validated configuration and run options.
#[derive(Debug, Clone)]
pub struct StageContext {
    /// The run's configuration.
    pub config: Config,
    /// The boom in SI, derived from `config`.
    pub boom: Boom,
    /// Run without flow scaling (the reference run of the flow stage).
    pub unscaled: bool,
    /// Arguments after `--` on the stage's command line (extra stages' own
    /// options, from `[[stack.stage]] args`).
    pub args: Vec<String>,
    /// With no valid command for this many periods the stack goes neutral
    /// (`[stack] command_timeout_periods`, which the runtime owns and sets
    /// here; [`DEFAULT_COMMAND_TIMEOUT_PERIODS`] otherwise).
    pub command_timeout_periods: u32,
}

/// The default of `[stack] command_timeout_periods`.
pub const DEFAULT_COMMAND_TIMEOUT_PERIODS: u32 = 2;

impl StageContext {
    /// A context for `config` with default options.
    pub fn new(config: Config) -> Self {
        let boom = config.boom();
        StageContext {
            config,
            boom,
            unscaled: false,
            args: Vec::new(),
            command_timeout_periods: DEFAULT_COMMAND_TIMEOUT_PERIODS,
        }
    }
}

/// A stage could not be built.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BuildError(pub String);

/// One control stage. See the crate documentation for the lifecycle.
pub trait Stage: Sized {
    /// The stage's name: its process and thread names, histogram and report names.
    const NAME: &'static str;
    /// The topic whose arrival runs the stage.
    type Trigger: Topic;
    /// The latest values of the other topics it reads: a tuple of topic
    /// types, `()` for none. Before the first message of a topic arrives its
    /// slot holds `Default::default()` (header `seq` 0, "never written").
    type Aux: Copy + Default + AuxRefs + Persist;
    /// What it writes each cycle: a tuple of topic types, all published
    /// together when the outcome says so.
    type Outputs: Copy + Default + Persist + DigestAll;

    /// Builds the stage (allocation allowed).
    fn build(ctx: &StageContext) -> Result<Self, BuildError>;

    /// One cycle on a trigger for a new tick. No allocation, locking or I/O.
    fn step(&mut self, input: &Self::Trigger, aux: &Self::Aux, out: &mut Self::Outputs) -> Outcome;

    /// The trigger did not arrive within its deadline. By default nothing is
    /// published; a stage next to the actuators publishes its safe state.
    fn on_missing(&mut self, aux: &Self::Aux, out: &mut Self::Outputs) -> Outcome {
        let _ = (aux, out);
        Outcome::Drop(InputFault::Missing)
    }

    /// A trigger for a tick already handled (repeated or out of order). By
    /// default it is ignored.
    fn on_stale(&mut self, input: &Self::Trigger, out: &mut Self::Outputs) -> Outcome {
        let _ = (input, out);
        Outcome::Drop(InputFault::Stale)
    }

    /// The run is stopping: a last output to publish (a safe state), if any.
    fn on_stop(&mut self, out: &mut Self::Outputs) -> Option<Header> {
        let _ = out;
        None
    }

    /// Writes the state `step` carries from call to call — filters,
    /// integrators, the path parameter, the last good input — for a
    /// keyframe ([`state`]): what a stage built from the same configuration
    /// needs, with [`Stage::restore_state`], to go on exactly as this one
    /// would. What the configuration fixes is not saved. By default
    /// nothing: a stage with state must say what it is (a test restores
    /// every built-in stage mid-run and compares the rest bit for bit). No
    /// allocation.
    fn save_state(&self, w: &mut StateWriter<'_>) {
        let _ = w;
    }

    /// Reads back what [`Stage::save_state`] wrote, into a stage just built
    /// from the same configuration.
    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        let _ = r;
        Ok(())
    }

    /// The stage's own counters for its report, by name (e.g. sensing's
    /// implausible frames per joint and reason); called once, after the
    /// loop (allocation allowed).
    fn counters(&self) -> Vec<(String, u64)> {
        Vec::new()
    }
}

/// A tuple of latest-value inputs that can say which message each slot
/// holds, for the step record.
pub trait AuxRefs {
    /// The message in each slot (all zero past the tuple's length).
    fn refs(&self) -> [InputRef; MAX_AUX];
    /// Bit k: slot k's topic admits several publishers
    /// ([`StepRecord::shared_slots`]).
    fn shared_slots() -> u32 {
        0
    }
}

/// Whether a topic may have several publishers at once (more than one
/// stage and its spare).
fn shared<T: Topic>() -> u32 {
    (T::PUBLISHERS > 2) as u32
}

impl AuxRefs for () {
    fn refs(&self) -> [InputRef; MAX_AUX] {
        [InputRef::default(); MAX_AUX]
    }
}

impl<A: Topic> AuxRefs for (A,) {
    fn refs(&self) -> [InputRef; MAX_AUX] {
        let mut r = [InputRef::default(); MAX_AUX];
        r[0] = InputRef::of(self.0.header());
        r
    }
    fn shared_slots() -> u32 {
        shared::<A>()
    }
}

impl<A: Topic, B: Topic> AuxRefs for (A, B) {
    fn refs(&self) -> [InputRef; MAX_AUX] {
        let mut r = [InputRef::default(); MAX_AUX];
        r[0] = InputRef::of(self.0.header());
        r[1] = InputRef::of(self.1.header());
        r
    }
    fn shared_slots() -> u32 {
        shared::<A>() | shared::<B>() << 1
    }
}

impl<A: Topic, B: Topic, C: Topic> AuxRefs for (A, B, C) {
    fn refs(&self) -> [InputRef; MAX_AUX] {
        [
            InputRef::of(self.0.header()),
            InputRef::of(self.1.header()),
            InputRef::of(self.2.header()),
        ]
    }
    fn shared_slots() -> u32 {
        shared::<A>() | shared::<B>() << 1 | shared::<C>() << 2
    }
}

/// Writes a stage's [`StepRecord`]s: one per call, in the one place the
/// process runner and the lockstep chain share. No allocation.
#[derive(Debug, Clone, Copy)]
pub struct StepLog {
    name: [u8; flowbound_messages::STAGE_NAME_LEN],
    stamper: Stamper,
}

impl StepLog {
    /// The log of the stage called `name` in this run.
    pub fn new(name: &str) -> Self {
        StepLog {
            name: StepRecord::name_field(name),
            stamper: Stamper::default(),
        }
    }

    /// The calls recorded so far.
    pub fn calls(&self) -> u64 {
        self.stamper.count()
    }

    /// Goes on from a keyframe taken after `calls` calls.
    pub fn resume(&mut self, calls: u64) {
        self.stamper.resume(calls);
    }

    /// The record of one call at `now_ns`: `trigger` is the trigger's header
    /// (none for a missing trigger or the stop), `aux` the latest values the
    /// call saw, `outcome` what it decided (`None`: a stop with no output).
    pub fn record<A: AuxRefs>(
        &mut self,
        call: StepCall,
        trigger: Option<&Header>,
        aux: &A,
        outcome: Option<&Outcome>,
        fault_injected: u32,
        now_ns: u64,
    ) -> StepRecord {
        let tick = trigger
            .map(|h| h.tick)
            .or_else(|| outcome.and_then(|o| o.source()).map(|h| h.tick))
            .unwrap_or(0);
        let mut rec = StepRecord {
            header: Header::default(),
            stage: self.name,
            call: call as u32,
            outcome: outcome.map_or(0, |o| o.code()),
            trigger: trigger.map(InputRef::of).unwrap_or_default(),
            aux: aux.refs(),
            fault_injected,
            input_fault: outcome.and_then(|o| o.fault()).map_or(0, InputFault::code),
            outputs_digest: 0,
            shared_slots: A::shared_slots(),
        };
        self.stamper.stamp_origin(&mut rec, tick, now_ns);
        rec
    }
}

/// Stamps message headers: one per-publisher sequence counter, and the one
/// place where a header's sequence number, publication time and source frame
/// time are written. The runtime's senders and the offline simulation both
/// use it.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stamper {
    seq: u64,
    /// The machine a message that originates a tick is for, if the
    /// stamper knows (the clock's); otherwise the message's own is kept.
    machine: Option<(u64, u32)>,
}

impl Stamper {
    /// A stamper that marks every message it originates as `machine_hash`'s,
    /// a machine of `joint_count` joints (the clock's, for sensor frames:
    /// whatever the plant I/O produced, it is this machine's frame).
    pub fn for_machine(machine_hash: u64, joint_count: u32) -> Self {
        Stamper {
            seq: 0,
            machine: Some((machine_hash, joint_count)),
        }
    }

    /// Stamps `msg` as derived from `source` (same tick, source-frame
    /// time and machine), published at `now_ns`, with the next sequence
    /// number.
    pub fn stamp<T: Topic>(&mut self, msg: &mut T, source: &Header, now_ns: u64) {
        self.seq += 1;
        *msg.header_mut() = Header {
            seq: self.seq,
            published_ns: now_ns,
            ..*source
        };
    }

    /// Stamps a message that originates a tick (a sensor frame): its source
    /// frame is itself; its machine, the stamper's ([`Stamper::for_machine`])
    /// or else as the message says.
    pub fn stamp_origin<T: Topic>(&mut self, msg: &mut T, tick: u64, now_ns: u64) {
        self.seq += 1;
        let h = msg.header_mut();
        let (machine_hash, joint_count) = self.machine.unwrap_or((h.machine_hash, h.joint_count));
        *h = Header {
            seq: self.seq,
            tick,
            published_ns: now_ns,
            source_frame_ns: now_ns,
            machine_hash,
            joint_count,
            reserved: 0,
        };
    }

    /// Messages stamped so far.
    pub fn count(&self) -> u64 {
        self.seq
    }

    /// Goes on numbering after `count` messages (restored from a keyframe).
    pub fn resume(&mut self, count: u64) {
        self.seq = count;
    }
}

/// A tuple of output messages, stamped together.
pub trait StampAll {
    /// How many messages the tuple holds.
    const LEN: usize;
    /// Stamps every message with its own stamper (`stampers.len() >= LEN`).
    fn stamp_all(&mut self, stampers: &mut [Stamper], source: &Header, now_ns: u64);
}

/// A tuple of output messages, fingerprinted together: what a step
/// record keeps of the outputs a recording leaves out.
pub trait DigestAll {
    /// The outputs' fingerprint (each message's but for its publication
    /// time, chained in order); never 0.
    fn digest(&self) -> u32;
}

impl DigestAll for () {
    fn digest(&self) -> u32 {
        flowbound_messages::digest_words(0, [])
    }
}

impl<A: Topic + Raw> DigestAll for (A,) {
    fn digest(&self) -> u32 {
        digest_message(0, &self.0)
    }
}

impl<A: Topic + Raw, B: Topic + Raw> DigestAll for (A, B) {
    fn digest(&self) -> u32 {
        digest_message(digest_message(0, &self.0), &self.1)
    }
}

impl<A: Topic + Raw, B: Topic + Raw, C: Topic + Raw> DigestAll for (A, B, C) {
    fn digest(&self) -> u32 {
        let d = digest_message(digest_message(0, &self.0), &self.1);
        digest_message(d, &self.2)
    }
}

/// The counts of up to three output stampers, for a keyframe.
pub fn stamper_counts(stampers: &[Stamper]) -> [u64; 3] {
    let mut c = [0; 3];
    for (c, s) in c.iter_mut().zip(stampers) {
        *c = s.count();
    }
    c
}

impl StampAll for () {
    const LEN: usize = 0;
    fn stamp_all(&mut self, _: &mut [Stamper], _: &Header, _: u64) {}
}

impl<A: Topic> StampAll for (A,) {
    const LEN: usize = 1;
    fn stamp_all(&mut self, st: &mut [Stamper], source: &Header, now_ns: u64) {
        st[0].stamp(&mut self.0, source, now_ns);
    }
}

impl<A: Topic, B: Topic> StampAll for (A, B) {
    const LEN: usize = 2;
    fn stamp_all(&mut self, st: &mut [Stamper], source: &Header, now_ns: u64) {
        st[0].stamp(&mut self.0, source, now_ns);
        st[1].stamp(&mut self.1, source, now_ns);
    }
}

impl<A: Topic, B: Topic, C: Topic> StampAll for (A, B, C) {
    const LEN: usize = 3;
    fn stamp_all(&mut self, st: &mut [Stamper], source: &Header, now_ns: u64) {
        st[0].stamp(&mut self.0, source, now_ns);
        st[1].stamp(&mut self.1, source, now_ns);
        st[2].stamp(&mut self.2, source, now_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_messages::{JointState, ValveCommand};

    #[test]
    fn stamper_numbers_and_derives() {
        let mut st = Stamper::default();
        let source = Header {
            seq: 9,
            tick: 41,
            published_ns: 5,
            source_frame_ns: 3,
            machine_hash: 77,
            joint_count: 3,
            reserved: 0,
        };
        let mut m = JointState::default();
        st.stamp(&mut m, &source, 100);
        assert_eq!(
            m.header,
            Header {
                seq: 1,
                tick: 41,
                published_ns: 100,
                source_frame_ns: 3,
                machine_hash: 77,
                joint_count: 3,
                reserved: 0,
            }
        );
        st.stamp(&mut m, &source, 101);
        assert_eq!(m.header.seq, 2);
        let mut outs = (JointState::default(), ValveCommand::default());
        let mut sts = [Stamper::default(); 2];
        outs.stamp_all(&mut sts, &source, 7);
        assert_eq!(outs.0.header.seq, 1);
        assert_eq!(outs.1.header.tick, 41);
        assert_eq!(outs.1.header.published_ns, 7);
    }

    #[test]
    fn outcome_accessors() {
        let h = Header::default();
        assert_eq!(Outcome::Publish(h).fault(), None);
        assert_eq!(Outcome::Drop(InputFault::Stale).source(), None);
        assert_eq!(
            Outcome::Fallback(h, InputFault::Missing).fault(),
            Some(InputFault::Missing)
        );
    }
}
