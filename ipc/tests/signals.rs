//! Signals: iceoryx2 installs no handler of its own (nodes are built with
//! signal handling disabled), and a signal that interrupts a wait surfaces as
//! `IpcError::Interrupted`. Also: a wait does not spin.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::common::TestPrefix;
use flowbound_ipc::{IpcError, IpcNode};
use flowbound_messages::{SensorFrame, ValveCommand};

fn handler_of(signal: libc::c_int) -> libc::sighandler_t {
    // SAFETY: querying only (null new action).
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        assert_eq!(libc::sigaction(signal, std::ptr::null(), &mut old), 0);
        old.sa_sigaction
    }
}

fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

static GOT_USR1: AtomicBool = AtomicBool::new(false);

extern "C" fn on_usr1(_: libc::c_int) {
    GOT_USR1.store(true, Ordering::SeqCst);
}

#[test]
fn no_handlers_installed_and_signals_interrupt_wait() {
    let prefix = TestPrefix::new("sig");
    // What the test process inherited (a shell may start it with SIGINT
    // ignored): iceoryx2 must leave it as it is.
    let (int_before, term_before) = (handler_of(libc::SIGINT), handler_of(libc::SIGTERM));
    {
        let node = IpcNode::new(&prefix.config, "signals").unwrap();
        let mut tx = node.sender::<SensorFrame>().unwrap();
        let mut rx = node.receiver::<SensorFrame>().unwrap();
        tx.send(&SensorFrame::default()).unwrap();
        assert!(rx.wait(Duration::from_millis(10)).unwrap().is_some());
        assert_eq!(rx.wait(Duration::from_micros(100)).unwrap(), None);
        node.node().wait(Duration::from_micros(10)).unwrap();
        assert_eq!(handler_of(libc::SIGINT), int_before, "SIGINT handler");
        assert_eq!(handler_of(libc::SIGTERM), term_before, "SIGTERM handler");

        // Our own handler, without SA_RESTART: the wait returns Interrupted.
        // SAFETY: installing a handler that only stores to an atomic.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_usr1 as extern "C" fn(libc::c_int) as libc::sighandler_t;
            libc::sigemptyset(&mut action.sa_mask);
            assert_eq!(
                libc::sigaction(libc::SIGUSR1, &action, std::ptr::null_mut()),
                0
            );
        }
        // SAFETY: pthread_self of this thread, used from the helper thread
        // while this thread is alive (it joins the helper below).
        let me = unsafe { libc::pthread_self() } as usize;
        let killer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(30));
            // SAFETY: the target thread is blocked in wait() below.
            unsafe { libc::pthread_kill(me as libc::pthread_t, libc::SIGUSR1) };
        });
        let t0 = Instant::now();
        let result = rx.wait(Duration::from_secs(5));
        killer.join().unwrap();
        assert!(
            matches!(result, Err(IpcError::Interrupted)),
            "got {result:?}"
        );
        assert!(result.unwrap_err().is_interrupted());
        assert!(GOT_USR1.load(Ordering::SeqCst));
        assert!(t0.elapsed() < Duration::from_secs(4));
        // The receiver still works afterwards.
        tx.send(&SensorFrame::default()).unwrap();
        assert!(rx.wait(Duration::from_millis(10)).unwrap().is_some());
    }
    prefix.finish();
}

#[test]
fn waiting_does_not_spin() {
    let prefix = TestPrefix::new("spin");
    {
        let node = IpcNode::new(&prefix.config, "spin").unwrap();
        let mut tx = node.sender::<ValveCommand>().unwrap();
        let mut rx = node.receiver::<ValveCommand>().unwrap();
        // Leave a notification pending whose sample is already taken, the
        // case that makes a careless loop wake forever.
        tx.send(&ValveCommand::default()).unwrap();
        assert!(rx.wait(Duration::from_millis(10)).unwrap().is_some());
        tx.send(&ValveCommand::default()).unwrap();
        let cpu0 = thread_cpu_time();
        let t0 = Instant::now();
        assert!(rx.wait(Duration::from_millis(10)).unwrap().is_some());
        assert_eq!(rx.wait(Duration::from_millis(100)).unwrap(), None);
        let wall = t0.elapsed();
        let cpu = thread_cpu_time() - cpu0;
        assert!(wall >= Duration::from_millis(100));
        assert!(
            cpu < Duration::from_millis(20),
            "used {cpu:?} CPU in {wall:?}"
        );
    }
    prefix.finish();
}

/// A receiver sees only what is published after it exists: no history is
/// kept (at 1 kHz the next message is at most a period away, and a stale
/// one from before a restart must never be acted on).
#[test]
fn late_receiver_sees_only_new_messages() {
    let prefix = TestPrefix::new("late");
    {
        let node = IpcNode::new(&prefix.config, "late").unwrap();
        let mut tx = node.sender::<SensorFrame>().unwrap();
        for seq in 1..=3 {
            let mut f = SensorFrame::default();
            f.header.seq = seq;
            tx.send(&f).unwrap();
        }
        let mut rx = node.receiver::<SensorFrame>().unwrap();
        assert_eq!(rx.wait(Duration::from_millis(10)).unwrap(), None);
        let mut f = SensorFrame::default();
        f.header.seq = 4;
        tx.send(&f).unwrap();
        let next = rx.wait(Duration::from_millis(10)).unwrap().unwrap();
        assert_eq!(next.header.seq, 4);
        assert_eq!(rx.received(), 1);
    }
    prefix.finish();
}
