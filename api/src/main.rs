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
            eprintln!("anyd: error: {}", one_line(&err));
            ExitCode::from(2)
        }
    }
}

/// The whole context chain on one line, "reading traces/a.gpx: line 12: ...", like anyhow's `{:#}`,
/// but a cause that the message before it already ends with (an error type that writes its
/// source into its own message, as `reading {path}: {source}` does) is not repeated.
fn one_line(err: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in err.chain() {
        let cause = cause.to_string();
        if line.ends_with(&cause) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&cause);
    }
    line
}
