//! Operations: ciqld's Prometheus metrics, read back by Prometheus's own `promtool` (Debian's
//! prometheus package, `make deps`), and its OpenTelemetry traces, received by an OTLP
//! receiver (the collector's gRPC TraceService, served by tonic here) from a real `ciqld
//! serve` and a real `ciqld worker` on PostgreSQL.
use std::collections::HashMap;
use std::io::{Read as _, Write as _};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, quick_settings, trajectory};
use ciql_tests::postgres::Cluster;
use pb::job_event::Body;

/// A free loopback address for a metrics listener.
fn free_addr() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().to_string()
}

/// GET `path` from `addr` over HTTP/1.1: (status line and headers, body), or None while
/// nothing listens there.
fn http_get(addr: &str, path: &str) -> Option<(String, String)> {
    let mut stream = std::net::TcpStream::connect(addr).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(stream, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").ok()?;
    let mut response = String::new();
    stream.read_to_string(&mut response).ok()?;
    let (head, body) = response.split_once("\r\n\r\n")?;
    assert!(!head.to_ascii_lowercase().contains("transfer-encoding: chunked"), "{head}");
    Some((head.to_owned(), body.to_owned()))
}

/// GET /metrics from `addr`: the body, or None while nothing listens there.
fn try_scrape(addr: &str) -> Option<String> {
    let (head, body) = http_get(addr, "/metrics")?;
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    Some(body)
}

/// The metrics `addr` serves, waiting (at most 30 s) for the listener.
fn scrape(addr: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(body) = try_scrape(addr) {
            return body;
        }
        assert!(Instant::now() < deadline, "nothing served metrics on {addr} within 30 s");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// `promtool check metrics`: the text parses as Prometheus's exposition format and passes
/// its naming lints.
fn promtool_check(text: &str) {
    let mut child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool is missing: run `make deps` (Debian's prometheus package)");
    child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success() && out.stdout.is_empty() && out.stderr.is_empty(),
        "promtool check metrics: {}\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// One sample line: name, labels, value.
fn samples(text: &str) -> Vec<(String, HashMap<String, String>, f64)> {
    text.lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|line| {
            let (series, value) = line.rsplit_once(' ').expect("a sample line has a value");
            let (name, labels) = match series.split_once('{') {
                Some((name, rest)) => (name, rest.strip_suffix('}').expect("closed labels")),
                None => (series, ""),
            };
            let labels = labels
                .split("\",")
                .filter(|l| !l.is_empty())
                .map(|l| {
                    let (k, v) = l.split_once("=\"").expect("label=\"value\"");
                    (k.to_owned(), v.trim_end_matches('"').to_owned())
                })
                .collect();
            (name.to_owned(), labels, value.parse().expect("a number"))
        })
        .collect()
}

/// The sum of `name`'s samples whose labels include `labels`; None where none matches.
fn value(text: &str, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
    let matching: Vec<f64> = samples(text)
        .into_iter()
        .filter(|(n, l, _)| {
            n == name && labels.iter().all(|(k, v)| l.get(*k).map(String::as_str) == Some(*v))
        })
        .map(|(_, _, v)| v)
        .collect();
    (!matching.is_empty()).then(|| matching.iter().sum())
}

/// Waits (at most 30 s) until `addr`'s metrics satisfy `done`; returns them.
fn scrape_until(addr: &str, what: &str, done: impl Fn(&str) -> bool) -> String {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let text = scrape(addr);
        if done(&text) {
            return text;
        }
        assert!(Instant::now() < deadline, "after 30 s: {what}; the metrics:\n{text}");
        std::thread::sleep(Duration::from_millis(250));
    }
}

const ACT: [(&str, &str); 2] = [("grpc_service", "ciql.v1.Policies"), ("grpc_method", "Act")];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_every_call_the_inference_batches_the_cache_and_training() {
    let dir = tempfile::tempdir().unwrap();
    let metrics = free_addr();
    let server = ciql_tests::Server::start(
        dir.path(),
        &["--metrics-addr", &metrics, "--max-concurrent-jobs", "1"],
    );
    let mut c = Clients::new(server.channel().await, None);
    let (_, job, policy) = c.trained_policy().await;

    // N Act calls, one refused, and a Control stream of 10 ticks at a declared rate.
    const N: usize = 40;
    for i in 0..N {
        let observations = vec![0.01 * i as f32; 50];
        let r = pb::ActRequest { policy_id: policy, observations, ..Default::default() };
        assert_eq!(c.policies.act(r).await.unwrap().into_inner().actions.len(), 7);
    }
    let bad =
        pb::ActRequest { policy_id: policy, observations: vec![0.0; 49], ..Default::default() };
    assert_eq!(c.policies.act(bad).await.unwrap_err().code(), tonic::Code::InvalidArgument);
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let open = pb::ControlOpen { policy_id: policy, rate_hz: 20.0, ..Default::default() };
    tx.send(pb::ControlRequest { item: Some(pb::control_request::Item::Open(open)) })
        .await
        .unwrap();
    let mut answers = c
        .policies
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for tick in 0..10 {
        let o = pb::ControlObservation { tick, values: vec![0.1; 50] };
        tx.send(pb::ControlRequest { item: Some(pb::control_request::Item::Observation(o)) })
            .await
            .unwrap();
        assert_eq!(answers.message().await.unwrap().unwrap().tick, tick);
    }
    drop(tx);
    assert!(answers.message().await.unwrap().is_none());
    // A Control stream whose rate is out of range is refused naming the field.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let open = pb::ControlOpen { policy_id: policy, rate_hz: -1.0, ..Default::default() };
    tx.send(pb::ControlRequest { item: Some(pb::control_request::Item::Open(open)) })
        .await
        .unwrap();
    let refused = c.policies.control(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    let refused = refused.expect_err("a negative rate is refused");
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    assert!(refused.message().starts_with("open.rate_hz:"), "{}", refused.message());

    // Streams end their count when their body ends: wait for the Control stream's.
    let control = [("grpc_service", "ciql.v1.Policies"), ("grpc_method", "Control")];
    let text = scrape_until(&metrics, "both Control streams counted", |t| {
        value(t, "ciql_grpc_server_handled_total", &control) == Some(2.0)
    });
    promtool_check(&text);
    let handled = |code: &str| {
        let mut labels = ACT.to_vec();
        labels.push(("grpc_code", code));
        value(&text, "ciql_grpc_server_handled_total", &labels)
    };
    assert_eq!(handled("OK"), Some(N as f64));
    assert_eq!(handled("InvalidArgument"), Some(1.0));
    assert_eq!(value(&text, "ciql_grpc_server_started_total", &ACT), Some(N as f64 + 1.0));
    assert_eq!(value(&text, "ciql_grpc_server_handling_seconds_count", &ACT), Some(N as f64 + 1.0));
    let mut inf = ACT.to_vec();
    inf.push(("le", "+Inf"));
    assert_eq!(
        value(&text, "ciql_grpc_server_handling_seconds_bucket", &inf),
        Some(N as f64 + 1.0)
    );
    let mut ok_control = control.to_vec();
    ok_control.push(("grpc_code", "OK"));
    assert_eq!(value(&text, "ciql_grpc_server_handled_total", &ok_control), Some(1.0));
    // Every observation that reached the inference thread: N Act calls and 10 ticks, one
    // row each.
    let reached = (N + 10) as f64;
    assert_eq!(value(&text, "ciql_act_queue_seconds_count", &[]), Some(reached));
    assert_eq!(value(&text, "ciql_act_batch_rows_sum", &[]), Some(reached));
    let passes = value(&text, "ciql_act_compute_seconds_count", &[]).unwrap();
    assert!((1.0..=reached).contains(&passes), "{passes} forward passes");
    assert_eq!(value(&text, "ciql_control_ticks_total", &[]), Some(10.0));
    let late = value(&text, "ciql_control_ticks_late_total", &[]).unwrap_or(0.0);
    assert!(late <= 1.0, "{late} of 10 ticks late at 20 Hz on an idle server");
    // The first Act loaded the checkpoint; every later call (the refused Act and the
    // Control opens included) found it loaded.
    assert_eq!(value(&text, "ciql_policy_cache_loads_total", &[("result", "ok")]), Some(1.0));
    assert_eq!(value(&text, "ciql_policy_cache_hits_total", &[]), Some(N as f64 + 1.0));
    assert_eq!(value(&text, "ciql_policy_load_seconds_count", &[]), Some(1.0));
    // The training job: 10 updates, its end, its claim.
    assert_eq!(value(&text, "ciql_job_updates_total", &[]), Some(10.0));
    assert_eq!(value(&text, "ciql_jobs_finished_total", &[("state", "succeeded")]), Some(1.0));
    assert_eq!(value(&text, "ciql_worker_claims_total", &[]), Some(1.0));
    assert!(value(&text, "ciql_job_retests_total", &[]).unwrap() >= 1.0);
    let serve = [("role", "serve"), ("version", env!("CARGO_PKG_VERSION"))];
    assert_eq!(value(&text, "ciql_build_info", &serve), Some(1.0));
    assert!(value(&text, "ciql_db_pool_max_connections", &[]).unwrap() >= 1.0);

    // A long job: the updates counter and the job's step move while it trains, and the
    // gauges from the database count it running.
    let d = c.dataset("long", vec![trajectory(40, 3)]).await;
    let long = c.job(d.id, quick_settings(1_000_000)).await.id;
    let id = long.to_string();
    let step = |t: &str| value(t, "ciql_job_step", &[("job", id.as_str())]);
    let first =
        scrape_until(&metrics, "the long job's step exported", |t| step(t).unwrap_or(0.0) > 0.0);
    assert_eq!(value(&first, "ciql_jobs", &[("state", "running")]), Some(1.0));
    assert_eq!(value(&first, "ciql_jobs", &[("state", "succeeded")]), Some(1.0));
    assert_eq!(value(&first, "ciql_jobs_queue_depth", &[]), Some(0.0));
    assert_eq!(value(&first, "ciql_worker_leases", &[]), Some(1.0));
    assert!(value(&first, "ciql_job_updates_per_second", &[("job", id.as_str())]).unwrap() > 0.0);
    let (updates, at) =
        (value(&first, "ciql_job_updates_total", &[]).unwrap(), step(&first).unwrap());
    let later =
        scrape_until(&metrics, "the long job's step moved", |t| step(t).unwrap_or(0.0) > at);
    assert!(value(&later, "ciql_job_updates_total", &[]).unwrap() > updates);
    promtool_check(&later);

    // A hold is counted, and the job's gauges say it is held.
    c.jobs.hold(pb::HoldJobRequest { id: long }).await.unwrap();
    let held = scrape_until(&metrics, "the held job counted", |t| {
        value(t, "ciql_jobs_held", &[]) == Some(1.0)
    });
    assert_eq!(value(&held, "ciql_job_holds_total", &[]), Some(1.0));
    c.jobs.cancel(pb::CancelJobRequest { id: long }).await.unwrap();
    let _ = job;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_workers_lease_shows_as_taken_over_in_the_metrics() {
    let api_metrics = free_addr();
    let cluster = Cluster::start_with(&["--metrics-addr", &api_metrics], &[]);
    let mut c = Clients::new(cluster.server.channel().await, None);
    let d = c.dataset("d", vec![trajectory(40, 0)]).await;
    let lease = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"];
    let (a_metrics, b_metrics) = (free_addr(), free_addr());
    let mut a = cluster.worker("worker-a", &[&["--metrics-addr", &a_metrics][..], &lease].concat());
    let settings = pb::TrainSettings { checkpoint_every: Some(200), ..quick_settings(1500) };
    let id = c.job(d.id, settings).await.id;
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id, after_seq: 0 }).await.unwrap().into_inner();
    loop {
        let event = stream.message().await.unwrap().expect("the job ended before a save");
        if matches!(&event.body, Some(Body::Checkpoint(k)) if k.kind == "resume") {
            break;
        }
    }
    let on_a = scrape(&a_metrics);
    assert_eq!(value(&on_a, "ciql_worker_claims_total", &[]), Some(1.0));
    assert!(value(&on_a, "ciql_worker_lease_renewals_total", &[]).unwrap_or(0.0) >= 0.0);
    promtool_check(&on_a);
    a.signal(libc::SIGKILL);
    a.wait();
    let _b = cluster.worker("worker-b", &[&["--metrics-addr", &b_metrics][..], &lease].concat());
    while stream.message().await.unwrap().is_some() {}
    let done = c.jobs.get(pb::GetJobRequest { id }).await.unwrap().into_inner();
    assert_eq!(
        (done.state(), done.attempts, done.worker.as_str()),
        (pb::JobState::Succeeded, 2, "worker-b")
    );
    // Whichever process looked at the queue first took the lease back: the API process or
    // worker-b. Once, in all.
    let (api, b) = (scrape(&api_metrics), scrape(&b_metrics));
    let taken = |t: &str| value(t, "ciql_worker_leases_taken_over_total", &[]).unwrap_or(0.0);
    assert_eq!(taken(&api) + taken(&b), 1.0, "api:\n{api}\nworker-b:\n{b}");
    let crashes = |t: &str| value(t, "ciql_job_crashes_total", &[]).unwrap_or(0.0);
    assert_eq!(crashes(&api) + crashes(&b), 1.0);
    assert_eq!(value(&b, "ciql_worker_claims_total", &[]), Some(1.0));
    assert!(value(&b, "ciql_worker_lease_renewals_total", &[]).unwrap() >= 1.0);
    assert_eq!(value(&b, "ciql_jobs_finished_total", &[("state", "succeeded")]), Some(1.0));
    assert!(value(&b, "ciql_build_info", &[("role", "worker")]).is_some());
    // The API process trains nothing; its gauges count the job from the database.
    assert_eq!(value(&api, "ciql_job_updates_total", &[]), None);
    let api = scrape_until(&api_metrics, "the succeeded job counted", |t| {
        value(t, "ciql_jobs", &[("state", "succeeded")]) == Some(1.0)
    });
    promtool_check(&api);
    promtool_check(&b);
}

/// An OTLP/gRPC trace receiver: every span it was sent, with its service's role.
#[derive(Clone, Default)]
struct Receiver {
    spans: Arc<Mutex<Vec<(String, opentelemetry_proto::tonic::trace::v1::Span)>>>,
}

#[tonic::async_trait]
impl opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::TraceService
    for Receiver
{
    async fn export(
        &self,
        request: tonic::Request<
            opentelemetry_proto::tonic::collector::trace::v1::ExportTraceServiceRequest,
        >,
    ) -> Result<
        tonic::Response<
            opentelemetry_proto::tonic::collector::trace::v1::ExportTraceServiceResponse,
        >,
        tonic::Status,
    > {
        let mut spans = self.spans.lock().unwrap();
        for resource in request.into_inner().resource_spans {
            let role = resource
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find(|kv| kv.key == "ciql.role")
                .and_then(|kv| kv.value.as_ref())
                .and_then(|v| match &v.value {
                    Some(
                        opentelemetry_proto::tonic::common::v1::any_value::Value::StringValue(s),
                    ) => Some(s.clone()),
                    _ => None,
                })
                .unwrap_or_default();
            for scope in resource.scope_spans {
                spans.extend(scope.spans.into_iter().map(|s| (role.clone(), s)));
            }
        }
        Ok(tonic::Response::new(Default::default()))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_ciql_train_is_one_trace_from_the_call_through_the_workers_attempt_and_its_phases() {
    let receiver = Receiver::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let endpoint = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(
                opentelemetry_proto::tonic::collector::trace::v1::trace_service_server::TraceServiceServer::new(
                    receiver.clone(),
                ),
            )
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let env = vec![
        ("OTEL_EXPORTER_OTLP_ENDPOINT".to_owned(), endpoint),
        ("OTEL_EXPORTER_OTLP_PROTOCOL".to_owned(), "grpc".to_owned()),
        ("OTEL_BSP_SCHEDULE_DELAY".to_owned(), "200".to_owned()),
    ];
    let cluster = Cluster::start_with(&[], &env);
    let _worker = cluster.worker_with_env("worker-t", &[], &env);
    let mut c = Clients::new(cluster.server.channel().await, None);
    let d = c.dataset("d", vec![trajectory(40, 0)]).await;

    // The caller's own trace: ciql sends its context on every call.
    let (trace_id, parent_id) = ("4bf92f3577b34da6a3ce929d0e0e4736", "00f067aa0ba902b7");
    let traceparent = format!("00-{trace_id}-{parent_id}-01");
    let dataset = d.id.to_string();
    let out = cluster.server.ciql(&[
        "--traceparent",
        &traceparent,
        "train",
        "--algorithm",
        "ciql-a",
        "--dataset",
        &dataset,
        "--updates",
        "300",
        "--batch",
        "32",
        "--hidden",
        "64,64",
        "--warmup",
        "200",
        "--screen-every",
        "150",
        "--screen-episodes",
        "1",
        "--screen-horizon",
        "20",
        "--keep-top",
        "1",
        "--test-episodes",
        "1",
        "--test-seeds",
        "1",
        "--test-horizon",
        "20",
        "--report-every",
        "50",
        "--watch",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let wanted = ["fetch", "warm-up", "updates", "screening", "re-test", "publish"];
    let deadline = Instant::now() + Duration::from_secs(30);
    let spans = loop {
        let spans: Vec<_> = receiver
            .spans
            .lock()
            .unwrap()
            .iter()
            .filter(|(_, s)| hex(&s.trace_id) == trace_id)
            .cloned()
            .collect();
        let names: Vec<&str> = spans.iter().map(|(_, s)| s.name.as_str()).collect();
        // The attempt ends after its phases, and may come in a later export.
        let attempt = names.iter().any(|n| n.starts_with("job ") && n.ends_with(" attempt 1"));
        if attempt && wanted.iter().all(|w| names.contains(w)) {
            break spans;
        }
        assert!(Instant::now() < deadline, "after 30 s the trace holds only {names:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let named = |name: &str| {
        spans.iter().find(|(_, s)| s.name == name).unwrap_or_else(|| panic!("no span {name}"))
    };
    // The API process's span of the call that queued the job, a child of the caller's.
    let (role, create) = named("ciql.v1.Jobs/Create");
    assert_eq!((role.as_str(), hex(&create.parent_span_id)), ("serve", parent_id.to_owned()));
    // The worker's attempt, in another process, continues from it.
    let (role, attempt) = spans
        .iter()
        .find(|(_, s)| s.name.starts_with("job ") && s.name.ends_with(" attempt 1"))
        .expect("the attempt's span");
    assert_eq!(role, "worker");
    assert_eq!(attempt.parent_span_id, create.span_id, "the attempt is a child of the call");
    for phase in ["fetch", "warm-up", "updates", "re-test", "publish"] {
        let (role, s) = named(phase);
        assert_eq!(role, "worker");
        assert_eq!(s.parent_span_id, attempt.span_id, "{phase} is a phase of the attempt");
        assert!(s.end_time_unix_nano >= s.start_time_unix_nano);
    }
    let updates = named("updates").1.clone();
    let screenings: Vec<_> = spans.iter().filter(|(_, s)| s.name == "screening").collect();
    assert_eq!(screenings.len(), 2, "screenings at 150 and 300");
    assert!(screenings.iter().all(|(_, s)| s.parent_span_id == updates.span_id));
    // Its phases run in order, inside the attempt.
    let start = |name: &str| named(name).1.start_time_unix_nano;
    assert!(start("fetch") < start("warm-up") && start("warm-up") < start("updates"));
    assert!(start("updates") < start("re-test") && start("re-test") < start("publish"));
    assert!(attempt.end_time_unix_nano >= named("publish").1.end_time_unix_nano);
    // Every call ciql made is a span of the same trace (Create, then Watch).
    assert!(spans.iter().any(|(_, s)| s.name == "ciql.v1.Jobs/Watch"));
}

/// `s` percent-encoded for a URL's query.
fn query_encoded(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// A real Prometheus (Debian's, `make deps`) scraping ciqld every second: every query of the
/// compose profile's Grafana board parses, and the board's main panels have data.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_boards_queries_answer_from_a_real_prometheus_scraping_ciqld() {
    let dir = tempfile::tempdir().unwrap();
    let metrics = free_addr();
    let server = ciql_tests::Server::start(
        &dir.path().join("ciqld"),
        &["--metrics-addr", &metrics, "--max-concurrent-jobs", "1"],
    );
    let mut c = Clients::new(server.channel().await, None);
    let (_, _, policy) = c.trained_policy().await;
    let d = c.dataset("long", vec![trajectory(40, 3)]).await;
    let long = c.job(d.id, quick_settings(1_000_000)).await.id;

    let web = free_addr();
    let config = dir.path().join("prometheus.yml");
    std::fs::write(
        &config,
        format!("global:\n  scrape_interval: 1s\nscrape_configs:\n  - job_name: ciqld\n    static_configs:\n      - targets: [\"{metrics}\"]\n"),
    )
    .unwrap();
    let log = std::fs::File::create(dir.path().join("prometheus.log")).unwrap();
    let mut prometheus = Command::new("prometheus")
        .arg(format!("--config.file={}", config.display()))
        .arg(format!("--storage.tsdb.path={}", dir.path().join("tsdb").display()))
        .arg(format!("--web.listen-address={web}"))
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("prometheus is missing: run `make deps` (Debian's prometheus package)");
    struct Kill<'a>(&'a mut std::process::Child);
    impl Drop for Kill<'_> {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _prometheus = Kill(&mut prometheus);

    // Act calls for 12 s while Prometheus scrapes, the long job training.
    let until = Instant::now() + Duration::from_secs(12);
    while Instant::now() < until {
        let r =
            pb::ActRequest { policy_id: policy, observations: vec![0.1; 50], ..Default::default() };
        c.policies.act(r).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let board: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            ciql_tests::checkout().join("deploy/grafana/dashboards/ciql.json"),
        )
        .unwrap(),
    )
    .unwrap();
    // Panels that must show data here (the rest need a cluster, a bucket or uploads).
    let with_data = [
        "Act latency",
        "Act: queue wait and compute (p99)",
        "Calls by method and code",
        "Jobs by state",
        "Updates per second, by job",
        "Worker leases",
        "Policy cache",
        "Database pool",
    ];
    let mut checked = 0;
    for panel in board["panels"].as_array().unwrap() {
        let title = panel["title"].as_str().unwrap();
        for target in panel["targets"].as_array().unwrap() {
            // Grafana's own variables, as it would fill them for a one-minute board.
            let expr = target["expr"]
                .as_str()
                .unwrap()
                .replace("$__rate_interval", "10s")
                .replace("$__range", "1m");
            let path = format!("/api/v1/query?query={}", query_encoded(&expr));
            let deadline = Instant::now() + Duration::from_secs(30);
            loop {
                let answer = http_get(&web, &path).map(|(_, body)| body);
                let parsed: Option<serde_json::Value> =
                    answer.as_deref().and_then(|b| serde_json::from_str(b).ok());
                if let Some(v) = &parsed {
                    assert_eq!(v["status"], "success", "{title}: {expr}: {v}");
                    let result = v["data"]["result"].as_array().unwrap();
                    let has_data = result.iter().any(|r| {
                        r["value"][1]
                            .as_str()
                            .and_then(|x| x.parse::<f64>().ok())
                            .is_some_and(f64::is_finite)
                    });
                    // A panel's first query must have data where the panel must.
                    let must = with_data.contains(&title) && target["refId"] == "A";
                    if has_data || !must {
                        checked += 1;
                        break;
                    }
                }
                assert!(
                    Instant::now() < deadline,
                    "{title}: {expr} has no data after 30 s: {parsed:?}"
                );
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
        }
    }
    assert!(checked >= 20, "{checked} queries");
    c.jobs.cancel(pb::CancelJobRequest { id: long }).await.unwrap();
}
