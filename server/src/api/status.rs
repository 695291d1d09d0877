//! The one mapping from the domain error onto gRPC status codes. Callers see what they did
//! wrong; internal causes are logged here with their full chain and never sent.
use tonic::{Code, Status};

use crate::error::Error;

impl From<Error> for Status {
    fn from(e: Error) -> Self {
        let code = match &e {
            Error::InvalidArgument { .. } => Code::InvalidArgument,
            Error::NotFound(_) => Code::NotFound,
            Error::FailedPrecondition(_) => Code::FailedPrecondition,
            Error::AlreadyExists(_) => Code::AlreadyExists,
            Error::Unauthenticated(_) => Code::Unauthenticated,
            Error::ResourceExhausted(_) => Code::ResourceExhausted,
            Error::Cancelled => Code::Cancelled,
            Error::LeaseLost(_) => Code::Aborted,
            Error::Storage(crate::error::Storage::Full) => Code::ResourceExhausted,
            Error::Storage(crate::error::Storage::ReadOnly) => Code::FailedPrecondition,
            Error::Storage(crate::error::Storage::Unreachable) => Code::Unavailable,
            Error::Internal(cause) => {
                tracing::error!(error = format!("{cause:#}"), "internal error");
                return Status::internal("internal error (details are in the server log)");
            }
        };
        Status::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_argument_names_the_field() {
        let s = Status::from(Error::invalid("header.env", "unknown env \"x\""));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "header.env: unknown env \"x\"");
    }

    #[test]
    fn internal_causes_are_not_sent() {
        let s = Status::from(Error::Internal(anyhow::anyhow!("disk /secret/path full")));
        assert_eq!(s.code(), Code::Internal);
        assert!(!s.message().contains("/secret/path"));
    }

    #[test]
    fn a_full_disk_is_a_storage_problem_without_paths() {
        let e = Error::io("writing /data/jobs/3/best", std::io::Error::from_raw_os_error(28));
        let s = Status::from(e);
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(
            s.message().contains("disk is full") && !s.message().contains("/data"),
            "{}",
            s.message()
        );
        let e = Error::native(
            "saving a checkpoint",
            "Internal torch error: No space left on device (os error 28)",
        );
        assert!(matches!(e, Error::Storage(crate::error::Storage::Full)));
        let e = Error::io("opening", std::io::Error::from_raw_os_error(30));
        assert_eq!(Status::from(e).code(), Code::FailedPrecondition);
    }

    #[test]
    fn each_kind_has_its_code() {
        let cases = [
            (Error::NotFound("dataset 7".into()), Code::NotFound, "dataset 7 not found"),
            (
                Error::FailedPrecondition("env differs".into()),
                Code::FailedPrecondition,
                "env differs",
            ),
            (
                Error::AlreadyExists("dataset 3".into()),
                Code::AlreadyExists,
                "dataset 3 already exists",
            ),
            (
                Error::Unauthenticated("missing token".into()),
                Code::Unauthenticated,
                "missing token",
            ),
            (
                Error::ResourceExhausted("upload over 1 GiB".into()),
                Code::ResourceExhausted,
                "upload over 1 GiB",
            ),
            (
                Error::LeaseLost(4),
                Code::Aborted,
                "job 4 is no longer held by this worker (its lease passed to another)",
            ),
            (
                Error::Storage(crate::error::Storage::Full),
                Code::ResourceExhausted,
                crate::error::Storage::Full.message(),
            ),
            (
                Error::Storage(crate::error::Storage::ReadOnly),
                Code::FailedPrecondition,
                crate::error::Storage::ReadOnly.message(),
            ),
            (
                Error::Storage(crate::error::Storage::Unreachable),
                Code::Unavailable,
                crate::error::Storage::Unreachable.message(),
            ),
        ];
        for (e, code, message) in cases {
            let s = Status::from(e);
            assert_eq!((s.code(), s.message()), (code, message));
        }
    }
}
