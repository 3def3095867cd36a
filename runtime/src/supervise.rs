//! The process-per-stage deployment's supervisor, for any chain: start each
//! stage process with the supervisor's pid (so it stops safely should the
//! supervisor die), wait until it marked itself ready, notice when one
//! ends, and stop them all — SIGTERM, then SIGKILL after a grace period.
//!
//! What to start, in which order, and what a death means for the run is the
//! launcher's business; this module only keeps the processes.

use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::deploy::{NotReady, READY_TIMEOUT, wait_ready};
use crate::signals::StopToken;

/// How long a stopped process has between SIGTERM and SIGKILL.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// A started stage process.
#[derive(Debug)]
pub struct Supervised {
    /// Its name in messages ("stage ik was killed by signal 9").
    pub name: String,
    /// The ready markers it writes once its ports are open.
    pub ready: Vec<String>,
    /// The process.
    pub child: Child,
    /// How it ended, once it has.
    pub status: Option<ExitStatus>,
    /// A control stage: its death stops the run (an observer's, such as a
    /// bridge to the network, is reported and the loop goes on).
    pub control: bool,
}

impl Supervised {
    /// Starts `cmd` (stdin closed). Its command line should hold
    /// [`supervisor_args`], so that the stage watches this process and
    /// stops safely should it die.
    pub fn start(
        name: &str,
        mut cmd: Command,
        ready: Vec<String>,
        control: bool,
    ) -> std::io::Result<Self> {
        cmd.stdin(Stdio::null());
        Ok(Supervised {
            name: name.to_string(),
            ready,
            child: cmd.spawn()?,
            status: None,
            control,
        })
    }

    /// How it ended, if it has (polled, never blocks).
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none()
            && let Ok(Some(status)) = self.child.try_wait()
        {
            self.status = Some(status);
        }
        self.status
    }

    /// Waits until every ready marker of the process is in `out`; fails,
    /// saying why, if it ends first, takes longer than [`READY_TIMEOUT`] or
    /// `stop` is requested.
    pub fn wait_ready(&mut self, out: &Path, stop: &StopToken) -> Result<(), String> {
        for marker in self.ready.clone() {
            let mut ended = || self.poll().is_some();
            match wait_ready(out, &marker, READY_TIMEOUT, stop, &mut ended) {
                Ok(()) => {}
                Err(NotReady::Ended) => {
                    let status = self.status.expect("ended");
                    return Err(format!(
                        "stage {} {} before it was ready",
                        self.name,
                        describe(&status)
                    ));
                }
                Err(NotReady::TimedOut) => {
                    return Err(format!(
                        "stage {} did not get ready within {} s",
                        self.name,
                        READY_TIMEOUT.as_secs()
                    ));
                }
                Err(NotReady::Stopped) => return Err("interrupted while starting".into()),
            }
        }
        Ok(())
    }
}

/// `--supervisor <this pid>`: the stage-process option that makes it watch
/// this process ([`crate::signals::StopToken::watch_supervisor`]).
pub fn supervisor_args() -> [String; 2] {
    ["--supervisor".into(), std::process::id().to_string()]
}

/// How a process ended, for messages: "exited with code 1", "was killed by
/// signal 9 (SIGKILL)".
pub fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(sig)) => format!("was killed by signal {sig} ({})", signal_name(sig)),
        _ => "ended".into(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        _ => "signal",
    }
}

/// Stops every process still running: SIGTERM, then SIGKILL after
/// [`STOP_GRACE`]. The control stages first, then the rest, so an
/// observer's last status shows how the stages ended.
pub fn stop_all(procs: &mut [Supervised]) {
    stop_where(procs, |p| p.control);
    stop_where(procs, |p| !p.control);
}

fn stop_where(procs: &mut [Supervised], which: impl Fn(&Supervised) -> bool) {
    for p in procs.iter_mut().filter(|p| which(p)) {
        if p.poll().is_none() {
            // SAFETY: signalling our own child by pid.
            unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
        }
    }
    let start = Instant::now();
    for p in procs.iter_mut().filter(|p| which(p)) {
        while p.poll().is_none() {
            if start.elapsed() > STOP_GRACE {
                let _ = p.child.kill();
                p.status = p.child.wait().ok();
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}
