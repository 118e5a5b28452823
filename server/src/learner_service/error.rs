//! [`ApiError`]: what went wrong with a call, in the terms both APIs answer with, and its one
//! mapping to each of them — [`tonic::Status`] for gRPC ([`ApiError::grpc_code`]) and an HTTP
//! status with a JSON `code` ([`ApiError::http_status`]).
//!
//! | variant | gRPC | HTTP | `code` |
//! |---|---|---|---|
//! | `Invalid` | INVALID_ARGUMENT | 400 | `invalid_argument` |
//! | `NotFound` | NOT_FOUND | 404 | `not_found` |
//! | `Conflict` | FAILED_PRECONDITION | 409 | `failed_precondition` |
//! | `Cancelled` | CANCELLED | 409 | `cancelled` |
//! | `Unauthenticated` | UNAUTHENTICATED | 401 | `unauthenticated` |
//! | `Unavailable` | UNAVAILABLE | 503 | `unavailable` |
//! | `Internal` | INTERNAL | 500 | `internal` |
//!
//! It imports nothing from the service, so every part of it (the manager, the actors' hand-off,
//! the token check, both front ends) can use it without depending on another. There is no
//! blanket conversion from other error types: a caller says what a failure means (not found,
//! conflict, unavailable…); only what is truly unexpected (a storage failure, a bug) becomes
//! [`ApiError::Internal`], through [`ApiError::internal`], which logs it.

use axum::http::StatusCode;

/// What went wrong, in the terms both APIs answer with (see the module docs for the codes).
#[derive(Debug, Clone, PartialEq)]
pub enum ApiError {
    /// The request is malformed or does not validate.
    Invalid(String),
    /// No such run.
    NotFound(String),
    /// The run is not in a state that allows the call (finished, not running, no checkpoint…).
    Conflict(String),
    /// The call's work was cancelled before it completed (the server is shutting down and its
    /// blocking pool dropped it). A run that ends while a call waits for it is `Conflict`, as
    /// for any call on a run that is not running (learner.proto).
    Cancelled(String),
    /// A token is configured and the call lacks it or carries another one.
    Unauthenticated(String),
    /// The server cannot take the call now (shutting down, the run is busy); try again.
    Unavailable(String),
    /// A bug or a storage failure (logged).
    Internal(String),
}

impl ApiError {
    /// An unexpected failure: logged, and answered as INTERNAL / 500.
    pub fn internal(e: impl std::fmt::Display) -> ApiError {
        tracing::error!("internal error: {e:#}");
        ApiError::Internal(format!("{e:#}"))
    }

    /// A blocking task that did not complete: cancelled (the runtime is shutting down) or
    /// panicked (a bug).
    pub fn from_join(e: tokio::task::JoinError) -> ApiError {
        if e.is_cancelled() {
            ApiError::Cancelled("the call was cancelled: the server is shutting down".into())
        } else {
            ApiError::internal(format!("the call failed: {e}"))
        }
    }

    pub fn message(&self) -> &str {
        match self {
            ApiError::Invalid(m)
            | ApiError::NotFound(m)
            | ApiError::Conflict(m)
            | ApiError::Cancelled(m)
            | ApiError::Unauthenticated(m)
            | ApiError::Unavailable(m)
            | ApiError::Internal(m) => m,
        }
    }

    /// The gRPC status code.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ApiError::Invalid(_) => tonic::Code::InvalidArgument,
            ApiError::NotFound(_) => tonic::Code::NotFound,
            ApiError::Conflict(_) => tonic::Code::FailedPrecondition,
            ApiError::Cancelled(_) => tonic::Code::Cancelled,
            ApiError::Unauthenticated(_) => tonic::Code::Unauthenticated,
            ApiError::Unavailable(_) => tonic::Code::Unavailable,
            ApiError::Internal(_) => tonic::Code::Internal,
        }
    }

    /// The HTTP status and the `code` of the JSON error body.
    pub fn http_status(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::Invalid(_) => (StatusCode::BAD_REQUEST, "invalid_argument"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, "failed_precondition"),
            ApiError::Cancelled(_) => (StatusCode::CONFLICT, "cancelled"),
            ApiError::Unauthenticated(_) => (StatusCode::UNAUTHORIZED, "unauthenticated"),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "unavailable"),
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }

    /// Whether the caller caused it (counted as a rejected request), rather than the server.
    pub fn is_rejection(&self) -> bool {
        !matches!(self, ApiError::Internal(_) | ApiError::Cancelled(_))
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

impl std::error::Error for ApiError {}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> tonic::Status {
        tonic::Status::new(e.grpc_code(), e.message())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_error_has_one_grpc_code_and_one_http_status() {
        let all = [
            ApiError::Invalid("a".into()),
            ApiError::NotFound("b".into()),
            ApiError::Conflict("c".into()),
            ApiError::Cancelled("d".into()),
            ApiError::Unauthenticated("e".into()),
            ApiError::Unavailable("f".into()),
            ApiError::Internal("g".into()),
        ];
        let codes: Vec<_> = all.iter().map(|e| e.http_status().1).collect();
        assert_eq!(
            codes,
            [
                "invalid_argument",
                "not_found",
                "failed_precondition",
                "cancelled",
                "unauthenticated",
                "unavailable",
                "internal"
            ]
        );
        let status = tonic::Status::from(ApiError::Cancelled("stopped".into()));
        assert_eq!(
            (status.code(), status.message()),
            (tonic::Code::Cancelled, "stopped")
        );
        assert_eq!(
            ApiError::Conflict(String::new()).http_status().0,
            StatusCode::CONFLICT
        );
    }
}
