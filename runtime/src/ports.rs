//! A stage's ports over iceoryx2, for any tuple of topics: the auxiliary
//! inputs it polls (latest value wins) and the outputs it publishes. The
//! output side is where every published header is stamped — sequence number,
//! publication time, tick and source-frame time — through
//! [`flowbound_stage::Stamper`], the same stamping the offline chain does.

use std::fmt::Debug;

use flowbound_ipc::{IpcError, IpcNode, Receiver, SUBSCRIBER_BUFFER, Sender};
use flowbound_messages::{Header, Topic};
use flowbound_stage::{StampAll, Stamper};
use iceoryx2::prelude::ZeroCopySend;

use crate::alloc::thread_allocations;
use crate::clock::monotonic_ns;

/// A topic type that can travel over iceoryx2.
pub trait Port: Topic + ZeroCopySend + Debug + 'static {}
impl<T: Topic + ZeroCopySend + Debug + 'static> Port for T {}

/// Auxiliary inputs: a tuple of topics whose latest values a stage reads.
pub trait AuxPorts: Copy + Default {
    /// The receivers.
    type Rx;
    /// Opens one polling receiver per topic (no events: they never wake the stage).
    fn open(node: &IpcNode) -> Result<Self::Rx, IpcError>;
    /// Takes the newest message of each topic into its slot. No allocation.
    fn poll(rx: &mut Self::Rx, into: &mut Self) -> Result<(), IpcError>;
}

impl AuxPorts for () {
    type Rx = ();
    fn open(_: &IpcNode) -> Result<(), IpcError> {
        Ok(())
    }
    fn poll(_: &mut (), _: &mut ()) -> Result<(), IpcError> {
        Ok(())
    }
}

fn take<T: Port>(rx: &mut Receiver<T>, slot: &mut T) -> Result<(), IpcError> {
    // A warm-up message carries no data: the slot keeps what it had, so the
    // path's first step sees what the offline chain sees.
    if let Some(m) = rx.latest()?.filter(|m| !m.header().is_warmup()) {
        *slot = m;
    }
    Ok(())
}

impl<A: Port> AuxPorts for (A,) {
    type Rx = Receiver<A>;
    fn open(node: &IpcNode) -> Result<Self::Rx, IpcError> {
        Receiver::polling(node, SUBSCRIBER_BUFFER)
    }
    fn poll(rx: &mut Self::Rx, into: &mut Self) -> Result<(), IpcError> {
        take(rx, &mut into.0)
    }
}

impl<A: Port, B: Port> AuxPorts for (A, B) {
    type Rx = (Receiver<A>, Receiver<B>);
    fn open(node: &IpcNode) -> Result<Self::Rx, IpcError> {
        Ok((
            Receiver::polling(node, SUBSCRIBER_BUFFER)?,
            Receiver::polling(node, SUBSCRIBER_BUFFER)?,
        ))
    }
    fn poll(rx: &mut Self::Rx, into: &mut Self) -> Result<(), IpcError> {
        take(&mut rx.0, &mut into.0)?;
        take(&mut rx.1, &mut into.1)
    }
}

/// What sending cost, for the stage report.
#[derive(Debug, Default, Clone, Copy)]
pub struct SendStats {
    /// Messages sent.
    pub sends: u64,
    /// Allocations made inside the transport's send (iceoryx2 0.10 makes one
    /// small temporary per loaned sample).
    pub transport_allocations: u64,
}

/// Outputs: a tuple of topics published together, stamped on the way out.
pub trait OutPorts: StampAll + Copy + Default {
    /// The senders and their stampers.
    type Tx;
    /// Opens one sender per topic.
    fn open(node: &IpcNode) -> Result<Self::Tx, IpcError>;
    /// Stamps every message as derived from `source` and sends it. No
    /// allocation of ours.
    fn publish(
        tx: &mut Self::Tx,
        msgs: &mut Self,
        source: &Header,
        stats: &mut SendStats,
    ) -> Result<(), IpcError>;
    /// Messages published so far per topic (for a keyframe).
    fn counts(tx: &Self::Tx) -> [u64; 3];
    /// Passes a warm-up tick on: an empty message per topic, derived from
    /// `source` (a warm-up header), numbered apart from the real outputs.
    fn publish_warmup(
        tx: &mut Self::Tx,
        source: &Header,
        stats: &mut SendStats,
    ) -> Result<(), IpcError>;
}

/// A sender with its stamper: the runtime's one place that writes headers.
pub struct StampedSender<T: Port> {
    tx: Sender<T>,
    stamper: Stamper,
    /// Warm-up messages have sequence numbers of their own, so the real
    /// outputs are numbered as in the offline chain.
    warmup: Stamper,
}

impl<T: Port> StampedSender<T> {
    /// Opens the topic's sender.
    pub fn new(node: &IpcNode) -> Result<Self, IpcError> {
        Ok(StampedSender {
            tx: node.sender::<T>()?,
            stamper: Stamper::default(),
            warmup: Stamper::default(),
        })
    }

    /// The sender, marking every message it originates as the machine's
    /// ([`Stamper::for_machine`]): the clock's sensor frames.
    pub fn with_machine(mut self, machine_hash: u64, joint_count: u32) -> Self {
        self.stamper = Stamper::for_machine(machine_hash, joint_count);
        self.warmup = Stamper::for_machine(machine_hash, joint_count);
        self
    }

    /// Sends an empty message for warm-up tick `source.tick`, derived from
    /// `source` (or, with `origin`, originating the tick: a sensor frame).
    pub fn send_warmup(
        &mut self,
        msg: &mut T,
        source: &Header,
        origin: bool,
        stats: &mut SendStats,
    ) -> Result<(), IpcError> {
        debug_assert!(source.is_warmup());
        if origin {
            self.warmup.stamp_origin(msg, source.tick, monotonic_ns());
        } else {
            self.warmup.stamp(msg, source, monotonic_ns());
        }
        self.send_stamped(msg, stats)
    }

    /// Stamps `msg` as derived from `source`, published now, and sends it.
    pub fn send_derived(
        &mut self,
        msg: &mut T,
        source: &Header,
        stats: &mut SendStats,
    ) -> Result<(), IpcError> {
        self.stamper.stamp(msg, source, monotonic_ns());
        self.send_stamped(msg, stats)
    }

    /// Stamps `msg` as the origin of `tick` (a sensor frame) and sends it.
    pub fn send_origin(
        &mut self,
        msg: &mut T,
        tick: u64,
        stats: &mut SendStats,
    ) -> Result<(), IpcError> {
        self.stamper.stamp_origin(msg, tick, monotonic_ns());
        self.send_stamped(msg, stats)
    }

    /// Messages stamped so far (the warm-up's not counted).
    pub fn count(&self) -> u64 {
        self.stamper.count()
    }

    /// Sends a message whose header is already stamped (the lockstep chain
    /// stamps with the same [`Stamper`] before it republishes).
    pub fn send_stamped(&mut self, msg: &T, stats: &mut SendStats) -> Result<(), IpcError> {
        let before = thread_allocations();
        let result = self.tx.send(msg);
        stats.transport_allocations += thread_allocations() - before;
        stats.sends += 1;
        result
    }
}

impl<A: Port> OutPorts for (A,) {
    type Tx = StampedSender<A>;
    fn open(node: &IpcNode) -> Result<Self::Tx, IpcError> {
        StampedSender::new(node)
    }
    fn publish(
        tx: &mut Self::Tx,
        m: &mut Self,
        src: &Header,
        st: &mut SendStats,
    ) -> Result<(), IpcError> {
        tx.send_derived(&mut m.0, src, st)
    }
    fn counts(tx: &Self::Tx) -> [u64; 3] {
        [tx.count(), 0, 0]
    }
    fn publish_warmup(tx: &mut Self::Tx, src: &Header, st: &mut SendStats) -> Result<(), IpcError> {
        tx.send_warmup(&mut A::default(), src, false, st)
    }
}

impl<A: Port, B: Port> OutPorts for (A, B) {
    type Tx = (StampedSender<A>, StampedSender<B>);
    fn open(node: &IpcNode) -> Result<Self::Tx, IpcError> {
        Ok((StampedSender::new(node)?, StampedSender::new(node)?))
    }
    fn publish(
        tx: &mut Self::Tx,
        m: &mut Self,
        src: &Header,
        st: &mut SendStats,
    ) -> Result<(), IpcError> {
        tx.0.send_derived(&mut m.0, src, st)?;
        tx.1.send_derived(&mut m.1, src, st)
    }
    fn counts(tx: &Self::Tx) -> [u64; 3] {
        [tx.0.count(), tx.1.count(), 0]
    }
    fn publish_warmup(tx: &mut Self::Tx, src: &Header, st: &mut SendStats) -> Result<(), IpcError> {
        tx.0.send_warmup(&mut A::default(), src, false, st)?;
        tx.1.send_warmup(&mut B::default(), src, false, st)
    }
}

impl<A: Port, B: Port, C: Port> OutPorts for (A, B, C) {
    type Tx = (StampedSender<A>, StampedSender<B>, StampedSender<C>);
    fn open(node: &IpcNode) -> Result<Self::Tx, IpcError> {
        Ok((
            StampedSender::new(node)?,
            StampedSender::new(node)?,
            StampedSender::new(node)?,
        ))
    }
    fn publish(
        tx: &mut Self::Tx,
        m: &mut Self,
        src: &Header,
        st: &mut SendStats,
    ) -> Result<(), IpcError> {
        tx.0.send_derived(&mut m.0, src, st)?;
        tx.1.send_derived(&mut m.1, src, st)?;
        tx.2.send_derived(&mut m.2, src, st)
    }
    fn counts(tx: &Self::Tx) -> [u64; 3] {
        [tx.0.count(), tx.1.count(), tx.2.count()]
    }
    fn publish_warmup(tx: &mut Self::Tx, src: &Header, st: &mut SendStats) -> Result<(), IpcError> {
        tx.0.send_warmup(&mut A::default(), src, false, st)?;
        tx.1.send_warmup(&mut B::default(), src, false, st)?;
        tx.2.send_warmup(&mut C::default(), src, false, st)
    }
}
