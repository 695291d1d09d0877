//! OpenTelemetry traces over OTLP/gRPC, on when `OTEL_EXPORTER_OTLP_ENDPOINT` (or
//! `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`) is set and `OTEL_SDK_DISABLED` is not `true`; the
//! exporter reads the other standard variables itself (headers, timeout, compression), and
//! `OTEL_SERVICE_NAME` names the service (`ciqld` otherwise).
//!
//! Spans: one per gRPC call (its parent the caller's `traceparent` header, W3C Trace
//! Context), one per job attempt (its parent the `traceparent` of the call that created the
//! job, stored with the job, so a worker in another process continues the caller's trace),
//! and one per phase of the attempt: `fetch`, `warm-up`, `updates` (with a `screening` per
//! screening), `re-test` per kept checkpoint, `publish`. With traces off no span is made.
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context as _;
use opentelemetry::propagation::TextMapPropagator as _;
use opentelemetry::trace::TracerProvider as _;
use opentelemetry_sdk::propagation::TraceContextPropagator;
use opentelemetry_sdk::trace::SdkTracerProvider;
use tracing_opentelemetry::OpenTelemetrySpanExt as _;

static ON: AtomicBool = AtomicBool::new(false);

/// Whether spans are made (an exporter is installed).
pub fn on() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Whether the standard variables ask for traces.
pub fn asked() -> bool {
    let set = |name: &str| std::env::var(name).is_ok_and(|v| !v.trim().is_empty());
    let disabled = std::env::var("OTEL_SDK_DISABLED").is_ok_and(|v| v.eq_ignore_ascii_case("true"));
    !disabled && (set("OTEL_EXPORTER_OTLP_ENDPOINT") || set("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT"))
}

/// The tracer provider exporting over OTLP/gRPC; build it inside the tokio runtime that
/// stays up while the process runs (the exporter's channel lives on it). Flush it with
/// [`SdkTracerProvider::shutdown`] before the process ends.
pub fn provider(role: super::Role) -> anyhow::Result<SdkTracerProvider> {
    let exporter = opentelemetry_otlp::SpanExporter::builder()
        .with_tonic()
        .build()
        .context("building the OTLP span exporter (OTEL_EXPORTER_OTLP_ENDPOINT)")?;
    let service = std::env::var("OTEL_SERVICE_NAME").unwrap_or_else(|_| "ciqld".into());
    let resource = opentelemetry_sdk::Resource::builder()
        .with_service_name(service)
        .with_attribute(opentelemetry::KeyValue::new("service.version", crate::VERSION))
        .with_attribute(opentelemetry::KeyValue::new("ciql.role", role.name()))
        .build();
    Ok(SdkTracerProvider::builder().with_batch_exporter(exporter).with_resource(resource).build())
}

/// The tracing layer that hands spans to `provider`, and traces turned on.
pub fn layer<S>(provider: &SdkTracerProvider) -> impl tracing_subscriber::Layer<S>
where
    S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    ON.store(true, Ordering::Relaxed);
    tracing_opentelemetry::layer().with_tracer(provider.tracer("ciqld"))
}

/// The context a `traceparent` (and `tracestate`) carries, if it parses.
fn parent_of(get: impl Fn(&str) -> Option<String>) -> Option<opentelemetry::Context> {
    let mut fields = HashMap::new();
    for key in ["traceparent", "tracestate"] {
        if let Some(v) = get(key) {
            fields.insert(key.to_owned(), v);
        }
    }
    fields.contains_key("traceparent").then(|| TraceContextPropagator::new().extract(&fields))
}

/// The span of one gRPC call, its parent the caller's `traceparent` header.
pub fn rpc_span(service: &str, method: &str, headers: &http::HeaderMap) -> tracing::Span {
    if !on() {
        return tracing::Span::none();
    }
    let span = tracing::info_span!(
        "rpc",
        otel.name = format!("{service}/{method}"),
        otel.kind = "server",
        rpc.system = "grpc",
        rpc.service = service,
        rpc.method = method,
        rpc.grpc.status_code = tracing::field::Empty,
    );
    let header = |key: &str| headers.get(key)?.to_str().ok().map(str::to_owned);
    if let Some(parent) = parent_of(header) {
        let _ = span.set_parent(parent);
    }
    span
}

/// The current span's context as a `traceparent`, to store with work that another process
/// continues (a job); None with traces off or outside any span.
pub fn current_traceparent() -> Option<String> {
    if !on() {
        return None;
    }
    let context = tracing::Span::current().context();
    let mut fields: HashMap<String, String> = HashMap::new();
    TraceContextPropagator::new().inject_context(&context, &mut fields);
    fields.remove("traceparent")
}

/// The span of one attempt at a job, continuing the trace of the call that created it.
pub fn attempt_span(job: i64, attempt: u32, worker: &str, parent: Option<&str>) -> tracing::Span {
    if !on() {
        return tracing::Span::none();
    }
    let span = tracing::info_span!(
        "job attempt",
        otel.name = format!("job {job} attempt {attempt}"),
        ciql.job = job,
        ciql.attempt = attempt,
        ciql.worker = worker,
    );
    if let Some(parent) =
        parent.and_then(|p| parent_of(|key| (key == "traceparent").then(|| p.to_owned())))
    {
        let _ = span.set_parent(parent);
    }
    span
}

/// The span of one phase of an attempt (`fetch`, `warm-up`, `updates`, `screening`,
/// `re-test`, `publish`), a child of the current span.
pub fn phase(name: &'static str) -> tracing::Span {
    if !on() {
        return tracing::Span::none();
    }
    tracing::info_span!("phase", otel.name = name, ciql.step = tracing::field::Empty)
}
