//! What every crate's configuration shares: the one error type, the range check, and the layered
//! loader (built-in defaults, then files laid over them) whose errors name the file, the line and
//! the field.

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use toml::Spanned;
use toml::de::{DeTable, DeValue};

/// A configuration problem, naming where it is.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {reason}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why (the system's message).
        reason: String,
    },
    /// The text is not valid TOML or has unknown or mistyped fields.
    #[error("config {origin}: {message}")]
    Parse {
        /// The file (or the defaults' name) and the line.
        origin: String,
        /// The parser's message, with the field it is about.
        message: String,
    },
    /// A value out of its range, placed in the file and line that set it.
    #[error("config {origin}: {source}")]
    Invalid {
        /// The file that sets the value and the line, or the last file laid over the defaults.
        origin: String,
        /// The [`ConfigError::Range`].
        source: Box<ConfigError>,
    },
    /// A value out of its range.
    #[error("field `{field}` = {value}: expected {expected}")]
    Range {
        /// Dotted field name, e.g. `robot.max_speed_mps`.
        field: String,
        /// The value given.
        value: String,
        /// What is allowed, in words.
        expected: String,
    },
}

impl ConfigError {
    /// `field` holds `value`, which is not `expected`.
    pub fn range(field: &str, value: impl std::fmt::Display, expected: impl Into<String>) -> Self {
        Self::Range {
            field: field.to_owned(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }

    /// The dotted name of the field at fault, where one is known.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Range { field, .. } => Some(field),
            Self::Invalid { source, .. } => source.field(),
            _ => None,
        }
    }
}

/// Checks that `value` is finite and within `[lo, hi]`; the error names `field`.
pub fn check_range(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::range(
            field,
            value,
            format!("a finite number in [{lo}, {hi}]"),
        ))
    }
}

/// A config whose values have ranges, checked once after loading.
pub trait Validate {
    /// The first value out of its range, if any.
    fn validate(&self) -> Result<(), ConfigError>;
}

/// One TOML text and where it comes from (a path, or the name of built-in defaults).
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    /// Where the text comes from, as errors name it.
    pub origin: &'a str,
    /// The TOML text.
    pub text: &'a str,
}

/// A field that was renamed: its old dotted name still loads, with a warning, for one release.
#[derive(Clone, Copy, Debug)]
pub struct Renamed {
    /// The old dotted name, e.g. `policy.orca_person_radius_m`.
    pub old: &'static str,
    /// The new dotted name.
    pub new: &'static str,
}

/// A loaded config and what its layers should change (old field names).
#[derive(Debug)]
pub struct Loaded<T> {
    /// The config.
    pub config: T,
    /// One line per deprecated name used, naming the file and line.
    pub warnings: Vec<String>,
}

/// Reads the file at `path`.
pub fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
        path: path.to_owned(),
        reason: e.to_string(),
    })
}

/// Built-in defaults parsed and checked once, to lay many configs over ([`load_over`]).
#[derive(Clone, Debug)]
pub struct Base<'a> {
    layer: Layer<'a>,
    table: DeTable<'a>,
    warnings: Vec<String>,
}

impl<'a> Base<'a> {
    /// `layer` parsed, its old names moved to their new ones, and read as a `T`.
    pub fn parse<T: DeserializeOwned>(
        layer: Layer<'a>,
        renamed: &[Renamed],
    ) -> Result<Self, ConfigError> {
        let mut warnings = Vec::new();
        let table = parse(layer, renamed, &mut warnings)?;
        read_table::<T>(&table, layer)?;
        Ok(Self {
            layer,
            table,
            warnings,
        })
    }
}

/// `base` overlaid with each of `layers` in turn, table by table at every depth (a partial table
/// keeps the base's other fields), then validated. After each layer the whole config is read
/// again, so that an error names the layer that causes it and its line; a value out of range is
/// placed in the last layer that sets it. Old field names in `renamed` are moved to their new
/// names, each with a warning.
pub fn load<T: DeserializeOwned + Validate>(
    base: Layer,
    layers: &[Layer],
    renamed: &[Renamed],
) -> Result<Loaded<T>, ConfigError> {
    load_over(&Base::parse::<T>(base, renamed)?, layers, renamed)
}

/// [`load`] over defaults already parsed.
pub fn load_over<T: DeserializeOwned + Validate>(
    base: &Base,
    layers: &[Layer],
    renamed: &[Renamed],
) -> Result<Loaded<T>, ConfigError> {
    let mut warnings = base.warnings.clone();
    let mut table = base.table.clone();
    let mut config = None;
    for &layer in layers {
        overlay(&mut table, parse(layer, renamed, &mut warnings)?);
        config = Some(read_table::<T>(&table, layer)?);
    }
    let config = match config {
        Some(config) => config,
        None => read_table(&table, base.layer)?,
    };
    let base = base.layer;
    config.validate().map_err(|e| {
        let field = e.field().unwrap_or_default().to_owned();
        let set_in = |layer: &Layer| {
            let names = values(layer.text, renamed);
            let (_, at) = names.into_iter().find(|(name, _)| *name == field)?;
            Some(place(layer.origin, layer.text, Some(at)))
        };
        let origin = layers
            .iter()
            .rev()
            .find_map(set_in)
            .or_else(|| layers.last().map(|l| l.origin.to_owned()))
            .unwrap_or_else(|| base.origin.to_owned());
        ConfigError::Invalid {
            origin,
            source: Box::new(e),
        }
    })?;
    Ok(Loaded { config, warnings })
}

/// `layer` parsed, its old names moved to their new ones.
fn parse<'i>(
    layer: Layer<'i>,
    renamed: &[Renamed],
    warnings: &mut Vec<String>,
) -> Result<DeTable<'i>, ConfigError> {
    let mut table = DeTable::parse(layer.text)
        .map_err(|e| parse_error(layer, &e))?
        .into_inner();
    for r in renamed {
        if let Some(value) = take(&mut table, r.old) {
            warnings.push(format!(
                "config {}: `{}` is deprecated, use `{}`",
                place(layer.origin, layer.text, Some(value.span())),
                r.old,
                r.new
            ));
            put(&mut table, r.new, value);
        }
    }
    Ok(table)
}

/// Removes the value at the dotted path `name`.
fn take<'i>(table: &mut DeTable<'i>, name: &str) -> Option<Spanned<DeValue<'i>>> {
    match name.split_once('.') {
        None => table.remove(name),
        Some((head, rest)) => match table.get_mut(head).map(Spanned::get_mut) {
            Some(DeValue::Table(t)) => take(t, rest),
            _ => None,
        },
    }
}

/// Sets the value at the dotted path `name`, making the tables on the way.
fn put<'i>(table: &mut DeTable<'i>, name: &str, value: Spanned<DeValue<'i>>) {
    let span = value.span();
    match name.split_once('.') {
        None => {
            table.insert(Spanned::new(span, name.to_owned().into()), value);
        }
        Some((head, rest)) => {
            if !matches!(
                table.get(head).map(Spanned::get_ref),
                Some(DeValue::Table(_))
            ) {
                let empty = Spanned::new(span.clone(), DeValue::Table(DeTable::new()));
                table.insert(Spanned::new(span, head.to_owned().into()), empty);
            }
            if let Some(DeValue::Table(t)) = table.get_mut(head).map(Spanned::get_mut) {
                put(t, rest, value);
            }
        }
    }
}

/// The config that `table` (everything laid so far, the last layer being `layer`) describes.
fn read_table<T: DeserializeOwned>(table: &DeTable, layer: Layer) -> Result<T, ConfigError> {
    let whole = toml::de::Deserializer::from(Spanned::new(0..0, table.clone()));
    T::deserialize(whole).map_err(|e| parse_error(layer, &e))
}

/// Lays `over` onto `base` table by table, keeping where each value was written, so that an
/// error in a value of `over` points into its own file.
fn overlay<'i>(base: &mut DeTable<'i>, over: DeTable<'i>) {
    for (key, value) in over {
        let span = value.span();
        match (
            base.get_mut(key.get_ref().as_ref()).map(Spanned::get_mut),
            value.into_inner(),
        ) {
            (Some(DeValue::Table(b)), DeValue::Table(o)) => overlay(b, o),
            (_, v) => {
                base.insert(key, Spanned::new(span, v));
            }
        }
    }
}

/// Every value `text` sets, as its dotted field name (old names as their new ones) and where the
/// value is written.
fn values(text: &str, renamed: &[Renamed]) -> Vec<(String, Range<usize>)> {
    fn walk(table: &DeTable, prefix: &str, out: &mut Vec<(String, Range<usize>)>) {
        for (key, value) in table {
            let name = format!("{prefix}{}", key.get_ref());
            if let DeValue::Table(t) = value.get_ref() {
                walk(t, &format!("{name}."), out);
            }
            out.push((name, value.span()));
        }
    }
    let mut out = Vec::new();
    if let Ok(table) = DeTable::parse(text) {
        walk(table.get_ref(), "", &mut out);
    }
    for (name, _) in &mut out {
        if let Some(r) = renamed.iter().find(|r| r.old == name) {
            *name = r.new.to_owned();
        }
    }
    out
}

/// A parse error of `layer`: its place, and the field whose value it is in when the message
/// does not say (a type error quotes no name).
fn parse_error(layer: Layer, e: &toml::de::Error) -> ConfigError {
    let field = e.span().and_then(|at| {
        values(layer.text, &[])
            .into_iter()
            .filter(|(_, s)| s.contains(&at.start))
            .min_by_key(|(_, s)| s.len())
    });
    ConfigError::Parse {
        origin: place(layer.origin, layer.text, e.span()),
        message: match field {
            Some((name, _)) => format!("`{name}`: {}", e.message()),
            None => e.message().to_owned(),
        },
    }
}

/// `origin` and, when `span` is known, the line of `text` it starts on.
fn place(origin: &str, text: &str, span: Option<Range<usize>>) -> String {
    match span {
        Some(s) => {
            let line = 1 + text.as_bytes()[..s.start.min(text.len())]
                .iter()
                .filter(|&&b| b == b'\n')
                .count();
            format!("{origin} line {line}")
        }
        None => origin.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    use super::*;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        speed: Speed,
        name: String,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Speed {
        max_mps: f64,
        accel_mps2: f64,
    }

    impl Validate for Demo {
        fn validate(&self) -> Result<(), ConfigError> {
            check_range("speed.max_mps", self.speed.max_mps, 0.0, 3.0)
        }
    }

    const BASE: Layer = Layer {
        origin: "defaults",
        text: "name = \"a\"\n[speed]\nmax_mps = 1.0\naccel_mps2 = 2.0\n",
    };
    const RENAMED: &[Renamed] = &[Renamed {
        old: "speed.top_mps",
        new: "speed.max_mps",
    }];

    fn load_over(text: &str) -> Result<Loaded<Demo>, ConfigError> {
        load(
            BASE,
            &[Layer {
                origin: "robot.toml",
                text,
            }],
            RENAMED,
        )
    }

    #[test]
    fn a_partial_table_keeps_the_other_defaults() {
        let d = load_over("[speed]\nmax_mps = 0.7\n").unwrap().config;
        assert_eq!(d.speed.max_mps, 0.7);
        assert_eq!(d.speed.accel_mps2, 2.0);
        assert_eq!(d.name, "a");
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let e = load_over("name = \"b\"\n[speed]\nmax_mps = 7.0\n").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("robot.toml line 3"), "{msg}");
        assert!(msg.contains("speed.max_mps"), "{msg}");
        let e = load_over("[speed]\naccel_mps2 = \"fast\"\n").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("robot.toml line 2") && msg.contains("speed.accel_mps2"),
            "{msg}"
        );
        let e = load_over("[speed]\nmax_mpss = 1.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("robot.toml line 2") && e.contains("max_mpss"),
            "{e}"
        );
    }

    #[test]
    fn an_old_name_loads_with_a_warning_naming_its_line() {
        let l = load_over("\n[speed]\ntop_mps = 0.5\n").unwrap();
        assert_eq!(l.config.speed.max_mps, 0.5);
        assert_eq!(l.warnings.len(), 1);
        assert!(
            l.warnings[0].contains("robot.toml line 3"),
            "{:?}",
            l.warnings
        );
        assert!(
            l.warnings[0].contains("`speed.max_mps`"),
            "{:?}",
            l.warnings
        );
        let e = load_over("[speed]\ntop_mps = 9.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("robot.toml line 2") && e.contains("speed.max_mps"),
            "{e}"
        );
    }

    #[test]
    fn the_range_check_refuses_nan_and_names_the_field() {
        let e = check_range("a.b", f64::NAN, 0.0, 1.0).unwrap_err();
        assert_eq!(e.field(), Some("a.b"));
        assert!(check_range("a.b", 1.0, 0.0, 1.0).is_ok());
    }
}
