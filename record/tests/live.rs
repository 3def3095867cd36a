//! The live Foxglove WebSocket server against real tungstenite clients on
//! loopback sockets.
//!
//! Ordering, not timing, makes these tests deterministic: a client's requests
//! are handled in order and its frames are sent in queue order, so a status
//! reply to a deliberately bad subscription proves every earlier request has
//! taken effect, and a frame published last proves nothing published before
//! it is still on its way.

use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use flowbound_record::live::{LiveChannel, LiveServer, SUBPROTOCOL};
use serde_json::{Value, json};
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::{Message, WebSocket};

type Client = WebSocket<TcpStream>;

/// Long enough for any loaded machine; only reached when something is broken.
const PATIENCE: Duration = Duration::from_secs(20);

fn channels() -> Vec<LiveChannel> {
    vec![
        LiveChannel::json(
            "/boom",
            "foxglove.SceneUpdate",
            r#"{"type":"object","title":"boom"}"#,
        ),
        LiveChannel {
            topic: "/pressure".to_owned(),
            encoding: "json".to_owned(),
            schema_name: "flowbound.Pressure".to_owned(),
            schema_encoding: "jsonschema".to_owned(),
            schema: r#"{"type":"object","title":"pressure"}"#.to_owned(),
        },
    ]
}

fn start(channels: Vec<LiveChannel>) -> LiveServer {
    let addr: SocketAddr = "127.0.0.1:0".parse().expect("loopback address");
    LiveServer::bind(addr, "flowbound test", channels).expect("bind on loopback")
}

/// Connects offering the Foxglove subprotocol; reads time out instead of
/// hanging the test if the server misbehaves.
fn connect(addr: SocketAddr) -> (Client, tungstenite::handshake::client::Response) {
    let mut request = format!("ws://{addr}/")
        .into_client_request()
        .expect("request");
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static(SUBPROTOCOL),
    );
    let stream = TcpStream::connect(addr).expect("tcp connect");
    stream
        .set_read_timeout(Some(PATIENCE))
        .expect("read timeout");
    tungstenite::client(request, stream).expect("websocket handshake")
}

fn read_json(client: &mut Client) -> Value {
    loop {
        match client.read().expect("read") {
            Message::Text(text) => return serde_json::from_str(text.as_str()).expect("json"),
            Message::Binary(_) => panic!("binary frame where a JSON message was expected"),
            _ => {}
        }
    }
}

/// Reads the greeting and checks it.
fn read_greeting(client: &mut Client) -> Value {
    let info = read_json(client);
    assert_eq!(info["op"], "serverInfo");
    assert_eq!(info["name"], "flowbound test");
    assert_eq!(info["capabilities"], json!([]));
    assert_eq!(info["supportedEncodings"], json!([]));
    assert_eq!(info["metadata"], json!({}));
    assert!(info["sessionId"].as_str().is_some_and(|id| !id.is_empty()));
    let advertise = read_json(client);
    assert_eq!(advertise["op"], "advertise");
    advertise
}

fn send(client: &mut Client, request: Value) {
    client
        .send(Message::text(request.to_string()))
        .expect("send");
}

fn subscribe(client: &mut Client, id: u32, channel_id: u32) {
    send(
        client,
        json!({"op": "subscribe", "subscriptions": [{"id": id, "channelId": channel_id}]}),
    );
}

/// A decoded message data frame.
#[derive(Debug, PartialEq)]
struct Data {
    subscription: u32,
    log_time_ns: u64,
    payload: Vec<u8>,
}

fn decode(frame: &[u8]) -> Data {
    assert!(frame.len() >= 13, "message data frame too short");
    assert_eq!(frame[0], 0x01, "message data opcode");
    Data {
        subscription: u32::from_le_bytes(frame[1..5].try_into().expect("4 bytes")),
        log_time_ns: u64::from_le_bytes(frame[5..13].try_into().expect("8 bytes")),
        payload: frame[13..].to_vec(),
    }
}

/// Asks for a subscription to channel `tag`, which is not advertised, and
/// reads until the warning about it arrives: every earlier request has then
/// been handled. Returns the data frames that arrived meanwhile.
fn sync(client: &mut Client, tag: u32) -> Vec<Data> {
    subscribe(client, tag, tag);
    let mut frames = Vec::new();
    loop {
        match client.read().expect("read") {
            Message::Binary(frame) => frames.push(decode(&frame)),
            Message::Text(text) => {
                let status: Value = serde_json::from_str(text.as_str()).expect("json");
                assert_eq!(status["op"], "status");
                let message = status["message"].as_str().expect("status message");
                if message.contains(&format!("channel {tag}")) {
                    assert_eq!(status["level"], 1, "unknown channel is a warning");
                    return frames;
                }
            }
            _ => {}
        }
    }
}

fn next_data(client: &mut Client) -> Data {
    loop {
        match client.read().expect("read") {
            Message::Binary(frame) => return decode(&frame),
            Message::Text(text) => {
                let status: Value = serde_json::from_str(text.as_str()).expect("json");
                assert_eq!(status["op"], "status", "only statuses besides data");
            }
            _ => {}
        }
    }
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + PATIENCE;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting until {what}");
        thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn subscribed_channel_only_until_unsubscribed() {
    let server = start(channels());
    let (mut client, response) = connect(server.local_addr());
    assert_eq!(
        response
            .headers()
            .get("Sec-WebSocket-Protocol")
            .and_then(|value| value.to_str().ok()),
        Some(SUBPROTOCOL)
    );
    let advertise = read_greeting(&mut client);
    assert_eq!(
        advertise["channels"],
        json!([
            {
                "id": 1,
                "topic": "/boom",
                "encoding": "json",
                "schemaName": "foxglove.SceneUpdate",
                "schema": r#"{"type":"object","title":"boom"}"#,
                "schemaEncoding": "jsonschema",
            },
            {
                "id": 2,
                "topic": "/pressure",
                "encoding": "json",
                "schemaName": "flowbound.Pressure",
                "schema": r#"{"type":"object","title":"pressure"}"#,
                "schemaEncoding": "jsonschema",
            },
        ])
    );
    wait_until("the client is registered", || server.clients() == 1);

    subscribe(&mut client, 7, 1);
    assert!(sync(&mut client, 900).is_empty());
    server.publish(1, 10, b"p1");
    server.publish(0, 11, b"b1");
    server.publish(1, 12, b"p2");
    server.publish(0, 13, b"b2");
    // p2 was queued before b2, so it would have arrived first.
    for (log_time_ns, payload) in [(11, b"b1"), (13, b"b2")] {
        assert_eq!(
            next_data(&mut client),
            Data {
                subscription: 7,
                log_time_ns,
                payload: payload.to_vec(),
            }
        );
    }

    // Switch channels: nothing of /boom may follow the unsubscribe.
    send(
        &mut client,
        json!({"op": "unsubscribe", "subscriptionIds": [7]}),
    );
    subscribe(&mut client, 8, 2);
    assert!(sync(&mut client, 901).is_empty());
    server.publish(0, 20, b"b3");
    server.publish(1, 21, b"p3");
    assert_eq!(
        next_data(&mut client),
        Data {
            subscription: 8,
            log_time_ns: 21,
            payload: b"p3".to_vec(),
        }
    );

    // Fully unsubscribed: publishing hands nothing to the client's queue.
    send(
        &mut client,
        json!({"op": "unsubscribe", "subscriptionIds": [8]}),
    );
    assert!(sync(&mut client, 902).is_empty());
    let delivered = server.delivered();
    server.publish(0, 30, b"b4");
    server.publish(1, 31, b"p4");
    assert_eq!(server.delivered(), delivered);
    assert_eq!(server.dropped(), 0);
    // b1, b2 and p3.
    assert_eq!(delivered, 3);
    server.shutdown();
}

#[test]
fn stalled_client_costs_only_itself() {
    const MESSAGES: u64 = 100_000;
    const LAST: u64 = u64::MAX;
    let server = Arc::new(start(channels()));

    let (mut stalled, _) = connect(server.local_addr());
    read_greeting(&mut stalled);
    subscribe(&mut stalled, 1, 1);
    sync(&mut stalled, 900);
    // From here on `stalled` is never read again.

    let (mut healthy, _) = connect(server.local_addr());
    read_greeting(&mut healthy);
    subscribe(&mut healthy, 2, 1);
    sync(&mut healthy, 901);
    wait_until("both clients are registered", || server.clients() == 2);

    let saw_last = Arc::new(AtomicBool::new(false));
    let reader = {
        let saw_last = Arc::clone(&saw_last);
        thread::spawn(move || {
            let mut received = 0_u64;
            loop {
                let data = next_data(&mut healthy);
                assert_eq!(data.subscription, 2);
                let sequence = u64::from_le_bytes(data.payload[..8].try_into().expect("8 bytes"));
                assert_eq!(data.log_time_ns, sequence);
                received += 1;
                if sequence == LAST {
                    saw_last.store(true, Ordering::Release);
                    return (received, healthy);
                }
            }
        })
    };

    let mut payload = vec![0xA5_u8; 2048];
    for sequence in 0..MESSAGES {
        payload[..8].copy_from_slice(&sequence.to_le_bytes());
        server.publish(0, sequence, &payload);
    }
    assert!(
        server.dropped() > 0,
        "the stalled client's queue must overflow"
    );

    // The healthy client may have lost messages while the loop outran it, so
    // the newest one is offered until it arrives.
    payload[..8].copy_from_slice(&LAST.to_le_bytes());
    wait_until("the healthy client receives the newest message", || {
        server.publish(0, LAST, &payload);
        saw_last.load(Ordering::Acquire)
    });
    let (received, healthy) = reader.join().expect("healthy reader");
    assert!(received > 1, "the healthy client received the stream");

    // Shutdown must finish even though `stalled` still holds its socket open
    // without reading.
    let (done_tx, done_rx) = mpsc::channel();
    thread::spawn(move || {
        let server = Arc::into_inner(server).expect("sole owner");
        server.shutdown();
        let _ = done_tx.send(());
    });
    done_rx
        .recv_timeout(PATIENCE)
        .expect("shutdown returns despite a stalled client");
    drop(stalled);
    drop(healthy);
}

#[test]
fn malformed_input_keeps_the_connection() {
    let server = start(channels());
    let (mut client, _) = connect(server.local_addr());
    read_greeting(&mut client);

    client.send(Message::text("not json at all")).expect("send");
    client.send(Message::text(r#"{"op": "#)).expect("send");
    client.send(Message::text("[1, 2, 3]")).expect("send");
    client.send(Message::text(r#"{"op": 5}"#)).expect("send");
    client.send(Message::binary(vec![1, 2, 3])).expect("send");
    client.send(Message::binary(Vec::new())).expect("send");
    send(&mut client, json!({"op": "frobnicate", "x": 1}));
    send(&mut client, json!({"op": "subscribe"}));
    send(
        &mut client,
        json!({"op": "subscribe", "subscriptions": [{"id": -1}]}),
    );
    send(
        &mut client,
        json!({"op": "unsubscribe", "subscriptionIds": [77]}),
    );
    subscribe(&mut client, 3, 99);
    subscribe(&mut client, 4, 0);
    client
        .send(Message::Ping(b"still there?".to_vec().into()))
        .expect("ping");

    subscribe(&mut client, 5, 2);
    // Subscribing the same channel twice or reusing an id is refused, and
    // the original subscription stays.
    subscribe(&mut client, 6, 2);
    subscribe(&mut client, 5, 1);
    assert!(sync(&mut client, 4242).is_empty());
    assert_eq!(server.clients(), 1);

    server.publish(0, 1, b"not subscribed");
    server.publish(1, 2, b"hello");
    assert_eq!(
        next_data(&mut client),
        Data {
            subscription: 5,
            log_time_ns: 2,
            payload: b"hello".to_vec(),
        }
    );
    server.shutdown();
}

#[test]
fn malformed_input_is_answered_with_statuses() {
    let server = start(channels());
    let (mut client, _) = connect(server.local_addr());
    read_greeting(&mut client);

    client.send(Message::text("not json at all")).expect("send");
    let status = read_json(&mut client);
    assert_eq!(status["op"], "status");
    assert_eq!(status["level"], 2);

    send(&mut client, json!({"op": "frobnicate"}));
    subscribe(&mut client, 3, 99);
    let status = read_json(&mut client);
    assert_eq!(status["op"], "status");
    assert_eq!(status["level"], 1);
    assert!(
        status["message"]
            .as_str()
            .is_some_and(|message| message.contains("channel 99")),
        "the unknown op is ignored silently and the unknown channel named: {status}"
    );
    server.shutdown();
}

#[test]
fn clients_without_the_subprotocol_are_served() {
    let server = start(channels());
    let request = format!("ws://{}/", server.local_addr())
        .into_client_request()
        .expect("request");
    let stream = TcpStream::connect(server.local_addr()).expect("tcp connect");
    stream
        .set_read_timeout(Some(PATIENCE))
        .expect("read timeout");
    let (mut client, response) = tungstenite::client(request, stream).expect("handshake");
    assert!(response.headers().get("Sec-WebSocket-Protocol").is_none());
    read_greeting(&mut client);
    server.shutdown();
}

#[test]
fn disconnecting_frees_the_slot() {
    let server = start(channels());

    let (mut polite, _) = connect(server.local_addr());
    read_greeting(&mut polite);
    subscribe(&mut polite, 1, 1);
    sync(&mut polite, 900);
    wait_until("the client is registered", || server.clients() == 1);
    polite.close(None).expect("close");
    // Drain until the server's close reply ends the connection.
    while polite.read().is_ok() {}
    wait_until("the closed client is gone", || server.clients() == 0);

    let (mut abrupt, _) = connect(server.local_addr());
    read_greeting(&mut abrupt);
    wait_until("the second client is registered", || server.clients() == 1);
    drop(abrupt);
    wait_until("the dropped client is gone", || server.clients() == 0);

    // Publishing to nobody is fine and counts nothing.
    server.publish(0, 1, b"nobody");
    server.publish(7, 1, b"no such channel");
    assert_eq!(server.delivered(), 0);
    assert_eq!(server.dropped(), 0);
    server.shutdown();
}

#[test]
fn binding_a_taken_port_names_the_address() {
    let server = start(channels());
    let addr = server.local_addr();
    let error = LiveServer::bind(addr, "second", channels()).expect_err("port is taken");
    assert!(
        error.to_string().contains(&addr.to_string()),
        "error names the address: {error}"
    );
    server.shutdown();
}
