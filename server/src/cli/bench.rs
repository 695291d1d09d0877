//! `ciqld bench`: benchmarks that print figures (speed targets are measured here, not in
//! tests).
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment steps per second with random actions: one environment, then THREADS
    /// environments stepping in parallel over one compiled model.
    Env {
        /// The environment.
        #[arg(long, default_value = "iiwa-lift-v1")]
        env: String,
        /// Instead of the scene composed from the installed assets, the one recorded in the
        /// first demo of this robosuite HDF5 file (its model_file).
        #[arg(long)]
        scene_from: Option<PathBuf>,
        /// Actions per measurement.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Parallel environments; default: one per core.
        #[arg(long)]
        threads: Option<usize>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Updates per second of one full CIQL-A update (critic, actor, target) on random
    /// batches of the Lift sizes (50 observations, 7 actions).
    Update {
        /// Expert and agent batch size each.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Width of the two hidden layers.
        #[arg(long, default_value_t = 256)]
        hidden: i64,
        /// libtorch threads; 0 keeps libtorch's default.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Updates timed (after 20 of warm-up).
        #[arg(long, default_value_t = 300)]
        updates: usize,
        /// The update's matmuls: auto (bf16 where the CPU has AMX-BF16 or AVX512-BF16), fp32
        /// or bf16.
        #[arg(long, default_value = "auto")]
        precision: String,
        /// cpu, or cuda on a GPU host.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A real training run (CIQL-A, default settings, the final 10-episode evaluation) on
    /// FILE: updates, environment steps and evaluation episodes per second.
    Train {
        /// Demonstrations: robosuite HDF5 files (repeat the flag).
        #[arg(long = "demos", required = true)]
        demos: Vec<PathBuf>,
        /// The environment.
        #[arg(long, default_value = "iiwa-lift-v1")]
        env: String,
        #[arg(long, default_value_t = 3000)]
        updates: usize,
        /// auto, fp32 or bf16.
        #[arg(long, default_value = "auto")]
        precision: String,
        /// Step the environment after each update instead of beside it.
        #[arg(long)]
        no_overlap: bool,
        /// Cores the run may use; 0: all.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A real ciqld on loopback with one policy: Act latency at batch 1 (p50, p99), then
    /// actions per second with CALLERS concurrent callers.
    Serve {
        /// Concurrent callers of the throughput run.
        #[arg(long, default_value_t = 32)]
        callers: usize,
        /// HTTP/2 connections the callers share.
        #[arg(long, default_value_t = 4)]
        connections: usize,
        /// Calls timed one at a time for the latency figures (after 200 of warm-up).
        #[arg(long, default_value_t = 3000)]
        latency_calls: usize,
        /// Seconds of the throughput run.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Hidden width of the freshly initialised policy.
        #[arg(long, default_value_t = 256)]
        hidden: i64,
        /// A trained checkpoint folder (best/ or last/ of a job) instead.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Record and serve metrics on this address while measuring, as `ciqld serve
        /// --metrics-addr` does (compare a run with and one without).
        #[arg(long)]
        metrics_addr: Option<std::net::SocketAddr>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

impl BenchCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            BenchCommand::Update { batch, hidden, threads, updates, precision, device, json } => {
                let precision = crate::learn::precision::PrecisionSetting::parse(&precision)?;
                let report = crate::learn::bench::run(
                    batch,
                    hidden,
                    threads,
                    updates,
                    precision,
                    crate::learn::parse_device(&device)?,
                )?;
                print(&report, json, |report| {
                    format!(
                        "CIQL-A update, batch {batch}+{batch}, hidden {hidden}, {} threads, {}: {:.1} updates/s",
                        report.threads, report.precision, report.updates_per_sec
                    )
                })
            }
            BenchCommand::Train {
                demos,
                env,
                updates,
                precision,
                no_overlap,
                threads,
                device,
                json,
            } => {
                let precision = crate::learn::precision::PrecisionSetting::parse(&precision)?;
                let demos = super::read_demos(&demos)?;
                let compiled = crate::sim::registry::CompiledEnv::build(
                    &env,
                    0,
                    &crate::sim::scene::assets_dir(),
                )?;
                let threads = if threads > 0 { threads } else { super::cores() };
                let report = crate::learn::bench::train(
                    &compiled,
                    &demos,
                    updates,
                    precision,
                    !no_overlap,
                    threads,
                    crate::learn::parse_device(&device)?,
                )?;
                print(&report, json, |report| {
                    format!(
                        "training loop, {updates} updates, {}, overlap {}, {} cores: {:.1} updates/s, {:.1} env steps/s, {:.2} evaluation episodes/s",
                        report.precision,
                        report.overlap,
                        report.threads,
                        report.updates_per_sec,
                        report.env_steps_per_sec,
                        report.eval_episodes_per_sec
                    )
                })
            }
            BenchCommand::Serve {
                callers,
                connections,
                latency_calls,
                seconds,
                hidden,
                checkpoint,
                metrics_addr,
                json,
            } => {
                let runtime =
                    tokio::runtime::Runtime::new().context("starting the async runtime")?;
                if let Some(addr) = metrics_addr {
                    let _in = runtime.enter();
                    crate::telemetry::serve_metrics(addr)?;
                }
                let bench = crate::api::bench::ServeBench {
                    callers,
                    connections,
                    latency_calls,
                    seconds,
                    hidden,
                    checkpoint,
                };
                let report = runtime.block_on(crate::api::bench::run(bench))?;
                print(&report, json, |report| {
                    format!(
                        "act at batch 1: p50 {:.0} us, p99 {:.0} us; {} callers on {} connections: {:.0} actions/s ({})",
                        report.p50_us,
                        report.p99_us,
                        report.callers,
                        report.connections,
                        report.throughput_per_sec,
                        report.policy
                    )
                })
            }
            BenchCommand::Env { env, scene_from, steps, threads, json } => {
                env_steps(&env, scene_from.as_deref(), steps, threads, json)
            }
        }
    }
}

fn env_steps(
    id: &str,
    scene_from: Option<&Path>,
    steps: usize,
    threads: Option<usize>,
    json: bool,
) -> anyhow::Result<()> {
    use crate::sim::{bench, registry::CompiledEnv, scene};
    let assets = scene::assets_dir();
    let (compiled, scene_name) = match scene_from {
        None => {
            (CompiledEnv::build(id, 0, &assets)?, "composed from the installed assets".to_owned())
        }
        Some(path) => {
            let file = crate::demos::robosuite_hdf5::read(path)?;
            let xml =
                file.demos.first().and_then(|d| d.model_file.as_deref()).with_context(|| {
                    format!("{} holds no demo with a model_file", path.display())
                })?;
            (CompiledEnv::recorded(id, xml, &assets)?, format!("recorded in {}", path.display()))
        }
    };
    let threads =
        threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let report = bench::run(&compiled, &scene_name, steps, threads)?;
    print(&report, json, |report| {
        format!(
            "{}: {:.0} env steps/s on one thread, {:.0} on {} threads (scene {})",
            report.task,
            report.steps_per_sec_single,
            report.steps_per_sec_parallel,
            report.threads,
            report.scene
        )
    })
}

/// Prints `report` as one JSON object with `json`, else as the line `line` makes of it.
fn print<R: serde::Serialize>(
    report: &R,
    json: bool,
    line: impl FnOnce(&R) -> String,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
    } else {
        println!("{}", line(report));
    }
    Ok(())
}
