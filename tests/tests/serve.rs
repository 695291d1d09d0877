//! `ciqld serve` and `ciql health` / `ciql info` end to end: a real server on port 0 with a
//! temporary data folder, health, reflection, graceful shutdown on SIGINT and SIGTERM.
use std::time::Duration;

use ciql_tests::{Server, run, stdout};
use tonic_health::pb::{
    HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
};
use tonic_reflection::pb::v1::{
    ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
    server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
};

#[tokio::test]
async fn health_reports_serving_for_the_server_and_the_system_service() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut health = HealthClient::new(server.channel().await);
    for service in ["", "ciql.v1.System"] {
        let status = health
            .check(HealthCheckRequest { service: service.into() })
            .await
            .unwrap()
            .into_inner()
            .status();
        assert_eq!(status, ServingStatus::Serving, "service {service:?}");
    }
    let unknown = health.check(HealthCheckRequest { service: "ciql.v1.Nope".into() }).await;
    assert_eq!(unknown.unwrap_err().code(), tonic::Code::NotFound);
}

#[test]
fn ciql_health_prints_serving() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let out = server.ciql(&["health"]);
    assert!(out.status.success(), "{out:?}");
    assert_eq!(stdout(&out).trim(), "SERVING");

    let out = server.ciql(&["health", "--json", "--service", "ciql.v1.System"]);
    let json: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(json["status"], "SERVING");
    assert_eq!(json["service"], "ciql.v1.System");
}

#[test]
fn ciql_info_reports_the_native_libraries_and_schema() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let out = server.ciql(&["info", "--json"]);
    assert!(out.status.success(), "{out:?}");
    let info: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(info["mujoco_version"], "3.17.0");
    assert!(info["libtorch_version"].as_str().unwrap().starts_with("2.13.0"), "{info}");
    assert_eq!(info["devices"][0], "cpu");
    assert!(info["schema_version"].as_i64().unwrap() >= 1, "{info}");
}

#[test]
fn ciql_health_fails_clearly_when_no_server_listens() {
    // Bind then drop a listener to get a port that nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let out = run(
        "ciql",
        &["--addr", &format!("http://127.0.0.1:{port}"), "--connect-timeout", "2", "health"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot connect to ciqld at"), "{err}");
}

#[tokio::test]
async fn reflection_lists_every_service() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut client = ServerReflectionClient::new(server.channel().await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses =
        client.server_reflection_info(tokio_stream::once(request)).await.unwrap().into_inner();
    let response = responses.message().await.unwrap().expect("one response");
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("unexpected reflection response {response:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for expected in ["ciql.v1.System", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == expected), "{expected} missing from {names:?}");
    }
}

#[test]
fn sigterm_and_sigint_shut_down_cleanly_and_the_database_reopens() {
    let dir = tempfile::tempdir().unwrap();
    for signal in [libc::SIGTERM, libc::SIGINT] {
        let mut server = Server::start(dir.path(), &[]);
        assert!(server.ciql(&["health"]).status.success());
        server.signal(signal);
        let status = server.wait_exit(Duration::from_secs(20));
        assert!(status.success(), "signal {signal}: exit {status:?}");
        // A clean close checkpoints the write-ahead log into the database file.
        assert!(dir.path().join("ciql.db").exists());
        assert!(!dir.path().join("ciql.db-wal").exists(), "WAL left behind after signal {signal}");
    }
    let server = Server::start(dir.path(), &[]);
    let info: serde_json::Value =
        serde_json::from_str(&stdout(&server.ciql(&["info", "--json"]))).unwrap();
    assert!(info["schema_version"].as_i64().unwrap() >= 1);
}

#[test]
fn a_killed_server_leaves_a_database_that_opens_again() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    server.signal(libc::SIGKILL);
    drop(server);
    let server = Server::start(dir.path(), &[]);
    assert!(server.ciql(&["health"]).status.success());
}

#[test]
fn serve_refuses_an_address_in_use_with_a_clear_error() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let out = run("ciqld", &["serve", "--addr", &addr, "--data-dir", dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("binding {addr}")), "{err}");
}

/// Found by the soak: `serve`'s embedded worker trained at the priority of the inference
/// threads, so a job on the same cores raised Act's p99. The training thread, and the
/// threads it starts (libtorch's), run in the idle scheduling class at nice 10 while Act
/// keeps the process's own.
#[tokio::test]
async fn training_in_the_serving_process_yields_the_cores_to_act() {
    use ciql_proto::v1 as pb;
    use ciql_tests::grpc::{Clients, quick_settings, trajectory};
    use ciql_tests::hostile::threads_named;
    const SCHED_IDLE: i64 = 5;
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let base = threads_named(&server, "ciqld");
    assert!(!base.is_empty(), "the main thread is named ciqld");
    let d = c.dataset("long", vec![trajectory(40, 3)]).await;
    let long = c.job(d.id, quick_settings(1_000_000)).await.id;
    let started = std::time::Instant::now();
    let training = loop {
        let threads = threads_named(&server, "train");
        if !threads.is_empty() {
            break threads;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "no thread named train");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let expected = (base[0].0.max(10), SCHED_IDLE);
    assert!(
        training.iter().all(|&t| t == expected),
        "train threads at {training:?}, not {expected:?}"
    );
    println!("{} train thread(s) at {expected:?}, the process at {:?}", training.len(), base[0]);
    // The process's own threads (the executor, the inference threads) keep their priority.
    for name in ["ciqld", "tokio-rt-worker"] {
        let own = threads_named(&server, name);
        assert!(!own.is_empty(), "no thread named {name}");
        assert!(own.iter().all(|&t| t == base[0]), "{name} threads at {own:?}, not {:?}", base[0]);
    }
    c.jobs.cancel(pb::CancelJobRequest { id: long }).await.unwrap();
}
