//! The in-process hand-off of the threads deployment: a futex doorbell per
//! topic, rung by the topic's [`Sender`](crate::Sender)s and waited on by
//! its [`Receiver`](crate::Receiver)s of the same process, in place of the
//! iceoryx2 event; and one alarm thread that keeps the receivers' deadlines.
//!
//! The message itself still goes through iceoryx2's shared memory, so the
//! recorder, the Zenoh bridge and any extra stage process read it as in
//! every deployment. Only the wake-up changes:
//!
//! - An iceoryx2 event is a Unix datagram per listener: a `sendto` on the
//!   writer's side, a `ppoll` and a `recvfrom` on the reader's. A doorbell
//!   is an atomic increment and, only when a reader sleeps, one `futex`
//!   wake.
//! - A reader that sleeps with a deadline arms a kernel timer, and the
//!   message that wakes it cancels that timer. On these VMs each costs a
//!   trap to the hypervisor: about 8 µs a hop, measured (docs/benchmarks.md).
//!   With the [`Alarm`] started, a reader instead writes its deadline into
//!   its doorbell and sleeps without a timer. The alarm thread sleeps until
//!   the earliest deadline of all doorbells and rings the doorbells whose
//!   deadlines have passed. It wakes about once a period, in the middle of
//!   it, off the chain's path.
//!
//! Nothing allocates or locks after the ports are made. The registry's lock
//! is taken only then.
//!
//! A doorbell is an event count: a reader reads the count, looks for a
//! sample, and sleeps only while the count is still what it read. A message
//! published between its look and its sleep therefore wakes it at once.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use flowbound_sys::clock::monotonic_ns;

use crate::IpcError;

/// No deadline.
const NEVER: u64 = u64::MAX;

/// One topic's doorbell in this process.
#[derive(Debug)]
pub struct Doorbell {
    /// Rings so far (wrapping): what a sleeping reader waits to change.
    rings: AtomicU32,
    /// Readers in (or about to enter) `futex` wait: a ring with none skips
    /// the system call.
    sleepers: AtomicU32,
    /// The earliest deadline of its sleepers, CLOCK_MONOTONIC ns ([`NEVER`]:
    /// none): the alarm rings it then.
    deadline_ns: AtomicU64,
}

impl Doorbell {
    const fn new() -> Self {
        Doorbell {
            rings: AtomicU32::new(0),
            sleepers: AtomicU32::new(0),
            deadline_ns: AtomicU64::new(NEVER),
        }
    }

    /// The rings so far: read it before looking for a sample, and pass it to
    /// [`Doorbell::sleep_until`].
    pub fn rings(&self) -> u32 {
        self.rings.load(Ordering::SeqCst)
    }

    /// Wakes every reader sleeping on it. No allocation; a system call only
    /// if one sleeps.
    pub fn ring(&self) {
        self.rings.fetch_add(1, Ordering::SeqCst);
        if self.sleepers.load(Ordering::SeqCst) > 0 {
            futex_wake(&self.rings);
        }
    }

    /// Sleeps while the rings are still `seen`, until `deadline` at the
    /// latest (`None`: until a ring). Returns on a ring, at the deadline and
    /// spuriously: the caller looks for its sample again. A signal returns
    /// [`IpcError::Interrupted`], as `ppoll` does for an iceoryx2 event.
    ///
    /// With the [`Alarm`] running, no kernel timer is armed (see the module
    /// documentation); without it, the futex wait has a timeout.
    pub fn sleep_until(&self, seen: u32, deadline: Option<Instant>) -> Result<(), IpcError> {
        self.sleepers.fetch_add(1, Ordering::SeqCst);
        let result = match (deadline, Alarm::running()) {
            (None, _) => futex_wait(&self.rings, seen, None),
            (Some(d), false) => {
                let timeout = d.saturating_duration_since(Instant::now());
                futex_wait(&self.rings, seen, Some(timeout))
            }
            (Some(d), true) => {
                let now = Instant::now();
                let at_ns = monotonic_ns()
                    .saturating_add(d.saturating_duration_since(now).as_nanos() as u64);
                self.deadline_ns.fetch_min(at_ns, Ordering::SeqCst);
                ALARM.wants(at_ns);
                let r = futex_wait(&self.rings, seen, None);
                // The only sleeper takes its deadline back; with others, a
                // stale one costs at most one spurious ring.
                if self.sleepers.load(Ordering::SeqCst) == 1
                    && self
                        .deadline_ns
                        .compare_exchange(at_ns, NEVER, Ordering::SeqCst, Ordering::SeqCst)
                        .is_ok()
                    && self.sleepers.load(Ordering::SeqCst) > 1
                {
                    // Another came meanwhile and may have found this
                    // deadline no later than its own (its `fetch_min` a
                    // no-op): put it back, at worst waking it early once.
                    self.deadline_ns.fetch_min(at_ns, Ordering::SeqCst);
                    ALARM.wants(at_ns);
                }
                r
            }
        };
        self.sleepers.fetch_sub(1, Ordering::SeqCst);
        result
    }
}

/// `FUTEX_WAIT` on `word` while it holds `seen`, at most `timeout`.
fn futex_wait(word: &AtomicU32, seen: u32, timeout: Option<Duration>) -> Result<(), IpcError> {
    let ts = timeout.map(crate::timespec);
    let ts_ptr = ts
        .as_ref()
        .map_or(std::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: the address is a live, aligned u32; `ts_ptr` is null or
    // points to a live timespec (relative, CLOCK_MONOTONIC).
    let rc = unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT | libc::FUTEX_PRIVATE_FLAG,
            seen,
            ts_ptr,
        )
    };
    if rc == 0 {
        return Ok(());
    }
    match std::io::Error::last_os_error().raw_os_error() {
        Some(libc::EAGAIN) | Some(libc::ETIMEDOUT) => Ok(()),
        Some(libc::EINTR) => Err(IpcError::Interrupted),
        code => Err(IpcError::Wait(format!(
            "futex wait: {}",
            std::io::Error::from_raw_os_error(code.unwrap_or(0))
        ))),
    }
}

/// `FUTEX_WAKE` of every waiter on `word`.
fn futex_wake(word: &AtomicU32) {
    // SAFETY: the address is a live, aligned u32 for the call.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE | libc::FUTEX_PRIVATE_FLAG,
            i32::MAX,
        );
    }
}

/// Most doorbells one process makes. Each lives as long as the process (a
/// run has about twenty; a test process with many runs, a few hundred).
pub const MAX_DOORBELLS: usize = 4096;

type Registry = Mutex<HashMap<(String, &'static str), &'static Doorbell>>;

/// The doorbell of `service` in the run of `prefix`, shared by every port
/// of it in this process. Takes a lock and may allocate: port creation only.
pub fn doorbell(prefix: &str, service: &'static str) -> Result<&'static Doorbell, IpcError> {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    let registry = REGISTRY.get_or_init(Default::default);
    // A thread that panicked while holding it left the map whole.
    let mut map = registry.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(bell) = map.get(&(prefix.to_string(), service)) {
        return Ok(bell);
    }
    let slot = ALARM.count.load(Ordering::SeqCst);
    if slot == MAX_DOORBELLS {
        return Err(IpcError::PortCreation {
            service,
            port: "doorbell",
            detail: format!("more than {MAX_DOORBELLS} in-process topics in one process"),
        });
    }
    let bell: &'static Doorbell = Box::leak(Box::new(Doorbell::new()));
    ALARM.bells[slot].store(bell as *const Doorbell as *mut Doorbell, Ordering::SeqCst);
    ALARM.count.store(slot + 1, Ordering::SeqCst);
    map.insert((prefix.to_string(), service), bell);
    Ok(bell)
}

/// The process's alarm thread: rings each doorbell at the earliest deadline
/// of its sleepers, so they sleep without a kernel timer. Started once, by
/// the threads deployment ([`Alarm::start`]); until then a doorbell's
/// sleepers use futex timeouts.
pub struct Alarm {
    /// Every doorbell made (append-only; a slot is written once, under the
    /// registry's lock, before `count` covers it).
    bells: [AtomicPtr<Doorbell>; MAX_DOORBELLS],
    count: AtomicUsize,
    /// The deadline the alarm thread sleeps to, ns.
    next_ns: AtomicU64,
    /// Bumped to wake the alarm thread for an earlier deadline.
    epoch: AtomicU32,
    started: AtomicBool,
}

static ALARM: Alarm = Alarm {
    bells: [const { AtomicPtr::new(std::ptr::null_mut()) }; MAX_DOORBELLS],
    count: AtomicUsize::new(0),
    next_ns: AtomicU64::new(NEVER),
    epoch: AtomicU32::new(0),
    started: AtomicBool::new(false),
};

/// Longest the alarm thread sleeps without looking (a deadline it missed
/// would be a bug; this bounds what it could cost).
const ALARM_IDLE: Duration = Duration::from_millis(50);

impl Alarm {
    /// Starts the alarm thread, once per process: `setup` runs first on it
    /// (its real-time priority and CPU: it should outrank the stages whose
    /// deadlines it keeps). Later calls do nothing. Returns whether this
    /// call started it.
    pub fn start(setup: impl FnOnce() + Send + 'static) -> Result<bool, IpcError> {
        if ALARM.started.swap(true, Ordering::SeqCst) {
            return Ok(false);
        }
        let (ready, is_ready) = std::sync::mpsc::channel::<()>();
        let spawned = std::thread::Builder::new()
            .name("fb-alarm".into())
            .spawn(move || {
                setup();
                let _ = ready.send(());
                ALARM.run()
            });
        let failed = |why: String| {
            ALARM.started.store(false, Ordering::SeqCst);
            Err(IpcError::Wait(format!(
                "cannot start the alarm thread: {why}"
            )))
        };
        if let Err(e) = spawned {
            return failed(e.to_string());
        }
        // Sleepers rely on it from the first deadline they hand it. A
        // `setup` that panicked drops the sender: an error, not a hang.
        if is_ready.recv().is_err() {
            return failed("its set-up panicked".into());
        }
        RUNNING.store(true, Ordering::SeqCst);
        Ok(true)
    }

    /// Whether sleepers hand their deadlines to the alarm thread.
    pub fn running() -> bool {
        RUNNING.load(Ordering::Relaxed)
    }

    /// A sleeper's deadline: wakes the alarm thread if it sleeps past it.
    fn wants(&self, at_ns: u64) {
        // With the scan's store of `next_ns` and re-read of the deadlines,
        // at least one side sees the other's write (both sequentially
        // consistent): no deadline is missed.
        if at_ns < self.next_ns.load(Ordering::SeqCst) {
            self.next_ns.fetch_min(at_ns, Ordering::SeqCst);
            self.epoch.fetch_add(1, Ordering::SeqCst);
            futex_wake(&self.epoch);
        }
    }

    /// Rings the doorbells whose deadlines have passed; returns the
    /// earliest deadline still ahead.
    fn scan(&self, now_ns: u64) -> u64 {
        let mut next = NEVER;
        for slot in &self.bells[..self.count.load(Ordering::SeqCst)] {
            // SAFETY: written once with a leaked, never-freed doorbell
            // before `count` covered it.
            let bell = unsafe { &*slot.load(Ordering::SeqCst) };
            let at = bell.deadline_ns.load(Ordering::SeqCst);
            if at <= now_ns {
                let _ = bell.deadline_ns.compare_exchange(
                    at,
                    NEVER,
                    Ordering::SeqCst,
                    Ordering::SeqCst,
                );
                bell.ring();
            } else {
                next = next.min(at);
            }
        }
        next
    }

    fn run(&self) -> ! {
        loop {
            let epoch = self.epoch.load(Ordering::SeqCst);
            let mut next = self.scan(monotonic_ns());
            self.next_ns.store(next, Ordering::SeqCst);
            // A deadline written during the scan is seen here, or its
            // sleeper saw `next_ns` and bumped the epoch.
            next = next.min(self.scan(monotonic_ns()));
            self.next_ns.store(next, Ordering::SeqCst);
            let now = monotonic_ns();
            if next <= now {
                continue;
            }
            let sleep = Duration::from_nanos(next - now).min(ALARM_IDLE);
            let _ = futex_wait(&self.epoch, epoch, Some(sleep));
        }
    }
}

static RUNNING: AtomicBool = AtomicBool::new(false);
