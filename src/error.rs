//! The one error type of the library. Every variant says *what* was wrong and *where*
//! (file, line, field), so the CLI can print it as is.

use std::path::PathBuf;

/// Errors of facecal. Messages name the offending file, line or field and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file was read but its content is not what was expected.
    #[error("{path}{}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
    Parse {
        path: PathBuf,
        line: Option<usize>,
        message: String,
    },
    /// Two inputs that must agree in size do not.
    #[error("{what}: expected {expected}, got {got}")]
    Shape {
        what: String,
        expected: String,
        got: String,
    },
    /// An argument or option value is invalid.
    #[error("{0}")]
    Invalid(String),
    /// A numerical problem was detected (singular system, divergence, NaN...).
    #[error("numerical problem: {message}{}", suggestion.as_ref().map(|s| format!(" (suggestion: {s})")).unwrap_or_default())]
    Numerical {
        message: String,
        suggestion: Option<String>,
    },
    /// An external (black-box) tracker failed.
    #[error("external tracker `{command}`: {message}")]
    External { command: String, message: String },
}

/// A number for a message: as written (`0.25`, `30`) when that is short, else in scientific
/// notation (`1e308`, `1.7e-300`) instead of hundreds of digits.
pub fn shown(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-4..1e7).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Result alias of the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shape mismatch helper.
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Error::Shape {
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }
    /// Invalid argument helper.
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
    /// Numerical problem with a suggestion for the user.
    pub fn numerical(msg: impl Into<String>, suggestion: impl Into<String>) -> Self {
        Error::Numerical {
            message: msg.into(),
            suggestion: Some(suggestion.into()),
        }
    }
    /// I/O error helper.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    /// Parse error helper.
    pub fn parse(
        path: impl Into<PathBuf>,
        line: Option<usize>,
        message: impl Into<String>,
    ) -> Self {
        Error::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }
}
