//! Settings as their flags take them: a struct whose fields are clap arguments is filled from a
//! TOML file, or checked when built in code, through those same arguments. Each key is an
//! argument's id (the field's name), each value the text its flag would be given, handed to that
//! argument's own value parser; so the file, the command line, the environment and a struct in
//! code are held to one set of rules, written once, on the fields.

use std::any::TypeId;
use std::collections::BTreeMap;
use std::ffi::{OsStr, OsString};
use std::fmt;

use clap::parser::ValueSource;
use clap::{Arg, ArgAction, ArgMatches, Args, Command, FromArgMatches};
use serde::ser::{self, Impossible, Serialize};

/// One field's values, as its flag would be given them (`--{flag}={value}` each).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Setting {
    /// The argument's id: the field's name, the key in a file.
    pub(super) id: String,
    pub(super) values: Vec<OsString>,
}

/// `T`'s arguments alone (no environment variables), their values never split at a delimiter: a
/// setting's values arrive one by one.
pub(super) fn command<T: Args>(name: &'static str) -> Command {
    T::augment_args(Command::new(name)).mut_args(|arg| arg.value_delimiter(None))
}

/// The ids of `command`'s arguments.
pub(super) fn ids(command: &Command) -> Vec<clap::Id> {
    command
        .get_arguments()
        .map(|a| a.get_id().clone())
        .collect()
}

/// The settings of `command`'s arguments that `matches` has from the command line or the
/// environment (not the defaults), with their values as given.
pub(super) fn given(command: &Command, matches: &ArgMatches) -> Vec<Setting> {
    command
        .get_arguments()
        .filter_map(|arg| {
            let id = arg.get_id().as_str();
            let explicit = matches!(
                matches.value_source(id),
                Some(ValueSource::CommandLine | ValueSource::EnvVariable)
            );
            let values = matches.get_raw(id).filter(|_| explicit)?;
            Some(Setting {
                id: id.to_string(),
                values: values.map(OsStr::to_owned).collect(),
            })
        })
        .collect()
}

/// What a TOML value must be for an argument, from the type its value parser makes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Number,
    Boolean,
    Text,
}

impl Kind {
    fn of(arg: &Arg) -> Kind {
        if arg.get_value_parser().type_id() == TypeId::of::<bool>() {
            Kind::Boolean
        } else if anyd_io::flags::takes_number(arg) {
            Kind::Number
        } else {
            Kind::Text
        }
    }

    fn noun(self) -> &'static str {
        match self {
            Kind::Number => "a number",
            Kind::Boolean => "true or false",
            Kind::Text => "a string",
        }
    }
}

/// The texts of a TOML value as `arg`'s flag would be given them, or why it is none of its
/// values: an array for an argument that takes several, one value of its kind otherwise.
fn texts(arg: &Arg, value: &toml::Value) -> Result<Vec<String>, String> {
    let many = matches!(arg.get_action(), ArgAction::Append);
    match value {
        toml::Value::Array(items) if many && items.is_empty() => {
            Err("must name at least one value".to_string())
        }
        toml::Value::Array(items) if many => items.iter().map(|v| scalar(arg, v)).collect(),
        toml::Value::Array(_) => Err(format!("must be {}, not an array", Kind::of(arg).noun())),
        v if many => Err(format!(
            "must be an array of {}s, not {}",
            Kind::of(arg).noun().trim_start_matches("a "),
            article(v.type_str())
        )),
        v => Ok(vec![scalar(arg, v)?]),
    }
}

fn article(noun: &str) -> String {
    match noun.chars().next() {
        Some('a' | 'e' | 'i' | 'o' | 'u') => format!("an {noun}"),
        _ => format!("a {noun}"),
    }
}

fn scalar(arg: &Arg, value: &toml::Value) -> Result<String, String> {
    let kind = Kind::of(arg);
    match (kind, value) {
        (Kind::Number, toml::Value::Integer(i)) => Ok(i.to_string()),
        // `{:?}` keeps the exponent and NaN/inf spelled as the number parsers read them.
        (Kind::Number, toml::Value::Float(f)) => Ok(format!("{f:?}")),
        (Kind::Boolean, toml::Value::Boolean(b)) => Ok(b.to_string()),
        (Kind::Text, toml::Value::String(s)) => Ok(s.clone()),
        (kind, v) => Err(format!(
            "must be {}, not {}",
            kind.noun(),
            article(v.type_str())
        )),
    }
}

/// Why `arg`'s value parser refuses `text`, in its own words (the part of clap's message after
/// the flag's name), or `None` when it takes it.
fn refusal(arg: &Arg, text: &OsStr) -> Option<String> {
    let long = arg.get_long().unwrap_or(arg.get_id().as_str());
    let mut flag = OsString::from(format!("--{long}="));
    flag.push(text);
    let error = Command::new("setting")
        .arg(arg.clone())
        .try_get_matches_from([OsString::from("setting"), flag])
        .err()?;
    if let Some(reason) = std::error::Error::source(&error) {
        return Some(reason.to_string());
    }
    // Errors without a source (a value not among an enum's): clap's message, less its frame.
    let message = error.to_string();
    let message = message.trim_start_matches("error: ");
    let message = message
        .split("\n\nFor more information")
        .next()
        .unwrap_or("");
    Some(message.split_whitespace().collect::<Vec<_>>().join(" "))
}

/// The argument whose id is `id`.
fn argument<'c>(command: &'c Command, id: &str) -> Option<&'c Arg> {
    command.get_arguments().find(|a| a.get_id() == id)
}

/// The settings of a TOML document for `command`'s arguments, each value checked by its
/// argument's value parser. The error names the line and the key.
pub(super) fn from_toml(command: &Command, text: &str) -> Result<Vec<Setting>, String> {
    let table: BTreeMap<toml::Spanned<String>, toml::Spanned<toml::Value>> =
        toml::from_str(text).map_err(|e| e.to_string().trim_end().to_string())?;
    let mut entries: Vec<_> = table.into_iter().collect();
    entries.sort_by_key(|(key, _)| key.span().start);
    let line = |key: &toml::Spanned<String>| text[..key.span().start].matches('\n').count() + 1;
    let mut settings = Vec::with_capacity(entries.len());
    for (key, value) in &entries {
        let name = key.get_ref();
        let Some(arg) = argument(command, name) else {
            let known: Vec<String> = ids(command).iter().map(|id| format!("`{id}`")).collect();
            return Err(format!(
                "line {}: unknown field `{name}`, expected one of {}",
                line(key),
                known.join(", ")
            ));
        };
        // The value as written (a number keeps its spelling).
        let written = text[value.span()].trim();
        let at = |reason: String| format!("line {}: `{name} = {written}`: {reason}", line(key));
        let values = texts(arg, value.get_ref()).map_err(at)?;
        for text in &values {
            if let Some(reason) = refusal(arg, OsStr::new(text)) {
                return Err(at(reason));
            }
        }
        settings.push(Setting {
            id: name.clone(),
            values: values.into_iter().map(OsString::from).collect(),
        });
    }
    Ok(settings)
}

/// `T` from the defaults of `command` and `settings` over them. The error names the field.
pub(super) fn parse<T: FromArgMatches>(
    command: &Command,
    settings: &[Setting],
) -> Result<T, (String, String)> {
    let mut argv: Vec<OsString> = vec![command.get_name().into()];
    for setting in settings {
        let arg = argument(command, &setting.id)
            .ok_or_else(|| (setting.id.clone(), "is no setting".to_string()))?;
        let long = arg.get_long().unwrap_or(arg.get_id().as_str());
        for value in &setting.values {
            let mut flag = OsString::from(format!("--{long}="));
            flag.push(value);
            argv.push(flag);
        }
    }
    let matches = command
        .clone()
        .try_get_matches_from(argv)
        .map_err(|e| (String::new(), e.to_string()))?;
    T::from_arg_matches(&matches).map_err(|e| (String::new(), e.to_string()))
}

/// Checks every field of `value` with its argument's value parser: the first refused names the
/// field, why, and the value.
pub(super) fn check<T: Serialize>(command: &Command, value: &T) -> Result<(), (String, String)> {
    let mut fields = Fields::default();
    // A value that is no struct has no fields to check.
    let _ = value.serialize(&mut fields);
    for (id, value) in fields.found {
        let Some(arg) = argument(command, &id) else {
            continue;
        };
        let texts = texts(arg, &value).map_err(|reason| (id.clone(), reason))?;
        for text in texts {
            if let Some(reason) = refusal(arg, OsStr::new(&text)) {
                return Err((id, format!("{reason}, got {text}")));
            }
        }
    }
    Ok(())
}

/// A serde serializer that takes a struct (or a map, as a struct with flattened fields
/// serializes) apart into its fields' TOML values. A field TOML cannot hold (`None`, a path that
/// is not UTF-8) is left out: it is a value no parser has a range for.
#[derive(Default)]
struct Fields {
    found: Vec<(String, toml::Value)>,
    key: Option<String>,
}

/// The one error of [`Fields`]: not a struct.
#[derive(Debug)]
struct NotAStruct;

impl fmt::Display for NotAStruct {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("not a struct")
    }
}

impl std::error::Error for NotAStruct {}

impl ser::Error for NotAStruct {
    fn custom<M: fmt::Display>(_: M) -> Self {
        NotAStruct
    }
}

impl Fields {
    fn add<V: Serialize + ?Sized>(&mut self, key: String, value: &V) {
        if let Ok(value) = toml::Value::try_from(value) {
            self.found.push((key, value));
        }
    }
}

impl ser::SerializeStruct for &mut Fields {
    type Ok = ();
    type Error = NotAStruct;

    fn serialize_field<V: Serialize + ?Sized>(
        &mut self,
        key: &'static str,
        value: &V,
    ) -> Result<(), NotAStruct> {
        self.add(key.to_string(), value);
        Ok(())
    }

    fn end(self) -> Result<(), NotAStruct> {
        Ok(())
    }
}

impl ser::SerializeMap for &mut Fields {
    type Ok = ();
    type Error = NotAStruct;

    fn serialize_key<K: Serialize + ?Sized>(&mut self, key: &K) -> Result<(), NotAStruct> {
        match toml::Value::try_from(key) {
            Ok(toml::Value::String(key)) => {
                self.key = Some(key);
                Ok(())
            }
            _ => Err(NotAStruct),
        }
    }

    fn serialize_value<V: Serialize + ?Sized>(&mut self, value: &V) -> Result<(), NotAStruct> {
        let key = self.key.take().ok_or(NotAStruct)?;
        self.add(key, value);
        Ok(())
    }

    fn end(self) -> Result<(), NotAStruct> {
        Ok(())
    }
}

/// Everything but a struct or a map is [`NotAStruct`].
macro_rules! not_a_struct {
    ($($method:ident($($arg:ty),*)),* $(,)?) => {$(
        fn $method(self, $(_: $arg),*) -> Result<(), NotAStruct> {
            Err(NotAStruct)
        }
    )*};
}

impl<'a> ser::Serializer for &'a mut Fields {
    type Ok = ();
    type Error = NotAStruct;
    type SerializeSeq = Impossible<(), NotAStruct>;
    type SerializeTuple = Impossible<(), NotAStruct>;
    type SerializeTupleStruct = Impossible<(), NotAStruct>;
    type SerializeTupleVariant = Impossible<(), NotAStruct>;
    type SerializeMap = &'a mut Fields;
    type SerializeStruct = &'a mut Fields;
    type SerializeStructVariant = Impossible<(), NotAStruct>;

    not_a_struct!(
        serialize_bool(bool),
        serialize_i8(i8),
        serialize_i16(i16),
        serialize_i32(i32),
        serialize_i64(i64),
        serialize_u8(u8),
        serialize_u16(u16),
        serialize_u32(u32),
        serialize_u64(u64),
        serialize_f32(f32),
        serialize_f64(f64),
        serialize_char(char),
        serialize_str(&str),
        serialize_bytes(&[u8]),
        serialize_none(),
        serialize_unit(),
        serialize_unit_struct(&'static str),
        serialize_unit_variant(&'static str, u32, &'static str),
    );

    fn serialize_some<V: Serialize + ?Sized>(self, _: &V) -> Result<(), NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_newtype_struct<V: Serialize + ?Sized>(
        self,
        _: &'static str,
        value: &V,
    ) -> Result<(), NotAStruct> {
        value.serialize(self)
    }

    fn serialize_newtype_variant<V: Serialize + ?Sized>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &V,
    ) -> Result<(), NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_tuple_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleStruct, NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, NotAStruct> {
        Err(NotAStruct)
    }

    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, NotAStruct> {
        Ok(self)
    }

    fn serialize_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStruct, NotAStruct> {
        Ok(self)
    }

    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, NotAStruct> {
        Err(NotAStruct)
    }
}
