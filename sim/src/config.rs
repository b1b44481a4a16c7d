//! Validation shared by every config struct of the simulator.

/// A config value outside its allowed range: names the field, the value and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid value for `{field}`: {value} (expected {expected})")]
pub struct ConfigError {
    /// Dotted path of the offending field, e.g. `humans.radius_min_m`.
    pub field: String,
    /// The value as given.
    pub value: String,
    /// The allowed range or set, in words.
    pub expected: String,
}

impl ConfigError {
    /// A new error for `field`.
    pub fn new(field: &str, value: impl std::fmt::Display, expected: impl Into<String>) -> Self {
        Self {
            field: field.to_owned(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Checks that `value` is finite and within `[lo, hi]`.
pub fn check_range(field: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            value,
            format!("a finite number in [{lo}, {hi}]"),
        ))
    }
}

/// Overlays `over` onto `base`, table by table: how a config file overrides the defaults it
/// leaves out, however deep (a partial `[robot]` table keeps the base's other robot fields).
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}
