//! Heap use of the hot path, measured with a counting global allocator that
//! counts only the test thread's allocations while counting is switched on.
//!
//! - `Receiver::latest` and `Receiver::wait` never allocate.
//! - `Sender::send` adds no allocation of its own. iceoryx2 0.10 itself makes
//!   exactly one small allocation per loan (an `Rc` holding the loaned
//!   sample's shared state, 48 bytes, `SampleMutUninit::new`) and frees it
//!   when the sample is sent; there is no loan path without it in 0.10. The
//!   test pins that down: at most one allocation of at most 64 bytes per
//!   send, and no growth of live heap bytes.

use std::time::Duration;

use crate::common::TestPrefix;
use flowbound_ipc::IpcNode;
use flowbound_messages::{Header, JointState};
use flowbound_sys::alloc::{reset_thread_largest, thread_heap};

/// Runs `f` on this thread; returns (allocations, largest, live bytes) of its span.
fn measure<F: FnMut()>(mut f: F) -> (usize, usize, isize) {
    reset_thread_largest();
    let before = thread_heap();
    f();
    let after = thread_heap();
    (
        (after.allocations - before.allocations) as usize,
        after.largest,
        (after.live_bytes - before.live_bytes) as isize,
    )
}

const ROUNDS: u64 = 1000;

#[test]
fn hot_path_heap_use() {
    heap_use(false);
}

/// The same on an in-process node (the threads deployment): the doorbell's
/// ring and sleep, with the alarm thread keeping the deadlines, allocate
/// nothing either.
#[test]
fn in_process_hot_path_heap_use() {
    flowbound_ipc::handoff::Alarm::start(|| {}).unwrap();
    heap_use(true);
}

fn heap_use(in_process: bool) {
    let prefix = TestPrefix::new("alloc");
    {
        let node = match in_process {
            true => IpcNode::in_process(&prefix.config, "alloc").unwrap(),
            false => IpcNode::new(&prefix.config, "alloc").unwrap(),
        };
        let mut tx = node.sender::<JointState>().unwrap();
        let mut rx = node.receiver::<JointState>().unwrap();
        let mut msg = JointState::default();
        // Warm-up: let both sides establish their connections.
        for seq in 1..=10 {
            msg.header = Header {
                seq,
                ..Header::default()
            };
            tx.send(&msg).unwrap();
            assert!(rx.wait(Duration::from_millis(100)).unwrap().is_some());
        }

        // Receive side: nothing at all.
        let mut got = 0;
        let mut allocs = 0;
        for seq in 11..11 + ROUNDS {
            msg.header.seq = seq;
            tx.send(&msg).unwrap();
            let (a, _, _) = measure(|| {
                if let Some(m) = rx.wait(Duration::from_millis(100)).unwrap() {
                    assert_eq!(m.header.seq, seq);
                    got += 1;
                }
                assert_eq!(rx.latest().unwrap(), None);
                assert_eq!(rx.wait(Duration::from_micros(10)).unwrap(), None);
            });
            allocs += a;
        }
        assert_eq!(got, ROUNDS);
        assert_eq!(allocs, 0, "heap allocations on the receive side");

        // Send side: at most iceoryx2's one small temporary per loan.
        let (allocs, largest, live) = measure(|| {
            for seq in 11 + ROUNDS..11 + 2 * ROUNDS {
                msg.header.seq = seq;
                tx.send(&msg).unwrap();
            }
        });
        assert!(
            allocs as u64 <= ROUNDS,
            "{allocs} allocations for {ROUNDS} sends"
        );
        assert!(largest <= 64, "largest allocation {largest} bytes");
        assert_eq!(live, 0, "live heap bytes grew by {live}");
        assert_eq!(rx.latest().unwrap().unwrap().header.seq, 10 + 2 * ROUNDS);
    }
    prefix.finish();
}
