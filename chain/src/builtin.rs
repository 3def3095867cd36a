//! The five built-in stages — their names, their command line, the plant
//! I/O kinds that can play the first stage's role — as the one-thread chain,
//! the deployments and the stages' `main`s all name them.
//!
//! A leaf, re-exported whole by `stages`: the `main`s there dispatch to
//! the deployments' `stack`, and the deployments and the chain need these
//! names, so the names live apart from the `main`s.

use flowbound_bridges::{CanConfig, UdpConfig};
use flowbound_model::config::PlantKind;
use flowbound_runtime::config::StackConfig;
use flowbound_runtime::plant_io::PlantIo;
use flowbound_runtime::runner::{StageArgs, StageEnv, StageError};
use flowbound_runtime::signals::StopToken;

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
    let io = plant_io_of(kind, env, args)?;
    Ok(match &config.operator {
        Some(op) => Box::new(crate::operator_io::WithOperator::new(
            io,
            crate::operator_io::OperatorInput::open(op, env)?,
        )),
        None => io,
    })
}

/// The plant I/O of `kind`, without an operator.
fn plant_io_of(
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
            &env.doc,
            &env.out,
            env.stop,
        )?),
    })
}
