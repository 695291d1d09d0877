//! Operations: Prometheus metrics on `--metrics-addr` and OpenTelemetry traces over OTLP.
//!
//! Metrics are recorded through the `metrics` facade wherever the event happens (the gRPC
//! layer, the inference threads, the scheduler, the artifact store) and rendered by
//! `metrics-exporter-prometheus` on its own HTTP listener. Without `--metrics-addr` no
//! recorder is installed and every recording is a no-op. Every metric is listed in
//! [`METRICS`] (name, type, labels, meaning); the README's table is checked against it.
//!
//! Gauges are set by [`sampler`] every [`sampler::EVERY`] and expire [`GAUGE_IDLE`] after
//! their last setting, so a finished job's gauges go away by themselves.
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context as _;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};
use metrics_util::MetricKindMask;

pub mod grpc;
pub mod sampler;
pub mod traces;

/// What a metric is, in Prometheus's terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Counter,
    Gauge,
    Histogram,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Counter => "counter",
            Self::Gauge => "gauge",
            Self::Histogram => "histogram",
        }
    }
}

/// One exported metric.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    pub name: &'static str,
    pub kind: Kind,
    /// Its labels, comma-separated ("" for none).
    pub labels: &'static str,
    pub help: &'static str,
    /// Which processes export it: `serve`, `worker`, or both.
    pub from: &'static str,
}

macro_rules! metrics_table {
    ($($konst:ident = $name:literal, $kind:ident, $labels:literal, $from:literal, $help:literal;)*) => {
        $(#[doc = $help] pub const $konst: &str = $name;)*
        /// Every metric ciqld exports.
        pub const METRICS: &[Metric] = &[
            $(Metric { name: $name, kind: Kind::$kind, labels: $labels, help: $help, from: $from },)*
        ];
    };
}

metrics_table! {
    BUILD_INFO = "ciql_build_info", Gauge, "version, role", "both",
        "1, labelled with the ciqld version and the process's role (serve or worker).";
    RPC_STARTED = "ciql_grpc_server_started_total", Counter, "grpc_service, grpc_method", "serve",
        "gRPC calls received.";
    RPC_HANDLED = "ciql_grpc_server_handled_total", Counter, "grpc_service, grpc_method, grpc_code", "serve",
        "gRPC calls ended, by status code (CANCELLED where the caller went away first).";
    RPC_SECONDS = "ciql_grpc_server_handling_seconds", Histogram, "grpc_service, grpc_method", "serve",
        "Time from a call's arrival to its status (for streams: the stream's whole life).";
    ACT_QUEUE_SECONDS = "ciql_act_queue_seconds", Histogram, "", "serve",
        "Act and Control requests: time waiting for the policy's inference thread.";
    ACT_COMPUTE_SECONDS = "ciql_act_compute_seconds", Histogram, "", "serve",
        "Time of one forward pass (one batch of Act and Control requests).";
    ACT_BATCH_ROWS = "ciql_act_batch_rows", Histogram, "", "serve",
        "Observations in one forward pass.";
    ACT_BATCH_REQUESTS = "ciql_act_batch_requests", Histogram, "", "serve",
        "Requests answered by one forward pass.";
    CONTROL_STREAMS = "ciql_control_streams", Gauge, "", "serve",
        "Control streams open.";
    CONTROL_TICKS = "ciql_control_ticks_total", Counter, "", "serve",
        "Control observations answered.";
    CONTROL_TICKS_LATE = "ciql_control_ticks_late_total", Counter, "", "serve",
        "Control observations answered later than one period of the stream's rate_hz after they arrived.";
    POLICY_CACHE_HITS = "ciql_policy_cache_hits_total", Counter, "", "serve",
        "Act, Control and reward calls that found their checkpoint loaded.";
    POLICY_CACHE_LOADS = "ciql_policy_cache_loads_total", Counter, "result", "serve",
        "Checkpoint loads into the policy cache (result: ok or error).";
    POLICY_CACHE_EVICTIONS = "ciql_policy_cache_evictions_total", Counter, "", "serve",
        "Checkpoints dropped from the full cache, least recently used first.";
    POLICY_LOAD_SECONDS = "ciql_policy_load_seconds", Histogram, "", "serve",
        "Time to load one checkpoint (fetch, digest check, weights) and start its thread.";
    POLICY_CACHE_ENTRIES = "ciql_policy_cache_entries", Gauge, "", "serve",
        "Checkpoint names held in the policy cache.";
    JOBS = "ciql_jobs", Gauge, "state", "serve",
        "Jobs in the database by state (queued, running, succeeded, failed, cancelled).";
    JOBS_QUEUE_DEPTH = "ciql_jobs_queue_depth", Gauge, "", "serve",
        "Queued jobs that a worker may claim (not on hold).";
    JOBS_HELD = "ciql_jobs_held", Gauge, "", "serve",
        "Queued or running jobs on hold.";
    JOB_STEP = "ciql_job_step", Gauge, "job", "serve",
        "A running job's updates done.";
    JOB_UPDATES_PER_SECOND = "ciql_job_updates_per_second", Gauge, "job", "serve",
        "A running job's mean updates per second over its attempt.";
    JOB_ENV_STEPS_PER_SECOND = "ciql_job_env_steps_per_second", Gauge, "job", "serve",
        "A running job's environment steps per second in training (updates/s times its env steps per update).";
    JOB_SCREENING_SUCCESS = "ciql_job_last_screening_success_ratio", Gauge, "job, criterion", "serve",
        "A running job's newest screening: the share of episodes that succeeded (criterion: grasp or lift).";
    JOB_UPDATES = "ciql_job_updates_total", Counter, "", "both",
        "Updates trained by this process's jobs.";
    JOB_SCREENINGS = "ciql_job_screenings_total", Counter, "", "both",
        "Screening evaluations run by this process's jobs.";
    JOB_RETESTS = "ciql_job_retests_total", Counter, "", "both",
        "Re-tests of kept checkpoints run by this process's jobs.";
    JOBS_FINISHED = "ciql_jobs_finished_total", Counter, "state", "both",
        "Jobs this process ended, by state (succeeded, failed, cancelled).";
    JOB_CRASHES = "ciql_job_crashes_total", Counter, "", "both",
        "Running jobs found interrupted (their process died) and returned to the queue or failed.";
    JOB_HOLDS = "ciql_job_holds_total", Counter, "", "serve",
        "Hold requests accepted.";
    WORKER_LEASES = "ciql_worker_leases", Gauge, "", "both",
        "Job leases this process holds (its running jobs).";
    WORKER_CLAIMS = "ciql_worker_claims_total", Counter, "", "both",
        "Jobs this process claimed from the queue.";
    WORKER_RENEWALS = "ciql_worker_lease_renewals_total", Counter, "", "both",
        "Leases renewed by this process's heartbeat.";
    WORKER_LEASES_LOST = "ciql_worker_leases_lost_total", Counter, "", "both",
        "Leases this process found taken over by another (its job stopped without writing).";
    WORKER_TAKEOVERS = "ciql_worker_leases_taken_over_total", Counter, "", "both",
        "Expired leases of other workers that this process took back for the queue.";
    ARTIFACT_OPS = "ciql_artifact_operations_total", Counter, "operation, result", "both",
        "Artifact store (bucket) requests by operation (list, get, put, delete) and result (ok or error).";
    ARTIFACT_SECONDS = "ciql_artifact_operation_seconds", Histogram, "operation", "both",
        "Time of one artifact store request.";
    ARTIFACT_PUBLISHED_BYTES = "ciql_artifact_published_bytes_total", Counter, "", "both",
        "Bytes written to the artifact store.";
    UPLOAD_INFLIGHT_BYTES = "ciql_upload_inflight_bytes", Gauge, "", "serve",
        "Bytes held by uploads in progress.";
    UPLOAD_BUDGET_BYTES = "ciql_upload_budget_bytes", Gauge, "", "serve",
        "The in-flight upload budget (--max-inflight-upload-bytes).";
    UPLOAD_REFUSALS = "ciql_upload_refusals_total", Counter, "reason", "serve",
        "Uploads refused (reason: budget, too_large, invalid).";
    DB_CONNECTIONS = "ciql_db_pool_connections", Gauge, "state", "both",
        "Database pool connections (state: idle or in_use).";
    DB_MAX_CONNECTIONS = "ciql_db_pool_max_connections", Gauge, "", "both",
        "The database pool's size limit.";
}

/// How long a gauge stays exported after it was last set.
pub const GAUGE_IDLE: Duration = Duration::from_secs(60);

/// Histogram buckets of durations, seconds: 50 us to 5 min.
const SECONDS_BUCKETS: &[f64] = &[
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
    2.5, 5.0, 10.0, 30.0, 60.0, 300.0,
];
/// Histogram buckets of counts (rows, requests): powers of two up to a full batch.
const COUNT_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

/// The process's role, for [`BUILD_INFO`] and the sampler.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Serve,
    Worker,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Self::Serve => "serve",
            Self::Worker => "worker",
        }
    }
}

static METRICS_ON: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether this process serves metrics ([`serve_metrics`] succeeded).
pub fn metrics_on() -> bool {
    METRICS_ON.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sets up logging to stderr (`CIQL_LOG`, default `info`) and, for a `serve` or `worker`
/// process whose environment asks for them ([`traces::asked`]), trace export. Call inside
/// the runtime the process serves on; shut the returned provider down before it ends, so
/// that the last spans are sent.
pub fn init_logging(
    role: Option<Role>,
) -> anyhow::Result<Option<opentelemetry_sdk::trace::SdkTracerProvider>> {
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    let mut filter =
        tracing_subscriber::EnvFilter::try_from_env("CIQL_LOG").unwrap_or_else(|_| "info".into());
    let provider = match role {
        Some(role) if traces::asked() => Some(traces::provider(role)?),
        _ => None,
    };
    // One global filter, as before traces: with traces on, our own spans pass it whatever
    // CIQL_LOG says; the logs stay as CIQL_LOG asks.
    if provider.is_some() {
        filter = filter.add_directive("ciql_server::telemetry::traces=info".parse()?);
    }
    let logs = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    let spans = provider.as_ref().map(traces::layer);
    tracing_subscriber::registry().with(filter).with(logs).with(spans).try_init()?;
    Ok(provider)
}

/// Installs the Prometheus recorder and serves `/metrics` on `addr` (any path answers with
/// the metrics). Call once per process, inside the tokio runtime. Fails when the address
/// cannot be bound.
pub fn serve_metrics(addr: SocketAddr) -> anyhow::Result<()> {
    let mut builder = PrometheusBuilder::new()
        .with_http_listener(addr)
        .idle_timeout(MetricKindMask::GAUGE, Some(GAUGE_IDLE));
    for m in METRICS.iter().filter(|m| m.kind == Kind::Histogram) {
        let buckets = if m.name.ends_with("_seconds") { SECONDS_BUCKETS } else { COUNT_BUCKETS };
        builder = builder.set_buckets_for_metric(Matcher::Full(m.name.to_owned()), buckets)?;
    }
    builder.install().with_context(|| format!("serving metrics on --metrics-addr {addr}"))?;
    METRICS_ON.store(true, std::sync::atomic::Ordering::Relaxed);
    for m in METRICS {
        let help = m.help;
        match m.kind {
            Kind::Counter => metrics::describe_counter!(m.name, help),
            Kind::Gauge => metrics::describe_gauge!(m.name, help),
            Kind::Histogram => metrics::describe_histogram!(m.name, help),
        }
    }
    Ok(())
}

/// A timer for one histogram observation in seconds.
pub fn observe_seconds(name: &'static str, started: std::time::Instant) {
    metrics::histogram!(name).record(started.elapsed().as_secs_f64());
}

/// Records one artifact store operation: its count by result, its time and, where it sent
/// any, its bytes.
pub fn artifact_op<T, E>(
    operation: &'static str,
    started: std::time::Instant,
    result: &std::result::Result<T, E>,
) {
    let outcome = if result.is_ok() { "ok" } else { "error" };
    metrics::counter!(ARTIFACT_OPS, "operation" => operation, "result" => outcome).increment(1);
    metrics::histogram!(ARTIFACT_SECONDS, "operation" => operation)
        .record(started.elapsed().as_secs_f64());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_prometheus_conventions() {
        let mut seen = std::collections::HashSet::new();
        for m in METRICS {
            assert!(seen.insert(m.name), "{} twice", m.name);
            assert!(m.name.starts_with("ciql_"), "{}", m.name);
            assert!(
                m.name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_'),
                "{}",
                m.name
            );
            assert_eq!(m.kind == Kind::Counter, m.name.ends_with("_total"), "{}", m.name);
            if m.kind == Kind::Histogram {
                assert!(
                    m.name.ends_with("_seconds")
                        || m.name.ends_with("_rows")
                        || m.name.ends_with("_requests"),
                    "{}",
                    m.name
                );
            }
            assert!(["serve", "worker", "both"].contains(&m.from), "{}", m.name);
            assert!(m.help.ends_with('.'), "{}", m.name);
        }
    }

    #[test]
    fn the_readme_lists_every_metric() {
        let readme = include_str!("../../../README.md");
        for m in METRICS {
            let row = format!("| `{}` | {} |", m.name, m.kind.name());
            assert!(readme.contains(&row), "README.md has no row starting {row}");
        }
    }
}
