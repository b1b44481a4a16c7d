//! The one error type of the stages: a config value that is out of range, a model file that cannot
//! be used, or a learned stage that failed while running. Stages validate their config once in
//! `new`; only a learned stage's `step` can fail.

/// A config value outside its allowed range: names the field, the value and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// `field` (dotted path, e.g. `tracker.max_age`) holds `value`, which is not in `expected`.
    #[error("invalid value for `{field}`: {value} (expected {expected})")]
    InvalidConfig {
        /// Dotted path of the offending field.
        field: &'static str,
        /// The value as given.
        value: f64,
        /// The allowed range or set, in words.
        expected: &'static str,
    },
    /// A model file (a learned predictor) could not be read, or it does not fit this build.
    #[error("predictor model {path}: {message}")]
    Model {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A learned stage failed while running: tract's error, or a non-finite output.
    #[error("{stage}: {message}")]
    Run {
        /// The stage.
        stage: &'static str,
        /// What went wrong.
        message: String,
    },
}

/// Checks that `value` is finite and within `[lo, hi]`; the error names `field`.
pub(crate) fn check_range(
    field: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    expected: &'static str,
) -> Result<(), Error> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(Error::InvalidConfig {
            field,
            value,
            expected,
        })
    }
}
