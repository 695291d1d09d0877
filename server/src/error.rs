//! The domain error: every failure a request can meet, named by what the caller did wrong
//! or what state blocked it. `api::status` is the single place that turns it into a gRPC
//! status; internal causes are logged there and never sent to the caller.

/// What went wrong, in the caller's terms.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The request is malformed; `field` is its path in the request, e.g. `header.env`.
    #[error("{field}: {reason}")]
    InvalidArgument { field: String, reason: String },
    /// A named thing does not exist, e.g. `dataset 7`.
    #[error("{0} not found")]
    NotFound(String),
    /// The request is well-formed but the stored state refuses it.
    #[error("{0}")]
    FailedPrecondition(String),
    /// The thing the request would create exists already.
    #[error("{0} already exists")]
    AlreadyExists(String),
    /// No valid credentials.
    #[error("{0}")]
    Unauthenticated(String),
    /// A configured limit was reached (upload size, trajectory length, queue length).
    #[error("{0}")]
    ResourceExhausted(String),
    /// A fault of the server, not of the request (database, file system, native library).
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

impl Error {
    /// Shorthand for the most common error: a named request field with a bad value.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), reason: reason.into() }
    }

    /// The same error with its field placed inside `prefix` (`params` + `mu` = `params.mu`).
    pub fn within(self, prefix: &str) -> Self {
        match self {
            Self::InvalidArgument { field, reason } => Self::InvalidArgument { field: format!("{prefix}.{field}"), reason },
            other => other,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
