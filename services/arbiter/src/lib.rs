//! One pump, several consumers: the supply arbiter's decision, free of IPC
//! and clocks.
//!
//! A mobile machine's pump rarely feeds one manipulator alone: a second
//! boom, travel motors, a hammer or a rotator draw from the same supply.
//! Each consumer running flowbound's flow stage bounds its own commanded
//! flow by a live limit; the arbiter sets those limits so that their sum
//! never exceeds the supply. Each period it takes every consumer's report
//! (the flow it requires at full speed, and the limit it is enforcing) and
//! computes each one's grant:
//!
//! - [`Policy::Priority`]: consumers are served in priority order (0
//!   first), each up to what it requires; equal priorities share their
//!   level's flow in proportion to what they require;
//! - [`Policy::Proportional`]: flow sharing — when the supply is short,
//!   every consumer gets the same fraction of what it requires, so all slow
//!   together and every path keeps its shape.
//!
//! Flow not required is not wasted: it is split among the consumers of the
//! highest priority (proportional: among all), so a demand that grows next
//! period is not held back a period waiting for it.
//!
//! # The sum stays within the supply while messages are in flight
//!
//! A grant reaches its consumer a period (on one computer) or a network
//! hop (over Zenoh) after it is decided, so lowering one consumer and
//! raising another in the same period could let both draw the larger flow
//! for a while. Every grant therefore carries a sequence number, each
//! consumer reports the sequence number of the grant it enforces, and a
//! consumer's *commitment* is the largest grant it was sent from the one it
//! acknowledged on — any of them may be in force now or on its way. The
//! arbiter lowers at once but raises only into flow no one may still be
//! using: as far as the supply minus everyone else's commitment allows. So
//! at every instant the limits actually in force sum to at most the supply,
//! whatever the delays, provided each consumer enforces at most the last
//! grant it received and nothing before its first (it starts at zero).
//!
//! # A consumer that stops reporting
//!
//! A consumer whose last report is older than the timeout gets nothing.
//! Its commitment is released to the others only later, once it must have
//! stopped drawing: its reports say how long after its last grant its
//! share lapses by itself ([`Report::lapse_ns`]), and the arbiter waits the
//! timeout and twice that lapse after its last report. A consumer that has
//! never reported has committed nothing and gets nothing.
//!
//! # A restarted arbiter
//!
//! For its first `timeout` an arbiter grants nothing to anyone: a consumer
//! may still hold a grant of the arbiter before it, until that lapses.
//!
//! # Where it runs
//!
//! [`config`] is the arbiter's file, [`share`] a stack's side of the pump
//! (its report and its live limit); `flowbound arbiter` runs the decision
//! each period and moves the messages.
//!
//! # Demand profiles
//!
//! A consumer without a flow stage (travel motors, a hammer) is a demand
//! profile over time ([`profile`]); the arbiter is its controller, so its
//! draw is `min(demand, grant)` and its grant is in force at once.
#![deny(missing_docs)]

pub mod config;
pub mod profile;
pub mod share;

use thiserror::Error;

/// Consumers one arbiter serves at most.
pub const MAX_CONSUMERS: usize = flowbound_messages::MAX_PUMP_CONSUMERS;

/// How the supply is shared when it is short.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// Priority order (0 first); equal priorities share proportionally.
    Priority,
    /// Every consumer the same fraction of what it requires.
    Proportional,
}

/// What one consumer reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Report {
    /// The flow it requires at full speed, m³/s (≥ 0).
    pub required_m3s: f64,
    /// The sequence number of the grant it is enforcing ([`Grant::seq`]);
    /// 0 before its first.
    pub acked_seq: u64,
    /// How long after its last grant its share lapses by itself, ns.
    pub lapse_ns: u64,
}

/// One consumer's grant for a period.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Grant {
    /// The flow it may command in total, m³/s.
    pub limit_m3s: f64,
    /// The period's sequence number (from 1; the same for every consumer),
    /// which the consumer acknowledges in its reports.
    pub seq: u64,
}

/// Why a report was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum ReportFault {
    /// A NaN, an infinity or a negative flow.
    #[error("flow not finite or negative")]
    Invalid,
    /// An acknowledgement of a grant not sent yet.
    #[error("acknowledges a grant not sent yet")]
    FutureSeq,
    /// No consumer of that index.
    #[error("no consumer {0}")]
    Unknown(usize),
}

/// Why an arbiter cannot be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ArbiterError {
    /// Fewer than one or more than [`MAX_CONSUMERS`] consumers.
    #[error("needs 1 to {MAX_CONSUMERS} consumers, got {0}")]
    Consumers(usize),
    /// A supply that is not finite and > 0.
    #[error("supply must be finite and > 0, got {0} m³/s")]
    Supply(f64),
}

/// Unacknowledged grants remembered per consumer; beyond it they are
/// merged, upward, so the commitment is never underestimated.
const SENT_CAPACITY: usize = 64;

/// The grants sent to one consumer that it has not acknowledged
/// superseding, as a monotone queue: values decreasing from the front, so
/// the front is the largest grant from the acknowledged one on.
#[derive(Debug, Clone, Copy)]
struct Sent {
    entries: [(u64, f64); SENT_CAPACITY],
    len: usize,
}

impl Default for Sent {
    fn default() -> Self {
        Sent {
            entries: [(0, 0.0); SENT_CAPACITY],
            len: 0,
        }
    }
}

impl Sent {
    /// Records grant `value` sent as `seq`.
    fn push(&mut self, seq: u64, value: f64) {
        while self.len > 0 && self.entries[self.len - 1].1 <= value {
            self.len -= 1;
        }
        if self.len == SENT_CAPACITY {
            // Full of ever-smaller grants: the last one stands for itself
            // and this one (the larger of two, the later seq).
            let last = &mut self.entries[SENT_CAPACITY - 1];
            *last = (seq, last.1.max(value));
        } else {
            self.entries[self.len] = (seq, value);
            self.len += 1;
        }
    }

    /// Forgets the grants superseded by the one `acked` (those sent before
    /// it). Grant `acked` itself is covered by what stays: it is either
    /// still queued or was dropped for a later grant at least as large.
    fn ack(&mut self, acked: u64) {
        let drop = self.entries[..self.len]
            .iter()
            .take_while(|(seq, _)| *seq < acked)
            .count();
        self.entries.copy_within(drop..self.len, 0);
        self.len -= drop;
    }

    /// The largest grant that may be in force or on its way.
    fn max(&self) -> f64 {
        if self.len == 0 {
            0.0
        } else {
            self.entries[0].1
        }
    }
}

/// One consumer's state.
#[derive(Debug, Clone, Copy, Default)]
struct Consumer {
    priority: u8,
    required_m3s: f64,
    lapse_ns: u64,
    last_report_ns: Option<u64>,
    granted_m3s: f64,
    sent: Sent,
    live: bool,
    /// Silent, but perhaps still drawing what it was sent.
    held: bool,
}

impl Consumer {
    /// The flow it may be drawing now or soon (see the module's docs).
    fn commitment(&self) -> f64 {
        if self.live || self.held {
            self.granted_m3s.max(self.sent.max())
        } else {
            0.0
        }
    }
}

/// The arbiter of one supply.
#[derive(Debug, Clone)]
pub struct Arbiter {
    supply_m3s: f64,
    policy: Policy,
    timeout_ns: u64,
    count: usize,
    consumers: [Consumer; MAX_CONSUMERS],
    /// Consumer indices by priority (stable: index order within a level).
    order: [usize; MAX_CONSUMERS],
    targets: [f64; MAX_CONSUMERS],
    grants: [Grant; MAX_CONSUMERS],
    seq: u64,
    /// Nothing is granted before this (a restart's hold), ns.
    start_hold_until_ns: Option<u64>,
    start_hold_ns: u64,
}

impl Arbiter {
    /// An arbiter of `supply_m3s` among consumers of the given priorities
    /// (0 first), each timed out `timeout_ns` after its last report.
    pub fn new(
        supply_m3s: f64,
        policy: Policy,
        timeout_ns: u64,
        priorities: &[u8],
    ) -> Result<Self, ArbiterError> {
        if priorities.is_empty() || priorities.len() > MAX_CONSUMERS {
            return Err(ArbiterError::Consumers(priorities.len()));
        }
        if !(supply_m3s.is_finite() && supply_m3s > 0.0) {
            return Err(ArbiterError::Supply(supply_m3s));
        }
        let mut consumers = [Consumer::default(); MAX_CONSUMERS];
        for (c, p) in consumers.iter_mut().zip(priorities) {
            c.priority = *p;
        }
        let mut order = [0; MAX_CONSUMERS];
        for (i, o) in order.iter_mut().enumerate() {
            *o = i;
        }
        order[..priorities.len()].sort_by_key(|&i| (priorities[i], i));
        Ok(Arbiter {
            supply_m3s,
            policy,
            timeout_ns,
            count: priorities.len(),
            consumers,
            order,
            targets: [0.0; MAX_CONSUMERS],
            grants: [Grant::default(); MAX_CONSUMERS],
            seq: 0,
            start_hold_until_ns: None,
            start_hold_ns: timeout_ns,
        })
    }

    /// Grants nothing for `hold_ns` from the first step (by default the
    /// timeout: see the module's docs).
    pub fn with_start_hold(mut self, hold_ns: u64) -> Self {
        self.start_hold_ns = hold_ns;
        self
    }

    /// The supply shared, m³/s.
    pub fn supply_m3s(&self) -> f64 {
        self.supply_m3s
    }

    /// How many consumers there are.
    pub fn consumers(&self) -> usize {
        self.count
    }

    /// Takes consumer `i`'s report, received at `now_ns`. A bad report is
    /// not taken: the consumer counts as silent until a good one comes.
    pub fn report(&mut self, i: usize, now_ns: u64, r: Report) -> Result<(), ReportFault> {
        if i >= self.count {
            return Err(ReportFault::Unknown(i));
        }
        if !(r.required_m3s.is_finite() && r.required_m3s >= 0.0) {
            return Err(ReportFault::Invalid);
        }
        if r.acked_seq > self.seq {
            return Err(ReportFault::FutureSeq);
        }
        let c = &mut self.consumers[i];
        c.required_m3s = r.required_m3s;
        c.lapse_ns = r.lapse_ns;
        c.sent.ack(r.acked_seq);
        c.last_report_ns = Some(now_ns);
        Ok(())
    }

    /// Whether consumer `i` reported within the timeout at the last step.
    pub fn is_live(&self, i: usize) -> bool {
        self.consumers[i].live
    }

    /// The sum of every consumer's commitment, m³/s: the most the limits in
    /// force can add up to (≤ the supply after every step).
    pub fn committed_m3s(&self) -> f64 {
        self.consumers[..self.count]
            .iter()
            .map(Consumer::commitment)
            .sum()
    }

    /// The period's decision at `now_ns`: each consumer's grant, in
    /// consumer order. Allocation-free.
    pub fn step(&mut self, now_ns: u64) -> &[Grant] {
        let n = self.count;
        self.seq += 1;
        let hold_until = *self
            .start_hold_until_ns
            .get_or_insert(now_ns.saturating_add(self.start_hold_ns));
        for c in &mut self.consumers[..n] {
            let silent_for = c.last_report_ns.map(|t| now_ns.saturating_sub(t));
            c.live = silent_for.is_some_and(|d| d <= self.timeout_ns);
            c.held = !c.live && silent_for.is_some_and(|d| d <= self.timeout_ns + 2 * c.lapse_ns);
            if !c.live {
                c.granted_m3s = 0.0;
            }
            if !c.live && !c.held {
                // Its own share has lapsed by now: it owns nothing.
                c.sent = Sent::default();
            }
        }
        self.targets = [0.0; MAX_CONSUMERS];
        if now_ns >= hold_until {
            match self.policy {
                Policy::Priority => self.priority_targets(),
                Policy::Proportional => self.proportional_targets(),
            }
        }
        self.apply_targets();
        let seq = self.seq;
        for (g, c) in self.grants.iter_mut().zip(&mut self.consumers[..n]) {
            c.sent.push(seq, c.granted_m3s);
            *g = Grant {
                limit_m3s: c.granted_m3s,
                seq,
            };
        }
        &self.grants[..n]
    }

    /// Every consumer the same fraction of what it requires when the
    /// supply is short; what is left over split equally.
    fn proportional_targets(&mut self) {
        let n = self.count;
        let live = self.consumers[..n].iter().filter(|c| c.live).count();
        let required: f64 = live_required(&self.consumers[..n], |_| true);
        let supply = self.supply_m3s;
        for (t, c) in self.targets.iter_mut().zip(&self.consumers[..n]) {
            if !c.live {
                continue;
            }
            *t = if required >= supply {
                supply * c.required_m3s / required
            } else {
                c.required_m3s + (supply - required) / live as f64
            };
        }
    }

    /// Levels in priority order, each up to what it requires (shared in
    /// proportion within a level); what is left over to the first level
    /// that has a live consumer.
    fn priority_targets(&mut self) {
        let n = self.count;
        let mut remaining = self.supply_m3s;
        let mut k = 0;
        let mut top: Option<u8> = None;
        while k < n {
            let level = self.consumers[self.order[k]].priority;
            let mut end = k;
            while end < n && self.consumers[self.order[end]].priority == level {
                end += 1;
            }
            let members = &self.order[k..end];
            let required = live_required(&self.consumers[..n], |i| members.contains(&i));
            let given = required.min(remaining);
            for &i in members {
                let c = &self.consumers[i];
                if c.live {
                    top.get_or_insert(level);
                    if required > 0.0 {
                        self.targets[i] = given * c.required_m3s / required;
                    }
                }
            }
            remaining -= given;
            k = end;
        }
        let Some(top) = top else { return };
        let members = self.consumers[..n]
            .iter()
            .filter(|c| c.live && c.priority == top)
            .count();
        for (t, c) in self.targets.iter_mut().zip(&self.consumers[..n]) {
            if c.live && c.priority == top {
                *t += remaining.max(0.0) / members as f64;
            }
        }
    }

    /// Lowers at once; raises, in priority order, only into flow no other
    /// consumer may still be using.
    fn apply_targets(&mut self) {
        let n = self.count;
        for (c, &t) in self.consumers[..n].iter_mut().zip(&self.targets) {
            if t < c.granted_m3s {
                c.granted_m3s = t;
            }
        }
        for k in 0..n {
            let i = self.order[k];
            let target = self.targets[i];
            if !self.consumers[i].live || target <= self.consumers[i].granted_m3s {
                continue;
            }
            let others = self.committed_m3s() - self.consumers[i].commitment();
            let room = (self.supply_m3s - others).max(0.0);
            let c = &mut self.consumers[i];
            c.granted_m3s = c.granted_m3s.max(target.min(room));
        }
    }
}

/// The summed requirement of the live consumers `member(i)` selects.
fn live_required(consumers: &[Consumer], member: impl Fn(usize) -> bool) -> f64 {
    consumers
        .iter()
        .enumerate()
        .filter(|(i, c)| c.live && member(*i))
        .map(|(_, c)| c.required_m3s)
        .sum()
}

#[cfg(test)]
mod tests;
