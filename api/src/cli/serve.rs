//! `anyd serve`: the command line of [`anyd`]; every flag is a field of
//! [`anyd::ServeConfig`] (see `anyd serve --help`), read by [`anyd::ServeFlags`].

use std::process::ExitCode;

use anyhow::Context as _;
use clap::Args;

use anyd::{LogFormat, ServeFlags};

/// Serve region lookups, waypoint predictions and region maps over HTTP.
///
/// Starts with no arguments on the embedded default data (data/regions.json, data/models/).
/// Settings come from flags, then ANYD_* environment variables, then a --config TOML file, then
/// defaults. SIGHUP (or POST /v1/admin/reload with the admin token) reloads map and models;
/// SIGTERM or Ctrl-C stops after in-flight requests finish.
#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub config: ServeFlags,
}

pub fn run(args: ServeArgs, verbose: u8) -> anyhow::Result<ExitCode> {
    let config = args.config.resolve().context("anyd serve")?;
    super::init_tracing(verbose, config.log_format == LogFormat::Json);
    if let Some(lib) = &config.ort_library {
        // The pseudo-labeller loads ONNX Runtime from ORT_DYLIB_PATH; set it before any thread starts.
        std::env::set_var("ORT_DYLIB_PATH", lib);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("anyd-serve")
        .build()
        .context("starting the async runtime")?;
    runtime
        .block_on(async {
            // Handlers first (inside the runtime), then the loading and binding.
            let shutdown = anyd::shutdown_signal();
            anyd::serve(config, shutdown).await
        })
        .context("anyd serve")?;
    Ok(ExitCode::SUCCESS)
}
