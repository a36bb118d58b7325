//! The service's error type: a kind that maps one-to-one onto gRPC status codes
//! and HTTP status codes, a message for humans, and the offending request field.
//!
//! The whole table (the README's service section repeats it); the HTTP layer
//! adds the rows without a kind, and every HTTP error has the body
//! `{"error": {"code", "message", "field"}}`:
//!
//! | when | gRPC code | HTTP | kind |
//! |---|---|---|---|
//! | a malformed or impossible request: bad value, unknown or mistyped JSON field, impossible state, absurd timestamp | INVALID_ARGUMENT | 400 | `InvalidArgument` |
//! | no or wrong bearer token | UNAUTHENTICATED | 401 | `Unauthenticated` |
//! | unknown scene, model or HTTP route | NOT_FOUND | 404 | `NotFound` |
//! | an HTTP route without this method | (UNIMPLEMENTED) | 405 | HTTP only, code UNIMPLEMENTED |
//! | the scene id is taken | ALREADY_EXISTS | 409 | `AlreadyExists` |
//! | a reload that failed validation or lacks the default model; a scene whose filter diverged | FAILED_PRECONDITION | 412 | `FailedPrecondition` |
//! | a request over `--max-request-bytes` | RESOURCE_EXHAUSTED | 413 | HTTP: code RESOURCE_EXHAUSTED |
//! | a request target over 8 KiB | - | 414 | HTTP only, code INVALID_ARGUMENT |
//! | a body that is not `application/json` | - | 415 | HTTP only, code INVALID_ARGUMENT |
//! | the scene cap, the particle budget or the worker queue is full | RESOURCE_EXHAUSTED | 429 | `ResourceExhausted` |
//! | a bug | INTERNAL | 500 | `Internal` |
//! | models not loaded yet, or shutting down | UNAVAILABLE | 503 | `Unavailable` |

use std::fmt;

/// What went wrong, in gRPC's vocabulary (the HTTP status follows from it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The request is malformed or a value is out of its allowed range (HTTP 400).
    InvalidArgument,
    /// An unknown scene or model (HTTP 404).
    NotFound,
    /// A scene with this id exists already (HTTP 409).
    AlreadyExists,
    /// A server-wide capacity is exhausted: scenes, particles, worker queue (HTTP 429).
    ResourceExhausted,
    /// The request cannot run in the current state, e.g. a model reload that failed validation (HTTP 412).
    FailedPrecondition,
    /// Missing or wrong bearer token (HTTP 401).
    Unauthenticated,
    /// Not ready, or shutting down (HTTP 503).
    Unavailable,
    /// A bug or an unexpected failure inside the server (HTTP 500).
    Internal,
}

impl ErrorKind {
    /// The gRPC status code name, e.g. `INVALID_ARGUMENT`.
    pub fn code_name(self) -> &'static str {
        match self {
            ErrorKind::InvalidArgument => "INVALID_ARGUMENT",
            ErrorKind::NotFound => "NOT_FOUND",
            ErrorKind::AlreadyExists => "ALREADY_EXISTS",
            ErrorKind::ResourceExhausted => "RESOURCE_EXHAUSTED",
            ErrorKind::FailedPrecondition => "FAILED_PRECONDITION",
            ErrorKind::Unauthenticated => "UNAUTHENTICATED",
            ErrorKind::Unavailable => "UNAVAILABLE",
            ErrorKind::Internal => "INTERNAL",
        }
    }

    /// The HTTP status code.
    pub fn http_status(self) -> u16 {
        match self {
            ErrorKind::InvalidArgument => 400,
            ErrorKind::NotFound => 404,
            ErrorKind::AlreadyExists => 409,
            ErrorKind::ResourceExhausted => 429,
            ErrorKind::FailedPrecondition => 412,
            ErrorKind::Unauthenticated => 401,
            ErrorKind::Unavailable => 503,
            ErrorKind::Internal => 500,
        }
    }
}

/// An error answered to a client.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ServiceError {
    /// The kind.
    pub kind: ErrorKind,
    /// Explanation.
    pub message: String,
    /// Offending request field path (e.g. `measurement.agents[1].values[0]`), empty if none.
    pub field: String,
}

impl fmt::Display for ServiceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "{}: {}", self.field, self.message)
        }
    }
}

impl ServiceError {
    /// An error of `kind` without a field.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self { kind, message: message.into(), field: String::new() }
    }

    /// INVALID_ARGUMENT for `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { kind: ErrorKind::InvalidArgument, message: message.into(), field: field.into() }
    }

    /// NOT_FOUND for `field`.
    pub fn not_found(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { kind: ErrorKind::NotFound, message: message.into(), field: field.into() }
    }

    /// RESOURCE_EXHAUSTED.
    pub fn exhausted(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::ResourceExhausted, message)
    }

    /// INTERNAL.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Internal, message)
    }

    /// The same error with `prefix.` prepended to its field path (or the field set
    /// to `prefix` when it had none).
    pub fn under(mut self, prefix: &str) -> Self {
        self.field = match (prefix.is_empty(), self.field.is_empty()) {
            (true, _) => self.field,
            (false, true) => prefix.to_string(),
            (false, false) if self.field.starts_with('[') => format!("{prefix}{}", self.field),
            (false, false) => format!("{prefix}.{}", self.field),
        };
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_nest_and_display() {
        let e = ServiceError::invalid("values[1]", "is not finite").under("agents[0]").under("measurement");
        assert_eq!(e.field, "measurement.agents[0].values[1]");
        assert_eq!(e.to_string(), "measurement.agents[0].values[1]: is not finite");
        assert_eq!(ServiceError::invalid("", "x").under("history").field, "history");
        assert_eq!(ServiceError::invalid("[2]", "x").under("history").field, "history[2]");
        assert_eq!(ServiceError::exhausted("full").to_string(), "full");
        assert_eq!(ErrorKind::ResourceExhausted.http_status(), 429);
        assert_eq!(ErrorKind::InvalidArgument.code_name(), "INVALID_ARGUMENT");
    }
}
