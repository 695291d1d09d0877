//! The tower layer around every gRPC route that counts and times each call by service,
//! method and status code ([`super::RPC_STARTED`], [`super::RPC_HANDLED`],
//! [`super::RPC_SECONDS`]) and, with traces on, runs it in a span whose parent is the
//! caller's `traceparent`. A call's status is read where gRPC puts it: the response headers
//! of a trailers-only answer (a failed unary call), else the trailers at the body's end; a
//! body dropped before its trailers (the caller went away) is CANCELLED.
use std::collections::HashMap;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use tracing::Instrument as _;

/// Every (service, method) this server answers, by path.
fn known_methods() -> Vec<(String, &'static str, &'static str)> {
    let mut known = Vec::new();
    let mut add = |service: &'static str, method: &'static str| {
        known.push((format!("/{service}/{method}"), service, method));
    };
    for m in crate::api::surface::METHODS {
        let (service, method) = m.split_once('/').expect("Service/Method");
        let service: &'static str = Box::leak(format!("ciql.v1.{service}").into_boxed_str());
        add(service, method);
    }
    add("grpc.health.v1.Health", "Check");
    add("grpc.health.v1.Health", "Watch");
    add("grpc.reflection.v1.ServerReflection", "ServerReflectionInfo");
    add("grpc.reflection.v1alpha.ServerReflection", "ServerReflectionInfo");
    known
}

/// One method's metrics, their handles taken once (a call then costs no key lookup).
struct MethodMetrics {
    service: &'static str,
    method: &'static str,
    started: metrics::Counter,
    seconds: metrics::Histogram,
    /// By code (0 to 16), made at the first call that ends with it.
    handled: [std::sync::OnceLock<metrics::Counter>; 17],
}

impl MethodMetrics {
    fn new(service: &'static str, method: &'static str) -> Self {
        let labels = [("grpc_service", service), ("grpc_method", method)];
        Self {
            service,
            method,
            started: metrics::counter!(super::RPC_STARTED, &labels),
            seconds: metrics::histogram!(super::RPC_SECONDS, &labels),
            handled: Default::default(),
        }
    }

    fn handled(&self, code: tonic::Code) -> &metrics::Counter {
        self.handled[(code as usize).min(16)].get_or_init(|| {
            let labels = [
                ("grpc_service", self.service),
                ("grpc_method", self.method),
                ("grpc_code", code_name(code)),
            ];
            metrics::counter!(super::RPC_HANDLED, &labels)
        })
    }
}

/// The metrics of every method, and of the paths that are none (one shared label pair, so
/// that a caller cannot grow the metrics without bound).
struct Methods {
    by_path: HashMap<String, Arc<MethodMetrics>>,
    unknown: Arc<MethodMetrics>,
}

impl Methods {
    fn get(&self, path: &str) -> &Arc<MethodMetrics> {
        self.by_path.get(path).unwrap_or(&self.unknown)
    }
}

/// A status code's name as gRPC's own implementations label it (`OK`, `InvalidArgument`).
fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "Canceled",
        Unknown => "Unknown",
        InvalidArgument => "InvalidArgument",
        DeadlineExceeded => "DeadlineExceeded",
        NotFound => "NotFound",
        AlreadyExists => "AlreadyExists",
        PermissionDenied => "PermissionDenied",
        ResourceExhausted => "ResourceExhausted",
        FailedPrecondition => "FailedPrecondition",
        Aborted => "Aborted",
        OutOfRange => "OutOfRange",
        Unimplemented => "Unimplemented",
        Internal => "Internal",
        Unavailable => "Unavailable",
        DataLoss => "DataLoss",
        Unauthenticated => "Unauthenticated",
    }
}

/// The layer; see the module's documentation. Make it after the metrics recorder is
/// installed ([`super::serve_metrics`]): it takes its handles from it.
#[derive(Clone)]
pub struct TelemetryLayer {
    methods: Arc<Methods>,
}

impl TelemetryLayer {
    pub fn new() -> Self {
        let by_path = known_methods()
            .into_iter()
            .map(|(path, service, method)| (path, Arc::new(MethodMetrics::new(service, method))))
            .collect();
        let unknown = Arc::new(MethodMetrics::new("unknown", "unknown"));
        Self { methods: Arc::new(Methods { by_path, unknown }) }
    }
}

impl Default for TelemetryLayer {
    fn default() -> Self {
        Self::new()
    }
}

impl<S> tower::Layer<S> for TelemetryLayer {
    type Service = Telemetry<S>;

    fn layer(&self, inner: S) -> Telemetry<S> {
        Telemetry { inner, methods: self.methods.clone() }
    }
}

/// The service [`TelemetryLayer`] makes.
#[derive(Clone)]
pub struct Telemetry<S> {
    inner: S,
    methods: Arc<Methods>,
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B> tower::Service<http::Request<B>> for Telemetry<S>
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

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let started = Instant::now();
        let metrics = self.methods.get(request.uri().path()).clone();
        metrics.started.increment(1);
        let span = super::traces::rpc_span(metrics.service, metrics.method, request.headers());
        // The service that was polled ready handles this call; a fresh clone the next.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let call = {
            let _entered = span.enter();
            inner.call(request)
        };
        Box::pin(async move {
            let mut ended = Ended { metrics, started, span: span.clone(), done: false };
            let response = call.instrument(span).await?;
            if let Some(status) = tonic::Status::from_header_map(response.headers()) {
                ended.record(status.code());
                return Ok(response);
            }
            let (parts, body) = response.into_parts();
            Ok(http::Response::from_parts(
                parts,
                tonic::body::Body::new(Observed { inner: body, ended }),
            ))
        })
    }
}

/// What a call records when it ends (once; a drop before that is CANCELLED).
struct Ended {
    metrics: Arc<MethodMetrics>,
    started: Instant,
    span: tracing::Span,
    done: bool,
}

impl Ended {
    fn record(&mut self, code: tonic::Code) {
        if std::mem::replace(&mut self.done, true) {
            return;
        }
        self.metrics.handled(code).increment(1);
        self.metrics.seconds.record(self.started.elapsed().as_secs_f64());
        self.span.record("rpc.grpc.status_code", code_name(code));
    }
}

impl Drop for Ended {
    fn drop(&mut self) {
        self.record(tonic::Code::Cancelled);
    }
}

/// A response body that records the call's status from its trailers.
struct Observed {
    inner: tonic::body::Body,
    ended: Ended,
}

impl http_body::Body for Observed {
    type Data = bytes::Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref() {
                    let code = tonic::Status::from_header_map(trailers)
                        .map_or(tonic::Code::Ok, |s| s.code());
                    self.ended.record(code);
                }
            }
            // A body that ends without trailers broke the protocol.
            Poll::Ready(None) => self.ended.record(tonic::Code::Unknown),
            Poll::Ready(Some(Err(_))) => self.ended.record(tonic::Code::Internal),
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_has_its_labels_and_strangers_share_one() {
        let layer = TelemetryLayer::new();
        let labels = |path: &str| {
            let m = layer.methods.get(path);
            (m.service, m.method)
        };
        assert_eq!(labels("/ciql.v1.Policies/Act"), ("ciql.v1.Policies", "Act"));
        assert_eq!(labels("/ciql.v1.System/GetInfo"), ("ciql.v1.System", "GetInfo"));
        assert_eq!(labels("/grpc.health.v1.Health/Check"), ("grpc.health.v1.Health", "Check"));
        assert_eq!(labels("/ciql.v1.Policies/Nope"), ("unknown", "unknown"));
        assert_eq!(labels("/x".repeat(1000).as_str()), ("unknown", "unknown"));
        assert_eq!(layer.methods.by_path.len(), crate::api::surface::METHODS.len() + 4);
        assert_eq!(code_name(tonic::Code::Ok), "OK");
        assert_eq!(code_name(tonic::Code::InvalidArgument), "InvalidArgument");
    }
}
