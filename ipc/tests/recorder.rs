//! Queue semantics for a recorder: `Receiver::with_buffer` plus `next` /
//! `wait_one` take every message in order, while an ordinary receiver on the
//! same topic keeps latest-value semantics.

use std::time::{Duration, Instant};

use crate::common::TestPrefix;
use flowbound_ipc::{IpcNode, MAX_BUFFER, Receiver};
use flowbound_messages::{JointState, ValveCommand};

fn state(seq: u64) -> JointState {
    let mut m = JointState::default();
    m.header.seq = seq;
    m.q[1] = seq as f64;
    m
}

/// `drain_ref` hands every queued message in place, oldest first, with
/// whether it is on the path, exactly as `drain` hands its copies.
#[test]
fn drain_ref_reads_every_message_in_place_as_drain_copies_them() {
    let prefix = TestPrefix::new("rec-ref");
    {
        let node = IpcNode::new(&prefix.config, "rec").unwrap();
        let mut tx = node.sender::<JointState>().unwrap();
        let mut by_ref = Receiver::<JointState>::polling(&node, 256).unwrap();
        let mut by_copy = Receiver::<JointState>::polling(&node, 256).unwrap();
        for seq in 1..=200 {
            let mut m = state(seq);
            // The first ten are the warm-up's.
            m.header.tick = match seq <= 10 {
                true => flowbound_messages::WARMUP_TICK | seq,
                false => seq - 10,
            };
            tx.send(&m).unwrap();
        }
        let mut seen = Vec::new();
        by_ref
            .drain_ref(|m, on_path| seen.push((m.header.seq, m.header.tick, m.q[1], on_path)))
            .unwrap();
        let mut copied = Vec::new();
        by_copy
            .drain(|m, on_path| copied.push((m.header.seq, m.header.tick, m.q[1], on_path)))
            .unwrap();
        assert_eq!(seen, copied);
        assert_eq!(seen.len(), 200);
        assert!(seen.iter().enumerate().all(|(k, s)| s.0 == k as u64 + 1));
        assert_eq!(seen.iter().filter(|s| !s.3).count(), 10);
        assert_eq!(by_ref.received(), 200);
        // Nothing is left, and a later message comes alone.
        let mut again = 0;
        by_ref.drain_ref(|_, _| again += 1).unwrap();
        assert_eq!(again, 0);
        tx.send(&state(201)).unwrap();
        by_ref.drain_ref(|m, _| again += m.header.seq).unwrap();
        assert_eq!((again, by_ref.received()), (201, 201));
    }
    prefix.finish();
}

#[test]
fn recorder_sees_every_message_in_order() {
    let prefix = TestPrefix::new("rec");
    {
        let node = IpcNode::new(&prefix.config, "rec").unwrap();
        let mut tx = node.sender::<JointState>().unwrap();
        let mut stage = node.receiver::<JointState>().unwrap();
        let mut recorder = Receiver::<JointState>::with_buffer(&node, 1000).unwrap();
        for seq in 1..=500 {
            tx.send(&state(seq)).unwrap();
        }
        // The stage sees only the newest.
        assert_eq!(stage.latest().unwrap().unwrap().header.seq, 500);
        // The recorder sees all of them, oldest first.
        let first = recorder
            .wait_one(Duration::from_millis(100))
            .unwrap()
            .unwrap();
        assert_eq!(first.header.seq, 1);
        for seq in 2..=500 {
            let m = recorder.next().unwrap().expect("queued");
            assert_eq!(m.header.seq, seq);
            assert_eq!(m.q[1], seq as f64);
        }
        assert_eq!(recorder.next().unwrap(), None);
        assert_eq!(recorder.received(), 500);

        // wait_one wakes for a message from another thread and times out.
        let t0 = Instant::now();
        assert_eq!(recorder.wait_one(Duration::from_micros(300)).unwrap(), None);
        assert!(t0.elapsed() >= Duration::from_micros(300));
        let config = prefix.config.clone();
        let (got_tx, got_rx) = std::sync::mpsc::channel::<()>();
        let writer = std::thread::spawn(move || {
            let node = IpcNode::new(&config, "writer").unwrap();
            let mut tx = node.sender::<JointState>().unwrap();
            // Sent a little later, so the recorder is waiting when they come.
            std::thread::sleep(Duration::from_millis(10));
            tx.send(&state(501)).unwrap();
            tx.send(&state(502)).unwrap();
            // The publisher lives until the recorder has both.
            got_rx.recv_timeout(Duration::from_secs(10)).unwrap();
        });
        let a = recorder.wait_one(Duration::from_secs(5)).unwrap().unwrap();
        let b = recorder.wait_one(Duration::from_secs(5)).unwrap().unwrap();
        got_tx.send(()).unwrap();
        assert_eq!((a.header.seq, b.header.seq), (501, 502));
        writer.join().unwrap();
    }
    prefix.finish();
}

#[test]
fn recorder_buffer_overflows_oldest_first_and_is_bounded() {
    let prefix = TestPrefix::new("recov");
    {
        let node = IpcNode::new(&prefix.config, "recov").unwrap();
        let mut tx = node.sender::<ValveCommand>().unwrap();
        let mut recorder = Receiver::<ValveCommand>::with_buffer(&node, 16).unwrap();
        for seq in 1..=40 {
            let mut v = ValveCommand::default();
            v.header.seq = seq;
            tx.send(&v).unwrap();
        }
        let mut seen = Vec::new();
        while let Some(v) = recorder.next().unwrap() {
            seen.push(v.header.seq);
        }
        assert_eq!(seen, (25..=40).collect::<Vec<_>>());
        assert!(Receiver::<ValveCommand>::with_buffer(&node, 0).is_err());
        assert!(Receiver::<ValveCommand>::with_buffer(&node, MAX_BUFFER + 1).is_err());
        assert!(Receiver::<ValveCommand>::with_buffer(&node, MAX_BUFFER).is_ok());
        let total: u64 = flowbound_ipc::list_shm(&prefix.config.prefix)
            .unwrap()
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum();
        eprintln!("shared memory of one topic with one publisher: {total} bytes");
        assert!(total < 16 << 20, "{total} bytes");
    }
    prefix.finish();
}
