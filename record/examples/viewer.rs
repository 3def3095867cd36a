//! A minimal Foxglove WebSocket viewer for benchmarks and smoke checks:
//! connects to `ws://ADDR`, subscribes to every advertised channel (or to the
//! topics given), reads until the server closes, and prints the messages
//! received per topic.
//!
//! `cargo run --release -p flowbound-record --example viewer -- 127.0.0.1:8765 [/boom …]`

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::time::Duration;

use serde_json::{Value, json};
use tungstenite::Message;
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(addr) = args.first() else {
        eprintln!("usage: viewer ADDR [TOPIC…]");
        std::process::exit(2);
    };
    // The server may not be up yet: retry for a while.
    let stream = (0..500)
        .find_map(|_| {
            TcpStream::connect(addr.as_str())
                .map_err(|_| std::thread::sleep(Duration::from_millis(20)))
                .ok()
        })
        .expect("the server accepts connections");
    let mut request = format!("ws://{addr}/")
        .into_client_request()
        .expect("request");
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static("foxglove.websocket.v1"),
    );
    let (mut ws, _) = tungstenite::client(request, stream).expect("handshake");
    let mut topics: BTreeMap<u64, String> = BTreeMap::new();
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut subs: BTreeMap<u32, String> = BTreeMap::new();
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap_or(Value::Null);
                if v["op"] == "advertise" {
                    let mut list = Vec::new();
                    for c in v["channels"].as_array().into_iter().flatten() {
                        let topic = c["topic"].as_str().unwrap_or("").to_string();
                        let id = c["id"].as_u64().unwrap_or(0);
                        topics.insert(id, topic.clone());
                        if args.len() == 1 || args[1..].contains(&topic) {
                            let sub = subs.len() as u32;
                            subs.insert(sub, topic);
                            list.push(json!({"id": sub, "channelId": id}));
                        }
                    }
                    let msg = json!({"op": "subscribe", "subscriptions": list});
                    ws.send(Message::text(msg.to_string())).expect("subscribe");
                }
            }
            Ok(Message::Binary(b)) if b.len() >= 13 => {
                let sub = u32::from_le_bytes(b[1..5].try_into().expect("4 bytes"));
                if let Some(t) = subs.get(&sub) {
                    *counts.entry(t.clone()).or_default() += 1;
                }
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    for (topic, n) in &counts {
        println!("{topic} {n}");
    }
}
