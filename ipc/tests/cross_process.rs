//! Cross-process tests: the test binary re-executes itself as a child
//! process (role chosen by an environment variable), which talks to the
//! parent over the same prefix.

use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::TestPrefix;
use flowbound_ipc::{IpcConfig, IpcNode, clean_stale, list_shm, remove_shm};
use flowbound_messages::{Header, SensorFrame, ValveCommand};

const ROLE_VAR: &str = "FLOWBOUND_IPC_TEST_ROLE";
const PREFIX_VAR: &str = "FLOWBOUND_IPC_TEST_PREFIX";
const MESSAGES: u64 = 100;

/// Runs this test binary again, executing only the `child_entry` test, with
/// the given role and prefix.
fn spawn_child(role: &str, prefix: &str) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args([
            "cross_process::child_entry",
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(ROLE_VAR, role)
        .env(PREFIX_VAR, prefix)
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn child")
}

/// The child's side. As a normal test (no role set) it does nothing.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(ROLE_VAR) else {
        return;
    };
    let config = IpcConfig::new(std::env::var(PREFIX_VAR).unwrap());
    match role.as_str() {
        "publisher" => publisher_child(&config),
        "crash" => {
            let node = IpcNode::new(&config, "crasher").unwrap();
            let mut tx = node.sender::<SensorFrame>().unwrap();
            let _rx = node.receiver::<ValveCommand>().unwrap();
            tx.send(&SensorFrame::default()).unwrap();
            // Die without running any destructor.
            std::process::abort();
        }
        other => panic!("unknown role {other}"),
    }
}

/// Publishes MESSAGES sensor frames, each after the parent acknowledged the
/// previous one with a valve command carrying the same sequence number.
fn publisher_child(config: &IpcConfig) {
    let node = IpcNode::new(config, "child").unwrap();
    let mut tx = node.sender::<SensorFrame>().unwrap();
    let mut ack = node.receiver::<ValveCommand>().unwrap();
    for seq in 1..=MESSAGES {
        let frame = SensorFrame {
            header: Header {
                seq,
                tick: seq - 1,
                published_ns: flowbound_ipc::monotonic_ns(),
                source_frame_ns: flowbound_ipc::monotonic_ns(),
                machine_hash: 0x5EED,
                joint_count: 4,
                reserved: 0,
            },
            encoder_counts: [seq as u32, 2, 3, 4, 0, 0, 0, 0],
            pump_flow_m3s: seq as f64 * 1e-4,
            valid: 1,
            ..SensorFrame::default()
        };
        tx.send(&frame).unwrap();
        // Wait for the acknowledgement of this very frame.
        loop {
            let reply = ack
                .wait(Duration::from_secs(5))
                .unwrap()
                .unwrap_or_else(|| panic!("no ack for {seq}"));
            if reply.header.seq == seq {
                break;
            }
        }
    }
}

#[test]
fn child_process_publishes_100_messages() {
    let prefix = TestPrefix::new("xp");
    {
        let node = IpcNode::new(&prefix.config, "parent").unwrap();
        let mut rx = node.receiver::<SensorFrame>().unwrap();
        let mut ack = node.sender::<ValveCommand>().unwrap();
        let mut child = spawn_child("publisher", &prefix.config.prefix);

        let mut expected = 1;
        while expected <= MESSAGES {
            let frame = rx
                .wait(Duration::from_secs(10))
                .unwrap()
                .unwrap_or_else(|| panic!("timed out waiting for frame {expected}"));
            assert_eq!(frame.header.seq, expected);
            assert_eq!(frame.encoder_counts, [expected as u32, 2, 3, 4, 0, 0, 0, 0]);
            assert_eq!(
                (frame.header.machine_hash, frame.header.joint_count),
                (0x5EED, 4)
            );
            assert_eq!(frame.pump_flow_m3s, expected as f64 * 1e-4);
            assert_eq!(frame.valid, 1);
            let mut reply = ValveCommand::neutral(Header::derived(&frame.header, expected));
            reply.valid = 1;
            ack.send(&reply).unwrap();
            expected += 1;
        }
        let status = child.wait().unwrap();
        assert!(status.success(), "child failed: {status}");
        assert_eq!(rx.received(), MESSAGES);
    }
    prefix.finish();
}

#[test]
fn crashed_child_leaves_files_that_cleanup_removes() {
    let prefix = TestPrefix::new("crash");
    let status = spawn_child("crash", &prefix.config.prefix).wait().unwrap();
    assert!(!status.success());
    let left = list_shm(&prefix.config.prefix).unwrap();
    assert!(left.len() > 1, "a crash leaves resources behind: {left:?}");
    // The dead node is found and its resources reclaimed.
    assert_eq!(clean_stale(&prefix.config).unwrap(), 1);
    assert_eq!(clean_stale(&prefix.config).unwrap(), 0);
    // A new node on the same prefix works after the cleanup.
    {
        let node = IpcNode::new(&prefix.config, "after").unwrap();
        let mut tx = node.sender::<SensorFrame>().unwrap();
        let mut rx = node.receiver::<SensorFrame>().unwrap();
        tx.send(&SensorFrame::default()).unwrap();
        assert!(rx.wait(Duration::from_millis(100)).unwrap().is_some());
    }
    prefix.finish();
}

#[test]
fn remove_shm_after_crash_removes_everything() {
    let prefix = TestPrefix::new("crash2");
    let status = spawn_child("crash", &prefix.config.prefix).wait().unwrap();
    assert!(!status.success());
    let left = list_shm(&prefix.config.prefix).unwrap();
    eprintln!("after crash: {left:#?}");
    let removed = remove_shm(&prefix.config.prefix).unwrap();
    assert_eq!(removed, left.len());
    prefix.finish();
}
