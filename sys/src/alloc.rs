//! A counting global allocator: binaries and tests install it so that a run
//! can prove that a loop does not allocate.
//!
//! Counts are kept per thread as well as per process: in the one-process
//! deployments (a thread per stage, or one lockstep thread) each stage must
//! be charged only with its own allocations, not with its neighbours'.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // `const` initialisation: the thread-local itself never allocates, so
    // touching it from inside the allocator cannot recurse.
    static THREAD_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static THREAD_LIVE_BYTES: Cell<i64> = const { Cell::new(0) };
    static THREAD_LARGEST: Cell<usize> = const { Cell::new(0) };
}

/// The system allocator, counting every allocation and reallocation.
pub struct CountingAlloc;

#[inline]
fn count(size: usize, freed: usize) {
    ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    // `try_with`: during thread teardown the slots may be gone; then the
    // process-wide count still has it.
    let _ = THREAD_ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    let _ = THREAD_LIVE_BYTES.try_with(|c| c.set(c.get() + size as i64 - freed as i64));
    let _ = THREAD_LARGEST.try_with(|c| c.set(c.get().max(size)));
}

#[inline]
fn uncount(size: usize) {
    let _ = THREAD_LIVE_BYTES.try_with(|c| c.set(c.get() - size as i64));
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size(), 0);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size(), 0);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        uncount(layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size, layout.size());
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations so far in this process (0 forever if [`CountingAlloc`] is not
/// the global allocator).
pub fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations so far by the calling thread (0 forever if [`CountingAlloc`]
/// is not the global allocator).
pub fn thread_allocations() -> u64 {
    THREAD_ALLOCATIONS.try_with(|c| c.get()).unwrap_or(0)
}

/// The calling thread's heap use, for tests that bound what a call allocates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ThreadHeap {
    /// Allocations and reallocations so far.
    pub allocations: u64,
    /// Bytes allocated minus bytes freed by this thread so far.
    pub live_bytes: i64,
    /// The largest single allocation since [`reset_thread_largest`].
    pub largest: usize,
}

/// The calling thread's heap use now.
pub fn thread_heap() -> ThreadHeap {
    ThreadHeap {
        allocations: thread_allocations(),
        live_bytes: THREAD_LIVE_BYTES.try_with(|c| c.get()).unwrap_or(0),
        largest: THREAD_LARGEST.try_with(|c| c.get()).unwrap_or(0),
    }
}

/// Starts a new span for [`ThreadHeap::largest`].
pub fn reset_thread_largest() {
    let _ = THREAD_LARGEST.try_with(|c| c.set(0));
}
