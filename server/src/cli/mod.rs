//! `ciqld`'s command line: `serve` runs the server ([`crate::daemon`]); the other commands
//! work offline on files (train, eval, frame, env, demos, bench), one module each.
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tokio::signal::unix::{SignalKind, signal};

use crate::config::ServeConfig;
use crate::daemon::Server;

mod bench;
mod demos;
mod env;
mod eval;
mod export;
mod frame;
mod train;

/// ciqld stores demonstrations, trains policies with Confidence-based Inverse soft-Q
/// Learning against a MuJoCo simulation of a KUKA IIWA arm, and serves them over gRPC.
#[derive(Debug, Parser)]
#[command(name = "ciqld", version, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Open (or create) the database in the data folder, apply migrations, and serve gRPC
    /// (ciql.v1, grpc.health.v1, reflection) until SIGINT or SIGTERM.
    Serve(Box<ServeConfig>),
    /// Claim and train jobs from a shared database (PostgreSQL) with an artifact store
    /// (a folder or a bucket) every process reaches; serves nothing. Stops on SIGINT or SIGTERM, its running jobs
    /// saved and returned to the queue.
    Worker(crate::config::WorkerConfig),
    /// Checks and measures the simulation environments.
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Trains one policy offline from files (no server): for experiments and benchmarks.
    Train(Box<train::TrainArgs>),
    /// Evaluates a saved checkpoint offline (a training's DIR/best or DIR/last): grasp and
    /// lift success over episodes with deterministic actions, mean length, table touches.
    Eval(eval::EvalArgs),
    /// Exports a checkpoint as ONNX graphs and safetensors weights that run without ciqld.
    Export(export::ExportArgs),
    /// Writes one frame of a video (`ciqld eval --video`, `ciql ... --video`) to a PNG.
    Frame(frame::FrameArgs),
    /// Demonstrations: the scripted demonstrator.
    #[command(subcommand)]
    Demos(demos::DemosCommand),
    /// Benchmarks that print figures (speed targets are measured here, not in tests).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Checks a worker's health file (`ciqld worker --health-file`): exits 0 when its last
    /// heartbeat and the database's last answer are recent, 1 otherwise, saying why.
    Health(HealthArgs),
}

#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    /// The worker's --health-file.
    #[arg(long, env = "CIQL_HEALTH_FILE")]
    file: std::path::PathBuf,
    /// Seconds a heartbeat (and the database's answer) may be old; default the worker's
    /// lease, after which other workers may take its jobs over.
    #[arg(long)]
    max_age: Option<f64>,
}

impl Cli {
    /// Runs the command.
    pub fn run(self) -> anyhow::Result<()> {
        if !matches!(self.command, Command::Serve(_) | Command::Worker(_)) {
            crate::telemetry::init_logging(None)?;
        }
        match self.command {
            Command::Serve(config) => {
                let runtime =
                    tokio::runtime::Runtime::new().context("starting the async runtime")?;
                let traces = {
                    let _in = runtime.enter();
                    crate::telemetry::init_logging(Some(crate::telemetry::Role::Serve))?
                };
                let served = runtime.block_on(async {
                    let server = Server::bind(*config).await?;
                    // The first line on stdout is the contract with scripts and tests that
                    // pass port 0.
                    println!("ciqld: listening on {}", server.local_addr());
                    std::io::stdout().flush()?;
                    server.run(shutdown_signal()?).await
                });
                // Blocking work still running now (a parse or an evaluation that has not yet
                // seen its cancellation) must not hold the process: jobs have saved by now.
                flush(traces);
                runtime.shutdown_timeout(std::time::Duration::from_secs(2));
                served
            }
            Command::Worker(config) => {
                let runtime =
                    tokio::runtime::Runtime::new().context("starting the async runtime")?;
                let traces = {
                    let _in = runtime.enter();
                    crate::telemetry::init_logging(Some(crate::telemetry::Role::Worker))?
                };
                let worked = runtime.block_on(async {
                    let stop = shutdown_signal()?;
                    crate::daemon::work(config, stop).await
                });
                flush(traces);
                runtime.shutdown_timeout(std::time::Duration::from_secs(2));
                worked
            }
            Command::Env(command) => command.run(),
            Command::Train(args) => train::run(&args),
            Command::Eval(args) => args.run(),
            Command::Export(args) => export::run(args),
            Command::Frame(args) => args.run(),
            Command::Demos(command) => command.run(),
            Command::Bench(command) => command.run(),
            Command::Health(args) => {
                let max_age = match args.max_age {
                    Some(s) if s.is_finite() && s > 0.0 => {
                        Some(std::time::Duration::from_secs_f64(s))
                    }
                    Some(s) => anyhow::bail!("--max-age: {s} is not a positive number of seconds"),
                    None => None,
                };
                match crate::jobs::health::check(
                    &args.file,
                    max_age,
                    crate::jobs::health::now_unix_ms(),
                ) {
                    Ok(line) => {
                        println!("{line}");
                        Ok(())
                    }
                    Err(why) => {
                        eprintln!("ciqld health: {why}");
                        std::process::exit(1);
                    }
                }
            }
        }
    }
}

/// Sends the spans not yet exported (traces on) before the process ends.
fn flush(traces: Option<opentelemetry_sdk::trace::SdkTracerProvider>) {
    if let Some(provider) = traces
        && let Err(e) = provider.shutdown()
    {
        tracing::warn!(error = %e, "sending the last spans");
    }
}

/// The cores this process may use.
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Every demonstration of the given robosuite HDF5 files, in order.
fn read_demos(paths: &[PathBuf]) -> anyhow::Result<Vec<crate::demos::Trajectory>> {
    let mut demos = Vec::new();
    for path in paths {
        demos.extend(crate::demos::robosuite_hdf5::read(path)?.demos);
    }
    Ok(demos)
}

/// Writes `bytes` to `path` whole or not at all: into a temporary file beside it, synced,
/// then renamed over it.
fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> crate::error::Result<()> {
    use crate::error::Error;
    let dir =
        path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let what = || format!("writing {}", path.display());
    let mut file = tempfile::NamedTempFile::new_in(dir).map_err(|e| Error::io(what(), e))?;
    // A file for the user to open, not a secret: the usual mode, not the temporary's 0600.
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::set_permissions(file.path(), std::fs::Permissions::from_mode(0o644))
        .map_err(|e| Error::io(what(), e))?;
    file.write_all(bytes).map_err(|e| Error::io(what(), e))?;
    file.as_file().sync_all().map_err(|e| Error::io(what(), e))?;
    file.persist(path).map_err(|e| Error::io(what(), e.error))?;
    Ok(())
}

/// Completes on the first SIGINT or SIGTERM.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    let mut interrupt = signal(SignalKind::interrupt())?;
    let mut terminate = signal(SignalKind::terminate())?;
    Ok(async move {
        tokio::select! {
            _ = interrupt.recv() => tracing::info!("SIGINT received"),
            _ = terminate.recv() => tracing::info!("SIGTERM received"),
        }
    })
}
