//! The gRPC adapter: assembles the tonic server and owns every handler. Handlers validate
//! the request, convert it to domain types, call the domain or the store, and map the
//! result; they hold no SQL and no tensor math.
use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use ciql_proto::v1::system_server::SystemServer;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tonic_health::ServingStatus;

use crate::store::Store;

pub mod status;
mod system;

/// What every handler shares: the store and process-wide facts. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Context {
    pub store: Store,
    pub started: Instant,
}

/// Serves gRPC on `listener` until `shutdown` completes, then stops accepting, lets running
/// calls finish, and returns. Health reports NOT_SERVING as soon as shutdown begins, so a
/// load balancer stops sending new calls.
pub async fn run(
    listener: TcpListener,
    ctx: Context,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SystemServer<system::SystemApi>>().await;

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ciql_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    // Older tools (grpcurl before 1.9, some IDEs) still ask the v1alpha reflection service.
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ciql_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let ctx = Arc::new(ctx);
    let draining = {
        let health = health.clone();
        async move {
            shutdown.await;
            tracing::info!("shutting down: draining calls in flight");
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_not_serving::<SystemServer<system::SystemApi>>().await;
        }
    };

    tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(SystemServer::new(system::SystemApi::new(ctx)))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), draining)
        .await?;
    Ok(())
}
