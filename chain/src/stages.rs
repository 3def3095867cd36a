//! The five built-in stages — their names, their command line, the plant
//! I/O kinds that can play the first stage's role — and the `main` of each
//! as `flowbound stage NAME …` runs it.

use flowbound_bridges::{CanConfig, UdpConfig};
use flowbound_flow::FlowStage;
use flowbound_ik::IkStage;
use flowbound_model::config::PlantKind;
use flowbound_runtime::config::StackConfig;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::ports::{AuxPorts, OutPorts, Port};
use flowbound_runtime::runner::{
    StageArgs, StageEnv, StageError, exit_code, process_start, run_clock, run_corruptible_stage,
};
use flowbound_runtime::signals::StopToken;
use flowbound_sensing::SensingStage;
use flowbound_stage::fault::Corruptible;
use flowbound_valve::ValveStage;

use crate::plant_io::SimIo;

/// The five built-in stages, in the order of `[stack] priorities` and `cpus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageId {
    /// The clock and the boom (simulated or real I/O).
    Plant,
    /// Counts to angles, FK.
    Sensing,
    /// Inverse kinematics.
    Ik,
    /// Algorithm 1.
    Flow,
    /// Valve control.
    Valve,
}

impl StageId {
    /// All built-in stages, plant first.
    pub const ALL: [StageId; 5] = [
        StageId::Plant,
        StageId::Sensing,
        StageId::Ik,
        StageId::Flow,
        StageId::Valve,
    ];

    /// The four stages downstream of the clock, in the order they run.
    pub const DOWNSTREAM: [StageId; 4] =
        [StageId::Sensing, StageId::Ik, StageId::Flow, StageId::Valve];

    /// The stage's name (`flowbound stage <name>`).
    pub fn name(self) -> &'static str {
        StackConfig::BUILT_IN_ORDER[self.index()]
    }

    /// Position in `[stack] priorities` and `cpus`.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The built-in stage called `name`, if there is one.
    pub fn from_name(name: &str) -> Option<StageId> {
        StageId::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// The command line of a built-in stage process: every stage's arguments,
/// and the few only the built-in chain has.
#[derive(Debug, Clone, clap::Parser)]
pub struct BuiltinArgs {
    /// The arguments of every stage process.
    #[command(flatten)]
    pub stage: StageArgs,
    /// Run the flow stage without scaling (the reference run).
    #[arg(long)]
    pub unscaled: bool,
    /// UDP bridge: local address for sensor datagrams (overrides `[udp] bind`).
    #[arg(long)]
    pub udp_bind: Option<std::net::SocketAddr>,
    /// UDP bridge: where valve-command datagrams go (overrides `[udp] peer`).
    #[arg(long)]
    pub udp_peer: Option<std::net::SocketAddr>,
}

impl BuiltinArgs {
    /// The environment of built-in stage `id` (named `id`, unless `--name`
    /// says otherwise); its loop stops on `stop`.
    pub fn env(&self, default_name: &str, stop: StopToken) -> Result<StageEnv, StageError> {
        let mut env = StageEnv::from_args(default_name, &self.stage, stop)?;
        env.ctx.unscaled = self.unscaled;
        Ok(env)
    }
}

/// The stage of `flowbound stage NAME` that plays the plant's role for `kind`.
pub fn plant_stage(kind: PlantKind) -> &'static str {
    match kind {
        PlantKind::Sim => "plant",
        PlantKind::Udp => "udp-bridge",
        PlantKind::Socketcan => "can-bridge",
    }
}

/// Opens the plant I/O of `kind` for `env` (the simulator or a bridge);
/// `args` may override the UDP addresses.
pub fn open_plant_io(
    kind: PlantKind,
    env: &StageEnv,
    args: &BuiltinArgs,
) -> Result<Box<dyn PlantIo>, StageError> {
    let config = &env.ctx.config;
    Ok(match kind {
        PlantKind::Sim => Box::new(SimIo::new(config, &env.ctx.boom)?),
        PlantKind::Udp => {
            let udp: UdpConfig = env.doc.take()?;
            let parse = |key: &str, v: &str| {
                v.parse::<std::net::SocketAddr>()
                    .map_err(|e| StageError::Setup(format!("udp.{key} `{v}`: {e}")))
            };
            let bind = match args.udp_bind {
                Some(a) => a,
                None => parse("bind", &udp.bind)?,
            };
            let peer = match args.udp_peer {
                Some(a) => a,
                None => parse("peer", &udp.peer)?,
            };
            Box::new(crate::bridge_io::UdpIo::new(config, &udp, bind, peer)?)
        }
        PlantKind::Socketcan => Box::new(crate::bridge_io::CanIo::open(
            config,
            &env.doc.take::<CanConfig>()?,
        )?),
    })
}

/// `main` of a plant process (simulator or bridge) from its command line
/// (`args[0]` names it): parse, run, exit code.
pub fn plant_main_from<I, T>(kind: PlantKind, args: I) -> std::process::ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    use clap::Parser;
    let args = BuiltinArgs::parse_from(args);
    let stop = process_start(&args.stage);
    let result = args.env(StageId::Plant.name(), stop).and_then(|env| {
        let mut io = open_plant_io(kind, &env, &args)?;
        run_clock(&env, io.as_mut())
    });
    exit_code(&format!("flowbound-{}", plant_stage(kind)), result)
}

/// `main` of a built-in downstream stage (the tests can fault it,
/// `--fault`) from its command line (`args[0]` names it).
pub fn builtin_stage_main_from<S, I, T>(args: I) -> std::process::ExitCode
where
    S: Corruptible,
    S::Trigger: Port,
    S::Aux: AuxPorts,
    S::Outputs: OutPorts,
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    use clap::Parser;
    let args = BuiltinArgs::parse_from(args);
    let stop = process_start(&args.stage);
    let name = args
        .stage
        .name
        .clone()
        .unwrap_or_else(|| S::NAME.to_string());
    let result = args
        .env(S::NAME, stop)
        .and_then(|env| run_corruptible_stage::<S>(&env));
    exit_code(&format!("flowbound-{name}"), result)
}

/// `flowbound stage NAME ARGS…` for a built-in stage or plant: its `main`,
/// or `None` if `name` is none of them.
pub fn builtin_main(name: &str, argv: Vec<std::ffi::OsString>) -> Option<std::process::ExitCode> {
    let plant = PlantKind::ALL.into_iter().find(|k| plant_stage(*k) == name);
    if let Some(kind) = plant {
        return Some(plant_main_from(kind, argv));
    }
    Some(match name {
        "sensing" => builtin_stage_main_from::<SensingStage, _, _>(argv),
        "ik" => builtin_stage_main_from::<IkStage, _, _>(argv),
        "flow" => builtin_stage_main_from::<FlowStage, _, _>(argv),
        "valve" => builtin_stage_main_from::<ValveStage, _, _>(argv),
        "stack" => crate::deploy::stack_main_from(argv),
        _ => return None,
    })
}
