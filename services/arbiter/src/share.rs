//! A stack's side of a shared pump (`[pump_share]`): each cycle, the flow
//! stage's diagnostics become the consumer's report to the arbiter, and
//! the arbiter's newest grant for this consumer becomes the stack's live
//! [`SupplyLimit`] (the flow stage enforces the smaller of it and its own
//! limit, and reports back which grant it enforced).
//!
//! A grant lapses: when no new grants have come for `timeout` cycles (the
//! arbiter died, or this consumer was dropped from its list), the stack's
//! limit becomes 0 at once — the boom stops rather than draw flow the
//! arbiter may have given to someone else. The grant in force is sent again
//! every [`REFRESH_CYCLES`] even when it does not change, because the flow
//! stage lapses it too when it is not refreshed: a link that hangs stops
//! the boom as one that dies does. The report tells the arbiter the lapse
//! time, which it waits out before it gives a silent consumer's share to
//! the others.
//!
//! Pure: the stage that runs it moves the messages.

use flowbound_messages::{FlowDiagnostics, PumpGrants, PumpReport, SupplyLimit};

/// Why the stack's limit is what it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShareState {
    /// No grants seen yet: limit 0.
    Waiting,
    /// Following the arbiter's grants.
    Granted,
    /// The arbiter's grants list no such consumer: limit 0.
    NotListed,
    /// No new grant for the timeout: limit 0.
    Lapsed,
}

/// The grant in force is forwarded again after this many cycles even when
/// it has not changed.
pub const REFRESH_CYCLES: u64 = 10;

/// One consumer's share of a pump.
#[derive(Debug, Clone)]
pub struct Share {
    key: u64,
    timeout_cycles: u64,
    lapse_ns: u64,
    instance: u64,
    newest_seq: u64,
    cycles_since_new: u64,
    forwarded: Option<(f64, u64)>,
    cycles_since_forward: u64,
    state: ShareState,
}

impl Share {
    /// The share of consumer `key`, lapsing after `timeout_cycles` cycles
    /// (`lapse_ns`) without a new grant.
    pub fn new(key: u64, timeout_cycles: u64, lapse_ns: u64) -> Self {
        Share {
            key,
            timeout_cycles: timeout_cycles.max(1),
            lapse_ns,
            instance: 0,
            newest_seq: 0,
            cycles_since_new: 0,
            forwarded: None,
            cycles_since_forward: 0,
            state: ShareState::Waiting,
        }
    }

    /// Its state after the last cycle.
    pub fn state(&self) -> ShareState {
        self.state
    }

    /// The report for the flow stage's diagnostics `fd`.
    pub fn report(&self, fd: &FlowDiagnostics) -> PumpReport {
        PumpReport {
            header: fd.header,
            consumer_key: self.key,
            required_m3s: fd.flow_req_total_m3s,
            commanded_m3s: fd.flow_cmd_total_m3s,
            acked_seq: fd.grant_seq,
            lapse_ns: self.lapse_ns,
        }
    }

    /// One cycle with the newest grants received (`seq` 0: none yet): the
    /// live limit to publish, if it changed. The caller stamps its header.
    pub fn cycle(&mut self, grants: &PumpGrants) -> Option<SupplyLimit> {
        if grants.instance != self.instance {
            // A restarted arbiter counts from 1 again.
            self.instance = grants.instance;
            self.newest_seq = 0;
        }
        let fresh = grants.seq > self.newest_seq;
        if fresh {
            self.newest_seq = grants.seq;
            self.cycles_since_new = 0;
        } else {
            self.cycles_since_new = self.cycles_since_new.saturating_add(1);
        }
        let n = (grants.consumers as usize).min(grants.consumer_key.len());
        let mine = grants.consumer_key[..n].iter().position(|&k| k == self.key);
        let (limit, seq) = if grants.seq == 0 {
            self.state = ShareState::Waiting;
            (0.0, 0)
        } else if self.cycles_since_new > self.timeout_cycles {
            self.state = ShareState::Lapsed;
            (0.0, 0)
        } else if let Some(i) = mine {
            self.state = ShareState::Granted;
            (grants.limit_m3s[i], grants.seq)
        } else {
            self.state = ShareState::NotListed;
            (0.0, 0)
        };
        // An unchanged limit goes again only every few cycles: between two,
        // the one in force is acknowledged, which keeps the arbiter's count
        // of this consumer at the largest grant since (conservative).
        self.cycles_since_forward += 1;
        let unchanged = self.forwarded.is_some_and(|(l, _)| l == limit);
        if unchanged && self.cycles_since_forward < REFRESH_CYCLES {
            return None;
        }
        self.forwarded = Some((limit, seq));
        self.cycles_since_forward = 0;
        Some(SupplyLimit {
            header: Default::default(),
            limit_m3s: limit,
            grant_seq: seq,
            share: 1,
            reserved: 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grants(seq: u64, keys: &[u64], limits: &[f64]) -> PumpGrants {
        let mut g = PumpGrants {
            seq,
            consumers: keys.len() as u32,
            ..Default::default()
        };
        g.consumer_key[..keys.len()].copy_from_slice(keys);
        g.limit_m3s[..limits.len()].copy_from_slice(limits);
        g
    }

    #[test]
    fn waits_follows_and_lapses() {
        let mut s = Share::new(7, 3, 3_000_000);
        // Nothing yet: 0 at once.
        let first = s.cycle(&PumpGrants::default()).unwrap();
        assert_eq!((first.limit_m3s, first.grant_seq, first.share), (0.0, 0, 1));
        assert_eq!(s.state(), ShareState::Waiting);
        assert!(s.cycle(&PumpGrants::default()).is_none());
        // A grant: forwarded with its seq; the same limit again only after
        // REFRESH_CYCLES.
        let l = s.cycle(&grants(1, &[3, 7], &[0.5, 0.25])).unwrap();
        assert_eq!((l.limit_m3s, l.grant_seq), (0.25, 1));
        for k in 2..1 + REFRESH_CYCLES {
            assert!(s.cycle(&grants(k, &[3, 7], &[0.5, 0.25])).is_none());
        }
        let again = s.cycle(&grants(1 + REFRESH_CYCLES, &[3, 7], &[0.5, 0.25]));
        assert_eq!(again.unwrap().grant_seq, 1 + REFRESH_CYCLES);
        let mut s = Share::new(7, 3, 3_000_000);
        s.cycle(&grants(1, &[3, 7], &[0.5, 0.25])).unwrap();
        let l = s.cycle(&grants(3, &[3, 7], &[0.5, 0.1])).unwrap();
        assert_eq!((l.limit_m3s, l.grant_seq), (0.1, 3));
        // The arbiter falls silent: three cycles of grace, then 0.
        let stale = grants(3, &[3, 7], &[0.5, 0.1]);
        for _ in 0..3 {
            assert!(s.cycle(&stale).is_none());
            assert_eq!(s.state(), ShareState::Granted);
        }
        let l = s.cycle(&stale).unwrap();
        assert_eq!((l.limit_m3s, l.grant_seq), (0.0, 0));
        assert_eq!(s.state(), ShareState::Lapsed);
        // It comes back.
        let l = s.cycle(&grants(9, &[3, 7], &[0.5, 0.2])).unwrap();
        assert_eq!((l.limit_m3s, l.grant_seq), (0.2, 9));
        // Restarted: a new instance counts from 1 again, and is followed.
        let mut restarted = grants(1, &[3, 7], &[0.5, 0.05]);
        restarted.instance = 99;
        let l = s.cycle(&restarted).unwrap();
        assert_eq!((l.limit_m3s, l.grant_seq), (0.05, 1));
        assert_eq!(s.state(), ShareState::Granted);
    }

    #[test]
    fn a_consumer_not_listed_gets_nothing() {
        let mut s = Share::new(8, 3, 3_000_000);
        s.cycle(&grants(1, &[8], &[0.3])).unwrap();
        let l = s.cycle(&grants(2, &[3, 7], &[0.5, 0.25])).unwrap();
        assert_eq!(l.limit_m3s, 0.0);
        assert_eq!(s.state(), ShareState::NotListed);
    }

    #[test]
    fn the_report_carries_the_flows_and_the_acknowledgement() {
        let s = Share::new(5, 3, 3_000_000);
        let fd = FlowDiagnostics {
            flow_req_total_m3s: 0.002,
            flow_cmd_total_m3s: 0.001,
            grant_seq: 42,
            ..Default::default()
        };
        let r = s.report(&fd);
        assert_eq!(
            (r.consumer_key, r.required_m3s, r.commanded_m3s, r.acked_seq),
            (5, 0.002, 0.001, 42)
        );
        assert_eq!(r.lapse_ns, 3_000_000);
    }
}
