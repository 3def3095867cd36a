//! The real-I/O plants: the UDP hardware-in-the-loop bridge and the
//! CANopen/SocketCAN bridge, as [`PlantIo`]s of the same clock loop the
//! simulator runs, so sensing, ik, flow and valve cannot tell which one runs.
//!
//! Both keep to one rule when the machine's data stops: the frame goes out
//! marked invalid (the valve stage then commands neutral) and the bridge
//! itself sends neutral commands until valid data returns.

use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;

use flowbound_bridges::can_log::{CAN_LOG, CanLog, LoggedBus};
use flowbound_bridges::isobus::ClaimState;
use flowbound_bridges::udp_wire::{
    COMMAND_MAX_LEN, CommandDatagram, RECV_BUFFER_LEN, SensorReceiver, WireMachine,
};
use flowbound_bridges::{
    Bus, BusError, CanBridge, CanFrame, CanMachine, ConfigureError, MemBus, SocketCanBus,
};
use flowbound_bridges::{CanConfig, UdpClock, UdpConfig};
use flowbound_messages::{Header, SensorFrame, ValveCommand};
use flowbound_model::config::Config;
use flowbound_model::document::Document;
use flowbound_runtime::signals::StopToken;
use std::path::Path;

use flowbound_runtime::hist::LatencyHistogram;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::runner::StageError;

/// The bridges' own timing: command-to-next-sensor round trip and sensor
/// inter-arrival jitter, recorded into the I/O's two histograms
/// (`[round_trip, interarrival_jitter]`). No allocation.
struct LinkTiming {
    period_ns: u64,
    last_arrival_ns: Option<u64>,
    command_sent_ns: Option<u64>,
}

impl LinkTiming {
    fn new(period_ns: u64) -> Self {
        LinkTiming {
            period_ns,
            last_arrival_ns: None,
            command_sent_ns: None,
        }
    }

    /// A command went to the machine.
    fn command_sent(&mut self, now_ns: u64) {
        self.command_sent_ns = Some(now_ns);
    }

    /// Fresh sensor data arrived.
    fn arrived(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) {
        if let [round_trip, jitter, ..] = hists {
            if let Some(prev) = self.last_arrival_ns {
                jitter.record(now_ns.saturating_sub(prev).abs_diff(self.period_ns));
            }
            if let Some(sent) = self.command_sent_ns.take() {
                round_trip.record(now_ns.saturating_sub(sent));
            }
        }
        self.last_arrival_ns = Some(now_ns);
    }
}

/// The UDP bridge: sensor datagrams in, valve-command datagrams out.
pub struct UdpIo {
    socket: UdpSocket,
    peer: SocketAddr,
    receiver: SensorReceiver,
    buf: [u8; RECV_BUFFER_LEN],
    out: [u8; COMMAND_MAX_LEN],
    machine: WireMachine,
    seq: u32,
    clock: UdpClock,
    timeout_ns: u64,
    last: Option<SensorFrame>,
    last_valid_ns: Option<u64>,
    timing: LinkTiming,
    invalid_frames: u64,
    neutral_sent: u64,
    send_errors: u64,
}

impl UdpIo {
    /// Binds `bind` and sends to `peer`.
    pub fn new(
        config: &Config,
        udp: &UdpConfig,
        bind: SocketAddr,
        peer: SocketAddr,
    ) -> Result<Self, StageError> {
        let socket = UdpSocket::bind(bind)
            .map_err(|e| StageError::Setup(format!("cannot bind UDP {bind}: {e}")))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| StageError::Setup(format!("UDP {bind}: {e}")))?;
        let period_ns = (1e9 / config.control.rate_hz).round() as u64;
        let boom = config.boom();
        let machine = WireMachine::of(&boom);
        Ok(UdpIo {
            socket,
            peer,
            receiver: SensorReceiver::new(&config.sensors, machine).with_encoders(&boom.encoders),
            buf: [0; RECV_BUFFER_LEN],
            out: [0; COMMAND_MAX_LEN],
            machine,
            seq: 0,
            clock: udp.clock,
            timeout_ns: period_ns * udp.timeout_periods as u64,
            last: None,
            last_valid_ns: None,
            timing: LinkTiming::new(period_ns),
            invalid_frames: 0,
            neutral_sent: 0,
            send_errors: 0,
        })
    }

    fn send(&mut self, cmd: &ValveCommand) {
        self.seq = self.seq.wrapping_add(1);
        let datagram = CommandDatagram::from_command(cmd, self.machine, self.seq);
        if !datagram.valid {
            self.neutral_sent += 1;
        }
        let len = datagram.encode(&mut self.out);
        if self.socket.send_to(&self.out[..len], self.peer).is_err() {
            // The link is down (e.g. ICMP unreachable): the frame timeout handles it.
            self.send_errors += 1;
        }
    }

    /// Takes in every queued datagram; keeps the newest accepted.
    fn drain(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) {
        while let Ok((n, _from)) = self.socket.recv_from(&mut self.buf) {
            let Ok(d) = self.receiver.accept(&self.buf[..n]) else {
                continue;
            };
            self.timing.arrived(now_ns, hists);
            self.last = Some(d.to_frame());
            self.last_valid_ns = Some(now_ns);
        }
    }

    /// The period's frame: the last datagram's within the timeout, else
    /// invalid. `count`: an invalid one goes out and is counted (not while
    /// the clock waits for the machine's first data: those never go out).
    fn frame(&mut self, now_ns: u64, count: bool) -> SensorFrame {
        let fresh = self
            .last_valid_ns
            .is_some_and(|t| now_ns.saturating_sub(t) <= self.timeout_ns);
        match (fresh, self.last) {
            // Sample and hold within the timeout: the remote's clock is not ours.
            (true, Some(frame)) => frame,
            _ => {
                self.invalid_frames += u64::from(count);
                // The machine may come back restarted, counting from 1 again.
                self.receiver.reset_sequence();
                SensorFrame {
                    valid: 0,
                    ..Default::default()
                }
            }
        }
    }
}

impl PlantIo for UdpIo {
    fn histogram_names(&self) -> &'static [&'static str] {
        &["udp_round_trip", "udp_interarrival_jitter"]
    }

    fn first_frame(&mut self, now_ns: u64) -> SensorFrame {
        while let Ok((n, _)) = self.socket.recv_from(&mut self.buf) {
            if let Ok(d) = self.receiver.accept(&self.buf[..n]) {
                self.last = Some(d.to_frame());
                self.last_valid_ns = Some(now_ns);
            }
        }
        // Until the machine's data is valid, keep it neutral (it may have
        // answered once and gone quiet since).
        let frame = self.frame(now_ns, false);
        if frame.valid == 0 {
            self.send(&ValveCommand::neutral(Header::default()));
        }
        frame
    }

    fn command(&mut self, command: &ValveCommand, now_ns: u64, _hists: &mut [LatencyHistogram]) {
        self.send(command);
        self.timing.command_sent(now_ns);
    }

    fn next_frame(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        self.exchange(command, now_ns, hists)
    }

    fn wait_tick(&mut self, deadline_ns: u64, stop: &flowbound_runtime::signals::StopToken) {
        match self.clock {
            UdpClock::Own => flowbound_runtime::clock::sleep_until(deadline_ns, stop),
            UdpClock::Remote => {
                // Follow the remote: wake when its datagram arrives (or at the timeout).
                let now = flowbound_runtime::clock::monotonic_ns();
                let until = deadline_ns.max(now) + self.timeout_ns;
                let wait = until.saturating_sub(now);
                let ts = libc::timespec {
                    tv_sec: (wait / 1_000_000_000) as libc::time_t,
                    tv_nsec: (wait % 1_000_000_000) as libc::c_long,
                };
                let mut fd = libc::pollfd {
                    fd: self.socket.as_raw_fd(),
                    events: libc::POLLIN,
                    revents: 0,
                };
                // SAFETY: one pollfd on our socket, a timespec we own.
                unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
            }
        }
    }

    fn follows_remote(&self) -> bool {
        self.clock == UdpClock::Remote
    }

    fn counters(&self) -> Vec<(String, u64)> {
        let c = self.receiver.counters();
        vec![
            ("udp_accepted".into(), c.accepted),
            ("udp_dropped".into(), c.dropped()),
            ("udp_too_short".into(), c.too_short),
            ("udp_too_long".into(), c.too_long),
            ("udp_bad_magic".into(), c.bad_magic),
            ("udp_bad_version".into(), c.bad_version),
            ("udp_bad_checksum".into(), c.bad_checksum),
            ("udp_non_finite".into(), c.non_finite),
            ("udp_out_of_range".into(), c.out_of_range),
            ("udp_stale".into(), c.stale),
            ("udp_duplicate".into(), c.duplicate),
            ("udp_out_of_order".into(), c.out_of_order),
            ("udp_gaps".into(), c.gaps),
            ("udp_lost".into(), c.lost()),
            ("invalid_frames".into(), self.invalid_frames),
            ("neutral_commands_sent".into(), self.neutral_sent),
            ("send_errors".into(), self.send_errors),
        ]
    }
}

/// The CAN bus a [`CanIo`] talks on: a kernel SocketCAN interface, or the
/// in-process bus with the simulated boom behind it (`[can] interface = "sim"`).
pub enum AnyBus {
    /// A SocketCAN interface.
    Socket(SocketCanBus),
    /// The in-memory bus to [`CanMachine`].
    Mem(MemBus),
}

impl Bus for AnyBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        match self {
            AnyBus::Socket(b) => b.send(frame),
            AnyBus::Mem(b) => b.send(frame),
        }
    }
    fn try_recv(&mut self) -> Result<Option<CanFrame>, BusError> {
        match self {
            AnyBus::Socket(b) => b.try_recv(),
            AnyBus::Mem(b) => b.try_recv(),
        }
    }
}

/// The interface name that selects the in-process simulated CAN boom.
pub const SIM_INTERFACE: &str = "sim";

/// The CANopen/SocketCAN bridge: encoder TPDOs in, valve command frames
/// out (flowbound's or ISOBUS), every frame into the run's `can.log`.
pub struct CanIo {
    bridge: CanBridge<LoggedBus<AnyBus>>,
    /// The simulated boom on the other end of an in-memory bus, stepped once
    /// per period (`interface = "sim"`), else `None`.
    machine: Option<CanMachine<MemBus>>,
    positions_seen: u64,
    timing: LinkTiming,
    /// The run's `can.log` (its writer thread); dropped last.
    log: Option<CanLog>,
    /// Ends the run when the ISOBUS address is lost.
    stop: StopToken,
    lost_reported: bool,
    /// A command went out since the last tick ([`PlantIo::command`]).
    sent_this_period: bool,
    name: u64,
    source_address: u8,
}

/// The report's counter holding the NAME that won our ISOBUS address (0: none).
pub const CLAIM_WINNER_COUNTER: &str = "can_claim_lost_to_name";

/// What a lost ISOBUS address claim means, for the message.
fn lost_message_of(address: u8, name: u64, winner: u64) -> String {
    format!(
        "ISOBUS address {address} (0x{address:02X}) was claimed by a node with the lower \
         NAME {winner:#018x} (ours {name:#018x}): the bridge sent cannot-claim and commands \
         no valve any more"
    )
}

fn lost_message(can: &CanConfig, winner: u64) -> String {
    lost_message_of(can.source_address, can.name, winner)
}

impl CanIo {
    /// Opens `[can] interface` (or the simulated bus), starts `can.log` in
    /// `out`, claims the ISOBUS address (`valve_protocol = "isobus"`),
    /// configures and starts the encoder nodes. An encoder whose resolution
    /// is not the configured one is a configuration error (exit code 2);
    /// `stop` is requested when the ISOBUS address is lost during the run.
    pub fn open(
        config: &Config,
        can: &CanConfig,
        doc: &Document,
        out: &Path,
        stop: StopToken,
    ) -> Result<Self, StageError> {
        let setup = |e: String| StageError::Setup(e);
        let (bus, machine) = if can.interface == SIM_INTERFACE {
            let (ours, theirs) = MemBus::pair();
            let boom = config.boom();
            let q0 =
                flowbound_ik::start_pose(&boom, &config.ik).map_err(|e| setup(e.to_string()))?;
            let machine =
                CanMachine::new(config, can, q0, theirs).map_err(|e| setup(e.to_string()))?;
            (AnyBus::Mem(ours), Some(machine))
        } else {
            (
                AnyBus::Socket(
                    SocketCanBus::open(&can.interface).map_err(|e| setup(e.to_string()))?,
                ),
                None,
            )
        };
        let path = out.join(CAN_LOG);
        let log = CanLog::create(&path, &can.interface).map_err(|source| StageError::Io {
            path: path.clone(),
            source,
        })?;
        let bus = LoggedBus::new(bus, Some(log.handle()));
        let boom = config.boom();
        let mut bridge = CanBridge::new(can, &config.sensors, boom.joint_count, bus)
            .map_err(|e| setup(e.to_string()))?
            .with_encoders(&boom.encoders)
            .with_dead_zone(config.valves.dead_zone)
            .with_valve_flows(&boom.valve_a_limit_m3s, &boom.valve_b_limit_m3s);
        let mut machine = machine;
        let mut clock = flowbound_runtime::clock::monotonic_ns;
        // The far end runs while the bridge waits: the simulated machine
        // answers, a real bus is given a moment.
        let mut idle = |now: u64| match &mut machine {
            Some(m) => m.service(now),
            None => std::thread::sleep(std::time::Duration::from_micros(200)),
        };
        bridge
            .claim_address(clock())
            .map_err(|e| setup(format!("CAN: address claim: {e}")))?;
        let period_ms = 1e3 / config.control.rate_hz;
        match bridge.configure_encoders(period_ms, can.sdo_timeout_ms, &mut clock, &mut idle) {
            Ok(()) => {}
            Err(e @ ConfigureError::Resolution { .. }) => {
                return Err(StageError::Config(
                    doc.error("sensors.encoder_bits", e.to_string()),
                ));
            }
            Err(e) => return Err(setup(format!("CAN: configuring the encoders: {e}"))),
        }
        // ISOBUS: no command before the claim has settled (J1939-81).
        while let Some(ClaimState::Claiming(_)) = bridge.update_claim(clock()) {
            let now = clock();
            idle(now);
            let _ = bridge.drain(now);
        }
        if let Some(winner) = bridge.claim_lost() {
            return Err(setup(lost_message(can, winner)));
        }
        Ok(CanIo {
            bridge,
            machine,
            positions_seen: 0,
            timing: LinkTiming::new((1e9 / config.control.rate_hz).round() as u64),
            log: Some(log),
            stop,
            lost_reported: false,
            sent_this_period: false,
            name: can.name,
            source_address: can.source_address,
        })
    }

    fn read(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) -> SensorFrame {
        if let Some(m) = &mut self.machine {
            m.step(now_ns);
        }
        let mut frame = SensorFrame::default();
        // A failed read leaves the frame invalid; the counters say why.
        let _ = self.bridge.poll(now_ns, &mut frame);
        if !self.lost_reported
            && let Some(winner) = self.bridge.claim_lost()
        {
            // Once, on the fault: the valves are no longer ours to command.
            self.lost_reported = true;
            eprintln!(
                "flowbound-can-bridge: {}; stopping the run",
                lost_message_of(self.source_address, self.name, winner)
            );
            self.stop.request();
        }
        let positions = self.bridge.counters().positions;
        if positions > self.positions_seen && !hists.is_empty() {
            self.timing.arrived(now_ns, hists);
        }
        self.positions_seen = positions;
        frame
    }
}

/// A bridge's link to the machine, and the one policy both bridges follow
/// on it each period.
trait Link {
    /// Sends `command` to the machine now. No allocation.
    fn send_command(&mut self, command: &ValveCommand, now_ns: u64);
    /// Takes in what the machine sent and returns the period's frame
    /// (invalid when its data did not arrive). No allocation.
    fn read_frame(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) -> SensorFrame;

    /// The period's exchange: a command the watchdog made neutral (no valid
    /// command from the stack) goes out at once; then the frame is read,
    /// and while the machine's data is missing the valves are kept neutral
    /// (and their timeout heartbeat going) until it returns.
    fn exchange(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        if command.valid == 0 {
            self.send_command(command, now_ns);
        }
        let frame = self.read_frame(now_ns, hists);
        if frame.valid == 0 {
            self.send_command(&ValveCommand::neutral(Header::default()), now_ns);
        }
        frame
    }
}

impl Link for UdpIo {
    fn send_command(&mut self, command: &ValveCommand, _now_ns: u64) {
        self.send(command);
    }
    fn read_frame(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) -> SensorFrame {
        self.drain(now_ns, hists);
        self.frame(now_ns, true)
    }
}

impl Link for CanIo {
    fn send_command(&mut self, command: &ValveCommand, now_ns: u64) {
        let _ = self.bridge.send_command(command, now_ns);
    }
    fn read_frame(&mut self, now_ns: u64, hists: &mut [LatencyHistogram]) -> SensorFrame {
        self.read(now_ns, hists)
    }
}

impl PlantIo for CanIo {
    fn histogram_names(&self) -> &'static [&'static str] {
        &["can_round_trip", "can_interarrival_jitter"]
    }

    fn first_frame(&mut self, now_ns: u64) -> SensorFrame {
        let frame = self.read(now_ns, &mut []);
        if frame.valid == 0 {
            let _ = self
                .bridge
                .send_command(&ValveCommand::neutral(Header::default()), now_ns);
        }
        frame
    }

    fn command(&mut self, command: &ValveCommand, now_ns: u64, _hists: &mut [LatencyHistogram]) {
        let _ = self.bridge.send_command(command, now_ns);
        self.timing.command_sent(now_ns);
        self.sent_this_period = true;
    }

    fn next_frame(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        // The period's command came late, and the clock holds the last
        // one: the valves get that, so each gets a command every period
        // (an ISOBUS valve is commanded cyclically, not on change).
        if command.valid != 0 && !self.sent_this_period {
            let _ = self.bridge.send_command(command, now_ns);
        }
        self.sent_this_period = false;
        self.exchange(command, now_ns, hists)
    }

    fn counters(&self) -> Vec<(String, u64)> {
        let c = self.bridge.counters();
        vec![
            ("can_received".into(), c.received),
            ("can_positions".into(), c.positions),
            ("can_heartbeats".into(), c.heartbeats),
            ("can_unknown_id".into(), c.unknown_id),
            ("can_bad_length".into(), c.bad_length),
            ("can_bad_value".into(), c.bad_value),
            ("can_boot_ups".into(), c.boot_ups),
            ("can_commands_sent".into(), c.commands_sent),
            ("neutral_commands_sent".into(), c.neutral_commands),
            ("invalid_frames".into(), c.invalid_frames),
            ("send_errors".into(), c.send_errors),
            ("recv_errors".into(), c.recv_errors),
            ("can_emcy".into(), c.emcy),
            ("can_estimated_flows".into(), c.estimated_flows),
            ("can_network".into(), c.network),
            ("can_claims_sent".into(), c.claims_sent),
            ("can_requests_answered".into(), c.requests_answered),
            ("can_claims_defended".into(), c.claims_defended),
            ("can_claim_lost".into(), c.claim_lost),
            (
                CLAIM_WINNER_COUNTER.into(),
                self.bridge.claim_lost().unwrap_or(0),
            ),
            ("can_commands_withheld".into(), c.commands_withheld),
            ("can_sdo_transfers".into(), c.sdo_transfers),
            (
                "can_log_written".into(),
                self.log.as_ref().map_or(0, CanLog::written),
            ),
            (
                "can_log_dropped".into(),
                self.log.as_ref().map_or(0, CanLog::dropped),
            ),
        ]
    }
}

impl Drop for CanIo {
    fn drop(&mut self) {
        // A lost claim left the valves to the ECU: the simulated machine runs
        // on until its own timeout has blocked them, into can.log.
        if let (Some(_), Some(m)) = (self.bridge.claim_lost(), &mut self.machine) {
            let bridge = &mut self.bridge;
            let mut clock = flowbound_runtime::clock::monotonic_ns;
            m.outlive(&mut clock, &mut |now| {
                let _ = bridge.drain(now);
            });
        }
        // Everything still queued goes into can.log before the file closes.
        if let Some(log) = self.log.take()
            && let Err(e) = log.finish()
        {
            eprintln!("flowbound-can-bridge: can.log: {e}");
        }
    }
}
