//! The iceoryx2 transport of the flowbound stack.
//!
//! Every topic of the control graph (see `flowbound_messages`) travels over
//! two iceoryx2 services that share the topic's name ([`Topic::SERVICE`]):
//!
//! - a **publish-subscribe** service that carries the fixed-size `#[repr(C)]`
//!   message zero-copy through shared memory, sized for latest-value use
//!   (small subscriber buffer, safe overflow: a slow reader loses old samples,
//!   never blocks the writer);
//! - an **event** service whose notification wakes the reader, so a
//!   downstream stage sleeps in the kernel until its input arrives.
//!
//! [`Sender`] and [`Receiver`] wrap one side of both. A [`Receiver`] waits on
//! the event listener's file descriptor with `ppoll(2)`, which has nanosecond
//! timeout resolution (iceoryx2 0.10's `WaitSet` rounds timeouts up to whole
//! milliseconds, too coarse for a 1 kHz loop).
//!
//! # Isolation and configuration
//!
//! Nothing here reads an `iceoryx2.toml`: [`iceoryx_config`] builds the
//! iceoryx2 [`Config`] in code from an [`IpcConfig`] and every node is created
//! from that explicit config (iceoryx2 would otherwise look for
//! `./config/iceoryx2.toml`, and the repository has a top-level `config/`).
//! Each run uses its own `global.prefix` ([`fresh_prefix`]); every file that
//! iceoryx2 creates carries that prefix, so [`remove_shm`] can delete all of a
//! run's resources when it ends.
//!
//! Automatic dead-node cleanup (at node creation, node destruction and service
//! open) is switched off: it was seen to act on a sibling process that was
//! still starting. Call [`clean_stale`] once, before the stages start, if a
//! prefix may hold resources of crashed processes.
//!
//! Nodes are created with [`SignalHandlingMode::Disabled`]: iceoryx2 installs no
//! `SIGINT`/`SIGTERM` handler, each stage handles signals itself. A signal
//! that interrupts [`Receiver::wait`] surfaces as [`IpcError::Interrupted`].
//!
//! # Threads
//!
//! The ports use `iceoryx2::service::ipc::Service`, whose ports are `!Send`:
//! create a [`Sender`] or [`Receiver`] on the thread that uses it.
//!
//! The threads deployment makes its ports on nodes of
//! [`IpcNode::in_process`]: there a receiver sleeps on the topic's futex
//! doorbell ([`handoff`]) instead of an iceoryx2 event, and a sender rings it
//! beside notifying any iceoryx2 listener (another process's). The messages
//! still go through shared memory, for the recorder and any other process.
//!
//! # Example
//!
//! ```
//! use flowbound_ipc::{IpcConfig, IpcNode};
//! use flowbound_messages::SensorFrame;
//! use std::time::Duration;
//!
//! let config = IpcConfig::fresh("demo");
//! let node = IpcNode::new(&config, "plant")?;
//! let mut tx = node.sender::<SensorFrame>()?;
//! let mut rx = node.receiver::<SensorFrame>()?;
//! tx.send(&SensorFrame::default())?;
//! let frame = rx.wait(Duration::from_micros(900))?;
//! assert!(frame.is_some());
//! # drop((tx, rx, node));
//! flowbound_ipc::remove_shm(&config.prefix).ok();
//! # Ok::<(), flowbound_ipc::IpcError>(())
//! ```
#![deny(missing_docs)]

use std::fmt::Debug;
use std::os::fd::RawFd;
use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use flowbound_messages::Topic;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{
    CallbackProgression, FileDescriptorBased, FileName, NodeBuilder, NodeName, NodeState,
    SemanticString, ServiceName, SignalHandlingMode, ipc,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};

pub use iceoryx2::config::Config;
pub use iceoryx2::node::Node;
/// The bound of every message type a port carries (with
/// [`flowbound_messages::Topic`]): for code generic over topics.
pub use iceoryx2::prelude::ZeroCopySend;

pub mod bare_chain;
pub mod handoff;

use handoff::{Doorbell, doorbell};

/// Most subscribers (and event listeners) one topic supports. `JointState`
/// has three consumers (ik, flow, valve); the launcher may record everything.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Most publishers (and notifiers) one topic supports: one stage writes each
/// topic; the spare lets a replacement start before the old one is gone.
pub const MAX_PUBLISHERS: usize = 2;
/// Most nodes that may open one service at a time.
pub const MAX_NODES: usize = 16;
/// Samples a [`Receiver`] buffers before the oldest is overwritten (safe
/// overflow). Stages want only the newest value, so this is small.
pub const SUBSCRIBER_BUFFER: usize = 4;
/// Largest buffer a [`Receiver`] may ask for ([`Receiver::with_buffer`]): the
/// services' `subscriber_max_buffer_size`, one second of messages at 1 kHz,
/// for a recorder that must see every message. (It sizes each publisher's
/// data segment: `MAX_SUBSCRIBERS × (MAX_BUFFER + 2) + 1` samples, about
/// 2 MB for the largest topic; the buffer of an ordinary receiver stays
/// [`SUBSCRIBER_BUFFER`].)
pub const MAX_BUFFER: usize = 1024;
/// Samples kept for late subscribers: none. A receiver sees only messages
/// published after it was created (iceoryx2 0.10 would hand history over
/// only at the publisher's next send anyway, together with the new sample),
/// and a stale message from before a restart is never delivered.
pub const HISTORY_SIZE: usize = 0;
/// Samples a subscriber may hold at once (a [`Receiver`] holds one at a time).
pub const SUBSCRIBER_MAX_BORROWED: usize = 2;
/// Samples a publisher may have loaned at once (a [`Sender`] loans one).
pub const PUBLISHER_MAX_LOANED: usize = 1;
/// Largest event id of the notification services (only id 0 is used).
pub const EVENT_ID_MAX: usize = 7;
/// Longest prefix [`IpcConfig`] accepts. iceoryx2 builds Unix-socket paths
/// from the prefix (limit 108 bytes including `/tmp/iceoryx2/` and a 39-digit
/// port id), so it must stay short.
pub const MAX_PREFIX_LEN: usize = 40;
/// Most receivers [`wait_any`] accepts at once.
pub const MAX_WAIT_SOURCES: usize = 16;

/// Where iceoryx2 (Linux build) keeps its non-shared-memory files: service
/// and node descriptions, and the Unix datagram sockets of event listeners.
pub const ICEORYX2_ROOT: &str = "/tmp/iceoryx2";

/// The folder iceoryx2 keeps its service, node and socket files in for this
/// user: [`ICEORYX2_ROOT`] for root, `/tmp/iceoryx2-<uid>` for anyone else.
/// iceoryx2 creates its folder readable by its owner only, so a folder left
/// by a root run would lock every other user out; one per user avoids that.
pub fn iceoryx_root() -> std::path::PathBuf {
    // SAFETY: getuid cannot fail.
    let uid = unsafe { libc::getuid() };
    if uid == 0 {
        std::path::PathBuf::from(ICEORYX2_ROOT)
    } else {
        std::path::PathBuf::from(format!("{ICEORYX2_ROOT}-{uid}"))
    }
}
/// Where POSIX shared memory objects live on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// What failed in the transport. Each variant names the operation and
/// carries a short description (often the iceoryx2 error's `Debug` text).
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The [`IpcConfig`] is unusable (bad prefix).
    #[error("invalid ipc configuration: {0}")]
    Config(String),
    /// A node could not be created.
    #[error("cannot create iceoryx2 node: {0}")]
    NodeCreation(String),
    /// A service could not be opened or created.
    #[error("cannot open or create service '{service}': {detail}")]
    ServiceOpen {
        /// Service name.
        service: String,
        /// What went wrong.
        detail: String,
    },
    /// A publisher, subscriber, notifier or listener could not be created.
    #[error("cannot create {port} port on '{service}': {detail}")]
    PortCreation {
        /// Service name.
        service: &'static str,
        /// Which kind of port.
        port: &'static str,
        /// What went wrong.
        detail: String,
    },
    /// Loaning a sample, sending it or notifying the listeners failed.
    #[error("cannot send on '{service}': {detail}")]
    Send {
        /// Service name.
        service: &'static str,
        /// What went wrong.
        detail: String,
    },
    /// Receiving a sample or consuming events failed.
    #[error("cannot receive on '{service}': {detail}")]
    Receive {
        /// Service name.
        service: &'static str,
        /// What went wrong.
        detail: String,
    },
    /// The blocking wait failed (`ppoll` error or an error condition on the
    /// listener's descriptor).
    #[error("wait failed: {0}")]
    Wait(String),
    /// The wait was interrupted by a signal (`EINTR`). The caller should check
    /// its own signal flags and call again if it wants to keep waiting.
    #[error("wait interrupted by a signal")]
    Interrupted,
    /// Listing nodes or removing stale resources failed.
    #[error("stale resource cleanup failed: {0}")]
    Cleanup(String),
}

impl IpcError {
    /// `true` for [`IpcError::Interrupted`].
    pub fn is_interrupted(&self) -> bool {
        matches!(self, IpcError::Interrupted)
    }
}

/// Transport settings shared by every process of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IpcConfig {
    /// iceoryx2 `global.prefix`: every shared-memory object and file of the
    /// run starts with it. Runs (and tests) with different prefixes never see
    /// each other. ASCII letters, digits and `_` only, at most
    /// [`MAX_PREFIX_LEN`] bytes; [`fresh_prefix`] makes a unique one.
    pub prefix: String,
}

impl IpcConfig {
    /// A configuration with the given prefix.
    pub fn new(prefix: impl Into<String>) -> Self {
        IpcConfig {
            prefix: prefix.into(),
        }
    }

    /// A configuration with a new unique prefix (see [`fresh_prefix`]).
    pub fn fresh(tag: &str) -> Self {
        IpcConfig {
            prefix: fresh_prefix(tag),
        }
    }

    /// The iceoryx2 configuration for this run (see [`iceoryx_config`]).
    pub fn iceoryx_config(&self) -> Result<Config, IpcError> {
        iceoryx_config(self)
    }
}

fn validate_prefix(prefix: &str) -> Result<(), IpcError> {
    if prefix.is_empty() {
        return Err(IpcError::Config("the prefix is empty".into()));
    }
    if prefix.len() > MAX_PREFIX_LEN {
        return Err(IpcError::Config(format!(
            "the prefix '{prefix}' is longer than {MAX_PREFIX_LEN} bytes"
        )));
    }
    if !prefix
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_')
    {
        return Err(IpcError::Config(format!(
            "the prefix '{prefix}' may hold only ASCII letters, digits and '_'"
        )));
    }
    Ok(())
}

/// Builds the iceoryx2 configuration for `config` in code, never from a file.
///
/// It starts from iceoryx2's built-in defaults (`Config::default()`, which
/// reads nothing), sets `global.prefix`, and switches off the automatic
/// dead-node cleanup at node creation, node destruction and service open (use
/// [`clean_stale`] explicitly instead). Pass the result to
/// `NodeBuilder::config`, as [`IpcNode::new`] does; a node built without an
/// explicit config would load `./config/iceoryx2.toml` if one existed.
pub fn iceoryx_config(config: &IpcConfig) -> Result<Config, IpcError> {
    validate_prefix(&config.prefix)?;
    let mut c = Config::default();
    c.global.prefix = FileName::new(config.prefix.as_bytes())
        .map_err(|e| IpcError::Config(format!("prefix '{}': {e:?}", config.prefix)))?;
    let root = iceoryx_root();
    let root_text = format!("{}/", root.display());
    let root_path = iceoryx2::prelude::Path::new(root_text.as_bytes())
        .map_err(|e| IpcError::Config(format!("root path '{root_text}': {e:?}")))?;
    c.global.set_root_path(&root_path);
    c.global.node.cleanup_dead_nodes_on_creation = false;
    c.global.node.cleanup_dead_nodes_on_destruction = false;
    c.global.service.cleanup_dead_nodes_on_open = false;
    Ok(c)
}

/// A new prefix, unique per call across processes: `fb<tag>_<pid>_<time>_<n>_`
/// with the process id, the wall-clock time in µs (low 32 bits) and a
/// per-process counter, all in hex.
///
/// `tag` is reduced to its first 8 ASCII letters and digits (other characters
/// are dropped), so the result is at most 32 bytes of `[A-Za-z0-9_]` and no
/// prefix made here is the beginning of another one (which keeps
/// [`remove_shm`] from touching a different run).
pub fn fresh_prefix(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed) & 0xffff;
    let tag: String = tag
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(8)
        .collect();
    let micros = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    format!(
        "fb{tag}_{:x}_{:x}_{n:x}_",
        std::process::id(),
        micros & 0xffff_ffff
    )
}

/// Removes every file iceoryx2 created for `prefix`: the shared-memory
/// objects `/dev/shm/<prefix>*` and, below [`ICEORYX2_ROOT`], every file
/// whose name starts with `prefix` (service and node descriptions, listener
/// sockets), plus directories left empty by that. Returns how many files
/// were removed.
///
/// Call it when every process of the run has ended: it removes the resources
/// under live ports as well. An empty prefix, or one with characters other
/// than letters, digits and `_`, is refused (`InvalidInput`), so this never
/// deletes another run's files by accident.
pub fn remove_shm(prefix: &str) -> std::io::Result<usize> {
    if validate_prefix(prefix).is_err() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("refusing to remove resources for prefix '{prefix}'"),
        ));
    }
    let mut removed = remove_matching(Path::new(SHM_DIR), prefix, false)?;
    removed += remove_matching(&iceoryx_root(), prefix, true)?;
    Ok(removed)
}

/// Lists the files iceoryx2 holds for `prefix` (the same set [`remove_shm`]
/// would remove), for tests and diagnostics.
pub fn list_shm(prefix: &str) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut out = Vec::new();
    collect_matching(Path::new(SHM_DIR), prefix, false, &mut out)?;
    collect_matching(&iceoryx_root(), prefix, true, &mut out)?;
    Ok(out)
}

fn collect_matching(
    dir: &Path,
    prefix: &str,
    recurse: bool,
    out: &mut Vec<std::path::PathBuf>,
) -> std::io::Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let entry = entry?;
        let path = entry.path();
        let file_type = entry.file_type()?;
        if file_type.is_dir() {
            if recurse {
                collect_matching(&path, prefix, recurse, out)?;
            }
        } else if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path);
        }
    }
    Ok(())
}

fn remove_matching(dir: &Path, prefix: &str, recurse: bool) -> std::io::Result<usize> {
    let mut files = Vec::new();
    collect_matching(dir, prefix, recurse, &mut files)?;
    let mut removed = 0;
    for file in &files {
        match std::fs::remove_file(file) {
            Ok(()) => removed += 1,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        // Node details live in a directory per node id below the node
        // directory (`<root>/nodes/<node id>/`); drop it once it is empty.
        // Only that level: the top-level `nodes`/`services` directories are
        // shared by all runs and stay. `remove_dir` fails harmlessly on a
        // directory that still holds files.
        let node_dir = file.parent().filter(|p| {
            recurse
                && p.parent()
                    .is_some_and(|pp| pp != dir && pp.starts_with(dir))
        });
        if let Some(node_dir) = node_dir {
            let _ = std::fs::remove_dir(node_dir);
        }
    }
    Ok(removed)
}

/// Removes the resources of dead nodes of this prefix (nodes whose process
/// ended without cleaning up). Returns how many dead nodes were cleaned.
///
/// Run it once before the stages of a run start, never while they are
/// starting: a node that is half-created can look dead.
pub fn clean_stale(config: &IpcConfig) -> Result<usize, IpcError> {
    let iox = iceoryx_config(config)?;
    let mut cleaned = 0;
    let mut failure = None;
    Node::<ipc::Service>::list(&iox, |state| {
        if let NodeState::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                Err(e) => failure = Some(format!("{e:?}")),
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Cleanup(format!("{e:?}")))?;
    match failure {
        Some(f) => Err(IpcError::Cleanup(f)),
        None => Ok(cleaned),
    }
}

/// CLOCK_MONOTONIC now, in ns: the time base of the message headers (the
/// one copy, in `flowbound-sys`).
pub use flowbound_sys::clock::monotonic_ns;

/// The publish-subscribe and event services of one topic.
type ServicePair<T> = (
    publish_subscribe::PortFactory<ipc::Service, T, ()>,
    event::PortFactory<ipc::Service>,
);

/// One process's (or one thread's) membership in the run: an iceoryx2 node
/// built from the run's explicit [`Config`], with signal handling disabled.
/// It makes the [`Sender`]s and [`Receiver`]s.
#[derive(Debug)]
pub struct IpcNode {
    node: Node<ipc::Service>,
    /// Its ports hand off through the process's doorbells ([`handoff`]).
    in_process: bool,
}

impl IpcNode {
    /// Creates a node named `name` (e.g. the stage name) for the run
    /// described by `config`.
    pub fn new(config: &IpcConfig, name: &str) -> Result<Self, IpcError> {
        let iox = iceoryx_config(config)?;
        let node_name = NodeName::new(name)
            .map_err(|e| IpcError::NodeCreation(format!("node name '{name}': {e:?}")))?;
        let node = NodeBuilder::new()
            .config(&iox)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::NodeCreation(format!("{e:?}")))?;
        Ok(IpcNode {
            node,
            in_process: false,
        })
    }

    /// As [`IpcNode::new`], for a stage whose upstream and downstream run
    /// in this process (the threads deployment): its receivers wait on the
    /// topics' doorbells, not on iceoryx2 events, and its senders ring them.
    /// A receiver of it is woken only by senders of this process; a topic
    /// written by another process is for polling ([`Receiver::latest`]).
    pub fn in_process(config: &IpcConfig, name: &str) -> Result<Self, IpcError> {
        let mut node = Self::new(config, name)?;
        node.in_process = true;
        Ok(node)
    }

    /// Whether its ports hand off in-process ([`IpcNode::in_process`]).
    pub fn is_in_process(&self) -> bool {
        self.in_process
    }

    /// The doorbell of `T` for this node's ports, if it hands off in-process.
    fn doorbell<T: Topic>(&self) -> Result<Option<&'static Doorbell>, IpcError> {
        match self.in_process {
            true => doorbell(self.prefix(), T::SERVICE).map(Some),
            false => Ok(None),
        }
    }

    /// The underlying iceoryx2 node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The prefix this node runs under.
    pub fn prefix(&self) -> &str {
        self.node.config().global.prefix.as_str()
    }

    /// A sender for topic `T`.
    pub fn sender<T: Topic + ZeroCopySend + Debug + 'static>(&self) -> Result<Sender<T>, IpcError> {
        Sender::new(self)
    }

    /// A receiver for topic `T`.
    pub fn receiver<T: Topic + ZeroCopySend + Debug + 'static>(
        &self,
    ) -> Result<Receiver<T>, IpcError> {
        Receiver::new(self)
    }

    fn services<T: Topic + ZeroCopySend + Debug + 'static>(
        &self,
    ) -> Result<ServicePair<T>, IpcError> {
        let open_err = |detail: String| IpcError::ServiceOpen {
            service: T::SERVICE.to_string(),
            detail,
        };
        let name = ServiceName::new(T::SERVICE).map_err(|e| open_err(format!("{e:?}")))?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(T::PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(MAX_BUFFER)
            .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
            .history_size(HISTORY_SIZE)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| open_err(format!("publish-subscribe: {e:?}")))?;
        let events = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(T::PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .event_id_max_value(EVENT_ID_MAX)
            .open_or_create()
            .map_err(|e| open_err(format!("event: {e:?}")))?;
        Ok((pubsub, events))
    }
}

/// The writing side of topic `T`: a publisher plus an event notifier on the
/// service [`Topic::SERVICE`].
///
/// [`Sender::send`] loans a sample in shared memory, writes the message into
/// it, publishes it and notifies the listeners. It adds no heap allocation of
/// its own; iceoryx2 0.10 itself allocates one small temporary per loan (an
/// `Rc` of 48 bytes for the loaned sample's bookkeeping, freed when the
/// sample is sent; every publish path of 0.10 has it), and allocates when the
/// set of connected ports changes. `tests/no_alloc.rs` pins this down.
pub struct Sender<T: Topic + ZeroCopySend + Debug + 'static> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    /// The in-process receivers' doorbell ([`IpcNode::in_process`]).
    bell: Option<&'static Doorbell>,
    _pubsub: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _events: event::PortFactory<ipc::Service>,
    sent: u64,
}

impl<T: Topic + ZeroCopySend + Debug + 'static> Debug for Sender<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sender")
            .field("service", &T::SERVICE)
            .field("sent", &self.sent)
            .finish()
    }
}

impl<T: Topic + ZeroCopySend + Debug + 'static> Sender<T> {
    /// Opens (or creates) the services of `T` and creates the ports.
    pub fn new(node: &IpcNode) -> Result<Self, IpcError> {
        let (pubsub, events) = node.services::<T>()?;
        let port_err = |port: &'static str, detail: String| IpcError::PortCreation {
            service: T::SERVICE,
            port,
            detail,
        };
        let publisher = pubsub
            .publisher_builder()
            .max_loaned_samples(PUBLISHER_MAX_LOANED)
            .create()
            .map_err(|e| port_err("publisher", format!("{e:?}")))?;
        let notifier = events
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notifier", format!("{e:?}")))?;
        Ok(Sender {
            publisher,
            notifier,
            bell: node.doorbell::<T>()?,
            _pubsub: pubsub,
            _events: events,
            sent: 0,
        })
    }

    /// Publishes `msg` and wakes the receivers. The message is copied as it
    /// is: the caller fills the header (sequence number, timestamps).
    pub fn send(&mut self, msg: &T) -> Result<(), IpcError> {
        let send_err = |what: &str, e: &dyn Debug| IpcError::Send {
            service: T::SERVICE,
            detail: format!("{what}: {e:?}"),
        };
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| send_err("loan", &e))?;
        let sample = sample.write_payload(*msg);
        sample.send().map_err(|e| send_err("send", &e))?;
        // The in-process readers first: a notify that fails (another
        // process's listener) must not keep them from a published sample.
        if let Some(bell) = self.bell {
            bell.ring();
        }
        self.notifier.notify().map_err(|e| send_err("notify", &e))?;
        self.sent += 1;
        Ok(())
    }

    /// Messages sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }
}

/// The reading side of topic `T`: a subscriber plus an event listener on the
/// service [`Topic::SERVICE`], with latest-value semantics.
pub struct Receiver<T: Topic + ZeroCopySend + Debug + 'static> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    /// `None` for a polling receiver (see [`Receiver::polling`]) and for
    /// one that waits on its doorbell.
    listener: Option<Listener<ipc::Service>>,
    /// What it waits on in a node of [`IpcNode::in_process`].
    bell: Option<&'static Doorbell>,
    _pubsub: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _events: event::PortFactory<ipc::Service>,
    fd: RawFd,
    received: u64,
    skipped: u64,
}

impl<T: Topic + ZeroCopySend + Debug + 'static> Debug for Receiver<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Receiver")
            .field("service", &T::SERVICE)
            .field("fd", &self.fd)
            .field("received", &self.received)
            .field("skipped", &self.skipped)
            .finish()
    }
}

impl<T: Topic + ZeroCopySend + Debug + 'static> Receiver<T> {
    /// Opens (or creates) the services of `T` and creates the ports, with a
    /// buffer of [`SUBSCRIBER_BUFFER`] samples (latest-value use).
    pub fn new(node: &IpcNode) -> Result<Self, IpcError> {
        Self::with_buffer(node, SUBSCRIBER_BUFFER)
    }

    /// As [`Receiver::new`] with a buffer of `buffer` samples (1 to
    /// [`MAX_BUFFER`]): a recorder that takes every message in order with
    /// [`Receiver::next`] / [`Receiver::wait_one`] uses a large one. When the
    /// buffer is full the oldest sample is overwritten.
    pub fn with_buffer(node: &IpcNode, buffer: usize) -> Result<Self, IpcError> {
        Self::build(node, buffer, true)
    }

    /// A receiver without an event listener, for a topic that is only read
    /// (`latest`, `next`), never waited on: its publisher then notifies one
    /// socket fewer per message. Waiting on it is an error.
    pub fn polling(node: &IpcNode, buffer: usize) -> Result<Self, IpcError> {
        Self::build(node, buffer, false)
    }

    fn build(node: &IpcNode, buffer: usize, with_events: bool) -> Result<Self, IpcError> {
        let port_err = |port: &'static str, detail: String| IpcError::PortCreation {
            service: T::SERVICE,
            port,
            detail,
        };
        if buffer == 0 || buffer > MAX_BUFFER {
            return Err(port_err(
                "subscriber",
                format!("buffer of {buffer} samples, supported 1..={MAX_BUFFER}"),
            ));
        }
        let (pubsub, events) = node.services::<T>()?;
        let subscriber = pubsub
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| port_err("subscriber", format!("{e:?}")))?;
        let bell = match with_events {
            true => node.doorbell::<T>()?,
            false => None,
        };
        let listener = if with_events && bell.is_none() {
            Some(
                events
                    .listener_builder()
                    .create()
                    .map_err(|e| port_err("listener", format!("{e:?}")))?,
            )
        } else {
            None
        };
        // SAFETY: the descriptor belongs to the listener, which lives as long
        // as `self`; it is only polled, never closed or read here.
        let fd = listener
            .as_ref()
            .map_or(-1, |l| unsafe { l.file_descriptor().native_handle() });
        Ok(Receiver {
            subscriber,
            listener,
            bell,
            _pubsub: pubsub,
            _events: events,
            fd,
            received: 0,
            skipped: 0,
        })
    }

    fn recv_err(what: &str, e: &dyn Debug) -> IpcError {
        IpcError::Receive {
            service: T::SERVICE,
            detail: format!("{what}: {e:?}"),
        }
    }

    /// Consumes the listener's pending notifications (never blocks).
    fn consume_events(&self) -> Result<(), IpcError> {
        match &self.listener {
            Some(l) => l
                .try_wait(|_| {})
                .map(|_| ())
                .map_err(|e| Self::recv_err("consume events", &e)),
            None => Ok(()),
        }
    }

    /// Takes every pending sample and returns the newest, or `None` when
    /// nothing arrived since the last call. Also consumes the pending
    /// notifications, so a later [`Receiver::wait`] does not wake for
    /// messages already taken. Never blocks.
    pub fn latest(&mut self) -> Result<Option<T>, IpcError> {
        // Events first, samples second: a message that arrives after the
        // sample drain leaves its notification pending for the next wait.
        self.consume_events()?;
        let mut newest = None;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| Self::recv_err("receive", &e))?
        {
            if newest.is_some() {
                self.skipped += 1;
            }
            newest = Some(*sample.payload());
            self.received += 1;
        }
        Ok(newest)
    }

    /// Blocks until a new message arrives or `timeout` has passed; returns
    /// the newest message (as [`Receiver::latest`]), or `None` on timeout.
    /// A message already pending returns at once.
    ///
    /// The timeout has nanosecond resolution (`ppoll` on the listener's
    /// descriptor). A signal that interrupts the wait returns
    /// [`IpcError::Interrupted`].
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<T>, IpcError> {
        let deadline = Instant::now().checked_add(timeout);
        self.wait_impl(deadline)
    }

    /// As [`Receiver::wait`], until an absolute CLOCK_MONOTONIC deadline.
    pub fn wait_until(&mut self, deadline: Instant) -> Result<Option<T>, IpcError> {
        self.wait_impl(Some(deadline))
    }

    fn wait_impl(&mut self, deadline: Option<Instant>) -> Result<Option<T>, IpcError> {
        self.wait_for(deadline, Self::latest)
    }

    /// Polls `take` (which consumes events before looking at samples, so no
    /// wake-up is lost), sleeping in `ppoll` between tries.
    fn wait_for(
        &mut self,
        deadline: Option<Instant>,
        mut take: impl FnMut(&mut Self) -> Result<Option<T>, IpcError>,
    ) -> Result<Option<T>, IpcError> {
        if let Some(bell) = self.bell {
            return self.wait_on_bell(bell, deadline, take);
        }
        if self.listener.is_none() {
            return Err(IpcError::Wait(format!(
                "{} is a polling receiver: it cannot wait",
                T::SERVICE
            )));
        }
        loop {
            if let Some(msg) = take(self)? {
                return Ok(Some(msg));
            }
            let remaining = match deadline {
                Some(d) => match d.checked_duration_since(Instant::now()) {
                    Some(r) if !r.is_zero() => Some(r),
                    _ => return Ok(None),
                },
                None => None,
            };
            let mut fds = [libc::pollfd {
                fd: self.fd,
                events: libc::POLLIN,
                revents: 0,
            }];
            poll(&mut fds, remaining)?;
            // Readable or timed out: loop, consume events, look for samples.
        }
    }

    /// [`Receiver::wait_for`] on the doorbell: the rings read before each
    /// look, so a message published after it ends the sleep at once.
    fn wait_on_bell(
        &mut self,
        bell: &Doorbell,
        deadline: Option<Instant>,
        mut take: impl FnMut(&mut Self) -> Result<Option<T>, IpcError>,
    ) -> Result<Option<T>, IpcError> {
        loop {
            let seen = bell.rings();
            if let Some(msg) = take(self)? {
                return Ok(Some(msg));
            }
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(None);
            }
            bell.sleep_until(seen, deadline)?;
        }
    }

    /// Takes the oldest pending message, or `None` when none is pending
    /// (queue semantics, for a recorder; stages use [`Receiver::latest`]).
    /// Never blocks. Consumes the pending notifications.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<Option<T>, IpcError> {
        self.consume_events()?;
        let msg = self
            .subscriber
            .receive()
            .map_err(|e| Self::recv_err("receive", &e))?
            .map(|sample| *sample.payload());
        if msg.is_some() {
            self.received += 1;
        }
        Ok(msg)
    }

    /// Takes every pending message in order (as [`Receiver::next`]) and
    /// hands each to `f` with whether it belongs to the path (`false` for
    /// the warm-up before it,
    /// [`Header::is_warmup`](flowbound_messages::Header::is_warmup)). Never
    /// blocks; no allocation.
    pub fn drain(&mut self, mut f: impl FnMut(T, bool)) -> Result<(), IpcError> {
        while let Some(m) = self.next()? {
            let on_path = !m.header().is_warmup();
            f(m, on_path);
        }
        Ok(())
    }

    /// [`Receiver::drain`] without copying: `f` reads each message where
    /// the publisher wrote it, in shared memory, and the sample goes back
    /// when `f` returns. For large messages a recorder takes only parts
    /// of (the lockstep bundle). Never blocks; no allocation.
    pub fn drain_ref(&mut self, mut f: impl FnMut(&T, bool)) -> Result<(), IpcError> {
        self.consume_events()?;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| Self::recv_err("receive", &e))?
        {
            self.received += 1;
            let m = sample.payload();
            f(m, !m.header().is_warmup());
        }
        Ok(())
    }

    /// [`Receiver::drain`] for the path's messages only.
    pub fn drain_path(&mut self, mut f: impl FnMut(T)) -> Result<(), IpcError> {
        self.drain(|m, on_path| {
            if on_path {
                f(m)
            }
        })
    }

    /// Blocks until a message is pending or `timeout` has passed; returns the
    /// oldest pending message (as [`Receiver::next`]), or `None` on timeout.
    /// Same resolution and signal behaviour as [`Receiver::wait`].
    pub fn wait_one(&mut self, timeout: Duration) -> Result<Option<T>, IpcError> {
        let deadline = Instant::now().checked_add(timeout);
        self.wait_for(deadline, Self::next)
    }

    /// As [`Receiver::wait_one`], until an absolute CLOCK_MONOTONIC deadline.
    pub fn wait_one_until(&mut self, deadline: Instant) -> Result<Option<T>, IpcError> {
        self.wait_for(Some(deadline), Self::next)
    }

    /// Messages taken so far (returned or skipped).
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Messages that were overtaken by a newer one before they were returned
    /// (counted only among samples still in the buffer; samples overwritten
    /// in the buffer by safe overflow are not seen at all).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The listener's file descriptor: readable when a notification is
    /// pending. For use in an external `poll`/`epoll` loop; after it becomes
    /// readable call [`Receiver::latest`]. -1 for a receiver that has no
    /// listener (polling, or waiting on its doorbell).
    pub fn event_fd(&self) -> RawFd {
        self.fd
    }
}

/// `t` as a relative `timespec` (saturating).
pub(crate) fn timespec(t: Duration) -> libc::timespec {
    libc::timespec {
        tv_sec: t.as_secs().min(libc::time_t::MAX as u64) as libc::time_t,
        tv_nsec: t.subsec_nanos() as libc::c_long,
    }
}

/// Polls `fds` for at most `timeout` (`None`: forever). Returns whether any
/// descriptor became readable.
fn poll(fds: &mut [libc::pollfd], timeout: Option<Duration>) -> Result<bool, IpcError> {
    let ts = timeout.map(timespec);
    let ts_ptr = ts
        .as_ref()
        .map_or(std::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: `fds` is a valid slice of pollfd; `ts_ptr` is null or points to
    // a live timespec; a null signal mask leaves the mask unchanged.
    let rc = unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            ts_ptr,
            std::ptr::null(),
        )
    };
    if rc < 0 {
        let err = std::io::Error::last_os_error();
        if err.raw_os_error() == Some(libc::EINTR) {
            return Err(IpcError::Interrupted);
        }
        return Err(IpcError::Wait(format!("ppoll: {err}")));
    }
    for fd in fds.iter() {
        if fd.revents & (libc::POLLERR | libc::POLLNVAL | libc::POLLHUP) != 0 {
            return Err(IpcError::Wait(format!(
                "listener descriptor {} reports revents {:#x}",
                fd.fd, fd.revents
            )));
        }
    }
    Ok(rc > 0)
}

/// Something [`wait_any`] can wait on. Implemented by every [`Receiver`].
pub trait Waitable {
    /// The descriptor that becomes readable on a notification.
    fn event_fd(&self) -> RawFd;
    /// Consumes pending notifications, then reports whether samples are
    /// waiting to be taken.
    fn poll_pending(&self) -> Result<bool, IpcError>;
    /// It waits on an in-process doorbell, which no descriptor wakes.
    fn in_process(&self) -> bool {
        false
    }
}

impl<T: Topic + ZeroCopySend + Debug + 'static> Waitable for Receiver<T> {
    fn event_fd(&self) -> RawFd {
        self.fd
    }

    fn in_process(&self) -> bool {
        self.bell.is_some()
    }

    fn poll_pending(&self) -> Result<bool, IpcError> {
        self.consume_events()?;
        self.subscriber
            .has_samples()
            .map_err(|e| Self::recv_err("has_samples", &e))
    }
}

/// Waits until at least one of `sources` has a message pending, or `timeout`
/// passes (nanosecond resolution). Returns `true` when something is pending
/// (take it with [`Receiver::latest`] on each), `false` on timeout. Takes at
/// most [`MAX_WAIT_SOURCES`] sources and does not allocate.
pub fn wait_any(sources: &[&dyn Waitable], timeout: Duration) -> Result<bool, IpcError> {
    if sources.len() > MAX_WAIT_SOURCES {
        return Err(IpcError::Wait(format!(
            "{} sources, at most {MAX_WAIT_SOURCES}",
            sources.len()
        )));
    }
    let deadline = Instant::now().checked_add(timeout);
    let mut fds = [libc::pollfd {
        fd: -1,
        events: libc::POLLIN,
        revents: 0,
    }; MAX_WAIT_SOURCES];
    for (slot, source) in fds.iter_mut().zip(sources) {
        slot.fd = source.event_fd();
    }
    let fds = &mut fds[..sources.len()];
    if sources.iter().any(|s| s.in_process()) {
        return Err(IpcError::Wait(
            "an in-process receiver waits on its doorbell, not a descriptor".into(),
        ));
    }
    loop {
        let mut any = false;
        for source in sources {
            any |= source.poll_pending()?;
        }
        if any {
            return Ok(true);
        }
        let remaining = match deadline {
            Some(d) => match d.checked_duration_since(Instant::now()) {
                Some(r) if !r.is_zero() => Some(r),
                _ => return Ok(false),
            },
            None => None,
        };
        for fd in fds.iter_mut() {
            fd.revents = 0;
        }
        poll(fds, remaining)?;
    }
}
