//! Why columns could not be mapped, with messages that name the header and `--columns`.

fn quoted(header: &[String]) -> String {
    header
        .iter()
        .map(|h| format!("{h:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `"a" and "b" both`, `"a", "b" and "c" all`.
fn several(columns: &[String]) -> String {
    let q: Vec<String> = columns.iter().map(|c| format!("{c:?}")).collect();
    match &q[..] {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!(
            "{} and {last} {}",
            rest.join(", "),
            if q.len() == 2 { "both" } else { "all" }
        ),
    }
}

fn missing(keys: &[&str], nouns: &[&str], header: &[String]) -> String {
    let flag: Vec<String> = keys.iter().map(|k| format!("{k}=<column>")).collect();
    format!(
        "no {} column (columns: {}); name {} with --columns {}",
        nouns.join(" or "),
        quoted(header),
        if keys.len() == 1 { "it" } else { "them" },
        flag.join(",")
    )
}

/// Why columns could not be mapped. Header problems are reported by the readers with the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ColumnError {
    #[error(
        "--columns: {entry:?} is not FIELD=COLUMN (e.g. --columns lat=Latitude,lon=Longitude)"
    )]
    Syntax { entry: String },
    #[error("--columns: unknown field {key:?} for a {what} (fields: {known})")]
    UnknownField {
        key: String,
        what: &'static str,
        known: String,
    },
    #[error("--columns: {key}= names no column")]
    EmptyColumn { key: String },
    #[error("--columns: the {key} field is given twice")]
    DuplicateField { key: String },
    #[error("--columns: column {column:?} is given for both {first} and {second}")]
    DuplicateColumn {
        column: String,
        first: String,
        second: String,
    },
    #[error("--columns {key}={column}: no column {column:?} in the header (columns: {})", quoted(.header))]
    NotInHeader {
        key: String,
        column: String,
        header: Vec<String>,
    },
    #[error("columns {} look like the {noun}; choose one with --columns {key}=<column>", several(.columns))]
    Ambiguous {
        key: &'static str,
        noun: &'static str,
        columns: Vec<String>,
    },
    #[error("{}", missing(.keys, .nouns, .header))]
    Missing {
        keys: Vec<&'static str>,
        nouns: Vec<&'static str>,
        header: Vec<String>,
    },
}
