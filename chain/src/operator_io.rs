//! Operator mode's input on the clock: the operator's stick read each
//! period, as the sensors are, turned into the tick's [`OperatorDemand`]
//! (the deadman and timeout, then the stick's shaping and rate limit:
//! `flowbound-operator`), which the clock publishes before the tick's
//! frame. The operator's input is the host's, like the sensor frames: it is
//! recorded (`/raw/operator_demand`) and `resim` replays the stages from it.
//!
//! Sources: a stick file (`source = "file"`: each period's sample from the
//! file at the tick's path time, so a file run is the same on any host); a
//! Linux evdev device (`source = "evdev"`: its `input_event` records read
//! without blocking each period; any stream of them works — a FIFO in the
//! tests); and the terminal (`source = "keyboard"`): the launcher, which
//! holds the terminal, puts it in raw mode and forwards its bytes into the
//! run folder's FIFO [`KEYS_FIFO`], which the clock reads without blocking
//! each period (keys held move the tool); and a remote operator station
//! (`source = "zenoh"`): the Zenoh bridge forwards the station's samples
//! its guard accepted as [`OperatorStick`]s, and the clock takes the newest
//! each period without waiting. A station gone silent is a stick gone
//! silent: the gate's timeout stops the demand.

use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;

use flowbound_ipc::{IpcConfig, IpcNode, Receiver};
use flowbound_messages::{OperatorDemand, OperatorStick, SensorFrame, Topic, ValveCommand};
use flowbound_model::config::{OperatorConfig, OperatorFrame, OperatorSource};
use flowbound_operator::demand::Operator;
use flowbound_operator::evdev::{AbsAxis, DeviceMap, EvdevDecoder};
use flowbound_operator::file::StickFile;
use flowbound_operator::gate::{Deadman, Gate};
use flowbound_operator::stick::{AxisShape, Stick};
use flowbound_operator::{AXIS_COUNT, StickSample};
use flowbound_runtime::hist::LatencyHistogram;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::runner::StageError;
use flowbound_stage::{StateError, StateReader, StateWriter};

/// Bytes read from an evdev device per period at most (a burst of 170
/// events; the rest waits for the next period).
const EVDEV_READ: usize = 24 * 170;

/// The run folder's FIFO the launcher forwards the terminal's bytes into
/// (`source = "keyboard"`).
pub const KEYS_FIFO: &str = "operator-keys";

/// How long a key counts as held after its last byte, s: past a terminal's
/// autorepeat delay (0.25–0.6 s), so a held key moves without a gap.
const KEY_HOLD_S: f64 = 0.7;

/// Bytes read from the keys FIFO per period at most.
const KEYS_READ: usize = 256;

/// Where the samples come from.
enum Source {
    File(StickFile),
    Keyboard {
        fifo: std::fs::File,
        keyboard: flowbound_operator::keyboard::Keyboard,
        buf: Box<[u8; KEYS_READ]>,
    },
    Evdev {
        device: std::fs::File,
        decoder: EvdevDecoder,
        buf: Box<[u8; EVDEV_READ]>,
    },
    Zenoh {
        // Boxed: the ports are large beside the other sources.
        sticks: Box<Receiver<OperatorStick>>,
        machine_hash: u64,
        _node: Box<IpcNode>,
    },
}

/// The operator: its source and what its samples become.
pub struct OperatorInput {
    source: Source,
    operator: Operator,
    frame: OperatorFrame,
    dt_s: f64,
    held: StickSample,
}

fn setup(e: String) -> StageError {
    StageError::Setup(e)
}

impl OperatorInput {
    /// The operator of `[operator]` for the stage of `env` (its control
    /// period; its run folder, where the keyboard's FIFO is; its iceoryx2
    /// prefix, where the bridge forwards a remote station's samples): the
    /// source opened, the stick built. A source that cannot be opened is a
    /// start-up error naming it.
    pub fn open(
        op: &OperatorConfig,
        env: &flowbound_runtime::runner::StageEnv,
    ) -> Result<Self, StageError> {
        let (dt_s, out) = (env.ctx.boom.dt_s, env.out.as_path());
        let axes = op.axes.get();
        let shapes: [AxisShape; AXIS_COUNT] = std::array::from_fn(|i| AxisShape {
            dead_band: axes[i].dead_band,
            expo: axes[i].expo,
            max_speed: axes[i].max_speed,
            invert: axes[i].invert,
        });
        let stick =
            Stick::new(shapes, op.max_accel).map_err(|e| setup(format!("operator: {e}")))?;
        let source = match op.source {
            OperatorSource::File => {
                let path = op
                    .file_path
                    .as_ref()
                    .ok_or_else(|| setup("operator.file: missing".into()))?;
                let text = std::fs::read_to_string(path)
                    .map_err(|e| setup(format!("operator.file {}: {e}", path.display())))?;
                let file = StickFile::parse(&text)
                    .map_err(|e| setup(format!("operator.file {}: {e}", path.display())))?;
                Source::File(file)
            }
            OperatorSource::Evdev => {
                let name = op.device.as_deref().unwrap_or_default();
                let device = std::fs::OpenOptions::new()
                    .read(true)
                    .custom_flags(libc::O_NONBLOCK)
                    .open(name)
                    .map_err(|e| setup(format!("operator.device {name}: {e}")))?;
                let map = DeviceMap {
                    axes: std::array::from_fn(|i| {
                        axes[i].code.map(|c| AbsAxis {
                            code: c.0,
                            min: axes[i].min.unwrap_or(-32768),
                            max: axes[i].max.unwrap_or(32767),
                        })
                    }),
                    enable: op.enable_button.map_or(0x137, |b| b.0),
                };
                Source::Evdev {
                    device,
                    decoder: EvdevDecoder::new(map),
                    buf: Box::new([0; EVDEV_READ]),
                }
            }
            OperatorSource::Keyboard => {
                let path = out.join(KEYS_FIFO);
                let fifo = std::fs::OpenOptions::new()
                    .read(true)
                    .custom_flags(libc::O_NONBLOCK)
                    .open(&path)
                    .map_err(|e| {
                        setup(format!("operator: the keys FIFO {}: {e}", path.display()))
                    })?;
                Source::Keyboard {
                    fifo,
                    keyboard: flowbound_operator::keyboard::Keyboard::new(KEY_HOLD_S),
                    buf: Box::new([0; KEYS_READ]),
                }
            }
            OperatorSource::Zenoh => {
                let ipc = |e: flowbound_ipc::IpcError| {
                    setup(format!("operator: the remote station's samples: {e}"))
                };
                let node =
                    IpcNode::new(&IpcConfig::new(env.prefix.clone()), "operator").map_err(ipc)?;
                Source::Zenoh {
                    sticks: Box::new(Receiver::polling(&node, 1).map_err(ipc)?),
                    machine_hash: env.ctx.boom.machine_hash,
                    _node: Box::new(node),
                }
            }
        };
        // Re-arming (stick centred since the enable) where the enable is a
        // separate input; a held key is both the motion and the enable.
        let centre = axes
            .iter()
            .map(|a| a.dead_band)
            .fold(f64::INFINITY, f64::min);
        let centre = (op.source != OperatorSource::Keyboard).then_some(centre);
        let deadman = Deadman::new(op.timeout_ms * 1e-3, centre);
        Ok(OperatorInput {
            source,
            operator: Operator::new(stick, deadman, dt_s),
            frame: op.frame,
            dt_s,
            held: StickSample::default(),
        })
    }

    /// The sample that arrived in the period of `tick`, if one did.
    fn arrived(&mut self, tick: u64) -> Option<StickSample> {
        match &mut self.source {
            Source::File(file) => file.sample_every_period(tick as f64 * self.dt_s),
            Source::Evdev {
                device,
                decoder,
                buf,
            } => {
                let mut latest = None;
                // Non-blocking: what is there now; EAGAIN ends it.
                while let Ok(n) = device.read(&mut buf[..]) {
                    if n == 0 {
                        break;
                    }
                    decoder.feed(&buf[..n], |s| latest = Some(s));
                }
                latest
            }
            Source::Keyboard {
                fifo,
                keyboard,
                buf,
            } => {
                let now_s = tick as f64 * self.dt_s;
                while let Ok(n) = fifo.read(&mut buf[..]) {
                    if n == 0 {
                        break;
                    }
                    keyboard.feed(&buf[..n], now_s);
                }
                keyboard.sample(now_s)
            }
            // The newest the bridge forwarded since the last period, never
            // waiting; one for another machine, or not finite, is none.
            Source::Zenoh {
                sticks,
                machine_hash,
                ..
            } => match sticks.latest() {
                Ok(Some(m)) if m.header.machine_hash == *machine_hash && m.is_finite() => {
                    Some(StickSample {
                        axes: m.axes,
                        enable: m.enable != 0,
                    })
                }
                _ => None,
            },
        }
    }

    /// The demand of `tick` into `out` (header left for the clock).
    pub fn demand(&mut self, tick: u64, out: &mut OperatorDemand) {
        let arrived = self.arrived(tick);
        if let Some(s) = arrived {
            self.held = s;
        }
        let d = self
            .operator
            .step(tick as f64 * self.dt_s, arrived.as_ref());
        *out = OperatorDemand {
            header: out.header,
            velocity: d.velocity,
            axes: self.held.axes,
            enable: u32::from(self.held.enable),
            gate: match d.gate {
                Gate::Moving => 0,
                Gate::Stopped(why) => why as u32,
            },
            frame: match self.frame {
                OperatorFrame::Base => 0,
                OperatorFrame::Boom => 1,
            },
            reserved: 0,
            input_age_s: d.input_age_s.unwrap_or(0.0),
        };
    }
}

/// A plant I/O with an operator: every call goes to `inner`; the clock
/// asks it for the operator's demand too.
pub struct WithOperator {
    inner: Box<dyn PlantIo>,
    operator: OperatorInput,
}

impl WithOperator {
    /// `inner` with `operator`'s input.
    pub fn new(inner: Box<dyn PlantIo>, operator: OperatorInput) -> Self {
        WithOperator { inner, operator }
    }
}

impl PlantIo for WithOperator {
    fn histogram_names(&self) -> &'static [&'static str] {
        self.inner.histogram_names()
    }
    fn first_frame(&mut self, now_ns: u64) -> SensorFrame {
        self.inner.first_frame(now_ns)
    }
    fn hold_frame(&mut self, now_ns: u64) -> SensorFrame {
        self.inner.hold_frame(now_ns)
    }
    fn command(&mut self, command: &ValveCommand, now_ns: u64, hists: &mut [LatencyHistogram]) {
        self.inner.command(command, now_ns, hists)
    }
    fn next_frame(
        &mut self,
        command: &ValveCommand,
        now_ns: u64,
        hists: &mut [LatencyHistogram],
    ) -> SensorFrame {
        self.inner.next_frame(command, now_ns, hists)
    }
    fn skip_periods(&mut self, command: &ValveCommand, periods: u64) {
        self.inner.skip_periods(command, periods)
    }
    fn wait_tick(&mut self, deadline_ns: u64, stop: &flowbound_runtime::signals::StopToken) {
        self.inner.wait_tick(deadline_ns, stop)
    }
    fn follows_remote(&self) -> bool {
        self.inner.follows_remote()
    }
    fn safe_stop(&mut self, now_ns: u64) {
        self.inner.safe_stop(now_ns)
    }
    fn counters(&self) -> Vec<(String, u64)> {
        self.inner.counters()
    }
    // The plant's state for keyframes: without these an operator run's
    // simulated boom wrote none, and what a ring left of a shift could not
    // be replayed. The operator's own input needs none: resim takes the
    // demands the recording holds.
    fn has_state(&self) -> bool {
        self.inner.has_state()
    }
    fn save_state(&self, w: &mut StateWriter<'_>) {
        self.inner.save_state(w)
    }
    fn restore_state(&mut self, r: &mut StateReader<'_>) -> Result<(), StateError> {
        self.inner.restore_state(r)
    }
    fn operator_demand(&mut self, tick: u64, out: &mut OperatorDemand) -> bool {
        self.operator.demand(tick, out);
        true
    }
    fn has_operator(&self) -> bool {
        true
    }
}
