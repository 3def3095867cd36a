//! The `flowbound` command: thin glue over the library.
//!
//! Exit codes: 0 success; 2 bad usage or invalid configuration; 1 runtime failure.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use flowbound::report;
use flowbound::simulate::{self, mode_name};
use flowbound_flow::Mode;
use flowbound_model::config::{Config, ConfigError, DEFAULT_NAME, DEFAULT_TOML};

/// Flow-bounded trajectory scaling for hydraulic manipulators.
#[derive(Parser)]
#[command(name = "flowbound", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the five stages in lockstep in one process (no IPC), deterministic.
    Simulate(SimulateArgs),
    /// Check a configuration file and exit (0 valid, 2 invalid).
    CheckConfig {
        /// The file to check.
        file: PathBuf,
    },
    /// Print the embedded default configuration (config/x88.toml).
    PrintConfig,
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

/// Loads `--config FILE` or the embedded default.
fn load_config(path: Option<&Path>) -> Result<Config, ConfigError> {
    match path {
        Some(p) => Config::from_file(p),
        None => Config::from_toml_str(DEFAULT_TOML, DEFAULT_NAME),
    }
}

/// A fresh folder name under `runs/`.
fn default_out(kind: &str) -> PathBuf {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    PathBuf::from("runs").join(format!("{kind}-{secs}-{}", std::process::id()))
}

fn simulate(args: &SimulateArgs, config: &Config) -> anyhow::Result<()> {
    let out = args.out.clone().unwrap_or_else(|| default_out("simulate"));
    let modes: &[Mode] = match args.mode {
        ModeArg::Both => &[Mode::Scaled, Mode::Unscaled],
        ModeArg::Scaled => &[Mode::Scaled],
        ModeArg::Unscaled => &[Mode::Unscaled],
    };
    let end_s = config.boom().path.end_s();
    let mut runs = Vec::new();
    for &mode in modes {
        let run = simulate::run(config, mode).context("simulation")?;
        let dir = out.join(mode_name(mode));
        report::write_run(&dir, &run, end_s)?;
        runs.push(run);
    }
    if let [a, b] = runs.as_slice() {
        let (scaled, unscaled) = if a.summary.mode == "scaled" { (a, b) } else { (b, a) };
        flowbound::plots::plot_comparison(&out, &scaled.rows, &unscaled.rows)?;
    }
    let summaries: Vec<_> = runs.iter().map(|r| &r.summary).collect();
    println!("{}", report::side_by_side(&summaries));
    println!("results in {}", out.display());
    if runs.iter().any(|r| !r.summary.completed) {
        anyhow::bail!("a run did not complete the path within {}× its nominal time", simulate::TIMEOUT_FACTOR);
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let config_path = match &cli.command {
        Command::Simulate(a) => a.config.as_deref(),
        Command::CheckConfig { file } => Some(file.as_path()),
        Command::PrintConfig => {
            print!("{DEFAULT_TOML}");
            return ExitCode::SUCCESS;
        }
    };
    let config = match load_config(config_path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("flowbound: {e}");
            return ExitCode::from(2);
        }
    };
    let result = match &cli.command {
        Command::Simulate(args) => simulate(args, &config),
        Command::CheckConfig { file } => {
            println!("{}: valid", file.display());
            Ok(())
        }
        Command::PrintConfig => Ok(()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("flowbound: {e:#}");
            ExitCode::from(1)
        }
    }
}
