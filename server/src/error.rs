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
    /// The call was abandoned: its caller went away, its deadline passed, or the server
    /// is stopping.
    #[error("cancelled: the caller went away or the server is stopping")]
    Cancelled,
    /// A worker's write about a running job found the job held by another claim: its lease
    /// ran out (the worker stalled or lost the database) and another worker took the job
    /// over. The write changed nothing; the worker stops the job.
    #[error("job {0} is no longer held by this worker (its lease passed to another)")]
    LeaseLost(i64),
    /// The data folder cannot take the write: the disk is full, or the folder is read-only.
    /// Not the caller's fault and not a bug: the operator can fix it, and the same call
    /// succeeds after. Training jobs that meet it go back to the queue.
    #[error("{}", .0.message())]
    Storage(Storage),
    /// A fault of the server, not of the request (database, file system, native library).
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// Why the data folder refused a write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// No space left on the device (ENOSPC, SQLITE_FULL).
    Full,
    /// A read-only file system or no permission (EROFS, EACCES, SQLITE_READONLY).
    ReadOnly,
    /// The artifact store's bucket refused the call or did not answer (after the client's
    /// retries): down, unreachable, or the credentials are wrong.
    Unreachable,
}

impl Storage {
    /// What the caller can act on; no server paths.
    pub fn message(self) -> &'static str {
        match self {
            Self::Full => {
                "the server's disk is full: nothing was stored; free space in its data folder, then retry"
            }
            Self::ReadOnly => {
                "the server cannot write its data folder (read-only or not permitted): nothing was stored; its operator must make the folder writable"
            }
            Self::Unreachable => {
                "the server's artifact store (its bucket) refused the call or did not answer: nothing was stored; its operator must check the bucket, its endpoint and credentials"
            }
        }
    }

    /// The storage problem an I/O error is, if it is one.
    pub fn of_io(e: &std::io::Error) -> Option<Self> {
        use std::io::ErrorKind;
        match e.kind() {
            ErrorKind::StorageFull | ErrorKind::QuotaExceeded | ErrorKind::FileTooLarge => {
                Some(Self::Full)
            }
            ErrorKind::ReadOnlyFilesystem | ErrorKind::PermissionDenied => Some(Self::ReadOnly),
            _ => None,
        }
    }

    /// The same for a native library's error, which carries only the OS message
    /// (libtorch's safetensors writer, for one).
    pub fn of_message(message: &str) -> Option<Self> {
        if message.contains("No space left on device")
            || message.contains("os error 28")
            || message.contains("Disk quota exceeded")
        {
            Some(Self::Full)
        } else if message.contains("Read-only file system")
            || message.contains("os error 30")
            || message.contains("Permission denied")
        {
            Some(Self::ReadOnly)
        } else {
            None
        }
    }
}

impl Error {
    /// Shorthand for the most common error: a named request field with a bad value.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), reason: reason.into() }
    }

    /// An I/O failure while doing `what` (logged, never sent): a storage problem where it
    /// is one, else internal.
    pub fn io(what: impl std::fmt::Display, e: std::io::Error) -> Self {
        match Storage::of_io(&e) {
            Some(storage) => {
                tracing::warn!(error = %e, "{what}");
                Self::Storage(storage)
            }
            None => Self::Internal(anyhow::Error::new(e).context(what.to_string())),
        }
    }

    /// The same for an error a native library reports as text.
    pub fn native(what: impl std::fmt::Display, e: impl std::fmt::Display) -> Self {
        let message = e.to_string();
        match Storage::of_message(&message) {
            Some(storage) => {
                tracing::warn!(error = %message, "{what}");
                Self::Storage(storage)
            }
            None => Self::Internal(anyhow::anyhow!("{what}: {message}")),
        }
    }

    /// The same error with its field placed inside `prefix` (`params` + `mu` = `params.mu`).
    pub fn within(self, prefix: &str) -> Self {
        match self {
            Self::InvalidArgument { field, reason } => {
                Self::InvalidArgument { field: format!("{prefix}.{field}"), reason }
            }
            other => other,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
