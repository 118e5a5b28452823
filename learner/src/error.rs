//! The learner's error type: every fallible function returns [`Result`], and every error says
//! what was being done (the tensor, file or field involved) so a bad input never ends in a panic
//! or an anonymous message.

use std::path::PathBuf;

/// Everything that can go wrong inside the learner.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A candle operation failed; `context` names the operation or tensor.
    #[error("{context}: {source}")]
    Tensor {
        context: String,
        #[source]
        source: candle_core::Error,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its content is not what the format requires (truncated, wrong tensor
    /// shape or dtype, NaN, missing metadata…).
    #[error("{}: {message}", path.display())]
    BadFile { path: PathBuf, message: String },
    /// The caller asked the work to stop (a run's stop request, server shutdown).
    #[error("cancelled")]
    Cancelled,
    /// An argument is invalid (shapes that do not agree, NaN in a transition, bad configuration).
    #[error("{0}")]
    Invalid(String),
}

/// The learner's result type.
pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

impl From<candle_core::Error> for LearnerError {
    fn from(source: candle_core::Error) -> Self {
        LearnerError::Tensor {
            context: "tensor operation".to_string(),
            source,
        }
    }
}

/// Adds context to candle errors: `x.matmul(&w).ctx("critic layer 0")?`.
pub trait Context<T> {
    fn ctx(self, context: &str) -> Result<T>;
    fn with_ctx<F: FnOnce() -> String>(self, context: F) -> Result<T>;
}

impl<T> Context<T> for std::result::Result<T, candle_core::Error> {
    fn ctx(self, context: &str) -> Result<T> {
        self.map_err(|source| LearnerError::Tensor {
            context: context.to_string(),
            source,
        })
    }

    fn with_ctx<F: FnOnce() -> String>(self, context: F) -> Result<T> {
        self.map_err(|source| LearnerError::Tensor {
            context: context(),
            source,
        })
    }
}

/// Shorthand for an [`LearnerError::Invalid`] error.
pub(crate) fn invalid(message: impl Into<String>) -> LearnerError {
    LearnerError::Invalid(message.into())
}

/// Returns `Err(LearnerError::Invalid(..))` from the enclosing function unless `cond` holds.
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        if !$cond {
            return Err($crate::error::LearnerError::Invalid(format!($($fmt)+)));
        }
    };
}
pub(crate) use ensure;
