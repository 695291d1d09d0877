//! Who may call ciqld: the bearer token (every RPC but health) and TLS.
use ciql_proto::v1 as pb;
use ciql_tests::Server;
use ciql_tests::grpc::{Clients, trajectory};
use tonic::Code;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

#[tokio::test]
async fn a_missing_or_wrong_token_is_refused_and_health_needs_none() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--token", "s3cret-token"]);
    let channel = server.channel().await;

    let mut health = HealthClient::new(channel.clone());
    assert!(
        health.check(HealthCheckRequest { service: String::new() }).await.is_ok(),
        "health is open"
    );

    for token in [None, Some("wrong"), Some("s3cret-toke")] {
        let mut c = Clients::new(channel.clone(), token);
        let refused = c.datasets.list(pb::ListDatasetsRequest::default()).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unauthenticated, "token {token:?}: {refused:?}");
        let refused =
            c.upload_trajectories("x", "iiwa-lift-v1", vec![trajectory(5, 0)]).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unauthenticated);
        let refused = c.policies.act(pb::ActRequest::default()).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unauthenticated);
    }
    // Reflection reveals the API, so it asks for the token too.
    let mut reflection =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(
            channel.clone(),
        );
    let request = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            tonic_reflection::pb::v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            ),
        ),
    };
    let refused = match reflection.server_reflection_info(tokio_stream::once(request)).await {
        Err(status) => status,
        Ok(response) => response.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(refused.code(), Code::Unauthenticated);

    let mut c = Clients::new(channel, Some("s3cret-token"));
    let d = c
        .upload_trajectories("x", "iiwa-lift-v1", vec![trajectory(5, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let listed =
        c.datasets.list(pb::ListDatasetsRequest::default()).await.unwrap().into_inner().datasets;
    assert_eq!(
        listed.iter().map(|d| d.id).collect::<Vec<_>>(),
        [d.id],
        "refused uploads stored nothing"
    );

    // The client reads the token from CIQL_TOKEN.
    let out = ciql_tests::command("ciql")
        .args(["--addr", &server.url, "info"])
        .env("CIQL_TOKEN", "s3cret-token")
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let out = ciql_tests::command("ciql")
        .args(["--addr", &server.url, "info"])
        .env_remove("CIQL_TOKEN")
        .output()
        .unwrap();
    assert!(!out.status.success());
}

#[tokio::test]
async fn tls_serves_clients_that_trust_the_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let certified = rcgen::generate_simple_self_signed(vec!["localhost".to_owned()]).unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, certified.cert.pem()).unwrap();
    std::fs::write(&key, certified.signing_key.serialize_pem()).unwrap();
    let server = Server::start(
        &dir.path().join("data"),
        &["--tls-cert", cert.to_str().unwrap(), "--tls-key", key.to_str().unwrap()],
    );
    let https = server.url.replace("http://", "https://");

    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(certified.cert.pem()))
        .domain_name("localhost");
    let channel = Endpoint::from_shared(https.clone())
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = Clients::new(channel, None);
    assert!(
        c.datasets
            .list(pb::ListDatasetsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .datasets
            .is_empty()
    );

    // A client that does not trust the certificate, or speaks plain HTTP/2, gets nowhere.
    let untrusted = Endpoint::from_shared(https)
        .unwrap()
        .tls_config(ClientTlsConfig::new().domain_name("localhost"))
        .unwrap()
        .connect()
        .await;
    assert!(untrusted.is_err());
    let plain = Endpoint::from_shared(server.url.clone()).unwrap().connect().await;
    if let Ok(channel) = plain {
        let mut health = HealthClient::new(channel);
        assert!(health.check(HealthCheckRequest { service: String::new() }).await.is_err());
    }
}
