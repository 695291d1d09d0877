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
    /// The server began to stop while the call was open (an upload, a stream): nothing of
    /// it was stored; the caller retries against this server after its restart or another.
    #[error("the server is stopping: nothing of this call was stored; retry when it is back")]
    Stopping,
    /// A training run met a loss or a gradient that is not finite: the job fails with
    /// this reason (nothing non-finite is stored or reported).
    #[error("{0}")]
    Diverged(String),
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

/// Characters of an input that an error message quotes, at most.
pub const QUOTE_CHARS: usize = 200;

/// `s` quoted for an error message: in double quotes, escaped (quotes, backslashes, control
/// characters and every non-ASCII character as `\u{..}`, so that no bidirectional mark or
/// terminal escape reaches a caller's screen or a log), at most [`QUOTE_CHARS`] characters
/// of it, and its length in characters when it was cut. An error never echoes a whole
/// input: a long one would make the status trailer larger than clients accept.
pub fn quote(s: &str) -> String {
    let mut out = String::with_capacity(s.len().min(QUOTE_CHARS) + 2);
    out.push('"');
    let mut chars = s.chars();
    for c in chars.by_ref().take(QUOTE_CHARS) {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            ' '..='~' => out.push(c),
            '\n' => out.push_str("\\n"),
            '\t' => out.push_str("\\t"),
            _ => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
        }
    }
    out.push('"');
    if chars.next().is_some() {
        out.push_str(&format!("... ({} characters)", s.chars().count()));
    }
    out
}

/// Bytes of a status message sent to a caller, at most: a last guard (every input an error
/// quotes is already cut by [`quote`]) so that the trailer always fits a client's limit.
pub const MAX_MESSAGE_BYTES: usize = 2048;

/// `message` cut to [`MAX_MESSAGE_BYTES`] on a character boundary.
pub fn bounded_message(mut message: String) -> String {
    if message.len() > MAX_MESSAGE_BYTES {
        let mut end = MAX_MESSAGE_BYTES - 20;
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        message.truncate(end);
        message.push_str("... (cut)");
    }
    message
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting_escapes_and_cuts_long_inputs() {
        assert_eq!(quote("demo_1"), "\"demo_1\"");
        assert_eq!(quote("a\"b\\c\n"), r#""a\"b\\c\n""#);
        assert_eq!(quote("\u{202e}x\u{1b}"), r#""\u{202e}x\u{1b}""#);
        let long = "x".repeat(20_000);
        let q = quote(&long);
        assert!(q.starts_with(&format!("\"{}\"", "x".repeat(200))), "{q}");
        assert!(q.ends_with("(20000 characters)"), "{q}");
        let marks = "\u{202e}".repeat(10_000);
        assert!(quote(&marks).len() < 2000, "{}", quote(&marks).len());
        let m = bounded_message("\u{e9}".repeat(5000));
        assert!(m.len() <= MAX_MESSAGE_BYTES && m.ends_with("(cut)"));
    }
}
