//! One function per `ciql` command, grouped by service: build the request, call, print
//! (a table, or JSON with --json).
use tonic::Request;
use tonic::metadata::MetadataValue;

use crate::Conn;

pub mod datasets;
pub mod jobs;
pub mod policies;
pub mod sweeps;
pub mod system;
pub mod video;
pub mod watch;

impl Conn {
    /// Wraps a request message, adding the bearer token when one is configured.
    pub fn request<T>(&self, message: T) -> anyhow::Result<Request<T>> {
        let mut request = Request::new(message);
        if let Some(token) = &self.token {
            let value = MetadataValue::try_from(format!("Bearer {token}"))
                .map_err(|_| anyhow::anyhow!("--token holds characters not allowed in a header"))?;
            request.metadata_mut().insert("authorization", value);
        }
        if let Some(parent) = &self.traceparent {
            let value = MetadataValue::try_from(parent.as_str()).map_err(|_| {
                anyhow::anyhow!("--traceparent holds characters not allowed in a header")
            })?;
            request.metadata_mut().insert("traceparent", value);
        }
        Ok(request)
    }
}

/// `--traceparent`: W3C Trace Context's `traceparent`, version 00: 00-TRACE_ID-SPAN_ID-FLAGS
/// in lowercase hex (32, 16 and 2 digits), neither id all zeros.
pub fn parse_traceparent(s: &str) -> Result<String, String> {
    let parts: Vec<&str> = s.split('-').collect();
    let hex = |p: &str, n: usize| {
        p.len() == n && p.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    };
    let ok = parts.len() == 4
        && parts[0] == "00"
        && hex(parts[1], 32)
        && hex(parts[2], 16)
        && hex(parts[3], 2)
        && parts[1].bytes().any(|b| b != b'0')
        && parts[2].bytes().any(|b| b != b'0');
    if ok {
        Ok(s.to_owned())
    } else {
        Err(format!(
            "{s:?} is not a W3C traceparent (00-<32 hex trace id>-<16 hex span id>-<2 hex flags>, lowercase, ids not all zeros)"
        ))
    }
}

/// Consecutive failed (re)connections after which a follow gives up, one second apart.
const RECONNECT_TRIES: u32 = 60;

/// Whether a stream error means the connection (not the request) failed.
fn connection_lost(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        tonic::Code::Unavailable
            | tonic::Code::Unknown
            | tonic::Code::Internal
            | tonic::Code::Cancelled
    )
}

/// Follows a server stream until it ends or `handle` returns an exit code, reopening it with
/// `open` (which resumes where the caller's state says) when the connection drops, for up
/// to a minute of failures in a row; `lost` hears of each drop. Ctrl-C calls `detached` and
/// ends the follow successfully: what the server runs keeps running.
pub async fn follow<T, Fut>(
    mut open: impl FnMut() -> Fut,
    mut handle: impl FnMut(T) -> Option<std::process::ExitCode>,
    mut lost: impl FnMut(&tonic::Status),
    detached: impl FnOnce(),
) -> anyhow::Result<std::process::ExitCode>
where
    Fut: std::future::Future<Output = anyhow::Result<tonic::Streaming<T>>>,
{
    let pause = || tokio::time::sleep(std::time::Duration::from_secs(1));
    // Listening from here on, not from the first poll: a Ctrl-C while a message is handled
    // (or before the first arrives) is seen by the next wait, never lost.
    let mut interrupt = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
    let mut failures = 0;
    loop {
        let mut stream = match open().await {
            Ok(stream) => stream,
            Err(e)
                if failures < RECONNECT_TRIES
                    && e.downcast_ref::<tonic::Status>()
                        .is_some_and(|s| s.code() == tonic::Code::Unavailable) =>
            {
                failures += 1;
                pause().await;
                continue;
            }
            Err(e) => return Err(e),
        };
        loop {
            let message = tokio::select! {
                m = stream.message() => m,
                _ = interrupt.recv() => {
                    detached();
                    return Ok(std::process::ExitCode::SUCCESS);
                }
            };
            match message {
                Ok(Some(m)) => {
                    failures = 0;
                    if let Some(code) = handle(m) {
                        return Ok(code);
                    }
                }
                Ok(None) => return Ok(std::process::ExitCode::SUCCESS),
                Err(s) if failures < RECONNECT_TRIES && connection_lost(&s) => {
                    failures += 1;
                    lost(&s);
                    pause().await;
                    break;
                }
                Err(s) => return Err(s.into()),
            }
        }
    }
}

/// An error as the user should read it: a gRPC status as its code and message.
pub fn describe(e: &anyhow::Error) -> String {
    match e.downcast_ref::<tonic::Status>() {
        Some(s) => format!("{:?}: {}", s.code(), s.message()),
        None => format!("{e:#}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conn(token: Option<&str>) -> Conn {
        // A lazy channel never connects, so no server is needed to build requests.
        let channel = tonic::transport::Endpoint::from_static("http://127.0.0.1:1").connect_lazy();
        Conn {
            channel,
            token: token.map(str::to_owned),
            json: false,
            addr: String::new(),
            traceparent: None,
        }
    }

    #[test]
    fn a_traceparent_must_be_w3c_version_00() {
        let good = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01";
        assert_eq!(parse_traceparent(good).unwrap(), good);
        for bad in [
            "",
            "01-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01",
            "00-4BF92F3577B34DA6A3CE929D0E0E4736-00f067aa0ba902b7-01",
            "00-00000000000000000000000000000000-00f067aa0ba902b7-01",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-0000000000000000-01",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7",
            "00-4bf92f3577b34da6a3ce929d0e0e473-00f067aa0ba902b7-01",
        ] {
            assert!(parse_traceparent(bad).is_err(), "{bad}");
        }
    }

    #[tokio::test]
    async fn a_traceparent_travels_on_every_call() {
        let mut c = conn(None);
        let parent = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01";
        c.traceparent = Some(parent.into());
        assert_eq!(c.request(()).unwrap().metadata().get("traceparent").unwrap(), parent);
        assert!(conn(None).request(()).unwrap().metadata().get("traceparent").is_none());
    }

    #[tokio::test]
    async fn the_token_travels_as_a_bearer_authorization_header() {
        let request = conn(Some("s3cret")).request(()).unwrap();
        assert_eq!(request.metadata().get("authorization").unwrap(), "Bearer s3cret");
        let request = conn(None).request(()).unwrap();
        assert!(request.metadata().get("authorization").is_none());
    }

    #[tokio::test]
    async fn a_token_that_cannot_be_a_header_is_refused() {
        let err = conn(Some("line\nbreak")).request(()).unwrap_err();
        assert!(err.to_string().contains("--token"), "{err}");
    }

    #[test]
    fn statuses_read_as_code_and_message() {
        let e = anyhow::Error::new(tonic::Status::invalid_argument("header.env: unknown env"));
        assert_eq!(describe(&e), "InvalidArgument: header.env: unknown env");
    }
}
