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

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicIsize, AtomicUsize, Ordering};
use std::time::Duration;

use common::TestPrefix;
use flowbound_ipc::IpcNode;
use flowbound_messages::{Header, JointState};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static LARGEST: AtomicUsize = AtomicUsize::new(0);
static LIVE_BYTES: AtomicIsize = AtomicIsize::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn counting() -> bool {
    COUNTING.try_with(|c| c.get()).unwrap_or(false)
}

fn reset() {
    ALLOCATIONS.store(0, Ordering::Relaxed);
    LARGEST.store(0, Ordering::Relaxed);
    LIVE_BYTES.store(0, Ordering::Relaxed);
}

/// Runs `f` with counting on; returns (allocations, largest, live bytes).
fn measure<F: FnMut()>(mut f: F) -> (usize, usize, isize) {
    reset();
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    (
        ALLOCATIONS.load(Ordering::Relaxed),
        LARGEST.load(Ordering::Relaxed),
        LIVE_BYTES.load(Ordering::Relaxed),
    )
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
            LIVE_BYTES.fetch_add(layout.size() as isize, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if counting() {
            LIVE_BYTES.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        }
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            LARGEST.fetch_max(new_size, Ordering::Relaxed);
            LIVE_BYTES.fetch_add(
                new_size as isize - layout.size() as isize,
                Ordering::Relaxed,
            );
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const ROUNDS: u64 = 1000;

#[test]
fn hot_path_heap_use() {
    let prefix = TestPrefix::new("alloc");
    {
        let node = IpcNode::new(&prefix.config, "alloc").unwrap();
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
        let (allocs, _, _) = measure(|| {
            for seq in 11..11 + ROUNDS {
                msg.header.seq = seq;
                COUNTING.with(|c| c.set(false));
                tx.send(&msg).unwrap();
                COUNTING.with(|c| c.set(true));
                if let Some(m) = rx.wait(Duration::from_millis(100)).unwrap() {
                    assert_eq!(m.header.seq, seq);
                    got += 1;
                }
                assert_eq!(rx.latest().unwrap(), None);
                assert_eq!(rx.wait(Duration::from_micros(10)).unwrap(), None);
            }
        });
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
