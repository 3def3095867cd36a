//! The live Foxglove WebSocket server (subprotocol `foxglove.websocket.v1`).
//!
//! While the hydraulic-boom control stack runs, viewers such as Foxglove
//! connect here to watch the same channels a recording would hold. Viewers
//! are guests: one connecting, disconnecting, or stalling must change nothing
//! in the control loops that feed it. So [`LiveServer::publish`] never waits
//! on a client: it copies the payload into each subscribed client's bounded
//! queue and moves on. A client that reads too slowly loses messages, and
//! each lost message is counted in [`LiveServer::dropped`]; a client that
//! makes no write progress at all for [`WRITE_TIMEOUT`] is disconnected.
//!
//! The server is synchronous (std threads and tungstenite, no async
//! runtime): one accept thread, and per client one thread that owns the
//! WebSocket and one that only reads the socket. Keeping every socket write on
//! a single thread means a frame can never be interleaved with another, and
//! the reader lets that thread wait on its queue and on incoming bytes at
//! once instead of polling the socket.
//!
//! Data flows one way only: the server advertises channels and clients
//! subscribe to them; client publishing, parameters and services are not
//! offered (the advertised capability list is empty).

use std::collections::HashMap;
use std::fmt;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, PoisonError, RwLock};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::channel::{self, Receiver, Select, Sender, TryRecvError, TrySendError};
use serde::Deserialize;
use serde_json::{Value, json};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::HeaderValue;
use tungstenite::http::header::SEC_WEBSOCKET_PROTOCOL;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{HandshakeError, Message, Utf8Bytes, WebSocket};

/// The WebSocket subprotocol the server speaks and answers with.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";

/// Messages each client may have waiting before new ones are dropped for it.
///
/// At 1 kHz this is about a second of one topic: enough to ride out a brief
/// hiccup in the viewer, small enough that a stalled one costs little memory.
pub const CLIENT_QUEUE_CAPACITY: usize = 1024;

/// How long a write to a client may make no progress before that client is
/// disconnected; this also bounds how long shutdown waits on a stalled client.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(1);

/// How often the accept thread looks for connections and the stop flag.
const ACCEPT_POLL: Duration = Duration::from_millis(10);

/// How long an idle client thread waits before looking at the stop flag.
const CLIENT_POLL: Duration = Duration::from_millis(20);

/// How often a socket reader with nothing to read checks whether its client
/// has ended; the normal wake-up is the socket being shut down.
const READER_POLL: Duration = Duration::from_millis(100);

/// A connection that has not completed the HTTP upgrade by then is dropped,
/// so half-open connections cannot pile up threads.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// Clients only send small JSON requests; anything larger is hostile or
/// broken and ends that client instead of growing its buffers.
const MAX_CLIENT_MESSAGE: usize = 1 << 20;

/// Chunks of raw socket input buffered between a client's reader and its
/// WebSocket thread; a client flooding the server gets TCP back-pressure.
const INBOX_CHUNKS: usize = 16;

/// Size of one raw socket read.
const READ_CHUNK: usize = 16 * 1024;

/// Queued messages written per wake-up before the client thread checks its
/// input and the stop flag again.
const WRITE_BATCH: usize = 64;

/// First byte of a server "message data" binary frame.
const MESSAGE_DATA_OPCODE: u8 = 0x01;

/// Opcode, subscription id (u32) and log time (u64) in front of the payload.
const MESSAGE_DATA_HEADER: usize = 1 + 4 + 8;

/// Subscription slot value for "not subscribed"; real ids are u32.
const UNSUBSCRIBED: i64 = -1;

/// One channel the server advertises.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveChannel {
    /// Topic name, e.g. `/boom`.
    pub topic: String,
    /// Message encoding of the payloads, e.g. `json`.
    pub encoding: String,
    /// Schema name, e.g. `foxglove.SceneUpdate`.
    pub schema_name: String,
    /// Encoding of `schema`, e.g. `jsonschema`.
    pub schema_encoding: String,
    /// The schema text.
    pub schema: String,
}

impl LiveChannel {
    /// A channel of JSON messages described by a JSON schema, the encoding
    /// every flowbound topic uses.
    pub fn json(
        topic: impl Into<String>,
        schema_name: impl Into<String>,
        schema: impl Into<String>,
    ) -> LiveChannel {
        LiveChannel {
            topic: topic.into(),
            encoding: "json".to_owned(),
            schema_name: schema_name.into(),
            schema_encoding: "jsonschema".to_owned(),
            schema: schema.into(),
        }
    }
}

/// Why the live server could not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The listening socket could not be bound.
    #[error("binding the live server to {addr} failed: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The operating system's reason.
        source: io::Error,
    },
    /// The bound socket could not be set up for polling.
    #[error("setting up the live server socket on {addr} failed: {source}")]
    Listen {
        /// The address asked for.
        addr: SocketAddr,
        /// The operating system's reason.
        source: io::Error,
    },
    /// The accept thread could not be started.
    #[error("starting the live server accept thread failed: {0}")]
    Spawn(io::Error),
    /// More channels than the protocol's u32 channel ids can name.
    #[error("{0} channels are more than the Foxglove protocol can advertise")]
    TooManyChannels(usize),
}

/// A running Foxglove WebSocket server.
///
/// Dropping it does the same as [`LiveServer::shutdown`].
pub struct LiveServer {
    shared: Arc<Shared>,
    local_addr: SocketAddr,
    accept: Option<JoinHandle<()>>,
}

impl LiveServer {
    /// Binds `addr` (e.g. 127.0.0.1:8765; port 0 picks a free port) and
    /// starts the accept thread.
    ///
    /// `name` is shown by viewers as the server's name; `channels` are
    /// advertised to every client with ids `index + 1`.
    ///
    /// # Errors
    ///
    /// [`LiveError::Bind`] if the address cannot be bound (in use, not
    /// local, not permitted), [`LiveError::Listen`] or [`LiveError::Spawn`] if
    /// the socket or thread cannot be set up, [`LiveError::TooManyChannels`]
    /// if the channels cannot all be given protocol ids.
    pub fn bind(
        addr: SocketAddr,
        name: &str,
        channels: Vec<LiveChannel>,
    ) -> Result<LiveServer, LiveError> {
        let advertise = advertise_text(&channels)?;
        let listener =
            TcpListener::bind(addr).map_err(|source| LiveError::Bind { addr, source })?;
        // Nonblocking so the accept thread can notice shutdown between polls.
        listener
            .set_nonblocking(true)
            .map_err(|source| LiveError::Listen { addr, source })?;
        let local_addr = listener
            .local_addr()
            .map_err(|source| LiveError::Listen { addr, source })?;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            clients: RwLock::new(Vec::new()),
            channel_count: channels.len(),
            server_info: server_info_text(name),
            advertise,
            dropped: AtomicU64::new(0),
            delivered: AtomicU64::new(0),
            next_client: AtomicU64::new(0),
        });
        let accept = {
            let shared = Arc::clone(&shared);
            thread::Builder::new()
                .name("live-accept".to_owned())
                .spawn(move || accept_loop(listener, &shared))
                .map_err(LiveError::Spawn)?
        };
        Ok(LiveServer {
            shared,
            local_addr,
            accept: Some(accept),
        })
    }

    /// The address the server listens on (with the real port if 0 was asked).
    #[must_use]
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Sends one message of channel index `channel` (index into the Vec given
    /// to bind) with log time `log_time_ns` to every client subscribed to it.
    ///
    /// Never blocks and never allocates per client beyond copying the payload
    /// into each subscribed client's bounded queue: a full queue drops the
    /// message for that client and counts it. An out-of-range `channel` has
    /// no subscribers and is ignored.
    pub fn publish(&self, channel: usize, log_time_ns: u64, payload: &[u8]) {
        if channel >= self.shared.channel_count {
            return;
        }
        // Writers hold this lock only to add or remove one client, never
        // across I/O, so the read is uncontended in practice.
        let clients = self
            .shared
            .clients
            .read()
            .unwrap_or_else(PoisonError::into_inner);
        for client in clients.iter() {
            let Some(subscription) = client.subscription(channel) else {
                continue;
            };
            // Checked first so a stalled client does not cost a copy per message.
            if client.queue.is_full() {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let mut frame = Vec::with_capacity(MESSAGE_DATA_HEADER + payload.len());
            frame.push(MESSAGE_DATA_OPCODE);
            frame.extend_from_slice(&subscription.to_le_bytes());
            frame.extend_from_slice(&log_time_ns.to_le_bytes());
            frame.extend_from_slice(payload);
            let outgoing = Outgoing {
                channel,
                subscription,
                frame,
            };
            match client.queue.try_send(outgoing) {
                Ok(()) => {
                    self.shared.delivered.fetch_add(1, Ordering::Relaxed);
                }
                // Another publisher filled the queue since the check above.
                Err(TrySendError::Full(_)) => {
                    self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                }
                // The client is leaving; it was not slow, so nothing is counted.
                Err(TrySendError::Disconnected(_)) => {}
            }
        }
    }

    /// Messages dropped so far because a client's queue was full.
    #[must_use]
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Clients currently connected (past the WebSocket handshake).
    #[must_use]
    pub fn clients(&self) -> usize {
        self.shared
            .clients
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// Messages handed to client queues so far (sent or queued).
    #[must_use]
    pub fn delivered(&self) -> u64 {
        self.shared.delivered.load(Ordering::Relaxed)
    }

    /// Stops accepting, closes every client, joins all threads.
    ///
    /// Takes at most about [`WRITE_TIMEOUT`] plus a poll interval or two,
    /// even with stalled clients, since every client closes in parallel.
    pub fn shutdown(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(accept) = self.accept.take() {
            // A panicked accept thread has nothing left to clean up.
            let _ = accept.join();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

impl fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LiveServer")
            .field("local_addr", &self.local_addr)
            .field("clients", &self.clients())
            .field("delivered", &self.delivered())
            .field("dropped", &self.dropped())
            .finish()
    }
}

/// State shared by the server handle, the accept thread and client threads.
struct Shared {
    stop: AtomicBool,
    clients: RwLock<Vec<Arc<ClientSlot>>>,
    channel_count: usize,
    /// Prebuilt once: every client gets the same two greetings.
    server_info: Utf8Bytes,
    advertise: Utf8Bytes,
    dropped: AtomicU64,
    delivered: AtomicU64,
    next_client: AtomicU64,
}

/// What `publish` needs to know about one client, readable without locks.
struct ClientSlot {
    id: u64,
    /// Per channel index, the client's subscription id or [`UNSUBSCRIBED`].
    /// Only the client's own thread writes it.
    subscriptions: Box<[AtomicI64]>,
    queue: Sender<Outgoing>,
}

impl ClientSlot {
    fn subscription(&self, channel: usize) -> Option<u32> {
        let id = self.subscriptions.get(channel)?.load(Ordering::Acquire);
        u32::try_from(id).ok()
    }
}

/// One message data frame waiting in a client's queue.
struct Outgoing {
    channel: usize,
    subscription: u32,
    frame: Vec<u8>,
}

/// Keeps a client visible to `publish` for exactly as long as it lives, even
/// if its thread unwinds.
struct Registration<'a> {
    shared: &'a Shared,
    id: u64,
}

impl<'a> Registration<'a> {
    fn new(shared: &'a Shared, slot: Arc<ClientSlot>) -> Registration<'a> {
        let id = slot.id;
        shared
            .clients
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .push(slot);
        Registration { shared, id }
    }
}

impl Drop for Registration<'_> {
    fn drop(&mut self) {
        self.shared
            .clients
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .retain(|slot| slot.id != self.id);
    }
}

fn server_info_text(name: &str) -> Utf8Bytes {
    json!({
        "op": "serverInfo",
        "name": name,
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {},
        "sessionId": session_id(),
    })
    .to_string()
    .into()
}

fn advertise_text(channels: &[LiveChannel]) -> Result<Utf8Bytes, LiveError> {
    let mut advertised = Vec::with_capacity(channels.len());
    for (index, channel) in channels.iter().enumerate() {
        let id = channel_id(index).ok_or(LiveError::TooManyChannels(channels.len()))?;
        advertised.push(json!({
            "id": id,
            "topic": channel.topic,
            "encoding": channel.encoding,
            "schemaName": channel.schema_name,
            "schema": channel.schema,
            "schemaEncoding": channel.schema_encoding,
        }));
    }
    Ok(json!({ "op": "advertise", "channels": advertised })
        .to_string()
        .into())
}

/// Channel ids start at 1 so that 0 never names a channel.
fn channel_id(index: usize) -> Option<u32> {
    u32::try_from(index.checked_add(1)?).ok()
}

fn channel_index(id: u32, channel_count: usize) -> Option<usize> {
    let index = usize::try_from(id).ok()?.checked_sub(1)?;
    (index < channel_count).then_some(index)
}

/// Viewers use the session id to tell a restarted server from a reconnect,
/// so it differs per process, per start time and per server in a process.
fn session_id() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |elapsed| elapsed.as_nanos());
    format!(
        "{}-{}-{}",
        std::process::id(),
        nanos,
        NEXT.fetch_add(1, Ordering::Relaxed)
    )
}

fn accept_loop(listener: TcpListener, shared: &Arc<Shared>) {
    let mut workers: Vec<JoinHandle<()>> = Vec::new();
    while !shared.stop.load(Ordering::Acquire) {
        match listener.accept() {
            Ok((stream, _peer)) => {
                if let Some(worker) = spawn_client(stream, shared) {
                    workers.push(worker);
                }
            }
            Err(error) if error.kind() == io::ErrorKind::Interrupted => {}
            // WouldBlock is the idle case; anything else (aborted handshakes,
            // running out of descriptors) is transient for a listener, so
            // back off and keep serving the clients already connected.
            Err(_) => {
                reap(&mut workers);
                thread::sleep(ACCEPT_POLL);
            }
        }
    }
    drop(listener);
    for worker in workers {
        let _ = worker.join();
    }
}

/// Joins client threads that have ended so a long run does not accumulate
/// handles of viewers long gone.
fn reap(workers: &mut Vec<JoinHandle<()>>) {
    let mut index = 0;
    while index < workers.len() {
        if workers[index].is_finished() {
            let _ = workers.swap_remove(index).join();
        } else {
            index += 1;
        }
    }
}

fn spawn_client(stream: TcpStream, shared: &Arc<Shared>) -> Option<JoinHandle<()>> {
    let id = shared.next_client.fetch_add(1, Ordering::Relaxed);
    let shared = Arc::clone(shared);
    // If the thread cannot start, the closure and its stream are dropped,
    // which closes the connection: the viewer sees a refused server.
    thread::Builder::new()
        .name(format!("live-client-{id}"))
        .spawn(move || serve_client(id, stream, &shared))
        .ok()
}

/// Runs one client from handshake to close. Any error ends this client only.
fn serve_client(id: u64, stream: TcpStream, shared: &Shared) {
    if configure(&stream).is_err() {
        return;
    }
    let (Ok(read_half), Ok(control)) = (stream.try_clone(), stream.try_clone()) else {
        return;
    };
    let (inbox_tx, inbox) = channel::bounded(INBOX_CHUNKS);
    let closing = Arc::new(AtomicBool::new(false));
    let reader = {
        let closing = Arc::clone(&closing);
        thread::Builder::new()
            .name(format!("live-read-{id}"))
            .spawn(move || read_socket(read_half, &inbox_tx, &closing))
    };
    let Ok(reader) = reader else {
        return;
    };
    let duplex = Duplex {
        stream,
        inbox: inbox.clone(),
        chunk: Vec::new(),
        position: 0,
    };
    talk(id, duplex, &inbox, shared);
    // Wakes the reader out of its blocking read; dropping the inbox wakes it
    // out of a blocking send.
    closing.store(true, Ordering::Release);
    let _ = control.shutdown(Shutdown::Both);
    drop(inbox);
    let _ = reader.join();
}

fn configure(stream: &TcpStream) -> io::Result<()> {
    // Accepted sockets may inherit the listener's nonblocking mode on some
    // platforms; this thread relies on blocking writes with a timeout.
    stream.set_nonblocking(false)?;
    stream.set_nodelay(true)?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT))?;
    stream.set_read_timeout(Some(READER_POLL))
}

/// Moves raw bytes from the socket to the client thread, so that thread can
/// wait on input and on its queue together.
fn read_socket(mut stream: TcpStream, inbox: &Sender<Vec<u8>>, closing: &AtomicBool) {
    let mut buffer = vec![0; READ_CHUNK];
    loop {
        match stream.read(&mut buffer) {
            Ok(0) => return,
            Ok(read) => {
                let Some(bytes) = buffer.get(..read) else {
                    return;
                };
                if inbox.send(bytes.to_vec()).is_err() {
                    return;
                }
            }
            Err(error)
                if matches!(
                    error.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                if closing.load(Ordering::Acquire) {
                    return;
                }
            }
            Err(_) => return,
        }
    }
}

/// The client's end of the socket as tungstenite sees it: reads come from
/// the reader thread's chunks and never block, writes go straight to the
/// socket and block at most [`WRITE_TIMEOUT`].
struct Duplex {
    stream: TcpStream,
    inbox: Receiver<Vec<u8>>,
    chunk: Vec<u8>,
    position: usize,
}

impl Read for Duplex {
    fn read(&mut self, buffer: &mut [u8]) -> io::Result<usize> {
        if buffer.is_empty() {
            return Ok(0);
        }
        if self.position >= self.chunk.len() {
            match self.inbox.try_recv() {
                Ok(chunk) => {
                    self.chunk = chunk;
                    self.position = 0;
                }
                // tungstenite keeps partial frames across WouldBlock.
                Err(TryRecvError::Empty) => return Err(io::ErrorKind::WouldBlock.into()),
                // The reader saw end of stream or an error.
                Err(TryRecvError::Disconnected) => return Ok(0),
            }
        }
        let available = self.chunk.get(self.position..).unwrap_or_default();
        let count = available.len().min(buffer.len());
        buffer[..count].copy_from_slice(&available[..count]);
        self.position += count;
        Ok(count)
    }
}

impl Write for Duplex {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        self.stream.write(bytes).map_err(stalled)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.stream.flush().map_err(stalled)
    }
}

/// A write timeout surfaces as `WouldBlock`, which tungstenite would take as
/// "try again later" and keep buffering for; a client making no progress for
/// that long is treated as gone instead.
fn stalled(error: io::Error) -> io::Error {
    match error.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => io::Error::new(
            io::ErrorKind::TimedOut,
            "client made no progress reading within the write timeout",
        ),
        _ => error,
    }
}

fn talk(id: u64, duplex: Duplex, inbox: &Receiver<Vec<u8>>, shared: &Shared) {
    let Some(mut ws) = handshake(duplex, inbox, shared) else {
        return;
    };
    let (queue_tx, queue) = channel::bounded(CLIENT_QUEUE_CAPACITY);
    let slot = Arc::new(ClientSlot {
        id,
        subscriptions: (0..shared.channel_count)
            .map(|_| AtomicI64::new(UNSUBSCRIBED))
            .collect(),
        queue: queue_tx,
    });
    // Registered before the greetings go out, but no message data can be
    // queued until the client subscribes, which it does after reading them.
    let _registration = Registration::new(shared, Arc::clone(&slot));
    let greeted = ws
        .write(Message::Text(shared.server_info.clone()))
        .and_then(|()| ws.write(Message::Text(shared.advertise.clone())))
        .and_then(|()| ws.flush());
    if greeted.is_err() {
        return;
    }
    let mut session = Session {
        ws,
        slot,
        channel_count: shared.channel_count,
        by_id: HashMap::new(),
    };
    session.run(&queue, inbox, shared);
}

fn handshake(
    duplex: Duplex,
    inbox: &Receiver<Vec<u8>>,
    shared: &Shared,
) -> Option<WebSocket<Duplex>> {
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE));
    let deadline = Instant::now() + HANDSHAKE_TIMEOUT;
    let mut attempt = tungstenite::accept_hdr_with_config(duplex, offer_subprotocol, Some(config));
    loop {
        match attempt {
            Ok(ws) => return Some(ws),
            Err(HandshakeError::Failure(_)) => return None,
            Err(HandshakeError::Interrupted(mid)) => {
                if shared.stop.load(Ordering::Acquire) || Instant::now() >= deadline {
                    return None;
                }
                let mut select = Select::new();
                select.recv(inbox);
                // Either outcome leads to another attempt; a timeout only
                // gives the stop flag and the deadline their turn.
                let _ = select.ready_timeout(CLIENT_POLL);
                attempt = mid.handshake();
            }
        }
    }
}

/// Answers with the Foxglove subprotocol when the client offers it. Clients
/// that do not offer it are still served, since the framing is the same.
fn offer_subprotocol(request: &Request, mut response: Response) -> Result<Response, ErrorResponse> {
    let offered = request
        .headers()
        .get_all(SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|value| value.to_str().ok())
        .flat_map(|value| value.split(','))
        .any(|protocol| protocol.trim() == SUBPROTOCOL);
    if offered {
        response.headers_mut().insert(
            SEC_WEBSOCKET_PROTOCOL,
            HeaderValue::from_static(SUBPROTOCOL),
        );
    }
    Ok(response)
}

/// Foxglove status levels.
#[derive(Clone, Copy)]
enum StatusLevel {
    Warning = 1,
    Error = 2,
}

#[derive(Deserialize)]
struct SubscribeRequest {
    subscriptions: Vec<SubscriptionRequest>,
}

#[derive(Clone, Copy, Deserialize)]
#[serde(rename_all = "camelCase")]
struct SubscriptionRequest {
    id: u32,
    channel_id: u32,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct UnsubscribeRequest {
    subscription_ids: Vec<u32>,
}

/// A connected client, owned by its thread.
struct Session {
    ws: WebSocket<Duplex>,
    slot: Arc<ClientSlot>,
    channel_count: usize,
    /// Subscription id to channel index, to undo subscriptions by id.
    by_id: HashMap<u32, usize>,
}

type WsResult = Result<(), tungstenite::Error>;

impl Session {
    fn run(&mut self, queue: &Receiver<Outgoing>, inbox: &Receiver<Vec<u8>>, shared: &Shared) {
        let mut select = Select::new();
        let queue_ready = select.recv(queue);
        let inbox_ready = select.recv(inbox);
        loop {
            if shared.stop.load(Ordering::Acquire) {
                // Best effort: a stalled client costs at most the write timeout.
                let _ = self.ws.close(None);
                return;
            }
            let step = match select.ready_timeout(CLIENT_POLL) {
                Ok(ready) if ready == queue_ready => self.send_queued(queue, shared),
                Ok(ready) if ready == inbox_ready => self.read_incoming(),
                _ => Ok(()),
            };
            if step.is_err() {
                return;
            }
        }
    }

    fn send_queued(&mut self, queue: &Receiver<Outgoing>, shared: &Shared) -> WsResult {
        for _ in 0..WRITE_BATCH {
            if shared.stop.load(Ordering::Acquire) {
                break;
            }
            let Ok(outgoing) = queue.try_recv() else {
                break;
            };
            // Frames queued just before an unsubscribe was handled must not
            // reach a client that already considers the subscription gone.
            if self.slot.subscription(outgoing.channel) != Some(outgoing.subscription) {
                continue;
            }
            self.ws.write(Message::binary(outgoing.frame))?;
        }
        self.ws.flush()
    }

    fn read_incoming(&mut self) -> WsResult {
        loop {
            match self.ws.read() {
                Ok(Message::Text(text)) => self.handle_text(text.as_str())?,
                Ok(Message::Binary(_)) => self.status(
                    StatusLevel::Warning,
                    "binary client messages are not supported (no clientPublish capability); ignored",
                )?,
                // tungstenite answers pings and close frames by itself.
                Ok(_) => {}
                Err(tungstenite::Error::Io(error)) if error.kind() == io::ErrorKind::WouldBlock => {
                    break;
                }
                Err(error) => return Err(error),
            }
        }
        self.ws.flush()
    }

    fn handle_text(&mut self, text: &str) -> WsResult {
        let request: Value = match serde_json::from_str(text) {
            Ok(request) => request,
            Err(error) => {
                return self.status(
                    StatusLevel::Error,
                    &format!("malformed client message (not JSON: {error}); ignored"),
                );
            }
        };
        match request.get("op").and_then(Value::as_str) {
            Some("subscribe") => match SubscribeRequest::deserialize(&request) {
                Ok(subscribe) => {
                    for subscription in subscribe.subscriptions {
                        self.subscribe(subscription)?;
                    }
                    Ok(())
                }
                Err(error) => self.status(
                    StatusLevel::Error,
                    &format!("malformed subscribe request ({error}); ignored"),
                ),
            },
            Some("unsubscribe") => match UnsubscribeRequest::deserialize(&request) {
                Ok(unsubscribe) => {
                    for id in unsubscribe.subscription_ids {
                        self.unsubscribe(id)?;
                    }
                    Ok(())
                }
                Err(error) => self.status(
                    StatusLevel::Error,
                    &format!("malformed unsubscribe request ({error}); ignored"),
                ),
            },
            // Ops of capabilities not advertised; newer clients may send more.
            Some(_) => Ok(()),
            None => self.status(
                StatusLevel::Error,
                "malformed client message (no \"op\" string); ignored",
            ),
        }
    }

    fn subscribe(&mut self, request: SubscriptionRequest) -> WsResult {
        let SubscriptionRequest { id, channel_id } = request;
        let Some(index) = channel_index(channel_id, self.channel_count) else {
            return self.status(
                StatusLevel::Warning,
                &format!("subscription {id}: channel {channel_id} is not advertised; ignored"),
            );
        };
        if self.by_id.contains_key(&id) {
            return self.status(
                StatusLevel::Warning,
                &format!("subscription id {id} is already in use; ignored"),
            );
        }
        if self.slot.subscription(index).is_some() {
            return self.status(
                StatusLevel::Warning,
                &format!("subscription {id}: already subscribed to channel {channel_id}; ignored"),
            );
        }
        self.by_id.insert(id, index);
        if let Some(slot) = self.slot.subscriptions.get(index) {
            slot.store(i64::from(id), Ordering::Release);
        }
        Ok(())
    }

    fn unsubscribe(&mut self, id: u32) -> WsResult {
        let Some(index) = self.by_id.remove(&id) else {
            return self.status(
                StatusLevel::Warning,
                &format!("subscription {id} does not exist; ignored"),
            );
        };
        if let Some(slot) = self.slot.subscriptions.get(index) {
            slot.store(UNSUBSCRIBED, Ordering::Release);
        }
        Ok(())
    }

    /// Queues a status for the client; the caller's flush sends it.
    fn status(&mut self, level: StatusLevel, message: &str) -> WsResult {
        let status = json!({ "op": "status", "level": level as u8, "message": message });
        self.ws.write(Message::text(status.to_string()))
    }
}
