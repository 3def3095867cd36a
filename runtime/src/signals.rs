//! SIGINT/SIGTERM handling for the stack's processes: the handler only sets a
//! flag; loops poll [`stop_requested`] and shut down cleanly.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    SIGNAL.store(sig, Ordering::SeqCst);
    STOP.store(true, Ordering::SeqCst);
}

/// Installs the handler for SIGINT and SIGTERM (without SA_RESTART, so a
/// blocking wait returns early with EINTR).
pub fn install() {
    // SAFETY: the handler is async-signal-safe (two atomic stores).
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = 0;
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &action, std::ptr::null_mut());
    }
}

/// Whether a stop signal arrived (or [`request_stop`] was called).
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// Asks the loops of this process to stop.
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}

/// The last signal received, 0 if none.
pub fn last_signal() -> i32 {
    SIGNAL.load(Ordering::Relaxed)
}

static SUPERVISOR: AtomicI32 = AtomicI32::new(0);

/// Stop this process when its supervisor (the launcher, process `pid`) dies,
/// however it dies — SIGKILL included: the kernel sends this process SIGTERM
/// the moment its parent exits (`PR_SET_PDEATHSIG`), which runs the normal
/// clean stop (safe outputs, reports). If the supervisor is already gone
/// when this is called, the stop is requested at once.
pub fn watch_supervisor(pid: u32) {
    SUPERVISOR.store(pid as i32, Ordering::SeqCst);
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
    if supervisor_lost() {
        request_stop();
    }
}

/// `true` when a supervisor is watched and is no longer this process's parent.
pub fn supervisor_lost() -> bool {
    let pid = SUPERVISOR.load(Ordering::Relaxed);
    // SAFETY: getppid cannot fail.
    pid != 0 && unsafe { libc::getppid() } != pid
}
