//! The bridge process's command line (`flowbound stage zenoh-bridge …`,
//! started by `flowbound launch` when `[zenoh]` is enabled): parse, check,
//! then [`crate::bridge::run`].

use std::process::ExitCode;

use crate::bridge::{self, BridgeOptions};
use crate::config::{ZenohConfig, check_run_name};
use clap::Parser;
use flowbound_model::config::{Config, DEFAULT_NAME, DEFAULT_TOML};
use flowbound_model::document::Document;
use flowbound_runtime::runner::StageArgs;

/// Command line: the stage arguments every process of the stack gets, plus
/// the launcher's resolution of `[zenoh]` and `launch --zenoh …`.
#[derive(Debug, Parser)]
#[command(name = "flowbound-zenoh-bridge", version, about)]
struct Args {
    /// The run's name in keys (`flowbound/<run name>/…`).
    #[arg(long)]
    run_name: String,
    /// Endpoints to connect to (replace `[zenoh] connect`).
    #[arg(long = "connect")]
    connect: Vec<String>,
    /// Endpoints to listen on (replace `[zenoh] listen`).
    #[arg(long = "listen")]
    listen: Vec<String>,
    /// The stage arguments (`--config`, `--prefix`, `--out`, `--supervisor`).
    /// `--rt` is ignored: the bridge is never real-time.
    #[command(flatten)]
    stage: StageArgs,
}

/// `main` of the bridge process, from its command line (`args[0]` names it).
pub fn bridge_main_from<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let args = Args::parse_from(args);
    let stop = flowbound_runtime::runner::process_start(&args.stage);
    let loaded = match &args.stage.config {
        Some(p) => Document::read(p),
        None => Document::parse(DEFAULT_TOML, DEFAULT_NAME),
    }
    .and_then(|doc| {
        let config = Config::from_document(&doc)?;
        let zenoh = ZenohConfig::from_document(&doc, config.control.rate_hz)?;
        Ok((config, zenoh))
    });
    let (config, mut zenoh) = match loaded {
        Ok(c) => c,
        Err(e) => {
            eprintln!("flowbound-zenoh-bridge: {e}");
            return ExitCode::from(2);
        }
    };
    if !args.connect.is_empty() {
        zenoh.connect = args.connect.clone();
    }
    if !args.listen.is_empty() {
        zenoh.listen = Some(args.listen.clone());
    }
    if let Err((key, problem)) = zenoh.check(config.control.rate_hz) {
        eprintln!("flowbound-zenoh-bridge: {key} (from the command line): {problem}");
        return ExitCode::from(2);
    }
    if let Err(problem) = check_run_name(&args.run_name, false) {
        eprintln!("flowbound-zenoh-bridge: --run-name: {problem}");
        return ExitCode::from(2);
    }
    let opts = BridgeOptions {
        run_name: args.run_name,
        zenoh,
        prefix: args.stage.prefix.clone(),
        out: args.stage.out.clone(),
        supervisor: args.stage.supervisor,
    };
    match bridge::run(&config, &opts, &stop) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("flowbound-zenoh-bridge: {e}");
            ExitCode::from(1)
        }
    }
}
