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

/// `true` when a supervisor is watched and is gone: no longer this process's
/// parent, or dying. The second check matters because the kernel signals
/// (and reparents) the children when the *thread* that started them exits:
/// while the rest of a multi-threaded launcher is still being torn down,
/// `getppid()` still names it, but its main thread is already a zombie.
pub fn supervisor_lost() -> bool {
    let pid = SUPERVISOR.load(Ordering::Relaxed);
    // SAFETY: getppid cannot fail.
    pid != 0 && (unsafe { libc::getppid() } != pid || !running(pid))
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
