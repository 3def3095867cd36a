//! The `flowbound` command: thin glue over the library.
//!
//! Exit codes: 0 success; 2 bad usage or invalid configuration; 1 runtime failure.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use flowbound::config::FileConfig;
use flowbound::report;
use flowbound::simulate::{self, mode_name};
use flowbound_flow::Mode;
use flowbound_model::config::{Config, ConfigError, DEFAULT_NAME, DEFAULT_TOML, PlantKind};
use flowbound_runtime::config::Deployment;
use flowbound_zenoh::config::ZENOH_DEFAULT_LISTEN;

/// Flow-bounded trajectory scaling for hydraulic manipulators.
#[derive(Parser)]
#[command(
    name = "flowbound",
    version,
    about,
    after_help = "Examples:\n  flowbound launch                      # the stack on the simulated X88 boom, results in runs/launch-*\n  flowbound simulate                    # the same chain offline, scaled and unscaled\n  flowbound report runs/launch-XXXX     # rebuild summary and figures from run.mcap\n  flowbound resim runs/launch-XXXX      # replay the run bit for bit\n\n`flowbound help COMMAND` shows each command's options and defaults."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the five stages in order in one process (no IPC), deterministic.
    #[command(
        after_help = "Example:\n  flowbound simulate --mode scaled --out /tmp/sim   # trace.csv, summary.json, run.mcap, figures"
    )]
    Simulate(SimulateArgs),
    /// Run the five-process real-time stack over iceoryx2 (the main job).
    #[command(
        after_help = "Examples:\n  flowbound launch                                   # default boom, until the path completes\n  flowbound launch --deployment threads --duration 5 --out /tmp/run\n  flowbound launch --live                            # and watch it in Foxglove at ws://127.0.0.1:8765\n\nThe first line says the deployment, the real-time state and where the results go;\nthe run folder gets report.json, run.mcap, trace.csv, the .hlog histograms and the\nfigures (latency.png among them)."
    )]
    Launch(LaunchArgs),
    /// The boom simulator behind a UDP socket: a stand-in for the real machine
    /// at the other end of `launch --plant udp`.
    #[command(
        after_help = "Example (two terminals):\n  flowbound machine-sim --bind 127.0.0.1:9100 --peer 127.0.0.1:9101\n  flowbound launch --plant udp --udp-bind 127.0.0.1:9101 --udp-peer 127.0.0.1:9100"
    )]
    MachineSim(MachineSimArgs),
    /// The offline time-optimal reference: the flow-limited velocity curve
    /// along the path and the minimum-time profile (`[scaling]`); with
    /// `--compare`, the paper's scaling and the look-ahead against it.
    #[command(
        after_help = "Example:\n  flowbound plan --compare --out /tmp/plan   # plan.png, compare.md, s_dot_compare.png"
    )]
    Plan(PlanArgs),
    /// Rebuild a run's summary.json and plots from its recording (run.mcap).
    /// A damaged recording is reported as far as it is readable, then exits 2.
    #[command(
        after_help = "Example:\n  flowbound report runs/launch-XXXX   # summary.json and the figures, latency.png from the .hlog files"
    )]
    Report {
        /// A run folder (with run.mcap) or a .mcap file.
        target: PathBuf,
    },
    /// Replay a recorded run through the same stage code (and, for the
    /// simulated boom, the same plant model) and compare every output with
    /// the recording, bit for bit. Exit 0 equal, 1 mismatch, 2 bad input.
    #[command(
        after_help = "Examples:\n  flowbound resim runs/launch-XXXX                          # every stage, every call\n  flowbound resim runs/launch-XXXX --config other.toml      # what if: the first decision that differs"
    )]
    Resim(ResimArgs),
    /// Stream a recording to the live Foxglove WebSocket server, starting
    /// when the first viewer connects.
    #[command(
        after_help = "Example:\n  flowbound replay runs/launch-XXXX/run.mcap --speed 2   # then open ws://127.0.0.1:8765 in Foxglove"
    )]
    Replay(ReplayArgs),
    /// Watch a run over Zenoh (its bridge: `launch --zenoh`): path progress,
    /// total flow against the limit, s_dot, missed deadlines, latencies.
    /// Exits 0 when the run ends, 1 when it is lost or never appears.
    #[command(
        after_help = "Example:\n  flowbound launch --zenoh-listen tcp/0.0.0.0:7447      # on the machine\n  flowbound monitor --connect tcp/BOOM-HOST:7447        # anywhere"
    )]
    Monitor(MonitorArgs),
    /// Send a run a lower supply limit or a stop request over Zenoh (the
    /// bridge's guarded inputs), or drive it as a remote operator station
    /// (`--operator`, for `[operator] source = "zenoh"`).
    #[command(
        after_help = "Examples:\n  flowbound remote --run launch-XXXX limit 60\n  flowbound remote --run launch-XXXX stop --reason \"operator\"\n  flowbound remote --run launch-XXXX --operator file:stick.csv --rate-hz 50"
    )]
    Remote(RemoteArgs),
    /// Share one pump among several stacks (`[pump_share]`) and demand
    /// profiles: each period every consumer's share of the supply, their
    /// sum in force never above it. Runs until Ctrl-C or `--duration`.
    #[command(
        after_help = "Example (three terminals):\n  flowbound arbiter --config config/shared-pump.toml --out /tmp/pump\n  flowbound launch --config config/x88-shared.toml --out /tmp/x88\n  flowbound launch --config config/patu-shared.toml --out /tmp/patu\n\nThe output folder gets arbiter.csv (every period: each consumer's requirement,\ngrant, acknowledgement, liveness, draw) and arbiter.json (the summary)."
    )]
    Arbiter(ArbiterArgs),
    /// Check a configuration file and exit (0 valid, 2 invalid).
    #[command(
        after_help = "Example:\n  flowbound print-config > my.toml && flowbound check-config my.toml"
    )]
    CheckConfig {
        /// The file to check.
        file: PathBuf,
    },
    /// Print the embedded default configuration (config/x88.toml).
    PrintConfig,
    /// One process of the stack, as `launch` starts it: `flowbound stage
    /// NAME ARGS…` with NAME one of plant, udp-bridge, can-bridge, sensing,
    /// ik, flow, valve, stack, zenoh-bridge, bare-chain (one binary for all
    /// of them).
    #[command(hide = true)]
    Stage {
        /// The process.
        name: String,
        /// Its own command line (`--config`, `--prefix`, `--out`, …).
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<std::ffi::OsString>,
    },
}

/// The stage processes count their own allocations (the report's
/// `steady_state_allocations` must be 0): the counting allocator, per thread.
#[global_allocator]
static ALLOC: flowbound_runtime::alloc::CountingAlloc = flowbound_runtime::alloc::CountingAlloc;

/// `flowbound stage NAME ARGS…`: runs that process of the stack.
fn stage_cmd(name: &str, args: &[std::ffi::OsString]) -> ExitCode {
    let argv: Vec<std::ffi::OsString> = std::iter::once(format!("flowbound-{name}").into())
        .chain(args.iter().cloned())
        .collect();
    if let Some(code) = flowbound_chain::stages::builtin_main(name, argv.clone()) {
        return code;
    }
    match name {
        "zenoh-bridge" => flowbound_zenoh::cli::bridge_main_from(argv),
        flowbound_chain::pump_share::PUMP_SHARE_STAGE => {
            flowbound_chain::pump_share::share_main_from(argv)
        }
        flowbound_zenoh::pump::PUMP_BRIDGE_STAGE => flowbound_zenoh::pump::consumer_main_from(argv),
        // The benchmarks' baseline: the transport alone, no stage logic.
        "bare-chain" => {
            flowbound_ipc::bare_chain::main_from(&["stage", "bare-chain"], args.to_vec())
        }
        other => {
            eprintln!(
                "flowbound stage: no stage `{other}` (plant, udp-bridge, can-bridge, sensing, ik, flow, valve, stack, zenoh-bridge, pump-share, pump-bridge, bare-chain)"
            );
            ExitCode::from(2)
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Both,
    Scaled,
    Unscaled,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// Configuration file (default: the embedded X88 boom).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Which runs to do.
    #[arg(long, value_enum, default_value = "both")]
    mode: ModeArg,
    /// Output folder (default: a new folder under runs/).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args)]
struct ResimArgs {
    /// A run folder (with run.mcap) or a .mcap file.
    target: PathBuf,
    /// Replay the recorded inputs through this configuration instead (what
    /// if): reports where the outputs diverge.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Replay only this stage (plant, sensing, ik, flow, valve).
    #[arg(long)]
    stage: Option<String>,
    /// Start from each stage's first keyframe at or after this time of the
    /// path: seconds, or with a unit (90s, 50m, 1.5h).
    #[arg(long, value_parser = flowbound::resim::parse_time)]
    from: Option<f64>,
}

#[derive(clap::Args)]
struct ReplayArgs {
    /// The recording.
    file: PathBuf,
    /// Where to serve it (loopback unless told otherwise).
    #[arg(long, default_value = DEFAULT_LIVE)]
    live: std::net::SocketAddr,
    /// Playback speed: 1 is the recorded pace, 10 ten times faster.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
}

#[derive(clap::Args)]
struct MonitorArgs {
    /// The run (its `[zenoh] run_name`; by default the run folder's name);
    /// default: the first run heard of.
    run: Option<String>,
    /// Where the run's bridge listens (or a Zenoh router).
    /// (Repeat for more than one.)
    #[arg(long, value_name = "ENDPOINT", default_value = ZENOH_DEFAULT_LISTEN)]
    connect: Vec<String>,
    /// Redraws per second.
    #[arg(long, default_value_t = 5.0)]
    refresh_hz: f64,
    /// How long to wait for the run to appear, s.
    #[arg(long, default_value_t = 30.0)]
    wait: f64,
}

#[derive(clap::Args)]
struct ArbiterArgs {
    /// The arbiter's file: `[arbiter]` and its `[[consumer]]`s.
    #[arg(long)]
    config: PathBuf,
    /// Output folder (default `runs/arbiter-NAME`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Stay SCHED_OTHER (by default the loop asks for SCHED_FIFO 80 and
    /// runs on, with a warning, where the system refuses).
    #[arg(long)]
    no_rt: bool,
}

#[derive(clap::Args)]
struct RemoteArgs {
    /// The run to send to.
    #[arg(long)]
    run: String,
    /// Where the run's bridge listens (or a Zenoh router).
    /// (Repeat for more than one.)
    #[arg(long, value_name = "ENDPOINT", default_value = ZENOH_DEFAULT_LISTEN)]
    connect: Vec<String>,
    /// Be a remote operator station instead: stream stick samples from
    /// SOURCE, `file:PATH` (a stick CSV, as `[operator] source = "file"`
    /// reads, its times from the station's start).
    #[arg(long, value_name = "SOURCE")]
    operator: Option<String>,
    /// The operator station's samples per second (its stick's rate; keep
    /// it well above 1000 / `[operator] timeout_ms`).
    #[arg(long, default_value_t = 50.0, requires = "operator")]
    rate_hz: f64,
    /// What to send.
    #[command(subcommand)]
    what: Option<RemoteCommand>,
}

#[derive(Subcommand)]
enum RemoteCommand {
    /// A supply limit, l/min: the run's flow is bounded by the smaller of
    /// it and the configured limit (it can only lower it).
    Limit {
        /// The limit, l/min (0 ≤ limit ≤ the configured pump limit).
        #[arg(allow_negative_numbers = true)]
        lpm: f64,
        /// Who asks (shows in the bridge's log).
        #[arg(long)]
        source: Option<String>,
    },
    /// Stop the run, as Ctrl-C on its machine would.
    Stop {
        /// Why (recorded in the run's report).
        #[arg(long)]
        reason: Option<String>,
    },
}

/// Where the live view is served unless told otherwise: loopback only.
const DEFAULT_LIVE: &str = "127.0.0.1:8765";

#[derive(clap::Args)]
struct PlanArgs {
    /// Configuration file (default: the embedded X88 boom).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder (default: a new folder under runs/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also simulate pointwise and look-ahead (factor 1 and 1.5) and compare.
    #[arg(long)]
    compare: bool,
}

#[derive(clap::Args)]
struct LaunchArgs {
    /// Configuration file (default: the embedded X88 boom).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run folder (default: a new folder under runs/).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Real time even where the configuration says `[stack] realtime = false`:
    /// SCHED_FIFO priorities per stage, mlockall, the cpu_dma_latency hold
    /// (one line says what the system refused, and the run goes on).
    #[arg(long, conflicts_with = "no_rt")]
    rt: bool,
    /// Without real time (the default is `[stack] realtime = true`).
    #[arg(long)]
    no_rt: bool,
    /// Run the path this long, s, from its first frame after the warm-up,
    /// holding its end after it completes (default: stop when it completes).
    #[arg(long)]
    duration: Option<f64>,
    /// Run without flow scaling (the reference run).
    #[arg(long)]
    unscaled: bool,
    /// Operator mode from SOURCE instead of the path (adds `[operator]`
    /// with its defaults; docs/operator.md): `keyboard`, `file:PATH` (a
    /// stick file), `evdev:DEVICE` or `zenoh` (a remote operator station,
    /// `flowbound remote --operator`; starts the Zenoh bridge).
    #[arg(long, value_name = "SOURCE")]
    operator: Option<String>,
    /// Share the pump under arbiter PUMP as its consumer NAME (adds
    /// `[pump_share]`; docs/supply.md): start `flowbound arbiter` first.
    #[arg(long, value_name = "PUMP:NAME")]
    pump_share: Option<String>,
    /// No status line.
    #[arg(long)]
    quiet: bool,
    /// Fault injection for tests: STAGE:SPEC, e.g. `ik:nan@2000`.
    #[arg(long, hide = true)]
    fault: Option<String>,
    /// Which first process talks to the boom (overrides `[plant] kind`).
    #[arg(long, value_enum)]
    plant: Option<PlantArg>,
    /// UDP bridge: local address for sensor datagrams (overrides `[udp] bind`).
    #[arg(long)]
    udp_bind: Option<std::net::SocketAddr>,
    /// UDP bridge: where valve-command datagrams go (overrides `[udp] peer`).
    #[arg(long)]
    udp_peer: Option<std::net::SocketAddr>,
    /// How the stages are deployed (overrides `[stack] deployment`).
    #[arg(long, value_enum)]
    deployment: Option<DeploymentArg>,
    /// Serve the run live over the Foxglove WebSocket protocol (default
    /// address 127.0.0.1:8765; loopback unless told otherwise).
    #[arg(long, num_args = 0..=1, default_missing_value = DEFAULT_LIVE, value_name = "ADDR")]
    live: Option<std::net::SocketAddr>,
    /// Do not write run.mcap (for measuring the recorder's cost).
    #[arg(long)]
    no_record: bool,
    /// Start the Zenoh bridge (as `[zenoh] enabled = true`), connecting to
    /// these endpoints instead of `[zenoh] connect` (none: as configured).
    #[arg(long, num_args = 0.., value_name = "ENDPOINT")]
    zenoh: Option<Vec<String>>,
    /// Where the Zenoh bridge listens instead of `[zenoh] listen` (default
    /// loopback, tcp/127.0.0.1:7447; repeat for more); implies `--zenoh`.
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_listen: Option<Vec<String>>,
}

/// A usage error found after parsing (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct UsageError(String);

/// The Zenoh bridge of a launch, if any: `[zenoh]` and the command line;
/// always with a remote operator station (`[operator] source = "zenoh"`),
/// whose samples only the bridge brings in.
fn zenoh_launch(
    args: &LaunchArgs,
    config: &FileConfig,
    out: &Path,
) -> Result<Option<flowbound_chain::launch::ZenohLaunch>, UsageError> {
    use flowbound_zenoh::config::check_endpoint;
    let zenoh = &config.zenoh;
    let station = config
        .machine
        .operator
        .as_ref()
        .is_some_and(|o| o.source == flowbound_model::config::OperatorSource::Zenoh);
    if !(zenoh.enabled || station || args.zenoh.is_some() || args.zenoh_listen.is_some()) {
        return Ok(None);
    }
    let connect = args.zenoh.clone().unwrap_or_default();
    let listen = args.zenoh_listen.clone().unwrap_or_default();
    for (flag, list) in [("--zenoh", &connect), ("--zenoh-listen", &listen)] {
        for ep in list {
            check_endpoint(ep).map_err(|p| UsageError(format!("{flag}: {p}")))?;
        }
    }
    if zenoh.mode == flowbound_zenoh::config::ZenohMode::Client && !listen.is_empty() {
        return Err(UsageError(
            "--zenoh-listen: a client ([zenoh] mode = \"client\") listens nowhere".into(),
        ));
    }
    let run_name = if zenoh.run_name.is_empty() {
        flowbound_chain::launch::default_run_name(out)
    } else {
        zenoh.run_name.clone()
    };
    Ok(Some(flowbound_chain::launch::ZenohLaunch {
        run_name,
        connect,
        listen,
    }))
}

#[derive(Clone, Copy, ValueEnum)]
enum DeploymentArg {
    /// Five processes over iceoryx2 (isolation; the default).
    Processes,
    /// One process, one thread per stage, the same iceoryx2 ports.
    Threads,
    /// One real-time thread calling the stages in order (the highest rates).
    Lockstep,
}

#[derive(Clone, Copy, ValueEnum)]
enum PlantArg {
    Sim,
    Udp,
    Socketcan,
}

#[derive(clap::Args)]
struct MachineSimArgs {
    /// Configuration file (default: the embedded X88 boom).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address to receive valve-command datagrams on.
    #[arg(long, required_unless_present = "can")]
    bind: Option<std::net::SocketAddr>,
    /// Address to send sensor datagrams to (the stack's UDP bridge).
    #[arg(long, required_unless_present = "can")]
    peer: Option<std::net::SocketAddr>,
    /// The machine on a SocketCAN interface instead of UDP: the CANopen
    /// encoders and (with `[can] valve_protocol = "isobus"`) the ISOBUS
    /// valve ECU, on the frames the stack's CAN bridge speaks.
    #[arg(long, value_name = "IFACE", conflicts_with_all = ["bind", "peer"])]
    can: Option<String>,
    /// Stop after this long, s (default: until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
}

/// Loads `--config FILE` or the embedded default, every section checked
/// by its owner: the validated config and its text, self-contained
/// (waypoints from a file inline), which `launch` hands to the stages.
/// Every corner or waypoint must be reachable.
fn load_config(
    path: Option<&Path>,
    operator: Option<&str>,
    pump_share: Option<&str>,
) -> Result<(FileConfig, String), ConfigError> {
    let (file_config, doc) = match (operator, pump_share) {
        (None, None) => FileConfig::load(path)?,
        _ => {
            let (_, mut doc) = FileConfig::load(path)?;
            if let Some(source) = operator {
                doc = with_operator(&doc, source)?;
            }
            if let Some(share) = pump_share {
                doc = with_pump_share(&doc, share)?;
            }
            (FileConfig::from_document(&doc)?, doc)
        }
    };
    let config = &file_config.machine;
    if let Err(u) = flowbound_ik::check_path_reachable(&config.boom(), &config.ik) {
        let problem = format!("unreachable: {u}");
        let t = &config.trajectory;
        return Err(match t.kind {
            flowbound_model::config::TrajectoryKind::Waypoints
            | flowbound_model::config::TrajectoryKind::Joints => {
                t.waypoint_error(doc.file(), u.index, problem)
            }
            flowbound_model::config::TrajectoryKind::Polygon => ConfigError::new(
                doc.file(),
                format!("trajectory.corners_m[{}]", u.index),
                problem,
            ),
        });
    }
    let text = config.self_contained_text(doc.text());
    Ok((file_config, text))
}

/// `doc` with the `[operator]` section `--operator SOURCE` asks for
/// (`keyboard`, `file:PATH`, `evdev:DEVICE`), checked as the file's own.
fn with_operator(
    doc: &flowbound_model::document::Document,
    source: &str,
) -> Result<flowbound_model::document::Document, ConfigError> {
    let bad = |problem: String| ConfigError::new(doc.file(), "--operator".to_string(), problem);
    if doc.sections().iter().any(|s| s == "operator") {
        return Err(bad(
            "the file has [operator] already: give the source there or here, not both".into(),
        ));
    }
    let quoted = |v: &str| format!("{v:?}");
    let section = match source.split_once(':') {
        None if source == "keyboard" => "source = \"keyboard\"".to_string(),
        Some(("file", path)) => {
            let path = std::path::absolute(path).map_err(|e| bad(format!("{path}: {e}")))?;
            format!(
                "source = \"file\"\nfile = {}",
                quoted(&path.to_string_lossy())
            )
        }
        Some(("evdev", device)) => format!("source = \"evdev\"\ndevice = {}", quoted(device)),
        None if source == "zenoh" => "source = \"zenoh\"".to_string(),
        _ => {
            return Err(bad(format!(
                "{source:?}: expected keyboard, file:PATH, evdev:DEVICE or zenoh"
            )));
        }
    };
    flowbound_model::document::Document::parse(
        &format!("{}\n[operator]\n{section}\n", doc.text()),
        doc.file(),
    )
}

/// `doc` with the `[pump_share]` section `--pump-share PUMP:NAME` asks
/// for, checked as the file's own.
fn with_pump_share(
    doc: &flowbound_model::document::Document,
    share: &str,
) -> Result<flowbound_model::document::Document, ConfigError> {
    let bad = |problem: String| ConfigError::new(doc.file(), "--pump-share".to_string(), problem);
    if doc.has_section("pump_share") {
        return Err(bad(
            "the file has [pump_share] already: give it there or here, not both".into(),
        ));
    }
    let Some((pump, consumer)) = share.split_once(':') else {
        return Err(bad(format!("{share:?}: expected PUMP:NAME")));
    };
    for name in [pump, consumer] {
        flowbound_model::config::check_pump_name(name).map_err(bad)?;
    }
    flowbound_model::document::Document::parse(
        &format!(
            "{}\n[pump_share]\narbiter = {pump:?}\nconsumer = {consumer:?}\n",
            doc.text()
        ),
        doc.file(),
    )
}

/// A fresh folder name under `runs/`.
fn default_out(kind: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("runs").join(format!("{kind}-{secs}-{}", std::process::id()))
}

fn simulate(
    args: &SimulateArgs,
    config: &Config,
    encoding: flowbound_record::config::Encoding,
    config_text: &str,
) -> anyhow::Result<()> {
    use flowbound_record::channels::{Record, RunMeta};
    use flowbound_record::mcap_out::McapRecorder;
    let out = args.out.clone().unwrap_or_else(|| default_out("simulate"));
    let modes: &[Mode] = match args.mode {
        ModeArg::Both => &[Mode::Scaled, Mode::Unscaled],
        ModeArg::Scaled => &[Mode::Scaled],
        ModeArg::Unscaled => &[Mode::Unscaled],
    };
    let end_s = config.boom().path.end_s();
    let mut runs = Vec::new();
    for &mode in modes {
        let dir = out.join(mode_name(mode));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let meta = RunMeta {
            source: "simulate".into(),
            mode: mode_name(mode).into(),
            deployment: "offline".into(),
            config_toml: config_text.to_string(),
            plant: "sim".into(),
            // Every message of its cycles, and no decisions to replay.
            outputs: "all".into(),
        };
        // An earlier run's segments in this folder are not this one's.
        for stale in flowbound_record::mcap_in::segments(&dir) {
            let _ = std::fs::remove_file(stale);
        }
        let mut recorder =
            McapRecorder::create(&dir.join("run.mcap"), &config.boom(), &meta, encoding)?;
        let mut failed = None;
        let run = simulate::run_with(config, mode, &mut |c| {
            if failed.is_none() {
                // Each message of the cycle as it is (the topic channels of
                // a protobuf recording, the raw ones of a JSON one), then
                // the cycle and its valve command for the viewers.
                let wrote = c
                    .messages()
                    .iter()
                    .try_for_each(|m| recorder.write(&Record::Raw(*m)))
                    .and_then(|()| recorder.write(&Record::Cycle(Box::new(*c))))
                    .and_then(|()| recorder.write(&Record::Valve(c.valve)));
                failed = wrote.err();
            }
        })
        .context("simulation")?;
        if let Some(e) = failed {
            return Err(e.into());
        }
        recorder.finish()?;
        let figures = report::write_run(&dir, &run, end_s)?;
        report::warn_not_drawn(&figures, run.rows.len());
        runs.push(run);
    }
    if let [a, b] = runs.as_slice() {
        let (scaled, unscaled) = if a.summary.mode == "scaled" {
            (a, b)
        } else {
            (b, a)
        };
        flowbound::plots::plot_comparison(&out, &scaled.rows, &unscaled.rows)?;
    }
    let summaries: Vec<_> = runs.iter().map(|r| &r.summary).collect();
    println!("{}", report::side_by_side(&summaries));
    println!("results in {}", out.display());
    if let Some(t) = runs
        .iter()
        .find_map(|r| r.summary.supply.engine_stalled_at_s)
    {
        anyhow::bail!(
            "the engine stalled at {t:.3} s: the pump gave no flow after it and the path did not complete"
        );
    }
    if runs.iter().any(|r| !r.summary.completed) {
        anyhow::bail!(
            "a run did not complete the path within {}× its nominal time",
            simulate::TIMEOUT_FACTOR
        );
    }
    Ok(())
}

fn launch(args: &LaunchArgs, file: &FileConfig, config_text: &str) -> anyhow::Result<bool> {
    let opts = launch_options(args, file)?;
    let stop = flowbound_runtime::signals::install();
    // The stages (and a replay) are told the plant `--plant` chose.
    let config_text = &file.machine.text_with_plant_kind(config_text, opts.plant);
    let mut config = file.machine.clone();
    config.plant.kind = opts.plant;
    let config = &config;
    let report = flowbound_chain::launch::launch(config, &file.stack, config_text, &opts, &stop)?;
    // The run's summary and plots, from the trace it wrote (`flowbound
    // report` rebuilds the same from run.mcap).
    let trace_path = opts.out.join("trace.csv");
    let text = std::fs::read_to_string(&trace_path)
        .with_context(|| format!("reading {}", trace_path.display()))?;
    let rows = flowbound::trace::parse_csv(&text)
        .map_err(|e| anyhow::anyhow!("{}: {e}", trace_path.display()))?;
    let mut supply_line = None;
    if !rows.is_empty() {
        let boom = config.boom();
        let mode = if args.unscaled {
            Mode::Unscaled
        } else {
            Mode::Scaled
        };
        let summary = simulate::summarize(&boom, mode, &rows, report.completed);
        let figures =
            report::write_summary_and_plots(&opts.out, &summary, &rows, boom.path.end_s())?;
        report::warn_not_drawn(&figures, rows.len());
        supply_line = report::supply_line(&summary.supply);
    }
    let misses = flowbound::plots::Misses {
        missed: report.missed_deadlines,
        cycles: report.cycles,
    };
    report::write_latency(
        &opts.out,
        &format!("launch ({}): latency by percentile", report.deployment),
        config.boom().dt_s,
        Some(misses),
    )?;
    print_launch_summary(&report, config.operator.is_some());
    if let Some(line) = supply_line {
        println!("{line}");
    }
    println!("results in {}", opts.out.display());
    if let Some(f) = &report.failure {
        eprintln!("flowbound: launch failed: {f}");
        return Ok(false);
    }
    if rows.is_empty() {
        // The clock waits for the machine's first valid data: a run that
        // ended before it came has no path to show.
        eprintln!(
            "flowbound: launch failed: the path never started: the run ended before the plant had valid data from the machine (is it on and sending to this address?)"
        );
        return Ok(false);
    }
    Ok(true)
}

/// The launcher's options from `flowbound launch`'s arguments over the
/// configuration.
fn launch_options(
    args: &LaunchArgs,
    config: &FileConfig,
) -> anyhow::Result<flowbound_chain::launch::LaunchOptions> {
    use flowbound_chain::launch::LaunchOptions;
    use flowbound_chain::stages::StageId;
    let fault = match &args.fault {
        None => None,
        Some(spec) => {
            let (name, what) = spec.split_once(':').context("--fault wants STAGE:SPEC")?;
            let stage = StageId::from_name(name).context("--fault: unknown stage")?;
            let fault = flowbound_stage::fault::Fault::parse(what).with_context(|| {
                format!("--fault: SPEC is {}", flowbound_stage::fault::FAULT_SPECS)
            })?;
            if fault.kind.is_input() && stage != StageId::Sensing {
                anyhow::bail!(
                    "--fault {spec}: a sensor fault is injected into the sensing stage (sensing:{what})"
                );
            }
            Some((stage, what.to_string()))
        }
    };
    let out = args.out.clone().unwrap_or_else(|| default_out("launch"));
    let zenoh = zenoh_launch(args, config, &out)?;
    if let Some(z) = &zenoh {
        println!("Zenoh: this run is flowbound/{}/…", z.run_name);
    }
    Ok(LaunchOptions {
        zenoh,
        out,
        rt: args.rt || (config.stack.realtime && !args.no_rt),
        duration_s: args.duration,
        unscaled: args.unscaled,
        bin_dir: None,
        fault,
        progress: !args.quiet,
        plant: match args.plant {
            Some(PlantArg::Sim) => PlantKind::Sim,
            Some(PlantArg::Udp) => PlantKind::Udp,
            Some(PlantArg::Socketcan) => PlantKind::Socketcan,
            None => config.machine.plant.kind,
        },
        udp_bind: args.udp_bind,
        udp_peer: args.udp_peer,
        deployment: match args.deployment {
            Some(DeploymentArg::Processes) => Deployment::Processes,
            Some(DeploymentArg::Threads) => Deployment::Threads,
            Some(DeploymentArg::Lockstep) => Deployment::Lockstep,
            None => config.stack.deployment,
        },
        live: args.live,
        record: !args.no_record,
        record_limits: config.record.clone(),
        config_name: args
            .config
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| DEFAULT_NAME.to_string()),
    })
}

/// The launch's numbers, as printed at its end.
fn print_launch_summary(report: &flowbound_chain::launch::LaunchReport, operator: bool) {
    println!("{}", flowbound_chain::launch::histogram_table(report));
    if operator {
        // No path: nothing to complete, no reference to be off from.
        println!(
            "cycles {}  missed deadlines {}  operator mode (no path: completion and tracking error do not apply)  peak commanded flow {:.1} l/min",
            report.cycles, report.missed_deadlines, report.peak_commanded_lpm
        );
    } else {
        println!(
            "cycles {}  missed deadlines {}  completed {}  completion time {:.3} s  peak commanded flow {:.1} l/min  max tracking error {:.1} mm",
            report.cycles,
            report.missed_deadlines,
            report.completed,
            report.completion_time_s,
            report.peak_commanded_lpm,
            report.max_err_mm
        );
    }
    println!(
        "CPU: stages {:.2} s + launcher {:.2} s over {:.2} s = {:.1} % of one core (recorder {:.1} %)",
        report.stages_cpu_s,
        report.launcher_cpu_s,
        report.wall_s,
        report.cpu_percent_of_one_core,
        report.recorder_cpu_percent_of_one_core
    );
    if let Some(b) = &report.zenoh_bridge {
        let published: u64 = b.published.values().sum();
        let input = &b.remote_input;
        println!(
            "Zenoh bridge: {published} messages published; remote input: {} limits, {} stops and {} stick samples accepted, {} dropped; {:.1} % of one core",
            input.limits_accepted,
            input.stops_accepted,
            input.sticks_accepted,
            input.rejected(),
            b.cpu_percent_of_one_core
        );
    }
    if let Some(f) = &report.zenoh_bridge_failure {
        eprintln!("flowbound: {f} (the run went on without it)");
    }
}

fn plan(args: &PlanArgs, config: &Config) -> anyhow::Result<()> {
    use flowbound::plan;
    let out = args.out.clone().unwrap_or_else(|| default_out("plan"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let profile = plan::plan(config).context("planning")?;
    let csv = out.join("plan.csv");
    plan::write_csv(&csv, &profile).with_context(|| format!("writing {}", csv.display()))?;
    flowbound::plots::plot_plan(
        &out.join("plan.png"),
        &profile.t_s,
        &profile.limit,
        &profile.s_dot,
        config.scaling.max_speed_factor,
    )?;
    println!(
        "minimum time {:.3} s (max_speed_factor {}, max_path_accel {} 1/s², pump limit at its lowest {:.1} l/min)",
        profile.min_time_s(),
        config.scaling.max_speed_factor,
        config.scaling.max_path_accel,
        flowbound_model::units::m3s_to_lpm(config.boom().pump_limit.min_m3s())
    );
    if args.compare {
        let (rows, runs, plans) = plan::compare(config).context("comparison")?;
        let mut curves: Vec<(&str, Vec<(f64, f64)>)> = runs
            .iter()
            .map(|(n, r)| {
                (
                    n.as_str(),
                    r.rows.iter().map(|row| (row.t_s, row.s_dot)).collect(),
                )
            })
            .collect();
        if let Some((_, p)) = plans.last() {
            curves.push((
                "plan optimum, factor 1.5",
                p.t_s.iter().copied().zip(p.s_dot.iter().copied()).collect(),
            ));
        }
        flowbound::plots::plot_s_dot_compare(&out.join("s_dot_compare.png"), &curves)?;
        let text = plan::table(&rows);
        std::fs::write(out.join("compare.md"), &text)?;
        print!("{text}");
    }
    println!("results in {}", out.display());
    Ok(())
}

/// `flowbound report`: exit 0, or 2 with what was readable reported.
fn report_cmd(target: &Path) -> ExitCode {
    match flowbound::recording::report(target) {
        Ok(outcome) if outcome.summary.cycles == 0 => {
            eprintln!(
                "flowbound: {}: no cycle of the path to report: the path never started (the launch ended before the machine's first valid data, or in the warm-up)",
                target.display()
            );
            ExitCode::from(1)
        }
        Ok(outcome) => {
            println!("{}", report::side_by_side(&[&outcome.summary]));
            for f in &outcome.files {
                println!("wrote {}", f.display());
            }
            if outcome.unresolved_cycles > 0 {
                eprintln!(
                    "flowbound: warning: {} cycle(s) left out: the recording lacks their messages (the recorder dropped them: see recorder_dropped in report.json)",
                    outcome.unresolved_cycles
                );
            }
            match outcome.damage {
                None => ExitCode::SUCCESS,
                Some(d) => {
                    eprintln!(
                        "flowbound: {d}\nflowbound: reported the {} readable cycle(s) only",
                        outcome.summary.cycles
                    );
                    ExitCode::from(2)
                }
            }
        }
        Err(e) => {
            eprintln!("flowbound: {e}");
            ExitCode::from(2)
        }
    }
}

fn resim_cmd(args: &ResimArgs) -> ExitCode {
    let opts = flowbound::resim::ResimOptions {
        config: args.config.clone(),
        stage: args.stage.clone(),
        from_s: args.from,
    };
    let start = std::time::Instant::now();
    match flowbound::resim::resim(&args.target, &opts) {
        Ok(r) => {
            print!("{}", r.table());
            println!("replayed in {:.2} s", start.elapsed().as_secs_f64());
            if r.is_equal() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            eprintln!("flowbound resim: {e}");
            ExitCode::from(2)
        }
    }
}

fn replay_cmd(args: &ReplayArgs) -> ExitCode {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        eprintln!(
            "flowbound: --speed must be a positive number, not {}",
            args.speed
        );
        return ExitCode::from(2);
    }
    let stop = flowbound_runtime::signals::install();
    let result = flowbound::recording::replay(
        &args.file,
        args.live,
        args.speed,
        &mut |addr| {
            eprintln!(
                "flowbound: replaying {} at ws://{addr} (starts when a viewer connects: Foxglove, Open connection → Foxglove WebSocket)",
                args.file.display()
            )
        },
        &|| stop.is_requested(),
    );
    match result {
        Ok((stats, damage)) => {
            println!(
                "replayed {} message(s), {:.2} s of recording",
                stats.messages, stats.recorded_s
            );
            match damage {
                None => ExitCode::SUCCESS,
                Some(d) => {
                    eprintln!("flowbound: {d}");
                    ExitCode::from(2)
                }
            }
        }
        Err(e) => {
            eprintln!("flowbound: {e}");
            ExitCode::from(2)
        }
    }
}

fn machine_sim(args: &MachineSimArgs, file: &FileConfig) -> anyhow::Result<()> {
    let config = &file.machine;
    let token = flowbound_runtime::signals::install();
    let boom = config.boom();
    let q0 = simulate::start_pose(config, &boom)?;
    let start = std::time::Instant::now();
    let duration = args.duration;
    let stop = move || {
        token.is_requested() || duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d)
    };
    if let Some(interface) = &args.can {
        return can_machine_sim(file, interface, q0, &stop);
    }
    let (Some(bind), Some(peer)) = (args.bind, args.peer) else {
        anyhow::bail!("machine-sim needs --bind and --peer, or --can");
    };
    eprintln!("machine-sim: receiving commands on {bind}, sending sensor data to {peer}");
    let stats = flowbound_bridges::udp_machine::run_machine_sim(config, q0, bind, peer, &stop)?;
    println!("{stats:?}");
    Ok(())
}

/// `machine-sim --can IFACE`: the simulated boom's CANopen encoders and
/// ISOBUS valve ECU (or flowbound's valve node) on a kernel SocketCAN
/// interface, stepped at the control rate, for a stack on another computer
/// (or another process) with `[can] interface = IFACE`.
fn can_machine_sim(
    file: &FileConfig,
    interface: &str,
    q0: [f64; flowbound_messages::MAX_JOINTS],
    stop: &dyn Fn() -> bool,
) -> anyhow::Result<()> {
    let bus = flowbound_bridges::SocketCanBus::open(interface)
        .map_err(|e| anyhow::anyhow!("machine-sim: {e}"))?;
    let mut can = file.can.clone();
    can.interface = interface.to_string();
    let mut machine = flowbound_bridges::CanMachine::new(&file.machine, &can, q0, bus)
        .map_err(|e| anyhow::anyhow!("machine-sim: {e}"))?;
    eprintln!("machine-sim: the simulated boom on CAN interface {interface}");
    let period_ns = (1e9 / file.machine.control.rate_hz).round() as u64;
    let signals = flowbound_runtime::signals::StopToken::process();
    let mut deadline = flowbound_runtime::clock::monotonic_ns();
    while !stop() {
        machine.step(flowbound_runtime::clock::monotonic_ns());
        deadline += period_ns;
        flowbound_runtime::clock::sleep_until(deadline, &signals);
    }
    println!("{:?}", machine.counters());
    Ok(())
}

fn monitor_cmd(args: &MonitorArgs) -> ExitCode {
    use flowbound_zenoh::monitor::{MonitorEnd, MonitorOptions, monitor};
    use std::io::IsTerminal;
    let stop = flowbound_runtime::signals::install();
    let opts = MonitorOptions {
        connect: args.connect.clone(),
        run: args.run.clone(),
        refresh_hz: args.refresh_hz,
        wait_s: args.wait,
        ..MonitorOptions::default()
    };
    let stdout = std::io::stdout();
    let tty = stdout.is_terminal();
    let mut out = stdout.lock();
    match monitor(&opts, &mut out, tty, &|| stop.is_requested()) {
        Ok(MonitorEnd::Ended(s)) => {
            println!(
                "run `{}` ended: {}",
                s.run,
                s.reason.as_deref().unwrap_or("(no reason)")
            );
            ExitCode::SUCCESS
        }
        Ok(MonitorEnd::Interrupted) => ExitCode::SUCCESS,
        Ok(MonitorEnd::Lost(why)) => {
            eprintln!("flowbound monitor: {why}");
            ExitCode::from(1)
        }
        Ok(MonitorEnd::NotFound) => {
            eprintln!(
                "flowbound monitor: no run{} heard of at {:?} within {} s",
                args.run
                    .as_ref()
                    .map(|r| format!(" `{r}`"))
                    .unwrap_or_default(),
                args.connect,
                args.wait
            );
            ExitCode::from(1)
        }
        Err(flowbound_zenoh::ZenohError::Usage(e)) => {
            eprintln!("flowbound monitor: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("flowbound monitor: {e}");
            ExitCode::from(1)
        }
    }
}

/// The stick file of `flowbound remote --operator file:PATH`, read and
/// checked before connecting; the rate checked too.
fn station_file(
    source: &str,
    rate_hz: f64,
) -> Result<flowbound_operator::file::StickFile, flowbound_zenoh::ZenohError> {
    use flowbound_zenoh::ZenohError;
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1000.0) {
        return Err(ZenohError::Usage(format!(
            "--rate-hz must be > 0 and ≤ 1000, got {rate_hz}"
        )));
    }
    let Some(("file", path)) = source.split_once(':') else {
        return Err(ZenohError::Usage(format!(
            "--operator {source:?}: expected file:PATH (a stick CSV)"
        )));
    };
    let text = std::fs::read_to_string(path)
        .map_err(|e| ZenohError::Usage(format!("--operator {path}: {e}")))?;
    flowbound_operator::file::StickFile::parse(&text)
        .map_err(|e| ZenohError::Usage(format!("--operator {path}: {e}")))
}

fn remote_cmd(args: &RemoteArgs) -> ExitCode {
    use flowbound_zenoh::ZenohError;
    use flowbound_zenoh::remote::Remote;
    let run = || -> Result<String, ZenohError> {
        let station = match &args.operator {
            Some(_) if args.what.is_some() => {
                return Err(ZenohError::Usage(
                    "--operator streams a stick: not with `limit` or `stop`".into(),
                ));
            }
            Some(source) => Some(station_file(source, args.rate_hz)?),
            None if args.what.is_none() => {
                return Err(ZenohError::Usage(
                    "say what to send: `limit LPM`, `stop`, or `--operator SOURCE`".into(),
                ));
            }
            None => None,
        };
        if let Some(RemoteCommand::Limit { lpm, .. }) = &args.what {
            if !(lpm.is_finite() && *lpm >= 0.0) {
                return Err(ZenohError::Usage(format!(
                    "the limit must be a finite number ≥ 0 l/min, got {lpm}"
                )));
            }
        }
        let remote = Remote::connect(args.connect.clone(), &args.run)?;
        if !remote.wait_for_bridge(std::time::Duration::from_secs(10)) {
            return Err(ZenohError::Zenoh(format!(
                "no bridge for run `{}` reachable at {:?} within 10 s",
                args.run, args.connect
            )));
        }
        let what = match (&args.what, station) {
            (_, Some(file)) => {
                eprintln!(
                    "flowbound remote: streaming the stick to run `{}` at {} Hz for {:.1} s",
                    args.run,
                    args.rate_hz,
                    file.end_s()
                );
                let sent = remote.stream_stick_file(&file, args.rate_hz, &|| false)?;
                format!("{sent} stick samples")
            }
            (Some(RemoteCommand::Limit { lpm, source }), None) => {
                remote.send_limit(*lpm, source.as_deref())?;
                format!("supply limit {lpm} l/min")
            }
            (Some(RemoteCommand::Stop { reason }), None) => {
                remote.send_stop(reason.as_deref())?;
                "stop request".to_string()
            }
            (None, None) => unreachable!("checked above"),
        };
        // Let the message leave before the session closes.
        std::thread::sleep(std::time::Duration::from_millis(200));
        remote.close();
        Ok(what)
    };
    match run() {
        Ok(what) => {
            println!(
                "sent {what} to run `{}` (the bridge forwards it if it passes its guard; see its status `remote_input`)",
                args.run
            );
            ExitCode::SUCCESS
        }
        Err(ZenohError::Usage(e)) => {
            eprintln!("flowbound remote: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("flowbound remote: {e}");
            ExitCode::from(1)
        }
    }
}

/// `flowbound arbiter`: exit 0 after a run, 2 for a bad file or option, 1
/// when it could not run.
fn arbiter_cmd(args: &ArbiterArgs) -> ExitCode {
    use flowbound_arbiter::config::ArbiterConfig;
    use flowbound_chain::arbiter::{ArbiterOptions, run};
    let config = match ArbiterConfig::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("flowbound arbiter: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        eprintln!("flowbound arbiter: --duration must be a number of seconds > 0, got {d}");
        return ExitCode::from(2);
    }
    let opts = ArbiterOptions {
        out: args
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/arbiter-{}", config.arbiter.name))),
        duration_s: args.duration,
        fifo_priority: (!args.no_rt).then_some(80),
    };
    eprintln!(
        "flowbound arbiter: pump `{}`, {} l/min shared {} among {} ({}); results in {}",
        config.arbiter.name,
        config.arbiter.supply_lpm,
        match config.arbiter.policy {
            flowbound_arbiter::config::PolicyName::Priority => "by priority",
            flowbound_arbiter::config::PolicyName::Proportional => "proportionally",
        },
        config.consumers.len(),
        config
            .consumers
            .iter()
            .map(|c| c.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        opts.out.display()
    );
    if let Some(problem) = config
        .arbiter
        .listen
        .iter()
        .find_map(|ep| flowbound_zenoh::config::check_endpoint(ep).err())
    {
        eprintln!(
            "flowbound arbiter: {}: arbiter.listen: {problem}",
            config.file
        );
        return ExitCode::from(2);
    }
    let beside = (!config.arbiter.listen.is_empty()).then(|| zenoh_end(&config));
    let stop = flowbound_runtime::signals::install();
    match run(&config, &opts, &stop, beside) {
        Ok(s) => {
            eprintln!(
                "flowbound arbiter: {} periods ({} late), the most granted at once {:.1} l/min of {} (committed {:.1}); {} row(s) dropped",
                s.periods,
                s.late_periods,
                s.max_granted_lpm,
                s.supply_lpm,
                s.max_committed_lpm,
                s.rows_dropped
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("flowbound arbiter: {e}");
            ExitCode::from(1)
        }
    }
}

/// The arbiter's Zenoh end (`[arbiter] listen`): consumers on other
/// computers' reports in, the grants out, beside the loop.
fn zenoh_end(
    config: &flowbound_arbiter::config::ArbiterConfig,
) -> flowbound_chain::arbiter::Beside {
    use flowbound_zenoh::pump::{End, run};
    let name = config.arbiter.name.clone();
    let network = flowbound_zenoh::session::Network {
        mode: flowbound_zenoh::config::ZenohMode::Peer,
        connect: Vec::new(),
        listen: config.arbiter.listen.clone(),
        multicast_scouting: false,
    };
    eprintln!(
        "flowbound arbiter: consumers on other computers join at {}",
        network.listen.join(", ")
    );
    Box::new(move |done| {
        std::thread::spawn(move || {
            let prefix = flowbound_arbiter::config::pump_prefix(&name);
            let stopped = || done.load(std::sync::atomic::Ordering::Relaxed);
            run(End::Arbiter, &name, &prefix, &network, &stopped)
                .map(|c| serde_json::to_value(c).expect("counts serialize"))
                .map_err(|e| e.to_string())
        })
    })
}

/// Why `simulate` cannot run `machine`, if it cannot: it follows the path
/// in virtual time, alone.
fn simulate_refusal(machine: &flowbound_model::config::Config) -> Option<&'static str> {
    if machine.operator.is_some() {
        // An operator's stick is a live input.
        Some(
            "the configuration has [operator] (operator mode): run it with `flowbound launch`, which reads the stick each period",
        )
    } else if machine.pump_share.is_some() {
        Some(
            "the configuration has [pump_share] (a pump shared under an arbiter): run it with `flowbound launch` beside `flowbound arbiter`",
        )
    } else {
        None
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let config_path = match &cli.command {
        Command::Simulate(a) => a.config.as_deref(),
        Command::Launch(a) => a.config.as_deref(),
        Command::MachineSim(a) => a.config.as_deref(),
        Command::Plan(a) => a.config.as_deref(),
        Command::CheckConfig { file } => Some(file.as_path()),
        Command::Report { target } => return report_cmd(target),
        Command::Monitor(args) => return monitor_cmd(args),
        Command::Remote(args) => return remote_cmd(args),
        Command::Arbiter(args) => return arbiter_cmd(args),
        Command::Replay(args) => return replay_cmd(args),
        Command::Resim(args) => return resim_cmd(args),
        Command::Stage { name, args } => return stage_cmd(name, args),
        Command::PrintConfig => {
            print!("{DEFAULT_TOML}");
            return ExitCode::SUCCESS;
        }
    };
    let (operator, pump_share) = match &cli.command {
        Command::Launch(a) => (a.operator.as_deref(), a.pump_share.as_deref()),
        _ => (None, None),
    };
    let (config, config_text) = match load_config(config_path, operator, pump_share) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("flowbound: {e}");
            return ExitCode::from(2);
        }
    };
    if let Command::Simulate(_) = &cli.command
        && let Some(why) = simulate_refusal(&config.machine)
    {
        eprintln!("flowbound simulate: {why}");
        return ExitCode::from(2);
    }
    let result = match &cli.command {
        Command::Simulate(args) => {
            simulate(args, &config.machine, config.record.encoding, &config_text)
        }
        Command::Plan(_) if config.machine.operator.is_some() => {
            // The plan is a path's; an operator's stick gives none.
            eprintln!(
                "flowbound plan: the configuration has [operator] (operator mode): there is no path to plan; remove [operator] to plan its [trajectory]"
            );
            return ExitCode::from(2);
        }
        Command::Launch(args) => match launch(args, &config, &config_text) {
            Ok(true) => Ok(()),
            Ok(false) => return ExitCode::from(1),
            Err(e)
                if e.downcast_ref::<UsageError>().is_some()
                    || matches!(
                        e.downcast_ref::<flowbound_chain::launch::LaunchError>(),
                        Some(flowbound_chain::launch::LaunchError::StageConfig(_))
                    ) =>
            {
                eprintln!("flowbound: {e}");
                return ExitCode::from(2);
            }
            Err(e) => Err(e),
        },
        Command::MachineSim(args) => machine_sim(args, &config),
        Command::Plan(args) => plan(args, &config.machine),
        Command::CheckConfig { file } => {
            let boom = config.machine.boom();
            println!("{}: valid", file.display());
            println!(
                "machine: {} joints ({}), machine hash {:#018x}",
                boom.joint_count,
                boom.joint_names.join(", "),
                boom.machine_hash
            );
            Ok(())
        }
        Command::PrintConfig
        | Command::Report { .. }
        | Command::Replay(_)
        | Command::Resim(_)
        | Command::Stage { .. }
        | Command::Monitor(_)
        | Command::Arbiter(_)
        | Command::Remote(_) => Ok(()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("flowbound: {e:#}");
            ExitCode::from(1)
        }
    }
}
