//! The in-process hand-off (`flowbound_ipc::handoff`): doorbells rung by
//! senders of the same process and the alarm thread that keeps their
//! sleepers' deadlines, without a kernel timer per wait.

use std::time::{Duration, Instant};

use crate::common::TestPrefix;
use flowbound_ipc::handoff::{Alarm, Doorbell, doorbell};
use flowbound_ipc::{IpcNode, Waitable, wait_any};
use flowbound_messages::{Header, JointState};

/// Sleeps on `bell` until rung or `deadline`, as a receiver does; returns
/// how long it slept.
fn sleep_once(bell: &Doorbell, deadline: Option<Instant>) -> Duration {
    let start = Instant::now();
    let seen = bell.rings();
    while bell.rings() == seen && deadline.is_none_or(|d| Instant::now() < d) {
        bell.sleep_until(seen, deadline).unwrap();
    }
    start.elapsed()
}

fn rings_after(bell: &'static Doorbell, after: Duration) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        std::thread::sleep(after);
        bell.ring();
    })
}

/// Both ways of keeping a deadline: the futex timeout before the alarm
/// starts, the alarm's ring after (once per process, so one test).
#[test]
fn a_ring_wakes_a_sleeper_and_a_deadline_ends_its_sleep_with_and_without_the_alarm() {
    let bell = doorbell("handoff-test", "/t/a").unwrap();
    let check = |bell: &'static Doorbell| {
        for ms in [20, 5, 30] {
            let slept = sleep_once(bell, Some(Instant::now() + Duration::from_millis(ms)));
            assert!(slept >= Duration::from_millis(ms), "{slept:?}");
            assert!(
                slept < Duration::from_secs(5),
                "the deadline ended it: {slept:?}"
            );
        }
        let ringer = rings_after(bell, Duration::from_millis(20));
        let slept = sleep_once(bell, Some(Instant::now() + Duration::from_secs(10)));
        assert!(
            slept < Duration::from_secs(5),
            "woken by the ring: {slept:?}"
        );
        ringer.join().unwrap();
    };
    if !Alarm::running() {
        check(bell);
    }
    Alarm::start(|| {}).unwrap();
    assert!(Alarm::running());
    assert!(!Alarm::start(|| {}).unwrap(), "started once per process");
    check(bell);
    // Sleepers on several doorbells at once, each woken at its own deadline.
    let sleepers: Vec<_> = [40u64, 10, 25]
        .into_iter()
        .enumerate()
        .map(|(k, ms)| {
            let bell = doorbell("handoff-test", ["/t/x", "/t/y", "/t/z"][k]).unwrap();
            std::thread::spawn(move || {
                let slept = sleep_once(bell, Some(Instant::now() + Duration::from_millis(ms)));
                (ms, slept)
            })
        })
        .collect();
    for s in sleepers {
        let (ms, slept) = s.join().unwrap();
        assert!(slept >= Duration::from_millis(ms), "{ms} ms: {slept:?}");
        assert!(slept < Duration::from_secs(5), "{ms} ms: {slept:?}");
    }
}

/// Two sleepers on one doorbell: the first, rung, leaves as the second
/// (with the later deadline) comes. The second still wakes at its own
/// deadline. (The race `Doorbell::sleep_until` closes — the first taking
/// back a deadline the second relied on — is a few instructions wide: these
/// rounds check the behaviour and only rarely meet that window.)
#[test]
fn two_sleepers_on_one_doorbell_each_wake_at_their_deadline() {
    Alarm::start(|| {}).unwrap();
    for round in 0..100u64 {
        let bell = doorbell("handoff-test-two", ["/t/p", "/t/q"][round as usize % 2]).unwrap();
        let rung = bell.rings();
        let late = std::thread::spawn(move || {
            // Comes the moment the first sleeper is rung.
            while bell.rings() == rung {
                std::hint::spin_loop();
            }
            // As a receiver with nothing to take: asleep to its deadline,
            // whatever rings (a stale deadline may ring it early once).
            let start = Instant::now();
            let deadline = start + Duration::from_millis(3);
            while Instant::now() < deadline {
                bell.sleep_until(bell.rings(), Some(deadline)).unwrap();
            }
            start.elapsed()
        });
        // Unsticks a lost deadline, so that the test fails rather than hangs.
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let unstick = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let start = Instant::now();
                while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                    if start.elapsed() > Duration::from_secs(2) {
                        bell.ring();
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            })
        };
        let ringer = rings_after(bell, Duration::from_micros(300 + 13 * round));
        sleep_once(bell, Some(Instant::now() + Duration::from_millis(2)));
        ringer.join().unwrap();
        let slept = late.join().unwrap();
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        unstick.join().unwrap();
        assert!(
            slept < Duration::from_secs(1),
            "round {round}: the second sleeper's deadline was lost ({slept:?})"
        );
    }
}

#[test]
fn a_ring_before_the_sleep_is_not_lost() {
    let bell = doorbell("handoff-test", "/t/b").unwrap();
    let seen = bell.rings();
    bell.ring();
    let start = Instant::now();
    // The count moved since `seen`: the kernel returns at once.
    bell.sleep_until(seen, Some(Instant::now() + Duration::from_secs(10)))
        .unwrap();
    assert!(start.elapsed() < Duration::from_secs(5));
}

#[test]
fn one_doorbell_per_run_and_topic() {
    let a = doorbell("handoff-test-1", "/t/c").unwrap();
    assert!(std::ptr::eq(a, doorbell("handoff-test-1", "/t/c").unwrap()));
    assert!(!std::ptr::eq(
        a,
        doorbell("handoff-test-2", "/t/c").unwrap()
    ));
    assert!(!std::ptr::eq(
        a,
        doorbell("handoff-test-1", "/t/d").unwrap()
    ));
}

/// An in-process receiver on one thread is woken by an in-process sender on
/// another, every message in order; without one it returns at its deadline;
/// it has no event descriptor, so `wait_any` refuses it.
#[test]
fn an_in_process_receiver_is_woken_by_a_sender_of_its_process() {
    let prefix = TestPrefix::new("handoff");
    {
        let config = prefix.config.clone();
        let node = IpcNode::in_process(&config, "rx").unwrap();
        assert!(node.is_in_process());
        let mut rx = node.receiver::<JointState>().unwrap();
        assert_eq!(rx.event_fd(), -1);
        assert!(wait_any(&[&rx as &dyn Waitable], Duration::from_millis(1)).is_err());
        let start = Instant::now();
        assert_eq!(rx.wait(Duration::from_millis(20)).unwrap(), None);
        assert!(start.elapsed() >= Duration::from_millis(20));
        let sender = std::thread::spawn(move || {
            let node = IpcNode::in_process(&config, "tx").unwrap();
            let mut tx = node.sender::<JointState>().unwrap();
            for seq in 1..=50 {
                // Paced, so the receiver sleeps between messages.
                std::thread::sleep(Duration::from_millis(2));
                let msg = JointState {
                    header: Header {
                        seq,
                        ..Header::default()
                    },
                    ..JointState::default()
                };
                tx.send(&msg).unwrap();
            }
        });
        let mut seqs = Vec::new();
        while seqs.len() < 50 {
            let m = rx
                .wait_one(Duration::from_secs(10))
                .unwrap()
                .expect("woken");
            seqs.push(m.header.seq);
        }
        sender.join().unwrap();
        assert_eq!(seqs, (1..=50).collect::<Vec<_>>());
    }
    prefix.finish();
}
