//! Every numeric flag of every `anyd` command is validated.
//!
//! The test walks the real clap command tree of the `anyd` binary, finds every flag of every
//! subcommand whose value is a number (from the type its value parser produces), and runs the real
//! binary with each of 0, -1, NaN, inf, 1e30 and 1e-30 in turn (as `--flag=value`, and -1 also as
//! `--flag -1`, which clap reads as a flag unless told otherwise), the subcommand's required arguments
//! filled with harmless values (temp paths, a loopback address with port 0, a closed loopback
//! port for URLs). Each run must either run — any exit code but a panic's 101 and no "panicked"
//! on stderr; a command still running after a short wait (`serve`) is killed and counts as
//! running — or be refused as a usage error (exit 2) whose first line names the flag. NaN, inf and
//! 1e30 are no usable value of any of these flags, so they must be refused at parse time.
//!
//! A flag whose kind the walk cannot classify fails the test, so a new flag is not silently skipped.

// The binary's command line (it lives in the binary, not the library), for `CommandFactory`: the
// very `Cli` that `main` parses. Its `run` functions are unused here.
#[allow(dead_code, unused_imports)]
#[path = "../src/cli/mod.rs"]
mod cli;

use std::any::TypeId;
use std::ffi::OsString;
use std::net::{IpAddr, SocketAddr};
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use clap::CommandFactory as _;

/// The values every numeric flag gets, and whether each must be refused while parsing.
const VALUES: [(&str, bool); 6] = [
    ("0", false),
    ("-1", false),
    ("NaN", true),
    ("inf", true),
    ("1e30", true),
    ("1e-30", false),
];

/// The values also given as the next argument (`--flag -1`), where clap would take a value that
/// starts with `-` for a flag of its own unless told otherwise.
const SPACED: [&str; 1] = ["-1"];

/// How long a run may go on before it is killed and counted as running.
const RUN_WAIT: Duration = Duration::from_secs(5);

/// Runs at once. Most end at parsing, in milliseconds; the rest (`serve`) sit idle until
/// `RUN_WAIT` kills them, so even two cores are mostly waiting: 4 workers took 17 s, 16 take 7 s
/// (and 12 s of CPU).
const WORKERS: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Numeric,
    Other,
}

/// What a flag's value is, from the type its value parser produces; `None`: unknown.
fn kind(arg: &clap::Arg) -> Option<Kind> {
    let id = arg.get_value_parser().type_id();
    // Rust's integers and floats, and durations.
    let numeric = anyd_io::flags::takes_number(arg) || id == TypeId::of::<Duration>();
    // Not numbers: text, paths, addresses, booleans, and the structured values parsed (and
    // checked) by their own `FromStr`: CSV column maps, `I/N` shards, decoder and ONNX Runtime
    // settings.
    let other = [
        TypeId::of::<String>(),
        TypeId::of::<PathBuf>(),
        TypeId::of::<OsString>(),
        TypeId::of::<bool>(),
        TypeId::of::<SocketAddr>(),
        TypeId::of::<IpAddr>(),
        TypeId::of::<anyd_io::ColumnMap>(),
        TypeId::of::<anyd_pseudolabel::Shard>(),
        TypeId::of::<anyd_pseudolabel::JpegDecoding>(),
        TypeId::of::<anyd_pseudolabel::GraphOptimization>(),
    ];
    if numeric {
        Some(Kind::Numeric)
    } else if other.iter().any(|t| id == *t) || !arg.get_possible_values().is_empty() {
        // A non-empty list of possible values: a `ValueEnum`.
        Some(Kind::Other)
    } else {
        None
    }
}

fn type_name(arg: &clap::Arg) -> String {
    format!("{:?}", arg.get_value_parser().type_id())
}

/// One leaf command and its numeric flags.
struct Leaf {
    path: Vec<String>,
    command: clap::Command,
    numeric: Vec<String>,
}

/// Every leaf command; unclassifiable arguments go to `problems`.
fn walk(
    cmd: &clap::Command,
    path: &mut Vec<String>,
    leaves: &mut Vec<Leaf>,
    problems: &mut Vec<String>,
) {
    let subcommands: Vec<_> = cmd
        .get_subcommands()
        .filter(|s| s.get_name() != "help")
        .collect();
    let mut numeric = Vec::new();
    for arg in cmd.get_arguments() {
        if !arg.get_action().takes_values() {
            continue; // --help, --version, switches, -v counts: no value to give
        }
        let name = format!("{} {}", path.join(" "), arg.get_id());
        match kind(arg) {
            None => problems.push(format!(
                "`anyd {name}`: cannot tell whether a {} is a number; classify it in kind()",
                type_name(arg)
            )),
            Some(Kind::Other) => {}
            Some(Kind::Numeric) if arg.is_positional() => problems.push(format!(
                "`anyd {name}`: a numeric positional argument; teach the test to give it values"
            )),
            Some(Kind::Numeric) if !subcommands.is_empty() && !arg.is_global_set() => {
                problems.push(format!(
                    "`anyd {name}`: a numeric flag of a command with subcommands; teach the test to reach it"
                ))
            }
            Some(Kind::Numeric) => match arg.get_long() {
                Some(long) => numeric.push(long.to_string()),
                None => problems.push(format!("`anyd {name}`: a numeric flag without a long name")),
            },
        }
    }
    if subcommands.is_empty() {
        leaves.push(Leaf {
            path: path.clone(),
            command: cmd.clone(),
            numeric,
        });
    }
    for sub in subcommands {
        path.push(sub.get_name().to_string());
        walk(sub, path, leaves, problems);
        path.pop();
    }
}

/// A harmless value for a required argument, by its type (and, for text, its name).
fn harmless(arg: &clap::Arg, dir: &Path) -> Option<String> {
    let id = arg.get_value_parser().type_id();
    if id == TypeId::of::<PathBuf>() {
        // Nothing there: inputs are missing, outputs go to the run's own temp dir.
        Some(dir.join(arg.get_id().as_str()).display().to_string())
    } else if id == TypeId::of::<SocketAddr>() {
        Some("127.0.0.1:0".into())
    } else if id == TypeId::of::<String>() {
        Some(
            match arg.get_id().as_str() {
                "city" => "MIA",  // a city of the embedded data, so the command gets going
                "lat" => "25.76", // `regions lookup LAT`: a point in Miami
                _ => "0",
            }
            .into(),
        )
    } else {
        None
    }
}

/// Arguments that let a command get further (or end sooner) than its required ones alone:
/// `(long, value)`, a value of `None` for a switch. Left out when it is the flag under test.
fn extras(command: &str, dir: &Path) -> Vec<(&'static str, Option<String>)> {
    let path = |name: &str| Some(dir.join(name).display().to_string());
    match command {
        // A small box, so no city table is needed; a refused connection ends the first attempt.
        "regions fetch" => vec![
            ("bbox", Some("-80.20,25.70,-80.19,25.71".into())),
            ("retries", Some("0".into())),
        ],
        "regions build" | "regions sweep" => vec![("city", Some("MIA".into()))],
        "regions map" => vec![("png", path("map.png")), ("no-traces", None)],
        "pseudolabel run" => vec![("progress", Some("quiet".into()))],
        // No models: the server starts (answering 503 for predictions) without loading any.
        "serve" => vec![("models", path("no-models"))],
        _ => vec![],
    }
}

/// Positional arguments after the required ones.
fn tail(command: &str) -> Vec<String> {
    match command {
        "regions lookup" => vec!["-80.19".into()], // LON
        _ => vec![],
    }
}

/// Flags a flag requires (`requires = ...`, which clap does not expose).
fn companions(flag: &str, dir: &Path) -> Vec<String> {
    match flag {
        "target-ade" => vec![format!(
            "--calibrate={}",
            dir.join("labelled.jsonl").display()
        )],
        _ => vec![],
    }
}

/// The full argument list of one run of `--flag=value` (`--flag value` when `spaced`) on `leaf`.
fn arguments(
    leaf: &Leaf,
    flag: &str,
    value: &str,
    spaced: bool,
    dir: &Path,
) -> Result<Vec<String>, String> {
    let name = leaf.path.join(" ");
    let mut args = leaf.path.clone();
    if spaced {
        args.extend([format!("--{flag}"), value.to_string()]);
    } else {
        args.push(format!("--{flag}={value}"));
    }
    args.extend(companions(flag, dir));
    let extras = extras(&name, dir);
    for (long, value) in &extras {
        if *long != flag {
            args.push(match value {
                Some(v) => format!("--{long}={v}"),
                None => format!("--{long}"),
            });
        }
    }
    let mut positionals = Vec::new();
    for arg in leaf.command.get_arguments() {
        let Some(long) = arg.get_long() else {
            if arg.is_positional() && arg.is_required_set() {
                positionals.push(harmless(arg, dir).ok_or_else(|| {
                    format!("`anyd {name}`: no harmless value for {}", arg.get_id())
                })?);
            }
            continue;
        };
        if long == flag || extras.iter().any(|(l, _)| *l == long) {
            continue;
        }
        let id = arg.get_value_parser().type_id();
        let value = if id == TypeId::of::<SocketAddr>() {
            // Never the default port (or any other address): a free loopback port.
            Some("127.0.0.1:0".to_string())
        } else if arg
            .get_default_values()
            .iter()
            .any(|v| v.to_string_lossy().contains("://"))
        {
            // A URL default (the OSM API): a closed loopback port instead, so nothing leaves.
            Some("http://127.0.0.1:9".to_string())
        } else if arg.is_required_set() {
            Some(
                harmless(arg, dir)
                    .ok_or_else(|| format!("`anyd {name}`: no harmless value for --{long}"))?,
            )
        } else {
            None
        };
        if let Some(v) = value {
            args.push(format!("--{long}={v}"));
        }
    }
    if !positionals.is_empty() || !tail(&name).is_empty() {
        args.push("--".into());
        args.extend(positionals);
        args.extend(tail(&name));
    }
    Ok(args)
}

enum Outcome {
    /// A usage error (exit 2) whose first line names the flag.
    Refused,
    /// Ended by itself with this exit code (a run error is fine), or killed after `RUN_WAIT`.
    Ran(Option<i32>),
    Panicked(String),
    /// A usage error that does not name the flag (a test set-up problem, or a vague message).
    Unnamed(String),
}

/// Runs the binary and waits at most `RUN_WAIT`; its process group is killed after that.
fn run(args: &[String], env_remove: &[OsString], dir: &Path, flag: &str) -> Outcome {
    let stderr_path = dir.join("stderr");
    let stderr = std::fs::File::create(&stderr_path).unwrap();
    let mut command = Command::new(env!("CARGO_BIN_EXE_anyd"));
    command
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .env("RUST_BACKTRACE", "0")
        // Its own process group, so that what it started (ffmpeg) goes with it.
        .process_group(0);
    for var in env_remove {
        command.env_remove(var);
    }
    let mut child = command.spawn().expect("starting anyd");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if started.elapsed() > RUN_WAIT {
            let group = format!("-{}", child.id());
            let _ = Command::new("kill")
                .args(["-KILL", "--", &group])
                .stderr(Stdio::null())
                .status();
            let _ = child.kill();
            child.wait().unwrap();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let text = std::fs::read_to_string(&stderr_path).unwrap_or_default();
    let code = status.and_then(|s| s.code());
    if code == Some(101) || text.contains("panicked") {
        return Outcome::Panicked(text);
    }
    if code == Some(2) && text.starts_with("error:") {
        let first = text.lines().next().unwrap_or("").to_string();
        return if first.contains(&format!("--{flag}")) {
            Outcome::Refused
        } else {
            Outcome::Unnamed(text)
        };
    }
    Outcome::Ran(code)
}

#[test]
fn every_numeric_flag_takes_odd_numbers_without_a_panic() {
    let started = Instant::now();
    let mut root = cli::Cli::command();
    root.build();
    let (mut leaves, mut problems) = (Vec::new(), Vec::new());
    walk(&root, &mut Vec::new(), &mut leaves, &mut problems);
    assert!(problems.is_empty(), "{}", problems.join("\n"));

    let found: Vec<String> = leaves
        .iter()
        .flat_map(|l| {
            l.numeric
                .iter()
                .map(move |f| format!("{} --{f}", l.path.join(" ")))
        })
        .collect();
    // The walk itself works: it finds flags of every kind, in every command family.
    for known in [
        "regions fetch --rate",
        "regions fetch --page-size",
        "regions sweep --k",
        "regions lookup --within-m",
        "pseudolabel run --sample-rate",
        "pseudolabel merge --keep",
        "serve --max-batch",
        "serve --filter-max-variance",
    ] {
        assert!(
            found.iter().any(|f| f == known),
            "the walk missed {known}: {found:?}"
        );
    }

    struct Case<'a> {
        leaf: &'a Leaf,
        flag: &'a str,
        value: &'static str,
        must_refuse: bool,
        spaced: bool,
    }
    let cases: Vec<Case> = leaves
        .iter()
        .flat_map(|leaf| {
            leaf.numeric.iter().flat_map(move |flag| {
                let joined = VALUES.iter().map(move |&(value, must_refuse)| Case {
                    leaf,
                    flag,
                    value,
                    must_refuse,
                    spaced: false,
                });
                let spaced = SPACED.iter().map(move |&value| Case {
                    leaf,
                    flag,
                    value,
                    must_refuse: VALUES.iter().any(|&(v, refuse)| v == value && refuse),
                    spaced: true,
                });
                joined.chain(spaced)
            })
        })
        .collect();

    let next = AtomicUsize::new(0);
    let failures = Mutex::new(Vec::<String>::new());
    let tally = Mutex::new((0usize, 0usize)); // (refused, ran)
    std::thread::scope(|scope| {
        for _ in 0..WORKERS {
            scope.spawn(|| {
                while let Some(case) = cases.get(next.fetch_add(1, Ordering::Relaxed)) {
                let dir = tempfile::tempdir().unwrap();
                let shown = format!(
                    "anyd {} --{}{}{}",
                    case.leaf.path.join(" "),
                    case.flag,
                    if case.spaced { " " } else { "=" },
                    case.value
                );
                let args = match arguments(case.leaf, case.flag, case.value, case.spaced, dir.path()) {
                    Ok(args) => args,
                    Err(e) => {
                        failures.lock().unwrap().push(e);
                        continue;
                    }
                };
                // The flags' ANYD_* variables, so the environment cannot change a run.
                let env: Vec<OsString> = case
                    .leaf
                    .command
                    .get_arguments()
                    .filter_map(|a| a.get_env().map(|e| e.to_owned()))
                    .collect();
                let failure = match run(&args, &env, dir.path(), case.flag) {
                    Outcome::Refused => {
                        tally.lock().unwrap().0 += 1;
                        None
                    }
                    Outcome::Ran(code) if case.must_refuse => Some(format!(
                        "{shown}: ran (exit {code:?}), but {} is no usable value: it must be refused while parsing\n  ({})",
                        case.value,
                        args.join(" ")
                    )),
                    Outcome::Ran(_) => {
                        tally.lock().unwrap().1 += 1;
                        None
                    }
                    Outcome::Panicked(stderr) => Some(format!(
                        "{shown}: panicked\n  ({})\n{stderr}",
                        args.join(" ")
                    )),
                    Outcome::Unnamed(stderr) => Some(format!(
                        "{shown}: a usage error whose first line does not name --{}\n  ({})\n{stderr}",
                        case.flag,
                        args.join(" ")
                    )),
                };
                if let Some(f) = failure {
                    failures.lock().unwrap().push(f);
                }
                }
            });
        }
    });
    let (refused, ran) = *tally.lock().unwrap();
    eprintln!(
        "{} numeric flags, {} runs ({refused} refused while parsing, {ran} ran) in {:.1} s",
        found.len(),
        cases.len(),
        started.elapsed().as_secs_f64()
    );
    let failures = failures.into_inner().unwrap();
    assert!(
        failures.is_empty(),
        "{} of {} runs failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n\n")
    );
}
