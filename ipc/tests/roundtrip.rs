//! Same-process round trips of every topic type, latest-value semantics and
//! nanosecond wait timeouts.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use crate::common::TestPrefix;
use flowbound_ipc::{IpcNode, Waitable, wait_any};
use flowbound_messages::*;
use iceoryx2::prelude::ZeroCopySend;

fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: the topic types are #[repr(C)] plain data without padding
    // holes that matter here (both sides are compared the same way, and the
    // values are built from zeroed defaults).
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, size_of::<T>()) }
}

/// Fills a message with a recognisable byte pattern that depends on `k`,
/// keeping floats finite (every 8-byte word is a small integer-valued f64 or
/// integer, written through the raw bytes).
fn patterned<T: Topic>(k: u64) -> T {
    let mut v = T::default();
    v.header_mut().seq = k;
    v.header_mut().tick = 1000 + k;
    v.header_mut().published_ns = 2000 + k;
    v.header_mut().source_frame_ns = 3000 + k;
    // The rest: write a distinct f64 into every 8-byte word after the header.
    let words = size_of::<T>() / 8;
    let p = &mut v as *mut T as *mut u64;
    for i in 4..words {
        let x = (k as f64) * 0.5 + i as f64;
        // SAFETY: in bounds of the #[repr(C)] value, 8-aligned (sizes are
        // multiples of 8 and alignment is 8).
        unsafe { p.add(i).write(x.to_bits()) };
    }
    v
}

fn roundtrip<T: Topic + ZeroCopySend + Debug + PartialEq + 'static>() {
    let prefix = TestPrefix::new("rt");
    {
        let node = IpcNode::new(&prefix.config, "roundtrip").unwrap();
        let mut tx = node.sender::<T>().unwrap();
        let mut rx = node.receiver::<T>().unwrap();
        assert_eq!(rx.latest().unwrap(), None);

        let one: T = patterned(1);
        tx.send(&one).unwrap();
        let got = rx
            .wait(Duration::from_millis(500))
            .unwrap()
            .expect("message");
        assert_eq!(bytes_of(&got), bytes_of(&one), "{}", T::SERVICE);
        assert_eq!(got, one);
        assert_eq!(rx.latest().unwrap(), None, "taken only once");

        // Several messages before reading: only the newest comes back.
        for k in 2..=4 {
            tx.send(&patterned::<T>(k)).unwrap();
        }
        let newest = rx.latest().unwrap().expect("newest");
        assert_eq!(newest.header().seq, 4);
        assert_eq!(bytes_of(&newest), bytes_of(&patterned::<T>(4)));
        assert_eq!(rx.latest().unwrap(), None);

        // More than the subscriber buffer: still the newest (safe overflow).
        for k in 5..=20 {
            tx.send(&patterned::<T>(k)).unwrap();
        }
        let newest = rx.wait(Duration::from_millis(10)).unwrap().expect("newest");
        assert_eq!(newest.header().seq, 20);
        assert_eq!(tx.sent(), 20);

        // Events were drained by latest(): nothing pending now.
        let t0 = Instant::now();
        assert_eq!(rx.wait(Duration::from_micros(300)).unwrap(), None);
        assert!(t0.elapsed() >= Duration::from_micros(300));
    }
    prefix.finish();
}

#[test]
fn sensor_frame_roundtrip() {
    roundtrip::<SensorFrame>();
}

#[test]
fn joint_state_roundtrip() {
    roundtrip::<JointState>();
}

#[test]
fn velocity_demand_roundtrip() {
    roundtrip::<VelocityDemand>();
}

#[test]
fn path_progress_roundtrip() {
    roundtrip::<PathProgress>();
}

#[test]
fn velocity_command_roundtrip() {
    roundtrip::<VelocityCommand>();
}

#[test]
fn valve_command_roundtrip() {
    roundtrip::<ValveCommand>();
}

#[test]
fn wait_times_out_with_sub_millisecond_resolution() {
    let prefix = TestPrefix::new("to");
    {
        let node = IpcNode::new(&prefix.config, "timeout").unwrap();
        let _tx = node.sender::<ValveCommand>().unwrap();
        let mut rx = node.receiver::<ValveCommand>().unwrap();
        let mut worst = Duration::ZERO;
        for _ in 0..20 {
            let t0 = Instant::now();
            let got = rx.wait(Duration::from_micros(300)).unwrap();
            let took = t0.elapsed();
            assert_eq!(got, None);
            assert!(took >= Duration::from_micros(300), "took {took:?}");
            worst = worst.max(took);
        }
        assert!(worst < Duration::from_millis(50), "worst {worst:?}");
    }
    prefix.finish();
}

#[test]
fn three_subscribers_all_receive() {
    let prefix = TestPrefix::new("fan");
    {
        let node = IpcNode::new(&prefix.config, "fanout").unwrap();
        let mut tx = node.sender::<JointState>().unwrap();
        let mut rxs: Vec<_> = (0..4)
            .map(|_| node.receiver::<JointState>().unwrap())
            .collect();
        let msg: JointState = patterned(7);
        tx.send(&msg).unwrap();
        for rx in &mut rxs {
            assert_eq!(rx.wait(Duration::from_millis(100)).unwrap(), Some(msg));
        }
    }
    prefix.finish();
}

#[test]
fn wait_any_wakes_on_either_input() {
    let prefix = TestPrefix::new("any");
    {
        let node = IpcNode::new(&prefix.config, "waitany").unwrap();
        let mut tx_a = node.sender::<VelocityCommand>().unwrap();
        let mut tx_b = node.sender::<JointState>().unwrap();
        let mut rx_a = node.receiver::<VelocityCommand>().unwrap();
        let mut rx_b = node.receiver::<JointState>().unwrap();

        let t0 = Instant::now();
        assert!(!wait_any(&[&rx_a as &dyn Waitable, &rx_b], Duration::from_micros(300)).unwrap());
        assert!(t0.elapsed() >= Duration::from_micros(300));

        tx_b.send(&patterned::<JointState>(3)).unwrap();
        assert!(wait_any(&[&rx_a as &dyn Waitable, &rx_b], Duration::from_millis(100)).unwrap());
        assert_eq!(rx_a.latest().unwrap(), None);
        assert_eq!(rx_b.latest().unwrap().unwrap().header.seq, 3);

        tx_a.send(&patterned::<VelocityCommand>(5)).unwrap();
        assert!(wait_any(&[&rx_a as &dyn Waitable, &rx_b], Duration::from_millis(100)).unwrap());
        assert_eq!(rx_a.latest().unwrap().unwrap().header.seq, 5);
        assert!(!wait_any(&[&rx_a as &dyn Waitable, &rx_b], Duration::from_micros(200)).unwrap());
    }
    prefix.finish();
}

#[test]
fn wait_wakes_on_message_from_another_thread() {
    let prefix = TestPrefix::new("thr");
    let config = prefix.config.clone();
    {
        let node = IpcNode::new(&prefix.config, "waiter").unwrap();
        let mut rx = node.receiver::<PathProgress>().unwrap();
        let (got_tx, got_rx) = std::sync::mpsc::channel::<()>();
        let writer = std::thread::spawn(move || {
            let node = IpcNode::new(&config, "writer").unwrap();
            let mut tx = node.sender::<PathProgress>().unwrap();
            // Sent a little later, so the reader is waiting when it comes.
            std::thread::sleep(Duration::from_millis(20));
            tx.send(&patterned::<PathProgress>(9)).unwrap();
            // The publisher lives until the reader has the message.
            got_rx.recv_timeout(Duration::from_secs(10)).unwrap();
        });
        let t0 = Instant::now();
        let got = rx.wait(Duration::from_secs(5)).unwrap().expect("message");
        got_tx.send(()).unwrap();
        assert_eq!(got.header.seq, 9);
        assert!(t0.elapsed() < Duration::from_secs(4));
        writer.join().unwrap();
    }
    prefix.finish();
}

#[test]
fn config_never_reads_a_file_and_prefixes_are_unique() {
    let a = flowbound_ipc::fresh_prefix("x y/z!");
    let b = flowbound_ipc::fresh_prefix("x y/z!");
    assert_ne!(a, b);
    for p in [&a, &b] {
        assert!(p.len() <= 32, "{p}");
        assert!(
            p.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_'),
            "{p}"
        );
        assert!(!b.starts_with(a.as_str()) && !a.starts_with(b.as_str()));
    }
    let cfg = flowbound_ipc::IpcConfig::new(a.clone())
        .iceoryx_config()
        .unwrap();
    assert_eq!(cfg.global.prefix.as_str(), a);
    assert!(!cfg.global.node.cleanup_dead_nodes_on_creation);
    assert!(flowbound_ipc::IpcConfig::new("").iceoryx_config().is_err());
    assert!(
        flowbound_ipc::IpcConfig::new("a/b")
            .iceoryx_config()
            .is_err()
    );
    assert!(flowbound_ipc::remove_shm("").is_err());
}

#[test]
fn clean_stale_on_a_fresh_prefix_finds_nothing() {
    let prefix = TestPrefix::new("stale");
    assert_eq!(flowbound_ipc::clean_stale(&prefix.config).unwrap(), 0);
    prefix.finish();
}
