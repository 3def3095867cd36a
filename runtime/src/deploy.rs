//! The thread-per-stage deployment, for any chain: each stage's loop on a
//! thread of its own, with its own iceoryx2 node and the very ports and
//! loops a stage process has ([`crate::runner::run_stage`],
//! [`crate::runner::run_clock`]). The clock starts once every other stage
//! is ready; the first thread to end on its own stops the rest.
//!
//! The lockstep deployment is [`crate::lockstep::run_lockstep`]; the
//! process-per-stage deployment is each stage's `main` under a
//! [`crate::supervise`] supervisor.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::runner::{StageError, StageReport, ready_path};
use crate::signals::StopToken;

/// A stage's loop, ready to run on a thread of its own.
pub struct ThreadStage {
    /// The stage's name in this run (its thread, its ready marker).
    pub name: String,
    /// The loop, to the stop request or an error.
    pub run: Box<dyn FnOnce() -> Result<StageReport, StageError> + Send>,
}

impl ThreadStage {
    /// The stage `name` running `run`.
    pub fn new(
        name: &str,
        run: impl FnOnce() -> Result<StageReport, StageError> + Send + 'static,
    ) -> Self {
        ThreadStage {
            name: name.to_string(),
            run: Box::new(run),
        }
    }
}

/// How long a stage may take to open its ports.
pub const READY_TIMEOUT: Duration = Duration::from_secs(20);

/// Runs `stages` on threads, then, once each has marked itself ready in
/// `out`, `clock`; until `stop` is requested or a thread ends on its own
/// (an error, a panic), which stops the others and is returned as an error
/// (a stage process would have exited non-zero).
pub fn run_threads(
    out: &Path,
    stages: Vec<ThreadStage>,
    clock: ThreadStage,
    stop: StopToken,
) -> Result<(), StageError> {
    type Handle = std::thread::JoinHandle<Result<StageReport, StageError>>;
    let spawn = |s: ThreadStage| -> Result<(String, Handle), StageError> {
        let handle = std::thread::Builder::new()
            .name(format!("fb-{}", s.name))
            .spawn(s.run)
            .map_err(|e| StageError::Setup(format!("cannot start the {} thread: {e}", s.name)))?;
        Ok((s.name, handle))
    };
    let names: Vec<String> = stages.iter().map(|s| s.name.clone()).collect();
    let mut handles = Vec::new();
    for s in stages {
        handles.push(spawn(s)?);
    }
    // Downstream ready before the clock, as the launcher does for processes.
    for name in &names {
        let ended = || {
            handles
                .iter()
                .any(|(_, h): &(String, Handle)| h.is_finished())
        };
        if let Err(e) = wait_ready(out, name, READY_TIMEOUT, &stop, ended) {
            stop.request();
            if matches!(e, NotReady::TimedOut) {
                return Err(StageError::Setup(format!("stage {name} did not get ready")));
            }
            break;
        }
    }
    if !stop.is_requested() {
        handles.push(spawn(clock)?);
    }
    // Supervise the threads: the first to end on its own stops the others.
    let mut failure: Option<String> = None;
    while !stop.is_requested() {
        if let Some((name, _)) = handles.iter().find(|(_, h)| h.is_finished()) {
            failure = Some(format!("the {name} thread ended on its own"));
            stop.request();
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    for (name, h) in handles {
        match h.join() {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => {
                failure.get_or_insert(format!("stage {name}: {e}"));
            }
            Err(_) => {
                failure.get_or_insert(format!("stage {name} panicked"));
            }
        }
    }
    match failure {
        Some(f) => Err(StageError::Setup(f)),
        None => Ok(()),
    }
}

/// Why a stage did not get ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotReady {
    /// Not within the timeout.
    TimedOut,
    /// The stage ended first.
    Ended,
    /// The stop was requested meanwhile.
    Stopped,
}

/// Waits until stage `name` marked itself ready in the run folder `out`,
/// at most `timeout`; `ended` says whether the stage has ended meanwhile
/// (its thread finished, its process exited). Polls every 2 ms: start-up
/// only, never in a loop.
pub fn wait_ready(
    out: &Path,
    name: &str,
    timeout: Duration,
    stop: &StopToken,
    mut ended: impl FnMut() -> bool,
) -> Result<(), NotReady> {
    let start = Instant::now();
    let marker = ready_path(out, name);
    while !marker.exists() {
        if ended() {
            return Err(NotReady::Ended);
        }
        if stop.is_requested() {
            return Err(NotReady::Stopped);
        }
        if start.elapsed() > timeout {
            return Err(NotReady::TimedOut);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}
