//! Stopping: one [`StopToken`] is handed to every loop of a process (or of
//! a run's threads), which polls it and shuts down cleanly. The process's
//! token is set by SIGINT/SIGTERM once [`install`] ran (the handler only
//! stores to atomics) and by the supervisor's death
//! ([`StopToken::watch_supervisor`]); [`StopToken::new`] makes one that
//! only [`StopToken::request`] sets, for a run inside a larger program or a
//! test. Nothing below reads a global: whoever runs a loop passes the token.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// What a token points at: static, so the signal handler can reach it.
#[derive(Debug)]
struct StopState {
    stop: AtomicBool,
    signal: AtomicI32,
    supervisor: AtomicI32,
}

impl StopState {
    const fn new() -> Self {
        StopState {
            stop: AtomicBool::new(false),
            signal: AtomicI32::new(0),
            supervisor: AtomicI32::new(0),
        }
    }
}

/// The process's state, the one the signal handler sets.
static PROCESS: StopState = StopState::new();

extern "C" fn on_signal(sig: libc::c_int) {
    PROCESS.signal.store(sig, Ordering::SeqCst);
    PROCESS.stop.store(true, Ordering::SeqCst);
}

/// A stop request shared by the loops it is handed to. `Copy` (a reference
/// to static atomics) and async-signal-safe to set.
#[derive(Debug, Clone, Copy)]
pub struct StopToken(&'static StopState);

impl StopToken {
    /// The process's token: set by SIGINT/SIGTERM (after [`install`]) and by
    /// the death of a watched supervisor.
    pub fn process() -> StopToken {
        StopToken(&PROCESS)
    }

    /// A token of its own, set only by [`StopToken::request`] (its state is
    /// leaked: a handful per process).
    #[allow(clippy::new_without_default)]
    pub fn new() -> StopToken {
        StopToken(Box::leak(Box::new(StopState::new())))
    }

    /// Whether a stop was requested (a signal, [`StopToken::request`], or the
    /// supervisor's death).
    pub fn is_requested(&self) -> bool {
        self.0.stop.load(Ordering::Relaxed)
    }

    /// Asks every loop holding this token to stop.
    pub fn request(&self) {
        self.0.stop.store(true, Ordering::SeqCst);
    }

    /// The last signal that set it, 0 if none.
    pub fn signal(&self) -> i32 {
        self.0.signal.load(Ordering::Relaxed)
    }

    /// Stop when this process's supervisor (the launcher, process `pid`)
    /// dies, however it dies — SIGKILL included: the kernel sends this
    /// process SIGTERM the moment its parent exits (`PR_SET_PDEATHSIG`),
    /// which runs the normal clean stop (safe outputs, reports) through the
    /// process's token — so call it on that one ([`StopToken::process`]).
    /// If the supervisor is already gone when this is called, the stop is
    /// requested at once.
    pub fn watch_supervisor(&self, pid: u32) {
        self.0.supervisor.store(pid as i32, Ordering::SeqCst);
        // SAFETY: prctl with integer arguments.
        unsafe {
            libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGTERM as libc::c_ulong,
                0,
                0,
                0,
            )
        };
        // The parent may have died before the prctl took effect.
        if self.supervisor_lost() {
            self.request();
        }
    }

    /// `true` when a supervisor is watched and is gone: no longer this
    /// process's parent, or dying. The second check matters because the
    /// kernel signals (and reparents) the children when the *thread* that
    /// started them exits: while the rest of a multi-threaded launcher is
    /// still being torn down, `getppid()` still names it, but its main
    /// thread is already a zombie.
    pub fn supervisor_lost(&self) -> bool {
        let pid = self.0.supervisor.load(Ordering::Relaxed);
        // SAFETY: getppid cannot fail.
        pid != 0 && (unsafe { libc::getppid() } != pid || !running(pid))
    }
}

/// Installs the handler for SIGINT and SIGTERM (without SA_RESTART, so a
/// blocking wait returns early with EINTR) and returns the process's token.
pub fn install() -> StopToken {
    // SAFETY: the handler is async-signal-safe (two atomic stores).
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = 0;
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &action, std::ptr::null_mut());
    }
    StopToken::process()
}

/// Whether process `pid` exists and its main thread is not a zombie.
fn running(pid: i32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // `pid (comm) state …`: the state follows the last ')'.
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next());
    !matches!(state, Some('Z' | 'X' | 'x') | None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_of_its_own_is_set_by_request_only() {
        let a = StopToken::new();
        let b = StopToken::new();
        assert!(!a.is_requested() && !b.is_requested());
        let copy = a;
        copy.request();
        assert!(a.is_requested() && !b.is_requested());
        assert_eq!(a.signal(), 0);
        assert!(!a.supervisor_lost(), "no supervisor watched");
    }

    #[test]
    fn a_live_process_is_running_a_reaped_one_is_not() {
        assert!(running(std::process::id() as i32));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id() as i32;
        // Exited but not reaped: a zombie.
        std::thread::sleep(std::time::Duration::from_millis(100));
        assert!(!running(pid), "a zombie is not running");
        child.wait().unwrap();
        assert!(!running(pid));
    }
}
