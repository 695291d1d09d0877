//! The ciqld process: opens the data folder, starts the job scheduler, serves gRPC until
//! told to stop, then drains calls and lets running jobs save. [`Server::bind`] does all
//! that can fail at start-up (the folder lock, the database, the port) before anything is
//! served; [`Server::run`] serves until the shutdown future completes.
use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context as _;
use tokio::net::TcpListener;

use crate::api::{self, Context};
use crate::artifacts::Artifacts;
use crate::config::ServeConfig;
use crate::jobs::{Scheduler, SchedulerConfig};
use crate::store::{Store, lock::FolderLock};

/// How long calls in flight may run on after the shutdown future completes. Streams
/// (Watch, Control, uploads, videos) end at once with UNAVAILABLE, evaluations stop at their
/// next step, so this bounds only unary calls already running.
pub const DRAIN: Duration = Duration::from_secs(2);

/// How long running jobs get to save their whole run at shutdown.
pub const JOBS_SAVE: Duration = Duration::from_secs(60);

/// A bound, not yet serving ciqld: the data folder is locked, the database open and
/// migrated, the port bound.
pub struct Server {
    config: ServeConfig,
    token: Option<String>,
    tls: Option<api::Tls>,
    _lock: FolderLock,
    store: Store,
    start_id: i64,
    listener: TcpListener,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("addr", &self.listener.local_addr().ok())
            .field("data_dir", &self.config.data_dir)
            .finish_non_exhaustive()
    }
}

/// Binds and serves until `shutdown` completes: [`Server::bind`] then [`Server::run`].
pub async fn serve(
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    Server::bind(config).await?.run(shutdown).await
}

impl Server {
    /// Takes the data folder (a second server on it fails here, before touching anything),
    /// opens and migrates the database, records this start, clears what a killed server
    /// left half-written, and binds the address (port 0: a free one, see [`Self::local_addr`]).
    pub async fn bind(config: ServeConfig) -> anyhow::Result<Server> {
        let token = config.token()?;
        config.worker.check()?;
        let tls = match (&config.tls_cert, &config.tls_key) {
            (Some(cert), Some(key)) => Some(api::Tls {
                cert: std::fs::read(cert)
                    .with_context(|| format!("reading --tls-cert {}", cert.display()))?,
                key: std::fs::read(key)
                    .with_context(|| format!("reading --tls-key {}", key.display()))?,
            }),
            _ => None,
        };
        let lock = FolderLock::acquire(&config.data_dir)?;
        std::fs::create_dir_all(&config.data_dir)
            .with_context(|| format!("creating data folder {}", config.data_dir.display()))?;
        let store = Store::connect(&config.database()).await?;
        let start_id = store.record_start(crate::VERSION, std::process::id()).await?;
        // Spools of uploads a killed server left behind were never stored: remove them
        // (half-written saves of runs go when the job is next claimed).
        let _ = std::fs::remove_dir_all(config.data_dir.join("tmp"));
        let listener = TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("binding {}", config.addr))?;
        if let Some(addr) = config.metrics_addr {
            crate::telemetry::serve_metrics(addr)?;
        }
        Ok(Server { config, token, tls, _lock: lock, store, start_id, listener })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().expect("a bound listener has an address")
    }

    /// Starts the scheduler (queued and interrupted jobs resume) and serves gRPC (ciql.v1,
    /// health, reflection) until `shutdown` completes; then calls in flight get [`DRAIN`],
    /// running jobs save their whole run and go back to the queue, and the database closes.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let Server { config, token, tls, _lock, store, start_id, listener } = self;
        let addr = listener.local_addr()?;
        if token.is_none() && !addr.ip().is_loopback() {
            tracing::warn!(%addr, "serving without a token on a non-loopback address: anyone who reaches it can call every RPC (set CIQL_TOKEN)");
        }
        let assets = crate::sim::scene::assets_dir();
        let artifacts = Artifacts::open(&config.artifacts(), &config.artifacts_cache())?;
        let scheduler = Scheduler::start(
            store.clone(),
            SchedulerConfig {
                max_concurrent: config.concurrent_jobs(),
                max_queued: config.max_queued_jobs,
                artifacts: artifacts.clone(),
                assets: assets.clone(),
                max_crashes: config.max_job_crashes,
                worker: config.worker.name(),
                lease: Duration::from_secs_f64(config.worker.lease_seconds),
                heartbeat: Duration::from_secs_f64(config.worker.heartbeat_seconds),
                takeover: store.kind() == "postgres",
                job_threads: None,
                health_file: None,
            },
            start_id,
        )
        .await?;
        scheduler.follow_other_processes().await?;
        let limits = api::Limits {
            max_message_bytes: config.max_message_bytes,
            max_upload_bytes: config.max_upload_bytes,
            max_inflight_upload_bytes: config.max_inflight_upload_bytes,
            max_job_memory_bytes: config.job_memory(),
            dataset: crate::demos::dataset::Limits {
                max_trajectory_length: config.max_trajectory_length,
                max_transitions: config.max_dataset_transitions,
                ..Default::default()
            },
        };
        let ctx = std::sync::Arc::new(Context::new(
            store.clone(),
            scheduler.clone(),
            config.data_dir.clone(),
            artifacts.clone(),
            assets,
            limits,
        ));
        if crate::telemetry::metrics_on() {
            crate::telemetry::sampler::spawn(
                crate::telemetry::Role::Serve,
                store.clone(),
                scheduler.clone(),
                Some(ctx.clone()),
            );
        }
        tracing::info!(%addr, data_dir = %config.data_dir.display(), database = %config.database().describe(), artifacts = %artifacts.describe(), worker = %config.worker.name(), start_id, tls = tls.is_some(), token = token.is_some(), jobs = config.concurrent_jobs(), "ciqld serving");

        let (stop, stopping) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            shutdown.await;
            let _ = stop.send(true);
        });
        let mut on_stop = stopping.clone();
        let mut server =
            tokio::spawn(api::run(listener, ctx, api::Auth::new(token), tls, async move {
                let _ = on_stop.wait_for(|s| *s).await;
            }));
        let mut stopped = stopping.clone();
        // (The watch's guard is dropped before the drain, so this future stays Send.)
        let stopped = async move {
            let _ = stopped.wait_for(|s| *s).await;
        };
        tokio::select! {
            served = &mut server => served??,
            () = stopped => {
                // From the signal on, jobs take no update beyond saving their run.
                scheduler.stop_now();
                match tokio::time::timeout(DRAIN, &mut server).await {
                    Ok(served) => served??,
                    Err(_) => {
                        tracing::warn!("calls still open {} s after the signal; closing them", DRAIN.as_secs());
                        server.abort();
                    }
                }
            }
        }
        // Running jobs save their whole run and go back to the queue; they resume at the
        // next start.
        scheduler.shutdown(JOBS_SAVE).await;
        store.close().await;
        tracing::info!("ciqld stopped");
        Ok(())
    }
}

/// `ciqld worker`: claims and trains jobs from a shared database until `shutdown`
/// completes, then lets running jobs save and return to the queue (as `ciqld serve` does).
/// Serves nothing; there is no folder lock (the database's leases keep workers apart).
pub async fn work(
    config: crate::config::WorkerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.worker.check()?;
    let name = config.worker.name();
    let cache = config
        .artifacts_cache
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("ciql-artifacts-{name}")));
    let artifacts = Artifacts::open(&config.artifacts, &cache)?;
    if let Some(addr) = config.metrics_addr {
        crate::telemetry::serve_metrics(addr)?;
    }
    let store = Store::connect(&config.database).await?;
    let start_id = store.record_start(crate::VERSION, std::process::id()).await?;
    let jobs = crate::config::concurrent_jobs(config.max_concurrent_jobs);
    let scheduler = Scheduler::start(
        store.clone(),
        SchedulerConfig {
            max_concurrent: jobs,
            max_queued: usize::MAX,
            artifacts: artifacts.clone(),
            assets: crate::sim::scene::assets_dir(),
            max_crashes: config.max_job_crashes,
            worker: name.clone(),
            lease: Duration::from_secs_f64(config.worker.lease_seconds),
            heartbeat: Duration::from_secs_f64(config.worker.heartbeat_seconds),
            takeover: store.kind() == "postgres",
            job_threads: config.job_threads.map(|t| t as usize),
            health_file: config.health_file.clone(),
        },
        start_id,
    )
    .await?;
    scheduler.follow_other_processes().await?;
    if crate::telemetry::metrics_on() {
        let role = crate::telemetry::Role::Worker;
        crate::telemetry::sampler::spawn(role, store.clone(), scheduler.clone(), None);
    }
    tracing::info!(worker = %name, database = %config.database.describe(), artifacts = %artifacts.describe(), jobs, start_id, "ciqld worker running");
    shutdown.await;
    tracing::info!(worker = %name, "stopping: running jobs save their run and return to the queue");
    scheduler.shutdown(JOBS_SAVE).await;
    store.close().await;
    Ok(())
}
