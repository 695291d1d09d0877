//! The gRPC adapter: assembles the tonic server and owns every handler. Handlers validate
//! the request, convert it to domain types, call the domain or the store, and map the
//! result; they hold no SQL and no tensor math.
use std::collections::HashMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ciql_proto::v1::{
    datasets_server::DatasetsServer, envs_server::EnvsServer, jobs_server::JobsServer,
    policies_server::PoliciesServer, sweeps_server::SweepsServer, system_server::SystemServer,
};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;

use crate::demos::dataset::Limits as DatasetLimits;
use crate::jobs::Scheduler;
use crate::serving::PolicyCache;
use crate::sim::registry::CompiledEnv;
use crate::store::Store;

mod auth;
pub mod bench;
pub mod convert;
mod datasets;
mod envs;
mod jobs;
mod policies;
pub mod status;
pub mod surface;
mod sweeps;
mod system;
mod video;

pub use auth::Auth;

/// Limits on what a request may hold.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest gRPC message decoded, bytes.
    pub max_message_bytes: usize,
    /// Largest upload (all its chunks or trajectories), bytes.
    pub max_upload_bytes: u64,
    /// Bytes all uploads in progress may hold together (spooled or parsed).
    pub max_inflight_upload_bytes: u64,
    /// Memory one job may need, by its estimate (`TrainConfig::estimated_memory_bytes`).
    pub max_job_memory_bytes: u64,
    pub dataset: DatasetLimits,
}

impl Default for Limits {
    /// `ciqld serve`'s defaults.
    fn default() -> Self {
        Self {
            max_message_bytes: 16 << 20,
            max_upload_bytes: 1 << 30,
            max_inflight_upload_bytes: 1 << 30,
            max_job_memory_bytes: crate::config::physical_memory() / 2,
            dataset: DatasetLimits::default(),
        }
    }
}

/// What every handler shares. Built once per server.
pub struct Context {
    pub store: Store,
    pub started: Instant,
    pub scheduler: Scheduler,
    pub policies: Arc<PolicyCache>,
    pub limits: Limits,
    pub data_dir: PathBuf,
    /// robosuite's assets, for composing scenes.
    pub assets: PathBuf,
    /// Scenes compiled for evaluation, by env id.
    pub envs: Mutex<HashMap<String, CompiledEnv>>,
    /// Bytes of uploads in progress, one permit a byte ([`Limits::max_inflight_upload_bytes`]).
    pub upload_budget: Arc<tokio::sync::Semaphore>,
    /// Video recordings that may run at once ([`video::RENDER_SLOTS`]).
    pub render_slots: Arc<tokio::sync::Semaphore>,
    /// Cancelled when the server begins to stop: long calls (evaluations, parses) end then
    /// instead of keeping the process alive.
    pub stopping: CancellationToken,
}

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context")
            .field("data_dir", &self.data_dir)
            .field("limits", &self.limits)
            .finish_non_exhaustive()
    }
}

impl Context {
    pub fn new(
        store: Store,
        scheduler: Scheduler,
        data_dir: PathBuf,
        artifacts: crate::artifacts::Artifacts,
        assets: PathBuf,
        limits: Limits,
    ) -> Self {
        Self {
            policies: Arc::new(PolicyCache::new(store.clone(), artifacts)),
            store,
            started: Instant::now(),
            scheduler,
            limits,
            data_dir,
            assets,
            envs: Mutex::new(HashMap::new()),
            upload_budget: Arc::new(tokio::sync::Semaphore::new(
                usize::try_from(limits.max_inflight_upload_bytes)
                    .unwrap_or(usize::MAX)
                    .min(tokio::sync::Semaphore::MAX_PERMITS),
            )),
            render_slots: Arc::new(tokio::sync::Semaphore::new(video::RENDER_SLOTS)),
            stopping: CancellationToken::new(),
        }
    }

    /// The compiled scene of `env`, built once per server (off the executor).
    pub async fn compiled(&self, env: &str) -> crate::error::Result<CompiledEnv> {
        if let Some(c) = self.envs.lock().expect("envs").get(env) {
            return Ok(c.clone());
        }
        let (id, assets) = (env.to_owned(), self.assets.clone());
        let compiled = tokio::task::spawn_blocking(move || CompiledEnv::build(&id, 0, &assets))
            .await
            .map_err(|e| crate::error::Error::Internal(e.into()))??;
        self.envs.lock().expect("envs").insert(env.to_owned(), compiled.clone());
        Ok(compiled)
    }

    /// A token for one call's blocking work: cancelled when the call's future is dropped
    /// (the caller went away or its deadline passed: tonic drops the handler then) or when
    /// the server stops. Keep the guard in the handler's future; hand the token to the work.
    pub fn call_token(&self) -> (CancellationToken, tokio_util::sync::DropGuard) {
        let token = self.stopping.child_token();
        (token.clone(), token.drop_guard())
    }
}

/// `stream` until the server begins to stop, then one UNAVAILABLE ([`status::stopping`])
/// and its end: a stream open at SIGTERM (Watch, Control, Score, Render) must not hold the
/// process open, and its caller learns why it ended and that it may resume.
pub fn until_stopping<T: Send + 'static>(
    stream: impl tokio_stream::Stream<Item = Result<T, tonic::Status>> + Send + 'static,
    stopping: &CancellationToken,
) -> std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<T, tonic::Status>> + Send>> {
    Box::pin(UntilStopping {
        inner: Some(Box::pin(stream)),
        stopped: Box::pin(stopping.clone().cancelled_owned()),
    })
}

struct UntilStopping<S> {
    /// None once the stream has ended (by itself or by the stop).
    inner: Option<std::pin::Pin<Box<S>>>,
    stopped: std::pin::Pin<Box<tokio_util::sync::WaitForCancellationFutureOwned>>,
}

impl<T, S: tokio_stream::Stream<Item = Result<T, tonic::Status>>> tokio_stream::Stream
    for UntilStopping<S>
{
    type Item = Result<T, tonic::Status>;

    fn poll_next(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Self::Item>> {
        use std::task::Poll;
        let this = &mut *self;
        let Some(inner) = this.inner.as_mut() else { return Poll::Ready(None) };
        if this.stopped.as_mut().poll(cx).is_ready() {
            this.inner = None;
            return Poll::Ready(Some(Err(status::stopping())));
        }
        let next = inner.as_mut().poll_next(cx);
        if let Poll::Ready(None) = next {
            this.inner = None;
        }
        next
    }
}

/// TLS material, PEM.
pub struct Tls {
    pub cert: Vec<u8>,
    pub key: Vec<u8>,
}

/// Serves gRPC on `listener` until `shutdown` completes, then stops accepting, lets running
/// calls finish, and returns. Health reports NOT_SERVING as soon as shutdown begins, so a
/// load balancer stops sending new calls. Every service but health asks `auth`.
/// The services health reports on by name (System is the server's own entry).
const SERVICES: [&str; 5] =
    ["ciql.v1.Envs", "ciql.v1.Datasets", "ciql.v1.Jobs", "ciql.v1.Policies", "ciql.v1.Sweeps"];

pub async fn run(
    listener: TcpListener,
    ctx: Arc<Context>,
    auth: Auth,
    tls: Option<Tls>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SystemServer<system::SystemApi>>().await;
    for name in SERVICES {
        health.set_service_status(name, ServingStatus::Serving).await;
    }

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ciql_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    // Older tools (grpcurl before 1.9, some IDEs) still ask the v1alpha reflection service.
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ciql_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    let limit = ctx.limits.max_message_bytes;
    let draining = {
        let health = health.clone();
        let stopping = ctx.stopping.clone();
        async move {
            shutdown.await;
            tracing::info!("shutting down: draining calls in flight");
            stopping.cancel();
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_not_serving::<SystemServer<system::SystemApi>>().await;
            for name in SERVICES {
                health.set_service_status(name, ServingStatus::NotServing).await;
            }
        }
    };

    // Outermost, the metrics and trace layer sees every call with the code it ends with.
    let mut builder = tonic::transport::Server::builder()
        .layer(crate::telemetry::grpc::TelemetryLayer::new())
        .layer(status::CodesLayer);
    if let Some(tls) = tls {
        let identity = tonic::transport::Identity::from_pem(tls.cert, tls.key);
        builder =
            builder.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))?;
    }
    // Small messages (one observation, one action) must not wait for Nagle's algorithm.
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    builder
        .add_service(health_service)
        .add_service(InterceptedService::new(reflection_v1, auth.clone()))
        .add_service(InterceptedService::new(reflection_v1alpha, auth.clone()))
        .add_service(InterceptedService::new(
            SystemServer::new(system::SystemApi::new(ctx.clone())).max_decoding_message_size(limit),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(EnvsServer::new(envs::EnvsApi), auth.clone()))
        .add_service(InterceptedService::new(
            DatasetsServer::new(datasets::DatasetsApi::new(ctx.clone()))
                .max_decoding_message_size(limit),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(
            JobsServer::new(jobs::JobsApi::new(ctx.clone())).max_decoding_message_size(limit),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(
            PoliciesServer::new(policies::PoliciesApi::new(ctx.clone()))
                .max_decoding_message_size(limit),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(
            SweepsServer::new(sweeps::SweepsApi::new(ctx.clone())).max_decoding_message_size(limit),
            auth.clone(),
        ))
        .serve_with_incoming_shutdown(incoming, draining)
        .await?;
    Ok(())
}
