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
            Error::Stopping => Code::Unavailable,
            Error::LeaseLost(_) => Code::Aborted,
            Error::Diverged(_) => Code::FailedPrecondition,
            Error::Storage(crate::error::Storage::Full) => Code::ResourceExhausted,
            Error::Storage(crate::error::Storage::ReadOnly) => Code::FailedPrecondition,
            Error::Storage(crate::error::Storage::Unreachable) => Code::Unavailable,
            Error::Internal(cause) => {
                tracing::error!(error = format!("{cause:#}"), "internal error");
                return Status::internal("internal error (details are in the server log)");
            }
        };
        Status::new(code, crate::error::bounded_message(e.to_string()))
    }
}

/// The status for a call that the server's stopping ended (a stream open at SIGTERM):
/// UNAVAILABLE, which clients retry, reconnecting to this server after its restart or to
/// another one; a Watch resumes from its last seq.
pub fn stopping() -> Status {
    Status::unavailable("the server is stopping: reconnect and resume (Watch from the last seq)")
}

/// The same meaning in every call for what tonic's codec reports about a request: a
/// message over `--max-message-bytes` is RESOURCE_EXHAUSTED (tonic says OUT_OF_RANGE) and a
/// body that does not decode is INVALID_ARGUMENT (tonic says INTERNAL). Every other status
/// is returned as it is.
pub fn inbound(s: Status) -> Status {
    match s.code() {
        Code::OutOfRange if s.message().starts_with("Error, decoded message length too large") => {
            let detail =
                s.message().trim_start_matches("Error, decoded message length too large: ");
            Status::resource_exhausted(format!(
                "request message too large ({detail}; the server's --max-message-bytes): send a smaller message (fewer rows or trajectories a message, or a file in chunks)"
            ))
        }
        Code::Internal if s.message().starts_with("failed to decode Protobuf message") => {
            Status::invalid_argument(format!(
                "the request body is not a valid protobuf message of this method's type ({})",
                crate::error::quote(s.message())
            ))
        }
        _ => s,
    }
}

/// A tower layer around every gRPC route that gives each outcome one code whatever path
/// produced it: tonic's codec errors for requests decoded before the handler runs (see
/// [`inbound`]), and the caller's deadline (`grpc-timeout`) as DEADLINE_EXCEEDED (tonic's
/// own timer, outside this layer, answers CANCELLED; this layer's timer starts first, so it
/// always wins).
#[derive(Debug, Clone, Copy, Default)]
pub struct CodesLayer;

impl<S> tower::Layer<S> for CodesLayer {
    type Service = Codes<S>;

    fn layer(&self, inner: S) -> Codes<S> {
        Codes { inner }
    }
}

/// The service [`CodesLayer`] makes.
#[derive(Debug, Clone)]
pub struct Codes<S> {
    inner: S,
}

type BoxFuture<T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B> tower::Service<http::Request<B>> for Codes<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    B: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, S::Error>>;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let deadline = grpc_timeout(request.headers());
        // The service that was polled ready handles this call; a fresh clone the next.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let call = inner.call(request);
        Box::pin(async move {
            let response = match deadline {
                None => call.await?,
                Some(d) => match tokio::time::timeout(d, call).await {
                    Ok(response) => response?,
                    Err(_) => {
                        return Ok(Status::deadline_exceeded(format!(
                            "the call's deadline ({:.3} s, grpc-timeout) passed before it ended",
                            d.as_secs_f64()
                        ))
                        .into_http());
                    }
                },
            };
            Ok(remap_trailers_only(response))
        })
    }
}

/// A trailers-only response (the status in the headers: a request that failed before its
/// handler ran) with tonic's codec statuses given their codes ([`inbound`]).
fn remap_trailers_only(
    mut response: http::Response<tonic::body::Body>,
) -> http::Response<tonic::body::Body> {
    let Some(status) = Status::from_header_map(response.headers()) else { return response };
    if matches!(status.code(), Code::OutOfRange | Code::Internal) {
        let mapped = inbound(status);
        if matches!(mapped.code(), Code::ResourceExhausted | Code::InvalidArgument) {
            let _ = mapped.add_header(response.headers_mut());
        }
    }
    response
}

/// The `grpc-timeout` header (the gRPC spec: at most 8 digits and a unit H, M, S, m, u, n).
fn grpc_timeout(headers: &http::HeaderMap) -> Option<std::time::Duration> {
    use std::time::Duration;
    let v = headers.get("grpc-timeout")?.to_str().ok()?;
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codec_statuses_get_the_codes_every_handler_uses() {
        let big = Status::out_of_range(
            "Error, decoded message length too large: found 17000000 bytes, the limit is: 16777216 bytes",
        );
        let s = inbound(big);
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(
            s.message().contains("found 17000000 bytes")
                && s.message().contains("--max-message-bytes"),
            "{}",
            s.message()
        );
        let bad = Status::internal("failed to decode Protobuf message: invalid wire type");
        assert_eq!(inbound(bad).code(), Code::InvalidArgument);
        assert_eq!(inbound(Status::internal("disk")).code(), Code::Internal);
        assert_eq!(inbound(Status::out_of_range("step 9")).code(), Code::OutOfRange);
    }

    #[test]
    fn grpc_timeouts_parse_as_the_spec_writes_them() {
        use std::time::Duration;
        let mut h = http::HeaderMap::new();
        for (v, d) in [
            ("100m", Some(Duration::from_millis(100))),
            ("2S", Some(Duration::from_secs(2))),
            ("1H", Some(Duration::from_secs(3600))),
            ("5u", Some(Duration::from_micros(5))),
            ("12345678n", Some(Duration::from_nanos(12_345_678))),
            ("123456789S", None),
            ("10x", None),
            ("S", None),
        ] {
            h.insert("grpc-timeout", v.parse().unwrap());
            assert_eq!(grpc_timeout(&h), d, "{v}");
        }
    }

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
