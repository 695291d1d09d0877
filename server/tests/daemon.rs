//! The library's server entry point, without the binary: `ciql_server::Server::bind` then
//! `run(shutdown)` on a real port and a real SQLite file, stopped by the future it was given.
use clap::Parser;

use ciql_proto::v1::{GetInfoRequest, system_client::SystemClient};
use ciql_server::config::ServeConfig;

#[derive(Parser)]
struct Flags {
    #[command(flatten)]
    serve: ServeConfig,
}

fn config(dir: &std::path::Path) -> ServeConfig {
    let dir = dir.to_str().unwrap();
    Flags::parse_from([
        "ciqld",
        "--addr",
        "127.0.0.1:0",
        "--data-dir",
        dir,
        "--max-concurrent-jobs",
        "1",
    ])
    .serve
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_runs_until_its_shutdown_future_completes_and_releases_the_folder() {
    let dir = tempfile::tempdir().unwrap();
    let server = ciql_server::Server::bind(config(dir.path())).await.unwrap();
    let addr = server.local_addr();
    assert_ne!(addr.port(), 0, "port 0 is resolved to the bound port");
    let second = ciql_server::Server::bind(config(dir.path())).await;
    assert!(
        second.is_err(),
        "a second server on the same folder is refused while the first holds it"
    );

    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let running = tokio::spawn(server.run(async move {
        let _ = stopped.await;
    }));
    let mut client = SystemClient::connect(format!("http://{addr}")).await.unwrap();
    let info = client.get_info(GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.version, ciql_server::VERSION);
    assert!(info.schema_version >= 5, "{info:?}");

    stop.send(()).unwrap();
    let served = tokio::time::timeout(std::time::Duration::from_secs(30), running).await;
    served.expect("run returns after its shutdown future completes").unwrap().unwrap();
    assert!(
        SystemClient::connect(format!("http://{addr}")).await.is_err()
            || client.get_info(GetInfoRequest {}).await.is_err(),
        "nothing serves after run returned"
    );

    // The folder is free again and the database reopens with what the first start wrote.
    ciql_server::serve(config(dir.path()), std::future::ready(()))
        .await
        .expect("a second start on the folder, stopped at once");
}
