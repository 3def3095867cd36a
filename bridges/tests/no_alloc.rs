//! Checks the crate's real-time rule: after construction, the per-cycle
//! functions (encode, decode, accept, poll, send_command, step, and the UDP
//! machine's period loop) never allocate. A counting global allocator
//! counts allocations per thread.

use std::cell::Cell;
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use flowbound_bridges::CanConfig;
use flowbound_bridges::udp_wire::{COMMAND_MAX_LEN, RECV_BUFFER_LEN, SENSOR_MAX_LEN, WireMachine};
use flowbound_bridges::{
    Bus, CanBridge, CanFrame, CanMachine, CommandDatagram, CommandReceiver, MemBus, SensorDatagram,
    SensorReceiver, run_machine_sim,
};
use flowbound_messages::{SensorFrame, ValveCommand};
use flowbound_model::Config;

#[global_allocator]
static GLOBAL: flowbound_sys::alloc::CountingAlloc = flowbound_sys::alloc::CountingAlloc;

/// This thread's allocations: parallel tests do not disturb the count.
fn allocations() -> u64 {
    flowbound_sys::alloc::thread_allocations()
}

fn moving() -> ValveCommand {
    ValveCommand {
        spool: [0.3, -0.4, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0],
        valid: 1,
        ..ValveCommand::default()
    }
}

#[test]
fn the_counter_sees_allocations() {
    let before = allocations();
    let v: Vec<u64> = Vec::with_capacity(16);
    assert_eq!(allocations() - before, 1);
    drop(v);
}

#[test]
fn wire_format_does_not_allocate() {
    let config = Config::embedded_default();
    let machine = WireMachine::of(&config.boom());
    let mut srx = SensorReceiver::new(&config.sensors, machine);
    let mut crx = CommandReceiver::new(machine);
    let mut sbuf = [0u8; SENSOR_MAX_LEN];
    let mut cbuf = [0u8; COMMAND_MAX_LEN];
    let garbage = [0xA5u8; RECV_BUFFER_LEN];
    let frame = SensorFrame {
        valid: 1,
        pump_flow_valid: 1,
        pump_flow_m3s: 0.001,
        ..SensorFrame::default()
    };
    let before = allocations();
    for seq in 1..10_000u32 {
        let n = SensorDatagram::from_frame(&frame, machine, seq, u64::from(seq)).encode(&mut sbuf);
        let sensor = &sbuf[..n];
        assert!(srx.accept(sensor).is_ok());
        assert!(srx.accept(sensor).is_err()); // stale
        assert!(srx.accept(&garbage).is_err());
        assert!(srx.accept(&sensor[..10]).is_err());
        let n = CommandDatagram::from_command(&moving(), machine, seq).encode(&mut cbuf);
        let command = &cbuf[..n];
        let d = crx.accept(command).unwrap();
        assert_eq!(d.to_command().valid, 1);
        assert!(crx.accept(sensor).is_err());
        let _ = srx.accept(command).map(|d| d.to_frame());
    }
    assert_eq!(allocations() - before, 0);
}

#[test]
fn can_bridge_and_machine_do_not_allocate() {
    let config = Config::embedded_default();
    let (a, b) = MemBus::pair();
    let mut injector = b.clone();
    let mut bridge = CanBridge::new(&CanConfig::default(), &config.sensors, 4, a).unwrap();
    let mut machine =
        CanMachine::new(&config, &CanConfig::default(), config.boom().q_home, b).unwrap();
    let mut frame = SensorFrame::default();
    bridge.start().unwrap();
    let ms = 1_000_000;
    // Warm up, then count.
    for t in 0..10 {
        machine.step(t * ms);
        bridge.poll(t * ms, &mut frame).unwrap();
        bridge.send_command(&moving(), t * ms).unwrap();
    }
    let before = allocations();
    for t in 10..2_000 {
        machine.step(t * ms);
        if t % 7 == 0 {
            injector
                .send(&CanFrame::new(0x3A5, &[1, 2]).unwrap())
                .unwrap();
        }
        bridge.poll(t * ms, &mut frame).unwrap();
        // Commands stop for a while: the valve times out, and recovers.
        if !(500..800).contains(&t) {
            bridge.send_command(&moving(), t * ms).unwrap();
        }
    }
    assert_eq!(allocations() - before, 0);
    assert_eq!(frame.valid, 1);
    assert!(bridge.counters().unknown_id > 0);
    assert_eq!(machine.counters().valve_timeouts, 1);
}

#[test]
fn udp_machine_loop_does_not_allocate() {
    let config = Config::embedded_default();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let peer_addr = peer.local_addr().unwrap();
    let machine_addr = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();

    let stop = Arc::new(AtomicBool::new(false));
    let in_loop = Arc::new(AtomicU64::new(0));
    let q0 = config.boom().q_home;
    let handle = {
        let (stop, in_loop, config) = (stop.clone(), in_loop.clone(), config.clone());
        std::thread::spawn(move || {
            // `stop` runs on the machine's thread once per period: the first
            // call is after set-up, so the count from then on is the loop's.
            let base = Cell::new(None::<u64>);
            let check = || {
                let now = allocations();
                let first = base.get().unwrap_or(now);
                base.set(Some(first));
                in_loop.store(now - first, Ordering::Relaxed);
                stop.load(Ordering::Relaxed)
            };
            run_machine_sim(&config, q0, machine_addr, peer_addr, &check)
        })
    };
    let mut buf = [0u8; RECV_BUFFER_LEN];
    let mut out = [0u8; COMMAND_MAX_LEN];
    let machine = WireMachine::of(&config.boom());
    let mut seq = 0;
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(300) {
        if peer.recv_from(&mut buf).is_ok() {
            seq += 1;
            let n = CommandDatagram::from_command(&moving(), machine, seq).encode(&mut out);
            peer.send_to(&out[..n], machine_addr).unwrap();
            if seq % 50 == 0 {
                peer.send_to(b"junk datagram", machine_addr).unwrap();
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    let stats = handle.join().unwrap().unwrap();
    assert!(stats.periods > 100, "{stats:?}");
    assert!(stats.commands.accepted > 50, "{stats:?}");
    assert!(stats.commands.bad_magic > 0, "{stats:?}");
    assert_eq!(
        in_loop.load(Ordering::Relaxed),
        0,
        "allocations in the period loop"
    );
}
