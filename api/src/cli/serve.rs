//! `anyd serve`: the command line of [`anyd::server`]; every flag is a field of
//! [`anyd::server::ServeConfig`] (see `anyd serve --help`).

use std::process::ExitCode;

use anyhow::Context as _;
use clap::Args;

use anyd::server::{ConfigArgs, LogFormat};

/// Serve region lookups, waypoint predictions and region maps over HTTP.
///
/// Starts with no arguments on the embedded default data (data/regions.json, data/models/).
/// Settings come from flags, then ANYD_* environment variables, then a --config TOML file, then
/// defaults. SIGHUP (or POST /v1/admin/reload with the admin token) reloads map and models;
/// SIGTERM or Ctrl-C stops after in-flight requests finish.
#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
}

pub fn run(args: ServeArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.resolve().context("anyd serve")?;
    if let Some(lib) = &config.ort_library {
        // The pseudo-labeller loads ONNX Runtime from ORT_DYLIB_PATH; set it before any thread starts.
        std::env::set_var("ORT_DYLIB_PATH", lib);
    }
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    builder.enable_all().thread_name("anyd-serve");
    let json_logs = (config.log_format == LogFormat::Json).then(json_dispatch);
    if let Some(dispatch) = json_logs.clone() {
        // The global subscriber (text) is set before subcommands run; JSON logs are made the
        // default of every runtime thread instead.
        builder.on_thread_start(move || {
            std::mem::forget(tracing::dispatcher::set_default(&dispatch));
        });
    }
    let runtime = builder.build().context("starting the async runtime")?;
    let serve = anyd::server::serve(config, anyd::server::shutdown_signal());
    let result = match json_logs {
        Some(dispatch) => tracing::dispatcher::with_default(&dispatch, || runtime.block_on(serve)),
        None => runtime.block_on(serve),
    };
    result.context("anyd serve")?;
    Ok(ExitCode::SUCCESS)
}

fn json_dispatch() -> tracing::Dispatch {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing::Dispatch::new(
        tracing_subscriber::fmt()
            .json()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .finish(),
    )
}
