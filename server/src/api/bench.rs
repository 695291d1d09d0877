//! `ciqld bench serve`: a real ciqld on loopback (own temporary data folder) with one
//! policy, and real gRPC clients in the same process: act latency at batch 1 called one at a
//! time, then throughput with many concurrent callers.
use std::path::Path;
use std::time::{Duration, Instant};

use ciql_proto::v1::{ActRequest, policies_client::PoliciesClient};
use serde::Serialize;
use tokio::net::TcpListener;
use tonic::transport::Channel;

use super::{Auth, Context, Limits};
use crate::jobs::{Scheduler, SchedulerConfig};
use crate::learn::checkpoint::{self, Manifest};
use crate::learn::learner::{Learner, LearnerConfig};
use crate::learn::objectives::Algorithm;
use crate::store::Store;

#[derive(Debug, Clone, Serialize)]
pub struct ServeReport {
    pub p50_us: f64,
    pub p99_us: f64,
    pub throughput_per_sec: f64,
    pub callers: usize,
    pub connections: usize,
    pub latency_calls: usize,
    pub throughput_seconds: f64,
    pub hidden: i64,
    pub policy: String,
}

pub struct ServeBench {
    pub callers: usize,
    pub connections: usize,
    pub latency_calls: usize,
    pub seconds: f64,
    pub hidden: i64,
    /// A trained checkpoint folder instead of a freshly initialised policy.
    pub checkpoint: Option<std::path::PathBuf>,
}

async fn register(
    store: &Store,
    data_dir: &Path,
    bench: &ServeBench,
) -> anyhow::Result<(i64, usize, String)> {
    let (saved, label) = match &bench.checkpoint {
        Some(dir) => {
            let found = std::fs::canonicalize(dir)
                .map_err(|e| anyhow::anyhow!("--checkpoint {}: {e}", dir.display()))?;
            (checkpoint::Saved::read(&found)?, dir.display().to_string())
        }
        None => {
            let dir = data_dir.join("bench").join("last");
            let config = LearnerConfig {
                hidden: vec![bench.hidden, bench.hidden],
                ..LearnerConfig::new(Algorithm::CiqlA)
            };
            let spec = crate::sim::registry::spec("iiwa-lift-v1")?;
            let learner = Learner::new(
                config.clone(),
                spec.observation_size,
                spec.action_size,
                0.5,
                tch::Device::Cpu,
                0,
            )?;
            let saved = checkpoint::save(
                &learner,
                &Manifest {
                    learner: config,
                    env: spec,
                    mean_confidence: 0.5,
                    updates: 0,
                    success_rate: None,
                    tested: None,
                },
                &dir,
            )?;
            (saved, format!("freshly initialised CIQL-A, hidden {0}x{0}", bench.hidden))
        }
    };
    let policy = crate::serving::policy_of("bench".into(), &[("last", saved)], data_dir)?;
    let obs = policy.observation_size;
    Ok((store.insert_policy(&policy).await?, obs, label))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub async fn run(bench: ServeBench) -> anyhow::Result<ServeReport> {
    let tmp = tempfile::tempdir()?;
    let data_dir = tmp.path().to_owned();
    let store = Store::open(&data_dir).await?;
    let start_id = store.record_start(crate::VERSION, std::process::id()).await?;
    let (policy_id, obs_dim, label) = register(&store, &data_dir, &bench).await?;
    let artifacts = crate::artifacts::Artifacts::folder(&data_dir)?;
    let scheduler = Scheduler::start(
        store.clone(),
        SchedulerConfig {
            max_concurrent: 1,
            max_queued: 1,
            artifacts: artifacts.clone(),
            assets: crate::sim::scene::assets_dir(),
            max_crashes: 3,
            worker: "bench".into(),
            lease: std::time::Duration::from_secs(30),
            heartbeat: std::time::Duration::from_secs(5),
            takeover: false,
            job_threads: None,
            health_file: None,
        },
        start_id,
    )
    .await?;
    let limits = Limits::default();
    let ctx = Context::new(
        store.clone(),
        scheduler,
        data_dir.clone(),
        artifacts,
        crate::sim::scene::assets_dir(),
        limits,
    );
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(super::run(
        listener,
        std::sync::Arc::new(ctx),
        Auth::new(None),
        None,
        async move {
            let _ = stopped.await;
        },
    ));
    let bench_params = Params {
        callers: bench.callers,
        connections: bench.connections,
        latency_calls: bench.latency_calls,
        seconds: bench.seconds,
    };

    // The callers run on a runtime of their own, as a separate client program would.
    let clients = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let measured = std::thread::spawn(move || {
        clients.block_on(measure(addr, policy_id, obs_dim, bench_params))
    });
    let (micros, total, elapsed) =
        tokio::task::spawn_blocking(move || measured.join())
            .await?
            .map_err(|_| anyhow::anyhow!("the benchmark's callers panicked"))??;
    let _ = stop.send(());
    server.await??;
    store.close().await;
    Ok(ServeReport {
        p50_us: percentile(&micros, 0.5),
        p99_us: percentile(&micros, 0.99),
        throughput_per_sec: total as f64 / elapsed,
        callers: bench.callers,
        connections: bench.connections.max(1),
        latency_calls: bench.latency_calls,
        throughput_seconds: elapsed,
        hidden: bench.hidden,
        policy: label,
    })
}

#[derive(Clone, Copy)]
struct Params {
    callers: usize,
    connections: usize,
    latency_calls: usize,
    seconds: f64,
}

/// Latency (sorted, microseconds), calls completed and seconds of the throughput run.
async fn measure(
    addr: std::net::SocketAddr,
    policy_id: i64,
    obs_dim: usize,
    bench: Params,
) -> anyhow::Result<(Vec<f64>, u64, f64)> {
    let mut channels = Vec::new();
    for _ in 0..bench.connections.max(1) {
        channels.push(Channel::from_shared(format!("http://{addr}"))?.connect().await?);
    }
    let observation: Vec<f32> = (0..obs_dim).map(|i| (i as f32 * 0.37).sin() * 0.5).collect();
    let request = move || ActRequest {
        policy_id,
        checkpoint: String::new(),
        observations: observation.clone(),
        sample: false,
    };

    // Latency: one caller, one observation per call, after a warm-up (loads the policy).
    let mut client = PoliciesClient::new(channels[0].clone());
    for _ in 0..200 {
        client.act(request()).await?;
    }
    let mut micros = Vec::with_capacity(bench.latency_calls);
    for _ in 0..bench.latency_calls {
        let t = Instant::now();
        client.act(request()).await?;
        micros.push(t.elapsed().as_secs_f64() * 1e6);
    }
    micros.sort_by(f64::total_cmp);

    // Throughput: many callers, each calling as fast as its answers come.
    let deadline = Instant::now() + Duration::from_secs_f64(bench.seconds);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..bench.callers {
        let mut client = PoliciesClient::new(channels[i % channels.len()].clone());
        let request = request.clone();
        tasks.push(tokio::spawn(async move {
            let mut done = 0u64;
            while Instant::now() < deadline {
                client.act(request()).await?;
                done += 1;
            }
            Ok::<_, tonic::Status>(done)
        }));
    }
    let mut total = 0u64;
    for t in tasks {
        total += t.await??;
    }
    Ok((micros, total, started.elapsed().as_secs_f64()))
}
