use super::*;

const MS: u64 = 1_000_000;
/// The consumers' own lapse, ns.
const LAPSE: u64 = 5 * MS;

/// An arbiter without the restart's hold (tested on its own).
fn new(supply: f64, policy: Policy, timeout: u64, priorities: &[u8]) -> Arbiter {
    Arbiter::new(supply, policy, timeout, priorities)
        .unwrap()
        .with_start_hold(0)
}

fn report(a: &mut Arbiter, i: usize, now: u64, required: f64, acked_seq: u64) {
    a.report(
        i,
        now,
        Report {
            required_m3s: required,
            acked_seq,
            lapse_ns: LAPSE,
        },
    )
    .unwrap();
}

fn limits(g: &[Grant]) -> Vec<f64> {
    g.iter().map(|g| g.limit_m3s).collect()
}

/// Runs `a` with consumers that acknowledge each grant at once, until the
/// grants settle; returns them. Time goes on from `a`'s last step.
fn settle(a: &mut Arbiter, required: &[f64]) -> Vec<f64> {
    let mut grants = Vec::new();
    for _ in 0..20 {
        let seq = a.seq;
        let now = seq * MS;
        for (i, r) in required.iter().enumerate() {
            report(a, i, now, *r, seq);
        }
        grants = limits(a.step(now));
    }
    grants
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
}

#[test]
fn priority_serves_in_order_and_gives_the_rest_to_the_first() {
    // Supply 100: the boom (0) needs 70, the travel (1) 50, a hammer (1) 10.
    let mut a = new(100.0, Policy::Priority, 50 * MS, &[0, 1, 1]);
    let g = settle(&mut a, &[70.0, 50.0, 10.0]);
    assert!(close(&g, &[70.0, 25.0, 5.0]), "{g:?}");
    // Enough for all: each what it needs, the spare to the boom.
    let g = settle(&mut a, &[20.0, 30.0, 10.0]);
    assert!(close(&g, &[60.0, 30.0, 10.0]), "{g:?}");
}

#[test]
fn proportional_slows_all_together() {
    let mut a = new(90.0, Policy::Proportional, 50 * MS, &[0, 1, 2]);
    let g = settle(&mut a, &[60.0, 60.0, 60.0]);
    assert!(close(&g, &[30.0, 30.0, 30.0]), "{g:?}");
    let g = settle(&mut a, &[100.0, 50.0, 0.0]);
    assert!(close(&g, &[60.0, 30.0, 0.0]), "{g:?}");
    // Short of nothing: each its need plus an equal share of the spare.
    let g = settle(&mut a, &[30.0, 0.0, 30.0]);
    assert!(close(&g, &[40.0, 10.0, 40.0]), "{g:?}");
}

#[test]
fn a_raise_waits_until_the_lowering_is_acknowledged() {
    let mut a = new(100.0, Policy::Priority, 50 * MS, &[0, 1]);
    // The low-priority consumer holds 100 (the boom needs nothing).
    let g = settle(&mut a, &[0.0, 100.0]);
    assert!(close(&g, &[0.0, 100.0]), "{g:?}");
    // The boom now needs 60: consumer 1 is lowered at once, the boom
    // raised only once consumer 1 reports enforcing its lower grant.
    // Consumer 1 has not yet applied anything after grant 20.
    let acked = a.seq;
    report(&mut a, 0, 100 * MS, 60.0, acked);
    report(&mut a, 1, 100 * MS, 100.0, acked);
    let g = limits(a.step(100 * MS));
    assert!(close(&g, &[0.0, 40.0]), "{g:?}");
    // Still enforcing grant 20 (100): the boom waits.
    report(&mut a, 0, 101 * MS, 60.0, acked);
    report(&mut a, 1, 101 * MS, 100.0, acked);
    let g = limits(a.step(101 * MS));
    assert!(close(&g, &[0.0, 40.0]), "{g:?}");
    // Consumer 1 applies grant 21 (40): now the boom gets its 60.
    report(&mut a, 0, 102 * MS, 60.0, acked + 2);
    report(&mut a, 1, 102 * MS, 100.0, acked + 1);
    let g = limits(a.step(102 * MS));
    assert!(close(&g, &[60.0, 40.0]), "{g:?}");
}

#[test]
fn a_silent_consumer_gets_nothing_and_frees_its_share() {
    let mut a = new(100.0, Policy::Proportional, 50 * MS, &[0, 0]);
    let g = settle(&mut a, &[100.0, 100.0]);
    assert!(close(&g, &[50.0, 50.0]), "{g:?}");
    // Consumer 1 last reported at 19 ms; still live at 69 ms.
    let mut now = 19 * MS;
    while now < 69 * MS {
        now += MS;
        let acked = a.seq;
        report(&mut a, 0, now, 100.0, acked);
        let g0 = a.step(now)[0].limit_m3s;
        assert!(a.is_live(1));
        assert!((g0 - 50.0).abs() < 1e-12, "{g0}");
    }
    // Silent now: nothing for it, but its share stays counted until its
    // own must have lapsed (19 + 50 + 2 × 5 ms), then goes to consumer 0.
    while now < 79 * MS {
        now += MS;
        let acked = a.seq;
        report(&mut a, 0, now, 100.0, acked);
        let g = limits(a.step(now));
        assert!(!a.is_live(1));
        assert!(close(&g, &[50.0, 0.0]), "{} ms: {g:?}", now / MS);
    }
    now += MS;
    let acked = a.seq;
    report(&mut a, 0, now, 100.0, acked);
    let g = limits(a.step(now));
    assert!(close(&g, &[100.0, 0.0]), "{g:?}");
}

#[test]
fn a_started_arbiter_grants_nothing_for_its_timeout() {
    let mut a = Arbiter::new(100.0, Policy::Proportional, 50 * MS, &[0]).unwrap();
    for k in 0..=60 {
        let now = 1000 * MS + k * MS;
        let acked = a.seq;
        report(&mut a, 0, now, 40.0, acked);
        let g = a.step(now)[0].limit_m3s;
        if k < 50 {
            assert_eq!(g, 0.0, "{k} ms");
        } else {
            assert!((g - 100.0).abs() < 1e-12, "{k} ms: {g}");
        }
    }
}

#[test]
fn never_reported_and_bad_reports_get_nothing() {
    let mut a = new(100.0, Policy::Priority, 50 * MS, &[1, 0]);
    let bad = Report {
        required_m3s: f64::NAN,
        acked_seq: 0,
        lapse_ns: 0,
    };
    assert_eq!(a.report(1, 0, bad), Err(ReportFault::Invalid));
    let neg = Report {
        required_m3s: -1.0,
        acked_seq: 0,
        lapse_ns: 0,
    };
    assert_eq!(a.report(1, 0, neg), Err(ReportFault::Invalid));
    let future = Report {
        required_m3s: 1.0,
        acked_seq: 1,
        lapse_ns: 0,
    };
    assert_eq!(a.report(1, 0, future), Err(ReportFault::FutureSeq));
    assert_eq!(a.report(2, 0, neg), Err(ReportFault::Unknown(2)));
    report(&mut a, 0, 0, 30.0, 0);
    let g = limits(a.step(0));
    assert!(close(&g, &[100.0, 0.0]), "{g:?}");
    assert!(!a.is_live(1));
}

#[test]
fn construction_errors() {
    assert_eq!(
        Arbiter::new(1.0, Policy::Priority, 1, &[]).unwrap_err(),
        ArbiterError::Consumers(0)
    );
    assert_eq!(
        Arbiter::new(1.0, Policy::Priority, 1, &[0; MAX_CONSUMERS + 1]).unwrap_err(),
        ArbiterError::Consumers(MAX_CONSUMERS + 1)
    );
    assert!(matches!(
        Arbiter::new(f64::NAN, Policy::Priority, 1, &[0]),
        Err(ArbiterError::Supply(_))
    ));
    assert!(matches!(
        Arbiter::new(0.0, Policy::Priority, 1, &[0]),
        Err(ArbiterError::Supply(_))
    ));
}

/// xorshift64*: a reproducible stream for the randomized check.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// How a simulated consumer is doing.
#[derive(Clone, Copy, PartialEq)]
enum Link {
    Up,
    /// Its reports are lost; the grants still come.
    ReportsLost,
    /// Nothing either way: it draws what it last got until that lapses.
    Down,
}

/// Consumers as the stacks are: grants reach each one's link after a
/// random delay (0–5 periods, in order); the link forwards a grant to the
/// flow stage when its limit changes or every 10 periods, and lapses it to
/// 0 after `LAPSE` without a new one; the flow stage enforces it (within
/// its own limit, which changes) and acknowledges it. Requirements jump;
/// links fail both ways or one way and come back. At every period the
/// limits actually in force sum to at most the supply, and so does the
/// arbiter's own account of them.
#[test]
fn limits_in_force_never_exceed_the_supply_under_delays_and_failures() {
    for (seed, policy) in [
        (1, Policy::Priority),
        (7, Policy::Proportional),
        (99, Policy::Priority),
    ] {
        let mut rng = Rng(seed);
        let n = 4;
        let supply = 120.0;
        let lapse_steps = LAPSE / MS;
        let mut a = new(supply, policy, 20 * MS, &[0, 1, 1, 2]);
        let mut flight: Vec<std::collections::VecDeque<(u64, Grant)>> = vec![Default::default(); n];
        let mut newest = vec![Grant::default(); n];
        let mut arrived_at = vec![0u64; n];
        let mut forwarded = vec![(Grant::default(), 0u64); n];
        let mut own = vec![supply; n];
        let mut required = vec![0.0; n];
        let mut link = vec![(Link::Up, 0u64); n];
        let mut busy = 0;
        for k in 0..20_000u64 {
            let now = k * MS;
            for i in 0..n {
                while flight[i].front().is_some_and(|f| f.0 <= k) {
                    newest[i] = flight[i].pop_front().unwrap().1;
                    arrived_at[i] = k;
                }
                // The link: forward on change or every 10, lapse to 0.
                let g = if k.saturating_sub(arrived_at[i]) > lapse_steps {
                    Grant::default()
                } else {
                    newest[i]
                };
                let (f, since) = &mut forwarded[i];
                *since += 1;
                if g.limit_m3s != f.limit_m3s || *since >= 10 {
                    *f = g;
                    *since = 0;
                }
                if rng.next() < 0.01 {
                    required[i] = rng.next() * 150.0;
                }
                if rng.next() < 0.002 {
                    own[i] = rng.next() * 150.0;
                }
                let (state, until) = &mut link[i];
                if *state == Link::Up && rng.next() < 0.0005 {
                    *state = if rng.next() < 0.5 {
                        Link::ReportsLost
                    } else {
                        Link::Down
                    };
                    *until = k + 10 + (rng.next() * 60.0) as u64;
                } else if *state != Link::Up && k >= *until {
                    *state = Link::Up;
                }
            }
            let in_force: Vec<f64> = (0..n)
                .map(|i| own[i].min(forwarded[i].0.limit_m3s))
                .collect();
            let total: f64 = in_force.iter().sum();
            assert!(
                total <= supply + 1e-9,
                "seed {seed} step {k}: in force {in_force:?} sum {total}"
            );
            if total > 0.9 * supply {
                busy += 1;
            }
            for i in 0..n {
                if link[i].0 == Link::Up {
                    report(&mut a, i, now, required[i], forwarded[i].0.seq);
                }
            }
            let grants = a.step(now).to_vec();
            assert!(a.committed_m3s() <= supply + 1e-9, "seed {seed} step {k}");
            for i in 0..n {
                if link[i].0 == Link::Down {
                    continue;
                }
                let delay = (rng.next() * 6.0) as u64;
                let at = (k + delay).max(flight[i].back().map_or(0, |f| f.0));
                flight[i].push_back((at, grants[i]));
            }
        }
        // Not vacuous: the supply was mostly in use.
        assert!(busy > 5_000, "seed {seed}: {busy}");
    }
}
