//! Command-line interface. Each subcommand lives in its own module with its own clap `Args`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod demo;
mod pseudolabel;
mod regions;
mod serve;

/// anyd — geo-aware driving data: region maps from GPS traces, ensemble pseudo-labels, and an HTTP API.
///
/// Every command runs on the embedded default data in `data/` when given no inputs.
#[derive(Debug, Parser)]
#[command(name = "anyd", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// More log output (-v: debug, -vv: trace). RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Build, inspect and query region maps from GPS traces.
    #[command(subcommand)]
    Regions(regions::RegionsCommand),
    /// Pseudo-label frames and videos with a three-seed ONNX ensemble.
    #[command(subcommand)]
    Pseudolabel(pseudolabel::PseudolabelCommand),
    /// Serve region lookups, waypoint predictions and region maps over HTTP.
    Serve(Box<serve::ServeArgs>),
    /// Run the whole pipeline on the embedded default data and print example queries.
    Demo(demo::DemoArgs),
}

/// The command line `main` parses: [`Cli`]'s, with every option's value allowed to be a negative
/// number, so that `--rate -1` reaches the flag's own validation (exit 2, naming `--rate`)
/// rather than clap's "unexpected argument '-1'".
pub fn command() -> clap::Command {
    negative_values(<Cli as clap::CommandFactory>::command())
}

fn negative_values(mut command: clap::Command) -> clap::Command {
    let options: Vec<clap::Id> = command
        .get_arguments()
        .filter(|a| a.get_long().is_some() && a.get_action().takes_values())
        .map(|a| a.get_id().clone())
        .collect();
    for id in options {
        command = command.mut_arg(id, |a| a.allow_negative_numbers(true));
    }
    let subcommands: Vec<String> = command
        .get_subcommands()
        .map(|s| s.get_name().to_owned())
        .collect();
    for name in subcommands {
        command = command.mut_subcommand(name, negative_values);
    }
    command
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // `serve` picks its log format from its configuration, so it sets up logging itself.
    if !matches!(cli.command, Command::Serve(_)) {
        init_tracing(cli.verbose, false);
    }
    match cli.command {
        Command::Regions(cmd) => regions::run(cmd),
        Command::Pseudolabel(cmd) => pseudolabel::run(cmd),
        Command::Serve(args) => serve::run(*args, cli.verbose),
        Command::Demo(args) => demo::run(args),
    }
}

/// Logs go to stderr so that stdout stays machine-readable; `json` gives one JSON object a line.
/// A second call (the demo runs other commands in-process) keeps the first subscriber.
pub fn init_tracing(verbose: u8, json: bool) {
    // ONNX Runtime's own info lines (session set-up, providers) are noise on every run.
    let default = match verbose {
        0 => "info,ort=warn",
        1 => "debug,ort=info",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colours only on a terminal (and not under NO_COLOR): a log file or a collector gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr())
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}
