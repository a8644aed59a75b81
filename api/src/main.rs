//! `anyd`: a thin binary over the `anyd-regions`, `anyd-pseudolabel` and `anyd` (service) libraries.

use std::process::ExitCode;

use clap::FromArgMatches as _;

mod cli;

fn main() -> ExitCode {
    let args =
        cli::Cli::from_arg_matches(&cli::command().get_matches()).unwrap_or_else(|e| e.exit());
    match cli::run(args) {
        Ok(code) => code,
        Err(err) => {
            // `{:#}` prints the whole context chain on one line: "reading traces/a.gpx: line 12: ...".
            eprintln!("anyd: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
